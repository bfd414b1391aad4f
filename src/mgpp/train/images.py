"""TensorBoard image grid of a training batch (front camera and one camera the input never sees alone)."""

from __future__ import annotations

import numpy as np

from mgpp.models.modeling_mgpp import MGPPAgent
from mgpp.models.scene_grid import scene_grid

LOGGED_CAMERAS = ("front", "overhead")  # rows of the training image grid (when the batch has them)


def training_grid(agent: MGPPAgent, inputs: dict) -> np.ndarray | None:
    cams = [c for c in LOGGED_CAMERAS if c in inputs["obs"]] or list(inputs["obs"])[:1]
    return scene_grid(agent, inputs, cams)
