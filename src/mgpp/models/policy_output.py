"""The policy's scores (`PolicyOutput`), voxel-index helpers, and the behaviour-cloning loss L_BC.

Grid layout is [b, c, x, y, z] (mgpp.geometry.voxel), so trans[b, arm].flatten() index = x*S*S + y*S + z.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from mgpp.models._checks import shape_error


@dataclass
class PolicyOutput:
    trans: Tensor  # [B, 2, S, S, S] translation logits per arm over the voxel grid
    rot: Tensor  # [B, 2, 3, R] Euler-bin logits per arm and axis
    gripper: Tensor  # [B, 2, 2] gripper (closed, open) logits per arm
    collision: Tensor  # [B, 2, 2] ignore_collisions (no, yes) logits per arm
    peak: Tensor | None = None  # [B, 2, 3] int64 each arm's argmax voxel at inference (where the heads
    # read); None in training
    in_place: Tensor | None = None  # [B, 2, 2] (moves, changes its gripper in place) logits per arm
    # (`PolicyConfig.in_place_head`); None without the head


def ravel_voxel(idx: Tensor, size: int) -> Tensor:  # idx: [..., 3] (x, y, z) -> [...] flat x*S*S + y*S + z
    """Flat index of voxel (x, y, z) in a flattened [S, S, S] grid (the layout of ``volume.flatten``)."""
    return (idx[..., 0] * size + idx[..., 1]) * size + idx[..., 2]


def unravel_voxel(flat: Tensor, size: int) -> Tensor:  # flat: [...] -> [..., 3] int64 (x, y, z)
    """Inverse of ``ravel_voxel``."""
    return torch.stack([flat // (size * size), (flat // size) % size, flat % size], dim=-1)


def translation_argmax(trans: Tensor) -> Tensor:  # trans: [B, 2, S, S, S] -> [B, 2, 3] int64 (x, y, z)
    """Voxel index (x, y, z) of each arm's heatmap peak, in the grid layout [b, arm, x, y, z]."""
    if trans.dim() != 5 or not trans.shape[2] == trans.shape[3] == trans.shape[4]:
        raise shape_error("translation_argmax", "trans", "[B, 2, S, S, S]", trans)
    return unravel_voxel(trans.flatten(2).argmax(dim=-1), trans.shape[-1])  # flat [B, 2] -> [B, 2, 3]


def translation_coords(out: PolicyOutput) -> Tensor:  # -> [B, 2, 3] float grid coordinates
    """Each arm's decoded target in continuous grid coordinates (voxel i spans [i, i + 1)): its peak
    voxel's centre."""
    peak = translation_argmax(out.trans) if out.peak is None else out.peak
    return peak.float() + 0.5


def _check_target(out: PolicyOutput, target: dict) -> None:
    B, A, S, R = out.trans.shape[0], out.trans.shape[1], out.trans.shape[-1], out.rot.shape[-1]
    spec = {
        "trans_index": ((B, A, 3), S),
        "rot_bins": ((B, A, 3), R),
        "gripper_open": ((B, A), 2),
        "ignore_collisions": ((B, A), 2),
    }
    for key, (shape, n) in spec.items():
        if key not in target:
            raise ValueError(f"target: missing {key!r} (have {sorted(target)})")
        t = target[key]
        if tuple(t.shape) != shape or t.dtype != torch.int64:
            raise ValueError(f"target[{key!r}]: expected int64 {list(shape)}, got {t.dtype} {list(t.shape)}")
        if t.numel() and (int(t.min()) < 0 or int(t.max()) >= n):
            raise ValueError(
                f"target[{key!r}]: values must lie in 0..{n - 1}, got {int(t.min())}..{int(t.max())}"
            )
    if out.in_place is not None:
        t = target.get("in_place")
        if t is None or tuple(t.shape) != (B, A) or t.dtype != torch.int64:
            got = "missing" if t is None else f"{t.dtype} {list(t.shape)}"
            raise ValueError(
                f"target['in_place']: expected int64 [{B}, {A}] (in_place_head is on), got {got}"
            )


def gaussian_voxel_target(index: Tensor, size: int, sigma: float) -> Tensor:
    """Soft translation target [..., S, S, S] (sums to 1) around voxels ``index`` [..., 3]: a separable
    Gaussian of std ``sigma`` voxels, cut at the grid's border; sigma 0 = the one-hot target."""
    grid = torch.arange(size, device=index.device, dtype=torch.float32)
    if sigma > 0:
        w = torch.exp(-0.5 * ((grid - index[..., None].float()) / sigma) ** 2)  # [..., 3, S]
    else:
        w = (grid == index[..., None]).float()
    w = w / w.sum(-1, keepdim=True)
    return w[..., 0, :, None, None] * w[..., 1, None, :, None] * w[..., 2, None, None, :]


def policy_losses(
    out: PolicyOutput, target: dict, trans_sigma: float = 0.0
) -> tuple[Tensor, dict[str, float]]:
    """L_BC: per-arm cross-entropies (translation over S^3, 3 rotation axes, gripper, collision).

    target: trans_index [B, 2, 3], rot_bins [B, 2, 3], gripper_open [B, 2], ignore_collisions [B, 2], all
    int64. Each term is summed over arms (and rotation axes) and averaged over the batch; the loss is their
    sum. With ``trans_sigma`` > 0 the translation term is the cross-entropy against
    `gaussian_voxel_target` instead of the one-hot voxel (its floor is then that target's entropy, not 0).
    With ``out.in_place`` (`PolicyConfig.in_place_head`), loss_in_place is its cross-entropy against
    target["in_place"] [B, 2] int64 (1: the arm changes its gripper where it is).
    info: the terms, `loss_bc`, and accuracies (trans_acc: exact voxel; rot_acc: per axis bin; rot_acc_all:
    all three axes right; grip_acc, coll_acc), averaged over batch and arms.
    """
    _check_target(out, target)
    B, S = out.trans.shape[0], out.trans.shape[-1]
    ti, rb = target["trans_index"], target["rot_bins"]
    grip, coll = target["gripper_open"], target["ignore_collisions"]
    flat_t = ravel_voxel(ti, S)  # [B, 2]

    def ce(logits: Tensor, labels: Tensor) -> Tensor:  # logits [..., K], labels [...] -> batch mean of sums
        nll = F.cross_entropy(logits.flatten(0, -2), labels.flatten(), reduction="none")
        return nll.view(B, -1).sum(1).mean()

    if trans_sigma > 0:
        soft = gaussian_voxel_target(ti, S, trans_sigma).flatten(2)  # [B, 2, S^3]
        loss_trans = -(soft * F.log_softmax(out.trans.flatten(2), dim=-1)).sum(-1).sum(1).mean()
    else:
        loss_trans = ce(out.trans.flatten(2), flat_t)
    terms = {
        "loss_trans": loss_trans,
        "loss_rot": ce(out.rot, rb),
        "loss_grip": ce(out.gripper, grip),
        "loss_coll": ce(out.collision, coll),
    }
    if out.in_place is not None:
        terms["loss_in_place"] = ce(out.in_place, target["in_place"])
    loss = sum(terms.values())
    with torch.no_grad():
        rot_ok = out.rot.argmax(-1) == rb  # [B, 2, 3]
        info = {k: float(v.detach()) for k, v in terms.items()}
        info["loss_bc"] = float(loss.detach())
        info["trans_acc"] = float((out.trans.flatten(2).argmax(-1) == flat_t).float().mean())
        info["rot_acc"] = float(rot_ok.float().mean())
        info["rot_acc_all"] = float(rot_ok.all(-1).float().mean())
        info["grip_acc"] = float((out.gripper.argmax(-1) == grip).float().mean())
        info["coll_acc"] = float((out.collision.argmax(-1) == coll).float().mean())
        if out.in_place is not None:
            info["in_place_acc"] = float((out.in_place.argmax(-1) == target["in_place"]).float().mean())
    return loss, info
