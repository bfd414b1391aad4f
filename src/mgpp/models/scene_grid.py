"""What the agent's Gaussian branch sees, as a picture: per camera, truth | render | instance map |
predicted futures | truth.

Every panel is rendered from the dataset's real camera pose of that camera (current frame for the
current scene, next keyframe for the predictions), so a camera not used for supervision is a novel view.
Training logs it to TensorBoard (`mgpp.train.images`); `mgpp render` writes it as PNGs
(`mgpp.eval.figures`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from mgpp.models.inputs import batch_row
from mgpp.models.modeling_mgpp import MGPPAgent
from mgpp.render.grids import labels_rgb, panel_grid, to_u8

COLUMNS = ("truth", "render", "instances", "leader", "follower", "next truth")


@torch.no_grad()
def scene_grid(
    agent: MGPPAgent,
    inputs: dict,  # build_inputs output (batch with next_obs and action for the prediction columns)
    cameras: Sequence[str] | None = None,  # rows; None = every camera in the batch
    sample: int = 0,  # which batch row
) -> np.ndarray | None:  # [rows * H, cols * W, 3] uint8, or None for a method without Gaussians
    """One row per camera: truth | current render | rendered instance map | leader | follower | next truth.

    Columns a method does not have (no instance logits, no leader) are left black.
    """
    if agent.regressor is None:
        return None
    one = batch_row(inputs, sample)
    out = agent.scene(one)
    rows = []
    for cam in list(cameras or one["obs"].keys()):
        cur = agent.camera_view(one["obs"][cam], cam)
        r = agent.render_views(out["gaussians"], cur)
        panels = {"truth": to_u8(cur["rgb"][0, 0]), "render": to_u8(r["rgb"][0, 0])}
        if "logits" in r:
            panels["instances"] = labels_rgb(r["logits"][0, 0].argmax(-1).cpu().numpy())
        if "next" in out and "next_obs" in one:
            nxt = agent.camera_view(one["next_obs"][cam], cam)
            panels["follower"] = to_u8(agent.render_views(out["next"], nxt)["rgb"][0, 0])
            if out.get("leader") is not None:
                panels["leader"] = to_u8(agent.render_views(out["leader"], nxt)["rgb"][0, 0])
            panels["next truth"] = to_u8(nxt["rgb"][0, 0])
        rows.append(panels)
    return panel_grid(rows, COLUMNS)
