"""Small synthetic episodes (2 cameras at 16x16) for the episode-store tests, and the check that two
collections stored the same dataset."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mgpp.data.dataset import load_manifest
from mgpp.data.episode import EpisodeRecord, read_episode


def synthetic_record(
    t: int = 40, cameras: tuple[str, ...] = ("front", "wrist_left"), res: int = 16, seed: int = 0
) -> EpisodeRecord:
    rng = np.random.default_rng(seed)
    keyframes = np.array([15, 30, t - 1], dtype=np.int64)
    frame_index = np.array(sorted(set(range(0, t, 10)) | set(keyframes.tolist())), dtype=np.int64)
    f = len(frame_index)
    gripper = np.ones((t, 2), np.float32)
    gripper[15:30, 0] = 0.0
    dense = {
        "joint_pos": rng.normal(size=(t, 2, 7)).astype(np.float32),
        "joint_vel": rng.normal(size=(t, 2, 7)).astype(np.float32),
        "eef_pos": rng.normal(size=(t, 2, 3)).astype(np.float32),
        "eef_quat": rng.normal(size=(t, 2, 4)).astype(np.float32),
        "gripper_open": gripper,
        "finger_joints": rng.uniform(0, 0.04, size=(t, 2, 2)).astype(np.float32),
        "sim_state": rng.normal(size=(t, 5)),
    }
    frames = {
        cam: {
            "rgb": rng.integers(0, 256, size=(f, res, res, 3), dtype=np.uint8),
            "depth": rng.uniform(0.1, 3.0, size=(f, res, res)).astype(np.float32),
            "seg": rng.integers(-1, 20, size=(f, res, res)).astype(np.int16),
            "intrinsics": np.tile(np.eye(3, dtype=np.float32) * (k + 2), (f, 1, 1)),
            "extrinsics": rng.normal(size=(f, 4, 4)).astype(np.float32),
        }
        for k, cam in enumerate(cameras)
    }
    w = 4
    waypoints = {
        "arm_pos": rng.normal(size=(w, 2, 3)).astype(np.float32),
        "arm_quat": rng.normal(size=(w, 2, 4)).astype(np.float32),
        "gripper_open": rng.integers(0, 2, size=(w, 2)).astype(np.float32),
        "ignore_collisions": rng.integers(0, 2, size=(w, 2)).astype(np.float32),
        "active_arm": np.array([0, 1, 2, 0], dtype=np.int8),
        "reached_step": np.array([10, 15, 30, t - 1], dtype=np.int64),
    }
    return EpisodeRecord(
        task="lift_tray",
        seed=1000 + seed,
        variation=seed % 3,
        instruction="lift the tray with both arms",
        success=seed % 2 == 0,
        resolution=res,
        cameras=list(cameras),
        dense=dense,
        keyframes=keyframes,
        frame_index=frame_index,
        frames=frames,
        waypoints=waypoints,
        instance_names={0: "table", 7: "tray"},
        roles={"stabilizing": "left", "acting": "right"},
    )


@pytest.fixture
def record() -> EpisodeRecord:
    return synthetic_record()


@pytest.fixture
def make_record():
    """Factory: ``make_record(t=40, cameras=(...), res=16, seed=0)``."""
    return synthetic_record


def _check_same_datasets(a: Path, b: Path) -> None:
    """Same attempts (seed, outcome, error), each once, and the same episode files, array by array."""
    ma, mb = load_manifest(a), load_manifest(b)
    strip = lambda m: [{k: v for k, v in x.items() if k != "seconds"} for x in m["attempts"]]  # noqa: E731
    assert strip(ma) == strip(mb)
    seeds = [x["seed"] for x in mb["attempts"]]
    assert len(seeds) == len(set(seeds))
    assert ma["episodes"] == mb["episodes"]
    for entry in ma["episodes"]:
        ra, rb = read_episode(a / entry["file"]), read_episode(b / entry["file"])
        assert np.array_equal(ra.dense["sim_state"], rb.dense["sim_state"])
        assert np.array_equal(ra.keyframes, rb.keyframes) and np.array_equal(ra.frame_index, rb.frame_index)
        for cam in ra.frames:
            for name, value in ra.frames[cam].items():
                assert np.array_equal(value, rb.frames[cam][name]), f"{entry['file']}: {cam} {name}"
    assert sorted(p.name for p in (b / "episodes").iterdir()) == sorted(
        p.name for p in (a / "episodes").iterdir()
    )


@pytest.fixture
def same_datasets():
    """Asserts that two dataset folders hold the same collection (a local one and a parallel or Ray one)."""
    return _check_same_datasets
