"""Camera videos: encoded and decoded by the ffmpeg binary imageio-ffmpeg ships (no system FFmpeg).

The codec is LeRobot's default, AV1 by SVT-AV1 in yuv420p with a keyframe every 2 frames (quick seeks)
at CRF 30, which LeRobot's decoders (torchcodec, PyAV) read. It is lossy: RGB comes back within the
tolerance `RGB_TOLERANCE` states, measured on our renders (tests/data/test_lerobot.py checks it).
Depth and instance masks never go through a video; they are exact arrays in the Parquet files.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np

from mgpp.fileio import fsync_file

CODEC, ENCODER, PIX_FMT, GOP = "av1", "libsvtav1", "yuv420p", 2
DEFAULT_CRF = 30  # LeRobot's default quality; lower is closer to the original and larger
# What the codec keeps of our renders at DEFAULT_CRF, per camera video: the mean absolute error of a channel
# value (of 255) and the share of values off by more than 32. Measured on lift_tray demos: 1.9-2.7 and
# 0.2-0.7% at 128x128 (wrist cameras the most off), 2.5-3.4 and 0.3-1.9% at 32x32.
RGB_TOLERANCE = {"mean_abs": 4.0, "share_over_32": 0.03}


def _ffmpeg() -> str:
    import imageio_ffmpeg

    return imageio_ffmpeg.get_ffmpeg_exe()


def _threads() -> int:
    """The cores this process may run on: ffmpeg and SVT-AV1 otherwise start a thread per machine core."""
    return max(1, len(os.sched_getaffinity(0)))


def video_info(resolution: int, fps: int) -> dict:
    """The "info" LeRobot keeps with a video feature in info.json (what its own writer records)."""
    return {
        "video.height": int(resolution),
        "video.width": int(resolution),
        "video.codec": CODEC,
        "video.pix_fmt": PIX_FMT,
        "video.is_depth_map": False,
        "video.fps": int(fps),
        "video.channels": 3,
        "has_audio": False,
    }


def encode(path: Path, frames: np.ndarray, fps: int, crf: int = DEFAULT_CRF) -> None:
    """Write ``frames`` ([T, H, W, 3] uint8) as an mp4 at ``path``, atomically (a kill leaves a .tmp)."""
    frames = np.ascontiguousarray(frames, np.uint8)
    t, h, w, _ = frames.shape
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    n = _threads()
    cmd = [_ffmpeg(), "-hide_banner", "-loglevel", "error", "-nostdin", "-y", "-threads", str(n)]
    cmd += ["-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}", "-r", str(fps), "-i", "pipe:0"]
    cmd += ["-c:v", ENCODER, "-pix_fmt", PIX_FMT, "-g", str(GOP), "-crf", str(crf), "-preset", "12"]
    cmd += ["-svtav1-params", f"lp={n}", "-an", "-f", "mp4", str(tmp)]
    try:
        done = subprocess.run(cmd, input=frames.tobytes(), capture_output=True)
        if done.returncode != 0:
            said = done.stderr.decode(errors="replace").strip().splitlines()
            raise RuntimeError(f"ffmpeg could not encode {path} ({said[-1] if said else done.returncode})")
        fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def decode(path: Path, resolution: int) -> np.ndarray:
    """Every frame of the video at ``path`` as [T, H, W, 3] uint8 RGB (square frames of ``resolution``)."""
    cmd = [_ffmpeg(), "-hide_banner", "-loglevel", "error", "-nostdin", "-threads", str(_threads())]
    cmd += ["-i", str(path), "-f", "rawvideo", "-pix_fmt", "rgb24", "-fps_mode", "passthrough", "pipe:1"]
    done = subprocess.run(cmd, capture_output=True)
    if done.returncode != 0:
        said = done.stderr.decode(errors="replace").strip().splitlines()
        raise ValueError(
            f"cannot decode the video ({said[-1] if said else f'ffmpeg exit {done.returncode}'})"
        )
    frame = resolution * resolution * 3
    if len(done.stdout) % frame:
        raise ValueError(f"decoded {len(done.stdout)} bytes, not whole {resolution}x{resolution} RGB frames")
    return np.frombuffer(done.stdout, np.uint8).reshape(-1, resolution, resolution, 3)
