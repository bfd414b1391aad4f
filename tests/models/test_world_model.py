"""Gaussian world models: action normalization, quaternion algebra, leader -> follower composition."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from torch import Tensor, nn

from mgpp.geometry.cameras import invert_rigid
from mgpp.geometry.voxel import SCENE_BOUNDS
from mgpp.models.gaussians import GaussianConfig, GaussianRegressor, Gaussians, render_gaussians
from mgpp.models.world_model import (
    DeformationConfig,
    DeformationField,
    HierarchicalWorldModel,
    SingleWorldModel,
    apply_deformation,
    arm_actions_by_role,
    normalize_arm_action,
    quat_multiply,
)
from mgpp.sim.cameras import intrinsics, look_at

BOUNDS = (-0.4, -0.6, 0.78, 0.4, 0.6, 1.2)
CFG = DeformationConfig(leader_hidden=16, follower_hidden=24, single_hidden=24, blocks=2, pe_freqs=2)


def matrix(q: Tensor) -> np.ndarray:  # wxyz -> rotation matrices [..., 3, 3], independent of quat_multiply
    q = q.detach().double().numpy()
    return Rotation.from_quat(q[..., [1, 2, 3, 0]].reshape(-1, 4)).as_matrix().reshape(*q.shape[:-1], 3, 3)


def axis_quat(axis: int, deg: float) -> Tensor:  # wxyz rotation about a coordinate axis
    q = torch.zeros(4)
    q[0], q[1 + axis] = math.cos(math.radians(deg) / 2), math.sin(math.radians(deg) / 2)
    return q


def make_gaussians(b: int = 2, n: int = 64, f: int = 5, seed: int = 0) -> Gaussians:
    gen = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(BOUNDS[:3]), torch.tensor(BOUNDS[3:])
    q = torch.randn(b, n, 4, generator=gen)
    return Gaussians(
        means=lo + (hi - lo) * (0.2 + 0.6 * torch.rand(b, n, 3, generator=gen)),
        quats=q / q.norm(dim=-1, keepdim=True),
        scales=0.005 + 0.01 * torch.rand(b, n, 3, generator=gen),
        opacities=0.3 + 0.5 * torch.rand(b, n, generator=gen),
        colors=torch.rand(b, n, 3, generator=gen),
        logits=torch.randn(b, n, 3, generator=gen),
        features=torch.randn(b, n, f, generator=gen),
    )


def actions(b: int = 2, seed: int = 1) -> tuple[Tensor, Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(b, 8, generator=gen) * 2 - 1, torch.rand(b, 8, generator=gen) * 2 - 1


def perturb_(module: nn.Module, std: float = 1e-2, seed: int = 0) -> None:
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(std * torch.randn(p.shape, generator=gen))


class FixedField(nn.Module):
    """Stand-in deformation field: records what it was given, returns deltas from `fn(g, action)`."""

    def __init__(self, fn) -> None:  # noqa: ANN001
        super().__init__()
        self.fn, self.seen = fn, []

    def forward(self, g: Gaussians, action: Tensor) -> tuple[Tensor, Tensor]:
        self.seen.append((g, action))
        return self.fn(g, action)


# ---------------------------------------------------------------- actions


def test_normalize_arm_action() -> None:
    pos = torch.tensor([BOUNDS[:3], BOUNDS[3:], [0.0, 0.0, 0.99]])
    quat = torch.tensor([[0.0, 0.0, 0.0, 2.0], [0.0, 0.6, 0.0, -0.8], [0.5, 0.5, 0.5, 0.5]])  # xyzw
    a = normalize_arm_action(pos, quat, torch.tensor([1.0, 0.0, 0.7]), BOUNDS)
    assert a.shape == (3, 8)
    torch.testing.assert_close(a[0, :3], -torch.ones(3))
    torch.testing.assert_close(a[1, :3], torch.ones(3))
    torch.testing.assert_close(a[2, :3], torch.tensor([0.0, 0.0, 0.0]), atol=1e-6, rtol=0)
    torch.testing.assert_close(a[0, 3:7], torch.tensor([0.0, 0.0, 0.0, 1.0]))  # normalized
    torch.testing.assert_close(a[1, 3:7], torch.tensor([0.0, -0.6, 0.0, 0.8]))  # sign flipped to w >= 0
    torch.testing.assert_close(a[:, 7], torch.tensor([1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="quat"):
        normalize_arm_action(pos, quat[:, :3], torch.ones(3), BOUNDS)
    with pytest.raises(ValueError, match="gripper_open"):
        normalize_arm_action(pos, quat, torch.ones(3, 1), BOUNDS)
    with pytest.raises(ValueError, match="pos"):
        normalize_arm_action(pos[0], quat, torch.ones(3), BOUNDS)


def test_arm_actions_by_role_picks_the_stabilizing_arm_per_sample() -> None:
    gen = torch.Generator().manual_seed(0)
    pos = torch.rand(2, 2, 3, generator=gen) * 0.2
    quat = torch.nn.functional.normalize(torch.randn(2, 2, 4, generator=gen), dim=-1)
    grip = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    a_s, a_a = arm_actions_by_role(pos, quat, grip, torch.tensor([0, 1]), BOUNDS)
    arm = [normalize_arm_action(pos[:, i], quat[:, i], grip[:, i], BOUNDS) for i in (0, 1)]
    torch.testing.assert_close(a_s, torch.stack([arm[0][0], arm[1][1]]))
    torch.testing.assert_close(a_a, torch.stack([arm[1][0], arm[0][1]]))
    with pytest.raises(ValueError, match="stabilizing_index"):
        arm_actions_by_role(pos, quat, grip, torch.tensor([0, 2]), BOUNDS)
    with pytest.raises(ValueError, match="stabilizing_index"):
        arm_actions_by_role(pos, quat, grip, torch.tensor([0]), BOUNDS)
    with pytest.raises(ValueError, match="action_quat"):
        arm_actions_by_role(pos, quat[:, :1], grip, torch.tensor([0, 1]), BOUNDS)


# ---------------------------------------------------------------- quaternions


def test_quat_multiply_composes_rotations() -> None:
    gen = torch.Generator().manual_seed(0)
    a = torch.nn.functional.normalize(torch.randn(10, 4, generator=gen, dtype=torch.float64), dim=-1)
    b = torch.nn.functional.normalize(torch.randn(10, 4, generator=gen, dtype=torch.float64), dim=-1)
    np.testing.assert_allclose(matrix(quat_multiply(a, b)), matrix(a) @ matrix(b), atol=1e-12)
    ident = torch.tensor([1.0, 0, 0, 0], dtype=torch.float64)
    torch.testing.assert_close(quat_multiply(ident.expand(10, 4), b), b)
    with pytest.raises(ValueError, match="quat_multiply"):
        quat_multiply(a[:, :3], b)


def test_apply_deformation_moves_and_carries() -> None:
    g = make_gaussians()
    d_mu = torch.full_like(g.means, 0.01)
    d_quat = axis_quat(2, 90.0).expand_as(g.quats)
    h = apply_deformation(g, d_mu, d_quat)
    torch.testing.assert_close(h.means, g.means + 0.01)
    np.testing.assert_allclose(matrix(h.quats), matrix(d_quat) @ matrix(g.quats), atol=1e-5)
    for name in ("scales", "opacities", "colors", "logits", "features"):
        assert getattr(h, name) is getattr(g, name)
    with pytest.raises(ValueError, match="d_mu"):
        apply_deformation(g, d_mu[:, :3], d_quat)
    with pytest.raises(ValueError, match="d_quat"):
        apply_deformation(g, d_mu, d_quat[..., :3])


# ---------------------------------------------------------------- world models


def test_hierarchical_composition_with_hand_set_deltas() -> None:
    g = make_gaussians()
    a_s, a_a = actions()
    q_z, q_x = axis_quat(2, 90.0), axis_quat(0, 90.0)
    wm = HierarchicalWorldModel(5, CFG, BOUNDS)
    wm.leader = FixedField(
        lambda g, a: (torch.tensor([0.01, 0, 0]).expand_as(g.means), q_z.expand_as(g.quats))
    )
    wm.follower = FixedField(
        lambda g, a: (torch.tensor([0, 0.02, 0]).expand_as(g.means), q_x.expand_as(g.quats))
    )
    leader, follower = wm(g, a_s, a_a)
    torch.testing.assert_close(leader.means, g.means + torch.tensor([0.01, 0, 0]))
    torch.testing.assert_close(follower.means, g.means + torch.tensor([0.01, 0.02, 0]))  # mu + both deltas
    # rotations in order: first the leader's, then the follower's on top
    np.testing.assert_allclose(matrix(leader.quats), matrix(q_z) @ matrix(g.quats), atol=1e-5)
    np.testing.assert_allclose(matrix(follower.quats), matrix(q_x) @ matrix(q_z) @ matrix(g.quats), atol=1e-5)
    # who saw what: the leader the current scene and a_s; the follower the leader's output and both actions
    (g_l, act_l), (g_f, act_f) = wm.leader.seen[0], wm.follower.seen[0]
    assert g_l is g and g_f is leader
    torch.testing.assert_close(act_l, a_s)
    torch.testing.assert_close(act_f, torch.cat([a_s, a_a], dim=-1))
    for name in ("scales", "opacities", "colors", "logits", "features"):
        assert getattr(follower, name) is getattr(g, name)


def test_follower_delta_is_computed_from_the_leader_moved_scene() -> None:
    g = make_gaussians()
    a_s, a_a = actions()
    ident = torch.tensor([1.0, 0, 0, 0])
    wm = HierarchicalWorldModel(5, CFG, BOUNDS)
    wm.leader = FixedField(
        lambda g, a: (torch.tensor([0.05, 0, 0]).expand_as(g.means), ident.expand_as(g.quats))
    )
    # A follower whose delta depends on where the points are: half their x coordinate, along y.
    wm.follower = FixedField(
        lambda g, a: (
            torch.stack([0 * g.means[..., 0], 0.5 * g.means[..., 0], 0 * g.means[..., 0]], -1),
            ident.expand_as(g.quats),
        )
    )
    _, follower = wm(g, a_s, a_a)
    x_after_leader = g.means[..., 0] + 0.05
    torch.testing.assert_close(follower.means[..., 0], x_after_leader)
    torch.testing.assert_close(follower.means[..., 1], g.means[..., 1] + 0.5 * x_after_leader)


def test_real_follower_reads_the_leader_output() -> None:
    g = make_gaussians()
    a_s, a_a = actions()
    wm = HierarchicalWorldModel(5, CFG, BOUNDS)
    perturb_(wm)
    seen = []
    wm.follower.register_forward_pre_hook(lambda mod, args: seen.append(args))
    leader, follower = wm(g, a_s, a_a)
    assert seen[0][0] is leader and not torch.allclose(leader.means, g.means)
    torch.testing.assert_close(seen[0][1], torch.cat([a_s, a_a], -1))
    # The leader only sees the stabilizing arm: changing the acting arm's action moves only the follower.
    leader2, follower2 = wm(g, a_s, -a_a)
    torch.testing.assert_close(leader2.means, leader.means)
    assert not torch.allclose(follower2.means, follower.means)


@pytest.mark.parametrize("model_cls", [HierarchicalWorldModel, SingleWorldModel])
def test_world_models_start_as_the_identity(model_cls: type[nn.Module]) -> None:
    g = make_gaussians()
    leader, nxt = model_cls(5, CFG, BOUNDS)(g, *actions())
    outs = [nxt] if leader is None else [leader, nxt]
    assert (leader is None) == (model_cls is SingleWorldModel)
    for out in outs:
        torch.testing.assert_close(out.means, g.means)
        torch.testing.assert_close(out.quats, g.quats)
        assert out.colors is g.colors and out.logits is g.logits


def test_single_world_model_conditions_on_both_arms() -> None:
    g = make_gaussians()
    a_s, a_a = actions()
    wm = SingleWorldModel(5, CFG, BOUNDS)
    perturb_(wm)
    _, n1 = wm(g, a_s, a_a)
    _, n2 = wm(g, a_s, -a_a)
    _, n3 = wm(g, -a_s, a_a)
    assert not torch.allclose(n1.means, n2.means) and not torch.allclose(n1.means, n3.means)


def test_deformation_field_stop_grads_the_gaussian_parameters() -> None:
    g = make_gaussians(b=1, n=16)
    g = g.replace(means=g.means.clone().requires_grad_(), features=g.features.clone().requires_grad_())
    field = DeformationField(5, 8, 16, 2, 2, BOUNDS)
    perturb_(field)
    d_mu, d_quat = field(g, actions(1)[0])
    assert d_mu.shape == (1, 16, 3) and d_quat.shape == (1, 16, 4)
    torch.testing.assert_close(d_quat.norm(dim=-1), torch.ones(1, 16))
    (d_mu.sum() + d_quat.sum()).backward()
    assert g.means.grad is None  # params enter detached
    assert g.features.grad is not None and g.features.grad.abs().sum() > 0  # features carry gradient


def test_deformation_field_rejects_bad_inputs() -> None:
    g = make_gaussians()
    field = DeformationField(5, 8, 16, 2, 2, BOUNDS)
    with pytest.raises(ValueError, match="action"):
        field(g, torch.zeros(2, 7))
    with pytest.raises(ValueError, match="action"):
        field(g, torch.zeros(1, 8))
    with pytest.raises(ValueError, match="features"):
        field(g.replace(features=torch.zeros(2, 64, 4)), torch.zeros(2, 8))
    wm = HierarchicalWorldModel(5, CFG, BOUNDS)
    with pytest.raises(ValueError, match="action"):
        wm(g, torch.zeros(2, 8), torch.zeros(2, 16))


def test_prediction_loss_reaches_the_feature_volume() -> None:
    # Volume -> regressor -> leader -> follower -> render -> loss: gradients reach the volume (the
    # encoder the policy shares) and both deformation fields.
    gen = torch.Generator().manual_seed(0)
    b, n, c = 1, 600, 4
    lo, hi = torch.tensor(SCENE_BOUNDS[:3]), torch.tensor(SCENE_BOUNDS[3:])
    anchors = torch.stack(
        [-0.3 + 0.6 * torch.rand(b, n, generator=gen), -0.4 + 0.8 * torch.rand(b, n, generator=gen),
         0.8 + 0.1 * torch.rand(b, n, generator=gen)], -1,
    )  # fmt: skip
    assert bool(((anchors > lo) & (anchors < hi)).all())
    reg = GaussianRegressor(GaussianConfig(hidden=16, blocks=1, pe_freqs=2), c, num_classes=3)
    wm = HierarchicalWorldModel(c, CFG, SCENE_BOUNDS)
    perturb_(reg)
    perturb_(wm, seed=1)
    vol = torch.randn(b, c, 6, 6, 6, requires_grad=True)
    g = reg(vol, anchors, SCENE_BOUNDS)
    leader, follower = wm(g, *actions(b))
    vm = invert_rigid(
        torch.from_numpy(look_at(np.array([1.15, 0.0, 1.45]), np.array([-0.05, 0.0, 0.85])))
    ).float()[None, None]
    K = torch.tensor(intrinsics(50.0, 32, 32), dtype=torch.float32)[None, None]
    out = render_gaussians(follower, vm, K, 32, 32)
    target = torch.rand(out["rgb"].shape, generator=gen)
    loss = (out["rgb"] - target).square().mean() + out["logits"].square().mean()
    loss.backward()
    assert vol.grad is not None and torch.isfinite(vol.grad).all() and vol.grad.abs().sum() > 0
    for name, field in (("leader", wm.leader), ("follower", wm.follower)):
        grad = field.net.lin_out.weight.grad
        assert grad is not None and grad.abs().sum() > 0, name
