"""SE(3) augmentation: the augmented cameras see the augmented scene exactly as the originals saw it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mgpp.data.augment import (
    augment,
    augment_within_bounds,
    sample_se3,
    transform_extrinsics,
    transform_points,
    transform_pose,
)
from mgpp.geometry.pointcloud import backproject
from mgpp.geometry.voxel import SCENE_BOUNDS

CAMS = ["front", "overhead", "wrist_left", "wrist_right"]
RES = 32
LO, HI = np.array(SCENE_BOUNDS[:3]), np.array(SCENE_BOUNDS[3:])


@pytest.fixture(scope="module")
def keyframes():
    """A real current observation and the observation after one keyframe move (the wrist cameras move)."""
    from mgpp.sim.env import BimanualEnv
    from mgpp.sim.types import ArmAction, BimanualAction

    env = BimanualEnv("bimanual_lift_tray", resolution=RES, cameras=CAMS)
    try:
        cur = env.reset(seed=0)
        step = np.array([0.05, 0.0, 0.05])
        act = BimanualAction(
            {
                a: ArmAction(pos=s.eef_pos + step, quat=s.eef_quat, gripper_open=1.0)
                for a, s in cur.arms.items()
            }
        )
        res = env.step(act)
        assert res.error is None, res.error
        return cur, res.obs
    finally:
        env.close()


def cloud(obs) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per camera: world points [N, 3], their pixel (row, col) [N, 2], their colours [N, 3]."""
    out = {}
    for name, f in obs.cameras.items():
        pts, valid = backproject(f.depth, f.intrinsics, f.extrinsics)
        rows, cols = np.nonzero(valid)
        out[name] = (pts[valid], np.stack([rows, cols], axis=1), f.rgb[valid])
    return out


def project(points: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray):
    """Continuous pixel coordinates (u, v) [N, 2] and depth [N] of world points in a camera."""
    e = extrinsics.astype(np.float64)
    cam = (points.astype(np.float64) - e[:3, 3]) @ e[:3, :3]  # world -> camera: R^T (x - t)
    z = cam[:, 2]
    uv = cam[:, :2] / z[:, None] * np.diag(intrinsics)[:2] + intrinsics[:2, 2]
    return uv, z


def zbuffer(points, intrinsics, extrinsics, h, w) -> np.ndarray:
    """Nearest-point depth image [H, W] (inf where nothing lands) of a point cloud."""
    uv, z = project(points, intrinsics, extrinsics)
    col, row = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ok = (z > 1e-6) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    img = np.full((h, w), np.inf)
    np.minimum.at(img, (row[ok], col[ok]), z[ok])
    return img


def yaw_and_translation(t: np.ndarray, bounds=SCENE_BOUNDS) -> tuple[float, np.ndarray]:
    centre = (np.array(bounds[:3]) + np.array(bounds[3:])) / 2
    yaw = math.degrees(math.atan2(t[1, 0], t[0, 0]))
    return yaw, (t[:3, :3] @ centre + t[:3, 3]) - centre  # where the centre went


def rotating_transform(seed: int = 3) -> np.ndarray:
    """A drawn transform with a yaw of at least 20 degrees, so the consistency tests see a real rotation."""
    rng = np.random.default_rng(seed)
    while True:
        t = sample_se3(rng)
        if abs(yaw_and_translation(t)[0]) >= 20:
            return t


@pytest.mark.parametrize("which", ["current", "next"])
def test_augmented_cameras_see_the_augmented_cloud_as_before(keyframes, which):
    obs = keyframes[0] if which == "current" else keyframes[1]
    per_cam = cloud(obs)
    points = {name: p for name, (p, _, _) in per_cam.items()}
    extr = {name: f.extrinsics for name, f in obs.cameras.items()}
    t = rotating_transform()
    aug = augment(np.random.default_rng(0), points=points, cameras={which: extr}, transform=t)
    merged = np.concatenate([points[c] for c in CAMS])
    merged_aug = np.concatenate([aug.points[c] for c in CAMS])
    for name, f in obs.cameras.items():
        e_aug = aug.cameras[which][name]
        assert e_aug.dtype == np.float32
        # Each camera's own points land on their pixel centres at the same depth.
        uv, z = project(aug.points[name], f.intrinsics, e_aug)
        rc = per_cam[name][1]
        centres = rc[:, ::-1] + 0.5  # (u, v) = (col, row) + 0.5
        assert np.abs(uv - centres).max() < 0.01, name
        np.testing.assert_allclose(z, f.depth[rc[:, 0], rc[:, 1]], atol=1e-4)
        # ... and carry the colour the real camera recorded there.
        col, row = np.floor(uv).astype(int).T
        np.testing.assert_array_equal(f.rgb[row, col], per_cam[name][2])
        # Every point of the merged cloud (all cameras) lands on the same pixel at the same depth,
        # so the z-buffered depth image is the same. (Colour z-buffers are not compared: the flat table
        # seen from above gives exact depth ties that float32 rounding breaks either way.)
        uv0, z0 = project(merged, f.intrinsics, f.extrinsics)
        uv1, z1 = project(merged_aug, f.intrinsics, e_aug)
        seen = (z0 > 0.01) & (uv0 >= 0).all(axis=1) & (uv0 <= RES).all(axis=1)  # inside the image
        assert seen.sum() > 100 and np.abs(uv1 - uv0)[seen].max() < 0.01, name
        np.testing.assert_allclose(z1, z0, atol=1e-4)
        before = zbuffer(merged, f.intrinsics, f.extrinsics, RES, RES)
        after = zbuffer(merged_aug, f.intrinsics, e_aug, RES, RES)
        np.testing.assert_array_equal(np.isinf(after), np.isinf(before))
        np.testing.assert_allclose(after[np.isfinite(before)], before[np.isfinite(before)], atol=1e-4)
        # Control: the augmented cloud from the *un-augmented* camera is a different picture.
        moved, _ = project(aug.points[name], f.intrinsics, f.extrinsics)
        assert np.abs(moved - centres).max() > 1.0, name


def test_next_keyframe_cameras_get_the_same_transform_as_current(keyframes):
    cur, nxt = keyframes
    cams = {
        "current": [cur.cameras[c].extrinsics for c in CAMS],
        "next": [nxt.cameras[c].extrinsics for c in CAMS],
    }
    t = rotating_transform()
    aug = augment(np.random.default_rng(0), cameras=cams, transform=t)
    for which, obs in (("current", cur), ("next", nxt)):
        assert isinstance(aug.cameras[which], list) and len(aug.cameras[which]) == len(CAMS)
        for e_aug, c in zip(aug.cameras[which], CAMS, strict=True):
            e = obs.cameras[c].extrinsics.astype(np.float64)
            np.testing.assert_allclose(e_aug, t @ e, atol=1e-5)
            # Relative camera poses (front -> every camera of the same keyframe) are unchanged.
            e0 = obs.cameras[CAMS[0]].extrinsics.astype(np.float64)
            a0 = aug.cameras[which][0].astype(np.float64)
            np.testing.assert_allclose(np.linalg.inv(a0) @ e_aug, np.linalg.inv(e0) @ e, atol=1e-5)
    # The wrist camera moved between keyframes, so "next" is a real second set of extrinsics.
    i = CAMS.index("wrist_left")
    assert np.abs(cams["next"][i] - cams["current"][i]).max() > 0.01


def test_poses_move_with_the_points(keyframes):
    cur, nxt = keyframes
    points = np.concatenate([p for p, _, _ in cloud(cur).values()])
    poses = {f"eef_{a}": (s.eef_pos, s.eef_quat) for a, s in cur.arms.items()}
    poses |= {f"target_{a}": (s.eef_pos, s.eef_quat) for a, s in nxt.arms.items()}
    t = rotating_transform()
    aug = augment(np.random.default_rng(0), points={"pc": points}, poses=poses, transform=t)
    for name, (pos, quat) in poses.items():
        r0, r1 = Rotation.from_quat(quat), Rotation.from_quat(aug.poses[name].quat)
        # Every point's coordinates in the end-effector frame are unchanged.
        local0 = r0.inv().apply(points - pos)
        local1 = r1.inv().apply(aug.points["pc"] - aug.poses[name].pos)
        np.testing.assert_allclose(local1, local0, atol=1e-5)
        # The eef orientation turned by exactly the transform's rotation.
        np.testing.assert_allclose((r1 * r0.inv()).as_matrix(), t[:3, :3], atol=1e-9)
    # The two arms' relative pose is unchanged too.
    rel0 = Rotation.from_quat(poses["eef_left"][1]).inv() * Rotation.from_quat(poses["eef_right"][1])
    rel1 = Rotation.from_quat(aug.poses["eef_left"].quat).inv() * Rotation.from_quat(
        aug.poses["eef_right"].quat
    )
    assert (rel0.inv() * rel1).magnitude() < 1e-9


def test_sampled_yaw_and_translation_ranges():
    rng = np.random.default_rng(0)
    extent = HI - LO
    yaws, trans = [], []
    for _ in range(400):
        t = sample_se3(rng)
        np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(t[2, :3], [0, 0, 1], atol=1e-12)  # a pure rotation about z
        np.testing.assert_allclose(t[3], [0, 0, 0, 1])
        yaw, tr = yaw_and_translation(t)
        yaws.append(yaw)
        trans.append(tr)
    yaws, trans = np.array(yaws), np.array(trans)
    steps = yaws / 5.0
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)
    assert set(np.round(steps).astype(int)) == set(range(-9, 10))  # all 19 yaw values, ends included
    frac = np.array([0.125, 0.125, 0.025])  # z is small: the bounds end 2 cm below the table top
    assert (np.abs(trans) <= frac * extent + 1e-12).all()
    assert (np.abs(trans).max(axis=0) > 0.9 * frac * extent).all()  # the range is used, per axis
    assert np.abs(trans[:, 2]).max() < 0.02  # the table (z = 0.80) never leaves the grid (z >= 0.78)
    # Rotation about the vertical axis through the bounds centre: the centre only translates.
    t = sample_se3(np.random.default_rng(1), yaw_deg=45, trans_frac=0.0)
    centre = (LO + HI) / 2
    np.testing.assert_allclose(transform_points(t, centre), centre, atol=1e-12)


def test_same_seed_same_transform_and_disabled_is_identity():
    a = sample_se3(np.random.default_rng(7))
    np.testing.assert_array_equal(a, sample_se3(np.random.default_rng(7)))
    assert not np.allclose(a, sample_se3(np.random.default_rng(8)))
    rng = np.random.default_rng(5)
    pts = {"pc": rng.normal(size=(50, 3)).astype(np.float32)}
    poses = {"arm": (np.array([0.1, 0.2, 1.0]), np.array([0.0, 0.0, 0.6, 0.8]))}
    cams = {"current": np.tile(np.eye(4, dtype=np.float32), (3, 1, 1))}
    r1 = augment(np.random.default_rng(11), pts, poses, cams)
    r2 = augment(np.random.default_rng(11), pts, poses, cams)
    np.testing.assert_array_equal(r1.points["pc"], r2.points["pc"])
    np.testing.assert_array_equal(r1.cameras["current"], r2.cameras["current"])
    off = augment(np.random.default_rng(11), pts, poses, cams, enabled=False)
    np.testing.assert_array_equal(off.transform, np.eye(4))
    np.testing.assert_array_equal(off.points["pc"], pts["pc"])
    np.testing.assert_allclose(off.poses["arm"].pos, poses["arm"][0])
    np.testing.assert_allclose(off.poses["arm"].quat, poses["arm"][1])
    np.testing.assert_array_equal(off.cameras["current"], cams["current"])
    assert off.points["pc"] is not pts["pc"] and off.cameras["current"] is not cams["current"]
    assert off.points["pc"].dtype == np.float32


def test_inputs_are_untouched():
    rng = np.random.default_rng(2)
    pts = {"pc": rng.normal(size=(20, 3)).astype(np.float32)}
    poses = {"arm": (np.array([0.1, 0.0, 1.0]), np.array([0.0, 0.0, 0.0, 1.0]))}
    cams = {"next": {"front": np.eye(4, dtype=np.float32)}}
    saved = (pts["pc"].copy(), poses["arm"][0].copy(), poses["arm"][1].copy(), cams["next"]["front"].copy())
    res = augment(np.random.default_rng(3), pts, poses, cams, transform=rotating_transform())
    res.points["pc"][:] = 0
    res.cameras["next"]["front"][:] = 0
    np.testing.assert_array_equal(pts["pc"], saved[0])
    np.testing.assert_array_equal(poses["arm"][0], saved[1])
    np.testing.assert_array_equal(poses["arm"][1], saved[2])
    np.testing.assert_array_equal(cams["next"]["front"], saved[3])


def test_quaternions_stay_unit_and_keep_their_sign():
    rng = np.random.default_rng(4)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[:100] *= np.sign(q[:100, 3:])  # half with w >= 0,
    q[100:] *= -np.sign(q[100:, 3:])  # half with w <= 0: neither sign is forced on the output
    pos = rng.uniform(LO, HI, size=(200, 3))
    for seed in range(5):
        t = sample_se3(np.random.default_rng(seed))
        out = transform_pose(t, pos, q)
        np.testing.assert_allclose(np.linalg.norm(out.quat, axis=1), 1.0, atol=1e-12)
        yaw = math.radians(yaw_and_translation(t)[0])
        # Same hemisphere as the input: dot(q', q) = cos(yaw / 2) > 0.
        np.testing.assert_allclose(np.sum(out.quat * q, axis=1), math.cos(yaw / 2), atol=1e-9)
        expect = Rotation.from_matrix(t[:3, :3]) * Rotation.from_quat(q)
        np.testing.assert_allclose(Rotation.from_quat(out.quat).as_matrix(), expect.as_matrix(), atol=1e-9)
    # A non-unit float32 quaternion comes back unit, in float32.
    out = transform_pose(np.eye(4), np.zeros(3, np.float32), np.array([0, 0, 0, 2.0], np.float32))
    assert out.quat.dtype == np.float32
    np.testing.assert_allclose(out.quat, [0, 0, 0, 1])


def test_within_bounds_redraws_and_falls_back_to_identity():
    # A target 1 cm inside the +x face: about half the draws push it out.
    near = np.array([HI[0] - 0.01, 0.0, 1.1])
    poses = {"target": (near, np.array([0.0, 0.0, 0.0, 1.0]))}
    plain = [augment(np.random.default_rng(s), poses=poses).in_bounds for s in range(40)]
    assert 0 < sum(plain) < 40  # the check really rejects some draws
    tries = []
    for s in range(40):
        res = augment_within_bounds(np.random.default_rng(s), poses=poses, max_tries=10)
        p = res.poses["target"].pos
        assert res.in_bounds and not res.fell_back and ((p >= LO) & (p <= HI)).all()
        tries.append(res.tries)
    assert max(tries) > 1
    # A pose that no draw can bring inside: identity after max_tries, reported out of bounds.
    far = {"target": (np.array([5.0, 0.0, 1.1]), np.array([0.0, 0.0, 0.0, 1.0])), "ok": poses["target"]}
    res = augment_within_bounds(np.random.default_rng(0), poses=far, max_tries=3)
    assert (res.tries, res.in_bounds, res.fell_back) == (3, False, True)
    np.testing.assert_array_equal(res.transform, np.eye(4))
    # Only the checked poses count.
    res = augment_within_bounds(np.random.default_rng(0), poses=far, check=["ok"], max_tries=50)
    assert res.in_bounds and not np.allclose(res.transform, np.eye(4))


def test_bad_inputs_name_what_and_where():
    t = np.eye(4)
    with pytest.raises(ValueError, match="points 'pc'"):
        augment(np.random.default_rng(0), points={"pc": np.zeros((4, 2))})
    with pytest.raises(ValueError, match="pose 'arm'"):
        augment(np.random.default_rng(0), poses={"arm": (np.zeros(3), np.zeros(4))})
    with pytest.raises(ValueError, match=r"cameras 'next\[1\]'"):
        augment(np.random.default_rng(0), cameras={"next": [np.eye(4), np.eye(3)]})
    with pytest.raises(ValueError, match="proper rotation"):
        transform_extrinsics(np.diag([1.0, 1.0, -1.0, 1.0]), np.eye(4))
    with pytest.raises(ValueError, match="bounds"):
        sample_se3(np.random.default_rng(0), bounds=(0, 0, 0, 1, -1, 1))
    with pytest.raises(ValueError, match="unknown poses"):
        augment_within_bounds(np.random.default_rng(0), poses={}, check=["x"])
    assert transform_points(t, np.zeros((2, 3), np.float32)).dtype == np.float32
