"""Scripted-expert demonstration collection into a LeRobot v3.0 dataset.

Used by ``fdvla-gym collect --task InsertPlug --episodes 50 --out data/insert_plug
[--seed-start S] [--appearance ...] [--image-size ...]``.
"""

from __future__ import annotations

import contextlib
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fdvla_gym import spec
from fdvla_gym.agent_env import make_env
from fdvla_gym.data._io import INFO_PATH
from fdvla_gym.data.engine import (
    EXECUTED_ACTION_FEATURE,
    EXECUTED_BY_FEATURE,
    NOISY_PHASES,
    DARTPolicy,
    ShadowedPolicy,
    engine_features,
)
from fdvla_gym.data.errors import DatasetError
from fdvla_gym.data.writer import LeRobotV3Writer
from fdvla_gym.rollout import (
    DEMO_SEED_LIMIT,
    EpisodeResult,
    EpisodeStart,
    ExpertPolicy,
    Subscriber,
    Transition,
    run_episode,
)

ROBOT_TYPE = "ur5e"
# observation modes ``fdvla-gym collect`` offers (the recorder needs the cameras; pointcloud
# also stores DP3's point clouds)
COLLECT_OBS_MODES: tuple[str, ...] = ("rgb", "pointcloud")
# the value of a recording setting in a dataset written before the setting existed
SETTING_DEFAULTS: dict[str, Any] = {"teacher": "vision", "dart_contact_noise": 0.0}
# Steps an episode may take when the env has no TimeLimit of its own.
FALLBACK_MAX_STEPS = 2000


def resolve_task(task: str) -> tuple[str, str]:
    """``"InsertPlug" | "insert_plug" | "fdvla_gym/InsertPlug-v1"`` -> ``("InsertPlug", env id)``.

    Raises ``ValueError`` listing the valid names for an unknown task.
    """
    from fdvla_gym.envs.registration import env_id_for, task_name_for

    return task_name_for(task), env_id_for(task)


def default_features(
    image_size: int = spec.DEFAULT_IMAGE_SIZE,
    force_window: int | None = spec.DEFAULT_FORCE_WINDOW,
    *,
    cameras: tuple[str, ...] = spec.CAMERA_NAMES,
    include_force_true: bool = True,
    point_cloud_size: int | None = None,
) -> dict[str, dict[str, Any]]:
    """The writer features of a demo dataset (``force_window=None``: no force sensor)."""
    feats: dict[str, dict[str, Any]] = {}
    for cam in cameras:
        feats[f"observation.images.{cam}"] = {
            "dtype": "image",
            "shape": [image_size, image_size, 3],
        }
    feats[spec.STATE_FEATURE] = {
        "dtype": "float32",
        "shape": [spec.STATE_DIM],
        "names": list(spec.STATE_NAMES),
    }
    if force_window is not None:
        feats[spec.FORCE_FEATURE] = {"dtype": "float32", "shape": [force_window, 6]}
        if include_force_true:
            feats[spec.FORCE_TRUE_FEATURE] = {"dtype": "float32", "shape": [force_window, 6]}
    if point_cloud_size is not None:
        feats[spec.POINT_CLOUD_FEATURE] = {"dtype": "float32", "shape": [point_cloud_size, 3]}
    feats[spec.ACTION_FEATURE] = {
        "dtype": "float32",
        "shape": [spec.ACTION_DIM],
        "names": list(spec.ACTION_NAMES),
    }
    return feats


def features_from_observation(
    obs: Mapping[str, Any], info: Mapping[str, Any], *, record_depth: bool = False
) -> dict[str, dict[str, Any]]:
    """Writer features matching an env observation (and its reset ``info``).

    Depth maps ``(H, W)`` are stored as ``observation.depth.<cam>`` with shape ``(H, W, 1)`` so
    that their stats are one scalar per stat.
    """
    feats: dict[str, dict[str, Any]] = {}
    images = obs.get("images")
    if not isinstance(images, Mapping) or not images:
        raise ValueError(
            "the observation has no 'images' (collect needs obs_mode rgb/rgbd/pointcloud)"
        )
    cams = [c for c in spec.CAMERA_NAMES if c in images] + sorted(
        c for c in images if c not in spec.CAMERA_NAMES
    )
    for cam in cams:
        feats[f"observation.images.{cam}"] = {
            "dtype": "image",
            "shape": list(np.shape(images[cam])),
        }
    state = np.asarray(obs["state"])
    feats[spec.STATE_FEATURE] = {
        "dtype": "float32",
        "shape": list(state.shape),
        "names": list(spec.STATE_NAMES) if state.shape == (spec.STATE_DIM,) else None,
    }
    if "force" in obs:
        feats[spec.FORCE_FEATURE] = {"dtype": "float32", "shape": list(np.shape(obs["force"]))}
    if "force_true" in info:
        feats[spec.FORCE_TRUE_FEATURE] = {
            "dtype": "float32",
            "shape": list(np.shape(info["force_true"])),
        }
    if "point_cloud" in obs:
        feats[spec.POINT_CLOUD_FEATURE] = {
            "dtype": "float32",
            "shape": list(np.shape(obs["point_cloud"])),
        }
    if record_depth and isinstance(obs.get("depth"), Mapping):
        for cam, d in obs["depth"].items():
            feats[f"observation.depth.{cam}"] = {"dtype": "float32", "shape": [*np.shape(d), 1]}
    feats[spec.ACTION_FEATURE] = {
        "dtype": "float32",
        "shape": [spec.ACTION_DIM],
        "names": list(spec.ACTION_NAMES),
    }
    return feats


def frame_from_observation(
    obs: Mapping[str, Any],
    info: Mapping[str, Any],
    action: np.ndarray,
    features: Mapping[str, Any],
) -> dict[str, Any]:
    """The writer frame for ``obs`` (before the action), its ``info`` and ``action``."""
    frame: dict[str, Any] = {"task": str(obs["instruction"])}
    for key in features:
        if key.startswith("observation.images."):
            frame[key] = obs["images"][key.removeprefix("observation.images.")]
        elif key.startswith("observation.depth."):
            d = np.asarray(obs["depth"][key.removeprefix("observation.depth.")])
            frame[key] = d[..., None]
        elif key == spec.STATE_FEATURE:
            frame[key] = obs["state"]
        elif key == spec.FORCE_FEATURE:
            frame[key] = obs["force"]
        elif key == spec.FORCE_TRUE_FEATURE:
            if "force_true" not in info:
                raise KeyError("the env's info lacks 'force_true' on this step")
            frame[key] = info["force_true"]
        elif key == spec.POINT_CLOUD_FEATURE:
            frame[key] = obs["point_cloud"]
        elif key == spec.ACTION_FEATURE:
            frame[key] = action
    return frame


class DatasetRecorder(Subscriber):
    """Records each rollout's frames (observation before action ``t``, its info, action ``t``)
    into a LeRobot v3 dataset; :meth:`keep_if_success` saves or drops the episode."""

    def __init__(
        self, out: Path, record_depth: bool = False, engine: ShadowedPolicy | None = None
    ) -> None:
        self.out = out
        self.record_depth = record_depth
        # the data engine's executor: frames store its shadow expert's label as ``action`` and
        # what it executed as complementary_info.* (fdvla_gym.data.engine)
        self.engine = engine
        self.writer: LeRobotV3Writer | None = None
        self.state_names: list[str] | None = None

    def on_episode_start(self, start: EpisodeStart) -> None:
        if self.writer is None:  # the first observation decides the features
            features = features_from_observation(
                start.obs, start.info, record_depth=self.record_depth
            )
            if self.state_names is not None:
                features[spec.STATE_FEATURE]["names"] = list(self.state_names)
            if self.engine is not None:
                features.update(engine_features())
            self.writer = LeRobotV3Writer.open_or_create(
                self.out, spec.CONTROL_HZ, ROBOT_TYPE, features
            )
        self.writer.discard_episode()

    def on_step(self, step: Transition) -> None:
        action = np.asarray(step.action, dtype=np.float32)
        features = self.writer.user_features
        if self.engine is None:
            self.writer.add_frame(frame_from_observation(step.obs, step.info, action, features))
            return
        shadow = self.engine.last
        frame = frame_from_observation(step.obs, step.info, shadow.label, features)
        frame[EXECUTED_ACTION_FEATURE] = shadow.executed
        frame[EXECUTED_BY_FEATURE] = np.array([shadow.executed_by], dtype=np.int64)
        self.writer.add_frame(frame)

    def keep_if_success(self, result: EpisodeResult, keep_failures: bool = False) -> bool:
        """Save the buffered episode (with its seed and the engine's episode settings) if it
        succeeded or ``keep_failures``, else drop it. Returns whether it was saved."""
        if result.success or keep_failures:
            extra: dict[str, Any] = {"seed": result.seed}
            if self.engine is not None:
                extra.update(success=bool(result.success), **self.engine.episode_info)
            self.writer.save_episode(extra=extra)
            return True
        self.writer.discard_episode()
        self.writer.update_extra_info()
        return False

    def close(self) -> None:
        if self.writer is not None:
            self.writer.discard_episode()
            self.writer.close()


def _check_writable(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out} exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as e:
        raise PermissionError(f"--out {out} is not writable: {e}") from e


# long: the public entry's signature and documented arguments; the body is ~30 lines
def collect(
    task: str,
    episodes: int,
    out: str | Path,
    seed_start: int = 0,
    appearance: str = "default",
    image_size: int = spec.DEFAULT_IMAGE_SIZE,
    force_window: int | None = None,
    obs_mode: str = "rgb",
    max_attempts: int | None = None,
    progress: bool = True,
    *,
    force_sensor: str = "ur5e",
    joint_torque: str = "ur5e",
    record_depth: bool = False,
    env_factory: Callable[..., Any] | None = None,
    noise: float = 0.0,
    executor: Callable[[Any], ShadowedPolicy] | None = None,
    keep_failures: bool = False,
    teacher: str = "vision",
    contact_noise: float = 0.0,
) -> dict[str, Any]:
    """Record ``episodes`` successful scripted-expert episodes of ``task`` into ``out``.

    Args:
        task: ``"InsertPlug"``, ``"insert_plug"`` or ``"fdvla_gym/InsertPlug-v1"``.
        episodes: the number of episodes the dataset should hold. An existing dataset at
            ``out`` is resumed: only the missing episodes are recorded, with seeds continuing
            after the last one tried (``max(seed_start, stored next seed)``).
        out: dataset directory (created; must be empty or a dataset recorded by ``collect``).
        seed_start: first env seed of a new dataset. Episode ``k`` uses the next untried seed;
            failed episodes are dropped (and counted), each saved episode stores its seed in the
            episodes table column ``seed``.
        appearance, image_size, obs_mode, force_sensor, joint_torque: passed to ``gym.make``;
            both sensor profiles and the state names are recorded in ``meta/info.json``.
        force_window: passed to ``gym.make`` when given (default: the env's window).
        max_attempts: the most episodes tried in this call (default ``max(10, 3 * needed)``).
        progress: tqdm progress bar (episodes/s, success so far).
        record_depth: also store depth maps (``obs_mode`` rgbd / pointcloud) as
            ``observation.depth.<cam>`` ``(H, W, 1)``; the point cloud is stored whenever the
            observation has one (``obs_mode="pointcloud"``).
        env_factory: ``env_factory(env_id, **make_kwargs) -> env`` (default
            :func:`fdvla_gym.agent_env.make_env`, i.e. ``gym.make``).
        noise: DART (:class:`fdvla_gym.data.engine.DARTPolicy`): ``> 0`` executes, while the
            expert approaches, its action plus Gaussian noise on ``dx, dy, dz``, std drawn per episode from
            ``U(0, noise)`` (action units: 1.0 = the largest step, 15 mm), records the clean
            action as ``action`` and adds the engine's per-frame ``complementary_info.*``
            features. ``0`` (default): the expert alone, no extra features.
        executor: ``executor(env) -> ShadowedPolicy`` replaces the DART executor (DAgger's
            :class:`~fdvla_gym.data.engine.DAggerPolicy`; the dataset must be an engine one).
        teacher: who labels (:data:`fdvla_gym.spec.TEACHERS`): ``"vision"`` the force
            expert as the benchmark's reference row runs it, ``"exact"`` the same expert
            knowing the part's true pose (InsertPlug's socket; the other tasks' experts read no
            estimate, so their labels do not change). ``"exact"`` records through the engine
            (its per-frame features) even without ``noise``; stored in ``meta/info.json``.
        contact_noise: contact DART (:class:`~fdvla_gym.data.engine.DARTPolicy`): ``> 0``
            adds ``N(0, s_c^2)`` on ``dx, dy`` only, ``s_c ~ U(0, contact_noise)`` per episode,
            while the expert slides along the surface it presses (CleanWhiteboard's strokes;
            ``ValueError`` for a task without such a phase); stored in ``meta/info.json``.
        keep_failures: save failed episodes too (DAgger: the labels of a failed rollout teach
            the recovery); the episodes table's ``success`` column tells them apart.

    Frame ``t`` is the observation before action ``t``, action ``t`` and ``info["force_true"]``
    of that observation. ``fps = spec.CONTROL_HZ``.

    Returns a report dict (episodes saved / rejected, seeds, frames, rates, ``complete``).
    Raises ``ValueError`` (unknown task, bad counts), ``PermissionError`` (``out`` not writable),
    :class:`DatasetError` (``out`` is not a dataset, or one recorded with other settings).
    """
    name, env_id = resolve_task(task)
    episodes = _check_counts(episodes, max_attempts, seed_start)
    out = Path(out)
    if teacher not in spec.TEACHERS:
        raise ValueError(f"unknown teacher {teacher!r}; choose one of {list(spec.TEACHERS)}")
    _check_noise(noise)
    _check_noise(contact_noise, "contact_noise")
    created = not out.exists()
    _check_writable(out)
    settings = {"env_id": env_id, "appearance": appearance, "force_sensor": force_sensor,
                "joint_torque": joint_torque, "dart_noise": float(noise), "teacher": teacher,
                "dart_contact_noise": float(contact_noise)}  # fmt: skip
    existing_eps, next_seed = _resume_point(out, settings, int(seed_start))
    needed = max(0, episodes - existing_eps)
    report = _new_report(name, env_id, out, episodes, existing_eps)
    if needed == 0:
        return report
    make_kwargs = _make_kwargs(obs_mode, image_size, appearance, force_sensor, joint_torque,
                               force_window)  # fmt: skip
    t0 = time.perf_counter()
    env = (env_factory or make_env)(env_id, **make_kwargs)
    extra_info = {"env_id": env_id, "task": name, "appearance": appearance, "obs_mode": obs_mode,
                  "force_sensor": force_sensor, "joint_torque": joint_torque,
                  "dart_noise": float(noise), "dart_phases": list(NOISY_PHASES),
                  "teacher": teacher, "dart_contact_noise": float(contact_noise)}  # fmt: skip
    attempts = max(10, 3 * needed) if max_attempts is None else max_attempts
    if next_seed + attempts > DEMO_SEED_LIMIT:  # demonstrations never use an evaluation seed
        attempts = DEMO_SEED_LIMIT - next_seed
    exact = teacher == "exact"
    policy = (executor(env) if executor
              else DARTPolicy(env, noise, exact=exact, contact_noise=contact_noise)
              if noise or exact or contact_noise else ExpertPolicy(env))  # fmt: skip
    with _removed_if_left_empty(out, created):
        frames_stepped = _record(env, policy, out, report, needed, attempts, next_seed,
                                 extra_info, record_depth=record_depth, progress=progress,
                                 keep_failures=keep_failures)  # fmt: skip
    return _finish_report(report, episodes, frames_stepped, time.perf_counter() - t0)


@contextlib.contextmanager
def _removed_if_left_empty(out: Path, created: bool) -> Iterator[None]:
    """On an error, remove ``out`` again if this call created it and nothing was written to it
    (a recording refused before its first frame, e.g. contact noise on a task without sliding
    phases, leaves no empty dataset folder behind)."""
    try:
        yield
    except BaseException:
        if created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()
        raise


def _check_noise(noise: Any, name: str = "noise") -> None:
    if not np.isfinite(noise) or noise < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {noise!r}")


def _make_kwargs(
    obs_mode: str, image_size: int, appearance: str, force_sensor: str, joint_torque: str,
    force_window: int | None,
) -> dict[str, Any]:  # fmt: skip
    """The ``gym.make`` keywords of a recording env."""
    kwargs: dict[str, Any] = {"obs_mode": obs_mode, "image_size": image_size,
                              "appearance": appearance, "force_sensor": force_sensor}  # fmt: skip
    if joint_torque != "ur5e":  # the env's default; custom env factories need not know it
        kwargs["joint_torque"] = joint_torque
    if force_window is not None:
        kwargs["force_window"] = force_window
    return kwargs


def _check_counts(episodes: Any, max_attempts: int | None, seed_start: Any) -> int:
    """``episodes`` as an int; ValueError naming a bad count or a seed outside the demo range."""
    if int(episodes) != episodes or episodes < 0:
        raise ValueError(f"episodes must be a non-negative integer, got {episodes!r}")
    if max_attempts is not None and max_attempts < 0:
        raise ValueError(f"max_attempts must be >= 0, got {max_attempts}")
    if int(seed_start) != seed_start or not 0 <= seed_start < DEMO_SEED_LIMIT:
        raise ValueError(
            f"seed_start must be an integer in [0, {DEMO_SEED_LIMIT}) (evaluation seeds start at "
            f"{DEMO_SEED_LIMIT}), got {seed_start!r}"
        )
    return int(episodes)


def _resume_point(out: Path, settings: Mapping[str, Any], seed_start: int) -> tuple[int, int]:
    """``(episodes already in out, next seed to try)``; :class:`DatasetError` if ``out`` holds
    something else or a dataset recorded with other ``settings``."""
    if not any(out.iterdir()):
        return 0, seed_start
    from fdvla_gym.data.reader import LeRobotV3Dataset

    if not (out / INFO_PATH).is_file():
        raise DatasetError(
            f"--out {out} is not empty and is not a LeRobot dataset ({INFO_PATH} is missing)"
        )
    meta = LeRobotV3Dataset(out, load_data=False)
    # a dataset recorded before a setting existed was recorded with its default
    stored = {**SETTING_DEFAULTS, **(meta.info.get("fdvla_gym") or {})}
    seeds = [int(s) for s in meta.episodes["seed"]] if "seed" in meta.episodes else []
    clash = {k: (stored[k], v) for k, v in settings.items() if k in stored and stored[k] != v}
    if clash and meta.total_episodes:  # no episode yet (interrupted before one): nothing to mix
        raise DatasetError(
            f"{out} was recorded with other settings "
            + ", ".join(f"{k}={a!r} (requested {b!r})" for k, (a, b) in clash.items())
            + "; use another --out"
        )
    next_seed = max(int(stored.get("next_seed", 0)), max(seeds, default=-1) + 1, seed_start)
    return meta.total_episodes, next_seed


def _new_report(name: str, env_id: str, out: Path, episodes: int, existing: int) -> dict[str, Any]:
    return {
        "task": name,
        "env_id": env_id,
        "out": str(out),
        "episodes_requested": episodes,
        "episodes_before": existing,
        "episodes_saved": 0,
        "episodes_total": existing,
        "attempts": 0,
        "rejected": 0,
        "saved_seeds": [],
        "rejected_seeds": [],
        "frames_saved": 0,
        "success_rate": None,
        "elapsed_s": 0.0,
        "episodes_per_s": 0.0,
        "frames_per_s": 0.0,
        "complete": episodes <= existing,
    }


def _record(
    env: Any, policy: Any, out: Path, report: dict[str, Any], needed: int, max_attempts: int,
    seed: int, extra_info: Mapping[str, Any], *, record_depth: bool, progress: bool,
    keep_failures: bool = False,
) -> int:  # fmt: skip
    """Run ``policy`` (the expert or a data-engine executor) from ``seed`` on until ``needed`` are saved or ``max_attempts`` were
    tried, counting them in ``report``; closes ``env``. Returns the frames stepped."""
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    frames_stepped = 0
    engine = policy if isinstance(policy, ShadowedPolicy) else None
    recorder = DatasetRecorder(out, record_depth=record_depth, engine=engine)
    recorder.state_names = getattr(env.unwrapped, "state_names", None)
    state_names = list(getattr(env.unwrapped, "state_names", spec.STATE_NAMES))
    bar = tqdm(total=needed, unit="ep", desc=f"collect {report['task']}", disable=not progress)
    try:
        limit = getattr(getattr(env, "spec", None), "max_episode_steps", None) or FALLBACK_MAX_STEPS
        while report["episodes_saved"] < needed and report["attempts"] < max_attempts:
            report["attempts"] += 1
            result = run_episode(env, policy, seed, [recorder], max_steps=int(limit))
            frames_stepped += result.steps
            recorder.writer.extra_info.update(**extra_info, state_names=state_names,
                                              next_seed=seed + 1)  # fmt: skip
            saved = recorder.keep_if_success(result, keep_failures=keep_failures)
            report["episodes_saved" if saved else "rejected"] += 1
            report["saved_seeds" if saved else "rejected_seeds"].append(seed)
            report["frames_saved"] += result.steps if saved else 0
            bar.update(int(saved))
            seed += 1
            elapsed = time.perf_counter() - t0
            bar.set_postfix(
                success=f"{report['episodes_saved']}/{report['attempts']}",
                fps=f"{frames_stepped / max(elapsed, 1e-9):.1f}",
            )
    finally:
        bar.close()
        recorder.close()
        with contextlib.suppress(Exception):
            env.close()
    return frames_stepped


def _finish_report(
    report: dict[str, Any], episodes: int, frames_stepped: int, elapsed: float
) -> dict[str, Any]:
    report["episodes_total"] = report["episodes_before"] + report["episodes_saved"]
    report["success_rate"] = (
        report["episodes_saved"] / report["attempts"] if report["attempts"] else None
    )
    report["elapsed_s"] = elapsed
    report["episodes_per_s"] = report["episodes_saved"] / elapsed if elapsed > 0 else 0.0
    report["frames_per_s"] = frames_stepped / elapsed if elapsed > 0 else 0.0
    report["frames_stepped"] = frames_stepped
    report["complete"] = report["episodes_total"] >= episodes
    return report
