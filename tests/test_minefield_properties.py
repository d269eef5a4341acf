"""Invariants of the minefield under random play on random small configurations (hypothesis)."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_falcon.envs import MinefieldEnv, Outcome, masked_random_action
from torchrl_falcon.envs import dynamics as dynamics_module


@pytest.fixture(autouse=True, params=["torch", "numba"])
def backend(request, monkeypatch):
    """Every rule test runs on both dynamics backends (the default "auto" is numba on CPU)."""
    monkeypatch.setattr(dynamics_module, "resolve_backend", lambda config: request.param)
    return request.param


@settings(max_examples=25, deadline=None)
@given(
    grid_size=st.integers(3, 9),
    n_agents=st.integers(1, 5),
    mine_share=st.floats(0.0, 0.5),
    task=st.sampled_from(["navigation", "pursuit"]),
    max_steps=st.integers(1, 12),
    seed=st.integers(0, 2**31 - 1),
)
def test_invariants_hold_under_random_play(grid_size, n_agents, mine_share, task, max_steps, seed):
    cells = grid_size**2
    n_mines = int(mine_share * (cells - n_agents - 1))
    env = MinefieldEnv(
        num_envs=4,
        n_agents=n_agents,
        grid_size=grid_size,
        n_mines=n_mines,
        max_steps=max_steps,
        task=task,
        seed=seed,
    )
    gen = torch.Generator().manual_seed(seed)
    td = env.reset()
    d = env.dynamics
    for _ in range(2 * max_steps + 2):
        frozen = td["agents", "observation"].clone()
        was_done = td["agents", "done"].squeeze(-1).clone()
        td.set(("agents", "action"), masked_random_action(td["agents", "action_mask"], gen))
        out, td = env.step_and_maybe_reset(td)
        nxt = out["next"]
        obs = nxt["agents", "observation"]
        assert obs.min() >= 0 and obs.max() <= 1
        reward = nxt["agents", "reward"].squeeze(-1)
        assert reward.min() >= 0 and reward.max() <= 1
        # Absorbing: agents done before this step are unchanged and unrewarded.
        assert (reward[was_done] == 0).all()
        assert torch.equal(obs[was_done], frozen[was_done])
        assert nxt["agents", "done"].squeeze(-1)[was_done].all()
        # Active agents are on free cells, never two on one cell, never on a mine.
        active = nxt["agents", "mask"]
        G = grid_size
        flat = d.pos[..., 0] * G + d.pos[..., 1]
        assert not d.mines.flatten(1).gather(1, flat)[d.active].any()
        for b in range(4):
            cells_b = flat[b][d.active[b]]
            assert cells_b.unique().numel() == cells_b.numel()
        outcome = nxt["stats", "outcome"]
        assert torch.equal(active, outcome == Outcome.RUNNING)
        assert (nxt["stats", "steps"] <= max_steps).all()
        if task == "pursuit":
            tgt = d.target
            assert not d.mines[torch.arange(4), tgt[:, 0], tgt[:, 1]].any()
        else:
            assert not (outcome == Outcome.TEAM_CAPTURE).any()
        assert torch.equal(nxt["stats", "valid"], nxt["done"])
