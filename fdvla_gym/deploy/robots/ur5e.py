"""``UR5eRTDERobot``: a real UR5e over RTDE (``ur_rtde``, the optional ``[ur5e]`` extra).

- The 7-D action is the env's: TCP delta (``action[:3] * translation_m`` in the base frame),
  rotation delta (``action[3:6] * rotation_rad``, axis-angle, base frame) and gripper. It moves a
  bounded TCP goal (at most ``max_goal_lead_m`` ahead of the actual TCP, like the env's
  controller target); a 500 Hz interpolator thread walks a speed-capped setpoint towards the goal
  and streams it with ``servoL`` inside ``initPeriod`` / ``waitPeriod``.
- The force window is built from ``getActualTCPForce`` (base frame, rotated into the tool frame,
  zeroed on connect with ``zeroFtSensor`` and the mean of the first readings), sampled by the
  interpolator thread and resampled to the env's 240 Hz window (``force_window`` samples, newest
  last).
- The state follows the names in :data:`fdvla_gym.spec.STATE_NAMES` (read at run time):
  ``<joint>.pos`` / ``.vel`` from ``getActualQ`` / ``getActualQd``, ``<joint>.torque`` from
  ``getJointTorques`` (control interface) or ``getTargetMoment``, ``tcp.*`` from
  ``getActualTCPPose`` (axis-angle -> quaternion xyzw), ``gripper`` = the last command.
- Cameras come through :class:`~fdvla_gym.deploy.robots.camera.Camera` objects.

The RTDE interfaces are injected (``control_factory(host)``, ``receive_factory(host)``), so tests
run this adapter against fakes (:mod:`fdvla_gym.deploy.robots.fake_rtde`).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from fdvla_gym import spec
from fdvla_gym.deploy.client import DeployConnectionError
from fdvla_gym.deploy.robots.base import ActionScale, Robot, validate_action

RTDE_PORT = 30004
SERVO_HZ = 500


def _rtde_control(host: str) -> Any:
    try:
        import rtde_control
    except ImportError as err:
        raise ImportError("UR5eRTDERobot needs ur_rtde: pip install 'fdvla-gym[ur5e]'") from err
    return rtde_control.RTDEControlInterface(host)


def _rtde_receive(host: str) -> Any:
    try:
        import rtde_receive
    except ImportError as err:
        raise ImportError("UR5eRTDERobot needs ur_rtde: pip install 'fdvla-gym[ur5e]'") from err
    return rtde_receive.RTDEReceiveInterface(host)


def state_reader(names: Sequence[str]) -> Callable[[dict[str, np.ndarray]], np.ndarray]:
    """A function mapping raw RTDE readings to the state vector named by ``names``.

    Raises ``ValueError`` at construction for a name it cannot read from a UR5e.
    """
    joint = {j: i for i, j in enumerate(spec.JOINT_NAMES)}
    sources = {"pos": "q", "vel": "qd", "torque": "tau"}
    tcp = {"x": 0, "y": 1, "z": 2, "qx": 3, "qy": 4, "qz": 5, "qw": 6}
    picks: list[tuple[str, int]] = []
    for name in names:
        head, _, tail = name.partition(".")
        if head in joint and tail in sources:
            picks.append((sources[tail], joint[head]))
        elif head == "tcp" and tail in tcp:
            picks.append(("tcp", tcp[tail]))
        elif name == "gripper":
            picks.append(("gripper", 0))
        else:
            raise ValueError(f"state name {name!r} cannot be read from a UR5e over RTDE")

    def read(raw: dict[str, np.ndarray]) -> np.ndarray:
        return np.array([raw[src][i] for src, i in picks], dtype=np.float32)

    return read


class UR5eRTDERobot(Robot):
    """Args:
    host: the robot's IP (``ur5e:HOST`` on the command line).
    cameras: ``{"main": Camera, "wrist": Camera}`` (empty: a state-only observation).
    instruction: the task's language instruction (``obs["instruction"]``).
    force_window: samples in ``obs["force"]`` (None: no ``force`` key, the sensor-free profile).
    control_factory / receive_factory: build the RTDE interfaces from ``host`` (default ur_rtde).
    action_scale: metres / radians per unit action (default: the env's per-step limits).
    max_speed_m_s / max_speed_rad_s: interpolator speed caps. max_goal_lead_m: goal lead bound.
    """

    name = "ur5e"

    def __init__(
        self,
        host: str,
        cameras: Mapping[str, Any] | None = None,
        instruction: str = "press the emergency stop button",
        force_window: int | None = spec.DEFAULT_FORCE_WINDOW,
        control_factory: Callable[[str], Any] = _rtde_control,
        receive_factory: Callable[[str], Any] = _rtde_receive,
        action_scale: ActionScale | None = None,
        max_speed_m_s: float = 0.25,
        max_speed_rad_s: float = 1.0,
        max_goal_lead_m: float = 0.05,
        state_names: Sequence[str] | None = None,
        servo_hz: int = SERVO_HZ,
    ) -> None:
        self.host = host
        self.name = f"ur5e:{host}"
        self.cameras = dict(cameras or {})
        self.instruction = instruction
        self.force_window = force_window
        self._factories = (control_factory, receive_factory)
        self.action_scale = action_scale or ActionScale()
        self.max_speed = (float(max_speed_m_s), float(max_speed_rad_s))
        self.max_goal_lead_m = float(max_goal_lead_m)
        self._read_state = state_reader(
            state_names if state_names is not None else spec.STATE_NAMES
        )
        self.servo_dt = 1.0 / servo_hz
        self.ctrl: Any = None
        self.recv: Any = None
        self._lock = threading.RLock()
        self._forces: deque[tuple[float, np.ndarray]] = deque(maxlen=servo_hz)  # 1 s at 500 Hz
        self._offset = np.zeros(6)
        self._goal = self._setpoint = (np.zeros(3), Rotation.identity())
        self._gripper = 0.0
        self._streaming = False
        self._fault: str | None = None
        self._stop_thread = threading.Event()
        self._thread: threading.Thread | None = None
        self.servo_ticks = 0

    # ------------------------------------------------------------------ connection
    def connect(self) -> None:
        """Connect both RTDE interfaces, zero the F/T reading, start the 500 Hz interpolator."""
        if self.ctrl is not None:
            return
        control_factory, receive_factory = self._factories
        try:
            self.recv = receive_factory(self.host)
            self.ctrl = control_factory(self.host)
        except (RuntimeError, OSError, TimeoutError) as err:
            self.recv = self.ctrl = None
            raise DeployConnectionError(
                f"cannot connect to the UR5e at {self.host}:{RTDE_PORT} (RTDE): {' '.join(str(err).split())}"
            ) from err
        self.ctrl.zeroFtSensor()
        readings = [np.asarray(self.recv.getActualTCPForce(), float) for _ in range(5)]
        self._offset = np.mean(readings, axis=0)
        self._capture_pose()
        self._stop_thread.clear()
        self._thread = threading.Thread(target=self._servo_loop, name="ur5e-servo", daemon=True)
        self._thread.start()

    def disconnect(self) -> None:
        self._stop_thread.set()
        if self._thread is not None:
            self._thread.join(1.0)
            self._thread = None
        ctrl, recv, self.ctrl, self.recv = self.ctrl, self.recv, None, None
        for iface, calls in (
            (ctrl, ("servoStop", "stopScript", "disconnect")),
            (recv, ("disconnect",)),
        ):
            for call in calls:
                try:
                    getattr(iface, call)()
                except Exception:  # noqa: BLE001 - best effort on the way out
                    pass
        for cam in self.cameras.values():
            cam.close()

    def _capture_pose(self) -> None:
        pose = np.asarray(self.recv.getActualTCPPose(), float)
        with self._lock:
            self._goal = self._setpoint = (pose[:3].copy(), Rotation.from_rotvec(pose[3:6]))

    def _require(self) -> None:
        if self.ctrl is None:
            raise DeployConnectionError(
                f"UR5e at {self.host}:{RTDE_PORT} is not connected (call connect())"
            )

    # ------------------------------------------------------------------ Robot interface
    def reset(self, seed: int | None = None) -> None:
        """Start an episode where the arm stands: re-zero the F/T reading; nothing moves."""
        self._require()
        with self._lock:
            self._streaming = False
            if self._fault != "disconnected" and not self.recv.isProtectiveStopped():
                self._fault = None  # a cleared protective stop (re-armed on the pendant)
            self.ctrl.zeroFtSensor()
            self._forces.clear()
        self._capture_pose()

    def get_observation(self) -> dict[str, Any]:
        self._require()
        obs: dict[str, Any] = {}
        if self.cameras:
            obs["images"] = {name: cam.read() for name, cam in self.cameras.items()}
        obs["state"] = self._state()
        if self.force_window is not None:
            obs["force"] = self.force_window_array()
        obs["instruction"] = self.instruction
        return obs

    def _state(self) -> np.ndarray:
        with self._lock:
            pose = np.asarray(self.recv.getActualTCPPose(), float)
            q = np.asarray(self.recv.getActualQ(), float)
            qd = np.asarray(self.recv.getActualQd(), float)
            tau = self._joint_torques()
        quat = Rotation.from_rotvec(pose[3:6]).as_quat()
        raw = {
            "q": q,
            "qd": qd,
            "tau": tau,
            "tcp": np.concatenate([pose[:3], quat]),
            "gripper": np.array([self._gripper]),
        }
        return self._read_state(raw)

    def _joint_torques(self) -> np.ndarray:
        if hasattr(self.ctrl, "getJointTorques"):
            return np.asarray(self.ctrl.getJointTorques(), float)
        return np.asarray(self.recv.getTargetMoment(), float)

    def send_action(self, action: np.ndarray) -> np.ndarray:
        """Move the goal by the action's delta (bounded); returns the action as sent."""
        self._require()
        sent = validate_action(action)
        with self._lock:
            if self._fault is not None:
                raise DeployConnectionError(f"UR5e at {self.host}:{RTDE_PORT}: {self._fault}")
            actual = np.asarray(self.recv.getActualTCPPose(), float)[:3]
            pos, rot = self._goal
            goal = pos + sent[:3] * self.action_scale.translation_m
            lead = goal - actual
            if np.linalg.norm(lead) > self.max_goal_lead_m:
                goal = actual + lead / np.linalg.norm(lead) * self.max_goal_lead_m
            self._goal = (
                goal,
                Rotation.from_rotvec(sent[3:6] * self.action_scale.rotation_rad) * rot,
            )
            self._gripper = float(sent[6])
            self._streaming = True
        return sent

    def stop(self) -> None:
        """Halt: the goal becomes the current setpoint and ``servoStop`` ends the servo motion."""
        with self._lock:
            self._goal = self._setpoint
            self._streaming = False
            if self.ctrl is not None:
                try:
                    self.ctrl.servoStop()
                except Exception as err:  # noqa: BLE001 - a dead link: the controller stops itself
                    self._fault = self._fault or f"servoStop failed: {err}"

    def status(self) -> dict[str, Any]:
        st: dict[str, Any] = {"connected": False, "done": False, "is_success": False, "stopped": not self._streaming,
                              "protective_stop": False, "emergency_stop": False, "gripper": self._gripper,
                              "fault": self._fault, "servo_ticks": self.servo_ticks}  # fmt: skip
        if self.recv is None:
            return st
        try:
            with self._lock:
                st["connected"] = bool(self.recv.isConnected()) and self._fault != "disconnected"
                st["protective_stop"] = bool(self.recv.isProtectiveStopped())
                st["emergency_stop"] = bool(self.recv.isEmergencyStopped())
                st["safety_mode"] = int(self.recv.getSafetyMode())
        except Exception as err:  # noqa: BLE001 - report, do not raise, from status()
            st["connected"] = False
            st["fault"] = self._fault or f"status read failed: {err}"
        return st

    def reference_pose(self) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            pos, rot = self._goal
        return pos.copy(), rot.as_quat()

    def wrench(self) -> np.ndarray | None:
        with self._lock:
            if not self._forces:
                return None
            _, latest = self._forces[-1]
            rot = self._setpoint[1]
        return _to_tool(latest, rot)

    def force_window_array(self) -> np.ndarray:
        """(force_window, 6) float32: the last 0.1 s of tool-frame wrench, resampled, newest last."""
        n = int(self.force_window or spec.DEFAULT_FORCE_WINDOW)
        with self._lock:
            samples = list(self._forces)
            rot = self._setpoint[1]
        if not samples:
            return np.zeros((n, 6), np.float32)
        times = np.array([t for t, _ in samples])
        values = np.array([_to_tool(w, rot) for _, w in samples])
        span = n / spec.PHYSICS_HZ
        grid = np.linspace(times[-1] - span, times[-1], n)
        out = np.stack([np.interp(grid, times, values[:, k]) for k in range(6)], axis=1)
        return out.astype(np.float32)

    # ------------------------------------------------------------------ 500 Hz thread
    def _servo_loop(self) -> None:
        while not self._stop_thread.is_set():
            try:
                t_start = self.ctrl.initPeriod()
                self._servo_tick()
                self.ctrl.waitPeriod(t_start)
            except Exception as err:  # noqa: BLE001 - a lost link ends streaming, loudly
                with self._lock:
                    self._fault = "disconnected"
                    self._streaming = False
                self._last_error = err
                return

    def _servo_tick(self) -> None:
        with self._lock:
            wrench = np.asarray(self.recv.getActualTCPForce(), float) - self._offset
            self._forces.append((time.monotonic(), wrench))
            if self.recv.isProtectiveStopped() or self.recv.isEmergencyStopped():
                self._streaming = False
                self._fault = self._fault or "protective or emergency stop"
                return
            if not self._streaming:
                return
            self._setpoint = _step_towards(
                self._setpoint, self._goal, self.max_speed, self.servo_dt
            )
            pos, rot = self._setpoint
            pose = [*pos.tolist(), *rot.as_rotvec().tolist()]
            self.ctrl.servoL(pose, 0.5, 0.5, self.servo_dt, 0.1, 300)
            self.servo_ticks += 1


def _step_towards(
    current: tuple[np.ndarray, Rotation],
    goal: tuple[np.ndarray, Rotation],
    caps: tuple[float, float],
    dt: float,
) -> tuple[np.ndarray, Rotation]:
    """One interpolation step: at most ``caps[0] * dt`` metres and ``caps[1] * dt`` radians."""
    pos, rot = current
    gpos, grot = goal
    d = gpos - pos
    dist = float(np.linalg.norm(d))
    step = caps[0] * dt
    new_pos = gpos.copy() if dist <= step else pos + d / dist * step
    rel = (grot * rot.inv()).as_rotvec()
    ang = float(np.linalg.norm(rel))
    astep = caps[1] * dt
    new_rot = grot if ang <= astep else Rotation.from_rotvec(rel / ang * astep) * rot
    return new_pos, new_rot


def _to_tool(wrench: np.ndarray, rot: Rotation) -> np.ndarray:
    """Base-frame wrench -> tool frame (R^T f, R^T tau)."""
    r = rot.as_matrix()
    return np.concatenate([r.T @ wrench[:3], r.T @ wrench[3:6]])
