"""Run by .venv-lerobot's python (lerobot_env.py): open an `mgpp export` with LeRobot's own LeRobotDataset,
read every frame through it, and print a JSON report for test_lerobot_roundtrip.py to judge.

Usage: python lerobot_check.py EXPORT_DIR RGB_NPZ (the frames LeRobot decoded, [index, H, W, 3] uint8 per video)
"""

import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from lerobot.datasets.lerobot_dataset import LeRobotDataset


def main(root: Path, rgb_out: Path) -> dict:
    ds = LeRobotDataset("mgpp/export", root=root, video_backend="torchcodec")
    tables = [pq.read_table(p) for p in sorted((root / "data").glob("*/*.parquet"))]
    rows = {k: np.concatenate([np.asarray(t[k].to_pylist()) for t in tables]) for k in tables[0].column_names}
    report = {
        "len": len(ds),
        "num_episodes": ds.num_episodes,
        "fps": ds.fps,
        "video_keys": ds.meta.video_keys,
        "features": sorted(ds.features),
        "tasks": sorted(ds.meta.tasks.index),
        "episode_lengths": [int(e["length"]) for e in ds.meta.episodes],
        "keyframes": [list(e["keyframe_indices"]) for e in ds.meta.episodes],
        "stats_keys": sorted(ds.meta.stats) if ds.meta.stats else [],
        "shapes": {},
        "mismatch": {},  # feature -> frames whose values differ from the Parquet files'
    }
    rgb: dict[str, list] = {key: [None] * len(ds) for key in ds.meta.video_keys}
    for i in range(len(ds)):
        item = ds[i]
        index = int(item["index"])
        if i == 0:
            report["shapes"] = {k: list(v.shape) for k, v in item.items() if hasattr(v, "shape")}
            report["item_keys"] = sorted(item)
            report["task_of_first"] = item["task"]
        for key in rows:  # in the dtype LeRobot hands it out in (float64 lists become float32 tensors)
            got = np.asarray(item[key])
            if not np.array_equal(got, rows[key][index].astype(got.dtype)):
                report["mismatch"].setdefault(key, []).append(index)
        for key in ds.meta.video_keys:
            frame = (item[key].numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8)
            rgb[key][index] = frame
    np.savez(rgb_out, **{k: np.stack(v) for k, v in rgb.items()})
    return report


if __name__ == "__main__":
    print(json.dumps(main(Path(sys.argv[1]), Path(sys.argv[2]))))
