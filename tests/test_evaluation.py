"""Greedy evaluation (evaluation.Evaluator): held-out episodes, no effect on training, determinism, resume."""

from __future__ import annotations

import csv
import sys
from pathlib import Path
from typing import ClassVar

import pytest
import torch
from helpers import read_rows, strip_timing, tiny_minefield
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_falcon.config import ConfigError
from torchrl_falcon.evaluation import EVAL_COLUMNS, SEEDS_EVAL_COLUMNS, Evaluator
from torchrl_falcon.trainer import TIMING_COLUMNS, load_train_config, make_trainer

TINY = tiny_minefield("logger.tensorboard=false", "epsilon.decay=0.02", "eval.episodes=20", image_every=0)
DQN = ["algo=dqn", "agents.shared=true", "dqn.hidden=[16]", "dqn.batch_size=8", "dqn.buffer_size=500",
       "dqn.learning_starts=16", "dqn.eps_anneal=20"]


def rows(path: Path, drop=(*TIMING_COLUMNS, "eval_wall_s")) -> list[dict[str, str]]:
    return strip_timing(read_rows(path), drop)


def run(tmp_path: Path, name: str, *extra: str, **kw):
    tr = make_trainer(load_train_config(None, [*TINY, *extra]), tmp_path / name, quiet=True, stream=sys.stdout, **kw)
    return tr, tr.train()


class Constant(TensorDictModuleBase):
    """Always the same action (a policy without randomness, for hand-checked results)."""

    def __init__(self, action: int, key="action", obs="observation") -> None:
        super().__init__()
        self.action, self.key, self.obs = action, key, obs
        self.in_keys, self.out_keys = [obs], [key]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td.set(self.key, torch.full(td.get(self.obs).shape[:-1], self.action, dtype=torch.long))
        return td


class FirstAllowed(TensorDictModuleBase):
    """Minefield: every agent takes its first allowed action (no randomness)."""

    def __init__(self) -> None:
        super().__init__()
        self.in_keys, self.out_keys = [("agents", "action_mask")], [("agents", "action")]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td.set(("agents", "action"), td.get(("agents", "action_mask")).to(torch.uint8).argmax(-1))
        return td


class FrozenLakeOptimal(TensorDictModuleBase):
    """The shortest path on the deterministic 4x4 map: down, down, right, down, right, right."""

    TABLE: ClassVar[dict[int, int]] = {0: 1, 4: 1, 8: 2, 9: 1, 13: 2, 14: 2}

    def __init__(self) -> None:
        super().__init__()
        self.in_keys, self.out_keys = ["observation"], ["action"]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        cell = td.get("observation").argmax(-1)  # the one-hot input
        td.set("action", torch.tensor([self.TABLE[int(c)] for c in cell], dtype=torch.long))
        return td


# --------------------------------------------------------------------------- training is untouched
@pytest.mark.parametrize("algo", [(), DQN], ids=["falcon", "dqn"])
def test_evaluation_does_not_change_training(tmp_path, algo) -> None:
    on, _ = run(tmp_path, "on", *algo, "eval.every=10")
    off, _ = run(tmp_path, "off", *algo, "eval.every=0")
    assert rows(tmp_path / "on" / "metrics.csv") == rows(tmp_path / "off" / "metrics.csv")
    assert [int(r["trials"]) for r in rows(tmp_path / "on" / "eval.csv")] == [10, 20, 30]
    assert not (tmp_path / "off" / "eval.csv").exists()
    if algo:
        for a, b in zip(on.qnet.parameters(), off.qnet.parameters(), strict=True):
            assert torch.equal(a, b)
    else:
        n = int(on.policy.num_nodes.max())
        assert torch.equal(on.policy.num_nodes, off.policy.num_nodes)
        assert torch.equal(on.policy.falcon.art.weight[:, :n], off.policy.falcon.art.weight[:, :n])


def test_evaluate_restores_epsilon_and_generators(tmp_path) -> None:
    tr = make_trainer(load_train_config(None, [*TINY, "eval.every=10"]), tmp_path / "r", quiet=True, stream=sys.stdout)
    tr.policy.epsilon = 0.37
    gen, glob = tr.policy.falcon.generator.get_state(), torch.get_rng_state()
    a = tr.evaluate()
    b = tr.evaluate()
    assert abs(tr.policy.epsilon - 0.37) < 1e-7
    assert torch.equal(tr.policy.falcon.generator.get_state(), gen) and torch.equal(torch.get_rng_state(), glob)
    assert {k: v for k, v in a.items() if k != "eval_wall_s"} == {k: v for k, v in b.items() if k != "eval_wall_s"}
    assert a["episodes"] == 20 and 0.0 <= a["success_rate"] <= 1.0


def test_held_out_fields_do_not_depend_on_the_run_seed() -> None:
    # A policy without randomness sees the same fields, hence the same results, for any run.seed.
    results = []
    for seed in (0, 7):
        cfg = load_train_config(None, [*TINY, f"run.seed={seed}"])
        results.append(Evaluator(cfg).evaluate(FirstAllowed()))
    for r in results:
        r.pop("eval_wall_s")
    assert results[0] == results[1]
    cfg = load_train_config(None, [*TINY, "eval.seed=999"])  # other held-out fields, other numbers
    other = Evaluator(cfg).evaluate(FirstAllowed())
    other.pop("eval_wall_s")
    assert other != results[0]


def test_resume_keeps_the_evaluations(tmp_path) -> None:
    run(tmp_path, "full", "eval.every=10")

    def stop(tr) -> None:
        if tr.env_steps == 45:  # after the eval at trial 10, before the one at 20
            tr.request_stop("test stop")

    part, res = run(tmp_path, "part", "eval.every=10", callbacks=[stop])
    assert res.status == "interrupted" and len(part.eval_rows) == 1
    resumed = make_trainer(load_train_config(None, [*TINY, "eval.every=10"]), tmp_path / "part", resume=True,
                           quiet=True, stream=sys.stdout)
    assert resumed.train().status == "completed"
    assert rows(tmp_path / "part" / "eval.csv") == rows(tmp_path / "full" / "eval.csv")
    assert rows(tmp_path / "part" / "metrics.csv") == rows(tmp_path / "full" / "metrics.csv")


@pytest.mark.slow
def test_same_seed_same_evaluations(tmp_path) -> None:
    """The evaluation protocol gives the same numbers twice for the same seed (DQN, FALCON, batched seeds)."""
    for name in ("a", "b"):
        run(tmp_path, name, *DQN, "eval.every=10", "run.trials=40")
    for name in ("c", "d"):
        run(tmp_path, name, "eval.every=10", "run.trials=40")
    assert rows(tmp_path / "a" / "eval.csv") == rows(tmp_path / "b" / "eval.csv")
    assert rows(tmp_path / "c" / "eval.csv") == rows(tmp_path / "d" / "eval.csv")
    assert len(rows(tmp_path / "a" / "eval.csv")) == 4
    with (tmp_path / "a" / "eval.csv").open() as f:
        assert tuple(next(csv.reader(f))) == EVAL_COLUMNS
    for name in ("e", "f"):  # batched seeds, random tie breaks: the same numbers again for run.seed 0
        run(tmp_path, name, "env.num_envs=1", "run.seeds=3", "eval.every=10", "run.trials=40")
    assert rows(tmp_path / "e" / "eval.csv") == rows(tmp_path / "f" / "eval.csv")
    assert len(rows(tmp_path / "e" / "eval.csv")) == 12
    # and a fresh evaluation of the final networks gives the run's last evaluation of the seed(s)
    # that finished at the last step (greedy ties by index: no RNG in the actions). A seed that
    # finished earlier was evaluated then; its field and networks ran on until the slowest seed
    # finished (trainer docs: batched seeds), so its final networks have learned past that.
    g = [*TINY, "env.num_envs=1", "run.seeds=3", "eval.every=10", "run.trials=40", "falcon.tie_break=index"]
    run(tmp_path, "g", *g[len(TINY):])
    tr = make_trainer(load_train_config(None, g), tmp_path / "g", resume=True, quiet=True, stream=sys.stdout)
    last = {r["seed"]: r for r in tr.eval_rows if r["trials"] == 40}
    assert sorted(last) == [0, 1, 2]
    again = tr.evaluate()
    at_end = [a for a in again if last[a["seed"]]["env_steps"] == tr.env_steps]
    assert at_end  # the slowest seed finished at the last step
    for a in at_end:
        b = last[a["seed"]]
        assert {k: v for k, v in a.items() if k != "eval_wall_s"} == {k: v for k, v in b.items() if k != "eval_wall_s"}


# --------------------------------------------------------------------------- gym, hand-checked
GYM = ["env.kind=gym", "env.id=FrozenLake-v1", "env.kwargs={is_slippery: false}", "env.success_return=1.0",
       "eval.episodes=3"]


def test_gym_evaluation_hand_checked() -> None:
    from torchrl_falcon.gym_envs import make_gym_env

    cfg = load_train_config(None, GYM)
    ev = Evaluator(cfg, transform=make_gym_env(cfg.env).transform)
    best = ev.evaluate(FrozenLakeOptimal())
    assert (best["success_rate"], best["return"], best["length"], best["episodes"]) == (1.0, 1.0, 6.0, 3)
    # LEFT from the start cell never moves: every episode runs into the time limit (100; or eval.max_steps).
    stuck = ev.evaluate(Constant(0))
    assert (stuck["success_rate"], stuck["return"], stuck["length"]) == (0.0, 0.0, 100.0)
    cfg = load_train_config(None, [*GYM, "eval.max_steps=7"])
    short = Evaluator(cfg, transform=make_gym_env(cfg.env).transform).evaluate(Constant(0))
    assert short["length"] == 7.0


@pytest.mark.parametrize(
    ("overrides", "expect"),
    [
        (["eval.episodes=20", "eval.num_envs=3"], "eval.num_envs=3 is invalid: allowed values divide eval.episodes=20"),
        (["eval.every=-1"], "eval.every: value -1 is out of range"),
        (["eval.unit=steps"], "did you mean 'env_steps'"),
    ],
)
def test_eval_config_errors(overrides, expect) -> None:
    with pytest.raises(ConfigError, match=expect.replace("(", r"\(").replace(")", r"\)")):
        load_train_config(None, overrides)


# --------------------------------------------------------------------------- batched seeds (run.seeds)
SEEDS = ["env.num_envs=1", "run.seeds=3", "eval.every=10"]


@pytest.mark.parametrize("extra", [[], ["env.n_agents=3", "agents.shared=true", "env.move_order=sequential"]],
                         ids=["independent", "shared-sequential"])
def test_batched_seeds_evaluation_does_not_change_training(tmp_path, extra) -> None:
    on, _ = run(tmp_path, "on", *SEEDS, *extra)
    off, _ = run(tmp_path, "off", *[o for o in SEEDS if not o.startswith("eval.")], "eval.every=0", *extra)
    assert rows(tmp_path / "on" / "metrics.csv") == rows(tmp_path / "off" / "metrics.csv")
    assert torch.equal(on.policy.num_nodes, off.policy.num_nodes)
    n = int(on.policy.num_nodes.max())
    assert torch.equal(on.policy.falcon.art.weight[:, :n], off.policy.falcon.art.weight[:, :n])
    ev = rows(tmp_path / "on" / "eval.csv")
    # one row per seed and evaluation point (10, 20, 30 trials), each seed evaluated when its own
    # trials reach the point (a seed with shorter trials earlier: not in seed order)
    assert sorted((int(r["trials"]), int(r["seed"])) for r in ev) == [(t, k) for t in (10, 20, 30) for k in range(3)]
    assert all(int(r["seed_trials"]) == int(r["trials"]) for r in ev)
    assert [int(r["env_steps"]) for r in ev] == sorted(int(r["env_steps"]) for r in ev)  # written as they happen
    assert all(int(r["episodes"]) == 20 for r in ev)
    with (tmp_path / "on" / "eval.csv").open() as f:
        assert tuple(next(csv.reader(f))) == SEEDS_EVAL_COLUMNS


@pytest.mark.parametrize("extra", [[], ["env.n_agents=3", "agents.shared=true", "env.move_order=sequential"]],
                         ids=["independent", "shared-sequential"])
def test_batched_seed_evaluation_equals_a_lone_network_evaluation(tmp_path, extra) -> None:
    """tie_break: index (greedy actions without RNG): every evaluation of seed k in the batched run
    is exactly a single-run Evaluator's evaluation of a lone policy holding seed k's networks
    after field k's transitions up to that evaluation: each seed is evaluated at its own trial
    count, with no training past the point (a seed with shorter trials is not evaluated later)."""
    from torchrl_falcon.objectives import FalconLoss
    from torchrl_falcon.trainer import make_env, make_policy

    cfg = load_train_config(None, [*TINY, *SEEDS, "falcon.tie_break=index", *extra])
    tr = make_trainer(cfg, tmp_path / "b", quiet=True, stream=sys.stdout, handle_sigint=False)
    steps = []
    hook = tr.collector.pre_reset_hook

    def record(env, td):
        hook(env, td)
        steps.append(td.clone())

    tr.collector.pre_reset_hook = record
    tr.train()
    batched = tr.eval_rows
    assert sorted((r["trials"], r["seed"]) for r in batched) == [(t, k) for t in (10, 20, 30) for k in range(3)]
    assert len({r["env_steps"] for r in batched}) > 3  # the seeds reached the points at different steps
    single_cfg = load_train_config(None, [*TINY, "env.num_envs=1", "falcon.tie_break=index", *extra])
    results = set()
    for k in range(3):
        lone = make_policy(single_cfg, make_env(single_cfg))
        loss = FalconLoss(lone)
        done = 0
        for row in sorted((r for r in batched if r["seed"] == k), key=lambda r: r["env_steps"]):
            for td in steps[done : row["env_steps"]]:  # field k's transitions: seed k's networks exactly (test_batched_seeds.py)
                loss(td[k : k + 1])
            done = row["env_steps"]
            lone.epsilon = 0.0
            alone = Evaluator(single_cfg).evaluate(lone)
            got = {key: row[key] for key in alone if key != "eval_wall_s"}
            assert got == {key: v for key, v in alone.items() if key != "eval_wall_s"}, (k, row["trials"])
            results.add(got["return"])
    assert len(results) > 1  # the seeds' networks differ: the rows are not one evaluation copied


def test_batched_seeds_tensorboard_and_resume(tmp_path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cfg = [*SEEDS, "logger.tensorboard=true"]
    run(tmp_path, "full", *cfg)
    ea = EventAccumulator(str(tmp_path / "full"))
    ea.Reload()
    tags = set(ea.Tags()["scalars"])
    assert {f"eval/success_rate/seed_{k}" for k in range(3)} <= tags and "eval/success_rate" not in tags
    assert [e.step for e in ea.Scalars("eval/success_rate/seed_1")] == [10, 20, 30]
    ev = [r for r in rows(tmp_path / "full" / "eval.csv") if r["seed"] == "2"]
    assert [round(e.value, 6) for e in ea.Scalars("eval/success_rate/seed_2")] == [round(float(r["success_rate"]), 6) for r in ev]

    def stop(tr) -> None:
        if tr.trials == 15:
            tr.request_stop("test stop")

    part, res = run(tmp_path, "part", *cfg, callbacks=[stop])
    assert res.status == "interrupted" and len(part.eval_rows) == 3
    resumed = make_trainer(load_train_config(None, [*TINY, *cfg]), tmp_path / "part", resume=True, quiet=True, stream=sys.stdout)
    assert resumed.train().status == "completed"
    assert rows(tmp_path / "part" / "eval.csv") == rows(tmp_path / "full" / "eval.csv")


def test_evaluator_seeds_errors() -> None:
    cfg = load_train_config(None, TINY)
    with pytest.raises(ValueError, match="seeds must be a positive int"):
        Evaluator(cfg, seeds=0)
    with pytest.raises(ValueError, match="call evaluate_seeds"):
        Evaluator(cfg, seeds=2).evaluate(FirstAllowed())
    with pytest.raises(ValueError, match=r"needs env\.kind: minefield"):
        Evaluator(load_train_config(None, GYM), seeds=2)


def test_evaluate_seeds_gives_each_copy_the_same_fields() -> None:
    # A policy without randomness acts the same on every copy: every seed gets the single-run numbers.
    cfg = load_train_config(None, TINY)

    def first_allowed(td):
        td.set(("agents", "action"), td.get(("agents", "action_mask")).to(torch.uint8).argmax(-1))
        return td

    one = Evaluator(cfg).evaluate(FirstAllowed())
    many = Evaluator(cfg, seeds=3).evaluate_seeds(first_allowed)
    for r in (one, *many):
        r.pop("eval_wall_s")
    assert many == [one, one, one]


@pytest.mark.parametrize("shared", [False, True])
def test_seed_batched_greedy_queries_only_the_acting_agents(shared: bool) -> None:
    """The env applies only the agents at ("agents", "mask"): the others are not queried and get
    the first allowed action; the acting ones get what querying everybody gives them."""
    from tensordict import TensorDict

    from torchrl_falcon.trainer import SeedBatchedGreedy, make_env, make_policy

    cfg = load_train_config(None, [*TINY, "env.num_envs=1", "run.seeds=2", "env.n_agents=3", f"agents.shared={str(shared).lower()}"])
    policy = make_policy(cfg, make_env(cfg))
    g = torch.Generator().manual_seed(0)
    d, w = policy.falcon.state_dim, 4
    for _ in range(30):  # some nodes, so the greedy actions are not all the uncommitted node's
        s = torch.rand(policy.falcon.n_networks, d, generator=g)
        policy.falcon.update(s, torch.randint(5, (policy.falcon.n_networks,), generator=g), torch.rand(policy.falcon.n_networks, generator=g),
                             torch.rand(policy.falcon.n_networks, d, generator=g), torch.zeros(policy.falcon.n_networks, dtype=torch.bool))
    obs = torch.rand(2, w, 3, d, generator=g)
    allowed = torch.rand(2, w, 3, 5, generator=g) > 0.3
    allowed[..., 4] = True
    acting = torch.zeros(2, w, 3, dtype=torch.bool)
    acting[0, :, 1] = True  # seed 0: agent 1 moves in every field; seed 1 rests
    acting[0, 2, 0] = True

    def td(mask: torch.Tensor | None) -> TensorDict:
        t = TensorDict({("agents", "observation"): obs, ("agents", "action_mask"): allowed}, batch_size=[2, w])
        if mask is not None:
            t.set(("agents", "mask"), mask)
        return t

    rows = []
    act = policy.falcon.act
    policy.falcon.act = lambda state, *a, **k: rows.append(state.shape[1]) or act(state, *a, **k)
    full = SeedBatchedGreedy(policy)(td(None)).get(("agents", "action"))
    part = SeedBatchedGreedy(policy)(td(acting)).get(("agents", "action"))
    assert rows[0] == (w * 3 if shared else w)  # everybody
    assert rows[1] == (w + 1 if shared else w)  # the largest count of acting rows per network
    assert torch.equal(part[acting], full[acting])
    assert torch.equal(part[~acting], allowed.to(torch.uint8).argmax(-1)[~acting])
