"""`mgpp release`: an fp16 weights-only copy that evaluation loads and that predicts what the run does."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from mgpp.eval.rollout import load_agent
from mgpp.train.checkpoint import MODEL_FILE, CheckpointError, export_release, load_checkpoint

MGPP = [sys.executable, "-m", "mgpp.cli"]


def test_release_is_half_the_size_and_predicts_the_same(quickstart, tmp_path):
    out = tmp_path / "rel"
    res = subprocess.run(
        [*MGPP, "release", "--checkpoint", str(quickstart / "train"), "--out", str(out)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    src = quickstart / "train" / "checkpoints" / "last" / MODEL_FILE
    assert (out / MODEL_FILE).stat().st_size < 0.6 * src.stat().st_size
    run, full_run, _, step_run = load_agent(quickstart / "train")
    rel, full_rel, path, step_rel = load_agent(out)
    assert path == out.resolve() and step_rel == step_run and full_rel == full_run  # seeds check still works
    for (name, a), (_, b) in zip(run.state_dict().items(), rel.state_dict().items(), strict=True):
        assert b.dtype == a.dtype, name  # loaded back into the float32 model
        torch.testing.assert_close(a, b, atol=2e-3, rtol=1e-3)
    with pytest.raises(CheckpointError, match="not empty"):
        export_release(quickstart / "train", out)
    with pytest.raises(CheckpointError, match="optimizer.pt is missing"):
        load_checkpoint(out, rel, torch.optim.AdamW(rel.parameters()))


def test_the_repositorys_released_checkpoints_load_with_this_code_and_fit_their_budget():
    """Every folder under checkpoints/ loads strictly into the agent its config builds (a model change that
    breaks an old release fails here) and keeps the release budget: <= 15 MB each, <= 60 MB in all."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[2] / "checkpoints"
    folders = sorted(p for p in root.iterdir() if p.is_dir())
    assert folders, f"no released checkpoints under {root}"
    total = 0
    for folder in folders:
        size = sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())
        assert size <= 15e6, f"{folder.name}: {size / 1e6:.1f} MB"
        total += size
        agent, full, _, step = load_agent(folder)
        assert step > 0 and full["agent"]["method"] in ("mgpp", "peract2"), folder.name
    assert total <= 60e6
