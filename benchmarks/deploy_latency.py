"""Deployment latency: remote vs local ``act`` on loopback, wire encoding cost, how many 20 Hz
clients one policy server sustains, and task success vs injected latency through ``SimRobot``.

Measured (observation = two 128x128 cameras + state + 24x6 force window + instruction):

- ``act``: p50 / p99 of ``agent.act(obs)`` locally and through ``RemoteAgent`` against a
  ``PolicyServer`` on 127.0.0.1 (the server in a subprocess, as deployed), for the ``random`` agent
  (pure transport cost) and the tiny ``smolvla`` preset (random weights, seeded); a chunked agent
  pops 9 of 10 ``act`` calls from its queue, so ``act_chunk`` (one full chunk prediction) is timed
  too;
- ``encoding``: ``codec.packb`` / ``unpackb`` of the observation (p50) and its size;
- ``clients``: N client threads each calling ``act`` at 20 Hz against one tiny-``smolvla`` server
  subprocess, their start phases spread over one chunk (10 ticks) so that their replans do not
  all land on the same tick; sustained = every client kept >= 95 % of its ticks on time (reply
  within 50 ms);
- ``latency_sweep``: success rate of an agent on one task through ``SimRobot`` with injected
  action delay and, separately, observation latency of 0 / 50 / 100 / 200 ms (sync executor,
  simulated time). Without a trained checkpoint (``--checkpoint``) the task's scripted expert is
  used; it reads privileged simulator state, so observation latency only reaches it through the
  force window - say so when reporting.

Writes ``outputs/benchmarks/deploy_latency.json`` and prints a table.

    python benchmarks/deploy_latency.py                       # everything (~3-5 min on 2 cores)
    python benchmarks/deploy_latency.py --skip-sweep --repeats 200
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from fdvla_gym import spec

os.environ.setdefault("OMP_NUM_THREADS", "1")

PERIOD = 1 / 20


def _pct(xs: list[float]) -> dict:
    a = np.asarray(xs, float)
    return {
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "n": int(a.size),
    }


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve(agent: str, preset: str | None) -> tuple[subprocess.Popen, str]:
    """``fdvla-gym serve`` in a subprocess on a free loopback port; waits until it answers."""
    from fdvla_gym.deploy.client import DeployConnectionError, RemoteAgent

    port = _free_port()
    cmd = [sys.executable, "-m", "fdvla_gym.cli", "serve", "--agent", agent, "--port", str(port)]
    cmd += ["--preset", preset] if preset else []
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    url = f"ws://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited: {proc.stderr.read().decode()[-500:]}")
        try:
            RemoteAgent(url, timeout_s=1).close()
            return proc, url
        except DeployConnectionError:
            time.sleep(0.2)
    proc.kill()
    raise TimeoutError(f"server for {agent} did not come up")


def _timed(fn, repeats: int, warmup: int = 5) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def bench_act(agent_name: str, preset: str | None, repeats: int) -> dict:
    """Local vs remote act (ms) for one agent on the 2 x 128^2 observation."""
    import torch

    from fdvla_gym.deploy.client import RemoteAgent
    from fdvla_gym.deploy.policy import agent_chunk, agent_factory

    torch.set_num_threads(1)
    obs = spec.example_observation(128)
    local = agent_factory(agent_name, **({"preset": preset} if preset else {}))()
    local.reset(seed=0)
    local_ms = _timed(lambda: local.act(obs), repeats)
    local_chunk_ms = _timed(lambda: agent_chunk(local, obs), max(repeats // 4, 10))
    proc, url = _serve(agent_name, preset)
    try:
        remote = RemoteAgent(url)
        remote.reset(seed=0)
        remote_ms = _timed(lambda: remote.act(obs), repeats)
        remote_chunk_ms = _timed(lambda: remote.act_chunk(obs), max(repeats // 4, 10))
        server_ms = [
            remote.infer(obs, chunk=False).server_timing["total_ms"]
            for _ in range(min(repeats, 50))
        ]
        remote.close()
    finally:
        proc.terminate()
        proc.wait(10)
    loc, rem = _pct(local_ms), _pct(remote_ms)
    lc, rc = _pct(local_chunk_ms), _pct(remote_chunk_ms)
    return {"agent": agent_name, "preset": preset, "local_ms": loc, "remote_ms": rem,
            "local_chunk_ms": lc, "remote_chunk_ms": rc, "server_total_ms": _pct(server_ms),
            "overhead_p50_ms": rem["p50"] - loc["p50"], "chunk_overhead_p50_ms": rc["p50"] - lc["p50"]}  # fmt: skip


def bench_encoding(repeats: int) -> dict:
    from fdvla_gym.deploy import codec

    obs = spec.example_observation(128)
    data = codec.packb(obs)
    return {
        "bytes": len(data),
        "encode_ms": _pct(_timed(lambda: codec.packb(obs), repeats)),
        "decode_ms": _pct(_timed(lambda: codec.unpackb(data), repeats)),
    }


def _client(url: str, seconds: float, out: list, phase_s: float = 0.0) -> None:
    from fdvla_gym.deploy.client import RemoteAgent

    obs = spec.example_observation(128)
    remote = RemoteAgent(url, timeout_s=5)
    remote.reset(seed=0)
    lat, on_time, ticks = [], 0, 0
    time.sleep(phase_s)  # robots are not phase-locked: stagger when each one replans
    t_next = time.perf_counter()
    end = t_next + seconds
    while t_next < end:
        t0 = time.perf_counter()
        remote.act(obs)
        ms = (time.perf_counter() - t0) * 1e3
        lat.append(ms)
        ticks += 1
        on_time += ms <= PERIOD * 1e3
        t_next += PERIOD
        time.sleep(max(0.0, t_next - time.perf_counter()))
    remote.close()
    out.append({"ticks": ticks, "on_time": on_time, "latency_ms": _pct(lat)})


def bench_clients(counts: list[int], seconds: float) -> dict:
    """How many 20 Hz act clients one tiny-smolvla server keeps on time."""
    proc, url = _serve("smolvla", "tiny")
    rows = []
    try:
        for n in counts:
            results: list = []
            chunk_s = 10 * PERIOD  # tiny smolvla replans every 10 ticks
            threads = [
                threading.Thread(target=_client, args=(url, seconds, results, i * chunk_s / n))
                for i in range(n)
            ]
            for t in threads:
                t.start()
            for t in threads:
                t.join(seconds + 60)
            worst = min(r["on_time"] / r["ticks"] for r in results)
            p99 = max(r["latency_ms"]["p99"] for r in results)
            rows.append(
                {
                    "clients": n,
                    "worst_on_time": worst,
                    "worst_p99_ms": p99,
                    "sustained": worst >= 0.95,
                }
            )
            print(f"  {n} clients: worst on-time {worst:.1%}, worst p99 {p99:.1f} ms", flush=True)
            if worst < 0.95:
                break
    finally:
        proc.terminate()
        proc.wait(10)
    sustained = [r["clients"] for r in rows if r["sustained"]]
    return {"rows": rows, "max_sustained": max(sustained) if sustained else 0}


def _success(task: str, checkpoint: str | None, episodes: int, obs_s: float, act_s: float) -> float:
    from fdvla_gym import agents
    from fdvla_gym.deploy.policy import observation_spec
    from fdvla_gym.deploy.robots.sim import SimRobot
    from fdvla_gym.deploy.runtime import DeployRuntime
    from fdvla_gym.deploy.safety import SafetyLayer
    from fdvla_gym.evaluate import EVAL_SEED_START

    agent = agents.load(checkpoint) if checkpoint else None
    spec_ = observation_spec(agent) if agent else {"obs_mode": "state", "image_size": 128}
    sim = SimRobot(task, obs_mode=spec_["obs_mode"], image_size=spec_["image_size"],
                   observation_latency_s=obs_s, action_delay_s=act_s)  # fmt: skip
    robot = SafetyLayer(sim)
    agent = agent or agents.make("scripted", env=sim.env)
    runtime = DeployRuntime(agent, robot, mode="sync", realtime=False)
    successes = 0
    for i in range(episodes):
        successes += runtime.run_episode(EVAL_SEED_START + i).success
        if robot.latched is not None:  # e.g. a protective stop: a failure; clear it and re-arm
            sim.reset(seed=None)  # what a person does on the pendant before re-arming
            robot.rearm()
    robot.close()
    return successes / episodes


def bench_sweep(task: str, checkpoint: str | None, episodes: int, levels: list[float]) -> dict:
    rows = []
    for ms in levels:
        row = {"latency_ms": ms,
               "action_delay_success": _success(task, checkpoint, episodes, 0.0, ms / 1e3),
               "observation_latency_success": _success(task, checkpoint, episodes, ms / 1e3, 0.0)}  # fmt: skip
        print(f"  {ms:5.0f} ms: action delay {row['action_delay_success']:.0%}, "
              f"observation latency {row['observation_latency_success']:.0%}", flush=True)  # fmt: skip
        rows.append(row)
    agent = checkpoint or "scripted expert (no trained checkpoint given; reads privileged state)"
    return {"task": task, "agent": agent, "episodes_per_level": episodes, "rows": rows}


def _table(payload: dict) -> str:
    lines = ["| measurement | p50 | p99 |", "|---|---|---|"]
    for row in payload["act"]:
        tag = f"{row['agent']}{'/' + row['preset'] if row['preset'] else ''}"
        for kind in ("local_ms", "remote_ms", "local_chunk_ms", "remote_chunk_ms"):
            what = "act_chunk" if "chunk" in kind else "act"
            p50, p99 = row[kind]["p50"], row[kind]["p99"]
            lines.append(f"| {tag} {what} {kind.split('_')[0]} [ms] | {p50:.2f} | {p99:.2f} |")
        over = f"{row['overhead_p50_ms']:.2f} / {row['chunk_overhead_p50_ms']:.2f}"
        lines.append(f"| {tag} remote overhead p50, act / act_chunk [ms] | {over} | |")
    enc = payload["encoding"]
    lines.append(
        f"| encode obs ({enc['bytes'] / 1024:.0f} KiB) [ms] | {enc['encode_ms']['p50']:.3f} | {enc['encode_ms']['p99']:.3f} |"
    )
    lines.append(
        f"| decode obs [ms] | {enc['decode_ms']['p50']:.3f} | {enc['decode_ms']['p99']:.3f} |"
    )
    if "clients" in payload:
        lines.append(
            f"| 20 Hz clients sustained (tiny smolvla) | {payload['clients']['max_sustained']} | |"
        )
    if "latency_sweep" in payload:
        sw = payload["latency_sweep"]
        lines += ["", f"success on {sw['task']} ({sw['agent']}, {sw['episodes_per_level']} episodes per level)",
                  "| injected latency [ms] | action delay | observation latency |", "|---|---|---|"]  # fmt: skip
        for r in sw["rows"]:
            lines.append(
                f"| {r['latency_ms']:.0f} | {r['action_delay_success']:.0%} | {r['observation_latency_success']:.0%} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--client-seconds", type=float, default=5.0)
    ap.add_argument("--clients", type=int, nargs="*", default=[1, 2, 4, 6, 8])
    ap.add_argument("--task", default="PressButton")
    ap.add_argument("--checkpoint", default=None, help="a trained agent for the latency sweep")
    ap.add_argument("--episodes", type=int, default=10, help="per latency level")
    ap.add_argument("--levels", type=float, nargs="*", default=[0, 50, 100, 200])
    ap.add_argument("--skip-clients", action="store_true")
    ap.add_argument("--skip-sweep", action="store_true")
    ap.add_argument("--out", default="outputs/benchmarks/deploy_latency.json")
    args = ap.parse_args(argv)
    import torch

    payload: dict = {"machine": {"cpus": os.cpu_count(), "torch_threads": torch.get_num_threads()}}
    print("act latency ...", flush=True)
    payload["act"] = [
        bench_act("random", None, args.repeats),
        bench_act("smolvla", "tiny", args.repeats),
    ]
    payload["encoding"] = bench_encoding(args.repeats)
    if not args.skip_clients:
        print("20 Hz clients ...", flush=True)
        payload["clients"] = bench_clients(args.clients, args.client_seconds)
    if not args.skip_sweep:
        print("latency sweep ...", flush=True)
        payload["latency_sweep"] = bench_sweep(
            args.task, args.checkpoint, args.episodes, args.levels
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(payload, indent=2))
    print(_table(payload))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
