"""What the viewer draws, as arrays: splat covariances, gripper glyphs, heatmap cells, the fused cloud and
its voxels, and the opening view's projection (which the screenshot test relies on)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from mgpp.geometry.voxel import SCENE_BOUNDS, voxel_to_world, voxelize
from mgpp.sim.types import CameraFrame
from mgpp.view.content import (
    VIEW_CAMERA,
    covariances,
    fused_cloud,
    gripper_glyph,
    heat_cells,
    look_at_rotation,
    occupied_voxels,
    project_to_view,
)


def test_covariances_have_the_scales_as_standard_deviations_along_the_rotated_axes():
    rot = Rotation.random(5, random_state=0)
    xyzw = rot.as_quat()
    scales = np.random.default_rng(0).uniform(0.001, 0.05, (5, 3))
    cov = covariances(xyzw[:, [3, 0, 1, 2]], scales)
    axes = rot.as_matrix()  # columns: the Gaussian's own axes in the world
    for n in range(5):
        for k in range(3):
            v = axes[n][:, k]
            assert v @ cov[n] @ v == pytest.approx(scales[n, k] ** 2, rel=1e-4)


def test_gripper_glyph_is_wide_open_narrow_closed_and_its_fingertips_end_at_the_target():
    pos, quat = np.array([0.1, -0.2, 0.95]), Rotation.from_euler("x", 180, degrees=True).as_quat()  # z down
    opened, closed = gripper_glyph(pos, quat, 1.0), gripper_glyph(pos, quat, 0.0)
    width = lambda g: np.linalg.norm(g[0, 1] - g[0, 0])  # noqa: E731 - the palm segment
    assert width(opened) > 4 * width(closed)
    tips = opened[1:, 1]  # each finger's far end
    assert np.allclose(tips.mean(0), pos, atol=1e-6)
    assert (opened[1:, 0, 2] > pos[2] + 0.04).all()  # the palm is above: the gripper points down


def test_heat_cells_keep_the_voxels_above_the_threshold_times_the_peak():
    size = 10
    flat = np.array([0, 5, 123, 999])
    probs = np.array([0.5, 0.3, 0.1, 0.01], np.float32)
    centres, colours = heat_cells(flat, probs, 0.25, SCENE_BOUNDS, size)
    ijk = np.array([[0, 0, 0], [0, 0, 5]])
    assert np.allclose(centres, voxel_to_world(ijk, SCENE_BOUNDS, size), atol=1e-6)
    assert tuple(colours[0]) == (255, 230, 0) and colours[1][1] < colours[0][1]  # the peak yellowest
    assert len(heat_cells(flat, probs, 0.01, SCENE_BOUNDS, size)[0]) == 4


def _camera(depth: float = 1.0, res: int = 8) -> CameraFrame:
    k = np.array([[res, 0, res / 2], [0, res, res / 2], [0, 0, 1]], np.float32)
    ext = np.eye(4, dtype=np.float32)
    ext[:3, :3] = look_at_rotation((0.0, 0.0, 2.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    ext[:3, 3] = (0.0, 0.0, 2.0)
    d = np.full((res, res), depth, np.float32)
    d[0, 0] = np.nan  # an invalid pixel is dropped
    rgb = np.full((res, res, 3), 200, np.uint8)
    return CameraFrame(rgb, d, np.full((res, res), 3, np.int16), k, ext)


def test_fused_cloud_drops_invalid_depth_crops_to_bounds_and_voxels_match_voxelize():
    cams = {"a": _camera(1.0), "b": _camera(1.5)}  # planes at z = 1.0 and 0.5 in the world
    pts, rgb, ids = fused_cloud(cams)
    assert len(pts) == 2 * 63 and (ids == 3).all() and (rgb == 200).all()
    assert np.allclose(np.sort(np.unique(pts[:, 2].round(5))), [0.5, 1.0])
    bounds = (-1.0, -1.0, 0.9, 1.0, 1.0, 1.1)  # only the plane at z = 1
    inside, _, _ = fused_cloud(cams, bounds)
    assert len(inside) == 63 and np.allclose(inside[:, 2], 1.0)
    centres, colours = occupied_voxels(inside, np.full((63, 3), 200, np.uint8), bounds, 4)
    grid = voxelize(torch.from_numpy(inside[None]), torch.full((1, 63, 3), 200 / 255), bounds, 4)[0]
    assert len(centres) == int(grid[9].sum()) > 0
    assert (np.abs(colours.astype(int) - 200) <= 1).all()


def test_the_opening_view_projects_its_look_at_point_to_the_picture_centre_and_up_is_up():
    w, h = 1280, 800
    centre = project_to_view(np.array([VIEW_CAMERA["look_at"]]), w, h)[0]
    assert np.allclose(centre, (w / 2, h / 2), atol=1e-6)
    above = project_to_view(np.array([np.add(VIEW_CAMERA["look_at"], (0, 0, 0.1))]), w, h)[0]
    assert above[1] < h / 2  # higher in the world is higher in the picture
