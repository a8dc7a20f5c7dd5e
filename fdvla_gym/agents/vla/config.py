"""Configuration of the VLA agent family (SmolVLA / pi0-style backbones, force modes, FD-VLA).

One dataclass, :class:`VLAConfig`, describes every agent of the family. ``preset`` (the one
vocabulary of :mod:`fdvla_gym.agents.config`; ``"tiny"`` is the older name of ``"smoke"``) fills
the architecture fields that are left ``None``:

``"smoke"`` the same architecture, small and random (hidden 64, 2 kept layers, a SigLIP tower on
            32x32 images): builds offline in well under a second, used by the tests. Its FDM is
            6 wide (``fdm_dim``) with 6-wide force MLPs (``force_hidden``: one unit per wrench
            axis), so that fdvla adds 3.5 % to SmolVLA's parameters, 2.0 % of them used when
            acting (paper scale: 1.97 % / 1.83 %), not 76 %.
``"cpu"``   the sizes of the training preset "cpu": SmolVLA family = smoke; pi0 family 6.8x
            SmolVLA's parameters (paper: 8.0x) with a VLM 192 wide, trainable on one core. The
            training preset "cpu" widens the FDM to the VLM's width (``_DISTILLING_OVERRIDES``).
``"paper"`` paper scale. SmolVLA family: SmolVLM2-500M (text hidden 960, first 16 of 32 layers
            kept, SigLIP at 512x512, 64 tokens per image after the connector's pixel shuffle by 4),
            expert width 0.75 x 960 = 720, 16 layers. pi0 family: PaliGemma-3B (Gemma-2B, 18
            layers, SigLIP-so400m at 224x224, 256 tokens per image) with a Gemma-300M-like expert.

Every resolved field is stored in the checkpoint's ``config.json``, so a saved agent is rebuilt
with exactly the same architecture whatever the preset tables become. What a training preset
changes besides the size (chunk, image size, replanning, learning rate) is
:meth:`VLAConfig.for_train_preset`. This module imports no model module.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from fdvla_gym.agents.config import (
    PRESET_NAMES,
    OptimizerPreset,
    SchedulerPreset,
    TrainPreset,
    canonical_preset,
    check_config_fields,
)
from fdvla_gym.spec import (
    ACTION_DIM,
    CAMERA_NAMES,
    DEFAULT_FORCE_WINDOW,
    STATE_DIM,
    STATE_NAMES,
    start_view,
)

FAMILIES = ("smolvla", "pi0")
FORCE_MODES = ("none", "raw", "distilled", "force_query")
VISION_STEMS = ("patch", "conv")
# the modes whose FDM predicts the force token from vision and state (trained to match the force)
DISTILLING_FORCE_MODES = ("distilled", "force_query")
# the modes whose act() reads obs["force"]
FORCE_INPUT_MODES = ("raw", "force_query")


def vla_requires(force_mode: str) -> frozenset[str]:
    """Observation keys a VLA agent of ``force_mode`` reads when acting."""
    force = {"force"} if force_mode in FORCE_INPUT_MODES else set()
    return frozenset({"images", "state", "instruction", *force})


PRESETS = PRESET_NAMES
NORM_MODES = ("mean_std", "min_max", "identity")

# Architecture tables. Keys are VLAConfig field names.
_ARCH: dict[tuple[str, str], dict[str, Any]] = {
    ("smolvla", "smoke"): dict(
        vlm_hidden=64,
        vlm_total_layers=4,
        vlm_layers=2,
        vlm_heads=4,
        vlm_kv_heads=2,
        vlm_head_dim=16,
        vlm_intermediate=128,
        vocab_size=384,
        rope_theta=100000.0,
        vision_hidden=32,
        vision_layers=2,
        vision_heads=2,
        vision_intermediate=64,
        patch_size=8,
        image_size=32,
        scale_factor=2,
        expert_width=48,
        expert_intermediate=96,
        expert_layers=2,
        chunk_size=10,
        max_language_tokens=24,
        fdm_heads=2,
        fdm_dim=6,
        force_hidden=6,
    ),
    ("smolvla", "paper"): dict(
        vlm_hidden=960,
        vlm_total_layers=32,
        vlm_layers=16,
        vlm_heads=15,
        vlm_kv_heads=5,
        vlm_head_dim=64,
        vlm_intermediate=2560,
        vocab_size=49280,
        rope_theta=100000.0,
        vision_hidden=768,
        vision_layers=12,
        vision_heads=12,
        vision_intermediate=3072,
        patch_size=16,
        image_size=512,
        scale_factor=4,
        expert_width=720,
        expert_intermediate=2048,
        expert_layers=16,
        chunk_size=50,
        max_language_tokens=48,
        fdm_heads=8,
        force_hidden=256,
    ),
    ("pi0", "smoke"): dict(
        vlm_hidden=64,
        vlm_total_layers=2,
        vlm_layers=2,
        vlm_heads=4,
        vlm_kv_heads=1,
        vlm_head_dim=16,
        vlm_intermediate=128,
        vocab_size=384,
        rope_theta=10000.0,
        vision_hidden=32,
        vision_layers=2,
        vision_heads=2,
        vision_intermediate=64,
        patch_size=8,
        image_size=32,
        scale_factor=1,
        expert_width=48,
        expert_intermediate=96,
        expert_layers=2,
        chunk_size=10,
        max_language_tokens=24,
        fdm_heads=2,
        fdm_dim=6,
        force_hidden=6,
    ),
    ("pi0", "paper"): dict(
        vlm_hidden=2048,
        vlm_total_layers=18,
        vlm_layers=18,
        vlm_heads=8,
        vlm_kv_heads=1,
        vlm_head_dim=256,
        vlm_intermediate=16384,
        vocab_size=257152,
        rope_theta=10000.0,
        vision_hidden=1152,
        vision_layers=27,
        vision_heads=16,
        vision_intermediate=4304,
        patch_size=14,
        image_size=224,
        scale_factor=1,
        expert_width=1024,
        expert_intermediate=4096,
        expert_layers=18,
        chunk_size=50,
        max_language_tokens=48,
        fdm_heads=8,
        force_hidden=256,
    ),
}

# "cpu": the training preset "cpu"'s sizes. SmolVLA family: the smoke model. pi0 family: close to
# the paper's size ratio (PaliGemma-3B + expert: 8.0x SmolVLA's 0.40 B in these tables) within
# a CPU budget (6000 steps well under 30 min on one core): a 3x wider VLM (192, Gemma's MQA:
# 1 KV head, MLP 4x), the smoke SigLIP and expert; at the "cpu" training preset 1.23 M
# parameters, 6.8x SmolVLA's 0.18 M, for ~2.2x SmolVLA's training time per step.
_ARCH[("smolvla", "cpu")] = dict(_ARCH[("smolvla", "smoke")])
_ARCH[("pi0", "cpu")] = {
    **_ARCH[("pi0", "smoke")],
    **dict(vlm_hidden=192, vlm_heads=12, vlm_intermediate=768),
}

# Optimiser defaults (LeRobot's SmolVLA and PI0).
_OPTIM: dict[str, dict[str, Any]] = {
    "smolvla": dict(
        lr=1e-4, betas=(0.9, 0.95), weight_decay=1e-10, grad_clip_norm=10.0,
        warmup_steps=1000, decay_steps=30000, decay_lr=2.5e-6,
    ),
    "pi0": dict(
        lr=2.5e-5, betas=(0.9, 0.95), weight_decay=0.01, grad_clip_norm=1.0,
        warmup_steps=1000, decay_steps=30000, decay_lr=2.5e-6,
    ),
}  # fmt: skip

SAMPLE_NOISE = ("fresh", "episode")

# What a training preset sets besides the size, chunk and image size (those come from the
# TrainPreset). cpu: measured on PressButton, 50 demos (fdvla, 30 eval episodes): frozen random
# VLM, lr 1e-4, 3000 steps 3.3%; trained VLM 23.3%; + lr 3e-4, 6000 steps 36.7%; + 64 image
# tokens per camera (scale_factor 1) 63.3%. The lever table (docs/results/levers, 100 eval
# episodes, smolvla unless named): replanning every step (n_action_steps 1) lifted InsertPlug,
# with the exact teacher's DART demos at 12000 steps, from 16 / 27 % to 57 / 66 % on the same
# weights, and 5 Euler steps of the flow (num_steps 5, acting only, ~30 % less evaluation time)
# 71 %; on PressButton the same recipe is 31 %. DrQ's 4-px random shift, which lifted PressButton
# to 51 % at 12000 steps (55 / 63 % at 18000), takes InsertPlug to 3-5 % on every camera; on
# the main camera only it keeps InsertPlug at 46 % and PressButton is 8 / 56 % on two seeds when
# replanning every step: no shift setting serves both better than none (31 %). Chunks of 2
# actions (chunk_size 2, instead of the TrainPreset's 16) with that recipe: smolvla_force
# PressButton 14 -> 38 / 41 % (two seeds), InsertPlug 98 %, CleanWhiteboard 6 -> 14 %; fdvla
# PressButton 3 -> 21 %; smolvla (sensor-free, no force) loses: PressButton 31 / 43 -> 6 %,
# InsertPlug 71 -> 59 %; chunks of 8 are no middle way (smolvla 22 %, smolvla_force 17 % on
# PressButton). The preset takes the chunk with the best mean over the cells measured (2); DP3
# keeps its own horizon of 16.

_TRAIN_PRESET_OVERRIDES: dict[str, dict[str, Any]] = {
    "smoke": {},
    "cpu": {"scale_factor": 1, "n_action_steps": 1, "num_steps": 5, "lr": 3e-4, "chunk_size": 2},
    "paper": {"n_action_steps": 5},
}
# The force-distilling agents (fdvla, fdvla_force_token) at the cpu preset: an FDM as wide as
# the VLM (the paper's architecture: attention and FFN D wide) instead of the smoke size's 6.
# Measured on PressButton (chunks of 2, training seed 0, 100 evaluation seeds): the 6-wide FDM's
# predicted token reads fz with a held-out R^2 of 0.68, the 64-wide one 0.94, level with what
# the state with ur5e torques carries (0.937, benchmarks/force_information.py); success 21 vs
# 17 %. At this tiny VLM a D-wide FDM is 20 % of SmolVLA's parameters (paper scale: 2 %), the
# share that a width rule costs when the VLM is 64 wide: 16 wide would already be 6 %.
_DISTILLING_OVERRIDES: dict[str, dict[str, Any]] = {
    "cpu": {"fdm_dim": _ARCH[("smolvla", "cpu")]["vlm_hidden"]},
}

# fields that change how a trained agent acts, not what it learns (AgentInfo.acting_keys): a
# checkpoint is evaluated with other values of them without training again
ACTING_FIELDS = (
    "n_action_steps",
    "temporal_ensemble_coeff",
    "sample_noise_scale",
    "num_steps",
    "sample_noise",
)

_POSITIVE_FIELDS = (
    "state_dim action_dim force_window force_dim vlm_hidden vlm_total_layers vlm_layers "
    "vlm_heads vlm_kv_heads vlm_head_dim vlm_intermediate vocab_size vision_hidden "
    "vision_layers vision_heads vision_intermediate patch_size image_size scale_factor "
    "expert_width expert_intermediate expert_layers fdm_heads fdm_dim fdm_ffn_mult force_hidden "
    "max_language_tokens chunk_size n_action_steps num_steps"
).split()


def arch_from_pretrained(path: str, family: str) -> dict[str, Any]:
    """Read a local SmolVLM / PaliGemma ``config.json`` into VLAConfig architecture fields."""
    from transformers import AutoConfig

    hc = AutoConfig.from_pretrained(path, local_files_only=True)
    t, v = hc.text_config, hc.vision_config
    rope = getattr(t, "rope_parameters", None) or {}
    return dict(
        vlm_hidden=t.hidden_size,
        vlm_total_layers=t.num_hidden_layers,
        vlm_heads=t.num_attention_heads,
        vlm_kv_heads=t.num_key_value_heads,
        vlm_head_dim=getattr(t, "head_dim", None) or t.hidden_size // t.num_attention_heads,
        vlm_intermediate=t.intermediate_size,
        vocab_size=t.vocab_size,
        rope_theta=float(rope.get("rope_theta", getattr(t, "rope_theta", 10000.0))),
        vision_hidden=v.hidden_size,
        vision_layers=v.num_hidden_layers,
        vision_heads=v.num_attention_heads,
        vision_intermediate=v.intermediate_size,
        patch_size=v.patch_size,
        image_size=v.image_size,
        scale_factor=getattr(hc, "scale_factor", 1) if family == "smolvla" else 1,
    )


# Registered agent name -> (family, force_mode).
AGENT_VARIANTS: dict[str, tuple[str, str]] = {
    "smolvla": ("smolvla", "none"),
    "smolvla_force": ("smolvla", "raw"),
    "fdvla": ("smolvla", "distilled"),
    "fdvla_force_token": ("smolvla", "force_query"),
    "pi0": ("pi0", "none"),
    "pi0_force": ("pi0", "raw"),
}


@dataclass
class VLAConfig:
    """Every knob of a VLA agent; ``None`` fields are filled from the ``preset`` tables."""

    agent: str = "fdvla"
    family: str = "smolvla"
    force_mode: str = "distilled"
    preset: str = "smoke"
    pretrained_path: str | None = None
    tokenizer_path: str | None = None
    cameras: tuple[str, ...] = CAMERA_NAMES
    state_dim: int = STATE_DIM
    # the state layout trained on (names of obs["state"]); set from the dataset by train_agent
    state_names: tuple[str, ...] = STATE_NAMES
    action_dim: int = ACTION_DIM
    force_window: int = DEFAULT_FORCE_WINDOW
    force_dim: int = 6
    # architecture (None -> preset)
    vlm_hidden: int | None = None
    vlm_total_layers: int | None = None
    vlm_layers: int | None = None  # kept text layers
    vlm_heads: int | None = None
    vlm_kv_heads: int | None = None
    vlm_head_dim: int | None = None
    vlm_intermediate: int | None = None
    vocab_size: int | None = None
    rope_theta: float | None = None
    vision_hidden: int | None = None
    vision_layers: int | None = None
    vision_heads: int | None = None
    vision_intermediate: int | None = None
    patch_size: int | None = None
    # how image patches become tokens: "patch" SigLIP's linear patch embedding (a patch_size
    # stride conv), "conv" a convolutional stem of log2(patch_size) 3x3 stride-2 convolutions with
    # GELU then a 1x1 projection, the same (B, vision_hidden, H/p, W/p) grid ("Early convolutions
    # help transformers see better", Xiao et al. 2021). A pretrained VLM keeps "patch"
    vision_stem: str = "patch"
    # spatial-softmax keypoints per image (fdvla_gym.agents.vla.keypoints): a small conv net's
    # K maps, each's expected (x, y), as one more token per image beside the tower's (where a
    # thing is, as coordinates; robomimic / Diffusion Policy's encoders). 0: off
    keypoints: int = 0
    # training-only augmentation (off in act): each image is replicate-padded by this many pixels
    # and cropped back at a random offset (DrQ's random shift; Diffusion Policy / robomimic use
    # ~90 % random crops). 0: off
    random_shift_px: int = 0
    # the cameras the shift applies to (None: every camera). A shift of the wrist camera moves
    # the part against the gripper, which stays put in that view: label noise for a millimetre fit
    random_shift_cameras: tuple[str, ...] | None = None
    # the cameras whose first image of the episode the policy sees beside the current ones (as
    # one more image, ``<cam>@start``): the scene before the arm occludes it, e.g.
    # CleanWhiteboard's marks behind the arm once it wipes. () : the current images only
    start_frame_cameras: tuple[str, ...] = ()
    # training only: an epoch reads each keyframe of the demos (the frames where the expert's
    # action jumps, e.g. PressButton's lift once the latch gives: 2 of ~75 frames) this many
    # times (fdvla_gym.train.data_order.keyframes; Wen et al. 2021). 1: every frame once
    keyframe_repeat: int = 1
    image_size: int | None = None
    scale_factor: int | None = None
    expert_width: int | None = None
    expert_intermediate: int | None = None
    expert_layers: int | None = None
    self_attn_every_n_layers: int = 2  # SmolVLA: every 2nd expert layer is self-attention
    fdm_heads: int | None = None
    # FDM attention / FFN width (None: vlm_hidden, the paper's module); tiny: 6, so that the FDM
    # adds about the paper's share (~2 %) to SmolVLA's parameters. A config dict without it (a checkpoint
    # written before it existed) means vlm_hidden
    fdm_dim: int | None = None
    fdm_ffn_mult: int = 2
    # hidden width of the force-window MLPs (raw force token, FDM target encoder and decoder)
    force_hidden: int | None = None
    max_language_tokens: int | None = None
    # policy
    chunk_size: int | None = None
    # replanning (see fdvla_gym.agents.vla.replan): execute the first n_action_steps actions of
    # each chunk, then query again. None: the whole chunk (the behaviour of every checkpoint
    # written before the training presets set it), or 1 with temporal ensembling
    n_action_steps: int | None = None
    # ACT temporal ensembling: query every step, average all chunks predicting the step with
    # weights exp(-m * i), i = 0 the oldest (ACT: m = 0.01). None: off. Needs n_action_steps 1
    temporal_ensemble_coeff: float | None = None
    num_steps: int = 10
    # acting only: the flow's initial noise is sample_noise_scale * N(0, I). 1.0 samples the
    # learned action distribution (training's noise); 0.0 integrates from its centre, the same
    # chunk for the same observation (a lower-variance action; every step of an action is a
    # delta of the arm's target, so sampling noise in contact adds up as a random walk)
    sample_noise_scale: float = 1.0
    # acting only: "fresh" draws the flow's initial noise for every chunk; "episode" draws it
    # once after reset and reuses it, so replanning keeps one latent (one mode of the action
    # distribution) instead of re-choosing it at every query
    sample_noise: str = "fresh"
    # flow loss over the chunk's padded steps (past the episode end, where the dataset repeats
    # the episode's last action): True trains on them, as LeRobot's SmolVLA (it reads
    # "actions_id_pad", a key no dataset has) and diffusion_policy do, so a demo's last action
    # (letting go of the latched button) is learned from every chunk that reaches the end;
    # False masks them out (every checkpoint written before this field: PressButton-v1 0/100
    # against 23/100 with True, benchmarks/smolvla_bisect.py)
    loss_on_padding: bool = True
    # attention among the chunk's action tokens: True causal, as LeRobot's SmolVLA (its suffix
    # attention mask starts a new block at every action token); False bidirectional, as pi0.
    # None: the family's (smolvla True, pi0 False); a config.json without the field (every
    # earlier checkpoint) was bidirectional
    causal_actions: bool | None = None
    # None: freeze a pretrained (or paper-scale) VLM as the paper does; a randomly initialised
    # tiny VLM has nothing to preserve and must learn, so it trains
    freeze_vlm: bool | None = None
    state_norm: str = "mean_std"
    action_norm: str = "mean_std"
    force_norm: str = "mean_std"
    lambda_dist: float = 1.0
    lambda_recon: float = 1.0
    min_period: float = 4e-3
    max_period: float = 4.0
    # optimiser (None -> family defaults)
    lr: float | None = None
    betas: tuple[float, float] | None = None
    weight_decay: float | None = None
    grad_clip_norm: float | None = None
    warmup_steps: int | None = None
    decay_steps: int | None = None
    decay_lr: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.state_names = tuple(self.state_names)
        self.cameras = tuple(self.cameras)
        if self.random_shift_cameras is not None:
            self.random_shift_cameras = tuple(self.random_shift_cameras)
        self.start_frame_cameras = tuple(self.start_frame_cameras)
        self._check_choices()
        if self.freeze_vlm is None:
            self.freeze_vlm = bool(self.pretrained_path) or self.preset == "paper"
        if self.keypoints and self.freeze_vlm:
            raise ValueError(
                "keypoints are trained with the vision tower: they need freeze_vlm off"
            )
        if self.pretrained_path and self.vlm_hidden is None:
            self._resolve_pretrained_arch()
        for table in (_ARCH[(self.family, self.preset)], _OPTIM[self.family]):
            for name, value in table.items():
                if getattr(self, name) is None:
                    setattr(self, name, value)
        self.betas = tuple(float(b) for b in self.betas)  # type: ignore[assignment]
        if self.causal_actions is None:
            self.causal_actions = self.family == "smolvla"
        if self.fdm_dim is None:
            self.fdm_dim = self.vlm_hidden  # the paper's FDM: attention and FFN D wide
        self._resolve_replanning()
        self._check_sizes()
        self._check_training()

    def _check_choices(self) -> None:
        """Family, force mode, preset (canonicalised), cameras and state names."""
        if len(self.state_names) != self.state_dim:
            raise ValueError(
                f"state_names has {len(self.state_names)} entries but state_dim is {self.state_dim}"
            )
        if self.family not in FAMILIES:
            raise ValueError(f"family must be one of {FAMILIES}, got {self.family!r}")
        if self.force_mode not in FORCE_MODES:
            raise ValueError(f"force_mode must be one of {FORCE_MODES}, got {self.force_mode!r}")
        self.preset = canonical_preset(self.preset)  # "tiny": the older name of "smoke"
        if self.family == "pi0" and self.force_mode in DISTILLING_FORCE_MODES:
            raise ValueError(
                f"force_mode {self.force_mode!r} is only implemented for family 'smolvla' "
                "(the FD-VLA model); the pi0 family supports 'none' and 'raw'"
            )
        if not self.cameras:
            raise ValueError("cameras must name at least one camera")
        if self.vision_stem not in VISION_STEMS:
            raise ValueError(f"vision_stem must be one of {VISION_STEMS}, got {self.vision_stem!r}")
        if self.vision_stem != "patch" and self.pretrained_path:
            raise ValueError("a pretrained VLM keeps its patch embedding (vision_stem 'patch')")
        if not isinstance(self.keypoints, int) or self.keypoints < 0:
            raise ValueError(f"keypoints must be an integer >= 0, got {self.keypoints!r}")
        if not isinstance(self.random_shift_px, int) or self.random_shift_px < 0:
            raise ValueError(
                f"random_shift_px must be an integer >= 0, got {self.random_shift_px!r}"
            )
        if not isinstance(self.keyframe_repeat, int) or self.keyframe_repeat < 1:
            raise ValueError(
                f"keyframe_repeat must be an integer >= 1, got {self.keyframe_repeat!r}"
            )
        for name in ("random_shift_cameras", "start_frame_cameras"):
            unknown = sorted(set(getattr(self, name) or ()) - set(self.cameras))
            if unknown:
                raise ValueError(
                    f"{name} names {unknown}, not among the cameras {list(self.cameras)}"
                )

    def _resolve_pretrained_arch(self) -> None:
        """Fill the architecture from the pretrained checkpoint's ``config.json``."""
        for name, value in arch_from_pretrained(self.pretrained_path, self.family).items():
            if getattr(self, name) is None:
                setattr(self, name, value)
        if self.vlm_layers is None and self.family == "smolvla":
            self.vlm_layers = min(16, self.vlm_total_layers)
        if self.vlm_layers is None:
            self.vlm_layers = self.vlm_total_layers
        if self.expert_layers is None:
            self.expert_layers = self.vlm_layers
        if self.expert_width is None:
            width = int(0.75 * self.vlm_hidden) if self.family == "smolvla" else 1024
            self.expert_width = width
        if self.expert_intermediate is None:
            self.expert_intermediate = max(64, int(8 * self.expert_width / 3) // 64 * 64)

    def _check_sizes(self) -> None:
        """Every size positive and the architecture consistent (ValueError naming the field)."""
        for name in _POSITIVE_FIELDS:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        pairs = (
            (self.vlm_layers > self.vlm_total_layers,
             f"vlm_layers ({self.vlm_layers}) cannot exceed vlm_total_layers ({self.vlm_total_layers})"),
            (self.expert_layers != self.vlm_layers,
             f"expert_layers ({self.expert_layers}) must equal vlm_layers ({self.vlm_layers}): "
             "expert layer i reads the keys/values of VLM layer i"),
            (self.vlm_heads % self.vlm_kv_heads,
             f"vlm_heads ({self.vlm_heads}) must be a multiple of vlm_kv_heads ({self.vlm_kv_heads})"),
            (self.image_size % (self.patch_size * self.scale_factor),
             f"image_size ({self.image_size}) must be a multiple of patch_size*scale_factor "
             f"({self.patch_size}*{self.scale_factor})"),
            (self.fdm_dim % self.fdm_heads,
             f"fdm_heads ({self.fdm_heads}) must divide fdm_dim ({self.fdm_dim})"),
            (self.vision_hidden % self.vision_heads,
             f"vision_heads ({self.vision_heads}) must divide vision_hidden ({self.vision_hidden})"),
            (self.n_action_steps > self.chunk_size,
             f"n_action_steps ({self.n_action_steps}) cannot exceed chunk_size ({self.chunk_size})"),
            (self.vision_stem == "conv" and self.patch_size & (self.patch_size - 1),
             f"vision_stem 'conv' needs a power-of-two patch_size, got {self.patch_size}"),
            (self.self_attn_every_n_layers < 0,
             "self_attn_every_n_layers must be >= 0 (0: every layer cross-attention)"),
        )  # fmt: skip
        for failed, message in pairs:
            if failed:
                raise ValueError(message)

    def _check_training(self) -> None:
        """Normalisation modes, loss weights and the optimiser settings."""
        for name in ("state_norm", "action_norm", "force_norm"):
            if getattr(self, name) not in NORM_MODES:
                raise ValueError(f"{name} must be one of {NORM_MODES}, got {getattr(self, name)!r}")
        for name in ("lambda_dist", "lambda_recon", "weight_decay"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("lr", "grad_clip_norm", "decay_lr"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"betas must be two numbers in [0, 1), got {self.betas!r}")
        if self.warmup_steps < 0 or self.decay_steps <= 0:
            raise ValueError("warmup_steps must be >= 0 and decay_steps > 0")
        scale = self.sample_noise_scale
        if (
            isinstance(scale, bool)
            or not isinstance(scale, (int, float))
            or not 0 <= scale < math.inf
        ):
            raise ValueError(f"sample_noise_scale must be a finite number >= 0, got {scale!r}")
        if self.sample_noise not in SAMPLE_NOISE:
            raise ValueError(
                f"sample_noise must be one of {SAMPLE_NOISE}, got {self.sample_noise!r}"
            )

    # --------------------------------------------------------------- training contract
    def optimizer_preset(self) -> OptimizerPreset:
        """AdamW settings (family defaults: LeRobot's SmolVLA / PI0, unless overridden)."""
        return OptimizerPreset(self.lr, self.betas, self.weight_decay, self.grad_clip_norm)

    def scheduler_preset(self) -> SchedulerPreset:
        return SchedulerPreset(self.warmup_steps, self.decay_steps, self.decay_lr)

    @staticmethod
    def for_train_preset(preset: TrainPreset, distills_force: bool = False) -> dict[str, Any]:
        """Config overrides of a VLA agent trained at ``preset``: its size (the same name),
        the preset's chunk and image size, and the family's settings of that preset
        (``distills_force``: an agent with an FDM, which gets its FDM width at that preset)."""
        kw: dict[str, Any] = {"preset": preset.name, "chunk_size": preset.chunk_size}
        if preset.image_size is not None:
            kw["image_size"] = preset.image_size
        kw.update(_TRAIN_PRESET_OVERRIDES[preset.name])
        if distills_force:
            kw.update(_DISTILLING_OVERRIDES.get(preset.name, {}))
        return kw

    def _resolve_replanning(self) -> None:
        """Fill ``n_action_steps`` (whole chunk, or 1 when ensembling) and check the pair."""
        coeff = self.temporal_ensemble_coeff
        if coeff is None:
            if self.n_action_steps is None:
                self.n_action_steps = self.chunk_size
            return
        if (
            isinstance(coeff, bool)
            or not isinstance(coeff, (int, float))
            or not math.isfinite(coeff)
        ):
            raise ValueError(
                f"temporal_ensemble_coeff must be a finite number or None, got {coeff!r}"
            )
        self.temporal_ensemble_coeff = float(coeff)
        if self.n_action_steps is None:
            self.n_action_steps = 1
        if self.n_action_steps != 1:
            raise ValueError(
                f"temporal ensembling queries the policy every step: n_action_steps must be 1, "
                f"got {self.n_action_steps!r} (pass n_action_steps=1 with temporal_ensemble_coeff)"
            )

    @property
    def queries_every(self) -> int:
        """Control steps between two policy queries (1 with temporal ensembling)."""
        return 1 if self.temporal_ensemble_coeff is not None else int(self.n_action_steps)

    # --------------------------------------------------------------- derived
    @property
    def uses_force_input(self) -> bool:
        """True when ``act`` reads ``obs["force"]`` (raw and force_query modes)."""
        return self.force_mode in FORCE_INPUT_MODES

    @property
    def has_force_token(self) -> bool:
        return self.force_mode != "none"

    @property
    def tokens_per_image(self) -> int:
        grid = (self.image_size // self.patch_size) ** 2 // self.scale_factor**2
        return grid + (1 if self.keypoints else 0)

    @property
    def image_views(self) -> tuple[str, ...]:
        """The images the model sees, in token order: ``cameras``, then ``<cam>@start`` for
        each of ``start_frame_cameras`` (the batch key ``observation.images.<view>``)."""
        return self.cameras + tuple(start_view(c) for c in self.start_frame_cameras)

    @property
    def n_image_tokens(self) -> int:
        return self.tokens_per_image * len(self.image_views)

    @property
    def embed_scale(self) -> float:
        return math.sqrt(self.vlm_hidden)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["cameras"] = list(self.cameras)
        if self.random_shift_cameras is not None:
            d["random_shift_cameras"] = list(self.random_shift_cameras)
        d["start_frame_cameras"] = list(self.start_frame_cameras)
        d["betas"] = list(self.betas)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> VLAConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown VLAConfig field(s) {unknown}")
        d = dict(d)
        d.setdefault("loss_on_padding", False)  # written before it: trained masked
        d.setdefault("causal_actions", False)  # written before it: bidirectional
        if "fdm_dim" not in d:  # written before fdm_dim: FDM vlm_hidden wide, force MLPs 256
            if d.get("vlm_hidden") is not None:
                d["fdm_dim"] = d["vlm_hidden"]
            d.setdefault("force_hidden", 256)
        return cls(**d)


def make_config(agent: str, **overrides: Any) -> VLAConfig:
    """Config of a registered agent name (``"fdvla"``, ``"smolvla"``, ...) with overrides."""
    if agent not in AGENT_VARIANTS:
        raise ValueError(f"unknown VLA agent {agent!r}; known: {sorted(AGENT_VARIANTS)}")
    family, force_mode = AGENT_VARIANTS[agent]
    for key in ("family", "force_mode", "agent"):
        if (
            key in overrides
            and overrides[key] != {"family": family, "force_mode": force_mode, "agent": agent}[key]
        ):
            raise ValueError(f"{key} is fixed by the agent name {agent!r}; got {overrides[key]!r}")
        overrides.pop(key, None)
    check_config_fields(VLAConfig, overrides, "VLA")
    return VLAConfig(agent=agent, family=family, force_mode=force_mode, **overrides)
