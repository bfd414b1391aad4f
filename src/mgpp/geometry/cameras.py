"""Camera poses in mgpp's conventions (OpenCV axes: x right, y down, z forward; poses camera-to-world).

Poses and intrinsics come from the simulator (`mgpp.sim.cameras`: `extrinsics`, `intrinsics`, `look_at`);
this turns a pose into the world-to-camera view matrix the rasterizer reads.
"""

from __future__ import annotations

import torch
from torch import Tensor


def invert_rigid(extrinsics: Tensor) -> Tensor:  # [..., 4, 4] camera-to-world -> world-to-camera
    """Inverse of rigid transforms [..., 4, 4] (rotation and translation only), in their dtype."""
    r, t = extrinsics[..., :3, :3], extrinsics[..., :3, 3:]
    out = torch.zeros_like(extrinsics)
    out[..., :3, :3] = r.transpose(-1, -2)
    out[..., :3, 3:] = -r.transpose(-1, -2) @ t
    out[..., 3, 3] = 1.0
    return out
