"""Representation network f: a dense 3D UNet from the 10-channel voxel grid to the feature volume v.

Upstream (ManiGaussian, after GNFactor) runs a shallow 3D UNet: a stem at stage_channels[0], three
stride-2 stages (100 -> 50 -> 25 -> 13), transposed convs back up with skip *sums*, and a 1x1 conv to
128 channels, so v has the grid's own size: [B, 128, 100, 100, 100]. The paper calls its encoder sparse
conv; spconv 2.3.8's CPU wheel runs forward but its backward asks for a CUDA stream (no training
without a GPU), and MinkowskiEngine's last release (2021) is source-only, so this is the dense
equivalent. Dense costs more on mostly empty grids but keeps every voxel's feature defined, which the
Gaussian regressor's trilinear sampling needs anyway.

Layout: [b, channel, x, y, z], the layout of mgpp.geometry.voxel. Odd sizes work: each stride-2 conv
(k3, p1) gives ceil(n / 2), each transposed conv gives 2n, cropped to its skip's size.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import gcd

import torch.nn.functional as F
from torch import Tensor, nn

from mgpp.errors import UserError


@dataclass(frozen=True)
class EncoderConfig:
    in_channels: int = 10  # voxel grid channels (mgpp.geometry.voxel.CHANNELS)
    stage_channels: tuple[int, ...] = (8, 16, 32, 64)  # stem width, then one entry per stride-2 stage
    out_channels: int = 128  # channels of the feature volume v (upstream d0: 128)
    blocks_per_stage: int = 1  # extra stride-1 3x3 convs after each stride-2 conv (upstream: 1)
    norm_groups: int = 4  # GroupNorm groups (capped to divide the width); 0 = no norm. Batch-size-free,
    # unlike BatchNorm, which is noise at batch 1 per process.
    negative_slope: float = 0.02  # LeakyReLU slope: keeps empty-voxel (all-zero) regions from dying


def _act_norm(channels: int, cfg: EncoderConfig) -> nn.Sequential:
    layers: list[nn.Module] = []
    if cfg.norm_groups > 0:
        layers.append(nn.GroupNorm(gcd(cfg.norm_groups, channels), channels))
    layers.append(nn.LeakyReLU(cfg.negative_slope, inplace=True))
    return nn.Sequential(*layers)


def _conv(cin: int, cout: int, stride: int, cfg: EncoderConfig) -> nn.Sequential:
    # No conv bias when a norm follows: the norm's shift replaces it.
    conv = nn.Conv3d(cin, cout, 3, stride=stride, padding=1, bias=cfg.norm_groups <= 0)
    return nn.Sequential(conv, *_act_norm(cout, cfg))


def _fit(x: Tensor, size: tuple[int, ...]) -> Tensor:
    """Crop (or zero-pad) the last three dims of x [B, C, X, Y, Z] to `size` at the far end."""
    pads: list[int] = []
    for axis in (4, 3, 2):  # F.pad lists the last dim first
        pads += [0, size[axis - 2] - x.shape[axis]]
    if all(p == 0 for p in pads):
        return x
    return F.pad(x, pads)  # negative padding crops


class VoxelEncoder3D(nn.Module):
    """Dense 3D UNet: voxels [B, Cin, X, Y, Z] -> features [B, out_channels, X, Y, Z]."""

    def __init__(self, cfg: EncoderConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or EncoderConfig()
        ch = tuple(cfg.stage_channels)
        if len(ch) < 1 or min(ch) < 1:
            raise UserError(f"stage_channels must be a non-empty tuple of positive ints, got {ch}")
        self.cfg = cfg
        self.stem = _conv(cfg.in_channels, ch[0], 1, cfg)
        self.down = nn.ModuleList(
            nn.Sequential(
                _conv(cin, cout, 2, cfg), *[_conv(cout, cout, 1, cfg) for _ in range(cfg.blocks_per_stage)]
            )
            for cin, cout in zip(ch[:-1], ch[1:], strict=True)
        )
        # Transposed conv k3 s2 p1 op1 gives exactly 2n; _fit crops to the odd skip sizes (13 -> 26 -> 25).
        self.up = nn.ModuleList(
            nn.ConvTranspose3d(cin, cout, 3, stride=2, padding=1, output_padding=1, bias=cfg.norm_groups <= 0)
            for cin, cout in zip(ch[:0:-1], ch[-2::-1], strict=True)
        )
        self.up_act = nn.ModuleList(_act_norm(c, cfg) for c in ch[-2::-1])
        self.out = nn.Conv3d(ch[0], cfg.out_channels, 1)

    def forward(self, voxels: Tensor) -> Tensor:  # voxels: [B, Cin, X, Y, Z] -> [B, out_channels, X, Y, Z]
        if voxels.dim() != 5 or voxels.shape[1] != self.cfg.in_channels:
            raise UserError(
                f"voxels: expected [B, {self.cfg.in_channels}, X, Y, Z], got {list(voxels.shape)}"
            )
        x = self.stem(voxels)
        skips = [x]
        for stage in self.down:
            x = stage(x)
            skips.append(x)
        skips.pop()  # the deepest stage output is x itself
        for up, act, skip in zip(self.up, self.up_act, reversed(skips), strict=True):
            x = act(_fit(up(x), tuple(skip.shape[2:])) + skip)
        return self.out(x)
