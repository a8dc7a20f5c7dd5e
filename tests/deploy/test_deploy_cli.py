"""``fdvla-gym deploy`` / ``serve`` through the real command line entry point."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fdvla_gym.cli import build_parser, main
from fdvla_gym.deploy.policy import agent_factory
from fdvla_gym.deploy.server import PolicyServer

pytestmark = pytest.mark.timeout(180)


def test_deploy_scripted_on_the_sim_robot_records_a_dataset(tmp_path, capsys):
    from fdvla_gym.data.reader import LeRobotV3Dataset

    out = tmp_path / "deployed"
    code = main(["deploy", "--policy", "scripted", "--robot", "sim:PressButton", "--episodes", "2",
                 "--max-steps", "8", "--no-realtime", "--record", str(out), "--quiet"])  # fmt: skip
    assert code == 0
    text = capsys.readouterr().out
    assert "seed 100000" in text and "seed 100001" in text
    summary = json.loads([line for line in text.splitlines() if line.startswith("{")][0])
    assert summary["episodes"] == 2
    ds = LeRobotV3Dataset(out)
    assert len(ds) == 16 and ds.column("action").shape == (16, 7)


def test_deploy_through_a_served_policy(capsys):
    with PolicyServer(agent_factory("random"), port=0) as server:
        code = main(["deploy", "--policy", server.url, "--robot", "sim:PressButton", "--max-steps", "5",
                     "--mode", "async", "--quiet"])  # fmt: skip
        assert server.requests_served >= 5
    assert code == 0
    assert "in 5 steps" in capsys.readouterr().out


def test_unreachable_policy_server_is_a_one_line_error(capsys):
    with PolicyServer(agent_factory("random"), port=0) as server:
        url = server.url
    code = main(["deploy", "--policy", url, "--robot", "sim:PressButton", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and f"cannot connect to the policy server at {url}" in err
    assert len(err.strip().splitlines()) == 1


def test_unreachable_ur5e_is_a_clean_error_naming_host_and_port(capsys):
    pytest.importorskip("rtde_receive")
    code = main(["deploy", "--policy", "random", "--robot", "ur5e:127.0.0.1", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "cannot connect to the UR5e at 127.0.0.1:30004" in err


@pytest.mark.parametrize(
    "argv, message",
    [
        (
            ["deploy", "--policy", "random", "--robot", "moon:1"],
            "--robot must be sim:<Task> or ur5e:<HOST>",
        ),
        (["deploy", "--policy", "scripted", "--robot", "ur5e:127.0.0.1"], "scripted"),
        (
            ["deploy", "--policy", "no_such_agent", "--robot", "sim:PressButton"],
            "neither a checkpoint",
        ),
        (["serve", "--agent", "scripted"], "privileged"),
    ],
)
def test_bad_arguments_are_one_line_errors(argv, message, capsys):
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_serve_defaults_to_loopback():
    args = build_parser().parse_args(["serve", "--agent", "random"])
    assert args.host == "127.0.0.1" and args.port == 8765 and args.api_key is None
    args = build_parser().parse_args(
        ["deploy", "--policy", "ws://127.0.0.1:1", "--robot", "sim:PressButton"]
    )
    assert args.mode == "sync" and args.rate == 20.0 and args.episodes == 1
    assert np.isclose(1 / args.rate, 0.05)
