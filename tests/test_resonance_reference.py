"""The vectorized resonance search against a slow, obviously-correct sequential reference.

The reference follows the paper's text (2.2) literally: compute T_j for every node (and the
uncommitted node), repeatedly take the highest not-yet-reset node (ties: lowest index),
check vigilance on every channel, reset on failure (raising the state vigilance when match
tracking is on), learn with eq. (5) on resonance. Values are drawn on a grid of 1/8 and
computed in float64 so every sum is exact and ties are real ties.
"""

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_falcon import FusionART

DIMS = [3, 2, 2]


def encode(x, complement):
    return x + [1.0 - v for v in x] if complement else list(x)


class SequentialFusionART:
    def __init__(self, alpha, beta, gamma, rho, complement, match_tracking, eps, learning):
        self.alpha, self.beta, self.gamma, self.rho = alpha, beta, gamma, rho
        self.complement, self.match_tracking, self.eps, self.learning = complement, match_tracking, eps, learning
        self.nodes = []  # list of per-channel lists of floats

    def learn(self, raw):
        x = [encode(list(r), c) for r, c in zip(raw, self.complement, strict=True)]
        k = len(x)

        def overlap(a, b):
            return sum(min(p, q) for p, q in zip(a, b, strict=True))

        def choice(node):
            return sum(self.gamma[c] * overlap(x[c], node[c]) / (self.alpha[c] + sum(node[c])) for c in range(k))

        uncommitted = [[1.0] * len(x[c]) for c in range(k)]
        candidates = [*self.nodes, uncommitted]
        t = [choice(n) for n in candidates]
        reset = set()
        vigilance = list(self.rho)
        while True:
            j = max((i for i in range(len(candidates)) if i not in reset), key=lambda i: (t[i], -i))
            if j == len(self.nodes):  # the uncommitted node always resonates: commit the input
                self.nodes.append([list(v) for v in x])
                return j, len(reset)
            node = candidates[j]
            match = [overlap(x[c], node[c]) / sum(x[c]) if sum(x[c]) > 0 else 1.0 for c in range(k)]
            if all(match[c] >= vigilance[c] for c in range(k)):
                for c in range(k):
                    beta = self.beta[c]
                    new = [
                        (1 - beta) * w + beta * (min(v, w) if self.learning[c] == "fuzzy_and" else v)
                        for v, w in zip(x[c], node[c], strict=True)
                    ]
                    node[c] = new
                return j, len(reset)
            reset.add(j)
            if self.match_tracking:
                vigilance[0] = max(vigilance[0], match[0] + self.eps)


grid = st.integers(0, 8).map(lambda i: i / 8)
sample = st.tuples(*(st.lists(grid, min_size=d, max_size=d) for d in DIMS))
params = st.fixed_dictionaries(
    {
        "rho": st.tuples(*(st.sampled_from([0.0, 0.25, 0.5, 0.75, 0.875, 1.0]) for _ in DIMS)),
        "gamma": st.sampled_from([(0.5, 0.5, 0.0), (1.0, 0.0, 0.0), (0.25, 0.25, 0.5), (0.375, 0.375, 0.25)]),
        "alpha": st.sampled_from([(0.001,) * 3, (0.125, 0.5, 0.25)]),
        "beta": st.sampled_from([(1.0, 1.0, 1.0), (0.5, 1.0, 0.5)]),
        "complement": st.tuples(st.booleans(), st.booleans(), st.just(False)),
        "match_tracking": st.booleans(),
        "learning": st.sampled_from([("fuzzy_and",) * 3, ("fuzzy_and", "fuzzy_and", "average")]),
    }
)


@settings(max_examples=120, deadline=None)
@given(p=params, stream=st.lists(sample, min_size=1, max_size=25))
def test_vectorized_search_equals_sequential_reference(p, stream):
    eps = 0.125
    net = FusionART(
        DIMS, alpha=p["alpha"], beta=p["beta"], gamma=p["gamma"], rho=p["rho"], complement=list(p["complement"]),
        learning=list(p["learning"]), match_tracking=p["match_tracking"], match_tracking_eps=eps,
        tie_break="index", initial_capacity=2, dtype=torch.float64,
    )
    ref = SequentialFusionART(
        p["alpha"], p["beta"], p["gamma"], p["rho"], p["complement"], p["match_tracking"], eps, p["learning"]
    )
    for raw in stream:
        before = len(ref.nodes)
        want_winner, want_resets = ref.learn(raw)
        got = net.learn([torch.tensor([r], dtype=torch.float64) for r in raw])
        assert got.winner.item() == want_winner
        assert got.resets.item() == want_resets
        assert got.created.item() == (len(ref.nodes) > before)
    assert net.num_nodes.item() == len(ref.nodes)
    for c, weights in enumerate(net.committed_weights()):
        assert weights.tolist() == [node[c] for node in ref.nodes]


@settings(max_examples=40, deadline=None)
@given(rho=st.sampled_from([0.0, 0.5, 1.0]), stream=st.lists(sample, min_size=2, max_size=20))
def test_vigilance_extremes_node_counts(rho, stream):
    """rho = 1 commits every distinct input; rho = 0 with gamma on the state only never resets."""
    net = FusionART(DIMS, rho=rho, gamma=(1.0, 0.0, 0.0), complement=True, tie_break="index", dtype=torch.float64)
    results = [net.learn([torch.tensor([r], dtype=torch.float64) for r in raw]) for raw in stream]
    distinct = {tuple(v for r in raw for v in r) for raw in stream}
    if rho == 1.0:
        assert net.num_nodes.item() == len(distinct)
    if rho == 0.0:
        assert all(r.resets.item() == 0 for r in results)
