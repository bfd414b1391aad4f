"""Pictures of the rasterizer on a real scene: re-rendered views, a novel view, depth, alpha, instances.

.venv/bin/python bench/render_views.py [--out docs/render.png] [--resolution 128]

Gaussians come from the four fixed cameras of bimanual_lift_tray (seed 0): one small isotropic splat per
back-projected pixel on the table top, colours = RGB + one logit per instance id. Rows: the front camera
(ground truth shown) and a novel viewpoint no camera saw from; columns: ground-truth RGB (front only) |
rendered RGB | rendered depth | alpha | argmax of the rendered instance logits.
It also prints, for each of the six cameras, the PSNR of re-rendering that camera from its own RGB-D
point cloud (one Gaussian per pixel, std 0.1 source pixels): the figure tests/render hold to >= 25 dB.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import torch

from _machine import machine
from _scenes import gaussians_from_rgbd, psnr
from mgpp.data.preview import INSTANCE_PALETTE
from mgpp.geometry.cameras import invert_rigid
from mgpp.geometry.pointcloud import backproject
from mgpp.render import rasterize
from mgpp.sim.cameras import look_at
from mgpp.sim.env import BimanualEnv
from mgpp.sim.gl import select_gl_backend
from mgpp.sim.types import CAMERAS as ALL_CAMERAS
from render import SCENE_HI, SCENE_LO  # the same table-top crop as the speed benchmark

CAMERAS = ["front", "overhead", "over_shoulder_left", "over_shoulder_right"]


def depth_grey(d: np.ndarray, valid: np.ndarray) -> np.ndarray:
    near, far = np.percentile(d[valid], 1), np.percentile(d[valid], 99)
    grey = (255 * (1 - np.clip((d - near) / max(far - near, 1e-6), 0, 1))) * valid
    return np.repeat(grey.astype(np.uint8)[..., None], 3, -1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("docs/render.png"))
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument(
        "--pixel-scale",
        type=float,
        default=0.5,
        help="splat std in source pixels (larger: fewer holes in novel views)",
    )
    args = ap.parse_args()
    select_gl_backend()
    res = args.resolution
    env = BimanualEnv("bimanual_lift_tray", resolution=res, cameras=CAMERAS)
    obs = env.reset(seed=0)
    n_ids = len(env.instance_names)
    means, colors, scales = [], [], []
    for name in CAMERAS:
        f = obs.cameras[name]
        world, valid = backproject(f.depth, f.intrinsics, f.extrinsics)
        valid &= np.all((world >= SCENE_LO) & (world <= SCENE_HI), axis=-1)
        logits = np.eye(n_ids)[f.seg[valid].astype(int)] * 8.0 - 4.0
        means.append(world[valid])
        colors.append(np.concatenate([f.rgb[valid] / 255.0, logits], -1))
        scales.append(args.pixel_scale * f.depth[valid] / f.intrinsics[0, 0])
    g = {
        "means": torch.tensor(np.concatenate(means), dtype=torch.float32),
        "scales": torch.tensor(np.concatenate(scales), dtype=torch.float32)[:, None].repeat(1, 3),
        "colors": torch.tensor(np.concatenate(colors), dtype=torch.float32),
    }
    n = len(g["means"])
    g["quats"] = torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1)
    g["opacities"] = torch.full((n,), 0.99)

    front = obs.cameras["front"]
    novel = look_at(np.array([0.55, -0.95, 1.55]), np.array([0.0, 0.0, 0.85]))  # right of and above the table
    viewmats = torch.stack(
        [
            invert_rigid(torch.from_numpy(front.extrinsics)).float(),
            invert_rigid(torch.from_numpy(novel)).float(),
        ]
    )
    Ks = torch.tensor(front.intrinsics, dtype=torch.float32)[None].repeat(2, 1, 1)
    out, depth, alpha = rasterize(**g, viewmats=viewmats, Ks=Ks, width=res, height=res)
    covered = alpha[0, ..., 0] > 0.5  # the crop keeps the table top; the room behind is not splatted
    score = psnr(out[0, ..., :3][covered], torch.from_numpy(front.rgb).float()[covered] / 255.0)

    rows = []
    for b in range(2):
        rgb = (out[b, ..., :3].clamp(0, 1).numpy() * 255).astype(np.uint8)
        a = alpha[b, ..., 0].numpy()
        inst = INSTANCE_PALETTE[out[b, ..., 3:].argmax(-1).numpy() % len(INSTANCE_PALETTE)] * (
            a[..., None] > 0.5
        )
        gt = front.rgb if b == 0 else np.zeros_like(rgb)
        cols = [
            gt,
            rgb,
            depth_grey(depth[b, ..., 0].numpy(), a > 0.5),
            np.repeat((a * 255).astype(np.uint8)[..., None], 3, -1),
            inst,
        ]
        rows.append(np.concatenate(cols, axis=1))
    picture = np.concatenate(rows, axis=0).astype(np.uint8)
    picture = picture.repeat(2, axis=0).repeat(2, axis=1)  # 2x nearest: pixels stay visible
    args.out.parent.mkdir(parents=True, exist_ok=True)
    imageio.imwrite(args.out, picture)
    print(f"machine: {machine()}")
    print(f"{n:,} Gaussians from {len(CAMERAS)} cameras at {res}x{res}, {g['colors'].shape[1]} channels")
    print(
        f"front view re-rendered: PSNR {score:.2f} dB against the simulator image over the "
        f"{covered.float().mean().item():.0%} of pixels the splats cover; picture: {args.out}"
    )
    env.close()

    env = BimanualEnv("bimanual_lift_tray", resolution=res)
    obs = env.reset(seed=3)  # the scene tests/render/test_render_scene.py uses
    for name in ALL_CAMERAS:
        f = obs.cameras[name]
        g = gaussians_from_rgbd(f.rgb, f.depth, f.intrinsics, f.extrinsics, pixel_scale=0.1)
        vm, K = (
            invert_rigid(torch.from_numpy(f.extrinsics)).float()[None],
            torch.from_numpy(f.intrinsics)[None],
        )
        out, _, _ = rasterize(**g, viewmats=vm, Ks=K, width=res, height=res)
        print(
            f"  {name:20s} re-rendered from its own RGB-D: PSNR {psnr(out[0], torch.from_numpy(f.rgb).float() / 255):.2f} dB"
        )
    env.close()


if __name__ == "__main__":
    main()
