"""Policy server: any agent behind a websocket, msgpack + numpy (openpi's encoding), no pickle.

Protocol (every frame is one binary msgpack map, see :mod:`fdvla_gym.deploy.codec`):

- on connect the server sends ``{"type": "metadata", "schema_version", "agent", "requires",
  "observation", "action_dim", "chunk_size", "control_hz", "max_message_bytes", ...}``;
- ``{"type": "infer", "id", "obs", "timestamp", "chunk": bool}`` ->
  ``{"type": "actions", "id", "timestamp", "actions": (T, 7) float32, "server_timing"}``
  (``chunk=False``: ``agent.act`` gives T = 1; ``chunk=True``: :func:`agent_chunk`);
- ``{"type": "reset", "id", "seed"}`` -> ``{"type": "reset", "id"}``;
- ``{"type": "ping", "id", "timestamp"}`` -> ``{"type": "pong", "id", "timestamp", "server_time"}``;
- anything malformed, oversized, of an unknown type, lacking keys or holding object arrays ->
  ``{"type": "error", "id", "error": "<one line>"}``; the connection and the server stay up.

Each connection gets its own agent (built by the factory, pooled for later connections), so
stateful agents (action queues, seeds) never mix clients. Inference runs in a thread pool, off the
event loop: a slow client never stalls the others' pings or replies. ``GET /healthz`` answers 200.
Connections are reaped: no complete request for ``idle_timeout_s`` (idle, or stuck in a half-sent
frame) closes it; an unanswered keepalive ping (a half-open TCP connection) drops it.
Loopback (127.0.0.1) by default; ``api_key`` requires ``Authorization: Api-Key <key>``; a
non-loopback bind without a key is refused unless ``allow_unauthenticated``; ``ssl_context``
serves ``wss://`` (TLS), so the key and the observations do not cross the network in clear text;
an address that sent ``max_auth_failures`` wrong keys within ``auth_window_s`` gets HTTP 429.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import ssl
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from http import HTTPStatus
from typing import Any

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from fdvla_gym.deploy import codec
from fdvla_gym.deploy.policy import agent_chunk, agent_metadata

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
DEFAULT_MAX_MESSAGE_BYTES = 8 * 2**20  # two 128^2 cameras are ~100 kB; a 512^2 pair ~1.6 MB
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
MAX_IMAGE_SIDE = 512  # pixels; or 4x the agent's image size when that is larger
log = logging.getLogger(__name__)


class RequestError(ValueError):
    """A request the server answers with an error reply (the connection stays open)."""


class PolicyServer:
    """Serve ``agent_factory()`` agents on ``ws://host:port`` from a background thread.

    Args:
        agent_factory: builds one agent (``reset`` / ``act``; optionally ``predict_chunk``).
        host: bind address; loopback by default.
        port: TCP port; 0 picks a free one (read :attr:`port` after :meth:`start`).
        api_key: when set, clients must send ``Authorization: Api-Key <key>``.
        max_message_bytes: larger requests get an error reply; frames over twice this size are
            refused by the websocket layer (close code 1009).
        max_clients: concurrent connections (and inference threads); more are refused.
        agent_spec: what the agent was built from (goes into the metadata).
        idle_timeout_s: a connection that completes no request for this long (idle, or stuck
            in a half-sent frame) is closed, freeing its slot.
        ping_interval_s / ping_timeout_s: keepalive pings; a peer that does not answer one within
            ``ping_timeout_s`` (a half-open TCP connection) is dropped.
        open_timeout_s: the opening handshake must finish within this.
        close_timeout_s: how long a closing handshake may take.
        ssl_context: serve ``wss://`` with it (``ssl.Purpose.CLIENT_AUTH`` context holding the
            certificate chain); None: plain ``ws://``.
        allow_unauthenticated: allow a non-loopback ``host`` without ``api_key`` (refused
            otherwise: anyone on the network could drive the robot).
        max_auth_failures / auth_window_s: wrong keys per client address before HTTP 429.
    """

    def __init__(
        self,
        agent_factory: Callable[[], Any],
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        api_key: str | None = None,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        max_clients: int = 8,
        agent_spec: str = "",
        idle_timeout_s: float = 120.0,
        ping_interval_s: float = 5.0,
        ping_timeout_s: float = 10.0,
        open_timeout_s: float = 5.0,
        close_timeout_s: float = 2.0,
        ssl_context: ssl.SSLContext | None = None,
        allow_unauthenticated: bool = False,
        max_auth_failures: int = 5,
        auth_window_s: float = 60.0,
    ) -> None:
        if max_message_bytes < 1024:
            raise ValueError(f"max_message_bytes must be >= 1024, got {max_message_bytes}")
        if max_clients < 1:
            raise ValueError(f"max_clients must be >= 1, got {max_clients}")
        if host not in LOOPBACK_HOSTS and not api_key and not allow_unauthenticated:
            raise ValueError(
                f"refusing to serve on {host} without an API key (anyone on the network could "
                "drive the robot): set one, or allow it explicitly (--allow-unauthenticated)"
            )
        self.factory = agent_factory
        self.host, self.port = host, int(port)
        self.api_key = api_key
        self.max_message_bytes = int(max_message_bytes)
        self.max_clients = int(max_clients)
        self.idle_timeout_s, self.open_timeout_s = float(idle_timeout_s), float(open_timeout_s)
        self.ping_interval_s, self.ping_timeout_s = float(ping_interval_s), float(ping_timeout_s)
        self.close_timeout_s = float(close_timeout_s)
        self.ssl_context = ssl_context
        self.max_auth_failures, self.auth_window_s = int(max_auth_failures), float(auth_window_s)
        self._auth_failures: dict[str, deque[float]] = {}
        self.idle_closed = 0  # connections closed by the idle timeout
        self._idle: list[Any] = [agent_factory()]  # one agent now: metadata + a fast first client
        self.metadata = agent_metadata(self._idle[0], agent_spec)
        self.metadata["max_message_bytes"] = self.max_message_bytes
        self._pool = ThreadPoolExecutor(max_workers=self.max_clients, thread_name_prefix="infer")
        self._lock = threading.Lock()
        self._clients = 0
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.requests_served = 0

    # ------------------------------------------------------------------ lifecycle
    def start(self, timeout_s: float = 10.0) -> PolicyServer:
        """Start listening in a daemon thread; returns once the socket is bound (idempotent)."""
        if self._thread is not None and self._thread.is_alive():
            return self
        if self.host not in LOOPBACK_HOSTS and not self.api_key:
            log.warning(
                "serving on %s without an API key: anyone on the network can drive it", self.host
            )
        if self.host not in LOOPBACK_HOSTS and self.ssl_context is None:
            log.warning(
                "serving on %s without TLS: the API key and the observations cross the network "
                "in clear text (pass a certificate: --tls-cert / --tls-key)",
                self.host,
            )
        self._thread = threading.Thread(target=self._run, name="policy-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise TimeoutError(
                f"policy server on {self.host}:{self.port} did not start in {timeout_s} s"
            )
        if self._error is not None:
            raise OSError(f"policy server cannot listen on {self.host}:{self.port}: {self._error}")
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Close every connection and the listening socket; idempotent."""
        if self._loop is not None and self._stop is not None and not self._loop.is_closed():
            try:
                self._loop.call_soon_threadsafe(self._stop.set)
            except RuntimeError:
                pass  # the loop already ended
        if self._thread is not None:
            self._thread.join(timeout_s)
        self._pool.shutdown(wait=False, cancel_futures=True)

    def serve_forever(self) -> None:
        """Start and block until Ctrl-C (the CLI's ``fdvla-gym serve``)."""
        self.start()
        try:
            while self._thread is not None and self._thread.is_alive():
                self._thread.join(0.5)
        finally:
            self.stop()

    @property
    def url(self) -> str:
        return f"{'wss' if self.ssl_context is not None else 'ws'}://{self.host}:{self.port}"

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._main())
        except BaseException as err:  # noqa: BLE001 - reported to start()
            self._error = err
            self._ready.set()
        finally:
            loop.close()

    async def _main(self) -> None:
        self._stop = asyncio.Event()
        async with serve(
            self._handle,
            self.host,
            self.port,
            max_size=2 * self.max_message_bytes,
            compression=None,
            process_request=self._process_request,
            ping_interval=self.ping_interval_s,
            ping_timeout=self.ping_timeout_s,
            open_timeout=self.open_timeout_s,
            close_timeout=self.close_timeout_s,
            ssl=self.ssl_context,
        ) as server:
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop.wait()

    # ------------------------------------------------------------------ HTTP side
    def _process_request(self, connection: ServerConnection, request: Any) -> Any:
        if request.path == "/healthz":
            return connection.respond(HTTPStatus.OK, "OK\n")
        if self.api_key is not None:
            peer = str((connection.remote_address or ("?",))[0])
            now = time.monotonic()
            failures = self._auth_failures.setdefault(peer, deque())
            while failures and now - failures[0] > self.auth_window_s:
                failures.popleft()
            if len(failures) >= self.max_auth_failures:
                retry = self.auth_window_s - (now - failures[0])
                return connection.respond(
                    HTTPStatus.TOO_MANY_REQUESTS,
                    f"too many wrong API keys from {peer}; retry in {retry:.0f} s\n",
                )
            got = request.headers.get("Authorization", "")
            if not hmac.compare_digest(got.encode(), f"Api-Key {self.api_key}".encode()):
                failures.append(now)
                return connection.respond(HTTPStatus.UNAUTHORIZED, "missing or wrong API key\n")
        with self._lock:
            if self._clients >= self.max_clients:
                return connection.respond(
                    HTTPStatus.SERVICE_UNAVAILABLE, f"server is full ({self.max_clients} clients)\n"
                )
        return None

    # ------------------------------------------------------------------ connections
    def _checkout_agent(self) -> Any:
        with self._lock:
            self._clients += 1
            if self._idle:
                return self._idle.pop()
        return self.factory()

    def _return_agent(self, agent: Any) -> None:
        with self._lock:
            self._clients -= 1
            self._idle.append(agent)

    async def _handle(self, ws: ServerConnection) -> None:
        loop = asyncio.get_running_loop()
        try:
            agent = await loop.run_in_executor(self._pool, self._checkout_agent)
        except Exception as err:  # noqa: BLE001 - the agent could not be built
            await ws.send(
                codec.packb({"type": "error", "id": None, "error": f"agent build failed: {err}"})
            )
            return
        try:
            await loop.run_in_executor(self._pool, agent.reset, None)
            await ws.send(codec.packb(self.metadata))
            while True:
                try:  # cancelling recv is safe (websockets): nothing half-read is lost
                    message = await asyncio.wait_for(ws.recv(), self.idle_timeout_s)
                except TimeoutError:
                    self.idle_closed += 1
                    await ws.close(1000, f"no request for {self.idle_timeout_s:g} s")
                    return
                reply = await self._reply(agent, message, loop)
                await ws.send(reply)
        except ConnectionClosed:
            pass
        finally:
            self._return_agent(agent)

    async def _reply(self, agent: Any, message: Any, loop: asyncio.AbstractEventLoop) -> bytes:
        received = time.perf_counter()
        request_id = None
        try:
            if isinstance(message, str):
                raise RequestError("text frame received; send binary msgpack frames")
            request = await loop.run_in_executor(  # decoding is bounded, but off the loop too
                self._pool, codec.unpackb, message, self.max_message_bytes
            )
            if not isinstance(request, dict):
                raise RequestError(f"a request must be a map, got {type(request).__name__}")
            request_id = request.get("id")
            reply = await self._dispatch(agent, request, loop, received)
        except (codec.CodecError, RequestError, KeyError, ValueError, TypeError) as err:
            reply = {"type": "error", "id": _plain_id(request_id), "error": _one_line(err)}
        except Exception as err:  # noqa: BLE001 - an agent failure must not kill the server
            reply = {
                "type": "error",
                "id": _plain_id(request_id),
                "error": f"{type(err).__name__}: {_one_line(err)}",
            }
        self.requests_served += 1
        return codec.packb(reply)

    async def _dispatch(
        self, agent: Any, request: dict, loop: asyncio.AbstractEventLoop, received: float
    ) -> dict[str, Any]:
        kind = request.get("type")
        rid = _plain_id(request.get("id"))
        if kind == "ping":
            return {
                "type": "pong",
                "id": rid,
                "timestamp": request.get("timestamp"),
                "server_time": time.time(),
            }
        if kind == "reset":
            seed = request.get("seed")
            if seed is not None and not isinstance(seed, int):
                raise RequestError(f"reset seed must be an int or None, got {type(seed).__name__}")
            await loop.run_in_executor(self._pool, agent.reset, seed)
            return {"type": "reset", "id": rid}
        if kind != "infer":
            raise RequestError(
                f"unknown request type {kind!r}; expected 'infer', 'reset' or 'ping'"
            )
        obs = request.get("obs")
        if not isinstance(obs, dict):
            raise RequestError("an 'infer' request needs an 'obs' map")
        started = time.perf_counter()
        fn = agent_chunk if request.get("chunk") else _act_as_chunk
        actions = await loop.run_in_executor(self._pool, self._infer, fn, agent, obs)
        done = time.perf_counter()
        return {
            "type": "actions",
            "id": rid,
            "timestamp": request.get("timestamp"),
            "actions": np.asarray(actions, dtype=np.float32),
            "server_timing": {
                "decode_ms": (started - received) * 1e3,
                "infer_ms": (done - started) * 1e3,
                "total_ms": (time.perf_counter() - received) * 1e3,
            },
        }

    def _infer(self, fn: Callable[[Any, dict], np.ndarray], agent: Any, obs: dict) -> np.ndarray:
        """Validate ``obs`` against the metadata, run the agent, check its actions (worker pool)."""
        validate_observation(obs, self.metadata)
        actions = np.asarray(fn(agent, obs), dtype=np.float32)
        if not np.isfinite(actions).all():
            raise RequestError("the agent returned non-finite actions for this observation")
        return actions


def validate_observation(obs: dict, metadata: dict) -> None:
    """Raise :class:`RequestError` (one line naming the key) for an observation the agent of
    ``metadata`` cannot use: a required key missing, non-finite or boolean numbers, a state of
    the wrong length, images that are not ``(H, W, 3)`` uint8 with sides from 1 to
    ``max(4 S, 512)`` (``S``: the agent's size, which it resizes to) or lack one of its cameras,
    a force window that is not ``(W, 6)``."""
    requires = set(metadata.get("requires") or ())
    want = metadata.get("observation") or {}
    for key in sorted(requires & {"state", "images", "force", "instruction"}):
        if obs.get(key) is None:
            raise RequestError(f"observation lacks {key!r}, which the agent requires")
    if "instruction" in requires and not isinstance(obs["instruction"], str):
        raise RequestError("observation 'instruction' must be a string")
    state = obs.get("state")
    if state is not None:
        _check_numeric("state", state, ndim=1)
        names = want.get("state_names") or ()
        if "state" in requires and names and state.shape != (len(names),):
            raise RequestError(
                f"observation 'state' must have shape ({len(names)},), got {state.shape}"
            )
    force = obs.get("force")
    if force is not None:
        _check_numeric("force", force, ndim=2)
        if force.shape[0] < 1 or force.shape[1] != 6:
            raise RequestError(f"observation 'force' must have shape (W, 6), got {force.shape}")
    images = obs.get("images")
    if images is not None:
        if not isinstance(images, dict):
            raise RequestError("observation 'images' must be a map of camera name -> image")
        missing = (
            sorted(set(want.get("cameras") or ()) - set(images)) if "images" in requires else []
        )
        if missing:
            raise RequestError(f"observation 'images' lacks camera(s) {missing}")
        side = max(4 * int(want.get("image_size") or 0), MAX_IMAGE_SIDE)
        for cam, img in images.items():
            if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3:
                raise RequestError(f"image {cam!r} must be a uint8 (H, W, 3) array")
            if img.shape[2] != 3 or not 1 <= min(img.shape[:2]) <= max(img.shape[:2]) <= side:
                raise RequestError(
                    f"image {cam!r} must be (H, W, 3) with 1 <= H, W <= {side}, got {img.shape}"
                )
    for key, value in obs.items():
        if (
            isinstance(value, np.ndarray)
            and value.dtype.kind == "f"
            and not np.isfinite(value).all()
        ):
            raise RequestError(f"observation {key!r} has non-finite values (NaN or inf)")


def _check_numeric(key: str, value: Any, ndim: int) -> None:
    if not isinstance(value, np.ndarray) or value.dtype.kind not in "fiu":
        kind = value.dtype if isinstance(value, np.ndarray) else type(value).__name__
        raise RequestError(f"observation {key!r} must be a numeric array, got {kind}")
    if value.ndim != ndim:
        raise RequestError(f"observation {key!r} must have {ndim} dimension(s), got {value.shape}")
    if value.dtype.kind == "f" and not np.isfinite(value).all():
        raise RequestError(f"observation {key!r} has non-finite values (NaN or inf)")


def _act_as_chunk(agent: Any, obs: dict) -> np.ndarray:
    action = np.asarray(agent.act(obs), dtype=np.float32)
    if action.ndim != 1:
        raise ValueError(f"agent.act returned shape {action.shape}; expected (7,)")
    return action[None]


def _plain_id(value: Any) -> Any:
    return value if isinstance(value, (int, str)) or value is None else None


def _one_line(err: BaseException) -> str:
    text = str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)
    return " ".join(text.split())[:500] or type(err).__name__
