"""Rendering losses of the Gaussian branch: photometric MSE and instance-map cross-entropy, both maskable.

L_BC lives with the policy's scores (`mgpp.models.policy_output.policy_losses`); how the terms are weighted and warmed up
is the agent's business (`mgpp.models.modeling_mgpp`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def _masked_mean(per_pixel: Tensor, mask: Tensor | None) -> Tensor:  # [B, V, H, W], mask same or None
    if mask is None:
        return per_pixel.mean()
    m = mask.to(per_pixel.dtype)
    return (per_pixel * m).sum() / m.sum().clamp(min=1.0)


def photometric_loss(
    pred: Tensor,  # [B, V, H, W, 3] rendered RGB in [0, 1]
    target: Tensor,  # [B, V, H, W, 3] camera images in [0, 1]
    mask: Tensor | None = None,  # [B, V, H, W] bool: pixels that count (None: all)
) -> Tensor:
    """Mean squared error per pixel and channel (paper's L_Recon / L_Pred, averaged rather than summed so
    the weight does not depend on the image size)."""
    if pred.shape != target.shape:
        raise ValueError(f"photometric_loss: pred {list(pred.shape)} and target {list(target.shape)} differ")
    return _masked_mean((pred - target).square().mean(-1), mask)


def instance_loss(
    logits: Tensor,  # [B, V, H, W, K] rendered (alpha-composited) instance logits
    labels: Tensor,  # [B, V, H, W] int64 class per pixel
    mask: Tensor | None = None,  # [B, V, H, W] bool
) -> Tensor:
    """Softmax cross-entropy of the rendered logit map against the label map (paper's L_Task)."""
    if logits.shape[:-1] != labels.shape:
        raise ValueError(
            f"instance_loss: logits {list(logits.shape)} do not match labels {list(labels.shape)}"
        )
    k = logits.shape[-1]
    if labels.numel() and (int(labels.min()) < 0 or int(labels.max()) >= k):
        raise ValueError(
            f"instance_loss: labels must lie in 0..{k - 1}, got {int(labels.min())}..{int(labels.max())}"
        )
    nll = F.cross_entropy(logits.reshape(-1, k), labels.reshape(-1).long(), reduction="none")
    return _masked_mean(nll.view(labels.shape), mask)


@torch.no_grad()
def label_accuracy(logits: Tensor, labels: Tensor) -> float:  # [B, V, H, W, K], [B, V, H, W]
    return float((logits.argmax(-1) == labels).float().mean())
