from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from mgpp.data.keyframes import discover_keyframes, stored_frame_indices


def traj(t: int, moving: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Both grippers open, both arms moving at ``moving`` rad/s on every joint."""
    return np.ones((t, 2)), np.full((t, 2, 7), moving)


def peract2_reference(gripper_open: np.ndarray, joint_vel: np.ndarray, delta: float = 0.1) -> list[int]:
    """PerAct2's _keypoint_discovery_bimanual, line by line (the clipped max(0, i - k) variant)."""
    demo = [
        SimpleNamespace(
            right=SimpleNamespace(gripper_open=g[0], joint_velocities=v[0]),
            left=SimpleNamespace(gripper_open=g[1], joint_velocities=v[1]),
        )
        for g, v in zip(gripper_open, joint_vel, strict=True)
    ]

    def is_stopped(i, arm):
        obs = getattr(demo[i], arm)
        next_is_not_final = i == (len(demo) - 2)
        gripper_state_no_change = i < (len(demo) - 2) and (
            obs.gripper_open == getattr(demo[i + 1], arm).gripper_open
            and obs.gripper_open == getattr(demo[max(0, i - 1)], arm).gripper_open
            and getattr(demo[max(0, i - 2)], arm).gripper_open
            == getattr(demo[max(0, i - 1)], arm).gripper_open
        )
        small_delta = np.allclose(obs.joint_velocities, 0, atol=delta)
        return small_delta and (not next_is_not_final) and gripper_state_no_change

    keypoints = []
    right_prev, left_prev = demo[0].right.gripper_open, demo[0].left.gripper_open
    stopped_buffer = 0
    for i, obs in enumerate(demo):
        stopped = (stopped_buffer <= 0) and is_stopped(i, "right") and is_stopped(i, "left")
        stopped_buffer = 4 if stopped else stopped_buffer - 1
        last = i == (len(demo) - 1)
        changed = obs.right.gripper_open != right_prev or obs.left.gripper_open != left_prev
        if i != 0 and (changed or last or stopped):
            keypoints.append(i)
        right_prev, left_prev = obs.right.gripper_open, obs.left.gripper_open
    if len(keypoints) > 1 and (keypoints[-1] - 1) == keypoints[-2]:
        keypoints.pop(-2)
    return keypoints


def test_gripper_change_of_either_arm_is_a_keyframe():
    g, v = traj(30)
    g[10:, 0] = 0  # right closes at 10
    g[20:, 1] = 0  # left closes at 20
    assert discover_keyframes(g, v) == [10, 20, 29]


def test_both_arms_stopped_gives_keyframes_spaced_by_the_buffer():
    g, v = traj(40)
    v[10:20] = 0.0  # both at rest for frames 10..19
    # a stop at 10 blocks 11..14 (buffer of 4), so the next stop is 15; 20 moves again
    assert discover_keyframes(g, v) == [10, 15, 39]


def test_one_arm_moving_prevents_a_stop_keyframe():
    g, v = traj(40)
    v[10:20, 0] = 0.0  # right at rest, left still moving
    v[10:20, 1, 3] = 0.5
    assert discover_keyframes(g, v) == [39]


def test_stop_at_frame_zero_is_not_a_keyframe_but_arms_the_buffer():
    g, v = traj(30)
    v[:10] = 0.0  # the robots start at rest
    assert discover_keyframes(g, v) == [5, 29]


def test_stop_needs_constant_grippers_around_it():
    g, v = traj(40)
    v[5:25] = 0.0  # both rest for frames 5..24
    g[11:, 1] = 0  # left closes at 11 while both rest
    # stop at 5 blocks 6..9; 10 sees the change at 11 (i + 1), 11 is a change, 12 sees it at i - 1,
    # 13's window 11..14 is constant: stop, then 18 and 23 after the buffer
    assert discover_keyframes(g, v) == [5, 11, 13, 18, 23, 39]


@pytest.mark.parametrize(("vel", "stops"), [(0.1, True), (0.1001, False)])
def test_stop_threshold_is_inclusive_like_allclose(vel, stops):
    g, v = traj(30)
    v[10:12] = vel
    assert discover_keyframes(g, v) == ([10, 29] if stops else [29])


def test_last_frame_is_always_a_keyframe():
    g, v = traj(17)
    assert discover_keyframes(g, v) == [16]


def test_last_two_consecutive_keyframes_collapse():
    g, v = traj(20)
    g[18:, 0] = 0  # change at 18, the frame before the last
    assert discover_keyframes(g, v) == [19]
    g, v = traj(20)
    g[17:, 0] = 0  # two frames before the last: kept
    assert discover_keyframes(g, v) == [17, 19]


def test_matches_peract2_reference_on_random_trajectories():
    rng = np.random.default_rng(0)
    for _ in range(200):
        t = int(rng.integers(3, 80))
        # piecewise-constant grippers and stop segments, so every rule fires now and then
        g = np.cumsum(rng.random((t, 2)) < 0.08, axis=0) % 2
        v = rng.normal(scale=0.5, size=(t, 2, 7))
        rest = np.repeat(rng.random((t // 4 + 1, 2)) < 0.5, 4, axis=0)[:t]
        v[rest] *= 0.01
        assert discover_keyframes(g, v) == peract2_reference(g, v), (g.tolist(), rest.tolist())


def test_rejects_bad_shapes():
    with pytest.raises(ValueError, match="joint_vel"):
        discover_keyframes(np.ones((5, 2)), np.zeros((5, 7)))


def test_stored_frame_indices_is_union_of_schedule_and_keyframes():
    assert stored_frame_indices(25, [7, 20, 24]) == [0, 7, 10, 20, 24]
    assert stored_frame_indices(5, [4], every=2) == [0, 2, 4]
    with pytest.raises(ValueError, match="outside"):
        stored_frame_indices(5, [5])
