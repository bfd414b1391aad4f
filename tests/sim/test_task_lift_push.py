"""bimanual_lift_tray and bimanual_push_box: seeded resets, visible objects, instruction, expert, success."""

from __future__ import annotations

import numpy as np
import pytest

from mgpp.sim.env import BimanualEnv
from mgpp.sim.experts import run_expert

INSTRUCTIONS = {
    "bimanual_lift_tray": "lift the tray",
    "bimanual_push_box": "push the box to the red target area",
}
EXPERT_SEEDS = (0, 17, 33)  # fixed seeds the expert must solve


@pytest.fixture(scope="module", params=sorted(INSTRUCTIONS))
def env(request):
    # 64 px: the 3.6 cm item on the tray spans ~2 px in the front camera (at 32 px it can vanish).
    env = BimanualEnv(request.param, resolution=64, cameras=["front"], fast_render=False)
    yield env
    env.close()


def object_poses(env: BimanualEnv) -> np.ndarray:
    bodies = [b for names in env.env.task_objects().values() for b in names]
    return np.concatenate([np.r_[env.env.body_pos(b), env.env.body_quat_xyzw(b)] for b in bodies])


def test_reset_is_deterministic_per_seed(env):
    env.reset(11)
    first = object_poses(env)
    env.reset(12)
    other = object_poses(env)
    env.reset(11)
    np.testing.assert_allclose(object_poses(env), first, atol=1e-9)
    assert np.abs(other - first).max() > 1e-3


def test_objects_visible_in_front_camera(env):
    for seed in (0, 5):
        seg = env.reset(seed).cameras["front"].seg
        for inst, name in env.instance_names.items():
            if inst >= 3:
                assert (seg == inst).sum() > 0, f"{env.task} seed {seed}: {name} not in the front camera"


def test_instruction_matches_variation(env):
    env.reset(0)
    assert env.variation == 0
    assert env.instruction() == INSTRUCTIONS[env.task] == env.info.instruction_templates[env.variation]


def test_expert_succeeds_and_success_is_false_at_reset(env):
    for seed in EXPERT_SEEDS:
        env.reset(seed)
        assert not env.success(), f"{env.task} seed {seed}: success at reset"
        run = run_expert(env)
        assert run.error is None, run.error
        assert run.success, f"{env.task} seed {seed}: expert failed"


def _expert_positions(env: BimanualEnv, seed: int) -> tuple[np.ndarray, np.ndarray, float, bool]:
    """Per waypoint and arm (right, left) target positions [W, 2, 3], the object poses and tray yaw at
    reset, and success."""
    env.reset(seed, images=False)
    objects, yaw = object_poses(env), env.env.handle_poses()["right"][1]
    run = run_expert(env)
    pos = np.array([[wp.action.arms[a].pos for a in ("right", "left")] for wp in run.waypoints])
    return pos, objects, yaw, run.success


def test_expert_jitter_moves_only_the_tolerant_waypoints_and_still_succeeds():
    exact_env = BimanualEnv("bimanual_lift_tray", resolution=16, cameras=["front"])
    jitter_env = BimanualEnv("bimanual_lift_tray", resolution=16, cameras=["front"], expert_jitter=0.02)
    try:
        exact, tray, _, _ = _expert_positions(exact_env, 3)
        noisy, noisy_tray, bar, ok = _expert_positions(jitter_env, 3)  # bar: the tray yaw, bars run along it
        again, _, _, _ = _expert_positions(jitter_env, 3)
    finally:
        exact_env.close()
        jitter_env.close()
    assert ok, "the expert must still succeed with jitter"
    np.testing.assert_array_equal(noisy_tray, tray)  # same scene: the jitter has its own random stream
    np.testing.assert_array_equal(noisy, again)  # and is fixed by the seed
    shift = noisy - exact  # [3 waypoints (above, grasp, lift), 2 arms, 3]
    pregrasp = shift[0, :, :2] - shift[1, :, :2]  # the pregrasp's own offset, beside its grasp's slide
    assert np.all(np.abs(pregrasp) <= 0.02) and np.abs(pregrasp).max() > 1e-3
    np.testing.assert_allclose(shift[:, :, 2], 0, atol=1e-12)  # heights are exact
    along = np.array((np.cos(bar), np.sin(bar)))
    slide = shift[1, :, :2] @ along  # the grasp only slides along its bar, and the lift keeps that slide
    np.testing.assert_allclose(shift[1, :, :2], slide[:, None] * along, atol=1e-12)
    assert np.all(np.abs(slide) <= 0.02)
    np.testing.assert_allclose(shift[2], shift[1], atol=1e-12)


def test_expert_jitter_is_refused_where_the_task_takes_none_or_less():
    from mgpp.errors import UserError

    with pytest.raises(UserError, match="bimanual_push_box: this task takes none"):
        BimanualEnv("bimanual_push_box", resolution=16, cameras=["front"], expert_jitter=0.01)
    with pytest.raises(UserError, match="at most 0.02 m"):
        BimanualEnv("bimanual_lift_tray", resolution=16, cameras=["front"], expert_jitter=0.05)


def _place(env, obj, xyz) -> None:
    """Put a free object at ``xyz`` (upright), the scene computed again; no time passes."""
    env.env.sim.data.set_joint_qpos(obj.joints[0], np.r_[xyz, 1.0, 0.0, 0.0, 0.0])
    env.env.sim.forward()


def test_each_part_of_the_success_condition_matters(env, opened, grasps):
    """Scenes in which exactly one part of the task's condition fails, each judged a failure."""
    task = env.env
    env.reset(0, images=False)
    if env.task == "bimanual_push_box":  # the box's centre inside the target square, resting on the table
        from mgpp.sim.tasks.push_box import BOX_HALF, TARGET_HALF

        target, table = task.target_xy(), task.table_top_z + BOX_HALF[2]
        for dx, dy, dz, solved in (
            (0.0, 0.0, 0.0, True),
            (TARGET_HALF - 0.005, 0.0, 0.0, True),  # inside, near the edge
            (TARGET_HALF + 0.005, 0.0, 0.0, False),  # just past it in x ...
            (0.0, -TARGET_HALF - 0.005, 0.0, False),  # ... or in y
            (0.0, 0.0, 0.03, False),  # over the square, off the table
        ):
            _place(env, task.box, (target[0] + dx, target[1] + dy, table + dz))
            assert env.success() is solved, (dx, dy, dz)
        return
    from mgpp.sim.tasks.lift_tray import ITEM_HALF

    handles = {"right": task.tray.handle1_geoms, "left": task.tray.handle0_geoms}
    steps = task.expert(env)
    for wp in steps:  # above the handles, grasp them: both held, the tray still on the table
        assert env.step(wp.action, images=False).error is None, wp.note
        if wp.note == "grasp handles":
            break
    assert all(grasps(env, arm, geoms) for arm, geoms in handles.items())
    on_table = env.sim_state()
    tray = task.body_pos(task.tray.root_body)
    _place(env, task.item, tray + (0.0, 0.0, 0.25))  # the block up in the air, the tray not lifted
    assert not env.success()
    env.set_sim_state(on_table)
    for wp in steps:  # lift
        assert env.step(wp.action, images=False).error is None, wp.note
    assert env.success()
    lifted = env.sim_state()
    tray = task.body_pos(task.tray.root_body)
    _place(env, task.item, (tray[0] + 0.2, tray[1], task.table_top_z + ITEM_HALF[2]))  # fell off
    assert all(grasps(env, arm, geoms) for arm, geoms in handles.items()) and not env.success()
    for arm in handles:  # one hand opens where it holds the tray up
        env.set_sim_state(lifted)
        opened(env, arm)
        other = "left" if arm == "right" else "right"
        assert not grasps(env, arm, handles[arm]) and grasps(env, other, handles[other])
        assert not env.success(), arm
    env.set_sim_state(lifted)
    assert env.success()  # the scenes were taken away from a success
