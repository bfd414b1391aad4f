from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

import mgpp
from mgpp.data import episode as episode_mod
from mgpp.data.episode import (
    EpisodeError,
    dense_from_observations,
    frame_observation,
    read_episode,
    validate_episode,
    write_episode,
)


def assert_records_equal(a, b):
    for k in (
        "task",
        "seed",
        "variation",
        "instruction",
        "success",
        "resolution",
        "cameras",
        "roles",
        "replayed",
    ):
        assert getattr(a, k) == getattr(b, k), k
        assert type(getattr(a, k)) is type(getattr(b, k)), k
    assert a.instance_names == b.instance_names
    assert a.num_control_steps == b.num_control_steps
    for name in ("keyframes", "frame_index"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    for group in ("dense", "waypoints"):
        ga, gb = getattr(a, group), getattr(b, group)
        assert sorted(ga) == sorted(gb)
        for k in ga:
            assert ga[k].dtype == gb[k].dtype, (group, k)
            np.testing.assert_array_equal(ga[k], gb[k], err_msg=f"{group}/{k}")
    assert sorted(a.frames) == sorted(b.frames)
    for cam in a.frames:
        assert sorted(a.frames[cam]) == sorted(b.frames[cam])
        for k in a.frames[cam]:
            assert a.frames[cam][k].dtype == b.frames[cam][k].dtype, (cam, k)
            np.testing.assert_array_equal(a.frames[cam][k], b.frames[cam][k], err_msg=f"{cam}/{k}")


def test_round_trip(tmp_path, record):
    path = tmp_path / "episode_000000.h5"
    write_episode(path, record)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episode_000000.h5"]
    validate_episode(path)
    assert_records_equal(read_episode(path), record)


def test_replayed_flag_round_trips_and_files_without_it_are_expert_demos(tmp_path, record):
    path = tmp_path / "e.h5"
    record.replayed = True
    write_episode(path, record)
    assert read_episode(path, load_images=False).replayed
    with h5py.File(path, "r+") as h5:  # a file written before the attribute existed
        del h5.attrs["replayed"]
    validate_episode(path)
    assert not read_episode(path, load_images=False).replayed


def test_round_trip_empty_sim_state_and_no_waypoints(tmp_path, record):
    record.dense["sim_state"] = np.zeros((record.num_control_steps, 0))
    record.waypoints = {k: v[:0] for k, v in record.waypoints.items()}
    path = tmp_path / "e.h5"
    write_episode(path, record)
    validate_episode(path)
    assert_records_equal(read_episode(path), record)


def test_images_are_chunked_per_frame_and_compressed(tmp_path, record):
    path = tmp_path / "e.h5"
    write_episode(path, record)
    with h5py.File(path) as h5:
        assert h5["frames/front/rgb"].chunks == (1, 16, 16, 3)
        assert h5["frames/front/rgb"].compression == "gzip"
        assert h5["frames/front/seg"].compression == "gzip"
        assert h5["frames/front/depth"].compression == "lzf"
        assert h5.attrs["complete"]


def test_read_subset_of_cameras_and_frames(tmp_path, record):
    path = tmp_path / "e.h5"
    write_episode(path, record)
    sub = read_episode(path, cameras=["wrist_left"], frames=[3, 0, 3])
    assert sub.cameras == ["wrist_left"] and list(sub.frames) == ["wrist_left"]
    np.testing.assert_array_equal(sub.frame_index, record.frame_index[[3, 0, 3]])
    for k, arr in sub.frames["wrist_left"].items():
        np.testing.assert_array_equal(arr, record.frames["wrist_left"][k][[3, 0, 3]])
    meta = read_episode(path, load_images=False)
    assert sorted(meta.frames["front"]) == ["extrinsics", "intrinsics"]
    assert frame_observation(meta, 0).cameras == {}
    assert len(read_episode(path, frames=[]).frames["front"]["rgb"]) == 0


def test_frame_observation_rebuilds_proprio_and_cameras(tmp_path, record):
    path = tmp_path / "e.h5"
    write_episode(path, record)
    rec = read_episode(path)
    i = 4
    step = int(record.frame_index[i])
    obs = frame_observation(rec, i)
    assert obs.step == step == 30
    np.testing.assert_array_equal(obs.arms["right"].joint_pos, record.dense["joint_pos"][step, 0])
    np.testing.assert_array_equal(obs.arms["left"].eef_quat, record.dense["eef_quat"][step, 1])
    assert obs.arms["right"].gripper_open == 1.0 and obs.arms["left"].gripper_open == 1.0
    assert frame_observation(rec, 2).arms["right"].gripper_open == 0.0  # step 15: right closed
    assert sorted(obs.cameras) == ["front", "wrist_left"]
    np.testing.assert_array_equal(obs.cameras["front"].rgb, record.frames["front"]["rgb"][i])
    np.testing.assert_array_equal(obs.cameras["wrist_left"].seg, record.frames["wrist_left"]["seg"][i])
    # and back: stacking the observations of every step gives the dense arrays again
    rec.frame_index = np.arange(rec.num_control_steps)
    rec.frames = {}
    dense = dense_from_observations(
        [frame_observation(rec, s) for s in range(rec.num_control_steps)], record.dense["sim_state"]
    )
    for k, arr in record.dense.items():
        np.testing.assert_array_equal(dense[k], arr, err_msg=k)


@pytest.mark.parametrize(
    ("edit", "words"),
    [
        (
            lambda r: r.dense.__setitem__("joint_pos", np.zeros((40, 2, 6), np.float32)),
            ["dense/joint_pos", "(40, 2, 6)"],
        ),
        (
            lambda r: r.dense.__setitem__("eef_pos", np.zeros((39, 2, 3), np.float32)),
            ["dense/eef_pos: 39 rows", "joint_pos has 40"],
        ),
        (lambda r: r.frames["front"].__setitem__("rgb", np.zeros((2, 16, 16, 3), np.uint8)), ["front/rgb"]),
        (lambda r: r.frames["front"].__setitem__("depth", np.zeros((6, 8, 8), np.float32)), ["front/depth"]),
        (lambda r: setattr(r, "keyframes", np.array([15, 40])), ["keyframes", "[0, 40)"]),
        (lambda r: setattr(r, "frame_index", r.frame_index[::-1].copy()), ["frame_index", "increasing"]),
        (lambda r: r.frames.pop("front"), ["cameras"]),
        (lambda r: r.waypoints.__setitem__("active_arm", np.zeros(3, np.int8)), ["waypoints/"]),
    ],
)
def test_write_rejects_bad_shapes_with_named_field(tmp_path, record, edit, words):
    edit(record)
    path = tmp_path / "e.h5"
    with pytest.raises(ValueError) as info:
        write_episode(path, record)
    for w in words:
        assert w in str(info.value)
    assert list(tmp_path.iterdir()) == []


def fail_after_first_camera(h5, rec):
    h5.create_group("frames/front").create_dataset("rgb", data=rec.frames["front"]["rgb"])
    raise RuntimeError("disk full")


def test_failed_write_leaves_no_file(tmp_path, record, monkeypatch):
    monkeypatch.setattr(episode_mod, "_write_frames", fail_after_first_camera)
    path = tmp_path / "e.h5"
    with pytest.raises(RuntimeError, match="disk full"):
        write_episode(path, record)
    assert list(tmp_path.iterdir()) == []


def test_failed_rewrite_keeps_the_old_file(tmp_path, record, make_record, monkeypatch):
    path = tmp_path / "e.h5"
    write_episode(path, record)
    monkeypatch.setattr(episode_mod, "_write_frames", fail_after_first_camera)
    with pytest.raises(RuntimeError):
        write_episode(path, make_record(seed=5))
    validate_episode(path)
    assert read_episode(path).seed == record.seed


KILL_SCRIPT = """
import os, sys
sys.path.insert(0, os.environ["MGPP_SRC"])
from pathlib import Path
import numpy as np
from mgpp.data import episode
sys.path.insert(0, os.environ["TEST_DIR"])
from conftest import synthetic_record

def die_building(h5, rec):
    h5.create_group("frames/front").create_dataset("rgb", data=rec.frames["front"]["rgb"])
    h5.flush()
    os._exit(9)  # like SIGKILL: no cleanup, no exception handlers

def die_writing(fd):  # half the file's bytes reached the disk
    os.ftruncate(fd, os.fstat(fd).st_size // 2)
    os._exit(9)

if sys.argv[2] == "building":
    episode._write_frames = die_building
else:
    os.fsync = die_writing
episode.write_episode(Path(sys.argv[1]), synthetic_record())
"""


@pytest.mark.parametrize("when", ["building", "writing"])
def test_killed_write_leaves_at_most_a_tmp_file(tmp_path, when):
    """The file is built in memory (nothing on disk if killed then) and written under a temporary name."""
    env = dict(os.environ, MGPP_SRC=str(Path(mgpp.__file__).parents[1]), TEST_DIR=str(Path(__file__).parent))
    path = tmp_path / "episode_000000.h5"
    proc = subprocess.run(
        [sys.executable, "-c", KILL_SCRIPT, str(path), when], env=env, capture_output=True, timeout=60
    )
    assert proc.returncode == 9, proc.stderr.decode()
    if when == "building":
        assert list(tmp_path.iterdir()) == []
        return
    (left,) = tmp_path.iterdir()  # episode_000000.h5.<pid>.tmp: unique per writing process
    assert left.name.startswith("episode_000000.h5.") and left.suffix == ".tmp"
    with pytest.raises(EpisodeError):  # the leftover itself is never mistaken for a finished episode
        validate_episode(left)


def one_line_error(path: Path, match: str) -> str:
    with pytest.raises(EpisodeError) as info:
        validate_episode(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: "), msg
    assert "\n" not in msg
    assert match in msg, msg
    assert info.value.path == path
    return msg


def test_truncated_file_is_reported_with_its_path(tmp_path, record):
    path = tmp_path / "episode_000003.h5"
    write_episode(path, record)
    size = path.stat().st_size
    with open(path, "r+b") as f:
        f.truncate(size // 2)
    one_line_error(path, "HDF5")
    with pytest.raises(EpisodeError, match="episode_000003"):
        read_episode(path)


def test_not_hdf5_and_missing_file(tmp_path):
    path = tmp_path / "junk.h5"
    path.write_bytes(b"not an hdf5 file" * 100)
    one_line_error(path, "cannot open")
    one_line_error(tmp_path / "absent.h5", "cannot open")


def test_corrupt_chunk_found_by_reading_everything(tmp_path, record):
    path = tmp_path / "e.h5"
    write_episode(path, record)
    with h5py.File(path) as h5:
        info = h5["frames/wrist_left/rgb"].id.get_chunk_info(3)
    with open(path, "r+b") as f:  # file still opens; only that one compressed chunk is garbage
        f.seek(info.byte_offset + 2)
        f.write(b"\xff" * (info.size - 2))
    read_episode(path, frames=[0, 1, 2])  # other frames still read fine
    one_line_error(path, "frames/wrist_left/rgb")


def edit_file(path: Path, fn) -> None:
    with h5py.File(path, "r+") as h5:
        fn(h5)


def replace(h5: h5py.File, name: str, data) -> None:
    del h5[name]
    h5[name] = data


@pytest.mark.parametrize(
    ("fn", "match"),
    [
        (lambda h5: h5.attrs.__delitem__("complete"), "complete"),
        (lambda h5: h5.attrs.__setitem__("complete", False), "complete"),
        (lambda h5: h5.attrs.__delitem__("roles"), "roles"),
        (lambda h5: h5.attrs.__setitem__("schema_version", 2), "schema_version"),
        (lambda h5: h5.__delitem__("frames/front"), "'front'"),
        (lambda h5: h5.__delitem__("dense/finger_joints"), "dense/finger_joints"),
        (lambda h5: h5.__delitem__("waypoints/reached_step"), "waypoints/reached_step"),
        (lambda h5: replace(h5, "frames/front/rgb", h5["frames/front/rgb"][:-1]), "frames/front/rgb"),
        (lambda h5: replace(h5, "frames/front/rgb", h5["frames/front/rgb"][..., 0]), "frames/front/rgb"),
        (lambda h5: replace(h5, "frames/front/seg", h5["frames/front/seg"][()].astype(np.int32)), "dtype"),
        (lambda h5: replace(h5, "dense/joint_vel", h5["dense/joint_vel"][:-1]), "dense/joint_vel: 39 rows"),
        (lambda h5: h5.attrs.__setitem__("num_control_steps", 41), "num_control_steps"),
        (lambda h5: replace(h5, "keyframes", np.array([15, 40], np.int64)), "keyframes"),
        (lambda h5: replace(h5, "keyframes", np.array([30, 15, 39], np.int64)), "keyframes"),
        (lambda h5: replace(h5, "frame_index", h5["frame_index"][()][::-1]), "frame_index"),
        (lambda h5: replace(h5, "frame_index", h5["frame_index"][:-1]), "but frame_index has 5"),
        (lambda h5: replace(h5, "waypoints/active_arm", np.array([0, 1, 3, 0], np.int8)), "active_arm"),
        (lambda h5: h5.attrs.__setitem__("cameras", '["front", "wrist_left", "overhead"]'), "overhead"),
        (lambda h5: h5.attrs.__setitem__("cameras", '["front"]'), "wrist_left"),
    ],
)
def test_validate_reports_broken_files(tmp_path, record, fn, match):
    path = tmp_path / "e.h5"
    write_episode(path, record)
    validate_episode(path)
    edit_file(path, fn)
    one_line_error(path, match)


@pytest.mark.parametrize("field", ["joint_vel", "sim_state"])
def test_nan_in_dense_is_detected(tmp_path, record, field):
    record.dense[field][12, 0, ...] = np.nan
    path = tmp_path / "e.h5"
    write_episode(path, record)
    one_line_error(path, f"dense/{field} has NaN")
    one_line_error(path, "step 12")


def test_nan_depth_is_reported_with_file_and_camera(tmp_path, record):
    cam = record.cameras[0]
    record.frames[cam]["depth"][1, 2, 3] = np.nan
    path = tmp_path / "e.h5"
    write_episode(path, record)
    one_line_error(path, f"frames/{cam}/depth: 1 non-finite values")


def test_missing_camera_request_names_file_and_camera(tmp_path, record):
    path = tmp_path / "episode_000007.h5"
    write_episode(path, record)
    with pytest.raises(EpisodeError) as info:
        read_episode(path, cameras=["front", "overhead"])
    msg = str(info.value)
    assert str(path) in msg and "'overhead'" in msg and "\n" not in msg
    with pytest.raises(EpisodeError, match="outside"):
        read_episode(path, frames=[len(record.frame_index)])
