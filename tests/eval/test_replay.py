"""`mgpp replay`: every task's expert keyframes, discretized as a policy's would be, solve its own seed."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mgpp.data.collect import CollectConfig, collect, record_episode
from mgpp.data.dataset import load_manifest
from mgpp.data.episode import read_episode
from mgpp.data.replayed import replay_actions
from mgpp.data.samples import action_keyframes
from mgpp.eval.replay import ReplayConfig, replay, replay_episode
from mgpp.geometry.voxel import SCENE_BOUNDS
from mgpp.sim.env import BimanualEnv
from mgpp.sim.executor import WORKSPACE_BOUNDS
from mgpp.sim.tasks import task_names

MGPP = [sys.executable, "-m", "mgpp.cli"]


@pytest.fixture(scope="module")
def one_demo_per_task(tmp_path_factory) -> dict[str, str]:
    root = tmp_path_factory.mktemp("replay")
    out = {}
    for task in task_names():
        d = root / task
        collect(CollectConfig(task, 1, d, resolution=16, cameras=("front",), progress=False))
        out[task] = str(d)
    return out


@pytest.mark.slow
def test_discretized_replay_solves_every_task(one_demo_per_task, tmp_path):
    info = replay(ReplayConfig(list(one_demo_per_task.values()), str(tmp_path), discretize=True), False)
    assert set(info["per_task"]) == set(task_names())
    for task, agg in info["per_task"].items():
        assert agg["pc_success"] == 100.0, (task, agg["failures"])
        # a 50^3 bin centre is at most half a voxel diagonal (1.9 cm) from the stored target, plus the
        # workspace clip (<= 2 cm, only below the workspace floor)
        assert 0 < agg["max_target_shift_cm"] < 4.0
    saved = json.loads((tmp_path / "replay_info.json").read_text())
    assert saved["overall"]["pc_success"] == 100.0 and saved["config"]["discretize"]


def test_replayed_targets_are_executable_bin_centres(one_demo_per_task):
    d = Path(one_demo_per_task["bimanual_lift_tray"])
    rec = read_episode(d / load_manifest(d)["episodes"][0]["file"], load_images=False)
    raw = replay_actions(rec, False, 50, SCENE_BOUNDS)
    disc = replay_actions(rec, True, 50, SCENE_BOUNDS)
    assert len(raw) == len(disc) == len(action_keyframes(rec)) < len(rec.keyframes)  # merged steps
    lo, hi = np.array(WORKSPACE_BOUNDS[:3]), np.array(WORKSPACE_BOUNDS[3:])
    for a, b in zip(raw, disc, strict=True):
        for arm in ("right", "left"):
            p = b.arms[arm].pos
            assert (p >= lo - 1e-9).all() and (p <= hi + 1e-9).all()
            assert np.linalg.norm(p - a.arms[arm].pos) < 0.04
            assert b.arms[arm].gripper_open == a.arms[arm].gripper_open


def test_replay_cli_prints_per_task_success(one_demo_per_task, tmp_path):
    d = one_demo_per_task["bimanual_push_box"]
    res = subprocess.run(
        [*MGPP, "replay", "--data", d, "--out", str(tmp_path), "--no-progress"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    assert "bimanual_push_box: 100.0% (1/1)" in res.stdout
    assert (tmp_path / "replay_info.json").exists()


@pytest.mark.slow
@pytest.mark.parametrize(
    "task, seed",  # seeds whose discretized replay failed before each expert kept a voxel of margin
    [
        ("bimanual_put_bottle_in_fridge", 8),  # the handle slipped out of the pinch on the last arc move
        ("bimanual_take_tray_out_of_oven", 1),  # the tab's pinch 9 mm shallower slipped on the pull
        ("bimanual_pick_laptop", 1),  # the press 5 mm shallower tipped the laptop less, the pinch missed
        ("bimanual_sweep_to_dustpan", 4),  # the dragged broom tilted and left the dirt at the mouth
    ],
)
def test_discretized_replay_keeps_a_voxel_of_margin(task, seed):
    env = BimanualEnv(task, resolution=16, cameras=["front"])
    try:
        rec, error = record_episode(env, seed)
        assert rec.success, error
        ep = replay_episode(env, rec, ReplayConfig([], "unused", discretize=True))
        assert ep.success, ep.failure
    finally:
        env.close()
