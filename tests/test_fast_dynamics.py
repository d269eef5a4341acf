"""The numba backend of MinefieldDynamics against the torch path, side by side from one seed.

Every state tensor (public state, trails, generator-driven placement and prey moves) must
be equal after every step and every (partial) reset: exactly, floats included, since both
backends read the same lookup tables.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from torchrl_falcon.collector import env_state, load_env_state
from torchrl_falcon.config import ConfigError, from_dict
from torchrl_falcon.envs import (
    MinefieldConfig,
    MinefieldDynamics,
    MinefieldEnv,
    Outcome,
    fast_dynamics,
)
from torchrl_falcon.envs import dynamics as dynamics_module
from torchrl_falcon.envs.dynamics import resolve_backend

# _mask is the action-mask cache: the numba step fills it eagerly, torch on demand.
_CACHES = {"_mask"}


def _pair(**kwargs) -> tuple[MinefieldDynamics, MinefieldDynamics]:
    ref = MinefieldDynamics(MinefieldConfig(backend="torch", **kwargs))
    fast = MinefieldDynamics(MinefieldConfig(backend="numba", **kwargs))
    assert (ref.backend, fast.backend) == ("torch", "numba")
    return ref, fast


def _assert_same(ref: MinefieldDynamics, fast: MinefieldDynamics, where: str) -> None:
    names = {k for k, v in vars(ref).items() if isinstance(v, torch.Tensor)} - _CACHES
    assert names == {k for k, v in vars(fast).items() if isinstance(v, torch.Tensor)} - _CACHES
    for name in sorted(names):
        a, b = getattr(ref, name), getattr(fast, name)
        assert a.dtype == b.dtype and a.shape == b.shape, (where, name)
        assert torch.equal(a, b), (where, name, a, b)
    assert torch.equal(ref.action_mask(), fast.action_mask()), where
    assert torch.equal(ref.generator.get_state(), fast.generator.get_state()), where


def _run(ref, fast, steps: int, seed: int, any_action: bool = False) -> torch.Tensor:
    """Random play on both; returns the count of each Outcome seen at trial ends."""
    gen = torch.Generator().manual_seed(seed)
    ref.reset()
    fast.reset()
    _assert_same(ref, fast, "first reset")
    seen = torch.zeros(len(Outcome), dtype=torch.long)
    B, n = ref.num_envs, ref.n_agents
    for s in range(steps):
        if any_action:  # masked moves included (masked_action="noop" / check_actions=False)
            action = torch.randint(0, 5, (B, n), generator=gen)
        else:
            scores = torch.rand(B, n, 5, generator=gen)
            action = torch.where(ref.action_mask(), scores, -1.0).argmax(-1)
        r_ref, r_fast = ref.step(action), fast.step(action)
        assert torch.equal(r_ref, r_fast), s
        _assert_same(ref, fast, f"step {s}")
        done = ref.stats_valid
        if bool(done.any()):
            seen += torch.bincount(ref.outcome[done].reshape(-1), minlength=len(Outcome))
            # A partial reset of the finished fields (every field now and then).
            mask = torch.ones_like(done) if s % 97 == 0 else done.clone()
            ref.reset(mask)
            fast.reset(mask.clone())
            _assert_same(ref, fast, f"reset after step {s}")
    return seen


@pytest.mark.parametrize("num_envs", [1, 16])
@pytest.mark.parametrize("n_agents", [1, 2, 8])
@pytest.mark.parametrize("task", ["navigation", "pursuit"])
@pytest.mark.parametrize("reward_mode", ["immediate", "delayed"])
def test_numba_matches_torch_under_random_play(num_envs, n_agents, task, reward_mode):
    seed = 1000 * n_agents + 10 * num_envs + (task == "pursuit")
    ref, fast = _pair(
        num_envs=num_envs, n_agents=n_agents, task=task, reward_mode=reward_mode, seed=seed
    )
    seen = _run(ref, fast, steps=150, seed=seed)
    assert seen.sum() > 0  # trials ended, so resets were compared


@pytest.mark.parametrize("task", ["navigation", "pursuit"])
@pytest.mark.parametrize(
    "extra",
    [
        {"masked_action": "noop"},
        {"check_actions": False, "record_trails": False},
        {"masked_action": "noop", "agent_sonar": False},
    ],
)
def test_numba_matches_torch_on_crowded_small_fields(task, extra):
    # 6 agents and 6 mines on 5x5: collisions, swaps, corners, a boxed-in prey, masked moves.
    ref, fast = _pair(
        num_envs=16, n_agents=6, grid_size=5, n_mines=6, max_steps=12, task=task, seed=7, **extra
    )
    seen = _run(ref, fast, steps=150, seed=3, any_action=True)
    assert seen[Outcome.COLLISION] > 0 and seen[Outcome.MINE] > 0 and seen[Outcome.TIMEOUT] > 0
    if task == "pursuit":
        assert seen[Outcome.TEAM_CAPTURE] > 0


@pytest.mark.parametrize("move_order", ["simultaneous", "sequential"])
@pytest.mark.parametrize(
    "extra",
    [
        {"sonar_coding": "inverse"},
        {"timeout_reward": "zero", "reward_mode": "delayed"},
        {"timeout_reward": "zero", "task": "pursuit"},
        {"obs_parts": ["mine_sonar", "target_bearing"], "sonar_coding": "inverse", "timeout_reward": "zero"},
        {"obs_parts": ["agent_sonar", "target_range"], "agent_sonar_range": 2},
        {"obs_parts": ["target_bearing"], "task": "pursuit"},
    ],
)
def test_numba_matches_torch_with_the_java_options(move_order, extra):
    """The Java navigator's options (sonar_coding, timeout_reward, obs_parts): bitwise equal."""
    ref, fast = _pair(
        num_envs=16, n_agents=4, grid_size=6, n_mines=5, max_steps=10, seed=11, move_order=move_order,
        masked_action="noop", **extra,
    )
    assert ref.obs_dim == fast.obs_dim == sum(sl.stop - sl.start for sl in ref.parts.values())
    seen = _run(ref, fast, steps=120, seed=4, any_action=True)
    assert seen[Outcome.TIMEOUT] > 0 and seen[Outcome.MINE] > 0


def test_numba_matches_torch_after_set_state_and_corner_turns():
    ref, fast = _pair(num_envs=2, n_agents=3, seed=0, masked_action="noop")  # field 0 is random
    ref.reset()
    fast.reset()
    mines = torch.zeros(16, 16, dtype=torch.bool)
    mines[0, 2] = mines[5, 5] = mines[1, 1] = True
    mines.view(-1)[100:115] = True  # more mines than n_mines: set_state widens the list
    for d in (ref, fast):
        # Agent 0 in the corner facing it (all moves leave the grid: it turns in place).
        d.set_state(mines, (15, 15), [(0, 0), (4, 4), (4, 5)], [7, 2, 6], field=1)
    _assert_same(ref, fast, "set_state")
    # Field 1: agent 0 turns left in place (to SW), then moves S; agents 1 and 2 swap.
    for step, action in enumerate(([[2, 2, 2], [0, 2, 2]], [[2, 2, 2], [1, 2, 2]])):
        a = torch.tensor(action)
        assert torch.equal(ref.step(a), fast.step(a))
        _assert_same(ref, fast, f"step {step}")
    assert fast.outcome[1].tolist() == [Outcome.RUNNING, Outcome.COLLISION, Outcome.COLLISION]
    assert fast.pos[1, 0].tolist() == [1, 0] and int(fast.heading[1, 0]) == 4  # S
    ref.reset(torch.tensor([False, True]))
    fast.reset(torch.tensor([False, True]))
    _assert_same(ref, fast, "reset of the widened field")


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (torch.tensor([[7]]), r"action 7 of agent 0 in field 0 is invalid"),
        (torch.tensor([[2]]), r"action 2 \(front\) of agent 0 in field 0 is masked"),
        (torch.tensor([[2, 2]]), r"shape"),
        (torch.tensor([[2]], dtype=torch.int32), r"dtype"),
    ],
)
def test_bad_actions_raise_the_same_error_before_any_change(action, message):
    ref, fast = _pair(seed=0)
    for d in (ref, fast):
        d.reset()
        d.set_state(torch.zeros(16, 16, dtype=torch.bool), (8, 8), [(0, 5)], [0])  # facing N
    before = {
        k: v.clone() for k, v in vars(fast).items() if isinstance(v, torch.Tensor) and k not in _CACHES
    }
    errors = []
    for d in (ref, fast):
        with pytest.raises(ValueError, match=message) as info:
            d.step(action)
        errors.append(str(info.value))
    assert errors[0] == errors[1]
    for k, v in before.items():
        assert torch.equal(getattr(fast, k), v), k


def test_step_never_writes_into_tensors_handed_out_earlier():
    _, fast = _pair(num_envs=4, n_agents=2, task="pursuit", seed=1)
    fast.reset()
    held = {k: getattr(fast, k) for k in ("obs", "pos", "heading", "target", "active", "t")}
    copies = {k: v.clone() for k, v in held.items()}
    reward = fast.step(torch.where(fast.action_mask(), 1.0, 0.0).argmax(-1))
    assert reward.data_ptr() != fast.last_reward.data_ptr()
    for k, v in held.items():
        assert torch.equal(v, copies[k]), k
        assert getattr(fast, k) is not v, k


def test_torchrl_env_and_snapshot_restore_match_across_backends():
    kwargs = {"num_envs": 8, "n_agents": 4, "task": "pursuit", "seed": 5}
    envs = [MinefieldEnv(backend="torch", **kwargs), MinefieldEnv(backend="numba", **kwargs)]
    tds = [e.reset() for e in envs]
    gen = torch.Generator().manual_seed(0)
    snapshot = None
    for s in range(60):
        scores = torch.rand(8, 4, 5, generator=gen)
        action = torch.where(tds[0]["agents", "action_mask"], scores, -1.0).argmax(-1)
        outs = []
        for k, env in enumerate(envs):
            tds[k].set(("agents", "action"), action.clone())
            out, tds[k] = env.step_and_maybe_reset(tds[k])
            outs.append(out)
        assert (outs[0] == outs[1]).all(), s
        assert (tds[0] == tds[1]).all(), s
        if s == 20:
            snapshot = env_state(envs[1])
    # A collector snapshot of the numba env restores onto it and replays the same steps.
    load_env_state(envs[1], snapshot)
    load_env_state(envs[0], snapshot)
    _assert_same(envs[0].dynamics, envs[1].dynamics, "after load_env_state")
    a = torch.where(envs[0].dynamics.action_mask(), 1.0, 0.0).argmax(-1)
    assert torch.equal(envs[0].dynamics.step(a), envs[1].dynamics.step(a))
    _assert_same(envs[0].dynamics, envs[1].dynamics, "step after load_env_state")


# ---------------------------------------------------------------- selection
def test_backend_selection():
    assert MinefieldConfig().backend == "auto"
    assert resolve_backend(MinefieldConfig()) == "numba"
    assert resolve_backend(MinefieldConfig(num_envs=4096, n_agents=8)) == "numba"
    assert resolve_backend(MinefieldConfig(backend="torch")) == "torch"
    assert MinefieldEnv(seed=0).dynamics.backend == "numba"
    assert MinefieldEnv(seed=0, backend="torch").dynamics.backend == "torch"
    cfg = MinefieldConfig(num_envs=2, backend="torch")
    assert MinefieldEnv.from_config(dataclasses.asdict(cfg)).dynamics.backend == "torch"


def test_auto_is_torch_off_the_cpu_and_numba_is_refused_there():
    assert resolve_backend(MinefieldConfig(device="cuda:0")) == "torch"  # no GPU needed to resolve
    with pytest.raises(ValueError, match=r"^backend='numba' is invalid with device='cuda:0'.*'auto' or 'torch'"):
        MinefieldConfig(device="cuda:0", backend="numba")


def test_bad_backend_names_key_value_and_choices():
    with pytest.raises(ValueError, match=r"^backend='jax' is invalid: allowed values are \['auto', 'torch', 'numba'\]"):
        MinefieldConfig(backend="jax")
    with pytest.raises(ConfigError, match=r"backend.*'jax'.*'auto'.*'torch'.*'numba'"):
        from_dict(MinefieldConfig, {"backend": "jax"})


def test_without_numba_auto_falls_back_and_numba_names_the_fix(monkeypatch):
    monkeypatch.setattr(fast_dynamics, "numba", None)
    monkeypatch.setattr(fast_dynamics, "_IMPORT_ERROR", ImportError("No module named 'numba'"))
    assert resolve_backend(MinefieldConfig()) == "torch"
    assert MinefieldDynamics(MinefieldConfig(seed=0)).backend == "torch"
    with pytest.raises(ImportError, match=r"backend='numba' needs the numba package.*pip install"):
        MinefieldDynamics(MinefieldConfig(backend="numba"))


def test_auto_respects_the_batch_limit(monkeypatch):
    monkeypatch.setattr(dynamics_module, "AUTO_NUMBA_MAX_ENVS", 64)
    assert resolve_backend(MinefieldConfig(num_envs=64)) == "numba"
    assert resolve_backend(MinefieldConfig(num_envs=65)) == "torch"
    assert resolve_backend(MinefieldConfig(num_envs=65, backend="numba")) == "numba"


# ---------------------------------------------------------------- move_order="sequential"
def _pair_sequential(**kwargs) -> tuple[MinefieldDynamics, MinefieldDynamics]:
    """A torch/numba pair in sequential mode whose numba side counts its kernel calls."""
    ref, fast = _pair(move_order="sequential", **kwargs)
    kernel = fast._fast.step_sequential
    fast.kernel_calls = 0

    def counted(*args):
        fast.kernel_calls += 1
        return kernel(*args)

    fast._fast.step_sequential = counted  # the numba side must run its kernel, not the torch rules
    return ref, fast


def _step_both(ref, fast, action: torch.Tensor, where: str) -> torch.Tensor:
    assert torch.equal(ref.acting(), fast.acting()), where
    calls = fast.kernel_calls
    r_ref, r_fast = ref.step(action.clone()), fast.step(action.clone())
    assert fast.kernel_calls == calls + 1, where
    assert torch.equal(r_ref, r_fast), (where, r_ref, r_fast)
    _assert_same(ref, fast, where)
    return r_ref


def _run_sequential(ref, fast, steps: int, seed: int, any_action: bool = False) -> torch.Tensor:
    """Random sequential play on both; returns the count of each Outcome seen at trial ends.

    The movers play random allowed actions (``any_action``: any action, masked ones
    included); the other agents' actions are random, masked ones included (ignored).
    """
    gen = torch.Generator().manual_seed(seed)
    ref.reset()
    fast.reset()
    _assert_same(ref, fast, "first reset")
    seen = torch.zeros(len(Outcome), dtype=torch.long)
    B, n = ref.num_envs, ref.n_agents
    for s in range(steps):
        wild = torch.randint(0, 5, (B, n), generator=gen)
        scores = torch.rand(B, n, 5, generator=gen)
        allowed = torch.where(ref.action_mask(), scores, -1.0).argmax(-1)
        action = wild if any_action else torch.where(ref.acting(), allowed, wild)
        _step_both(ref, fast, action, f"step {s}")
        # One mover per running field, and it is still active or its move just ended it.
        assert bool((ref.acting().sum(-1) == ref.active.any(-1).long()).all()), s
        done = ref.stats_valid
        if bool(done.any()):
            seen += torch.bincount(ref.outcome[done].reshape(-1), minlength=len(Outcome))
            mask = torch.ones_like(done) if s % 397 == 0 else done.clone()
            ref.reset(mask)
            fast.reset(mask.clone())
            _assert_same(ref, fast, f"reset after step {s}")
    return seen


@pytest.mark.parametrize(
    ("task", "n_agents", "reward_mode", "extra"),
    [
        ("navigation", 1, "immediate", {}),
        ("navigation", 2, "delayed", {"agent_sonar_range": 1}),
        ("navigation", 4, "immediate", {"record_trails": False}),
        ("navigation", 8, "delayed", {}),
        ("pursuit", 1, "delayed", {"record_trails": False}),
        ("pursuit", 2, "immediate", {}),
        ("pursuit", 4, "delayed", {"agent_sonar_range": 1}),
        ("pursuit", 8, "immediate", {"agent_sonar_range": 1, "record_trails": False}),
    ],
)
def test_numba_matches_torch_in_sequential_mode_under_random_play(task, n_agents, reward_mode, extra):
    seed = 100 * n_agents + (task == "pursuit")
    ref, fast = _pair_sequential(
        num_envs=16, n_agents=n_agents, task=task, reward_mode=reward_mode, seed=seed, **extra
    )
    seen = _run_sequential(ref, fast, steps=2000, seed=seed)
    assert seen.sum() > 16  # trials ended, so resets were compared
    assert seen[Outcome.SUCCESS] > 0 and seen[Outcome.MINE] > 0


@pytest.mark.parametrize("task", ["navigation", "pursuit"])
@pytest.mark.parametrize(
    "extra",
    [
        {"masked_action": "noop", "reward_mode": "delayed"},
        {"check_actions": False, "record_trails": False},
        {"masked_action": "noop", "agent_sonar_range": 1},
        {"masked_action": "noop", "agent_sonar": False},
    ],
)
def test_numba_matches_torch_in_sequential_mode_on_crowded_small_fields(task, extra):
    # 6 agents and 6 mines on 5x5: collisions, corners, a boxed-in prey, masked moves.
    ref, fast = _pair_sequential(
        num_envs=32, n_agents=6, grid_size=5, n_mines=6, max_steps=6, task=task, seed=11, **extra
    )
    seen = _run_sequential(ref, fast, steps=800, seed=5, any_action=True)
    for outcome in (Outcome.SUCCESS, Outcome.MINE, Outcome.COLLISION, Outcome.TIMEOUT):
        assert seen[outcome] > 0, outcome
    if task == "pursuit":
        assert seen[Outcome.TEAM_CAPTURE] > 0


def _hand_built(n_agents: int, pos, heading, target=(15, 15), mines=(), **kwargs):
    ref, fast = _pair_sequential(n_agents=n_agents, seed=0, **kwargs)
    grid = torch.zeros(16, 16, dtype=torch.bool)
    for cell in mines:
        grid[cell] = True
    for d in (ref, fast):
        d.reset()
        d.set_state(grid, target, pos, heading)
    _assert_same(ref, fast, "set_state")
    return ref, fast


@pytest.mark.parametrize("extra", [{}, {"agent_sonar_range": 1, "record_trails": False}])
def test_sequential_collision_hand_built(extra):
    # Agent 0 (facing E) moves onto agent 1's cell: both fail; agent 2 plays on alone, and
    # walking over the two done agents' cell is no collision.
    ref, fast = _hand_built(3, [(4, 4), (4, 5), (4, 7)], [2, 6, 6], **extra)
    r = _step_both(ref, fast, torch.tensor([[2, 0, 0]]), "collision")
    assert fast.outcome[0].tolist() == [Outcome.COLLISION, Outcome.COLLISION, Outcome.RUNNING]
    assert r[0].tolist() == [0.0, 0.0, 0.0] and fast.terminated[0].tolist() == [True, True, False]
    assert int(fast.turn[0]) == 2 and fast.pos[0, 0].tolist() == [4, 5]
    for s in range(2):  # agent 2 moves W twice, onto (4, 5)
        _step_both(ref, fast, torch.tensor([[2, 2, 2]]), f"walk {s}")
        assert int(fast.turn[0]) == 2
    assert fast.pos[0, 2].tolist() == [4, 5] and fast.outcome[0, 2] == Outcome.RUNNING
    assert fast.t.tolist() == [2] and fast.steps[0].tolist() == [1, 0, 2]


def test_sequential_collision_with_an_agent_that_moved_earlier_in_the_round():
    # Agent 0 moves E to (4, 5); then agent 1 (facing W from (4, 6)) moves onto it: both
    # fail; agent 2 is next; the field ends when it steps on the mine.
    ref, fast = _hand_built(3, [(4, 4), (4, 6), (9, 9)], [2, 6, 4], mines=[(10, 9)])
    _step_both(ref, fast, torch.tensor([[2, 2, 2]]), "agent 0 moves")
    assert int(fast.turn[0]) == 1 and fast.outcome[0].tolist() == [0, 0, 0]
    _step_both(ref, fast, torch.tensor([[2, 2, 2]]), "agent 1 collides")
    assert fast.outcome[0].tolist() == [Outcome.COLLISION, Outcome.COLLISION, Outcome.RUNNING]
    assert int(fast.turn[0]) == 2
    _step_both(ref, fast, torch.tensor([[2, 2, 2]]), "agent 2 on the mine")
    assert fast.outcome[0, 2] == Outcome.MINE and bool(fast.stats_valid[0])
    assert int(fast.turn[0]) == 0 and not fast.active.any()
    _step_both(ref, fast, torch.tensor([[2, 2, 2]]), "done field")  # absorbing


@pytest.mark.parametrize("reward_mode", ["immediate", "delayed"])
def test_sequential_capture_by_the_last_mover_of_the_round(reward_mode):
    # The prey only moves at the round's end, so agent 1 (facing E) catches it next to it.
    ref, fast = _hand_built(
        3, [(2, 2), (8, 7), (12, 3)], [4, 2, 0], target=(8, 8), task="pursuit", reward_mode=reward_mode
    )
    r = _step_both(ref, fast, torch.tensor([[2, 2, 2]]), "agent 0 moves")
    assert fast.target[0].tolist() == [8, 8] and int(fast.turn[0]) == 1
    assert (r[0, 0] > 0) == (reward_mode == "immediate") and r[0, 1:].tolist() == [0.0, 0.0]
    r = _step_both(ref, fast, torch.tensor([[2, 2, 2]]), "agent 1 captures")
    assert fast.outcome[0].tolist() == [Outcome.TEAM_CAPTURE, Outcome.SUCCESS, Outcome.TEAM_CAPTURE]
    assert r[0, 1] == 1.0 and r[0, 0] > 0 and r[0, 2] > 0  # team capture: the utility
    assert bool(fast.stats_valid[0]) and int(fast.turn[0]) == 0


def test_sequential_prey_moves_at_the_round_end_only():
    ref, fast = _hand_built(2, [(2, 2), (12, 12)], [4, 0], target=(8, 8), task="pursuit")
    for s in range(8):
        before = fast.target.clone()
        _step_both(ref, fast, torch.tensor([[2, 2]]), f"step {s}")
        if s % 2 == 0:  # agent 0 moved, agent 1 still to go: the prey waits
            assert torch.equal(fast.target, before)
    assert not torch.equal(fast.target, fast.target_start)  # it did move at some round end


@pytest.mark.parametrize("reward_mode", ["immediate", "delayed"])
def test_sequential_timeout_after_the_movers_max_steps_th_move(reward_mode):
    ref, fast = _hand_built(
        3, [(8, 2), (8, 6), (8, 10)], [4, 4, 4], max_steps=2, reward_mode=reward_mode
    )
    turns, rewards = [], []
    for s in range(6):
        turns.append(int(fast.turn[0]))
        rewards.append(_step_both(ref, fast, torch.tensor([[2, 2, 2]]), f"step {s}")[0])
    assert turns == [0, 1, 2, 0, 1, 2]
    assert fast.outcome[0].tolist() == [Outcome.TIMEOUT] * 3
    assert fast.truncated[0].all() and not fast.terminated[0].any() and bool(fast.stats_valid[0])
    assert fast.t.tolist() == [2] and fast.steps[0].tolist() == [2, 2, 2]
    for s in range(3):  # first round: utility only in immediate mode; second: the timeout's utility
        assert (rewards[s][s] > 0) == (reward_mode == "immediate")
        assert rewards[3 + s][s] > 0 and int((rewards[3 + s] != 0).sum()) == 1


def test_sequential_corner_turn_noop_and_timeout_of_one_agent():
    # Agent 0 in the corner facing it turns in place; agent 1's masked move is a no-op;
    # agent 0 times out while agent 1 collides with agent 2 in the same round.
    ref, fast = _hand_built(
        3, [(0, 0), (0, 8), (1, 8)], [7, 0, 0], max_steps=2, masked_action="noop"
    )
    _step_both(ref, fast, torch.tensor([[0, 4, 4]]), "corner turn")
    assert fast.pos[0, 0].tolist() == [0, 0] and int(fast.heading[0, 0]) == 5
    _step_both(ref, fast, torch.tensor([[4, 2, 4]]), "noop")
    assert fast.pos[0, 1].tolist() == [0, 8] and int(fast.heading[0, 1]) == 0
    _step_both(ref, fast, torch.tensor([[2, 2, 2]]), "agent 2 moves N onto agent 1")
    assert fast.outcome[0].tolist() == [Outcome.RUNNING, Outcome.COLLISION, Outcome.COLLISION]
    assert int(fast.turn[0]) == 0
    _step_both(ref, fast, torch.tensor([[2, 2, 2]]), "agent 0 times out")
    assert fast.outcome[0].tolist() == [Outcome.TIMEOUT, Outcome.COLLISION, Outcome.COLLISION]
    assert bool(fast.stats_valid[0])


def test_sequential_checks_only_the_movers_action_on_both_backends():
    ref, fast = _hand_built(2, [(0, 5), (0, 8)], [0, 0])  # both facing N on the top row
    # Agent 1's masked action is ignored (not its turn); agent 0 moves W.
    _step_both(ref, fast, torch.tensor([[0, 2]]), "agent 0 moves")
    errors = []
    for d in (ref, fast):
        with pytest.raises(ValueError, match=r"action 2 \(front\) of agent 1 in field 0 is masked") as info:
            d.step(torch.tensor([[2, 2]]))
        errors.append(str(info.value))
    assert errors[0] == errors[1]
    _assert_same(ref, fast, "after the error")


def test_torchrl_env_matches_across_backends_in_sequential_mode():
    kwargs = {"num_envs": 8, "n_agents": 4, "task": "pursuit", "seed": 3, "move_order": "sequential"}
    envs = [MinefieldEnv(backend="torch", **kwargs), MinefieldEnv(backend="numba", **kwargs)]
    tds = [e.reset() for e in envs]
    gen = torch.Generator().manual_seed(0)
    for s in range(300):
        scores = torch.rand(8, 4, 5, generator=gen)
        action = torch.where(tds[0]["agents", "action_mask"], scores, -1.0).argmax(-1)
        outs = []
        for k, env in enumerate(envs):
            tds[k].set(("agents", "action"), action.clone())
            out, tds[k] = env.step_and_maybe_reset(tds[k])
            outs.append(out)
        assert (outs[0] == outs[1]).all(), s
        assert (tds[0] == tds[1]).all(), s
    _assert_same(envs[0].dynamics, envs[1].dynamics, "end")
