"""The fast paths of FusionART / TDFalcon against the plain implementation they replaced.

``PlainFusionART`` and ``PlainTDFalcon`` override the fast methods with the straightforward
code (full broadcast min-sum per call, a cat for the uncommitted column, ``num_nodes.max()``
read every call, the one-hot actions re-encoded and scanned every call, the sorting
resonance search, no caches). Both sides run the same random streams from the same seeds;
everything observable must be bitwise equal: actions, Q, TD targets, winners, resets,
weights, norms, node counts and the generator state (the random stream), in float32 and in
float64 on a 1/8 grid, where exact ties between nodes are common.
"""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict

from torchrl_falcon import FusionART, TDFalcon, TDFalconConfig
from torchrl_falcon.exploration import check_action_mask, epsilon_greedy
from torchrl_falcon.fusion_art import CapacityError, LearnResult
from torchrl_falcon.validation import check_unit_tensor


class PlainFusionART(FusionART):
    """The original eager implementation (no chunking, no caches, sorting search)."""

    def channel_overlap(self, k, xk, n_cols=None):
        j = int(self.num_nodes.max()) if n_cols is None else n_cols
        n, *batch, w = xk.shape
        flat = xk.reshape(n, -1, w)
        wk = self.weight[:, :j, self.slices[k]]
        overlap = torch.minimum(flat.unsqueeze(2), wk.unsqueeze(1)).sum(-1)
        uncommitted = flat.sum(-1, keepdim=True)
        return torch.cat([overlap, uncommitted], dim=-1).reshape(n, *batch, j + 1)

    def choice_from_overlaps(self, overlaps, gamma=None, n_cols=None):
        gamma = self.gamma if gamma is None else gamma
        j = int(self.num_nodes.max()) if n_cols is None else n_cols
        norms = self.node_norms(j)
        t = None
        for k, ok in enumerate(overlaps):
            if gamma[k] == 0.0:
                continue
            denom = (self.alpha[k] + norms[..., k]).reshape(self.n_networks, *([1] * (ok.dim() - 2)), j + 1)
            term = gamma[k] * ok / denom
            t = term if t is None else t + term
        valid = self.valid_columns(j).reshape(self.n_networks, *([1] * (t.dim() - 2)), j + 1)
        return t.masked_fill(~valid, float("-inf"))

    def argmax_ties(self, t):
        winner = t.argmax(-1)
        if self.tie_break == "index":
            return winner
        is_max = t == t.max(-1, keepdim=True).values
        tied = is_max.sum(-1) > 1
        if not bool(tied.any()):
            return winner
        keys = torch.rand(t.shape, generator=self.generator).to(t.device)
        random_winner = keys.masked_fill(~is_max, -1.0).argmax(-1)
        return torch.where(tied, random_winner, winner)

    def resonance_search(self, enc, rho=None):
        rho = self.rho if rho is None else rho
        j = int(self.num_nodes.max())
        overlaps = [self.channel_overlap(k, e, j) for k, e in enumerate(enc)]
        t = self.choice_from_overlaps(overlaps, n_cols=j)
        order = self._search_order(t)
        passes = torch.ones_like(t, dtype=torch.bool)
        for k, ok in enumerate(overlaps):
            norm_x = enc[k].sum(-1, keepdim=True)
            match = torch.where(norm_x > 0, ok / norm_x.clamp_min(torch.finfo(ok.dtype).tiny), torch.ones_like(ok))
            match = match.gather(-1, order)
            if self.match_tracking and k == self.match_tracking_channel:
                raised = torch.cummax(match + self.match_tracking_eps, dim=-1).values
                raised = torch.cat([torch.full_like(raised[..., :1], -1.0), raised[..., :-1]], dim=-1)
                passes &= match >= raised.clamp_min(rho[k])
            elif rho[k] > 0:
                passes &= match >= rho[k]
        sorted_t = t.gather(-1, order)
        passes &= sorted_t > float("-inf")
        passes |= order == j
        first = passes.to(torch.int8).argmax(-1)
        return order.gather(-1, first.unsqueeze(-1)).squeeze(-1), first, j

    @torch.no_grad()
    def learn(self, inputs, active=None):
        enc = self.encode_all(inputs)
        n = self.n_networks
        active = torch.ones(n, dtype=torch.bool) if active is None else active.to(torch.bool).reshape(n)
        winner, resets, j = self.resonance_search(enc)
        uncommitted = winner == j
        counts = self.num_nodes
        full = counts >= (self.max_nodes if self.max_nodes is not None else torch.iinfo(torch.long).max)
        blocked = uncommitted & active & full
        if bool(blocked.any()) and self.capacity_policy == "error":
            raise CapacityError("full")
        create = uncommitted & active & ~full
        learned = active & ~blocked
        if bool(create.any()):
            self.ensure_capacity(int((counts + create.long()).max()))
        row = torch.where(uncommitted, counts, winner)
        ar = torch.arange(n)
        x = torch.cat(enc, dim=-1)
        old = self.weight[ar, row.clamp_max(self.capacity - 1)]
        old = torch.where(uncommitted.unsqueeze(-1), torch.ones_like(old), old)
        beta = torch.where(uncommitted.unsqueeze(-1), torch.ones_like(self._beta_vec), self._beta_vec)
        target = torch.where(self._fuzzy_vec, torch.minimum(x, old), x)
        new = torch.where(beta == 1.0, target, old + beta * (target - old))  # eq. (5) without drift (issue 14)
        if bool(learned.any()):
            sel = learned.nonzero().flatten()
            self.weight[sel, row[sel]] = new[sel]
            norms = torch.stack([new[:, s].sum(-1) for s in self.slices], dim=-1)
            self.weight_norm[sel, row[sel]] = norms[sel]
        self.num_nodes += create.long()
        return LearnResult(
            winner=torch.where(learned, row, torch.full_like(row, -1)),
            created=create,
            learned=learned,
            resets=torch.where(learned, resets, torch.zeros_like(resets)),
        )


class PlainTDFalcon(TDFalcon):
    """The original TDFalcon.q_values / act / update on a PlainFusionART."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.art.__class__ = PlainFusionART

    @torch.no_grad()
    def q_values(self, state):
        art = self.art
        parts = torch.split(state, self.state_groups, dim=-1)
        enc = [art.encode(g, p) for g, p in enumerate(parts)]
        batch = enc[0].shape[1:-1]
        j = int(art.num_nodes.max())
        o_s = [art.channel_overlap(g, e, j).unsqueeze(-2) for g, e in enumerate(enc)]
        actions = art.encode(self.action_channel, self._eye.expand(self.n_networks, -1, -1))
        o_a = art.channel_overlap(self.action_channel, actions, j)
        o_a = o_a.reshape(self.n_networks, *([1] * len(batch)), self.n_actions, j + 1)
        ones_r = torch.ones(self.n_networks, 1, art.widths[self.reward_channel], dtype=enc[0].dtype)
        o_r = art.channel_overlap(self.reward_channel, ones_r, j)
        o_r = o_r.reshape(self.n_networks, *([1] * (len(batch) + 1)), j + 1)
        t = art.choice_from_overlaps([*o_s, o_a, o_r], n_cols=j)
        if self.config.predict_vigilance != "none":
            fails = o_a / float(actions[0, 0].sum()) < art.rho[self.action_channel]
            if self.config.predict_vigilance == "state_action":
                for g, (o, e) in enumerate(zip(o_s, enc, strict=True)):
                    fails = fails | (o / e.sum(-1, keepdim=True).unsqueeze(-1) < art.rho[g])
            fails[..., -1] = False
            t = t.masked_fill(fails, float("-inf"))
        winner = art.argmax_ties(t)
        q = self.node_q(j)
        return torch.gather(q, 1, winner.reshape(self.n_networks, -1)).reshape(winner.shape)

    @torch.no_grad()
    def act(self, state, epsilon=0.0, action_mask=None):
        q = self.q_values(state)
        mask = check_action_mask(action_mask, q.shape)
        action, _ = epsilon_greedy(q, epsilon, mask, self.generator, tie_break=self.config.tie_break)
        return action, q

    def learn_target(self, state, action, q_new, active=None):
        onehot = self._eye[action]
        reward = torch.stack([q_new, 1.0 - q_new], dim=-1)
        parts = torch.split(state, self.state_groups, dim=-1)
        return self.art.learn([*parts, onehot, reward.to(onehot.dtype)], active)

    @torch.no_grad()
    def update(self, state, action, reward, next_state, terminated, next_action_mask=None, next_action=None, active=None, q_values=None):
        n = self.n_networks
        action = action.long()
        reward = reward.reshape(n).to(self.art.weight.dtype)
        check_unit_tensor("reward", reward)
        terminated = terminated.reshape(n).bool()
        if q_values is None:
            q_all = self.q_values(state.reshape(n, 1, -1)).squeeze(1)
        else:
            q_all = q_values.reshape(n, self.n_actions).to(self.art.weight.dtype)
        q = q_all.gather(-1, action.unsqueeze(-1)).squeeze(-1)
        q_next = self.q_values(next_state.reshape(n, 1, -1)).squeeze(1)
        if self.config.td_rule.endswith("sarsa"):
            next_value = q_next.gather(-1, next_action.long().unsqueeze(-1)).squeeze(-1)
        else:
            if next_action_mask is not None:
                next_action_mask = next_action_mask.reshape(n, self.n_actions).bool() | terminated.unsqueeze(-1)
                q_next = q_next.masked_fill(~next_action_mask, float("-inf"))
            next_value = q_next.amax(-1)
        q_new, td_error, _ = self.td_target(q, reward, next_value, terminated)
        result = self.learn_target(state, action, q_new, active)
        learned = result.learned
        return result, q, q_new, torch.where(learned, td_error, 0.0)


CONFIGS = {
    "paper": {},
    "groups_midpoint_overwrite": dict(state_groups=[2, 3], state_rho=[0.6, 0.4], q_readout="midpoint", reward_learning="overwrite"),
    "predict_action": dict(predict_vigilance="action", rho=(0.8, 0.2, 0.5)),
    "predict_state_action_complement": dict(predict_vigilance="state_action", action_complement=True, rho=(0.7, 0.5, 0.3)),
    "match_tracking_q": dict(match_tracking=True, td_rule="q_learning", rho=(0.7, 0.2, 0.5)),
    "index_ties_reward_gamma": dict(tie_break="index", gamma=(0.4, 0.4, 0.2)),
    "sarsa_high_rho": dict(td_rule="bounded_sarsa", rho=(0.95, 0.5, 0.5)),
    "small_capacity_freeze": dict(initial_capacity=1, max_nodes=24, capacity_policy="freeze", rho=(0.9, 0.2, 0.5)),
}
CONFIGS["paper_x3"] = CONFIGS["paper"]  # names ending in _x3: three networks in one module
CONFIGS["small_capacity_freeze_x3"] = CONFIGS["small_capacity_freeze"]

STATE_DIM, N_ACTIONS = 5, 4


def make_pair(cfg_kw, n_networks, dtype, seed):
    cfg = TDFalconConfig(backend="torch", **cfg_kw)  # pins the torch path's exact random stream
    fast = TDFalcon(STATE_DIM, N_ACTIONS, cfg, n_networks=n_networks, seed=seed, dtype=dtype)
    plain = PlainTDFalcon(STATE_DIM, N_ACTIONS, cfg, n_networks=n_networks, seed=seed, dtype=dtype)
    return fast, plain


def draw_state(g, shape, dtype, grid):
    if grid:  # 1/8 grid: exact sums in float64, frequent exact ties between nodes
        return torch.randint(0, 9, shape, generator=g).to(dtype) / 8
    return torch.rand(shape, generator=g, dtype=dtype)


def assert_same_network(fast, plain):
    a, b = fast.art, plain.art
    assert torch.equal(a.num_nodes, b.num_nodes)
    assert a.capacity == b.capacity
    assert torch.equal(a.weight, b.weight)
    assert torch.equal(a.weight_norm, b.weight_norm)
    assert torch.equal(a.generator.get_state(), b.generator.get_state())


@pytest.mark.parametrize("name", list(CONFIGS))
@pytest.mark.parametrize(("dtype", "grid"), [(torch.float32, False), (torch.float64, True), (torch.float32, True)])
def test_sense_act_learn_stream_equals_plain(name, dtype, grid):
    """Acting and learning on a random stream: bitwise the plain implementation."""
    n = 3 if name.endswith("_x3") else 1
    fast, plain = make_pair(CONFIGS[name], n, dtype, seed=7)
    g = torch.Generator().manual_seed(11)
    sarsa = fast.config.td_rule.endswith("sarsa")
    state = draw_state(g, (n, 1, STATE_DIM), dtype, grid)
    for step in range(70):
        mask = torch.rand(n, 1, N_ACTIONS, generator=g) < 0.7
        mask[..., 0] = True
        eps = 0.3 if step % 3 else 0.0
        a_f, q_f = fast.act(state, eps, mask)
        a_p, q_p = plain.act(state, eps, mask)
        assert torch.equal(a_f, a_p) and torch.equal(q_f, q_p)
        # Sometimes the next state repeats the state (exercises the patched scan cache).
        nxt = state.clone() if step % 7 == 3 else draw_state(g, (n, 1, STATE_DIM), dtype, grid)
        reward = (torch.randint(0, 5, (n,), generator=g) / 4).to(dtype)
        term = torch.rand(n, generator=g) < 0.2
        active = torch.rand(n, generator=g) < 0.8 if n > 1 or step % 3 == 1 else None
        nmask = torch.rand(n, N_ACTIONS, generator=g) < 0.6
        nmask[:, 1] = True
        nact = torch.randint(0, N_ACTIONS, (n,), generator=g) if sarsa else None
        reuse = step % 2 == 0
        u = fast.update(state.reshape(n, -1), a_f.reshape(n), reward, nxt.reshape(n, -1), term, nmask, nact, active,
                        q_values=q_f.reshape(n, -1) if reuse else None)
        res, q, q_new, td = plain.update(state.reshape(n, -1), a_p.reshape(n), reward, nxt.reshape(n, -1), term, nmask,
                                         nact, active, q_values=q_p.reshape(n, -1) if reuse else None)
        assert torch.equal(u.q, q) and torch.equal(u.target, q_new) and torch.equal(u.td_error, td)
        for f in ("winner", "created", "learned", "resets"):
            assert torch.equal(getattr(u.learn, f), getattr(res, f)), f
        assert_same_network(fast, plain)
        state = nxt
    assert int(fast.num_nodes.max()) > 3  # the stream did grow the networks


@pytest.mark.parametrize(("dtype", "grid"), [(torch.float32, False), (torch.float64, True)])
@pytest.mark.parametrize("n", [1, 2])
def test_batched_q_in_chunks_equals_plain(dtype, grid, n):
    """Big batches are scanned and chosen in chunks; winners and the tie stream are unchanged."""
    fast, plain = make_pair({}, n, dtype, seed=3)
    g = torch.Generator().manual_seed(5)
    m = 150
    nodes = [draw_state(g, (n, m, STATE_DIM), dtype, grid), torch.eye(N_ACTIONS, dtype=dtype)[torch.randint(0, N_ACTIONS, (n, m), generator=g)],
             draw_state(g, (n, m, 2), dtype, True)]
    fast.art.insert_nodes(nodes)
    plain.art.insert_nodes(nodes)
    fast.art.overlap_chunk_elems = 2000  # forces network- and query-chunks
    fast.choice_chunk_elems = 5000
    states = draw_state(g, (n, 37, 3, STATE_DIM), dtype, grid)
    for _ in range(3):
        assert torch.equal(fast.q_values(states), plain.q_values(states))
        assert torch.equal(fast.generator.get_state(), plain.generator.get_state())


@pytest.mark.parametrize("tie_break", ["random", "index"])
@pytest.mark.parametrize(("levels", "rho"), [(8, (0.6, 0.3)), (2, (0.0, 0.5)), (2, (0.5, 0.0))])
def test_fusion_art_learn_sequence_and_search_equal_plain(tie_break, levels, rho):
    """FusionART alone: learn_sequence, predict and resonance_search on grid streams (ties)."""
    kw = dict(rho=rho, complement=[True, False], n_networks=3, tie_break=tie_break, initial_capacity=2,
              dtype=torch.float64, seed=1, max_nodes=40, capacity_policy="freeze")
    fast, plain = FusionART([3, 2], **kw), PlainFusionART([3, 2], **kw)
    g = torch.Generator().manual_seed(2)
    stream = [torch.randint(0, levels + 1, (3, 60, d), generator=g).double() / levels for d in (3, 2)]
    active = torch.rand(3, 60, generator=g) < 0.8
    r_f, r_p = fast.learn_sequence(stream, active), plain.learn_sequence(stream, active)
    for f in ("winner", "created", "learned", "resets"):
        assert torch.equal(getattr(r_f, f), getattr(r_p, f)), f
    assert torch.equal(fast.weight, plain.weight) and torch.equal(fast.weight_norm, plain.weight_norm)
    queries = [x[:, :20] for x in stream]
    enc = fast.encode_all(queries)
    w_f, s_f, _ = fast.resonance_search(enc)
    w_p, s_p, _ = plain.resonance_search(enc)
    assert torch.equal(w_f, w_p) and torch.equal(s_f, s_p)
    p_f, p_p = fast.predict(queries), plain.predict(queries)
    assert torch.equal(p_f.winner, p_p.winner) and torch.equal(p_f.choice, p_p.choice)
    assert torch.equal(fast.generator.get_state(), plain.generator.get_state())


def test_caches_follow_every_way_the_nodes_change():
    """Q after insert_nodes, a manual in-place edit, load_state_dict, a whole-module copy."""
    a = TDFalcon(STATE_DIM, N_ACTIONS, TDFalconConfig(tie_break="index"), seed=0)
    s = torch.rand(1, 1, STATE_DIM)

    def fresh_q(net):
        plain = PlainTDFalcon(STATE_DIM, N_ACTIONS, net.config, seed=0)
        plain.load_state_dict(net.state_dict())
        return plain.q_values(s)

    a.q_values(s)
    rows = [torch.rand(1, 4, STATE_DIM), torch.eye(N_ACTIONS)[:4].unsqueeze(0), torch.rand(1, 4, 2)]
    a.art.insert_nodes(rows)
    assert torch.equal(a.q_values(s), fresh_q(a))
    a.art.weight[0, 1, -2] = 0.9  # manual in-place edit of a reward template
    assert torch.equal(a.q_values(s), fresh_q(a))
    b = TDFalcon(STATE_DIM, N_ACTIONS, TDFalconConfig(tie_break="index"), seed=0)
    b.q_values(s)
    b.load_state_dict(a.state_dict())
    assert torch.equal(b.q_values(s), a.q_values(s))
    # A copy through .data (TorchRL weight sync) bumps no version counter; the token comes along.
    c = copy.deepcopy(a)
    c.art.insert_nodes([x[:, :2] for x in rows])
    c.q_values(s)
    assert c.art.capacity == a.art.capacity
    TensorDict.from_module(c).data.update_(TensorDict.from_module(a).data)
    assert torch.equal(c.q_values(s), a.q_values(s))


def test_reserve_preallocates_and_checks():
    net = FusionART([2], initial_capacity=2, max_nodes=100)
    net.insert_nodes([torch.rand(1, 2, 2)])
    net.reserve(50)
    assert net.capacity == 50 and net.num_nodes.item() == 2
    net.reserve(10)  # never shrinks
    assert net.capacity == 50
    assert bool((net.weight[0, 2:] == 1).all())
    with pytest.raises(ValueError, match="max_nodes=100"):
        net.reserve(101)
    with pytest.raises(ValueError, match=">= 1"):
        net.reserve(0)


def test_fused_input_check_still_names_the_bad_entry():
    with pytest.raises(ValueError, match="non-finite"):
        check_unit_tensor("state", torch.tensor([0.5, float("nan")]))
    with pytest.raises(ValueError, match="non-finite"):
        check_unit_tensor("state", torch.tensor([0.5, float("inf")]))
    with pytest.raises(ValueError, match=r"value 1\.5 at index \(1,\)"):
        check_unit_tensor("state", torch.tensor([0.5, 1.5]))
    check_unit_tensor("state", torch.tensor([0.0, 1.0]))
