"""Training infrastructure: atomic checkpoints with exact-resume state, torch.distributed helpers, and a
step-indexed batch sampler whose data stream is a pure function of (seed, step)."""

from mgpp.train.checkpoint import (
    CheckpointError,
    capture_rng_state,
    keep_last,
    list_checkpoints,
    load_checkpoint,
    read_config,
    resolve_checkpoint,
    restore_rng_state,
    save_checkpoint,
    unwrap_model,
)
from mgpp.train.distributed import (
    DistInfo,
    all_reduce_mean,
    barrier,
    cleanup,
    init_distributed,
    is_main,
    wrap_ddp,
)
from mgpp.train.sampler import StepSampler, split_draw_id, step_seed

__all__ = [
    "CheckpointError",
    "DistInfo",
    "StepSampler",
    "all_reduce_mean",
    "barrier",
    "capture_rng_state",
    "cleanup",
    "init_distributed",
    "is_main",
    "keep_last",
    "list_checkpoints",
    "load_checkpoint",
    "read_config",
    "resolve_checkpoint",
    "restore_rng_state",
    "save_checkpoint",
    "split_draw_id",
    "step_seed",
    "unwrap_model",
    "wrap_ddp",
]
