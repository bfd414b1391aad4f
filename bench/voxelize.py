"""Voxelization speed: six 128x128 cameras of a real scene into the paper's 100^3 and the CPU preset 50^3.

.venv/bin/python bench/voxelize.py [--task bimanual_lift_tray] [--resolution 128] [--repeats 20]

The point clouds come from BimanualEnv observations (seeds 0..3, all six cameras), merged with
`point_cloud` and padded into a batch with `pad_clouds`; batch 4 holds the four seeds, batch 1 the first.
Times are medians of `voxelize` alone (the back-projection is timed separately), on CPU and, when
present, CUDA (synchronized).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from _machine import machine
from mgpp.geometry.voxel import (
    CPU_VOXEL_SIZE,
    PAPER_VOXEL_SIZE,
    SCENE_BOUNDS,
    pad_clouds,
    point_cloud,
    voxelize,
)
from mgpp.sim.env import BimanualEnv
from mgpp.sim.types import CAMERAS


def median_ms(fn: Callable[[], object], repeats: int, sync: Callable[[], None]) -> float:
    fn()  # warm-up: allocator, kernels
    sync()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="bimanual_lift_tray")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    print(f"machine: {machine()}, torch {torch.__version__}, {torch.get_num_threads()} threads")

    env = BimanualEnv(args.task, resolution=args.resolution)
    observations = [env.reset(seed=s) for s in range(4)]
    env.close()
    frames = observations[0].cameras
    ms = median_ms(lambda: point_cloud(frames, CAMERAS), args.repeats, lambda: None)
    clouds = [point_cloud(o.cameras, CAMERAS) for o in observations]
    n_in = sum(int(((p >= SCENE_BOUNDS[:3]) & (p <= SCENE_BOUNDS[3:])).all(1).sum()) for p, _ in clouds) / 4
    print(
        f"point_cloud (6 cameras at {args.resolution}x{args.resolution}, numpy back-projection): {ms:.1f} ms; "
        f"{len(clouds[0][0])} valid points, {n_in:.0f} inside SCENE_BOUNDS on average"
    )

    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for device in devices:
        sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
        for batch in (1, 4):
            pts, rgb, valid = (t.to(device) for t in pad_clouds(clouds[:batch]))
            for size in (PAPER_VOXEL_SIZE, CPU_VOXEL_SIZE):
                run = lambda p=pts, c=rgb, v=valid, s=size: voxelize(p, c, SCENE_BOUNDS, s, valid=v)  # noqa: E731
                ms = median_ms(run, args.repeats, sync)
                print(
                    f"voxelize {device} batch {batch}, {pts.shape[1]} points/element -> {size}^3: "
                    f"median {ms:.1f} ms ({ms / batch:.1f} ms per element)"
                )


if __name__ == "__main__":
    main()
