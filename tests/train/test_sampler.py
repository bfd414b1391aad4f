from __future__ import annotations

import itertools
from collections import Counter

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, Dataset

from mgpp.data.samples import Sample, SampleIndex, task_uniform_weights
from mgpp.train.sampler import StepSampler, split_draw_id, step_seed


def take(sampler: StepSampler, n: int) -> list[list[tuple[int, int]]]:
    return list(itertools.islice(iter(sampler), n))


def uniform(n: int = 50) -> torch.Tensor:
    return torch.ones(n)


def test_resume_reproduces_uninterrupted_stream():
    full = take(StepSampler(uniform(), batch_size=4, seed=3), 12)
    resumed = take(StepSampler(uniform(), batch_size=4, seed=3, start_step=7), 5)
    assert resumed == full[7:]
    assert take(StepSampler(uniform(), batch_size=4, seed=3), 12) == full  # no hidden global state
    torch.manual_seed(123)  # the global torch RNG plays no part
    assert take(StepSampler(uniform(), batch_size=4, seed=3, start_step=7), 5) == full[7:]
    other_seed = take(StepSampler(uniform(), batch_size=4, seed=4), 12)
    assert [k for b in other_seed for k, _ in b] != [k for b in full for k, _ in b]
    # steps are not copies of each other
    assert len({tuple(i for i, _ in batch) for batch in full}) == len(full)


def test_ranks_partition_the_global_batch():
    weights = torch.rand(40, generator=torch.Generator().manual_seed(0))
    world = 3
    samplers = [
        StepSampler(weights, 2, seed=9, rank=r, world_size=world, total_steps=6) for r in range(world)
    ]
    per_rank = [list(s) for s in samplers]
    assert [len(b) for b in per_rank] == [6, 6, 6] == [len(s) for s in samplers]
    for step in range(6):
        joined = [key for r in range(world) for key in per_rank[r][step]]
        assert joined == samplers[0].global_keys(step)
        ids = [d for _, d in joined]
        assert ids == list(range(step * 6, step * 6 + 6))  # unique, ordered by global position
        assert all(split_draw_id(d, world, 2) == (step, p) for p, d in enumerate(ids))
    assert all(len(b) == 2 for batches in per_rank for b in batches)


def test_draw_ids_unique_across_steps():
    s = StepSampler(uniform(5), batch_size=3, seed=0, world_size=2, rank=1, total_steps=20)
    ids = [d for batch in s for _, d in batch]
    assert len(ids) == len(set(ids)) == 60
    assert all(d >= 0 for d in ids)


def test_task_uniform_weights_balance_tasks():
    # 90 samples of task a, 10 of task b: each task should still make up about half of the draws
    samples = [Sample(f"/ep{i}.h5", "a" if i < 90 else "b", 0, 0, 1, 10) for i in range(100)]
    index = SampleIndex(samples)
    s = StepSampler(task_uniform_weights(index), batch_size=8, seed=1, total_steps=500)
    counts = Counter(samples[i].task for batch in s for i, _ in batch)
    n = sum(counts.values())
    assert n == 4000
    assert abs(counts["b"] / n - 0.5) < 0.04  # 5 sigma is ~0.04
    # within task b the ten samples are each drawn about equally (2000 / 10 = 200)
    per_b = Counter(i for batch in s for i, _ in batch if i >= 90)
    assert set(per_b) == set(range(90, 100)) and min(per_b.values()) > 120


def test_gripper_changes_are_drawn_more_often_and_tasks_stay_balanced():
    # task a: 80 samples, 8 of them close or open a gripper; task b: 20 samples, none do
    samples = [Sample(f"/a{i}.h5", "a", 0, 0, 1, 10, 0, i < 8) for i in range(80)]
    samples += [Sample(f"/b{i}.h5", "b", 0, 0, 1, 10) for i in range(20)]
    w = task_uniform_weights(SampleIndex(samples), gripper_change_weight=4.0)
    assert float(w[:80].sum()) == pytest.approx(0.5) and float(w[80:].sum()) == pytest.approx(0.5)
    assert float(w[0] / w[8]) == pytest.approx(4.0)  # a change sample is 4x as likely as a plain one
    assert float(w[:8].sum() / w[:80].sum()) == pytest.approx(32 / 104)  # 8 * 4 of 8 * 4 + 72
    plain = task_uniform_weights(SampleIndex(samples))
    assert float(plain[0]) == pytest.approx(float(plain[8]))


def test_zero_weight_never_drawn():
    w = torch.tensor([0.0, 1.0, 0.0, 3.0])
    drawn = {i for batch in StepSampler(w, 16, seed=0, total_steps=30) for i, _ in batch}
    assert drawn == {1, 3}


class KeyDataset(Dataset):
    """Returns the sample index and an 'augmentation' seeded only from the draw id."""

    def __len__(self) -> int:
        return 10

    def __getitem__(self, key: tuple[int, int]) -> torch.Tensor:
        index, draw_id = key
        noise = np.random.default_rng([7, draw_id]).random()
        return torch.tensor([float(index), noise], dtype=torch.float64)


def test_dataloader_workers_do_not_change_the_data():
    def run(workers: int, start: int) -> torch.Tensor:
        s = StepSampler(uniform(10), batch_size=3, seed=5, start_step=start, total_steps=8)
        return torch.cat(list(DataLoader(KeyDataset(), batch_sampler=s, num_workers=workers)))

    single = run(0, 0)
    assert single.shape == (24, 2)
    assert torch.equal(run(2, 0), single)
    assert torch.equal(run(2, 5), single[15:])


def test_step_seed_spreads():
    seeds = {step_seed(s, k) for s in range(4) for k in range(256)}
    assert len(seeds) == 4 * 256
    assert all(0 <= x < 2**64 for x in seeds)


def test_len_and_bad_arguments():
    assert len(StepSampler(uniform(), 2, seed=0, start_step=3, total_steps=10)) == 7
    with pytest.raises(TypeError):
        len(StepSampler(uniform(), 2, seed=0))
    with pytest.raises(ValueError, match=r"weights: expected shape \[N\].*\[2, 3\]"):
        StepSampler(torch.ones(2, 3), 2, seed=0)
    with pytest.raises(ValueError, match="weights"):
        StepSampler(torch.tensor([1.0, -1.0]), 2, seed=0)
    with pytest.raises(ValueError, match="weights"):
        StepSampler(torch.zeros(3), 2, seed=0)
    with pytest.raises(ValueError, match="batch_size"):
        StepSampler(uniform(), 0, seed=0)
    with pytest.raises(ValueError, match="rank"):
        StepSampler(uniform(), 2, seed=0, rank=2, world_size=2)
    with pytest.raises(ValueError, match="start_step"):
        StepSampler(uniform(), 2, seed=0, start_step=-1)
