"""`mgpp table`: means over training seeds with their range, pooled Wilson intervals, averages and
ranks from eval_info files; one split per table, each training seed once."""

import json
import subprocess
import sys

import pytest

from mgpp.errors import UserError
from mgpp.eval.tables import average_ranks, cells, gather, markdown

MGPP = [sys.executable, "-m", "mgpp.cli"]


def _info(tmp_path, method: str, seed: int, rates: dict[str, int], split: str = "test", n: int = 25):
    per_task = {t: {"pc_success": 100.0 * k / n, "n_episodes": n, "successes": k} for t, k in rates.items()}
    info = {"method": method, "train_seed": seed, "step": 9, "checkpoint": f"runs/{method}{seed}", "split": split,
            "start_seed": 100_000, "per_task": per_task, "aggregated": {"n_episodes": n * len(rates)}}  # fmt: skip
    path = tmp_path / f"{method}{seed}{split}" / "eval_info.json"
    path.parent.mkdir()
    path.write_text(json.dumps(info))
    return path


def test_cells_average_seeds_pool_episodes_and_rank_methods(tmp_path):
    paths = [
        _info(tmp_path, "mgpp", 0, {"lift": 20, "push": 10}),
        _info(tmp_path, "mgpp", 1, {"lift": 10, "push": 12}),
        _info(tmp_path, "peract2", 0, {"lift": 15, "push": 12}),
    ]
    table = gather(paths)
    assert table["methods"] == ["peract2", "mgpp"] and table["split"] == "test"
    c = cells(table)
    lift = c["mgpp"]["lift"]
    assert (lift["mean"], lift["min"], lift["max"], lift["seeds"], lift["episodes"]) == (
        60.0,
        40.0,
        80.0,
        2,
        50,
    )
    assert lift["ci95"] == pytest.approx((46.2, 72.4), abs=0.1)  # 30 of 50 pooled
    # lift: mgpp 60 > peract2 60? no: 60 = 60, a tie shares rank 1.5; push: mgpp 44 < peract2 48
    assert average_ranks(c, table["tasks"]) == {"peract2": 1.25, "mgpp": 1.75}
    md = markdown(table)
    assert (
        "test split" in md and "| `mgpp` | 60.0 (40-80) [46-72] | 44.0 (40-48) [31-58] | 52.0 | 1.8 |" in md
    )
    assert "| `peract2` | 60.0 [41-77] | 48.0 [30-67] | 54.0 | 1.2 |" in md


def test_mixed_splits_and_a_seed_given_twice_are_refused(tmp_path):
    a = _info(tmp_path, "mgpp", 0, {"lift": 5})
    with pytest.raises(UserError, match="one table holds one split"):
        gather([a, _info(tmp_path, "mgpp", 1, {"lift": 5}, split="dev")])
    with pytest.raises(UserError, match="training seed 0 is already in the table"):
        gather([a, a])


def test_table_cli_writes_the_markdown(tmp_path):
    paths = [_info(tmp_path, "mgpp", 0, {"lift": 20}), _info(tmp_path, "peract2", 0, {"lift": 15})]
    out = tmp_path / "docs" / "results.md"
    res = subprocess.run([*MGPP, "table", *map(str, paths), "--out", str(out), "--title", "Table 1"],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert out.read_text().startswith("## Table 1, test split")
    bad = subprocess.run([*MGPP, "table", str(paths[0]), str(paths[0]), "--out", str(out)],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


def test_each_run_line_names_its_training_command_minutes_and_config(tmp_path):
    """The eval file's `training` record (what the checkpoint kept) is printed per run; a checkpoint saved
    before mgpp recorded it says so rather than showing nothing."""
    recorded, old = _info(tmp_path, "mgpp", 0, {"lift": 20}), _info(tmp_path, "peract2", 0, {"lift": 15})
    info = json.loads(recorded.read_text())
    info["training"] = {"commands": ["mgpp train --data d --out r", "mgpp train --data d --out r --resume"],
                        "train_seconds": 5400.0}  # fmt: skip
    recorded.write_text(json.dumps(info))
    md = markdown(gather([recorded, old]))
    assert (
        "trained by `mgpp train --data d --out r` (and 1 resume), 90 min of training; "
        f"its config: `config` in `{recorded}`" in md
    )
    assert "training command not recorded, training minutes not recorded" in md
