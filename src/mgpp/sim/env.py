"""`BimanualEnv`: the benchmark as the rest of mgpp sees it.

It owns one robosuite task env, renders the six cameras only when an observation is asked for, runs
the keyframe executor, and reports success. Seeding: `reset(seed)` determines the object placement,
the initial robot joints and the instruction variation. What robosuite draws once when it builds a model
(the size of robosuite's hammer, say) is fixed per task, since models are built once per env.
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from mgpp.errors import UserError
from mgpp.sim.cameras import CameraRenderer
from mgpp.sim.control import FastControl
from mgpp.sim.executor import ExecutorConfig, KeyframeExecutor, check_action
from mgpp.sim.tasks import make_task_env, task_info
from mgpp.sim.types import ARMS, CAMERAS, ArmState, BimanualAction, Observation, StepResult

BACKGROUND, LEFT_ARM, RIGHT_ARM = 0, 1, 2  # fixed instance ids; task objects follow from 3
MAX_RESOLUTION = 256


class BimanualEnv:
    def __init__(
        self,
        task: str,
        resolution: int = 128,
        cameras: tuple[str, ...] | list[str] = CAMERAS,
        executor: ExecutorConfig | None = None,
        fast_render: bool = True,
        expert_jitter: float = 0.0,
        fast_control: bool = True,
    ):
        """``expert_jitter`` (metres): the scripted expert offsets the waypoints its task marks as tolerant
        by up to this much, drawn per episode from the seed, so demos also show states a little off the
        exact path and what to do from there (DART-style noise injection; 0 = exact demos).
        ``fast_control``: step the physics through `control.FastControl` (the same trajectory as
        robosuite's `env.step`, ~4x faster); False keeps robosuite's own step."""
        if not 8 <= int(resolution) <= MAX_RESOLUTION:
            raise UserError(f"resolution {resolution} is outside 8..{MAX_RESOLUTION}")
        unknown = [c for c in cameras if c not in CAMERAS]
        if unknown:
            raise UserError(f"unknown camera(s) {unknown}; cameras are {', '.join(CAMERAS)}")
        self.task = task
        self.info = task_info(task)
        self.resolution = int(resolution)
        self.cameras = list(cameras)
        self.env = make_task_env(task, fast_render=fast_render)
        # robosuite's own tasks (robosuite_tasks.py) are not BimanualTaskEnvs: their experts take no jitter
        limit = getattr(self.env, "max_expert_jitter", 0.0)
        if not 0.0 <= expert_jitter <= limit:
            takes = f"at most {limit:g} m" if limit > 0 else "none (its expert has no tolerant waypoints)"
            raise UserError(f"expert jitter {expert_jitter:g} m for {task}: this task takes {takes}")
        self.expert_jitter = float(expert_jitter)
        self.expert_rng = np.random.default_rng(0)
        control_step = FastControl(self.env).step if fast_control else None
        self.executor = KeyframeExecutor(self.env, self.eef_pose, executor, control_step)
        self._renderer: CameraRenderer | None = None
        self.instance_names, self._geom_instance = self._instance_map()
        self.seed: int | None = None
        self.t = 0

    # --- episode ---------------------------------------------------------------------------------
    def reset(self, seed: int, variation: int | None = None, images: bool = True) -> Observation:
        """Start an episode; the seed decides the scene, robot noise and (unless given) the variation."""
        self.seed = int(seed)
        # robosuite's samplers hold a reference to env.rng, so reseed that generator in place.
        self.env.rng.bit_generator.state = np.random.default_rng(self.seed).bit_generator.state
        self.expert_rng = np.random.default_rng([self.seed, 11])  # its own stream: scenes stay the seed's
        if variation is None:
            variation = int(np.random.default_rng([self.seed, 7]).integers(self.info.variations))
        self.env.set_variation(variation)
        self.env.reset()
        self.executor.reset()
        self.t = 0
        return self.observe(None if images else [])

    @property
    def variation(self) -> int:
        return int(getattr(self.env, "variation", 0))

    def instruction(self) -> str:
        return self.env.instruction()

    def success(self) -> bool:
        return bool(self.env._check_success())

    def step(
        self,
        action: BimanualAction,
        on_control_step: Callable[[], None] | None = None,
        max_steps: int | None = None,
        images: bool = True,
    ) -> StepResult:
        """Move both arms to their keyframe targets, then actuate the grippers.

        `images=False` skips rendering the returned observation (collection renders afterwards).
        """
        cams = None if images else []
        problem = check_action(action)
        if problem is not None:
            nan = {arm: float("nan") for arm in ARMS}
            return StepResult(self.observe(cams), self.success(), nan, nan, error=problem)

        def counted():
            self.t += 1
            if on_control_step is not None:
                on_control_step()

        report = self.executor.move(action, counted, max_steps=max_steps)
        return StepResult(
            obs=self.observe(cams),
            success=self.success(),
            pos_error=report.pos_error,
            rot_error=report.rot_error,
            error=report.error,
            control_steps=report.control_steps,
        )

    # --- state -------------------------------------------------------------------------------------
    def eef_pose(self, arm: str) -> tuple[np.ndarray, np.ndarray]:
        """The controlled end-effector frame (the gripper's grip site): position [3], rotation [3,3]."""
        robot = self.env.robots[ARMS.index(arm)]
        sid = robot.eef_site_id["right"]
        data = self.env.sim.data
        return np.array(data.site_xpos[sid]), np.array(data.site_xmat[sid]).reshape(3, 3)

    def arm_state(self, arm: str) -> ArmState:
        robot = self.env.robots[ARMS.index(arm)]
        pos, mat = self.eef_pose(arm)
        qpos, qvel = self.env.sim.data.qpos, self.env.sim.data.qvel
        return ArmState(
            eef_pos=pos,
            eef_quat=Rotation.from_matrix(mat).as_quat(),
            gripper_open=float(self.executor.gripper_open[arm]),
            finger_joints=np.array(qpos[robot._ref_gripper_joint_pos_indexes["right"]]),
            joint_pos=np.array(qpos[robot._ref_joint_pos_indexes]),
            joint_vel=np.array(qvel[robot._ref_joint_vel_indexes]),
        )

    def observe(self, cameras: list[str] | None = None, segmentation: bool = True) -> Observation:
        """Proprioception always; images for `cameras` (default: all configured, [] for none), with
        instance masks unless ``segmentation`` is False (then each frame's seg is None)."""
        arms = {arm: self.arm_state(arm) for arm in ARMS}
        cams = self.cameras if cameras is None else cameras
        frames = self.renderer.render(self.env.sim.data._data, cams, segmentation) if cams else {}
        return Observation(arms=arms, cameras=frames, step=self.t)

    def sim_state(self) -> np.ndarray:
        return np.array(self.env.sim.get_state().flatten())

    def set_sim_state(self, state: np.ndarray) -> None:
        self.env.sim.set_state_from_flattened(np.asarray(state))
        self.env.sim.forward()

    @property
    def renderer(self) -> CameraRenderer:
        if self._renderer is None:
            self._renderer = CameraRenderer(
                self.env.sim.model._model, self.resolution, self.resolution, self.cameras, self._geom_instance
            )
        return self._renderer

    def _instance_map(self) -> tuple[dict[int, str], np.ndarray]:
        """Instance id -> name, and geom id -> instance id (arms by robot prefix, objects by body)."""
        model = self.env.sim.model._model
        names = {BACKGROUND: "background", LEFT_ARM: "left_arm", RIGHT_ARM: "right_arm"}
        owner = {}  # body id -> instance id for the bodies that root an instance
        for robot, inst in zip(self.env.robots, (RIGHT_ARM, LEFT_ARM), strict=True):
            for b in range(model.nbody):
                name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or ""
                if name.startswith(robot.robot_model.naming_prefix) or any(
                    name.startswith(g.naming_prefix) for g in robot.gripper.values()
                ):
                    owner[b] = inst
        for k, (obj_name, bodies) in enumerate(self.env.task_objects().items()):
            inst = 3 + k
            names[inst] = obj_name
            for body in bodies:
                owner[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)] = inst
        geom_instance = np.zeros(model.ngeom, np.int16)
        for g in range(model.ngeom):
            b = int(model.geom_bodyid[g])
            while b > 0 and b not in owner:
                b = int(model.body_parentid[b])
            geom_instance[g] = owner.get(b, BACKGROUND)
        return names, geom_instance

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.env.close()
