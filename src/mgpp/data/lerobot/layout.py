"""What a LeRobot v3 dataset of ours holds, and where: feature names, file paths, the state and action
vectors, the statistics LeRobot normalizes with.

One LeRobot frame is one 20 Hz control step. Feature names follow LeRobot's conventions where it has
one: ``observation.state`` (both arms' proprioception), ``action`` (the command after the frame),
``observation.images.<camera>`` (RGB video). What LeRobot has no convention for is named outside
``observation.``/``action``, so LeRobot's policy factory (which turns every ``observation.*`` feature
into a policy input) leaves it alone: ``depth.<camera>`` (float32 metres, exact), ``mask.<camera>``
(int16 instance ids, exact), ``camera.<camera>.intrinsics`` / ``.extrinsics`` (per frame: the wrist
cameras move) and ``mgpp.sim_state`` (the MuJoCo state, float64).
"""

from __future__ import annotations

import numpy as np

from mgpp.data.episode import EpisodeRecord
from mgpp.sim.types import ARMS

CODEBASE_VERSION = "v3.0"  # LeRobot's dataset format version (LeRobotDataset reads v3.x)
FPS = 20  # the simulator's control rate (mgpp.sim.scene: control_freq)
ROBOT_TYPE = "bimanual_panda"
CHUNKS_SIZE = 1000  # files per chunk folder (LeRobot's default)
DATA_FILES_SIZE_IN_MB, VIDEO_FILES_SIZE_IN_MB = 100, 200  # LeRobot's defaults; we write one file per episode
INFO = "meta/info.json"
STATS = "meta/stats.json"
TASKS = "meta/tasks.parquet"
EPISODES = "meta/episodes/chunk-000/file-000.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
MGPP_FORMAT = 1  # version of what info.json's "mgpp" section and the mgpp/ episode columns hold

STATE_KEY, ACTION_KEY = "observation.state", "action"
# per arm, in ARMS order: (dense field, its width, the names of its components)
STATE_PARTS = (
    ("joint_pos", 7, [f"joint_{i}" for i in range(7)]),
    ("joint_vel", 7, [f"joint_{i}_vel" for i in range(7)]),
    ("eef_pos", 3, ["eef_x", "eef_y", "eef_z"]),
    ("eef_quat", 4, ["eef_qx", "eef_qy", "eef_qz", "eef_qw"]),
    ("gripper_open", 1, ["gripper_open"]),
    ("finger_joints", 2, ["finger_0", "finger_1"]),
)
ACTION_NAMES = ["target_x", "target_y", "target_z", "target_qx", "target_qy", "target_qz", "target_qw"]
ACTION_NAMES = [*ACTION_NAMES, "gripper_open"]
DEFAULT_FEATURES = {  # every LeRobot dataset has these
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's stats.json quantiles: q01 ... q99


def image_key(camera: str) -> str:
    return f"observation.images.{camera}"


def depth_key(camera: str) -> str:
    return f"depth.{camera}"


def mask_key(camera: str) -> str:
    return f"mask.{camera}"


def intrinsics_key(camera: str) -> str:
    return f"camera.{camera}.intrinsics"


def extrinsics_key(camera: str) -> str:
    return f"camera.{camera}.extrinsics"


SIM_STATE_KEY = "mgpp.sim_state"


def chunk_file(episode_index: int) -> tuple[int, int]:
    """(chunk_index, file_index) of an episode's data file and videos: one file per episode."""
    return divmod(int(episode_index), CHUNKS_SIZE)


def data_path(episode_index: int) -> str:
    c, f = chunk_file(episode_index)
    return DATA_PATH.format(chunk_index=c, file_index=f)


def video_path(episode_index: int, camera: str) -> str:
    c, f = chunk_file(episode_index)
    return VIDEO_PATH.format(video_key=image_key(camera), chunk_index=c, file_index=f)


def state_names() -> list[str]:
    return [f"{arm}_{n}" for arm in ARMS for _, _, names in STATE_PARTS for n in names]


def action_names() -> list[str]:
    return [f"{arm}_{n}" for arm in ARMS for n in ACTION_NAMES]


def features(cameras: list[str], resolution: int, sim_state_size: int, video_info: dict) -> dict:
    """info.json's "features" of a dataset with these cameras (square images of side ``resolution``)."""
    r = int(resolution)
    out: dict[str, dict] = {
        STATE_KEY: {"dtype": "float32", "shape": [len(state_names())], "names": state_names()},
        ACTION_KEY: {"dtype": "float32", "shape": [len(action_names())], "names": action_names()},
    }
    for cam in cameras:
        out[image_key(cam)] = {
            "dtype": "video",
            "shape": [r, r, 3],
            "names": ["height", "width", "channels"],
            "info": video_info,
        }
    for cam in cameras:
        out[depth_key(cam)] = {"dtype": "float32", "shape": [r, r], "names": ["height", "width"]}
        out[mask_key(cam)] = {"dtype": "int16", "shape": [r, r], "names": ["height", "width"]}
        out[intrinsics_key(cam)] = {"dtype": "float32", "shape": [3, 3], "names": ["rows", "columns"]}
        out[extrinsics_key(cam)] = {"dtype": "float32", "shape": [4, 4], "names": ["rows", "columns"]}
    if sim_state_size:  # a record without simulator states has none to carry
        out[SIM_STATE_KEY] = {"dtype": "float64", "shape": [int(sim_state_size)], "names": None}
    return {**out, **DEFAULT_FEATURES}


def pack_state(dense: dict[str, np.ndarray]) -> np.ndarray:
    """[T, 48] float32: per arm (right, left) joint positions, joint velocities, end-effector position and
    quaternion (xyzw), gripper command (1 open), finger joints; all float32 as stored, so it is exact."""
    t = len(dense["joint_pos"])
    cols = [dense[k][:, j].reshape(t, -1) for j in range(len(ARMS)) for k, _, _ in STATE_PARTS]
    return np.concatenate(cols, axis=1).astype(np.float32)


def unpack_state(state: np.ndarray) -> dict[str, np.ndarray]:
    """The dense fields (all but sim_state) of a [T, 48] ``observation.state``; inverse of `pack_state`."""
    state = np.asarray(state, np.float32)
    t, k, parts = len(state), 0, {}
    for j in range(len(ARMS)):
        for name, width, _ in STATE_PARTS:
            parts.setdefault(name, [None] * len(ARMS))[j] = state[:, k : k + width]
            k += width
    shapes = {"gripper_open": (t, 2)}
    return {
        name: np.stack(arms, axis=1).reshape(shapes.get(name, (t, 2, -1))) for name, arms in parts.items()
    }


def commanded_actions(rec: EpisodeRecord) -> np.ndarray:
    """[T, 16] float32: what was commanded after each frame, per arm (right, left) the target pose of the
    expert (or replayed) move in progress, position and quaternion (xyzw), and the gripper command.

    Control tick s takes the simulator from step s-1 to step s; the action of frame t is tick t+1's: the
    first waypoint that ended at or after step t+1 (the keyframe executor drives the arm toward it along
    a straight line, at most 1.2 cm and 4 degrees a tick) and the gripper command the executor held in
    that tick, which the next frame's gripper state records. The last frame repeats the action before it.
    """
    t, w = rec.num_control_steps, rec.waypoints
    grip = rec.dense["gripper_open"].astype(np.float32)  # [T, 2]
    ticks = np.arange(1, max(t, 2))  # a one-frame episode: its action is the first move's (or a hold)
    steps = np.minimum(ticks, t - 1)
    if len(w["reached_step"]) == 0:  # no move was made: hold the pose
        pos, quat = rec.dense["eef_pos"][steps], rec.dense["eef_quat"][steps]
    else:
        move = np.minimum(np.searchsorted(w["reached_step"], ticks, side="left"), len(w["reached_step"]) - 1)
        pos, quat = w["arm_pos"][move], w["arm_quat"][move]
    per_tick = np.concatenate([pos, quat, grip[steps][:, :, None]], axis=2)  # [max(T-1, 1), 2, 8]
    per_frame = np.concatenate([per_tick, per_tick[-1:]], axis=0)[:t]
    return per_frame.reshape(t, -1).astype(np.float32)


def feature_stats(values: np.ndarray, axis: int | tuple[int, ...] = 0) -> dict[str, np.ndarray]:
    """LeRobot's per-feature statistics (min, max, mean, std, count, q01 ... q99) over ``axis``."""
    v = np.asarray(values, np.float64)
    n = v.shape[0]
    out = {
        "min": v.min(axis=axis),
        "max": v.max(axis=axis),
        "mean": v.mean(axis=axis),
        "std": v.std(axis=axis),
        "count": np.array([n]),
    }
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(v, q, axis=axis)
    return out


def image_stats(rgb: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel statistics of [T, H, W, 3] uint8 frames in LeRobot's shape ([3, 1, 1], values in [0, 1])."""
    s = feature_stats(np.asarray(rgb, np.float64) / 255.0, axis=(0, 1, 2))
    return {k: v if k == "count" else v.reshape(3, 1, 1) for k, v in s.items()}


def aggregate_stats(per_episode: list[dict[str, dict[str, list]]]) -> dict[str, dict[str, list]]:
    """Dataset statistics from the episodes': min and max of theirs, means and variances pooled by frame
    count, quantiles averaged by frame count (LeRobot aggregates quantiles the same way)."""
    out: dict[str, dict[str, list]] = {}
    for key in per_episode[0] if per_episode else []:
        eps = [{k: np.asarray(v, np.float64) for k, v in e[key].items()} for e in per_episode]
        counts = np.array([float(e["count"][0]) for e in eps])
        total = counts.sum()
        shape = (-1,) + (1,) * eps[0]["mean"].ndim
        w = (counts / total).reshape(shape)
        means = np.stack([e["mean"] for e in eps])
        mean = (w * means).sum(0)
        var = (w * (np.stack([e["std"] for e in eps]) ** 2 + (means - mean) ** 2)).sum(0)
        agg = {
            "min": np.min([e["min"] for e in eps], axis=0),
            "max": np.max([e["max"] for e in eps], axis=0),
            "mean": mean,
            "std": np.sqrt(var),
            "count": np.array([int(total)]),
        }
        for q in [k for k in eps[0] if k.startswith("q")]:
            agg[q] = (w * np.stack([e[q] for e in eps])).sum(0)
        out[key] = {k: v.tolist() for k, v in agg.items()}
    return out
