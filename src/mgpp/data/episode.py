"""One HDF5 file per episode: dense proprio per control step, camera frames at stored steps, expert waypoints.

Layout (SCHEMA_VERSION 1), arm axis in ``ARMS`` order (right, left):
  attrs      schema_version, task, seed, variation, instruction, success, num_control_steps, resolution,
             cameras (JSON list), instance_names (JSON {id: name}), roles (JSON), complete (written last);
             optional: replayed (bool, default false: see EpisodeRecord.replayed)
  dense/     DENSE_FIELDS, one row per control step
  keyframes  [K] int64 control steps;  frame_index [F] int64 control step of each stored frame
  frames/<camera>/  FRAME_FIELDS, one row per stored frame (proprio of a frame is dense[frame_index])
  waypoints/ WAYPOINT_FIELDS, one row per expert waypoint
"""

from __future__ import annotations

import functools
import io
import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import h5py
import numpy as np

from mgpp.errors import UserError
from mgpp.fileio import fsync_dir, naming
from mgpp.sim.types import ARMS, ArmState, CameraFrame, Observation

SCHEMA_VERSION = 1

# name -> (shape after the leading axis, dtype); None marks a free size
DENSE_FIELDS: dict[str, tuple[tuple[int | None, ...], type]] = {
    "joint_pos": ((2, 7), np.float32),
    "joint_vel": ((2, 7), np.float32),
    "eef_pos": ((2, 3), np.float32),
    "eef_quat": ((2, 4), np.float32),  # xyzw
    "gripper_open": ((2,), np.float32),
    "finger_joints": ((2, 2), np.float32),
    "sim_state": ((None,), np.float64),  # flattened MuJoCo state, S may be 0
}
IMAGE_FIELDS = ("rgb", "depth", "seg")
FRAME_FIELDS: dict[str, tuple[tuple[int | None, ...], type]] = {
    "rgb": ((None, None, 3), np.uint8),
    "depth": ((None, None), np.float32),
    "seg": ((None, None), np.int16),
    "intrinsics": ((3, 3), np.float32),
    "extrinsics": ((4, 4), np.float32),
}
WAYPOINT_FIELDS: dict[str, tuple[tuple[int | None, ...], type]] = {
    "arm_pos": ((2, 3), np.float32),
    "arm_quat": ((2, 4), np.float32),
    "gripper_open": ((2,), np.float32),
    "ignore_collisions": ((2,), np.float32),
    "active_arm": ((), np.int8),  # 0 right, 1 left, 2 both
    "reached_step": ((), np.int64),  # control step at which the waypoint move finished
}
# Images are compressed per frame so one stored frame can be read without inflating the episode.
_COMPRESSION = {"rgb": ("gzip", 4), "seg": ("gzip", 4), "depth": ("lzf", None)}
ATTRS = (
    *("schema_version", "task", "seed", "variation", "instruction", "success", "num_control_steps"),
    *("resolution", "cameras", "instance_names", "roles", "complete"),
)


class EpisodeError(UserError):
    """A bad or unreadable episode file; ``str()`` is one line: ``<path>: <what is wrong>``."""

    def __init__(self, path: str | os.PathLike, message: str):
        self.path = Path(path)
        self.message = " ".join(str(message).split())  # h5py messages may span lines
        super().__init__(f"{self.path}: {self.message}")


@dataclass
class EpisodeRecord:
    task: str
    seed: int
    variation: int
    instruction: str
    success: bool
    resolution: int  # images are resolution x resolution
    cameras: list[str]
    dense: dict[str, np.ndarray]  # DENSE_FIELDS, [T, ...]
    keyframes: np.ndarray  # [K] int64 control steps
    frame_index: np.ndarray  # [F] int64 control step of each stored frame
    frames: dict[str, dict[str, np.ndarray]]  # camera -> FRAME_FIELDS, [F, ...]
    waypoints: dict[str, np.ndarray]  # WAYPOINT_FIELDS, [W, ...]
    instance_names: dict[int, str] = field(default_factory=dict)  # seg id -> name
    roles: dict[str, str] = field(default_factory=dict)  # {"stabilizing": arm, "acting": arm}
    # a demo replayed through the keyframe executor (mgpp.data.replayed): its keyframe actions are the
    # waypoints it sent, not the poses it reached (those sit up to the executor's tolerance off, sometimes
    # a voxel over)
    replayed: bool = False

    @property
    def num_control_steps(self) -> int:
        return int(len(self.dense["joint_pos"]))


def dense_from_observations(
    observations: list[Observation], sim_states: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """Stack per-control-step Observations into the dense arrays (sim_state [T, 0] when not given)."""

    def stack(get) -> np.ndarray:
        return np.stack([[get(o.arms[a]) for a in ARMS] for o in observations])

    dense = {
        "joint_pos": stack(lambda s: s.joint_pos),
        "joint_vel": stack(lambda s: s.joint_vel),
        "eef_pos": stack(lambda s: s.eef_pos),
        "eef_quat": stack(lambda s: s.eef_quat),
        "gripper_open": stack(lambda s: s.gripper_open),
        "finger_joints": stack(lambda s: s.finger_joints),
    }
    dense["sim_state"] = np.zeros((len(observations), 0)) if sim_states is None else np.asarray(sim_states)
    return {k: v.astype(DENSE_FIELDS[k][1]) for k, v in dense.items()}


def _check_shape(name: str, arr: np.ndarray, lead: tuple[int, str], tail: tuple[int | None, ...]) -> None:
    """``lead`` is the expected length and what sets it, so length errors say which arrays disagree."""
    if arr.ndim == 0 or len(arr) != lead[0]:
        raise ValueError(f"{name}: {len(arr) if arr.ndim else 0} rows but {lead[1]} has {lead[0]}")
    expected = (lead[0], *tail)
    ok = arr.ndim == len(expected)
    ok = ok and all(e is None or e == s for e, s in zip(expected, arr.shape, strict=True))
    if not ok:
        shown = tuple("*" if e is None else e for e in expected)
        raise ValueError(f"{name}: expected shape {shown}, got {arr.shape}")


def _check_steps(name: str, steps: np.ndarray, t: int) -> None:
    if steps.size and (steps.min() < 0 or steps.max() >= t):
        raise ValueError(f"{name}: control steps must lie in [0, {t}), got {steps.min()}..{steps.max()}")
    if np.any(np.diff(steps) <= 0):
        raise ValueError(f"{name}: must be strictly increasing")


def _validate_record(rec: EpisodeRecord) -> None:
    missing = [k for k in DENSE_FIELDS if k not in rec.dense]
    if missing:
        raise ValueError(f"dense: missing fields {missing}")
    t = rec.num_control_steps
    if t == 0:
        raise ValueError("dense: episode has no control steps")
    for k, (tail, _) in DENSE_FIELDS.items():
        _check_shape(f"dense/{k}", np.asarray(rec.dense[k]), (t, "dense/joint_pos"), tail)
    keyframes, frame_index = np.asarray(rec.keyframes), np.asarray(rec.frame_index)
    for name, steps in (("keyframes", keyframes), ("frame_index", frame_index)):
        if steps.ndim != 1:
            raise ValueError(f"{name}: expected a 1-d array, got shape {steps.shape}")
    _check_steps("keyframes", keyframes, t)
    _check_steps("frame_index", frame_index, t)
    if sorted(rec.frames) != sorted(rec.cameras):
        raise ValueError(
            f"frames: cameras {sorted(rec.frames)} differ from cameras attr {sorted(rec.cameras)}"
        )
    r, f = rec.resolution, len(frame_index)
    image_tails = {"rgb": (r, r, 3), "depth": (r, r), "seg": (r, r)}
    for cam, fields in rec.frames.items():
        for k, (tail, _) in FRAME_FIELDS.items():
            if k not in fields:
                raise ValueError(f"frames/{cam}: missing field {k}")
            arr = np.asarray(fields[k])
            _check_shape(f"frames/{cam}/{k}", arr, (f, "frame_index"), image_tails.get(k, tail))
        seg = np.asarray(fields["seg"])
        if seg.size and (seg.min() < -(2**15) or seg.max() >= 2**15):
            raise ValueError(f"frames/{cam}/seg: ids {seg.min()}..{seg.max()} do not fit int16")
    missing = [k for k in WAYPOINT_FIELDS if k not in rec.waypoints]
    if missing:
        raise ValueError(f"waypoints: missing fields {missing}")
    w = len(rec.waypoints["active_arm"])
    for k, (tail, _) in WAYPOINT_FIELDS.items():
        _check_shape(f"waypoints/{k}", np.asarray(rec.waypoints[k]), (w, "waypoints/active_arm"), tail)


def _create(group: h5py.Group, name: str, data: np.ndarray, dtype: type, per_row: bool = False) -> None:
    data = np.ascontiguousarray(data, dtype=dtype)
    if data.size == 0:  # HDF5 cannot chunk (or compress) a zero-sized dataset
        group.create_dataset(name, data=data)
        return
    comp, opts = _COMPRESSION.get(name, ("lzf", None))
    chunks = (1, *data.shape[1:]) if per_row else True
    # fletcher32: a checksum per chunk, so a flipped byte in the data is a read error, never a changed value
    group.create_dataset(
        name, data=data, chunks=chunks, compression=comp, compression_opts=opts, shuffle=True, fletcher32=True
    )


def _write_frames(h5: h5py.File, rec: EpisodeRecord) -> None:
    for cam in rec.cameras:
        group = h5.create_group(f"frames/{cam}")
        for k, (_, dtype) in FRAME_FIELDS.items():
            _create(group, k, rec.frames[cam][k], dtype, per_row=k in IMAGE_FIELDS)


def write_episode(path: Path, rec: EpisodeRecord) -> None:
    """Write ``rec`` to ``path`` atomically; a crash leaves at most ``<name>.h5.<pid>.tmp``, never a partial
    .h5 (the temporary name is unique per process, so two writers never share one).

    The HDF5 file is built in memory and written out with one plain write: HDF5 writing to a full disk
    itself prints dozens of tracebacks and then crashed the process as it closed the file (h5py 3.16,
    HDF5 2.0), while a plain write is an OSError naming the file, the temporary file removed."""
    _validate_record(rec)
    path = Path(path)
    tmp = path.with_suffix(f".h5.{os.getpid()}.tmp")
    image = io.BytesIO()
    # libver latest: checksummed superblock, object headers and indices (metadata damage is an error too)
    with h5py.File(image, "w", libver="latest") as h5:
        a = h5.attrs
        a["schema_version"] = SCHEMA_VERSION
        a["task"], a["instruction"] = rec.task, rec.instruction
        a["seed"], a["variation"] = int(rec.seed), int(rec.variation)
        a["success"] = bool(rec.success)
        a["num_control_steps"], a["resolution"] = rec.num_control_steps, int(rec.resolution)
        a["cameras"] = json.dumps(list(rec.cameras))
        a["instance_names"] = json.dumps({str(k): v for k, v in rec.instance_names.items()})
        a["roles"] = json.dumps(rec.roles)
        a["replayed"] = bool(rec.replayed)
        dense = h5.create_group("dense")
        for k, (_, dtype) in DENSE_FIELDS.items():
            _create(dense, k, rec.dense[k], dtype)
        _create(h5, "keyframes", rec.keyframes, np.int64)
        _create(h5, "frame_index", rec.frame_index, np.int64)
        _write_frames(h5, rec)
        wp = h5.create_group("waypoints")
        for k, (_, dtype) in WAYPOINT_FIELDS.items():
            _create(wp, k, rec.waypoints[k], dtype)
        a["complete"] = True  # last, so a file without it was never finished
    try:
        with naming(path), open(tmp, "wb") as f:
            f.write(image.getbuffer())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fsync_dir(path.parent)  # make the rename itself durable
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _open(path: Path) -> h5py.File:
    """Open for reading; unreadable or unfinished files become EpisodeError."""
    try:
        h5 = h5py.File(path, "r")
    except OSError as e:  # not HDF5, truncated, or missing
        raise EpisodeError(path, f"cannot open as HDF5 ({e})") from e
    try:
        missing = [k for k in ATTRS if k not in h5.attrs]
        if missing:
            raise EpisodeError(path, f"missing attributes {missing} (incomplete write?)")
        if not bool(h5.attrs["complete"]):
            raise EpisodeError(path, "complete flag is false (incomplete write)")
        if int(h5.attrs["schema_version"]) != SCHEMA_VERSION:
            raise EpisodeError(
                path, f"schema_version {h5.attrs['schema_version']}, expected {SCHEMA_VERSION}"
            )
    except BaseException:
        h5.close()
        raise
    return h5


# What h5py (and the attribute parsing) raise on a damaged file: a failed checksum is a RuntimeError in some
# calls and an OSError in others; garbled attributes give ValueError/TypeError/UnicodeDecodeError.
READ_ERRORS = (OSError, KeyError, IndexError, RuntimeError, TypeError, ValueError, UnicodeDecodeError)
_F = TypeVar("_F", bound=Callable)


def _episode_errors(fn: _F) -> _F:
    """Turn any READ_ERRORS raised while reading the file (first argument) into a one-line EpisodeError."""

    @functools.wraps(fn)
    def wrapper(path, *args, **kwargs):
        try:
            return fn(path, *args, **kwargs)
        except EpisodeError:
            raise
        except READ_ERRORS as e:
            raise EpisodeError(path, f"damaged file ({type(e).__name__}: {e})") from e

    return wrapper  # type: ignore[return-value]


def _str(value: str | bytes) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def _take(ds: h5py.Dataset, pos: np.ndarray | None) -> np.ndarray:
    """Rows ``pos`` of ``ds`` in the order given (all rows when None)."""
    if pos is None:
        return ds[()]
    # h5py fancy indexing needs increasing unique indices: read those, then restore the order asked
    uniq, inverse = np.unique(pos, return_inverse=True)
    if uniq.size == 0:
        return np.empty((0, *ds.shape[1:]), ds.dtype)
    return ds[uniq.tolist()][inverse]


@_episode_errors
def read_episode(
    path: Path, cameras: list[str] | None = None, frames: list[int] | None = None, load_images: bool = True
) -> EpisodeRecord:
    """Read an episode, optionally only some cameras and stored frames.

    ``frames`` are positions along the stored-frame axis (0..F-1, any order), not control steps; the returned
    ``frame_index`` holds their control steps. With ``load_images=False`` only intrinsics/extrinsics are read.
    Dense arrays, keyframes and waypoints are always read whole (they are small).
    """
    path = Path(path)
    with _open(path) as h5:
        try:
            a = h5.attrs
            file_cameras = json.loads(_str(a["cameras"]))
            cameras = file_cameras if cameras is None else list(cameras)
            for cam in cameras:
                if cam not in file_cameras:
                    raise EpisodeError(path, f"camera {cam!r} not in file (has {file_cameras})")
                if f"frames/{cam}" not in h5:
                    raise EpisodeError(
                        path, f"camera {cam!r} is listed but its frames/{cam} group is missing"
                    )
            frame_index = h5["frame_index"][()]
            if not load_images:  # the images are not read now: check at least that they are there
                _check_frame_shapes(path, h5, cameras, len(frame_index), int(a["resolution"]))
            pos = np.arange(len(frame_index)) if frames is None else np.asarray(frames, dtype=np.int64)
            if pos.size and (pos.min() < 0 or pos.max() >= len(frame_index)):
                raise EpisodeError(
                    path, f"frames {pos.tolist()} outside the {len(frame_index)} stored frames"
                )
            fields = [k for k in FRAME_FIELDS if load_images or k not in IMAGE_FIELDS]
            sel = None if frames is None else pos
            frame_data = {cam: {k: _take(h5[f"frames/{cam}/{k}"], sel) for k in fields} for cam in cameras}
            return EpisodeRecord(
                task=_str(a["task"]),
                seed=int(a["seed"]),
                variation=int(a["variation"]),
                instruction=_str(a["instruction"]),
                success=bool(a["success"]),
                resolution=int(a["resolution"]),
                cameras=cameras,
                dense={k: h5[f"dense/{k}"][()] for k in DENSE_FIELDS},
                keyframes=h5["keyframes"][()],
                frame_index=frame_index[pos],
                frames=frame_data,
                waypoints={k: h5[f"waypoints/{k}"][()] for k in WAYPOINT_FIELDS},
                instance_names={int(k): v for k, v in json.loads(_str(a["instance_names"])).items()},
                roles=json.loads(_str(a["roles"])),
                replayed=bool(a.get("replayed", False)),
            )
        except (OSError, KeyError) as e:  # corrupt chunk or missing dataset
            raise EpisodeError(path, f"read failed ({e})") from e


def _check_frame_shapes(path: Path, h5: h5py.File, cameras: list[str], frames: int, res: int) -> None:
    """EpisodeError unless every frame dataset of ``cameras`` exists with ``frames`` rows of the stored
    shape and dtype: a cheap check (no image is read) so a training run stops before its first step."""
    for cam in cameras:
        for k, (shape, dtype) in FRAME_FIELDS.items():
            name = f"frames/{cam}/{k}"
            if name not in h5:
                raise EpisodeError(path, f"missing dataset {name}")
            want = (frames, *(res if n is None else n for n in shape))
            ds = h5[name]
            if ds.ndim and ds.shape[0] != frames:
                raise EpisodeError(path, f"{name}: {ds.shape[0]} rows but frame_index has {frames}")
            if ds.shape != want or ds.dtype != dtype:
                raise EpisodeError(
                    path, f"{name}: {ds.dtype} {list(ds.shape)}, expected {np.dtype(dtype)} {list(want)}"
                )


def frame_observation(rec: EpisodeRecord, i: int) -> Observation:
    """Observation of stored frame ``i`` (a position in ``rec.frame_index``); no cameras without images."""
    step = int(rec.frame_index[i])
    d = rec.dense
    arms = {
        arm: ArmState(
            eef_pos=d["eef_pos"][step, j],
            eef_quat=d["eef_quat"][step, j],
            gripper_open=float(d["gripper_open"][step, j]),
            finger_joints=d["finger_joints"][step, j],
            joint_pos=d["joint_pos"][step, j],
            joint_vel=d["joint_vel"][step, j],
        )
        for j, arm in enumerate(ARMS)
    }
    cams = {
        cam: CameraFrame(**{k: f[k][i] for k in FRAME_FIELDS})
        for cam, f in rec.frames.items()
        if all(k in f for k in IMAGE_FIELDS)
    }
    return Observation(arms=arms, cameras=cams, step=step)


def _read_all(path: Path, ds: h5py.Dataset, block: int = 16) -> int:
    """Read a dataset fully, in blocks along axis 0 so big image stacks need little memory; returns the
    number of non-finite values (0 for integer data)."""
    floating = np.issubdtype(ds.dtype, np.floating)
    try:
        if ds.ndim == 0 or ds.size == 0:
            blocks = [ds[()]]
        else:
            blocks = (ds[s : s + block] for s in range(0, ds.shape[0], block))
        return sum(int((~np.isfinite(b)).sum()) if floating else 0 for b in blocks)
    except OSError as e:
        raise EpisodeError(path, f"{ds.name}: unreadable data ({e})") from e


@_episode_errors
def validate_episode(path: Path) -> None:
    """Raise EpisodeError for anything wrong with the file; reads every byte of data to find bad chunks."""
    path = Path(path)
    with _open(path) as h5:
        dtypes = {f"dense/{k}": d for k, (_, d) in DENSE_FIELDS.items()}
        dtypes |= {"keyframes": np.int64, "frame_index": np.int64}
        dtypes |= {f"waypoints/{k}": d for k, (_, d) in WAYPOINT_FIELDS.items()}
        try:
            cameras = json.loads(_str(h5.attrs["cameras"]))
            json.loads(_str(h5.attrs["instance_names"]))
            json.loads(_str(h5.attrs["roles"]))
        except json.JSONDecodeError as e:
            raise EpisodeError(path, f"bad JSON attribute ({e})") from e
        for cam in cameras:
            if f"frames/{cam}" not in h5:
                raise EpisodeError(path, f"camera {cam!r} listed in attrs but missing under frames/")
            dtypes |= {f"frames/{cam}/{k}": d for k, (_, d) in FRAME_FIELDS.items()}
        extra = sorted(set(h5.get("frames", {})) - set(cameras))
        if extra:
            raise EpisodeError(path, f"frames/ has cameras {extra} not listed in attrs")
        for name, dtype in dtypes.items():
            if name not in h5:
                raise EpisodeError(path, f"missing dataset {name}")
            if h5[name].dtype != dtype:
                raise EpisodeError(path, f"{name}: dtype {h5[name].dtype}, expected {np.dtype(dtype)}")
            bad = _read_all(path, h5[name])
            if bad and name.startswith("frames/"):  # NaN depth: training drops those points with a
                # warning; a dataset check says which file and camera (dense NaNs are checked below)
                raise EpisodeError(path, f"{name}: {bad} non-finite values")
        # lengths and shapes, via the same checks write_episode applies
        t = int(h5.attrs["num_control_steps"])
        if len(h5["dense/joint_pos"]) != t:
            raise EpisodeError(
                path, f"num_control_steps is {t} but dense has {len(h5['dense/joint_pos'])} rows"
            )
        try:
            rec = read_episode(path, load_images=False)
            for cam in cameras:  # shapes only, to avoid loading images a second time
                for k in IMAGE_FIELDS:
                    ds = h5[f"frames/{cam}/{k}"]
                    rec.frames[cam][k] = np.broadcast_to(np.zeros((), ds.dtype), ds.shape)
            _validate_record(rec)
        except EpisodeError:
            raise
        except ValueError as e:
            raise EpisodeError(path, str(e)) from e
        for k in DENSE_FIELDS:
            bad = np.argwhere(~np.isfinite(rec.dense[k]))
            if len(bad):
                raise EpisodeError(
                    path, f"dense/{k} has NaN/inf ({len(bad)} values, first at step {bad[0][0]})"
                )
        steps = rec.waypoints["reached_step"]
        if steps.size and (steps.min() < 0 or steps.max() >= t):
            raise EpisodeError(path, f"waypoints/reached_step outside [0, {t})")
        if not np.isin(rec.waypoints["active_arm"], (0, 1, 2)).all():
            raise EpisodeError(path, "waypoints/active_arm must be 0 (right), 1 (left) or 2 (both)")
