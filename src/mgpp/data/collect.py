"""Expert demonstration collection: seeded, resumable, one atomic HDF5 file per kept episode.

The dense trajectory is recorded cheaply (proprioception and the MuJoCo state per control step); only
after the episode, when the keyframes are known, are the stored frames (keyframes plus every 10th
control step) re-rendered by restoring their states. So no camera is rendered for frames nobody keeps.

Resuming: attempts are made with seeds ``seed, seed + 1, ...``; the manifest records every attempt,
so a rerun of the same command continues with the next untried seed and ends with exactly N kept
episodes. A file that was renamed into place but not yet entered in the manifest is adopted.

``replay_from``: instead of the expert, each attempt replays the next demo of another dataset, its
action keyframes discretized as a policy's, through the keyframe executor (`mgpp.data.replayed`), from
that demo's seed and variation. Its keyframes are where the executor observed again, and only those
frames are stored: the states a closed-loop policy that predicts the right bins is asked from.

Attempts run here, in a pool of local processes (`collect_pool`, ``workers``) or as tasks on a Ray cluster
(`collect_ray`, ``ray``); this process is the folder's one writer in every case and stores them in order.
"""

from __future__ import annotations

import contextlib
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mgpp.data.dataset import (
    EPISODES,
    episode_entry,
    episode_path,
    leftover_tmp_files,
    load_manifest,
    manifest_disagreements,
    write_manifest,
)
from mgpp.data.episode import (
    SCHEMA_VERSION,
    EpisodeError,
    EpisodeRecord,
    dense_from_observations,
    read_episode,
    validate_episode,
    write_episode,
)
from mgpp.data.keyframes import discover_keyframes, stored_frame_indices, waypoint_keyframes
from mgpp.errors import UserError
from mgpp.fileio import writer_lock
from mgpp.geometry.voxel import CPU_VOXEL_SIZE, SCENE_BOUNDS
from mgpp.sim.splits import SPLITS, check_demo_seeds
from mgpp.sim.types import ARMS, CAMERAS

_ACTIVE_ARM = {"right": 0, "left": 1, "both": 2}
FAILED = "failed"  # folder for failed attempts kept with --keep-failed
REJECTED = "rejected"  # episode files found outside the manifest that could not be adopted
WORKER_DIED = "the worker process running this attempt died"  # the error of an attempt that killed its
# worker on every try (`collect_pool`, `collect_ray`)
KEYFRAME_RULE = "pauses"  # the manifest's name for expert demos' keyframes (PerAct2's `discover_keyframes`);
# "waypoints": the waypoint ends, a replay's (and expert demos' while that rule was tried: not mixed in)


def _keyframe_rule(cfg: CollectConfig) -> str:
    """What the manifest says keys this collection's frames (`record_episode`)."""
    return KEYFRAME_RULE if cfg.replay_from is None else "waypoints"


@dataclass
class CollectConfig:
    task: str
    episodes: int  # successful demos to keep
    out: Path
    seed: int = 0  # first attempt's seed; attempt k uses seed + k
    resolution: int = 128  # square images
    cameras: tuple[str, ...] = CAMERAS
    keep_failed: bool = False  # also store failed attempts, under failed/ (never counted as episodes)
    frame_every: int = 10  # PerAct2 demo augmentation: store every 10th control step besides keyframes
    max_attempts_factor: int = 3  # give up after episodes * factor + 5 attempts (an expert that fails a lot)
    fast_render: bool = True  # decimated meshes, no shadows/MSAA
    expert_jitter: float = 0.0  # metres of DART-style noise on the expert's tolerant waypoints (0 = exact)
    progress: bool = True
    replay_from: Path | None = None  # a dataset of this task whose demos are replayed instead of the expert
    voxel_size: int = CPU_VOXEL_SIZE  # replay_from: grid side the replayed actions are discretized at
    bounds: tuple[float, ...] = SCENE_BOUNDS  # replay_from: that grid's bounds
    workers: int = 1  # episode processes (`collect_pool`); attempts are still stored in attempt order, so
    # the dataset is the one a single process collects
    ray: str | None = None  # attempts as tasks on this Ray cluster (`collect_ray`; "" = Ray finds it), not
    # `workers`; stored in attempt order all the same. None: on this machine
    ray_cpus: int = 1  # CPUs each Ray task reserves (its env renders with as many threads)


def record_episode(
    env, seed: int, frame_every: int = 10, replay: tuple[int, list] | None = None
) -> tuple[EpisodeRecord, str | None]:
    """Run the task expert from `seed` and return the episode (images rendered at stored frames only).

    ``replay`` (variation, BimanualActions): send those keyframe actions instead (`run_replay`); the
    keyframes are then the steps where the executor observed again (`waypoint_keyframes`), and only they
    (and step 0) are stored, whatever ``frame_every``."""
    from mgpp.data.replayed import run_replay
    from mgpp.sim.experts import run_expert

    env.reset(seed, variation=None if replay is None else replay[0], images=False)
    observations = [env.observe([])]
    states = [env.sim_state()]

    def on_step() -> None:
        observations.append(env.observe([]))
        states.append(env.sim_state())

    run = run_expert(env, on_step) if replay is None else run_replay(env, replay[1], on_step)
    dense = dense_from_observations(observations, np.stack(states))
    if replay is None:
        keyframes = discover_keyframes(dense["gripper_open"], dense["joint_vel"])
        stored = stored_frame_indices(len(observations), keyframes, every=frame_every)
    else:
        keyframes = waypoint_keyframes(run.reached_steps)
        stored = [0, *keyframes]
    frames: dict[str, dict[str, list]] = {cam: {} for cam in env.cameras}
    for i in stored:
        env.set_sim_state(states[i])
        for cam, f in env.observe().cameras.items():
            for name in ("rgb", "depth", "seg", "intrinsics", "extrinsics"):
                frames[cam].setdefault(name, []).append(getattr(f, name))
    waypoints = _waypoint_arrays(run)
    rec = EpisodeRecord(
        task=env.task,
        seed=int(seed),
        variation=env.variation,
        instruction=env.instruction(),
        success=bool(run.success),
        resolution=env.resolution,
        cameras=list(env.cameras),
        dense=dense,
        keyframes=np.array(keyframes, np.int64),
        frame_index=np.array(stored, np.int64),
        frames={cam: {k: np.stack(v) for k, v in fields.items()} for cam, fields in frames.items()},
        waypoints=waypoints,
        instance_names=dict(env.instance_names),
        roles={"stabilizing": env.info.stabilizing_arm, "acting": env.info.acting_arm},
        replayed=replay is not None,
    )
    return rec, run.error


def _waypoint_arrays(run) -> dict[str, np.ndarray]:
    def per_arm(field: str, width: tuple[int, ...]) -> np.ndarray:
        rows = [[getattr(wp.action.arms[a], field) for a in ARMS] for wp in run.waypoints]
        return np.array(rows, np.float64).reshape(-1, 2, *width)

    return {
        "arm_pos": per_arm("pos", (3,)),
        "arm_quat": per_arm("quat", (4,)),
        "gripper_open": per_arm("gripper_open", ()),
        "ignore_collisions": per_arm("ignore_collisions", ()),
        "active_arm": np.array([_ACTIVE_ARM[wp.arm] for wp in run.waypoints], np.int8),
        "reached_step": np.array(run.reached_steps, np.int64),
    }


def _new_manifest(cfg: CollectConfig, env) -> dict:
    info = env.info
    variations = []
    for v in range(info.variations):
        env.env.set_variation(v)
        variations.append(env.env.instruction())
    return {
        "schema_version": SCHEMA_VERSION,
        "task": cfg.task,
        "cameras": list(cfg.cameras),
        "resolution": cfg.resolution,
        "instruction_variations": variations,
        "roles": {"stabilizing": info.stabilizing_arm, "acting": info.acting_arm},
        "episodes": [],
        "attempts": [],  # every expert attempt: seed, success, error (failed ones are not stored)
        "first_seed": cfg.seed,
        "expert_jitter": cfg.expert_jitter,
        "replayed_from": _replay_source(cfg),
        "keyframe_rule": _keyframe_rule(cfg),
    }


def _replay_source(cfg: CollectConfig) -> dict | None:
    """What the manifest records of ``replay_from`` (None for expert demos)."""
    if cfg.replay_from is None:
        return None
    return {
        "data": str(Path(cfg.replay_from).resolve()),
        "voxel_size": cfg.voxel_size,
        "bounds": list(cfg.bounds),
    }


def _check_compatible(manifest: dict, cfg: CollectConfig, out: Path) -> None:
    want = {
        "task": cfg.task,
        "resolution": cfg.resolution,
        "cameras": list(cfg.cameras),
        "expert_jitter": cfg.expert_jitter,
        "replayed_from": _replay_source(cfg),
        "keyframe_rule": _keyframe_rule(cfg),
    }
    # older datasets: exact expert demos, keyframes by PerAct2's heuristic
    held = {"expert_jitter": 0.0, "replayed_from": None, "keyframe_rule": _keyframe_rule(cfg), **manifest}
    for key, value in want.items():
        if held[key] != value:
            raise UserError(
                f"{out}: holds {key}={held[key]!r} but this collection asks for {value!r}; use another --out"
            )
    if cfg.replay_from is None and manifest.get("first_seed", cfg.seed) != cfg.seed:
        raise UserError(
            f"{out}: was collected from --seed {manifest['first_seed']}, not {cfg.seed}; "
            "resume with the same seed or use another --out"
        )


def _foreign(rec: EpisodeRecord, manifest: dict) -> str | None:
    """Why an episode file does not belong to this dataset (None if it does)."""
    diffs = manifest_disagreements(rec, manifest)
    if diffs:
        return "; ".join(diffs)
    if any(e["seed"] == rec.seed for e in manifest["episodes"]):
        return f"seed {rec.seed} is already an episode of the dataset"
    return None


def _free_name(folder: Path, name: str) -> Path:
    """``folder/name``, or ``folder/<stem>.1<suffix>``, ``.2``, ... if taken: a file set aside never
    replaces one set aside before (the collection holds the folder's lock, so no one else adds any)."""
    path, k = folder / name, 0
    while path.exists() or path.is_symlink():
        k += 1
        path = folder / f"{Path(name).stem}.{k}{Path(name).suffix}"
    return path


def _adopt_orphans(out: Path, manifest: dict) -> None:
    """Enter episode files that were written but not yet listed (killed between rename and manifest)."""
    listed = {e["file"] for e in manifest["episodes"]}
    for path in sorted((out / EPISODES).glob("episode_*.h5")):
        rel = f"{EPISODES}/{path.name}"
        if rel in listed:
            continue
        index = len(manifest["episodes"])
        try:
            validate_episode(path)
            rec = read_episode(path, load_images=False)
            problem = _foreign(rec, manifest) or (
                None if path == episode_path(out, index) else f"expected {episode_path(out, index).name}"
            )
        except EpisodeError as e:
            rec, problem = None, str(e)
        if problem is not None:  # only the next index can be an interrupted run's orphan: set others aside
            (out / REJECTED).mkdir(exist_ok=True)
            moved = _free_name(out / REJECTED, path.name)
            path.rename(moved)
            print(f"collect: moved {path} to {REJECTED}/{moved.name} ({problem})", file=sys.stderr)
            continue
        manifest["episodes"].append(episode_entry(index, rec))
        if all(a["seed"] != rec.seed for a in manifest["attempts"]):
            manifest["attempts"].append({"seed": rec.seed, "success": rec.success, "error": None})


def _replay_demos(cfg: CollectConfig) -> list[Path]:
    """The episode files of ``cfg.replay_from``'s demos, in order (one attempt each)."""
    from mgpp.data.dataset import listed_files

    src = Path(cfg.replay_from)
    manifest = load_manifest(src)
    if manifest["task"] != cfg.task:
        raise UserError(f"collect: --replay-from {src} holds {manifest['task']} demos, not {cfg.task}")
    return [path for _, path in listed_files(src, manifest)]  # a demo listed twice is refused


def make_env(cfg: CollectConfig):
    from mgpp.sim.env import BimanualEnv

    return BimanualEnv(
        cfg.task,
        resolution=cfg.resolution,
        cameras=cfg.cameras,
        fast_render=cfg.fast_render,
        expert_jitter=cfg.expert_jitter,
    )


def attempt(env, cfg: CollectConfig, k: int, replays: list[Path] | None):
    """Attempt ``k``: the expert from seed ``cfg.seed + k``, or the k-th demo of ``replays`` replayed.
    Returns (seed, record, error, seconds)."""
    t0 = time.time()
    demo = None if replays is None else read_episode(replays[k], load_images=False)
    seed, rec, error, _ = run_attempt(env, cfg, k, demo)
    return seed, rec, error, time.time() - t0


def run_attempt(env, cfg: CollectConfig, k: int, demo: EpisodeRecord | None):
    """`attempt` with its replayed demo already read (None: the expert from seed ``cfg.seed + k``): the body
    of a Ray task, whose node may not see the demo's file."""
    from mgpp.data.replayed import replay_actions

    t0 = time.time()
    if demo is None:
        seed = cfg.seed + k
        rec, error = record_episode(env, seed, cfg.frame_every)
    else:
        seed, actions = demo.seed, replay_actions(demo, True, cfg.voxel_size, cfg.bounds)
        rec, error = record_episode(env, seed, replay=(demo.variation, actions))
    return seed, rec, error, time.time() - t0


def _too_few(cfg: CollectConfig, manifest: dict) -> None:
    """Every allowed attempt is made and the dataset is still short: say why, in one line."""
    tried, kept = len(manifest["attempts"]), len(manifest["episodes"])
    if cfg.replay_from is not None:
        raise UserError(
            f"{cfg.task}: {kept} of {tried} replayed demos of {cfg.replay_from} "
            f"succeeded, fewer than --episodes {cfg.episodes} (the failures are in the manifest)"
        )
    if cfg.seed + tried >= SPLITS["demo"].stop:
        raise UserError(
            f"{cfg.task}: only {kept} successful demos in {tried} attempts, and seed {cfg.seed + tried} would be "
            f"an evaluation seed (demonstrations use {SPLITS['demo'].start}-{SPLITS['demo'].stop - 1}); "
            "collect from a lower --seed"
        )
    raise UserError(
        f"{cfg.task}: only {kept} successful demos in {tried} attempts; the expert fails too often"
    )


def collect(cfg: CollectConfig) -> dict:
    """Collect until `cfg.episodes` episodes are stored; returns the manifest. Safe to rerun; a second
    collection on the same folder raises DatasetBusy at once (one writer per folder)."""
    if cfg.episodes < 1:
        raise UserError(f"collect: --episodes must be >= 1, got {cfg.episodes}")
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"collect: --out {out} is a file, not a dataset folder")
    if cfg.replay_from is None:
        check_demo_seeds(cfg.seed)  # before the simulator starts: a bad --seed fails at once
    with writer_lock(out, "collect"), contextlib.ExitStack() as cluster:  # one writer per folder; a killed
        # one never blocks. A refused --ray address leaves no folder behind (writer_lock removes it)
        if cfg.ray is not None:
            from mgpp.cluster import ray_session

            cluster.enter_context(ray_session(cfg.ray))
        return _collect_locked(cfg, out)


def _collect_locked(cfg: CollectConfig, out: Path) -> dict:
    for tmp in leftover_tmp_files(out):  # leftovers of a killed write: the episode is simply redone
        tmp.unlink(missing_ok=True)
    env = make_env(cfg)  # first: a refused setting (--resolution 5) leaves no folder behind (writer_lock)
    try:
        (out / EPISODES).mkdir(parents=True, exist_ok=True)
        if (out / "manifest.json").exists():
            manifest = load_manifest(out)
            _check_compatible(manifest, cfg, out)
        else:
            manifest = _new_manifest(cfg, env)
        _adopt_orphans(out, manifest)
        write_manifest(out, manifest)
        replays = _replay_demos(cfg) if cfg.replay_from is not None else None
        if replays is None:  # the expert's attempts stay within the demonstration seeds (sim.splits)
            max_attempts = min(cfg.episodes * cfg.max_attempts_factor + 5, check_demo_seeds(cfg.seed))
        else:
            max_attempts = len(replays)
        bar = tqdm(
            total=cfg.episodes,
            initial=min(len(manifest["episodes"]), cfg.episodes),
            desc=f"collect {cfg.task}",
            unit="ep",
            disable=not cfg.progress,
        )
        first = len(manifest["attempts"])
        if cfg.ray is not None:  # the cluster's workers attempt; this process stays the one writer
            from mgpp.data.collect_ray import ray_attempts

            attempts = ray_attempts(
                cfg, first, max_attempts, replays, cfg.episodes - len(manifest["episodes"])
            )
        elif min(cfg.workers, cfg.episodes - len(manifest["episodes"])) <= 1:  # a pool for one: slower
            attempts = (attempt(env, cfg, k, replays) for k in range(first, max_attempts))
        else:
            from mgpp.data.collect_pool import pooled_attempts

            attempts = pooled_attempts(cfg, first, max_attempts, replays)
        try:
            while len(manifest["episodes"]) < cfg.episodes:
                result = next(attempts, None)
                if result is None:
                    _too_few(cfg, manifest)
                seed, rec, error, seconds = result
                ok = rec is not None and rec.success
                if ok:
                    index = len(manifest["episodes"])
                    write_episode(episode_path(out, index), rec)
                    manifest["episodes"].append(episode_entry(index, rec))
                elif cfg.keep_failed and rec is not None:  # kept for inspection, outside the episode index
                    (out / FAILED).mkdir(exist_ok=True)
                    write_episode(out / FAILED / f"seed_{seed:06d}.h5", rec)
                manifest["attempts"].append(
                    {"seed": seed, "success": ok, "error": error, "seconds": round(seconds, 2)}
                )
                write_manifest(out, manifest)
                if ok:
                    bar.update(1)
                n_ok = sum(a["success"] for a in manifest["attempts"])
                frames = 0 if rec is None else len(rec.frame_index)
                bar.set_postfix(success=f"{n_ok}/{len(manifest['attempts'])}", frames=frames)
        finally:
            attempts.close()  # stops a pool's workers: their attempts ahead are not needed
        bar.close()
        return manifest
    finally:
        env.close()
