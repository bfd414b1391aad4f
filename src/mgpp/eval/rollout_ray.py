"""Evaluation episodes as Ray tasks (`mgpp eval --ray [ADDRESS]`).

Each task runs one episode with the local workers' own code (`rollout._worker_init`, `_worker_episode`) in a
worker process of the cluster, which keeps its policy and envs for its next episodes. The checkpoint goes
to the cluster with the tasks (its weights, config and step file, put in Ray's object store once), so no
node needs to see this machine's files; a task's video and trace come back as bytes with its result, and
the evaluating process, the eval folder's one writer, writes them and logs the episode. An episode's
result is the one a local run gives for its seed (tests/eval/test_rollout_ray.py).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

from mgpp.cluster import LOOK_AHEAD, WorkerLost, describe_cluster, import_ray, remote, stream, task_slots
from mgpp.errors import UserError
from mgpp.eval import rollout
from mgpp.eval.rollout import EpisodeResult, EvalConfig
from mgpp.train.checkpoint import CONFIG_FILE, MODEL_FILE, STATE_DIR, STEP_FILE

# what evaluation loads of a checkpoint (`load_agent`): a release's files, without the optimizer state
SHIPPED = (CONFIG_FILE, MODEL_FILE, f"{STATE_DIR}/{STEP_FILE}")
_LOADED: dict[str, Any] = {}  # in a Ray worker: what rollout._WORKER was set up from, and where


def ray_device(cfg: EvalConfig) -> str:
    """Where the tasks' policy runs, from ``--device`` and the cluster's GPUs: cpu or cuda (Ray hands each
    task its GPU share and makes it the task's cuda device)."""
    ray = import_ray()
    gpus = ray.cluster_resources().get("GPU", 0)
    if cfg.device == "cpu" or (cfg.device == "auto" and not gpus):
        return "cpu"
    if cfg.device not in ("auto", "cuda"):
        raise UserError(f"--device {cfg.device} with --ray: Ray picks each task's GPU; give --device cuda")
    if not gpus:
        raise UserError("--device cuda: the Ray cluster has no GPU")
    if not (0 < cfg.ray_gpus <= 1 or float(cfg.ray_gpus).is_integer()):
        raise UserError(
            f"--ray-gpus must be a share in (0, 1] or a whole number of GPUs, got {cfg.ray_gpus:g}"
        )
    return "cuda"


def _checkpoint_files(folder: Path) -> dict[str, bytes]:
    return {name: (folder / name).read_bytes() for name in SHIPPED}


def _digest(files: dict[str, bytes]) -> str:
    h = hashlib.sha256()
    for name in sorted(files):
        h.update(name.encode() + b"\0" + hashlib.sha256(files[name]).digest())
    return h.hexdigest()


def _set_up(cfg: EvalConfig, resolution: int, key: str, box: list) -> None:
    """Make this worker's policy, decoder and envs for ``key`` (a new checkpoint, decoding or device)."""
    ray = import_ray()
    for env in rollout._WORKER.get("envs", {}).values():
        env.close()
    rollout._WORKER.clear()
    if "folder" in _LOADED:
        shutil.rmtree(_LOADED.pop("folder"), ignore_errors=True)
    folder = Path(tempfile.mkdtemp(prefix="mgpp-checkpoint-"))
    for name, data in ray.get(box[0]).items():  # fetched only here, once per worker and checkpoint
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(data)
    # Mesa's software renderer draws with a thread per core of the node: this task's share, set before
    # the envs' GL contexts exist (as for a local worker, with torch's threads)
    os.environ["LP_NUM_THREADS"] = str(cfg.ray_cpus)
    rollout._worker_init(replace(cfg, checkpoint=str(folder)), resolution, cfg.ray_cpus)
    _LOADED.update(key=key, folder=str(folder))


def _eval_task(cfg: EvalConfig, resolution: int, job: tuple[str, int, int], key: str, box: list):
    """One episode in a Ray worker: its EpisodeResult (paths as the evaluating process writes them) and
    its files by name under OUT (videos/..., traces/...)."""
    if _LOADED.get("key") != key:
        _set_up(cfg, resolution, key, box)
    scratch = Path(tempfile.mkdtemp(prefix="mgpp-episode-"))
    try:
        # this task's settings (steps, video, trace), its files written here first
        rollout._WORKER["cfg"] = replace(cfg, checkpoint=_LOADED["folder"], out=str(scratch))
        r = rollout._worker_episode(job)
        files = {}
        for field in ("video", "trace"):
            if getattr(r, field) is not None:
                name = Path(getattr(r, field)).relative_to(scratch).as_posix()
                files[name] = (scratch / name).read_bytes()
                r = replace(r, **{field: str(Path(cfg.out) / name)})
        return r, files
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def ray_episodes(
    cfg: EvalConfig, resolution: int, jobs: list[tuple[str, int, int]]
) -> Iterator[tuple[EpisodeResult, dict[str, bytes]]]:
    """(result, files) of each (task, index, seed) job as its episode finishes on the cluster `evaluate`
    connected to (`mgpp.cluster.ray_session`). A task whose worker dies is rerun by Ray
    (`mgpp.cluster.WORKER_RETRIES` times); an episode that kills its worker on every try is recorded as
    crashed, as one that raises is (a failure in pc_success, counted apart, retried by a rerun)."""
    if not jobs:  # every episode is in the log already
        return
    ray = import_ray()
    gpus = cfg.ray_gpus if cfg.device == "cuda" else 0.0
    slots = task_slots(ray, cfg.ray_cpus, gpus)
    print(f"{describe_cluster(ray)}: {slots} episode(s) at a time", file=sys.stderr, flush=True)
    files = _checkpoint_files(Path(cfg.checkpoint))
    key = _digest(files) + json.dumps([cfg.device, resolution, cfg.decoding, cfg.ray_cpus], sort_keys=True)
    box = [ray.put(files)]  # inside a list: a task resolves it only when it loads the policy
    task = remote(ray, _eval_task).options(num_cpus=cfg.ray_cpus, num_gpus=gpus, name="eval episode")

    def submit(job: tuple[str, int, int]):
        return task.remote(cfg, resolution, job, key, box)

    for (name, index, seed), result in stream(ray, submit, jobs, LOOK_AHEAD * slots, ordered=False):
        if isinstance(result, WorkerLost):
            print(f"eval: episode {name}/{index} (seed {seed}) killed its worker on every try ({result})",
                  file=sys.stderr)  # fmt: skip
            failure = f"crash: the worker process running this episode died ({result})"
            result = (EpisodeResult(name, index, seed, False, 0, failure, 0.0, 0, 0, 0, crashed=True), {})
        yield result
