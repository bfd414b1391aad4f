"""`mgpp view`'s page: a viser server on localhost with the scene of one timeline step at a time and GUI
controls for what is drawn. Everything is computed before the server starts (the address is printed
once the page is ready); moving the timeline slider only swaps what is sent to the browser."""

from __future__ import annotations

import contextlib
import io
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mgpp.errors import UserError
from mgpp.geometry.voxel import CPU_VOXEL_SIZE, SCENE_BOUNDS
from mgpp.sim.types import ARMS
from mgpp.view.agent import AgentStep, AgentView, SplatSet
from mgpp.view.content import (
    ARM_COLOURS,
    OUTCOME_COLOURS,
    VIEW_CAMERA,
    camera_image,
    fused_cloud,
    gripper_glyph,
    heat_cells,
    instance_colours,
    occupied_voxels,
    voxel_side,
)
from mgpp.view.layers import LAYERS
from mgpp.view.source import ViewSource, ViewStep

POINT_SIZE = 0.006  # metres: the fused cloud's points at 128 px
TARGET_SIZE = 0.03  # metres: the disc marking a target
HEAT_DOTS_ABOVE = 1000  # a thresholded heatmap of more voxels than this is drawn as dots of half a voxel
FRUSTUM_SCALE = 0.08


@dataclass
class ViewConfig:
    data: Path | None = None  # dataset folder (an episode) ...
    episode: int = 0
    trace: Path | None = None  # ... or an `mgpp eval --trace` file (a rollout)
    checkpoint: str | None = None  # RUN or RUN/checkpoints/STEP: its Gaussians and decisions on each step
    port: int = 8080  # taken if free, else the next free one (printed); 0: any free port
    host: str = "127.0.0.1"  # localhost only unless asked
    device: str = "cpu"
    resolution: int | None = None  # camera images of a replayed trace; None: the checkpoint's training
    # images' size, else 128
    step: int = 0  # the timeline step shown first
    show: tuple[str, ...] = ()  # LAYERS to start shown ...
    hide: tuple[str, ...] = ()  # ... and hidden, whatever LAYERS says
    progress: bool = True

    def layers(self) -> dict[str, bool]:
        """Each layer's starting visibility."""
        both = sorted(set(self.show) & set(self.hide))
        if both:
            raise UserError(f"--show and --hide both name {', '.join(both)}")
        unknown = sorted((set(self.show) | set(self.hide)) - set(LAYERS))
        if unknown:
            raise UserError(f"unknown layer(s) {', '.join(unknown)}; layers are {', '.join(LAYERS)}")
        return {k: (v or k in self.show) and k not in self.hide for k, v in LAYERS.items()}


def _wxyz(quat_xyzw: np.ndarray) -> np.ndarray:
    q = np.asarray(quat_xyzw, np.float64)
    return np.array([q[3], q[0], q[1], q[2]])


def _rot_wxyz(r: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return _wxyz(Rotation.from_matrix(np.asarray(r, np.float64)).as_quat())


def _mix(colour: tuple[int, int, int], white: float) -> tuple[int, int, int]:
    return tuple(int(round(c + (255 - c) * white)) for c in colour)


class Viewer:
    """The scene of ``source`` (and of ``agent`` on it) in a viser server, one step at a time."""

    def __init__(
        self, server: Any, source: ViewSource, agent: AgentView | None, layers: dict[str, bool] | None = None
    ) -> None:
        self.server, self.source, self.agent = server, source, agent
        self.start = dict(LAYERS if layers is None else layers)
        self.voxel_size = agent.voxel_size if agent else CPU_VOXEL_SIZE
        self.bounds = agent.bounds if agent else SCENE_BOUNDS
        self.handles: dict[str, list[Any]] = {}  # group -> scene nodes of the step shown
        self.lock = threading.Lock()
        self.current = 0
        self._clouds: dict[tuple[int, bool], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        # dark: the agent's renders are on black (render.background 0), and its Gaussians of the white table
        # would be lost on white; no share button: it opens a tunnel through an outside server
        server.gui.configure_theme(dark_mode=True, show_share_button=False, control_width="large")
        server.scene.set_up_direction("+z")
        cam = server.initial_camera
        cam.position, cam.look_at, cam.up = VIEW_CAMERA["position"], VIEW_CAMERA["look_at"], VIEW_CAMERA["up"]
        cam.fov = float(np.radians(VIEW_CAMERA["fov"]))
        self._gui()
        self._static()
        self.show(0)

    def go_to(self, k: int) -> None:
        """Show timeline step ``k`` (through the slider, so the page shows where it is)."""
        if not 0 <= k < len(self.source.steps):
            raise UserError(f"--step {k}: the timeline has steps 0..{len(self.source.steps) - 1}")
        self.slider.value = k
        self.show(k)

    # ------------------------------------------------------------------------------------------- GUI
    def _gui(self) -> None:
        gui, src = self.server.gui, self.source
        roles = f"stabilizing {src.roles.get('stabilizing')}, acting {src.roles.get('acting')}"
        who = (
            ""
            if self.agent is None
            else (
                f"  \ncheckpoint: `{self.agent.checkpoint}` ({self.agent.method}, step {self.agent.train_step})"
            )
        )
        gui.add_markdown(f'**{src.title}**  \n"{src.instruction}" ({roles}){who}')
        n = len(src.steps)
        self.slider = gui.add_slider("step", 0, max(n - 1, 1), 1, 0, hint="the timeline: keyframe steps")
        buttons = gui.add_button_group("", ("previous", "next"))
        self.info = gui.add_markdown("")
        self.slider.on_update(lambda _: self.show(min(int(self.slider.value), n - 1)))

        @buttons.on_click
        def _(event: Any) -> None:
            k = self.current + (1 if event.target.value == "next" else -1)
            self.slider.value = int(np.clip(k, 0, n - 1))  # its on_update draws the step

        c: dict[str, Any] = {}
        with gui.add_folder("Scene"):
            c["points"] = gui.add_checkbox(
                "point cloud", self.start["points"], hint="all cameras' pixels back-projected"
            )
            c["point_colour"] = gui.add_dropdown(
                "colour points by", ("rgb", "instances"), initial_value="rgb"
            )
            c["crop"] = gui.add_checkbox("crop to the scene bounds", True, hint="the voxel grid's extent")
            c["voxels"] = gui.add_checkbox(
                f"occupied voxels ({self.voxel_size}^3)", self.start["voxels"], hint="the agent's input grid"
            )
            c["cameras"] = gui.add_checkbox("camera frusta", self.start["cameras"])
            c["image"] = gui.add_dropdown("camera image", ("rgb", "depth", "instances"), initial_value="rgb")
            c["targets"] = gui.add_checkbox(
                "targets" if src.kind == "rollout" else "expert targets", self.start["targets"],
                hint="the next action: position, orientation frame, gripper open (wide) or closed (narrow)",
            )  # fmt: skip
            c["now"] = gui.add_checkbox(
                "grippers now", self.start["now"], hint="where the arms are at this step"
            )
            c["path"] = gui.add_checkbox(
                "executed path" if src.kind == "rollout" else "keyframe path", self.start["path"],
                hint="every step's targets; a rollout's moves coloured by outcome (green success, red error)",
            )  # fmt: skip
        if self.agent is not None:
            a = self.agent
            with gui.add_folder("Agent"):
                has_g = any(s is not None and s.gaussians is not None for s in a.steps)
                has_wm = any(s is not None and s.follower is not None for s in a.steps)
                has_labels = any(s is not None and s.gaussians is not None and s.gaussians.labels is not None
                                 for s in a.steps)  # fmt: skip
                c["gaussians"] = gui.add_checkbox("Gaussians", self.start["gaussians"], visible=has_g)
                c["gaussian_colour"] = gui.add_dropdown(
                    "colour Gaussians by", ("rgb", "instance class") if has_labels else ("rgb",), initial_value="rgb",
                    visible=has_g, hint=", ".join(f"{k} {v}" for k, v in a.classes.items()),
                )  # fmt: skip
                c["min_opacity"] = gui.add_slider(
                    "hide Gaussians below opacity", 0.0, 1.0, 0.01, 0.0, visible=has_g,
                    hint="the faint ones (most are): what remains is what the renders are made of",
                )  # fmt: skip
                c["leader"] = gui.add_checkbox("leader's next keyframe", self.start["leader"], visible=has_wm)
                c["follower"] = gui.add_checkbox(
                    "follower's next keyframe", self.start["follower"], visible=has_wm
                )
                c["heat"] = gui.add_checkbox("translation heatmaps", self.start["heat"])
                c["threshold"] = gui.add_slider(
                    "heatmap threshold (x peak)", 0.01, 1.0, 0.01, 0.2, hint="voxels at least this x the peak"
                )
                c["decoded"] = gui.add_checkbox(
                    "decoded targets", self.start["decoded"], hint="the recommended decoding's"
                )
        self.controls = c
        redraw = ("point_colour", "crop", "image", "gaussian_colour", "min_opacity", "threshold")
        for name, handle in c.items():
            if name in redraw:
                handle.on_update(lambda _: self.show(self.current))
            else:
                handle.on_update(lambda _, name=name: self._visibility(name))

    def _visibility(self, group: str) -> None:
        with self.lock:
            on = bool(self.controls[group].value)
            for h in self.handles.get(group, []):
                h.visible = on

    def _on(self, group: str) -> bool:
        h = self.controls.get(group)
        return bool(h.value) if h is not None else False

    # --------------------------------------------------------------------------------------- drawing
    def _add(self, group: str, handle: Any) -> None:
        handle.visible = self._on(group)
        self.handles.setdefault(group, []).append(handle)

    def _static(self) -> None:
        """What every step shares: the path of targets (a rollout's moves coloured by their outcome)."""
        scene, src = self.server.scene, self.source
        for j, arm in enumerate(ARMS):
            pts = src.path[arm]
            if len(pts) >= 2:
                seg = np.stack([pts[:-1], pts[1:]], 1)
                h = scene.add_line_segments(
                    f"/path/{arm}/line", seg, _mix(ARM_COLOURS[arm], 0.45), thickness=0.003
                )
                self._add("path", h)
            if len(pts):
                h = scene.add_point_cloud(f"/path/{arm}/targets", pts.astype(np.float32), _mix(ARM_COLOURS[arm], 0.45),
                                          point_size=0.015, point_shape="circle", point_shading="flat")  # fmt: skip
                self._add("path", h)
            if src.kind != "rollout":
                continue
            moves = [(s.pos[j], s.target["pos"][j], s.outcome) for s in src.steps if s.target is not None]
            for k, (a, b, outcome) in enumerate(moves):
                kind = (
                    "success"
                    if outcome == "success"
                    else "error"
                    if outcome.startswith("executor")
                    else "moved"
                )
                h = scene.add_line_segments(f"/path/{arm}/move{k}", np.array([[a, b]], np.float32),
                                            OUTCOME_COLOURS[kind], thickness=0.004)  # fmt: skip
                self._add("path", h)
                self._add("path", scene.add_label(f"/path/{arm}/move{k}/label", str(k), position=tuple(b)))

    def _cloud(self, k: int, crop: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Step ``k``'s fused cloud (cropped to the bounds or not), computed once."""
        if (k, crop) not in self._clouds:
            self._clouds[k, crop] = fused_cloud(self.source.steps[k].cameras, self.bounds if crop else None)
        return self._clouds[k, crop]

    def _target(
        self, name: str, arm: str, pos: np.ndarray, quat: np.ndarray, open_: float, decoded: bool
    ) -> list:
        """A target's frame (with its disc as a child: removed and hidden with it), gripper glyph and label."""
        scene = self.server.scene
        colour = ARM_COLOURS[arm]
        frame = scene.add_frame(
            name, axes_length=0.05, axes_radius=0.002, wxyz=_wxyz(quat), position=tuple(pos)
        )
        scene.add_point_cloud(
            f"{name}/disc", np.zeros((1, 3), np.float32), colour, point_size=TARGET_SIZE * (0.8 if decoded else 1.0),
            point_shape="diamond" if decoded else "circle", point_shading="flat",
        )  # fmt: skip
        glyph = gripper_glyph(pos, quat, open_)
        what = f"{arm} {'decoded' if decoded else 'target'} ({'open' if open_ > 0.5 else 'closed'})"
        return [
            frame,
            scene.add_line_segments(
                f"{name}_glyph", glyph, _mix(colour, 0.55) if decoded else colour, thickness=0.004
            ),
            scene.add_label(f"{name}_label", what, position=tuple(np.asarray(pos) + [0, 0, 0.06])),
        ]

    def _splats(self, name: str, s: SplatSet) -> Any:
        rgb = s.rgb
        if self.controls["gaussian_colour"].value != "rgb" and s.labels is not None:
            rgb = instance_colours(s.labels).astype(np.float32) / 255.0
        keep = s.opacity[:, 0] >= float(self.controls["min_opacity"].value)
        return self.server.scene.add_gaussian_splats(
            name, s.centers[keep], s.covariances[keep], rgb[keep], s.opacity[keep]
        )

    def show(self, k: int) -> None:
        """Draw step ``k`` (replacing the step shown) and describe it in the step panel."""
        with self.lock:
            self._show(k)

    def _show(self, k: int) -> None:
        scene, step = self.server.scene, self.source.steps[k]
        for group in [g for g in self.handles if g != "path"]:
            for h in self.handles.pop(group):
                h.remove()
        self.current = k
        pts, rgb, ids = self._cloud(k, self._on("crop"))
        colours = (
            instance_colours(np.maximum(ids, 0))
            if self.controls["point_colour"].value == "instances"
            else rgb
        )
        self._add("points", scene.add_point_cloud("/scene/points", pts, colours, point_size=POINT_SIZE,
                                                  point_shape="square", point_shading="flat"))  # fmt: skip
        inb, inb_rgb, _ = self._cloud(k, True)
        centres, vrgb = occupied_voxels(inb, inb_rgb, self.bounds, self.voxel_size)
        self._add("voxels", scene.add_point_cloud("/scene/voxels", centres, vrgb,
                                                  point_size=voxel_side(self.bounds, self.voxel_size),
                                                  point_shape="square", point_shading="gradient"))  # fmt: skip
        kind = self.controls["image"].value
        for cam, frame in step.cameras.items():
            h, w = np.asarray(frame.depth).shape
            fy = float(frame.intrinsics[1, 1])
            ext = np.asarray(frame.extrinsics, np.float64)
            self._add("cameras", scene.add_camera_frustum(
                f"/cameras/{cam}", fov=2 * float(np.arctan(0.5 * h / fy)), aspect=w / h, scale=FRUSTUM_SCALE,
                image=camera_image(frame, kind), wxyz=_rot_wxyz(ext[:3, :3]), position=tuple(ext[:3, 3]),
                thickness=0.002, color=(60, 60, 60),
            ))  # fmt: skip
        for j, arm in enumerate(ARMS):
            now = scene.add_frame(f"/now/{arm}", axes_length=0.04, axes_radius=0.0015, wxyz=_wxyz(step.quat[j]),
                                  position=tuple(step.pos[j]))  # fmt: skip
            self._add("now", now)
            glyph = gripper_glyph(step.pos[j], step.quat[j], float(step.gripper_open[j]))
            self._add(
                "now", scene.add_line_segments(f"/now/{arm}_glyph", glyph, (235, 235, 235), thickness=0.003)
            )
            if step.target is not None:
                t = step.target
                for h in self._target(
                    f"/targets/{arm}", arm, t["pos"][j], t["quat"][j], float(t["gripper_open"][j]), False
                ):
                    self._add("targets", h)
        lines = [f"**{step.label}**" + (f": {step.outcome}" if step.outcome else ""), *step.notes]
        a = None if self.agent is None else self.agent.steps[k]
        if a is not None:
            self._show_agent(a, step, lines)
        elif self.agent is not None:
            lines.append("no next action here: nothing for the agent to decide")
        self.info.content = "  \n".join(lines)

    def _show_agent(self, a: AgentStep, step: ViewStep, lines: list[str]) -> None:
        scene = self.server.scene
        for group, splats in (("gaussians", a.gaussians), ("leader", a.leader), ("follower", a.follower)):
            if splats is not None:
                self._add(group, self._splats(f"/agent/{group}", splats))
        threshold = float(self.controls["threshold"].value)
        for j, arm in enumerate(ARMS):
            flat, probs = a.heat[arm]
            centres, colours = heat_cells(flat, probs, threshold, self.bounds, self.voxel_size)
            # a flat (unsure) heatmap passes the threshold almost everywhere: dots of half a voxel make it a
            # lattice the scene shows through, not a wall
            side = voxel_side(self.bounds, self.voxel_size) * (0.5 if len(centres) > HEAT_DOTS_ABOVE else 1.0)
            heat = scene.add_point_cloud(
                f"/agent/heat/{arm}",
                centres,
                colours,
                point_size=side,
                point_shape="square",
                point_shading="flat",
            )
            self._add("heat", heat)
            d = a.decoded
            for h in self._target(
                f"/agent/decoded/{arm}", arm, d["pos"][j], d["quat"][j], float(d["gripper_open"][j]), True
            ):
                self._add("decoded", h)
            peak = float(probs.max()) if probs.size else 0.0
            said = f"{arm}: decoded {'open' if d['gripper_open'][j] > 0.5 else 'closed'}, heatmap peak p={peak:.3f}"
            if step.target is not None:
                off = 100 * float(np.linalg.norm(d["pos"][j] - step.target["pos"][j]))
                grip = (d["gripper_open"][j] > 0.5) == (step.target["gripper_open"][j] > 0.5)
                said += f", {off:.1f} cm from the {'executed' if self.source.kind == 'rollout' else 'expert'} target"
                said += "" if grip else " (gripper differs)"
            lines.append(said)
        if a.repairs:
            lines.append(f"decoding repairs here: {', '.join(a.repairs)}")


def start_server(host: str, port: int) -> tuple[Any, str | None]:
    """A viser server on ``host``:``port``, or on the next free port when that one is taken: (server, a
    line saying so or None). Port 0 takes any free port."""
    import viser

    # viser prints a banner whatever `verbose` says: `serve` prints the one line that matters instead
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host=host, port=port, verbose=False)
    got = server.get_port()
    note = None if port in (0, got) else f"port {port} is in use; serving on port {got} instead"
    return server, note


def build(cfg: ViewConfig) -> tuple[ViewSource, AgentView | None]:
    """The timeline and, with a checkpoint, the agent's view of every step (the slow part)."""
    from mgpp.view.agent import agent_view, load_view_agent
    from mgpp.view.source import episode_source, trace_source

    if (cfg.data is None) == (cfg.trace is None):
        raise UserError("give one source: --data DIR (an episode) or --trace FILE (a rollout)")
    loaded = None if cfg.checkpoint is None else load_view_agent(cfg.checkpoint, cfg.device)
    if cfg.data is not None:
        size, bounds, classes = (
            (CPU_VOXEL_SIZE, SCENE_BOUNDS, None)
            if loaded is None
            else (
                loaded.agent.cfg.inputs.voxel_size,
                loaded.agent.cfg.inputs.bounds,
                loaded.agent.cfg.classes,
            )
        )
        source = episode_source(cfg.data, cfg.episode, size, bounds, classes)
    else:
        resolution = cfg.resolution or (loaded.resolution if loaded is not None else None) or 128
        source = trace_source(cfg.trace, resolution, cfg.progress)
    return source, None if loaded is None else agent_view(loaded, source, cfg.progress)


def serve(cfg: ViewConfig, until: Callable[[], bool] | None = None) -> int:
    """Build the view, start the server, print its address and serve until Ctrl-C (or ``until()``)."""
    layers = cfg.layers()  # a bad name is refused before anything is built
    source, agent = build(cfg)
    if not 0 <= cfg.step < len(source.steps):
        raise UserError(f"--step {cfg.step}: the timeline has steps 0..{len(source.steps) - 1}")
    server, note = start_server(cfg.host, cfg.port)
    try:
        Viewer(server, source, agent, layers).go_to(cfg.step)
        if note:
            print(f"mgpp view: {note}", flush=True)
        shown = "localhost" if cfg.host in ("127.0.0.1", "localhost") else cfg.host
        print(
            f"mgpp view: http://{shown}:{server.get_port()} ({len(source.steps)} steps; Ctrl-C to stop)",
            flush=True,
        )
        while until is None or not until():
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        with contextlib.redirect_stdout(io.StringIO()):
            server.stop()
    return 0
