"""CleanWhiteboard: wipe every marker scribble off a whiteboard on hidden-stiffness mounts."""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from fdvla_gym.envs import geometry as geo
from fdvla_gym.envs.env import ContactRichEnv
from fdvla_gym.envs.tasks.base import DOWN_QUAT, Expert, Task
from fdvla_gym.spec import PHYSICS_HZ

BOARD_HALF_XY = (0.15, 0.20)  # 30 x 40 cm
_BOARD_HALF_XY = np.array(BOARD_HALF_XY)
BOARD_HALF_THICKNESS = 0.008  # a 16 mm board on a stand (its mounts below it)
BOARD_MASS = 2.0
STAND_HALF_HEIGHT = 0.02
NOMINAL_SURFACE_Z = 0.065  # board surface height (world z), visible
SURFACE_Z_RANGE = 0.02  # +- around the nominal (visible to the cameras)
# The board rests on foam mounts: hidden per-episode stiffness (log-uniform) with a hidden
# gradient across the board, so the press depth for a given force varies by episode and place.
MOUNT_STIFFNESS_RANGE = (400.0, 10000.0)  # N/m at the board centre
MOUNT_GRADIENT_RANGE = 0.6  # log-compliance slope per half board length, uniform +-
MOUNT_TRAVEL_M = 0.02  # the mounts bottom out after this
# The board sits slightly askew on its mounts: a hidden tilt (surface slope dz/dx, dz/dy, each
# uniform +-) moves the surface under the marks by up to ~2 mm from the visible plane, below
# what the cameras resolve (a pixel spans 3-9 mm of the board at 64², 1.5-4.5 mm at 128²) but
# several newtons at the stiff arm: a constant-depth wipe presses too hard on one side of the
# board and too lightly on the other.
SURFACE_SLOPE_RANGE = 0.012
BOARD_RGBA = (0.96, 0.96, 0.95, 1.0)
BOARD_FRICTION = 0.6  # combined with the felt's default 0.5 -> mu ~ 0.3
# the felt is compliant: a soft, damped contact instead of PyBullet's rigid default
FELT_CONTACT_STIFFNESS = 1.5e4  # N/m
FELT_CONTACT_DAMPING = 300.0  # N s/m

N_MARKS = 30
MARK_HALF = (0.005, 0.005, 0.0005)  # 1 cm squares, 1 mm thick, visual only
MARK_LIFT = 0.0007  # mark centre above the surface
MARK_REGION_HALF = (0.08, 0.12)  # scribbles stay inside this part of the board (board frame)
MARKER_COLOURS = (
    (0.05, 0.05, 0.07, 1.0),
    (0.05, 0.15, 0.6, 1.0),
    (0.7, 0.05, 0.05, 1.0),
    (0.05, 0.45, 0.15, 1.0),
)

# eraser felt face: 80 mm along tool x, 50 mm along tool y (tool x = world -y when pointing down)
ERASER_HALF = (0.04, 0.025)
# marks erase only within a band of normal force: below it the felt skims the ink, above it
# the felt stalls (stick-slip: it grips the board and stops wiping)
ERASE_FORCE_RANGE = (8.0, 13.0)  # N
STALL_FRICTION = 1.5  # felt-board friction while stalled
ERASE_MIN_SPEED = 0.01  # m/s: the felt must slide over the ink
ERASE_FORCE_N = ERASE_FORCE_RANGE[0]
# ink comes off by rubbing (wear grows with sliding distance under pressure, Archard): a mark
# is erased once the felt has slid this far over it inside the force band, in one or more
# passes (the 50 mm felt slides 50 mm over a mark it crosses)
ERASE_WIPE_DISTANCE_M = 0.025
ERASE_CHECK_EVERY = 3  # physics steps between erase checks (80 Hz)
# erasing needs sustained pressure: the force is averaged over the last 100 ms (24 physics
# steps), so the brief force transient of a light touch does not erase
FORCE_AVERAGE_STEPS = 24


class CleanWhiteboardTask(Task):
    """A whiteboard on a stand with compliant mounts, with random marker scribbles.

    Physics: the board rides a vertical prismatic joint; the mounts push back with the local
    stiffness under the eraser, ``1 / (c0 * exp(g . u))`` (``c0`` from 0.4-10 kN/m
    log-uniform, gradient ``g`` uniform +-0.6 per half board, ``u`` the eraser position in half
    board lengths), critically damped; the board sits askew by a hidden slope of up to 1.2 %
    per axis (<= ~2 mm under the marks). Ink comes off by rubbing: a mark is erased once the
    felt, covering its centre and sliding (>= 1 cm/s) with the contact normal force (100 ms
    average) inside 8-13 N, has slid 25 mm over it (one pass of the 50 mm felt suffices;
    pressing without wiping erases nothing). Above the band the felt stalls (friction 1.5) and
    judders, streaking the ink back: the rubbing progress of the marks under it goes down
    at the rate it would have gone up. Why force decides: at a fixed press depth the force
    depends on the hidden mount compliance (a factor of ~4 across boards, up to ~2 across one
    board) and on the hidden tilt (~1 mm of depth is several newtons), wider than the band's
    1.6. Hidden from the cameras: the mounts (the rendered scene does not depend on them; a
    test checks it) and the tilt (it changes the
    board's shading by a few grey levels and a few mark-edge pixels; a test checks).

    Randomisation: board x/y, surface height (visible), mounts and tilt (hidden), 2-4 scribble
    strokes of 30 marks (shape, position, colour), initial TCP pose. Success: every mark
    erased.
    """

    name = "CleanWhiteboard"
    instruction = "clean the whiteboard"
    tool = "eraser"
    # "blind" (the strongest vision-only strategy found) re-wipes the marks it sees remain at
    # other depths: 19/40 on the calibration seeds 0-39, where the constant depth
    # ("blind_constant") erases every mark on 15/40 boards
    # "proprioceptive": the force strategy with the impedance controller's deflection as its
    # force estimate (no F/T, no joint torques)
    expert_strategies = ("force", "proprioceptive", "blind", "blind_constant", "deep_wipe")

    def build_scene(self) -> None:
        sim = self.sim
        half = (*BOARD_HALF_XY, BOARD_HALF_THICKNESS)
        # a thin static mount frame with the board on a vertical prismatic joint (joint 0)
        self.board = sim.create_slider_body(
            (BOARD_HALF_XY[0] - 0.03, BOARD_HALF_XY[1] - 0.03, STAND_HALF_HEIGHT),
            (0.45, 0.0, NOMINAL_SURFACE_Z - self._board_offset()),
            half,
            cap_offset=self._board_offset() - BOARD_HALF_THICKNESS,
            cap_mass=BOARD_MASS,
            travel=MOUNT_TRAVEL_M,
            base_rgba=(0.3, 0.3, 0.32, 1.0),
            cap_rgba=BOARD_RGBA,
            cap_shape="box",
        )
        sim.set_dynamics(
            self.board,
            0,
            lateralFriction=BOARD_FRICTION,
            contactStiffness=FELT_CONTACT_STIFFNESS,
            contactDamping=FELT_CONTACT_DAMPING,
        )
        self.stalled = False
        self.board_deflection = 0.0
        self.marks = [
            sim.create_box(
                MARK_HALF,
                (0.45, 0.0, NOMINAL_SURFACE_Z + MARK_LIFT),
                rgba=MARKER_COLOURS[0],
                collide=False,
            )
            for _ in range(N_MARKS)
        ]
        self.mark_pos = np.zeros((N_MARKS, 3))
        self.mark_rgba = [MARKER_COLOURS[0]] * N_MARKS
        self.erased = np.zeros(N_MARKS, dtype=bool)
        self.wiped_m = np.zeros(N_MARKS)
        self.surface_z = NOMINAL_SURFACE_Z
        self.board_xy = np.array([0.45, 0.0])
        self.surface_slope = np.zeros(2)
        self.tilt_quat = np.array([0.0, 0.0, 0.0, 1.0])
        self.normal_force = 0.0
        self.max_normal_force = 0.0
        self._physics_count = 0
        self._force_history = np.zeros(FORCE_AVERAGE_STEPS)
        self._force_sum = 0.0
        self._mount_stiffness: float | None = None
        self._mount_damping = 0.0

    # ------------------------------------------------------------------ randomisation

    def reset(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        # the draws' order is part of the seed -> episode contract: board, marks, start
        self._place_board(rng)
        n_strokes = int(rng.integers(2, 5))
        self._draw_marks(rng, n_strokes)
        self._reset_contact_state()
        x, y = self.board_xy
        self.params = {
            "board_x": x,
            "board_y": y,
            "surface_z": self.surface_z,
            "surface_offset": self.surface_z - NOMINAL_SURFACE_Z,
            "n_strokes": float(n_strokes),
            "mount_stiffness": 1.0 / self.mount_compliance,
            "mount_gradient_x": float(self.mount_gradient[0]),
            "mount_gradient_y": float(self.mount_gradient[1]),
            "surface_slope_x": float(self.surface_slope[0]),
            "surface_slope_y": float(self.surface_slope[1]),
        }
        start = np.array(
            [x + rng.uniform(-0.08, 0.08), y + rng.uniform(-0.1, 0.1), rng.uniform(0.17, 0.24)]
        )
        return start, DOWN_QUAT.copy()

    def _place_board(self, rng: np.random.Generator) -> None:
        """Draw the board's pose, height, tilt and hidden mount, and put the board there."""
        x = rng.uniform(0.42, 0.48)
        y = rng.uniform(-0.06, 0.06)
        surface = NOMINAL_SURFACE_Z + rng.uniform(-SURFACE_Z_RANGE, SURFACE_Z_RANGE)
        self.board_xy = np.array([x, y])
        self.surface_z = float(surface)
        lo, hi = np.log(MOUNT_STIFFNESS_RANGE)
        self.mount_compliance = 1.0 / float(np.exp(rng.uniform(lo, hi)))
        self.mount_gradient = rng.uniform(-MOUNT_GRADIENT_RANGE, MOUNT_GRADIENT_RANGE, 2)
        self.surface_slope = rng.uniform(-SURFACE_SLOPE_RANGE, SURFACE_SLOPE_RANGE, 2)
        slope_x, slope_y = self.surface_slope
        # a small rotation that turns the board normal to (-slope_x, -slope_y, 1)
        self.tilt_quat = geo.quat_from_axis_angle(np.array([slope_y, -slope_x, 0.0]))
        down = self.sim.quat_to_matrix(self.tilt_quat) @ np.array([0.0, 0.0, self._board_offset()])
        self.sim.reset_body_pose(self.board, np.array([x, y, surface]) - down, self.tilt_quat)
        self.sim.reset_joints(self.board, [0], [0.0])
        self.sim.release_joint(self.board, 0)
        self._set_stalled(False)
        self.board_deflection = 0.0

    def _draw_marks(self, rng: np.random.Generator, n_strokes: int) -> None:
        """Scribble ``n_strokes`` strokes of marks on the board, one colour per stroke, each mark
        turned along its stroke and lying in the tilted board plane."""
        self.mark_pos = self._scribble(rng, n_strokes)
        self.erased = np.zeros(N_MARKS, dtype=bool)
        self.wiped_m = np.zeros(N_MARKS)
        strokes = np.array_split(np.arange(N_MARKS), n_strokes)
        self.mark_rgba = [MARKER_COLOURS[0]] * N_MARKS
        self.mark_quat = [np.array([0.0, 0.0, 0.0, 1.0])] * N_MARKS
        self._shown_deflection = 0.0
        for stroke in strokes:
            colour = MARKER_COLOURS[int(rng.integers(len(MARKER_COLOURS)))]
            for k, i in enumerate(stroke):
                self.mark_rgba[i] = colour
                j = stroke[min(k + 1, len(stroke) - 1)] if len(stroke) > 1 else i
                a, b = (
                    (self.mark_pos[i], self.mark_pos[j])
                    if j != i
                    else (self.mark_pos[stroke[k - 1]], self.mark_pos[i])
                )
                d = b - a
                heading = float(np.arctan2(d[1], d[0]))
                quat = geo.quat_multiply(
                    self.tilt_quat, geo.quat_from_axis_angle(np.array([0.0, 0.0, heading]))
                )
                self.mark_quat[i] = quat
                self.sim.reset_body_pose(self.marks[i], self.mark_pos[i], quat)
        for i, body in enumerate(self.marks):
            # restoreState does not restore colours: set them every episode
            self.sim.set_color(body, -1, self.mark_rgba[i])

    def _reset_contact_state(self) -> None:
        """Zero the normal-force average, its peak and the cached mount stiffness."""
        self.normal_force = 0.0
        self.max_normal_force = 0.0
        self._physics_count = 0
        self._force_history = np.zeros(FORCE_AVERAGE_STEPS)
        self._force_sum = 0.0
        self._mount_stiffness = None

    def _scribble(self, rng: np.random.Generator, n_strokes: int) -> np.ndarray:
        """(N_MARKS, 3) world positions of marks along ``n_strokes`` smooth random strokes."""
        hx, hy = MARK_REGION_HALF
        points = []
        for stroke in np.array_split(np.arange(N_MARKS), n_strokes):
            n = len(stroke)
            spacing = rng.uniform(0.009, 0.013)
            start = np.array([rng.uniform(-hx, hx), rng.uniform(-hy, hy)])
            heading = rng.uniform(-np.pi, np.pi)
            curvature = rng.uniform(-12.0, 12.0)  # 1/m
            p = start.copy()
            for _ in range(n):
                points.append(p.copy())
                heading += curvature * spacing + rng.normal(0.0, 0.08)
                step = spacing * np.array([np.cos(heading), np.sin(heading)])
                nxt = p + step
                if abs(nxt[0]) > hx or abs(nxt[1]) > hy:  # bounce off the region edge
                    heading += np.pi * 0.6
                    nxt = np.clip(
                        p + spacing * np.array([np.cos(heading), np.sin(heading)]),
                        [-hx, -hy],
                        [hx, hy],
                    )
                p = nxt
        xy = np.asarray(points) + self.board_xy
        z = self.surface_height_at(xy) + MARK_LIFT
        return np.hstack([xy, z[:, None]])

    def surface_height_at(self, xy: np.ndarray) -> np.ndarray:
        """Unloaded board surface height [m] at world points ``xy`` (..., 2), tilt included."""
        return self.surface_z + (np.asarray(xy)[..., :2] - self.board_xy) @ self.surface_slope

    # ------------------------------------------------------------------ physics

    def contact_normal_force(self) -> float:
        """Total normal force between the eraser (tool link) and the board [N] (privileged)."""
        contacts = self.sim.contacts(self.robot.body, self.board, link_a=self.robot.tool_link)
        return float(sum(self.sim.contact_normal_force(c) for c in contacts))

    def footprint_mask(self) -> np.ndarray:
        """(N_MARKS,) bool: mark centres under the felt face (within 1 cm of it vertically)."""
        tcp, quat = self.robot.tcp_pose()
        rot = self.sim.quat_to_matrix(quat)
        d = self.mark_pos - np.array([0.0, 0.0, self.board_deflection]) - tcp
        lx, ly = d @ rot[:, 0], d @ rot[:, 1]
        return (
            (np.abs(lx) <= ERASER_HALF[0])
            & (np.abs(ly) <= ERASER_HALF[1])
            & (np.abs(d[:, 2]) < 0.01)
        )

    @staticmethod
    def _board_offset() -> float:
        """Board surface above the stand's centre (the stand clears the travel)."""
        return 2 * BOARD_HALF_THICKNESS + MOUNT_TRAVEL_M + 0.002 + STAND_HALF_HEIGHT

    def compliance_at(self, xy: np.ndarray) -> float:
        """Hidden mount compliance [m/N] under the world point ``xy``."""
        u = (np.asarray(xy)[..., :2] - self.board_xy) / _BOARD_HALF_XY
        return float(self.mount_compliance * np.exp(np.clip(u, -1, 1) @ self.mount_gradient))

    def _erase_check(self) -> None:
        force = self.normal_force
        self._set_stalled(force > ERASE_FORCE_RANGE[1])
        if force < ERASE_FORCE_RANGE[0]:
            return
        _, _, velocity, _ = self.sim.link_pose(self.robot.body, self.robot.tcp_link, velocity=True)
        speed = geo.norm(velocity[:2])
        if speed < ERASE_MIN_SPEED:  # ink comes off by wiping, not dabbing
            return
        # in the band the felt rubs the ink off; above it the juddering felt streaks it back
        rubbed = speed * ERASE_CHECK_EVERY / PHYSICS_HZ * (-1.0 if self.stalled else 1.0)
        under = self.footprint_mask() & ~self.erased
        self.wiped_m[under] = np.maximum(self.wiped_m[under] + rubbed, 0.0)
        newly = (self.wiped_m >= ERASE_WIPE_DISTANCE_M) & ~self.erased
        for i in np.flatnonzero(newly):
            self.sim.set_color(self.marks[i], -1, BOARD_RGBA)
        self.erased |= newly

    def _set_stalled(self, stalled: bool) -> None:
        if stalled != self.stalled:
            friction = STALL_FRICTION if stalled else BOARD_FRICTION
            self.sim.set_dynamics(self.board, 0, lateralFriction=friction)
        self.stalled = stalled

    def on_physics_step(self) -> None:
        # contacts of the last physics step; the erase force is their 100 ms moving average
        instant = self.contact_normal_force()
        self.max_normal_force = max(self.max_normal_force, instant)
        history = self._force_history
        slot = self._physics_count % FORCE_AVERAGE_STEPS
        self._force_sum += instant - history[slot]
        history[slot] = instant
        self.normal_force = self._force_sum / FORCE_AVERAGE_STEPS
        self._physics_count += 1
        if self._physics_count % ERASE_CHECK_EVERY == 0:
            self._erase_check()
        # the mounts: a spring of the local compliance under the eraser
        if self._mount_stiffness is None:
            self._update_mount()
        position, velocity = self.sim.joint_position(self.board, 0)
        self.board_deflection = -position
        stiffness = self._mount_stiffness
        spring = max(-position, 0.0) * stiffness + BOARD_MASS * 9.81  # mounts carry the board
        self.sim.set_joint_force(self.board, 0, spring - self._mount_damping * velocity)

    def _update_mount(self) -> None:
        """Mount stiffness under the eraser (per control step: the TCP moves <= 1.5 cm)."""
        tcp, _ = self.robot.tcp_pose()
        self._mount_stiffness = 1.0 / self.compliance_at(tcp)
        self._mount_damping = 2.0 * np.sqrt(self._mount_stiffness * BOARD_MASS)  # critical

    def on_control_step(self) -> None:
        self._update_mount()
        # the visual-only marks ride on the board surface
        if abs(self.board_deflection - self._shown_deflection) > 5e-4:
            self._shown_deflection = self.board_deflection
            shift = np.array([0.0, 0.0, self.board_deflection])
            for i, body in enumerate(self.marks):
                self.sim.reset_body_pose(body, self.mark_pos[i] - shift, self.mark_quat[i])

    # ------------------------------------------------------------------ outcome

    def erased_fraction(self) -> float:
        # = float(self.erased.mean()): an exact count over the size, one rounded division
        return np.count_nonzero(self.erased) / self.erased.size

    def is_success(self) -> bool:
        return bool(self.erased.all())

    def reward(self) -> float:
        tcp, _ = self.robot.tcp_pose()
        remaining = self.mark_pos[~self.erased]
        reach = 0.0
        if len(remaining):
            reach = -float(np.min(geo.row_norms(remaining[:, :2] - tcp[:2])))
        height = -0.5 * max(float(tcp[2] - self.surface_z), 0.0)
        contact = 0.5 if ERASE_FORCE_N <= self.normal_force <= 30.0 else 0.0
        return float(
            reach
            + height
            + contact
            + 3.0 * self.erased_fraction()
            + (5.0 if self.is_success() else 0.0)
        )

    def metrics(self) -> dict[str, Any]:
        return {
            "erased_fraction": self.erased_fraction(),
            "marks_remaining": int((~self.erased).sum()),
            "normal_force_n": self.normal_force,
            "surface_z": self.surface_z,
        }

    def make_expert(self, rng: np.random.Generator, strategy: str = "force") -> Expert:
        return CleanWhiteboardExpert(self, rng, strategy)


REVISIT_STROKE_HALF_M = 0.035  # a revisit stroke slides the 50 mm felt fully over the mark


class CleanWhiteboardExpert(Expert):
    """Approach, find the board by touch, wipe lanes over the marks at a regulated force, lift.

    Privileged: mark positions and the visible board pose. ``force``: tare the sensor while
    hovering, descend until the averaged reading shows contact, then wipe back-and-forth lanes
    (strokes along world x, lanes 6 cm apart in y so the 8 cm felt overlaps) while an integral
    law (its gain scaled by the compliance felt on touch-down) moves the target height to hold
    the push force at a target in the lower part of the erase band (8 + 1.5 +- 0.5 N: an
    excursion above the band streaks ink back); remaining marks are then crossed one by one
    with short strokes. ``blind_constant`` (force-blind): the same lanes and revisits at the
    constant press depth below the visible surface that erases every mark on most boards of
    the hidden-mount prior (:func:`best_blind_wipe_depth`). ``blind`` (the strongest
    force-blind strategy found): ``blind_constant``, but each revisit of a mark it sees remain
    presses at the next depth of :attr:`RETRY_DEPTH_OFFSETS_M` (deeper, then shallower, ...).
    ``deep_wipe``: a press depth that reaches the band even on the softest mounts.

    ``proprioceptive`` (no F/T sensor, no joint torques, no hidden parameter): the force
    strategy with the push estimated from the impedance controller's deflection,
    ``K * (tcp_z - target_z)``: ``K`` the controller's public translational stiffness
    (``robot.gains``), ``tcp`` the measured TCP (joint encoders, ``robot.tcp_pose()``),
    ``target`` its own last command (``robot.target_pos``); tared on the free-air deflection
    once the TCP rests above the first stroke (< 0.05 mm per step). Besides that it reads
    what every strategy reads: the visible board pose and surface height, the marks'
    positions and which of them are still there (visible). The arm lags a command that
    changes speed, and the z deflection reads that lag as push, so: the slow feel for the
    board starts :attr:`PROPRIO_FEEL_FROM_M` above the visible surface and contact is called
    only after 3 steps at the feel speed; the strokes ramp their lateral speed up over
    :attr:`PROPRIO_RAMP_STEPS` steps and brake toward each waypoint; the integral law uses the
    estimate averaged over the last 3 steps and holds the height while the lateral step
    changes. Calibrated on the training seeds 0-99: 100/100.
    """

    # below the constant blind depth, per revisit of a mark (the lane pass is the first, 0);
    # calibrated on the training seeds 0-39 among three schedules: 19 / 17 / 17 of 40 boards
    RETRY_DEPTH_OFFSETS_M = (0.0, 0.001, -0.001, 0.002, 0.003)
    # the lane strokes and the revisit strokes slide the felt along the board
    SLIDING_PHASES = ("wipe", "revisit")

    def reset(self) -> None:
        task: CleanWhiteboardTask = self.task
        rng = self.rng
        self.phase = "approach"
        self.speed = rng.uniform(0.010, 0.014)
        self.wipe_speed = rng.uniform(0.008, 0.0115)
        # aim below the band's middle: an excursion above the band streaks the ink back
        aim = ERASE_FORCE_RANGE[0] + 0.3 * (ERASE_FORCE_RANGE[1] - ERASE_FORCE_RANGE[0])
        self.force_target = rng.uniform(aim - 0.5, aim + 0.5)
        # integral gain as a fraction of the contact compliance felt on touch-down (a fixed
        # gain that suits a soft board oscillates on a stiff one)
        self.gain_fraction = rng.uniform(0.3, 0.45)
        self.gain = 0.00015  # m of target height per newton of error, until touch-down
        self._touch: tuple[float, float] | None = None  # (target z, push) at first contact
        self.feel_speed = rng.uniform(0.0008, 0.0012)
        self.hover_z = task.surface_z + rng.uniform(0.025, 0.035)
        self.tare = np.zeros(6)
        self._last_tcp = np.zeros(3)  # proprioceptive: the tare waits for the TCP to rest
        self._feel_steps = 0  # proprioceptive: descent steps at the feel speed
        self._lateral_steps: list[float] = []  # proprioceptive: the last lateral steps [m]
        self._pushes: list[float] = []  # proprioceptive: the last push estimates [N]
        self.tare_steps = 0
        self.z_cmd = self.hover_z
        self.waypoints = self._plan_lanes(task.mark_pos[~task.erased])
        self.wp_index = 0
        self.n_lane_waypoints = len(self.waypoints)  # then the revisit strokes
        depth = {"blind": best_blind_wipe_depth, "blind_constant": best_blind_wipe_depth,
                 "deep_wipe": deep_wipe_depth}.get(self.strategy)  # fmt: skip
        self.blind_press_z = task.surface_z - depth() if depth else task.surface_z
        self.revisits: dict[int, int] = {}  # blind: revisits per mark index

    def _plan_lanes(self, marks: np.ndarray) -> list[np.ndarray]:
        """Boustrophedon over the marks: strokes along x, lanes along y (xy waypoints)."""
        if len(marks) == 0:
            return []
        rng = self.rng
        y_lo, y_hi = marks[:, 1].min(), marks[:, 1].max()
        span = y_hi - y_lo
        n_lanes = max(1, int(np.ceil((span + 0.012) / 0.06)))
        if n_lanes == 1:
            lanes = np.array([(y_lo + y_hi) / 2])
        else:
            lanes = np.linspace(y_lo + 0.028, y_hi - 0.028, n_lanes)
        lanes = lanes + rng.uniform(-0.004, 0.004, size=n_lanes)
        if rng.random() < 0.5:
            lanes = lanes[::-1]
        forward = rng.random() < 0.5
        waypoints = []
        for lane in lanes:
            band = marks[np.abs(marks[:, 1] - lane) <= ERASER_HALF[0] + 0.002]
            if len(band) == 0:
                continue
            margin = rng.uniform(0.0, 0.008)
            x0, x1 = band[:, 0].min() - margin, band[:, 0].max() + margin
            ends = (x0, x1) if forward else (x1, x0)
            waypoints += [np.array([ends[0], lane]), np.array([ends[1], lane])]
            forward = not forward
        return self._canonical(waypoints) if self.canonical_plan and waypoints else waypoints

    def _canonical(self, waypoints: list[np.ndarray]) -> list[np.ndarray]:
        """The same strokes (boustrophedon waypoint pairs) in the order that starts at the outer lane
        and the end nearest the TCP (:attr:`Expert.canonical_plan`): a function of what the
        cameras (the marks) and the encoders (the TCP) show."""
        tcp = self.task.robot.tcp_pose()[0][:2]
        strokes = [waypoints[i : i + 2] for i in range(0, len(waypoints), 2)]
        if abs(strokes[-1][0][1] - tcp[1]) < abs(strokes[0][0][1] - tcp[1]):
            strokes = strokes[::-1]  # the nearest lane first
        if abs(strokes[0][1][0] - tcp[0]) < abs(strokes[0][0][0] - tcp[0]):
            strokes = [s[::-1] for s in strokes]  # the first stroke from its nearer end
        return [w for s in strokes for w in s]

    # ------------------------------------------------------------------ control

    @property
    def feels_contact(self) -> bool:
        """The strategy senses contact: from the F/T sensor or from the arm's deflection."""
        return self.use_force or self.strategy == "proprioceptive"

    def deflection_push(self) -> float:
        """Push on the board [N] estimated from the encoders and the own command:
        ``K * (tcp_z - target_z)`` (``K`` the controller's public translational stiffness)."""
        robot = self.task.robot
        tcp, _ = robot.tcp_pose()
        return float(robot.gains.translational_stiffness * (tcp[2] - robot.target_pos[2]))

    def push_force(self) -> float:
        """Measured push (N, positive into the board) from the sensor window minus the tare."""
        if self.strategy == "proprioceptive":
            return self.deflection_push() - self.tare[2]
        # the newest control step (12 samples at 240 Hz): little lag, noise ~1.2 / sqrt(12) N
        window = np.asarray(self.task.sensor.measured_window(), dtype=float)[-12:]
        return float(-(window[:, 2].mean() - self.tare[2]))

    # shadow labelling (:meth:`sync`)
    CONTACT_N = 0.5  # the felt touches the board (privileged contact force)
    LIFTED_M = 0.005  # felt this far above the unloaded surface without contact: lifted off
    FAR_M = 0.08  # lifted this far from the current stroke (beyond a lane spacing): approach
    EDGE_M = 0.01  # the felt's centre this close to the board's edge is off the board

    def sync(self) -> None:
        """Shadow labelling (``force``; the other strategies keep their own history).

        Progress is the board's wiped state: the strokes (lane or revisit pairs of waypoints)
        with no mark left under them are skipped. Then, from the privileged state: a clean
        board is lifted off (``lift``); the felt on the board goes on wiping from the
        commanded height toward the current waypoint (entered without the expert's own
        touch-down, it tares to the sensor's offset from the true wrench unless it tared, and
        takes the integral gain from the true compliance here); off the board, above the hover height, or
        lifted far from the current stroke, a descent or wipe starts the approach again,
        above the current stroke's start; lifted just off the board near the stroke, it
        feels down again (``descend``) where it is. A touch-down during the expert's own
        descent is left to the descent (it calibrates the gain)."""
        if not self.use_force:
            return
        task, robot = self.task, self.task.robot
        if task.is_success():
            self.phase = "lift"
            return
        self._skip_wiped_strokes()
        tcp, _ = robot.tcp_pose()
        on_board = bool(np.all(np.abs(tcp[:2] - task.board_xy) <= _BOARD_HALF_XY - self.EDGE_M))
        if on_board and task.contact_normal_force() > self.CONTACT_N:
            self._sync_touching()
            return
        wiping = self.phase in ("descend", "wipe", "revisit", "lift")
        lifted = tcp[2] - float(task.surface_height_at(tcp[:2])) > self.LIFTED_M
        if self.phase == "tare":
            if np.linalg.norm(robot.target_pos - self._above_next()) > 0.002:
                self._restart_approach()  # moved before the tare was taken
        elif wiping and (not on_board or tcp[2] > self.hover_z + 0.01):
            self._restart_approach()
        elif wiping and lifted and self._distance_to_stroke(robot.target_pos[:2]) > self.FAR_M:
            self._restart_approach()
        elif self.phase in ("wipe", "revisit", "lift") and lifted:
            self.phase, self._touch = "descend", None

    def _sync_touching(self) -> None:
        """The felt is on the board: wipe on from the commanded height."""
        robot = self.task.robot
        if self.phase == "descend":
            return  # the expert's own touch-down
        if self.phase not in ("wipe", "revisit"):
            if self.tare_steps < 2:
                sensor = self.task.sensor
                self.tare = np.mean(sensor.measured_window() - sensor.true_window(), axis=0)
                self.tare_steps = 2
            tcp, _ = robot.tcp_pose()
            compliance = (
                1.0 / robot.gains.translational_stiffness
                + 1.0 / FELT_CONTACT_STIFFNESS
                + self.task.compliance_at(tcp)
            )
            self.gain = float(np.clip(self.gain_fraction * compliance, 2e-5, 3e-4))
            self.phase = "wipe" if self.wp_index < self.n_lane_waypoints else "revisit"
        self.z_cmd = float(robot.target_pos[2])

    def _restart_approach(self) -> None:
        """Back to the approach (then tare and descend), to the current stroke's start."""
        self.phase, self.tare_steps, self._touch = "approach", 0, None
        self.wp_index -= self.wp_index % 2

    def _skip_wiped_strokes(self) -> None:
        """Move :attr:`wp_index` past the strokes with no unerased mark under them."""
        task = self.task
        remaining = task.mark_pos[~task.erased, :2]
        while self.wp_index < len(self.waypoints):
            first = self.wp_index - self.wp_index % 2
            start, end = self.waypoints[first], self.waypoints[first + 1]
            lo, hi = min(start[0], end[0]), max(start[0], end[0])
            under = (np.abs(remaining[:, 1] - start[1]) <= ERASER_HALF[0] + 0.002) & (
                (remaining[:, 0] >= lo - ERASER_HALF[1]) & (remaining[:, 0] <= hi + ERASER_HALF[1])
            )
            if under.any():
                return
            self.wp_index = first + 2

    def _next_xy(self) -> np.ndarray:
        """The current waypoint, else the nearest remaining mark, else the board centre."""
        task = self.task
        if self.wp_index < len(self.waypoints):
            return self.waypoints[self.wp_index]
        remaining = task.mark_pos[~task.erased, :2]
        if len(remaining) == 0:
            return task.board_xy
        pos = task.robot.target_pos[:2]
        return remaining[np.argmin(np.linalg.norm(remaining - pos, axis=1))]

    def _above_next(self) -> np.ndarray:
        xy = self._next_xy()
        return np.array([xy[0], xy[1], self.hover_z])

    def _distance_to_stroke(self, xy: np.ndarray) -> float:
        """Lateral distance from ``xy`` to the current stroke (segment of its two waypoints)."""
        if self.wp_index >= len(self.waypoints):
            return float(np.linalg.norm(xy - self._next_xy()))
        first = self.wp_index - self.wp_index % 2
        a, b = self.waypoints[first], self.waypoints[first + 1]
        ab = b - a
        t = float(np.clip(np.dot(xy - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
        return float(np.linalg.norm(xy - (a + t * ab)))

    def act(self, obs: dict) -> np.ndarray:
        if self.shadow:
            self.sync()
        task: CleanWhiteboardTask = self.task
        if self.phase in ("wipe", "revisit") and task.is_success():
            self.phase = "lift"
        step = {"approach": self._approach, "tare": self._tare, "descend": self._descend,
                "wipe": self._wipe, "revisit": self._wipe}.get(self.phase, self._lift)  # fmt: skip
        return self.orientation_hold(np.clip(step(), -1.0, 1.0))

    def _approach(self) -> np.ndarray:
        """Move above the first waypoint; then tare (force) or descend (blind)."""
        robot = self.task.robot
        tcp, _ = robot.tcp_pose()
        first = self.waypoints[0] if self.waypoints else self.task.board_xy
        above = np.array([first[0], first[1], self.hover_z])
        if self.shadow:  # the current stroke: the approach may start again mid-episode
            above = self._above_next()
        action = self.move_toward(above, self.speed)
        if np.linalg.norm(robot.target_pos - above) < 0.002 and np.linalg.norm(tcp - above) < 0.004:
            self.phase = "tare" if self.feels_contact else "descend"
        return action

    def _tare(self) -> np.ndarray:
        """Hold still and zero the sensor (UR's "zero F/T sensor")."""
        robot = self.task.robot
        action = self.move_toward(robot.target_pos, 0.0)
        self.tare_steps += 1
        if self.strategy == "proprioceptive":  # the free-air deflection, once at rest
            tcp, _ = robot.tcp_pose()
            moved = float(np.linalg.norm(tcp - self._last_tcp))
            self._last_tcp = tcp.copy()
            if self.tare_steps >= 2 and moved < 5e-5:
                self.tare[2] = self.deflection_push()
                self.phase = "descend"
        elif self.tare_steps >= 2:
            self.tare = np.asarray(self.task.sensor.measured_window(), dtype=float).mean(axis=0)
            self.phase = "descend"
        return action

    def _descend(self) -> np.ndarray:
        """Force: fast down to just above the visible surface, then feel for it until the push
        shows contact. Blind: straight down to the press depth."""
        task, robot = self.task, self.task.robot
        goal = robot.target_pos.copy()
        if not self.feels_contact:
            goal[2] = self.blind_press_z
            action = self.move_toward(goal, 0.003)
            if abs(robot.target_pos[2] - goal[2]) < 1e-3:
                self.z_cmd = self.blind_press_z
                self.phase = "wipe"
            return action
        proprio = self.strategy == "proprioceptive"
        near = task.surface_z + (self.PROPRIO_FEEL_FROM_M if proprio else 0.005)
        fast = goal[2] > near
        goal[2] -= 0.006 if fast else self.feel_speed
        action = self.move_toward(goal, 0.006)
        # proprioceptive: the arm lags a command that changed speed; trust the deflection only
        # after a few steps at the feel speed
        self._feel_steps = 0 if fast else self._feel_steps + 1
        push = self.push_force() if not proprio or self._feel_steps >= 3 else 0.0
        if self._touch is None and push > 1.0:
            self._touch = (float(robot.target_pos[2]), push)
        if push > 3.0:
            self._set_gain(float(robot.target_pos[2]), push)
            self.z_cmd = robot.target_pos[2]
            self.phase = "wipe"
        return action

    def _wipe(self) -> np.ndarray:
        """Stroke toward the current waypoint at the commanded height (force: regulated by the
        integral law); lift once no waypoint is left."""
        robot = self.task.robot
        tcp, _ = robot.tcp_pose()
        if self.strategy == "proprioceptive":
            self._regulate_from_deflection()
        elif self.use_force:
            error = self.push_force() - self.force_target
            self.z_cmd += np.clip(self.gain * error, -0.001, 0.001)
        waypoint = self._current_waypoint()
        if waypoint is None:
            self.phase = "lift"
            return self.move_toward(robot.target_pos, 0.0)
        goal = np.array([waypoint[0], waypoint[1], self.z_cmd])
        lateral = goal[:2] - robot.target_pos[:2]
        action = self.move_toward(np.array([*robot.target_pos[:2], goal[2]]), 0.004)
        dist = np.linalg.norm(lateral)
        if dist > 1e-9:
            speed = self._ramped_speed(dist) if self.strategy == "proprioceptive" else None
            move = lateral * min(1.0, (speed or self.wipe_speed) / dist)
            action[:2] = move / robot.max_translation_m
        if dist < 1e-3 and np.linalg.norm(tcp[:2] - waypoint) < 0.006:
            self.wp_index += 1
        return action

    # proprioceptive: the slow feel starts this far above the visible surface (the tilt puts
    # the board up to ~2 mm above it); the lateral speed ramps up over this many steps and
    # slows down to this fraction of the distance left near a waypoint
    PROPRIO_FEEL_FROM_M = 0.008
    PROPRIO_RAMP_STEPS = 3
    PROPRIO_BRAKE = 0.6

    def _ramped_speed(self, dist: float) -> float:
        """Proprioceptive: the lateral step, ramped up and braked so that the arm's lag (which
        the z deflection reads as push) stays small; remembers the last steps."""
        ramp = self.wipe_speed / self.PROPRIO_RAMP_STEPS
        last = self._lateral_steps[-1] if self._lateral_steps else 0.0
        speed = min(self.wipe_speed, last + ramp, max(self.PROPRIO_BRAKE * dist, 0.001))
        self._lateral_steps = [*self._lateral_steps[-2:], min(speed, dist)]
        return speed

    def _regulate_from_deflection(self) -> None:
        """Proprioceptive integral law: the push estimated from the deflection, averaged over
        the last 3 steps, updates the commanded height only while the lateral step is steady
        (a change of speed makes the arm lag, read as push)."""
        self._pushes = [*self._pushes[-2:], self.push_force()]
        steps = self._lateral_steps
        if len(steps) >= 2 and max(steps) - min(steps) > self.PROPRIO_STEADY_M:
            return
        error = float(np.mean(self._pushes)) - self.force_target
        self.z_cmd += np.clip(self.gain * error, -0.001, 0.001)

    PROPRIO_STEADY_M = 0.0015  # lateral steps within this of each other are steady

    def _lift(self) -> np.ndarray:
        """Lift off and stay clear."""
        tcp, _ = self.task.robot.tcp_pose()
        return self.move_toward(np.array([tcp[0], tcp[1], self.hover_z]), self.speed)

    def _set_gain(self, z: float, push: float) -> None:
        """Gain from the compliance between first contact and now (``dz / dF``)."""
        if self._touch is not None and push - self._touch[1] > 1.0:
            compliance = (self._touch[0] - z) / (push - self._touch[1])
            self.gain = float(np.clip(self.gain_fraction * compliance, 2e-5, 3e-4))

    def _current_waypoint(self) -> np.ndarray | None:
        task: CleanWhiteboardTask = self.task
        if self.wp_index < len(self.waypoints):
            return self.waypoints[self.wp_index]
        # lanes done: visit the nearest remaining mark (privileged), centred under the felt
        self.phase = "revisit"
        remaining = np.flatnonzero(~task.erased)
        if len(remaining) == 0:
            return None
        pos = task.robot.target_pos[:2]
        index = remaining[np.argmin(np.linalg.norm(task.mark_pos[remaining, :2] - pos, axis=1))]
        nearest = task.mark_pos[index, :2]
        if self.strategy == "blind":  # the mark is still there (visible): another depth
            self.revisits[index] = self.revisits.get(index, 0) + 1
            offsets = self.RETRY_DEPTH_OFFSETS_M
            self.z_cmd = self.blind_press_z - offsets[min(self.revisits[index], len(offsets) - 1)]
        # a short stroke across it (rubbing erases, standing on it does not), nearer end first
        offset = np.array([REVISIT_STROKE_HALF_M, 0.0])
        if pos[0] > nearest[0]:
            offset = -offset
        self.waypoints += [nearest - offset, nearest + offset]
        return self.waypoints[self.wp_index]


def _wipe_compliance_prior(samples: int = 2000, seed: int = 12345):
    """(min, max) series compliance [m/N] over the marked region, per prior sample."""
    from fdvla_gym.envs.robot import ControllerGains

    rng = np.random.default_rng(seed)
    lo, hi = np.log(MOUNT_STIFFNESS_RANGE)
    centre = 1.0 / np.exp(rng.uniform(lo, hi, samples))
    slope = rng.uniform(-MOUNT_GRADIENT_RANGE, MOUNT_GRADIENT_RANGE, (samples, 2))
    reach = np.array(MARK_REGION_HALF) / np.array(BOARD_HALF_XY)
    spread = np.abs(slope) @ reach  # the marks reach this far up and down the gradient
    fixed = 1.0 / ControllerGains().translational_stiffness + 1.0 / FELT_CONTACT_STIFFNESS
    return fixed + centre * np.exp(-spread), fixed + centre * np.exp(spread)


# The strongest blind wipe depth, calibrated in the simulation: a grid of 1.5-4 mm on the
# training seeds 0-39 succeeded 22.5 / 27.5 / 37.5 / 30 / 32.5 / 32.5 % at
# 1.5 / 2 / 2.5 / 3 / 3.5 / 4 mm. A quasi-static model of the prior picks another depth: the
# contact force fluctuates while wiping (the felt tips at each stroke reversal), more than
# the quasi-static model says.
BLIND_WIPE_DEPTH_M = 0.0025


def best_blind_wipe_depth() -> float:
    """Constant press depth below the visible surface of the strongest blind wipe [m]."""
    return BLIND_WIPE_DEPTH_M


@functools.cache
def deep_wipe_depth() -> float:
    """A press depth that reaches the erase band even on the softest boards of the prior [m]."""
    _, c_max = _wipe_compliance_prior()
    return float(np.percentile(c_max, 99) * ERASE_FORCE_RANGE[0])


class CleanWhiteboardEnv(ContactRichEnv):
    """Wipe marker scribbles off a whiteboard (``fdvla_gym/CleanWhiteboard-v1``).

    **Description.** A UR5e with an 80 x 50 mm felt eraser must erase every mark of a few
    random marker strokes on a whiteboard. A mark is erased only where the felt covers it
    while pressing with a normal force inside the erase band (8-13 N, 100 ms average); above
    it the felt stalls and streaks ink back. The board rests on mounts whose stiffness
    (0.4-10 kN/m), gradient across the board and tilt are hidden, so the press depth that
    gives the band's force differs by board and by place: a constant-depth wipe fails, the F/T
    reading tells how hard it
    presses. Pressing over 50 N trips the protective stop. Visible cue: the board sinks
    under the eraser (mount deflection). See :class:`CleanWhiteboardTask`.

    **Action space.** ``Box(-1, 1, (7,))``: TCP delta translation (x 1.5 cm), delta rotation
    axis-angle (x 0.05 rad), gripper (unused by the eraser, reported in the state).

    **Observation space.** ``Dict``: ``images`` {main, wrist} (H, W, 3) uint8; ``state``
    (26,) or (20,) with ``joint_torque="none"``; ``force`` (window, 6) (absent with
    ``force_sensor="none"``); ``instruction``; plus ``depth`` / ``point_cloud`` by ``obs_mode``.

    **Cameras.** The board covers a median 981 pixels of the main camera at 64² and 3,929 at
    128² (seeds 5000-5004 at reset); the wrist camera beside the eraser sees the marks ahead
    of the felt and the felt on the board.

    **Randomisation.** Board x/y and surface height (6.5 cm +- 2 cm, visible); hidden: mount
    stiffness, gradient and tilt; 2-4 strokes of 30 marks (shape, position, colour); initial TCP pose.

    **Success.** Every mark erased. ``info`` metrics: ``erased_fraction``,
    ``marks_remaining``, ``normal_force_n`` (eraser-board contact force, privileged),
    ``surface_z``. The episode ends (terminated) on success or a protective stop (failure);
    300 steps (15 s) limit.

    **Arguments.** As :class:`~fdvla_gym.envs.env.ContactRichEnv`.
    """

    max_episode_steps = 300

    def __init__(self, **kwargs):
        super().__init__(CleanWhiteboardTask(), **kwargs)
