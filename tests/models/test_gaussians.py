"""Gaussian regressor: volume sampling, anchors, init, rendering a batch of Gaussian sets."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mgpp.geometry.cameras import invert_rigid
from mgpp.geometry.pointcloud import backproject
from mgpp.geometry.voxel import SCENE_BOUNDS, in_bounds
from mgpp.models.gaussians import (
    GaussianConfig,
    GaussianRegressor,
    Gaussians,
    ResnetFC,
    positional_encoding,
    render_gaussians,
    sample_volume,
    select_anchors,
)
from mgpp.render.rasterize import rasterize
from mgpp.sim.cameras import intrinsics, look_at

FRONT_EYE, FRONT_TARGET = np.array([1.15, 0.0, 1.45]), np.array([-0.05, 0.0, 0.85])  # mgpp.sim.cameras


def front_table_cloud(res: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The front camera's back-projected depth of the table top (z = 0.8, 0.8 x 1.2 m): a synthetic
    supervision-free input. Returns points [1, res^2, 3], valid [1, res^2], viewmat [4, 4], K [3, 3]."""
    pose = look_at(FRONT_EYE, FRONT_TARGET)
    K = intrinsics(50.0, res, res)
    u, v = np.meshgrid(np.arange(res) + 0.5, np.arange(res) + 0.5)
    ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ pose[:3, :3].T
    t = (0.8 - pose[2, 3]) / ray[..., 2]  # z-depth: the camera-frame ray has z = 1
    hit = pose[:3, 3] + t[..., None] * ray
    on_table = (t > 0) & (np.abs(hit[..., 0]) <= 0.4) & (np.abs(hit[..., 1]) <= 0.6)
    points, valid = backproject(np.where(on_table, t, 0.0), K, pose)
    pts = torch.from_numpy(points.reshape(1, -1, 3))
    ok = torch.from_numpy(valid.reshape(1, -1)) & in_bounds(pts, SCENE_BOUNDS)
    return pts, ok, invert_rigid(torch.from_numpy(pose)).float(), torch.tensor(K, dtype=torch.float32)


def small_cfg(**kw) -> GaussianConfig:  # noqa: ANN003
    return GaussianConfig(hidden=32, blocks=2, pe_freqs=2, **kw)


def perturb_(module: torch.nn.Module, std: float = 1e-2, seed: int = 0) -> None:
    """Give every zero-initialized layer small random weights (a network some steps into training)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(std * torch.randn(p.shape, generator=gen))


# ---------------------------------------------------------------- sample_volume


def test_sample_volume_hits_voxel_centres_exactly() -> None:
    # Non-cubic, non-unit voxels so that swapped axes or an off-by-half convention cannot pass.
    lo, size = np.array([-1.0, 0.5, 2.0]), np.array([4, 5, 6])
    res = np.array([0.1, 0.2, 0.05])
    bounds = tuple(lo) + tuple(lo + size * res)
    vol = torch.randn(2, 3, *size.tolist(), dtype=torch.float64)
    ijk = np.array([[0, 0, 0], [3, 4, 5], [1, 2, 3], [2, 0, 4]])
    pts = torch.tensor(lo + (ijk + 0.5) * res).expand(2, -1, -1)
    out = sample_volume(vol, pts, bounds)
    assert out.shape == (2, 4, 3)
    for n, (i, j, k) in enumerate(ijk):
        torch.testing.assert_close(out[:, n], vol[:, :, i, j, k])


def test_sample_volume_interpolates_between_centres() -> None:
    lo, res = np.array([-1.0, 0.5, 2.0]), np.array([0.1, 0.2, 0.05])
    size = (4, 5, 6)
    bounds = tuple(lo) + tuple(lo + np.array(size) * res)
    vol = torch.randn(1, 2, *size, dtype=torch.float64)
    # A quarter of the way from centre (1, 2, 3) to (2, 2, 3) along x only.
    p = lo + (np.array([1, 2, 3]) + 0.5 + np.array([0.25, 0, 0])) * res
    got = sample_volume(vol, torch.tensor(p)[None, None], bounds)[0, 0]
    torch.testing.assert_close(got, 0.75 * vol[0, :, 1, 2, 3] + 0.25 * vol[0, :, 2, 2, 3])
    # Fractions (0.2, 0.6, 0.9) on all three axes: the full trilinear weights by hand.
    f = np.array([0.2, 0.6, 0.9])
    p = lo + (np.array([0, 1, 2]) + 0.5 + f) * res
    want = torch.zeros(2, dtype=torch.float64)
    for di in (0, 1):
        for dj in (0, 1):
            for dk in (0, 1):
                w = np.prod([f[a] if d else 1 - f[a] for a, d in enumerate((di, dj, dk))])
                want += w * vol[0, :, di, 1 + dj, 2 + dk]
    torch.testing.assert_close(sample_volume(vol, torch.tensor(p)[None, None], bounds)[0, 0], want)
    # The bounds' corner lies beyond the first centre: it reads the border voxel, not a blend with 0.
    corner = sample_volume(vol, torch.tensor(lo)[None, None], bounds)[0, 0]
    torch.testing.assert_close(corner, vol[0, :, 0, 0, 0])


def test_sample_volume_is_differentiable_and_checks_shapes() -> None:
    vol = torch.randn(1, 2, 3, 3, 3, requires_grad=True)
    pts = torch.rand(1, 5, 3)
    sample_volume(vol, pts, (0, 0, 0, 1, 1, 1)).sum().backward()
    assert vol.grad is not None and vol.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="points"):
        sample_volume(vol, torch.rand(2, 5, 3), (0, 0, 0, 1, 1, 1))
    with pytest.raises(ValueError, match="volume"):
        sample_volume(torch.randn(2, 3, 3, 3), pts, (0, 0, 0, 1, 1, 1))
    with pytest.raises(ValueError, match="bounds"):
        sample_volume(vol, pts, (0, 0, 0, 1, 1))


# ---------------------------------------------------------------- encoding, MLP


def test_positional_encoding_layout() -> None:
    x = torch.tensor([[0.5, -0.25, 1.0]])
    pe = positional_encoding(x, 3)
    assert pe.shape == (1, 3 + 18)
    torch.testing.assert_close(pe[0, :3], x[0])
    torch.testing.assert_close(pe[0, 3:6], torch.sin(math.pi * x[0]))  # k = 0 sines
    torch.testing.assert_close(pe[0, 6:9], torch.sin(2 * math.pi * x[0]))  # k = 1 sines
    torch.testing.assert_close(pe[0, 12:15], torch.cos(math.pi * x[0]))  # k = 0 cosines
    assert positional_encoding(torch.zeros(2, 7, 3), 6).shape == (2, 7, 39)
    with pytest.raises(ValueError, match="x"):
        positional_encoding(torch.zeros(4, 2), 2)


def test_resnet_blocks_start_as_identity() -> None:
    net = ResnetFC(5, 16, 3, blocks=4)
    x = torch.randn(7, 5)
    torch.testing.assert_close(net(x), net.lin_out(torch.relu(net.lin_in(x))))
    perturb_(net)
    assert not torch.allclose(net(x), net.lin_out(torch.relu(net.lin_in(x))))
    with pytest.raises(ValueError, match="x"):
        net(torch.randn(7, 4))


# ---------------------------------------------------------------- anchors


def test_select_anchors_returns_only_valid_points() -> None:
    pts = torch.randn(2, 50, 3)
    valid = torch.rand(2, 50, generator=torch.Generator().manual_seed(1)) < 0.6
    a = select_anchors(pts, valid, 20, torch.Generator().manual_seed(0))
    assert a.shape == (2, 20, 3)
    for b in range(2):
        same = (a[b][:, None] == pts[b][None]).all(-1)  # [20, 50] exact copies
        assert same.any(1).all()
        match = same.float().argmax(1)
        assert valid[b, match].all()
        assert len(set(match.tolist())) == 20  # enough valid points: no repeats
    again = select_anchors(pts, valid, 20, torch.Generator().manual_seed(0))
    torch.testing.assert_close(a, again)


def test_select_anchors_with_few_valid_points_uses_all_of_them() -> None:
    pts = torch.randn(1, 30, 3)
    valid = torch.zeros(1, 30, dtype=torch.bool)
    chosen = [1, 3, 5, 8, 11, 14, 17, 21, 25, 29]
    valid[0, chosen] = True
    a = select_anchors(pts, valid, 12, torch.Generator().manual_seed(0))
    match = (a[0][:, None] == pts[0][None]).all(-1).float().argmax(1)
    assert set(match.tolist()) == set(chosen)  # every valid point once, only 2 repeats


def test_select_anchors_errors() -> None:
    pts = torch.randn(2, 10, 3)
    valid = torch.ones(2, 10, dtype=torch.bool)
    valid[1] = False
    with pytest.raises(ValueError, match="row 1"):
        select_anchors(pts, valid, 4)
    with pytest.raises(ValueError, match="valid"):
        select_anchors(pts, valid[:, :5], 4)
    with pytest.raises(ValueError, match="points"):
        select_anchors(pts[..., :2], valid, 4)
    with pytest.raises(ValueError, match="count"):
        select_anchors(pts, torch.ones(2, 10, dtype=torch.bool), 0)


# ---------------------------------------------------------------- regressor


def test_regressor_init_state() -> None:
    cfg = small_cfg()
    reg = GaussianRegressor(cfg, feature_channels=4, num_classes=3)
    vol = torch.randn(2, 4, 6, 6, 6)
    anchors = torch.rand(2, 100, 3) * 0.5
    g = reg(vol, anchors, (0, 0, 0, 0.5, 0.5, 0.5))
    assert g.logits is not None and g.logits.shape == (2, 100, 3) and g.features.shape == (2, 100, 4)
    torch.testing.assert_close(g.means, anchors)
    torch.testing.assert_close(g.scales, torch.full_like(g.scales, cfg.init_scale))
    torch.testing.assert_close(g.opacities, torch.full_like(g.opacities, cfg.init_opacity))
    torch.testing.assert_close(g.quats, torch.tensor([1.0, 0, 0, 0]).expand(2, 100, 4))
    torch.testing.assert_close(g.colors, torch.full_like(g.colors, 0.5))
    torch.testing.assert_close(g.logits, torch.zeros_like(g.logits))
    # features are the volume sampled at the anchors
    torch.testing.assert_close(g.features, sample_volume(vol, anchors, (0, 0, 0, 0.5, 0.5, 0.5)))
    assert GaussianRegressor(cfg, 4, 0)(vol, anchors, (0, 0, 0, 0.5, 0.5, 0.5)).logits is None


def test_regressor_keeps_fp32_geometry_under_a_bf16_autocast() -> None:
    # `--precision bf16`: the volume and the MLP run in bf16, but a mean rounded to bf16 would move by up to
    # 4 mm at 1 m; the anchors (world points of the scene bounds) and the means stay fp32.
    cfg = small_cfg()
    reg = GaussianRegressor(cfg, 4, 2)
    anchors = torch.tensor(SCENE_BOUNDS[:3]) + torch.rand(1, 64, 3) * 0.5  # 0.78-1.3 m in z
    vol = torch.randn(1, 4, 6, 6, 6)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        g = reg(vol.bfloat16(), anchors, SCENE_BOUNDS)
    assert g.means.dtype == torch.float32
    torch.testing.assert_close(g.means, anchors, rtol=0, atol=1e-6)  # the zero-initialized offsets


def test_regressor_outputs_stay_in_range_for_extreme_weights() -> None:
    cfg = small_cfg()
    reg = GaussianRegressor(cfg, 4, 2)
    with torch.no_grad():
        reg.net.lin_out.bias.fill_(50.0)  # saturate every head
    anchors = torch.rand(1, 64, 3)
    g = reg(torch.randn(1, 4, 4, 4, 4), anchors, (0, 0, 0, 1, 1, 1))
    assert (g.means - anchors).abs().max() <= cfg.max_offset + 1e-6
    assert torch.all(g.scales <= cfg.max_scale) and torch.all(g.scales > 0)
    assert torch.all(g.opacities <= 1) and torch.all(g.colors <= 1)
    torch.testing.assert_close(g.quats.norm(dim=-1), torch.ones(1, 64))
    with torch.no_grad():
        reg.net.lin_out.bias.fill_(-200.0)
    g = reg(torch.randn(1, 4, 4, 4, 4), anchors, (0, 0, 0, 1, 1, 1))
    assert torch.all(g.scales >= cfg.min_scale)  # exp underflow would hand the rasterizer a 0 scale


def test_regressor_init_renders_a_sane_front_view() -> None:
    # The paper's size: 16,384 anchors of a 256^2 front view (no repeats), rendered from that camera.
    # The output layer is zero at init, so the hidden width does not change the render.
    points, valid, viewmat, _ = front_table_cloud(256)
    cfg = small_cfg()
    anchors = select_anchors(points, valid, cfg.num_points, torch.Generator().manual_seed(0))
    reg = GaussianRegressor(cfg, feature_channels=4, num_classes=3)
    with torch.no_grad():
        g = reg(torch.randn(1, 4, 10, 10, 10), anchors, SCENE_BOUNDS)
        K = torch.tensor(intrinsics(50.0, 64, 64), dtype=torch.float32)
        out = render_gaussians(g, viewmat[None, None], K[None, None], 64, 64)
    alpha = out["alpha"][0, 0, ..., 0]
    table = front_table_cloud(64)[1].reshape(64, 64)  # pixels that see the table
    assert all(torch.isfinite(v).all() for v in out.values())
    assert 0.5 < alpha[table].mean() < 0.95  # covered ...
    assert alpha.max() < 0.99  # ... but not saturated: gradients reach more than the front layer
    assert alpha[~table].mean() < 0.1
    torch.testing.assert_close(out["rgb"][0, 0], 0.5 * out["alpha"][0, 0].expand(-1, -1, 3))  # grey
    torch.testing.assert_close(out["logits"], torch.zeros_like(out["logits"]))


def test_regressor_gradients_reach_the_volume() -> None:
    points, valid, viewmat, _ = front_table_cloud(48)
    anchors = select_anchors(points, valid, 800, torch.Generator().manual_seed(0))
    K = torch.tensor(intrinsics(50.0, 32, 32), dtype=torch.float32)[None, None]
    reg = GaussianRegressor(small_cfg(), feature_channels=4, num_classes=2)
    vol = torch.randn(1, 4, 8, 8, 8, requires_grad=True)
    loss = render_gaussians(reg(vol, anchors, SCENE_BOUNDS), viewmat[None, None], K, 32, 32)["rgb"].sum()
    loss.backward()
    # Exactly at init only the (zero) output layer learns; it does, so training leaves the init.
    assert reg.net.lin_out.weight.grad.abs().sum() > 0
    perturb_(reg.net)
    vol.grad = None
    out = render_gaussians(reg(vol, anchors, SCENE_BOUNDS), viewmat[None, None], K, 32, 32)
    (out["rgb"].square().mean() + out["logits"].square().mean()).backward()
    assert vol.grad is not None and vol.grad.abs().sum() > 0


def test_regressor_rejects_bad_shapes() -> None:
    reg = GaussianRegressor(small_cfg(), 4, 2)
    with pytest.raises(ValueError, match="volume"):
        reg(torch.randn(1, 5, 4, 4, 4), torch.rand(1, 8, 3), (0, 0, 0, 1, 1, 1))
    with pytest.raises(ValueError, match="anchors"):
        reg(torch.randn(1, 4, 4, 4, 4), torch.rand(2, 8, 3), (0, 0, 0, 1, 1, 1))
    with pytest.raises(ValueError, match="init_opacity"):
        GaussianRegressor(small_cfg(init_opacity=1.0), 4, 2)


# ---------------------------------------------------------------- Gaussians, rendering


def random_gaussians(b: int, n: int, k: int | None, seed: int = 0) -> Gaussians:
    gen = torch.Generator().manual_seed(seed)
    return Gaussians(
        means=torch.rand(b, n, 3, generator=gen) * torch.tensor([0.6, 0.8, 0.2])
        + torch.tensor([-0.3, -0.4, 0.8]),
        quats=torch.randn(b, n, 4, generator=gen),
        scales=0.01 + 0.02 * torch.rand(b, n, 3, generator=gen),
        opacities=0.2 + 0.6 * torch.rand(b, n, generator=gen),
        colors=torch.rand(b, n, 3, generator=gen),
        logits=None if k is None else torch.randn(b, n, k, generator=gen),
        features=torch.randn(b, n, 2, generator=gen),
    )


def cams(b: int, v: int, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    eyes = [FRONT_EYE, np.array([0.2, -1.1, 1.3]), np.array([-0.6, 0.7, 1.6])][:v]
    vm = torch.stack(
        [invert_rigid(torch.from_numpy(look_at(e, np.array([0.0, 0.0, 0.82])))).float() for e in eyes]
    )
    K = torch.tensor(intrinsics(50.0, size, size), dtype=torch.float32).expand(v, 3, 3)
    return vm.expand(b, -1, -1, -1).contiguous(), K.expand(b, -1, -1, -1).contiguous()


def test_gaussians_checks_shapes_and_replaces() -> None:
    g = random_gaussians(2, 10, 3)
    assert g.batch_size == 2 and g.num_points == 10
    h = g.replace(means=g.means + 1)
    torch.testing.assert_close(h.means, g.means + 1)
    assert h.colors is g.colors and g.means is not h.means
    with pytest.raises(ValueError, match="scales"):
        g.replace(scales=g.scales[:, :5])
    with pytest.raises(ValueError, match="logits"):
        g.replace(logits=torch.zeros(2, 9, 3))
    with pytest.raises(ValueError, match="means"):
        g.replace(means=torch.zeros(2, 10, 2))


def test_render_gaussians_matches_per_sample_rasterize() -> None:
    g = random_gaussians(2, 300, 4)
    vm, K = cams(2, 2, 24)
    vm[1] = vm[1].flip(0)  # the two samples see different camera orders
    out = render_gaussians(g, vm, K, 24, 20, background=0.25)
    assert out["rgb"].shape == (2, 2, 20, 24, 3) and out["logits"].shape == (2, 2, 20, 24, 4)
    assert out["alpha"].shape == (2, 2, 20, 24, 1) and out["depth"].shape == (2, 2, 20, 24, 1)
    for b in range(2):
        rgb, depth, alpha = rasterize(
            g.means[b], g.quats[b], g.scales[b], g.opacities[b], g.colors[b], vm[b], K[b], 24, 20,
            backgrounds=torch.full((2, 3), 0.25),
        )  # fmt: skip
        torch.testing.assert_close(out["rgb"][b], rgb)
        torch.testing.assert_close(out["alpha"][b], alpha)
        torch.testing.assert_close(out["depth"][b], depth, atol=1e-4, rtol=1e-4)
        logits, _, _ = rasterize(
            g.means[b], g.quats[b], g.scales[b], g.opacities[b], g.logits[b], vm[b], K[b], 24, 20
        )
        torch.testing.assert_close(out["logits"][b], logits)  # composited over 0, not the background
    assert "logits" not in render_gaussians(g.replace(logits=None), vm, K, 24, 20)


def test_render_gaussians_logits_are_alpha_composited() -> None:
    g = random_gaussians(1, 200, 2)
    g = g.replace(logits=torch.tensor([3.0, -1.0]).expand(1, 200, 2))
    vm, K = cams(1, 1, 16)
    out = render_gaussians(g, vm, K, 16, 16)
    torch.testing.assert_close(out["logits"], out["alpha"] * torch.tensor([3.0, -1.0]))


def test_render_gaussians_rejects_bad_cameras() -> None:
    g = random_gaussians(2, 10, None)
    vm, K = cams(2, 2, 8)
    with pytest.raises(ValueError, match="viewmats"):
        render_gaussians(g, vm[:1], K[:1], 8, 8)
    with pytest.raises(ValueError, match="Ks"):
        render_gaussians(g, vm, K[:, :1], 8, 8)
    with pytest.raises(ValueError, match="viewmats"):
        render_gaussians(g, vm[0], K, 8, 8)


def test_anchor_colour_starts_each_gaussian_at_its_pixel_colour() -> None:
    import dataclasses

    points, valid, _, _ = front_table_cloud(32)
    cfg = dataclasses.replace(small_cfg(), anchor_colour=True)
    anchors = select_anchors(points, valid, 200, torch.Generator().manual_seed(0))
    colours = torch.rand(anchors.shape, generator=torch.Generator().manual_seed(1))
    colours[0, :3] = torch.tensor([0.0, 1.0, 0.5])  # the clamp keeps the inverse sigmoid finite
    reg = GaussianRegressor(cfg, feature_channels=4, num_classes=0)
    with torch.no_grad():
        g = reg(torch.randn(1, 4, 8, 8, 8), anchors, SCENE_BOUNDS, colours)
    torch.testing.assert_close(g.colors, colours.clamp(0.01, 0.99))
    with pytest.raises(ValueError, match="no anchor_colors"):
        reg(torch.randn(1, 4, 8, 8, 8), anchors, SCENE_BOUNDS)
    with pytest.raises(ValueError, match="anchor_colors must be"):
        reg(torch.randn(1, 4, 8, 8, 8), anchors, SCENE_BOUNDS, colours[:, :10])
