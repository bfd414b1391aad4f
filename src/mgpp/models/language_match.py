"""The policy's direct path from the instruction to the translation heatmaps (`PolicyConfig.language_match`).

Each arm's logit at a voxel gains <P f(v), Q (m - c)> / sqrt(K): m the mean of the instruction's token
features, c (`lang_centre`, set by the trainer) the mean of m over the training data's distinct
instructions, so whatever all instructions share cancels and the term can only say what tells one
instruction from another. f(v) is the encoder's features at v ("features") or the colours observed in a
3 x 3 column of the input grid reaching `column_depth` voxels below v ("column"): targets sit in the air
above what they act on (a hover, a press, a grasp from above), where a voxel is empty and its own
features say nothing of the colour under it. Nothing here names a task or a colour: the words and the
observed RGB are matched by learned projections.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

NUM_ARMS = 2


def mean_tokens(lang_tokens: Tensor, lang_mask: Tensor) -> Tensor:  # [B, L, D], [B, L] -> [B, D]
    """Mean of each instruction's real token features (padding excluded)."""
    m = lang_mask[..., None].to(lang_tokens.dtype)
    return (lang_tokens * m).sum(1) / m.sum(1).clamp_min(1.0)


COLUMN_CHANNELS = 4  # column_colours: mean RGB of the occupied voxels, occupied fraction


def column_colours(voxels: Tensor, down: int) -> Tensor:  # [B, 10, S, S, S] -> [B, 4, S, S, S]
    """Per voxel, over a 3 x 3 column from `down` voxels below it up to itself (z is the last axis; the
    grid's edges count as empty): the mean RGB of the occupied voxels (0 where none is) and the fraction
    occupied. Channels of mgpp.geometry.voxel's grid: 3-5 mean RGB, 9 occupancy."""
    occ = voxels[:, 9:10]
    summed = F.pad(torch.cat([voxels[:, 3:6] * occ, occ], 1), (down, 0, 1, 1, 1, 1))
    window = 9 * (down + 1)
    col = F.avg_pool3d(summed, (3, 3, down + 1), stride=1) * window  # sums over the column
    return torch.cat([col[:, :3] / col[:, 3:].clamp_min(1.0), col[:, 3:] / window], 1)


def language_contrast_logits(
    features: Tensor,  # [B, C, S, S, S] voxel features
    lang_tokens: Tensor,  # [B, L, lang_dim]
    lang_mask: Tensor,  # [B, L] bool, True = real token
    centre: Tensor,  # [lang_dim] mean of `mean_tokens` over the training instructions
    voxel_keys: nn.Conv3d,  # C -> 2 K (1x1x1)
    word_keys: nn.Linear,  # lang_dim -> 2 K, no bias (a bias would be the instruction-independent part)
) -> Tensor:
    """[B, 2, S, S, S]: per arm and voxel, <P f(v), Q (m - centre)> / sqrt(K), m the instruction's mean
    token: zero for an instruction at the centre, and the same prior for no two instructions."""
    B, S = features.shape[0], features.shape[-1]
    d = mean_tokens(lang_tokens, lang_mask).to(features.dtype) - centre.to(features.dtype)  # [B, lang_dim]
    v = voxel_keys(features).view(B, NUM_ARMS, -1, S**3)  # [B, 2, K, S^3]
    w = word_keys(d).view(B, NUM_ARMS, -1)  # [B, 2, K]
    return (torch.einsum("bak,baks->bas", w, v) / math.sqrt(v.shape[2])).view(B, NUM_ARMS, S, S, S)
