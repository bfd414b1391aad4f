"""`mgpp train`, `release` and `quickstart`: the train stage and the whole flow at a small scale."""

from __future__ import annotations

import argparse
import shlex
import sys
import textwrap
from pathlib import Path

from mgpp.commands.argtypes import (
    method_names,
    non_negative_int,
    positive_int,
    process_count,
    task_arg,
    task_weight,
)
from mgpp.errors import UserError


def _cmd_train(args: argparse.Namespace) -> int:
    from dataclasses import fields

    from mgpp.models.configuration_mgpp import make_config
    from mgpp.train.trainer import TrainConfig, Trainer, TrainingError, flag_name

    # TrainConfig fields whose flag was given (flags default to None, so --resume knows which were)
    chosen = {}
    for f in fields(TrainConfig):
        dest = flag_name(f.name).removeprefix("--").replace("-", "_")
        if f.name not in ("data", "out", "augment") and getattr(args, dest, None) is not None:
            chosen[f.name] = getattr(args, dest)
    if args.no_augment:
        chosen["augment"] = False
    if "task_weights" in chosen:
        chosen["task_weights"] = dict(chosen["task_weights"])
    tc = TrainConfig(data=list(args.data), out=args.out, progress=not args.no_progress, **chosen)
    given = set(chosen) | {k for k in ("method", "preset", "config") if getattr(args, k) is not None}
    if args.config:
        import json
        from dataclasses import replace

        from mgpp.models.configuration_mgpp import AgentConfig

        try:
            raw = json.loads(Path(args.config).read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise UserError(f"--config {args.config}: cannot read JSON ({e})") from None
        if not isinstance(raw, dict):
            raise UserError(f"--config {args.config}: expected a JSON object, got {type(raw).__name__}")
        try:  # a run's config.json or a bare agent config
            cfg = AgentConfig.from_dict(raw.get("agent", raw), "agent" if "agent" in raw else "config")
        except (TypeError, ValueError) as e:
            raise UserError(f"--config {args.config}: {e}") from None
        if "seed" in chosen:  # --seed sets the init too, as it does without --config
            cfg = replace(cfg, seed=tc.seed)
    else:
        cfg = make_config(args.method or "mgpp", args.preset or "cpu", seed=tc.seed)
    try:
        command = shlex.join(["mgpp", *getattr(args, "argv", [])])
        trainer = Trainer(cfg, tc, args.resume, args.allow_new_data, given, command)
        summary = trainer.fit()
    except KeyboardInterrupt:
        print("\ninterrupted; rerun with --resume to continue from the last checkpoint", file=sys.stderr)
        return 130
    except TrainingError as e:
        print(f"mgpp train: stopped: {e}", file=sys.stderr)
        return 1
    m = summary["metrics"]
    shown = ", ".join(f"{k} {m[k]:.4g}" for k in ("loss", "loss_bc", "trans_acc", "loss_recon") if k in m)
    if summary["checkpoint"] is not None:  # rank 0 (other ranks return without writing)
        print(f"trained {summary['steps']} steps in {summary['seconds']:.0f} s ({shown})")
        print(f"checkpoint: {summary['checkpoint']}")
        if summary["new_weights"] is not None:
            new = summary["new_weights"]
            listed = f": {', '.join(new[:4])}{', ...' if len(new) > 4 else ''}" if new else ""
            print(f"initialized from {tc.init_from}; {len(new)} tensors started from their init{listed}")
        fell_back, drawn = summary["augment_fallback"]
        if drawn:
            print(
                f"augmentation: {fell_back} of {drawn} samples ({100 * fell_back / drawn:.1f}%) kept untransformed "
                "(no draw kept both targets inside the grid; aug_fallback in metrics.jsonl)"
            )
        print(
            f"logs: {Path(args.out) / 'metrics.jsonl'}, tensorboard --logdir {Path(args.out) / 'tensorboard'}"
        )
    return 0


def add_train_parser(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser(
        "train",
        help="train an agent (any ablation method) on collected demos",
        description=textwrap.dedent(
            """\
            Train the agent on one or more dataset folders (multi-task: tasks are drawn uniformly).
            Writes RUN/checkpoints/<step>/{config.json, model.safetensors, training_state/} (RUN/checkpoints/last
            -> newest), RUN/metrics.jsonl and RUN/tensorboard. Interrupt any time; --resume continues exactly
            (same data, draws, optimizer state). Several processes: torchrun --nproc_per_node N -m mgpp.cli train
            ... (gloo on CPU, nccl on GPU; gradients averaged; only rank 0 writes).

            methods:
              peract2       PerAct2: policy on the voxel features, L_BC only
              gs            + Gaussian regressor, L_Recon
              manigaussian  + one deformation field on both arms' actions, L_Pred
              task_gs       + instance logits and L_Task, single deformation field
              mgpp          full: task-oriented Gaussians + hierarchical leader/follower world model
            presets: cpu (50^3 voxels, small networks: learns on a laptop), paper (upstream sizes, GPU)"""
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    s.add_argument(
        "--data", nargs="+", required=True, metavar="DIR", help="dataset folders from `mgpp collect`"
    )
    s.add_argument("--out", required=True, metavar="RUN", help="run folder (created; reused by --resume)")
    s.add_argument("--method", choices=method_names(), help="ablation method (default mgpp)")
    s.add_argument("--preset", choices=["cpu", "paper"], help="network sizes (default cpu)")
    s.add_argument(
        "--config",
        metavar="JSON",
        help="agent config file (a run's config.json works); replaces --method/--preset",
    )
    s.add_argument("--steps", type=positive_int, default=None, help="total optimizer steps (default 1000)")
    s.add_argument(
        "--batch-size", type=positive_int, default=None, help="samples per process and step (default 1)"
    )
    s.add_argument(
        "--optimizer", default=None, choices=["adamw", "lamb"], help="adamw (default) or lamb (upstream)"
    )
    s.add_argument(
        "--lr", type=float, default=None, help="peak learning rate (default 1e-3; upstream LAMB 5e-4)"
    )
    s.add_argument("--warmup", type=non_negative_int, default=None, help="linear warm-up steps (default 200)")
    s.add_argument(
        "--schedule", default=None, choices=["cosine", "constant"], help="after warm-up (default cosine)"
    )
    s.add_argument(
        "--workers",
        type=non_negative_int,
        default=None,
        help="DataLoader worker processes (default: none on a CPU of 4 cores or fewer, where they slow a step, "
        "else 2)",
    )
    s.add_argument(
        "--seed", type=int, default=None, help="seed of data order, augmentation and init (default 0)"
    )
    s.add_argument("--no-augment", action="store_true", help="switch SE(3) augmentation off")
    s.add_argument(
        "--aug-yaw",
        type=float,
        default=None,
        help="augmentation yaw range, +- degrees (default 5, the released recipes'; PerAct2: 45)",
    )
    s.add_argument(
        "--aug-shift",
        type=float,
        default=None,
        help="augmentation translation range as a multiple of PerAct2's (+-12.5%% of the bounds in x, y; "
        "2.5%% in z); default 0.25, the released recipes' (PerAct2: 1)",
    )
    s.add_argument(
        "--gripper-change-weight",
        type=float,
        default=None,
        help="draw samples whose target opens or closes a gripper this many times as often (default 4; 1 = off)",
    )
    s.add_argument(
        "--task-weights",
        nargs="+",
        type=task_weight,
        default=None,
        metavar="TASK=W",
        help="relative share of the draws per task in a multi-task run (tasks not named: 1; default: every "
        "task equally often), e.g. bimanual_handover_item=0.25",
    )
    s.add_argument(
        "--merge-keyframes",
        type=float,
        default=None,
        metavar="M",
        help="one action step per run of keyframes within M metres, no gripper change (default 0.01; 0 = PerAct2's)",
    )
    s.add_argument(
        "--skip-actuating",
        action="store_true",
        default=None,
        help="no samples that start mid gripper actuation (the command flipped, the fingers not yet moved: a "
        "closing gripper still looks open there), a state the keyframe executor never stops in",
    )
    s.add_argument(
        "--retarget-settled",
        action="store_true",
        default=None,
        help="a sample whose start frame already has both arms within a voxel of its target keyframe (arms "
        "still settling onto it, grippers and orientation as there) targets the keyframe after, so no sample "
        "teaches 'stay where you are' (the no-op the decoder's avoid_repeated_noop repairs at inference)",
    )
    s.add_argument(
        "--keyframe-starts",
        action="store_true",
        default=None,
        help="samples start only where the keyframe executor observes: the episode's first frame and each "
        "action keyframe, not PerAct2's every-10th frames in between, from which an arm's half-done path "
        "gives its target away (the first decision is then learned from all samples that make it)",
    )
    s.add_argument(
        "--colour-swap",
        action="store_true",
        default=None,
        help="per sample, permute the RGB channels of the task objects' pixels and the instruction's colour "
        "words (red, green, blue) alike, so each scene is seen with every colour assignment (for tasks that "
        "name objects by colour, e.g. bimanual_dual_push_buttons; other samples pass unchanged)",
    )
    s.add_argument(
        "--init-from",
        default=None,
        metavar="CHECKPOINT",
        help="start from this checkpoint's weights (RUN, RUN/checkpoints/STEP or a release): fine-tuning, or "
        "adding a module (e.g. arm conditioning via --config) to a trained network; weights the checkpoint "
        "lacks start from their init, the optimizer and schedule from step 0; the instruction match keeps "
        "the centre it was trained with",
    )
    s.add_argument(
        "--log-every", type=positive_int, default=None, help="steps between metric lines (default 10)"
    )
    s.add_argument(
        "--image-every",
        type=non_negative_int,
        default=None,
        help="steps between TensorBoard image grids (default 200; 0: off)",
    )
    s.add_argument(
        "--save-every", type=positive_int, default=None, help="steps between checkpoints (default 500)"
    )
    s.add_argument("--device", default=None, help="auto (cuda if available), cpu, cuda, cuda:N")
    s.add_argument(
        "--precision",
        choices=["fp32", "bf16"],
        default=None,
        help="fp32 (default) or bf16: the forward pass autocast to bfloat16 (convolutions, matmuls; "
        "geometry, the rasterizer and losses stay fp32; weights and optimizer fp32): ~1.5x faster steps on "
        "a CPU with AVX512-BF16 or AMX (`lscpu | grep bf16`), slower on one without; on CUDA not measured "
        "yet; not bit-identical to fp32",
    )
    s.add_argument(
        "--resume",
        action="store_true",
        help="continue RUN from its last checkpoint with its recipe: a flag given that differs from the run's is "
        "refused, except --steps, --device, --workers and logging flags",
    )
    s.add_argument(
        "--allow-new-data",
        action="store_true",
        help="with --resume: continue on other --data folders than the run's (refused otherwise)",
    )
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.add_argument(
        "--val-data", nargs="+", metavar="DIR", help="held-out dataset folders for open-loop validation"
    )
    s.add_argument(
        "--val-every",
        type=non_negative_int,
        default=None,
        help="steps between validations -> RUN/val.jsonl (0: off)",
    )
    s.add_argument(
        "--val-samples", type=positive_int, default=None, help="held-out samples per validation (default 48)"
    )
    s.set_defaults(func=_cmd_train)


def _cmd_release(args: argparse.Namespace) -> int:
    from mgpp.train.checkpoint import MODEL_FILE, export_release

    out = export_release(Path(args.checkpoint), Path(args.out), fp16=not args.fp32)
    size = (out / MODEL_FILE).stat().st_size / 2**20
    print(f"released {args.checkpoint} -> {out} ({size:.1f} MiB of weights)")
    return 0


def add_release_parser(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser(
        "release",
        help="export a checkpoint's weights (fp16) and config for sharing, e.g. under checkpoints/NAME",
        description="Write config.json, model.safetensors (float16 unless --fp32) and the step file of a "
        "checkpoint to OUT. `mgpp eval`, `diagnose` and `render` take OUT as --checkpoint; it cannot be "
        "resumed (no optimizer state).",
    )
    s.add_argument("--checkpoint", required=True, help="RUN or RUN/checkpoints/STEP (default: last)")
    s.add_argument("--out", required=True, help="new folder")
    s.add_argument("--fp32", action="store_true", help="keep float32 weights (twice the size)")
    s.set_defaults(func=_cmd_release)


def _cmd_quickstart(args: argparse.Namespace) -> int:
    from mgpp.quickstart import EXPECTED_MINUTES, QuickstartConfig, run

    cfg = QuickstartConfig(
        task=args.task, demos=args.demos, steps=args.steps, episodes=args.episodes, out=args.out,
        workers=args.workers, method=args.method, resolution=args.resolution, replayed=args.replayed,
        sharp_gaussians=args.sharp_gaussians, device=args.device,
    )  # fmt: skip
    default = (cfg.demos, cfg.steps, cfg.episodes, cfg.resolution) == (50, 1200, 10, 128)
    print(
        f"mgpp quickstart: {cfg.demos} demos of {cfg.task} -> train {cfg.method} for {cfg.steps} steps -> "
        f"evaluate {cfg.episodes} episodes -> renders and a report in {cfg.out}"
    )
    if default:
        low, high = EXPECTED_MINUTES
        print(f"({low}-{high} minutes on a 2-core CPU; interrupt any time, rerun to resume)")
    else:
        print("(interrupt any time, rerun the same command to resume)")
    try:
        report = run(cfg)
    except KeyboardInterrupt:
        print("\ninterrupted; rerun the same command to resume", file=sys.stderr)
        return 130
    print(f"report: {report}")
    print(
        f"  demos {Path(cfg.out) / 'demos'}, run {Path(cfg.out) / 'train'}, evaluation {Path(cfg.out) / 'eval'},"
    )
    renders = Path(cfg.out) / "renders"
    print(f"  {f'renders {renders}, ' if renders.is_dir() else ''}videos {Path(cfg.out) / 'eval' / 'videos'}")
    return 0


def add_quickstart_parser(sub: argparse._SubParsersAction) -> None:
    from mgpp.quickstart import EXPECTED_MINUTES  # light: the stages import their modules when they run

    s = sub.add_parser(
        "quickstart",
        help="the main job at a small scale (what `make demo` runs)",
        description="Collect demos of one task, train the agent at the cpu preset, evaluate a few episodes "
        "(with videos), render prediction grids and write OUT/report.md. Defaults take "
        f"{EXPECTED_MINUTES[0]}-{EXPECTED_MINUTES[1]} minutes on a 2-core CPU after the install, depending on "
        "the host (docs/demo.md); flags scale it up. Every stage resumes when the command is rerun.",
    )
    s.add_argument(
        "--task", default="bimanual_lift_tray", type=task_arg, help="task (default bimanual_lift_tray)"
    )
    s.add_argument("--demos", type=positive_int, default=50, help="expert demos to collect (default 50)")
    s.add_argument("--steps", type=positive_int, default=1200, help="training steps (default 1200)")
    s.add_argument("--episodes", type=positive_int, default=10, help="evaluation episodes (default 10)")
    s.add_argument("--method", default="mgpp", choices=method_names(), help="agent (default mgpp)")
    s.add_argument("--resolution", type=int, default=128, help="camera image size (default 128)")
    s.add_argument(
        "--workers", type=process_count, default=2, help="collection and evaluation processes (default 2)"
    )
    s.add_argument(
        "--device",
        default="auto",
        help="where training and the policy run: auto (default: cuda if available), cpu, cuda",
    )
    s.add_argument(
        "--replayed",
        action="store_true",
        help="also replay the demos through the keyframe executor (`mgpp collect --replay-from`, ~1 s a demo) "
        "and train on both: the states a closed-loop policy is in",
    )
    s.add_argument(
        "--sharp-gaussians",
        action="store_true",
        help="one sharp Gaussian per in-bounds front and overhead pixel instead of the cpu preset's 4,096 "
        "front-anchored ones: current renders ~26 dB instead of 12-14 inside the scene bounds, ~1.3x the "
        "time per training step (configuration_mgpp.sharp_gaussians; docs/experiments.md, run CD)",
    )
    s.add_argument("--out", default="runs/quickstart", help="output folder (default runs/quickstart)")
    s.set_defaults(func=_cmd_quickstart)
