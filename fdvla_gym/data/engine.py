"""The data engine: the scripted force expert runs *in shadow* beside whatever moves the arm.

Every step the shadow expert sees the observation and the privileged state and computes its own
action; that action is the label the dataset stores as ``action``. What actually moved the arm is
stored beside it, per frame:

- ``complementary_info.executed_action`` ``(7,)`` float32: the action sent to the env;
- ``complementary_info.executed_by`` ``(1,)`` int64: :data:`EXECUTED_BY` (``0`` the expert's
  own action, ``1`` the expert's action plus DART noise, ``2`` the learner).

Two executors (both :class:`~fdvla_gym.rollout.Policy`, so :func:`~fdvla_gym.rollout.run_episode`
drives them like any agent):

- :class:`DARTPolicy` (Laskey et al. 2017, "DART: Noise Injection for Robust Imitation
  Learning"): while the expert approaches the part, execute its action plus Gaussian noise on
  ``dx, dy, dz``, record the clean action. The noise is in action units (``1.0`` = the env's largest step, 15 mm); each episode
  draws its own scale uniformly from ``[0, noise]`` (the schedule), so a dataset holds clean and
  strongly perturbed episodes alike, and the noise stream is seeded by the episode's seed.
  ``contact_noise`` (contact DART, off by default) adds ``N(0, s_c^2)`` on ``dx, dy`` only,
  ``s_c ~ U(0, contact_noise)`` per episode from a stream of its own, while the expert slides
  along a surface it presses (its ``SLIDING_PHASES``: CleanWhiteboard's strokes): the lane
  drift a learner makes while wiping, and the expert's correction, without a blow on the press.
- :class:`DAggerPolicy` (Ross et al. 2011): execute a trained learner, or with probability
  ``beta`` per step the expert, and record the shadow expert's action.

The actions are deltas of the controller's target, so DART's noise walks the target away from
the expert's plan and the expert's next (clean) action is the correction: the states and labels
a learner needs to recover from its own drift.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from fdvla_gym.rollout import ExpertPolicy, Policy

EXECUTED_ACTION_FEATURE = "complementary_info.executed_action"
EXECUTED_BY_FEATURE = "complementary_info.executed_by"
# what moved the arm on a frame (the values of EXECUTED_BY_FEATURE)
EXECUTED_BY: dict[str, int] = {"expert": 0, "noisy_expert": 1, "learner": 2}
# the components DART perturbs: the translation of the target (dx, dy, dz)
NOISE_DIMS = slice(0, 3)
# DART perturbs the expert's approach only (its phase "approach": in free space, toward the
# part): noise in or near contact is not a learner's error but a blow (a 1.5 mm jolt of the stiff
# arm's target is ~12 N) that trips the experts' contact logic (InsertPlug at noise 0.1 with
# noise everywhere: 11/30 episodes succeed, 14 protective stops; PressButton 20/30)
NOISY_PHASES: tuple[str, ...] = ("approach",)
# contact DART perturbs the lateral target only (dx, dy): the press (dz) stays the expert's
LATERAL_DIMS = slice(0, 2)
_DART_STREAM = 0xDA27  # keeps the noise stream apart from every other use of the episode seed


@dataclass(frozen=True)
class ShadowStep:
    """One step of the engine: the shadow expert's ``label``, the ``executed`` action and who
    executed it (a value of :data:`EXECUTED_BY`)."""

    label: np.ndarray
    executed: np.ndarray
    executed_by: int


def engine_features() -> dict[str, dict[str, Any]]:
    """The two per-frame writer features every engine dataset adds."""
    return {
        EXECUTED_ACTION_FEATURE: {"dtype": "float32", "shape": [7]},
        EXECUTED_BY_FEATURE: {"dtype": "int64", "shape": [1], "names": list(EXECUTED_BY)},
    }


class ShadowedPolicy:
    """Base of the engine's executors: ``act`` returns the executed action and keeps the step's
    :class:`ShadowStep` in :attr:`last` for the recorder; :attr:`episode_info` holds the
    episode's own settings (stored in the episodes table)."""

    def __init__(self, env: Any, strategy: str = "force", exact: bool = False) -> None:
        self.shadow = ExpertPolicy(env, strategy, shadow=True, exact=exact)
        self.last: ShadowStep | None = None
        self.episode_info: dict[str, Any] = {}

    def reset(self, seed: int | None = None) -> None:
        self.shadow.reset(seed)
        self.last = None

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        label = self.shadow.act(obs)
        executed, by = self.execute(obs, label)
        self.last = ShadowStep(label, np.asarray(executed, dtype=np.float32), by)
        return self.last.executed

    def execute(self, obs: Mapping[str, Any], label: np.ndarray) -> tuple[np.ndarray, int]:
        """``(executed action, EXECUTED_BY value)`` for this step's expert ``label``."""
        return label, EXECUTED_BY["expert"]


class DARTPolicy(ShadowedPolicy):
    """The expert's action plus ``N(0, s^2)`` on ``dx, dy, dz``, ``s ~ U(0, noise)`` per episode,
    while the expert approaches the part (its phase in :data:`NOISY_PHASES`); and, with
    ``contact_noise``, ``N(0, s_c^2)`` on ``dx, dy``, ``s_c ~ U(0, contact_noise)`` per episode,
    while it slides along a pressed surface (:meth:`ExpertPolicy.sliding_phases`).

    ``noise``, ``contact_noise``: action units (a fraction of the largest step); ``0`` executes
    the expert there. A ``contact_noise`` for a task whose expert has no sliding phase is a
    ``ValueError`` at ``reset``.
    """

    def __init__(
        self, env: Any, noise: float, strategy: str = "force", exact: bool = False,
        contact_noise: float = 0.0,
    ) -> None:  # fmt: skip
        for name, value in (("noise", noise), ("contact_noise", contact_noise)):
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        super().__init__(env, strategy, exact)
        self.noise = float(noise)
        self.contact_noise = float(contact_noise)
        self.scale = 0.0
        self.contact_scale = 0.0
        self._sliding: tuple[str, ...] = ()  # the expert's sliding phases, read at reset
        self._rng = np.random.default_rng(0)
        self._contact_rng = np.random.default_rng(0)

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self._rng = np.random.default_rng([_DART_STREAM, int(seed or 0)])
        self.scale = float(self._rng.uniform(0.0, self.noise)) if self.noise > 0 else 0.0
        self.episode_info = {"noise_scale": self.scale}
        if self.contact_noise > 0:
            self._sliding = self.shadow.sliding_phases()
            if not self._sliding:
                raise ValueError(
                    "contact noise needs an expert that slides along a surface it presses "
                    "(CleanWhiteboard's); this task's expert has no SLIDING_PHASES"
                )
            # a stream of its own: the approach noise keeps its values
            self._contact_rng = np.random.default_rng([_DART_STREAM, int(seed or 0), 1])
            self.contact_scale = float(self._contact_rng.uniform(0.0, self.contact_noise))
            self.episode_info["contact_noise_scale"] = self.contact_scale

    def execute(self, obs: Mapping[str, Any], label: np.ndarray) -> tuple[np.ndarray, int]:
        phase = self.shadow.expert_phase()
        if self.scale > 0.0 and phase in NOISY_PHASES:
            dims, rng, scale = NOISE_DIMS, self._rng, self.scale
        elif self.contact_scale > 0.0 and phase in self._sliding:
            dims, rng, scale = LATERAL_DIMS, self._contact_rng, self.contact_scale
        else:
            return label, EXECUTED_BY["expert"]
        executed = np.array(label, dtype=np.float64)
        executed[dims] += rng.normal(0.0, scale, size=len(executed[dims]))
        return np.clip(executed, -1.0, 1.0), EXECUTED_BY["noisy_expert"]


class DAggerPolicy(ShadowedPolicy):
    """Execute ``learner`` (or, with probability ``beta`` per step, the expert's label).

    The learner acts on what an evaluation shows it (a sensor-free agent ignores ``"force"``).

    The learner is asked every step, so its own replanning state advances as in evaluation.
    """

    def __init__(
        self,
        env: Any,
        learner: Policy,
        beta: float,
        strategy: str = "force",
        tags: Mapping[str, Any] | None = None,
        exact: bool = False,
    ) -> None:
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta must be in [0, 1], got {beta!r}")
        super().__init__(env, strategy, exact)
        self.learner = learner
        self.beta = float(beta)
        self.tags = dict(tags or {})  # extra episode columns (fdvla-gym dagger: its round)
        self._rng = np.random.default_rng(0)

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self.learner.reset(seed=seed)
        self._rng = np.random.default_rng([_DART_STREAM + 1, int(seed or 0)])
        self.episode_info = {"beta": self.beta, **self.tags}

    def execute(self, obs: Mapping[str, Any], label: np.ndarray) -> tuple[np.ndarray, int]:
        learned = np.asarray(self.learner.act(obs), dtype=np.float32)
        if self._rng.random() < self.beta:
            return label, EXECUTED_BY["expert"]
        return learned, EXECUTED_BY["learner"]
