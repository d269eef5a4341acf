"""TorchRL contract of MinefieldEnv: specs, keys, resets, seeding, batched wrappers, bad input."""

from __future__ import annotations

import dataclasses
import functools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from torchrl_falcon.envs import MinefieldConfig, MinefieldEnv, Outcome, masked_random_action
from torchrl_falcon.envs.testing import act, current, make_env, place


def random_policy() -> TensorDictModule:
    return TensorDictModule(
        masked_random_action, in_keys=[("agents", "action_mask")], out_keys=[("agents", "action")]
    )


@pytest.mark.parametrize("n_agents", [1, 8])
@pytest.mark.parametrize("task", ["navigation", "pursuit"])
def test_check_env_specs(n_agents, task):
    env = MinefieldEnv(num_envs=3, n_agents=n_agents, task=task, seed=0)
    check_env_specs(env, seed=0)


def test_keys_shapes_and_dtypes():
    env = MinefieldEnv(num_envs=4, n_agents=8, seed=0)
    assert env.action_key == ("agents", "action")
    td = env.reset()
    td = env.step(env.rand_action(td))
    nxt = td["next"]
    assert td["agents", "action"].shape == (4, 8) and td["agents", "action"].dtype == torch.int64
    assert nxt["agents", "observation"].shape == (4, 8, 19)
    assert nxt["agents", "action_mask"].shape == (4, 8, 5)
    assert nxt["agents", "action_mask"].dtype == torch.bool
    assert nxt["agents", "mask"].shape == (4, 8) and nxt["agents", "mask"].dtype == torch.bool
    assert nxt["agents", "reward"].shape == (4, 8, 1)
    for key in ("done", "terminated", "truncated"):
        assert nxt["agents", key].shape == (4, 8, 1)
        assert nxt[key].shape == (4, 1)
    assert nxt["stats", "valid"].shape == (4, 1)
    for key in ("outcome", "steps", "start_dist"):
        assert nxt["stats", key].shape == (4, 8) and nxt["stats", key].dtype == torch.int64
    assert set(env.observation_parts) <= set(nxt["agents"].keys())


@pytest.mark.parametrize("n_agents", [1, 2])
@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_returned_tensors_are_fresh(n_agents, backend):
    # The snapshot hands out the state tensors, the action mask and the acting flags without a
    # copy: a later step or reset must never write into them.
    env = MinefieldEnv(num_envs=2, n_agents=n_agents, seed=0, max_steps=5, backend=backend)
    td = env.reset()
    reset_tensors = [(v, v.clone()) for v in td.values(True, True)]
    saved = []
    ends = 0
    for _ in range(12):  # crosses two trial ends, so resets run too
        out = env.step(env.rand_action(td))
        saved.append((out, out.clone()))  # before the reset of the fields that ended at this step
        ends += int(out["next", "done"].sum())
        td = env.maybe_reset(env.step_mdp(out))
    assert ends >= 2
    for k, (out, copy) in enumerate(saved):
        assert (out == copy).all(), f"step {k} was modified by later steps or resets"
    assert all(torch.equal(v, c) for v, c in reset_tensors)
    obs = [o["next", "agents", "observation"] for o, _ in saved[0:2]]
    assert not torch.equal(obs[0], obs[1])


@pytest.mark.parametrize("n_agents", [1, 3])
def test_root_done_flags_are_the_fields_flags(n_agents):
    # One agent takes a shortcut (no reduction over the agent dim): same flags as the dynamics'.
    env = MinefieldEnv(num_envs=4, n_agents=n_agents, grid_size=6, n_mines=4, seed=2, max_steps=4)
    td = env.reset()
    ends = 0
    for _ in range(40):
        out, td = env.step_and_maybe_reset(env.rand_action(td))
        nxt = out["next"]  # the step's own entries (before the reset of the ended fields)
        assert torch.equal(nxt["done"].squeeze(-1), nxt["terminated"].squeeze(-1) | nxt["truncated"].squeeze(-1))
        field_done = ~nxt["agents", "mask"].any(-1)
        assert torch.equal(nxt["done"].squeeze(-1), field_done)
        timed_out = nxt["agents", "truncated"].squeeze(-1).any(-1)
        assert torch.equal(nxt["truncated"].squeeze(-1), field_done & timed_out)
        assert torch.equal(nxt["terminated"].squeeze(-1), field_done & ~timed_out)
        ends += int(nxt["done"].sum())
    assert ends >= 4
    d = env.dynamics  # and on the current state, against the dynamics' properties
    snap = env.snapshot()
    assert torch.equal(snap["done"].squeeze(-1), d.field_done)
    assert torch.equal(snap["terminated"].squeeze(-1), d.field_terminated)
    assert torch.equal(snap["truncated"].squeeze(-1), d.field_truncated)


def test_rollout_data_matches_a_manual_replay():
    env = MinefieldEnv(num_envs=2, n_agents=2, seed=4, max_steps=6)
    data = env.rollout(15, break_when_any_done=False)
    replay = MinefieldEnv(num_envs=2, n_agents=2, seed=4, max_steps=6)
    td = replay.reset()
    for k in range(15):
        td.set(("agents", "action"), data[:, k]["agents", "action"])
        out, td = replay.step_and_maybe_reset(td)
        for key in (("agents", "observation"), ("agents", "reward"), ("stats", "valid"), "done"):
            assert torch.equal(out["next", key], data[:, k]["next", key]), (k, key)


def test_partial_reset_only_touches_requested_fields():
    env = make_env(num_envs=3)
    for field in (0, 2):  # fields that keep running: open ground ahead
        place(env, pos=[(8, 3)], target=(8, 12), mines=[(0, 0)], headings=["E"], field=field)
    place(env, pos=[(5, 5)], target=(5, 6), headings=["E"], field=1)  # succeeds at once
    mines_before = env.dynamics.mines.clone()
    nxt = act(env, [[2], [2], [2]])
    assert nxt["done"][:, 0].tolist() == [False, True, False]
    d = env.dynamics
    kept = {k: getattr(d, k).clone() for k in ("pos", "heading", "target", "mines", "t", "steps")}
    td = nxt.clone().set("_reset", nxt["done"].clone())
    out = env.reset(td)
    assert not out["done"].any() and not out["agents", "done"].any()
    for k, v in kept.items():
        assert torch.equal(getattr(d, k)[[0, 2]], v[[0, 2]]), k
    assert d.t[1].item() == 0 and d.active[1].all() and d.steps[1].item() == 0
    assert d.mines[1].sum().item() == 10 and not torch.equal(d.mines[1], mines_before[1])
    assert torch.equal(out["agents", "observation"][[0, 2]], nxt["agents", "observation"][[0, 2]])
    assert not out["stats", "valid"][1, 0]
    # The fields that kept running continue from where they were.
    nxt = act(env, [[2], [d.action_mask()[1, 0].nonzero()[0].item()], [2]])
    assert d.pos[0, 0].tolist() == [8, 5] and d.t[0].item() == 2


def test_partial_reset_keeps_absorbing_agents_of_other_fields():
    env = make_env(num_envs=2, n_agents=2)
    place(env, pos=[(5, 5), (12, 12)], target=(0, 15), mines=[(5, 6)], headings=["E", "W"], field=0)
    place(env, pos=[(5, 5), (5, 7)], target=(0, 15), headings=["E", "W"], field=1)
    nxt = act(env, [[2, 2], [2, 2]])  # field 0: agent 0 dies; field 1: both collide
    assert nxt["done"][:, 0].tolist() == [False, True]
    td = nxt.clone().set("_reset", nxt["done"].clone())
    td.set(("agents", "_reset"), nxt["agents", "done"].clone())
    out = env.reset(td)
    assert out["agents", "done"][0, :, 0].tolist() == [True, False]  # still absorbing
    assert not out["agents", "done"][1].any()


def test_seeding_gives_identical_fields_and_set_seed_reseeds():
    def trace(env, steps=30):
        td = env.reset()
        gen = torch.Generator().manual_seed(123)
        out = []
        for _ in range(steps):
            td.set(("agents", "action"), masked_random_action(td["agents", "action_mask"], gen))
            step, td = env.step_and_maybe_reset(td)
            d = env.dynamics
            out += [
                step["next", "agents", "observation"].clone(),
                d.mines.clone(),
                d.target.clone(),
            ]
        return out

    kw = dict(num_envs=4, n_agents=2, task="pursuit", max_steps=10)
    a = trace(MinefieldEnv(seed=7, **kw))
    b = trace(MinefieldEnv(seed=7, **kw))
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    c = trace(MinefieldEnv(seed=8, **kw))
    assert not all(torch.equal(x, y) for x, y in zip(a, c, strict=True))
    env = MinefieldEnv(seed=999, **kw)
    env.set_seed(7)
    d = trace(env)
    assert all(torch.equal(x, y) for x, y in zip(a, d, strict=True))


def test_serial_env_rollout():
    env = SerialEnv(2, functools.partial(MinefieldEnv, num_envs=3, n_agents=2, max_steps=8))
    env.set_seed(0)
    data = env.rollout(20, random_policy(), break_when_any_done=False)
    assert data.shape == (2, 3, 20)
    assert data["next", "stats", "valid"].any()
    valid = data["next", "stats", "valid"].squeeze(-1)
    assert (data["next", "stats", "outcome"][valid] > 0).all()
    env.close()


def test_collector_over_parallel_env_carries_stats():
    env = ParallelEnv(2, functools.partial(MinefieldEnv, num_envs=4, n_agents=2, max_steps=6))
    env.set_seed(1)
    collector = Collector(
        env,
        random_policy(),
        frames_per_batch=2 * 4 * 10,
        total_frames=2 * 4 * 20,
        auto_register_policy_transforms=False,
    )
    batches = list(collector)
    collector.shutdown()  # also closes the ParallelEnv
    assert len(batches) == 2
    batch = batches[0].reshape(-1)
    valid = batch["next", "stats", "valid"].squeeze(-1)
    assert valid.any()
    # At each trial end every agent carries a final outcome; the field is done.
    assert (batch["next", "stats", "outcome"][valid] != Outcome.RUNNING).all()
    assert batch["next", "done"].squeeze(-1)[valid].all()
    assert torch.equal(valid, batch["next", "done"].squeeze(-1))


# ---------------------------------------------------------------- bad input
@pytest.mark.parametrize("bad", [5, -1, 17])
def test_action_out_of_range_names_agent_and_field(bad):
    env = make_env(num_envs=3, n_agents=2)
    actions = env.rand_action()["agents", "action"].clone()
    actions[2, 1] = bad
    with pytest.raises(ValueError, match=r"agent 1 in field 2"):
        env.step(TensorDict({("agents", "action"): actions}, batch_size=[3]))


@pytest.mark.parametrize(
    "action",
    [
        torch.zeros(3, 2, 1, dtype=torch.int64),
        torch.zeros(3, 5, dtype=torch.int64),
        torch.zeros(3, 2, 5, dtype=torch.int64),
        torch.zeros(3, dtype=torch.int64),
    ],
)
def test_action_of_wrong_shape_raises(action):
    env = make_env(num_envs=3, n_agents=2)
    with pytest.raises(ValueError, match=r"shape \[num_envs, n_agents\] = \[3, 2\]"):
        env.step(TensorDict({("agents", "action"): action}, batch_size=[3]))


def test_action_shape_checked_by_the_dynamics():
    env = make_env(num_envs=3, n_agents=2)
    with pytest.raises(ValueError, match=r"shape \[num_envs, n_agents\] = \[3, 2\]"):
        env.dynamics.step(torch.zeros(3, 2, 1, dtype=torch.int64))


@pytest.mark.parametrize("dtype", [torch.float32, torch.int32, torch.bool])
def test_action_of_wrong_dtype_raises(dtype):
    env = make_env(num_envs=3, n_agents=2)
    with pytest.raises(ValueError, match="dtype"):
        env.step(TensorDict({("agents", "action"): torch.zeros(3, 2, dtype=dtype)}, batch_size=[3]))


def test_masked_action_raises_naming_agent_and_field():
    env = make_env(num_envs=2, n_agents=2)
    place(env, pos=[(9, 9), (0, 7)], target=(12, 3), headings=["N", "N"], field=1)
    place(env, pos=[(9, 9), (4, 4)], target=(12, 3), headings=["N", "N"], field=0)
    with pytest.raises(ValueError, match=r"agent 1 in field 1 is masked"):
        act(env, [[2, 2], [2, 2]])
    # Nothing moved: the check runs before the dynamics change any state.
    assert env.dynamics.pos[1, 1].tolist() == [0, 7] and env.dynamics.t.tolist() == [0, 0]


def test_done_agents_actions_are_not_mask_checked():
    env = make_env(n_agents=2)
    place(env, pos=[(0, 6), (9, 9)], target=(12, 3), mines=[(0, 7)], headings=["E", "N"])
    act(env, [2, 2])  # agent 0 dies on (0,7); facing E at the top row, N is off-grid
    act(env, [0, 2])  # left (N) would be masked for an active agent: ignored here


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"num_envs": 0}, "num_envs"),
        ({"n_agents": 0}, "n_agents"),
        ({"n_agents": 2.0}, "n_agents"),
        ({"grid_size": 1}, "grid_size"),
        ({"n_mines": -1}, "n_mines"),
        ({"n_mines": 250, "n_agents": 8}, "n_mines"),
        ({"max_steps": 0}, "max_steps"),
        ({"task": "chase"}, "task"),
        ({"reward_mode": "sparse"}, "reward_mode"),
        ({"agent_sonar": "yes"}, "agent_sonar"),
        ({"masked_action": "ignore"}, "masked_action"),
        ({"check_actions": 1}, "check_actions"),
        ({"record_trails": None}, "record_trails"),
        ({"device": "tpu:7"}, "device"),
        ({"seed": -3}, "seed"),
        ({"seed": "abc"}, "seed"),
    ],
)
def test_every_parameter_is_validated(kwargs, name):
    with pytest.raises(ValueError, match=rf"^{name}=.* allowed values"):
        MinefieldEnv(**kwargs)
    with pytest.raises(ValueError, match=rf"^{name}="):
        MinefieldConfig(**kwargs)


def test_build_from_config_and_mapping():
    cfg = MinefieldConfig(num_envs=2, n_agents=4, task="pursuit", max_steps=12, seed=3)
    env = MinefieldEnv.from_config(cfg)
    assert env.batch_size == (2,) and env.n_agents == 4 and env.config == cfg
    env2 = MinefieldEnv(**dataclasses.asdict(cfg))
    env3 = MinefieldEnv.from_config(dataclasses.asdict(cfg))
    assert env2.config == cfg and env3.config == cfg
    torch.testing.assert_close(
        env.reset()["agents", "observation"], env2.reset()["agents", "observation"]
    )
    with pytest.raises(ValueError, match=r"unknown minefield parameter\(s\) \['grid'\]"):
        MinefieldEnv.from_config({"grid": 8})
    defaults = MinefieldConfig()
    assert (defaults.grid_size, defaults.n_mines, defaults.max_steps) == (16, 10, 30)
    assert (defaults.task, defaults.reward_mode, defaults.masked_action) == (
        "navigation",
        "immediate",
        "error",
    )


def test_observation_matches_recomputation_from_state():
    env = MinefieldEnv(num_envs=16, n_agents=4, seed=2)
    td = env.reset()
    for _ in range(8):
        td = env.step(env.rand_action(td))["next"]
        d = env.dynamics
        fresh = d.observe()
        active = d.active
        torch.testing.assert_close(td["agents", "observation"][active], fresh[active])
        assert current(env)["agents", "observation"].shape == (16, 4, 19)


@pytest.mark.parametrize("n_agents", [1, 3])
def test_snapshot_parts_rest_keeps_its_state(n_agents):
    # snapshot_parts' rest() is made later (when a reader asks): it must give the flags of the
    # state it was taken in, also after later steps and resets.
    env = MinefieldEnv(num_envs=3, n_agents=n_agents, grid_size=6, n_mines=4, seed=5, max_steps=3)
    env.reset()
    pending = []
    for _ in range(8):
        reward = env.step_tensors(env.rand_action()[("agents", "action")])
        full = {k: v.clone() for k, v in env.snapshot(reward).items()}
        entries, rest = env.snapshot_parts(reward)
        assert set(entries) | set(rest()) == set(full) and not set(entries) & set(rest())
        pending.append((full, entries, rest))
        done = full["done"].reshape(-1)
        if bool(done.any()):
            env.reset_fields(done)
    assert any(bool(f["truncated"].any()) for f, _, _ in pending)  # timeouts happened, so the flags vary
    for i, (full, entries, rest) in enumerate(pending):
        for k, v in {**entries, **rest()}.items():
            assert torch.equal(v, full[k]), f"step {i}: {k}"
