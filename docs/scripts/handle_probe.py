"""Where does lift_tray's skipped close come from? An experiment, not a feature: for each stored demo, send
its own first K action keyframes (discretized as a policy's would be, or as stored) through the evaluation
executor, observe, and decode the policy there as `mgpp eval` does (time feature = K actions taken). Beside
it, the policy decoded on the demo's own stored frame at that keyframe (what `mgpp diagnose` scores). Prints
per demo whether each decode closes in place (both arms' targets within 3 cm of where they are, both
grippers closed) or goes elsewhere, and counts two hybrids: the reached state's images with the stored
frame's arm states (proprio and pose), and the other way round. Used for runs BD and BF in docs/experiments.md.

.venv/bin/python docs/scripts/handle_probe.py CHECKPOINT DATA_DIR [K=2] [--stored]
"""

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from mgpp.data.dataset import entry_path, load_manifest
from mgpp.data.episode import frame_observation, read_episode
from mgpp.data.replayed import replay_actions
from mgpp.data.samples import action_keyframes
from mgpp.eval.rollout import load_agent, observation_batch
from mgpp.models.inputs import build_inputs
from mgpp.models.language import LanguageEncoder
from mgpp.sim.env import BimanualEnv
from mgpp.sim.types import ARMS

args = [a for a in sys.argv[1:] if not a.startswith("--")]
ckpt, data = args[0], Path(args[1])
K = int(args[2]) if len(args) > 2 else 2
discretize = "--stored" not in sys.argv
torch.set_num_threads(2)
agent, _, _, _ = load_agent(ckpt)
cfg = agent.cfg
language = LanguageEncoder.from_config(cfg.language)
cams = list(dict.fromkeys((*cfg.inputs.cameras, *cfg.inputs.anchor_sources)))


def stays(obs_pos: np.ndarray, action) -> bool:  # noqa: ANN001
    return all(np.linalg.norm(action.arms[a].pos - obs_pos[j]) < 0.03 for j, a in enumerate(ARMS))


def closes_in_place(obs_pos: np.ndarray, action) -> bool:  # noqa: ANN001
    return stays(obs_pos, action) and all(action.arms[a].gripper_open < 0.5 for a in ARMS)


def describe(obs_pos: np.ndarray, action) -> str:  # noqa: ANN001
    closed = [action.arms[a].gripper_open < 0.5 for a in ARMS]
    z = "/".join(f"{action.arms[a].pos[2]:.2f}" for a in ARMS)
    kind = (
        "CLOSE-IN-PLACE"
        if closes_in_place(obs_pos, action)
        else ("stay" if stays(obs_pos, action) else "move")
    )
    return f"{kind:14s} z {z} closed {closed}"


def decode(obs, instruction: str, taken: int):  # noqa: ANN001, ANN201
    agent.reset()
    batch = build_inputs(observation_batch(obs, instruction, taken, cams), cfg.inputs, language)
    (action,) = agent.select_action(batch)
    return action


env = None
counts = {"live": 0, "stored": 0, "live_images+stored_arms": 0, "stored_images+live_arms": 0, "n": 0}
manifest = load_manifest(data)
for entry in manifest["episodes"]:
    path = entry_path(data, entry)
    rec = read_episode(path, load_images=True)
    if env is None:
        env = BimanualEnv(rec.task, resolution=rec.resolution, cameras=cams)
    obs = env.reset(rec.seed, variation=rec.variation, images=False)
    for action in replay_actions(rec, discretize, cfg.inputs.voxel_size, cfg.inputs.bounds)[:K]:
        res = env.step(action, images=False)
        obs = res.obs
    obs.cameras = env.observe(cams).cameras
    instruction = env.instruction()
    live = decode(obs, instruction, K)
    live_pos = np.stack([obs.arms[a].eef_pos for a in ARMS])
    # the demo's stored frame at its K-th action keyframe (the start frame training and diagnose use)
    step = int(action_keyframes(rec)[K - 1])
    where = {int(s): i for i, s in enumerate(rec.frame_index)}
    frame = frame_observation(rec, where[step]) if step in where else None
    line = f"seed {rec.seed}: live  {describe(live_pos, live)}"
    counts["n"] += 1
    counts["live"] += closes_in_place(live_pos, live)
    if frame is not None:
        stored = decode(frame, instruction, K)
        spos = np.stack([frame.arms[a].eef_pos for a in ARMS])
        line += f" | stored {describe(spos, stored)}"
        counts["stored"] += closes_in_place(spos, stored)
        # hybrids: which half of the observation carries the difference, the images or the arm states
        # (proprio: gripper bit, finger joints; pose)?
        live_imgs = decode(replace(obs, arms=frame.arms), instruction, K)
        stored_imgs = decode(replace(frame, arms=obs.arms), instruction, K)
        counts["live_images+stored_arms"] += closes_in_place(spos, live_imgs)
        counts["stored_images+live_arms"] += closes_in_place(live_pos, stored_imgs)
    print(line, flush=True)
if env is not None:
    env.close()
print(counts)
