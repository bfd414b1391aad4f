"""`mgpp collect --ray` on a local Ray cluster: the dataset a local collection stores, also when a worker is
killed mid-attempt (its attempt rerun, nothing lost or stored twice)."""

from __future__ import annotations

import os
import signal
import threading
import time

from mgpp.data.collect import CollectConfig, collect
from mgpp.data.dataset import validate_dataset
from mgpp.sim.types import CAMERAS

# the settings of conftest's tiny_dataset, the local collection compared with
TASK, EPISODES, RES = "bimanual_lift_tray", 2, 32


def test_a_ray_collection_stores_the_local_dataset_also_when_a_worker_is_killed_mid_attempt(
    ray_cluster, ray_workers, tiny_dataset, same_datasets, tmp_path
):
    """tiny_dataset is the local collection (this process, no Ray) of the same settings."""
    out = tmp_path / "ds"
    cfg = CollectConfig(TASK, EPISODES, out, resolution=RES, cameras=CAMERAS, progress=False, ray=ray_cluster)
    done: list = []
    run = threading.Thread(target=lambda: done.append(collect(cfg)))  # the writer; this thread kills
    run.start()
    title = f"ray::collect {TASK}".encode()  # a worker's process title while it runs an attempt
    killed, deadline = None, time.time() + 300
    while killed is None and run.is_alive() and time.time() < deadline:
        workers = ray_workers(title, simulating=True)  # its env made: in the attempt
        if workers:
            os.kill(workers[0], signal.SIGKILL)
            killed = workers[0]
        time.sleep(0.05)
    run.join(timeout=600)
    assert killed is not None, "no collection task to kill appeared"
    assert done, "the collection raised (its traceback is above)"
    assert validate_dataset(out) == []
    same_datasets(tiny_dataset, out)
    collect(cfg)  # a rerun finds its episodes: nothing is attempted again
    same_datasets(tiny_dataset, out)
