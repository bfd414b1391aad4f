"""The handover_item tasks: seeded resets, visible items, instructions, and an expert that succeeds."""

from __future__ import annotations

import numpy as np
import pytest

from mgpp.sim.env import BimanualEnv
from mgpp.sim.experts import run_expert
from mgpp.sim.tasks.handover_item import COLORS

TASKS = ("bimanual_handover_item_easy", "bimanual_handover_item")
EXPERT_SEEDS = (0, 1, 2)


@pytest.fixture(scope="module", params=TASKS)
def env(request):
    env = BimanualEnv(request.param, resolution=64, cameras=("front",), fast_render=False)
    yield env
    env.close()


def _poses(env: BimanualEnv) -> np.ndarray:
    task = env.env
    return np.array(
        [np.concatenate([task.body_pos(o.root_body), task.body_quat_xyzw(o.root_body)]) for o in task.objects]
    )


def test_reset_is_seeded(env):
    env.reset(11)
    a = _poses(env)
    env.reset(12)
    b = _poses(env)
    env.reset(11)
    np.testing.assert_allclose(_poses(env), a, atol=1e-9)
    assert np.abs(a - b).max() > 0.01


def test_items_visible_and_apart(env):
    for seed in (3, 4):
        env.reset(seed)
        seg = env.observe(["front"]).cameras["front"].seg
        for inst, name in env.instance_names.items():
            if inst >= 3:
                assert (seg == inst).sum() > 0, f"seed {seed}: {name} not visible in the front camera"
        xy = _poses(env)[:, :2]
        gaps = [np.linalg.norm(p - q) for i, p in enumerate(xy) for q in xy[i + 1 :]]
        assert min(gaps, default=1.0) > 0.14  # no two bars overlap


def test_instruction_matches_variation(env):
    n = env.info.variations
    assert n == (1 if env.task.endswith("_easy") else len(COLORS))
    assert env.info.instruction_templates[0] == "bring me the {color} item"
    assert (env.info.acting_arm, env.info.stabilizing_arm) == ("right", "left")
    for v in range(n):
        env.reset(5, variation=v)
        color = env.env.target_color
        assert env.instruction() == f"bring me the {color} item"
        assert env.env.target.name == f"{color}_item"
    assert len({env.env.color_names[v] for v in range(n)}) == n


@pytest.mark.parametrize("seed", EXPERT_SEEDS)
def test_expert_succeeds(env, seed):
    env.reset(seed)
    assert not env.success()  # the item lies on the table at reset
    run = run_expert(env)
    assert run.error is None, run.error
    assert run.success
    assert {wp.arm for wp in run.waypoints} == {"right", "left", "both"}
    # While the right gripper still holds the item the condition must not hold.
    release = next(i for i, wp in enumerate(run.waypoints) if wp.note == "right: release")
    assert not any(r.success for r in run.results[:release])
