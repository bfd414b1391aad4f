"""Picture grids of the Gaussian branch: per camera, truth | render | instance map | predicted futures | truth.

Used for TensorBoard image logging during training and for `mgpp render` reports. Every panel is rendered
from the dataset's real camera pose of that camera (current frame for the current scene, next keyframe
for the predictions), so a camera not used for supervision is a novel view.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from mgpp.data.preview import INSTANCE_PALETTE
from mgpp.geometry.cameras import invert_rigid
from mgpp.models.modeling_mgpp import MGPPAgent

COLUMNS = ("truth", "render", "instances", "leader", "follower", "next truth")


def _labels_rgb(labels: np.ndarray) -> np.ndarray:  # [H, W] int -> [H, W, 3] uint8
    return INSTANCE_PALETTE[labels % len(INSTANCE_PALETTE)]


def _to_u8(img: torch.Tensor) -> np.ndarray:  # [H, W, 3] float in [0, 1]
    return (img.detach().clamp(0, 1).cpu().numpy() * 255).round().astype(np.uint8)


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
    cams = list(cameras or one["obs"].keys())
    rows = []
    for cam in cams:
        cur = camera_view(one["obs"][cam])
        r = agent.render_views(out["gaussians"], cur)
        h, w = cur["rgb"].shape[2:4]
        black = np.zeros((h, w, 3), np.uint8)
        panels = {"truth": _to_u8(cur["rgb"][0, 0]), "render": _to_u8(r["rgb"][0, 0])}
        panels["instances"] = (
            _labels_rgb(r["logits"][0, 0].argmax(-1).cpu().numpy()) if "logits" in r else black
        )
        if "next" in out and "next_obs" in one:
            nxt = camera_view(one["next_obs"][cam])
            panels["follower"] = _to_u8(agent.render_views(out["next"], nxt)["rgb"][0, 0])
            if out.get("leader") is not None:
                panels["leader"] = _to_u8(agent.render_views(out["leader"], nxt)["rgb"][0, 0])
            panels["next truth"] = _to_u8(nxt["rgb"][0, 0])
        rows.append(np.concatenate([panels.get(c, black) for c in COLUMNS], axis=1))
    return np.concatenate(rows, axis=0)


def batch_row(inputs: dict, b: int) -> dict:
    """Batch row ``b`` of a (nested) batch, keeping a batch dimension of one."""
    if isinstance(inputs, dict):
        return {k: batch_row(v, b) for k, v in inputs.items()}
    if isinstance(inputs, torch.Tensor):
        return inputs[b : b + 1]
    if isinstance(inputs, list):
        return inputs[b : b + 1]
    return inputs


def camera_view(frame: dict) -> dict[str, torch.Tensor]:
    """One camera of a batch-of-one frame in the agent's view layout (V = 1), at full resolution."""
    c2w = frame["extrinsics"].float()[:, None]
    return {
        "rgb": frame["rgb"].float()[:, None] / 255.0,
        "labels": frame["labels"].long()[:, None] if "labels" in frame else None,
        "viewmats": invert_rigid(c2w),
        "Ks": frame["intrinsics"].float()[:, None],
        "c2w": c2w,
    }


def write_png(grid: np.ndarray, path: str | Path) -> None:
    import imageio.v3 as iio

    iio.imwrite(path, grid)


def render_episode(
    checkpoint: str | Path,
    data: str | Path,  # dataset folder (from `mgpp collect`)
    episode: int,  # episode index in the folder's manifest
    out: str | Path,
    frames: Sequence[int] | None = None,  # stored-frame positions to draw (default: every sample start)
) -> list[Path]:
    """PNG grids (every camera: truth | render | instances | leader | follower | next truth) for the
    samples of one stored episode, from the checkpoint's agent. Returns the files written."""
    from mgpp.data.dataset import check_belongs, entry_path, load_manifest
    from mgpp.data.episode import read_episode
    from mgpp.data.samples import SampleDataset, SampleIndex, collate, episode_samples
    from mgpp.eval.rollout import load_agent
    from mgpp.models.inputs import build_inputs
    from mgpp.models.language import LanguageEncoder
    from mgpp.sim.types import CAMERAS

    agent, _, ckpt, step = load_agent(checkpoint)
    if agent.regressor is None:
        raise ValueError(f"{ckpt}: method {agent.cfg.method!r} has no Gaussian branch to render")
    manifest = load_manifest(Path(data))
    entry = next((e for e in manifest["episodes"] if isinstance(e, dict) and e.get("index") == episode), None)
    if entry is None:
        raise ValueError(
            f"{Path(data) / 'manifest.json'}: no episode {episode} ({len(manifest['episodes'])} listed)"
        )
    path = entry_path(Path(data), entry)
    rec = read_episode(path, load_images=False)
    check_belongs(path, rec, manifest, entry)  # the same checks as the training index
    samples = episode_samples(path, rec)
    if frames is not None:
        wanted = set(frames)
        samples = [s for s in samples if s.start_pos in wanted]
        if not samples:
            raise ValueError(f"{path}: none of the frames {sorted(wanted)} starts a sample")
    ds = SampleDataset(SampleIndex(samples), CAMERAS, agent.cfg.inputs.voxel_size, agent.cfg.inputs.bounds,
                       classes=agent.cfg.classes)  # fmt: skip
    language = LanguageEncoder.from_config(agent.cfg.language)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for k in range(len(ds)):
        s = samples[k]
        batch = build_inputs(collate([ds[k]]), agent.cfg.inputs, language)
        grid = scene_grid(agent, batch, CAMERAS)
        file = out / f"episode{episode:03d}_frame{s.start_step:04d}_to{s.next_step:04d}.png"
        title = (
            f"{agent.cfg.method} @ step {step}: {path.name}, frame {s.start_step} -> keyframe {s.next_step}"
        )
        write_png(with_header(grid, COLUMNS, title), file)
        written.append(file)
    return written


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
