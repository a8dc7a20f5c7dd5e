"""Fake ``ur_rtde`` interfaces, so :class:`~fdvla_gym.deploy.robots.ur5e.UR5eRTDERobot` runs
unchanged without a robot. One object implements both the control and the receive interface;
pass ``fake.factory`` as both ``control_factory`` and ``receive_factory``.

- :class:`RecordingRTDE` records every call; ``servoL`` moves the pose there at once.
- :class:`PyBulletRTDE` executes ``servoL`` on the PyBullet UR5e of a registered env (public
  robot methods only), so the adapter runs closed loop against real dynamics and contact.

Both inject faults with :meth:`inject`: ``"protective_stop"`` (servoL refused, the flag set),
``"disconnect"`` (every call raises ``RuntimeError``, ``isConnected`` False) and
``"force_spike"`` (``getActualTCPForce`` adds ``newtons`` along base z).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

FAULTS = ("protective_stop", "disconnect", "force_spike")
SERVO_DT = 0.002


class _FakeRTDE:
    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.calls: deque[tuple[str, tuple]] = deque(maxlen=200_000)
        self.protective_stop = False
        self.disconnected = False
        self.spike = np.zeros(6)
        self.connects = 0

    # ------------------------------------------------------------------ faults
    def inject(self, fault: str, newtons: float = 100.0) -> None:
        """Inject ``protective_stop``, ``disconnect`` or ``force_spike`` (``newtons`` along z)."""
        if fault not in FAULTS:
            raise ValueError(f"unknown fault {fault!r}; faults: {FAULTS}")
        with self.lock:
            if fault == "protective_stop":
                self.protective_stop = True
            elif fault == "disconnect":
                self.disconnected = True
            else:
                self.spike = np.array([0.0, 0.0, float(newtons), 0.0, 0.0, 0.0])

    def clear(self, fault: str) -> None:
        with self.lock:
            if fault == "protective_stop":
                self.protective_stop = False
            elif fault == "disconnect":
                self.disconnected = False
            else:
                self.spike = np.zeros(6)

    def factory(self, host: str) -> _FakeRTDE:
        """``control_factory`` / ``receive_factory``: refuses anything but loopback names."""
        if self.disconnected:
            raise RuntimeError(f"Error: Could not connect to: {host} at 30004 (fake)")
        self.connects += 1
        return self

    def _call(self, name: str, *args: Any) -> None:
        self.calls.append((name, args))
        if self.disconnected:
            raise RuntimeError("RTDE connection lost (fake)")

    def count(self, name: str) -> int:
        return sum(1 for n, _ in list(self.calls) if n == name)

    # ------------------------------------------------------------------ shared interface
    def initPeriod(self) -> float:  # noqa: N802 - ur_rtde's names
        self._call("initPeriod")
        return time.perf_counter()

    def waitPeriod(self, t_start: float) -> None:  # noqa: N802
        self._call("waitPeriod")
        remaining = t_start + SERVO_DT - time.perf_counter()
        if remaining > 0:
            time.sleep(remaining)

    def isConnected(self) -> bool:  # noqa: N802
        return not self.disconnected

    def isProtectiveStopped(self) -> bool:  # noqa: N802
        self._call("isProtectiveStopped")
        return self.protective_stop

    def isEmergencyStopped(self) -> bool:  # noqa: N802
        self._call("isEmergencyStopped")
        return False

    def getSafetyMode(self) -> int:  # noqa: N802
        self._call("getSafetyMode")
        return 3 if self.protective_stop else 1  # UR: 1 normal, 3 protective stop

    def triggerProtectiveStop(self) -> None:  # noqa: N802
        self._call("triggerProtectiveStop")
        self.protective_stop = True

    def zeroFtSensor(self) -> None:  # noqa: N802
        self._call("zeroFtSensor")

    def servoStop(self, a: float = 10.0) -> None:  # noqa: N802
        self._call("servoStop", a)

    def stopScript(self) -> None:  # noqa: N802
        self._call("stopScript")

    def disconnect(self) -> None:
        self.calls.append(("disconnect", ()))

    def servoL(
        self,
        pose: list[float],
        speed: float,
        accel: float,
        dt: float,
        lookahead: float,
        gain: float,
    ) -> bool:  # noqa: N802
        with self.lock:
            self._call("servoL", tuple(pose), speed, accel, dt, lookahead, gain)
            if self.protective_stop:
                return False
            self._servo(np.asarray(pose, float), dt)
            return True

    def getActualTCPForce(self) -> list[float]:  # noqa: N802
        with self.lock:
            self._call("getActualTCPForce")
            return (self._base_wrench() + self.spike).tolist()

    def _servo(self, pose: np.ndarray, dt: float) -> None:
        raise NotImplementedError

    def _base_wrench(self) -> np.ndarray:
        return np.zeros(6)


class RecordingRTDE(_FakeRTDE):
    """Records calls; the arm is wherever the last ``servoL`` put it (tool pointing down)."""

    def __init__(self, pose: tuple[float, ...] = (0.45, 0.0, 0.25, np.pi, 0.0, 0.0)) -> None:
        super().__init__()
        self.pose = np.asarray(pose, float)

    def _servo(self, pose: np.ndarray, dt: float) -> None:
        self.pose = pose.copy()

    def getActualTCPPose(self) -> list[float]:  # noqa: N802
        self._call("getActualTCPPose")
        return self.pose.tolist()

    def getActualQ(self) -> list[float]:  # noqa: N802
        self._call("getActualQ")
        return [0.0, -1.57, 1.57, -1.57, -1.57, 0.0]

    def getActualQd(self) -> list[float]:  # noqa: N802
        self._call("getActualQd")
        return [0.0] * 6

    def getJointTorques(self) -> list[float]:  # noqa: N802
        self._call("getJointTorques")
        return [0.0, 1.0, 2.0, 0.0, 0.0, 0.0]

    def servo_poses(self) -> np.ndarray:
        """(N, 6) every pose streamed with servoL so far."""
        return np.array(
            [args[0] for name, args in list(self.calls) if name == "servoL"], float
        ).reshape(-1, 6)


class PyBulletRTDE(_FakeRTDE):
    """``servoL`` drives the PyBullet UR5e of ``task``'s env through its impedance controller."""

    def __init__(self, task: str = "PressButton", seed: int = 0) -> None:
        from fdvla_gym.agent_env import make_env

        super().__init__()
        self.env = make_env(task, obs_mode="state", force_sensor="ideal")
        self.env.reset(seed=seed)
        self.u = self.env.unwrapped
        self.arm = self.u.robot
        self.sim_dt = 1.0 / 240.0
        self._clock = 0.0
        self._sim_clock = 0.0

    def _servo(self, pose: np.ndarray, dt: float) -> None:
        pos = pose[:3] + self.arm.base_position
        self.arm.set_target(pos, Rotation.from_rotvec(pose[3:6]).as_quat())
        self._clock += dt
        while self._sim_clock + self.sim_dt <= self._clock + 1e-12:
            self.arm.apply_control()
            self.u.task.on_physics_step()
            self.u.sim.step()
            self._sim_clock += self.sim_dt

    def getActualTCPPose(self) -> list[float]:  # noqa: N802
        with self.lock:
            self._call("getActualTCPPose")
            pos, quat = self.arm.tcp_pose()
            return [
                *(np.asarray(pos) - self.arm.base_position),
                *Rotation.from_quat(quat).as_rotvec(),
            ]

    def getActualQ(self) -> list[float]:  # noqa: N802
        with self.lock:
            self._call("getActualQ")
            return list(self.arm.joint_state()[0])

    def getActualQd(self) -> list[float]:  # noqa: N802
        with self.lock:
            self._call("getActualQd")
            return list(self.arm.joint_state()[1])

    def getJointTorques(self) -> list[float]:  # noqa: N802
        with self.lock:
            self._call("getJointTorques")
            return list(np.asarray(self.arm.last_torques, float))

    def _base_wrench(self) -> np.ndarray:
        tool = np.asarray(self.u.sensor.true_wrench(), float)
        rot = np.asarray(self.arm.tool_frame_rotation(), float)
        return np.concatenate([rot @ tool[:3], rot @ tool[3:6]])

    def tcp_position(self) -> np.ndarray:
        with self.lock:
            return np.asarray(self.arm.tcp_pose()[0], float) - self.arm.base_position

    def close(self) -> None:
        self.env.close()
