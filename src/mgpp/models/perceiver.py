"""PerceiverIO's blocks (perceiver-pytorch's layout, re-written): pre-norm attention, GEGLU feed-forward."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn


class Attention(nn.Module):
    """Pre-norm multi-head attention of x [B, N, Dq] over context [B, M, Dc] (context = x if None)."""

    def __init__(self, dim: int, context_dim: int | None, heads: int, dim_head: int, dropout: float):
        super().__init__()
        inner = heads * dim_head
        self.heads, self.dropout = heads, dropout
        self.norm = nn.LayerNorm(dim)
        self.norm_context = nn.LayerNorm(context_dim) if context_dim is not None else None
        self.to_q = nn.Linear(dim, inner, bias=False)
        self.to_kv = nn.Linear(context_dim or dim, 2 * inner, bias=False)
        self.to_out = nn.Linear(inner, dim)

    def forward(self, x: Tensor, context: Tensor | None = None, key_mask: Tensor | None = None) -> Tensor:
        # x: [B, N, Dq], context: [B, M, Dc], key_mask: [B, M] bool, True = attend -> [B, N, Dq]
        x = self.norm(x)
        context = x if self.norm_context is None else self.norm_context(context)
        b, n, m, h = x.shape[0], x.shape[1], context.shape[1], self.heads
        q = self.to_q(x).view(b, n, h, -1).transpose(1, 2)
        k, v = self.to_kv(context).view(b, m, 2, h, -1).permute(2, 0, 3, 1, 4)
        mask = None if key_mask is None else key_mask[:, None, None, :]
        p = self.dropout if self.training else 0.0
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=p)
        return self.to_out(out.transpose(1, 2).reshape(b, n, -1))


class FeedForward(nn.Module):
    """Pre-norm GEGLU feed-forward, as perceiver-pytorch's FeedForward: [B, N, D] -> [B, N, D]."""

    def __init__(self, dim: int, mult: int):
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.w_in = nn.Linear(dim, 2 * mult * dim)
        self.w_out = nn.Linear(mult * dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        a, gate = self.w_in(self.norm(x)).chunk(2, dim=-1)
        return self.w_out(a * F.gelu(gate))


class SelfBlock(nn.Module):
    """Self-attention then feed-forward, each with a residual: [B, N, D] -> [B, N, D]."""

    def __init__(self, dim: int, heads: int, dim_head: int, dropout: float, ff_mult: int):
        super().__init__()
        self.attn = Attention(dim, None, heads, dim_head, dropout)
        self.ff = FeedForward(dim, ff_mult)

    def forward(self, x: Tensor) -> Tensor:  # [B, N, D] -> [B, N, D]
        x = x + self.attn(x)
        return x + self.ff(x)
