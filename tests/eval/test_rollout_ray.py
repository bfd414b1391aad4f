"""`mgpp eval --ray ADDRESS` on a local Ray cluster: the eval_info.json, episode log, videos and traces of a
local evaluation of the same seeds, also when a worker is killed mid-episode (rerun, nothing lost or
logged twice); the checkpoint and the files travel through Ray, not through the workers' disks."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mgpp.errors import UserError
from mgpp.eval.rollout import EvalConfig, evaluate
from mgpp.eval.rollout_ray import ray_device

MGPP = [sys.executable, "-m", "mgpp.cli"]
TASK, EPISODES, STEPS = "bimanual_lift_tray", 2, 2
TIMINGS = ("seconds", "inference_s", "simulation_s", "rendering_s")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, tiny_config) -> Path:
    """An untrained tiny peract2 agent saved as a run at 32 px (evaluation only needs it to act)."""
    from mgpp.models.modeling_mgpp import MGPPAgent
    from mgpp.train.checkpoint import save_checkpoint

    cfg = tiny_config("peract2")
    run = tmp_path_factory.mktemp("ckpt") / "run"
    full = {
        "agent": cfg.to_dict(),
        "train": {"seed": 0},
        "dataset": {"resolution": 32, "tasks": {TASK: {"seeds": [0, 1]}}},
    }
    save_checkpoint(run, 3, MGPPAgent(cfg), None, full)
    return run


def _episodes(info: dict, out: Path) -> list[dict]:
    """Per-episode results without timings, file paths relative to the eval folder."""
    rows = []
    for e in info["per_episode"]:
        e = {k: v for k, v in e.items() if k not in TIMINGS}
        for field in ("video", "trace"):
            e[field] = Path(e[field]).relative_to(out).as_posix()
        rows.append(e)
    return rows


def test_a_ray_evaluation_equals_the_local_one_also_when_a_worker_is_killed_mid_episode(
    ray_cluster, ray_workers, checkpoint, tmp_path
):
    local = tmp_path / "local"
    want = evaluate(EvalConfig(str(checkpoint), [TASK], str(local), EPISODES, max_steps=STEPS, video=True,
                               trace=True), progress=False)  # fmt: skip

    out = tmp_path / "ray"
    cmd = [*MGPP, "eval", "--checkpoint", str(checkpoint), "--task", TASK, "--episodes", str(EPISODES), "--max-steps",
           str(STEPS), "--video", "--trace", "--no-progress", "--out", str(out), "--ray", ray_cluster]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed, deadline = None, time.time() + 300
    while killed is None and proc.poll() is None and time.time() < deadline:
        workers = ray_workers(b"ray::eval episode", simulating=True)  # policy loaded, its episode's env made
        if workers:
            os.kill(workers[0], signal.SIGKILL)
            killed = workers[0]
        time.sleep(0.05)
    stdout, stderr = proc.communicate(timeout=600)
    assert killed is not None, "no episode task to kill appeared"
    assert proc.returncode == 0, stderr[-3000:]
    assert "ray: 1 node(s), 2 CPUs: 2 episode(s) at a time" in stderr

    got = json.loads((out / "eval_info.json").read_text())
    assert _episodes(got, out) == _episodes(want, local)  # success, steps, failure reason, per seed
    for key in ("pc_success", "successes", "n_episodes", "crashed"):
        assert got["aggregated"][key] == want["aggregated"][key]
    assert got["checkpoint"] == want["checkpoint"] and got["decoding"] == want["decoding"]
    assert got["eval_config"]["ray"] == ray_cluster and want["eval_config"]["ray"] is None
    logged = [json.loads(line)["seed"] for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert sorted(logged) == [1000, 1001]  # each episode once: the killed one's first try left nothing
    for e in want[
        "per_episode"
    ]:  # the files the workers made, written here: as the local ones, byte for byte
        for field in ("video", "trace"):
            name = Path(e[field]).relative_to(local)
            assert (out / name).read_bytes() == (local / name).read_bytes(), name
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in local.iterdir())


def test_cuda_on_a_cluster_without_gpus_is_refused_and_auto_runs_on_its_cpus(ray_cluster, tmp_path):
    out = tmp_path / "ev"
    for device, says in (("cuda", "--device cuda: the Ray cluster has no GPU"),
                         ("cuda:1", "--device cuda:1 with --ray: Ray picks each task's GPU")):  # fmt: skip
        with pytest.raises(UserError, match=says):  # before the checkpoint is read: it need not exist
            evaluate(EvalConfig("nowhere", [TASK], str(out), device=device, ray=ray_cluster), progress=False)
    assert not out.exists()
    assert ray_device(EvalConfig("nowhere", [TASK], str(out), device="auto", ray=ray_cluster)) == "cpu"
