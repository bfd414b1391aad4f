"""SE(3) training augmentation: one rigid world transform applied to everything a sample holds.

The transform is a yaw about the vertical axis through the workspace centre (the bounds centre) followed
by a translation, as in PerAct / PerAct2 (translation up to +-12.5% of the bounds' extent in x and y, 2.5% in z, yaw
in +-45 degrees in 5-degree steps). Unlike upstream (which moved only the point cloud and the input
cameras), it is applied to the point cloud, every pose (both arms' targets, the world-model actions,
the proprioceptive end-effector poses) and every camera's extrinsics, current *and* next keyframe. A
rigid motion of scene and cameras together leaves every image unchanged, so renders of the augmented
scene from the augmented cameras still match the stored images, and targets still match the scene.

Conventions: world frame z up; points [..., 3]; quaternions xyzw (scipy, mgpp.sim.types); extrinsics
camera-to-world [..., 4, 4], OpenCV axes. Intrinsics are untouched by a rigid motion.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from mgpp.geometry.voxel import SCENE_BOUNDS, Bounds

# Translation range per axis (x, y, z), as a fraction of the bounds' extent. PerAct2 uses 0.125 on every
# axis, but its bounds leave ~15 cm below the table; SCENE_BOUNDS end 2 cm below the table top, so a z
# shift of +-8.6 cm (0.125 x 0.69 m) pushed the table and the objects' bases out of the grid in a large
# share of samples, a view evaluation never sees. z keeps +-1.7 cm (0.025), inside that margin.
TRANS_FRAC = (0.125, 0.125, 0.025)
YAW_DEG = 45.0  # yaw range, degrees (PerAct2 rotation augmentation [0, 0, 45])
YAW_STEP_DEG = 5.0  # yaw is drawn on this grid, the Euler bin width, so augmented targets stay on bins


class Pose(NamedTuple):
    """A position and an xyzw quaternion, optionally batched over leading dims."""

    pos: np.ndarray  # [..., 3] world frame, metres
    quat: np.ndarray  # [..., 4] xyzw


@dataclass
class Augmented:
    """Augmented copies of a sample's geometry, the transform used and whether all poses stayed in bounds."""

    points: dict[str, np.ndarray]  # same names, shapes and dtypes as the input
    poses: dict[str, Pose]
    cameras: dict[str, Any]  # same names and container kinds (array / list / dict) as the input
    transform: np.ndarray  # [4, 4] float64 world-to-world transform that was applied
    in_bounds: bool  # every pose position lies inside the bounds (inclusive)
    tries: int = field(default=1)  # draws made by augment_within_bounds (1 for augment)
    fell_back: bool = False  # augment_within_bounds found no draw that kept the checked poses inside


def _split_bounds(bounds: Bounds) -> tuple[np.ndarray, np.ndarray]:
    b = np.asarray(bounds, dtype=np.float64).reshape(-1)
    if b.size != 6 or not np.isfinite(b).all() or not (b[3:] > b[:3]).all():
        raise ValueError(f"augment: bounds must be finite (xmin, ymin, zmin, xmax, ymax, zmax), got {b}")
    return b[:3], b[3:]


def sample_se3(
    rng: np.random.Generator,
    bounds: Bounds = SCENE_BOUNDS,
    trans_frac: float | tuple[float, float, float] = TRANS_FRAC,
    yaw_deg: float = YAW_DEG,
    yaw_step_deg: float = YAW_STEP_DEG,
) -> np.ndarray:
    """A random world transform [4, 4]: yaw about the bounds centre's vertical axis, then a translation.

    Yaw is uniform over the multiples of `yaw_step_deg` in [-yaw_deg, yaw_deg]; the translation is
    uniform in +-trans_frac * extent per axis. The bounds centre maps to centre + translation.
    """
    lo, hi = _split_bounds(bounds)
    trans_frac = np.broadcast_to(np.asarray(trans_frac, dtype=np.float64), (3,))
    if (trans_frac < 0).any() or yaw_deg < 0 or yaw_step_deg <= 0:
        raise ValueError(
            f"sample_se3: need trans_frac >= 0, yaw_deg >= 0, yaw_step_deg > 0; "
            f"got {trans_frac.tolist()}, {yaw_deg}, {yaw_step_deg}"
        )
    steps = int(math.floor(yaw_deg / yaw_step_deg + 1e-9))  # 9 at 45 / 5
    yaw = math.radians(int(rng.integers(-steps, steps + 1)) * yaw_step_deg)
    trans = rng.uniform(-1.0, 1.0, size=3) * trans_frac * (hi - lo)  # [3]
    centre = (lo + hi) / 2
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    transform = np.eye(4)
    transform[:3, :3] = rot
    # x -> rot (x - centre) + centre + trans
    transform[:3, 3] = centre - rot @ centre + trans
    return transform


def _check_transform(transform: np.ndarray) -> np.ndarray:
    t = np.asarray(transform, dtype=np.float64)
    if t.shape != (4, 4) or not np.isfinite(t).all():
        raise ValueError(f"augment: transform must be a finite [4, 4] matrix, got shape {t.shape}")
    rot = t[:3, :3]
    if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0:
        raise ValueError("augment: transform's rotation block is not a proper rotation")
    return t


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points [..., 3] mapped by the world transform [4, 4]; a new array of the input's dtype."""
    t = _check_transform(transform)
    p = np.asarray(points)
    if p.shape[-1:] != (3,):
        raise ValueError(f"transform_points: points must be [..., 3], got shape {p.shape}")
    dtype = p.dtype if np.issubdtype(p.dtype, np.floating) else np.float64
    return (p.astype(np.float64) @ t[:3, :3].T + t[:3, 3]).astype(dtype)


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of xyzw quaternions [..., 4] (broadcasting)."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def transform_pose(transform: np.ndarray, pos: np.ndarray, quat: np.ndarray) -> Pose:
    """A pose (position [..., 3], xyzw quaternion [..., 4]) mapped by the world transform [4, 4].

    The quaternion is the Hamilton product q_T * q, normalised, with q_T's scalar part >= 0. Then
    dot(q', q) = w(q_T) >= 0, so the sign never flips relative to the input: no canonicalisation
    (w >= 0), which would make a trajectory's quaternions jump sign between frames.
    """
    t = _check_transform(transform)
    p, q = np.asarray(pos), np.asarray(quat)
    if q.shape[-1:] != (4,) or p.shape[-1:] != (3,) or p.shape[:-1] != q.shape[:-1]:
        raise ValueError(f"transform_pose: need pos [..., 3] and quat [..., 4], got {p.shape} and {q.shape}")
    q64 = q.astype(np.float64)
    norm = np.linalg.norm(q64, axis=-1, keepdims=True)
    if not (np.isfinite(norm).all() and (norm > 1e-8).all()):
        raise ValueError("transform_pose: quaternions must be finite and non-zero")
    q_t = Rotation.from_matrix(t[:3, :3]).as_quat()  # [4] xyzw
    q_t = q_t if q_t[3] >= 0 else -q_t
    out = _quat_mul(q_t, q64 / norm)
    out /= np.linalg.norm(out, axis=-1, keepdims=True)
    qdtype = q.dtype if np.issubdtype(q.dtype, np.floating) else np.float64
    return Pose(transform_points(t, p), out.astype(qdtype))


def transform_extrinsics(transform: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """Camera-to-world poses [..., 4, 4] moved with the world: E' = T E.

    A world point x seen by E at camera coordinates E^-1 x is moved to T x, which E' sees at
    E^-1 T^-1 T x = E^-1 x: the same pixel at the same depth, so the image is unchanged.
    """
    t = _check_transform(transform)
    e = np.asarray(extrinsics)
    if e.shape[-2:] != (4, 4):
        raise ValueError(f"transform_extrinsics: extrinsics must be [..., 4, 4], got shape {e.shape}")
    dtype = e.dtype if np.issubdtype(e.dtype, np.floating) else np.float64
    return (t @ e.astype(np.float64)).astype(dtype)


def _map_cameras(transform: np.ndarray, value: Any, where: str) -> Any:
    """Extrinsics held as an array [..., 4, 4], a list/tuple of them or a dict of them, same kind back."""
    if isinstance(value, Mapping):
        return {k: _map_cameras(transform, v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_map_cameras(transform, v, f"{where}[{i}]") for i, v in enumerate(value)]
    try:
        return transform_extrinsics(transform, value)
    except ValueError as err:
        raise ValueError(f"augment: cameras {where!r}: {err}") from None


def poses_in_bounds(poses: Mapping[str, Pose | tuple], bounds: Bounds = SCENE_BOUNDS) -> bool:
    """Whether every position of every pose lies inside the bounds (inclusive)."""
    lo, hi = _split_bounds(bounds)
    for pose in poses.values():
        p = np.asarray(pose[0], dtype=np.float64)
        if not ((p >= lo) & (p <= hi)).all():
            return False
    return True


def augment(
    rng: np.random.Generator,
    points: Mapping[str, np.ndarray] | None = None,
    poses: Mapping[str, Pose | tuple[np.ndarray, np.ndarray]] | None = None,
    cameras: Mapping[str, Any] | None = None,
    bounds: Bounds = SCENE_BOUNDS,
    enabled: bool = True,
    transform: np.ndarray | None = None,
    trans_frac: float | tuple[float, float, float] = TRANS_FRAC,
    yaw_deg: float = YAW_DEG,
    yaw_step_deg: float = YAW_STEP_DEG,
) -> Augmented:
    """Augmented copies of named point arrays, poses and camera extrinsics under one random transform.

    points: name -> [..., 3] world points. poses: name -> (pos [..., 3], quat [..., 4] xyzw).
    cameras: name (e.g. "current", "next") -> camera-to-world extrinsics, as an array [..., 4, 4], a
    list of [4, 4] or a dict camera -> [4, 4]. Inputs are never modified. `enabled=False` returns
    copies under the identity (no draw from rng); `transform` overrides the draw. `in_bounds` says
    whether every pose position is inside `bounds`, so a caller can redraw (augment_within_bounds).
    """
    if transform is None:
        transform = sample_se3(rng, bounds, trans_frac, yaw_deg, yaw_step_deg) if enabled else np.eye(4)
    t = _check_transform(transform)
    out_points = {}
    for name, p in (points or {}).items():
        try:
            out_points[name] = transform_points(t, p)
        except ValueError as err:
            raise ValueError(f"augment: points {name!r}: {err}") from None
    out_poses = {}
    for name, pose in (poses or {}).items():
        if len(pose) != 2:
            raise ValueError(f"augment: pose {name!r} must be (pos, quat), got {len(pose)} items")
        try:
            out_poses[name] = transform_pose(t, pose[0], pose[1])
        except ValueError as err:
            raise ValueError(f"augment: pose {name!r}: {err}") from None
    out_cams = {name: _map_cameras(t, v, name) for name, v in (cameras or {}).items()}
    return Augmented(out_points, out_poses, out_cams, t, poses_in_bounds(out_poses, bounds))


def augment_within_bounds(
    rng: np.random.Generator,
    points: Mapping[str, np.ndarray] | None = None,
    poses: Mapping[str, Pose | tuple[np.ndarray, np.ndarray]] | None = None,
    cameras: Mapping[str, Any] | None = None,
    bounds: Bounds = SCENE_BOUNDS,
    enabled: bool = True,
    max_tries: int = 10,
    check: Collection[str] | None = None,
    **sample_kwargs: float,
) -> Augmented:
    """`augment`, redrawn until every checked pose is inside the bounds (at most `max_tries` draws).

    `check` names the poses that must stay inside (default: all). If no draw succeeds the sample is
    returned un-augmented (identity): a target moved out of the grid cannot be discretized, and
    clamping it would teach a border voxel the robot never visited. `tries` reports the draws made and
    `fell_back` that none succeeded (the trainer logs how often: `aug_fallback` in metrics.jsonl).
    """
    if max_tries < 1:
        raise ValueError(f"augment_within_bounds: max_tries must be >= 1, got {max_tries}")
    unknown = set(check or ()) - set(poses or {})
    if unknown:
        raise ValueError(f"augment_within_bounds: check names unknown poses {sorted(unknown)}")
    names = set(poses or {}) if check is None else set(check)

    def result(res: Augmented) -> Augmented:
        res.in_bounds = poses_in_bounds({k: v for k, v in res.poses.items() if k in names}, bounds)
        return res

    if not enabled:
        return result(augment(rng, points, poses, cameras, bounds, enabled=False))
    for tries in range(1, max_tries + 1):
        # Draw the transform first and test it on the checked poses only, so failed draws cost nothing.
        t = sample_se3(rng, bounds, **sample_kwargs)
        moved = {k: transform_pose(t, *poses[k]) for k in names} if poses else {}
        if poses_in_bounds(moved, bounds):
            res = result(augment(rng, points, poses, cameras, bounds, transform=t))
            res.tries = tries
            return res
    res = result(augment(rng, points, poses, cameras, bounds, enabled=False))
    res.tries, res.fell_back = max_tries, True
    return res


class SampleAugmentation:
    """`SampleDataset` transform: one SE(3) draw per sample, applied to both arms' next-keyframe actions,
    both arms' current poses (the proprioceptive poses) and every camera's extrinsics in the current and
    next-keyframe observations.

    Images, depth and intrinsics stay as they are: a point cloud back-projected with the augmented
    extrinsics *is* the augmented cloud, and rendering it from the augmented cameras gives the original
    images. (The rest of proprioception, gripper, fingers and time, is frame-independent.) Targets are
    discretized by the Dataset after this runs. Redraws until both actions stay inside `bounds`.
    Deterministic per (seed, draw) when the sample carries a ``draw`` key (a step-indexed sampler: the
    same for any number of workers, and after a resume); else per (seed, worker seed, call count).
    """

    def __init__(
        self,
        bounds: Bounds = SCENE_BOUNDS,
        seed: int = 0,
        enabled: bool = True,
        max_tries: int = 10,
        yaw_deg: float = YAW_DEG,  # yaw drawn within +- this (degrees, on the YAW_STEP_DEG grid)
        trans_frac: tuple[float, float, float] = TRANS_FRAC,  # per-axis shift range, fraction of the extent
    ):
        self.bounds, self.seed, self.enabled, self.max_tries = bounds, int(seed), enabled, max_tries
        self.yaw_deg, self.trans_frac = float(yaw_deg), tuple(float(f) for f in trans_frac)
        self._calls = 0

    def __call__(self, sample: dict) -> dict:
        import torch.utils.data  # local: keeps this module numpy-only for callers outside training

        if "draw" in sample:  # from a step-indexed sampler: a pure function of the stream position
            rng = np.random.default_rng([self.seed, 1, int(sample["draw"])])
        else:
            info = torch.utils.data.get_worker_info()
            worker = 0 if info is None else int(info.seed % 2**32)
            rng = np.random.default_rng([self.seed, 0, worker, self._calls])
        self._calls += 1
        action = sample["action"]
        n_arms = len(action["pos"])
        poses = {f"action{j}": (action["pos"][j], action["quat"][j]) for j in range(n_arms)}
        current = sample.get("pose")
        if current is not None:
            poses.update({f"pose{j}": (current["pos"][j], current["quat"][j]) for j in range(n_arms)})
        cameras = {
            f"{key}/{cam}": frame["extrinsics"]
            for key in ("obs", "next_obs")
            for cam, frame in sample[key].items()
        }
        res = augment_within_bounds(
            rng,
            poses=poses,
            cameras=cameras,
            bounds=self.bounds,
            enabled=self.enabled,
            max_tries=self.max_tries,
            check=[f"action{j}" for j in range(n_arms)],  # targets must stay in the grid; poses may not
            yaw_deg=self.yaw_deg,
            trans_frac=self.trans_frac,
        )
        out = {**sample, "action": dict(action), "augmentation": res.transform.astype(np.float32)}
        out["augment_fallback"] = np.float32(res.fell_back)  # counted by the trainer
        out["action"]["pos"] = np.stack([res.poses[f"action{j}"].pos for j in range(n_arms)])
        out["action"]["quat"] = np.stack([res.poses[f"action{j}"].quat for j in range(n_arms)])
        if current is not None:
            out["pose"] = {
                "pos": np.stack([res.poses[f"pose{j}"].pos for j in range(n_arms)]),
                "quat": np.stack([res.poses[f"pose{j}"].quat for j in range(n_arms)]),
            }
        for key in ("obs", "next_obs"):
            out[key] = {
                cam: {**frame, "extrinsics": res.cameras[f"{key}/{cam}"]}
                for cam, frame in sample[key].items()
            }
        return out


__all__ = [
    "Augmented",
    "SampleAugmentation",
    "Pose",
    "augment",
    "augment_within_bounds",
    "poses_in_bounds",
    "sample_se3",
    "transform_extrinsics",
    "transform_points",
    "transform_pose",
]
