"""Fault injection on the sim robot: ``fdvla-gym deploy`` against a ``fdvla-gym serve`` that is
paused, killed and restarted while the episodes run.

A policy server (``--agent smolvla --preset smoke`` by default, untrained) runs as a subprocess on
127.0.0.1 (a free port); ``fdvla-gym deploy --policy ws://127.0.0.1:PORT --robot sim:PressButton
--record DIR`` runs the episodes, and a seeded injector, at random times while deploy runs:

- ``pause``: SIGSTOP the server for 0.1-8 s, then SIGCONT (a slow reply; past the client's 5 s
  request timeout it is a lost link, the late reply is dropped by its id);
- ``kill``: SIGKILL it and start a new one on the same port (after 0-3 s);
- ``outage``: SIGSTOP it for 8-15 s (a long stall).

The untrained agent often ends an episode in the sim's protective stop, which latches and ends
the run (exit code 3, as documented); a person would check the robot and run ``deploy --rearm``.
The benchmark does the same and starts deploy again on the same ``--record``, which resumes after
the seeds it already holds complete, until ``--episodes`` episodes are recorded (each deploy
invocation is checked). The latch state goes to a temporary file (``FDVLA_GYM_DEPLOY_STATE``).

Checked and printed: no traceback in deploy's stderr; every exit code is a documented one (0, 2
error, 3 latched) and matches the summary (3 iff the summary names a latch); the run summary is
printed; every episode deploy started is in the recording, aborted ones marked (``aborted``);
the robot does not move while the policy is missing: on the hold ticks (``deploy.flags`` hold,
the policy link down) the sent translation/rotation command is 0; the TCP displacement to the
next frame and the joint speeds, compared with the policy's ticks, show the arm settling onto
its last target within its stopping distance (the first ``SETTLE_TICKS``), then ~0.

Writes ``outputs/benchmarks/deploy_faults.json`` and prints a table.

    python benchmarks/deploy_faults.py                       # 20 episodes at 20 Hz, 60 steps each (~3-5 min)
    python benchmarks/deploy_faults.py --episodes 4 --max-steps 60 --seed 1 --no-realtime
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")

ROBOT = "sim:PressButton"
SETTLE_TICKS = 10  # a stopped sim arm settles onto its last target within ~10 ticks (0.5 s)
REST_STEP_M = (
    5e-4  # after that, its per-tick TCP step (the controller's decaying settle) stays below
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``fdvla-gym serve`` on 127.0.0.1:port, restartable on the same port."""

    def __init__(self, agent: str, preset: str | None, port: int, log: Path) -> None:
        self.cmd = [sys.executable, "-m", "fdvla_gym.cli", "serve", "--agent", agent]
        self.cmd += ["--host", "127.0.0.1", "--port", str(port)]
        self.cmd += ["--preset", preset] if preset else []
        self.url = f"ws://127.0.0.1:{port}"
        self.log = open(log, "ab")  # noqa: SIM115 - closed in stop()
        self.proc: subprocess.Popen | None = None
        self.lock = threading.Lock()

    def start(self, wait: bool = True) -> None:
        self.proc = subprocess.Popen(self.cmd, stdout=self.log, stderr=self.log)
        if wait:
            self.wait_up()

    def wait_up(self, timeout_s: float = 120.0) -> None:
        from fdvla_gym.deploy.client import DeployConnectionError, RemoteAgent

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}")
            try:
                RemoteAgent(self.url, timeout_s=1).close()
                return
            except DeployConnectionError:
                time.sleep(0.2)
        raise TimeoutError("the server did not come up")

    def signal(self, sig: int) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(sig)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self.log.close()


class Injector(threading.Thread):
    """Seeded faults at random times until :attr:`done` is set (each fault ends before it stops)."""

    def __init__(
        self, server: Server, seed: int, gap_s: tuple[float, float], warmup_s: float = 0.0
    ) -> None:
        super().__init__(daemon=True)
        self.warmup_s = warmup_s
        self.server, self.rng, self.gap_s = server, random.Random(seed), gap_s
        self.done = threading.Event()
        self.faults: list[dict] = []
        self.t0 = time.monotonic()

    def run(self) -> None:
        if self.done.wait(self.warmup_s):  # deploy imports and connects first
            return
        while not self.done.wait(self.rng.uniform(*self.gap_s)):
            kind = self.rng.choices(["pause", "kill", "outage"], weights=[3, 1, 1])[0]
            start = time.monotonic() - self.t0
            if kind == "kill":
                down = self.rng.uniform(0.0, 3.0)
                self.server.signal(signal.SIGKILL)
                self.server.proc.wait()
                time.sleep(down)
                self.server.start(wait=False)
                try:
                    self.server.wait_up()
                except (RuntimeError, TimeoutError) as err:
                    self.faults.append({"kind": kind, "t": start, "error": str(err)})
                    return
                fault = {"kind": kind, "t": start, "down_s": time.monotonic() - self.t0 - start}
            else:
                dur = self.rng.uniform(0.1, 8.0) if kind == "pause" else self.rng.uniform(8, 15)
                self.server.signal(signal.SIGSTOP)
                time.sleep(dur)
                self.server.signal(signal.SIGCONT)
                fault = {"kind": kind, "t": start, "down_s": dur}
            self.faults.append(fault)


def _deploy(args: argparse.Namespace, url: str, record: Path, episodes: int, env: dict) -> dict:
    cmd = [sys.executable, "-m", "fdvla_gym.cli", "deploy", "--policy", url, "--robot", ROBOT]
    cmd += ["--episodes", str(episodes), "--record", str(record), "--quiet"]
    cmd += ["--max-steps", str(args.max_steps)] if args.max_steps else []
    cmd += ["--no-realtime"] if args.no_realtime else []
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=args.run_timeout)
    out, err = proc.stdout, proc.stderr
    summary = None
    for line in out.splitlines():
        if line.startswith("{") and '"episodes"' in line:
            summary = json.loads(line)
    return {
        "rc": proc.returncode, "wall_s": time.monotonic() - t0, "summary": summary,
        "traceback": "Traceback" in err, "latched": "safety stop latched" in err,
        "error_lines": [ln for ln in err.splitlines() if ln.startswith("error:")],
        "stderr_tail": err[-2000:], "episode_lines": [ln for ln in out.splitlines() if ln.startswith("seed ")],
    }  # fmt: skip


def _refused(run: dict) -> bool:
    return (
        run["rc"] == 2
        and not run["episode_lines"]
        and any("cannot connect" in ln for ln in run["error_lines"])
    )


def _rearm(env: dict) -> int:
    cmd = [sys.executable, "-m", "fdvla_gym.cli", "deploy", "--rearm", "--robot", ROBOT]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120).returncode


def analyse(record: Path) -> dict:
    """Episodes (aborted marked) and motion on the hold ticks vs the policy's ticks."""
    from fdvla_gym import spec
    from fdvla_gym.data.reader import LeRobotV3Dataset

    ds = LeRobotV3Dataset(record)
    eps = ds.episodes
    state = np.asarray(ds.column(spec.STATE_FEATURE), float)
    action = np.asarray(ds.column(spec.ACTION_FEATURE), float)
    flags = np.asarray(ds.column("deploy.flags"), float)
    names = list(spec.STATE_NAMES)
    tcp = [names.index(k) for k in ("tcp.x", "tcp.y", "tcp.z")]
    vel = [i for i, k in enumerate(names) if k.endswith(".vel")]
    hold_cmd, hold_move, hold_vel, rest_move, rest_vel = [], [], [], [], []
    pol_move, pol_vel, excursion = [], [], []
    by_tick = [0.0] * SETTLE_TICKS  # max TCP step on the k-th tick of an outage
    for i in range(len(eps)):
        a, b = ds.episode_range(i)
        run_start = None  # first frame of the current run of hold ticks
        for t in range(a, b - 1):  # frame t's action moves the robot to frame t + 1's observation
            move = float(np.linalg.norm(state[t + 1, tcp] - state[t, tcp]))
            speed = float(np.abs(state[t + 1, vel]).max())
            if flags[t, 0] > 0.5:
                run_start = t if run_start is None else run_start
                hold_cmd.append(float(np.abs(action[t, :6]).max()))
                hold_move.append(move)
                hold_vel.append(speed)
                if t - run_start < SETTLE_TICKS:
                    by_tick[t - run_start] = max(by_tick[t - run_start], move)
                else:
                    rest_move.append(move)
                    rest_vel.append(speed)
                excursion.append(float(np.linalg.norm(state[t + 1, tcp] - state[run_start, tcp])))
            else:
                run_start = None
                pol_move.append(move)
                pol_vel.append(speed)
    aborted = eps["aborted"].fillna(False).astype(bool) if "aborted" in eps else None
    rows = []
    for i in range(len(eps)):
        row = eps.iloc[i]
        rows.append({
            "seed": int(row["seed"]), "frames": int(row["length"]) if "length" in eps else None,
            "success": bool(row["success"]), "latched": str(row.get("latched", "")),
            "aborted": bool(aborted.iloc[i]) if aborted is not None else False,
            "abort_reason": str(row.get("abort_reason", "") or ""),
        })  # fmt: skip

    def mx(xs: list[float]) -> float | None:
        return max(xs) if xs else None

    def p50(xs: list[float]) -> float | None:
        return float(np.median(xs)) if xs else None

    return {
        "episodes": rows, "hold_ticks": len(hold_move), "policy_ticks": len(pol_move),
        "hold_max_abs_cmd": mx(hold_cmd), "hold_max_tcp_step_m": mx(hold_move),
        "hold_p50_tcp_step_m": p50(hold_move), "hold_max_joint_speed": mx(hold_vel),
        "hold_max_excursion_m": mx(excursion), "hold_max_step_by_tick_m": by_tick, "rest_ticks": len(rest_move),
        "rest_max_tcp_step_m": mx(rest_move), "rest_max_joint_speed": mx(rest_vel),
        "policy_max_tcp_step_m": mx(pol_move), "policy_p50_tcp_step_m": p50(pol_move),
        "policy_max_joint_speed": mx(pol_vel),
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agent", default="smolvla")
    ap.add_argument("--preset", default="smoke")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--max-steps", type=int, default=60, help="per episode (0: the task's 150)")
    ap.add_argument(
        "--no-realtime", action="store_true", help="deploy --no-realtime (default: 20 Hz)"
    )
    ap.add_argument("--warmup", type=float, default=8.0, help="s before the first fault")
    ap.add_argument("--seed", type=int, default=0, help="the injector's seed")
    ap.add_argument("--gap", type=float, nargs=2, default=[2.0, 6.0], help="s between faults")
    ap.add_argument("--max-runs", type=int, default=40, help="deploy invocations at most")
    ap.add_argument("--run-timeout", type=float, default=600.0)
    ap.add_argument("--out", default="outputs/benchmarks/deploy_faults.json")
    args = ap.parse_args(argv)

    tmp = Path(tempfile.mkdtemp(prefix="deploy_faults_"))
    record = tmp / "record"
    env = dict(os.environ, FDVLA_GYM_DEPLOY_STATE=str(tmp / "latch.json"), OMP_NUM_THREADS="1")
    port = _free_port()
    server = Server(args.agent, args.preset, port, tmp / "server.log")
    server.start()
    injector = Injector(server, args.seed, tuple(args.gap), args.warmup)
    runs: list[dict] = []
    t0 = time.monotonic()
    injector.start()
    try:
        from fdvla_gym.deploy.record import recorded_seeds

        while len(runs) < args.max_runs:
            done = recorded_seeds(record) if record.exists() else set()
            if len(done) >= args.episodes:
                break
            run = _deploy(args, server.url, record, args.episodes - len(done), env)
            runs.append(run)
            print(f"deploy run {len(runs)}: rc {run['rc']}, {run['wall_s']:.1f} s, "
                  f"{len(run['episode_lines'])} episode(s), faults so far {len(injector.faults)}"
                  + (f", {run['error_lines'][-1]}" if run["error_lines"] else ""), flush=True)  # fmt: skip
            if run["rc"] == 3:
                run["rearm_rc"] = _rearm(env)
    finally:
        injector.done.set()
        injector.join(30)
        server.stop()
    total_s = time.monotonic() - t0
    analysis = analyse(record) if record.exists() else {"episodes": []}
    started = sum(len(r["episode_lines"]) for r in runs)
    checks = {
        "no_traceback": not any(r["traceback"] for r in runs),
        # a run refused at the start (the server unreachable: exit 2) has no episodes to sum up
        "summary_printed": all(r["summary"] is not None for r in runs if not _refused(r)),
        "exit_codes_documented": all(r["rc"] in (0, 2, 3) for r in runs),
        "exit_3_iff_latched": all((r["rc"] == 3) == r["latched"] for r in runs),
        "every_episode_recorded": len(analysis["episodes"]) == started,
        "complete_episodes": sum(not e["aborted"] for e in analysis["episodes"]),
        "no_motion_commanded_on_hold": (analysis.get("hold_max_abs_cmd") or 0.0) < 1e-6,
        "at_rest_after_settling": (analysis.get("rest_max_tcp_step_m") or 0.0) < REST_STEP_M,
    }
    payload = {
        "config": vars(args), "total_s": total_s, "faults": injector.faults, "checks": checks,
        "runs": [{k: v for k, v in r.items() if k != "stderr_tail"} for r in runs],
        "stderr_tails": [r["stderr_tail"] for r in runs if r["traceback"] or r["rc"] not in (0, 3)],
        "analysis": analysis, "tmpdir": str(tmp),
    }  # fmt: skip
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(payload, indent=2, default=str))
    print(_table(payload))
    print(f"wrote {out}")
    return 0 if all(v for k, v in checks.items() if k != "complete_episodes") else 1


def _table(p: dict) -> str:
    a, c = p["analysis"], p["checks"]
    kinds = {k: sum(f["kind"] == k for f in p["faults"]) for k in ("pause", "kill", "outage")}
    eps = a["episodes"]
    rcs = [r["rc"] for r in p["runs"]]
    bt = a.get("hold_max_step_by_tick_m") or [0.0] * SETTLE_TICKS

    def f(x: float | None, scale: float = 1.0, fmt: str = "{:.3g}") -> str:
        return "-" if x is None else fmt.format(x * scale)

    lines = [
        "| measure | value |", "|---|---|",
        f"| faults injected (pause / kill+restart / long outage) | {len(p['faults'])} ({kinds['pause']} / {kinds['kill']} / {kinds['outage']}) |",
        f"| deploy invocations (exit codes) | {len(rcs)} ({', '.join(f'{k}: {rcs.count(k)}' for k in sorted(set(rcs)))}) |",
        f"| episodes recorded (complete / aborted) | {len(eps)} ({sum(not e['aborted'] for e in eps)} / {sum(e['aborted'] for e in eps)}) |",
        f"| successes / latched episodes | {sum(e['success'] for e in eps)} / {sum(bool(e['latched']) for e in eps)} |",
        f"| hold ticks (policy missing) / policy ticks | {a.get('hold_ticks')} / {a.get('policy_ticks')} |",
        f"| max sent motion command on hold ticks | {f(a.get('hold_max_abs_cmd'))} |",
        f"| TCP step on hold ticks: max / p50 [mm] | {f(a.get('hold_max_tcp_step_m'), 1e3)} / {f(a.get('hold_p50_tcp_step_m'), 1e3)} |",
        f"| max TCP excursion from the stop point during an outage [mm] | {f(a.get('hold_max_excursion_m'), 1e3)} |",
        f"| max TCP step on outage tick 1 / 2 / 3 / 4-{SETTLE_TICKS} [mm] | {' / '.join(f(x, 1e3) for x in (*bt[:3], max(bt[3:])))} |",
        f"| hold ticks >= {SETTLE_TICKS} into an outage: n / max TCP step [mm] / max joint speed [rad/s] | {a.get('rest_ticks')} / {f(a.get('rest_max_tcp_step_m'), 1e3)} / {f(a.get('rest_max_joint_speed'))} |",
        f"| TCP step on policy ticks: max / p50 [mm] | {f(a.get('policy_max_tcp_step_m'), 1e3)} / {f(a.get('policy_p50_tcp_step_m'), 1e3)} |",
        f"| max joint speed, hold / policy ticks [rad/s] | {f(a.get('hold_max_joint_speed'))} / {f(a.get('policy_max_joint_speed'))} |",
        f"| wall time [s] | {p['total_s']:.0f} |",
    ]  # fmt: skip
    lines += [f"| check: {k} | {v} |" for k, v in c.items()]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
