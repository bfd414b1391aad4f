"""A run's training settings (`TrainConfig`), the `mgpp train` flags that set them, and what a new or
resumed run checks of them before anything is built: counts, a resumed run's recipe, and that it goes on
with the episodes it trained on."""

from __future__ import annotations

import logging
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from mgpp.data.dataset import data_fingerprint, fingerprint_changes
from mgpp.errors import UserError
from mgpp.models.configuration_mgpp import AgentConfig

log = logging.getLogger(__name__)


@dataclass
class TrainConfig:
    data: list[str] = field(default_factory=list)  # dataset folders (one task each, as `mgpp collect` writes)
    out: str = "runs/mgpp"  # run folder: checkpoints, metrics, tensorboard
    steps: int = 1000  # total optimizer steps (a resumed run continues up to this)
    batch_size: int = 1  # samples per process and step (upstream: 1 per GPU)
    optimizer: str = "adamw"  # adamw | lamb (upstream: LAMB; at batch 1 its trust ratio throttles learning)
    lr: float = 1e-3  # peak learning rate (upstream LAMB: 5e-4)
    warmup_steps: int = 200  # linear warm-up from 0 to lr (upstream: none)
    schedule: str = "cosine"  # after warm-up: cosine | constant (upstream: constant)
    min_lr_ratio: float = 0.05  # cosine ends at lr * this at the last step
    weight_decay: float = 1e-6  # decoupled weight decay on weight matrices (upstream LAMB 1e-6)
    grad_clip: float = 0.0  # max global gradient norm; 0 = off (upstream: off)
    num_workers: int | None = None  # DataLoader worker processes per rank; None = `loader_workers`: none
    # on a CPU of 4 cores or fewer, where they compete with the model's threads, else 2
    augment: bool = True  # SE(3) augmentation of every sample (scene, actions, poses, cameras)
    aug_yaw: float = 5.0  # augmentation's yaw range, +- degrees (PerAct2: augment.YAW_DEG = 45). The mild
    # range of the released lift_tray_mgpp_aug and dual_push_mgpp recipes (runs AD, AS); on push_box it
    # lost to none (run AE, dev seeds), and the five-task release trained with --no-augment
    aug_shift: float = 0.25  # augmentation's translation range, a multiple of PerAct2's (augment.TRANS_FRAC;
    # PerAct2: 1)
    gripper_change_weight: float = 4.0  # samples whose target opens/closes a gripper: drawn 4x as often
    task_weights: dict[str, float] = field(default_factory=dict)  # task -> relative share of the draws
    # (tasks not named: 1); empty = every task drawn equally often
    merge_keyframes_m: float = 0.01  # near-duplicate keyframe runs are one step (data.samples.keyframe_runs)
    skip_actuating: bool = False  # no start frames mid gripper actuation (data.samples.actuating_steps)
    retarget_settled: bool = False  # start frames already within a voxel of their target aim one keyframe on
    keyframe_starts: bool = False  # start frames only at the episode start and action keyframes, where
    # the executor observes (data.samples.executor_start_steps); off = PerAct2's every-10th frames too
    colour_swap: bool = False  # permute task objects' colours and the instruction's colour words alike
    seed: int = 0  # seeds data order, augmentation, the agent's draws and its init
    log_every: int = 10  # steps between metric lines / TensorBoard scalars
    image_every: int = 200  # steps between TensorBoard image grids; 0 = never
    save_every: int = 500  # steps between checkpoints (the last step is always saved)
    keep_checkpoints: int = 3  # step folders kept (older ones pruned); 0 = keep all
    device: str = "auto"  # auto (cuda if available), cpu, cuda, cuda:N
    precision: str = "fp32"  # fp32 | bf16: the forward pass autocast to bfloat16 (convolutions and matmuls;
    # geometry, the rasterizer and the losses stay fp32), weights and optimizer fp32: ~1.5x faster steps
    # on a CPU with AVX512-BF16 or AMX (bench/train_step.py --precision), not bit-identical to fp32
    progress: bool = True  # tqdm progress bar on rank 0
    val_data: list[str] = field(default_factory=list)  # held-out dataset folders for open-loop validation
    val_every: int = 0  # steps between open-loop validations (RUN/val.jsonl, TensorBoard val/); 0 = never
    val_samples: int = 48  # evenly spaced held-out samples per validation
    init_from: str = ""  # start from this checkpoint's weights (RUN, RUN/checkpoints/STEP or a release);
    # weights the config adds (e.g. arm conditioning) start from their init; optimizer and schedule start
    # anew; the instruction match keeps the loaded lang_centre


# Settings a resumed run may change: how long, where, and what is logged; none changes the training itself.
SAFE_ON_RESUME = frozenset(
    {"steps", "device", "num_workers", "progress", "log_every", "image_every", "save_every", "keep_checkpoints",
     "val_data", "val_every", "val_samples"}
)  # fmt: skip
PRECISIONS = ("fp32", "bf16")  # TrainConfig.precision
MAX_LOADER_WORKERS = 64  # DataLoader processes per rank: more only multiply the memory (each holds the index)
# TrainConfig field -> the `mgpp train` flag that sets it, where the two differ
FLAGS = {"num_workers": "--workers", "warmup_steps": "--warmup", "augment": "--no-augment",
         "merge_keyframes_m": "--merge-keyframes"}  # fmt: skip


def flag_name(field_name: str) -> str:
    return FLAGS.get(field_name, "--" + field_name.replace("_", "-"))


def resume_conflicts(
    saved: dict[str, Any], agent_cfg: AgentConfig, train_cfg: TrainConfig, given: Collection[str]
) -> list[str]:
    """What the user asked (`given`: TrainConfig field names, and "method", "preset" or "config" for the
    network) that differs from a run's saved config, one "FLAG now (run: before)" each. Data folders are
    checked apart (they may change with --allow-new-data)."""
    defaults = TrainConfig()
    conflicts = []
    for name in [f.name for f in fields(TrainConfig)]:
        if name not in given or name in SAFE_ON_RESUME or name in ("data", "out"):
            continue
        before, now = saved["train"].get(name, getattr(defaults, name)), getattr(train_cfg, name)
        if before != now:
            if name == "augment":  # the flag switches it off
                conflicts.append(
                    f"{'--no-augment' if not now else 'no --no-augment'} (run: augment={before})"
                )
            else:
                conflicts.append(f"{flag_name(name)} {now} (run: {before})")
    try:
        saved_agent = AgentConfig.from_dict(saved["agent"]).to_dict()
    except (KeyError, TypeError, ValueError):
        return conflicts  # the caller reports an unreadable agent config with its path
    asked = agent_cfg.to_dict()
    for key in ("method", "preset"):
        if key in given and asked[key] != saved_agent[key]:
            conflicts.append(f"--{key} {asked[key]} (run: {saved_agent[key]})")
    if "config" in given:
        differ = sorted(k for k in asked if asked[k] != saved_agent.get(k) and k != "seed")
        if differ:
            conflicts.append(f"--config with other {', '.join(differ)} than the run's")
    return conflicts


def absolute(dirs: list[str]) -> list[str]:
    """Dataset folders as absolute paths (a relative one, e.g. saved by an older run, is taken from the
    current directory)."""
    return [str(Path(d).resolve()) for d in dirs]


def check_counts(tc: TrainConfig) -> None:
    """Counts a flag (or a resumed config) sets that would fail only later, deep in torch or the loop."""
    if tc.steps < 1:
        raise UserError(f"--steps must be >= 1, got {tc.steps}")
    if tc.aug_yaw < 0 or tc.aug_shift < 0:
        raise UserError(f"--aug-yaw and --aug-shift must be >= 0, got {tc.aug_yaw} and {tc.aug_shift}")
    if tc.num_workers is not None and not 0 <= tc.num_workers <= MAX_LOADER_WORKERS:
        raise UserError(
            f"--workers must be between 0 (no worker processes) and {MAX_LOADER_WORKERS}, got {tc.num_workers}"
        )
    if tc.precision not in PRECISIONS:
        raise UserError(f"--precision must be one of {', '.join(PRECISIONS)}, got {tc.precision!r}")
    for name in ("log_every", "save_every"):
        if getattr(tc, name) < 1:
            raise UserError(f"{flag_name(name)} must be >= 1, got {getattr(tc, name)}")


def episode_changes(run: Path, saved: dict, data: Sequence[str]) -> list[str]:
    """How the episodes of the folders ``data`` differ from those the run (its config.json ``saved``)
    trained on (`data_fingerprint`), one phrase each; none for a run saved before mgpp recorded them."""
    before = (saved.get("dataset") or {}).get("episodes")
    if not isinstance(before, dict):
        log.warning("%s: its config.json lists no episodes; cannot check its data is unchanged", run)
        return []
    return fingerprint_changes(before, data_fingerprint(data))


def check_same_episodes(run: Path, saved: dict, data: list[str]) -> None:
    """--resume without --allow-new-data: the folders must still hold the episodes the run trained on,
    or the resumed run would continue, silently, on other data."""
    changes = episode_changes(run, saved, data)
    if changes:
        more = f" (+{len(changes) - 3} more)" if len(changes) > 3 else ""
        raise UserError(
            f"--resume: the data {run} was trained on has changed: {'; '.join(changes[:3])}{more}. A resumed "
            "run continues exactly only on the same episodes: restore them, or add --allow-new-data to "
            "continue on the data as it is now"
        )
