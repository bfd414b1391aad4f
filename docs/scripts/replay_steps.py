"""Where a demo's discretized replay fails: each keyframe step's reach error and discretization shift.

For the chosen seeds of a dataset folder, replay the stored keyframe actions and their bin-centre
versions (as `mgpp replay --discretize` does) and print, per step of the discretized replay, how far each
arm stopped from its target, how far discretization moved each target, and the left and right targets
(stored -> sent) with the gripper commands. A replay that fails with the stored actions too is the
expert's; one that fails only discretized names the step and the arm the grid hurts.

    .venv/bin/python docs/scripts/replay_steps.py --data data/ten/put_bottle_in_fridge --seeds 8 27
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mgpp.data.dataset import load_manifest
from mgpp.data.episode import read_episode
from mgpp.data.replayed import replay_actions
from mgpp.eval.replay import ReplayConfig, replay_episode
from mgpp.sim.env import BimanualEnv
from mgpp.sim.types import ARMS


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="dataset folder (one task)")
    p.add_argument("--seeds", type=int, nargs="+", required=True, help="episode seeds to replay")
    p.add_argument("--voxel-size", type=int, default=50, help="grid side (default 50, the cpu preset)")
    args = p.parse_args()
    folder = Path(args.data)
    manifest = load_manifest(folder)
    env = BimanualEnv(manifest["task"], resolution=32, cameras=["front"])
    for entry in manifest["episodes"]:
        rec = read_episode(folder / entry["file"], load_images=False)
        if int(rec.seed) not in args.seeds:
            continue
        cfg = ReplayConfig([str(folder)], "unused", voxel_size=args.voxel_size)
        for discretize in (False, True):
            cfg.discretize = discretize
            ep = replay_episode(env, rec, cfg)
            kind = "discretized" if discretize else "stored"
            print(
                f"seed {rec.seed}, {kind}: success {ep.success} after {ep.steps} steps ({ep.failure or 'no error'})"
            )
        stored = replay_actions(rec, False, args.voxel_size, cfg.bounds, cfg.merge_pos_m)
        sent = replay_actions(rec, True, args.voxel_size, cfg.bounds, cfg.merge_pos_m)
        for k, (err, shift) in enumerate(zip(ep.pos_error_cm, ep.target_shift_cm, strict=True)):
            arms = "; ".join(
                f"{arm} {np.round(stored[k].arms[arm].pos, 3)} -> {np.round(sent[k].arms[arm].pos, 3)} "
                f"open {sent[k].arms[arm].gripper_open:.0f}, stopped {err[arm]:.1f} cm, shifted {shift[arm]:.1f} cm"
                for arm in ARMS
            )
            print(f"  step {k}: {arms}")
    env.close()


if __name__ == "__main__":
    main()
