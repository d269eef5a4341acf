"""Bad input to the minefield front ends (issue 13, "Env"): each raises a clear error naming it."""

from __future__ import annotations

import re

import pytest
import torch

from torchrl_falcon.envs import (
    MinefieldAECEnv,
    MinefieldConfig,
    MinefieldDynamics,
    MinefieldEnv,
    MinefieldParallelEnv,
)

BACKENDS = ["torch", "numba"]


def _message(fn) -> str:
    with pytest.raises(ValueError) as info:
        fn()
    return str(info.value)


@pytest.mark.parametrize("env_cls", [MinefieldParallelEnv, MinefieldAECEnv])
@pytest.mark.parametrize("seed", [-1, 1.5, True, 2**64])
def test_pettingzoo_reset_seed_is_validated_like_the_constructor(env_cls, seed):
    expected = _message(lambda: env_cls(seed=seed))
    assert expected.startswith(f"seed={seed!r} is invalid: allowed values are an integer in 0..")
    env = env_cls(seed=0)
    assert _message(lambda: env.reset(seed=seed)) == expected
    env.reset(seed=2**64 - 1)  # the largest seed works


@pytest.mark.parametrize("backend", BACKENDS)
def test_torchrl_set_seed_is_validated(backend):
    env = MinefieldEnv(seed=0, backend=backend)
    for seed in (-1, 2**64):
        with pytest.raises(ValueError, match=rf"^seed={seed} is invalid"):
            env.set_seed(seed)
    with pytest.raises(ValueError, match=r"^seed=18446744073709551616 is invalid"):
        MinefieldEnv(seed=2**64, backend=backend)


@pytest.mark.parametrize("env_cls", [MinefieldParallelEnv, MinefieldAECEnv])
@pytest.mark.parametrize("action", [2**64, -(2**63) - 1, 5, -1])
def test_pettingzoo_out_of_range_action_is_named(env_cls, action):
    env = env_cls(seed=0, n_agents=2)
    env.reset(seed=0)
    pattern = rf"^action {re.escape(str(action))} of agent 0 in field 0 is invalid: allowed values are 0\.\.4"
    with pytest.raises(ValueError, match=pattern):
        if env_cls is MinefieldParallelEnv:
            env.step({"agent_0": action, "agent_1": 2})
        else:
            env.step(action)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("move_order", ["simultaneous", "sequential"])
def test_step_before_reset_raises(backend, move_order):
    env = MinefieldEnv(seed=0, n_agents=2, backend=backend, move_order=move_order)
    td = env.full_action_spec.zero()
    with pytest.raises(RuntimeError, match=r"before any reset.*call env\.reset\(\) first"):
        env.step(td)
    dyn = MinefieldDynamics(MinefieldConfig(seed=0, backend=backend))
    with pytest.raises(RuntimeError, match=r"call env\.reset\(\) first"):
        dyn.step(torch.tensor([[2]]))
    env.reset()
    env.step(env.rand_action())  # fine once reset


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("move_order", ["simultaneous", "sequential"])
@pytest.mark.parametrize("bad", [7, 5, -1])
def test_out_of_range_action_is_never_applied_without_check_actions(backend, move_order, bad):
    env = MinefieldEnv(seed=0, num_envs=2, n_agents=2, backend=backend, move_order=move_order, check_actions=False)
    td = env.reset()
    before = (env.dynamics.pos.clone(), env.dynamics.heading.clone())
    action = torch.full((2, 2), 2)
    action[1, 0] = bad  # agent 0 moves first in sequential mode too
    td["agents", "action"] = action
    with pytest.raises(ValueError, match=rf"^action {bad} of agent 0 in field 1 is invalid: allowed values are 0\.\.4"):
        env.step(td)
    assert torch.equal(env.dynamics.pos, before[0]) and torch.equal(env.dynamics.heading, before[1])
    # Wrong dtypes are not silently cast either.
    td["agents", "action"] = torch.full((2, 2), 2.0)
    with pytest.raises(ValueError, match=r"action dtype must be torch\.int64"):
        env.step(td)


@pytest.mark.parametrize("backend", BACKENDS)
def test_check_actions_false_only_skips_the_mask_check(backend):
    """Hand-built: agent at (0, 5) heading N; action 2 (straight) leaves the grid."""
    env = MinefieldEnv(seed=0, grid_size=8, n_mines=0, backend=backend, check_actions=False)
    env.reset()
    env.dynamics.set_state(torch.zeros(8, 8, dtype=torch.bool), target=[7, 5], pos=[[0, 5]], heading=[0])
    td = env._output(None)
    td["agents", "action"] = torch.tensor([[2]])
    out = env.step(td)
    # The masked move is a no-op (documented), not an error: cell and heading unchanged.
    assert env.dynamics.pos[0, 0].tolist() == [0, 5] and int(env.dynamics.heading[0, 0]) == 0
    assert int(env.dynamics.steps[0, 0]) == 1
    assert out["next", "agents", "reward"].item() == pytest.approx(1 / 8)
    strict = MinefieldEnv(seed=0, grid_size=8, n_mines=0, backend=backend)
    strict.reset()
    strict.dynamics.set_state(torch.zeros(8, 8, dtype=torch.bool), target=[7, 5], pos=[[0, 5]], heading=[0])
    with pytest.raises(ValueError, match=r"action 2 \(front\) of agent 0 in field 0 is masked"):
        strict.dynamics.step(torch.tensor([[2]]))


def _unusable_device() -> str:
    return "cuda" if not torch.cuda.is_available() else f"cuda:{torch.cuda.device_count()}"


@pytest.mark.parametrize("cls", [MinefieldEnv, MinefieldParallelEnv, MinefieldAECEnv])
def test_unusable_device_is_a_clear_error(cls):
    device = _unusable_device()
    with pytest.raises(ValueError, match=rf"^device='{device}' is invalid: it cannot hold tensors"):
        cls(device=device, backend="torch")
    with pytest.raises(ValueError, match=rf"^device='{device}' is invalid"):
        cls(device=device)  # backend="auto" resolves to torch off the CPU


def test_config_plus_overrides():
    cfg = MinefieldConfig(num_envs=3, n_agents=2, seed=4)
    env = MinefieldEnv(cfg, seed=5, max_steps=9)
    assert (env.config.num_envs, env.config.n_agents, env.config.seed, env.config.max_steps) == (3, 2, 5, 9)
    assert cfg.seed == 4 and cfg.max_steps == 30  # the given config is not modified
    env = MinefieldEnv({"n_agents": 4}, num_envs=2)
    assert env.batch_size == (2,) and env.n_agents == 4
    assert MinefieldEnv(n_agents=2, num_envs=2, seed=1).config == MinefieldConfig(n_agents=2, num_envs=2, seed=1)
    with pytest.raises(ValueError, match=r"unknown minefield parameter\(s\) \['n_agent'\] \(did you mean 'n_agent' -> 'n_agents'\?\)"):
        MinefieldEnv(n_agent=2)
    with pytest.raises(ValueError, match=r"\['grid'\] \(did you mean 'grid' -> 'grid_size'\?\)"):
        MinefieldEnv({"grid": 8})
    with pytest.raises(ValueError, match=r"\['devce'\] \(did you mean 'devce' -> 'device'\?\)"):
        MinefieldParallelEnv(devce="cpu")
    with pytest.raises(ValueError, match=r"\['zzz'\]: allowed names"):
        MinefieldEnv(zzz=1)
    with pytest.raises(ValueError, match=r"^config=3 is invalid"):
        MinefieldEnv(3)
