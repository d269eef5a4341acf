"""The BFS oracle: exact distances on hand-built fields, optimal play on random ones."""

from __future__ import annotations

import torch

from torchrl_falcon.envs import MinefieldEnv, Outcome
from torchrl_falcon.envs.oracle import (
    INF,
    OraclePolicy,
    grid_distance,
    heading_distance,
    oracle_actions,
    solvable_share,
)
from torchrl_falcon.envs.testing import make_env, place


def start_costs(env: MinefieldEnv) -> tuple[torch.Tensor, torch.Tensor]:
    d = env.dynamics
    b = torch.arange(d.num_envs).unsqueeze(-1)
    head = heading_distance(d.mines, d.target)[b, d.pos[..., 0], d.pos[..., 1], d.heading]
    grid = grid_distance(d.mines, d.target)[b, d.pos[..., 0], d.pos[..., 1]]
    return head, grid


def test_detour_around_a_wall_of_mines():
    env = make_env()
    wall = [(r, 4) for r in range(5, 12)]
    place(env, pos=[(8, 2)], target=(8, 6), mines=wall, headings=["E"])
    head, grid = start_costs(env)
    # Crossing column 4 needs row <= 4 or >= 12: 4 rows away and 4 rows back.
    assert grid.item() == 8 and head.item() == 8
    for _ in range(8):
        env.dynamics.step(oracle_actions(env.dynamics))
    assert env.dynamics.outcome[0, 0].item() == Outcome.SUCCESS
    assert env.dynamics.steps[0, 0].item() == 8


def test_heading_constraint_costs_extra_steps_when_the_target_is_behind():
    env = make_env()
    place(env, pos=[(8, 8)], target=(10, 8), headings=["N"])
    head, grid = start_costs(env)
    # Grid BFS: S, S. With heading N the agent can only turn 90 degrees per move: E, S, SW.
    assert grid.item() == 2 and head.item() == 3


def test_enclosed_target_is_unreachable():
    env = make_env()
    ring = [(r, c) for r in range(4, 7) for c in range(4, 7) if (r, c) != (5, 5)]
    place(env, pos=[(12, 12)], target=(5, 5), mines=ring, headings=["NW"])
    head, grid = start_costs(env)
    assert grid.item() >= INF and head.item() >= INF


def test_oracle_solves_every_solvable_field_with_normalized_step_one_where_possible():
    env = MinefieldEnv(num_envs=400, seed=0)
    td = env.reset()
    d = env.dynamics
    head, grid = start_costs(env)
    sd = d.start_dist.clone()
    solvable = head <= env.config.max_steps
    clear = grid == sd  # some shortest path holds no mine
    # A mine-free Chebyshev path is always executable with the 5 heading-relative moves.
    assert torch.equal(head[clear], sd[clear])
    policy = OraclePolicy(env)
    for _ in range(env.config.max_steps):
        td = env.step(policy(td))["next"]
        if td["done"].all():
            break
    outcome, steps = td["stats", "outcome"], td["stats", "steps"]
    assert (outcome[solvable] == Outcome.SUCCESS).all()
    assert torch.equal(steps[solvable], head[solvable])  # optimal: the BFS length
    assert torch.equal(steps[clear], sd[clear])  # normalized step exactly 1
    assert clear.float().mean() > 0.8 and (~clear).any()


def test_oracle_catches_the_prey_in_pursuit():
    env = MinefieldEnv(num_envs=64, task="pursuit", seed=1)
    td = env.reset()
    policy = OraclePolicy(env)
    for _ in range(env.config.max_steps):
        td = env.step(policy(td))["next"]
    # A random-walk prey at one cell per step is caught far more often than not.
    assert (td["stats", "outcome"] == Outcome.SUCCESS).float().mean() > 0.7


def test_solvable_share_reports_small_shares():
    shares = solvable_share(num_fields=500, seed=0)
    assert set(shares) == {"unreachable", "unsolvable", "detour"}
    assert 0 <= shares["unreachable"] <= shares["unsolvable"] < 0.05
    assert 0 < shares["detour"] < 0.3


def test_grid_distance_uses_all_eight_neighbours():
    env = make_env()
    # From the corner (15,15) with (14,14) and (15,14) mined, the only way out is north.
    place(env, pos=[(15, 15)], target=(13, 15), mines=[(14, 14), (15, 14)], headings=["N"])
    head, grid = start_costs(env)
    assert grid.item() == 2 and head.item() == 2
    place(env, pos=[(15, 15)], target=(15, 12), mines=[(14, 14), (15, 14)], headings=["W"])
    head, grid = start_costs(env)
    assert grid.item() == 4  # N to (14,15), NW to (13,14), SW to (14,13), SW to (15,12)
