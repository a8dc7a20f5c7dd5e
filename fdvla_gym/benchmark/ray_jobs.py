"""The benchmark's jobs as Ray tasks (``fdvla-gym benchmark --backend ray``).

Same contract as :func:`fdvla_gym.benchmark.jobs.run_jobs`: one outcome per job, in the jobs'
order, ``{"ok": True, "result": activity}`` or ``{"ok": False, "error": "<one line>"}``, with
``"wall_s"`` (the seconds its tasks ran, summed). A trained agent's job is two tasks: its
training (one CPU, or ``gpus_per_training`` GPUs) and, depending on the training's object
ref, its evaluations (the preset's evaluation worker count in CPUs); so a training runs before
the evaluations that need it, and evaluations of one agent overlap trainings of another. A
collection or a reference row is one task. Each task is a plain JSON-able ``(job, ctx)``; what it
produces is files under ``ctx["out"]`` (the shared storage). A task that raises or whose worker
dies is retried up to ``max_retries`` times (Ray's ``max_retries`` / ``retry_exceptions``);
after that its job's outcome is the failure.
"""

from __future__ import annotations

import os
import time
import traceback
from collections.abc import Callable
from typing import Any

from fdvla_gym._ray import RayOptions, connect, task_error
from fdvla_gym.benchmark.jobs import JobFn, job_key

OnDone = Callable[[dict[str, Any], dict[str, Any]], None]


def _task(fn: JobFn, job: dict[str, Any], ctx: dict[str, Any], *after: Any) -> dict[str, Any]:
    """One Ray task: ``fn(job, ctx)`` on one torch thread; ``after``: the results of the tasks
    it waits for (Ray resolves them first, and fails this task with theirs)."""
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    return {"result": fn(job, ctx), "wall_s": time.perf_counter() - t0}


def _submit(ray: Any, fn: JobFn, job: dict[str, Any], ctx: dict[str, Any],
            options: RayOptions) -> list[Any]:  # fmt: skip
    """The object refs of a job's tasks, its last task last."""
    remote = ray.remote(_task)
    retry = dict(max_retries=options.max_retries, retry_exceptions=True)
    if job["kind"] == "collect":
        return [remote.options(num_cpus=1, name=job_key(job), **retry).remote(fn, job, ctx)]
    evaluation = remote.options(num_cpus=max(1, int(ctx["workers"])), name=f"{job_key(job)}:eval",
                                **retry)  # fmt: skip
    if job["kind"] == "reference":
        return [evaluation.remote(fn, job, ctx)]
    training = remote.options(num_cpus=1, num_gpus=options.gpus_per_training,
                              name=f"{job_key(job)}:train", **retry)  # fmt: skip
    trained = training.remote(fn, {**job, "phase": "train"}, ctx)
    return [trained, evaluation.remote(fn, {**job, "phase": "evaluate"}, ctx, trained)]


def _outcome(ray: Any, refs: list[Any]) -> dict[str, Any]:
    """A job's outcome from its finished tasks (their activities merged)."""
    try:
        parts = ray.get(refs)
    except Exception as err:  # noqa: BLE001 - a task's error or a lost worker: the job's failure
        line, inner = task_error(err)
        trace = "".join(traceback.format_exception(inner))
        return {"ok": False, "error": line, "traceback": trace, "wall_s": 0.0}
    result: dict[str, list[str]] = {}
    for part in parts:
        for kind, names in part["result"].items():
            result.setdefault(kind, []).extend(names)
    return {"ok": True, "result": result, "wall_s": sum(p["wall_s"] for p in parts)}


def run_jobs_ray(
    fn: JobFn, jobs: list[dict[str, Any]], ctx: dict[str, Any], options: RayOptions,
    on_done: OnDone | None = None,
) -> list[dict[str, Any]]:  # fmt: skip
    """Run ``fn(job, ctx)`` for every job as Ray tasks (module docstring); ``on_done(job,
    outcome)`` as each job ends. ``KeyboardInterrupt`` cancels the tasks still running."""
    ray = connect(options)
    refs = [_submit(ray, fn, job, ctx, options) for job in jobs]
    pending = {r[-1]: i for i, r in enumerate(refs)}
    outcomes: list[dict[str, Any] | None] = [None] * len(jobs)
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            i = pending.pop(ready[0])
            outcomes[i] = _outcome(ray, refs[i])
            if on_done:
                on_done(jobs[i], outcomes[i])
    except BaseException:
        for r in (r for i in pending.values() for r in refs[i]):
            ray.cancel(r, force=True)
        raise
    return [o for o in outcomes if o is not None]
