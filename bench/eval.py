"""Seconds per evaluation keyframe step, split into policy inference, simulation and rendering, on this
checkout's path and on main's before the throughput work, side by side.

Main's path (3f6dbc0): robosuite's `env.step`, a segmentation pass the policy does not read, glibc's
malloc defaults. This checkout: `FastControl`, no segmentation pass, `mgpp.allocator`. Inference =
model inputs (back-projection, voxel grid, cached language) + the policy's forward and decoding;
simulation = the keyframe executor (physics + OSC control); rendering = the camera images the policy
needs after every keyframe step. Each path runs in a child process of its own (the allocator is
per process), one after the other, on the same agent, after one warm-up episode, from seeds 2000..
(never training seeds). The paths decode the same actions from the same images and reach the same
states (tests/sim/test_control.py, tests/sim/test_cameras_executor.py), so their episodes are the same;
only the time differs.

.venv/bin/python bench/eval.py [--checkpoint checkpoints/lift_tray_mgpp] [--task bimanual_lift_tray] [--episodes 8]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from _machine import machine

PATHS = {"this checkout": "this", "main (3f6dbc0)": "main"}


def one(args: argparse.Namespace, path: str) -> dict:
    """Time ``args.episodes`` episodes on one path (this process: the child of that path)."""
    from mgpp.allocator import keep_freed_memory
    from mgpp.sim.gl import select_gl_backend

    if path == "this":
        keep_freed_memory()  # as `mgpp eval` does
    select_gl_backend()
    import torch

    from mgpp.eval.rollout import load_agent, run_episode
    from mgpp.models.language import LanguageEncoder
    from mgpp.sim.env import BimanualEnv
    from mgpp.sim.types import CAMERAS

    class MainsEnv(BimanualEnv):
        """main's simulation and rendering: robosuite's env.step, masks rendered always."""

        def __init__(self, *a, **k):
            super().__init__(*a, fast_control=False, **k)

        def observe(self, cameras=None, segmentation=True):
            return super().observe(cameras, segmentation=True)

    agent, _, ckpt, step = load_agent(args.checkpoint)
    language = LanguageEncoder.from_config(agent.cfg.language, "cpu")
    env = (BimanualEnv if path == "this" else MainsEnv)(args.task, resolution=128, cameras=list(CAMERAS))
    run_episode(agent, language, env, 1999, 0, args.max_steps)  # warm-up: GL, numba, allocations
    eps = [run_episode(agent, language, env, 2000 + i, i, args.max_steps) for i in range(args.episodes)]
    env.close()
    steps = sum(e.steps for e in eps)
    keys = ("seconds", "inference_s", "simulation_s", "rendering_s")
    return {
        "checkpoint": str(ckpt),
        "step": step,
        "method": agent.cfg.method,
        "threads": torch.get_num_threads(),
        "steps": steps,
        "success": 100 * sum(e.success for e in eps) / len(eps),
        **{k: sum(getattr(e, k) for e in eps) / steps for k in keys},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="checkpoints/lift_tray_mgpp", help="run or checkpoint folder")
    ap.add_argument("--task", default="bimanual_lift_tray")
    ap.add_argument("--episodes", type=int, default=8, help="timed episodes per path")
    ap.add_argument("--max-steps", type=int, default=25)
    ap.add_argument("--no-baseline", action="store_true", help="time this checkout's path only")
    ap.add_argument("--_path", choices=list(PATHS.values()), help=argparse.SUPPRESS)  # child
    args = ap.parse_args()
    if not Path(args.checkpoint).exists():
        raise SystemExit(f"{args.checkpoint}: no such run; `make demo` (or mgpp train) makes one")
    if args._path:
        print(json.dumps(one(args, args._path)))
        return
    from mgpp.sim.gl import select_gl_backend

    select_gl_backend()  # the children inherit MUJOCO_GL; machine() names it
    print(f"machine: {machine()}")
    rows = {}
    for name, path in PATHS.items():
        if path == "main" and args.no_baseline:
            continue
        cmd = [sys.executable, __file__, "--_path", path, "--checkpoint", args.checkpoint, "--task", args.task,
               "--episodes", str(args.episodes), "--max-steps", str(args.max_steps)]  # fmt: skip
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode:
            raise SystemExit(f"{name}: failed: {res.stderr.strip()[-2000:]}")
        rows[name] = json.loads(res.stdout.strip().splitlines()[-1])
    first = next(iter(rows.values()))
    print(f"checkpoint {first['checkpoint']} ({first['method']}, step {first['step']}), {args.task}, "
          f"{args.episodes} episodes per path, torch threads {first['threads']}")  # fmt: skip
    print(f"{'path':16s} {'steps':>5s} {'success':>8s} {'total':>7s} {'inference':>10s} {'simulation':>11s} {'rendering':>10s}  (s per keyframe step)")  # fmt: skip
    for name, r in rows.items():
        print(f"{name:16s} {r['steps']:5d} {r['success']:7.0f}% {r['seconds']:7.3f} {r['inference_s']:10.3f} {r['simulation_s']:11.3f} {r['rendering_s']:10.3f}")  # fmt: skip
    if len(rows) == 2:
        print(
            f"speed-up per keyframe step: {rows['main (3f6dbc0)']['seconds'] / rows['this checkout']['seconds']:.2f}x"
        )


if __name__ == "__main__":
    main()
