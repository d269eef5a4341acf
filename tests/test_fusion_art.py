"""FusionART equations (1)-(5) against values computed by hand, buffer growth, persistence."""

import pytest
import torch

from torchrl_falcon import CapacityError, FusionART

D = torch.float64


def t(*rows):
    """A [N=1, M, d] (or [1, d] for one row) float64 tensor."""
    x = torch.tensor(rows, dtype=D)
    return x.unsqueeze(0) if len(rows) > 1 else x


def two_node_net(**kw):
    """Nodes w1 = ([.5, .5], [1, 0]) and w2 = ([.2, .9], [0, 1]); alpha (.1, .2), gamma (.6, .4)."""
    params = dict(alpha=(0.1, 0.2), gamma=(0.6, 0.4), rho=(0.0, 0.0), tie_break="index", dtype=D)
    params.update(kw)
    net = FusionART([2, 2], **params)
    net.insert_nodes([t([0.5, 0.5], [0.2, 0.9]), t([1.0, 0.0], [0.0, 1.0])])
    return net


X = [t([0.4, 0.8]), t([1.0, 0.0])]


def test_choice_eq1_by_hand():
    net = two_node_net()
    choice = net.choice(X)[0]
    t1 = 0.6 * (0.4 + 0.5) / (0.1 + 1.0) + 0.4 * 1.0 / (0.2 + 1.0)
    t2 = 0.6 * (0.2 + 0.8) / (0.1 + 1.1) + 0.4 * 0.0 / (0.2 + 1.0)
    tu = 0.6 * 1.2 / (0.1 + 2.0) + 0.4 * 1.0 / (0.2 + 2.0)  # uncommitted: |x| / (alpha + width)
    assert choice.tolist() == pytest.approx([t1, t2, tu], abs=1e-12)


def test_winner_and_readout_eq2_eq3():
    net = two_node_net()
    p = net.predict(X)
    assert p.winner.tolist() == [0] and p.committed.tolist() == [True]
    assert p.readout[0][0].tolist() == pytest.approx([0.4, 0.5])  # x ^ w1
    assert p.readout[1][0].tolist() == pytest.approx([1.0, 0.0])


def test_unpresented_channel_reads_out_the_template():
    # Channel 1 not presented -> N = (1, 1): |N ^ w| = |w|, so node 2 now wins (0.5 + 0.4/1.2)
    net = two_node_net()
    p = net.predict([X[0], None])
    assert p.winner.tolist() == [1]
    assert p.choice.item() == pytest.approx(0.5 + 0.4 / 1.2)
    assert p.readout[1][0].tolist() == [0.0, 1.0]  # N ^ w2 = w2


def test_uncommitted_node_competes_in_predict():
    # x = ((1, 0), (0, 1)): T1 = .6*.5/1.1 = .2727, T2 = .6*.2/1.2 + .4*1/1.2 = .4333,
    # uncommitted .6*1/2.1 + .4*1/2.2 = .4675 wins, and its readout is x itself (x ^ 1).
    net = two_node_net()
    p = net.predict([t([1.0, 0.0]), t([0.0, 1.0])])
    assert p.committed.tolist() == [False] and p.winner.tolist() == [2]
    assert p.choice.item() == pytest.approx(0.6 / 2.1 + 0.4 / 2.2)
    assert p.readout[0][0].tolist() == [1.0, 0.0]


def test_vigilance_reset_eq4_commits_new_node():
    net = two_node_net(rho=(0.95, 0.0))
    # node 1 has the highest T but match (0.4 + 0.5) / 1.2 = 0.75 < 0.95: reset; the uncommitted
    # node (T = 0.5247) comes before node 2 (T = 0.5), so a new node commits the input.
    res = net.learn(X)
    assert res.created.tolist() == [True] and res.winner.tolist() == [2] and res.resets.tolist() == [1]
    assert net.num_nodes.tolist() == [3]
    assert net.weight[0, 2].tolist() == pytest.approx([0.4, 0.8, 1.0, 0.0])


def test_resonance_and_learning_eq5_fast_and_slow():
    net = two_node_net(rho=(0.7, 0.0))  # node 1's match 0.75 passes
    res = net.learn(X)
    assert res.winner.tolist() == [0] and not bool(res.created)
    assert net.weight[0, 0].tolist() == pytest.approx([0.4, 0.5, 1.0, 0.0])  # beta = 1: x ^ w
    assert net.weight_norm[0, 0].tolist() == pytest.approx([0.9, 1.0])  # cached norms follow
    slow = two_node_net(rho=(0.7, 0.0), beta=(0.5, 1.0))
    slow.learn(X)
    assert slow.weight[0, 0, :2].tolist() == pytest.approx([0.45, 0.5])  # .5 * .5 + .5 * .4


def test_average_learning_rule_overwrites_with_beta_one():
    net = two_node_net(rho=(0.7, 0.0), learning=("fuzzy_and", "average"))
    # T2 = .5 + .4 * .75 / 1.2 beats T1 = .4909 + .4 * .25 / 1.2; node 2 passes (match 1/1.2)
    res = net.learn([X[0], t([0.25, 0.75])])
    assert res.winner.tolist() == [1]
    assert net.weight[0, 1].tolist() == pytest.approx([0.2, 0.8, 0.25, 0.75])  # fuzzy AND, then overwrite


def test_match_tracking_raises_state_vigilance_by_hand():
    # gamma (1, 0): choice from channel 0 only. Nodes A = ([.5,.5], [0,1]), B = ([.3,.6], [1,0]).
    # Input ([.4,.8], [0,1]): T_B = .9/1.0 > T_A = .9/1.1. B passes channel 0 (match .75) but fails
    # the label (0 < .5): reset. Without match tracking A (match .75 >= .5, label 1) resonates;
    # with it, vigilance becomes .75 + .01 > A's .75, so A is reset and a new node commits.
    def net(mt):
        n = FusionART([2, 2], alpha=0.1, gamma=(1.0, 0.0), rho=(0.5, 0.5), match_tracking=mt,
                      match_tracking_eps=0.01, tie_break="index", dtype=D)
        n.insert_nodes([t([0.5, 0.5], [0.3, 0.6]), t([0.0, 1.0], [1.0, 0.0])])
        return n

    x = [t([0.4, 0.8]), t([0.0, 1.0])]
    plain, tracked = net(False), net(True)
    assert plain.learn(x).winner.tolist() == [0]
    r = tracked.learn(x)
    assert r.winner.tolist() == [2] and r.created.tolist() == [True] and r.resets.tolist() == [2]


def test_complement_coding_per_dim():
    net = FusionART([3], complement=[[True, False, True]], rho=0.0, dtype=D)
    enc = net.encode(0, torch.tensor([[0.2, 0.4, 0.9]], dtype=D))
    assert enc[0].tolist() == pytest.approx([0.2, 0.4, 0.9, 0.8, 0.1])
    assert net.widths == (5,)


def test_random_tie_break_is_unbiased_and_index_is_first():
    # Nodes (.5,.3) and (.3,.5) tie exactly on input (.5,.5): same overlap .8 and norm .8.
    def make(tb, seed=0):
        n = FusionART([2], alpha=0.001, rho=0.0, tie_break=tb, seed=seed, dtype=D)
        n.insert_nodes([t([0.5, 0.3], [0.3, 0.5])])
        return n

    x = torch.full((1, 400, 2), 0.5, dtype=D)
    assert make("index").predict([x]).winner.unique().tolist() == [0]
    wins = make("random").predict([x]).winner
    share = (wins == 0).double().mean().item()
    assert 0.4 < share < 0.6, share  # binomial(400, .5): 5 sigma is +-0.125
    # the search breaks ties randomly too (both nodes pass with rho = 0)
    winners = {make("random", seed=s).learn([torch.full((1, 2), 0.5, dtype=D)]).winner.item() for s in range(20)}
    assert winners == {0, 1}


def test_batched_predict_matches_single_queries():
    torch.manual_seed(0)
    net = FusionART([4, 3], complement=True, rho=0.0, tie_break="index", dtype=D)
    net.insert_nodes([torch.rand(1, 30, 4, dtype=D), torch.rand(1, 30, 3, dtype=D)])
    q = [torch.rand(1, 5, 7, 4, dtype=D), torch.rand(1, 5, 7, 3, dtype=D)]
    batched = net.predict(q).winner
    single = torch.tensor([[net.predict([q[0][:, i, j], q[1][:, i, j]]).winner.item() for j in range(7)] for i in range(5)])
    assert torch.equal(batched[0], single)


def test_independent_networks_learn_like_separate_modules():
    torch.manual_seed(1)
    kw = dict(alpha=0.01, gamma=(0.5, 0.5), rho=(0.8, 0.5), complement=True, tie_break="index", dtype=D)
    multi = FusionART([3, 2], n_networks=3, **kw)
    singles = [FusionART([3, 2], **kw) for _ in range(3)]
    stream = [torch.rand(3, 40, 3, dtype=D), torch.rand(3, 40, 2, dtype=D)]
    active = torch.rand(3, 40) < 0.8
    multi.learn_sequence(stream, active)
    for n, single in enumerate(singles):
        single.learn_sequence([stream[0][n : n + 1], stream[1][n : n + 1]], active[n : n + 1])
        assert multi.num_nodes[n] == single.num_nodes[0]
        for a, b in zip(multi.committed_weights(n), single.committed_weights(0), strict=True):
            assert torch.equal(a, b)


def test_buffer_grows_by_doubling_and_keeps_nodes():
    net = FusionART([2], rho=1.0, initial_capacity=2, dtype=D)
    seen = []
    for i in range(21):
        x = torch.tensor([[i / 20, 1 - i / 20]], dtype=D)
        net.learn([x])
        seen.append(x[0])
        assert net.capacity == max(2, 1 << (len(seen) - 1).bit_length())
    assert net.num_nodes.item() == 21 and net.capacity == 32
    assert torch.equal(net.committed_weights()[0], torch.stack(seen))
    assert bool((net.weight[0, 21:] == 1).all())  # spare rows stay uncommitted (all ones)


def test_max_nodes_error_and_freeze():
    net = FusionART([2], rho=1.0, max_nodes=2, dtype=D)
    for v in (0.1, 0.5):
        net.learn([torch.tensor([[v, v]], dtype=D)])
    with pytest.raises(CapacityError, match="max_nodes=2"):
        net.learn([torch.tensor([[0.9, 0.9]], dtype=D)])
    frozen = FusionART([2], rho=1.0, max_nodes=1, capacity_policy="freeze", dtype=D)
    frozen.learn([torch.tensor([[0.1, 0.1]], dtype=D)])
    r = frozen.learn([torch.tensor([[0.9, 0.9]], dtype=D)])
    assert r.learned.tolist() == [False] and frozen.num_nodes.item() == 1
    assert frozen.weight[0, 0].tolist() == pytest.approx([0.1, 0.1])


@pytest.mark.parametrize("nodes", [1, 3, 5000])
def test_state_dict_round_trip(nodes, tmp_path):
    torch.manual_seed(nodes)
    kw = dict(alpha=0.01, rho=(0.5, 0.2), complement=[True, False], n_networks=2, initial_capacity=4)
    net = FusionART([6, 5], **kw)
    net.insert_nodes([torch.rand(2, nodes, 6), torch.rand(2, nodes, 5)])
    net.learn([torch.rand(2, 6), torch.rand(2, 5)], active=torch.tensor([True, False]))
    path = tmp_path / "net.pt"
    torch.save(net.state_dict(), path)
    fresh = FusionART([6, 5], **kw)
    fresh.load_state_dict(torch.load(path, weights_only=False))
    assert torch.equal(fresh.num_nodes, net.num_nodes)
    for n in range(2):
        for a, b in zip(fresh.committed_weights(n), net.committed_weights(n), strict=True):
            assert torch.equal(a, b)
    q = [torch.rand(2, 9, 6), torch.rand(2, 9, 5)]
    assert torch.equal(fresh.predict(q).winner, net.predict(q).winner)
    fresh.learn(q and [q[0][:, 0], q[1][:, 0]])  # still grows after loading
    assert fresh.num_nodes.sum() >= net.num_nodes.sum()


def test_load_rejects_other_configuration_and_corrupt_weights():
    net = FusionART([3, 2])
    net.insert_nodes([torch.rand(1, 4, 3), torch.rand(1, 4, 2)])
    with pytest.raises(ValueError, match="another configuration"):
        FusionART([4, 2]).load_state_dict(net.state_dict())
    bad = net.state_dict()
    bad["weight"] = bad["weight"].clone()
    bad["weight"][0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="corrupt checkpoint"):
        FusionART([3, 2]).load_state_dict(bad)
    bad = net.state_dict()
    bad["num_nodes"] = torch.tensor([99])
    with pytest.raises(ValueError, match="inconsistent"):
        FusionART([3, 2]).load_state_dict(bad)
