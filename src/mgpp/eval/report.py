"""Reports: comparison tables across runs (methods x tasks, mean and spread over training seeds), bar
charts, training and learning curves. The one-page quickstart report (report.md) is written by
`mgpp.quickstart` from these pieces."""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mgpp.errors import UserError
from mgpp.fileio import make_dir

METHOD_ORDER = ("peract2", "gs", "manigaussian", "task_gs", "mgpp")


def load_eval_info(path: str | Path) -> dict[str, Any]:
    """An eval_info.json, given the file or the folder holding it; one-line errors naming the path."""
    p = Path(path)
    if p.is_dir():
        p = p / "eval_info.json"
    try:
        info = json.loads(p.read_text())
    except FileNotFoundError:
        raise UserError(f"{p}: no eval_info.json (run `mgpp eval` first)") from None
    except json.JSONDecodeError as e:
        raise UserError(f"{p}: not valid JSON ({e})") from None
    for key in ("method", "per_task"):
        if key not in info:
            raise UserError(f"{p}: not an eval_info.json (no {key!r})")
    return info


def comparison(infos: list[dict[str, Any]]) -> dict[str, Any]:
    """{"tasks": [...], "methods": [...], "cells": {method: {task: [pc_success per run]}}}."""
    cells: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    tasks: list[str] = []
    for info in infos:
        for task, agg in info["per_task"].items():
            cells[info["method"]][task].append(float(agg["pc_success"]))
            if task not in tasks:
                tasks.append(task)
    methods = sorted(cells, key=lambda m: (METHOD_ORDER.index(m) if m in METHOD_ORDER else 99, m))
    return {"tasks": tasks, "methods": methods, "cells": {m: dict(cells[m]) for m in methods}}


def _cell(values: list[float]) -> str:
    if not values:
        return "-"
    mean = float(np.mean(values))
    if len(values) == 1:
        return f"{mean:.1f}"
    return f"{mean:.1f} ± {float(np.std(values, ddof=1)):.1f} (n={len(values)})"


def markdown_table(comp: dict[str, Any]) -> str:
    """Methods x tasks: mean success (%) and, over several runs of a method, the sample std and count."""
    tasks = comp["tasks"]
    lines = ["| method | " + " | ".join(f"`{t}`" for t in tasks) + " | average |"]
    lines.append("|---" * (len(tasks) + 2) + "|")
    for m in comp["methods"]:
        row = comp["cells"][m]
        means = [float(np.mean(row[t])) for t in tasks if row.get(t)]
        avg = f"{np.mean(means):.1f}" if means else "-"
        lines.append(f"| `{m}` | " + " | ".join(_cell(row.get(t, [])) for t in tasks) + f" | {avg} |")
    return "\n".join(lines) + "\n"


def bar_chart(comp: dict[str, Any], path: str | Path, title: str = "success rate (%)") -> Path:
    """Grouped bars (tasks on x, one bar per method), error bars = std over runs where there are several."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks, methods = comp["tasks"], comp["methods"]
    width = 0.8 / max(len(methods), 1)
    fig, ax = plt.subplots(figsize=(max(4.0, 1.6 * len(tasks) + 1.5), 3.2), dpi=120)
    x = np.arange(len(tasks))
    for i, m in enumerate(methods):
        vals = [comp["cells"][m].get(t, []) for t in tasks]
        means = [float(np.mean(v)) if v else 0.0 for v in vals]
        errs = [float(np.std(v, ddof=1)) if len(v) > 1 else 0.0 for v in vals]
        ax.bar(x + (i - (len(methods) - 1) / 2) * width, means, width, yerr=errs, capsize=2, label=m)
    ax.set_xticks(x, [t.removeprefix("bimanual_") for t in tasks], rotation=15, fontsize=8)
    ax.set_ylim(0, 100)
    ax.set_ylabel(title)
    ax.legend(fontsize=7, ncol=min(len(methods), 5), loc="upper right")
    ax.grid(axis="y", alpha=0.3)
    return _save_figure(fig, path)


def compare(paths: list[str | Path], out: str | Path) -> tuple[Path, Path]:
    """Write OUT/comparison.md and OUT/comparison.png from several eval_info files; returns both paths."""
    infos = _distinct_runs(paths)
    comp = comparison([i for i in infos if not _nothing_measured(i)])
    out = Path(out)
    make_dir(out)
    png = bar_chart(comp, out / "comparison.png")
    runs = "\n".join(
        f"- `{info['method']}` (train seed {info.get('train_seed')}, step {info.get('step')}): "
        f"{info['aggregated']['n_episodes']} episodes{_crashed_note(info)}, checkpoint `{info['checkpoint']}`"
        for info in infos
    )
    md = out / "comparison.md"
    md.write_text(
        "# Success rates (%)\n\nMean over runs; with several runs of a method: ± sample std over them and n.\n\n"
        + markdown_table(comp)
        + f"\n![success rates]({png.name})\n\nRuns:\n{runs}\n"
    )
    return md, png


def _distinct_runs(paths: list[str | Path]) -> list[dict[str, Any]]:
    """The eval files of ``paths``; one given twice (the same file, or the same checkpoint evaluated on the
    same seeds and steps) is refused in one line: it would count as a second training seed."""
    infos, seen = [], {}
    for path in paths:
        info = load_eval_info(path)
        per_task = {t: tuple(a.get("seeds", ())) for t, a in info["per_task"].items()}
        key = (info.get("checkpoint"), info.get("max_steps"), json.dumps(per_task, sort_keys=True))
        if key in seen:
            raise UserError(
                f"{path}: the same evaluation as {seen[key]} (checkpoint {key[0]}); give each run once"
            )
        seen[key] = str(path)
        infos.append(info)
    return infos


def _nothing_measured(info: dict[str, Any]) -> bool:
    agg = info["aggregated"]
    return bool(agg.get("crashed")) and agg.get("crashed") == agg.get("n_episodes")


def _crashed_note(info: dict[str, Any]) -> str:
    crashed = info["aggregated"].get("crashed", 0)  # files from before crashes were counted apart have none
    if not crashed:
        return ""
    if _nothing_measured(info):
        return " (every episode crashed: nothing measured, left out of the table)"
    # since the seed splits (files with "split"), a crash counts as a failure; before, it was left out
    return (
        f" ({crashed} crashed, counted as failures)"
        if "split" in info
        else f" (+{crashed} crashed, not in the rates)"
    )


def training_curves(metrics_file: str | Path, path: str | Path) -> Path | None:
    """Loss curves of a run's metrics.jsonl (BC, render, prediction losses; translation accuracy)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(ln) for ln in Path(metrics_file).read_text().splitlines() if ln.strip()]
    if not rows:
        return None
    fig, axes = plt.subplots(1, 3, figsize=(10, 2.8), dpi=110)
    panels = (
        ("loss_bc", "loss_trans"),
        ("loss_recon", "loss_pred_next", "loss_pred_leader"),
        ("trans_acc", "rot_acc"),
    )
    for ax, keys in zip(axes, panels, strict=True):
        for k in keys:
            pts = [(r["step"], r[k]) for r in rows if k in r and math.isfinite(r[k])]
            if pts:
                s, v = zip(*pts, strict=True)
                ax.plot(s, _smooth(np.asarray(v)), label=k, lw=1.2)
        ax.set_xlabel("step")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    return _save_figure(fig, path)


def _save_figure(fig: Any, path: str | Path) -> Path:
    """Lay out, write (creating the folder) and close a matplotlib figure; returns the path."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    make_dir(path.parent)
    fig.savefig(path)
    plt.close(fig)
    return path


def _smooth(v: np.ndarray, k: int = 5) -> np.ndarray:
    if len(v) < 2 * k:
        return v
    pad = np.pad(v, (k // 2, k - 1 - k // 2), mode="edge")
    return np.convolve(pad, np.ones(k) / k, mode="valid")


LEARNING_PANELS = (  # (val.jsonl key, axis label) of `learning_curves`
    ("within_1_voxel", "translation within 1 voxel"),
    ("rot_within_10_deg", "rotation within 10 deg"),
    ("gripper_acc", "gripper accuracy"),
)


def learning_curves(runs: Sequence[str | Path], path: str | Path) -> Path:
    """Held-out open-loop accuracy vs training minutes of runs trained with --val-every (RUN/val.jsonl),
    one line per run labelled by its method and folder name."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(LEARNING_PANELS), figsize=(11, 3.0), dpi=110)
    for run in map(Path, runs):
        val = run / "val.jsonl"
        if not val.is_file():
            raise UserError(f"{val}: no validation log (train with --val-data DIR --val-every N)")
        rows = [json.loads(ln) for ln in val.read_text().splitlines() if ln.strip()]
        method = json.loads((run / "config.json").read_text())["agent"]["method"]
        for ax, (key, _) in zip(axes, LEARNING_PANELS, strict=True):
            ax.plot([r["train_minutes"] for r in rows], [100 * r[key] for r in rows], marker=".",
                    label=f"{method} ({run.name})")  # fmt: skip
    for ax, (_, label) in zip(axes, LEARNING_PANELS, strict=True):
        ax.set_xlabel("training minutes (2-core CPU)")
        ax.set_ylabel(f"{label} (%)")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    return _save_figure(fig, path)
