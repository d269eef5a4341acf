"""The multi-agent minefield of Tan & Xiao (section 4): navigation and pursuit.

- :class:`MinefieldEnv`: batched TorchRL ``EnvBase`` (``batch_size=[num_envs]``).
- :class:`MinefieldParallelEnv`: one field as a PettingZoo ``ParallelEnv``.
- :class:`MinefieldAECEnv`: one field as a turn-based PettingZoo ``AECEnv`` (sequential moves).
- :class:`MinefieldConfig`: every parameter with the paper's defaults.
- :class:`MinefieldDynamics`: the one implementation of the rules both use.
- :mod:`~torchrl_falcon.envs.oracle`: a BFS shortest-path sanity policy.

See ``docs/minefield.md``.
"""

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
from .minefield import MinefieldEnv, masked_random_action
from .pettingzoo_aec_env import MinefieldAECEnv
from .pettingzoo_env import MinefieldParallelEnv
from .render import render_rgb, render_text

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
