"""DP3-style point-cloud diffusion policy (``make("dp3", preset="smoke")``).

Public API: :class:`DP3Agent`, :class:`DP3Config` (presets ``smoke``, ``cpu``, ``paper``),
:func:`crop_points`, :func:`farthest_point_sample`, :func:`farthest_point_sample_batch`.
Importing this module registers the agent ``"dp3"`` with :mod:`fdvla_gym.agents`.

Training contract: :class:`~fdvla_gym.agents.base.ImitationAgent` (what
:func:`fdvla_gym.train.train` does with it)::

    agent = fdvla_gym.agents.make("dp3", preset="cpu")
    agent.set_stats(dataset.stats)                  # min/max of observation.state and action
    opt_cfg = agent.optimizer_preset()              # lr, betas, weight_decay, grad_clip_norm
    opt = torch.optim.AdamW(agent.trainable_parameters(), lr=opt_cfg.lr, betas=opt_cfg.betas,
                            weight_decay=opt_cfg.weight_decay)
    for batch in loader:                            # DemoDataset(chunk_size=agent.config.chunk_size,
        loss = agent.compute_loss(batch)["loss"]    #   n_obs_steps=agent.config.n_obs_steps,
        opt.zero_grad(); loss.backward()            #   include_point_cloud=True)
        torch.nn.utils.clip_grad_norm_(agent.trainable_parameters(), opt_cfg.grad_clip_norm)
        opt.step()
        agent.after_optimizer_step()                # updates the EMA used by act() and save()
    agent.save("checkpoints/dp3")                   # fdvla_gym.agents.load(...) restores it

The action target is the chunk of ``horizon`` (16) actions starting at the current frame;
``act`` executes the first ``n_action_steps`` (8) of each sampled chunk.
"""

from fdvla_gym.agents.base import register_agent
from fdvla_gym.agents.dp3.config import PRESETS, DP3Config
from fdvla_gym.agents.dp3.pointcloud import (
    crop_points,
    farthest_point_sample,
    farthest_point_sample_batch,
)
from fdvla_gym.agents.dp3.policy import DP3Agent, load_dp3, make_dp3

register_agent(
    "dp3",
    make_dp3,
    load_dp3,
    "DP3-style diffusion policy on the point cloud + state (PointNet encoder, FiLM 1-D U-Net, "
    "diffusers DDIM); requires obs_mode='pointcloud'",
    kind="imitation",
    requires=DP3Agent.requires,
    train_preset=DP3Config.for_train_preset,
)

__all__ = [
    "PRESETS",
    "DP3Agent",
    "DP3Config",
    "crop_points",
    "farthest_point_sample",
    "farthest_point_sample_batch",
    "load_dp3",
    "make_dp3",
]
