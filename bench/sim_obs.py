"""Simulator speed: seconds per six-camera observation, control steps per keyframe move, physics step.

.venv/bin/python bench/sim_obs.py [--resolution 128] [--repeats 20]
"""

import argparse
import statistics
import time

import numpy as np

from _machine import machine
from mgpp.sim.env import BimanualEnv
from mgpp.sim.experts import run_expert


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="bimanual_handover_item_easy")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--episodes", type=int, default=5, help="expert episodes for the per-move figures")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    for fast in (True, False):
        env = BimanualEnv(args.task, resolution=args.resolution, fast_render=fast)
        env.reset(seed=0, images=False)
        env.observe()  # warm-up: GL context, shaders
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            env.observe()
            times.append(time.perf_counter() - t)
        label = "decimated meshes" if fast else "full meshes"
        print(
            f"6-camera observation (rgb+depth+seg) at {args.resolution}x{args.resolution}, {label}: "
            f"median {statistics.median(times):.3f} s, min {min(times):.3f} s over {args.repeats}"
        )
        env.close()

    env = BimanualEnv(args.task, resolution=args.resolution)
    steps, seconds = [], 0.0
    for seed in range(args.episodes):
        env.reset(seed=seed, images=False)
        t = time.perf_counter()
        run = run_expert(env)
        seconds += time.perf_counter() - t
        steps += [r.control_steps for r in run.results]
    env.close()
    print(
        f"control steps per keyframe move ({args.task}, {args.episodes} expert episodes): "
        f"mean {np.mean(steps):.1f}, median {np.median(steps):.0f}, max {max(steps)}"
    )
    print(
        f"wall time per control step (physics + controller, no rendering): {1000 * seconds / sum(steps):.1f} ms"
    )


if __name__ == "__main__":
    main()
