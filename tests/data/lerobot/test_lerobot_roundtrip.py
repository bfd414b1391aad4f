"""mgpp export/import --format lerobot on two real demos (six cameras at 32x32): the export holds LeRobot's
v3 layout and loads with LeRobot's own LeRobotDataset, the import trains to the same samples, an
interrupted export resumes, and what mgpp cannot train on is refused in one line."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import lerobot_env
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from mgpp.data.dataset import listed_files, load_manifest, validate_dataset
from mgpp.data.episode import read_episode
from mgpp.data.lerobot import export as export_mod
from mgpp.data.lerobot import export_lerobot, import_lerobot
from mgpp.data.lerobot import layout as L
from mgpp.data.lerobot.video import RGB_TOLERANCE, decode
from mgpp.data.samples import SampleDataset, build_samples
from mgpp.geometry.voxel import CPU_VOXEL_SIZE, SCENE_BOUNDS, point_cloud, voxelize

MGPP = [sys.executable, "-m", "mgpp.cli"]


@pytest.fixture(scope="module")
def exported(tiny_dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("lerobot") / "lift_tray"
    done = subprocess.run(
        [*MGPP, "export", "--format", "lerobot", str(tiny_dataset), str(out), "--no-progress"],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    assert "exported 2 episodes" in done.stdout
    return out


@pytest.fixture(scope="module")
def imported(exported, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("imported") / "lift_tray"
    done = subprocess.run(
        [*MGPP, "import", "--format", "lerobot", str(exported), str(out), "--no-progress"],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    return out


def _rgb_error(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    d = np.abs(a.astype(np.int16) - b.astype(np.int16))
    return {"mean_abs": float(d.mean()), "share_over_32": float((d > 32).mean())}


def _within_tolerance(err: dict[str, float]) -> bool:
    return all(err[k] <= RGB_TOLERANCE[k] for k in RGB_TOLERANCE)


def test_export_holds_lerobots_v3_layout(tiny_dataset, exported):
    info = json.loads((exported / L.INFO).read_text())
    manifest = load_manifest(tiny_dataset)
    recs = [read_episode(p) for _, p in listed_files(tiny_dataset, manifest)]
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20 and info["total_episodes"] == 2
    assert info["total_frames"] == sum(r.num_control_steps for r in recs)
    assert not (exported / export_mod.JOURNAL).exists() and not list(exported.rglob("*.tmp"))
    assert info["mgpp"]["render_check"] == {"rgb_max_abs": 0, "depth_max_abs": 0.0, "seg_pixels_differ": 0}
    episodes = pq.read_table(exported / L.EPISODES).to_pylist()
    tasks = pq.read_table(exported / L.TASKS).to_pylist()
    assert tasks == [{"task_index": 0, "task": "lift the tray"}]
    stats = json.loads((exported / L.STATS).read_text())
    assert (
        stats["observation.state"]["count"] == [info["total_frames"]] and len(stats["action"]["mean"]) == 16
    )
    for k, (rec, ep) in enumerate(zip(recs, episodes, strict=True)):
        t = rec.num_control_steps
        assert (
            ep["length"] == t
            and ep["tasks"] == [rec.instruction]
            and ep["keyframe_indices"] == rec.keyframes.tolist()
        )
        assert ep["dataset_to_index"] - ep["dataset_from_index"] == t
        data = pq.read_table(exported / L.data_path(k))
        assert data["frame_index"].to_pylist() == list(range(t))
        assert np.allclose(data["timestamp"].to_numpy(), np.arange(t) / 20)
        state = np.asarray(data[L.STATE_KEY].to_pylist(), np.float32)
        assert np.array_equal(L.unpack_state(state)["joint_pos"], rec.dense["joint_pos"])
        # the action before each waypoint ended is that waypoint: the arms stopped within reach of it
        action = np.asarray(data[L.ACTION_KEY].to_pylist(), np.float32).reshape(t, 2, 8)
        for w, step in enumerate(rec.waypoints["reached_step"]):
            assert np.array_equal(action[step - 1, :, :3], rec.waypoints["arm_pos"][w])
            assert np.linalg.norm(rec.dense["eef_pos"][step] - action[step - 1, :, :3], axis=-1).max() < 0.02
        # every frame, rendered or stored, is its own step's: the wrist camera rides the left gripper
        cam = np.asarray(data[L.extrinsics_key("wrist_left")].to_pylist(), np.float32)[:, :3, 3]
        assert np.linalg.norm(cam - rec.dense["eef_pos"][:, 1], axis=1).max() < 0.15
        for cam_name in rec.cameras:
            video = decode(exported / L.video_path(k, cam_name), rec.resolution)
            assert len(video) == t
            assert _within_tolerance(_rgb_error(video[rec.frame_index], rec.frames[cam_name]["rgb"]))
            depth = np.asarray(data[L.depth_key(cam_name)].to_pylist(), np.float32)
            assert np.array_equal(depth[rec.frame_index], rec.frames[cam_name]["depth"])


def test_import_round_trips_every_array_exactly_but_rgb(tiny_dataset, imported):
    assert validate_dataset(imported) == []
    src, back = load_manifest(tiny_dataset), load_manifest(imported)
    for key in ("task", "cameras", "resolution", "instruction_variations", "roles", "keyframe_rule"):
        assert back[key] == src[key], key
    for (_, a_path), (_, b_path) in zip(
        listed_files(tiny_dataset, src), listed_files(imported, back), strict=True
    ):
        a, b = read_episode(a_path), read_episode(b_path)
        for k in a.dense:
            assert a.dense[k].dtype == b.dense[k].dtype and np.array_equal(a.dense[k], b.dense[k]), k
        for k in a.waypoints:
            assert a.waypoints[k].dtype == b.waypoints[k].dtype and np.array_equal(
                a.waypoints[k], b.waypoints[k]
            )
        assert np.array_equal(a.keyframes, b.keyframes) and np.array_equal(a.frame_index, b.frame_index)
        same = ("task", "seed", "variation", "instruction", "success", "instance_names", "roles", "replayed")
        assert all(getattr(a, k) == getattr(b, k) for k in same)
        for cam in a.cameras:
            for k in ("depth", "seg", "intrinsics", "extrinsics"):
                assert np.array_equal(a.frames[cam][k], b.frames[cam][k]), (cam, k)
            err = _rgb_error(a.frames[cam]["rgb"], b.frames[cam]["rgb"])
            assert _within_tolerance(err), (cam, err)
            assert err["mean_abs"] > 0  # lossy indeed: the test would see a codec that changed nothing


def test_imported_dataset_trains_to_the_same_samples(tiny_dataset, imported):
    cams = load_manifest(tiny_dataset)["cameras"]
    a_index, b_index = build_samples(tiny_dataset, cams), build_samples(imported, cams)

    def fields(s) -> dict:  # the episode file's name: the two folders differ, the episodes must not
        return {**vars(s), "file": Path(s.file).name}

    assert len(a_index) > 20 and [fields(s) for s in a_index.samples] == [fields(s) for s in b_index.samples]
    a_ds, b_ds = SampleDataset(a_index, cams), SampleDataset(b_index, cams)
    colour_errors = []  # per sample, the occupied voxels' colour differences in levels of 255
    for i in range(len(a_index)):
        a, b = a_ds[i], b_ds[i]
        for k in a["target"]:
            assert np.array_equal(a["target"][k], b["target"][k]), (i, k)
        for k in ("action", "pose"):
            assert all(np.array_equal(a[k][x], b[k][x]) for x in a[k]), (i, k)
        assert np.array_equal(a["proprio"], b["proprio"]) and a["instruction"] == b["instruction"]
        grids = []
        for s in (a, b):
            for cam in cams:
                assert set(s["obs"][cam]) == {"rgb", "depth", "labels", "intrinsics", "extrinsics"}
            pts, rgb = point_cloud(s["obs"], cams)
            grids.append(
                voxelize(
                    torch.from_numpy(pts)[None], torch.from_numpy(rgb)[None], SCENE_BOUNDS, CPU_VOXEL_SIZE
                )
            )
        ga, gb = grids
        geometry = [0, 1, 2, 6, 7, 8, 9]  # mean xyz, voxel index, occupancy: from depth and calibration
        assert torch.equal(ga[:, geometry], gb[:, geometry]), i
        for cam in cams:
            assert np.array_equal(a["obs"][cam]["labels"], b["obs"][cam]["labels"])
            assert np.array_equal(a["obs"][cam]["depth"], b["obs"][cam]["depth"])
        # colour channels (mean colour in [-1, 1]): the codec's tolerance holds for them over all samples,
        # as it does for the pixels of a video (one sample's voxels were measured up to 4.1 off on average)
        occupied = ga[0, 9] > 0
        colour_errors.append(((ga[0, 3:6] - gb[0, 3:6]).abs()[:, occupied] * 255 / 2).reshape(-1))
    err = torch.cat(colour_errors)
    measured = {"mean_abs": float(err.mean()), "share_over_32": float((err > 32).float().mean())}
    assert measured["mean_abs"] > 0 and _within_tolerance(measured), measured


def test_lerobots_own_dataset_class_reads_every_frame(exported, tmp_path):
    python, why = lerobot_env.ensure()
    if python is None:  # only when the venv cannot be built here (no package index, say): say why
        pytest.skip(f"LeRobot's LeRobotDataset not checked: its venv could not be built ({why})")
    env = {**lerobot_env.check_env(), "HF_HOME": str(tmp_path / "hf")}
    script = Path(lerobot_env.__file__).with_name("lerobot_check.py")
    rgb_file = tmp_path / "rgb.npz"
    done = subprocess.run(
        [str(python), str(script), str(exported), str(rgb_file)], capture_output=True, text=True, env=env
    )
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    info = json.loads((exported / L.INFO).read_text())
    assert report["len"] == info["total_frames"] and report["num_episodes"] == 2 and report["fps"] == 20
    assert report["features"] == sorted(info["features"])
    assert report["item_keys"] == sorted([*info["features"], "task"])
    assert report["mismatch"] == {}  # every numeric feature of every frame as written
    cams = info["mgpp"]["manifest"]["cameras"]
    assert report["video_keys"] == [L.image_key(c) for c in cams]
    shapes = report["shapes"]
    assert (
        shapes[L.image_key("front")] == [3, 32, 32]
        and shapes[L.STATE_KEY] == [48]
        and shapes[L.ACTION_KEY] == [16]
    )
    assert shapes[L.depth_key("wrist_right")] == [32, 32] and shapes[L.extrinsics_key("front")] == [4, 4]
    assert report["tasks"] == ["lift the tray"] and report["task_of_first"] == "lift the tray"
    episodes = pq.read_table(exported / L.EPISODES).to_pylist()
    assert report["keyframes"] == [e["keyframe_indices"] for e in episodes]
    assert report["episode_lengths"] == [e["length"] for e in episodes]
    assert set(report["stats_keys"]) >= {L.STATE_KEY, L.ACTION_KEY, *report["video_keys"]}
    # LeRobot's decoder (torchcodec) sees the frames ours (ffmpeg) sees
    lerobot_rgb = np.load(rgb_file)
    for k, e in enumerate(episodes):
        for cam in cams:
            ours = decode(exported / L.video_path(k, cam), 32)
            theirs = lerobot_rgb[L.image_key(cam)][e["dataset_from_index"] : e["dataset_to_index"]]
            assert np.abs(ours.astype(int) - theirs).max() <= 2, (k, cam)


def test_interrupted_export_resumes_to_the_same_dataset(tiny_dataset, exported, tmp_path, monkeypatch):
    out = tmp_path / "resumed"
    original = export_mod._write_episode

    def write_then_stop(out_dir, k, *args):
        original(out_dir, k, *args)
        if k == 0:
            raise KeyboardInterrupt

    monkeypatch.setattr(export_mod, "_write_episode", write_then_stop)
    with pytest.raises(KeyboardInterrupt):
        export_lerobot(tiny_dataset, out, progress=False)
    monkeypatch.setattr(export_mod, "_write_episode", original)
    # a half dataset never looks whole: no info.json (LeRobot cannot open it), import refuses it
    assert not (out / L.INFO).exists() and (out / export_mod.JOURNAL).is_file()
    done = subprocess.run(
        [*MGPP, "import", "--format", "lerobot", str(out), str(tmp_path / "x")],
        capture_output=True,
        text=True,
    )
    assert (
        done.returncode == 2
        and "unfinished mgpp export" in done.stderr
        and len(done.stderr.strip().splitlines()) == 1
    )
    with pytest.raises(ValueError, match="other crf"):
        export_lerobot(tiny_dataset, out, crf=20, progress=False)
    export_lerobot(tiny_dataset, out, progress=False)
    assert not (out / export_mod.JOURNAL).exists()
    for rel in (L.EPISODES, L.TASKS, L.data_path(0), L.data_path(1)):
        assert pq.read_table(out / rel).equals(pq.read_table(exported / rel)), rel
    a, b = json.loads((out / L.INFO).read_text()), json.loads((exported / L.INFO).read_text())
    assert a == b and json.loads((out / L.STATS).read_text()) == json.loads((exported / L.STATS).read_text())
    for k in (0, 1):
        assert np.array_equal(
            decode(out / L.video_path(k, "front"), 32), decode(exported / L.video_path(k, "front"), 32)
        )
    with pytest.raises(ValueError, match="already holds a LeRobot dataset"):
        export_lerobot(tiny_dataset, out, progress=False)


def test_a_lerobot_dataset_without_depth_or_calibration_is_refused_in_one_line(exported, tmp_path):
    foreign = tmp_path / "foreign"
    shutil.copytree(exported, foreign)
    info = json.loads((foreign / L.INFO).read_text())
    info["features"] = {k: v for k, v in info["features"].items() if not k.startswith(("depth.", "camera."))}
    (foreign / L.INFO).write_text(json.dumps(info))
    done = subprocess.run(
        [*MGPP, "import", "--format", "lerobot", str(foreign), str(tmp_path / "out")],
        capture_output=True,
        text=True,
    )
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert (
        "no depth for cameras front, overhead" in lines[0]
        and "no calibration (intrinsics, extrinsics)" in lines[0]
    )
    assert not (tmp_path / "out").exists()
    del info["mgpp"]  # with depth and calibration but not written by mgpp: what is missing, said so
    info["features"] = json.loads((exported / L.INFO).read_text())["features"]
    (foreign / L.INFO).write_text(json.dumps(info))
    with pytest.raises(ValueError, match="only a dataset written by `mgpp export`"):
        import_lerobot(foreign, tmp_path / "out", progress=False)
