"""Small MJCF builders for task parts written as XML (where robosuite's object classes do not reach).

Every solid part is two geoms: `<name>_col`, the collision geom in group 0, which our cameras do not draw,
and `<name>_vis`, its visual twin in group 1, which collides with nothing and adds no mass (robosuite's
compiler sets inertiagrouprange to "0 0").
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np

GRIPPY = (2.0, 0.02, 0.0001)  # sliding, torsional, rolling: a handle bar that stays in a Panda's pinch
# (at robosuite's default a round bar crept out of the fingers while a lid hung on it)


def fmt(values) -> str:
    """MJCF's space-separated numbers."""
    if isinstance(values, str):
        return values
    if isinstance(values, int | float):
        return f"{float(values):.6g}"
    return " ".join(f"{float(v):.6g}" for v in values)


def solid(parent: ET.Element, name: str, kind: str, size, pos=(0, 0, 0), rgba="0.5 0.5 0.5 1", quat=None,
          **collision) -> None:  # fmt: skip
    """A collision geom and its visual twin; `collision` (density=..., friction=...) goes on the first."""
    shape = dict(type=kind, size=fmt(size), pos=fmt(pos))
    if quat is not None:
        shape["quat"] = fmt(quat)
    extra = {key: fmt(value) for key, value in collision.items()}
    ET.SubElement(parent, "geom", name=f"{name}_col", group="0", rgba="0 0 0 0", **shape, **extra)
    ET.SubElement(parent, "geom", name=f"{name}_vis", rgba=fmt(rgba), contype="0", conaffinity="0", group="1",
                  **shape)  # fmt: skip


def solid_box(parent: ET.Element, name: str, half, pos, rgba, **collision) -> None:
    """`solid` for a box of half-extents `half` at `pos`."""
    solid(parent, name, "box", half, pos, rgba, **collision)


def marker_square(worldbody: ET.Element, name: str, half: float, rgba: str, z: float) -> None:
    """A flat visual-only square (a target area) at height `z`, on a free body named `name`.

    The free joint puts its pose in qpos, so saved sim states carry where a reset put it; gravity
    compensation keeps it still; visual geoms add no inertia here (robosuite's inertiagrouprange), and a
    free body needs some, hence the explicit inertial. Its geom is `<name>_geom`, its joint `<name>_joint`.
    """
    body = ET.SubElement(worldbody, "body", name=name, pos=f"0 0 {z}", gravcomp="1")
    ET.SubElement(body, "freejoint", name=f"{name}_joint")
    ET.SubElement(body, "inertial", pos="0 0 0", mass="0.01", diaginertia="1e-5 1e-5 1e-5")
    ET.SubElement(body, "geom", name=f"{name}_geom", type="box", size=fmt((half, half, 0.0005)), pos="0 0 0.001",
                  rgba=fmt(rgba), contype="0", conaffinity="0", group="1")  # fmt: skip


def about_hinge(hinge, x: float, z: float, y: float, angle: float) -> np.ndarray:
    """World position of the point (x, y, z) of a body hinged about +y at `hinge`, turned by `angle` (rad).

    (x, z) are in the hinge's frame at angle 0; a positive angle turns x toward -z (MuJoCo's right-hand
    rotation about +y).
    """
    c, s = np.cos(angle), np.sin(angle)
    return np.asarray(hinge, dtype=float) + np.array((c * x + s * z, y, -s * x + c * z))


def swivel_bar(parent: ET.Element, name: str, pos, radius: float, half_length: float, rgba,
               damping: float) -> ET.Element:  # fmt: skip
    """A round handle bar along y on a swivel (a hinge about its own axis) at `pos` in `parent`'s frame.

    A top-down pinch on it keeps its hand's orientation while `parent` turns about an axis parallel to the
    bar (a lid, a door): the bar turns in its swivel, not in the fingers. Round, because a square bar rolls
    over its corners inside the pinch and pries the fingers open. Returns the bar's body.
    """
    body = ET.SubElement(parent, "body", name=name, pos=fmt(pos))
    ET.SubElement(body, "joint", name=f"{name}_swivel", type="hinge", axis="0 1 0", damping=fmt(damping))
    capsule_along_y = (0.707107, 0.707107, 0, 0)
    size = (radius, half_length - radius)
    solid(body, name, "capsule", size, rgba=rgba, quat=capsule_along_y, density=500.0, friction=GRIPPY)
    return body
