"""Camera poses: sim's look_at (OpenCV pose) and look_at_quat (MuJoCo orientation) agree, the rig's
compiled cameras sit where look_at puts them, and geometry's invert_rigid inverts them."""

import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest
import torch

from mgpp.geometry.cameras import invert_rigid
from mgpp.sim.cameras import FIXED_CAMERAS, extrinsics, intrinsics, look_at, look_at_quat

MJ_TO_CV = np.diag([1.0, -1.0, -1.0])  # MuJoCo cameras look along -z with y up; OpenCV along +z, y down


def _poses():
    rng = np.random.default_rng(0)
    rig = [(np.array(c.pos), np.array(c.target)) for c in FIXED_CAMERAS.values()]
    return rig + [(rng.uniform(-2, 2, 3), rng.uniform(-0.5, 0.5, 3)) for _ in range(20)]


@pytest.mark.parametrize("eye, target", _poses())
def test_look_at_quat_is_look_at_in_mujoco_axes(eye, target):
    pose = look_at(eye, target)
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, look_at_quat(eye, target))
    np.testing.assert_allclose(rot.reshape(3, 3) @ MJ_TO_CV, pose[:3, :3], atol=1e-12)
    np.testing.assert_allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3), atol=1e-12)
    forward = (target - eye) / np.linalg.norm(target - eye)
    np.testing.assert_allclose(pose[:3, 2], forward, atol=1e-12)  # OpenCV z looks at the target
    assert pose[2, 1] < 0  # image y points down the world's z


def test_rig_cameras_compile_to_their_look_at_poses():
    from mgpp.sim.cameras import add_fixed_cameras

    root = ET.fromstring("<mujoco><worldbody><geom type='plane' size='1 1 0.1'/></worldbody></mujoco>")
    add_fixed_cameras(root.find("worldbody"))
    model = mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    for name, cam in FIXED_CAMERAS.items():
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        np.testing.assert_allclose(extrinsics(data, cam_id), look_at(cam.pos, cam.target), atol=1e-6)
        assert model.cam_fovy[cam_id] == pytest.approx(cam.fovy)


def test_look_at_rejects_coincident_points_and_handles_looking_along_up():
    with pytest.raises(ValueError, match="coincide"):
        look_at(np.zeros(3), np.zeros(3))
    down = look_at(np.array([0.0, 0.0, 2.0]), np.array([0.0, 0.0, 0.8]))  # straight down the z-up axis
    np.testing.assert_allclose(down[:3, 2], [0.0, 0.0, -1.0])
    np.testing.assert_allclose(down[:3, :3].T @ down[:3, :3], np.eye(3), atol=1e-12)


def test_invert_rigid_is_the_inverse():
    poses = torch.from_numpy(np.stack([look_at(e, t) for e, t in _poses()]))  # float64
    inv = invert_rigid(poses)
    assert inv.dtype == torch.float64
    torch.testing.assert_close(inv, torch.linalg.inv(poses))
    torch.testing.assert_close(inv @ poses, torch.eye(4, dtype=torch.float64).expand_as(poses))
    assert invert_rigid(poses.float()).dtype == torch.float32


def test_intrinsics_centre_and_focal_length():
    k = intrinsics(90.0, 64, 48)
    np.testing.assert_allclose(k, [[24.0, 0, 32.0], [0, 24.0, 24.0], [0, 0, 1]], rtol=1e-6)
