"""Differentiable Gaussian rasterization (3DGS): one functional API, three backends.

    colors, depth, alpha = rasterize(means, quats, scales, opacities, colors, viewmats, Ks, W, H)

Backends: `cpu` (C++/OpenMP kernel, built on first use), `torch` (pure-PyTorch reference, any device),
`gsplat` (CUDA, optional). Conventions follow gsplat so users can switch.
"""

from mgpp.render.projection import ALPHA_MAX, ALPHA_MIN, EPS2D, T_MIN, project
from mgpp.render.rasterize import BACKENDS, RenderInputError, rasterize, resolve_backend

__all__ = [
    "ALPHA_MAX", "ALPHA_MIN", "BACKENDS", "EPS2D", "T_MIN", "RenderInputError", "project", "rasterize",
    "resolve_backend",
]  # fmt: skip
