"""Dense 3D UNet encoder: output size equals input size (odd sizes too), gradients, bad input."""

from __future__ import annotations

import pytest
import torch

from mgpp.models.encoder import EncoderConfig, VoxelEncoder3D

THIN = EncoderConfig(stage_channels=(2, 2, 2, 2), out_channels=3, norm_groups=2)  # shape-only tests: fast


@pytest.mark.parametrize("size", [13, 25, 32, 40, 48, 50, 100])
def test_output_size_equals_input_size(size: int) -> None:
    torch.manual_seed(0)
    enc = VoxelEncoder3D(THIN)
    with torch.no_grad():
        out = enc(torch.randn(1, 10, size, size, size))
    assert out.shape == (1, 3, size, size, size)
    assert torch.isfinite(out).all()


def test_default_config_non_cubic_and_gradient() -> None:
    torch.manual_seed(0)
    enc = VoxelEncoder3D()  # upstream widths: 10 -> (8, 16, 32, 64) -> 128
    assert [m.out_channels for m in (enc.stem[0], *(s[0][0] for s in enc.down))] == [8, 16, 32, 64]
    x = torch.randn(2, 10, 13, 20, 7, requires_grad=True)
    out = enc(x)
    assert out.shape == (2, 128, 13, 20, 7)
    out.square().mean().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    for name, p in enc.named_parameters():  # every layer, deepest stage included, is on the path
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_skip_sums_carry_local_detail() -> None:
    """A single occupied voxel moves the output most at (and around) that voxel: the full-res skip works."""
    torch.manual_seed(0)
    enc = VoxelEncoder3D(EncoderConfig(norm_groups=0)).eval()
    base = torch.zeros(1, 10, 25, 25, 25)
    poked = base.clone()
    poked[0, :, 3, 17, 9] = 1.0
    with torch.no_grad():
        diff = (enc(poked) - enc(base)).abs().sum(1)[0]  # [25, 25, 25]
    idx = torch.stack(torch.unravel_index(diff.flatten().argmax(), diff.shape)).tolist()
    assert max(abs(a - b) for a, b in zip(idx, [3, 17, 9], strict=True)) <= 1


def test_no_norm_variant_and_batch_independence() -> None:
    torch.manual_seed(0)
    enc = VoxelEncoder3D(EncoderConfig(norm_groups=0, blocks_per_stage=0)).eval()
    x = torch.randn(2, 10, 9, 9, 9)
    with torch.no_grad():
        both = enc(x)
        first = enc(x[:1])
    torch.testing.assert_close(both[:1], first, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("shape", [(1, 9, 8, 8, 8), (10, 8, 8, 8), (1, 10, 8, 8)])
def test_bad_input_names_argument(shape: tuple[int, ...]) -> None:
    enc = VoxelEncoder3D(THIN)
    with pytest.raises(ValueError, match=r"^voxels: expected \[B, 10, X, Y, Z\], got"):
        enc(torch.zeros(shape))


def test_bad_stage_channels() -> None:
    with pytest.raises(ValueError, match="stage_channels"):
        VoxelEncoder3D(EncoderConfig(stage_channels=()))
