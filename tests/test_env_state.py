"""``MinefieldEnv.state_dict`` / ``load_state_dict`` (issue 14): the state, and only the state."""

from __future__ import annotations

import pytest
import torch

from torchrl_falcon.collector import FalconCollector, env_state, load_env_state
from torchrl_falcon.envs import MinefieldEnv
from torchrl_falcon.envs.dynamics import STATE_FORMAT, STATE_TENSORS

BACKENDS = ["torch", "numba"]
KW = {"num_envs": 4, "n_agents": 3, "task": "pursuit", "max_steps": 12}


def _play(env: MinefieldEnv, steps: int, seed: int) -> list[torch.Tensor]:
    """Masked random play (resets included); returns rewards and observations seen."""
    gen = torch.Generator().manual_seed(seed)
    td = env._output(None) if env.dynamics.has_been_reset else env.reset()
    seen = []
    for _ in range(steps):
        scores = torch.rand(*env.dynamics.action_mask().shape, generator=gen)
        td["agents", "action"] = torch.where(env.dynamics.action_mask(), scores, -1.0).argmax(-1)
        out, td = env.step_and_maybe_reset(td)
        seen += [out["next", "agents", "reward"], out["next", "agents", "observation"], td["agents", "observation"]]
    return seen


def _stepped(backend: str = "numba", seed: int = 1, **kw) -> MinefieldEnv:
    env = MinefieldEnv(backend=backend, seed=seed, **{**KW, **kw})
    _play(env, 17, seed=3)
    return env


def test_state_dict_holds_the_state_and_no_lookup_table():
    env = _stepped()
    state = env.state_dict()
    assert set(state) == {"format", "generator", "has_been_reset", *STATE_TENSORS}
    assert state["format"] == STATE_FORMAT == 1 and state["has_been_reset"] is True
    assert not any(k.startswith("_") for k in state)  # no table, no cache
    assert "mine_cells" not in state and "last_reward" not in state
    assert state["generator"].dtype == torch.uint8
    # Fresh tensors: writing into them does not touch the env.
    before = env.dynamics.pos.clone()
    state["pos"].fill_(0)
    assert torch.equal(env.dynamics.pos, before)


@pytest.mark.parametrize("src", BACKENDS)
@pytest.mark.parametrize("dst", BACKENDS)
@pytest.mark.parametrize("move_order", ["simultaneous", "sequential"])
def test_loaded_env_continues_exactly(src, dst, move_order):
    a = _stepped(src, move_order=move_order)
    b = MinefieldEnv(backend=dst, seed=99, move_order=move_order, **KW)  # another seed: RNG must come from the state
    b.reset()
    b.load_state_dict(a.state_dict())
    for x, y in zip(_play(a, 40, seed=5), _play(b, 40, seed=5), strict=True):
        assert torch.equal(x, y)
    assert torch.equal(a.dynamics.generator.get_state(), b.dynamics.generator.get_state())
    assert torch.equal(a.dynamics.trail, b.dynamics.trail)


def test_fresh_env_loads_before_any_reset():
    a = _stepped()
    b = MinefieldEnv(backend="numba", seed=0, **KW)
    b.load_state_dict(a.state_dict())
    assert b.dynamics.has_been_reset
    for x, y in zip(_play(a, 10, seed=2), _play(b, 10, seed=2), strict=True):
        assert torch.equal(x, y)


def _corrupt(name, fn):
    state = _stepped().state_dict()
    fn(state)
    return state


CORRUPT = [
    ("pos", lambda s: s["pos"].__setitem__((1, 2, 0), 16), r"env state 'pos'\[1, 2, 0\] = 16 is invalid: allowed values are 0\.\.15"),
    ("target", lambda s: s["target"].__setitem__((0, 1), -1), r"env state 'target'\[0, 1\] = -1 is invalid"),
    ("heading", lambda s: s["heading"].__setitem__((2, 0), 8), r"'heading'\[2, 0\] = 8 is invalid: allowed values are 0\.\.7"),
    ("steps", lambda s: s["steps"].__setitem__((0, 0), 13), r"'steps'\[0, 0\] = 13 is invalid: allowed values are 0\.\.12"),
    ("turn", lambda s: s["turn"].__setitem__(0, 3), r"'turn'\[0\] = 3 is invalid: allowed values are 0\.\.2"),
    ("outcome", lambda s: s["outcome"].__setitem__((0, 0), -4294967155), r"'outcome'\[0, 0\] = -4294967155 is invalid"),
    ("obs", lambda s: s["obs"].__setitem__((0, 0, 0), float("nan")), r"'obs'\[0, 0, 0\] = nan is invalid: allowed values are 0\.\.1"),
    ("active", lambda s: s.__setitem__("active", s["active"].long()), r"'active' has dtype torch\.int64; this env needs torch\.bool"),
    ("mines", lambda s: s.__setitem__("mines", s["mines"][:, :8]), r"'mines' has shape \[4, 8, 16\] but this env needs \[4, 16, 16\]"),
    ("trail", lambda s: s.__setitem__("trail", s["trail"].tolist()), r"'trail' must be a tensor, got list"),
    ("missing", lambda s: s.pop("heading"), r"missing \['heading'\], unexpected \[\]"),
    ("table", lambda s: s.__setitem__("_sonar_code_table", torch.zeros(3)), r"unexpected \['_sonar_code_table'\]"),
    ("format", lambda s: s.__setitem__("format", 2), r"format=2 is invalid: allowed values are \[1\]"),
    ("generator", lambda s: s.__setitem__("generator", torch.zeros(7, dtype=torch.uint8)), r"'generator' is invalid"),
    ("generator dtype", lambda s: s.__setitem__("generator", s["generator"].long()), r"'generator' is invalid \(not a uint8 tensor\)"),
    ("has_been_reset", lambda s: s.__setitem__("has_been_reset", 1), r"has_been_reset=1 is invalid: allowed values are True or False"),
]


@pytest.mark.parametrize("name,fn,pattern", CORRUPT, ids=[c[0] for c in CORRUPT])
def test_bad_state_is_rejected_and_leaves_the_env_unchanged(name, fn, pattern):
    state = _corrupt(name, fn)
    env = _stepped(seed=7)
    before = env.state_dict()
    with pytest.raises(ValueError, match=pattern):
        env.load_state_dict(state)
    after = env.state_dict()
    for k, v in before.items():
        assert torch.equal(v, after[k]) if isinstance(v, torch.Tensor) else v == after[k], k


def test_observation_of_an_active_agent_must_match_its_state():
    env = _stepped()
    state = env.state_dict()
    b, i = (int(x) for x in state["active"].nonzero()[0])
    state["obs"][b, i, :5] = 1.0  # in range, but not what the sonars read there
    with pytest.raises(ValueError, match=rf"'obs' of active agent {i} in field {b} is not the observation its state gives"):
        MinefieldEnv(backend="torch", seed=0, **KW).load_state_dict(state)
    # A state of an env with other observation rules is caught the same way.
    wider = MinefieldEnv(backend="torch", seed=0, **{**KW, "agent_sonar_range": 1})
    with pytest.raises(ValueError, match=r"not the observation its state gives"):
        wider.load_state_dict(env.state_dict())


def test_collector_uses_env_state_dict_and_reads_the_first_format():
    env = _stepped()
    collector = FalconCollector(env, env.rand_action)
    state = collector.state_dict()["env"]
    assert set(state) == set(env.state_dict())
    # The first format copied every tensor attribute, lookup tables included; one corrupt
    # checkpoint held a sonar table entry of -4294967155. It still loads: the tables are
    # rebuilt from the config, not read back.
    legacy_tensors = {k: v.clone() for k, v in vars(env.dynamics).items() if isinstance(v, torch.Tensor)}
    legacy_tensors["_sonar_code_table"][5] = -4294967155
    legacy = {"tensors": legacy_tensors, "generator": env.dynamics.generator.get_state(), "has_been_reset": True}
    other = MinefieldEnv(backend="numba", seed=3, **KW)
    load_env_state(other, legacy)
    fresh = MinefieldEnv(backend="numba", seed=3, **KW)
    assert torch.equal(other.dynamics._sonar_code_table, fresh.dynamics._sonar_code_table)
    for x, y in zip(_play(env, 20, seed=4), _play(other, 20, seed=4), strict=True):
        assert torch.equal(x, y)
    assert env_state(torch.nn.Module()) == {}  # type: ignore[arg-type]


def test_serial_env_saves_and_loads_each_worker():
    from torchrl.envs import SerialEnv

    a = SerialEnv(2, lambda: MinefieldEnv(num_envs=2, n_agents=2, seed=0))
    a.reset()
    a.set_seed(3)
    a.reset()
    state = a.state_dict()
    assert set(state) == {"worker0", "worker1"} and state["worker0"]["format"] == STATE_FORMAT
    b = SerialEnv(2, lambda: MinefieldEnv(num_envs=2, n_agents=2, seed=9))
    b.reset()
    b.load_state_dict(state)
    for k in range(2):
        assert torch.equal(a._envs[k].dynamics.pos, b._envs[k].dynamics.pos)
        assert torch.equal(a._envs[k].dynamics.generator.get_state(), b._envs[k].dynamics.generator.get_state())
