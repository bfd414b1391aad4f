"""bimanual_sweep_to_dustpan (RLBench2): one arm holds a dustpan on the table, the other sweeps dirt into it.

Objects, all free bodies built from boxes and spheres:
- a dustpan: a back wall, two side walls, a 2 mm floor under its back 3 cm, its mouth open toward +y,
  and a handle bar sticking out of the back wall toward -y (the right arm's);
- a broom: a 14 cm head lying along x with an upright post on it, standing on a 4 mm mat (the left arm
  pinches the post from above, like a joystick, and pushes the head along 4 mm over the table);
- five dirt particles: 7 mm spheres (they roll where cubes would snag);
  rolling friction stops them rolling on once the broom stops.

Roles as RLBench2 labels the waypoints: its waypoints 5-7 are the right arm's (it takes and holds the
dustpan, the stabilizing arm), every other one the left arm's (it takes the broom and sweeps, acting).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
from robosuite.models.objects import BallObject, CompositeObject

from mgpp.sim.experts import arm_action, hold, topdown_quat, waypoint
from mgpp.sim.mjcf import solid_box
from mgpp.sim.scene import BimanualTaskEnv, TaskInfo

TEMPLATES = [  # RLBench2's seven descriptions, in its order (the first is the instruction)
    "sweep dirt to dustpan",
    "sweep the dirt up",
    "use the broom to brush the dirt into the dustpan",
    "clean up the dirt",
    "pick up the brush and clean up the table",
    "grasping the broom by its handle, clear way the dirt from the table",
    "leave the table clean",
]
DIRT_COUNT = 5  # RLBench2's DIRT_NUM
DIRT_RADIUS = 0.007  # m
DIRT_DENSITY = 800.0  # kg/m^3 (~1 g each)
DIRT_FRICTION = (0.6, 0.005, 0.002)  # sliding, torsional, rolling (condim 6: rolling resistance)
DIRT_MIN_GAP = 0.02  # particle centres at least this far apart at reset
PAN_FLOOR = (0.095, 0.065, 0.001)  # half sizes of the pan's inside: 19 cm wide (x), 13 cm deep (y); its
# 2 mm floor plate covers the back PLATE_DEPTH only, so a broom head sliding on the table meets no edge
# (a real pan's thin front lip lies flush on the floor; a 2 mm step stopped the head and piled the dirt)
PLATE_DEPTH = 0.03  # the plate's depth along y: 10 cm of table in front of it (see INTO_PAN)
PAN_WALL = 0.004  # wall half thickness
PAN_WALL_HALF_HEIGHT = 0.02  # 4 cm walls
PAN_HANDLE = (0.01, 0.045, 0.01)  # handle bar half sizes: 2 x 9 x 2 cm, along y behind the back wall
PAN_HANDLE_Z = 0.025  # handle bar centre above the table (the floor's bottom)
PAN_DENSITY = 500.0
BROOM_HEAD = (0.07, 0.015, 0.012)  # half sizes: 14 cm along x, 3 cm deep, 2.4 cm tall
BROOM_POST = (0.01, 0.01, 0.055)  # half sizes of the upright post on the head's centre
BROOM_DENSITY = 500.0
BROOM_HEAD_FRICTION = (0.3, 0.005, 0.0001)  # where the head touches the table or the mat
BROOM_POST_FRICTION = (2.0, 0.01, 0.0001)  # the post does not turn in the fingers
PAN_X_RANGE = (-0.03, 0.05)  # dustpan centre x (table frame)
PAN_Y_RANGE = (-0.19, -0.15)  # dustpan centre y (its mouth faces +y)
DIRT_DX = 0.04  # dirt x within +- this of the dustpan's centre x (the broom head covers 14 cm)
DIRT_Y_RANGE = (-0.02, 0.06)  # dirt y (world), between the dustpan and the broom
BROOM_DX = 0.02  # broom x within +- this of the dustpan's
BROOM_Y_RANGE = (0.16, 0.20)  # broom centre y: its mat clear of where the stroke starts
GRIP_BELOW_POST_TOP = 0.027  # the left grip site this far below the post's top: 111 mm over the table,
# a 50^3 voxel centre (a grasp decoded across a bin boundary took the post 5 mm higher: replays 4/10)
BROOM_MAT = (0.08, 0.025, 0.002)  # half sizes of the rubber mat the broom stands on: 4 mm thick. The
# stroke runs with the hand at its grasp height, so the head hovers the mat's thickness over the table
# whichever bin a policy's decode puts the two at (a grasp and a stroke decoded to one bin centre keep
# the head as high over the table as it stood when grasped). On the table itself the head dragged,
# tilted ~20 deg back in the fingers and left the dirt at the pan's mouth (replays 84%); a stroke one
# z bin (14 mm) higher passes over the 14 mm dirt.
BEHIND_DIRT = 0.035  # start the stroke with the head's front face this far behind the rearmost dirt
INTO_PAN = 0.06  # end the stroke with the head's front face this far past the mouth: a y voxel (2.7 cm)
# shorter still takes the dirt in, a voxel longer stops short of the plate
APPROACH = 0.08  # approach this far above a grasp point
CARRY = 0.03  # lift the broom this far to carry it over to the start of the stroke
PRESS = 0.003  # the right hand holds the handle this far below where it grasped it (keeps the pan down)
SWEEP_STEPS = 120  # budget for the slow stroke (pushing the dirt)


def dustpan() -> CompositeObject:
    """The dustpan: body frame at the floor's centre, on the table (z = 0 is the floor's bottom)."""
    fx, fy, fz = PAN_FLOOR
    w, h = PAN_WALL, PAN_WALL_HALF_HEIGHT
    hx, hy, hz = PAN_HANDLE
    geoms = [  # (name, half size, centre)
        ("floor", (fx, PLATE_DEPTH / 2, fz), (0.0, -fy + PLATE_DEPTH / 2, fz)),  # see PLATE_DEPTH
        ("back", (fx, w, h), (0.0, -fy - w, h)),
        ("side_l", (w, fy, h), (-fx - w, 0.0, h)),
        ("side_r", (w, fy, h), (fx + w, 0.0, h)),
        ("handle", PAN_HANDLE, (0.0, -fy - 2 * w - hy, PAN_HANDLE_Z)),
    ]
    # CompositeObject places geoms by their lower corner inside a total bounding box.
    lo = np.min([np.subtract(c, s) for _, s, c in geoms], axis=0)
    hi = np.max([np.add(c, s) for _, s, c in geoms], axis=0)
    half = (hi - lo) / 2
    return CompositeObject(
        name="dustpan",
        total_size=list(half),
        geom_types=["box"] * len(geoms),
        geom_sizes=[list(s) for _, s, _ in geoms],
        geom_locations=[list(np.subtract(c, s) - lo) for _, s, c in geoms],
        geom_names=[n for n, _, _ in geoms],
        geom_rgbas=[(0.15, 0.45, 0.75, 1.0)] * 4 + [(0.1, 0.1, 0.1, 1.0)],
        density=PAN_DENSITY,
        joints="default",
        obj_types="all",
        locations_relative_to_center=False,
    )


class SweepToDustpan(BimanualTaskEnv):
    info = TaskInfo(
        name="bimanual_sweep_to_dustpan",
        instruction_templates=TEMPLATES,
        stabilizing_arm="right",
        acting_arm="left",
        description="hold the dustpan down with the right arm and sweep the five dirt particles into it",
        notes=[
            "right arm = stabilizing: it grasps the dustpan's handle and holds the pan on the table;"
            " left arm = acting: it sweeps with the broom (RLBench2 labels waypoints 5-7 right, the rest left)",
            "the broom is a 14 cm head with an upright post, pinched from above (RLBench2's broom has a long"
            " handle held at an angle; a Panda pinching a slanted handle while dragging the head was not stable)",
            "dirt: 5 spheres of 7 mm radius; success (RLBench2): every particle inside the dustpan's volume",
        ],
    )

    # --- model -------------------------------------------------------------------------------------
    def _make_objects(self):
        self.dustpan = dustpan()
        self.broom = CompositeObject(
            name="broom",
            total_size=[BROOM_HEAD[0], BROOM_HEAD[1], BROOM_HEAD[2] + BROOM_POST[2]],
            geom_types=["box", "box"],
            geom_sizes=[list(BROOM_HEAD), list(BROOM_POST)],
            geom_locations=[
                [0.0, 0.0, 0.0],
                [BROOM_HEAD[0] - BROOM_POST[0], BROOM_HEAD[1] - BROOM_POST[1], 2 * BROOM_HEAD[2]],
            ],
            geom_names=["head", "post"],
            geom_rgbas=[(0.55, 0.35, 0.2, 1.0), (0.85, 0.8, 0.2, 1.0)],
            geom_frictions=[list(BROOM_HEAD_FRICTION), list(BROOM_POST_FRICTION)],
            density=BROOM_DENSITY,
            joints="default",
            obj_types="all",
            locations_relative_to_center=False,
        )
        self.dirt = [
            BallObject(
                name=f"dirt{i}",
                size=[DIRT_RADIUS],
                density=DIRT_DENSITY,
                friction=DIRT_FRICTION,
                rgba=(0.35, 0.25, 0.15, 1.0),
                solimp=(0.95, 0.99, 0.001),
            )
            for i in range(DIRT_COUNT)
        ]
        for ball in self.dirt:
            for geom in ball.get_obj().iter("geom"):
                if geom.get("group") != "1":
                    geom.set("condim", "6")  # rolling friction
        return [self.dustpan, self.broom, *self.dirt], None

    def _extra_worldbody(self, worldbody: ET.Element) -> None:
        mat = ET.SubElement(worldbody, "body", name="broom_mat", pos=f"0 0 {self.table_top_z}")
        solid_box(mat, "broom_mat", BROOM_MAT, (0, 0, BROOM_MAT[2]), "0.2 0.2 0.22 1")

    def task_objects(self) -> dict[str, list[str]]:
        return {obj.name: [obj.root_body] for obj in self.objects}

    # --- reset -------------------------------------------------------------------------------------
    def _set_pose(self, obj, xyz, yaw: float = 0.0) -> None:
        quat = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
        self.sim.data.set_joint_qpos(obj.joints[0], np.r_[xyz, quat])

    def _reset_internal(self):
        super()._reset_internal()
        if self.deterministic_reset:
            return
        rng, table = self.rng, self.table_top_z
        pan = np.array((rng.uniform(*PAN_X_RANGE), rng.uniform(*PAN_Y_RANGE)))
        # CompositeObject's body frame is its bounding box's centre.
        self._set_pose(self.dustpan, np.r_[pan, table] + self._pan_offset())
        broom = (pan[0] + rng.uniform(-BROOM_DX, BROOM_DX), rng.uniform(*BROOM_Y_RANGE))
        self.sim.model.body_pos[self.sim.model.body_name2id("broom_mat")] = (*broom, table)
        self._set_pose(self.broom, (*broom, table + 2 * BROOM_MAT[2] + BROOM_HEAD[2] + BROOM_POST[2]))
        placed: list[np.ndarray] = []
        for ball in self.dirt:
            while True:
                xy = np.array((pan[0] + rng.uniform(-DIRT_DX, DIRT_DX), rng.uniform(*DIRT_Y_RANGE)))
                if all(np.linalg.norm(xy - p) >= DIRT_MIN_GAP for p in placed):
                    break
            placed.append(xy)
            self._set_pose(ball, (*xy, table + DIRT_RADIUS))
        self.sim.forward()

    def _pan_offset(self) -> np.ndarray:
        """Body origin minus the floor's bottom centre (the composite's frame is its box centre)."""
        fx, fy, fz = PAN_FLOOR
        lo_y = -fy - 2 * PAN_WALL - 2 * PAN_HANDLE[1]
        hi_z = max(2 * PAN_WALL_HALF_HEIGHT, PAN_HANDLE_Z + PAN_HANDLE[2])
        return np.array((0.0, (lo_y + fy) / 2, hi_z / 2))

    # --- success -----------------------------------------------------------------------------------
    def pan_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """The floor's bottom centre (world) and the pan's rotation."""
        body = self.sim.model.body_name2id(self.dustpan.root_body)
        mat = np.array(self.sim.data.body_xmat[body]).reshape(3, 3)
        return self.body_pos(self.dustpan.root_body) - mat @ self._pan_offset(), mat

    def in_pan(self, xyz) -> bool:
        origin, mat = self.pan_frame()
        local = mat.T @ (np.asarray(xyz) - origin)
        fx, fy, _ = PAN_FLOOR
        return bool(
            abs(local[0]) <= fx and abs(local[1]) <= fy and 0.0 <= local[2] <= 2 * PAN_WALL_HALF_HEIGHT
        )

    def _check_success(self) -> bool:
        return all(self.in_pan(self.body_pos(ball.root_body)) for ball in self.dirt)

    # --- expert ------------------------------------------------------------------------------------
    def expert(self, env):
        table = self.table_top_z
        up = np.array((0.0, 0.0, APPROACH))
        broom = self.body_pos(self.broom.root_body)
        post_top = table + 2 * BROOM_MAT[2] + 2 * BROOM_HEAD[2] + 2 * BROOM_POST[2]
        grip = np.array((broom[0], broom[1], post_top - GRIP_BELOW_POST_TOP))
        q_broom = topdown_quat(0.0)  # fingers along y, across the post
        origin, _ = self.pan_frame()
        handle = origin + (0.0, -PAN_FLOOR[1] - 2 * PAN_WALL - PAN_HANDLE[1], PAN_HANDLE_Z)
        q_pan = topdown_quat(np.pi / 2)  # fingers along x, across the handle bar
        dirt_y = max(self.body_pos(b.root_body)[1] for b in self.dirt)
        start_y = dirt_y + DIRT_RADIUS + BEHIND_DIRT + BROOM_HEAD[1]
        mouth_y = origin[1] + PAN_FLOOR[1]
        end_y = mouth_y - INTO_PAN + BROOM_HEAD[1]
        sweep_z = grip[2]  # see BROOM_MAT
        x = origin[0]

        def left(pos, grip_open):
            return arm_action(pos, q_broom, grip_open)

        yield waypoint(hold(env, "right"), left(grip + up, 1.0), "left", "left: above the broom post")
        yield waypoint(hold(env, "right"), left(grip, 0.0), "left", "left: grasp the broom")
        yield waypoint(hold(env, "right"), left(grip + (0, 0, CARRY), 0.0), "left", "left: lift the broom")
        over = left((x, start_y, sweep_z + CARRY), 0.0)
        yield waypoint(hold(env, "right"), over, "left", "left: broom behind the dirt")
        ready = left((x, start_y, sweep_z), 0.0)
        yield waypoint(hold(env, "right"), ready, "left", "left: lower the broom")
        yield waypoint(arm_action(handle + up, q_pan, 1.0), ready, "right", "right: above the dustpan handle")
        yield waypoint(arm_action(handle, q_pan, 0.0), ready, "right", "right: grasp the handle")
        pan_hold = arm_action(handle - (0, 0, PRESS), q_pan, 0.0)
        yield waypoint(pan_hold, ready, "right", "right: hold the dustpan down")
        stroke = left((x, end_y, sweep_z), 0.0)
        yield waypoint(pan_hold, stroke, "left", "left: sweep into the dustpan", SWEEP_STEPS)
        yield waypoint(pan_hold, left((x, end_y, sweep_z + CARRY), 0.0), "left", "left: lift the broom")
