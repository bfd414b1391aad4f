"""`mgpp view`: the 3D viewer."""

from __future__ import annotations

import argparse
from pathlib import Path

from mgpp.commands.argtypes import layer_names, non_negative_int, tcp_port
from mgpp.errors import UserError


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


def add_view_parser(sub: argparse._SubParsersAction) -> None:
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
        type=tcp_port,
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
        "--step", type=non_negative_int, default=0, help="timeline step shown first (default 0, the start)"
    )
    s.add_argument(
        "--show",
        nargs="+",
        choices=layer_names(),
        metavar="LAYER",
        help="layers to start shown besides the default ones (each has a checkbox on the page): "
        + ", ".join(layer_names()),
    )
    s.add_argument("--hide", nargs="+", choices=layer_names(), metavar="LAYER", help="layers to start hidden")
    s.add_argument("--device", default="cpu", help="where the agent runs: cpu (default), cuda, cuda:N, auto")
    s.add_argument("--no-progress", action="store_true", help="no progress bars")
    s.set_defaults(func=_cmd_view)
