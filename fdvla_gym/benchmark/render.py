"""The benchmark's tables (``benchmark.md``) and bar chart (``benchmark.png``), made only from
the summary that ``benchmark.json`` holds."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fdvla_gym.benchmark.protocol import PRESETS


def _pct(x: float) -> str:
    return f"{x:.0%}"


def fmt_cell(cell: dict[str, Any] | None) -> str:
    """``successes/episodes (rate, low–high)`` for one seed; ``rate (low–high) [per-seed]``
    for several; ``–`` for a cell not finished."""
    if cell is None:
        return "–"
    low, high = cell["ci_95"]
    if len(cell["seeds"]) == 1:
        return f"{cell['successes']}/{cell['episodes']} ({_pct(cell['rate'])}, {_pct(low)}–{_pct(high)})"
    seeds = ", ".join(_pct(r) for r in cell["per_seed_rates"])
    return f"{_pct(cell['rate'])} ({_pct(low)}–{_pct(high)}) [{seeds}]"


def fmt_mean(mean: dict[str, Any] | None) -> str:
    """A row's mean over tasks: ``rate (low–high)``; ``–`` unless every task has its cell."""
    if mean is None:
        return "–"
    low, high = mean["ci_95"]
    return f"{mean['rate']:.1%} ({_pct(low)}–{_pct(high)})"


def fmt_params(params: dict[str, int] | None) -> str:
    """Total parameters in millions, with the Force Distillation Module's share where it has
    one; ``–`` for agents without a network."""
    if not params or not params.get("total"):
        return "–"
    text = f"{params['total'] / 1e6:.2f} M"
    if params.get("fdm"):
        text += f" (FDM {params['fdm'] / params['total']:.0%})"
    return text


def fmt_diff(diff: dict[str, Any] | None) -> str:
    """``+12.0 (3.1 to 20.5) *`` in percentage points; ``*``: the 95% interval excludes 0."""
    if diff is None:
        return "–"
    low, high = diff["ci_95"]
    mark = " *" if diff["significant"] else ""
    return f"{diff['diff'] * 100:+.1f} ({low * 100:+.1f} to {high * 100:+.1f}){mark}"


def fmt_time_to_success(tts: dict[str, Any] | None) -> str:
    """``median steps of the successes / time-out share``, e.g. ``37 / 10%`` (``– / 100%``
    without a success); ``–`` for a cell not finished or without per-episode steps."""
    if tts is None:
        return "–"
    median = "–" if tts["median_steps"] is None else f"{tts['median_steps']:.0f}"
    return f"{median} / {_pct(tts['timeout_share'])}"


def _time_to_success(summary: dict[str, Any]) -> list[str]:
    """One table of every row with a cell (an agent and mode once, under its first label):
    per task, the median steps of the successful episodes and the share of episodes that ended
    by time-out."""
    tasks = summary["tasks"]
    rows: dict[tuple[str, str], dict[str, Any]] = {}
    for table in ("reference", "main", "ablation", "generalisation"):
        for r in summary["tables"][table]:
            if any(r["cells"].values()):
                rows.setdefault((r["agent"], r["mode"]), r)
    if not rows:
        return []
    lines = ["## Time to success", "",
             "Median steps of the successful episodes (pooled over training seeds) / share of "
             "the episodes that ended by time-out (at the step limit, without success and "
             "without a protective stop), on the cells' episodes.", "",
             "| model | " + " | ".join(tasks) + " |", "|---" * (len(tasks) + 1) + "|"]  # fmt: skip
    for row in rows.values():
        cells = " | ".join(
            fmt_time_to_success((row["cells"][t] or {}).get("time_to_success")) for t in tasks
        )
        lines.append(f"| {row['label']} | {cells} |")
    return lines + [""]


def _rate_table(rows: list[dict[str, Any]], tasks: list[str], all_column: int | None) -> list[str]:
    head = "| model | params | seeds | " + " | ".join(tasks) + " | mean |"
    extra = f" mean, {all_column} episodes |" if all_column else ""
    lines = [head + extra, "|---" * (len(tasks) + 4 + bool(all_column)) + "|"]
    for row in rows:
        seeds = "/".join(str(n) for n in row["seeds"]) or "–"
        cells = " | ".join(fmt_cell(row["cells"][t]) for t in tasks)
        line = f"| {row['label']} | {fmt_params(row['parameters'])} | {seeds} | {cells} | {fmt_mean(row['mean'])} |"
        if all_column:
            line += f" {fmt_mean(row.get('mean_all'))} |"
        lines.append(line)
    return lines


def _diff_table(comparisons: list[dict[str, Any]], tasks: list[str]) -> list[str]:
    lines = ["| difference | " + " | ".join(tasks) + " | mean |", "|---" * (len(tasks) + 2) + "|"]
    for c in comparisons:
        cells = " | ".join(fmt_diff(c["per_task"][t]) for t in tasks)
        lines.append(f"| {c['label']} | {cells} | {fmt_diff(c['mean'])} |")
    return lines


def _section(title: str, summary: dict, table: str, how_to_run: str) -> list[str]:
    rows = summary["tables"][table]
    tasks = summary["tasks"]
    if not any(c for r in rows for c in r["cells"].values()):
        return [f"## {title}", "", f"Not run yet: `{how_to_run}`.", ""]
    cfg = PRESETS[summary["preset"]]
    all_column = cfg.episodes if cfg.headline < cfg.episodes else None
    lines = [f"## {title}", "", *_rate_table(rows, tasks, all_column), ""]
    diffs = [
        c for c in summary["comparisons"].get(table, []) if c["mean"] or any(c["per_task"].values())
    ]
    if diffs:
        lines += ["Paired differences (percentage points, 95% interval; * excludes 0):", "",
                  *_diff_table(diffs, tasks), ""]  # fmt: skip
    return lines


def _sensor_free(summary: dict[str, Any]) -> str:
    """The run's agents that the registry calls sensor-free (``AgentInfo.sensor_free``)."""
    from fdvla_gym.benchmark.protocol import sensor_free_agents

    names = [a for a in summary.get("agents", ()) if a in sensor_free_agents()]
    return ", ".join(names) or "none in this run"


def _header(summary: dict[str, Any]) -> list[str]:
    cfg = PRESETS[summary["preset"]]
    families = ", ".join(f"{agent}: {len(s)}" for agent, s in cfg.family_seeds)
    seeds = f"{len(cfg.train_seeds)} training seed(s) per agent x task" + (
        f" ({families})" if families else ""
    )
    return [
        f"# fdvla-gym benchmark — preset `{summary['preset']}`",
        "",
        f"{cfg.demos} demos per task; {cfg.episodes} evaluation episodes per cell on the fixed "
        f"evaluation seeds {cfg.eval_seed_start}–{cfg.eval_seed_start + cfg.episodes - 1}, the "
        f"same for every agent (cells show the first {cfg.headline}); {seeds}; training preset "
        f"`{cfg.train_preset}`. A cell of one seed: successes/episodes (rate, 95% Wilson "
        "interval); of several: mean over seeds (95% bootstrap interval over seeds and "
        "episodes) [per-seed rates]. Agents that never read force run sensor-free "
        f'(`force_sensor="none"`: {_sensor_free(summary)}); the others read the simulated UR5e '
        "sensor.",
        "",
    ]


def _failures(summary: dict[str, Any]) -> list[str]:
    if not summary.get("failures"):
        return []
    lines = ["## Failed cells (re-run to retry; the other cells are kept)", ""]
    lines += [f"- `{f['job']}`: {f['error']}" for f in summary["failures"]]
    return lines + [""]


def _stale_reference(summary: dict[str, Any]) -> list[str]:
    stale = summary.get("stale_reference", [])
    if not stale:
        return []
    names = ", ".join(f"`{name}`" for name in stale)
    return [f"Stale reference cells, computed by older task, env or expert code and left out of "
            f"the tables (the next run evaluates them again): {names}.", ""]  # fmt: skip


def _tracking(summary: dict[str, Any]) -> list[str]:
    rows = summary.get("force_tracking", [])
    lines = ["## Force-token tracking (FDM agents, evaluation rollouts)", ""]
    if not rows:
        return lines + ["No FDM agent evaluated yet.", ""]
    lines += ["Linear read-outs of the true wrench, fitted on half of the rollouts' steps and scored "
              "on the other half: from the predicted token f_pF, and from the agent's state "
              "vector on the same steps (the floor without vision or the FDM).", "",
              "| agent | task | seed | cos(f_pF, f_aF) | R^2 from f_pF (fx, fy, fz mean) | "
              "R^2 of fz from f_pF | R^2 of fz from the state | status |",
              "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        r2, fz, state_fz = _r2(r["r2"]), _r2(r.get("r2_fz")), _r2(r.get("r2_state_fz"))
        status = (
            "current"
            if not r["stale"]
            else "STALE: older tracking code, recomputed on the next run"
        )
        lines.append(
            f"| {r['agent']} | {r['task']} | {r['seed']} | {r['cosine']:.3f} | {r2} | {fz} | "
            f"{state_fz} | {status} |"
        )
    return lines + [""]


def _r2(x: float | None) -> str:
    return "–" if x is None else f"{x:.3f}"


def _ratio(x: float | None) -> str:
    return "–" if x is None else f"{x:.2f}"


def _sensitivity(summary: dict[str, Any]) -> list[str]:
    rows = summary.get("force_sensitivity", [])
    lines = ["## Force sensitivity (agents that read or distil the force, at the demos' contact "
             "event)", ""]  # fmt: skip
    if not rows:
        return lines + ["No force-reading or force-distilling agent evaluated yet.", ""]
    lines += ["Ratios of the policy's first-action change to the expert's label change "
              "(`fdvla_gym.force_sensitivity`): *force-only* swaps in the force window from "
              "after the event, *full* the whole observation, *token* the FDM's predicted "
              "token change over the true one's.", "",
              "| agent | task | seed | demos | expert Δ | force-only | full | token | status |",
              "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        status = "current" if not r["stale"] else "STALE: older probe code, redone on the next run"
        lines.append(f"| {r['agent']} | {r['task']} | {r['seed']} | {r['episodes']} | "
                     f"{r['expert']:.3f} | {_ratio(r['force_only_ratio'])} | "
                     f"{_ratio(r['full_ratio'])} | {_ratio(r['token_ratio'])} | {status} |")  # fmt: skip
    return lines + [""]


def _wall_times(summary: dict[str, Any]) -> list[str]:
    lines = ["## Wall time per cell", "", "| agent | task | mode | seed | train s | eval s |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for c in summary["cells"]:
        lines.append(f"| {c['agent']} | {c['task']} | {c['mode']} | {c.get('seed', 0)} | "
                     f"{c.get('train_wall_time_s', 0):.0f} | {c['wall_time_s']:.0f} |")  # fmt: skip
    return lines + [""]


def render_markdown(summary: dict[str, Any]) -> str:
    """``benchmark.md``: reference rows, main, ablation and generalisation tables with paired
    differences, time to success, force-token tracking and force sensitivity (stale results
    marked), wall time per cell."""
    full = f"fdvla-gym benchmark --preset {summary['preset']} --jobs 2"
    lines = [
        *_header(summary),
        *_failures(summary),
        *_section("Reference rows (scripted experts and random, same evaluation seeds)", summary,
                  "reference", full),
        *_stale_reference(summary),
        *_section("Main results", summary, "main", full),
        *_section("Ablation of the Force Distillation Module", summary, "ablation", full),
        *_section("Generalisation", summary, "generalisation", full),
        *_time_to_success(summary),
        *_tracking(summary),
        *_sensitivity(summary),
        *_wall_times(summary),
    ]  # fmt: skip
    return "\n".join(lines).rstrip() + "\n"


def plot_results(summary: dict[str, Any], path: str | Path) -> Path:
    """Grouped bar chart like the paper's results figure: tasks x agents (reference and main
    rows that have cells), 95% interval error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    tasks = summary["tasks"]
    rows = [r for t in ("reference", "main") for r in summary["tables"][t]
            if any(r["cells"].values())]  # fmt: skip
    fig, ax = plt.subplots(figsize=(2.2 + 1.6 * len(tasks), 3.6), dpi=120)
    width = 0.8 / max(len(rows), 1)
    x = np.arange(len(tasks))
    for i, row in enumerate(rows):
        cells = [row["cells"][t] for t in tasks]
        rates = np.array([c["rate"] if c else 0.0 for c in cells]) * 100
        lows = np.array([c["ci_95"][0] if c else 0.0 for c in cells]) * 100
        highs = np.array([c["ci_95"][1] if c else 0.0 for c in cells]) * 100
        ax.bar(x + (i - (len(rows) - 1) / 2) * width, rates, width,
               yerr=[np.maximum(rates - lows, 0), np.maximum(highs - rates, 0)], capsize=2, label=row["label"])  # fmt: skip
    ax.set_xticks(x, tasks)
    ax.set_ylabel("success rate [%]")
    ax.set_ylim(0, 105)
    ax.set_title(f"fdvla-gym benchmark ({summary['preset']})")
    if rows:  # no cells yet: an empty chart, not a legend without entries
        ax.legend(fontsize=6, ncol=3, loc="upper right")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
