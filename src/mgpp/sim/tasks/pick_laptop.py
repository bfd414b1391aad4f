"""bimanual_pick_laptop (RLBench2): a closed laptop too flat to pinch; one arm tips it up, the other picks it.

The closed laptop (a base and a lid, welded) lies flat on a fixed stand 3 cm tall that is narrower than
the laptop: its -y edge overhangs the stand by 6 cm. The right arm presses that edge down to the table;
the laptop pivots on the stand's edge and its +y edge rises ~11 cm. The left arm pinches the raised
edge (coming in along the tilted laptop, fingers across its thickness), the right arm lets go, and the
left lifts the laptop. A Panda's fingers are 2 cm thick: the flat laptop's edge, 3 cm over the table
with the stand under it, leaves them no way in, so the task needs both arms.

RLBench2's laptop lies on the table and its scene holds no stand; its demos tilt the laptop against
the table with one gripper. A Panda pressing the edge of a flat slab on a flat table does not lift the
far edge in MuJoCo (nothing to pivot on), so the stand is the fixed stop the pivot needs.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np

from mgpp.sim.experts import arm_action, gripper_quat, hold, topdown_quat, waypoint
from mgpp.sim.mjcf import solid_box
from mgpp.sim.scene import BimanualTaskEnv, TaskInfo

LAPTOP_HALF = (0.15, 0.11)  # half size in x and y: 30 x 22 cm
BASE_HALF_Z = 0.008  # base 1.6 cm thick ...
LID_HALF_Z = 0.004  # ... lid 0.8 cm: 2.4 cm closed
LAPTOP_HALF_Z = BASE_HALF_Z + LID_HALF_Z
LAPTOP_DENSITY = 100.0  # kg/m^3: ~0.16 kg, so a one-edge pinch holds it level (a real one: ~1.5 kg)
LAPTOP_FRICTION = "1.5 0.005 0.0001"
STAND_HEIGHT = 0.03  # m
OVERHANG = 0.06  # the laptop's -y edge sticks out this far beyond the stand's -y edge
STAND_INSET = 0.03  # the stand's +y edge is this far inside the laptop's +y edge
STAND_HALF_X = 0.18  # longer than the laptop (0.15) along x, so its ends show in the cameras
LAPTOP_X_RANGE = (-0.04, 0.04)  # laptop centre, table frame
LAPTOP_Y_RANGE = (-0.04, 0.02)
TILT = np.arcsin(STAND_HEIGHT / OVERHANG)  # 30 deg once the -y edge touches the table
PRESS_INSET = 0.04  # the right hand presses this far in from the -y edge: a hold decoded a y voxel (2.7 cm)
# toward the edge still presses on the laptop (at 2 cm, such a hold slid off and flipped it to 70 deg)
FINGERTIP_DROP = 0.009  # closed fingertips sit this far below the grip site
PRESS_EXTRA = 0.012  # and press this much further than the table allows: a press decoded half a z bin
# (7 mm) shallower still tips the laptop fully, one as much deeper stays inside the 2 cm reach tolerance
GRIP_DEPTH = 0.015  # the left grip site this far in from the raised edge (along the laptop): pinches
# decoded ~1 cm deeper (3 cm in) lost the laptop on the lift
PREGRASP = 0.08  # back off this far along the approach before closing in
LIFT = 0.20  # the left lifts this far at the end
RELEASE_RISE = 0.08  # the right hand rises this far after letting go
SUCCESS_HEIGHT = 0.10  # laptop centre this far above the table, held by the left gripper
TEMPLATES = ["pick up the laptop"]  # RLBench2's one description


class PickLaptop(BimanualTaskEnv):
    info = TaskInfo(
        name="bimanual_pick_laptop",
        instruction_templates=TEMPLATES,
        stabilizing_arm="right",
        acting_arm="left",
        description="tip the closed laptop up on its stand with one arm, pinch the raised edge and lift it",
        notes=[
            "right arm = stabilizing: it presses the overhanging -y edge down and holds it while the left"
            " grasps; left arm = acting: it pinches the raised +y edge and lifts the laptop",
            "a fixed stand (3 cm, narrower than the laptop) is the pivot: RLBench2's laptop lies on the table",
            "success (RLBench2's lifted condition, as a height over the table): the laptop's centre >= 10 cm"
            " above the table and the left gripper grasping it",
        ],
    )

    # --- model -------------------------------------------------------------------------------------
    def _make_objects(self):
        return [], None

    def _extra_worldbody(self, worldbody: ET.Element) -> None:
        solid_laptop = dict(density=LAPTOP_DENSITY, friction=LAPTOP_FRICTION)
        stand_half = (STAND_HALF_X, (2 * LAPTOP_HALF[1] - OVERHANG - STAND_INSET) / 2, STAND_HEIGHT / 2)
        stand = ET.SubElement(worldbody, "body", name="laptop_stand", pos=f"0 0 {self.table_top_z}")
        solid_box(stand, "laptop_stand", stand_half, (0, 0, STAND_HEIGHT / 2), "0.3 0.3 0.32 1")
        laptop = ET.SubElement(worldbody, "body", name="laptop_base", pos=f"0 0 {self.table_top_z + 0.1}")
        ET.SubElement(laptop, "freejoint", name="laptop_joint")
        half = (*LAPTOP_HALF, BASE_HALF_Z)
        solid_box(laptop, "laptop_base", half, (0, 0, -LID_HALF_Z), "0.15 0.15 0.17 1", **solid_laptop)
        lid = ET.SubElement(laptop, "body", name="laptop_lid", pos=f"0 0 {BASE_HALF_Z:g}")  # welded
        solid_box(
            lid, "laptop_lid", (*LAPTOP_HALF, LID_HALF_Z), (0, 0, 0), "0.72 0.74 0.78 1", **solid_laptop
        )

    def task_objects(self) -> dict[str, list[str]]:
        return {
            "laptop_base": ["laptop_base"],
            "laptop_lid": ["laptop_lid"],
            "laptop_stand": ["laptop_stand"],
        }

    def laptop_geoms(self) -> list[str]:
        return ["laptop_base_col", "laptop_lid_col"]

    # --- reset -------------------------------------------------------------------------------------
    def _reset_internal(self):
        super()._reset_internal()
        if self.deterministic_reset:
            return
        x, y = self.rng.uniform(*LAPTOP_X_RANGE), self.rng.uniform(*LAPTOP_Y_RANGE)
        stand_y = y + (OVERHANG - STAND_INSET) / 2  # its edges: y - 11 + 6 cm and y + 11 - 3 cm
        self.sim.model.body_pos[self.sim.model.body_name2id("laptop_stand")] = (x, stand_y, self.table_top_z)
        z = self.table_top_z + STAND_HEIGHT + LAPTOP_HALF_Z
        self.sim.data.set_joint_qpos("laptop_joint", np.array((x, y, z, 1.0, 0.0, 0.0, 0.0)))
        self.sim.forward()

    # --- success -----------------------------------------------------------------------------------
    def _check_success(self) -> bool:
        height = self.body_pos("laptop_base")[2] - self.table_top_z
        left = self.robots[1].gripper["right"]  # robot 1 = the left arm
        return bool(
            height >= SUCCESS_HEIGHT and self._check_grasp(gripper=left, object_geoms=self.laptop_geoms())
        )

    # --- expert ------------------------------------------------------------------------------------
    def laptop_frame(self) -> tuple[np.ndarray, np.ndarray]:
        body = self.sim.model.body_name2id("laptop_base")
        return self.body_pos("laptop_base"), np.array(self.sim.data.body_xmat[body]).reshape(3, 3)

    def expert(self, env):
        table = self.table_top_z
        centre, _ = self.laptop_frame()
        # Where the pressed edge's top surface will be once the -y edge touches the table (tilted by TILT).
        pivot = np.array((centre[1] - LAPTOP_HALF[1] + OVERHANG, table + STAND_HEIGHT))  # (y, z)
        edge = pivot + OVERHANG * np.array((-np.cos(TILT), -np.sin(TILT)))  # bottom -y edge, on the table
        along, normal = np.array((np.cos(TILT), np.sin(TILT))), np.array((-np.sin(TILT), np.cos(TILT)))
        top = edge + PRESS_INSET * along + 2 * LAPTOP_HALF_Z * normal
        press = np.array((centre[0], top[0], top[1] + FINGERTIP_DROP - PRESS_EXTRA))
        q_press = topdown_quat(np.pi / 2)  # fingers along x: the hand's thin side faces the laptop's centre
        above_press = np.array((centre[0], centre[1] - LAPTOP_HALF[1] + PRESS_INSET, table + 0.1))
        yield waypoint(
            arm_action(above_press, q_press, 0.0), hold(env, "left"), "right", "right: above the edge"
        )
        right = arm_action(press, q_press, 0.0)
        yield waypoint(right, hold(env, "left"), "right", "right: press the edge down")
        pos, mat = self.laptop_frame()  # as it actually tipped
        approach, fingers = -mat[:, 1], mat[:, 2]  # along the laptop toward its centre; across its thickness
        grip = pos + mat @ np.array((0.0, LAPTOP_HALF[1] - GRIP_DEPTH, 0.0))
        q_grip = gripper_quat(approach, -fingers)
        yield waypoint(right, arm_action(grip - PREGRASP * approach, q_grip, 1.0), "left", "left: line up")
        yield waypoint(right, arm_action(grip, q_grip, 0.0), "left", "left: pinch the raised edge")
        rise = arm_action(press + (0.0, 0.0, RELEASE_RISE), q_press, 0.0)
        yield waypoint(rise, hold(env, "left"), "right", "right: let go")
        left_pos, _ = env.eef_pose("left")
        yield waypoint(rise, arm_action(left_pos + (0.0, 0.0, LIFT), q_grip, 0.0), "left", "left: lift")
