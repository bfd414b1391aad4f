"""Rasterizer speed: forward and forward+backward median ms, peak memory and work counts per backend.

.venv/bin/python bench/render.py [--sizes 4096 16384 65536] [--resolutions 64 128 256] [--channels 6]

The scene is real: the four fixed cameras of a simulator scene (bimanual_lift_tray, seed 0) are
back-projected into a coloured surface point cloud; N Gaussians are drawn from it with 2 mm jitter,
random rotations and 2-12 mm scales; colors are RGB plus instance logits (C = 6 by default). It is
rendered from the front camera. gsplat's own pure-PyTorch reference (bench/_gsplat_peer.py: gsplat's
code with CPU stand-ins for its CUDA-only pieces) runs side by side as the peer.

"overlap" counts pixel-Gaussian pairs with alpha >= 1/255, "contrib" those left after the 1e-4
transmittance early stop, "tile" those a 16x16-tiled renderer evaluates. "%peak" is the C++ backend's
implied arithmetic rate (an estimate: FWD_FLOPS + BWD_FLOPS per contributing pair, see below) as a
fraction of this CPU's measured fp32 matmul rate.
"""

from __future__ import annotations

import argparse
import ctypes
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from _machine import machine
from _scenes import surface_gaussians
from mgpp.geometry.cameras import invert_rigid
from mgpp.render import cpu_backend, project, rasterize

# Arithmetic per contributing pair, counted from csrc/rasterize_cpu.cpp (K = C + 1 with depth):
# forward: offsets 2, sigma 7, exp ~10, alpha/T 4, accumulate 2K; backward: sigma 7, exp ~10,
# T undo and weights 4, per channel 6K, shape and opacity gradients ~20.
FWD_FLOPS = lambda k: 23 + 2 * k  # noqa: E731
BWD_FLOPS = lambda k: 41 + 6 * k  # noqa: E731
SCENE_LO, SCENE_HI = np.array([-0.5, -0.7, 0.75]), np.array([0.5, 0.7, 1.5])  # metres: table and workspace


def table_scene(n_max: int, channels: int) -> tuple[torch.Tensor, torch.Tensor, np.ndarray, np.ndarray]:
    """Surface points [M, 3], colors [M, C] and the front camera (intrinsics at 128 px, camera-to-world)."""
    from mgpp.geometry.pointcloud import backproject
    from mgpp.sim.env import BimanualEnv
    from mgpp.sim.gl import select_gl_backend

    select_gl_backend()
    cams = ["front", "overhead", "over_shoulder_left", "over_shoulder_right"]
    env = BimanualEnv("bimanual_lift_tray", resolution=128, cameras=cams)
    obs = env.reset(seed=0)
    points, colors = [], []
    for name in cams:
        f = obs.cameras[name]
        world, valid = backproject(f.depth, f.intrinsics, f.extrinsics, max_depth=3.0)
        valid &= np.all((world >= SCENE_LO) & (world <= SCENE_HI), axis=-1)  # the table top, not the room
        ids = f.seg[valid].astype(np.int64)
        logits = np.stack([np.where(ids % (channels - 3) == j, 2.0, -2.0) for j in range(channels - 3)], -1)
        points.append(world[valid])
        colors.append(np.concatenate([f.rgb[valid] / 255.0, logits], -1))
    front = obs.cameras["front"]
    env.close()
    return (torch.tensor(np.concatenate(points), dtype=torch.float32),
            torch.tensor(np.concatenate(colors), dtype=torch.float32), front.intrinsics, front.extrinsics)  # fmt: skip


def rss_peak_mib(fn: Callable[[], None]) -> float:
    """Peak resident memory added while fn runs (Linux: VmHWM after resetting it via clear_refs)."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)  # hand freed heap back first, or reuse would hide the peak
        Path("/proc/self/clear_refs").write_text("5")

        def status() -> dict[str, int]:
            lines = Path("/proc/self/status").read_text().splitlines()
            return {ln.split(":")[0]: int(ln.split()[1]) for ln in lines if ln.startswith("Vm")}

        before = status()["VmRSS"]
        fn()
        return (status()["VmHWM"] - before) / 1024
    except (OSError, AttributeError):
        fn()
        return float("nan")


def timed(fn: Callable[[], None], repeats: int, budget_s: float) -> float:
    """Median ms over up to `repeats` runs (fewer if the runs exceed budget_s), after one warm-up."""
    fn()
    times, start = [], time.perf_counter()
    while len(times) < repeats and (len(times) < 2 or time.perf_counter() - start < budget_s):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def matmul_gflops() -> float:
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    a @ b
    t = time.perf_counter()
    for _ in range(5):
        a @ b
    return 5 * 2 * 2048**3 / (time.perf_counter() - t) / 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[4096, 16384, 65536], help="Gaussian counts N")
    ap.add_argument("--resolutions", type=int, nargs="+", default=[64, 128, 256], help="square image sizes")
    ap.add_argument("--channels", type=int, default=6, help="C: 3 RGB + (C - 3) instance logits, C >= 4")
    ap.add_argument("--backends", nargs="+", default=["cpu", "torch", "gsplat-ref"],
                    help="cpu, torch (mgpp) and gsplat-ref (gsplat's pure-PyTorch reference)")  # fmt: skip
    ap.add_argument("--repeats", type=int, default=7, help="timed runs per case (median reported)")
    ap.add_argument(
        "--budget", type=float, default=20.0, help="seconds per case before fewer repeats are taken"
    )
    ap.add_argument("--threads", type=int, default=torch.get_num_threads(), help="torch/OpenMP threads")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    peak = matmul_gflops()

    peer = None
    if "gsplat-ref" in args.backends:
        sys.path.insert(0, str(Path(__file__).parent))
        from _gsplat_peer import gsplat_available, gsplat_reference_rasterize

        peer = gsplat_reference_rasterize if gsplat_available() else None
        if peer is None:
            print("gsplat is not installed: the gsplat-ref column is skipped (pip install -e '.[dev]')")
    points, colors, K128, c2w = table_scene(max(args.sizes), args.channels)
    print(f"machine: {machine()}; torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(
        f"fp32 matmul 2048^2: {peak:.0f} GFLOP/s (the '%peak' reference); scene: {len(points):,} surface points"
    )
    viewmats = invert_rigid(torch.from_numpy(c2w)).float()[None]
    renderers = {
        "cpu": lambda **kw: rasterize(**kw, backend="cpu"),
        "torch": lambda **kw: rasterize(**kw, backend="torch"),
        "gsplat-ref": peer,
    }
    renderers = {k: v for k, v in renderers.items() if k in args.backends and v is not None}

    header = "| N | image | backend | fwd ms | fwd+bwd ms | peak MiB | vs gsplat-ref (fwd+bwd) |"
    print(f"\n{header}\n|" + "---|" * 7)
    notes = []
    for n in args.sizes:
        g = surface_gaussians(points, colors, n, seed=0)
        for res in args.resolutions:
            Ks = torch.tensor(K128, dtype=torch.float32)[None].clone()
            Ks[:, :2] *= res / 128
            cam = dict(viewmats=viewmats, Ks=Ks, width=res, height=res)
            rows = {}
            for name, render in renderers.items():

                def fwd(render=render, g=g, cam=cam):
                    with torch.no_grad():
                        render(**g, **cam)

                def fwd_bwd(render=render, g=g, cam=cam):
                    params = {k: v.clone().requires_grad_() for k, v in g.items()}
                    out, depth, alpha = render(**params, **cam)
                    (out.sum() + depth.sum() + alpha.sum()).backward()

                t_f = timed(fwd, args.repeats, args.budget)
                t_fb = timed(fwd_bwd, args.repeats, args.budget)
                rows[name] = (t_f, t_fb, rss_peak_mib(fwd_bwd))
            ref = rows.get("gsplat-ref")
            for name, (t_f, t_fb, mem) in rows.items():
                speedup = f"{ref[1] / t_fb:.1f}x" if ref else "-"
                print(
                    f"| {n} | {res}x{res} | {name} | {t_f:.1f} | {t_fb:.1f} | {mem:.0f} | {speedup} |",
                    flush=True,
                )
            if "cpu" in rows:
                proj = project(g["means"], g["quats"], g["scales"], g["opacities"], viewmats, Ks, res, res)
                feats = torch.cat([g["colors"][None], proj.depths[..., None]], -1)
                c = cpu_backend.count_pairs(proj, feats, res, res)
                k = feats.shape[-1]
                flops = c["contributing_pairs"] * (FWD_FLOPS(k) + BWD_FLOPS(k))
                rate = flops / (rows["cpu"][1] / 1e3) / 1e9
                notes.append(f"| {n} | {res}x{res} | {c['tile_pairs']:,} | {c['overlapping_pairs']:,} | "
                             f"{c['contributing_pairs']:,} | {c['overlapping_pairs'] / res**2:.1f} | "
                             f"{rate:.1f} | {100 * rate / peak:.1f}% |")  # fmt: skip
    if notes:
        print(
            "\n| N | image | tile pairs | overlap pairs | contrib pairs | overlap/pixel | cpu GFLOP/s (est.) | %peak |"
        )
        print("|" + "---|" * 8)
        print("\n".join(notes))


if __name__ == "__main__":
    main()
