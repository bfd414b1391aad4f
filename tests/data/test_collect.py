"""Demo collection end to end: real simulator, real expert, files on disk, resume after a kill."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest

from mgpp.data.collect import CollectConfig, collect, record_episode
from mgpp.data.dataset import load_manifest, validate_dataset
from mgpp.data.episode import read_episode
from mgpp.data.samples import keyframe_runs
from mgpp.sim.tasks import task_names

RES = 32
CAMS = ("front", "wrist_left")
MGPP = [sys.executable, "-m", "mgpp.cli"]


@pytest.mark.parametrize("task", task_names())
def test_short_collection_per_task(task, tmp_path):
    collect(CollectConfig(task, 1, tmp_path, resolution=RES, cameras=CAMS, progress=False))
    assert validate_dataset(tmp_path) == []
    manifest = load_manifest(tmp_path)
    assert len(manifest["episodes"]) == 1 and manifest["episodes"][0]["success"]
    rec = read_episode(tmp_path / manifest["episodes"][0]["file"])
    assert rec.success and rec.task == task
    frames, keys = set(rec.frame_index.tolist()), rec.keyframes.tolist()
    assert set(keys) <= frames and keys[-1] == rec.num_control_steps - 1
    assert set(range(0, rec.num_control_steps, 10)) <= frames
    # merged into action steps (near-duplicate pauses are one), a demo leaves a policy room for retries
    # inside the 25 keyframe steps of an evaluation
    assert len(keys) >= len(rec.waypoints["reached_step"]) and len(keyframe_runs(rec)) <= 20
    assert len(rec.waypoints["active_arm"]) >= 2
    assert rec.frames["front"]["rgb"].shape[1:] == (RES, RES, 3)
    # every stored frame's wrist camera sits at that frame's gripper: images match their states
    grip = rec.dense["eef_pos"][rec.frame_index, 1]  # left arm
    cam = rec.frames["wrist_left"]["extrinsics"][:, :3, 3]
    assert np.all(np.linalg.norm(cam - grip, axis=1) < 0.15)


SAME_SEED_TASKS = [  # one of the first tasks, and the five added for the paper's table (tests/sim/test_task_common.py)
    "bimanual_handover_item_easy",
    "bimanual_straighten_rope",
    "bimanual_sweep_to_dustpan",
    "bimanual_pick_laptop",
    "bimanual_put_bottle_in_fridge",
    "bimanual_take_tray_out_of_oven",
]


@pytest.mark.parametrize("task", SAME_SEED_TASKS)
def test_same_seed_same_demo(task):
    from mgpp.sim.env import BimanualEnv

    env = BimanualEnv(task, resolution=16, cameras=["front"])
    try:
        a, _ = record_episode(env, seed=5)
        record_episode(env, seed=6)
        b, _ = record_episode(env, seed=5)
    finally:
        env.close()
    assert np.array_equal(a.dense["joint_pos"], b.dense["joint_pos"])
    assert np.array_equal(a.keyframes, b.keyframes)
    assert np.array_equal(a.frames["front"]["rgb"], b.frames["front"]["rgb"])


def _collect_cmd(out: Path, episodes: int) -> list[str]:
    return [*MGPP, "collect", "--task", "bimanual_handover_item_easy", "--episodes", str(episodes)] + [
        *("--out", str(out), "--resolution", str(RES), "--cameras", *CAMS)
    ]


def test_killed_collection_resumes_to_exactly_n(tmp_path):
    out, n = tmp_path / "ds", 3
    proc = subprocess.Popen(_collect_cmd(out, n), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline and not list((out / "episodes").glob("episode_*.h5")):
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)  # no chance to clean up: worst case
    proc.wait()
    done_before = len(list((out / "episodes").glob("episode_*.h5")))
    assert 1 <= done_before < n
    subprocess.run(_collect_cmd(out, n), check=True, capture_output=True)
    files = sorted((out / "episodes").glob("*"))
    assert [p.name for p in files] == [f"episode_{i:06d}.h5" for i in range(n)]
    manifest = json.loads((out / "manifest.json").read_text())
    seeds = [e["seed"] for e in manifest["episodes"]]
    assert len(seeds) == n == len(set(seeds))
    assert validate_dataset(out) == []


def test_cli_inspect_and_validate_reports_truncation(tmp_path):
    out = tmp_path / "ds"
    subprocess.run(_collect_cmd(out, 1), check=True, capture_output=True)
    png = tmp_path / "frame.png"
    shown = subprocess.run(
        [*MGPP, "dataset", "inspect", str(out), "--picture", str(png)],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "episodes 1" in shown.stdout and "bimanual_handover_item_easy" in shown.stdout
    picture = imageio.imread(png)
    assert picture.shape == (RES * len(CAMS), 3 * RES, 3) and picture.std() > 0
    ok = subprocess.run([*MGPP, "dataset", "validate", str(out)], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    path = out / "episodes" / "episode_000000.h5"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    bad = subprocess.run([*MGPP, "dataset", "validate", str(out)], capture_output=True, text=True)
    assert bad.returncode == 1
    assert "episode_000000.h5" in bad.stderr


def test_collect_refuses_an_incompatible_folder(tmp_path):
    out = tmp_path / "ds"
    subprocess.run(_collect_cmd(out, 1), check=True, capture_output=True)
    cmd = _collect_cmd(out, 1)
    cmd[cmd.index("--resolution") + 1] = "48"
    res = subprocess.run(cmd, capture_output=True, text=True)
    assert res.returncode == 2 and "resolution" in res.stderr and "another --out" in res.stderr


def test_collect_records_expert_jitter_and_refuses_to_mix_it(tmp_path):
    from mgpp.errors import UserError

    cfg = CollectConfig("bimanual_lift_tray", 1, tmp_path, resolution=16, cameras=("front",), progress=False)
    cfg.expert_jitter = 0.02
    collect(cfg)
    assert load_manifest(tmp_path)["expert_jitter"] == 0.02
    cfg.expert_jitter, cfg.episodes = 0.0, 2
    with pytest.raises(UserError, match="holds expert_jitter=0.02 but this collection asks for 0.0"):
        collect(cfg)


def test_collect_refuses_to_resume_a_dataset_keyed_by_waypoints(tmp_path):
    """A dataset collected while keyframes were the waypoint ends is not mixed into; one whose manifest
    names no rule (from before either) is PerAct2's, as ours."""
    from mgpp.data.dataset import write_manifest
    from mgpp.errors import UserError

    cfg = CollectConfig("bimanual_lift_tray", 1, tmp_path, resolution=16, cameras=("front",), progress=False)
    collect(cfg)
    manifest = load_manifest(tmp_path)
    assert manifest["keyframe_rule"] == "pauses"
    del manifest["keyframe_rule"]
    write_manifest(tmp_path, manifest)
    cfg.episodes = 2
    collect(cfg)  # an older manifest: resumed
    manifest = load_manifest(tmp_path)
    assert len(manifest["episodes"]) == 2
    manifest["keyframe_rule"] = "waypoints"
    write_manifest(tmp_path, manifest)
    cfg.episodes = 3
    with pytest.raises(
        UserError, match="holds keyframe_rule='waypoints' but this collection asks for 'pauses'"
    ):
        collect(cfg)


def test_unlisted_episode_is_adopted_and_strays_set_aside(tmp_path):
    cfg = CollectConfig("bimanual_push_box", 1, tmp_path, resolution=RES, cameras=CAMS, progress=False)
    collect(cfg)
    manifest = load_manifest(tmp_path)
    first = tmp_path / manifest["episodes"][0]["file"]
    stamp = first.stat().st_mtime_ns
    # killed after the rename but before the manifest write: the file exists, the manifest lacks it
    manifest["episodes"], manifest["attempts"] = [], []
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    stray = tmp_path / "episodes" / "episode_000007.h5"
    stray.write_bytes(first.read_bytes())
    collect(cfg)
    again = load_manifest(tmp_path)
    assert [e["file"] for e in again["episodes"]] == ["episodes/episode_000000.h5"]
    assert first.stat().st_mtime_ns == stamp  # adopted, not collected again
    assert not stray.exists() and (tmp_path / "rejected" / stray.name).exists()
    assert validate_dataset(tmp_path) == []


def test_foreign_task_episode_is_not_adopted(tmp_path):
    other = tmp_path / "other"
    collect(
        CollectConfig("bimanual_handover_item_easy", 1, other, resolution=RES, cameras=CAMS, progress=False)
    )
    out = tmp_path / "ds"
    (out / "episodes").mkdir(parents=True)
    foreign = out / "episodes" / "episode_000000.h5"  # the next index: would be adopted if it belonged
    foreign.write_bytes((other / "episodes" / "episode_000000.h5").read_bytes())
    collect(CollectConfig("bimanual_push_box", 1, out, resolution=RES, cameras=CAMS, progress=False))
    assert (out / "rejected" / "episode_000000.h5").exists()
    manifest = load_manifest(out)
    assert read_episode(out / manifest["episodes"][0]["file"], load_images=False).task == "bimanual_push_box"
    assert [a["seed"] for a in manifest["attempts"]] == [0] and validate_dataset(out) == []


def test_a_file_set_aside_never_replaces_one_set_aside_before(tmp_path, make_record, capsys):
    from mgpp.data.collect import _adopt_orphans
    from mgpp.data.dataset import episode_path
    from mgpp.data.episode import write_episode

    rec = make_record(seed=0)
    manifest = {
        "task": rec.task,
        "resolution": rec.resolution,
        "cameras": rec.cameras,
        "episodes": [],
        "attempts": [],
    }
    rejected = tmp_path / "rejected"
    rejected.mkdir()
    earlier = {
        name: f"set aside by an earlier run: {name}".encode()
        for name in ("episode_000007.h5", "episode_000007.1.h5")
    }
    for name, data in earlier.items():
        (rejected / name).write_bytes(data)
    stray = episode_path(tmp_path, 7)  # not the next index: set aside, not adopted
    stray.parent.mkdir()
    write_episode(stray, rec)
    stray_bytes = stray.read_bytes()
    _adopt_orphans(tmp_path, manifest)
    assert not stray.exists() and manifest["episodes"] == []
    assert all(
        (rejected / name).read_bytes() == data for name, data in earlier.items()
    )  # nothing overwritten
    assert (rejected / "episode_000007.2.h5").read_bytes() == stray_bytes
    assert "to rejected/episode_000007.2.h5 (expected episode_000000.h5)" in capsys.readouterr().err


def test_second_collection_on_one_folder_exits_at_once(tmp_path):
    out, n = tmp_path / "ds", 2
    first = subprocess.Popen(_collect_cmd(out, n), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    lock = out / ".collect.lock"
    deadline = time.time() + 120
    while time.time() < deadline and not (lock.exists() and lock.read_text().strip()):
        time.sleep(0.05)
    t0 = time.time()
    second = subprocess.run(_collect_cmd(out, n), capture_output=True, text=True)
    waited = time.time() - t0
    assert first.wait(timeout=300) == 0
    assert second.returncode == 2, second.stderr
    assert f"is being written by another mgpp collect (pid {first.pid})" in second.stderr
    assert len(second.stderr.strip().splitlines()) == 1 and waited < 30  # no simulation started
    manifest = load_manifest(out)
    seeds = [a["seed"] for a in manifest["attempts"]]
    assert len(manifest["episodes"]) == n and len(seeds) == len(set(seeds))
    assert validate_dataset(out) == []
    # the lock dies with its holder: a killed writer never blocks the next run
    killed = subprocess.Popen(_collect_cmd(out, n + 1), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while lock.read_text().strip() != str(killed.pid) and killed.poll() is None:
        time.sleep(0.05)
    os.kill(killed.pid, signal.SIGKILL)
    killed.wait()
    subprocess.run(_collect_cmd(out, n + 1), check=True, capture_output=True)
    assert len(load_manifest(out)["episodes"]) == n + 1


def test_a_full_disk_is_one_line_and_leaves_no_partial_episode(tmp_path, full_disk):
    """The disk fills as the first episode is written (a real tmpfs, or a file-size cap where none can be
    mounted: `full_disk`): one line naming the episode, exit 2; no traceback, no crash, no .tmp left."""
    disk = tmp_path / "disk"
    rc, err, left = full_disk.run(_collect_cmd(disk / "ds", 1), disk, 32 * 1024)
    said = re.findall(r"mgpp collect[^\r\n]*", err)  # (the progress bar may precede it on its line)
    episode = disk / "ds" / "episodes" / "episode_000000.h5"
    assert rc == 2 and said == [f"mgpp collect: error: {episode}: {full_disk.refusal}"], (
        full_disk.how,
        err[-3000:],
    )
    assert "Traceback" not in err and "Fatal Python error" not in err, err[-3000:]
    assert left == ["ds", "ds/.collect.lock", "ds/episodes", "ds/manifest.json"], left  # nothing half-written


def test_replayed_collection_records_the_executor_states_with_the_sent_targets(tmp_path):
    from mgpp.data.replayed import replay_actions
    from mgpp.data.samples import SampleDataset, action_keyframes, build_samples
    from mgpp.errors import UserError
    from mgpp.geometry.discretize import discretize_arm
    from mgpp.geometry.voxel import SCENE_BOUNDS
    from mgpp.sim.types import ARMS

    task, src, out = "bimanual_lift_tray", tmp_path / "demos", tmp_path / "reached"
    collect(CollectConfig(task, 2, src, resolution=16, cameras=("front",), progress=False))
    cfg = CollectConfig(task, 2, out, resolution=16, cameras=("front",), progress=False, replay_from=src)
    collect(cfg)
    assert validate_dataset(out) == []
    manifest = load_manifest(out)
    assert manifest["replayed_from"]["voxel_size"] == 50
    assert manifest["keyframe_rule"] == "waypoints"  # its keyframes are where the executor observed again
    demos = [read_episode(src / e["file"], load_images=False) for e in load_manifest(src)["episodes"]]
    index = build_samples(out, cameras=["front"])
    dataset = SampleDataset(index, ["front"])
    for n, entry in enumerate(manifest["episodes"]):
        rec, demo = read_episode(out / entry["file"], load_images=False), demos[n]
        assert rec.replayed and rec.success and (rec.seed, rec.variation) == (demo.seed, demo.variation)
        # stored: the start and each state the executor observed again, where it ended a keyframe step
        assert rec.frame_index.tolist() == [0, *rec.keyframes.tolist()]
        assert rec.keyframes.tolist() == rec.waypoints["reached_step"].tolist()
        sent = replay_actions(demo, True, 50, SCENE_BOUNDS)[: len(rec.keyframes)]
        reached = rec.dense["eef_pos"][rec.keyframes]  # [K, 2, 3]
        commanded = np.stack([[a.arms[arm].pos for arm in ARMS] for a in sent])
        assert np.abs(reached - commanded).max() < 0.02  # the executor's reach tolerance ...
        demo_states = demo.dense["eef_pos"][action_keyframes(demo)[: len(reached)]]
        assert np.abs(reached - demo_states).max() > 1e-3  # ... and not the demo's own states
        # every sample targets the bins the replay sent, not those of the pose it reached
        for i in [i for i, s in enumerate(index.samples) if s.file.endswith(entry["file"])]:
            target = dataset[i]["target"]
            action = sent[index.samples[i].actions_taken]
            bins = [discretize_arm(action.arms[arm], SCENE_BOUNDS, 50) for arm in ARMS]
            assert target["trans_index"].tolist() == [b.trans_index.tolist() for b in bins]
            assert target["gripper_open"].tolist() == [b.gripper_open for b in bins]
    with pytest.raises(UserError, match="holds bimanual_lift_tray demos, not bimanual_push_box"):
        collect(
            CollectConfig(
                "bimanual_push_box", 1, tmp_path / "x", resolution=16, progress=False, replay_from=src
            )
        )
    with pytest.raises(UserError, match="2 of 2 replayed demos .* fewer than --episodes 3"):
        collect(
            CollectConfig(task, 3, out, resolution=16, cameras=("front",), progress=False, replay_from=src)
        )
    flag = subprocess.run(
        [*MGPP, "collect", "--task", task, "--episodes", "1", "--out", str(tmp_path / "y")]
        + ["--voxel-size", "100"],
        capture_output=True,
        text=True,
    )
    assert flag.returncode == 2 and "only applies with --replay-from" in flag.stderr


def test_two_workers_collect_the_one_process_dataset(same_datasets, tmp_path):
    """`--workers 2` stores the same attempts and the same episodes, bit for bit, as one process."""
    one, two = tmp_path / "one", tmp_path / "two"
    collect(CollectConfig("bimanual_lift_tray", 3, one, resolution=RES, cameras=CAMS, progress=False))
    collect(
        CollectConfig("bimanual_lift_tray", 3, two, resolution=RES, cameras=CAMS, progress=False, workers=2)
    )
    assert validate_dataset(two) == []
    same_datasets(one, two)


def test_a_killed_worker_loses_nothing(kill_pool_worker, same_datasets, tmp_path):
    """SIGKILL one of two collection workers mid-run: its attempts are rerun, the dataset is complete and
    equal to a one-process collection's."""
    out, ref = tmp_path / "ds", tmp_path / "ref"
    proc = subprocess.Popen(
        [*_collect_cmd(out, 3), "--workers", "2"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    killed = kill_pool_worker(proc, 3.0, (out / "manifest.json").exists)  # into the workers' first attempts
    _, err = proc.communicate(timeout=600)
    assert killed is not None, "no pool worker to kill appeared"
    assert proc.returncode == 0, err.decode()[-2000:]
    collect(
        CollectConfig("bimanual_handover_item_easy", 3, ref, resolution=RES, cameras=CAMS, progress=False)
    )
    same_datasets(ref, out)


def test_ctrl_c_stops_a_pooled_collection_in_one_message(pool_workers, tmp_path):
    """A terminal's Ctrl-C (SIGINT to the whole process group) while the two workers import (torch, mujoco:
    seconds): the parent's one message, exit 130, no worker's traceback (each printed one from its
    imports, "Exception in initializer"), no worker left, the folder valid."""
    out = tmp_path / "ds"
    proc = subprocess.Popen([*_collect_cmd(out, 6), "--workers", "2"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)  # fmt: skip
    deadline, workers = time.time() + 300, []
    while time.time() < deadline and proc.poll() is None:
        workers = pool_workers(proc.pid)
        if len(workers) == 2:
            break
        time.sleep(0.05)
    assert len(workers) == 2, "the pool's workers never appeared"
    time.sleep(1.5)  # past the interpreter's start (where a signal kills silently), into the imports
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-3000:]
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]
    assert "interrupted; finished episodes are on disk" in err
    assert not [w for w in workers if Path(f"/proc/{w}").exists()]
    assert validate_dataset(out) == []
