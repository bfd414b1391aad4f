"""Shared by the bench scripts: a one-line description of the machine the figures came from."""

import os
import platform


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    gl = os.environ.get("MUJOCO_GL", "?")
    return f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, MUJOCO_GL={gl}"
