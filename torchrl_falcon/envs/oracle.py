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

from .dynamics import MinefieldConfig, MinefieldDynamics

__all__ = [
    "INF",
    "OraclePolicy",
    "grid_distance",
    "heading_distance",
    "oracle_actions",
    "solvable_share",
]

INF = 1 << 20  # "unreachable"; far above any path length on a grid


def _shift(values: torch.Tensor, d_row: int, d_col: int, fill: int) -> torch.Tensor:
    """``out[b, r, c, ...] = values[b, r + d_row, c + d_col, ...]`` (``fill`` off-grid)."""
    B, G = values.shape[0], values.shape[1]
    padded = torch.full(
        (B, G + 2, G + 2, *values.shape[3:]), fill, dtype=values.dtype, device=values.device
    )
    padded[:, 1 : G + 1, 1 : G + 1] = values
    return padded[:, 1 + d_row : 1 + d_row + G, 1 + d_col : 1 + d_col + G]


def grid_distance(dyn: MinefieldDynamics) -> torch.Tensor:
    """``[B,G,G]`` BFS steps from every cell to the target over 8-connected mine-free cells."""
    B, G = dyn.num_envs, dyn.grid_size
    dist = torch.full((B, G, G), INF, dtype=torch.long, device=dyn.device)
    dist[torch.arange(B, device=dyn.device), dyn.target[:, 0], dyn.target[:, 1]] = 0
    deltas = dyn._deltas.tolist()
    while True:
        best = torch.stack([_shift(dist, dr, dc, INF) for dr, dc in deltas]).amin(0)
        new = torch.minimum(dist, best + 1)
        new = torch.where(dyn.mines, INF, new)
        if torch.equal(new, dist):
            return dist
        dist = new


def heading_distance(dyn: MinefieldDynamics) -> torch.Tensor:
    """``[B,G,G,8]`` fewest actions from (cell, heading) to the target, obeying the 5-action rule.

    Includes the env's corner rule (a stuck agent turns in place), so the
    result is exact for the dynamics, not only for paths that avoid corners.
    """
    B, G, dev = dyn.num_envs, dyn.grid_size, dyn.device
    deltas = dyn._deltas.tolist()
    dist = torch.full((B, G, G, 8), INF, dtype=torch.long, device=dev)
    dist[torch.arange(B, device=dev), dyn.target[:, 0], dyn.target[:, 1]] = 0
    mines = dyn.mines.unsqueeze(-1)
    # Stuck states: a corner cell facing its corner (all 5 moves leave the grid).
    stuck = torch.zeros(G, G, 8, dtype=torch.bool, device=dev)
    stuck[0, 0, 7] = stuck[0, G - 1, 1] = stuck[G - 1, G - 1, 3] = stuck[G - 1, 0, 5] = True
    while True:
        # arrive[b, p, h'] = dist of the state reached by moving from p along h'.
        arrive = torch.stack(
            [_shift(dist[..., h], dr, dc, INF) for h, (dr, dc) in enumerate(deltas)], dim=-1
        )
        # From heading h the reachable new headings are h-2..h+2.
        by_move = torch.stack([arrive.roll(-k, dims=-1) for k in range(-2, 3)]).amin(0)
        by_turn = torch.stack([dist.roll(-k, dims=-1) for k in range(-2, 3)]).amin(0)
        best = torch.where(stuck, by_turn, by_move)
        new = torch.where(mines, INF, torch.minimum(dist, best + 1))
        if torch.equal(new, dist):
            return dist
        dist = new


def _gather_cells(table: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """``table[b, pos[b,i,0], pos[b,i,1], ...]`` for ``pos [B,n,2]``."""
    b = torch.arange(table.shape[0], device=table.device).unsqueeze(-1)
    return table[b, pos[..., 0], pos[..., 1]]


def oracle_actions(dyn: MinefieldDynamics, dist: torch.Tensor | None = None) -> torch.Tensor:
    """``[B,n]`` greedy actions on :func:`heading_distance` (recomputed unless given).

    Ties go to the lowest action index. On unsolvable fields the agent takes any
    on-grid move that avoids a mine if one exists (then any allowed action).
    Done agents get action 2; it is ignored.
    """
    dist = heading_distance(dyn) if dist is None else dist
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

    Re-plans every call (cheap: one batched relaxation), so it also chases a
    moving prey. Reads ``env.dynamics`` rather than the observations, so it
    works on the env object itself, not through ``SerialEnv``/``ParallelEnv``.
    """

    def __init__(self, env: Any) -> None:
        self.env = env

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(("agents", "action"), oracle_actions(self.env.dynamics))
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
        grid = _gather_cells(grid_distance(dyn), dyn.pos)[:take]
        head = heading_distance(dyn)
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
