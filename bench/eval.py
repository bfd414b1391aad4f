"""Seconds per evaluation episode, split into policy inference, simulation and rendering.

Inference = model inputs (back-projection, voxel grid, cached language) + the policy's forward and argmax
decoding; simulation = the keyframe executor (physics + OSC control); rendering = the six camera images
the policy needs after every keyframe step (and video frames when --video). Figures per episode and per
keyframe step, one worker process, seeds 2000.. (never training seeds).

.venv/bin/python bench/eval.py [--checkpoint runs/quickstart/train] [--task bimanual_lift_tray] [--episodes 5]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from _machine import machine


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--checkpoint", default="runs/quickstart/train", help="run or checkpoint (train one first)"
    )
    ap.add_argument("--task", default="bimanual_lift_tray")
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--max-steps", type=int, default=25)
    ap.add_argument("--video", action="store_true", help="also record front-camera videos")
    args = ap.parse_args()
    if not Path(args.checkpoint).exists():
        raise SystemExit(f"{args.checkpoint}: no such run; `make demo` (or mgpp train) makes one")
    from mgpp.eval.rollout import EvalConfig, evaluate
    from mgpp.sim.gl import select_gl_backend

    select_gl_backend()
    print(f"machine: {machine()}")
    with tempfile.TemporaryDirectory() as tmp:
        cfg = EvalConfig(args.checkpoint, [args.task], tmp, episodes=args.episodes, start_seed=2000,
                         max_steps=args.max_steps, video=args.video)  # fmt: skip
        info = evaluate(cfg, progress=False)
    eps = info["per_episode"]
    steps = sum(e["steps"] for e in eps)
    print(f"checkpoint {info['checkpoint']} ({info['method']}, step {info['step']}), {args.task}")
    print(f"{len(eps)} episodes, {steps} keyframe steps, success {info['aggregated']['pc_success']:.0f}%")
    for key in ("seconds", "inference_s", "simulation_s", "rendering_s"):
        per_ep = [e[key] for e in eps]
        print(
            f"{key:13s} per episode: median {statistics.median(per_ep):6.2f} s, mean {statistics.mean(per_ep):6.2f} s"
            f" | per keyframe step: {sum(per_ep) / max(steps, 1):.3f} s"
        )


if __name__ == "__main__":
    main()
