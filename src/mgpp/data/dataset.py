"""A dataset folder: ``manifest.json`` plus ``episodes/episode_000000.h5`` ...

The manifest is the index a loader reads without opening every episode; the episode files stay the source of
truth, and ``validate_dataset`` checks the two agree.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mgpp.data.episode import SCHEMA_VERSION, EpisodeError, EpisodeRecord, read_episode, validate_episode
from mgpp.errors import UserError
from mgpp.fileio import FolderBusy, atomic_write_json, lock_file

MANIFEST = "manifest.json"
EPISODES = "episodes"
LOCK = lock_file("", "collect").name  # held (flock) by the one `mgpp collect` writing the folder
MANIFEST_FIELDS = (
    "schema_version",
    "task",
    "cameras",
    "resolution",
    "instruction_variations",
    "roles",
    "episodes",
)
ENTRY_FIELDS = ("index", "seed", "success", "file", "num_frames", "num_keyframes", "num_control_steps")


def _episode_file(index: int) -> str:
    return f"{EPISODES}/episode_{index:06d}.h5"


def episode_path(dataset_dir: Path, index: int) -> Path:
    return Path(dataset_dir) / _episode_file(index)


def episode_entry(index: int, rec: EpisodeRecord) -> dict:
    """The manifest entry of episode ``index`` (``file`` relative to the dataset folder)."""
    return {
        "index": index,
        "seed": int(rec.seed),
        "success": bool(rec.success),
        "file": _episode_file(index),
        "num_frames": int(len(rec.frame_index)),
        "num_keyframes": int(len(rec.keyframes)),
        "num_control_steps": rec.num_control_steps,
    }


def load_manifest(dataset_dir: Path) -> dict:
    path = Path(dataset_dir) / MANIFEST
    if not Path(dataset_dir).is_dir():  # a mistyped path: say so, not that a manifest is missing
        what = "not a folder" if Path(dataset_dir).exists() else "no such folder"
        raise UserError(f"{dataset_dir}: {what} (a dataset folder made by `mgpp collect`)")
    if not path.is_file():
        raise UserError(f"{path}: no manifest (is {dataset_dir} a folder made by `mgpp collect`?)")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(manifest, dict):
        raise UserError(f"{path}: expected a JSON object, got {type(manifest).__name__}")
    missing = [k for k in MANIFEST_FIELDS if k not in manifest]
    if missing:
        raise UserError(f"{path}: missing fields {missing}")
    if manifest["schema_version"] != SCHEMA_VERSION:
        raise UserError(f"{path}: schema_version {manifest['schema_version']}, expected {SCHEMA_VERSION}")
    if not isinstance(manifest["episodes"], list):
        raise UserError(f"{path}: 'episodes' must be a list, got {type(manifest['episodes']).__name__}")
    return manifest


def entry_path(dataset_dir: Path, entry: object) -> Path:
    """The episode file a manifest entry names, resolved; a one-line ValueError if the entry is malformed or
    its file lies outside the dataset folder (a manifest is data: it must not reach other folders)."""
    d = Path(dataset_dir).resolve()
    where = f"{d / MANIFEST}: episode entry"
    if not isinstance(entry, dict):
        raise UserError(f"{where} {entry!r:.60} is not a JSON object")
    file = entry.get("file")
    if not isinstance(file, str) or not file:
        raise UserError(f'{where} {entry.get("index", "?")} has no "file" path')
    path = (d / file).resolve()
    if not path.is_relative_to(d):
        raise UserError(f"{where} {entry.get('index', '?')} points outside the dataset folder ({file})")
    return path


def listed_files(dataset_dir: Path, manifest: dict) -> list[tuple[dict, Path]]:
    """(entry, resolved file) of each of the manifest's episode entries, in order (`entry_path`); a one-line
    UserError if two entries name one file (also through a symlink): every reader would count it twice."""
    first: dict[Path, int] = {}
    out = []
    for k, entry in enumerate(manifest["episodes"]):
        path = entry_path(dataset_dir, entry)
        if path in first:
            raise UserError(
                f"{Path(dataset_dir).resolve() / MANIFEST}: {path} is listed twice (entries {first[path]} and {k} "
                "of 'episodes', from 0); a manifest lists each episode once (`mgpp dataset validate` lists "
                "every problem)"
            )
        first[path] = k
        out.append((entry, path))
    return out


def distinct_folders(dirs: Sequence[Path | str], flag: str = "--data") -> list[Path]:
    """The dataset folders resolved (symlinks followed); a one-line UserError if two name one folder
    (``D D``, or D and a link to D): its episodes would be indexed, and trained on, twice."""
    first: dict[Path, str] = {}
    for d in dirs:
        r = Path(d).resolve()
        if r in first:
            same = f"{d} is given twice" if str(d) == first[r] else f"{first[r]} and {d} are one folder ({r})"
            raise UserError(f"{flag}: {same}; give each dataset once (its episodes would count twice)")
        first[r] = str(d)
    return list(first)


def data_fingerprint(dirs: Sequence[Path | str]) -> dict[str, list[list]]:
    """Per dataset folder (resolved), its listed episodes as [file, seed, bytes, mtime in whole seconds]:
    what `mgpp train --resume` compares to tell the data a run trained on from other data.

    Cheap on purpose (one stat per episode, no byte read): a resume of a thousand-episode dataset is
    checked in milliseconds, where hashing would read every image again. It is enough here because mgpp
    writes an episode file once (tmp + rename) and never changes it in place, so another size or time
    is another file; a copy that keeps times (cp -p, rsync -t, shutil.copytree) reads as the same, one
    that does not reads as changed (refused; --allow-new-data overrides). Whole seconds: filesystems and
    copy tools keep times at different precisions."""
    out = {}
    for d in distinct_folders(dirs):
        rows = []
        for entry, path in listed_files(d, load_manifest(d)):
            st = path.stat() if path.is_file() else None
            size, mtime = (st.st_size, int(st.st_mtime)) if st else (None, None)
            rows.append([entry.get("file"), entry.get("seed"), size, mtime])
        out[str(d)] = rows
    return out


def fingerprint_changes(before: dict[str, list], now: dict[str, list]) -> list[str]:
    """How the folders' episodes in ``now`` differ from ``before`` (`data_fingerprint`), one phrase each;
    folders ``before`` does not record are not compared."""
    changes = []
    for d, rows in now.items():
        if d not in before:
            continue
        old = {r[0]: r for r in before[d]}
        new = {r[0]: r for r in rows}
        changes += [f"{d}: {f} (seed {new[f][1]}) added" for f in new if f not in old]
        changes += [f"{d}: {f} (seed {old[f][1]}) gone" for f in old if f not in new]
        changes += [
            f"{d}: {f} {'is another episode' if old[f][1] != new[f][1] else 'was rewritten (size or time differs)'}"
            for f in new
            if f in old and list(old[f]) != list(new[f])
        ]
    return changes


def manifest_disagreements(rec: EpisodeRecord, manifest: dict, entry: dict | None = None) -> list[str]:
    """What an episode file says differently from its dataset's manifest: task, resolution or cameras (a
    foreign episode), and every field of its manifest ``entry`` (e.g. a seed a run would record wrongly)."""
    out = [
        f"{k} {getattr(rec, k)!r}, but its dataset's manifest says {manifest[k]!r}"
        for k in ("task", "resolution", "cameras")
        if getattr(rec, k) != manifest[k]
    ]
    if entry is not None:
        actual = episode_entry(entry.get("index", -1), rec)
        out += [
            f"{k} {entry.get(k)!r} vs file {actual[k]!r}" for k in ENTRY_FIELDS if entry.get(k) != actual[k]
        ]
    return out


def check_belongs(path: Path, rec: EpisodeRecord, manifest: dict, entry: dict | None = None) -> None:
    """EpisodeError (one line, naming the file) for any of `manifest_disagreements`."""
    diffs = manifest_disagreements(rec, manifest, entry)
    if diffs:
        raise EpisodeError(path, f"manifest disagrees with file: {'; '.join(diffs)}")


def write_manifest(dataset_dir: Path, manifest: dict) -> None:
    """Write atomically (tmp + fsync + os.replace), so readers never see a half-written manifest."""
    missing = [k for k in MANIFEST_FIELDS if k not in manifest]
    if missing:
        raise UserError(f"manifest: missing fields {missing}")
    atomic_write_json(Path(dataset_dir) / MANIFEST, manifest, indent=1)


# Another process holds the dataset folder's writer lock (`mgpp.fileio.writer_lock(DIR, "collect")`).
DatasetBusy = FolderBusy


def _disk_bytes(dataset_dir: Path) -> int:
    return sum(p.stat().st_size for p in Path(dataset_dir).rglob("*") if p.is_file())


def summarize(dataset_dir: Path) -> dict:
    """Counts from the manifest plus the bytes on disk; no episode file is opened."""
    m = load_manifest(dataset_dir)
    eps, seen, repeated = [], set(), []  # an entry listed twice is counted once, and said so
    for e in m["episodes"]:
        file = os.path.normpath(str(e.get("file"))) if isinstance(e, dict) else repr(e)
        (repeated if file in seen else eps).append(e)
        seen.add(file)
    n = len(eps)
    return {
        "dir": str(dataset_dir),
        "task": m["task"],
        "episodes": n,
        "successes": sum(bool(e["success"]) for e in eps),
        "success_rate": float(np.mean([bool(e["success"]) for e in eps])) if n else 0.0,
        "stored_frames": sum(int(e["num_frames"]) for e in eps),
        "keyframes_mean": float(np.mean([e["num_keyframes"] for e in eps])) if n else 0.0,
        # where the keyframes are: "pauses" (PerAct2's heuristic) or "waypoints" (the waypoint ends: a
        # replay's, or expert demos' while that rule was tried); older manifests say nothing
        "keyframe_rule": m.get("keyframe_rule", "waypoints" if m.get("replayed_from") else "pauses"),
        "control_steps_mean": float(np.mean([e["num_control_steps"] for e in eps])) if n else 0.0,
        "cameras": list(m["cameras"]),
        "resolution": m["resolution"],
        "instruction_variations": len(m["instruction_variations"]),
        "mib": _disk_bytes(dataset_dir) / 2**20,
        "replayed_from": (m.get("replayed_from") or {}).get("data"),  # collect --replay-from's source
        "per_episode": [{k: e[k] for k in ENTRY_FIELDS} for e in eps],
        "repeated": [str(e.get("file")) if isinstance(e, dict) else repr(e) for e in repeated],
    }


_RULE_WORDS = {"waypoints": "the waypoint ends", "pauses": "PerAct2's pauses and gripper changes"}


def format_summary(summary: dict, max_rows: int = 20) -> str:
    """Human-readable summary; the per-episode table is shown only for up to ``max_rows`` episodes."""
    s = summary
    lines = [
        f"dataset {s['dir']}  task {s['task']}",
        *(
            [f"  the demos of {s['replayed_from']} replayed through the executor"]
            if s.get("replayed_from")
            else []
        ),
        f"  episodes {s['episodes']}  success {s['successes']}/{s['episodes']}"
        f" ({100 * s['success_rate']:.1f}%)",
        f"  stored frames {s['stored_frames']}  keyframes/episode {s['keyframes_mean']:.1f}"
        f" (at {_RULE_WORDS.get(s['keyframe_rule'], s['keyframe_rule'])})"
        f"  control steps/episode {s['control_steps_mean']:.1f}",
        f"  cameras {', '.join(s['cameras'])} at {s['resolution']}x{s['resolution']}"
        f"  instruction variations {s['instruction_variations']}",
        f"  on disk {s['mib']:.2f} MiB",
    ]
    if s.get("repeated"):
        lines.append(
            f"  warning: the manifest lists {', '.join(s['repeated'][:3])}{' ...' if len(s['repeated']) > 3 else ''} "
            f"more than once, counted once above; training refuses it (`mgpp dataset validate {s['dir']}`)"
        )
    if 0 < s["episodes"] <= max_rows:
        lines.append("  index    seed  success  frames  keyframes  steps")
        for e in s["per_episode"]:
            lines.append(
                f"  {e['index']:5d} {e['seed']:7d}  {'yes' if e['success'] else 'no':>7s}"
                f"  {e['num_frames']:6d}  {e['num_keyframes']:9d}  {e['num_control_steps']:5d}"
            )
    return "\n".join(lines)


def leftover_tmp_files(dataset_dir: Path) -> list[Path]:
    """``.tmp`` files of writes that were interrupted (manifest or episodes)."""
    d = Path(dataset_dir)
    return sorted(d.glob("*.tmp")) + sorted((d / EPISODES).glob("*.tmp"))


def incomplete_writes(dataset_dir: Path) -> list[str]:
    """One line per leftover ``.tmp`` file: a write that was interrupted (not an error; redo that episode)."""
    return [f"{p}: incomplete (interrupted write), will be redone" for p in leftover_tmp_files(dataset_dir)]


def validate_dataset(dataset_dir: Path) -> list[str]:
    """One line per problem (empty when the dataset is good): every episode file is validated and compared
    with its manifest entry; manifest entries without files and files without entries are reported.

    Leftover ``.tmp`` files are not problems here (an interrupted collection just redoes them); list them
    with ``incomplete_writes``.
    """
    d = Path(dataset_dir)
    problems: list[str] = []
    try:
        manifest = load_manifest(d)
    except (OSError, ValueError) as e:
        problems.append(f"{d / MANIFEST}: cannot load manifest ({e})")
        manifest = None
    files = {p.name: p for p in sorted((d / EPISODES).glob("*.h5"))}
    # an episode file is listed if an entry names it (a symlink by its own name, wherever it points): one
    # that is listed but wrong gets its own line, not also "not listed"; a second name for a listed file is
    # not listed (the file would be counted twice if it were)
    named: set[str] = set()
    listed: set[Path] = set()
    for entry in manifest["episodes"] if manifest else []:
        if isinstance(entry, dict) and isinstance(entry.get("file"), str):
            named.add(os.path.normpath(d / entry["file"]))
        try:
            path = entry_path(d, entry)
        except ValueError as e:
            problems.append(str(e))
            continue
        if path in listed:
            problems.append(f"{path}: listed twice in manifest")
        listed.add(path)
        if path != episode_path(d, entry.get("index", -1)).resolve():
            problems.append(f"{path}: manifest index {entry.get('index')} does not match the file name")
        if not path.is_file():
            problems.append(f"{path}: in manifest but file missing")
            continue
        try:
            validate_episode(path)
            rec = read_episode(path, load_images=False)
        except EpisodeError as e:
            problems.append(str(e))
            continue
        try:
            check_belongs(path, rec, manifest, entry)
        except EpisodeError as e:
            problems.append(str(e))
    for path in files.values():
        if os.path.normpath(path) not in named:
            try:
                validate_episode(path)
                problems.append(f"{path}: not listed in manifest")
            except EpisodeError as e:
                problems.append(f"{e}; also not listed in manifest")
    return problems
