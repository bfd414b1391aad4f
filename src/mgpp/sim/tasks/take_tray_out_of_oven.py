"""bimanual_take_tray_out_of_oven (RLBench2): one arm opens the oven door and holds it, the other takes the tray.

The oven is a box on the table with a cavity open at the front and a door on a real hinge along the
cavity's bottom front edge (damped, sprung shut). The door's handle is a round bar on a swivel above its
top edge: the right arm pinches it from above and keeps its hand pointing down while the door swings
down toward the robots. The tray rests on a rack inside, a flat tab sticking out of its front edge.
The left arm pinches the tab from the front (fingers closing top and bottom: the tray then hangs
level from the pinch), pulls the tray out, lifts it over the oven and sets it down on the oven's roof,
lets go and withdraws; then the right lets go of the door.

RLBench2's success: the tray out of the oven's cavity and neither gripper grasping anything (it does
not ask for a height). Where it lifts the tray and takes it away, ours puts it on the roof, the free
surface nearest to a hand that must stay horizontal.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np

from mgpp.sim.experts import arm_action, gripper_quat, hold, topdown_quat, waypoint
from mgpp.sim.mjcf import about_hinge, solid_box, swivel_bar
from mgpp.sim.scene import BimanualTaskEnv, TaskInfo

TEMPLATES = [  # RLBench2's seven descriptions, in its order (the first is the instruction)
    "take tray out of oven",
    "open the oven and take the baking tray out",
    "grasp the handle on the over door, open it, and remove the tray from the oven",
    "get the baking tray from the oven",
    "get the tray",
    "take out the tray",
    "retrieve the oven tray",
]
OVEN_HALF = (0.13, 0.15)  # outer half size in x (depth) and y (width)
WALL = 0.01  # roof and wall thickness
BASE = 0.03  # floor thickness: the hinge sits this high, so the open door clears the table
CAVITY_HEIGHT = 0.22  # m between the floor and the roof
OVEN_HEIGHT = BASE + CAVITY_HEIGHT + WALL
DOOR_THICK = 0.015
DOOR_HEIGHT = CAVITY_HEIGHT + WALL  # its top edge level with the roof
DOOR_DENSITY = 300.0
ROOF_WINDOW_HALF = (0.04, 0.07)  # the roof's window over the tray: 8 x 14 cm (the tray: 12 x 20)
DOOR_DAMPING = 0.05  # N m s / rad
DOOR_SPRING = 1.0  # N m / rad toward shut: it swings back once let go (gravity pulls an open door
# further open with ~0.6 N m at 90 deg; at 0.6 the two balanced at 6 deg)
DOOR_OPEN_MAX = np.radians(95)
HANDLE_RISE = 0.04  # the bar's axis this far above the door's top edge (in the door's plane)
HANDLE_RADIUS = 0.01
HANDLE_HALF_LENGTH = 0.04
HANDLE_Y = -0.11  # along the door, toward the right arm: at its end, away from the tray
RACK_HEIGHT = 0.15  # the tray's bottom this far over the cavity floor (on two rails)
TRAY_HALF = (0.06, 0.10, 0.003)  # a 12 x 20 cm tray, 6 mm thick
TAB_HALF = (0.015, 0.03, 0.005)  # the tab on its front edge: 3 cm out, 6 cm wide, 1 cm thick ...
TAB_Y = 0.06  # ... toward the left arm: centred, the left forearm met the right wrist holding the door
TRAY_DENSITY = 400.0  # ~0.1 kg
TRAY_FRICTION = "0.4 0.005 0.0001"  # it slides off the rack
TRAY_BACK_GAP = 0.093  # the tray's back edge this far from the cavity's back wall: its tab ends 0.7 cm
# inside the cavity (clear of the shut door), so the left palm (21 cm tall) pinching it at TAB_DEPTH stays
# clear of the roof's front edge
OVEN_X_RANGE = (0.09, 0.14)  # oven centre, table frame (its front faces the robots, -x)
OVEN_Y_RANGE = (0.0, 0.06)  # a little toward the left arm, which works at its +y side
OPEN_ANGLES = np.radians((30.0, 55.0, 80.0))  # the right hand's arc, in three straight moves
APPROACH = 0.07  # m above the handle before closing in
LEFT_CLEAR = np.array((-0.20, 0.30, 1.15))  # the left hand waits here (world, as it was turned) while the
# door swings down: its rest pose is in the door's way
TAB_DEPTH = 0.023  # the left grip site this far into the tab from its front edge: a pinch decoded an x
# voxel's half (9 mm) shallower still holds 1.4 cm of it (at 1.5 cm, 0.8 cm held slipped on the pull)
LINE_UP = 0.08  # line up this far in front of the tab before reaching in
PULL_OUT = 0.175  # pull the tray this far toward the robots: clear of the cavity, short of the right hand ...
PULL_ASIDE = 0.03  # ... and this far toward the left arm (+y): straight back, the left forearm met the right
# wrist in 10 of 50 seeds
OVER_ROOF = 0.05  # carry the tray's bottom this far over the roof: the lower finger clears it too
ROOF_GRIP_X = -0.02  # then move it back over the roof until the grip is this far in front of the oven's
# front face (the lower finger goes down in front of it) ...
SET_DOWN = 0.004  # ... and let go with its bottom this far over the roof
BACK_OFF = np.array((-0.12, 0.0, 0.12))  # the left hand backs out and up after letting go: clear of
# the door's top edge swinging shut
RISE = 0.10  # the right hand rises this far off the handle after letting go


def roof_bars(half: tuple[float, float]) -> dict[str, tuple[float, float, float, float]]:
    """The roof's four bars as (x0, x1, y0, y1) in the oven frame, round a window over the tray: the
    overhead camera sees the tray in the shut oven (RLBench2's oven door has a glass window; ours faces
    the robots, away from the front camera). The window is smaller than the tray, which rests on the
    bars when set on the roof."""
    hx, hy = half
    cx = tray_centre_x()
    wx, wy = ROOF_WINDOW_HALF
    return {
        "front": (-hx, cx - wx, -hy, hy),
        "back": (cx + wx, hx, -hy, hy),
        "left": (cx - wx, cx + wx, wy, hy),
        "right": (cx - wx, cx + wx, -hy, -wy),
    }


def tray_centre_x() -> float:
    """The tray's x at reset, in the oven frame."""
    return OVEN_HALF[0] - WALL - TRAY_BACK_GAP - TRAY_HALF[0]


class TakeTrayOutOfOven(BimanualTaskEnv):
    info = TaskInfo(
        name="bimanual_take_tray_out_of_oven",
        instruction_templates=TEMPLATES,
        stabilizing_arm="right",
        acting_arm="left",
        description="open the oven door with the right arm, hold it, and take the tray out with the left",
        notes=[
            "right arm = stabilizing: it opens the door by its swivel handle and holds it; left arm = acting:"
            " it takes the tray out (RLBench2 labels the first four waypoints right, the rest left)",
            "the tray goes onto the oven's roof (RLBench2's tray is lifted away): see the module notes",
            "success (RLBench2): the tray's centre outside the oven's cavity and neither gripper grasping",
        ],
    )

    # --- model -------------------------------------------------------------------------------------
    def _make_objects(self):
        return [], None

    def _extra_worldbody(self, worldbody: ET.Element) -> None:
        hx, hy, t, h = *OVEN_HALF, WALL, OVEN_HEIGHT
        dark, steel = "0.2 0.2 0.22 1", "0.6 0.62 0.65 1"
        oven = ET.SubElement(worldbody, "body", name="oven_base", pos=f"0 0 {self.table_top_z}")
        solid_box(oven, "oven_floor", (hx, hy, BASE / 2), (0, 0, BASE / 2), dark)
        for name, (x0, x1, y0, y1) in roof_bars((hx, hy)).items():
            half = ((x1 - x0) / 2, (y1 - y0) / 2, t / 2)
            solid_box(oven, f"oven_roof_{name}", half, ((x0 + x1) / 2, (y0 + y1) / 2, h - t / 2), dark)
        solid_box(
            oven, "oven_back", (t / 2, hy, CAVITY_HEIGHT / 2), (hx - t / 2, 0, BASE + CAVITY_HEIGHT / 2), dark
        )
        for side, y in (("left", hy - t / 2), ("right", -hy + t / 2)):
            solid_box(
                oven, f"oven_{side}", (hx, t / 2, CAVITY_HEIGHT / 2), (0, y, BASE + CAVITY_HEIGHT / 2), dark
            )
        rail_z = BASE + RACK_HEIGHT - 0.004
        # The rails run from the back wall to 1 cm behind the tray's front edge: a lower finger pinching
        # the tab a voxel deeper than the expert met rails that ran on to the cavity's front
        rail_back = hx - t
        rail_front = rail_back - TRAY_BACK_GAP - 2 * TRAY_HALF[0] + 0.01
        rail_half_x, rail_x = (rail_back - rail_front) / 2, (rail_back + rail_front) / 2
        for side, y in (("l", TRAY_HALF[1] - 0.02), ("r", -TRAY_HALF[1] + 0.02)):
            solid_box(oven, f"oven_rail_{side}", (rail_half_x, 0.006, 0.004), (rail_x, y, rail_z), steel)
        # The door: hinged on the cavity's bottom front edge, its inner face on the cavity's front plane.
        door = ET.SubElement(oven, "body", name="oven_door", pos=f"{-hx:g} 0 {BASE:g}")
        ET.SubElement(
            door, "joint", name="oven_door_hinge", type="hinge", axis="0 1 0",
            range=f"{-DOOR_OPEN_MAX:.4f} 0", damping=f"{DOOR_DAMPING:g}", stiffness=f"{DOOR_SPRING:g}", springref="0",
        )  # fmt: skip
        solid_box(door, "oven_door", (DOOR_THICK / 2, hy, DOOR_HEIGHT / 2), (-DOOR_THICK / 2, 0, DOOR_HEIGHT / 2),
            "0.25 0.25 0.28 1", density=DOOR_DENSITY)  # fmt: skip
        handle_pos = (-DOOR_THICK / 2, HANDLE_Y, DOOR_HEIGHT + HANDLE_RISE)
        handle = swivel_bar(
            door, "oven_handle", handle_pos, HANDLE_RADIUS, HANDLE_HALF_LENGTH, "0.8 0.8 0.82 1", 0.002
        )
        for k, y in enumerate((-HANDLE_HALF_LENGTH + 0.006, HANDLE_HALF_LENGTH - 0.006)):  # brackets (visual)
            ET.SubElement(
                handle, "geom", name=f"oven_bracket{k}_vis", type="box", size=f"0.004 0.004 {HANDLE_RISE / 2:g}",
                pos=f"0 {y:g} {-HANDLE_RISE / 2:g}", rgba="0.8 0.8 0.82 1", contype="0", conaffinity="0", group="1",
            )  # fmt: skip
        # The tray: a free body; its frame at the plate's centre.
        tray = ET.SubElement(worldbody, "body", name="tray", pos=f"0 0 {self.table_top_z + 0.5}")
        ET.SubElement(tray, "freejoint", name="tray_joint")
        solid_box(
            tray,
            "tray_plate",
            TRAY_HALF,
            (0, 0, 0),
            "0.75 0.5 0.25 1",
            density=TRAY_DENSITY,
            friction=TRAY_FRICTION,
        )
        tab_pos = (-TRAY_HALF[0] - TAB_HALF[0], TAB_Y, 0)
        solid_box(
            tray,
            "tray_tab",
            TAB_HALF,
            tab_pos,
            "0.6 0.38 0.18 1",
            density=TRAY_DENSITY,
            friction="1.5 0.005 0.0001",
        )

    def task_objects(self) -> dict[str, list[str]]:
        return {"tray": ["tray"], "oven_base": ["oven_base"], "oven_door": ["oven_door"]}

    # --- reset -------------------------------------------------------------------------------------
    def _reset_internal(self):
        super()._reset_internal()
        if self.deterministic_reset:
            return
        x, y = self.rng.uniform(*OVEN_X_RANGE), self.rng.uniform(*OVEN_Y_RANGE)
        self.sim.model.body_pos[self.sim.model.body_name2id("oven_base")] = (x, y, self.table_top_z)
        tray_x = x + tray_centre_x()
        tray_z = self.table_top_z + BASE + RACK_HEIGHT + TRAY_HALF[2]
        self.sim.data.set_joint_qpos("tray_joint", np.array((tray_x, y, tray_z, 1.0, 0.0, 0.0, 0.0)))
        self.sim.forward()

    # --- success -----------------------------------------------------------------------------------
    def oven_origin(self) -> np.ndarray:
        return self.body_pos("oven_base")

    def door_angle(self) -> float:
        """How far the door is open (rad, >= 0)."""
        return -float(self.sim.data.get_joint_qpos("oven_door_hinge"))

    def in_cavity(self, xyz) -> bool:
        local = np.asarray(xyz) - self.oven_origin()  # the oven is not rotated
        inside_x = -OVEN_HALF[0] <= local[0] <= OVEN_HALF[0] - WALL
        inside_y = abs(local[1]) <= OVEN_HALF[1] - WALL
        return bool(inside_x and inside_y and BASE <= local[2] <= BASE + CAVITY_HEIGHT)

    def _check_success(self) -> bool:
        grippers = [robot.gripper["right"] for robot in self.robots]
        held = [["tray_plate_col", "tray_tab_col"], ["oven_handle_col"], ["oven_door_col"]]
        empty = not any(self._check_grasp(gripper=g, object_geoms=o) for g in grippers for o in held)
        tray = self.body_pos("tray")
        return bool(np.isfinite(tray).all() and not self.in_cavity(tray) and empty)

    # --- expert ------------------------------------------------------------------------------------
    def handle_position(self, angle: float) -> np.ndarray:
        """World position of the handle's swivel axis with the door open by `angle` (rad)."""
        hinge = self.oven_origin() + (-OVEN_HALF[0], 0.0, BASE)
        # The door opens by turning about +y by -angle.
        return about_hinge(hinge, -DOOR_THICK / 2, DOOR_HEIGHT + HANDLE_RISE, HANDLE_Y, -angle)

    def expert(self, env):
        up = np.array((0.0, 0.0, APPROACH))
        q_handle = topdown_quat(np.pi / 2)  # fingers along x, across the bar
        shut = self.handle_position(0.0)
        q_tab = gripper_quat(
            (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)
        )  # pointing into the oven, fingers top and bottom
        left_wait = arm_action(LEFT_CLEAR, hold(env, "left").quat, 1.0)
        yield waypoint(
            arm_action(shut + up, q_handle, 1.0), left_wait, "both", "right: above the handle; left: clear"
        )
        yield waypoint(arm_action(shut, q_handle, 0.0), left_wait, "right", "right: grasp the handle")
        for angle in OPEN_ANGLES:
            right = arm_action(self.handle_position(angle), q_handle, 0.0)
            yield waypoint(right, left_wait, "right", f"right: open the door to {np.degrees(angle):.0f} deg")
        tray = self.body_pos("tray")
        grip = tray + np.array((-TRAY_HALF[0] - 2 * TAB_HALF[0] + TAB_DEPTH, TAB_Y, 0.0))
        back = np.array((-LINE_UP, 0.0, 0.0))

        def left(pos, grip_open, note):
            return waypoint(right, arm_action(pos, q_tab, grip_open), "left", note)

        yield left(grip + back, 1.0, "left: line up with the tray's tab")
        yield left(grip, 0.0, "left: pinch the tab")
        out = grip + (-PULL_OUT, PULL_ASIDE, 0.0)
        yield left(out, 0.0, "left: pull the tray out")
        roof = self.oven_origin()[2] + OVEN_HEIGHT
        lift = roof + OVER_ROOF + TRAY_HALF[2] - tray[2]
        yield left(out + (0.0, 0.0, lift), 0.0, "left: lift it over the oven")
        front = self.oven_origin()[0] - OVEN_HALF[0]
        over = np.array((front + ROOF_GRIP_X, out[1], out[2] + lift))
        yield left(over, 0.0, "left: over the roof")
        place = over - (0.0, 0.0, OVER_ROOF - SET_DOWN)
        yield left(place, 1.0, "left: set it down, let go")
        yield left(place + BACK_OFF, 1.0, "left: back out")
        pos, _ = env.eef_pose("right")
        yield waypoint(
            arm_action(pos, q_handle, 1.0), hold(env, "left"), "right", "right: let go of the door"
        )
        yield waypoint(
            arm_action(pos + (0, 0, RISE), q_handle, 1.0), hold(env, "left"), "right", "right: rise"
        )
