"""Model inputs from a collated batch of real samples: voxel grid, anchors, language, bad depth."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from mgpp.data.collect import CollectConfig, collect
from mgpp.data.samples import SampleDataset, build_samples, collate
from mgpp.errors import UserError
from mgpp.geometry.pointcloud import backproject, backproject_batch
from mgpp.geometry.voxel import SCENE_BOUNDS, in_bounds, point_cloud, voxelize
from mgpp.models.inputs import InputConfig, build_inputs
from mgpp.sim.types import CAMERAS

RES = 32


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    out = tmp_path_factory.mktemp("inputs") / "lift"
    collect(
        CollectConfig("bimanual_lift_tray", 1, out, resolution=RES, cameras=tuple(CAMERAS), progress=False)
    )
    ds = SampleDataset(build_samples(out, CAMERAS), CAMERAS)
    return collate([ds[0], ds[len(ds) - 1]])


def test_batched_backprojection_equals_the_numpy_one(batch):
    f = batch["obs"]["over_shoulder_left"]
    pts, valid = backproject_batch(f["depth"], f["intrinsics"], f["extrinsics"])
    for b in range(2):
        ref, ok = backproject(f["depth"][b].numpy(), f["intrinsics"][b].numpy(), f["extrinsics"][b].numpy())
        assert np.array_equal(valid[b].numpy(), ok.reshape(-1))
        assert np.allclose(pts[b].numpy()[ok.reshape(-1)], ref[ok], atol=1e-5)


def test_voxel_grid_merges_all_input_cameras_like_the_per_sample_path(batch):
    cfg = InputConfig(voxel_size=20)
    out = build_inputs(batch, cfg, language=None)
    assert out["voxels"].shape == (2, 10, 20, 20, 20)
    for b in range(2):
        frames = {c: {k: v[b].numpy() for k, v in batch["obs"][c].items()} for c in CAMERAS}
        p, c = point_cloud(frames, CAMERAS)
        ref = voxelize(torch.from_numpy(p)[None], torch.from_numpy(c)[None], SCENE_BOUNDS, 20)[0]
        assert torch.equal(out["voxels"][b, 9], ref[9])  # same occupancy
        assert torch.allclose(out["voxels"][b], ref, atol=1e-5)
    assert out["voxels"][:, 9].sum() > 50  # the table top and the arms are in there


def test_anchors_are_the_front_cameras_points_inside_the_bounds(batch):
    out = build_inputs(batch, InputConfig(voxel_size=20), language=None)
    pts, valid = out["anchor_points"], out["anchor_valid"]
    assert pts.shape == (2, RES * RES, 3) and valid.shape == (2, RES * RES)
    assert valid.float().mean() > 0.3  # most of the front view is table and robots
    assert in_bounds(pts[valid][None], SCENE_BOUNDS).all()
    assert not valid[batch["obs"]["front"]["depth"].reshape(2, -1) > 5].any()


def test_more_anchor_cameras_append_their_points(batch):
    front = build_inputs(batch, InputConfig(voxel_size=20), language=None)
    both = build_inputs(
        batch, InputConfig(voxel_size=20, anchor_cameras=("overhead", "front")), language=None
    )
    n = RES * RES
    assert both["anchor_points"].shape == (2, 2 * n, 3)  # front once (deduplicated), then overhead
    for key in ("anchor_points", "anchor_colors", "anchor_valid"):
        assert torch.equal(both[key][:, :n], front[key])
    pts, valid = both["anchor_points"][:, n:], both["anchor_valid"][:, n:]
    assert valid.float().mean() > 0.3 and in_bounds(pts[valid][None], SCENE_BOUNDS).all()
    overhead = build_inputs(batch, InputConfig(voxel_size=20, anchor_camera="overhead"), language=None)
    for key in ("anchor_points", "anchor_colors", "anchor_valid"):
        assert torch.equal(both[key][:, n:], overhead[key])
    obs = {c: v for c, v in batch["obs"].items() if c != "overhead"}
    cfg = InputConfig(voxel_size=20, cameras=("front",), anchor_cameras=("overhead",))
    with pytest.raises(UserError, match="overhead"):
        build_inputs({**batch, "obs": obs}, cfg, language=None)


def test_nan_depth_is_dropped_with_a_count(batch, caplog):
    bad = {**batch, "obs": {**batch["obs"], "front": dict(batch["obs"]["front"])}}
    depth = bad["obs"]["front"]["depth"].clone()
    depth[0, :3, :5] = float("nan")
    depth[1, 0, 0] = float("inf")
    bad["obs"]["front"]["depth"] = depth
    with caplog.at_level(logging.WARNING, logger="mgpp.models.inputs"):
        out = build_inputs(bad, InputConfig(voxel_size=20), language=None)
    assert "dropped 16 non-finite depth values" in caplog.text
    assert torch.isfinite(out["voxels"]).all()
    assert not out["anchor_valid"][0, :5].any()


def test_missing_camera_names_it(batch):
    obs = {c: v for c, v in batch["obs"].items() if c != "wrist_right"}
    with pytest.raises(UserError, match="wrist_right"):
        build_inputs({**batch, "obs": obs}, InputConfig(voxel_size=20), language=None)


def test_language_tokens_come_with_the_batch(batch):
    from mgpp.models.language import LanguageEncoder

    out = build_inputs(batch, InputConfig(voxel_size=20), LanguageEncoder(max_tokens=16))
    assert out["lang_tokens"].shape == (2, 16, 384)
    assert out["lang_mask"].shape == (2, 16) and out["lang_mask"].any(1).all()
    assert torch.equal(out["lang_pooled"][0], out["lang_pooled"][1])  # one task, one instruction
