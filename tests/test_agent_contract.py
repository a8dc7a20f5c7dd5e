"""Issue 12: the typed agent/training contract.

A new imitation agent is one config + one model module + one registry line: the trivial linear
policy below trains for two steps through the real trainer (``train_agent``), saves through the
shared checkpoint writer and reloads through ``agents.load``. The trainer reads the agent's
optimiser presets (DP3's own gradient clip), never swaps an attribute of the agent, and the
config modules sit at the bottom of the import graph.
"""

from __future__ import annotations

import ast
import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from test_train import KW, SyntheticDemos, make_agent
from torch import nn

import fdvla_gym
from fdvla_gym import agents
from fdvla_gym._fs import jsonable
from fdvla_gym.agents import base
from fdvla_gym.agents.base import (
    STATS_FILE,
    ImitationAgent,
    config_from_checkpoint,
    register_agent,
    require_file,
    save_checkpoint,
)
from fdvla_gym.agents.config import OptimizerPreset, SchedulerPreset, TrainPreset
from fdvla_gym.agents.normalize import Normalizer
from fdvla_gym.spec import ACTION_DIM, ACTION_FEATURE, STATE_DIM, STATE_FEATURE, STATE_NAMES
from fdvla_gym.train import PRESETS, agent_kwargs, train, train_agent

NAME = "contract_linear"


# ----------------------------------------------------------------------------- the new agent
@dataclasses.dataclass
class LinearConfig:
    """The whole config of the new agent kind (owns its optimiser and schedule presets)."""

    preset: str = "smoke"
    state_dim: int = STATE_DIM
    state_names: tuple[str, ...] = STATE_NAMES
    chunk_size: int = 4
    lr: float = 1e-2

    def to_dict(self) -> dict[str, Any]:
        return jsonable(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> LinearConfig:
        return cls(**{**values, "state_names": tuple(values["state_names"])})

    def optimizer_preset(self) -> OptimizerPreset:
        return OptimizerPreset(self.lr, (0.9, 0.999), 0.0, 1.0)

    def scheduler_preset(self) -> SchedulerPreset:
        return SchedulerPreset(0, 100, 1e-4)

    @staticmethod
    def for_train_preset(preset: TrainPreset) -> dict[str, Any]:
        return {"preset": preset.name, "chunk_size": preset.chunk_size}


class LinearAgent(ImitationAgent):
    """The model module: a linear map from the normalised state to an action chunk."""

    name = NAME
    requires = frozenset({"state"})

    def __init__(self, config: LinearConfig) -> None:
        self.config = config
        self.net = nn.Linear(config.state_dim, config.chunk_size * ACTION_DIM)
        self.normalizer = Normalizer(None, {STATE_FEATURE: "mean_std"})
        self.seen_modules: list[nn.Module] = []

    def module(self) -> nn.Module:
        return self.net

    def compute_loss(
        self, batch: Mapping[str, Any], module: nn.Module | None = None
    ) -> dict[str, torch.Tensor]:
        module = module if module is not None else self.net
        self.seen_modules.append(module)
        state = self.normalizer.normalize(STATE_FEATURE, torch.as_tensor(batch[STATE_FEATURE]))
        pred = module(state.float()).reshape(-1, self.config.chunk_size, ACTION_DIM)
        target = torch.as_tensor(batch[ACTION_FEATURE])[:, : self.config.chunk_size]
        return {"loss": ((pred - target) ** 2).mean()}

    def set_stats(self, stats: Mapping[str, Any]) -> None:
        wanted = {k: v for k, v in stats.items() if k == STATE_FEATURE}
        self.normalizer = Normalizer(wanted, {STATE_FEATURE: "mean_std"})

    def save(self, directory: str | Path) -> Path:
        return save_checkpoint(directory, self.name, self.config.to_dict(),
                               self.net.state_dict(), self.normalizer.to_dict())  # fmt: skip

    def reset(self, seed: int | None = None) -> None:
        pass

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        state = torch.as_tensor(np.asarray(obs["state"], dtype=np.float32))[None]
        with torch.no_grad():
            chunk = self.net(self.normalizer.normalize(STATE_FEATURE, state))
        return np.clip(chunk[0, :ACTION_DIM].numpy(), -1, 1).astype(np.float32)


def make_linear(**overrides: Any) -> LinearAgent:
    return LinearAgent(LinearConfig(**overrides))


def load_linear(directory: Path, payload: dict) -> LinearAgent:
    agent = LinearAgent(config_from_checkpoint(directory, payload, LinearConfig.from_dict, NAME))
    agent.load_weights(directory)
    agent.normalizer = Normalizer.load(require_file(directory, STATS_FILE))
    return agent


@pytest.fixture
def registered():
    # the one registry line (undone afterwards, so that other tests see the built-in agents)
    register_agent(NAME, make_linear, load_linear, "test: linear policy on the state",
                   kind="imitation", requires={"state"},
                   train_preset=LinearConfig.for_train_preset)  # fmt: skip
    yield
    for table in (base._FACTORIES, base._LOADERS, base._INFOS):
        table.pop(NAME, None)


@pytest.fixture
def fake_demos(monkeypatch):
    import fdvla_gym.data

    class FakeDemoDataset(SyntheticDemos):
        def __init__(self, data_dir, chunk_size, n_obs_steps, **kwargs):
            assert n_obs_steps == 1 and not kwargs.get("include_point_cloud")
            super().__init__(n=8, chunk=chunk_size)

    monkeypatch.setattr(fdvla_gym.data, "DemoDataset", FakeDemoDataset)


# ----------------------------------------------------------------------------- tests
def test_a_new_agent_kind_trains_two_steps_through_the_real_trainer(
    registered, fake_demos, tmp_path
):
    assert agents.info(NAME).kind == "imitation" and NAME in agents.available("imitation")
    torch.manual_seed(0)
    before = {k: v.clone() for k, v in make_linear().net.state_dict().items()}
    res = train_agent(NAME, tmp_path / "demos", preset="smoke", steps=2, out_dir=tmp_path / "run",
                      seed=0, progress=False)  # fmt: skip
    agent = res["agent"]
    assert res["step"] == 2 and np.isfinite(res["last_losses"]["loss"])
    assert agent.config.chunk_size == PRESETS["smoke"].chunk_size  # its own preset resolution
    after = agent.net.state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)  # seeded: same init
    # the trainer handed the (wrapped) module to compute_loss and swapped no attribute
    assert len(agent.seen_modules) == 2 and all(
        isinstance(m, nn.Module) for m in agent.seen_modules
    )
    assert agent.module() is agent.net
    # the optimiser preset came from the agent's config
    info = json.loads((tmp_path / "run/checkpoints/last/training_state/train.json").read_text())
    assert info["settings"]["lr"] == 1e-2 and info["settings"]["grad_clip_norm"] == 1.0
    loaded = agents.load(res["checkpoint"])
    assert isinstance(loaded, LinearAgent) and loaded.config == agent.config
    for k, v in after.items():
        assert torch.equal(loaded.net.state_dict()[k], v)
    obs = {"state": np.zeros(STATE_DIM, np.float32)}
    np.testing.assert_array_equal(loaded.act(obs), agent.act(obs))


def test_checkpoint_writer_commits_config_last_with_digests(registered, tmp_path):
    agent = make_linear()
    out = agent.save(tmp_path / "ckpt")
    payload = json.loads((out / "config.json").read_text())
    assert set(payload["files"]) == {"model.safetensors", "stats.json"}
    assert sorted(p.name for p in out.iterdir()) == [
        "config.json",
        "model.safetensors",
        "stats.json",
    ]  # fmt: skip  (no temp files)


def test_trainer_refuses_an_agent_outside_the_contract(tmp_path):
    class NotTrainable:
        name = "nope"

    with pytest.raises(TypeError, match="ImitationAgent"):
        train(NotTrainable(), SyntheticDemos(), steps=1, out_dir=tmp_path, **KW)
    assert not any(tmp_path.iterdir())


def test_trainer_swaps_no_attribute_of_a_vla_agent(tmp_path):
    agent = make_agent()
    attrs = {k: id(v) for k, v in vars(agent).items() if k != "device"}  # to() sets the device
    train(agent, SyntheticDemos(), steps=1, out_dir=tmp_path, seed=0, **KW)
    assert {k: id(v) for k, v in vars(agent).items() if k != "device"} == attrs
    assert agent.module() is agent.model is agent.core


def test_dp3_trains_with_its_own_gradient_clip():
    dp3 = agents.make("dp3", preset="smoke", grad_clip=0.5)
    assert dp3.optimizer_preset().grad_clip_norm == 0.5  # was the VLA default (10.0)
    assert dp3.optimizer_preset().betas == (0.95, 0.999)
    vla = agents.make("pi0", preset="smoke")
    assert vla.optimizer_preset().grad_clip_norm == 1.0  # LeRobot's PI0


def test_one_preset_vocabulary_for_every_agent():
    for name in agents.available("imitation"):
        for preset in PRESETS.values():
            assert agent_kwargs(name, preset)["preset"] == preset.name
    # the older size name still builds, and is stored as its new name
    assert agents.make("fdvla", preset="tiny").config.preset == "smoke"
    assert agents.make("dp3", preset="tiny").config.preset == "smoke"
    with pytest.raises(ValueError, match="preset"):
        agents.make("dp3", preset="huge")


# ----------------------------------------------------------------------------- import graph
PACKAGE = Path(fdvla_gym.__file__).parent


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, top_level_only: bool) -> set[str]:
    """Modules of the package that ``path`` imports (``from X import Y``: X.Y if a module)."""
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    out = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            subs = {f"{node.module}.{a.name}" for a in node.names}
            found = {s for s in subs if s in MODULES}
            out |= found or {node.module}
    return {m for m in out if m in MODULES}


MODULES = {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def test_config_modules_import_no_model_module():
    configs = [m for m in MODULES if m.startswith("fdvla_gym.agents") and m.endswith("config")]
    assert {"fdvla_gym.agents.config", "fdvla_gym.agents.vla.config",
            "fdvla_gym.agents.dp3.config"} <= set(configs)  # fmt: skip
    bottom = {"fdvla_gym.spec", "fdvla_gym._fs", "fdvla_gym.agents.config"}
    for name in configs:
        assert _imports(MODULES[name], top_level_only=False) <= bottom, name


def test_agents_and_train_have_no_import_cycle():
    ours = [m for m in MODULES if m.startswith(("fdvla_gym.agents", "fdvla_gym.train"))]
    graph = {m: _imports(MODULES[m], top_level_only=True) - {m} for m in ours}

    def reaches(start: str, goal: str, seen: set[str]) -> bool:
        for nxt in graph.get(start, ()):
            if nxt == goal or (nxt not in seen and reaches(nxt, goal, seen | {nxt})):
                return True
        return False

    assert [m for m in ours if reaches(m, m, {m})] == []
