"""An agent learns its dataset's state layout and refuses another (joint-torque profiles)."""

import pytest

from fdvla_gym import spec
from fdvla_gym.data.collect import collect
from fdvla_gym.evaluate import evaluate
from fdvla_gym.train import train_agent


@pytest.fixture(scope="module")
def torque_free_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("layout")
    data = root / "data"
    collect(
        "PressButton", 1, data, seed_start=5000, image_size=32, progress=False,
        joint_torque="none",
    )  # fmt: skip
    result = train_agent("fdvla", data, preset="smoke", steps=2, out_dir=root / "run")
    return root / "run" / "checkpoints" / "last" / "agent", result["agent"]


def test_training_takes_the_datasets_state_layout(torque_free_run):
    _, agent = torque_free_run
    assert agent.config.state_names == spec.state_names("none")
    assert agent.config.state_dim == len(spec.state_names("none"))


def test_evaluation_refuses_another_layout_naming_both(torque_free_run):
    checkpoint, _ = torque_free_run
    with pytest.raises(ValueError) as err:
        evaluate(str(checkpoint), "PressButton", episodes=1, joint_torque="ur5e",
                 max_episode_steps=2, image_size=32)  # fmt: skip
    message = str(err.value)
    assert "20 entries, without joint torques" in message
    assert "26 entries, with joint torques" in message


def test_evaluation_defaults_to_the_agents_layout(torque_free_run):
    checkpoint, _ = torque_free_run
    report = evaluate(str(checkpoint), "PressButton", episodes=1, max_episode_steps=2,
                      image_size=32)  # fmt: skip
    assert report["episodes"] == 1
