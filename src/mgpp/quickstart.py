"""The main job, small: collect demos -> train `mgpp` at the cpu preset -> evaluate -> render -> report.

Every stage resumes: rerunning the same command after an interruption keeps the finished demos, continues
training from the last checkpoint and skips evaluated episodes.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from mgpp.errors import UserError
from mgpp.fileio import make_dir

EXPECTED_MINUTES = (12, 18)  # default run on the 2-core development machine, without the install: 11.7 min at
# ~2.1 training steps/s, 17.7 at 1.27 steps/s (docs/performance.md, a fresh clone at 37af2a2); the CLI's
# help and its first line say this range, docs/demo.md the latest measurement


@dataclass
class QuickstartConfig:
    task: str = "bimanual_lift_tray"  # the one task of the demo
    demos: int = 50  # expert demonstrations to collect (seeds 0..demos-1)
    resolution: int = 128  # camera image size
    method: str = "mgpp"  # agent (--method of `mgpp train`)
    steps: int = 1200  # training steps at the cpu preset (runs CB, CB1: 60% and 48%; 1500 steps, CA and CA1:
    # 48% and 52%, in a quarter more minutes)
    lr: float = 2e-3  # AdamW peak learning rate (mgpp train's default: 1e-3; 2e-3 fits more in few steps)
    sharp_gaussians: bool = False  # one pixel-aligned Gaussian per in-bounds front/overhead pixel
    # (configuration_mgpp.sharp_gaussians; run CD: current renders ~26 dB in bounds, 12-14 without), at
    # ~1.3x the time per training step: off so the default demo stays within 20 minutes (README)
    augment: bool = False  # SE(3) augmentation; off at this budget: the released recipes' mild range
    # gave 0/25 at 1500 steps (docs/experiments.md, run BJ), and mgpp train's default is for longer runs
    replayed: bool = False  # also train on the demos replayed through the executor (collect --replay-from)
    episodes: int = 10  # evaluation episodes (seeds 1000..)
    max_steps: int = 25  # keyframe steps per evaluation episode (RLBench2)
    workers: int = 2  # collection and evaluation processes
    device: str = "auto"  # training's and the evaluation policy's: auto (cuda if available), cpu, cuda
    out: str = "runs/quickstart"  # everything goes under this folder
    seed: int = 0  # training seed


def run(cfg: QuickstartConfig, log: Any = print) -> Path:
    """Run all stages; returns the report's path."""
    from mgpp.data.collect import CollectConfig, collect
    from mgpp.data.dataset import format_summary, summarize
    from mgpp.eval.figures import render_episode
    from mgpp.eval.report import comparison, markdown_table, training_curves
    from mgpp.eval.rollout import EvalConfig, evaluate
    from mgpp.models.configuration_mgpp import make_config, sharp_gaussians
    from mgpp.train.checkpoint import list_checkpoints, read_config, resolve_checkpoint
    from mgpp.train.trainer import TrainConfig, Trainer, episode_changes, resume_conflicts

    out = Path(cfg.out)
    make_dir(out)
    times: dict[str, float] = {}
    demos, run_dir, eval_dir, renders = out / "demos", out / "train", out / "eval", out / "renders"

    log(f"[1/4] collecting {cfg.demos} expert demos of {cfg.task} -> {demos}")
    t = time.perf_counter()
    collect(CollectConfig(cfg.task, cfg.demos, demos, resolution=cfg.resolution, workers=cfg.workers))
    data = [demos]
    if cfg.replayed:  # the states the executor reaches with the demos' discretized actions (~1 s a demo)
        log(f"      replaying them through the keyframe executor -> {out / 'reached'}")
        collect(
            CollectConfig(
                cfg.task,
                cfg.demos,
                out / "reached",
                resolution=cfg.resolution,
                replay_from=demos,
                workers=cfg.workers,
            )
        )
        data.append(out / "reached")
    times["collect"] = time.perf_counter() - t

    log(f"[2/4] training {cfg.method} (cpu preset) for {cfg.steps} steps -> {run_dir}")
    t = time.perf_counter()
    done = max((s for s, _ in list_checkpoints(run_dir)), default=0)
    agent_cfg = make_config(cfg.method, "cpu", seed=cfg.seed)
    if cfg.sharp_gaussians and agent_cfg.spec.gaussians:
        agent_cfg = sharp_gaussians(agent_cfg)
    tc = TrainConfig(data=[str(d) for d in data], out=str(run_dir), steps=cfg.steps, lr=cfg.lr,
                     seed=cfg.seed, augment=cfg.augment, device=cfg.device,
                     save_every=max(cfg.steps // 4, 1), image_every=max(cfg.steps // 4, 1))  # fmt: skip
    if done:  # a rerun continues the run it finds, so that run must be this one (more steps are fine)
        chosen = ("method", "preset", "config", "lr", "seed", "augment")  # config: heads, Gaussians too
        saved = read_config(resolve_checkpoint(run_dir))
        conflicts = resume_conflicts(saved, agent_cfg, tc, chosen)
        changed = episode_changes(run_dir, saved, tc.data)  # e.g. more --demos: other data than it trained on
        if changed:
            conflicts.append(f"other demos ({'; '.join(changed[:2])}{'; ...' if len(changed) > 2 else ''})")
        if conflicts:
            raise UserError(
                f"{run_dir} holds a run with other settings: {'; '.join(conflicts)}; "
                "rerun with its settings to continue it, or pass another --out"
            )
    if done < cfg.steps:
        Trainer(agent_cfg, tc, resume=done > 0).fit()
    times["train"] = time.perf_counter() - t

    log(f"[3/4] evaluating {cfg.episodes} episodes (seeds 1000..{999 + cfg.episodes}) -> {eval_dir}")
    t = time.perf_counter()
    info = evaluate(
        EvalConfig(
            str(run_dir),
            [cfg.task],
            str(eval_dir),
            episodes=cfg.episodes,
            max_steps=cfg.max_steps,
            video=True,
            video_cameras=("front", "overhead"),
            workers=cfg.workers,
            device=cfg.device,
        )  # fmt: skip
    )
    times["eval"] = time.perf_counter() - t

    t = time.perf_counter()
    if agent_cfg.spec.gaussians:
        log(f"[4/4] rendering demo episode 0 from every camera -> {renders}")
        grids = render_episode(run_dir, demos, 0, renders)
    else:
        log(f"[4/4] no renders: {cfg.method} has no Gaussian branch")
        grids = []
    times["render"] = time.perf_counter() - t

    curves = training_curves(run_dir / "metrics.jsonl", out / "training_curves.png")
    report = out / "report.md"
    report.write_text(
        _report(
            cfg,
            info,
            "\n\n".join(format_summary(summarize(d)) for d in data),
            grids,
            curves,
            times,
            markdown_table(comparison([info])),
        )
    )
    (out / "quickstart.json").write_text(
        json.dumps({"config": asdict(cfg), "seconds": times}, indent=2) + "\n"
    )
    return report


def _report(cfg, info, dataset_summary, grids, curves, times, table) -> str:  # noqa: ANN001
    out = Path(cfg.out)
    rel = lambda p: Path(p).resolve().relative_to(out.resolve()).as_posix()  # noqa: E731
    agg = info["aggregated"]
    last = _last_metrics(out / "train" / "metrics.jsonl")
    eps = "\n".join(
        f"| {e['index']} | {e['seed']} | {'yes' if e['success'] else 'no'} | {e['steps']} | "
        f"{e['failure'] or ''} | {e['seconds']:.1f} | "
        + (f"[mp4]({rel(e['video'])})" if e.get("video") else "")
        + " |"
        for e in info["per_episode"]
    )
    total = sum(times.values())
    return f"""# mgpp quickstart report

`mgpp quickstart --task {cfg.task} --demos {cfg.demos} --steps {cfg.steps} --episodes {cfg.episodes}`
(method `{cfg.method}`, cpu preset{_options(cfg)}, AdamW lr {cfg.lr} with
warm-up and cosine decay, augmentation {"on" if cfg.augment else "off"}, seed {cfg.seed}); total {total / 60:.1f} min:
collect {times["collect"]:.0f} s, train {times["train"]:.0f} s, evaluate {times["eval"]:.0f} s,
render {times["render"]:.0f} s.

## Data

```
{dataset_summary}
```

## Training

Last logged step: {_fmt(last)}

![training curves]({rel(curves) if curves else ""})

## Evaluation ({agg["n_episodes"]} episodes, at most {cfg.max_steps} keyframe steps, seeds from {info["start_seed"]})

Decoding: {_decoding(info, info["config"]["agent"]["policy"].get("in_place_head", False))}.

{table}
| episode | seed | success | steps | failure | seconds | video |
|---|---|---|---|---|---|---|
{eps}

Per episode on average: policy inference {agg["mean_inference_s"]:.1f} s, simulation
{agg["mean_simulation_s"]:.1f} s, rendering {agg["mean_rendering_s"]:.1f} s.

## What the world model sees and predicts

{_render_section(cfg, grids, rel)}

Full results: `eval/eval_info.json`.
"""


def _options(cfg: QuickstartConfig) -> str:
    from mgpp.models.configuration_mgpp import METHOD_SPECS

    parts = []
    if cfg.sharp_gaussians and METHOD_SPECS[cfg.method].gaussians:  # as `run` applies them
        parts.append("sharp pixel-aligned Gaussians")
    return f" with {' and '.join(parts)}" if parts else ""


def _decoding(info: dict, in_place: bool = False) -> str:
    decoding = info.get("decoding") or {}
    if decoding.get("avoid_repeated_noop"):
        noop = "a no-op repeated on the next step is decoded again outside the arms' voxels (`--avoid-noop`)"
    else:
        noop = "plain argmax (`--no-avoid-noop`)"
    sep = decoding.get("min_arm_separation") or 0.0
    order = decoding.get("arm_order_gap") or 0.0
    return (
        noop
        + (f"; arms' targets at least {sep:g} m apart (`--min-arm-separation`)" if sep else "")
        + (
            f"; the left arm's target at least {order:g} m on the +y side of the right's (`--keep-arm-order`)"
            if order
            else ""
        )
        + (
            "; an arm the in-place head calls in place keeps its pose and flips its gripper (`policy.in_place_head`)"
            if in_place and decoding.get("in_place", True)
            else ""
        )  # fmt: skip
    )


def _render_section(cfg, grids, rel) -> str:  # noqa: ANN001
    if not grids:
        return (
            f"No renders: `{cfg.method}` has no Gaussian branch (it learns from L_BC alone), so there is no "
            "scene to render; the `mgpp` and ablation methods with Gaussians get a render grid here."
        )
    grid = grids[min(len(grids) - 1, len(grids) // 2)]
    sharp = (
        "\n\nThe Gaussians sit at the front and overhead cameras' pixels inside the scene bounds and only those two\n"
        "cameras supervise them (sharp pixel-aligned Gaussians), so the other four rows show what those splats\n"
        "cover from elsewhere, with holes, and the floor and walls beyond the bounds stay black."
        if cfg.sharp_gaussians
        else ""
    )
    return f"""Rows: the six cameras (front, overhead, over-shoulder left/right, wrist left/right); the model's input
grid merges them all, and every panel is rendered from that camera's real pose. Columns: ground truth |
current render | rendered instance map | leader's prediction (stabilizing arm's move) | follower's
prediction (both arms) | true next keyframe.{sharp}

![render grid]({rel(grid)})

All grids of demo episode 0: `renders/`."""


def _last_metrics(path: Path) -> dict[str, float]:
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()] if path.exists() else []
    return json.loads(lines[-1]) if lines else {}


def _fmt(m: dict[str, float]) -> str:
    keys = ("step", "loss", "loss_bc", "trans_acc", "rot_acc", "loss_recon", "loss_task", "loss_pred")
    return ", ".join(f"{k} {m[k]:.4g}" for k in keys if k in m) or "none"
