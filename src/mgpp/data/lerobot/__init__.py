"""LeRobotDataset (codebase v3.0) interoperability: `export_lerobot` writes a dataset folder of ours as
one LeRobot reads, `import_lerobot` reads such a folder back into our episode store.

The layout follows LeRobot's v3 format (``meta/info.json``, ``meta/tasks.parquet``, ``meta/episodes/``,
``meta/stats.json``, ``data/chunk-*/file-*.parquet``, ``videos/<key>/chunk-*/file-*.mp4``), one data file
and one video per camera per episode. `layout` names the features and files, `video` encodes and decodes
the camera videos with imageio-ffmpeg's ffmpeg.
"""

from mgpp.data.lerobot.export import export_lerobot
from mgpp.data.lerobot.importer import import_lerobot

__all__ = ["export_lerobot", "import_lerobot"]
