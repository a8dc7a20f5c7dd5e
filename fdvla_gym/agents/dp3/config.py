"""Configuration of the DP3-style point-cloud diffusion policy.

Defaults follow the DP3 paper's code (``diffusion_policy_3d``): a PointNet-like encoder
(3->64->128->256, LayerNorm+ReLU, max-pool, Linear 256->64 + LayerNorm), a state MLP
(D->64->64), two observation steps as the global condition of a FiLM-conditioned 1-D U-Net,
horizon 16 with 8 executed actions, and diffusers' ``DDIMScheduler`` (100 train steps,
``squaredcos_cap_v2``, ``clip_sample``, ``prediction_type="sample"``, 10 inference steps).

Presets (the one vocabulary of :mod:`fdvla_gym.agents.config`; ``"tiny"`` is the older name of
``"smoke"``), each the size the training preset of that name trains::

    smoke   U-Net 32/64/128, 256 points      unit tests, seconds on a CPU
    cpu     U-Net 128/256/384 (DP3 "small"), 512 points; measured (50 demos, 30 eval episodes,
            ~40 min per task on a core): PressButton 30%, InsertPlug 3%, CleanWhiteboard 40%
    paper   U-Net 512/1024/2048 (DP3 full), 1024 points

The optimiser preset is DP3's (AdamW lr 1e-4, betas (0.95, 0.999), weight decay 1e-6, gradient
clip ``grad_clip``); the schedule the trainer's cosine with warm-up. This module imports no
model module.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from fdvla_gym._fs import jsonable
from fdvla_gym.agents.config import (
    OptimizerPreset,
    SchedulerPreset,
    TrainPreset,
    canonical_preset,
    check_config_fields,
)
from fdvla_gym.spec import ACTION_DIM, STATE_DIM, STATE_NAMES

# Beta schedules diffusers' DDIMScheduler accepts.
_BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")
_PREDICTION_TYPES = ("sample", "epsilon", "v_prediction")


@dataclass
class DP3Config:
    """All hyper-parameters of :class:`~fdvla_gym.agents.dp3.policy.DP3Agent`.

    Temporal convention: a training sample holds ``n_obs_steps`` observations ending at the
    current frame ``t`` and the ``horizon`` (= ``chunk_size``) actions starting *at* ``t`` (what
    the shared data loader yields). At inference the first ``n_action_steps`` actions of the
    predicted chunk are executed. (DP3's own horizon starts ``n_obs_steps - 1`` frames before
    ``t`` and executes from index ``n_obs_steps - 1``; defining the target from ``t`` is the
    same policy with the already-past action dropped.)
    """

    preset: str = "cpu"

    # observation / action interface
    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8
    state_dim: int = STATE_DIM
    # the state layout trained on (names of obs["state"]); set from the dataset by train_agent
    state_names: tuple[str, ...] = STATE_NAMES
    action_dim: int = ACTION_DIM

    # point cloud
    num_points: int = 512
    fps_start_index: int = 0
    # Optional extra crop ((xmin, ymin, zmin), (xmax, ymax, zmax)) in the robot base frame,
    # applied in ``act`` and ``compute_loss``. None: the env / dataset already cropped.
    crop_bounds: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None

    # encoders
    pointnet_dims: tuple[int, ...] = (64, 128, 256)
    pointnet_out_dim: int = 64
    state_mlp_dims: tuple[int, ...] = (64, 64)

    # conditional U-Net
    down_dims: tuple[int, ...] = (128, 256, 384)
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 128

    # noise scheduler (diffusers DDIMScheduler arguments)
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample: bool = True
    prediction_type: str = "sample"

    # optimisation (read by the shared trainer)
    lr: float = 1e-4
    betas: tuple[float, float] = (0.95, 0.999)
    weight_decay: float = 1e-6
    grad_clip: float = 10.0
    # learning-rate schedule (the trainer's cosine decay with linear warm-up)
    warmup_steps: int = 1000
    decay_steps: int = 30000
    decay_lr: float = 2.5e-6

    # EMA of the weights (DP3's schedule: decay = 1 - (1 + step / inv_gamma) ** -power)
    use_ema: bool = True
    ema_power: float = 0.75
    ema_inv_gamma: float = 1.0
    ema_min_decay: float = 0.0
    ema_max_decay: float = 0.9999

    # ------------------------------------------------------------------ derived names
    @property
    def chunk_size(self) -> int:
        """Actions per training sample (= ``horizon``), the name the data loader uses."""
        return self.horizon

    @property
    def point_feature_dim(self) -> int:
        return self.pointnet_out_dim

    @property
    def obs_feature_dim(self) -> int:
        """Per-observation-step feature size (64 point + 64 state = 128 by default)."""
        return self.pointnet_out_dim + self.state_mlp_dims[-1]

    @property
    def global_cond_dim(self) -> int:
        return self.obs_feature_dim * self.n_obs_steps

    # ------------------------------------------------------------------ validation
    def __post_init__(self) -> None:
        self.state_names = tuple(self.state_names)
        if len(self.state_names) != self.state_dim:
            raise ValueError(
                f"state_names has {len(self.state_names)} entries but state_dim is {self.state_dim}"
            )
        # JSON round trips turn tuples into lists; normalise first.
        for name in ("pointnet_dims", "state_mlp_dims", "down_dims", "betas"):
            value = getattr(self, name)
            if isinstance(value, list):
                setattr(self, name, tuple(value))
        if self.crop_bounds is not None:
            try:
                lo, hi = self.crop_bounds
                lo, hi = tuple(float(v) for v in lo), tuple(float(v) for v in hi)
            except (TypeError, ValueError) as err:
                raise ValueError(
                    f"crop_bounds must be ((xmin, ymin, zmin), (xmax, ymax, zmax)) or None, "
                    f"got {self.crop_bounds!r}"
                ) from err
            if len(lo) != 3 or len(hi) != 3:
                raise ValueError(f"crop_bounds needs two 3-vectors, got {self.crop_bounds!r}")
            if any(a > b for a, b in zip(lo, hi, strict=True)):
                raise ValueError(
                    f"crop_bounds lower corner exceeds upper corner: {self.crop_bounds!r}"
                )
            self.crop_bounds = (lo, hi)
        self._validate()

    def _validate(self) -> None:
        for name in _POSITIVE_INTS:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        self.preset = canonical_preset(self.preset)
        if not isinstance(self.fps_start_index, int) or self.fps_start_index < 0:
            raise ValueError(
                f"fps_start_index must be a non-negative integer, got {self.fps_start_index!r}"
            )
        self._validate_network()
        self._validate_diffusion()
        self._validate_optimiser()

    def _validate_network(self) -> None:
        """Layer widths, kernel and the U-Net's down/up-sampling of the horizon."""
        if self.n_action_steps > self.horizon:
            raise ValueError(
                f"n_action_steps ({self.n_action_steps}) must not exceed horizon ({self.horizon})"
            )
        if self.kernel_size % 2 != 1:
            raise ValueError(
                f"kernel_size must be odd (same-length convolution), got {self.kernel_size}"
            )
        if self.diffusion_step_embed_dim % 2 != 0 or self.diffusion_step_embed_dim < 4:
            raise ValueError(
                f"diffusion_step_embed_dim must be even and >= 4, got {self.diffusion_step_embed_dim}"
            )
        for name in ("pointnet_dims", "state_mlp_dims", "down_dims"):
            dims = getattr(self, name)
            if (
                not isinstance(dims, tuple)
                or not dims
                or not all(isinstance(d, int) and not isinstance(d, bool) and d > 0 for d in dims)
            ):
                raise ValueError(
                    f"{name} must be a non-empty tuple of positive integers, got {dims!r}"
                )
        if any(d % self.n_groups for d in self.down_dims):
            raise ValueError(
                f"down_dims entries must be divisible by n_groups ({self.n_groups}), got {self.down_dims}"
            )
        factor = 2 ** (len(self.down_dims) - 1)
        if self.horizon % factor != 0:
            raise ValueError(
                f"horizon ({self.horizon}) must be divisible by 2**(len(down_dims)-1) = {factor} "
                "so the U-Net's down/up-sampling returns the same length"
            )

    def _validate_diffusion(self) -> None:
        if self.num_inference_steps > self.num_train_timesteps:
            raise ValueError(
                f"num_inference_steps ({self.num_inference_steps}) must not exceed "
                f"num_train_timesteps ({self.num_train_timesteps})"
            )
        if self.beta_schedule not in _BETA_SCHEDULES:
            raise ValueError(
                f"beta_schedule must be one of {_BETA_SCHEDULES}, got {self.beta_schedule!r}"
            )
        if self.prediction_type not in _PREDICTION_TYPES:
            raise ValueError(
                f"prediction_type must be one of {_PREDICTION_TYPES}, got {self.prediction_type!r}"
            )

    def _validate_optimiser(self) -> None:
        """AdamW, gradient clip, schedule and EMA settings."""
        if not (isinstance(self.lr, int | float) and math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be a positive finite number, got {self.lr!r}")
        if len(self.betas) != 2 or not all(0.0 <= b < 1.0 for b in self.betas):
            raise ValueError(f"betas must be two numbers in [0, 1), got {self.betas!r}")
        if not self.weight_decay >= 0:
            raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay!r}")
        if not self.grad_clip > 0:
            raise ValueError(f"grad_clip must be > 0, got {self.grad_clip!r}")
        if self.warmup_steps < 0 or self.decay_steps <= 0 or not self.decay_lr > 0:
            raise ValueError("warmup_steps must be >= 0, decay_steps > 0 and decay_lr > 0")
        if not 0.0 <= self.ema_min_decay <= self.ema_max_decay <= 1.0:
            raise ValueError(
                "need 0 <= ema_min_decay <= ema_max_decay <= 1, got "
                f"ema_min_decay={self.ema_min_decay!r}, ema_max_decay={self.ema_max_decay!r}"
            )
        if not self.ema_power > 0:
            raise ValueError(f"ema_power must be > 0, got {self.ema_power!r}")
        if not self.ema_inv_gamma > 0:
            raise ValueError(f"ema_inv_gamma must be > 0, got {self.ema_inv_gamma!r}")

    # ------------------------------------------------------------------ training contract
    def optimizer_preset(self) -> OptimizerPreset:
        """DP3's AdamW settings with its own gradient clip (``grad_clip``)."""
        return OptimizerPreset(self.lr, self.betas, self.weight_decay, self.grad_clip)

    def scheduler_preset(self) -> SchedulerPreset:
        return SchedulerPreset(self.warmup_steps, self.decay_steps, self.decay_lr)

    @staticmethod
    def for_train_preset(preset: TrainPreset) -> dict[str, Any]:
        """Config overrides of DP3 trained at ``preset``: its size of the same name (DP3 keeps
        its own horizon, 16, and observation steps whatever the preset's chunk)."""
        return {"preset": preset.name}

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_preset(cls, preset: str = "cpu", **overrides: Any) -> DP3Config:
        """The ``preset``'s values with ``overrides`` on top; unknown names raise ValueError."""
        preset = canonical_preset(preset)
        check_config_fields(cls, overrides, "DP3")
        values = {**PRESETS[preset], **overrides, "preset": preset}
        return cls(**values)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> DP3Config:
        check_config_fields(cls, values, "DP3")
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists)."""
        return jsonable(dataclasses.asdict(self))


_POSITIVE_INTS = (
    "n_obs_steps horizon n_action_steps state_dim action_dim num_points pointnet_out_dim "
    "kernel_size n_groups diffusion_step_embed_dim num_train_timesteps num_inference_steps"
).split()

PRESETS: dict[str, dict[str, Any]] = {
    "smoke": {"num_points": 256, "down_dims": (32, 64, 128), "diffusion_step_embed_dim": 32},
    "cpu": {"num_points": 512, "down_dims": (128, 256, 384), "diffusion_step_embed_dim": 128},
    "paper": {"num_points": 1024, "down_dims": (512, 1024, 2048), "diffusion_step_embed_dim": 128},
}
