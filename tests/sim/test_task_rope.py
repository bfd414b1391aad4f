"""bimanual_straighten_rope: seeded curls, visible parts, success both ways, expert, same seed same demo."""

from __future__ import annotations

import numpy as np
import pytest

from mgpp.sim.env import BimanualEnv
from mgpp.sim.experts import run_expert
from mgpp.sim.rope import planar_qpos
from mgpp.sim.tasks.straighten_rope import ROPE, TARGET_HALF, TARGET_Y, TEMPLATES

TASK = "bimanual_straighten_rope"


@pytest.fixture(scope="module")
def env():
    env = BimanualEnv(TASK, resolution=64, cameras=["front", "overhead"], fast_render=False)
    yield env
    env.close()


def rope_state(env) -> np.ndarray:
    bodies = [ROPE.body(k) for k in range(ROPE.segments)] + ["success_head", "success_tail"]
    return np.concatenate([env.env.body_pos(b) for b in bodies])


def test_reset_is_deterministic_and_curls_vary(env):
    env.reset(3)
    first = rope_state(env)
    env.reset(4)
    other = rope_state(env)
    env.reset(3)
    np.testing.assert_allclose(rope_state(env), first, atol=1e-9)
    assert np.abs(other - first).max() > 0.01


def lay(env, qpos: np.ndarray) -> None:
    """Set the whole rope's pose (``planar_qpos``), the scene computed again; no time passes."""
    sim = env.env.sim
    sim.data.set_joint_qpos(ROPE.free_joint, qpos[:7])
    for k in range(1, ROPE.segments):
        sim.data.set_joint_qpos(ROPE.joint(k), qpos[7 + 4 * (k - 1) : 11 + 4 * (k - 1)])
    sim.forward()


def test_success_false_at_reset_and_true_for_a_rope_laid_straight_across_the_squares(env):
    for seed in range(6):
        env.reset(seed)
        assert not env.success(), f"seed {seed}: solved at reset"
    centres = env.env.target_centres()
    head = (*centres["head"], env.env.table_top_z + ROPE.radius)
    straight = planar_qpos(ROPE, head, np.full(ROPE.segments, -np.pi / 2))  # along -y: head to tail
    sim = env.env.sim
    lay(env, straight)
    tail_y = env.env.body_pos(ROPE.tail_block)[1]
    assert tail_y == pytest.approx(TARGET_Y - ROPE.length, abs=1e-6)  # inside the tail square
    assert env.success()
    shifted = straight.copy()
    shifted[1] += 0.12  # the same straight rope moved 12 cm along +y: the tail leaves its square
    sim.data.set_joint_qpos(ROPE.free_joint, shifted[:7])
    sim.forward()
    assert not env.success()
    # one end out of its square at a time: the straight rope turned about the other end until this one
    # leaves its square (by 1 cm)
    turn = np.arctan2(TARGET_HALF + 0.01, ROPE.length)
    tail_first = np.r_[centres["tail"], 0.0] - ROPE.length * np.array(
        (np.cos(-np.pi / 2 - turn), np.sin(-np.pi / 2 - turn), 0.0)
    )
    for start, heading, kept, moved in (
        (head, -np.pi / 2 + turn, "head", "tail"),
        ((*tail_first[:2], head[2]), -np.pi / 2 - turn, "tail", "head"),
    ):
        lay(env, planar_qpos(ROPE, start, np.full(ROPE.segments, heading)))
        ends = {"head": env.env.body_pos(ROPE.head_block), "tail": env.env.body_pos(ROPE.tail_block)}
        assert env.env._in_square(ends[kept], centres[kept]), kept
        assert not env.env._in_square(ends[moved], centres[moved]), moved
        assert not env.success(), moved
    # both ends in their squares but below the table top (fallen through it)
    lay(
        env,
        planar_qpos(ROPE, (*centres["head"], env.env.table_top_z - 0.05), np.full(ROPE.segments, -np.pi / 2)),
    )
    assert not env.success()


def test_instruction_is_rlbench2s_first_description(env):
    env.reset(0)
    assert env.instruction() == TEMPLATES[0] == "straighten rope"
    assert env.info.stabilizing_arm == "left" and env.info.acting_arm == "right"


@pytest.mark.parametrize("seed", [21])  # one seed here: bench/experts.py runs 50
def test_expert_straightens_the_rope_with_rlbench2s_arm_labels(env, seed):
    env.reset(seed, images=False)
    run = run_expert(env)
    assert run.error is None, run.error
    assert run.success
    arms = [wp.arm for wp in run.waypoints]
    assert arms[:3] == ["left"] * 3 and "right" in arms[3:]
