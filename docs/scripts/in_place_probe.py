"""How often does a trained `policy.in_place_head` call an arm "in place", per label? Open loop, no rollout.

.venv/bin/python docs/scripts/in_place_probe.py CHECKPOINT DATA [SAMPLES]

Reads the first SAMPLES (default all) samples of the dataset folder DATA unaugmented, runs the policy as at
inference and prints, for the arms whose `in_place` label is 1 and for the others, the mean probability
the head gives "in place" and the share above 0.5. Used for runs CA and CA1 in docs/experiments.md.
"""

import sys

import numpy as np
import torch

from mgpp.data.samples import SampleDataset, build_samples, collate
from mgpp.eval.rollout import load_agent
from mgpp.models.inputs import build_inputs
from mgpp.models.language import LanguageEncoder


def main(checkpoint: str, data: str, limit: int | None) -> None:
    agent = load_agent(checkpoint)[0]
    cfg = agent.cfg
    if not cfg.policy.in_place_head:
        raise SystemExit(f"{checkpoint}: no in-place head (policy.in_place_head is off)")
    index = build_samples(data, cfg.inputs.cameras)
    ds = SampleDataset(index, cfg.inputs.cameras, voxel_size=cfg.inputs.voxel_size, bounds=cfg.inputs.bounds)
    language = LanguageEncoder(max_tokens=cfg.language.max_tokens)
    probs: dict[int, list[float]] = {0: [], 1: []}
    for k in range(len(ds) if limit is None else min(limit, len(ds))):
        sample = ds[k]
        batch = build_inputs(collate([sample]), cfg.inputs, language)
        with torch.no_grad():
            out = agent.act(agent.encode(batch), batch)
        p = out.in_place.softmax(-1)[0, :, 1].numpy()
        for arm, label in enumerate(sample["target"]["in_place"]):
            probs[int(label)].append(float(p[arm]))
    for label, name in ((1, "in place"), (0, "others")):
        p = np.array(probs[label])
        if p.size:
            print(
                f"{name}: {p.size} arm labels, mean p {p.mean():.3f}, called in place {(p > 0.5).mean():.1%}"
            )


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]) if len(sys.argv) > 3 else None)
