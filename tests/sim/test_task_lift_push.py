"""bimanual_lift_tray and bimanual_push_box: seeded resets, visible objects, instruction, expert, success."""

from __future__ import annotations

import numpy as np
import pytest

from mgpp.sim.env import BimanualEnv
from mgpp.sim.experts import run_expert

INSTRUCTIONS = {
    "bimanual_lift_tray": "lift the tray",
    "bimanual_push_box": "push the box to the red target area",
}
EXPERT_SEEDS = (0, 17, 33)  # fixed seeds the expert must solve


@pytest.fixture(scope="module", params=sorted(INSTRUCTIONS))
def env(request):
    # 64 px: the 3.6 cm item on the tray spans ~2 px in the front camera (at 32 px it can vanish).
    env = BimanualEnv(request.param, resolution=64, cameras=["front"], fast_render=False)
    yield env
    env.close()


def object_poses(env: BimanualEnv) -> np.ndarray:
    bodies = [b for names in env.env.task_objects().values() for b in names]
    return np.concatenate([np.r_[env.env.body_pos(b), env.env.body_quat_xyzw(b)] for b in bodies])


def test_reset_is_deterministic_per_seed(env):
    env.reset(11)
    first = object_poses(env)
    env.reset(12)
    other = object_poses(env)
    env.reset(11)
    np.testing.assert_allclose(object_poses(env), first, atol=1e-9)
    assert np.abs(other - first).max() > 1e-3


def test_objects_visible_in_front_camera(env):
    for seed in (0, 5):
        seg = env.reset(seed).cameras["front"].seg
        for inst, name in env.instance_names.items():
            if inst >= 3:
                assert (seg == inst).sum() > 0, f"{env.task} seed {seed}: {name} not in the front camera"


def test_instruction_matches_variation(env):
    env.reset(0)
    assert env.variation == 0
    assert env.instruction() == INSTRUCTIONS[env.task] == env.info.instruction_templates[env.variation]


def test_expert_succeeds_and_success_is_false_at_reset(env):
    for seed in EXPERT_SEEDS:
        env.reset(seed)
        assert not env.success(), f"{env.task} seed {seed}: success at reset"
        run = run_expert(env)
        assert run.error is None, run.error
        assert run.success, f"{env.task} seed {seed}: expert failed"
