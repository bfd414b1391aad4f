"""`FastControl` steps the simulation exactly as robosuite's `env.step` does: same torques, same states."""

import numpy as np
import pytest

from mgpp.sim.control import FastControl, unsupported
from mgpp.sim.env import BimanualEnv
from mgpp.sim.experts import run_expert

# a grasp with both arms, a latch read in `_post_action` (buttons), a cable plugin (rope), robosuite's own task
TASKS = [
    "bimanual_lift_tray",
    "bimanual_dual_push_buttons",
    "bimanual_straighten_rope",
    "robosuite_two_arm_handover",
]


def _expert_states(task: str, fast: bool, seed: int, waypoints: int) -> tuple[np.ndarray, np.ndarray, bool]:
    """Every control step's full simulator state and actuator controls over the expert's first waypoints."""
    env = BimanualEnv(task, cameras=[], fast_control=fast)
    try:
        env.reset(seed, images=False)
        states, ctrls = [], []

        def on_step() -> None:
            states.append(env.sim_state())
            ctrls.append(np.array(env.env.sim.data.ctrl))

        run = run_expert(env, on_step, max_waypoints=waypoints)
        return np.array(states), np.array(ctrls), run.error is None and run.success
    finally:
        env.close()


@pytest.mark.parametrize("task", TASKS)
def test_expert_trajectory_equals_robosuite_step(task):
    """Bit for bit: the same states and controls at every control step (tolerance 0)."""
    slow_states, slow_ctrl, _ = _expert_states(task, False, seed=3, waypoints=4)
    fast_states, fast_ctrl, _ = _expert_states(task, True, seed=3, waypoints=4)
    assert len(slow_states) > 20, f"{task}: the expert barely moved ({len(slow_states)} control steps)"
    assert slow_states.shape == fast_states.shape
    assert np.array_equal(slow_ctrl, fast_ctrl), (
        f"{task}: controls differ by {np.abs(slow_ctrl - fast_ctrl).max()}"
    )
    assert np.array_equal(slow_states, fast_states), f"{task}: states differ"


def test_discretized_replay_equals_robosuite_step(tiny_dataset):
    """One seed's discretized replay (`mgpp replay --discretize`): the same trajectory and outcome on both."""
    from mgpp.data.dataset import entry_path, load_manifest
    from mgpp.data.episode import read_episode
    from mgpp.data.replayed import replay_actions, run_replay
    from mgpp.geometry.voxel import CPU_VOXEL_SIZE, SCENE_BOUNDS

    rec = read_episode(
        entry_path(tiny_dataset, load_manifest(tiny_dataset)["episodes"][0]), load_images=False
    )
    actions = replay_actions(rec, True, CPU_VOXEL_SIZE, SCENE_BOUNDS)
    runs = {}
    for fast in (False, True):
        env = BimanualEnv(rec.task, cameras=[], fast_control=fast)
        try:
            env.reset(rec.seed, variation=rec.variation, images=False)
            states = []
            run = run_replay(env, actions, lambda env=env, states=states: states.append(env.sim_state()))
            runs[fast] = (np.array(states), run.success, run.reached_steps)
        finally:
            env.close()
    (slow, slow_ok, slow_steps), (fast, fast_ok, fast_steps) = runs[False], runs[True]
    assert slow_ok and fast_ok, "the discretized replay of a lift_tray demo succeeds"
    assert slow_steps == fast_steps
    assert np.array_equal(slow, fast)


def test_gripper_ramp_and_controllers_rebuilt_on_reset():
    """The gripper's command ramps (robosuite's stateful current action) and a reset's new controllers are
    the ones driven: two episodes in one env, the second equal to a fresh robosuite env's."""
    env = BimanualEnv("bimanual_lift_tray", cameras=[])
    ref = BimanualEnv("bimanual_lift_tray", cameras=[], fast_control=False)
    try:
        env.reset(1, images=False)
        run_expert(env, max_waypoints=3)  # closes grippers: the ramp state moves
        for e in (env, ref):
            e.reset(2, images=False)
        a = [env.sim_state()]
        b = [ref.sim_state()]
        run_expert(env, lambda: a.append(env.sim_state()), max_waypoints=4)
        run_expert(ref, lambda: b.append(ref.sim_state()), max_waypoints=4)
        assert np.array_equal(np.array(a), np.array(b))
    finally:
        env.close()
        ref.close()


def test_unsupported_controller_is_named():
    """A controller the fast path does not reproduce is refused by name, never approximated."""
    env = BimanualEnv("bimanual_lift_tray", cameras=[], fast_control=False)
    try:
        assert unsupported(env.env) is None
        env.env.robots[1].part_controllers["right"].input_type = "delta"
        assert "input_type='delta'" in unsupported(env.env)
        with pytest.raises(ValueError, match="robot 1's OSC has input_type='delta'"):
            FastControl(env.env)
    finally:
        env.close()
