"""What every task added for the paper's table shares: every named part on camera (same seed -> same demo is
tests/data/test_collect.py::test_same_seed_same_demo)."""

from __future__ import annotations

import pytest

from mgpp.sim.env import BimanualEnv

PARTS = {  # task -> the instance names its labels need (RLBench2's task_relevant_objects, or ours)
    "bimanual_straighten_rope": {"rope", "head", "tail", "success_head", "success_tail"},
    "bimanual_sweep_to_dustpan": {"dustpan", "broom", *(f"dirt{i}" for i in range(5))},
    "bimanual_pick_laptop": {"laptop_base", "laptop_lid", "laptop_stand"},
    "bimanual_put_bottle_in_fridge": {"bottle", "fridge_base", "fridge_lid"},
    "bimanual_take_tray_out_of_oven": {"tray", "oven_base", "oven_door"},
}


@pytest.mark.parametrize("task", sorted(PARTS))
def test_every_named_part_is_visible_at_reset(task):
    # 128 px, the collection default: a 7 mm dirt particle is under a pixel at 64
    env = BimanualEnv(task, resolution=128)
    try:
        assert set(env.instance_names.values()) - {"background", "left_arm", "right_arm"} == PARTS[task]
        for seed in (0, 1):
            obs = env.reset(seed)
            for inst, name in env.instance_names.items():
                if inst >= 3:
                    seen = sum(int((frame.seg == inst).sum()) for frame in obs.cameras.values())
                    assert seen > 0, f"{task} seed {seed}: {name} in no camera"
    finally:
        env.close()
