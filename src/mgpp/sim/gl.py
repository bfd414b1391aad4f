"""Pick a headless OpenGL backend for MuJoCo before mujoco is imported.

EGL (Mesa llvmpipe on CPU machines, the driver on GPU machines) is preferred; OSMesa is the fallback.
An explicit ``MUJOCO_GL`` wins. Probing runs in a child process because a failed EGL initialisation can
leave the current process unable to try another backend.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys

from mgpp.errors import UserError

_PROBE = "from mujoco.rendering.classic import gl_context as g; c = g.GLContext(8, 8); c.make_current()"


def _works(backend: str) -> bool:
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
    try:
        done = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return done.returncode == 0


def gl_setting_problem() -> str | None:
    """Why an explicit MUJOCO_GL cannot work (a value mujoco refuses, with a traceback, as it is imported),
    or None. Read without importing mujoco; the values are mujoco's own list."""
    value = os.environ.get("MUJOCO_GL", "").lower().strip()
    valid = ["", "disable", "disabled", "off", "false", "0", "enable", "enabled", "on", "true", "1", "glfw"]
    valid += {"Linux": ["glx", "egl", "osmesa"], "Windows": ["wgl"], "Darwin": ["cgl"]}.get(
        platform.system(), []
    )
    if value in valid:
        return None
    return (
        f"environment variable MUJOCO_GL={os.environ['MUJOCO_GL']!r} is not a rendering backend mujoco knows "
        f"(headless: egl or osmesa); unset it and mgpp picks one"
    )


def gl_unavailable(error: BaseException) -> UserError:
    """The one-line error for an OpenGL context mujoco could not make with this process's MUJOCO_GL: the
    machine's setup (a backend asked for that is not installed, no GL at all), not a bug in mgpp."""
    backend = os.environ.get("MUJOCO_GL", "")
    reason = f"{type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}".rstrip(": ")
    return UserError(
        f"MUJOCO_GL={backend}: mujoco cannot make an OpenGL context with it here ({reason}); unset MUJOCO_GL "
        "and mgpp picks one that works, or install it (EGL: libegl1, OSMesa: libosmesa6); "
        "`python -m mgpp.sim.gl` checks"
    )


def select_gl_backend() -> str:
    """Set MUJOCO_GL/PYOPENGL_PLATFORM (once per process tree) and return the backend name."""
    chosen = os.environ.get("MUJOCO_GL")
    if not chosen:
        chosen = next((b for b in ("egl", "osmesa") if _works(b)), "egl")
        os.environ["MUJOCO_GL"] = chosen
    os.environ.setdefault("PYOPENGL_PLATFORM", chosen)
    return chosen


if __name__ == "__main__":  # `python -m mgpp.sim.gl`: the install-time check the Makefile runs
    backend = select_gl_backend()
    if not _works(backend):
        sys.exit(f"mgpp: headless rendering with MUJOCO_GL={backend} failed; install Mesa EGL or libosmesa6")
    print(f"mgpp: headless rendering works with MUJOCO_GL={backend}")
