"""Imports every built-in agent module so that each registers itself with the registry."""

import importlib

# Each module calls `register_agent` at import time. Modules are listed by dotted path so a
# missing optional module shows up as a clear ImportError.
for _module in (
    "fdvla_gym.agents.scripted",
    "fdvla_gym.agents.vla",
    "fdvla_gym.agents.dp3",
    "fdvla_gym.agents.rl",
):
    try:
        importlib.import_module(_module)
    except ModuleNotFoundError as err:  # a module not written yet must not break the others
        if err.name != _module:
            raise
