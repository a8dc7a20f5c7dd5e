"""Wall time of a benchmark preset on a local Ray cluster against the local ``--jobs`` pool.

    python benchmarks/ray_vs_jobs.py --preset smoke --num-cpus 2 --jobs 2 --out outputs/ray_vs_jobs

Runs, in one process and one after the other (``--ray-first``: Ray's run first),
``run_benchmark(preset, jobs=JOBS)`` and ``run_benchmark(preset, backend="ray")`` on a local
cluster of ``--num-cpus`` CPUs started here (the cluster's start-up is timed apart), each into a
fresh directory under ``--out``, and writes ``--out/ray_vs_jobs.json``: both wall times, the
seconds the cells themselves recorded (training and evaluation, summed), whether both runs gave
the same evaluation cells (times and paths aside), the load average before and after, the args.
``--agents`` / ``--tasks`` narrow the run (default: the preset's every agent and task).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import time
from pathlib import Path
from typing import Any


def _cells(summary: dict[str, Any], root: Path) -> list[dict[str, Any]]:
    text = json.dumps(summary["cells"], sort_keys=True).replace(str(root), "<out>")
    return [{k: v for k, v in c.items() if "time" not in k and k != "workers"}
            for c in json.loads(text)]  # fmt: skip


def _cell_seconds(root: Path) -> dict[str, float]:
    """Seconds the run's cells recorded: its trainings' and its evaluations', summed."""
    cells = {kind: [json.loads(p.read_text()) for p in (root / "cells").glob(f"{kind}__*.json")]
             for kind in ("train", "eval")}  # fmt: skip
    return {"train_s": sum(c["train_wall_time_s"] for c in cells["train"]),
            "eval_s": sum(c["wall_time_s"] for c in cells["eval"])}  # fmt: skip


def _timed(fn: Any, *args: Any, **kw: Any) -> tuple[Any, float]:
    t0 = time.perf_counter()
    result = fn(*args, **kw)
    return result, time.perf_counter() - t0


def measure(preset: str, out: Path, jobs: int, num_cpus: int, kw: dict, ray_first: bool) -> dict:
    """Both runs' wall seconds, the Ray start-up's, their cells' seconds, and whether their
    cells agree."""
    import ray

    from fdvla_gym.benchmark import run_benchmark

    shutil.rmtree(out / "jobs", ignore_errors=True)
    shutil.rmtree(out / "ray", ignore_errors=True)
    runs: dict[str, Any] = {}
    for backend in ("ray", "jobs") if ray_first else ("jobs", "ray"):
        if backend == "jobs":
            runs["jobs"] = _timed(run_benchmark, preset, out / "jobs", jobs=jobs, **kw)
            continue
        _, start_s = _timed(ray.init, num_cpus=num_cpus, include_dashboard=False,
                            log_to_driver=False)  # fmt: skip
        runs["ray"] = _timed(run_benchmark, preset, out / "ray", backend="ray", **kw)
        ray.shutdown()
    (local, local_s), (on_ray, ray_s) = runs["jobs"], runs["ray"]
    return {
        "jobs_wall_s": local_s, "ray_wall_s": ray_s, "ray_start_s": start_s,
        "cell_seconds": {"jobs": _cell_seconds(out / "jobs"), "ray": _cell_seconds(out / "ray")},
        "cells": len(local["cells"]), "order": list(runs),
        "same_cells": _cells(local, out / "jobs") == _cells(on_ray, out / "ray"),
        "failures": {"jobs": local["failures"], "ray": on_ray["failures"]},
    }  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="smoke")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--num-cpus", type=int, default=2)
    p.add_argument("--tasks", nargs="*", default=None)
    p.add_argument("--agents", nargs="*", default=None)
    p.add_argument("--ray-first", action="store_true", help="run the Ray backend first")
    p.add_argument("--out", default="outputs/ray_vs_jobs")
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    load_before = os.getloadavg()
    kw = dict(tasks=args.tasks, agents=args.agents, progress=False)
    result = measure(args.preset, out, args.jobs, args.num_cpus, kw, args.ray_first)
    result.update(args=vars(args), load_average_before=load_before,
                  load_average_after=os.getloadavg(), cpu_count=os.cpu_count(),
                  machine=platform.platform())  # fmt: skip
    (out / "ray_vs_jobs.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
