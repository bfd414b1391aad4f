"""Training samples: (episode, start frame, next keyframe) triples, a torch Dataset and a task-uniform loader.

PerAct2's demo augmentation: a sample starts at every stored frame (keyframes and every 10th control step)
and targets the next action step: the next run of near-duplicate keyframes not yet reached (`keyframe_runs`;
with merging off, the first keyframe strictly after it). "Next" always means a keyframe, never the next
simulation step (upstream mixes the two).
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import h5py
import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torch.utils.data import Dataset, get_worker_info

from mgpp.data.dataset import check_belongs, distinct_folders, listed_files, load_manifest
from mgpp.data.episode import IMAGE_FIELDS, READ_ERRORS, EpisodeError, EpisodeRecord, read_episode
from mgpp.data.labels import DEFAULT_CLASSES, instance_labels
from mgpp.geometry.discretize import ROTATION_RESOLUTION, discretize_arm
from mgpp.geometry.voxel import CPU_VOXEL_SIZE, SCENE_BOUNDS, Bounds, world_to_grid, world_to_voxel
from mgpp.sim.types import ARMS, ArmAction

log = logging.getLogger(__name__)

MAX_OPEN_FILES = 64  # per worker; episodes beyond that are reopened (LRU)
TIME_HORIZON = 25  # keyframe steps per episode in PerAct2's time feature (its evaluation step budget)
MERGE_POS_M = 0.01  # consecutive keyframes closer than this (both arms) ...
MERGE_ROT_DEG = 5.0  # ... and this, with no gripper change, are one action step (see action_keyframes)


def keyframe_time(actions_taken: int, horizon: int = TIME_HORIZON) -> float:
    """PerAct2's proprioceptive time: (1 - k / horizon) * 2 - 1 after k keyframe actions (1 at the start)."""
    return (1.0 - actions_taken / horizon) * 2.0 - 1.0


@dataclass(frozen=True)
class Sample:
    file: str  # episode file (absolute)
    task: str
    start_pos: int  # position of the start frame along the stored-frame axis
    start_step: int  # its control step
    next_pos: int  # stored-frame position of the next keyframe
    next_step: int  # control step of the next keyframe
    actions_taken: int = 0  # action keyframes at or before the start frame (the time feature's k)
    gripper_change: bool = False  # an arm's gripper state at the target differs from the start frame's


@dataclass
class SampleIndex:
    samples: list[Sample]

    def __len__(self) -> int:
        return len(self.samples)

    @property
    def tasks(self) -> list[str]:
        return sorted({s.task for s in self.samples})


def _same_grippers_and_turn(dense: dict[str, np.ndarray], a: int, b: int, rot_deg: float) -> bool:
    """Both arms at control steps a and b: equal gripper states and orientations within rot_deg."""
    if not np.array_equal(dense["gripper_open"][a] > 0.5, dense["gripper_open"][b] > 0.5):
        return False
    ra, rb = Rotation.from_quat(dense["eef_quat"][a]), Rotation.from_quat(dense["eef_quat"][b])
    return bool(np.degrees((ra.inv() * rb).magnitude()).max() < rot_deg)


def _same_action(dense: dict[str, np.ndarray], a: int, b: int, pos_m: float, rot_deg: float) -> bool:
    """Both arms' keyframe actions at control steps a and b are the same move: equal gripper states,
    positions within pos_m and orientations within rot_deg."""
    if np.linalg.norm(dense["eef_pos"][a] - dense["eef_pos"][b], axis=-1).max() >= pos_m:
        return False
    return _same_grippers_and_turn(dense, a, b, rot_deg)


def keyframe_runs(
    rec: EpisodeRecord, pos_m: float = MERGE_POS_M, rot_deg: float = MERGE_ROT_DEG
) -> list[tuple[int, int]]:
    """(first, last) control steps of each run of near-duplicate keyframes, in order.

    PerAct2's rule also fires when both arms merely pause (an arm that settles twice above a handle, a
    gripper still closing), so a demo holds runs of keyframes with the same pose and gripper state. Through
    the keyframe executor each keyframe is a whole move, so such a repeat is a no-op step that only the time
    feature tells apart from the real next move, and the two arms, decided from the same observation,
    fell out of step on it (one lifting while the other still waited; measured in closed loop). A run is
    a keyframe and the ones after it within ``pos_m`` / ``rot_deg`` of it with no gripper change.
    ``pos_m <= 0``: every keyframe is its own run (PerAct2's raw keyframes).
    """
    runs: list[list[int]] = []
    for k in (int(k) for k in np.asarray(rec.keyframes)):
        if runs and pos_m > 0 and _same_action(rec.dense, runs[-1][0], k, pos_m, rot_deg):
            runs[-1][1] = k
        else:
            runs.append([k, k])
    return [(a, b) for a, b in runs]


def action_keyframes(
    rec: EpisodeRecord, pos_m: float = MERGE_POS_M, rot_deg: float = MERGE_ROT_DEG
) -> np.ndarray:
    """The keyframes a policy steps through: the last (settled) keyframe of each `keyframe_runs` run."""
    return np.asarray([last for _, last in keyframe_runs(rec, pos_m, rot_deg)], np.int64)


def grippers_open(rec: EpisodeRecord) -> np.ndarray:
    """[T, 2] bool: each arm's gripper commanded open at each control step."""
    return rec.dense["gripper_open"] > 0.5


def actuating_steps(rec: EpisodeRecord, runs: list[tuple[int, int]]) -> set[int]:
    """Control steps inside a gripper actuation: from the step a gripper command flipped up to (not
    including) the settled keyframe that ends it, the last of its run. The fingers are still where they
    were (a closing gripper still looks open) while the command says otherwise; the keyframe executor
    finishes every actuation before it observes again, so a policy is never asked from these states.
    (With PerAct2's heuristic the flip is itself a keyframe, a run's first; an expert waypoint's
    keyframe comes after its actuation.)"""
    grip = grippers_open(rec)
    flips = np.flatnonzero((grip[1:] != grip[:-1]).any(axis=-1)) + 1  # steps where a command flipped
    steps: set[int] = set()
    previous = 0
    for first, last in runs:
        inside = flips[(flips > previous) & (flips <= first)]
        if len(inside):
            steps.update(range(int(inside[0]), last))
        previous = last
    return steps


def settled_on(rec: EpisodeRecord, step: int, target: int, grid: tuple[Bounds, int]) -> bool:
    """Both arms at control step ``step`` already hold keyframe ``target``'s move on ``grid`` (bounds, voxels
    per side): each arm's voxel within one of the target's on every axis, grippers as they will be, and
    orientations within one rotation bin. Decoded, such a target is the no-op the decoder's avoid_repeated_noop repairs."""
    dense, (bounds, size) = rec.dense, grid
    cells = np.floor(world_to_grid(dense["eef_pos"][[step, target]], bounds, size))  # [2 steps, 2 arms, 3]
    if np.abs(cells[0] - cells[1]).max() > 1:
        return False
    return _same_grippers_and_turn(dense, step, target, ROTATION_RESOLUTION)


def executor_start_steps(runs: list[tuple[int, int]]) -> set[int]:
    """Control steps a closed-loop policy is asked from: the episode's first and each run's last (settled)
    keyframe, where the keyframe executor, having finished a move, observes again. PerAct2's every-10th
    frames in between are states it never stops in, and there the arms' half-done path gives the target
    away: a dual_push_buttons policy trained on all stored frames put both arms within a voxel of the
    first target from 92-100% of the frames 20-30 steps into the move, and from 24-30% of the first
    frames (chance: one named pair in three), training and held-out demos alike."""
    return {0} | {last for _, last in runs}


def episode_samples(
    path: Path,
    rec: EpisodeRecord,
    merge_pos_m: float = MERGE_POS_M,
    skip_actuating: bool = False,
    retarget_grid: tuple[Bounds, int] | None = None,
    keyframe_starts: bool = False,
) -> list[Sample]:
    """Samples of one episode: every stored frame before the last action keyframe, targeting the next one.

    A run of near-duplicate keyframes (`keyframe_runs`) counts as reached at its *first* keyframe: a frame
    inside a run already holds that pose, so it targets the next run (the action a policy must take from
    there), never "stay where you are". The target is a run's last, settled keyframe; the time feature's
    k is the number of runs reached by the start frame. ``merge_pos_m`` 0 = PerAct2's raw keyframes.
    ``skip_actuating``: no start frames inside a gripper actuation (`actuating_steps`).
    ``retarget_grid`` (bounds, voxels per side): a start frame still settling onto its target run, already
    `settled_on` it at that grid's resolution, targets the run after instead, as a frame inside the run does
    (without it, 10-16% of the samples teach "stay where you are"); one with no run after is dropped.
    ``keyframe_starts``: start frames only where the keyframe executor observes (`executor_start_steps`).
    """
    runs = keyframe_runs(rec, merge_pos_m)
    where = {int(step): i for i, step in enumerate(rec.frame_index)}
    grip = grippers_open(rec)
    skip = actuating_steps(rec, runs) if skip_actuating else set()
    keep = executor_start_steps(runs) if keyframe_starts else None
    out = []
    for pos, step in enumerate(rec.frame_index.tolist()):
        if step in skip or (keep is not None and step not in keep):
            continue
        later = [r for r in runs if r[0] > step]
        while retarget_grid and later and settled_on(rec, step, later[0][1], retarget_grid):
            later = later[1:]
        if not later:
            continue
        nxt = later[0][1]
        if nxt not in where:
            raise EpisodeError(path, f"keyframe {nxt} has no stored frame")
        change = bool((grip[step] != grip[nxt]).any())
        out.append(
            Sample(str(path), rec.task, pos, int(step), where[nxt], nxt, len(runs) - len(later), change)
        )
    return out


def build_samples(
    dataset_dirs: Path | str | Sequence[Path | str],
    cameras: Sequence[str] | None = None,
    merge_pos_m: float = MERGE_POS_M,
    skip_actuating: bool = False,
    retarget_grid: tuple[Bounds, int] | None = None,
    keyframe_starts: bool = False,
) -> SampleIndex:
    """Index the samples of one or more dataset folders (one task each, as ``collect`` writes them).

    ``cameras``: raise now (one line naming the file and camera) if an episode lacks one of them.
    ``merge_pos_m``: keyframe merge distance (`action_keyframes`); 0 keeps PerAct2's raw keyframes.
    ``skip_actuating``: leave out start frames inside a gripper actuation (`actuating_steps`).
    ``retarget_grid``: settled start frames target the keyframe after (`episode_samples`).
    ``keyframe_starts``: start frames only at the episode's start and its action keyframes.
    """
    dirs = [dataset_dirs] if isinstance(dataset_dirs, (str, Path)) else list(dataset_dirs)
    samples: list[Sample] = []
    for d in distinct_folders(dirs):  # a folder given twice, or an episode listed twice, is refused
        manifest = load_manifest(d)
        for entry, path in listed_files(d, manifest):
            rec = read_episode(path, load_images=False)
            check_belongs(path, rec, manifest, entry)
            for cam in cameras or ():
                if cam not in rec.cameras:
                    raise EpisodeError(path, f"camera {cam!r} asked for but not in file (has {rec.cameras})")
            samples.extend(
                episode_samples(path, rec, merge_pos_m, skip_actuating, retarget_grid, keyframe_starts)
            )
    return SampleIndex(samples)


def ignore_collisions_at(rec: EpisodeRecord, step: int) -> np.ndarray:
    """Per-arm ignore_collisions [2] of the expert move in progress at ``step - 1`` (PerAct2 reads the frame
    before the keyframe): the first waypoint that finished at or after that step."""
    reached = rec.waypoints["reached_step"]
    later = np.flatnonzero(reached >= step - 1)
    w = int(later[0]) if later.size else len(reached) - 1
    return rec.waypoints["ignore_collisions"][w].astype(np.float32)


def keyframe_action(rec: EpisodeRecord, step: int) -> dict[str, np.ndarray]:
    """Both arms' expert action at keyframe control step ``step``: what a sample targets and replay sends.

    An expert demo's is the pose it reached there (PerAct2); a replayed demo's (``rec.replayed``) is the
    action the replay sent, the waypoint that ended at ``step``."""
    if rec.replayed:
        w = rec.waypoints
        ended = np.flatnonzero(w["reached_step"] == step)
        if not ended.size:
            raise ValueError(f"replayed episode: no waypoint ended at keyframe {step}")
        row = int(ended[-1])  # the last one sent, should a move have ended where the one before it did
        return {
            "pos": w["arm_pos"][row].astype(np.float32),
            "quat": w["arm_quat"][row].astype(np.float32),
            "gripper_open": w["gripper_open"][row].astype(np.float32),
            "ignore_collisions": w["ignore_collisions"][row].astype(np.float32),
        }
    d = rec.dense
    return {
        "pos": d["eef_pos"][step].astype(np.float32),  # [2, 3]
        "quat": d["eef_quat"][step].astype(np.float32),  # [2, 4] xyzw
        "gripper_open": d["gripper_open"][step].astype(np.float32),  # [2]
        "ignore_collisions": ignore_collisions_at(rec, step),  # [2]
    }


class SampleDataset(Dataset):
    """One dict per sample (arm axis in ``ARMS`` order, images per camera); numpy arrays, collated by
    ``collate``. ``transform`` (e.g. SE(3) augmentation) gets and returns that dict before the
    next-keyframe actions are discretized into ``target``, so targets follow a transformed action."""

    def __init__(
        self,
        index: SampleIndex,
        cameras: Sequence[str],
        voxel_size: int = CPU_VOXEL_SIZE,
        bounds: Bounds = SCENE_BOUNDS,
        rotation_resolution: float = ROTATION_RESOLUTION,
        classes: dict[str, int] | None = None,
        transform: Callable[[dict], dict] | None = None,
    ):
        self.index, self.cameras = index, list(cameras)
        self.voxel_size, self.bounds, self.rotation_resolution = voxel_size, bounds, rotation_resolution
        self.classes = DEFAULT_CLASSES if classes is None else classes
        self.transform = transform
        self._meta: dict[str, EpisodeRecord] = {}  # file -> everything but images (small), per process
        self._files: OrderedDict[str, h5py.File] = OrderedDict()  # open files, in worker processes only
        self._warned: set[tuple[str, str]] = set()  # (file, camera) pairs already reported for NaN depth

    def __getstate__(self) -> dict:  # spawned workers start with no handles
        return {**self.__dict__, "_files": OrderedDict()}

    def __len__(self) -> int:
        return len(self.index)

    def _frame(self, rec: EpisodeRecord, i: int) -> dict[str, dict[str, np.ndarray]]:
        out = {}
        for cam in self.cameras:
            f = rec.frames[cam]
            out[cam] = {
                "rgb": f["rgb"][i],  # [H, W, 3] uint8
                "depth": f["depth"][i],  # [H, W] float32 metres
                "labels": instance_labels(f["seg"][i], rec.instance_names, rec.roles, self.classes),  # [H, W]
                "intrinsics": f["intrinsics"][i],  # [3, 3]
                "extrinsics": f["extrinsics"][i],  # [4, 4] camera-to-world
            }
        return out

    def _images(self, h5: h5py.File, pos: list[int]) -> dict[str, dict[str, np.ndarray]]:
        # one row at a time: h5py's list (fancy) indexing is several times slower on per-row chunks
        return {
            cam: {k: np.stack([h5[f"frames/{cam}/{k}"][i] for i in pos]) for k in IMAGE_FIELDS}
            for cam in self.cameras
        }

    def _read(self, s: Sample) -> EpisodeRecord:
        """The episode with only the sample's two stored frames (``frame_index`` = [start, next])."""
        meta = self._meta.get(s.file)
        if meta is None:  # also checks the cameras, with read_episode's one-line error
            meta = self._meta[s.file] = read_episode(Path(s.file), cameras=self.cameras, load_images=False)
        pos = [s.start_pos, s.next_pos]
        try:
            if get_worker_info() is None:  # main process: keep nothing open that a fork would inherit
                with h5py.File(s.file, "r") as h5:
                    images = self._images(h5, pos)
            else:
                if s.file not in self._files:
                    if len(self._files) >= MAX_OPEN_FILES:
                        self._files.popitem(last=False)[1].close()
                    self._files[s.file] = h5py.File(s.file, "r")
                self._files.move_to_end(s.file)
                images = self._images(self._files[s.file], pos)
        except READ_ERRORS as e:
            raise EpisodeError(s.file, f"read failed ({e})") from e
        for cam, im in images.items():  # build_inputs drops them; say where they come from
            bad = int((~np.isfinite(im["depth"])).sum())
            if bad and (s.file, cam) not in self._warned:  # once per file and camera, not every step
                self._warned.add((s.file, cam))
                log.warning(
                    "%s: camera %s: %d non-finite depth values in stored frames %s", s.file, cam, bad, pos
                )
        frames = {
            cam: {**images[cam], **{k: meta.frames[cam][k][pos] for k in ("intrinsics", "extrinsics")}}
            for cam in self.cameras
        }
        return replace(meta, frames=frames, frame_index=meta.frame_index[pos])

    def __getitem__(self, key: int | tuple[int, int]) -> dict:
        """``key``: a sample index, or (index, draw) from a step-indexed sampler; ``draw`` is stored in the
        sample so a transform can seed its randomness from the stream position, not from the worker."""
        k, draw = (key, None) if isinstance(key, (int, np.integer)) else (int(key[0]), int(key[1]))
        s = self.index.samples[k]
        rec = self._read(s)
        d, t, nxt = rec.dense, s.start_step, s.next_step
        action = keyframe_action(rec, nxt)
        # actions already taken = action keyframes reached by the start frame: what a rollout knows
        time = np.full((2, 1), keyframe_time(s.actions_taken), np.float32)
        proprio = np.concatenate([d["gripper_open"][t][:, None], d["finger_joints"][t], time], axis=1)
        sample = {
            "task": rec.task,
            "instruction": rec.instruction,
            "stabilizing_arm": rec.roles["stabilizing"],
            "start_step": t,
            "next_step": nxt,
            "obs": self._frame(rec, 0),
            "next_obs": self._frame(rec, 1),
            "action": action,
            "proprio": proprio.astype(np.float32),  # [2, 4] gripper open, 2 finger joints, keyframe_time
            "pose": {  # current end-effector poses: the proprioceptive poses (augmented with the scene)
                "pos": d["eef_pos"][t].astype(np.float32),  # [2, 3]
                "quat": d["eef_quat"][t].astype(np.float32),  # [2, 4] xyzw
            },
        }
        if draw is not None:
            sample["draw"] = draw
        if self.transform is not None:  # before discretizing: an augmentation moves the actions too
            sample = self.transform(sample)
        sample["target"] = self._target(sample, s.file, nxt)
        return sample

    def _target(self, sample: dict, file: str, step: int) -> dict[str, np.ndarray]:
        """Per-arm discretized targets of the (possibly transformed) next-keyframe actions."""
        action = sample["action"]
        try:
            disc = [
                discretize_arm(
                    ArmAction(
                        action["pos"][j],
                        action["quat"][j],
                        action["gripper_open"][j],
                        action["ignore_collisions"][j],
                    ),
                    self.bounds,
                    self.voxel_size,
                    self.rotation_resolution,
                )
                for j in range(len(ARMS))
            ]
        except ValueError as e:
            raise EpisodeError(file, f"keyframe {step}: {e}") from e
        index = np.stack([x.trans_index for x in disc])  # [2, 3] int64
        # the arm flips its gripper where it is: target within one voxel of its voxel now (policy.in_place_head)
        here = world_to_voxel(sample["pose"]["pos"], self.bounds, self.voxel_size)
        flips = np.array([x.gripper_open for x in disc]) != (sample["proprio"][:, 0] > 0.5)
        in_place = flips & (np.abs(index - here).max(-1) <= 1)
        return {
            "trans_index": index,
            "in_place": in_place.astype(np.int64),  # [2] 1: the gripper changes in place
            "rot_bins": np.stack([x.rot_bins for x in disc]),  # [2, 3] int64
            "gripper_open": np.array([x.gripper_open for x in disc], np.int64),  # [2]
            "ignore_collisions": np.array([x.ignore_collisions for x in disc], np.int64),  # [2]
        }


def collate(items: list):
    """Stack arrays and numbers into tensors (recursing into dicts); strings stay lists."""
    first = items[0]
    if isinstance(first, dict):
        return {k: collate([it[k] for it in items]) for k in first}
    if isinstance(first, str):
        return list(items)
    if isinstance(first, torch.Tensor):
        return torch.stack(items)
    return torch.from_numpy(np.stack([np.asarray(it) for it in items]))


def task_uniform_weights(
    index: SampleIndex, gripper_change_weight: float = 1.0, task_weights: dict[str, float] | None = None
) -> torch.Tensor:
    """Per-sample weights [N] so every task is drawn equally often (or in ``task_weights``' shares)
    whatever its number of samples.

    ``gripper_change_weight``: within a task, a sample whose target changes a gripper's state (the one
    or two "close here" / "open here" frames per grasp) is drawn this many times as often as the others;
    at 1.0 a head that copies the current gripper state was right on ~86% of lift_tray samples and never
    closed a gripper (measured: 0% on those samples, held-out and training alike).

    ``task_weights``: task name -> relative share (default 1 each), so a multi-task run can spend its
    steps where they buy success; each task is then drawn with probability weight / sum of weights.
    A name no sample has raises ValueError (a misspelt task would otherwise change nothing silently).
    """
    tasks = [s.task for s in index.samples]
    raw = [gripper_change_weight if s.gripper_change else 1.0 for s in index.samples]
    totals: dict[str, float] = {}
    for t, w in zip(tasks, raw, strict=True):
        totals[t] = totals.get(t, 0.0) + w
    share = dict.fromkeys(totals, 1.0)
    for name, w in (task_weights or {}).items():
        if name not in totals:
            raise ValueError(f"task weight for {name!r}: no sample of that task (tasks: {sorted(totals)})")
        if not (w > 0 and np.isfinite(w)):
            raise ValueError(f"task weight for {name!r}: expected a finite value > 0, got {w}")
        share[name] = float(w)
    norm = sum(share.values())
    return torch.tensor(
        [w * share[t] / (norm * totals[t]) for t, w in zip(tasks, raw, strict=True)], dtype=torch.float64
    )
