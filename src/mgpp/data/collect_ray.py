"""Collection attempts as Ray tasks (`mgpp collect --ray [ADDRESS]`).

Each task runs one whole attempt (`collect.run_attempt`, the local workers' body) in a worker process of
the cluster, which keeps its env for its next attempts. The records come back to the collecting process,
the folder's one writer, which stores them in attempt order as a one-process collection would: the
dataset does not depend on where or in which order the attempts ran (tests/data/test_collect_ray.py).
A replayed demo is read here and sent with its task, so no node needs to see the source dataset.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path

from mgpp.allocator import keep_freed_memory
from mgpp.cluster import LOOK_AHEAD, WorkerLost, describe_cluster, import_ray, remote, stream, task_slots
from mgpp.data.collect import WORKER_DIED, CollectConfig, make_env, run_attempt
from mgpp.data.episode import EpisodeRecord, read_episode

_WORKER: dict = {}  # a Ray worker process's env and the settings it was made with


def _env_settings(cfg: CollectConfig) -> tuple:
    """What `make_env` builds from: attempts with the same settings share a worker's env."""
    return (cfg.task, cfg.resolution, tuple(cfg.cameras), cfg.fast_render, cfg.expert_jitter)


def _collect_task(cfg: CollectConfig, k: int, demo: EpisodeRecord | None):
    """One attempt in a Ray worker: (seed, record, error, seconds), as `collect.attempt` returns them."""
    if _WORKER.get("settings") != _env_settings(cfg):
        if "env" in _WORKER:
            _WORKER.pop("env").close()
        keep_freed_memory()  # a Ray worker starts with glibc's defaults
        # Mesa's software renderer draws with a thread per core of the node: this task's share, before the
        # env's GL context exists
        os.environ["LP_NUM_THREADS"] = str(cfg.ray_cpus)
        _WORKER.update(env=make_env(cfg), settings=_env_settings(cfg))
    return run_attempt(_WORKER["env"], cfg, k, demo)


def ray_attempts(
    cfg: CollectConfig, first: int, stop: int, replays: list[Path] | None, needed: int
) -> Iterator:
    """(seed, record, error, seconds) of attempts ``first``, ``first + 1``, ... < ``stop``, in that order,
    run on the Ray cluster `collect` connected to (`mgpp.cluster.ray_session`).

    In flight: two attempts per task slot, but no more than the episodes still ``needed`` (less those
    already yielded that succeeded): a large cluster does not run attempts nobody stores. A task whose
    worker dies is rerun by Ray (`mgpp.cluster.WORKER_RETRIES` times); after that the attempt counts as
    failed, with no record, as in the local pool. Closing the iterator cancels the attempts in flight."""
    ray = import_ray()
    slots = task_slots(ray, cfg.ray_cpus)
    print(f"{describe_cluster(ray)}: {slots} attempt(s) at a time", file=sys.stderr, flush=True)
    task = remote(ray, _collect_task).options(num_cpus=cfg.ray_cpus, name=f"collect {cfg.task}")
    kept = 0

    def demo(k: int) -> EpisodeRecord | None:
        return None if replays is None else read_episode(replays[k], load_images=False)

    def submit(k: int):
        return task.remote(cfg, k, demo(k))

    def window() -> int:
        return min(LOOK_AHEAD * slots, needed - kept)

    for k, result in stream(ray, submit, range(first, stop), window, ordered=True):
        if isinstance(result, WorkerLost):
            seed = cfg.seed + k if replays is None else demo(k).seed
            print(f"collect: attempt {k} (seed {seed}) killed its worker on every try; counted failed "
                  f"({result})", file=sys.stderr)  # fmt: skip
            result = (seed, None, WORKER_DIED, 0.0)
        kept += result[1] is not None and result[1].success  # as `collect` counts a stored episode
        yield result
