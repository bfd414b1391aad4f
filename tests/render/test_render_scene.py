"""The renderer re-renders a real simulator view from that view's own RGB-D point cloud."""

import numpy as np
import pytest
import torch

from _scenes import gaussians_from_rgbd, psnr
from mgpp.geometry.cameras import invert_rigid
from mgpp.render import rasterize
from mgpp.sim.env import BimanualEnv
from mgpp.sim.types import CAMERAS


@pytest.fixture(scope="module")
def observation():
    env = BimanualEnv("bimanual_lift_tray", resolution=128, cameras=list(CAMERAS))
    return env.reset(seed=3)


@pytest.mark.parametrize("camera", CAMERAS)  # all six, as the README says
def test_rgbd_point_cloud_rerenders_its_view(observation, camera):
    frame = observation.cameras[camera]
    g = gaussians_from_rgbd(frame.rgb, frame.depth, frame.intrinsics, frame.extrinsics, pixel_scale=0.1)
    assert len(g["means"]) > 0.9 * 128 * 128  # nearly every pixel sees a surface
    viewmats = invert_rigid(torch.from_numpy(frame.extrinsics)).float()[None]
    Ks = torch.from_numpy(frame.intrinsics)[None]
    colors, depth, alpha = rasterize(**g, viewmats=viewmats, Ks=Ks, width=128, height=128)
    target = torch.from_numpy(frame.rgb).float() / 255.0
    assert psnr(colors[0], target) >= 25.0
    valid = torch.from_numpy(np.isfinite(frame.depth) & (frame.depth > 0))
    err = (depth[0, ..., 0] - torch.from_numpy(frame.depth)).abs()[valid]
    assert err.median().item() < 0.01  # metres
    assert alpha[0, ..., 0][valid].min().item() > 0.9


def test_point_cloud_seen_from_another_camera_is_not_that_camera(observation):
    """Guard against a PSNR that passes for any image: the front cloud rendered elsewhere must differ."""
    front, other = observation.cameras["front"], observation.cameras["overhead"]
    g = gaussians_from_rgbd(front.rgb, front.depth, front.intrinsics, front.extrinsics, pixel_scale=0.1)
    colors, _, _ = rasterize(**g, viewmats=invert_rigid(torch.from_numpy(other.extrinsics)).float()[None],
                             Ks=torch.from_numpy(other.intrinsics)[None], width=128, height=128)  # fmt: skip
    assert psnr(colors[0], torch.from_numpy(front.rgb).float() / 255.0) < 20.0
