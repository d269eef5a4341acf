"""Issue 27, the Python API: silent acceptance of bad arguments, and refused calls that changed state.

Each test fails on the code before the fix (see the issue's bullets):

* ``MinefieldEnv.reset(seed=...)`` honoured and checked as ``set_seed`` checks it;
* masks are bools or exact 0/1 everywhere (``FalconPolicy`` as ``TDFalcon.act``);
* ``TDFalconConfig`` built in code refuses what the YAML path refuses (``td_alpha=nan``, ``discount=2``);
* ``update_sequence`` is atomic when a ``CapacityError`` hits mid-way, on both backends;
* a refused ``act`` / ``update`` / ``update_and_act`` / ``update_sequence`` / ``q_values`` /
  cycle call leaves the random generator and the network as they were, on both backends;
* integer arguments are integers, seeds in range, dtypes floating, sizes bounded with clear errors.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import torch

from torchrl_falcon import FalconPolicy, FusionART, TDFalcon, TDFalconConfig
from torchrl_falcon.envs import MinefieldEnv
from torchrl_falcon.fusion_art import CapacityError
from torchrl_falcon.kernels import NUMBA_AVAILABLE

D, A = 4, 3
BACKENDS = ["torch", pytest.param("numba", marks=pytest.mark.skipif(not NUMBA_AVAILABLE, reason="numba not installed"))]
REFUSED = (ValueError, TypeError, CapacityError)


# ------------------------------------------------------------------ MinefieldEnv.reset(seed=...)
def test_reset_seed_is_honoured() -> None:
    env = MinefieldEnv(num_envs=3, seed=0)
    a = env.reset(seed=123)["agents", "observation"].clone()
    b = env.reset(seed=999)["agents", "observation"].clone()
    c = env.reset(seed=123)["agents", "observation"].clone()
    assert not torch.equal(a, b)  # before the fix the seed was ignored: two resets of one stream
    assert torch.equal(a, c)
    twin = MinefieldEnv(num_envs=3, seed=5)
    twin.set_seed(123, static_seed=True)
    assert torch.equal(twin.reset()["agents", "observation"], a)  # reset(seed=s) == set_seed(s) then reset()


@pytest.mark.parametrize("seed", ["abc", -1, 1.5, 2**70, math.nan, True])
def test_reset_seed_is_checked_like_set_seed(seed: Any) -> None:
    env = MinefieldEnv(num_envs=1, seed=0)
    with pytest.raises(ValueError, match=r"seed=.* is invalid: allowed values are an integer in 0\.\."):
        env.reset(seed=seed)
    with pytest.raises(ValueError, match=r"seed=.* is invalid"):
        env.set_seed(seed)


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"max_steps": 10**20}, r"max_steps=.* allowed values are an integer in 1\.\.2147483647"),
        ({"grid_size": 100000}, r"mostly the sonar ray table.*GiB bound .*MAX_ENV_BYTES"),
        ({"num_envs": 10**9}, r"mostly the fields.*GiB bound .*MAX_ENV_BYTES"),
        ({"max_steps": 10**8, "num_envs": 64}, r"trails.*record_trails=False"),
    ],
)
def test_env_sizes_are_bounded_before_allocating(overrides: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        MinefieldEnv(**overrides)


# ------------------------------------------------------------------ masks: bools or exact 0/1 everywhere
def test_policy_refuses_a_float_mask_that_act_refuses() -> None:
    policy = FalconPolicy(TDFalcon(D, 5, seed=0), n_agents=1)
    obs = torch.full((1, 1, D), 0.5)  # [B=1, n=1, D]
    bad = torch.tensor([[[0.0, 0.0, 2.0, 0.0, math.nan]]])
    with pytest.raises(ValueError, match=r"action_mask has value .* it must be a bool \(or exactly 0/1\)"):
        policy.act(obs, bad)
    with pytest.raises(ValueError, match=r"action_mask has value"):
        policy.falcon.act(obs.reshape(1, 1, D), 0.0, bad.reshape(1, 1, 5))
    ok = torch.tensor([[[0.0, 0.0, 1.0, 0.0, 0.0]]])  # exact 0/1 numbers are bools
    action, _ = policy.act(obs, ok)
    assert int(action.reshape(-1)[0]) == 2


# ------------------------------------------------------------------ TDFalconConfig as the YAML path
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"td_alpha": math.nan}, r"td_alpha: value nan is not a finite number"),
        ({"discount": 2.0}, r"discount: value 2.0 is out of range; allowed: 0.0 <= value <= 1.0"),
        ({"match_tracking_eps": math.inf}, r"match_tracking_eps"),
        ({"initial_capacity": 1.5}, r"initial_capacity=1.5 is invalid"),
        ({"max_nodes": True}, r"max_nodes=True is invalid"),
        ({"state_groups": [2.5, 1.5]}, r"state_groups\[0\]=2.5 is invalid"),
        ({"td_alpha": "0.5"}, r"td_alpha must be a number"),
    ],
)
def test_config_in_code_refuses_what_yaml_refuses(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        TDFalconConfig(**kwargs)


def test_config_in_code_and_yaml_share_the_rules() -> None:
    from torchrl_falcon.config import from_dict

    for key, value in (("td_alpha", math.nan), ("discount", 2.0)):
        with pytest.raises(ValueError, match=key):
            from_dict(TDFalconConfig, {key: value}, path="falcon")
        with pytest.raises(ValueError, match=key):
            TDFalconConfig(**{key: value})


# ------------------------------------------------------------------ integer arguments, seeds, dtypes, sizes
@pytest.mark.parametrize(
    ("build", "match"),
    [
        (lambda: TDFalcon(state_dim=1.5, n_actions=2), r"state_dim=1.5 is invalid"),
        (lambda: TDFalcon(14, 2.7), r"n_actions=2.7 is invalid"),
        (lambda: TDFalcon(14, True), r"n_actions=True is invalid"),
        (lambda: TDFalcon(14, 5, n_networks=2.0), r"n_networks=2.0 is invalid"),
        (lambda: TDFalcon(14, 5, seed=1.5), r"seed=1.5 is invalid"),
        (lambda: TDFalcon(14, 5, seed=-1), r"seed=-1 is invalid: .*unsigned 64-bit"),
        (lambda: TDFalcon(14, 5, seed=2**70), r"seed=\d+ is invalid: .*unsigned 64-bit"),
        (lambda: TDFalcon(14, 5, dtype=torch.int32), r"dtype=torch.int32 is invalid: .*floating-point"),
        (lambda: FusionART([1.5, 2]), r"channel_dims\[0\]=1.5 is invalid"),
        (lambda: FusionART([3, 2], seed=-1), r"seed=-1 is invalid"),
        (lambda: TDFalcon(14, 10**6), r"n_actions=1000000 is invalid: .*2\.\.65536"),
        (lambda: TDFalcon(10**7, 5), r"state_dim=10000000 is invalid"),
        (lambda: TDFalcon(10**5, 5, TDFalconConfig(initial_capacity=10**5)), r"GiB bound .*MAX_BUFFER_BYTES"),
    ],
)
def test_constructor_arguments_are_checked(build: Callable[[], Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        build()


def test_numpy_integers_are_integers() -> None:
    net = TDFalcon(np.int64(4), np.int32(3), seed=np.uint64(7))
    assert (net.state_dim, net.n_actions) == (4, 3) and type(net.state_dim) is int
    ref = TDFalcon(4, 3, seed=7)
    assert torch.equal(net.generator.get_state(), ref.generator.get_state())


# ------------------------------------------------------------------ refused calls change nothing
def _agent(backend: str, **cfg: Any) -> TDFalcon:
    return TDFalcon(D, A, TDFalconConfig(backend=backend, **cfg), seed=3)


def _warm(agent: TDFalcon, steps: int = 12) -> None:
    """A fixed stream of decisions and updates (a few nodes; ties drawn at random)."""
    g = torch.Generator().manual_seed(11)
    s = torch.rand(1, D, generator=g)
    a, q = agent.act(s, 0.3)
    for _ in range(steps):
        s2 = torch.rand(1, D, generator=g)
        agent.update(s, a, torch.rand(1, generator=g), s2, torch.tensor([False]), q_values=q)
        s = s2
        a, q = agent.act(s, 0.3)


def _state(agent: TDFalcon) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in agent.state_dict().items() if isinstance(v, torch.Tensor)}


def _same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _decisions(agent: TDFalcon) -> list[Any]:
    """The next decisions (acts with exploration, an update, an update_and_act): equal for twins."""
    g = torch.Generator().manual_seed(5)
    out = []
    s = torch.rand(1, D, generator=g)
    for _ in range(4):
        a, q = agent.act(s, 0.5)
        s2 = torch.rand(1, D, generator=g)
        upd, a2, q2 = agent.update_and_act(s, a, torch.rand(1, generator=g), s2, torch.tensor([False]), q_values=q, epsilon=0.5)
        out.append((a.tolist(), q.tolist(), upd.target.tolist(), a2.tolist(), q2.tolist()))
        s = s2
    return out


S = torch.full((1, D), 0.5)
R, T, F = torch.tensor([0.5]), torch.tensor([False]), torch.tensor([True])
ACT = torch.tensor([1])
NAN_S = torch.tensor([[0.5, math.nan, 0.5, 0.5]])
BAD_CALLS: dict[str, Callable[[TDFalcon], Any]] = {
    # act: shapes, states, epsilon, masks
    "act/shape": lambda f: f.act(torch.full((1, D + 1), 0.5), 0.1),
    "act/nan-state": lambda f: f.act(NAN_S, 0.1),
    "act/state>1": lambda f: f.act(torch.full((1, D), 1.5), 0.1),
    "act/int-state": lambda f: f.act(torch.ones(1, D, dtype=torch.long), 0.1),
    "act/eps>1": lambda f: f.act(S, 1.5),
    "act/eps-nan": lambda f: f.act(S, math.nan),
    "act/eps-bool": lambda f: f.act(S, True),
    "act/eps-tensor": lambda f: f.act(S, torch.tensor([0.2, 2.0])),
    "act/mask-float": lambda f: f.act(S, 0.1, torch.tensor([[0.0, 2.0, 1.0]])),
    "act/mask-nan": lambda f: f.act(S, 0.1, torch.tensor([[0.0, math.nan, 1.0]])),
    "act/mask-empty": lambda f: f.act(S, 0.1, torch.tensor([[False, False, False]])),
    "act/mask-shape": lambda f: f.act(S, 0.1, torch.tensor([[True, True]])),
    "act/mask-list": lambda f: f.act(S, 0.1, [[True, True, True]]),
    # q_values
    "q/nan-state": lambda f: f.q_values(NAN_S),
    "q/shape": lambda f: f.q_values(torch.full((2, D), 0.5)),
    # update
    "update/action-range": lambda f: f.update(S, torch.tensor([A]), R, S, T),
    "update/action-neg": lambda f: f.update(S, torch.tensor([-1]), R, S, T),
    "update/action-float": lambda f: f.update(S, torch.tensor([1.0]), R, S, T),
    "update/reward-nan": lambda f: f.update(S, ACT, torch.tensor([math.nan]), S, T),
    "update/reward-range": lambda f: f.update(S, ACT, torch.tensor([2.0]), S, T),
    "update/next-nan": lambda f: f.update(S, ACT, R, NAN_S, T),
    "update/state-nan": lambda f: f.update(NAN_S, ACT, R, S, T),
    "update/terminated-half": lambda f: f.update(S, ACT, R, S, torch.tensor([0.5])),
    "update/mask-float": lambda f: f.update(S, ACT, R, S, T, next_action_mask=torch.tensor([[0.5, 1.0, 1.0]])),
    "update/mask-empty": lambda f: f.update(S, ACT, R, S, T, next_action_mask=torch.zeros(1, A, dtype=torch.bool)),
    "update/active-2": lambda f: f.update(S, ACT, R, S, T, active=torch.tensor([2])),
    "update/q-nan": lambda f: f.update(S, ACT, R, S, T, q_values=torch.tensor([[0.1, math.nan, 0.2]])),
    # update_and_act: either half refused, nothing learned
    "uaa/act-mask-float": lambda f: f.update_and_act(S, ACT, R, S, T, act_mask=torch.tensor([[0.0, 2.0, 1.0]]), act_state=S.clone()),
    "uaa/act-state-nan": lambda f: f.update_and_act(S, ACT, R, S, T, act_state=NAN_S),
    "uaa/eps": lambda f: f.update_and_act(S, ACT, R, S, T, epsilon=1.5),
    "uaa/reward-nan": lambda f: f.update_and_act(S, ACT, torch.tensor([math.nan]), S, T, epsilon=0.2),
    "uaa/terminal-empty-mask": lambda f: f.update_and_act(S, ACT, R, S, F, next_action_mask=torch.zeros(1, A, dtype=torch.bool)),
    # update_sequence: a bad step after good ones
    "seq/action": lambda f: f.update_sequence(
        torch.rand(1, 3, D), torch.tensor([[0, 1, 7]]), torch.full((1, 3), 0.5), torch.rand(1, 3, D), torch.zeros(1, 3, dtype=torch.bool)
    ),
}


@pytest.mark.parametrize("backend", BACKENDS)
def test_refused_calls_leave_generator_and_network_unchanged(backend: str) -> None:
    """Each bad call raises and changes nothing: the generator state, the network (state dict),
    and so every later decision, equal a twin's that never saw the call."""
    agent = _agent(backend)
    _warm(agent)
    moved = []
    for name, call in BAD_CALLS.items():
        gen, net = agent.generator.get_state(), _state(agent)
        with pytest.raises(REFUSED):
            call(agent)
        if not (torch.equal(agent.generator.get_state(), gen) and _same(_state(agent), net)):
            moved.append(name)
    assert not moved, f"refused calls that changed the generator or the network: {moved}"
    twin = _agent(backend)
    _warm(twin)
    assert _decisions(agent) == _decisions(twin)


def _capacity_agent(backend: str) -> TDFalcon:
    # Vigilance 1 on the state: every new state commits a node; max_nodes=3 fills after 3.
    return _agent(backend, rho=(1.0, 0.2, 0.5), max_nodes=3)


def _distinct(k: int) -> torch.Tensor:
    return torch.linspace(0.1, 0.9, k).reshape(1, k, 1).expand(1, k, D).contiguous()


@pytest.mark.parametrize("backend", BACKENDS)
def test_capacity_error_in_update_changes_nothing(backend: str) -> None:
    agent = _capacity_agent(backend)
    xs = _distinct(4)
    for i in range(3):
        agent.update(xs[:, i], ACT, R, xs[:, i], T)
    assert int(agent.num_nodes[0]) == 3
    gen, net = agent.generator.get_state(), _state(agent)
    with pytest.raises(CapacityError):
        agent.update(xs[:, 3], ACT, R, xs[:, 3], T)
    with pytest.raises(CapacityError):
        agent.update_and_act(xs[:, 3], ACT, R, xs[:, 3], T, epsilon=0.5)
    assert torch.equal(agent.generator.get_state(), gen) and _same(_state(agent), net)


@pytest.mark.parametrize("backend", BACKENDS)
def test_update_sequence_is_atomic_on_capacity_error(backend: str) -> None:
    agent = _capacity_agent(backend)
    xs = _distinct(4)
    agent.update(xs[:, 0], ACT, R, xs[:, 0], T)  # one node; the sequence adds 1, 2, then hits max_nodes
    cap, gen, net = agent.art.capacity, agent.generator.get_state(), _state(agent)
    with pytest.raises(CapacityError):
        agent.update_sequence(xs, ACT.expand(1, 4).contiguous(), torch.full((1, 4), 0.5), xs, torch.zeros(1, 4, dtype=torch.bool))
    assert int(agent.num_nodes[0]) == 1  # before the fix: 3 (steps 1-2 kept)
    assert torch.equal(agent.generator.get_state(), gen) and _same(_state(agent), net) and agent.art.capacity == cap
    twin = _capacity_agent(backend)
    twin.update(xs[:, 0], ACT, R, xs[:, 0], T)
    assert [agent.act(xs[:, i], 0.5)[0].tolist() for i in range(4)] == [twin.act(xs[:, i], 0.5)[0].tolist() for i in range(4)]


CYCLE_BAD: dict[str, Callable[[Any], Any]] = {
    "begin/nan-obs": lambda c: (c.obs.copy_(NAN_S), c.begin()),
    "begin/empty-mask": lambda c: (c.mask.fill_(False), c.begin()),
    "step/nan-obs": lambda c: (c.obs.copy_(NAN_S), c.step()),
    "step/reward-range": lambda c: (c.reward.fill_(2.0), c.step()),
    "step/action-range": lambda c: (c.action.fill_(A), c.step()),
    "step/empty-mask": lambda c: (c.mask.fill_(False), c.step()),
    "step/terminal-empty-mask": lambda c: (c.mask.fill_(False), c.terminated.fill_(True), c.step()),
    "learn/reward-nan": lambda c: (c.reward.fill_(math.nan), c.learn()),
}


def _cycle_run(agent: TDFalcon, cycle: Any, g: torch.Generator, steps: int) -> list[Any]:
    out = []
    for _ in range(steps):
        cycle.obs[:] = torch.rand(1, D, generator=g)
        cycle.reward[:] = float(torch.rand((), generator=g))
        cycle.mask[:] = True
        cycle.terminated[:] = False
        out.append((cycle.step().tolist(), cycle.q_values.tolist()))
    return out


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", list(CYCLE_BAD))
def test_refused_cycle_calls_leave_generator_and_network_unchanged(backend: str, name: str) -> None:
    _check_refused_cycle_call(backend, name)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", ["step/reward-range", "step/nan-obs", "learn/reward-nan"])
def test_refused_sarsa_cycle_calls_put_the_acts_draws_back(backend: str, name: str) -> None:
    """SARSA's cycle acts first, then learns: a refused update puts the act's draws back too."""
    _check_refused_cycle_call(backend, name, td_rule="bounded_sarsa")


def _check_refused_cycle_call(backend: str, name: str, **cfg: Any) -> None:
    agent, twin = _agent(backend, **cfg), _agent(backend, **cfg)
    cycles, gens = [], []
    for f in (agent, twin):
        c = f.cycle(epsilon=0.4, action_mask=True)
        g = torch.Generator().manual_seed(2)
        c.obs[:] = torch.rand(1, D, generator=g)
        c.begin()
        _cycle_run(f, c, g, 10)
        cycles.append(c)
        gens.append(g)
    cycle = cycles[0]
    # the buffers as the refused call will find them, on both (the twin never makes the call)
    saved = [(b.clone()) for b in (cycle.obs, cycle.reward, cycle.action, cycle.mask, cycle.terminated, cycle.q_values)]
    gen, net = agent.generator.get_state(), _state(agent)
    twin.generator.get_state()  # (the same lease hand-back as the agent's read above)
    with pytest.raises(REFUSED):
        CYCLE_BAD[name](cycle)
    assert torch.equal(agent.generator.get_state(), gen), "the refused call moved the generator"
    assert _same(_state(agent), net), "the refused call changed the network"
    for b, v in zip((cycle.obs, cycle.reward, cycle.action, cycle.mask, cycle.terminated, cycle.q_values), saved, strict=True):
        b.copy_(v)
    if name.startswith("learn") or name.startswith("begin"):
        for c in cycles:  # (both start the next episode the same way)
            c.obs[:] = 0.25
            c.begin()
    assert _cycle_run(agent, cycles[0], gens[0], 6) == _cycle_run(twin, cycles[1], gens[1], 6)
