"""Would a decoding that refuses repeated (state, action) pairs break the policy's cycles? An experiment,
not a feature: it patches `MGPPAgent.select_action` in this process and runs `mgpp eval`'s loop with one
worker (in-process, so the patch holds).

.venv/bin/python docs/scripts/cycle_probe.py CHECKPOINT TASK OUT [START_SEED] [EPISODES]

After `policy.avoid_noop`, a decoded action is compared with the ones taken before in this episode from
the same state (each arm within one voxel of where it was then, grippers as they were). If it matches one
(each arm's target within a voxel, grippers the same), every arm's best voxel outside the 3^3 cubes of
all targets taken from that state is used instead, rotation and gripper read there (the repair
`_avoid_noop` makes, with other cubes). Batch size 1 (evaluation). Used for run AV in docs/experiments.md.
"""

import sys

import torch

import mgpp.models.modeling_mgpp as mm
from mgpp.eval.rollout import EvalConfig, evaluate

_reset = mm.MGPPAgent.reset


def reset(self, *a, **k):  # noqa: ANN001, ANN002, ANN003
    self._visits = []  # [(state voxels [2, 3], grips [2], target voxels [2, 3], grips [2])]
    return _reset(self, *a, **k)


def cubes(centres: list[torch.Tensor], size: int) -> torch.Tensor:  # each [1, 2, 3] -> [1, 2, S, S, S]
    mask = torch.zeros(1, 2, size, size, size, dtype=torch.bool)
    for c in centres:
        mask |= mm.stay_cubes(c, size)
    return mask


@torch.no_grad()
def select_action(self, batch):  # noqa: ANN001
    v = self.encode(batch)
    out = self.act(v, batch)
    if self.cfg.policy.avoid_noop:
        out = self._avoid_noop(v, batch, out)
    S, bounds = self.cfg.inputs.voxel_size, self.cfg.inputs.bounds
    assert out.trans.shape[0] == 1, "evaluation decodes one row at a time"
    state = mm.world_to_voxel(batch["pose"]["pos"].to(v.dtype), bounds, S)  # [1, 2, 3]
    grip_now = batch["proprio"][..., 0] > 0.5  # [1, 2]
    target = mm.translation_coords(out).floor().long()
    grip_next = out.gripper.argmax(-1) == 1
    near = lambda a, b: bool(((a - b).abs().amax(-1) <= 1).all())  # noqa: E731
    taken = [
        (t, g)
        for s, gs, t, g in getattr(self, "_visits", [])
        if near(s, state) and bool((gs == grip_now).all())
    ]
    if any(near(t, target) and bool((g == grip_next).all()) for t, g in taken):
        self.noop_repairs += 1  # shows as noop_avoided in the trace
        banned = cubes([t for t, _ in taken], S)
        low = torch.finfo(out.trans.dtype).min
        peak = mm.translation_argmax(out.trans) if out.peak is None else out.peak
        index = peak.clone()
        index[:, 0] = mm.unravel_voxel(
            out.trans[:, 0].masked_fill(banned[:, 0], low).flatten(1).argmax(-1), S
        )
        left = self.act(v, batch, index).trans if self.cfg.policy.arm_conditioning else out.trans
        index[:, 1] = mm.unravel_voxel(left[:, 1].masked_fill(banned[:, 1], low).flatten(1).argmax(-1), S)
        moved = self.act(v, batch, index)
        out = mm.PolicyOutput(
            trans=moved.trans.masked_fill(banned, low), rot=moved.rot, gripper=moved.gripper,
            collision=moved.collision, fine=out.fine, fine_origin=out.fine_origin, fine_factor=out.fine_factor,
            peak=index, coarse=torch.ones(1, dtype=torch.bool),
        )  # fmt: skip
        target, grip_next = mm.translation_coords(out).floor().long(), out.gripper.argmax(-1) == 1
    self._visits = [*getattr(self, "_visits", []), (state, grip_now, target, grip_next)]
    return mm.decode_actions(out, self.cfg)


mm.MGPPAgent.reset, mm.MGPPAgent.select_action = reset, select_action

ckpt, task, out = sys.argv[1], sys.argv[2], sys.argv[3]
start = int(sys.argv[4]) if len(sys.argv) > 4 else 1000
episodes = int(sys.argv[5]) if len(sys.argv) > 5 else 25
cfg = EvalConfig(ckpt, [task], out, episodes=episodes, start_seed=start, workers=1, trace=True)
info = evaluate(cfg)
agg = info["aggregated"]
print(
    f"{task}: {agg['pc_success']:.1f}% over {agg['n_episodes']} episodes (seeds {start}-{start + episodes - 1})"
)
