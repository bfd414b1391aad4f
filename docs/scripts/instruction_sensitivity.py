"""Does a dual_push_buttons checkpoint read the instruction? Decode held-out samples under each of the
task's three instructions and count how often each arm's target voxel changes, and how often the true
instruction's decode is the one nearest the expert's target.

.venv/bin/python docs/scripts/instruction_sensitivity.py CHECKPOINT DATASET_DIR [MAX_SAMPLES]

Light (forward passes only, no rendering or simulation). Used for run AN in docs/experiments.md.
"""

import sys

import numpy as np
import torch

from mgpp.data.samples import SampleDataset, build_samples, collate
from mgpp.eval.rollout import load_agent
from mgpp.geometry.voxel import world_to_voxel
from mgpp.models.inputs import build_inputs
from mgpp.models.language import LanguageEncoder
from mgpp.models.modeling_mgpp import decode_actions
from mgpp.sim.tasks.dual_push_buttons import PAIRS
from mgpp.sim.types import ARMS

INSTRUCTIONS = [f"push the {a} and the {b} buttons" for a, b in PAIRS]

ckpt, data = sys.argv[1], sys.argv[2]
limit = int(sys.argv[3]) if len(sys.argv) > 3 else 48
agent, full, _, step = load_agent(ckpt)
cfg = agent.cfg
language = LanguageEncoder.from_config(cfg.language, "cpu")
index = build_samples([data], cfg.cameras_needed)
picks = sorted({int(i) for i in np.linspace(0, len(index) - 1, min(limit, len(index))).round()})
ds = SampleDataset(index, cfg.cameras_needed, cfg.inputs.voxel_size, cfg.inputs.bounds, classes=cfg.classes)
changed = np.zeros(2)
true_best = np.zeros(2)
n = 0
with torch.no_grad():
    for i in picks:
        sample = ds[i]
        vox = []
        for text in INSTRUCTIONS:
            batch = collate([{**sample, "instruction": text}])
            inputs = build_inputs(batch, cfg.inputs, language, "cpu")
            decoded = decode_actions(agent.act(agent.encode(inputs), inputs), cfg)[0]
            pos = np.stack([decoded.arms[a].pos for a in ARMS])
            vox.append(world_to_voxel(pos, cfg.inputs.bounds, cfg.inputs.voxel_size))  # [2, 3]
        vox = np.stack(vox)  # [3 instructions, 2 arms, 3]
        true = INSTRUCTIONS.index(sample["instruction"])
        target = sample["target"]["trans_index"]  # [2, 3]
        changed += [(np.abs(vox[:, a] - vox[true, a]).max(-1) > 1).any() for a in range(2)]
        err = np.abs(vox - target[None]).max(-1)  # [3, 2]
        true_best += [err[true, a] < np.delete(err[:, a], true).min() for a in range(2)]
        n += 1
print(f"{ckpt} (step {step}), {n} held-out samples of {data}")
for a, arm in enumerate(ARMS):
    print(
        f"  {arm}: target moves by more than a voxel under another instruction in {changed[a] / n:.0%};"
        f" the true instruction's decode strictly nearest the expert's in {true_best[a] / n:.0%}"
    )
