"""``train_agent``: build the dataset and an imitation agent for a training preset, then train
(what ``fdvla-gym train --agent <name> --data <dir>`` runs)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from fdvla_gym.agents.base import ImitationAgent
from fdvla_gym.train.loop import train
from fdvla_gym.train.presets import agent_kwargs, train_preset
from fdvla_gym.train.run_safety import check_run_dir, seed_everything

# ``train_agent`` keyword arguments that go to :func:`train` (the rest configure the agent)
TRAIN_KEYS = frozenset({
    "batch_size", "lr", "save_every", "log_every", "num_workers", "warmup_steps", "decay_steps",
    "decay_lr", "weight_decay", "betas", "grad_clip_norm", "progress", "overwrite", "keep_last",
    "keep_every", "per_sample_noise", "compile",
})  # fmt: skip


def check_trainable(agent_name: str, agent: Any = None) -> None:
    """Raise ``ValueError`` unless ``agent_name`` (or the built ``agent``) learns from demos
    (the registry's kind ``"imitation"``; an unknown name is a ValueError too)."""
    from fdvla_gym import agents

    info = agents.info(agent_name)
    if info.kind != "imitation" or (agent is not None and not isinstance(agent, ImitationAgent)):
        rl = " (train it by RL: --task instead of --data)" if info.kind == "rl" else ""
        raise ValueError(
            f"agent {agent_name!r} cannot be trained on demonstrations{rl}; imitation agents: "
            f"{', '.join(agents.available('imitation'))}"
        )


def _check_dataset_has_force(agent: ImitationAgent, dataset: Any, data_dir: str | Path) -> None:
    from fdvla_gym import spec

    features = getattr(getattr(dataset, "meta", None), "features", None)  # DemoDataset's
    if agent.data_request().force and features is not None and spec.FORCE_FEATURE not in features:
        raise ValueError(
            f"agent {agent.name!r} learns from the force window but dataset {data_dir} has no "
            f"{spec.FORCE_FEATURE} (recorded with force_sensor='none')"
        )


def dataset_state_names(data_dir: str | Path) -> tuple[str, ...] | None:
    """Names of a dataset's ``observation.state`` (older datasets: the layout of that length);
    ``None`` when ``data_dir`` has no ``meta/info.json`` (the dataset loader reports that)."""
    from fdvla_gym import spec
    from fdvla_gym.data.reader import LeRobotV3Dataset

    if not (Path(data_dir) / "meta" / "info.json").is_file():
        return None
    feature = LeRobotV3Dataset(data_dir, load_data=False).info["features"][spec.STATE_FEATURE]
    names = feature.get("names")
    if names:
        return tuple(names)
    dim = int(feature["shape"][0])
    for profile in spec.JOINT_TORQUE_PROFILES:
        if len(spec.state_names(profile)) == dim:
            return spec.state_names(profile)
    raise ValueError(f"{data_dir}: observation.state has {dim} entries and no names")


def train_agent(
    agent_name: str,
    data_dir: str | Path,
    preset: str = "cpu",
    steps: int | None = None,
    out_dir: str | Path | None = None,
    resume: bool = False,
    seed: int = 0,
    episodes: Sequence[int] | None = None,
    **overrides: Any,
) -> dict[str, Any]:
    """Build the dataset (``fdvla_gym.data.DemoDataset``; ``episodes``: train on these episode
    indices only, default all) and the agent for a training preset and train. ``overrides``: training arguments (batch_size, lr, save_every, overwrite, keep_last,
    keep_every, ...) or agent config fields (e.g. ``chunk_size``, ``image_size``,
    ``agent_preset`` for the model size). Every RNG is seeded with ``seed`` before the agent is
    built, so the same call gives bitwise identical checkpoints. Returns :func:`train`'s summary
    with ``"agent"`` added."""
    from fdvla_gym import agents
    from fdvla_gym.data import DemoDataset

    p = train_preset(preset)
    check_trainable(agent_name)
    out_dir = (
        Path(out_dir) if out_dir is not None else Path("outputs/train") / f"{agent_name}_{preset}"
    )
    train_kw = {k: overrides.pop(k) for k in list(overrides) if k in TRAIN_KEYS}
    check_run_dir(out_dir, resume=resume, overwrite=bool(train_kw.get("overwrite", False)))
    agent_kw = agent_kwargs(agent_name, p, overrides)
    names = dataset_state_names(data_dir)
    if names is not None:  # the agent learns the dataset's state layout
        agent_kw.setdefault("state_dim", len(names))
        agent_kw.setdefault("state_names", names)
    seed_everything(seed)  # before anything random is built
    agent = agents.make(agent_name, **agent_kw)
    check_trainable(agent_name, agent)
    request = agent.data_request()
    dataset = DemoDataset(data_dir, chunk_size=request.chunk_size, n_obs_steps=request.n_obs_steps,
                          episodes=episodes, include_point_cloud=request.point_cloud,
                          start_frame_cameras=request.start_frame_cameras)  # fmt: skip
    _check_dataset_has_force(agent, dataset, data_dir)
    agent.set_stats(dataset.stats)
    for key in ("batch_size", "save_every", "log_every", "keep_last", "keep_every"):
        train_kw.setdefault(key, getattr(p, key))
    result = train(agent, dataset, steps=int(steps if steps is not None else p.steps),
                   out_dir=out_dir, resume=resume, seed=seed, **train_kw)  # fmt: skip
    result["agent"] = agent
    return result
