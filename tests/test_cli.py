"""User mistakes at the command line: each is one line on stderr and exit 2 (never a traceback)."""

from __future__ import annotations

import subprocess
import sys

import pytest

MGPP = [sys.executable, "-m", "mgpp.cli"]


def _run(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([*MGPP, *args], capture_output=True, text=True, timeout=300, cwd=cwd)


def _error_line(res: subprocess.CompletedProcess, command: str) -> str:
    assert res.returncode == 2, res.stderr[-2000:]
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in res.stderr and len(lines) == 1, res.stderr[-2000:]
    assert lines[0].startswith(f"mgpp {command}: error: "), lines[0]
    return lines[0]


@pytest.fixture
def a_file(tmp_path):
    path = tmp_path / "not_a_folder"
    path.write_text("x")
    return path


def test_out_naming_a_file(tmp_path, a_file):
    line = _error_line(
        _run("collect", "--task", "bimanual_push_box", "--episodes", "1", "--out", str(a_file)), "collect"
    )
    assert "is a file" in line
    line = _error_line(_run("eval", "--checkpoint", str(tmp_path / "none"), "--task", "bimanual_push_box",
                            "--out", str(a_file)), "eval")  # fmt: skip
    assert "is a file" in line


@pytest.mark.parametrize("payload", ["null", "[1, 2]", "{}"])
def test_malformed_manifest(tmp_path, payload):
    d = tmp_path / "ds"
    d.mkdir()
    (d / "manifest.json").write_text(payload)
    assert "manifest.json" in _error_line(_run("dataset", "inspect", str(d)), "dataset")
    line = _error_line(
        _run("train", "--data", str(d), "--out", str(tmp_path / "run"), "--steps", "1"), "train"
    )
    assert "manifest.json" in line and not (tmp_path / "run" / "checkpoints").exists()
    bad = _run("dataset", "validate", str(d))
    assert bad.returncode == 1 and "Traceback" not in bad.stderr and "manifest.json" in bad.stderr


@pytest.mark.parametrize("args", [("collect", "--task", "bimanual_push_box", "--episodes", "0"),
                                  ("collect", "--task", "bimanual_push_box", "--episodes", "-3"),
                                  ("train", "--data", "d", "--steps", "-5"),
                                  ("eval", "--checkpoint", "c", "--task", "bimanual_push_box", "--episodes", "0")])  # fmt: skip
def test_non_positive_counts(tmp_path, args):
    res = _run(*args, "--out", str(tmp_path / "o"))
    assert res.returncode == 2 and "must be >= 1" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("flag", ["--min-arm-separation", "--keep-arm-order"])
@pytest.mark.parametrize("value", ["-0.1", "nan", "inf", "ten"])
def test_decoding_distances_must_be_distances(tmp_path, value, flag):
    res = _run("eval", "--checkpoint", "c", "--task", "bimanual_push_box", flag, value,
               "--out", str(tmp_path / "o"))  # fmt: skip
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.splitlines()[-1].startswith(f"mgpp eval: error: argument {flag}: ")
    assert not (tmp_path / "o").exists()


def test_unknown_key_in_a_checkpoint_config_names_file_and_key(tmp_path, tiny_config):
    from mgpp.models.modeling_mgpp import MGPPAgent
    from mgpp.train.checkpoint import save_checkpoint

    cfg = tiny_config("peract2")
    agent = cfg.to_dict()
    agent["policy"]["no_such_knob"] = 1
    ckpt = save_checkpoint(tmp_path / "run", 2, MGPPAgent(cfg), None, {"agent": agent, "train": {}})
    line = _error_line(_run("eval", "--checkpoint", str(tmp_path / "run"), "--task", "bimanual_push_box", "--out",
                            str(tmp_path / "ev")), "eval")  # fmt: skip
    assert str(ckpt / "config.json") in line and "no_such_knob" in line


@pytest.mark.parametrize(
    "edit, said",
    [
        (
            ("policy", "local_features", "false"),
            "agent.policy.local_features = 'false': expected bool, got string",
        ),
        (
            ("inputs", "cameras", "front"),
            "agent.inputs.cameras = 'front': expected a list of str, got string",
        ),
        (("render", "views_per_step", 1.5), "agent.render.views_per_step = 1.5: expected int, got float"),
        ((None, "policy", None), "agent.policy = None: expected an object (PolicyConfig), got null"),
        ((None, None, None), "no 'agent' section"),
    ],
)
def test_a_checkpoint_config_of_the_wrong_types_or_nan_weights_is_one_line(
    tmp_path, tiny_config, capsys, edit, said
):
    """eval (and diagnose, render, --resume) check config.json's values against the config dataclasses,
    and the weights for NaN/inf, before building anything from them: one line naming file and key."""
    import torch

    from mgpp import cli
    from mgpp.models.modeling_mgpp import MGPPAgent
    from mgpp.train.checkpoint import save_checkpoint

    cfg = tiny_config("peract2")
    agent, (section, key, value) = cfg.to_dict(), edit
    if key is None:
        agent = None
    else:
        (agent[section] if section else agent)[key] = value
    full = {"train": {}} if agent is None else {"agent": agent, "train": {}}
    ckpt = save_checkpoint(tmp_path / "run", 2, MGPPAgent(cfg), None, full)
    args = [
        "eval",
        "--checkpoint",
        str(tmp_path / "run"),
        "--task",
        "bimanual_push_box",
        "--out",
        str(tmp_path / "ev"),
    ]
    assert cli.main(args) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith(f"mgpp eval: error: {ckpt / 'config.json'}: ") and said in line, line
    if edit == ("policy", "local_features", "false"):  # the right config, NaN weights: the tensor named
        agent["policy"]["local_features"] = False
        broken = MGPPAgent(cfg)
        with torch.no_grad():
            next(broken.parameters()).fill_(float("nan"))
        ckpt = save_checkpoint(tmp_path / "nan", 2, broken, None, {"agent": agent, "train": {}})
        assert cli.main([*args[:2], str(tmp_path / "nan"), *args[3:]]) == 2
        (line,) = capsys.readouterr().err.splitlines()
        name = next(iter(broken.state_dict()))
        assert f"{ckpt / 'model.safetensors'}: tensor {name} holds" in line
    assert not (tmp_path / "ev").exists()


def test_only_a_user_error_is_one_line_anything_else_keeps_its_traceback(monkeypatch, capsys):
    from mgpp import cli
    from mgpp.commands import data as data_commands  # where `mgpp tasks`' handler lives
    from mgpp.errors import UserError

    def mistake(args):
        raise UserError("data/x/manifest.json: no episode 7 (3 listed)")

    def bug(args):
        return [][1]  # an IndexError deep inside a command: ours to fix, not the user's

    def internal_value_error(args):
        raise ValueError("quat_multiply: a and b must be [..., 4]")  # a plain ValueError is a bug too

    monkeypatch.setattr(data_commands, "_cmd_tasks", mistake)
    assert cli.main(["tasks"]) == 2
    err = capsys.readouterr().err
    assert err == "mgpp tasks: error: data/x/manifest.json: no episode 7 (3 listed)\n"
    for broken, name in ((bug, "IndexError"), (internal_value_error, "ValueError")):
        monkeypatch.setattr(data_commands, "_cmd_tasks", broken)
        assert cli.main(["tasks"]) == 1
        err = capsys.readouterr().err
        assert "Traceback" in err and f"{name}:" in err
        assert err.strip().splitlines()[-1].startswith("mgpp tasks: internal error (a bug in mgpp")


@pytest.mark.skipif(
    __import__("torch").cuda.is_available(), reason="checks the refusal on a machine without CUDA"
)
def test_eval_and_render_on_a_device_that_is_absent(tmp_path):
    line = _error_line(_run("eval", "--checkpoint", str(tmp_path / "none"), "--task", "bimanual_push_box",
                            "--device", "cuda", "--out", str(tmp_path / "ev")), "eval")  # fmt: skip
    assert "'cuda' requested but CUDA is not available" in line
    line = _error_line(_run("render", "--checkpoint", str(tmp_path / "none"), "--data", str(tmp_path), "--device",
                            "cuda", "--out", str(tmp_path / "png")), "render")  # fmt: skip
    assert "'cuda' requested but CUDA is not available" in line


def test_a_reader_that_goes_away_is_not_an_internal_error():
    # `mgpp tasks | head -1`: the pipe closes before mgpp has imported the tasks and printed them
    proc = subprocess.Popen([*MGPP, "tasks"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc.stdout.close()  # before mgpp writes: its first write meets a closed pipe, every time
    err = proc.stderr.read()
    assert proc.wait(timeout=300) == 141, err[-2000:]  # what a shell shows for SIGPIPE; never "success"
    assert err == ""  # not a traceback, nor Python's "Exception ignored ... BrokenPipeError" at exit


@pytest.mark.parametrize(
    "args",
    [
        ("collect", "--task", "bimanual_push_box", "--episodes", "1"),
        ("train", "--data", "no/such/data", "--steps", "1"),
        ("eval", "--checkpoint", "no/such/run", "--task", "bimanual_push_box"),
    ],
)
@pytest.mark.parametrize("out", ["/proc/mgpp-test/out", "FILE/out"])
def test_an_out_folder_that_cannot_be_made_is_one_line(tmp_path, capsys, args, out):
    """Under /proc, or under a file: refused as the folder is made, before any work, in one line."""
    from mgpp import cli

    (tmp_path / "FILE").write_text("x")
    out = out.replace("FILE", str(tmp_path / "FILE"))
    assert cli.main([*args, "--out", out]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line == f"mgpp {args[0]}: error: cannot create folder {out} " + (
        "(No such file or directory)" if out.startswith("/proc") else "(Not a directory)"
    )


READ_ONLY = """import sys
from mgpp import cli
d = sys.argv[1]
codes = [cli.main([*args, "--out", d + "/out"]) for args in (
    ["collect", "--task", "bimanual_push_box", "--episodes", "1"],
    ["train", "--data", d, "--steps", "1"],
    ["eval", "--checkpoint", d, "--task", "bimanual_push_box"],
)]
sys.exit(0 if codes == [2, 2, 2] else 1)
"""


def test_an_out_folder_on_a_read_only_disk_is_one_line(tmp_path, full_disk):
    """collect, train and eval with --out on a read-only filesystem (or, as a user, in a folder without
    write permission): each one line naming the folder and the system's refusal, exit 2, nothing run."""
    disk = tmp_path / "ro"
    rc, err, refusal = full_disk.run_read_only([sys.executable, "-c", READ_ONLY, str(disk)], disk)
    assert rc == 0, err[-3000:]
    assert err.splitlines() == [
        f"mgpp {command}: error: cannot create folder {disk / 'out'} ({refusal})"
        for command in ("collect", "train", "eval")
    ], err[-3000:]


def test_user_mistakes_that_gave_tracebacks_are_one_line(tmp_path, capsys, monkeypatch):
    import errno

    from mgpp import cli
    from mgpp.commands import data as data_commands

    # a negative count of DataLoader workers: refused by the parser, before the model is built
    with pytest.raises(SystemExit) as e:
        cli.main(["train", "--data", "d", "--out", str(tmp_path / "r"), "--workers", "-1"])
    assert e.value.code == 2 and "argument --workers: must be >= 0, got -1" in capsys.readouterr().err
    # a MUJOCO_GL mujoco refuses: said before anything imports mujoco (a task name's check would)
    monkeypatch.setenv("MUJOCO_GL", "bogus")
    assert (
        cli.main(["collect", "--task", "bimanual_push_box", "--episodes", "1", "--out", str(tmp_path / "c")])
        == 2
    )
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("mgpp: error: environment variable MUJOCO_GL='bogus' is not a rendering backend")
    monkeypatch.delenv("MUJOCO_GL")

    # a full disk, a read-only mount, no permission: the system's refusal, on the file named, not a bug
    def full(args):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "run" / "metrics.jsonl"))

    monkeypatch.setattr(data_commands, "_cmd_tasks", full)
    assert cli.main(["tasks"]) == 2
    assert (
        capsys.readouterr().err
        == f"mgpp tasks: error: {tmp_path / 'run' / 'metrics.jsonl'}: No space left on device\n"
    )
    assert not (tmp_path / "c").exists() and not (tmp_path / "r").exists()


def test_a_refused_collection_leaves_no_folder_behind(tmp_path, capsys):
    from mgpp import cli

    out = tmp_path / "ds"
    assert cli.main(["collect", "--task", "bimanual_push_box", "--episodes", "1", "--resolution", "5",
                     "--out", str(out)]) == 2  # fmt: skip
    assert "resolution 5 is outside 8..256" in capsys.readouterr().err
    assert not out.exists()  # not even the lock file and an empty episodes/
