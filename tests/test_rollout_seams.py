"""The seams around the one episode loop: evaluation, videos and force tracking subscribe to
``rollout.run_episode``; callers ask the registry what an agent is; CLI choices come from tables."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from fdvla_gym import agents, rollout
from fdvla_gym.agent_env import agent_image_size, build_agent, is_privileged, make_env
from fdvla_gym.evaluate import EpisodeLog, run_episodes
from fdvla_gym.video import VideoRecorder


class _Spy(rollout.Subscriber):
    def __init__(self) -> None:
        self.hooks: list[str] = []

    def on_episode_start(self, start: rollout.EpisodeStart) -> None:
        self.hooks.append("start")

    def on_step(self, transition: rollout.Transition) -> None:
        self.hooks.append("step")

    def on_episode_end(self, result: rollout.EpisodeResult) -> None:
        self.hooks.append("end")


def test_evaluation_runs_through_the_rollout_loop(monkeypatch):
    spy = _Spy()
    real = rollout.run_episode

    def spied(env, policy, seed, subscribers=(), max_steps=None):
        return real(env, policy, seed, [*subscribers, spy], max_steps)

    monkeypatch.setattr("fdvla_gym.evaluate.run_episode", spied)
    records = run_episodes("scripted", "PressButton", [rollout.EVAL_SEED_START])
    assert spy.hooks[0] == "start" and spy.hooks[-1] == "end"
    assert spy.hooks.count("step") == records[0]["steps"]


def test_episode_log_and_video_recorder_are_plain_subscribers(tmp_path):
    env = make_env("PressButton", 12, obs_mode="rgb", image_size=32)
    agent = build_agent("scripted", env)
    log, video = EpisodeLog(32), VideoRecorder(tmp_path / "v.mp4")
    result = rollout.run_episode(env, agent, 7, [video, log])
    env.close()
    (record,) = log.records
    assert (record["seed"], record["steps"], record["image_size"]) == (7, result.steps, 32)
    assert record["return"] == result.total_reward and "force_true" not in record["metrics"]
    assert len(video.frames) == result.steps and (tmp_path / "v.mp4").stat().st_size > 0


def test_privileged_agents_come_from_the_registry():
    privileged = {n for n in agents.available() if agents.info(n).privileged}
    assert privileged == {"scripted", "scripted_proprioceptive", "scripted_blind"}
    assert all(is_privileged(n) for n in privileged)
    assert not is_privileged("random") and not is_privileged("no_such_agent")
    with pytest.raises(ValueError, match="neither a checkpoint directory nor a registered agent"):
        build_agent("no_such_agent")


def test_agent_image_size_reads_only_the_configs_image_size():
    class Config:
        image_size = 48
        env_image_size = 96  # no config defines it: not read

    assert agent_image_size(type("A", (), {"config": Config})()) == 48
    assert agent_image_size(None) == 128 and agent_image_size(None, 64) == 64


def test_force_tracking_refuses_an_agent_that_does_not_distil():
    from fdvla_gym.force_tracking import NotDistillingError, distilling_agents, force_token_tracking

    assert distilling_agents() == ["fdvla", "fdvla_force_token"]
    with pytest.raises(NotDistillingError, match="applies to fdvla and fdvla_force_token"):
        force_token_tracking("random", "PressButton", episodes=1)


def test_benchmark_asks_the_registry_which_agents_are_sensor_free():
    from fdvla_gym import benchmark
    from fdvla_gym.benchmark import protocol

    sensor_free = {n for n in agents.available() if agents.info(n).sensor_free}
    assert protocol.SENSOR_FREE_AGENTS == benchmark.SENSOR_FREE_AGENTS == sensor_free
    assert {"fdvla", "smolvla", "pi0", "dp3"} <= sensor_free  # DP3 never reads force
    assert not sensor_free & {"smolvla_force", "pi0_force", "fdvla_force_token", "scripted"}
    assert protocol.DISTILLING_AGENTS == {"fdvla", "fdvla_force_token"}
    with pytest.raises(AttributeError):
        protocol.NO_SUCH_NAME  # noqa: B018


def test_cli_choices_come_from_the_tables():
    from fdvla_gym.benchmark.protocol import PRESETS as BENCHMARK_PRESETS
    from fdvla_gym.cli import build_parser
    from fdvla_gym.data.collect import COLLECT_OBS_MODES
    from fdvla_gym.deploy.executor import MERGE_RULES, MODES
    from fdvla_gym.spec import FORCE_SENSOR_PROFILES
    from fdvla_gym.train import PRESETS as TRAIN_PRESETS

    parser = build_parser()
    subs = next(a for a in parser._actions if a.dest == "command").choices

    def choices(command: str, dest: str) -> list[str]:
        action = next(a for a in subs[command]._actions if a.dest == dest)
        return list(action.choices)

    assert choices("train", "preset") == list(TRAIN_PRESETS)
    assert choices("benchmark", "preset") == list(BENCHMARK_PRESETS)
    assert choices("collect", "obs_mode") == list(COLLECT_OBS_MODES)
    assert choices("deploy", "mode") == list(MODES)
    assert choices("deploy", "merge") == list(MERGE_RULES)
    assert choices("deploy", "force_sensor") == list(FORCE_SENSOR_PROFILES)
    args = parser.parse_args(["train", "--agent", "fdvla", "--preset", list(TRAIN_PRESETS)[0]])
    assert args.preset == list(TRAIN_PRESETS)[0]


def test_building_the_parser_imports_no_torch():
    code = "import sys; from fdvla_gym.cli import build_parser; build_parser(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_a_bad_table_choice_is_a_one_line_usage_error():
    code = "from fdvla_gym.cli import main; main(['train', '--agent', 'fdvla', '--preset', 'huge'])"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(err) == 1
    assert "invalid choice: 'huge'" in err[0] and "'smoke'" in err[0]


def test_every_privileged_agent_is_refused_by_the_server_by_name():
    from fdvla_gym.deploy.policy import agent_factory

    with pytest.raises(ValueError, match="'scripted_blind' agent reads privileged"):
        agent_factory("scripted_blind")


def test_deploy_binds_any_privileged_agent_to_the_sim(capsys):
    from fdvla_gym.cli import main

    argv = ["deploy", "--policy", "scripted_blind", "--robot", "sim:PressButton", "--episodes",
            "1", "--no-realtime", "--max-steps", "5", "--quiet"]  # fmt: skip
    assert main(argv) == 0
    assert "seed 100000" in capsys.readouterr().out
    assert main([*argv[:4], "ur5e:127.0.0.1"]) == 2
    assert "'scripted_blind' agent reads simulator state" in capsys.readouterr().err


def test_seed_episode_seeds_every_global_rng():
    import random

    import torch

    rollout.seed_episode(3)
    a = (torch.rand(1).item(), np.random.rand(), random.random())
    rollout.seed_episode(3)
    assert a == (torch.rand(1).item(), np.random.rand(), random.random())


def test_force_tracking_gives_the_agent_the_state_layout_it_was_trained_on(tmp_path):
    from fdvla_gym import agents, spec
    from fdvla_gym.force_tracking import force_token_tracking

    names = spec.state_names("none")  # trained without joint torques: a (20,) state
    agent = agents.make("fdvla", preset="smoke", image_size=32, state_dim=len(names),
                        state_names=names)  # fmt: skip
    agent.save(tmp_path / "ckpt")
    report = force_token_tracking(str(tmp_path / "ckpt"), "PressButton", episodes=1,
                                  max_episode_steps=4)  # fmt: skip
    assert report["steps"] == 4 and np.isfinite(report["cosine_mean"])
