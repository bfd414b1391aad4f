"""A batch sampler whose output is a pure function of (seed, step): exact resume and rank-independent data.

Global step k draws ``world_size * batch_size`` sample indices with ``torch.multinomial`` (with
replacement) from a generator seeded by (seed, k) alone; rank r takes positions
``[r * batch_size, (r + 1) * batch_size)``. Nothing carries over from step to step, so starting at step k
after a restart yields exactly what the uninterrupted run yielded at step k, and the number of DataLoader
workers cannot change anything.

Each key is ``(sample_index, draw_id)`` with ``draw_id = k * world_size * batch_size + position``: unique
within a run, non-negative, and the same whichever worker loads it, so a dataset can seed its
augmentation RNG from (its own seed, draw_id) instead of from worker state.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset, Sampler

from mgpp.seeding import step_seed


class StepSampler(Sampler[list[tuple[int, int]]]):
    """Batch sampler yielding, for steps start_step, start_step + 1, ..., this rank's list of keys.

    Use as ``DataLoader(dataset, batch_sampler=StepSampler(...))``; the dataset receives one
    ``(sample_index, draw_id)`` tuple per item. Infinite unless `total_steps` is given (steps run up to
    ``total_steps - 1``).
    """

    def __init__(
        self,
        weights: Tensor,  # [N] non-negative per-sample draw weights (e.g. task-uniform)
        batch_size: int,
        seed: int,
        start_step: int = 0,
        rank: int = 0,
        world_size: int = 1,
        total_steps: int | None = None,
    ) -> None:
        weights = torch.as_tensor(weights)
        if weights.dim() != 1 or weights.numel() == 0:
            raise ValueError(f"weights: expected shape [N] with N >= 1, got {list(weights.shape)}")
        weights = weights.detach().to("cpu", torch.float64)
        if not torch.isfinite(weights).all() or (weights < 0).any() or weights.sum() <= 0:
            raise ValueError("weights: expected finite, non-negative values with a positive sum")
        for name, value, low in (("batch_size", batch_size, 1), ("world_size", world_size, 1)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name}: expected an int >= {low}, got {value!r}")
        if isinstance(start_step, bool) or not isinstance(start_step, int) or start_step < 0:
            raise ValueError(f"start_step: expected an int >= 0, got {start_step!r}")
        if isinstance(rank, bool) or not isinstance(rank, int) or not 0 <= rank < world_size:
            raise ValueError(f"rank: expected an int in [0, {world_size}), got {rank!r}")
        if total_steps is not None and (isinstance(total_steps, bool) or not isinstance(total_steps, int)):
            raise ValueError(f"total_steps: expected an int or None, got {total_steps!r}")
        self.weights = weights  # [N] float64 on CPU: multinomial on CPU is reproducible across machines
        self.batch_size = batch_size
        self.seed = int(seed)
        self.start_step = start_step
        self.rank = rank
        self.world_size = world_size
        self.total_steps = total_steps

    @property
    def global_batch_size(self) -> int:
        return self.world_size * self.batch_size

    def global_keys(self, step: int) -> list[tuple[int, int]]:
        """All ranks' keys of `step`, in rank order ([world_size * batch_size] (sample_index, draw_id))."""
        g = torch.Generator().manual_seed(step_seed(self.seed, step))
        n = self.global_batch_size
        idx = torch.multinomial(self.weights, n, replacement=True, generator=g).tolist()
        base = step * n
        return [(i, base + p) for p, i in enumerate(idx)]

    def keys(self, step: int) -> list[tuple[int, int]]:
        """This rank's batch of `step`: batch_size (sample_index, draw_id) keys."""
        lo = self.rank * self.batch_size
        return self.global_keys(step)[lo : lo + self.batch_size]

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        step = self.start_step
        while self.total_steps is None or step < self.total_steps:
            yield self.keys(step)
            step += 1

    def __len__(self) -> int:
        if self.total_steps is None:
            raise TypeError("StepSampler without total_steps is infinite and has no len()")
        return max(0, self.total_steps - self.start_step)


def split_draw_id(draw_id: int, world_size: int, batch_size: int) -> tuple[int, int]:
    """(step, global position) of a draw id made with the given world_size and batch_size."""
    return divmod(int(draw_id), world_size * batch_size)


def step_loader(
    dataset: Dataset,
    weights: Tensor,  # [N] per-sample draw weights, e.g. data.samples.task_uniform_weights
    batch_size: int,
    seed: int,
    num_workers: int = 2,
    **sampler_kwargs: int,  # start_step, rank, world_size, total_steps of StepSampler
) -> DataLoader:
    """The trainer's loader: `StepSampler` batches of `dataset` (a SampleDataset: it takes (index, draw)
    keys), collated by `data.samples.collate`, `num_workers` worker processes."""
    from mgpp.data.samples import collate

    return DataLoader(
        dataset,
        batch_sampler=StepSampler(weights, batch_size, seed, **sampler_kwargs),
        num_workers=num_workers,
        collate_fn=collate,
        # own generator: creating the loader iterator must not consume the global RNG (exact resume)
        generator=torch.Generator().manual_seed(seed),
        persistent_workers=False,
    )
