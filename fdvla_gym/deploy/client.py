"""``RemoteAgent``: a policy server behind the same ``reset`` / ``act`` (and ``act_chunk``) as a
local agent, so every caller of an agent (evaluation, the deploy runtime) runs it remotely unchanged.

Connection failures raise :class:`DeployConnectionError` naming the URL; a lost connection is
visible at once through :attr:`RemoteAgent.connected` (the websocket's reader thread notices the
close), and :meth:`RemoteAgent.reconnect` tries once with a short timeout. A request that gets
no reply within ``timeout_s`` raises :class:`RequestTimeout` (a lost link to the runtime); its
reply, when it comes late, is dropped by its id. ``wss://`` URLs use TLS (``ssl_context``).
"""

from __future__ import annotations

import inspect
import itertools
import ssl
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus
from websockets.protocol import State
from websockets.sync.client import ClientConnection, connect

from fdvla_gym.deploy import codec
from fdvla_gym.deploy.policy import SCHEMA_VERSION
from fdvla_gym.deploy.server import DEFAULT_MAX_MESSAGE_BYTES

# websockets >= 17 wants ``with connect(...)``; a long-lived client opts out of that explicitly
DIRECT_CONNECT = {"legacy": True} if "legacy" in inspect.signature(connect).parameters else {}


class DeployConnectionError(ConnectionError):
    """The policy server or the robot cannot be reached (the message names host and port)."""


class RequestTimeout(DeployConnectionError):
    """No reply within the request timeout: the runtime treats it as a lost link (hold still);
    the late reply, when it comes, is dropped by its id."""


class RemoteError(RuntimeError):
    """The server answered a request with an error reply."""


@dataclass
class Reply:
    """One ``infer`` answer: actions ``(T, 7)``, the round trip and the server's own timing."""

    actions: np.ndarray
    request_id: int
    rtt_ms: float
    server_timing: dict[str, float] = field(default_factory=dict)
    encode_ms: float = 0.0
    decode_ms: float = 0.0


class RemoteAgent:
    """Client of :class:`~fdvla_gym.deploy.server.PolicyServer`.

    Args:
        url: ``ws://host:port``.
        api_key: sent as ``Authorization: Api-Key <key>``.
        timeout_s: connect and per-request timeout.
        connect_now: connect in the constructor (reads the metadata frame).
        ssl_context: for ``wss://`` (e.g. one trusting a self-signed server certificate);
            None: the system's default verification.
    """

    def __init__(
        self,
        url: str = "ws://127.0.0.1:8765",
        api_key: str | None = None,
        timeout_s: float = 5.0,
        connect_now: bool = True,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        ssl_context: ssl.SSLContext | None = None,
    ) -> None:
        if not url.startswith(("ws://", "wss://")):
            raise ValueError(f"policy URL must start with ws:// or wss://, got {url!r}")
        self.url = url
        self.api_key = api_key
        self.timeout_s = float(timeout_s)
        self.max_message_bytes = int(max_message_bytes)
        self.ssl_context = ssl_context
        self.metadata: dict[str, Any] = {}
        self._ws: ClientConnection | None = None
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self._seed: int | None = None
        self.late_replies = 0
        if connect_now:
            self.connect()

    # ------------------------------------------------------------------ agent interface
    @property
    def name(self) -> str:
        return f"remote:{self.metadata.get('agent', '?')}"

    @property
    def requires(self) -> frozenset[str]:
        return frozenset(self.metadata.get("requires", ()))

    @property
    def actions_per_call(self) -> int:
        """Actions per :meth:`act_chunk` (the server's ``chunk_size``)."""
        return int(self.metadata.get("chunk_size", 1))

    def reset(self, seed: int | None = None) -> None:
        """Reset the server-side agent (its queue, its sampling seed)."""
        self._seed = seed
        self._request({"type": "reset", "seed": None if seed is None else int(seed)})

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        """One action ``(7,)`` float32, computed by the server's ``agent.act``."""
        return self.infer(obs, chunk=False).actions[0]

    def act_chunk(self, obs: Mapping[str, Any]) -> np.ndarray:
        """The server agent's next chunk ``(T, 7)`` (see :func:`~fdvla_gym.deploy.policy.agent_chunk`)."""
        return self.infer(obs, chunk=True).actions

    def infer(
        self, obs: Mapping[str, Any], chunk: bool = True, timestamp: float | None = None
    ) -> Reply:
        """Send one observation; the reply carries actions, the round trip and server timing."""
        t0 = time.perf_counter()
        payload = {
            "type": "infer",
            "obs": _plain_obs(obs),
            "chunk": bool(chunk),
            "timestamp": time.time() if timestamp is None else float(timestamp),
        }
        reply, encode_ms, decode_ms = self._request(payload, timed=True)
        actions = reply.get("actions")
        if not isinstance(actions, np.ndarray) or actions.ndim != 2:
            raise RemoteError(f"server reply lacks an actions array (T, 7): {reply!r:.200}")
        return Reply(
            actions=actions.astype(np.float32, copy=False),
            request_id=int(reply["id"]),
            rtt_ms=(time.perf_counter() - t0) * 1e3,
            server_timing=dict(reply.get("server_timing") or {}),
            encode_ms=encode_ms,
            decode_ms=decode_ms,
        )

    def ping(self) -> float:
        """Round trip of a ``ping`` in milliseconds."""
        t0 = time.perf_counter()
        self._request({"type": "ping", "timestamp": time.time()})
        return (time.perf_counter() - t0) * 1e3

    # ------------------------------------------------------------------ connection
    @property
    def connected(self) -> bool:
        """True while the websocket is open (turns False as soon as the server goes away)."""
        ws = self._ws
        return ws is not None and ws.protocol.state is State.OPEN

    def connect(self, timeout_s: float | None = None) -> dict[str, Any]:
        """Open the connection and read the metadata frame; returns the metadata."""
        timeout = self.timeout_s if timeout_s is None else timeout_s
        headers = {"Authorization": f"Api-Key {self.api_key}"} if self.api_key else None
        try:
            ws = connect(
                self.url,
                additional_headers=headers,
                open_timeout=timeout,
                close_timeout=1.0,
                max_size=2 * self.max_message_bytes,
                compression=None,
                proxy=None,  # never route the robot's policy traffic through a proxy
                ping_interval=None,
                **(
                    {"ssl": self.ssl_context}
                    if self.url.startswith("wss://") and self.ssl_context
                    else {}
                ),
                **DIRECT_CONNECT,
            )
        except InvalidStatus as err:
            raise DeployConnectionError(
                f"policy server at {self.url} refused the connection: HTTP {err.response.status_code}"
            ) from err
        except (OSError, TimeoutError, InvalidHandshake) as err:
            raise DeployConnectionError(
                f"cannot connect to the policy server at {self.url}: {err}"
            ) from err
        try:
            meta = codec.unpackb(ws.recv(timeout=timeout))
        except (ConnectionClosed, TimeoutError, codec.CodecError) as err:
            ws.close()
            raise DeployConnectionError(
                f"policy server at {self.url} sent no metadata: {err}"
            ) from err
        _check_metadata(meta, self.url)
        self._ws, self.metadata = ws, meta
        return meta

    def reconnect(self, timeout_s: float = 0.5) -> bool:
        """One reconnection attempt; re-sends the last reset seed. True when connected again."""
        self.close()
        try:
            self.connect(timeout_s=timeout_s)
            self.reset(self._seed)
        except (DeployConnectionError, RemoteError):
            return False
        return True

    def close(self) -> None:
        ws, self._ws = self._ws, None
        if ws is not None:
            ws.close()

    def __enter__(self) -> RemoteAgent:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _request(self, payload: dict[str, Any], timed: bool = False) -> Any:
        """Send one request and wait (at most ``timeout_s``) for the reply carrying its id.

        Replies to earlier requests that timed out arrive late; they are dropped by id
        (:attr:`late_replies` counts them), so a slow reply never answers a later request.
        """
        with self._lock:
            ws = self._ws
            if ws is None:
                raise DeployConnectionError(f"not connected to the policy server at {self.url}")
            rid = next(self._ids)
            payload["id"] = rid
            t0 = time.perf_counter()
            data = codec.packb(payload)
            t1 = time.perf_counter()
            deadline = time.monotonic() + self.timeout_s
            try:
                ws.send(data)
                while True:
                    raw = ws.recv(timeout=max(0.0, deadline - time.monotonic()))
                    t2 = time.perf_counter()
                    try:
                        reply = codec.unpackb(raw)
                    except codec.CodecError as err:
                        raise RemoteError(f"policy server sent a bad reply: {err}") from err
                    t3 = time.perf_counter()
                    got = reply.get("id") if isinstance(reply, dict) else None
                    if isinstance(got, int) and not isinstance(got, bool) and got < rid:
                        self.late_replies += 1  # the reply to a request that timed out
                        continue
                    break
            except ConnectionClosed as err:
                raise DeployConnectionError(f"lost the policy server at {self.url}: {err}") from err
            except TimeoutError as err:
                raise RequestTimeout(
                    f"policy server at {self.url} did not answer within {self.timeout_s} s"
                ) from err
        if isinstance(reply, dict) and reply.get("type") == "error" and got in (rid, None):
            raise RemoteError(f"policy server error: {reply.get('error')}")
        if not isinstance(reply, dict) or got != rid:
            raise RemoteError(f"reply does not match request {rid}: {reply!r:.200}")
        return (reply, (t1 - t0) * 1e3, (t3 - t2) * 1e3) if timed else reply


def _check_metadata(meta: Any, url: str) -> None:
    if not isinstance(meta, dict) or meta.get("type") != "metadata":
        raise DeployConnectionError(f"{url} is not an fdvla-gym policy server (no metadata frame)")
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise DeployConnectionError(
            f"policy server at {url} speaks schema {meta.get('schema_version')!r}; "
            f"this client speaks {SCHEMA_VERSION}"
        )


def _plain_obs(obs: Mapping[str, Any]) -> dict[str, Any]:
    """Observation -> plain dicts / arrays / str (numpy scalars and nested maps kept)."""
    out: dict[str, Any] = {}
    for key, value in obs.items():
        if isinstance(value, Mapping):
            out[str(key)] = _plain_obs(value)
        elif (
            isinstance(value, (str, bytes, int, float, bool, np.ndarray, np.generic))
            or value is None
        ):
            out[str(key)] = value
        else:
            out[str(key)] = np.asarray(value)
    return out
