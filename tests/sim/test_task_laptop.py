"""bimanual_pick_laptop: seeded scenes, visible parts, success both ways, the tip-up, expert, same demo."""

from __future__ import annotations

import numpy as np
import pytest

from mgpp.sim.env import BimanualEnv
from mgpp.sim.tasks.pick_laptop import LAPTOP_HALF_Z, STAND_HEIGHT, SUCCESS_HEIGHT, TEMPLATES, TILT

TASK = "bimanual_pick_laptop"


@pytest.fixture(scope="module")
def env():
    env = BimanualEnv(TASK, resolution=64, cameras=["front", "overhead"], fast_render=False)
    yield env
    env.close()


def test_reset_is_deterministic_and_the_laptop_lies_flat_on_its_stand(env):
    env.reset(3)
    first = env.env.body_pos("laptop_base")
    env.reset(4)
    other = env.env.body_pos("laptop_base")
    env.reset(3)
    np.testing.assert_allclose(env.env.body_pos("laptop_base"), first, atol=1e-9)
    assert np.abs(other - first).max() > 1e-3
    _, mat = env.env.laptop_frame()
    assert mat[2, 2] > 0.9999  # flat
    assert first[2] == pytest.approx(env.env.table_top_z + STAND_HEIGHT + LAPTOP_HALF_Z, abs=1e-3)


def test_success_needs_height_and_the_left_grasp(env):
    env.reset(0)
    assert not env.success()
    sim = env.env.sim
    x, y, z = env.env.body_pos("laptop_base")
    sim.data.set_joint_qpos("laptop_joint", np.array((x, y, z + 0.2, 1.0, 0.0, 0.0, 0.0)))
    sim.forward()
    assert env.env.body_pos("laptop_base")[2] - env.env.table_top_z >= SUCCESS_HEIGHT
    assert not env.success()  # high enough, but nobody holds it


def test_pressing_the_overhang_tips_the_laptop_and_the_expert_lifts_it(env):
    env.reset(21, images=False)
    steps = env.env.expert(env)
    for _ in range(2):  # right: above the edge, press it down
        wp = next(steps)
        assert wp.arm == "right"
        assert env.step(wp.action, images=False).error is None
    _, mat = env.env.laptop_frame()
    tilt = np.arcsin(mat[2, 1])
    assert tilt == pytest.approx(TILT, abs=np.radians(5))  # the +y edge rose ~30 deg
    for wp in steps:
        if wp.note == "left: lift":  # held by the left hand, right let go, ~7 cm up: not yet lifted
            left = env.env.robots[1].gripper["right"]
            assert env.env._check_grasp(gripper=left, object_geoms=env.env.laptop_geoms())
            assert env.env.body_pos("laptop_base")[2] - env.env.table_top_z < SUCCESS_HEIGHT
            assert not env.success()  # the height alone fails
        assert env.step(wp.action, images=False).error is None, wp.note
    assert env.success()


def test_instruction_and_roles(env):
    env.reset(0)
    assert env.instruction() == TEMPLATES[0] == "pick up the laptop"
    assert env.info.stabilizing_arm == "right" and env.info.acting_arm == "left"
