"""bimanual_put_bottle_in_fridge: seeded scenes, visible parts, a lid that falls shut, success both ways, expert."""

from __future__ import annotations

import numpy as np
import pytest

from mgpp.sim.env import BimanualEnv
from mgpp.sim.experts import run_expert
from mgpp.sim.tasks.put_bottle_in_fridge import BOTTLE_HALF_HEIGHT, BOX_HEIGHT, TEMPLATES, WALL

TASK = "bimanual_put_bottle_in_fridge"


@pytest.fixture(scope="module")
def env():
    env = BimanualEnv(TASK, resolution=64, cameras=["front", "overhead"], fast_render=False)
    yield env
    env.close()


def test_reset_is_deterministic_per_seed(env):
    env.reset(3)
    first = np.r_[env.env.fridge_origin(), env.env.body_pos("bottle_main")]
    env.reset(4)
    other = np.r_[env.env.fridge_origin(), env.env.body_pos("bottle_main")]
    env.reset(3)
    np.testing.assert_allclose(
        np.r_[env.env.fridge_origin(), env.env.body_pos("bottle_main")], first, atol=1e-9
    )
    assert np.abs(other - first).max() > 1e-3
    assert env.env.lid_angle() == pytest.approx(0.0, abs=1e-6)


def test_the_lid_is_a_damped_hinge_that_falls_shut(env):
    env.reset(0)
    sim = env.env.sim
    sim.data.set_joint_qpos("fridge_lid_hinge", np.radians(70))
    sim.forward()
    angles = []
    for _ in range(20):  # 1 s of physics (2 ms steps), no arm near it
        for _ in range(25):
            sim.step()
        angles.append(env.env.lid_angle())
    assert np.radians(70) > angles[0] > angles[5]  # it swings back ...
    assert angles[-1] < np.radians(3)  # ... and closes within a second


@pytest.mark.parametrize("degrees", [0, 35, 70])
def test_handle_position_is_where_mujoco_puts_the_handle(env, degrees):
    env.reset(0)  # the expert's handle waypoints come from handle_position: it must agree with the model
    env.env.sim.data.set_joint_qpos("fridge_lid_hinge", np.radians(degrees))
    env.env.sim.forward()
    np.testing.assert_allclose(
        env.env.handle_position(np.radians(degrees)), env.env.body_pos("fridge_handle"), atol=1e-6
    )


def test_success_false_at_reset_and_true_with_the_bottle_inside_and_hands_empty(env):
    for seed in range(4):
        env.reset(seed)
        assert not env.success(), f"seed {seed}: solved at reset"
    task = env.env
    inside = task.fridge_origin() + (0.0, 0.0, WALL + BOTTLE_HALF_HEIGHT)
    task.sim.data.set_joint_qpos(task.bottle.joints[0], np.r_[inside, 1.0, 0.0, 0.0, 0.0])
    task.sim.forward()
    assert env.success()
    for where in (
        (0.0, 0.25, BOTTLE_HALF_HEIGHT),  # on the table next to the box
        (0.0, 0.0, BOX_HEIGHT + BOTTLE_HALF_HEIGHT + 0.05),  # over the box, above its walls
    ):
        spot = task.fridge_origin() + where
        task.sim.data.set_joint_qpos(task.bottle.joints[0], np.r_[spot, 1.0, 0.0, 0.0, 0.0])
        task.sim.forward()
        assert not env.success(), where


def test_instruction_and_roles(env):
    env.reset(0)
    assert env.instruction() == TEMPLATES[0] == "put bottle in fridge"
    assert env.info.stabilizing_arm == "right" and env.info.acting_arm == "left"


@pytest.mark.parametrize("seed", [12])  # one seed here: bench/experts.py runs 50
def test_expert_puts_the_bottle_in_and_both_hands_let_go(env, seed):
    env.reset(seed, images=False)
    task = env.env
    held_in = []  # the bottle inside while the right hand still holds the lid's handle: not yet a success

    def check():
        handle = task._check_grasp(
            gripper=task.robots[0].gripper["right"], object_geoms=["fridge_handle_col"]
        )
        if handle and task.in_fridge(task.body_pos(task.bottle.root_body)):
            held_in.append(env.success())

    run = run_expert(env, on_control_step=check)
    assert run.error is None, run.error
    assert run.success
    assert held_in and not any(held_in)  # the empty hands matter
    arms = [wp.arm for wp in run.waypoints]
    assert set(arms[:5]) == {"right"} and "left" in arms[5:]
