"""Does a policy's action move with the force? A counterfactual probe on demo contact events.

For each demo episode the contact event is the frame ``b`` where the noise-free push force
(``observation.force_true``, fz averaged over the last 4 samples of the window) changes the most
over the next ``lag`` frames, ``a = b + lag``: on PressButton the latch giving way, on the other
tasks the largest contact transient (touching the board, the plug seating). Then:

- **expert response**: ``|label_a - label_b|`` over ``dx, dy, dz`` (the demo's own actions);
- **force-only response** (agents that read the sensor): the same images and state of frame
  ``b``, once with frame ``b``'s force window and once with frame ``a``'s;
  ``|pi(o_b, F_a) - pi(o_b, F_b)|`` of the chunk's first action, the flow noise fixed;
- **full response** (every agent): ``|pi(o_a) - pi(o_b)|``: the whole observation after the event;
- **token response** (force-distilling agents): the change of the FDM's predicted token between
  ``o_b`` and ``o_a`` over the change of the token its force encoder makes from the true windows.

:func:`force_sensitivity` gives an agent's mean responses and their ratios to the expert's
(``1.0``: it reacts as much as the expert; ``0``: the action does not move with the force at
all). An agent whose force-only ratio is near 0 does not use the sensor, whatever its success
rate. Which agents the probe applies to is the registry's: those that read ``"force"`` or
distil it (:func:`probed_agents`). ``benchmarks/force_sensitivity.py`` is its command line; the
benchmark probes every such cell on its own demos.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

FZ_TAIL = 4  # window samples averaged into one force reading
TRANSLATION = slice(0, 3)
PROBE_EPISODES = 20  # demo episodes probed by default
PROBE_LAG = 3  # frames between the event's before and after


def probed_agents() -> list[str]:
    """The registered agents the probe applies to: they read the F/T window or distil it."""
    from fdvla_gym import agents

    return [n for n in agents.available() if _is_probed(n)]


def _is_probed(name: str) -> bool:
    from fdvla_gym import agents

    info = agents.info(name)
    return info.kind == "imitation" and ("force" in info.requires or info.distills_force)


def contact_event(force_true: np.ndarray, lag: int) -> int:
    """force_true: (T, W, 6) windows -> the frame ``b`` maximising ``|fz(b + lag) - fz(b)|``."""
    fz = np.asarray(force_true)[:, -FZ_TAIL:, 2].mean(axis=1)
    if len(fz) <= lag:
        raise ValueError(f"an episode of {len(fz)} frames is too short for lag {lag}")
    return int(np.argmax(np.abs(fz[lag:] - fz[:-lag])))


def frame_obs(episode: Mapping[str, Any], t: int, force_from: int | None = None) -> dict[str, Any]:
    """The env-format observation of frame ``t`` (force window from frame ``force_from``)."""
    cams = [
        k.removeprefix("observation.images.")
        for k in episode
        if k.startswith("observation.images.")
    ]
    obs = {  # copies: the episode's arrays are read-only views
        "images": {c: np.array(episode[f"observation.images.{c}"][t]) for c in cams},
        "state": np.array(episode["observation.state"][t]),
        "instruction": episode["task"][t],
    }
    if "observation.force" in episode:
        obs["force"] = np.array(
            episode["observation.force"][t if force_from is None else force_from]
        )
    return obs


def first_action(agent: Any, obs: Mapping[str, Any], seed: int) -> np.ndarray:
    """The first action of the agent's chunk for ``obs`` with its sampling noise seeded."""
    agent.reset(seed=seed)
    return np.asarray(agent.act_chunk(obs)[0] if hasattr(agent, "act_chunk") else agent.act(obs))


def probe_episode(agent: Any, episode: Mapping[str, Any], lag: int, seed: int) -> dict[str, float]:
    """Responses at one episode's contact event (see the module docstring)."""
    b = contact_event(episode["observation.force_true"], lag)
    a = b + lag
    labels = episode["action"]
    out = {
        "event_frame": b,
        "expert": float(np.linalg.norm(labels[a, TRANSLATION] - labels[b, TRANSLATION])),
    }
    ob, oa = frame_obs(episode, b), frame_obs(episode, a)
    act_b = first_action(agent, ob, seed)
    out["full"] = _dist(first_action(agent, oa, seed), act_b)
    if "force" in getattr(agent, "requires", ()):
        out["force_only"] = _dist(
            first_action(agent, frame_obs(episode, b, force_from=a), seed), act_b
        )
    if _distills(agent):
        from fdvla_gym.force_tracking import force_tokens

        true = episode["observation.force_true"]  # copies: read-only views do not go to torch
        pb, ab = force_tokens(agent, {**ob, "force": np.array(true[b])})
        pa, aa = force_tokens(agent, {**oa, "force": np.array(true[a])})
        out["token_pred"] = float(np.linalg.norm(pa - pb))
        out["token_true"] = float(np.linalg.norm(aa - ab))
    return out


def _dist(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(x)[TRANSLATION] - np.asarray(y)[TRANSLATION]))


def _distills(agent: Any) -> bool:
    from fdvla_gym import agents

    name = getattr(agent, "name", "")
    return name in agents.available() and agents.info(name).distills_force


def summarise(rows: Sequence[Mapping[str, float]]) -> dict[str, Any]:
    """Mean responses over the episodes and their ratios to the expert's."""
    mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if k != "event_frame"}
    expert = mean["expert"]
    out: dict[str, Any] = {"episodes": len(rows), "mean": mean}
    for k in ("force_only", "full"):
        if k in mean:
            out[f"{k}_ratio"] = mean[k] / expert if expert > 0 else None  # no expert response
    if "token_pred" in mean:
        out["token_ratio"] = mean["token_pred"] / max(mean["token_true"], 1e-12)
    return out


def demo_episodes(data_dir: Any, episodes: int = PROBE_EPISODES) -> list[dict[str, Any]]:
    """The first ``episodes`` episodes of a demo dataset recorded with the F/T sensor.
    ``ValueError`` for a dataset without ``observation.force_true``."""
    from fdvla_gym.data.reader import LeRobotV3Dataset

    ds = LeRobotV3Dataset(data_dir)
    if "observation.force_true" not in ds.features:
        raise ValueError(f"{data_dir} has no observation.force_true (collect with the F/T sensor)")
    return [ds.get_episode(i) for i in range(min(episodes, ds.total_episodes))]


def force_sensitivity(
    checkpoint: Any,
    episodes: Sequence[Mapping[str, Any]],
    lag: int = PROBE_LAG,
    agent_overrides: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Probe a checkpoint (acting with ``agent_overrides``, e.g. a recipe's acting settings) at
    the contact event of every demo episode: ``{"agent", "episodes", "mean", "force_only_ratio"
    (agents that read the sensor), "full_ratio", "token_ratio" (distilling agents),
    "per_episode"}``."""
    from fdvla_gym.agent_env import build_agent

    agent = build_agent(str(checkpoint), **dict(agent_overrides or {}))
    rows = [probe_episode(agent, ep, lag, seed=i) for i, ep in enumerate(episodes)]
    return {"agent": getattr(agent, "name", str(checkpoint)), "lag": lag, **summarise(rows),
            "per_episode": rows}  # fmt: skip
