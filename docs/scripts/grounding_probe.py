"""Can the words pick the named buttons from a trained policy's features? A probe on dual_push_buttons.

Caches, for every episode's first frame (where a rollout makes its choice), a checkpoint's translation
logits with its word path off, its feature volume d0 and the input voxel grid. Then it fits only an
instruction-centred match <P x(v), Q (m - c)> / sqrt(K) on top of the frozen logits, x one of: d0 or
the grid at the voxel, d0 averaged over the column below it, or the grid's colours there
(`column_colours`), and reports each arm's first target within a voxel on training and held-out
episodes, and how often another instruction moves it: which features hold what the words name.
Used for the grounding probe in docs/experiments.md.

.venv/bin/python docs/scripts/grounding_probe.py CHECKPOINT TRAIN_DIR HELDOUT_DIR [STEPS]

Forward passes and a small fit (cached beside the checkpoint), minutes on 2 cores.
"""

import math
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

from mgpp.data.samples import SampleDataset, build_samples, collate
from mgpp.eval.rollout import load_agent
from mgpp.models.inputs import build_inputs
from mgpp.models.language import LanguageEncoder
from mgpp.models.language_match import column_colours, mean_tokens
from mgpp.models.policy_output import ravel_voxel, unravel_voxel
from mgpp.sim.tasks.dual_push_buttons import PAIRS

INSTRUCTIONS = [f"push the {a} and the {b} buttons" for a, b in PAIRS]
K = 16
COLUMN = 8  # voxels (1.4 cm each in z) below a target that column_mean looks at


def cache(agent, language, data: str, top: int = 2048) -> dict:
    """Per first frame and arm: the `top` voxels of the word-free logits (the target among them), their
    logits, d0 and voxel-grid features there. The words can only reorder candidates the policy already
    weighs, which is the choice between buttons this probe is about."""
    cfg = agent.cfg
    index = build_samples([data], cfg.cameras_needed, keyframe_starts=True)
    index.samples = [s for s in index.samples if s.start_step == 0]
    ds = SampleDataset(
        index, cfg.cameras_needed, cfg.inputs.voxel_size, cfg.inputs.bounds, classes=cfg.classes
    )
    out = {k: [] for k in ("base", "d0", "raw", "d0col", "rawcol", "which", "target", "cand")}
    with torch.no_grad():
        if cfg.policy.language_match != "none":
            agent.policy.contrast_word_keys.weight.zero_()  # its word path off: the logits without words
        for i in range(len(ds)):
            sample = ds[i]
            inputs = build_inputs(collate([sample]), cfg.inputs, language, "cpu")
            v = agent.encode(inputs)
            t = inputs["target"]["trans_index"]  # [1, 2, 3]; the left arm reads the true right target
            base = agent.act(v, inputs, trans_index=t).trans.flatten(2)[0]  # [2, S^3]
            flat = ravel_voxel(t, cfg.inputs.voxel_size)[0]  # [2]
            cand = base.topk(top, dim=-1).indices  # [2, top]
            for a in range(2):
                if not (cand[a] == flat[a]).any():
                    cand[a, -1] = flat[a]
            out["cand"].append(cand)
            out["base"].append(base.gather(1, cand))
            out["d0"].append(v.flatten(2)[0][:, cand].permute(1, 0, 2))  # [2, C, top]
            out["raw"].append(inputs["voxels"].flatten(2)[0][:, cand].permute(1, 0, 2))
            rawcol = column_colours(inputs["voxels"], COLUMN)
            out["rawcol"].append(rawcol.flatten(2)[0][:, cand].permute(1, 0, 2))
            out["d0col"].append(column_mean(v).flatten(2)[0][:, cand].permute(1, 0, 2))
            out["which"].append(INSTRUCTIONS.index(sample["instruction"]))
            out["target"].append((cand == flat[:, None]).float().argmax(-1))  # [2] position in cand
            if i % 10 == 0:
                print(f"  cached {i + 1}/{len(ds)} of {data}", flush=True)
    return {k: torch.stack(v) if k != "which" else torch.tensor(v) for k, v in out.items()}


def column_mean(x: torch.Tensor, down: int = COLUMN) -> torch.Tensor:  # [B, C, S, S, S] -> same
    """Per voxel, the mean of x over the 3 x 3 column `column_colours` reads, occupied or not."""
    padded = F.pad(x, (down, 0, 1, 1, 1, 1))
    return F.avg_pool3d(padded, (3, 3, down + 1), stride=1)


def words(x, d, P, Q):  # x [B, 2, C, N], d [B, D] -> [B, 2, N]
    v = torch.einsum("akc,bacn->bakn", P, x)
    w = torch.einsum("akd,bd->bak", Q, d)
    return torch.einsum("bak,bakn->ban", w, v) / math.sqrt(K)


def within_voxel(logits, data, size):  # -> [B, 2] bool: the peak within a voxel of the target
    pick = data["cand"].gather(2, logits.argmax(-1, keepdim=True))[..., 0]  # [B, 2] flat voxels
    true = data["cand"].gather(2, data["target"][..., None])[..., 0]
    return (unravel_voxel(pick, size) - unravel_voxel(true, size)).abs().amax(-1) <= 1


def main() -> None:
    ckpt, train_dir, held_dir = sys.argv[1:4]
    steps = int(sys.argv[4]) if len(sys.argv) > 4 else 300
    agent, _, _, step = load_agent(ckpt)
    agent.eval()
    language = LanguageEncoder.from_config(agent.cfg.language, "cpu")
    S = agent.cfg.inputs.voxel_size
    tokens, mask, _ = language.encode(INSTRUCTIONS)
    m = mean_tokens(tokens, mask)
    dirs = m - m.mean(0)  # [3, D], the instruction-centred mean tokens
    path = (
        Path(ckpt) / f"grounding_probe_{Path(train_dir).name}_{Path(held_dir).name}.pt"
    )  # the forward passes are the slow part: kept
    if path.exists():
        train, held = torch.load(path)
    else:
        train, held = cache(agent, language, train_dir), cache(agent, language, held_dir)
        torch.save((train, held), path)
    print(
        f"{ckpt} (step {step}): {len(train['which'])} training and {len(held['which'])} held-out first frames"
    )
    for name, data in (("train", train), ("held-out", held)):
        ok = within_voxel(data["base"], data, S).float().mean(0)
        print(f"  no words, {name}: right {ok[0]:.0%} left {ok[1]:.0%}")
    torch.manual_seed(0)
    for source in ("d0", "raw", "d0col", "rawcol"):
        C = train[source].shape[2]
        P = (torch.randn(2, K, C) / math.sqrt(C)).requires_grad_()
        Q = torch.zeros(2, K, dirs.shape[1], requires_grad=True)
        opt = torch.optim.Adam([P, Q], lr=1e-2)
        for it in range(steps + 1):
            logits = train["base"] + words(train[source], dirs[train["which"]], P, Q)
            loss = F.cross_entropy(logits.flatten(0, 1), train["target"].flatten())
            opt.zero_grad()
            loss.backward()
            opt.step()
            if it % max(steps // 3, 1) == 0 or it == steps:
                with torch.no_grad():
                    line = [f"  {source} it {it}: loss {loss.item():.2f}"]
                    for name, data in (("train", train), ("held-out", held)):
                        x, which = data[source], data["which"]
                        outs = [
                            data["base"] + words(x, dirs.expand(len(which), -1, -1)[:, j], P, Q)
                            for j in range(len(INSTRUCTIONS))
                        ]
                        true = torch.stack(outs, 1)[torch.arange(len(which)), which]
                        ok = within_voxel(true, data, S).float().mean(0)
                        peaks = torch.stack([o.argmax(-1) for o in outs], 1)  # [B, 3, 2]
                        moves = (
                            (peaks != peaks[torch.arange(len(which)), which][:, None]).any(1).float().mean(0)
                        )
                        line.append(
                            f"{name} right {ok[0]:.0%} left {ok[1]:.0%} (moves {moves[0]:.0%}/{moves[1]:.0%})"
                        )
                    print("; ".join(line), flush=True)


if __name__ == "__main__":
    main()
