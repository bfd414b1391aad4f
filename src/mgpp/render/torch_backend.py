"""Pure-PyTorch tiled rasterization: the reference the other backends are tested against.

Runs on any device. Work is split into chunks of tiles whose padded (tile, pixel, Gaussian) block stays
under a fixed element budget; with gradients on, each chunk is checkpointed (recomputed in backward),
so peak memory is bounded by the budget rather than by the number of pixel-Gaussian pairs.
(A small autograd Function does the checkpointing: torch.utils.checkpoint imports torch._dynamo, which
takes seconds and pulls in triton, whose LLVM crashes a process where Mesa's llvmpipe is already loaded
unless triton came first; see mgpp.sim.cameras.load_triton_before_gl.)
"""

from __future__ import annotations

import torch
from torch import Tensor

from mgpp.render.projection import ALPHA_MAX, ALPHA_MIN, T_MIN, TILE_SIZE, Projected, tile_grid

CHUNK_ELEMENTS = 1 << 22  # (tiles x pixels x Gaussians) per chunk: ~16 MB per float32 intermediate


def tile_lists(
    means2d: Tensor,  # [N, 2]
    radii: Tensor,  # [N, 2] int32, 0 = culled
    depths: Tensor,  # [N]
    width: int,
    height: int,
    tile_size: int = TILE_SIZE,
) -> tuple[Tensor, Tensor]:
    """Depth-sorted Gaussian ids per tile in CSR form: (offsets [n_tiles + 1], ids [n_pairs]).

    Same footprint rule as gsplat's isect_tiles and the C++ backend.
    """
    tiles_x, tiles_y = tile_grid(width, height, tile_size)
    device = means2d.device
    live = (radii > 0).all(-1).nonzero().squeeze(-1)
    live = live[torch.sort(depths[live], stable=True).indices]  # depth order, ties by index
    m, r = means2d[live].detach().double(), radii[live].double()
    lo = torch.floor((m - r) / tile_size).long()
    hi = torch.ceil((m + r) / tile_size).long()
    lo[:, 0].clamp_(0, tiles_x), hi[:, 0].clamp_(0, tiles_x)
    lo[:, 1].clamp_(0, tiles_y), hi[:, 1].clamp_(0, tiles_y)
    span = (hi - lo).clamp(min=0)  # [L, 2]
    counts = span[:, 0] * span[:, 1]
    owner = torch.repeat_interleave(torch.arange(len(live), device=device), counts)  # rank in depth order
    first = torch.cumsum(counts, 0) - counts
    local = torch.arange(len(owner), device=device) - first[owner]  # index inside each Gaussian's rect
    tx = lo[owner, 0] + local % span[owner, 0].clamp(min=1)
    ty = lo[owner, 1] + local // span[owner, 0].clamp(min=1)
    tile = ty * tiles_x + tx
    order = torch.sort(tile * max(len(live), 1) + owner).indices  # by tile, then by depth rank
    ids = live[owner[order]]
    per_tile = torch.bincount(tile, minlength=tiles_x * tiles_y)
    offsets = torch.cat([per_tile.new_zeros(1), torch.cumsum(per_tile, 0)])
    return offsets, ids


def _composite_chunk(
    pix: Tensor,  # [T, P, 2] pixel centres
    idx: Tensor,  # [T, L] Gaussian ids, -1 = padding
    means2d: Tensor,  # [N, 2]
    conics: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    features: Tensor,  # [N, K]
) -> tuple[Tensor, Tensor]:
    pad = idx < 0
    safe = idx.clamp(min=0)
    d = means2d[safe][:, None] - pix[:, :, None]  # [T, P, L, 2]
    q = conics[safe][:, None]  # [T, 1, L, 3]
    dx, dy = d[..., 0], d[..., 1]
    sigma = 0.5 * (q[..., 0] * dx * dx + q[..., 2] * dy * dy) + q[..., 1] * dx * dy  # [T, P, L]
    alpha = torch.clamp(opacities[safe][:, None] * torch.exp(-sigma), max=ALPHA_MAX)
    keep = (sigma >= 0) & (alpha >= ALPHA_MIN) & ~pad[:, None]
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    with torch.no_grad():  # the early stop: a pixel is done from the first Gaussian that would reach T_MIN
        trans = torch.cumprod(1 - alpha, dim=-1)
        alpha_live = trans > T_MIN
    alpha = torch.where(alpha_live, alpha, torch.zeros_like(alpha))
    trans = torch.cumprod(1 - alpha, dim=-1)  # [T, P, L] transmittance after each Gaussian
    before = torch.cat([torch.ones_like(trans[..., :1]), trans[..., :-1]], dim=-1)
    weights = alpha * before
    acc = torch.einsum("tpl,tlk->tpk", weights, features[safe])  # [T, P, K]
    return acc, trans[..., -1]


class _Recompute(torch.autograd.Function):
    """Run a chunk without keeping its intermediates; recompute them in backward."""

    @staticmethod
    def forward(ctx, pix, idx, *params):  # noqa: ANN001
        ctx.save_for_backward(pix, idx, *params)
        with torch.no_grad():
            return _composite_chunk(pix, idx, *params)

    @staticmethod
    def backward(ctx, grad_acc, grad_t):  # noqa: ANN001
        pix, idx, *params = ctx.saved_tensors
        with torch.enable_grad():
            leaves = [p.detach().requires_grad_(p.requires_grad) for p in params]
            acc, t_fin = _composite_chunk(pix, idx, *leaves)
            outputs = [(o, g) for o, g in ((acc, grad_acc), (t_fin, grad_t)) if g is not None]
            wanted = [p for p in leaves if p.requires_grad]
            grads = iter(
                torch.autograd.grad(
                    [o for o, _ in outputs], wanted, [g for _, g in outputs], allow_unused=True
                )
            )
        return None, None, *[next(grads) if p.requires_grad else None for p in leaves]


def rasterize_to_pixels(
    proj: Projected,
    features: Tensor,  # [B, N, K]
    width: int,
    height: int,
    tile_size: int = TILE_SIZE,
) -> tuple[Tensor, Tensor]:
    """Composite features front to back: (accumulated [B, H, W, K], final transmittance [B, H, W])."""
    B, N, K = features.shape
    tiles_x, tiles_y = tile_grid(width, height, tile_size)
    n_tiles, P = tiles_x * tiles_y, tile_size * tile_size
    device, dtype = features.device, features.dtype
    ys, xs = torch.meshgrid(
        torch.arange(tile_size, device=device), torch.arange(tile_size, device=device), indexing="ij"
    )
    local = torch.stack([xs, ys], -1).reshape(P, 2).to(dtype) + 0.5
    grads = torch.is_grad_enabled() and any(
        t.requires_grad for t in (proj.means2d, proj.conics, proj.opacities, features)
    )
    acc_all, t_all = [], []
    for b in range(B):
        offsets, ids = tile_lists(proj.means2d[b], proj.radii[b], proj.depths[b], width, height, tile_size)
        counts = (offsets[1:] - offsets[:-1]).tolist()
        acc_img = features.new_zeros(n_tiles, P, K)
        t_img = features.new_ones(n_tiles, P)
        by_len = sorted(range(n_tiles), key=counts.__getitem__)  # similar lengths share a chunk: less padding
        start = 0
        while start < n_tiles:  # grow a chunk while its padded block fits the budget (always >= 1 tile)
            end, longest = start + 1, counts[by_len[start]]
            while (
                end < n_tiles and (end - start + 1) * max(longest, counts[by_len[end]]) * P <= CHUNK_ELEMENTS
            ):
                longest = max(longest, counts[by_len[end]])
                end += 1
            if longest > 0:
                chunk = torch.tensor(by_len[start:end], device=device)
                slot = torch.arange(longest, device=device)
                pos = offsets[chunk][:, None] + slot  # [T, L]
                valid = slot[None] < (offsets[chunk + 1] - offsets[chunk])[:, None]
                idx = torch.where(valid, ids[pos.clamp(max=max(len(ids) - 1, 0))], torch.full_like(pos, -1))
                origin = torch.stack([chunk % tiles_x, chunk // tiles_x], -1).to(dtype) * tile_size
                pix = origin[:, None] + local[None]  # [T, P, 2]
                args = (pix, idx, proj.means2d[b], proj.conics[b], proj.opacities[b], features[b])
                if grads:
                    acc, t_fin = _Recompute.apply(*args)
                else:
                    acc, t_fin = _composite_chunk(*args)
                acc_img = acc_img.index_copy(0, chunk, acc)
                t_img = t_img.index_copy(0, chunk, t_fin)
            start = end
        acc_all.append(_untile(acc_img, tiles_x, tiles_y, tile_size, width, height))
        t_all.append(_untile(t_img[..., None], tiles_x, tiles_y, tile_size, width, height)[..., 0])
    return torch.stack(acc_all), torch.stack(t_all)


def _untile(x: Tensor, tiles_x: int, tiles_y: int, tile_size: int, width: int, height: int) -> Tensor:
    """[n_tiles, P, K] tile-major values -> [H, W, K] image."""
    K = x.shape[-1]
    img = x.reshape(tiles_y, tiles_x, tile_size, tile_size, K).permute(0, 2, 1, 3, 4)
    return img.reshape(tiles_y * tile_size, tiles_x * tile_size, K)[:height, :width]
