"""Task-oriented Gaussian regressor g: Gaussians anchored at input points, read from the feature volume.

Each Gaussian sits at a 3D point of the supervision-free input (the front camera's point cloud inside
the scene bounds), reads the encoder's feature volume v there by trilinear sampling, adds a positional
encoding of the point and maps both through a ResNet-FC to its parameters: position offset, opacity,
scale, rotation, colour and instance logits (paper: task-oriented Gaussian Splatting; sizes from
ManiGaussian). `render_gaussians` splats a batch of Gaussian sets with mgpp.render.rasterize.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mgpp.geometry.voxel import Bounds, split_bounds
from mgpp.models._checks import shape_error
from mgpp.render.projection import EPS2D
from mgpp.render.rasterize import rasterize

# Fixed head layout: [3 offset | 1 opacity | 3 scale | 4 quat wxyz | 3 colour | K logits]
_OFFSET, _OPACITY, _SCALE, _QUAT, _COLOUR = slice(0, 3), slice(3, 4), slice(4, 7), slice(7, 11), slice(11, 14)
HEAD_FIXED = 14


def bounds_lo_hi(bounds: Bounds | Tensor, like: Tensor) -> tuple[Tensor, Tensor]:
    """`split_bounds` on the device and dtype of `like`."""
    return split_bounds(bounds, like.device, like.dtype)


def normalize_points(points: Tensor, bounds: Bounds | Tensor) -> Tensor:  # [..., 3] -> [..., 3]
    """World points mapped affinely so that the bounds become [-1, 1] per axis (outside points exceed it)."""
    lo, hi = bounds_lo_hi(bounds, points)
    return (points - lo) * (2.0 / (hi - lo)) - 1.0


@dataclass
class Gaussians:
    """A batch of B Gaussian sets of N Gaussians each (all tensors share B and N).

    `features` is what the deformation networks read per point: here the feature volume sampled at the
    Gaussian's anchor (see GaussianRegressor); it travels unchanged through the world model.
    """

    means: Tensor  # [B, N, 3] world frame, metres
    quats: Tensor  # [B, N, 4] wxyz, unit
    scales: Tensor  # [B, N, 3] linear standard deviations, > 0
    opacities: Tensor  # [B, N] in (0, 1)
    colors: Tensor  # [B, N, 3] in [0, 1]
    logits: Tensor | None  # [B, N, K] instance logits, or None (no instance head)
    features: Tensor  # [B, N, F] per-point feature for the deformation networks

    def __post_init__(self) -> None:
        if self.means.dim() != 3 or self.means.shape[-1] != 3:
            raise shape_error("Gaussians", "means", "[B, N, 3]", self.means)
        b, n = self.means.shape[:2]
        want = {"quats": (b, n, 4), "scales": (b, n, 3), "opacities": (b, n), "colors": (b, n, 3)}
        for name, shape in want.items():
            t = getattr(self, name)
            if tuple(t.shape) != shape:
                raise shape_error("Gaussians", name, str(list(shape)), t)
        for name in ("logits", "features"):
            t = getattr(self, name)
            if t is not None and (t.dim() != 3 or tuple(t.shape[:2]) != (b, n)):
                raise shape_error("Gaussians", name, f"[{b}, {n}, *]", t)
        if self.features is None:
            raise ValueError("Gaussians: features must be a [B, N, F] tensor, got None")

    def select(self, b: int) -> Gaussians:
        """Batch row ``b`` as a batch of one."""
        return Gaussians(
            **{f.name: (None if (t := getattr(self, f.name)) is None else t[b : b + 1]) for f in fields(self)}
        )

    @property
    def batch_size(self) -> int:
        return self.means.shape[0]

    @property
    def num_points(self) -> int:
        return self.means.shape[1]

    def replace(self, **kw: Tensor | None) -> Gaussians:
        """A copy with the given fields replaced (shapes re-checked)."""
        return dataclasses.replace(self, **kw)


def sample_volume(
    volume: Tensor,  # [B, C, S, S, S] indexed [b, c, x, y, z]
    points: Tensor,  # [B, N, 3] world frame
    bounds: Bounds | Tensor,  # (xmin, ymin, zmin, xmax, ymax, zmax) the volume covers
) -> Tensor:  # [B, N, C]
    """Trilinear interpolation of the volume at world points; differentiable in volume and points.

    Voxel i's value sits at its centre lo + (i + 0.5) * (hi - lo) / S (mgpp.geometry.voxel), which is
    grid_sample's align_corners=False convention. Points beyond the outermost centres take the border
    value (padding "border"): an anchor on the bounds reads its own voxel, not a blend with zeros.
    """
    if volume.dim() != 5:
        raise shape_error("sample_volume", "volume", "[B, C, X, Y, Z]", volume)
    if points.dim() != 3 or points.shape[-1] != 3 or points.shape[0] != volume.shape[0]:
        raise shape_error("sample_volume", "points", f"[{volume.shape[0]}, N, 3]", points)
    # At the volume's precision: under `--precision bf16` the sampling positions round to ~0.1 voxel, which
    # moves only where features are read; the points themselves (Gaussian means) keep theirs.
    g = normalize_points(points.to(volume.dtype), bounds)
    # grid_sample's last grid dim is (x, y, z) = (W, H, D), i.e. the volume's LAST three dims reversed:
    # our [x, y, z] layout needs the coordinates as (z, y, x).
    grid = g.flip(-1)[:, :, None, None, :]  # [B, N, 1, 1, 3]
    out = F.grid_sample(volume, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out[:, :, :, 0, 0].transpose(1, 2)  # [B, C, N] -> [B, N, C]


def positional_encoding(
    x: Tensor,  # [..., 3] already normalized to [-1, 1] by the scene bounds (normalize_points)
    num_freqs: int,
) -> Tensor:  # [..., 3 + 6 * num_freqs]
    """NeRF encoding [x, sin(2^k pi x), cos(2^k pi x)] for k = 0..num_freqs-1 (sines, then cosines).

    Inputs in [-1, 1] make the lowest frequency span the scene exactly once.
    """
    if x.shape[-1] != 3:
        raise shape_error("positional_encoding", "x", "[..., 3]", x)
    if num_freqs < 0:
        raise ValueError(f"positional_encoding: num_freqs must be >= 0, got {num_freqs}")
    if num_freqs == 0:
        return x
    freqs = math.pi * 2.0 ** torch.arange(num_freqs, dtype=x.dtype, device=x.device)  # [F]
    arg = (x[..., None, :] * freqs[:, None]).flatten(-2)  # [..., F * 3]
    return torch.cat([x, torch.sin(arg), torch.cos(arg)], dim=-1)


class ResnetFC(nn.Module):
    """Fully connected ResNet (pixelNeRF style): linear in, `blocks` residual blocks, ReLU, linear out.

    Each block is x + fc2(relu(fc1(relu(x)))) with fc2 zero-initialized, so every block starts as the
    identity and the net as a 2-layer MLP: deep stacks train from step one without exploding.
    """

    def __init__(self, in_dim: int, hidden: int, out_dim: int, blocks: int) -> None:
        super().__init__()
        if min(in_dim, hidden, out_dim) < 1 or blocks < 0:
            raise ValueError(
                f"ResnetFC: need in_dim, hidden, out_dim >= 1 and blocks >= 0, got "
                f"{in_dim}, {hidden}, {out_dim}, {blocks}"
            )
        self.in_dim, self.hidden, self.out_dim = in_dim, hidden, out_dim
        self.lin_in = nn.Linear(in_dim, hidden)
        self.fc1 = nn.ModuleList(nn.Linear(hidden, hidden) for _ in range(blocks))
        self.fc2 = nn.ModuleList(nn.Linear(hidden, hidden) for _ in range(blocks))
        for fc in self.fc2:
            nn.init.zeros_(fc.weight)
            nn.init.zeros_(fc.bias)
        self.lin_out = nn.Linear(hidden, out_dim)

    def forward(self, x: Tensor) -> Tensor:  # [..., in_dim] -> [..., out_dim]
        if x.shape[-1] != self.in_dim:
            raise shape_error("ResnetFC", "x", f"[..., {self.in_dim}]", x)
        h = self.lin_in(x)
        for fc1, fc2 in zip(self.fc1, self.fc2, strict=True):
            h = h + fc2(F.relu(fc1(F.relu(h))))
        return self.lin_out(F.relu(h))


def select_anchors(
    points: Tensor,  # [B, P, 3] candidate points (e.g. the front camera's back-projected pixels)
    valid: Tensor,  # [B, P] bool: usable points (finite, inside the bounds, not padding)
    count: int,
    generator: torch.Generator | None = None,  # a CPU generator; None uses the global RNG
) -> Tensor:  # [B, count, 3]
    """`count` random valid points per batch row (`select_anchor_index` picks them)."""
    index = select_anchor_index(points, valid, count, generator)
    return points.gather(1, index.to(points.device)[..., None].expand(-1, -1, 3))


def select_anchor_index(
    points: Tensor,  # [B, P, 3]
    valid: Tensor,  # [B, P] bool
    count: int,
    generator: torch.Generator | None = None,
) -> Tensor:  # [B, count] int64 positions in P (CPU)
    """Positions of `count` random valid points per batch row.

    Without replacement when a row has at least `count` valid points; otherwise every valid point once
    and the remainder drawn with replacement (so no valid point is left out).
    """
    if points.dim() != 3 or points.shape[-1] != 3:
        raise shape_error("select_anchors", "points", "[B, P, 3]", points)
    if tuple(valid.shape) != tuple(points.shape[:2]):
        raise shape_error("select_anchors", "valid", str(list(points.shape[:2])), valid)
    if int(count) != count or count < 1:
        raise ValueError(f"select_anchors: count must be a positive int, got {count!r}")
    valid = valid.to(torch.bool).cpu()
    rows = []
    for b in range(points.shape[0]):  # a loop over batch rows, not points
        idx = valid[b].nonzero().squeeze(1)
        n = len(idx)
        if n == 0:
            raise ValueError(f"select_anchors: batch row {b} has no valid point")
        if n >= count:
            pick = idx[torch.randperm(n, generator=generator)[:count]]
        else:
            extra = torch.randint(n, (count - n,), generator=generator)
            pick = torch.cat([idx, idx[extra]])
        rows.append(pick)
    return torch.stack(rows)


ANCHOR_COLOUR_EPS = 0.01  # pixel colours are clamped into [eps, 1 - eps] before the inverse sigmoid


@dataclass
class GaussianConfig:
    """Gaussian regressor settings (defaults: ManiGaussian / ManiGaussian++ sizes)."""

    hidden: int = 512  # ResNet-FC width (upstream 512)
    blocks: int = 5  # ResNet-FC residual blocks (upstream 5)
    pe_freqs: int = 6  # positional-encoding frequencies of the anchor (upstream 6)
    max_scale: float = 0.05  # metres; scales are clamped to at most this (upstream 0.05)
    min_scale: float = 1e-4  # metres; floor so exp() never underflows to the rasterizer-invalid 0
    max_offset: float = 0.04  # metres; |offset| <= this per axis (tanh): ~2 voxels at 50^3, ~4 at 100^3
    init_scale: float = 0.01  # metres; initial std, about half a voxel of the cpu preset (50^3)
    init_opacity: float = (
        0.05  # 16k Gaussians on the front view: table alpha ~0.75, max ~0.93 (no saturation)
    )
    num_points: int = 16384  # Gaussians (anchors) per sample: 128^2 front-camera pixels, as ManiGaussian
    anchor_colour: bool = False  # colour = sigmoid(logit(the anchor pixel's own colour) + predicted residual)


class GaussianRegressor(nn.Module):
    """g(v): Gaussians at the anchors from the feature volume (paper: task-oriented Gaussian regressor).

    Per anchor p: input = [sample_volume(v, p), positional_encoding(normalize(p))] -> ResnetFC ->
    [3 offset | 1 opacity | 3 scale | 4 quat | 3 colour | K logits], decoded as
    mean = p + max_offset * tanh(offset); opacity = sigmoid; scale = clamp(exp, min_scale, max_scale);
    quat = normalize; colour = sigmoid; logits raw.
    The offset is bounded because the Gaussian's feature is read at its anchor, a real surface point:
    a Gaussian far from its anchor would be described by a feature of another place (and could leave
    the bounds or the view, where it gets no gradient). A few voxels let it refine the depth noise.

    Init (upstream intended one but never applied it): the output layer's weights are zero and its
    biases give every Gaussian zero offset, scale init_scale (0.01 m), opacity init_opacity (0.05),
    identity rotation (1, 0, 0, 0), grey colour (0.5) and uniform logits (0). Measured with 16k anchors
    from the front camera (table only, scene bounds) rendered from that camera: the table's alpha is
    ~0.75 on average and <= ~0.93 (0.1 would give ~0.94 / 0.99), so the surface is covered without
    saturating and the loss reaches more than the front-most Gaussian of each pixel. The ResNet blocks start
    as identities (ResnetFC), so the first steps train the output layer on varied hidden features.

    `features` of the result = the sampled volume feature at the anchor (the paper's v conditioning
    the deformation nets), not the ResNet hidden: it is smaller (C channels) and it keeps a direct,
    short gradient path from the world-model losses to the encoder the policy uses.
    """

    def __init__(self, cfg: GaussianConfig, feature_channels: int, num_classes: int) -> None:
        super().__init__()
        if feature_channels < 1 or num_classes < 0:
            raise ValueError(
                f"GaussianRegressor: need feature_channels >= 1, num_classes >= 0, got "
                f"{feature_channels}, {num_classes}"
            )
        if not (0 < cfg.min_scale <= cfg.init_scale <= cfg.max_scale) or not 0 < cfg.init_opacity < 1:
            raise ValueError(
                "GaussianRegressor: need 0 < min_scale <= init_scale <= max_scale and 0 < init_opacity < 1"
            )
        self.cfg = cfg
        self.feature_channels, self.num_classes = feature_channels, num_classes
        in_dim = feature_channels + 3 + 6 * cfg.pe_freqs
        self.net = ResnetFC(in_dim, cfg.hidden, HEAD_FIXED + num_classes, cfg.blocks)
        with torch.no_grad():
            out = self.net.lin_out
            out.weight.zero_()
            out.bias.zero_()
            out.bias[_OPACITY] = math.log(cfg.init_opacity / (1 - cfg.init_opacity))  # inverse sigmoid
            out.bias[_SCALE] = math.log(cfg.init_scale)
            out.bias[_QUAT.start] = 1.0  # wxyz identity

    def forward(
        self,
        volume: Tensor,  # [B, C, S, S, S] feature volume indexed [b, c, x, y, z]
        anchors: Tensor,  # [B, N, 3] world points inside the bounds
        bounds: Bounds | Tensor,
        anchor_colors: Tensor
        | None = None,  # [B, N, 3] in [0, 1]: the anchors' pixel colours (anchor_colour)
    ) -> Gaussians:
        if volume.dim() != 5 or volume.shape[1] != self.feature_channels:
            raise shape_error("GaussianRegressor", "volume", f"[B, {self.feature_channels}, X, Y, Z]", volume)
        if anchors.dim() != 3 or anchors.shape[-1] != 3 or anchors.shape[0] != volume.shape[0]:
            raise shape_error("GaussianRegressor", "anchors", f"[{volume.shape[0]}, N, 3]", anchors)
        cfg = self.cfg
        anchors = anchors.to(torch.promote_types(anchors.dtype, volume.dtype))  # geometry never below fp32
        feat = sample_volume(volume, anchors, bounds)  # [B, N, C]
        pe = positional_encoding(normalize_points(anchors, bounds), cfg.pe_freqs)
        out = self.net(torch.cat([feat, pe], dim=-1))  # [B, N, 14 + K]
        colour = out[..., _COLOUR]
        if cfg.anchor_colour:
            if anchor_colors is None:
                raise ValueError("GaussianRegressor: anchor_colour is on but no anchor_colors were given")
            if tuple(anchor_colors.shape) != tuple(anchors.shape):
                raise shape_error(
                    "GaussianRegressor", "anchor_colors", str(list(anchors.shape)), anchor_colors
                )
            c = anchor_colors.to(colour.dtype).clamp(ANCHOR_COLOUR_EPS, 1 - ANCHOR_COLOUR_EPS)
            colour = colour + torch.log(c / (1 - c))  # the zero-initialized head starts at the pixel colour
        quat = out[..., _QUAT]
        return Gaussians(
            means=anchors + cfg.max_offset * torch.tanh(out[..., _OFFSET]),
            quats=quat / quat.norm(dim=-1, keepdim=True).clamp(min=1e-8),
            scales=torch.exp(out[..., _SCALE]).clamp(cfg.min_scale, cfg.max_scale),
            opacities=torch.sigmoid(out[..., _OPACITY.start]),
            colors=torch.sigmoid(colour),
            logits=out[..., HEAD_FIXED:] if self.num_classes else None,
            features=feat,
        )


def render_gaussians(
    g: Gaussians,
    viewmats: Tensor,  # [B, V, 4, 4] world-to-camera, OpenCV axes
    Ks: Tensor,  # [B, V, 3, 3] pinhole intrinsics
    width: int,
    height: int,
    background: float = 0.0,  # RGB behind everything
    background_logits: Tensor | None = None,  # [K] logits behind everything (None: 0, i.e. uniform)
    backend: str = "auto",
    eps2d: float = EPS2D,  # px^2 low-pass added to each splat's 2D covariance (rasterize)
) -> dict[str, Tensor]:
    """Render each of the B Gaussian sets into its V cameras; differentiable.

    Colour and instance logits are splatted in one rasterize call per sample (channels concatenated),
    so they share the same blending weights. The logits are alpha-composited logits,
    sum_i w_i l_i (paper eq. instance rendering); a softmax cross-entropy reads them as they are.
    Returns "rgb" [B, V, H, W, 3], "alpha" [B, V, H, W, 1], "depth" [B, V, H, W, 1] and, when g has
    logits, "logits" [B, V, H, W, K].
    """
    b = g.batch_size
    if viewmats.dim() != 4 or viewmats.shape[0] != b or viewmats.shape[2:] != (4, 4):
        raise shape_error("render_gaussians", "viewmats", f"[{b}, V, 4, 4]", viewmats)
    if tuple(Ks.shape) != (b, viewmats.shape[1], 3, 3):
        raise shape_error("render_gaussians", "Ks", f"[{b}, {viewmats.shape[1]}, 3, 3]", Ks)
    dtype = torch.promote_types(g.means.dtype, viewmats.dtype)  # cameras are never rounded down
    colors = g.colors if g.logits is None else torch.cat([g.colors, g.logits.to(g.colors.dtype)], dim=-1)
    bg = colors.new_zeros(viewmats.shape[1], colors.shape[-1])
    bg[:, :3] = background
    if background_logits is not None and g.logits is not None:
        bg[:, 3:] = background_logits.to(bg)
    rgb, alpha, depth, logits = [], [], [], []
    for i in range(b):  # rasterize takes one Gaussian set; B is small (1-2 per process)
        out, d, a = rasterize(
            g.means[i], g.quats[i], g.scales[i], g.opacities[i], colors[i],
            viewmats[i].to(dtype), Ks[i].to(dtype), width, height, backgrounds=bg, backend=backend, eps2d=eps2d,
        )  # fmt: skip
        rgb.append(out[..., :3])
        logits.append(out[..., 3:])
        depth.append(d)
        alpha.append(a)
    result = {"rgb": torch.stack(rgb), "alpha": torch.stack(alpha), "depth": torch.stack(depth)}
    if g.logits is not None:
        result["logits"] = torch.stack(logits)
    return result
