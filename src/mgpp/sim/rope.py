"""A deformable rope for robosuite scenes: MuJoCo's cable plugin (`mujoco.elasticity.cable`), written out.

MuJoCo's `<composite type="cable">` expands into a chain of capsule bodies joined by ball joints, each
body carrying the plugin instance that adds bending and twisting stiffness. We write that chain body by
body instead of using `<composite>`, for two reasons: every collision capsule needs a visual twin in
group 1 (our cameras draw group 1, not the collision group 0), and each end carries a block a gripper
can pinch. robosuite's model merge drops `<extension>`, so `add_rope_model_elements` puts the plugin
declaration (and the contact exclusions) into the final MJCF root.

Frames: the chain lies along the root body's local +x; body k's origin is the joint between segment
k-1 and k. The head block (a welded child body) sits at the root body's origin, the tail block at the
far end of the last segment.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np

from mgpp.sim.mjcf import fmt, solid

PLUGIN = "mujoco.elasticity.cable"


@dataclass(frozen=True)
class RopeSpec:
    name: str = "rope"  # body-name prefix and plugin instance name
    segments: int = 15  # capsule bodies in the chain
    segment_length: float = 0.02  # m: >= 2 radii, so neighbours' caps only touch when sharply bent
    radius: float = 0.01  # m: a 2 cm thick rope
    density: float = 300.0  # kg/m^3 (~30 g for 30 cm)
    bend: float = 1e7  # Pa, the plugin's bending (Young's) modulus; 1e8 goes unstable at 2 ms steps
    twist: float = 1e6  # Pa, the plugin's twisting (shear) modulus
    damping: float = 0.002  # N m s/rad on each ball joint: kills the chain's ringing after a drag
    friction: tuple[float, float, float] = (1.0, 0.005, 0.0001)  # sliding, torsional, rolling
    end_half: float = 0.015  # m, half side of the cube at each end (what the grippers pinch)
    end_density: float = 400.0  # kg/m^3 (~11 g): heavy ends keep the rope lying where it is put
    rgba: tuple[float, float, float, float] = (0.85, 0.65, 0.25, 1.0)
    end_rgba: tuple[float, float, float, float] = (0.2, 0.35, 0.85, 1.0)

    @property
    def length(self) -> float:
        return self.segments * self.segment_length

    def body(self, k: int) -> str:
        return f"{self.name}_seg{k}"

    @property
    def root_body(self) -> str:
        return self.body(0)

    @property
    def head_body(self) -> str:
        return self.body(0)

    @property
    def tail_body(self) -> str:
        return self.body(self.segments - 1)

    @property
    def head_block(self) -> str:
        return f"{self.name}_head"

    @property
    def tail_block(self) -> str:
        return f"{self.name}_tail"

    @property
    def free_joint(self) -> str:
        return f"{self.name}_free"

    def joint(self, k: int) -> str:
        """The ball joint between segment k-1 and k (k >= 1)."""
        return f"{self.name}_ball{k}"

    @property
    def block_lift(self) -> float:
        """Block centre height above the rope axis: both then rest on the table."""
        return self.end_half - self.radius


def build_rope(spec: RopeSpec, pos) -> ET.Element:
    """The rope's root body (with the whole chain inside), its head at `pos`, lying along world +x."""
    capsule_quat = (0.707107, 0, -0.707107, 0)  # capsule axis (local z) onto the chain's x
    half = spec.segment_length / 2
    root = parent = None
    segments = []
    for k in range(spec.segments):
        body = ET.Element("body", name=spec.body(k), pos=fmt(pos if k == 0 else (spec.segment_length, 0, 0)))
        if k == 0:
            ET.SubElement(body, "freejoint", name=spec.free_joint)
        else:
            ET.SubElement(body, "joint", name=spec.joint(k), type="ball", damping=f"{spec.damping:g}")
        collision = dict(density=spec.density, friction=spec.friction)
        solid(
            body,
            spec.body(k),
            "capsule",
            (spec.radius, half),
            (half, 0, 0),
            spec.rgba,
            capsule_quat,
            **collision,
        )
        ET.SubElement(body, "plugin", instance=spec.name)
        if parent is None:
            root = body
        else:
            parent.append(body)
        parent = body
        segments.append(body)
    # The end blocks go in last: the cable plugin wants the chain's bodies numbered consecutively, and
    # MuJoCo numbers bodies in depth-first order of the tree.
    for tag, body in (("head", segments[0]), ("tail", segments[-1])):
        x = 0.0 if tag == "head" else spec.segment_length
        block = ET.SubElement(body, "body", name=f"{spec.name}_{tag}", pos=fmt((x, 0, spec.block_lift)))
        collision = dict(density=spec.end_density, friction=spec.friction)
        solid(block, f"{spec.name}_{tag}", "box", [spec.end_half] * 3, (0, 0, 0), spec.end_rgba, **collision)
    return root


def add_rope_model_elements(root: ET.Element, spec: RopeSpec) -> None:
    """Into the final MJCF root: the plugin instance with the rope's moduli, and contact exclusions.

    Neighbours (and next-but-one neighbours, whose caps meet when the rope bends sharply) do not collide:
    they overlap at the joints by construction.
    """
    extension = root.find("extension")
    if extension is None:
        extension = ET.Element("extension")
        root.insert(0, extension)
    plugin = next((p for p in extension.findall("plugin") if p.get("plugin") == PLUGIN), None)
    if plugin is None:
        plugin = ET.SubElement(extension, "plugin", plugin=PLUGIN)
    instance = ET.SubElement(plugin, "instance", name=spec.name)
    for key, value in (("twist", spec.twist), ("bend", spec.bend), ("vmax", 0)):
        ET.SubElement(instance, "config", key=key, value=f"{value:g}")
    contact = root.find("contact")
    if contact is None:
        contact = ET.SubElement(root, "contact")
    for gap in (1, 2):
        for k in range(spec.segments - gap):
            ET.SubElement(contact, "exclude", body1=spec.body(k), body2=spec.body(k + gap))


def planar_qpos(spec: RopeSpec, head_xyz, headings) -> np.ndarray:
    """qpos of the rope lying flat: head at `head_xyz`, segment k pointing along world yaw `headings[k]`.

    Returns [7 + 4 * (segments - 1)]: the free joint (pos, wxyz quat), then each ball joint's wxyz quat.
    """
    headings = np.asarray(headings, float)
    assert headings.shape == (spec.segments,)
    turns = np.diff(headings)

    def zquat(angle: float) -> list[float]:
        return [np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)]

    parts = [np.asarray(head_xyz, float), zquat(headings[0])]
    parts += [zquat(t) for t in turns]
    return np.concatenate([np.ravel(p) for p in parts])


def chain_points(spec: RopeSpec, head_xy, headings) -> np.ndarray:
    """[segments + 1, 2] world xy of the joints (head first, tail end last) for a planar shape."""
    headings = np.asarray(headings, float)
    steps = spec.segment_length * np.stack([np.cos(headings), np.sin(headings)], axis=1)
    return np.asarray(head_xy, float) + np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])


def rope_qpos_indices(model, spec: RopeSpec) -> np.ndarray:
    """The rope's slots in qpos (free joint first, then the ball joints in chain order)."""
    import mujoco

    idx = []
    for name in [spec.free_joint] + [spec.joint(k) for k in range(1, spec.segments)]:
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        start = int(model.jnt_qposadr[jid])
        idx.extend(range(start, start + (7 if name == spec.free_joint else 4)))
    return np.array(idx)


def rope_dof_indices(model, spec: RopeSpec) -> np.ndarray:
    import mujoco

    idx = []
    for name in [spec.free_joint] + [spec.joint(k) for k in range(1, spec.segments)]:
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        start = int(model.jnt_dofadr[jid])
        idx.extend(range(start, start + (6 if name == spec.free_joint else 3)))
    return np.array(idx)
