"""``MinefieldAECEnv``: one minefield as a turn-based PettingZoo ``AECEnv``.

The agents take turns (``move_order="sequential"``, the paper's simulator): each
:meth:`~MinefieldAECEnv.step` applies the action of :attr:`~MinefieldAECEnv.agent_selection`,
the agent whose turn it is in the shared
:class:`~torchrl_falcon.envs.dynamics.MinefieldDynamics` (``dynamics.turn``). It adds only
the AEC bookkeeping; the observations, spaces, infos and renders are those of
:class:`~torchrl_falcon.envs.pettingzoo_env.MinefieldParallelEnv`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
import torch
from pettingzoo import AECEnv

from .dynamics import MinefieldConfig
from .pettingzoo_env import OneFieldEnv, _as_action, agent_infos, agent_observations

__all__ = ["MinefieldAECEnv"]


class MinefieldAECEnv(OneFieldEnv, AECEnv):
    """One field of the minefield with PettingZoo's turn-based (AEC) API.

    Agents are ``"agent_0" .. "agent_{n-1}"``; :attr:`agent_selection` is the agent whose
    turn it is (``dynamics.turn[0]``): agent 0, 1, ... in index order, skipping done agents,
    one move per :meth:`step`. :meth:`observe` gives ``{"observation": float32 [D] in
    [0,1], "action_mask": int8 [5]}`` (the layout of :attr:`observation_parts`); actions
    are ``Discrete(5)``. After each move, :attr:`rewards` holds every agent's reward of
    that move (the mover's; 0 for the others, except the utility for ``TEAM_CAPTURE`` in
    pursuit) and ``last()`` the reward accumulated since the agent last acted. Agents that
    finish are selected next, one by one, and must be stepped with ``None`` to leave
    :attr:`agents` (PettingZoo's dead-step convention). ``infos[agent]`` holds ``outcome``,
    ``steps``, ``start_dist`` and ``acting`` as in :class:`MinefieldParallelEnv`. The env
    does not reset itself: call :meth:`reset` once :attr:`agents` is empty.

    Keyword arguments are :class:`MinefieldConfig` fields except ``num_envs`` (always 1)
    and ``move_order`` (always ``"sequential"``), plus ``render_mode`` in
    ``{None, "rgb_array", "ansi"}``.

    Args:
        render_mode: ``None``, ``"rgb_array"`` (:func:`render_rgb`) or ``"ansi"``
            (:func:`render_text`).
        **kwargs: :class:`MinefieldConfig` fields except ``num_envs`` and ``move_order``.

    Raises:
        ValueError: an unknown field, a field out of range, ``num_envs``, a
            ``move_order`` other than ``"sequential"`` or a bad ``render_mode``.

    Examples:
        >>> from torchrl_falcon.envs import MinefieldAECEnv
        >>> env = MinefieldAECEnv(n_agents=2, grid_size=8, n_mines=3, seed=0)
        >>> env.reset(seed=0)
        >>> env.agent_selection, env.observe("agent_0")["observation"].shape
        ('agent_0', (19,))
        >>> obs, reward, terminated, truncated, info = env.last()
        >>> env.step(int(obs["action_mask"].argmax()))  # agent_0 moves
        >>> env.agent_selection  # the other agent's turn
        'agent_1'
    """

    metadata: ClassVar[dict[str, Any]] = {
        "name": "minefield_aec_v0",
        "render_modes": ["rgb_array", "ansi"],
        "is_parallelizable": False,
    }

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        super().__init__()
        move_order = kwargs.get("move_order", "sequential")
        if move_order != "sequential":
            raise ValueError(
                f"move_order={move_order!r} is invalid: allowed values are ['sequential'] "
                "(MinefieldAECEnv is turn-based; use MinefieldParallelEnv for simultaneous moves)"
            )
        kwargs["move_order"] = "sequential"
        self._init_field(render_mode, kwargs)
        self.rewards: dict[str, float] = {}
        self._cumulative_rewards: dict[str, float] = {}
        self.terminations: dict[str, bool] = {}
        self.truncations: dict[str, bool] = {}
        self.infos: dict[str, dict[str, Any]] = {}
        self.agent_selection = self.possible_agents[0]
        self._skip_agent_selection: str | None = None

    @classmethod
    def from_config(
        cls,
        config: MinefieldConfig | Mapping[str, Any],
        render_mode: str | None = None,
        **overrides: Any,
    ) -> MinefieldAECEnv:
        """Build from a :class:`MinefieldConfig` or mapping.

        ``num_envs`` is forced to 1. A mapping without ``move_order`` gets ``"sequential"``;
        one that names another order, or such an override, is a ``ValueError``. A
        :class:`MinefieldConfig` gets ``move_order="sequential"`` (its field cannot tell
        the default ``"simultaneous"`` from an explicit one).
        """
        if isinstance(config, MinefieldConfig):
            kwargs = dataclasses.asdict(config)
            kwargs["move_order"] = "sequential"
        else:
            kwargs = dataclasses.asdict(MinefieldConfig.from_mapping({"move_order": "sequential", **config}))
        kwargs.update(overrides)
        kwargs["num_envs"] = 1
        return cls(render_mode=render_mode, **kwargs)

    # ------------------------------------------------------------------ API
    def observe(self, agent: str) -> dict[str, np.ndarray]:
        """``agent``'s current observation dict (a done agent's is frozen at its last one)."""
        return agent_observations(self.dynamics, self._index, [agent])[agent]

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> None:
        if seed is not None:
            self.dynamics.seed(seed)
        self.dynamics.reset()
        self.agents = list(self.possible_agents)
        self.rewards = dict.fromkeys(self.agents, 0.0)
        self._cumulative_rewards = dict.fromkeys(self.agents, 0.0)
        self.terminations = dict.fromkeys(self.agents, False)
        self.truncations = dict.fromkeys(self.agents, False)
        self.infos = agent_infos(self.dynamics, self._index, self.agents)
        self._skip_agent_selection = None
        self.agent_selection = self.possible_agents[int(self.dynamics.turn[0])]

    def step(self, action: Any) -> None:
        if not self.agents:
            raise ValueError("step() called with no live agents: call reset() first")
        agent = self.agent_selection
        if self.terminations[agent] or self.truncations[agent]:
            self._was_dead_step(action)  # None only; removes the agent, selects the next one
            return
        i = self._index[agent]
        if action is None:
            raise ValueError(
                f"no action given for live agent {i} ({agent}) in field 0: only done agents "
                "are stepped with None"
            )
        value = _as_action(action, i, agent)
        # The dynamics apply only the mover's entry; the others get a legal placeholder.
        row = self.dynamics.action_mask()[0].to(torch.uint8).argmax(-1)
        row[i] = value
        reward = self.dynamics.step(row.to(torch.int64).unsqueeze(0))[0].tolist()
        d = self.dynamics
        term, trunc = d.terminated[0].tolist(), d.truncated[0].tolist()
        self._cumulative_rewards[agent] = 0.0
        for a in self.agents:
            j = self._index[a]
            self.rewards[a] = float(reward[j])
            self.terminations[a] = bool(term[j])
            self.truncations[a] = bool(trunc[j])
        self.infos = agent_infos(self.dynamics, self._index, self.agents)
        self._accumulate_rewards()
        # The next mover; agents that just finished are selected before it (dead steps).
        self.agent_selection = self.possible_agents[int(d.turn[0])]
        self._deads_step_first()

