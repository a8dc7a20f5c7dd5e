"""The paper's comparison in simulation: ``fdvla-gym benchmark --preset smoke|cpu|paper``.

For every task it collects the demos it lacks, trains every agent it needs, evaluates each
(agent x task x mode) cell on fixed evaluation seeds, and writes ``benchmark.md`` (main,
ablation and generalisation tables with 95% Wilson intervals), ``benchmark.json`` and a grouped
bar chart ``benchmark.png``. Finished steps are kept on disk and skipped on re-run, so a long
preset can be completed over several runs::

    <out>/data/<task>/                      demos (LeRobot v3 layout, with point clouds for DP3)
    <out>/checkpoints/<agent>/<task>/       training runs (resumable)
    <out>/cells/train__<agent>__<task>.json finished training (checkpoint path, wall time)
    <out>/cells/eval__<agent>__<task>__<mode>.json   finished evaluation cell

Every cell records the preset and the protocol (demos, episodes, image size, episode limit,
training preset and steps) that produced it. A run or a ``--report-only`` refuses an output
directory holding cells of another preset or protocol (:class:`BenchmarkError`), and
``--report-only`` on a directory without finished cells is an error, not an empty report.

FD-VLA is evaluated in the sensor-free profile (``force_sensor="none"``): that is its
deployment setting. Agents that read force are evaluated with the realistic ``ur5e`` sensor.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from fdvla_gym.evaluate import wilson_interval
from fdvla_gym.spec import TASK_NAMES

MAIN_AGENTS: tuple[str, ...] = ("fdvla", "smolvla", "smolvla_force", "pi0", "pi0_force", "dp3")
# the paper's ablation of the Force Distillation Module
ABLATION: tuple[tuple[str, str], ...] = (
    ("w/o FDM", "smolvla_force"),
    ("FDM w/ force token", "fdvla_force_token"),
    ("FDM w/ learnable token", "fdvla"),
)
GENERALISATION_MODES: tuple[str, ...] = ("novel_background", "visual_perturbation")
SENSOR_FREE_AGENTS = frozenset({"fdvla", "smolvla", "pi0"})
DISTILLING_AGENTS = frozenset({"fdvla", "fdvla_force_token"})


class BenchmarkError(ValueError):
    """The benchmark's output directory cannot be used as asked (foreign cells, no cells)."""


@dataclass(frozen=True)
class BenchmarkPreset:
    train_preset: str
    demos: int
    episodes: int
    image_size: int
    workers: int
    generalisation_agents: tuple[str, ...]
    max_episode_steps: int | None = None  # None: the registered limit
    train_steps: int | None = None  # None: the training preset's


PRESETS: dict[str, BenchmarkPreset] = {
    # a pipeline check: tiny models, 2 demos, 2 short episodes per cell
    "smoke": BenchmarkPreset("smoke", demos=2, episodes=2, image_size=32, workers=1,
                             generalisation_agents=("fdvla",), max_episode_steps=40),
    # sized for a 2-core machine; resumable over several runs
    "cpu": BenchmarkPreset("cpu", demos=50, episodes=30, image_size=64, workers=2,
                           generalisation_agents=("fdvla", "smolvla")),
    # the paper's protocol: 50 demos, 30 episodes per task, paper-scale models (GPU)
    "paper": BenchmarkPreset("paper", demos=50, episodes=30, image_size=128, workers=8,
                             generalisation_agents=("fdvla", "smolvla", "pi0")),
}  # fmt: skip


# what makes two cells comparable (the worker count and the agent lists do not change a cell)
PROTOCOL_KEYS = ("train_preset", "demos", "episodes", "image_size", "max_episode_steps",
                 "train_steps")  # fmt: skip


def protocol_of(preset: str) -> dict[str, Any]:
    """The preset's name and the settings that determine its cells' results."""
    cfg = asdict(PRESETS[preset])
    return {"preset": preset, **{k: cfg[k] for k in PROTOCOL_KEYS}}


def _mismatch(cell: dict, protocol: dict[str, Any]) -> str | None:
    recorded = cell.get("benchmark_protocol")
    if not isinstance(recorded, dict):
        return "records no preset (written by an older fdvla-gym)"
    if recorded.get("preset") != protocol["preset"]:
        return f"is of preset {recorded.get('preset')!r}"
    diff = [
        f"{k}={recorded.get(k)!r} (now {v!r})" for k, v in protocol.items() if recorded.get(k) != v
    ]
    return (
        f"was made with preset {protocol['preset']!r} as it was then: {', '.join(diff)}"
        if diff
        else None
    )


def load_cells(cells_dir: Path, protocol: dict[str, Any], kind: str = "eval") -> list[dict]:
    """The finished ``kind`` cells in ``cells_dir``; :class:`BenchmarkError` if any was made with
    another preset or protocol (they are never reported as this preset's)."""
    cells, foreign = [], []
    for path in sorted(cells_dir.glob(f"{kind}__*.json")):
        cell = _read_json(path)
        if cell is None:
            continue
        why = _mismatch(cell, protocol)
        (foreign.append(f"{path.name} {why}") if why else cells.append(cell))
    if foreign:
        raise BenchmarkError(
            f"{cells_dir} holds {len(foreign)} cell(s) not made with preset {protocol['preset']!r} "
            f"(e.g. {foreign[0]}); use that cell's --preset, or another --out"
        )
    return cells


def _agents_needed(preset: BenchmarkPreset, agents: list[str] | None) -> list[str]:
    names = list(MAIN_AGENTS) + [a for _, a in ABLATION if a not in MAIN_AGENTS]
    if agents:
        unknown = sorted(set(agents) - set(names))
        if unknown:
            raise ValueError(
                f"benchmark agents {unknown} are not part of the comparison; choose from {names}"
            )
        names = [a for a in names if a in agents]
    return names


def _write_json(path: Path, payload: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(payload, indent=2, default=str))
    tmp.replace(path)


def _read_json(path: Path) -> Any | None:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None  # missing or half-written: the cell is redone


def run_benchmark(
    preset: str = "smoke",
    out: str | Path = "results",
    tasks: list[str] | None = None,
    agents: list[str] | None = None,
    progress: bool = True,
    report_only: bool = False,
) -> dict[str, Any]:
    """Run (or resume) the benchmark; returns the summary that ``benchmark.json`` holds.

    ``report_only`` writes the tables, JSON and chart from the cells finished so far and runs
    nothing (e.g. after interrupting a long preset).
    """
    from fdvla_gym.data import collect
    from fdvla_gym.envs.registration import task_name_for
    from fdvla_gym.evaluate import evaluate
    from fdvla_gym.train import latest_checkpoint, train_agent

    if preset not in PRESETS:
        raise ValueError(f"unknown benchmark preset {preset!r}; choose one of {sorted(PRESETS)}")
    cfg = PRESETS[preset]
    out = Path(out)
    task_names = [task_name_for(t) for t in (tasks or TASK_NAMES)]
    agent_names = _agents_needed(cfg, agents)
    cells_dir = out / "cells"
    protocol = protocol_of(preset)
    load_cells(cells_dir, protocol, "train")  # refuse foreign cells before any work
    if not load_cells(cells_dir, protocol, "eval") and report_only:
        raise BenchmarkError(
            f"{cells_dir} holds no finished evaluation cells, nothing to report; run "
            f"'fdvla-gym benchmark --preset {preset} --out {out}' first"
        )
    activity = {"collected": [], "trained": [], "evaluated": [], "skipped": []}
    started = time.perf_counter()

    for task in [] if report_only else task_names:
        data_dir = out / "data" / task
        report = collect(
            task,
            cfg.demos,
            data_dir,
            seed_start=0,
            image_size=cfg.image_size,
            obs_mode="pointcloud",
            progress=progress,
        )
        if report["episodes_saved"]:
            activity["collected"].append(task)
        for agent in agent_names:
            train_cell = cells_dir / f"train__{agent}__{task}.json"
            trained = _read_json(train_cell)
            if trained is None:
                t0 = time.perf_counter()
                run_dir = out / "checkpoints" / agent / task
                resume = latest_checkpoint(run_dir) is not None
                result = train_agent(
                    agent,
                    data_dir,
                    preset=cfg.train_preset,
                    steps=cfg.train_steps,
                    out_dir=run_dir,
                    resume=resume,
                    overwrite=not resume,  # a run stopped before its first checkpoint restarts
                    seed=0,
                    progress=progress,
                )
                # a resumed run counts the training time of the runs before it
                wall_s = time.perf_counter() - t0 + result.get("resumed_elapsed_s", 0.0)
                summary = {k: v for k, v in result.items() if k != "agent"}
                trained = {"agent": agent, "task": task, "checkpoint": str(result["checkpoint"]),
                           "train_wall_time_s": wall_s, "summary": summary, "preset": preset,
                           "benchmark_protocol": protocol}  # fmt: skip
                _write_json(train_cell, trained)
                activity["trained"].append(f"{agent}/{task}")
            else:
                activity["skipped"].append(f"train {agent}/{task}")
            modes = ["default"] + (
                list(GENERALISATION_MODES) if agent in cfg.generalisation_agents else []
            )
            for mode in modes:
                eval_cell = cells_dir / f"eval__{agent}__{task}__{mode}.json"
                if _read_json(eval_cell) is not None:
                    activity["skipped"].append(f"eval {agent}/{task}/{mode}")
                    continue
                sensor = "none" if agent in SENSOR_FREE_AGENTS else "ur5e"
                result = evaluate(
                    trained["checkpoint"],
                    task,
                    episodes=cfg.episodes,
                    workers=cfg.workers,
                    appearance=mode,
                    force_sensor=sensor,
                    image_size=cfg.image_size,
                    max_episode_steps=cfg.max_episode_steps,
                    force_tracking_episodes=1
                    if (mode == "default" and agent in DISTILLING_AGENTS)
                    else 0,
                )
                result.update(agent=agent, mode=mode, train_wall_time_s=trained["train_wall_time_s"],
                              preset=preset, benchmark_protocol=protocol)  # fmt: skip
                _write_json(eval_cell, result)
                activity["evaluated"].append(f"{agent}/{task}/{mode}")

    cells = load_cells(cells_dir, protocol, "eval")
    summary = {
        "preset": preset,
        "protocol": protocol,
        "config": asdict(cfg),
        "tasks": task_names,
        "agents": agent_names,
        "cells": [{k: v for k, v in c.items() if k != "per_episode"} for c in cells],
        "activity": activity,
        "wall_time_s": time.perf_counter() - started,
    }
    _write_json(out / "benchmark.json", summary)
    (out / "benchmark.md").write_text(render_markdown(summary))
    plot_results(summary, out / "benchmark.png")
    if progress:
        print((out / "benchmark.md").read_text())
    return summary


# ----------------------------------------------------------------------------- reports


def _lookup(summary: dict, agent: str, task: str, mode: str = "default") -> dict | None:
    for cell in summary["cells"]:
        if cell["agent"] == agent and cell["task"] == task and cell["mode"] == mode:
            return cell
    return None


def _fmt(cell: dict | None) -> str:
    if cell is None:
        return "–"
    low, high = cell["wilson_95"]
    return (
        f"{cell['successes']}/{cell['episodes']} ({cell['success_rate']:.0%}, {low:.0%}–{high:.0%})"
    )


def _mean(cells: list[dict | None]) -> str:
    done = [c for c in cells if c is not None]
    if not done or len(done) < len(cells):
        return "–"
    successes, episodes = sum(c["successes"] for c in done), sum(c["episodes"] for c in done)
    low, high = wilson_interval(successes, episodes)
    return f"{successes / episodes:.1%} ({low:.0%}–{high:.0%})"


def _table(rows: list[tuple[str, str, str]], summary: dict) -> list[str]:
    tasks = summary["tasks"]
    lines = ["| model | " + " | ".join(tasks) + " | mean |", "|---" * (len(tasks) + 2) + "|"]
    for label, agent, mode in rows:
        cells = [_lookup(summary, agent, t, mode) for t in tasks]
        lines.append(f"| {label} | " + " | ".join(_fmt(c) for c in cells) + f" | {_mean(cells)} |")
    return lines


def render_markdown(summary: dict) -> str:
    agents = summary["agents"]
    cfg = summary["config"]
    lines = [
        f"# fdvla-gym benchmark — preset `{summary['preset']}`",
        "",
        f"{cfg['demos']} demos per task, {cfg['episodes']} evaluation episodes per cell (fixed evaluation "
        f"seeds), training preset `{cfg['train_preset']}`. Cells: successes/episodes (rate, 95% Wilson "
        'interval). FD-VLA, SmolVLA and pi0 run sensor-free (`force_sensor="none"`); the force '
        "baselines read the simulated UR5e sensor.",
        "",
        "## Main results",
        "",
        *_table([(a, a, "default") for a in MAIN_AGENTS if a in agents], summary),
        "",
        "## Ablation of the Force Distillation Module",
        "",
        *_table([(label, a, "default") for label, a in ABLATION if a in agents], summary),
        "",
        "## Generalisation",
        "",
        *_table(
            [
                (f"{a} ({m})", a, m)
                for a in cfg["generalisation_agents"]
                if a in agents
                for m in ("default", *GENERALISATION_MODES)
            ],
            summary,
        ),  # fmt: skip
        "",
        "## Force-token tracking (FDM agents, one rollout per task)",
        "",
        "| agent | task | cos(f_pF, f_aF) | linear read-out R^2 (fx, fy, fz mean) |",
        "|---|---|---|---|",
        *[
            f"| {c['agent']} | {c['task']} | {c['force_tracking']['cosine_mean']:.3f} | "
            f"{c['force_tracking']['readout_r2_force_mean']:.3f} |"
            for c in summary["cells"]
            if c.get("force_tracking")
            and c["force_tracking"].get("readout_r2_force_mean") is not None
        ],
        "",
        "## Wall time per cell",
        "",
        "| agent | task | mode | train s | eval s |",
        "|---|---|---|---|---|",
    ]
    for c in summary["cells"]:
        lines.append(
            f"| {c['agent']} | {c['task']} | {c['mode']} | {c.get('train_wall_time_s', 0):.0f} | {c['wall_time_s']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def plot_results(summary: dict, path: str | Path) -> Path:
    """Grouped bar chart like the paper's results figure: tasks x agents, Wilson error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    tasks = summary["tasks"]
    agents = [a for a in MAIN_AGENTS if a in summary["agents"]]
    fig, ax = plt.subplots(figsize=(2.2 + 1.6 * len(tasks), 3.6), dpi=120)
    width = 0.8 / max(len(agents), 1)
    x = np.arange(len(tasks))
    for i, agent in enumerate(agents):
        rates, lows, highs = [], [], []
        for task in tasks:
            cell = _lookup(summary, agent, task)
            rate = cell["success_rate"] if cell else 0.0
            low, high = cell["wilson_95"] if cell else (0.0, 0.0)
            rates.append(rate * 100)
            lows.append((rate - low) * 100)
            highs.append((high - rate) * 100)
        ax.bar(
            x + (i - (len(agents) - 1) / 2) * width,
            rates,
            width,
            yerr=[lows, highs],
            capsize=2,
            label=agent,
        )
    ax.set_xticks(x, tasks)
    ax.set_ylabel("success rate [%]")
    ax.set_ylim(0, 105)
    ax.set_title(f"fdvla-gym benchmark ({summary['preset']})")
    ax.legend(fontsize=7, ncol=3, loc="upper right")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
