"""bimanual_straighten_rope (RLBench2): pull a curled rope straight, its two ends into two target squares.

The rope is MuJoCo's cable (`mgpp.sim.rope`): 17 capsule segments, 34 cm, with a 4 cm block at each end
(RLBench2's rope has a 'head' and a 'tail' shape at its ends). Its bending modulus is low, so it keeps
the curl it is laid in, as a real rope does, instead of springing back to straight. The two target
squares are visual only (RLBench2's proximity sensors 'success_head' and 'success_tail').

Roles as RLBench2 labels the waypoints: its first three waypoints are the left arm's (it takes the head
to its square), the rest the right arm's (it takes the tail and pulls the rope straight).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np

from mgpp.sim.experts import arm_action, hold, topdown_quat, waypoint
from mgpp.sim.mjcf import marker_square
from mgpp.sim.rope import RopeSpec, add_rope_model_elements, build_rope, chain_points, planar_qpos
from mgpp.sim.scene import BimanualTaskEnv, TaskInfo

ROPE = RopeSpec(
    name="rope",
    segments=17,  # 17 x 2 cm = 34 cm between the end blocks' centres
    bend=3e4,  # Pa: holds its curl on the table (3e6 springs back straight within 2 s)
    twist=1e5,
    end_half=0.02,  # 4 cm end blocks: see GRIP_LIFT
)
TEMPLATES = [  # RLBench2's six descriptions, in its order (the first is the instruction)
    "straighten rope",
    "pull the rope straight",
    "grasping each end of the rope in turn, leave the rope straight on the table",
    "pull each end of the rope until is is straight",
    "tighten the rope",
    "pull the rope tight",
]
TARGET_Y = 0.16  # the head square is centred at y = +this (left arm's side), the tail's at -this
TARGET_HALF = 0.05  # half side of each square: an end is in when its block centre is within it
TARGET_X_RANGE = (-0.04, 0.04)  # both squares' centre x, drawn once per episode
TARGET_RGBA = {"head": "0.2 0.7 0.3 1", "tail": "0.85 0.2 0.2 1"}
ROPE_X_RANGE = (-0.06, 0.04)  # the curled rope's centroid, table frame
ROPE_Y_RANGE = (-0.03, 0.03)
CURL_TURN = {"U": (0.75 * np.pi, 1.15 * np.pi), "S": (0.45 * np.pi, 0.75 * np.pi)}  # total turn per bend
MIN_END_SPLIT = 0.04  # the head starts at least this much further +y than the tail (no crossed arms)
SELF_CLEARANCE = 0.03  # joints >= 3 apart along the rope keep at least this distance (no overlap)
MAX_SHAPE_DRAWS = 200
GRIP_LIFT = 0.008  # grip site this far above a block's centre: 28 mm over the table, on a 50^3 voxel
# centre (28.3 mm), so a policy's bin-centre decode grasps where the expert did. Grasped lower (at a
# 3 cm block's centre) the block wedged between the fingertips and left with the opening hand; higher on
# a 3 cm block the pads missed it: hence 4 cm blocks.
APPROACH = 0.09  # approach this far above the grip point
CARRY_LIFT = 0.02  # carry an end this far off the table
HEAD_GOAL_Y = 0.16  # where the left arm puts the head: its square's centre line
SLACK = 0.03  # the tail goes to head - (rope length - this): straight, short of taut (a taut
# rope stops the arm short of its target and snaps back on release)
RETREAT = 0.10  # both grippers rise this far after letting go


def _nearest_yaw(yaw: float, ref: float = 0.0) -> float:
    """`yaw` mod pi (the gripper is symmetric) closest to `ref`."""
    return ref + (yaw - ref + np.pi / 2) % np.pi - np.pi / 2


class StraightenRope(BimanualTaskEnv):
    info = TaskInfo(
        name="bimanual_straighten_rope",
        instruction_templates=TEMPLATES,
        stabilizing_arm="left",
        acting_arm="right",
        description="a curled rope: take its head to the green square and pull its tail to the red one",
        notes=[
            "left arm = stabilizing: it takes the rope's head to its square and holds it there;"
            " right arm = acting: it takes the tail and pulls the rope straight (RLBench2's waypoint labels)",
            "rope: MuJoCo's cable plugin, 17 segments, 34 cm, 4 cm end blocks; curled in a U or an S",
            "success (RLBench2): the head block's centre inside the head square and the tail's inside the"
            " tail square; a rope off the table fails",
        ],
    )

    # --- model -------------------------------------------------------------------------------------
    def _make_objects(self):
        return [], None

    def _extra_worldbody(self, worldbody: ET.Element) -> None:
        worldbody.append(build_rope(ROPE, (0.0, 0.0, self.table_top_z + ROPE.radius)))
        for end in ("head", "tail"):
            marker_square(worldbody, f"success_{end}", TARGET_HALF, TARGET_RGBA[end], self.table_top_z)

    def _edit_model_root(self, root: ET.Element) -> None:
        add_rope_model_elements(root, ROPE)

    def task_objects(self) -> dict[str, list[str]]:
        return {
            "rope": [ROPE.root_body],
            "head": [ROPE.head_block],
            "tail": [ROPE.tail_block],
            "success_head": ["success_head"],
            "success_tail": ["success_tail"],
        }

    # --- reset -------------------------------------------------------------------------------------
    def target_centres(self) -> dict[str, np.ndarray]:
        return {end: self.body_pos(f"success_{end}")[:2] for end in ("head", "tail")}

    def curl_headings(self, rng: np.random.Generator) -> np.ndarray:
        """Segment headings of a random U or S curl (turn spread evenly over each bend)."""
        n = ROPE.segments
        shape = "U" if rng.random() < 0.5 else "S"
        if shape == "U":
            turns = np.full(n - 1, rng.uniform(*CURL_TURN["U"]) / (n - 1)) * rng.choice((-1, 1))
        else:
            half = (n - 1) // 2
            first = rng.uniform(*CURL_TURN["S"]) / half
            second = rng.uniform(*CURL_TURN["S"]) / (n - 1 - half)
            turns = np.r_[np.full(half, first), np.full(n - 1 - half, -second)] * rng.choice((-1, 1))
        return rng.uniform(-np.pi, np.pi) + np.r_[0.0, np.cumsum(turns)]

    def _draw_rope_shape(self, targets: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(head xy, headings): a curl that does not overlap itself, ends outside the squares, head on +y."""
        gap = np.abs(np.arange(ROPE.segments + 1)[:, None] - np.arange(ROPE.segments + 1)[None])
        for _ in range(MAX_SHAPE_DRAWS):
            headings = self.curl_headings(self.rng)
            points = chain_points(ROPE, (0.0, 0.0), headings)
            centre = np.array((self.rng.uniform(*ROPE_X_RANGE), self.rng.uniform(*ROPE_Y_RANGE)))
            points += centre - points.mean(axis=0)
            dist = np.linalg.norm(points[:, None] - points[None], axis=-1)
            head, tail = points[0], points[-1]
            ok = (
                dist[gap >= 3].min() >= SELF_CLEARANCE
                and head[1] - tail[1] >= MIN_END_SPLIT
                and not self._in_square(head, targets["head"])
                and not self._in_square(tail, targets["tail"])
            )
            if ok:
                return head, headings
        raise RuntimeError(f"no valid rope curl in {MAX_SHAPE_DRAWS} draws")

    def _reset_internal(self):
        super()._reset_internal()
        if self.deterministic_reset:
            return
        x = self.rng.uniform(*TARGET_X_RANGE)
        targets = {"head": np.array((x, TARGET_Y)), "tail": np.array((x, -TARGET_Y))}
        for end, xy in targets.items():
            self.sim.data.set_joint_qpos(f"success_{end}_joint", np.r_[xy, self.table_top_z, 1.0, 0, 0, 0])
        head, headings = self._draw_rope_shape(targets)
        qpos = planar_qpos(ROPE, (*head, self.table_top_z + ROPE.radius), headings)
        self.sim.data.set_joint_qpos(ROPE.free_joint, qpos[:7])
        for k in range(1, ROPE.segments):
            self.sim.data.set_joint_qpos(ROPE.joint(k), qpos[7 + 4 * (k - 1) : 11 + 4 * (k - 1)])
        self.sim.forward()

    # --- success -----------------------------------------------------------------------------------
    @staticmethod
    def _in_square(xy, centre) -> bool:
        return bool(np.all(np.abs(np.asarray(xy)[:2] - centre) <= TARGET_HALF))

    def _check_success(self) -> bool:
        targets = self.target_centres()
        ends = {"head": self.body_pos(ROPE.head_block), "tail": self.body_pos(ROPE.tail_block)}
        on_table = all(p[2] > self.table_top_z for p in ends.values())  # NaN or fallen: not a success
        return on_table and all(self._in_square(ends[e], targets[e]) for e in ends)

    # --- expert ------------------------------------------------------------------------------------
    def end_grasp(self, end: str) -> tuple[np.ndarray, np.ndarray]:
        """Grip point above an end block and a top-down gripper pinching across the rope there."""
        body = ROPE.head_block if end == "head" else ROPE.tail_block
        mat = self.sim.data.body_xmat[self.sim.model.body_name2id(body)].reshape(3, 3)
        yaw = _nearest_yaw(float(np.arctan2(mat[1, 0], mat[0, 0])))  # fingers across the rope's axis
        return self.body_pos(body) + (0.0, 0.0, GRIP_LIFT), topdown_quat(yaw)

    def expert(self, env):
        up = np.array((0.0, 0.0, APPROACH))
        carry = np.array((0.0, 0.0, CARRY_LIFT))
        targets = self.target_centres()
        pos, quat = self.end_grasp("head")
        yield waypoint(hold(env, "right"), arm_action(pos + up, quat, 1.0), "left", "left: above the head")
        yield waypoint(hold(env, "right"), arm_action(pos, quat, 0.0), "left", "left: grasp the head")
        head_goal = np.array((targets["head"][0], HEAD_GOAL_Y, pos[2])) + carry
        left = arm_action(head_goal, quat, 0.0)
        yield waypoint(hold(env, "right"), left, "left", "left: head to its square")
        pos, quat = self.end_grasp("tail")
        yield waypoint(arm_action(pos + up, quat, 1.0), left, "right", "right: above the tail")
        yield waypoint(arm_action(pos, quat, 0.0), left, "right", "right: grasp the tail")
        tail_goal = head_goal - (0.0, ROPE.length - SLACK, 0.0)
        yield waypoint(arm_action(tail_goal, quat, 0.0), left, "right", "right: pull the rope straight")
        yield waypoint(hold(env, "right", 1.0), hold(env, "left", 1.0), "both", "both: let go")
        right_pos, _ = env.eef_pose("right")
        left_pos, _ = env.eef_pose("left")
        yield waypoint(
            arm_action(right_pos + (0, 0, RETREAT), quat, 1.0),
            arm_action(left_pos + (0, 0, RETREAT), left.quat, 1.0),
            "both",
            "both: retreat",
        )
