"""Training-sample loader speed: samples per second of the trainer's loader (`step_loader`: StepSampler
batches, task-uniform draws) at num_workers 0 and 2, on a small
dataset collected into a temporary folder (one per task); then the time `build_inputs` takes to turn one
collated batch into model inputs (six-camera voxel grid at the CPU preset and at 100^3, anchors, cached
language tokens).

.venv/bin/python bench/samples.py [--resolution 128] [--episodes 2] [--batches 20] [--batch-size 8]
"""

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from _machine import machine
from mgpp.data.collect import CollectConfig, collect
from mgpp.data.samples import SampleDataset, build_samples, task_uniform_weights
from mgpp.geometry.voxel import CPU_VOXEL_SIZE, PAPER_VOXEL_SIZE
from mgpp.models.inputs import InputConfig, build_inputs
from mgpp.models.language import LanguageEncoder
from mgpp.sim.types import CAMERAS
from mgpp.train.sampler import step_loader


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", nargs="+", default=["bimanual_handover_item_easy", "bimanual_push_box"])
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--cameras", nargs="+", default=list(CAMERAS))
    ap.add_argument("--episodes", type=int, default=2, help="episodes per task")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--batches", type=int, default=20, help="timed batches per setting (after 2 warm-up)")
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    args = ap.parse_args()
    print(f"machine: {machine()}")
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        dirs = []
        for task in args.tasks:
            out = Path(tmp) / task
            cfg = CollectConfig(task, args.episodes, out, resolution=args.resolution, cameras=args.cameras)
            collect(cfg)
            dirs.append(out)
        index = build_samples(dirs, args.cameras)
        print(
            f"collected {len(dirs)} tasks x {args.episodes} episodes ({len(index)} samples) at "
            f"{args.resolution}x{args.resolution}, {len(args.cameras)} cameras in {time.perf_counter() - t:.1f} s"
        )
        ds = SampleDataset(index, args.cameras)
        warm = 2
        for workers in args.workers:
            weights = task_uniform_weights(index)
            loader = step_loader(ds, weights, args.batch_size, 0, workers, total_steps=args.batches + warm)
            it = iter(loader)
            for _ in range(warm):  # worker start-up and first file opens are not the steady rate
                next(it)
            t = time.perf_counter()
            count = sum(len(b["task"]) for b in it)
            dt = time.perf_counter() - t
            print(
                f"num_workers {workers}, batch {args.batch_size}: {count / dt:.1f} samples/s "
                f"({count} samples in {dt:.2f} s)"
            )
            del it, loader
        batch = next(iter(step_loader(ds, task_uniform_weights(index), args.batch_size, 0, num_workers=0)))
        language = LanguageEncoder()
        for size in (CPU_VOXEL_SIZE, PAPER_VOXEL_SIZE):
            cfg = InputConfig(cameras=tuple(args.cameras), voxel_size=size)
            build_inputs(batch, cfg, language)  # warm-up, fills the language cache
            times = []
            for _ in range(5):
                t = time.perf_counter()
                build_inputs(batch, cfg, language)
                times.append(time.perf_counter() - t)
            print(
                f"build_inputs, batch {args.batch_size}, {size}^3: {statistics.median(times) * 1e3:.1f} ms "
                f"per batch (median of 5)"
            )


if __name__ == "__main__":
    main()
