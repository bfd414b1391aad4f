"""Keyframe discovery on a dense bimanual trajectory (PerAct2's heuristic) and the stored-frame schedule.

An expert demo's keyframes follow PerAct2's ``_keypoint_discovery_bimanual`` (the ``max(0, i - k)``
clipped variant) exactly: gripper changes and pauses of both arms. On our executor's trajectories it also
fires on pauses that decide nothing (an arm converging, the fingers closing, an arm stalled against what it
presses), which `mgpp.data.samples.keyframe_runs` merges into one action step. Keyframes at the expert's
waypoint ends alone (`waypoint_keyframes`, what a replay through the executor stores) were tried for expert
demos and lost: lift_tray at the quickstart's recipe 16% and 36% on 25 dev episodes against this rule's 44%
and 76% (two training seeds each, docs/experiments.md, "Issue 45").
"""

from __future__ import annotations

import numpy as np

STOP_BUFFER = 4  # PerAct2: after a stop, the next 4 frames cannot be stops


def _both_stopped(gripper_open: np.ndarray, joint_vel: np.ndarray, i: int, thresh: float) -> bool:
    """Both arms at rest at frame i, with neither gripper changing around it (PerAct2 ``_is_stopped_*``)."""
    t = len(gripper_open)
    if i >= t - 2:  # PerAct2 requires i < T - 2: neither the second-to-last nor the last frame
        return False
    window = gripper_open[[max(0, i - 2), max(0, i - 1), i, i + 1]]  # [4, 2]
    gripper_constant = bool(np.all(window == window[2]))
    # np.allclose(v, 0, atol=thresh) in PerAct2, i.e. |v| <= thresh
    small_vel = bool(np.all(np.abs(joint_vel[i]) <= thresh))
    return gripper_constant and small_vel


def discover_keyframes(
    gripper_open: np.ndarray,  # [T, 2] per arm (right, left), 1 open / 0 closed
    joint_vel: np.ndarray,  # [T, 2, 7] arm joint velocities, rad/s
    stopped_thresh: float = 0.1,
) -> list[int]:
    """Control-step indices of the keyframes of one episode.

    Frame i > 0 is a keyframe when a gripper open state changes at i, when both arms are stopped (see
    ``_both_stopped``) and no stop was detected in the previous 4 frames, or when i is the last frame.
    As in PerAct2, a stop detected at frame 0 is not a keyframe but still starts the 4-frame buffer, so the
    earliest stop-keyframe after a stop at j is j + 5. If the last two keyframes are adjacent frames, the
    second-to-last is dropped (the final settle is one keyframe).
    """
    gripper_open = np.asarray(gripper_open)
    joint_vel = np.asarray(joint_vel)
    t = len(gripper_open)
    if gripper_open.shape != (t, 2) or joint_vel.shape != (t, 2, 7):
        raise ValueError(
            f"expected gripper_open [T, 2] and joint_vel [T, 2, 7],"
            f" got {gripper_open.shape} and {joint_vel.shape}"
        )
    keyframes: list[int] = []
    buffer = 0
    for i in range(t):
        stopped = buffer <= 0 and _both_stopped(gripper_open, joint_vel, i, stopped_thresh)
        buffer = STOP_BUFFER if stopped else buffer - 1
        changed = i > 0 and bool(np.any(gripper_open[i] != gripper_open[i - 1]))
        if i > 0 and (changed or stopped or i == t - 1):
            keyframes.append(i)
    if len(keyframes) > 1 and keyframes[-1] - 1 == keyframes[-2]:
        keyframes.pop(-2)
    return keyframes


def waypoint_keyframes(reached_steps) -> list[int]:
    """The control steps where a run's waypoints ended (step 0 is the start): a replay's keyframes."""
    return sorted({int(s) for s in reached_steps if s > 0})


def stored_frame_indices(num_frames: int, keyframes: list[int], every: int = 10) -> list[int]:
    """Control steps whose camera frames are stored: every ``every``-th step plus all keyframes."""
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    bad = [k for k in keyframes if not 0 <= k < num_frames]
    if bad:
        raise ValueError(f"keyframes {bad} outside [0, {num_frames})")
    return sorted(set(range(0, num_frames, every)) | {int(k) for k in keyframes})
