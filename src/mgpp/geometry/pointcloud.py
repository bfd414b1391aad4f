"""Back-projection of metric depth images into world-space points (OpenCV camera conventions)."""

from __future__ import annotations

import numpy as np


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
