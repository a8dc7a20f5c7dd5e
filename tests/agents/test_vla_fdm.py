"""Force Distillation Module: gradients, stop-gradient target, sensor-free inference, no collapse."""

import math

import torch

from fdvla_gym import agents
from fdvla_gym.agents.vla.fdm import ForceDistillationModule


def make_batch(b=8, seed=0, chunk=10):
    g = torch.Generator().manual_seed(seed)
    state = torch.randn(b, 26, generator=g)
    # force correlated with the state (what the FDM should pick up), plus a time profile
    profile = torch.linspace(0, 1, 24)[None, :, None]
    force = state[:, None, :6] * (1 + profile) + 0.1 * torch.randn(b, 24, 6, generator=g)
    return {
        "observation.images.main": torch.rand(b, 3, 32, 32, generator=g),
        "observation.images.wrist": torch.rand(b, 3, 32, 32, generator=g),
        "observation.state": state,
        "observation.force": force,
        "action": torch.randn(b, chunk, 7, generator=g),
        "action_is_pad": torch.zeros(b, chunk, dtype=torch.bool),
        "task": ["insert the plug into the socket"] * b,
    }


def test_fdm_is_single_query_attention_with_residual_query():
    torch.manual_seed(0)
    fdm = ForceDistillationModule(dim=32, n_heads=4)
    f_v, f_s = torch.randn(3, 5, 32), torch.randn(3, 1, 32)
    out = fdm(f_v, f_s)
    assert out.shape == (3, 1, 32)
    # recompute the paper's equations by hand
    p = fdm.query.expand(3, 1, 32)
    c = fdm.ctx_norm(torch.cat([p, f_v, f_s], 1))
    q = fdm.w_q(p).view(3, 1, 4, 8).transpose(1, 2)
    k = fdm.w_k(c).view(3, 7, 4, 8).transpose(1, 2)
    v = fdm.w_v(c).view(3, 7, 4, 8).transpose(1, 2)
    alpha = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(8), -1)
    assert alpha.shape == (3, 4, 1, 7)  # one query, N_c = 1 + N_v + N_s keys
    z = (alpha @ v).transpose(1, 2).reshape(3, 1, 32)
    torch.testing.assert_close(out, fdm.ffn(fdm.norm(fdm.w_o(z) + p)))
    # the output depends on the vision and state context
    assert not torch.allclose(
        fdm(f_v + torch.randn_like(f_v), f_s), out
    )  # (a constant shift is removed by LN)
    assert not torch.allclose(fdm(f_v, f_s + torch.randn_like(f_s)), out)


def test_gradients_reach_query_and_target_is_stop_gradient():
    torch.manual_seed(0)
    agent = agents.make("fdvla", preset="tiny", freeze_vlm=True)
    core = agent.core
    losses = agent.compute_loss(make_batch())
    assert {"loss", "loss_flow", "loss_dist", "loss_recon", "target_var"} <= set(losses)
    losses["loss_dist"].backward(retain_graph=True)
    assert core.fdm.query.grad is not None and core.fdm.query.grad.abs().sum() > 0
    # the distillation loss does not move the force encoder (target is stop-gradient) ...
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in core.force_encoder.parameters())
    core.zero_grad()
    losses["loss_recon"].backward(retain_graph=True)
    # ... the reconstruction loss does, which keeps the target informative
    assert sum(float(p.grad.abs().sum()) for p in core.force_encoder.parameters()) > 0
    core.zero_grad()
    losses["loss_flow"].backward()
    assert core.fdm.query.grad.abs().sum() > 0  # the flow loss trains the FDM through the VLM
    assert core.state_proj.weight.grad.abs().sum() > 0
    # frozen VLM and vision tower
    assert all(not p.requires_grad for p in core.backbone.parameters())


def test_sample_actions_ignores_force_in_distilled_mode():
    torch.manual_seed(0)
    agent = agents.make("fdvla", preset="tiny")
    inp = agent.prepare_batch(make_batch(b=2))
    noise = torch.randn(2, agent.config.chunk_size, 7)
    args = (inp["images"], inp["lang_ids"], inp["lang_mask"], inp["state"])
    a = agent.core.sample_actions(*args, force=None, noise=noise)
    b = agent.core.sample_actions(
        *args, force=torch.full_like(inp["force"], float("nan")), noise=noise
    )
    assert torch.isfinite(a).all()
    assert torch.equal(a, b)


def test_distillation_trains_and_target_keeps_variance():
    torch.manual_seed(0)
    agent = agents.make("fdvla", preset="tiny", lambda_dist=1.0, lambda_recon=1.0)
    batch = make_batch(b=16, seed=1)
    opt = torch.optim.AdamW(agent.trainable_parameters(), lr=2e-3)
    first = agent.compute_loss(batch)
    var0 = float(first["target_var"])
    hist = []
    # 150 steps: the tiny FDM and force MLPs are 6 wide (one unit per wrench axis)
    for _ in range(150):
        losses = agent.compute_loss(batch)
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
        hist.append({k: float(v.detach()) for k, v in losses.items()})
    last = agent.compute_loss(batch)
    # the target keeps non-trivial variance over the batch (no collapse to a constant) ...
    assert float(last["target_var"]) > 1e-3
    assert float(last["target_var"]) > 0.5 * var0
    # ... it still encodes the force (reconstruction improves) and the FDM learns to predict it
    assert float(last["loss_recon"].detach()) < 0.5 * float(first["loss_recon"].detach())
    # (relative to the target's spread: the target itself moves while its encoder learns)
    rel_first = hist[0]["loss_dist"] / hist[0]["target_var"]
    assert float(last["loss_dist"].detach()) / float(last["target_var"]) < 0.5 * rel_first
    # relative error of the prediction is small compared with the target's spread
    assert float(last["loss_dist"]) < float(last["target_var"])


def test_force_query_mode_uses_encoded_force_as_query():
    torch.manual_seed(0)
    agent = agents.make("fdvla_force_token", preset="tiny")
    core = agent.core
    inp = agent.prepare_batch(make_batch(b=2))
    cache = core.percept(inp["images"], inp["lang_ids"], inp["lang_mask"])
    _, aux1 = core.control_tokens(cache["f_v"], inp["state"], inp["force"])
    _, aux2 = core.control_tokens(cache["f_v"], inp["state"], inp["force"] * 3)
    assert not torch.allclose(aux1["f_pF"], aux2["f_pF"])
    with torch.no_grad():
        core.fdm.query.add_(1.0)  # the learnable query is unused in this mode
    _, aux3 = core.control_tokens(cache["f_v"], inp["state"], inp["force"])
    torch.testing.assert_close(aux1["f_pF"], aux3["f_pF"])


def test_vlm_freezing_defaults():
    """The paper freezes a pretrained VLM; a randomly initialised tiny VLM is trained instead."""
    from fdvla_gym.agents.vla.config import make_config

    assert make_config("fdvla", preset="paper").freeze_vlm is True
    assert make_config("fdvla", preset="tiny").freeze_vlm is False
    agent = agents.make("fdvla", preset="tiny")
    assert all(p.requires_grad for p in agent.core.backbone.parameters())
    agent.compute_loss(make_batch())["loss"].backward()
    assert any(
        p.grad is not None and p.grad.abs().sum() > 0 for p in agent.core.backbone.parameters()
    )
