"""An expert's success and its discretized replay's, seed by seed, without writing a dataset.

For each seed: run the task's expert (images of one tiny camera only), then send its keyframe actions
through the policy's representation (`mgpp replay --discretize`'s path) from the same seed. Prints the
seeds where either fails and both rates: the quick loop for making an expert's demos robust to a voxel
of error before `mgpp collect` writes them.

    .venv/bin/python docs/scripts/expert_margin.py --task bimanual_put_bottle_in_fridge --seeds 0 20
    .venv/bin/python docs/scripts/expert_margin.py --task bimanual_put_bottle_in_fridge --only 8 27 34
"""

from __future__ import annotations

import argparse
import time

from mgpp.data.collect import record_episode
from mgpp.eval.replay import ReplayConfig, replay_episode
from mgpp.sim.env import BimanualEnv


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, help="task name (`mgpp tasks`)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 20], help="FIRST STOP (seeds FIRST..STOP-1)")
    p.add_argument("--only", type=int, nargs="+", help="these seeds instead")
    p.add_argument("--voxel-size", type=int, default=50, help="grid side (default 50, the cpu preset)")
    args = p.parse_args()
    env = BimanualEnv(args.task, resolution=16, cameras=["front"])
    cfg = ReplayConfig([], "unused", discretize=True, voxel_size=args.voxel_size)
    experts = replays = 0
    t0 = time.perf_counter()
    seeds = args.only or range(*args.seeds)
    for seed in seeds:
        rec, error = record_episode(env, seed)
        if not rec.success:
            print(f"seed {seed}: expert failed ({error or 'no success'})")
            continue
        experts += 1
        ep = replay_episode(env, rec, cfg)
        replays += ep.success
        if not ep.success:
            print(f"seed {seed}: discretized replay failed after {ep.steps} steps ({ep.failure})")
    n = len(seeds)
    print(
        f"{args.task}: expert {experts}/{n}, discretized replay {replays}/{experts} of its demos "
        f"({time.perf_counter() - t0:.0f} s)"
    )
    env.close()


if __name__ == "__main__":
    main()
