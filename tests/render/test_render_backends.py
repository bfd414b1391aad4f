"""The C++ backend against the pure-PyTorch reference: images and every gradient, plus gradcheck."""

import pytest
import torch

from mgpp.render import EPS2D, rasterize

INPUTS = ("means", "quats", "scales", "opacities", "colors")


def render_with_grads(g, viewmats, Ks, width, height, backend, dtype=torch.float32, seed=1, eps2d=EPS2D):
    params = {k: g[k].to(dtype).clone().requires_grad_() for k in INPUTS}
    bg = torch.rand(len(viewmats), g["colors"].shape[1], generator=torch.Generator().manual_seed(seed)).to(
        dtype
    )
    out, depth, alpha = rasterize(**params, viewmats=viewmats.to(dtype), Ks=Ks.to(dtype), width=width,
                                  height=height, backgrounds=bg, backend=backend, eps2d=eps2d)  # fmt: skip
    # Arbitrary but fixed weights so every output pixel and channel matters to the loss.
    gen = torch.Generator().manual_seed(seed + 1)
    w_out, w_depth, w_alpha = (torch.randn(t.shape, generator=gen).to(dtype) for t in (out, depth, alpha))
    ((out * w_out).sum() + (depth * w_depth).sum() + (alpha * w_alpha).sum()).backward()
    return {"colors_out": out, "depth": depth, "alpha": alpha} | {
        f"grad_{k}": p.grad for k, p in params.items()
    }


def rel_err(a, b):
    return ((a - b).norm() / b.norm().clamp(min=1e-12)).item()


@pytest.mark.parametrize(
    "n, width, height, eps2d", [(4096, 80, 64, EPS2D), (16384, 128, 128, EPS2D), (4096, 80, 64, 0.03)]
)
def test_cpu_matches_torch_reference(tabletop, n, width, height, eps2d):
    g, viewmats, Ks = tabletop(n, width, height)
    ref = render_with_grads(g, viewmats, Ks, width, height, "torch", eps2d=eps2d)
    cpu = render_with_grads(g, viewmats, Ks, width, height, "cpu", eps2d=eps2d)
    assert ref["alpha"].mean() > (0.3 if eps2d == EPS2D else 0.15)  # the scene really covers the image
    for key, value in ref.items():
        assert value.norm() > 0, key
        assert rel_err(cpu[key], value) < 1e-4, (key, rel_err(cpu[key], value))
    if eps2d != EPS2D:  # agreement alone would pass if both ignored eps2d: it changes the image (and each
        # backend's falloff is checked against the analytic one: test_render_cases.py, isotropic Gaussian)
        changed = rel_err(render_with_grads(g, viewmats, Ks, width, height, "cpu")["alpha"], cpu["alpha"])
        assert changed > 0.05, changed  # (0.50 here)


def test_cpu_backward_is_deterministic(tabletop):
    g, viewmats, Ks = tabletop(3000, 64, 48)
    a = render_with_grads(g, viewmats, Ks, 64, 48, "cpu")
    b = render_with_grads(g, viewmats, Ks, 64, 48, "cpu")
    for key in a:
        assert torch.equal(a[key], b[key]), key


@pytest.mark.parametrize("backend", ["torch", "cpu"])
@pytest.mark.parametrize("eps2d", [EPS2D, 0.03])
def test_gradcheck_float64(backend, eps2d):
    torch.manual_seed(0)
    n = 5
    # The last one sits outside the frustum (x/z = 0.81 > 0.6, the clamped-Jacobian branch) but is wide
    # enough to reach into the image.
    means = torch.tensor([[0.0, 0.0, 2.0], [0.15, -0.1, 2.4], [-0.2, 0.1, 1.8], [0.05, 0.2, 2.2], [1.7, 0.1, 2.1]],
                         dtype=torch.float64)  # fmt: skip
    quats = torch.randn(n, 4, dtype=torch.float64)
    scales = torch.rand(n, 3, dtype=torch.float64) * 0.08 + 0.06
    scales[4] = torch.tensor([0.5, 0.3, 0.4], dtype=torch.float64)
    opacities = torch.tensor([0.5, 0.7, 0.4, 0.6, 0.8], dtype=torch.float64)
    colors = torch.rand(n, 2, dtype=torch.float64)
    viewmats = torch.eye(4, dtype=torch.float64)[None]
    Ks = torch.tensor([[[14.0, 0, 6.5], [0, 14.0, 5.0], [0, 0, 1]]], dtype=torch.float64)
    bg = torch.tensor([[0.2, 0.7]], dtype=torch.float64)

    def fn(m, q, s, o, c):
        out, depth, alpha = rasterize(m, q, s, o, c, viewmats, Ks, 13, 10, backgrounds=bg, backend=backend,
                                      eps2d=eps2d)  # fmt: skip
        return out, depth, alpha

    inputs = tuple(t.requires_grad_() for t in (means, quats, scales, opacities, colors))
    with torch.no_grad():  # the out-of-frustum one really shows up
        assert fn(*inputs)[2][0, :, -1].max() > 0.05
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("backend", ["cpu", "torch"])
def test_bf16_autocast_renders_in_fp32(tabletop, backend):
    """Under a bf16 autocast (`mgpp train --precision bf16`: the forward autocast, backward outside it)
    splatting still computes in fp32: fp32 inputs give fp32's images and gradients to the bit, and a bf16
    input (as a bf16 layer gives) is rendered in fp32 and gets its gradient in bf16."""
    g, viewmats, Ks = tabletop(2048, 64, 48)
    runs = {}
    for cast, colors_dtype in ((False, torch.float32), (True, torch.float32), (True, torch.bfloat16)):
        params = {k: g[k].clone().requires_grad_() for k in INPUTS}
        params["colors"] = g["colors"].detach().to(colors_dtype).clone().requires_grad_()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cast):
            out, depth, alpha = rasterize(**params, viewmats=viewmats, Ks=Ks, width=64, height=48,
                                          backend=backend)  # fmt: skip
        gen = torch.Generator().manual_seed(3)
        weights = [torch.randn(t.shape, generator=gen) for t in (out, depth, alpha)]
        sum((t * w).sum() for t, w in zip((out, depth, alpha), weights, strict=True)).backward()
        outputs = {"out": out, "depth": depth, "alpha": alpha} | {
            f"grad_{k}": p.grad for k, p in params.items()
        }
        runs[cast, colors_dtype] = outputs
    plain, cast, bf16 = runs.values()
    for key, value in plain.items():
        assert value.abs().sum() > 0, key
        assert torch.equal(cast[key], value), key
        assert bf16[key].dtype == (torch.bfloat16 if key == "grad_colors" else torch.float32), key
        assert rel_err(bf16[key].float(), value) < 0.02, key  # the colours' bf16 rounding alone
