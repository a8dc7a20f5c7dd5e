"""The ``fdvla-gym`` command line: collect, train, eval, benchmark, check, and listings.

Every expected error (the library's error classes, lock conflicts, bad paths, bad numbers) ends
the command with one line on stderr and exit status 2, whether it happened in this process or in
an evaluation worker; ``--debug`` (or ``FDVLA_DEBUG=1``) shows the traceback instead.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from fdvla_gym.spec import (
    APPEARANCE_MODES,
    DEFAULT_IMAGE_SIZE,
    FORCE_SENSOR_PROFILES,
    JOINT_TORQUE_PROFILES,
    TASK_NAMES,
    TEACHERS,
)


def _cmd_envs(args: argparse.Namespace) -> int:
    from fdvla_gym import ENV_IDS

    for env_id in ENV_IDS:
        print(env_id)
    return 0


def _cmd_agents(args: argparse.Namespace) -> int:
    from fdvla_gym import agents

    for name, description in agents.describe().items():
        print(f"{name:20s} {description}")
    return 0


def _cmd_collect(args: argparse.Namespace) -> int:
    from fdvla_gym.data import collect
    from fdvla_gym.data.writer import check_not_locked

    check_not_locked(args.out)  # before the progress bar: a locked dataset is one error line

    report = collect(
        force_sensor=args.force_sensor,
        joint_torque=args.joint_torque,
        task=args.task,
        episodes=args.episodes,
        out=args.out,
        seed_start=args.seed_start,
        appearance=args.appearance,
        image_size=args.image_size,
        obs_mode=args.obs_mode,
        progress=not args.quiet,
        noise=args.noise,
        teacher=args.teacher,
        contact_noise=args.contact_noise,
    )
    print(json.dumps(report, indent=2, default=str))
    return 0


def parse_overrides(pairs: Sequence[str]) -> dict[str, Any]:
    """``--set`` pairs ``["key=json", ...]`` -> {key: value}; a value that is not JSON is kept as
    a string; ValueError naming a pair without ``=``."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"--set takes KEY=VALUE, got {pair!r}")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


def _cmd_dagger(args: argparse.Namespace) -> int:
    from fdvla_gym.train.dagger import dagger

    overrides = parse_overrides(args.set)
    state = dagger(args.agent, args.data, args.task, args.out, rounds=args.rounds,
                   episodes=args.episodes, beta=args.beta, beta_decay=args.beta_decay,
                   preset=args.preset, steps=args.steps, seed=args.seed, overrides=overrides,
                   progress=not args.quiet)  # fmt: skip
    print(json.dumps(state, indent=2, default=str))
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from fdvla_gym import agents
    from fdvla_gym.train import check_trainable

    if args.agent in agents.available("rl"):
        if not args.task:
            raise SystemExit(
                "error: --task is required to train an RL agent (e.g. --task PressButton)"
            )
        from fdvla_gym.agents.rl import train_rl

        out = args.out or f"outputs/train/{args.agent}_{args.task}"
        train_rl(
            args.agent,
            args.task,
            args.timesteps,
            out,
            seed=args.seed,
            progress=not args.quiet,
            overwrite=args.overwrite,
            **({"save_every": args.save_every} if args.save_every else {}),  # else train_rl's
        )
        print(f"saved {args.agent} checkpoint to {out}")
        return 0
    check_trainable(args.agent)
    if not args.data:
        raise SystemExit(
            f"error: --data is required to train {args.agent!r} (a dataset from 'fdvla-gym collect')"
        )
    from fdvla_gym.train import train_agent

    out = args.out or f"outputs/train/{args.agent}"
    result = train_agent(
        args.agent,
        args.data,
        preset=args.preset,
        steps=args.steps,
        out_dir=out,
        resume=args.resume,
        seed=args.seed,
        progress=not args.quiet,
        overwrite=args.overwrite,
        **{
            k: v
            for k in (
                "save_every",
                "keep_last",
                "keep_every",
                "batch_size",
                "lr",
                "per_sample_noise",
                "compile",
            )
            if (v := getattr(args, k)) is not None
        },
    )
    result.pop("agent", None)  # the live object; the checkpoint path says where it is
    if os.environ.get("RANK", "0") == "0":  # torchrun / accelerate launch: rank 0 reports
        print(json.dumps(result, indent=2, default=str))
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from fdvla_gym.evaluate import EVAL_SEED_START, evaluate

    report = evaluate(
        args.agent,
        args.task,
        episodes=args.episodes,
        seed_start=args.seed_start if args.seed_start is not None else EVAL_SEED_START,
        workers=args.workers,
        appearance=args.appearance,
        force_sensor=args.force_sensor,
        joint_torque=args.joint_torque,
        image_size=args.image_size,
        videos=args.videos,
        out=args.out,
        force_tracking_episodes=args.force_tracking,
        backend=args.backend,
        ray=_ray_options(args),
        agent_overrides=parse_overrides(args.set) or None,
    )
    low, high = report["wilson_95"]
    print(
        f"{report['agent']} on {report['task']} ({args.appearance}, force_sensor={args.force_sensor}): "
        f"{report['successes']}/{report['episodes']} = {report['success_rate']:.1%} "
        f"(95% CI {low:.1%}-{high:.1%})"
    )
    if "force_tracking" in report:
        ft = report["force_tracking"]
        print(f"force token tracking: cos(f_pF, f_aF) mean {ft['cosine_mean']:.3f}, "
              f"linear read-out R^2 of the force {ft['readout_r2_force_mean']} (from f_aF "
              f"{ft.get('readout_r2_actual_force_mean')}, from the state "
              f"{ft.get('readout_r2_state_force_mean')})")  # fmt: skip
    if args.out:
        print(f"wrote {args.out}/eval.json")
    return 0


def _cmd_benchmark(args: argparse.Namespace) -> int:
    from fdvla_gym.benchmark import run_benchmark

    summary = run_benchmark(
        preset=args.preset,
        out=args.out,
        tasks=args.tasks,
        agents=args.agents,
        progress=not args.quiet,
        report_only=args.report_only,
        jobs=args.jobs,
        backend=args.backend,
        ray=_ray_options(args),
    )
    if summary["failures"]:
        print(f"{len(summary['failures'])} benchmark job(s) failed (the others' cells are kept; "
              f"re-run to retry): {summary['failures'][0]['job']}: "
              f"{summary['failures'][0]['error']}", file=sys.stderr)  # fmt: skip
        return 1
    return 0


def _ray_options(args: argparse.Namespace) -> Any:
    """The ``--backend ray`` options given (``None``: none given)."""
    from fdvla_gym._ray import RayOptions

    given = {k: getattr(args, k, None) for k in ("address", "storage", "gpus_per_training")}
    given = {k: v for k, v in given.items() if v is not None}
    return RayOptions(**given) if given or args.backend == "ray" else None


def _add_backend(p: argparse.ArgumentParser, what: str, benchmark: bool = False) -> None:
    from fdvla_gym._ray import BACKENDS, INSTALL_HINT

    p.add_argument("--backend", default="local", choices=BACKENDS,
                   help=f"local: this machine's processes; ray: {what} as Ray tasks on a cluster "
                   f"({INSTALL_HINT})")  # fmt: skip
    p.add_argument("--address", default=None, metavar="auto|ray://HOST:PORT",
                   help="--backend ray: the cluster to join (default: start a local one)")  # fmt: skip
    if benchmark:
        p.add_argument("--storage", default=None, metavar="PATH",
                       help="--backend ray: a directory every node sees, for demos, checkpoints "
                       "and cells (default: --out)")  # fmt: skip
        p.add_argument("--gpus-per-training", type=_non_negative_float, default=None, metavar="N",
                       help="--backend ray: GPUs each training task requests (default 0: 1 CPU)")  # fmt: skip


def _non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _cmd_check(args: argparse.Namespace) -> int:
    from fdvla_gym.data.check import check_dataset

    report = check_dataset(args.dataset)
    for problem in report["problems"]:
        print(problem)
    n = len(report["problems"])
    if n:
        print(f"error: dataset {args.dataset} has {n} problem(s), listed above", file=sys.stderr)
        return 1
    print(f"{args.dataset}: {report['episodes']} episodes, {report['frames']} frames, "
          f"{report['images_checked']} images decoded, no problems")  # fmt: skip
    return 0


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line on stderr (exit status 2); ``--debug`` on every (sub)command."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        if self.add_help:  # not on argparse's parent parsers
            self.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                              help="show the full traceback of an error (also: FDVLA_DEBUG=1)")  # fmt: skip

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _int_at_least(low: int) -> Callable[[str], int]:
    """An argparse ``type``: an integer >= ``low``, else a one-line usage error."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    parse.__name__ = f"integer >= {low}"
    return parse


POSITIVE = _int_at_least(1)
NON_NEGATIVE = _int_at_least(0)


def _unit_float(text: str) -> float:
    """An argparse ``type``: a finite float in [0, 1], else a one-line usage error."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.0 <= value <= 1.0:  # also refuses nan
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text}")
    return value


_unit_float.__name__ = "number in [0, 1]"
UNIT_FLOAT = _unit_float


class TableChoices(Sequence[str]):
    """argparse ``choices`` read from a table the first time they are needed (a value to check,
    a usage error, ``--help``), so that building the parser imports no heavy module.

    Give the argument a ``metavar``: argparse formats choices without one when it is added.
    """

    def __init__(self, load: Callable[[], Iterable[str]]) -> None:
        self._load = load
        self._names: tuple[str, ...] | None = None

    def _table(self) -> tuple[str, ...]:
        if self._names is None:
            self._names = tuple(self._load())
        return self._names

    def __getitem__(self, index: int) -> str:  # type: ignore[override]
        return self._table()[index]

    def __len__(self) -> int:
        return len(self._table())

    def __contains__(self, value: object) -> bool:
        return value in self._table()

    def __iter__(self) -> Iterator[str]:
        return iter(self._table())


def _training_presets() -> Iterable[str]:
    from fdvla_gym.train import PRESETS

    return PRESETS


def _benchmark_presets() -> Iterable[str]:
    from fdvla_gym.benchmark.protocol import PRESETS

    return PRESETS


def _collect_obs_modes() -> Iterable[str]:
    from fdvla_gym.data.collect import COLLECT_OBS_MODES

    return COLLECT_OBS_MODES


TASK_HELP = "one of " + ", ".join(TASK_NAMES) + " (or its env id / snake_case name)"


def build_parser() -> argparse.ArgumentParser:
    """The ``fdvla-gym`` parser; every choice list comes from its table."""
    parser = _Parser(
        prog="fdvla-gym",
        description="Force-aware VLA environments and agents (FD-VLA) in PyBullet.",
    )
    parser.set_defaults(debug=False)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("envs", help="list the registered environment ids")
    p.set_defaults(func=_cmd_envs)
    p = sub.add_parser("agents", help="list the registered agents")
    p.set_defaults(func=_cmd_agents)
    for add in (_add_collect, _add_dagger, _add_train, _add_eval, _add_benchmark, _add_check):
        add(sub)

    from fdvla_gym.deploy.cli import add_deploy_commands

    add_deploy_commands(sub)  # serve, deploy
    return parser


def _add_collect(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("collect", help="record scripted-expert demos as a LeRobot v3 dataset")
    p.add_argument("--task", required=True, help=TASK_HELP)
    p.add_argument("--episodes", type=NON_NEGATIVE, default=50, help="successful episodes to keep")
    p.add_argument("--out", required=True, help="dataset directory (resumed if it exists)")
    p.add_argument("--seed-start", type=NON_NEGATIVE, default=0)
    p.add_argument("--appearance", default="default", choices=APPEARANCE_MODES)
    p.add_argument("--force-sensor", default="ur5e", choices=FORCE_SENSOR_PROFILES,
                   help="none: a force-free dataset (no observation.force)")  # fmt: skip
    p.add_argument("--joint-torque", default="ur5e", choices=JOINT_TORQUE_PROFILES,
                   help="joint torques in the state: ur5e estimate, ideal, none (no entries)")  # fmt: skip
    p.add_argument("--image-size", type=POSITIVE, default=DEFAULT_IMAGE_SIZE)
    p.add_argument("--obs-mode", default="rgb", choices=TableChoices(_collect_obs_modes),
                   metavar="MODE", help="%(choices)s; pointcloud also stores DP3's point clouds")  # fmt: skip
    p.add_argument("--noise", type=UNIT_FLOAT, default=0.0,
                   help="DART: while the expert approaches, execute its action plus N(0, s^2) on "
                        "dx, dy, dz with s ~ U(0, NOISE) per episode (action units, 1.0 = 15 mm "
                        "per step) and record the clean action (default 0: the expert alone)")  # fmt: skip
    p.add_argument("--contact-noise", type=UNIT_FLOAT, default=0.0, metavar="S",
                   help="contact DART: while the expert slides along the surface it presses "
                        "(CleanWhiteboard's strokes), N(0, s^2) on dx, dy only, s ~ U(0, S) per "
                        "episode (default 0: none)")  # fmt: skip
    p.add_argument("--teacher", default="vision", choices=TEACHERS,
                   help="who labels: vision (default) the force expert with its camera-grade "
                        "estimate of the part, as the benchmark's reference row; exact the same "
                        "expert knowing the part's true pose (InsertPlug's socket)")  # fmt: skip
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_collect)


def _add_dagger(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dagger", help="DAgger rounds with the force expert labelling in shadow")
    p.add_argument("--agent", required=True, help="the first learner: a checkpoint or training run")
    p.add_argument("--data", required=True, help="the demos: a 'collect --noise' dataset (copied)")
    p.add_argument("--task", required=True, help=TASK_HELP)
    p.add_argument("--out", required=True, help="run directory (resumed if it exists)")
    p.add_argument("--rounds", type=POSITIVE, default=3)
    p.add_argument("--episodes", type=POSITIVE, default=20, help="learner episodes per round")
    p.add_argument("--beta", type=UNIT_FLOAT, default=0.5,
                   help="round 1's per-step chance that the expert executes (default 0.5)")  # fmt: skip
    p.add_argument("--beta-decay", type=UNIT_FLOAT, default=0.5, help="beta_k = beta * decay^(k-1)")
    p.add_argument("--preset", default="cpu", choices=TableChoices(_training_presets),
                   metavar="PRESET", help="training preset of every round: %(choices)s")  # fmt: skip
    p.add_argument("--steps", type=POSITIVE, default=None, help="optimizer steps per round")
    p.add_argument("--seed", type=NON_NEGATIVE, default=0, help="training seed of every round")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="agent config / training overrides of every round (JSON values)")  # fmt: skip
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_dagger)


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train", help="train an agent on demos (imitation agents) or by RL (the rl agents)"
    )
    p.add_argument("--agent", required=True)
    p.add_argument("--data", help="dataset directory (for imitation agents)")
    p.add_argument("--task", help="task for RL agents: " + TASK_HELP)
    p.add_argument("--preset", default="cpu", choices=TableChoices(_training_presets),
                   metavar="PRESET", help="training preset: %(choices)s (default %(default)s)")  # fmt: skip
    p.add_argument(
        "--steps", type=POSITIVE, default=None, help="optimizer steps (default: the preset's)"
    )
    p.add_argument("--batch-size", type=POSITIVE, default=None, metavar="B",
                   help="samples per step and process (default: the preset's); the effective "
                   "batch is B x the processes of torchrun / accelerate launch")  # fmt: skip
    p.add_argument("--lr", type=float, default=None,
                   help="peak learning rate (default: the agent's preset), used as given for "
                   "any number of processes")  # fmt: skip
    p.add_argument("--per-sample-noise", action="store_true", default=None,
                   help="draw each sample's training noise from its stream position (on by "
                   "itself with several processes; a one-process run with it matches them)")  # fmt: skip
    p.add_argument("--compile", action="store_true", default=None,
                   help="torch.compile the VLA agents' training forward: ~1.3x faster steps at "
                   "the cpu preset after ~30 s of compiling; the same losses up to float "
                   "rounding, so not bitwise equal to a run without it")  # fmt: skip
    p.add_argument("--timesteps", type=POSITIVE, default=20_000, help="env steps for RL agents")
    p.add_argument(
        "--save-every",
        type=POSITIVE,
        default=None,
        help="imitation agents: checkpoint every N optimizer steps (default: the preset's); "
        "RL agents: rewrite the checkpoint every N timesteps (default 5000; it is also saved "
        "on Ctrl-C)",
    )
    p.add_argument("--out", help="checkpoint directory")
    p.add_argument(
        "--resume", action="store_true", help="continue from the last checkpoint in --out"
    )
    p.add_argument("--overwrite", action="store_true",
                   help="replace the training run already in --out (default: refuse)")  # fmt: skip
    p.add_argument("--keep-last", type=POSITIVE, default=None, metavar="N",
                   help="keep the last N checkpoints (default: the preset's)")  # fmt: skip
    p.add_argument("--keep-every", type=NON_NEGATIVE, default=None, metavar="M",
                   help="also keep every checkpoint whose step is a multiple of M (0: none)")  # fmt: skip
    p.add_argument("--seed", type=NON_NEGATIVE, default=0)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_train)


def _add_eval(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval", help="success rate with a 95%% Wilson interval on fixed evaluation seeds"
    )
    p.add_argument("--agent", required=True, help="checkpoint directory or agent name")
    p.add_argument("--task", required=True, help=TASK_HELP)
    p.add_argument("--episodes", type=POSITIVE, default=30)
    p.add_argument("--seed-start", type=NON_NEGATIVE, default=None)
    p.add_argument("--workers", type=POSITIVE, default=1)
    p.add_argument("--appearance", default="default", choices=APPEARANCE_MODES)
    p.add_argument("--force-sensor", default="ur5e", choices=FORCE_SENSOR_PROFILES)
    p.add_argument("--joint-torque", default=None, choices=JOINT_TORQUE_PROFILES,
                   help="default: what the agent was trained on (none if its state has no torques)")  # fmt: skip
    p.add_argument("--image-size", type=POSITIVE, default=None,
                   help="camera size (default: the agent's); recorded in eval.json")  # fmt: skip
    p.add_argument(
        "--videos", type=NON_NEGATIVE, default=0, help="record the first N episodes as MP4"
    )
    p.add_argument("--out", default=None, help="directory for eval.json (and videos/)")
    p.add_argument("--force-tracking", type=NON_NEGATIVE, default=0, metavar="N",
                   help="force-distilling agents: N extra rollouts comparing predicted and real force tokens")  # fmt: skip
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="acting settings over a checkpoint's (JSON values; VLA agents: "
                   "n_action_steps, num_steps, sample_noise_scale, sample_noise, "
                   "temporal_ensemble_coeff), or config overrides of an agent name")  # fmt: skip
    _add_backend(p, "episodes (--workers shards)")
    p.set_defaults(func=_cmd_eval)


def _add_benchmark(sub: argparse._SubParsersAction) -> None:
    from fdvla_gym.benchmark.runner import AGENT_GROUPS, DEFAULT_AGENTS

    p = sub.add_parser(
        "benchmark", help="the paper's comparison: demos, training, evaluation, tables"
    )
    p.add_argument("--preset", default=None, choices=TableChoices(_benchmark_presets),
                   metavar="PRESET",
                   help="%(choices)s; default: the cpu preset's reference rows only (minutes); "
                   "--preset cpu runs every agent")  # fmt: skip
    p.add_argument("--out", default="results")
    p.add_argument("--tasks", nargs="*", default=None, help="default: " + " ".join(TASK_NAMES))
    p.add_argument("--agents", nargs="*", default=None,
                   help=f"agent names or groups: {', '.join(AGENT_GROUPS)} (default: all; "
                   f"without --preset: {' '.join(DEFAULT_AGENTS)})")  # fmt: skip
    p.add_argument("--jobs", type=POSITIVE, default=1,
                   help="cells in N processes (one torch thread each); 2 on a 2-core machine")  # fmt: skip
    p.add_argument(
        "--report-only",
        action="store_true",
        help="write the tables from finished cells; run nothing",
    )
    _add_backend(p, "every cell (trainings before their evaluations)", benchmark=True)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_benchmark)


def _add_check(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "check", help="decode every frame of a dataset and report every problem at once"
    )
    p.add_argument("dataset", help="dataset directory (from 'fdvla-gym collect')")
    p.set_defaults(func=_cmd_check)


def _expected_errors() -> tuple[type[BaseException], ...]:
    """The errors a user can cause (bad inputs, paths, locks); anything else is a bug."""
    from fdvla_gym._ray import MissingExtraError
    from fdvla_gym.agents.base import MissingObservationKeyError
    from fdvla_gym.data.errors import DatasetLockedError

    return (ValueError, OSError, MissingObservationKeyError, DatasetLockedError, BrokenProcessPool,
            MissingExtraError)  # fmt: skip


def one_line(err: BaseException) -> str:
    """An exception as one line: its message with line breaks joined by '; '."""
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    return "; ".join(lines) or type(err).__name__


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    from fdvla_gym.agent_env import import_pybullet_quietly

    args = build_parser().parse_args(argv)
    import_pybullet_quietly()  # its banner on stderr is not an error line
    debug = bool(getattr(args, "debug", False)) or os.environ.get("FDVLA_DEBUG", "") not in (
        "",
        "0",
    )
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        if debug:
            raise
        print("interrupted; everything saved so far is kept", file=sys.stderr)
        return 130
    except _expected_errors() as err:
        if debug:
            raise
        print(f"error: {one_line(err)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
