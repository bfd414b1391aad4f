"""The virtual environment with LeRobot's own LeRobotDataset that tests/data/lerobot/test_roundtrip.py loads
an export with: ``.venv-lerobot`` at the repository root, built once (``make lerobot-venv``, or the first
test that needs it) and kept while lerobot_requirements.txt and mgpp's environment stay the same.

lerobot 0.4.4 pins torch<2.11 against mgpp's 2.15; a second torch from PyPI brings several GB of CUDA
libraries. So the packages of lerobot_requirements.txt are installed with --no-deps into a venv of its
own whose path also holds mgpp's site-packages (a .pth file, after its own): lerobot's dataset code runs
on mgpp's torch 2.15. torchcodec, LeRobot's default decoder, loads FFmpeg's shared libraries by their
usual names; the PyAV wheel ships FFmpeg 7.1 under hashed names, so ``ffmpeg-libs/`` links the usual
names to those (put first on LD_LIBRARY_PATH by `check_env`).

Run as a script to build it: ``python tests/data/lerobot/lerobot_env.py``; it prints why when it cannot.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
VENV = ROOT / ".venv-lerobot"
REQUIREMENTS = Path(__file__).with_name("lerobot_requirements.txt")
FFMPEG_LIBS = {"avutil": 59, "avcodec": 61, "avformat": 61, "avdevice": 61, "avfilter": 10, "swscale": 8}
FFMPEG_LIBS |= {"swresample": 5}  # FFmpeg 7.1's major versions (av 15.1's wheel)
SMOKE = "import torchcodec.decoders, lerobot.datasets.lerobot_dataset"


def _site(venv: Path) -> Path:
    return venv / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"


def _key() -> str:
    """What the venv depends on: the pins, and the mgpp environment it sits over."""
    return REQUIREMENTS.read_text() + f"\nover {sysconfig.get_paths()['purelib']} ({sys.version})\n"


def check_env(venv: Path = VENV) -> dict[str, str]:
    """The environment to run the venv's python in: torchcodec finds FFmpeg, no Hub access, one thread."""
    libs = f"{venv / 'ffmpeg-libs'}:{_site(venv) / 'av.libs'}"
    env = {**os.environ, "LD_LIBRARY_PATH": libs, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    env.pop("PYTHONPATH", None)  # the .pth file puts mgpp's packages behind lerobot's
    return env


def _last_line(text: str) -> str:
    lines = [x for x in text.strip().splitlines() if x.strip()]
    return lines[-1].strip() if lines else "no output"


def ensure(venv: Path = VENV) -> tuple[Path | None, str | None]:
    """(the venv's python, None) once it is built; (None, why) when it cannot be built here."""
    python, stamp = venv / "bin" / "python", venv / ".built"
    if stamp.is_file() and stamp.read_text() == _key() and python.exists():
        return python, None
    shutil.rmtree(venv, ignore_errors=True)
    made = subprocess.run([sys.executable, "-m", "venv", str(venv)], capture_output=True, text=True)
    if made.returncode != 0:
        return None, f"python -m venv failed: {_last_line(made.stderr)}"
    pip = [
        str(python),
        "-m",
        "pip",
        "install",
        "-q",
        "--no-cache-dir",
        "--no-deps",
        "--disable-pip-version-check",
    ]
    try:
        done = subprocess.run([*pip, "-r", str(REQUIREMENTS)], capture_output=True, text=True, timeout=900)
    except subprocess.TimeoutExpired:
        return None, "pip install of lerobot_requirements.txt took over 15 min"
    if done.returncode != 0:
        return None, f"pip install -r {REQUIREMENTS.name} failed: {_last_line(done.stderr)}"
    # only now (pip done) mgpp's packages join the path: pip never sees them as this venv's to replace
    (_site(venv) / "_mgpp_venv.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    links = venv / "ffmpeg-libs"
    links.mkdir()
    for name, major in FFMPEG_LIBS.items():
        found = sorted((_site(venv) / "av.libs").glob(f"lib{name}-*.so.{major}.*"))
        if not found:
            return None, f"the av wheel has no lib{name}.so.{major} (FFmpeg 7.1) for torchcodec"
        (links / f"lib{name}.so.{major}").symlink_to(found[0])
    smoke = subprocess.run([str(python), "-c", SMOKE], capture_output=True, text=True, env=check_env(venv))
    if smoke.returncode != 0:
        return None, f"lerobot or torchcodec does not import: {_last_line(smoke.stderr)}"
    stamp.write_text(_key())
    return python, None


if __name__ == "__main__":
    python, why = ensure()
    print(f"LeRobot check venv: {python}" if python else f"LeRobot check venv not built: {why}")
    sys.exit(0 if python else 1)
