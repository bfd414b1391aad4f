"""Point clouds of the camera rig and their PerAct-style 10-channel voxel grid.

Grid layout: [B, 10, S, S, S] indexed [b, channel, x, y, z]. Channels, as in PerAct's VoxelGrid:
0-2 mean world xyz of the points in the voxel, 3-5 their mean rgb mapped to [-1, 1], 6-8 the voxel's
own index / S (normalized voxel coordinates, filled in every voxel, occupied or not), 9 occupancy 0/1.
Empty voxels hold 0 in channels 0-5 and 9. Voxel (i, j, k) covers
[lo + i * res, lo + (i + 1) * res) per axis with res = (hi - lo) / S; points exactly on the upper
bound belong to the last voxel, so the bounds are inclusive on both sides.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from mgpp.errors import UserError
from mgpp.geometry.pointcloud import backproject

log = logging.getLogger(__name__)

Bounds = Sequence[float]  # (xmin, ymin, zmin, xmax, ymax, zmax), metres, world frame

# Default scene bounds: the union of the table top and the end-effector workspace, plus 2 cm of margin.
# Table top (mgpp.sim.scene: 0.8 x 1.2 m centred at the origin, top surface at z = 0.8) spans
# x -0.40..0.40, y -0.60..0.60; the reachable end-effector box (mgpp.sim.executor.WORKSPACE_BOUNDS)
# spans x -0.40..0.45, y -0.65..0.65, z 0.805..1.45. The margin keeps the table surface (z = 0.8, with
# depth noise) and objects at the table's edges inside, and every executable target strictly inside,
# so a target never lands on a clamped border voxel. Not a cube (unlike PerAct's 1 m cube): a cube
# containing the 1.3 m y extent would waste half the grid on air below the table and above the reach.
# At 100^3 the voxels are 8.9 x 13.4 x 6.9 mm.
SCENE_BOUNDS: tuple[float, float, float, float, float, float] = (-0.42, -0.67, 0.78, 0.47, 0.67, 1.47)

PAPER_VOXEL_SIZE = 100  # PerAct2 / ManiGaussian++: 100^3
# CPU preset: 50^3 is 8x fewer voxels and keeps the network arithmetic of the paper size: PerAct2's
# Conv3D k5 s5 patching divides it exactly (10^3 tokens, 20^3 at 100), and the UNet's three stride-2
# stages round the same way (50 -> 25 -> 13 -> 7, as 100 -> 50 -> 25 -> 13). 64 is not a multiple of 5.
CPU_VOXEL_SIZE = 50

CHANNELS = 10


def split_bounds(bounds: Bounds | Tensor, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """(lo [3], hi [3]) tensors of checked bounds (six values, max > min per axis)."""
    b = torch.as_tensor(bounds, dtype=dtype, device=device).reshape(-1)
    if b.numel() != 6:
        raise ValueError(f"bounds must be (xmin, ymin, zmin, xmax, ymax, zmax), got {b.numel()} values")
    lo, hi = b[:3], b[3:]
    if not bool((hi > lo).all()):
        raise ValueError(f"bounds must have max > min on every axis, got {tuple(b.tolist())}")
    return lo, hi


def _check_size(size: int) -> int:
    if int(size) != size or size < 1:
        raise ValueError(f"voxel grid size must be a positive int, got {size!r}")
    return int(size)


def _to_index(points: Tensor, lo: Tensor, hi: Tensor, size: int) -> Tensor:
    """Voxel index [..., 3] int64 of finite points, clamped to 0..size-1."""
    idx = torch.floor((points - lo) * (size / (hi - lo)))
    return idx.clamp_(0, size - 1).long()


def in_bounds(points: Tensor, bounds: Bounds | Tensor) -> Tensor:
    """Mask [...] of the finite points [..., 3] inside the (inclusive) bounds."""
    lo, hi = split_bounds(bounds, points.device, points.dtype)
    return (torch.isfinite(points).all(-1) & (points >= lo).all(-1) & (points <= hi).all(-1)).to(torch.bool)


def world_to_voxel(points: Tensor | np.ndarray, bounds: Bounds | Tensor, size: int) -> Tensor | np.ndarray:
    """Integer voxel indices [..., 3] (int64) of world points [..., 3]; outside points clamp to the border.

    Callers that must not clamp (training targets) check `in_bounds` first. Numpy in, numpy out.
    """
    size = _check_size(size)
    is_np = isinstance(points, np.ndarray)
    p = torch.from_numpy(np.asarray(points, dtype=np.float64)) if is_np else points
    if not torch.isfinite(p).all():
        raise ValueError("world_to_voxel: points contain NaN or inf")
    lo, hi = split_bounds(bounds, p.device, p.dtype)
    idx = _to_index(p, lo, hi, size)
    return idx.numpy() if is_np else idx


def world_to_grid(points: Tensor | np.ndarray, bounds: Bounds, size: int) -> Tensor | np.ndarray:
    """Continuous grid coordinates [..., 3] of world points [..., 3]: voxel i spans [i, i + 1), so floor() of
    an in-bounds point's coordinates is its `world_to_voxel` index. Not clamped. Numpy in, float64 numpy out;
    a tensor keeps its device and dtype."""
    size = _check_size(size)
    if isinstance(points, Tensor):
        lo, hi = split_bounds(bounds, points.device, points.dtype)
        return (points - lo) * (size / (hi - lo))
    lo, hi = (np.asarray(b, np.float64) for b in (bounds[:3], bounds[3:]))
    return (np.asarray(points, np.float64) - lo) * (size / (hi - lo))


def voxel_extent(bounds: Bounds, size: int) -> tuple[float, float, float]:
    """Metres one voxel spans along x, y, z: (hi - lo) / size per axis."""
    size = _check_size(size)
    return tuple(float(h - low) / size for low, h in zip(bounds[:3], bounds[3:], strict=True))


def grid_to_world(coords: np.ndarray, bounds: Bounds, size: int) -> np.ndarray:
    """World points [..., 3] of continuous grid coordinates [..., 3] (the inverse of `world_to_grid`)."""
    lo = np.asarray(bounds[:3], np.float64)
    return lo + np.asarray(coords, np.float64) * np.asarray(voxel_extent(bounds, size))


def voxel_to_world(indices: Tensor | np.ndarray, bounds: Bounds | Tensor, size: int) -> Tensor | np.ndarray:
    """World coordinates [..., 3] of the centres of voxels [..., 3] (int). Numpy in, numpy out."""
    size = _check_size(size)
    is_np = isinstance(indices, np.ndarray)
    i = torch.from_numpy(np.asarray(indices)) if is_np else indices
    dtype = torch.float64 if is_np else torch.get_default_dtype()
    lo, hi = split_bounds(bounds, i.device, dtype)
    centres = lo + (i.to(dtype) + 0.5) * ((hi - lo) / size)
    return centres.numpy() if is_np else centres


def voxel_centers(
    bounds: Bounds | Tensor, size: int, device: torch.device | str | None = None
) -> Tensor:  # [S, S, S, 3]
    """World coordinates of every voxel centre, indexed [x, y, z, xyz]."""
    size = _check_size(size)
    r = torch.arange(size, device=device)
    grid = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1)  # [S, S, S, 3]
    return voxel_to_world(grid, bounds, size)


def voxelize(
    points: Tensor,  # [B, P, 3] world frame, metres
    colors: Tensor,  # [B, P, 3] rgb in [0, 1]
    bounds: Bounds | Tensor,  # (xmin, ymin, zmin, xmax, ymax, zmax)
    size: int,
    valid: Tensor | None = None,  # [B, P] bool: False marks padding (ignored without a log line)
) -> Tensor:  # [B, 10, S, S, S]
    """The 10-channel PerAct voxel grid of a batch of coloured point clouds (see the module docstring).

    Points outside the bounds are ignored; non-finite points (or colours) are ignored and counted in a
    warning. One scatter-add over all points of the batch; runs on the points' device.
    """
    size = _check_size(size)
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"voxelize: points must be [B, P, 3], got shape {tuple(points.shape)}")
    if colors.shape != points.shape:
        raise ValueError(f"voxelize: colors {tuple(colors.shape)} must match points {tuple(points.shape)}")
    if valid is not None and valid.shape != points.shape[:2]:
        raise ValueError(f"voxelize: valid {tuple(valid.shape)} must be [B, P] = {tuple(points.shape[:2])}")
    if not points.is_floating_point():
        raise ValueError(f"voxelize: points must be floating point, got {points.dtype}")
    b, p = points.shape[:2]
    dtype, device = points.dtype, points.device
    colors = colors.to(dtype)
    lo, hi = split_bounds(bounds, device, dtype)
    nvox = size**3

    finite = torch.isfinite(points).all(-1) & torch.isfinite(colors).all(-1)  # [B, P]
    if valid is not None:
        finite_or_pad = finite | ~valid
        keep = finite & valid
    else:
        finite_or_pad, keep = finite, finite
    n_bad = int((~finite_or_pad).sum())  # one host sync; the log line is worth it
    if n_bad:
        log.warning("voxelize: ignored %d non-finite points (of %d)", n_bad, b * p)
    # Replace non-finite values before any arithmetic so no NaN can reach the sums (NaN * 0 is NaN).
    pts = torch.where(finite.unsqueeze(-1), points, lo)
    keep &= (pts >= lo).all(-1) & (pts <= hi).all(-1)

    ijk = _to_index(pts, lo, hi, size)  # [B, P, 3], clamped: ignored points stay in range
    flat = (ijk[..., 0] * size + ijk[..., 1]) * size + ijk[..., 2]  # [B, P]
    # Ignored points add zeros (count included) at their clamped voxel: the batch stays rectangular,
    # with no boolean compaction (a host sync) and no pile-up of atomics on one spare slot on CUDA.
    rgb = torch.where(finite.unsqueeze(-1), colors, 0.5) * 2 - 1
    feats = torch.cat([pts, rgb, torch.ones_like(pts[..., :1])], -1) * keep.unsqueeze(-1)  # [B, P, 7]

    # Accumulate straight into the output's channels 0-6 (sums of xyz, rgb, count): the grid's memory
    # (40 MB per element at 100^3) is the main cost, so no second buffer and no transpose.
    grid = torch.empty(b, CHANNELS, nvox, dtype=dtype, device=device)
    grid[:, :7] = 0
    grid[:, :7].scatter_add_(2, flat.unsqueeze(1).expand(b, 7, p), feats.transpose(1, 2))
    count = grid[:, 6:7]  # [B, 1, S^3], overwritten by the index channel below
    grid[:, 9:10] = count > 0
    grid[:, :6] /= count.clamp(min=1)
    r = torch.arange(size, device=device, dtype=dtype) / size
    grid[:, 6].view(b, size, size, size)[:] = r.view(size, 1, 1)
    grid[:, 7].view(b, size, size, size)[:] = r.view(1, size, 1)
    grid[:, 8].view(b, size, size, size)[:] = r.view(1, 1, size)
    return grid.view(b, CHANNELS, size, size, size)


def _field(frame: Any, name: str, camera: str) -> np.ndarray:
    value = frame.get(name) if isinstance(frame, Mapping) else getattr(frame, name, None)
    if value is None:
        raise UserError(f"point_cloud: camera {camera!r} has no {name!r}")
    return np.asarray(value)


def point_cloud(
    frames: Mapping[str, Any],  # camera name -> CameraFrame or dict with rgb, depth, intrinsics, extrinsics
    cameras: Iterable[str] | None = None,  # which cameras to merge, in order; None: all of `frames`
    max_depth: float = 10.0,
) -> tuple[np.ndarray, np.ndarray]:  # points [N, 3] float32 world frame, colors [N, 3] float32 in [0, 1]
    """Merged world-frame coloured point cloud of several cameras, without the invalid-depth pixels.

    Non-finite depth values are dropped and counted in a warning; zero or too-far depth silently.
    """
    names = list(frames) if cameras is None else list(cameras)
    missing = [c for c in names if c not in frames]
    if missing:
        raise UserError(f"point_cloud: no frame for camera(s) {missing}; have {sorted(frames)}")
    points, colors, n_bad = [], [], 0
    for name in names:
        f = frames[name]
        rgb, depth = _field(f, "rgb", name), _field(f, "depth", name)
        if rgb.shape[:2] != depth.shape or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(
                f"point_cloud: camera {name!r} rgb {rgb.shape} does not match depth {depth.shape}"
            )
        n_bad += int((~np.isfinite(depth)).sum())
        world, ok = backproject(
            depth, _field(f, "intrinsics", name), _field(f, "extrinsics", name), max_depth
        )
        points.append(world[ok])
        colors.append(rgb[ok].astype(np.float32) / 255.0)
    if n_bad:
        log.warning("point_cloud: dropped %d non-finite depth values (cameras %s)", n_bad, ", ".join(names))
    if not names:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    return np.concatenate(points), np.concatenate(colors)


def pad_clouds(
    clouds: Sequence[tuple[np.ndarray | Tensor, np.ndarray | Tensor]],  # per element: points [N_b, 3], colors
) -> tuple[Tensor, Tensor, Tensor]:  # points [B, P, 3], colors [B, P, 3], valid [B, P] with P = max N_b
    """Stack point clouds of different sizes into a batch for `voxelize` (padding marked invalid)."""
    if not clouds:
        raise ValueError("pad_clouds: no point clouds given")
    n = max(len(p) for p, _ in clouds)
    points = torch.zeros(len(clouds), n, 3)
    colors = torch.zeros(len(clouds), n, 3)
    valid = torch.zeros(len(clouds), n, dtype=torch.bool)
    for i, (p, c) in enumerate(clouds):  # a loop over batch elements, not points
        points[i, : len(p)] = torch.as_tensor(p, dtype=torch.float32)
        colors[i, : len(c)] = torch.as_tensor(c, dtype=torch.float32)
        valid[i, : len(p)] = True
    return points, colors, valid
