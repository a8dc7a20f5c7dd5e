"""PressButton: push an emergency-stop button until it latches, then let go."""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from fdvla_gym.envs import geometry as geo
from fdvla_gym.envs.env import ContactRichEnv
from fdvla_gym.envs.tasks.base import DOWN_QUAT, Expert, Task

HOUSING_HALF = (0.04, 0.04, 0.025)
CAP_RADIUS = 0.022
CAP_HALF_HEIGHT = 0.025
CAP_PROTRUSION = 0.05  # mushroom cap top above the housing top at rest (room for travel)
CAP_MASS = 0.1
CAP_DAMPING = 4.0  # N s/m
# Hidden mechanics (per episode). The latch gives at LATCH_FORCE_RANGE, reached at the latch
# depth; the button sits in a sheet-metal panel whose stiffness is in series with the spring.
LATCH_FORCE_RANGE = (20.0, 45.0)  # N: e-stop actuating forces, below the 50 N protective stop
LATCH_DEPTH_RANGE = (0.003, 0.020)  # m of spring travel to the latch
PANEL_STIFFNESS_RANGE = (1500.0, 20000.0)  # N/m, log-uniform (thin to rigid panels)
PRELOAD_RANGE = (2.0, 5.0)  # N
DETENT_RANGE = (2.0, 5.0)  # N of extra resistance just before the latch gives
OVERTRAVEL_M = 0.002  # spring travel from the latch to the hard stop
HARD_STOP_N_PER_M = 2.0e5
LATCHED_SPRING_N_PER_M = 150.0  # weak spring below the latch
MAX_CAP_TRAVEL_M = 0.06  # joint limit (the hard stop is the stiff spring above)
NOMINAL_LATCH_FORCE = 32.5
NOMINAL_LATCH_DEPTH = 0.0115
NOMINAL_PANEL_STIFFNESS = 6300.0


def _solve_series(pieces, displacement: float, panel_k: float) -> tuple[float, float]:
    """Spring travel ``x`` and force ``f(x)`` with ``x + f(x) / panel_k = displacement``.

    ``pieces``: ``[(x_start, a, b)]`` with ``f(x) = a + b x`` from ``x_start`` on (increasing).
    """
    for i, (x0, a, b) in enumerate(pieces):
        x = (displacement - a / panel_k) / (1.0 + b / panel_k)
        x_end = pieces[i + 1][0] if i + 1 < len(pieces) else np.inf
        if x < x_end:
            x = max(x, x0)
            return x, a + b * x
    raise AssertionError("unreachable: the last piece is unbounded")


class PressButtonTask(Task):
    """Emergency-stop button whose latch force is hidden, in a panel whose compliance is hidden.

    Physics: the cap rides a preloaded spring; its latch gives after the latch depth at the
    latch force (20-45 N), then the cap snaps 2 mm to a hard stop and stays latched. The housing
    is mounted in a panel (1.5-20 kN/m) in series with the spring, so the press depth that reaches
    a given force varies from button to button by a factor of about four. Why force decides: to
    latch, the arm must push with the latch force; once the cap is on its hard stop, every
    further millimetre of press depth adds the series stiffness to the force, and the UR5e's
    protective stop (50 N) ends the episode. No single press depth both latches every button
    and stays under the stop; a force-aware press stops at the force drop of the latch giving.
    Visible cue: the cap's travel (spring + panel). Hidden from the cameras: every mechanical
    parameter (the rendered scene does not depend on them; a test checks it).

    Randomisation: button x, y, housing height (visible); latch force, latch depth, panel
    stiffness, preload, detent (hidden); initial TCP pose. Success: latched, cap still down
    and the tool let go (>= 5 mm clear).
    """

    name = "PressButton"
    instruction = "press the emergency stop button"
    tool = "pusher"
    # "blind" (the strongest vision-only strategy) presses, looks whether the cap stayed down
    # and presses deeper if not: 32/40 on the calibration seeds 0-39, where one press at the
    # prior's best depth ("blind_constant") latches 15/40
    # "proprioceptive": the force strategy with the impedance controller's deflection as its
    # force estimate (no F/T, no joint torques), and a look after letting go
    expert_strategies = ("force", "proprioceptive", "blind", "blind_constant", "deep_press")

    def build_scene(self) -> None:
        self.button = self.sim.create_slider_body(
            HOUSING_HALF,
            (0.45, 0.0, HOUSING_HALF[2]),
            (CAP_RADIUS, CAP_RADIUS, CAP_HALF_HEIGHT),
            cap_offset=HOUSING_HALF[2] + CAP_PROTRUSION - CAP_HALF_HEIGHT,
            cap_mass=CAP_MASS,
            travel=MAX_CAP_TRAVEL_M,
        )
        self.sim.set_dynamics(self.button, 0, lateralFriction=0.8)
        self.latched = False
        self.max_depth = 0.0
        self.spring_travel = 0.0
        self.button_force = 0.0

    def reset(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        x = rng.uniform(0.38, 0.55)
        y = rng.uniform(-0.15, 0.15)
        housing_half_height = rng.uniform(0.02, 0.035)
        latch_force = rng.uniform(*LATCH_FORCE_RANGE)
        latch_depth = rng.uniform(*LATCH_DEPTH_RANGE)
        preload = rng.uniform(*PRELOAD_RANGE)
        detent = rng.uniform(*DETENT_RANGE)
        lo, hi = np.log(PANEL_STIFFNESS_RANGE)
        self.params = {
            "button_x": x,
            "button_y": y,
            "housing_half_height": housing_half_height,
            "latch_force": latch_force,
            "latch_depth": latch_depth,
            "preload": preload,
            "detent": detent,
            "stiffness": (latch_force - preload - detent) / latch_depth,
            "panel_stiffness": float(np.exp(rng.uniform(lo, hi))),
        }
        self.latch_depth = latch_depth
        self.sim.reset_body_pose(
            self.button, (x, y, housing_half_height + (housing_half_height - HOUSING_HALF[2]))
        )
        self.sim.set_dynamics(
            self.button, 0, jointLowerLimit=-MAX_CAP_TRAVEL_M, jointUpperLimit=0.0
        )
        self.sim.reset_joints(self.button, [0], [0.0])
        self.sim.release_joint(self.button, 0)
        self.latched = False
        self.max_depth = 0.0
        self.spring_travel = 0.0
        self.button_force = 0.0
        start = np.array(
            [x + rng.uniform(-0.1, 0.1), y + rng.uniform(-0.1, 0.1), rng.uniform(0.2, 0.28)]
        )
        return start, DOWN_QUAT.copy()

    # ------------------------------------------------------------------ physics

    def depth(self) -> float:
        """Cap travel below its rest position (spring + panel deflection) [m]."""
        return -self.sim.joint_position(self.button, 0)[0]

    def cap_top_z(self) -> float:
        """World z of the cap top at rest (not pressed)."""
        pos, _ = self.sim.body_pose(self.button)
        return float(pos[2] + HOUSING_HALF[2] + CAP_PROTRUSION)

    def _spring_pieces(self) -> list[tuple[float, float, float]]:
        """The spring force f(x) = a + b x on [x_start, next x_start) (see _solve_series)."""
        prm, latch = self.params, self.latch_depth
        h = latch + OVERTRAVEL_M  # the hard stop: f = LK * overtravel + HS * (x - h)
        stop = (h, LATCHED_SPRING_N_PER_M * OVERTRAVEL_M - HARD_STOP_N_PER_M * h, HARD_STOP_N_PER_M)
        if self.latched:
            return [(latch, -LATCHED_SPRING_N_PER_M * latch, LATCHED_SPRING_N_PER_M), stop]
        k, pre, det = prm["stiffness"], prm["preload"], prm["detent"]
        ramp = det / (0.4 * latch)
        return [(0.0, pre, k), (0.6 * latch, pre - ramp * 0.6 * latch, k + ramp)]

    def on_physics_step(self) -> None:
        depth, velocity = self.sim.joint_position(self.button, 0)
        depth = -depth
        self.max_depth = max(self.max_depth, depth)
        panel = self.params["panel_stiffness"]
        if not self.latched and depth <= self.params["preload"] / panel:
            x, force = 0.0, panel * max(depth, 0.0)  # below the preload only the panel gives
        else:
            x, force = _solve_series(self._spring_pieces(), depth, panel)
        if not self.latched and x >= self.latch_depth:
            self.latched = True
            # the latch: the cap can no longer come back above the latch depth
            self.sim.set_dynamics(
                self.button,
                0,
                jointLowerLimit=-MAX_CAP_TRAVEL_M,
                jointUpperLimit=-self.latch_depth + 2e-4,
            )
            x, force = _solve_series(self._spring_pieces(), depth, panel)
        self.spring_travel, self.button_force = x, force
        self.sim.set_joint_force(self.button, 0, force - CAP_DAMPING * velocity)

    # ------------------------------------------------------------------ outcome

    def tool_clearance(self) -> float:
        tcp, _ = self.robot.tcp_pose()
        return float(tcp[2] - (self.cap_top_z() - self.depth()))

    def is_success(self) -> bool:
        return bool(
            self.latched
            and self.depth() >= self.latch_depth - 1e-3
            and self.tool_clearance() > 0.005
        )

    def reward(self) -> float:
        tcp, _ = self.robot.tcp_pose()
        pos, _ = self.sim.body_pose(self.button)
        lateral = geo.norm(tcp[:2] - pos[:2])
        reach = -lateral - 0.5 * max(self.tool_clearance(), 0.0)
        press = 2.0 * min(self.max_depth / self.latch_depth, 1.0)
        return float(
            reach + press + (3.0 if self.latched else 0.0) + (5.0 if self.is_success() else 0.0)
        )

    def metrics(self) -> dict[str, Any]:
        return {
            "button_depth_m": self.depth(),
            "button_latched": bool(self.latched),
            "max_button_depth_m": self.max_depth,
            "button_force_n": self.button_force,
            "latch_force_n": self.params.get("latch_force", 0.0),
            "latch_depth_m": self.latch_depth,
            "panel_stiffness": self.params.get("panel_stiffness", 0.0),
        }

    def make_expert(self, rng: np.random.Generator, strategy: str = "force") -> Expert:
        return PressButtonExpert(self, rng, strategy)


class PressButtonExpert(Expert):
    """Approach the visible cap, press, release.

    ``force``: lower the target slowly (more slowly as the push force nears the protective
    stop) while watching the measured push force; the latch giving shows as a sudden force
    drop, then let go. ``blind`` (the strongest vision-only strategy: no contact sensing): press to
    :attr:`RETRY_FIRST_DEPTH_M` below the visible cap top, hold, lift clear and look: a cap
    that stayed down has latched; one that came back up is pressed again
    :attr:`RETRY_STEP_M` deeper (quickly down to the depth known not to latch), until it
    latches or the episode ends. ``blind_constant``: one press to the depth that latches the
    most buttons of the hidden-parameter prior without the stop (:func:`best_blind_press_depth`),
    hold, let go. ``deep_press``: press deep enough to latch the stiffest button and panel.
    ``proprioceptive`` (no F/T, no joint torques, no hidden parameter): the force strategy with
    the push force estimated from the encoders and its own command, ``K * (tcp_z - target_z)``
    (``K`` the controller's public translational stiffness), tared before touching; after
    letting go it looks whether the cap stayed down, as ``blind`` does, and presses again if not.
    """

    # calibrated on the training seeds 0-39 (first depth / step, mm): 15/4 31, 20/3 26, 12/5 32
    # of 40 episodes
    RETRY_FIRST_DEPTH_M = 0.012
    RETRY_STEP_M = 0.005

    def reset(self) -> None:
        self.phase = "approach"
        self.peak_force = 0.0
        self.press_offset = 0.0
        self.speed = self.rng.uniform(0.009, 0.014)
        self.press_rate = self.rng.uniform(0.0004, 0.0006)
        self.aim = self.rng.normal(0.0, 0.002, size=2)
        self.hold_steps = 0
        self.baseline = 0.0
        self.unlatched_depth = 0.0  # blind: the deepest press seen not to latch
        self.deflections: list[float] = []  # proprioceptive: the last push estimates
        self.goal_depth = {"blind": self.RETRY_FIRST_DEPTH_M,
                           "blind_constant": best_blind_press_depth(),
                           "deep_press": deep_press_depth()}.get(self.strategy, 0.0)  # fmt: skip

    # proprioceptive: (the estimated push where pressing slows, the relative drop that calls the
    # latch); the deflection estimate reads 1.1-1.35x the true push near the latch, and a soft
    # panel makes the drop small. Calibrated on the training seeds 0-39: the force expert's
    # (46, 0.05) 36/40, (50, 0.05) 36/40, (50, 0.03) 40/40
    PROPRIO_LIMITS = (50.0, 0.03)

    # the commanded TCP within this lateral distance of the cap's centre is on the cap
    ON_CAP_M = 0.6 * CAP_RADIUS

    def sync(self) -> None:
        """Shadow labelling: a latched button is let go of; a press commanded on the cap (by
        whoever) goes on straight down from the commanded depth and lateral position; off the
        cap, or after letting go of an unlatched button, the approach starts again."""
        task, robot = self.task, self.task.robot
        if task.latched:
            self.phase = "release"
            return
        pos, _ = task.sim.body_pose(task.button)
        lateral = float(np.linalg.norm(robot.target_pos[:2] - pos[:2]))
        below_top = task.cap_top_z() - float(robot.target_pos[2])  # > 0: commanded into the cap
        if self.phase == "release" or (lateral > self.ON_CAP_M and self.phase != "approach"):
            self.phase, self.peak_force, self.hold_steps = "approach", 0.0, 0
        elif self.phase in ("approach", "descend") and lateral <= self.ON_CAP_M and below_top > 0:
            self.phase = "press"
        if self.phase == "press":  # press where the arm is: no sliding on the cap
            self.press_offset = max(below_top, 0.0)
            self.aim = robot.target_pos[:2] - pos[:2]

    def act(self, obs: dict) -> np.ndarray:
        if self.shadow:
            self.sync()
        task: PressButtonTask = self.task
        pos, _ = task.sim.body_pose(task.button)
        top = task.cap_top_z()
        above = np.array([pos[0] + self.aim[0], pos[1] + self.aim[1], top + 0.03])
        robot = task.robot
        if self.phase == "approach":
            action = self.move_toward(above, self.speed)
            if np.linalg.norm(robot.target_pos - above) < 0.002:
                self.phase = "descend"
        elif self.phase == "descend":
            touch = above.copy()
            touch[2] = top + 0.002
            action = self.move_toward(touch, 0.006)
            if abs(robot.target_pos[2] - touch[2]) < 0.001:
                if self.use_force:  # zero the sensor before touching (UR's "zero F/T sensor")
                    self.baseline = float(task.sensor.measured_window()[:, 2].mean())
                elif self.strategy == "proprioceptive":  # the free-space deflection (gravity sag)
                    self.baseline = self._deflection_push()
                    self.deflections.clear()
                self.phase = "press"
        elif self.phase == "press":
            self._press_step()
            target = above.copy()
            target[2] = top - self.press_offset
            action = self.move_toward(target, 0.01)
        elif self.phase == "look":  # blind: lift clear of the cap, then see if it stayed down
            target = above.copy()
            target[2] = top + 0.012
            action = self.move_toward(target, 0.01)
            if robot.tcp_pose()[0][2] > top + 0.009:
                self._look()
        else:  # release and stay clear
            target = above.copy()
            target[2] = top + 0.04
            action = self.move_toward(target, 0.01)
        return self.orientation_hold(action)

    def _look(self) -> None:
        if self.task.depth() >= 0.002:  # the cap stayed down (visible): latched
            self.phase = "release"
            return
        if self.strategy == "proprioceptive":  # a false drop: press again from the top
            self.press_offset, self.peak_force, self.phase = 0.0, 0.0, "press"
            self.deflections.clear()
            return
        self.unlatched_depth = self.goal_depth
        self.goal_depth += self.RETRY_STEP_M
        self.press_offset, self.hold_steps, self.phase = 0.0, 0, "press"

    def _deflection_push(self) -> float:
        """Push force estimate [N] (> 0 pushing down) from the encoders and the own command."""
        robot = self.task.robot
        tcp, _ = robot.tcp_pose()
        return float(robot.gains.translational_stiffness * (tcp[2] - robot.target_pos[2]))

    def _estimated_push(self) -> float:
        """Proprioceptive push force, tared (the encoders are noise-free: no averaging, which
        would smooth the latch's drop away)."""
        self.deflections = [*self.deflections[-2:], self._deflection_push() - self.baseline]
        return self.deflections[-1]

    def _press_step(self) -> None:
        if self.use_force or self.strategy == "proprioceptive":
            push = -self.contact_force_z() if self.use_force else self._estimated_push()
            self.peak_force = max(self.peak_force, push)
            # slow down near the protective stop: each step adds up to ~stiffness * rate
            limit, drop = (46.0, 0.05) if self.use_force else self.PROPRIO_LIMITS
            margin = float(np.clip((limit - push) / 15.0, 0.15, 1.0))
            self.press_offset += self.press_rate * margin
            gave_way = self.peak_force > 8.0 and push < self.peak_force - max(
                1.5 if self.use_force else 1.0, drop * self.peak_force
            )
            if gave_way or self.press_offset > 0.06:
                self.phase = "release" if self.use_force else "look"
            return
        retry = self.strategy == "blind"
        # a retry goes quickly down to the depth already seen not to latch
        fast = retry and self.press_offset < self.unlatched_depth - 0.002
        self.press_offset = min(self.press_offset + (0.003 if fast else 0.0008), self.goal_depth)
        if self.press_offset >= self.goal_depth:
            self.hold_steps += 1
            if self.hold_steps > (5 if retry else 10):
                self.phase = "look" if retry else "release"

    def contact_force_z(self) -> float:
        # privileged access to the measured (noisy) sensor window; works in every sensor profile
        return float(self.task.sensor.measured_window()[-12:, 2].mean()) - self.baseline


def _press_depth_window(samples: int = 4000, seed: int = 12345):
    """Hidden-parameter samples of the prior: (depth that latches, depth that trips the stop).

    Quasi-static: depth below the cap top = spring travel + force x (arm + panel compliance).
    """
    from fdvla_gym.envs.env import DEFAULT_PROTECTIVE_STOP_N
    from fdvla_gym.envs.robot import ControllerGains

    rng = np.random.default_rng(seed)
    force = rng.uniform(*LATCH_FORCE_RANGE, samples)
    latch = rng.uniform(*LATCH_DEPTH_RANGE, samples)
    lo, hi = np.log(PANEL_STIFFNESS_RANGE)
    compliance = 1.0 / ControllerGains().translational_stiffness + 1.0 / np.exp(
        rng.uniform(lo, hi, samples)
    )
    latches = latch + force * compliance
    trips = latch + OVERTRAVEL_M + DEFAULT_PROTECTIVE_STOP_N * compliance
    return latches, trips


@functools.cache  # an expert reset asks every episode; the prior does not change
def best_blind_press_depth() -> float:
    """The press depth below the visible cap top that succeeds on most of the prior [m].

    The prior's optimum is 26.7 mm (36 % of the prior). Checked in the simulation on the
    training seeds 0-39: 22 / 24.5 / 26.7 / 29 / 32 mm succeed 32.5 / 32.5 / 37.5 / 37.5 / 27.5 %
    (deeper presses trip the protective stop more often), so the prior's optimum is the sim's.
    """
    latches, trips = _press_depth_window()
    grid = np.linspace(0.0, 0.08, 801)
    rate = [np.mean((latches <= d) & (d <= trips)) for d in grid]
    return float(grid[int(np.argmax(rate))])


@functools.cache
def deep_press_depth() -> float:
    """A press depth that latches every button of the prior (99th percentile + 1 mm) [m]."""
    latches, _ = _press_depth_window()
    return float(np.percentile(latches, 99) + 0.001)


class PressButtonEnv(ContactRichEnv):
    """Press an emergency-stop button until it latches (``fdvla_gym/PressButton-v1``).

    **Description.** A UR5e with a rod-shaped pusher must press an e-stop button until it
    latches, then let go. The latch force (20-45 N) and the panel's compliance are hidden, so
    the depth that latches the button without tripping the 50 N protective stop differs from
    button to button; the latch giving shows in the F/T reading as a sudden drop of the push
    force. See :class:`PressButtonTask` for the physics.

    **Action space.** ``Box(-1, 1, (7,))``: TCP delta translation (x 1.5 cm), delta rotation
    axis-angle (x 0.05 rad), gripper (unused by the pusher, reported in the state).

    **Observation space.** ``Dict``: ``images`` {main, wrist} (H, W, 3) uint8; ``state``
    (26,) or (20,) with ``joint_torque="none"``; ``force`` (window, 6) (absent with
    ``force_sensor="none"``); ``instruction``; plus ``depth`` / ``point_cloud`` by ``obs_mode``.

    **Cameras.** The main camera frames the bench: the button (housing + cap) covers a median
    88 pixels at 64² and 346 at 128² (seeds 5000-5004 at reset); the wrist camera sits beside
    the pusher and sees the cap and its travel.

    **Randomisation.** Button x/y, housing height; hidden: latch force, latch depth 3-20 mm,
    panel stiffness 1.5-20 kN/m, preload, detent; initial TCP pose.

    **Success.** Cap latched, still down, tool >= 5 mm clear. The episode ends (terminated) on
    success or a protective stop (failure); 150 steps (7.5 s) limit.

    **Arguments.** As :class:`~fdvla_gym.envs.env.ContactRichEnv`.
    """

    max_episode_steps = 150

    def __init__(self, **kwargs):
        super().__init__(PressButtonTask(), **kwargs)
