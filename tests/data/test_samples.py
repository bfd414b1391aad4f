"""Training samples on real collected episodes: next keyframes, discrete targets, labels, the loader."""

from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from mgpp.data.collect import CollectConfig, collect
from mgpp.data.dataset import load_manifest
from mgpp.data.episode import EpisodeError, read_episode
from mgpp.data.samples import (
    Sample,
    SampleDataset,
    SampleIndex,
    action_keyframes,
    build_samples,
    episode_samples,
    keyframe_runs,
    task_uniform_weights,
)
from mgpp.geometry.discretize import DiscreteArmAction, continuous_arm, euler_bins_to_degrees
from mgpp.geometry.voxel import SCENE_BOUNDS
from mgpp.sim.types import ARMS
from mgpp.train.sampler import StepSampler, step_loader

RES = 32
CAMS = ("front", "wrist_left")
TASKS = ("bimanual_handover_item_easy", "bimanual_push_box")


@pytest.fixture(scope="module")
def datasets(tmp_path_factory) -> list[Path]:
    """One tiny episode per task, one dataset folder each (as collect writes them)."""
    root = tmp_path_factory.mktemp("samples")
    dirs = []
    for task in TASKS:
        out = root / task
        collect(CollectConfig(task, 1, out, resolution=RES, cameras=CAMS, progress=False))
        dirs.append(out)
    return dirs


@pytest.fixture(scope="module")
def index(datasets) -> SampleIndex:
    return build_samples(datasets, CAMS)


def test_every_sample_targets_the_next_keyframe(datasets, index):
    assert index.tasks == sorted(TASKS)
    by_file: dict[str, list[Sample]] = {}
    for s in index.samples:
        by_file.setdefault(s.file, []).append(s)
    assert len(by_file) == len(TASKS)
    for file, samples in by_file.items():
        rec = read_episode(Path(file), load_images=False)
        runs = keyframe_runs(rec)
        assert runs[-1][1] == rec.keyframes[-1] and [b for _, b in runs] == action_keyframes(rec).tolist()
        for s in samples:
            (first, last), *_ = [r for r in runs if r[0] > s.start_step]  # the first run not yet reached
            assert s.next_step == last and s.next_step > s.start_step
            assert s.actions_taken == sum(r[0] <= s.start_step for r in runs)
            assert rec.frame_index[s.start_pos] == s.start_step and rec.frame_index[s.next_pos] == s.next_step
        # every stored frame before the last run is reached starts exactly one sample; later ones none
        expected = [int(f) for f in rec.frame_index if f < runs[-1][0]]
        assert [s.start_step for s in samples] == expected
        assert set(range(0, runs[-1][0], 10)) <= set(expected)


def test_keyframe_starts_keep_the_first_frame_and_each_action_keyframe_with_their_own_targets(
    datasets, index
):
    keyed = build_samples(datasets, CAMS, keyframe_starts=True)
    for file in {s.file for s in index.samples}:
        rec = read_episode(Path(file), load_images=False)
        lasts = action_keyframes(rec).tolist()
        every = {s.start_step: s for s in index.samples if s.file == file}
        kept = [s for s in keyed.samples if s.file == file]
        # the episode's start and every action keyframe but the last (it has no move after it), in order
        assert [s.start_step for s in kept] == [0, *lasts[:-1]]
        assert all(s == every[s.start_step] for s in kept)  # the same samples as in the full index
        assert len(kept) < len(every)


def test_targets_round_trip_within_half_a_bin(index):
    size = 50
    ds = SampleDataset(index, CAMS, voxel_size=size)
    half = (np.array(SCENE_BOUNDS[3:]) - np.array(SCENE_BOUNDS[:3])) / size / 2
    for k in range(len(ds)):
        x = ds[k]
        a, t = x["action"], x["target"]
        for j in range(len(ARMS)):
            d = DiscreteArmAction(
                t["trans_index"][j], t["rot_bins"][j], t["gripper_open"][j], t["ignore_collisions"][j]
            )
            back = continuous_arm(d, size=size)
            assert np.all(np.abs(back.pos - a["pos"][j]) <= half + 1e-6)
            euler = Rotation.from_quat(a["quat"][j]).as_euler("xyz", degrees=True)
            diff = (euler - euler_bins_to_degrees(t["rot_bins"][j]) + 180) % 360 - 180
            assert np.all(np.abs(diff) <= 2.5 + 1e-4), (k, j, diff)
            assert back.gripper_open == round(float(a["gripper_open"][j]))
            assert back.ignore_collisions == round(float(a["ignore_collisions"][j]))
        # proprio time: PerAct2's (1 - k/25) * 2 - 1 with k = keyframe runs reached by the start frame
        runs = keyframe_runs(read_episode(Path(index.samples[k].file), load_images=False))
        taken = sum(first <= x["start_step"] for first, _ in runs)
        assert np.allclose(x["proprio"][:, 3], (1 - taken / 25) * 2 - 1)
        if x["start_step"] == 0:
            assert np.allclose(x["proprio"][:, 3], 1.0)


def test_targets_are_discretized_after_the_transform(index):
    """A transform (augmentation) that moves the actions moves the targets with them."""
    size = 50
    step = (np.array(SCENE_BOUNDS[3:]) - np.array(SCENE_BOUNDS[:3])) / size

    def shift_one_voxel_in_x(sample):
        sample["action"]["pos"] = sample["action"]["pos"] + np.array([step[0], 0, 0], np.float32)
        return sample

    plain = SampleDataset(index, CAMS, voxel_size=size)
    moved = SampleDataset(index, CAMS, voxel_size=size, transform=shift_one_voxel_in_x)
    k = len(plain) // 2
    a, b = plain[k]["target"]["trans_index"], moved[k]["target"]["trans_index"]
    assert np.array_equal(b[:, 0] - a[:, 0], [1, 1]) and np.array_equal(b[:, 1:], a[:, 1:])


def test_sample_frames_match_the_episode_file(index):
    ds = SampleDataset(index, CAMS)
    for k in (0, len(ds) - 1):
        s, x = index.samples[k], ds[k]
        rec = read_episode(Path(s.file), frames=[s.start_pos, s.next_pos])
        for key, i in (("obs", 0), ("next_obs", 1)):
            for cam in CAMS:
                for field in ("rgb", "depth", "intrinsics", "extrinsics"):
                    assert np.array_equal(x[key][cam][field], rec.frames[cam][field][i])
        assert np.array_equal(x["action"]["pos"], rec.dense["eef_pos"][s.next_step])
        assert np.array_equal(x["proprio"][:, 1:3], rec.dense["finger_joints"][s.start_step])
        assert x["task"] == rec.task and x["instruction"] == rec.instruction


def test_missing_camera_is_one_line_naming_file_and_camera(datasets):
    with pytest.raises(EpisodeError) as err:
        build_samples(datasets[0], ["front", "overhead"])
    msg = str(err.value)
    assert "\n" not in msg and "episode_000000.h5" in msg and "'overhead'" in msg


def test_labels_on_a_real_frame_follow_roles(index):
    s = next(s for s in index.samples if s.task == "bimanual_handover_item_easy")
    rec = read_episode(Path(s.file), cameras=["front"], frames=[s.start_pos])
    seg = rec.frames["front"]["seg"][0]
    x = SampleDataset(SampleIndex([s]), ["front"])[0]
    labels = x["obs"]["front"]["labels"]
    ids = {name: i for i, name in rec.instance_names.items()}
    stab, act = ids[f"{rec.roles['stabilizing']}_arm"], ids[f"{rec.roles['acting']}_arm"]
    assert (labels == 1).any() and (labels == 2).any() and (labels == 3).any()
    assert np.array_equal(labels == 1, seg == stab) and np.array_equal(labels == 2, seg == act)
    assert np.array_equal(labels == 3, seg >= 3)
    assert x["stabilizing_arm"] == rec.roles["stabilizing"]


def test_loader_with_workers_yields_batches(index):
    ds = SampleDataset(index, CAMS)
    loader = step_loader(ds, task_uniform_weights(index), batch_size=4, seed=0, num_workers=2, total_steps=2)
    batches = list(loader)
    assert len(batches) == 2
    b = batches[0]
    assert b["obs"]["front"]["rgb"].shape == (4, RES, RES, 3)
    assert b["next_obs"]["wrist_left"]["labels"].shape == (4, RES, RES)
    assert b["obs"]["front"]["extrinsics"].shape == (4, 4, 4)
    assert b["action"]["quat"].shape == (4, 2, 4) and b["target"]["trans_index"].shape == (4, 2, 3)
    assert b["proprio"].shape == (4, 2, 4)
    assert isinstance(b["task"], list) and len(b["task"]) == 4 and set(b["task"]) <= set(TASKS)
    assert isinstance(b["instruction"][0], str)
    assert (b["next_step"] > b["start_step"]).all()


def test_sampler_is_uniform_over_tasks():
    counts = {"a": 5, "b": 50, "c": 500}
    fake = SampleIndex(
        [Sample(f"{t}.h5", t, i, i, i + 1, i + 1) for t, n in counts.items() for i in range(n)]
    )
    sampler = [key[0] for batch in StepSampler(task_uniform_weights(fake), 100, seed=0, total_steps=300)
               for key in batch]  # fmt: skip
    drawn = Counter(fake.samples[i].task for i in sampler)
    for t in counts:
        assert abs(drawn[t] / 30000 - 1 / 3) < 0.02, drawn
    # within a task, samples are drawn uniformly too: task "a" has 5 samples, each ~1/15
    within = Counter(i for i in sampler if fake.samples[i].task == "a")
    assert len(within) == 5 and min(within.values()) > 0.5 * max(within.values())


def test_task_weights_set_each_tasks_share_of_the_draws():
    counts = {"a": 5, "b": 50, "c": 500}
    fake = SampleIndex(
        [Sample(f"{t}.h5", t, i, i, i + 1, i + 1) for t, n in counts.items() for i in range(n)]
    )
    w = task_uniform_weights(fake, task_weights={"c": 0.25, "a": 2.0})
    share = {t: float(sum(w[i] for i, s in enumerate(fake.samples) if s.task == t)) for t in counts}
    assert share == pytest.approx({"a": 2 / 3.25, "b": 1 / 3.25, "c": 0.25 / 3.25})
    assert torch.equal(task_uniform_weights(fake, task_weights={}), task_uniform_weights(fake))
    with pytest.raises(ValueError, match="'bimanual_x': no sample of that task"):
        task_uniform_weights(fake, task_weights={"bimanual_x": 1.0})
    with pytest.raises(ValueError, match="expected a finite value > 0"):
        task_uniform_weights(fake, task_weights={"a": 0.0})


def test_ignore_collisions_comes_from_the_move_before_the_keyframe():
    from types import SimpleNamespace

    from mgpp.data.samples import ignore_collisions_at

    wp = {"reached_step": np.array([10, 20, 30]), "ignore_collisions": np.array([[1, 1], [0, 1], [1, 0]])}
    rec = SimpleNamespace(waypoints=wp)
    assert ignore_collisions_at(rec, 11).tolist() == [1, 1]  # step 10 is the last of move 0
    assert ignore_collisions_at(rec, 12).tolist() == [0, 1]
    assert ignore_collisions_at(rec, 31).tolist() == [1, 0]
    assert ignore_collisions_at(rec, 40).tolist() == [1, 0]  # after the last move: its value


def test_sample_augmentation_moves_actions_and_cameras_together(index):
    from mgpp.data.augment import SampleAugmentation

    plain = SampleDataset(index, CAMS)
    aug = SampleDataset(index, CAMS, transform=SampleAugmentation(seed=1))
    k = len(plain) // 3
    a, b = plain[k], aug[k]
    T = b["augmentation"].astype(np.float64)
    assert not np.allclose(T, np.eye(4))
    for key in ("obs", "next_obs"):
        for cam in CAMS:
            e0, e1 = a[key][cam]["extrinsics"], b[key][cam]["extrinsics"]
            assert np.allclose(e1, T @ e0, atol=1e-5)
            assert np.array_equal(a[key][cam]["rgb"], b[key][cam]["rgb"])
            # each action is where it was relative to every camera: the scene moved as one body
            for j in range(len(ARMS)):
                for field in ("action", "pose"):  # next-keyframe actions and current (proprio) poses
                    rel0 = np.linalg.inv(e0) @ np.r_[a[field]["pos"][j], 1.0]
                    rel1 = np.linalg.inv(e1) @ np.r_[b[field]["pos"][j], 1.0]
                    assert np.allclose(rel0, rel1, atol=1e-4)
                # orientations turn by the transform's rotation
                for field in ("action", "pose"):
                    r0 = Rotation.from_quat(a[field]["quat"][j]).as_matrix()
                    r1 = Rotation.from_quat(b[field]["quat"][j]).as_matrix()
                    assert np.allclose(r1, T[:3, :3] @ r0, atol=1e-4)
    # targets are those of the moved actions (discretized after the transform)
    size = plain.voxel_size
    half = (np.array(SCENE_BOUNDS[3:]) - np.array(SCENE_BOUNDS[:3])) / size / 2
    for j in range(len(ARMS)):
        t = b["target"]
        d = DiscreteArmAction(
            t["trans_index"][j], t["rot_bins"][j], t["gripper_open"][j], t["ignore_collisions"][j]
        )
        assert np.all(np.abs(continuous_arm(d, size=size).pos - b["action"]["pos"][j]) <= half + 1e-6)
    assert b["augment_fallback"] == 0
    # bounds no target fits in: every draw fails, the sample stays as it was and says so (the trainer counts it)
    tight = SampleDataset(index, CAMS, transform=SampleAugmentation(bounds=(0, 0, 0, 0.01, 0.01, 0.01)))[k]
    assert tight["augment_fallback"] == 1 and np.allclose(tight["augmentation"], np.eye(4))
    off = SampleDataset(index, CAMS, transform=SampleAugmentation(enabled=False))[k]
    assert np.allclose(off["augmentation"], np.eye(4))
    assert np.array_equal(off["target"]["trans_index"], a["target"]["trans_index"])
    again = SampleDataset(index, CAMS, transform=SampleAugmentation(seed=1))[k]
    assert np.array_equal(again["augmentation"], b["augmentation"])  # seeded
    # through worker processes: batches carry their transforms, and draws differ between samples
    loader = step_loader(aug, task_uniform_weights(index), batch_size=4, seed=0, num_workers=2, total_steps=2)
    batches = list(loader)
    transforms = np.concatenate([x["augmentation"].numpy() for x in batches])
    assert transforms.shape == (8, 4, 4)
    assert len({t.tobytes() for t in transforms}) > 1


def test_sample_augmentation_ranges_bound_its_draws(index):
    """SampleAugmentation's yaw and shift stay inside the given ranges (the trainer's flags reaching it:
    tests/train/test_trainer.py::test_the_augmentation_flags_reach_the_draws)."""
    from mgpp.data.augment import TRANS_FRAC, SampleAugmentation

    extent = np.array(SCENE_BOUNDS[3:]) - np.array(SCENE_BOUNDS[:3])
    centre = (np.array(SCENE_BOUNDS[3:]) + np.array(SCENE_BOUNDS[:3])) / 2
    for yaw, shift in ((0.0, 0.0), (10.0, 0.3)):
        ds = SampleDataset(
            index,
            CAMS,
            transform=SampleAugmentation(yaw_deg=yaw, trans_frac=tuple(shift * f for f in TRANS_FRAC)),
        )
        yaws, moves = [], []
        for d in range(40):
            T = ds[(len(ds) // 2, d)]["augmentation"].astype(np.float64)
            yaws.append(np.degrees(np.arctan2(T[1, 0], T[0, 0])))
            moves.append(T[:3, :3] @ centre + T[:3, 3] - centre)  # where the bounds centre went
        yaws, moves = np.abs(yaws), np.abs(moves)
        assert yaws.max() <= yaw + 1e-6 and (moves <= shift * np.array(TRANS_FRAC) * extent + 1e-6).all()
        if yaw:
            assert yaws.max() > yaw / 2 and moves[:, 0].max() > 0  # draws fill the range, not the identity


def test_draw_keys_seed_augmentation_by_stream_position(index):
    """(index, draw) keys: the same draw gives the same transform in any process; draws differ."""
    from mgpp.data.augment import SampleAugmentation

    ds = SampleDataset(index, CAMS, transform=SampleAugmentation(seed=2))
    k = len(ds) // 2
    a, b = ds[(k, 7)], ds[(k, 7)]  # the second call would differ under the call-count scheme
    assert a["draw"] == 7
    assert np.array_equal(a["augmentation"], b["augmentation"])
    assert not np.array_equal(a["augmentation"], ds[(k, 8)]["augmentation"])
    fresh = SampleDataset(index, CAMS, transform=SampleAugmentation(seed=2))
    assert np.array_equal(fresh[(k, 7)]["augmentation"], a["augmentation"])
    assert np.array_equal(ds[k]["obs"]["front"]["rgb"], a["obs"]["front"]["rgb"])  # same sample


def test_current_pose_is_the_start_frame_pose(datasets, index):
    s = index.samples[len(index) // 2]
    rec = read_episode(Path(s.file), load_images=False)
    item = SampleDataset(index, CAMS)[len(index) // 2]
    assert np.array_equal(item["pose"]["pos"], rec.dense["eef_pos"][s.start_step])
    assert np.array_equal(item["pose"]["quat"], rec.dense["eef_quat"][s.start_step])


def test_runs_of_near_duplicate_keyframes_become_one_action_step(make_record):
    rec = make_record(t=40)
    rec.keyframes = np.array([8, 12, 15, 20, 30, 35, 39])
    d = rec.dense
    d["eef_quat"][:] = [1.0, 0.0, 0.0, 0.0]
    d["gripper_open"][:] = 1.0
    d["gripper_open"][15:30] = 0.0  # both grippers close at 15, open at 30
    d["eef_pos"][:] = 0.0
    d["eef_pos"][12] = [0.004, 0.0, 0.0]  # 8, 12: a pause 4 mm apart -> one step (the settled 12)
    d["eef_pos"][20] = [0.0, 0.0, 0.005]  # 15 (gripper change) and 20: same pose, same gripper -> 20
    d["eef_pos"][35:] = [0.0, 0.0, 0.10]  # 30 opens; 35, 39: lifted -> 39
    assert keyframe_runs(rec) == [(8, 12), (15, 20), (30, 30), (35, 39)]
    assert action_keyframes(rec).tolist() == [12, 20, 30, 39]
    assert action_keyframes(rec, pos_m=0).tolist() == rec.keyframes.tolist()  # PerAct2's raw keyframes
    # a frame inside a run already holds its pose: it targets the next run, never "stay"
    rec.frame_index = np.array([0, 8, 10, 12, 15, 20, 30, 35, 39])
    targets = {s.start_step: (s.next_step, s.actions_taken) for s in episode_samples(Path("x.h5"), rec)}
    assert targets == {0: (12, 0), 8: (20, 1), 10: (20, 1), 12: (20, 1), 15: (30, 2), 20: (30, 2),
                       30: (39, 3)}  # fmt: skip
    d["eef_quat"][12] = Rotation.from_euler("z", 10, degrees=True).as_quat()  # turned: a real move
    assert action_keyframes(rec).tolist() == [8, 12, 20, 30, 39]
    # a slow drift is measured from the run's first keyframe, so it cannot chain past the tolerance
    rec.keyframes = np.array([8, 12, 16])
    d["eef_quat"][:] = [1.0, 0.0, 0.0, 0.0]
    d["gripper_open"][:] = 1.0
    d["eef_pos"][8], d["eef_pos"][12], d["eef_pos"][16] = [0, 0, 0], [0.007, 0, 0], [0.014, 0, 0]
    assert action_keyframes(rec).tolist() == [12, 16]


def test_nan_depth_warns_once_naming_file_and_camera(datasets, tmp_path, caplog):
    import shutil

    import h5py

    d = tmp_path / "nan"
    shutil.copytree(datasets[0], d)
    path = d / "episodes" / "episode_000000.h5"
    with h5py.File(path, "r+") as h5:  # rewrite the depth stack with one NaN in every stored frame
        depth = h5["frames/front/depth"][()]
        depth[:, 3, 4] = np.nan
        del h5["frames/front/depth"]
        h5["frames/front/depth"] = depth
    index = build_samples(d, CAMS)
    ds = SampleDataset(index, CAMS)
    with caplog.at_level("WARNING", logger="mgpp.data.samples"):
        for i in range(min(3, len(index))):
            ds[i]
    lines = [r.getMessage() for r in caplog.records if "non-finite depth" in r.getMessage()]
    assert len(lines) == 1 and str(path.resolve()) in lines[0] and "camera front" in lines[0]


def test_skip_actuating_drops_exactly_the_frames_inside_a_gripper_actuation(tmp_path):
    from mgpp.data.samples import actuating_steps, episode_samples, keyframe_runs

    collect(
        CollectConfig("bimanual_lift_tray", 1, tmp_path, resolution=16, cameras=("front",), progress=False)
    )
    path = tmp_path / load_manifest(tmp_path)["episodes"][0]["file"]
    rec = read_episode(path, load_images=False)
    grip = rec.dense["gripper_open"] > 0.5
    inside = actuating_steps(rec, keyframe_runs(rec))
    # the grasp: the command has flipped to closed while the fingers are still (nearly) open
    assert inside and all(not grip[t].any() for t in inside)
    first = min(inside)
    assert grip[first - 1].all() and np.allclose(
        rec.dense["finger_joints"][first], rec.dense["finger_joints"][first - 1], atol=2e-3
    )
    every = episode_samples(path, rec)
    kept = episode_samples(path, rec, skip_actuating=True)
    assert {s.start_step for s in every} - {s.start_step for s in kept} == inside & set(
        rec.frame_index.tolist()
    )
    assert len(kept) < len(every)


def test_retarget_settled_moves_exactly_the_settled_start_frames_one_keyframe_on(tmp_path):
    from mgpp.data.samples import episode_samples, keyframe_runs, settled_on

    collect(
        CollectConfig("bimanual_lift_tray", 1, tmp_path, resolution=16, cameras=("front",), progress=False)
    )
    path = tmp_path / load_manifest(tmp_path)["episodes"][0]["file"]
    rec = read_episode(path, load_images=False)
    grid = (SCENE_BOUNDS, 50)
    lasts = [last for _, last in keyframe_runs(rec)]
    plain = {s.start_step: s for s in episode_samples(path, rec)}
    moved = {s.start_step: s for s in episode_samples(path, rec, retarget_grid=grid)}
    settled = {t for t, s in plain.items() if settled_on(rec, t, s.next_step, grid)}
    assert settled, "a lift_tray demo stores frames while the arms settle onto a keyframe"
    assert not any(settled_on(rec, t, s.next_step, grid) for t, s in moved.items())
    for t, s in plain.items():
        if t not in settled:
            assert moved[t] == s  # untouched
        elif t in moved:  # one run on (or more, while still settled), the time feature counting it
            assert lasts.index(moved[t].next_step) > lasts.index(s.next_step)
            assert moved[t].actions_taken == s.actions_taken + lasts.index(moved[t].next_step) - lasts.index(
                s.next_step
            )
    # the rule's own definition: the gripper differs -> never settled, whatever the distance
    a = sorted(settled)[0]
    b = plain[a].next_step
    assert settled_on(rec, a, b, grid)
    rec.dense["gripper_open"][b] = 1.0 - rec.dense["gripper_open"][a]
    assert not settled_on(rec, a, b, grid)


def test_in_place_marks_the_arms_that_flip_their_gripper_within_a_voxel_of_where_they_are(index):
    """`PolicyConfig.in_place_head`'s label, recomputed from each episode's own record."""
    size = 50
    ds = SampleDataset(index, CAMS, voxel_size=size)
    cell = (np.array(SCENE_BOUNDS[3:]) - np.array(SCENE_BOUNDS[:3])) / size
    counts = Counter()
    for k, s in enumerate(index.samples):
        rec = read_episode(Path(s.file), load_images=False)
        here = np.floor((rec.dense["eef_pos"][s.start_step] - SCENE_BOUNDS[:3]) / cell)
        there = ds[k]["target"]["trans_index"]
        flips = (rec.dense["gripper_open"][s.start_step] > 0.5) != (
            rec.dense["gripper_open"][s.next_step] > 0.5
        )
        want = flips & (np.abs(there - here).max(-1) <= 1)
        assert np.array_equal(ds[k]["target"]["in_place"], want.astype(np.int64)), (s, here, there)
        counts.update(zip(flips.tolist(), want.tolist(), strict=True))
    assert counts[(True, True)] > 0 and counts[(False, False)] > 0, counts  # both labels occur
