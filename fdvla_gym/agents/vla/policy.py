"""The VLA network (:class:`VLAModel`) and the agent wrapper (:class:`VLAAgent`).

Prefix (VLM input) = [f_V (image tokens), f_L (language tokens), f_S (state token, SmolVLA
family), force token (raw / distilled / force-query modes)]; image and language tokens are
scaled by sqrt(D). The directional mask (``masks.directional_mask``) keeps percept tokens blind to
control tokens, so the prefix is computed in two parts:

1. percept pass: images + instruction through the frozen VLM -> per-layer K/V (no grad; depends
   only on the frame, computed once per ``act`` and reused by all flow steps);
2. control pass: state/force tokens attend the cached percept K/V and causally each other.

``forward_prefix_full`` runs the same computation in one pass with the explicit 4-D mask; the
tests check both agree and that the mask blocks what it must.

Suffix (expert input) = [state token (pi0 family)] + action tokens (noisy actions fused with the
flow time embedding); the expert predicts the flow velocity of each action token.
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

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
from fdvla_gym.agents.normalize import Normalizer, stats_to_plain
from fdvla_gym.agents.vla.backbone import VLMBackbone
from fdvla_gym.agents.vla.config import VLAConfig, vla_requires
from fdvla_gym.agents.vla.expert import ActionExpert
from fdvla_gym.agents.vla.fdm import (
    ForceDecoder,
    ForceDistillationModule,
    ForceEncoder,
    distillation_loss,
)
from fdvla_gym.agents.vla.flow import (
    euler_sample,
    flow_loss,
    noisy_actions,
    sample_time,
    sinusoidal_time_embedding,
)
from fdvla_gym.agents.vla.masks import directional_mask, positions, suffix_mask
from fdvla_gym.agents.vla.replan import TemporalEnsembler
from fdvla_gym.agents.vla.tokenizer import InstructionEncoder, make_tokenizer
from fdvla_gym.spec import (
    ACTION_FEATURE,
    FORCE_FEATURE,
    SAMPLE_SEED_KEY,
    STATE_FEATURE,
    start_view,
)

PerceptCache = dict[str, Any]


def resize_with_pad(images: torch.Tensor, size: int) -> torch.Tensor:
    """images: (N, 3, H, W) in [0, 1] -> (N, 3, size, size), aspect kept, zero padding bottom/right."""
    h, w = images.shape[-2:]
    if h == size and w == size:
        return images
    ratio = max(h / size, w / size)
    nh, nw = max(1, int(round(h / ratio))), max(1, int(round(w / ratio)))
    out = F.interpolate(
        images, size=(nh, nw), mode="bilinear", align_corners=False, antialias=ratio > 1
    )
    return F.pad(out, (0, size - nw, 0, size - nh))


class VLAModel(nn.Module):
    """Backbone + projections + (FDM) + action expert. All shapes in docstrings use
    B batch, N_cam cameras, T chunk length, A action dim, D VLM hidden, W expert width."""

    def __init__(self, cfg: VLAConfig, load_pretrained: bool = True) -> None:
        super().__init__()
        self.cfg = cfg
        self.backbone = VLMBackbone(cfg, load_pretrained=load_pretrained)
        if cfg.freeze_vlm:
            self.backbone.requires_grad_(False)
        d, w = cfg.vlm_hidden, cfg.expert_width
        self.state_proj = nn.Linear(cfg.state_dim, d if cfg.family == "smolvla" else w)
        if cfg.has_force_token:
            self.force_encoder = ForceEncoder(cfg.force_window, cfg.force_dim, cfg.force_hidden, d)
        if cfg.force_mode in ("distilled", "force_query"):
            self.fdm = ForceDistillationModule(d, cfg.fdm_heads, cfg.fdm_ffn_mult, cfg.fdm_dim)
            self.force_decoder = ForceDecoder(cfg.force_window, cfg.force_dim, cfg.force_hidden, d)
        self.action_in_proj = nn.Linear(cfg.action_dim, w)
        self.action_time_mlp_in = nn.Linear(2 * w, w)
        self.action_time_mlp_out = nn.Linear(w, w)
        self.expert = ActionExpert(cfg)
        self.action_out_proj = nn.Linear(w, cfg.action_dim)

    def train(self, mode: bool = True) -> VLAModel:
        super().train(mode)
        if self.cfg.freeze_vlm:
            self.backbone.eval()  # frozen VLM stays in eval mode (no dropout)
        return self

    # ------------------------------------------------------------------ prefix
    def percept(
        self, images: torch.Tensor, lang_ids: torch.Tensor, lang_mask: torch.Tensor
    ) -> PerceptCache:
        """Percept stream through the VLM. images: (B, N_cam, 3, H, W) in [-1, 1]; lang_ids,
        lang_mask: (B, L). Returns {"f_v": (B, N_img, D), "kv": per-layer (k, v) (B, Hkv, P, hd),
        "valid": (B, P) bool, "n_valid": (B,)}. Depends only on (images, instruction)."""
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.cfg.freeze_vlm):
            f_v = self.backbone.embed_images(images)
            f_l = self.backbone.embed_language(lang_ids)
            h = torch.cat([f_v, f_l], dim=1)
            b = h.shape[0]
            valid = torch.cat(
                [torch.ones(b, f_v.shape[1], dtype=torch.bool, device=h.device), lang_mask], 1
            )
            is_ctrl = torch.zeros(h.shape[1], dtype=torch.bool, device=h.device)
            kv, _ = self.backbone.forward_layers(
                h, positions(valid), directional_mask(valid, is_ctrl)
            )
        return {"f_v": f_v, "kv": kv, "valid": valid, "n_valid": valid.sum(-1)}

    def control_tokens(
        self, f_v: torch.Tensor, state: torch.Tensor, force: torch.Tensor | None
    ) -> tuple[torch.Tensor | None, dict[str, torch.Tensor]]:
        """Control stream tokens (B, C, D) (None if empty) and auxiliary tensors.

        f_v: (B, N_img, D) image tokens; state: (B, S) normalised; force: (B, W_f, 6) normalised
        or None. In "distilled" mode ``force`` is used only for the training target.
        """
        cfg, aux = self.cfg, {}
        tokens = []
        if cfg.family == "smolvla":
            tokens.append(self.state_proj(state)[:, None])
        if cfg.force_mode == "raw":
            if force is None:
                raise ValueError(f"agent {cfg.agent!r} (force_mode 'raw') needs the force window")
            tok = self.force_encoder(force)
            aux["force_token"] = tok
            tokens.append(tok)
        elif cfg.force_mode in ("distilled", "force_query"):
            f_s = tokens[0]
            query = None
            if force is not None:
                aux["f_aF"] = self.force_encoder(force)
            if cfg.force_mode == "force_query":
                if force is None:
                    raise ValueError(
                        f"agent {cfg.agent!r} (force_mode 'force_query') needs the force window"
                    )
                query = aux["f_aF"]
            f_pf = self.fdm(f_v, f_s, query=query)
            aux["f_pF"] = f_pf
            tokens.append(f_pf)
        return (torch.cat(tokens, dim=1) if tokens else None), aux

    def prefix(
        self, cache: PerceptCache, control: torch.Tensor | None
    ) -> tuple[list, torch.Tensor]:
        """Prefix K/V per layer over [percept, control] and the prefix validity (B, P + C)."""
        if control is None:
            return cache["kv"], cache["valid"]
        b, c = control.shape[:2]
        valid = torch.cat(
            [cache["valid"], torch.ones(b, c, dtype=torch.bool, device=control.device)], 1
        )
        is_ctrl = torch.zeros(valid.shape[1], dtype=torch.bool, device=control.device)
        is_ctrl[-c:] = True
        mask = directional_mask(valid, is_ctrl)[:, -c:]  # the control rows of the paper's mask
        pos = cache["n_valid"][:, None] + torch.arange(c, device=control.device)[None]
        kv = self.backbone.forward_layers_with_cache(control, pos, mask, cache["kv"])
        return kv, valid

    def forward_prefix_full(
        self,
        images: torch.Tensor,
        lang_ids: torch.Tensor,
        lang_mask: torch.Tensor,
        state: torch.Tensor,
        force: torch.Tensor | None = None,
    ) -> dict[str, Any]:
        """One pass over the whole prefix with the explicit 4-D directional mask.

        Returns {"hidden": per-layer hidden states (B, P + C, D) (inputs of every layer and the
        output), "kv": per-layer (k, v), "valid", "is_control": (P + C,) bool}.
        """
        f_v = self.backbone.embed_images(images)
        f_l = self.backbone.embed_language(lang_ids)
        control, _ = self.control_tokens(f_v, state, force)
        parts = [f_v, f_l] + ([control] if control is not None else [])
        h = torch.cat(parts, dim=1)
        b, n = h.shape[:2]
        c = 0 if control is None else control.shape[1]
        valid = torch.cat(
            [torch.ones(b, f_v.shape[1], dtype=torch.bool, device=h.device), lang_mask,
             torch.ones(b, c, dtype=torch.bool, device=h.device)], 1,
        )  # fmt: skip
        is_ctrl = torch.zeros(n, dtype=torch.bool, device=h.device)
        if c:
            is_ctrl[-c:] = True
        kv, hidden = self.backbone.forward_layers(
            h, positions(valid), directional_mask(valid, is_ctrl), return_hidden=True
        )
        return {"hidden": hidden, "kv": kv, "valid": valid, "is_control": is_ctrl}

    # ------------------------------------------------------------------ suffix
    def velocity(
        self,
        prefix_kv: list,
        prefix_valid: torch.Tensor,
        state: torch.Tensor,
        x_t: torch.Tensor,
        t: torch.Tensor,
    ) -> torch.Tensor:
        """Flow velocity v(x_t, t | prefix): x_t (B, T, A), t (B,) -> (B, T, A)."""
        cfg = self.cfg
        a = self.action_in_proj(x_t)
        temb = sinusoidal_time_embedding(t, cfg.expert_width, cfg.min_period, cfg.max_period).to(
            a.dtype
        )
        temb = temb[:, None].expand_as(a)
        a = self.action_time_mlp_out(F.silu(self.action_time_mlp_in(torch.cat([a, temb], dim=-1))))
        n_state = 0
        if cfg.family == "pi0":
            a = torch.cat([self.state_proj(state)[:, None], a], dim=1)
            n_state = 1
        b, ls = a.shape[:2]
        pos = prefix_valid.sum(-1)[:, None] + torch.arange(ls, device=a.device)[None]
        mask = suffix_mask(prefix_valid, n_state, x_t.shape[1], cfg.causal_actions)
        out = self.expert(a, pos, prefix_kv, mask)
        return self.action_out_proj(out[:, n_state:])

    # ------------------------------------------------------------------ training / sampling
    def forward(
        self,
        images: torch.Tensor,
        lang_ids: torch.Tensor,
        lang_mask: torch.Tensor,
        state: torch.Tensor,
        actions: torch.Tensor,
        action_is_pad: torch.Tensor | None = None,
        force: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
        time: torch.Tensor | None = None,
        percept_cache: PerceptCache | None = None,
    ) -> dict[str, torch.Tensor]:
        """Training losses. images (B, N_cam, 3, H, W) in [-1, 1]; state (B, S); actions (B, T, A)
        normalised; action_is_pad (B, T) bool; force (B, W_f, 6) normalised. ``percept_cache``
        (from :meth:`percept` on the same images/instruction) skips the frozen percept pass."""
        cfg = self.cfg
        cache = (
            percept_cache
            if percept_cache is not None
            else self.percept(images, lang_ids, lang_mask)
        )
        control, aux = self.control_tokens(cache["f_v"], state, force)
        kv, valid = self.prefix(cache, control)
        if noise is None:
            noise = torch.randn_like(actions)
        if time is None:
            time = sample_time(actions.shape[0], actions.device)
        x_t, u_t = noisy_actions(actions, noise, time)
        v_t = self.velocity(kv, valid, state, x_t, time)
        # padded steps hold the episode's last action (the dataset repeats it)
        pad = None if cfg.loss_on_padding else action_is_pad
        out = {"loss_flow": flow_loss(v_t, u_t, pad)}
        loss = out["loss_flow"]
        if "f_pF" in aux and "f_aF" in aux:
            target = aux["f_aF"]
            out["loss_dist"] = distillation_loss(aux["f_pF"], target.detach())
            out["loss_recon"] = F.mse_loss(self.force_decoder(target), force)
            out["target_var"] = target.detach().var(dim=0, unbiased=False).mean()
            loss = loss + cfg.lambda_dist * out["loss_dist"] + cfg.lambda_recon * out["loss_recon"]
        elif "force_token" in aux:
            out["force_token_var"] = aux["force_token"].detach().var(dim=0, unbiased=False).mean()
        out["loss"] = loss
        return out

    @torch.no_grad()
    def sample_actions(
        self,
        images: torch.Tensor,
        lang_ids: torch.Tensor,
        lang_mask: torch.Tensor,
        state: torch.Tensor,
        force: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Normalised action chunk (B, T, A). The prefix K/V are computed once and reused by all
        ``num_steps`` Euler steps. In "distilled" mode ``force`` must be None (sensor-free)."""
        cfg = self.cfg
        if cfg.force_mode == "distilled":
            force = None
        cache = self.percept(images, lang_ids, lang_mask)
        control, _ = self.control_tokens(cache["f_v"], state, force)
        kv, valid = self.prefix(cache, control)
        if noise is None:
            b = images.shape[0]
            noise = torch.randn(
                b, cfg.chunk_size, cfg.action_dim, generator=generator, device=images.device
            ).to(images.dtype)
            if cfg.sample_noise_scale != 1.0:
                noise = noise * cfg.sample_noise_scale
        return euler_sample(
            lambda x, t: self.velocity(kv, valid, state, x, t), noise, cfg.num_steps
        )

    # ------------------------------------------------------------------ parameter groups
    def parameter_counts(self) -> dict[str, int]:
        """total / trainable / vlm / expert / fdm (FDM + force encoder + decoder) / fdm_inference."""

        def count(mod: nn.Module | None) -> int:
            return 0 if mod is None else sum(p.numel() for p in mod.parameters())

        fdm = count(getattr(self, "fdm", None))
        enc = count(getattr(self, "force_encoder", None))
        dec = count(getattr(self, "force_decoder", None))
        return {
            "total": count(self),
            "trainable": sum(p.numel() for p in self.parameters() if p.requires_grad),
            "vlm": count(self.backbone),
            "expert": count(self.expert),
            "fdm": fdm + (enc + dec if self.cfg.force_mode in ("distilled", "force_query") else 0),
            "fdm_inference": fdm + (enc if self.cfg.force_mode == "force_query" else 0),
            "force_encoder": enc,
        }


class VLAAgent(ImitationAgent):
    """One agent of the VLA family: an :class:`~fdvla_gym.agents.base.ImitationAgent`.

    ``act(obs)`` -> (7,) float32 in [-1, 1]; ``compute_loss(batch)`` for training with the batch
    keys of :mod:`fdvla_gym.spec` ("observation.images.<cam>" (B, 3, H, W) in [0, 1],
    "observation.state" (B, 26), "observation.force" (B, 24, 6), "action" (B, T, 7),
    "action_is_pad" (B, T), "task" list[str]). Training and acting preprocess through the same
    :meth:`prepare_batch` (``act`` builds a batch of one, :func:`obs_to_batch`).
    """

    def __init__(
        self,
        config: VLAConfig,
        stats: Mapping[str, Any] | None = None,
        load_pretrained: bool = True,
        device: str | torch.device = "cpu",
    ) -> None:
        self.config = config
        self.name = config.agent
        self.requires: frozenset[str] = vla_requires(config.force_mode)
        self.model = VLAModel(config, load_pretrained=load_pretrained)
        self.tokenizer = make_tokenizer(config)
        self.instructions = InstructionEncoder(self.tokenizer, config.max_language_tokens)
        self.set_stats(stats)
        self.device = torch.device(device)
        self.model.to(self.device)
        # built for acting: the trainer switches to training mode (and back) itself, so that
        # an act need not toggle the mode of every submodule (no measurable change of an act's
        # CPU time at the cpu size: 14-19 ms either way, a busy machine)
        self.model.eval()
        self._queue: deque[np.ndarray] = deque()
        self._ensembler: TemporalEnsembler | None = None
        if config.temporal_ensemble_coeff is not None:
            self._ensembler = TemporalEnsembler(config.temporal_ensemble_coeff, config.chunk_size)
        self._generator = torch.Generator(device=self.device)
        self._episode_noise: torch.Tensor | None = None
        # start_frame_cameras: the first observation's images since reset (batch of one)
        self._start_images: dict[str, torch.Tensor] = {}
        self._generator.manual_seed(0)

    # ------------------------------------------------------------------ plumbing
    def module(self) -> VLAModel:
        """The network the trainer optimises (its forward returns the training losses)."""
        return self.model

    @property
    def core(self) -> VLAModel:
        """The :class:`VLAModel` (the same object as :meth:`module`)."""
        return self.model

    def set_stats(self, stats: Mapping[str, Any] | Normalizer | None) -> None:
        """Install dataset statistics ({feature: {"mean", "std", "min", "max"}}) or a Normalizer."""
        if isinstance(stats, Normalizer):
            self.normalizer = stats
            return
        modes = self._norm_modes()
        wanted = {k: v for k, v in (stats or {}).items() if k in modes}
        self.normalizer = Normalizer(stats_to_plain(wanted), modes)

    def _norm_modes(self) -> dict[str, str]:
        cfg = self.config
        return {
            STATE_FEATURE: cfg.state_norm,
            ACTION_FEATURE: cfg.action_norm,
            FORCE_FEATURE: cfg.force_norm,
        }

    def data_request(self) -> DataRequest:
        """The config's chunk; the force window for every force mode (the FDM's target); the
        config's keyframe repeat."""
        return DataRequest(int(self.config.chunk_size), force=self.config.has_force_token,
                           keyframe_repeat=int(self.config.keyframe_repeat),
                           start_frame_cameras=self.config.start_frame_cameras)  # fmt: skip

    def to(self, device: str | torch.device) -> VLAAgent:
        self.device = torch.device(device)
        self.model.to(self.device)
        return self

    def parameter_counts(self) -> dict[str, int]:
        return self.model.parameter_counts()

    def _shifted_cameras(self) -> list[int] | None:
        """Indices into ``config.cameras`` of the cameras the random shift moves (None: all)."""
        names = self.config.random_shift_cameras
        return None if names is None else [self.config.cameras.index(c) for c in names]

    def _images(self, per_cam: list[torch.Tensor]) -> torch.Tensor:
        """per camera (B, 3, H, W) in [0, 1] -> (B, N_cam, 3, S, S) in [-1, 1]."""
        size = self.config.image_size
        return torch.stack([resize_with_pad(x, size) for x in per_cam], dim=1) * 2.0 - 1.0

    def prepare_batch(
        self, batch: Mapping[str, Any], training: bool = True
    ) -> dict[str, torch.Tensor]:
        """A batch in the training format (spec keys, raw units) -> normalised model inputs on
        the agent's device; the one preprocessing path of training and acting.

        batch: "observation.images.<view>" (B, 3, H, W) in [0, 1] for each of the config's
        ``image_views`` (the cameras, then ``<cam>@start``), "observation.state" (B, S),
        "observation.force" (B, W_f, 6) (each optionally with an n_obs_steps axis after B, of
        which the last step is used), "task" str or list[str]; training: "action" (B, T, A),
        optional "action_is_pad" (B, T). Returns "images" (B, N_cam, 3, S, S) in [-1, 1],
        "lang_ids" / "lang_mask" (B, L), "state" (B, S), "force" (B, W_f, 6) when used;
        training: "actions" (B, T, A), "action_is_pad" (B, T). The force window is read when
        training any force mode, and when acting only by the modes that act on it.
        """
        dev, cfg = self.device, self.config
        views = list(cfg.image_views)
        cams = [_last_step(_require(batch, f"observation.images.{cam}", self, views), 4, dev)
                for cam in views]  # fmt: skip
        tasks = batch["task"]
        tasks = [tasks] * cams[0].shape[0] if isinstance(tasks, str) else list(tasks)
        ids, mask = self.instructions(tasks)
        images = self._images(cams)
        if training and cfg.random_shift_px:
            images = random_shift(images, cfg.random_shift_px, self._shifted_cameras())
        out = {
            "images": images,
            "lang_ids": ids.to(dev),
            "lang_mask": mask.to(dev),
            "state": self.normalizer.normalize(
                STATE_FEATURE, _last_step(batch[STATE_FEATURE], 2, dev)
            ),
        }
        if training:
            actions = torch.as_tensor(batch[ACTION_FEATURE]).to(dev, torch.float32)
            out["actions"] = self.normalizer.normalize(ACTION_FEATURE, actions)
            if "action_is_pad" in batch:
                out["action_is_pad"] = torch.as_tensor(batch["action_is_pad"]).to(dev, torch.bool)
            if SAMPLE_SEED_KEY in batch:
                out["noise"], out["time"] = per_sample_noise(batch[SAMPLE_SEED_KEY],
                                                             out["actions"].shape[1:], dev)  # fmt: skip
        if cfg.has_force_token if training else cfg.uses_force_input:
            force = _last_step(_require(batch, FORCE_FEATURE, self), 3, dev)
            out["force"] = self.normalizer.normalize(FORCE_FEATURE, force)
        return out

    def compute_loss(
        self, batch: Mapping[str, Any], module: nn.Module | None = None
    ) -> dict[str, torch.Tensor]:
        """Losses: "loss", "loss_flow"; distilled / force_query add "loss_dist", "loss_recon",
        "target_var"; raw adds "force_token_var". ``module``: :meth:`module` or its wrapper."""
        return (module if module is not None else self.model)(**self.prepare_batch(batch))

    def compile_training(self) -> None:
        """``torch.compile`` the training forward. Its flow noise and time are drawn eagerly,
        as the forward draws them (dynamo does not trace a draw with a generator argument);
        measured 1.29x faster steps at the cpu preset (74 -> 57 ms, ~30 s of compiling)."""
        compiled = torch.compile(self.model.forward, dynamic=False)

        def forward(**kw: Any) -> dict[str, torch.Tensor]:
            actions = kw["actions"]
            if kw.get("noise") is None:
                kw["noise"] = torch.randn_like(actions)
            if kw.get("time") is None:
                kw["time"] = sample_time(actions.shape[0], actions.device)
            return compiled(**kw)

        self.model.forward = forward

    # ------------------------------------------------------------------ acting
    def reset(self, seed: int | None = None) -> None:
        """Clear the action queue and the temporal ensemble; reseed the sampling noise when
        ``seed`` is given."""
        self._queue.clear()
        self._episode_noise = None
        self._start_images.clear()
        if self._ensembler is not None:
            self._ensembler.reset()
        if seed is not None:
            self._generator.manual_seed(int(seed))

    def obs_inputs(self, obs: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """Model inputs (batch of one) for an env observation, through :meth:`prepare_batch`.
        ``start_frame_cameras``: the first observation since :meth:`reset` gives their
        ``<cam>@start`` images for the rest of the episode."""
        batch = obs_to_batch(obs, self.config.cameras)
        for cam in self.config.start_frame_cameras:
            key = f"observation.images.{cam}"
            first = self._start_images.setdefault(key, batch[key])
            batch[start_view(key)] = first
        return self.prepare_batch(batch, training=False)

    def _episode_latent(self) -> torch.Tensor | None:
        """``sample_noise="episode"``: the flow's initial noise (1, T, A) drawn at the first
        query after reset and reused; None ("fresh"): the model draws it per chunk."""
        cfg = self.config
        if cfg.sample_noise != "episode":
            return None
        if self._episode_noise is None:
            shape = (1, cfg.chunk_size, cfg.action_dim)
            noise = torch.randn(shape, generator=self._generator, device=self.device)
            dtype = next(self.core.parameters()).dtype
            self._episode_noise = (noise * cfg.sample_noise_scale).to(dtype)
        return self._episode_noise

    @torch.no_grad()
    def predict_chunk(self, obs: Mapping[str, Any]) -> np.ndarray:
        """Action chunk (T, 7) in raw (un-normalised, unclipped) units for one observation."""
        check_required_keys(self.name, self.requires, obs)
        was_training = self.core.training
        if was_training:  # acting mid-training (e.g. an eval callback): back to training after
            self.core.eval()
        try:
            chunk = self.core.sample_actions(**self.obs_inputs(obs), noise=self._episode_latent(),
                                             generator=self._generator)  # fmt: skip
        finally:
            if was_training:
                self.core.train()
        return self.normalizer.unnormalize(ACTION_FEATURE, chunk)[0].float().cpu().numpy()

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        """One action (7,) float32 in [-1, 1].

        Receding horizon: a chunk (T, 7) is predicted when the queue is empty and its first
        ``n_action_steps`` actions are queued, so the policy is queried every ``n_action_steps``
        calls. With ``temporal_ensemble_coeff`` set, a chunk is predicted on every call and the
        action is the :class:`~fdvla_gym.agents.vla.replan.TemporalEnsembler` mean of all chunks
        predicting this step. Clipping to [-1, 1] comes after the averaging.
        """
        check_required_keys(self.name, self.requires, obs)
        if self._ensembler is not None:
            action = self._ensembler.update(self.predict_chunk(obs))
            return np.clip(action, -1.0, 1.0).astype(np.float32)
        if not self._queue:
            chunk = self.predict_chunk(obs)
            self._queue.extend(chunk[: self.config.n_action_steps])
        return np.clip(self._queue.popleft(), -1.0, 1.0).astype(np.float32)

    @property
    def actions_per_call(self) -> int:
        """Actions :meth:`act_chunk` returns: ``n_action_steps`` (1 with temporal ensembling)."""
        return 1 if self._ensembler is not None else int(self.config.n_action_steps)

    def act_chunk(self, obs: Mapping[str, Any]) -> np.ndarray:
        """The next ``(actions_per_call, 7)`` actions in [-1, 1] for ``obs``: those ``act``
        would queue from a fresh chunk (with temporal ensembling, ``act(obs)`` as a chunk of
        one: the ensembler averages the overlapping chunks, as in evaluation)."""
        if self._ensembler is not None:
            return self.act(obs)[None]
        chunk = self.predict_chunk(obs)[: self.actions_per_call]
        return np.clip(chunk, -1.0, 1.0).astype(np.float32)

    # ------------------------------------------------------------------ checkpoints
    def save(self, directory: str | Path) -> Path:
        """Write model.safetensors, stats.json and config.json (:func:`save_checkpoint`)."""
        # one metadata key: safetensors orders several in a per-process random order, and the
        # same training must give a bitwise identical file
        return save_checkpoint(directory, self.name, self.config.to_dict(), self.model.state_dict(),
                               self.normalizer.to_dict(), metadata={"format": "pt"})  # fmt: skip

    @classmethod
    def from_checkpoint(cls, directory: str | Path, payload: Mapping[str, Any]) -> VLAAgent:
        """Rebuild from a directory written by :meth:`save` (``payload``: its config.json)."""
        directory = Path(directory)
        config = config_from_checkpoint(directory, payload, VLAConfig.from_dict, "VLA")
        state = load_safetensors_checked(directory / WEIGHTS_FILE)
        stats_path = require_file(directory, STATS_FILE)  # no silent un-normalised actions
        try:
            normalizer = Normalizer.load(stats_path)
        except (ValueError, json.JSONDecodeError, UnicodeDecodeError) as err:
            raise CheckpointError(f"{stats_path} is not valid normalisation stats: {err}") from err
        agent = cls(config, stats=normalizer, load_pretrained=False)
        try:
            agent.core.load_state_dict(state, strict=True)
        except RuntimeError as err:
            raise CheckpointError(
                f"{directory / WEIGHTS_FILE} does not match the {config.agent!r} architecture in "
                f"config.json: {err}"
            ) from err
        return agent


def per_sample_noise(
    seeds: Any, shape: tuple[int, ...], device: torch.device | str
) -> tuple[torch.Tensor, torch.Tensor]:
    """The flow-matching noise (B, *shape) and time (B,) of a batch, each sample's drawn from its
    own seed (:data:`~fdvla_gym.spec.SAMPLE_SEED_KEY`): independent of the batch's split."""
    noise, time = [], []
    for seed in torch.as_tensor(seeds).reshape(-1).tolist():
        g = torch.Generator().manual_seed(int(seed))
        noise.append(torch.randn(tuple(shape), generator=g))
        time.append(sample_time(1, generator=g))
    return torch.stack(noise).to(device), torch.cat(time).to(device)


def random_shift(
    images: torch.Tensor, pad: int, cameras: Sequence[int] | None = None
) -> torch.Tensor:
    """DrQ's random shift: images (B, N_cam, 3, H, W) -> the same shape, each image of the camera
    indices ``cameras`` (None: all) replicate-padded by ``pad`` pixels and cropped back at its own
    offset in [0, 2 * pad], the other cameras' images unchanged (torch's global generator, so a
    seeded training repeats it)."""
    b, n, c, h, w = images.shape
    if cameras is not None and sorted(cameras) != list(range(n)):
        out = images.clone()
        if cameras:
            out[:, list(cameras)] = random_shift(images[:, list(cameras)], pad)
        return out
    flat = F.pad(images.reshape(b * n, c, h, w), (pad, pad, pad, pad), mode="replicate")
    dy, dx = torch.randint(0, 2 * pad + 1, (2, b * n, 1), device=images.device)
    # one slice per image: a gather over (BN, C, H, W) indices cost ~10x more on cpu
    crops = [
        f[:, y : y + h, x : x + w]
        for f, y, x in zip(flat, dy.flatten().tolist(), dx.flatten().tolist())
    ]
    return torch.stack(crops).reshape(b, n, c, h, w)


def obs_to_batch(obs: Mapping[str, Any], cameras: tuple[str, ...]) -> dict[str, Any]:
    """An env observation -> a training-format batch of one (images (1, 3, H, W) in [0, 1],
    "observation.state" (1, S), "observation.force" (1, W_f, 6) when present, "task")."""
    images = obs["images"]
    batch: dict[str, Any] = {"task": [str(obs["instruction"])]}
    for cam in cameras:
        if cam not in images:
            raise KeyError(f"obs['images'] lacks camera {cam!r}; it has {sorted(images)}")
        arr = owned_array(images[cam])
        if arr.ndim != 3 or arr.shape[-1] != 3:
            raise ValueError(f"obs['images'][{cam!r}] must be (H, W, 3), got {arr.shape}")
        img = torch.from_numpy(arr).permute(2, 0, 1)[None].float()
        batch[f"observation.images.{cam}"] = img / 255.0 if arr.dtype == np.uint8 else img
    batch[STATE_FEATURE] = torch.from_numpy(owned_array(obs["state"], np.float32))[None]
    if "force" in obs:
        batch[FORCE_FEATURE] = torch.from_numpy(owned_array(obs["force"], np.float32))[None]
    return batch


def _last_step(x: Any, dims: int, device: torch.device) -> torch.Tensor:
    """float32 on ``device``; drops an n_obs_steps axis (keeps the last step) when ``x`` has
    ``dims + 1`` dimensions."""
    x = torch.as_tensor(x).to(device, torch.float32)
    return x[:, -1] if x.dim() == dims + 1 else x


def _require(
    batch: Mapping[str, Any], key: str, agent: VLAAgent, cameras: list[str] | None = None
) -> Any:
    if key not in batch:
        uses = f" (agent {agent.name!r} uses cameras {cameras})" if cameras else ""
        raise KeyError(f"batch lacks {key!r}, which agent {agent.name!r} reads{uses}")
    return batch[key]
