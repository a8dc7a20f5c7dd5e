"""The lever table of issue 21: each training lever against the current cpu recipe, paired.

Every cell is one ``benchmarks/smolvla_bisect.py`` run named ``<tag>_<agent>_<lever>_s<seed>``
(``tag``: pb / ip / cw; ``lever``: ``base`` is the current cpu recipe) under ``--runs``::

    B="python benchmarks/smolvla_bisect.py --out outputs/levers"
    $B --name pb_smolvla_base_s0   --data data/pb64 --task PressButton --seed 0
    $B --name pb_smolvla_nas1_s0   --data data/pb64 --task PressButton --seed 0 --set n_action_steps=1
    $B --name pb_smolvla_dart10_s0 --data data/pb64_dart10 --task PressButton --seed 0
    $B --name pb_smolvla_shift4_s0 --data data/pb64 --task PressButton --seed 0 --set random_shift_px=4
    $B --name pb_smolvla_conv_s0   --data data/pb64 --task PressButton --seed 0 --set vision_stem=conv
    $B --name pb_smolvla_st18k_s0  --data data/pb64 --task PressButton --seed 0 --steps 18000
    # replanning on the same weights (no training):
    $B --name pb_smolvla_shift4dartA20nas2_s0 --weights-from outputs/levers/pb_smolvla_shift4dartA20_s0 \
        --data data/pb64_dartA20 --task PressButton --seed 0 --set n_action_steps=2
    # smolvla_force reads the sensor in evaluation: --agent smolvla_force --force-sensor ur5e
    python benchmarks/learning_levers.py --runs outputs/levers [--out docs/results/levers]

(``data/pb64``: ``fdvla-gym collect --task PressButton --episodes 50 --image-size 64``;
``data/pb64_dart10``: the same with ``--noise 0.1``; ``pb64_dartA20``: ``--noise 0.2``, the
approach-only engine; ``pb64_dartA20n200``: that with ``--episodes 200``.) A lever name joins
its parts: ``shift4`` ``--set random_shift_px=4``, ``dartA20`` the ``pb64_dartA20`` demos,
``st18k`` ``--steps 18000``, ``n200`` 200 demos, ``nas2`` / ``ens`` replanning every 2 steps /
ACT's temporal ensemble (``--weights-from``), ``nz0`` sampling from the flow's centre
(``--weights-from RUN --set sample_noise_scale=0``; ``nz05`` at half the noise, ``0.5``), ``conv`` ``--set vision_stem=conv``,
``exactA20`` the ``ip64_exactA20`` demos (``--noise 0.2 --teacher exact``), ``img96`` 96-px images,
``shift4main`` the shift on the main camera only (``--set random_shift_cameras='["main"]'``),
``nas1`` / ``nas2`` ``--set n_action_steps=1`` / ``2``, ``ns5`` ``--set num_steps=5`` (5 Euler
steps of the flow when acting), ``ep`` ``--set sample_noise=episode`` (one flow latent per
episode), ``dagger`` ``--dagger-rounds`` (one round of 20 learner episodes; ``dagger2x50`` two rounds of 50), ``cdart20`` demos recorded with ``--contact-noise 0.2`` (contact DART: lateral noise while the expert wipes), ``kf4`` ``--set keyframe_repeat=4`` (each keyframe
read 4 times per epoch), ``fh64`` ``--set force_hidden=64`` (64-wide force MLPs), ``ch2``
``--set chunk_size=2``, ``sfmain`` ``--set 'start_frame_cameras=["main"]'`` (the episode's
first main-camera image beside the current ones), ``fdm64`` ``--set fdm_dim=64`` (fdvla's FDM as wide as the VLM, the
paper's module, instead of 6), ``kp32`` ``--set keypoints=32`` (32 spatial-softmax keypoints per
image as one more token). For each task and agent the table gives
every lever's successes per training seed, the paired difference to ``base`` on the training
seeds both have (percentage points, a bootstrap over seeds and evaluation episodes, 95 %;
``*``: the interval excludes 0), the same against the current cpu preset's recipe
(``--preset-lever``, default :data:`PRESET_LEVERS`), for a ``--weights-from`` lever the same against the lever whose
weights it evaluates (only the acting rule differs), protective stops, and the training and evaluation minutes of
one run (one core). Writes ``levers.json`` and ``levers.md`` to ``--out``, and a copy of each
run's ``bisect.json`` under ``--out/runs/<name>/`` (a few KB each, the per-seed outcomes later
runs pair with: ``--runs docs/results/levers/runs`` reads them back).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np

from fdvla_gym.benchmark.stats import excludes_zero, interval, paired_replicates

# the current cpu preset's recipe (fdvla_gym/agents/vla/config.py, benchmark preset "cpu") as
# lever names: the data engine's DART demos labelled by the exact teacher, 12000 steps, no
# shift, replanning every step with 5 flow steps, chunks of 2. The exact teacher's labels differ
# from the reference expert's on InsertPlug (the true socket) and CleanWhiteboard (the canonical
# lane plan), so PressButton's runs on the reference expert's demos (dartA20) are the same
# recipe. A lever name without ``ch`` trained on chunks of 16 (the preset's chunk until then)
PRESET_LEVERS = ("ch2exactA20st12knas1ns5", "ch2dartA20st12knas1ns5")
NAME = re.compile(r"^(?P<tag>[a-z]+)_(?P<rest>.+)_s(?P<seed>\d+)$")


def load_runs(root: Path) -> dict[tuple[str, str, str], dict[int, dict[str, Any]]]:
    """{(task, agent, lever): {training seed: bisect.json}} of the finished runs under ``root``."""
    cells: dict[tuple[str, str, str], dict[int, dict[str, Any]]] = {}
    for path in sorted(root.glob("*/bisect.json")):
        run = json.loads(path.read_text())
        m = NAME.match(run["name"])
        if m is None or not m["rest"].startswith(run["agent"] + "_"):
            continue  # not a lever run
        lever = m["rest"][len(run["agent"]) + 1 :]
        cells.setdefault((run["task"], run["agent"], lever), {})[int(m["seed"])] = run
    return cells


def outcomes(runs: dict[int, dict[str, Any]], seeds: list[int]) -> np.ndarray:
    """(training seeds, evaluation seeds) successes, evaluation seeds sorted."""
    eval_seeds = sorted(int(s) for s in runs[seeds[0]]["success_by_seed"])
    return np.array(
        [[bool(runs[t]["success_by_seed"][str(s)]) for s in eval_seeds] for t in seeds], dtype=float
    )


def weights_source(runs: dict[int, dict[str, Any]]) -> str | None:
    """The lever whose weights a ``--weights-from`` lever evaluates (None: it trained its own,
    or its seeds name different levers)."""
    agent = next(iter(runs.values()))["agent"]
    levers = set()
    for r in runs.values():
        m = NAME.match(Path(str(r.get("weights_from") or "")).name)
        if m is None or not m["rest"].startswith(agent + "_"):
            return None
        levers.add(m["rest"][len(agent) + 1 :])
    return levers.pop() if len(levers) == 1 else None


def _paired(runs: dict, other: dict | None, seeds: list[int]) -> dict[str, Any] | None:
    shared = [s for s in seeds if other and s in other]
    if not shared:
        return None
    a, b = outcomes(runs, shared), outcomes(other, shared)
    low, high = interval(paired_replicates(a, b, np.random.default_rng(0)))
    return {"seeds": shared, "diff_pp": 100 * float(a.mean() - b.mean()),
            "low_pp": 100 * low, "high_pp": 100 * high}  # fmt: skip


def row(
    key: tuple[str, str, str],
    runs: dict[int, dict[str, Any]],
    base: dict | None,
    weights: dict | None = None,
    preset: dict | None = None,
) -> dict:
    """One lever's facts, its paired difference to ``base`` (same task and agent), to the
    current cpu preset's recipe (``preset``) and, for a ``--weights-from`` lever, to the lever
    whose weights it evaluates (``weights``)."""
    seeds = sorted(runs)
    out = {
        "task": key[0], "agent": key[1], "lever": key[2], "seeds": seeds,
        "overrides": runs[seeds[0]].get("overrides", {}), "data": runs[seeds[0]].get("data"),
        "successes": [runs[s]["successes"] for s in seeds],
        "episodes": runs[seeds[0]]["episodes"],
        "protective_stops": [runs[s].get("protective_stops") for s in seeds],
        "train_min": float(np.mean([runs[s]["elapsed_s"] for s in seeds])) / 60,
        "eval_min": _mean_or_none([runs[s].get("eval_s") for s in seeds], 60),
        "samples_per_s": float(np.mean([runs[s]["samples_per_s"] for s in seeds])),
    }  # fmt: skip
    paired = _paired(runs, base, seeds) if key[2] != "base" else None
    if paired:
        out["paired"] = paired
    vs_preset = _paired(runs, preset, seeds) if preset is not None and preset is not runs else None
    if vs_preset:
        out["paired_preset"] = vs_preset
    source = weights_source(runs)
    if source is not None:
        out["weights_of"] = source
        vs_weights = _paired(runs, weights, seeds)
        if vs_weights:
            out["paired_weights"] = vs_weights
    return out


def preset_cell(cells: dict, key: tuple[str, str, str], levers: list[str]) -> dict | None:
    """The runs of the cpu preset's recipe for ``key``'s task and agent (the first of
    ``levers`` it has), None if none."""
    for lever in levers:
        if (key[0], key[1], lever) in cells:
            return cells[(key[0], key[1], lever)]
    return None


def _diff(p: dict[str, Any] | None, seeds: list[int] | None = None) -> str:
    """A paired difference; names its training seeds when the row has others too."""
    if not p:
        return "–"
    star = " *" if excludes_zero(p["low_pp"] / 100, p["high_pp"] / 100) else ""
    only = ""
    if seeds is not None and len(p["seeds"]) < len(seeds):
        only = f" (seed {', '.join(str(s) for s in p['seeds'])} only)"
    return f"{p['diff_pp']:+.1f} ({p['low_pp']:+.1f}, {p['high_pp']:+.1f}){star}{only}"


def _mean_or_none(values: list[Any], scale: float) -> float | None:
    known = [v for v in values if v is not None]
    return float(np.mean(known)) / scale if known else None


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| task | agent | lever | success per seed | vs base (pp, 95 %) "
             "| vs the cpu preset (pp, 95 %) | vs the same weights (pp, 95 %) "
             "| protective stops | train min | eval min |",
             "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        per_seed = ", ".join(f"{s}/{r['episodes']}" for s in r["successes"])
        diff = _diff(r.get("paired"), r["seeds"])
        same = (
            f"{_diff(r.get('paired_weights'), r['seeds'])} vs {r['weights_of']}"
            if "weights_of" in r
            else "–"
        )
        stops = ", ".join("–" if s is None else str(s) for s in r["protective_stops"])
        ev = "–" if r["eval_min"] is None else f"{r['eval_min']:.1f}"
        preset = _diff(r.get("paired_preset"), r["seeds"])
        lines.append(f"| {r['task']} | {r['agent']} | {r['lever']} | {per_seed} | {diff} | "
                     f"{preset} | {same} | {stops} | {r['train_min']:.1f} | {ev} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default="outputs/levers")
    ap.add_argument("--out", default="outputs/levers_table")
    ap.add_argument("--preset-lever", nargs="+", default=list(PRESET_LEVERS), metavar="LEVER",
                    help="the current cpu preset's recipe as lever names (the first a task and "
                         "agent has is its row)")  # fmt: skip
    args = ap.parse_args(argv)
    cells = load_runs(Path(args.runs))
    if not cells:
        print(f"error: no lever runs (<tag>_<agent>_<lever>_s<seed>/bisect.json) under {args.runs}",
              file=sys.stderr)  # fmt: skip
        return 2
    order = sorted(cells, key=lambda k: (k[0], k[1], k[2] != "base", k[2]))
    rows = [
        row(
            k,
            cells[k],
            cells.get((k[0], k[1], "base")),
            cells.get((k[0], k[1], weights_source(cells[k]) or "")),
            preset_cell(cells, k, args.preset_lever),
        )  # fmt: skip
        for k in order
    ]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "levers.json").write_text(json.dumps(rows, indent=2))
    (out / "levers.md").write_text(table(rows) + "\n")
    for runs in cells.values():
        for run in runs.values():
            dest = out / "runs" / run["name"]
            dest.mkdir(parents=True, exist_ok=True)
            (dest / "bisect.json").write_text(json.dumps(run, indent=2))
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
