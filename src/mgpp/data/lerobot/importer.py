"""`mgpp import --format lerobot IN OUT`: a LeRobotDataset (v3) written by `mgpp export` read back into a
dataset folder of ours, so it trains to the same samples (RGB within the video codec's tolerance;
depth, masks, calibration, states, actions, keyframes and waypoints exact).

mgpp trains on every camera's RGB-D with its calibration, so a LeRobot dataset without depth or
calibration is refused in one line naming what is missing; so is one without the per-episode metadata
only `mgpp export` writes (seed, keyframes, the expert's waypoints, instance names). Resumable as
`mgpp collect` is: episodes are written one at a time and listed in the manifest, and a rerun of the
same command continues after the last one listed.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from mgpp.data.dataset import (
    MANIFEST,
    episode_entry,
    episode_path,
    leftover_tmp_files,
    load_manifest,
    write_manifest,
)
from mgpp.data.episode import SCHEMA_VERSION, WAYPOINT_FIELDS, EpisodeRecord, write_episode
from mgpp.data.lerobot import layout as L
from mgpp.data.lerobot.video import decode
from mgpp.errors import UserError
from mgpp.fileio import lock_file, writer_lock

COMMAND = "import"
MGPP_COLUMNS = (
    "keyframe_indices",
    "mgpp/seed",
    "mgpp/variation",
    "mgpp/success",
    "mgpp/replayed",
    "mgpp/stored_frames",
    "mgpp/instance_names",
    "mgpp/roles",
    *(f"mgpp/waypoints/{k}" for k in WAYPOINT_FIELDS),
)


def load_info(src: Path) -> dict:
    """meta/info.json of a LeRobot v3 dataset folder; a one-line UserError for anything else."""
    path = src / L.INFO
    if not path.is_file():
        hint = " (an unfinished mgpp export: rerun it)" if (src / ".mgpp_export.json").is_file() else ""
        raise UserError(f"{src}: no {L.INFO}, so not a LeRobot dataset{hint}")
    try:
        info = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: not valid JSON ({e})") from None
    version = str(info.get("codebase_version", "?")) if isinstance(info, dict) else "?"
    if not version.startswith("v3."):
        raise UserError(f"{path}: codebase_version {version}; mgpp reads LeRobot v3.x datasets")
    if not isinstance(info.get("features"), dict):
        raise UserError(f"{path}: no 'features' object")
    return info


def check_trainable(src: Path, info: dict) -> list[str]:
    """The cameras of a LeRobot dataset mgpp can train on; a one-line UserError naming what is missing."""
    feats = info["features"]
    prefix = "observation.images."
    cameras = [
        k[len(prefix) :] for k, f in feats.items() if k.startswith(prefix) and f.get("dtype") == "video"
    ]
    if not cameras:
        raise UserError(f"{src}: no camera videos (observation.images.*); mgpp trains on RGB-D cameras")
    missing = []
    no_depth = [c for c in cameras if L.depth_key(c) not in feats]
    no_calib = [c for c in cameras if L.intrinsics_key(c) not in feats or L.extrinsics_key(c) not in feats]
    no_mask = [c for c in cameras if L.mask_key(c) not in feats]
    for what, cams in (("depth", no_depth), ("calibration (intrinsics, extrinsics)", no_calib)):
        if cams:
            missing.append(f"no {what} for camera{'s' if len(cams) > 1 else ''} {', '.join(cams)}")
    if no_mask:
        missing.append(f"no instance masks for {', '.join(no_mask)}")
    if missing:
        raise UserError(
            f"{src}: {'; '.join(missing)}: mgpp builds its scene from every camera's depth and calibration"
        )
    state = feats.get(L.STATE_KEY, {})
    if state.get("names") != L.state_names():
        raise UserError(
            f"{src}: observation.state is not mgpp's {len(L.state_names())}-value layout of both Pandas "
            "(joint positions and velocities, end-effector pose, gripper per arm)"
        )
    if not isinstance(info.get("mgpp"), dict) or not isinstance(info["mgpp"].get("manifest"), dict):
        raise UserError(
            f"{src}: {L.INFO} has no 'mgpp' section (task, arm roles, instructions): only a dataset "
            "written by `mgpp export` can be imported"
        )
    return cameras


def _episode_rows(src: Path) -> list[dict]:
    files = sorted((src / "meta" / "episodes").glob("*/*.parquet"))
    if not files:
        raise UserError(f"{src}: no meta/episodes/*/*.parquet")
    table = pa.concat_tables([pq.read_table(f) for f in files])
    missing = [c for c in MGPP_COLUMNS if c not in table.column_names]
    if missing:
        raise UserError(
            f"{src}: meta/episodes lacks {', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}: "
            "only a dataset written by `mgpp export` carries the keyframes and waypoints mgpp trains on"
        )
    keep = [c for c in table.column_names if not c.startswith("stats/")]
    return sorted(table.select(keep).to_pylist(), key=lambda r: r["episode_index"])


def _array(table: pa.Table, key: str, dtype: type) -> np.ndarray:
    """A column of (nested) lists as one array [rows, ...] of ``dtype``."""
    col = table[key].combine_chunks()
    shape = [len(col)]
    while (
        pa.types.is_list(col.type)
        or pa.types.is_fixed_size_list(col.type)
        or pa.types.is_large_list(col.type)
    ):
        n = len(col)
        col = col.flatten()
        shape.append(len(col) // n if n else 0)
    return np.asarray(col.to_numpy(zero_copy_only=False), dtype).reshape(shape)


def _record(src: Path, info: dict, manifest: dict, row: dict, cameras: list[str]) -> EpisodeRecord:
    """Episode ``row`` of ``src`` as our record: the stored frames' images, every step's proprioception."""
    k = int(row["episode_index"])
    where = f"{src}: episode {k}"
    file = src / info["data_path"].format(
        chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]
    )
    table = pq.read_table(file, filters=[("episode_index", "=", k)])
    order = np.argsort(table["frame_index"].to_numpy())
    table = table.take(pa.array(order))
    t = int(row["length"])
    if table.num_rows != t or not np.array_equal(table["frame_index"].to_numpy(), np.arange(t)):
        raise UserError(f"{where}: {file} holds {table.num_rows} frames, not frames 0..{t - 1}")
    dense = L.unpack_state(_array(table, L.STATE_KEY, np.float32))
    sim = _array(table, L.SIM_STATE_KEY, np.float64) if L.SIM_STATE_KEY in table.column_names else None
    dense["sim_state"] = np.zeros((t, 0)) if sim is None else sim
    stored = np.asarray(row["mgpp/stored_frames"], np.int64)
    if stored.size and (stored.min() < 0 or stored.max() >= t):
        raise UserError(f"{where}: stored frames {stored.min()}..{stored.max()} outside its {t} frames")
    rows = table.take(pa.array(stored))
    r = int(manifest["resolution"])
    frames = {}
    for cam in cameras:
        key = L.image_key(cam)
        video = src / info["video_path"].format(
            video_key=key,
            chunk_index=row[f"videos/{key}/chunk_index"],
            file_index=row[f"videos/{key}/file_index"],
        )
        try:
            rgb = decode(video, r)
        except ValueError as e:
            raise UserError(f"{video}: {e}") from None
        first = round(float(row.get(f"videos/{key}/from_timestamp", 0.0)) * info["fps"])
        if len(rgb) < first + t:
            raise UserError(f"{video}: {len(rgb)} frames, episode {k} needs frames {first}..{first + t - 1}")
        frames[cam] = {
            "rgb": np.ascontiguousarray(rgb[first + stored]),
            "depth": _array(rows, L.depth_key(cam), np.float32),
            "seg": _array(rows, L.mask_key(cam), np.int16),
            "intrinsics": _array(rows, L.intrinsics_key(cam), np.float32),
            "extrinsics": _array(rows, L.extrinsics_key(cam), np.float32),
        }
    w = len(row["mgpp/waypoints/active_arm"])
    waypoints = {
        name: np.asarray(row[f"mgpp/waypoints/{name}"], dtype).reshape(w, *shape)
        for name, (shape, dtype) in WAYPOINT_FIELDS.items()
    }
    return EpisodeRecord(
        task=manifest["task"],
        seed=int(row["mgpp/seed"]),
        variation=int(row["mgpp/variation"]),
        instruction=str(row["tasks"][0]),
        success=bool(row["mgpp/success"]),
        resolution=r,
        cameras=list(cameras),
        dense=dense,
        keyframes=np.asarray(row["keyframe_indices"], np.int64),
        frame_index=stored,
        frames=frames,
        waypoints=waypoints,
        instance_names={int(i): n for i, n in json.loads(row["mgpp/instance_names"]).items()},
        roles=json.loads(row["mgpp/roles"]),
        replayed=bool(row["mgpp/replayed"]),
    )


def _start(out: Path, src: Path, manifest: dict) -> dict:
    """The manifest to continue: an earlier import's of the same source, or a new one."""
    if (out / MANIFEST).is_file():
        held = load_manifest(out)
        if held.get("imported_from") != manifest["imported_from"]:
            raise UserError(f"{out}: holds a dataset not imported from {src}; import into a new folder")
        return held
    others = [p.name for p in out.iterdir() if p.name != lock_file(out, COMMAND).name]
    if others:
        raise UserError(f"{out}: is not empty ({', '.join(sorted(others)[:3])}); import into a new folder")
    return manifest


def import_lerobot(src: Path | str, out: Path | str, progress: bool = True) -> dict:
    """Read the LeRobot dataset at ``src`` into a dataset folder ``out``; returns its manifest."""
    src, out = Path(src), Path(out)
    info = load_info(src)
    cameras = check_trainable(src, info)
    rows = _episode_rows(src)
    source = info["mgpp"]["manifest"]
    if source.get("schema_version") != SCHEMA_VERSION or sorted(source.get("cameras", [])) != sorted(cameras):
        raise UserError(f"{src}: its mgpp manifest (schema, cameras) does not match its features")
    manifest = {**source, "episodes": [], "attempts": [], "imported_from": str(src.resolve())}
    manifest["cameras"] = list(source["cameras"])
    if out.exists() and not out.is_dir():
        raise UserError(f"{out} is a file, not a folder")
    with writer_lock(out, COMMAND):
        manifest = _start(out, src, manifest)
        for tmp in leftover_tmp_files(out):  # an interrupted write: that episode is redone
            tmp.unlink(missing_ok=True)
        (out / "episodes").mkdir(parents=True, exist_ok=True)
        done = len(manifest["episodes"])
        bar = tqdm(total=len(rows), initial=done, desc=f"import {src.name}", unit="ep", disable=not progress)
        for k in range(done, len(rows)):
            rec = _record(src, info, manifest, rows[k], manifest["cameras"])
            write_episode(episode_path(out, k), rec)
            manifest["episodes"].append(episode_entry(k, rec))
            manifest["attempts"].append({"seed": rec.seed, "success": rec.success, "error": None})
            write_manifest(out, manifest)
            bar.update(1)
        bar.close()
        write_manifest(out, manifest)
    return manifest
