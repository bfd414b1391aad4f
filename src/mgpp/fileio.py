"""Durable writes: atomic tmp-then-rename writes and the fsync helpers they (and episodes, checkpoints) share;
the OS file locks that keep one writer per folder (collect, train, eval) and one builder per build folder."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, BinaryIO

from mgpp.errors import UserError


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
def naming(path: Path | str) -> Iterator[None]:
    """An OSError the system raised without a file name (a ``write`` or ``close`` on a full disk: ENOSPC,
    EDQUOT, EFBIG) leaves the body carrying ``path`` as its file name, so the CLI can say which file it
    could not write in one line (`mgpp.cli`); one that names its file already passes unchanged."""
    try:
        yield
    except OSError as e:
        if e.filename is not None or e.errno is None:
            raise
        raise OSError(e.errno, e.strerror or os.strerror(e.errno), str(path)) from e


@contextlib.contextmanager
def atomic_file(path: Path | str, durable: bool = True) -> Iterator[BinaryIO]:
    """A binary file to write ``path`` through, so a reader (or a kill) never sees half of it: a
    temporary file of this process next to it (``<name>.<random>.tmp``, so concurrent writers never
    share one), fsynced when ``durable``, then ``os.replace``d on a clean exit; removed if anything fails
    (a full disk leaves nothing behind, and its OSError names ``path``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with naming(path):
            with os.fdopen(fd, "wb") as f:
                yield f
                if durable:
                    f.flush()
                    os.fsync(f.fileno())
            os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def append_text(path: Path | str, text: str) -> None:
    """Append ``text`` to a log (``metrics.jsonl``, ``val.jsonl``); a write the disk refuses is an OSError
    naming ``path`` (see `naming`)."""
    with naming(path), open(path, "a") as f:
        f.write(text)


def atomic_write(path: Path | str, data: bytes, durable: bool = True) -> None:
    """`atomic_file` with ``data`` as its whole content."""
    with atomic_file(path, durable) as f:
        f.write(data)


def atomic_write_json(path: Path | str, obj: Any, indent: int = 2, durable: bool = True) -> None:
    """`atomic_write` of ``obj`` as JSON (one trailing newline)."""
    atomic_write(path, (json.dumps(obj, indent=indent) + "\n").encode(), durable)


class FolderBusy(UserError):
    """Another process holds the lock of the folder (or file) asked for; the message names its pid."""

    def __init__(self, message: str, pid: str = "?") -> None:
        super().__init__(message)
        self.pid = pid


def make_dir(path: Path | str) -> Path:
    """``mkdir -p`` whose failure (a folder under a file, under /proc, read-only, disk full) is the user's
    one-line error naming the folder, not a traceback."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create folder {path} ({e.strerror or e})") from None
    return path


_HELD: set[int] = set()  # fds of the locks this process holds


def _close_held_in_child() -> None:
    """A forked child (a DataLoader or pool worker) closes its copies of the lock fds: a flock belongs to
    the open file, which the fork shares, so a child outliving its killed parent would still hold the
    parent's lock (a resumed run refused for the seconds a DataLoader worker takes to notice). Closing a
    copy leaves the parent's lock as it is; exec'd children get none (O_CLOEXEC)."""
    for fd in list(_HELD):
        with contextlib.suppress(OSError):
            os.close(fd)
    _HELD.clear()


os.register_at_fork(after_in_child=_close_held_in_child)


def _open_locked(path: Path, wait: bool) -> int:
    """An fd of ``path`` holding its exclusive flock (waiting for it when ``wait``), this pid written in;
    FolderBusy naming the holder's pid when it is held and not ``wait``.

    A flock belongs to the open file, so the kernel drops it when its holder exits, killed or not: a
    crashed holder never blocks the next. A holder may remove the file as it leaves (`writer_lock`), so
    the lock counts only if the path still names the file we locked; else take the new one."""
    while True:
        make_dir(path.parent)
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except FileNotFoundError:  # its folder was removed between the two calls
            continue
        except OSError as e:
            raise UserError(f"cannot create lock file {path} ({e.strerror or e})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            pid = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise FolderBusy(f"{path} is held by pid {pid}", pid) from None
        try:
            current = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            current = False
        if current:
            os.ftruncate(fd, 0)
            os.pwrite(fd, str(os.getpid()).encode(), 0)
            _HELD.add(fd)
            return fd
        os.close(fd)


@contextlib.contextmanager
def file_lock(
    path: Path | str, wait: bool = True, on_wait: Callable[[str], None] | None = None
) -> Iterator[None]:
    """Hold ``path``'s exclusive OS lock for the ``with`` body (see `_open_locked`): waits for it (calling
    ``on_wait(holder's pid)`` first if it is held), or with ``wait=False`` raises FolderBusy at once."""
    try:
        fd = _open_locked(Path(path), wait=False)
    except FolderBusy as e:
        if not wait:
            raise
        if on_wait is not None:
            on_wait(e.pid)
        fd = _open_locked(Path(path), wait=True)
    try:
        yield
    finally:
        _release(fd)


def _release(fd: int) -> None:
    _HELD.discard(fd)
    os.close(fd)  # releases the lock (a forked child closed its copy)


def lock_file(folder: Path | str, command: str) -> Path:
    """The lock file of `mgpp <command>` writing ``folder``: ``<folder>/.<command>.lock``."""
    return Path(folder) / f".{command}.lock"


@contextlib.contextmanager
def writer_lock(folder: Path | str, command: str) -> Iterator[None]:
    """One writer per folder: hold ``.<command>.lock`` in ``folder`` for the ``with`` body, or raise
    FolderBusy at once, ``FOLDER is being written by another mgpp COMMAND (pid N)``.

    ``folder`` is created if missing (a one-line error if it cannot be), and removed again on the way out if
    nothing but the lock file was put in it: a run refused after taking the lock leaves no empty folder."""
    d = Path(folder)
    if d.exists() and not d.is_dir():
        raise UserError(f"{d} is a file, not a folder")
    created = not d.exists()
    path = lock_file(d, command)
    try:
        fd = _open_locked(path, wait=False)
    except FolderBusy as e:
        raise FolderBusy(f"{d} is being written by another mgpp {command} (pid {e.pid})", e.pid) from None
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            if created and [p.name for p in d.iterdir()] == [path.name]:
                path.unlink()  # while still held: a process waiting on it retries on a fresh file
                d.rmdir()
        _release(fd)
