"""Issue #23: deploy survives a bad network, a slow server and a hostile client."""

from __future__ import annotations

import time

import numpy as np
import pytest
from _deploy_helpers import KinematicRobot, QuickAgent

from fdvla_gym import spec
from fdvla_gym.deploy.client import RemoteAgent, RequestTimeout
from fdvla_gym.deploy.runtime import DeployRuntime
from fdvla_gym.deploy.safety import SafetyLayer, SafetyLimits
from fdvla_gym.deploy.server import PolicyServer

pytestmark = pytest.mark.timeout(120)


class FirstCallSlow:
    """Its first ``act`` takes ``delay`` seconds (longer than the client's request timeout)."""

    name, requires = "first_call_slow", frozenset()

    def __init__(self, delay: float = 1.0) -> None:
        self.delay, self.calls = delay, 0

    def reset(self, seed=None) -> None:
        pass

    def act(self, obs):
        self.calls += 1
        if self.calls == 1:
            time.sleep(self.delay)
        return np.full(spec.ACTION_DIM, self.calls / 100, np.float32)


def test_a_late_reply_is_dropped_by_id_and_the_next_request_gets_its_own():
    with (
        PolicyServer(FirstCallSlow, port=0) as server,
        RemoteAgent(server.url, timeout_s=0.3) as remote,
    ):
        with pytest.raises(RequestTimeout):
            remote.act({})
        time.sleep(0.9)  # the late reply (to request 1) is on the wire now
        assert remote.act({})[0] == pytest.approx(0.02)  # the second call's own reply
        assert remote.late_replies == 1 and remote.ping() > 0


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_a_reply_slower_than_the_timeout_is_a_lost_link_not_a_crash(mode):
    robot = KinematicRobot()
    safe = SafetyLayer(robot, SafetyLimits(cone_axis=(0, 0, -1), watchdog_timeout_s=5))
    with (
        PolicyServer(FirstCallSlow, port=0) as server,
        RemoteAgent(server.url, timeout_s=0.3) as remote,
    ):
        runtime = DeployRuntime(remote, safe, mode=mode, realtime=True, max_steps=30)
        result = runtime.run_episode(seed=0)
        runtime.close()
    safe.close()
    assert result.steps == 30 and result.latched is None
    assert result.link_losses >= 1 and robot.stop_times  # the robot was stopped and held still
    moving = [a for _, a in robot.sent if a[0] > 0]
    assert moving and all(a[0] > 0.01 for a in moving)  # never the timed-out request's action
    assert remote.late_replies >= 1  # the requests queued behind the slow one timed out too


class FailsOnCall:
    """Answers ``act`` until call ``n``, then raises (the server turns it into an error reply)."""

    name, requires = "fails_on_call", frozenset()

    def __init__(self, n: int = 3) -> None:
        self.n, self.calls = n, 0

    def reset(self, seed=None) -> None:
        pass

    def act(self, obs):
        self.calls += 1
        if self.calls >= self.n:
            raise RuntimeError("the model fell over")
        return np.zeros(spec.ACTION_DIM, np.float32)


def _deploy_argv(url: str, *extra: str) -> list[str]:
    return ["deploy", "--policy", url, "--robot", "sim:PressButton", "--max-steps", "6",
            "--no-realtime", "--quiet", *extra]  # fmt: skip


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_a_server_error_reply_mid_run_is_one_line_and_exit_2(mode, capsys):
    from fdvla_gym.cli import main

    with PolicyServer(FailsOnCall, port=0) as server:
        code = main(_deploy_argv(server.url, "--mode", mode))
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert [line for line in err if line.startswith("error:")] == [
        "error: policy server error: RuntimeError: the model fell over"
    ]


def test_the_servers_metadata_is_checked_against_the_robot_before_the_first_action(capsys):
    from fdvla_gym.cli import main
    from fdvla_gym.deploy.policy import agent_factory

    factory = agent_factory("smolvla_force", preset="tiny")
    with PolicyServer(factory, port=0) as server:
        code = main(_deploy_argv(server.url, "--force-sensor", "none"))
        assert server.requests_served == 1  # the reset; no observation was ever sent
    err = capsys.readouterr().err
    assert code == 2 and "needs observation key(s) ['force']" in err
    assert len([line for line in err.splitlines() if line.startswith("error:")]) == 1


def test_a_local_policy_needing_what_the_robot_lacks_sends_nothing():
    from fdvla_gym.deploy.runtime import ObservationMismatchError

    class NeedsImages(FailsOnCall):
        requires = frozenset({"images", "state"})

    robot = KinematicRobot()
    safe = SafetyLayer(robot, SafetyLimits(cone_axis=(0, 0, -1)))
    runtime = DeployRuntime(NeedsImages(), safe, realtime=False, max_steps=3)
    with pytest.raises(ObservationMismatchError, match=r"\['images'\]"):
        runtime.run_episode(seed=0)
    assert robot.sent == [] and robot.stop_times
    safe.close()


def test_an_outage_at_an_episode_boundary_is_waited_for():
    import threading

    server = PolicyServer(QuickAgent, port=0).start()
    port, box = server.port, {}

    class Outage:
        def on_episode_end(self, result):  # the server goes away between the episodes
            if "restart" not in box:
                server.stop()
                timer = threading.Timer(
                    0.8, lambda: box.update(new=PolicyServer(QuickAgent, port=port).start())
                )
                box["restart"] = timer
                timer.start()

    robot = KinematicRobot()
    safe = SafetyLayer(robot, SafetyLimits(cone_axis=(0, 0, -1)))
    remote = RemoteAgent(server.url, timeout_s=1)
    runtime = DeployRuntime(remote, safe, realtime=False, max_steps=4, subscribers=[Outage()],
                            reconnect_timeout_s=10)  # fmt: skip
    results = runtime.run(2, seed_start=5)
    box["restart"].join()
    remote.close()
    box["new"].stop()
    safe.close()
    assert [r.seed for r in results] == [5, 6] and [r.steps for r in results] == [4, 4]


def test_an_outage_at_a_boundary_prints_the_summary_and_a_rerun_resumes_after_recorded_seeds(
    tmp_path, capsys, monkeypatch
):
    from fdvla_gym.cli import main
    from fdvla_gym.data.reader import LeRobotV3Dataset
    from fdvla_gym.deploy.record import EpisodeRecorder

    out = str(tmp_path / "rec")
    server = PolicyServer(QuickAgent, port=0)
    save = EpisodeRecorder.on_episode_end

    def save_then_outage(recorder, result):  # the server goes away after the first episode
        save(recorder, result)
        server.stop()

    monkeypatch.setattr(EpisodeRecorder, "on_episode_end", save_then_outage)
    with server:
        code = main(_deploy_argv(server.url, "--episodes", "3", "--record", out,
                                 "--reconnect-timeout", "1"))  # fmt: skip
    text = capsys.readouterr()
    assert code == 2
    assert "seed 100000: " in text.out and f"recorded 1 episode(s) to {out}" in text.out
    assert '"episodes": 1' in text.out
    errors = [line for line in text.err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "seed 100001" in errors[0], text.err
    monkeypatch.setattr(EpisodeRecorder, "on_episode_end", save)
    with PolicyServer(QuickAgent, port=0) as server:
        assert main(_deploy_argv(server.url, "--episodes", "2", "--record", out)) == 0
    text = capsys.readouterr().out
    assert "already holds seed(s) 100000" in text and "seed 100002: " in text
    seeds = list(LeRobotV3Dataset(out, load_data=False).episodes["seed"])
    assert seeds == [100000, 100001, 100002]


def test_a_server_error_keeps_the_episode_in_progress_marked_aborted(tmp_path, capsys):
    from fdvla_gym.cli import main
    from fdvla_gym.data.reader import LeRobotV3Dataset

    out = str(tmp_path / "rec")
    with PolicyServer(FailsOnCall, port=0) as server:
        code = main(_deploy_argv(server.url, "--record", out))
    text = capsys.readouterr().out
    assert code == 2
    assert "seed 100000: aborted after 2 steps (RemoteError: policy server error" in text
    assert f"recorded 1 episode(s) to {out}" in text
    ds = LeRobotV3Dataset(out)
    row = ds.episodes.iloc[0]
    assert len(ds) == 2 and bool(row["aborted"]) and "fell over" in row["abort_reason"]


def test_ctrl_c_keeps_the_episode_in_progress_marked_aborted(tmp_path):
    from fdvla_gym.data.reader import LeRobotV3Dataset
    from fdvla_gym.deploy.record import EpisodeRecorder, recorded_seeds
    from fdvla_gym.deploy.robots.sim import SimRobot

    class CtrlC(QuickAgent):
        calls = 0

        def act(self, obs):
            CtrlC.calls += 1
            if CtrlC.calls == 9:  # the 4th step of the second episode
                raise KeyboardInterrupt
            return np.zeros(spec.ACTION_DIM, np.float32)

    robot = SafetyLayer(SimRobot("PressButton", obs_mode="state", max_episode_steps=5))
    recorder = EpisodeRecorder(tmp_path / "ds")
    runtime = DeployRuntime(CtrlC(), robot, realtime=False, subscribers=[recorder])
    with pytest.raises(KeyboardInterrupt):
        runtime.run(3, seed_start=7)
    recorder.close()
    robot.close()
    assert [r.aborted for r in runtime.results] == [None, "KeyboardInterrupt"]
    ds = LeRobotV3Dataset(tmp_path / "ds")
    assert len(ds) == 5 + 3 and list(ds.episodes["aborted"]) == [False, True]
    assert recorded_seeds(tmp_path / "ds") == {7}  # the aborted seed runs again on a re-run


def _vla_obs(size: int = 32, **changes) -> dict:
    rng = np.random.default_rng(0)
    obs = {
        "images": {c: rng.integers(0, 255, (size, size, 3), dtype=np.uint8) for c in spec.CAMERA_NAMES},
        "state": np.zeros(spec.STATE_DIM, np.float32),
        "instruction": "press the button",
    }  # fmt: skip
    obs.update(changes)
    return obs


def test_observations_are_validated_against_the_servers_metadata(tiny_checkpoint):
    from fdvla_gym.deploy.client import RemoteError
    from fdvla_gym.deploy.policy import agent_factory

    nan_state = np.zeros(spec.STATE_DIM, np.float32)
    nan_state[3] = np.nan
    inf_force = np.zeros((spec.DEFAULT_FORCE_WINDOW, 6), np.float32)
    inf_force[0, 2] = np.inf
    empty = np.zeros((0, 0, 3), np.uint8)
    cases = {
        "nan state": (_vla_obs(state=nan_state), "'state' has non-finite values"),
        "inf force": (_vla_obs(force=inf_force), "'force' has non-finite values"),
        "short state": (_vla_obs(state=np.zeros(25, np.float32)), f"shape ({spec.STATE_DIM},), got (25,)"),
        "bool state": (_vla_obs(state=np.zeros(spec.STATE_DIM, bool)), "'state' must be a numeric array"),
        "0x0 image": (_vla_obs(images={"main": empty, "wrist": empty}), "got (0, 0, 3)"),
        "1024 image": (_vla_obs(1024), "1 <= H, W <= 512, got (1024, 1024, 3)"),
        "missing camera": (_vla_obs(images={"main": _vla_obs()["images"]["main"]}), "lacks camera(s) ['wrist']"),
        "float image": (_vla_obs(images={c: np.zeros((32, 32, 3), np.float32) for c in spec.CAMERA_NAMES}),
                        "must be a uint8"),
    }  # fmt: skip
    factory = agent_factory(tiny_checkpoint)
    with PolicyServer(factory, port=0, max_message_bytes=16 * 2**20) as server:
        assert server.metadata["observation"]["image_size"] == 32
        with RemoteAgent(server.url) as remote:
            for name, (obs, message) in cases.items():
                with pytest.raises(RemoteError) as info:
                    remote.act(obs)
                assert message in str(info.value), (name, str(info.value))
                assert "\n" not in str(info.value)
            assert np.isfinite(remote.act(_vla_obs())).all()  # and the connection still serves
            assert np.isfinite(remote.act(_vla_obs(128))).all()  # larger images: resized by it


def test_non_finite_actions_are_an_error_reply_not_actions():
    from fdvla_gym.deploy.client import RemoteError

    class NaNAgent(QuickAgent):
        def act(self, obs):
            return np.full(spec.ACTION_DIM, np.nan, np.float32)

    with PolicyServer(NaNAgent, port=0) as server, RemoteAgent(server.url) as remote:
        with pytest.raises(RemoteError, match="non-finite actions"):
            remote.act({})


def _raw_ws(server: PolicyServer):
    from websockets.sync.client import connect

    from fdvla_gym.deploy import codec
    from fdvla_gym.deploy.client import DIRECT_CONNECT

    ws = connect(server.url, proxy=None, open_timeout=5, compression=None, **DIRECT_CONNECT)
    assert codec.unpackb(ws.recv(timeout=5))["type"] == "metadata"
    return ws


def test_idle_and_half_sent_connections_are_reaped_and_free_their_slots():
    from websockets.exceptions import ConnectionClosed

    from fdvla_gym.deploy.client import DeployConnectionError

    with PolicyServer(QuickAgent, port=0, max_clients=2, idle_timeout_s=0.6) as server:
        idle, stuck = _raw_ws(server), _raw_ws(server)
        # a masked binary frame announcing 4096 bytes, of which only 10 ever come
        stuck.socket.sendall(b"\x82\xfe\x10\x00" + b"\x01\x02\x03\x04" + b"\0" * 10)
        with pytest.raises(DeployConnectionError, match="HTTP 503"):
            RemoteAgent(server.url, timeout_s=2)  # both slots are held now
        for ws in (idle, stuck):
            with pytest.raises(ConnectionClosed):
                ws.recv(timeout=5)
        time.sleep(0.2)
        with RemoteAgent(server.url, timeout_s=2) as remote:  # a slot is free again
            assert remote.act({}).shape == (spec.ACTION_DIM,)
        assert server.idle_closed == 2


def test_a_peer_that_never_answers_pings_is_dropped():
    import socket

    with PolicyServer(QuickAgent, port=0, idle_timeout_s=60, ping_interval_s=0.2,
                      ping_timeout_s=0.3) as server:  # fmt: skip
        sock = socket.create_connection(("127.0.0.1", server.port), timeout=5)
        sock.sendall(
            b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
        )
        assert sock.recv(4096).startswith(b"HTTP/1.1 101")
        deadline = time.monotonic() + 5
        while not server._clients and time.monotonic() < deadline:
            time.sleep(0.01)
        assert server._clients == 1  # connected; it reads nothing and answers no ping (half-open)
        while server._clients and time.monotonic() < deadline:
            time.sleep(0.05)
        assert server._clients == 0 and server.idle_closed == 0
        sock.close()


@pytest.mark.parametrize(
    "frame, message",
    [
        (b"\xdd" + (7_000_000).to_bytes(4, "big") + b"\x80" * 7_000_000, "max_array_len"),
        (b"\xdc\x10\x00" + (b"\xdc\x00\x40" + b"\xc0" * 64) * 4096, "more than 100000"),
        (b"\x91" * 40 + b"\xc0", "deeper than 32"),
        (b"\xde\xff\xff" + b"\x00\xc0" * 0xFFFF, "max_map_len"),
        (b"\xc7\x05\x01hello", "malformed"),  # an extension type
    ],
    ids=["7M empty maps", "4096 x 64 items", "depth 40", "65535-entry map", "ext type"],
)
def test_decoding_is_bounded_in_time_and_memory(frame, message):
    import resource

    from fdvla_gym.deploy import codec

    assert len(frame) < 8 * 2**20
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    with pytest.raises(codec.CodecError, match=message):
        codec.unpackb(frame, max_bytes=8 * 2**20)
    assert time.perf_counter() - t0 < 0.2
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss < 50 * 1024  # kB: < 50 MB


def test_decoding_runs_off_the_event_loop(monkeypatch):
    from fdvla_gym.deploy import codec

    real = codec.unpackb

    def slow_unpackb(data, max_bytes=None):
        if b"slow-decode" in bytes(data):
            time.sleep(0.8)  # stands for any slow frame
        return real(data, max_bytes)

    monkeypatch.setattr(codec, "unpackb", slow_unpackb)
    with PolicyServer(QuickAgent, port=0) as server, RemoteAgent(server.url) as fast:
        slow = _raw_ws(server)
        slow.send(codec.packb({"type": "ping", "id": 1, "timestamp": 0.0, "pad": "slow-decode"}))
        time.sleep(0.1)
        pings = [fast.ping() for _ in range(5)]
        assert real(slow.recv(timeout=5))["type"] == "pong"
        slow.close()
    assert max(pings) < 300, pings


def test_a_latch_outlives_the_process_until_an_explicit_rearm(monkeypatch, capsys):
    import json
    import os

    from fdvla_gym.cli import main

    real_send = SafetyLayer.send_action

    def estop_on_third(self, action):
        self.sent_count = getattr(self, "sent_count", 0) + 1
        if self.sent_count == 3:
            self.estop("test e-stop")
        return real_send(self, action)

    with PolicyServer(QuickAgent, port=0) as server:
        argv = _deploy_argv(server.url)
        monkeypatch.setattr(SafetyLayer, "send_action", estop_on_third)
        assert main(argv) == 3
        monkeypatch.setattr(SafetyLayer, "send_action", real_send)
        state = json.loads(open(os.environ["FDVLA_GYM_DEPLOY_STATE"]).read())
        assert state["latches"]["sim:PressButton"]["kind"] == "estop"
        capsys.readouterr()
        served = server.requests_served
        assert main(argv) == 3  # the same command again: refused, nothing moves
        assert server.requests_served == served
        err = capsys.readouterr().err
        assert "latched since" in err and "fdvla-gym deploy --rearm --robot sim:PressButton" in err
        assert main(["deploy", "--rearm", "--robot", "sim:PressButton"]) == 0
        assert "re-armed sim:PressButton" in capsys.readouterr().out
        assert main(argv) == 0


def test_an_unreadable_latch_state_counts_as_latched(tmp_path, monkeypatch):
    from fdvla_gym.deploy import latch

    path = tmp_path / "state.json"
    path.write_text("{not json")
    monkeypatch.setenv(latch.STATE_ENV, str(path))
    assert latch.latch_for("sim:PressButton")["kind"] == "unreadable_state"
    assert latch.rearm() == ["*"] and latch.latch_for("sim:PressButton") is None


def test_a_hanging_local_policy_in_sync_mode_latches_the_watchdog():
    class Hangs(QuickAgent):
        calls = 0

        def act(self, obs):
            Hangs.calls += 1
            if Hangs.calls == 3:
                time.sleep(3.0)  # stands for a policy that never returns
            return super().act(obs)

    robot = KinematicRobot()
    safe = SafetyLayer(robot, SafetyLimits(cone_axis=(0, 0, -1), watchdog_timeout_s=0.2))
    runtime = DeployRuntime(Hangs(), safe, mode="sync", realtime=True, max_steps=20,
                            policy_timeout_s=0.4)  # fmt: skip
    t0 = time.monotonic()
    result = runtime.run_episode(seed=0)
    elapsed = time.monotonic() - t0
    runtime.close()
    safe.close()
    assert result.latched == "watchdog" and elapsed < 2.0
    assert len(robot.sent) == 2 and robot.stop_times
    assert "no action within 0.4 s" in safe.latched.detail


class SpringWallRobot(KinematicRobot):
    """A kinematic robot pressing on a horizontal wall at ``wall_z`` through an 8 kN/m arm:
    the measured force is the true one, ``k * penetration`` (upwards)."""

    def __init__(self, wall_z: float, start_z: float, k: float = 8000.0) -> None:
        super().__init__(pos=(0.45, 0.0, start_z))
        self.wall_z, self.k, self.forces = wall_z, k, []

    def true_force(self) -> float:
        return self.k * max(0.0, self.wall_z - float(self.pos[2]))

    def send_action(self, action):
        out = super().send_action(action)
        self.forces.append(self.true_force())
        return out

    def wrench(self):
        return np.array([0.0, 0.0, self.true_force(), 0.0, 0.0, 0.0])


def _press_down(robot: SpringWallRobot, limits: SafetyLimits, ticks: int = 80) -> SafetyLayer:
    safe = SafetyLayer(robot, limits)
    safe.reset(0)
    down = np.array([0, 0, -1.0, 0, 0, 0, 0], np.float32)  # 15 mm per tick, the per-step cap
    for _ in range(ticks):
        safe.send_action(down)
        if safe.latched:
            break
    safe.close()
    return safe


@pytest.mark.parametrize(
    "start_above_mm, surface",
    [(-1.5, False), (30.0, True)],
    ids=["in contact at 12 N", "approaching a declared surface"],
)
def test_pressing_down_fast_is_slowed_before_the_force_overshoots(start_above_mm, surface):
    wall = 0.10
    robot = SpringWallRobot(wall, wall + start_above_mm / 1e3)
    limits = SafetyLimits(cone_axis=(0, 0, -1), surface_z=wall if surface else None,
                          workspace_low=(-1, -1, -1), workspace_high=(1, 1, 1))  # fmt: skip
    safe = _press_down(robot, limits)
    assert safe.latched is not None and safe.latched.kind == "force_limit"  # it still stops
    start = 8000 * max(0.0, -start_above_mm / 1e3)
    jumps = np.diff([start, *robot.forces])
    assert max(robot.forces) < 60.0, max(robot.forces)  # was 132 N (in contact) / 120 N (surface)
    assert jumps.max() <= 8000 * 0.001 + 1e-6
    assert any("contact approach" in e.detail for e in safe.events)


def test_a_fast_dive_onto_a_declared_table_is_slowed_on_the_sim_robot():
    from fdvla_gym.deploy.robots.sim import SimRobot

    robot = SimRobot("PressButton", obs_mode="state", max_episode_steps=120)
    safe = SafetyLayer(robot, SafetyLimits(surface_z=0.0, surface_distance_m=0.03))
    safe.reset(100000)
    peak = 0.0
    for _ in range(110):
        safe.get_observation()
        safe.send_action(np.array([0, 0, -1.0, 0, 0, 0, 0], np.float32))
        true = np.asarray(robot._status["info"]["force_true"])[:, :3]
        peak = max(peak, float(np.linalg.norm(true, axis=1).max()))
        if safe.latched:
            break
    robot.close()
    assert safe.latched is not None and safe.latched.kind == "force_limit"  # not a protective stop
    assert peak < 100.0, peak  # without the approach limit: ~970 N and the robot's protective stop


def _self_signed(tmp_path):
    """A self-signed certificate for 127.0.0.1 (cert.pem, key.pem)."""
    pytest.importorskip("cryptography")
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "127.0.0.1")])
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (
        x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
        .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=1))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), False)
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), True)
        .sign(key, hashes.SHA256())
    )  # fmt: skip
    cert_pem, key_pem = tmp_path / "cert.pem", tmp_path / "key.pem"
    cert_pem.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_pem.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                          serialization.NoEncryption()))  # fmt: skip
    return str(cert_pem), str(key_pem)


def test_wss_with_a_key_from_a_file_and_a_trusted_certificate(tmp_path, capsys):
    import ssl

    from fdvla_gym.cli import build_parser, main
    from fdvla_gym.deploy.cli import api_key
    from fdvla_gym.deploy.client import DeployConnectionError

    cert, key = _self_signed(tmp_path)
    tls = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    tls.load_cert_chain(cert, key)
    (tmp_path / "key.txt").write_text("s3cret\n")
    args = build_parser().parse_args(
        ["serve", "--agent", "random", "--api-key-file", str(tmp_path / "key.txt")]
    )
    with PolicyServer(QuickAgent, port=0, api_key=api_key(args), ssl_context=tls) as server:
        assert server.url.startswith("wss://127.0.0.1:")
        trusted = ssl.create_default_context(cafile=cert)
        with RemoteAgent(server.url, api_key="s3cret", ssl_context=trusted) as remote:
            assert remote.act({}).shape == (spec.ACTION_DIM,)
        with pytest.raises(DeployConnectionError):  # the system CAs do not trust it
            RemoteAgent(server.url, api_key="s3cret", timeout_s=2)
        with pytest.raises(DeployConnectionError):  # no clear-text websocket on a TLS port
            RemoteAgent(server.url.replace("wss://", "ws://"), api_key="s3cret", timeout_s=2)
        code = main(["deploy", "--policy", server.url, "--robot", "sim:PressButton", "--max-steps", "3",
                     "--no-realtime", "--quiet", "--tls-ca", cert, "--api-key-file", str(tmp_path / "key.txt")])  # fmt: skip
    assert code == 0 and "in 3 steps" in capsys.readouterr().out


def test_api_key_from_the_environment(monkeypatch):
    from fdvla_gym.cli import build_parser
    from fdvla_gym.deploy.cli import API_KEY_ENV, api_key

    monkeypatch.setenv(API_KEY_ENV, "from-env")
    args = build_parser().parse_args(
        ["deploy", "--policy", "ws://127.0.0.1:1", "--robot", "sim:PressButton"]
    )
    assert api_key(args) == "from-env"


def test_wrong_keys_are_rate_limited():
    from fdvla_gym.deploy.client import DeployConnectionError

    with PolicyServer(QuickAgent, port=0, api_key="s3cret", max_auth_failures=3) as server:
        for _ in range(3):
            with pytest.raises(DeployConnectionError, match="HTTP 401"):
                RemoteAgent(server.url, api_key="guess", timeout_s=2)
        with pytest.raises(DeployConnectionError, match="HTTP 429"):
            RemoteAgent(server.url, api_key="s3cret", timeout_s=2)  # even the right key, for now


def test_a_non_loopback_bind_without_a_key_is_refused_before_binding():
    with pytest.raises(ValueError, match="without an API key"):
        PolicyServer(QuickAgent, host="0.0.0.0")  # refused in the constructor: nothing is bound
    server = PolicyServer(QuickAgent, host="0.0.0.0", allow_unauthenticated=True)  # never started
    assert server._thread is None


def test_a_locked_record_target_is_refused_before_anything_moves(tmp_path, capsys):
    from fdvla_gym.cli import main
    from fdvla_gym.data.writer import LeRobotV3Writer

    out = tmp_path / "rec"
    feats = {"observation.state": {"dtype": "float32", "shape": [3]}}
    with LeRobotV3Writer(out, 20, "ur5e", feats), PolicyServer(QuickAgent, port=0) as server:
        code = main(_deploy_argv(server.url, "--record", str(out)))
        assert server.requests_served == 0
    err = capsys.readouterr().err
    assert code == 2 and f"--record {out} is being written by another process" in err
    assert "--out" not in err


def test_a_record_dataset_of_another_rate_is_refused_before_the_first_action(tmp_path, capsys):
    from fdvla_gym.cli import main

    out = str(tmp_path / "rec")
    with PolicyServer(QuickAgent, port=0) as server:
        assert main(_deploy_argv(server.url, "--record", out, "--max-steps", "2")) == 0
        served = server.requests_served
        code = main(_deploy_argv(server.url, "--record", out, "--rate", "10"))
        assert server.requests_served - served <= 1  # the reset at most: no observation sent
    assert code == 2 and "fps" in capsys.readouterr().err
