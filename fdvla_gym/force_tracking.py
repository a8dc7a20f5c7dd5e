"""How well a force-distilling agent's predicted force token tracks the real one.

On evaluation rollouts (the agent acts sensor-free; the simulated UR5e sensor still records),
each step compares the FDM's prediction ``f_pF`` (from vision and state) with ``f_aF``, the
token the agent's force encoder makes from the measured wrench window:

- cosine similarity of ``f_pF`` and ``f_aF`` per step;
- R^2 of a linear (ridge) read-out of the noise-free wrench from ``f_pF``, fitted on half of
  the steps and scored on the other half: how much force information the token carries
  (axes that barely vary on the rollouts get no R^2); beside it the same read-out from the
  agent's state vector on the same steps (with the profile's joint torques: what a linear
  probe gets without vision or a learned module, the floor the token should beat).

The rollouts run through :func:`fdvla_gym.rollout.run_episode`; :class:`ForceTokenTracker` is
the subscriber that reads the tokens at every step. Which agents distil force is the registry's
``AgentInfo.distills_force``.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fdvla_gym.agent_env import agent_image_size, build_agent, joint_torque_for, make_env
from fdvla_gym.rollout import EVAL_SEED_START, Subscriber, Transition, run_episode, seed_episode
from fdvla_gym.spec import FORCE_FEATURE, WRENCH_NAMES


class NotDistillingError(ValueError):
    """The agent has no force distillation module, so there is no predicted token to track."""


def distilling_agents() -> list[str]:
    """The registered agents that predict a force token (``AgentInfo.distills_force``)."""
    from fdvla_gym import agents

    return [n for n in agents.available() if agents.info(n).distills_force]


def check_distills_force(agent: Any, agent_spec: str = "") -> None:
    """:class:`NotDistillingError` unless the registry says ``agent`` distils force."""
    from fdvla_gym import agents

    name = getattr(agent, "name", agent_spec)
    if name in agents.available() and agents.info(name).distills_force:
        return
    raise NotDistillingError(
        f"agent {name!r} has no force distillation module; force-token tracking applies to "
        f"{' and '.join(distilling_agents())}"
    )


def force_tokens(agent: Any, obs: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """(D,) predicted token ``f_pF`` and (D,) actual token ``f_aF`` of a force-distilling VLA
    agent for one observation (which must hold the measured ``"force"`` window)."""
    import torch

    core = agent.core
    with torch.no_grad():
        inputs = agent.obs_inputs(obs)
        force = torch.as_tensor(np.asarray(obs["force"], dtype=np.float32))[None].to(agent.device)
        force = agent.normalizer.normalize(FORCE_FEATURE, force)
        cache = core.percept(inputs["images"], inputs["lang_ids"], inputs["lang_mask"])
        _, aux = core.control_tokens(cache["f_v"], inputs["state"], force)
    predicted = aux["f_pF"].reshape(-1).float().cpu().numpy()
    return predicted, aux["f_aF"].reshape(-1).float().cpu().numpy()


class ForceTokenTracker(Subscriber):
    """Subscriber recording, for the observation before every action: both force tokens, the
    true wrench (mean over the sensor window) and the measured fz (mean over the window)."""

    def __init__(self, agent: Any) -> None:
        self.agent = agent
        self.predicted: list[np.ndarray] = []
        self.actual: list[np.ndarray] = []
        self.wrench: list[np.ndarray] = []
        self.state: list[np.ndarray] = []
        self.measured_fz: list[float] = []

    def on_step(self, transition: Transition) -> None:
        obs, info = transition.obs, transition.info
        predicted, actual = force_tokens(self.agent, obs)
        self.predicted.append(predicted)
        self.actual.append(actual)
        self.wrench.append(np.asarray(info["force_true"], dtype=float).mean(axis=0))
        self.state.append(np.asarray(obs["state"], dtype=float))
        self.measured_fz.append(float(np.asarray(obs["force"])[:, 2].mean()))

    def summary(self) -> dict[str, Any]:
        """Cosine similarity of the tokens, the read-out R^2 per wrench axis and the traces."""
        predicted, actual = np.array(self.predicted), np.array(self.actual)
        wrench = np.array(self.wrench)
        cosine = (predicted * actual).sum(1) / (
            np.linalg.norm(predicted, axis=1) * np.linalg.norm(actual, axis=1) + 1e-12
        )
        r2, readout = _ridge_r2(predicted, wrench)
        r2_actual, _ = _ridge_r2(actual, wrench)  # what the distillation target itself carries
        r2_state, _ = _ridge_r2(np.array(self.state), wrench)  # the floor: the state alone
        return {
            "steps": len(predicted),
            "cosine_mean": float(cosine.mean()),
            "cosine_median": float(np.median(cosine)),
            "readout_r2": _per_axis(r2),
            # mean over the force axes that vary on these rollouts (>= 0.5 N spread)
            "readout_r2_force_mean": _force_mean(r2),
            # the same read-out from the actual-force token f_aF (the distillation target): a
            # target that carries little of the force caps what f_pF can
            "readout_r2_actual": _per_axis(r2_actual),
            "readout_r2_actual_force_mean": _force_mean(r2_actual),
            # the same read-out from the agent's state vector on the same steps
            "readout_r2_state": _per_axis(r2_state),
            "readout_r2_state_force_mean": _force_mean(r2_state),
            "trace": {
                "cosine": cosine.tolist(),
                "measured_fz": list(self.measured_fz),
                "true_fz": wrench[:, 2].tolist(),
                "readout_fz": readout[:, 2].tolist(),
            },
        }


def _per_axis(r2: np.ndarray) -> dict[str, float | None]:
    """R^2 per wrench axis (None: the axis did not vary)."""
    return {name: (None if np.isnan(v) else float(v)) for name, v in zip(WRENCH_NAMES, r2)}


def _force_mean(r2: np.ndarray) -> float | None:
    """Mean R^2 over the force axes that varied (None: none did)."""
    return float(np.nanmean(r2[:3])) if np.isfinite(r2[:3]).any() else None


def _ridge_r2(
    x: np.ndarray, y: np.ndarray, alpha: float = 10.0, min_std: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """Fit y ~ x W (standardised x, ridge ``alpha``) on even rows; R^2 per output on odd rows.

    Outputs whose held-out spread is below ``min_std`` (e.g. lateral forces in a pure push)
    have no variance to explain: their R^2 is NaN. Returns (R^2, predictions for all rows).
    """
    mean, std = x.mean(axis=0), x.std(axis=0) + 1e-6
    z = np.concatenate([(x - mean) / std, np.ones((len(x), 1))], axis=1)
    train, test = z[0::2], z[1::2]
    w = np.linalg.solve(train.T @ train + alpha * np.eye(z.shape[1]), train.T @ y[0::2])
    pred = test @ w
    resid = ((y[1::2] - pred) ** 2).sum(axis=0)
    total = ((y[1::2] - y[1::2].mean(axis=0)) ** 2).sum(axis=0)
    informative = y[1::2].std(axis=0) >= min_std
    r2 = np.where(informative, 1.0 - resid / np.maximum(total, 1e-12), np.nan)
    return r2, z @ w


def force_token_tracking(
    agent_spec: str,
    task: str,
    episodes: int = 3,
    seed_start: int | None = None,
    image_size: int | None = None,
    max_episode_steps: int | None = None,
    agent_overrides: dict | None = None,
) -> dict[str, Any]:
    """Roll out a force-distilling agent and report token cosine similarity and read-out R^2.
    ``agent_overrides``: as :func:`fdvla_gym.agent_env.build_agent`'s (a checkpoint's acting
    settings), so that the rollouts act as the evaluation's do.

    The agent acts sensor-free; the env's simulated UR5e sensor still records (``f_aF`` is
    made from it). Episodes use seeds ``seed_start`` (default :data:`EVAL_SEED_START`) on,
    the global RNGs seeded per episode. :class:`NotDistillingError` for another agent.
    """
    agent = build_agent(agent_spec, None, **(agent_overrides or {}))
    check_distills_force(agent, agent_spec)
    size = image_size if image_size is not None else agent_image_size(agent)
    # the real force is read from the sensor; the state layout is the one the agent was trained on
    env = make_env(task, max_episode_steps, obs_mode="rgb", image_size=size, force_sensor="ur5e",
                   joint_torque=joint_torque_for(agent))  # fmt: skip
    tracker = ForceTokenTracker(agent)
    start = EVAL_SEED_START if seed_start is None else seed_start
    try:
        for seed in range(start, start + episodes):
            seed_episode(seed)
            run_episode(env, agent, seed, [tracker])
    finally:
        env.close()
    return {"agent": str(agent_spec), "task": task, "episodes": episodes, **tracker.summary()}


def plot_force_tracking(report: dict[str, Any], path: str | Path) -> None:
    """Predicted (linear read-out of f_pF) vs measured force over the rollout, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trace = report["trace"]
    fig, axes = plt.subplots(2, 1, figsize=(7, 4.5), sharex=True, dpi=110)
    axes[0].plot(trace["measured_fz"], lw=0.8, label="measured fz (ur5e sensor)")
    axes[0].plot(trace["true_fz"], lw=1.2, label="true fz")
    axes[0].plot(trace["readout_fz"], lw=1.2, label="linear read-out of f_pF")
    axes[0].set_ylabel("force [N]")
    axes[0].legend(fontsize=7)
    axes[1].plot(trace["cosine"], lw=1.0)
    axes[1].set_ylabel("cos(f_pF, f_aF)")
    axes[1].set_xlabel("control step")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
