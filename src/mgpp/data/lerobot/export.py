"""`mgpp export --format lerobot DATASET OUT`: one of our dataset folders as a LeRobotDataset (v3.0).

Every control step becomes a frame. Our episodes store camera images at their stored frames only
(keyframes and every 10th step), so the steps in between are rendered again from the MuJoCo state the
episode records at every step, in a simulator built as `mgpp collect` built it; the stored frames are
written as stored. Each export checks that a render of the episode's first stored frame equals the
stored one, and info.json says what that check found.

Streaming and resumable: episodes are written one at a time (a data file and one video per camera,
each atomically), and ``OUT/.mgpp_export.json`` records the finished ones with their metadata. The
metadata files, and ``meta/info.json`` last of all, are written when every episode is done, and the
journal is then removed: a folder without info.json is an unfinished export (LeRobot cannot open it,
`mgpp import` refuses it) and the same command resumes it.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from mgpp.data.dataset import check_belongs, data_fingerprint, listed_files, load_manifest
from mgpp.data.episode import EpisodeRecord, read_episode
from mgpp.data.lerobot import layout as L
from mgpp.data.lerobot.video import DEFAULT_CRF, ENCODER, GOP, PIX_FMT, RGB_TOLERANCE, encode, video_info
from mgpp.errors import UserError
from mgpp.fileio import atomic_file, atomic_write_json, lock_file, writer_lock

JOURNAL = ".mgpp_export.json"
COMMAND = "export"
_MANIFEST_KEEP = ("episodes", "attempts")  # per-episode lists: the episodes metadata carries those


def fixed_lists(a: np.ndarray) -> pa.Array:
    """[N, ...] array as N nested fixed-size lists (what `datasets`' Sequence/Array2D features read)."""
    a = np.ascontiguousarray(a)
    arr: pa.Array = pa.array(a.reshape(-1))
    for n in reversed(a.shape[1:]):
        arr = pa.FixedSizeListArray.from_arrays(arr, n)
    return arr


class _Frames:
    """Every control step's camera data of an episode: the stored frames as stored, the others rendered."""

    def __init__(self, manifest: dict, fast_render: bool = True):
        self.manifest, self.fast_render = manifest, fast_render
        self.env = None

    def __call__(self, path: Path, rec: EpisodeRecord) -> tuple[dict[str, dict[str, np.ndarray]], dict]:
        from mgpp.sim.env import BimanualEnv

        states = rec.dense["sim_state"]
        if states.shape[1] == 0:
            raise UserError(
                f"{path}: records no simulator states (dense/sim_state is empty), so the control steps "
                "between its stored frames cannot be rendered for the videos"
            )
        if self.env is None:  # as `mgpp collect` built it (mgpp.data.collect.make_env)
            m = self.manifest
            self.env = BimanualEnv(
                m["task"], resolution=m["resolution"], cameras=m["cameras"], fast_render=self.fast_render
            )
        env, t, r = self.env, rec.num_control_steps, rec.resolution
        if states.shape[1] != env.sim_state().size:
            raise UserError(
                f"{path}: records simulator states of {states.shape[1]} values, but {rec.task}'s simulator "
                f"has {env.sim_state().size} (collected with another version of the task?)"
            )
        env.reset(rec.seed, variation=rec.variation, images=False)  # the variation's colours and sizes
        out = {
            cam: {
                "rgb": np.empty((t, r, r, 3), np.uint8),
                "depth": np.empty((t, r, r), np.float32),
                "seg": np.empty((t, r, r), np.int16),
                "intrinsics": np.empty((t, 3, 3), np.float32),
                "extrinsics": np.empty((t, 4, 4), np.float32),
            }
            for cam in rec.cameras
        }
        stored = {int(s): i for i, s in enumerate(rec.frame_index)}
        first = int(rec.frame_index[0])
        check = {}
        for step in range(t):
            if step in stored and step != first:
                for cam in rec.cameras:
                    for k, v in out[cam].items():
                        v[step] = rec.frames[cam][k][stored[step]]
                continue
            env.set_sim_state(states[step])
            for cam, f in env.observe().cameras.items():
                for k, v in out[cam].items():
                    v[step] = getattr(f, k)
            if step == first:  # the render check, then the stored frame itself
                check = _render_check(out, rec, step)
                for cam in rec.cameras:
                    for k, v in out[cam].items():
                        v[step] = rec.frames[cam][k][0]
        return out, check

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None


def _render_check(out: dict, rec: EpisodeRecord, step: int) -> dict:
    """How a fresh render of stored frame 0 differs from the stored one (all zero on the collecting setup)."""
    diff = {"rgb_max_abs": 0, "depth_max_abs": 0.0, "seg_pixels_differ": 0}
    for cam in rec.cameras:
        got, want = out[cam], rec.frames[cam]
        diff["rgb_max_abs"] = max(
            diff["rgb_max_abs"], int(np.abs(got["rgb"][step].astype(int) - want["rgb"][0]).max())
        )
        diff["depth_max_abs"] = max(
            diff["depth_max_abs"], float(np.nan_to_num(np.abs(got["depth"][step] - want["depth"][0])).max())
        )
        diff["seg_pixels_differ"] += int((got["seg"][step] != want["seg"][0]).sum())
    return diff


def _data_table(
    rec: EpisodeRecord, frames: dict, episode_index: int, offset: int, task_index: int
) -> tuple[pa.Table, dict]:
    """The episode's rows of data/ and the statistics of the features LeRobot normalizes."""
    t = rec.num_control_steps
    state, action = L.pack_state(rec.dense), L.commanded_actions(rec)
    cols: dict[str, pa.Array] = {L.STATE_KEY: fixed_lists(state), L.ACTION_KEY: fixed_lists(action)}
    for cam in rec.cameras:
        f = frames[cam]
        cols[L.depth_key(cam)] = fixed_lists(f["depth"])
        cols[L.mask_key(cam)] = fixed_lists(f["seg"])
        cols[L.intrinsics_key(cam)] = fixed_lists(f["intrinsics"])
        cols[L.extrinsics_key(cam)] = fixed_lists(f["extrinsics"])
    if rec.dense["sim_state"].shape[1]:
        cols[L.SIM_STATE_KEY] = fixed_lists(rec.dense["sim_state"].astype(np.float64))
    steps = np.arange(t, dtype=np.int64)
    index_cols = {
        "timestamp": (steps / L.FPS).astype(np.float32),
        "frame_index": steps,
        "episode_index": np.full(t, episode_index, np.int64),
        "index": offset + steps,
        "task_index": np.full(t, task_index, np.int64),
    }
    cols.update({k: pa.array(v) for k, v in index_cols.items()})
    stats = {L.STATE_KEY: L.feature_stats(state), L.ACTION_KEY: L.feature_stats(action)}
    stats |= {L.image_key(cam): L.image_stats(frames[cam]["rgb"]) for cam in rec.cameras}
    stats |= {k: L.feature_stats(v[:, None]) for k, v in index_cols.items()}
    return pa.table(cols), {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


def _episode_row(rec: EpisodeRecord, k: int, offset: int, source: str, stats: dict, check: dict) -> dict:
    """The episode's row of meta/episodes (LeRobot's columns, then keyframes and mgpp/ columns)."""
    t = rec.num_control_steps
    c, f = L.chunk_file(k)
    row: dict = {
        "episode_index": k,
        "tasks": [rec.instruction],
        "length": t,
        "data/chunk_index": c,
        "data/file_index": f,
        "dataset_from_index": offset,
        "dataset_to_index": offset + t,
    }
    for cam in rec.cameras:
        key = L.image_key(cam)
        row |= {f"videos/{key}/chunk_index": c, f"videos/{key}/file_index": f}
        row |= {f"videos/{key}/from_timestamp": 0.0, f"videos/{key}/to_timestamp": t / L.FPS}
    row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
    row |= {f"stats/{key}/{s}": v for key, d in stats.items() for s, v in d.items()}
    row["keyframe_indices"] = [int(x) for x in rec.keyframes]
    row |= {
        "mgpp/source_file": source,
        "mgpp/seed": int(rec.seed),
        "mgpp/variation": int(rec.variation),
        "mgpp/success": bool(rec.success),
        "mgpp/replayed": bool(rec.replayed),
        "mgpp/stored_frames": [int(x) for x in rec.frame_index],
        "mgpp/instance_names": json.dumps({str(i): n for i, n in rec.instance_names.items()}),
        "mgpp/roles": json.dumps(rec.roles),
        "mgpp/render_check": json.dumps(check),
    }
    for name, v in rec.waypoints.items():  # flat lists; mgpp import reshapes them by the waypoint count
        row[f"mgpp/waypoints/{name}"] = np.asarray(v).reshape(-1).tolist()
    return row


def _write_episode(out: Path, k: int, rec: EpisodeRecord, frames: tuple[dict, dict], ctx: dict) -> None:
    """Data file and videos of episode ``k``, then its row in the journal (the episode is then done)."""
    journal = ctx["journal"]
    offset = sum(e["length"] for e in journal["episodes"])
    task_index = journal["tasks"].index(rec.instruction) if rec.instruction in journal["tasks"] else None
    if task_index is None:  # an instruction the manifest does not list: a task of its own
        journal["tasks"].append(rec.instruction)
        task_index = len(journal["tasks"]) - 1
    table, stats = _data_table(rec, frames[0], k, offset, task_index)
    for cam in rec.cameras:
        encode(out / L.video_path(k, cam), frames[0][cam]["rgb"], L.FPS, ctx["crf"])
    with atomic_file(out / L.data_path(k)) as f:
        pq.write_table(table, f, compression="zstd")
    journal["episodes"].append(_episode_row(rec, k, offset, ctx["sources"][k], stats, frames[1]))
    atomic_write_json(out / JOURNAL, journal, indent=None)


_INT_LISTS = ("keyframe_indices", "mgpp/stored_frames", "mgpp/waypoints/reached_step")


def _episodes_table(rows: list[dict]) -> pa.Table:
    """meta/episodes as Arrow, with the exact types the mgpp columns need on the way back."""
    cols = {}
    for key in rows[0]:
        values = [r[key] for r in rows]
        if key in _INT_LISTS:
            cols[key] = pa.array(values, type=pa.list_(pa.int64()))
        elif key == "mgpp/waypoints/active_arm":
            cols[key] = pa.array(values, type=pa.list_(pa.int8()))
        elif key.startswith("mgpp/waypoints/"):  # float32 as stored: exact
            cols[key] = pa.array(values, type=pa.list_(pa.float32()))
        else:
            cols[key] = pa.array(values)
    return pa.table(cols)


def _tasks_table(tasks: list[str]) -> pa.Table:
    """meta/tasks.parquet as LeRobot reads it with pandas: the task strings are the index, task_index the
    column (the pandas metadata says so; no pandas needed to write it)."""
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.3.3",
    }  # fmt: skip
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks)})
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def _calibration(out: Path, cameras: list[str]) -> dict:
    """Per camera: the intrinsics and extrinsics (camera-to-world, OpenCV axes) of the dataset's first
    frame, and whether the camera moves (a wrist camera); every frame's are in the data files."""
    table = pq.read_table(out / L.data_path(0))
    cal = {}
    for cam in cameras:
        k = np.asarray(table[L.intrinsics_key(cam)].to_pylist(), np.float32)
        e = np.asarray(table[L.extrinsics_key(cam)].to_pylist(), np.float32)
        cal[cam] = {
            "intrinsics": k[0].tolist(),
            "extrinsics": e[0].tolist(),
            "moves": bool(np.abs(e - e[0]).max() > 1e-6),
            "per_frame_features": [L.intrinsics_key(cam), L.extrinsics_key(cam)],
        }
    return cal


def _finish(out: Path, manifest: dict, journal: dict) -> dict:
    rows = journal["episodes"]
    with atomic_file(out / L.EPISODES) as f:
        pq.write_table(_episodes_table(rows), f)
    with atomic_file(out / L.TASKS) as f:
        pq.write_table(_tasks_table(journal["tasks"]), f)
    keys = [k for k in rows[0] if k.startswith("stats/")]
    per_episode = []
    for r in rows:
        d: dict[str, dict] = {}
        for k in keys:  # stats/<feature>/<stat>: feature names have dots, never slashes
            _, feature, stat = k.split("/")
            d.setdefault(feature, {})[stat] = r[k]
        per_episode.append(d)
    atomic_write_json(out / L.STATS, L.aggregate_stats(per_episode), indent=4)
    sim_size = _sim_state_size(out)
    checks = [json.loads(r["mgpp/render_check"]) for r in rows]
    info = {
        "codebase_version": L.CODEBASE_VERSION,
        "robot_type": L.ROBOT_TYPE,
        "total_episodes": len(rows),
        "total_frames": sum(r["length"] for r in rows),
        "total_tasks": len(journal["tasks"]),
        "chunks_size": L.CHUNKS_SIZE,
        "data_files_size_in_mb": L.DATA_FILES_SIZE_IN_MB,
        "video_files_size_in_mb": L.VIDEO_FILES_SIZE_IN_MB,
        "fps": L.FPS,
        "splits": {"train": f"0:{len(rows)}"},
        "data_path": L.DATA_PATH,
        "video_path": L.VIDEO_PATH,
        "features": L.features(
            manifest["cameras"], manifest["resolution"], sim_size, video_info(manifest["resolution"], L.FPS)
        ),
        "mgpp": {
            "format": L.MGPP_FORMAT,
            "manifest": {k: v for k, v in manifest.items() if k not in _MANIFEST_KEEP},
            "exported_from": journal["settings"]["source"],
            "cameras": _calibration(out, manifest["cameras"]),
            "video": {"encoder": ENCODER, "pix_fmt": PIX_FMT, "g": GOP, "crf": journal["settings"]["crf"]},
            "rgb_tolerance": RGB_TOLERANCE,
            "lossless": "depth.<camera> float32 metres along the optical axis; mask.<camera> int16 "
            "instance ids (names: the mgpp/instance_names episode column); both exact, in the data files",
            "action": "per arm (right, left): the target pose of the move in progress (position, "
            "quaternion xyzw, world frame) and the gripper command (1 open); see mgpp's docs/lerobot.md",
            "render_check": {
                "rgb_max_abs": max(c.get("rgb_max_abs", 0) for c in checks),
                "depth_max_abs": max(c.get("depth_max_abs", 0.0) for c in checks),
                "seg_pixels_differ": sum(c.get("seg_pixels_differ", 0) for c in checks),
            },
        },
    }
    atomic_write_json(out / L.INFO, info, indent=4)  # last: the dataset is whole from here on
    (out / JOURNAL).unlink()
    return info


def _sim_state_size(out: Path) -> int:
    schema = pq.read_schema(out / L.data_path(0))
    if L.SIM_STATE_KEY not in schema.names:
        return 0
    return schema.field(L.SIM_STATE_KEY).type.list_size


def _leftovers(out: Path) -> None:
    """Remove the .tmp files of writes a killed export left (their episode is redone)."""
    for tmp in out.rglob("*.tmp"):
        tmp.unlink(missing_ok=True)


def _discard(out: Path) -> None:
    """Remove what an export that finished no episode wrote (its folder held nothing else: `_start`)."""
    (out / JOURNAL).unlink(missing_ok=True)
    for name in ("data", "videos", "meta"):
        shutil.rmtree(out / name, ignore_errors=True)


def _start(out: Path, settings: dict) -> dict:
    """The journal to continue: the unfinished export's, or a new one for an empty folder."""
    path = out / JOURNAL
    if path.is_file():
        try:
            journal = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise UserError(
                f"{path}: unreadable journal of an unfinished export ({e}); remove {out}"
            ) from None
        differ = [k for k in settings if journal.get("settings", {}).get(k) != settings[k]]
        if differ:
            raise UserError(
                f"{out}: holds an unfinished export with other {', '.join(differ)} (its source data or "
                "flags changed); remove it, or rerun with what it was started with"
            )
        return journal
    others = [p.name for p in out.iterdir() if p.name != lock_file(out, COMMAND).name]
    if others:
        raise UserError(f"{out}: is not empty ({', '.join(sorted(others)[:3])}); export into a new folder")
    return {"settings": settings, "tasks": [], "episodes": []}


def export_lerobot(
    data: Path | str, out: Path | str, crf: int = DEFAULT_CRF, progress: bool = True, fast_render: bool = True
) -> dict:
    """Write dataset folder ``data`` as a LeRobotDataset v3.0 at ``out``; returns its info.json. Rerun
    after an interruption to resume; a second export into the same folder is refused at once.
    ``fast_render``: as the data was collected (`mgpp collect --no-fast-render` is False)."""
    data, out = Path(data), Path(out)
    manifest = load_manifest(data)
    files = listed_files(data, manifest)
    if not files:
        raise UserError(f"{data}: lists no episodes; nothing to export")
    if (out / L.INFO).is_file():
        raise UserError(f"{out}: already holds a LeRobot dataset (meta/info.json); export into a new folder")
    if out.resolve().is_relative_to(data.resolve()):
        raise UserError(f"{out}: is inside the dataset folder {data}; export to a folder outside it")
    if not 0 <= crf <= 63:
        raise UserError(f"--crf {crf}: SVT-AV1 takes 0..63")
    settings = {
        "source": str(data.resolve()),
        "episodes": next(iter(data_fingerprint([data]).values())),  # a changed episode is another export
        "crf": int(crf),
        "fast_render": bool(fast_render),
        "format": L.MGPP_FORMAT,
    }
    with writer_lock(out, COMMAND):
        journal = _start(out, settings)
        if not journal["tasks"]:  # task_index follows the manifest's instruction variations
            journal["tasks"] = list(dict.fromkeys(manifest["instruction_variations"]))
        _leftovers(out)
        atomic_write_json(out / JOURNAL, journal, indent=None)  # first: a partial folder always has one
        ctx = {"journal": journal, "crf": int(crf), "sources": [str(p) for _, p in files]}
        frames = _Frames(manifest, fast_render)
        done = len(journal["episodes"])
        bar = tqdm(
            total=len(files), initial=done, desc=f"export {data.name}", unit="ep", disable=not progress
        )
        try:
            for k in range(done, len(files)):
                entry, path = files[k]
                rec = read_episode(path)
                check_belongs(path, rec, manifest, entry)
                _write_episode(out, k, rec, frames(path, rec), ctx)
                bar.update(1)
        except BaseException:
            if not journal["episodes"]:  # nothing finished: leave no folder (writer_lock removes it)
                _discard(out)
            raise
        finally:
            frames.close()
            bar.close()
        info = _finish(out, manifest, journal)
        lock_file(out, COMMAND).unlink(missing_ok=True)  # held still: a waiting export takes a fresh one
    check = info["mgpp"]["render_check"]
    if check["rgb_max_abs"] or check["seg_pixels_differ"] or check["depth_max_abs"] > 1e-6:
        print(
            f"export: warning: a fresh render of each episode's first stored frame differs from the stored "
            f"one (RGB by up to {check['rgb_max_abs']}, {check['seg_pixels_differ']} mask pixels): the "
            "rendered steps between stored frames may not match them exactly (another OpenGL or MuJoCo?)",
            file=sys.stderr,
        )
    return info
