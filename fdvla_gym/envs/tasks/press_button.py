"""PressButton: push an emergency-stop button until it latches, then let go."""

from __future__ import annotations

from typing import Any

import numpy as np

from fdvla_gym.envs.tasks.base import DOWN_QUAT, Expert, Task

HOUSING_HALF = (0.04, 0.04, 0.025)
CAP_RADIUS = 0.022
CAP_HALF_HEIGHT = 0.01
CAP_PROTRUSION = 0.015  # cap top above the housing top at rest
TRAVEL_BEYOND_LATCH_M = 0.004  # hard stop below the latch
LATCH_DEPTH_M = 0.009  # nominal; the real latch depth is hidden and randomised
LATCH_DEPTH_RANGE = (0.006, 0.012)
LATCHED_SPRING_N_PER_M = 150.0  # weak spring below the latch
DETENT_N = 3.0  # extra resistance just before the latch gives
PRELOAD_N = 3.0
NOMINAL_STIFFNESS = 800.0
STIFFNESS_RANGE = (300.0, 2000.0)  # N/m, the hidden parameter force reveals
CAP_MASS = 0.1
CAP_DAMPING = 4.0  # N s/m


class PressButtonTask(Task):
    """Emergency-stop button on a spring (stiffness randomised) that latches past its latch depth.

    Randomisation: button position on the table (x, y), housing height, and the hidden
    mechanics: spring stiffness (300-2000 N/m), preload, latch depth (6-12 mm); initial TCP pose. Success: the cap is pressed past the latch
    depth, is still latched (held down, no rebound) and the tool has let go of it (>= 5 mm above).
    """

    name = "PressButton"
    instruction = "press the emergency stop button"
    tool = "pusher"

    def build_scene(self) -> None:
        self.button = self.sim.create_slider_body(
            HOUSING_HALF,
            (0.45, 0.0, HOUSING_HALF[2]),
            (CAP_RADIUS, CAP_RADIUS, CAP_HALF_HEIGHT),
            cap_offset=HOUSING_HALF[2] + CAP_PROTRUSION - CAP_HALF_HEIGHT,
            cap_mass=CAP_MASS,
            travel=LATCH_DEPTH_M + TRAVEL_BEYOND_LATCH_M,
        )
        self.latch_depth = LATCH_DEPTH_M
        self.travel = LATCH_DEPTH_M + TRAVEL_BEYOND_LATCH_M
        self.sim.set_dynamics(self.button, 0, lateralFriction=0.8)
        self.latched = False
        self.max_depth = 0.0

    def reset(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        x = rng.uniform(0.38, 0.55)
        y = rng.uniform(-0.15, 0.15)
        housing_half_height = rng.uniform(0.02, 0.035)
        self.params = {
            "button_x": x,
            "button_y": y,
            "housing_half_height": housing_half_height,
            "stiffness": rng.uniform(*STIFFNESS_RANGE),
            "preload": rng.uniform(2.0, 4.0),
            "latch_depth": rng.uniform(*LATCH_DEPTH_RANGE),
        }
        self.latch_depth = self.params["latch_depth"]
        self.travel = self.latch_depth + TRAVEL_BEYOND_LATCH_M
        # the housing sits on the table; a taller housing is modelled by raising the body
        base_z = housing_half_height
        self.sim.reset_body_pose(
            self.button, (x, y, base_z + (housing_half_height - HOUSING_HALF[2]))
        )
        self.sim.set_dynamics(self.button, 0, jointLowerLimit=-self.travel, jointUpperLimit=0.0)
        self.sim.reset_joints(self.button, [0], [0.0])
        self.sim.release_joint(self.button, 0)
        self.latched = False
        self.max_depth = 0.0
        start = np.array(
            [x + rng.uniform(-0.1, 0.1), y + rng.uniform(-0.1, 0.1), rng.uniform(0.2, 0.28)]
        )
        return start, DOWN_QUAT.copy()

    # ------------------------------------------------------------------ physics

    def depth(self) -> float:
        return -self.sim.joint_position(self.button, 0)[0]

    def cap_top_z(self) -> float:
        """World z of the cap top at rest (not pressed)."""
        pos, _ = self.sim.body_pose(self.button)
        return float(pos[2] + HOUSING_HALF[2] + CAP_PROTRUSION)

    def on_physics_step(self) -> None:
        depth, velocity = self.sim.joint_position(self.button, 0)
        depth = -depth
        self.max_depth = max(self.max_depth, depth)
        latch = self.latch_depth
        if not self.latched and depth >= latch:
            self.latched = True
            # the latch: the cap can no longer come back above the latch depth
            self.sim.set_dynamics(
                self.button, 0, jointLowerLimit=-self.travel, jointUpperLimit=-latch + 2e-4
            )
        if self.latched:
            up_force = LATCHED_SPRING_N_PER_M * max(depth - latch, 0.0)
        else:
            k = self.params["stiffness"]
            detent = DETENT_N * min(max((depth - 0.6 * latch) / (0.4 * latch), 0.0), 1.0)
            up_force = self.params["preload"] + k * max(depth, 0.0) + detent
        self.sim.set_joint_force(self.button, 0, up_force - CAP_DAMPING * velocity)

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
        lateral = np.linalg.norm(tcp[:2] - pos[:2])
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
            "button_stiffness": self.params.get("stiffness", 0.0),
            "latch_depth_m": self.latch_depth,
        }

    def make_expert(self, rng: np.random.Generator, use_force: bool = True) -> Expert:
        return PressButtonExpert(self, rng, use_force)


class PressButtonExpert(Expert):
    """Approach, press, release.

    With force: keep lowering the target slowly while watching the measured push force; the
    latch giving shows as a sudden force drop, then let go. Open loop: press to the depth the
    nominal spring needs, then let go.
    """

    def reset(self) -> None:
        self.phase = "approach"
        self.peak_force = 0.0
        self.press_offset = 0.0
        self.speed = self.rng.uniform(0.009, 0.014)
        self.press_rate = self.rng.uniform(0.0012, 0.0018)
        self.aim = self.rng.normal(0.0, 0.002, size=2)
        self.hold_steps = 0

    def act(self, obs: dict) -> np.ndarray:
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
                self.phase = "press"
        elif self.phase == "press":
            push = -self.contact_force_z()
            self.peak_force = max(self.peak_force, push)
            if self.use_force:
                self.press_offset += self.press_rate
                gave_way = self.peak_force > 6.0 and push < 0.4 * self.peak_force
                if gave_way or self.press_offset > 0.045:
                    self.phase = "release"
            else:
                nominal_force = self.task_nominal_latch_force()
                # target depth for the nominal spring: latch depth + controller deflection + margin
                goal = LATCH_DEPTH_M + nominal_force / robot.gains.translational_stiffness + 0.001
                self.press_offset = min(self.press_offset + self.press_rate, goal)
                if self.press_offset >= goal:
                    self.hold_steps += 1
                    if self.hold_steps > 10:
                        self.phase = "release"
            target = above.copy()
            target[2] = top - self.press_offset
            action = self.move_toward(target, 0.01)
        else:  # release and stay clear
            target = above.copy()
            target[2] = top + 0.04
            action = self.move_toward(target, 0.01)
        return self.orientation_hold(action)

    def task_nominal_latch_force(self) -> float:
        return 3.0 + NOMINAL_STIFFNESS * LATCH_DEPTH_M + DETENT_N

    def contact_force_z(self) -> float:
        # privileged access to the measured (noisy) sensor window; works in every sensor profile
        return float(self.task.sensor.measured_window()[-12:, 2].mean())


def _env_class():
    from fdvla_gym.envs.env import ContactRichEnv

    class PressButtonEnv(ContactRichEnv):
        """Press an emergency-stop button until it latches (``fdvla_gym/PressButton-v0``).

        **Description.** A UR5e with a rod-shaped pusher must press an e-stop button whose
        spring stiffness is hidden and randomised, until it latches, then let go. The latch
        giving way shows in the F/T reading as a sudden drop of the push force.

        **Action space.** ``Box(-1, 1, (7,))``: TCP delta translation (x 1.5 cm), delta rotation
        axis-angle (x 0.05 rad), gripper (unused by the pusher, reported in the state).

        **Observation space.** ``Dict``: ``images`` {main, wrist} (H, W, 3) uint8; ``state`` (26,);
        ``force`` (window, 6) (absent with ``force_sensor="none"``); ``instruction``; plus
        ``depth`` / ``point_cloud`` by ``obs_mode``. See :mod:`fdvla_gym.spec`.

        **Randomisation.** Button x/y, housing height; hidden: spring stiffness 300-2000 N/m,
        preload 2-4 N, latch depth 6-12 mm; initial TCP pose.

        **Success.** Cap pressed past its latch depth, still latched, tool >= 5 mm clear.
        Episode ends (terminated) on success; 150 steps (7.5 s) limit.

        **Arguments.** As :class:`~fdvla_gym.envs.env.ContactRichEnv`.
        """

        def __init__(self, **kwargs):
            super().__init__(PressButtonTask(), **kwargs)

    return PressButtonEnv


PressButtonEnv = _env_class()
