"""The viewer's scene, read back from its viser nodes (no browser): a rollout's moves per step coloured by
outcome, the timeline moving the targets, and the layer checkboxes hiding what they name."""

from __future__ import annotations

import json

import numpy as np

from mgpp.sim.types import ARMS
from mgpp.view.content import OUTCOME_COLOURS
from mgpp.view.server import Viewer, start_server
from mgpp.view.source import trace_source


def test_a_rollout_is_drawn_move_by_move_coloured_by_outcome_and_layers_hide(tiny_trace):
    trace = json.loads(tiny_trace.read_text())
    src = trace_source(tiny_trace, resolution=32, progress=False)
    server, note = start_server("127.0.0.1", 0)
    assert note is None
    try:
        viewer = Viewer(server, src, None)
        moves = {
            h.name: h for h in viewer.handles["path"] if "/move" in h.name and not h.name.endswith("label")
        }
        assert len(moves) == len(ARMS) * len(trace["steps"])
        for k, recorded in enumerate(trace["steps"]):
            kind = "error" if recorded["error"] else "success" if recorded["success"] else "moved"
            for j, arm in enumerate(ARMS):
                h = moves[f"/path/{arm}/move{k}"]
                assert np.allclose(
                    h.points[0], [src.steps[k].pos[j], recorded["arms"][arm]["target"]], atol=1e-4
                )
                assert (np.asarray(h.colors) == OUTCOME_COLOURS[kind]).all()
        last = len(src.steps) - 1
        viewer.go_to(0)
        right = next(h for h in viewer.handles["targets"] if h.name == "/targets/right")
        assert np.allclose(right.position, src.steps[0].target["pos"][0], atol=1e-6)
        viewer.go_to(last)  # the scene after the last action: no next target to draw
        assert not viewer.handles.get("targets") and viewer.slider.value == last
        assert f"after {last} of the trace's {len(trace['steps'])} steps" in viewer.info.content
        viewer.controls["path"].value = False
        viewer._visibility("path")
        assert viewer.handles["path"] and not any(h.visible for h in viewer.handles["path"])
    finally:
        server.stop()
