"""Training-step time of the quickstart's agent with the cpu preset's Gaussians and with `sharp_gaussians`.

.venv/bin/python bench/sharp_gaussians_step.py --data data/lift_tray_train [--steps 20]

Both agents (mgpp, cpu preset, the in-place head; one of them through
`configuration_mgpp.sharp_gaussians`) step in turn in one process on the same samples, so a slow spell
of the host slows both alike and the ratio holds. A step = build_inputs + forward + backward + the
trainer's optimizer step, batch 1, past every warm-up (L_Pred and L_Task on). Data loading is not timed.
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace

import torch

from _machine import machine
from mgpp.data.samples import SampleDataset, build_samples, collate
from mgpp.models.configuration_mgpp import make_config, sharp_gaussians
from mgpp.models.inputs import build_inputs
from mgpp.models.language import LanguageEncoder
from mgpp.models.modeling_mgpp import MGPPAgent
from mgpp.train.trainer import TrainConfig, make_optimizer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a dataset folder of the quickstart's task")
    ap.add_argument("--steps", type=int, default=20, help="timed steps per agent (after 2 untimed)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    base = make_config("mgpp", "cpu")
    base = replace(base, policy=replace(base.policy, in_place_head=True))
    configs = {"preset Gaussians": base, "sharp_gaussians": sharp_gaussians(base)}
    language = LanguageEncoder(max_tokens=base.language.max_tokens)
    runs = {}
    for name, cfg in configs.items():
        agent = MGPPAgent(cfg).train()
        cams = cfg.cameras_needed
        ds = SampleDataset(build_samples([args.data], cams), cams, cfg.inputs.voxel_size, cfg.inputs.bounds,
                           classes=cfg.classes)  # fmt: skip
        runs[name] = (cfg, agent, make_optimizer(agent, TrainConfig(lr=1e-4)), ds, [])
    step0 = max(base.loss.pred_warmup_steps, base.loss.task_warmup_steps)
    for i in range(args.steps + 2):
        for cfg, agent, opt, ds, times in runs.values():
            t = time.perf_counter()
            batch = build_inputs(collate([ds[(37 * i) % len(ds)]]), cfg.inputs, language)
            loss, _ = agent(batch, step=step0 + i)
            opt.zero_grad()
            loss.backward()
            opt.step()
            if i >= 2:
                times.append(time.perf_counter() - t)
    print(f"machine: {machine()}")
    medians = {name: statistics.median(r[-1]) for name, r in runs.items()}
    for name, m in medians.items():
        print(f"{name:<18} median {m * 1000:6.0f} ms/step over {args.steps} steps")
    print(f"ratio: {medians['sharp_gaussians'] / medians['preset Gaussians']:.2f}x")


if __name__ == "__main__":
    main()
