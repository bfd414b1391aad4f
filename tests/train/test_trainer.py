"""The training loop end to end: `mgpp train` runs, resumes exactly after kill -9, stops on NaN, runs 2 ranks."""

from __future__ import annotations

import json
import math
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from mgpp.errors import UserError
from mgpp.train.checkpoint import list_checkpoints, load_checkpoint, resolve_checkpoint, training_record
from mgpp.train.trainer import TrainConfig, Trainer, TrainingError

MGPP = [sys.executable, "-m", "mgpp.cli"]


@pytest.fixture(scope="module")
def config_file(tmp_path_factory, tiny_config) -> Path:
    path = tmp_path_factory.mktemp("cfg") / "tiny.json"
    path.write_text(json.dumps(tiny_config("mgpp").to_dict()))
    return path


def _train_args(config: Path, data: Path, out: Path, steps: int, *extra: str) -> list[str]:
    return [
        "train", "--config", str(config), "--data", str(data), "--out", str(out), "--steps", str(steps),
        "--save-every", "3", "--log-every", "1", "--image-every", "0", "--no-progress", *extra,
    ]  # fmt: skip


def _metrics(run: Path) -> dict[int, dict]:
    return {d["step"]: d for d in map(json.loads, (run / "metrics.jsonl").read_text().splitlines())}


def test_resume_after_kill_equals_an_uninterrupted_run(tmp_path, config_file, tiny_dataset):
    steps = 8
    whole = tmp_path / "whole"
    args = _train_args(config_file, tiny_dataset, whole, steps, "--workers", "1")
    subprocess.run([*MGPP, *args], check=True, capture_output=True, timeout=300)

    cut = tmp_path / "cut"
    # a longer target so the process is surely still running when killed (steps are pure functions of
    # the step index, so the stream is the same); kill -9 once a step after the first checkpoint is done
    proc = subprocess.Popen([*MGPP, *_train_args(config_file, tiny_dataset, cut, 60, "--workers", "1")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.time() + 240
    while time.time() < deadline:
        if (cut / "metrics.jsonl").exists() and any(s >= 4 for s in _metrics(cut)):
            break
        if proc.poll() is not None:
            pytest.fail("training exited before it could be killed")
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_at = max(s for s, _ in list_checkpoints(cut))
    assert 3 <= killed_at < steps
    resumed = subprocess.run(
        [*MGPP, *_train_args(config_file, tiny_dataset, cut, steps, "--workers", "1"), "--resume"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    a, b = _metrics(whole), _metrics(cut)
    assert sorted(a) == sorted(b) == list(range(steps))
    for s in range(steps):
        for key in ("loss", "loss_bc", "loss_recon", "loss_task"):
            assert abs(a[s][key] - b[s][key]) <= 1e-6 * max(1.0, abs(a[s][key])), (
                s,
                key,
                a[s][key],
                b[s][key],
            )
    assert "loss_pred" in b[steps - 1]  # the resumed part crossed the L_Pred / L_Task warm-ups
    assert all(
        0.0 <= b[s]["aug_fallback"] <= 1.0 for s in b
    )  # augmented by default: the fall-backs are counted
    assert (cut / "checkpoints" / "last").resolve().name == f"{steps:06d}"
    # each checkpoint keeps the commands that trained it (the first and the resume) and the seconds so far
    first = training_record(cut / "checkpoints" / f"{killed_at:06d}")
    last = training_record(cut / "checkpoints" / "last")
    started = shlex.join(["mgpp", *_train_args(config_file, tiny_dataset, cut, 60, "--workers", "1")])
    assert first["commands"] == [started] and last["commands"] == [
        started,
        shlex.join(["mgpp", *resumed.args[3:]]),
    ]
    assert 0 < first["train_seconds"] < last["train_seconds"]
    assert training_record(whole / "checkpoints" / "last")["commands"] == [shlex.join(["mgpp", *args])]


def test_nan_loss_stops_with_a_message_and_keeps_the_last_good_checkpoint(
    tmp_path, tiny_config, tiny_dataset, monkeypatch
):
    from mgpp.models.modeling_mgpp import MGPPAgent

    real = MGPPAgent.forward

    def poisoned(self, batch, step=0):
        loss, info = real(self, batch, step)
        return (loss * float("nan"), {**info, "loss_recon": float("nan")}) if step == 3 else (loss, info)

    monkeypatch.setattr(MGPPAgent, "forward", poisoned)
    run = tmp_path / "run"
    tc = TrainConfig(data=[str(tiny_dataset)], out=str(run), steps=6, save_every=2, num_workers=0,
                     image_every=0, progress=False)  # fmt: skip
    with pytest.raises(
        TrainingError, match=r"step 3: loss is nan .*loss_recon.*last good checkpoint: .*000002"
    ):
        Trainer(tiny_config("mgpp"), tc).fit()
    assert [s for s, _ in list_checkpoints(run)] == [2]
    state = load_checkpoint(resolve_checkpoint(run), MGPPAgent(tiny_config("mgpp")), restore_rng=False)
    assert state["step"] == 2


def test_nan_gradient_stops_before_the_update(tmp_path, tiny_config, tiny_dataset, monkeypatch):
    from mgpp.models.modeling_mgpp import MGPPAgent

    real = MGPPAgent.forward

    def poisoned(self, batch, step=0):  # a finite loss whose gradient is NaN at step 3
        loss, info = real(self, batch, step)
        if step == 3:
            loss.register_hook(lambda g: g * float("nan"))
        return loss, info

    monkeypatch.setattr(MGPPAgent, "forward", poisoned)
    run = tmp_path / "run"
    tc = TrainConfig(data=[str(tiny_dataset)], out=str(run), steps=6, save_every=2, num_workers=0,
                     image_every=0, progress=False, log_every=1)  # fmt: skip
    trainer = Trainer(tiny_config("mgpp"), tc)
    before: dict[str, torch.Tensor] = {}

    def keep_weights(optimizer, args, kwargs):  # the weights each update left
        before.update({k: v.detach().clone() for k, v in trainer.agent.state_dict().items()})

    real_setup = Trainer._setup

    def setup(self, dist):
        real_setup(self, dist)
        self.optimizer.register_step_post_hook(keep_weights)

    monkeypatch.setattr(Trainer, "_setup", setup)
    with pytest.raises(TrainingError, match=r"step 3: gradient norm is nan .*last good checkpoint: .*000002"):
        trainer.fit()
    assert [s for s, _ in list_checkpoints(run)] == [2]
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert rows and all(math.isfinite(r["grad_norm"]) and r["grad_norm"] > 0 for r in rows)
    # stopped before the update: the weights are those step 2's update left, every one finite
    after = trainer.agent.state_dict()
    assert before and after.keys() == before.keys()
    for k, v in after.items():
        assert torch.isfinite(v).all() and torch.equal(v, before[k]), k


def test_existing_run_needs_resume_and_cli_reports_training_errors(
    tmp_path, config_file, tiny_dataset, capsys
):
    run = tmp_path / "run"
    ok = subprocess.run([*MGPP, *_train_args(config_file, tiny_dataset, run, 2, "--workers", "0")],
                        capture_output=True, text=True, timeout=300)  # fmt: skip
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert "checkpoint:" in ok.stdout and (run / "tensorboard").is_dir()
    again = subprocess.run([*MGPP, *_train_args(config_file, tiny_dataset, run, 2, "--workers", "0")],
                           capture_output=True, text=True, timeout=300)  # fmt: skip
    # the user's mistakes, not training that stopped: one line, exit 2 (as every UserError)
    assert again.returncode == 2
    assert again.stderr == (
        f"mgpp train: error: {run} already holds checkpoints; pass --resume to continue it or choose another --out\n"
    )
    from mgpp import cli

    assert cli.main(_train_args(config_file, tiny_dataset, tmp_path / "none", 2, "--resume")) == 2
    assert (
        capsys.readouterr().err
        == f"mgpp train: error: --resume: no checkpoint under {tmp_path / 'none' / 'checkpoints'}\n"
    )
    assert not (tmp_path / "none").exists()  # the refused run leaves no folder behind
    # a new run from its weights with arm conditioning added: that module starts from its init, the rest loads
    grown = json.loads(config_file.read_text())
    grown["policy"]["arm_conditioning"] = True
    grown_file = tmp_path / "grown.json"
    grown_file.write_text(json.dumps(grown))
    init = subprocess.run([*MGPP, *_train_args(grown_file, tiny_dataset, tmp_path / "grown", 1, "--workers", "0",
                                                "--init-from", str(run))],
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert init.returncode == 0, init.stderr[-2000:]
    assert (
        f"initialized from {run}; 4 tensors started from their init: policy.condition.0.weight" in init.stdout
    )
    saved = json.loads((tmp_path / "grown" / "config.json").read_text())
    assert (
        saved["train"]["init_from"] == str(run.resolve())
        and saved["agent"]["policy"]["arm_conditioning"] is True
    )
    # resuming it continues from its own checkpoint and does not load the initial weights again
    more = subprocess.run([*MGPP, *_train_args(grown_file, tiny_dataset, tmp_path / "grown", 2, "--workers", "0",
                                                "--resume")],
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert more.returncode == 0, more.stderr[-2000:]
    assert "initialized from" not in more.stdout and "trained 1 steps" in more.stdout


def test_resume_refuses_flags_that_differ_from_the_run_and_names_each(tmp_path, config_file, tiny_dataset):
    run = tmp_path / "run"
    base = _train_args(config_file, tiny_dataset, run, 2, "--workers", "0")
    subprocess.run([*MGPP, *base], check=True, capture_output=True, timeout=300)
    changed = ["--lr", "0.5", "--batch-size", "2", "--no-augment", "--seed", "0", "--method", "peract2"]
    res = subprocess.run([*MGPP, *_train_args(config_file, tiny_dataset, run, 3, "--workers", "0", "--resume",
                                              *changed)], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert res.returncode == 2, res.stderr[-2000:]
    (line,) = res.stderr.strip().splitlines()
    for part in ("--lr 0.5 (run: 0.001)", "--batch-size 2 (run: 1)", "--no-augment (run: augment=True)",
                 "another --out"):  # fmt: skip
        assert part in line, line
    assert "--seed" not in line  # given, but equal to the run's: fine
    # --method is checked when it comes without --config (here --config names the run's own network)
    bare = [
        "train",
        "--data",
        str(tiny_dataset),
        "--out",
        str(run),
        "--steps",
        "3",
        "--resume",
        "--workers",
        "0",
    ]
    res = subprocess.run([*MGPP, *bare, "--method", "peract2"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and "--method peract2 (run: mgpp)" in res.stderr, res.stderr[-2000:]
    assert [s for s, _ in list_checkpoints(run)] == [2]  # nothing was trained by the refused runs
    # how long, where and what is logged may change, and the change is applied (the run saved every 3)
    bare[bare.index("--steps") + 1] = "5"
    ok = subprocess.run([*MGPP, *bare, "--log-every", "1", "--save-every", "1", "--no-progress"],
                        capture_output=True, text=True, timeout=300)  # fmt: skip
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert [s for s, _ in list_checkpoints(run)] == [3, 4, 5]  # (the 3 newest are kept)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _torchrun(*launch: str) -> list[str]:
    return [sys.executable, "-m", "torch.distributed.run", *launch, "-m", "mgpp.cli"]


@pytest.fixture(scope="module")
def ddp_run(tmp_path_factory, config_file, tiny_dataset) -> tuple[Path, subprocess.CompletedProcess]:
    """3 steps of `mgpp train` on one node with two gloo processes (a torchrun launch)."""
    run = tmp_path_factory.mktemp("ddp") / "run"
    cmd = [*_torchrun("--nproc_per_node", "2", "--master_port", str(_free_port())),
           *_train_args(config_file, tiny_dataset, run, 3, "--workers", "0", "--device", "cpu")]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return run, subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)


def test_two_process_gloo_torchrun(ddp_run):
    run, res = ddp_run
    assert res.returncode == 0, res.stderr[-3000:]
    assert [s for s, _ in list_checkpoints(run)] == [3]
    lines = (run / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(ln)["step"] for ln in lines] == [0, 1, 2]  # rank 0 alone writes
    assert res.stdout.count("checkpoint:") == 1
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["world_size"] == 2


def test_two_nodes_on_loopback_train_the_weights_of_one_node_with_two_processes(
    tmp_path, config_file, tiny_dataset, ddp_run
):
    """docs/cluster.md's multi-node recipe: one torchrun per node (--nnodes 2, its --node_rank, node 0's
    address as --master_addr), here both nodes on this machine, rendezvous on loopback. The same 3 steps as
    one node with two processes, bit for bit; node 0's rank 0 alone writes."""
    from safetensors.torch import load_file

    one, _ = ddp_run
    run, port = tmp_path / "nodes", str(_free_port())
    args = _train_args(config_file, tiny_dataset, run, 3, "--workers", "0", "--device", "cpu")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    nodes = [
        subprocess.Popen(
            [
                *_torchrun(
                    "--nnodes",
                    "2",
                    "--node_rank",
                    str(n),
                    "--nproc_per_node",
                    "1",
                    "--master_addr",
                    "127.0.0.1",
                    "--master_port",
                    port,
                ),
                *args,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )  # fmt: skip
        for n in (0, 1)
    ]
    done = [node.communicate(timeout=600) for node in nodes]
    for node, (_, err) in zip(nodes, done, strict=True):
        assert node.returncode == 0, err[-3000:]
    assert [out.count("checkpoint:") for out, _ in done] == [1, 0]
    assert json.loads((run / "config.json").read_text())["world_size"] == 2
    assert [s for s, _ in list_checkpoints(run)] == [3]
    a = load_file(resolve_checkpoint(one) / "model.safetensors")
    b = load_file(resolve_checkpoint(run) / "model.safetensors")
    assert sorted(a) == sorted(b)
    assert all(torch.equal(a[k], b[k]) for k in a), [k for k in a if not torch.equal(a[k], b[k])][:5]
    assert [m["loss"] for m in _metrics(run).values()] == [m["loss"] for m in _metrics(one).values()]


def test_learning_rate_schedule_warms_up_then_decays_to_its_floor():
    from mgpp.train.trainer import lr_at

    tc = TrainConfig(steps=1000, lr=1e-3, warmup_steps=100, schedule="cosine", min_lr_ratio=0.05)
    lrs = [lr_at(s, tc) for s in range(1000)]
    assert lrs[0] == pytest.approx(1e-5) and lrs[99] == pytest.approx(1e-3)
    assert all(a <= b for a, b in zip(lrs[:100], lrs[1:100], strict=False))  # warm-up rises
    assert all(a >= b for a, b in zip(lrs[100:], lrs[101:], strict=False))  # then only falls
    assert lrs[-1] == pytest.approx(5e-5, rel=0.01)
    const = TrainConfig(steps=1000, lr=1e-3, warmup_steps=0, schedule="constant")
    assert {lr_at(s, const) for s in (0, 500, 999)} == {1e-3}


def test_unknown_optimizer_or_schedule_is_refused(tiny_config):
    from mgpp.models.modeling_mgpp import MGPPAgent
    from mgpp.train.trainer import make_optimizer

    agent = MGPPAgent(tiny_config("peract2"))
    assert isinstance(make_optimizer(agent, TrainConfig()), torch.optim.AdamW)
    with pytest.raises(TrainingError, match="unknown optimizer 'sgd'"):
        make_optimizer(agent, TrainConfig(optimizer="sgd"))
    with pytest.raises(TrainingError, match="unknown schedule 'step'"):
        make_optimizer(agent, TrainConfig(schedule="step"))


def test_bad_arguments_are_refused_before_the_model_is_built(
    tmp_path, tiny_config, tiny_dataset, monkeypatch
):
    import mgpp.train.trainer as trainer

    def no_model(cfg):
        raise AssertionError("the model was built for refused arguments")

    monkeypatch.setattr(trainer, "MGPPAgent", no_model)
    link = tmp_path / "link"
    link.symlink_to(tiny_dataset)
    for bad, message in (
        ({"num_workers": -1}, "--workers must be between 0 .* got -1"),
        ({"num_workers": 1000}, "--workers must be between 0 .* and 64, got 1000"),
        ({"save_every": 0}, "--save-every must be >= 1, got 0"),
        ({"log_every": 0}, "--log-every must be >= 1, got 0"),
        ({"precision": "fp16"}, "--precision must be one of fp32, bf16, got 'fp16'"),
        ({"data": [str(tiny_dataset), str(link)]}, f"--data: {tiny_dataset} and {link} are one folder"),
        ({"val_data": [str(link), str(link)]}, f"--val-data: {link} is given twice"),
    ):
        tc = TrainConfig(**{"data": [str(tiny_dataset)], "out": str(tmp_path / "r"), "steps": 2, **bad})
        with pytest.raises(UserError, match=message):
            Trainer(tiny_config("mgpp"), tc).fit()
        assert not (tmp_path / "r").exists()
    for steps in (0, -5):
        with pytest.raises(ValueError, match="--steps must be >= 1"):
            Trainer(
                tiny_config("mgpp"),
                TrainConfig(data=[str(tiny_dataset)], out=str(tmp_path / "r"), steps=steps),
            )
    for bad in ({"aug_yaw": -1.0}, {"aug_shift": -0.5}):
        with pytest.raises(ValueError, match="--aug-yaw and --aug-shift must be >= 0"):
            Trainer(
                tiny_config("mgpp"), TrainConfig(data=[str(tiny_dataset)], out=str(tmp_path / "r"), **bad)
            )
    file = tmp_path / "afile"
    file.write_text("x")
    with pytest.raises(ValueError, match="is a file, not a run folder"):
        Trainer(tiny_config("mgpp"), TrainConfig(data=[str(tiny_dataset)], out=str(file), steps=2))
    res = subprocess.run([*MGPP, "train", "--data", str(tiny_dataset), "--out", str(tmp_path / "r"), "--steps", "0"],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert res.returncode == 2 and "--steps: must be >= 1, got 0" in res.stderr
    for weights, message in (
        ("bimanual_push_box", "expected TASK=W with W > 0"),
        ("bimanual_nope=0.5", "--task-weights: task weight for 'bimanual_nope': no sample of that task"),
    ):
        res = subprocess.run([*MGPP, "train", "--data", str(tiny_dataset), "--out", str(tmp_path / "r"),
                              "--steps", "1", "--workers", "0", "--task-weights", weights],
                             capture_output=True, text=True, timeout=300)  # fmt: skip
        assert res.returncode == 2 and message in res.stderr, res.stderr[-2000:]
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr  # the trainer's refusal: one line


def _copy_dataset(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_resume_refuses_other_data_and_saves_absolute_paths(tmp_path, config_file, tiny_dataset):
    data = _copy_dataset(tiny_dataset, tmp_path / "data")
    run = tmp_path / "run"
    args = _train_args(config_file, Path("data"), Path("run"), 2, "--workers", "0")
    subprocess.run([*MGPP, *args], cwd=tmp_path, check=True, capture_output=True, timeout=300)
    saved = json.loads((resolve_checkpoint(run) / "config.json").read_text())
    assert saved["train"]["data"] == [str(data.resolve())]
    other = _copy_dataset(tiny_dataset, tmp_path / "other")
    longer = _train_args(config_file, other, run, 4, "--workers", "0", "--resume")
    refused = subprocess.run([*MGPP, *longer], capture_output=True, text=True, timeout=300)
    assert (
        refused.returncode == 2
        and "was trained on" in refused.stderr
        and "--allow-new-data" in refused.stderr
    )
    assert len(refused.stderr.strip().splitlines()) == 1
    # from another directory, with the same folder named absolutely: resumes
    same = _train_args(config_file, data.resolve(), run.resolve(), 4, "--workers", "0", "--resume")
    subprocess.run([*MGPP, *same], cwd=tmp_path / "other", check=True, capture_output=True, timeout=300)
    allowed = subprocess.run([*MGPP, *_train_args(config_file, other, run, 6, "--workers", "0", "--resume",
                                                  "--allow-new-data")], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert allowed.returncode == 0, allowed.stderr[-2000:]
    config = resolve_checkpoint(run) / "config.json"
    saved = json.loads(config.read_text())
    assert saved["train"]["data"] == [str(other.resolve())]
    for section, key in (("agent", "no_such_knob"), ("train", "no_such_flag")):  # a hand-edited config
        edited = json.loads(json.dumps(saved))
        edited[section][key] = 1
        config.write_text(json.dumps(edited))
        bad = subprocess.run([*MGPP, *_train_args(config_file, other, run, 8, "--workers", "0", "--resume")],
                             capture_output=True, text=True, timeout=300)  # fmt: skip
        assert bad.returncode == 2 and str(config.resolve()) in bad.stderr and key in bad.stderr, bad.stderr
        assert len(bad.stderr.strip().splitlines()) == 1


def test_bad_episode_stops_training_with_one_line_before_any_checkpoint(tmp_path, config_file, tiny_dataset):
    import h5py

    data = _copy_dataset(tiny_dataset, tmp_path / "data")
    episode = data / "episodes" / "episode_000001.h5"
    with h5py.File(episode, "r+") as h5:  # pre-flight: a dataset the samples need is gone
        del h5["frames/front/depth"]
    res = subprocess.run([*MGPP, *_train_args(config_file, data, tmp_path / "r1", 2)],
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    assert res.returncode == 2, res.stderr[-2000:]
    assert res.stderr.strip() == f"mgpp train: error: {episode.resolve()}: missing dataset frames/front/depth"
    assert not (tmp_path / "r1" / "checkpoints").exists()
    # a corrupt image chunk is only found when read, in a DataLoader worker: still one line, exit 2
    _copy_dataset(tiny_dataset, tmp_path / "data2")
    for ep in (tmp_path / "data2" / "episodes").glob("*.h5"):
        with h5py.File(ep) as h5:
            chunks = [
                h5[f"frames/{c}/rgb"].id.get_chunk_info(i)
                for c in h5["frames"]
                for i in range(h5[f"frames/{c}/rgb"].id.get_num_chunks())
            ]
        with open(ep, "r+b") as f:
            for info in chunks:
                f.seek(info.byte_offset + 2)
                f.write(b"\xff" * (info.size - 2))
    res = subprocess.run([*MGPP, *_train_args(config_file, tmp_path / "data2", tmp_path / "r2", 2, "--workers", "2")],
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    assert res.returncode == 2, res.stderr[-3000:]
    # torch's own two-line warning where the host has fewer CPUs than the two workers (a 1-core machine)
    lines = [
        ln
        for ln in res.stderr.strip().splitlines()
        if "suggested max number of worker" not in ln and "check_worker_number_rationality" not in ln
    ]
    assert (
        len(lines) == 1 and lines[0].startswith("mgpp train: error: ") and ".h5: read failed" in lines[0]
    ), lines
    assert not (tmp_path / "r2" / "checkpoints").exists()


def test_skip_actuating_reaches_the_sample_index(tmp_path, tiny_config, tiny_dataset, monkeypatch):
    # the flag's path from TrainConfig to build_samples: with it, the run indexes fewer samples
    import mgpp.train.trainer as trainer_mod
    from mgpp.data.samples import build_samples

    seen: dict[bool, int] = {}

    def recording(dirs, cams, merge_m, skip_actuating, retarget_grid, keyframe_starts):
        assert retarget_grid is None and not keyframe_starts  # off unless asked
        seen[skip_actuating] = len(build_samples(dirs, cams, merge_m, skip_actuating))
        raise TrainingError("stop after indexing")

    monkeypatch.setattr(trainer_mod, "build_samples", recording)
    for skip in (False, True):
        tc = TrainConfig(
            data=[str(tiny_dataset)], out=str(tmp_path / f"r{skip}"), steps=1, skip_actuating=skip
        )
        with pytest.raises(TrainingError, match="stop after indexing"):
            Trainer(tiny_config("mgpp"), tc).fit()
    assert set(seen) == {False, True} and 0 < seen[True] < seen[False], seen


def test_the_augmentation_flags_reach_the_draws(tmp_path, tiny_config, tiny_dataset, monkeypatch):
    """--aug-yaw, --aug-shift and --no-augment, through the trainer's own dataset: its draws stay inside
    the asked ranges and fill them (zero ranges and --no-augment: the identity)."""
    import numpy as np

    import mgpp.train.trainer as trainer_mod
    from mgpp.data.augment import TRANS_FRAC

    real, built = trainer_mod.SampleDataset, []

    def recording(*args, **kwargs):
        built.append(real(*args, **kwargs))
        raise TrainingError("stop after the dataset")

    monkeypatch.setattr(trainer_mod, "SampleDataset", recording)
    cfg = tiny_config("mgpp")
    lo, hi = np.array(cfg.inputs.bounds[:3]), np.array(cfg.inputs.bounds[3:])
    for flags, yaw, shift in (
        ({"aug_yaw": 10.0, "aug_shift": 0.5}, 10.0, 0.5),
        ({"aug_yaw": 0.0, "aug_shift": 0.0}, 0.0, 0.0),
        ({"augment": False, "aug_yaw": 10.0, "aug_shift": 0.5}, 0.0, 0.0),
    ):
        tc = TrainConfig(data=[str(tiny_dataset)], out=str(tmp_path / "r"), steps=1, **flags)
        with pytest.raises(TrainingError, match="stop after the dataset"):
            Trainer(cfg, tc).fit()
        ds = built[-1]
        yaws, moves = [], []
        for d in range(40):
            T = ds[(len(ds) // 2, d)]["augmentation"].astype(np.float64)
            yaws.append(abs(np.degrees(np.arctan2(T[1, 0], T[0, 0]))))
            moves.append(np.abs(T[:3, :3] @ ((lo + hi) / 2) + T[:3, 3] - (lo + hi) / 2))  # the centre's move
        limit = shift * np.array(TRANS_FRAC) * (hi - lo)
        assert max(yaws) <= yaw + 1e-6 and (np.array(moves) <= limit + 1e-6).all(), flags
        if yaw:
            assert max(yaws) >= yaw - 1e-6 and np.array(moves)[:, 0].max() > limit[0] / 2, flags


def test_retarget_settled_and_keyframe_starts_reach_the_sample_index(tmp_path, tiny_config, monkeypatch):
    import mgpp.train.trainer as trainer_mod

    seen = []

    def recording(dirs, cams, merge_m, skip_actuating, retarget_grid, keyframe_starts):
        seen.append((retarget_grid, keyframe_starts))
        raise TrainingError("stop after indexing")

    monkeypatch.setattr(trainer_mod, "build_samples", recording)
    cfg = tiny_config("mgpp")
    for flags in ({"retarget_settled": True}, {"keyframe_starts": True}):
        tc = TrainConfig(data=[str(tmp_path)], out=str(tmp_path / "r"), steps=1, **flags)
        with pytest.raises(TrainingError, match="stop after indexing"):
            Trainer(cfg, tc).fit()
    assert seen == [((cfg.inputs.bounds, cfg.inputs.voxel_size), False), (None, True)]


@pytest.mark.parametrize(
    "paths",  # column: the match reads the input grid's colours (act passes it)
    [
        {"language_match": "features", "language_match_dims": 4},
        {"language_match": "column", "language_match_dims": 4, "column_depth": 2},
    ],
    ids=["features", "column"],
)
def test_instruction_centre_is_the_mean_of_the_datas_instructions_and_is_saved(
    tmp_path, tiny_config, tiny_dataset, paths
):
    from dataclasses import replace

    from mgpp.models.language import LanguageEncoder
    from mgpp.models.language_match import mean_tokens
    from mgpp.models.modeling_mgpp import MGPPAgent
    from mgpp.train.trainer import training_instructions

    texts = training_instructions([str(tiny_dataset), str(tiny_dataset)])  # distinct, every variation
    listed = json.loads((tiny_dataset / "manifest.json").read_text())["instruction_variations"]
    assert texts == sorted(set(listed))
    cfg = tiny_config("peract2")
    cfg.policy = replace(cfg.policy, **paths)
    run = tmp_path / "run"
    tc = TrainConfig(data=[str(tiny_dataset)], out=str(run), steps=1, num_workers=0, image_every=0,
                     progress=False)  # fmt: skip
    Trainer(cfg, tc).fit()
    agent = MGPPAgent(cfg)
    assert agent.policy.lang_centre.abs().sum() == 0  # until the trainer sets it
    load_checkpoint(resolve_checkpoint(run), agent, restore_rng=False)
    tokens, mask, _ = LanguageEncoder.from_config(cfg.language, "cpu").encode(texts)
    expected = mean_tokens(tokens, mask).mean(0)
    assert expected.abs().sum() > 0
    torch.testing.assert_close(agent.policy.lang_centre, expected)


def test_seed_with_config_sets_the_init_seed_too(tmp_path, config_file, tiny_dataset):
    """`--seed` is the seed of data order, augmentation and init, with --config as without it."""
    run = tmp_path / "seeded"
    args = _train_args(config_file, tiny_dataset, run, 1, "--workers", "0", "--seed", "3")
    subprocess.run([*MGPP, *args], check=True, capture_output=True, timeout=300)
    saved = json.loads((run / "config.json").read_text())
    assert json.loads(config_file.read_text())["seed"] == 0
    assert saved["train"]["seed"] == 3 and saved["agent"]["seed"] == 3


def test_kept_memory_trains_the_same_loss_curve(tmp_path, config_file, tiny_dataset):
    """`mgpp.allocator` changes where tensors live, not what they hold: glibc's defaults and the kept heap
    log the same losses to the bit over the first steps."""
    runs = {}
    for default in ("1", "0"):
        out = tmp_path / f"malloc_default_{default}"
        env = {**os.environ, "MGPP_DEFAULT_MALLOC": default}
        res = subprocess.run([*MGPP, *_train_args(config_file, tiny_dataset, out, 5, "--workers", "0")],
                             capture_output=True, text=True, timeout=300, env=env)  # fmt: skip
        assert res.returncode == 0, res.stderr[-2000:]
        runs[default] = _metrics(out)
    keys = ("loss", "loss_bc", "loss_recon", "loss_task")
    assert [[m[k] for k in keys if k in m] for m in runs["1"].values()] == [
        [m[k] for k in keys if k in m] for m in runs["0"].values()
    ]


def test_bf16_trains_the_fp32_curve_within_bf16_rounding_and_is_recorded(tmp_path, config_file, tiny_dataset):
    """`--precision bf16` autocasts the forward (the rasterizer stays fp32): the first step's losses are
    fp32's within bfloat16's rounding, every logged loss stays finite, and the run's config records it."""
    runs = {}
    for precision in ("fp32", "bf16"):
        out = tmp_path / precision
        res = subprocess.run([*MGPP, *_train_args(config_file, tiny_dataset, out, 3, "--workers", "0",
                                                  "--precision", precision)],
                             capture_output=True, text=True, timeout=300)  # fmt: skip
        assert res.returncode == 0, res.stderr[-2000:]
        runs[precision] = _metrics(out)
        assert json.loads((out / "config.json").read_text())["train"]["precision"] == precision
    first = {p: runs[p][min(runs[p])] for p in runs}
    for key in ("loss_bc", "loss_recon"):
        assert first["bf16"][key] == pytest.approx(first["fp32"][key], rel=0.05), key
        assert first["bf16"][key] != first["fp32"][key], f"{key}: bf16 changed nothing"
    assert all(math.isfinite(m["loss"]) for m in runs["bf16"].values())


def test_one_train_per_run_folder_a_second_exits_at_once_and_a_killed_one_never_blocks(
    tmp_path, config_file, tiny_dataset
):
    run, lock = tmp_path / "run", tmp_path / "run" / ".train.lock"
    first = subprocess.Popen([*MGPP, *_train_args(config_file, tiny_dataset, run, 500, "--workers", "0")],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.time() + 120
    while not (lock.is_file() and lock.read_text() == str(first.pid)):
        assert first.poll() is None and time.time() < deadline, "the first run never took the lock"
        time.sleep(0.05)
    t0 = time.time()
    second = subprocess.run([*MGPP, *_train_args(config_file, tiny_dataset, run, 500, "--workers", "0")],
                            capture_output=True, text=True, timeout=300)  # fmt: skip
    waited = time.time() - t0
    assert first.poll() is None, first.stderr.read()[-2000:]  # the holder was running all along
    assert second.returncode == 2 and waited < 30, second.stderr[-2000:]
    assert (
        second.stderr
        == f"mgpp train: error: {run} is being written by another mgpp train (pid {first.pid})\n"
    )
    while not ((run / "metrics.jsonl").is_file() and max(_metrics(run)) >= 4):  # past its first checkpoint
        assert first.poll() is None and time.time() < deadline + 120, first.stderr.read()[-2000:]
        time.sleep(0.05)
    os.kill(first.pid, signal.SIGKILL)
    first.wait()
    steps = [json.loads(ln)["step"] for ln in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(len(steps)))  # one run's log, no line of a second
    last = max(s for s, _ in list_checkpoints(run))
    # the kernel dropped the killed holder's lock: the next run takes it at once and goes on
    resumed = subprocess.run([*MGPP, *_train_args(config_file, tiny_dataset, run, last + 1, "--workers", "0"),
                              "--resume"], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert max(s for s, _ in list_checkpoints(run)) == last + 1
    assert lock.read_text() != str(first.pid)  # the resumed run wrote its own pid


def test_only_rank_0_of_a_launch_takes_the_run_folder_lock(tmp_path, tiny_config, tiny_dataset, monkeypatch):
    run = tmp_path / "run"
    tc = TrainConfig(data=[str(tiny_dataset)], out=str(run), steps=1, num_workers=0)
    monkeypatch.setenv("RANK", "1")
    other_rank = Trainer(tiny_config("mgpp"), tc)  # rank 1 writes nothing, so it does not lock
    assert not (run / ".train.lock").exists()
    monkeypatch.setenv("RANK", "0")
    main = Trainer(tiny_config("mgpp"), tc)
    assert (run / ".train.lock").read_text() == str(os.getpid())
    with pytest.raises(UserError, match="is being written by another mgpp train"):
        Trainer(tiny_config("mgpp"), tc)
    main._hold.close()
    del other_rank
    assert not run.exists()  # the lock's folder, with nothing written into it, is gone again


def _run_on(tmp_path, tiny_config, data: Path, steps: int) -> Path:
    run = tmp_path / "run"
    tc = TrainConfig(
        data=[str(data)], out=str(run), steps=steps, num_workers=0, image_every=0, progress=False
    )
    Trainer(tiny_config("mgpp"), tc).fit()
    return run


def test_resume_refuses_data_that_changed_and_a_config_of_the_wrong_types(
    tmp_path, tiny_config, tiny_dataset
):
    from mgpp.data.dataset import episode_path, load_manifest, write_manifest

    data = _copy_dataset(tiny_dataset, tmp_path / "data")  # copytree keeps the files' times
    manifest = load_manifest(data)
    write_manifest(data, {**manifest, "episodes": manifest["episodes"][:1]})
    run = _run_on(tmp_path, tiny_config, data, 1)  # trained on episode 0 alone

    def resume(**kw):
        tc = TrainConfig(data=[str(data)], out=str(run), steps=2, num_workers=0, progress=False)
        return Trainer(tiny_config("mgpp"), tc, resume=True, **kw)

    resume()._hold.close()  # the same data: resumes
    write_manifest(data, manifest)  # the dataset gained an episode
    with pytest.raises(UserError) as e:
        resume()
    said = str(e.value)
    assert "\n" not in said and said.startswith(f"--resume: the data {run} was trained on has changed: ")
    assert (
        f"{data.resolve()}: episodes/episode_000001.h5 (seed {manifest['episodes'][1]['seed']}) added" in said
    )
    assert said.endswith("add --allow-new-data to continue on the data as it is now")
    allowed = resume(allow_new_data=True)
    assert allowed.tc.data == [str(data.resolve())]
    allowed._hold.close()
    write_manifest(data, {**manifest, "episodes": manifest["episodes"][:1]})
    first = episode_path(data, 0)
    os.utime(first, (first.stat().st_atime, first.stat().st_mtime + 10))  # rewritten in place
    with pytest.raises(UserError, match="episodes/episode_000000.h5 was rewritten"):
        resume()
    # a hand-edited config: one line naming the file, the key, the value and the type expected
    config = resolve_checkpoint(run) / "config.json"
    saved = json.loads(config.read_text())
    for section, key, value, said in (
        ("train", "augment", "no", "train.augment = 'no': expected bool, got string"),
        ("train", "data", str(data), "train.data = '/"),
        (
            "agent",
            "classes",
            ["table"],
            "agent.classes = ['table']: expected an object of int values, got list",
        ),
    ):
        edited = json.loads(json.dumps(saved))
        edited[section][key] = value
        config.write_text(json.dumps(edited))
        with pytest.raises(UserError) as e:
            resume(allow_new_data=True)
        assert str(e.value).startswith(f"{config.resolve()}: ") and said in str(e.value), str(e.value)


def test_a_full_disk_is_one_line_and_keeps_no_partial_checkpoint(tmp_path, config_file, tiny_config, tiny_dataset,
                                                                  full_disk):  # fmt: skip
    """The run folder's disk holds the weights of a checkpoint but not its optimizer state (twice their
    size): one line naming the file, exit 2, the half-written checkpoint removed."""
    import re

    from mgpp.models.modeling_mgpp import MGPPAgent

    weights = sum(p.numel() * p.element_size() for p in MGPPAgent(tiny_config("mgpp")).parameters())
    disk = tmp_path / "disk"
    args = _train_args(config_file, tiny_dataset, disk / "run", 2, "--workers", "0", "--save-every", "1")
    rc, err, left = full_disk.run([*MGPP, *args], disk, int(1.5 * weights))
    where = re.escape(str(disk / "run" / "checkpoints"))
    assert rc == 2 and re.fullmatch(
        rf"mgpp train: error: {where}/\.tmp-1-\d+/training_state/optimizer\.pt: {full_disk.refusal}\n", err
    ), (full_disk.how, err[-3000:])
    assert "run/checkpoints" in left and not [p for p in left if "/checkpoints/" in p], left
