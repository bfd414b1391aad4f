"""The Decoder: every repair alone and with every other keeps all the constraints active, in place keeps
the arm's actual pose, a repeated no-op is decoded again, and evaluation, validation and `mgpp diagnose`
decode one batch alike."""

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from mgpp.geometry.voxel import voxel_extent, world_to_voxel
from mgpp.models.configuration_mgpp import make_config
from mgpp.models.decoding import LEFT, REPAIRS, RIGHT, Decoder, DecodingConfig, recommended_decoding
from mgpp.models.policy_output import PolicyOutput, unravel_voxel
from mgpp.sim.types import ARMS

S, R = 10, 72


class FakeAgent:
    """Scores only: fixed random heatmaps and heads; with ``conditioned`` the left arm's heatmap moves with
    the right arm's voxel (as arm_conditioning's does), so the decoder must read it again."""

    def __init__(self, seed: int, conditioned: bool = False, in_place: bool = False, peaky: bool = False,
                 stay_at: dict | None = None):  # fmt: skip
        cfg = make_config("peract2", "cpu")
        cfg.inputs.voxel_size = S
        self.cfg = replace(cfg, policy=replace(cfg.policy, arm_conditioning=conditioned))
        g = torch.Generator().manual_seed(seed)
        self.trans = torch.randn(3, 2, S, S, S, generator=g) * (8.0 if peaky else 1.0)
        self.heads = [torch.randn(3, 2, 3, R, generator=g), torch.randn(3, 2, 2, generator=g),
                      torch.randn(3, 2, 2, generator=g)]  # fmt: skip
        self.in_place = torch.randn(3, 2, 2, generator=g) if in_place else None
        self.field = torch.randn(S, S, S, generator=g)  # how the right arm's voxel moves the left's heatmap
        if stay_at is not None:  # peaks where the arms are and grippers as they are: a no-op
            current = world_to_voxel(stay_at["pose"]["pos"], self.cfg.inputs.bounds, S)
            for b in range(3):
                for j in range(2):
                    self.trans[b, j][tuple(current[b, j])] = 50.0
            open_now = stay_at["proprio"][..., 0] > 0.5
            self.heads[1] = torch.stack([(~open_now).float(), open_now.float()], -1) * 100.0
        self.calls = 0

    def encode(self, batch: dict) -> torch.Tensor:
        return torch.zeros(3, 1)

    def act(self, v, batch, trans_index=None) -> PolicyOutput:
        self.calls += 1
        trans = self.trans.clone()
        if self.cfg.policy.arm_conditioning:
            right = unravel_voxel(self.trans[:, RIGHT].flatten(1).argmax(-1), S) if trans_index is None else (
                trans_index[:, RIGHT])  # fmt: skip
            trans[:, LEFT] = (
                self.trans[:, LEFT] + 0.2 * self.field * right.sum(-1).float()[:, None, None, None]
            )
        peak = unravel_voxel(trans.flatten(2).argmax(-1), S) if trans_index is None else None
        # the heads depend on the voxel they read at, so a re-read is visible
        shift = (
            torch.zeros(3, 2, 1) if trans_index is None else trans_index.sum(-1, keepdim=True).float() * 0.37
        )
        rot, grip, coll = self.heads
        return PolicyOutput(trans, rot + shift[..., None], grip + shift, coll, peak=peak,
                            in_place=self.in_place)  # fmt: skip


def _batch(seed: int) -> dict:
    g = np.random.default_rng(seed)
    bounds = make_config("peract2", "cpu").inputs.bounds
    lo, hi = np.array(bounds[:3]), np.array(bounds[3:])
    pos = lo + (hi - lo) * g.uniform(0.2, 0.8, size=(3, 2, 3))
    quat = g.normal(size=(3, 2, 4))
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    return {
        "pose": {
            "pos": torch.tensor(pos, dtype=torch.float32),
            "quat": torch.tensor(quat, dtype=torch.float32),
        },
        "proprio": torch.tensor(g.integers(0, 2, size=(3, 2, 4)), dtype=torch.float32),
    }


def _voxels(agent: FakeAgent, actions) -> np.ndarray:  # -> [B, 2, 3] voxel of each decoded position
    pos = np.array([[a.arms[arm].pos for arm in ARMS] for a in actions])
    return world_to_voxel(pos, agent.cfg.inputs.bounds, S)


def _violations(cfg: DecodingConfig, agent: FakeAgent, idx: np.ndarray, current: np.ndarray) -> list[str]:
    metres = np.array(voxel_extent(agent.cfg.inputs.bounds, S))
    bad = []
    for b in range(idx.shape[0]):
        sep, gap = cfg.min_arm_separation, cfg.arm_order_gap
        if sep is not None and np.linalg.norm((idx[b, 0] - idx[b, 1]) * metres) < sep - 1e-9:
            bad.append(f"row {b}: separation")
        # the claim in metres between the chosen voxels' centres (not the decoder's own voxel count)
        if gap is not None and (idx[b, LEFT, 1] - idx[b, RIGHT, 1]) * metres[1] < gap - 1e-9:
            bad.append(f"row {b}: order")
    return bad


CONFIGS = {
    "in_place": {"in_place": True},
    "avoid_repeated_noop": {"avoid_repeated_noop": True},
    "min_arm_separation": {"min_arm_separation": 0.25},
    "arm_order_gap": {"arm_order_gap": 0.1},
}
OFF = DecodingConfig(in_place=False, avoid_repeated_noop=False)


@pytest.mark.parametrize("conditioned", [False, True])
@pytest.mark.parametrize("pair", list(itertools.combinations(REPAIRS, 2)) + [REPAIRS])
def test_every_pair_of_repairs_keeps_every_active_constraint(pair, conditioned):
    cfg = replace(OFF, **{k: v for r in pair for k, v in CONFIGS[r].items()})
    assert set(cfg.active) == set(pair)
    noop = "avoid_repeated_noop" in pair
    for seed in range(4):
        batch = _batch(seed)
        agent = FakeAgent(seed, conditioned, "in_place" in pair, peaky=True, stay_at=batch if noop else None)
        current = world_to_voxel(batch["pose"]["pos"], agent.cfg.inputs.bounds, S).numpy()
        fixed = agent.in_place.argmax(-1).numpy() == 1 if "in_place" in pair else np.zeros((3, 2), bool)
        decoder = Decoder(cfg)
        was_noop = np.zeros(3, bool)
        for step in range(3):  # with the no-op agent, step 1 repeats step 0's no-op
            actions = decoder(agent, batch)
            idx = _voxels(agent, actions)
            unsat = decoder.unsatisfiable.numpy()
            assert all(
                int(v.split()[1][:-1]) in np.nonzero(unsat)[0] for v in _violations(cfg, agent, idx, current)
            )
            for b, j in zip(*np.nonzero(fixed), strict=True):  # held in place: exactly where it is
                arm = actions[b].arms[ARMS[j]]
                np.testing.assert_allclose(arm.pos, batch["pose"]["pos"][b, j].numpy(), atol=1e-6)
            grip = np.array([[a.arms[arm].gripper_open for arm in ARMS] for a in actions])
            stays = (np.abs(idx - current).max(-1) <= 1) & (grip == (batch["proprio"][..., 0] > 0.5).numpy())
            is_noop = stays.all(-1)
            if noop:  # never two no-ops in a row (where a pair exists)
                assert not (is_noop & was_noop & ~unsat).any(), (seed, step)
            was_noop = is_noop
        if noop and not fixed.any() and cfg.min_arm_separation is None and cfg.arm_order_gap is None:
            assert decoder.repairs["avoid_repeated_noop"] > 0  # the repair was exercised


@pytest.mark.parametrize("conditioned", [False, True])
@pytest.mark.parametrize("voxels", [0.75, 1.05, 2.01])  # the gap in voxels (of 13.4 cm along y)
def test_the_arm_order_gap_is_kept_in_full(voxels, conditioned):
    """Gaps under one, just over one and just over two voxels: the left target lies at least the whole gap
    (metres between the voxel centres) on the +y side of the right one in every row that can have it (with
    arm conditioning the right arm is chosen first, and may stand too far to +y), the repair used."""
    metres = voxel_extent(make_config("peract2", "cpu").inputs.bounds, S)
    gap = voxels * metres[1]
    decoder = Decoder(replace(OFF, arm_order_gap=gap))
    kept = 0
    for seed in range(6):
        agent = FakeAgent(seed, conditioned, peaky=True)
        idx = _voxels(agent, decoder(agent, _batch(seed)))
        dy = (idx[:, LEFT, 1] - idx[:, RIGHT, 1]) * metres[1]
        ok = ~decoder.unsatisfiable.numpy()
        assert (dy[ok] >= gap - 1e-9).all(), (seed, dy / metres[1])
        kept += int(ok.sum())
    assert kept >= 12 and decoder.repairs["arm_order_gap"] > 0  # the gap was binding, not kept by chance
    assert math.ceil(voxels) == math.ceil(gap / metres[1] - 1e-6)  # (whole voxels, as the decoder counts)


def test_in_place_keeps_the_actual_pose_and_flips_the_gripper():
    agent = FakeAgent(0, in_place=True)
    agent.in_place = torch.tensor([[[0.0, 5.0], [5.0, 0.0]]] * 3)  # right arm in place, left arm moves
    batch = _batch(1)
    actions = Decoder()(agent, batch)
    for b, action in enumerate(actions):
        right = action.arms["right"]
        np.testing.assert_allclose(right.pos, batch["pose"]["pos"][b, RIGHT].numpy(), atol=1e-6)
        np.testing.assert_allclose(right.quat, batch["pose"]["quat"][b, RIGHT].numpy(), atol=1e-6)
        assert right.gripper_open == 1.0 - float(batch["proprio"][b, RIGHT, 0] > 0.5)
    off = Decoder(replace(DecodingConfig(), in_place=False))(agent, batch)
    assert not np.allclose(off[0].arms["right"].pos, actions[0].arms["right"].pos)  # the head was followed


def test_a_repeated_noop_is_decoded_again_outside_the_stay_cubes_and_reset_forgets():
    batch = _batch(3)
    # every row's heatmap peaks where the arms are, the grippers decoded as they are: a no-op
    agent = FakeAgent(2, stay_at=batch)
    current = world_to_voxel(batch["pose"]["pos"], agent.cfg.inputs.bounds, S)
    decoder = Decoder()
    first = _voxels(agent, decoder(agent, batch))
    np.testing.assert_array_equal(first, current.numpy())  # the first no-op is kept
    second = _voxels(agent, decoder(agent, batch))
    assert (np.abs(second - current.numpy()).max(-1) > 1).all()  # both arms leave their cubes
    assert decoder.repairs["avoid_repeated_noop"] == 3
    decoder.reset()
    np.testing.assert_array_equal(_voxels(agent, decoder(agent, batch)), current.numpy())
    plain = Decoder(OFF)
    plain(agent, batch)
    np.testing.assert_array_equal(_voxels(agent, plain(agent, batch)), current.numpy())


def test_an_unsatisfiable_pair_is_counted_and_keeps_the_best_pair():
    agent = FakeAgent(4, in_place=True)
    agent.in_place = torch.tensor([[[0.0, 5.0], [0.0, 5.0]]] * 3)  # both arms held where they are
    batch = _batch(5)
    batch["pose"]["pos"][:, LEFT] = batch["pose"]["pos"][:, RIGHT]  # at the same place
    decoder = Decoder(replace(DecodingConfig(), min_arm_separation=0.2))
    actions = decoder(agent, batch)
    assert decoder.repairs["unsatisfiable"] == 3
    np.testing.assert_allclose(actions[0].arms["left"].pos, batch["pose"]["pos"][0, LEFT].numpy(), atol=1e-6)


def test_legacy_policy_settings_become_the_recommended_decoding_and_bad_distances_are_refused():
    legacy = {"agent": {"policy": {"min_arm_separation": 0.0, "keep_arm_order": 0.1, "avoid_noop": False}}}
    assert recommended_decoding(legacy) == DecodingConfig(avoid_repeated_noop=False, arm_order_gap=0.1)
    assert recommended_decoding({"agent": {"policy": {}}}) == DecodingConfig()
    shipped = {"decoding": {"min_arm_separation": 0.05}, "agent": {"policy": {"keep_arm_order": 0.1}}}
    assert recommended_decoding(shipped) == DecodingConfig(min_arm_separation=0.05)
    metres = (0.02, 0.02, 0.02)
    DecodingConfig(min_arm_separation=0.15).check(metres, 10)
    for bad in (float("nan"), -0.1, 0.16):
        with pytest.raises(ValueError, match="min_arm_separation"):
            DecodingConfig(min_arm_separation=bad).check(metres, 10)


def test_evaluation_validation_and_diagnose_decode_one_batch_alike(tiny_dataset, tiny_config, monkeypatch):
    """The rollout calls `Decoder(cfg)(agent, batch)`; open-loop validation (and `mgpp diagnose`, which runs
    it with the checkpoint's recommended decoding) calls `decode(..., remember=False)` on the same scores."""
    from mgpp.models.language import LanguageEncoder
    from mgpp.models.modeling_mgpp import MGPPAgent
    from mgpp.train.validation import open_loop

    cfg = tiny_config("peract2")
    cfg = replace(cfg, policy=replace(cfg.policy, arm_conditioning=True, in_place_head=True))
    agent = MGPPAgent(cfg).eval()
    language = LanguageEncoder()
    decoding = DecodingConfig(min_arm_separation=0.3, arm_order_gap=0.05)
    seen = []
    real = Decoder.decode

    def spy(self, agent, v, batch, out, remember=True):
        actions = real(self, agent, v, batch, out, remember)
        seen.append((self.cfg, batch, actions))
        return actions

    monkeypatch.setattr(Decoder, "decode", spy)
    open_loop(
        agent, language, [tiny_dataset], max_samples=2, batch_size=2, render_cameras=(), decoding=decoding
    )
    (used, inputs, validated) = seen[0]
    assert used == decoding
    evaluated = Decoder(decoding)(agent, inputs)
    for a, b in zip(validated, evaluated, strict=True):
        for arm in ARMS:
            np.testing.assert_allclose(a.arms[arm].pos, b.arms[arm].pos)
            np.testing.assert_allclose(a.arms[arm].quat, b.arms[arm].quat)
            assert a.arms[arm].gripper_open == b.arms[arm].gripper_open


def test_the_pair_repair_moves_the_arm_whose_move_costs_less():
    agent = FakeAgent(0)
    agent.cfg.inputs.bounds = (0.0, 0.0, 0.9, 0.2, 0.3, 1.0)  # voxels of 2 x 3 x 1 cm: metres, not voxels
    trans = torch.zeros(3, 2, S, S, S)
    trans[:, 0, 5, 5, 5] = 8.0  # right arm: sure of (5, 5, 5) ...
    trans[:, 0, 5, 1, 5] = 6.0  # ... its second choice 12 cm away in y
    trans[:, 1, 5, 5, 5] = 9.0  # left arm: surer still of the same voxel
    trans[:, 1, 5, 9, 5] = 3.0  # its second choice is weak
    agent.trans = trans
    batch = _batch(0)
    cfg = replace(OFF, min_arm_separation=0.1)
    # moving the right arm costs 2 nats, moving the left 6: the right arm moves
    assert _voxels(agent, Decoder(cfg)(agent, batch))[0].tolist() == [[5, 1, 5], [5, 5, 5]]
    # with arm_conditioning only the left arm may move (its heatmap read the right arm's voxel)
    agent.cfg = replace(agent.cfg, policy=replace(agent.cfg.policy, arm_conditioning=True))
    agent.field.zero_()
    assert _voxels(agent, Decoder(cfg)(agent, batch))[0].tolist() == [[5, 5, 5], [5, 9, 5]]
    # peaks far enough apart already: each arm's own argmax, no repair counted
    agent.trans[:, 1, 5, 9, 5] = 20.0
    decoder = Decoder(cfg)
    assert _voxels(agent, decoder(agent, batch))[0].tolist() == [[5, 5, 5], [5, 9, 5]]
    assert decoder.repairs["min_arm_separation"] == 0
