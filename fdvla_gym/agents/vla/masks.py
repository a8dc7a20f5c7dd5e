"""Attention masks of the VLA prefix (directional percept/control mask) and the expert suffix.

Prefix tokens are split into the *percept* stream (image + language tokens) and the *control*
stream (state token, force token). The paper's directional mask M (True = may attend)::

    M[i, j] = 1  if i, j both percept
              1  if i control and j percept
              1  if i, j both control and i >= j
              0  otherwise

Padded keys (language padding) are never attended. Percept rows therefore never see control
tokens: their hidden states depend only on (images, instruction), which is what makes the
percept keys/values cacheable across flow steps.
"""

from __future__ import annotations

import torch


def directional_mask(valid: torch.Tensor, is_control: torch.Tensor) -> torch.Tensor:
    """Directional prefix mask.

    valid: (B, L) bool, False for padding; is_control: (L,) or (B, L) bool.
    Returns (B, L, L) bool, True where query i may attend key j.
    """
    b, n = valid.shape
    ctrl = is_control.to(torch.bool).expand(b, n)
    percept = ~ctrl
    q_ctrl = ctrl[:, :, None]
    k_ctrl = ctrl[:, None, :]
    k_percept = percept[:, None, :]
    causal = torch.ones(n, n, dtype=torch.bool, device=valid.device).tril()[None]
    allowed = k_percept | (q_ctrl & k_ctrl & causal)
    return allowed & valid[:, None, :]


def positions(valid: torch.Tensor) -> torch.Tensor:
    """valid: (B, L) bool -> RoPE position ids (B, L): count of valid tokens before each, pads clamped."""
    return (valid.long().cumsum(-1) - 1).clamp_min(0)


def suffix_mask(
    prefix_valid: torch.Tensor, n_state: int, n_actions: int, causal_actions: bool = False
) -> torch.Tensor:
    """Mask of the expert's suffix queries over [prefix, suffix] keys (pi0 / SmolVLA style).

    prefix_valid: (B, Lp) bool. The suffix is ``n_state`` state tokens (pi0 family: 1, else 0)
    followed by ``n_actions`` action tokens. Every suffix token attends all valid prefix tokens;
    state tokens attend themselves (causally); action tokens attend the state token(s) and every
    action token of the chunk (bidirectional, pi0), or with ``causal_actions`` only the action
    tokens up to their own (LeRobot's SmolVLA). Returns (B, n_state + n_actions, Lp + Ls) bool.
    """
    b, lp = prefix_valid.shape
    ls = n_state + n_actions
    dev = prefix_valid.device
    suf = torch.zeros(ls, ls, dtype=torch.bool, device=dev)
    if n_state:
        suf[:n_state, :n_state] = torch.ones(n_state, n_state, dtype=torch.bool, device=dev).tril()
    suf[n_state:, :] = True
    if causal_actions:
        suf[n_state:, n_state:] = torch.ones(
            n_actions, n_actions, dtype=torch.bool, device=dev
        ).tril()
    pre = prefix_valid[:, None, :].expand(b, ls, lp)
    return torch.cat([pre, suf[None].expand(b, ls, ls)], dim=-1)
