"""Batched seeds: ``run.seeds = S`` trains S independent seeds in one FalconTrainer.

Field k is seed k; FalconPolicy(per_env=True) gives it its own networks and epsilon. What is
checked here: the config guards, the per-env network layout and epsilon, that seed k's
networks learn exactly what a lone network learns from field k's transitions (so nothing
crosses fields), the per-seed trial bookkeeping in metrics.csv, exact resume, and
scripts/diagnose_failures.py on top of the trainer.
"""

from __future__ import annotations

import csv
import importlib.util
from pathlib import Path

import pytest
import torch

from torchrl_falcon.config import ConfigError
from torchrl_falcon.objectives import FalconLoss
from torchrl_falcon.policy import FalconPolicy
from torchrl_falcon.trainer import (
    METRICS_COLUMNS,
    TIMING_COLUMNS,
    FalconTrainer,
    load_train_config,
    make_policy,
    train_seeds,
)

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "env.grid_size=8", "env.n_mines=3", "env.max_steps=10", "epsilon.decay=0.05", "falcon.rho=[0.8,0.2,0.8]",
    "eval.every=0", "logger.tensorboard=false", "logger.image_every_trials=0", "logger.block_trials=5",
]


def _cfg(*extra: str):
    return load_train_config(None, [*TINY, *extra])


@pytest.mark.parametrize(
    ("override", "fix"),
    [("env.num_envs=2", "env.num_envs: 1")],  # algo: dqn and eval.every work with run.seeds (test_dqn_seeds.py, test_evaluation.py)
)
def test_config_guards(override: str, fix: str) -> None:
    with pytest.raises(ConfigError, match=fix):
        load_train_config(None, [*[o for o in TINY if not o.startswith("eval.")], "run.seeds=2", override])


def test_per_env_layout_and_epsilon() -> None:
    d = 4
    pol = FalconPolicy.build(d, 5, 2, num_envs=3, epsilon=0.5, seed=0)
    assert pol.per_env and pol.num_envs == 3 and pol.falcon.n_networks == 6
    x = torch.arange(3 * 2 * d, dtype=torch.float32).reshape(3, 2, d)
    net = pol.to_networks(x)
    assert net.shape == (6, 1, d)
    assert torch.equal(net[2 * 2 + 1, 0], x[2, 1])  # network e * n + i is agent i of field e
    shared = FalconPolicy.build(d, 5, 2, shared=True, num_envs=3, seed=0)
    assert shared.falcon.n_networks == 3 and torch.equal(shared.to_networks(x)[1], x[1])
    with pytest.raises(ValueError, match="networks for 3 envs"):
        pol.to_networks(x[:2])
    pol.epsilon = [0.1, 0.2, 0.3]
    assert torch.allclose(pol.epsilons, torch.tensor([0.1, 0.2, 0.3]))
    assert torch.allclose(pol._network_epsilon().flatten(), torch.tensor([0.1, 0.1, 0.2, 0.2, 0.3, 0.3]))
    pol.epsilon = 0.25  # one value for every env: a float for the fused kernel path
    assert pol._network_epsilon() == 0.25
    with pytest.raises(ValueError, match="expected 3 values"):
        pol.epsilon = [0.1, 0.2]
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        pol.epsilon = [0.1, 0.2, 1.5]
    with pytest.raises(ValueError, match="n_networks = num_envs"):
        FalconPolicy(pol.falcon, 4, per_env=True)  # 6 networks are not num_envs * 4


@pytest.mark.parametrize(
    "extra",
    [
        ["env.n_agents=2"],  # independent networks: 2 per field
        ["env.n_agents=3", "agents.shared=true", "env.move_order=sequential"],  # the tuned teams: mover-only path
    ],
)
def test_seed_k_learns_exactly_what_a_lone_network_learns_from_field_k(tmp_path: Path, extra: list[str]) -> None:
    """Replaying field k's transitions into a fresh single-seed policy gives seed k's weights."""
    seeds = 3
    cfg = _cfg("run.seeds=3", "run.trials=6", "falcon.tie_break=index", "checkpoint.enabled=false", *extra)
    steps: list = []
    trainer = FalconTrainer(cfg, tmp_path / "run", quiet=True, handle_sigint=False)
    if cfg.agents.shared:
        assert trainer.policy.acting_key == ("agents", "mask")  # the mover-only query, per field
    hook = trainer.collector.pre_reset_hook

    def record(env, td):
        hook(env, td)
        steps.append(td.clone())

    trainer.collector.pre_reset_hook = record
    trainer.train()
    assert trainer.trials_per_seed == [6, 6, 6] and len(steps) == trainer.env_steps
    per_field = trainer.policy.falcon.n_networks // seeds
    art = trainer.policy.falcon.art
    single_cfg = load_train_config(None, [*TINY, "falcon.tie_break=index", *extra])
    # The step at which each field ended its 6th trial: seed k learns up to it and no further
    # (its field keeps stepping until the slowest seed is done).
    ended = torch.stack([td.get(("next", "stats", "valid")).reshape(seeds) for td in steps]).long().cumsum(0)
    budget_step = [int((ended[:, k] >= 6).nonzero()[0]) for k in range(seeds)]
    assert min(budget_step) < len(steps) - 1  # some seed finished early: its later steps must not be learned
    for k in range(seeds):
        lone = make_policy(single_cfg, _one_field_env(single_cfg))
        loss = FalconLoss(lone)
        for td in steps[: budget_step[k] + 1]:
            loss(td[k : k + 1])
        nets = slice(k * per_field, (k + 1) * per_field)
        assert torch.equal(lone.num_nodes, art.num_nodes[nets])
        assert int(lone.num_nodes.min()) > 0
        for j in range(per_field):
            c = int(lone.num_nodes[j])
            assert torch.equal(lone.falcon.art.weight[j, :c], art.weight[k * per_field + j, :c])


def _one_field_env(cfg):
    from torchrl_falcon.trainer import make_env

    return make_env(cfg)


def _read(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def test_metrics_rows_per_seed_and_exact_resume(tmp_path: Path) -> None:
    cfg = _cfg("run.seeds=2", "run.trials=15", "env.n_agents=2", "checkpoint.every_trials=0")
    full = FalconTrainer(cfg, tmp_path / "full", quiet=True, handle_sigint=False)
    full.train()
    rows = _read(tmp_path / "full" / "metrics.csv")
    assert list(rows[0]) == ["seed", *METRICS_COLUMNS]
    assert sorted((int(r["seed"]), int(r["trials"])) for r in rows) == [(s, t) for s in (0, 1) for t in (5, 10, 15)]
    for r in rows:  # each seed's epsilon follows its own completed trials
        assert float(r["epsilon"]) == pytest.approx(cfg.epsilon.value(int(r["trials"])))
    assert full.trials_per_seed == [15, 15]

    def stop_at(trainer: FalconTrainer) -> None:
        if trainer.env_steps == 37:
            trainer.request_stop("test")

    part = FalconTrainer(cfg, tmp_path / "part", quiet=True, handle_sigint=False, callbacks=[stop_at])
    assert part.train().status == "interrupted"
    resumed = FalconTrainer(cfg, tmp_path / "part", resume=True, quiet=True, handle_sigint=False)
    resumed.train()
    keep = [c for c in ["seed", *METRICS_COLUMNS] if c not in TIMING_COLUMNS and c != "wall_s"]
    strip = lambda rs: [{c: r[c] for c in keep} for r in rs]  # noqa: E731
    assert strip(_read(tmp_path / "part" / "metrics.csv")) == strip(rows)
    assert torch.equal(resumed.policy.falcon.art.num_nodes, full.policy.falcon.art.num_nodes)


def test_one_seed_metrics_header_unchanged(tmp_path: Path) -> None:
    cfg = _cfg("run.trials=5", "checkpoint.enabled=false")
    FalconTrainer(cfg, tmp_path / "r", quiet=True, handle_sigint=False).train()
    header = (tmp_path / "r" / "metrics.csv").read_text().splitlines()[0]
    assert header == ",".join(METRICS_COLUMNS)


def test_train_seeds_blocks_and_pursuit() -> None:
    cfg = _cfg("env.n_agents=2", "agents.shared=true", "env.task=pursuit")
    runs = train_seeds(cfg, 2, trials=10)
    assert tuple(runs.block_means().shape) == (2, 2) and runs.trials == 10 and runs.block == 5
    assert len(runs.nodes) == 2 and all(n > 0 for n in runs.nodes)
    # pursuit: the team succeeds or not, so a 5-trial block mean is a multiple of 1/5
    assert torch.allclose(runs.block_means() * 5, (runs.block_means() * 5).round())
    with pytest.raises(ValueError, match="positive int"):
        train_seeds(cfg, 0)


def test_diagnose_failures_counts_every_agent_of_the_window() -> None:
    path = ROOT / "scripts" / "diagnose_failures.py"
    spec = importlib.util.spec_from_file_location("diagnose_failures", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    args = ["--seeds", "2", "--trials", "12", "--last", "6"]
    for o in ["env.grid_size=8", "env.n_mines=6", "env.max_steps=10", "epsilon.decay=0.05", "falcon.rho=[0.8,0.2,0.8]", "env.n_agents=3"]:
        args += ["--set", o]
    out = mod.main(["--config", "configs/quick.yaml", *args])
    counts = out["counts"]
    assert out["agent_trials"] == 2 * 6 * 3  # every agent of the last 6 trials of both seeds, once
    assert counts.get("mine: chosen ray read adjacent", 0) <= counts.get("MINE", 0)
    collisions = counts.get("COLLISION", 0)
    assert counts.get("collision: same cell", 0) + counts.get("collision: swap", 0) == collisions
    on_rays = sum(
        counts.get(f"collision: {k}", 0) for k in ("an agent on the chosen ray", "agents seen, none on the chosen ray", "no agent on any ray")
    )
    assert on_rays == collisions


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_research_and_reproduce_scripts_run_through_the_trainer(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    sets: list[str] = []
    for o in ["env.grid_size=8", "env.n_mines=3", "env.max_steps=10", "epsilon.decay=0.05", "logger.block_trials=5"]:
        sets += ["--set", o]
    _script("research").main(["--config", "configs/quick.yaml", "--seeds", "2", "--trials", "10", *sets])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert len(out["success"]) == 2 and len(out["nodes"]) == 2  # 2 blocks of 5 trials; nodes per seed
    assert set(out["last_block_outcomes"]) == {"MINE", "COLLISION", "TIMEOUT"}
    (tmp_path / "results.md").write_text("# Results\n\nkept\n<!-- reproduce:begin -->\nold\n<!-- reproduce:end -->\ntail\n")
    _script("reproduce").main(["--configs", "configs/quick.yaml", "--seeds", "2", "--trials", "10", "--out", str(tmp_path), *sets])
    text = (tmp_path / "results.md").read_text()
    assert "old" not in text and text.startswith("# Results\n\nkept\n") and text.endswith("tail\n")
    assert "| `quick` | 2 | 10 |" in text
    rows = _read(tmp_path / "reproduction" / "quick.csv")
    assert [(r["seed"], r["trials"]) for r in rows] == [("0", "5"), ("0", "10"), ("1", "5"), ("1", "10")]
