"""mgpp.sim.rope: the cable-plugin rope compiles, weighs what it should, holds a curl, and its stiffness acts."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import replace

import mujoco
import numpy as np
import pytest

from mgpp.sim.rope import (
    RopeSpec,
    add_rope_model_elements,
    build_rope,
    chain_points,
    planar_qpos,
    rope_qpos_indices,
)

SPEC = RopeSpec(segments=12, bend=3e4, twist=1e5)


def compile_on_plane(spec: RopeSpec) -> tuple[mujoco.MjModel, mujoco.MjData]:
    root = ET.fromstring(
        '<mujoco><compiler inertiagrouprange="0 0"/><option timestep="0.002"/>'
        '<worldbody><geom type="plane" size="1 1 0.1"/></worldbody></mujoco>'
    )
    root.find("worldbody").append(build_rope(spec, (0.0, 0.0, spec.radius)))
    add_rope_model_elements(root, spec)
    model = mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))
    return model, mujoco.MjData(model)


def body_xy(model, data, name: str) -> np.ndarray:
    return np.array(data.xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)][:2])


def lay_curled(spec, model, data) -> np.ndarray:
    headings = np.linspace(0.0, 1.5 * np.pi, spec.segments)  # three quarters of a circle, 5 cm radius
    data.qpos[rope_qpos_indices(model, spec)] = planar_qpos(spec, (0.0, 0.0, spec.radius), headings)
    mujoco.mj_forward(model, data)
    return headings


def test_rope_compiles_with_the_plugin_and_its_mass_counts_collision_geoms_only():
    model, _ = compile_on_plane(SPEC)
    assert model.nplugin == 1
    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, SPEC.root_body)
    capsules = SPEC.segments * np.pi * SPEC.radius**2 * (SPEC.segment_length + 4 / 3 * SPEC.radius)
    blocks = 2 * (2 * SPEC.end_half) ** 3
    expected = capsules * SPEC.density + blocks * SPEC.end_density
    assert model.body_subtreemass[root] == pytest.approx(expected, rel=1e-3)  # visual twins add nothing


def test_planar_shape_puts_the_joints_where_chain_points_says():
    model, data = compile_on_plane(SPEC)
    headings = lay_curled(SPEC, model, data)
    points = chain_points(SPEC, (0.0, 0.0), headings)
    for k in range(SPEC.segments):
        np.testing.assert_allclose(body_xy(model, data, SPEC.body(k)), points[k], atol=1e-9)
    np.testing.assert_allclose(body_xy(model, data, SPEC.head_block), points[0], atol=1e-9)
    np.testing.assert_allclose(body_xy(model, data, SPEC.tail_block), points[-1], atol=1e-9)


def settle(spec: RopeSpec, seconds: float = 2.0) -> tuple[float, bool]:
    """How far the tail moved after laying the rope curled and letting it settle, and whether it stayed finite."""
    model, data = compile_on_plane(spec)
    lay_curled(spec, model, data)
    start = body_xy(model, data, spec.tail_block)
    for _ in range(int(seconds / model.opt.timestep)):
        mujoco.mj_step(model, data)
    stable = data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == 0 and np.isfinite(data.qpos).all()
    return float(np.linalg.norm(body_xy(model, data, spec.tail_block) - start)), stable


def test_a_soft_rope_keeps_its_curl_and_a_stiff_one_springs_straight():
    soft, soft_stable = settle(SPEC)
    stiff, stiff_stable = settle(replace(SPEC, bend=3e6))
    assert soft_stable and stiff_stable
    assert soft < 0.02  # friction holds the curl (9 mm measured): the plugin's rest shape is straight
    assert stiff > 0.08  # the plugin's bending stiffness acts: the curl opens (15 cm measured)


def test_too_stiff_a_rope_is_unstable_at_robosuites_timestep(tmp_path, monkeypatch):
    # Why RopeSpec.bend stays far below 1e7 Pa: at 2 ms the chain's light segments blow up.
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning to MUJOCO_LOG.TXT in the working folder
    _, stable = settle(replace(SPEC, bend=1e7), seconds=0.1)
    assert not stable
