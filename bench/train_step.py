"""Training-step speed and peak memory per method and preset, on real samples (six cameras at 128x128).

A step = build_inputs (back-projection, voxel grid, cached language) + forward + backward + the optimizer
step the trainer makes (`mgpp.train.trainer.make_optimizer`: AdamW with its parameter groups by default,
--optimizer lamb for upstream's), batch 1 (upstream's per-GPU batch), with every loss on (warm-ups set to 0). Each (method, preset) runs in its own
process so the peak resident memory is that configuration's alone. Data loading is measured separately
by bench/samples.py (workers overlap it with the step).

.venv/bin/python bench/train_step.py [--methods ...] [--paper-methods mgpp peract2] [--steps 5] [--optimizer lamb]
    [--malloc kept default] [--precision fp32 bf16]

--precision bf16 times `mgpp train --precision bf16`'s step: the forward under a bfloat16 autocast, the
backward and optimizer outside it, as the trainer runs them.

Page faults per step are printed beside the time: the allocator's effect (mgpp/allocator.py) without the
noise of a shared host's wall clock.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _machine import machine
from mgpp.allocator import DISABLE_ENV


def one(data: str, method: str, preset: str, steps: int, warmup: int, optimizer: str, precision: str) -> dict:
    import torch

    from mgpp.allocator import keep_freed_memory

    malloc = keep_freed_memory()  # as every mgpp command does (MGPP_DEFAULT_MALLOC=1: glibc's defaults)

    from mgpp.data.augment import SampleAugmentation
    from mgpp.data.samples import SampleDataset, build_samples, collate
    from mgpp.models.configuration_mgpp import make_config
    from mgpp.models.inputs import build_inputs
    from mgpp.models.language import LanguageEncoder
    from mgpp.models.modeling_mgpp import MGPPAgent
    from mgpp.sim.types import CAMERAS
    from mgpp.train.trainer import TrainConfig, make_optimizer

    cfg = make_config(method, preset)
    cfg.loss.pred_warmup_steps = cfg.loss.task_warmup_steps = 0
    ds = SampleDataset(
        build_samples([data], CAMERAS), CAMERAS, cfg.inputs.voxel_size, transform=SampleAugmentation(seed=0)
    )
    language = LanguageEncoder()
    agent = MGPPAgent(cfg)
    opt = make_optimizer(agent, TrainConfig(optimizer=optimizer))
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    times, faults = [], 0
    for step in range(warmup + steps):
        flt = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        raw = collate([ds[step % len(ds)]])
        t = time.perf_counter()
        batch = build_inputs(raw, cfg.inputs, language)
        with torch.autocast("cpu", torch.bfloat16, enabled=precision == "bf16"):
            loss, _ = agent(batch, step)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step >= warmup:
            times.append(time.perf_counter() - t)
            faults += resource.getrusage(resource.RUSAGE_SELF).ru_minflt - flt
    return {
        "method": method,
        "preset": preset,
        "params_m": sum(p.numel() for p in agent.parameters()) / 1e6,
        "s_per_step": statistics.median(times),
        "min_s": min(times),
        "steps": len(times),
        "faults_per_step": faults / max(len(times), 1),  # minor page faults (fresh pages zeroed by the OS)
        "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6,
        "rss_before_gb": rss0 / 1e6,
        "threads": torch.get_num_threads(),
        "optimizer": optimizer,
        "precision": precision,
        "malloc": f"kept (mmap threshold {malloc >> 20} MiB)" if malloc else "glibc default",
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--methods", nargs="+", default=["peract2", "gs", "manigaussian", "task_gs", "mgpp"])
    ap.add_argument(
        "--paper-methods", nargs="*", default=["peract2", "mgpp"], help="also at the paper preset"
    )
    ap.add_argument("--steps", type=int, default=5, help="timed steps at the cpu preset (after 2 warm-up)")
    ap.add_argument("--paper-steps", type=int, default=1, help="timed steps at the paper preset (after 1)")
    ap.add_argument("--task", default="bimanual_lift_tray")
    ap.add_argument(
        "--optimizer", default="adamw", choices=["adamw", "lamb"], help="as `mgpp train` (default adamw)"
    )
    ap.add_argument(
        "--malloc",
        nargs="+",
        default=["kept"],
        choices=["kept", "default"],
        help="allocator settings to time: kept (mgpp's, mgpp/allocator.py) and/or glibc's default",
    )
    ap.add_argument(
        "--precision",
        nargs="+",
        default=["fp32"],
        choices=["fp32", "bf16"],
        help="as `mgpp train` (default fp32)",
    )
    ap.add_argument(
        "--_one", nargs=6, help=argparse.SUPPRESS
    )  # child: data method preset steps warmup precision
    args = ap.parse_args()
    if args._one:
        data, method, preset, steps, warmup, precision = args._one
        print(json.dumps(one(data, method, preset, int(steps), int(warmup), args.optimizer, precision)))
        return
    from mgpp.data.collect import CollectConfig, collect  # also selects the GL backend (MUJOCO_GL)

    print(f"machine: {machine()}; optimizer: {args.optimizer} (the trainer's make_optimizer)")

    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / args.task
        collect(CollectConfig(args.task, 1, data, resolution=128, progress=False))
        runs = [(m, "cpu", args.steps, 2) for m in args.methods]
        runs += [(m, "paper", args.paper_steps, 1) for m in args.paper_methods]
        print(
            "method        preset  precision  params   s/step (median, min)   peak RSS   faults/step   malloc"
        )
        for (method, preset, steps, warmup), malloc, precision in itertools.product(
            runs, args.malloc, args.precision
        ):
            cmd = [sys.executable, __file__, "--_one", str(data), method, preset, str(steps), str(warmup),
                   precision, "--optimizer", args.optimizer]  # fmt: skip
            env = {**os.environ, DISABLE_ENV: "1" if malloc == "default" else "0"}
            res = subprocess.run(cmd, capture_output=True, text=True, env=env)
            if res.returncode:
                print(
                    f"{method:13s} {preset:6s}  {precision:9s}  failed: {res.stderr.strip().splitlines()[-1]}"
                )
                continue
            r = json.loads(res.stdout.strip().splitlines()[-1])
            print(
                f"{method:13s} {preset:6s}  {precision:9s}  {r['params_m']:5.1f}M   {r['s_per_step']:6.2f} s ({r['min_s']:.2f})"
                f"  x{r['steps']}   {r['peak_rss_gb']:5.2f} GB   {r['faults_per_step']:9.0f}   ({r['threads']} threads)"
                f"   {r['malloc']}"
            )


if __name__ == "__main__":
    main()
