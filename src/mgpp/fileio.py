"""Durable writes: the fsync helpers that atomic tmp-then-rename writes (episodes, checkpoints) share."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path


def fsync_file(path: Path | str) -> None:
    """Flush one file's data to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: Path | str) -> None:
    """Flush a directory entry, so a rename into it survives a crash (no-op where the FS refuses)."""
    with contextlib.suppress(OSError):
        fsync_file(path)
