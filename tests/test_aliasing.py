"""No public entry point keeps a view of a caller's tensor (issue 27, bug A).

Property: a caller may overwrite any tensor it passed (or was returned) as soon as a call
returns, and nothing changes. Each test drives two twins with the same stream: one is given
fresh copies, the other the same buffers every call, which the caller overwrites in place
with random values right after each call (its inputs and the outputs it was handed). Every
output and the networks' final state must be equal, on both backends, with and without
complement coding. A cache that keeps a view of the caller's buffer (the torch path's state
scan did, without complement coding) learns the garbage instead and fails here.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
import torch
from streams import assert_same_state
from tensordict import TensorDictBase
from torchrl.envs.utils import step_mdp

from torchrl_falcon import FusionART, TDFalcon, TDFalconConfig
from torchrl_falcon import kernels as K
from torchrl_falcon.envs import MinefieldEnv
from torchrl_falcon.objectives import FalconLoss
from torchrl_falcon.policy import FalconPolicy

D, A = 6, 4
BACKENDS = ["torch", pytest.param("numba", marks=pytest.mark.skipif(not K.NUMBA_AVAILABLE, reason="numba not installed"))]


def garbage_like(x: torch.Tensor, gen: torch.Generator, high: int = A) -> torch.Tensor:
    """Random values of ``x``'s shape and dtype, valid for it (so a kept view misleads, not crashes)."""
    if x.dtype == torch.bool:
        return torch.rand(x.shape, generator=gen) < 0.5
    if not x.dtype.is_floating_point:
        return torch.randint(0, high, x.shape, generator=gen, dtype=x.dtype)
    return torch.rand(x.shape, generator=gen, dtype=x.dtype)


class Caller:
    """Hands tensors to the library: fresh copies (``reuse=False``), or its own buffers, refilled
    before each call and overwritten with random values after it (``reuse=True``)."""

    def __init__(self, reuse: bool) -> None:
        self.reuse = reuse
        self.buffers: dict[str, torch.Tensor] = {}
        self.handed: list[torch.Tensor] = []  # outputs the library returned since the last clobber
        self.gen = torch.Generator().manual_seed(1234)

    def give(self, name: str, x: torch.Tensor | None) -> torch.Tensor | None:
        if x is None:
            return None
        if not self.reuse:
            return x.clone()
        buf = self.buffers.get(name)
        if buf is None or buf.shape != x.shape or buf.dtype != x.dtype:
            buf = self.buffers[name] = x.clone()
        buf.copy_(x)
        return buf

    def got(self, *outs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Record what a call returned; the twin that reuses buffers will overwrite it too."""
        kept = tuple(o.clone() for o in outs)
        self.handed.extend(outs)
        return kept

    def clobber(self) -> None:
        if not self.reuse:
            return
        for t in [*self.buffers.values(), *self.handed]:
            t.copy_(garbage_like(t, self.gen))
        self.handed = []


def stream(n: int, steps: int, seed: int = 0) -> list[dict[str, torch.Tensor]]:
    """Transitions over a small pool of states (repeats make the caches hit, where views would bite)."""
    gen = torch.Generator().manual_seed(seed)
    pool = (torch.rand(5, D, generator=gen) * 4).round() / 4
    out = []
    for _ in range(steps):
        s, s2 = (pool[torch.randint(0, 5, (n,), generator=gen)] for _ in range(2))
        mask = torch.rand(n, A, generator=gen) < 0.7
        mask[:, 0] = True
        out.append({
            "state": s, "next_state": s2, "mask": mask, "next_mask": (torch.rand(n, A, generator=gen) < 0.8) | mask,
            "reward": (torch.rand(n, generator=gen) * 2).round() / 2, "terminated": torch.rand(n, generator=gen) < 0.1,
        })
    return out


def drive_tdfalcon(net: TDFalcon, caller: Caller, data: list[dict[str, torch.Tensor]]) -> list[torch.Tensor]:
    """act, q_values, update (with the act's Q values), and now and then update_and_act and update_sequence."""
    outs: list[torch.Tensor] = []
    g = caller.give
    for t, x in enumerate(data):
        action, q = caller.got(*net.act(g("s", x["state"]), 0.3, g("m", x["mask"])))
        caller.clobber()
        outs += [action, q, *caller.got(net.q_values(g("s", x["state"]).unsqueeze(1)))]
        caller.clobber()
        upd = net.update(g("s", x["state"]), g("a", action.reshape(-1)), g("r", x["reward"]), g("s2", x["next_state"]),
                         g("d", x["terminated"]), g("m2", x["next_mask"]), q_values=g("q", q))
        outs += caller.got(upd.q, upd.target, upd.learn.winner)
        caller.clobber()
        if t % 5 == 4:
            upd, action, q = net.update_and_act(
                g("s", x["next_state"]), g("a", action.reshape(-1)), g("r", x["reward"]), g("s2", x["state"]),
                g("d", x["terminated"]), g("m2", x["mask"]), epsilon=0.3,
            )
            outs += caller.got(upd.q, upd.target, action, q)
            caller.clobber()
        if t % 7 == 6:
            seq = data[t - 2 : t + 1]

            def stack(key: str) -> torch.Tensor:
                return torch.stack([y[key] for y in seq], 1)  # noqa: B023 (used at once)

            upd = net.update_sequence(g("S", stack("state")), g("A", torch.zeros(net.n_networks, 3, dtype=torch.long)),
                                      g("R", stack("reward")), g("S2", stack("next_state")), g("T", stack("terminated")),
                                      g("M2", stack("next_mask")))
            outs += caller.got(upd.q, upd.target)
            caller.clobber()
    return outs


def assert_twins_agree(make: Callable[[], Any], drive: Callable[[Any, Caller], list], state: Callable[[Any], TDFalcon]) -> None:
    fresh, reused = make(), make()
    want, got = drive(fresh, Caller(False)), drive(reused, Caller(True))
    assert len(want) == len(got)
    for i, (w, o) in enumerate(zip(want, got, strict=True)):
        assert torch.equal(w, o), (i, w, o)
    assert_same_state(state(fresh), state(reused))
    assert int(state(fresh).num_nodes.sum()) > state(fresh).n_networks  # it learned something


@pytest.mark.parametrize("n", [1, 2])
@pytest.mark.parametrize("complement", [True, False], ids=["complement", "no_complement"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_tdfalcon_calls_keep_no_view_of_their_inputs(backend: str, complement: bool, n: int) -> None:
    data = stream(n, 40)

    def make() -> TDFalcon:
        cfg = TDFalconConfig(backend=backend, state_complement=complement, rho=(0.6, 0.2, 0.5))
        return TDFalcon(D, A, cfg, n_networks=n, seed=3)

    assert_twins_agree(make, lambda net, c: drive_tdfalcon(net, c, data), lambda net: net)


@pytest.mark.parametrize("complement", [True, False], ids=["complement", "no_complement"])
def test_fusion_art_learn_and_predict_keep_no_view_of_their_inputs(complement: bool) -> None:
    gen = torch.Generator().manual_seed(0)
    pool = (torch.rand(4, 2, 5, generator=gen) * 4).round() / 4
    order = torch.randint(0, 4, (30,), generator=gen)

    def make() -> FusionART:
        return FusionART([5, 3], alpha=0.01, beta=1.0, gamma=(0.5, 0.5), rho=(0.7, 0.3),
                         complement=(complement, False), n_networks=2, seed=0)

    def drive(art: FusionART, caller: Caller) -> list[torch.Tensor]:
        outs = []
        for t, i in enumerate(order.tolist()):
            x, y = pool[i], torch.eye(3)[torch.tensor([t % 3, (t + 1) % 3])]
            res = art.learn([caller.give("x", x), caller.give("y", y)])
            outs += caller.got(res.winner, res.created)
            caller.clobber()
            pred = art.predict([caller.give("x", x), None])
            outs += caller.got(pred.winner, pred.choice, *pred.readout)
            caller.clobber()
        return outs

    fresh, reused = make(), make()
    want, got = drive(fresh, Caller(False)), drive(reused, Caller(True))
    for i, (w, o) in enumerate(zip(want, got, strict=True)):
        assert torch.equal(w, o), (i, w, o)
    assert torch.equal(fresh.num_nodes, reused.num_nodes) and int(fresh.num_nodes.sum()) > 2
    assert torch.equal(fresh.weight, reused.weight)
    assert torch.equal(fresh.generator.get_state(), reused.generator.get_state())


def clobber_tensordict(td: TensorDictBase, gen: torch.Generator) -> None:
    for key in td.keys(include_nested=True, leaves_only=True):
        t = td.get(key)
        t.copy_(garbage_like(t, gen, high=5))


@pytest.mark.parametrize("complement", [True, False], ids=["complement", "no_complement"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_policy_and_loss_keep_no_view_of_their_tensordicts(backend: str, complement: bool) -> None:
    """FalconPolicy and FalconLoss on the minefield: the caller's TensorDicts are overwritten after each call."""

    def make() -> tuple[MinefieldEnv, FalconPolicy, FalconLoss]:
        env = MinefieldEnv(num_envs=3, n_agents=2, grid_size=8, n_mines=3, max_steps=8, seed=0)
        cfg = TDFalconConfig(backend=backend, state_complement=complement)
        policy = FalconPolicy.build(env.obs_dim, 5, env.n_agents, cfg, epsilon=0.3, seed=1)
        return env, policy, FalconLoss(policy)

    def drive(parts: tuple[MinefieldEnv, FalconPolicy, FalconLoss], reuse: bool) -> list[torch.Tensor]:
        env, policy, loss = parts
        gen = torch.Generator().manual_seed(99)
        held: dict[str, TensorDictBase] = {}

        def give(name: str, td: TensorDictBase) -> TensorDictBase:
            if not reuse:
                return td.clone()
            if name not in held:
                held[name] = td.clone()
            return held[name].update_(td)

        outs, td = [], env.reset()
        for _ in range(30):
            acted = policy(give("obs", td)).clone()
            outs += [acted["agents", "action"], acted["agents", "action_value"]]
            if reuse:
                clobber_tensordict(held["obs"], gen)
            stepped = env.step(acted)
            loss(give("batch", stepped.unsqueeze(0)))
            if reuse:
                clobber_tensordict(held["batch"], gen)
            td = step_mdp(stepped)
            if bool(td["done"].any()):
                td = env.reset()
        return outs

    fresh, reused = make(), make()
    want, got = drive(fresh, False), drive(reused, True)
    for i, (w, o) in enumerate(zip(want, got, strict=True)):
        assert torch.equal(w, o), (i, w, o)
    assert_same_state(fresh[1].falcon, reused[1].falcon)
    assert int(fresh[1].falcon.num_nodes.sum()) > 2
