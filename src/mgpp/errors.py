"""The one exception type for mistakes in what the user gave: a flag, a name, a file or folder.

The CLI prints a ``UserError`` as one line and exits 2; every other exception is a bug in mgpp and keeps
its traceback. It subclasses ValueError so that library callers catching ValueError keep working.
"""

from __future__ import annotations


class UserError(ValueError):
    """Bad input from the user; ``str()`` is one line saying what is wrong and where."""
