"""Collection attempts run by a pool of worker processes (`mgpp collect --workers N`).

Each worker builds its own env and runs whole attempts (`collect.attempt`); the parent, the folder's one
writer, takes their results in attempt order and stores them as a one-process collection would, so the
dataset does not depend on the worker count (tests/data/test_collect.py).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from mgpp.allocator import keep_freed_memory
from mgpp.cluster import WORKER_RETRIES  # reruns of an attempt whose worker died, before it counts as failed
from mgpp.data.collect import WORKER_DIED, CollectConfig, attempt, make_env
from mgpp.data.episode import read_episode
from mgpp.processes import children_ignore_sigint, stop_processes

_WORKER: dict = {}  # a worker process's env and job


def _worker_init(cfg: CollectConfig, replays: list[Path] | None) -> None:
    keep_freed_memory()  # a spawned worker starts with glibc's defaults
    # Mesa's software renderer (llvmpipe) draws with as many threads as there are cores: N workers would
    # each start that many. A worker's share of the cores, set before its GL context exists.
    os.environ.setdefault("LP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // cfg.workers)))
    _WORKER.update(env=make_env(cfg), cfg=cfg, replays=replays)


def _worker_attempt(k: int):
    return attempt(_WORKER["env"], _WORKER["cfg"], k, _WORKER["replays"])


def pooled_attempts(cfg: CollectConfig, first: int, stop: int, replays: list[Path] | None) -> Iterator:
    """(seed, record, error, seconds) of attempts ``first``, ``first + 1``, ... < ``stop``, in that order.

    Workers run at most two attempts each ahead of the one awaited. A worker that dies (a crash of the
    simulator, a kill) breaks its pool: a new pool reruns the awaited attempt alone, so a second death
    is that attempt's own, and after ``WORKER_RETRIES`` reruns it counts as failed (no record); then
    the look-ahead resumes. Closing the iterator shuts the pool down."""
    ctx = mp.get_context("spawn")  # fresh processes: no inherited GL contexts
    k, reruns = first, 0  # reruns: of attempt k, alone, after its pool broke
    while k < stop:
        pool = ProcessPoolExecutor(cfg.workers, ctx, initializer=_worker_init, initargs=(cfg, replays))
        pending: deque = deque()
        try:
            while k < stop:
                ahead = 1 if reruns else 2 * cfg.workers
                while len(pending) < ahead and k + len(pending) < stop:
                    with children_ignore_sigint():  # a submit may start a worker: Ctrl-C is the parent's
                        pending.append(pool.submit(_worker_attempt, k + len(pending)))
                try:
                    result = pending.popleft().result()
                except BrokenProcessPool:
                    if reruns < WORKER_RETRIES:
                        reruns += 1
                        break  # a new pool reruns attempt k alone
                    seed = (
                        cfg.seed + k if replays is None else read_episode(replays[k], load_images=False).seed
                    )
                    print(
                        f"collect: attempt {k} (seed {seed}) killed its worker; counted failed",
                        file=sys.stderr,
                    )
                    result = (seed, None, WORKER_DIED, 0.0)
                k, reruns = k + 1, 0
                yield result
        except KeyboardInterrupt:  # the workers ignore it: end them now, not after their attempts
            stop_processes(list(pool._processes.values()))  # (the executor's own table of its processes)
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
