"""Render-speed MJCF rewrites: decimated visual meshes, cheaper render quality settings.

Camera rendering of robosuite scenes is dominated by the triangle count of the robots' visual meshes, so
visual-only meshes are swapped for quadric-decimated copies (cached on disk). Anything physics can see
(collision geoms, geoms whose mesh volume feeds body inertia) is left byte-identical. Pass `fast_render_xml`
to robosuite's `env.set_xml_processor`; robosuite applies it on every hard reset (not to the sim built in
the env's constructor, so reset once after registering it).
"""

from __future__ import annotations

import hashlib
import logging
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import fast_simplification
import numpy as np
import trimesh

from mgpp.cache import cache_root
from mgpp.fileio import atomic_write

log = logging.getLogger(__name__)

_VERSION = "1"  # bump when the decimation/output format changes, so stale cache files are not reused
_SUFFIXES = (".obj", ".stl")
# (source path, mtime_ns, size, ratio, min_faces, cache dir) -> decimated path, or None for "keep original"
_MEMO: dict[tuple, str | None] = {}


def default_cache_dir() -> Path:
    return cache_root() / "meshes"


def _compiler(root: ET.Element) -> ET.Element:
    found = root.find("compiler")
    return found if found is not None else ET.Element("compiler")


def _geom_is_visual_only(geom: ET.Element, body: ET.Element, compiler: ET.Element) -> bool:
    """True if changing this geom's mesh cannot change physics. Missing attributes take MuJoCo's defaults
    (not <default> classes), which errs towards 'physics' and so towards leaving the mesh alone."""
    if geom.get("type") != "mesh":  # a primitive fitted to the mesh would change size
        return False
    if float(geom.get("contype", 1)) != 0 or float(geom.get("conaffinity", 1)) != 0:
        return False
    if geom.get("mass") is not None and float(geom.get("mass")) == 0:
        return True
    # Mesh volume sets body inertia when the geom's group is in inertiagrouprange and the body takes its
    # inertia from geoms (inertiafromgeom="true", or "auto" with no <inertial>).
    lo, hi = (int(x) for x in compiler.get("inertiagrouprange", "0 5").split())
    from_geom = compiler.get("inertiafromgeom", "auto")
    uses_geoms = from_geom == "true" or (from_geom == "auto" and body.find("inertial") is None)
    return not (uses_geoms and lo <= int(geom.get("group", 0)) <= hi)


def _visual_only_meshes(root: ET.Element) -> set[str]:
    compiler = _compiler(root)
    textured = {m.get("name") for m in root.iter("material") if m.get("texture")}
    in_defaults = {id(e) for d in root.iter("default") for e in d.iter()}
    parent = {id(c): p for p in root.iter() for c in p}
    visual: set[str] = set()
    protected: set[str] = set()
    for el in root.iter():
        name = el.get("mesh")
        if name is None:
            continue
        # Only real geoms qualify; meshes used by defaults, flexcomps, skins etc. are never touched.
        # Textured materials need the source UVs, which the decimated copy drops.
        ok = (
            el.tag == "geom"
            and id(el) not in in_defaults
            and el.get("material") not in textured
            and _geom_is_visual_only(el, parent[id(el)], compiler)
        )
        (visual if ok else protected).add(name)
    return visual - protected


def _face_count(data: bytes, suffix: str) -> int:
    """Triangle count from raw bytes, so cache hits never need to parse the mesh."""
    n = int.from_bytes(data[80:84], "little")
    if suffix == ".stl" and len(data) == 84 + 50 * n:  # binary STL (its header may also start with "solid")
        return n
    if suffix == ".stl":
        return data.count(b"facet normal")
    return sum(len(line.split()) - 3 for line in data.splitlines() if line.startswith(b"f "))


def _decimate_file(src: Path, ratio: float, min_faces: int, cache_dir: Path) -> str | None:
    data = src.read_bytes()
    if _face_count(data, src.suffix.lower()) < min_faces:
        return None
    key = hashlib.sha1(data + f"|{ratio!r}|{_VERSION}".encode()).hexdigest()
    out = cache_dir / f"{key}.stl"
    if out.exists():
        return str(out)
    mesh = trimesh.load(str(src), force="mesh")
    # STL (and OBJ with per-corner UVs/normals) stores unshared corners; merge by position first or the
    # decimator sees a soup of disconnected triangles. The file frame is kept, so scale/refpos/refquat hold.
    mesh = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), process=True)
    points, faces = fast_simplification.simplify(mesh.vertices, mesh.faces, target_reduction=1.0 - ratio)
    if len(faces) == 0:
        raise ValueError("decimation produced no faces")
    # a cache (rebuilt if lost): atomic, so concurrent writers are safe, but not fsynced
    atomic_write(out, trimesh.Trimesh(points, faces, process=False).export(file_type="stl"), durable=False)
    return str(out)


def _cached_decimation(src: Path, ratio: float, min_faces: int, cache_dir: Path) -> str | None:
    """In-process memo over `_decimate_file`, so repeated resets cost a stat per mesh, not a re-hash."""
    try:
        st = src.stat()
        key: tuple = (str(src.resolve()), st.st_mtime_ns, st.st_size, ratio, min_faces, str(cache_dir))
    except OSError:
        key = (str(src), ratio, min_faces, str(cache_dir))
    hit = _MEMO.get(key)
    if key not in _MEMO or (hit is not None and not os.path.exists(hit)):  # new, or cache file was deleted
        try:
            _MEMO[key] = _decimate_file(src, ratio, min_faces, cache_dir)
        except Exception as e:  # any read/load/decimate failure: render the original, never crash a reset
            log.warning("decimating mesh %s failed (%r); keeping the original", src, e)
            _MEMO[key] = None
    return _MEMO[key]


def decimate_visual_meshes(
    xml: str, ratio: float = 0.1, min_faces: int = 200, cache_dir: Path | None = None
) -> str:
    """Point every visual-only mesh asset with >= min_faces triangles at a decimated copy (~ratio of the
    triangles). Meshes that fail to load or decimate keep their original file (one warning each)."""
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    root = ET.fromstring(xml)
    compiler = _compiler(root)
    meshdir = Path(compiler.get("meshdir") or compiler.get("assetdir") or "")
    visual = _visual_only_meshes(root)
    ours = cache_dir.resolve()
    for asset in root.iter("mesh"):
        file = asset.get("file")
        if asset.get("name") not in visual or not file or Path(file).suffix.lower() not in _SUFFIXES:
            continue
        src = Path(file) if Path(file).is_absolute() else meshdir / file
        if src.parent.resolve() == ours:  # already decimated (e.g. an XML saved from a decimated sim)
            continue
        new = _cached_decimation(src, ratio, min_faces, cache_dir)
        if new is not None:
            asset.set("file", new)
    return ET.tostring(root, encoding="unicode")


def render_quality_xml(xml: str) -> str:
    """No multisampling for offscreen buffers and no shadow passes: each shadow-casting light re-renders
    the scene once per camera."""
    root = ET.fromstring(xml)
    visual = root.find("visual")
    if visual is None:
        visual = ET.SubElement(root, "visual")
    quality = visual.find("quality")
    if quality is None:
        quality = ET.SubElement(visual, "quality")
    quality.set("offsamples", "0")
    for light in root.iter("light"):
        light.set("castshadow", "false")
    return ET.tostring(root, encoding="unicode")


def fast_render_xml(xml: str) -> str:
    """The xml processor for robosuite envs: decimated visual meshes plus cheap render quality."""
    return render_quality_xml(decimate_visual_meshes(xml))
