"""What `mgpp export` and `mgpp import --format lerobot` refuse: one line on stderr, exit 2, nothing written."""

import pytest

from mgpp import cli
from mgpp.data.dataset import episode_entry, episode_path, write_manifest
from mgpp.data.episode import SCHEMA_VERSION, write_episode


@pytest.fixture
def refused(capsys):
    """``refused(*args)``: run ``mgpp ARGS`` in this process; its one stderr line (exit 2 asserted)."""

    def run(*args: str) -> str:
        code = cli.main(list(args))
        err = capsys.readouterr().err
        # robosuite logs its controller config as the simulator starts: its line, not mgpp's
        lines = [x for x in err.splitlines() if x.strip() and not x.startswith("[robosuite INFO]")]
        assert code == 2 and len(lines) == 1 and "Traceback" not in err, err[-2000:]
        assert lines[0].startswith(f"mgpp {args[0]}: error: "), lines[0]
        return lines[0]

    return run


def _dataset(path, rec, task="bimanual_lift_tray"):
    rec.task = task
    (path / "episodes").mkdir(parents=True)
    write_episode(episode_path(path, 0), rec)
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "task": task,
        "cameras": rec.cameras,
        "resolution": rec.resolution,
        "instruction_variations": [rec.instruction],
        "roles": rec.roles,
        "episodes": [episode_entry(0, rec)],
    }
    write_manifest(path, manifest)
    return path


def test_export_refusals(tmp_path, make_record, refused):
    assert "no such folder" in refused(
        "export", "--format", "lerobot", str(tmp_path / "nothing"), str(tmp_path / "o")
    )
    data = _dataset(tmp_path / "data", make_record(t=40))
    (tmp_path / "file").write_text("x")
    assert "is a file" in refused("export", "--format", "lerobot", str(data), str(tmp_path / "file"))
    assert "inside the dataset folder" in refused("export", "--format", "lerobot", str(data), str(data / "x"))
    assert "--crf 64" in refused(
        "export", "--format", "lerobot", str(data), str(tmp_path / "o"), "--crf", "64"
    )
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "notes.txt").write_text("mine")
    assert "is not empty (notes.txt)" in refused(
        "export", "--format", "lerobot", str(data), str(tmp_path / "full")
    )
    # the synthetic episode's 5 state values are not lift_tray's MuJoCo state: said, not a traceback
    line = refused("export", "--format", "lerobot", str(data), str(tmp_path / "o"), "--no-progress")
    assert "simulator states of 5 values" in line and "episode_000000.h5" in line
    assert not (tmp_path / "o").exists()  # refused before an episode was done: no folder left
    with pytest.raises(SystemExit):  # argparse: the formats are listed in --help
        cli.main(["export", "--format", "rlds", str(data), str(tmp_path / "o")])


def test_import_refusals(tmp_path, refused):
    (tmp_path / "empty").mkdir()
    line = refused("import", "--format", "lerobot", str(tmp_path / "empty"), str(tmp_path / "o"))
    assert "no meta/info.json, so not a LeRobot dataset" in line
    (tmp_path / "v2" / "meta").mkdir(parents=True)
    (tmp_path / "v2" / "meta" / "info.json").write_text('{"codebase_version": "v2.1", "features": {}}')
    assert "codebase_version v2.1" in refused(
        "import", "--format", "lerobot", str(tmp_path / "v2"), str(tmp_path / "o")
    )
    assert not (tmp_path / "o").exists()
