"""stable-baselines3 agents (SAC, PPO) on the state + force view of the envs.

Training: :func:`train_rl` (``fdvla-gym train --agent sac --task PressButton --timesteps N``).
Checkpoints use the package layout: ``config.json`` + ``model.safetensors`` holding the SB3
policy's state dict (no pickle); :func:`load` rebuilds the SB3 model and loads the weights.
During training the checkpoint is rewritten every ``save_every`` timesteps and on Ctrl-C, and
SB3's ``Monitor`` logs every episode (return, length, ``is_success``) to ``monitor.csv``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fdvla_gym.agents.base import (
    CONFIG_FILE,
    WEIGHTS_FILE,
    check_required_keys,
    config_from_checkpoint,
    load_safetensors_checked,
    register_agent,
    save_checkpoint,
)
from fdvla_gym.agents.config import check_config_fields

ALGORITHMS = ("sac", "ppo")


@dataclass
class RLConfig:
    """SB3 agent settings. ``task`` fixes the observation/action spaces of the policy."""

    algorithm: str = "sac"
    task: str = "PressButton"
    force_sensor: str = "ur5e"
    force_window: int = 24
    seed: int = 0
    learning_rate: float = 3e-4
    net_arch: list[int] = field(default_factory=lambda: [256, 256])
    # SAC
    buffer_size: int = 200_000
    learning_starts: int = 1000
    batch_size: int = 256
    # PPO
    n_steps: int = 1024

    def __post_init__(self) -> None:
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"algorithm must be one of {ALGORITHMS}, got {self.algorithm!r}")
        if self.force_sensor not in ("ur5e", "ideal", "none"):
            raise ValueError(
                f"force_sensor must be 'ur5e', 'ideal' or 'none', got {self.force_sensor!r}"
            )
        for name in ("learning_rate", "buffer_size", "batch_size", "n_steps", "force_window"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.learning_starts < 0:
            raise ValueError(f"learning_starts must be >= 0, got {self.learning_starts}")
        from fdvla_gym.envs.registration import env_id_for

        env_id_for(self.task)  # raises a clear error for an unknown task


class SB3Agent:
    """An SB3 policy acting through ``act(obs)`` on the normal env observation."""

    def __init__(self, config: RLConfig, model: Any = None) -> None:
        from fdvla_gym.envs.wrappers import make_sb3_env

        self.config = config
        self.name = config.algorithm
        self.requires = frozenset(
            {"state", "force"} if config.force_sensor != "none" else {"state"}
        )
        self.env = make_sb3_env(
            config.task, force_sensor=config.force_sensor, force_window=config.force_window
        )
        self.model = model if model is not None else self._build_model()

    def _build_model(self) -> Any:
        import stable_baselines3 as sb3

        cfg = self.config
        policy_kwargs = {"net_arch": list(cfg.net_arch)}
        if cfg.algorithm == "sac":
            return sb3.SAC(
                "MultiInputPolicy",
                self.env,
                learning_rate=cfg.learning_rate,
                buffer_size=cfg.buffer_size,
                learning_starts=cfg.learning_starts,
                batch_size=cfg.batch_size,
                seed=cfg.seed,
                policy_kwargs=policy_kwargs,
                device="cpu",
                verbose=0,
            )
        return sb3.PPO(
            "MultiInputPolicy",
            self.env,
            learning_rate=cfg.learning_rate,
            n_steps=cfg.n_steps,
            batch_size=min(cfg.batch_size, cfg.n_steps),
            seed=cfg.seed,
            policy_kwargs=policy_kwargs,
            device="cpu",
            verbose=0,
        )

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.model.set_random_seed(seed)

    def _view(self, obs: Mapping[str, Any]) -> dict[str, np.ndarray]:
        check_required_keys(self.name, self.requires, obs)
        view = {"state": np.asarray(obs["state"], dtype=np.float32)}
        if "force" in self.requires:
            view["force"] = np.asarray(obs["force"], dtype=np.float32).reshape(-1)
        return view

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        action, _ = self.model.predict(self._view(obs), deterministic=True)
        return np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)

    def learn(
        self,
        timesteps: int,
        progress_bar: bool = False,
        out_dir: str | Path | None = None,
        save_every: int | None = None,
    ) -> None:
        """Train for ``timesteps`` env steps.

        With ``out_dir``: episodes are logged to ``out_dir/monitor.csv``, the checkpoint is saved
        every ``save_every`` timesteps, and an interrupted run (Ctrl-C) saves the policy as it is
        before re-raising, so no finished training is lost.
        """
        if timesteps <= 0:
            raise ValueError(f"timesteps must be > 0, got {timesteps}")
        if save_every is not None and save_every <= 0:
            raise ValueError(f"save_every must be > 0, got {save_every}")
        callback = None
        if out_dir is not None:
            from stable_baselines3.common.monitor import Monitor

            Path(out_dir).mkdir(parents=True, exist_ok=True)
            # wrap the bare env, so that a second learn() does not stack monitors
            bare = self.env.env if isinstance(self.env, Monitor) else self.env
            self.env = Monitor(
                bare, str(Path(out_dir) / "monitor.csv"), info_keywords=("is_success",)
            )
            self.model.set_env(self.env)
            self.model.set_random_seed(self.config.seed)  # set_env drops the env's seed
            if save_every:
                from stable_baselines3.common.callbacks import ConvertCallback, EveryNTimesteps

                def save_checkpoint(_locals: dict, _globals: dict) -> bool:
                    self.save(out_dir)
                    return True  # keep training

                callback = EveryNTimesteps(save_every, ConvertCallback(save_checkpoint))
        try:
            self.model.learn(
                total_timesteps=int(timesteps), progress_bar=progress_bar, callback=callback
            )
        except KeyboardInterrupt:
            if out_dir is not None:
                self.save(out_dir)
            raise

    def save(self, directory: str | Path) -> Path:
        """Write model.safetensors (the SB3 policy's state dict) and config.json
        (:func:`~fdvla_gym.agents.base.save_checkpoint`; no stats)."""
        return save_checkpoint(
            directory, self.name, asdict(self.config), self.model.policy.state_dict()
        )


def _factory(algorithm: str):
    def make(**overrides: Any) -> SB3Agent:
        overrides.pop("preset", None)  # presets do not apply to RL agents
        check_config_fields(RLConfig, overrides, "RL")
        return SB3Agent(RLConfig(algorithm=algorithm, **overrides))

    return make


def load(directory: Path, payload: dict) -> SB3Agent:
    from fdvla_gym.agents.base import CheckpointError

    config = config_from_checkpoint(directory, payload, lambda c: RLConfig(**c), "RL")
    agent = SB3Agent(config)
    state = load_safetensors_checked(directory / WEIGHTS_FILE)
    try:
        agent.model.policy.load_state_dict(state)
    except RuntimeError as err:
        raise CheckpointError(
            f"weights in {directory} do not fit the {config.algorithm} policy: {err}"
        ) from err
    return agent


def train_rl(
    algorithm: str,
    task: str,
    timesteps: int,
    out_dir: str | Path,
    seed: int = 0,
    progress: bool = True,
    save_every: int | None = 5000,
    overwrite: bool = False,
    **overrides: Any,
) -> SB3Agent:
    """Train an SB3 agent on ``task`` for ``timesteps`` env steps and save it to ``out_dir``.

    ``out_dir`` also gets ``monitor.csv`` (one row per episode) and is rewritten every
    ``save_every`` timesteps and on Ctrl-C. ``ValueError`` before any work when ``out_dir``
    already holds a trained agent and ``overwrite`` is false (RL training does not resume);
    ``NotADirectoryError`` when it is a file.
    """
    import os

    import torch

    _check_out_dir(Path(out_dir), overwrite)

    if "OMP_NUM_THREADS" not in os.environ:
        torch.set_num_threads(1)  # small MLPs: one thread is faster on 2 cores (see train/loop.py)
    agent = SB3Agent(RLConfig(algorithm=algorithm, task=task, seed=seed, **overrides))
    agent.learn(timesteps, progress_bar=progress, out_dir=out_dir, save_every=save_every)
    agent.save(out_dir)
    return agent


def _check_out_dir(path: Path, overwrite: bool) -> None:
    if path.exists() and not path.is_dir():
        raise NotADirectoryError(f"--out {path} is a file, not a checkpoint directory")
    if (path / CONFIG_FILE).exists() and not overwrite:
        raise ValueError(
            f"{path} already holds a trained agent; choose a new --out or pass --overwrite to "
            "replace it (RL training does not resume)"
        )


for _algorithm in ALGORITHMS:
    register_agent(
        _algorithm,
        _factory(_algorithm),
        load,
        description=f"stable-baselines3 {_algorithm.upper()} on state + force",
        kind="rl",
        requires={"state", "force"},  # the default force_sensor="ur5e"
    )
