"""Open-loop diagnostics: an oracle policy scores perfectly, a one-voxel shift is caught, and the CLI
writes its JSON with render metrics for a Gaussian method."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from mgpp.eval.open_loop import format_open_loop, open_loop
from mgpp.eval.rollout import load_agent
from mgpp.models.language import LanguageEncoder
from mgpp.models.policy_output import PolicyOutput
from mgpp.train.validation import ASSIGNMENTS, assignment

MGPP = [sys.executable, "-m", "mgpp.cli"]


def _oracle(agent, shift: int = 0, arms: tuple[int, int] = (0, 1)):
    """Replace the policy by one whose logits peak at the batch's own targets (x index moved by shift);
    arm a goes to the target of arm arms[a]."""
    S = agent.cfg.inputs.voxel_size
    R = agent.cfg.policy.rotation_bins

    def act(v, batch):
        t = batch["target"]
        B = t["trans_index"].shape[0]
        trans = torch.zeros(B, 2, S, S, S)
        for b in range(B):
            for a in range(2):
                x, y, z = t["trans_index"][b, arms[a]].tolist()
                trans[b, a, min(x + shift, S - 1), y, z] = 1.0
        rot = torch.nn.functional.one_hot(t["rot_bins"], R).float()
        grip = torch.nn.functional.one_hot(t["gripper_open"], 2).float()
        coll = torch.nn.functional.one_hot(t["ignore_collisions"], 2).float()
        return PolicyOutput(trans, rot, grip, coll)

    agent.act = act
    return agent


@pytest.fixture(scope="module")
def trained(quickstart):
    agent, _, _, _ = load_agent(quickstart / "train")
    return agent, LanguageEncoder.from_config(agent.cfg.language, "cpu")


def test_oracle_policy_is_exact_and_a_one_voxel_shift_is_not(quickstart, trained):
    agent, language = trained
    data = [quickstart / "demos"]
    perfect = open_loop(_oracle(agent), language, data, render_cameras=())
    m = perfect["all"]
    assert perfect["samples"] == perfect["of_samples"] > 0
    assert m["exact_voxel"] == 1.0 and m["within_1_voxel"] == 1.0
    assert m["gripper_acc"] == 1.0 and m["collision_acc"] == 1.0
    # bin centres: at most half a voxel diagonal off (plus the workspace clip near the table)
    lo, hi = torch.tensor(agent.cfg.inputs.bounds[:3]), torch.tensor(agent.cfg.inputs.bounds[3:])
    half_diag_cm = 100 * float(((hi - lo) / agent.cfg.inputs.voxel_size).norm()) / 2
    assert m["trans_err_cm_median"] <= half_diag_cm + 1.0
    assert m["rot_err_deg_median"] <= 5.0  # within one 5-degree bin per axis
    shifted = open_loop(_oracle(agent, shift=1), language, data, render_cameras=())["all"]
    assert shifted["exact_voxel"] < 0.2 and shifted["within_1_voxel"] == 1.0
    assert shifted["trans_err_cm_median"] > m["trans_err_cm_median"]
    assert "per keyframe" in format_open_loop(perfect)
    by = perfect["by_start"]  # every episode's first frame is one sample; executor starts include it
    episodes = len(json.loads((data[0] / "manifest.json").read_text())["episodes"])
    assert by["first_frame"]["samples"] == episodes
    assert by["executor_starts"]["samples"] + by["in_between"]["samples"] == perfect["samples"]
    assert by["executor_starts"]["samples"] > episodes and by["in_between"]["samples"] > 0
    assert all(m["both_within_1_voxel"] == 1.0 for m in by.values())
    far = open_loop(_oracle(agent, shift=3), language, data, render_cameras=())["by_start"]
    assert all(m["both_within_1_voxel"] == 0.0 for m in far.values()), far
    assert "first frame 100% of" in format_open_loop(perfect)
    n = perfect["assignment"]["samples"]
    assert n == perfect["samples"] and perfect["assignment"]["both_right"] == n  # lift_tray: handles apart
    for arms, kind in (((1, 0), "swapped"), ((0, 0), "shared"), ((1, 1), "shared")):
        a = open_loop(_oracle(agent, arms=arms), language, data, render_cameras=())["assignment"]
        assert a[kind] == n and sum(a[k] for k in ASSIGNMENTS) == n, (arms, a)
    assert "swapped 0" in format_open_loop(perfect)


def test_assignment_one_right_neither_and_too_close() -> None:
    true = np.array([[0.0, -0.2, 1.0], [0.0, 0.2, 1.0]])
    assert assignment(true + 0.01, true) == "both_right"  # 1.7 cm off each
    assert assignment(np.array([true[0], [0.3, 0.0, 1.0]]), true) == "one_right"
    assert assignment(np.array([true[1], [0.3, 0.0, 1.0]]), true) == "one_other"
    assert assignment(true + 0.1, true) == "neither"
    assert assignment(true, np.array([[0.0, 0.0, 1.0], [0.0, 0.05, 1.0]])) is None  # 5 cm apart: ambiguous


def test_diagnose_cli_writes_policy_and_render_metrics(quickstart, tmp_path):
    out = tmp_path / "diag.json"
    res = subprocess.run(
        [*MGPP, "diagnose", "--checkpoint", str(quickstart / "train"), "--data", str(quickstart / "demos"),
         "--out", str(out), "--max-samples", "4", "--no-progress"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    d = json.loads(out.read_text())
    assert d["samples"] <= 4 and d["method"] == "mgpp" and d["step"] == 3
    assert set(d["arms"]) == {"right", "left"}
    for cam in ("front", "overhead"):
        r = d["render"][cam]
        assert 0 < r["current_psnr"] < 60 and r["copy_psnr"] > 0
        assert "follower_psnr" in r and "leader_psnr" in r
    assert "render front:" in res.stdout
