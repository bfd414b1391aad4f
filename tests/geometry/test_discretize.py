"""Action discretization: continuous pose -> bins -> pose within half a bin, conventions, flags."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mgpp.geometry.discretize import (
    EULER_SEQ,
    continuous_arm,
    discretize_arm,
    euler_bins_to_degrees,
    euler_bins_to_quat,
    quat_to_euler_bins,
    rotation_bins,
)
from mgpp.geometry.voxel import SCENE_BOUNDS
from mgpp.sim.executor import WORKSPACE_BOUNDS
from mgpp.sim.types import ArmAction

SIZE = 100


def wrapped_deg(a: np.ndarray) -> np.ndarray:
    """Angle differences folded into [-180, 180)."""
    return (a + 180.0) % 360.0 - 180.0


def test_random_poses_round_trip_within_half_a_bin():
    rng = np.random.default_rng(0)
    n = 400
    lo, hi = np.array(WORKSPACE_BOUNDS[:3]), np.array(WORKSPACE_BOUNDS[3:])
    pos = lo + rng.random((n, 3)) * (hi - lo)
    rot = Rotation.random(n, random_state=1)
    half_voxel = (np.array(SCENE_BOUNDS[3:]) - np.array(SCENE_BOUNDS[:3])) / SIZE / 2
    for i in range(n):
        a = ArmAction(
            pos=pos[i], quat=rot[i].as_quat(), gripper_open=float(i % 2), ignore_collisions=float(i % 3 == 0)
        )
        d = discretize_arm(a, SCENE_BOUNDS, SIZE)
        assert d.trans_index.shape == (3,) and ((d.trans_index >= 0) & (d.trans_index < SIZE)).all()
        assert ((d.rot_bins >= 0) & (d.rot_bins < 72)).all()
        back = continuous_arm(d, SCENE_BOUNDS, SIZE)
        assert (np.abs(back.pos - a.pos) <= half_voxel + 1e-12).all()
        euler = rot[i].as_euler(EULER_SEQ, degrees=True)
        assert (np.abs(wrapped_deg(euler_bins_to_degrees(d.rot_bins) - euler)) <= 2.5 + 1e-9).all()
        # Three per-axis errors of <= 2.5 degrees compose to at most 7.5 degrees of rotation.
        assert np.degrees((Rotation.from_quat(back.quat) * rot[i].inv()).magnitude()) <= 7.5 + 1e-6
        assert (back.gripper_open, back.ignore_collisions) == (a.gripper_open, a.ignore_collisions)
        if (
            abs(euler_bins_to_degrees(d.rot_bins[1])) != 90
        ):  # bin centres off gimbal lock re-bin to themselves
            assert np.array_equal(quat_to_euler_bins(back.quat), d.rot_bins)


def test_conventions_xyzw_and_wrap_around():
    assert rotation_bins() == 72
    yaw90 = np.array([0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)])  # xyzw: 90 degrees about world z
    assert quat_to_euler_bins(yaw90).tolist() == [36, 36, 54]  # (0, 0, 90) + 180, / 5
    assert quat_to_euler_bins(-yaw90).tolist() == [36, 36, 54]  # q and -q are the same rotation
    # 179 degrees rounds up across +180 into bin 0 (centre -180): 1 degree away, not 359.
    q = Rotation.from_euler(EULER_SEQ, [179.0, 10.0, -178.9], degrees=True).as_quat()
    assert quat_to_euler_bins(q).tolist() == [0, 38, 0]
    back = Rotation.from_quat(euler_bins_to_quat(np.array([0, 38, 0])))
    assert np.degrees((back * Rotation.from_quat(q).inv()).magnitude()) < 2.5
    batch = quat_to_euler_bins(np.stack([yaw90, q])[None])  # leading dims are kept
    assert batch.shape == (1, 2, 3)


def test_flags_and_errors():
    pose = dict(pos=np.array([0.0, 0.0, 1.0]), quat=np.array([0.0, 0.0, 0.0, 1.0]))
    d = discretize_arm(ArmAction(**pose, gripper_open=0.9, ignore_collisions=0.1))
    assert (d.gripper_open, d.ignore_collisions) == (1, 0)
    d = discretize_arm(ArmAction(**pose, gripper_open=0.0, ignore_collisions=1.0))
    assert (d.gripper_open, d.ignore_collisions) == (0, 1)
    with pytest.raises(ValueError, match="outside the bounds"):
        discretize_arm(ArmAction(pos=np.array([0.0, 0.0, 0.5]), quat=pose["quat"], gripper_open=1.0))
    with pytest.raises(ValueError, match="bins must be in"):
        euler_bins_to_quat(np.array([0, 72, 0]))
    with pytest.raises(ValueError, match="does not divide 360"):
        rotation_bins(7.0)
