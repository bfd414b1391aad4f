"""`mgpp` command line: a thin layer over the subpackages (sim -> data -> ...)."""

from __future__ import annotations

import argparse
import errno
import os
import sys
import textwrap
import time
import traceback
from pathlib import Path

from mgpp import __version__
from mgpp.errors import UserError
from mgpp.sim.gl import gl_setting_problem
from mgpp.sim.splits import EVAL_SPLITS


def _task_weight(text: str) -> tuple[str, float]:
    """argparse type: TASK=W with W a number > 0 (`mgpp train --task-weights`)."""
    name, sep, value = text.partition("=")
    try:
        w = float(value)
    except ValueError:
        w = float("nan")
    if not sep or not name or not (w > 0 and w < float("inf")):
        raise argparse.ArgumentTypeError(f"expected TASK=W with W > 0, got {text!r}")
    return name, w


def _int_at_least(text: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
    return value


def _positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (a count of steps, episodes, demos, workers)."""
    return _int_at_least(text, 1)


MAX_PROCESSES = 64  # --workers of collect, eval and quickstart: each is a simulator process (and a policy)


def _process_count(text: str) -> int:
    """argparse type: a count of simulator processes, 1..MAX_PROCESSES (1000 would start 1000 simulators)."""
    value = _int_at_least(text, 1)
    if value > MAX_PROCESSES:
        raise argparse.ArgumentTypeError(f"must be at most {MAX_PROCESSES} (one process each), got {value}")
    return value


def _non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0 (`mgpp train --workers`: 0 = no worker processes)."""
    return _int_at_least(text, 0)


def _metres(text: str) -> float:
    """argparse type: a finite distance >= 0 in metres."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of metres, got {text!r}") from None
    if not 0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite distance >= 0, got {text}")
    return value


def _gpu_share(text: str) -> float:
    """argparse type: a GPU share per Ray task, in (0, 1] or a whole number of GPUs."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of GPUs, got {text!r}") from None
    if not (0 < value <= 1 or (value > 1 and value.is_integer() and value < float("inf"))):
        raise argparse.ArgumentTypeError(f"must be a share in (0, 1] or a whole number, got {text}")
    return value


def _add_ray_flags(s: argparse.ArgumentParser, unit: str, gpus: bool = False) -> None:
    """`--ray [ADDRESS]` and the resources of each task (`mgpp collect`, `mgpp eval`; docs/cluster.md)."""
    s.add_argument(
        "--ray",
        nargs="?",
        const="",
        default=None,
        metavar="ADDRESS",
        help=f"run the {unit}s as tasks on a Ray cluster instead of --workers processes here (needs the "
        "'ray' extra, with mgpp, on every node); this process still writes --out alone. ADDRESS: HOST:PORT "
        "of the head (`ray start --head`), ray://HOST:10001 (Ray Client), auto (a cluster started on this "
        "machine) or local (a new one here); without it Ray looks at $RAY_ADDRESS, then for a cluster on "
        "this machine, else starts one",
    )
    s.add_argument(
        "--ray-cpus",
        type=_positive_int,
        default=None,
        metavar="N",
        help=f"with --ray: CPUs each {unit} task reserves and renders with (default 1)",
    )
    if gpus:
        s.add_argument(
            "--ray-gpus",
            type=_gpu_share,
            default=None,
            metavar="F",
            help=f"with --ray and the policy on CUDA (--device cuda or auto on a cluster with GPUs): the share "
            f"of a GPU each {unit} task reserves (default 0.25: four episodes per GPU)",
        )


def _ray_settings(args: argparse.Namespace, command: str) -> dict:
    """The Config fields of the --ray flags given; --ray-cpus / --ray-gpus without --ray are refused."""
    given = {k: v for k in ("ray_cpus", "ray_gpus") if (v := getattr(args, k, None)) is not None}
    if args.ray is None:
        if given:
            flag = "--" + next(iter(given)).replace("_", "-")
            raise UserError(f"{command}: {flag} only applies with --ray")
        return {}
    return {"ray": args.ray, **given}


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


def _cmd_collect(args: argparse.Namespace) -> int:
    from mgpp.data.collect import CollectConfig, collect
    from mgpp.data.dataset import format_summary, summarize

    cfg = CollectConfig(
        task=args.task,
        episodes=args.episodes,
        out=Path(args.out),
        seed=args.seed,
        resolution=args.resolution,
        cameras=tuple(args.cameras or _cameras()),
        keep_failed=args.keep_failed,
        fast_render=not args.no_fast_render,
        expert_jitter=args.expert_jitter,
        replay_from=None if args.replay_from is None else Path(args.replay_from),
        workers=args.workers,
        **({} if args.voxel_size is None else {"voxel_size": args.voxel_size}),
        **_ray_settings(args, "collect"),
    )
    if args.replay_from is None and args.voxel_size is not None:
        raise UserError("collect: --voxel-size only applies with --replay-from")
    t0 = time.time()
    try:
        collect(cfg)
    except KeyboardInterrupt:
        print(
            "\ninterrupted; finished episodes are on disk. Rerun the same command to resume.", file=sys.stderr
        )
        return 130
    print(format_summary(summarize(cfg.out)))
    print(f"collected in {time.time() - t0:.0f} s -> {cfg.out}")
    return 0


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
        print(
            "\ninterrupted; finished episodes are on disk. Rerun the same command to resume.", file=sys.stderr
        )
        return 130
    print(
        f"exported {info['total_episodes']} episodes, {info['total_frames']} frames at {info['fps']} fps, "
        f"as a LeRobot {info['codebase_version']} dataset in {time.time() - t0:.0f} s -> {args.out}"
    )
    return 0


def _cmd_import(args: argparse.Namespace) -> int:
    from mgpp.data.dataset import format_summary, summarize
    from mgpp.data.lerobot import import_lerobot

    try:
        import_lerobot(args.src, args.out, progress=not args.no_progress)
    except KeyboardInterrupt:
        print(
            "\ninterrupted; finished episodes are on disk. Rerun the same command to resume.", file=sys.stderr
        )
        return 130
    print(format_summary(summarize(Path(args.out))))
    return 0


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
        summary = Trainer(cfg, tc, resume=args.resume, allow_new_data=args.allow_new_data, given=given).fit()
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
        **_ray_settings(args, "eval"),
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


def _cmd_release(args: argparse.Namespace) -> int:
    from mgpp.train.checkpoint import MODEL_FILE, export_release

    out = export_release(Path(args.checkpoint), Path(args.out), fp16=not args.fp32)
    size = (out / MODEL_FILE).stat().st_size / 2**20
    print(f"released {args.checkpoint} -> {out} ({size:.1f} MiB of weights)")
    return 0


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


def _cmd_render(args: argparse.Namespace) -> int:
    from mgpp.eval.figures import render_episode

    files = render_episode(args.checkpoint, args.data, args.episode, args.out, args.frames, args.device)
    print(f"{len(files)} grid(s) -> {args.out}")
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from mgpp.eval.report import compare

    md, png = compare(args.runs, args.out)
    print(md.read_text().split("\n![")[0])
    print(f"-> {md}, {png}")
    return 0


def _cmd_table(args: argparse.Namespace) -> int:
    import shlex

    from mgpp.eval.tables import write_table

    given = [*args.runs, "--out", args.out, "--title", args.title]
    out = write_table(args.runs, args.out, args.title, "mgpp table " + shlex.join(given))
    print(out.read_text(), end="")
    print(f"-> {out}")
    return 0


def _cmd_curves(args: argparse.Namespace) -> int:
    from mgpp.eval.report import learning_curves

    print(f"-> {learning_curves(args.runs, args.out)}")
    return 0


def _cmd_view(args: argparse.Namespace) -> int:
    from mgpp.view.server import ViewConfig, serve

    if args.data is None and args.trace is None:
        raise UserError("view: give a source: --data DIR (an episode) or --trace FILE (a rollout)")
    if args.trace is not None and args.episode is not None:
        raise UserError("view: --episode only applies with --data (a trace is one episode)")
    if args.data is not None and args.resolution is not None:
        raise UserError("view: --resolution only applies with --trace (an episode's images are stored)")
    cfg = ViewConfig(
        data=None if args.data is None else Path(args.data), episode=args.episode or 0,
        trace=None if args.trace is None else Path(args.trace), checkpoint=args.checkpoint, port=args.port,
        host=args.host, device=args.device, resolution=args.resolution, step=args.step,
        show=tuple(args.show or ()), hide=tuple(args.hide or ()), progress=not args.no_progress,
    )  # fmt: skip
    return serve(cfg)


def _layers() -> tuple[str, ...]:
    from mgpp.view.layers import LAYERS

    return tuple(LAYERS)


def _port(text: str) -> int:
    """argparse type: a TCP port 0..65535 (0: any free port)."""
    value = _int_at_least(text, 0)
    if value > 65535:
        raise argparse.ArgumentTypeError(f"a port is at most 65535, got {value}")
    return value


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


def _cameras() -> tuple[str, ...]:
    from mgpp.sim.types import CAMERAS

    return CAMERAS


def _methods() -> tuple[str, ...]:
    # the names only, without importing torch for `mgpp --help`
    return ("peract2", "gs", "manigaussian", "task_gs", "mgpp")


def _task_arg(name: str) -> str:
    from mgpp.sim.tasks import task_names

    if name not in task_names():
        raise argparse.ArgumentTypeError(f"unknown task {name!r}; `mgpp tasks` lists them")
    return name


def build_parser() -> argparse.ArgumentParser:
    from mgpp.quickstart import EXPECTED_MINUTES  # light: the stages import their modules when they run

    p = argparse.ArgumentParser(
        prog="mgpp",
        description=textwrap.dedent(
            """\
            ManiGaussian++ re-implemented: bimanual manipulation on MuJoCo/robosuite.
            Two Franka Pandas, six cameras, RLBench2-style tasks and scripted experts.

            Flow: mgpp collect -> mgpp train -> mgpp eval / render / compare.
            `mgpp quickstart` (make demo) runs all of it at a small scale."""
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"mgpp {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    s = sub.add_parser("tasks", help="list tasks with instructions and arm roles")
    s.set_defaults(func=_cmd_tasks)

    s = sub.add_parser(
        "collect",
        help="collect scripted expert demonstrations to disk (resumable)",
        description="Run a task's scripted expert on seeds S, S+1, ... and store the successful demos, one HDF5 "
        "file per episode plus manifest.json. Interrupt any time; the same command resumes.",
    )
    s.add_argument("--task", required=True, type=_task_arg, help="task name (see `mgpp tasks`)")
    s.add_argument("--episodes", type=_positive_int, required=True, help="number of successful demos to keep")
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
        type=_positive_int,
        default=None,
        help="with --replay-from: grid side the replayed actions are discretized at (default 50, the cpu "
        "preset; paper 100)",
    )
    s.add_argument(
        "--workers",
        type=_process_count,
        default=1,
        help="episode processes (one core each; default 1). Attempts are still stored in seed order, so the "
        "dataset equals a one-process collection's",
    )
    _add_ray_flags(s, "attempt")
    s.set_defaults(func=_cmd_collect)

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
    s.add_argument("--method", choices=_methods(), help="ablation method (default mgpp)")
    s.add_argument("--preset", choices=["cpu", "paper"], help="network sizes (default cpu)")
    s.add_argument(
        "--config",
        metavar="JSON",
        help="agent config file (a run's config.json works); replaces --method/--preset",
    )
    s.add_argument("--steps", type=_positive_int, default=None, help="total optimizer steps (default 1000)")
    s.add_argument(
        "--batch-size", type=_positive_int, default=None, help="samples per process and step (default 1)"
    )
    s.add_argument(
        "--optimizer", default=None, choices=["adamw", "lamb"], help="adamw (default) or lamb (upstream)"
    )
    s.add_argument(
        "--lr", type=float, default=None, help="peak learning rate (default 1e-3; upstream LAMB 5e-4)"
    )
    s.add_argument(
        "--warmup", type=_non_negative_int, default=None, help="linear warm-up steps (default 200)"
    )
    s.add_argument(
        "--schedule", default=None, choices=["cosine", "constant"], help="after warm-up (default cosine)"
    )
    s.add_argument(
        "--workers",
        type=_non_negative_int,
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
        type=_task_weight,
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
        "--log-every", type=_positive_int, default=None, help="steps between metric lines (default 10)"
    )
    s.add_argument(
        "--image-every",
        type=_non_negative_int,
        default=None,
        help="steps between TensorBoard image grids (default 200; 0: off)",
    )
    s.add_argument(
        "--save-every", type=_positive_int, default=None, help="steps between checkpoints (default 500)"
    )
    s.add_argument("--device", default=None, help="auto (cuda if available), cpu, cuda, cuda:N")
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
        type=_non_negative_int,
        default=None,
        help="steps between validations -> RUN/val.jsonl (0: off)",
    )
    s.add_argument(
        "--val-samples", type=_positive_int, default=None, help="held-out samples per validation (default 48)"
    )
    s.set_defaults(func=_cmd_train)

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
    s.add_argument("--episodes", type=_positive_int, help="first N episodes per folder (default: all)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_replay)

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
        "--max-samples", type=_positive_int, help="evenly spaced subset of the samples (default: all)"
    )
    s.add_argument(
        "--render-cameras", nargs="*", default=["front", "overhead"], help="cameras for PSNR (none: skip)"
    )
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_diagnose)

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

    s = sub.add_parser("dataset", help="inspect or validate a dataset folder")
    s.add_argument(
        "action", choices=["inspect", "validate"], help="inspect: summary; validate: check every file"
    )
    s.add_argument("dir", help="dataset folder")
    s.add_argument("--picture", metavar="PNG", help="inspect: also write cameras x (RGB | instances | depth)")
    s.add_argument("--episode", type=int, default=0, help="episode index for --picture (default 0)")
    s.add_argument("--frame", type=int, default=0, help="stored-frame position for --picture (default 0)")
    s.set_defaults(func=_cmd_dataset)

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
    s.add_argument("--task", required=True, action="append", type=_task_arg, help="task (repeat for several)")
    s.add_argument(
        "--episodes", type=_positive_int, default=25, help="episodes per task (default 25, RLBench2)"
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
        "--max-steps", type=_positive_int, default=25, help="keyframe steps per episode (default 25)"
    )
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument(
        "--min-arm-separation",
        type=_metres,
        default=None,
        metavar="M",
        help="decode the two arms' targets at least M metres apart (two grippers cannot share one grasp; at "
        "most half the grid's diagonal); default: the checkpoint's recommended decoding (0 = off). Every "
        "decoding choice is made in mgpp.models.decoding, the same for diagnose and validation",
    )
    s.add_argument(
        "--keep-arm-order",
        type=_metres,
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
        type=_process_count,
        default=1,
        help="parallel episode processes (default 1; at most the episode count are started, and 64)",
    )
    s.add_argument(
        "--device",
        default="cpu",
        help="where the policy runs: cpu (default), cuda, cuda:N, auto (cuda if available; with --ray: if "
        "the cluster has GPUs)",
    )
    _add_ray_flags(s, "episode", gpus=True)
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_eval)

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

    s = sub.add_parser(
        "view",
        help="interactive 3D viewer in a browser: an episode, a checkpoint's Gaussians and decisions, a rollout",
        description="Serve a page on localhost (viser; any browser, no GPU needed) with one keyframe step at a "
        "time and a slider over the steps. An episode (--data): the six cameras' frusta with their RGB, depth "
        "or instance images, the fused point cloud, the occupied voxels, both arms' next keyframe targets "
        "(position, orientation frame, gripper open or closed) and the keyframe path. With --checkpoint also "
        "the agent's Gaussians (as splats, coloured by RGB or instance class), the leader's and follower's "
        "predicted next-keyframe Gaussians, each arm's translation heatmap as a thresholded voxel cloud and "
        "the targets its recommended decoding picks, beside the expert's. A rollout (--trace): the trace's "
        "actions replayed from its seed through the executor, each step's move coloured by its outcome. "
        "Everything is computed first, then the address is printed; Ctrl-C stops the server.",
    )
    src = s.add_mutually_exclusive_group()  # one of the two: checked by the command (one line, exit 2)
    src.add_argument("--data", metavar="DIR", help="dataset folder: show one of its episodes")
    src.add_argument(
        "--trace",
        metavar="FILE",
        help="a rollout: a trace file of `mgpp eval --trace` (OUT/traces/<task>_<index>_seed<seed>.json)",
    )
    s.add_argument(
        "--episode", type=int, default=None, help="with --data: episode index in the dataset (default 0)"
    )
    s.add_argument(
        "--checkpoint", help="RUN or RUN/checkpoints/STEP (default: last): also its Gaussians and decisions"
    )
    s.add_argument(
        "--port",
        type=_port,
        default=8080,
        help="port to serve on (default 8080); if it is in use the next free one is taken and printed; 0: any",
    )
    s.add_argument(
        "--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)"
    )
    s.add_argument(
        "--resolution",
        type=int,
        default=None,
        help="with --trace: camera image size of the replay (default: the checkpoint's training images, else 128)",
    )
    s.add_argument(
        "--step", type=_non_negative_int, default=0, help="timeline step shown first (default 0, the start)"
    )
    s.add_argument(
        "--show",
        nargs="+",
        choices=_layers(),
        metavar="LAYER",
        help="layers to start shown besides the default ones (each has a checkbox on the page): "
        + ", ".join(_layers()),
    )
    s.add_argument("--hide", nargs="+", choices=_layers(), metavar="LAYER", help="layers to start hidden")
    s.add_argument("--device", default="cpu", help="where the agent runs: cpu (default), cuda, cuda:N, auto")
    s.add_argument("--no-progress", action="store_true", help="no progress bars")
    s.set_defaults(func=_cmd_view)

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

    s = sub.add_parser(
        "quickstart",
        help="the main job at a small scale (what `make demo` runs)",
        description="Collect demos of one task, train the agent at the cpu preset, evaluate a few episodes "
        "(with videos), render prediction grids and write OUT/report.md. Defaults take "
        f"{EXPECTED_MINUTES[0]}-{EXPECTED_MINUTES[1]} minutes on a 2-core CPU after the install, depending on "
        "the host (docs/demo.md); flags scale it up. Every stage resumes when the command is rerun.",
    )
    s.add_argument(
        "--task", default="bimanual_lift_tray", type=_task_arg, help="task (default bimanual_lift_tray)"
    )
    s.add_argument("--demos", type=_positive_int, default=50, help="expert demos to collect (default 50)")
    s.add_argument("--steps", type=_positive_int, default=1200, help="training steps (default 1200)")
    s.add_argument("--episodes", type=_positive_int, default=10, help="evaluation episodes (default 10)")
    s.add_argument("--method", default="mgpp", choices=_methods(), help="agent (default mgpp)")
    s.add_argument("--resolution", type=int, default=128, help="camera image size (default 128)")
    s.add_argument(
        "--workers", type=_process_count, default=2, help="collection and evaluation processes (default 2)"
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
    return p


# What the system refuses whatever mgpp does: a full disk or quota, a file over the size limit (ulimit -f,
# the filesystem's), a read-only filesystem, no permission
SYSTEM_REFUSALS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EACCES, errno.EPERM})


def _system_refusal(e: BaseException) -> str | None:
    """One line for an OSError the system raised on a named file for one of `SYSTEM_REFUSALS` (the user's
    disk, mount or permissions to fix, not a bug in mgpp); None for anything else."""
    if isinstance(e, OSError) and e.errno in SYSTEM_REFUSALS and e.filename is not None:
        return f"{e.filename}: {e.strerror or e}"
    return None


def main(argv: list[str] | None = None) -> int:
    from mgpp.allocator import keep_freed_memory

    keep_freed_memory()  # big tensors stay in the heap between passes (no page-fault storms)
    gl_problem = gl_setting_problem()  # before parsing: checking a task name imports mujoco
    if gl_problem is not None:
        print(f"mgpp: error: {gl_problem}", file=sys.stderr)
        return 2
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except UserError as e:  # a mistake in what was given: one line, no traceback
        print(f"mgpp {args.command}: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader went away (`mgpp dataset inspect DIR | head`): not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the exit-time flush stays quiet
        return 141  # what a shell reports for a process ended by SIGPIPE
    except Exception as e:  # anything else is ours to fix (keep the traceback), but what the system refused
        refused = _system_refusal(e)
        if refused is not None:
            print(f"mgpp {args.command}: error: {refused}", file=sys.stderr)
            return 2
        traceback.print_exc()
        print(
            f"mgpp {args.command}: internal error (a bug in mgpp {__version__}, not in your input); "
            "please report it with the traceback above",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
