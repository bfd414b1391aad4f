"""gsplat 1.5.3's own pure-PyTorch reference rasterizer, made runnable on CPU (the benchmark "peer").

gsplat ships a pure-PyTorch path (`gsplat.cuda._torch_impl`) that projection, tile binning and offset
encoding run through on any device, but two of its pieces are not CPU-capable:

* `_isect_tiles` is a Python double loop (correct, but ~0.7-1 s at 16k Gaussians);
* `_rasterize_to_pixels` calls the compiled CUDA kernel `rasterize_to_indices_in_range` and, through
  `_torch_impl.accumulate`, nerfacc's CUDA-only `render_weight_from_alpha` / `accumulate_along_rays`.

This module keeps gsplat's functions as they are (`_quat_scale_to_covar_preci`, `_fully_fused_projection`,
`_isect_offset_encode`, `_rasterize_to_pixels`, `accumulate`) and swaps in pure-PyTorch stand-ins for only
those pieces, computing the same things:

* `_isect_tiles_vectorized`: same (tiles_per_gauss, isect_ids, flatten_ids) as gsplat's loop;
* `_rasterize_to_indices_in_range_cpu`: the CUDA kernel `rasterize_to_indices_3dgs`'s rule;
* `_render_weight_from_alpha`, `_accumulate_along_rays`: nerfacc's packed-sample semantics.

The stand-ins are installed by `_cpu_standins()`, a context manager that patches module attributes and
restores them on exit (not thread-safe: it patches gsplat's modules for the duration of a call).
"""

import contextlib
import math
import sys
import types
from collections.abc import Iterator
from unittest import mock

import torch
from torch import Tensor

try:
    import gsplat.cuda._torch_impl as _gs_torch
    import gsplat.cuda._wrapper as _gs_wrapper

    _IMPORT_ERROR: str | None = None
except Exception as exc:  # gsplat missing or broken: the module still imports
    _gs_torch = None
    _gs_wrapper = None
    _IMPORT_ERROR = f"{type(exc).__name__}: {exc}"

__all__ = ["gsplat_available", "gsplat_reference_rasterize"]

ALPHA_THRESHOLD = 1.0 / 255.0  # gsplat csrc/include/Common.h
ALPHA_MAX = 0.999  # min(0.999f, opac * exp(-sigma)) in the kernel and in `accumulate`
TRANS_EPS = 1e-4  # the kernel stops a pixel once trans * (1 - alpha) <= 1e-4 (exclusive)
_SIGMA_MAX = 80.0  # exp(-80) * opacity < 1/255 for any opacity below 1e32
_CHUNK_ELEMS = 1 << 20  # pixel x intersection pairs evaluated at once by the indices stand-in


def gsplat_available() -> bool:
    """True if gsplat (and its pure-PyTorch reference implementation) imports here."""
    return _IMPORT_ERROR is None


# ---------------------------------------------------------------------------------------------------------
# Stand-in 1: vectorised `_isect_tiles`
# ---------------------------------------------------------------------------------------------------------


@torch.no_grad()
def _isect_tiles_vectorized(
    means2d: Tensor,  # [..., N, 2]
    radii: Tensor,  # [..., N, 2] int
    depths: Tensor,  # [..., N]
    tile_size: int,
    tile_width: int,
    tile_height: int,
    sort: bool = True,
) -> tuple[Tensor, Tensor, Tensor]:
    """Vectorised `gsplat.cuda._torch_impl._isect_tiles`: identical outputs, no Python loop.

    Returns tiles_per_gauss int32 [..., N], isect_ids int64 [n_isects] (image | tile | depth bits) and
    flatten_ids int32 [n_isects] (index into I * N), sorted by isect_ids when `sort`.
    """
    image_dims = means2d.shape[:-2]
    N = means2d.shape[-2]
    I = math.prod(image_dims)
    device = means2d.device
    means2d = means2d.detach().reshape(I, N, 2)
    radii = radii.reshape(I, N, 2)
    depths = depths.detach().reshape(I, N)

    # Tile rectangle of each Gaussian, computed exactly as gsplat does.
    tile_means2d = means2d / tile_size
    tile_radii = radii / tile_size
    tile_mins = torch.floor(tile_means2d - tile_radii).int()  # [I, N, 2]
    tile_maxs = torch.ceil(tile_means2d + tile_radii).int()  # [I, N, 2]
    tile_mins[..., 0] = torch.clamp(tile_mins[..., 0], 0, tile_width)
    tile_mins[..., 1] = torch.clamp(tile_mins[..., 1], 0, tile_height)
    tile_maxs[..., 0] = torch.clamp(tile_maxs[..., 0], 0, tile_width)
    tile_maxs[..., 1] = torch.clamp(tile_maxs[..., 1], 0, tile_height)
    tiles_per_gauss = (tile_maxs - tile_mins).prod(dim=-1)  # [I, N] int64
    tiles_per_gauss *= (radii > 0.0).all(dim=-1)

    image_n_bits = I.bit_length()
    tile_n_bits = (tile_width * tile_height).bit_length()
    assert image_n_bits + tile_n_bits + 32 <= 64

    # One row per (Gaussian, covered tile), in the loop's order: flat index, then y, then x.
    counts = tiles_per_gauss.reshape(-1)  # [I*N]
    flat = torch.repeat_interleave(torch.arange(I * N, device=device), counts)  # [n_isects]
    starts = torch.cumsum(counts, 0) - counts  # [I*N]
    local = torch.arange(flat.numel(), device=device) - starts[flat]  # [n_isects] rank within Gaussian
    mins = tile_mins.reshape(I * N, 2).long()[flat]  # [n_isects, 2]
    span_x = (tile_maxs[..., 0] - tile_mins[..., 0]).reshape(-1).long()[flat]  # [n_isects], > 0 here
    tile_x = mins[:, 0] + local % span_x
    tile_y = mins[:, 1] + local // span_x
    tile_id = tile_y * tile_width + tile_x  # [n_isects]
    image_id = flat // N  # [n_isects]

    # Depth as its float32 bit pattern, zero-extended to the low 32 bits.
    depth_bits = depths.float().contiguous().view(torch.int32).reshape(-1).long() & 0xFFFFFFFF  # [I*N]
    isect_ids = (((image_id << tile_n_bits) | tile_id) << 32) | depth_bits[flat]  # [n_isects] int64
    flatten_ids = flat.int()

    if sort:
        isect_ids, sort_indices = torch.sort(isect_ids)
        flatten_ids = flatten_ids[sort_indices]

    return tiles_per_gauss.reshape(image_dims + (N,)).int(), isect_ids, flatten_ids


# ---------------------------------------------------------------------------------------------------------
# Stand-in 2: the CUDA kernel behind `gsplat.cuda._wrapper.rasterize_to_indices_in_range`
# ---------------------------------------------------------------------------------------------------------


@torch.no_grad()
def _rasterize_to_indices_in_range_cpu(
    range_start: int,
    range_end: int,
    transmittances: Tensor,  # [..., image_height, image_width]
    means2d: Tensor,  # [..., N, 2]
    conics: Tensor,  # [..., N, 3]
    opacities: Tensor,  # [..., N]
    image_width: int,
    image_height: int,
    tile_size: int,
    isect_offsets: Tensor,  # [..., tile_height, tile_width]
    flatten_ids: Tensor,  # [n_isects]
) -> tuple[Tensor, Tensor, Tensor]:
    """CPU version of `rasterize_to_indices_in_range` (kernel `rasterize_to_indices_3dgs`).

    Each tile's depth-sorted list is read in batches of tile_size**2; this call covers batches
    [range_start, range_end). For every pixel of the tile, walking front to back from the transmittance
    passed in, a pair is skipped when sigma < 0 or alpha = min(0.999, o * exp(-sigma)) < 1/255, and the
    walk stops (exclusively) at the first pair with trans * (1 - alpha) <= 1e-4. Returns int64
    (gaussian_ids in [0, N), pixel_ids in [0, H*W), image_ids) [M], ordered by (image, pixel), then depth.
    """
    image_dims = means2d.shape[:-2]
    N = means2d.shape[-2]
    I = math.prod(image_dims)
    tile_height, tile_width = isect_offsets.shape[-2:]
    assert transmittances.shape == image_dims + (image_height, image_width), transmittances.shape
    assert tile_height * tile_size >= image_height and tile_width * tile_size >= image_width
    device = means2d.device
    HW = image_height * image_width
    n_isects = flatten_ids.numel()
    empty = torch.zeros(0, dtype=torch.int64, device=device)
    if n_isects == 0:
        return empty, empty.clone(), empty.clone()

    xy_pad, conic_pad, opac_pad = (torch.zeros(n, dtype=torch.float32, device=device) for n in (2, 3, 1))
    # Gaussian data with one zero row appended (id I*N) that padded slots point to: alpha = 0 there.
    xy = torch.cat([means2d.detach().reshape(I * N, 2).float(), xy_pad[None]])  # [I*N+1, 2]
    conic = torch.cat([conics.detach().reshape(I * N, 3).float(), conic_pad[None]])  # [I*N+1, 3]
    opac = torch.cat([opacities.detach().reshape(I * N).float(), opac_pad])  # [I*N+1]
    trans_in = transmittances.detach().reshape(I * HW).float()  # [I*H*W]
    flat_ids = flatten_ids.long()

    # This call's slice [lo, hi) of each tile's list (tiles numbered image-major, row-major).
    block = tile_size * tile_size
    n_tiles = tile_height * tile_width
    starts = isect_offsets.reshape(-1).long()  # [I*T]
    ends = torch.cat([starts[1:], starts.new_tensor([n_isects])])  # [I*T]
    range_start = int(min(range_start, 1 << 40))
    range_end = int(min(range_end, 1 << 40))
    lo = starts + range_start * block
    hi = torch.minimum(ends, starts + range_end * block)
    cnt = (hi - lo).clamp(min=0)  # [I*T]

    # Pixel offsets inside a tile, row-major like the kernel's (thread_index.y, thread_index.x).
    ar = torch.arange(tile_size, device=device)
    loc_y = ar.repeat_interleave(tile_size)  # [P]
    loc_x = ar.repeat(tile_size)  # [P]

    # Tiles with work, longest first, so tiles batched together share a similar padded length.
    busy = torch.nonzero(cnt > 0).flatten()
    busy = busy[torch.argsort(cnt[busy], descending=True)]
    busy_cnt = cnt[busy].tolist()

    pieces: list[tuple[Tensor, Tensor, Tensor]] = []  # (gaussian flat ids, global pixel, rank) per chunk
    pix_counts = torch.zeros(I * HW, dtype=torch.int64, device=device)  # [I*H*W] kept pairs per pixel
    i = 0
    while i < len(busy):
        k_max = busy_cnt[i]
        g_n = max(1, min(len(busy) - i, _CHUNK_ELEMS // (block * k_max)))
        tiles = busy[i : i + g_n]  # [G]
        i += g_n

        k = torch.arange(k_max, device=device)
        pos = lo[tiles, None] + k[None, :]  # [G, K]
        g = torch.where(k[None, :] < cnt[tiles, None], flat_ids[pos.clamp(max=n_isects - 1)], I * N)  # [G, K]

        img = tiles // n_tiles
        tid = tiles % n_tiles
        py = (tid // tile_width)[:, None] * tile_size + loc_y[None, :]  # [G, P]
        px = (tid % tile_width)[:, None] * tile_size + loc_x[None, :]  # [G, P]
        inside = (py < image_height) & (px < image_width)  # [G, P]
        gpix = torch.where(inside, img[:, None] * HW + py * image_width + px, 0)  # [G, P]

        # sigma as the kernel writes it, delta = mean - pixel centre; the padding id gives alpha = 0.
        dx = xy[g, 0][:, None, :] - (px.float() + 0.5)[:, :, None]  # [G, P, K]
        dy = xy[g, 1][:, None, :] - (py.float() + 0.5)[:, :, None]  # [G, P, K]
        c = conic[g]  # [G, K, 3]
        sigma = (c[:, None, :, 0] * dx).mul_(dx)  # [G, P, K]
        sigma.add_((c[:, None, :, 2] * dy).mul_(dy)).mul_(0.5)
        sigma.add_(dx.mul_(c[:, None, :, 1]).mul_(dy))
        # Clamping sigma only avoids exp's slow underflow path; it cannot flip the alpha threshold test.
        alpha = sigma.clamp(max=_SIGMA_MAX).neg_().exp_().mul_(opac[g][:, None, :]).clamp_max_(ALPHA_MAX)
        valid = (sigma >= 0) & (alpha >= ALPHA_THRESHOLD)  # [G, P, K]

        # Transmittance after each pair, from the one passed in (0 for pixels outside the image, so they
        # keep nothing); skipped pairs multiply by exactly 1.
        factors = alpha.masked_fill_(~valid, 0.0).neg_().add_(1.0)  # [G, P, K] 1 - alpha
        factors[..., 0] *= torch.where(inside, trans_in[gpix], 0.0)
        # Transmittance only falls along the walk, so "before the first stop" == "next_trans > eps".
        keep = valid & (torch.cumprod(factors, dim=-1) > TRANS_EPS)  # [G, P, K]

        per_pix = keep.sum(-1).flatten()  # [G*P]
        pix_counts.index_add_(0, gpix.flatten(), per_pix)
        gi, pi, ki = torch.nonzero(keep, as_tuple=True)  # row-major: by pixel, then depth order
        row = gi * block + pi
        rank = torch.arange(row.numel(), device=device) - (torch.cumsum(per_pix, 0) - per_pix)[row]
        pieces.append((g[gi, ki], gpix[gi, pi], rank))

    if not pieces:
        return empty, empty.clone(), empty.clone()
    g_all = torch.cat([p[0] for p in pieces])
    pix_all = torch.cat([p[1] for p in pieces])
    rank_all = torch.cat([p[2] for p in pieces])
    # Output order as the kernel's second pass: chunk_starts = exclusive cumsum of per-pixel counts.
    pix_starts = torch.cumsum(pix_counts, 0) - pix_counts  # [I*H*W]
    out_pos = pix_starts[pix_all] + rank_all
    m = g_all.numel()
    gauss_ids = torch.empty(m, dtype=torch.int64, device=device)
    indices = torch.empty(m, dtype=torch.int64, device=device)
    gauss_ids[out_pos] = g_all % N
    indices[out_pos] = pix_all
    return gauss_ids, indices % HW, indices // HW


# ---------------------------------------------------------------------------------------------------------
# Stand-in 3: nerfacc's `render_weight_from_alpha` and `accumulate_along_rays`
# ---------------------------------------------------------------------------------------------------------


def _exclusive_prod_sorted(
    factors: Tensor,  # [M]
    ray_indices: Tensor,  # [M] sorted
) -> Tensor:
    """Per-ray exclusive product of `factors` over packed samples sorted by ray (differentiable).

    Rays are bucketed by sample count (powers of two) into dense [rays, length] blocks so each ray is a
    plain `torch.cumprod` row: exact, with gradients local to the ray.
    """
    m = factors.numel()
    if m == 0:
        return factors.clone()
    device = factors.device
    new_ray = torch.ones(m, dtype=torch.bool, device=device)
    new_ray[1:] = ray_indices[1:] != ray_indices[:-1]
    seg = torch.cumsum(new_ray.long(), 0) - 1  # [M] segment (ray run) id
    seg_start = torch.nonzero(new_ray).flatten()  # [S]
    seg_len = torch.diff(seg_start, append=seg_start.new_tensor([m]))  # [S]
    pos = torch.arange(m, device=device) - seg_start[seg]  # [M] position within the ray
    bucket = torch.ceil(torch.log2(seg_len.double())).long()  # [S] padded length 2**bucket

    out = torch.ones_like(factors)  # rays' first samples stay 1
    for b in torch.unique(bucket).tolist():
        length = 1 << b
        segs = torch.nonzero(bucket == b).flatten()  # [S_b]
        row_of_seg = torch.full_like(seg_len, -1)
        row_of_seg[segs] = torch.arange(segs.numel(), device=device)
        idx = torch.nonzero(row_of_seg[seg] >= 0).flatten()  # samples of these rays
        rows, cols = row_of_seg[seg[idx]], pos[idx]
        dense = torch.ones(segs.numel(), length + 1, dtype=factors.dtype, device=device)
        dense = dense.index_put((rows, cols + 1), factors[idx])  # [S_b, L+1], column 0 = 1
        prods = torch.cumprod(dense, dim=1)  # [S_b, L+1]
        out = out.index_put((idx,), prods[rows, cols])  # exclusive: product before each sample
    return out


def _render_weight_from_alpha(
    alphas: Tensor,  # [M] or [n_rays, n_samples]
    packed_info: Tensor | None = None,
    ray_indices: Tensor | None = None,  # [M] sorted
    n_rays: int | None = None,
    prefix_trans: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """nerfacc.render_weight_from_alpha: T_i = prod_{j<i} (1 - alpha_j) per ray, weights = alpha * T."""
    if packed_info is not None:
        raise NotImplementedError("CPU stand-in supports ray_indices or batched input only")
    if ray_indices is None:
        ones = torch.ones_like(alphas[..., :1])
        trans = torch.cumprod(torch.cat([ones, 1.0 - alphas[..., :-1]], dim=-1), dim=-1)
    else:
        assert bool((ray_indices[1:] >= ray_indices[:-1]).all()), "ray_indices must be sorted"
        trans = _exclusive_prod_sorted(1.0 - alphas, ray_indices)
    if prefix_trans is not None:
        trans = trans * prefix_trans
    return trans * alphas, trans


def _accumulate_along_rays(
    weights: Tensor,  # [M] or [n_rays, n_samples]
    values: Tensor | None = None,  # [M, D] or [n_rays, n_samples, D]
    ray_indices: Tensor | None = None,  # [M]
    n_rays: int | None = None,
) -> Tensor:
    """nerfacc.accumulate_along_rays: sum of weights * values per ray -> [n_rays, D] (D = 1 if no values)."""
    src = weights[..., None] if values is None else weights[..., None] * values
    if ray_indices is None:
        return src.sum(dim=-2)
    assert n_rays is not None, "n_rays must be provided"
    out = torch.zeros((n_rays, src.shape[-1]), device=src.device, dtype=src.dtype)
    return out.index_add(0, ray_indices, src)


@contextlib.contextmanager
def _sys_module(name: str, module: types.ModuleType) -> Iterator[None]:
    """Put `module` in sys.modules[name] for the duration, restoring only that entry afterwards."""
    missing = object()
    saved = sys.modules.get(name, missing)
    sys.modules[name] = module
    try:
        yield
    finally:
        if saved is missing:
            sys.modules.pop(name, None)
        else:
            sys.modules[name] = saved  # type: ignore[assignment]


@contextlib.contextmanager
def _cpu_standins() -> Iterator[None]:
    """Install the CPU stand-ins where gsplat's `_rasterize_to_pixels` / `accumulate` look them up."""
    fake_nerfacc = types.ModuleType("nerfacc")
    fake_nerfacc.render_weight_from_alpha = _render_weight_from_alpha  # type: ignore[attr-defined]
    fake_nerfacc.accumulate_along_rays = _accumulate_along_rays  # type: ignore[attr-defined]
    with (
        mock.patch.object(_gs_wrapper, "rasterize_to_indices_in_range", _rasterize_to_indices_in_range_cpu),
        _sys_module("nerfacc", fake_nerfacc),
    ):
        yield


# ---------------------------------------------------------------------------------------------------------
# The peer
# ---------------------------------------------------------------------------------------------------------


def gsplat_reference_rasterize(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4] wxyz, unnormalised ok
    scales: Tensor,  # [N, 3] linear
    opacities: Tensor,  # [N]
    colors: Tensor,  # [N, C]
    viewmats: Tensor,  # [B, 4, 4] world-to-camera, OpenCV
    Ks: Tensor,  # [B, 3, 3]
    width: int,
    height: int,
    backgrounds: Tensor | None = None,  # [B, C] or [C]
    near_plane: float = 0.01,
    tile_size: int = 16,
) -> tuple[Tensor, Tensor, Tensor]:
    """Render with gsplat's pure-PyTorch reference path on CPU (autograd for the backward).

    Mirrors `gsplat.rendering._rasterization` in "RGB+ED" mode (pinhole, classic, eps2d=0.3). Returns
    colors [B, H, W, C] (background added as colors + (1 - alpha) * bg), expected depth [B, H, W, 1]
    (accumulated view depth / alpha.clamp(min=1e-10)) and alpha [B, H, W, 1].
    """
    if _gs_torch is None:
        raise ImportError(
            f"gsplat reference rasterizer unavailable (pip install gsplat==1.5.3): {_IMPORT_ERROR}"
        )
    B = viewmats.shape[0]
    N, C = colors.shape

    covars, _ = _gs_torch._quat_scale_to_covar_preci(quats, scales, True, False, triu=False)  # [N, 3, 3]
    radii, means2d, depths, conics, _ = _gs_torch._fully_fused_projection(
        means, covars, viewmats, Ks, width, height, eps2d=0.3, near_plane=near_plane
    )  # [B, N, 2] int, [B, N, 2], [B, N], [B, N, 3]
    opacities_b = torch.broadcast_to(opacities[None, :], (B, N))  # [B, N]

    tile_width = math.ceil(width / float(tile_size))
    tile_height = math.ceil(height / float(tile_size))
    _, isect_ids, flatten_ids = _isect_tiles_vectorized(
        means2d, radii, depths, tile_size, tile_width, tile_height
    )
    isect_offsets = _gs_torch._isect_offset_encode(isect_ids, B, tile_width, tile_height)  # [B, th, tw]

    # "RGB+ED": depth rides along as an extra channel with a zero background.
    colors_b = torch.broadcast_to(colors[None], (B, N, C))  # [B, N, C]
    colors_ed = torch.cat([colors_b, depths[..., None]], dim=-1)  # [B, N, C+1]
    bg = None
    if backgrounds is not None:
        bg = torch.broadcast_to(backgrounds, (B, C)).to(colors.dtype)
        bg = torch.cat([bg, bg.new_zeros(B, 1)], dim=-1)  # [B, C+1]

    with _cpu_standins():
        render, alpha = _gs_torch._rasterize_to_pixels(
            means2d,
            conics,
            colors_ed,
            opacities_b,
            width,
            height,
            tile_size,
            isect_offsets,
            flatten_ids,
            backgrounds=bg,
        )  # [B, H, W, C+1], [B, H, W, 1]
    depth = render[..., C:] / alpha.clamp(min=1e-10)  # [B, H, W, 1]
    return render[..., :C], depth, alpha
