"""PerceiverIO bimanual policy: shapes, gradients, language masking, argmax layout, BC losses, sizes."""

from __future__ import annotations

import math

import pytest
import torch

from mgpp.errors import UserError
from mgpp.models.policy import BimanualPerceiver, PolicyConfig, local_cubes, voxel_coords
from mgpp.models.policy_output import PolicyOutput, gaussian_voxel_target, policy_losses, translation_argmax

TINY = PolicyConfig(
    im_channels=8,
    num_latents=16,
    latent_dim=32,
    arm_self_attn_layers=1,
    joint_self_attn_layers=1,
    latent_heads=2,
    latent_dim_head=8,
    cross_dim_head=8,
    final_dim=8,
    mlp_dim=32,
    rotation_bins=12,
    max_lang_tokens=10,
)
C, S, LD, L = 6, 20, 12, 7  # feature channels, voxel size, language width, language tokens


def _inputs(b: int = 2, s: int = S, c: int = C, ld: int = LD, n: int = L, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    feats = torch.randn(b, c, s, s, s, generator=g)
    lang = torch.randn(b, n, ld, generator=g)
    mask = torch.ones(b, n, dtype=torch.bool)
    mask[:, n // 2 :] = False  # second half is padding
    proprio = torch.randn(b, 2, 4, generator=g)
    return feats, lang, mask, proprio


def _tiny(s: int = S, **kw) -> BimanualPerceiver:
    torch.manual_seed(0)
    cfg = PolicyConfig(**{**TINY.__dict__, **kw})
    return BimanualPerceiver(cfg, feature_channels=C, voxel_size=s, lang_dim=LD)


def _check_shapes(out: PolicyOutput, b: int, s: int, r: int) -> None:
    assert out.trans.shape == (b, 2, s, s, s)
    assert out.rot.shape == (b, 2, 3, r)
    assert out.gripper.shape == (b, 2, 2) and out.collision.shape == (b, 2, 2)
    for t in (out.trans, out.rot, out.gripper, out.collision):
        assert torch.isfinite(t).all()


def _target(b: int, s: int, r: int, seed: int = 1) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "trans_index": torch.randint(0, s, (b, 2, 3), generator=g),
        "rot_bins": torch.randint(0, r, (b, 2, 3), generator=g),
        "gripper_open": torch.randint(0, 2, (b, 2), generator=g),
        "ignore_collisions": torch.randint(0, 2, (b, 2), generator=g),
    }


def test_shapes_tiny() -> None:
    model = _tiny()
    out = model(*_inputs())
    _check_shapes(out, 2, S, TINY.rotation_bins)
    assert not torch.allclose(out.trans[:, 0], out.trans[:, 1])  # per-arm decoders and heads differ


def test_shapes_non_trivial_size() -> None:
    """S=36 with 3^3 patches (12^3 = 1728 tokens), wider latents, a few layers, full-length language."""
    torch.manual_seed(0)
    cfg = PolicyConfig(
        patch_size=3,
        im_channels=16,
        num_latents=64,
        latent_dim=64,
        arm_self_attn_layers=2,
        joint_self_attn_layers=2,
        latent_heads=4,
        latent_dim_head=16,
        cross_heads=2,
        cross_dim_head=16,
        final_dim=16,
        mlp_dim=64,
    )
    model = BimanualPerceiver(cfg, feature_channels=32, voxel_size=36, lang_dim=384)
    out = model(*_inputs(b=1, s=36, c=32, ld=384, n=77))
    _check_shapes(out, 1, 36, 72)


def test_gradient_reaches_features_lang_and_proprio() -> None:
    model = _tiny()
    feats, lang, mask, proprio = _inputs()
    for t in (feats, lang, proprio):
        t.requires_grad_(True)
    loss, _ = policy_losses(model(feats, lang, mask, proprio), _target(2, S, TINY.rotation_bins))
    loss.backward()
    for name, t in (("features", feats), ("lang", lang), ("proprio", proprio)):
        assert t.grad is not None and torch.isfinite(t.grad).all(), name
        assert t.grad.abs().sum() > 0, name
    assert (lang.grad[~mask] == 0).all()  # padded tokens get no gradient: they are masked out
    assert (lang.grad[mask].abs().sum(-1) > 0).all()
    missing = [n for n, p in model.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert missing == []


def test_lang_mask_masks() -> None:
    model = _tiny().eval()
    feats, lang, mask, proprio = _inputs()
    with torch.no_grad():
        ref = model(feats, lang, mask, proprio)
        masked = lang.clone()
        masked[:, -1] = 100.0  # padded position
        same = model(feats, masked, mask, proprio)
        real = lang.clone()
        real[:, 0] += 1.0  # real token
        other = model(feats, real, mask, proprio)
    for name in ("trans", "rot", "gripper", "collision"):
        torch.testing.assert_close(getattr(same, name), getattr(ref, name), atol=1e-6, rtol=0)
        assert not torch.allclose(getattr(other, name), getattr(ref, name), atol=1e-5), name


def test_translation_argmax_layout() -> None:
    s = 7
    trans = torch.randn(3, 2, s, s, s) * 0.01
    want = torch.tensor([[[0, 0, 0], [6, 5, 4]], [[1, 2, 3], [3, 2, 1]], [[6, 0, 6], [0, 6, 0]]])
    for b in range(3):
        for a in range(2):
            x, y, z = want[b, a].tolist()
            trans[b, a, x, y, z] = 1.0  # [b, arm, x, y, z]
    got = translation_argmax(trans)
    assert got.dtype == torch.int64 and got.tolist() == want.tolist()
    # policy_losses must agree on the layout: a peak at the target index is an exact hit.
    out = PolicyOutput(trans * 100, torch.zeros(3, 2, 3, 4), torch.zeros(3, 2, 2), torch.zeros(3, 2, 2))
    tgt = {
        "trans_index": want,
        "rot_bins": torch.zeros(3, 2, 3, dtype=torch.int64),
        "gripper_open": torch.zeros(3, 2, dtype=torch.int64),
        "ignore_collisions": torch.zeros(3, 2, dtype=torch.int64),
    }
    loss, info = policy_losses(out, tgt)
    assert info["trans_acc"] == 1.0 and info["loss_trans"] < 1e-6
    with pytest.raises(ValueError, match=r"^translation_argmax: trans must be"):
        translation_argmax(torch.zeros(2, 7, 7, 7))


def test_losses_at_uniform_logits() -> None:
    b, s, r = 3, 5, 12
    out = PolicyOutput(
        torch.zeros(b, 2, s, s, s), torch.zeros(b, 2, 3, r), torch.zeros(b, 2, 2), torch.zeros(b, 2, 2)
    )
    loss, info = policy_losses(out, _target(b, s, r))
    # Summed over the two arms (and three rotation axes), averaged over the batch.
    assert info["loss_trans"] == pytest.approx(2 * math.log(s**3), rel=1e-5)
    assert info["loss_rot"] == pytest.approx(2 * 3 * math.log(r), rel=1e-5)
    assert info["loss_grip"] == pytest.approx(2 * math.log(2), rel=1e-5)
    assert info["loss_coll"] == pytest.approx(2 * math.log(2), rel=1e-5)
    expected = 2 * (math.log(s**3) + 3 * math.log(r) + 2 * math.log(2))
    assert float(loss) == pytest.approx(expected, rel=1e-5) and info["loss_bc"] == pytest.approx(expected)
    for key in ("trans_acc", "rot_acc", "rot_acc_all", "grip_acc", "coll_acc"):
        assert 0.0 <= info[key] <= 1.0


def test_gaussian_translation_target_and_its_loss() -> None:
    b, s, r = 2, 9, 12
    tgt = _target(b, s, r)
    ti = tgt["trans_index"]
    soft = gaussian_voxel_target(ti, s, 1.0)  # [B, 2, S, S, S]
    torch.testing.assert_close(soft.sum(dim=(2, 3, 4)), torch.ones(b, 2))
    flat_t = ti[..., 0] * s * s + ti[..., 1] * s + ti[..., 2]
    assert torch.equal(soft.flatten(2).argmax(-1), flat_t)  # peaked on the expert's voxel
    one_hot = gaussian_voxel_target(ti, s, 0.0).flatten(2)
    assert torch.equal(one_hot.argmax(-1), flat_t) and torch.equal(one_hot.sum(-1), torch.ones(b, 2))
    g = torch.Generator().manual_seed(3)
    out = PolicyOutput(
        torch.randn(b, 2, s, s, s, generator=g),
        torch.zeros(b, 2, 3, r),
        torch.zeros(b, 2, 2),
        torch.zeros(b, 2, 2),
    )
    hard = policy_losses(out, tgt)[1]["loss_trans"]
    assert policy_losses(out, tgt, trans_sigma=0.0)[1]["loss_trans"] == hard
    assert policy_losses(out, tgt, trans_sigma=1e-3)[1]["loss_trans"] == pytest.approx(hard, rel=1e-5)
    # the soft loss is smallest at logits = log(target), where it is the target's entropy (summed over arms)
    best = PolicyOutput(soft.clamp_min(1e-30).log(), out.rot, out.gripper, out.collision)
    entropy = float(-(soft * soft.clamp_min(1e-30).log()).sum(dim=(2, 3, 4)).sum(1).mean())
    at_best = policy_losses(best, tgt, trans_sigma=1.0)[1]["loss_trans"]
    assert (
        at_best == pytest.approx(entropy, rel=1e-4)
        and at_best < policy_losses(out, tgt, trans_sigma=1.0)[1]["loss_trans"]
    )
    # a near miss costs less than a far one, unlike the one-hot loss where both are equally wrong
    near, far = torch.full((b, 2, s, s, s), -20.0), torch.full((b, 2, s, s, s), -20.0)
    for i in range(b):
        for a in range(2):
            x, y, z = ti[i, a].tolist()
            near[i, a, x + 1 if x + 1 < s else x - 1, y, z] = 20.0  # one voxel off
            far[i, a, (x + 4) % s, (y + 4) % s, z] = 20.0  # 4-5 voxels off on two axes
    cost = [
        policy_losses(PolicyOutput(t, out.rot, out.gripper, out.collision), tgt, 1.0)[1]["loss_trans"]
        for t in (near, far)
    ]
    assert cost[0] < cost[1]


def test_arm_conditioning_moves_the_left_arm_with_the_right_arms_voxel_only() -> None:
    coords = voxel_coords(4)
    assert coords.shape == (3, 4, 4, 4) and coords[:, 3, 1, 2].tolist() == [0.75, 0.25, 0.5]
    feats, lang, mask, proprio = _inputs(b=2)
    assert not hasattr(_tiny(), "condition")
    fresh = _tiny(arm_conditioning=True, local_features=True).eval()
    assert "voxel_coords" not in fresh.state_dict()
    with torch.no_grad():  # the zero-initialized last layer: training starts from the unconditioned heads
        torch.testing.assert_close(
            fresh(feats, lang, mask, proprio).trans,
            _tiny(local_features=True).eval()(feats, lang, mask, proprio).trans,
        )
    model = _tiny(arm_conditioning=True, local_features=True).eval()
    torch.manual_seed(1)
    for layer in model.condition[::2]:  # as after some training
        torch.nn.init.normal_(layer.weight)
    here = torch.tensor([[[1, 2, 3], [4, 5, 6]]] * 2)
    there = here.clone()
    there[:, 0] = torch.tensor([15, 12, 9])  # the right arm's voxel moves, the left arm's does not
    with torch.no_grad():
        a, b = model(feats, lang, mask, proprio, here), model(feats, lang, mask, proprio, there)
        free = model(feats, lang, mask, proprio)  # inference: conditioned on the right arm's own peak
        peak = translation_argmax(free.trans)
        forced = model(feats, lang, mask, proprio, peak)
    assert torch.equal(a.trans[:, 0], b.trans[:, 0])  # the right arm is not conditioned on anything new
    assert (a.trans[:, 1] - b.trans[:, 1]).abs().max() > 1e-4  # the left arm reads the right arm's voxel
    assert torch.allclose(free.trans, forced.trans)
    # the left arm's loss trains the conditioning weights, the right arm's does not reach them
    model.train()
    model(feats, lang, mask, proprio, here).trans[:, 0].sum().backward()
    assert all(p.grad is None or p.grad.abs().max() == 0 for p in model.condition.parameters())
    model(feats, lang, mask, proprio, here).trans[:, 1].sum().backward()
    assert all(p.grad.abs().max() > 0 for p in model.condition.parameters())


def test_fit_single_target() -> None:
    s = 10  # 2^3 tokens, 1000 translation classes: small enough to stay fast on a busy machine
    model = _tiny(s, input_dropout=0.0, attn_dropout=0.0)
    inputs = _inputs(b=1, s=s)
    tgt = _target(1, s, TINY.rotation_bins)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _ in range(60):
        loss, info = policy_losses(model(*inputs), tgt)
        first = info if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    _, last = policy_losses(model(*inputs), tgt)
    r = TINY.rotation_bins  # at init the logits are near uniform: loss ~ sum of log(num classes)
    assert first["loss_bc"] == pytest.approx(
        2 * (math.log(s**3) + 3 * math.log(r) + 2 * math.log(2)), rel=0.05
    )
    assert last["loss_bc"] < 0.5 * first["loss_bc"]
    assert last["loss_trans"] < first["loss_trans"] - 1.0
    assert last["trans_acc"] == 1.0 and last["rot_acc"] == 1.0
    assert last["grip_acc"] == 1.0 and last["coll_acc"] == 1.0
    torch.testing.assert_close(translation_argmax(model(*inputs).trans), tgt["trans_index"])


def test_bad_inputs_name_argument() -> None:
    model = _tiny()
    feats, lang, mask, proprio = _inputs()
    cases = {
        "features": (torch.zeros(2, C, S, S, S + 1), lang, mask, proprio),
        "lang_tokens": (feats, torch.zeros(2, L, LD + 1), mask, proprio),
        "lang_mask": (feats, lang, mask.float(), proprio),
        "proprio": (feats, lang, mask, torch.zeros(2, 4)),
    }
    for name, args in cases.items():
        with pytest.raises(ValueError, match=rf"^BimanualPerceiver: {name} must be"):
            model(*args)
    with pytest.raises(ValueError, match=r"^BimanualPerceiver: features must be \[B, 6, 20, 20, 20\]"):
        model(torch.zeros(2, C + 1, S, S, S), lang, mask, proprio)
    with pytest.raises(ValueError, match="max_lang_tokens"):
        model(feats, torch.zeros(2, 11, LD), torch.ones(2, 11, dtype=torch.bool), proprio)
    with pytest.raises(ValueError, match=r"^voxel_size: must be a positive multiple of patch_size=5, got 22"):
        _tiny(s=22)
    with pytest.raises(ValueError, match="^num_latents"):
        _tiny(num_latents=15)


def test_bad_targets() -> None:
    out = PolicyOutput(
        torch.zeros(1, 2, 4, 4, 4), torch.zeros(1, 2, 3, 6), torch.zeros(1, 2, 2), torch.zeros(1, 2, 2)
    )
    good = _target(1, 4, 6)
    with pytest.raises(ValueError, match="missing 'rot_bins'"):
        policy_losses(out, {k: v for k, v in good.items() if k != "rot_bins"})
    with pytest.raises(ValueError, match=r"^target\['trans_index'\]: values must lie in 0..3"):
        policy_losses(out, {**good, "trans_index": torch.full((1, 2, 3), 4)})
    with pytest.raises(ValueError, match=r"^target\['gripper_open'\]: expected int64 \[1, 2\]"):
        policy_losses(out, {**good, "gripper_open": good["gripper_open"].float()})


def test_upstream_size_parameter_count() -> None:
    """PerAct2 sizes: 100^3 grid, 5^3 patches (20^3 tokens), 2048 x 512 latents, 6 blocks per arm + joint."""
    cfg = PolicyConfig()
    assert (cfg.patch_size, cfg.num_latents, cfg.latent_dim, cfg.arm_self_attn_layers) == (5, 2048, 512, 6)
    model = BimanualPerceiver(cfg, feature_channels=128, voxel_size=100, lang_dim=384)
    assert model.latents.shape == (2048, 512) and model.pos.shape == (20**3, 128)
    assert [len(arm) for arm in model.arm_layers] == [6, 6] and len(model.joint_layers) == 1
    d, ff = 512, 4 * 512
    attn = 2 * d + d * 3 * 512 + (512 * d + d)  # LayerNorm, q / kv (8 heads x 64), out projection
    geglu = 2 * d + (d * 2 * ff + 2 * ff) + (ff * d + d)  # LayerNorm, in (value + gate), out
    block = attn + geglu
    n_blocks = sum(isinstance(m, type(model.joint_layers[0])) for m in model.modules())
    assert n_blocks == 13 and sum(p.numel() for p in model.joint_layers[0].parameters()) == block
    total = sum(p.numel() for p in model.parameters())
    assert 13 * block < total < 13 * block + 12_000_000  # the rest: latents, cross-attn, convs, MLPs
    assert 60e6 < total < 75e6


def test_paper_config_forward_at_40() -> None:
    """Paper widths at S=40 (8^3 tokens), batch 1, full 77-token language, forward only."""
    torch.manual_seed(0)
    model = BimanualPerceiver(PolicyConfig(), feature_channels=128, voxel_size=40, lang_dim=384).eval()
    with torch.no_grad():
        out = model(*_inputs(b=1, s=40, c=128, ld=384, n=77))
    _check_shapes(out, 1, 40, 72)
    assert translation_argmax(out.trans).shape == (1, 2, 3)


def test_local_features_read_the_given_voxel_in_training_and_the_peak_at_inference() -> None:
    model = _tiny(local_features=True).eval()
    feats, lang, mask, proprio = _inputs(b=1)
    with torch.no_grad():
        free = model(feats, lang, mask, proprio)
        peak = translation_argmax(free.trans)
        at_peak = model(feats, lang, mask, proprio, peak)
        elsewhere = model(feats, lang, mask, proprio, (peak + 3) % S)
    # no index = the predicted peak: the same heads as passing the peak explicitly
    torch.testing.assert_close(free.rot, at_peak.rot)
    torch.testing.assert_close(free.gripper, at_peak.gripper)
    # another voxel changes rotation / gripper logits but not the translation heatmap
    assert not torch.allclose(free.rot, elsewhere.rot)
    torch.testing.assert_close(free.trans, elsewhere.trans)
    # without the option the index is ignored
    plain = _tiny(local_features=False).eval()
    with torch.no_grad():
        a, b = plain(feats, lang, mask, proprio, peak), plain(feats, lang, mask, proprio, (peak + 3) % S)
    torch.testing.assert_close(a.rot, b.rot)


def test_local_cubes_read_the_neighbourhood_and_zeros_beyond_the_grid() -> None:
    vol = torch.arange(2 * 3 * 6**3, dtype=torch.float32).view(2, 3, 6, 6, 6)
    idx = torch.tensor([[[2, 3, 4], [0, 0, 0]], [[5, 5, 5], [1, 2, 3]]])
    cubes = local_cubes(vol, idx, 3)  # [B, 2, C, 3, 3, 3]
    assert cubes.shape == (2, 2, 3, 3, 3, 3)
    torch.testing.assert_close(cubes[0, 0], vol[0, :, 1:4, 2:5, 3:6])
    torch.testing.assert_close(cubes[1, 1], vol[1, :, 0:3, 1:4, 2:5])
    # at a corner, the half of the cube beyond the grid is zero and the rest is the grid's
    assert (cubes[0, 1, :, 0] == 0).all() and (cubes[1, 0, :, 2] == 0).all()
    torch.testing.assert_close(cubes[0, 1, :, 1:, 1:, 1:], vol[0, :, :2, :2, :2])
    # k = 1 is the voxel itself
    torch.testing.assert_close(local_cubes(vol, idx, 1)[1, 1, :, 0, 0, 0], vol[1, :, 1, 2, 3])


def test_gripper_head_reads_proprio() -> None:
    """The current gripper state reaches the gripper logits directly (not only through attention)."""
    model = _tiny().eval()
    feats, lang, mask, proprio = _inputs(b=1)
    other = proprio.clone()
    other[..., 0] = 1.0 - other[..., 0]
    with torch.no_grad():
        a, b = model(feats, lang, mask, proprio), model(feats, lang, mask, other)
    assert not torch.allclose(a.gripper, b.gripper)


def test_local_cubes_of_a_per_arm_volume_read_each_arms_own_channels() -> None:
    vol = torch.randn(2, 2, 3, 6, 6, 6)
    idx = torch.tensor([[[2, 3, 4], [1, 1, 1]], [[4, 4, 4], [3, 2, 1]]])
    cubes = local_cubes(vol, idx, 3)
    for b in range(2):
        for a in range(2):
            x, y, z = idx[b, a].tolist()
            torch.testing.assert_close(cubes[b, a], vol[b, a, :, x - 1 : x + 2, y - 1 : y + 2, z - 1 : z + 2])
    corner = local_cubes(vol, torch.tensor([[[0, 0, 0], [5, 5, 5]]] * 2), 3)  # half beyond the grid: zeros
    assert (corner[0, 0, :, 0] == 0).all() and (corner[1, 1, :, 2] == 0).all()
    torch.testing.assert_close(corner[0, 0, :, 1:, 1:, 1:], vol[0, 0, :, :2, :2, :2])
    torch.testing.assert_close(corner[1, 1, :, :2, :2, :2], vol[1, 1, :, 4:, 4:, 4:])


def _assert_words_move_the_heatmap_without_cross_attention(policy, feats, lang, mask, proprio) -> None:
    """Cut the Perceiver's language input (projection and positions); changing a token must still move
    the translation logits, through the policy's direct word-to-voxel path alone."""
    policy.lang.weight.zero_()
    policy.lang.bias.zero_()
    policy.lang_pos.zero_()
    other = lang.clone()
    other[:, 0] += 1.0
    assert not torch.allclose(
        policy(feats, other, mask, proprio).trans, policy(feats, lang, mask, proprio).trans, atol=1e-4
    )


@pytest.mark.parametrize("arm_conditioning", [False, True])
def test_language_match_starts_as_the_plain_policy_and_cancels_what_instructions_share(
    arm_conditioning,
) -> None:
    from mgpp.models.language_match import language_contrast_logits, mean_tokens

    feats, lang, mask, proprio = _inputs()
    plain = _tiny(arm_conditioning=arm_conditioning).eval()
    contrast = _tiny(
        arm_conditioning=arm_conditioning, language_match="features", language_match_dims=4
    ).eval()
    contrast.load_state_dict(plain.state_dict(), strict=False)  # the extra layers and centre; Q zero at init
    keys = (contrast.contrast_voxel_keys, contrast.contrast_word_keys)
    with torch.no_grad():
        torch.testing.assert_close(
            contrast(feats, lang, mask, proprio).trans, plain(feats, lang, mask, proprio).trans
        )
        contrast.contrast_word_keys.weight.normal_()
        centre = torch.randn(LD)
        contrast.lang_centre.copy_(centre)
        words = language_contrast_logits(feats, lang, mask, centre, *keys)
        # against its definition, one voxel of sample 1, arm 0: <P f, Q (mean real token - centre)> / sqrt(K)
        v = contrast.contrast_voxel_keys(feats)[1, :4, 2, 0, 3]
        m = lang[1][mask[1]].mean(0)
        w = contrast.contrast_word_keys(m - centre).view(2, 4)[0]
        assert math.isclose(float(words[1, 0, 2, 0, 3]), float(w @ v) / 2.0, rel_tol=1e-4, abs_tol=1e-5)
        padded = lang.clone()
        padded[~mask] = 100.0  # padding never counts
        torch.testing.assert_close(language_contrast_logits(feats, padded, mask, centre, *keys), words)
        # an instruction at the centre adds nothing at all: no instruction-independent prior can be learned
        at_centre = mean_tokens(lang, mask)[:1]
        zero = language_contrast_logits(feats[:1], lang[:1], mask[:1], at_centre[0], *keys)
        assert zero.abs().max() < 1e-5
        # with the cross-attention's language path cut, the words still move the heatmap
        _assert_words_move_the_heatmap_without_cross_attention(contrast, feats, lang, mask, proprio)
    assert (
        "lang_centre" in contrast.state_dict()
    )  # saved with the weights: evaluation centres as training did
    contrast = _tiny(
        arm_conditioning=arm_conditioning, language_match="features", language_match_dims=4
    ).train()
    contrast.lang_centre.copy_(torch.randn(LD))
    loss, _ = policy_losses(contrast(feats, lang, mask, proprio), _target(2, S, TINY.rotation_bins))
    loss.backward()
    assert contrast.contrast_word_keys.weight.grad.abs().sum() > 0  # Q learns from zero


def test_column_colours_average_the_occupied_colours_in_the_column_below_each_voxel() -> None:
    from mgpp.models.language_match import column_colours

    grid = torch.zeros(1, 10, 6, 6, 12)
    grid[0, 3:6, 2, 3, 4], grid[0, 9, 2, 3, 4] = torch.tensor([1.0, 0.0, 0.0]), 1.0  # red at z 4
    grid[0, 3:6, 2, 3, 3], grid[0, 9, 2, 3, 3] = torch.tensor([0.0, 1.0, 0.0]), 1.0  # green under it
    grid[0, 3:6, 5, 5, 0] = 0.7  # a colour where nothing is occupied (channel 9 = 0) never counts
    col = column_colours(grid, down=3)  # each voxel sees the 3 x 3 column from 3 below up to itself
    both = torch.tensor([0.5, 0.5, 0.0, 2 / 36])
    for x, y, z in [(2, 3, 6), (3, 4, 5), (1, 2, 4)]:  # above (within 3) or diagonal neighbours
        torch.testing.assert_close(col[0, :, x, y, z], both)
    torch.testing.assert_close(col[0, :, 2, 3, 7], torch.tensor([1.0, 0.0, 0.0, 1 / 36]))  # green 4 below
    for x, y, z in [(4, 3, 5), (2, 3, 8), (2, 3, 2), (5, 5, 2)]:  # beside, too high, below, unoccupied
        assert col[0, :, x, y, z].abs().max() == 0


def test_language_match_column_matches_the_words_to_the_colours_under_each_voxel() -> None:
    from mgpp.models.language_match import column_colours, language_contrast_logits

    feats, lang, mask, proprio = _inputs()
    g = torch.Generator().manual_seed(3)
    voxels = torch.zeros(2, 10, S, S, S)
    voxels[:, 3:6] = torch.rand(2, 3, S, S, S, generator=g)
    voxels[:, 9] = (torch.rand(2, S, S, S, generator=g) < 0.2).float()
    plain = _tiny().eval()
    column = _tiny(language_match="column", language_match_dims=4, column_depth=2).eval()
    column.load_state_dict(plain.state_dict(), strict=False)
    assert column.contrast_voxel_keys.in_channels == 4  # mean RGB + occupied fraction, not the features
    with torch.no_grad():
        torch.testing.assert_close(  # Q starts at zero: the plain policy
            column(feats, lang, mask, proprio, voxels=voxels).trans, plain(feats, lang, mask, proprio).trans
        )
        column.contrast_word_keys.weight.normal_()
        column.lang_centre.copy_(torch.randn(LD))
        keys = (column.contrast_voxel_keys, column.contrast_word_keys)
        words = language_contrast_logits(column_colours(voxels, 2), lang, mask, column.lang_centre, *keys)
        out = column(feats, lang, mask, proprio, voxels=voxels).trans
        torch.testing.assert_close(out - plain(feats, lang, mask, proprio).trans, words)
        recoloured = voxels.clone()
        recoloured[:, 3:6] = 1.0 - recoloured[:, 3:6]  # the same features, other colours: other logits
        assert not torch.allclose(column(feats, lang, mask, proprio, voxels=recoloured).trans, out, atol=1e-4)
    with pytest.raises(ValueError, match="language_match 'column' needs voxels"):
        column(feats, lang, mask, proprio)
    with pytest.raises(ValueError, match="language_match 'column' needs voxels"):
        column(feats, lang, mask, proprio, voxels=voxels[:, :9])  # the grid's 10 channels, not fewer
    with pytest.raises(UserError, match="policy.language_match: 'words'"):
        _tiny(language_match="words")  # a named choice, not a number
    column.train()
    loss, _ = policy_losses(
        column(feats, lang, mask, proprio, voxels=voxels), _target(2, S, TINY.rotation_bins)
    )
    loss.backward()
    assert column.contrast_voxel_keys.weight.grad.abs().sum() > 0


def test_in_place_head_reads_each_arms_current_voxel_not_the_target() -> None:
    feats, lang, mask, proprio = _inputs(b=2)
    assert _tiny(local_features=True)(feats, lang, mask, proprio).in_place is None
    model = _tiny(in_place_head=True, local_features=True).eval()
    here = torch.tensor([[[3.2, 4.5, 6.0], [12.7, 15.1, 6.4]]] * 2)
    with pytest.raises(ValueError, match="own_position"):
        model(feats, lang, mask, proprio)
    other = torch.tensor([[[1, 2, 3], [9, 9, 9]]] * 2)
    with torch.no_grad():
        a = model(feats, lang, mask, proprio, own_position=here)
        # teacher forcing moves the gripper MLP's read, not the in-place head's
        b = model(feats, lang, mask, proprio, trans_index=other, own_position=here)
        moved = here.clone()
        moved[:, 0] += torch.tensor([4.0, 3.0, 2.0])  # the right gripper moves
        c = model(feats, lang, mask, proprio, own_position=moved)
    assert a.in_place.shape == (2, 2, 2)
    torch.testing.assert_close(a.in_place, b.in_place)
    assert not torch.equal(a.gripper, b.gripper)
    assert (a.in_place[:, 0] - c.in_place[:, 0]).abs().max() > 1e-5  # the right arm reads where it is
    torch.testing.assert_close(a.in_place[:, 1], c.in_place[:, 1])  # the left arm's does not see it
    model.train()
    out = model(feats, lang, mask, proprio, trans_index=other, own_position=here)
    target = {
        "trans_index": other,
        "rot_bins": torch.zeros(2, 2, 3, dtype=torch.long),
        "gripper_open": torch.ones(2, 2, dtype=torch.long),
        "ignore_collisions": torch.zeros(2, 2, dtype=torch.long),
    }
    with pytest.raises(ValueError, match="in_place"):
        policy_losses(out, target)
    loss, info = policy_losses(out, {**target, "in_place": torch.tensor([[1, 0], [0, 0]])})
    want = torch.nn.functional.cross_entropy(out.in_place.flatten(0, 1), torch.tensor([1, 0, 0, 0]))
    assert info["loss_in_place"] == pytest.approx(2 * float(want), rel=1e-5)  # summed over arms
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().max() > 0 for p in model.in_place.parameters())
