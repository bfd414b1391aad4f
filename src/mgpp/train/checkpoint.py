"""Atomic training checkpoints in a LeRobot-like layout, and exact-resume state.

    RUN/checkpoints/
      000500/
        config.json                 the run's configuration (json)
        model.safetensors           model weights (inner module of a DDP wrapper)
        training_state/
          optimizer.pt              optimizer.state_dict()
          rng_state.pt              python random, numpy, torch CPU (and CUDA) generator states
          training_step.json        {"step": 500, ...extra}
      last -> 000500                relative symlink to the most recently saved step folder

A save writes everything into ``checkpoints/.tmp-<step>-<pid>``, fsyncs it, renames it into place and
then swaps ``last`` with an atomic ``os.replace`` of a fresh symlink, so a kill at any moment leaves the
previous checkpoint and ``last`` intact. Leftover ``.tmp-*`` entries are ignored when resolving and
removed by the next save.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import random
import shutil
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file
from safetensors.torch import save as safetensors_bytes
from torch import nn
from torch.optim import Optimizer

from mgpp.errors import UserError
from mgpp.fileio import atomic_write, fsync_dir, make_dir

CHECKPOINTS = "checkpoints"
LAST = "last"
CONFIG_FILE = "config.json"
MODEL_FILE = "model.safetensors"
STATE_DIR = "training_state"
OPTIMIZER_FILE = "optimizer.pt"
RNG_FILE = "rng_state.pt"
STEP_FILE = "training_step.json"
TMP_PREFIX = ".tmp-"
MAX_LISTED_KEYS = 5  # keys named in a mismatch error before "(+n more)"


class CheckpointError(UserError):
    """A checkpoint is missing, incomplete, corrupt or does not fit the model; the message names the path."""


def step_dir_name(step: int) -> str:
    """Folder name of a step: zero-padded to 6 digits (more digits past 999999)."""
    return f"{step:06d}"


def unwrap_model(model: nn.Module) -> nn.Module:
    """The module whose weights are saved: strips DDP/DataParallel (``.module``) and torch.compile wrappers."""
    while True:
        if isinstance(model, nn.parallel.DistributedDataParallel | nn.DataParallel):
            model = model.module
        elif hasattr(model, "_orig_mod") and isinstance(model._orig_mod, nn.Module):
            model = model._orig_mod
        else:
            return model


def list_checkpoints(run_dir: Path) -> list[tuple[int, Path]]:
    """(step, folder) of every step folder under RUN/checkpoints, oldest first (temp folders excluded)."""
    return _step_folders(Path(run_dir) / CHECKPOINTS)


def _step_folders(root: Path) -> list[tuple[int, Path]]:
    if not root.is_dir():
        return []
    found = [
        (int(p.name), p) for p in root.iterdir() if p.name.isdigit() and p.is_dir() and not p.is_symlink()
    ]
    return sorted(found)


# ---------------------------------------------------------------------------------------------------- RNG


def capture_rng_state() -> dict[str, Any]:
    """Generator states of python ``random``, numpy's global RNG, torch CPU and (if available) all CUDA devices.

    Stored as plain python values and tensors so that ``torch.load(weights_only=True)`` can read them back.
    """
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    state: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": {
            "kind": kind,
            "keys": torch.from_numpy(keys.astype(np.int64)),  # [624] uint32 values, int64 for portability
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "gauss": float(gauss),
        },
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state`; CUDA states are restored only when CUDA is available here."""
    random.setstate(_as_tuples(state["python"]))
    n = state["numpy"]
    np.random.set_state(
        (n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"])
    )
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        cuda = state["cuda"]
        for i in range(min(len(cuda), torch.cuda.device_count())):
            torch.cuda.set_rng_state(cuda[i], i)


def _as_tuples(x: Any) -> Any:
    # random.setstate wants nested tuples; a serializer may hand back lists
    return tuple(_as_tuples(v) for v in x) if isinstance(x, list | tuple) else x


# ---------------------------------------------------------------------------------------------------- save


def _write_json(path: Path, obj: Any, what: str) -> None:
    try:
        text = json.dumps(obj, indent=2)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{what}: must be json-serializable ({e})") from None
    atomic_write(path, (text + "\n").encode())


def _torch_save(obj: Any, path: Path) -> None:
    # serialized in memory first: torch.save's own writer turns a full disk into a RuntimeError without
    # an errno; a plain write of the bytes is an OSError naming the file (one line from the CLI)
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    atomic_write(path, buffer.getvalue())


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _remove_stale_tmp(root: Path) -> None:
    """Remove temp entries left by killed saves; keep those of another live process (a concurrent save)."""
    for p in root.iterdir():
        if not p.name.startswith(TMP_PREFIX):
            continue
        pid = p.name.rsplit("-", 1)[-1]
        if pid.isdigit() and int(pid) != os.getpid() and _pid_alive(int(pid)):
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            with contextlib.suppress(FileNotFoundError):
                p.unlink()


def _safetensors_dict(state: dict[str, Any]) -> dict[str, torch.Tensor]:
    """CPU, contiguous tensors with no two sharing storage (tied weights get their own copy)."""
    out: dict[str, torch.Tensor] = {}
    seen: set[int] = set()
    for key, value in state.items():
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"model state_dict: entry {key!r} is {type(value).__name__}, expected a tensor")
        t = value.detach().cpu()
        ptr = t.untyped_storage().data_ptr()
        # any second view into a storage (tied weight, slice of a buffer) must be materialized separately
        if ptr in seen or t.numel() != t.untyped_storage().nbytes() // max(t.element_size(), 1):
            t = t.clone()
        seen.add(t.untyped_storage().data_ptr())
        out[key] = t.contiguous()
    return out


def save_checkpoint(
    run_dir: Path,
    step: int,
    model: nn.Module,
    optimizer: Optimizer | None,
    config: dict,
    extra: dict | None = None,
) -> Path:
    """Atomically write the checkpoint of `step` under RUN/checkpoints and point ``last`` at it.

    An existing folder of the same step is replaced. Returns the final step folder. Call it on rank 0 only.
    """
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise ValueError(f"step: expected an int >= 0, got {step!r}")
    extra = dict(extra or {})
    if "step" in extra:
        raise ValueError("extra: must not contain the key 'step' (it is written from the step argument)")
    root = Path(run_dir) / CHECKPOINTS
    root.mkdir(parents=True, exist_ok=True)
    _remove_stale_tmp(root)

    pid = os.getpid()
    tmp = root / f"{TMP_PREFIX}{step}-{pid}"
    final = root / step_dir_name(step)
    try:
        (tmp / STATE_DIR).mkdir(parents=True)
        _write_json(tmp / CONFIG_FILE, config, "config")
        # bytes first, then a plain write (safetensors' save_file reports a full disk as a SafetensorError)
        weights = _safetensors_dict(unwrap_model(model).state_dict())
        atomic_write(tmp / MODEL_FILE, safetensors_bytes(weights, metadata={"format": "pt"}))
        if optimizer is not None:
            _torch_save(optimizer.state_dict(), tmp / STATE_DIR / OPTIMIZER_FILE)
        _torch_save(capture_rng_state(), tmp / STATE_DIR / RNG_FILE)
        _write_json(tmp / STATE_DIR / STEP_FILE, {"step": step, **extra}, "extra")
        fsync_dir(tmp / STATE_DIR)
        fsync_dir(tmp)

        if final.exists():
            # directories cannot be os.replace'd over non-empty ones: move the old one aside first; it is a
            # temp entry, so a kill here leaves it for the next save to clean and resolve falls back
            old = root / f"{TMP_PREFIX}old-{step}-{pid}"
            os.replace(final, old)
            try:
                os.replace(tmp, final)
            except BaseException:
                os.replace(old, final)  # put the previous one back
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
        fsync_dir(root)

        link = root / f"{TMP_PREFIX}last-{pid}"
        with contextlib.suppress(FileNotFoundError):
            link.unlink()
        os.symlink(final.name, link)  # relative: the run folder can be moved or copied
        os.replace(link, root / LAST)
        fsync_dir(root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def keep_last(run_dir: Path, n: int) -> list[Path]:
    """Delete all but the `n` newest step folders, never the one ``last`` points at; returns the removed ones."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n: expected an int >= 1, got {n!r}")
    link = Path(run_dir) / CHECKPOINTS / LAST
    protected = link.resolve() if link.is_symlink() else None
    removed = []
    for _, folder in list_checkpoints(run_dir)[:-n]:
        if protected is not None and folder.resolve() == protected:
            continue
        shutil.rmtree(folder)
        removed.append(folder)
    return removed


# ---------------------------------------------------------------------------------------------------- load


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"incomplete checkpoint: {path} is missing") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"corrupt checkpoint file {path}: {type(e).__name__}: {e}") from None


def _validate(folder: Path) -> Path:
    """The folder if it is a complete checkpoint (model header readable, json files parse), else raise."""
    model = folder / MODEL_FILE
    if not model.is_file():
        raise CheckpointError(f"incomplete checkpoint: {model} is missing")
    try:
        with safe_open(str(model), framework="pt") as f:
            f.keys()
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"corrupt checkpoint file {model}: {e}") from None
    if not isinstance(_read_json(folder / CONFIG_FILE), dict):
        raise CheckpointError(f"corrupt checkpoint file {folder / CONFIG_FILE}: expected a json object")
    info = _read_json(folder / STATE_DIR / STEP_FILE)
    if not isinstance(info, dict) or not isinstance(info.get("step"), int):
        raise CheckpointError(f"corrupt checkpoint file {folder / STATE_DIR / STEP_FILE}: no integer 'step'")
    return folder


def training_record(folder: Path) -> dict:
    """How a (resolved) checkpoint was trained, from its training_step.json: the commands that trained it
    (the first and each resume; [] where none were recorded) and its training seconds (None where a resume
    crossed a checkpoint written before mgpp recorded them)."""
    return step_training_record(_read_json(Path(folder) / STATE_DIR / STEP_FILE))


def step_training_record(info: dict) -> dict:
    """`training_record` of a training_step.json already read (``load_checkpoint``'s result)."""
    seconds = info.get("train_seconds")
    commands = info.get("commands")
    return {
        "commands": [c for c in commands if isinstance(c, str)] if isinstance(commands, list) else [],
        "train_seconds": float(seconds) if isinstance(seconds, (int, float)) else None,
    }


def resolve_checkpoint(path: Path) -> Path:
    """The step folder meant by RUN, RUN/checkpoints, RUN/checkpoints/last or RUN/checkpoints/<step>.

    For RUN and RUN/checkpoints: the target of ``last``, or (if ``last`` is missing or dangling, e.g. after a
    kill while an equal-step folder was being replaced) the newest step folder. Raises CheckpointError (one
    line naming the path) if nothing is found or the chosen folder is incomplete or corrupt.
    """
    path = Path(path)
    if not path.exists() and not path.is_symlink():
        raise CheckpointError(f"no checkpoint at {path}: path does not exist")
    if path.is_symlink() and not path.exists():
        raise CheckpointError(f"no checkpoint at {path}: dangling link to {os.readlink(path)}")
    if not path.is_dir():
        raise CheckpointError(f"no checkpoint at {path}: not a folder")

    if (path / CHECKPOINTS).is_dir():
        root = path / CHECKPOINTS
    elif (
        path.name.isdigit()
        or path.name == LAST
        or (path / MODEL_FILE).exists()
        or (path / STATE_DIR).exists()
    ):
        return _validate(path.resolve())
    else:
        root = path
    link = root / LAST
    if link.exists():  # follows the link: false when dangling
        return _validate(link.resolve())
    steps = _step_folders(root)
    if not steps:
        raise CheckpointError(f"no checkpoint at {path}: no '{LAST}' link and no step folders in {root}")
    if link.is_symlink():
        warnings.warn(f"{link} is dangling; using the newest step folder {steps[-1][1]}", stacklevel=2)
    return _validate(steps[-1][1].resolve())


def read_config(path: Path) -> dict:
    """config.json of the checkpoint that `path` resolves to."""
    return _read_json(resolve_checkpoint(path) / CONFIG_FILE)


def _listing(keys: list[str]) -> str:
    shown = ", ".join(keys[:MAX_LISTED_KEYS])
    more = f", ... (+{len(keys) - MAX_LISTED_KEYS} more)" if len(keys) > MAX_LISTED_KEYS else ""
    return f"[{shown}{more}]"


def _check_fit(file: Path, state: dict[str, torch.Tensor], expected: dict[str, Any]) -> None:
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    shapes = [
        f"{k}: checkpoint {list(state[k].shape)} vs model {list(v.shape)}"
        for k, v in expected.items()
        if k in state and isinstance(v, torch.Tensor) and state[k].shape != v.shape
    ]
    problems = []
    if missing:
        problems.append(f"missing keys {_listing(missing)}")
    if unexpected:
        problems.append(f"unexpected keys {_listing(unexpected)}")
    if shapes:
        more = f"; ... (+{len(shapes) - MAX_LISTED_KEYS} more)" if len(shapes) > MAX_LISTED_KEYS else ""
        problems.append("shape mismatch " + "; ".join(shapes[:MAX_LISTED_KEYS]) + more)
    if problems:
        raise CheckpointError(f"{file} does not fit the model: " + "; ".join(problems))


def _check_finite(file: Path, state: dict[str, torch.Tensor]) -> None:
    """CheckpointError naming the first tensor holding NaN or inf: such weights would evaluate as an
    ordinary failing policy (every score NaN, the argmax arbitrary) and a resume would train on from
    them. No healthy run saves one: training stops before an update that would make one."""
    for key, t in state.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            bad = int((~torch.isfinite(t)).sum())
            raise CheckpointError(
                f"{file}: tensor {key} holds {bad} NaN or inf values of {t.numel()} (a damaged file or a "
                "diverged run); use an earlier checkpoint"
            )


def load_weights(path: Path, model: nn.Module) -> list[str]:
    """Load a checkpoint's (or a release's) weights into ``model`` to start a new run from them; returns the
    model's keys the checkpoint lacks (modules the new config adds, left at their init). Keys the model
    lacks and shape mismatches are refused: the two networks must agree wherever both have weights."""
    folder = resolve_checkpoint(path)
    file = folder / MODEL_FILE
    try:
        state = load_file(file, device="cpu")
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"corrupt checkpoint file {file}: {e}") from None
    _check_finite(file, state)
    target = unwrap_model(model)
    expected = target.state_dict()
    missing = [k for k in expected if k not in state]
    _check_fit(file, {**state, **{k: expected[k] for k in missing}}, expected)
    target.load_state_dict(state, strict=False)  # fp16 releases are copied into the model's dtype
    return missing


def load_checkpoint(
    path: Path,
    model: nn.Module,
    optimizer: Optimizer | None = None,
    restore_rng: bool = True,
    map_location: str | torch.device = "cpu",
) -> dict:
    """Load weights (strictly), optionally optimizer and RNG state; returns training_step.json (step, extra)."""
    folder = resolve_checkpoint(path)
    file = folder / MODEL_FILE
    try:
        state = load_file(file, device=str(map_location))
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"corrupt checkpoint file {file}: {e}") from None
    _check_finite(file, state)
    target = unwrap_model(model)
    _check_fit(file, state, target.state_dict())
    target.load_state_dict(state, strict=True)

    if optimizer is not None:
        opt_file = folder / STATE_DIR / OPTIMIZER_FILE
        if not opt_file.is_file():
            raise CheckpointError(
                f"incomplete checkpoint: {opt_file} is missing (saved without an optimizer?)"
            )
        try:
            opt_state = torch.load(opt_file, map_location=map_location, weights_only=True)
            optimizer.load_state_dict(opt_state)
        except Exception as e:  # unpickling and param-group mismatches raise many types; one line either way
            raise CheckpointError(f"cannot load optimizer state {opt_file}: {_reason(e)}") from None

    if restore_rng:
        rng_file = folder / STATE_DIR / RNG_FILE
        if not rng_file.is_file():
            raise CheckpointError(f"incomplete checkpoint: {rng_file} is missing")
        try:
            restore_rng_state(torch.load(rng_file, map_location="cpu", weights_only=True))
        except Exception as e:
            raise CheckpointError(f"corrupt checkpoint file {rng_file}: {_reason(e)}") from None
    return _read_json(folder / STATE_DIR / STEP_FILE)


def _reason(e: BaseException) -> str:
    """One line for why ``torch.load`` (or a load_state_dict) failed. torch's refusal of a file its safe
    unpickler cannot read is six lines about weights_only; what it found is the line after
    "WeightsUnpickler error:" (e.g. "Unsupported operand 59": the file is not a torch save)."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    for i, ln in enumerate(lines[:-1]):
        if ln.endswith("WeightsUnpickler error:"):
            return f"not a file torch.save wrote ({type(e).__name__}: {lines[i + 1]})"
    return f"{type(e).__name__}: {lines[0] if lines else repr(e)}"


def export_release(src: Path, dst: Path, fp16: bool = True) -> Path:
    """A weights-only copy of the checkpoint ``src`` resolves to, for sharing: config.json,
    model.safetensors (floating tensors in float16 when ``fp16``: half the size, loaded back into the
    float32 model) and training_state/training_step.json. Evaluation and rendering load it like any
    checkpoint; it cannot be resumed (no optimizer or RNG state)."""
    folder = resolve_checkpoint(Path(src))
    dst = Path(dst)
    if dst.exists() and any(dst.iterdir()):
        raise CheckpointError(f"{dst} exists and is not empty; choose another folder or remove it")
    state = load_file(folder / MODEL_FILE)
    _check_finite(folder / MODEL_FILE, state)  # nothing to share
    if fp16:
        state = {k: v.half() if v.is_floating_point() else v for k, v in state.items()}
    make_dir(dst / STATE_DIR)
    atomic_write(dst / MODEL_FILE, safetensors_bytes({k: v.contiguous() for k, v in state.items()}))
    shutil.copyfile(folder / CONFIG_FILE, dst / CONFIG_FILE)
    info = _read_json(folder / STATE_DIR / STEP_FILE)
    _write_json(
        dst / STATE_DIR / STEP_FILE,
        {**info, "released_from": f"{folder.parent.parent.name}/{folder.name}", "fp16": fp16},
        "step",
    )
    return _validate(dst)
