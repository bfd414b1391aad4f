"""argparse types and shared flags of the `mgpp` subcommands: each refuses a bad value in one line."""

from __future__ import annotations

import argparse

from mgpp.errors import UserError


def task_weight(text: str) -> tuple[str, float]:
    """argparse type: TASK=W with W a number > 0 (`mgpp train --task-weights`)."""
    name, sep, value = text.partition("=")
    try:
        w = float(value)
    except ValueError:
        w = float("nan")
    if not sep or not name or not (w > 0 and w < float("inf")):
        raise argparse.ArgumentTypeError(f"expected TASK=W with W > 0, got {text!r}")
    return name, w


def int_at_least(text: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (a count of steps, episodes, demos, workers)."""
    return int_at_least(text, 1)


MAX_PROCESSES = 64  # --workers of collect, eval and quickstart: each is a simulator process (and a policy)


def process_count(text: str) -> int:
    """argparse type: a count of simulator processes, 1..MAX_PROCESSES (1000 would start 1000 simulators)."""
    value = int_at_least(text, 1)
    if value > MAX_PROCESSES:
        raise argparse.ArgumentTypeError(f"must be at most {MAX_PROCESSES} (one process each), got {value}")
    return value


def non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0 (`mgpp train --workers`: 0 = no worker processes)."""
    return int_at_least(text, 0)


def metres(text: str) -> float:
    """argparse type: a finite distance >= 0 in metres."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of metres, got {text!r}") from None
    if not 0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite distance >= 0, got {text}")
    return value


def gpu_share(text: str) -> float:
    """argparse type: a GPU share per Ray task, in (0, 1] or a whole number of GPUs."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of GPUs, got {text!r}") from None
    if not (0 < value <= 1 or (value > 1 and value.is_integer() and value < float("inf"))):
        raise argparse.ArgumentTypeError(f"must be a share in (0, 1] or a whole number, got {text}")
    return value


def tcp_port(text: str) -> int:
    """argparse type: a TCP port 0..65535 (0: any free port)."""
    value = int_at_least(text, 0)
    if value > 65535:
        raise argparse.ArgumentTypeError(f"a port is at most 65535, got {value}")
    return value


def task_arg(name: str) -> str:
    from mgpp.sim.tasks import task_names

    if name not in task_names():
        raise argparse.ArgumentTypeError(f"unknown task {name!r}; `mgpp tasks` lists them")
    return name


def camera_names() -> tuple[str, ...]:
    from mgpp.sim.types import CAMERAS

    return CAMERAS


def method_names() -> tuple[str, ...]:
    # the names only, without importing torch for `mgpp --help`
    return ("peract2", "gs", "manigaussian", "task_gs", "mgpp")


def layer_names() -> tuple[str, ...]:
    from mgpp.view.layers import LAYERS

    return tuple(LAYERS)


def add_ray_flags(s: argparse.ArgumentParser, unit: str, gpus: bool = False) -> None:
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
        type=positive_int,
        default=None,
        metavar="N",
        help=f"with --ray: CPUs each {unit} task reserves and renders with (default 1)",
    )
    if gpus:
        s.add_argument(
            "--ray-gpus",
            type=gpu_share,
            default=None,
            metavar="F",
            help=f"with --ray and the policy on CUDA (--device cuda or auto on a cluster with GPUs): the share "
            f"of a GPU each {unit} task reserves (default 0.25: four episodes per GPU)",
        )


def ray_settings(args: argparse.Namespace, command: str) -> dict:
    """The Config fields of the --ray flags given; --ray-cpus / --ray-gpus without --ray are refused."""
    given = {k: v for k in ("ray_cpus", "ray_gpus") if (v := getattr(args, k, None)) is not None}
    if args.ray is None:
        if given:
            flag = "--" + next(iter(given)).replace("_", "-")
            raise UserError(f"{command}: {flag} only applies with --ray")
        return {}
    return {"ray": args.ray, **given}
