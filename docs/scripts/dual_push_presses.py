"""Which button each arm pressed, from `mgpp eval --trace` traces of bimanual_dual_push_buttons.

    python docs/scripts/dual_push_presses.py EVAL_DIR

A step counts as a press attempt for an arm when its decoded target is below half the expert's hover
height over the nearest cap (in x, y). Each attempt is labelled by that nearest button: the arm's own named
one, the other arm's, or the unnamed third one; an episode lists the wrong kinds it pressed. Light: one
environment reset per seed, no rendering. Used for run AJ in docs/experiments.md.
"""

from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from mgpp.sim.env import BimanualEnv
from mgpp.sim.tasks.dual_push_buttons import CAP_TOP, HOVER


def main(eval_dir: Path) -> None:
    info = {e["seed"]: e for e in json.loads((eval_dir / "eval_info.json").read_text())["per_episode"]}
    env = BimanualEnv("bimanual_dual_push_buttons", resolution=16, cameras=["front"])
    episodes = Counter()
    for trace in sorted((eval_dir / "traces").glob("*.json")):
        t = json.loads(trace.read_text())
        env.reset(t["seed"], images=False)
        task = env.env
        tops = {c: task.body_pos(b.root_body) + (0, 0, CAP_TOP) for c, b in task.buttons.items()}
        mine = task.targets()  # per arm: its named button's cap top
        presses = Counter()
        for step in t["steps"]:
            for arm, other in (("right", "left"), ("left", "right")):
                target = np.asarray(step["arms"][arm]["target"])
                near = min(tops.values(), key=lambda p: np.linalg.norm(p[:2] - target[:2]))
                if target[2] > near[2] + HOVER / 2:
                    continue
                kind = (
                    "own"
                    if np.allclose(near, mine[arm])
                    else "other arm's"
                    if np.allclose(near, mine[other])
                    else "unnamed"
                )
                presses[f"{arm}: {kind}"] += 1
        ok = info[t["seed"]]["success"]
        wrong = sorted(k for k in presses if not k.endswith("own"))
        episodes["success" if ok else "failure, pressed " + (", ".join(wrong) or "own buttons only")] += 1
        print(t["seed"], "success" if ok else "failure", f"'{t['instruction']}'", dict(presses))
    for kind, n in episodes.most_common():
        print(f"{n:3d}  {kind}")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
