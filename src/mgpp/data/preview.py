"""A picture of one stored frame: for every camera, RGB | instance segmentation | depth."""

from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import numpy as np

from mgpp.data.episode import read_episode
from mgpp.fileio import make_dir

# distinct colours for instance ids 0.. (background black)
INSTANCE_PALETTE = np.array(
    [[0, 0, 0], [230, 159, 0], [86, 180, 233], [0, 158, 115], [240, 228, 66], [0, 114, 178]]
    + [[213, 94, 0], [204, 121, 167], [150, 150, 150], [120, 60, 20], [255, 255, 255]],
    np.uint8,
)


def frame_grid(episode: Path, frame: int = 0) -> np.ndarray:
    """[rows = cameras, 3 * W, 3] uint8 image of stored frame `frame` (a position in the stored frames)."""
    rec = read_episode(episode, frames=[frame])
    rows = []
    for cam in rec.cameras:
        f = {k: v[0] for k, v in rec.frames[cam].items()}
        seg = INSTANCE_PALETTE[np.asarray(f["seg"], int) % len(INSTANCE_PALETTE)]
        d = f["depth"]
        near, far = np.percentile(d, 1), np.percentile(d, 99)
        grey = (255 * (1 - np.clip((d - near) / max(far - near, 1e-6), 0, 1))).astype(np.uint8)
        rows.append(np.concatenate([f["rgb"], seg, np.repeat(grey[..., None], 3, -1)], axis=1))
    return np.concatenate(rows, axis=0)


def write_frame_grid(episode: Path, out: Path, frame: int = 0) -> Path:
    out = Path(out)
    make_dir(out.parent)
    imageio.imwrite(out, frame_grid(episode, frame))
    return out
