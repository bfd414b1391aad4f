"""robosuite's own two-arm tasks, unchanged (their reward and `_check_success`), with our camera rig.

They are the check on our pipeline: tasks written by someone else. Only the robot layout is fixed to
"parallel" (RLBench2's side-by-side arms; TwoArmHandover's own parallel layout puts them at y=-/+0.6),
the controllers to absolute OSC_POSE and the model seed (scene.MODEL_SEED). The experts read true poses.
"""

from __future__ import annotations

import numpy as np
from robosuite.environments.manipulation.two_arm_handover import TwoArmHandover
from robosuite.environments.manipulation.two_arm_lift import TwoArmLift

from mgpp.sim.experts import arm_action, gripper_quat, hold, topdown_quat, waypoint
from mgpp.sim.scene import CameraRigMixin, TaskInfo

# --- TwoArmLift expert -------------------------------------------------------------------------------
LIFT_PREGRASP_DZ = 0.08  # metres above a handle bar before descending onto it
LIFT_GRASP_DZ = -0.004  # grip site slightly below the bar centre: the pads then cover the whole bar
LIFT_RAISE_DZ = 0.15  # lift height; success needs the pot bottom 0.10 above the table

# --- TwoArmHandover expert: robot 0 (right, y=-0.6) picks the hammer, robot 1 (left, y=+0.6) takes it ----
HAND_HEAD_INSET = 0.022  # grasp this far from the head along the handle: finger bodies (1.4 cm) clear it
HAND_END_INSET = 0.022  # ... and this far from the free end: the pads (1.6 cm wide) stay on the handle
HAND_PREGRASP_DZ = 0.08  # metres above the handle before descending
HAND_GRASP_DZ = -0.008  # grip site below the handle axis: the pads cover its whole height
HAND_LIFT_DZ = 0.10  # straight up before turning, so the hammer clears the table
HAND_POINT = np.array((-0.12, 0.0, 1.0))  # the two grasps straddle this point, handle along y
HAND_MIN_GAP = 0.08  # grasp spacing below which two top-down hands (6.5 cm thick) would touch ...
HAND_TILT = np.radians(35)  # ... so the left then leans its hand away from the right's by this much
HAND_RETREAT_DZ = 0.10  # right moves up this far after letting go
RIGHT_YAW_HANDOVER = np.pi / 2  # right wrist yaw at the handover; -pi/2 is past its joint limits there


class RobosuiteTwoArmLift(CameraRigMixin, TwoArmLift):
    info = TaskInfo(
        name="robosuite_two_arm_lift",
        instruction_templates=["lift the pot by its handles"],
        stabilizing_arm="left",
        acting_arm="right",
        description="robosuite TwoArmLift: lift the pot by both handles until its bottom is 10 cm above the table",
        source="robosuite",
        notes=[
            "roles are symmetric: each arm grasps the handle bar on its side (robot 0 = right takes handle0, "
            "robot 1 = left handle1) and both lift together; 'left' leads only by convention",
            "success is robosuite's: pot bottom > table + 0.10 m (its 30 deg tilt limit is reward shaping only)",
        ],
    )

    def task_objects(self) -> dict[str, list[str]]:
        return {"pot": [self.pot.root_body]}

    def expert(self, env):
        """Both arms grasp their handle bar from above (fingers across the bar), then lift together."""
        handles = {"right": self._handle0_xpos, "left": self._handle1_xpos}  # handle0 faces robot 0
        centre = self.sim.data.site_xpos[self.pot_center_id]
        targets, quats = {}, {}
        for arm, site in handles.items():
            radial = np.array(site[:2]) - centre[:2]
            yaw = np.arctan2(radial[0], -radial[1])  # topdown_quat(yaw) closes along (-sin, cos) = radial
            yaw = (yaw + np.pi / 2) % np.pi - np.pi / 2  # fingers are symmetric: keep the wrist near 0
            targets[arm], quats[arm] = np.array(site), topdown_quat(yaw)

        def both(dz, grip, note):
            acts = {a: arm_action(targets[a] + (0, 0, dz), quats[a], grip) for a in ("right", "left")}
            return waypoint(acts["right"], acts["left"], "both", note)

        yield both(LIFT_PREGRASP_DZ, 1.0, "above the handles")
        yield both(LIFT_GRASP_DZ, 0.0, "grasp the handles")
        yield both(LIFT_RAISE_DZ, 0.0, "lift the pot")


class RobosuiteTwoArmHandover(CameraRigMixin, TwoArmHandover):
    info = TaskInfo(
        name="robosuite_two_arm_handover",
        instruction_templates=["hand the hammer over to the other arm"],
        stabilizing_arm="left",
        acting_arm="right",
        description="robosuite TwoArmHandover: one arm picks the hammer, the other takes it by the handle",
        source="robosuite",
        notes=[
            "the right arm (robot 0) gives: in robosuite's parallel layout (robots at y=-/+0.6, a 0.3 m wide "
            "table at y=-0.45) only it reaches the hammer; it picks and presents the handle at y=0",
            "the left arm (robot 1) receives: success needs it holding the handle, the right touching no part "
            "of the hammer, and the hammer 0.10 m above the table",
        ],
    )

    def task_objects(self) -> dict[str, list[str]]:
        return {"hammer": [self.hammer.root_body]}

    def _handle_axis(self) -> np.ndarray:
        """Unit vector along the handle, pointing to the head (the handle geom's local +z)."""
        return np.array(self.sim.data.geom_xmat[self.hammer_handle_geom_id]).reshape(3, 3)[:, 2]

    def expert(self, env):
        """Right picks the handle and carries it, turned along y, to HAND_POINT; the left grasps the other
        end of the handle from above, the right lets go and backs off."""
        length = self.hammer.handle_length
        axis = self._handle_axis()
        psi = np.arctan2(axis[1], axis[0])  # head direction on the table
        # head to -y or +y at the handover, whichever needs the smaller turn (|turn| <= 90 deg)
        head_dir = -np.pi / 2 if np.sin(psi) < 0 else np.pi / 2
        turn = _wrap(head_dir - psi)
        # along-axis grasp offsets (from the handle centre, + towards the head): right on its own (-y) side
        near_head, near_end = length / 2 - HAND_HEAD_INSET, -length / 2 + HAND_END_INSET
        s_right, s_left = (near_head, near_end) if head_dir < 0 else (near_end, near_head)
        pick = np.array(self._handle_xpos) + axis * s_right + (0, 0, HAND_GRASP_DZ)
        pick_q = topdown_quat(RIGHT_YAW_HANDOVER - turn)  # fingers across the handle, turning to yaw 90
        carry_q = topdown_quat(RIGHT_YAW_HANDOVER)

        gap = abs(s_right - s_left)
        a_f = np.array((0.0, np.sin(head_dir), 0.0))  # handle axis at the handover
        right_at = HAND_POINT + a_f * (s_right - s_left) / 2
        tilt = HAND_TILT if gap < HAND_MIN_GAP else 0.0
        approach = np.array((0.0, -np.sin(tilt), -np.cos(tilt)))  # the left's hand leans towards +y
        left_q = gripper_quat(approach, (1.0, 0.0, 0.0))  # fingers along +x: the left's yaw -90, its mirror
        left_plan = right_at + (0, gap, 0)  # the left's grasp on the +y side

        left_idle = hold(env, "left")
        up = np.array((0, 0, HAND_PREGRASP_DZ))
        yield waypoint(arm_action(pick + up, pick_q, 1.0), left_idle, "right", "above handle")
        yield waypoint(arm_action(pick, pick_q, 0.0), left_idle, "right", "grasp handle")
        lifted = arm_action(pick + (0, 0, HAND_LIFT_DZ), pick_q, 0.0)
        yield waypoint(lifted, left_idle, "right", "lift hammer")
        # both meet: the right presents the handle, the left waits above its end (planned from HAND_POINT)
        r_hold = arm_action(right_at, carry_q, 0.0)
        left_pre = arm_action(left_plan - approach * HAND_PREGRASP_DZ, left_q, 1.0)
        yield waypoint(r_hold, left_pre, "both", "present handle")
        # re-read the handle: it may have slid or sagged in the right's grip
        axis = self._handle_axis()
        grasp = np.array(self._handle_xpos) + axis * s_left + (0, 0, HAND_GRASP_DZ)
        yield waypoint(r_hold, arm_action(grasp, left_q, 0.0), "left", "grasp handle")
        l_hold = arm_action(grasp, left_q, 0.0)
        yield waypoint(arm_action(right_at, carry_q, 1.0), l_hold, "right", "release")
        retreat = arm_action(right_at + (0, 0, HAND_RETREAT_DZ), carry_q, 1.0)
        yield waypoint(retreat, l_hold, "right", "back off")


def _wrap(angle: float) -> float:
    """Angle in [-pi, pi)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


__all__ = ["RobosuiteTwoArmLift", "RobosuiteTwoArmHandover"]
