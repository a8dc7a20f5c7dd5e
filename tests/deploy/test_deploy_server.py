"""Policy server and RemoteAgent over loopback: same actions as local, metadata, bad requests,
isolation between clients, API key, health check, clean connection errors."""

from __future__ import annotations

import threading
import time
import urllib.request

import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from fdvla_gym import spec
from fdvla_gym.deploy import codec
from fdvla_gym.deploy.client import DIRECT_CONNECT, DeployConnectionError, RemoteAgent, RemoteError
from fdvla_gym.deploy.policy import agent_factory
from fdvla_gym.deploy.server import PolicyServer

pytestmark = pytest.mark.timeout(120)


def _obs(rng: np.random.Generator, size: int = 32) -> dict:
    return {
        "images": {
            c: rng.integers(0, 255, (size, size, 3), dtype=np.uint8) for c in spec.CAMERA_NAMES
        },
        "state": rng.standard_normal(spec.STATE_DIM).astype(np.float32),
        "force": rng.standard_normal((spec.DEFAULT_FORCE_WINDOW, 6)).astype(np.float32),
        "instruction": "press the emergency stop button",
    }


class SlowAgent:
    """Sleeps ``delay`` per act; actions count the calls."""

    name = "slow"
    requires = frozenset()

    def __init__(self, delay: float = 0.5) -> None:
        self.delay, self.calls = delay, 0

    def reset(self, seed=None) -> None:
        self.calls = 0

    def act(self, obs):
        time.sleep(self.delay)
        self.calls += 1
        return np.full(spec.ACTION_DIM, self.calls / 100, np.float32)


@pytest.fixture
def random_server():
    with PolicyServer(agent_factory("random"), port=0, max_message_bytes=64 * 1024) as server:
        yield server


def _raw_client(server: PolicyServer):
    ws = connect(
        server.url, proxy=None, open_timeout=5, compression=None, max_size=None, **DIRECT_CONNECT
    )
    meta = codec.unpackb(ws.recv(timeout=5))
    assert meta["type"] == "metadata"
    return ws


def _ask(ws, payload) -> dict:
    ws.send(payload if isinstance(payload, (bytes, str)) else codec.packb(payload))
    return codec.unpackb(ws.recv(timeout=5))


def test_remote_agent_gives_the_same_actions_as_local(tiny_checkpoint):
    from fdvla_gym import agents

    local = agents.load(tiny_checkpoint)
    rng = np.random.default_rng(0)
    observations = [_obs(rng) for _ in range(12)]
    with (
        PolicyServer(agent_factory(tiny_checkpoint), port=0) as server,
        RemoteAgent(server.url) as remote,
    ):
        for seed in (3, 4):
            local.reset(seed=seed)
            remote.reset(seed=seed)
            for obs in observations:
                np.testing.assert_array_equal(remote.act(obs), local.act(obs))
        local.reset(seed=5)
        remote.reset(seed=5)
        chunk = remote.act_chunk(observations[0])
        assert chunk.shape == (local.config.n_action_steps, spec.ACTION_DIM)
        np.testing.assert_array_equal(
            chunk, np.clip(local.predict_chunk(observations[0]), -1, 1)[: len(chunk)]
        )


def test_metadata_frame_describes_the_agent(tiny_checkpoint):
    with (
        PolicyServer(agent_factory(tiny_checkpoint), port=0) as server,
        RemoteAgent(server.url) as remote,
    ):
        meta = remote.metadata
    assert meta["schema_version"] == 1 and meta["agent"] == "smolvla"
    assert set(meta["requires"]) == {"images", "state", "instruction"}
    assert meta["chunk_size"] == 10 and meta["action_dim"] == spec.ACTION_DIM
    assert meta["control_hz"] == spec.CONTROL_HZ
    assert meta["observation"]["obs_mode"] == "rgb" and meta["observation"]["state_names"] == list(
        spec.STATE_NAMES
    )
    assert remote.requires == frozenset(meta["requires"])


def test_reply_carries_id_timestamp_and_server_timing(random_server):
    ws = _raw_client(random_server)
    reply = _ask(
        ws,
        {"type": "infer", "id": 41, "timestamp": 123.5, "obs": {"state": np.zeros(3, np.float32)}},
    )
    assert reply["type"] == "actions" and reply["id"] == 41 and reply["timestamp"] == 123.5
    assert reply["actions"].shape == (1, spec.ACTION_DIM) and reply["actions"].dtype == np.float32
    assert {"decode_ms", "infer_ms", "total_ms"} <= set(reply["server_timing"])
    pong = _ask(ws, {"type": "ping", "id": 42, "timestamp": 1.0})
    assert pong["type"] == "pong" and pong["id"] == 42 and pong["timestamp"] == 1.0
    assert _ask(ws, {"type": "reset", "id": 43, "seed": 7}) == {"type": "reset", "id": 43}
    ws.close()


def test_bad_requests_get_error_replies_and_the_server_keeps_serving(random_server):
    bad = _raw_client(random_server)
    good = RemoteAgent(random_server.url)
    object_array = msgpack.packb(
        {
            "type": "infer",
            "id": 5,
            "obs": {"x": {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}},
        }
    )
    cases = {
        "malformed": (b"\xc1\xc1\xc1", "malformed msgpack"),
        "oversized": (
            codec.packb({"type": "infer", "id": 1, "obs": {"x": np.zeros(100_000, np.uint8)}}),
            "exceeds the limit",
        ),
        "wrong key": ({"type": "infer", "id": 2, "observation": {}}, "needs an 'obs' map"),
        "unknown type": ({"type": "explode", "id": 3}, "unknown request type"),
        "object dtype": (object_array, "not allowed"),
        "text frame": ("hello", "text frame"),
        "not a map": (codec.packb([1, 2, 3]), "must be a map"),
        "bad seed": ({"type": "reset", "id": 4, "seed": "zero"}, "seed must be an int"),
    }
    for name, (payload, message) in cases.items():
        reply = _ask(bad, payload)
        assert reply["type"] == "error", name
        assert message in reply["error"], (name, reply["error"])
        assert good.ping() < 1000  # the other client is still served
        good.act({"state": np.zeros(3, np.float32)})
    # and the misbehaving connection itself still works
    ok = _ask(bad, {"type": "infer", "id": 9, "obs": {}})
    assert ok["type"] == "actions"
    good.close()
    bad.close()


def test_frames_past_twice_the_limit_close_only_that_connection(random_server):
    bad = _raw_client(random_server)
    bad.send(b"\0" * (3 * random_server.max_message_bytes))
    with pytest.raises(ConnectionClosed) as info:
        bad.recv(timeout=5)
    assert info.value.rcvd is not None and info.value.rcvd.code == 1009  # message too big
    with RemoteAgent(random_server.url) as good:
        assert good.act({}).shape == (spec.ACTION_DIM,)


def test_missing_required_key_is_an_error_reply_naming_it(tiny_checkpoint):
    with (
        PolicyServer(agent_factory(tiny_checkpoint), port=0) as server,
        RemoteAgent(server.url) as remote,
    ):
        with pytest.raises(RemoteError, match="images"):
            remote.act({"state": np.zeros(spec.STATE_DIM, np.float32), "instruction": "x"})
        assert remote.ping() > 0


def test_a_slow_client_does_not_stall_the_others():
    with PolicyServer(lambda: SlowAgent(0.6), port=0) as server:
        slow, fast = RemoteAgent(server.url), RemoteAgent(server.url)
        thread = threading.Thread(target=slow.act, args=({},))
        thread.start()
        time.sleep(0.1)  # the slow inference is running now
        pings = [fast.ping() for _ in range(5)]
        thread.join(5)
        assert max(pings) < 200, pings  # served while the other inference ran (0.6 s)
        slow.close()
        fast.close()


def test_each_connection_has_its_own_agent_state():
    with PolicyServer(lambda: SlowAgent(0.0), port=0) as server:
        a, b = RemoteAgent(server.url), RemoteAgent(server.url)
        a.reset(0)
        b.reset(0)
        for _ in range(3):
            a.act({})
        assert b.act({})[0] == pytest.approx(0.01)  # b's agent saw one call, not four
        a.close()
        b.close()


def test_api_key_is_required_when_set():
    with PolicyServer(agent_factory("random"), port=0, api_key="s3cret") as server:
        with pytest.raises(DeployConnectionError, match="HTTP 401"):
            RemoteAgent(server.url)
        with pytest.raises(DeployConnectionError, match="HTTP 401"):
            RemoteAgent(server.url, api_key="wrong")
        with RemoteAgent(server.url, api_key="s3cret") as ok:
            assert ok.act({}).shape == (spec.ACTION_DIM,)


def test_healthz_answers_http(random_server):
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    with opener.open(f"http://127.0.0.1:{random_server.port}/healthz", timeout=5) as resp:
        assert resp.status == 200 and resp.read() == b"OK\n"


def test_loopback_by_default_and_free_port():
    server = PolicyServer(agent_factory("random"), port=0)
    assert server.host == "127.0.0.1"
    with server:
        assert server.port > 0 and server.url == f"ws://127.0.0.1:{server.port}"


def test_connection_refused_names_the_url():
    with PolicyServer(agent_factory("random"), port=0) as server:
        url = server.url
    with pytest.raises(
        DeployConnectionError, match=f"cannot connect to the policy server at {url}"
    ):
        RemoteAgent(url, timeout_s=2)


def test_scripted_agent_cannot_be_served():
    with pytest.raises(ValueError, match="privileged"):
        agent_factory("scripted")


def test_serve_forever_after_start_keeps_serving_until_stopped():
    server = PolicyServer(agent_factory("random"), port=0).start()
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    time.sleep(0.6)  # serve_forever must not have started (and torn down) a second server
    with RemoteAgent(server.url) as remote:
        assert remote.act({}).shape == (spec.ACTION_DIM,)
    server.stop()
    thread.join(5)
    assert not thread.is_alive()
