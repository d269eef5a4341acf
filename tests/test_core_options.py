"""Core options and checks (issues 11, 13, 14): q_range, reward_learning="mean", API
validation, deterministic index tie-breaking, eq. (5) without drift, numba's own summation
order. Values are computed by hand in the comments; both backends where the option exists."""

from __future__ import annotations

import warnings

import pytest
import torch

from torchrl_falcon import TDFalcon, TDFalconConfig
from torchrl_falcon import kernels as K
from torchrl_falcon.fusion_art import FusionART

BACKENDS = ["torch", pytest.param("numba", marks=pytest.mark.skipif(not K.NUMBA_AVAILABLE, reason="numba not installed"))]
S = torch.tensor([[1.0, 0.0, 0.0]])  # [N=1, 3] one-hot states, no complement coding
S2 = torch.tensor([[0.0, 1.0, 0.0]])
NO, YES = torch.tensor([False]), torch.tensor([True])


def tabular(backend: str, **kw) -> TDFalcon:
    """One node per (state, action): one-hot states, state/action vigilance in predict and learn."""
    cfg = dict(state_complement=False, rho=(0.5, 0.5, 0.0), predict_vigilance="state_action", tie_break="index",
               td_rule="q_learning", backend=backend)
    cfg.update(kw)
    net = TDFalcon(3, 2, TDFalconConfig(**cfg), seed=0)
    if backend == "numba":
        assert net.fast_backend() is not None
    return net


def a(i: int) -> torch.Tensor:
    return torch.tensor([i])


# ---------------------------------------------------------------------------- q_range (issue 11.2)
@pytest.mark.parametrize("backend", BACKENDS)
def test_q_range_td_error_in_raw_units_by_hand(backend: str) -> None:
    net = tabular(backend, q_range=(-100.0, 0.0), discount=0.9, td_alpha=0.5, initial_q=0.0)
    # Q(s, 0) = Q(s', .) = initial_q = 0 (raw). TD_err = -1 + .9 * 0 - 0 = -1 (eq. 7), Q_new = 0 + .5 * -1 = -.5.
    # (A pure reward transform would compute .99 + .9 * 1 - 1 = .89 in [0, 1] units: a target above hi.)
    u = net.update(S, a(0), torch.tensor([-1.0]), S2, NO)
    assert u.q.item() == 0.0 and u.td_error.item() == pytest.approx(-1.0) and u.target.item() == pytest.approx(-0.5)
    assert not u.clipped.item()
    # the reward field stores (Q - lo) / (hi - lo) = 99.5 / 100
    assert net.art.weight[0, 0, -2:].tolist() == pytest.approx([0.995, 0.005], abs=1e-6)
    assert net.q_values(S.unsqueeze(0))[0, 0, 0].item() == pytest.approx(-0.5, abs=1e-4)
    # terminal: the bootstrap is a raw 0: TD_err = -1 + 0 - (-.5) = -.5, Q_new = -.5 + .5 * -.5 = -.75
    u = net.update(S, a(0), torch.tensor([-1.0]), S2, YES)
    assert u.td_error.item() == pytest.approx(-0.5, abs=1e-4) and u.target.item() == pytest.approx(-0.75, abs=1e-4)
    assert net.q_values(S.unsqueeze(0))[0, 0, 0].item() == pytest.approx(-0.75, abs=1e-4)
    act, q = net.act(S.unsqueeze(0), 0.0)
    assert int(act) == 1 and q[0, 0].tolist() == pytest.approx([-0.75, 0.0], abs=1e-4)  # raw units out


@pytest.mark.parametrize("backend", BACKENDS)
def test_q_range_bounded_rule_uses_the_normalized_q(backend: str) -> None:
    net = tabular(backend, q_range=(-100.0, 0.0), td_rule="bounded_q", td_alpha=0.5, initial_q=-50.0)
    # Q = -50 (normalized .5); terminal r = -1: TD_err = -1 - (-50) = 49; delta = .5 * 49 * (1 - .5) = 12.25 (eq. 8)
    u = net.update(S, a(0), torch.tensor([-1.0]), S2, YES)
    assert u.td_error.item() == pytest.approx(49.0) and u.target.item() == pytest.approx(-37.75)
    assert net.art.weight[0, 0, -2].item() == pytest.approx(0.6225, abs=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_q_range_target_outside_is_clipped_and_counted(backend: str) -> None:
    net = tabular(backend, q_range=(-10.0, 0.0), discount=0.9, td_alpha=1.0, initial_q=-10.0)
    # target -5 + .9 * -10 = -14 < lo: clipped to -10 and reported
    u = net.update(S, a(0), torch.tensor([-5.0]), S2, NO)
    assert u.target.item() == -10.0 and u.clipped.item()
    assert net.art.weight[0, 0, -2].item() == 0.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_q_range_reward_outside_is_an_error_naming_the_fix(backend: str) -> None:
    net = tabular(backend, q_range=(-100.0, 0.0))
    with pytest.raises(ValueError, match=r"reward has value 1 .* outside the allowed range \[-100, 0\]; set falcon.q_range=\[lo, hi\]"):
        net.update(S, a(0), torch.tensor([1.0]), S2, YES)
    assert int(net.num_nodes) == 0
    with pytest.raises(ValueError, match=r"reward has value -0.5 .* \[0, 1\]; set falcon.q_range"):
        tabular(backend).update(S, a(0), torch.tensor([-0.5]), S2, YES)


def test_q_range_and_initial_q_are_validated() -> None:
    with pytest.raises(ValueError, match=r"initial_q = 0.5 is outside q_range \[-1, 0\]"):
        TDFalconConfig(q_range=(-1.0, 0.0), initial_q=0.5)
    with pytest.raises(ValueError, match=r"q_range must be finite \[lo, hi\] with lo < hi"):
        TDFalconConfig(q_range=(1.0, 1.0))
    assert TDFalconConfig(q_range=[-2, 3], initial_q=-1).q_range == (-2.0, 3.0)


# ---------------------------------------------------------------------------- reward_learning="mean" (issue 11.3)
@pytest.mark.parametrize("backend", BACKENDS)
def test_mean_reward_learning_averages_the_targets(backend: str, tmp_path) -> None:
    # td_alpha = 1, terminal: Q_new = r. The node's reward template is the running mean:
    # 1 -> 1; (1 + 0) / 2 = .5; (1 + 0 + 1) / 3; (1 + 0 + 1 + 1) / 4 = .75 (overwrite would give the last, 1)
    net = tabular(backend, reward_learning="mean", td_alpha=1.0)
    for i, r in enumerate([1.0, 0.0, 1.0, 1.0]):
        net.update(S, a(0), torch.tensor([r]), S2, YES)
        assert net.q_values(S.unsqueeze(0))[0, 0, 0].item() == pytest.approx([1.0, 0.5, 2 / 3, 0.75][i], abs=1e-6)
    assert int(net.num_nodes) == 1 and net.art.node_count[0, 0].item() == 4
    # the counts are saved: a reloaded network continues the same mean, (3 + 0) / 5 = .6
    torch.save(net.state_dict(), tmp_path / "m.pt")
    fresh = tabular(backend, reward_learning="mean", td_alpha=1.0)
    fresh.load_state_dict(torch.load(tmp_path / "m.pt"))
    fresh.update(S, a(0), torch.tensor([0.0]), S2, YES)
    assert fresh.q_values(S.unsqueeze(0))[0, 0, 0].item() == pytest.approx(0.6, abs=1e-6)
    with pytest.raises(ValueError, match="node_count is missing"):
        state = {k: v for k, v in net.state_dict().items() if "node_count" not in k}
        tabular(backend, reward_learning="mean").load_state_dict(state)


@pytest.mark.parametrize("backend", BACKENDS)
def test_mean_reward_lr_is_the_floor_of_the_step(backend: str) -> None:
    # step max(1/n, .5): n=1 -> 1; n=2: 1 + .5 (0 - 1) = .5; n=3: .5 + .5 (1 - .5) = .75; n=4: .875
    net = tabular(backend, reward_learning="mean", reward_lr=0.5, td_alpha=1.0)
    for r in [1.0, 0.0, 1.0, 1.0]:
        net.update(S, a(0), torch.tensor([r]), S2, YES)
    assert net.q_values(S.unsqueeze(0))[0, 0, 0].item() == pytest.approx(0.875, abs=1e-6)
    with pytest.raises(ValueError, match="reward_lr is the floor of reward_learning='mean'"):
        TDFalconConfig(reward_lr=0.1)


# ---------------------------------------------------------------------------- API validation (issue 13)
@pytest.mark.parametrize("backend", BACKENDS)
def test_bad_q_values_raise_and_learn_nothing(backend: str) -> None:
    net = tabular(backend)
    for qv, msg in ((torch.tensor([[float("nan"), 0.0]]), "q_values contains a non-finite value"),
                    (torch.tensor([[1.5, 0.0]]), r"q_values has value 1.5 .* outside the allowed range \[0, 1\]"),
                    (torch.zeros(1, 3), r"q_values has shape \(1, 3\); expected \[n_networks=1, 2\]")):
        with pytest.raises(ValueError, match=msg):
            net.update(S, a(0), torch.tensor([0.5]), S2, NO, q_values=qv)
    assert int(net.num_nodes) == 0


@pytest.mark.parametrize("backend", BACKENDS)
def test_flags_must_be_bool_or_exact_zero_one(backend: str) -> None:
    net = tabular(backend)
    r = torch.tensor([0.5])
    for kw, name in (({"terminated": torch.tensor([0.5])}, "terminated"), ({"terminated": torch.tensor([float("nan")])}, "terminated"),
                     ({"active": torch.tensor([0.5])}, "active"), ({"next_action_mask": torch.tensor([[0.5, 1.0]])}, "next_action_mask")):
        args = {"terminated": NO, **kw}
        with pytest.raises(ValueError, match=rf"{name} has value .* it must be a bool \(or exactly 0/1\)"):
            net.update(S, a(0), r, S2, **args)
    assert int(net.num_nodes) == 0
    with pytest.raises(ValueError, match=r"action_mask has value 0.5"):
        net.act(S.unsqueeze(0), 0.0, torch.tensor([[[0.5, 1.0]]]))
    # exact 0/1 numbers are accepted as bools
    u = net.update(S, a(0), r, S2, torch.tensor([1.0]), active=torch.tensor([1]), next_action_mask=torch.tensor([[0.0, 1.0]]))
    assert u.learn.learned.item() and int(net.num_nodes) == 1


@pytest.mark.parametrize("backend", BACKENDS)
def test_wrong_shapes_name_the_argument(backend: str) -> None:
    net = TDFalcon(3, 2, TDFalconConfig(backend=backend), n_networks=2, seed=0)
    s = torch.rand(2, 3)
    ok = {"state": s, "action": torch.tensor([0, 1]), "reward": torch.tensor([0.5, 0.5]), "next_state": s, "terminated": torch.tensor([False, True])}
    for name, bad, want in (("reward", torch.tensor([0.5]), r"\[n_networks=2\]"), ("terminated", torch.zeros(3, dtype=torch.bool), r"\[n_networks=2\]"),
                            ("next_state", torch.rand(2, 4), r"\[n_networks=2, 3\]"), ("next_action_mask", torch.ones(2, 3, dtype=torch.bool), r"\[n_networks=2, 2\]"),
                            ("active", torch.ones(1, dtype=torch.bool), r"\[n_networks=2\]")):
        with pytest.raises(ValueError, match=rf"{name} has shape .*expected {want}"):
            net.update(**{**ok, name: bad})
    assert net.num_nodes.tolist() == [0, 0]


@pytest.mark.parametrize("backend", BACKENDS)
def test_update_sequence_is_atomic(backend: str) -> None:
    net = tabular(backend)
    st = torch.stack([S, S2, S], 1)  # [1, 3, 3]
    act = torch.tensor([[0, 1, 0]])
    rew = torch.tensor([[0.5, 0.5, 2.0]])  # step 2 is bad
    with pytest.raises(ValueError, match="reward has value 2"):
        net.update_sequence(st, act, rew, st, torch.zeros(1, 3, dtype=torch.bool))
    assert int(net.num_nodes) == 0  # steps 0-1 were not learned
    with pytest.raises(ValueError, match=r"terminated has value 0\.5"):
        net.update_sequence(st, act, rew.clamp_max(1.0), st, torch.tensor([[0.0, 0.5, 0.0]]))
    with pytest.raises(ValueError, match=r"action has shape \(1, 2\); expected \[n_networks=1, steps=3"):
        net.update_sequence(st, act[:, :2], rew, st, torch.zeros(1, 3, dtype=torch.bool))
    assert int(net.num_nodes) == 0
    net.update_sequence(st, act, rew.clamp_max(1.0), st, torch.zeros(1, 3, dtype=torch.bool))
    assert int(net.num_nodes) == 2


# ---------------------------------------------------------------------------- numerical fixes (issue 14)
@pytest.mark.parametrize("backend", BACKENDS)
def test_index_tie_break_is_deterministic_for_greedy_actions(backend: str) -> None:
    net = TDFalcon(3, 4, TDFalconConfig(tie_break="index", backend=backend), seed=0)
    s = torch.rand(1, 1, 3)
    # no nodes: every Q is initial_q, a four-way tie: always the lowest (feasible) action
    assert {int(net.act(s, 0.0)[0]) for _ in range(30)} == {0}
    mask = torch.tensor([[[False, False, True, True]]])
    assert {int(net.act(s, 0.0, mask)[0]) for _ in range(30)} == {2}
    rnd = TDFalcon(3, 4, TDFalconConfig(backend=backend), seed=0)
    assert len({int(rnd.act(s, 0.0)[0]) for _ in range(60)}) == 4  # random ties stay random


@pytest.mark.parametrize("backend", BACKENDS)
def test_eq5_has_no_drift_with_rho_one(backend: str) -> None:
    beta = 0.3
    x = torch.tensor([[0.027, 0.121, 0.423]])
    # the old form (1 - beta) w + beta (x ^ w) with x ^ w = w does not give w back for this input
    enc = torch.cat([x, 1 - x], -1)
    assert not torch.equal((1 - beta) * enc + beta * enc, enc)
    net = TDFalcon(3, 2, TDFalconConfig(beta=(beta, beta, beta), rho=(1.0, 1.0, 0.0), tie_break="index", backend=backend), seed=0)
    for _ in range(10):
        net.update(x, a(1), torch.tensor([0.5]), S2, YES)
    assert int(net.num_nodes) == 1
    art = FusionART([3], rho=1.0, beta=beta, complement=True, tie_break="index")
    for _ in range(10):
        art.learn([x])
    assert int(art.num_nodes) == 1 and torch.equal(art.weight[0, 0], enc[0])


# ---------------------------------------------------------------------------- numba's own summation order (issue 14)
@pytest.mark.skipif(not K.NUMBA_AVAILABLE, reason="numba not installed")
def test_numba_without_calibration_runs_in_its_own_order_and_warns_once(monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    from test_kernels import A, D, minefield_states

    real = K.calibrate_lanes(torch.float32)
    monkeypatch.setattr(K, "calibrate_lanes", lambda dtype, widths=None: None)
    monkeypatch.setattr(K, "FALLBACK_LANES", 4 if real != 4 else 16)  # really another order than torch's
    monkeypatch.setattr(K, "_ORDER_WARNED", set())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fused = [TDFalcon(D, A, TDFalconConfig(backend="numba", tie_break="index"), seed=3) for _ in range(2)]
        assert all(f.fast_backend() is not None for f in fused)  # still the fast backend
    order = [w for w in caught if "summation order" in str(w.message)]
    assert len(order) == 1 and "may differ from the torch path" in str(order[0].message)
    net, ref = fused[0], TDFalcon(D, A, TDFalconConfig(backend="torch", tie_break="index"), seed=3)
    gen = torch.Generator().manual_seed(0)
    states = minefield_states(60, gen)
    same, steps = 0, 1500
    for _ in range(steps):
        # the torch reference starts every step from the numba network's nodes (and generator
        # state): the agreement of single decisions, not of two diverged histories
        ref.load_state_dict(net.state_dict())
        s = states[torch.randint(0, 60, (1,), generator=gen)]
        s2 = states[torch.randint(0, 60, (1,), generator=gen)]
        act, q = net.act(s.unsqueeze(1), 0.1)
        act_ref, q_ref = ref.act(s.unsqueeze(1), 0.1)
        r = torch.tensor([0.0, 0.5, 1.0])[torch.randint(0, 3, (1,), generator=gen)]
        term = torch.rand(1, generator=gen) < 0.1
        u = net.update(s, act.reshape(1), r, s2, term)
        v = ref.update(s, act.reshape(1), r, s2, term)
        same += int(torch.equal(act, act_ref) and torch.equal(q, q_ref) and torch.equal(u.learn.winner, v.learn.winner)
                    and torch.equal(u.learn.created, v.learn.created))
    rate = same / steps
    with capsys.disabled():
        print(f"\nown-order numba vs torch: {same}/{steps} = {rate:.4f} steps with equal decisions (action, Q and learning winner), {int(net.num_nodes)} nodes")
    assert rate >= 0.97


# ---------------------------------------------------------------------------- issue 15 rules (options, off by default)
@pytest.mark.parametrize("backend", BACKENDS)
def test_state_overwrite_replaces_the_exact_state_node(backend: str) -> None:
    def run(on: bool) -> TDFalcon:
        net = TDFalcon(3, 2, TDFalconConfig(state_complement=False, rho=(0.5, 0.5, 0.8), td_rule="q_learning", td_alpha=1.0,
                                            reward_learning="overwrite", tie_break="index", state_overwrite=on, backend=backend), seed=0)
        net.update(S, a(0), torch.tensor([1.0]), S2, YES)  # node 0: (S, a0, (1, 0))
        # Q(S, a0) = 1, terminal 0: Q_new = 0; the reward match of (0, 1) with (1, 0) is 0 < rho_r .8: node 0 fails,
        # though its state match is exactly 1
        u = net.update(S, a(0), torch.tensor([0.0]), S2, YES)
        assert u.target.item() == 0.0
        return net

    off, on = run(False), run(True)
    assert int(off.num_nodes) == 2  # the paper: a second node for the same (state, action)
    assert int(on.num_nodes) == 1  # overwritten whole: (S, a0, (0, 1))
    assert on.art.weight[0, 0].tolist() == [1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0]
    assert on.q_values(S.unsqueeze(0))[0, 0, 0].item() == 0.0
    # a node of another action for this state is overwritten with the current action too
    on.update(S, a(1), torch.tensor([0.5]), S2, YES)
    assert int(on.num_nodes) == 1 and on.art.weight[0, 0].tolist() == [1.0, 0.0, 0.0, 0.0, 1.0, 0.5, 0.5]


@pytest.mark.parametrize("m_a", [0.9, 0.9995])
def test_exact_overwrite_with_match_tracking_ends_the_search(m_a: float) -> None:
    # State (4 dims, uncoded), one-hot action (2), reward (2); alpha .1, gamma (.5, .5, 0),
    # rho (.5, .5, .8), match tracking +.001. Input x = (1, 0, 0, 0), a0, reward (0, 1).
    # Node 0: state (m_a, 0, 0, 0), a0, (1, 0): T = .5 m_a / (.1 + m_a) + .5 / 1.1 (.9045 for m_a = .9)
    # Node 1: state (1, 0, 0, 0), a1, (1, 0):  T = .5 / 1.1 = .4545, state match exactly 1
    # uncommitted: T = .5 * 1 / 4.1 + .5 * 1 / 2.1 = .3600
    # Order 0, 1, uncommitted. Node 0 fails the reward (match 0 < .8): reset, state vigilance
    # raised to m_a + .001 (.901, or 1.0005 > 1). Node 1 fails the action (0 < .5), and for
    # m_a = .9995 the raised state vigilance too; its state match is 1: overwritten whole, no new node.
    def art(on: bool) -> FusionART:
        f = FusionART([4, 2, 2], alpha=0.1, gamma=[0.5, 0.5, 0.0], rho=[0.5, 0.5, 0.8], complement=False,
                      match_tracking=True, match_tracking_eps=0.001, exact_overwrite=[0] if on else [], tie_break="index")
        f.insert_nodes([torch.tensor([[[m_a, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]]]), torch.tensor([[[1.0, 0.0], [0.0, 1.0]]]),
                        torch.tensor([[[1.0, 0.0], [1.0, 0.0]]])])
        return f

    x = [torch.tensor([[1.0, 0.0, 0.0, 0.0]]), torch.tensor([[1.0, 0.0]]), torch.tensor([[0.0, 1.0]])]
    on, off = art(True), art(False)
    r = on.learn(x)
    assert (int(r.winner), int(r.resets), bool(r.created)) == (1, 1, False) and int(on.num_nodes) == 2
    assert on.weight[0, 1].tolist() == [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0]
    assert on.weight[0, 0].tolist() == torch.tensor([m_a, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0]).tolist()  # node 0 untouched
    r = off.learn(x)  # the paper's search: node 1 is reset too, a new node
    assert (int(r.winner), int(r.resets), bool(r.created)) == (2, 2, True) and int(off.num_nodes) == 3


@pytest.mark.parametrize("backend", BACKENDS)
def test_state_overwrite_with_match_tracking_on_both_backends(backend: str) -> None:
    # test_state_overwrite_replaces_the_exact_state_node's steps with match tracking: node 0
    # fails the reward, state match 1: overwritten (the raised vigilance 1.001 does not matter)
    def run(on: bool) -> TDFalcon:
        net = TDFalcon(3, 2, TDFalconConfig(state_complement=False, rho=(0.5, 0.5, 0.8), td_rule="q_learning", td_alpha=1.0,
                                            match_tracking=True, tie_break="index", state_overwrite=on, backend=backend), seed=0)
        net.update(S, a(0), torch.tensor([1.0]), S2, YES)
        net.update(S, a(0), torch.tensor([0.0]), S2, YES)
        return net

    off, on = run(False), run(True)
    assert int(off.num_nodes) == 2 and int(on.num_nodes) == 1
    assert on.art.weight[0, 0].tolist() == [1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0]
    # the paper's search left the old node ahead of its duplicate: Q(S, a0) still reads 1
    assert off.q_values(S.unsqueeze(0))[0, 0, 0].item() == 1.0
    assert on.q_values(S.unsqueeze(0))[0, 0, 0].item() == 0.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_success_target_reward_learns_successes_at_once(backend: str) -> None:
    q, nxt, term = torch.tensor([0.0, 0.0, 0.0]), torch.tensor([0.5, 0.5, 0.5]), torch.tensor([True, True, False])
    r = torch.tensor([1.0, 0.7, 1.0])
    paper = TDFalcon(3, 2, TDFalconConfig(backend=backend)).td_target(q, r, nxt, term)[0]
    # eq. (8) from Q = 0: .5 * r (terminal), .5 * (1 + .95 * .5) (not terminal)
    assert paper.tolist() == pytest.approx([0.5, 0.35, 0.7375])
    succ = TDFalcon(3, 2, TDFalconConfig(success_target="reward", success_threshold=0.8, backend=backend)).td_target(q, r, nxt, term)[0]
    assert succ.tolist() == pytest.approx([1.0, 0.35, 0.7375])  # only the terminal r >= .8 is learned as r
    net = tabular(backend, td_rule="bounded_q", success_target="reward", q_range=(-1.0, 1.0))  # threshold: hi = 1
    u = net.update(S, a(0), torch.tensor([1.0]), S2, YES)
    assert u.target.item() == 1.0 and net.q_values(S.unsqueeze(0))[0, 0, 0].item() == 1.0
    with pytest.raises(ValueError, match=r"success_threshold = 2.0 is outside q_range \[0, 1\]"):
        TDFalconConfig(success_target="reward", success_threshold=2.0)
