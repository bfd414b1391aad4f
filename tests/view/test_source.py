"""The viewer's timeline: a stored episode's keyframe steps, and a trace replayed from its seed."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mgpp.data.dataset import episode_path
from mgpp.data.episode import read_episode
from mgpp.data.samples import action_keyframes, keyframe_action
from mgpp.errors import UserError
from mgpp.geometry.voxel import CPU_VOXEL_SIZE, SCENE_BOUNDS
from mgpp.sim.types import ARMS, CAMERAS
from mgpp.view.source import episode_source, read_trace, trace_source


def test_an_episode_steps_from_the_start_through_each_action_keyframe_towards_the_next(tiny_dataset):
    src = episode_source(tiny_dataset, 1, CPU_VOXEL_SIZE, SCENE_BOUNDS)
    rec = read_episode(episode_path(tiny_dataset, 1), load_images=False)
    keys = [int(k) for k in action_keyframes(rec)]
    assert [s.label for s in src.steps] == ["start"] + [f"keyframe {k}" for k in keys]
    for step, nxt in zip(src.steps[:-1], keys, strict=True):  # each step's target: the next keyframe's action
        expert = keyframe_action(rec, nxt)
        assert np.allclose(step.target["pos"], expert["pos"]) and np.allclose(
            step.target["quat"], expert["quat"]
        )
        assert sorted(step.cameras) == sorted(CAMERAS) and step.cameras["front"].seg is not None
    assert src.steps[-1].target is None and src.steps[-1].sample is None
    assert np.allclose(src.steps[1].pos, rec.dense["eef_pos"][keys[0]])  # where the arms are at a keyframe
    assert np.allclose(src.path["left"], [keyframe_action(rec, k)["pos"][ARMS.index("left")] for k in keys])
    batch = src.steps[0].sample()  # the sample a checkpoint reads: the training layout, collated
    assert batch["obs"]["front"]["rgb"].shape == (1, 32, 32, 3)
    assert np.allclose(batch["action"]["pos"][0].numpy(), src.steps[0].target["pos"])


def test_an_unknown_episode_is_one_line(tiny_dataset):
    with pytest.raises(UserError, match=r"manifest.json: no episode 7 \(2 listed\)"):
        episode_source(tiny_dataset, 7, CPU_VOXEL_SIZE, SCENE_BOUNDS)


def test_a_trace_replays_from_its_seed_to_the_recorded_states_and_outcomes(tiny_trace):
    trace = json.loads(tiny_trace.read_text())
    src = trace_source(tiny_trace, resolution=32, progress=False)
    assert src.kind == "rollout" and src.task == trace["task"]
    assert len(src.steps) == len(trace["steps"]) + 1 and src.steps[-1].label == "end"
    for step, recorded in zip(src.steps, trace["steps"], strict=False):
        for j, arm in enumerate(ARMS):  # the replay is where the evaluation was (the trace rounds to 0.1 mm)
            assert np.allclose(step.pos[j], recorded["arms"][arm]["from"], atol=2e-4)
            assert np.allclose(step.target["pos"][j], recorded["arms"][arm]["target"])
        assert not any("left the recorded rollout" in n for n in step.notes)
        if recorded["error"]:
            assert step.outcome == f"executor: {recorded['error']}"
    assert step.cameras["wrist_left"].rgb.shape == (32, 32, 3)
    batch = src.steps[0].sample()
    assert batch["stabilizing_arm"] == [src.roles["stabilizing"]] and batch["action"]["pos"].shape == (
        1,
        2,
        3,
    )


@pytest.mark.parametrize(
    "content, said",
    [
        ("{not json", "not a readable JSON file"),
        ("[1, 2]", "expected a JSON object, got list"),
        ('{"task": "bimanual_lift_tray", "seed": 3}', "missing ['instruction', 'steps']"),
        (
            '{"task": "t", "seed": 3, "instruction": "", "steps": [{"arms": {"right": {}}}]}',
            "step 0: the right arm",
        ),
    ],
)
def test_a_damaged_trace_is_one_line_naming_the_file(tmp_path, content, said):
    path = tmp_path / "t.json"
    path.write_text(content)
    with pytest.raises(UserError) as e:
        read_trace(path)
    assert str(path) in str(e.value) and said in str(e.value) and "\n" not in str(e.value)
