"""The fused numba backend (torchrl_falcon/kernels.py) against the torch path.

With ``tie_break="index"`` the backends must take the same decisions: same actions, Q
values, winners, resets, node counts and templates over long streams, for every option
the kernels implement. Random tie-breaking draws from another stream (documented), so
there the tests check that ties really are broken both ways and that resume is exact.
"""

from __future__ import annotations

import copy
import dataclasses
import faulthandler
import sys
import warnings

import numpy as np
import pytest
import torch

from torchrl_falcon import TDFalcon, TDFalconConfig
from torchrl_falcon import kernels as K
from torchrl_falcon.backend import Transition
from torchrl_falcon.config import ConfigError, from_dict
from torchrl_falcon.fusion_art import CapacityError
from torchrl_falcon.td_falcon import TDUpdate
from torchrl_falcon.train_config import TrainConfig

pytestmark = pytest.mark.skipif(not K.NUMBA_AVAILABLE, reason="numba not installed")

D, A = 14, 5


def minefield_states(n: int, gen: torch.Generator) -> torch.Tensor:
    """Minefield-like observations: discrete sonars, one-hot bearing, discrete range (many exact ties)."""
    sonar = torch.tensor([0.0, 0.2, 0.25, 1 / 3, 0.5, 1.0])[torch.randint(0, 6, (n, 5), generator=gen)]
    bearing = torch.eye(8)[torch.randint(0, 8, (n,), generator=gen)]
    rng = torch.randint(0, 8, (n, 1), generator=gen).float() / 7
    return torch.cat([sonar, bearing, rng], -1)


def random_states(n: int, gen: torch.Generator) -> torch.Tensor:
    return torch.rand(n, D, generator=gen)


def pair(n_networks: int = 1, dtype: torch.dtype = torch.float32, mask=None, **cfg) -> tuple[TDFalcon, TDFalcon]:
    cfg.setdefault("tie_break", "index")
    nets = tuple(
        TDFalcon(D, A, TDFalconConfig(backend=b, **cfg), n_networks=n_networks, seed=3, dtype=dtype, state_complement_mask=mask)
        for b in ("numba", "torch")
    )
    assert nets[0].fast_backend() is not None and nets[1].fast_backend() is None
    return nets


def assert_same_update(u: TDUpdate, v: TDUpdate) -> None:
    for f in ("q", "target", "td_error"):
        torch.testing.assert_close(getattr(u, f), getattr(v, f), rtol=1e-6, atol=1e-6)
    assert torch.equal(u.clipped, v.clipped)
    for f in ("winner", "created", "learned", "resets"):
        assert torch.equal(getattr(u.learn, f), getattr(v.learn, f)), (f, u.learn, v.learn)


def assert_same_nodes(a: TDFalcon, b: TDFalcon) -> None:
    assert torch.equal(a.num_nodes, b.num_nodes)
    j = int(a.num_nodes.max())
    torch.testing.assert_close(a.art.weight[:, :j], b.art.weight[:, :j], rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(a.art.weight_norm[:, :j], b.art.weight_norm[:, :j], rtol=1e-6, atol=1e-6)


def run_pair(a: TDFalcon, b: TDFalcon, steps: int, kind: str = "minefield", eps: float = 0.2, seed: int = 0,
             active_p: float = 1.0, pool: int = 40) -> None:
    """Drive both nets with identical inputs; every output must agree."""
    gen = torch.Generator().manual_seed(seed)
    n = a.n_networks
    make = minefield_states if kind == "minefield" else random_states
    states = make(pool, gen).to(a.art.weight.dtype)
    idx = torch.randint(0, pool, (n,), generator=gen)
    sarsa = a.config.td_rule.endswith("sarsa")
    for t in range(steps):
        s = states[idx]
        mask = torch.rand(n, A, generator=gen) < 0.7
        mask[torch.arange(n), torch.randint(0, A, (n,), generator=gen)] = True
        act_a, q_a = a.act(s.unsqueeze(1), eps, mask.unsqueeze(1))
        act_b, q_b = b.act(s.unsqueeze(1), eps, mask.unsqueeze(1))
        assert torch.equal(act_a, act_b), t
        torch.testing.assert_close(q_a, q_b, rtol=1e-6, atol=1e-6)
        idx = torch.randint(0, pool, (n,), generator=gen)
        s2 = states[idx]
        reward = torch.tensor([0.0, 0.5, 1.0])[torch.randint(0, 3, (n,), generator=gen)].to(s.dtype)
        term = torch.rand(n, generator=gen) < 0.1
        nmask = torch.rand(n, A, generator=gen) < 0.6
        nmask[torch.arange(n), torch.randint(0, A, (n,), generator=gen)] = True
        nact = torch.randint(0, A, (n,), generator=gen)
        active = None if active_p >= 1 else torch.rand(n, generator=gen) < active_p
        qv = (q_a.reshape(n, A), q_b.reshape(n, A)) if t % 2 == 0 else (None, None)
        kw = {"next_action": nact} if sarsa else {"next_action_mask": nmask}
        u = a.update(s, act_a.reshape(n), reward, s2, term, active=active, q_values=qv[0], **kw)
        v = b.update(s, act_b.reshape(n), reward, s2, term, active=active, q_values=qv[1], **kw)
        assert_same_update(u, v)
        assert torch.equal(a.num_nodes, b.num_nodes), t
    assert_same_nodes(a, b)


# ---------------------------------------------------------------------------- summation order
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_plan_reproduces_torch_sums_bitwise(dtype: torch.dtype) -> None:
    lanes = K.calibrate_lanes(dtype)
    assert lanes is not None
    rng = np.random.default_rng(0)
    for n in range(1, 70):
        ops = np.asarray(K.macro_plan(K.torch_sum_plan(n, lanes)), dtype=np.int64).reshape(-1, 7)
        x = torch.from_numpy(rng.random(n) ** 3 * np.exp(rng.normal(0, 2, n))).clamp(0, 1).to(dtype)
        w = torch.from_numpy(rng.random((700, n)) ** 3).to(dtype)
        ref = torch.minimum(x[None, None], w[None]).sum(-1)[0].numpy()
        out = np.zeros(700, dtype=ref.dtype)
        K._plan_nodes(ops, 0, len(ops), x.numpy(), 0, np.ascontiguousarray(w.numpy().T), 0, 700, out, np.zeros((5, 512), ref.dtype))
        assert np.array_equal(out, ref), n
        regs = np.zeros(5, ref.dtype)
        rows = [K._plan_row(ops, 0, len(ops), x.numpy(), 0, w.numpy()[j], 0, regs) for j in range(20)]
        assert np.array_equal(np.array(rows, dtype=ref.dtype), ref[:20]), n
        assert K._plan_row(ops, 0, len(ops), x.numpy(), 0, x.numpy(), 0, regs) == x.sum().item()


# ---------------------------------------------------------------------------- backend equivalence
CONFIGS = {
    "paper": {},
    "q_learning": {"td_rule": "q_learning"},
    "sarsa": {"td_rule": "sarsa"},
    "bounded_sarsa": {"td_rule": "bounded_sarsa"},
    "midpoint_overwrite_beta": {"q_readout": "midpoint", "reward_learning": "overwrite", "beta": (0.5, 1.0, 0.3)},
    "predict_action": {"predict_vigilance": "action", "rho": (0.7, 0.5, 0.3)},
    "predict_state_action_groups": {"predict_vigilance": "state_action", "state_groups": [5, 8, 1], "state_rho": [0.8, 0.3, 0.5]},
    "match_tracking": {"match_tracking": True, "rho": (0.6, 0.2, 0.5)},
    "freeze": {"max_nodes": 12, "capacity_policy": "freeze", "initial_capacity": 4, "rho": (0.8, 0.2, 0.5)},
    # gamma_a = 0: the action channel takes no part in the choice (issue 27, bug B)
    "no_action_choice": {"gamma": (0.5, 0.0, 0.5)},
    "state_choice_only_no_complement": {"gamma": (1.0, 0.0, 0.0), "state_complement": False},
    "growth_gamma_reward": {"initial_capacity": 1, "gamma": (0.4, 0.4, 0.2), "alpha": (0.1, 0.01, 0.5)},
    # q_range (raw units outside, normalized in the reward field); rewards 0/.5/1 lie inside
    "q_range_q_learning": {"q_range": (-1.0, 2.0), "td_rule": "q_learning", "initial_q": 0.5, "td_alpha": 0.7},
    "q_range_bounded_failure": {"q_range": (-0.5, 1.0), "failure_target": "reward", "reward_learning": "overwrite"},
    # reward_learning="mean" (per-node counts), with and without the step's floor
    "mean": {"reward_learning": "mean", "rho": (0.6, 0.2, 0.0), "td_rule": "q_learning"},
    "mean_floor_groups": {"reward_learning": "mean", "reward_lr": 0.1, "state_groups": [5, 8, 1], "rho": (0.6, 0.2, 0.3)},
    # slow learning on every channel: eq. (5) as w + beta (x ^ w - w)
    "slow_beta": {"beta": (0.3, 0.5, 0.7), "rho": (0.7, 0.2, 0.5)},
    # issue 15 rules: exact-state overwrite in the learning search, successes learned as r
    "state_overwrite_success": {"state_overwrite": True, "rho": (0.7, 0.5, 0.8), "reward_learning": "overwrite",
                                "success_target": "reward", "success_threshold": 0.5, "td_rule": "q_learning"},
    "state_overwrite_mean_groups": {"state_overwrite": True, "reward_learning": "mean", "state_groups": [5, 8, 1],
                                    "state_rho": [0.5, 0.9, 0.5], "rho": (0.6, 0.3, 0.7)},
    # with match tracking (the Java navigator's falcon section, configs/java_navigator.yaml)
    "state_overwrite_match_tracking": {"state_overwrite": True, "match_tracking": True, "alpha": (0.1, 0.1, 0.1),
                                       "rho": (0.2, 0.2, 0.5), "td_rule": "q_learning", "initial_q": 0.5,
                                       "failure_target": "reward", "success_target": "reward"},
    # the shipped tuned setting (docs/results.md): terminal failures learned as the reward itself
    "tuned_failure_target": {"alpha": (1.0, 1.0, 1.0), "rho": (0.9, 0.2, 0.8), "reward_learning": "overwrite",
                             "predict_vigilance": "action", "failure_target": "reward"},
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_backends_agree_minefield(name: str) -> None:
    a, b = pair(**CONFIGS[name])
    run_pair(a, b, 150, "minefield")


@pytest.mark.parametrize("name", ["paper", "match_tracking", "predict_state_action_groups", "sarsa"])
def test_backends_agree_random_data(name: str) -> None:
    a, b = pair(**CONFIGS[name])
    run_pair(a, b, 120, "random", eps=0.0)


@pytest.mark.parametrize("name", ["paper", "match_tracking", "freeze", "q_learning", "tuned_failure_target", "state_overwrite_match_tracking"])
def test_backends_agree_several_networks(name: str) -> None:
    # unequal counts per network (inactive networks learn nothing), growth, freeze
    a, b = pair(n_networks=3, **CONFIGS[name])
    run_pair(a, b, 100, "minefield", active_p=0.7)


@pytest.mark.slow  # ~40 s idle: long random-play streams (the float32 stream tests above stay in the fast set)
def test_backends_agree_epsilon_one_float64_and_partial_complement() -> None:
    a, b = pair(dtype=torch.float64, mask=[True] * 5 + [False] * 8 + [True], rho=(0.7, 0.2, 0.5))
    run_pair(a, b, 150, "minefield", eps=1.0)
    run_pair(a, b, 100, "random", eps=0.5, seed=1)


def test_batched_q_values_agree() -> None:
    a, b = pair(n_networks=2, rho=(0.8, 0.2, 0.5))
    run_pair(a, b, 120, "minefield")
    gen = torch.Generator().manual_seed(5)
    x = minefield_states(2 * 300, gen).reshape(2, 300, D)
    torch.testing.assert_close(a.q_values(x), b.q_values(x), rtol=0, atol=0)
    x = x.reshape(2, 30, 10, D)
    assert a.q_values(x).shape == (2, 30, 10, A)
    torch.testing.assert_close(a.q_values(x), b.q_values(x), rtol=0, atol=0)


# ---------------------------------------------------------------------------- caches: mixing backends
def test_interleaving_kernel_and_torch_calls_stays_consistent() -> None:
    a, b = pair(rho=(0.7, 0.2, 0.5))
    run_pair(a, b, 60, "minefield")
    gen = torch.Generator().manual_seed(9)
    # torch-path learning on the kernel's module (FusionART.learn, then TDFalcon's torch update)
    s = minefield_states(3, gen)
    for net in (a, b):
        net.art.learn([s[:1], torch.eye(A)[[2]], torch.tensor([[0.7, 0.3]])])
        net.update_torch(Transition(s[:1], torch.tensor([1]), torch.tensor([1.0]), s[1:2], torch.tensor([False])))
    assert_same_nodes(a, b)
    run_pair(a, b, 40, "minefield", seed=1)
    # rule insertion grows the buffer (the kernel's views and tables must follow)
    rows = [minefield_states(100, gen).unsqueeze(0), torch.eye(A)[torch.randint(0, A, (100,), generator=gen)].unsqueeze(0),
            torch.tensor([[0.4, 0.6]]).expand(1, 100, 2)]
    for net in (a, b):
        net.art.insert_nodes(rows)
    run_pair(a, b, 40, "minefield", seed=2)
    # an in-place edit without the token: caught by the version counters
    for net in (a, b):
        net.art.weight[0, 0, :5] = 0.1
        net.art.weight_norm[0, 0, 0] = net.art.weight[0, 0, : net.art.widths[0]].sum()
    run_pair(a, b, 30, "minefield", seed=3)
    # a checkpoint of the torch-backend net loaded into the kernel net (and a fresh one)
    c = TDFalcon(D, A, TDFalconConfig(backend="numba", tie_break="index", rho=(0.7, 0.2, 0.5)), seed=11)
    c.act(s[:1].unsqueeze(1))  # builds its kernel state before the load
    for net in (a, c):
        net.load_state_dict(b.state_dict())
    assert_same_nodes(a, b)
    d = copy.deepcopy(b)
    run_pair(c, d, 40, "minefield", seed=4)
    run_pair(a, b, 40, "minefield", seed=4)
    # the torch path after the kernel learned sees the kernel's nodes
    x = minefield_states(50, gen).unsqueeze(0)
    torch.testing.assert_close(a.q_values_torch(x), b.q_values(x), rtol=0, atol=0)
    torch.testing.assert_close(a.q_values_torch(x[:, :1]), b.q_values_torch(x[:, :1]), rtol=0, atol=0)


def test_update_inside_keyed_torch_call() -> None:
    # update_sequence (keyed) calls update, which runs the kernel: the outer key must follow
    a, b = pair()
    gen = torch.Generator().manual_seed(2)
    s, s2 = minefield_states(8, gen).reshape(1, 8, D), minefield_states(8, gen).reshape(1, 8, D)
    act = torch.randint(0, A, (1, 8), generator=gen)
    r, t = torch.rand(1, 8, generator=gen), torch.zeros(1, 8, dtype=torch.bool)
    u, v = a.update_sequence(s, act, r, s2, t), b.update_sequence(s, act, r, s2, t)
    assert_same_update(u, v)
    assert_same_nodes(a, b)


# ---------------------------------------------------------------------------- random ties, resume
def test_random_ties_are_broken_both_ways() -> None:
    net = TDFalcon(D, A, TDFalconConfig(backend="numba"), seed=0)
    s = torch.full((1, 1, D), 0.5)
    # two identical templates for action 0 with Q 0.2 and 0.8: tied choice values
    net.art.insert_nodes([s.expand(1, 2, D), torch.eye(A)[[0, 0]].unsqueeze(0), torch.tensor([[[0.2, 0.8], [0.8, 0.2]]])])
    seen = {round(float(net.q_values(s)[0, 0, 0]), 4) for _ in range(60)}
    assert seen == {0.2, 0.8}
    batch = net.q_values(s.expand(1, 400, D))[0, :, 0]
    assert 100 < int((batch < 0.5).sum()) < 300
    # learning: either tied node resonates
    winners = set()
    for k in range(40):
        c = copy.deepcopy(net)
        c.art.generator.manual_seed(k)
        u = c.update(s[0], torch.tensor([0]), torch.tensor([0.5]), s[0], torch.tensor([True]))
        winners.add(int(u.learn.winner[0]))
    assert winners == {0, 1}


def test_resume_from_state_dict_is_exact_with_random_ties() -> None:
    cfg = TDFalconConfig(backend="numba")
    a = TDFalcon(D, A, cfg, seed=1)
    b = TDFalcon(D, A, cfg, seed=99)
    gen = torch.Generator().manual_seed(0)
    states = minefield_states(30, gen)

    def step(net: TDFalcon, i: int) -> tuple:
        s, s2 = states[i % 30].reshape(1, D), states[(7 * i + 3) % 30].reshape(1, D)
        act, q = net.act(s.unsqueeze(1), 0.3)
        u = net.update(s, act.reshape(1), torch.tensor([float(i % 3) / 2]), s2, torch.tensor([i % 11 == 0]), q_values=q.reshape(1, A))
        return int(act), int(u.learn.winner[0]), int(net.num_nodes[0])

    for i in range(80):
        step(a, i)
    b.load_state_dict(a.state_dict())
    assert [step(a, i) for i in range(80, 200)] == [step(b, i) for i in range(80, 200)]


# ---------------------------------------------------------------------------- errors, fallbacks, config
def test_bad_input_raises_the_torch_paths_errors() -> None:
    a, b = pair()
    good = torch.full((1, D), 0.5)
    bad = good.clone()
    bad[0, 3] = float("nan")
    for net in (a, b):
        with pytest.raises(ValueError, match="non-finite"):
            net.act(bad.unsqueeze(1))
        with pytest.raises(ValueError, match="non-finite"):
            net.update(good, torch.tensor([0]), torch.tensor([0.5]), bad, torch.tensor([False]))
        with pytest.raises(ValueError, match="reward"):
            net.update(good, torch.tensor([0]), torch.tensor([1.5]), good, torch.tensor([False]))
        with pytest.raises(ValueError, match="out of range"):
            net.update(good, torch.tensor([7]), torch.tensor([0.5]), good, torch.tensor([False]))
        with pytest.raises(ValueError, match="every action infeasible"):
            net.act(good.unsqueeze(1), 0.1, torch.zeros(1, 1, A, dtype=torch.bool))
        with pytest.raises(ValueError, match="epsilon"):
            net.act(good.unsqueeze(1), 1.5)
    assert_same_nodes(a, b)


def test_capacity_error_from_the_kernel() -> None:
    a, b = pair(max_nodes=2, rho=(0.99, 0.2, 0.5))
    gen = torch.Generator().manual_seed(0)
    states = random_states(5, gen)
    msgs = []
    for net in (a, b):
        with pytest.raises(CapacityError) as info:
            for i in range(4):
                net.update(states[i : i + 1], torch.tensor([0]), torch.tensor([0.5]), states[i + 1 : i + 2], torch.tensor([False]))
        msgs.append(str(info.value))
        assert int(net.num_nodes[0]) == 2
    assert msgs[0] == msgs[1]
    assert_same_nodes(a, b)


def test_numba_missing_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(K, "NUMBA_AVAILABLE", False)
    monkeypatch.setattr(K, "NUMBA_IMPORT_ERROR", "No module named 'numba'")
    with pytest.raises(ImportError, match=r"backend='numba' needs the numba package.*pip install numba"):
        TDFalcon(D, A, TDFalconConfig(backend="numba"))
    net = TDFalcon(D, A, TDFalconConfig(backend="auto"))
    assert net.fast_backend() is None  # auto: the torch path
    net.act(torch.rand(1, 1, D))


def test_fallbacks_to_the_torch_path(monkeypatch: pytest.MonkeyPatch) -> None:
    # action_complement: the kernels read |e_a ^ w| as w_a, exact only for a plain one-hot;
    # the fallback is said once (a RuntimeWarning naming the configuration), never silently
    from torchrl_falcon import td_falcon

    monkeypatch.setattr(td_falcon, "_FALLBACK_WARNED", set())
    with pytest.warns(RuntimeWarning, match=r"do not implement this configuration \(action_complement=True\)"):
        net = TDFalcon(D, A, TDFalconConfig(backend="numba", action_complement=True))
        assert net.fast_backend() is None and "action_complement" in net.fast_backend_reason
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once: a second module of that configuration is quiet
        assert TDFalcon(D, A, TDFalconConfig(backend="auto", action_complement=True)).fast_backend() is None
    net.update(torch.rand(1, D), torch.tensor([1]), torch.tensor([0.5]), torch.rand(1, D), torch.tensor([False]))
    assert TDFalcon(D, A, TDFalconConfig(backend="torch")).fast_backend() is None
    # direct_access acts on the torch path (its update runs the kernel): same decisions
    a, b = pair(action_selection="direct_access")
    run_pair(a, b, 60, "minefield")
    # a tensor epsilon (per network) and batched act go to the torch path, same draws
    a, b = pair(n_networks=2)
    run_pair(a, b, 30, "minefield")
    x = torch.rand(2, 4, D, generator=torch.Generator().manual_seed(0))
    eps = torch.tensor([[0.0], [1.0]])
    for (act_a, q_a), (act_b, q_b) in [(a.act(x, eps), b.act(x, eps)), (a.act(x[:, :1], eps[:, :1]), b.act(x[:, :1], eps[:, :1]))]:
        assert torch.equal(act_a, act_b)
        torch.testing.assert_close(q_a, q_b, rtol=0, atol=0)


def test_lazy_update_behaves_like_tdupdate() -> None:
    a, b = pair()
    s = torch.full((1, D), 0.3)
    u = a.update(s, torch.tensor([2]), torch.tensor([0.5]), s, torch.tensor([False]))
    v = b.update(s, torch.tensor([2]), torch.tensor([0.5]), s, torch.tensor([False]))
    assert isinstance(u, TDUpdate)
    assert set(dataclasses.asdict(u)) == set(dataclasses.asdict(v))
    assert_same_update(u, v)
    assert u.learn.created.dtype == torch.bool and u.learn.winner.dtype == torch.long and u.q.shape == (1,)
    assert "TDUpdate" in repr(u)


def test_update_totals_from_the_raw_arrays_equal_the_tensors_sums() -> None:
    # TDUpdate.totals (the trainer's per-step sums): the lazy numba result answers from its raw
    # arrays without building tensors; the numbers must be those of the torch path's tensors.
    a, b = pair()  # a: numba, b: torch
    s, s2 = torch.full((1, D), 0.3), torch.full((1, D), 0.7)
    for action, reward, done in [(2, 0.5, False), (2, 1.0, True), (1, 0.0, True), (2, 0.5, False)]:
        args = (torch.tensor([action]), torch.tensor([reward]), s2, torch.tensor([done]))
        u, v = a.update(s, args[0], args[1], *args[2:]), b.update(s, *args)
        got = u.totals()  # before any field access: from the raw arrays
        assert "_raw" in u.__dict__
        want = (abs(float(v.td_error)), int(v.learn.learned), int(v.learn.created), int(v.clipped))
        assert got == want and type(got[0]) is float and all(type(x) is int for x in got[1:])
        assert u.totals() == got and u.q is not None and u.totals() == got  # materialised: the same numbers
    first = b.update(s, torch.tensor([0]), torch.tensor([0.2]), s2, torch.tensor([False]))
    assert first.totals()[2] == 1  # action 0 is new: the action field (rho 0.2) rejects every action-2 node
    # several networks: the float64 sum over the networks that learned
    c = TDFalcon(D, A, TDFalconConfig(backend="torch"), n_networks=3, seed=0)
    out = c.update(torch.rand(3, D), torch.tensor([0, 1, 2]), torch.tensor([0.2, 0.4, 0.6]), torch.rand(3, D),
                   torch.tensor([True, True, True]), active=torch.tensor([True, False, True]))
    abs_sum, count, created, clipped = out.totals()
    assert count == 2 and created == 2 and clipped == 0
    assert abs_sum == float(out.td_error[0].double().abs() + out.td_error[2].double().abs())


def test_backend_config_key() -> None:
    assert from_dict(TrainConfig, {"falcon": {"backend": "torch"}}).falcon.backend == "torch"
    with pytest.raises(ConfigError) as info:
        from_dict(TrainConfig, {"falcon": {"backend": "numbaa"}})
    (msg,) = info.value.errors
    assert msg.startswith("falcon.backend: invalid value 'numbaa'; allowed values: 'auto', 'torch', 'numba' (did you mean 'numba'?)")
    with pytest.raises(ValueError, match="backend must be"):
        TDFalconConfig(backend="jax")  # type: ignore[arg-type]


def test_backends_agree_shared_network_sequences() -> None:
    # A shared network: [N, B] queries per call and update_sequence, whose per-step inputs are
    # strided views (action[:, s], ...): the kernels read raw memory, so a view must be made
    # contiguous first (a strided action once silently learned the wrong actions).
    a, b = pair(n_networks=2, **CONFIGS["tuned_failure_target"])
    gen = torch.Generator().manual_seed(0)
    pool = minefield_states(40, gen)
    for _ in range(60):
        s = pool[torch.randint(0, 40, (2, 4), generator=gen)]
        torch.testing.assert_close(a.q_values(s), b.q_values(s), rtol=1e-6, atol=1e-6)
        act = torch.randint(0, A, (2, 4), generator=gen)
        s2 = pool[torch.randint(0, 40, (2, 4), generator=gen)]
        r = torch.tensor([0.0, 0.5, 1.0])[torch.randint(0, 3, (2, 4), generator=gen)]
        term = torch.rand(2, 4, generator=gen) < 0.2
        mask = torch.rand(2, 4, A, generator=gen) < 0.7
        mask[..., 0] = True
        u = a.update_sequence(s, act, r, s2, term, next_action_mask=mask)
        v = b.update_sequence(s, act, r, s2, term, next_action_mask=mask)
        assert_same_update(u, v)
    assert_same_nodes(a, b)


def test_tensors_on_another_device_go_to_the_torch_path() -> None:
    # The kernels read raw host memory; a tensor on the meta device (no storage: any read of
    # its pointer would be garbage) must be turned away before a kernel runs.
    a, _ = pair()
    s = torch.rand(1, D)
    meta = torch.empty(1, A, dtype=torch.bool, device="meta")
    fused = a.fast_backend()
    assert fused.act(s.to("meta").unsqueeze(1), 0.1, None) is None
    assert fused.act(s.unsqueeze(1), 0.1, meta.unsqueeze(1)) is None
    one, r, t = torch.tensor([1]), torch.tensor([0.5]), torch.tensor([False])
    assert fused.update(Transition(s, one, r.to("meta"), s, t)) is None
    assert fused.update(Transition(s, one, r, s, t, meta)) is None
    assert fused.update(Transition(s, one, r, s, t, q_values=torch.zeros(1, A))) is not None  # all on CPU: served


def test_per_network_epsilon_runs_the_kernel_and_agrees() -> None:
    """A tensor epsilon, one value per network (batched seeds with their own schedules), stays
    on the fused path (no silent torch fallback) and takes the torch path's decisions."""
    a, b = pair(4)
    torch_calls = []
    original = a.act_torch

    def counted(*args, **kwargs):
        torch_calls.append(1)
        return original(*args, **kwargs)

    a.act_torch = counted
    eps = torch.tensor([[0.0], [0.5], [1.0], [0.25]])
    run_pair(a, b, 300, eps=eps)
    assert torch_calls == []
    # A shape that does not lay out one value per query is the torch path's to judge.
    with pytest.raises(ValueError, match="epsilon"):
        a.act(torch.rand(4, 1, D), torch.tensor([[0.5], [1.5], [0.0], [0.0]]))


def test_the_fast_checks_take_what_the_general_ones_take() -> None:
    """act/update check the usual call (the layout last accepted) in a few reads and hand
    anything else to the general checks: after the usual call has been seen, every variant
    (another epsilon, dtype, layout, mask or flags) still takes the torch path's decisions,
    and bad input through the usual layout still raises the torch path's errors."""
    a, b = pair(tie_break="index")
    gen = torch.Generator().manual_seed(5)
    states = minefield_states(12, gen)
    full = torch.ones(1, A, dtype=torch.bool)
    fast, general = a.fast_backend(), {"act": 0, "update": 0}

    def counting(call: str, checks):
        def counted(*args):
            general[call] += 1
            return checks(*args)
        return counted

    fast._act_inputs = counting("act", fast._act_inputs)
    fast._update_inputs = counting("update", fast._update_inputs)

    def both(call, *args, **kwargs):
        return getattr(a, call)(*args, **kwargs), getattr(b, call)(*args, **kwargs)

    def acts(s, eps, mask):
        (act_a, q_a), (act_b, q_b) = both("act", s, eps, mask)
        assert torch.equal(act_a, act_b) and torch.equal(q_a, q_b), (eps, mask)
        return act_a.reshape(1), q_a.reshape(1, A)

    def learns(s, act, s2, **kw):
        reward, term = kw.pop("reward", torch.tensor([0.5])), kw.pop("terminated", torch.tensor([False]))
        u, v = both("update", s, act, reward, s2, term, **kw)
        assert_same_update(u, v)

    for t in range(40):
        s, s2 = states[t % 12 : t % 12 + 1], states[(t + 5) % 12 : (t + 5) % 12 + 1]
        variant = t % 8
        eps = [0.0, 1.0, 0.3, 1, 0.0, 1.0, torch.tensor([[0.5]]), 0.2][variant]  # a float changing, an int, a tensor
        mask = full if variant % 2 else None
        if variant == 2:
            mask = torch.tensor([[1.0, 0.0, 1.0, 1.0, 0.0]])  # exact 0/1 numbers
        if variant == 3:
            cols = torch.zeros(A, 2, dtype=torch.bool)
            cols[:, 0] = torch.tensor([True, False, True, True, False])
            mask = cols[:, 0].unsqueeze(0)  # [1, A], not contiguous
        x = s.double() if variant == 4 else s  # converted to the weights' dtype
        if variant == 5:
            x = torch.stack([s, 1 - s], -1)[..., 0]  # s, not contiguous (raw memory would read s and 1 - s interleaved)
            assert not x.is_contiguous()
        act, q = acts(x, eps, mask)
        if variant in (0, 1):  # the usual update: the act's mask and Q values
            learns(s, act, s2, next_action_mask=full, q_values=q)
        elif variant == 2:
            learns(s, act, s2, next_action_mask=full, q_values=q, active=torch.tensor([t % 3 != 0]))
        elif variant == 3:
            learns(s, act, s2, reward=torch.tensor([1.0], dtype=torch.float64), terminated=torch.tensor([1]))
        elif variant == 4:
            learns(s, act.int(), s2, next_action_mask=full.float(), q_values=q.double())
        else:
            learns(s.double(), act, s2, next_action_mask=None, q_values=None)
    assert_same_nodes(a, b)
    # Only the usual calls took the fast check: acts of variants 0, 1 and 7 (a float epsilon, no
    # or a bool mask, the weights' dtype, contiguous) and updates of variants 0, 1 and 2 (the
    # act's mask and Q values, bool active flags or none), each but the very first (t = 0, which
    # the general checks accept and remember): 40 - 14 of each.
    assert general == {"act": 26, "update": 26}, general
    good, nan = states[:1], states[:1].clone()
    nan[0, 2] = float("nan")
    for net in (a, b):  # the usual layout, bad values: the kernels hand them to the torch path, which raises
        net.act(good, 0.1, full)
        with pytest.raises(ValueError, match="non-finite"):
            net.act(nan, 0.1, full)
        with pytest.raises(ValueError, match="every action infeasible"):
            net.act(good, 0.1, torch.zeros(1, A, dtype=torch.bool))
        with pytest.raises(ValueError, match="epsilon"):
            net.act(good, 1.5, full)
        _, q = net.act(good, 0.1, full)
        with pytest.raises(ValueError, match="reward"):
            net.update(good, torch.tensor([0]), torch.tensor([1.5]), good, torch.tensor([False]), next_action_mask=full, q_values=q)
        with pytest.raises(ValueError, match="non-finite"):
            net.update(good, torch.tensor([0]), torch.tensor([0.5]), nan, torch.tensor([False]), next_action_mask=full, q_values=q)
        with pytest.raises(ValueError, match="out of range"):
            net.update(good, torch.tensor([7]), torch.tensor([0.5]), good, torch.tensor([False]), next_action_mask=full, q_values=q)


def test_masks_and_q_values_laid_out_networks_last_are_refused_on_both_backends() -> None:
    """A [A, N] mask or Q tensor has N * A entries but another layout: reading it as [N, A] would
    misread it, so the kernels refuse it (the usual layout seen first, so the fast check is armed)
    and the torch path raises, as it does for the torch backend."""
    a, b = pair(n_networks=2)
    gen = torch.Generator().manual_seed(4)
    s, s2 = random_states(2, gen), random_states(2, gen)
    act, r, term = torch.tensor([0, 1]), torch.tensor([0.5, 0.2]), torch.tensor([False, False])
    full = torch.ones(2, A, dtype=torch.bool)
    for net in (a, b):
        _, q = net.act(s, 0.1, full)
        net.update(s, act, r, s2, term, next_action_mask=full, q_values=q)  # the usual call
        with pytest.raises(ValueError, match=r"next_action_mask has shape \(5, 2\)"):
            net.update(s, act, r, s2, term, next_action_mask=torch.ones(A, 2, dtype=torch.bool))
        with pytest.raises(ValueError, match=r"q_values has shape \(5, 2\)"):
            net.update(s, act, r, s2, term, next_action_mask=full, q_values=q.reshape(A, 2))
        with pytest.raises(ValueError, match=r"reward has shape \(1, 2\)"):
            net.update(s, act, r.reshape(1, 2), s2, term)
    assert_same_nodes(a, b)


@pytest.fixture
def watchdog(request: pytest.FixtureRequest):
    """Kernels on a stale address read freed memory, which can loop for ever rather than fail: end
    the run with a traceback after 300 s instead of hanging CI (pytest-timeout is not a dependency).
    The traceback goes to the terminal's stderr, which pytest keeps for its own faulthandler."""
    try:
        from _pytest.faulthandler import fault_handler_stderr_fd_key

        out = request.config.stash[fault_handler_stderr_fd_key]
    except (ImportError, KeyError):
        out = sys.stderr
    faulthandler.dump_traceback_later(300, exit=True, file=out)
    yield
    faulthandler.cancel_dump_traceback_later()


@pytest.mark.usefixtures("watchdog")
@pytest.mark.parametrize("how", ["module", "tensordict"])
def test_node_buffers_moved_to_shared_memory_are_followed(how: str) -> None:
    """share_memory_() moves a buffer's memory but keeps the tensor and its version (TorchRL's
    multi-process collectors do it through TensorDict.from_module): the kernels re-point at the
    new memory (they used to read and write the freed one) and keep agreeing with the torch path."""
    from tensordict import TensorDict

    a, b = pair()
    run_pair(a, b, 30, seed=7)
    old = a.art.weight.data_ptr()
    for net in (a, b):
        if how == "module":
            net.art.share_memory()
        else:
            TensorDict.from_module(net).data.share_memory_()
    assert a.art.weight.data_ptr() != old and a.art.weight.is_shared()
    junk = [torch.rand(4096) for _ in range(20)]  # reuse the freed memory
    run_pair(a, b, 60, seed=8)
    assert int(dict(a.art.named_buffers())["_token"]) == a.art.cache_key()[0]  # the key reads the moved token
    del junk


@pytest.mark.usefixtures("watchdog")
@pytest.mark.parametrize("name", ["weight", "weight_norm", "num_nodes", "node_count"])
@pytest.mark.parametrize("how", ["share_memory_", "set_data"])
def test_one_node_buffer_moved_alone_is_followed(name: str, how: str) -> None:
    """One node buffer's memory moved alone keeps its tensor and version (``share_memory_()``; ``t.data =
    copy``, which keeps the version counter too): the cache key holds every node buffer's address, so it
    moves, and the kernels re-point at the new memory (they would write the freed one) and keep agreeing
    with the torch path."""
    a, b = pair(reward_learning="mean", rho=(0.6, 0.2, 0.0)) if name == "node_count" else pair()
    run_pair(a, b, 30, seed=7)
    key = a.art.cache_key()
    t = getattr(a.art, name)
    old, version = t.data_ptr(), t._version
    if how == "share_memory_":
        t.share_memory_()
    else:
        t.data = t.detach().clone()
    assert t.data_ptr() != old and t._version == version and getattr(a.art, name) is t
    assert a.art.cache_key() != key
    junk = [torch.rand(4096) for _ in range(20)]  # reuse the freed memory
    run_pair(a, b, 60, seed=8)
    assert_same_nodes(a, b)
    del junk


def test_the_cache_key_follows_every_writer() -> None:
    """mark_changed after raw writes gives the key with a new token, which is the current key; a torch
    in-place write bumps a version; tokens differ between changes and are never 0."""
    a, _ = pair()
    art = a.art
    k0 = art.cache_key()
    k1 = art.mark_changed(k0)
    assert k1 != k0 and k1 == art.cache_key() and k1[1:] == k0[1:]
    assert int(dict(art.named_buffers())["_token"]) == k1[0] and k1[0] % 2 == 1
    tokens = {art.mark_changed(art.cache_key())[0] for _ in range(100)}
    assert len(tokens) == 100 and 0 not in tokens
    k2 = art.cache_key()
    art.weight.add_(0.0)  # an in-place torch op: the version moves, the token does not
    k3 = art.cache_key()
    assert k3 != k2 and k3[0] == k2[0]


def test_node_buffers_the_kernels_were_not_built_for_are_refused() -> None:
    """A dtype changed through the FusionART itself, or counts past the buffers, are clear errors
    (the kernels read and write the buffers raw: they used to overrun or corrupt them)."""
    net = TDFalcon(D, A, TDFalconConfig(backend="numba"), seed=0, dtype=torch.float64)
    s = torch.rand(1, D, dtype=torch.float64)
    net.act(s, 0.1)
    net.art.float()
    with pytest.raises(RuntimeError, match=r"convert the TDFalcon instead \(falcon.float\(\)"):
        net.act(s.float(), 0.1)
    net = TDFalcon(D, A, TDFalconConfig(backend="numba"), seed=0)
    s = torch.rand(1, D)
    net.act(s, 0.1)
    with pytest.raises(ValueError, match=r"num_nodes \[5000\] does not fit this FusionART's 64 node rows"):
        net.art.load_state_dict({"num_nodes": torch.tensor([5000])}, strict=False)
    net.art.num_nodes.fill_(5000)  # a direct write (version bumped): caught before the kernels read it
    with pytest.raises(ValueError, match=r"num_nodes \[5000\] does not fit the node buffers' 64 rows"):
        net.act(s, 0.1)
