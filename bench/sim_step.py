"""Simulation per keyframe step and per control step: robosuite's `env.step` against `FastControl`.

Both paths run in this one process, interleaved episode by episode (so a slow spell of the host hits
both), on each task's scripted expert from the same seeds, with no rendering: exactly the executor's
work in `mgpp eval` and `mgpp collect`. The trajectories are equal to the bit
(tests/sim/test_control.py); this reports the time only, and the raw physics (`mj_step1` + `mj_step2`
25 times, what a control step cannot go below).

.venv/bin/python bench/sim_step.py [--task bimanual_lift_tray bimanual_put_bottle_in_fridge] [--seeds 3]
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np

from _machine import machine
from mgpp.sim.env import BimanualEnv
from mgpp.sim.experts import run_expert


def expert_seconds(env: BimanualEnv, seed: int) -> tuple[float, int, int]:
    """(seconds, control steps, keyframe steps) of one expert episode, images off."""
    env.reset(seed, images=False)
    t = time.perf_counter()
    run = run_expert(env)
    seconds = time.perf_counter() - t
    return seconds, sum(r.control_steps for r in run.results), len(run.results)


def physics_seconds(env: BimanualEnv, control_steps: int = 200) -> float:
    """Seconds per control step of MuJoCo alone (25 substeps of step1 + step2, controls held)."""
    m, d = env.env.sim.model._model, env.env.sim.data._data
    substeps = int(env.env.control_timestep / env.env.model_timestep)
    t = time.perf_counter()
    for _ in range(control_steps * substeps):
        mujoco.mj_step1(m, d)
        mujoco.mj_step2(m, d)
    return (time.perf_counter() - t) / control_steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", nargs="+", default=["bimanual_lift_tray", "bimanual_put_bottle_in_fridge"])
    ap.add_argument("--seeds", type=int, default=3, help="expert episodes per path and task (seeds 0..N-1)")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    print(
        f"{'task':32s} {'path':10s} {'s/keyframe step':>16s} {'ms/control step':>16s} {'speed-up':>9s}"
        f" {'physics ms/ctrl':>16s}"
    )
    for task in args.task:
        envs = {
            name: BimanualEnv(task, cameras=[], fast_control=name == "fast") for name in ("robosuite", "fast")
        }
        for env in envs.values():
            expert_seconds(env, 999)  # warm-up: numba's compiled OSC law, first-touch allocations
        totals = {name: np.zeros(3) for name in envs}
        for seed in range(args.seeds):
            for name, env in envs.items():  # interleaved: both paths see the same host
                totals[name] += expert_seconds(env, seed)
        physics = physics_seconds(envs["fast"])
        per_ctrl = {name: s / c for name, (s, c, _) in totals.items()}
        for name, (seconds, ctrl, keys) in totals.items():
            ratio = per_ctrl["robosuite"] / per_ctrl[name]
            print(
                f"{task:32s} {name:10s} {seconds / keys:16.3f} {1000 * seconds / ctrl:16.2f} {ratio:8.2f}x"
                f" {1000 * physics:16.2f}"
            )
        for env in envs.values():
            env.close()


if __name__ == "__main__":
    main()
