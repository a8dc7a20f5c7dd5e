"""Benchmark presets and their protocol; finished cells on disk and the check that refuses
cells of another preset or protocol."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from fdvla_gym._fs import atomic_write_json
from fdvla_gym.rollout import EVAL_SEED_START

MAIN_AGENTS: tuple[str, ...] = ("fdvla", "smolvla", "smolvla_force", "pi0", "pi0_force", "dp3")
# the paper's ablation of the Force Distillation Module (each row is compared with the one above)
ABLATION: tuple[tuple[str, str], ...] = (
    ("w/o FDM", "smolvla_force"),
    ("FDM w/ force token", "fdvla_force_token"),
    ("FDM w/ learnable token", "fdvla"),
)
# the information ladder: what each kind of information allows a careful scripted strategy
# (F/T sensor; proprioception: encoders and own commands; vision geometry with a look-and-retry,
# no contact sensing; nothing). Nothing is trained; every agent's evaluation seeds
REFERENCE_AGENTS: tuple[tuple[str, str], ...] = (
    ("scripted force expert", "scripted"),
    ("proprioceptive expert", "scripted_proprioceptive"),
    ("vision-only expert", "scripted_blind"),
    ("random", "random"),
)
GENERALISATION_MODES: tuple[str, ...] = ("novel_background", "visual_perturbation")


def sensor_free_agents() -> frozenset[str]:
    """The agents evaluated in the sensor-free profile (``force_sensor="none"``): those that
    never read force (``AgentInfo.sensor_free``). The others read the simulated UR5e sensor."""
    from fdvla_gym import agents

    return frozenset(n for n in agents.available() if agents.info(n).sensor_free)


def distilling_agents() -> frozenset[str]:
    """The agents whose force-token tracking is measured (``AgentInfo.distills_force``)."""
    from fdvla_gym import agents

    return frozenset(n for n in agents.available() if agents.info(n).distills_force)


_DERIVED = {"SENSOR_FREE_AGENTS": sensor_free_agents, "DISTILLING_AGENTS": distilling_agents}


def __getattr__(name: str) -> Any:
    """``SENSOR_FREE_AGENTS`` / ``DISTILLING_AGENTS``: the registry's answer, computed when
    asked (importing the registry's agents on import of this module would load torch)."""
    if name in _DERIVED:
        return _DERIVED[name]()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class BenchmarkError(ValueError):
    """The benchmark's output directory cannot be used as asked (foreign cells, no cells)."""


@dataclass(frozen=True)
class BenchmarkPreset:
    """One benchmark preset: what is trained and how every cell is evaluated.

    ``episodes`` evaluation episodes per cell on the seeds ``eval_seed_start ..
    eval_seed_start + episodes - 1``, the same for every agent (paired comparisons).
    ``headline_episodes``: the first that many episodes make the tables' cells (the paper's 30);
    the tables add a column with the mean over all ``episodes``. ``train_seeds``: training seeds
    per agent x task; ``family_seeds`` overrides them for agents too slow for several (the
    tables give each row's seed count).
    """

    train_preset: str
    demos: int
    episodes: int
    image_size: int
    workers: int
    generalisation_agents: tuple[str, ...]
    max_episode_steps: int | None = None  # None: the registered limit
    train_steps: int | None = None  # None: the training preset's
    # DART (the data engine, fdvla_gym.data.engine): the demos' approach noise scale, 0: clean
    demo_noise: float = 0.0
    # who labels the demos (fdvla_gym.spec.TEACHERS): "vision" the reference force expert,
    # "exact" the same expert knowing the part's true pose and planning from the observation
    # (InsertPlug's and CleanWhiteboard's labels differ)
    demo_teacher: str = "vision"
    # trainings of agents that support it run through torch.compile (AgentInfo.compiles): the
    # same training up to float rounding, not bitwise; 1.09-1.42x the samples/s at the cpu size
    # (fdvla_gym.benchmark.runner.COMPILE_SPEEDUP)
    compile_training: bool = False
    train_seeds: tuple[int, ...] = (0,)
    family_seeds: tuple[tuple[str, tuple[int, ...]], ...] = ()
    headline_episodes: int | None = None  # None: all ``episodes``
    eval_seed_start: int = EVAL_SEED_START
    bootstrap: int = 4000

    def seeds_for(self, agent: str) -> tuple[int, ...]:
        """The training seeds of ``agent`` (reference agents are not trained: ``(0,)``)."""
        return dict(self.family_seeds).get(agent, self.train_seeds)

    @property
    def headline(self) -> int:
        """Episodes per cell in the tables' cells."""
        return self.headline_episodes or self.episodes


PRESETS: dict[str, BenchmarkPreset] = {
    # a pipeline check: tiny models, 2 demos, 2 short episodes per cell, one seed
    "smoke": BenchmarkPreset("smoke", demos=2, episodes=2, image_size=32, workers=1,
                             generalisation_agents=("fdvla",), max_episode_steps=40),
    # sized for a 2-core machine (hours; resumable, --jobs 2): 100 episodes, 2 seeds; one for
    # DP3, too slow for two (44-52 min per 6000 steps in the last run; the 7x larger pi0 ~20).
    # The data engine's DART demos (approach noise 0.2) labelled by the exact teacher (InsertPlug
    # at 12000 steps 1 -> 16 / 27 %, and 57 / 66 % replanning every step as the VLA's cpu preset
    # now does; docs/results/levers) and the training preset's 12000 steps,
    # named here so that cells of the earlier recipe (clean demos, 6000 steps) are refused
    "cpu": BenchmarkPreset("cpu", demos=50, episodes=100, image_size=64, workers=2,
                           generalisation_agents=("fdvla", "smolvla"), train_seeds=(0, 1),
                           family_seeds=(("dp3", (0,)),), train_steps=12000, demo_noise=0.2,
                           demo_teacher="exact", compile_training=True),
    # the paper's protocol (50 demos, 30 episodes) at paper scale (GPU), 3 seeds, + 100 episodes
    "paper": BenchmarkPreset("paper", demos=50, episodes=100, image_size=128, workers=8,
                             generalisation_agents=("fdvla", "smolvla", "pi0"),
                             train_seeds=(0, 1, 2), headline_episodes=30),
}  # fmt: skip

# what makes two cells comparable (the worker and job counts, the agent lists, the bootstrap
# size and the seed lists do not change a cell: the seeds say which cells a run plans and
# reports, a cell of training seed s is the same whatever the others are)
PROTOCOL_KEYS = ("train_preset", "demos", "episodes", "image_size", "max_episode_steps",
                 "train_steps", "eval_seed_start", "demo_noise", "demo_teacher",
                 "compile_training")  # fmt: skip
# keys added after cells were first written: a cell that lacks one was made with this value
PROTOCOL_DEFAULTS: dict[str, Any] = {"demo_noise": 0.0, "demo_teacher": "vision",
                                     "compile_training": False}  # fmt: skip
# what only a trained agent's cells depend on: a reference row's cell (``"trained": false``, a
# scripted strategy or random) is the same whatever the demos and the training are
TRAINING_KEYS = frozenset({"train_preset", "demos", "train_steps", "demo_noise", "demo_teacher",
                           "compile_training"})  # fmt: skip


def protocol_of(preset: str) -> dict[str, Any]:
    """The preset's name and the settings that determine its cells' results (JSON types)."""
    cfg = asdict(PRESETS[preset])
    return json.loads(json.dumps({"preset": preset, **{k: cfg[k] for k in PROTOCOL_KEYS}}))


def recipe_of(agent: str, preset: str) -> dict[str, Any]:
    """How the benchmark preset ``preset`` trains ``agent`` today (the trainer's preset and the
    agent's config overrides, :func:`fdvla_gym.train.presets.train_recipe`)."""
    from fdvla_gym.train.presets import train_recipe

    return train_recipe(agent, PRESETS[preset].train_preset)


TRAINED_PARTS = ("trainer", "agent")  # the recipe's parts that decide the weights


def _trained_part(recipe: dict, part: str, acting_keys: frozenset[str]) -> dict:
    """A recorded recipe's ``part`` without acting settings (cells written before the recipe
    had an ``acting`` part kept them under ``agent``)."""
    return {k: v for k, v in recipe.get(part, {}).items() if k not in acting_keys}


def recorded_acting(cell: dict) -> dict[str, Any]:
    """The acting settings a trained agent's cell was evaluated with: its ``acting``, or for a
    cell written before that was recorded, the acting keys of its recipe's ``agent`` part."""
    if "acting" in cell:
        return dict(cell["acting"])
    from fdvla_gym import agents

    keys = agents.info(cell["agent"]).acting_keys
    agent_part = (cell.get("train_recipe") or {}).get("agent", {})
    return {k: v for k, v in agent_part.items() if k in keys}


def acting_is_stale(cell: dict, preset: str) -> bool:
    """A trained agent's evaluation cell made with other acting settings than the preset's
    recipe has today (the checkpoint is evaluated again; its training stands)."""
    if not cell.get("trained", False) or "agent" not in cell or "train_recipe" not in cell:
        return False
    try:
        now = recipe_of(cell["agent"], preset).get("acting", {})
    except (KeyError, ValueError):
        return False  # an agent this fdvla-gym does not train: _recipe_mismatch names it
    return recorded_acting(cell) != now


def _recipe_mismatch(cell: dict, preset: str) -> str | None:
    """Why a trained cell's recorded recipe is not today's (None: the same, or none recorded:
    a cell written before recipes were recorded counts as made with today's). Only the parts
    that decide the weights count (:data:`TRAINED_PARTS`); see :func:`acting_is_stale`."""
    recorded = cell.get("train_recipe")
    if recorded is None or not cell.get("trained", True) or "agent" not in cell:
        return None
    try:
        now = recipe_of(cell["agent"], preset)
    except (KeyError, ValueError):
        return f"is of agent {cell['agent']!r}, which this fdvla-gym does not train"
    if not isinstance(recorded, dict) or not all(isinstance(v, dict) for v in recorded.values()):
        return "records a malformed train_recipe"
    from fdvla_gym import agents

    keys = agents.info(cell["agent"]).acting_keys
    diff = []
    for part in TRAINED_PARTS:
        old, new = _trained_part(recorded, part, keys), _trained_part(now, part, keys)
        diff += [f"{part}.{k}={old.get(k)!r} (now {new.get(k)!r})"
                 for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]  # fmt: skip
    return f"was trained with another {cell['agent']} recipe: {', '.join(diff)}" if diff else None


def _mismatch(cell: dict, protocol: dict[str, Any]) -> str | None:
    recorded = cell.get("benchmark_protocol")
    if not isinstance(recorded, dict):
        return "records no preset (written by an older fdvla-gym)"
    if recorded.get("preset") != protocol["preset"]:
        return f"is of preset {recorded.get('preset')!r}"
    recorded = {**PROTOCOL_DEFAULTS, **recorded}
    keys = [k for k in protocol if cell.get("trained", True) or k not in TRAINING_KEYS]
    diff = [
        f"{k}={recorded.get(k)!r} (now {protocol[k]!r})"
        for k in keys
        if recorded.get(k) != protocol[k]
    ]
    if diff:
        return f"was made with preset {protocol['preset']!r} as it was then: {', '.join(diff)}"
    return _recipe_mismatch(cell, protocol["preset"])


def load_cells(cells_dir: Path, protocol: dict[str, Any], kind: str = "eval") -> list[dict]:
    """The finished ``kind`` cells in ``cells_dir``; :class:`BenchmarkError` if any was made with
    another preset or protocol (they are never reported as this preset's). An evaluation cell
    of other acting settings (:func:`acting_is_stale`) is not finished: a run evaluates it again."""
    cells, foreign = [], []
    for path in sorted(Path(cells_dir).glob(f"{kind}__*.json")):
        cell = read_json(path)
        if cell is None or (kind == "eval" and acting_is_stale(cell, protocol["preset"])):
            continue
        why = _mismatch(cell, protocol)
        (foreign.append(f"{path.name} {why}") if why else cells.append(cell))
    if foreign:
        raise BenchmarkError(
            f"{cells_dir} holds {len(foreign)} cell(s) not made with preset {protocol['preset']!r} "
            f"(e.g. {foreign[0]}); use that cell's --preset, or another --out"
        )
    return cells


def write_json(path: Path, payload: Any) -> None:
    """Write ``payload`` as JSON atomically (:func:`fdvla_gym._fs.atomic_write_json`)."""
    atomic_write_json(path, payload, indent=2, default=str)


def read_json(path: Path) -> Any | None:
    """The JSON in ``path``; ``None`` when it is missing or half-written (the cell is redone)."""
    try:
        return json.loads(Path(path).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None
