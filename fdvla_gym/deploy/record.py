"""Record deployed episodes as a LeRobot v3 dataset (through ``fdvla_gym.data``'s writer).

Per frame: the observation the policy saw (``observation.images.*``, ``observation.state``,
``observation.force`` when sensed), ``action`` (what the robot was sent, after the safety layer),
and deploy columns::

    action.raw            (7,)  the executor's action before the safety layer (hold = hold)
    deploy.latency_ms     (3,)  [inference round trip (-1: no reply this tick), loop time,
                                 observation age]
    deploy.flags          (2,)  [1 if hold-still, actions dropped as past due this tick]
    deploy.safety         (K,)  per safety event kind (fdvla_gym.deploy.safety.EVENT_KINDS),
                                how many fired this tick

Per episode (extra columns of the episodes table): ``seed``, ``success``, ``latched``,
``safety_events`` (a JSON list of ``{kind, time, latched, detail}``), ``aborted`` and
``abort_reason`` (an episode cut short by Ctrl-C, a server error or a crash is kept, marked). Deployments can be
replayed and used as training data like any collected demo set.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from fdvla_gym import spec
from fdvla_gym.deploy.runtime import EpisodeResult, StepRecord
from fdvla_gym.deploy.safety import EVENT_KINDS

DEPLOY_FEATURES: dict[str, dict[str, Any]] = {
    "action.raw": {"dtype": "float32", "shape": [spec.ACTION_DIM], "names": list(spec.ACTION_NAMES)},
    "deploy.latency_ms": {"dtype": "float32", "shape": [3], "names": ["inference_rtt", "loop", "observation_age"]},
    "deploy.flags": {"dtype": "float32", "shape": [2], "names": ["hold", "dropped"]},
    "deploy.safety": {"dtype": "float32", "shape": [len(EVENT_KINDS)], "names": list(EVENT_KINDS)},
}  # fmt: skip


def observation_features(obs: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Writer features for an observation (with or without cameras) plus the deploy columns."""
    from fdvla_gym.data.collect import features_from_observation

    if obs.get("images"):
        feats = features_from_observation(obs, {})
    else:
        state = np.asarray(obs["state"])
        names = list(spec.STATE_NAMES) if state.shape == (len(spec.STATE_NAMES),) else None
        feats = {
            spec.STATE_FEATURE: {"dtype": "float32", "shape": list(state.shape), "names": names}
        }
        if "force" in obs:
            feats[spec.FORCE_FEATURE] = {"dtype": "float32", "shape": list(np.shape(obs["force"]))}
        feats[spec.ACTION_FEATURE] = {
            "dtype": "float32", "shape": [spec.ACTION_DIM], "names": list(spec.ACTION_NAMES),
        }  # fmt: skip
    return {**feats, **DEPLOY_FEATURES}


def check_record_target(root: str | Path) -> None:
    """Refuse (``DatasetError``, naming ``--record``) a target that cannot take deploy episodes:
    a file, a non-empty directory that is not a dataset, a dataset another process writes."""
    from fdvla_gym.data._io import INFO_PATH
    from fdvla_gym.data.errors import DatasetError, DatasetLockedError
    from fdvla_gym.data.writer import check_not_locked

    root = Path(root)
    if root.exists() and not root.is_dir():
        raise DatasetError(f"--record {root} is a file, not a dataset directory")
    if root.is_dir() and any(root.iterdir()) and not (root / INFO_PATH).is_file():
        raise DatasetError(
            f"--record {root} is not empty and is not a LeRobot dataset; pass a new directory "
            "or an earlier --record dataset to append to"
        )
    try:
        check_not_locked(root)
    except DatasetLockedError as err:
        raise DatasetLockedError(
            f"--record {root} is being written by another process (another deploy or collect "
            "holds its lock); wait for it to finish or pass another --record"
        ) from err


def recorded_seeds(root: str | Path) -> set[int]:
    """Seeds of the complete (not aborted) episodes a deploy dataset at ``root`` holds."""
    from fdvla_gym.data._io import INFO_PATH
    from fdvla_gym.data.reader import LeRobotV3Dataset

    if not (Path(root) / INFO_PATH).is_file():
        return set()
    episodes = LeRobotV3Dataset(root, load_data=False).episodes
    if "seed" not in episodes:
        return set()
    if "aborted" in episodes:  # an aborted episode's seed runs again
        episodes = episodes[~episodes["aborted"].fillna(False).astype(bool)]
    return {int(s) for s in episodes["seed"] if s >= 0}


class EpisodeRecorder:
    """Runtime subscriber writing each finished episode to ``root`` (created or appended)."""

    def __init__(
        self, root: str | Path, fps: int = spec.CONTROL_HZ, robot_type: str = "ur5e"
    ) -> None:
        from fdvla_gym.data import writer  # noqa: F401  (import the parquet stack now, not mid-episode)

        self.root, self.fps, self.robot_type = Path(root), int(fps), robot_type
        self.writer: Any = None
        self.features: dict[str, dict[str, Any]] | None = None
        self.saved: list[int] = []

    def on_episode_start(self, info: dict[str, Any]) -> None:
        if self.writer is not None:
            self.writer.discard_episode()

    def before_first_action(self, obs: dict[str, Any]) -> None:
        """Open the dataset from the first observation, before the robot moves, so that a
        dataset that cannot take these episodes (other features, fps) is refused up front."""
        from fdvla_gym.data.writer import LeRobotV3Writer

        if self.writer is None:
            self.features = observation_features(obs)
            self.writer = LeRobotV3Writer.open_or_create(
                self.root, self.fps, self.robot_type, self.features
            )

    def on_step(self, record: StepRecord) -> None:
        from fdvla_gym.data.collect import frame_from_observation

        if self.writer is None:
            self.before_first_action(record.obs)
        base = {k: v for k, v in self.features.items() if k not in DEPLOY_FEATURES}
        frame = frame_from_observation(record.obs, {}, record.sent_action, base)
        frame["action.raw"] = record.raw_action
        rtt = -1.0 if record.inference_ms is None else record.inference_ms
        frame["deploy.latency_ms"] = np.array(
            [rtt, record.loop_ms, record.observation_age_ms], np.float32
        )
        frame["deploy.flags"] = np.array([record.source == "hold", record.dropped], np.float32)
        counts = np.zeros(len(EVENT_KINDS), np.float32)
        for event in record.events:
            counts[EVENT_KINDS.index(event.kind)] += 1
        frame["deploy.safety"] = counts
        self.writer.add_frame(frame)

    def on_episode_end(self, result: EpisodeResult) -> None:
        if self.writer is None or not self.writer.buffered_frames:
            return
        events = [
            {"kind": e.kind, "time": e.time, "latched": e.latched, "detail": e.detail}
            for e in result.events
        ]
        extra = {
            "seed": -1 if result.seed is None else int(result.seed),
            "success": bool(result.success),
            "latched": result.latched or "",
            "safety_events": json.dumps(events),
            "aborted": result.aborted is not None,
            "abort_reason": result.aborted or "",
        }
        self.saved.append(self.writer.save_episode(extra=extra))

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
