"""bimanual_take_tray_out_of_oven: seeded scenes, visible parts, a door that swings shut, success, expert."""

from __future__ import annotations

import numpy as np
import pytest

from mgpp.sim.env import BimanualEnv
from mgpp.sim.experts import run_expert
from mgpp.sim.tasks.take_tray_out_of_oven import (
    BASE,
    OVEN_HALF,
    OVEN_HEIGHT,
    RACK_HEIGHT,
    TEMPLATES,
    TRAY_HALF,
)

TASK = "bimanual_take_tray_out_of_oven"


@pytest.fixture(scope="module")
def env():
    env = BimanualEnv(TASK, resolution=64, cameras=["front", "overhead"], fast_render=False)
    yield env
    env.close()


def scene(env) -> np.ndarray:
    return np.r_[env.env.oven_origin(), env.env.body_pos("tray")]


def test_reset_is_deterministic_and_the_tray_starts_inside(env):
    env.reset(3)
    first = scene(env)
    env.reset(4)
    other = scene(env)
    env.reset(3)
    np.testing.assert_allclose(scene(env), first, atol=1e-9)
    assert np.abs(other - first).max() > 1e-3
    assert env.env.in_cavity(env.env.body_pos("tray")) and env.env.door_angle() == pytest.approx(
        0.0, abs=1e-6
    )


def test_the_door_is_a_sprung_damped_hinge_that_swings_shut(env):
    env.reset(0)
    sim = env.env.sim
    sim.data.set_joint_qpos("oven_door_hinge", -np.radians(60))
    sim.forward()
    angles = []
    for _ in range(40):  # 2 s of physics (2 ms steps)
        for _ in range(25):
            sim.step()
        angles.append(env.env.door_angle())
    assert np.radians(60) > angles[0] > angles[10]  # it swings back ...
    assert angles[-1] < np.radians(5)  # ... and shuts


@pytest.mark.parametrize("degrees", [0, 30, 60])
def test_handle_position_is_where_mujoco_puts_the_handle(env, degrees):
    env.reset(0)  # the expert's handle waypoints come from handle_position: it must agree with the model
    env.env.sim.data.set_joint_qpos("oven_door_hinge", -np.radians(degrees))
    env.env.sim.forward()
    np.testing.assert_allclose(
        env.env.handle_position(np.radians(degrees)), env.env.body_pos("oven_handle"), atol=1e-6
    )


def test_success_false_at_reset_and_true_with_the_tray_on_the_roof(env):
    for seed in range(4):
        env.reset(seed)
        assert not env.success(), f"seed {seed}: solved at reset"
    task = env.env
    roof = task.oven_origin() + (0.0, 0.0, OVEN_HEIGHT + TRAY_HALF[2] + 0.001)
    task.sim.data.set_joint_qpos("tray_joint", np.r_[roof, 1.0, 0.0, 0.0, 0.0])
    task.sim.forward()
    assert env.success()
    # near misses at the opening, on the rack's height: the tray's centre 5 mm inside fails, 5 mm out passes
    for dx, solved in ((0.005, False), (-0.005, True)):
        front = task.oven_origin() + (-OVEN_HALF[0] + dx, 0.0, BASE + RACK_HEIGHT + TRAY_HALF[2])
        task.sim.data.set_joint_qpos("tray_joint", np.r_[front, 1.0, 0.0, 0.0, 0.0])
        task.sim.forward()
        assert env.success() is solved, dx
    # a simulation that blew up (NaN poses) is never "out of the oven"
    task.sim.data.set_joint_qpos("tray_joint", np.r_[np.full(3, np.nan), 1.0, 0.0, 0.0, 0.0])
    task.sim.forward()
    assert not env.success()


def test_instruction_and_roles(env):
    env.reset(0)
    assert env.instruction() == TEMPLATES[0] == "take tray out of oven"
    assert env.info.stabilizing_arm == "right" and env.info.acting_arm == "left"


@pytest.mark.parametrize("seed", [8])  # one seed here: bench/experts.py runs 50
def test_expert_takes_the_tray_out_and_both_hands_let_go(env, seed):
    env.reset(seed, images=False)
    task = env.env
    held_out = []  # the tray out of the oven while the left hand still holds it: not yet a success

    def check():
        left = task.robots[1].gripper["right"]
        tray = task.body_pos("tray")
        if task._check_grasp(
            gripper=left, object_geoms=["tray_plate_col", "tray_tab_col"]
        ) and not task.in_cavity(tray):
            held_out.append(env.success())

    run = run_expert(env, on_control_step=check)
    assert held_out and not any(held_out)  # the empty hands matter
    assert run.error is None, run.error
    assert run.success
    assert not env.env.in_cavity(env.env.body_pos("tray"))
    arms = [wp.arm for wp in run.waypoints]
    assert set(arms[1:5]) == {"right"} and "left" in arms[5:]
