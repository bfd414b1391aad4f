"""The keyframe executor, our stand-in for RLBench2's motion planner.

Both arms move to their targets at once along straight Cartesian lines (position lerp, orientation
slerp) sent as absolute world-frame OSC_POSE goals, then settle, then the grippers actuate. Every phase
has a step budget, so a target that cannot be reached ends in an error result, never a hang.

Not a collision-aware planner: ``ignore_collisions`` is carried as a learning target (PerAct2 predicts
it) but the path is the same straight line either way.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from mgpp.sim.types import ARMS, BimanualAction

# Reachable end-effector workspace (world frame, metres): the table top is z=0.8, robots at x=-0.56.
WORKSPACE_BOUNDS = (-0.40, -0.65, 0.805, 0.45, 0.65, 1.45)  # xmin, ymin, zmin, xmax, ymax, zmax


@dataclass
class ExecutorConfig:
    lin_step: float = 0.012  # metres per control step along the line (0.24 m/s at 20 Hz)
    ang_step: float = 4.0  # degrees per control step
    max_move_steps: int = 120  # longest interpolated move (6 s)
    settle_steps: int = 40  # extra steps allowed to converge at the target
    settle_pos_tol: float = 0.004  # metres: converged when both arms are this close ...
    settle_rot_tol: float = 2.0  # degrees: ... and this aligned ...
    settle_vel_tol: float = 0.05  # rad/s: ... and all arm joints this slow
    gripper_steps: int = 12  # control steps to let a gripper open or close
    reach_pos_tol: float = 0.02  # metres: a move ending farther than this is "unreachable"
    reach_rot_tol: float = 10.0  # degrees


@dataclass
class MoveReport:
    pos_error: dict[str, float]
    rot_error: dict[str, float]
    control_steps: int
    error: str | None = None


def _fmt(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:.3f}" for x in v) + ")"


def check_action(action: BimanualAction, bounds=WORKSPACE_BOUNDS) -> str | None:
    """Return a one-line reason why the action cannot be executed, or None."""
    lo, hi = np.array(bounds[:3]), np.array(bounds[3:])
    for arm in ARMS:
        if arm not in action.arms:
            return f"action has no target for the {arm} arm"
        a = action.arms[arm]
        pos, quat = np.asarray(a.pos, float), np.asarray(a.quat, float)
        if pos.shape != (3,) or quat.shape != (4,):
            return f"{arm} arm target has shapes pos {pos.shape}, quat {quat.shape}; expected (3,) and (4,)"
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(quat))) or not np.isfinite(a.gripper_open):
            return f"{arm} arm target is not finite: pos {_fmt(pos)} quat {_fmt(quat)}"
        if np.linalg.norm(quat) < 1e-6:
            return f"{arm} arm target quaternion is zero"
        if np.any(pos < lo) or np.any(pos > hi):
            return f"{arm} arm target {_fmt(pos)} is outside the workspace bounds {_fmt(lo)}..{_fmt(hi)}"
    return None


class KeyframeExecutor:
    """Drives a robosuite two-arm env (absolute OSC_POSE controllers) through keyframe actions.

    `arm_pose(arm) -> (pos [3], rot [3,3])` reads the controlled end-effector frame; `on_step()` is
    called after every control step (the collector records the dense trajectory there);
    `control_step(command)` advances the simulation one control step (default: robosuite's `env.step`;
    `BimanualEnv` passes `control.FastControl.step`, the same physics without robosuite's overhead).
    """

    def __init__(
        self,
        env,
        arm_pose: Callable,
        config: ExecutorConfig | None = None,
        control_step: Callable[[np.ndarray], object] | None = None,
    ):
        self.env = env
        self.arm_pose = arm_pose
        self.control_step = control_step or env.step
        self.cfg = config or ExecutorConfig()
        self.gripper_open = {arm: 1.0 for arm in ARMS}

    def reset(self) -> None:
        self.gripper_open = {arm: 1.0 for arm in ARMS}

    def _command(self, targets: dict[str, tuple[np.ndarray, Rotation]]) -> np.ndarray:
        parts = []
        for arm in ARMS:  # robot 0 = right, robot 1 = left; each robot: [pos 3, rotvec 3, gripper 1]
            pos, rot = targets[arm]
            grip = -1.0 if self.gripper_open[arm] >= 0.5 else 1.0  # robosuite: -1 opens, +1 closes
            parts.append(np.concatenate([pos, rot.as_rotvec(), [grip]]))
        return np.concatenate(parts)

    def _errors(self, goal: dict[str, tuple[np.ndarray, Rotation]]) -> tuple[dict, dict]:
        pos_err, rot_err = {}, {}
        for arm in ARMS:
            pos, mat = self.arm_pose(arm)
            pos_err[arm] = float(np.linalg.norm(pos - goal[arm][0]))
            rot_err[arm] = float(np.degrees((Rotation.from_matrix(mat) * goal[arm][1].inv()).magnitude()))
        return pos_err, rot_err

    def _joint_speed(self) -> float:
        return max(float(np.abs(r._joint_velocities).max()) for r in self.env.robots)

    def _sim_broken(self) -> bool:
        return not np.all(np.isfinite(self.env.sim.data.qpos))

    def move(
        self, action: BimanualAction, on_step: Callable[[], None] | None = None, max_steps=None
    ) -> MoveReport:
        cfg, steps = self.cfg, 0
        start = {arm: self.arm_pose(arm) for arm in ARMS}
        goal = {
            arm: (np.asarray(action.arms[arm].pos, float), Rotation.from_quat(action.arms[arm].quat))
            for arm in ARMS
        }
        n = 1
        slerps = {}
        for arm in ARMS:
            p0, m0 = start[arm]
            r0 = Rotation.from_matrix(m0)
            dist = np.linalg.norm(goal[arm][0] - p0)
            ang = np.degrees((goal[arm][1] * r0.inv()).magnitude())
            n = max(n, int(np.ceil(dist / cfg.lin_step)), int(np.ceil(ang / cfg.ang_step)))
            slerps[arm] = Slerp([0.0, 1.0], Rotation.concatenate([r0, goal[arm][1]]))
        n = min(n, max_steps or cfg.max_move_steps)

        def tick(targets):
            nonlocal steps
            self.control_step(self._command(targets))
            steps += 1
            if on_step is not None:
                on_step()

        for k in range(1, n + 1):
            s = k / n
            tick({arm: (start[arm][0] + s * (goal[arm][0] - start[arm][0]), slerps[arm](s)) for arm in ARMS})
            if self._sim_broken():
                return MoveReport({}, {}, steps, error="simulation became unstable (non-finite state)")
        for _ in range(cfg.settle_steps):
            pos_err, rot_err = self._errors(goal)
            done = max(pos_err.values()) < cfg.settle_pos_tol and max(rot_err.values()) < cfg.settle_rot_tol
            if done and self._joint_speed() < cfg.settle_vel_tol:
                break
            tick(goal)
        changed = [arm for arm in ARMS if action.arms[arm].gripper_open != self.gripper_open[arm]]
        if changed:
            for arm in changed:
                self.gripper_open[arm] = 1.0 if action.arms[arm].gripper_open >= 0.5 else 0.0
            for _ in range(cfg.gripper_steps):
                tick(goal)
        if self._sim_broken():
            return MoveReport({}, {}, steps, error="simulation became unstable (non-finite state)")
        pos_err, rot_err = self._errors(goal)
        report = MoveReport(pos_err, rot_err, steps)
        bad = [
            f"{arm} arm stopped {pos_err[arm] * 100:.1f} cm / {rot_err[arm]:.0f} deg from its target"
            for arm in ARMS
            if pos_err[arm] > cfg.reach_pos_tol or rot_err[arm] > cfg.reach_rot_tol
        ]
        if bad:
            report.error = "unreachable: " + "; ".join(bad)
        return report
