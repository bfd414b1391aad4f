"""The six-camera rig (RLBench2 names) and a fast multi-camera renderer on MuJoCo's low-level API.

Per camera the renderer does two passes: a plain colour pass (RGB) and a segmentation pass that also
reads the depth buffer (MuJoCo's own renderer reads depth from the segmentation pass too). Asked for no
segmentation, it reads the depth buffer of the colour pass instead: the same depth to the bit, checked
on every camera of three tasks (tests/sim/test_cameras_executor.py), in half the passes. Shadows, reflections, MSAA and collision geoms are off: they cost time
and do not exist in the point clouds the agent consumes.
"""

from __future__ import annotations

import contextlib
import gc
import importlib.util
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import mujoco
import numpy as np

from mgpp.errors import UserError
from mgpp.sim.gl import gl_unavailable
from mgpp.sim.types import CAMERAS, CameraFrame

# MuJoCo cameras look along -z with +y up; OpenCV cameras look along +z with +y down.
_MJ_TO_CV = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class FixedCamera:
    """A static camera placed by position and look-at point (world frame, table top centre at z=0.8)."""

    pos: tuple[float, float, float]
    target: tuple[float, float, float]
    fovy: float  # vertical field of view, degrees


# Robots stand at x=-0.56 facing +x; robot 0 (right arm) at y=-0.25, robot 1 (left arm) at y=+0.25.
FIXED_CAMERAS: dict[str, FixedCamera] = {
    "front": FixedCamera(pos=(1.15, 0.0, 1.45), target=(-0.05, 0.0, 0.85), fovy=50.0),
    "overhead": FixedCamera(pos=(0.05, 0.0, 2.1), target=(0.0, 0.0, 0.8), fovy=55.0),
    "over_shoulder_left": FixedCamera(pos=(-0.65, 0.75, 1.75), target=(0.2, -0.1, 0.8), fovy=55.0),
    "over_shoulder_right": FixedCamera(pos=(-0.65, -0.75, 1.75), target=(0.2, 0.1, 0.8), fovy=55.0),
}
# Wrist cameras are the Pandas' own eye-in-hand cameras (robot 0 is the right arm).
WRIST_CAMERAS = {"wrist_right": "robot0_eye_in_hand", "wrist_left": "robot1_eye_in_hand"}


WORLD_UP = (0.0, 0.0, 1.0)  # mgpp's world frame is z-up (MuJoCo)


def look_at(eye: np.ndarray, target: np.ndarray, up: tuple | np.ndarray = WORLD_UP) -> np.ndarray:
    """Camera-to-world pose [4, 4] (OpenCV axes, as `extrinsics` returns) of a camera at `eye` looking
    at `target` (world z up by default)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    forward = target - eye
    if np.linalg.norm(forward) < 1e-9:
        raise ValueError("look_at: eye and target coincide")
    z = forward / np.linalg.norm(forward)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along `up`: any perpendicular right vector will do
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # image y points down
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], axis=1)
    pose[:3, 3] = eye
    return pose


def look_at_quat(pos: np.ndarray, target: np.ndarray, up: tuple | np.ndarray = WORLD_UP) -> np.ndarray:
    """MuJoCo camera orientation (quaternion wxyz) looking from pos at target: `look_at`'s rotation in
    MuJoCo's camera axes (looking along -z, y up)."""
    rot = look_at(pos, target, up)[:3, :3] @ _MJ_TO_CV  # _MJ_TO_CV is its own inverse
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rot.flatten())
    return quat


def add_fixed_cameras(worldbody: ET.Element) -> None:
    """Add the four static rig cameras to an MJCF worldbody (replacing same-named ones)."""
    for name, cam in FIXED_CAMERAS.items():
        for old in worldbody.findall(f"camera[@name='{name}']"):
            worldbody.remove(old)
        quat = look_at_quat(np.array(cam.pos), np.array(cam.target))
        ET.SubElement(
            worldbody,
            "camera",
            name=name,
            mode="fixed",
            pos=" ".join(f"{v:.6g}" for v in cam.pos),
            quat=" ".join(f"{v:.8g}" for v in quat),
            fovy=f"{cam.fovy:g}",
        )


def mujoco_camera_name(camera: str) -> str:
    """The MJCF camera name behind an RLBench2 camera name."""
    if camera in FIXED_CAMERAS:
        return camera
    if camera in WRIST_CAMERAS:
        return WRIST_CAMERAS[camera]
    raise UserError(f"unknown camera {camera!r}; cameras are {', '.join(CAMERAS)}")


def intrinsics(fovy_deg: float, width: int, height: int) -> np.ndarray:
    """Pinhole K [3, 3] of a MuJoCo camera (float32): square pixels, principal point at the image centre,
    pixel centres at +0.5."""
    f = 0.5 * height / np.tan(np.radians(fovy_deg) / 2)
    return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=np.float32)


def extrinsics(data: mujoco.MjData, cam_id: int) -> np.ndarray:
    """Camera-to-world [4,4] in OpenCV axes."""
    pose = np.eye(4)
    pose[:3, :3] = data.cam_xmat[cam_id].reshape(3, 3) @ _MJ_TO_CV
    pose[:3, 3] = data.cam_xpos[cam_id]
    return pose.astype(np.float32)


def _free_quietly(error: BaseException) -> None:
    """Free what a failed GL context left, now: mujoco's half-made GLContext (its __init__ raised) fails
    in its own __del__ on the attributes it never set, and Python would print that ("Exception ignored")
    after mgpp's one line. Its frame is held by ``error``'s traceback only."""
    hook = sys.unraisablehook
    sys.unraisablehook = lambda unraisable: None
    try:
        error.__traceback__ = None
        gc.collect()
    finally:
        sys.unraisablehook = hook


def load_triton_before_gl() -> None:
    """Import triton (if installed) before the first GL context exists.

    Mesa's llvmpipe (software EGL/OSMesa) loads its own LLVM; importing triton, which bundles another
    LLVM, after that segfaults the process. torch imports triton lazily (torch.compile, dynamo,
    torch.utils.checkpoint), so training code running next to a renderer would crash at a random later
    point. Loaded first, both coexist (~0.1 s, once).
    """
    if importlib.util.find_spec("triton") is not None:
        import triton  # noqa: F401


class CameraRenderer:
    """Renders RGB, metric depth and instance segmentation for a set of named cameras.

    geom_instance maps every geom id of the model to an instance id (0 = background); the
    segmentation images carry those instance ids.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        width: int,
        height: int,
        cameras: tuple[str, ...] | list[str],
        geom_instance: np.ndarray,  # [ngeom] int
    ):
        self.model, self.width, self.height = model, width, height
        self.cameras = list(cameras)
        self.cam_ids = {}
        for cam in self.cameras:
            cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, mujoco_camera_name(cam))
            if cam_id < 0:
                raise KeyError(f"camera {cam!r} ({mujoco_camera_name(cam)}) is not in the scene model")
            self.cam_ids[cam] = cam_id
        # segid 0 is background; segid k+1 is scene geom k, remapped per frame in _segment().
        self.geom_instance = np.asarray(geom_instance, dtype=np.int16)
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        model.vis.quality.offsamples = 0  # no MSAA
        load_triton_before_gl()
        try:
            self._gl = mujoco.GLContext(width, height)
            self._gl.make_current()
            self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        except Exception as e:  # noqa: BLE001 - the machine's OpenGL, not mgpp: every render would fail alike
            error = gl_unavailable(e)
            _free_quietly(e)
            raise error from None
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=10000)
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[0] = 0  # collision geoms
        self._opt.sitegroup[:] = 0
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._pert = mujoco.MjvPerturb()
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), np.uint8)
        self._segrgb = np.empty((height, width, 3), np.uint8)
        self._zbuf = np.empty((height, width), np.float32)
        extent = model.stat.extent
        near, far = np.float32(model.vis.map.znear * extent), np.float32(model.vis.map.zfar * extent)
        # Inverse of OpenGL's perspective depth in MuJoCo's reversed-Z mode: metric = d / (z + c).
        c = -(far + near) / (far - near)
        d = -(np.float32(2) * far * near) / (far - near)
        self._depth_c, self._depth_d = np.float64(-0.5 * c - 0.5), np.float64(-0.5 * d)

    def render(
        self, data: mujoco.MjData, cameras: list[str] | None = None, segmentation: bool = True
    ) -> dict[str, CameraFrame]:
        """RGB, depth and (``segmentation``) instance masks per camera; seg is None without it."""
        self._gl.make_current()
        out = {}
        for cam in cameras or self.cameras:
            cam_id = self.cam_ids[cam]
            self._cam.fixedcamid = cam_id
            mujoco.mjv_updateScene(
                self.model, data, self._opt, self._pert, self._cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene
            )
            flags = self._scene.flags
            flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 0
            flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 0
            mujoco.mjr_render(self._rect, self._scene, self._con)
            mujoco.mjr_readPixels(self._rgb, None if segmentation else self._zbuf, self._rect, self._con)
            if segmentation:
                flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 1
                flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
                mujoco.mjr_render(self._rect, self._scene, self._con)
                mujoco.mjr_readPixels(self._segrgb, self._zbuf, self._rect, self._con)
            depth = (self._depth_d / (self._zbuf.astype(np.float64) + self._depth_c)).astype(np.float32)
            out[cam] = CameraFrame(
                rgb=np.flipud(self._rgb).copy(),  # OpenGL rows run bottom-up
                depth=np.flipud(depth).copy(),
                seg=np.flipud(self._segment()).copy() if segmentation else None,
                intrinsics=intrinsics(self.model.cam_fovy[cam_id], self.width, self.height),
                extrinsics=extrinsics(data, cam_id),
            )
        return out

    def _segment(self) -> np.ndarray:
        seg = self._segrgb.astype(np.int32)
        segid = seg[..., 0] + (seg[..., 1] << 8) + (seg[..., 2] << 16)
        ngeom = self._scene.ngeom
        lut = np.zeros(ngeom + 1, np.int16)  # scene geom segid -> instance id
        for k in range(ngeom):
            g = self._scene.geoms[k]
            if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lut[g.segid + 1] = self.geom_instance[g.objid]
        return lut[np.clip(segid, 0, ngeom)]

    def close(self) -> None:
        if self._con is not None:
            self._gl.make_current()
            self._con.free()
            self._gl.free()
            self._con = None

    def __del__(self):
        with contextlib.suppress(Exception):  # interpreter shutdown: GL may already be gone
            self.close()
