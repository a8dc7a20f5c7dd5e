"""Imports every built-in agent module so that each registers itself with the registry."""

import importlib

# Each module calls `register_agent` at import time; a missing or broken one is an error.
for _module in (
    "fdvla_gym.agents.scripted",
    "fdvla_gym.agents.vla",
    "fdvla_gym.agents.dp3",
    "fdvla_gym.agents.rl",
):
    importlib.import_module(_module)
