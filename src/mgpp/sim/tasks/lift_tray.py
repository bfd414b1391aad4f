"""bimanual_lift_tray (RLBench2): lift a two-handled tray, with an item on it, using both arms.

The tray is robosuite's PotWithHandlesObject made flat and wide: a shallow rimmed box whose two
handles stick out along the tray's local +y (left arm) and -y (right arm). A small block rests on it.
Success mirrors RLBench2: tray and item both above a height, and each gripper grasping its handle.
"""

from __future__ import annotations

import numpy as np
from robosuite.models.objects import BoxObject, PotWithHandlesObject
from robosuite.utils.transform_utils import axisangle2quat, convert_quat

from mgpp.sim.experts import arm_action, jitter, topdown_quat, waypoint
from mgpp.sim.scene import BimanualTaskEnv, TaskInfo
from mgpp.sim.types import ARMS

TRAY_HALF = (0.09, 0.11, 0.02)  # tray body half size (x, y, z): 18 x 22 cm, 4 cm tall rim
TRAY_WALL = 0.008  # rim and floor thickness
TRAY_DENSITY = 400  # kg/m^3: a ~0.3 kg tray, light enough for two Panda grippers
HANDLE_RADIUS = 0.01  # half thickness of the handle bars (2 cm square bars the fingers close on)
HANDLE_LENGTH = 0.07  # handle reach beyond the rim along y: the open inner finger then clears the rim by 2 cm
HANDLE_WIDTH = 0.08  # handle span along x
ITEM_HALF = (0.018, 0.018, 0.018)  # the block on the tray (3.6 cm cube)
ITEM_DENSITY = 500  # kg/m^3 (~0.02 kg)
TRAY_XY_RANGE = 0.03  # tray centre uniform within +- this of (TRAY_X, 0), metres
TRAY_X = 0.0  # nominal tray centre x: 0.56 m in front of the robot bases
TRAY_YAW_RANGE = np.radians(15)  # tray yaw uniform within +- this
ITEM_XY_RANGE = (0.05, 0.06)  # item centre within +- this of the tray centre (tray frame x, y)
LIFT_HEIGHT = 0.10  # success: tray bottom and item bottom this far above the table top
GRASP_DEPTH = 0.0  # grip site this far below the handle bar centre (fingertips ~1 cm lower)
PREGRASP_HEIGHT = 0.10  # approach this far above the grasp point
LIFT = 0.16  # lift both hands this far (margin over LIFT_HEIGHT for the tray sagging in the grip)
MAX_JITTER = 0.02  # --expert-jitter limit: the pregrasp moves in x, y and each grasp slides along its bar
# (8 cm long) by up to this, which keeps the fingers on the bar


class LiftTray(BimanualTaskEnv):
    info = TaskInfo(
        name="bimanual_lift_tray",
        instruction_templates=["lift the tray"],
        stabilizing_arm="left",
        acting_arm="right",
        description="grasp the tray by its two handles with both arms and lift it, with the item on it, level",
        notes=[
            "both arms do the same thing (symmetric task); left = stabilizing by convention, as RLBench2"
            " labels its symmetric tasks, right = acting",
            "the left arm takes the +y handle (handle0), the right arm the -y handle (handle1)",
        ],
    )

    max_expert_jitter = MAX_JITTER

    # --- model -------------------------------------------------------------------------------------
    def _make_objects(self):
        self.tray = PotWithHandlesObject(
            name="tray",
            body_half_size=TRAY_HALF,
            handle_radius=HANDLE_RADIUS,
            handle_length=HANDLE_LENGTH,
            handle_width=HANDLE_WIDTH,
            thickness=TRAY_WALL,
            density=TRAY_DENSITY,
            use_texture=False,
            rgba_body=(0.75, 0.55, 0.3, 1),
            rgba_handle_0=(0.2, 0.6, 0.2, 1),
            rgba_handle_1=(0.2, 0.3, 0.8, 1),
        )
        self.item = BoxObject(name="item", size=ITEM_HALF, density=ITEM_DENSITY, rgba=(0.85, 0.15, 0.15, 1))
        return [self.tray, self.item], None

    def _reset_internal(self):
        super()._reset_internal()
        if self.deterministic_reset:
            return
        rng = self.rng
        tray_xy = np.array((TRAY_X, 0.0)) + rng.uniform(-TRAY_XY_RANGE, TRAY_XY_RANGE, 2)
        yaw = rng.uniform(-TRAY_YAW_RANGE, TRAY_YAW_RANGE)
        quat = convert_quat(axisangle2quat(np.array((0.0, 0.0, yaw))), to="wxyz")
        tray_z = self.table_top_z + TRAY_HALF[2]
        self._set_free_pose(self.tray, (*tray_xy, tray_z), quat)
        local = rng.uniform(-1, 1, 2) * np.array(ITEM_XY_RANGE)
        c, s = np.cos(yaw), np.sin(yaw)
        item_xy = tray_xy + np.array((c * local[0] - s * local[1], s * local[0] + c * local[1]))
        item_z = self.table_top_z + TRAY_WALL + ITEM_HALF[2]
        self._set_free_pose(self.item, (*item_xy, item_z), quat)

    def _set_free_pose(self, obj, pos, quat_wxyz) -> None:
        self.sim.data.set_joint_qpos(obj.joints[0], np.concatenate([np.asarray(pos), quat_wxyz]))

    def task_objects(self) -> dict[str, list[str]]:
        return {"tray": [self.tray.root_body], "item": [self.item.root_body]}

    # --- success -----------------------------------------------------------------------------------
    def _check_success(self) -> bool:
        table = self.table_top_z
        tray_bottom = self.body_pos(self.tray.root_body)[2] - TRAY_HALF[2]
        item_bottom = self.body_pos(self.item.root_body)[2] - ITEM_HALF[2]
        lifted = tray_bottom > table + LIFT_HEIGHT and item_bottom > table + LIFT_HEIGHT
        if not lifted:
            return False
        right, left = (r.gripper for r in self.robots)
        return self._check_grasp(right, self.tray.handle1_geoms) and self._check_grasp(
            left, self.tray.handle0_geoms
        )

    # --- expert ------------------------------------------------------------------------------------
    def handle_poses(self) -> dict[str, tuple[np.ndarray, float]]:
        """Per arm: the world position of the centre of its handle bar, and the tray yaw."""
        pos = self.body_pos(self.tray.root_body)
        mat = self.sim.data.body_xmat[self.sim.model.body_name2id(self.tray.root_body)].reshape(3, 3)
        yaw = float(np.arctan2(mat[1, 0], mat[0, 0]))
        bar_y = TRAY_HALF[1] + HANDLE_LENGTH
        bar_z = TRAY_HALF[2] - HANDLE_RADIUS
        return {
            "left": (pos + mat @ np.array((0.0, bar_y, bar_z)), yaw),
            "right": (pos + mat @ np.array((0.0, -bar_y, bar_z)), yaw),
        }

    def expert(self, env):
        handles = self.handle_poses()
        # expert jitter (0 by default): each grasp slides along its bar (tray x), the pregrasp moves in x, y
        along = {
            arm: np.array((np.cos(yaw), np.sin(yaw), 0.0)) * jitter(env, 1)
            for arm, (_, yaw) in handles.items()
        }
        grasp = {arm: p - np.array((0, 0, GRASP_DEPTH)) + along[arm] for arm, (p, _) in handles.items()}
        quat = {arm: topdown_quat(yaw) for arm, (_, yaw) in handles.items()}
        up = np.array((0.0, 0.0, PREGRASP_HEIGHT))
        above = {arm: up + np.append(jitter(env, 2), 0.0) for arm in ARMS}

        def both(offset, grip, note, max_steps=None):
            acts = {arm: arm_action(grasp[arm] + offset[arm], quat[arm], grip) for arm in ARMS}
            return waypoint(acts["right"], acts["left"], "both", note, max_steps)

        yield both(above, 1.0, "above handles")
        yield both(dict.fromkeys(ARMS, np.zeros(3)), 0.0, "grasp handles")
        yield both(dict.fromkeys(ARMS, np.array((0.0, 0.0, LIFT))), 0.0, "lift tray")
