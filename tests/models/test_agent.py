"""The assembled agent on real samples: every method's branches, a tiny overfit, L_Pred gradients, decoding."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from mgpp.data.samples import SampleDataset, build_samples, collate
from mgpp.eval.rollout import observation_batch
from mgpp.geometry.voxel import SCENE_BOUNDS
from mgpp.models.configuration_mgpp import METHODS, AgentConfig, make_config
from mgpp.models.inputs import build_inputs
from mgpp.models.language import LanguageEncoder
from mgpp.models.modeling_mgpp import MGPPAgent
from mgpp.sim.types import ARMS, CAMERAS
from mgpp.train.trainer import param_groups

ROOT = Path(__file__).resolve().parents[2]

# which info keys each method must (and must not) produce
EXPECTED = {
    "peract2": ({"loss_bc"}, {"loss_recon", "loss_task", "loss_pred"}),
    "gs": ({"loss_recon"}, {"loss_task", "loss_pred"}),
    "manigaussian": ({"loss_recon", "loss_pred_next"}, {"loss_task", "loss_pred_leader", "loss_pred_labels"}),
    "task_gs": ({"loss_recon", "loss_task", "loss_pred_labels"}, {"loss_pred_leader"}),
    "mgpp": ({"loss_recon", "loss_task", "loss_pred_leader", "loss_pred_labels"}, set()),
}


@pytest.fixture(scope="module")
def language():
    return LanguageEncoder(max_tokens=16)


@pytest.fixture(scope="module")
def dataset(tiny_dataset):
    return SampleDataset(build_samples(tiny_dataset, CAMERAS), CAMERAS)


def _inputs(dataset, cfg: AgentConfig, language, rows=(3,)) -> dict:
    ds = SampleDataset(dataset.index, CAMERAS, voxel_size=cfg.inputs.voxel_size)
    return build_inputs(collate([ds[i] for i in rows]), cfg.inputs, language)


@pytest.mark.parametrize("method", METHODS)
def test_each_method_at_the_cpu_preset_runs_a_step_with_its_own_losses(method, dataset, language):
    cfg = make_config(method, "cpu")
    cfg.loss.pred_warmup_steps = cfg.loss.task_warmup_steps = 0
    agent = MGPPAgent(cfg)
    batch = _inputs(dataset, cfg, language)
    loss, info = agent(batch, step=0)
    loss.backward()
    assert torch.isfinite(loss)
    must, must_not = EXPECTED[method]
    assert must <= set(info), (method, sorted(info))
    assert not (must_not & set(info)), (method, sorted(info))
    out = agent.scene(batch)
    s = cfg.inputs.voxel_size
    assert out["policy"].trans.shape == (1, 2, s, s, s)
    assert out["policy"].rot.shape == (1, 2, 3, 72)
    if method == "peract2":
        assert agent.regressor is None and "gaussians" not in out
        return
    g = out["gaussians"]
    assert g.means.shape == (1, cfg.gaussians.num_points, 3)
    assert (g.logits is not None) == cfg.spec.instance_logits
    if cfg.spec.instance_logits:
        assert g.logits.shape[-1] == 4  # background, stabilizing arm, acting arm, task objects
    assert ("next" in out) == (cfg.spec.world_model != "none")
    assert (out.get("leader") is not None) == (cfg.spec.world_model == "hierarchical")


@pytest.mark.slow
def test_paper_preset_builds_and_runs_one_step_on_cpu(dataset, language):
    cfg = make_config("mgpp", "paper")
    cfg.loss.pred_warmup_steps = cfg.loss.task_warmup_steps = 0
    agent = MGPPAgent(cfg)
    assert cfg.inputs.voxel_size == 100 and cfg.policy.num_latents == 2048 and cfg.policy.latent_dim == 512
    batch = _inputs(dataset, cfg, language)
    loss, info = agent(batch, step=0)
    loss.backward()
    assert torch.isfinite(loss) and "loss_pred_leader" in info
    assert all(p.grad is not None for p in agent.encoder.parameters())


def test_config_round_trips_through_json():
    import json

    cfg = make_config("task_gs", "cpu", seed=3)
    back = AgentConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        make_config("nope")
    with pytest.raises(ValueError, match="unknown config keys"):
        AgentConfig.from_dict({**cfg.to_dict(), "extra_field": 1})
    # decoding left the network's config: released configs that hold its settings still load (the
    # decoder reads them: mgpp.models.decoding.recommended_decoding)
    legacy = cfg.to_dict()
    legacy["policy"] = {
        **legacy["policy"],
        "keep_arm_order": 0.1,
        "avoid_noop": True,
        "min_arm_separation": 0.0,
    }
    assert AgentConfig.from_dict(legacy) == cfg
    for name in ("checkpoints/dual_push_mgpp", "checkpoints/multitask_mgpp", "checkpoints/lift_tray_mgpp"):
        AgentConfig.from_dict(json.loads((ROOT / name / "config.json").read_text())["agent"])
    # lang_contrast / lang_contrast_column are now named choices; the released ones read as "column"
    released = json.loads((ROOT / "checkpoints/dual_push_mgpp/config.json").read_text())["agent"]
    policy = AgentConfig.from_dict(released).policy
    assert (policy.language_match, policy.language_match_dims, policy.column_depth) == ("column", 16, 8)
    # a retired option that is off loads; one that is on is refused in one line
    off = {**cfg.to_dict()["policy"], "lang_film": False, "refine_factor": 0, "local_patch": 1}
    assert AgentConfig.from_dict({**cfg.to_dict(), "policy": off}) == cfg
    for key, on in (("lang_film", True), ("refine_factor", 2), ("own_gripper", True)):
        with pytest.raises(ValueError, match=f"{key}={on!r} is an option this version no longer has"):
            AgentConfig.from_dict({**cfg.to_dict(), "policy": {**cfg.to_dict()["policy"], key: on}})


def _evaluate(agent: MGPPAgent, batch: dict) -> tuple[float, float, float]:
    """(translation accuracy over all samples and arms, photometric loss and instance cross-entropy over
    all six cameras)."""
    from mgpp.models.losses import instance_loss, photometric_loss
    from mgpp.models.policy_output import translation_argmax

    agent.eval()
    with torch.no_grad():
        out = agent.scene(batch)
        acc = (
            (translation_argmax(out["policy"].trans) == batch["target"]["trans_index"]).all(-1).float().mean()
        )
        views = torch.arange(len(CAMERAS)).expand(len(batch["instruction"]), -1)
        t = agent.target_views(batch["obs"], views)
        r = agent.render_views(out["gaussians"], t)
        recon = photometric_loss(r["rgb"], t["rgb"])
        task = instance_loss(r["logits"], t["labels"])
    agent.train()
    return float(acc), float(recon), float(task)


def test_tiny_mgpp_overfits_a_few_samples(dataset, language, tiny_config):
    """A few hundred LAMB steps on 4 fixed samples: translation accuracy rises, the render loss falls."""
    from pytorch_optimizer import Lamb

    cfg = tiny_config("mgpp")
    agent = MGPPAgent(cfg)
    n = len(dataset)
    batch = _inputs(dataset, cfg, language, rows=(0, n // 3, 2 * n // 3, n - 1))
    acc0, recon0, task0 = _evaluate(agent, batch)
    opt = Lamb(param_groups(agent), lr=3e-3, weight_decay=1e-6)
    for step in range(250):
        loss, info = agent(batch, step=step)
        opt.zero_grad()
        loss.backward()
        opt.step()
    acc1, recon1, task1 = _evaluate(agent, batch)
    assert acc0 <= 0.25 and acc1 >= 0.75, (acc0, acc1)
    assert recon1 < 0.7 * recon0, (recon0, recon1)
    assert task1 < task0, (task0, task1)  # the instance maps improve too
    assert "loss_pred_leader" in info


def test_prediction_loss_reaches_the_encoder(dataset, language, tiny_config):
    """Gradients of L_Pred alone (no L_BC, L_Recon, L_Task) reach the 3D encoder the policy reads."""
    from mgpp.train.trainer import TrainConfig, make_optimizer

    cfg = tiny_config("mgpp")
    agent = MGPPAgent(cfg)
    batch = _inputs(dataset, cfg, language)
    # one step of the trainer's optimizer moves the zero-initialized output layers off zero (a much larger
    # step, e.g. LAMB at lr 1e-2, put every Gaussian at the 5 cm scale cap and left no gradient to flow back)
    opt = make_optimizer(agent, TrainConfig(lr=1e-3))
    loss, _ = agent(batch, step=10)
    loss.backward()
    opt.step()
    agent.zero_grad()
    v = agent.encode(batch)
    g = agent.gaussians(v, batch, agent._generator(11))
    views = agent._views(batch, agent._generator(11))
    l_pred, info = agent._prediction_loss(g, batch, views, agent.target_views(batch["obs"], views))
    l_pred.backward()
    enc = [p.grad for p in agent.encoder.parameters()]
    assert all(gr is not None for gr in enc)
    assert sum(float(gr.abs().sum()) for gr in enc) > 0
    assert all(p.grad is None for p in agent.policy.parameters())  # L_Pred does not touch the policy head
    wm = [p.grad for p in agent.world_model.parameters()]
    assert sum(float(gr.abs().sum()) for gr in wm if gr is not None) > 0


def test_the_decoder_gives_executor_actions_from_a_live_observation(language, tiny_config):
    from mgpp.models.decoding import Decoder
    from mgpp.sim.env import BimanualEnv
    from mgpp.sim.executor import check_action

    cfg = tiny_config("mgpp")
    agent = MGPPAgent(cfg).eval()
    env = BimanualEnv("bimanual_lift_tray", resolution=32, cameras=list(CAMERAS))
    try:
        obs = env.reset(seed=5)
        batch = build_inputs(observation_batch(obs, env.instruction(), 0, CAMERAS), cfg.inputs, language)
        (action,) = Decoder()(agent, batch)
        assert set(action.arms) == set(ARMS)
        lo, hi = np.array(SCENE_BOUNDS[:3]), np.array(SCENE_BOUNDS[3:])
        for a in action.arms.values():
            assert np.all(a.pos >= lo) and np.all(a.pos <= hi)
            assert abs(np.linalg.norm(a.quat) - 1) < 1e-6
            assert a.gripper_open in (0.0, 1.0) and a.ignore_collisions in (0.0, 1.0)
        assert check_action(action) is None  # the executor's own acceptance check: shapes, finite, workspace
        result = env.step(action)
        # an untrained policy may aim at a pose no arm reaches; that is the only failure it may cause
        assert result.error is None or result.error.startswith("unreachable: "), result.error
    finally:
        env.close()


def test_zero_initialized_and_1d_tensors_skip_lambs_trust_ratio(tiny_config):
    """A zero-initialized head under a trust ratio ||w||/||update|| barely moves; it must take Adam steps."""
    agent = MGPPAgent(tiny_config("mgpp"))
    adapt, plain = param_groups(agent)
    assert plain["adam"] is True and "adam" not in adapt
    ids = {id(p) for p in plain["params"]}
    heads = [agent.regressor.net.lin_out.weight, agent.world_model.leader.net.lin_out.weight]
    zero = [p for p in agent.parameters() if p.dim() > 1 and not p.abs().max() > 0]
    assert zero and all(id(p) in ids for p in zero)  # e.g. the Gaussian head's weight
    assert all(p.dim() > 1 and p.abs().max() > 0 for p in adapt["params"])
    assert len(adapt["params"]) + len(plain["params"]) == len(list(agent.parameters()))
    assert all(id(w) in ids for w in heads)  # the Gaussian head and the leader's deformation head


def test_border_voxels_decode_inside_the_executor_workspace():
    from mgpp.models.decoding import decode_actions
    from mgpp.models.policy_output import PolicyOutput
    from mgpp.sim.executor import WORKSPACE_BOUNDS, check_action

    cfg = make_config("peract2", "cpu")
    S, R = cfg.inputs.voxel_size, cfg.policy.rotation_bins
    trans = torch.zeros(3, 2, S, S, S)
    trans[0, :, 0, 0, 0] = 1  # the grid's lowest corner: 2 cm below and beside the workspace
    trans[1, :, S - 1, S - 1, S - 1] = 1  # the highest corner
    trans[2, :, S // 2, S // 2, 1] = 1  # z-index 1: 0.8007 m at 50^3, under the 0.805 m floor
    rot = torch.zeros(3, 2, 3, R)
    rot[..., R // 2] = 1
    out = PolicyOutput(trans, rot, torch.zeros(3, 2, 2), torch.zeros(3, 2, 2))
    lo, hi = np.array(WORKSPACE_BOUNDS[:3]), np.array(WORKSPACE_BOUNDS[3:])
    for action in decode_actions(out, cfg):
        assert check_action(action) is None
        for a in action.arms.values():
            assert (a.pos >= lo).all() and (a.pos <= hi).all()
    middle = decode_actions(out, cfg)[2].arms["right"].pos
    assert middle[2] == pytest.approx(WORKSPACE_BOUNDS[2])  # clipped up to the floor, x and y untouched


def test_the_agents_decoder_round_trips_discretized_expert_actions():
    """decode_actions (what select_action returns) on one-hot heads at an action's own bins gives back that
    action to within half a voxel and the Euler bins' quantization: the decoder the agent really uses."""
    from scipy.spatial.transform import Rotation

    from mgpp.geometry.discretize import continuous_arm, discretize_arm
    from mgpp.models.decoding import decode_actions
    from mgpp.models.policy_output import PolicyOutput
    from mgpp.sim.executor import WORKSPACE_BOUNDS
    from mgpp.sim.types import ArmAction

    cfg = make_config("mgpp", "cpu")
    S, R, bounds = cfg.inputs.voxel_size, cfg.policy.rotation_bins, cfg.inputs.bounds
    rng = np.random.default_rng(0)
    lo, hi = np.array(WORKSPACE_BOUNDS[:3]), np.array(WORKSPACE_BOUNDS[3:])
    B = 16
    truth = [[ArmAction(rng.uniform(lo, hi), Rotation.random(random_state=rng.integers(1 << 30)).as_quat(),
                        float(rng.integers(2)), float(rng.integers(2))) for _ in ARMS] for _ in range(B)]  # fmt: skip
    trans, rot = torch.zeros(B, 2, S, S, S), torch.zeros(B, 2, 3, R)
    grip, coll = torch.zeros(B, 2, 2), torch.zeros(B, 2, 2)
    for b in range(B):
        for j, a in enumerate(truth[b]):
            d = discretize_arm(a, bounds, S)
            trans[b, j, d.trans_index[0], d.trans_index[1], d.trans_index[2]] = 1
            rot[b, j, torch.arange(3), torch.as_tensor(d.rot_bins)] = 1
            grip[b, j, d.gripper_open] = 1
            coll[b, j, d.ignore_collisions] = 1
    half_voxel = (np.array(bounds[3:]) - np.array(bounds[:3])) / S / 2
    for b, action in enumerate(decode_actions(PolicyOutput(trans, rot, grip, coll), cfg)):
        for j, arm in enumerate(ARMS):
            a, got = truth[b][j], action.arms[arm]
            want = continuous_arm(discretize_arm(a, bounds, S), bounds, S)
            assert np.allclose(got.pos, np.clip(want.pos, lo, hi)) and np.allclose(got.quat, want.quat)
            assert np.all(np.abs(got.pos - a.pos) <= half_voxel + 1e-9)
            angle = (Rotation.from_quat(got.quat).inv() * Rotation.from_quat(a.quat)).magnitude()
            assert np.degrees(angle) <= 3 * 2.5 + 1e-6  # at most half a 5-degree bin on each Euler axis
            assert (got.gripper_open, got.ignore_collisions) == (a.gripper_open, a.ignore_collisions)


def test_anchor_colours_start_at_the_pixels_and_the_learned_background_fills_the_rest(
    dataset, language, tiny_config
):
    import copy

    base = tiny_config("gs")
    cfg = copy.deepcopy(base)
    cfg.gaussians.anchor_colour, cfg.render.learned_background = True, 8
    batch = _inputs(dataset, cfg, language, rows=(0, 5))
    plain, agent = MGPPAgent(base).eval(), MGPPAgent(cfg).eval()
    assert plain.background is None and agent.background.shape == (len(CAMERAS), 3, 8, 8)
    with torch.no_grad():
        v = agent.encode(batch)
        g = agent.gaussians(v, batch)
        # at init each Gaussian has its anchor pixel's colour (the head's colour output starts at zero)
        front = CAMERAS.index("front")
        one = {k: batch["obs"]["front"][k][:1] for k in batch["obs"]["front"]}
        view = agent.camera_view(one, "front")
        assert view["camera_index"].tolist() == [[front]]
        r_colour = agent.render_views(g.select(0), view)
        r_grey = plain.render_views(plain.gaussians(plain.encode(batch), batch).select(0), view)
        covered = r_colour["alpha"][..., 0] > 0.5  # where the Gaussians sit (same anchors, same opacity)
        err = lambda r: float((r["rgb"] - view["rgb"]).square()[covered].mean())  # noqa: E731
        assert covered.any() and err(r_colour) < 0.5 * err(r_grey), (err(r_colour), err(r_grey))
        # the learned background shows where no Gaussian covers a pixel, only for a named camera
        agent.background.fill_(1.0)
        r = agent.render_views(g.select(0), view)
        empty = r["alpha"][..., 0] < 1e-3
        assert empty.any() and torch.allclose(r["rgb"][empty], torch.ones(3), atol=1e-5)
        unnamed = agent.render_views(g.select(0), agent.camera_view(one))
        assert torch.allclose(unnamed["rgb"][empty], torch.zeros(3), atol=1e-5)  # the constant background
    agent.train()
    agent.background.data.fill_(0.0)
    loss, _ = agent(batch, step=0)
    loss.backward()
    assert agent.background.grad is not None and agent.background.grad.abs().sum() > 0  # L_Recon reaches it


def test_render_eps2d_lets_pixel_aligned_gaussians_render_their_anchor_camera_sharply(
    dataset, language, tiny_config
):
    import copy

    from mgpp.train.validation import _inbounds, _psnr

    sharp = tiny_config("gs")
    sharp.gaussians.anchor_colour = True
    sharp.gaussians.num_points = 1024  # more than the front view's in-bounds pixels
    sharp.gaussians.init_scale, sharp.gaussians.init_opacity = 0.001, 0.99
    sharp.render.eps2d = 0.03
    wide = copy.deepcopy(sharp)
    wide.render.eps2d = 0.3  # 3DGS's low-pass: each splat spreads over its neighbours' pixels
    batch = _inputs(dataset, sharp, language, rows=(0,))
    agents = [MGPPAgent(c).eval() for c in (sharp, wide)]
    agents[1].load_state_dict(agents[0].state_dict())
    one = {k: batch["obs"]["front"][k][:1] for k in batch["obs"]["front"]}
    mask = _inbounds(batch["obs"]["front"], 0, sharp.inputs.bounds)
    with torch.no_grad():
        psnr = []
        for agent in agents:
            view = agent.camera_view(one, "front")
            g = agent.gaussians(agent.encode(batch), batch)
            psnr.append(_psnr(agent.render_views(g.select(0), view)["rgb"][0, 0], view["rgb"][0, 0], mask))
    assert psnr[0] > 30 and psnr[0] > psnr[1] + 5, psnr  # at init: the anchors' own colours, one splat each
    with pytest.raises(ValueError, match=r"render.eps2d must be > 0"):
        AgentConfig.from_dict({**sharp.to_dict(), "render": {**sharp.to_dict()["render"], "eps2d": 0.0}})


def test_beyond_bounds_ignore_and_empty_do_not_read_the_images_beyond_the_scene_bounds(
    dataset, language, tiny_config
):
    import copy

    from mgpp.geometry.pointcloud import pixels_in_bounds

    plain = tiny_config("mgpp")
    configs = {}
    for mode in ("score", "ignore", "empty"):
        configs[mode] = copy.deepcopy(plain)
        configs[mode].render.beyond_bounds = mode
    batch = _inputs(dataset, plain, language, rows=(0, 5))
    repainted = copy.deepcopy(batch)  # the images beyond the bounds repainted; the inputs are built already
    for key in ("obs", "next_obs"):
        for name, f in repainted[key].items():
            out = ~pixels_in_bounds(f["depth"], f["intrinsics"], f["extrinsics"], plain.inputs.bounds)
            assert (~out).any() and (out.any() or name.startswith("wrist")), name  # wrists see only the table
            f["rgb"][out] = 255 - f["rgb"][out]
    terms = ("loss_recon", "loss_pred_next", "loss_pred_leader")
    losses = {}
    for mode, cfg in configs.items():
        agent = MGPPAgent(cfg).eval()
        with torch.no_grad():
            a, b = agent(batch, step=10)[1], agent(repainted, step=10)[1]  # past the tiny L_Pred warm-up
        for term in terms:
            assert (a[term] == pytest.approx(b[term], rel=1e-6)) == (mode != "score"), (mode, term)
        losses[mode] = a
    # "empty" still scores those pixels (against the black background), "ignore" does not
    assert all(losses["empty"][t] != pytest.approx(losses["ignore"][t], rel=1e-3) for t in terms)
    with pytest.raises(ValueError, match="unknown render.beyond_bounds 'mask'"):
        AgentConfig.from_dict(
            {**plain.to_dict(), "render": {**plain.to_dict()["render"], "beyond_bounds": "mask"}}
        )
    with pytest.raises(ValueError, match="leaves nothing for render.learned_background"):
        render = {**plain.to_dict()["render"], "beyond_bounds": "empty", "learned_background": 8}
        AgentConfig.from_dict({**plain.to_dict(), "render": render})


@pytest.mark.parametrize("option", ["plain", "arm_conditioning"])
def test_the_decoder_on_a_real_policy_decodes_a_repeated_noop_again_outside_each_arms_cube(
    dataset, language, tiny_config, option
):
    """The Decoder's no-op repair on a real network: with arm_conditioning the left arm's heatmap is read
    again for the right arm's new voxel (tests/models/test_decoding.py covers every repair's logic)."""
    from dataclasses import replace

    from mgpp.geometry.voxel import voxel_to_world, world_to_voxel
    from mgpp.models.decoding import Decoder, DecodingConfig
    from mgpp.models.policy_output import translation_coords, unravel_voxel

    cfg = tiny_config("peract2")
    extra = {"arm_conditioning": True} if option == "arm_conditioning" else {}
    cfg.policy = replace(cfg.policy, input_dropout=0.0, attn_dropout=0.0, **extra)
    agent = MGPPAgent(cfg).eval()
    if option == "arm_conditioning":  # its last layer starts at zero: give the right arm's voxel a say
        torch.manual_seed(0)
        for p in agent.policy.condition.parameters():
            p.data.normal_(0.0, 0.5)
    batch = _inputs(dataset, cfg, language)
    S, bounds = cfg.inputs.voxel_size, cfg.inputs.bounds

    def voxels(action) -> torch.Tensor:
        return world_to_voxel(torch.tensor(np.array([action.arms[a].pos for a in ARMS])).float(), bounds, S)

    with torch.no_grad():
        v = agent.encode(batch)
        out = agent.act(v, batch)
        peak = translation_coords(out).floor().long()
        # both arms already at their decoded voxel's centre with the decoded gripper state: a no-op
        batch["pose"]["pos"] = voxel_to_world(peak, bounds, S).float()
        batch["proprio"][..., 0] = out.gripper.argmax(-1).float()
        plain = Decoder(DecodingConfig(avoid_repeated_noop=False))
        for _ in range(2):  # off: the no-op, every time (the workspace clip may move a border voxel by one)
            assert (voxels(plain(agent, batch)[0]) - peak[0]).abs().max() <= 1
        decoder = Decoder()
        first = decoder(agent, batch)[0]
        assert (voxels(first) - peak[0]).abs().max() <= 1  # the first no-op is kept
        moved = voxels(decoder(agent, batch)[0])  # the second in a row is decoded again
        assert decoder.repairs["avoid_repeated_noop"] == 1
        assert ((moved - peak[0]).abs().amax(-1) > 1).all()  # both arms leave their cube
        stay = lambda j: (unravel_voxel(torch.arange(S**3), S) - peak[0, j]).abs().amax(-1) <= 1  # noqa: E731
        right = out.trans[0, 0].flatten().masked_fill(stay(0), -1e9).argmax()
        assert moved[0].tolist() == unravel_voxel(right, S).tolist()  # the right arm's best outside it
        # the left arm's, from its heatmap given the right arm's new voxel
        index = torch.stack([unravel_voxel(right, S), peak[0, 1]])[None]
        left = agent.act(v, batch, index).trans[0, 1].flatten().masked_fill(stay(1), -1e9).argmax()
        assert moved[1].tolist() == unravel_voxel(left, S).tolist()
        if option == "arm_conditioning":  # the re-read heatmap is not the first one
            assert not torch.equal(agent.act(v, batch, index).trans[0, 1], out.trans[0, 1])
        assert (voxels(decoder(agent, batch)[0]) - peak[0]).abs().max() <= 1  # moved: a first no-op again


def test_in_place_head_keeps_the_arm_it_calls_in_place_at_its_actual_pose(dataset, language, tiny_config):
    from dataclasses import replace

    from mgpp.models.decoding import Decoder

    cfg = tiny_config("peract2")
    cfg.policy = replace(cfg.policy, input_dropout=0.0, attn_dropout=0.0, in_place_head=True)
    agent = MGPPAgent(cfg).eval()
    batch = _inputs(dataset, cfg, language)
    with torch.no_grad():
        for arm, (moves, stays) in enumerate([(-9.0, 9.0), (9.0, -9.0)]):  # the right arm "in place"
            head = agent.policy.in_place[arm][-1]
            head.weight.zero_()
            head.bias.copy_(torch.tensor([moves, stays]))
        acted = Decoder()(agent, batch)[0]
    right = acted.arms[ARMS[0]]
    assert right.pos == pytest.approx(batch["pose"]["pos"][0, 0].numpy(), abs=1e-6)  # not a voxel centre
    assert right.quat == pytest.approx(batch["pose"]["quat"][0, 0].numpy(), abs=1e-6)
    assert right.gripper_open == 1.0 - float(batch["proprio"][0, 0, 0] > 0.5)  # its gripper flipped
