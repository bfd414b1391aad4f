"""The viewer's timeline: one `ViewStep` per keyframe step, from a stored episode or an evaluation trace.

An episode's steps are where a closed-loop policy is asked to act (`mgpp.data.samples.executor_start_steps`:
the start and each settled action keyframe), each with the expert's next keyframe action as its target. A
trace (`mgpp eval --trace`) records actions and outcomes but no images, so its episode is replayed: the
simulator is reset at the trace's seed and the recorded actions go through the same keyframe executor, one
step at a time, observing all six cameras before each. Where the replay's arms are not where the trace says
they were, the step says so (the scenes after it are the replay's, not the evaluation's).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mgpp.data.dataset import check_belongs, entry_path, load_manifest
from mgpp.data.episode import frame_observation, read_episode
from mgpp.data.samples import (
    SampleDataset,
    SampleIndex,
    action_keyframes,
    collate,
    episode_samples,
    keyframe_action,
)
from mgpp.errors import UserError
from mgpp.sim.types import ARMS, CAMERAS, ArmAction, BimanualAction, CameraFrame, Observation

# The replay of a trace counts as the evaluated episode while each arm starts each step within this of
# where the trace recorded it (the trace rounds positions to 0.1 mm; physics replays to ~1e-6 m)
REPLAY_TOLERANCE_M = 0.005


@dataclass
class ViewStep:
    """One position of the timeline: the scene observed there and what the arms do next."""

    label: str  # "start", "keyframe 29", "step 3"
    cameras: dict[str, CameraFrame]  # every stored camera (seg None where not stored)
    pos: np.ndarray  # [2, 3] each arm's end effector now (ARMS order)
    quat: np.ndarray  # [2, 4] xyzw
    gripper_open: np.ndarray  # [2] commanded open now
    target: dict[str, np.ndarray] | None  # the next action: pos [2, 3], quat [2, 4], gripper_open [2],
    # ignore_collisions [2] (the expert's next keyframe, or the action the rollout executed); None at the end
    outcome: str = ""  # a rollout step's result ("reached", "success", "executor: ..."); "" for an episode
    notes: list[str] = field(default_factory=list)  # what the step's panel should say besides
    # this step as a collated batch of one for a checkpoint (`build_inputs` reads it), with the target as
    # its "action" for the world model; None where there is no next action
    sample: Callable[[], dict[str, Any]] | None = None


@dataclass
class ViewSource:
    kind: str  # "episode" or "rollout"
    title: str  # one line: what is shown
    task: str
    instruction: str
    roles: dict[str, str]  # {"stabilizing": arm, "acting": arm}
    instance_names: dict[int, str]
    steps: list[ViewStep]
    path: dict[str, np.ndarray]  # per arm, the targets of every step in order [K, 3]


def _cameras_of(obs: Observation) -> dict[str, CameraFrame]:
    return dict(obs.cameras)


def episode_source(
    data: str | Path, episode: int, voxel_size: int, bounds: Any, classes: dict[str, int] | None = None
) -> ViewSource:
    """Episode ``episode`` (its manifest index) of dataset folder ``data``: its keyframe steps with the
    expert's next action, each also as the sample a checkpoint would be trained on (``voxel_size``,
    ``bounds`` and ``classes`` are the checkpoint's, or the defaults)."""
    data = Path(data)
    manifest = load_manifest(data)
    entry = next((e for e in manifest["episodes"] if isinstance(e, dict) and e.get("index") == episode), None)
    if entry is None:
        raise UserError(
            f"{data / 'manifest.json'}: no episode {episode} ({len(manifest['episodes'])} listed)"
        )
    path = entry_path(data, entry)
    if not path.is_file():
        raise UserError(f"{path}: episode {episode} is in the manifest but its file is missing")
    meta = read_episode(path, load_images=False)
    check_belongs(path, meta, manifest, entry)  # the training index's checks
    samples = episode_samples(path, meta, keyframe_starts=True)
    keys = action_keyframes(meta)
    where = {int(s): i for i, s in enumerate(meta.frame_index)}
    positions = [s.start_pos for s in samples] + ([where[int(keys[-1])]] if len(keys) else [])
    if not positions:
        raise UserError(f"{path}: no keyframes, nothing to step through")
    rec = read_episode(path, frames=positions)  # the images of the timeline's frames only
    ds = SampleDataset(SampleIndex(samples), meta.cameras, voxel_size, bounds, classes=classes)
    steps = []
    for i, pos in enumerate(positions):
        obs = frame_observation(rec, i)
        step = int(rec.frame_index[i])
        has_next = i < len(samples)
        steps.append(
            ViewStep(
                label="start" if step == 0 else f"keyframe {step}",
                cameras=_cameras_of(obs),
                pos=np.stack([obs.arms[a].eef_pos for a in ARMS]),
                quat=np.stack([obs.arms[a].eef_quat for a in ARMS]),
                gripper_open=np.array([obs.arms[a].gripper_open for a in ARMS]),
                target=keyframe_action(rec, samples[i].next_step) if has_next else None,
                notes=[f"control step {step}, stored frame {pos}"]
                + (
                    [f"next keyframe: control step {samples[i].next_step}"]
                    if has_next
                    else ["the last keyframe"]
                ),
                sample=(lambda i=i: collate([ds[i]])) if has_next else None,
            )
        )
    actions = [keyframe_action(rec, int(k)) for k in keys]
    return ViewSource(
        kind="episode",
        title=f"{data.name} episode {episode} ({path.name}): {meta.task}, seed {meta.seed}, "
        f"{'success' if meta.success else 'failed'}",
        task=meta.task,
        instruction=meta.instruction,
        roles=dict(meta.roles),
        instance_names=dict(meta.instance_names),
        steps=steps,
        path={a: np.array([act["pos"][j] for act in actions]).reshape(-1, 3) for j, a in enumerate(ARMS)},
    )


# ------------------------------------------------------------------------------------------------- traces

_ARM_KEYS = {"from": 3, "target": 3, "quat": 4}


def read_trace(path: str | Path) -> dict[str, Any]:
    """A trace file of `mgpp eval --trace`, checked: task, seed, instruction and its steps, each arm's
    from / target / quat / gripper_open; a one-line UserError naming the file and what is wrong."""
    path = Path(path)
    try:
        trace = json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"--trace {path}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"--trace {path}: not a readable JSON file ({type(e).__name__}: {e})") from None
    if not isinstance(trace, dict):
        raise UserError(f"--trace {path}: expected a JSON object, got {type(trace).__name__}")
    missing = [k for k in ("task", "seed", "instruction", "steps") if k not in trace]
    if missing:
        raise UserError(f"--trace {path}: missing {missing} (is it a file of `mgpp eval --trace`?)")
    if not isinstance(trace["seed"], int) or not isinstance(trace["steps"], list) or not trace["steps"]:
        raise UserError(f"--trace {path}: expected an integer seed and a non-empty list of steps")
    for k, step in enumerate(trace["steps"]):
        arms = step.get("arms") if isinstance(step, dict) else None
        for arm in ARMS:
            a = arms.get(arm) if isinstance(arms, dict) else None
            bad = a is None or any(
                not isinstance(a.get(key), list)
                or len(a[key]) != n
                or not all(isinstance(x, int | float) and np.isfinite(x) for x in a[key])
                for key, n in _ARM_KEYS.items()
            )
            if bad or not isinstance(a.get("gripper_open"), int | float):
                raise UserError(
                    f"--trace {path}: step {k}: the {arm} arm needs from [3], target [3], quat [4] and gripper_open"
                )
    return trace


def _trace_action(step: dict) -> BimanualAction:
    arms = {}
    for a in ARMS:
        s = step["arms"][a]
        arms[a] = ArmAction(
            np.asarray(s["target"], np.float64),
            np.asarray(s["quat"], np.float64),
            float(s["gripper_open"]),
            float(s.get("ignore_collisions", 1.0)),
        )
    return BimanualAction(arms)


def _outcome(step: dict) -> str:
    if step.get("error"):
        return f"executor: {step['error']}"
    if step.get("success"):
        return "success"
    errs = [step["arms"][a].get("reached_error_cm") for a in ARMS]
    shown = ", ".join(
        f"{a} {e:.1f} cm" if isinstance(e, int | float) else f"{a} ?" for a, e in zip(ARMS, errs, strict=True)
    )
    return f"reached (off by {shown})"


def _obs_step(obs: Observation, label: str) -> ViewStep:
    return ViewStep(
        label=label,
        cameras=_cameras_of(obs),
        pos=np.stack([np.asarray(obs.arms[a].eef_pos, np.float64) for a in ARMS]),
        quat=np.stack([np.asarray(obs.arms[a].eef_quat, np.float64) for a in ARMS]),
        gripper_open=np.array([obs.arms[a].gripper_open for a in ARMS]),
        target=None,
    )


def trace_source(path: str | Path, resolution: int = 128, progress: bool = True) -> ViewSource:
    """The rollout a trace file records, replayed through the executor from its seed (see the module
    docstring): one step per recorded action with its outcome, and the scene after the last."""
    from tqdm import tqdm

    from mgpp.eval.rollout import observation_batch
    from mgpp.sim.env import BimanualEnv
    from mgpp.sim.tasks import task_info, task_names

    trace = read_trace(path)
    task, seed = str(trace["task"]), int(trace["seed"])
    if task not in task_names():
        raise UserError(f"--trace {path}: unknown task {task!r}; `mgpp tasks` lists them")
    env = BimanualEnv(task, resolution=resolution, cameras=list(CAMERAS))
    try:
        obs = env.reset(seed)
        info = task_info(task)
        roles = {"stabilizing": info.stabilizing_arm, "acting": info.acting_arm}
        instruction = env.instruction()
        steps: list[ViewStep] = []
        diverged = None
        recorded = trace["steps"]
        for k, rec_step in enumerate(tqdm(recorded, desc="replaying the trace", disable=not progress)):
            step = _obs_step(obs, f"step {k}")
            action = _trace_action(rec_step)
            step.target = {
                "pos": np.stack([action.arms[a].pos for a in ARMS]),
                "quat": np.stack([action.arms[a].quat for a in ARMS]),
                "gripper_open": np.array([action.arms[a].gripper_open for a in ARMS]),
                "ignore_collisions": np.array([action.arms[a].ignore_collisions for a in ARMS]),
            }
            step.outcome = _outcome(rec_step)
            off = max(
                float(np.linalg.norm(step.pos[j] - rec_step["arms"][a]["from"])) for j, a in enumerate(ARMS)
            )
            if off > REPLAY_TOLERANCE_M and diverged is None:
                diverged = k
            if diverged is not None:
                step.notes.append(
                    f"the replay left the recorded rollout at step {diverged} (arms {100 * off:.1f} cm from "
                    "where the trace has them): this scene is the replay's"
                )
            if rec_step.get("repairs"):
                step.notes.append(f"decoding repairs: {', '.join(rec_step['repairs'])}")
            step.sample = _observation_sample(
                observation_batch(obs, instruction, k, list(CAMERAS)), step.target, roles
            )
            steps.append(step)
            res = env.step(action)
            obs = res.obs
            replayed = "error" if res.error else "success" if res.success else "reached"
            recorded_end = (
                "error" if rec_step.get("error") else "success" if rec_step.get("success") else "reached"
            )
            if replayed != recorded_end:  # the kind of outcome, not its numbers (the trace rounds positions)
                step.notes.append(f"the replay's outcome here: {res.error or replayed}")
            if res.error is not None or res.success:
                break
        last = _obs_step(obs, "end")
        last.outcome = steps[-1].outcome
        last.notes.append(f"after {len(steps)} of the trace's {len(recorded)} steps")
        steps.append(last)
    finally:
        env.close()
    if instruction != trace["instruction"]:
        steps[0].notes.append(f"the trace's instruction was {trace['instruction']!r}")
    ok = "success" if any(s.outcome == "success" for s in steps) else "failed"
    return ViewSource(
        kind="rollout",
        title=f"{Path(path).name}: {task}, seed {seed}, {ok} after {len(steps) - 1} steps (replayed)",
        task=task,
        instruction=instruction,
        roles=roles,
        instance_names=dict(env.instance_names),
        steps=steps,
        path={
            a: np.array([s.target["pos"][j] for s in steps if s.target is not None])
            for j, a in enumerate(ARMS)
        },
    )


def _observation_sample(batch: dict[str, Any], target: dict[str, np.ndarray], roles: dict[str, str]):
    """A live-observation batch (`observation_batch`) with the executed action as its "action" and the
    task's stabilizing arm, as `SampleDataset` items carry them (the world model reads both)."""
    import torch

    full = {
        **batch,
        "action": {k: torch.from_numpy(np.asarray(v, np.float32))[None] for k, v in target.items()},
        "stabilizing_arm": [roles["stabilizing"]],
    }
    return lambda: full
