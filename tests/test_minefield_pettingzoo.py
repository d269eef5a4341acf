"""MinefieldParallelEnv: PettingZoo API, TorchRL's PettingZooWrapper, same dynamics as MinefieldEnv."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.envs.utils import MarlGroupMapType, check_env_specs

from torchrl_falcon.envs import MinefieldConfig, MinefieldEnv, MinefieldParallelEnv, Outcome
from torchrl_falcon.envs.dynamics import MinefieldDynamics


@pytest.mark.parametrize("n_agents", [1, 4])
@pytest.mark.parametrize("task", ["navigation", "pursuit"])
def test_parallel_api_test(n_agents, task):
    env = MinefieldParallelEnv(n_agents=n_agents, task=task, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the API test reports dead/live agent mistakes as warnings
        parallel_api_test(env, num_cycles=100)


def test_uses_the_shared_dynamics_and_matches_the_batched_env():
    assert isinstance(MinefieldParallelEnv().dynamics, MinefieldDynamics)
    pz = MinefieldParallelEnv(n_agents=2, seed=11, max_steps=8)
    tr = MinefieldEnv(num_envs=1, n_agents=2, seed=11, max_steps=8)
    obs, _ = pz.reset()
    td = tr.reset()
    rng = np.random.default_rng(0)
    for _ in range(3):  # three trials
        while pz.agents:
            for i, a in enumerate(pz.possible_agents):
                if a in obs:
                    np.testing.assert_allclose(
                        obs[a]["observation"], td["agents", "observation"][0, i].numpy()
                    )
                    np.testing.assert_array_equal(
                        obs[a]["action_mask"], td["agents", "action_mask"][0, i].numpy()
                    )
            acts = {a: int(rng.choice(np.flatnonzero(obs[a]["action_mask"]))) for a in pz.agents}
            obs, rew, term, trunc, info = pz.step(acts)
            action = torch.tensor([[acts.get(a, 2) for a in pz.possible_agents]])
            td.set(("agents", "action"), action)
            out, td = tr.step_and_maybe_reset(td)
            for i, a in enumerate(pz.possible_agents):
                if a in rew:
                    assert rew[a] == pytest.approx(out["next", "agents", "reward"][0, i, 0].item())
                    assert term[a] == out["next", "agents", "terminated"][0, i, 0].item()
                    assert trunc[a] == out["next", "agents", "truncated"][0, i, 0].item()
                    assert info[a]["outcome"] == out["next", "stats", "outcome"][0, i].item()
        assert out["next", "done"].all()
        obs, _ = pz.reset()


def test_dead_agents_leave_and_rewards_follow_the_rules():
    pz = MinefieldParallelEnv(n_agents=2, seed=0)
    pz.reset()
    G = pz.config.grid_size
    mines = torch.zeros(G, G, dtype=torch.bool)
    mines[5, 6] = True
    pz.dynamics.set_state(mines, (0, 15), [(5, 5), (12, 12)], [2, 6])  # E, W
    obs, rew, term, trunc, info = pz.step({"agent_0": 2, "agent_1": 2})
    assert trunc == {"agent_0": False, "agent_1": False}
    assert rew == {"agent_0": 0.0, "agent_1": pytest.approx(1 / 13)}  # (12,11) -> (0,15): rd 12
    assert term == {"agent_0": True, "agent_1": False}
    assert info["agent_0"]["outcome"] == Outcome.MINE
    assert pz.agents == ["agent_1"]
    obs, rew, *_ = pz.step({"agent_1": 2, "agent_0": 4})  # the dead agent's action is ignored
    assert set(obs) == set(rew) == {"agent_1"}
    assert obs["agent_1"]["observation"].dtype == np.float32
    assert obs["agent_1"]["action_mask"].dtype == np.int8


def test_bad_inputs_raise_value_errors_naming_the_agent():
    pz = MinefieldParallelEnv(n_agents=2, seed=0)
    pz.reset()
    G = pz.config.grid_size
    pz.dynamics.set_state(torch.zeros(G, G, dtype=torch.bool), (9, 9), [(0, 5), (4, 4)], [0, 0])
    with pytest.raises(ValueError, match=r"agent 0 in field 0 is masked"):
        pz.step({"agent_0": 2, "agent_1": 2})
    with pytest.raises(ValueError, match=r"action 7 of agent 1 in field 0"):
        pz.step({"agent_0": 0, "agent_1": 7})
    with pytest.raises(ValueError, match=r"agent 1 \(agent_1\) in field 0"):
        pz.step({"agent_0": 0, "agent_1": 1.5})
    with pytest.raises(ValueError, match=r"unknown agent"):
        pz.step({"agent_0": 0, "agent_1": 1, "agent_9": 1})
    with pytest.raises(ValueError, match=r"no action given for live agent\(s\) \['agent_1'\]"):
        pz.step({"agent_0": 0})
    with pytest.raises(ValueError, match=r"num_envs"):
        MinefieldParallelEnv(num_envs=4)
    with pytest.raises(ValueError, match=r"render_mode"):
        MinefieldParallelEnv(render_mode="human")
    pz.step({"agent_0": np.int64(0), "agent_1": np.array(2)})  # numpy integers are fine


def test_torchrl_pettingzoo_wrapper():
    pz = MinefieldParallelEnv.from_config(MinefieldConfig(n_agents=3, seed=0))
    env = PettingZooWrapper(
        pz, use_mask=True, categorical_actions=True, group_map=MarlGroupMapType.ALL_IN_ONE_GROUP
    )
    check_env_specs(env, seed=0)
    data = env.rollout(40, break_when_any_done=False)
    assert data["next", "agents", "observation", "observation"].shape == (40, 3, 19)
    assert data["next", "agents", "action_mask"].shape == (40, 3, 5)


def test_render_modes():
    pz = MinefieldParallelEnv(render_mode="rgb_array", seed=0)
    pz.reset()
    frame = pz.render()
    assert frame.dtype == np.uint8 and frame.shape[2] == 3
    pz = MinefieldParallelEnv(render_mode="ansi", seed=0)
    pz.reset()
    assert "T" in pz.render()
    assert MinefieldParallelEnv().render() is None
