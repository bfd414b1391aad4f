"""Back-projection of metric depth images into world-space points (OpenCV camera conventions)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor


def backproject(
    depth: np.ndarray,  # [H, W] metres along the optical axis
    intrinsics: np.ndarray,  # [3, 3], pixel (u, v) has its centre at (u + 0.5, v + 0.5)
    extrinsics: np.ndarray,  # [4, 4] camera-to-world, OpenCV axes
    max_depth: float = 10.0,  # farther (or non-finite, or <= 0) pixels are marked invalid
) -> tuple[np.ndarray, np.ndarray]:
    """World points [H, W, 3] for every pixel centre, and a validity mask [H, W]."""
    if depth.ndim != 2:
        raise ValueError(f"backproject: depth must be [H, W], got shape {depth.shape}")
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    valid = np.isfinite(depth) & (depth > 0) & (depth < max_depth)
    z = np.where(valid, depth, 0.0)
    cam = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=-1)  # [H, W, 3]
    world = cam @ extrinsics[:3, :3].T + extrinsics[:3, 3]
    return world.astype(np.float32), valid


def backproject_batch(
    depth: Tensor,  # [B, H, W] metres along the optical axis
    intrinsics: Tensor,  # [B, 3, 3]
    extrinsics: Tensor,  # [B, 4, 4] camera-to-world, OpenCV axes
    max_depth: float = 10.0,
) -> tuple[Tensor, Tensor]:  # world points [B, H*W, 3] (0 where invalid), valid [B, H*W]
    """Batched torch `backproject` on the tensors' device (same pixel-centre convention)."""
    if depth.ndim != 3:
        raise ValueError(f"backproject_batch: depth must be [B, H, W], got {tuple(depth.shape)}")
    b, h, w = depth.shape
    if intrinsics.shape != (b, 3, 3) or extrinsics.shape != (b, 4, 4):
        raise ValueError(
            f"backproject_batch: intrinsics {tuple(intrinsics.shape)} / extrinsics "
            f"{tuple(extrinsics.shape)} must be [{b}, 3, 3] / [{b}, 4, 4]"
        )
    dtype = depth.dtype if depth.is_floating_point() else torch.float32
    depth, intrinsics, extrinsics = depth.to(dtype), intrinsics.to(dtype), extrinsics.to(dtype)
    v, u = torch.meshgrid(
        torch.arange(h, device=depth.device, dtype=dtype) + 0.5,
        torch.arange(w, device=depth.device, dtype=dtype) + 0.5,
        indexing="ij",
    )
    valid = torch.isfinite(depth) & (depth > 0) & (depth < max_depth)
    z = torch.where(valid, depth, 0.0)
    fx, fy = intrinsics[:, 0, 0, None, None], intrinsics[:, 1, 1, None, None]
    cx, cy = intrinsics[:, 0, 2, None, None], intrinsics[:, 1, 2, None, None]
    cam = torch.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], dim=-1).reshape(b, h * w, 3)
    world = cam @ extrinsics[:, :3, :3].transpose(1, 2) + extrinsics[:, None, :3, 3]
    return world, valid.reshape(b, h * w)


def pixels_in_bounds(
    depth: Tensor,  # [B, H, W] metres along the optical axis
    intrinsics: Tensor,  # [B, 3, 3]
    extrinsics: Tensor,  # [B, 4, 4] camera-to-world, OpenCV axes
    bounds: Any,  # (xmin, ymin, zmin, xmax, ymax, zmax) or a [6] tensor
) -> Tensor:  # [B, H, W] bool
    """Pixels whose depth back-projects inside the bounds: where Gaussians anchored in them can be seen."""
    from mgpp.geometry.voxel import in_bounds

    pts, valid = backproject_batch(depth.float(), intrinsics.float(), extrinsics.float())
    return (valid & in_bounds(pts, bounds)).view(depth.shape)
