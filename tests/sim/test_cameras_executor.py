"""Camera geometry (intrinsics/extrinsics/depth agree with the world) and executor behaviour."""

import mujoco
import numpy as np
import pytest

from mgpp.sim.cameras import CameraRenderer
from mgpp.sim.env import LEFT_ARM, RIGHT_ARM, BimanualEnv
from mgpp.sim.experts import arm_action, hold, topdown_quat
from mgpp.sim.types import CAMERAS, BimanualAction

RES = 64


@pytest.fixture(scope="module")
def env():
    e = BimanualEnv("robosuite_two_arm_lift", resolution=RES)
    e.reset(seed=3)
    yield e
    e.close()


def back_project(depth, K, cam_to_world, mask):
    v, u = np.nonzero(mask)
    z = depth[v, u].astype(np.float64)
    x = (u + 0.5 - K[0, 2]) / K[0, 0] * z  # pixel centres at +0.5
    y = (v + 0.5 - K[1, 2]) / K[1, 1] * z
    pts = np.stack([x, y, z], 1)
    return pts @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]


def test_table_back_projects_onto_table_plane(env):
    model = env.env.sim.model._model
    table = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "table_visual")
    only_table = np.zeros(model.ngeom, np.int16)
    only_table[table] = 1
    renderer = CameraRenderer(model, RES, RES, CAMERAS, only_table)
    try:
        frames = renderer.render(env.env.sim.data._data)
    finally:
        renderer.close()
    top = env.env.table_offset[2]
    half = np.array(env.env.table_full_size[:2]) / 2 - 0.015
    for cam, f in frames.items():
        pts = back_project(f.depth, f.intrinsics, f.extrinsics, f.seg == 1)
        # keep the top face: the box's side faces lie at the table's xy boundary
        pts = pts[np.all(np.abs(pts[:, :2]) < half, axis=1)]
        assert len(pts) > 20, f"{cam}: table barely visible ({len(pts)} px)"
        err = np.abs(pts[:, 2] - top)
        assert np.percentile(err, 99) < 0.005, f"{cam}: table off its plane by {err.max() * 1000:.1f} mm"


def test_observation_fields(env):
    obs = env.observe()
    assert set(obs.cameras) == set(CAMERAS)
    for cam, f in obs.cameras.items():
        assert f.rgb.shape == (RES, RES, 3) and f.rgb.dtype == np.uint8, cam
        assert f.depth.shape == (RES, RES) and f.depth.dtype == np.float32, cam
        assert np.all(np.isfinite(f.depth)) and f.depth.min() > 0.01, cam
        assert f.seg.shape == (RES, RES), cam
        assert np.allclose(f.extrinsics[3], [0, 0, 0, 1]), cam
        R = f.extrinsics[:3, :3]
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-5), cam
    front = obs.cameras["front"].seg
    for inst in (LEFT_ARM, RIGHT_ARM, 3):  # both arms and the pot
        assert (front == inst).sum() > 0, env.instance_names[inst]
    for arm in ("right", "left"):
        s = obs.arms[arm]
        assert s.eef_pos.shape == (3,) and s.eef_quat.shape == (4,)
        assert np.isclose(np.linalg.norm(s.eef_quat), 1, atol=1e-6)
        assert s.joint_pos.shape == (7,) and s.joint_vel.shape == (7,) and s.finger_joints.shape == (2,)
    # the right arm stands at y<0 and the left at y>0
    assert obs.arms["right"].eef_pos[1] < 0 < obs.arms["left"].eef_pos[1]


def test_wrist_camera_follows_gripper(env):
    env.reset(seed=3, images=False)
    before = env.observe(["wrist_right"]).cameras["wrist_right"].extrinsics
    pos, _ = env.eef_pose("right")
    move = arm_action(pos + [0.05, 0.0, 0.05], topdown_quat(0.0), 1.0)
    res = env.step(BimanualAction({"right": move, "left": hold(env, "left")}), images=False)
    assert res.error is None
    after = env.observe(["wrist_right"]).cameras["wrist_right"].extrinsics
    assert np.linalg.norm(after[:3, 3] - before[:3, 3]) > 0.04


def test_executor_reaches_a_10cm_move(env):
    env.reset(seed=4, images=False)
    pos, _ = env.eef_pose("left")
    target = arm_action(pos + [0.08, -0.05, -0.05], topdown_quat(np.radians(20)), 1.0)
    res = env.step(BimanualAction({"right": hold(env, "right"), "left": target}), images=False)
    assert res.error is None
    assert res.pos_error["left"] < 0.01 and res.rot_error["left"] < 3.0
    assert 5 <= res.control_steps <= 80


def test_out_of_bounds_and_nan_targets_are_errors_not_crashes(env):
    env.reset(seed=5, images=False)
    far = arm_action([2.0, 0.0, 1.0], topdown_quat(), 1.0)
    res = env.step(BimanualAction({"right": far, "left": hold(env, "left")}), images=False)
    assert res.error is not None and "outside the workspace" in res.error and "right" in res.error
    nan = arm_action([np.nan, 0.0, 1.0], topdown_quat(), 1.0)
    res = env.step(BimanualAction({"right": hold(env, "right"), "left": nan}), images=False)
    assert res.error is not None and "not finite" in res.error
    assert res.control_steps == 0


def test_unreachable_target_ends_with_error_in_bounded_steps(env):
    env.reset(seed=6, images=False)
    unreachable = arm_action([0.44, 0.64, 0.81], topdown_quat(), 1.0)  # ~1.35 m from the right base
    res = env.step(BimanualAction({"right": unreachable, "left": hold(env, "left")}), images=False)
    assert res.error is not None and res.error.startswith("unreachable") and "right arm" in res.error
    cfg = env.executor.cfg
    assert res.control_steps <= cfg.max_move_steps + cfg.settle_steps + cfg.gripper_steps


def test_unknown_task_and_camera_are_clear_errors():
    from mgpp.sim.tasks import UnknownTaskError

    with pytest.raises(UnknownTaskError, match="unknown task 'nope'"):
        BimanualEnv("nope")
    with pytest.raises(ValueError, match="unknown camera"):
        BimanualEnv("robosuite_two_arm_lift", cameras=["front", "side"])


def test_an_opengl_context_that_cannot_be_made_is_the_users_one_line(env, monkeypatch):
    """A MUJOCO_GL whose library is missing (mujoco's osmesa context fails as it is made, and again in its
    own __del__): one UserError line naming the setting, and nothing printed after it."""
    from mgpp.errors import UserError

    class Missing:  # what mujoco.osmesa.GLContext does without libOSMesa
        def __init__(self, width, height):
            raise RuntimeError("Attempt to call an undefined function OSMesaCreateContextExt\nmore lines")

        def __del__(self):
            self._context.free()  # never set

    import gc
    import sys

    unraisable = []  # what Python would print as "Exception ignored in ..."
    monkeypatch.setattr(sys, "unraisablehook", unraisable.append)
    monkeypatch.setattr(mujoco, "GLContext", Missing)
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    with pytest.raises(UserError) as e:
        CameraRenderer(
            env.env.sim.model._model, 16, 16, ["front"], np.zeros(env.env.sim.model.ngeom, np.int16)
        )
    said = str(e.value)
    assert said.startswith(
        "MUJOCO_GL=osmesa: mujoco cannot make an OpenGL context with it here (RuntimeError: "
    )
    assert "\n" not in said and "unset MUJOCO_GL" in said
    del e
    gc.collect()
    assert unraisable == []


def test_same_seed_same_scene():
    e = BimanualEnv("robosuite_two_arm_lift", resolution=16, cameras=["front"])
    try:
        a = e.reset(seed=11).cameras["front"].rgb
        e.reset(seed=12)
        b = e.reset(seed=11).cameras["front"].rgb
        c = e.reset(seed=12).cameras["front"].rgb
    finally:
        e.close()
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize(
    "task", ["robosuite_two_arm_lift", "bimanual_put_bottle_in_fridge", "bimanual_straighten_rope"]
)
def test_depth_without_segmentation_is_the_same(task):
    """Without masks the depth comes from the colour pass: equal to the bit, on every camera; seg is None."""
    env = BimanualEnv(task, resolution=RES)
    try:
        env.reset(seed=5, images=False)
        full, light = env.observe(), env.observe(segmentation=False)
        for cam in CAMERAS:
            a, b = full.cameras[cam], light.cameras[cam]
            assert b.seg is None and a.seg is not None, cam
            assert np.array_equal(a.depth, b.depth), f"{task} {cam}: depth differs without segmentation"
            assert np.array_equal(a.rgb, b.rgb), cam
    finally:
        env.close()
