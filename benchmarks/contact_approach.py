"""Contact approach: the force a press reaches on the sim PressButton, with the safety layer's
contact-approach limit on or off, for a few downward approach speeds.

Per seed: the sim robot (``SimRobot``, state observation, the UR5e force sensor) behind a
``SafetyLayer`` moves the TCP 3 cm above the button cap, settles, then is commanded straight down
at ``speed`` mm per control tick (20 Hz) until the button's latch gives, the safety layer
latches (force limit, 45 N) or the sim's protective stop (50 N filtered) trips. Measured from the
true wrench (every physics substep): the force at first contact (the peak over the first three
ticks from the first tick the tool touches the cap), the peak until the end, the force when the latch gave,
and how the press ended (the button latched; the safety layer latched; whether the sim's
protective stop tripped, also on the tick the button latched).

Limit settings: ``off`` (contact thresholds out of reach, no surface), ``on`` (the defaults:
downward motion capped at 1 mm/step at |F| >= 8 N or rising >= 6 N/step) and ``on+surface``
(also ``surface_z`` = the cap top, as ``deploy --surface-z`` declares it: 1 mm/step within 2 cm
above it). Every command still passes the 15 mm/step motion cap.

Writes ``outputs/benchmarks/contact_approach.json`` and prints a table (medians over seeds).

    python benchmarks/contact_approach.py                 # 3 speeds x 3 settings x 10 seeds (~1 min)
    python benchmarks/contact_approach.py --speeds 1 5 15 --seeds 5
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")

SETTINGS = ("off", "on", "on+surface")


def press(seed: int, speed_mm: float, setting: str, max_ticks: int = 400) -> dict:
    from fdvla_gym.deploy.robots.sim import SimRobot
    from fdvla_gym.deploy.safety import SafetyLayer, SafetyLimits

    if setting == "off":
        limits = SafetyLimits(contact_force_n=1e9, contact_force_rate_n=1e9)
    else:
        limits = SafetyLimits()
    robot = SimRobot("PressButton", obs_mode="state", force_sensor="ur5e", max_episode_steps=10**6)
    safe = SafetyLayer(robot, limits)
    try:
        safe.reset(seed)
        env = robot.env.unwrapped
        task = env.task
        base = env.robot.base_position
        button = np.array([task.params["button_x"], task.params["button_y"]]) - base[:2]
        cap_top = task.cap_top_z() - base[2]
        if setting == "on+surface":
            limits.surface_z = float(cap_top)
        scale = robot.action_scale.translation_m
        goal = np.array([*button, cap_top + 0.03])
        for _ in range(200):  # above the cap, then settle
            pos, _ = safe.reference_pose()
            delta = goal - pos
            if np.linalg.norm(delta) < 5e-4:
                break
            _send(safe, delta / scale)
        for _ in range(10):
            _send(safe, np.zeros(3))
        forces: list[float] = []  # per tick: peak true |F| over its physics substeps
        latch_tick = first = None
        end, protective = "ticks", False
        for tick in range(max_ticks):
            _send(safe, np.array([0.0, 0.0, -speed_mm * 1e-3 / scale]))
            info = robot.status()["info"]
            protective = protective or bool(info.get("protective_stop"))
            forces.append(
                float(np.linalg.norm(np.asarray(info["force_true"])[:, :3], axis=1).max())
            )
            if first is None and task.tool_clearance() <= 0.0:  # the tool touches the cap
                first = tick
            if latch_tick is None and task.latched:
                latch_tick = tick
                end = "button latched"
                break
            if safe.latched is not None:
                end = f"safety {safe.latched.kind}" + (
                    " (protective stop)" if info.get("protective_stop") else ""
                )
                break
        f = np.asarray(forces)
        return {
            "seed": seed, "speed_mm": speed_mm, "setting": setting, "end": end,
            "latched_button": latch_tick is not None, "protective_stop": protective,
            "safety_latch": None if safe.latched is None else safe.latched.kind,
            "first_contact_n": None if first is None else float(f[first:first + 3].max()),
            "peak_n": float(f.max()) if f.size else 0.0,
            "latch_force_n": None if latch_tick is None else float(f[latch_tick]),
            "button_latch_force_n": float(task.params["latch_force"]),
            "ticks_in_contact": None if first is None else len(f) - first,
        }  # fmt: skip
    finally:
        safe.disconnect()


def _send(safe, delta: np.ndarray) -> None:
    action = np.zeros(7, np.float32)
    action[:3] = np.clip(delta, -1.0, 1.0)
    safe.send_action(action)


def _median(xs: list) -> float | None:
    xs = [x for x in xs if x is not None]
    return float(np.median(xs)) if xs else None


def summarise(rows: list[dict]) -> list[dict]:
    out = []
    keys = sorted({(r["speed_mm"], SETTINGS.index(r["setting"])) for r in rows})
    for speed, si in keys:
        rs = [r for r in rows if r["speed_mm"] == speed and r["setting"] == SETTINGS[si]]
        out.append({
            "speed_mm": speed, "setting": SETTINGS[si], "n": len(rs),
            "first_contact_n": _median([r["first_contact_n"] for r in rs]),
            "peak_n": _median([r["peak_n"] for r in rs]),
            "peak_max_n": max(r["peak_n"] for r in rs),
            "latch_force_n": _median([r["latch_force_n"] for r in rs]),
            "latched_button": sum(r["latched_button"] for r in rs),
            "stops": sum(bool(r["protective_stop"] or r["safety_latch"]) for r in rs),
            "ticks_in_contact": _median([r["ticks_in_contact"] for r in rs]),
        })  # fmt: skip
    return out


def table(summary: list[dict]) -> str:
    def f(x: float | None) -> str:
        return "-" if x is None else f"{x:.1f}"

    lines = [
        "| approach [mm/tick] | limit | first contact [N] | peak [N] (max) | at the latch [N] "
        "| button latched / stopped | ticks in contact |",
        "|---|---|---|---|---|---|---|",
    ]
    for s in summary:
        lines.append(
            f"| {s['speed_mm']:g} | {s['setting']} | {f(s['first_contact_n'])} | "
            f"{f(s['peak_n'])} ({f(s['peak_max_n'])}) | {f(s['latch_force_n'])} | "
            f"{s['latched_button']}/{s['n']} / {s['stops']} | {f(s['ticks_in_contact'])} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--speeds", type=float, nargs="*", default=[1.0, 5.0, 15.0])
    ap.add_argument("--settings", nargs="*", default=list(SETTINGS), choices=SETTINGS)
    ap.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1 per cell")
    ap.add_argument("--out", default="outputs/benchmarks/contact_approach.json")
    args = ap.parse_args(argv)
    rows = [
        press(seed, speed, setting)
        for speed in args.speeds
        for setting in args.settings
        for seed in range(args.seeds)
    ]
    summary = summarise(rows)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"config": vars(args), "summary": summary, "rows": rows}, indent=2))
    print(table(summary))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
