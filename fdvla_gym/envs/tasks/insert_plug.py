"""InsertPlug: insert the square plug held by the tool into a socket and seat it."""

from __future__ import annotations

from typing import Any

import numpy as np

from fdvla_gym.envs import geometry as geo
from fdvla_gym.envs.tasks.base import DOWN_QUAT, Expert, Task

PEG_HALF = 0.009  # the plug tool's square 18 mm peg (tools/make_urdf.py, tool "plug")
# Per-side clearance. PyBullet keeps a ~1 mm collision margin around convex shapes, so the
# effective clearance is about CLEARANCE_M - 1 mm: the hole is 21 mm for the 18 mm peg.
CLEARANCE_M = 0.0015
HOLE_HALF = PEG_HALF + CLEARANCE_M
HOLE_DEPTH_M = 0.028  # full insertion depth (peg tip on the hole bottom)
SOCKET_HALF = 0.04  # 80 x 80 mm socket block
SOCKET_BASE_M = 0.1  # block below the hole bottom (hidden in the table when the socket is low)
SOCKET_TOP_RANGE = (0.035, 0.06)  # m above the table, the socket height the tool must find
NOMINAL_SOCKET_TOP = 0.0475
SEAT_TOLERANCE_M = 0.002  # seated: within 2 mm of full depth
MAX_TILT_DEG = 3.0
SOCKET_FRICTION = 0.4
# The expert's vision-grade estimate of the socket x, y: error magnitude (m), bigger than the clearance.
ESTIMATE_ERROR_RANGE = (0.0005, 0.005)
ESTIMATE_TOP_STD = 0.002  # and of its height


class InsertPlugTask(Task):
    """A static socket with a square hole; the plug (peg) is part of the tool.

    Randomisation: socket x, y on the table, socket height (top 35-60 mm above the table),
    initial TCP pose above the socket. The socket is axis-aligned with the tool (the peg is
    square, yaw fixed). Success: the peg tip within 2 mm of the hole bottom (28 mm deep), inside
    the hole, tool tilt < 3 degrees.
    """

    name = "InsertPlug"
    instruction = "insert the plug into the socket"
    tool = "plug"

    def build_scene(self) -> None:
        wall = SOCKET_HALF - HOLE_HALF
        zc = -HOLE_DEPTH_M / 2
        off = HOLE_HALF + wall / 2
        body = (0.25, 0.27, 0.3, 1)
        boxes = [
            ((wall / 2, SOCKET_HALF, HOLE_DEPTH_M / 2), (off, 0.0, zc), body),
            ((wall / 2, SOCKET_HALF, HOLE_DEPTH_M / 2), (-off, 0.0, zc), body),
            ((HOLE_HALF, wall / 2, HOLE_DEPTH_M / 2), (0.0, off, zc), body),
            ((HOLE_HALF, wall / 2, HOLE_DEPTH_M / 2), (0.0, -off, zc), body),
            (
                (SOCKET_HALF, SOCKET_HALF, SOCKET_BASE_M / 2),
                (0.0, 0.0, -HOLE_DEPTH_M - SOCKET_BASE_M / 2),
                (0.1, 0.1, 0.1, 1),
            ),
        ]
        # body origin = centre of the hole mouth (socket top)
        self.socket = self.sim.create_compound(boxes, (0.45, 0.0, NOMINAL_SOCKET_TOP))
        self.sim.set_dynamics(self.socket, -1, lateralFriction=SOCKET_FRICTION)
        self.max_depth = 0.0

    def reset(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        x = rng.uniform(0.38, 0.55)
        y = rng.uniform(-0.15, 0.15)
        top = rng.uniform(*SOCKET_TOP_RANGE)
        self.params = {"socket_x": x, "socket_y": y, "socket_top": top}
        self.sim.reset_body_pose(self.socket, (x, y, top))
        self.max_depth = 0.0
        start = np.array(
            [
                x + rng.uniform(-0.06, 0.06),
                y + rng.uniform(-0.06, 0.06),
                top + rng.uniform(0.05, 0.12),
            ]
        )
        return start, DOWN_QUAT.copy()

    # ------------------------------------------------------------------ state

    def socket_position(self) -> np.ndarray:
        """World position of the hole mouth centre (socket top)."""
        pos, _ = self.sim.body_pose(self.socket)
        return pos

    def lateral_error(self) -> float:
        tcp, _ = self.robot.tcp_pose()
        return float(np.linalg.norm(tcp[:2] - self.socket_position()[:2]))

    def insertion_depth(self) -> float:
        """How far the peg tip is below the hole mouth, counted only while the tip is in the hole."""
        tcp, _ = self.robot.tcp_pose()
        hole = self.socket_position()
        # a peg in the hole is off centre by at most the clearance (+ margin for penetration)
        if np.max(np.abs(tcp[:2] - hole[:2])) > CLEARANCE_M + 0.001:
            return 0.0
        return float(np.clip(hole[2] - tcp[2], 0.0, HOLE_DEPTH_M))

    def tilt_deg(self) -> float:
        _, quat = self.robot.tcp_pose()
        return float(np.degrees(geo.rotation_angle_between(quat, DOWN_QUAT)))

    def on_control_step(self) -> None:
        self.max_depth = max(self.max_depth, self.insertion_depth())

    # ------------------------------------------------------------------ outcome

    def is_seated(self) -> bool:
        return bool(
            self.insertion_depth() >= HOLE_DEPTH_M - SEAT_TOLERANCE_M
            and self.tilt_deg() < MAX_TILT_DEG
        )

    def is_success(self) -> bool:
        return self.is_seated()

    def reward(self) -> float:
        tcp, _ = self.robot.tcp_pose()
        hole = self.socket_position()
        lateral = float(np.linalg.norm(tcp[:2] - hole[:2]))
        above = max(tcp[2] - hole[2], 0.0)
        reach = -2.0 * lateral - 0.5 * above
        insert = 3.0 * self.insertion_depth() / HOLE_DEPTH_M
        return float(reach + insert + (5.0 if self.is_seated() else 0.0))

    def metrics(self) -> dict[str, Any]:
        return {
            "insertion_depth_m": self.insertion_depth(),
            "max_insertion_depth_m": self.max_depth,
            "lateral_error_m": self.lateral_error(),
            "tilt_deg": self.tilt_deg(),
            "seated": self.is_seated(),
            "socket_top_m": self.params.get("socket_top", 0.0),
        }

    def make_expert(self, rng: np.random.Generator, use_force: bool = True) -> Expert:
        return InsertPlugExpert(self, rng, use_force)


class InsertPlugExpert(Expert):
    """Approach, find the hole by touch, insert, seat.

    The expert knows the socket only as a vision-grade estimate: x, y off by 0.5-5 mm (more
    than the 1.5 mm clearance in most episodes) and the height off by ~2 mm. With force: tare
    the sensor above the socket, descend until the measured push force shows contact, then
    (on the rim) run a spiral search with a light downward force until the peg drops into the
    hole (depth jump + force drop), push down until the force rises again (bottomed out) and
    hold. Open loop: go to the estimate and push to the full depth of the nominal socket height.
    """

    def reset(self) -> None:
        rng = self.rng
        angle = rng.uniform(0.0, 2 * np.pi)
        magnitude = rng.uniform(*ESTIMATE_ERROR_RANGE)
        self.estimate_error = magnitude * np.array([np.cos(angle), np.sin(angle)])
        self.top_error = float(np.clip(rng.normal(0.0, ESTIMATE_TOP_STD), -0.004, 0.004))
        self.phase = "approach"
        self.speed = rng.uniform(0.008, 0.013)
        self.descend_rate = rng.uniform(0.002, 0.003)
        self.hover = rng.uniform(0.012, 0.02)
        self.contact_n = rng.uniform(2.5, 3.5)
        self.search_press = rng.uniform(0.006, 0.008)  # target below the rim: ~4 N at 600 N/m
        self.spiral_pitch = rng.uniform(0.0018, 0.0024)
        self.spiral_speed = rng.uniform(0.001, 0.0015)
        self.insert_rate = rng.uniform(0.0015, 0.0025)
        self.seat_n = rng.uniform(5.0, 7.0)
        self.theta = 0.0
        self.baseline = 0.0
        self.tare_steps = 0
        self.contact_z = 0.0
        self.hole_xy = np.zeros(2)
        self.goal_z = 0.0
        self.push_z = 0.0
        self.steps = 0

    def estimate(self) -> tuple[np.ndarray, float]:
        """(x, y) and top height of the socket as the expert believes them."""
        task: InsertPlugTask = self.task
        pos = task.socket_position()
        if self.use_force:
            return pos[:2] + self.estimate_error, float(pos[2] + self.top_error)
        return pos[:2] + self.estimate_error, NOMINAL_SOCKET_TOP

    def push_force(self) -> float:
        """Measured downward push on the surface (N, > 0 pushing), tare removed."""
        return float(-self.task.sensor.measured_window()[:, 2].mean()) - self.baseline

    def act(self, obs: dict) -> np.ndarray:
        robot = self.task.robot
        est_xy, est_top = self.estimate()
        tcp, _ = robot.tcp_pose()
        self.steps += 1
        # open loop: hover high enough for the tallest socket (it cannot know the height)
        hover = (
            self.hover if self.use_force else self.hover + SOCKET_TOP_RANGE[1] - NOMINAL_SOCKET_TOP
        )
        above = np.array([est_xy[0], est_xy[1], est_top + hover])
        if self.phase == "approach":
            action = self.move_toward(above, self.speed)
            if (
                np.linalg.norm(robot.target_pos - above) < 0.001
                and np.linalg.norm(tcp - above) < 0.002
            ):
                self.phase = "settle"
        elif self.phase == "settle":  # let the arm settle; with force, zero the sensor (drift bias)
            action = self.move_toward(above, self.speed)
            self.tare_steps += 1
            if self.tare_steps >= 3:
                if self.use_force:
                    self.baseline = float(-self.task.sensor.measured_window()[:, 2].mean())
                self.phase = "descend" if self.use_force else "plunge"
        elif self.phase == "plunge":  # open loop: to the nominal full depth (+3 mm), then hold
            goal = np.array([est_xy[0], est_xy[1], est_top - HOLE_DEPTH_M - 0.003])
            action = self.move_toward(goal, self.descend_rate)
        elif self.phase == "descend":
            goal = np.array([est_xy[0], est_xy[1], est_top - HOLE_DEPTH_M - 0.02])
            action = self.move_toward(goal, self.descend_rate)
            if self.push_force() > self.contact_n:
                self.contact_z = float(tcp[2])
                if self.contact_z < est_top - 0.01:  # went straight into the hole: seat it
                    self._start_insert(tcp)
                else:
                    self.center = est_xy.copy()
                    self.phase = "search"
        elif self.phase == "search":
            push = self.push_force()
            drop = self.contact_z - float(tcp[2])
            # in the hole: the tip sank below the rim and the rim's reaction force is gone
            if (drop > 0.003 and push < self.contact_n) or drop > 0.006:
                self._start_insert(tcp)
                action = self.move_toward(np.array([tcp[0], tcp[1], self.push_z]), 0.01)
            else:
                r = self.spiral_pitch * self.theta / (2 * np.pi)
                self.theta += self.spiral_speed / max(r, 0.001)
                r = self.spiral_pitch * self.theta / (2 * np.pi)
                if r > 0.009:  # searched past any plausible error: start over
                    self.theta = 0.0
                xy = self.center + r * np.array([np.cos(self.theta), np.sin(self.theta)])
                goal = np.array([xy[0], xy[1], self.contact_z - self.search_press])
                action = self.move_toward(goal, 0.006)
        elif self.phase == "insert":
            self.push_z -= self.insert_rate
            goal = np.array([self.hole_xy[0], self.hole_xy[1], self.push_z])
            action = self.move_toward(goal, 0.01)
            if self.push_force() > self.seat_n:  # bottomed out: the push force rises
                self.phase = "hold"
                self.goal_z = float(tcp[2]) - 0.003
        else:  # hold: a light push on the seated plug
            action = self.move_toward(
                np.array([self.hole_xy[0], self.hole_xy[1], self.goal_z]), 0.005
            )
        return self.orientation_hold(action)

    def _start_insert(self, tcp: np.ndarray) -> None:
        self.hole_xy = tcp[:2].copy()
        self.push_z = float(tcp[2])
        self.phase = "insert"


def _env_class():
    from fdvla_gym.envs.env import ContactRichEnv

    class InsertPlugEnv(ContactRichEnv):
        """Insert the plug into the socket (``fdvla_gym/InsertPlug-v0``).

        **Description.** A UR5e holds a square 18 mm plug (peg, rigid part of the tool) above a
        socket with a 21 mm square hole, 28 mm deep. The 1.5 mm per-side clearance (about 0.5 mm
        effective with PyBullet's collision margin) is below what vision at 128 x 128 resolves:
        the F/T reading tells the peg resting on the rim from the peg dropping into the hole,
        and the force rising when it bottoms out (seated).

        **Action space.** ``Box(-1, 1, (7,))``: TCP delta translation (x 1.5 cm), delta rotation
        axis-angle (x 0.05 rad), gripper (unused: the plug is held rigidly, reported in the state).

        **Observation space.** ``Dict``: ``images`` {main, wrist} (H, W, 3) uint8; ``state`` (26,);
        ``force`` (window, 6) (absent with ``force_sensor="none"``); ``instruction``; plus
        ``depth`` / ``point_cloud`` by ``obs_mode``. See :mod:`fdvla_gym.spec`.

        **Randomisation.** Socket x/y on the table, socket height (top 35-60 mm above the table),
        initial TCP pose above the socket. Socket yaw is fixed (aligned with the square peg).

        **Success.** Plug seated: peg tip within 2 mm of the hole bottom (insertion depth >= 26 mm),
        inside the hole, tool tilt < 3 degrees. ``info`` has ``insertion_depth_m``,
        ``max_insertion_depth_m``, ``lateral_error_m``, ``tilt_deg``, ``seated``. Episode ends
        (terminated) on success; 200 steps (10 s) limit.

        **Arguments.** As :class:`~fdvla_gym.envs.env.ContactRichEnv`.
        """

        def __init__(self, **kwargs):
            super().__init__(InsertPlugTask(), **kwargs)

    return InsertPlugEnv


InsertPlugEnv = _env_class()
