"""The paper's comparison in simulation: ``fdvla-gym benchmark [--preset smoke|cpu|paper]``.

For every task it collects the demos it lacks, trains every agent it needs on every training
seed of the preset, evaluates each (agent x task x mode x seed) cell on the preset's fixed
evaluation seeds (the same for every agent, so comparisons are paired), evaluates the reference
rows (the information ladder: scripted force, proprioceptive and vision-only experts, random) on
the same seeds, and writes
``benchmark.md`` (reference, main, ablation and generalisation tables with seed-aggregated
cells, 95% intervals, paired differences, parameter counts, force-token tracking, and the
force-sensitivity probe of every agent that reads or distils the force, on the run's demos),
``benchmark.json`` and a grouped bar chart ``benchmark.png``. Finished steps are kept on disk
and skipped on re-run, so a long preset can be completed over several runs::

    <out>/data/<task>/                              demos (LeRobot v3, point clouds for DP3)
    <out>/checkpoints/<agent>/<task>/seed<S>/       training runs (resumable)
    <out>/cells/train__<agent>__<task>__s<S>.json   finished training (checkpoint, wall time,
                                                    parameter counts)
    <out>/cells/eval__<agent>__<task>__<mode>__s<S>.json   finished evaluation cell
    <out>/failures/<job>.json                       a job that failed (removed once it succeeds)

Every cell records the preset and the protocol (:data:`PROTOCOL_KEYS`) that produced it, and
a trained agent's cells its training recipe (:func:`recipe_of`). A run or a ``--report-only``
refuses an output directory holding cells of another preset, protocol or recipe
(:class:`BenchmarkError`), and ``--report-only`` on a directory without finished cells is an
error, not an empty report. A force-token tracking result computed by other tracking code is
marked stale in the tables and recomputed by the next run (a force-sensitivity probe likewise,
and a finished cell without one gets it); a reference cell computed by other
task, env or expert code is left out of the tables, listed as stale, and evaluated again.

FD-VLA is evaluated in the sensor-free profile (``force_sensor="none"``): that is its
deployment setting. Agents that read force are evaluated with the realistic ``ur5e`` sensor.
"""

from typing import Any

from fdvla_gym.benchmark import protocol as _protocol
from fdvla_gym.benchmark.protocol import (
    ABLATION,
    GENERALISATION_MODES,
    MAIN_AGENTS,
    PRESETS,
    PROTOCOL_KEYS,
    REFERENCE_AGENTS,
    BenchmarkError,
    BenchmarkPreset,
    distilling_agents,
    load_cells,
    protocol_of,
    recipe_of,
    sensor_free_agents,
)
from fdvla_gym.benchmark.render import plot_results, render_markdown
from fdvla_gym.benchmark.runner import (
    AGENT_GROUPS,
    DEFAULT_AGENTS,
    DEFAULT_PRESET,
    banner,
    expected_minutes,
    run_benchmark,
)

__all__ = [
    "ABLATION", "AGENT_GROUPS", "DEFAULT_AGENTS", "DEFAULT_PRESET", "DISTILLING_AGENTS",
    "GENERALISATION_MODES", "MAIN_AGENTS", "PRESETS", "PROTOCOL_KEYS", "REFERENCE_AGENTS",
    "SENSOR_FREE_AGENTS", "BenchmarkError", "BenchmarkPreset", "banner", "expected_minutes",
    "distilling_agents", "load_cells", "plot_results", "protocol_of", "recipe_of", "render_markdown",
    "run_benchmark", "sensor_free_agents",
]  # fmt: skip


def __getattr__(name: str) -> Any:
    """``SENSOR_FREE_AGENTS`` / ``DISTILLING_AGENTS``, asked of the registry when used."""
    return getattr(_protocol, name)
