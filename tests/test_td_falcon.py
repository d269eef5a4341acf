"""TD-FALCON: eqs. (6)-(8) by hand, Q readout, masks, exploration, direct access, learning."""

import pytest
import torch

from torchrl_falcon import EpsilonConfig, TDFalcon, TDFalconConfig, epsilon_greedy, masked_argmax

S = torch.tensor([[0.0, 0.25, 1.0]])  # [N=1, state_dim=3]
S2 = torch.tensor([[1.0, 0.5, 0.0]])


def agent(**kw):
    return TDFalcon(3, 4, TDFalconConfig(**kw), seed=0)


@pytest.mark.parametrize(
    ("rule", "expected"),
    [
        # TD_err = r + .95 * .6 - .2 = .47 (eq. 7); delta = .5 * .47 (eq. 6)
        ("q_learning", 0.2 + 0.5 * 0.47),
        ("sarsa", 0.2 + 0.5 * 0.47),
        # bounded (eq. 8): delta = .5 * .47 * (1 - .2)
        ("bounded_q", 0.2 + 0.5 * 0.47 * 0.8),
    ],
)
def test_td_target_by_hand(rule, expected):
    a = agent(td_rule=rule)
    q_new, err, clipped = a.td_target(torch.tensor([0.2]), torch.tensor([0.1]), torch.tensor([0.6]), torch.tensor([False]))
    assert q_new.item() == pytest.approx(expected)
    assert err.item() == pytest.approx(0.47)
    assert not clipped.item()


def test_td_target_terminal_ignores_next_and_clip_is_reported():
    a = agent(td_rule="q_learning", td_alpha=1.0)
    q_new, err, _ = a.td_target(torch.tensor([0.2]), torch.tensor([1.0]), torch.tensor([0.9]), torch.tensor([True]))
    assert q_new.item() == pytest.approx(1.0) and err.item() == pytest.approx(0.8)
    # not terminal: target 1 + .95 * .9 = 1.855 > 1 is clipped to 1 and flagged
    q_new, _, clipped = a.td_target(torch.tensor([0.2]), torch.tensor([1.0]), torch.tensor([0.9]), torch.tensor([False]))
    assert q_new.item() == 1.0 and clipped.item()


def test_failure_target_reward_learns_terminal_failures_at_once():
    q, nxt = torch.tensor([0.6, 0.6, 0.6, 0.6]), torch.tensor([0.8, 0.8, 0.8, 0.8])
    # a mine (terminal 0), a timeout-like non-terminal 0, a success (terminal 1), a terminal 0.7
    r = torch.tensor([0.0, 0.0, 1.0, 0.7])
    term = torch.tensor([True, False, True, True])
    paper, _, _ = agent().td_target(q, r, nxt, term)
    # eq. (8): .6 + .5 * (r + .95 * .8 [non-terminal only] - .6) * .4
    assert paper.tolist() == pytest.approx([0.48, 0.6 + 0.5 * (0.76 - 0.6) * 0.4, 0.68, 0.62])
    fail, err, clipped = agent(failure_target="reward").td_target(q, r, nxt, term)
    # terminal and r below the eq. (8) target: Q_new = r; everything else unchanged (a success
    # is never written as Q = 1, the fixed point of eq. 8)
    assert fail.tolist() == pytest.approx([0.0, paper[1].item(), 0.68, 0.62])
    assert err.tolist() == pytest.approx([-0.6, 0.16, 0.4, 0.1]) and not clipped.any()
    a = agent(failure_target="reward", reward_learning="overwrite", rho=(0.5, 0.2, 0.8), alpha=(1.0, 1.0, 1.0), tie_break="index")
    near = torch.tensor([[0.1, 0.25, 1.0]])
    one, yes = torch.tensor([1]), torch.tensor([True])
    a.update(S, one, torch.tensor([1.0]), S2, yes)  # a node at S with Q .5
    a.update(near, one, torch.tensor([1.0]), S2, yes)  # the same node grows to a box over S and near, Q .625
    assert int(a.num_nodes) == 1 and a.q_values(S.unsqueeze(0))[0, 0, 1].item() == pytest.approx(0.625)
    u = a.update(S, one, torch.tensor([0.0]), S2, yes)
    # reward match of (0, 1) with the box's (.625, .375) is .375 < rho_r .8: the failure gets a node
    # of its own at S, which wins the choice there (|w| = 3 against the box's 2.9) and reads 0
    assert u.target.item() == 0.0 and u.learn.created.item() and int(a.num_nodes) == 2
    assert a.q_values(S.unsqueeze(0))[0, 0, 1].item() == 0.0
    assert a.q_values(near.unsqueeze(0))[0, 0, 1].item() == pytest.approx(0.625)
    with pytest.raises(ValueError, match="failure_target must be 'td' or 'reward'"):
        TDFalconConfig(failure_target="mine")


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_all_zero_uncoded_state_group_matches_instead_of_growing(backend):
    # an uncoded group that reads all zero (agent sonars seeing no agent) has |x| = 0: it matches
    # every node (FusionART._channel_match); it used to be 0/0 = nan in update, failing every
    # node, so each presentation made a new node
    a = TDFalcon(3, 4, TDFalconConfig(state_groups=[2, 1], backend=backend), state_complement_mask=[True, True, False], seed=0)
    s = torch.tensor([[0.3, 0.6, 0.0]])
    for _ in range(3):
        u = a.update(s, torch.tensor([1]), torch.tensor([1.0]), S2, torch.tensor([True]))
    assert int(a.num_nodes) == 1 and not u.learn.created.item()
    art = a.art
    assert int(art.learn([s[:, :2], s[:, 2:], torch.eye(4)[[1]], torch.tensor([[0.9, 0.1]])]).winner) == 0


def test_uncommitted_q_is_initial_q():
    assert agent().q_values(S.unsqueeze(0)).tolist() == [[[0.0] * 4]]
    assert agent(initial_q=0.3).q_values(S.unsqueeze(0))[0, 0].tolist() == pytest.approx([0.3] * 4)


def test_update_learns_state_action_reward_and_reads_q_back():
    a = agent(td_rule="bounded_q")
    # Q(s, 2) = 0 (uncommitted); terminal reward 1: Q_new = 0 + .5 * 1 * (1 - 0) = .5 (eq. 8)
    u = a.update(S, torch.tensor([2]), torch.tensor([1.0]), S2, torch.tensor([True]))
    assert u.q.item() == 0.0 and u.target.item() == pytest.approx(0.5) and u.learn.created.item()
    node = a.art.weight[0, 0]
    assert node.tolist() == pytest.approx([0.0, 0.25, 1.0, 1.0, 0.75, 0.0, 0, 0, 1, 0, 0.5, 0.5])
    assert a.q_values(S.unsqueeze(0))[0, 0, 2].item() == pytest.approx(0.5)
    # again: Q_new = .5 + .5 * .5 * .5 = .625; reward match 1 - |.625 - .5| passes rho .5, so the
    # node learns (.625, .375) ^ (.5, .5) = (.5, .375): the paper's readout (lower edge) stays .5
    u = a.update(S, torch.tensor([2]), torch.tensor([1.0]), S2, torch.tensor([True]))
    assert u.target.item() == pytest.approx(0.625) and not u.learn.created.item()
    assert a.art.weight[0, 0, -2:].tolist() == pytest.approx([0.5, 0.375])
    assert a.q_values(S.unsqueeze(0))[0, 0, 2].item() == pytest.approx(0.5)


def test_reward_readout_variants():
    mid = agent(q_readout="midpoint")
    over = agent(reward_learning="overwrite")
    for a in (mid, over):
        for _ in range(2):
            a.update(S, torch.tensor([2]), torch.tensor([1.0]), S2, torch.tensor([True]))
    assert mid.q_values(S.unsqueeze(0))[0, 0, 2].item() == pytest.approx((0.5 + 1 - 0.375) / 2)
    assert over.q_values(S.unsqueeze(0))[0, 0, 2].item() == pytest.approx(0.625)


def _insert(a, state, action, q):
    a.art.insert_nodes([state.unsqueeze(1), torch.eye(a.n_actions)[action].reshape(1, 1, -1), torch.tensor([[[q, 1 - q]]])])


def test_next_max_honours_the_next_action_mask():
    a = agent(td_rule="q_learning", td_alpha=1.0, rho=(0.99, 0.2, 0.5), predict_vigilance="action")
    _insert(a, S2, 0, 0.8)
    _insert(a, S2, 1, 0.4)
    mask = torch.tensor([[False, True, True, True]])
    u = a.update(S, torch.tensor([3]), torch.tensor([0.0]), S2, torch.tensor([False]), next_action_mask=mask)
    assert u.target.item() == pytest.approx(0.95 * 0.4)  # max over feasible next actions only
    b = agent(td_rule="q_learning", td_alpha=1.0, rho=(0.99, 0.2, 0.5), predict_vigilance="action")
    _insert(b, S2, 0, 0.8)
    u = b.update(S, torch.tensor([3]), torch.tensor([0.0]), S2, torch.tensor([False]))
    assert u.target.item() == pytest.approx(0.95 * 0.8)


def test_sarsa_uses_the_next_action():
    a = agent(td_rule="sarsa", td_alpha=1.0, rho=(0.99, 0.2, 0.5))
    _insert(a, S2, 0, 0.8)
    _insert(a, S2, 1, 0.4)
    u = a.update(S, torch.tensor([3]), torch.tensor([0.0]), S2, torch.tensor([False]), next_action=torch.tensor([1]))
    assert u.target.item() == pytest.approx(0.95 * 0.4)
    with pytest.raises(ValueError, match="needs next_action"):
        a.update(S, torch.tensor([3]), torch.tensor([0.0]), S2, torch.tensor([False]))


def test_predict_vigilance_keeps_other_actions_nodes_from_answering():
    # Paper-literal predict: with only an action-0 node, Q(s, 1) is read from it when its state
    # term beats the uncommitted node. predict_vigilance="action" makes it fall back to initial_q.
    lit, vig = agent(), agent(predict_vigilance="action")
    for a in (lit, vig):
        _insert(a, S, 0, 0.7)
    assert lit.q_values(S.unsqueeze(0))[0, 0].tolist() == pytest.approx([0.7] * 4)
    assert vig.q_values(S.unsqueeze(0))[0, 0].tolist() == pytest.approx([0.7, 0.0, 0.0, 0.0])


def test_independent_networks_have_independent_q():
    a = TDFalcon(3, 4, TDFalconConfig(), n_networks=2, seed=0)
    states = torch.stack([S[0], S2[0]])
    a.update(states, torch.tensor([1, 2]), torch.tensor([1.0, 1.0]), states, torch.tensor([True, True]),
             active=torch.tensor([True, False]))
    q = a.q_values(states.unsqueeze(1))[:, 0]
    assert a.num_nodes.tolist() == [1, 0]
    assert q[0, 1].item() == pytest.approx(0.5) and q[1].tolist() == [0.0] * 4


def test_epsilon_schedules():
    lin = EpsilonConfig()
    assert lin.value(0) == 0.6 and lin.value(100) == pytest.approx(0.4) and lin.value(1000) == 0.0
    assert EpsilonConfig(floor=0.05).value(1000) == 0.05
    assert EpsilonConfig(schedule="exponential", decay=0.01).value(100) == pytest.approx(0.6 * 0.99**100)
    assert EpsilonConfig(schedule="constant").value(500) == 0.6
    with pytest.raises(ValueError, match="floor"):
        EpsilonConfig(initial=0.1, floor=0.2)


def test_greedy_ties_are_uniform_not_first_action():
    g = torch.Generator().manual_seed(0)
    q = torch.zeros(4000, 5)
    counts = torch.bincount(masked_argmax(q, None, g), minlength=5).double() / 4000
    assert counts.min() > 0.16 and counts.max() < 0.24  # uniform 0.2 each (5 sigma ~ 0.03)


def test_epsilon_greedy_respects_mask_and_rate():
    g = torch.Generator().manual_seed(1)
    q = torch.tensor([[0.9, 0.1, 0.5, 0.2, 0.3]]).expand(6000, 5)
    mask = torch.tensor([[False, True, True, True, False]]).expand(6000, 5)
    act, explored = epsilon_greedy(q, 0.3, mask, g)
    assert set(act.unique().tolist()) <= {1, 2, 3}
    assert abs(explored.double().mean().item() - 0.3) < 0.03
    # greedy share: 1 - eps + eps / |A(s)| (paper 3.1)
    assert abs((act == 2).double().mean().item() - (0.7 + 0.3 / 3)) < 0.03
    greedy, _ = epsilon_greedy(q, 0.0, mask, g)
    assert bool((greedy == 2).all())


def test_direct_code_access_reads_the_action_of_the_best_node():
    a = agent(action_selection="direct_access", rho=(0.9, 0.2, 0.5))
    _insert(a, S, 3, 0.9)
    _insert(a, S, 1, 0.2)  # fails the reward vigilance with R = (1, 0): match .2 < .5
    assert a.direct_access(S).tolist() == [3]
    mask = torch.tensor([[True, True, True, False]])
    picked = {a.direct_access(S, mask).item() for _ in range(30)}
    assert 3 not in picked and picked <= {0, 1, 2}  # infeasible read -> random feasible action
    action, q = a.act(S, epsilon=0.0)
    assert action.tolist() == [3] and q.shape == (1, 4)


def _corridor_success(cfg, length=6, trials=150, seed=0):
    """1-D corridor, start at 0, goal at the right end, delayed reward 1, 2*length steps."""
    a = TDFalcon(length, 2, cfg, seed=seed)
    eps = EpsilonConfig(initial=0.5, decay=0.005)
    eye = torch.eye(length)
    wins = []
    for trial in range(trials):
        pos, won = 0, False
        for _ in range(2 * length):
            s = eye[pos].unsqueeze(0)
            action, _ = a.act(s, eps.value(trial))
            nxt = min(length - 1, max(0, pos + (1 if action.item() == 1 else -1)))
            done = nxt == length - 1
            a.update(s, action, torch.tensor([float(done)]), eye[nxt].unsqueeze(0), torch.tensor([done]))
            pos = nxt
            if done:
                won = True
                break
        wins.append(won)
    return sum(wins[-50:]) / 50


@pytest.mark.parametrize("rule", ["bounded_q", "q_learning"])
def test_learns_a_delayed_reward_corridor(rule):
    # Paper parameters except: state vigilance .95 (one-hot positions must not merge), the
    # reward template overwritten, and predict-mode action vigilance (see docs/architecture.md).
    cfg = TDFalconConfig(td_rule=rule, rho=(0.95, 0.2, 0.5), reward_learning="overwrite", predict_vigilance="action")
    assert _corridor_success(cfg) >= 0.9


def test_update_with_q_from_acting_equals_recomputing():
    a, b = agent(rho=(0.9, 0.2, 0.5)), agent(rho=(0.9, 0.2, 0.5))
    g = torch.Generator().manual_seed(3)
    for _ in range(30):
        s, s2 = torch.rand(1, 3, generator=g), torch.rand(1, 3, generator=g)
        act = torch.randint(0, 4, (1,), generator=g)
        r = torch.rand(1, generator=g)
        q = a.q_values(s.unsqueeze(0))[:, 0]
        ua = a.update(s, act, r, s2, torch.tensor([False]), q_values=q)
        ub = b.update(s, act, r, s2, torch.tensor([False]))
        assert torch.equal(ua.target, ub.target)
    assert torch.equal(a.art.weight, b.art.weight)


def test_state_groups_give_each_part_its_own_vigilance():
    # State = (part A: 2 dims, part B: 1 dim), complement-coded. Learned (.5, .5 | 0), then
    # (.5, .5 | 1): one state channel with rho .6 merges them (match 2 / 3 >= .6); split with
    # rho_B = .9, part B's match is 0 / 1 < .9: a second node.
    first, second = torch.tensor([[0.5, 0.5, 0.0]]), torch.tensor([[0.5, 0.5, 1.0]])
    one = agent(rho=(0.6, 0.2, 0.0))
    split = agent(rho=(0.6, 0.2, 0.0), state_groups=[2, 1], state_rho=[0.6, 0.9])
    for a in (one, split):
        for s in (first, second):
            a.update(s, torch.tensor([1]), torch.tensor([1.0]), s, torch.tensor([True]))
    assert one.num_nodes.tolist() == [1] and split.num_nodes.tolist() == [2]
    assert split.art.channel_names[:2] == ["state0", "state1"]
    assert split.art.gamma[:2] == (0.25, 0.25)  # the state's gamma .5 shared by its groups
    with pytest.raises(ValueError, match=r"state_groups \[2, 2\] sum to 4, but the state has 3 dims"):
        TDFalcon(3, 4, TDFalconConfig(state_groups=[2, 2]))
    with pytest.raises(ValueError, match=r"state_rho needs one vigilance per state group \(2\)"):
        TDFalconConfig(state_groups=[2, 1], state_rho=[0.5])


def test_one_state_group_equals_no_split():
    a, b = agent(rho=(0.8, 0.2, 0.5)), agent(rho=(0.8, 0.2, 0.5), state_groups=[3])
    g = torch.Generator().manual_seed(5)
    for _ in range(25):
        s, s2 = torch.rand(1, 3, generator=g), torch.rand(1, 3, generator=g)
        act, r = torch.randint(0, 4, (1,), generator=g), torch.rand(1, generator=g)
        a.update(s, act, r, s2, torch.tensor([False]))
        b.update(s, act, r, s2, torch.tensor([False]))
    assert torch.equal(a.art.weight, b.art.weight)


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_frozen_networks_learn_nothing_on_either_backend(backend: str) -> None:
    if backend == "numba":
        pytest.importorskip("numba")
    net = TDFalcon(4, 3, TDFalconConfig(backend=backend), n_networks=3, seed=0)
    g = torch.Generator().manual_seed(1)

    def step(active=None):
        s, s2 = torch.rand(3, 4, generator=g), torch.rand(3, 4, generator=g)
        return net.update(s, torch.tensor([0, 1, 2]), torch.rand(3, generator=g), s2, torch.zeros(3, dtype=torch.bool), active=active)

    step()
    net.freeze_networks([False, True, False])
    assert net.frozen_networks == (False, True, False)
    w1, n1 = net.art.weight[1].clone(), int(net.num_nodes[1])
    w0 = net.art.weight[0].clone()
    for _ in range(5):
        out = step()
        assert not bool(out.learn.learned[1]) and bool(out.learn.learned[0])
    out = step(active=torch.tensor([False, True, True]))  # the caller's mask is kept: network 0 skips too
    assert out.learn.learned.tolist() == [False, False, True]
    seq = net.update_sequence(torch.rand(3, 2, 4, generator=g), torch.zeros(3, 2, dtype=torch.long), torch.rand(3, 2, generator=g),
                              torch.rand(3, 2, 4, generator=g), torch.zeros(3, 2, dtype=torch.bool))
    assert not bool(seq.learn.learned[1].any())
    assert torch.equal(net.art.weight[1], w1) and int(net.num_nodes[1]) == n1
    assert not torch.equal(net.art.weight[0], w0)  # the others learned
    net.freeze_networks(None)
    assert step().learn.learned.tolist() == [True, True, True]
    with pytest.raises(ValueError, match="expected 3 bools"):
        net.freeze_networks([True, False])


@pytest.mark.parametrize("backend", ["torch", "numba"])
@pytest.mark.parametrize("vigilance", ["none", "action"])
def test_no_action_channel_in_the_choice_still_gives_one_q_per_action(backend, vigilance):
    # gamma_a = 0 (issue 27, bug B): eq. (1) sums the state and reward terms only, so every action
    # picks the same winner; the torch path returned [N, 1] and then refused masks and actions > 0
    a = TDFalcon(3, 4, TDFalconConfig(gamma=(0.5, 0.0, 0.5), predict_vigilance=vigilance, backend=backend), seed=0)
    assert a.q_values(S.unsqueeze(0)).tolist() == [[[0.0] * 4]]  # the uncommitted node: initial_q
    # Q(s, 2) = 0; terminal reward 1: Q_new = 0 + .5 * 1 * (1 - 0) = .5 (eq. 8), a node at (S, 2)
    u = a.update(S, torch.tensor([2]), torch.tensor([1.0]), S2, torch.tensor([True]))
    assert u.target.item() == pytest.approx(0.5) and u.learn.created.item()
    # the node wins for every action (state and reward terms .5 * 3 / 3.001 + .5 * 1 / 1.001 beat
    # the uncommitted node's .5 * 3 / 6.001 + .5 * 2 / 2.001); action vigilance then drops it
    # for the actions other than 2 (match 0 < rho_a .2)
    want = [0.5] * 4 if vigilance == "none" else [0.0, 0.0, 0.5, 0.0]
    assert a.q_values(S.unsqueeze(0))[0, 0].tolist() == pytest.approx(want)
    mask = torch.tensor([[False, False, False, True]])
    action, q = a.act(S, 0.0, mask)
    assert action.tolist() == [3] and q.shape == (1, 4)
    u = a.update(S, torch.tensor([3]), torch.tensor([0.0]), S2, torch.tensor([True]), q_values=q)
    assert u.q.item() == pytest.approx(want[3])
