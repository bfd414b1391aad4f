"""The training loop: data -> inputs -> agent -> LAMB, with checkpoints, exact resume, logs and DDP.

One process or many (torchrun): each rank draws its slice of every global batch from `StepSampler`, so
the data stream, the augmentation, the agent's random views and dropout are functions of (seed, step,
rank) plus the restored RNG state; a resumed run repeats the uninterrupted one. Only rank 0 writes.

RUN/
  config.json            agent + training config of this run (also inside every checkpoint)
  metrics.jsonl          one line of scalars per logged step
  tensorboard/           scalars and image grids
  checkpoints/<step>/    config.json, model.safetensors, training_state/ ; checkpoints/last -> newest
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import time
from collections.abc import Collection, Iterator, Sequence
from dataclasses import asdict, fields, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from torch.utils.data import DataLoader

from mgpp.data.augment import TRANS_FRAC, SampleAugmentation
from mgpp.data.dataset import data_fingerprint, distinct_folders, load_manifest
from mgpp.data.episode import EpisodeError
from mgpp.data.recolour import ColourSwap, Compose
from mgpp.data.samples import SampleDataset, build_samples, task_uniform_weights
from mgpp.errors import UserError
from mgpp.fileio import append_text, atomic_write, atomic_write_json, writer_lock
from mgpp.models.configuration_mgpp import AgentConfig, check_config_types, make_config, run_agent_config
from mgpp.models.inputs import build_inputs
from mgpp.models.language import LanguageEncoder
from mgpp.models.language_match import mean_tokens
from mgpp.models.modeling_mgpp import MGPPAgent
from mgpp.train.checkpoint import (
    keep_last,
    list_checkpoints,
    load_checkpoint,
    load_weights,
    read_config,
    resolve_checkpoint,
    save_checkpoint,
    step_training_record,
)
from mgpp.train.distributed import (
    DistInfo,
    all_reduce_mean,
    cleanup,
    env_rank,
    init_distributed,
    is_main,
    wrap_ddp,
)
from mgpp.train.run_config import (  # noqa: F401 (TrainConfig and the flag helpers are also imported from here)
    FLAGS,
    SAFE_ON_RESUME,
    TrainConfig,
    absolute,
    check_counts,
    check_same_episodes,
    episode_changes,
    flag_name,
    resume_conflicts,
)
from mgpp.train.sampler import step_loader
from mgpp.train.validation import open_loop

log = logging.getLogger(__name__)


class TrainingError(RuntimeError):
    """Training stopped on its own (a non-finite loss or gradient, a setting that cannot be built); the
    message says why, at which step, and which checkpoint is the last good one. Mistakes in what was given
    (an --out that holds a run, --resume without a checkpoint, no data) are `UserError`s: exit 2, not 1."""


def training_instructions(data: Sequence[str]) -> list[str]:
    """The distinct instructions of the dataset folders' tasks (every variation, as their manifests list)."""
    return sorted({text for d in data for text in load_manifest(Path(d))["instruction_variations"]})


def instruction_centre(language: LanguageEncoder, instructions: list[str]) -> Tensor:  # -> [D]
    """`policy.lang_centre`: the mean over ``instructions`` of their mean token features."""
    tokens, mask, _ = language.encode(instructions)
    return mean_tokens(tokens, mask).mean(0)


def loader_workers(device: torch.device) -> int:
    """DataLoader workers when none are asked for. On a CPU of 4 cores or fewer none: there the workers'
    sample decoding competes with the model's own threads (measured on 2 cores, docs/performance.md:
    1.52 steps/s without workers against 1.30 with two over steps 100-300 of the quickstart's recipe,
    the same losses to the bit); else 2."""
    return 0 if device.type == "cpu" and (os.cpu_count() or 1) <= 4 else 2


def _metrics_truncate(path: Path, before_step: int) -> list[dict]:
    """Drop metric lines of steps a resumed run will redo (they happened after the last checkpoint);
    returns the records kept."""
    if not path.exists():
        return []
    keep = [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()]
    keep = [r for r in keep if r["step"] < before_step]
    atomic_write(path, "".join(json.dumps(r) + "\n" for r in keep).encode())  # a kill here loses nothing
    return keep


def _batches(loader: DataLoader) -> Iterator[dict]:
    """The loader's batches; a bad episode found by a worker process reaches the user as its own one-line
    EpisodeError message, not as the worker's traceback (PyTorch re-raises it as a RuntimeError)."""
    it = iter(loader)
    while True:
        try:
            batch = next(it)
        except StopIteration:
            return
        except RuntimeError as e:
            text = str(e)
            if not text.startswith("Caught EpisodeError"):
                raise
            last = [ln for ln in text.splitlines() if ln.strip()][-1]  # "mgpp...EpisodeError: <path>: <what>"
            parts = last.split(": ", 2)
            if len(parts) < 3:
                raise UserError(f"DataLoader worker: {last}") from None
            raise EpisodeError(parts[1], parts[2]) from None
        yield batch


class Trainer:
    def __init__(
        self,
        agent_cfg: AgentConfig,
        train_cfg: TrainConfig,
        resume: bool = False,
        allow_new_data: bool = False,  # --resume on other --data folders than the run's (no exact resume)
        given: Collection[str] = (),  # settings the user chose (see resume_conflicts): checked on --resume
        command: str | None = None,  # the command line that started this process, kept in each checkpoint
    ) -> None:
        self.cfg, self.tc = agent_cfg, train_cfg
        # What each checkpoint says of how it was made (training_step.json, copied into eval_info.json):
        # the commands that trained it (the first and each resume) and its training seconds so far, None
        # where a resumed checkpoint did not record them (written before mgpp kept them)
        self.commands: list[str] = [command] if command else []
        self.train_seconds_before: float | None = 0.0
        self.run = Path(train_cfg.out)
        self.start_step = 0
        self.world_size = 1  # processes of the current launch (set in fit)
        self.dataset_info: dict[str, Any] = {}
        self._resume_from: Path | None = None
        if self.run.exists() and not self.run.is_dir():
            raise UserError(f"--out {self.run} is a file, not a run folder")
        check_counts(train_cfg)
        # One writer per run folder, held from here to the end of fit: a second `mgpp train` into it stops
        # now, naming the holder's pid, before anything is read, built or written (two runs would
        # interleave metrics.jsonl and replace each other's checkpoints). Only rank 0 writes, so only rank
        # 0 of a torchrun launch takes it; the kernel drops it with a killed holder.
        self._hold = contextlib.ExitStack()
        if env_rank() == 0:
            self._hold.enter_context(writer_lock(self.run, "train"))
        try:
            self._configure(agent_cfg, train_cfg, resume, allow_new_data, given)
        except BaseException:
            self._hold.close()
            raise

    def _configure(
        self,
        agent_cfg: AgentConfig,
        train_cfg: TrainConfig,
        resume: bool,
        allow_new_data: bool,
        given: Collection[str],
    ) -> None:
        """The run's configs: the asked ones for a new run, the checkpoint's (checked) for --resume."""
        # absolute, so config.json says which folders these were and a resume from elsewhere finds them;
        # a folder given twice (also through a link) would be trained on twice
        data = [str(d) for d in distinct_folders(train_cfg.data, "--data")]
        val_data = [str(d) for d in distinct_folders(train_cfg.val_data, "--val-data")]
        if resume:
            if not list_checkpoints(self.run):
                raise UserError(f"--resume: no checkpoint under {self.run / 'checkpoints'}")
            self._resume_from = resolve_checkpoint(self.run)
            saved, where = read_config(self._resume_from), self._resume_from / "config.json"
            self.cfg = run_agent_config(saved, where)  # the network is the checkpoint's, whatever was asked
            try:  # one line naming the key, its value and the type it should have
                check_config_types(TrainConfig, saved.setdefault("train", {}), "train")
            except UserError as e:
                raise UserError(f"{where}: {e}") from None
            unknown = sorted(set(saved["train"]) - {f.name for f in fields(TrainConfig)})
            if unknown:
                raise UserError(f"{where}: unknown train config keys {unknown}")
            conflicts = resume_conflicts(saved, agent_cfg, train_cfg, given)
            if conflicts:
                raise UserError(
                    f"--resume: {self.run} was trained with other settings: {'; '.join(conflicts)}. A resumed run "
                    "keeps its recipe (only --steps, --device, --workers and logging flags may change): drop "
                    "those flags to continue it, or train a new run with another --out"
                )
            saved_train = {**saved["train"], "steps": train_cfg.steps, "progress": train_cfg.progress}
            saved_train.update(device=train_cfg.device, num_workers=train_cfg.num_workers)
            saved_train.update(
                {k: getattr(train_cfg, k) for k in SAFE_ON_RESUME & set(given)}
            )  # e.g. --save-every
            before = absolute(saved_train.get("data", []))
            if data and data != before and not allow_new_data:
                raise UserError(
                    f"--resume: {self.run} was trained on {' '.join(before)}, not {' '.join(data)}; "
                    "pass the same --data, or add --allow-new-data to continue on the new folders"
                )
            saved_train["data"] = data if allow_new_data and data else before
            saved_train["val_data"] = absolute(saved_train.get("val_data", []))
            if not allow_new_data:
                check_same_episodes(self.run, saved, saved_train["data"])
            self.tc = TrainConfig(**saved_train)
            check_counts(self.tc)
        elif list_checkpoints(self.run):
            raise UserError(
                f"{self.run} already holds checkpoints; pass --resume to continue it or choose another --out"
            )
        else:
            init = absolute([train_cfg.init_from])[0] if train_cfg.init_from else ""
            self.tc = replace(train_cfg, data=data, val_data=val_data, init_from=init)
        if not self.tc.data:
            raise UserError("no dataset folders given (--data DIR [DIR ...])")

    def config_dict(self) -> dict[str, Any]:
        return {
            "agent": self.cfg.to_dict(),
            "train": asdict(self.tc),
            "world_size": self.world_size,
            "dataset": self.dataset_info,  # what evaluation needs: image size, and seeds it must not reuse
        }

    # ------------------------------------------------------------------ set-up
    def _setup(self, dist: DistInfo) -> None:
        cfg, tc = self.cfg, self.tc
        cams = cfg.cameras_needed
        grid = (cfg.inputs.bounds, cfg.inputs.voxel_size) if tc.retarget_settled else None
        index = build_samples(
            tc.data, cams, tc.merge_keyframes_m, tc.skip_actuating, grid, keyframe_starts=tc.keyframe_starts
        )
        if not len(index):
            raise UserError(f"no training samples in {tc.data}")
        self.index = index
        try:
            weights = task_uniform_weights(index, tc.gripper_change_weight, tc.task_weights)
        except ValueError as e:
            raise UserError(f"--task-weights: {e}") from None
        self.dataset_info = dataset_info(tc.data)
        transform = SampleAugmentation(
            cfg.inputs.bounds,
            seed=tc.seed,
            enabled=tc.augment,
            yaw_deg=tc.aug_yaw,
            trans_frac=tuple(tc.aug_shift * f for f in TRANS_FRAC),
        )
        if tc.colour_swap:  # after the SE(3) draw: it reads the images, which that leaves as they are
            transform = Compose(transform, ColourSwap(tc.seed, cfg.classes))
        ds = SampleDataset(
            index, cams, cfg.inputs.voxel_size, cfg.inputs.bounds, classes=cfg.classes, transform=transform
        )
        self.agent = MGPPAgent(cfg)
        self.agent.rank = dist.rank
        self.new_weights: list[str] | None = None  # with init_from: the keys that started from their init
        if tc.init_from and self._resume_from is None:
            src = read_config(Path(tc.init_from)).get("agent", {})  # same shapes can still mean other things
            theirs = (tuple(src.get("inputs", {}).get("bounds", ())), src.get("classes"))
            if theirs != (tuple(cfg.inputs.bounds), cfg.classes):
                raise UserError(
                    f"--init-from {tc.init_from}: its scene bounds or instance classes differ from this run's "
                    f"({theirs[0]} {theirs[1]} vs {tuple(cfg.inputs.bounds)} {cfg.classes})"
                )
            self.new_weights = load_weights(Path(tc.init_from), self.agent)
        self.optimizer = make_optimizer(self.agent, tc)
        if self._resume_from is not None:
            state = load_checkpoint(self._resume_from, self.agent, self.optimizer, map_location="cpu")
            self.start_step = int(state["step"])
            record = step_training_record(state)
            self.train_seconds_before = record["train_seconds"]
            self.commands = [*record["commands"], *self.commands]
        self.agent.to(dist.device)
        _optimizer_to(self.optimizer, dist.device)
        # Unused parameters: the world model before its warm-up ends, the instance head before L_Task's.
        self.model = wrap_ddp(self.agent, dist, find_unused_parameters=self.agent.world_model is not None)
        self.loader = step_loader(
            ds,
            weights,
            tc.batch_size,
            tc.seed,
            loader_workers(dist.device) if tc.num_workers is None else tc.num_workers,
            start_step=self.start_step,
            rank=dist.rank,
            world_size=dist.world_size,
            total_steps=tc.steps,  # absolute: the last step is steps - 1
        )
        self.language = LanguageEncoder.from_config(cfg.language, dist.device)
        if self.language.dim != cfg.lang_dim:
            raise TrainingError(
                f"text encoder {self.language.path} gives {self.language.dim}-d tokens but lang_dim is "
                f"{cfg.lang_dim}; set lang_dim to match"
            )
        # the centre of the instruction match; a resumed run has it in its weights, and a run started from
        # another's weights (--init-from) keeps the centre those weights were trained with
        if cfg.policy.language_match != "none" and self._resume_from is None and not tc.init_from:
            centre = instruction_centre(self.language, training_instructions(tc.data))
            self.agent.policy.lang_centre.copy_(centre.to(self.agent.policy.lang_centre))

    # ------------------------------------------------------------------ loop
    def fit(self) -> dict[str, Any]:
        """Train up to `steps`; returns a summary (last metrics, steps done, seconds, last checkpoint)."""
        try:
            dist = init_distributed(self.tc.device)
            try:
                return self._fit(dist)
            finally:
                self.model = getattr(self, "agent", None)  # the DDP wrapper holds the process group
                cleanup(dist)
        finally:
            self._hold.close()  # the run folder's lock, taken in __init__

    def _fit(self, dist: DistInfo) -> dict[str, Any]:
        self.world_size = dist.world_size
        torch.manual_seed(self.tc.seed)  # before the agent: same init on every rank (DDP also broadcasts)
        self._setup(dist)
        tc, main = self.tc, is_main(dist)
        writer = None
        if main:
            self.run.mkdir(parents=True, exist_ok=True)
            atomic_write_json(self.run / "config.json", self.config_dict())
            _metrics_truncate(self.run / "metrics.jsonl", self.start_step)
            kept = _metrics_truncate(self.run / "val.jsonl", self.start_step)
            self._train_s0 = 60.0 * kept[-1]["train_minutes"] if kept else 0.0
            self._val_s = 0.0
            writer = _tensorboard(self.run / "tensorboard", purge_step=self.start_step)
        last_ckpt = self._resume_from
        bar = _progress(self.start_step, tc.steps, main and tc.progress)
        t0, last_info, step = time.perf_counter(), {}, self.start_step
        drawn = fell_back = 0  # augmented samples of this process, and those left untransformed
        self.model.train()
        for step, batch in enumerate(_batches(self.loader), start=self.start_step):
            if tc.augment and "augment_fallback" in batch:
                drawn += len(batch["augment_fallback"])
                fell_back += int(batch["augment_fallback"].sum())
            inputs = build_inputs(batch, self.cfg.inputs, self.language, dist.device)
            with torch.autocast(dist.device.type, torch.bfloat16, enabled=tc.precision == "bf16"):
                loss, info = self.model(inputs, step)
            loss = loss.float()
            if drawn:  # share of samples since this process started whose every draw left the grid
                info["aug_fallback"] = fell_back / drawn
            if not math.isfinite(float(loss.detach())):
                bad = {k: v for k, v in info.items() if not math.isfinite(v)}
                raise TrainingError(
                    f"step {step}: loss is {float(loss.detach())} (non-finite terms: {bad or 'none logged'}); stopped "
                    f"without saving; last good checkpoint: {last_ckpt or 'none'}"
                )
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            info["lr"] = set_lr(self.optimizer, lr_at(step, tc))
            # The global norm, clipped if asked (max_norm inf: measured only, the gradients scaled by 1).
            clip = tc.grad_clip if tc.grad_clip > 0 else math.inf
            info["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(self.agent.parameters(), clip))
            if not math.isfinite(info["grad_norm"]):  # an update now would make every weight NaN (run S)
                raise TrainingError(
                    f"step {step}: gradient norm is {info['grad_norm']} with a finite loss; stopped before "
                    f"the update, without saving; last good checkpoint: {last_ckpt or 'none'}"
                )
            self.optimizer.step()
            done = step + 1
            if done % tc.log_every == 0 or done == tc.steps:
                info = {k: all_reduce_mean(v, dist) for k, v in info.items()}
                info["it_per_s"] = (done - self.start_step) / (time.perf_counter() - t0)
                last_info = info
                if main:
                    append_text(self.run / "metrics.jsonl", json.dumps({"step": step, **info}) + "\n")
                    for k, v in info.items():
                        writer.add_scalar(f"train/{k}", v, step)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(_postfix(info), refresh=False)
            if main and tc.image_every and done % tc.image_every == 0:
                self._log_images(writer, inputs, step)
            if main and (done % tc.save_every == 0 or done == tc.steps):
                extra = {"method": self.cfg.method, "commands": self.commands}
                if self.train_seconds_before is not None:  # validation's seconds are not training's
                    extra["train_seconds"] = (
                        self.train_seconds_before + time.perf_counter() - t0 - self._val_s
                    )
                last_ckpt = save_checkpoint(
                    self.run, done, self.agent, self.optimizer, self.config_dict(), extra
                )
                if tc.keep_checkpoints:
                    keep_last(self.run, tc.keep_checkpoints)
            if main and tc.val_every and tc.val_data and (done % tc.val_every == 0 or done == tc.steps):
                self._validate(writer, step, time.perf_counter() - t0)
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
        seconds = time.perf_counter() - t0
        return {
            "steps": step + 1 - self.start_step,
            "seconds": seconds,
            "metrics": last_info,
            "checkpoint": last_ckpt,
            "augment_fallback": (fell_back, drawn),  # this process's samples left untransformed, of all drawn
            "new_weights": self.new_weights,  # with init_from: keys that started from their init
        }

    def _validate(self, writer: Any, step: int, elapsed: float) -> None:
        """Open-loop metrics on the held-out folders -> RUN/val.jsonl and TensorBoard val/ (rank 0)."""
        t = time.perf_counter()
        res = open_loop(self.agent, self.language, self.tc.val_data, max_samples=self.tc.val_samples,
                        render_cameras=("front",))  # fmt: skip
        m = res["all"]
        rec = {
            "step": step,
            "train_minutes": (self._train_s0 + elapsed - self._val_s) / 60.0,
            **{k: m[k] for k in ("trans_err_cm_median", "exact_voxel", "within_1_voxel", "within_2_cm")},
            **{k: m[k] for k in ("rot_err_deg_median", "rot_within_10_deg", "gripper_acc", "collision_acc")},
        }
        a = res["assignment"]
        if a["samples"]:  # fractions of the samples whose two targets are apart (see validation.assignment)
            rec.update({f"assign_{k}": a[k] / a["samples"] for k in ("both_right", "shared", "swapped")})
        for k, by in res["by_start"].items():  # the first decision and the executor's states, apart
            if by["samples"]:
                rec[f"{k}_both_within_1_voxel"] = by["both_within_1_voxel"]
        for k, v in res.get("render", {}).get("front", {}).items():
            rec[f"front_{k}"] = v
        self._val_s += time.perf_counter() - t
        append_text(self.run / "val.jsonl", json.dumps(rec) + "\n")
        for k, v in rec.items():
            if k != "step" and math.isfinite(v):
                writer.add_scalar(f"val/{k}", v, step)

    def _log_images(self, writer: Any, inputs: dict, step: int) -> None:
        from mgpp.train.images import training_grid  # deferred: plotting is only needed on rank 0

        self.agent.eval()  # no dropout draws: image logging must not shift the training RNG stream
        try:
            grid = training_grid(self.agent, inputs)
        finally:
            self.agent.train()
        if grid is not None:
            writer.add_image("train/renders", grid, step, dataformats="HWC")


def dataset_info(dirs: list[str]) -> dict[str, Any]:
    """Image size, per-task demo seeds and the episodes (`data_fingerprint`) of the training folders."""
    tasks: dict[str, Any] = {}
    resolutions = set()
    for d in dirs:
        m = load_manifest(Path(d))
        resolutions.add(int(m["resolution"]))
        entry = tasks.setdefault(m["task"], {"dirs": [], "seeds": []})
        entry["dirs"].append(str(Path(d).resolve()))
        entry["seeds"] = sorted(set(entry["seeds"]) | {int(e["seed"]) for e in m["episodes"]})
    if len(resolutions) > 1:
        raise UserError(f"dataset folders mix image sizes {sorted(resolutions)}; collect them at one size")
    # the episodes trained on, which --resume checks are still there unchanged
    episodes = data_fingerprint(dirs)
    return {"resolution": resolutions.pop() if resolutions else None, "tasks": tasks, "episodes": episodes}


def param_groups(agent: torch.nn.Module) -> list[dict[str, Any]]:
    """LAMB groups: weight matrices get the layer-wise trust ratio; biases, norm parameters and tensors that
    start at zero take plain Adam steps (``adam=True``).

    The trust ratio scales a tensor's step by ||w|| / ||update||, so a weight initialised to zero (the
    Gaussian and deformation heads, the identity ResNet-FC blocks) can grow by at most a factor (1 + lr)
    per step: after 1000 steps the world model still predicted "nothing moves". Excluding such tensors and
    the 1-D ones from layer adaptation is LAMB's usual practice (as for BERT). Decided from the fresh
    model, before any checkpoint is loaded, so a resumed run gets the same groups.
    """
    adapt, plain = [], []
    for p in agent.parameters():
        if not p.requires_grad:
            continue
        (plain if p.dim() <= 1 or not bool(p.detach().abs().max() > 0) else adapt).append(p)
    return [{"params": adapt}, {"params": plain, "adam": True}]


OPTIMIZERS = ("adamw", "lamb")
SCHEDULES = ("cosine", "constant")


def make_optimizer(agent: torch.nn.Module, tc: TrainConfig) -> torch.optim.Optimizer:
    """AdamW (weight decay on weight matrices only) or upstream's LAMB (groups of `param_groups`)."""
    if tc.optimizer not in OPTIMIZERS:
        raise TrainingError(f"unknown optimizer {tc.optimizer!r}; choose one of {', '.join(OPTIMIZERS)}")
    if tc.schedule not in SCHEDULES:
        raise TrainingError(f"unknown schedule {tc.schedule!r}; choose one of {', '.join(SCHEDULES)}")
    if tc.optimizer == "adamw":
        decay, rest = [], []
        for p in agent.parameters():
            if p.requires_grad:
                (decay if p.dim() > 1 else rest).append(p)
        groups = [{"params": decay}, {"params": rest, "weight_decay": 0.0}]
        return torch.optim.AdamW(groups, lr=tc.lr, weight_decay=tc.weight_decay)
    from pytorch_optimizer import Lamb  # deferred: only training needs it

    return Lamb(param_groups(agent), lr=tc.lr, weight_decay=tc.weight_decay)


def lr_at(step: int, tc: TrainConfig) -> float:
    """Learning rate of optimizer step ``step`` (0-based): a pure function of the step, so a resumed run
    follows the same schedule without scheduler state."""
    if step < tc.warmup_steps:
        return tc.lr * (step + 1) / tc.warmup_steps
    if tc.schedule == "constant":
        return tc.lr
    span = max(tc.steps - tc.warmup_steps, 1)
    t = min((step - tc.warmup_steps) / span, 1.0)
    return tc.lr * (tc.min_lr_ratio + (1 - tc.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t)))


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> float:
    for group in optimizer.param_groups:
        group["lr"] = lr
    return lr


def _optimizer_to(opt: torch.optim.Optimizer, device: torch.device) -> None:
    for state in opt.state.values():
        for k, v in state.items():
            if isinstance(v, torch.Tensor):
                state[k] = v.to(device)


def _tensorboard(path: Path, purge_step: int) -> Any:
    from torch.utils.tensorboard import SummaryWriter  # deferred: tensorboard import is slow

    # purge_step drops events a killed run wrote after its last checkpoint
    return SummaryWriter(str(path), purge_step=purge_step or None)


def _progress(start: int, total: int, enabled: bool) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=start, desc="train", unit="step", dynamic_ncols=True)


def _postfix(info: dict[str, float]) -> dict[str, str]:
    keys = ("loss", "loss_bc", "loss_recon", "loss_pred", "trans_acc")
    return {k.removeprefix("loss_") if k != "loss" else k: f"{info[k]:.3g}" for k in keys if k in info}


def train(
    data: list[str],
    out: str,
    method: str = "mgpp",
    preset: str = "cpu",
    resume: bool = False,
    agent_cfg: AgentConfig | None = None,
    **train_kwargs: Any,
) -> dict[str, Any]:
    """Build the config (method x preset, or `agent_cfg`), train, return the summary of `Trainer.fit`."""
    tc = TrainConfig(data=[str(d) for d in data], out=str(out), **train_kwargs)
    cfg = agent_cfg if agent_cfg is not None else make_config(method, preset, seed=tc.seed)
    return Trainer(cfg, tc, resume=resume).fit()
