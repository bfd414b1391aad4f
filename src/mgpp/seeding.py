"""Seeds derived from (seed, step): every random draw of training is a pure function of where it happens,
so a resumed run repeats an uninterrupted one exactly."""

from __future__ import annotations

MASK64 = (1 << 64) - 1


def _splitmix64(x: int) -> int:
    # SplitMix64 finalizer: a bijection on 64-bit ints that scatters nearby inputs across the range
    x = (x + 0x9E3779B97F4A7C15) & MASK64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & MASK64
    return x ^ (x >> 31)


def step_seed(seed: int, step: int) -> int:
    """64-bit generator seed of global step `step`; distinct (seed, step) pairs give unrelated streams."""
    return _splitmix64(_splitmix64(seed & MASK64) ^ (step & MASK64))
