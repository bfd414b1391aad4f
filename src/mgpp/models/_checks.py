"""Input checks shared by the networks: one message format for a tensor of the wrong shape."""

from __future__ import annotations

from torch import Tensor


def shape_error(fn: str, name: str, want: str, t: Tensor) -> ValueError:
    """``fn: name must be want, got [shape]`` (raise it: ``raise shape_error(...)``)."""
    return ValueError(f"{fn}: {name} must be {want}, got {list(t.shape)}")
