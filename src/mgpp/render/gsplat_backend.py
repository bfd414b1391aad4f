"""gsplat's fused CUDA rasterizer behind mgpp's API (optional: `pip install -e ".[gsplat]"`, CUDA only).

Same projection and compositing rules as the other backends (EWA with the given eps2d, alpha >= 1/255,
T_MIN early stop, "ED" expected depth) with one known difference: gsplat 1.5.3 clamps alpha at 0.999,
mgpp at 0.99 (projection.ALPHA_MAX), so pixels where a single splat is nearly opaque differ slightly.
"""

from __future__ import annotations

import importlib.util

import torch
from torch import Tensor


def available() -> bool:
    """gsplat is installed and a CUDA device is present (gsplat's rasterizer has no CPU path)."""
    return torch.cuda.is_available() and importlib.util.find_spec("gsplat") is not None


def rasterize(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4]
    scales: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    colors: Tensor,  # [N, C]
    viewmats: Tensor,  # [B, 4, 4]
    Ks: Tensor,  # [B, 3, 3]
    width: int,
    height: int,
    backgrounds: Tensor,  # [B, C]
    near_plane: float,
    eps2d: float,
) -> tuple[Tensor, Tensor, Tensor]:
    import gsplat

    render, alpha, _ = gsplat.rasterization(
        means, quats, scales, opacities, colors, viewmats, Ks, width, height,
        near_plane=near_plane, eps2d=eps2d, packed=False, render_mode="RGB+ED", rasterize_mode="classic",
    )  # fmt: skip
    # render: [B, H, W, C + 1] with expected depth last; alpha: [B, H, W, 1]
    out = render[..., :-1] + (1 - alpha) * backgrounds[:, None, None, :]
    return out, render[..., -1:], alpha
