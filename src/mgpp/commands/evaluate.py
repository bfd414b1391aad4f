"""`mgpp eval`, `replay`, `diagnose`, `render`, `compare`, `table`, `curves`: the eval stage."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mgpp.commands.argtypes import add_ray_flags, metres, positive_int, process_count, ray_settings, task_arg
from mgpp.errors import UserError
from mgpp.sim.splits import EVAL_SPLITS


def _cmd_replay(args: argparse.Namespace) -> int:
    from mgpp.eval.replay import ReplayConfig, replay

    cfg = ReplayConfig(list(args.data), args.out, args.discretize, args.voxel_size, episodes=args.episodes)
    info = replay(cfg, progress=not args.no_progress)
    for task, agg in info["per_task"].items():
        print(f"{task}: {agg['pc_success']:.1f}% ({agg['successes']}/{agg['n_episodes']})")
        for seed, why in agg["failures"].items():
            print(f"    seed {seed}: {why}")
    print(f"-> {Path(args.out) / 'replay_info.json'}")
    return 0


def add_replay_parser(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser(
        "replay",
        help="replay stored demos' keyframe actions through the evaluation executor (the action ceiling)",
        description="Reset each stored episode from its own seed and send its expert keyframe actions one "
        "keyframe step at a time through the same executor evaluation uses. With --discretize the actions "
        "first go through the policy's representation (voxel grid, Euler bins, bin centres, clipped into the "
        "workspace) exactly as predictions are decoded. Writes OUT/replay_info.json: per-task pc_success, "
        "failure reasons and per-step reach errors.",
    )
    s.add_argument("--data", nargs="+", required=True, metavar="DIR", help="dataset folders")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--discretize", action="store_true", help="send bin-centre actions (as a policy would)")
    s.add_argument(
        "--voxel-size", type=int, default=50, help="grid side for --discretize (default 50, cpu preset)"
    )
    s.add_argument("--episodes", type=positive_int, help="first N episodes per folder (default: all)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_replay)


def _cmd_diagnose(args: argparse.Namespace) -> int:
    import json

    from mgpp.eval.open_loop import format_open_loop, open_loop
    from mgpp.eval.rollout import load_agent
    from mgpp.fileio import make_dir
    from mgpp.models.decoding import recommended_decoding
    from mgpp.models.language import LanguageEncoder

    out = make_dir(Path(args.out).parent) / Path(args.out).name  # a folder it cannot make: refused first
    agent, full, path, step = load_agent(args.checkpoint)
    language = LanguageEncoder.from_config(agent.cfg.language, "cpu")
    res = open_loop(
        agent, language, args.data, args.max_samples, render_cameras=args.render_cameras,
        progress=not args.no_progress, decoding=recommended_decoding(full),
    )  # fmt: skip
    res.update(checkpoint=str(path), step=step, method=agent.cfg.method, data=[str(d) for d in args.data])
    out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"{agent.cfg.method} @ step {step} ({path})")
    print(format_open_loop(res))
    print(f"-> {out}")
    return 0


def add_diagnose_parser(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser(
        "diagnose",
        help="open-loop accuracy and render quality of a checkpoint on stored (held-out) demos",
        description="Decode the policy on every sample of the given dataset folders with the decoder "
        "evaluation uses (mgpp.models.decoding, the checkpoint's recommended decoding; each sample as a "
        "first step, so the repeated-no-op repair never acts) and compare with the expert's next keyframe: per arm translation error (cm; exact voxel, "
        "within one voxel), rotation error (deg), gripper and collision accuracy, also per keyframe; and "
        "per sample whether each arm went to its own target, both to one, or swapped (within 3 cm). For "
        "Gaussian methods also PSNR of the current render and of the leader's / follower's predicted next "
        "keyframe, beside copying the current image (a world model that predicts no motion). No simulation: "
        "seconds to minutes. Writes the full result to --out as JSON.",
    )
    s.add_argument("--checkpoint", required=True, help="RUN or RUN/checkpoints/STEP (default: last)")
    s.add_argument("--data", nargs="+", required=True, metavar="DIR", help="dataset folders (held-out demos)")
    s.add_argument("--out", required=True, help="JSON file to write")
    s.add_argument(
        "--max-samples", type=positive_int, help="evenly spaced subset of the samples (default: all)"
    )
    s.add_argument(
        "--render-cameras", nargs="*", default=["front", "overhead"], help="cameras for PSNR (none: skip)"
    )
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_diagnose)


def _start_seed(split: str | None, start_seed: int | None) -> int:
    """`mgpp eval`'s seed of episode 0: --start-seed, else the split's first seed (dev by default)."""
    from mgpp.sim.splits import first_seed, split_of

    if start_seed is None:
        return first_seed(split or "dev")
    if split is not None and split_of(start_seed) != split:
        raise UserError(f"--start-seed {start_seed} is not a {split} seed (mgpp.sim.splits)")
    return start_seed


def _cmd_eval(args: argparse.Namespace) -> int:
    from mgpp.eval.rollout import EvalConfig, evaluate

    cfg = EvalConfig(
        checkpoint=args.checkpoint,
        tasks=list(args.task),
        out=args.out,
        episodes=args.episodes,
        start_seed=_start_seed(args.split, args.start_seed),
        max_steps=args.max_steps,
        video=args.video,
        video_cameras=tuple(args.video_cameras),
        trace=args.trace,
        workers=args.workers,
        device=args.device,
        min_arm_separation=args.min_arm_separation,
        avoid_noop=args.avoid_noop,
        keep_arm_order=args.keep_arm_order,
        **ray_settings(args, "eval"),
    )
    try:
        info = evaluate(cfg, progress=not args.no_progress)
    except KeyboardInterrupt:
        print("\ninterrupted; finished episodes are kept. Rerun the same command to go on.", file=sys.stderr)
        return 130
    print(f"split: {info['split']} (seeds {cfg.start_seed}..{cfg.start_seed + cfg.episodes - 1})")
    for task, agg in info["per_task"].items():
        crashed = f", {agg['crashed']} crashed (counted as failures)" if agg["crashed"] else ""
        lo, hi = agg["ci95"]
        print(
            f"{task}: {agg['pc_success']:.1f}% ({agg['successes']}/{agg['n_episodes']}, 95% CI {lo:.0f}-{hi:.0f}%), "
            f"mean steps {agg['mean_steps']:.1f}{crashed}"
        )
    agg = info["aggregated"]
    print(f"-> {Path(args.out) / 'eval_info.json'}")
    if (
        agg["crashed"] and agg["crashed"] == agg["n_episodes"]
    ):  # nothing measured: a script must not read success
        print(
            f"mgpp eval: every one of the {agg['n_episodes']} episodes crashed inside mgpp (a bug: tracebacks "
            "above); no success rate was measured",
            file=sys.stderr,
        )
        return 1
    if agg["crashed"]:
        print(
            f"warning: {agg['crashed']} episode(s) crashed inside mgpp (a bug: tracebacks above); "
            "rerun the same command to retry them",
            file=sys.stderr,
        )
    return 0


def add_eval_parser(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser(
        "eval",
        help="closed-loop success rates of a checkpoint (RLBench2 protocol)",
        description="Roll the policy out through the keyframe executor: episode i of a task uses seed "
        "START_SEED + i, ends on success, after MAX_STEPS keyframe actions, or when the executor cannot reach "
        "a predicted pose (a failure with its reason). Writes OUT/eval_info.json (per episode and per task "
        "pc_success) and OUT/episodes.jsonl; an interrupted run rerun with the same arguments skips finished "
        "episodes. Seeds that were training demos of the same task are refused.",
    )
    s.add_argument("--checkpoint", required=True, help="RUN or RUN/checkpoints/STEP (default: last)")
    s.add_argument("--task", required=True, action="append", type=task_arg, help="task (repeat for several)")
    s.add_argument(
        "--episodes", type=positive_int, default=25, help="episodes per task (default 25, RLBench2)"
    )
    s.add_argument(
        "--split",
        choices=EVAL_SPLITS,
        default=None,
        help="scene seeds to evaluate on: dev (seeds from 1000; make every choice here) or test (seeds from "
        "100000; only for numbers you report, never to choose). Default: dev",
    )
    s.add_argument(
        "--start-seed",
        type=int,
        default=None,
        help="seed of episode 0 instead of the split's first (all episodes' seeds must lie in one split)",
    )
    s.add_argument(
        "--max-steps", type=positive_int, default=25, help="keyframe steps per episode (default 25)"
    )
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument(
        "--min-arm-separation",
        type=metres,
        default=None,
        metavar="M",
        help="decode the two arms' targets at least M metres apart (two grippers cannot share one grasp; at "
        "most half the grid's diagonal); default: the checkpoint's recommended decoding (0 = off). Every "
        "decoding choice is made in mgpp.models.decoding, the same for diagnose and validation",
    )
    s.add_argument(
        "--keep-arm-order",
        type=metres,
        default=None,
        metavar="M",
        help="decode the left arm's target at least M metres on the +y side of the right arm's, the sides "
        "their bases stand on (arms that swap sides collide); default: the checkpoint's recommended "
        "decoding (0 = off)",
    )
    s.add_argument(
        "--avoid-noop",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="when the decoded action would leave both arms where they are (each target within one voxel, "
        "grippers unchanged) for the second step in a row, take each arm's best target outside that cube "
        "instead: a deterministic policy would repeat the no-op until the step budget ends; default: the "
        "checkpoint's recommended decoding (on unless it turns it off)",
    )
    s.add_argument("--video", action="store_true", help="write an mp4 per episode to OUT/videos/")
    s.add_argument("--video-cameras", nargs="+", default=["front"], help="cameras side by side in videos")
    s.add_argument(
        "--trace",
        action="store_true",
        help="write OUT/traces/<task>_<index>_seed<seed>.json per episode: each keyframe step's decoded target, "
        "gripper and collision flag per arm, where the arm was before it, and the executor's outcome",
    )
    s.add_argument(
        "--workers",
        type=process_count,
        default=1,
        help="parallel episode processes (default 1; at most the episode count are started, and 64)",
    )
    s.add_argument(
        "--device",
        default="cpu",
        help="where the policy runs: cpu (default), cuda, cuda:N, auto (cuda if available; with --ray: if "
        "the cluster has GPUs)",
    )
    add_ray_flags(s, "episode", gpus=True)
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_eval)


def _cmd_render(args: argparse.Namespace) -> int:
    from mgpp.eval.figures import render_episode

    files = render_episode(args.checkpoint, args.data, args.episode, args.out, args.frames, args.device)
    print(f"{len(files)} grid(s) -> {args.out}")
    return 0


def add_render_parser(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser(
        "render",
        help="picture grids of what the model renders and predicts for a stored episode",
        description="For each sample of one stored episode, a PNG grid: one row per camera (all six, also "
        "those the model never supervises on), columns ground truth | current render | rendered instance map "
        "| leader's predicted next keyframe | follower's | true next keyframe.",
    )
    s.add_argument("--checkpoint", required=True, help="RUN or RUN/checkpoints/STEP (default: last)")
    s.add_argument("--data", required=True, help="dataset folder")
    s.add_argument("--episode", type=int, default=0, help="episode index in the dataset (default 0)")
    s.add_argument("--frames", type=int, nargs="+", help="stored-frame positions (default: every sample)")
    s.add_argument("--out", required=True, help="output folder for the PNGs")
    s.add_argument("--device", default="cpu", help="cpu (default), cuda, cuda:N, auto (cuda if available)")
    s.set_defaults(func=_cmd_render)


def _cmd_compare(args: argparse.Namespace) -> int:
    from mgpp.eval.report import compare

    md, png = compare(args.runs, args.out)
    print(md.read_text().split("\n![")[0])
    print(f"-> {md}, {png}")
    return 0


def add_compare_parser(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser(
        "compare",
        help="table and bar chart of several evaluations (methods x tasks)",
        description="Read eval_info.json files (or folders holding them) and write OUT/comparison.md (mean "
        "success per method and task, with the sample std and count over runs of the same method, e.g. "
        "training seeds) and OUT/comparison.png.",
    )
    s.add_argument("runs", nargs="+", help="eval folders or eval_info.json files")
    s.add_argument("--out", default=".", help="output folder (default: current)")
    s.set_defaults(func=_cmd_compare)


def _cmd_table(args: argparse.Namespace) -> int:
    import shlex

    from mgpp.eval.tables import write_table

    given = [*args.runs, "--out", args.out, "--title", args.title]
    out = write_table(args.runs, args.out, args.title, "mgpp table " + shlex.join(given))
    print(out.read_text(), end="")
    print(f"-> {out}")
    return 0


def add_table_parser(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser(
        "table",
        help="the paper's results table from evaluations: methods x tasks, training seeds, intervals",
        description="Read eval_info.json files (or folders holding them), one per method and training seed, "
        "and write a Markdown table: per method and task the mean success over training seeds with their "
        "range and a 95%% Wilson interval over the pooled episodes, each method's average and average rank "
        "(as the paper's Table 1), and one line per run. All files must be of one split (dev or test); a "
        "method's training seed may appear once.",
    )
    s.add_argument("runs", nargs="+", help="eval folders or eval_info.json files")
    s.add_argument(
        "--out", default="docs/results.md", help="Markdown file to write (default docs/results.md)"
    )
    s.add_argument("--title", default="Success rate (%)", help="the table's heading (the split is appended)")
    s.set_defaults(func=_cmd_table)


def _cmd_curves(args: argparse.Namespace) -> int:
    from mgpp.eval.report import learning_curves

    print(f"-> {learning_curves(args.runs, args.out)}")
    return 0


def add_curves_parser(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser(
        "curves",
        help="learning curves: held-out open-loop accuracy vs training minutes of several runs",
        description="Plot RUN/val.jsonl (written by `mgpp train --val-data DIR --val-every N`) of each run: "
        "translation within one voxel, rotation within 10 degrees and gripper accuracy against training "
        "minutes, one line per run.",
    )
    s.add_argument("runs", nargs="+", metavar="RUN", help="run folders trained with --val-every")
    s.add_argument("--out", required=True, help="PNG file to write")
    s.set_defaults(func=_cmd_curves)
