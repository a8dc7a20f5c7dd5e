"""Sensors: the wrist force-torque sensor (noise profiles) and the cameras.

Wrench convention: the reading is the wrench exerted **on the tool by its surroundings**
(contacts, held loads), in the tool frame (z along the tool axis, out of the flange), with
the tool's own weight removed — what UR's "zero F/T sensor" gives. Pressing the tool straight
down onto a table therefore reads ``fz < 0`` (the table pushes back along -z); a load hanging
from a tool that points down reads ``fz = +m g``. Order: (fx, fy, fz, tx, ty, tz) [N, Nm].
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.signal import lfilter

try:  # lfilter's own C core, which it calls for a denominator of 2+ coefficients
    from scipy.signal._sigtools import _linear_filter
except ImportError:  # pragma: no cover - another scipy layout: lfilter itself
    _linear_filter = None

from fdvla_gym.envs.sim import CameraImage, Sim
from fdvla_gym.spec import JOINT_TORQUE_PROFILES

GRAVITY = 9.81


@dataclass(frozen=True)
class FTNoiseProfile:
    """Parameters of the simulated sensor (per axis; force [N], torque [Nm]).

    The ``ur5e`` profile follows the UR5e datasheet: range 50 N / 10 Nm, precision 3.5 N /
    0.2 Nm (taken as 3 sigma of the white noise), accuracy 4.0 N / 0.3 Nm (3 sigma of white
    noise and bias together, so bias sigma = sqrt(accuracy^2 - precision^2) / 3).
    """

    white_force_std: float
    white_torque_std: float
    bias_force_std: float  # stationary std of the Ornstein-Uhlenbeck bias (low-frequency drift)
    bias_torque_std: float
    bias_time_constant_s: float
    vibration_gain: float  # ringing excited per newton of change of the true force
    vibration_hz: float
    vibration_decay_s: float
    force_range: float  # saturation
    torque_range: float
    force_resolution: float  # quantisation step
    torque_resolution: float

    @classmethod
    def ur5e(cls) -> FTNoiseProfile:
        precision_f, precision_t, accuracy_f, accuracy_t = 3.5, 0.2, 4.0, 0.3
        return cls(
            white_force_std=precision_f / 3,
            white_torque_std=precision_t / 3,
            bias_force_std=float(np.sqrt(accuracy_f**2 - precision_f**2) / 3),
            bias_torque_std=float(np.sqrt(accuracy_t**2 - precision_t**2) / 3),
            bias_time_constant_s=20.0,
            vibration_gain=0.6,
            vibration_hz=35.0,
            vibration_decay_s=0.06,
            force_range=50.0,
            torque_range=10.0,
            force_resolution=0.05,
            torque_resolution=0.002,
        )

    def as_dict(self) -> dict:
        return asdict(self)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross(a, b)`` of a (3,) vector and (N, 3) rows, with np.cross's arithmetic (the same
    products and differences per component, so the same bits) but without its dispatch."""
    return a[_CROSS_I] * b[:, _CROSS_J] - a[_CROSS_J] * b[:, _CROSS_I]


_CROSS_I = np.array([1, 2, 0])  # component k of a x b = a[i] b[j] - a[j] b[i]
_CROSS_J = np.array([2, 0, 1])
_ONE = np.array([1.0])  # lfilter numerator of the all-pole filters


def iir_filter(
    b: np.ndarray, a: np.ndarray, x: np.ndarray, zi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``lfilter(b, a, x, axis=0, zi=zi)`` for float64 arrays and ``len(a) >= 2``.

    lfilter checks its arguments and then calls ``_linear_filter(b, a, x, axis, zi)`` on them
    unchanged; calling that directly gives the same bits (a test compares) without the checks,
    which cost more than the filtering of one control step's 12 samples.
    """
    if _linear_filter is None:
        return lfilter(b, a, x, axis=0, zi=zi)
    return _linear_filter(b, a, x, 0, zi)


class _NoiseConstants:
    """What :meth:`ForceTorqueSensor._corrupt` derives from a noise profile, computed once."""

    def __init__(self, noise: FTNoiseProfile, dt: float, bias_std: np.ndarray) -> None:
        self.noise = noise
        self.white_std = np.array([noise.white_force_std] * 3 + [noise.white_torque_std] * 3)
        alpha = dt / noise.bias_time_constant_s
        self.kick_std = bias_std * np.sqrt(2 * alpha)
        self.decay = 1.0 - alpha
        self.bias_filter = np.array([1.0, -self.decay])
        r = np.exp(-dt / noise.vibration_decay_s)
        self.resonator = np.array(
            [1.0, -2 * r * np.cos(2 * np.pi * noise.vibration_hz * dt), r * r]
        )


class ForceTorqueSensor:
    """Wrist F/T sensor on the robot's ``ft_sensor_joint``.

    Args:
        sim: simulator.
        robot: the :class:`~fdvla_gym.envs.robot.UR5e` carrying the sensor.
        profile: ``"ur5e"`` (realistic noise, default), ``"ideal"`` (noise-free) or ``"none"``.
        window: number of most recent samples (physics rate) kept for ``obs["force"]``.
    """

    def __init__(self, sim: Sim, robot, profile: str, window: int) -> None:
        if profile not in ("ur5e", "ideal", "none"):
            raise ValueError(f"force_sensor must be 'ur5e', 'ideal' or 'none', got {profile!r}")
        if window < 1:
            raise ValueError(f"force_window must be >= 1, got {window}")
        self.sim = sim
        self.robot = robot
        self.profile_name = profile
        self.noise = FTNoiseProfile.ur5e() if profile == "ur5e" else None
        self.window = window
        self.dt = sim.dt
        self.tool_mass = robot.tool_mass
        self.tool_com = robot.tool_com_in_sensor_frame
        self._true = np.zeros((window, 6))
        self._measured = np.zeros((window, 6))
        self._rng = np.random.default_rng(0)
        self._bias = np.zeros(6)
        self._last_true = np.zeros(6)
        self._vib_state = np.zeros((2, 6))  # lfilter state of the resonator
        self._pending_raw: list[tuple[float, ...]] = []  # PyBullet's tuples, per physics step
        self._pending_quat: list[tuple[float, ...]] = []
        self._constants: _NoiseConstants | None = None

    def reset(self, rng: np.random.Generator) -> None:
        """Clear the window and draw a new bias (seeded from the env's RNG)."""
        self._rng = rng
        self._vib_state = np.zeros((2, 6))
        self._pending_raw.clear()
        self._pending_quat.clear()
        if self.noise is not None:
            self._bias = rng.normal(0.0, self._bias_std())
        raw = self.robot.raw_sensor_wrench()
        _, quat = self.sim.link_pose(self.robot.body, self.robot.tool_link)
        true = self._compensate(raw[None], np.asarray(quat)[None])[0]
        self._last_true = true
        self._true[:] = true
        self._measured[:] = (
            self._corrupt(np.repeat(true[None], self.window, axis=0))
            if self.noise is not None
            else true
        )

    def _bias_std(self) -> np.ndarray:
        n = self.noise
        return np.array([n.bias_force_std] * 3 + [n.bias_torque_std] * 3)

    def _compensate(self, raw: np.ndarray, quats: np.ndarray) -> np.ndarray:
        """(N, 6) external wrench on the tool from raw joint readings (N, 6) and tool quats (N, 4)."""
        x, y, z, w = quats.T
        # third row of each tool->world rotation = world z expressed in the tool frame
        world_z_in_tool = np.stack(
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=1
        )
        gravity_force = -self.tool_mass * GRAVITY * world_z_in_tool
        # PyBullet reports the wrench the flange exerts on the tool, about the tool's centre of
        # mass. Statically it balances gravity (no moment about the COM) plus the external load:
        force = -raw[:, :3] - gravity_force
        torque_about_com = -raw[:, 3:]
        # moments are reported about the sensor origin (the flange), like a real wrist sensor
        torque = torque_about_com + _cross(self.tool_com, force)
        return np.concatenate([force, torque], axis=1)

    def true_wrench(self) -> np.ndarray:
        """(6,) noise-free external wrench on the tool now (tool weight compensated), tool frame."""
        raw = self.robot.raw_sensor_wrench()
        _, quat = self.sim.link_pose(self.robot.body, self.robot.tool_link)
        return self._compensate(raw[None], np.asarray(quat)[None])[0]

    def _noise_constants(self) -> _NoiseConstants:
        """The noise model's per-sample constants, recomputed only when :attr:`noise` changes."""
        if self._constants is None or self._constants.noise is not self.noise:
            self._constants = _NoiseConstants(self.noise, self.dt, self._bias_std())
        return self._constants

    def _corrupt(self, true: np.ndarray) -> np.ndarray:
        """(N, 6) readings for N consecutive true samples; advances the noise processes."""
        n = self.noise
        c = self._noise_constants()
        rng = self._rng
        count = len(true)
        white = rng.standard_normal((count, 6)) * c.white_std
        kicks = rng.standard_normal((count, 6)) * c.kick_std
        # low-frequency drift: Ornstein-Uhlenbeck bias b[k] = (1 - alpha) b[k-1] + kick[k]
        decay = c.decay
        bias, _ = iir_filter(_ONE, c.bias_filter, kicks, (decay * self._bias)[None])
        self._bias = bias[-1]
        # contact-excited ringing: a damped resonator driven by changes of the true wrench
        drive = n.vibration_gain * np.diff(np.concatenate([self._last_true[None], true]), axis=0)
        vib, self._vib_state = iir_filter(_ONE, c.resonator, drive, self._vib_state)
        out = true + bias + vib + white
        np.clip(out[:, :3], -n.force_range, n.force_range, out=out[:, :3])
        np.clip(out[:, 3:], -n.torque_range, n.torque_range, out=out[:, 3:])
        out[:, :3] = np.round(out[:, :3] / n.force_resolution) * n.force_resolution
        out[:, 3:] = np.round(out[:, 3:] / n.torque_resolution) * n.torque_resolution
        return out

    def record(self) -> None:
        """Store this physics step's raw reading (cheap); :meth:`update` turns them into samples."""
        self._pending_raw.append(self.robot.raw_sensor_reading())
        self._pending_quat.append(self.robot.tool_quat_raw())

    def update(self) -> None:
        """Process the readings recorded since the last update into the sample windows."""
        if not self._pending_raw:
            return
        true = self._compensate(np.asarray(self._pending_raw), np.asarray(self._pending_quat))
        self._pending_raw.clear()
        self._pending_quat.clear()
        measured = self._corrupt(true) if self.noise is not None else true
        self._last_true = true[-1]
        count = min(len(true), self.window)
        self._true = np.concatenate([self._true[count:], true[-count:]])
        self._measured = np.concatenate([self._measured[count:], measured[-count:]])

    def sample(self) -> None:
        """Take one sample now (record + update)."""
        self.record()
        self.update()

    def measured_window(self) -> np.ndarray:
        """(window, 6) float32, newest last."""
        return self._measured.astype(np.float32)

    def true_window(self, last: int | None = None) -> np.ndarray:
        """(window, 6) float32 noise-free samples, newest last (only the ``last`` newest)."""
        return (self._true if last is None else self._true[-last:]).astype(np.float32)


@dataclass(frozen=True)
class CameraSpec:
    """Pinhole camera. ``fov_deg`` is the vertical field of view."""

    name: str
    fov_deg: float
    near: float
    far: float


# Azure Kinect-like workspace camera and RealSense D405-like short-range wrist camera.
MAIN_CAMERA = CameraSpec("main", fov_deg=50.0, near=0.1, far=3.0)
WRIST_CAMERA = CameraSpec("wrist", fov_deg=70.0, near=0.03, far=1.0)


def depth_to_point_cloud(image: CameraImage) -> np.ndarray:
    """(H*W, 3) world-frame points of a depth image (far-plane pixels included)."""
    h, w = image.depth.shape
    # pixel centres in normalised device coordinates
    xs = (np.arange(w) + 0.5) / w * 2 - 1
    ys = 1 - (np.arange(h) + 0.5) / h * 2
    ndc_x, ndc_y = np.meshgrid(xs, ys)
    proj, view = image.proj, image.view
    # depth (metres along the optical axis) -> camera-frame point (OpenGL camera looks along -z)
    z_cam = -image.depth
    x_cam = -ndc_x * z_cam / proj[0, 0]
    y_cam = -ndc_y * z_cam / proj[1, 1]
    cam = np.stack([x_cam, y_cam, z_cam, np.ones_like(z_cam)], axis=-1).reshape(-1, 4)
    world = cam @ np.linalg.inv(view).T
    return world[:, :3]


# ---------------------------------------------------------------------- joint-torque sensing


@dataclass(frozen=True)
class JointTorqueProfile:
    """What a UR5e's current-based joint-torque estimate gets wrong, per joint (base ... wrist 3).

    A UR5e has no joint torque sensors: the controller estimates each joint's output torque from
    its motor current, ``tau_est = k_t_model * i - friction_model(qd)``. The motor current pays
    for the transmitted torque *and* the gearbox friction, so the estimate carries

    * **friction the model compensates only in part.** Strain-wave (harmonic-drive) gearboxes
      have a Coulomb/Stribeck friction of a few percent of rated torque plus a viscous part
      (Kovincic et al., "Dynamic parameter identification of the Universal Robots UR5", ARW
      2019; Wolf et al., "Extending a dynamic friction model with nonlinear viscous and thermal
      dependency for a motor and harmonic drive gear", ICRA 2018; Tadese et al., "Calibrating
      the dynamic model of collaborative robots with strain-wave transmissions", Math. Probl.
      Eng. 2020). Near zero velocity the sign of the Coulomb part depends on the motion history
      (pre-sliding hysteresis), which a velocity-based friction model cannot know: in
      quasi-static contact the residual is up to the full Coulomb level. Modelled with a Dahl
      pre-sliding state ``z`` in [-1, 1] (``dz/dq = (1 - z sgn(dq)) / presliding_rad``; the true
      friction is ``coulomb * z + viscous * qd``) against a model
      ``coulomb * (1 + e_c) * tanh(qd / stribeck_velocity) + viscous * (1 + e_v) * qd`` whose
      per-episode errors ``e_c, e_v`` have std ``coulomb_model_error`` / ``viscous_model_error``.
    * **torque-constant error**: per episode and joint ``(1 + e_kt)``, std ``kt_error`` (motor
      constants vary with temperature and between units by a few percent).
    * **gravity / payload model error**: the reported torque is the output torque; the estimate
      of the gravity load it includes is off by ``e_g * g(q)``, std ``gravity_error`` (payload
      mass and centre-of-mass settings are entered by hand on a real UR).
    * white noise (``white_std``) and quantisation (``resolution``), sampled at the control rate.

    Magnitudes are taken in the ranges those papers report for strain-wave joints (Coulomb
    friction ~4-5 % of rated torque). UR publishes no accuracy for its current-based torque
    estimate that could be checked offline, so none is claimed; the test suite checks that the
    error statistics match these parameters, and ``benchmarks/force_information.py`` measures
    how much contact force the resulting state still carries.
    """

    coulomb_nm: tuple[float, ...]
    viscous_nm_s: tuple[float, ...]
    coulomb_model_error: float
    viscous_model_error: float
    stribeck_velocity: float  # rad/s
    presliding_rad: float
    kt_error: float
    gravity_error: float
    white_std: tuple[float, ...]
    resolution: float  # Nm

    @classmethod
    def ur5e(cls) -> JointTorqueProfile:
        return cls(
            coulomb_nm=(6.0, 6.0, 4.5, 1.5, 1.5, 1.5),  # ~4-5 % of 150 / 28 Nm rated torque
            viscous_nm_s=(6.0, 6.0, 4.0, 1.0, 1.0, 1.0),
            coulomb_model_error=0.2,
            viscous_model_error=0.2,
            stribeck_velocity=0.01,
            presliding_rad=0.002,
            kt_error=0.03,
            gravity_error=0.03,
            white_std=(0.3, 0.3, 0.25, 0.08, 0.08, 0.08),
            resolution=0.01,
        )

    def as_dict(self) -> dict:
        return asdict(self)


class JointTorqueSensor:
    """The joint torques the state reports (``obs["state"]`` ``<joint>.torque`` entries).

    Profiles: ``"ur5e"`` (the current-based estimate of :class:`JointTorqueProfile`),
    ``"ideal"`` (exactly the torque each joint transmits, the motor torque of the simulation)
    and ``"none"`` (the state has no torque entries). :meth:`measure` is the estimator itself,
    pure apart from its per-episode errors and pre-sliding state, so it can be tested directly.
    """

    def __init__(self, profile: str, n_joints: int = 6) -> None:
        if profile not in JOINT_TORQUE_PROFILES:
            raise ValueError(
                f"joint_torque must be one of {JOINT_TORQUE_PROFILES}, got {profile!r}"
            )
        self.profile_name = profile
        self.model = JointTorqueProfile.ur5e() if profile == "ur5e" else None
        self.n_joints = n_joints
        self._rng = np.random.default_rng(0)
        self._arrays_for: JointTorqueProfile | None = None
        self._arrays: tuple[np.ndarray, ...] = ()
        self.reset(self._rng)

    @property
    def enabled(self) -> bool:
        return self.profile_name != "none"

    def reset(self, rng: np.random.Generator, q: np.ndarray | None = None) -> None:
        """New episode: draw the model errors and an unknown pre-sliding state."""
        n = self.n_joints
        self._rng = rng
        self._q_prev = None if q is None else np.asarray(q, dtype=float).copy()
        if self.model is None:
            return
        m = self.model
        self.coulomb_error = rng.normal(0.0, m.coulomb_model_error, n)
        self.viscous_error = rng.normal(0.0, m.viscous_model_error, n)
        self.kt_error = rng.normal(0.0, m.kt_error, n)
        self.gravity_error = rng.normal(0.0, m.gravity_error, n)
        self.z = rng.uniform(-1.0, 1.0, n)  # after power-on the pre-sliding state is unknown

    def measure(
        self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray, gravity: np.ndarray
    ) -> np.ndarray:
        """(n_joints,) reported torques for transmitted torques ``tau`` at ``(q, qd)``.

        ``gravity``: (n_joints,) gravity torques g(q), the part of ``tau`` a payload/gravity
        model error scales. Advances the pre-sliding state by ``q - q_previous``.
        """
        tau = np.asarray(tau, dtype=float)
        if self.model is None:
            self._q_prev = np.asarray(q, dtype=float).copy()
            return tau.copy()
        m = self.model
        q = np.asarray(q, dtype=float)
        qd = np.asarray(qd, dtype=float)
        dq = np.zeros_like(q) if self._q_prev is None else q - self._q_prev
        self._q_prev = q.copy()
        # Dahl pre-sliding: z follows the direction of motion within presliding_rad
        self.z = np.clip(self.z + dq / m.presliding_rad * (1.0 - self.z * np.sign(dq)), -1, 1)
        coulomb, viscous, white_std = self._model_arrays()
        friction = coulomb * self.z + viscous * qd
        friction_model = (
            coulomb * (1 + self.coulomb_error) * np.tanh(qd / m.stribeck_velocity)
            + viscous * (1 + self.viscous_error) * qd
        )
        motor = tau + friction
        estimate = motor * (1 + self.kt_error) - friction_model
        estimate += self.gravity_error * np.asarray(gravity, dtype=float)
        estimate += self._rng.standard_normal(self.n_joints) * white_std
        return np.round(estimate / m.resolution) * m.resolution

    def _model_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(coulomb, viscous, white std) of :attr:`model` as arrays, converted once per model."""
        if self._arrays_for is not self.model:
            m = self.model
            self._arrays = tuple(np.asarray(v) for v in (m.coulomb_nm, m.viscous_nm_s, m.white_std))
            self._arrays_for = m
        return self._arrays
