"""bimanual_sweep_to_dustpan: seeded scenes, visible parts, success both ways, expert and its arm labels."""

from __future__ import annotations

import numpy as np
import pytest

from mgpp.sim.env import BimanualEnv
from mgpp.sim.experts import run_expert
from mgpp.sim.tasks.sweep_to_dustpan import DIRT_RADIUS, PAN_FLOOR, PAN_WALL_HALF_HEIGHT, TEMPLATES

TASK = "bimanual_sweep_to_dustpan"


@pytest.fixture(scope="module")
def env():
    env = BimanualEnv(TASK, resolution=64, cameras=["front", "overhead"], fast_render=False)
    yield env
    env.close()


def scene_state(env) -> np.ndarray:
    return np.concatenate([env.env.body_pos(b) for bodies in env.env.task_objects().values() for b in bodies])


def test_reset_is_deterministic_per_seed(env):
    env.reset(3)
    first = scene_state(env)
    env.reset(4)
    other = scene_state(env)
    env.reset(3)
    np.testing.assert_allclose(scene_state(env), first, atol=1e-9)
    assert np.abs(other - first).max() > 0.005


def test_success_false_at_reset_and_true_with_the_dirt_placed_in_the_pan(env):
    for seed in range(6):
        env.reset(seed)
        assert not env.success(), f"seed {seed}: solved at reset"
    task = env.env
    origin, _ = task.pan_frame()
    for i, ball in enumerate(task.dirt):
        spot = origin + (0.03 * (i - 2), 0.0, 0.002 + DIRT_RADIUS)  # a row across the pan, mid-depth
        task.sim.data.set_joint_qpos(ball.joints[0], np.r_[spot, 1.0, 0.0, 0.0, 0.0])
    task.sim.forward()
    assert env.success()
    last = task.dirt[-1]
    _, mat = task.pan_frame()
    for where in (
        (0.0, 0.12, DIRT_RADIUS),  # one particle just outside the mouth
        (PAN_FLOOR[0] + 0.01, 0.0, DIRT_RADIUS),  # beside a side wall
        (0.0, 0.0, 2 * PAN_WALL_HALF_HEIGHT + 0.01),  # over the pan, above its walls
    ):
        spot = origin + mat @ np.array(where)
        task.sim.data.set_joint_qpos(last.joints[0], np.r_[spot, 1.0, 0, 0, 0])
        task.sim.forward()
        assert not env.success(), where


def test_instruction_and_roles(env):
    env.reset(0)
    assert env.instruction() == TEMPLATES[0] == "sweep dirt to dustpan"
    assert env.info.stabilizing_arm == "right" and env.info.acting_arm == "left"


@pytest.mark.parametrize("seed", [29])  # one seed here: bench/experts.py runs 50
def test_expert_sweeps_all_dirt_in_with_rlbench2s_arm_labels(env, seed):
    env.reset(seed, images=False)
    run = run_expert(env)
    assert run.error is None, run.error
    assert run.success
    arms = [wp.arm for wp in run.waypoints]
    assert arms[5:8] == ["right"] * 3 and set(arms[:5] + arms[8:]) == {"left"}


def test_the_broom_stays_upright_in_the_fingers_through_the_stroke(env):
    # The head hovers the mat's 4 mm over the table (BROOM_MAT): a head dragged on the table tilted the
    # broom ~20 deg back in the fingers and left the dirt at the pan's mouth.
    env.reset(4)
    task = env.env
    body = task.sim.model.body_name2id(task.broom.root_body)
    tilts = []

    def track() -> None:
        upright = np.array(task.sim.data.body_xmat[body]).reshape(3, 3)[2, 2]
        tilts.append(np.degrees(np.arccos(np.clip(upright, -1.0, 1.0))))

    run = run_expert(env, on_control_step=track)
    assert run.success, run.error
    assert max(tilts) < 8.0, max(tilts)
