"""`mgpp eval --workers N` (eval/rollout_pool.py): the pool's size, and a worker that dies loses nothing:
its episodes are rerun, one alone after a death, and recorded as crashed after `WORKER_RETRIES` reruns."""

from __future__ import annotations

import json
import subprocess
import sys
from concurrent.futures import Future
from concurrent.futures.process import BrokenProcessPool

import pytest

import mgpp.eval.rollout_pool as rollout_pool
from mgpp.cluster import WORKER_RETRIES
from mgpp.errors import UserError
from mgpp.eval.rollout import EpisodeResult, EvalConfig, evaluate

MGPP = [sys.executable, "-m", "mgpp.cli"]
TASK = "bimanual_lift_tray"


def test_workers_are_capped_at_the_episodes_left_to_run(quickstart, tmp_path, monkeypatch, capsys):
    """--workers 4 for 2 episodes starts a pool of 2; for the 1 episode a rerun has left, no pool at all;
    more than 64 is refused by the parser."""
    import torch

    from mgpp import cli

    started = []

    class InProcessPool:  # records the pool's size; runs its jobs here, through the workers' own code
        _processes: dict = {}

        def __init__(self, workers, cfg, resolution, threads):
            started.append(workers)
            rollout_pool._pool_init(cfg, resolution, threads)

        def submit(self, fn, job):
            future = Future()
            future.set_result(fn(job))
            return future

        def shutdown(self, wait, cancel_futures):
            for env in rollout_pool._WORKER.get("envs", {}).values():
                env.close()
            rollout_pool._WORKER.clear()

    monkeypatch.setattr(rollout_pool, "_new_pool", InProcessPool)
    monkeypatch.setenv("LP_NUM_THREADS", "1")  # (a worker's setting, here set in this process)
    threads = torch.get_num_threads()
    try:
        cfg = EvalConfig(
            str(quickstart / "train"), [TASK], str(tmp_path / "ev"), episodes=2, max_steps=1, workers=4
        )
        assert evaluate(cfg, progress=False)["aggregated"]["n_episodes"] == 2 and started == [2]
        more = evaluate(EvalConfig(**{**cfg.__dict__, "episodes": 3}), progress=False)
    finally:
        torch.set_num_threads(threads)
    assert more["aggregated"]["n_episodes"] == 3 and started == [2]  # one left: run in this process
    with pytest.raises(SystemExit) as e:
        cli.main(["eval", "--checkpoint", "x", "--task", TASK, "--workers", "1000"])
    assert e.value.code == 2 and "argument --workers: must be at most 64" in capsys.readouterr().err


def test_a_dead_worker_reruns_its_episodes_alone_then_records_a_crash(monkeypatch):
    """A pool whose worker dies fails every episode in flight: those are rerun one at a time in a pool of
    one, the rest in a fresh full pool; an episode that kills its worker each time is recorded as crashed
    after WORKER_RETRIES reruns alone, and every other episode's result arrives once."""
    flaky, deadly = 1, 3  # seed 1 kills its first worker only; seed 3 every one
    runs, pools = [], []

    class DyingPool:  # submit runs a job at once; a death fails the pool's later submits too, as a real one
        _processes: dict = {}

        def __init__(self, workers, cfg, resolution, threads):
            pools.append(workers)
            self.broken = False

        def submit(self, fn, job):
            seed = job[2]
            runs.append(seed)
            future = Future()
            if self.broken or seed == deadly or (seed == flaky and runs.count(flaky) == 1):
                self.broken = True
                future.set_exception(BrokenProcessPool("a worker died"))
            else:
                future.set_result(EpisodeResult(job[0], job[1], seed, True, 1, "", 0.1, 0, 0, 0))
            return future

        def shutdown(self, wait, cancel_futures):
            pass

    monkeypatch.setattr(rollout_pool, "_new_pool", DyingPool)
    cfg = EvalConfig("ckpt", [TASK], "out", episodes=6, workers=2)
    got = list(rollout_pool.pooled_episodes(cfg, 32, 1, [(TASK, i, i) for i in range(6)]))
    assert sorted(r.seed for r in got) == list(range(6))  # each once
    crashed = [r for r in got if r.crashed]
    assert [r.seed for r in crashed] == [deadly] and crashed[0].failure == rollout_pool.WORKER_DIED
    assert all(r.success for r in got if not r.crashed)
    assert runs.count(deadly) == 1 + WORKER_RETRIES and runs.count(flaky) == 2
    assert pools[:2] == [2, 1] and pools[-1] == 2 and pools.count(1) == 1 + WORKER_RETRIES


def test_an_error_in_a_workers_start_reaches_the_parent_as_itself(tmp_path):
    """Workers that cannot load the agent (here: no checkpoint, past the parent's checks) raise that error in
    the parent, a UserError of one line, not a broken pool retried until every episode counts as crashed."""
    cfg = EvalConfig(str(tmp_path / "none"), [TASK], str(tmp_path / "ev"), episodes=2, max_steps=1, workers=2)
    with pytest.raises(UserError, match="no checkpoint at"):
        list(rollout_pool.pooled_episodes(cfg, 32, 1, [(TASK, 0, 1000), (TASK, 1, 1001)]))


def test_a_killed_eval_worker_loses_no_episode(quickstart, kill_pool_worker, tmp_path):
    """SIGKILL one of two evaluation workers mid-run: `mgpp eval` ends normally with every episode
    measured, none crashed (the killed worker's episode rerun)."""
    out = tmp_path / "ev"
    cmd = [*MGPP, "eval", "--checkpoint", str(quickstart / "train"), "--task", TASK, "--episodes", "4",
           "--max-steps", "2", "--workers", "2", "--no-progress", "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    killed = kill_pool_worker(proc, 8.0)  # past loading the agent, into the first episodes
    _, err = proc.communicate(timeout=600)
    assert killed is not None, "no pool worker to kill appeared"
    assert proc.returncode == 0, err.decode()[-2000:]
    info = json.loads((out / "eval_info.json").read_text())
    assert info["aggregated"]["n_episodes"] == 4 and info["aggregated"]["crashed"] == 0
    lines = (out / "episodes.jsonl").read_text().splitlines()
    assert sorted(json.loads(x)["seed"] for x in lines) == sorted(set(json.loads(x)["seed"] for x in lines))
