"""Worker processes leave Ctrl-C to their parent.

A terminal's Ctrl-C reaches every process of the foreground group: pool workers (collect's and eval's,
spawned Pythons) then die in whatever they were doing, an import or a simulation step, and each prints its
traceback (ProcessPoolExecutor's "Exception in initializer", a pool worker's "Process ..."), dozens of
lines around the parent's one. Workers are started with SIGINT blocked, a mask they keep across exec and
never lift (Python leaves it as it is), so the signal never reaches them; the parent stops them itself.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterable, Iterator
from multiprocessing.process import BaseProcess


@contextlib.contextmanager
def children_ignore_sigint() -> Iterator[None]:
    """Processes started in the body never receive SIGINT. The calling thread blocks it for the body (the
    mask is what a child inherits); a Ctrl-C meanwhile is not lost: it is taken by another thread of this
    process, or stays pending and is delivered as the body ends."""
    if threading.current_thread() is not threading.main_thread():  # signals belong to the main thread
        yield
        return
    before = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, before)


def stop_processes(processes: Iterable[BaseProcess], timeout: float = 10.0) -> None:
    """Terminate worker processes (after a Ctrl-C, which they never see) and wait for them to end."""
    alive = [p for p in processes if p.is_alive()]
    for p in alive:
        with contextlib.suppress(OSError):
            p.terminate()
    for p in alive:
        p.join(timeout)
