"""The handover_item tasks: seeded resets, visible items, instructions, and an expert that succeeds."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mgpp.sim.env import BimanualEnv
from mgpp.sim.experts import arm_action, hold, run_expert
from mgpp.sim.tasks.handover_item import COLORS, SUCCESS_HEIGHT
from mgpp.sim.types import BimanualAction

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
def test_expert_succeeds(env, seed, opened, grasps):
    env.reset(seed)
    assert not env.success()  # the item lies on the table at reset
    item = env.env.target
    both_high = []  # both hands on the item, lifted: the right one must let go first

    def check():
        high = env.env.body_pos(item.root_body)[2] - env.env.table_top_z >= SUCCESS_HEIGHT
        if high and grasps(env, "left", item) and grasps(env, "right", item):
            both_high.append(env.success())

    run = run_expert(env, on_control_step=check)
    assert run.error is None, run.error
    assert run.success
    assert {wp.arm for wp in run.waypoints} == {"right", "left", "both"}
    # While the right gripper still holds the item the condition must not hold.
    release = next(i for i, wp in enumerate(run.waypoints) if wp.note == "right: release")
    assert not any(r.success for r in run.results[:release])
    assert both_high and not any(both_high)  # "the right hand lets go" matters
    if seed == EXPERT_SEEDS[0]:
        _take_away_each_part(env, opened, grasps)


def _take_away_each_part(env, opened, grasps) -> None:
    """From a handed-over item (left holds it ~25 cm up, right is empty), take away one part at a time."""
    item, done = env.env.target, env.sim_state()
    opened(env, "left")  # still up there, nobody holds it (the instant the hand opens)
    assert not grasps(env, "left", item) and not env.success()
    env.set_sim_state(done)
    pos, mat = env.eef_pose("left")  # held, but lowered below the success height
    height = env.env.body_pos(item.root_body)[2] - env.env.table_top_z
    low = arm_action(
        pos - (0.0, 0.0, height - SUCCESS_HEIGHT + 0.03), Rotation.from_matrix(mat).as_quat(), 0.0
    )
    assert env.step(BimanualAction({"right": hold(env, "right"), "left": low}), images=False).error is None
    assert grasps(env, "left", item) and not grasps(env, "right", item)
    assert env.env.body_pos(item.root_body)[2] - env.env.table_top_z < SUCCESS_HEIGHT
    assert not env.success()
