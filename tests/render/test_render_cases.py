"""Hand-checkable renders, empty input and bad input, for every backend that runs here."""

import math
import os
import subprocess
import sys

import pytest
import torch

from mgpp.render import ALPHA_MAX, ALPHA_MIN, EPS2D, RenderInputError, rasterize

BACKENDS = ["torch", "cpu"]
W = H = 33  # odd: the principal point (16.5, 16.5) is the centre of pixel (16, 16)
F = 40.0


def camera(width=W, height=H):
    return torch.eye(4)[None], torch.tensor([[[F, 0, width / 2], [0, F, height / 2], [0, 0, 1]]])


def gaussians(means, scales, opacities, colors):
    n = len(means)
    return dict(means=torch.tensor(means, dtype=torch.float32), quats=torch.tensor([[0.9, 0.2, -0.3, 0.1]] * n),
                scales=torch.tensor(scales, dtype=torch.float32), opacities=torch.tensor(opacities, dtype=torch.float32),
                colors=torch.tensor(colors, dtype=torch.float32))  # fmt: skip


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("eps2d", [EPS2D, 0.03])
def test_isotropic_gaussian_peak_and_falloff(backend, eps2d):
    z, s, op = 2.0, 0.02, 0.8
    g = gaussians([[0.0, 0.0, z]], [[s, s, s]], [op], [[1.0, 0.5]])
    bg = torch.tensor([[0.2, 0.0]])
    out, depth, alpha = rasterize(
        **g, viewmats=camera()[0], Ks=camera()[1], width=W, height=H, backgrounds=bg, backend=backend,
        **({} if eps2d == EPS2D else {"eps2d": eps2d}),  # the default is EPS2D
    )  # fmt: skip
    var2d = (F * s / z) ** 2 + eps2d  # EWA on the optical axis: J = f/z, plus the low-pass dilation
    assert alpha[0, 16, 16, 0].item() == pytest.approx(op, rel=1e-5)
    assert out[0, 16, 16, 0].item() == pytest.approx(op * 1.0 + (1 - op) * 0.2, rel=1e-5)
    assert depth[0, 16, 16, 0].item() == pytest.approx(z, rel=1e-5)
    for dx in (1, 2):
        expected = op * math.exp(-0.5 * dx * dx / var2d)
        expected = expected if expected >= ALPHA_MIN else 0.0  # below 1/255 a splat is skipped
        assert alpha[0, 16, 16 + dx, 0].item() == pytest.approx(expected, rel=1e-4)
        assert alpha[0, 16 - dx, 16, 0].item() == pytest.approx(expected, rel=1e-4)
    assert alpha[0, 0, 0, 0].item() == 0.0 and out[0, 0, 0, 0].item() == pytest.approx(0.2)


@pytest.mark.parametrize("backend", BACKENDS)
def test_two_gaussians_composite_front_to_back_in_either_input_order(backend):
    front = ([0.0, 0.0, 1.0], [0.05] * 3, 0.6, [1.0, 0.0, 0.0])
    back = ([0.0, 0.0, 3.0], [0.15] * 3, 0.5, [0.0, 1.0, 0.0])
    for order in ([front, back], [back, front]):
        g = gaussians(*[list(x) for x in zip(*order, strict=True)])
        out, depth, alpha = rasterize(
            **g, viewmats=camera()[0], Ks=camera()[1], width=W, height=H, backend=backend
        )
        px = out[0, 16, 16]
        assert px[0].item() == pytest.approx(0.6, rel=1e-5)  # front: alpha 0.6
        assert px[1].item() == pytest.approx(0.4 * 0.5, rel=1e-5)  # back: seen through the front
        assert alpha[0, 16, 16, 0].item() == pytest.approx(1 - 0.4 * 0.5, rel=1e-5)
        assert depth[0, 16, 16, 0].item() == pytest.approx((0.6 * 1.0 + 0.2 * 3.0) / 0.8, rel=1e-5)


@pytest.mark.parametrize("backend", BACKENDS)
def test_alpha_is_clamped_and_opaque_stacks_stop(backend):
    cam = dict(viewmats=camera()[0], Ks=camera()[1], width=W, height=H, backend=backend)
    means = [[0.0, 0.0, 1.0 + 0.1 * i] for i in range(5)]
    colors = [[2.0**i] for i in range(5)]  # which splats contributed can be read off the sum
    # Opacity 1 is clamped to 0.99; the second would leave T = 1e-4, which already counts as done.
    out, _, alpha = rasterize(**gaussians(means, [[0.05] * 3] * 5, [1.0] * 5, colors), **cam)
    assert alpha[0, 16, 16, 0].item() == pytest.approx(ALPHA_MAX, rel=1e-6)
    assert out[0, 16, 16, 0].item() == pytest.approx(ALPHA_MAX * 1.0, rel=1e-6)
    # At 0.95, T goes 0.05, 0.0025, 1.25e-4, then 6.25e-6 <= 1e-4: three splats, the rest are never seen.
    out, _, alpha = rasterize(**gaussians(means, [[0.05] * 3] * 5, [0.95] * 5, colors), **cam)
    assert alpha[0, 16, 16, 0].item() == pytest.approx(1 - 0.05**3, rel=1e-6)
    assert out[0, 16, 16, 0].item() == pytest.approx(0.95 * 1 + 0.0475 * 2 + 0.002375 * 4, rel=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_gaussians_behind_or_outside_contribute_nothing(backend):
    visible = ([0.0, 0.0, 2.0], [0.05, 0.02, 0.08], 0.7, [0.3, 0.9])  # anisotropic: quats get a gradient
    hidden = [([0.0, 0.0, -2.0], [0.5] * 3, 1.0, [5.0, 5.0]),  # behind the camera
              ([0.0, 0.0, 0.005], [0.001] * 3, 1.0, [5.0, 5.0]),  # in front, but nearer than near_plane
              ([50.0, 0.0, 2.0], [0.05] * 3, 1.0, [5.0, 5.0]),  # far outside the frustum
              ([0.0, -3.0, 2.0], [0.05] * 3, 1.0, [5.0, 5.0])]  # fmt: skip
    bg = torch.tensor([[0.1, 0.2]])
    only = gaussians(*[list(x) for x in zip(visible, strict=True)])
    both = gaussians(*[list(x) for x in zip(visible, *hidden, strict=True)])
    both = {k: v.clone().requires_grad_() for k, v in both.items()}
    ref = rasterize(
        **only, viewmats=camera()[0], Ks=camera()[1], width=W, height=H, backgrounds=bg, backend=backend
    )
    got = rasterize(
        **both, viewmats=camera()[0], Ks=camera()[1], width=W, height=H, backgrounds=bg, backend=backend
    )
    for a, b in zip(ref, got, strict=True):
        assert torch.equal(a, b)
    sum(t.sum() for t in got).backward()
    for k, v in both.items():
        assert torch.isfinite(v.grad).all(), k
        assert v.grad[1:].abs().max().item() == 0.0, k  # no gradient reaches the invisible ones
        assert v.grad[0].abs().max().item() > 0.0, k


@pytest.mark.parametrize("backend", ["auto", *BACKENDS])
def test_empty_scene_returns_background(backend):
    g = {k: v[:0] for k, v in gaussians([[0, 0, 1.0]], [[0.1] * 3], [0.5], [[1.0, 1.0, 1.0]]).items()}
    bg = torch.tensor([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]])
    viewmats, Ks = torch.eye(4)[None].repeat(2, 1, 1), camera()[1].repeat(2, 1, 1)
    out, depth, alpha = rasterize(
        **g, viewmats=viewmats, Ks=Ks, width=8, height=6, backgrounds=bg, backend=backend
    )
    assert out.shape == (2, 6, 8, 3) and depth.shape == (2, 6, 8, 1) and alpha.shape == (2, 6, 8, 1)
    assert torch.equal(out, bg[:, None, None, :].expand(2, 6, 8, 3))
    assert depth.abs().max() == 0 and alpha.abs().max() == 0
    # All Gaussians culled (behind the camera) is the same picture.
    g = gaussians([[0, 0, -1.0]], [[0.1] * 3], [0.5], [[1.0, 1.0, 1.0]])
    out, _, alpha = rasterize(
        **g, viewmats=viewmats, Ks=Ks, width=8, height=6, backgrounds=bg, backend=backend
    )
    assert torch.equal(out, bg[:, None, None, :].expand(2, 6, 8, 3)) and alpha.abs().max() == 0


def _good():
    return gaussians([[0, 0, 1.0], [0.1, 0, 1.0]], [[0.1] * 3] * 2, [0.5, 0.5], [[1.0], [0.0]])


@pytest.mark.parametrize(
    "field, value, message",
    [
        (
            "means",
            torch.tensor([[0, 0, 1.0], [float("nan"), 0, 1.0]]),
            "means has 1 NaN/inf value(s), first in row 1",
        ),
        ("colors", torch.tensor([[1.0], [float("inf")]]), "colors has 1 NaN/inf"),
        ("scales", torch.tensor([[0.1] * 3, [0.1, -0.1, 0.1]]), "scales must be > 0"),
        ("opacities", torch.tensor([0.5, 1.5]), "opacities must lie in [0, 1]"),
        ("quats", torch.zeros(2, 4), "quats must be non-zero"),
        ("means", torch.zeros(2, 2), "means must be [*, 3], got [2, 2]"),
        ("colors", torch.zeros(3, 1), "colors must be [2, *], got [3, 1]"),
    ],
)
def test_bad_input_raises_one_clear_line(field, value, message):
    g = _good() | {field: value}
    with pytest.raises(RenderInputError) as err:
        rasterize(**g, viewmats=camera()[0], Ks=camera()[1], width=W, height=H)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_bad_camera_and_backend_arguments():
    g = _good()
    with pytest.raises(RenderInputError, match=r"Ks must be \[1, 3, 3\]"):
        rasterize(**g, viewmats=camera()[0], Ks=torch.eye(3)[None].repeat(2, 1, 1), width=W, height=H)
    with pytest.raises(RenderInputError, match="viewmats has 1 NaN"):
        vm = camera()[0].clone()
        vm[0, 0, 3] = float("nan")
        rasterize(**g, viewmats=vm, Ks=camera()[1], width=W, height=H)
    with pytest.raises(RenderInputError, match="unknown backend 'cuda'"):
        rasterize(**g, viewmats=camera()[0], Ks=camera()[1], width=W, height=H, backend="cuda")
    with pytest.raises(RenderInputError, match="backgrounds must be"):
        rasterize(**g, viewmats=camera()[0], Ks=camera()[1], width=W, height=H, backgrounds=torch.zeros(1, 3))
    with pytest.raises(RenderInputError, match="width and height"):
        rasterize(**g, viewmats=camera()[0], Ks=camera()[1], width=0, height=H)
    for eps2d in (0.0, -0.1, float("nan")):
        with pytest.raises(RenderInputError, match="eps2d must be a finite number > 0"):
            rasterize(**g, viewmats=camera()[0], Ks=camera()[1], width=W, height=H, eps2d=eps2d)
    if not torch.cuda.is_available():
        with pytest.raises(RenderInputError, match="'gsplat' needs CUDA"):
            rasterize(**g, viewmats=camera()[0], Ks=camera()[1], width=W, height=H, backend="gsplat")


FALLBACK = """
import warnings, torch
from mgpp.render import rasterize, resolve_backend
g = dict(means=torch.tensor([[0.0, 0.0, 2.0]]), quats=torch.tensor([[1.0, 0, 0, 0]]),
         scales=torch.full((1, 3), 0.05), opacities=torch.tensor([0.8]), colors=torch.tensor([[1.0, 0.5]]))
cam = dict(viewmats=torch.eye(4)[None], Ks=torch.tensor([[[40.0, 0, 16.5], [0, 40.0, 16.5], [0, 0, 1]]]), width=33, height=33)
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    auto = rasterize(**g, **cam)
    again = rasterize(**g, **cam)
ref = rasterize(**g, **cam, backend="torch")
assert resolve_backend("auto", torch.device("cpu")) == "torch"
assert all(torch.equal(a, b) for a, b in zip(auto, ref)) and all(torch.equal(a, b) for a, b in zip(again, ref))
msgs = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
assert len(msgs) == 1, msgs
print(msgs[0])
try:
    rasterize(**g, **cam, backend="cpu")
    print("EXPLICIT-CPU-DID-NOT-RAISE")
except RuntimeError as exc:
    print("explicit:", exc)
"""


def test_missing_compiler_falls_back_to_torch_with_one_warning(tmp_path):
    env = os.environ | {"CXX": str(tmp_path / "no-such-compiler"), "MGPP_CACHE_DIR": str(tmp_path / "cache")}
    env.pop("MGPP_RENDER_NO_CPP", None)
    res = subprocess.run(
        [sys.executable, "-c", FALLBACK], env=env, capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stderr[-2000:]
    warning, explicit = res.stdout.strip().splitlines()[-2:]
    assert "cannot build the C++ CPU rasterizer" in warning and "falling back" in warning
    assert explicit.startswith("explicit: mgpp.render: cannot build")


def test_cuda_without_gsplat_falls_back_to_torch_with_one_warning(monkeypatch):
    import importlib
    import warnings

    from mgpp.render import gsplat_backend, resolve_backend

    rasterize_module = importlib.import_module("mgpp.render.rasterize")  # the package exports the function

    monkeypatch.setattr(gsplat_backend, "available", lambda: False)
    monkeypatch.setattr(rasterize_module, "_warned_no_gsplat", False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        picked = [resolve_backend("auto", torch.device("cuda")) for _ in range(3)]
    assert picked == ["torch"] * 3
    msgs = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert len(msgs) == 1 and "gsplat is not installed" in msgs[0], msgs
