"""mgpp's conventions against gsplat's: its pure-PyTorch projection on CPU, its CUDA rasterizer when present."""

import pytest
import torch

from mgpp.render import project, rasterize
from mgpp.render.projection import covariances

gsplat_torch = pytest.importorskip("gsplat.cuda._torch_impl", reason="gsplat (dev extra) is not installed")


@pytest.mark.parametrize("eps2d", [0.3, 0.03])
def test_projection_matches_gsplat_reference(tabletop, eps2d):
    g, viewmats, Ks = tabletop(4000, 96, 80, n_cams=3)
    g["opacities"] = torch.ones_like(g["opacities"])  # gsplat's torch reference ignores opacity in its radii
    ours = project(g["means"], g["quats"], g["scales"], g["opacities"], viewmats, Ks, 96, 80, eps2d=eps2d)
    radii, means2d, depths, conics, _ = gsplat_torch._fully_fused_projection(
        g["means"], covariances(g["quats"], g["scales"]), viewmats, Ks, 96, 80, eps2d=eps2d, near_plane=0.01
    )
    both = (ours.radii > 0).all(-1) & (radii > 0).all(-1)
    assert both.float().mean() > 0.5
    torch.testing.assert_close(ours.means2d[both], means2d[both], rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(ours.conics[both], conics[both], rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(ours.depths, depths)
    # Footprints: ours use the opacity-aware extent sqrt(2 ln 255) ~ 3.329 sigma, gsplat's reference 3.33.
    assert ((radii[both] - ours.radii[both]).abs() <= 1).all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="gsplat's rasterizer needs CUDA")
@pytest.mark.parametrize("eps2d", [0.3, 0.03])
def test_gsplat_backend_matches_torch_backend_on_cuda(tabletop, eps2d):
    g, viewmats, Ks = tabletop(8000, 128, 96)
    g["opacities"] = g["opacities"].clamp(max=0.95)  # away from the 0.99 (mgpp) vs 0.999 (gsplat) clamp
    cuda = {k: v.cuda() for k, v in g.items()}
    cam = dict(viewmats=viewmats.cuda(), Ks=Ks.cuda(), width=128, height=96, eps2d=eps2d)
    a = rasterize(**cuda, **cam, backend="gsplat")
    b = rasterize(**cuda, **cam, backend="torch")
    for x, y in zip(a, b, strict=True):
        assert ((x - y).norm() / y.norm()).item() < 1e-3
