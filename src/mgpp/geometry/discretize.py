"""Per-arm keyframe action <-> PerAct2's discrete targets (voxel index, Euler bins, gripper, collisions).

Quaternions are xyzw (scalar last), the convention of mgpp.sim.types and of scipy's `Rotation.from_quat`.
Euler angles are scipy's extrinsic "xyz" in degrees, as PerAct2 uses; each angle is shifted to [0, 360)
and rounded to the nearest multiple of the resolution, so bin k is centred at k * res - 180 degrees and
covers +-res/2 around it (bin 72 at 5 degrees wraps to bin 0). With "xyz" the middle angle lies in
[-90, 90], so the y bins only use 18..54 of the 72.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from mgpp.errors import UserError
from mgpp.geometry.voxel import SCENE_BOUNDS, Bounds, voxel_to_world, world_to_voxel
from mgpp.sim.types import ArmAction

ROTATION_RESOLUTION = 5.0  # degrees per Euler bin (PerAct2)
EULER_SEQ = "xyz"  # scipy convention (lower case: extrinsic axes)


def rotation_bins(resolution: float = ROTATION_RESOLUTION) -> int:
    """Number of bins per Euler axis (72 at 5 degrees)."""
    n = 360.0 / resolution
    if abs(n - round(n)) > 1e-9:
        raise ValueError(f"rotation resolution {resolution} degrees does not divide 360")
    return int(round(n))


def quat_to_euler_bins(quat: np.ndarray, resolution: float = ROTATION_RESOLUTION) -> np.ndarray:
    """Euler bins [..., 3] int64 of unit-or-not quaternions [..., 4] xyzw."""
    q = np.asarray(quat, dtype=np.float64)
    if q.shape[-1] != 4 or not np.isfinite(q).all():
        raise ValueError(
            f"quat_to_euler_bins: expected finite xyzw quaternions [..., 4], got shape {q.shape}"
        )
    euler = (
        Rotation.from_quat(q.reshape(-1, 4)).as_euler(EULER_SEQ, degrees=True) + 180.0
    )  # [N, 3] in [0, 360]
    bins = np.round(euler / resolution).astype(np.int64) % rotation_bins(resolution)
    return bins.reshape(q.shape[:-1] + (3,))


def euler_bins_to_degrees(bins: np.ndarray, resolution: float = ROTATION_RESOLUTION) -> np.ndarray:
    """Bin-centre Euler angles [..., 3] in degrees, in [-180, 180)."""
    return np.asarray(bins, dtype=np.float64) * resolution - 180.0


def euler_bins_to_quat(bins: np.ndarray, resolution: float = ROTATION_RESOLUTION) -> np.ndarray:
    """Unit quaternions [..., 4] xyzw at the bin centres [..., 3]."""
    b = np.asarray(bins)
    if b.shape[-1] != 3:
        raise ValueError(f"euler_bins_to_quat: expected bins [..., 3], got shape {b.shape}")
    if b.size and (b.min() < 0 or b.max() >= rotation_bins(resolution)):
        raise ValueError(f"euler_bins_to_quat: bins must be in 0..{rotation_bins(resolution) - 1}")
    euler = euler_bins_to_degrees(b.reshape(-1, 3), resolution)
    q = Rotation.from_euler(EULER_SEQ, euler, degrees=True).as_quat()  # [N, 4] xyzw
    return q.reshape(b.shape[:-1] + (4,))


@dataclass
class DiscreteArmAction:
    """One arm's keyframe target in PerAct2's classification form."""

    trans_index: np.ndarray  # [3] int64 voxel index (x, y, z) in the grid of `bounds` and `size`
    rot_bins: np.ndarray  # [3] int64 Euler bins, see the module docstring
    gripper_open: int  # 1 open, 0 closed
    ignore_collisions: int  # 1 ignore, 0 plan around collisions


def discretize_arm(
    action: ArmAction, bounds: Bounds = SCENE_BOUNDS, size: int = 100, resolution: float = ROTATION_RESOLUTION
) -> DiscreteArmAction:
    """Discrete targets of one arm's continuous keyframe action; raises if its position is out of bounds.

    Out-of-bounds positions are an error rather than a clamp: a clamped target would teach the policy
    a border voxel it never visited (augmentation should re-draw instead).
    """
    pos = np.asarray(action.pos, dtype=np.float64)
    lo, hi = np.asarray(bounds[:3], float), np.asarray(bounds[3:], float)
    if pos.shape != (3,) or not np.isfinite(pos).all() or (pos < lo).any() or (pos > hi).any():
        raise UserError(f"discretize_arm: position {pos.tolist()} is outside the bounds {tuple(bounds)}")
    return DiscreteArmAction(
        trans_index=world_to_voxel(pos, bounds, size),
        rot_bins=quat_to_euler_bins(action.quat, resolution),
        gripper_open=int(float(action.gripper_open) > 0.5),
        ignore_collisions=int(float(action.ignore_collisions) > 0.5),
    )


def continuous_arm(
    d: DiscreteArmAction,
    bounds: Bounds = SCENE_BOUNDS,
    size: int = 100,
    resolution: float = ROTATION_RESOLUTION,
) -> ArmAction:
    """The continuous action at the bin centres: voxel centre, bin-centre rotation (xyzw), 0/1 flags."""
    return ArmAction(
        pos=voxel_to_world(np.asarray(d.trans_index, dtype=np.int64), bounds, size),
        quat=euler_bins_to_quat(d.rot_bins, resolution),
        gripper_open=float(d.gripper_open),
        ignore_collisions=float(d.ignore_collisions),
    )


def clip_to_bounds(pos: np.ndarray, bounds: Bounds) -> np.ndarray:
    """Positions [..., 3] clipped into ``bounds``: a decoded border voxel becomes the nearest executable
    point (the grid reaches 2 cm past the executor's workspace, e.g. z-index 1 at 50^3 is 4 mm too low)."""
    b = np.asarray(bounds, dtype=np.float64)
    return np.clip(np.asarray(pos, dtype=np.float64), b[:3], b[3:])
