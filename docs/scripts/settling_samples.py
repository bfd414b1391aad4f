"""Count the training samples that ask both arms to stay: the start frame within one voxel (50^3 grid at
the cpu bounds) of the target keyframe on every axis, for both arms, with both grippers unchanged.

.venv/bin/python docs/scripts/settling_samples.py DATASET_DIR [DATASET_DIR ...]

Such samples come from frames stored while the arms settle onto a keyframe; they teach the no-op that
`policy.avoid_noop` repairs at inference (docs/experiments.md, run AL).
"""

import sys

import numpy as np

from mgpp.data.episode import read_episode
from mgpp.data.samples import build_samples
from mgpp.geometry.voxel import CPU_VOXEL_SIZE, SCENE_BOUNDS, world_to_voxel

for folder in sys.argv[1:]:
    records = {}
    n = both = one = 0
    for s in build_samples(folder).samples:
        rec = records.get(s.file) or records.setdefault(s.file, read_episode(s.file, load_images=False))
        start, target = (
            world_to_voxel(rec.dense["eef_pos"][t], SCENE_BOUNDS, CPU_VOXEL_SIZE)
            for t in (s.start_step, s.next_step)
        )
        grips = [rec.dense["gripper_open"][t] > 0.5 for t in (s.start_step, s.next_step)]
        stays = (np.abs(start - target).max(-1) <= 1) & (grips[0] == grips[1])  # [2] per arm
        n, both, one = n + 1, both + bool(stays.all()), one + bool(stays.any())
    print(f"{folder}: {n} samples; both arms stay: {both} ({both / n:.1%}); at least one arm: {one}")
