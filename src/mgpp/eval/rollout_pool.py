"""`mgpp eval --workers N`: episodes in N spawned processes here, none lost when a worker dies.

Each worker loads the agent once and holds one episode at a time. A worker that dies (a simulator crash, a
kill, the OOM killer) breaks its pool, and which episode killed it is unknown: the episodes in flight then
are rerun, each alone in a fresh one-worker pool, so a death there is that episode's own; after
`WORKER_RETRIES` such reruns it is recorded as crashed (a failure, rerun the same command to retry it, as a
Ray worker's death is: eval/rollout_ray.py). The rest go on in a new pool.
"""

from __future__ import annotations

import multiprocessing as mp
import sys
from collections import deque
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool

from mgpp.cluster import WORKER_RETRIES
from mgpp.eval.rollout import _WORKER, EpisodeResult, EvalConfig, _worker_episode, _worker_init
from mgpp.processes import children_ignore_sigint, stop_processes

WORKER_DIED = "crash: the worker process running this episode died"  # an episode that killed its worker


def _pool_init(cfg: EvalConfig, resolution: int, threads: int) -> None:
    try:
        _worker_init(cfg, resolution, threads)
    except BaseException as e:  # noqa: BLE001 - raised by the worker's first episode, so the parent sees the
        _WORKER["init_error"] = e  # error itself (one line for a UserError), not a broken pool to retry


def _pool_episode(job: tuple[str, int, int]) -> EpisodeResult:
    if "init_error" in _WORKER:
        raise _WORKER["init_error"]
    return _worker_episode(job)


def _new_pool(workers: int, cfg: EvalConfig, resolution: int, threads: int) -> ProcessPoolExecutor:
    ctx = mp.get_context("spawn")  # fresh processes: no inherited GL contexts or torch threads
    return ProcessPoolExecutor(workers, ctx, initializer=_pool_init, initargs=(cfg, resolution, threads))


def pooled_episodes(
    cfg: EvalConfig, resolution: int, threads: int, jobs: list[tuple[str, int, int]]
) -> Iterator[EpisodeResult]:
    """The results of ``jobs`` (task, index, seed) in the order they finish, from ``cfg.workers`` processes
    of ``threads`` torch threads each. Closing the iterator (or a Ctrl-C) ends the workers."""
    todo = deque((job, 0) for job in jobs)  # (job, deaths alone)
    suspects: deque = deque()  # in flight when a pool broke: rerun one at a time
    while todo or suspects:
        alone = bool(suspects)
        queue, size = (deque([suspects.popleft()]), 1) if alone else (todo, cfg.workers)
        pool = _new_pool(size, cfg, resolution, threads)
        running: dict[Future, tuple] = {}
        try:
            while queue or running:
                while queue and len(running) < size:
                    item = queue.popleft()
                    with children_ignore_sigint():  # a submit may start a worker: Ctrl-C is the parent's
                        running[pool.submit(_pool_episode, item[0])] = item
                finished, _ = wait(running, return_when=FIRST_COMPLETED)
                broken = []
                for future in [*finished, *(f for f in running if f not in finished)]:
                    if future not in finished and not broken:  # still running in a pool that works
                        continue  # (once one fails, the pool fails the others promptly)
                    item = running.pop(future)
                    try:
                        result = future.result()
                    except BrokenProcessPool:
                        broken.append(item)
                        continue
                    yield result
                if broken:
                    for job, deaths in broken:
                        if not alone:
                            suspects.append((job, 0))
                        elif deaths + 1 < WORKER_RETRIES:
                            suspects.appendleft((job, deaths + 1))
                        else:
                            yield _died(job)
                    break  # a new pool goes on
        except KeyboardInterrupt:  # the workers ignore it: end them now, not after their episodes
            stop_processes(list(pool._processes.values()))  # (the executor's own table of its processes)
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def _died(job: tuple[str, int, int]) -> EpisodeResult:
    task, index, seed = job
    print(
        f"eval: episode {task}/{index} (seed {seed}) killed its worker {WORKER_RETRIES + 1} times; "
        "recorded as crashed",
        file=sys.stderr,
    )
    return EpisodeResult(task, index, seed, False, 0, WORKER_DIED, 0.0, 0, 0, 0, crashed=True)
