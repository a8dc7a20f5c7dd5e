"""``fdvla-gym serve`` and ``fdvla-gym deploy`` (hooked into :mod:`fdvla_gym.cli`).

::

    fdvla-gym serve --agent <checkpoint|name> [--preset tiny] [--host 127.0.0.1] [--port 8765] [--api-key-file FILE] [--tls-cert PEM [--tls-key PEM]]
    fdvla-gym deploy --policy <ws://host:port | checkpoint | agent name> --robot <sim:PressButton | ur5e:HOST>
                     [--episodes N] [--record DIR] [--mode sync|async] [--merge latest|blend]

The safety layer always wraps the robot (see :mod:`fdvla_gym.deploy.safety`); a latched stop
ends the run (exit code 3) and stays latched, across runs (:mod:`fdvla_gym.deploy.latch`), until
a person runs ``fdvla-gym deploy --rearm --robot <robot>``.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from fdvla_gym.spec import DEFAULT_IMAGE_SIZE, FORCE_SENSOR_PROFILES

EXIT_LATCHED = 3
API_KEY_ENV = "FDVLA_GYM_API_KEY"


def api_key(args: argparse.Namespace) -> str | None:
    """The API key: ``--api-key-file`` (first line), else ``--api-key``, else ``$FDVLA_GYM_API_KEY``."""
    import os

    if getattr(args, "api_key_file", None):
        with open(args.api_key_file, encoding="utf-8") as f:
            key = f.readline().strip()
        if not key:
            raise ValueError(f"--api-key-file {args.api_key_file} holds no key")
        return key
    return getattr(args, "api_key", None) or os.environ.get(API_KEY_ENV) or None


def add_deploy_commands(sub: argparse._SubParsersAction) -> None:
    """Add the ``serve`` and ``deploy`` sub-commands to the ``fdvla-gym`` parser."""
    _add_serve(sub)
    _add_deploy(sub)


def _add_serve(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="serve an agent over websockets (msgpack, no pickle)")
    p.add_argument("--agent", required=True, help="checkpoint directory or registered agent name")
    p.add_argument("--preset", default=None, help="named agents: config preset, e.g. smoke")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback only)")
    p.add_argument("--port", type=int, default=8765)
    p.add_argument("--api-key", default=None,
                   help="require 'Authorization: Api-Key <key>' (visible in the process list: "
                   f"prefer --api-key-file or ${API_KEY_ENV})")  # fmt: skip
    p.add_argument(
        "--api-key-file", default=None, metavar="FILE", help="read the API key from FILE"
    )
    p.add_argument(
        "--tls-cert", default=None, metavar="PEM", help="serve wss:// with this certificate chain"
    )
    p.add_argument(
        "--tls-key", default=None, metavar="PEM", help="its private key (default: in --tls-cert)"
    )
    p.add_argument("--allow-unauthenticated", action="store_true",
                   help="allow a non-loopback --host without an API key (refused otherwise)")  # fmt: skip
    p.add_argument("--max-clients", type=int, default=8)
    p.add_argument("--max-message-mb", type=float, default=8.0)
    p.add_argument("--idle-timeout", type=float, default=120.0, metavar="S",
                   help="close a connection that completes no request for S seconds")  # fmt: skip
    p.set_defaults(func=cmd_serve)


def _add_deploy(sub: argparse._SubParsersAction) -> None:
    from fdvla_gym.deploy.executor import MERGE_RULES, MODES

    p = sub.add_parser(
        "deploy", help="run a policy on a robot (sim or UR5e) behind the safety layer"
    )
    p.add_argument(
        "--policy", default=None, help="ws://host:port, a checkpoint directory or an agent name"
    )
    p.add_argument("--robot", default=None, help="sim:<Task> (e.g. sim:PressButton) or ur5e:<HOST>")
    p.add_argument("--rearm", action="store_true",
                   help="clear the latched stop kept from an earlier run (of --robot, else all); moves nothing")  # fmt: skip
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--seed-start", type=int, default=None, help="default: the evaluation seeds")
    p.add_argument(
        "--record", default=None, metavar="DIR", help="record episodes as a LeRobot v3 dataset"
    )
    p.add_argument("--mode", default="sync", choices=MODES)
    p.add_argument("--merge", default="latest", choices=MERGE_RULES)
    p.add_argument("--rate", type=float, default=20.0, help="control rate [Hz]")
    p.add_argument(
        "--max-steps", type=int, default=None, help="per episode (ur5e default: the task's limit)"
    )
    p.add_argument("--api-key", default=None, help=f"prefer --api-key-file or ${API_KEY_ENV}")
    p.add_argument(
        "--api-key-file", default=None, metavar="FILE", help="read the API key from FILE"
    )
    p.add_argument("--tls-ca", default=None, metavar="PEM",
                   help="wss://: trust this CA / self-signed server certificate")  # fmt: skip
    p.add_argument("--reconnect-timeout", type=float, default=30.0, metavar="S",
                   help="wait this long for a lost policy server at an episode boundary")  # fmt: skip
    p.add_argument("--policy-timeout", type=float, default=10.0, metavar="S",
                   help="sync mode, local policy: latch the watchdog when a chunk takes longer")  # fmt: skip
    p.add_argument("--surface-z", type=float, default=None, metavar="M",
                   help="base z of a surface the TCP approaches: slow descent within 2 cm above it")  # fmt: skip
    p.add_argument("--preset", default=None, help="named local agents: config preset, e.g. smoke")
    p.add_argument("--force-sensor", default="ur5e", choices=FORCE_SENSOR_PROFILES)
    p.add_argument("--observation-latency-ms", type=float, default=0.0, help="sim only")
    p.add_argument("--action-delay-ms", type=float, default=0.0, help="sim only")
    p.add_argument(
        "--frame-drop", type=float, default=0.0, help="sim only: camera frame drop probability"
    )
    p.add_argument(
        "--no-realtime", action="store_true", help="sim only: do not pace to the wall clock"
    )
    p.add_argument(
        "--task", default="PressButton", help="ur5e: the task (instruction, episode length)"
    )
    p.add_argument("--camera", action="append", default=[], metavar="NAME=SOURCE",
                   help="ur5e: e.g. --camera main=0 --camera wrist=/dev/video2")  # fmt: skip
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_deploy)


def cmd_serve(args: argparse.Namespace) -> int:
    """Build the agent factory and serve until Ctrl-C."""
    import torch

    from fdvla_gym.deploy.policy import agent_factory
    from fdvla_gym.deploy.server import PolicyServer

    torch.set_num_threads(1)
    overrides = {"preset": args.preset} if args.preset else {}
    factory = agent_factory(args.agent, **overrides)
    if args.api_key:
        print(f"warning: --api-key is visible in the process list; prefer --api-key-file or "
              f"${API_KEY_ENV}", file=sys.stderr)  # fmt: skip
    tls = None
    if args.tls_cert:
        import ssl

        tls = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
        tls.load_cert_chain(args.tls_cert, args.tls_key)
    elif args.tls_key:
        raise ValueError("--tls-key needs --tls-cert")
    server = PolicyServer(
        factory, host=args.host, port=args.port, api_key=api_key(args), ssl_context=tls,
        allow_unauthenticated=args.allow_unauthenticated,
        max_message_bytes=int(args.max_message_mb * 2**20), max_clients=args.max_clients,
        agent_spec=args.agent, idle_timeout_s=args.idle_timeout,
    )  # fmt: skip
    server.start()
    meta = server.metadata
    print(f"serving {meta['agent']} on {server.url} (chunk {meta['chunk_size']}, "
          f"requires {meta['requires']}); Ctrl-C to stop", flush=True)  # fmt: skip
    server.serve_forever()
    return 0


def cmd_deploy(args: argparse.Namespace) -> int:
    """Resolve policy and robot, run the episodes, print a summary; exit 3 after a latch."""
    from fdvla_gym.deploy import latch
    from fdvla_gym.deploy.client import DeployConnectionError, RemoteError
    from fdvla_gym.deploy.runtime import ObservationMismatchError, SafetyLatchedError

    if args.rearm:
        cleared = latch.rearm(args.robot)
        print(f"re-armed {', '.join(cleared)}" if cleared else "nothing was latched")
        return 0
    if not args.policy or not args.robot:
        raise ValueError("deploy needs --policy and --robot (or --rearm)")
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    held = latch.latch_for(args.robot)
    if held:
        print(f"error: {args.robot} is latched since {held.get('time')} ({held.get('kind')}: "
              f"{held.get('detail')}); check the robot, then run: fdvla-gym deploy --rearm "
              f"--robot {args.robot}", file=sys.stderr)  # fmt: skip
        return EXIT_LATCHED
    try:
        return _deploy(args)
    except (
        DeployConnectionError,
        SafetyLatchedError,
        RemoteError,
        ObservationMismatchError,
    ) as err:
        print(f"error: {_one_line(err)}", file=sys.stderr)
        return 2


def _one_line(err: BaseException) -> str:
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    return "; ".join(lines) or type(err).__name__


def _deploy(args: argparse.Namespace) -> int:
    from fdvla_gym.deploy import latch
    from fdvla_gym.deploy.runtime import DeployRuntime

    if args.record:
        from fdvla_gym.deploy.record import check_record_target

        check_record_target(args.record)  # refused before anything connects or moves
    seeds = _seeds(args)
    policy, obs_spec = resolve_policy(args)
    robot, max_steps = resolve_robot(args, obs_spec)
    if isinstance(policy, PrivilegedAgent):
        policy = policy.bind(robot)
    subscribers = []
    recorder = None
    if args.record:
        from fdvla_gym.deploy.record import EpisodeRecorder

        recorder = EpisodeRecorder(args.record, fps=int(round(args.rate)))
        subscribers.append(recorder)
    runtime = DeployRuntime(
        policy, robot, mode=args.mode, merge=args.merge, rate_hz=args.rate,
        realtime=not args.no_realtime, max_steps=max_steps, subscribers=subscribers,
        progress=not args.quiet, reconnect_timeout_s=args.reconnect_timeout,
        policy_timeout_s=args.policy_timeout,
    )  # fmt: skip
    try:
        runtime.run(seeds=seeds)
    finally:
        if getattr(robot, "latched", None) is not None:  # kept until `deploy --rearm`
            latch.persist(args.robot, robot.latched.kind, robot.latched.detail)
        runtime.close()
        if recorder is not None:
            recorder.close()
        robot.close()
        if hasattr(policy, "close"):
            policy.close()
        _print_summary(args, runtime.results, recorder)  # also when the run ended in an error
    latched = next((r.latched for r in runtime.results if r.latched), None)
    if latched:
        print(f"safety stop latched ({latched}); the robot stays stopped until: "
              f"fdvla-gym deploy --rearm --robot {args.robot}", file=sys.stderr)  # fmt: skip
        return EXIT_LATCHED
    return 0


def _seeds(args: argparse.Namespace) -> list[int]:
    """``--episodes`` seeds from ``--seed-start`` (default: the evaluation seeds), skipping those
    whose episode ``--record`` already holds complete (a re-run resumes after them)."""
    from fdvla_gym.rollout import EVAL_SEED_START

    start = args.seed_start if args.seed_start is not None else EVAL_SEED_START
    done: set[int] = set()
    if args.record:
        from fdvla_gym.deploy.record import recorded_seeds

        done = recorded_seeds(args.record)
    seeds, seed = [], start
    while len(seeds) < args.episodes:
        if seed not in done:
            seeds.append(seed)
        seed += 1
    skipped = sorted(s for s in done if start <= s < seeds[-1])
    if skipped:
        print(
            f"{args.record} already holds seed(s) {_span(skipped)}: running seed(s) {_span(seeds)}"
        )
    return seeds


def _span(seeds: list[int]) -> str:
    return str(seeds[0]) if len(seeds) == 1 else f"{seeds[0]}..{seeds[-1]} ({len(seeds)})"


def _print_summary(args: argparse.Namespace, results: list[Any], recorder: Any) -> None:
    from fdvla_gym.deploy.runtime import summarize

    summary = summarize(results)
    for ep in summary["per_episode"]:
        if ep["aborted"]:
            print(f"seed {ep['seed']}: aborted after {ep['steps']} steps ({ep['aborted']})")
            continue
        print(f"seed {ep['seed']}: {'success' if ep['success'] else 'failure'} in {ep['steps']} steps "
              f"(hold {ep['holds']}, dropped {ep['dropped']}, safety events {len(ep['safety_events'])})"
              + (f", latched {ep['latched']}" if ep["latched"] else ""))  # fmt: skip
    print(json.dumps({k: v for k, v in summary.items() if k != "per_episode"}), flush=True)
    if recorder is not None:
        print(f"recorded {len(recorder.saved)} episode(s) to {args.record}", flush=True)


class PrivilegedAgent:
    """A privileged agent (``agents.info(name).privileged``, the scripted experts) before it has
    an env: it reads simulator state, so it is built with the sim robot's env (:meth:`bind`)."""

    requires: frozenset[str] = frozenset()

    def __init__(self, name: str) -> None:
        self.name = name

    def bind(self, robot: Any) -> Any:
        """The agent, built on ``robot``'s simulator (a :class:`SafetyLayer` over a SimRobot)."""
        from fdvla_gym.agent_env import build_agent

        return build_agent(self.name, robot.robot.env)


def resolve_policy(args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    """``--policy`` -> (agent, RemoteAgent or :class:`PrivilegedAgent`, observation spec);
    a privileged agent binds to the sim later."""
    from fdvla_gym.agent_env import is_privileged
    from fdvla_gym.deploy.policy import observation_spec

    if args.policy.startswith(("ws://", "wss://")):
        from fdvla_gym.deploy.client import RemoteAgent

        tls = None
        if args.tls_ca:
            import ssl

            tls = ssl.create_default_context(cafile=args.tls_ca)
        remote = RemoteAgent(args.policy, api_key=api_key(args), ssl_context=tls)
        return remote, dict(remote.metadata["observation"])
    if is_privileged(args.policy):
        if not args.robot.startswith("sim:"):
            raise ValueError(
                f"the {args.policy!r} agent reads simulator state: use it with --robot sim:<Task>"
            )
        mode = "rgb" if args.record else "state"  # the expert needs no cameras; a dataset does
        obs = {"obs_mode": mode, "image_size": DEFAULT_IMAGE_SIZE, "force": False}
        return PrivilegedAgent(args.policy), obs
    from fdvla_gym.deploy.policy import agent_factory

    overrides = {"preset": args.preset} if args.preset else {}
    agent = agent_factory(args.policy, **overrides)()
    return agent, observation_spec(agent)


def resolve_robot(args: argparse.Namespace, obs_spec: dict[str, Any]) -> tuple[Any, int | None]:
    """``--robot`` -> (SafetyLayer-wrapped robot, per-episode step cap)."""
    from fdvla_gym.deploy.safety import SafetyLayer, SafetyLimits

    limits = SafetyLimits(surface_z=getattr(args, "surface_z", None))
    kind, _, target = args.robot.partition(":")
    if kind == "sim" and target:
        from fdvla_gym.deploy.robots.sim import SimRobot

        robot = SimRobot(
            target, obs_mode=obs_spec.get("obs_mode", "rgb"), image_size=int(obs_spec.get("image_size", 128)),
            force_sensor=args.force_sensor, max_episode_steps=args.max_steps,
            env_kwargs={"joint_torque": obs_spec.get("joint_torque", "ur5e")},
            observation_latency_s=args.observation_latency_ms / 1e3,
            action_delay_s=args.action_delay_ms / 1e3, frame_drop_prob=args.frame_drop,
        )  # fmt: skip
        return SafetyLayer(robot, limits), args.max_steps
    if kind == "ur5e" and target:
        return SafetyLayer(_ur5e(args, target, obs_spec), limits), _ur5e_steps(args)
    raise ValueError(f"--robot must be sim:<Task> or ur5e:<HOST>, got {args.robot!r}")


def _ur5e(args: argparse.Namespace, host: str, obs_spec: dict[str, Any]) -> Any:
    from fdvla_gym.deploy.robots.camera import OpenCVCamera
    from fdvla_gym.deploy.robots.ur5e import UR5eRTDERobot

    size = int(obs_spec.get("image_size", 128))
    cameras = {}
    for item in args.camera:
        name, sep, source = item.partition("=")
        if not sep:
            raise ValueError(f"--camera must be NAME=SOURCE, got {item!r}")
        cameras[name] = OpenCVCamera(int(source) if source.isdigit() else source, size)
    if obs_spec.get("obs_mode", "state") != "state" and not cameras:
        raise ValueError(
            "this policy needs camera images: pass --camera main=<dev> --camera wrist=<dev>"
        )
    robot = UR5eRTDERobot(
        host, cameras=cameras, instruction=_instruction(args.task),
        force_window=None if args.force_sensor == "none" else 24,
        state_names=obs_spec.get("state_names"),
    )  # fmt: skip
    robot.connect()
    return robot


def _ur5e_steps(args: argparse.Namespace) -> int:
    from fdvla_gym.envs.registration import MAX_EPISODE_STEPS, task_name_for

    return args.max_steps or MAX_EPISODE_STEPS[task_name_for(args.task)]


def _instruction(task: str) -> str:
    from fdvla_gym.agent_env import make_env

    env = make_env(task, obs_mode="state")
    try:
        return str(env.unwrapped.task.instruction)
    finally:
        env.close()
