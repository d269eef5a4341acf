"""``MinefieldParallelEnv``: one minefield as a PettingZoo ``ParallelEnv`` (section 4).

It drives the same :class:`~torchrl_falcon.envs.dynamics.MinefieldDynamics` as
the batched TorchRL env with ``num_envs=1``; it adds only dict plumbing.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from .dynamics import ACTION_NAMES, N_ACTIONS, MinefieldConfig, MinefieldDynamics
from .render import render_rgb, render_text

__all__ = ["MinefieldParallelEnv"]


def _as_action(value: Any, index: int, name: str) -> int:
    """An integer scalar (Python, numpy or 0-d tensor/array) in 0..4 as ``int``; else ``ValueError``.

    The range is checked here, with the dynamics' message, because a Python int outside
    int64 (e.g. ``2**64``) cannot even become the action tensor; mask checks are left to
    the dynamics, which name the agent and field.
    """
    if isinstance(value, torch.Tensor) and value.ndim == 0:
        ok = (
            not value.dtype.is_floating_point
            and not value.dtype.is_complex
            and value.dtype != torch.bool
        )
    elif isinstance(value, np.ndarray) and value.ndim == 0:
        ok = np.issubdtype(value.dtype, np.integer)
    else:
        ok = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if not ok:
        raise ValueError(
            f"action {value!r} of agent {index} ({name}) in field 0 is invalid: "
            f"allowed values are integer scalars 0..{N_ACTIONS - 1}"
        )
    action = int(value)
    if not 0 <= action < N_ACTIONS:
        raise ValueError(
            f"action {action} of agent {index} in field 0 is invalid: "
            f"allowed values are 0..{N_ACTIONS - 1} {list(ACTION_NAMES)}"
        )
    return action


# Shared with MinefieldAECEnv (pettingzoo_aec_env.py): one field, dict observations, renders.
def _one_field_config(
    cls_name: str, render_mode: str | None, metadata: Mapping[str, Any], kwargs: dict[str, Any]
) -> MinefieldConfig:
    """The :class:`MinefieldConfig` of a one-field env; ``ValueError`` for ``num_envs != 1``
    or an unknown ``render_mode``."""
    if "num_envs" in kwargs and kwargs["num_envs"] != 1:
        raise ValueError(
            f"num_envs={kwargs['num_envs']!r} is invalid: allowed values are [1] "
            f"({cls_name} is one field; use MinefieldEnv for batches)"
        )
    kwargs["num_envs"] = 1
    if render_mode not in (None, *metadata["render_modes"]):
        raise ValueError(
            f"render_mode={render_mode!r} is invalid: allowed values are "
            f"{[None, *metadata['render_modes']]}"
        )
    return MinefieldConfig.build(None, **kwargs)


def observation_space(config: MinefieldConfig) -> spaces.Dict:
    """``{"observation": Box(0, 1, [D], float32), "action_mask": Box(0, 1, [5], int8)}``."""
    return spaces.Dict(
        {
            "observation": spaces.Box(0.0, 1.0, shape=(config.obs_dim,), dtype=np.float32),
            "action_mask": spaces.Box(0, 1, shape=(N_ACTIONS,), dtype=np.int8),
        }
    )


def agent_observations(
    dynamics: MinefieldDynamics, index: Mapping[str, int], agents: list[str]
) -> dict[str, dict[str, np.ndarray]]:
    """Field 0's observation dicts (fresh arrays) of ``agents`` (``index``: name -> agent index)."""
    obs = dynamics.obs[0].cpu().numpy()
    mask = dynamics.action_mask()[0].cpu().numpy().astype(np.int8)
    return {
        a: {
            "observation": obs[index[a]].copy(),
            "action_mask": mask[index[a]].copy(),
        }
        for a in agents
    }


def agent_infos(
    dynamics: MinefieldDynamics, index: Mapping[str, int], agents: list[str]
) -> dict[str, dict[str, int]]:
    """Field 0's ``outcome``, ``steps``, ``start_dist`` and ``acting`` of ``agents``."""
    d = dynamics
    outcome, steps, sd, acting = (x[0].tolist() for x in (d.outcome, d.steps, d.start_dist, d.acting()))
    return {
        a: {"outcome": outcome[i], "steps": steps[i], "start_dist": sd[i], "acting": acting[i]}
        for a in agents
        for i in (index[a],)
    }


def render_field(dynamics: MinefieldDynamics, render_mode: str | None) -> np.ndarray | str | None:
    """Field 0 as an RGB frame (``"rgb_array"``), a text view (``"ansi"``) or ``None``."""
    if render_mode == "rgb_array":
        return render_rgb(dynamics, 0)
    if render_mode == "ansi":
        return render_text(dynamics, 0)
    return None


class OneFieldEnv:
    """What both PettingZoo front ends share: one field of :class:`MinefieldDynamics`, the
    agent names, the spaces and rendering. Subclasses call :meth:`_init_field` first and
    define ``metadata``."""

    metadata: ClassVar[dict[str, Any]]

    def _init_field(self, render_mode: str | None, kwargs: dict[str, Any]) -> None:
        self.config = _one_field_config(type(self).__name__, render_mode, self.metadata, kwargs)
        self.render_mode = render_mode
        self.dynamics = MinefieldDynamics(self.config)
        self.possible_agents: list[str] = [f"agent_{i}" for i in range(self.config.n_agents)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        # Built once: PettingZoo's API tests require the very same space object per agent.
        obs_space = observation_space(self.config)
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        self.action_spaces = {a: spaces.Discrete(N_ACTIONS) for a in self.possible_agents}

    @property
    def observation_parts(self) -> dict[str, slice]:
        """Named slices of the flat ``"observation"`` vector."""
        return self.config.observation_parts

    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    def render(self) -> np.ndarray | str | None:
        return render_field(self.dynamics, self.render_mode)

    def close(self) -> None:
        pass


class MinefieldParallelEnv(OneFieldEnv, ParallelEnv):
    """One field of the minefield with PettingZoo's parallel API.

    Agents are ``"agent_0" .. "agent_{n-1}"``. Each observation is a dict
    ``{"observation": float32 [D] in [0,1], "action_mask": int8 [5]}`` (the
    layout of :attr:`observation_parts`); actions are ``Discrete(5)``. Agents
    that finish leave :attr:`agents`; actions given for them are ignored. The
    env does not reset itself: call :meth:`reset` once :attr:`agents` is empty.
    ``infos[agent]`` holds ``outcome``, ``steps`` and ``start_dist`` (ints) and ``acting``
    (bool): whether the next ``step`` applies this agent's action. It is True for every live
    agent except with ``move_order="sequential"``, where the agents take turns: each step
    moves the one agent whose turn it is, every live agent still passes an action, and the
    others' actions are ignored.

    Keyword arguments are :class:`MinefieldConfig` fields except ``num_envs``
    (always 1), plus ``render_mode`` in ``{None, "rgb_array", "ansi"}``.

    Args:
        render_mode: ``None``, ``"rgb_array"`` (:func:`render_rgb`) or ``"ansi"``
            (:func:`render_text`).
        **kwargs: :class:`MinefieldConfig` fields except ``num_envs``.

    Raises:
        ValueError: an unknown field, a field out of range, ``num_envs`` or a bad
            ``render_mode``.

    Examples:
        >>> from torchrl_falcon.envs import MinefieldParallelEnv
        >>> env = MinefieldParallelEnv(n_agents=2, grid_size=8, n_mines=3, seed=0)
        >>> obs, infos = env.reset(seed=0)
        >>> env.agents, obs["agent_0"]["observation"].shape, obs["agent_0"]["action_mask"]
        (['agent_0', 'agent_1'], (19,), array([1, 1, 1, 1, 1], dtype=int8))
        >>> infos["agent_0"]
        {'outcome': 0, 'steps': 0, 'start_dist': 4, 'acting': True}
        >>> obs, rewards, terminations, truncations, infos = env.step({a: 2 for a in env.agents})
        >>> sorted(rewards), terminations
        (['agent_0', 'agent_1'], {'agent_0': False, 'agent_1': False})
    """

    metadata: ClassVar[dict[str, Any]] = {
        "name": "minefield_v0",
        "render_modes": ["rgb_array", "ansi"],
        "is_parallelizable": True,
    }

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        self._init_field(render_mode, kwargs)

    @classmethod
    def from_config(
        cls,
        config: MinefieldConfig | Mapping[str, Any],
        render_mode: str | None = None,
        **overrides: Any,
    ) -> MinefieldParallelEnv:
        """Build from a :class:`MinefieldConfig` or mapping (``num_envs`` is forced to 1)."""
        if not isinstance(config, MinefieldConfig):
            config = MinefieldConfig.from_mapping(config)
        kwargs = dataclasses.asdict(config)
        kwargs.update(overrides)
        kwargs["num_envs"] = 1
        return cls(render_mode=render_mode, **kwargs)

    # ------------------------------------------------------------------ helpers
    def _observations(self, agents: list[str]) -> dict[str, dict[str, np.ndarray]]:
        return agent_observations(self.dynamics, self._index, agents)

    def _infos(self, agents: list[str]) -> dict[str, dict[str, int]]:
        return agent_infos(self.dynamics, self._index, agents)

    # ------------------------------------------------------------------ API
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        if seed is not None:
            self.dynamics.seed(seed)
        self.dynamics.reset()
        self.agents = list(self.possible_agents)
        return self._observations(self.agents), self._infos(self.agents)

    def step(
        self, actions: Mapping[str, Any]
    ) -> tuple[dict[str, Any], dict[str, float], dict[str, bool], dict[str, bool], dict[str, Any]]:
        if not self.agents:
            raise ValueError("step() called with no live agents: call reset() first")
        unknown = sorted(set(actions) - set(self.possible_agents))
        if unknown:
            raise ValueError(
                f"unknown agent(s) {unknown}: allowed names are {self.possible_agents}"
            )
        missing = sorted(set(self.agents) - set(actions))
        if missing:
            raise ValueError(f"no action given for live agent(s) {missing} in field 0")
        # Done agents' entries are ignored by the dynamics; 2 (straight) is a placeholder.
        row = [2] * self.config.n_agents
        for a in self.agents:
            row[self._index[a]] = _as_action(actions[a], self._index[a], a)
        action = torch.tensor([row], dtype=torch.int64)
        reward = self.dynamics.step(action)[0].tolist()
        d = self.dynamics
        term, trunc = d.terminated[0].tolist(), d.truncated[0].tolist()
        live = self.agents
        obs = self._observations(live)
        rewards = {a: float(reward[self._index[a]]) for a in live}
        terminations = {a: bool(term[self._index[a]]) for a in live}
        truncations = {a: bool(trunc[self._index[a]]) for a in live}
        infos = self._infos(live)
        self.agents = [a for a in live if not (terminations[a] or truncations[a])]
        return obs, rewards, terminations, truncations, infos

