"""Visual-mesh decimation must cut render triangles while leaving physics bit-identical."""

from __future__ import annotations

import logging
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np
import pytest

from mgpp.sim import meshes

MESH_GEOM = mujoco.mjtGeom.mjGEOM_MESH


@pytest.fixture(scope="module")
def env():
    import robosuite

    env = robosuite.make(
        "TwoArmLift",
        robots=["Panda", "Panda"],
        env_configuration="parallel",
        has_renderer=False,
        has_offscreen_renderer=False,
        use_camera_obs=False,
    )
    yield env
    env.close()


@pytest.fixture(scope="module")
def scene_xml(env) -> str:
    return env.model.get_xml()  # what robosuite hands to its xml processors


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("mgpp_cache") / "meshes"  # the layout under $MGPP_CACHE_DIR


@pytest.fixture(scope="module")
def fast_xml(scene_xml: str, cache: Path) -> str:
    meshes._MEMO.clear()
    return meshes.render_quality_xml(meshes.decimate_visual_meshes(scene_xml, cache_dir=cache))


def _mesh_files(xml: str) -> dict[str, str]:
    return {m.get("name"): m.get("file") for m in ET.fromstring(xml).iter("mesh")}


def _mesh_ids(model: mujoco.MjModel, group: int) -> list[int]:
    used = (model.geom_type == MESH_GEOM) & (model.geom_group == group)
    return sorted({int(i) for i in model.geom_dataid[used]})


def test_visual_triangles_drop_physics_identical(scene_xml: str, fast_xml: str) -> None:
    before = mujoco.MjModel.from_xml_string(scene_xml)
    after = mujoco.MjModel.from_xml_string(fast_xml)
    visual, collision = _mesh_ids(before, 1), _mesh_ids(before, 0)
    assert visual and collision and not set(visual) & set(collision)

    n0, n1 = int(before.mesh_facenum[visual].sum()), int(after.mesh_facenum[visual].sum())
    print(f"visual triangles: {n0} -> {n1} ({n1 / n0:.1%}) over {len(visual)} meshes")
    assert n1 <= 0.2 * n0

    np.testing.assert_array_equal(before.mesh_facenum[collision], after.mesh_facenum[collision])
    np.testing.assert_array_equal(before.mesh_vertnum[collision], after.mesh_vertnum[collision])
    for field in ("body_mass", "body_inertia", "body_ipos", "body_iquat", "geom_size"):
        a, b = getattr(before, field), getattr(after, field)
        if field == "geom_size":  # visual mesh geoms get a new bounding size; everything else must match
            keep = [g for g in range(before.ngeom) if before.geom_dataid[g] not in visual]
            a, b = a[keep], b[keep]
        np.testing.assert_array_equal(a, b, err_msg=field)

    # Collision meshes keep their original files.
    old, new = _mesh_files(scene_xml), _mesh_files(fast_xml)
    assert all(old[before.mesh(i).name] == new[before.mesh(i).name] for i in collision)

    # Same dynamics: step both with identical random controls.
    rng = np.random.default_rng(0)
    d0, d1 = mujoco.MjData(before), mujoco.MjData(after)
    for _ in range(200):
        d0.ctrl[:] = d1.ctrl[:] = rng.uniform(-1, 1, before.nu)
        mujoco.mj_step(before, d0)
        mujoco.mj_step(after, d1)
    np.testing.assert_array_equal(d0.qpos, d1.qpos)


def test_cache_reused_and_deterministic(scene_xml: str, fast_xml: str, cache: Path, tmp_path: Path) -> None:
    files = sorted(cache.glob("*.stl"))
    assert files and not list(cache.glob("*.tmp"))
    mtimes = [f.stat().st_mtime_ns for f in files]

    meshes._MEMO.clear()  # a fresh process: must hit the disk cache, not rewrite it
    again = meshes.render_quality_xml(meshes.decimate_visual_meshes(scene_xml, cache_dir=cache))
    assert again == fast_xml
    assert sorted(cache.glob("*.stl")) == files
    assert [f.stat().st_mtime_ns for f in files] == mtimes

    other = tmp_path / "other"
    meshes.decimate_visual_meshes(scene_xml, cache_dir=other)
    assert [f.read_bytes() for f in files] == [(other / f.name).read_bytes() for f in files]


def test_env_xml_processor(env, cache: Path, fast_xml: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MGPP_CACHE_DIR", str(cache.parent))
    n_files = len(list(cache.iterdir()))
    env.set_xml_processor(meshes.fast_render_xml)
    env.reset()  # hard reset: robosuite rebuilds the sim through its processors
    expected = mujoco.MjModel.from_xml_string(fast_xml)
    np.testing.assert_array_equal(env.sim.model._model.mesh_facenum, expected.mesh_facenum)
    assert len(list(cache.iterdir())) == n_files  # served from the cache


def _small_scene(file: str, second_geom: str = "") -> str:
    return f"""<mujoco><asset><mesh name="m" file="{file}"/></asset><worldbody><body>
      <inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>
      <geom type="mesh" mesh="m" contype="0" conaffinity="0" group="1"/>{second_geom}
    </body></worldbody></mujoco>"""


def _mesh_file(xml: str) -> str:
    return _mesh_files(xml)["m"]


def _big_visual_file(scene_xml: str) -> str:
    model = mujoco.MjModel.from_xml_string(scene_xml)
    biggest = max(_mesh_ids(model, 1), key=lambda i: model.mesh_facenum[i])
    return _mesh_files(scene_xml)[model.mesh(biggest).name]


def test_shared_and_mass_bearing_meshes_untouched(scene_xml: str, tmp_path: Path) -> None:
    src = _big_visual_file(scene_xml)
    assert _mesh_file(meshes.decimate_visual_meshes(_small_scene(src), cache_dir=tmp_path)) != src
    shared = '<geom type="mesh" mesh="m" group="0"/>'  # same mesh also collides
    assert _mesh_file(meshes.decimate_visual_meshes(_small_scene(src, shared), cache_dir=tmp_path)) == src
    # Non-colliding but in inertiagrouprange of a body without <inertial>: its volume sets the body mass.
    xml = f"""<mujoco><asset><mesh name="m" file="{src}"/></asset><worldbody><body>
      <geom type="mesh" mesh="m" contype="0" conaffinity="0" group="0"/></body></worldbody></mujoco>"""
    assert _mesh_file(meshes.decimate_visual_meshes(xml, cache_dir=tmp_path)) == src


def test_broken_mesh_warns_not_raises(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    bad = tmp_path / "bad.obj"
    bad.write_text("f 1 2 3\n" * 500)  # enough "faces" to pass min_faces, but no vertices to load
    missing = str(tmp_path / "missing.stl")
    with caplog.at_level(logging.WARNING, logger="mgpp.sim.meshes"):
        for _ in range(2):  # the in-process memo keeps it to one warning per file
            for file in (str(bad), missing):
                out = meshes.decimate_visual_meshes(_small_scene(file), cache_dir=tmp_path / "c")
                assert _mesh_file(out) == file
    assert len(caplog.records) == 2, [r.getMessage() for r in caplog.records]
    print(*(r.getMessage() for r in caplog.records), sep="\n")


def test_render_quality_xml() -> None:
    xml = '<mujoco><worldbody><light castshadow="true"/><body><light/></body></worldbody></mujoco>'
    out = meshes.render_quality_xml(xml)
    model = mujoco.MjModel.from_xml_string(out)
    assert model.vis.quality.offsamples == 0
    assert not model.light_castshadow.any()
    kept = meshes.render_quality_xml('<mujoco><visual><quality shadowsize="1024"/></visual></mujoco>')
    assert mujoco.MjModel.from_xml_string(kept).vis.quality.shadowsize == 1024
    assert 'offsamples="0"' in kept
