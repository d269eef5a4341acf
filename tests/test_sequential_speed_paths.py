"""Fast paths for sequential moves: skipped inactive steps and mover-only queries.

- FalconLoss drops sequence positions where no network is active before calling
  :meth:`TDFalcon.update_sequence` (and calls :meth:`TDFalcon.update` directly when one
  position is left): the networks end up exactly as if every position had been presented
  with ``active=False``, and the returned tensors equal the full call's kept positions.
  Exact for ``tie_break="index"``; with random tie-breaks the full call also draws random
  numbers for the inactive positions, so the generator streams differ.
- ``FalconPolicy(acting_key=...)`` queries only the acting agents; their actions and Q
  values equal the full computation's (greedy, index tie-break: no random draws differ).
"""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict

from torchrl_falcon import TDFalcon, TDFalconConfig
from torchrl_falcon.fusion_art import LearnResult
from torchrl_falcon.objectives import FalconLoss
from torchrl_falcon.policy import FalconPolicy
from torchrl_falcon.td_falcon import TDUpdate
from torchrl_falcon.trainer import make_env, make_policy

D, A = 6, 5
BACKENDS = ["torch", "numba"]


def _cfg(backend: str, **kw) -> TDFalconConfig:
    args = dict(alpha=(1.0, 1.0, 1.0), rho=(0.7, 0.2, 0.8), tie_break="index", backend=backend,
                predict_vigilance="action", reward_learning="overwrite")
    args.update(kw)
    return TDFalconConfig(**args)


def _fields(u: TDUpdate) -> dict[str, torch.Tensor]:
    return {"q": u.q, "target": u.target, "td_error": u.td_error, "clipped": u.clipped,
            **{f: getattr(u.learn, f) for f in LearnResult.__dataclass_fields__}}


def _assert_same_net(a: TDFalcon, b: TDFalcon) -> None:
    assert torch.equal(a.num_nodes, b.num_nodes)
    j = int(a.num_nodes.max())
    assert torch.equal(a.art.weight[:, :j], b.art.weight[:, :j])


def _warm(falcon: TDFalcon, gen: torch.Generator, steps: int = 30) -> None:
    """Learn some random transitions so that Q values and resonance searches are not trivial."""
    n = falcon.n_networks
    for _ in range(steps):
        falcon.update(torch.rand(n, D, generator=gen), torch.randint(0, A, (n,), generator=gen),
                      torch.rand(n, generator=gen), torch.rand(n, D, generator=gen), torch.rand(n, generator=gen) < 0.3)


def _random_sequence(n_nets: int, steps: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
    active = torch.rand(n_nets, steps, generator=gen) < 0.5
    active[:, ::3] = False  # every third step: no network active
    active[0, 1] = True
    mask = torch.rand(n_nets, steps, A, generator=gen) < 0.7
    mask[..., 0] = True
    return dict(
        state=torch.rand(n_nets, steps, D, generator=gen),
        action=torch.randint(0, A, (n_nets, steps), generator=gen),
        reward=torch.rand(n_nets, steps, generator=gen),
        next_state=torch.rand(n_nets, steps, D, generator=gen),
        terminated=torch.rand(n_nets, steps, generator=gen) < 0.3,
        next_action_mask=mask,
        active=active,
    )


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n_nets", [1, 3])
def test_skipping_inactive_steps_equals_presenting_them(backend: str, n_nets: int) -> None:
    gen = torch.Generator().manual_seed(7 + n_nets)
    base = TDFalcon(D, A, _cfg(backend), n_networks=n_nets, seed=3)
    _warm(base, gen)
    seq = _random_sequence(n_nets, 12, gen)
    keep = seq["active"].any(0)
    assert not bool(keep.all()) and bool(keep.any())

    full_net, skip_net = copy.deepcopy(base), copy.deepcopy(base)
    full = full_net.update_sequence(**seq)
    skip = skip_net.update_sequence(**{k: v[:, keep] for k, v in seq.items()})
    _assert_same_net(full_net, skip_net)
    got, ref = _fields(skip), _fields(full)
    for name in ref:
        assert torch.equal(got[name], ref[name][:, keep]), name
    # What update returns for an inactive network (the values a skipped step stands for).
    off = ~seq["active"]
    assert bool((ref["winner"][off] == -1).all())
    assert not bool(ref["learned"][off].any()) and not bool(ref["created"][off].any())
    assert not bool(ref["clipped"][off].any())
    assert bool((ref["resets"][off] == 0).all()) and bool((ref["td_error"][off] == 0).all())


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("shared", [True, False])
@pytest.mark.parametrize("n_active", [1, "some"])
def test_falcon_loss_skip_paths_equal_the_full_sequence(backend: str, shared: bool, n_active) -> None:
    """FalconLoss (index_select path and the one-position update path) vs update_sequence over every position."""
    gen = torch.Generator().manual_seed(11)
    m, n = 3, 4
    policy = FalconPolicy(TDFalcon(D, A, _cfg(backend), n_networks=1 if shared else n, seed=2), n, shared=shared)
    _warm(policy.falcon, gen)
    mover = torch.zeros(m, n, dtype=torch.bool)
    if n_active == 1:
        mover[1, 2] = True
    else:
        mover[0, 1] = mover[2, 0] = mover[2, 3] = True  # row 1: nobody moves
    mask = torch.rand(m, n, A, generator=gen) < 0.7
    mask[..., 0] = True
    batch = TensorDict({
        ("agents", "observation"): torch.rand(m, n, D, generator=gen),
        ("agents", "action"): torch.randint(0, A, (m, n), generator=gen),
        ("agents", "mask"): mover,
        ("next", "agents", "observation"): torch.rand(m, n, D, generator=gen),
        ("next", "agents", "reward"): torch.rand(m, n, 1, generator=gen),
        ("next", "agents", "terminated"): torch.rand(m, n, 1, generator=gen) < 0.3,
        ("next", "agents", "action_mask"): mask,
    }, batch_size=[m])
    ref_net = copy.deepcopy(policy.falcon)
    loss = FalconLoss(policy)
    loss(batch)

    net = policy.to_networks
    full = ref_net.update_sequence(
        net(batch["agents", "observation"]), net(batch["agents", "action"].unsqueeze(-1)).squeeze(-1),
        net(batch["next", "agents", "reward"]).squeeze(-1), net(batch["next", "agents", "observation"]),
        net(batch["next", "agents", "terminated"]).squeeze(-1), net(mask),
        active=net(mover.unsqueeze(-1)).squeeze(-1),
    )
    _assert_same_net(policy.falcon, ref_net)
    keep = net(mover.unsqueeze(-1)).squeeze(-1).any(0)
    got, ref = _fields(loss.last_update), _fields(full)
    for name in ref:
        assert torch.equal(got[name], ref[name][:, keep]), name
    assert int(loss.last_update.learn.learned.sum()) == int(mover.sum())


# ---------------------------------------------------------------- policy: query the movers only
def _policy_pair(backend: str, n: int, eps: float = 0.0) -> tuple[FalconPolicy, FalconPolicy]:
    falcon = TDFalcon(D, A, _cfg(backend), n_networks=1, seed=4)
    _warm(falcon, torch.Generator().manual_seed(5), steps=60)
    full = FalconPolicy(falcon, n, shared=True, epsilon=eps)
    turn = FalconPolicy(copy.deepcopy(falcon), n, shared=True, epsilon=eps, acting_key=("agents", "mask"))
    return full, turn


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("num_envs", [1, 3])
def test_acting_agents_get_the_full_computations_outputs(backend: str, num_envs: int) -> None:
    n = 4
    full, turn = _policy_pair(backend, n)
    gen = torch.Generator().manual_seed(9)
    for step in range(8):
        mover = torch.zeros(num_envs, n, dtype=torch.bool)
        mover[torch.arange(num_envs), torch.randint(0, n, (num_envs,), generator=gen)] = True
        if num_envs > 1 and step % 2:
            mover[0] = False  # a field where nobody moves
        amask = torch.rand(num_envs, n, A, generator=gen) < 0.6
        amask[..., 3] = True
        td = TensorDict({("agents", "observation"): torch.rand(num_envs, n, D, generator=gen),
                         ("agents", "action_mask"): amask, ("agents", "mask"): mover}, batch_size=[num_envs])
        a = full(td.clone())
        b = turn(td.clone())
        assert torch.equal(b["agents", "action"][mover], a["agents", "action"][mover])
        assert torch.equal(b["agents", "action_value"][mover], a["agents", "action_value"][mover])
        # placeholders: the first allowed action, Q = 0
        first = amask.to(torch.uint8).argmax(-1)
        assert torch.equal(b["agents", "action"][~mover], first[~mover])
        assert bool((b["agents", "action_value"][~mover] == 0).all())
        assert b["agents", "action"].dtype == torch.long and b["agents", "action_value"].dtype == a["agents", "action_value"].dtype


@pytest.mark.parametrize("backend", BACKENDS)
def test_acting_agents_explore_legally(backend: str) -> None:
    _, turn = _policy_pair(backend, 3, eps=1.0)
    gen = torch.Generator().manual_seed(1)
    for _ in range(20):
        amask = torch.rand(1, 3, A, generator=gen) < 0.4
        amask[..., 4] = True
        mover = torch.tensor([[False, True, False]])
        td = turn(TensorDict({("agents", "observation"): torch.rand(1, 3, D, generator=gen),
                              ("agents", "action_mask"): amask, ("agents", "mask"): mover}, batch_size=[1]))
        assert bool(amask.gather(-1, td["agents", "action"].unsqueeze(-1)).all())


def test_acting_key_needs_a_shared_network() -> None:
    with pytest.raises(ValueError, match="needs shared=True"):
        FalconPolicy(TDFalcon(D, A, n_networks=2), 2, acting_key=("agents", "mask"))


@pytest.mark.parametrize(
    "overrides, on",
    [
        (["env.move_order=sequential", "agents.shared=true"], True),
        (["env.move_order=sequential", "agents.shared=false"], False),
        (["env.move_order=simultaneous", "agents.shared=true"], False),
        (["env.move_order=sequential", "agents.shared=true", "falcon.td_rule=bounded_sarsa"], False),
        (["env.move_order=sequential", "agents.shared=true", "env.n_agents=1"], False),
    ],
)
def test_trainer_queries_only_the_mover_when_that_is_exact(overrides: list[str], on: bool) -> None:
    from torchrl_falcon.trainer import load_train_config

    cfg = load_train_config(None, ["env.n_agents=2", "env.grid_size=8", "env.n_mines=2", *overrides])
    policy = make_policy(cfg, make_env(cfg))
    assert (policy.acting_key == ("agents", "mask")) is on
