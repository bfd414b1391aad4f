"""Evaluation end to end at the tiniest size, seed refusal, executor failures, resume, and `compare`."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from collections import Counter
from dataclasses import asdict
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from mgpp.data.dataset import load_manifest
from mgpp.errors import UserError
from mgpp.eval.report import compare, comparison, markdown_table
from mgpp.eval.rollout import EvalConfig, check_seeds, evaluate, load_agent, run_episode
from mgpp.models.decoding import DecodingConfig

MGPP = [sys.executable, "-m", "mgpp.cli"]


class _Fixed:
    """A decoder that always gives one action (the executor's failures are under test, not the policy)."""

    def __init__(self, action) -> None:
        self.action, self.repairs = action, Counter()

    def reset(self) -> None:
        pass

    def __call__(self, agent, batch):
        return [self.action]


TASK = "bimanual_lift_tray"


def test_quickstart_leaves_eval_info_video_render_grid_and_report(quickstart):
    info = json.loads((quickstart / "eval" / "eval_info.json").read_text())
    assert info["method"] == "mgpp" and info["step"] == 3
    (ep,) = info["per_episode"]
    assert ep["seed"] == 1000 and ep["task"] == TASK and isinstance(ep["success"], bool)
    assert 1 <= ep["steps"] <= 25 and (ep["success"] or ep["failure"])
    assert ep["seconds"] > 0 and ep["inference_s"] > 0 and ep["simulation_s"] > 0
    agg = info["per_task"][TASK]
    assert agg["n_episodes"] == 1 and agg["pc_success"] == 100.0 * ep["success"]
    assert info["aggregated"]["n_episodes"] == 1

    import imageio_ffmpeg

    frames = imageio_ffmpeg.read_frames(ep["video"])
    meta = next(frames)
    assert meta["size"] == (64, 32)  # front | overhead, 32 px each
    assert sum(1 for _ in frames) >= 2

    grids = sorted((quickstart / "renders").glob("episode000_*.png"))
    assert grids
    img = iio.imread(grids[0])
    assert img.shape[1] == 6 * 32 and img.shape[0] >= 6 * 32  # six columns; six camera rows + caption
    assert img[-6 * 32 :, :32].std() > 0  # the truth column shows a real image

    report = (quickstart / "report.md").read_text()
    assert "| `mgpp` |" in report and "![render grid](renders/" in report
    assert "Decoding: a no-op repeated on the next step is decoded again" in report  # avoid_noop, the default
    # the quickstart's recipe: the in-place head trained, the arms' order kept, both named in the report
    saved = json.loads((quickstart / "train" / "config.json").read_text())
    # the general recipe: the cpu preset (its in-place head on) and the default decoding
    assert saved["agent"]["policy"]["in_place_head"] is True and "decoding" not in saved
    assert info["decoding"] == asdict(DecodingConfig())
    assert "`--keep-arm-order`" not in report and "`policy.in_place_head`" in report
    # --sharp-gaussians: one sharp splat per in-bounds front/overhead pixel (configuration_mgpp.sharp_gaussians)
    saved = json.loads((quickstart / "train" / "config.json").read_text())["agent"]
    assert saved["render"]["eps2d"] == 0.03 and saved["render"]["beyond_bounds"] == "ignore"
    assert saved["render"]["cameras"] == ["front", "overhead"] and saved["gaussians"]["num_points"] == 16384
    assert "sharp pixel-aligned Gaussians" in report
    assert (quickstart / "training_curves.png").exists()
    # trained on the demo and on its replay through the executor, both listed in the report
    reached = load_manifest(quickstart / "reached")
    assert len(reached["episodes"]) == 1 and reached["replayed_from"]["data"] == str(
        (quickstart / "demos").resolve()
    )
    saved = json.loads((quickstart / "train" / "config.json").read_text())["train"]["data"]
    assert [Path(d).name for d in saved] == ["demos", "reached"]
    assert report.count("episodes 1") >= 2 and "replayed through the executor" in report


def test_demonstration_seeds_and_training_demos_are_refused(quickstart):
    for extra, says in ((["--start-seed", "0"], "demonstration seeds are demo 0-999"),
                        (["--split", "test", "--start-seed", "1000"], "not a test seed")):  # fmt: skip
        res = subprocess.run(
            [*MGPP, "eval", "--checkpoint", str(quickstart / "train"), "--task", TASK, *extra,
             "--episodes", "2", "--out", str(quickstart / "bad_eval")],
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert res.returncode == 2 and says in res.stderr, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1
    assert not (quickstart / "bad_eval" / "eval_info.json").exists()
    # checkpoints whose demos came from other seeds (before the splits): their seeds are still refused
    full = {"dataset": {"tasks": {TASK: {"seeds": [0, 1, 2]}}}}
    check_seeds(full, [TASK], 3, 25)  # just past the demos: fine
    check_seeds(full, ["bimanual_push_box"], 0, 25)  # another task's seeds are its own
    with pytest.raises(ValueError, match="overlap"):
        check_seeds(full, [TASK], 2, 1)


def test_executor_failure_is_a_recorded_failure_not_a_crash_and_traced(quickstart, tmp_path):
    from mgpp.models.language import LanguageEncoder
    from mgpp.sim.env import BimanualEnv
    from mgpp.sim.types import CAMERAS, ArmAction, BimanualAction

    agent, _, _, _ = load_agent(quickstart / "train")
    down = np.array([1.0, 0.0, 0.0, 0.0])  # xyzw: gripper pointing down
    cases = {
        # each arm reaching across to the far side of the other: inside the workspace, not reachable
        "executor: unreachable": {
            "right": ArmAction(np.array([0.40, 0.62, 0.85]), down, 1.0),
            "left": ArmAction(np.array([0.40, -0.62, 0.85]), down, 1.0),
        },
        # a voxel the grid has but the executor's workspace (2 cm inside the scene bounds) does not
        "executor: right arm target": {
            "right": ArmAction(np.array([-0.41, 0.0, 0.79]), down, 1.0),
            "left": ArmAction(np.array([0.0, 0.3, 1.1]), down, 1.0),
        },
    }
    env = BimanualEnv(TASK, resolution=32, cameras=list(CAMERAS))
    try:
        for expected, arms in cases.items():
            trace = tmp_path / f"{len(expected)}.json"
            r = run_episode(agent, LanguageEncoder(), env, seed=1005, index=0, max_steps=3, trace_path=trace,
                            decoder=_Fixed(BimanualAction(arms)))  # fmt: skip
            assert not r.success and r.steps == 1
            assert r.failure.startswith(expected), r.failure
            # the trace holds the one step: the actions as decoded, where the arms were, the executor's error
            assert r.trace == str(trace)
            (step,) = json.loads(trace.read_text())["steps"]
            assert step["step"] == 0 and not step["success"] and r.failure.endswith(step["error"])
            assert step["repairs"] == []  # no decoding repair changed it
            for arm, act in arms.items():
                assert step["arms"][arm]["target"] == pytest.approx(act.pos.tolist())
                assert step["arms"][arm]["gripper_open"] == 1.0 and len(step["arms"][arm]["from"]) == 3
    finally:
        env.close()


def test_interrupted_evaluation_skips_finished_episodes(quickstart, tmp_path):
    out = tmp_path / "ev"
    cfg = EvalConfig(str(quickstart / "train"), [TASK], str(out), episodes=1, max_steps=2)
    first = evaluate(cfg, progress=False)
    more = evaluate(EvalConfig(**{**cfg.__dict__, "episodes": 2}), progress=False)
    lines = (out / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 2  # episode 0 was not run again
    assert more["per_episode"][0] == first["per_episode"][0]
    assert [e["seed"] for e in more["per_episode"]] == [1000, 1001]


def test_the_decoding_is_recorded_and_episodes_decoded_otherwise_are_rerun(quickstart, tmp_path):
    out = tmp_path / "ev"
    cfg = EvalConfig(str(quickstart / "train"), [TASK], str(out), episodes=1, max_steps=1, avoid_noop=False)
    plain = evaluate(cfg, progress=False)
    # the run's recommended decoding (the defaults) with the flag's override
    assert plain["decoding"] == {**asdict(DecodingConfig()), "avoid_repeated_noop": False}
    apart = evaluate(EvalConfig(**{**cfg.__dict__, "min_arm_separation": 0.1}), progress=False)
    assert apart["decoding"]["min_arm_separation"] == 0.1
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert [r["decoding"]["min_arm_separation"] for r in records] == [None, 0.1]  # rerun, not reused
    evaluate(EvalConfig(**{**cfg.__dict__, "min_arm_separation": 0.1}), progress=False)
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 2  # same decoding: reused
    moved = evaluate(EvalConfig(**{**cfg.__dict__, "avoid_noop": None}), progress=False)
    assert moved["decoding"]["avoid_repeated_noop"]  # on: the run's (the default)
    ordered = evaluate(EvalConfig(**{**cfg.__dict__, "keep_arm_order": 0.05}), progress=False)
    assert ordered["decoding"]["arm_order_gap"] == 0.05
    off = evaluate(EvalConfig(**{**cfg.__dict__, "keep_arm_order": 0.0}), progress=False)
    assert off["decoding"] == plain["decoding"]  # 0 turns it off
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(records) == 4  # a third and a fourth decoding: rerun; the fifth is the first's, reused
    with pytest.raises(UserError, match="min_arm_separation: must be between 0 and"):
        evaluate(EvalConfig(**{**cfg.__dict__, "min_arm_separation": 5.0}), progress=False)


def test_episodes_logged_before_the_decoder_are_run_again_and_the_same_decoding_is_reused(tmp_path):
    from mgpp.eval.rollout import EpisodeResult, _done_episodes

    ok = EpisodeResult(TASK, 0, 1000, True, 3, None, 1.0, 0, 0, 0)
    log = tmp_path / "episodes.jsonl"
    # lines from before the Decoder: its keep-arm-order and in-place decoded otherwise, so they are redone
    old = {**ok.__dict__, "checkpoint": "C", "max_steps": 25}
    log.write_text(
        json.dumps(old) + "\n" + json.dumps({**old, "min_arm_separation": 0.0, "avoid_noop": True}) + "\n"
    )
    assert _done_episodes(log, "C", 25) == {}
    now = asdict(DecodingConfig())
    log.write_text(json.dumps({**old, "decoding": now}) + "\n")
    assert list(_done_episodes(log, "C", 25, now)) == [(TASK, 1000)]
    assert _done_episodes(log, "C", 25, {**now, "min_arm_separation": 0.1}) == {}


def _info(method: str, seed: int, rates: dict[str, float]) -> dict:
    per_task = {t: {"pc_success": r, "n_episodes": 25, "successes": round(r / 4)} for t, r in rates.items()}
    return {"method": method, "train_seed": seed, "step": 100, "checkpoint": f"runs/{method}{seed}",
            "per_task": per_task, "aggregated": {"n_episodes": 25 * len(rates)}}  # fmt: skip


def test_compare_two_synthetic_eval_infos(tmp_path):
    a = tmp_path / "a" / "eval_info.json"
    b = tmp_path / "b.json"
    a.parent.mkdir()
    a.write_text(json.dumps(_info("mgpp", 0, {"lift": 40.0, "push": 80.0})))
    b.write_text(json.dumps(_info("peract2", 0, {"lift": 20.0, "push": 8.0})))
    md, png = compare([a.parent, b], tmp_path / "cmp")
    text = md.read_text()
    assert "| `peract2` | 20.0 | 8.0 | 14.0 |" in text
    assert "| `mgpp` | 40.0 | 80.0 | 60.0 |" in text
    assert text.index("`peract2`") < text.index("`mgpp` |")  # ablation order, baseline first
    assert iio.imread(png).ndim == 3
    # two training seeds of one method: mean and sample std
    two = markdown_table(comparison([_info("mgpp", 0, {"lift": 40.0}), _info("mgpp", 1, {"lift": 60.0})]))
    assert "| `mgpp` | 50.0 ± 14.1 (n=2) | 50.0 |" in two
    with pytest.raises(UserError, match="no eval_info.json"):
        compare([tmp_path / "nothing"], tmp_path / "cmp")


def test_learning_curves_plot_val_logs_and_name_a_run_without_one(tmp_path):
    from mgpp.eval.report import learning_curves

    for method in ("mgpp", "peract2"):
        run = tmp_path / method
        run.mkdir()
        (run / "config.json").write_text(json.dumps({"agent": {"method": method}}))
        rows = [{"step": s, "train_minutes": s / 100, "within_1_voxel": s / 1000, "rot_within_10_deg": 0.5,
                 "gripper_acc": 0.9} for s in (100, 200, 300)]  # fmt: skip
        (run / "val.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    png = learning_curves([tmp_path / "mgpp", tmp_path / "peract2"], tmp_path / "out" / "curves.png")
    assert iio.imread(png).ndim == 3
    (tmp_path / "bare").mkdir()
    with pytest.raises(UserError, match="no validation log"):
        learning_curves([tmp_path / "bare"], tmp_path / "x.png")


def test_torn_last_line_of_the_episode_log_is_dropped(tmp_path):
    from mgpp.eval.rollout import EpisodeResult, _done_episodes

    ok = EpisodeResult(TASK, 0, 1000, True, 3, None, 1.0, 0, 0, 0)
    record = {**ok.__dict__, "checkpoint": "C", "max_steps": 25, "decoding": asdict(DecodingConfig())}
    log = tmp_path / "episodes.jsonl"
    log.write_text(json.dumps(record) + "\n" + json.dumps({**record, "seed": 1001})[:40])  # killed mid-write
    done = _done_episodes(log, "C", 25)
    assert list(done) == [(TASK, 1000)]  # the torn episode is redone
    assert log.read_text() == json.dumps(record) + "\n"  # the next record starts on its own line


def test_a_crashed_episode_counts_as_a_failure_and_apart_and_is_retried(tmp_path):
    from mgpp.eval.rollout import EpisodeResult, _done_episodes, eval_info

    ok = EpisodeResult(TASK, 0, 1000, True, 3, None, 1.0, 0.1, 0.5, 0.2)
    failed = EpisodeResult(TASK, 1, 1001, False, 2, "executor: unreachable", 1.0, 0.1, 0.5, 0.2)
    crashed = EpisodeResult(TASK, 2, 1002, False, 0, "crash: IndexError: x", 0.0, 0, 0, 0, crashed=True)
    cfg = EvalConfig("C", [TASK], str(tmp_path), episodes=3)
    info = eval_info([ok, failed, crashed], cfg, {"agent": {"method": "mgpp"}}, "C", 7, 3.0)
    agg = info["per_task"][TASK]
    assert (agg["pc_success"], agg["n_episodes"], agg["successes"], agg["failures"], agg["crashed"]) == (
        100 / 3, 3, 1, 2, 1)  # fmt: skip
    assert info["aggregated"]["crashed"] == 1 and info["aggregated"]["pc_success"] == 100 / 3
    assert info["split"] == "dev" and agg["ci95"] == pytest.approx([6.15, 79.23], abs=0.01)
    log = tmp_path / "episodes.jsonl"
    dec = asdict(DecodingConfig())
    log.write_text("".join(json.dumps({**r.__dict__, "checkpoint": "C", "max_steps": 25, "decoding": dec}) + "\n"
                           for r in (ok, failed, crashed)))  # fmt: skip
    assert sorted(_done_episodes(log, "C", 25)) == [(TASK, 1000), (TASK, 1001)]  # the crash is rerun
    (tmp_path / "ev").mkdir()
    (tmp_path / "ev" / "eval_info.json").write_text(json.dumps(info))
    md, _ = compare([tmp_path / "ev"], tmp_path / "cmp")
    assert "3 episodes (1 crashed, counted as failures)" in md.read_text()


def test_peract2_quickstart_writes_its_report_and_a_rerun_with_another_method_is_refused(
    quickstart, tmp_path
):
    out = tmp_path / "qs"
    out.mkdir()
    shutil.copytree(quickstart / "demos", out / "demos")  # the same demo: collection adopts it
    args = ["quickstart", "--task", TASK, "--demos", "1", "--steps", "2", "--episodes", "1", "--resolution",
            "32", "--workers", "1", "--out", str(out)]  # fmt: skip
    res = subprocess.run([*MGPP, *args, "--method", "peract2"], capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    report = (out / "report.md").read_text()
    assert "| `peract2` |" in report and "No renders: `peract2` has no Gaussian branch" in report
    assert "![render grid]" not in report and not (out / "renders").exists()
    info = json.loads((out / "eval" / "eval_info.json").read_text())
    assert info["method"] == "peract2" and info["eval_config"]["device"] == "cpu"
    again = subprocess.run([*MGPP, *args, "--method", "mgpp"], capture_output=True, text=True, timeout=300)
    assert again.returncode == 2 and "Traceback" not in again.stderr, again.stderr[-2000:]
    line = again.stderr.strip().splitlines()[-1]  # after the collection's progress lines
    assert line.startswith("mgpp quickstart: error: ") and "--method mgpp (run: peract2)" in line, line
    assert "another --out" in line
