"""Demonstrations per minute: `mgpp collect` on main's path, on this checkout's, and with two workers.

Main's path (3f6dbc0) is robosuite's `env.step` (the physics equal to the bit, tests/sim/test_control.py)
with glibc's malloc defaults; this checkout's is `FastControl` with `mgpp.allocator`; `--workers 2`
adds a second episode process. Each row is a real collection (six cameras at 128x128 by default,
HDF5 files in a temporary folder) in a child process of its own, one after the other, from the same
seeds, so the three store the same dataset; the rows differ only in time. Wall time includes the
child's start (imports, env build, workers' spawn), as a user's command does.

.venv/bin/python bench/collect.py [--task bimanual_lift_tray] [--demos 8] [--resolution 128]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _machine import machine

ROWS = {  # name -> (path, workers)
    "main (3f6dbc0)": ("main", 1),
    "this checkout": ("this", 1),
    "this, --workers 2": ("this", 2),
}


def one(task: str, demos: int, resolution: int, path: str, workers: int, out: Path) -> dict:
    import mgpp.data.collect as collect_mod
    from mgpp.allocator import keep_freed_memory

    if path == "main":
        make_env = collect_mod.make_env

        def mains_env(cfg):  # robosuite's env.step, as main stepped the executor
            env = make_env(cfg)
            env.executor.control_step = env.env.step
            return env

        collect_mod.make_env = mains_env
    else:
        keep_freed_memory()  # as `mgpp collect` does
    cfg = collect_mod.CollectConfig(task, demos, out, resolution=resolution, progress=False, workers=workers)
    collect_mod.collect(cfg)
    manifest = json.loads((out / "manifest.json").read_text())
    return {"attempts": [(a["seed"], a["success"]) for a in manifest["attempts"]]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="bimanual_lift_tray")
    ap.add_argument("--demos", type=int, default=8)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--_one", nargs=3, help=argparse.SUPPRESS)  # child: path workers out
    args = ap.parse_args()
    if args._one:
        path, workers, out = args._one
        print(json.dumps(one(args.task, args.demos, args.resolution, path, int(workers), Path(out))))
        return
    from mgpp.sim.gl import select_gl_backend

    select_gl_backend()
    print(f"machine: {machine()}")
    print(f"{args.task}, {args.demos} demos at {args.resolution}x{args.resolution}, six cameras")
    print(f"{'path':20s} {'seconds':>8s} {'demos/min':>10s} {'vs main':>8s}")
    base, attempts = None, None
    for name, (path, workers) in ROWS.items():
        with tempfile.TemporaryDirectory() as tmp:
            env = {**os.environ, "MGPP_DEFAULT_MALLOC": "1" if path == "main" else "0"}
            cmd = [sys.executable, __file__, "--task", args.task, "--demos", str(args.demos),
                   "--resolution", str(args.resolution), "--_one", path, str(workers), str(Path(tmp) / "ds")]  # fmt: skip
            t = time.perf_counter()
            res = subprocess.run(cmd, capture_output=True, text=True, env=env)
            seconds = time.perf_counter() - t
        if res.returncode:
            raise SystemExit(f"{name}: failed: {res.stderr.strip()[-2000:]}")
        got = json.loads(res.stdout.strip().splitlines()[-1])["attempts"]
        if attempts is not None and got != attempts:
            raise SystemExit(f"{name}: attempted {got}, not the first row's {attempts}")
        attempts, base = got, base or seconds
        print(f"{name:20s} {seconds:8.1f} {60 * args.demos / seconds:10.1f} {base / seconds:7.2f}x")


if __name__ == "__main__":
    main()
