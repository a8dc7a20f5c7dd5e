"""Flow matching: schedule facts, masking by padding, and overfitting one small batch."""

import torch

from fdvla_gym import agents
from fdvla_gym.agents.vla.flow import euler_sample, flow_loss, noisy_actions, sample_time


def test_time_distribution_and_interpolation():
    g = torch.Generator().manual_seed(0)
    t = sample_time(200_000, generator=g)
    assert float(t.min()) >= 0.001 and float(t.max()) <= 1.0
    # Beta(1.5, 1) * 0.999 + 0.001 has mean 0.6 * 0.999 + 0.001
    assert abs(float(t.mean()) - (0.6 * 0.999 + 0.001)) < 3e-3
    a, n = torch.randn(3, 5, 7), torch.randn(3, 5, 7)
    x1, u = noisy_actions(a, n, torch.ones(3))
    x0, _ = noisy_actions(a, n, torch.zeros(3))
    torch.testing.assert_close(x1, n)
    torch.testing.assert_close(x0, a)
    torch.testing.assert_close(u, n - a)


def test_flow_loss_ignores_padded_steps():
    v, u = torch.zeros(2, 4, 7), torch.ones(2, 4, 7)
    pad = torch.zeros(2, 4, dtype=torch.bool)
    pad[:, 2:] = True
    v2 = v.clone()
    v2[:, 2:] = 100.0  # errors on padded steps must not count
    assert torch.equal(flow_loss(v, u, pad), flow_loss(v2, u, pad))
    assert float(flow_loss(v, u, pad)) == 1.0


def _padded_batch(last_action: float) -> dict:
    g = torch.Generator().manual_seed(3)
    action = torch.randn(2, 10, 7, generator=g)
    action[:, 6:] = last_action  # past the episode end: the repeated last action
    pad = torch.zeros(2, 10, dtype=torch.bool)
    pad[:, 6:] = True
    return {
        "observation.images.main": torch.rand(2, 3, 32, 32, generator=g),
        "observation.images.wrist": torch.rand(2, 3, 32, 32, generator=g),
        "observation.state": torch.randn(2, 26, generator=g),
        "action": action,
        "action_is_pad": pad,
        "task": ["press the button"] * 2,
    }


def test_loss_on_padding_trains_on_the_repeated_last_action():
    losses = {}
    for on_padding in (False, True):
        for last in (0.0, 5.0):
            torch.manual_seed(0)
            # causal actions: the real steps' velocities cannot see the padded steps' values
            agent = agents.make(
                "smolvla", preset="tiny", loss_on_padding=on_padding, causal_actions=True
            )
            torch.manual_seed(1)  # same noise and time draws in every call
            losses[on_padding, last] = agent.compute_loss(_padded_batch(last))["loss_flow"]
    assert torch.equal(losses[False, 0.0], losses[False, 5.0])  # padded steps ignored
    assert float(losses[True, 5.0]) > float(losses[True, 0.0]) + 1.0  # padded steps count


def test_euler_integrates_exact_velocity_field():
    a = torch.randn(2, 4, 7)
    noise = torch.randn(2, 4, 7)
    # the true conditional velocity for a known target is u = noise - a, constant along the path
    out = euler_sample(lambda x, t: noise - a, noise, num_steps=10)
    torch.testing.assert_close(out, a)


def test_overfits_one_batch_and_samples_reproduce_it():
    torch.set_num_threads(max(1, torch.get_num_threads()))
    torch.manual_seed(0)
    # frozen VLM: the percept K/V are computed once and reused across the optimisation steps
    agent = agents.make("smolvla", preset="tiny", chunk_size=8, freeze_vlm=True)
    b, rep, t = 2, 8, 8
    g = torch.Generator().manual_seed(1)
    base = {
        "observation.images.main": torch.rand(b, 3, 32, 32, generator=g),
        "observation.images.wrist": torch.rand(b, 3, 32, 32, generator=g),
        "observation.state": torch.randn(b, 26, generator=g),
        "action": torch.randn(b, t, 7, generator=g),
        "action_is_pad": torch.zeros(b, t, dtype=torch.bool),
        "task": ["insert the plug", "press the button"],
    }
    # the two samples repeated: more noise draws per step, same two targets
    batch = {
        k: (v.repeat(rep, *[1] * (v.dim() - 1)) if torch.is_tensor(v) else v * rep)
        for k, v in base.items()
    }
    inp = agent.prepare_batch(batch)
    core = agent.core
    cache = core.percept(inp["images"], inp["lang_ids"], inp["lang_mask"])  # frozen: compute once
    ge = torch.Generator().manual_seed(5)
    noise = torch.randn(b * rep, t, 7, generator=ge)
    tt = sample_time(b * rep, generator=ge)

    def eval_loss():
        with torch.no_grad():
            return float(core(**inp, noise=noise, time=tt, percept_cache=cache)["loss_flow"])

    steps = 500
    opt = torch.optim.AdamW(agent.trainable_parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=3e-3, total_steps=steps, pct_start=0.1)
    before = eval_loss()
    for _ in range(steps):
        loss = core(**inp, percept_cache=cache)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    after = eval_loss()
    assert after < 0.1 * before, (before, after)
    core.eval()
    sampled = core.sample_actions(
        inp["images"][:b], inp["lang_ids"][:b], inp["lang_mask"][:b], inp["state"][:b]
    )
    target = inp["actions"][:b]
    err = (sampled - target).abs().mean()
    assert float(err) < 0.2 * float(target.abs().mean()), float(err)
    # each sample reproduces its own chunk, not the other one
    swapped = (sampled - target.flip(0)).abs().mean()
    assert float(swapped) > 3 * float(err)


def test_smolvla_defaults_and_older_configs_keep_what_they_trained_with():
    from fdvla_gym.agents.vla import VLAConfig, make_config

    cfg = make_config("smolvla", preset="tiny")
    assert cfg.loss_on_padding is True and cfg.causal_actions is True  # LeRobot's SmolVLA
    assert make_config("pi0", preset="tiny").causal_actions is False  # pi0: bidirectional
    old = cfg.to_dict()
    # a config.json written before the fields: trained masked, acts bidirectionally
    del old["loss_on_padding"], old["causal_actions"]
    restored = VLAConfig.from_dict(old)
    assert restored.loss_on_padding is False and restored.causal_actions is False
