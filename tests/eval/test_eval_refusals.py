"""Evaluation refuses what would count twice or measure nothing: a repeated task, a second evaluation
into one folder, the same run twice in `compare`, an evaluation whose every episode crashed; the
rollout's own crash path records a crash."""

import contextlib
import json
import os
import signal
import subprocess
import sys

import pytest

from mgpp.errors import UserError
from mgpp.eval.report import compare
from mgpp.eval.rollout import EvalConfig, check_seeds, evaluate

TASK = "bimanual_lift_tray"


def test_a_repeated_task_is_refused_before_anything_runs(tmp_path):
    with pytest.raises(UserError, match=f"--task {TASK} given more than once"):
        evaluate(EvalConfig("no/such/checkpoint", [TASK, TASK], str(tmp_path / "ev")))
    assert not (tmp_path / "ev").exists()


def test_seed_checks_do_not_build_the_evaluation_range():
    # a billion episodes: the check reads the demos' seeds only (a set of the range would take tens of GB)
    full = {"dataset": {"tasks": {TASK: {"seeds": [0, 1, 2]}}}}
    check_seeds(full, [TASK], 100_000, 10**9)
    with pytest.raises(UserError, match="overlap"):
        check_seeds(full, [TASK], 2, 10**9)


def test_a_task_the_checkpoint_never_trained_on_is_evaluated_with_a_warning(caplog):
    full = {"dataset": {"tasks": {TASK: {"seeds": [0, 1, 2]}}}}
    check_seeds(full, [TASK], 100_000, 10)
    assert not caplog.records
    check_seeds(full, [TASK, "bimanual_push_box"], 100_000, 10)
    (said,) = [r.getMessage() for r in caplog.records]
    assert said.startswith(
        "the checkpoint was never trained on bimanual_push_box (its demos: bimanual_lift_tray)"
    )


def _info(tmp_path, name: str, crashed: int, n: int = 2) -> str:
    per_task = {TASK: {"pc_success": 0.0, "n_episodes": n, "successes": 0, "crashed": crashed,
                       "seeds": [100_000, 100_001]}}  # fmt: skip
    info = {"method": "mgpp", "train_seed": 0, "step": 1, "checkpoint": f"runs/{name}", "split": "test",
            "max_steps": 25, "per_task": per_task, "aggregated": {"n_episodes": n, "crashed": crashed}}  # fmt: skip
    (tmp_path / name).mkdir()
    (tmp_path / name / "eval_info.json").write_text(json.dumps(info))
    return str(tmp_path / name)


def test_compare_refuses_a_run_given_twice_and_leaves_out_one_that_measured_nothing(tmp_path):
    ok, dead = _info(tmp_path, "a", 0), _info(tmp_path, "b", 2)
    with pytest.raises(UserError, match="the same evaluation as"):
        compare([ok, ok], tmp_path / "cmp")
    md, _ = compare([ok, dead], tmp_path / "cmp")
    text = md.read_text()
    assert "every episode crashed: nothing measured, left out of the table" in text
    assert "(n=2)" not in text  # one run in the mean, not two


def test_eval_exits_1_when_every_episode_crashed(tmp_path, monkeypatch, capsys):
    import mgpp.eval.rollout as rollout
    from mgpp import cli

    agg = {"n_episodes": 2, "crashed": 2, "successes": 0, "pc_success": 0.0, "ci95": [0.0, 65.8]}
    info = {"split": "test", "per_task": {TASK: {**agg, "mean_steps": 0.0}}, "aggregated": agg}
    monkeypatch.setattr(rollout, "evaluate", lambda cfg, progress=True: info)
    rc = cli.main(["eval", "--checkpoint", "x", "--task", TASK, "--split", "test", "--episodes", "2",
                   "--out", str(tmp_path / "ev")])  # fmt: skip
    assert rc == 1
    assert "every one of the 2 episodes crashed" in capsys.readouterr().err


@contextlib.contextmanager
def _rollout_worker_whose_policy_raises(tmp_path, tiny_config, error: BaseException):
    """The eval worker's state as its initializer leaves it, with a policy whose encoder raises ``error``."""
    from mgpp.eval import rollout
    from mgpp.models.decoding import Decoder
    from mgpp.models.language import LanguageEncoder
    from mgpp.models.modeling_mgpp import MGPPAgent

    agent = MGPPAgent(tiny_config("peract2")).eval()

    def raising(batch):
        raise error

    agent.encode = raising
    cfg = EvalConfig("unused", [TASK], str(tmp_path), max_steps=1)
    rollout._WORKER.update(agent=agent, language=LanguageEncoder(), envs={}, cfg=cfg, resolution=32,
                           decoder=Decoder())  # fmt: skip
    try:
        yield rollout
    finally:
        for env in rollout._WORKER.get("envs", {}).values():
            env.close()
        rollout._WORKER.clear()


def test_a_policy_that_raises_is_recorded_as_a_crash_by_the_rollout(tmp_path, tiny_config):
    """The rollout's own exception path (not a hand-built result): the episode is a crash, with its reason."""
    with _rollout_worker_whose_policy_raises(
        tmp_path, tiny_config, RuntimeError("a bug inside the policy")
    ) as r:
        result = r._worker_episode((TASK, 0, 100_000))
    assert result.crashed and not result.success
    assert result.failure == "crash: RuntimeError: a bug inside the policy"


def test_the_users_setup_failing_inside_an_episode_stops_the_evaluation(tmp_path, tiny_config):
    """A UserError in an episode (no OpenGL with this MUJOCO_GL, ...) is not a crash of that episode: every
    episode would fail alike, so it ends the evaluation as the user's one line."""
    error = UserError("MUJOCO_GL=osmesa: mujoco cannot make an OpenGL context with it here")
    with (
        _rollout_worker_whose_policy_raises(tmp_path, tiny_config, error) as r,
        pytest.raises(UserError, match="MUJOCO_GL=osmesa"),
    ):
        r._worker_episode((TASK, 0, 100_000))


HOLD = "import sys, time; from mgpp.fileio import writer_lock\nwith writer_lock(sys.argv[1], 'eval'):\n    print('held', flush=True); time.sleep(600)"


def test_a_second_evaluation_into_one_folder_exits_at_once_and_a_killed_one_never_blocks(tmp_path):
    """The folder's lock comes first: before the checkpoint is read (none exists here) or anything runs."""
    out = tmp_path / "ev"
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], stdout=subprocess.PIPE, text=True)
    args = [sys.executable, "-m", "mgpp.cli", "eval", "--checkpoint", str(tmp_path / "none"), "--task", TASK,
            "--out", str(out)]  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        busy = subprocess.run(args, capture_output=True, text=True, timeout=300)
        assert busy.returncode == 2, busy.stderr[-2000:]
        assert (
            busy.stderr
            == f"mgpp eval: error: {out} is being written by another mgpp eval (pid {holder.pid})\n"
        )
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait()
    free = subprocess.run(args, capture_output=True, text=True, timeout=300)  # the lock died with its holder
    assert free.returncode == 2 and "no checkpoint at" in free.stderr and "being written" not in free.stderr
