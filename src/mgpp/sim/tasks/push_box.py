"""bimanual_push_box (RLBench2): push a large box with both hands into a red target area on the table.

The box is pushed away from the robots (+x). Each hand pushes with the broad flat side of the Panda
hand (its 21 cm long face along the finger axis), one hand on each side of the box centre, fingers
closed. The target is a visual-only square (no collision) moved to a random spot at each reset.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
from robosuite.models.objects import BoxObject

from mgpp.sim.experts import arm_action, topdown_quat, waypoint
from mgpp.sim.mjcf import marker_square
from mgpp.sim.scene import BimanualTaskEnv, TaskInfo

BOX_HALF = (0.08, 0.10, 0.045)  # box half size (x, y, z): 16 cm deep, 20 cm wide, 9 cm tall
BOX_DENSITY = 200  # kg/m^3: ~0.6 kg, heavy enough to sit still, light enough for the OSC arms
BOX_X_RANGE = (-0.06, 0.0)  # box centre start x (world)
BOX_Y_RANGE = (-0.05, 0.05)  # box centre start y (world)
TARGET_HALF = 0.09  # target area half side: success when the box centre lies within it
TARGET_DX_RANGE = (0.15, 0.25)  # target centre minus box centre along x (pushed away from the robots)
TARGET_DY_RANGE = (-0.04, 0.04)  # ... and along y
TARGET_RGBA = "0.85 0.1 0.1 1"  # red
TARGET_NAME = "target_area"  # body and instance name
TARGET_JOINT = f"{TARGET_NAME}_joint"  # its free joint (marker_square's name)
HAND_HALF = 0.032  # half thickness of the Panda hand across its broad face (grip-site local y)
HAND_Y = 0.12  # hands at box y +- this: hands are 21 cm long along y, so 24 cm apart leaves a 3 cm gap
PUSH_Z = 0.025  # grip site height above the table while pushing: fingertips 1.3 cm up, hand from 5 cm
APPROACH_GAP = 0.03  # start the push this far behind the box face
ABOVE = 0.15  # approach height above the table before lowering behind the box
RETREAT = np.array((-0.06, 0.0, 0.10))  # move back and up after the push


class PushBox(BimanualTaskEnv):
    info = TaskInfo(
        name="bimanual_push_box",
        instruction_templates=["push the box to the red target area"],
        stabilizing_arm="left",
        acting_arm="right",
        description="push the large box with both hands until its centre is inside the red target area",
        notes=[
            "both arms push together with the same motion (symmetric task); left = stabilizing by the"
            " convention used for the symmetric tasks, right = acting",
            "hands push with the flat side of the closed gripper, one on each side of the box centre",
        ],
    )

    # --- model -------------------------------------------------------------------------------------
    def _make_objects(self):
        self.box = BoxObject(name="box", size=BOX_HALF, density=BOX_DENSITY, rgba=(0.55, 0.4, 0.25, 1))
        return [self.box], None

    def _extra_worldbody(self, worldbody: ET.Element) -> None:
        marker_square(worldbody, TARGET_NAME, TARGET_HALF, TARGET_RGBA, self.table_top_z)

    def _reset_internal(self):
        super()._reset_internal()
        if self.deterministic_reset:
            return
        rng = self.rng
        box_xy = np.array((rng.uniform(*BOX_X_RANGE), rng.uniform(*BOX_Y_RANGE)))
        pose = np.concatenate([box_xy, [self.table_top_z + BOX_HALF[2]], [1.0, 0.0, 0.0, 0.0]])
        self.sim.data.set_joint_qpos(self.box.joints[0], pose)
        target_xy = box_xy + np.array((rng.uniform(*TARGET_DX_RANGE), rng.uniform(*TARGET_DY_RANGE)))
        self.sim.data.set_joint_qpos(TARGET_JOINT, np.r_[target_xy, self.table_top_z, 1.0, 0.0, 0.0, 0.0])

    def task_objects(self) -> dict[str, list[str]]:
        return {"box": [self.box.root_body], TARGET_NAME: [TARGET_NAME]}

    # --- success -----------------------------------------------------------------------------------
    def target_xy(self) -> np.ndarray:
        return self.body_pos(TARGET_NAME)[:2]

    def _check_success(self) -> bool:
        box = self.body_pos(self.box.root_body)
        inside = np.all(np.abs(box[:2] - self.target_xy()) <= TARGET_HALF)
        on_table = abs(box[2] - (self.table_top_z + BOX_HALF[2])) < 0.01  # upright, resting on the table
        return bool(inside and on_table)

    # --- expert ------------------------------------------------------------------------------------
    def expert(self, env):
        box = self.body_pos(self.box.root_body)
        target = self.target_xy()
        quat = topdown_quat(0.0)  # fingers along y: the hand's broad face looks along +x
        side = {"right": -HAND_Y, "left": HAND_Y}
        start_x = box[0] - BOX_HALF[0] - HAND_HALF - APPROACH_GAP
        end_x = target[0] - BOX_HALF[0] - HAND_HALF
        z = self.table_top_z + PUSH_Z

        def both(pos_of, note):
            acts = {arm: arm_action(pos_of(arm), quat, 0.0) for arm in side}
            return waypoint(acts["right"], acts["left"], "both", note)

        yield both(lambda a: (start_x, box[1] + side[a], self.table_top_z + ABOVE), "above, behind the box")
        yield both(lambda a: (start_x, box[1] + side[a], z), "lower behind the box")
        yield both(lambda a: (end_x, target[1] + side[a], z), "push the box")
        yield both(lambda a: np.array((end_x, target[1] + side[a], z)) + RETREAT, "retreat")
