"""The agent interface, the agent registry and the checkpoint directory format.

Every policy (scripted, random, RL, DP3, the VLA family) implements :class:`Agent`; those that
learn from demonstrations (registry kind ``"imitation"``) are :class:`ImitationAgent` s, the
contract :func:`fdvla_gym.train.train` trains::

    agent = fdvla_gym.agents.make("fdvla", preset="tiny")
    agent.reset(seed=0)
    action = agent.act(obs)          # (7,) float32 in [-1, 1]

A checkpoint is a directory::

    config.json         {"format": "fdvla-gym-checkpoint", "format_version": 1,
                         "agent": <registered name>, "config": {...},
                         "files": {<name>: {"bytes": size, "sha256": digest}, ...}}
    model.safetensors   network weights (safetensors, never pickle)
    stats.json          normalisation statistics (the VLA family and DP3 always write it)

:func:`save_checkpoint` is the one writer (weights, then stats, then ``config.json``, each file
atomically). ``files`` lists the files the checkpoint requires; ``config.json`` is written last,
so a save interrupted earlier is not a checkpoint, and :func:`read_checkpoint_config` refuses a checkpoint
whose required file is missing or differs from the recorded size and digest
(:class:`CheckpointError`, never a silent fallback). Checkpoints written before ``files`` existed
are read as before.
"""

from __future__ import annotations

import json
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from fdvla_gym._fs import atomic_write, atomic_write_json, atomic_write_text, file_record
from fdvla_gym.agents.config import DataRequest, OptimizerPreset, SchedulerPreset, TrainPreset

if TYPE_CHECKING:
    import torch
    from torch import nn

CHECKPOINT_FORMAT = "fdvla-gym-checkpoint"
CHECKPOINT_FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
STATS_FILE = "stats.json"


class CheckpointError(ValueError):
    """A directory is not a valid fdvla-gym checkpoint (missing, truncated, corrupt or pickle)."""


class MissingObservationKeyError(KeyError):
    """An observation lacks a key the agent requires (e.g. ``force`` in the sensor-free profile)."""

    def __str__(self) -> str:  # KeyError quotes its argument; keep the message readable
        return str(self.args[0]) if self.args else "missing observation key"


@runtime_checkable
class Agent(Protocol):
    """What every policy offers. ``requires`` names the observation keys ``act`` reads."""

    name: str
    requires: frozenset[str]

    def reset(self, seed: int | None = None) -> None: ...

    def act(self, obs: Mapping[str, Any]) -> np.ndarray: ...


@runtime_checkable
class ChunkedAgent(Agent, Protocol):
    """An agent that gives its next several actions at once (deploy sends them as one chunk).

    ``act_chunk(obs)``: ``(actions_per_call, 7)`` float32 in [-1, 1], exactly the actions
    ``act`` would return for ``obs`` and the ``actions_per_call - 1`` calls after it before
    it looks again (the VLA family: the first ``n_action_steps`` of a predicted chunk; with
    temporal ensembling a chunk of one, the ensembled action).
    """

    @property
    def actions_per_call(self) -> int: ...

    def act_chunk(self, obs: Mapping[str, Any]) -> np.ndarray: ...


@runtime_checkable
class TrainableConfig(Protocol):
    """What the trainer needs from an imitation agent's config (a dataclass).

    ``to_dict()`` is stored in the checkpoint and compared on resume; ``from_dict`` rebuilds it
    (older spellings canonicalised). The optimiser / schedule presets belong to the config
    (LeRobot's ``get_optimizer_preset()`` / ``get_scheduler_preset()``). ``chunk_size``: actions
    per training sample.
    """

    chunk_size: int

    def to_dict(self) -> dict[str, Any]: ...

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> TrainableConfig: ...

    def optimizer_preset(self) -> OptimizerPreset: ...

    def scheduler_preset(self) -> SchedulerPreset: ...


class ImitationAgent(ABC):
    """The contract between an agent that learns from demonstrations and the trainer.

    A subclass holds one ``nn.Module`` (:meth:`module`) and a :class:`TrainableConfig`
    ``config``. The trainer moves the agent (:meth:`to`), builds AdamW over
    :meth:`trainable_parameters` from :meth:`optimizer_preset` / :meth:`scheduler_preset`,
    wraps :meth:`module` (accelerate / DDP) and calls ``compute_loss(batch, wrapped)`` - the
    agent never sees its attributes swapped -, then :meth:`after_optimizer_step` after every
    optimiser step, and :meth:`save` for checkpoints (:func:`save_checkpoint`).
    """

    name: str
    requires: frozenset[str]
    config: TrainableConfig

    # ------------------------------------------------------------------ what subclasses write
    @abstractmethod
    def module(self) -> nn.Module:
        """The network the trainer optimises (and wraps); its ``state_dict`` is the weights."""

    @abstractmethod
    def compute_loss(
        self, batch: Mapping[str, Any], module: nn.Module | None = None
    ) -> dict[str, torch.Tensor]:
        """Losses of one training batch (:mod:`fdvla_gym.spec` keys, raw units, leading batch
        axis B): a scalar ``"loss"`` to minimise; other scalar entries are logged.

        ``module``: :meth:`module` or a wrapper of it with the same ``forward`` (the trainer's
        DDP wrapper); the agent calls its forward for everything that has weights. ``None``:
        :meth:`module`.
        """

    @abstractmethod
    def set_stats(self, stats: Mapping[str, Any]) -> None:
        """Install dataset statistics ``{feature: {"mean", "std", "min", "max"}}``."""

    @abstractmethod
    def save(self, directory: str | Path) -> Path:
        """Write a checkpoint directory (through :func:`save_checkpoint`) and return it."""

    @abstractmethod
    def reset(self, seed: int | None = None) -> None: ...

    @abstractmethod
    def act(self, obs: Mapping[str, Any]) -> np.ndarray: ...

    # ------------------------------------------------------------------ defaults
    def trainable_parameters(self) -> list[nn.Parameter]:
        """Parameters the optimiser updates: those of :meth:`module` with ``requires_grad``."""
        return [p for p in self.module().parameters() if p.requires_grad]

    def after_optimizer_step(self) -> None:
        """Called by the trainer after every ``optimizer.step()`` (e.g. DP3's EMA); no-op."""

    def compile_training(self) -> None:
        """Compile what :meth:`compute_loss` runs with ``torch.compile`` (the trainer's
        ``compile=True``): the same losses up to float rounding, faster steps after a compile of
        tens of seconds. ``ValueError`` for an agent that does not support it."""
        raise ValueError(f"{type(self).__name__} does not support compile=True")

    def to(self, device: str | torch.device) -> ImitationAgent:
        """Move everything the agent computes with to ``device``."""
        self.module().to(device)
        return self

    def optimizer_preset(self) -> OptimizerPreset:
        """AdamW settings and gradient clip: the config's (``config.optimizer_preset()``)."""
        return self.config.optimizer_preset()

    def scheduler_preset(self) -> SchedulerPreset:
        """Warm-up / cosine-decay settings: the config's (``config.scheduler_preset()``)."""
        return self.config.scheduler_preset()

    def data_request(self) -> DataRequest:
        """What a training sample must hold: the config's ``chunk_size`` actions, one
        observation step, the point cloud when ``act`` reads it, no force window."""
        return DataRequest(int(self.config.chunk_size), point_cloud="point_cloud" in self.requires)

    def parameter_counts(self) -> dict[str, int]:
        """``{"total", "trainable"}`` parameters of :meth:`module` (subclasses may add more)."""
        return _module_counts(self.module())

    def load_weights(self, directory: str | Path) -> None:
        """Load :meth:`module`'s weights from a checkpoint written by :meth:`save` (resume)."""
        state = load_safetensors_checked(Path(directory) / WEIGHTS_FILE)
        self.module().load_state_dict(state, strict=True)


def check_required_keys(agent_name: str, requires: frozenset[str], obs: Mapping[str, Any]) -> None:
    """Raise :class:`MissingObservationKeyError` naming every required key ``obs`` lacks."""
    missing = sorted(k for k in requires if k not in obs)
    if missing:
        hint = ""
        if "force" in missing:
            hint = (
                " (this agent reads the F/T sensor; the env was probably made with "
                'force_sensor="none". Use a sensor-free agent such as "fdvla".)'
            )
        raise MissingObservationKeyError(
            f"agent {agent_name!r} requires observation key(s) {missing} that the observation "
            f"does not have; it has {sorted(obs)}{hint}"
        )


def owned_array(x: Any, dtype: Any = None) -> np.ndarray:
    """``x`` as a C-contiguous, writable array (copied only when it is not one already): an
    observation decoded from the wire or a dataset is a read-only view, and a tensor made from
    it with ``torch.from_numpy`` would alias memory torch may not write."""
    return np.require(np.asarray(x, dtype=dtype), requirements=("C", "W"))


def _module_counts(module: Any) -> dict[str, int]:
    params = list(module.parameters()) if module is not None else []
    return {
        "total": sum(p.numel() for p in params),
        "trainable": sum(p.numel() for p in params if p.requires_grad),
    }


def parameter_count(agent: Any) -> dict[str, int]:
    """Parameter counts of ``agent``: ``{"total": int, "trainable": int}`` for every agent.

    ``total`` counts each parameter of the acting network once (DP3's EMA copy is not counted);
    ``trainable`` those with ``requires_grad`` (a frozen VLM is not). Agents with a Force
    Distillation Module (``fdvla``, ``fdvla_force_token``) add ``"fdm"``: every parameter the
    FDM brings (attention module + force encoder + training-only decoder, i.e.
    ``total(fdvla) - total(smolvla)`` at the same size) and ``"fdm_inference"``: the part used
    when acting. Agents without a network (scripted, random) give zeros.
    """
    from torch import nn

    if not isinstance(agent, ImitationAgent):
        policy = getattr(getattr(agent, "model", None), "policy", None)  # an SB3 agent's policy
        return _module_counts(policy if isinstance(policy, nn.Module) else None)
    counts = agent.parameter_counts()
    out = {"total": int(counts["total"]), "trainable": int(counts["trainable"])}
    if counts.get("fdm", 0) > 0:
        out["fdm"] = int(counts["fdm"])
        out["fdm_inference"] = int(counts.get("fdm_inference", counts["fdm"]))
    return out


# ----------------------------------------------------------------------------- registry

AgentFactory = Callable[..., Any]
AgentLoader = Callable[[Path, dict], Any]

# what an agent is, as the trainer, evaluation, the benchmark and deploy need to know it:
# learned from demonstrations (the trainer's kind), by RL, a scripted expert, or random actions
AGENT_KINDS: tuple[str, ...] = ("imitation", "rl", "scripted", "random")


@dataclass(frozen=True)
class AgentInfo:
    """The facts callers need about a registered agent, recorded with it in the registry.

    ``kind``: one of :data:`AGENT_KINDS`. ``requires``: observation keys ``act`` reads (at the
    agent's defaults). ``privileged``: reads simulator state, so it is built with the env it
    acts in (``agents.make(name, env=env)``) and cannot be served to a robot.
    ``sensor_free``: acts without the F/T sensor (``"force"`` not in ``requires`` unless
    given). ``distills_force``: predicts a force token from vision and state (FD-VLA's FDM).
    ``compiles``: its training can run through ``torch.compile``
    (:meth:`ImitationAgent.compile_training`, the trainer's ``compile=True``).
    ``acting_keys``: config fields that change how a trained agent acts but not what it learns
    (replanning, flow steps, sampling noise): :func:`load` takes them over a checkpoint's.
    """

    name: str
    kind: str
    requires: frozenset[str] = frozenset()
    privileged: bool = False
    sensor_free: bool | None = None
    distills_force: bool = False
    description: str = ""
    # imitation agents: the agent's config overrides for a training preset (its size, ...);
    # None: ``{"preset": preset.name}``
    train_preset: Callable[[TrainPreset], dict[str, Any]] | None = field(
        default=None, compare=False, repr=False
    )
    compiles: bool = False
    acting_keys: frozenset[str] = frozenset()

    def preset_kwargs(self, preset: TrainPreset) -> dict[str, Any]:
        """Config overrides that build this agent for training preset ``preset``."""
        if self.train_preset is None:
            return {"preset": preset.name}
        return dict(self.train_preset(preset))

    def __post_init__(self) -> None:
        if self.kind not in AGENT_KINDS:
            raise ValueError(
                f"agent kind {self.kind!r} of {self.name!r}; choose one of {AGENT_KINDS}"
            )
        object.__setattr__(self, "requires", frozenset(self.requires))
        if self.sensor_free is None:
            object.__setattr__(self, "sensor_free", "force" not in self.requires)


_FACTORIES: dict[str, AgentFactory] = {}
_LOADERS: dict[str, AgentLoader] = {}
_INFOS: dict[str, AgentInfo] = {}


def describe_state_layout(names: Sequence[str]) -> str:
    """A short human name for a state layout, e.g. ``"26 entries, with joint torques"``."""
    torques = any(str(n).endswith(".torque") for n in names)
    return f"{len(names)} entries, {'with' if torques else 'without'} joint torques"


def check_state_layout(agent_name: str, trained: Sequence[str], given: Sequence[str]) -> None:
    """Refuse an observation layout other than the one the agent was trained on (ValueError)."""
    if tuple(trained) == tuple(given):
        return
    missing = [n for n in trained if n not in given]
    extra = [n for n in given if n not in trained]
    detail = (
        "; ".join(
            part
            for part in (
                f"missing {missing}" if missing else "",
                f"unexpected {extra}" if extra else "",
            )
            if part
        )
        or "same names in another order"
    )
    raise ValueError(
        f"{agent_name} was trained on the state layout ({describe_state_layout(trained)}) but "
        f"the env gives another ({describe_state_layout(given)}): {detail}; evaluate with the "
        "matching joint_torque profile (e.g. --joint-torque none) or retrain"
    )


def register_agent(
    name: str,
    factory: AgentFactory,
    loader: AgentLoader | None = None,
    description: str = "",
    *,
    kind: str,
    requires: frozenset[str] | set[str] = frozenset(),
    privileged: bool = False,
    sensor_free: bool | None = None,
    distills_force: bool = False,
    train_preset: Callable[[TrainPreset], dict[str, Any]] | None = None,
    compiles: bool = False,
    acting_keys: frozenset[str] | set[str] = frozenset(),
) -> None:
    """Register ``factory(**overrides) -> Agent`` and ``loader(dir, config_json) -> Agent``
    with the agent's :class:`AgentInfo` (``kind`` etc.; see there). An ``"imitation"``
    agent's factory builds an :class:`ImitationAgent`."""
    if name in _FACTORIES and _FACTORIES[name] is not factory:
        raise ValueError(f"agent name {name!r} is already registered")
    info = AgentInfo(name, kind, frozenset(requires), privileged, sensor_free, distills_force,
                     description, train_preset, compiles, frozenset(acting_keys))  # fmt: skip
    _FACTORIES[name] = factory
    if loader is not None:
        _LOADERS[name] = loader
    _INFOS[name] = info


def available(kind: str | None = None) -> list[str]:
    """Names accepted by :func:`make` (only those of ``kind`` when given), sorted."""
    _ensure_builtin_agents()
    return sorted(n for n, i in _INFOS.items() if kind is None or i.kind == kind)


def info(name: str) -> AgentInfo:
    """The registry's :class:`AgentInfo` of ``name`` (``ValueError`` for an unknown name)."""
    _ensure_builtin_agents()
    if name not in _INFOS:
        raise ValueError(f"unknown agent {name!r}; available agents: {', '.join(available())}")
    return _INFOS[name]


def describe() -> dict[str, str]:
    _ensure_builtin_agents()
    return {k: _INFOS[k].description for k in sorted(_INFOS)}


def make(name: str, **overrides: Any) -> Any:
    """Build a registered agent; ``overrides`` go to its config (e.g. ``preset="tiny"``)."""
    _ensure_builtin_agents()
    if name not in _FACTORIES:
        raise ValueError(f"unknown agent {name!r}; available agents: {', '.join(available())}")
    return _FACTORIES[name](**overrides)


def _ensure_builtin_agents() -> None:
    # Importing the agent modules registers them; done lazily so `import fdvla_gym` stays light.
    from fdvla_gym.agents import _builtin  # noqa: F401


# ----------------------------------------------------------------------------- checkpoints


def write_checkpoint_config(
    directory: str | Path,
    agent_name: str,
    config: Mapping[str, Any],
    files: Sequence[str] = (),
) -> Path:
    """Write ``config.json`` (format marker, version, agent name, config) into ``directory``.

    ``files``: the names (inside ``directory``) of the files the checkpoint requires; their size
    and sha256 are recorded so that loading refuses a missing or altered one. Call this last.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_FORMAT_VERSION,
        "agent": agent_name,
        "config": dict(config),
        "files": {name: file_record(directory / name) for name in files},
    }
    path = directory / CONFIG_FILE
    # atomic: an interrupted save never leaves half a config
    atomic_write_text(path, json.dumps(payload, indent=2, sort_keys=True))
    return path


def save_checkpoint(
    directory: str | Path,
    agent_name: str,
    config: Mapping[str, Any],
    tensors: Mapping[str, torch.Tensor],
    stats: Any = None,
    *,
    metadata: Mapping[str, str] | None = None,
) -> Path:
    """The one checkpoint writer: ``model.safetensors``, then ``stats.json`` (when ``stats`` is
    not None: a JSON-able object), then ``config.json`` listing both with their size and sha256.

    Every file is written atomically (:func:`fdvla_gym._fs.atomic_write`) and ``config.json``
    comes last, so an interrupted save is never a loadable checkpoint. ``tensors``: flat name ->
    tensor (moved to CPU; tensors sharing storage are copied, as safetensors requires).
    ``metadata``: the safetensors header metadata (part of the file's bytes).
    """
    from safetensors.torch import save_file

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    seen: set[int] = set()
    flat = {}
    for key, value in tensors.items():
        t = value.detach().cpu().contiguous()
        ptr = t.untyped_storage().data_ptr()
        if ptr in seen:
            t = t.clone()
        seen.add(ptr)
        flat[key] = t
    meta = None if metadata is None else dict(metadata)
    atomic_write(directory / WEIGHTS_FILE, lambda tmp: save_file(flat, str(tmp), metadata=meta))
    files = [WEIGHTS_FILE]
    if stats is not None:
        atomic_write_json(directory / STATS_FILE, stats, indent=2, sort_keys=True)
        files.append(STATS_FILE)
    write_checkpoint_config(directory, agent_name, config, files=files)
    return directory


def verify_checkpoint_files(directory: str | Path, payload: Mapping[str, Any]) -> None:
    """Check every file ``config.json`` lists as required: present, same size, same sha256."""
    directory = Path(directory)
    files = payload.get("files", {})
    if not isinstance(files, Mapping):
        raise CheckpointError(f"{directory / CONFIG_FILE} has an invalid 'files' entry")
    for name, record in sorted(files.items()):
        path = directory / name
        if not path.is_file():
            raise CheckpointError(
                f"checkpoint {str(directory)!r} is incomplete: required file {name} is missing"
            )
        if not isinstance(record, Mapping) or file_record(path) != {
            "bytes": record.get("bytes"),
            "sha256": record.get("sha256"),
        }:
            raise CheckpointError(
                f"checkpoint file {str(path)!r} is corrupt or truncated: its size or sha256 "
                f"differs from what {CONFIG_FILE} records (it was changed after saving)"
            )


def require_file(directory: str | Path, name: str) -> Path:
    """``directory / name``, or :class:`CheckpointError` saying the checkpoint lacks it."""
    path = Path(directory) / name
    if not path.is_file():
        raise CheckpointError(
            f"checkpoint {str(directory)!r} is incomplete: required file {name} is missing"
        )
    return path


def read_checkpoint_config(directory: str | Path) -> dict[str, Any]:
    """Validate a checkpoint directory's ``config.json`` and return it; clear errors otherwise."""
    directory = Path(directory)
    if not directory.exists():
        raise CheckpointError(f"checkpoint directory {str(directory)!r} does not exist")
    if not directory.is_dir():
        raise CheckpointError(
            f"{str(directory)!r} is a file, not a checkpoint directory (expected a directory with "
            f"{CONFIG_FILE} and {WEIGHTS_FILE}); pickle files are never loaded"
        )
    pickles = [
        p.name
        for p in directory.iterdir()
        if p.suffix in {".pkl", ".pickle", ".pt", ".pth", ".bin"}
    ]
    path = directory / CONFIG_FILE
    if not path.exists():
        extra = f"; it holds {pickles}, which is pickle-based and refused" if pickles else ""
        raise CheckpointError(
            f"{str(directory)!r} is not an fdvla-gym checkpoint: no {CONFIG_FILE}{extra}"
        )
    try:
        payload = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(
            f"{path} is not valid JSON ({err}); the checkpoint is corrupt"
        ) from err
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not an fdvla-gym checkpoint config (no format marker)")
    version = payload.get("format_version")
    if version != CHECKPOINT_FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has checkpoint format version {version!r}; this fdvla-gym reads version "
            f"{CHECKPOINT_FORMAT_VERSION}"
        )
    if "agent" not in payload or "config" not in payload:
        raise CheckpointError(f"{path} lacks the 'agent' or 'config' entry")
    verify_checkpoint_files(directory, payload)
    return payload


def config_from_checkpoint(
    directory: str | Path,
    payload: Mapping[str, Any],
    build: Callable[[dict[str, Any]], Any],
    kind: str,
) -> Any:
    """``build(payload["config"])``; an invalid config raises :class:`CheckpointError` naming it."""
    try:
        return build(dict(payload["config"]))
    except (TypeError, ValueError, KeyError) as err:
        raise CheckpointError(
            f"{Path(directory) / CONFIG_FILE} holds an invalid {kind} config: {err}"
        ) from err


def load_safetensors_checked(path: str | Path) -> dict[str, Any]:
    """Load a safetensors file as torch tensors, turning truncation or corruption into CheckpointError."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint weights {str(path)!r} are missing")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as err:
        raise CheckpointError(
            f"checkpoint weights {str(path)!r} are corrupt or truncated and cannot be read: {err}"
        ) from err


def load(directory: str | Path, acting: Mapping[str, Any] | None = None) -> Any:
    """Restore an agent saved with ``agent.save(directory)``; ``acting``: settings of how it
    acts (its :attr:`AgentInfo.acting_keys`, e.g. ``{"n_action_steps": 2}``) over the saved
    config, the weights unchanged. ``ValueError`` naming any other key."""
    _ensure_builtin_agents()
    payload = read_checkpoint_config(directory)
    name = payload["agent"]
    if name not in _LOADERS:
        raise CheckpointError(
            f"checkpoint {str(directory)!r} is for agent {name!r}, which has no loader; "
            f"loadable agents: {sorted(_LOADERS)}"
        )
    if acting:
        allowed = _INFOS[name].acting_keys
        other = sorted(set(acting) - allowed)
        if other:
            raise ValueError(
                f"{name} takes only acting settings over a checkpoint "
                f"({', '.join(sorted(allowed)) or 'none'}), not {other}"
            )
        payload = {**payload, "config": {**payload["config"], **acting}}
    return _LOADERS[name](Path(directory), payload)
