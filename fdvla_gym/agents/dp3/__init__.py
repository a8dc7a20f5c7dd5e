"""DP3-style point-cloud diffusion policy (``make("dp3", preset="tiny")``).

Public API: :class:`DP3Agent`, :class:`DP3Config` (presets ``tiny``, ``cpu``, ``paper``),
:func:`crop_points`, :func:`farthest_point_sample`, :func:`farthest_point_sample_batch`.
Importing this module registers the agent ``"dp3"`` with :mod:`fdvla_gym.agents`.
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
