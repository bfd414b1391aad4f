"""Durable writes: atomic tmp-then-rename writes and the fsync helpers they (and episodes, checkpoints) share."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO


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


@contextlib.contextmanager
def atomic_file(path: Path | str, durable: bool = True) -> Iterator[BinaryIO]:
    """A binary file to write ``path`` through, so a reader (or a kill) never sees half of it: a
    temporary file of this process next to it (``<name>.<random>.tmp``, so concurrent writers never
    share one), fsynced when ``durable``, then ``os.replace``d on a clean exit; removed if anything fails."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            if durable:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write(path: Path | str, data: bytes, durable: bool = True) -> None:
    """`atomic_file` with ``data`` as its whole content."""
    with atomic_file(path, durable) as f:
        f.write(data)


def atomic_write_json(path: Path | str, obj: Any, indent: int = 2, durable: bool = True) -> None:
    """`atomic_write` of ``obj`` as JSON (one trailing newline)."""
    atomic_write(path, (json.dumps(obj, indent=indent) + "\n").encode(), durable)
