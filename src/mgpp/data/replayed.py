"""Demos replayed through the keyframe executor: the states a closed-loop policy is actually in.

A stored demo's frames are the expert's continuous path. A policy that predicts the right bins is sent
to bin centres instead, and the executor settles there up to 4 mm off, so at its k-th observation the
arms stand up to ~1.5 cm from the demo's k-th keyframe. Measured on lift_tray (docs/experiments.md, run
BD): a multi-task policy closed both grippers in place from 49/50 stored handle frames but from only
26/50 executor-reached ones, with the images, not the arm states, carrying the difference. Recording
the replay as an episode of its own gives training samples from exactly those states.

`replay_actions` turns a demo's action keyframes into the BimanualActions a replay sends (discretized
or as stored); `run_replay` sends them one keyframe step at a time, as `mgpp eval` does, and reports
the run in the scripted expert's terms so collection can record it like any demo.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from mgpp.data.samples import MERGE_POS_M, action_keyframes, keyframe_action
from mgpp.geometry.discretize import clip_to_bounds, continuous_arm, discretize_arm
from mgpp.sim.types import ARMS, ArmAction, BimanualAction


def replay_actions(
    rec: Any, discretize: bool, voxel_size: int, bounds: Sequence[float], merge_pos_m: float = MERGE_POS_M
) -> list[BimanualAction]:
    """The BimanualActions a replay sends for episode record ``rec``, one per action keyframe.

    ``discretize``: through the policy's representation (voxel index at ``voxel_size`` in ``bounds``,
    Euler bins, 0/1 flags), decoded at bin centres and clipped into the workspace exactly as
    `mgpp.models.decoding.decode_actions` decodes a prediction."""
    from mgpp.sim.executor import WORKSPACE_BOUNDS

    out = []
    for step in action_keyframes(rec, merge_pos_m).tolist():
        a = keyframe_action(rec, int(step))
        arms = {}
        for j, arm in enumerate(ARMS):
            act = ArmAction(
                np.asarray(a["pos"][j], np.float64),
                np.asarray(a["quat"][j], np.float64),
                float(a["gripper_open"][j]),
                float(a["ignore_collisions"][j]),
            )
            if discretize:
                act = continuous_arm(discretize_arm(act, bounds, voxel_size), bounds, voxel_size)
                act.pos = clip_to_bounds(act.pos, WORKSPACE_BOUNDS)
            arms[arm] = act
        out.append(BimanualAction(arms))
    return out


def run_replay(
    env: Any, actions: Sequence[BimanualAction], on_control_step: Callable[[], None] | None = None
):
    """Send ``actions`` to a `BimanualEnv` that was just reset, one keyframe step each (no images), until
    the task succeeds, the executor reports an error, or they run out. Returns an `ExpertRun` whose
    waypoints are the actions sent and whose reached_steps are where the executor observed again."""
    from mgpp.sim.experts import ExpertRun, waypoint

    run = ExpertRun(success=False)
    for k, action in enumerate(actions):
        res = env.step(action, on_control_step=on_control_step, images=False)
        run.waypoints.append(waypoint(action.arms["right"], action.arms["left"], "both", f"keyframe {k}"))
        run.results.append(res)
        run.reached_steps.append(env.t)
        if res.error:
            run.error = f"keyframe action {k}: {res.error}"
            break
        if res.success:
            break
    run.success = run.error is None and env.success()
    if run.error is None and not run.success:
        run.error = f"no success after all {len(actions)} keyframe actions"
    return run
