"""Scripted experts: shared pose helpers and the loop that runs a task's waypoint generator.

Each task's `expert()` (a generator on the task env) yields `Waypoint`s computed from the true object
poses; it may read the simulator between waypoints (after a grasp, say). In the grip-site frame the
Panda's approach direction is +z and its fingers close along +-x.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from mgpp.sim.scene import Waypoint
from mgpp.sim.types import ARMS, ArmAction, BimanualAction, StepResult


def gripper_quat(approach, finger_axis) -> np.ndarray:
    """Grip-site orientation (xyzw) whose +z points along `approach` and fingers close along `finger_axis`."""
    z = np.asarray(approach, float)
    z = z / np.linalg.norm(z)
    x = np.asarray(finger_axis, float)
    x = x - z * (x @ z)
    x = x / np.linalg.norm(x)
    return Rotation.from_matrix(np.stack([x, np.cross(z, x), z], axis=1)).as_quat()


def topdown_quat(yaw: float = 0.0) -> np.ndarray:
    """Pointing straight down; fingers close along world (-sin yaw, cos yaw, 0), i.e. along +y at yaw 0."""
    return gripper_quat((0, 0, -1), (-np.sin(yaw), np.cos(yaw), 0.0))


def arm_action(pos, quat, gripper_open: float, ignore_collisions: float = 1.0) -> ArmAction:
    return ArmAction(np.asarray(pos, float), np.asarray(quat, float), float(gripper_open), ignore_collisions)


def hold(env, arm: str, gripper_open: float | None = None) -> ArmAction:
    """Keep an arm where it is (its current pose and gripper state)."""
    pos, mat = env.eef_pose(arm)
    grip = env.executor.gripper_open[arm] if gripper_open is None else gripper_open
    return arm_action(pos, Rotation.from_matrix(mat).as_quat(), grip)


def jitter(env, *shape: int) -> np.ndarray:
    """Uniform noise in +-``env.expert_jitter`` metres (zeros, drawing nothing, when it is 0)."""
    if env.expert_jitter <= 0:
        return np.zeros(shape)
    return env.expert_rng.uniform(-env.expert_jitter, env.expert_jitter, shape)


def waypoint(right: ArmAction, left: ArmAction, arm: str, note: str = "", max_steps=None) -> Waypoint:
    return Waypoint(BimanualAction({"right": right, "left": left}), arm, note, max_steps)


@dataclass
class ExpertRun:
    success: bool
    waypoints: list[Waypoint] = field(default_factory=list)
    results: list[StepResult] = field(default_factory=list)
    reached_steps: list[int] = field(default_factory=list)  # control-step index when each waypoint ended
    error: str | None = None


def run_expert(
    env, on_control_step: Callable[[], None] | None = None, max_waypoints: int = 40, images: bool = False
) -> ExpertRun:
    """Execute the task expert on a `BimanualEnv` that was just reset (no images unless asked)."""
    run = ExpertRun(success=False)
    for wp in env.env.expert(env):
        if len(run.waypoints) >= max_waypoints:
            run.error = f"expert produced more than {max_waypoints} waypoints"
            break
        assert set(wp.action.arms) == set(ARMS)
        res = env.step(wp.action, on_control_step=on_control_step, max_steps=wp.max_steps, images=images)
        run.waypoints.append(wp)
        run.results.append(res)
        run.reached_steps.append(env.t)
        if res.error:
            run.error = f"waypoint {len(run.waypoints) - 1} ({wp.note}): {res.error}"
            break
    run.success = run.error is None and env.success()
    return run
