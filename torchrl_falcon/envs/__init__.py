"""The multi-agent minefield of Tan & Xiao (section 4): navigation and pursuit.

- :class:`MinefieldEnv`: batched TorchRL ``EnvBase`` (``batch_size=[num_envs]``).
- :class:`MinefieldParallelEnv`: one field as a PettingZoo ``ParallelEnv``.
- :class:`MinefieldAECEnv`: one field as a turn-based PettingZoo ``AECEnv`` (sequential moves).
- :class:`MinefieldConfig`: every parameter with the paper's defaults.
- :class:`MinefieldDynamics`: the one implementation of the rules both use.
- :mod:`~torchrl_falcon.envs.oracle`: a BFS shortest-path sanity policy.

See ``docs/minefield.md``.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from .dynamics import (
    ACTION_NAMES,
    HEADING_DELTAS,
    HEADING_NAMES,
    N_ACTIONS,
    MinefieldConfig,
    MinefieldDynamics,
    Outcome,
    observation_parts,
)
from .render import render_rgb, render_text

if TYPE_CHECKING:
    from .minefield import MinefieldEnv, masked_random_action
    from .pettingzoo_aec_env import MinefieldAECEnv
    from .pettingzoo_env import MinefieldParallelEnv

# name -> submodule that defines it, imported on first access (PEP 562): the rules and the
# config (numpy and torch only) load with the package, TorchRL (~1.5 s: tensordict, torch._dynamo,
# torchrl.data) only with MinefieldEnv, gymnasium and pettingzoo only with the PettingZoo envs.
# So a config check or ``scripts/train.py --describe`` imports no TorchRL, and a TorchRL run
# imports no PettingZoo.
_LAZY = {
    "MinefieldEnv": ".minefield",
    "masked_random_action": ".minefield",
    "MinefieldAECEnv": ".pettingzoo_aec_env",
    "MinefieldParallelEnv": ".pettingzoo_env",
}

__all__ = [
    "ACTION_NAMES",
    "HEADING_DELTAS",
    "HEADING_NAMES",
    "N_ACTIONS",
    "MinefieldAECEnv",
    "MinefieldConfig",
    "MinefieldDynamics",
    "MinefieldEnv",
    "MinefieldParallelEnv",
    "Outcome",
    "masked_random_action",
    "observation_parts",
    "render_rgb",
    "render_text",
]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'torchrl_falcon.envs' has no attribute {name!r}")
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
