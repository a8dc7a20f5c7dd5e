"""The DP3-style agent: point cloud + state -> DDIM-sampled action chunk.

Inference (``act``)::

    obs["point_cloud"] (N, 3) --crop (optional)--> FPS --> (num_points, 3) --+
    obs["state"] (26,) --min/max to [-1, 1]-----------------------------------+--> history of
    the last n_obs_steps (=2) steps (the first repeated at episode start) --> encoder -->
    global condition (B, 2 * 128) --> DDIM (10 steps, diffusers) on the U-Net --> (16, 7)
    normalised chunk --> unnormalise --> queue the first n_action_steps (=8) --> pop one,
    clip to [-1, 1].

Training (``compute_loss``): the target is the normalised chunk of ``horizon`` actions starting at
the current frame (what the data loader yields), noised with the scheduler's ``add_noise`` at a
uniformly drawn train step; the U-Net predicts the clean sample (``prediction_type="sample"``);
the MSE is masked by ``action_is_pad``. Noise and timesteps come from torch's global RNG, so the
trainer's ``torch.manual_seed`` makes a run reproducible. After every optimiser step the trainer
calls :meth:`DP3Agent.after_optimizer_step` (the :class:`~fdvla_gym.agents.base.ImitationAgent`
contract) to update the EMA weights that ``act`` and ``save`` use. State, action and point
cloud are min/max-normalised by the package's one :class:`~fdvla_gym.agents.normalize.Normalizer`.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from collections import deque
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from diffusers import DDIMScheduler
from torch import nn
from torch.optim.swa_utils import AveragedModel

from fdvla_gym.agents.base import (
    STATS_FILE,
    WEIGHTS_FILE,
    CheckpointError,
    ImitationAgent,
    check_required_keys,
    config_from_checkpoint,
    load_safetensors_checked,
    owned_array,
    require_file,
    save_checkpoint,
)
from fdvla_gym.agents.config import DataRequest
from fdvla_gym.agents.dp3.config import DP3Config
from fdvla_gym.agents.dp3.encoder import DP3Encoder
from fdvla_gym.agents.dp3.pointcloud import crop_mask, farthest_point_sample_batch
from fdvla_gym.agents.dp3.unet import ConditionalUnet1D
from fdvla_gym.agents.normalize import Normalizer
from fdvla_gym.spec import ACTION_FEATURE, POINT_CLOUD_FEATURE, STATE_FEATURE

MODEL_PREFIX = "model."
EMA_PREFIX = "ema."
EMA_COUNT_KEY = "ema_meta.n_averaged"


# sampled training clouds kept by the FPS cache (~6 kB each at 512 points: ~300 MB at most)
FPS_CACHE_MAX_CLOUDS = 50_000
# min/max onto [-1, 1] for every feature DP3 reads (a constant dimension is only shifted)
NORM_MODES = {STATE_FEATURE: "min_max", ACTION_FEATURE: "min_max", POINT_CLOUD_FEATURE: "min_max"}


def _stat_vector(stats: Mapping[str, Any], feature: str, key: str) -> np.ndarray:
    try:
        value = stats[feature][key]
    except (KeyError, TypeError) as err:
        raise ValueError(
            f"stats lack {feature!r} -> {key!r} (a LeRobot-style stats dict is needed)"
        ) from err
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    return np.asarray(value, dtype=np.float64)


# ----------------------------------------------------------------------------- network


class DP3Model(nn.Module):
    """Observation encoder + conditional U-Net (everything with trainable weights)."""

    def __init__(self, config: DP3Config):
        super().__init__()
        self.n_obs_steps = config.n_obs_steps
        self.encoder = DP3Encoder(
            state_dim=config.state_dim,
            pointnet_dims=config.pointnet_dims,
            pointnet_out_dim=config.pointnet_out_dim,
            state_mlp_dims=config.state_mlp_dims,
        )
        self.unet = ConditionalUnet1D(
            input_dim=config.action_dim,
            global_cond_dim=config.global_cond_dim,
            diffusion_step_embed_dim=config.diffusion_step_embed_dim,
            down_dims=config.down_dims,
            kernel_size=config.kernel_size,
            n_groups=config.n_groups,
        )

    def encode_obs(self, points: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """points (B, T, n, 3), normalised state (B, T, D) -> global condition (B, T * 128)."""
        b, t = state.shape[:2]
        feat = self.encoder(points.flatten(0, 1), state.flatten(0, 1))  # (B*T, F)
        return feat.reshape(b, t * feat.shape[-1])

    def denoise(
        self, trajectory: torch.Tensor, timestep: torch.Tensor | int, global_cond: torch.Tensor
    ) -> torch.Tensor:
        """trajectory (B, H, A), timestep (B,) or scalar, global_cond (B, C) -> (B, H, A)."""
        return self.unet(trajectory, timestep, global_cond)

    def forward(
        self,
        trajectory: torch.Tensor,
        timestep: torch.Tensor | int,
        points: torch.Tensor,
        state: torch.Tensor,
    ) -> torch.Tensor:
        """The training forward: prepared points (B, T, n, 3) and normalised state (B, T, D)
        condition the denoising of ``trajectory`` (B, H, A) at ``timestep`` -> (B, H, A)."""
        return self.unet(trajectory, timestep, self.encode_obs(points, state))


def make_noise_scheduler(config: DP3Config) -> DDIMScheduler:
    """diffusers' DDIM scheduler with DP3's settings (no hand-written schedule anywhere)."""
    return DDIMScheduler(
        num_train_timesteps=config.num_train_timesteps,
        beta_schedule=config.beta_schedule,
        clip_sample=config.clip_sample,
        prediction_type=config.prediction_type,
        set_alpha_to_one=True,
        steps_offset=0,
    )


# ----------------------------------------------------------------------------- agent


class DP3Agent(ImitationAgent):
    """DP3-style point-cloud diffusion policy: an :class:`~fdvla_gym.agents.base.ImitationAgent`.

    ``fps_cache`` (default True): ``compute_loss`` farthest-point samples each distinct training
    cloud once and reuses that exact result when the cloud recurs (FPS is deterministic, so
    training is bitwise the same; `benchmarks/dp3_train_step.py` measures the time saved).
    ``act`` never caches: its clouds are new every step.
    """

    name = "dp3"
    requires = frozenset({"point_cloud", "state"})
    fps_cache = True

    def __init__(self, config: DP3Config | None = None):
        self.config = config if config is not None else DP3Config()
        cfg = self.config
        self.model = DP3Model(cfg)
        self.noise_scheduler = make_noise_scheduler(cfg)
        self.ema: AveragedModel | None = None
        if cfg.use_ema:
            self.ema = AveragedModel(self.model, multi_avg_fn=self._ema_update)
            self.ema.requires_grad_(False)
            self.ema.eval()
        self.normalizer = Normalizer(None, NORM_MODES)  # identity until set_stats
        self._has_stats = False
        self._obs_history: deque[tuple[torch.Tensor, torch.Tensor]] = deque(maxlen=cfg.n_obs_steps)
        self._action_queue: deque[np.ndarray] = deque()
        self._generator = torch.Generator().manual_seed(0)
        self._warned_single_cloud = False
        self._fps_cache: dict[bytes, torch.Tensor] = {}
        self.num_replans = 0  # chunks sampled by ``act`` since construction (diagnostics)

    # ------------------------------------------------------------------ EMA
    def ema_decay(self, step: int) -> float:
        """DP3's warm-up EMA decay for the ``step``-th update (0 for the first two updates)."""
        cfg = self.config
        step = max(0, step - 1)
        if step <= 0:
            return 0.0
        value = 1.0 - (1.0 + step / cfg.ema_inv_gamma) ** -cfg.ema_power
        return float(min(max(value, cfg.ema_min_decay), cfg.ema_max_decay))

    def _ema_update(
        self, ema_params: list, model_params: list, n_averaged: torch.Tensor | int
    ) -> None:
        decay = self.ema_decay(int(n_averaged))
        torch._foreach_lerp_(ema_params, model_params, 1.0 - decay)

    def after_optimizer_step(self) -> None:
        """Update the EMA weights; the trainer must call this after every ``optimizer.step()``."""
        if self.ema is not None:
            self.ema.update_parameters(self.model)

    @property
    def inference_model(self) -> DP3Model:
        """The EMA weights when enabled (as DP3 evaluates), else the raw model."""
        return self.ema.module if self.ema is not None else self.model  # type: ignore[return-value]

    # ------------------------------------------------------------------ training interface
    def module(self) -> DP3Model:
        """The trained network (the EMA copy is not part of it, nor of the optimiser's)."""
        return self.model

    def data_request(self) -> DataRequest:
        """``horizon`` actions, ``n_obs_steps`` observation steps and the point cloud."""
        cfg = self.config
        return DataRequest(cfg.chunk_size, n_obs_steps=cfg.n_obs_steps, point_cloud=True)

    def to(self, device: str | torch.device) -> DP3Agent:
        self.model.to(device)
        if self.ema is not None:
            self.ema.to(device)
        return self

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    @property
    def has_stats(self) -> bool:
        return self._has_stats

    def set_stats(self, stats: Mapping[str, Any]) -> None:
        """Set normalisation from LeRobot-style stats ``{feature: {"min", "max", ...}}``.

        "observation.state" and "action" are required (min/max of sizes state_dim / action_dim);
        "observation.point_cloud" is optional (per-xyz min/max; identity without it).
        """
        cfg = self.config
        kept: dict[str, dict[str, np.ndarray]] = {}
        for feature, dim in ((STATE_FEATURE, cfg.state_dim), (ACTION_FEATURE, cfg.action_dim)):
            mn, mx = _stat_vector(stats, feature, "min"), _stat_vector(stats, feature, "max")
            if mn.size != dim or mx.size != dim:
                raise ValueError(
                    f"stats[{feature!r}] min/max have {mn.size}/{mx.size} values, expected {dim}"
                )
            kept[feature] = {"min": mn, "max": mx}
        if POINT_CLOUD_FEATURE in stats and "min" in stats[POINT_CLOUD_FEATURE]:
            mn = _stat_vector(stats, POINT_CLOUD_FEATURE, "min")
            mx = _stat_vector(stats, POINT_CLOUD_FEATURE, "max")
            if mn.size % 3 or mx.size % 3:
                raise ValueError(f"stats[{POINT_CLOUD_FEATURE!r}] min/max must be per-xyz")
            kept[POINT_CLOUD_FEATURE] = {
                "min": mn.reshape(-1, 3).min(0),
                "max": mx.reshape(-1, 3).max(0),
            }
        self.normalizer = Normalizer(kept, NORM_MODES)
        self._has_stats = True

    def _crop_or_downsample(self, points: torch.Tensor) -> bool:
        """Whether :meth:`sample_points` changes clouds of this shape (a crop is configured or
        they do not have exactly ``num_points`` points)."""
        return self.config.crop_bounds is not None or points.shape[1] != self.config.num_points

    def sample_points(self, points: torch.Tensor) -> torch.Tensor:
        """Raw clouds (B, N, C>=3) -> (B, num_points, 3): optional crop, then FPS.

        Clouds that already have exactly ``num_points`` points (and no crop is configured) are
        taken as already sampled. Each cloud's result depends on that cloud alone.
        """
        cfg = self.config
        points = points[..., :3].float()
        if self._crop_or_downsample(points):
            mask = crop_mask(points, cfg.crop_bounds) if cfg.crop_bounds is not None else None
            points = farthest_point_sample_batch(
                points, cfg.num_points, mask=mask, start_index=cfg.fps_start_index
            )
        return points

    def prepare_points(self, points: torch.Tensor) -> torch.Tensor:
        """Raw clouds (B, N, C>=3) -> (B, num_points, 3): :meth:`sample_points`, then the
        normaliser. Used identically by ``act`` and ``compute_loss``."""
        return self.normalizer.normalize(POINT_CLOUD_FEATURE, self.sample_points(points))

    def _sample_points_cached(self, points: torch.Tensor) -> torch.Tensor:
        """:meth:`sample_points` for training batches, (B, N, C) -> (B, num_points, 3): a cloud
        whose bytes were sampled before gets that exact result back (a demo frame recurs every
        epoch), so FPS runs once per distinct cloud. Holds at most FPS_CACHE_MAX_CLOUDS."""
        clouds = points[..., :3].float().contiguous()
        if not self._crop_or_downsample(clouds):
            return clouds  # already sampled: nothing to cache
        keys = [hashlib.blake2b(c.tobytes(), digest_size=16).digest() for c in clouds.cpu().numpy()]
        first: dict[bytes, int] = {}  # each uncached cloud's first position in the batch
        for i, k in enumerate(keys):
            if k not in self._fps_cache:
                first.setdefault(k, i)
        fresh: dict[bytes, torch.Tensor] = {}
        if first:
            sampled = self.sample_points(clouds[list(first.values())])
            fresh = {k: s.clone() for k, s in zip(first, sampled)}
            room = max(FPS_CACHE_MAX_CLOUDS - len(self._fps_cache), 0)
            self._fps_cache.update(list(fresh.items())[:room])
        return torch.stack([self._fps_cache.get(k, fresh.get(k)) for k in keys])

    def _encoder_inputs(
        self, points: torch.Tensor, state: torch.Tensor, training: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw points (B, T or 1, N, C), raw state (B, T, D) -> the encoder's inputs: prepared
        points (B, T, num_points, 3) and normalised state (B, T, D).

        A single cloud (T = 1) is sampled once and shared by all T observation steps.
        ``training``: sample through the FPS cache (same result, see :attr:`fps_cache`).
        """
        b, t, n, c = points.shape
        sample = self._sample_points_cached if training and self.fps_cache else self.sample_points
        flat = self.normalizer.normalize(POINT_CLOUD_FEATURE, sample(points.reshape(b * t, n, c)))
        pts = flat.reshape(b, t, -1, 3)
        if t == 1 and state.shape[1] > 1:
            pts = pts.expand(-1, state.shape[1], -1, -1)
        return pts, self.normalizer.normalize(STATE_FEATURE, state.float())

    def _obs_tensors(
        self, batch: Mapping[str, Any], device: torch.device | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        device = self.device if device is None else device
        points = torch.as_tensor(batch[POINT_CLOUD_FEATURE]).to(device)
        state = torch.as_tensor(batch[STATE_FEATURE]).to(device)
        n = self.config.n_obs_steps
        if state.ndim == 2:
            state = state[:, None]
        if points.ndim == 3:
            # (B, N, 3): the current frame's cloud only (DemoDataset stores no cloud history).
            # Repeat it over the observation steps so the batch still trains; act() feeds the
            # real previous cloud, so a data loader that stacks the history is preferable.
            if n > 1 and not self._warned_single_cloud:
                warnings.warn(
                    f"{POINT_CLOUD_FEATURE} has no observation-step axis (B, N, 3); repeating the "
                    f"current cloud for all n_obs_steps={n} steps",
                    stacklevel=3,
                )
                self._warned_single_cloud = True
            points = points[:, None]  # (B, 1, N, 3), shared by the steps in _global_cond
        if points.ndim != 4 or state.ndim != 3:
            raise ValueError(
                f"expected {POINT_CLOUD_FEATURE} (B, T_obs, N, 3) and {STATE_FEATURE} (B, T_obs, D), "
                f"got {tuple(points.shape)} and {tuple(state.shape)}"
            )
        if (points.shape[1] < n and points.shape[1] != 1) or state.shape[1] < n:
            raise ValueError(
                f"need n_obs_steps={n} observation steps, got point_cloud T={points.shape[1]}, "
                f"state T={state.shape[1]}"
            )
        if state.shape[-1] != self.config.state_dim:
            raise ValueError(
                f"state has {state.shape[-1]} dims, config.state_dim is {self.config.state_dim}"
            )
        return points[:, -n:], state[:, -n:]

    def compute_loss(
        self, batch: Mapping[str, Any], module: nn.Module | None = None
    ) -> dict[str, torch.Tensor]:
        """Masked diffusion loss for one batch.

        batch: "observation.point_cloud" (B, T_obs, N, 3), "observation.state" (B, T_obs, D),
        "action" (B, >=horizon, A) raw, optional "action_is_pad" (B, >=horizon) bool.
        ``module``: :meth:`module` or the trainer's wrapper of it. Returns {"loss": scalar}.
        """
        cfg = self.config
        self.model.train()
        points, state = self._obs_tensors(batch)
        device = points.device
        action = torch.as_tensor(batch[ACTION_FEATURE]).to(device).float()
        if action.ndim != 3 or action.shape[1] < cfg.horizon or action.shape[-1] != cfg.action_dim:
            raise ValueError(
                f"action must be (B, >={cfg.horizon}, {cfg.action_dim}), got {tuple(action.shape)}"
            )
        action = action[:, : cfg.horizon]
        pad = batch.get("action_is_pad")
        if pad is None:
            valid = torch.ones(action.shape[:2], device=device)
        else:
            valid = (~torch.as_tensor(pad).to(device).bool())[:, : cfg.horizon].float()

        pts, norm_state = self._encoder_inputs(points, state, training=True)
        target_sample = self.normalizer.normalize(ACTION_FEATURE, action)
        noise = torch.randn_like(target_sample)
        timesteps = torch.randint(0, cfg.num_train_timesteps, (action.shape[0],), device=device)
        noisy = self.noise_scheduler.add_noise(target_sample, noise, timesteps)
        pred = (module if module is not None else self.model)(noisy, timesteps, pts, norm_state)
        if cfg.prediction_type == "sample":
            target = target_sample
        elif cfg.prediction_type == "epsilon":
            target = noise
        else:
            target = self.noise_scheduler.get_velocity(target_sample, noise, timesteps)
        mse = (pred - target) ** 2  # (B, H, A)
        denom = (valid.sum() * cfg.action_dim).clamp_min(1.0)
        loss = (mse * valid[..., None]).sum() / denom
        return {"loss": loss}

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def predict_action_chunk(
        self, batch: Mapping[str, Any], generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Raw observations (as in ``compute_loss``) -> raw action chunk (B, horizon, A).

        Runs DDIM with ``num_inference_steps`` on the inference (EMA) model; initial noise from
        ``generator`` (the agent's own one by default).
        """
        cfg = self.config
        model = self.inference_model
        model.eval()
        points, state = self._obs_tensors(batch, device=next(model.parameters()).device)
        global_cond = model.encode_obs(*self._encoder_inputs(points, state))
        gen = generator if generator is not None else self._generator
        b = global_cond.shape[0]
        traj = torch.randn((b, cfg.horizon, cfg.action_dim), generator=gen, device=gen.device)
        traj = traj.to(global_cond.device)
        scheduler = self.noise_scheduler
        scheduler.set_timesteps(cfg.num_inference_steps, device=global_cond.device)
        for t in scheduler.timesteps:
            out = model.denoise(traj, t, global_cond)
            traj = scheduler.step(out, t, traj, generator=gen).prev_sample
        return self.normalizer.unnormalize(ACTION_FEATURE, traj)

    def reset(self, seed: int | None = None) -> None:
        """Clear the observation history and the action queue; reseed the sampling noise."""
        self._obs_history.clear()
        self._action_queue.clear()
        if seed is not None:
            self._generator.manual_seed(int(seed))

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        """One action (7,) float32 in [-1, 1]; samples a new chunk every ``n_action_steps`` calls."""
        check_required_keys(self.name, self.requires, obs)
        cfg = self.config
        points = owned_array(obs["point_cloud"], np.float32)
        state = owned_array(obs["state"], np.float32).reshape(-1)
        if points.ndim != 2 or points.shape[-1] < 3 or points.shape[0] == 0:
            raise ValueError(f'obs["point_cloud"] must be (N, 3) with N > 0, got {points.shape}')
        if state.shape != (cfg.state_dim,):
            raise ValueError(f'obs["state"] must have shape ({cfg.state_dim},), got {state.shape}')
        step = (torch.from_numpy(points), torch.from_numpy(state))
        if not self._obs_history:
            self._obs_history.extend([step] * cfg.n_obs_steps)
        else:
            self._obs_history.append(step)
        if not self._action_queue:
            batch = {
                POINT_CLOUD_FEATURE: torch.stack([p for p, _ in self._obs_history])[None],
                STATE_FEATURE: torch.stack([s for _, s in self._obs_history])[None],
            }
            chunk = self.predict_action_chunk(batch)[0].cpu().numpy()  # (H, A)
            self._action_queue.extend(chunk[: cfg.n_action_steps])
            self.num_replans += 1
        action = self._action_queue.popleft()
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    # ------------------------------------------------------------------ checkpoints
    def state_tensors(self) -> dict[str, torch.Tensor]:
        """Flat tensor dict for safetensors: model weights, EMA weights and the EMA step count."""
        tensors = {
            MODEL_PREFIX + k: v.detach().cpu().contiguous()
            for k, v in self.model.state_dict().items()
        }
        if self.ema is not None:
            for k, v in self.ema.module.state_dict().items():
                tensors[EMA_PREFIX + k] = v.detach().cpu().contiguous()
            tensors[EMA_COUNT_KEY] = self.ema.n_averaged.detach().cpu().reshape(1).clone()
        return tensors

    def save(self, directory: str | Path) -> Path:
        """Write model.safetensors (model + EMA), stats.json and config.json
        (:func:`~fdvla_gym.agents.base.save_checkpoint`)."""
        stats = self.normalizer.to_dict() if self._has_stats else {"stats": None}
        return save_checkpoint(directory, self.name, self.config.to_dict(), self.state_tensors(),
                               stats, metadata={"agent": self.name})  # fmt: skip

    def load_weights(self, directory: str | Path) -> None:
        """Model and EMA weights from a checkpoint directory (resume; the EMA is part of it)."""
        path = Path(directory) / WEIGHTS_FILE
        self.load_state_tensors(load_safetensors_checked(path), source=str(path))

    def load_state_tensors(
        self, tensors: Mapping[str, torch.Tensor], source: str = "weights"
    ) -> None:
        model_sd = {
            k[len(MODEL_PREFIX) :]: v for k, v in tensors.items() if k.startswith(MODEL_PREFIX)
        }
        ema_sd = {k[len(EMA_PREFIX) :]: v for k, v in tensors.items() if k.startswith(EMA_PREFIX)}
        try:
            self.model.load_state_dict(model_sd, strict=True)
            if self.ema is not None:
                if not ema_sd:
                    raise CheckpointError(f"{source} lack the EMA weights ('{EMA_PREFIX}*' keys)")
                self.ema.module.load_state_dict(ema_sd, strict=True)
                if EMA_COUNT_KEY in tensors:
                    self.ema.n_averaged.fill_(int(tensors[EMA_COUNT_KEY].reshape(-1)[0]))
        except RuntimeError as err:
            raise CheckpointError(f"{source} do not match the DP3 config: {err}") from err


def load_dp3(directory: Path, payload: dict) -> DP3Agent:
    """Registry loader: rebuild the agent from ``config.json`` and fill in weights and stats."""
    directory = Path(directory)
    agent = DP3Agent(config_from_checkpoint(directory, payload, DP3Config.from_dict, "DP3"))
    tensors = load_safetensors_checked(directory / WEIGHTS_FILE)
    agent.load_state_tensors(tensors, source=str(directory / WEIGHTS_FILE))
    stats_path = require_file(directory, STATS_FILE)  # null stats are stored, never omitted
    try:
        stats = json.loads(stats_path.read_text()).get("stats")
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError) as err:
        raise CheckpointError(f"{stats_path} is not valid stats JSON: {err}") from err
    if stats is not None:
        try:
            agent.set_stats(stats)
        except ValueError as err:
            raise CheckpointError(f"{stats_path} holds invalid stats: {err}") from err
    return agent


def make_dp3(preset: str = "cpu", **overrides: Any) -> DP3Agent:
    """Registry factory: ``make("dp3", preset="smoke", num_points=128, ...)``."""
    return DP3Agent(DP3Config.from_preset(preset, **overrides))
