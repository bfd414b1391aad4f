"""`mgpp view` end to end: served on localhost, loaded in headless Chromium, checked from the screenshot;
and its one-line refusals of bad input.

The screenshot test starts `mgpp view` on the tiny dataset and an untrained tiny checkpoint, on a port the
test holds (so the viewer must say so and take the next free one), and takes pictures of the page until
both arms' target discs are drawn where the opening view puts them. Its heatmaps start hidden: an
untrained agent's are flat, so every voxel passes the threshold and the lattice would stand in front of
the discs. The picture is kept at
``<pytest tmp>/.../viewer.png`` and, when MGPP_ARTIFACTS names a folder, copied there (CI's artifact).
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from headless_chromium import chromium, screenshot

from mgpp.cli import main
from mgpp.geometry.voxel import CPU_VOXEL_SIZE, SCENE_BOUNDS
from mgpp.sim.types import ARMS
from mgpp.view.content import ARM_COLOURS, project_to_view
from mgpp.view.source import episode_source

SIZE = (1280, 800)
RADIUS = 14  # pixels around a target's projection searched for its disc (the disc is ~15 px across)


def _arm_pixels(picture: np.ndarray, arm: str) -> np.ndarray:
    """[H, W] bool: pixels of the arm's marker hue (magenta right, cyan left), also under a faint veil."""
    r, g, b = (picture[..., k].astype(int) for k in range(3))
    if ARM_COLOURS[arm] == (255, 0, 200):
        return (r >= 150) & (b >= 110) & (g <= 110) & (r - g >= 90) & (b - g >= 60)
    assert ARM_COLOURS[arm] == (0, 215, 255), "the hue tests below are for these colours"
    return (b >= 150) & (g >= 120) & (r <= 110) & (b - r >= 90) & (g - r >= 60)


def _near(mask: np.ndarray, xy: np.ndarray) -> int:
    x, y = int(round(xy[0])), int(round(xy[1]))
    return int(mask[max(0, y - RADIUS) : y + RADIUS + 1, max(0, x - RADIUS) : x + RADIUS + 1].sum())


def _markers_drawn(picture: np.ndarray, targets: np.ndarray) -> bool:
    px = project_to_view(targets, *SIZE)
    return all(_near(_arm_pixels(picture, arm), px[j]) >= 10 for j, arm in enumerate(ARMS))


def _read_until_address(proc: subprocess.Popen, timeout: float) -> list[str]:
    """stdout lines up to the one with the page's address (the viewer prints it once the page is ready)."""
    lines, deadline = [], time.time() + timeout
    while time.time() < deadline:
        line = proc.stdout.readline()
        if not line:
            if proc.poll() is not None:
                pytest.fail(f"mgpp view exited with {proc.returncode}: {proc.stderr.read()[-3000:]}")
            time.sleep(0.1)
            continue
        lines.append(line.rstrip("\n"))
        if line.startswith("mgpp view: http://"):
            return lines
    pytest.fail(f"mgpp view printed no address within {timeout:.0f} s: {lines}")


@pytest.mark.slow
def test_the_page_draws_the_scene_and_both_arms_targets_where_they_are(
    tmp_path, tiny_dataset, tiny_checkpoint
):
    if chromium() is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed: .ci/run installs Debian's chromium for this test")
        pytest.skip("chromium is not installed (apt-get install chromium)")
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    taken = busy.getsockname()[1]
    proc = subprocess.Popen(
        [sys.executable, "-m", "mgpp.cli", "view", "--data", str(tiny_dataset), "--checkpoint", str(tiny_checkpoint),
         "--port", str(taken), "--hide", "heat", "--no-progress"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        lines = _read_until_address(proc, timeout=300)
        assert f"mgpp view: port {taken} is in use; serving on port " in "\n".join(lines)
        url = lines[-1].split()[2]
        assert url.startswith("http://localhost:") and not url.endswith(f":{taken}")
        targets = episode_source(tiny_dataset, 0, CPU_VOXEL_SIZE, SCENE_BOUNDS).steps[0].target["pos"]
        shot = tmp_path / "viewer.png"
        picture = screenshot(url, shot, ready=lambda p: _markers_drawn(p, targets), size=SIZE, timeout=150)
        if os.environ.get("MGPP_ARTIFACTS"):
            artifacts = Path(os.environ["MGPP_ARTIFACTS"])
            artifacts.mkdir(parents=True, exist_ok=True)
            shutil.copy(shot, artifacts / "viewer.png")
        canvas = picture[:, : SIZE[0] * 2 // 3]  # left of the GUI panel
        background = np.median(picture[-20:, SIZE[0] // 2 - 100 : SIZE[0] // 2 + 100].reshape(-1, 3), axis=0)
        drawn = (np.abs(canvas.astype(int) - background).max(-1) > 30).mean()
        assert drawn > 0.05, f"only {100 * drawn:.1f}% of the canvas differs from the background: blank"
        assert len(np.unique(canvas.reshape(-1, 3), axis=0)) > 500, "too few colours: no point cloud drawn"
        px = project_to_view(targets, *SIZE)
        for j, arm in enumerate(ARMS):
            found = _near(_arm_pixels(picture, arm), px[j])
            assert found >= 10, (
                f"{arm} target's disc not drawn at {px[j].round()} ({found} pixels of its colour)"
            )
    finally:
        busy.close()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, proc.stderr.read()[-2000:]


def _refused(capsys, *argv: str) -> str:
    assert main(["view", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith("mgpp view: error: ") and "Traceback" not in "\n".join(err)
    return err[-1]


def test_a_missing_or_corrupt_episode_is_one_line_exit_2(tmp_path, capsys, tiny_dataset):
    assert "no such folder" in _refused(capsys, "--data", str(tmp_path / "nowhere"))
    assert "no episode 5 (2 listed)" in _refused(capsys, "--data", str(tiny_dataset), "--episode", "5")
    data = tmp_path / "data"
    shutil.copytree(tiny_dataset, data)
    file = data / "episodes" / "episode_000000.h5"
    file.write_bytes(file.read_bytes()[: file.stat().st_size // 3])  # cut short, as by a full disk
    line = _refused(capsys, "--data", str(data))
    assert str(file) in line
    file.unlink()
    assert "its file is missing" in _refused(capsys, "--data", str(data))


def test_a_missing_or_corrupt_checkpoint_or_trace_is_one_line_exit_2(
    tmp_path, capsys, tiny_dataset, tiny_checkpoint
):
    assert "no checkpoint at" in _refused(
        capsys, "--data", str(tiny_dataset), "--checkpoint", str(tmp_path / "no")
    )
    run = tmp_path / "run"
    shutil.copytree(tiny_checkpoint, run, symlinks=True)
    model = run / "checkpoints" / "last" / "model.safetensors"
    model.write_bytes(b"\x00" * 64)
    assert "corrupt checkpoint file" in _refused(
        capsys, "--data", str(tiny_dataset), "--checkpoint", str(run)
    )
    trace = tmp_path / "trace.json"
    trace.write_text('{"task": "bimanual_lift_tray"')
    assert f"--trace {trace}: not a readable JSON file" in _refused(capsys, "--trace", str(trace))


def test_options_that_do_not_fit_the_source_are_refused(capsys, tiny_dataset, tiny_trace):
    assert "give a source: --data DIR (an episode) or --trace FILE" in _refused(capsys)
    assert "--episode only applies with --data" in _refused(
        capsys, "--trace", str(tiny_trace), "--episode", "1"
    )
    assert "--resolution only applies with --trace" in _refused(
        capsys, "--data", str(tiny_dataset), "--resolution", "64"
    )
    assert "both name points" in _refused(
        capsys, "--data", str(tiny_dataset), "--show", "points", "--hide", "points"
    )
    assert "--step 9: the timeline has steps 0..4" in _refused(
        capsys, "--data", str(tiny_dataset), "--step", "9"
    )
