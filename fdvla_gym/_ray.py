"""Ray, the optional extra (``pip install -e ".[ray]"``): connecting to a cluster and the
options of ``--backend ray``.

Ray is imported by :func:`require_ray` only, so the core install and a plain ``fdvla-gym
benchmark`` / ``eval`` never import it. What crosses to a Ray task is plain JSON-able specs (a
job dict, a context dict, paths, seeds); checkpoints and datasets move through a directory every
node sees (:attr:`RayOptions.storage`), never through Ray's object store.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

INSTALL_HINT = 'pip install -e ".[ray]"'
BACKENDS = ("local", "ray")


class MissingExtraError(ImportError):
    """An optional dependency that the requested feature needs is not installed."""


@dataclass(frozen=True)
class RayOptions:
    """How cells and episodes run on Ray.

    ``address``: ``None`` starts a local cluster in this process (or joins the one named by
    ``RAY_ADDRESS``), ``"auto"`` joins a cluster started on this node with ``ray start --head``,
    ``"ray://HOST:PORT"`` a remote one through Ray Client. ``storage``: a directory every node
    sees (NFS, or a local path on a one-node cluster) where tasks write demos, checkpoints and
    cells; ``None``: the run's ``--out``. ``gpus_per_training``: GPUs a training task requests
    (0: one CPU). ``max_retries``: a task that raises or whose worker dies is run again at most
    this many times before its cell is failed. ``num_cpus``: CPUs of a local cluster started
    here (``None``: Ray's default, every core).
    """

    address: str | None = None
    storage: str | None = None
    gpus_per_training: float = 0.0
    max_retries: int = 2
    num_cpus: int | None = None

    def __post_init__(self) -> None:
        if self.gpus_per_training < 0:
            raise ValueError(f"--gpus-per-training must be >= 0, got {self.gpus_per_training}")
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}")


def require_ray() -> Any:
    """The ``ray`` module; :class:`MissingExtraError` (one line, with the install command) when
    the extra is not installed."""
    try:
        import ray
    except ImportError as err:
        raise MissingExtraError(
            f"--backend ray needs Ray, which is not installed: {INSTALL_HINT}"
        ) from err
    return ray


def connect(options: RayOptions) -> Any:
    """The ``ray`` module, connected: an already initialised Ray is used as it is (e.g. a test's
    ``ray.init(num_cpus=2)``), else ``ray.init`` with ``options.address``."""
    ray = require_ray()
    if not ray.is_initialized():
        local = options.address is None
        ray.init(address=options.address, num_cpus=options.num_cpus if local else None,
                 include_dashboard=False if local else None, log_to_driver=False)  # fmt: skip
    return ray


def task_error(err: BaseException) -> tuple[str, BaseException]:
    """``(one line, the underlying exception)`` of what a Ray task raised: a task's own exception
    is unwrapped from Ray's ``RayTaskError``; a lost worker or node stays Ray's error."""
    cause = getattr(err, "cause", None)
    inner = cause if isinstance(cause, BaseException) else err
    return f"{type(inner).__name__}: {inner}".splitlines()[0], inner
