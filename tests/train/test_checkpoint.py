from __future__ import annotations

import json
import os
import random

import numpy as np
import pytest
import torch
from pytorch_optimizer import Lamb
from safetensors import safe_open
from torch import nn

from mgpp.train.checkpoint import (
    CHECKPOINTS,
    LAST,
    CheckpointError,
    export_release,
    keep_last,
    list_checkpoints,
    load_checkpoint,
    load_weights,
    read_config,
    resolve_checkpoint,
    save_checkpoint,
)


class Tiny(nn.Module):
    def __init__(self, width: int = 4, tied: bool = True) -> None:
        super().__init__()
        self.embed = nn.Embedding(5, width)
        self.hidden = nn.Linear(width, width)
        self.out = nn.Linear(width, 5, bias=False)
        if tied:
            self.out.weight = self.embed.weight  # shared storage: safetensors refuses it unless cloned
        self.register_buffer("scale", torch.arange(6.0).reshape(2, 3).t())  # [3, 2] non-contiguous

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # x: [B] int64
        return self.out(torch.tanh(self.hidden(self.embed(x))))


def train_steps(model: nn.Module, opt: torch.optim.Optimizer, n: int) -> None:
    for _ in range(n):
        x = torch.randint(0, 5, (8,))
        loss = nn.functional.cross_entropy(model(x), x)
        opt.zero_grad()
        loss.backward()
        opt.step()


def make(seed: int = 0, **kw) -> tuple[Tiny, Lamb]:
    torch.manual_seed(seed)
    model = Tiny(**kw)
    return model, Lamb(model.parameters(), lr=1e-2, weight_decay=1e-6)


def next_numbers() -> tuple[float, float, float]:
    return torch.rand(1).item(), float(np.random.rand()), random.random()


def test_round_trip_model_optimizer_rng(tmp_path):
    model, opt = make(0)
    train_steps(model, opt, 3)
    random.seed(11)
    np.random.seed(12)
    torch.manual_seed(13)
    folder = save_checkpoint(tmp_path, 3, model, opt, {"method": "mgpp", "lr": 1e-2}, extra={"loss": 0.5})
    expected_rng = next_numbers()
    expected_params = {k: v.clone() for k, v in model.state_dict().items()}

    assert folder == tmp_path / CHECKPOINTS / "000003"
    assert sorted(p.name for p in (folder / "training_state").iterdir()) == [
        "optimizer.pt",
        "rng_state.pt",
        "training_step.json",
    ]

    other, other_opt = make(1)  # different init, fresh optimizer state
    random.seed(0)
    np.random.seed(0)
    torch.manual_seed(0)
    info = load_checkpoint(tmp_path, other, other_opt)
    assert info == {"step": 3, "loss": 0.5}
    assert next_numbers() == expected_rng
    for k, v in other.state_dict().items():
        assert torch.equal(v, expected_params[k]), k
    assert other.out.weight is other.embed.weight  # loading keeps the tie
    assert read_config(tmp_path) == {"method": "mgpp", "lr": 1e-2}

    torch.manual_seed(0)
    load_checkpoint(tmp_path, other, restore_rng=False)
    assert torch.rand(1).item() != expected_rng[0]


def test_resume_continues_like_uninterrupted(tmp_path):
    model, opt = make(0)
    train_steps(model, opt, 3)
    save_checkpoint(tmp_path, 3, model, opt, {})
    train_steps(model, opt, 2)  # the uninterrupted run; its batches come from the saved RNG state
    other, other_opt = make(1)
    load_checkpoint(tmp_path, other, other_opt)
    train_steps(other, other_opt, 2)
    for k, v in other.state_dict().items():
        torch.testing.assert_close(v, model.state_dict()[k], rtol=0, atol=1e-7)


def test_fresh_optimizer_differs_without_state(tmp_path):
    # guards the test above: without the optimizer's state the continuation would differ
    model, opt = make(0)
    train_steps(model, opt, 3)
    save_checkpoint(tmp_path, 3, model, opt, {})
    torch.manual_seed(5)
    train_steps(model, opt, 2)
    ref = model.hidden.weight.clone()
    other, fresh = make(1)
    load_checkpoint(tmp_path, other, optimizer=None)
    torch.manual_seed(5)
    train_steps(other, fresh, 2)
    assert not torch.allclose(other.hidden.weight, ref)


def test_last_points_at_newest_and_resolve_forms(tmp_path):
    model, opt = make(0)
    for step in (5, 10, 1_234_567):
        save_checkpoint(tmp_path, step, model, opt, {"step_cfg": step})
    root = tmp_path / CHECKPOINTS
    link = root / LAST
    assert link.is_symlink() and os.readlink(link) == "1234567"  # relative
    newest = root / "1234567"
    assert resolve_checkpoint(tmp_path) == newest.resolve()
    assert resolve_checkpoint(root) == newest.resolve()
    assert resolve_checkpoint(link) == newest.resolve()
    assert resolve_checkpoint(root / "000005") == (root / "000005").resolve()
    assert [s for s, _ in list_checkpoints(tmp_path)] == [5, 10, 1_234_567]
    assert read_config(root / "000010") == {"step_cfg": 10}
    assert not [p for p in root.iterdir() if p.name.startswith(".tmp-")]


def test_resave_same_step_replaces(tmp_path):
    model, opt = make(0)
    save_checkpoint(tmp_path, 7, model, opt, {"v": 1})
    with torch.no_grad():
        model.hidden.bias.fill_(3.0)
    save_checkpoint(tmp_path, 7, model, opt, {"v": 2})
    other, _ = make(1)
    load_checkpoint(tmp_path, other)
    assert torch.all(other.hidden.bias == 3.0)
    assert read_config(tmp_path) == {"v": 2}
    assert [p.name for p in (tmp_path / CHECKPOINTS).iterdir() if p.name.startswith(".tmp-")] == []


def test_crash_during_rename_keeps_previous(tmp_path, monkeypatch):
    model, opt = make(0)
    save_checkpoint(tmp_path, 1, model, opt, {"v": 1})
    good = {k: v.clone() for k, v in model.state_dict().items()}
    with torch.no_grad():
        model.hidden.weight.add_(1.0)

    def boom(*args, **kwargs):
        raise OSError("simulated crash")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="simulated crash"):
        save_checkpoint(tmp_path, 2, model, opt, {"v": 2})
    monkeypatch.undo()

    assert resolve_checkpoint(tmp_path).name == "000001"
    other, other_opt = make(1)
    assert load_checkpoint(tmp_path, other, other_opt)["step"] == 1
    for k, v in other.state_dict().items():
        assert torch.equal(v, good[k]), k


def test_killed_save_leftover_is_ignored_then_removed(tmp_path):
    model, opt = make(0)
    save_checkpoint(tmp_path, 1, model, opt, {})
    root = tmp_path / CHECKPOINTS
    # what a SIGKILL mid-save leaves: a partial temp folder (dead pid) with a half-written model file
    leftover = root / ".tmp-2-999999999"
    (leftover / "training_state").mkdir(parents=True)
    (leftover / "model.safetensors").write_bytes(b"\x00\x01partial")
    assert resolve_checkpoint(tmp_path).name == "000001"
    assert resolve_checkpoint(root).name == "000001"
    os.unlink(root / LAST)  # even without `last`, the temp folder is never picked
    assert resolve_checkpoint(root).name == "000001"
    save_checkpoint(tmp_path, 2, model, opt, {})
    assert not leftover.exists()
    assert resolve_checkpoint(tmp_path).name == "000002"


def test_keep_last_never_removes_last_target(tmp_path):
    model, _ = make(0)
    for step in (1, 2, 3, 4):
        save_checkpoint(tmp_path, step, model, None, {})
    removed = keep_last(tmp_path, 2)
    assert [p.name for p in removed] == ["000001", "000002"]
    assert [s for s, _ in list_checkpoints(tmp_path)] == [3, 4]
    save_checkpoint(tmp_path, 2, model, None, {})  # e.g. re-saved after resuming from an older step
    keep_last(tmp_path, 1)
    assert [s for s, _ in list_checkpoints(tmp_path)] == [2, 4]  # 2 is `last`, 4 is the newest
    with pytest.raises(ValueError, match="n: expected"):
        keep_last(tmp_path, 0)


def test_ddp_wrapper_saves_inner_module(tmp_path):
    class FakeWrapper(nn.Module):  # DDP needs a process group; torch.compile's wrapper behaves alike
        def __init__(self, m: nn.Module) -> None:
            super().__init__()
            self._orig_mod = m

    model, _ = make(0)
    save_checkpoint(tmp_path, 0, FakeWrapper(model), None, {})
    other, _ = make(1)
    load_checkpoint(tmp_path, FakeWrapper(other))
    assert torch.equal(other.hidden.weight, model.hidden.weight)
    dp = nn.DataParallel(other)
    save_checkpoint(tmp_path, 1, dp, None, {})
    with safe_open(str(tmp_path / CHECKPOINTS / "000001" / "model.safetensors"), "pt") as f:
        names = f.keys()
    assert names and not any(k.startswith("module.") for k in names)


def one_line(err: pytest.ExceptionInfo, path) -> str:
    msg = str(err.value)
    assert "\n" not in msg
    assert str(path) in msg
    return msg


def test_missing_and_corrupt_files_name_the_path(tmp_path):
    model, opt = make(0)
    folder = save_checkpoint(tmp_path, 4, model, opt, {})

    with pytest.raises(CheckpointError) as e:
        resolve_checkpoint(tmp_path / "nope")
    one_line(e, tmp_path / "nope")

    empty = tmp_path / "empty_run"
    (empty / CHECKPOINTS).mkdir(parents=True)
    with pytest.raises(CheckpointError) as e:
        resolve_checkpoint(empty)
    one_line(e, empty)
    (empty / CHECKPOINTS / "000003").mkdir()  # a step folder with nothing in it
    with pytest.raises(CheckpointError, match="incomplete") as e:
        resolve_checkpoint(empty / CHECKPOINTS / "000003")
    one_line(e, empty / CHECKPOINTS / "000003" / "model.safetensors")
    with pytest.raises(CheckpointError, match="incomplete"):
        resolve_checkpoint(empty)  # the newest (only) step folder is incomplete: no silent skip

    step_json = folder / "training_state" / "training_step.json"
    step_json.write_text("{not json")
    with pytest.raises(CheckpointError, match="corrupt") as e:
        load_checkpoint(tmp_path, model)
    one_line(e, step_json)
    step_json.write_text(json.dumps({"step": 4}))

    cfg = folder / "config.json"
    cfg.write_text('{"a": ')
    with pytest.raises(CheckpointError) as e:
        read_config(tmp_path)
    one_line(e, cfg)
    cfg.write_text("{}")

    weights = folder / "model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[:20])  # truncated header
    with pytest.raises(CheckpointError, match="corrupt") as e:
        load_checkpoint(folder, model)
    one_line(e, weights)
    weights.unlink()
    with pytest.raises(CheckpointError, match="missing") as e:
        resolve_checkpoint(tmp_path / CHECKPOINTS / LAST)
    one_line(e, weights)
    weights.write_bytes(data)

    opt_file = folder / "training_state" / "optimizer.pt"
    opt_file.unlink()
    with pytest.raises(CheckpointError, match="missing") as e:
        load_checkpoint(folder, model, opt)
    one_line(e, opt_file)
    assert load_checkpoint(folder, model)["step"] == 4  # weights alone still load
    # garbage where torch's state files were: one line naming the file (torch's own refusal is six lines)
    save_checkpoint(tmp_path, 4, model, opt, {})
    rng_file = folder / "training_state" / "rng_state.pt"
    for garbage in (b"garbage", bytes(range(256)) * 2):
        for file, optimizer in ((rng_file, None), (opt_file, opt)):
            saved = file.read_bytes()
            file.write_bytes(garbage)
            with pytest.raises(CheckpointError) as e:
                load_checkpoint(folder, model, optimizer, restore_rng=file == rng_file)
            one_line(e, file)
            assert "weights_only" not in str(e.value), str(e.value)
            file.write_bytes(saved)


def test_non_finite_weights_are_refused_naming_the_file_and_the_tensor(tmp_path):
    model, opt = make(0)
    with torch.no_grad():
        model.hidden.weight[0, 1] = float("nan")
        model.hidden.weight[2, 3] = float("-inf")
    folder = save_checkpoint(tmp_path / "run", 1, model, opt, {})
    fresh, fresh_opt = make(1)
    before = {k: v.clone() for k, v in fresh.state_dict().items()}
    for load in (
        lambda: load_checkpoint(tmp_path / "run", fresh, fresh_opt),  # eval, --resume
        lambda: load_weights(tmp_path / "run", fresh),  # --init-from
        lambda: export_release(tmp_path / "run", tmp_path / "release"),
    ):
        with pytest.raises(CheckpointError) as e:
            load()
        msg = one_line(e, folder / "model.safetensors")
        assert "tensor hidden.weight holds 2 NaN or inf values of 16" in msg
    assert all(torch.equal(before[k], v) for k, v in fresh.state_dict().items())  # nothing was loaded
    assert not (tmp_path / "release").exists()


def test_shape_mismatch_names_the_key(tmp_path):
    model, _ = make(0, width=4)
    save_checkpoint(tmp_path, 0, model, None, {})
    wider, _ = make(0, width=6)
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(tmp_path, wider)
    msg = one_line(e, tmp_path / CHECKPOINTS / "000000" / "model.safetensors")
    assert "hidden.weight: checkpoint [4, 4] vs model [6, 6]" in msg


def test_missing_and_unexpected_keys_listed(tmp_path):
    model, _ = make(0)
    save_checkpoint(tmp_path, 0, model, None, {})

    class Renamed(Tiny):
        def __init__(self) -> None:
            super().__init__()
            self.extra = nn.Linear(2, 2)
            del self.hidden
            self.hidden2 = nn.Linear(4, 4)

    with pytest.raises(CheckpointError) as e:
        load_checkpoint(tmp_path, Renamed())
    msg = str(e.value)
    assert "missing keys [" in msg and "extra.weight" in msg and "hidden2.bias" in msg
    assert "unexpected keys [hidden.bias, hidden.weight]" in msg


def test_load_weights_keeps_new_modules_at_init_and_refuses_what_does_not_fit(tmp_path):
    model, opt = make(0)
    train_steps(model, opt, 3)
    save_checkpoint(tmp_path, 3, model, None, {})

    class Extended(Tiny):
        def __init__(self) -> None:
            super().__init__()
            self.extra = nn.Linear(2, 2)

    torch.manual_seed(1)
    grown = Extended()
    init = grown.extra.weight.detach().clone()
    assert load_weights(tmp_path, grown) == ["extra.weight", "extra.bias"]
    torch.testing.assert_close(grown.hidden.weight, model.hidden.weight)
    torch.testing.assert_close(grown.extra.weight, init)  # the new module keeps its init
    with pytest.raises(CheckpointError, match="hidden.weight: checkpoint"):
        load_weights(tmp_path, make(0, width=6)[0])

    class Smaller(Tiny):
        def __init__(self) -> None:
            super().__init__()
            del self.hidden

    with pytest.raises(CheckpointError, match=r"unexpected keys \[hidden.bias, hidden.weight\]"):
        load_weights(tmp_path, Smaller())
    # an fp16 release loads into the float32 model, equal to the original to fp16 precision
    release = export_release(tmp_path, tmp_path.parent / "release")
    fresh = make(5)[0]
    assert load_weights(release, fresh) == []
    assert fresh.hidden.weight.dtype == torch.float32
    torch.testing.assert_close(fresh.hidden.weight, model.hidden.weight, atol=1e-3, rtol=1e-3)


def test_bad_arguments(tmp_path):
    model, _ = make(0)
    with pytest.raises(ValueError, match="step: expected"):
        save_checkpoint(tmp_path, -1, model, None, {})
    with pytest.raises(ValueError, match="config: must be json"):
        save_checkpoint(tmp_path, 0, model, None, {"x": object()})
    with pytest.raises(ValueError, match="extra: must not contain"):
        save_checkpoint(tmp_path, 0, model, None, {}, extra={"step": 3})
    assert list_checkpoints(tmp_path) == []  # nothing half-written stays behind
    assert not [p for p in (tmp_path / CHECKPOINTS).iterdir()]


def test_dangling_last_falls_back_to_newest_folder(tmp_path):
    # a kill between moving an equal-step folder aside and renaming the new one in leaves `last` dangling
    model, _ = make(0)
    save_checkpoint(tmp_path, 5, model, None, {})
    save_checkpoint(tmp_path, 7, model, None, {})
    root = tmp_path / CHECKPOINTS
    os.replace(root / "000007", root / ".tmp-old-7-999999999")
    with pytest.warns(UserWarning, match="dangling"):
        assert resolve_checkpoint(tmp_path).name == "000005"
    with pytest.raises(CheckpointError, match="dangling"):
        resolve_checkpoint(root / LAST)  # asked for `last` explicitly: no silent substitute
