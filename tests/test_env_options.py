"""The Java navigator's env options (issue 15): sonar_coding, timeout_reward, obs_parts.

Hand-computed values on hand-built fields, on both backends (bitwise equality under random
play is in tests/test_fast_dynamics.py).
"""

from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_falcon.envs import (
    MinefieldConfig,
    MinefieldDynamics,
    MinefieldEnv,
    MinefieldParallelEnv,
    Outcome,
)

BACKENDS = ["torch", "numba"]


def _f32(values: list[float]) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64).to(torch.float32)


def _field(backend: str, **kw) -> MinefieldDynamics:
    """8x8: mine at (0, 5), target (7, 0); agent 0 at (0, 3) heading E, agent 1 at (2, 3).

    Agent 0's rays (left N, front-left NE, front E, front-right SE, right S): the border at
    d = 1, 1; the mine at d = 2; the border at d = 5 and d = 8 (the agent at (2, 3) is not a
    mine). Its agent sonars: agent 1 on the right ray at d = 2. Target offset (7, -3): SW,
    i.e. back-right (index 3) of heading E; range 1/(1+7).
    """
    dyn = MinefieldDynamics(MinefieldConfig(backend=backend, grid_size=8, n_mines=1, n_agents=2, seed=0, **kw))
    mines = torch.zeros(8, 8, dtype=torch.bool)
    mines[0, 5] = True
    dyn.reset()
    dyn.set_state(mines, target=[7, 0], pos=[[0, 3], [2, 3]], heading=[2, 0])
    return dyn


BEARING_BACK_RIGHT = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(
    ("coding", "mine", "agent"),
    [
        ("inverse_plus_one", [1 / 2, 1 / 2, 1 / 3, 1 / 6, 1 / 9], [0, 0, 0, 0, 1 / 3]),  # 1/(1+d), paper
        ("inverse", [1, 1, 1 / 2, 1 / 5, 1 / 8], [0, 0, 0, 0, 1 / 2]),  # 1/d, the Java
    ],
)
def test_sonar_coding(backend, coding, mine, agent):
    dyn = _field(backend, sonar_coding=coding)
    expected = _f32(mine + agent + BEARING_BACK_RIGHT + [1 / 8])  # the range keeps 1/(1+rd)
    assert torch.equal(dyn.obs[0, 0], expected)
    assert torch.equal(dyn.observe()[0, 0], expected)
    # After a step (the step kernel's observation): agent 0 takes action 3 (turn right to
    # SE) to (1, 4). Its rays from there: left NE (0, 5) is the mine, d = 1; front-left E
    # (1, 5)..(1, 7), border d = 4; front SE (2, 5)..(4, 7), border d = 4; front-right S
    # (2, 4)..(7, 4), border d = 7; right SW (2, 3) is agent 1's old cell (it moved N), the
    # border after (4, 1): d = 5 (mine sonars ignore agents anyway).
    dyn.step(torch.tensor([[3, 2]]))
    d = [1, 4, 4, 7, 5]
    code = (lambda x: 1 / x) if coding == "inverse" else (lambda x: 1 / (1 + x))
    assert torch.equal(dyn.obs[0, 0, :5], _f32([code(x) for x in d]))
    assert torch.equal(dyn.obs, dyn.observe())


@pytest.mark.parametrize("backend", BACKENDS)
def test_inverse_coding_adjacent_mine_reads_one_and_empty_agent_ray_reads_zero(backend):
    dyn = MinefieldDynamics(MinefieldConfig(backend=backend, grid_size=8, n_mines=1, n_agents=2, seed=0, sonar_coding="inverse"))
    mines = torch.zeros(8, 8, dtype=torch.bool)
    mines[3, 4] = True  # adjacent, straight ahead of agent 0 (heading N from (4, 4))
    dyn.reset()
    dyn.set_state(mines, target=[0, 0], pos=[[4, 4], [4, 0]], heading=[0, 2])
    assert dyn.obs[0, 0, 2].item() == 1.0  # front: adjacent mine, 1/1
    # Agent sonars of agent 0 (heading N): agent 1 at (4, 0) is on the left ray (W), d = 4.
    assert torch.equal(dyn.obs[0, 0, 5:10], _f32([1 / 4, 0, 0, 0, 0]))
    # The far border: agent 1 (heading E) front ray (4, 1)..(4, 7): the agent at (4, 4) is no
    # obstacle for mine sonars; border at d = 8 -> 1/8, never 0.
    assert dyn.obs[0, 1, 2].item() == pytest.approx(1 / 8)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("move_order", ["simultaneous", "sequential"])
@pytest.mark.parametrize("reward_mode", ["immediate", "delayed"])
@pytest.mark.parametrize(("timeout_reward", "expected"), [("utility", 1 / 7), ("zero", 0.0)])
def test_timeout_reward(backend, move_order, reward_mode, timeout_reward, expected):
    """One agent at (0, 0) facing SE towards the target (7, 7); max_steps=1: it moves to
    (1, 1), rd = 6, and times out: utility 1/(1+6), or 0."""
    dyn = MinefieldDynamics(
        MinefieldConfig(
            backend=backend, grid_size=8, n_mines=0, max_steps=1, seed=0, move_order=move_order,
            reward_mode=reward_mode, timeout_reward=timeout_reward,
        )
    )
    dyn.reset()
    dyn.set_state(torch.zeros(8, 8, dtype=torch.bool), target=[7, 7], pos=[[0, 0]])
    assert int(dyn.heading[0, 0]) == 3  # SE
    reward = dyn.step(torch.tensor([[2]]))
    assert int(dyn.outcome[0, 0]) == Outcome.TIMEOUT and bool(dyn.truncated[0, 0])
    assert reward[0, 0].item() == pytest.approx(expected)


@pytest.mark.parametrize("backend", BACKENDS)
def test_timeout_reward_zero_keeps_success_and_team_capture(backend):
    """Pursuit, max_steps=1: agent 0 at (0, 1) heading E steps onto the prey at (0, 2)
    (reward 1); agent 1 at (5, 5) faces NW, moves to (4, 4) and gets TEAM_CAPTURE with the
    utility 1/(1+4), not a timeout's 0."""
    dyn = MinefieldDynamics(
        MinefieldConfig(backend=backend, grid_size=8, n_mines=0, n_agents=2, max_steps=1, seed=0,
                        task="pursuit", reward_mode="delayed", timeout_reward="zero")
    )
    dyn.reset()
    dyn.set_state(torch.zeros(8, 8, dtype=torch.bool), target=[0, 2], pos=[[0, 1], [5, 5]], heading=[2, 7])
    reward = dyn.step(torch.tensor([[2, 2]]))
    assert dyn.outcome[0].tolist() == [Outcome.SUCCESS, Outcome.TEAM_CAPTURE]
    assert reward[0].tolist() == pytest.approx([1.0, 1 / 5])


@pytest.mark.parametrize("backend", BACKENDS)
def test_obs_parts_select_columns(backend):
    full = _field(backend)
    some = _field(backend, obs_parts=["mine_sonar", "agent_sonar", "target_range"])
    assert some.obs_dim == 11
    assert some.parts == {"mine_sonar": slice(0, 5), "agent_sonar": slice(5, 10), "target_range": slice(10, 11)}
    assert torch.equal(some.obs, torch.cat((full.obs[..., 0:10], full.obs[..., 18:19]), -1))
    java = _field(backend, obs_parts=["mine_sonar", "target_bearing"], sonar_coding="inverse")
    assert java.obs_dim == 13 and not java.agent_sonar
    assert java.parts == {"mine_sonar": slice(0, 5), "target_bearing": slice(5, 13)}
    assert torch.equal(java.obs[0, 0], _f32([1, 1, 1 / 2, 1 / 5, 1 / 8, *BEARING_BACK_RIGHT]))
    action = torch.tensor([[3, 2]])
    for d in (full, some, java):
        d.step(action)
        assert torch.equal(d.obs, d.observe())
    assert torch.equal(some.obs, torch.cat((full.obs[..., 0:10], full.obs[..., 18:19]), -1))


def test_obs_parts_in_the_front_ends():
    parts = ["mine_sonar", "target_bearing"]
    env = MinefieldEnv(num_envs=3, n_agents=2, obs_parts=parts, seed=0)
    assert env.obs_dim == 13 and list(env.observation_parts) == parts
    check_env_specs(env)
    td = env.reset()
    assert td["agents", "observation"].shape == (3, 2, 13)
    keys = set(td["agents"].keys())
    assert "target_range" not in keys and "agent_sonar" not in keys and "target_bearing" in keys
    assert torch.equal(td["agents", "target_bearing"], td["agents", "observation"][..., 5:13])
    pz = MinefieldParallelEnv(obs_parts=parts, seed=0)
    assert pz.observation_space("agent_0")["observation"].shape == (13,)
    obs, _ = pz.reset(seed=1)
    assert obs["agent_0"]["observation"].shape == (13,)
    assert MinefieldConfig(n_agents=4, obs_parts=["agent_sonar", "target_bearing"]).obs_dim == 13


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"obs_parts": []}, r"obs_parts=\[\] is invalid: allowed values are null or a non-empty list"),
        ({"obs_parts": "mine_sonar"}, r"obs_parts='mine_sonar' is invalid"),
        ({"obs_parts": ["mine_sonars"]}, r"unknown part\(s\) \['mine_sonars'\] \(did you mean 'mine_sonars' -> 'mine_sonar'\?\)"),
        ({"obs_parts": ["target_bearing", "mine_sonar"]}, r"in that order \(here: \['mine_sonar', 'target_bearing'\]\)"),
        ({"obs_parts": ["mine_sonar", "mine_sonar"]}, r"in that order \(here: \['mine_sonar'\]\)"),
        ({"obs_parts": ["mine_sonar"], "agent_sonar": True}, r"with agent_sonar=True: list 'agent_sonar' too"),
        ({"obs_parts": ["agent_sonar"], "agent_sonar": False}, r"with agent_sonar=False: leave 'agent_sonar' out"),
        ({"sonar_coding": "inverse_square"}, r"^sonar_coding='inverse_square' is invalid: allowed values are \['inverse_plus_one', 'inverse'\]"),
        ({"timeout_reward": 0}, r"^timeout_reward=0 is invalid: allowed values are \['utility', 'zero'\]"),
    ],
)
def test_option_validation(kw, message):
    with pytest.raises(ValueError, match=message):
        MinefieldConfig(**kw)


def test_defaults_are_the_paper():
    cfg = MinefieldConfig()
    assert (cfg.sonar_coding, cfg.timeout_reward, cfg.obs_parts) == ("inverse_plus_one", "utility", None)
    assert cfg.obs_dim == 14 and MinefieldConfig(n_agents=2).obs_dim == 19
