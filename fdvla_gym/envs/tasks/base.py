"""The hooks every task fills: scene, randomisation, per-step physics, reward, success, expert."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Any

import numpy as np

from fdvla_gym.envs import geometry as geo

if TYPE_CHECKING:
    from fdvla_gym.envs.robot import UR5e
    from fdvla_gym.envs.sensors import ForceTorqueSensor
    from fdvla_gym.envs.sim import Sim

# Tool pointing straight down (tool z = world -z, tool x = world -y): the home orientation.
DOWN_QUAT = np.array([np.sqrt(0.5), -np.sqrt(0.5), 0.0, 0.0])


class Task(ABC):
    """One contact-rich task. The env calls the hooks in this order::

    build(sim, robot, sensor)            once, before the base state is saved
    reset(rng) -> (tcp_position, quat)   every episode, after the base state is restored
    on_physics_step()                    every physics step (springs, latches)
    on_control_step()                    every control step (erasing, bookkeeping)
    reward(), is_success(), metrics()    after each control step
    """

    name: str = ""
    instruction: str = ""
    tool: str = ""
    # expert strategies of make_expert: "force" (reads the F/T sensor), "proprioceptive" where a
    # task has it (contact from the encoders and the own commands), "blind" (vision-only: no
    # contact sensing), then the task's simple blind strategies
    expert_strategies: tuple[str, ...] = ("force", "blind")

    def __init__(self) -> None:
        self.sim: Sim | None = None
        self.robot: UR5e | None = None
        self.sensor: ForceTorqueSensor | None = None
        self.params: dict[str, float] = {}

    def build(self, sim: Sim, robot: UR5e, sensor: ForceTorqueSensor) -> None:
        self.sim, self.robot, self.sensor = sim, robot, sensor
        self.build_scene()

    @abstractmethod
    def build_scene(self) -> None:
        """Create the task's bodies (called once)."""

    @abstractmethod
    def reset(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Randomise the scene; return the robot's initial TCP (position, xyzw quaternion)."""

    def on_physics_step(self) -> None:
        """Called before every physics step."""

    def on_control_step(self) -> None:
        """Called after the physics steps of each control step."""

    @abstractmethod
    def reward(self) -> float: ...

    @abstractmethod
    def is_success(self) -> bool: ...

    @abstractmethod
    def metrics(self) -> dict[str, Any]: ...

    def is_failed(self) -> bool:
        """True once the episode has failed for good (e.g. a jammed plug); ends the episode."""
        return False

    @abstractmethod
    def make_expert(self, rng: np.random.Generator, strategy: str = "force") -> Expert:
        """Scripted expert, one of :attr:`expert_strategies`.

        ``"force"`` reads the F/T sensor. ``"proprioceptive"`` senses contact from the encoders
        and its own commands (the impedance deflection, stalls), no F/T, torque or hidden
        parameter. ``"blind"`` is the vision-only expert: it
        gets what the cameras and joint encoders could give (the true visible geometry, the
        measured TCP pose) but no force, torque or contact deformation, and it does not
        difference its commanded reference against the measured TCP (with the known impedance
        that would be a force sensor). The other strategies are simple blind baselines.
        """

    def background_bodies(self) -> list[tuple[int, int]]:
        """(body, link) pairs whose colour the appearance modes may change (task objects excluded)."""
        return []


class Expert(ABC):
    """A scripted policy with access to the task (privileged state)."""

    # the phases in which the expert slides along a surface it presses (CleanWhiteboard's
    # wipe): the data engine's contact DART may perturb the lateral target (dx, dy) there,
    # never the press (dz). Empty: no such phase
    SLIDING_PHASES: tuple[str, ...] = ()

    def __init__(self, task: Task, rng: np.random.Generator, strategy: str = "force") -> None:
        if strategy not in task.expert_strategies:
            raise ValueError(
                f"unknown expert strategy {strategy!r} for {task.name}; "
                f"valid: {', '.join(task.expert_strategies)}"
            )
        self.task = task
        self.rng = rng
        self.strategy = strategy
        self.use_force = strategy == "force"
        # shadow labelling (fdvla_gym.data.engine): something else moves the arm, so every act
        # first re-derives the phase from the current state (:meth:`sync`)
        self.shadow = False
        # the data engine's exact teacher: the expert knows the part's true pose where it would
        # otherwise read a camera-grade estimate (InsertPlug's socket); the experts that read
        # no estimate ignore it. The ladder's reference rows never set it
        self.exact_estimate = False
        # the exact teacher also makes its discrete plan choices from what the cameras and the
        # encoders show instead of at random (CleanWhiteboard's lane order and stroke direction:
        # from the outer lane and the end nearest the TCP), so that its label is a function of the
        # observation: demos that take either of two routes at random teach a learner their
        # average. The random draws are made all the same (the episode's other draws keep
        # their values); the experts without such choices ignore it
        self.canonical_plan = False

    def reset(self) -> None:
        """Restart the script (the env must have been reset)."""

    def sync(self) -> None:
        """Re-derive the script's phase from the current (privileged) state, so that the next
        action is the expert's action for this state whoever brought the arm here. Called by
        the experts' ``act`` when :attr:`shadow` is set; the default keeps the own history."""

    @abstractmethod
    def act(self, obs: dict) -> np.ndarray:
        """(7,) action in [-1, 1]."""

    # helpers shared by the experts -------------------------------------------------------

    def move_toward(
        self, target_pos: np.ndarray, max_step_m: float, gain: float = 1.0
    ) -> np.ndarray:
        """Action translating the controller target toward ``target_pos`` (capped per step)."""
        robot = self.task.robot
        delta = (np.asarray(target_pos) - robot.target_pos) * gain
        norm = geo.norm(delta)
        if norm > max_step_m:
            delta = delta / norm * max_step_m
        action = np.zeros(7)
        action[:3] = delta / robot.max_translation_m
        return np.clip(action, -1.0, 1.0)

    def orientation_hold(
        self, action: np.ndarray, target_quat: np.ndarray = DOWN_QUAT
    ) -> np.ndarray:
        """Add a rotation command that keeps the target orientation at ``target_quat``."""
        robot = self.task.robot
        err = geo.quat_error(target_quat, robot.target_quat)
        action[3:6] = np.clip(err / robot.max_rotation_rad, -1.0, 1.0)
        return action
