"""Decoding: the policy's scores -> one executor action per arm, under constraints declared in one place.

The network's `act` returns scores only (heatmaps and head logits). A `Decoder`, owned by whoever acts
(the rollout, open-loop validation, `mgpp diagnose`), picks each arm's target voxel and reads the heads
there. Its repairs are constraints on the chosen pair, applied in this declared order:

1. ``in_place``: an arm the network's in-place head (`PolicyConfig.in_place_head`) calls "in place"
   keeps its actual pose (not its voxel's centre) and flips its gripper there;
2. ``avoid_repeated_noop``: after a no-op (every arm within one voxel of where it is, grippers as they
   are), a second one in a row is excluded: every arm not held in place leaves its 3^3 stay cube;
3. ``min_arm_separation`` (metres): the two targets lie at least this far apart (two grippers cannot
   share one grasp);
4. ``arm_order_gap`` (metres): the left arm's target lies at least this far on the +y side of the right
   arm's, the sides their bases stand on (arms that swap sides collide). 0 = only "not swapped".

Each arm's own constraints (1, 2) restrict which voxels it may take; the pair constraints (3, 4) are
solved jointly: one arm keeps its best allowed voxel and the other takes its best voxel that satisfies
every constraint given it, whichever of the two choices has the larger joint log-probability. With
`arm_conditioning` the left arm's heatmap depends on the right arm's voxel, so the right arm is chosen
first (its own constraints only) and the left arm's heatmap is computed again for it. A last check
says which rows' pair breaks an active constraint (none can be satisfied there); they keep the best
pair found and are counted in ``repairs["unsatisfiable"]``.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, fields, replace
from typing import Any

import torch
from torch import Tensor

from mgpp.geometry.discretize import clip_to_bounds, euler_bins_to_quat
from mgpp.geometry.voxel import grid_to_world, voxel_extent, world_to_voxel
from mgpp.models.policy_output import PolicyOutput, translation_argmax, translation_coords, unravel_voxel
from mgpp.sim.executor import WORKSPACE_BOUNDS
from mgpp.sim.types import ARMS, ArmAction, BimanualAction

RIGHT, LEFT = 0, 1  # arm indices in ARMS order: the right arm's base stands at -y, the left's at +y
REPAIRS = ("in_place", "avoid_repeated_noop", "min_arm_separation", "arm_order_gap")  # applied in this order


@dataclass(frozen=True)
class DecodingConfig:
    in_place: bool = True  # follow the in-place head where the network has one (no effect without it)
    avoid_repeated_noop: bool = True  # a second no-op in a row is decoded again outside the stay cubes
    min_arm_separation: float | None = None  # metres between the two targets, at least; None = off
    arm_order_gap: float | None = None  # metres: left target's y minus right target's y, at least; None = off

    def check(self, voxel_metres: tuple[float, float, float], size: int) -> None:
        """Refuse distances that are not finite and >= 0, or a separation no pair of voxels can keep."""
        # at most half the grid's diagonal (every voxel then has one that far) and half its width in y
        half_diag = 0.5 * (size - 1) * math.sqrt(sum(m * m for m in voxel_metres))
        half_y = 0.5 * (size - 1) * voxel_metres[1]
        for name, hi in (("min_arm_separation", half_diag), ("arm_order_gap", half_y)):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and 0 <= v <= hi):
                raise ValueError(f"decoding.{name}: must be between 0 and {hi:.3f} metres, got {v}")

    @property
    def active(self) -> tuple[str, ...]:
        """The repairs this config turns on, in `REPAIRS` order."""
        return tuple(r for r in REPAIRS if getattr(self, r) not in (None, False))


# decoding's settings when they lived in PolicyConfig (and at the top of eval episode records)
LEGACY_POLICY_KEYS = ("min_arm_separation", "keep_arm_order", "avoid_noop")


def recommended_decoding(full_config: dict) -> DecodingConfig:
    """The decoding a run or release recommends: its config.json's "decoding", or, for configs written
    before decoding left the network's config, its policy's inference-only settings (0 meant off)."""
    if "decoding" in full_config:
        known = {f.name for f in fields(DecodingConfig)}
        return DecodingConfig(**{k: v for k, v in full_config["decoding"].items() if k in known})
    policy = (full_config.get("agent") or {}).get("policy") or {}
    sep, order = policy.get("min_arm_separation") or 0.0, policy.get("keep_arm_order") or 0.0
    return DecodingConfig(
        avoid_repeated_noop=bool(policy.get("avoid_noop", True)),
        min_arm_separation=float(sep) if sep > 0 else None,
        arm_order_gap=float(order) if order > 0 else None,
    )


def with_overrides(cfg: DecodingConfig, **overrides: Any) -> DecodingConfig:
    """``cfg`` with each override that is not None; a distance of 0 turns that repair off."""
    chosen = {k: v for k, v in overrides.items() if v is not None}
    for k in ("min_arm_separation", "arm_order_gap"):
        if k in chosen and chosen[k] == 0:
            chosen[k] = None
    return replace(cfg, **chosen)


def _pair_ok(index: Tensor, grid_ok: Any) -> Tensor:  # [B, 2, 3] -> [B] bool
    return grid_ok(LEFT, index[:, RIGHT], index[:, LEFT][:, None])[:, 0]


class Decoder:
    """Stateful per episode (`reset`): `avoid_repeated_noop` remembers whether the last action was a
    no-op. ``repairs`` counts, per repair, the rows whose choice it changed (eval traces read it)."""

    def __init__(self, cfg: DecodingConfig | None = None) -> None:
        self.cfg = cfg or DecodingConfig()
        self.repairs: Counter[str] = Counter()
        self._noop_before: Tensor | None = None  # [B] bool: each row's last action was a no-op
        self.unsatisfiable: Tensor | None = None  # [B] bool: rows of the last call no pair satisfied

    def reset(self) -> None:
        """Start of an episode: nothing of the last one's decoding carries over."""
        self._noop_before = None

    def __call__(self, agent: Any, batch: dict) -> list[BimanualAction]:
        """Encode, score and decode ``batch`` (a live observation or collated samples) into actions."""
        with torch.no_grad():
            v = agent.encode(batch)
            return self.decode(agent, v, batch, agent.act(v, batch))

    def decode(
        self, agent: Any, v: Tensor, batch: dict, out: PolicyOutput, remember: bool = True
    ) -> list[BimanualAction]:
        """Actions of the scores ``out`` that ``agent.act(v, batch)`` gave. ``remember`` False: rows are
        independent samples (validation), no no-op memory is read or kept."""
        cfg, acfg = self.cfg, agent.cfg
        S, bounds = acfg.inputs.voxel_size, acfg.inputs.bounds
        cfg.check(voxel_extent(bounds, S), S)
        device = out.trans.device
        current = world_to_voxel(batch["pose"]["pos"].to(out.trans.dtype), bounds, S).to(device)  # [B, 2, 3]
        grip_now = batch["proprio"][..., 0].to(device) > 0.5  # [B, 2] commanded open now
        B = current.shape[0]
        fixed = torch.zeros(B, 2, dtype=torch.bool, device=device)  # arms held in place
        if cfg.in_place and out.in_place is not None:
            fixed = out.in_place.argmax(-1) == 1
        grid = unravel_voxel(torch.arange(S**3, device=device), S)  # [N, 3] flat order
        allowed = torch.ones(B, 2, S**3, dtype=torch.bool, device=device)
        here = (grid[None, None] == current[:, :, None]).all(-1)  # [B, 2, N] each arm's current voxel
        allowed = torch.where(fixed[..., None], here, allowed)
        grid_ok = self._grid_ok(grid, voxel_extent(bounds, S))
        conditioned = acfg.policy.arm_conditioning
        peak = translation_argmax(out.trans) if out.peak is None else out.peak

        def choose(allowed: Tensor, rows: Tensor) -> tuple[PolicyOutput, Tensor, Tensor]:
            return self._choose(agent, v, batch, out, peak, allowed, grid_ok, conditioned, rows)

        scores, index, feasible = choose(allowed, torch.ones(B, dtype=torch.bool, device=device))
        read = self._read(agent, v, batch, out, scores, index, peak)
        noop = torch.zeros(B, dtype=torch.bool, device=device)
        if cfg.avoid_repeated_noop:
            stays = ((index - current).abs().amax(-1) <= 1) & ((read.gripper.argmax(-1) == 1) == grip_now)
            noop = stays.all(-1) & ~fixed.any(-1)  # an arm held in place flips its gripper: no no-op
            before = self._noop_before if remember else None
            repeat = noop & before if before is not None and before.shape == noop.shape else noop & False
            if bool(repeat.any()):
                stay = (grid[None, None] - current[:, :, None]).abs().amax(-1) <= 1  # [B, 2, N]
                r = repeat[:, None, None]
                again, i2, f2 = choose(torch.where(r, allowed & ~stay, allowed), repeat)
                index, feasible = torch.where(r, i2, index), torch.where(repeat, f2, feasible)
                scores = _rows(repeat, again, scores)
                read = self._read(agent, v, batch, out, scores, index, peak)
                self.repairs["avoid_repeated_noop"] += int(repeat.sum())
                noop = noop & ~repeat  # a repaired action moves the arms: the next no-op is a first
        if remember:
            self._noop_before = noop
        self.repairs["in_place"] += int((fixed & (peak != current).any(-1)).any(-1).sum())
        self.unsatisfiable = ~feasible
        self.repairs["unsatisfiable"] += int((~feasible).sum())
        return self._actions(acfg, read, index, peak, out, fixed, batch, grip_now)

    # ------------------------------------------------------------------ the pair
    def _grid_ok(self, grid: Tensor, metres: tuple[float, float, float]) -> Any:
        """f(arm, kept [B, 3], cand [B, N, 3] or [N, 3]) -> [B, N] bool: may ``arm`` take each candidate
        voxel while the other arm takes ``kept``? (every active pair constraint)."""
        sep, gap = self.cfg.min_arm_separation, self.cfg.arm_order_gap
        scale = torch.tensor(metres, device=grid.device)
        gap_vox = None if gap is None else math.ceil(gap / metres[1] - 1e-6)

        def ok(arm: int, kept: Tensor, cand: Tensor | None = None) -> Tensor:
            cand = grid[None] if cand is None else cand  # [B or 1, N, 3]
            out = torch.ones(torch.broadcast_shapes(cand.shape[:-1], kept.shape[:1] + (1,)), dtype=torch.bool,
                             device=grid.device)  # fmt: skip
            if sep is not None:
                out &= ((cand - kept[:, None]).to(scale.dtype) * scale).norm(dim=-1) >= sep - 1e-9
            if gap_vox is not None:  # y(left) - y(right) >= gap, whichever arm is the candidate
                dy = cand[..., 1] - kept[:, None, 1]
                out &= (dy if arm == LEFT else -dy) >= gap_vox
            return out

        return ok

    def _choose(
        self, agent: Any, v: Tensor, batch: dict, out: PolicyOutput, peak: Tensor, allowed: Tensor,
        grid_ok: Any, conditioned: bool, rows: Tensor,
    ) -> tuple[PolicyOutput, Tensor, Tensor]:  # fmt: skip
        """(the scores the pair was chosen from, the pair [B, 2, 3], feasible [B]) under ``allowed``
        [B, 2, N] (each arm's own constraints) and the pair constraints of ``grid_ok``; pair repairs are
        counted in the ``rows`` [B] whose result is used."""
        S = out.trans.shape[-1]
        low = float("-inf")
        pair_on = self.cfg.min_arm_separation is not None or self.cfg.arm_order_gap is not None
        logp = out.trans.flatten(2).float().log_softmax(-1).masked_fill(~allowed, low)  # [B, 2, N]
        best, where = logp.max(-1)  # [B, 2]
        index = unravel_voxel(where, S)
        scores = out
        if conditioned:  # the right arm first; the left arm's heatmap then read for the right arm's voxel
            moved_right = (index[:, RIGHT] != peak[:, RIGHT]).any(-1)
            if bool(moved_right.any()):
                scores = _rows(moved_right, agent.act(v, batch, index), out)
                logp = scores.trans.flatten(2).float().log_softmax(-1).masked_fill(~allowed, low)
            free = logp[:, LEFT].argmax(-1)
            lp = logp[:, LEFT].masked_fill(~grid_ok(LEFT, index[:, RIGHT]), low) if pair_on else logp[:, LEFT]
            val, w = lp.max(-1)
            self._count_pair_repairs((w != free) & rows)
            index = torch.stack([index[:, RIGHT], unravel_voxel(w, S)], 1)
            return scores, index, torch.isfinite(val) & torch.isfinite(best[:, RIGHT])
        feasible = torch.isfinite(best).all(-1)
        if not pair_on:
            return scores, index, feasible
        ok = _pair_ok(index, grid_ok)
        if bool(ok.all()):
            return scores, index, feasible
        options, values = [], []
        for kept in (RIGHT, LEFT):  # the right arm kept first: ties keep it
            moved = 1 - kept
            val, w = logp[:, moved].masked_fill(~grid_ok(moved, index[:, kept]), low).max(-1)
            pair = index.clone()
            pair[:, moved] = unravel_voxel(w, S)
            options.append(pair)
            values.append(best[:, kept] + val)
        value, pick = torch.stack(values, 1).max(1)
        joint = torch.stack(options, 1)[torch.arange(index.shape[0], device=index.device), pick]
        solvable = torch.isfinite(value)
        repair = ~ok & solvable
        self._count_pair_repairs(repair & rows)
        index = torch.where(repair[:, None, None], joint, index)
        return scores, index, feasible & (ok | solvable)

    def _count_pair_repairs(self, rows: Tensor) -> None:
        for name in ("min_arm_separation", "arm_order_gap"):
            if getattr(self.cfg, name) is not None:
                self.repairs[name] += int(rows.sum())

    def _read(
        self, agent: Any, v: Tensor, batch: dict, out: PolicyOutput, scores: PolicyOutput, index: Tensor,
        peak: Tensor,
    ) -> PolicyOutput:  # fmt: skip
        """The heads (rotation, gripper, collision) read at ``index``: ``out``'s where it is the peak."""
        rows = (index != peak).any(-1).any(-1)
        if not bool(rows.any()):
            return out
        return _rows(rows, agent.act(v, batch, index), scores)

    def _actions(
        self, acfg: Any, read: PolicyOutput, index: Tensor, peak: Tensor, out: PolicyOutput, fixed: Tensor,
        batch: dict, grip_now: Tensor,
    ) -> list[BimanualAction]:  # fmt: skip
        """Bins -> executor actions at the chosen voxels' centres; an arm held in place at its actual pose."""
        actions = decode_actions(read, acfg, index.float() + 0.5)
        pos, quat = batch["pose"]["pos"].cpu().numpy(), batch["pose"]["quat"].cpu().numpy()
        for b, action in enumerate(actions):
            for j, arm in enumerate(ARMS):
                if bool(fixed[b, j]):  # in place: its actual pose, the gripper flipped
                    a = action.arms[arm]
                    action.arms[arm] = ArmAction(pos[b, j].astype(float), quat[b, j].astype(float),
                                                 float(not bool(grip_now[b, j])), a.ignore_collisions)  # fmt: skip
        return actions


def _rows(rows: Tensor, new: PolicyOutput, old: PolicyOutput) -> PolicyOutput:
    """``old`` with the ``rows`` [B] bool taken from ``new`` (heatmaps and heads)."""
    r = rows[:, None]
    return replace(
        old,
        trans=torch.where(r[..., None, None, None], new.trans, old.trans),
        rot=torch.where(r[..., None, None], new.rot, old.rot),
        gripper=torch.where(r[..., None], new.gripper, old.gripper),
        collision=torch.where(r[..., None], new.collision, old.collision),
    )


def decode_actions(out: PolicyOutput, cfg: Any, coords: Tensor | None = None) -> list[BimanualAction]:
    """Argmax of every head -> continuous per-arm actions at the bin centres (``coords`` [B, 2, 3] grid
    coordinates when given, else the decoded peak's voxel centre), positions clipped into the executor's
    workspace (the grid's border voxels lie up to 2 cm outside it)."""
    coords = (translation_coords(out) if coords is None else coords).cpu().numpy()  # [B, 2, 3]
    rot = out.rot.argmax(-1).cpu().numpy()  # [B, 2, 3]
    grip = out.gripper.argmax(-1).cpu().numpy()  # [B, 2]
    coll = out.collision.argmax(-1).cpu().numpy()
    size, bounds = cfg.inputs.voxel_size, cfg.inputs.bounds
    actions = []
    for b in range(coords.shape[0]):
        arms = {
            arm: ArmAction(
                pos=clip_to_bounds(grid_to_world(coords[b, j], bounds, size), WORKSPACE_BOUNDS),
                quat=euler_bins_to_quat(rot[b, j]),
                gripper_open=float(grip[b, j]),
                ignore_collisions=float(coll[b, j]),
            )
            for j, arm in enumerate(ARMS)
        }
        actions.append(BimanualAction(arms))
    return actions
