"""What `mgpp view` draws, as numpy arrays: the fused point cloud, occupied voxels, splat covariances,
gripper glyphs, heatmap cells, image colourings, and the viewer's opening camera (with its projection,
so a screenshot can be checked against where things should be)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from mgpp.data.preview import INSTANCE_PALETTE
from mgpp.geometry.pointcloud import backproject
from mgpp.geometry.voxel import Bounds, in_bounds, voxel_extent, voxel_to_world, voxelize
from mgpp.sim.types import CameraFrame

# Each arm's colour for its targets, glyphs and paths: saturated hues the scene (greys, wood, the task
# objects' primaries) does not have, so a marker is told apart from the point cloud at a glance (and by
# the screenshot test, by colour)
ARM_COLOURS: dict[str, tuple[int, int, int]] = {"right": (255, 0, 200), "left": (0, 215, 255)}
OUTCOME_COLOURS = {"success": (40, 200, 60), "error": (230, 40, 30), "moved": (150, 150, 150)}
HEAT_LOW, HEAT_HIGH = np.array([120, 0, 0], np.float32), np.array([255, 230, 0], np.float32)

# The opening view: from in front of the table (robots stand at x = -0.56 facing +x), a little to the right
# arm's side and above, looking at the table's centre; z is up. fov is vertical, in degrees.
VIEW_CAMERA = {
    "position": (1.2, -0.62, 1.55),
    "look_at": (0.0, 0.08, 0.88),
    "up": (0.0, 0.0, 1.0),
    "fov": 50.0,
}

GRIPPER_DEPTH = 0.05  # metres from the palm to the grip point (the controlled frame, between the fingertips)
GRIPPER_HALF_OPEN = 0.04  # half the finger spread drawn for an open gripper (a Panda opens ~8 cm)
GRIPPER_HALF_CLOSED = 0.008


def instance_colours(ids: np.ndarray) -> np.ndarray:  # [...] int -> [..., 3] uint8
    """The instance palette `mgpp dataset inspect --picture` uses (id 0, background, black)."""
    return INSTANCE_PALETTE[np.asarray(ids, np.int64) % len(INSTANCE_PALETTE)]


def depth_colours(depth: np.ndarray) -> np.ndarray:  # [H, W] metres -> [H, W, 3] uint8, near bright
    """Depth as grey, near white and far black between the 1st and 99th percentiles (as the preview)."""
    d = np.where(np.isfinite(depth), depth, np.nan)
    if not np.isfinite(d).any():
        return np.zeros((*depth.shape, 3), np.uint8)
    near, far = np.nanpercentile(d, 1), np.nanpercentile(d, 99)
    grey = 255 * (1 - np.clip((np.nan_to_num(d, nan=far) - near) / max(far - near, 1e-6), 0, 1))
    return np.repeat(grey.astype(np.uint8)[..., None], 3, -1)


def camera_image(frame: CameraFrame, kind: str) -> np.ndarray:
    """One camera's picture for its frustum: "rgb", "depth" or "instances" (black where not stored)."""
    if kind == "depth":
        return depth_colours(np.asarray(frame.depth))
    if kind == "instances":
        if frame.seg is None:
            return np.zeros_like(np.asarray(frame.rgb))
        return instance_colours(frame.seg)
    return np.asarray(frame.rgb)


def fused_cloud(
    cameras: Mapping[str, CameraFrame], bounds: Bounds | None = None, max_depth: float = 10.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All cameras' back-projected pixels: points [N, 3] float32, rgb [N, 3] uint8 and instance ids [N]
    (-1 where a camera stored no masks), without invalid depth; only inside ``bounds`` when given (the
    voxel grid's crop: what the agent sees)."""
    pts, rgb, ids = [], [], []
    for frame in cameras.values():
        world, ok = backproject(np.asarray(frame.depth), frame.intrinsics, frame.extrinsics, max_depth)
        pts.append(world[ok])
        rgb.append(np.asarray(frame.rgb)[ok])
        seg = np.full(ok.shape, -1, np.int64) if frame.seg is None else np.asarray(frame.seg, np.int64)
        ids.append(seg[ok])
    if not pts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros(0, np.int64)
    points, colours, instances = np.concatenate(pts), np.concatenate(rgb), np.concatenate(ids)
    if bounds is not None:
        keep = in_bounds(torch.from_numpy(points), bounds).numpy()
        points, colours, instances = points[keep], colours[keep], instances[keep]
    return points.astype(np.float32), colours.astype(np.uint8), instances


def occupied_voxels(
    points: np.ndarray, colours: np.ndarray, bounds: Bounds, size: int
) -> tuple[np.ndarray, np.ndarray]:
    """Centres [M, 3] and mean colours [M, 3] uint8 of the voxels the points occupy: the agent's input grid
    (`mgpp.geometry.voxel.voxelize`, the same binning training uses)."""
    grid = voxelize(
        torch.from_numpy(points[None]).float(),
        torch.from_numpy(colours[None].astype(np.float32) / 255.0),
        bounds,
        size,
    )[0]
    occupied = torch.nonzero(grid[9] > 0)  # [M, 3] (x, y, z)
    mean_rgb = grid[3:6][:, occupied[:, 0], occupied[:, 1], occupied[:, 2]].T  # [M, 3] in [-1, 1]
    centres = voxel_to_world(occupied.numpy(), bounds, size).astype(np.float32)
    rgb = ((mean_rgb.numpy() + 1) * 127.5).clip(0, 255).astype(np.uint8)
    return centres, rgb


def covariances(quats_wxyz: np.ndarray, scales: np.ndarray) -> np.ndarray:  # [N, 4], [N, 3] -> [N, 3, 3]
    """Each Gaussian's covariance R diag(s^2) R^T (scales are standard deviations, mgpp's Gaussians)."""
    q = np.asarray(quats_wxyz, np.float64)
    r = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()  # scipy wants xyzw
    s2 = np.asarray(scales, np.float64) ** 2
    return np.einsum("nij,nj,nkj->nik", r, s2, r).astype(np.float32)


def gripper_glyph(pos: np.ndarray, quat_xyzw: np.ndarray, open_: float) -> np.ndarray:  # -> [3, 2, 3]
    """Three segments drawing a gripper at a target pose: the palm and two fingers. The controlled frame's
    z axis points from the hand to the grip point and the fingers part along its y axis (the Panda's
    grip site), so an open gripper is drawn wide and a closed one narrow."""
    half = GRIPPER_HALF_OPEN if open_ > 0.5 else GRIPPER_HALF_CLOSED
    d = GRIPPER_DEPTH
    local = np.array(
        [[[0, -half, -d], [0, half, -d]], [[0, -half, -d], [0, -half, 0]], [[0, half, -d], [0, half, 0]]],
        np.float64,
    )
    world = Rotation.from_quat(np.asarray(quat_xyzw, np.float64)).apply(local.reshape(-1, 3))
    return (world + np.asarray(pos, np.float64)).reshape(3, 2, 3).astype(np.float32)


def heat_cells(
    flat: np.ndarray, probs: np.ndarray, threshold: float, bounds: Bounds, size: int
) -> tuple[np.ndarray, np.ndarray]:
    """The voxels of one arm's translation heatmap whose probability is at least ``threshold`` times the
    peak's: centres [M, 3] and colours [M, 3] uint8 (dark red at the threshold to yellow at the peak).
    ``flat`` [K] are flat voxel indices (x*S*S + y*S + z) and ``probs`` [K] their softmax probabilities."""
    probs = np.asarray(probs, np.float32)
    if probs.size == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
    peak = float(probs.max())
    keep = probs >= threshold * peak
    f = np.asarray(flat, np.int64)[keep]
    ijk = np.stack([f // (size * size), (f // size) % size, f % size], -1)
    rel = (probs[keep] / peak)[:, None]
    lo = float(np.clip(threshold, 0.0, 0.999))
    t = np.clip((rel - lo) / (1 - lo), 0, 1)
    colours = (HEAT_LOW + t * (HEAT_HIGH - HEAT_LOW)).astype(np.uint8)
    return voxel_to_world(ijk, bounds, size).astype(np.float32), colours


def voxel_side(bounds: Bounds, size: int) -> float:
    """A drawn voxel's side: the smallest of its three extents (the grid's voxels are not cubes)."""
    return float(min(voxel_extent(bounds, size)))


def look_at_rotation(position: Sequence[float], look_at: Sequence[float], up: Sequence[float]) -> np.ndarray:
    """Camera-to-world rotation [3, 3] (OpenCV axes: x right, y down, z forward) looking from ``position``
    at ``look_at`` with ``up`` up on the picture."""
    z = np.asarray(look_at, np.float64) - np.asarray(position, np.float64)
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, np.float64))
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def project_to_view(points: np.ndarray, width: int, height: int, camera: dict = VIEW_CAMERA) -> np.ndarray:
    """Pixel coordinates [N, 2] (x right, y down) of world points [N, 3] in a ``width`` x ``height``
    picture of the opening view (a pinhole with the vertical ``fov``, as the browser draws it)."""
    r = look_at_rotation(camera["position"], camera["look_at"], camera["up"])
    cam = (np.asarray(points, np.float64) - np.asarray(camera["position"], np.float64)) @ r
    f = 0.5 * height / np.tan(np.radians(camera["fov"]) / 2)
    return np.stack([width / 2 + f * cam[:, 0] / cam[:, 2], height / 2 + f * cam[:, 1] / cam[:, 2]], -1)
