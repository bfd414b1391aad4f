from __future__ import annotations

import json
import re

import pytest

from mgpp.data.dataset import (
    episode_entry,
    episode_path,
    format_summary,
    incomplete_writes,
    load_manifest,
    summarize,
    validate_dataset,
    write_manifest,
)
from mgpp.data.episode import SCHEMA_VERSION, write_episode


@pytest.fixture
def dataset(tmp_path, make_record):
    """Three episodes (seeds 0..2, successes at even seeds) and their manifest."""
    (tmp_path / "episodes").mkdir()
    entries = []
    for i in range(3):
        rec = make_record(seed=i, t=40 + i)
        write_episode(episode_path(tmp_path, i), rec)
        entries.append(episode_entry(i, rec))
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "task": "lift_tray",
        "cameras": ["front", "wrist_left"],
        "resolution": 16,
        "instruction_variations": ["lift the tray with both arms", "raise the tray"],
        "roles": {"stabilizing": "left", "acting": "right"},
        "episodes": entries,
    }
    write_manifest(tmp_path, manifest)
    return tmp_path


def test_paths_and_entries(tmp_path, record):
    assert episode_path(tmp_path, 12) == tmp_path / "episodes" / "episode_000012.h5"
    assert episode_entry(12, record) == {
        "index": 12,
        "seed": 1000,
        "success": True,
        "file": "episodes/episode_000012.h5",
        "num_frames": 6,
        "num_keyframes": 3,
        "num_control_steps": 40,
    }


def test_manifest_round_trip_and_atomic_write(dataset):
    m = load_manifest(dataset)
    assert [e["seed"] for e in m["episodes"]] == [1000, 1001, 1002]
    before = (dataset / "manifest.json").read_text()
    with pytest.raises(ValueError, match="episodes"):
        write_manifest(dataset, {k: v for k, v in m.items() if k != "episodes"})
    assert (dataset / "manifest.json").read_text() == before
    assert not list(dataset.glob("*.tmp"))
    (dataset / "manifest.json").write_text(json.dumps({**m, "schema_version": 99}))
    with pytest.raises(ValueError, match="schema_version"):
        load_manifest(dataset)


def test_good_dataset_validates_clean(dataset):
    assert validate_dataset(dataset) == []
    assert incomplete_writes(dataset) == []


def test_summary(dataset):
    s = summarize(dataset)
    assert s["episodes"] == 3 and s["successes"] == 2
    assert s["success_rate"] == pytest.approx(2 / 3)
    assert s["stored_frames"] == 6 + 6 + 7 and s["keyframes_mean"] == 3.0
    assert s["control_steps_mean"] == 41.0
    on_disk = sum(p.stat().st_size for p in dataset.rglob("*") if p.is_file())
    assert s["mib"] == pytest.approx(on_disk / 2**20) and s["mib"] > 0
    text = format_summary(s)
    assert "success 2/3 (66.7%)" in text and "front, wrist_left at 16x16" in text
    assert len([line for line in text.splitlines() if line.strip().startswith(("0 ", "1 ", "2 "))]) == 3
    assert "1001" not in format_summary(s, max_rows=2)  # no per-episode table when there are many


def test_missing_file_and_unlisted_file_are_reported(dataset, make_record):
    episode_path(dataset, 1).unlink()
    write_episode(episode_path(dataset, 7), make_record(seed=7))
    problems = validate_dataset(dataset)
    assert problems == [
        f"{episode_path(dataset, 1)}: in manifest but file missing",
        f"{episode_path(dataset, 7)}: not listed in manifest",
    ]


def test_manifest_disagreeing_with_file_is_reported(dataset):
    m = load_manifest(dataset)
    m["episodes"][2]["success"] = False
    m["episodes"][0]["num_frames"] = 99
    write_manifest(dataset, m)
    problems = validate_dataset(dataset)
    assert len(problems) == 2
    assert (
        problems[0].startswith(f"{episode_path(dataset, 0)}: ") and "num_frames 99 vs file 6" in problems[0]
    )
    assert (
        problems[1].startswith(f"{episode_path(dataset, 2)}: ")
        and "success False vs file True" in problems[1]
    )


def test_broken_episode_is_one_problem_line(dataset):
    path = episode_path(dataset, 2)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    problems = validate_dataset(dataset)
    assert len(problems) == 1 and "\n" not in problems[0]
    assert problems[0].startswith(f"{path}: ")


def test_tmp_files_are_incomplete_not_problems(dataset):
    tmp = dataset / "episodes" / "episode_000003.h5.tmp"
    tmp.write_bytes(b"partial")
    assert validate_dataset(dataset) == []
    assert incomplete_writes(dataset) == [f"{tmp}: incomplete (interrupted write), will be redone"]


def test_missing_manifest_is_reported(dataset):
    (dataset / "manifest.json").unlink()
    problems = validate_dataset(dataset)
    assert problems[0].startswith(f"{dataset / 'manifest.json'}: cannot load manifest")
    assert len(problems) == 4  # plus the three episode files that no manifest lists


@pytest.mark.parametrize("payload", ["null", "[]", '"text"', "3"])
def test_manifest_of_any_json_type_is_one_line(dataset, payload):
    (dataset / "manifest.json").write_text(payload)
    with pytest.raises(ValueError, match="expected a JSON object") as info:
        load_manifest(dataset)
    assert "\n" not in str(info.value)
    (problem,) = validate_dataset(dataset)[:1]
    assert "expected a JSON object" in problem


def _edit_entry(dataset, i: int, **changes) -> None:
    m = load_manifest(dataset)
    m["episodes"][i].update(changes)
    for k in [k for k, v in changes.items() if v is None]:
        del m["episodes"][i][k]
    (dataset / "manifest.json").write_text(json.dumps(m))


def test_entry_without_file_or_outside_the_folder_is_named(dataset, tmp_path_factory):
    from mgpp.data.samples import build_samples

    _edit_entry(dataset, 1, file=None)
    assert any('episode entry 1 has no "file" path' in p for p in validate_dataset(dataset))
    with pytest.raises(ValueError, match='entry 1 has no "file"'):
        build_samples(dataset)
    outside = tmp_path_factory.mktemp("elsewhere") / "episode_000001.h5"
    outside.write_bytes(episode_path(dataset, 1).read_bytes())
    _edit_entry(dataset, 1, file=f"../{outside.parent.name}/{outside.name}")
    problems = validate_dataset(dataset)
    assert any("entry 1 points outside the dataset folder" in p for p in problems), problems
    assert not any("listed twice" in p for p in problems)
    with pytest.raises(ValueError, match="points outside the dataset folder"):
        build_samples(dataset)


def test_foreign_episode_in_the_manifest_stops_the_sample_index(dataset, make_record):
    from mgpp.data.episode import EpisodeError
    from mgpp.data.samples import build_samples

    rec = make_record(seed=1)
    rec.task = "bimanual_push_box"
    write_episode(episode_path(dataset, 1), rec)
    with pytest.raises(
        EpisodeError, match="task 'bimanual_push_box', but its dataset's manifest says"
    ) as info:
        build_samples(dataset)
    assert info.value.path == episode_path(dataset, 1).resolve()
    assert any("task" in p for p in validate_dataset(dataset))


def test_an_episode_or_a_folder_given_twice_is_refused_not_counted_twice(dataset, tmp_path_factory):
    from mgpp.data.samples import build_samples
    from mgpp.errors import UserError

    once = len(build_samples(dataset))
    link = tmp_path_factory.mktemp("links") / "same_folder"
    link.symlink_to(dataset)
    assert len(build_samples(link)) == once
    for dirs, said in (
        ([dataset, dataset], f"{dataset} is given twice"),
        ([dataset, link], "are one folder"),
    ):
        with pytest.raises(UserError, match=f"^--data: .*{said}.*; give each dataset once") as e:
            build_samples(dirs)
        assert "\n" not in str(e.value)
    m = load_manifest(dataset)
    write_manifest(dataset, {**m, "episodes": [*m["episodes"], dict(m["episodes"][1])]})
    twice = f"{episode_path(dataset, 1).resolve()} is listed twice (entries 1 and 3"
    with pytest.raises(UserError, match=re.escape(twice)):
        build_samples(dataset)
    s = summarize(dataset)  # inspect counts it once and says so
    assert s["episodes"] == 3 and s["successes"] == 2 and s["repeated"] == ["episodes/episode_000001.h5"]
    assert "lists episodes/episode_000001.h5 more than once, counted once" in format_summary(s)
    assert any("listed twice in manifest" in p for p in validate_dataset(dataset))
    # another name for the same file (a symlinked episode) is the same episode
    (dataset / "episodes" / "alias.h5").symlink_to(episode_path(dataset, 1))
    write_manifest(
        dataset, {**m, "episodes": [*m["episodes"], {**m["episodes"][1], "file": "episodes/alias.h5"}]}
    )
    with pytest.raises(UserError, match=re.escape(twice)):
        build_samples(dataset)


def test_a_symlinked_episode_is_judged_by_where_it_points_and_listed_by_its_name(dataset, tmp_path_factory):
    """Listed through a symlink: pointing outside the folder is one line (not also "not listed"), pointing
    inside is fine; a second name for a listed file is not listed (it is not counted twice)."""
    elsewhere = tmp_path_factory.mktemp("elsewhere")
    link = episode_path(dataset, 1)
    outside = elsewhere / link.name
    link.rename(outside)
    link.symlink_to(outside)
    (problems,) = validate_dataset(dataset)
    assert "episode entry 1 points outside the dataset folder" in problems
    inside = dataset / "kept" / "one.h5"
    inside.parent.mkdir()
    outside.rename(inside)
    link.unlink()
    link.symlink_to(inside)
    assert validate_dataset(dataset) == []
    alias = episode_path(dataset, 7)
    alias.symlink_to(episode_path(dataset, 0))
    assert validate_dataset(dataset) == [f"{alias}: not listed in manifest"]


def test_a_mistyped_dataset_path_says_so(tmp_path):
    with pytest.raises(ValueError, match=re.escape(f"{tmp_path / 'nope'}: no such folder")):
        load_manifest(tmp_path / "nope")
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match=re.escape(f"{tmp_path / 'file'}: not a folder")):
        load_manifest(tmp_path / "file")
