"""The OS locks every writer shares (collect, train, eval, the C++ build): one holder, its pid named, a
killed holder never blocks, a refused run leaves no empty folder; folders that cannot be made are one line."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time

import pytest

from mgpp.errors import UserError
from mgpp.fileio import FolderBusy, file_lock, lock_file, make_dir, writer_lock

# holds the lock, with a forked child (as a DataLoader worker is) that outlives it when it is killed
HOLD = """import os, sys, time
from mgpp.fileio import writer_lock
with writer_lock(sys.argv[1], 'train'):
    ready_r, ready_w = os.pipe()
    child = os.fork()
    if child == 0:
        os.write(ready_w, b'1')  # the fork hooks have run here: the child dropped its copy of the lock
        time.sleep(600)
        os._exit(0)
    os.read(ready_r, 1)  # else a loaded host may kill the holder before the child ever ran
    print('held', child, flush=True)
    time.sleep(600)
"""


def test_a_second_writer_is_refused_at_once_naming_the_holder_and_a_killed_holder_never_blocks(tmp_path):
    run = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(run)], stdout=subprocess.PIPE, text=True)
    try:
        said, child = holder.stdout.readline().split()
        assert said == "held"
        t0 = time.time()
        with pytest.raises(FolderBusy) as e, writer_lock(run, "train"):
            pass
        assert str(e.value) == f"{run} is being written by another mgpp train (pid {holder.pid})"
        assert e.value.pid == str(holder.pid) and time.time() - t0 < 1  # at once, never waits
        with writer_lock(run, "eval"):  # another command's lock: evaluating into a run folder is allowed
            pass
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait()
    try:
        os.kill(int(child), 0)  # its forked child still runs ...
        with writer_lock(run, "train"):  # ... and yet the kernel dropped the killed holder's lock
            assert lock_file(run, "train").read_text() == str(os.getpid())
    finally:
        os.kill(int(child), signal.SIGKILL)


def test_a_folder_the_lock_made_is_removed_when_nothing_was_written(tmp_path):
    fresh = tmp_path / "a" / "b"
    with pytest.raises(UserError, match="bad flag"), writer_lock(fresh, "train"):
        assert lock_file(fresh, "train").is_file()
        raise UserError("bad flag")  # a refusal after the lock: the folder goes again
    assert not fresh.exists() and (tmp_path / "a").is_dir()
    with writer_lock(fresh, "train"):
        (fresh / "metrics.jsonl").write_text("{}\n")
    assert (fresh / "metrics.jsonl").is_file()  # something written: all stays
    existing = tmp_path / "existing"
    existing.mkdir()
    with writer_lock(existing, "eval"):
        pass
    assert existing.is_dir()  # the user's folder is never removed


def test_a_lock_file_removed_by_its_last_holder_is_not_shared(tmp_path, monkeypatch):
    """A waiter that opened the lock file before its holder removed it must not count that lock: it
    retries on the path's new file, so two writers never hold two different files of one name."""
    import mgpp.fileio as fileio

    path = tmp_path / "x.lock"
    real_flock, removed = fileio.fcntl.flock, []

    def flock_after_removal(fd, op):  # the holder removes the file between our open and our lock
        if not removed:
            removed.append(True)
            path.unlink()
        return real_flock(fd, op)

    monkeypatch.setattr(fileio.fcntl, "flock", flock_after_removal)
    with file_lock(path):
        assert path.is_file() and path.read_text() == str(os.getpid())


def test_a_waiting_lock_is_told_the_holder_then_gets_it(tmp_path):
    path = tmp_path / "build" / ".lock"
    told, got = [], threading.Event()

    def waiter() -> None:
        with file_lock(path, on_wait=told.append):
            got.set()

    with file_lock(path):
        thread = threading.Thread(target=waiter)
        thread.start()
        time.sleep(0.3)
        assert not got.is_set() and told == [str(os.getpid())]
    thread.join(timeout=10)
    assert got.is_set()
    with pytest.raises(FolderBusy, match="held by pid"), file_lock(path), file_lock(path, wait=False):
        pass


@pytest.mark.parametrize("where", ["/proc/mgpp-test/x", "FILE/x"])
def test_a_folder_that_cannot_be_made_is_one_line(tmp_path, where):
    (tmp_path / "FILE").write_text("x")
    folder = where.replace("FILE", str(tmp_path / "FILE"))
    with pytest.raises(UserError, match=f"^cannot create folder {re.escape(folder)} ") as e:
        make_dir(folder)
    assert "\n" not in str(e.value)
    with pytest.raises(UserError, match="cannot create folder"), writer_lock(folder, "collect"):
        pass


def test_a_write_the_disk_refuses_names_its_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    """A full disk raises ENOSPC from write() or close() with no file name; atomic writes and appended logs
    name the file they were writing (the CLI's one line), and an atomic write leaves no .tmp behind."""
    import errno

    from mgpp.fileio import append_text, atomic_write, naming

    with pytest.raises(OSError) as e, naming(tmp_path / "x"):
        raise OSError(errno.ENOSPC, "No space left on device")
    assert (e.value.errno, e.value.filename) == (errno.ENOSPC, str(tmp_path / "x"))
    with pytest.raises(OSError) as e, naming(tmp_path / "x"):
        raise FileNotFoundError(errno.ENOENT, "No such file or directory", "other")
    assert e.value.filename == "other"  # one that names its file is left as it is

    real_fsync = os.fsync

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError) as e:
        atomic_write(tmp_path / "a.json", b"{}")
    assert e.value.filename == str(tmp_path / "a.json") and os.listdir(tmp_path) == []
    monkeypatch.setattr(os, "fsync", real_fsync)
    log = tmp_path / "metrics.jsonl"
    (tmp_path / "d").mkdir()
    with pytest.raises(OSError) as e:
        append_text(tmp_path / "d", "line\n")  # a folder: the system names it itself
    assert e.value.filename == str(tmp_path / "d")
    append_text(log, "a\n")
    append_text(log, "b\n")
    assert log.read_text() == "a\nb\n"
