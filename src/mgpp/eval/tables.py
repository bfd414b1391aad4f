"""Results tables as the paper prints them, generated from eval_info.json files, never typed.

One table is methods x tasks. A cell is the mean success over the method's training seeds with their
range (min-max), and a 95% Wilson interval over all of its episodes pooled; the last columns are each
method's average over the tasks and its average rank (1 = best on a task; ties share the mean rank),
as the paper's Table 1 has. Every file of one table must be of one split (a dev number beside a test
number would read as one kind), and one training seed of a method may appear once.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from mgpp.errors import UserError
from mgpp.eval.report import METHOD_ORDER, load_eval_info
from mgpp.eval.rollout import wilson_interval
from mgpp.fileio import make_dir


def gather(paths: list[str | Path]) -> dict[str, Any]:
    """{"split", "tasks", "methods", "runs": {method: {seed: info}}} from eval_info files or folders;
    refuses mixed splits and a (method, training seed) given twice, in one line each."""
    runs: dict[str, dict[Any, dict]] = defaultdict(dict)
    where: dict[tuple[str, Any], str] = {}
    splits: dict[str, str] = {}
    tasks: list[str] = []
    for path in paths:
        info = load_eval_info(path)
        split = info.get("split", "unknown (written before the seed splits)")
        splits.setdefault(split, str(path))
        if len(splits) > 1:
            raise UserError(
                f"{path}: split {split!r}, but {splits[next(iter(splits))]} is {next(iter(splits))!r}; "
                "one table holds one split"
            )
        key = (info["method"], info.get("train_seed"))
        if key in where:
            raise UserError(
                f"{path}: method {key[0]} with training seed {key[1]} is already in the table ({where[key]}); "
                "give each training seed's evaluation once"
            )
        where[key] = str(path)
        runs[info["method"]][info.get("train_seed")] = {**info, "_path": str(path)}
        tasks += [t for t in info["per_task"] if t not in tasks]
    if not runs:
        raise UserError("table: no eval_info.json given")
    methods = sorted(runs, key=lambda m: (METHOD_ORDER.index(m) if m in METHOD_ORDER else 99, m))
    return {"split": next(iter(splits)), "tasks": tasks, "methods": methods, "runs": dict(runs)}


def cells(table: dict[str, Any]) -> dict[str, dict[str, dict[str, Any] | None]]:
    """Per method and task: mean, min, max over training seeds, the pooled Wilson interval, seeds and
    episodes; None where no run of the method evaluated the task."""
    out: dict[str, dict[str, dict[str, Any] | None]] = {}
    for m in table["methods"]:
        out[m] = {}
        for t in table["tasks"]:
            aggs = [info["per_task"][t] for info in table["runs"][m].values() if t in info["per_task"]]
            if not aggs:
                out[m][t] = None
                continue
            rates = [float(a["pc_success"]) for a in aggs]
            ok, n = sum(int(a["successes"]) for a in aggs), sum(int(a["n_episodes"]) for a in aggs)
            out[m][t] = {
                "mean": float(np.mean(rates)),
                "min": min(rates),
                "max": max(rates),
                "ci95": wilson_interval(ok, n),
                "seeds": len(aggs),
                "episodes": n,
            }
    return out


def average_ranks(values: dict[str, dict[str, dict | None]], tasks: list[str]) -> dict[str, float | None]:
    """Each method's mean rank over the tasks every method evaluated (1 = highest mean; ties share)."""
    shared = [t for t in tasks if all(values[m][t] is not None for m in values)]
    if not shared:
        return dict.fromkeys(values)
    ranks: dict[str, list[float]] = defaultdict(list)
    for t in shared:
        means = {m: values[m][t]["mean"] for m in values}
        for m, v in means.items():
            above = sum(1 for w in means.values() if w > v)
            tied = sum(1 for w in means.values() if w == v)
            ranks[m].append(above + (tied + 1) / 2)
    return {m: float(np.mean(ranks[m])) for m in values}


def _shown(path: str) -> str:  # a checkpoint path, relative to the working directory where it lies inside
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return path


def _provenance(info: dict[str, Any]) -> str:
    """How a row's checkpoint was trained, from its eval file: the command, the training minutes, where
    the full config lies. Evaluations of checkpoints saved before mgpp recorded these say so."""
    training = info.get("training") or {}
    commands, seconds = training.get("commands") or [], training.get("train_seconds")
    made = f"trained by `{commands[0]}`" if commands else "training command not recorded"
    if len(commands) > 1:
        made += f" (and {len(commands) - 1} resume{'s' if len(commands) > 2 else ''})"
    minutes = (
        f"{seconds / 60:.0f} min of training" if seconds is not None else "training minutes not recorded"
    )
    return f"{made}, {minutes}; its config: `config` in `{info['_path']}`"


def markdown(table: dict[str, Any], title: str = "Success rate (%)", command: str | None = None) -> str:
    """The table as Markdown: a heading naming the split, one row per method, a line per run, and the
    ``command`` that wrote it."""
    values = cells(table)
    tasks = table["tasks"]
    ranks = average_ranks(values, tasks)
    lines = [
        f"## {title}, {table['split']} split",
        "",
        "Mean over training seeds (min-max), then the 95% Wilson interval over all their episodes."
        + (f" Written by `{command}`." if command else ""),
        "",
        "| method | "
        + " | ".join(f"`{t.removeprefix('bimanual_')}`" for t in tasks)
        + " | average | avg. rank |",
        "|---" * (len(tasks) + 3) + "|",
    ]
    for m in table["methods"]:
        row, means = [], []
        for t in tasks:
            c = values[m][t]
            if c is None:
                row.append("-")
                continue
            means.append(c["mean"])
            spread = f" ({c['min']:.0f}-{c['max']:.0f})" if c["seeds"] > 1 else ""
            lo, hi = c["ci95"]
            row.append(f"{c['mean']:.1f}{spread} [{lo:.0f}-{hi:.0f}]")
        avg = f"{np.mean(means):.1f}" if means else "-"
        rank = "-" if ranks[m] is None else f"{ranks[m]:.1f}"
        lines.append(f"| `{m}` | " + " | ".join(row) + f" | {avg} | {rank} |")
    lines += ["", "Runs:"]
    for m in table["methods"]:
        for seed, info in table["runs"][m].items():
            n = info["aggregated"]["n_episodes"]
            lines.append(
                f"- `{m}`, training seed {seed}: `{_shown(info['checkpoint'])}` (step {info.get('step')}), {n} episodes "
                f"from seed {info.get('start_seed')}; {_provenance(info)}"
            )
    return "\n".join(lines) + "\n"


def write_table(
    paths: list[str | Path], out: str | Path, title: str = "Success rate (%)", command: str | None = None
) -> Path:
    """Write the Markdown table of ``paths`` to ``out`` (a .md file); returns its path."""
    text = markdown(gather(paths), title, command)
    out = Path(out)
    make_dir(out.parent)
    out.write_text(text)
    return out
