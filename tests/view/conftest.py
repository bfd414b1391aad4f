"""A tiny checkpoint (untrained: the tiny agent's init, saved as training saves it) and a trace of one real
closed-loop episode of it (`mgpp.eval.rollout.run_episode` writes it, as `mgpp eval --trace` does)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

TASK = "bimanual_lift_tray"


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory, tiny_config) -> Path:
    from mgpp.models.modeling_mgpp import MGPPAgent
    from mgpp.train.checkpoint import save_checkpoint

    cfg = tiny_config("mgpp")
    run = tmp_path_factory.mktemp("view_ckpt") / "run"
    full = {"agent": cfg.to_dict(), "train": {}, "dataset": {"resolution": 32, "tasks": {}}}
    save_checkpoint(run, 0, MGPPAgent(cfg), None, full)
    return run


@pytest.fixture(scope="session")
def tiny_trace(tmp_path_factory, tiny_checkpoint) -> Path:
    from mgpp.eval.rollout import load_agent, run_episode
    from mgpp.models.language import LanguageEncoder
    from mgpp.sim.env import BimanualEnv

    agent, _, _, _ = load_agent(tiny_checkpoint)
    language = LanguageEncoder.from_config(agent.cfg.language, "cpu")
    env = BimanualEnv(TASK, resolution=32)
    path = tmp_path_factory.mktemp("view_trace") / "traces" / f"{TASK}_000_seed1000.json"
    try:
        run_episode(agent, language, env, seed=1000, index=0, max_steps=3, trace_path=path)
    finally:
        env.close()
    assert json.loads(path.read_text())["steps"], "the episode took no step"
    return path
