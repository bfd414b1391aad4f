import numpy as np
import pytest
import torch

from _scenes import surface_gaussians
from mgpp.geometry.cameras import invert_rigid
from mgpp.sim.cameras import intrinsics, look_at


def tabletop_points(m: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """A table top with two boxes and a ball: surface points [m, 3] and 6-channel colors (RGB + 3 logits)."""
    rng = np.random.default_rng(seed)
    parts, labels = [], []
    n_table = m // 2
    parts.append(
        np.c_[rng.uniform(-0.4, 0.4, n_table), rng.uniform(-0.6, 0.6, n_table), np.full(n_table, 0.8)]
    )
    labels.append(np.zeros(n_table, int))
    for k, (centre, half) in enumerate(
        [((0.0, -0.2, 0.86), (0.06, 0.06, 0.06)), ((0.1, 0.25, 0.9), (0.05, 0.12, 0.1))]
    ):
        pts = rng.uniform(-1, 1, (m // 5, 3))
        axis = rng.integers(0, 3, len(pts))
        pts[np.arange(len(pts)), axis] = np.sign(pts[np.arange(len(pts)), axis])  # push onto a face
        parts.append(np.asarray(centre) + pts * np.asarray(half))
        labels.append(np.full(len(pts), k + 1))
    rest = m - sum(len(p) for p in parts)
    d = rng.normal(size=(rest, 3))
    parts.append(np.array([-0.15, 0.1, 0.86]) + 0.06 * d / np.linalg.norm(d, axis=1, keepdims=True))
    labels.append(np.full(rest, 3))
    points = np.concatenate(parts)
    label = np.concatenate(labels)
    rgb = 0.5 + 0.5 * np.sin(points * np.array([23.0, 17.0, 31.0]) + label[:, None])
    logits = np.eye(4)[label][:, 1:] * 4.0 - 2.0
    return torch.tensor(points, dtype=torch.float32), torch.tensor(np.c_[rgb, logits], dtype=torch.float32)


def cameras(width: int, height: int, n: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    """n viewmats [n, 4, 4] and Ks [n, 3, 3] looking at the table from the front and the side."""
    eyes = [(-1.0, 0.0, 1.4), (0.2, -1.1, 1.3), (0.9, 0.6, 1.5)][:n]
    viewmats = torch.stack(
        [
            invert_rigid(torch.from_numpy(look_at(np.array(e), np.array([0.0, 0.0, 0.82])))).float()
            for e in eyes
        ]
    )
    K = torch.tensor(intrinsics(50.0, width, height), dtype=torch.float32)
    return viewmats, K[None].repeat(n, 1, 1)


@pytest.fixture
def tabletop():
    """Factory: (gaussians dict, viewmats, Ks) for n Gaussians on the table-top surface."""

    def make(n: int, width: int, height: int, n_cams: int = 2, seed: int = 0):
        points, colors = tabletop_points(max(4 * n, 1000), seed)
        g = surface_gaussians(points, colors, n, seed=seed)
        viewmats, Ks = cameras(width, height, n_cams)
        return g, viewmats, Ks

    return make
