"""ContactRichEnv: one Gymnasium env that joins the sim, the UR5e, the F/T sensor, cameras and a task."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from fdvla_gym.envs import geometry as geo
from fdvla_gym.envs.appearance import Look, apply_photometric, sample_look
from fdvla_gym.envs.robot import UR5e
from fdvla_gym.envs.sensors import (
    MAIN_CAMERA,
    WRIST_CAMERA,
    CameraSpec,
    ForceTorqueSensor,
    JointTorqueSensor,
    depth_to_point_cloud,
)
from fdvla_gym.envs.sim import Sim, asset_path
from fdvla_gym.spec import (
    ACTION_DIM,
    APPEARANCE_MODES,
    CAMERA_NAMES,
    CONTROL_HZ,
    DEFAULT_FORCE_WINDOW,
    DEFAULT_IMAGE_SIZE,
    DEFAULT_POINT_CLOUD_SIZE,
    OBS_MODES,
    PHYSICS_HZ,
    state_names,
    validate_action,
)

if TYPE_CHECKING:  # tasks import this module to subclass the env
    from fdvla_gym.envs.tasks.base import Task

INSTRUCTION_CHARSET = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789 ,.-'"

# Per-step limits of the action (action 1.0 = this much per control step at 20 Hz).
MAX_TRANSLATION_M = 0.015  # 0.3 m/s
MAX_ROTATION_RAD = 0.05  # 1 rad/s
# The controller target may lead the TCP by at most this much: bounds the force the arm can
# build to about stiffness * offset (5000 N/m * 0.02 m = 100 N), above the protective stop.
MAX_TARGET_OFFSET_M = 0.02
# The UR5e safety system stops the arm when the TCP force exceeds its limit (collaborative
# default here 50 N); it filters the force estimate, modelled as a 25 ms moving mean.
DEFAULT_PROTECTIVE_STOP_N = 50.0
PROTECTIVE_STOP_FILTER_STEPS = 6
PROTECTIVE_STOP_REWARD = -10.0
_STOP_FILTER = np.ones(PROTECTIVE_STOP_FILTER_STEPS) / PROTECTIVE_STOP_FILTER_STEPS
# TCP workspace in the robot base frame (m).
WORKSPACE_LOW = np.array([0.2, -0.35, -0.02])
WORKSPACE_HIGH = np.array([0.75, 0.35, 0.5])
# Cameras (v1): the main camera frames the workspace from the front of the bench; the wrist
# camera sits 8 cm to the side of the tool and 8 cm back along it (tool frame), looking at
# the tool tip so the contact and its cues are in view.
MAIN_CAMERA_EYE = (0.78, 0.32, 0.5)
MAIN_CAMERA_TARGET = (0.45, 0.0, 0.03)
WRIST_CAMERA_OFFSET = (0.0, 0.08, -0.08)
# Point-cloud crop in the base frame: the workspace above the table top.
POINT_CLOUD_LOW = np.array([0.15, -0.4, 0.003])
POINT_CLOUD_HIGH = np.array([0.8, 0.4, 0.45])


class ContactRichEnv(gym.Env):
    """Base env; the registered tasks subclass it with their :class:`Task` (see their docstrings).

    Args:
        task: the :class:`Task` instance.
        obs_mode: ``"rgb"`` (default: images, state, force, instruction), ``"rgbd"`` (+ depth),
            ``"pointcloud"`` (+ depth and a workspace-cropped point cloud in the base frame),
            ``"state"`` (no images: fast, for RL).
        image_size: camera resolution (square), default 128.
        force_sensor: ``"ur5e"`` (realistic noise, default), ``"ideal"`` or ``"none"``
            (sensor-free deployment: no ``force`` key).
        force_window: number of wrench samples (physics rate, 240 Hz) in ``obs["force"]``.
        joint_torque: what the state's joint torques are: ``"ur5e"`` (the arm's current-based
            estimate with friction, model and noise errors, default), ``"ideal"`` (the exact
            transmitted torques) or ``"none"`` (no torque entries; see
            :func:`fdvla_gym.spec.state_names`).
        protective_stop_n: TCP force limit [N] of the simulated UR5e protective stop (filtered
            over 25 ms); exceeding it stops the arm and ends the episode as a failure
            (``info["protective_stop"]``, reward -10). ``None`` disables it.
        appearance: ``"default"``, ``"novel_background"`` or ``"visual_perturbation"``.
        point_cloud_size: points in ``obs["point_cloud"]``.
        render_mode: ``None`` or ``"rgb_array"`` (the main camera at 256 x 256).
        renderer: ``"tiny"`` (TinyRenderer) or ``"egl"``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(
        self,
        task: Task,
        obs_mode: str = "rgb",
        image_size: int = DEFAULT_IMAGE_SIZE,
        force_sensor: str = "ur5e",
        force_window: int = DEFAULT_FORCE_WINDOW,
        joint_torque: str = "ur5e",
        protective_stop_n: float | None = DEFAULT_PROTECTIVE_STOP_N,
        appearance: str = "default",
        point_cloud_size: int = DEFAULT_POINT_CLOUD_SIZE,
        render_mode: str | None = None,
        renderer: str = "tiny",
    ) -> None:
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {OBS_MODES}, got {obs_mode!r}")
        if appearance not in APPEARANCE_MODES:
            raise ValueError(f"appearance must be one of {APPEARANCE_MODES}, got {appearance!r}")
        if not isinstance(image_size, (int, np.integer)) or image_size < 16:
            raise ValueError(f"image_size must be an integer >= 16, got {image_size!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if point_cloud_size < 1:
            raise ValueError(f"point_cloud_size must be >= 1, got {point_cloud_size}")
        if protective_stop_n is not None and not protective_stop_n > 0:
            raise ValueError(f"protective_stop_n must be > 0 or None, got {protective_stop_n!r}")
        self.task = task
        self.obs_mode = obs_mode
        self.image_size = int(image_size)
        self.force_sensor = force_sensor
        self.appearance = appearance
        self.point_cloud_size = int(point_cloud_size)
        self.render_mode = render_mode
        self.substeps = PHYSICS_HZ // CONTROL_HZ

        self.sim = Sim(physics_hz=PHYSICS_HZ, renderer=renderer)
        self._build_room()
        self.robot = UR5e(self.sim, task.tool)
        self.robot.max_translation_m = MAX_TRANSLATION_M
        self.robot.max_rotation_rad = MAX_ROTATION_RAD
        # the TCP workspace in the world (the robot base does not move)
        self._workspace = (
            WORKSPACE_LOW + self.robot.base_position,
            WORKSPACE_HIGH + self.robot.base_position,
        )
        self.sensor = ForceTorqueSensor(self.sim, self.robot, force_sensor, force_window)
        self.torque_sensor = JointTorqueSensor(joint_torque, self.robot.n_dof)
        self.joint_torque = joint_torque
        self.protective_stop_n = protective_stop_n
        self.state_names = state_names(joint_torque)
        self.protective_stopped = False
        self._done = False
        self._torque_reading = np.zeros(self.robot.n_dof)
        task.build(self.sim, self.robot, self.sensor)
        self.robot.reset()
        self._base_state = self.sim.save_state()
        self._look = Look()
        self._textures: dict[str, int] = {}
        self._elapsed_steps = 0
        self._task_rng = np.random.default_rng(0)
        self._obs_rng = np.random.default_rng(0)

        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), dtype=np.float32)
        self.observation_space = self._make_observation_space(force_window)

    # ------------------------------------------------------------------ construction

    def _build_room(self) -> None:
        sim = self.sim
        # the robot stands on the table top (z = 0); objects sit at x ~ 0.3-0.6 m
        self.table = sim.create_box(
            (0.55, 0.6, 0.02), (0.35, 0.0, -0.02), rgba=(0.62, 0.6, 0.57, 1)
        )
        self.wall = sim.create_box(
            (0.02, 1.2, 0.8), (-0.35, 0.0, 0.4), rgba=(0.85, 0.87, 0.9, 1), collide=False
        )
        self.floor = sim.create_box(
            (1.5, 1.5, 0.01), (0.3, 0.0, -0.75), rgba=(0.45, 0.45, 0.47, 1), collide=False
        )
        sim.set_dynamics(self.table, -1, lateralFriction=0.6)

    def _make_observation_space(self, force_window: int) -> spaces.Dict:
        size = self.image_size
        obs: dict[str, spaces.Space] = {}
        if self.obs_mode != "state":
            obs["images"] = spaces.Dict(
                {c: spaces.Box(0, 255, (size, size, 3), dtype=np.uint8) for c in CAMERA_NAMES}
            )
        if self.obs_mode in ("rgbd", "pointcloud"):
            obs["depth"] = spaces.Dict(
                {
                    c: spaces.Box(0.0, spec.far, (size, size), dtype=np.float32)
                    for c, spec in zip(CAMERA_NAMES, (MAIN_CAMERA, WRIST_CAMERA))
                }
            )
        if self.obs_mode == "pointcloud":
            obs["point_cloud"] = spaces.Box(
                -np.inf, np.inf, (self.point_cloud_size, 3), dtype=np.float32
            )
        obs["state"] = spaces.Box(-np.inf, np.inf, (len(self.state_names),), dtype=np.float32)
        if self.force_sensor != "none":
            obs["force"] = spaces.Box(-np.inf, np.inf, (force_window, 6), dtype=np.float32)
        obs["instruction"] = spaces.Text(max_length=128, min_length=1, charset=INSTRUCTION_CHARSET)
        return spaces.Dict(obs)

    # ------------------------------------------------------------------ gym API

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        # independent streams: task state must not depend on appearance or observation noise
        task_seed, sensor_seed, look_seed, obs_seed = self.np_random.integers(0, 2**63 - 1, size=4)
        self._task_rng = np.random.default_rng(task_seed)
        self._obs_rng = np.random.default_rng(obs_seed)
        self.sim.restore_state(self._base_state)
        tcp_pos, tcp_quat = self.task.reset(self._task_rng)
        joints = self.robot.solve_ik(tcp_pos, tcp_quat)
        self.robot.reset(joints)
        self.robot.set_target(tcp_pos, tcp_quat)
        self._look = sample_look(self.appearance, np.random.default_rng(look_seed))
        self._apply_look()
        # settle the controller, then start the sensor window from the settled wrench
        for _ in range(self.substeps):
            self.robot.apply_control()
            self.task.on_physics_step()
            self.sim.step()
        self.sensor.reset(np.random.default_rng(sensor_seed))
        q, _ = self.robot.joint_state()
        self.torque_sensor.reset(np.random.default_rng([sensor_seed, 1]), q)
        self._read_torques()
        self.protective_stopped = False
        self._done = False
        self._elapsed_steps = 0
        obs = self._observation()
        return obs, self._info()

    def step(self, action):
        action = validate_action(action)
        if self._done:
            gym.logger.warn(
                "step() called after the episode ended (terminated); call reset() first"
            )
        if self.protective_stopped:  # a stopped arm stays stopped until reset (re-arm)
            action = np.zeros_like(action)
        self._set_controller_target(action)
        self._physics_steps()
        self.sensor.update()
        self._read_torques()
        self.task.on_control_step()
        self._elapsed_steps += 1
        stopped_now = self._check_protective_stop()
        obs = self._observation()
        reward = float(self.task.reward())
        if stopped_now:
            reward += PROTECTIVE_STOP_REWARD
        success = bool(self.task.is_success()) and not self.protective_stopped
        terminated = success or self.protective_stopped or bool(self.task.is_failed())
        self._done = terminated
        return obs, reward, terminated, False, self._info(success)

    def _physics_steps(self) -> None:
        """The control step's physics steps: controller, task physics, step, sensor sample."""
        control, task_step = self.robot.apply_control, self.task.on_physics_step
        sim_step, record = self.sim.step, self.sensor.record
        for _ in range(self.substeps):
            control()
            task_step()
            sim_step()
            record()

    def _set_controller_target(self, action: np.ndarray) -> None:
        robot = self.robot
        tcp_pos, _ = robot.tcp_pose()
        target = robot.target_pos + action[:3] * MAX_TRANSLATION_M
        # bound how far the target may lead the TCP (bounds contact force) and the workspace
        lead = target - tcp_pos
        lead_norm = geo.norm(lead)
        if lead_norm > MAX_TARGET_OFFSET_M:
            target = tcp_pos + lead / lead_norm * MAX_TARGET_OFFSET_M
        target = np.clip(target, *self._workspace)
        quat = geo.quat_multiply(
            geo.quat_from_axis_angle(action[3:6] * MAX_ROTATION_RAD), robot.target_quat
        )
        robot.set_target(target, quat, duration_s=1.0 / CONTROL_HZ)
        robot.gripper = min(max(float(action[6]), -1.0), 1.0)  # np.clip's result, as a float

    def _check_protective_stop(self) -> bool:
        """Trip (and latch) the protective stop on this control step's filtered TCP force."""
        if self.protective_stop_n is None or self.protective_stopped:
            return False
        n = PROTECTIVE_STOP_FILTER_STEPS
        recent = self.sensor.true_window(self.substeps + n - 1)  # the samples the filter sees
        force = geo.row_norms(recent[:, :3])
        filtered = np.convolve(force, _STOP_FILTER, mode="valid")
        if filtered.max() <= self.protective_stop_n:
            return False
        self.protective_stopped = True
        tcp_pos, tcp_quat = self.robot.tcp_pose()
        self.robot.set_target(tcp_pos, tcp_quat)  # stop: hold where the arm is
        return True

    def _read_torques(self) -> None:
        """Sample the joint-torque estimate once per control step (the state's torques)."""
        sensor, robot = self.torque_sensor, self.robot
        if not sensor.enabled:
            return
        if sensor.model is None:  # "ideal": the transmitted torques, no model to evaluate
            self._torque_reading = robot.last_torques.copy()
            return
        q, qd = robot.joint_state()
        zeros = [0.0] * robot.n_dof
        gravity = self.sim.inverse_dynamics(robot.body, q, zeros, zeros)
        self._torque_reading = sensor.measure(q, qd, robot.last_torques, gravity)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self._render_camera(MAIN_CAMERA, 256, depth=False).rgb

    def close(self) -> None:
        self.sim.close()

    # ------------------------------------------------------------------ experts

    def make_expert(
        self,
        seed: int | None = None,
        strategy: str = "force",
        use_force: bool | None = None,
        shadow: bool = False,
        exact: bool = False,
    ):
        """The task's scripted expert (privileged state). Call after :meth:`reset`.

        ``strategy``: one of ``task.expert_strategies`` (``"force"``, ``"proprioceptive"``,
        ``"blind"`` = the vision-only expert, then the task's simple blind ones). ``use_force=False`` is an alias
        of ``strategy="blind"``. ``shadow``: the expert labels states something else brought
        the arm to (:meth:`Expert.sync` before every action; the data engine's labeller).
        ``exact``: the expert knows the part's true pose instead of its camera-grade estimate
        (:attr:`Expert.exact_estimate`) and makes its plan choices from the observation
        (:attr:`Expert.canonical_plan`): the data engine's exact teacher.
        """
        if use_force is not None:
            strategy = "force" if use_force else "blind"
        rng = np.random.default_rng(seed)
        expert = self.task.make_expert(rng, strategy=strategy)
        expert.shadow = bool(shadow)
        expert.exact_estimate = expert.canonical_plan = bool(exact)
        expert.reset()
        return expert

    # ------------------------------------------------------------------ internals

    def _state_vector(self) -> np.ndarray:
        robot = self.robot
        q, qd = robot.joint_state()
        pos, quat = robot.tcp_pose()
        pos = pos - robot.base_position
        torques = [self._torque_reading] if self.torque_sensor.enabled else []
        return np.concatenate([q, qd, *torques, pos, quat, [robot.gripper]]).astype(np.float32)

    def _observation(self) -> dict[str, Any]:
        obs: dict[str, Any] = {}
        if self.obs_mode != "state":
            want_depth = self.obs_mode in ("rgbd", "pointcloud")
            main = self._render_camera(MAIN_CAMERA, self.image_size, depth=want_depth)
            wrist = self._render_camera(WRIST_CAMERA, self.image_size, depth=want_depth)
            obs["images"] = {"main": main.rgb, "wrist": wrist.rgb}
            if want_depth:
                obs["depth"] = {"main": main.depth, "wrist": wrist.depth}
            if self.obs_mode == "pointcloud":
                obs["point_cloud"] = self._point_cloud(main)
        obs["state"] = self._state_vector()
        if self.force_sensor != "none":
            obs["force"] = self.sensor.measured_window()
        obs["instruction"] = self.task.instruction
        return obs

    def _info(self, success: bool | None = None) -> dict[str, Any]:
        """The step's info; ``success``: ``info["is_success"]`` when the caller has it already."""
        if success is None:
            success = bool(self.task.is_success()) and not self.protective_stopped
        info = {
            "is_success": success,
            "force_true": self.sensor.true_window(),
            "protective_stop": self.protective_stopped,
        }
        info.update(self.task.metrics())
        info["elapsed_steps"] = self._elapsed_steps
        return info

    def _camera_pose(self, spec: CameraSpec):
        """(eye, target, up) in the world: the main camera over the bench, facing the robot;
        the wrist camera beside the tool, looking at its tip (contact and cues in view)."""
        if spec.name == "main":
            return MAIN_CAMERA_EYE, MAIN_CAMERA_TARGET, (0.0, 0.0, 1.0)
        pos, quat = self.sim.link_pose(self.body_for_wrist(), self.robot.tcp_link)
        rot = geo.quat_to_matrix(quat)
        eye = pos + rot @ np.asarray(WRIST_CAMERA_OFFSET)
        return eye, pos + rot[:, 2] * 0.01, -rot[:, 2]

    def body_for_wrist(self) -> int:
        return self.robot.body

    def _render_camera(self, spec: CameraSpec, size: int, depth: bool):
        eye, target, up = self._camera_pose(spec)
        look = self._look
        image = self.sim.render(
            eye,
            target,
            up,
            spec.fov_deg,
            size,
            size,
            spec.near,
            spec.far,
            depth=depth,
            light_direction=look.light_direction,
            light_color=look.light_color,
            light_ambient=look.ambient,
            light_diffuse=look.diffuse,
        )
        if look.brightness != 0.0 or look.contrast != 1.0:
            image = type(image)(
                apply_photometric(image.rgb, look), image.depth, image.view, image.proj
            )
        return image

    def _point_cloud(self, main_image) -> np.ndarray:
        points = depth_to_point_cloud(main_image) - self.robot.base_position
        keep = np.all((points >= POINT_CLOUD_LOW) & (points <= POINT_CLOUD_HIGH), axis=1)
        points = points[keep]
        n = self.point_cloud_size
        if len(points) == 0:
            return np.zeros((n, 3), dtype=np.float32)
        idx = self._obs_rng.choice(len(points), size=n, replace=len(points) < n)
        return points[np.sort(idx)].astype(np.float32)

    def _apply_look(self) -> None:
        look = self._look
        self.sim.set_color(self.table, -1, look.table_rgba)
        self.sim.set_color(self.wall, -1, look.wall_rgba)
        self.sim.set_color(self.floor, -1, look.floor_rgba)
        if look.table_texture is not None:
            if look.table_texture not in self._textures:
                self._textures[look.table_texture] = self.sim.load_texture(
                    asset_path(look.table_texture)
                )
            self.sim.set_texture(self.table, -1, self._textures[look.table_texture])
        elif self._textures:
            self.sim.set_texture(self.table, -1, -1)
