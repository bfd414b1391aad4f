"""Render ceiling: the PSNR Gaussians at the anchor points reach with nothing learned.

.venv/bin/python bench/render_ceiling.py --data data/lift_tray_val [--samples 3] [--points 4096 16384]
    [--anchors front front+overhead] [--scales 0.002 0.005 0.01] [--opacities 0.5 0.9] [--footprints 0.5 1]
    [--eps2d 0.3 0.03]

Every Gaussian sits exactly at its anchor (a back-projected pixel of an anchor camera inside the scene
bounds) with that pixel's true colour, an isotropic scale and one opacity for all; the set is rendered
(with each given rasterizer low-pass eps2d) into the front and overhead cameras and scored like `mgpp diagnose`'s ``current_psnr_inbounds`` (PSNR
on the pixels whose depth lies inside the bounds). A regressor that predicts colours, scales and
opacities can do better than one uniform setting (and its offsets, up to 4 cm, and scales, up to 5 cm,
can blur over pixels no anchor reaches), so this is not a strict bound: it measures what the anchor
set (which cameras, how many points) allows sharply, before any training.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools

import torch

from _machine import machine
from mgpp.data.samples import SampleDataset, build_samples, collate
from mgpp.models.configuration_mgpp import AgentConfig
from mgpp.models.gaussians import Gaussians, render_gaussians, select_anchor_index
from mgpp.models.inputs import batch_row, build_inputs
from mgpp.models.modeling_mgpp import _view_layout
from mgpp.render.projection import EPS2D
from mgpp.train.validation import _inbounds, _psnr

CAMERAS = ("front", "overhead")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a dataset folder (held-out demos)")
    ap.add_argument("--samples", type=int, default=3, help="evenly spaced samples to average over")
    ap.add_argument("--anchors", nargs="+", default=["front", "front+overhead"], help="anchor camera sets")
    ap.add_argument("--points", type=int, nargs="+", default=[4096, 16384], help="Gaussians per sample")
    ap.add_argument("--scales", type=float, nargs="+", default=[0.002, 0.005, 0.01], help="std (m)")
    ap.add_argument("--opacities", type=float, nargs="+", default=[0.5, 0.9])
    ap.add_argument(
        "--footprints", type=float, nargs="*", default=[],
        help="also: per-anchor std = F x its pixel's footprint (depth / focal length) for each F given",
    )  # fmt: skip
    ap.add_argument(
        "--eps2d", type=float, nargs="+", default=[EPS2D],
        help="rasterizer low-pass (px^2 added to each 2D covariance; render.eps2d); default 3DGS's 0.3",
    )  # fmt: skip
    args = ap.parse_args()
    torch.manual_seed(0)
    cfg = AgentConfig()
    index = build_samples([args.data], cfg.cameras_needed)
    ds = SampleDataset(
        index, cfg.cameras_needed, cfg.inputs.voxel_size, cfg.inputs.bounds, classes=cfg.classes
    )
    picks = torch.linspace(0, len(ds) - 1, args.samples).round().long().tolist()
    print(f"machine: {machine()}")
    print(f"{len(picks)} samples of {args.data}; PSNR (dB) on in-bounds pixels, mean over samples")
    print(
        f"{'anchors':<16} {'points':>6} {'scale':>6} {'opac':>5} {'eps2d':>5}  "
        + "  ".join(f"{c:>8}" for c in CAMERAS)
    )
    for anchors in args.anchors:
        first, *more = anchors.split("+")
        icfg = dataclasses.replace(cfg.inputs, anchor_camera=first, anchor_cameras=tuple(more))
        inputs = [build_inputs(collate([ds[i]]), icfg, None) for i in picks]
        sizes = [("scale", s) for s in args.scales] + [("footprint", f) for f in args.footprints]
        grid = itertools.product(args.points, sizes, args.opacities, args.eps2d)
        for n, (kind, scale), opacity, eps2d in grid:
            psnr = {c: [] for c in CAMERAS}
            for inp in inputs:
                idx = select_anchor_index(
                    inp["anchor_points"], inp["anchor_valid"], n, torch.Generator().manual_seed(0)
                )

                def pick(x: torch.Tensor, idx: torch.Tensor = idx) -> torch.Tensor:
                    return x.gather(1, idx[..., None].expand(-1, -1, x.shape[-1]))

                g = Gaussians(
                    means=pick(inp["anchor_points"]),
                    quats=torch.tensor([1.0, 0.0, 0.0, 0.0]).expand(1, n, 4).contiguous(),
                    scales=(
                        torch.full((1, n, 3), scale)
                        if kind == "scale"
                        else (scale * pick(_footprint(inp, icfg.anchor_sources))).expand(1, n, 3)
                    ),
                    opacities=torch.full((1, n), opacity),
                    colors=pick(inp["anchor_colors"]),
                    logits=None,
                    features=torch.zeros(1, n, 1),
                )
                for cam in CAMERAS:
                    frame = batch_row(inp["obs"][cam], 0)
                    view = _view_layout(frame["rgb"][:, None], None, frame["intrinsics"][:, None],
                                        frame["extrinsics"][:, None], None)  # fmt: skip
                    h, w = view["rgb"].shape[2:4]
                    rgb = render_gaussians(g, view["viewmats"], view["Ks"], w, h, eps2d=eps2d)["rgb"][0, 0]
                    psnr[cam].append(
                        _psnr(rgb, view["rgb"][0, 0], _inbounds(inp["obs"][cam], 0, cfg.inputs.bounds))
                    )
            row = "  ".join(f"{sum(v) / len(v):>8.1f}" for v in psnr.values())
            size = f"{scale:>6.3f}" if kind == "scale" else f"{scale:>5.1f}f"
            print(f"{anchors:<16} {n:>6} {size} {opacity:>5.2f} {eps2d:>5.2f}  {row}")


def _footprint(inp: dict, cameras: tuple[str, ...]) -> torch.Tensor:  # [1, P, 1] metres per pixel
    """Each anchor pixel's footprint: its depth over its camera's focal length (x), in anchor order."""
    parts = [
        inp["obs"][c]["depth"].reshape(1, -1, 1).float() / inp["obs"][c]["intrinsics"][:, 0, 0].float()
        for c in cameras
    ]
    return torch.cat(parts, 1).clamp(min=1e-4)


if __name__ == "__main__":
    main()
