"""RLBench2's handover_item: one arm picks a coloured item and hands it to the other arm mid-air.

The item is a bar, not a cube: two parallel grippers cannot both pinch a cube without their hands
colliding, while a 14 cm bar has two free ends. The right gripper picks one end top-down and carries the
bar, turned to lie along y, to a handover point between the arms; the left gripper then pinches the other
end the same way, but leaning 45 deg over to its own side: two plain top-down hands 9 cm apart bring the
forearms into each other, and a level, forward-pointing left hand drives its wrist to the joint limits.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from robosuite.models.objects import BoxObject
from robosuite.utils.placement_samplers import UniformRandomSampler

from mgpp.sim.experts import arm_action, gripper_quat, hold, topdown_quat, waypoint
from mgpp.sim.scene import BimanualTaskEnv, TaskInfo

COLORS = {  # RLBench2 colour names -> rgba
    "red": (0.85, 0.1, 0.1, 1.0),
    "green": (0.1, 0.7, 0.15, 1.0),
    "blue": (0.1, 0.25, 0.9, 1.0),
    "yellow": (0.95, 0.85, 0.1, 1.0),
    "purple": (0.55, 0.15, 0.75, 1.0),
}
TEMPLATES = [  # RLBench2's phrasing first
    "bring me the {color} item",
    "hand over the {color} item",
    "pass the {color} item to the other hand",
]
BAR_HALF = (0.015, 0.07, 0.015)  # half sizes: 3 x 14 x 3 cm, long axis = local y
BAR_DENSITY = 400.0  # kg/m^3 (wood): 50 g, light enough that a one-end pinch keeps it level
BAR_FRICTION = (1.5, 0.005, 0.0001)  # grippy (robosuite default 1.0) so a one-end pinch holds the bar level
GRASP_OFFSET = 0.045  # m from the bar centre to each gripper's pinch point along the bar
# Bar yaw range from the y axis: with the pinch yaw kept on the +pi/2 branch the right wrist turns 55..100 deg
# to pick (a bigger fast turn can flip the OSC-driven wrist) and joint 7 stays far from its limits.
YAW_RANGE = np.radians((-35.0, 10.0))
X_RANGE = (-0.20, 0.12)  # bar centres relative to the table centre: inside the right arm's reach ...
Y_RANGE = (-0.45, 0.05)  # ... on the right half, and all in view of the front camera
APPROACH_HEIGHT = 0.08  # m above a pinch point before descending onto it
LIFT_HEIGHT = 0.06  # m straight up off the table before the right arm carries the bar sideways
HANDOVER_POS = np.array((0.02, 0.0, 1.0))  # bar centre during the handover (0.2 m above the table)
RETREAT_HEIGHT = 0.10  # m the right gripper rises after letting go
FINAL_LIFT = 0.06  # m the left gripper lifts at the end, proving it alone holds the bar
SUCCESS_HEIGHT = 0.10  # m above the table top the bar centre must be (RLBench2: item lifted)
LEFT_TILT = np.radians(45.0)  # the left gripper comes in leaning over to its own side (+y), see module doc
LEFT_APPROACH = np.array((0.0, -np.sin(LEFT_TILT), -np.cos(LEFT_TILT)))  # its pointing direction
Q_LEFT = gripper_quat(LEFT_APPROACH, (-1.0, 0.0, 0.0))  # fingers along x, as the right's at the handover
LEFT_BACKOFF = 0.08  # m back along its approach from the far pinch point before reaching in


def _nearest_yaw(yaw: float, ref: float) -> float:
    """The gripper yaw equivalent to `yaw` (mod pi: the gripper is symmetric) closest to `ref`."""
    return ref + (yaw - ref + np.pi / 2) % np.pi - np.pi / 2


class HandoverItem(BimanualTaskEnv):
    """Five bars of different colours; the right arm hands the named one to the left arm.

    Roles: the right arm is the acting arm (it picks the item off the table); the left arm is the
    stabilizing arm (it receives the item and holds it at the end). Variation = which colour is named.
    Success (RLBench2): the named item is grasped by the left gripper, not by the right one, and lifted
    >= 10 cm above the table.
    """

    info = TaskInfo(
        name="bimanual_handover_item",
        instruction_templates=TEMPLATES,
        stabilizing_arm="left",
        acting_arm="right",
        description="pick the named bar among five coloured ones and hand it to the left arm mid-air",
        variations=len(COLORS),
        notes=[
            "right arm = acting arm (picks the item), left arm = stabilizing arm (receives and holds it)",
            "items are 3 x 14 x 3 cm bars; the right pinches one end top-down, the left the other, tilted",
        ],
    )
    color_names: tuple[str, ...] = tuple(COLORS)

    # --- scene -------------------------------------------------------------------------------------
    def _make_objects(self):
        bars = [
            BoxObject(
                name=f"{c}_item",
                size=BAR_HALF,
                rgba=COLORS[c],
                density=BAR_DENSITY,
                friction=BAR_FRICTION,
            )
            for c in self.color_names
        ]
        sampler = UniformRandomSampler(
            name="items",
            mujoco_objects=bars,
            x_range=X_RANGE,
            y_range=Y_RANGE,
            rotation=tuple(YAW_RANGE),
            rotation_axis="z",
            ensure_object_boundary_in_range=False,
            ensure_valid_placement=True,  # bars at least two bounding radii apart: fingers fit between
            reference_pos=self.table_offset,
            z_offset=0.002,
            rng=self.rng,
        )
        return bars, sampler

    @property
    def target_color(self) -> str:
        return self.color_names[self.variation]

    @property
    def target(self) -> BoxObject:
        return self.objects[self.variation]

    def instruction(self) -> str:
        return self.info.instruction_templates[0].format(color=self.target_color)

    # --- success -------------------------------------------------------------------------------------
    def _check_success(self) -> bool:
        right, left = (robot.gripper["right"] for robot in self.robots)  # robot 0 = right arm
        item = self.target
        height = self.body_pos(item.root_body)[2] - self.table_top_z
        return (
            self._check_grasp(gripper=left, object_geoms=item)
            and not self._check_grasp(gripper=right, object_geoms=item)
            and height >= SUCCESS_HEIGHT
        )

    # --- expert ---------------------------------------------------------------------------------------
    def _pinch_points(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(right-end point, left-end point, a gripper yaw pinching across the bar) from the true pose."""
        body = self.sim.model.body_name2id(self.target.root_body)
        mat = np.array(self.sim.data.body_xmat[body]).reshape(3, 3)
        axis = mat[:, 1] * np.sign(mat[1, 1] or 1.0)  # long axis, pointing to +y (toward the left arm)
        centre = self.body_pos(self.target.root_body)
        across = mat[:, 0]  # fingers close across the bar
        yaw = float(np.arctan2(-across[0], across[1]))
        return centre - GRASP_OFFSET * axis, centre + GRASP_OFFSET * axis, yaw

    def expert(self, env):
        up = np.array((0.0, 0.0, APPROACH_HEIGHT))
        near, _, yaw = self._pinch_points()
        # The +pi/2 branch (fingers along -x): its mirror puts joint 7 near its limit at the handover.
        q_pick = topdown_quat(_nearest_yaw(yaw, np.pi / 2))
        q_hand = topdown_quat(np.pi / 2)  # the bar then lies along y
        yield waypoint(
            arm_action(near + up, q_pick, 1.0), hold(env, "left"), "right", "right: above the item"
        )
        yield waypoint(arm_action(near, q_pick, 0.0), hold(env, "left"), "right", "right: descend and grasp")
        # Lift straight up first: a slanted path would sweep the bar's free end through bars lying beyond it.
        lift = arm_action(near + (0.0, 0.0, LIFT_HEIGHT), q_pick, 0.0)
        yield waypoint(lift, hold(env, "left"), "right", "right: lift the item")
        # The left arm moves only now: sent out during the lift it met the right arm over bars near y=0.
        right_hand = HANDOVER_POS - np.array((0.0, GRASP_OFFSET, 0.0))
        left_pre = HANDOVER_POS + np.array((0.0, GRASP_OFFSET, 0.0)) - LEFT_BACKOFF * LEFT_APPROACH
        yield waypoint(
            arm_action(right_hand, q_hand, 0.0),
            arm_action(left_pre, Q_LEFT, 1.0),
            "both",
            "right: to the handover point; left: near the far end",
        )
        _, far, _ = self._pinch_points()  # where the bar actually hangs
        yield waypoint(hold(env, "right"), arm_action(far, Q_LEFT, 0.0), "left", "left: reach in and grasp")
        yield waypoint(hold(env, "right", 1.0), hold(env, "left"), "right", "right: release")
        left_pos, _ = env.eef_pose("left")
        right_pos, _ = env.eef_pose("right")
        yield waypoint(
            arm_action(right_pos + (0.0, -0.05, RETREAT_HEIGHT), q_hand, 1.0),
            arm_action(left_pos + (0.0, 0.0, FINAL_LIFT), Q_LEFT, 0.0),
            "both",
            "right: retreat; left: lift the item",
        )


class HandoverItemEasy(HandoverItem):
    """One red bar; the right arm picks it and hands it to the left arm (roles as in `HandoverItem`)."""

    info = replace(
        HandoverItem.info,
        name="bimanual_handover_item_easy",
        description="pick the single bar and hand it to the left arm mid-air",
        variations=1,
    )
    color_names = ("red",)
