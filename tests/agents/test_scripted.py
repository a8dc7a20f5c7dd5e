"""The scripted agent through the agent interface reproduces the expert."""

import pytest

from fdvla_gym import ENV_IDS
from fdvla_gym.evaluate import evaluate


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_scripted_agent_reproduces_expert_success_on_seeds_0_to_9(env_id):
    report = evaluate("scripted", env_id, episodes=10, seed_start=0)
    assert report["successes"] == 10, [r for r in report["per_episode"] if not r["success"]]
