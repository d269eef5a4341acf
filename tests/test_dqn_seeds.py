"""Batched DQN seeds (``algo: dqn`` with ``run.seeds = S``): S independent DQNs in one process.

What is checked: seed k starts from a single run's weights (run.seed + k) exactly; one update
of seed k on its sample equals a single run's update on the same sample (to float rounding:
the seeds' MLPs run as batched matrix products); changing seed k's data leaves every other seed's
parameters bitwise unchanged; each seed replays only its own transitions; per-seed epsilon,
metrics rows and exact resume; and (slow) per-seed training statistics match single runs.
"""

from __future__ import annotations

import math

import pytest
import torch
from helpers import read_rows, strip_timing
from tensordict import TensorDict

from torchrl_falcon.config import ConfigError
from torchrl_falcon.dqn import (
    MASK,
    SeedEGreedyModule,
    SeedReplayBuffer,
    clip_grad_norm_per_seed_,
    seed_loss,
)
from torchrl_falcon.objectives import flatten_transitions
from torchrl_falcon.trainer import METRICS_COLUMNS, load_train_config, make_trainer, train_seeds

BASE = [
    "algo=dqn", "run.trials=12", "env.n_agents=2", "env.grid_size=8", "env.n_mines=3", "env.max_steps=8",
    "agents.shared=true", "dqn.hidden=[16]", "dqn.batch_size=8", "dqn.buffer_size=400", "dqn.learning_starts=16",
    "dqn.eps_anneal=10", "eval.every=0", "logger.block_trials=4", "logger.tensorboard=false",
    "logger.image_every_trials=0", "checkpoint.enabled=false",
]


def cfg_of(*extra: str):
    return load_train_config(None, [*BASE, *extra])


def trainer_of(tmp_path, name: str, *extra: str, **kw):
    return make_trainer(cfg_of(*extra), tmp_path / name, quiet=True, handle_sigint=False, **kw)


def params_of(trainer, k: int) -> dict[str, torch.Tensor]:
    """Seed k's online parameters (single-run layout), flattened keys."""
    return {key: v.clone() for key, v in trainer.seed_qnet(k)[0].module.params.flatten_keys(".").items()}


def target_of(trainer, k: int) -> torch.Tensor:
    """Seed k's target parameters, concatenated (the target keeps the seed-major leading dim)."""
    tgt = trainer.loss.target_value_network_params
    seeds = trainer.seeds
    return torch.cat([v.reshape(seeds, -1)[k] for v in tgt.values(include_nested=True, leaves_only=True)])


def fill(trainer, steps: int) -> None:
    """Run the collector and store transitions without learning (learning_starts not reached)."""
    it = iter(trainer.collector)
    for _ in range(steps):
        trainer.buffer.extend(flatten_transitions(next(it)).select(*trainer._replay_keys))


# --------------------------------------------------------------------------- config
def test_config_guards_for_dqn_seeds() -> None:
    cfg = cfg_of("run.seeds=3")  # allowed now
    assert cfg.run.seeds == 3 and cfg.algo == "dqn"
    with pytest.raises(ConfigError, match=r"collector\.kind: falcon"):
        cfg_of("run.seeds=3", "collector.kind=torchrl")
    with pytest.raises(ConfigError, match=r"env\.num_envs: 1"):
        cfg_of("run.seeds=3", "env.num_envs=2")


# --------------------------------------------------------------------------- exact equalities
@pytest.mark.parametrize("shared", ["true", "false"])
def test_seed_k_starts_from_the_single_run_weights(tmp_path, shared: str) -> None:
    batched = trainer_of(tmp_path, "b", "run.seeds=3", "run.seed=5", f"agents.shared={shared}")
    nets = 3 if shared == "true" else 6
    assert batched.qnet[0].module.mlp.params.batch_size == torch.Size([nets])
    for k in range(3):
        single = trainer_of(tmp_path, f"s{k}", f"run.seed={5 + k}", f"agents.shared={shared}")
        want = single.qnet[0].module.params.flatten_keys(".")
        got = params_of(batched, k)
        assert set(got) == set(want.keys())
        for key in got:
            assert torch.equal(got[key], want[key]), key
    assert not torch.equal(params_of(batched, 0)["0.weight"], params_of(batched, 1)["0.weight"])


@pytest.mark.parametrize(("shared", "target"), [("true", "soft"), ("false", "hard")])
def test_seed_k_update_equals_a_single_run_update_on_its_sample(tmp_path, shared: str, target: str) -> None:
    """Loss (masked per-seed mean), per-seed grad clipping, Adam and target: seed k = single run."""
    extra = [f"agents.shared={shared}", f"dqn.target_update={target}", "dqn.hard_update_every=2", "dqn.grad_clip=0.05",
             "dqn.lr=0.01", "dqn.learning_starts=400"]
    batched = trainer_of(tmp_path, "b", "run.seeds=3", *extra)
    fill(batched, 40)
    samples = [batched.buffer.sample() for _ in range(4)]
    assert samples[0].batch_size == torch.Size([3, 8])
    assert not bool(samples[0].get(MASK).all())  # dead agents occur: the mask matters
    singles = [trainer_of(tmp_path, f"s{k}", f"run.seed={k}", *extra) for k in range(3)]
    init = [params_of(batched, k) for k in range(3)]
    norms = []
    for s in samples:
        batched._update(s)
        norms.append([singles[k]._update(s[k])["grad_norm"] for k in range(3)])
    assert max(max(n) for n in norms) > 0.05  # the clip was active
    for k in range(3):
        want = singles[k].qnet[0].module.params.flatten_keys(".")
        for key, v in params_of(batched, k).items():
            torch.testing.assert_close(v, want[key], rtol=1e-5, atol=1e-6)
        want_t = torch.cat([v.reshape(-1) for v in singles[k].loss.target_value_network_params.values(True, True)])
        torch.testing.assert_close(target_of(batched, k), want_t, rtol=1e-5, atol=1e-6)
        assert not torch.equal(params_of(batched, k)["0.weight"], init[k]["0.weight"])  # it did learn


def test_changing_seed_k_data_leaves_the_other_seeds_bitwise_unchanged(tmp_path) -> None:
    extra = ["run.seeds=3", "dqn.learning_starts=400", "dqn.grad_clip=0.5", "dqn.lr=0.01"]
    a, b = trainer_of(tmp_path, "a", *extra), trainer_of(tmp_path, "b", *extra)
    fill(a, 30)
    samples = [a.buffer.sample() for _ in range(5)]
    for s in samples:
        a._update(s)
        t = s.clone()  # seed 1's data changed: observations, rewards and which agents are active
        obs, reward, mask = t.get(("agents", "observation")), t.get(("next", "agents", "reward")), t.get(MASK)
        obs[1] = torch.rand_like(obs[1])
        reward[1] += 5.0
        mask[1] = True
        b._update(t)
    for k in (0, 2):
        for key, v in params_of(a, k).items():
            assert torch.equal(v, params_of(b, k)[key]), (k, key)
        assert torch.equal(target_of(a, k), target_of(b, k))
    assert not torch.equal(params_of(a, 1)["0.weight"], params_of(b, 1)["0.weight"])


def test_each_seed_replays_only_its_own_transitions() -> None:
    buf = SeedReplayBuffer(capacity=6, seeds=3, batch_size=50)
    for t in range(9):  # wraps around: rows hold steps 3..8
        buf.extend(TensorDict({"x": torch.tensor([0.0, 100.0, 200.0]) + t}, [3]))
    assert len(buf) == 6
    x = buf.sample().get("x")
    assert x.shape == (3, 50)
    for k in range(3):
        assert set((x[k] - 100 * k).long().tolist()) <= set(range(3, 9))
    with pytest.raises(ValueError, match="one per seed"):
        buf.extend(TensorDict({"x": torch.zeros(2)}, [2]))
    again = SeedReplayBuffer(capacity=6, seeds=3, batch_size=50)
    again.load_state_dict(buf.state_dict())
    torch.manual_seed(0)
    one = buf.sample()
    torch.manual_seed(0)
    assert torch.equal(again.sample().get("x"), one.get("x")) and again.cursor == buf.cursor == 3


def test_seed_loss_and_clip_are_per_seed() -> None:
    loss = torch.tensor([[[1.0, 9.0], [3.0, 9.0]], [[2.0, 2.0], [4.0, 4.0]]])  # [S=2, B=2, n=2]
    mask = torch.tensor([[[True, False], [True, False]], [[True, True], [True, True]]])
    assert torch.equal(seed_loss(loss, mask), torch.tensor([2.0, 3.0]))  # masked entries ignored
    p = torch.nn.Parameter(torch.zeros(2, 2))
    p.grad = torch.tensor([[3.0, 4.0], [0.3, 0.4]])  # seed norms 5 and 0.5
    norm = clip_grad_norm_per_seed_([p], 2, 1.0)
    torch.testing.assert_close(norm, torch.tensor([5.0, 0.5]))
    torch.testing.assert_close(p.grad, torch.tensor([[0.6, 0.8], [0.3, 0.4]]), rtol=1e-5, atol=1e-6)


def test_seed_epsilon_follows_each_seeds_own_count() -> None:
    from torchrl.data import Categorical
    from torchrl.modules import EGreedyModule

    kw = {"eps_init": 1.0, "eps_end": 0.05, "annealing_num_steps": 7}
    seeds = SeedEGreedyModule(Categorical(5), seeds=3, **kw)
    single = EGreedyModule(Categorical(5), **kw)
    seeds.step_seeds([2, 0, 9])
    seeds.step_seeds([1, 0, 0])
    single.step(3)
    assert float(seeds.eps[0]) == float(single.eps) and float(seeds.eps[1]) == 1.0
    single.step(6)
    assert float(seeds.eps[2]) == float(single.eps) == pytest.approx(0.05)
    with pytest.raises(ValueError, match="3 non-negative counts"):
        seeds.step_seeds([1, 1])


# --------------------------------------------------------------------------- runs
def test_metrics_rows_per_seed_and_exact_resume(tmp_path) -> None:
    extra = ["run.seeds=2", "run.trials=12", "checkpoint.enabled=true", "checkpoint.every_trials=0"]
    full = trainer_of(tmp_path, "full", *extra)
    full.train()
    rows = read_rows(tmp_path / "full" / "metrics.csv")
    assert list(rows[0]) == ["seed", *METRICS_COLUMNS]
    assert sorted((int(r["seed"]), int(r["trials"])) for r in rows) == [(s, t) for s in (0, 1) for t in (4, 8, 12)]
    from torchrl.data import Categorical
    from torchrl.modules import EGreedyModule

    for r in rows:  # epsilon: a single run's EGreedyModule after that seed's own completed trials
        single = EGreedyModule(Categorical(5), eps_init=1.0, eps_end=0.05, annealing_num_steps=10)
        single.step(int(r["trials"]))
        assert float(r["epsilon"]) == float(single.eps)
        assert r["nodes"] == "nan"
    assert full.updates > 0

    def stop_at(trainer) -> None:
        if trainer.env_steps == 23:
            trainer.request_stop("test")

    part = trainer_of(tmp_path, "part", *extra, callbacks=[stop_at])
    assert part.train().status == "interrupted"
    resumed = make_trainer(part.cfg, tmp_path / "part", resume=True, quiet=True, handle_sigint=False)
    resumed.train()
    assert strip_timing(read_rows(tmp_path / "part" / "metrics.csv")) == strip_timing(rows)
    for k in range(2):
        for key, v in params_of(full, k).items():
            assert torch.equal(v, params_of(resumed, k)[key])


def test_model_size_is_per_seed(tmp_path) -> None:
    one = trainer_of(tmp_path, "one")
    three = trainer_of(tmp_path, "three", "run.seeds=3")
    assert three.model_size() == one.model_size()
    obs_dim = one.env.obs_dim
    assert one.model_size()["value"] == (obs_dim * 16 + 16) + (16 * 5 + 5)
    with pytest.raises(ValueError, match=r"allowed values are 0\.\.2"):
        three.seed_qnet(3)


@pytest.mark.slow
def test_batched_seeds_give_the_statistics_of_single_runs(tmp_path) -> None:
    """Per-seed training success over 6 seeds, batched vs 6 single runs, within tolerance.

    Not bitwise equal by design: the batched seeds' fields come from one env generator (as
    FALCON's run.seeds) and their exploration and replay draws from the one torch RNG, so
    seed k does not see single run k's fields; the distributions must agree.
    """
    # The shipped DQN configs' reward (delayed: 1 at the target) and discount; with the utility paid
    # every step DQN learns to hover until the timeout (docs/baselines.md, tuning log) and neither learns.
    extra = ["env.n_agents=1", "env.n_mines=3", "env.max_steps=10", "run.trials=160", "logger.block_trials=40",
             "env.reward_mode=delayed", "dqn.gamma=0.9", "dqn.eps_unit=trials",
             "dqn.eps_anneal=60", "dqn.hidden=[32]", "dqn.batch_size=16", "dqn.learning_starts=64", "dqn.lr=0.003"]
    seeds = 6
    batched = train_seeds(cfg_of(*extra), seeds).block_means()  # [seeds, 4 blocks]
    single = torch.stack([train_seeds(cfg_of(*extra, f"run.seed={k}"), 1).block_means()[0] for k in range(seeds)])
    late_b, late_s = batched[:, 2:].mean(), single[:, 2:].mean()
    early_b, early_s = batched[:, 0].mean(), single[:, 0].mean()
    assert late_b > early_b + 0.2 and late_s > early_s + 0.2  # both learn
    assert abs(float(late_b - late_s)) < 0.12, (batched, single)
    assert abs(float(early_b - early_s)) < 0.12, (batched, single)
    assert not math.isnan(float(late_b))


def test_a_seed_at_its_budget_learns_no_more(tmp_path) -> None:
    """A seed that reaches run.trials first keeps stepping, but its weights, Adam moments and
    target stay as they were at its budget while the slower seeds go on learning."""
    seen: dict[int, tuple[dict[str, torch.Tensor], torch.Tensor, int]] = {}

    def snap(trainer) -> None:
        for k, t in enumerate(trainer.trials_per_seed):
            if t >= trainer.cfg.run.trials and k not in seen:
                seen[k] = (params_of(trainer, k), target_of(trainer, k), trainer.updates)

    trainer = trainer_of(tmp_path, "run", "run.seeds=3", "run.trials=12", "dqn.learning_starts=8", callbacks=[snap])
    trainer.train()
    first = min(seen, key=lambda k: seen[k][2])
    assert trainer.updates > seen[first][2]  # updates went on after that seed was done
    for k, (params, target, _) in seen.items():
        for key, v in params_of(trainer, k).items():
            assert torch.equal(v, params[key]), (k, key)
        assert torch.equal(target_of(trainer, k), target)
    slowest = max(seen, key=lambda k: seen[k][2])
    assert seen[slowest][2] > seen[first][2]
    assert not all(torch.equal(v, seen[first][0][key]) for key, v in params_of(trainer, slowest).items()) or slowest == first
