"""``move_order="sequential"`` (agents take turns, one move per step) and ``agent_sonar_range``.

Hand-built fields with hand-computed expectations; every test runs on both dynamics
backends (torch ops and the numba kernels; tests/test_fast_dynamics.py checks that the two
agree bit for bit over long random streams).
"""

from __future__ import annotations

import copy
import warnings

import pytest
import torch
from pettingzoo.test import parallel_api_test
from torchrl.envs.utils import check_env_specs

from torchrl_falcon import TDFalconConfig
from torchrl_falcon.collector import FalconCollector
from torchrl_falcon.envs import MinefieldConfig, MinefieldEnv, MinefieldParallelEnv, Outcome
from torchrl_falcon.envs import dynamics as dynamics_module
from torchrl_falcon.envs.dynamics import MinefieldDynamics
from torchrl_falcon.envs.minefield import masked_random_action
from torchrl_falcon.envs.testing import act, current, heading, make_env, place
from torchrl_falcon.objectives import FalconLoss
from torchrl_falcon.policy import FalconPolicy

SEQ = {"move_order": "sequential"}
STATE = (
    "pos", "heading", "target", "target_start", "mines", "mine_cells", "mine_valid", "active",
    "outcome", "steps", "start_dist", "terminated", "truncated", "t", "turn", "obs",
    "stats_valid", "last_reward", "trail", "target_trail",
)


@pytest.fixture(autouse=True, params=["torch", "numba"])
def backend(request, monkeypatch):
    """Every test runs on both dynamics backends (the default "auto" is numba on CPU)."""
    monkeypatch.setattr(dynamics_module, "resolve_backend", lambda config: request.param)
    return request.param


def step(d: MinefieldDynamics, actions) -> torch.Tensor:
    return d.step(torch.as_tensor(actions, dtype=torch.int64).reshape(d.num_envs, d.n_agents))


def one_hot(i: int, n: int) -> list[bool]:
    return [j == i for j in range(n)]


def test_fixture_selects_the_backend(backend):
    assert make_env(**SEQ).dynamics.backend == backend


# ---------------------------------------------------------------- 1. turn order
def test_only_the_turn_agent_moves_and_the_turn_skips_done_agents():
    env = make_env(num_envs=2, n_agents=3, **SEQ)
    d = env.dynamics
    # Field 0: agent 1 walks north onto the mine at (6, 6) on its 2nd move.
    place(env, pos=[(8, 2), (8, 6), (8, 10)], target=(0, 15), mines=[(6, 6)], headings=["N"] * 3)
    place(env, pos=[(12, 2), (12, 6), (12, 10)], target=(0, 15), headings=["N"] * 3, field=1)
    movers = [[0, 1, 2, 0, 1, 2, 0, 2], [0, 1, 2, 0, 1, 2, 0, 1]]
    rounds = [1, 1, 1, 2, 2, 2, 3, 3]  # t after each step (both fields)
    for k in range(8):
        turn = [movers[0][k], movers[1][k]]
        assert d.turn.tolist() == turn
        assert d.acting().tolist() == [one_hot(turn[0], 3), one_hot(turn[1], 3)]
        before = {name: getattr(d, name).clone() for name in ("pos", "heading", "steps")}
        # Everyone but the mover asks to turn right (a legal move that would also turn it E).
        action = torch.full((2, 3), 4)
        action[torch.arange(2), torch.tensor(turn)] = 2  # the mover goes straight (N)
        reward = step(d, action)
        for b in range(2):
            i = turn[b]
            for j in range(3):
                if j == i:
                    assert d.pos[b, j].tolist() == [before["pos"][b, j, 0] - 1, before["pos"][b, j, 1]]
                    assert d.steps[b, j] == before["steps"][b, j] + 1
                else:
                    assert d.pos[b, j].tolist() == before["pos"][b, j].tolist()
                    assert d.steps[b, j] == before["steps"][b, j]
                    assert reward[b, j] == 0.0  # only the mover's transition has a reward
            assert d.heading[b].tolist() == [heading("N")] * 3  # nobody turned right
            if (b, k) != (0, 4):
                # Utility of the move: 1 / (1 + Chebyshev distance to (0, 15)).
                r, c = d.pos[b, i].tolist()
                assert reward[b, i].item() == pytest.approx(1 / (1 + max(r, 15 - c)))
        assert d.t.tolist() == [rounds[k]] * 2
        if k == 4:
            assert d.outcome[0].tolist() == [Outcome.RUNNING, Outcome.MINE, Outcome.RUNNING]
            assert reward[0, 1] == 0.0
    # Field 0: 0 -> 2 after the mine (agent 1 skipped), then back to 0; field 1: 2 next.
    assert d.turn.tolist() == [0, 2]
    assert d.steps.tolist() == [[3, 2, 3], [3, 3, 2]]
    assert d.pos[0].tolist() == [[5, 2], [6, 6], [5, 10]]


def test_acting_is_empty_on_a_finished_field_and_one_hot_on_a_running_one():
    env = make_env(num_envs=2, n_agents=2, **SEQ)
    d = env.dynamics
    place(env, pos=[(5, 5), (5, 6)], target=(0, 15), headings=["E", "W"])  # 0 walks into 1
    place(env, pos=[(9, 5), (9, 9)], target=(0, 15), headings=["E", "W"], field=1)
    nxt = act(env, [[2, 2], [2, 2]])
    assert d.acting().tolist() == [[False, False], [False, True]]
    assert nxt["agents", "mask"].tolist() == [[False, False], [False, True]]
    assert nxt["done"][:, 0].tolist() == [True, False]
    assert d.turn.tolist() == [0, 1]


# ---------------------------------------------------------------- 2. collisions
def test_moving_onto_another_agent_fails_both_with_reward_zero():
    env = make_env(n_agents=3, **SEQ)
    d = env.dynamics
    place(env, pos=[(8, 4), (8, 5), (2, 2)], target=(0, 15), headings=["E", "N", "S"])
    nxt = act(env, [2, 2, 2])  # agent 0 moves E onto (8, 5), where agent 1 stands
    assert nxt["stats", "outcome"][0].tolist() == [Outcome.COLLISION, Outcome.COLLISION, Outcome.RUNNING]
    assert nxt["agents", "reward"][0, :, 0].tolist() == [0.0, 0.0, 0.0]
    assert nxt["agents", "terminated"][0, :, 0].tolist() == [True, True, False]
    assert nxt["agents", "mask"][0].tolist() == [False, False, True]
    assert d.pos[0, :2].tolist() == [[8, 5], [8, 5]] and d.pos[0, 2].tolist() == [2, 2]
    assert d.steps[0].tolist() == [1, 0, 0] and d.turn.tolist() == [2]
    assert not nxt["done"][0, 0]


def test_collisions_are_exactly_the_moves_along_a_ray_whose_agent_sonar_reads_half():
    layout = dict(
        # Agent 0 faces N at (8, 8): rays W, NW, N, NE, E for actions 0..4.
        pos=[(8, 8), (8, 7), (6, 8), (7, 9), (8, 10)],
        target=(0, 0),
        headings=["N", "S", "S", "S", "S"],
    )
    env = make_env(n_agents=5, **SEQ)
    d = env.dynamics
    place(env, **layout)
    sonar = current(env)["agents", "agent_sonar"][0, 0]
    assert sonar.tolist() == pytest.approx([1 / 2, 0, 1 / 3, 1 / 2, 1 / 3])
    for a in range(5):
        place(env, **layout)
        step(d, [a, 0, 0, 0, 0])
        foreseen = sonar[a].item() == 0.5
        assert (d.outcome[0, 0].item() == Outcome.COLLISION) == foreseen, a
        assert int((d.outcome[0] == Outcome.COLLISION).sum()) == (2 if foreseen else 0)
    place(env, **layout)
    step(d, [0, 0, 0, 0, 0])  # onto (8, 7): agents 0 and 1 fail, the turn skips 1
    assert d.outcome[0].tolist() == [Outcome.COLLISION, Outcome.COLLISION] + [Outcome.RUNNING] * 3
    assert d.turn.tolist() == [2]


def test_moving_onto_a_cell_where_done_agents_lie_is_not_a_collision():
    env = make_env(n_agents=3, **SEQ)
    d = env.dynamics
    place(env, pos=[(5, 5), (5, 6), (6, 6)], target=(0, 15), headings=["E", "S", "N"])
    assert current(env)["agents", "agent_sonar"][0, 2, 2].item() == 0.5  # sees them ahead
    act(env, [2, 2, 2])  # agent 0 onto (5, 6): 0 and 1 collide; the turn passes to 2
    assert d.turn.tolist() == [2]
    assert current(env)["agents", "agent_sonar"][0, 2].tolist() == [0.0] * 5  # done: unseen
    nxt = act(env, [2, 2, 2])  # agent 2 onto (5, 6), where both done agents lie
    assert d.pos[0].tolist() == [[5, 6], [5, 6], [5, 6]]
    assert nxt["stats", "outcome"][0].tolist() == [Outcome.COLLISION, Outcome.COLLISION, Outcome.RUNNING]
    # Utility at (5, 6): 1 / (1 + max(5, 9)).
    assert nxt["agents", "reward"][0, :, 0].tolist() == pytest.approx([0, 0, 1 / 10])
    assert d.turn.tolist() == [2] and d.t.tolist() == [1]  # both moves were round 1


# ---------------------------------------------------------------- 3. observations
def test_observations_are_recomputed_after_every_single_move():
    env = make_env(n_agents=2, **SEQ)
    d = env.dynamics
    place(env, pos=[(8, 4), (8, 8)], target=(0, 15), headings=["E", "W"])
    sonar = current(env)["agents", "agent_sonar"][0]
    assert sonar[:, 2].tolist() == pytest.approx([1 / 5, 1 / 5])  # 4 cells apart
    nxt = act(env, [2, 2])  # agent 0 -> (8, 5); agent 1 has not moved yet
    assert d.pos[0].tolist() == [[8, 5], [8, 8]]
    obs = nxt["agents", "observation"][0]
    assert nxt["agents", "agent_sonar"][0, :, 2].tolist() == pytest.approx([1 / 4, 1 / 4])
    torch.testing.assert_close(obs, d.observe()[0])
    # Agent 1's range is unchanged (it did not move), agent 0's is 1/(1+max(8, 10)).
    assert nxt["agents", "target_range"][0, :, 0].tolist() == pytest.approx([1 / 11, 1 / 9])
    nxt = act(env, [2, 2])  # agent 1 -> (8, 7): it acted on the reading 1/4
    assert nxt["agents", "agent_sonar"][0, :, 2].tolist() == pytest.approx([1 / 3, 1 / 3])
    nxt = act(env, [2, 2])  # agent 0 -> (8, 6), now adjacent
    assert nxt["agents", "agent_sonar"][0, :, 2].tolist() == pytest.approx([1 / 2, 1 / 2])
    torch.testing.assert_close(nxt["agents", "observation"][0], d.observe()[0])


# ---------------------------------------------------------------- 4. timeouts
@pytest.mark.parametrize("reward_mode", ["immediate", "delayed"])
def test_each_agent_times_out_after_its_own_last_move(reward_mode):
    env = make_env(n_agents=2, max_steps=3, reward_mode=reward_mode, **SEQ)
    d = env.dynamics
    place(env, pos=[(8, 2), (12, 2)], target=(0, 15), headings=["E", "E"])
    # Both walk E; utility 1/(1 + max(row, 15 - col)) after each move.
    utilities = [1 / 13, 1 / 13, 1 / 12, 1 / 13, 1 / 11, 1 / 13]
    for k in range(6):
        nxt = act(env, [2, 2])
        i = k % 2
        reward = nxt["agents", "reward"][0, :, 0]
        expected = utilities[k] if (reward_mode == "immediate" or k >= 4) else 0.0
        assert reward[i].item() == pytest.approx(expected)
        assert reward[1 - i].item() == 0.0
        if k < 4:
            assert d.active[0].tolist() == [True, True]
        if k == 4:  # agent 0's 3rd move: it times out, agent 1 still has one move
            assert d.outcome[0].tolist() == [Outcome.TIMEOUT, Outcome.RUNNING]
            assert nxt["agents", "truncated"][0, :, 0].tolist() == [True, False]
            assert not nxt["done"][0, 0] and d.turn.tolist() == [1]
    assert d.outcome[0].tolist() == [Outcome.TIMEOUT, Outcome.TIMEOUT]
    assert nxt["truncated"][0, 0] and nxt["done"][0, 0] and nxt["stats", "valid"][0, 0]
    assert d.steps[0].tolist() == [3, 3] and d.t.tolist() == [3]


def test_a_lone_survivor_times_out_after_its_own_max_steps_moves():
    env = make_env(n_agents=2, max_steps=3, **SEQ)
    d = env.dynamics
    place(env, pos=[(8, 2), (12, 2)], target=(0, 15), mines=[(12, 3)], headings=["E", "E"])
    act(env, [2, 2])  # agent 0 -> (8, 3)
    act(env, [2, 2])  # agent 1 onto the mine
    assert d.outcome[0].tolist() == [Outcome.RUNNING, Outcome.MINE] and d.turn.tolist() == [0]
    nxt = act(env, [2, 2])  # agent 0 -> (8, 4): its 2nd move
    assert d.outcome[0, 0] == Outcome.RUNNING and d.t.tolist() == [2]
    nxt = act(env, [2, 2])  # agent 0 -> (8, 5): its 3rd move, timeout
    assert d.outcome[0].tolist() == [Outcome.TIMEOUT, Outcome.MINE]
    assert nxt["agents", "reward"][0, :, 0].tolist() == pytest.approx([1 / 11, 0])
    assert nxt["done"][0, 0] and nxt["truncated"][0, 0]
    assert d.steps[0].tolist() == [3, 1] and d.t.tolist() == [3]


# ---------------------------------------------------------------- 5. pursuit
def test_pursuit_prey_moves_only_when_the_round_ends():
    env = make_env(n_agents=2, task="pursuit", **SEQ)
    d = env.dynamics
    place(env, pos=[(0, 2), (15, 2)], target=(8, 8), headings=["E", "E"])
    prey = d.target[0].tolist()
    for k in range(6):
        act(env, [2, 2])
        new = d.target[0].tolist()
        moved = max(abs(new[0] - prey[0]), abs(new[1] - prey[1]))
        # Open field, no agent near: at a round end (agent 1 moved) the prey always moves.
        assert moved == (1 if k % 2 == 1 else 0), k
        prey = new
    assert d.active[0].tolist() == [True, True] and d.t.tolist() == [3]


@pytest.mark.parametrize("reward_mode", ["immediate", "delayed"])
def test_pursuit_capture_by_the_mover_ends_the_trial_for_all(reward_mode):
    env = make_env(n_agents=3, task="pursuit", reward_mode=reward_mode, **SEQ)
    d = env.dynamics
    place(env, pos=[(2, 2), (8, 7), (12, 12)], target=(8, 8), headings=["E", "E", "N"])
    act(env, [2, 2, 2])  # agent 0 -> (2, 3); not a round end: the prey stays
    assert d.target[0].tolist() == [8, 8]
    nxt = act(env, [2, 2, 2])  # agent 1 onto the prey
    assert nxt["stats", "outcome"][0].tolist() == [Outcome.TEAM_CAPTURE, Outcome.SUCCESS, Outcome.TEAM_CAPTURE]
    # Capturer 1; the others the utility to the prey at (8, 8): 1/(1+6) and 1/(1+4).
    assert nxt["agents", "reward"][0, :, 0].tolist() == pytest.approx([1 / 7, 1.0, 1 / 5])
    assert nxt["agents", "terminated"][0, :, 0].tolist() == [True] * 3
    assert nxt["done"][0, 0] and nxt["terminated"][0, 0] and not nxt["truncated"][0, 0]
    assert d.target[0].tolist() == [8, 8] and d.steps[0].tolist() == [1, 1, 0]
    assert d.acting()[0].tolist() == [False] * 3


@pytest.mark.parametrize("move_order", ["simultaneous", "sequential"])
def test_pursuit_a_mover_timing_out_still_blocks_the_prey(move_order):
    env = make_env(n_agents=2, task="pursuit", max_steps=1, move_order=move_order)
    d = env.dynamics
    # Prey in the corner (0, 0), hemmed in by mines: its only free cell is (1, 1).
    place(env, pos=[(10, 10), (2, 2)], target=(0, 0), mines=[(0, 1), (1, 0)], headings=["S", "NW"])
    for _ in range(1 if move_order == "simultaneous" else 2):
        nxt = act(env, [2, 2])  # agent 1 -> (1, 1) on its last move, next to the prey
    assert d.outcome[0].tolist() == [Outcome.TIMEOUT, Outcome.TIMEOUT]
    assert d.pos[0, 1].tolist() == [1, 1]
    assert d.target[0].tolist() == [0, 0]  # the prey could not move onto agent 1
    assert nxt["agents", "reward"][0, 1, 0].item() == pytest.approx(1 / 2)  # utility, not 1


# ---------------------------------------------------------------- 6. one agent: same trajectories
@pytest.mark.parametrize("task", ["navigation", "pursuit"])
def test_one_agent_sequential_equals_simultaneous(task):
    kw = dict(num_envs=4, n_agents=1, grid_size=8, n_mines=6, max_steps=10, task=task, seed=3)
    sim = MinefieldDynamics(MinefieldConfig(**kw))
    seq = MinefieldDynamics(MinefieldConfig(**kw, move_order="sequential"))
    sim.reset()
    seq.reset()
    gen = torch.Generator().manual_seed(0)
    resets = 0
    for _ in range(80):
        mask = sim.action_mask()
        assert torch.equal(mask, seq.action_mask())
        assert torch.equal(sim.acting(), seq.acting())
        action = masked_random_action(mask, gen)
        assert torch.equal(sim.step(action), seq.step(action.clone()))
        for name in STATE:
            assert torch.equal(getattr(sim, name), getattr(seq, name)), name
        assert torch.equal(sim.generator.get_state(), seq.generator.get_state())
        done = sim.field_done
        if bool(done.any()):
            resets += int(done.sum())
            sim.reset(done)
            seq.reset(done.clone())
    assert resets >= 8  # many trials ended (and restarted) along the way


# ---------------------------------------------------------------- 7. action checks
def test_only_the_movers_action_is_checked():
    env = make_env(n_agents=3, **SEQ)
    d = env.dynamics
    # Agent 2 sits on the top edge facing N: action 2 would leave the grid.
    place(env, pos=[(8, 8), (10, 10), (0, 5)], target=(15, 15), headings=["S", "S", "N"])
    step(d, [2, 9, 2])  # agent 1: out of range, agent 2: masked; neither moves now
    step(d, [-1, 2, 7])  # agent 0 (done with its move) out of range
    assert d.pos[0].tolist() == [[9, 8], [11, 10], [0, 5]] and d.turn.tolist() == [2]
    pos, turn = d.pos.clone(), d.turn.clone()
    with pytest.raises(ValueError, match=r"action 2 \(front\) of agent 2 in field 0 is masked"):
        step(d, [2, 2, 2])
    with pytest.raises(ValueError, match="action 5 of agent 2 in field 0 is invalid"):
        step(d, [0, 0, 5])
    with pytest.raises(ValueError, match="action -1 of agent 2 in field 0 is invalid"):
        act(env, [2, 2, -1])
    assert torch.equal(d.pos, pos) and torch.equal(d.turn, turn)  # nothing changed
    step(d, [9, 9, 4])  # agent 2 turns E and moves to (0, 6)
    assert d.pos[0, 2].tolist() == [0, 6] and d.turn.tolist() == [0]


def test_masked_move_of_the_mover_as_noop_counts_its_move():
    env = make_env(n_agents=2, masked_action="noop", **SEQ)
    d = env.dynamics
    place(env, pos=[(0, 5), (10, 10)], target=(15, 15), headings=["N", "S"])
    step(d, [2, 9])
    assert d.pos[0].tolist() == [[0, 5], [10, 10]] and d.heading[0].tolist() == [0, 4]
    assert d.steps[0].tolist() == [1, 0] and d.turn.tolist() == [1]


# ---------------------------------------------------------------- 8. agent_sonar_range
@pytest.mark.parametrize("move_order", ["simultaneous", "sequential"])
def test_agent_sonar_range_cuts_off_farther_agents(move_order):
    # Agent 0 faces E at (8, 4): agent 1 two cells ahead, agent 2 adjacent on the left (N).
    layout = dict(pos=[(8, 4), (8, 6), (7, 4)], target=(0, 15), headings=["E", "N", "S"])
    expected = {1: [1 / 2, 0, 0, 0, 0], 2: [1 / 2, 0, 1 / 3, 0, 0], None: [1 / 2, 0, 1 / 3, 0, 0]}
    for reach, sonar in expected.items():
        env = make_env(n_agents=3, agent_sonar_range=reach, move_order=move_order)
        place(env, **layout)
        assert current(env)["agents", "agent_sonar"][0, 0].tolist() == pytest.approx(sonar), reach
    # After a step the backend recomputes them: 0 and 1 end adjacent, 3 cells from 2's ray.
    env = make_env(n_agents=3, agent_sonar_range=1, move_order=move_order)
    place(env, pos=[(8, 3), (8, 6), (15, 15)], target=(0, 0), headings=["E", "W", "N"])
    assert current(env)["agents", "agent_sonar"][0, :2].sum().item() == 0.0  # 3 cells apart
    for _ in range(1 if move_order == "simultaneous" else 2):
        nxt = act(env, [2, 2, 2])  # 0 -> (8, 4), 1 -> (8, 5)
    assert env.dynamics.pos[0, :2].tolist() == [[8, 4], [8, 5]]
    assert nxt["agents", "agent_sonar"][0, :2, 2].tolist() == [0.5, 0.5]


@pytest.mark.parametrize("bad", [0, -1, "x", 1.5, True])
def test_agent_sonar_range_is_validated(bad):
    with pytest.raises(ValueError, match=r"agent_sonar_range=.* is invalid: allowed values are an integer >= 1"):
        MinefieldConfig(agent_sonar_range=bad)
    with pytest.raises(ValueError, match="agent_sonar_range"):
        MinefieldEnv(n_agents=2, agent_sonar_range=bad)
    with pytest.raises(ValueError, match="agent_sonar_range"):
        MinefieldConfig.from_mapping({"n_agents": 2, "agent_sonar_range": bad})
    assert MinefieldConfig.from_mapping({"agent_sonar_range": 3}).agent_sonar_range == 3


# ---------------------------------------------------------------- 9. move_order validation
def test_move_order_is_validated():
    msg = r"move_order='bogus' is invalid: allowed values are \['simultaneous', 'sequential'\]"
    with pytest.raises(ValueError, match=msg):
        MinefieldConfig(move_order="bogus")
    with pytest.raises(ValueError, match=msg):
        MinefieldEnv(move_order="bogus")
    with pytest.raises(ValueError, match=msg):
        MinefieldConfig.from_mapping({"move_order": "bogus"})
    with pytest.raises(ValueError, match=msg):
        MinefieldParallelEnv(move_order="bogus")


# ---------------------------------------------------------------- 10. front ends
@pytest.mark.parametrize("task", ["navigation", "pursuit"])
def test_torchrl_env_specs_and_mask_in_a_rollout(task):
    env = MinefieldEnv(num_envs=3, n_agents=3, task=task, seed=0, **SEQ)
    check_env_specs(env, seed=0)
    env = MinefieldEnv(num_envs=4, n_agents=3, grid_size=8, n_mines=3, max_steps=5, task=task, seed=1, **SEQ)
    td = env.rollout(40, break_when_any_done=False)
    mask, nxt = td["agents", "mask"], td["next"]
    assert mask.shape == (4, 40, 3)
    assert bool((mask.sum(-1) == 1).all())  # every field runs at the start of a step
    running = ~nxt["done"][..., 0]
    assert torch.equal(nxt["agents", "mask"].sum(-1), running.long())
    # The marked agent is the one that moved: its step count (and only its) went up.
    assert torch.equal(nxt["stats", "steps"] - td["stats", "steps"], mask.long())
    if task == "navigation":
        assert bool((nxt["agents", "reward"][..., 0][~mask] == 0).all())
    assert bool(nxt["done"].any())  # trials ended and restarted


@pytest.mark.parametrize("task", ["navigation", "pursuit"])
def test_pettingzoo_acting_marks_the_turn_agent(task):
    pz = MinefieldParallelEnv(n_agents=3, task=task, grid_size=8, n_mines=3, max_steps=6, seed=0, **SEQ)
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):
        obs, infos = pz.reset()
        assert [infos[a]["acting"] for a in pz.possible_agents] == [True, False, False]
        while pz.agents:
            turn = int(pz.dynamics.turn[0])
            assert [infos[a]["acting"] for a in pz.agents] == [a == f"agent_{turn}" for a in pz.agents]
            steps = pz.dynamics.steps[0].tolist()
            acts = {}
            for a in pz.agents:
                mask = torch.as_tensor(obs[a]["action_mask"]).bool()
                acts[a] = int(masked_random_action(mask, gen))
            obs, rew, term, trunc, infos = pz.step(acts)
            assert pz.agents == [a for a in infos if not (term[a] or trunc[a])]
            acting = {a for a in infos if infos[a]["acting"]}
            assert acting == ({f"agent_{int(pz.dynamics.turn[0])}"} if pz.agents else set())
            assert set(pz.agents) >= acting
            mover = f"agent_{turn}"
            assert infos[mover]["steps"] == steps[turn] + 1
            assert all(infos[a]["steps"] == steps[pz._index[a]] for a in infos if a != mover)
            if task == "navigation":
                assert all(rew[a] == 0.0 for a in rew if a != mover)


@pytest.mark.parametrize("task", ["navigation", "pursuit"])
def test_parallel_api_test_in_sequential_mode(task):
    env = MinefieldParallelEnv(n_agents=3, task=task, seed=0, **SEQ)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_api_test(env, num_cycles=100)


# ---------------------------------------------------------------- 11. learning masks
@pytest.mark.parametrize("shared", [False, True])
def test_falcon_loss_learns_only_the_movers_transitions(shared):
    env = MinefieldEnv(num_envs=2, n_agents=3, grid_size=8, n_mines=3, max_steps=6, seed=0, **SEQ)
    policy = FalconPolicy.build(env.obs_dim, 5, 3, TDFalconConfig(), shared=shared, epsilon=0.3, seed=1)
    col = FalconCollector(env, policy)
    loss = FalconLoss(policy)
    gen = torch.Generator().manual_seed(5)
    changed = torch.zeros(policy.falcon.n_networks, dtype=torch.bool)
    for _ in range(20):
        batch = col.step()
        mask = batch["agents", "mask"]
        assert bool((mask.sum(-1) <= 1).all())
        # Scramble every transition of the agents that did not move: the update must not see them.
        junk = batch.clone()
        idle = ~mask
        for key in (("agents", "observation"), ("next", "agents", "observation")):
            junk[key][idle] = torch.rand(int(idle.sum()), env.obs_dim, generator=gen)
        junk["agents", "action"][idle] = torch.randint(0, 5, (int(idle.sum()),), generator=gen)
        junk["next", "agents", "reward"][idle] = torch.rand(int(idle.sum()), 1, generator=gen)
        ref = copy.deepcopy(policy.falcon)
        other = FalconLoss(FalconPolicy(copy.deepcopy(policy.falcon), 3, shared=shared))
        nodes = policy.falcon.num_nodes.clone()
        weights = policy.falcon.art.weight.clone()
        loss(batch)
        other(junk)
        assert torch.equal(policy.falcon.num_nodes, other.policy.falcon.num_nodes)
        n = int(policy.falcon.num_nodes.max())
        assert torch.equal(policy.falcon.art.weight[:, :n], other.policy.falcon.art.weight[:, :n])
        # Reference: learn the movers' transitions one by one (env order), nobody else's.
        for b in range(2):
            if not bool(mask[b].any()):
                continue
            i = int(mask[b].nonzero())
            net = 0 if shared else i
            active = torch.arange(ref.n_networks) == net

            def rows(key, t=batch[b], i=i, n_nets=ref.n_networks):
                x = t[key][i]
                return x.unsqueeze(0).expand(n_nets, *x.shape)

            ref.update(
                rows(("agents", "observation")), rows(("agents", "action")),
                rows(("next", "agents", "reward"))[:, 0], rows(("next", "agents", "observation")),
                rows(("next", "agents", "terminated"))[:, 0], rows(("next", "agents", "action_mask")),
                active=active,
            )
        assert torch.equal(ref.num_nodes, policy.falcon.num_nodes)
        assert torch.equal(ref.art.weight[:, :n], policy.falcon.art.weight[:, :n])
        if not shared:  # the networks of agents that did not move are untouched
            idle_net = ~mask.any(0)
            assert torch.equal(policy.falcon.num_nodes[idle_net], nodes[idle_net])
            k = min(weights.shape[1], policy.falcon.art.weight.shape[1])
            assert torch.equal(policy.falcon.art.weight[idle_net, :k], weights[idle_net, :k])
        changed |= policy.falcon.num_nodes != nodes
    assert bool(changed.all())  # every network learned something along the way
