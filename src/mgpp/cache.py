"""Where mgpp keeps files it can rebuild (decimated meshes, compiled kernels): $MGPP_CACHE_DIR or ~/.cache/mgpp."""

from __future__ import annotations

import os
from pathlib import Path


def cache_root() -> Path:
    root = os.environ.get("MGPP_CACHE_DIR")
    return Path(root) if root else Path.home() / ".cache" / "mgpp"
