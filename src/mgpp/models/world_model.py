"""Gaussian world models: deformation fields that move the current Gaussians to the next keyframe.

Hierarchical (ManiGaussian++): a leader q_s predicts the deformation caused by the stabilizing arm's
action and is applied to the current Gaussians; a follower q_a, conditioned on both arms' actions,
predicts the acting arm's consequences and is applied ON TOP of the leader's output, so
mu(t+1) = mu(t) + d_mu_s + d_mu_a (paper eq. propagation; upstream applied both to the current
Gaussians). Rotations compose in the same order: r(t+1) = d_r_a * d_r_s * r(t).
Single (ManiGaussian): one field conditioned on both arms' actions.
Colour, scale, opacity, logits and features are carried unchanged (rigid motion of each particle).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from mgpp.geometry.voxel import Bounds
from mgpp.models._checks import shape_error
from mgpp.models.gaussians import Gaussians, ResnetFC, bounds_lo_hi, normalize_points, positional_encoding

ACTION_DIM = 8  # per arm: position in [-1, 1] (3), unit quaternion xyzw with w >= 0 (4), gripper +-1 (1)


def normalize_arm_action(
    pos: Tensor,  # [B, 3] target position, world frame
    quat: Tensor,  # [B, 4] target orientation, xyzw (dataset convention)
    gripper_open: Tensor,  # [B] 1 / True = open
    bounds: Bounds | Tensor,
) -> Tensor:  # [B, 8]
    """One arm's action as the world models' conditioning vector [pos (3) | quat xyzw (4) | gripper (1)].

    Position maps the bounds to [-1, 1] (not clamped: targets are inside the bounds); the quaternion is
    normalized and its sign fixed to w >= 0 (q and -q are one rotation; the net should not see two
    codes); the gripper becomes +1 (open, > 0.5) or -1 (closed).
    """
    if pos.dim() != 2 or pos.shape[-1] != 3:
        raise shape_error("normalize_arm_action", "pos", "[B, 3]", pos)
    b = pos.shape[0]
    if tuple(quat.shape) != (b, 4):
        raise shape_error("normalize_arm_action", "quat", f"[{b}, 4]", quat)
    if tuple(gripper_open.shape) != (b,):
        raise shape_error("normalize_arm_action", "gripper_open", f"[{b}]", gripper_open)
    pos = pos.float() if not pos.is_floating_point() else pos
    q = quat.to(pos.dtype)
    q = q / q.norm(dim=-1, keepdim=True).clamp(min=1e-8)
    q = torch.where(q[:, 3:4] < 0, -q, q)
    grip = torch.where(gripper_open.to(pos.dtype) > 0.5, 1.0, -1.0).to(pos.dtype)
    return torch.cat([normalize_points(pos, bounds), q, grip[:, None]], dim=-1)


def arm_actions_by_role(
    action_pos: Tensor,  # [B, 2, 3] per arm (dataset arm order)
    action_quat: Tensor,  # [B, 2, 4] xyzw
    gripper: Tensor,  # [B, 2] open state
    stabilizing_index: Tensor,  # [B] long in {0, 1}: which arm stabilizes (leads); the other acts
    bounds: Bounds | Tensor,
) -> tuple[Tensor, Tensor]:  # (a_s [B, 8], a_a [B, 8]) normalized (normalize_arm_action)
    """The stabilizing and acting arms' normalized actions, picked per sample from the task's roles."""
    if action_pos.dim() != 3 or action_pos.shape[1:] != (2, 3):
        raise shape_error("arm_actions_by_role", "action_pos", "[B, 2, 3]", action_pos)
    b = action_pos.shape[0]
    if tuple(action_quat.shape) != (b, 2, 4):
        raise shape_error("arm_actions_by_role", "action_quat", f"[{b}, 2, 4]", action_quat)
    if tuple(gripper.shape) != (b, 2):
        raise shape_error("arm_actions_by_role", "gripper", f"[{b}, 2]", gripper)
    if tuple(stabilizing_index.shape) != (b,):
        raise shape_error("arm_actions_by_role", "stabilizing_index", f"[{b}]", stabilizing_index)
    s = stabilizing_index.long().to(action_pos.device)
    if bool(((s != 0) & (s != 1)).any()):
        raise ValueError(f"arm_actions_by_role: stabilizing_index must be 0 or 1, got {s.tolist()}")
    rows = torch.arange(b, device=action_pos.device)

    def pick(arm: Tensor) -> Tensor:
        return normalize_arm_action(action_pos[rows, arm], action_quat[rows, arm], gripper[rows, arm], bounds)

    return pick(s), pick(1 - s)


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:  # [..., 4] x [..., 4] -> [..., 4], wxyz
    """Hamilton product a * b (rotate by b, then by a), broadcasting over leading dims."""
    if a.shape[-1] != 4 or b.shape[-1] != 4:
        raise ValueError(f"quat_multiply: a and b must be [..., 4], got {list(a.shape)} and {list(b.shape)}")
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def apply_deformation(
    g: Gaussians,
    d_mu: Tensor,  # [B, N, 3] translation, metres
    d_quat: Tensor,  # [B, N, 4] wxyz rotation increment (need not be unit)
) -> Gaussians:
    """Gaussians moved by (d_mu, d_quat): means + d_mu, quats = normalize(d_quat * quats); rest carried."""
    if tuple(d_mu.shape) != tuple(g.means.shape):
        raise shape_error("apply_deformation", "d_mu", str(list(g.means.shape)), d_mu)
    if tuple(d_quat.shape) != tuple(g.quats.shape):
        raise shape_error("apply_deformation", "d_quat", str(list(g.quats.shape)), d_quat)
    q = quat_multiply(d_quat, g.quats)
    return g.replace(means=g.means + d_mu, quats=q / q.norm(dim=-1, keepdim=True).clamp(min=1e-8))


@dataclass
class DeformationConfig:
    """Deformation-field settings (defaults: ManiGaussian++ upstream sizes)."""

    leader_hidden: int = 256  # leader q_s ResNet-FC width (upstream 256)
    follower_hidden: int = 512  # follower q_a ResNet-FC width (upstream 512)
    single_hidden: int = 512  # width of ManiGaussian's single field (as the follower: it sees both arms)
    blocks: int = 5  # residual blocks per field (upstream 5)
    pe_freqs: int = 6  # positional-encoding frequencies of the Gaussian mean (upstream 6)
    action_dim: int = ACTION_DIM  # per-arm action vector (normalize_arm_action)


class DeformationField(nn.Module):
    """q(theta, a, v) -> (d_mu, d_quat) per Gaussian.

    Input per point: the point feature (g.features, with gradient: the world-model losses reach the
    encoder through it), the stop-grad Gaussian parameters (quat, log scale, opacity; the mean enters
    through its positional encoding, whose first 3 terms are the normalized mean itself) and the action
    broadcast to every point. Stop-grad: the deformation must not learn to move the current Gaussians
    by editing them (only through its deltas). Log scale because scales live within one or two orders
    of magnitude above zero. The output layer is zero with bias (0, 0, 0 | 1, 0, 0, 0): the initial
    deformation is exactly the identity.
    """

    def __init__(
        self,
        feature_dim: int,
        action_dim: int,
        hidden: int,
        blocks: int,
        pe_freqs: int,
        bounds: Bounds | Tensor,
    ) -> None:
        super().__init__()
        if feature_dim < 1 or action_dim < 1:
            raise ValueError(
                f"DeformationField: need feature_dim, action_dim >= 1, got {feature_dim}, {action_dim}"
            )
        lo, hi = bounds_lo_hi(bounds, torch.zeros(()))
        self.register_buffer("bounds", torch.cat([lo, hi]), persistent=False)  # config-derived, not learned
        self.feature_dim, self.action_dim, self.pe_freqs = feature_dim, action_dim, pe_freqs
        in_dim = feature_dim + (3 + 6 * pe_freqs) + 4 + 3 + 1 + action_dim
        self.net = ResnetFC(in_dim, hidden, 7, blocks)
        with torch.no_grad():
            self.net.lin_out.weight.zero_()
            self.net.lin_out.bias.copy_(torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]))

    def forward(self, g: Gaussians, action: Tensor) -> tuple[Tensor, Tensor]:  # action [B, A]
        """(d_mu [B, N, 3] metres, d_quat [B, N, 4] unit wxyz)."""
        b, n = g.batch_size, g.num_points
        if g.features.shape[-1] != self.feature_dim:
            raise shape_error("DeformationField", "g.features", f"[{b}, {n}, {self.feature_dim}]", g.features)
        if tuple(action.shape) != (b, self.action_dim):
            raise shape_error("DeformationField", "action", f"[{b}, {self.action_dim}]", action)
        dtype = g.features.dtype
        mean = normalize_points(g.means.detach(), self.bounds.to(g.means))
        params = [
            positional_encoding(mean, self.pe_freqs),
            g.quats.detach(),
            torch.log(g.scales.detach()),
            g.opacities.detach()[..., None],
        ]
        x = torch.cat(
            [g.features] + [p.to(dtype) for p in params] + [action.to(dtype)[:, None, :].expand(b, n, -1)],
            dim=-1,
        )
        out = self.net(x)
        d_quat = out[..., 3:]
        return out[..., :3], d_quat / d_quat.norm(dim=-1, keepdim=True).clamp(min=1e-8)


class HierarchicalWorldModel(nn.Module):
    """Leader-follower world model (ManiGaussian++).

    leader  q_s(theta_t, a_s, v)              -> theta_s(t+1) = deform(theta_t)
    follower q_a(theta_s(t+1), a_s, a_a, v)   -> theta(t+1)   = deform(theta_s(t+1))
    so mu(t+1) = mu_t + d_mu_s + d_mu_a and r(t+1) = d_r_a * d_r_s * r_t. The follower reads the
    leader-moved Gaussians (their stop-grad parameters) and both actions (a_s then a_a).
    """

    def __init__(self, feature_dim: int, cfg: DeformationConfig, bounds: Bounds | Tensor) -> None:
        super().__init__()
        self.cfg = cfg
        a = cfg.action_dim
        self.leader = DeformationField(feature_dim, a, cfg.leader_hidden, cfg.blocks, cfg.pe_freqs, bounds)
        self.follower = DeformationField(
            feature_dim, 2 * a, cfg.follower_hidden, cfg.blocks, cfg.pe_freqs, bounds
        )

    def forward(
        self,
        g: Gaussians,
        a_s: Tensor,  # [B, 8] stabilizing arm's normalized action
        a_a: Tensor,  # [B, 8] acting arm's normalized action
    ) -> tuple[Gaussians, Gaussians]:
        """(leader output: the stabilizing arm's effect only, follower output: the predicted next scene)."""
        leader = apply_deformation(g, *self.leader(g, a_s))
        follower = apply_deformation(leader, *self.follower(leader, torch.cat([a_s, a_a], dim=-1)))
        return leader, follower


class SingleWorldModel(nn.Module):
    """ManiGaussian's world model: one deformation field conditioned on both arms' actions."""

    def __init__(self, feature_dim: int, cfg: DeformationConfig, bounds: Bounds | Tensor) -> None:
        super().__init__()
        self.cfg = cfg
        self.field = DeformationField(
            feature_dim, 2 * cfg.action_dim, cfg.single_hidden, cfg.blocks, cfg.pe_freqs, bounds
        )

    def forward(self, g: Gaussians, a_s: Tensor, a_a: Tensor) -> tuple[None, Gaussians]:  # a_* [B, 8]
        """(None: no leader stage, the predicted next scene)."""
        return None, apply_deformation(g, *self.field(g, torch.cat([a_s, a_a], dim=-1)))
