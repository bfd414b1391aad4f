"""Scene-seed splits: disjoint ranges, evaluation refuses demonstration seeds and mixed ranges, and
collection refuses evaluation seeds before the simulator starts."""

import pytest

from mgpp.data.collect import CollectConfig, collect
from mgpp.errors import UserError
from mgpp.sim.splits import SPLITS, check_demo_seeds, eval_split, first_seed, split_of


def test_splits_are_disjoint_and_cover_every_past_evaluation_seed_as_dev():
    names = list(SPLITS)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            assert not set(SPLITS[a]) & set(SPLITS[b]), (a, b)
    assert [split_of(s) for s in (0, 500, 999, 1000, 2024, 3024, 99_999, 100_000, 10**6)] == [
        "demo", "demo", "demo", "dev", "dev", "dev", "dev", "test", None]  # fmt: skip
    assert first_seed("dev") == 1000 and first_seed("test") == 100_000


def test_eval_split_refuses_demo_seeds_and_ranges_across_splits():
    assert eval_split(1000, 25) == "dev" and eval_split(100_000, 50) == "test"
    with pytest.raises(UserError, match="demonstration seeds are demo 0-999"):
        eval_split(990, 25)
    with pytest.raises(UserError, match="not all in one evaluation split"):
        eval_split(99_990, 25)  # 15 dev seeds, 10 test seeds: a number that means neither


def test_collect_refuses_evaluation_seeds_at_once(tmp_path):
    assert check_demo_seeds(990) == 10  # a collection from 990 may try 10 seeds
    with pytest.raises(UserError, match="--seed 1000 is not a demonstration seed"):
        collect(CollectConfig("bimanual_lift_tray", 1, tmp_path / "d", seed=1000))
    assert not (tmp_path / "d").exists()  # refused before the folder or the simulator exists
