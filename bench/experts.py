"""Expert quality and collection throughput per task.

    .venv/bin/python bench/experts.py [--seeds 50] [--task T ...] [--collect 3]

Success rate of each scripted expert over seeds 0..N-1 (no rendering), and demos per minute of a real
`mgpp collect` run (six cameras at 128x128 written to a temporary folder).
"""

import argparse
import tempfile
import time
from pathlib import Path

from _machine import machine
from mgpp.data.collect import CollectConfig, collect
from mgpp.sim.env import BimanualEnv
from mgpp.sim.experts import run_expert
from mgpp.sim.tasks import task_names


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", nargs="+", default=task_names())
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument(
        "--collect", type=int, default=3, help="demos to collect per task for demos/minute (0: skip)"
    )
    ap.add_argument("--resolution", type=int, default=128)
    args = ap.parse_args()
    print(f"machine: {machine()}")
    print(f"{'task':32s} {'success':>9s} {'s/episode':>10s} {'demos/min':>10s}  failures")
    for task in args.task:
        env = BimanualEnv(task, resolution=32, cameras=["front"])
        ok, failures, t0 = 0, {}, time.perf_counter()
        for seed in range(args.seeds):
            env.reset(seed=seed, images=False)
            run = run_expert(env)
            ok += run.success
            if not run.success:
                failures[seed] = run.error or "success condition not met"
        per_episode = (time.perf_counter() - t0) / args.seeds
        env.close()
        rate = ""
        if args.collect:
            with tempfile.TemporaryDirectory() as tmp:
                t = time.perf_counter()
                cfg = CollectConfig(task, args.collect, Path(tmp), resolution=args.resolution, progress=False)
                collect(cfg)
                rate = f"{60 * args.collect / (time.perf_counter() - t):.1f}"
        fail_text = "; ".join(f"seed {s}: {e}" for s, e in list(failures.items())[:3])
        print(f"{task:32s} {100 * ok / args.seeds:8.0f}% {per_episode:10.1f} {rate:>10s}  {fail_text}")


if __name__ == "__main__":
    main()
