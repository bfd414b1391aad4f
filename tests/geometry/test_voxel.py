"""Voxelization: occupancy of known boxes, channel values, ignored points, batching, index <-> world."""

import logging

import numpy as np
import pytest
import torch

from mgpp.errors import UserError
from mgpp.geometry.voxel import (
    SCENE_BOUNDS,
    in_bounds,
    pad_clouds,
    point_cloud,
    voxel_centers,
    voxel_to_world,
    voxelize,
    world_to_grid,
    world_to_voxel,
)
from mgpp.sim.cameras import intrinsics, look_at
from mgpp.sim.executor import WORKSPACE_BOUNDS

BOUNDS = (-0.3, -0.6, 0.7, 0.5, 0.6, 1.3)  # deliberately not a cube: per-axis voxel sizes differ
SIZE = 20


def solid_box(lo, hi, spacing: float) -> np.ndarray:
    """Lattice points [N, 3] filling the box, both faces included."""
    axes = [np.linspace(a, b, int(np.ceil((b - a) / spacing)) + 1) for a, b in zip(lo, hi, strict=True)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def expected_voxels(lo, hi, bounds, size) -> set[tuple[int, int, int]]:
    """Voxels a solid box intersects, computed independently in float64 from the voxel edges."""
    blo, bhi = np.array(bounds[:3]), np.array(bounds[3:])
    res = (bhi - blo) / size
    first = np.floor((np.array(lo) - blo) / res).astype(int)
    last = np.floor((np.array(hi) - blo) / res).astype(int)
    ranges = [range(f, la + 1) for f, la in zip(first, last, strict=True)]
    return {(i, j, k) for i in ranges[0] for j in ranges[1] for k in ranges[2]}


def test_known_boxes_occupy_exactly_their_voxels():
    res = (np.array(BOUNDS[3:]) - np.array(BOUNDS[:3])) / SIZE
    # Box faces sit 0.3 voxel into their end voxels (away from edges, so float32 cannot flip them).
    blo = np.array(BOUNDS[:3])
    boxes = [
        (blo + res * [2.3, 3.3, 0.3], blo + res * [4.7, 7.3, 1.6]),  # a block on the floor of the grid
        (blo + res * [10.3, 10.4, 5.3], blo + res * [12.6, 10.8, 9.7]),  # a thin slab, one voxel in y
    ]
    pts = np.concatenate([solid_box(lo, hi, res.min() / 4) for lo, hi in boxes])
    colors = np.full_like(pts, 0.5)
    grid = voxelize(
        torch.tensor(pts[None], dtype=torch.float32), torch.tensor(colors[None]).float(), BOUNDS, SIZE
    )
    assert grid.shape == (1, 10, SIZE, SIZE, SIZE)
    occupied = {tuple(v) for v in torch.nonzero(grid[0, 9]).tolist()}
    expected = expected_voxels(*boxes[0], BOUNDS, SIZE) | expected_voxels(*boxes[1], BOUNDS, SIZE)
    assert len(expected) == 3 * 5 * 2 + 3 * 1 * 5
    assert occupied == expected
    assert set(grid[0, 9].unique().tolist()) == {0.0, 1.0}


def test_hand_case_channels():
    bounds, size = (0.0, 0.0, 0.0, 2.0, 2.0, 2.0), 2  # 1 m voxels
    pts = torch.tensor([[[0.2, 0.3, 0.4], [0.6, 0.5, 0.8], [1.5, 0.5, 1.5], [2.0, 0.0, 2.0]]])
    rgb = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.5, 0.5, 0.5], [1.0, 1.0, 1.0]]])
    g = voxelize(pts, rgb, bounds, size)[0]  # [10, 2, 2, 2]
    torch.testing.assert_close(g[0:3, 0, 0, 0], torch.tensor([0.4, 0.4, 0.6]))
    torch.testing.assert_close(g[3:6, 0, 0, 0], torch.tensor([0.0, -1.0, 0.0]))  # mean (0.5, 0, 0.5)
    # Voxel (1, 0, 1) holds a point and the point on the upper bound (inclusive bounds).
    torch.testing.assert_close(g[0:3, 1, 0, 1], torch.tensor([1.75, 0.25, 1.75]))
    torch.testing.assert_close(g[3:6, 1, 0, 1], torch.tensor([0.5, 0.5, 0.5]))  # mean 0.75 -> 0.5
    assert g[9].sum() == 2 and g[9, 0, 0, 0] == 1 and g[9, 1, 0, 1] == 1
    empty = g[9] == 0
    assert (g[0:6][:, empty] == 0).all()
    for i, j, k in [(0, 0, 0), (1, 0, 1), (0, 1, 1)]:  # index / size everywhere, occupied or not
        torch.testing.assert_close(g[6:9, i, j, k], torch.tensor([i, j, k]) / size)


def test_out_of_bounds_and_non_finite_points_are_ignored_and_counted(caplog):
    g = torch.Generator().manual_seed(0)
    lo, hi = torch.tensor(BOUNDS[:3]), torch.tensor(BOUNDS[3:])
    pts = lo + torch.rand(1, 500, 3, generator=g) * (hi - lo)
    rgb = torch.rand(1, 500, 3, generator=g)
    clean = voxelize(pts, rgb, BOUNDS, SIZE)
    bad_pts = torch.tensor([[[0.0, 0.0, 2.0], [-5.0, 0.0, 1.0], [float("nan"), 0.0, 1.0], [0.0, float("inf"), 1.0],
                             [0.1, 0.1, 1.0]]])  # fmt: skip
    bad_rgb = torch.tensor(
        [[[1.0, 1.0, 1.0]] * 4 + [[float("nan"), 0.0, 0.0]]]
    )  # last: NaN colour, in bounds
    with caplog.at_level(logging.WARNING, logger="mgpp.geometry.voxel"):
        dirty = voxelize(torch.cat([pts, bad_pts], 1), torch.cat([rgb, bad_rgb], 1), BOUNDS, SIZE)
    assert torch.isfinite(dirty).all()
    assert torch.equal(dirty, clean)
    assert "ignored 3 non-finite points (of 505)" in caplog.text


def test_batch_elements_are_independent_and_padding_is_ignored():
    g = torch.Generator().manual_seed(1)
    lo, hi = torch.tensor(BOUNDS[:3]), torch.tensor(BOUNDS[3:])
    clouds = [
        (lo + torch.rand(n, 3, generator=g) * (hi - lo), torch.rand(n, 3, generator=g)) for n in (300, 50, 0)
    ]
    pts, rgb, valid = pad_clouds(clouds)
    assert pts.shape == (3, 300, 3) and valid.sum(1).tolist() == [300, 50, 0]
    batched = voxelize(pts, rgb, BOUNDS, SIZE, valid=valid)
    for i, (p, c) in enumerate(clouds):
        single = voxelize(p[None], c[None], BOUNDS, SIZE)[0]
        torch.testing.assert_close(batched[i], single, rtol=0, atol=1e-6)
    assert batched[2, 9].sum() == 0  # all padding: an empty grid, not element 0's points


def test_index_world_round_trip():
    rng = np.random.default_rng(2)
    idx = rng.integers(0, SIZE, size=(1000, 3))
    assert np.array_equal(world_to_voxel(voxel_to_world(idx, BOUNDS, SIZE), BOUNDS, SIZE), idx)
    lo, hi = np.array(BOUNDS[:3]), np.array(BOUNDS[3:])
    pts = lo + rng.random((1000, 3)) * (hi - lo)
    centres = voxel_to_world(world_to_voxel(pts, BOUNDS, SIZE), BOUNDS, SIZE)
    assert (np.abs(centres - pts) <= (hi - lo) / SIZE / 2 + 1e-12).all()
    # Torch agrees with numpy, and voxel_centers with voxel_to_world.
    t_idx = world_to_voxel(torch.tensor(pts, dtype=torch.float32), BOUNDS, SIZE)
    assert torch.equal(t_idx, torch.from_numpy(world_to_voxel(pts, BOUNDS, SIZE)))
    grid = voxel_centers(BOUNDS, SIZE)
    assert grid.shape == (SIZE, SIZE, SIZE, 3)
    torch.testing.assert_close(
        grid[3, 7, 11].double(), torch.from_numpy(voxel_to_world(np.array([3, 7, 11]), BOUNDS, SIZE))
    )
    # The voxelized occupancy of the centres is the full grid, and each centre's xyz is itself.
    vox = voxelize(grid.reshape(1, -1, 3), torch.zeros(1, SIZE**3, 3), BOUNDS, SIZE)[0]
    assert vox[9].all()
    torch.testing.assert_close(vox[0:3].permute(1, 2, 3, 0), grid)


def test_scene_bounds_contain_table_top_and_workspace():
    lo, hi = np.array(SCENE_BOUNDS[:3]), np.array(SCENE_BOUNDS[3:])
    table = np.array([[-0.4, -0.6, 0.8], [0.4, 0.6, 0.8]])  # mgpp.sim.scene: 0.8 x 1.2 m top at z = 0.8
    ws = np.array([WORKSPACE_BOUNDS[:3], WORKSPACE_BOUNDS[3:]])
    for corner in np.concatenate([table, ws]):
        assert (corner > lo).all() and (corner < hi).all(), corner
    assert ((hi - lo) - (ws[1] - ws[0]) <= 0.15 + 1e-9).all()  # tight: at most a few cm of margin a side
    assert in_bounds(torch.tensor(ws, dtype=torch.float32), SCENE_BOUNDS).all()


def test_point_cloud_merges_cameras_and_drops_invalid_depth(caplog):
    h = w = 16
    k = intrinsics(60.0, w, h)
    down = look_at(
        np.array([0.0, 0.0, 2.0]), np.array([0.0, 0.0, 0.8]), up=(1.0, 0.0, 0.0)
    )  # 1.2 m above z=0.8
    depth = np.full((h, w), 1.2, np.float32)
    depth[0, 0], depth[1, 1], depth[2, 2], depth[3, 3] = np.nan, np.inf, 0.0, 50.0  # 2 non-finite, 2 invalid
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[..., 0] = 255
    frames = {
        "overhead": {"rgb": rgb, "depth": depth, "intrinsics": k, "extrinsics": down},
        "unused": {"rgb": rgb, "depth": depth, "intrinsics": k, "extrinsics": down},
    }
    with caplog.at_level(logging.WARNING, logger="mgpp.geometry.voxel"):
        pts, colors = point_cloud(frames, ["overhead", "overhead"])
    assert pts.shape == (2 * (h * w - 4), 3) and colors.shape == pts.shape
    np.testing.assert_allclose(pts[:, 2], 0.8, atol=1e-5)
    assert np.isfinite(pts).all()
    np.testing.assert_array_equal(colors[0], [1.0, 0.0, 0.0])
    assert "dropped 4 non-finite depth values" in caplog.text
    with pytest.raises(UserError, match="front"):
        point_cloud(frames, ["front"])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    g = torch.Generator().manual_seed(3)
    lo, hi = torch.tensor(BOUNDS[:3]), torch.tensor(BOUNDS[3:])
    pts = lo - 0.1 + torch.rand(2, 5000, 3, generator=g) * (hi - lo + 0.2)
    rgb = torch.rand(2, 5000, 3, generator=g)
    cpu = voxelize(pts, rgb, BOUNDS, SIZE)
    gpu = voxelize(pts.cuda(), rgb.cuda(), BOUNDS, SIZE)
    torch.testing.assert_close(gpu.cpu(), cpu, rtol=0, atol=1e-5)


def test_world_to_grid_floors_to_world_to_voxel_for_arrays_and_tensors():
    pts = np.array([[-0.3, 0.1, 0.9], [0.2, -0.5, 1.3]])
    grid = world_to_grid(pts, SCENE_BOUNDS, 50)
    assert grid.dtype == np.float64
    np.testing.assert_array_equal(np.floor(grid).astype(np.int64), world_to_voxel(pts, SCENE_BOUNDS, 50))
    t = world_to_grid(torch.tensor(pts, dtype=torch.float32), SCENE_BOUNDS, 50)  # a tensor stays a tensor
    assert isinstance(t, torch.Tensor) and t.dtype == torch.float32
    np.testing.assert_allclose(t.numpy(), grid, atol=1e-4)
