"""`rasterize`: the one entry point. Checks inputs, picks a backend, composes colors, depth and alpha."""

from __future__ import annotations

import math
import warnings
from typing import Literal

import torch
from torch import Tensor

from mgpp.render import cpu_backend, gsplat_backend, torch_backend
from mgpp.render.projection import EPS2D, project

Backend = Literal["auto", "cpu", "torch", "gsplat"]
BACKENDS = ("auto", "cpu", "torch", "gsplat")


class RenderInputError(ValueError):
    """Bad rasterize() input: the message names the argument and what is wrong, in one line."""


def resolve_backend(backend: str, device: torch.device) -> str:
    """The backend `rasterize` will use for tensors on `device`.

    auto: gsplat on CUDA if installed, else the C++ kernel on CPU (built on first use; falls back to
    torch with one warning if it cannot be built), else torch. An explicit choice that cannot run
    raises instead, so benchmarks never measure a different backend than they name.
    """
    if backend not in BACKENDS:
        raise RenderInputError(f"rasterize: unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if backend == "auto":
        if device.type == "cuda":
            if gsplat_backend.available():
                return "gsplat"
            _warn_cuda_without_gsplat()
            return "torch"
        if device.type == "cpu" and cpu_backend.available():
            return "cpu"
        return "torch"
    if backend == "cpu":
        if device.type != "cpu":
            raise RenderInputError(f"rasterize: backend 'cpu' needs CPU tensors, got {device}")
        cpu_backend.load()  # raises a one-line RuntimeError if the extension cannot be built
    if backend == "gsplat" and not (device.type == "cuda" and gsplat_backend.available()):
        raise RenderInputError(
            f"rasterize: backend 'gsplat' needs CUDA tensors and gsplat installed (got {device})"
        )
    return backend


_warned_no_gsplat = False


def _warn_cuda_without_gsplat() -> None:
    global _warned_no_gsplat
    if not _warned_no_gsplat:
        warnings.warn(
            "rasterize: CUDA tensors but gsplat is not installed; falling back to the much slower pure-PyTorch "
            'rasterizer (pip install -e ".[gsplat]" for the fused CUDA kernels)',
            RuntimeWarning,
            stacklevel=3,
        )
        _warned_no_gsplat = True


def _check_shape(name: str, t: Tensor, shape: tuple) -> None:
    ok = t.dim() == len(shape) and all(s is None or t.shape[i] == s for i, s in enumerate(shape))
    if not ok:
        want = ", ".join("*" if s is None else str(s) for s in shape)
        raise RenderInputError(f"rasterize: {name} must be [{want}], got {list(t.shape)}")


def _check_finite(name: str, t: Tensor) -> None:
    # One reduction first: a finite sum means no NaN/inf anywhere (an overflowing sum just falls through
    # to the exact elementwise check, which is ~10x slower).
    if t.numel() == 0 or math.isfinite(float(t.detach().sum())):
        return
    bad = ~torch.isfinite(t)
    if bad.any():
        first = bad.reshape(len(t), -1).any(-1).nonzero()[0, 0].item() if t.dim() else 0
        raise RenderInputError(
            f"rasterize: {name} has {int(bad.sum())} NaN/inf value(s), first in row {first}"
        )


def validate(means, quats, scales, opacities, colors, viewmats, Ks, width, height, backgrounds) -> None:  # noqa: ANN001
    """Raise RenderInputError naming the first bad argument."""
    tensors = {"means": means, "quats": quats, "scales": scales, "opacities": opacities, "colors": colors,
               "viewmats": viewmats, "Ks": Ks}  # fmt: skip
    if backgrounds is not None:
        tensors["backgrounds"] = backgrounds
    for name, t in tensors.items():
        if not isinstance(t, Tensor):
            raise RenderInputError(f"rasterize: {name} must be a torch.Tensor, got {type(t).__name__}")
        if not t.is_floating_point():
            raise RenderInputError(f"rasterize: {name} must be floating point, got {t.dtype}")
    n = means.shape[0] if means.dim() == 2 else None
    _check_shape("means", means, (None, 3))
    _check_shape("quats", quats, (n, 4))
    _check_shape("scales", scales, (n, 3))
    _check_shape("opacities", opacities, (n,))
    _check_shape("colors", colors, (n, None))
    _check_shape("viewmats", viewmats, (None, 4, 4))
    _check_shape("Ks", Ks, (viewmats.shape[0], 3, 3))
    if colors.shape[1] == 0:
        raise RenderInputError("rasterize: colors must have at least one channel, got [N, 0]")
    if backgrounds is not None:
        _check_shape("backgrounds", backgrounds, (viewmats.shape[0], colors.shape[1]))
    if not (isinstance(width, int) and isinstance(height, int) and width > 0 and height > 0):
        raise RenderInputError(
            f"rasterize: width and height must be positive ints, got {width!r} x {height!r}"
        )
    dtypes = {t.dtype for t in tensors.values()}
    devices = {t.device for t in tensors.values()}
    if len(dtypes) > 1 or len(devices) > 1:
        raise RenderInputError(
            f"rasterize: all tensors must share one dtype and device, got {dtypes} on {devices}"
        )
    for name, t in tensors.items():
        _check_finite(name, t)
    if len(scales) and scales.min() <= 0:
        raise RenderInputError(
            f"rasterize: scales must be > 0 (linear, not log), min is {scales.min().item():.3g}"
        )
    if len(opacities) and (opacities.min() < 0 or opacities.max() > 1):
        raise RenderInputError("rasterize: opacities must lie in [0, 1] (apply a sigmoid to logits first)")
    if len(quats) and (quats.norm(dim=-1) == 0).any():
        raise RenderInputError(
            "rasterize: quats must be non-zero (they are normalized, not required to be unit)"
        )


def rasterize(
    means: Tensor,  # [N, 3] world-space centres
    quats: Tensor,  # [N, 4] rotations, wxyz, need not be normalized
    scales: Tensor,  # [N, 3] standard deviations along the rotated axes (linear, > 0)
    opacities: Tensor,  # [N] in [0, 1]
    colors: Tensor,  # [N, C] any channels: RGB, instance logits, ...
    viewmats: Tensor,  # [B, 4, 4] world-to-camera, OpenCV axes (x right, y down, z forward)
    Ks: Tensor,  # [B, 3, 3] pinhole intrinsics (pixel centres at +0.5)
    width: int,
    height: int,
    backgrounds: Tensor | None = None,  # [B, C] colour behind everything; default 0
    near_plane: float = 0.01,  # Gaussians with view depth <= this are culled (metres)
    backend: Backend = "auto",
    eps2d: float = EPS2D,  # px^2 added to each 2D covariance (3DGS / gsplat: 0.3); smaller = sharper splats
) -> tuple[Tensor, Tensor, Tensor]:
    """Render Gaussians into B cameras with 3D Gaussian splatting; differentiable.

    Returns (colors [B, H, W, C], expected depth [B, H, W, 1], alpha [B, H, W, 1]):
    colors = sum_i w_i c_i + (1 - alpha) * background; alpha = sum_i w_i; depth = sum_i w_i z_i / alpha
    (0 where alpha is 0), with w_i = alpha_i prod_{j<i} (1 - alpha_j) over Gaussians in view-depth order.
    Gradients flow to means, quats, scales, opacities, colors (and backgrounds).
    """
    if torch.is_autocast_enabled(means.device.type):  # a bf16 forward (`mgpp train --precision bf16`):
        # splatting stays fp32 as gsplat's does (depth sorting and alpha compositing lose too much in bf16)
        with torch.autocast(means.device.type, enabled=False):
            tensors = (means, quats, scales, opacities, colors, viewmats, Ks)
            dtype = torch.float32  # or float64 where an input is (bf16/fp16 inputs are cast up to it)
            for t in (*tensors, backgrounds):
                dtype = dtype if t is None else torch.promote_types(dtype, t.dtype)
            rest = backgrounds.to(dtype) if backgrounds is not None else None
            return rasterize(*(t.to(dtype) for t in tensors), width, height, rest, near_plane, backend, eps2d)
    validate(means, quats, scales, opacities, colors, viewmats, Ks, width, height, backgrounds)
    if not (math.isfinite(eps2d) and eps2d > 0):
        raise RenderInputError(f"rasterize: eps2d must be a finite number > 0 (px^2), got {eps2d!r}")
    B, C = viewmats.shape[0], colors.shape[1]
    if backgrounds is None:
        backgrounds = colors.new_zeros(B, C)
    name = resolve_backend(backend, means.device)
    if len(means) == 0:  # nothing to draw: the background, no coverage
        out = backgrounds[:, None, None, :].expand(B, height, width, C).clone()
        return out, colors.new_zeros(B, height, width, 1), colors.new_zeros(B, height, width, 1)
    if name == "gsplat":
        return gsplat_backend.rasterize(
            means, quats, scales, opacities, colors, viewmats, Ks, width, height, backgrounds, near_plane,
            eps2d,
        )  # fmt: skip
    if name == "cpu" and not (viewmats.requires_grad or Ks.requires_grad):  # fused C++ projection
        proj = cpu_backend.project(
            means, quats, scales, opacities, viewmats, Ks, width, height, near_plane, eps2d
        )
    else:  # autograd also reaches viewmats and Ks here
        proj = project(means, quats, scales, opacities, viewmats, Ks, width, height, near_plane, eps2d)
    features = torch.cat([colors[None].expand(B, -1, -1), proj.depths[..., None]], dim=-1)  # [B, N, C + 1]
    impl = cpu_backend if name == "cpu" else torch_backend
    acc, trans = impl.rasterize_to_pixels(proj, features, width, height)
    alpha = (1 - trans)[..., None]  # [B, H, W, 1]
    out = acc[..., :C] + trans[..., None] * backgrounds[:, None, None, :]
    depth = acc[..., C:] / alpha.clamp(min=1e-10)
    return out, depth, alpha
