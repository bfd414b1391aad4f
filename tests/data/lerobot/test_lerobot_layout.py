"""The LeRobot layout's pieces on synthetic episodes: the state and action vectors, statistics, features."""

import numpy as np

from mgpp.data.lerobot import layout as L


def test_state_packs_both_arms_and_unpacks_exactly(make_record):
    rec = make_record(t=23)
    state = L.pack_state(rec.dense)
    assert state.shape == (23, 48) and state.dtype == np.float32 and len(L.state_names()) == 48
    back = L.unpack_state(state)
    for k, v in back.items():
        assert v.shape == rec.dense[k].shape and np.array_equal(v, rec.dense[k]), k
    # the names say where each value sits: the left arm's eef z is its dense eef_pos[:, 1, 2]
    assert np.array_equal(state[:, L.state_names().index("left_eef_z")], rec.dense["eef_pos"][:, 1, 2])
    assert np.array_equal(state[:, L.state_names().index("right_joint_6")], rec.dense["joint_pos"][:, 0, 6])


def test_action_of_a_frame_is_the_next_ticks_move_and_gripper_command(make_record):
    rec = make_record(t=40)  # waypoints end at steps 10, 15, 30, 39
    a = L.commanded_actions(rec).reshape(40, 2, 8)
    w = rec.waypoints
    move_of_frame = [0] * 10 + [1] * 5 + [2] * 15 + [3] * 10  # frame t: tick t+1; the last repeats
    for t, m in enumerate(move_of_frame):
        assert np.array_equal(a[t, :, :3], w["arm_pos"][m]) and np.array_equal(
            a[t, :, 3:7], w["arm_quat"][m]
        ), t
        assert np.array_equal(a[t, :, 7], rec.dense["gripper_open"][min(t + 1, 39)]), t
    assert L.action_names()[7] == "right_gripper_open" and len(L.action_names()) == 16


def test_action_without_waypoints_holds_the_pose(make_record):
    rec = make_record(t=5)
    rec.waypoints = {k: v[:0] for k, v in rec.waypoints.items()}
    a = L.commanded_actions(rec).reshape(5, 2, 8)
    assert np.array_equal(a[:4, :, :3], rec.dense["eef_pos"][1:]) and np.array_equal(a[4], a[3])


def test_pooled_statistics_equal_those_of_all_frames():
    rng = np.random.default_rng(0)
    parts = [rng.normal(i, 1 + i, size=(n, 3)) for i, n in enumerate((5, 17, 40))]
    agg = L.aggregate_stats([{"x": {k: v.tolist() for k, v in L.feature_stats(p).items()}} for p in parts])[
        "x"
    ]
    whole = L.feature_stats(np.concatenate(parts))
    for k in ("min", "max", "mean", "std", "count"):
        assert np.allclose(agg[k], whole[k]), k
    images = L.image_stats(rng.integers(0, 256, size=(4, 6, 6, 3), dtype=np.uint8))
    assert images["mean"].shape == (3, 1, 1) and images["count"].tolist() == [4]
    assert images["min"].min() >= 0 and images["max"].max() <= 1


def test_features_name_every_camera_and_only_lerobot_conventions_under_observation():
    feats = L.features(["front", "wrist_left"], 32, 63, {"video.codec": "av1"})
    assert not [k for k in feats if "/" in k]  # LeRobot refuses '/' in feature names
    assert set(L.DEFAULT_FEATURES) <= set(feats)
    assert feats["observation.images.wrist_left"]["dtype"] == "video"
    assert feats["observation.images.front"]["shape"] == [32, 32, 3]
    assert feats["depth.front"] == {"dtype": "float32", "shape": [32, 32], "names": ["height", "width"]}
    assert feats["mask.wrist_left"]["dtype"] == "int16" and feats["mgpp.sim_state"]["shape"] == [63]
    # LeRobot's policy factory makes every observation.* feature an input: only state and images are
    observation = sorted(k for k in feats if k.startswith("observation."))
    assert observation == ["observation.images.front", "observation.images.wrist_left", "observation.state"]
    assert "mgpp.sim_state" not in L.features(["front"], 32, 0, {})
    assert L.video_path(1234, "front") == "videos/observation.images.front/chunk-001/file-234.mp4"
