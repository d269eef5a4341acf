"""TDFalcon.cycle (FalconCycle): the sense-act-learn cycle on buffers it owns takes exactly the
decisions of the public calls (act, update: same draws in the same order, same results), on
both backends, with pooled draws that leave the generator where one draw per call would."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from streams import STREAM_CASES, assert_same_state, assert_same_streams

from torchrl_falcon import TDFalcon, TDFalconConfig
from torchrl_falcon import kernels as K
from torchrl_falcon.cycle import FalconCycle

D, A = 6, 4
BACKENDS = ["torch", pytest.param("numba", marks=pytest.mark.skipif(not K.NUMBA_AVAILABLE, reason="numba not installed"))]


def make(backend: str, n: int = 1, dtype: torch.dtype = torch.float32, **cfg) -> TDFalcon:
    return TDFalcon(D, A, TDFalconConfig(backend=backend, **cfg), n_networks=n, seed=5, dtype=dtype)


def inputs(n: int, steps: int, dt: torch.dtype, seed: int = 0, coarse: bool = False) -> list[tuple]:
    """(obs, mask, reward, terminated, active) per step; an episode ends where any network terminates.
    ``coarse``: features in {0, 0.5, 1} and rewards in {0, 1}, so choice values and Q values tie
    (random tie-breaking then makes Q values computed twice differ: a dropped or kept Q shows)."""
    gen = torch.Generator().manual_seed(seed)
    out = []
    for t in range(steps):
        obs = torch.rand(n, D, generator=gen, dtype=dt)
        if coarse:
            obs = (obs * 2).round() / 2
        if t % 7 == 3:
            obs[:, :2] = 0.5  # repeated coordinates: ties and resonance with old nodes
        mask = torch.rand(n, A, generator=gen) > 0.3
        mask[:, t % A] = True
        reward = torch.rand(n, generator=gen, dtype=dt)
        if coarse:
            reward = reward.round()
        term = torch.rand(n, generator=gen) < 0.08
        active = torch.rand(n, generator=gen) < 0.7 if t % 5 == 0 else torch.ones(n, dtype=torch.bool)
        out.append((obs, mask, reward, term, active))
    return out


def reference(net: TDFalcon, steps: list[tuple], eps: float) -> list[tuple]:
    """The two public calls: act at the first state; per step update(...) then act at the new
    state, or at an episode end update(...) then act at the next step's state."""
    obs, mask = steps[0][0], steps[0][1]
    action, q = net.act(obs, eps, mask)
    state, out, new_episode = obs, [], False
    for obs, mask, reward, term, active in steps[1:]:
        if new_episode:
            action, q = net.act(obs, eps, mask)
            state, new_episode = obs, False
            out.append((action.clone(), q.clone()))
            continue
        upd = net.update(state, action, reward, obs, term, next_action_mask=mask, active=active, q_values=q)
        out.append((upd.q.clone(), upd.target.clone(), upd.learn.winner.clone(), upd.learn.created.clone()))
        if bool(term.any()):
            new_episode = True
            continue
        action, q = net.act(obs, eps, mask)
        state = obs
        out.append((action.clone(), q.clone()))
    return out


def run_cycle(cycle: FalconCycle, steps: list[tuple]) -> list[tuple]:
    """The same stream through the cycle: begin, step, learn at an episode end, begin again."""
    obs, mask = steps[0][0], steps[0][1]
    cycle.obs[:] = obs
    cycle.mask[:] = mask
    cycle.begin()
    out, new_episode = [], False
    for obs, mask, reward, term, active in steps[1:]:
        cycle.obs[:] = obs
        cycle.mask[:] = mask
        if new_episode:
            cycle.begin()
            new_episode = False
            out.append((cycle.action.clone(), cycle.q_values.clone()))
            continue
        cycle.reward[:] = reward
        cycle.terminated[:] = term
        cycle.active[:] = active
        if bool(term.any()):
            upd = cycle.learn()
            new_episode = True
        else:
            cycle.step()
            upd = cycle.last_update
        out.append((upd.q.clone(), upd.target.clone(), upd.learn.winner.clone(), upd.learn.created.clone()))
        if not new_episode:
            out.append((cycle.action.clone(), cycle.q_values.clone()))
    return out




@pytest.mark.parametrize("coarse", [False, True], ids=["continuous", "ties"])
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("case", list(STREAM_CASES))
def test_cycle_takes_the_public_calls_decisions(backend: str, case: str, coarse: bool) -> None:
    n, dt, cfg = STREAM_CASES[case]
    steps = inputs(n, 160, dt, coarse=coarse)
    ref, net = make(backend, n, dt, **cfg), make(backend, n, dt, **cfg)
    want = reference(ref, steps, eps=0.3)
    with net.cycle(0.3, action_mask=True, active=True, pool_decisions=3) as cycle:  # a small pool: many refills
        got = run_cycle(cycle, steps)
    assert_same_streams(want, got)
    assert_same_state(ref, net)  # the generator handed back where the one-call-at-a-time draws leave it
    assert int(net.num_nodes.sum()) > n  # it learned


@pytest.mark.parametrize("backend", BACKENDS)
def test_sarsa_cycle_acts_then_learns(backend: str) -> None:
    steps = inputs(1, 60, torch.float32, seed=3)
    ref, net = make(backend, td_rule="bounded_sarsa"), make(backend, td_rule="bounded_sarsa")
    state = steps[0][0]
    action, q = ref.act(state, 0.2)
    cycle = net.cycle(0.2)
    cycle.obs[:] = state
    cycle.begin()
    assert torch.equal(cycle.action, action)
    for obs, _mask, reward, _term, _active in steps[1:]:
        next_action, next_q = ref.act(obs, 0.2)
        ref.update(state, action, reward, obs, torch.tensor([False]), q_values=q, next_action=next_action)
        state, action, q = obs, next_action, next_q
        cycle.step(obs=obs, reward=reward, terminated=False)
        assert torch.equal(cycle.action, action) and torch.equal(cycle.q_values, q)
    assert_same_state(ref, net)


@pytest.mark.skipif(not K.NUMBA_AVAILABLE, reason="numba not installed")
def test_other_uses_of_the_generator_see_the_one_call_stream() -> None:
    """Acting through the public calls and checkpointing between cycle steps: the generator is
    first rewound past the pooled draws used, so both streams stay the two calls' exactly."""
    steps = inputs(1, 80, torch.float32, seed=1)
    ref, net = make("numba"), make("numba")
    probe = torch.rand(1, D, generator=torch.Generator().manual_seed(9))
    ref_a, ref_q = ref.act(steps[0][0], 0.25)
    state = steps[0][0]
    cycle = net.cycle(0.25)  # the default pool: 64 decisions per draw
    cycle.obs[:] = state
    cycle.begin()
    for t, (obs, _mask, reward, _term, _active) in enumerate(steps[1:]):
        ref.update(state, ref_a, reward, obs, torch.tensor([False]), q_values=ref_q)
        ref_a, ref_q = ref.act(obs, 0.25)
        state = obs
        cycle.step(obs=obs, reward=reward, terminated=False)
        assert torch.equal(cycle.action, ref_a)
        if t % 9 == 4:  # another consumer of the generator between two cycle steps
            assert torch.equal(ref.act(probe, 0.5)[0], net.act(probe, 0.5)[0])
        if t % 13 == 6:  # a checkpoint holds the generator's state: the one-call-at-a-time one
            assert torch.equal(ref.state_dict()["art._extra_state"]["generator"], net.state_dict()["art._extra_state"]["generator"])
    cycle.close()
    assert_same_state(ref, net)


@pytest.mark.skipif(not K.NUMBA_AVAILABLE, reason="numba not installed")
def test_numba_cycle_is_one_kernel_call_per_decision(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = {"k_cycle": 0, "k_step": 0}
    for name in calls:
        kernel = getattr(K, name)

        def counted(*args, _k=kernel, _n=name):
            calls[_n] += 1
            return _k(*args)

        monkeypatch.setattr(K, name, counted)
    net = make("numba", initial_capacity=512)
    cycle = net.cycle(0.1)
    steps = inputs(1, 101, torch.float32)
    cycle.begin(steps[0][0])
    for obs, _m, reward, _t, _a in steps[1:]:
        cycle.step(obs, reward, False)
    assert calls["k_step"] == 0
    assert 101 <= calls["k_cycle"] <= 101 + 100 // 64 + 2  # (+ a rerun after each pool refill)


@pytest.mark.parametrize("backend", BACKENDS)
def test_bad_values_raise_the_public_calls_errors(backend: str) -> None:
    net = make(backend)
    cycle = net.cycle(0.1, action_mask=True)
    with pytest.raises(RuntimeError, match="before begin"):
        cycle.step()
    cycle.obs[:] = 0.5
    cycle.begin()
    cycle.obs[0, 0] = float("nan")
    with pytest.raises(ValueError, match="state"):
        cycle.step()
    cycle.obs[:] = 0.2
    cycle.reward[:] = 7.0  # outside q_range [0, 1]
    with pytest.raises(ValueError, match=r"q_range|reward"):
        cycle.step()
    cycle.reward[:] = 0.5
    cycle.action[:] = A  # an action learned must be one of the A actions
    with pytest.raises(ValueError, match="action"):
        cycle.step()
    cycle.action[:] = 1
    cycle.mask[:] = False
    with pytest.raises(ValueError, match="mask"):
        cycle.step()
    cycle.mask[:] = True
    cycle.step()  # good values again: it runs
    assert 0 <= int(cycle.action) < A


def test_buffers_are_owned_and_settings_checked() -> None:
    net = make("torch")
    cycle = net.cycle()
    with pytest.raises(AttributeError):
        cycle.obs = torch.zeros(1, D)
    with pytest.raises(AttributeError, match="action_mask=True"):
        _ = cycle.mask
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        cycle.epsilon = 1.5
    with pytest.raises(ValueError, match="one per network"):
        cycle.epsilon = [0.1, 0.2]
    with pytest.raises(ValueError, match="pool_decisions"):
        net.cycle(pool_decisions=0)
    assert cycle.obs.dtype == net.art.weight.dtype and cycle.action.dtype == torch.long


@pytest.mark.skipif(not K.NUMBA_AVAILABLE, reason="numba not installed")
def test_converted_falcon_is_a_clear_error_and_moved_buffers_are_rebound() -> None:
    net = make("numba")
    cycle = net.cycle(0.1)
    cycle.begin(torch.full((1, D), 0.3))
    cycle.obs.share_memory_()  # moves the buffers' memory: the cycle re-points its kernels, no stale reads
    ref = make("numba")
    a, q = ref.act(torch.full((1, D), 0.3), 0.1)
    x2 = torch.full((1, D), 0.6)
    ref.update(torch.full((1, D), 0.3), a, torch.tensor([0.5]), x2, torch.tensor([False]), q_values=q)
    a2, _ = ref.act(x2, 0.1)
    cycle.step(x2, 0.5, False)
    assert torch.equal(cycle.action, a2)
    assert torch.equal(net.art.weight, ref.art.weight)
    net.double()
    with pytest.raises(RuntimeError, match="make a new cycle"):
        cycle.step(x2, 0.5, False)


@pytest.mark.parametrize("backend", BACKENDS)
def test_frozen_networks_learn_nothing(backend: str) -> None:
    net = make(backend, n=2)
    cycle = net.cycle(0.1)
    steps = inputs(2, 30, torch.float32)
    cycle.begin(steps[0][0])
    net.freeze_networks([True, False])
    before = net.art.weight[0].clone()
    for obs, _m, reward, _t, _a in steps[1:]:
        cycle.step(obs, reward, torch.zeros(2, dtype=torch.bool))
    assert torch.equal(net.art.weight[0], before)
    assert int(net.num_nodes[1]) > 1


@pytest.mark.skipif(not K.NUMBA_AVAILABLE, reason="numba not installed")
def test_a_refused_act_uses_no_draw() -> None:
    """An act the kernel refuses (NaN state; an all-false mask at a terminal step): the public
    call's error, nothing learned, and the generator is where the public calls leave it (where
    it was: issue 27)."""
    ref, net = make("numba"), make("numba")
    bad = torch.full((1, D), 0.5)
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite") as want:
        ref.act(bad, 0.3)
    cycle = net.cycle(0.3, action_mask=True)
    with pytest.raises(ValueError, match="non-finite") as got:
        cycle.begin(bad)
    assert str(got.value) == str(want.value)
    assert_same_state(ref, net)
    s, s2 = torch.full((1, D), 0.2), torch.full((1, D), 0.7)
    a, q = ref.act(s, 0.3)
    cycle.begin(s)
    none = torch.zeros(1, A, dtype=torch.bool)
    with pytest.raises(ValueError, match="infeasible"):
        ref.update_and_act(s, a, torch.tensor([0.5]), s2, torch.tensor([True]), next_action_mask=none, q_values=q, epsilon=0.3)
    cycle.mask[:] = False  # terminated: the update needs no feasible next action, the act does
    with pytest.raises(ValueError, match="infeasible"):
        cycle.step(s2, 0.5, True)
    assert_same_state(ref, net)
    assert cycle.last_update is None and int(net.num_nodes[0]) == 0  # the update did not learn either (atomic)


@pytest.mark.skipif(not K.NUMBA_AVAILABLE, reason="numba not installed")
@pytest.mark.parametrize("pool", [1, 64])
def test_capacity_error_keeps_the_stream_and_the_last_update(pool: int) -> None:
    from torchrl_falcon import CapacityError

    ref, net = make("numba", max_nodes=2), make("numba", max_nodes=2)
    steps = inputs(1, 12, torch.float32, seed=4)
    cycle = net.cycle(0.2, pool_decisions=pool)  # 1: the error meets a nearly empty pool
    state = steps[0][0]
    a, q = ref.act(state, 0.2)
    cycle.begin(state)
    last = None
    for obs, _m, reward, _t, _a in steps[1:]:
        try:
            upd, a2, q2 = ref.update_and_act(state, a, reward, obs, torch.tensor([False]), q_values=q, epsilon=0.2)
        except CapacityError:
            with pytest.raises(CapacityError, match="max_nodes=2"):
                cycle.step(obs, reward, False)
            break
        cycle.step(obs, reward, False)
        state, a, q, last = obs, a2, q2, upd
    else:
        pytest.fail("no network reached max_nodes")
    assert_same_state(ref, net)  # the step's draws spent, as update_and_act's
    assert torch.equal(cycle.last_update.target, last.target)  # the last successful update, intact


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("cfg", [{"action_selection": "direct_access"}, {"td_rule": "sarsa"}])
def test_unfused_configurations_run_the_public_calls(backend: str, cfg: dict) -> None:
    steps = inputs(1, 40, torch.float32, seed=2)
    ref, net = make(backend, **cfg), make(backend, **cfg)
    sarsa = "sarsa" in cfg.get("td_rule", "")
    state = steps[0][0]
    a, q = ref.act(state, 0.3)
    cycle = net.cycle(0.3)
    cycle.begin(state)
    for t, (obs, _m, reward, _term, _a) in enumerate(steps[1:]):
        end = t % 9 == 8
        term = torch.tensor([end and t % 2 == 0])
        if sarsa:
            a2, q2 = ref.act(obs, 0.3)
            ref.update(state, a, reward, obs, term, q_values=q, next_action=a2)
        elif end:
            ref.update(state, a, reward, obs, term, q_values=q)
        else:
            _, a2, q2 = ref.update_and_act(state, a, reward, obs, term, q_values=q, epsilon=0.3)
        if end:  # an episode's last transition (ended or truncated), then a new one at the same obs
            cycle.learn(obs, reward, term)
            a, q = ref.act(obs, 0.3)
            cycle.begin()
        else:
            cycle.step(obs, reward, term)
            a, q = a2, q2
        state = obs
        assert torch.equal(cycle.action, a), t
    cycle.close()
    assert_same_state(ref, net)


@pytest.mark.parametrize("backend", BACKENDS)
def test_begin_clears_terminated_and_a_changed_network_is_asked_again(backend: str) -> None:
    net = make(backend)
    cycle = net.cycle(0.0)
    cycle.begin(torch.full((1, D), 0.3))
    cycle.learn(torch.full((1, D), 0.6), 0.5, True)
    cycle.begin(torch.full((1, D), 0.6))
    assert not bool(cycle.terminated)  # the next episode's steps are not terminal unless written so
    # Another writer between two decisions (a load): the update takes Q(state) from the network
    # now, not the Q values acted on before the change.
    other = make(backend)
    other.update(torch.full((1, D), 0.6), torch.tensor([int(cycle.action)]), torch.tensor([1.0]), torch.full((1, D), 0.1),
                 torch.tensor([True]))
    net.load_state_dict(other.state_dict())
    ref = make(backend)
    ref.load_state_dict(other.state_dict())
    want = ref.update(torch.full((1, D), 0.6), cycle.action.clone(), torch.tensor([0.5]), torch.full((1, D), 0.9),
                      torch.tensor([False]))
    cycle.step(torch.full((1, D), 0.9), 0.5, False)
    assert torch.equal(cycle.last_update.q, want.q) and torch.equal(cycle.last_update.target, want.target)
    assert float(want.q) > 0  # (the stale Q values acted on were the fresh network's initial 0)


def test_a_cycle_cannot_be_copied_and_old_pickles_load() -> None:
    import copy
    import pickle

    net = make("torch")
    cycle = net.cycle(np.float32(0.25))  # numpy and 0-d numbers are numbers
    assert cycle.epsilon == 0.25
    for fn in (copy.copy, copy.deepcopy, pickle.dumps):
        with pytest.raises(TypeError, match="make a new cycle"):
            fn(cycle)
    state = net.art.__getstate__()  # a FusionART pickled before the generator lease: a plain attribute
    state["generator"] = state.pop("_generator")
    del state["_lease"]
    old = object.__new__(type(net.art))
    old.__setstate__(state)
    assert torch.equal(old.generator.get_state(), net.art.generator.get_state())


@pytest.mark.skipif(not K.NUMBA_AVAILABLE, reason="numba not installed")
def test_a_kept_generator_handle_is_said_and_its_use_kept(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(K, "_HANDLE_WARNED", [])  # (said once per process)
    net = make("numba")
    kept = net.generator  # a handle kept across cycle calls
    cycle = net.cycle(0.3)
    cycle.begin(torch.full((1, D), 0.4))
    cycle.step(torch.full((1, D), 0.6), 0.5, False)
    kept.manual_seed(123)  # behind the lease's back
    with pytest.warns(RuntimeWarning, match="handle kept from before"):
        cycle.close()
    assert torch.equal(net.generator.get_state(), torch.Generator().manual_seed(123).get_state())


@pytest.mark.skipif(not K.NUMBA_AVAILABLE, reason="numba not installed")
def test_q_values_written_by_the_public_calls_are_the_bindings_next() -> None:
    """Frozen networks for one step run the public calls; unfrozen, the next fused step takes the
    Q values those calls left (the network did not change since), as update_and_act(q_values=q)."""
    steps = inputs(2, 40, torch.float32, seed=16, coarse=True)
    ref, net = make("numba", n=2), make("numba", n=2)
    state = steps[0][0]
    a, q = ref.act(state, 0.3)
    cycle = net.cycle(0.3)
    cycle.begin(state)
    for t, (obs, _m, reward, _term, _a) in enumerate(steps[1:]):
        if t in (20, 21):
            for f in (ref, net):
                f.freeze_networks([True, False] if t == 20 else None)
        upd, a, q = ref.update_and_act(state, a, reward, obs, torch.zeros(2, dtype=torch.bool), q_values=q, epsilon=0.3)
        cycle.step(obs, reward, False)
        state = obs
        assert torch.equal(cycle.action, a) and torch.equal(cycle.q_values, q), t
        assert torch.equal(cycle.last_update.target, upd.target), t
    cycle.close()
    assert_same_state(ref, net)


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_q_values_acted_on_are_the_next_updates_while_nothing_else_writes(backend: str) -> None:
    """A probe value written into the Q buffer is what the next update reads as Q(state, action),
    at every step, also right after a step that grew the node buffers (new tensors, a new key)."""
    net = make(backend, initial_capacity=1)
    steps = inputs(1, 40, torch.float32, seed=8)
    cycle = net.cycle(0.2)
    cycle.begin(steps[0][0])
    capacities = set()
    for obs, _m, reward, _t, _a in steps[1:]:
        cycle.q_values[:] = 0.123
        cycle.step(obs, reward, False)
        assert float(cycle.last_update.q) == pytest.approx(0.123)
        capacities.add(net.art.weight.shape[1])
    assert len(capacities) >= 3  # the buffers grew in between


@pytest.mark.skipif(not K.NUMBA_AVAILABLE, reason="numba not installed")
def test_a_refused_step_does_not_vouch_for_stale_q_values() -> None:
    """Another writer changes the network, then a step is refused (NaN observation): the Q
    buffer is still the one acted on before the change, so the next step recomputes Q(state)."""
    net = make("numba")
    cycle = net.cycle(0.0)
    cycle.begin(torch.full((1, D), 0.3))
    cycle.step(torch.full((1, D), 0.6), 0.5, False)
    other = make("numba")
    other.update(torch.full((1, D), 0.6), cycle.action.clone(), torch.tensor([1.0]), torch.full((1, D), 0.1),
                 torch.tensor([True]))
    net.load_state_dict(other.state_dict())  # another writer: the cache key moves
    cycle.q_values[:] = 0.123  # a probe: used only if the cycle still vouches for the buffer
    bad = torch.full((1, D), 0.5)
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        cycle.step(bad, 0.5, False)
    cycle.step(torch.full((1, D), 0.9), 0.5, False)
    assert float(cycle.last_update.q) != pytest.approx(0.123)
