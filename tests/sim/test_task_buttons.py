"""bimanual_dual_push_buttons: reset, segmentation, instruction, expert, latched success."""

from __future__ import annotations

import numpy as np
import pytest

from mgpp.sim.env import BimanualEnv
from mgpp.sim.experts import run_expert
from mgpp.sim.tasks.dual_push_buttons import COLOURS, PAIRS, PRESS_FRACTION, TRAVEL

TASK = "bimanual_dual_push_buttons"


@pytest.fixture(scope="module")
def env():
    env = BimanualEnv(TASK, resolution=48, cameras=["front"], fast_render=False)
    yield env
    env.close()


def button_positions(env) -> np.ndarray:
    return np.stack([env.env.body_pos(b.root_body) for b in env.env.buttons.values()])


def test_buttons_are_fixed_mechanisms(env):
    for button in env.env.buttons.values():
        assert button.joints == [button.joint]  # only the cap's slide joint: the base has no free joint
        jid = env.env.sim.model.joint_name2id(button.joint)
        assert env.env.sim.model.jnt_type[jid] == 2  # mjJNT_SLIDE
        assert env.env.sim.model.jnt_stiffness[jid] > 0


def test_reset_is_deterministic(env):
    env.reset(11)
    first = button_positions(env)
    env.reset(12)
    other = button_positions(env)
    env.reset(11)
    again = button_positions(env)
    np.testing.assert_allclose(first, again)
    assert not np.allclose(first, other)
    assert np.all(np.diff(np.sort(first[:, 1])) > 0.13)  # buttons spread along y, one slot each


def test_segmentation_and_success_at_reset(env):
    for seed in (0, 1):
        obs = env.reset(seed)
        seg = obs.cameras["front"].seg
        for inst, name in env.instance_names.items():
            if inst >= 3:
                assert (seg == inst).sum() > 0, f"{name} not visible in the front camera (seed {seed})"
        assert not env.success()
        assert all(env.env.press_depth(c) < 1e-3 for c in COLOURS)  # caps rest at the top


def test_instruction_matches_variation(env):
    assert env.info.variations == len(PAIRS) == 3
    for v, (c0, c1) in enumerate(PAIRS):
        env.reset(0, variation=v)
        assert env.variation == v
        assert env.instruction() == f"push the {c0} and the {c1} buttons"
    seen = set()
    for seed in range(12):
        env.reset(seed)
        seen.add(env.variation)
    assert seen == {0, 1, 2}


@pytest.mark.parametrize("seed", [0, 7, 23])
def test_expert_succeeds_and_success_latches(env, seed):
    env.reset(seed)
    named = PAIRS[env.variation]
    run = run_expert(env)
    assert run.error is None, run.error
    assert run.success
    # The caps sprang back after the release, yet the buttons stay pressed (latched); the third is untouched.
    assert all(env.env.press_depth(c) < PRESS_FRACTION * TRAVEL for c in COLOURS)
    assert {c for c, p in env.env.pressed.items() if p} == set(named)
    env.reset(seed)
    assert not env.success()  # the latch is cleared on reset


def test_success_needs_both_named_buttons_and_a_press_past_the_threshold(env):
    """Caps set down by hand, nothing else moved: one named button, or a named one and the third, or a
    press short of PRESS_FRACTION, is no success; the two named ones are."""
    env.reset(2)
    first, second = PAIRS[env.variation]
    (third,) = set(COLOURS) - {first, second}
    sim = env.env.sim

    def press(colour: str, depth: float) -> None:
        sim.data.set_joint_qpos(env.env.buttons[colour].joint, -depth)
        sim.forward()

    press(first, 0.9 * PRESS_FRACTION * TRAVEL)  # not far enough
    assert not env.success() and not env.env.pressed[first]
    press(first, TRAVEL)
    assert not env.success()  # one of the two
    press(first, 0.0)  # released: it stays latched
    press(third, TRAVEL)
    assert not env.success()  # a named one and the wrong one
    press(second, TRAVEL)
    assert env.success()
