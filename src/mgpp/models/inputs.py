"""Model-facing inputs of a collated sample batch: voxel grid, language tokens, Gaussian anchor points.

`SampleDataset` yields what is on disk (images per camera, actions, targets); this turns a collated batch
into what the networks read, on the training device, so the heavy tensors (a 100^3 grid is 40 MB per
element) are built where they are used and never cross a worker pipe. The same path serves evaluation:
a live observation collated into a batch of one (`mgpp.eval.rollout.observation_batch`) goes through
`build_inputs` unchanged.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from mgpp.errors import UserError
from mgpp.geometry.pointcloud import backproject_batch
from mgpp.geometry.voxel import CPU_VOXEL_SIZE, SCENE_BOUNDS, Bounds, in_bounds, voxelize
from mgpp.models.language import LanguageEncoder
from mgpp.sim.types import CAMERAS

log = logging.getLogger(__name__)


@dataclass
class InputConfig:
    cameras: tuple[str, ...] = tuple(CAMERAS)  # cameras merged into the voxel grid (PerAct2: all six)
    voxel_size: int = CPU_VOXEL_SIZE  # grid side S (paper preset: 100)
    bounds: Bounds = SCENE_BOUNDS  # workspace (xmin, ymin, zmin, xmax, ymax, zmax) in metres
    anchor_camera: str = "front"  # Gaussians are anchored at this camera's in-bounds points
    anchor_cameras: tuple[str, ...] = ()  # more cameras whose in-bounds points anchor Gaussians too: one
    # camera's points leave what only the others see uncovered (from overhead, 16k front anchors with
    # their true colours score ~9 dB PSNR in bounds; docs/experiments.md, "Render ceiling")
    max_depth: float = 10.0  # farther depth values are background, not points

    @property
    def anchor_sources(self) -> tuple[str, ...]:
        """The cameras whose points anchor Gaussians: anchor_camera, then anchor_cameras."""
        return tuple(dict.fromkeys((self.anchor_camera, *self.anchor_cameras)))


def to_device(batch: Any, device: torch.device | str) -> Any:
    """Move every tensor of a (nested) batch to ``device``; everything else is returned as is."""
    if isinstance(batch, Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, Mapping):
        return {k: to_device(v, device) for k, v in batch.items()}
    return batch


def batch_row(batch: Any, b: int) -> Any:
    """Batch row ``b`` of a (nested) batch, keeping a batch dimension of one (tensors and lists sliced,
    everything else as is)."""
    if isinstance(batch, Mapping):
        return {k: batch_row(v, b) for k, v in batch.items()}
    if isinstance(batch, Tensor | list):
        return batch[b : b + 1]
    return batch


def camera_points(
    frame: Mapping[str, Tensor], camera: str, max_depth: float = 10.0
) -> tuple[Tensor, Tensor, Tensor]:
    """One camera of a collated observation -> points [B, H*W, 3], colours [B, H*W, 3] in [0, 1], valid [B, H*W]."""
    for key in ("rgb", "depth", "intrinsics", "extrinsics"):
        if key not in frame:
            raise UserError(f"inputs: camera {camera!r} has no {key!r} in the batch")
    rgb, depth = frame["rgb"], frame["depth"]
    if rgb.ndim != 4 or rgb.shape[:3] != depth.shape or rgb.shape[-1] != 3:
        raise ValueError(
            f"inputs: camera {camera!r} rgb {tuple(rgb.shape)} must be [B, H, W, 3] matching depth "
            f"{tuple(depth.shape)}"
        )
    points, valid = backproject_batch(
        depth.float(), frame["intrinsics"].float(), frame["extrinsics"].float(), max_depth
    )
    colors = rgb.reshape(len(rgb), -1, 3).float() / 255.0
    return points, colors, valid


def build_inputs(
    batch: Mapping[str, Any],  # collated SampleDataset items (or one live observation, batch of 1)
    cfg: InputConfig,
    language: LanguageEncoder | None,  # None: no language keys (e.g. a vision-only test)
    device: torch.device | str = "cpu",
) -> dict[str, Any]:
    """The batch on ``device`` plus:

    voxels [B, 10, S, S, S] (all input cameras merged), anchor_points [B, P, 3] / anchor_colors [B, P, 3]
    (in [0, 1]) / anchor_valid [B, P] (the anchor cameras' points inside the bounds: where Gaussians are
    placed; P = H*W per anchor camera, in the order of `anchor_sources`), lang_tokens [B, L, D],
    lang_mask [B, L], lang_pooled [B, D].
    Non-finite depth values are dropped with one warning giving their count.
    """
    out = to_device(dict(batch), device)
    obs = out["obs"]
    missing = [c for c in (*cfg.cameras, *cfg.anchor_sources) if c not in obs]
    if missing:
        raise UserError(f"inputs: batch has no camera(s) {sorted(set(missing))}; has {sorted(obs)}")
    clouds = {
        c: camera_points(obs[c], c, cfg.max_depth) for c in dict.fromkeys((*cfg.cameras, *cfg.anchor_sources))
    }
    n_bad = sum(int((~torch.isfinite(obs[c]["depth"])).sum()) for c in clouds)
    if n_bad:
        log.warning("inputs: dropped %d non-finite depth values (cameras %s)", n_bad, ", ".join(clouds))
    points = torch.cat([clouds[c][0] for c in cfg.cameras], 1)
    colors = torch.cat([clouds[c][1] for c in cfg.cameras], 1)
    valid = torch.cat([clouds[c][2] for c in cfg.cameras], 1)
    out["voxels"] = voxelize(points, colors, cfg.bounds, cfg.voxel_size, valid=valid)
    anchor, anchor_colors, anchor_valid = (
        torch.cat([clouds[c][i] for c in cfg.anchor_sources], 1) for i in range(3)
    )
    out["anchor_points"] = anchor
    out["anchor_colors"] = anchor_colors
    out["anchor_valid"] = anchor_valid & in_bounds(anchor, cfg.bounds)
    if language is not None:
        tokens, mask, pooled = language.encode(list(out["instruction"]))
        out["lang_tokens"], out["lang_mask"], out["lang_pooled"] = (
            tokens.to(device),
            mask.to(device),
            pooled.to(device),
        )
    return out
