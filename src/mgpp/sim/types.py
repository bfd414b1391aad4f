"""Plain data records passed between the simulator, the collector and the episode store."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

ARMS = ("right", "left")  # robot 0 stands at -y (the right arm seen from behind the robots), robot 1 at +y
CAMERAS = ("front", "overhead", "over_shoulder_left", "over_shoulder_right", "wrist_left", "wrist_right")


@dataclass
class CameraFrame:
    rgb: np.ndarray  # [H, W, 3] uint8
    depth: np.ndarray  # [H, W] float32, metres along the optical axis
    seg: np.ndarray | None  # [H, W] int16 instance id, see BimanualEnv.instance_names; None when not
    # rendered (`BimanualEnv.observe(segmentation=False)`: evaluation, whose policy reads no masks)
    intrinsics: np.ndarray  # [3, 3] float32, pixel (u, v) has its centre at (u + 0.5, v + 0.5)
    extrinsics: np.ndarray  # [4, 4] float32 camera-to-world, OpenCV axes (x right, y down, z forward)


@dataclass
class ArmState:
    eef_pos: np.ndarray  # [3] float world frame, metres
    eef_quat: np.ndarray  # [4] float xyzw, world frame
    gripper_open: float  # 1.0 open, 0.0 closed (the commanded state, as RLBench stores it)
    finger_joints: np.ndarray  # [2] float finger joint positions, metres
    joint_pos: np.ndarray  # [7] float arm joint positions, radians
    joint_vel: np.ndarray  # [7] float arm joint velocities, rad/s


@dataclass
class Observation:
    arms: dict[str, ArmState]  # keys: ARMS
    cameras: dict[str, CameraFrame] = field(default_factory=dict)  # empty when no camera was requested
    step: int = 0  # control-step index within the episode


@dataclass
class ArmAction:
    """One arm's keyframe action, the format the executor and (later) the policy use."""

    pos: np.ndarray  # [3] target end-effector position, world frame
    quat: np.ndarray  # [4] target end-effector orientation xyzw, world frame
    gripper_open: float  # 1.0 open, 0.0 close (applied after the move)
    ignore_collisions: float = 1.0  # recorded as a learning target (PerAct2); see executor notes


@dataclass
class BimanualAction:
    arms: dict[str, ArmAction]  # keys: ARMS


@dataclass
class StepResult:
    obs: Observation
    success: bool  # task success condition after this keyframe step
    pos_error: dict[str, float]  # reached-minus-target distance per arm, metres
    rot_error: dict[str, float]  # reached-vs-target angle per arm, degrees
    error: str | None = None  # set when the step failed (unreachable / out of bounds); the episode ends
    control_steps: int = 0  # control steps this keyframe move took
