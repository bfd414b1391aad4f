"""`python -m mgpp.render.build`: compile the C++ CPU rasterizer now (make runs this at install)."""

from __future__ import annotations

import logging
import os

from mgpp.render import cpu_backend


def main() -> int:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if os.environ.get("MGPP_RENDER_NO_CPP"):
        print("MGPP_RENDER_NO_CPP is set: not building the C++ rasterizer")
        return 0
    try:
        cpu_backend.load()
        print(f"C++ CPU rasterizer ready: {cpu_backend.build_dir()}")
    except RuntimeError as exc:  # a missing compiler must not fail the install: the torch backend works
        print(f"{exc}; the pure-PyTorch rasterizer will be used")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
