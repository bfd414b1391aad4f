"""`mgpp tasks`, `collect`, `dataset`, `export`, `import`: the sim and data stages."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from mgpp.commands.argtypes import (
    add_ray_flags,
    camera_names,
    positive_int,
    process_count,
    ray_settings,
    task_arg,
)
from mgpp.errors import UserError


def _interrupted() -> int:
    """A Ctrl-C in collect, export or import: their finished episodes are kept, the same command resumes."""
    print("\ninterrupted; finished episodes are on disk. Rerun the same command to resume.", file=sys.stderr)
    return 130


def _cmd_tasks(args: argparse.Namespace) -> int:
    from mgpp.sim.tasks import task_info, task_names

    for name in task_names():
        info = task_info(name)
        print(f"{name}  [{info.source}]")
        print(f"    {info.description}")
        print(
            f"    roles: stabilizing={info.stabilizing_arm}  acting={info.acting_arm}  variations={info.variations}"
        )
        for template in info.instruction_templates:
            print(f'    instruction: "{template}"')
    return 0


def add_tasks_parser(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("tasks", help="list tasks with instructions and arm roles")
    s.set_defaults(func=_cmd_tasks)


def _cmd_collect(args: argparse.Namespace) -> int:
    from mgpp.data.collect import CollectConfig, collect
    from mgpp.data.dataset import format_summary, summarize

    cfg = CollectConfig(
        task=args.task,
        episodes=args.episodes,
        out=Path(args.out),
        seed=args.seed,
        resolution=args.resolution,
        cameras=tuple(args.cameras or camera_names()),
        keep_failed=args.keep_failed,
        fast_render=not args.no_fast_render,
        expert_jitter=args.expert_jitter,
        replay_from=None if args.replay_from is None else Path(args.replay_from),
        workers=args.workers,
        **({} if args.voxel_size is None else {"voxel_size": args.voxel_size}),
        **ray_settings(args, "collect"),
    )
    if args.replay_from is None and args.voxel_size is not None:
        raise UserError("collect: --voxel-size only applies with --replay-from")
    t0 = time.time()
    try:
        collect(cfg)
    except KeyboardInterrupt:
        return _interrupted()
    print(format_summary(summarize(cfg.out)))
    print(f"collected in {time.time() - t0:.0f} s -> {cfg.out}")
    return 0


def add_collect_parser(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser(
        "collect",
        help="collect scripted expert demonstrations to disk (resumable)",
        description="Run a task's scripted expert on seeds S, S+1, ... and store the successful demos, one HDF5 "
        "file per episode plus manifest.json. Interrupt any time; the same command resumes.",
    )
    s.add_argument("--task", required=True, type=task_arg, help="task name (see `mgpp tasks`)")
    s.add_argument("--episodes", type=positive_int, required=True, help="number of successful demos to keep")
    s.add_argument("--out", required=True, help="dataset folder (created; reused to resume)")
    s.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the first attempt (default 0); demonstrations use seeds 0-999, the rest are kept for "
        "evaluation (dev 1000-99999, test 100000-999999: mgpp.sim.splits)",
    )
    s.add_argument("--resolution", type=int, default=128, help="square image size, 8..256 (default 128)")
    s.add_argument("--cameras", nargs="+", default=None, help="cameras to store (default: all six)")
    s.add_argument("--keep-failed", action="store_true", help="also store failed attempts under failed/")
    s.add_argument("--no-fast-render", action="store_true", help="render full-detail meshes (slower)")
    s.add_argument(
        "--expert-jitter",
        type=float,
        default=0.0,
        metavar="M",
        help="DART-style noise: the expert offsets the waypoints its task marks as tolerant by up to M metres "
        "(bimanual_lift_tray: pregrasp in x, y and grasp along the bar, at most 0.02), so the demos also show "
        "states a little off the exact path and the way on from there (default 0: exact demos)",
    )
    s.add_argument(
        "--replay-from",
        metavar="DIR",
        default=None,
        help="instead of the expert, replay each demo of dataset DIR (same task) through the keyframe executor, "
        "its action keyframes discretized as a policy's, and store what the executor observes after each "
        "keyframe step: training samples from the states a closed-loop policy is in (up to ~1.5 cm off the "
        "demo's). Episodes come from DIR's demos in order, from their own seeds",
    )
    s.add_argument(
        "--voxel-size",
        type=positive_int,
        default=None,
        help="with --replay-from: grid side the replayed actions are discretized at (default 50, the cpu "
        "preset; paper 100)",
    )
    s.add_argument(
        "--workers",
        type=process_count,
        default=1,
        help="episode processes (one core each; default 1). Attempts are still stored in seed order, so the "
        "dataset equals a one-process collection's",
    )
    add_ray_flags(s, "attempt")
    s.set_defaults(func=_cmd_collect)


def _cmd_export(args: argparse.Namespace) -> int:
    from mgpp.data.lerobot import export_lerobot

    t0 = time.time()
    try:
        info = export_lerobot(
            args.dataset,
            args.out,
            args.crf,
            progress=not args.no_progress,
            fast_render=not args.no_fast_render,
        )
    except KeyboardInterrupt:
        return _interrupted()
    print(
        f"exported {info['total_episodes']} episodes, {info['total_frames']} frames at {info['fps']} fps, "
        f"as a LeRobot {info['codebase_version']} dataset in {time.time() - t0:.0f} s -> {args.out}"
    )
    return 0


def add_export_parser(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser(
        "export",
        help="write a dataset folder in another format (LeRobotDataset v3.0), resumable",
        description="Write DATASET as a LeRobotDataset (v3.0) at OUT: one frame per 20 Hz control step with both "
        "arms' state and the commanded action, the cameras' RGB as AV1 videos (the steps between stored "
        "frames rendered again from the recorded simulator states), depth and instance masks exact in the "
        "Parquet files, keyframes and the instruction in the metadata (docs/lerobot.md). Interrupt any time; "
        "the same command resumes.",
    )
    s.add_argument("--format", required=True, choices=["lerobot"], help="the format to write: lerobot")
    s.add_argument("dataset", metavar="DATASET", help="dataset folder (made by `mgpp collect`)")
    s.add_argument("out", metavar="OUT", help="new folder for the export (reused to resume)")
    s.add_argument(
        "--crf",
        type=int,
        default=30,
        help="AV1 quality, 0..63, lower is closer to the renders and larger (default 30, LeRobot's)",
    )
    s.add_argument(
        "--no-fast-render",
        action="store_true",
        help="render the steps between stored frames with full-detail meshes (for data collected so)",
    )
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_export)


def _cmd_import(args: argparse.Namespace) -> int:
    from mgpp.data.dataset import format_summary, summarize
    from mgpp.data.lerobot import import_lerobot

    try:
        import_lerobot(args.src, args.out, progress=not args.no_progress)
    except KeyboardInterrupt:
        return _interrupted()
    print(format_summary(summarize(Path(args.out))))
    return 0


def add_import_parser(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser(
        "import",
        help="read a dataset in another format (LeRobotDataset v3, as `mgpp export` writes it) into a dataset folder",
        description="Read the LeRobot dataset IN back into a dataset folder OUT that trains to the same samples "
        "(RGB within the video codec's tolerance, the rest exact). A LeRobot dataset without depth, instance "
        "masks or camera calibration, or without mgpp's episode metadata, is refused. Resumable.",
    )
    s.add_argument("--format", required=True, choices=["lerobot"], help="the format to read: lerobot")
    s.add_argument("src", metavar="IN", help="LeRobot dataset folder (the one with meta/info.json)")
    s.add_argument("out", metavar="OUT", help="new dataset folder (reused to resume)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_import)


def _cmd_dataset(args: argparse.Namespace) -> int:
    from mgpp.data.dataset import format_summary, incomplete_writes, summarize, validate_dataset

    if args.action == "inspect":
        print(format_summary(summarize(Path(args.dir))))
        if args.picture:
            from mgpp.data.dataset import episode_path
            from mgpp.data.preview import write_frame_grid

            path = write_frame_grid(
                episode_path(Path(args.dir), args.episode), Path(args.picture), args.frame
            )
            print(f"picture of episode {args.episode}, stored frame {args.frame} -> {path}")
        return 0
    problems = validate_dataset(Path(args.dir))
    for line in incomplete_writes(Path(args.dir)):
        print(f"note: {line}")
    for line in problems:
        print(f"error: {line}", file=sys.stderr)
    if problems:
        print(f"{len(problems)} problem(s) in {args.dir}", file=sys.stderr)
        return 1
    print(f"{args.dir}: all episode files valid")
    return 0


def add_dataset_parser(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("dataset", help="inspect or validate a dataset folder")
    s.add_argument(
        "action", choices=["inspect", "validate"], help="inspect: summary; validate: check every file"
    )
    s.add_argument("dir", help="dataset folder")
    s.add_argument("--picture", metavar="PNG", help="inspect: also write cameras x (RGB | instances | depth)")
    s.add_argument("--episode", type=int, default=0, help="episode index for --picture (default 0)")
    s.add_argument("--frame", type=int, default=0, help="stored-frame position for --picture (default 0)")
    s.set_defaults(func=_cmd_dataset)
