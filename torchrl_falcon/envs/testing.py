"""Helpers for tests and demos: hand-built fields and one-step actions on :class:`MinefieldEnv`."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase

from .dynamics import HEADING_NAMES
from .minefield import MinefieldEnv

__all__ = ["act", "current", "heading", "make_env", "place"]


def heading(name: str) -> int:
    """Index of a heading name (``"N"``, ``"NE"``, ... ``"NW"``)."""
    return HEADING_NAMES.index(name)


def make_env(**kwargs: object) -> MinefieldEnv:
    """A reset :class:`MinefieldEnv` (seed 0 unless given)."""
    kwargs.setdefault("seed", 0)
    env = MinefieldEnv(**kwargs)
    env.reset()
    return env


def place(
    env: MinefieldEnv,
    pos: Sequence[tuple[int, int]],
    target: tuple[int, int],
    mines: Iterable[tuple[int, int]] = (),
    headings: Sequence[str] | None = None,
    field: int = 0,
) -> None:
    """Put a hand-built trial into ``field``: agent cells, target, mine cells, heading names."""
    G = env.config.grid_size
    grid = torch.zeros(G, G, dtype=torch.bool)
    for r, c in mines:
        grid[r, c] = True
    hd = None if headings is None else [heading(h) for h in headings]
    env.dynamics.set_state(grid, target, list(pos), hd, field=field)


def act(env: MinefieldEnv, actions: Sequence[int] | Sequence[Sequence[int]]) -> TensorDictBase:
    """Step with ``actions`` ([n] for one field, or [B][n]); return the ``next`` tensordict."""
    a = torch.as_tensor(actions, dtype=torch.int64).reshape(*env.batch_size, env.n_agents)
    td = TensorDict({("agents", "action"): a}, batch_size=env.batch_size)
    return env.step(td)["next"]


def current(env: MinefieldEnv) -> TensorDictBase:
    """The env's current observation tensordict (as a reset would report it)."""
    return env._output(reward=None)
