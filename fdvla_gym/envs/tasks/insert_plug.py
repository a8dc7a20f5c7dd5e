"""InsertPlug: insert the square plug held by the tool into a socket and seat it."""

from __future__ import annotations

from typing import Any

import numpy as np

from fdvla_gym.envs import geometry as geo
from fdvla_gym.envs.env import ContactRichEnv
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
SEAT_TOLERANCE_M = 0.0025  # seated: within 2.5 mm of full depth (the collision margin takes ~1)
MAX_TILT_DEG = 3.0
SOCKET_FRICTION = 0.4
# What the cameras resolve of the socket: the experts' vision-grade estimate of its x, y is
# off by this much (m), more than the clearance, and its height by ESTIMATE_TOP_STD.
ESTIMATE_ERROR_RANGE = (0.0005, 0.005)
ESTIMATE_TOP_STD = 0.003
# The contact spring at the hole bottom: the last SEAT_TRAVEL_M of insertion needs a hidden
# push (the plug "clicks" in); a lateral force above JAM_FORCE_N with the peg in the hole jams it.
SEAT_FORCE_RANGE = (10.0, 30.0)  # N
SEAT_TRAVEL_M = 0.004
JAM_FORCE_N = 25.0
# the detent is checked every physics step once the peg is this deep (control-step depth)
DETENT_WATCH_DEPTH_M = HOLE_DEPTH_M - SEAT_TOLERANCE_M - SEAT_TRAVEL_M - 0.02


class InsertPlugTask(Task):
    """A static socket with a square hole; the plug (peg) is part of the tool.

    Why force decides: the socket position is known only to what the cameras resolve (a few
    millimetres, more than the clearance), so the hole is found by touch (spiral search under a
    light force on the rim); the contacts at the hole bottom need a hidden push (10-30 N) over
    the 4 mm detent to click in; pressing too hard trips the 50 N protective stop, and a lateral
    force above 25 N with the peg in the hole jams it (the episode fails). Visible cue: the
    plug's seating depth.

    Randomisation: socket x, y on the table, socket height (top 35-60 mm above the table),
    hidden seat force, initial TCP pose above the socket. The socket is axis-aligned with the
    tool (the peg is square, yaw fixed). Success: clicked in, the peg tip within 2 mm of the
    hole bottom (28 mm deep), inside the hole, tool tilt < 3 degrees.
    """

    name = "InsertPlug"
    instruction = "insert the plug into the socket"
    tool = "plug"
    # "blind" (the strongest vision-only strategy) is the plunge: on the calibration seeds 0-39 it
    # succeeds 10/40 where the encoder-only spiral ("blind_spiral") succeeds 0/40
    # "proprioceptive": the force strategy with the impedance controller's deflection as its
    # force estimate (no F/T, no joint torques)
    expert_strategies = ("force", "proprioceptive", "blind", "blind_spiral")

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
        self._socket_pos = np.array([0.45, 0.0, NOMINAL_SOCKET_TOP])
        self._control_depth = 0.0
        self.clicked = self.jammed = False
        self.seat_push = 0.0

    def reset(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        x = rng.uniform(0.38, 0.55)
        y = rng.uniform(-0.15, 0.15)
        top = rng.uniform(*SOCKET_TOP_RANGE)
        self.params = {
            "socket_x": x,
            "socket_y": y,
            "socket_top": top,
            "seat_force": rng.uniform(*SEAT_FORCE_RANGE),
        }
        self.sim.reset_body_pose(self.socket, (x, y, top))
        self.max_depth = 0.0
        self.clicked = False
        self.jammed = False
        self.seat_push = 0.0
        self._control_depth = 0.0
        self._socket_pos = np.array([x, y, top])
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
        """World position of the hole mouth centre (socket top); the socket is static."""
        return self._socket_pos.copy()

    def lateral_error(self) -> float:
        tcp, _ = self.robot.tcp_pose()
        return geo.norm(tcp[:2] - self.socket_position()[:2])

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

    def on_physics_step(self) -> None:
        # the detent is far below while the peg is well above it (at most 2 cm per control step)
        if self.clicked or self._control_depth < DETENT_WATCH_DEPTH_M:
            return
        depth = self.insertion_depth()
        self.seat_push = 0.0
        start = HOLE_DEPTH_M - SEAT_TOLERANCE_M - SEAT_TRAVEL_M
        if self.clicked or depth < start:
            return
        progress = (depth - start) / SEAT_TRAVEL_M
        if progress >= 0.75:  # past the detent's crest: it clicks in
            self.clicked = True
            return
        # the contact spring's detent: resistance rises to the seat force, then gives
        tcp, _ = self.robot.tcp_pose()
        self.seat_push = self.params["seat_force"] * progress / 0.75
        self.sim.apply_force(self.robot.body, self.robot.tcp_link, (0, 0, self.seat_push), tcp)

    def on_control_step(self) -> None:
        self._control_depth = self.insertion_depth()
        self.max_depth = max(self.max_depth, self._control_depth)
        if self._control_depth > 0.003 and not self.jammed:
            lateral = geo.row_norms(self.sensor.true_window(12)[:, :2])
            self.jammed = bool(np.median(lateral) > JAM_FORCE_N)

    def is_failed(self) -> bool:
        return self.jammed

    # ------------------------------------------------------------------ outcome

    def is_seated(self) -> bool:
        return bool(
            self.clicked
            and not self.jammed
            and self.insertion_depth() >= HOLE_DEPTH_M - SEAT_TOLERANCE_M
            and self.tilt_deg() < MAX_TILT_DEG
        )

    def is_success(self) -> bool:
        return self.is_seated()

    def reward(self) -> float:
        tcp, _ = self.robot.tcp_pose()
        hole = self.socket_position()
        lateral = geo.norm(tcp[:2] - hole[:2])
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
            "clicked": bool(self.clicked),
            "jammed": bool(self.jammed),
            "seat_force_n": self.params.get("seat_force", 0.0),
        }

    def make_expert(self, rng: np.random.Generator, strategy: str = "force") -> Expert:
        return InsertPlugExpert(self, rng, strategy)


class InsertPlugExpert(Expert):
    """Approach the socket as the cameras see it, find the hole, insert, click in, hold.

    Every strategy knows the socket only as a vision-grade estimate: x, y off by 0.5-5 mm
    (more than the clearance in most episodes) and the height off by ~3 mm. ``force``: tare
    the sensor above the socket, descend until the push force shows contact, run a spiral
    search holding a light force on the rim until the peg drops into the hole, push down,
    ramp the push until the contacts click in (the push force drops), then hold lightly.
    ``blind`` (the strongest vision-only strategy: no contact sensing): plunge at the estimate to the estimated full
    depth and hold; it succeeds when the estimate falls within the clearance. ``blind_spiral``:
    descend to a fixed depth below the estimated rim, run the force strategy's spiral at that
    height and detect the hole from the measured TCP height (encoder proprioception), then push
    to a fixed depth below the estimated hole bottom and hold (it seated the plug in none of
    the 40 calibration episodes, seeds 0-39).

    ``proprioceptive`` (no F/T sensor, no joint torques, no hidden parameter): the force
    strategy with every force it reads estimated from the impedance controller's deflection,
    ``K * (tcp - target)``: ``K`` the controller's public translational stiffness
    (``robot.gains``), ``tcp`` the measured TCP position (joint encoders, ``robot.tcp_pose()``),
    ``target`` its own last command (``robot.target_pos``). The push (z) and the lateral force
    (x, y) are tared on the free-air deflection once the TCP has come to rest above the socket
    (< 0.05 mm per step); contact is called only once the descent has gone on at one speed for
    :attr:`STEADY_STEPS` steps (a command that changes speed makes the arm lag by a few
    newtons' worth). Besides that it reads what every strategy reads: the vision-grade socket
    estimate (:meth:`estimate`). Calibrated on the training seeds 0-99: 99/100 (one protective
    stop).
    """

    BLIND_SEARCH_DEPTH_M = 0.003  # below the estimated rim
    BLIND_PUSH_M = 0.003  # below the estimated hole bottom
    STEADY_STEPS = 3  # proprioceptive: descent steps at one speed before contact is called

    def reset(self) -> None:
        rng = self.rng
        angle = rng.uniform(0.0, 2 * np.pi)
        magnitude = rng.uniform(*ESTIMATE_ERROR_RANGE)
        self.estimate_error = magnitude * np.array([np.cos(angle), np.sin(angle)])
        self.top_error = float(np.clip(rng.normal(0.0, ESTIMATE_TOP_STD), -0.008, 0.008))
        if self.exact_estimate:  # drawn all the same: the other parameters keep their values
            self.estimate_error, self.top_error = np.zeros(2), 0.0
        self.phase = "approach"
        self.speed = rng.uniform(0.008, 0.013)
        self.hover = rng.uniform(0.012, 0.02)
        self.contact_n = rng.uniform(2.5, 3.5)
        self.search_n = rng.uniform(4.0, 6.0)
        self.spiral_pitch = rng.uniform(0.0018, 0.0024)
        self.spiral_speed = rng.uniform(0.001, 0.0015)
        self.insert_rate = rng.uniform(0.0015, 0.0025)
        self.seat_n = rng.uniform(5.0, 7.0)
        self.theta = 0.0
        self.baseline = 0.0
        self.lateral_tare = np.zeros(2)  # proprioceptive: the free-air lateral deflection
        self.steady_steps, self.last_rate = 0, 0.0  # proprioceptive: the descent's speed
        self._last_tcp = np.zeros(3)  # proprioceptive: the settle's last TCP position
        self.tare_steps = 0
        self.contact_z = 0.0
        self.search_z = 0.0
        self.hole_xy = np.zeros(2)
        self.push_z = 0.0
        self.seat_start_z = 0.0
        self.peak = 0.0
        self.peak_z = 0.0
        self._labelled_xy: np.ndarray | None = None  # shadow: where the last label moved to

    def estimate(self) -> tuple[np.ndarray, float]:
        """(x, y) and top height of the socket as the cameras resolve them."""
        pos = self.task.socket_position()
        return pos[:2] + self.estimate_error, float(pos[2] + self.top_error)

    def lateral_force(self) -> np.ndarray:
        """(2,) measured lateral force on the tool in the world frame [N]."""
        if self.strategy == "proprioceptive":
            return self.deflection_force()[:2] - self.lateral_tare
        wrench = self.task.sensor.measured_window()[-12:, :3].mean(axis=0)
        return (self.task.robot.tool_frame_rotation() @ wrench)[:2]

    @property
    def feels_contact(self) -> bool:
        """The strategy senses contact: from the F/T sensor or from the arm's deflection."""
        return self.use_force or self.strategy == "proprioceptive"

    def deflection_force(self) -> np.ndarray:
        """(3,) force on the tool estimated from the encoders and the own command [N]:
        ``K * (tcp - target)`` (``K`` the controller's public translational stiffness)."""
        robot = self.task.robot
        tcp, _ = robot.tcp_pose()
        return robot.gains.translational_stiffness * (tcp - robot.target_pos)

    def _still(self, tcp: np.ndarray) -> bool:
        """Proprioceptive: the TCP has come to rest (< 0.05 mm since the last step), so that
        the tare is the free-air deflection, not the approach's lag; other strategies: True."""
        if self.strategy != "proprioceptive":
            return True
        moved = float(np.linalg.norm(tcp - self._last_tcp))
        self._last_tcp = tcp.copy()
        return moved < 5e-5

    def push_force(self) -> float:
        """Measured downward push on the surface (N, > 0 pushing), tare removed."""
        if self.strategy == "proprioceptive":
            return float(self.deflection_force()[2] - self.baseline)
        return float(-self.task.sensor.measured_window()[-12:, 2].mean()) - self.baseline

    # shadow labelling (:meth:`sync`): the commanded TCP this far from the estimate, or this
    # far above the approach's hover pose, is off the socket: the approach starts again
    FAR_M = 0.02
    HIGH_M = 0.005
    # the peg counts as in the hole once its tip is this far below the mouth, within the
    # clearance (the search's own test: a 3 mm drop)
    IN_HOLE_M = 0.003
    RIM_M = 0.003  # a search goes on while the peg is this close above the rim
    SHADOW_SLIDE_M = 0.002  # the search's largest step on the rim (the spiral's are ~1.5 mm)
    HOLD_PUSH_M = 6.0 / 8000.0  # the hold's light push: ~6 N at the arm's 8 kN/m

    def sync(self) -> None:
        """Shadow labelling (``force``; the other strategies keep their own history).

        From the privileged state, in this order: a clicked-in plug in the hole is held with
        a light push (``hold``); a peg inside the hole (tip >= :attr:`IN_HOLE_M` below the
        mouth, within the clearance) is inserted and seated from where it is (``insert``, or
        ``seat`` going on from the commanded height); the peg touching the socket on the rim
        runs the spiral search from the commanded height (a running search keeps its centre
        and turn while its own labels move the arm; a new search, centred on the estimate,
        or one someone else moved resumes the spiral at its point nearest the commanded
        point, or at the centre when that is outside the spiral); off the socket
        (commanded TCP > :attr:`FAR_M` from the estimate) or above the hover pose, a
        descent, search or insertion starts the approach again; in the air just above the
        socket (more than :attr:`RIM_M` above the rim during a search) a search or insertion
        feels down again (``descend``). A phase entered here
        without the expert's own tare gets the tare it would have taken in free air.
        """
        if not self.use_force:
            return
        robot = self.task.robot
        tcp, _ = robot.tcp_pose()
        if self._peg_in_hole():
            self._sync_in_hole(tcp)
        elif self._on_socket(tcp):
            self._sync_on_rim(tcp)
        else:
            self._sync_in_air(tcp)
        if self.phase not in ("approach", "settle") and self.tare_steps < 3:
            self._privileged_tare()

    def _sync_in_air(self, tcp: np.ndarray) -> None:
        """Off the socket or high above it: approach again; just above it: feel down again."""
        robot = self.task.robot
        est_xy, est_top = self.estimate()
        above = np.array([est_xy[0], est_xy[1], est_top + self.hover + 0.008])
        far = np.linalg.norm(robot.target_pos[:2] - est_xy) > self.FAR_M
        high = tcp[2] > above[2] + self.HIGH_M
        if self.phase == "settle" and np.linalg.norm(robot.target_pos - above) > 0.002:
            self._restart_approach()  # moved away from the hover pose before the tare
        elif self.phase not in ("approach", "settle") and (far or high):
            self._restart_approach()
        elif self.phase in ("search", "insert", "seat", "hold"):
            self.phase = "descend"  # lifted off the rim or out of the hole

    def _peg_in_hole(self) -> bool:
        """The peg tip at least :attr:`IN_HOLE_M` inside the hole (privileged)."""
        return self.task.insertion_depth() >= self.IN_HOLE_M

    def _on_socket(self, tcp: np.ndarray) -> bool:
        """The peg on the socket's top (privileged): touching the socket with the tip not below
        the rim, or, while a search runs, over the socket within :attr:`RIM_M` above the rim
        (the peg chatters on the rim: contact comes and goes)."""
        task = self.task
        hole = task.socket_position()
        if tcp[2] < hole[2] - 0.002:
            return False
        over = np.max(np.abs(tcp[:2] - hole[:2])) <= SOCKET_HALF
        if self.phase == "search" and over and tcp[2] <= hole[2] + self.RIM_M:
            return True
        return bool(task.sim.contacts(task.robot.body, task.socket))

    def _sync_in_hole(self, tcp: np.ndarray) -> None:
        """Clicked in: hold lightly; else insert or seat from the current state."""
        robot = self.task.robot
        if self.task.clicked:
            if self.phase != "hold":
                self.hole_xy, self.push_z = tcp[:2].copy(), float(tcp[2])
            self.phase = "hold"
            # a light push a little below the peg: it creeps down to the hole bottom
            self.push_z = min(self.push_z, float(tcp[2]) - self.HOLD_PUSH_M)
            return
        if self.phase not in ("insert", "seat"):
            self._start_insert(tcp)
            self.peak, self.peak_z = 0.0, 0.0
            return
        if np.max(np.abs(self.hole_xy - tcp[:2])) > CLEARANCE_M:  # moved in the hole
            self.hole_xy = tcp[:2].copy()
        self.push_z = float(robot.target_pos[2])  # the push goes on from the commanded height

    def _sync_on_rim(self, tcp: np.ndarray) -> None:
        """Search on the rim from the commanded height and lateral position: a new search
        (centred on the estimate, the rim height where the peg is), or a running one whose last
        label was not what moved the arm, resumes the spiral at its point nearest the
        commanded one."""
        robot = self.task.robot
        self.search_z = float(robot.target_pos[2])
        if self.phase != "search":
            est_xy, _ = self.estimate()
            self.phase, self.center, self.contact_z = "search", est_xy.copy(), float(tcp[2])
            self._resume_spiral(robot.target_pos[:2])
            return
        labelled = self._labelled_xy
        if labelled is not None and np.linalg.norm(robot.target_pos[:2] - labelled) > 5e-4:
            self._resume_spiral(robot.target_pos[:2])  # someone else moved the arm

    def _resume_spiral(self, xy: np.ndarray) -> None:
        """Set :attr:`theta` to the spiral's point (radius pitch * theta / 2 pi around the
        centre) nearest ``xy``; outside the spiral (> 9 mm) it starts over at the centre."""
        offset = xy - self.center
        r = float(np.linalg.norm(offset))
        if r > 0.009:
            self.theta = 0.0
            return
        angle = float(np.arctan2(offset[1], offset[0])) % (2 * np.pi)
        candidates = np.array([0.0, *(angle + 2 * np.pi * np.arange(6))])
        radii = self.spiral_pitch * candidates / (2 * np.pi)
        self.theta = float(candidates[np.argmin(np.abs(radii - r))])

    def _restart_approach(self) -> None:
        """Back to the approach, the search, insertion and tare forgotten."""
        self.phase, self.tare_steps, self.theta = "approach", 0, 0.0
        self.peak, self.peak_z = 0.0, 0.0

    def _privileged_tare(self) -> None:
        """Stand-in for the settle's tare the expert did not take: the sensor's offset from the
        true wrench over the window (drift bias and noise, privileged), so that the push
        force reads the true contact force."""
        sensor = self.task.sensor
        offset = sensor.measured_window()[:, 2] - sensor.true_window()[:, 2]
        self.baseline = float(-offset.mean())
        self.tare_steps = 3

    def act(self, obs: dict) -> np.ndarray:
        if self.shadow:
            self.sync()
        robot = self.task.robot
        est_xy, est_top = self.estimate()
        tcp, _ = robot.tcp_pose()
        above = np.array([est_xy[0], est_xy[1], est_top + self.hover + 0.008])
        phase = self.phase
        if phase == "approach":
            action = self.move_toward(above, self.speed)
            if (
                np.linalg.norm(robot.target_pos - above) < 0.001
                and np.linalg.norm(tcp - above) < 0.002
            ):
                self.phase = "settle"
        elif phase == "settle":
            action = self._settle(above, tcp)
        elif phase == "plunge":
            goal = np.array([est_xy[0], est_xy[1], est_top - HOLE_DEPTH_M - self.BLIND_PUSH_M])
            action = self.move_toward(goal, 0.002)
        elif phase == "descend":
            action = self._descend(est_xy, est_top, tcp)
        elif phase == "blind_descend":
            self.search_z = est_top - self.BLIND_SEARCH_DEPTH_M
            goal = np.array([est_xy[0], est_xy[1], self.search_z])
            near = self.task.robot.target_pos[2] < est_top + 0.01
            action = self.move_toward(goal, 0.0004 if near else 0.002)
            if abs(robot.target_pos[2] - self.search_z) < 1e-4:
                # where the TCP came to rest (the rim, or air): the encoders' reference height
                self.contact_z, self.center = float(tcp[2]), est_xy.copy()
                self.phase = "search"
        elif phase == "search":
            action = self._search(tcp)
        elif phase == "insert":
            action = self._insert(tcp)
        elif phase == "seat":
            action = self._seat(tcp)
        else:  # hold: a light push on the seated plug
            action = self.move_toward(np.array([*self.hole_xy, self.push_z]), 0.005)
        action = self.orientation_hold(action)
        if self.shadow:
            self._labelled_xy = robot.target_pos[:2] + action[:2] * robot.max_translation_m
        return action

    def _settle(self, above: np.ndarray, tcp: np.ndarray) -> np.ndarray:
        """Let the arm settle above the socket; with force, zero the sensor (drift bias);
        proprioceptive, once at rest, tare the free-air deflection (sag)."""
        action = self.move_toward(above, self.speed)
        self.tare_steps += 1
        if self.tare_steps >= 3 and self._still(tcp):
            if self.use_force:
                self.baseline = float(-self.task.sensor.measured_window()[:, 2].mean())
            elif self.strategy == "proprioceptive":
                tare = self.deflection_force()
                self.baseline, self.lateral_tare = float(tare[2]), tare[:2].copy()
            feel = "descend" if self.feels_contact else "plunge"
            self.phase = {"blind_spiral": "blind_descend"}.get(self.strategy, feel)
        return action

    def _descend(self, est_xy, est_top, tcp) -> np.ndarray:
        rate = 0.002 if self.task.robot.target_pos[2] > est_top + 0.01 else 0.0004
        goal = np.array([est_xy[0], est_xy[1], est_top - HOLE_DEPTH_M - 0.02])
        action = self.move_toward(goal, rate)
        # proprioceptive: the arm lags a command that changed speed (a few newtons of
        # deflection without contact); call contact only once the descent's speed is steady
        self.steady_steps = self.steady_steps + 1 if rate == self.last_rate else 0
        self.last_rate = rate
        steady = self.use_force or self.steady_steps >= self.STEADY_STEPS
        if steady and self.push_force() > self.contact_n:
            self.contact_z = float(tcp[2])
            self.search_z = float(self.task.robot.target_pos[2])
            if self.contact_z < est_top - 0.01:  # went straight into the hole: seat it
                self._start_insert(tcp)
            else:
                self.center = est_xy.copy()
                self.phase = "search"
        return action

    def _search(self, tcp) -> np.ndarray:
        drop = self.contact_z - float(tcp[2])
        if self.feels_contact:
            push = self.push_force()
            # hold a light push on the rim: integral law on the target height
            self.search_z -= float(np.clip(1.2e-4 * (self.search_n - push), -5e-4, 5e-4))
            in_hole = (drop > 0.003 and push < self.contact_n) or drop > 0.006
        else:  # encoders only: the TCP sank well below the estimated rim
            in_hole = tcp[2] < self.contact_z - 0.0015
        if in_hole:
            self._start_insert(tcp)
            return self.move_toward(np.array([tcp[0], tcp[1], self.push_z]), 0.01)
        if self.feels_contact:  # a rim edge pushes the peg sideways: yield to it, don't advance
            lateral = self.lateral_force()
            if drop > 0.0015 or np.linalg.norm(lateral) > 6.0:  # sinking in: centre, no spiral
                self.center = self.center + lateral * 1.5e-4
                xy = self.task.robot.target_pos[:2] + lateral * 1.5e-4
                return self.move_toward(np.array([xy[0], xy[1], self.search_z]), 0.006)
        r = self.spiral_pitch * self.theta / (2 * np.pi)
        self.theta += self.spiral_speed / max(r, 0.001)
        r = self.spiral_pitch * self.theta / (2 * np.pi)
        if r > 0.009:  # searched past any plausible error: start over
            self.theta = 0.0
        xy = self.center + r * np.array([np.cos(self.theta), np.sin(self.theta)])
        # in shadow the spiral may start over far from where the arm was brought: slide there
        # (a jump across the hole catches its edge and trips the protective stop)
        cap = self.SHADOW_SLIDE_M if self.shadow else 0.006
        return self.move_toward(np.array([xy[0], xy[1], self.search_z]), cap)

    def _insert(self, tcp) -> np.ndarray:
        if not self.feels_contact:
            _, est_top = self.estimate()
            self.push_z = est_top - HOLE_DEPTH_M - self.BLIND_PUSH_M
            self.phase = "hold"
            return self.move_toward(np.array([*self.hole_xy, self.push_z]), 0.002)
        self.push_z -= self.insert_rate
        action = self.move_toward(np.array([*self.hole_xy, self.push_z]), 0.01)
        if self.push_force() > self.seat_n:  # reached the contacts: the push force rises
            self.push_z = float(self.task.robot.target_pos[2])
            self.seat_start_z = float(tcp[2])
            self.phase = "seat"
        return action

    def _seat(self, tcp) -> np.ndarray:
        """Ramp the push until the contacts give (the push force drops), then hold lightly."""
        push = self.push_force()
        if push > self.peak:
            self.peak, self.peak_z = push, float(tcp[2])
        # the detent gave: the push force dropped and the plug moved on
        if self.peak > 8.0 and push < self.peak - 3.0 and tcp[2] < self.peak_z - 0.0008:
            self.push_z = float(tcp[2]) - 6.0 / 8000.0
            self.phase = "hold"
        else:
            self.push_z -= 0.0003 * float(np.clip((45.0 - push) / 15.0, 0.1, 1.0))
        return self.move_toward(np.array([*self.hole_xy, self.push_z]), 0.005)

    def _start_insert(self, tcp: np.ndarray) -> None:
        self.hole_xy = tcp[:2].copy()
        self.push_z = float(tcp[2])
        self.phase = "insert"


class InsertPlugEnv(ContactRichEnv):
    """Insert the plug into the socket (``fdvla_gym/InsertPlug-v1``).

    **Description.** A UR5e holds a square 18 mm plug (peg, rigid part of the tool) above a
    socket with a 21 mm square hole, 28 mm deep. The 1.5 mm per-side clearance (about 0.5 mm
    effective with PyBullet's collision margin) is below what the cameras resolve: the F/T
    reading tells the peg resting on the rim from the peg dropping into the hole; the hole's
    contacts need a hidden push (10-30 N) to click in; over 50 N trips the protective stop and
    a lateral force over 25 N in the hole jams the plug. See :class:`InsertPlugTask`.

    **Action space.** ``Box(-1, 1, (7,))``: TCP delta translation (x 1.5 cm), delta rotation
    axis-angle (x 0.05 rad), gripper (unused: the plug is held rigidly, reported in the state).

    **Observation space.** ``Dict``: ``images`` {main, wrist} (H, W, 3) uint8; ``state``
    (26,) or (20,) with ``joint_torque="none"``; ``force`` (window, 6) (absent with
    ``force_sensor="none"``); ``instruction``; plus ``depth`` / ``point_cloud`` by ``obs_mode``.

    **Cameras.** The socket covers a median 76 pixels of the main camera at 64² and 297 at
    128² (seeds 5000-5004 at reset); the wrist camera beside the plug sees its seating depth.

    **Randomisation.** Socket x/y, socket height (top 35-60 mm above the table); hidden: seat
    force; initial TCP pose above the socket. Socket yaw is fixed (aligned with the square peg).

    **Success.** Clicked in and seated: peg tip within 2.5 mm of the hole bottom, inside the hole,
    tool tilt < 3 degrees. ``info`` has ``insertion_depth_m``, ``max_insertion_depth_m``,
    ``lateral_error_m``, ``tilt_deg``, ``seated``, ``clicked``, ``jammed``. The episode ends
    (terminated) on success, a jam or a protective stop; 200 steps (10 s) limit.

    **Arguments.** As :class:`~fdvla_gym.envs.env.ContactRichEnv`.
    """

    max_episode_steps = 200

    def __init__(self, **kwargs):
        super().__init__(InsertPlugTask(), **kwargs)
