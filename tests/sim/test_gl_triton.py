"""A process that renders can still use torch features that import triton (torch.compile, dynamo)."""

import subprocess
import sys

SCRIPT = """
from mgpp.sim.gl import select_gl_backend
select_gl_backend()
from mgpp.sim.env import BimanualEnv
env = BimanualEnv("bimanual_lift_tray", resolution=32, cameras=["front"])
obs = env.reset(seed=0)
assert obs.cameras["front"].rgb.mean() > 0
import torch._dynamo  # imports triton when it is installed: this segfaulted after EGL came up
print("ok")
"""


def test_triton_import_after_rendering_does_not_crash():
    res = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, f"exit {res.returncode}: {res.stderr[-1500:]}"
    assert res.stdout.strip().endswith("ok")
