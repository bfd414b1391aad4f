"""The numbers the README and the releases page copy from files agree with those files, and the README
keeps the shape issue 47 asked for (short, the two make commands first, no run letters).

- Each row of a releases table (a row starting with `checkpoints/NAME`) states the success, successes
  out of episodes and the 95% interval of docs/evals/test_split/NAME/eval_info.json, rounded.
- The README's results table is docs/results.md's (which `mgpp table` writes), line for line.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
EVALS = ROOT / "docs" / "evals" / "test_split"
RELEASE_ROW = re.compile(r"^\| `checkpoints/(\w+)`.*\| ([\d.]+)% \((\d+)/(\d+)\) \| (\d+)-(\d+)% \|$")


def _release_rows(path: Path) -> dict[str, tuple[float, int, int, int, int]]:
    rows = {}
    for line in path.read_text().splitlines():
        m = RELEASE_ROW.match(line)
        if m:
            name, pct, k, n, lo, hi = m.groups()
            rows[name] = (float(pct), int(k), int(n), int(lo), int(hi))
    return rows


@pytest.mark.parametrize("page", ["README.md", "docs/releases.md"])
def test_release_tables_state_the_committed_eval_files(page):
    rows = _release_rows(ROOT / page)
    released = sorted(p.name for p in EVALS.iterdir() if (p / "eval_info.json").is_file())
    assert sorted(rows) == released, f"{page}: rows for {sorted(rows)}, eval files for {released}"
    for name, (pct, k, n, lo, hi) in rows.items():
        agg = json.loads((EVALS / name / "eval_info.json").read_text())["aggregated"]
        assert (k, n) == (agg["successes"], agg["n_episodes"]), (page, name)
        assert pct == pytest.approx(agg["pc_success"], abs=0.05), (page, name)
        assert (lo, hi) == tuple(round(x) for x in agg["ci95"]), (page, name, agg["ci95"])


def test_release_eval_files_are_test_split():
    for path in EVALS.glob("*/eval_info.json"):
        assert json.loads(path.read_text())["split"] == "test", path


def test_readme_results_table_is_the_generated_one():
    generated = [ln for ln in (ROOT / "docs" / "results.md").read_text().splitlines() if ln.startswith("|")]
    readme = (ROOT / "README.md").read_text().splitlines()
    start = readme.index(generated[0])  # the header line of the generated table
    assert readme[start : start + len(generated)] == generated, "README's results table != docs/results.md"


def test_readme_is_short_starts_with_the_two_commands_and_names_no_runs():
    text = (ROOT / "README.md").read_text()
    lines = text.splitlines()
    assert len(lines) <= 250, len(lines)
    assert lines[1].startswith("make demo") and lines[2].startswith("make test"), lines[:3]
    # the experiments log names runs by letters (run AD, runs BI/BI1, CD1): the README cites none
    letters = re.findall(r"\bruns? [A-Z]{1,2}\d?\b", text)
    assert not letters, letters
