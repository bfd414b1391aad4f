"""A tiny trained run shared by the evaluation tests: `mgpp quickstart` at the smallest size."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

MGPP = [sys.executable, "-m", "mgpp.cli"]
TASK = "bimanual_lift_tray"


@pytest.fixture(scope="session")
def quickstart(tmp_path_factory) -> Path:
    """`mgpp quickstart` at the tiniest size: 1 demo (and its executor replay), 3 training steps, 1 evaluation
    episode, 32 px, with the sharp pixel-aligned Gaussians."""
    out = tmp_path_factory.mktemp("qs") / "run"
    res = subprocess.run(
        [*MGPP, "quickstart", "--task", TASK, "--demos", "1", "--steps", "3", "--episodes", "1",
         "--resolution", "32", "--workers", "1", "--replayed", "--sharp-gaussians", "--out", str(out)],
        capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    assert f"report: {out / 'report.md'}" in res.stdout
    return out
