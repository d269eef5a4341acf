"""MinefieldAECEnv: PettingZoo's turn-based API on the sequential dynamics."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from pettingzoo.test import api_test

from torchrl_falcon.envs import MinefieldAECEnv, MinefieldConfig, MinefieldDynamics, Outcome
from torchrl_falcon.envs.testing import heading


def grid(env: MinefieldAECEnv, mines=()) -> torch.Tensor:
    G = env.config.grid_size
    g = torch.zeros(G, G, dtype=torch.bool)
    for r, c in mines:
        g[r, c] = True
    return g


def live_step(env: MinefieldAECEnv, action: int) -> str:
    """Step the selected (live) agent; return its name."""
    agent = env.agent_selection
    assert not (env.terminations[agent] or env.truncations[agent])
    env.step(action)
    return agent


@pytest.mark.parametrize("n_agents", [1, 2, 4])
@pytest.mark.parametrize("task", ["navigation", "pursuit"])
def test_api_test(n_agents, task):
    env = MinefieldAECEnv(n_agents=n_agents, task=task, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # dead/live agent mistakes are reported as warnings
        # Style notes api_test prints for every dict (action-masked) observation space.
        warnings.filterwarnings("ignore", message="Observation space for each agent probably")
        warnings.filterwarnings("ignore", message="Observation is not a NumPy array")
        api_test(env, num_cycles=100)


def test_move_into_another_agent_ends_both_and_removes_them():
    env = MinefieldAECEnv(n_agents=3, seed=0)
    env.reset()
    # agent_0 at (5,5) facing E steps straight onto agent_1 at (5,6); agent_2 is far away.
    env.dynamics.set_state(grid(env), (0, 15), [(5, 5), (5, 6), (12, 12)], [heading("E")] * 3)
    assert env.agent_selection == "agent_0"
    live_step(env, 2)
    assert env.rewards == {"agent_0": 0.0, "agent_1": 0.0, "agent_2": 0.0}
    assert env.terminations == {"agent_0": True, "agent_1": True, "agent_2": False}
    assert env.truncations == {"agent_0": False, "agent_1": False, "agent_2": False}
    assert env.infos["agent_0"]["outcome"] == env.infos["agent_1"]["outcome"] == Outcome.COLLISION
    # The finished agents are selected first, one by one, and leave on a None step.
    for dead in ("agent_0", "agent_1"):
        assert env.agent_selection == dead
        obs, cum, term, trunc, info = env.last()
        assert (cum, term, trunc, info["outcome"]) == (0.0, True, False, Outcome.COLLISION)
        assert obs["action_mask"].dtype == np.int8
        with pytest.raises(ValueError, match="only valid action is None"):
            env.step(2)
        env.step(None)
        assert dead not in env.agents and dead not in env.rewards and dead not in env.infos
    assert env.agents == ["agent_2"]
    assert env.agent_selection == "agent_2" and int(env.dynamics.turn[0]) == 2
    assert env.infos["agent_2"]["acting"]
    live_step(env, 2)
    assert env.agent_selection == "agent_2"  # the only one left keeps the turn


def test_two_agents_colliding_end_the_episode():
    env = MinefieldAECEnv(n_agents=2, seed=0)
    env.reset()
    env.dynamics.set_state(grid(env), (0, 15), [(5, 5), (5, 6)], [heading("E")] * 2)
    live_step(env, 2)
    assert env.rewards == {"agent_0": 0.0, "agent_1": 0.0}
    assert all(env.terminations.values())
    env.step(None)
    env.step(None)
    assert env.agents == [] and env.rewards == {} and env.terminations == {}
    assert list(env.agent_iter()) == []
    with pytest.raises(ValueError, match=r"call reset\(\) first"):
        env.step(2)


def test_selection_follows_the_dynamics_turn_and_skips_done_agents():
    env = MinefieldAECEnv(n_agents=3, seed=0)
    env.reset()
    # Everyone walks north; agent_1 hits the mine at (6, 6) on its 2nd move.
    env.dynamics.set_state(
        grid(env, [(6, 6)]), (0, 15), [(8, 2), (8, 6), (8, 10)], [heading("N")] * 3
    )
    seen = []
    for _ in range(9):
        agent = env.agent_selection
        if env.terminations[agent] or env.truncations[agent]:
            seen.append(f"{agent}:done")
            env.step(None)
            continue
        assert agent == env.possible_agents[int(env.dynamics.turn[0])]
        assert [env.infos[a]["acting"] for a in env.agents] == [a == agent for a in env.agents]
        seen.append(agent)
        env.step(2)
    assert seen == [
        "agent_0", "agent_1", "agent_2", "agent_0", "agent_1", "agent_1:done",
        "agent_2", "agent_0", "agent_2",
    ]
    assert env.agents == ["agent_0", "agent_2"]
    assert int(env.dynamics.outcome[0, 1]) == Outcome.MINE
    # Moves never turn an agent here: each has moved straight north once per round.
    assert env.dynamics.pos[0, :, 0].tolist() == [5, 6, 5]
    # last() reports what the agent earned since it last acted: others' moves pay it 0,
    # so agent_0 sees its own last reward, the utility at (5, 2): 1 / (1 + 13).
    assert env.agent_selection == "agent_0"
    assert env.last()[1] == pytest.approx(1 / 14)


@pytest.mark.parametrize("task", ["navigation", "pursuit"])
def test_random_play_matches_the_sequential_dynamics(task):
    kw = dict(n_agents=3, task=task, max_steps=10, seed=5)
    env = MinefieldAECEnv(**kw)
    direct = MinefieldDynamics(MinefieldConfig(move_order="sequential", **kw))
    rng = np.random.default_rng(0)
    env.reset()
    direct.reset()
    outcomes = []
    for _ in range(4):  # four trials
        totals = dict.fromkeys(env.possible_agents, 0.0)
        direct_totals = torch.zeros(3)
        for agent in env.agent_iter():
            obs, _, term, trunc, _ = env.last()
            if term or trunc:
                env.step(None)
                continue
            i = env.possible_agents.index(agent)
            assert int(direct.turn[0]) == i
            np.testing.assert_array_equal(obs["observation"], direct.obs[0, i].numpy())
            np.testing.assert_array_equal(obs["action_mask"], direct.action_mask()[0, i].numpy())
            a = int(rng.choice(np.flatnonzero(obs["action_mask"])))
            env.step(a)
            row = torch.as_tensor(rng.integers(0, 5, size=(1, 3)), dtype=torch.int64)  # ignored
            row[0, i] = a
            reward = direct.step(row)[0]
            direct_totals += reward
            for b in env.agents:
                j = env.possible_agents.index(b)
                assert env.rewards[b] == pytest.approx(float(reward[j]))
                totals[b] += env.rewards[b]
            for name in ("pos", "heading", "target", "outcome", "steps", "terminated", "truncated", "turn"):
                assert torch.equal(getattr(env.dynamics, name), getattr(direct, name)), name
        for j, b in enumerate(env.possible_agents):
            assert totals[b] == pytest.approx(float(direct_totals[j]))
        outcomes += direct.outcome[0].tolist()
        assert bool(direct.field_done[0])
        env.reset()
        direct.reset()
    assert set(outcomes) - {Outcome.RUNNING}  # the trials ended in real outcomes


def test_bad_inputs_raise_value_errors():
    env = MinefieldAECEnv(n_agents=2, seed=0)
    env.reset()
    env.dynamics.set_state(grid(env), (9, 9), [(0, 5), (4, 4)], [heading("N")] * 2)
    with pytest.raises(ValueError, match=r"action 7 of agent 0 in field 0 is invalid: allowed values are 0..4"):
        env.step(7)
    with pytest.raises(ValueError, match=r"action 2 \(front\) of agent 0 in field 0 is masked"):
        env.step(2)  # north from row 0 leaves the grid
    with pytest.raises(ValueError, match=r"agent 0 \(agent_0\) in field 0 is invalid"):
        env.step(1.5)
    with pytest.raises(ValueError, match=r"no action given for live agent 0 \(agent_0\)"):
        env.step(None)
    # Nothing moved: still agent_0's turn, with no step taken.
    assert env.agent_selection == "agent_0" and env.dynamics.steps[0].tolist() == [0, 0]
    env.step(np.int64(0))  # numpy integers are fine; west along row 0
    assert env.agent_selection == "agent_1"
    with pytest.raises(ValueError, match=r"move_order='simultaneous' is invalid.*use MinefieldParallelEnv"):
        MinefieldAECEnv(move_order="simultaneous")
    with pytest.raises(ValueError, match=r"move_order='simultaneous' is invalid"):
        MinefieldAECEnv.from_config({"n_agents": 2}, move_order="simultaneous")
    with pytest.raises(ValueError, match=r"move_order='simultaneous' is invalid.*use MinefieldParallelEnv"):
        MinefieldAECEnv.from_config({"n_agents": 2, "move_order": "simultaneous"})  # a YAML section asking for it
    with pytest.raises(ValueError, match=r"num_envs=4 is invalid.*MinefieldAECEnv is one field"):
        MinefieldAECEnv(num_envs=4)
    with pytest.raises(ValueError, match=r"render_mode"):
        MinefieldAECEnv(render_mode="human")


def test_noop_mode_accepts_masked_moves():
    env = MinefieldAECEnv(n_agents=1, masked_action="noop", seed=0)
    env.reset()
    env.dynamics.set_state(grid(env), (9, 9), [(0, 5)], [heading("N")])
    env.step(2)
    assert env.dynamics.pos[0, 0].tolist() == [0, 5] and env.dynamics.steps[0, 0] == 1


def test_from_config_seeding_and_render():
    env = MinefieldAECEnv.from_config(MinefieldConfig(n_agents=2, num_envs=8, seed=0))
    assert env.config.move_order == "sequential" and env.config.num_envs == 1
    assert MinefieldAECEnv.from_config({"n_agents": 4, "task": "pursuit"}).config.n_agents == 4
    env.reset(seed=3)
    first = env.observe("agent_1")["observation"]
    env.step(int(np.flatnonzero(env.observe("agent_0")["action_mask"])[0]))
    env.reset(seed=3)
    np.testing.assert_array_equal(env.observe("agent_1")["observation"], first)
    assert env.observe("agent_0")["observation"].dtype == np.float32
    assert env.observation_space("agent_0").contains(env.observe("agent_0"))
    env = MinefieldAECEnv(render_mode="rgb_array", seed=0)
    env.reset()
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape[2] == 3
    env = MinefieldAECEnv(render_mode="ansi", seed=0)
    env.reset()
    assert "T" in env.render()
    assert MinefieldAECEnv().render() is None
