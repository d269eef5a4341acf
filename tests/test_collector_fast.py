"""``FalconCollector(fast=True)``: the tensor-level path gives what the generic TorchRL path gives.

Bit for bit, on fixed seeds: every entry of every transition (actions, rewards, observations,
done flags, trial stats), the loss metrics, the networks learned, and through the trainer
the metrics.csv rows and node counts (1 agent, teams, ``run.seeds > 1``, SARSA,
``propagation.backward_replay``, resume mid-trial). Where the fast path cannot run (an env
without the tensor-level protocol, e.g. a ``TransformedEnv``), the collector warns once,
naming why, and runs the generic path.
"""

from __future__ import annotations

import sys
import warnings

import pytest
import torch
from helpers import read_rows, strip_timing
from tensordict import TensorDictBase
from torchrl.envs import StepCounter, TransformedEnv

import torchrl_falcon.trainer as trainer_mod
from torchrl_falcon import TDFalconConfig
from torchrl_falcon.collector import FalconCollector, Transition
from torchrl_falcon.envs import MinefieldEnv
from torchrl_falcon.objectives import FalconLoss
from torchrl_falcon.policy import FalconPolicy
from torchrl_falcon.trainer import FalconTrainer, load_train_config


def _leaves(td: TensorDictBase) -> dict:
    return {k: v for k, v in td.items(include_nested=True, leaves_only=True)}


def _assert_same_td(a: TensorDictBase, b: TensorDictBase, where: str) -> None:
    la, lb = _leaves(a), _leaves(b)
    assert set(la) == set(lb), f"{where}: keys differ: {set(la) ^ set(lb)}"
    assert a.batch_size == b.batch_size
    for k, v in la.items():
        w = lb[k]
        assert v.dtype == w.dtype and v.shape == w.shape, f"{where}: {k} {v.dtype}{list(v.shape)} vs {w.dtype}{list(w.shape)}"
        assert torch.equal(v, w), f"{where}: {k} differs"


def _collect(fast: bool, steps: int, env_kw: dict, shared: bool = False, td_rule: str = "bounded_q") -> tuple[list, list, FalconPolicy]:
    env = MinefieldEnv(seed=3, **env_kw)
    policy = FalconPolicy.build(env.obs_dim, 5, env.n_agents, TDFalconConfig(td_rule=td_rule), shared=shared, epsilon=0.3, seed=4)
    loss = FalconLoss(policy)
    sarsa = td_rule.endswith("sarsa")
    before_reset = []  # each step's entries copied before the ended fields are reset

    def hook(env, step):
        before_reset.append((step.to_tensordict() if isinstance(step, Transition) else step).clone())

    col = FalconCollector(env, policy, next_action=sarsa, fast=fast, pre_reset_hook=hook)
    assert col.fast is fast and col.fast_refusal is None
    batches, metrics, raw = [], [], []
    for _ in range(steps):
        b = col.step()
        assert isinstance(b, Transition) is fast
        # the served entries first (no TensorDict built), then the whole TensorDict
        act = b.get(("agents", "action")).clone()
        metrics.append(loss(b).clone())
        td = b.to_tensordict() if fast else b
        assert torch.equal(td.get(("agents", "action")), act)
        batches.append(td.clone())
        raw.append(td)  # not copied: later steps and resets must leave it as it is
    for i, (a, b, c) in enumerate(zip(raw, batches, before_reset, strict=True)):
        _assert_same_td(a, b, f"step {i}, read after the run (a later step or reset wrote into it)")
        c = c.exclude(*(k for k in c.keys(True, True) if k not in set(b.keys(True, True))))  # (SARSA: the next action comes after the hook)
        _assert_same_td(a.select(*c.keys(True, True)), c, f"step {i}, read after the run (its own reset wrote into it)")
    return batches, metrics, policy


ENVS = {
    "navigation_1x1": {"num_envs": 1, "n_agents": 1, "max_steps": 30},
    "navigation_3x2": {"num_envs": 3, "n_agents": 2, "grid_size": 8, "n_mines": 3, "max_steps": 8},
    "pursuit_sequential": {"num_envs": 2, "n_agents": 3, "task": "pursuit", "move_order": "sequential", "max_steps": 10},
    "torch_dynamics": {"num_envs": 2, "n_agents": 1, "grid_size": 8, "n_mines": 3, "max_steps": 8, "backend": "torch"},
    "torch_sequential": {"num_envs": 2, "n_agents": 2, "task": "pursuit", "move_order": "sequential", "max_steps": 8, "backend": "torch"},
}


@pytest.mark.parametrize("name", list(ENVS))
@pytest.mark.parametrize(("shared", "td_rule"), [(False, "bounded_q"), (True, "bounded_sarsa")])
def test_fast_collector_equals_generic(name: str, shared: bool, td_rule: str) -> None:
    steps = 60 if ENVS[name].get("backend") == "torch" else 250
    fast, m_fast, p_fast = _collect(True, steps, ENVS[name], shared, td_rule)
    gen, m_gen, p_gen = _collect(False, steps, ENVS[name], shared, td_rule)
    ended = 0
    for i, (a, b, ma, mb) in enumerate(zip(fast, gen, m_fast, m_gen, strict=True)):
        _assert_same_td(a, b, f"step {i}")
        _assert_same_td(ma, mb, f"metrics {i}")
        ended += int(b.get(("next", "done")).sum())
    assert ended >= 3  # trials ended, so the resets are compared too
    assert torch.equal(p_fast.num_nodes, p_gen.num_nodes) and int(p_fast.num_nodes.max()) > 1
    n = int(p_fast.num_nodes.max())
    assert torch.equal(p_fast.falcon.art.weight[:, :n], p_gen.falcon.art.weight[:, :n])


def test_fast_path_refused_once_with_the_reason() -> None:
    env = TransformedEnv(MinefieldEnv(seed=3, **ENVS["navigation_3x2"]), StepCounter())
    policy = FalconPolicy.build(env.base_env.obs_dim, 5, 2, epsilon=0.3, seed=4)
    with pytest.warns(RuntimeWarning, match=r"fast path is off \(the env, a TransformedEnv, has no tensor-level protocol"):
        col = FalconCollector(env, policy, fast=True)
    assert not col.fast and "TransformedEnv" in col.fast_refusal
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no second warning while it runs
        batches = [col.step() for _ in range(5)]
    assert all(isinstance(b, TensorDictBase) for b in batches)
    assert ("next", "step_count") in batches[-1].keys(True)

    env2 = MinefieldEnv(seed=3, **ENVS["navigation_3x2"])
    with pytest.warns(RuntimeWarning, match="not a FalconPolicy"):
        col2 = FalconCollector(env2, env2.rand_action, fast=True)
    assert not col2.fast


# --------------------------------------------------------------------------- through the trainer
TINY = [
    "env.grid_size=8", "env.n_mines=3", "env.max_steps=10", "epsilon.decay=0.02", "eval.every=0",
    "logger.tensorboard=false", "logger.image_every_trials=0", "logger.block_trials=10", "checkpoint.every_trials=0",
]


def _generic_collectors(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make the trainer build its FalconCollector on the generic path."""
    make = trainer_mod.make_collector

    def generic(*args, **kwargs):
        col = make(*args, **kwargs)
        col.fast = False
        return col

    monkeypatch.setattr(trainer_mod, "make_collector", generic)


def _train(tmp_path, name: str, overrides: list[str], callbacks=(), resume: bool = False) -> FalconTrainer:
    cfg = load_train_config(None, [*TINY, *overrides])
    tr = FalconTrainer(cfg, tmp_path / name, quiet=True, stream=sys.stdout, callbacks=list(callbacks), resume=resume)
    tr.train()
    return tr


RUNS = {
    "1agent": ["run.trials=50"],
    "1agent_sarsa": ["run.trials=50", "falcon.td_rule=bounded_sarsa"],
    "team": ["run.trials=50", "env.n_agents=3", "env.num_envs=2"],
    "seeds": ["run.trials=50", "run.seeds=3"],
    "backward_replay": ["run.trials=50", "propagation.backward_replay=true", "falcon.td_rule=bounded_q"],
    "seeds_backward_replay": ["run.trials=50", "run.seeds=2", "propagation.backward_replay=true"],
}


@pytest.mark.parametrize("name", list(RUNS))
def test_trainer_fast_path_equals_generic(tmp_path, monkeypatch, name: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # the fast path runs: no refusal warning
        fast = _train(tmp_path, "fast", RUNS[name])
    assert isinstance(fast.collector, FalconCollector) and fast.collector.fast
    _generic_collectors(monkeypatch)
    gen = _train(tmp_path, "generic", RUNS[name])
    assert not gen.collector.fast
    rows_fast = strip_timing(read_rows(tmp_path / "fast" / "metrics.csv"))
    rows_gen = strip_timing(read_rows(tmp_path / "generic" / "metrics.csv"))
    assert len(rows_fast) >= 5 and rows_fast == rows_gen
    assert fast.decisions == gen.decisions and fast.env_steps == gen.env_steps
    assert torch.equal(fast.policy.num_nodes, gen.policy.num_nodes)
    n = int(fast.policy.num_nodes.max())
    assert n > 1 and torch.equal(fast.policy.falcon.art.weight[:, :n], gen.policy.falcon.art.weight[:, :n])


def test_trainer_fast_path_resume_mid_trial(tmp_path) -> None:
    over = ["run.trials=40", "checkpoint.every_trials=10", "falcon.td_rule=bounded_sarsa"]
    full = _train(tmp_path, "full", over)

    def stop(tr: FalconTrainer) -> None:
        if tr.env_steps == 97:
            tr.request_stop("test stop")

    part = _train(tmp_path, "part", over, callbacks=[stop])
    assert part.trials < 40
    resumed = _train(tmp_path, "part", over, resume=True)
    assert resumed.collector.fast
    assert strip_timing(read_rows(tmp_path / "part" / "metrics.csv")) == strip_timing(read_rows(tmp_path / "full" / "metrics.csv"))
    assert torch.equal(resumed.policy.num_nodes, full.policy.num_nodes)
