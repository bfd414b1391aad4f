"""bimanual_put_bottle_in_fridge (RLBench2): one arm opens the fridge and holds it, the other puts a bottle in.

The fridge is a chest fridge: a box on the table with a lid on a real hinge along its back edge (damped;
gravity and a light spring close it when let go). The lid's handle is a bar on a swivel (a hinge parallel
to the lid's): the right arm pinches it from above and keeps its hand pointing down while the lid swings
up around the hinge, as a hand on a cupboard's pivoting handle would. The left arm picks the bottle
from the table, lowers it into the box, lets go and withdraws; then the right lets go of the handle and
the lid falls shut.

RLBench2's fridge stands upright with a side-hinged door. A Panda's hand is 21 cm wide along its
fingers and its wrist sits above a top-down grasp, so it cannot reach through a small front opening
holding an upright bottle; the chest fridge keeps the coordination (one arm opens and holds a hinged
door that closes by itself, the other places an object inside) with a top-down placement.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
from robosuite.models.objects import CylinderObject

from mgpp.sim.experts import arm_action, hold, topdown_quat, waypoint
from mgpp.sim.mjcf import about_hinge, solid_box, swivel_bar
from mgpp.sim.scene import BimanualTaskEnv, TaskInfo

TEMPLATES = [  # RLBench2's four descriptions, in its order (the first is the instruction)
    "put bottle in fridge",
    "place the bottle inside the fridge",
    "open the fridge and put the bottle in there",
    "open the fridge door, pick up the bottle, and leave it in the fridge",
]
BOX_HALF = (0.13, 0.13)  # outer half size in x and y
BOX_HEIGHT = 0.15  # m, outer
WALL = 0.01  # wall and floor thickness
LID_HALF_Z = 0.0075  # 1.5 cm lid
LID_OVERHANG = 0.01  # the lid sticks out this far over the front wall
LID_DENSITY = 300.0  # ~0.3 kg
LID_OPEN_MAX = np.radians(100)  # the hinge's range
LID_DAMPING = 0.05  # N m s / rad: it swings shut slowly, it does not slam
LID_SPRING = 0.05  # N m / rad toward closed, on top of gravity
HANDLE_RADIUS = 0.01  # a round bar 2 cm thick ...
HANDLE_HALF_LENGTH = 0.06  # ... and 12 cm long, along y: a hand a voxel off along it still holds it
HANDLE_OUT = (
    0.06  # bar axis this far in front of the lid's front edge: the open fingers (8.6 cm apart) clear it
)
HANDLE_Y = -0.09  # bar centre along y in the lid frame: toward the right arm
HANDLE_DAMPING = 0.002  # the swivel
BOTTLE_RADIUS = 0.02
BOTTLE_HALF_HEIGHT = 0.05  # a 10 cm bottle
BOTTLE_DENSITY = 400.0  # ~0.05 kg
BOTTLE_FRICTION = (1.5, 0.005, 0.0001)
FRIDGE_X_RANGE = (0.0, 0.06)  # box centre, table frame
FRIDGE_Y_RANGE = (-0.12, -0.07)
BOTTLE_X_RANGE = (-0.12, 0.0)
BOTTLE_Y_RANGE = (0.17, 0.23)
OPEN_ANGLES = np.radians((25.0, 50.0, 75.0))  # the right hand's arc, in three straight moves (at 60 deg the
# lid leans over the left wrist as it lowers the bottle)
APPROACH = 0.07  # m above a grasp before closing in
HANDLE_GRIP_LOW = 0.01  # the right grip site this far below the bar's axis: the bar sits up in the fingers,
# with finger below it (at the axis, the bar slid down out of the pinch at 75 deg in 2 of 20 seeds)
BOTTLE_GRIP_BELOW_TOP = 0.025  # grip site this far below the bottle's top
BOTTLE_SLOT = (-0.05, 0.06)  # where the bottle goes: box-frame x, y (front half, away from the lid)
CARRY_CLEARANCE = 0.05  # the bottle's bottom this far over the rim while carried over
DROP = 0.035  # let go with the bottle's bottom this far over the floor (the palm stays above the rim;
# a bottle tilted in the fingers reaches the floor ~2 cm early)
LEFT_RETREAT = np.array((-0.08, 0.10, 0.12))  # the left hand withdraws up and back to its side, clear
# of the lid's path when it falls shut
RIGHT_RETREAT = np.array((0.0, 0.0, 0.10))  # the right hand rises straight off the bar after letting go
# (the bar leaves between its open fingers; backing off toward the robots would drag it along)


class PutBottleInFridge(BimanualTaskEnv):
    info = TaskInfo(
        name="bimanual_put_bottle_in_fridge",
        instruction_templates=TEMPLATES,
        stabilizing_arm="right",
        acting_arm="left",
        description="open the chest fridge's lid with the right arm, hold it, and put the bottle inside with the left",
        notes=[
            "right arm = stabilizing: it opens the lid by its swivel handle and holds it open; left arm ="
            " acting: it places the bottle (RLBench2 labels the first four waypoints right, the rest left)",
            "a chest fridge (lid hinged at the back, closed by gravity, a light spring and damping) instead of"
            " RLBench2's upright one: see the module notes",
            "success (RLBench2): the bottle's centre inside the box and neither gripper grasping anything",
        ],
    )

    # --- model -------------------------------------------------------------------------------------
    def _make_objects(self):
        self.bottle = CylinderObject(
            name="bottle",
            size=(BOTTLE_RADIUS, BOTTLE_HALF_HEIGHT),
            density=BOTTLE_DENSITY,
            friction=BOTTLE_FRICTION,
            rgba=(0.1, 0.55, 0.3, 1.0),
        )
        return [self.bottle], None

    def _extra_worldbody(self, worldbody: ET.Element) -> None:
        hx, hy, h, t = *BOX_HALF, BOX_HEIGHT, WALL
        white, grey = "0.92 0.93 0.95 1", "0.55 0.57 0.6 1"
        base = ET.SubElement(worldbody, "body", name="fridge_base", pos=f"0 0 {self.table_top_z}")
        solid_box(base, "fridge_floor", (hx, hy, t / 2), (0, 0, t / 2), white)
        solid_box(base, "fridge_front", (t / 2, hy, h / 2), (-hx + t / 2, 0, h / 2), white)
        solid_box(base, "fridge_back", (t / 2, hy, h / 2), (hx - t / 2, 0, h / 2), white)
        for side, y in (("left", hy - t / 2), ("right", -hy + t / 2)):
            solid_box(base, f"fridge_{side}", (hx, t / 2, h / 2), (0, y, h / 2), white)
        lid = ET.SubElement(base, "body", name="fridge_lid", pos=f"{hx:g} 0 {h:g}")
        ET.SubElement(
            lid, "joint", name="fridge_lid_hinge", type="hinge", axis="0 1 0", range=f"0 {LID_OPEN_MAX:.4f}",
            damping=f"{LID_DAMPING:g}", stiffness=f"{LID_SPRING:g}", springref="0",
        )  # fmt: skip
        lid_half_x = hx + LID_OVERHANG / 2
        solid_box(
            lid,
            "fridge_lid",
            (lid_half_x, hy, LID_HALF_Z),
            (-lid_half_x, 0, LID_HALF_Z),
            grey,
            density=LID_DENSITY,
        )
        handle_x = -2 * lid_half_x - HANDLE_OUT
        handle = swivel_bar(
            lid, "fridge_handle", (handle_x, HANDLE_Y, LID_HALF_Z), HANDLE_RADIUS, HANDLE_HALF_LENGTH,
            "0.15 0.15 0.15 1", HANDLE_DAMPING,
        )  # fmt: skip
        for k, y in enumerate(
            (-HANDLE_HALF_LENGTH + 0.005, HANDLE_HALF_LENGTH - 0.005)
        ):  # the two brackets (visual)
            ET.SubElement(
                handle, "geom", name=f"fridge_bracket{k}_vis", type="box",
                size=f"{HANDLE_OUT / 2:g} 0.004 0.004", pos=f"{HANDLE_OUT / 2:g} {y:g} 0",
                rgba="0.15 0.15 0.15 1", contype="0", conaffinity="0", group="1",
            )  # fmt: skip

    def task_objects(self) -> dict[str, list[str]]:
        return {
            "bottle": [self.bottle.root_body],
            "fridge_base": ["fridge_base"],
            "fridge_lid": ["fridge_lid"],
        }

    # --- reset -------------------------------------------------------------------------------------
    def _reset_internal(self):
        super()._reset_internal()
        if self.deterministic_reset:
            return
        rng = self.rng
        fridge = (rng.uniform(*FRIDGE_X_RANGE), rng.uniform(*FRIDGE_Y_RANGE), self.table_top_z)
        self.sim.model.body_pos[self.sim.model.body_name2id("fridge_base")] = fridge
        bottle = (
            rng.uniform(*BOTTLE_X_RANGE),
            rng.uniform(*BOTTLE_Y_RANGE),
            self.table_top_z + BOTTLE_HALF_HEIGHT,
        )
        self.sim.data.set_joint_qpos(self.bottle.joints[0], np.r_[bottle, 1.0, 0.0, 0.0, 0.0])
        self.sim.forward()

    # --- success -----------------------------------------------------------------------------------
    def fridge_origin(self) -> np.ndarray:
        return self.body_pos("fridge_base")

    def lid_angle(self) -> float:
        return float(self.sim.data.get_joint_qpos("fridge_lid_hinge"))

    def in_fridge(self, xyz) -> bool:
        local = np.asarray(xyz) - self.fridge_origin()  # the box is not rotated
        inner = np.array(BOX_HALF) - WALL
        return bool(np.all(np.abs(local[:2]) <= inner) and WALL <= local[2] <= BOX_HEIGHT)

    def _check_success(self) -> bool:
        grippers = [robot.gripper["right"] for robot in self.robots]
        held = [self.bottle, ["fridge_handle_col"], ["fridge_lid_col"]]
        empty = not any(self._check_grasp(gripper=g, object_geoms=o) for g in grippers for o in held)
        return self.in_fridge(self.body_pos(self.bottle.root_body)) and empty

    # --- expert ------------------------------------------------------------------------------------
    def handle_position(self, angle: float) -> np.ndarray:
        """World position of the handle's swivel axis with the lid open by `angle` (rad)."""
        hinge = self.fridge_origin() + (BOX_HALF[0], 0.0, BOX_HEIGHT)
        return about_hinge(hinge, -2 * BOX_HALF[0] - LID_OVERHANG - HANDLE_OUT, LID_HALF_Z, HANDLE_Y, angle)

    def handle_grip(self, angle: float) -> np.ndarray:
        """Where the right hand's grip site goes to hold the handle with the lid open by `angle` (rad)."""
        return self.handle_position(angle) - (0.0, 0.0, HANDLE_GRIP_LOW)

    def expert(self, env):
        up = np.array((0.0, 0.0, APPROACH))
        q_handle = topdown_quat(np.pi / 2)  # fingers along x, across the bar
        closed = self.handle_grip(0.0)
        yield waypoint(
            arm_action(closed + up, q_handle, 1.0), hold(env, "left"), "right", "right: above the handle"
        )
        yield waypoint(
            arm_action(closed, q_handle, 0.0), hold(env, "left"), "right", "right: grasp the handle"
        )
        for angle in OPEN_ANGLES:
            right = arm_action(self.handle_grip(angle), q_handle, 0.0)
            yield waypoint(
                right, hold(env, "left"), "right", f"right: lift the lid to {np.degrees(angle):.0f} deg"
            )
        bottle = self.body_pos(self.bottle.root_body)
        q_bottle = topdown_quat(0.0)  # fingers along y: the hand's thin side faces the lid
        grip_drop = BOTTLE_HALF_HEIGHT - BOTTLE_GRIP_BELOW_TOP  # grip site above the bottle's centre
        grasp = bottle + (0.0, 0.0, grip_drop)
        yield waypoint(right, arm_action(grasp + up, q_bottle, 1.0), "left", "left: above the bottle")
        yield waypoint(right, arm_action(grasp, q_bottle, 0.0), "left", "left: grasp the bottle")
        table = self.table_top_z
        carry_z = table + BOX_HEIGHT + CARRY_CLEARANCE + BOTTLE_HALF_HEIGHT + grip_drop
        yield waypoint(
            right, arm_action((*grasp[:2], carry_z), q_bottle, 0.0), "left", "left: lift the bottle"
        )
        slot = self.fridge_origin()[:2] + np.array(BOTTLE_SLOT)
        yield waypoint(right, arm_action((*slot, carry_z), q_bottle, 0.0), "left", "left: over the fridge")
        place_z = table + WALL + DROP + BOTTLE_HALF_HEIGHT + grip_drop
        yield waypoint(
            right, arm_action((*slot, place_z), q_bottle, 1.0), "left", "left: lower it in, let go"
        )
        yield waypoint(
            right, arm_action(np.r_[slot, place_z] + LEFT_RETREAT, q_bottle, 1.0), "left", "left: withdraw"
        )
        pos, _ = env.eef_pose("right")
        yield waypoint(arm_action(pos, q_handle, 1.0), hold(env, "left"), "right", "right: let go of the lid")
        yield waypoint(
            arm_action(pos + RIGHT_RETREAT, q_handle, 1.0),
            hold(env, "left"),
            "right",
            "right: rise off the handle",
        )
