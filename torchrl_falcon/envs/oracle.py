"""A scripted shortest-path policy: the sanity oracle for the minefield (section 4.1).

Two breadth-first searches, both run as batched fixed-point relaxations over
every field at once (BFS distances are the fixed point of
``d(x) = 1 + min over successors d(x')``, ``d(target) = 0``):

- :func:`grid_distance`: plain BFS over 8-connected moves avoiding mines (no
  heading). It equals the Chebyshev distance ``sd`` exactly when at least one
  shortest path is free of mines.
- :func:`heading_distance`: BFS over (cell, heading) states with the env's 5
  actions (no move may turn more than 90 degrees), so every planned move is one
  the agent can take. A Chebyshev-length path never needs a sharper turn (two
  moves 135/180 degrees apart can be merged into one shorter move) and the
  starting heading faces the target, so whenever ``grid_distance == sd`` this
  distance is ``sd`` too.

:class:`OraclePolicy` acts greedily on :func:`heading_distance`; it ignores the
other agents (it is a single-agent sanity tool), and in pursuit it re-plans
toward the prey's current cell every step. It reads the env's state directly.

``python -m torchrl_falcon.envs.oracle`` prints the share of unsolvable random
fields at the default settings.
"""

from __future__ import annotations

import argparse
from typing import Any

import torch
from tensordict import TensorDictBase

from .dynamics import HEADING_DELTAS, MinefieldConfig, MinefieldDynamics

__all__ = [
    "INF",
    "OraclePolicy",
    "grid_distance",
    "heading_distance",
    "oracle_actions",
    "solvable_share",
]

INF = 30_000  # "unreachable"; far above any path length, and INF + 2 still fits int16
_DTYPE = torch.int16  # distances are small: int16 halves the memory traffic of the sweeps
_DELTAS = HEADING_DELTAS  # the dynamics' own heading numbering


def _init(mines: torch.Tensor, target: torch.Tensor, *tail: int) -> torch.Tensor:
    B, G = mines.shape[0], mines.shape[1]
    dist = torch.full((B, G, G, *tail), INF, dtype=_DTYPE, device=mines.device)
    dist[torch.arange(B, device=mines.device), target[:, 0], target[:, 1]] = 0
    return dist


def _padded(dist: torch.Tensor) -> torch.Tensor:
    """``dist`` inside a one-cell ``INF`` border, so off-grid neighbours read INF."""
    B, G = dist.shape[0], dist.shape[1]
    out = torch.full((B, G + 2, G + 2, *dist.shape[3:]), INF, dtype=dist.dtype, device=dist.device)
    out[:, 1 : G + 1, 1 : G + 1] = dist
    return out


def grid_distance(mines: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``[B,G,G]`` BFS steps from every cell to the target over 8-connected mine-free cells.

    ``mines`` is ``[B,G,G]`` bool and ``target`` ``[B,2]`` (e.g. ``dyn.mines, dyn.target``).
    """
    G = mines.shape[1]
    dist = _init(mines, target)
    while True:
        pad = _padded(dist)
        best = torch.stack([pad[:, 1 + dr : 1 + dr + G, 1 + dc : 1 + dc + G] for dr, dc in _DELTAS])
        best = best.amin(0)
        new = torch.minimum(dist, best + 1).masked_fill_(mines, INF)
        if torch.equal(new, dist):
            return dist.long()
        dist = new


def heading_distance(mines: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``[B,G,G,8]`` fewest actions from (cell, heading) to the target, obeying the 5-action rule.

    Includes the env's corner rule (a stuck agent turns in place), so the
    result is exact for the dynamics, not only for paths that avoid corners.
    """
    G = mines.shape[1]
    dist = _init(mines, target, 8)
    mines8 = mines.unsqueeze(-1).expand_as(dist)
    # Stuck states: a corner cell facing its corner (all 5 moves leave the grid).
    corners = ((0, 0, 7), (0, G - 1, 1), (G - 1, G - 1, 3), (G - 1, 0, 5))
    while True:
        pad = _padded(dist)
        # arrive[b, p, h'] = dist of the state reached by moving from p along h'.
        arrive = torch.stack(
            [
                pad[:, 1 + dr : 1 + dr + G, 1 + dc : 1 + dc + G, h]
                for h, (dr, dc) in enumerate(_DELTAS)
            ],
            dim=-1,
        )
        # From heading h the new heading is one of h-2..h+2: a cyclic window of 5.
        ext = torch.cat((arrive[..., 6:], arrive, arrive[..., :2]), dim=-1)  # index i <-> h = i - 2
        m2 = torch.minimum(ext[..., :-1], ext[..., 1:])
        m4 = torch.minimum(m2[..., :-2], m2[..., 2:])
        best = torch.minimum(m4[..., :8], ext[..., 4:12])
        for r, c, h in corners:
            turn = dist[:, r, c, [(h + k) % 8 for k in range(-2, 3)]].amin(-1)
            best[:, r, c, h] = turn
        new = torch.minimum(dist, best + 1).masked_fill_(mines8, INF)
        if torch.equal(new, dist):
            return dist.long()
        dist = new


def _gather_cells(table: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """``table[b, pos[b,i,0], pos[b,i,1], ...]`` for ``pos [B,n,2]``."""
    b = torch.arange(table.shape[0], device=table.device).unsqueeze(-1)
    return table[b, pos[..., 0], pos[..., 1]]


def oracle_actions(dyn: MinefieldDynamics, dist: torch.Tensor | None = None) -> torch.Tensor:
    """``[B,n]`` greedy actions on :func:`heading_distance` (computed unless given).

    Ties go to the lowest action index. On unsolvable fields the agent takes any
    on-grid move that avoids a mine if one exists (then any allowed action).
    Done agents get action 2; it is ignored.
    """
    dist = heading_distance(dyn.mines, dyn.target) if dist is None else dist
    G = dyn.grid_size
    dirs = dyn._sensor_dirs(dyn.heading)  # [B,n,5]
    cand = dyn.pos.unsqueeze(-2) + dyn._deltas[dirs]  # [B,n,5,2]
    inside = dyn._inside(cand)
    c = cand.clamp(0, G - 1)
    b = torch.arange(dyn.num_envs, device=dyn.device)[:, None, None]
    move_cost = dist[b, c[..., 0], c[..., 1], dirs]
    mine = dyn.mines[b, c[..., 0], c[..., 1]]
    cost = torch.where(mine, INF + 1, move_cost)
    cost = torch.where(inside, cost, INF + 2)
    # Stuck (no on-grid move): every action turns in place.
    pos_b = dyn.pos.unsqueeze(-2).expand_as(cand)
    turn_cost = dist[b, pos_b[..., 0], pos_b[..., 1], dirs]
    stuck = ~inside.any(-1, keepdim=True)
    cost = torch.where(stuck, turn_cost, cost)
    action = cost.argmin(-1)
    return torch.where(dyn.active, action, torch.full_like(action, 2))


class OraclePolicy:
    """Callable policy for :class:`~torchrl_falcon.envs.MinefieldEnv`: writes ``("agents","action")``.

    Keeps :func:`heading_distance` per field and recomputes it only for fields
    whose mines or target changed (a new trial, or a prey move in pursuit).
    Reads ``env.dynamics`` rather than the observations, so it works on the
    env object itself, not through ``SerialEnv``/``ParallelEnv``.
    """

    def __init__(self, env: Any) -> None:
        self.env = env
        self._mines: torch.Tensor | None = None
        self._target: torch.Tensor | None = None
        self._dist: torch.Tensor | None = None

    def distances(self) -> torch.Tensor:
        """``[B,G,G,8]`` heading-aware distances for the env's current fields."""
        d = self.env.dynamics
        if self._dist is None:
            self._dist = heading_distance(d.mines, d.target)
        else:
            changed = (self._target != d.target).any(-1) | (self._mines != d.mines).flatten(1).any(
                -1
            )
            if bool(changed.any()):
                idx = changed.nonzero().squeeze(-1)
                self._dist[idx] = heading_distance(d.mines[idx], d.target[idx])
        self._mines, self._target = d.mines.clone(), d.target.clone()
        return self._dist

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(("agents", "action"), oracle_actions(self.env.dynamics, self.distances()))
        return tensordict


def solvable_share(num_fields: int = 10_000, seed: int = 0, **config: Any) -> dict[str, float]:
    """Shares of random start layouts (``config`` = :class:`MinefieldConfig` fields).

    Returns per-agent shares: ``unreachable`` (no mine-free 8-connected path),
    ``unsolvable`` (no action sequence reaches the target within ``max_steps``),
    and ``detour`` (reachable in time, but every shortest path holds a mine).
    """
    chunk = min(num_fields, 2000)  # bounds memory: heading_distance is [chunk,G,G,8]
    cfg = MinefieldConfig(num_envs=chunk, seed=seed, **config)
    dyn = MinefieldDynamics(cfg)
    counts = {"unreachable": 0, "unsolvable": 0, "detour": 0}
    total = 0
    while total < num_fields:
        dyn.reset()
        take = min(chunk, num_fields - total)
        grid = _gather_cells(grid_distance(dyn.mines, dyn.target), dyn.pos)[:take]
        head = heading_distance(dyn.mines, dyn.target)
        b = torch.arange(chunk, device=dyn.device).unsqueeze(-1)
        start = head[b, dyn.pos[..., 0], dyn.pos[..., 1], dyn.heading][:take]
        solvable = start <= cfg.max_steps
        counts["unreachable"] += int((grid >= INF).sum())
        counts["unsolvable"] += int((~solvable).sum())
        counts["detour"] += int((solvable & (grid > dyn.start_dist[:take])).sum())
        total += take
    agents = total * cfg.n_agents
    return {k: v / agents for k, v in counts.items()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fields", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-agents", type=int, default=1)
    args = parser.parse_args(argv)
    shares = solvable_share(args.fields, args.seed, n_agents=args.n_agents)
    for name, value in shares.items():
        print(f"{name:12s} {value:.4%}")


if __name__ == "__main__":
    main()
