"""Picture grids: rendered images and instance maps as uint8 panels, panels laid out in a grid under a
caption strip, PNG files. Used for TensorBoard images during training and for `mgpp render` reports."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from mgpp.data.preview import INSTANCE_PALETTE


def labels_rgb(labels: np.ndarray) -> np.ndarray:  # [H, W] int -> [H, W, 3] uint8
    return INSTANCE_PALETTE[labels % len(INSTANCE_PALETTE)]


def to_u8(img: torch.Tensor) -> np.ndarray:  # [H, W, 3] float in [0, 1]
    return (img.detach().clamp(0, 1).cpu().numpy() * 255).round().astype(np.uint8)


def panel_grid(rows: Sequence[Mapping[str, np.ndarray]], columns: Sequence[str]) -> np.ndarray:
    """Rows of named [H, W, 3] uint8 panels side by side in ``columns`` order, one row under the other;
    a column a row has no panel for is black."""
    out = []
    for panels in rows:
        black = np.zeros_like(next(iter(panels.values())))
        out.append(np.concatenate([panels.get(c, black) for c in columns], axis=1))
    return np.concatenate(out, axis=0)


def with_header(grid: np.ndarray, columns: Sequence[str], title: str = "") -> np.ndarray:
    """The grid with a caption strip above it: the title, then each column's name over its column."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = grid.shape[:2]
    dpi, strip_h = 100, 34
    fig = plt.figure(figsize=(w / dpi, strip_h / dpi), dpi=dpi)
    fig.patch.set_facecolor("black")
    fig.text(0.005, 0.75, title, va="center", ha="left", fontsize=7, color="white")
    for i, name in enumerate(columns):
        fig.text((i + 0.5) / len(columns), 0.25, name, va="center", ha="center", fontsize=7, color="white")
    fig.canvas.draw()
    strip = np.asarray(fig.canvas.buffer_rgba())[..., :3]
    plt.close(fig)
    return np.concatenate([strip[:strip_h, :w], grid], axis=0)


def write_png(grid: np.ndarray, path: str | Path) -> None:
    import imageio.v3 as iio

    iio.imwrite(path, grid)
