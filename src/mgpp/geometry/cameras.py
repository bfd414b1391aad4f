"""Pinhole cameras in mgpp's conventions: OpenCV axes (x right, y down, z forward), pixel centres at +0.5."""

from __future__ import annotations

import math

import numpy as np

WORLD_UP = (0.0, 0.0, 1.0)  # mgpp's world frame is z-up (MuJoCo)


def look_at(eye: np.ndarray, target: np.ndarray, up: tuple | np.ndarray = WORLD_UP) -> np.ndarray:
    """Camera-to-world pose [4, 4] of a camera at `eye` looking at `target` (world z up by default)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    forward = target - eye
    if np.linalg.norm(forward) < 1e-9:
        raise ValueError("look_at: eye and target coincide")
    z = forward / np.linalg.norm(forward)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along `up`: any perpendicular right vector will do
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # image y points down
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], axis=1)
    pose[:3, 3] = eye
    return pose


def pinhole(fovy_deg: float, width: int, height: int) -> np.ndarray:
    """Intrinsics [3, 3] with square pixels and the principal point at the image centre."""
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2)
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
