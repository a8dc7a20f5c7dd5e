"""Directional attention mask: percept tokens never see control tokens; control tokens see percept."""

import pytest
import torch

from fdvla_gym.agents.vla import VLAModel, make_config
from fdvla_gym.agents.vla.masks import directional_mask, suffix_mask


def test_mask_matches_paper_definition():
    valid = torch.tensor([[True, True, True, False, True, True]])  # 4 percept (1 pad), 2 control
    ctrl = torch.tensor([False, False, False, False, True, True])
    m = directional_mask(valid, ctrl)[0]
    for i in range(6):
        for j in range(6):
            if not valid[0, j]:
                expected = False
            elif not ctrl[j]:
                expected = True  # everyone attends (valid) percept keys
            else:
                expected = bool(ctrl[i]) and i >= j  # control keys: only control queries, causally
            assert bool(m[i, j]) == expected, (i, j)


def test_suffix_mask_state_then_bidirectional_actions():
    m = suffix_mask(torch.tensor([[True, False, True]]), n_state=1, n_actions=3)[0]
    assert m.shape == (4, 7)
    assert m[:, :3].tolist() == [[True, False, True]] * 4
    assert m[0, 3:].tolist() == [True, False, False, False]  # state token: only itself
    assert m[1:, 3:].all()  # actions: state + all actions of the chunk


def test_suffix_mask_causal_actions():
    m = suffix_mask(torch.tensor([[True, True]]), n_state=0, n_actions=3, causal_actions=True)[0]
    assert m[:, :2].all()  # every action token still sees the whole prefix
    assert m[:, 2:].tolist() == [[True, False, False], [True, True, False], [True, True, True]]


@pytest.mark.parametrize("causal", [False, True])
def test_causal_actions_hide_later_action_tokens(causal):
    """With causal_actions, the velocity of action i depends on no noisy action j > i."""
    torch.manual_seed(0)
    cfg = make_config("smolvla", preset="tiny", causal_actions=causal)
    model = VLAModel(cfg).eval()
    images, ids, mask, state, _ = _inputs(cfg)
    x = torch.randn(2, cfg.chunk_size, cfg.action_dim)
    x_later = x.clone()
    x_later[:, 5:] += 3.0
    t = torch.full((2,), 0.5)
    with torch.no_grad():
        cache = model.percept(images, ids, mask)
        control, _ = model.control_tokens(cache["f_v"], state, None)
        kv, valid = model.prefix(cache, control)
        v = model.velocity(kv, valid, state, x, t)
        v_later = model.velocity(kv, valid, state, x_later, t)
    assert torch.equal(v[:, :5], v_later[:, :5]) == causal
    assert not torch.allclose(v[:, 5:], v_later[:, 5:])


def _inputs(cfg, b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    s = cfg.image_size
    images = torch.rand(b, len(cfg.cameras), 3, s, s, generator=g) * 2 - 1
    ids = torch.randint(3, 300, (b, cfg.max_language_tokens), generator=g)
    mask = torch.ones(b, cfg.max_language_tokens, dtype=torch.bool)
    mask[:, -5:] = False
    state = torch.randn(b, cfg.state_dim, generator=g)
    force = torch.randn(b, cfg.force_window, cfg.force_dim, generator=g)
    return images, ids, mask, state, force


@pytest.mark.parametrize("agent", ["fdvla", "smolvla_force", "fdvla_force_token", "pi0_force"])
def test_percept_hidden_states_bitwise_independent_of_control(agent):
    torch.manual_seed(0)
    cfg = make_config(agent, preset="tiny")
    model = VLAModel(cfg).eval()
    images, ids, mask, state, force = _inputs(cfg)
    n_percept = cfg.n_image_tokens + cfg.max_language_tokens
    with torch.no_grad():
        a = model.forward_prefix_full(images, ids, mask, state, force)
        b = model.forward_prefix_full(images, ids, mask, state + 3.0, force * -2.0 + 1.0)
        c = model.forward_prefix_full(-images, ids, mask, state, force)
    assert a["is_control"].sum() >= 1
    assert len(a["hidden"]) == cfg.vlm_layers + 1
    for ha, hb in zip(a["hidden"], b["hidden"], strict=True):
        assert torch.equal(ha[:, :n_percept], hb[:, :n_percept])  # bitwise, every layer
    for (ka, va), (kb, vb) in zip(a["kv"], b["kv"], strict=True):
        assert torch.equal(ka[:, :, :n_percept], kb[:, :, :n_percept])
        assert torch.equal(va[:, :, :n_percept], vb[:, :, :n_percept])
    # the control tokens do change with state/force, and with the images they attend to
    assert not torch.allclose(a["hidden"][-1][:, n_percept:], b["hidden"][-1][:, n_percept:])
    assert not torch.allclose(a["hidden"][-1][:, n_percept:], c["hidden"][-1][:, n_percept:])
    assert not torch.allclose(a["hidden"][1][:, n_percept:], c["hidden"][1][:, n_percept:])


@pytest.mark.parametrize("agent", ["fdvla", "smolvla", "pi0_force"])
def test_cached_percept_path_equals_full_masked_pass(agent):
    torch.manual_seed(0)
    cfg = make_config(agent, preset="tiny")
    model = VLAModel(cfg).eval()
    images, ids, mask, state, force = _inputs(cfg)
    force_in = None if cfg.force_mode == "distilled" else force
    with torch.no_grad():
        full = model.forward_prefix_full(images, ids, mask, state, force_in)
        cache = model.percept(images, ids, mask)
        control, _ = model.control_tokens(cache["f_v"], state, force_in)
        kv, valid = model.prefix(cache, control)
    assert torch.equal(valid, full["valid"])
    for (k1, v1), (k2, v2) in zip(kv, full["kv"], strict=True):
        torch.testing.assert_close(k1, k2, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(v1, v2, rtol=1e-5, atol=1e-5)
