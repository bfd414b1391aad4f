"""`mgpp render`: PNG grids of what a checkpoint's agent renders and predicts for the samples of one
stored episode (the grid: `mgpp.models.scene_grid`; its caption strip and PNG writing: `mgpp.render.grids`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from mgpp.errors import UserError
from mgpp.fileio import make_dir
from mgpp.models.scene_grid import COLUMNS, scene_grid
from mgpp.render.grids import with_header, write_png


def render_episode(
    checkpoint: str | Path,
    data: str | Path,  # dataset folder (from `mgpp collect`)
    episode: int,  # episode index in the folder's manifest
    out: str | Path,
    frames: Sequence[int] | None = None,  # stored-frame positions to draw (default: every sample start)
    device: str = "cpu",  # where the agent renders: cpu, cuda, cuda:N or auto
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
    from mgpp.train.distributed import pick_device

    dev = pick_device(device)
    agent, _, ckpt, step = load_agent(checkpoint, dev)
    if agent.regressor is None:
        raise UserError(f"{ckpt}: method {agent.cfg.method!r} has no Gaussian branch to render")
    manifest = load_manifest(Path(data))
    entry = next((e for e in manifest["episodes"] if isinstance(e, dict) and e.get("index") == episode), None)
    if entry is None:
        raise UserError(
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
            raise UserError(f"{path}: none of the frames {sorted(wanted)} starts a sample")
    ds = SampleDataset(SampleIndex(samples), CAMERAS, agent.cfg.inputs.voxel_size, agent.cfg.inputs.bounds,
                       classes=agent.cfg.classes)  # fmt: skip
    language = LanguageEncoder.from_config(agent.cfg.language, dev)
    out = Path(out)
    make_dir(out)
    written = []
    for k in range(len(ds)):
        s = samples[k]
        batch = build_inputs(collate([ds[k]]), agent.cfg.inputs, language, dev)
        grid = scene_grid(agent, batch, CAMERAS)
        file = out / f"episode{episode:03d}_frame{s.start_step:04d}_to{s.next_step:04d}.png"
        title = (
            f"{agent.cfg.method} @ step {step}: {path.name}, frame {s.start_step} -> keyframe {s.next_step}"
        )
        write_png(with_header(grid, COLUMNS, title), file)
        written.append(file)
    return written
