"""DAgger with the scripted force expert in shadow: ``fdvla-gym dagger``.

    fdvla-gym dagger --agent outputs/train/smolvla --data data/pb64_dart --task PressButton \\
        --rounds 3 --episodes 20 --out outputs/dagger/smolvla_pb

Round ``k`` (1..K): the learner (``--agent`` for round 1, round ``k-1``'s training after) drives
the arm, the expert takes over a step with probability ``beta_k = beta * beta_decay**(k-1)``,
and the shadow expert's action on every state the rollout reaches is the label
(:class:`~fdvla_gym.data.engine.DAggerPolicy`). The episodes, failed ones included, are appended
to ``<out>/data`` (a copy of ``--data``, made once, so the demos are never changed; each episode
stores its ``dagger_round`` and ``beta``), then a fresh agent of the learner's kind is trained on
the whole aggregate into ``<out>/round_<k>`` with the same preset, seed and config overrides.

Resumable like ``collect`` and ``train``: a round's episodes already recorded are not recorded
again, a round's finished training is not repeated, an interrupted one resumes from its last
checkpoint. ``<out>/dagger.json`` holds each round's collection report and training summary.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from fdvla_gym.data.engine import EXECUTED_BY_FEATURE, DAggerPolicy
from fdvla_gym.data.errors import DatasetError

STATE_FILE = "dagger.json"
DATA_DIR = "data"


def round_dir(out: Path, k: int) -> Path:
    return out / f"round_{k}"


def dagger(
    agent: str,
    data: str | Path,
    task: str,
    out: str | Path,
    rounds: int = 3,
    episodes: int = 20,
    beta: float = 0.5,
    beta_decay: float = 0.5,
    preset: str = "cpu",
    steps: int | None = None,
    seed: int = 0,
    overrides: Mapping[str, Any] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run (or resume) ``rounds`` DAgger rounds; returns the ``dagger.json`` record.

    ``agent``: the round-0 learner (a checkpoint or training run directory); ``data``: the
    demos, a data-engine dataset (``fdvla-gym collect --noise``); ``overrides``: agent config
    and training fields passed to :func:`fdvla_gym.train.train_agent` every round.
    """
    from fdvla_gym.agent_env import build_agent
    from fdvla_gym.envs.registration import task_name_for

    if rounds < 1 or episodes < 1:
        raise ValueError(f"rounds and episodes must be >= 1, got {rounds} and {episodes}")
    task = task_name_for(task)
    out = Path(out)
    if not (out / DATA_DIR).exists():
        _check_engine_dataset(Path(data))
    first = build_agent(agent)  # an unknown learner is refused before the demos are copied
    aggregate = _aggregate(Path(data), out / DATA_DIR)
    state = _load_state(out)
    learner = agent
    for k in range(1, rounds + 1):
        beta_k = beta * beta_decay ** (k - 1)
        record = state["rounds"].setdefault(str(k), {"beta": beta_k})
        record["collect"] = _collect_round(first if k == 1 else learner, task, aggregate, k,
                                           episodes, beta_k, progress)  # fmt: skip
        _save_state(out, state)
        record["train"] = _train_round(learner, aggregate, round_dir(out, k), preset, steps,
                                       seed, dict(overrides or {}))  # fmt: skip
        _save_state(out, state)
        learner = str(round_dir(out, k))
    state["last_round"] = learner
    _save_state(out, state)
    return state


def _check_engine_dataset(data: Path) -> None:
    """DatasetError unless ``data`` is a readable data-engine dataset."""
    from fdvla_gym.data.reader import LeRobotV3Dataset

    meta = LeRobotV3Dataset(data, load_data=False)
    if EXECUTED_BY_FEATURE not in meta.features:
        raise DatasetError(
            f"{data} is not a data-engine dataset (no {EXECUTED_BY_FEATURE}); record the "
            "demos with 'fdvla-gym collect --noise N' (N > 0)"
        )


def _aggregate(data: Path, target: Path) -> Path:
    """The aggregate dataset: ``data`` copied once to ``target`` (an engine dataset)."""
    if not target.exists():
        _check_engine_dataset(data)
        tmp = target.with_name(target.name + ".partial")
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(data, tmp)
        tmp.rename(target)  # a copy interrupted half-way is never mistaken for the aggregate
    return target


def _collect_round(
    learner: Any, task: str, aggregate: Path, k: int, episodes: int, beta: float, progress: bool
) -> dict[str, Any]:
    """Record the round's missing episodes into ``aggregate``; the collection report.
    ``learner``: a run directory or name, or the agent already built from one."""
    from fdvla_gym.agent_env import build_agent
    from fdvla_gym.data.collect import collect
    from fdvla_gym.data.reader import LeRobotV3Dataset

    meta = LeRobotV3Dataset(aggregate, load_data=False)
    done = 0
    if "dagger_round" in meta.episodes:
        done = int((meta.episodes["dagger_round"].fillna(0) == k).sum())
    if done >= episodes:
        return {"episodes": done, "complete": True}
    stored = dict(meta.info.get("fdvla_gym") or {})
    policy_agent = build_agent(learner) if isinstance(learner, str) else learner

    exact = stored.get("teacher", "vision") == "exact"  # the demos' labeller labels every round

    def executor(env: Any) -> DAggerPolicy:
        return DAggerPolicy(env, policy_agent, beta, tags={"dagger_round": k}, exact=exact)

    shape = meta.features["observation.images." + _first_camera(meta.features)]["shape"]
    report = collect(task, meta.total_episodes + episodes - done, aggregate, image_size=int(shape[0]),
                     obs_mode=stored.get("obs_mode", "rgb"), progress=progress,
                     force_sensor=stored.get("force_sensor", "ur5e"),
                     joint_torque=stored.get("joint_torque", "ur5e"),
                     noise=float(stored.get("dart_noise", 0.0)), executor=executor,
                     contact_noise=float(stored.get("dart_contact_noise", 0.0)),
                     teacher=stored.get("teacher", "vision"),
                     keep_failures=True)  # fmt: skip
    return {"episodes": done + report["episodes_saved"], "seeds": report["saved_seeds"],
            "learner_success": report["success_rate"], "complete": report["complete"]}  # fmt: skip


def _first_camera(features: Mapping[str, Any]) -> str:
    return next(k for k in features if k.startswith("observation.images.")).split(".")[-1]


def _train_round(
    learner: str, aggregate: Path, run: Path, preset: str, steps: int | None, seed: int,
    overrides: dict[str, Any],
) -> dict[str, Any]:  # fmt: skip
    """Train the round's agent (resume an interrupted run, skip a finished one)."""
    from fdvla_gym.agent_env import build_agent
    from fdvla_gym.train import train_agent
    from fdvla_gym.train.layout import latest_checkpoint

    done = run / "dagger_train.json"
    if done.is_file():
        return json.loads(done.read_text())
    name = build_agent(learner).name
    result = train_agent(name, aggregate, preset=preset, steps=steps, out_dir=run,
                         resume=latest_checkpoint(run) is not None, seed=seed, progress=False,
                         **overrides)  # fmt: skip
    summary = {"agent": name, "step": result["step"], "elapsed_s": result["elapsed_s"]}
    done.write_text(json.dumps(summary, indent=2))
    return summary


def _load_state(out: Path) -> dict[str, Any]:
    path = out / STATE_FILE
    if path.is_file():
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise DatasetError(
                f"{path} is not valid JSON ({err}); remove it to start over"
            ) from err
    return {"rounds": {}}


def _save_state(out: Path, state: Mapping[str, Any]) -> None:
    from fdvla_gym._fs import atomic_write_text

    atomic_write_text(out / STATE_FILE, json.dumps(state, indent=2, default=str))
