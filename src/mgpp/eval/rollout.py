"""Closed-loop evaluation as RLBench2 does it: the policy acts through the keyframe executor until the task
succeeds or the keyframe-step budget is spent; an executor failure ends the episode as a failure.

Results go to OUT/eval_info.json (LeRobot-style: per-episode entries with seeds, aggregated `pc_success`
per task and overall). Each finished episode is also appended to OUT/episodes.jsonl, so an interrupted
evaluation rerun with the same arguments skips the episodes it already has. Episodes run in this process,
in ``workers`` local processes, or as tasks on a Ray cluster (`rollout_ray`); this process alone writes
OUT in every case.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mgpp.errors import UserError
from mgpp.fileio import atomic_write, atomic_write_json, naming, writer_lock
from mgpp.geometry.voxel import voxel_extent
from mgpp.models.decoding import (
    LEGACY_POLICY_KEYS,
    Decoder,
    DecodingConfig,
    recommended_decoding,
    with_overrides,
)
from mgpp.sim.splits import eval_split
from mgpp.sim.types import ARMS, Observation

log = logging.getLogger(__name__)

MAX_STEPS = 25  # keyframe steps per episode (RLBench2)
EPISODES = 25  # episodes per task (RLBench2)
START_SEED = 1000  # first evaluation seed; collection starts at 0, so defaults never overlap
# `mgpp eval`'s decoding flags -> the `DecodingConfig` field each overrides
DECODING_FLAGS = {"min_arm_separation": "min_arm_separation", "keep_arm_order": "arm_order_gap",
                  "avoid_noop": "avoid_repeated_noop"}  # fmt: skip


@dataclass
class EvalConfig:
    checkpoint: str  # RUN, RUN/checkpoints, RUN/checkpoints/last or RUN/checkpoints/<step>
    tasks: list[str]  # tasks to evaluate (need not be the training tasks)
    out: str  # folder for eval_info.json, episodes.jsonl, videos/
    episodes: int = EPISODES  # episodes per task
    start_seed: int = START_SEED  # episode i of a task uses seed start_seed + i
    max_steps: int = MAX_STEPS  # keyframe actions per episode before it counts as a failure
    video: bool = False  # write videos/<task>_<index>_seed<seed>.mp4 per episode
    video_cameras: tuple[str, ...] = ("front",)  # cameras side by side in the video
    video_every: int = 2  # control steps between video frames
    trace: bool = False  # write traces/<task>_<index>_seed<seed>.json: each keyframe step's decoded action
    # per arm (target, gripper, collisions), where the arm was before it and the executor's outcome
    workers: int = 1  # parallel episode processes
    device: str = "cpu"  # where the policy runs: cpu, cuda, cuda:N or auto (cuda if available)
    ray: str | None = None  # episodes as tasks on this Ray cluster (`rollout_ray`; "" = Ray finds it) instead
    # of `workers` processes here; None: on this machine
    ray_cpus: int = 1  # CPUs each Ray task reserves (torch and the renderer use as many threads)
    ray_gpus: float = 0.25  # share of a GPU each Ray task reserves when the policy runs on CUDA
    # Decoding overrides (`mgpp.models.decoding.DecodingConfig`); None = the checkpoint's recommended value
    min_arm_separation: float | None = None  # metres between the arms' targets, at least; 0 = off
    keep_arm_order: float | None = None  # metres the left arm's target lies on the +y side of the right
    # arm's, at least (decoding.arm_order_gap); 0 = off
    avoid_noop: bool | None = None  # decode again a second no-op in a row (decoding.avoid_repeated_noop)
    decoding: dict[str, Any] | None = None  # the resolved DecodingConfig every worker decodes with (set by
    # `evaluate`)


@dataclass
class EpisodeResult:
    task: str
    index: int  # episode index within the task
    seed: int
    success: bool
    steps: int  # keyframe actions taken
    failure: str | None  # why it failed (executor error or step budget); None on success
    seconds: float
    inference_s: float  # building inputs + policy forward
    simulation_s: float  # executor (physics and control)
    rendering_s: float  # camera images for the policy (and video frames)
    video: str | None = None
    trace: str | None = None  # path of the per-step trace (`EvalConfig.trace`)
    # the episode raised inside mgpp (a bug, not a policy failure): left out of pc_success, rerun next time
    crashed: bool = False


def load_agent(checkpoint: str | Path, device: str = "cpu") -> tuple[Any, dict, Path, int]:
    """(agent in eval mode, the run's full config dict, checkpoint folder, its training step)."""
    from mgpp.models.configuration_mgpp import run_agent_config
    from mgpp.models.modeling_mgpp import MGPPAgent
    from mgpp.train.checkpoint import load_checkpoint, read_config, resolve_checkpoint

    path = resolve_checkpoint(Path(checkpoint))
    full = read_config(path)
    agent = MGPPAgent(run_agent_config(full, path / "config.json"))  # types checked: one line naming the key
    state = load_checkpoint(path, agent, restore_rng=False)
    return agent.to(device).eval(), full, path, int(state["step"])


def resolve_decoding(full_config: dict, cfg: EvalConfig) -> DecodingConfig:
    """The checkpoint's recommended decoding with ``cfg``'s flag overrides (`DECODING_FLAGS`)."""
    overrides = {field: getattr(cfg, flag) for flag, field in DECODING_FLAGS.items()}
    return with_overrides(recommended_decoding(full_config), **overrides)


def check_seeds(full_config: dict, tasks: Sequence[str], start_seed: int, episodes: int) -> None:
    """Refuse evaluation seeds that were training demos of the same task (they would measure recall); warn
    about a task the checkpoint never trained on."""
    if not (full_config.get("dataset") or {}).get("tasks"):
        log.warning("checkpoint config lists no training seeds; cannot check evaluation seeds for overlap")
    trained = (full_config.get("dataset") or {}).get("tasks", {})
    untrained = [t for t in tasks if trained and t not in trained]
    if untrained:  # allowed (transfer), but said: a rate there is not the task's learned one
        log.warning(
            "the checkpoint was never trained on %s (its demos: %s); a success rate there measures transfer",
            ", ".join(untrained), ", ".join(sorted(trained)),
        )  # fmt: skip
    for task in tasks:  # the training seeds inside the evaluation range: memory of the demos, not the range
        used = {s for s in trained.get(task, {}).get("seeds", []) if start_seed <= s < start_seed + episodes}
        if used:
            hi = max(trained[task]["seeds"])
            raise UserError(
                f"evaluation seeds {start_seed}..{start_seed + episodes - 1} of {task} overlap its "
                f"{len(trained[task]['seeds'])} training demos' seeds ({len(used)} shared, e.g. {min(used)}); "
                f"use --start-seed {hi + 1} or higher"
            )


class _Video:
    def __init__(self, env: Any, cameras: Sequence[str], every: int) -> None:
        self.env, self.cameras, self.every = env, list(cameras), max(1, every)
        self.frames: list[np.ndarray] = []
        self.seconds = 0.0

    def grab(self) -> None:
        t = time.perf_counter()
        frames = self.env.renderer.render(self.env.env.sim.data._data, self.cameras, segmentation=False)
        self.frames.append(np.concatenate([frames[c].rgb for c in self.cameras], axis=1))
        self.seconds += time.perf_counter() - t

    def on_control_step(self) -> None:
        if self.env.t % self.every == 0:
            self.grab()

    def write(self, path: Path, fps: int = 20) -> None:
        import imageio.v2 as iio

        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.stem + ".tmp.mp4")
        with iio.get_writer(tmp, fps=fps, codec="libx264", macro_block_size=1, quality=7) as w:
            for f in self.frames:
                w.append_data(f)
        os.replace(tmp, path)


def observation_batch(
    obs: Observation,
    instruction: str,
    actions_taken: int,  # keyframe actions executed so far in this episode (PerAct2's time feature)
    cameras: tuple[str, ...] | list[str],
) -> dict[str, Any]:
    """A live simulator observation as a collated batch of one, in `SampleDataset`'s layout (for
    `build_inputs`, the agent's `act` and the decoder)."""
    from mgpp.data.samples import keyframe_time

    missing = [c for c in cameras if c not in obs.cameras]
    if missing:
        raise UserError(f"inputs: observation has no camera(s) {missing}; has {sorted(obs.cameras)}")
    frames = {
        c: {
            "rgb": torch.from_numpy(np.ascontiguousarray(obs.cameras[c].rgb))[None],
            "depth": torch.from_numpy(np.asarray(obs.cameras[c].depth, np.float32))[None],
            "intrinsics": torch.from_numpy(np.asarray(obs.cameras[c].intrinsics, np.float32))[None],
            "extrinsics": torch.from_numpy(np.asarray(obs.cameras[c].extrinsics, np.float32))[None],
        }
        for c in cameras
    }
    time = keyframe_time(actions_taken)
    proprio = np.stack(
        [
            np.r_[obs.arms[a].gripper_open, np.asarray(obs.arms[a].finger_joints, np.float32), time]
            for a in ARMS
        ]
    ).astype(np.float32)
    pose = {
        "pos": np.stack([obs.arms[a].eef_pos for a in ARMS]).astype(np.float32),
        "quat": np.stack([obs.arms[a].eef_quat for a in ARMS]).astype(np.float32),
    }
    return {
        "instruction": [instruction],
        "obs": frames,
        "proprio": torch.from_numpy(proprio)[None],  # [1, 2, 4]
        "pose": {k: torch.from_numpy(v)[None] for k, v in pose.items()},
    }


def run_episode(
    agent: Any,
    language: Any,
    env: Any,
    seed: int,
    index: int,
    max_steps: int = MAX_STEPS,
    video_path: Path | None = None,
    video_cameras: Sequence[str] = ("front",),
    video_every: int = 2,
    trace_path: Path | None = None,  # write the per-step trace (`EvalConfig.trace`) here
    decoder: Decoder | None = None,  # None: a Decoder at the default DecodingConfig
) -> EpisodeResult:
    """One closed-loop episode; never raises for what the policy does (errors become failure reasons)."""
    from mgpp.models.inputs import build_inputs

    cfg = agent.cfg
    cams = list(dict.fromkeys((*cfg.inputs.cameras, *cfg.inputs.anchor_sources)))
    t_start = time.perf_counter()
    t_inf = t_sim = t_ren = 0.0
    t = time.perf_counter()
    obs = env.reset(seed, images=False)
    t_sim += time.perf_counter() - t
    t = time.perf_counter()
    obs.cameras = env.observe(cams, segmentation=False).cameras  # the policy reads no masks
    t_ren += time.perf_counter() - t
    instruction = env.instruction()
    video = _Video(env, video_cameras, video_every) if video_path is not None else None
    if video is not None:
        video.grab()
    decoder = decoder or Decoder()
    decoder.reset()  # a new episode: nothing of the last one's decoding carries over
    success, failure, steps = False, None, 0
    trace: list[dict[str, Any]] = []
    for k in range(max_steps):
        t = time.perf_counter()
        with torch.no_grad():
            batch = build_inputs(
                observation_batch(obs, instruction, k, cams), cfg.inputs, language, agent_device(agent)
            )
            before = dict(decoder.repairs)
            (action,) = decoder(agent, batch)
            repaired = {k: n > before.get(k, 0) for k, n in decoder.repairs.items()}
        t_inf += time.perf_counter() - t
        t, grabbed = time.perf_counter(), video.seconds if video else 0.0
        res = env.step(action, on_control_step=video.on_control_step if video else None, images=False)
        in_step_video = (video.seconds - grabbed) if video else 0.0  # frames grabbed inside the control loop
        t_sim += time.perf_counter() - t - in_step_video
        steps = k + 1
        if trace_path is not None:
            trace.append(_trace_step(k, obs, action, res, repaired))
        if res.error is not None:
            failure = f"executor: {res.error}"
            break
        if res.success:
            success = True
            break
        t = time.perf_counter()
        obs = res.obs
        obs.cameras = env.observe(cams, segmentation=False).cameras  # the policy reads no masks
        t_ren += time.perf_counter() - t
    else:
        failure = f"no success within {max_steps} keyframe steps"
    if video is not None:
        video.grab()
        video.write(video_path)
        t_ren += video.seconds  # grabbing and encoding the video frames count as rendering
    if trace_path is not None:
        atomic_write_json(
            trace_path, {"task": env.task, "seed": seed, "instruction": instruction, "steps": trace}
        )
    return EpisodeResult(
        task=env.task,
        index=index,
        seed=seed,
        success=success,
        steps=steps,
        failure=failure,
        seconds=time.perf_counter() - t_start,
        inference_s=t_inf,
        simulation_s=t_sim,
        rendering_s=t_ren,
        video=str(video_path) if video_path is not None else None,
        trace=str(trace_path) if trace_path is not None else None,
    )


def _trace_step(
    k: int,
    obs: Observation,
    action: Any,
    res: Any,
    repaired: dict[str, bool] | None = None,
) -> dict[str, Any]:
    """One keyframe step of an episode trace: per arm where it was, what was decoded, what was reached;
    ``repairs`` lists the decoding repairs (`mgpp.models.decoding.REPAIRS`, and "unsatisfiable") that
    changed this step's choice."""
    arms = {}
    for a in ARMS:
        act, err = action.arms[a], res.pos_error.get(a)
        arms[a] = {
            "from": np.round(np.asarray(obs.arms[a].eef_pos, float), 4).tolist(),
            "target": np.round(np.asarray(act.pos, float), 4).tolist(),
            "quat": np.round(np.asarray(act.quat, float), 4).tolist(),
            "gripper_open": float(act.gripper_open),
            "ignore_collisions": float(act.ignore_collisions),
            "reached_error_cm": None if err is None else round(100 * float(err), 2),  # None: not measured
        }
    return {
        "step": k,
        "arms": arms,
        "error": res.error,
        "success": bool(res.success),
        "repairs": sorted(k for k, v in (repaired or {}).items() if v),
    }


def agent_device(agent: Any) -> torch.device:
    return next(agent.parameters()).device


# ---------------------------------------------------------------------------------------------- runner
_WORKER: dict[str, Any] = {}


def _worker_init(cfg: EvalConfig, resolution: int, threads: int) -> None:
    from mgpp.allocator import keep_freed_memory

    keep_freed_memory()  # a spawned worker starts with glibc's defaults
    torch.set_num_threads(threads)
    if cfg.workers > 1:  # Mesa's software renderer draws with a thread per core: a worker's share, as torch's
        os.environ.setdefault("LP_NUM_THREADS", str(threads))
    from mgpp.models.language import LanguageEncoder

    agent, _, _, _ = load_agent(cfg.checkpoint, cfg.device)
    language = LanguageEncoder.from_config(agent.cfg.language, cfg.device)
    decoder = Decoder(DecodingConfig(**cfg.decoding))
    _WORKER.update(agent=agent, language=language, envs={}, cfg=cfg, resolution=resolution, decoder=decoder)


def _worker_episode(job: tuple[str, int, int]) -> EpisodeResult:
    from mgpp.sim.env import BimanualEnv
    from mgpp.sim.types import CAMERAS

    task, index, seed = job
    cfg: EvalConfig = _WORKER["cfg"]
    envs = _WORKER["envs"]
    if task not in envs:
        envs[task] = BimanualEnv(task, resolution=_WORKER["resolution"], cameras=list(CAMERAS))
    name = f"{task}_{index:03d}_seed{seed}"
    video = Path(cfg.out) / "videos" / f"{name}.mp4" if cfg.video else None
    trace = Path(cfg.out) / "traces" / f"{name}.json" if cfg.trace else None
    try:
        return run_episode(
            _WORKER["agent"], _WORKER["language"], envs[task], seed, index, cfg.max_steps, video,
            cfg.video_cameras, cfg.video_every, trace, _WORKER["decoder"],
        )  # fmt: skip
    except UserError:  # the user's setup (no OpenGL with this MUJOCO_GL, ...): every episode would fail alike
        raise
    except Exception as e:  # noqa: BLE001 - a crash in one episode is recorded, the evaluation goes on
        log.exception("episode %s/%d (seed %d) crashed", task, index, seed)
        failure = f"crash: {type(e).__name__}: {e}"
        return EpisodeResult(task, index, seed, False, 0, failure, 0.0, 0, 0, 0, crashed=True)


def _drop_torn_tail(path: Path) -> None:
    """Cut a partial last line (a kill mid-write) so the next appended record starts on its own line; that
    episode is redone."""
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        with open(path, "r+b") as f:
            f.truncate(data.rfind(b"\n") + 1)


def _done_episodes(
    path: Path, checkpoint: str, max_steps: int, decoding: dict | None = None
) -> dict[tuple[str, int], EpisodeResult]:
    """Episodes of episodes.jsonl run with this checkpoint, step budget and ``decoding`` (a DecodingConfig
    as a dict; records from before the Decoder carry none, and are run again)."""
    decoding = asdict(DecodingConfig()) if decoding is None else decoding
    done = {}
    if not path.exists():
        return done
    _drop_torn_tail(path)
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        try:
            d = json.loads(line)
        except json.JSONDecodeError:  # a line cut by a kill: that episode is simply redone
            continue
        for k in LEGACY_POLICY_KEYS:  # records from before the Decoder held these at the top level
            d.pop(k, None)
        same = (d.pop("checkpoint", None), d.pop("max_steps", None), d.pop("decoding", None))
        if same == (checkpoint, max_steps, decoding):
            r = EpisodeResult(**d)
            if not r.crashed:  # a crashed episode is run again
                done[(r.task, r.seed)] = r
    return done


def evaluate(cfg: EvalConfig, progress: bool = True) -> dict[str, Any]:
    """Run every (task, episode), write OUT/eval_info.json, return its content."""
    from mgpp.sim.tasks import task_names

    unknown = [t for t in cfg.tasks if t not in task_names()]
    if unknown:
        raise UserError(f"unknown task(s) {unknown}; `mgpp tasks` lists them")
    repeated = sorted({t for t in cfg.tasks if cfg.tasks.count(t) > 1})
    if repeated:  # the same seeds twice would count as other episodes
        raise UserError(f"--task {', '.join(repeated)} given more than once; give each task once")
    if cfg.episodes < 1 or cfg.max_steps < 1 or cfg.workers < 1:
        raise UserError("episodes, max_steps and workers must all be >= 1")
    if Path(cfg.out).exists() and not Path(cfg.out).is_dir():
        raise UserError(f"--out {cfg.out} is a file, not a folder")
    # one evaluation per folder (a second would run every episode again); a killed one never blocks. A
    # refused --ray address leaves no folder behind (writer_lock removes it)
    with writer_lock(cfg.out, "eval"), contextlib.ExitStack() as cluster:
        if cfg.ray is not None:
            from mgpp.cluster import ray_session

            cluster.enter_context(ray_session(cfg.ray))
        return _evaluate_locked(cfg, progress)


def _evaluate_locked(cfg: EvalConfig, progress: bool) -> dict[str, Any]:
    from mgpp.train.distributed import pick_device

    if cfg.ray is None:
        device = str(pick_device(cfg.device))  # refused here, once, if CUDA is asked for and absent
    else:  # the cluster's GPUs count, not this machine's
        from mgpp.eval.rollout_ray import ray_device

        device = ray_device(cfg)
    agent, full, ckpt, step = load_agent(cfg.checkpoint, "cpu")
    decoding = resolve_decoding(full, cfg)
    S = agent.cfg.inputs.voxel_size
    try:
        decoding.check(voxel_extent(agent.cfg.inputs.bounds, S), S)
    except ValueError as e:
        raise UserError(str(e)) from None
    decoding = asdict(decoding)  # what every worker decodes with
    eval_split(cfg.start_seed, cfg.episodes)  # refuses demonstration seeds and mixed ranges
    check_seeds(full, cfg.tasks, cfg.start_seed, cfg.episodes)
    resolution = int((full.get("dataset") or {}).get("resolution") or 128)
    # workers load exactly this folder, on the resolved device
    cfg = EvalConfig(**{**asdict(cfg), "checkpoint": str(ckpt), "device": device, "decoding": decoding})
    out = Path(cfg.out)
    log_path = out / "episodes.jsonl"
    done = _done_episodes(log_path, str(ckpt), cfg.max_steps, decoding)
    jobs = [
        (task, i, cfg.start_seed + i)
        for task in cfg.tasks
        for i in range(cfg.episodes)
        if (task, cfg.start_seed + i) not in done
    ]
    results = [
        done[(t, cfg.start_seed + i)]
        for t in cfg.tasks
        for i in range(cfg.episodes)
        if (t, cfg.start_seed + i) in done
    ]
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="eval", unit="episode", dynamic_ncols=True)
    cfg = replace(cfg, workers=max(1, min(cfg.workers, len(jobs))))  # no idle worker processes
    threads = max(1, (os.cpu_count() or 1) // cfg.workers)
    with open(log_path, "a") as log_file:

        def record(r: EpisodeResult) -> None:
            results.append(r)
            line = {**asdict(r), "checkpoint": str(ckpt), "max_steps": cfg.max_steps, "decoding": decoding}
            with naming(log_path):  # a full disk: one line naming the log, not a traceback
                log_file.write(json.dumps(line) + "\n")
                log_file.flush()
            if bar is not None:
                n_ok, n_crashed = sum(x.success for x in results), sum(x.crashed for x in results)
                bar.update(1)
                shown = {"success": f"{n_ok}/{len(results) - n_crashed}"}
                if n_crashed:
                    shown["crashed"] = n_crashed
                bar.set_postfix(shown, refresh=False)

        if cfg.ray is not None:  # the cluster's workers run the episodes; this process writes every file
            from mgpp.eval.rollout_ray import ray_episodes

            for r, files in ray_episodes(cfg, resolution, jobs):
                for name, data in files.items():  # videos/..., traces/...: before the episode is logged
                    atomic_write(out / name, data)
                record(r)
        elif cfg.workers == 1:
            _worker_init(cfg, resolution, torch.get_num_threads())
            try:
                for job in jobs:
                    record(_worker_episode(job))
            finally:
                for env in _WORKER.get("envs", {}).values():
                    env.close()
                _WORKER.clear()
        else:  # processes here that a dead worker loses nothing to
            from mgpp.eval.rollout_pool import pooled_episodes

            for r in pooled_episodes(cfg, resolution, threads, jobs):
                record(r)
    if bar is not None:
        bar.close()
    from mgpp.train.checkpoint import training_record

    info = eval_info(results, cfg, full, str(ckpt), step, time.perf_counter() - t0, training_record(ckpt))
    atomic_write_json(out / "eval_info.json", info)
    return info


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate, in percent (sound at 0 and n successes, unlike the
    normal approximation); (0, 100) for n = 0."""
    if n == 0:
        return 0.0, 100.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return 100.0 * max(0.0, centre - half), 100.0 * min(1.0, centre + half)


def _rates(rs: list[EpisodeResult]) -> dict[str, Any]:
    n, ok = len(rs), sum(r.success for r in rs)
    return {
        "pc_success": 100.0 * ok / max(n, 1),
        "ci95": list(wilson_interval(ok, n)),
        "n_episodes": n,
        "successes": ok,
        "failures": n - ok,
        "crashed": sum(r.crashed for r in rs),
    }


def eval_info(
    results: list[EpisodeResult],
    cfg: EvalConfig,
    full: dict,
    checkpoint: str,
    step: int,
    seconds: float,
    training: dict | None = None,
) -> dict[str, Any]:
    """LeRobot-style summary. A crashed episode (an exception inside mgpp, not a policy failure) counts as
    a failure in `pc_success`, and apart in `crashed`; leaving it out could only raise the rate."""
    results = sorted(results, key=lambda r: (cfg.tasks.index(r.task), r.index))
    ran = [r for r in results if not r.crashed]
    per_task = {}
    for task in cfg.tasks:
        rs = [r for r in results if r.task == task]
        per_task[task] = {
            **_rates(rs),
            "mean_steps": float(np.mean([r.steps for r in ok]))
            if (ok := [r for r in rs if not r.crashed])
            else 0.0,
            "eval_s": float(sum(r.seconds for r in rs)),
            "seeds": [r.seed for r in rs],
        }
    n = len(ran)
    return {
        "checkpoint": checkpoint,
        "step": step,
        "method": full["agent"]["method"],
        "preset": full["agent"].get("preset"),
        "train_seed": full.get("train", {}).get("seed"),
        "split": eval_split(cfg.start_seed, cfg.episodes),
        "max_steps": cfg.max_steps,
        "decoding": cfg.decoding,
        "start_seed": cfg.start_seed,
        "per_task": per_task,
        "aggregated": {
            **_rates(results),
            "eval_s": seconds,
            "mean_inference_s": float(np.mean([r.inference_s for r in ran])) if n else 0.0,
            "mean_simulation_s": float(np.mean([r.simulation_s for r in ran])) if n else 0.0,
            "mean_rendering_s": float(np.mean([r.rendering_s for r in ran])) if n else 0.0,
        },
        "per_episode": [asdict(r) for r in results],
        "eval_config": asdict(cfg),
        "config": full,
        "training": training,  # the commands and training seconds that made the checkpoint
    }
