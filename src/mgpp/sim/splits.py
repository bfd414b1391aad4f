"""Scene-seed splits: which seeds make demonstrations, which are for choosing, which for reporting.

A task's scene (object poses, variation) is a function of its episode seed, so a seed range is a set
of scenes. Three disjoint ranges, the same for every task:

- ``demo``: expert demonstrations, training and held-out validation folders (`mgpp collect`);
- ``dev``: closed-loop evaluation for every choice: recipes, training steps, decoding, thresholds;
- ``test``: closed-loop evaluation for the numbers a report states, never for a choice.

Every evaluation seed this project used before the splits existed (1000-1024, 2000-2024, 3000-3024)
lies in ``dev``: choices were made on them, so they cannot be test seeds.
"""

from __future__ import annotations

from mgpp.errors import UserError

SPLITS: dict[str, range] = {
    "demo": range(0, 1_000),
    "dev": range(1_000, 100_000),
    "test": range(100_000, 1_000_000),
}
EVAL_SPLITS = ("dev", "test")


def split_of(seed: int) -> str | None:
    """The split holding ``seed``, or None outside every range (negative or >= 1,000,000)."""
    for name, seeds in SPLITS.items():
        if seed in seeds:
            return name
    return None


def first_seed(split: str) -> int:
    """The seed of episode 0 when evaluating on ``split``."""
    if split not in SPLITS:
        raise UserError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    return SPLITS[split].start


def eval_split(start_seed: int, episodes: int) -> str:
    """The evaluation split of seeds start_seed .. start_seed + episodes - 1; refuses demonstration
    seeds and a range that crosses from one split into another (its numbers would mean neither)."""
    first, last = split_of(start_seed), split_of(start_seed + episodes - 1)
    if first not in EVAL_SPLITS or first != last:
        where = f"seeds {start_seed}..{start_seed + episodes - 1}"
        raise UserError(
            f"evaluation {where} are not all in one evaluation split ({_describe(EVAL_SPLITS)}); "
            f"demonstration seeds are {_describe(('demo',))}"
        )
    return first


def check_demo_seeds(start_seed: int) -> int:
    """The number of demonstration seeds from ``start_seed`` on (a collection's attempts end there);
    refuses a first seed outside the demonstration range."""
    demo = SPLITS["demo"]
    if start_seed not in demo:
        raise UserError(
            f"collect: --seed {start_seed} is not a demonstration seed ({_describe(('demo',))}); "
            f"{_describe(EVAL_SPLITS)} are kept for evaluation"
        )
    return demo.stop - start_seed


def _describe(names: tuple[str, ...]) -> str:
    return ", ".join(f"{n} {SPLITS[n].start}-{SPLITS[n].stop - 1}" for n in names)
