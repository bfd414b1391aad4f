"""Where the time goes: a profiler's top entries for a simulation keyframe step, an inference forward
and a training step (docs/performance.md quotes these).

    .venv/bin/python bench/profiles.py sim   [--task bimanual_lift_tray] [--robosuite-step]   # cProfile
    .venv/bin/python bench/profiles.py infer [--checkpoint checkpoints/lift_tray_mgpp]          # torch.profiler
    .venv/bin/python bench/profiles.py train [--method mgpp]                                    # torch.profiler

`sim` profiles two expert episodes (seeds 1, 2; no rendering) after a warm-up one, on `FastControl` or,
with --robosuite-step, on robosuite's env.step. `infer` profiles the released checkpoint's
decoder step (inputs, encoder, policy, `mgpp.models.decoding.Decoder`) on a lift_tray observation; `train` a cpu-preset
training step (inputs, forward, backward, AdamW) on a real sample. Set MGPP_DEFAULT_MALLOC=1 to profile
with glibc's malloc defaults instead of `mgpp.allocator`'s.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import tempfile
import time
from pathlib import Path

from _machine import machine


def profile_sim(args: argparse.Namespace) -> None:
    from mgpp.sim.env import BimanualEnv
    from mgpp.sim.experts import run_expert

    env = BimanualEnv(args.task, cameras=[], fast_control=not args.robosuite_step)
    env.reset(0, images=False)
    run_expert(env)  # warm-up
    prof, steps, t = cProfile.Profile(), 0, time.perf_counter()
    prof.enable()
    for seed in (1, 2):
        env.reset(seed, images=False)
        steps += sum(r.control_steps for r in run_expert(env).results)
    prof.disable()
    path = "robosuite's env.step" if args.robosuite_step else "FastControl"
    print(f"{args.task}, {path}: {steps} control steps, {1000 * (time.perf_counter() - t) / steps:.2f} ms each "
          "(under cProfile, which slows Python calls)")  # fmt: skip
    pstats.Stats(prof).sort_stats("tottime").print_stats(args.top)


def _torch_table(fn, runs: int, top: int) -> None:
    from torch.profiler import ProfilerActivity, profile

    for _ in range(2):
        fn()  # warm-up: the allocator's heap settles, lazy inits run
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        for _ in range(runs):
            fn()
    table = prof.key_averages(group_by_input_shape=True).table(
        sort_by="self_cpu_time_total", row_limit=top, max_name_column_width=36, max_shapes_column_width=64
    )
    print(table)


def profile_infer(args: argparse.Namespace) -> None:
    import torch

    from mgpp.eval.rollout import load_agent, observation_batch
    from mgpp.models.decoding import Decoder, recommended_decoding
    from mgpp.models.inputs import build_inputs
    from mgpp.models.language import LanguageEncoder
    from mgpp.sim.env import BimanualEnv
    from mgpp.sim.types import CAMERAS

    agent, full, path, step = load_agent(args.checkpoint)
    decoder = Decoder(recommended_decoding(full))
    language = LanguageEncoder.from_config(agent.cfg.language, "cpu")
    env = BimanualEnv("bimanual_lift_tray", cameras=list(CAMERAS))
    obs = env.reset(2000)
    cams = list(dict.fromkeys((*agent.cfg.inputs.cameras, *agent.cfg.inputs.anchor_sources)))

    def select():
        with torch.no_grad():
            batch = build_inputs(
                observation_batch(obs, env.instruction(), 0, cams), agent.cfg.inputs, language
            )
            decoder.reset()
            decoder(agent, batch)

    print(f"{path} (step {step}): a decoded action on a lift_tray observation, {args.runs} runs")
    _torch_table(select, args.runs, args.top)
    env.close()


def profile_train(args: argparse.Namespace) -> None:
    from mgpp.data.collect import CollectConfig, collect
    from mgpp.data.samples import SampleDataset, build_samples, collate
    from mgpp.models.configuration_mgpp import make_config
    from mgpp.models.inputs import build_inputs
    from mgpp.models.language import LanguageEncoder
    from mgpp.models.modeling_mgpp import MGPPAgent
    from mgpp.sim.types import CAMERAS
    from mgpp.train.trainer import TrainConfig, make_optimizer

    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "bimanual_lift_tray"
        collect(CollectConfig("bimanual_lift_tray", 1, data, resolution=128, progress=False))
        cfg = make_config(args.method, "cpu")
        cfg.loss.pred_warmup_steps = cfg.loss.task_warmup_steps = 0  # every loss on
        ds = SampleDataset(build_samples([data], CAMERAS), CAMERAS, cfg.inputs.voxel_size)
        language, agent = LanguageEncoder(), MGPPAgent(cfg)
        opt = make_optimizer(agent, TrainConfig())
        state = {"i": 0}

        def train_step():
            raw = collate([ds[state["i"] % len(ds)]])
            state["i"] += 1
            loss, _ = agent(build_inputs(raw, cfg.inputs, language), state["i"])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        print(f"{args.method}, cpu preset: training steps (batch 1, every loss on), {args.runs} runs")
        _torch_table(train_step, args.runs, args.top)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=["sim", "infer", "train"])
    ap.add_argument("--task", default="bimanual_lift_tray", help="sim: the task whose expert runs")
    ap.add_argument("--robosuite-step", action="store_true", help="sim: robosuite's env.step (main's path)")
    ap.add_argument("--checkpoint", default="checkpoints/lift_tray_mgpp", help="infer: the agent")
    ap.add_argument("--method", default="mgpp", help="train: the method (make_config)")
    ap.add_argument("--runs", type=int, default=3, help="infer/train: profiled calls after two warm-ups")
    ap.add_argument("--top", type=int, default=20, help="rows to print")
    args = ap.parse_args()
    from mgpp.allocator import keep_freed_memory
    from mgpp.sim.gl import select_gl_backend

    keep_freed_memory()  # as every mgpp command does (MGPP_DEFAULT_MALLOC=1: glibc's defaults)
    select_gl_backend()
    print(f"machine: {machine()}")
    {"sim": profile_sim, "infer": profile_infer, "train": profile_train}[args.what](args)


if __name__ == "__main__":
    main()
