"""TDFalcon.update_and_act: one call for the update of the transition just made and the act at
the state it reached, exactly ``update(...)`` followed by ``act(...)`` (same draws, same results,
same errors), on one fused kernel call where the numba backend takes it."""

from __future__ import annotations

import pytest
import torch
from streams import STREAM_CASES, assert_same_state, assert_same_streams

from torchrl_falcon import TDFalcon, TDFalconConfig
from torchrl_falcon import kernels as K

pytestmark = pytest.mark.skipif(not K.NUMBA_AVAILABLE, reason="numba not installed")

D, A = 6, 4


def make(backend: str, n: int = 1, dtype: torch.dtype = torch.float32, **cfg) -> TDFalcon:
    return TDFalcon(D, A, TDFalconConfig(backend=backend, **cfg), n_networks=n, seed=5, dtype=dtype)


def drive(net: TDFalcon, fused: bool, steps: int, seed: int = 0, eps: float = 0.3) -> list[tuple[torch.Tensor, ...]]:
    """A sense-act-learn stream with masks, episode ends (a reset state acted on, with or without its
    own mask), Q values passed or not and some inactive networks: every output, cloned."""
    gen = torch.Generator().manual_seed(seed)
    n, dt = net.n_networks, net.art.weight.dtype
    s = torch.rand(n, D, generator=gen, dtype=dt)
    mask = torch.rand(n, A, generator=gen) > 0.3
    mask[:, 0] = True
    action, q = net.act(s, eps, mask)
    out = []
    for t in range(steps):
        s2 = torch.rand(n, D, generator=gen, dtype=dt)
        if t % 7 == 3:
            s2[:, :2] = 0.5  # repeated coordinates: ties and resonance with old nodes
        m2 = torch.rand(n, A, generator=gen) > 0.3
        m2[:, t % A] = True
        r = torch.rand(n, generator=gen, dtype=dt)
        term = torch.rand(n, generator=gen) < 0.1
        active = None if t % 5 else torch.rand(n, generator=gen) < 0.7
        qv = q if t % 3 else None
        reset = torch.rand(n, D, generator=gen, dtype=dt) if bool(term.any()) else None
        reset_mask = None if reset is None or t % 2 else torch.ones(n, A, dtype=torch.bool)
        if fused:
            upd, action, q = net.update_and_act(s, action, r, s2, term, next_action_mask=m2, active=active, q_values=qv,
                                                epsilon=eps, act_state=reset, act_mask=reset_mask)
        else:
            upd = net.update(s, action, r, s2, term, next_action_mask=m2, active=active, q_values=qv)
            action, q = net.act(s2, eps, m2) if reset is None else net.act(reset, eps, reset_mask)
        out.append((action.clone(), q.clone(), upd.q, upd.target, upd.td_error, upd.clipped, upd.learn.winner,
                    upd.learn.created, upd.learn.learned, upd.learn.resets, net.num_nodes.clone()))
        if t % 10 == 9:  # the torch path's caches see what the kernel learned
            out.append((net.q_values_torch(s2.unsqueeze(1)),))
        s = s2 if reset is None else reset
    return out




@pytest.mark.parametrize("case", list(STREAM_CASES))
def test_fused_call_equals_update_then_act(case: str, monkeypatch: pytest.MonkeyPatch) -> None:
    n, dtype, cfg = STREAM_CASES[case]
    calls = {"k_step": 0}
    k_step = K.k_step

    def counted(*args):
        calls["k_step"] += 1
        return k_step(*args)

    monkeypatch.setattr(K, "k_step", counted)
    fused, separate = make("numba", n, dtype, **cfg), make("numba", n, dtype, **cfg)
    # the fused net never falls back to the two calls on this stream: they would raise here
    fused.update = fused.act_torch = None  # type: ignore[assignment]
    got = drive(fused, True, 150)
    assert calls["k_step"] >= 150  # one kernel call per step (more when a buffer grew)
    want = drive(separate, False, 150)
    assert_same_streams(got, want)
    assert_same_state(fused, separate)
    assert int(fused.num_nodes.min()) > 5  # the stream made networks grow: it tested learning
    if case == "growth past the buffer":
        assert fused.art.capacity > 1


def test_torch_backend_composes_the_two_calls_and_agrees_with_the_kernel() -> None:
    cfg = {"tie_break": "index"}
    ref = drive(make("torch", 2, **cfg), False, 120)
    assert_same_streams(drive(make("torch", 2, **cfg), True, 120), ref)
    got = drive(make("numba", 2, **cfg), True, 120)
    for t, (x, y) in enumerate(zip(got, ref, strict=True)):  # the kernels' sums are torch's (bitwise where calibrated)
        if len(x) == 1:
            torch.testing.assert_close(x[0], y[0], rtol=1e-6, atol=1e-6)
            continue
        assert torch.equal(x[0], y[0]), t
        torch.testing.assert_close(x[1], y[1], rtol=1e-6, atol=1e-6)
        assert all(torch.equal(u, v) for u, v in zip(x[5:], y[5:], strict=True)), t


def test_frozen_networks_stay_frozen_in_the_fused_call() -> None:
    fused, separate = make("numba", 3), make("numba", 3)
    for net in (fused, separate):
        net.freeze_networks([False, True, False])
    assert_same_streams(drive(fused, True, 60), drive(separate, False, 60))
    assert int(fused.num_nodes[1]) == 0 and int(fused.num_nodes[0]) > 0
    assert_same_state(fused, separate)


def test_an_act_the_kernel_does_not_take_still_follows_the_update() -> None:
    """A batch of act states per network is the torch path's: the update still runs first (on
    the kernel), then the act, as the two calls would."""
    fused, separate = make("numba"), make("numba")
    gen = torch.Generator().manual_seed(1)
    s, s2, batch = torch.rand(1, D, generator=gen), torch.rand(1, D, generator=gen), torch.rand(1, 3, D, generator=gen)
    args = (s, torch.tensor([1]), torch.tensor([0.8]), s2, torch.tensor([False]))
    upd, action, q = fused.update_and_act(*args, epsilon=0.5, act_state=batch)
    want = separate.update(*args)
    want_a, want_q = separate.act(batch, 0.5)
    assert action.shape == (1, 3) and torch.equal(action, want_a) and torch.equal(q, want_q)
    assert torch.equal(upd.target, want.target)
    assert_same_state(fused, separate)


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_a_refused_update_learns_nothing(backend: str) -> None:
    net = make(backend, tie_break="index")
    good = torch.full((1, D), 0.5)
    nan = good.clone()
    nan[0, 2] = float("nan")
    args = (good, torch.tensor([0]), torch.tensor([0.5]))
    with pytest.raises(ValueError, match="non-finite"):
        net.update_and_act(*args, nan, torch.tensor([False]), epsilon=0.1)
    with pytest.raises(ValueError, match="out of range"):
        net.update_and_act(good, torch.tensor([A]), torch.tensor([0.5]), good, torch.tensor([False]))
    assert int(net.num_nodes[0]) == 0
    # a refused call puts its draws back (issue 27): the generator is where a fresh module's is
    assert torch.equal(net.generator.get_state(), make(backend, tie_break="index").generator.get_state())


BAD_ACTS = {
    "NaN act state": ({"act_state": "nan"}, "non-finite"),
    "all-false act mask": ({"act_mask": torch.zeros(2, A, dtype=torch.bool)}, "every action infeasible"),
    "act mask of 2s": ({"act_state": "good", "act_mask": torch.full((2, A), 2)}, "0/1|bool"),
    "epsilon out of [0, 1]": ({"epsilon": 1.5}, "epsilon"),
    "epsilon of another shape": ({"epsilon": torch.full((2, 2), 0.1)}, "epsilon"),
}


@pytest.mark.parametrize("backend", ["numba", "torch"])
@pytest.mark.parametrize("case", list(BAD_ACTS))
def test_a_bad_act_after_a_good_update_raises_as_the_two_calls_do(backend: str, case: str) -> None:
    """The act's error of the two calls, raised before the update learns (atomic, issue 27): nodes,
    templates and generator (random ties) end as a twin's that never made the call."""
    kw, match = dict(BAD_ACTS[case][0]), BAD_ACTS[case][1]
    fused, separate = make(backend, 2), make(backend, 2)
    gen = torch.Generator().manual_seed(3)
    for t in range(3):  # distinct transitions: each one changes the templates
        s, s2 = torch.rand(2, D, generator=gen), torch.rand(2, D, generator=gen)
        args = (s, torch.tensor([t % A, (t + 1) % A]), torch.rand(2, generator=gen), s2, torch.tensor([False, False]))
        bad = dict(kw)
        if bad.get("act_state") == "nan":
            bad["act_state"] = torch.full((2, D), float("nan"))
        elif bad.get("act_state") == "good":
            bad["act_state"] = torch.rand(2, D, generator=gen)
        bad.setdefault("epsilon", 0.3)
        with pytest.raises((ValueError, RuntimeError), match=match):
            fused.update_and_act(*args, **bad)
        assert_same_state(fused, separate)  # nothing learned, no draw kept
        with pytest.raises((ValueError, RuntimeError), match=match):
            separate.act(bad.get("act_state", s2), bad["epsilon"], bad.get("act_mask"))
        fused.update(*args)
        separate.update(*args)
        assert_same_state(fused, separate)
    assert int(fused.num_nodes.min()) >= 2


def test_sarsa_rules_are_refused_with_the_order_they_need() -> None:
    net = make("numba", td_rule="bounded_sarsa")
    s = torch.full((1, D), 0.5)
    with pytest.raises(ValueError, match=r"call act\(next_state\) first, then update\(\.\.\., next_action=\.\.\.\)"):
        net.update_and_act(s, torch.tensor([0]), torch.tensor([0.5]), s, torch.tensor([False]))


@pytest.mark.parametrize("variant", ["per-network epsilon", "direct_access"])
def test_other_act_forms_equal_the_two_calls(variant: str) -> None:
    """A per-network epsilon tensor (act's general checks, still the kernel) and direct_access
    selection (the torch path's act) give what the two calls give."""
    cfg = {"action_selection": "direct_access"} if variant == "direct_access" else {}
    fused, separate = make("numba", 2, **cfg), make("numba", 2, **cfg)
    eps = torch.tensor([0.0, 1.0]) if variant == "per-network epsilon" else 0.2
    gen = torch.Generator().manual_seed(2)
    states = torch.rand(40, 2, D, generator=gen)
    act_f, q_f = fused.act(states[0], eps)
    act_s, q_s = separate.act(states[0], eps)
    for t in range(1, 40):
        r, term = torch.rand(2, generator=gen), torch.tensor([False, t % 9 == 0])
        upd_f, act_f, q_f = fused.update_and_act(states[t - 1], act_f, r, states[t], term, q_values=q_f, epsilon=eps)
        upd_s = separate.update(states[t - 1], act_s, r, states[t], term, q_values=q_s)
        act_s, q_s = separate.act(states[t], eps)
        assert torch.equal(act_f, act_s) and torch.equal(q_f, q_s) and torch.equal(upd_f.target, upd_s.target), t
    assert_same_state(fused, separate)
    assert int(fused.num_nodes.min()) > 3
