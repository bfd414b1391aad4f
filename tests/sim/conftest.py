"""Scenes for the success conditions: a hand opened where it stands (its grasp, and only that, gone)."""

from __future__ import annotations

import pytest

from mgpp.sim.types import ARMS


def open_hand(env, arm: str) -> None:
    """Set ``arm``'s fingers to their open limits, nothing else moved (the object stays where it was held),
    so its grasp check sees no contact; the scene is computed again (``forward``), no time passes."""
    task = env.env
    robot = task.robots[ARMS.index(arm)]
    model = task.sim.model
    for joint in robot.gripper["right"].joints:
        low, high = model.jnt_range[model.joint_name2id(joint)]
        task.sim.data.set_joint_qpos(joint, high if abs(high) > abs(low) else low)
    task.sim.forward()


@pytest.fixture(scope="session")
def opened():
    """open_hand, for tests: ``opened(env, arm)``."""
    return open_hand


def grasping(env, arm: str, geoms) -> bool:
    task = env.env
    return bool(task._check_grasp(gripper=task.robots[ARMS.index(arm)].gripper["right"], object_geoms=geoms))


@pytest.fixture(scope="session")
def grasps():
    """``grasps(env, arm, geoms)``: does ``arm``'s hand grasp those geoms (the tasks' own check)?"""
    return grasping
