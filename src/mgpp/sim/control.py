"""One 20 Hz control step of a robosuite two-arm env, without robosuite's per-substep Python.

robosuite's `env.step` runs its physics at 500 Hz: for each of a control step's 25 substeps it calls
every robot's composite controller (name lookups, an action-limit check that rebuilds the limits, a
fresh Jacobian array per query) and refreshes every observable, and at the end builds an observation
dict nobody here reads. Profiled on lift_tray, that Python is ~85% of a control step while MuJoCo's own
step is ~13% (docs/performance.md).

`FastControl.step(action)` computes the same control: robosuite's Operational Space Controller law
(the executor's absolute world-frame OSC_POSE goals, fixed impedance, no interpolation) and its gripper
controller, with ids and index arrays resolved once and robosuite's own compiled helpers
(`opspace_matrices`, `nullspace_torques`, `orientation_error`). It keeps what the tasks read after a
control step (robosuite's `_post_action`: reward and the tasks' latches) and skips the observables.
The trajectory equals robosuite's to the bit (tests/sim/test_control.py: the experts of four tasks
that between them grasp, latch, pull a cable and run robosuite's own task, and a discretized replay),
so demos, replays and evaluations do not change; `BimanualEnv(fast_control=False)` keeps robosuite's
path.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numba
import numpy as np
from robosuite.utils.control_utils import nullspace_torques, opspace_matrices, orientation_error
from scipy.spatial.transform import Rotation


@dataclass
class _Arm:
    """One robot's arm and gripper as the fast path drives them (indices into MjModel/MjData)."""

    robot: object  # robosuite's robot: a reset builds its controllers anew, so they are read per step
    site: int  # the controlled end-effector site
    base_site: int  # the arm's "<prefix>right_center" site (its velocity is the frame's)
    base_moves: bool  # False when that site is welded to the world: its velocity is exactly zero
    grip_act: np.ndarray  # [2] int actuator ids of the gripper
    grip_lo: np.ndarray
    grip_hi: np.ndarray
    action: slice  # this robot's slice of the env action: [pos 3, rotvec 3, gripper 1]


def unsupported(env) -> str | None:
    """Why `FastControl` cannot reproduce this env's controllers exactly, or None when it can."""
    if not getattr(env, "lite_physics", False):
        return "robosuite's lite_physics is off (its controllers call sim.forward per substep)"
    for k, robot in enumerate(env.robots):
        parts = set(robot.part_controllers)
        if parts != {"right", "right_gripper"}:
            return f"robot {k} has controller parts {sorted(parts)}, not one arm and its gripper"
        osc = robot.part_controllers["right"]
        if type(osc).__name__ != "OperationalSpaceController":
            return f"robot {k}'s arm controller is {type(osc).__name__}, not OSC"
        checks = {
            "input_type": (osc.input_type, "absolute"),
            "input_ref_frame": (osc.input_ref_frame, "world"),
            "impedance_mode": (osc.impedance_mode, "fixed"),
            "use_ori": (osc.use_ori, True),
            "uncoupling": (osc.uncoupling, True),
            "interpolator_pos": (osc.interpolator_pos, None),
            "interpolator_ori": (osc.interpolator_ori, None),
            "num_ref_sites": (osc.num_ref_sites, 1),
            "position_limits": (osc.position_limits, None),
        }
        for name, (have, want) in checks.items():
            if have != want:
                return f"robot {k}'s OSC has {name}={have!r}; the fast path handles {want!r}"
        grip = robot.part_controllers["right_gripper"]
        if grip.interpolator is not None or not grip.use_action_scaling:
            return f"robot {k}'s gripper controller interpolates or does not scale its action"
    return None


class FastControl:
    """Steps a robosuite two-arm env (built with `scene.controller_config`) one control step at a time."""

    def __init__(self, env):
        reason = unsupported(env)
        if reason is not None:
            raise ValueError(f"fast control: {reason}")
        self.env = env
        self.model, self.data = env.sim.model._model, env.sim.data._data
        self.substeps = int(env.control_timestep / env.model_timestep)  # robosuite's own rounding
        nv, n = self.model.nv, len(env.robots)
        self._mass = np.ndarray(shape=(nv, nv), dtype=np.float64, order="C")
        self._jacp, self._jacr = np.zeros((n, 3, nv)), np.zeros((n, 3, nv))
        self._base_jacp, self._base_jacr = np.zeros((n, 3, nv)), np.zeros((n, 3, nv))  # zero: fixed bases
        self.arms: list[_Arm] = []
        start, ctrlrange = 0, self.model.actuator_ctrlrange
        qpos, qvel, arm_act = [], [], []
        for robot in env.robots:
            osc = robot.part_controllers["right"]
            act = robot._ref_actuators_indexes_dict
            base = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, f"{osc.naming_prefix}right_center")
            grip_act = np.array(act["right_gripper"])
            self.arms.append(
                _Arm(
                    robot=robot,
                    site=mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, osc.ref_name),
                    base_site=base,
                    base_moves=int(self.model.body_weldid[self.model.site_bodyid[base]]) != 0,
                    grip_act=grip_act,
                    grip_lo=ctrlrange[grip_act, 0].copy(),
                    grip_hi=ctrlrange[grip_act, 1].copy(),
                    action=slice(start, start + robot.action_dim),
                )
            )
            qpos.append(osc.qpos_index)
            qvel.append(osc.qvel_index)
            arm_act.append(act["right"])
            start += robot.action_dim
        self.action_dim = start
        # per arm, stacked [n, ...] for the one compiled call per substep (`_osc_arms`)
        self._sites = np.array([arm.site for arm in self.arms])
        self._qpos, self._qvel, self._arm_act = np.array(qpos), np.array(qvel), np.array(arm_act)  # [n, 7]
        self._lo, self._hi = ctrlrange[self._arm_act, 0].copy(), ctrlrange[self._arm_act, 1].copy()
        # this control step's goals and gains, read from robosuite's controllers by `_set_goals`
        self._goal_pos, self._goal_ori = np.zeros((n, 3)), np.zeros((n, 3, 3))
        self._kp, self._kd = np.zeros((n, 6)), np.zeros((n, 6))
        self._initial = np.zeros(self._qvel.shape)  # the nullspace's joint targets
        self._skip = np.zeros(n, bool)  # arms whose substep robosuite's own controller computed
        self._osc: list = []

    def step(self, action: np.ndarray) -> None:
        """What `env.step(action)` does to the simulation, without the observation it returns."""
        env, m, d = self.env, self.model, self.data
        if len(action) != self.action_dim:
            raise ValueError(f"fast control: action has {len(action)} entries, expected {self.action_dim}")
        env.timestep += 1
        self._set_goals(action)
        for substep in range(self.substeps):
            mujoco.mj_step1(m, d)
            self._arm_torques(first=substep == 0)
            mujoco.mj_step2(m, d)
        env.cur_time += env.control_timestep
        env._post_action(action)

    def _set_goals(self, action: np.ndarray) -> None:
        """The policy step: OSC goals as robosuite's absolute world-frame `set_goal`, the gripper's command
        through robosuite's own gripper model and controller (it holds state: a ramped current action)."""
        d = self.data
        self._osc = []
        for i, arm in enumerate(self.arms):
            a = np.asarray(action[arm.action])
            osc, grip = arm.robot.part_controllers["right"], arm.robot.part_controllers["right_gripper"]
            osc.goal_pos = a[0:3]
            osc.goal_ori = Rotation.from_rotvec(a[3:6]).as_matrix()
            grip.set_goal(arm.robot.gripper["right"].format_action(a[6:7]))
            # the gripper's command is constant until the next policy step (no interpolator)
            d.ctrl[arm.grip_act] = np.clip(grip.run_controller(), arm.grip_lo, arm.grip_hi)
            self._goal_pos[i], self._goal_ori[i] = osc.goal_pos, osc.goal_ori
            self._kp[i], self._kd[i], self._initial[i] = osc.kp, osc.kd, osc.initial_joint
            self._osc.append(osc)

    def _arm_torques(self, first: bool) -> None:
        """robosuite's `OperationalSpaceController.run_controller` (lite_physics: no forward) per arm.

        robosuite refreshes a controller's state only when its `new_update` flag is set, and a reset
        clears it: the first substep after a reset runs on the state cached at the reset (the fingers
        since moved to their initial opening). There robosuite's own `run_controller` runs, as it
        would; it sets the flag, and so every later substep reads the state fresh, as here."""
        m, d = self.model, self.data
        mujoco.mj_fullM(m, self._mass, d.qM)
        for i, (arm, osc) in enumerate(zip(self.arms, self._osc, strict=True)):
            self._skip[i] = first and not osc.new_update
            if self._skip[i]:
                d.ctrl[self._arm_act[i]] = np.clip(osc.run_controller(), self._lo[i], self._hi[i])
                continue
            mujoco.mj_jacSite(m, d, self._jacp[i], self._jacr[i], arm.site)
            if arm.base_moves:
                mujoco.mj_jacSite(m, d, self._base_jacp[i], self._base_jacr[i], arm.base_site)
        _osc_arms(
            self._jacp, self._jacr, self._base_jacp, self._base_jacr, d.qvel, d.qpos, d.qfrc_bias, self._mass,
            d.site_xpos, d.site_xmat, self._sites, self._qpos, self._qvel, self._goal_pos, self._goal_ori,
            self._kp, self._kd, self._initial, self._lo, self._hi, self._arm_act, self._skip, d.ctrl,
        )  # fmt: skip


@numba.njit(cache=True)
def _osc_arms(
    jacp, jacr, base_jacp, base_jacr, qvel, qpos, qfrc_bias, mass_full, site_xpos, site_xmat, sites,
    qpos_index, qvel_index, goal_pos, goal_ori, kp, kd, initial_joint, lo, hi, arm_act, skip, ctrl,
):  # fmt: skip
    """`_osc_law` for every arm not in ``skip``, written into ``ctrl`` at the arm's actuators."""
    for i in range(sites.shape[0]):
        if skip[i]:
            continue
        torques = _osc_law(
            jacp[i], jacr[i], base_jacp[i], base_jacr[i], qvel, qpos, qfrc_bias, mass_full,
            site_xpos[sites[i]], site_xmat[sites[i]], qpos_index[i], qvel_index[i], goal_pos[i],
            goal_ori[i], kp[i], kd[i], initial_joint[i], lo[i], hi[i],
        )  # fmt: skip
        for j in range(arm_act.shape[1]):
            ctrl[arm_act[i, j]] = torques[j]


@numba.njit(cache=True)
def _osc_law(
    jacp, jacr, base_jacp, base_jacr, qvel, qpos, qfrc_bias, mass_full,
    site_xpos, site_xmat, qpos_index, qvel_index, goal_pos, goal_ori, kp, kd, initial_joint, lo, hi,
):  # fmt: skip
    """robosuite's OSC torques for one arm (`OperationalSpaceController.run_controller`, uncoupled), clipped
    to the actuators' range. Jacobians [3, nv] of the controlled site and of the arm's base site (zeros
    for a base welded to the world); the arrays robosuite's compiled helpers get are laid out as
    robosuite lays them out (Jacobians C-ordered, the mass matrix as its fancy indexing leaves it,
    F-ordered), since numba compiles per layout and the results must be robosuite's to the bit."""
    n = qvel_index.shape[0]
    j_pos, j_ori = np.empty((3, n)), np.empty((3, n))
    mass_c = np.empty((n, n))
    joint_pos, joint_vel, bias = np.empty(n), np.empty(n), np.empty(n)
    for c in range(n):
        j_pos[:, c] = jacp[:, qvel_index[c]]
        j_ori[:, c] = jacr[:, qvel_index[c]]
        joint_pos[c], joint_vel[c], bias[c] = (
            qpos[qpos_index[c]],
            qvel[qvel_index[c]],
            qfrc_bias[qvel_index[c]],
        )
        for r in range(n):
            mass_c[r, c] = mass_full[qvel_index[r], qvel_index[c]]
    mass = np.asfortranarray(mass_c)
    j_full = np.empty((6, n))
    j_full[:3], j_full[3:] = j_pos, j_ori
    ref_ori = np.ascontiguousarray(site_xmat.reshape((3, 3)))
    vel_pos_error = -(np.dot(jacp, qvel) - np.dot(base_jacp, qvel))
    vel_ori_error = -(np.dot(jacr, qvel) - np.dot(base_jacr, qvel))
    force = (goal_pos - site_xpos) * kp[0:3] + vel_pos_error * kd[0:3]
    torque = orientation_error(goal_ori, ref_ori) * kp[3:6] + vel_ori_error * kd[3:6]
    _, lambda_pos, lambda_ori, nullspace = opspace_matrices(mass, j_full, j_pos, j_ori)
    wrench = np.concatenate((np.dot(lambda_pos, force), np.dot(lambda_ori, torque)))
    torques = np.dot(j_full.T, wrench) + bias
    torques += nullspace_torques(mass, nullspace, initial_joint, joint_pos, joint_vel)
    return np.minimum(np.maximum(torques, lo), hi)
