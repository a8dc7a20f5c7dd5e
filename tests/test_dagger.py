"""fdvla-gym dagger: learner rollouts labelled by the shadow expert, aggregated, retrained, resumable."""

import json

import numpy as np
import pytest

from fdvla_gym.data.collect import collect
from fdvla_gym.data.engine import EXECUTED_BY, EXECUTED_BY_FEATURE
from fdvla_gym.data.errors import DatasetError
from fdvla_gym.data.reader import LeRobotV3Dataset
from fdvla_gym.train import train_agent
from fdvla_gym.train.dagger import dagger
from tests._fakes import StillLearner


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("dagger")
    demos = root / "demos"
    collect("PressButton", 2, demos, image_size=32, progress=False, noise=0.05)
    train_agent("smolvla", demos, preset="smoke", out_dir=root / "learner", progress=False)
    return root, demos


def test_one_round_aggregates_learner_episodes_and_trains(setup):
    root, demos = setup
    before = (demos / "meta" / "info.json").read_text()
    out = root / "run"
    state = dagger(str(root / "learner"), demos, "PressButton", out, rounds=1, episodes=2,
                   beta=0.0, preset="smoke", steps=3, progress=False)  # fmt: skip
    assert (demos / "meta" / "info.json").read_text() == before  # the demos are not touched
    ds = LeRobotV3Dataset(out / "data")
    assert ds.total_episodes == 4
    rounds = ds.episodes["dagger_round"].fillna(0).tolist()
    assert rounds == [0, 0, 1, 1]
    by = ds.column(EXECUTED_BY_FEATURE).reshape(-1)
    start, _ = ds.episode_range(2)
    assert (by[start:] == EXECUTED_BY["learner"]).all()  # beta 0: the learner moved the arm
    assert set(by[:start]) == {EXECUTED_BY["expert"], EXECUTED_BY["noisy_expert"]}
    assert state["rounds"]["1"]["train"]["step"] == 3
    assert (out / "round_1" / "checkpoints").is_dir()
    # resuming a finished run records and trains nothing more
    again = dagger(str(root / "learner"), demos, "PressButton", out, rounds=1, episodes=2,
                   beta=0.0, preset="smoke", steps=3, progress=False)  # fmt: skip
    assert LeRobotV3Dataset(out / "data", load_data=False).total_episodes == 4
    assert again["rounds"]["1"]["train"] == state["rounds"]["1"]["train"]
    saved = json.loads((out / "dagger.json").read_text())
    assert saved["last_round"].endswith("round_1")
    labels = ds.column("action")[start:]
    assert np.isfinite(labels).all() and np.abs(labels).max() <= 1.0


def test_plain_demos_are_refused(tmp_path):
    plain = tmp_path / "plain"
    collect("PressButton", 1, plain, image_size=32, progress=False)
    with pytest.raises(DatasetError, match="collect --noise"):
        dagger("unused", plain, "PressButton", tmp_path / "run", rounds=1, episodes=1)


def test_an_unknown_learner_or_task_is_refused_before_the_demos_are_copied(setup, tmp_path):
    _, demos = setup
    with pytest.raises(ValueError, match="unknown task"):
        dagger(str(demos), demos, "PressTheButton", tmp_path / "a", rounds=1, episodes=1)
    with pytest.raises((ValueError, FileNotFoundError)):
        dagger(str(tmp_path / "no_such_run"), demos, "PressButton", tmp_path / "b", rounds=1,
               episodes=1)  # fmt: skip
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_a_round_on_contact_dart_demos_keeps_their_setting(tmp_path):
    from fdvla_gym.train.dagger import _collect_round

    demos = tmp_path / "cw"
    collect("CleanWhiteboard", 1, demos, image_size=32, progress=False, contact_noise=0.1)
    report = _collect_round(StillLearner(), "CleanWhiteboard", demos, 1, 1, 0.0, progress=False)
    ds = LeRobotV3Dataset(demos, load_data=False)
    assert report["episodes"] == 1 and ds.total_episodes == 2
    assert ds.info["fdvla_gym"]["dart_contact_noise"] == 0.1
