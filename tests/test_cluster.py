"""mgpp.cluster on a local Ray cluster: the result stream's order, a killed worker's reruns (bounded), a task's
own error, and the refusals (no Ray, an address nobody answers at, flags without --ray), each one line."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mgpp import cli
from mgpp.cluster import WORKER_RETRIES, WorkerLost, _check_reachable, import_ray, remote, stream
from mgpp.errors import UserError

MGPP = [sys.executable, "-m", "mgpp.cli"]


def _tries(folder: Path, job: int) -> int:
    return len(list(folder.glob(f"{job}.*")))


def test_results_come_in_job_order_and_a_killed_worker_is_rerun_a_bounded_number_of_times(
    ray_cluster, tmp_path
):
    ray = import_ray()

    def body(job: int, folder: str, nap: float) -> int:
        # each try leaves a file; job 1 dies on its first try, job 2 on every try, job 0 naps
        Path(folder).mkdir(exist_ok=True)
        Path(folder, f"{job}.{len(list(Path(folder).glob(f'{job}.*')))}").touch()
        if job == 1 and len(list(Path(folder).glob("1.*"))) == 1 or job == 2:
            os._exit(1)  # the worker process dies, as under a kill: Ray reruns the task
        if job == 0:
            time.sleep(nap)
        return job * 10

    task = remote(ray, body).options(num_cpus=1)
    jobs = [0, 1, 2, 3]
    got = list(stream(ray, lambda j: task.remote(j, str(tmp_path), 0.5), jobs, window=3, ordered=True))
    assert [j for j, _ in got] == jobs  # in job order, whatever order they finished in
    assert [v for j, v in got if j != 2] == [0, 10, 30]
    assert isinstance(got[2][1], WorkerLost)  # died on every try: handed back, not raised
    assert [_tries(tmp_path, j) for j in jobs] == [1, 2, 1 + WORKER_RETRIES, 1]

    u = tmp_path / "u"
    unordered = list(stream(ray, lambda j: task.remote(j, str(u), 5.0), [0, 3], 2, ordered=False))
    assert [j for j, _ in unordered] == [3, 0]  # as they finish: job 0 naps


def test_an_error_raised_in_a_task_is_raised_as_itself_and_not_rerun(ray_cluster, tmp_path):
    ray = import_ray()

    def body(folder: str) -> None:
        Path(folder, f"try{len(list(Path(folder).iterdir()))}").touch()
        raise UserError("bad input, seen on the worker")

    task = remote(ray, body).options(num_cpus=1)
    with pytest.raises(UserError, match="^bad input, seen on the worker$"):
        list(stream(ray, lambda _: task.remote(str(tmp_path)), [0], 1, ordered=True))
    assert len(list(tmp_path.iterdir())) == 1

    def without_mgpp() -> None:  # what a node without mgpp raises as it loads a task of mgpp's
        raise ModuleNotFoundError("No module named 'mgpp'", name="mgpp")

    task = remote(ray, without_mgpp).options(num_cpus=1)
    with pytest.raises(
        UserError, match="^--ray: a worker of the cluster cannot import mgpp; install the same"
    ):
        list(stream(ray, lambda _: task.remote(), [0], 1, ordered=True))


def test_no_ray_an_unreachable_address_and_ray_flags_without_ray_are_one_line(monkeypatch, tmp_path, capsys):
    with monkeypatch.context() as m:
        m.setitem(sys.modules, "ray", None)  # as if the extra were not installed
        with pytest.raises(
            UserError, match=r"needs Ray, an optional extra of mgpp: pip install -e '\.\[ray\]'"
        ):
            import_ray()
    for address, says in (
        ("nonsense", "expected HOST:PORT"),
        ("127.0.0.1:1", "no Ray cluster answers there"),
    ):
        with pytest.raises(UserError, match=says):
            _check_reachable(address)
    for name in ("auto", "local", "", "ray://head:10001"):  # Ray's own words and Ray Client: Ray checks them
        _check_reachable(name)

    # a command refused before the simulator starts: exit 2, one line, no folder left behind
    out = tmp_path / "ds"
    res = subprocess.run([*MGPP, "collect", "--task", "bimanual_lift_tray", "--episodes", "1", "--out", str(out),
                          "--ray", "127.0.0.1:1"], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert res.returncode == 2, res.stderr
    assert (
        res.stderr.strip()
        == "mgpp collect: error: --ray 127.0.0.1:1: no Ray cluster answers there (Connection refused)"
    )
    assert not out.exists()
    for argv in (["collect", "--task", "bimanual_lift_tray", "--episodes", "1", "--out", str(out), "--ray-cpus", "2"],
                 ["eval", "--checkpoint", str(tmp_path), "--task", "bimanual_lift_tray", "--out", str(out),
                  "--ray-gpus", "0.5"]):  # fmt: skip
        assert cli.main(argv) == 2
        flag = argv[-2]
        assert (
            capsys.readouterr().err.strip()
            == f"mgpp {argv[0]}: error: {argv[0]}: {flag} only applies with --ray"
        )
    assert not out.exists()
    with pytest.raises(SystemExit):
        cli.main(
            ["eval", "--checkpoint", "c", "--task", "bimanual_lift_tray", "--out", "o", "--ray-gpus", "1.5"]
        )
    assert "--ray-gpus: must be a share in (0, 1] or a whole number, got 1.5" in capsys.readouterr().err
