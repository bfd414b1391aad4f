"""Test scenes of Gaussians, shared by bench/ (render.py, render_views.py) and tests/ (tests/conftest.py
puts bench/ on sys.path): one splat per valid RGB-D pixel, or random splats on a surface point cloud."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from mgpp.geometry.pointcloud import backproject


def gaussians_from_rgbd(
    rgb: np.ndarray,  # [H, W, 3] uint8
    depth: np.ndarray,  # [H, W] metres
    intrinsics: np.ndarray,  # [3, 3]
    extrinsics: np.ndarray,  # [4, 4] camera-to-world, OpenCV
    pixel_scale: float = 0.6,  # splat std in pixels of the source view: ~0.6 px fills gaps without blur
    opacity: float = 0.99,  # near-opaque surfaces
) -> dict[str, Tensor]:
    """Isotropic Gaussians at the back-projected pixels, coloured by the image (float32, CPU).

    Returns means [N, 3], quats [N, 4], scales [N, 3], opacities [N], colors [N, 3] in [0, 1].
    """
    points, valid = backproject(depth, intrinsics, extrinsics)
    z = depth[valid].astype(np.float32)
    n = len(z)
    std = pixel_scale * z / float(intrinsics[0, 0])  # metres per source pixel at that depth
    quats = np.zeros((n, 4), np.float32)
    quats[:, 0] = 1.0
    return {
        "means": torch.from_numpy(points[valid]),
        "quats": torch.from_numpy(quats),
        "scales": torch.from_numpy(np.repeat(std[:, None], 3, axis=1)),
        "opacities": torch.full((n,), opacity),
        "colors": torch.from_numpy(rgb[valid].astype(np.float32) / 255.0),
    }


def psnr(image: Tensor, target: Tensor) -> float:
    """Peak signal-to-noise ratio in dB for images in [0, 1]."""
    mse = torch.mean((image.clamp(0, 1) - target) ** 2).item()
    return float("inf") if mse == 0 else 10.0 * float(np.log10(1.0 / mse))


def surface_gaussians(
    points: Tensor,  # [M, 3] surface samples (e.g. back-projected depth)
    colors: Tensor,  # [M, C]
    n: int,
    seed: int = 0,
    noise: float = 0.002,  # metres of positional jitter
    scale_range: tuple[float, float] = (0.002, 0.012),  # metres, per axis, log-uniform
    opacity_range: tuple[float, float] = (0.3, 1.0),
) -> dict[str, Tensor]:
    """n anisotropic, randomly rotated Gaussians drawn from a surface point cloud (a realistic test scene)."""
    gen = torch.Generator().manual_seed(seed)
    pick = torch.randint(len(points), (n,), generator=gen)
    lo, hi = np.log(scale_range[0]), np.log(scale_range[1])
    return {
        "means": points[pick] + noise * torch.randn(n, 3, generator=gen),
        "quats": torch.randn(n, 4, generator=gen),
        "scales": torch.exp(lo + (hi - lo) * torch.rand(n, 3, generator=gen)),
        "opacities": opacity_range[0] + (opacity_range[1] - opacity_range[0]) * torch.rand(n, generator=gen),
        "colors": colors[pick].clone(),
    }
