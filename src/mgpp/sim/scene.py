"""The bimanual scene: two Pandas side by side behind a table (RLBench2 layout) with the six-camera rig.

`CameraRigMixin` adds the rig and the fast-render model edits to any robosuite two-arm environment, so
robosuite's own tasks run unchanged with our cameras. `BimanualTaskEnv` is the base of our tasks.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from robosuite.controllers import load_composite_controller_config
from robosuite.environments.manipulation.two_arm_env import TwoArmEnv
from robosuite.models.arenas import TableArena
from robosuite.models.tasks import ManipulationTask
from robosuite.utils.placement_samplers import SequentialCompositeSampler

from mgpp.sim.cameras import add_fixed_cameras
from mgpp.sim.types import BimanualAction

OSC_KP = 300  # stiffness: kp=150 (robosuite's default) leaves ~1.2 cm steady-state error, 300 leaves < 1 mm


def controller_config() -> dict:
    """Absolute world-frame OSC_POSE per arm: the executor sends target poses, not deltas."""
    cfg = load_composite_controller_config(controller="BASIC", robot="Panda")
    arm = cfg["body_parts"]["right"]
    arm.update(input_type="absolute", input_ref_frame="world", kp=OSC_KP, interpolation=None)
    cfg["body_parts"] = {"right": arm}  # a Panda is one "right" arm; other parts only trigger warnings
    return cfg


@dataclass
class Waypoint:
    """One expert keyframe: the action and which arm it belongs to ('right', 'left' or 'both')."""

    action: BimanualAction
    arm: str
    note: str = ""  # human-readable label ("grasp handle", ...) for logs and debugging
    max_steps: int | None = None  # override the executor's move budget (slow, careful moves)


@dataclass
class TaskInfo:
    """Static task metadata shown by `mgpp tasks` and stored in manifests."""

    name: str
    instruction_templates: list[str]
    stabilizing_arm: str  # the leader of the hierarchical world model
    acting_arm: str  # the follower
    description: str = ""
    source: str = "mgpp"  # "mgpp" or "robosuite" (their task, unchanged)
    variations: int = 1
    notes: list[str] = field(default_factory=list)


MODEL_SEED = 0  # seeds what robosuite draws once when it builds a model (e.g. its hammer's size), so
# every process builds the same model; BimanualEnv.reset(seed) reseeds the scene itself per episode


class CameraRigMixin:
    """What every mgpp task env shares on top of a robosuite two-arm env: the four fixed rig cameras,
    fast-render model edits, our constructor defaults, and the variation/instruction defaults.

    Put it first in the bases: ``class X(CameraRigMixin, SomeRobosuiteEnv)``; set ``info``.
    """

    info: ClassVar[TaskInfo]
    fast_render: bool = True  # instances set it before robosuite's __init__ compiles the model

    def __init__(self, seed: int | None = None, fast_render: bool = True, **kwargs):
        self.fast_render = fast_render  # read by edit_model_xml during robosuite's __init__
        self.variation = 0
        defaults = dict(
            robots=["Panda", "Panda"],
            env_configuration="parallel",  # side by side, both facing +x (RLBench2's layout)
            controller_configs=controller_config(),
            use_camera_obs=False,  # BimanualEnv renders its own cameras, only when asked
            has_renderer=False,
            has_offscreen_renderer=False,
            control_freq=20,  # Hz
            ignore_done=True,  # episodes end by success or the keyframe budget, not robosuite's horizon
            hard_reset=False,  # keep one compiled model (and one GL context) per env
            initialization_noise={"magnitude": 0.02, "type": "gaussian"},  # robosuite's default joint noise
        )
        defaults.update(kwargs)
        super().__init__(seed=MODEL_SEED if seed is None else seed, **defaults)

    def set_variation(self, variation: int) -> None:
        self.variation = int(variation) % self.info.variations

    def instruction(self) -> str:
        return self.info.instruction_templates[0]

    def edit_model_xml(self, xml_str: str) -> str:
        """robosuite's hook on the full MJCF before every compile: the one place where the rig cameras
        go in, whichever env built the model."""
        xml_str = super().edit_model_xml(xml_str)
        root = ET.fromstring(xml_str)
        add_fixed_cameras(root.find("worldbody"))
        self._edit_model_root(root)
        xml_str = ET.tostring(root, encoding="unicode")
        if self.fast_render:
            from mgpp.sim.meshes import fast_render_xml

            xml_str = fast_render_xml(xml_str)
        return xml_str

    def _edit_model_root(self, root: ET.Element) -> None:
        """Edit the final MJCF root: for what robosuite's model merge drops (e.g. `<extension>`)."""


class BimanualTaskEnv(CameraRigMixin, TwoArmEnv):
    """Base of the mgpp tasks: robots, table, placement, success-as-reward.

    Subclasses set ``info`` and implement `_make_objects`, `_check_success`, `instruction`, `expert`;
    optionally `set_variation`, `task_objects` and `_extra_worldbody`.
    """

    table_full_size = (0.8, 1.2, 0.05)
    table_offset = np.array((0.0, 0.0, 0.8))
    robot_y_offset = 0.25  # robots at y = -/+ this (right, left)
    max_expert_jitter = 0.0  # metres: the largest `BimanualEnv(expert_jitter=...)` this task's expert
    # can absorb and still succeed (0: its expert takes no jitter)

    def __init__(self, seed: int | None = None, fast_render: bool = True, **kwargs):
        self.placement_initializer = None
        self.objects: list = []
        super().__init__(seed=seed, fast_render=fast_render, **kwargs)

    # --- task hooks -------------------------------------------------------------------------
    def _make_objects(self) -> tuple[list, SequentialCompositeSampler | None]:
        """Return the movable objects and a sampler placing them (None: objects keep their pos)."""
        raise NotImplementedError

    def _extra_worldbody(self, worldbody: ET.Element) -> None:
        """Add static geometry (target areas, fixtures) to the world body."""

    def task_objects(self) -> dict[str, list[str]]:
        """Instance name -> body names whose subtree geoms belong to it (segmentation)."""
        return {obj.name: [obj.root_body] for obj in self.objects}

    def expert(self, env):
        """Yield `Waypoint`s from the true object poses; `env` is the `BimanualEnv` driving this task.

        A generator, so it may read the simulator between waypoints (see `mgpp.sim.experts`).
        """
        raise NotImplementedError

    # --- robosuite plumbing ---------------------------------------------------------------------
    def _load_model(self):
        super()._load_model()  # robots
        for robot, offset in zip(self.robots, (-self.robot_y_offset, self.robot_y_offset), strict=True):
            xpos = robot.robot_model.base_xpos_offset["table"](self.table_full_size[0])
            robot.robot_model.set_base_xpos(np.array(xpos) + np.array((0, offset, 0)))
        arena = TableArena(table_full_size=self.table_full_size, table_offset=self.table_offset)
        arena.set_origin([0, 0, 0])
        self._extra_worldbody(arena.worldbody)
        self.objects, self.placement_initializer = self._make_objects()
        self.model = ManipulationTask(
            mujoco_arena=arena,
            mujoco_robots=[robot.robot_model for robot in self.robots],
            mujoco_objects=self.objects,
        )

    def _reset_internal(self):
        super()._reset_internal()
        if self.placement_initializer is not None and not self.deterministic_reset:
            for pos, quat, obj in self.placement_initializer.sample().values():
                if obj.joints:
                    self.sim.data.set_joint_qpos(
                        obj.joints[0], np.concatenate([np.array(pos), np.array(quat)])
                    )

    def reward(self, action=None) -> float:
        return float(self._check_success())

    # --- helpers for task code ------------------------------------------------------------------
    def body_pos(self, body: str) -> np.ndarray:
        return np.array(self.sim.data.body_xpos[self.sim.model.body_name2id(body)])

    def body_quat_xyzw(self, body: str) -> np.ndarray:
        w, x, y, z = self.sim.data.body_xquat[self.sim.model.body_name2id(body)]
        return np.array([x, y, z, w])

    @property
    def table_top_z(self) -> float:
        return float(self.table_offset[2])
