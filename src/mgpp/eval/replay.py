"""Replay stored demos' keyframe actions through the evaluation executor: the ceiling of the action
representation.

Each episode is reset from its own seed and sent its expert keyframe actions (the targets training
uses) one keyframe step at a time, as a policy would send them, until the task succeeds or the
keyframes run out. With ``discretize`` every action first goes through the policy's representation
(`mgpp.data.replayed.replay_actions`), exactly as `mgpp.models.decoding.decode_actions` decodes a
prediction. A task whose
discretized replay fails cannot be solved by a policy that predicts the right bins.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mgpp.data.replayed import replay_actions
from mgpp.errors import UserError
from mgpp.fileio import atomic_write_json
from mgpp.geometry.voxel import CPU_VOXEL_SIZE, SCENE_BOUNDS


@dataclass
class ReplayConfig:
    data: list[str]  # dataset folders (one task each)
    out: str  # folder for replay_info.json
    discretize: bool = False  # send bin-centre actions (voxel grid + Euler bins) instead of the stored ones
    voxel_size: int = CPU_VOXEL_SIZE  # grid side for --discretize (cpu preset 50, paper 100)
    bounds: tuple[float, ...] = SCENE_BOUNDS  # the grid's bounds
    episodes: int | None = None  # first N episodes per folder; None = all
    merge_pos_m: float = 0.01  # keyframe merge distance, as training uses (data.samples.action_keyframes)


@dataclass
class ReplayEpisode:
    task: str
    seed: int
    success: bool
    steps: int  # keyframe actions sent
    failure: str | None
    seconds: float
    pos_error_cm: list[dict[str, float]] = field(default_factory=list)  # per step, per arm: reached - target
    rot_error_deg: list[dict[str, float]] = field(default_factory=list)
    target_shift_cm: list[dict[str, float]] = field(default_factory=list)  # sent - stored (discretization)


def replay_episode(env: Any, rec: Any, cfg: ReplayConfig) -> ReplayEpisode:
    from mgpp.sim.types import ARMS

    t0 = time.perf_counter()
    env.reset(rec.seed, variation=rec.variation, images=False)
    stored = replay_actions(rec, False, cfg.voxel_size, cfg.bounds, cfg.merge_pos_m)
    actions = (
        replay_actions(rec, True, cfg.voxel_size, cfg.bounds, cfg.merge_pos_m) if cfg.discretize else stored
    )
    ep = ReplayEpisode(rec.task, int(rec.seed), False, 0, None, 0.0)
    for k, (raw, action) in enumerate(zip(stored, actions, strict=True)):
        ep.target_shift_cm.append(
            {arm: 100 * float(np.linalg.norm(action.arms[arm].pos - raw.arms[arm].pos)) for arm in ARMS}
        )
        res = env.step(action, images=False)
        ep.steps = k + 1
        ep.pos_error_cm.append({a: 100 * float(v) for a, v in res.pos_error.items()})
        ep.rot_error_deg.append({a: float(v) for a, v in res.rot_error.items()})
        if res.error is not None:
            ep.failure = f"executor: {res.error}"
            break
        if res.success:
            ep.success = True
            break
    else:
        ep.failure = f"no success after all {len(actions)} keyframe actions"
    ep.seconds = time.perf_counter() - t0
    return ep


def replay(cfg: ReplayConfig, progress: bool = True) -> dict[str, Any]:
    """Replay every episode of the folders; writes OUT/replay_info.json and returns its content."""
    from mgpp.data.dataset import distinct_folders, listed_files, load_manifest
    from mgpp.data.episode import read_episode
    from mgpp.sim.env import BimanualEnv

    jobs = []
    for d in distinct_folders(cfg.data):  # nothing replayed, or counted, twice
        jobs += [path for _, path in listed_files(d, load_manifest(d))[: cfg.episodes]]
    if not jobs:
        raise UserError(f"replay: no episodes in {cfg.data}")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="replay", unit="episode", dynamic_ncols=True)
    envs: dict[str, Any] = {}
    results: list[ReplayEpisode] = []
    try:
        for path in jobs:
            rec = read_episode(path, load_images=False)
            if rec.task not in envs:
                envs[rec.task] = BimanualEnv(rec.task, resolution=rec.resolution, cameras=[])
            results.append(replay_episode(envs[rec.task], rec, cfg))
            if bar is not None:
                bar.update(1)
                bar.set_postfix(success=f"{sum(r.success for r in results)}/{len(results)}", refresh=False)
    finally:
        if bar is not None:
            bar.close()
        for env in envs.values():
            env.close()
    per_task: dict[str, Any] = {}
    for task in dict.fromkeys(r.task for r in results):
        rs = [r for r in results if r.task == task]
        shifts = [v for r in rs for s in r.target_shift_cm for v in s.values()]
        per_task[task] = {
            "pc_success": 100.0 * sum(r.success for r in rs) / len(rs),
            "n_episodes": len(rs),
            "successes": sum(r.success for r in rs),
            "failures": {r.seed: r.failure for r in rs if not r.success},
            "max_target_shift_cm": max(shifts) if shifts else 0.0,
        }
    info = {
        "config": asdict(cfg),
        "per_task": per_task,
        "overall": {
            "pc_success": 100.0 * sum(r.success for r in results) / len(results),
            "n_episodes": len(results),
        },
        "episodes": [asdict(r) for r in results],
    }
    atomic_write_json(Path(cfg.out) / "replay_info.json", info)
    return info
