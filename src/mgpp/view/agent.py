"""A checkpoint on each step of the viewer's timeline: the Gaussians it regresses, the leader's and
follower's predicted next-keyframe Gaussians (under the step's target action: the expert's next keyframe
on an episode, the executed action on a rollout, as `mgpp render` drives them), each arm's translation
heatmap and the targets its recommended decoding picks (`mgpp.models.decoding`, as evaluation decodes)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from mgpp.eval.rollout import load_agent
from mgpp.models.decoding import Decoder, recommended_decoding
from mgpp.models.gaussians import Gaussians
from mgpp.models.inputs import build_inputs
from mgpp.models.language import LanguageEncoder
from mgpp.sim.types import ARMS
from mgpp.train.distributed import pick_device
from mgpp.view.content import covariances
from mgpp.view.source import ViewSource

# Heatmap voxels kept per arm and step, most probable first, until this much probability mass (or the
# cap): a thresholded cloud is then drawn from them without running the network again
HEAT_MASS = 0.999
HEAT_MAX_VOXELS = 20_000


@dataclass
class SplatSet:
    """One set of Gaussians as the browser draws them."""

    centers: np.ndarray  # [N, 3] float32 world
    covariances: np.ndarray  # [N, 3, 3] float32
    rgb: np.ndarray  # [N, 3] float32 in [0, 1]
    opacity: np.ndarray  # [N, 1] float32 in (0, 1)
    labels: np.ndarray | None  # [N] int64 argmax of the instance logits; None without an instance head


@dataclass
class AgentStep:
    gaussians: SplatSet | None  # None: the method has no Gaussian branch (peract2)
    leader: SplatSet | None  # the stabilizing arm's motion only (hierarchical world model)
    follower: SplatSet | None  # the predicted next keyframe (both arms)
    heat: dict[str, tuple[np.ndarray, np.ndarray]]  # arm -> (flat voxel indices [K], probabilities [K])
    decoded: dict[str, np.ndarray]  # pos [2, 3], quat [2, 4] xyzw, gripper_open [2], ignore_collisions [2]
    repairs: list[str] = field(default_factory=list)  # decoding repairs that changed this step's choice


@dataclass
class AgentView:
    method: str
    checkpoint: Path
    train_step: int
    classes: dict[str, int]  # instance class name -> label id (the Gaussians' colouring by role)
    voxel_size: int
    bounds: tuple[float, ...]
    steps: list[AgentStep | None]  # per timeline step; None where the step has no sample (the last)


def splat_set(g: Gaussians) -> SplatSet:
    """Batch row 0 of ``g`` as numpy arrays."""
    labels = None if g.logits is None else g.logits[0].argmax(-1).cpu().numpy()
    return SplatSet(
        centers=g.means[0].float().cpu().numpy(),
        covariances=covariances(g.quats[0].float().cpu().numpy(), g.scales[0].float().cpu().numpy()),
        rgb=g.colors[0].float().clamp(0, 1).cpu().numpy(),
        opacity=g.opacities[0].float().cpu().numpy()[:, None],
        labels=labels,
    )


def heat_voxels(trans: torch.Tensor) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Each arm's heatmap ([1, 2, S, S, S] logits) as its most probable voxels (`HEAT_MASS`)."""
    out = {}
    probs = torch.softmax(trans[0].flatten(1).float(), dim=-1)  # [2, S^3]
    for j, arm in enumerate(ARMS):
        p, idx = torch.sort(probs[j], descending=True)
        keep = int(torch.searchsorted(torch.cumsum(p, 0), torch.tensor(HEAT_MASS)).item()) + 1
        keep = min(keep, HEAT_MAX_VOXELS, p.numel())
        out[arm] = (idx[:keep].cpu().numpy(), p[:keep].cpu().numpy())
    return out


@dataclass
class LoadedAgent:
    agent: Any  # MGPPAgent in eval mode
    full: dict  # the run's config.json
    path: Path  # the checkpoint folder
    train_step: int
    device: torch.device

    @property
    def resolution(self) -> int | None:
        """The image size the run trained on (what its evaluation rendered), if its config says."""
        r = (self.full.get("dataset") or {}).get("resolution")
        return int(r) if isinstance(r, int) else None


def load_view_agent(checkpoint: str | Path, device: str = "cpu") -> LoadedAgent:
    """The checkpoint's agent (one-line errors for a missing or damaged one, as `mgpp eval` gives)."""
    dev = pick_device(device)
    agent, full, path, train_step = load_agent(checkpoint, dev)
    return LoadedAgent(agent, full, path, train_step, dev)


def agent_view(loaded: LoadedAgent, source: ViewSource, progress: bool = True) -> AgentView:
    """Run the checkpoint on every step of ``source`` that has a next action."""
    agent, dev = loaded.agent, loaded.device
    language = LanguageEncoder.from_config(agent.cfg.language, dev)
    decoder = Decoder(recommended_decoding(loaded.full))
    decoder.reset()
    # a rollout's decoder remembers the step before (its no-op repair), as the evaluation's did; an
    # episode's steps are the expert's states, each decoded on its own (as validation does)
    remember = source.kind == "rollout"
    steps: list[AgentStep | None] = []
    for step in tqdm(source.steps, desc=f"{agent.cfg.method} on each step", disable=not progress):
        if step.sample is None:
            steps.append(None)
            continue
        with torch.no_grad():
            batch = build_inputs(step.sample(), agent.cfg.inputs, language, dev)
            steps.append(_agent_step(agent, decoder, batch, remember))
    return AgentView(
        method=agent.cfg.method,
        checkpoint=loaded.path,
        train_step=loaded.train_step,
        classes=dict(agent.cfg.classes),
        voxel_size=agent.cfg.inputs.voxel_size,
        bounds=tuple(agent.cfg.inputs.bounds),
        steps=steps,
    )


def _agent_step(agent: Any, decoder: Decoder, batch: dict, remember: bool) -> AgentStep:
    v = agent.encode(batch)
    scores = agent.act(v, batch)
    before = dict(decoder.repairs)
    (action,) = decoder.decode(agent, v, batch, scores, remember=remember)
    repairs = sorted(k for k, n in decoder.repairs.items() if n > before.get(k, 0))
    gaussians = leader = follower = None
    if agent.regressor is not None:
        g = agent.gaussians(v, batch)
        gaussians = splat_set(g)
        if agent.world_model is not None:
            lead, nxt = agent.predict_next(g, batch)
            leader = None if lead is None else splat_set(lead)
            follower = splat_set(nxt)
    decoded = {
        "pos": np.stack([np.asarray(action.arms[a].pos, np.float64) for a in ARMS]),
        "quat": np.stack([np.asarray(action.arms[a].quat, np.float64) for a in ARMS]),
        "gripper_open": np.array([action.arms[a].gripper_open for a in ARMS], np.float64),
        "ignore_collisions": np.array([action.arms[a].ignore_collisions for a in ARMS], np.float64),
    }
    return AgentStep(gaussians, leader, follower, heat_voxels(scores.trans), decoded, repairs)
