"""Software safety layer that wraps any :class:`~fdvla_gym.deploy.robots.base.Robot`.

**This is not a safety-rated system.** It catches policy mistakes early (a NaN, a jump, a drift
out of the workspace, pushing too hard); the robot controller's own limits (UR safety
configuration, protective stop, the physical e-stop) remain the real safeguard.

Per action, in this order (every change is a :class:`SafetyEvent`):

1. latched? -> nothing is sent (a hold is returned); the latch clears only by :meth:`rearm`;
2. robot fault (protective / emergency stop reported by ``status()``) -> stop and latch;
3. wrong shape or non-finite values -> rejected, the hold-still action is sent instead;
4. force ``|F|`` / torque ``|T|`` of ``robot.wrench()``: at or above the hard limit -> stop and
   latch; between soft and hard -> the motion is scaled by ``(hard - x) / (hard - soft)``;
5. per-step motion cap: translation norm <= ``max_step_translation_m``, rotation norm <=
   ``max_step_rotation_rad`` (scaled down, direction kept);
6. workspace box: the commanded position (reference + delta) is clamped into
   ``[workspace_low, workspace_high]`` (a robot already outside may only move back in);
7. orientation cone: the tool z-axis stays within ``cone_half_angle_rad`` of the cone axis
   (captured at :meth:`reset` unless given); a rotation that would leave it is scaled down.

A watchdog thread stops and latches when no action arrives for ``watchdog_timeout_s`` while
armed (it is armed by the first action after :meth:`reset` / :meth:`rearm` and disarmed by
:meth:`idle`). :meth:`estop` is a latched software e-stop; :meth:`trip_watchdog` latches the
watchdog from outside (the runtime, when a local policy hangs). Limits are on by default.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from fdvla_gym import spec
from fdvla_gym.deploy.robots.base import Robot

LATCHING = ("force_limit", "torque_limit", "watchdog", "estop", "robot_fault")
EVENT_KINDS = (
    "rejected_action", "force_scaled", "motion_capped", "workspace_clamped",
    "orientation_limited", "blocked", "rearmed", *LATCHING,
)  # fmt: skip


def _default_low() -> np.ndarray:
    from fdvla_gym.envs import env as env_module

    return np.asarray(env_module.WORKSPACE_LOW, float).copy()


def _default_high() -> np.ndarray:
    from fdvla_gym.envs import env as env_module

    return np.asarray(env_module.WORKSPACE_HIGH, float).copy()


@dataclass
class SafetyLimits:
    """Limits (base frame, SI units). Defaults: the env's workspace and per-step limits, the
    UR5e F/T range (50 N / 10 Nm) for the hard limits, a 45 degree cone, a 1 s watchdog.

    Contact approach: the downward (base -z, the tool's approach direction) motion per step is
    capped at ``contact_step_m`` while the measured |F| is at least ``contact_force_n``, when |F|
    rose by ``contact_force_rate_n`` or more since the previous step, and within
    ``surface_distance_m`` above a declared surface at base height ``surface_z`` (TCP z; None:
    none declared). Against a stiff arm (8 kN/m) 1 mm per step adds about 8 N, so the force
    limits see the force coming instead of one step jumping past them."""

    max_step_translation_m: float = 0.015
    max_step_rotation_rad: float = 0.05
    workspace_low: np.ndarray = field(default_factory=_default_low)
    workspace_high: np.ndarray = field(default_factory=_default_high)
    cone_half_angle_rad: float = float(np.deg2rad(45.0))
    cone_axis: np.ndarray | None = None
    force_soft_n: float = 30.0
    force_hard_n: float = 45.0
    torque_soft_nm: float = 4.0
    torque_hard_nm: float = 8.0
    watchdog_timeout_s: float = 1.0
    contact_force_n: float = 8.0
    contact_force_rate_n: float = 6.0
    contact_step_m: float = 0.001
    surface_z: float | None = None
    surface_distance_m: float = 0.02

    def __post_init__(self) -> None:
        self.workspace_low = np.asarray(self.workspace_low, float).reshape(3)
        self.workspace_high = np.asarray(self.workspace_high, float).reshape(3)
        if not (self.workspace_low < self.workspace_high).all():
            raise ValueError("workspace_low must be below workspace_high on every axis")
        for name in ("max_step_translation_m", "max_step_rotation_rad", "watchdog_timeout_s",
                     "contact_step_m", "contact_force_rate_n"):  # fmt: skip
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if not (
            0 < self.force_soft_n < self.force_hard_n
            and 0 < self.torque_soft_nm < self.torque_hard_nm
        ):
            raise ValueError("force/torque limits need 0 < soft < hard")


@dataclass(frozen=True)
class SafetyEvent:
    """One intervention: ``kind`` (see :data:`EVENT_KINDS`), when, whether it latched, detail."""

    kind: str
    time: float
    latched: bool
    detail: str = ""


class SafetyLayer(Robot):
    """Wrap ``robot``; every :class:`Robot` call passes through, actions through the checks."""

    def __init__(self, robot: Robot, limits: SafetyLimits | None = None) -> None:
        self.robot = robot
        self.limits = limits or SafetyLimits()
        self.name = f"safe:{robot.name}"
        self.action_scale = robot.action_scale
        self.control_hz = robot.control_hz
        self.events: list[SafetyEvent] = []
        self.latched: SafetyEvent | None = None
        self._cone_axis = None if self.limits.cone_axis is None else _unit(self.limits.cone_axis)
        self._lock = threading.RLock()
        self._last_feed = time.monotonic()
        self._armed = False
        self._closing = threading.Event()
        self._watchdog: threading.Thread | None = None  # started by the first action
        self._force_n: float | None = None  # |F| at this step and the previous one
        self._prev_force_n: float | None = None

    # ------------------------------------------------------------------ pass-through
    def connect(self) -> None:
        self.robot.connect()

    def reset(self, seed: int | None = None) -> None:
        """Start an episode on the robot. A latched stop stays latched."""
        with self._lock:
            self._armed = False
            self._force_n = self._prev_force_n = None
            self.robot.reset(seed)
            if self.limits.cone_axis is None:
                _, quat = self.robot.reference_pose()
                self._cone_axis = Rotation.from_quat(quat).as_matrix()[:, 2]

    def get_observation(self) -> dict[str, Any]:
        return self.robot.get_observation()

    def status(self) -> dict[str, Any]:
        st = dict(self.robot.status())
        st["safety_latched"] = None if self.latched is None else self.latched.kind
        return st

    def reference_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.robot.reference_pose()

    def wrench(self) -> np.ndarray | None:
        return self.robot.wrench()

    def stop(self) -> None:
        self.robot.stop()

    def disconnect(self) -> None:
        """Stop the watchdog thread and disconnect the robot."""
        self._closing.set()
        self.robot.disconnect()

    # ------------------------------------------------------------------ latches
    def estop(self, detail: str = "software e-stop") -> None:
        """Latched software e-stop: stop now; nothing moves until :meth:`rearm`."""
        self._latch("estop", detail)

    def trip_watchdog(self, detail: str) -> None:
        """Stop and latch as the watchdog (e.g. the policy did not answer in time)."""
        self._latch("watchdog", detail)

    def rearm(self) -> None:
        """Clear a latched stop (explicit, by a person). Refused while the robot reports a fault."""
        with self._lock:
            st = self.robot.status()
            for fault in ("protective_stop", "emergency_stop"):
                if st.get(fault):
                    raise RuntimeError(f"cannot re-arm: the robot still reports {fault}")
            if self.latched is not None:
                self._event("rearmed", False, f"cleared {self.latched.kind}")
            self.latched = None
            self._armed = False

    def idle(self) -> None:
        """Disarm the watchdog (between episodes); the next action re-arms it."""
        self._armed = False

    def _latch(self, kind: str, detail: str) -> None:
        with self._lock:
            try:
                self.robot.stop()
            finally:
                if self.latched is None:
                    self.latched = self._event(kind, True, detail)
                self._armed = False

    def _event(self, kind: str, latched: bool, detail: str = "") -> SafetyEvent:
        event = SafetyEvent(kind, time.monotonic(), latched, detail)
        self.events.append(event)
        return event

    def _watch(self) -> None:
        while not self._closing.wait(min(0.02, self.limits.watchdog_timeout_s / 4)):
            if self._armed and self.latched is None:
                idle = time.monotonic() - self._last_feed
                if idle > self.limits.watchdog_timeout_s:
                    self._latch("watchdog", f"no action for {idle:.3f} s")

    # ------------------------------------------------------------------ actions
    def send_action(self, action: np.ndarray) -> np.ndarray:
        with self._lock:
            self._last_feed = time.monotonic()
            if self._watchdog is None and not self._closing.is_set():
                self._watchdog = threading.Thread(
                    target=self._watch, name="safety-watchdog", daemon=True
                )
                self._watchdog.start()
            if self.latched is None:
                self._armed = True
                self._check_faults()
            if self.latched is not None:
                if not self.events or self.events[-1].kind != "blocked":
                    self._event("blocked", False, f"latched by {self.latched.kind}")
                return self.robot.hold_action()
            safe = self.filter(action)
            if safe is None:
                return self.robot.hold_action()
            return self.robot.send_action(safe)

    def check_faults(self) -> SafetyEvent | None:
        """Latch now if the robot reports a protective / emergency stop or a lost link."""
        with self._lock:
            if self.latched is None:
                self._check_faults()
            return self.latched

    def _check_faults(self) -> None:
        st = self.robot.status()
        for fault in ("protective_stop", "emergency_stop"):
            if st.get(fault):
                self._latch("robot_fault", fault)
                return
        if st.get("connected") is False:
            self._latch("robot_fault", "robot disconnected")

    def filter(self, action: Any) -> np.ndarray | None:
        """The action made safe, or None when the layer stopped and latched instead."""
        arr = _as_action(action)
        if arr is None:
            self._event(
                "rejected_action",
                False,
                f"not a finite ({spec.ACTION_DIM},) action: {action!r:.80}",
            )
            arr = self.robot.hold_action()
        arr = np.clip(arr, -1.0, 1.0).astype(np.float64)
        scale = self._force_scale()
        if scale is None:
            return None
        delta = arr[:3] * self.action_scale.translation_m * scale
        rot = arr[3:6] * self.action_scale.rotation_rad * scale
        delta, rot = self._cap(delta, rot)
        pos, quat = self.robot.reference_pose()
        delta = self._approach(np.asarray(pos, float), delta)
        delta = self._workspace(np.asarray(pos, float), delta)
        rot = self._orientation(np.asarray(quat, float), rot)
        out = arr.copy()
        out[:3] = delta / self.action_scale.translation_m
        out[3:6] = rot / self.action_scale.rotation_rad
        return np.clip(out, -1.0, 1.0).astype(np.float32)

    def _force_scale(self) -> float | None:
        w = self.robot.wrench()
        self._prev_force_n, self._force_n = self._force_n, None
        if w is None:
            return 1.0
        w = np.asarray(w, float)
        lim = self.limits
        force, torque = float(np.linalg.norm(w[:3])), float(np.linalg.norm(w[3:6]))
        self._force_n = force
        if not np.isfinite([force, torque]).all() or force >= lim.force_hard_n:
            self._latch("force_limit", f"|F| = {force:.1f} N >= {lim.force_hard_n} N")
            return None
        if torque >= lim.torque_hard_nm:
            self._latch("torque_limit", f"|T| = {torque:.2f} Nm >= {lim.torque_hard_nm} Nm")
            return None
        scale = min(
            1.0,
            (lim.force_hard_n - force) / (lim.force_hard_n - lim.force_soft_n),
            (lim.torque_hard_nm - torque) / (lim.torque_hard_nm - lim.torque_soft_nm),
        )
        if scale < 1.0:
            self._event(
                "force_scaled", False, f"|F| {force:.1f} N, |T| {torque:.2f} Nm: x{scale:.2f}"
            )
        return scale

    def _cap(self, delta: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lim = self.limits
        capped = False
        for vec, cap in ((delta, lim.max_step_translation_m), (rot, lim.max_step_rotation_rad)):
            norm = float(np.linalg.norm(vec))
            if norm > cap:
                vec *= cap / norm * (1 - 1e-9)
                capped = True
        if capped:
            self._event("motion_capped", False)
        return delta, rot

    def _approach(self, pos: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """Cap the downward motion near contact (see :class:`SafetyLimits`)."""
        lim = self.limits
        force, prev = self._force_n, self._prev_force_n
        floor, why = None, ""
        if force is not None and force >= lim.contact_force_n:
            floor, why = pos[2] - lim.contact_step_m, f"in contact, |F| {force:.1f} N"
        elif force is not None and prev is not None and force - prev >= lim.contact_force_rate_n:
            floor, why = pos[2] - lim.contact_step_m, f"|F| rising {force - prev:.1f} N/step"
        elif lim.surface_z is not None:
            band_top = lim.surface_z + lim.surface_distance_m
            floor, why = min(pos[2], band_top) - lim.contact_step_m, "near the declared surface"
        if floor is not None and pos[2] + delta[2] < floor:
            delta = delta.copy()
            delta[2] = floor - pos[2]
            self._event("motion_capped", False, f"contact approach ({why})")
        return delta

    def _workspace(self, pos: np.ndarray, delta: np.ndarray) -> np.ndarray:
        lo = np.minimum(self.limits.workspace_low, pos)
        hi = np.maximum(self.limits.workspace_high, pos)
        target = np.clip(pos + delta, lo, hi)
        if not np.allclose(target, pos + delta, atol=1e-12):
            self._event("workspace_clamped", False, f"target {np.round(pos + delta, 4).tolist()}")
        return target - pos

    def _orientation(self, quat: np.ndarray, rot: np.ndarray) -> np.ndarray:
        if self._cone_axis is None or not np.any(rot):
            return rot
        start = Rotation.from_quat(quat)
        limit = max(self.limits.cone_half_angle_rad, self.tilt(start))
        if self.tilt(Rotation.from_rotvec(rot) * start) <= limit:
            return rot
        lo, hi = 0.0, 1.0  # largest fraction of the rotation that stays inside the cone
        for _ in range(20):
            mid = 0.5 * (lo + hi)
            if self.tilt(Rotation.from_rotvec(rot * mid) * start) <= limit:
                lo = mid
            else:
                hi = mid
        self._event("orientation_limited", False, f"rotation scaled x{lo:.3f}")
        return rot * lo

    def tilt(self, rotation: Rotation) -> float:
        """Angle (rad) between the tool z-axis of ``rotation`` and the cone axis."""
        z = rotation.as_matrix()[:, 2]
        return float(np.arccos(np.clip(np.dot(z, self._cone_axis), -1.0, 1.0)))

    def hold_action(self) -> np.ndarray:
        return self.robot.hold_action()


def _as_action(action: Any) -> np.ndarray | None:
    try:
        arr = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if arr.shape != (spec.ACTION_DIM,) or not np.isfinite(arr).all():
        return None
    return arr


def _unit(v: Any) -> np.ndarray:
    v = np.asarray(v, float).reshape(3)
    return v / np.linalg.norm(v)
