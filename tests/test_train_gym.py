"""scripts/train.py on gymnasium envs (env.kind: gym): outputs, resume, config errors, shipped configs, benchmarks."""

from __future__ import annotations

import sys

import pytest
import torch
from helpers import ROOT, load_script, read_rows
from tensordict import TensorDict

from torchrl_falcon.config import ConfigError
from torchrl_falcon.trainer import (
    CHECKPOINT_NAME,
    GYM_METRICS_COLUMNS,
    episode_records,
    load_train_config,
    make_env,
    make_trainer,
)

FL = [
    "env.kind=gym",
    "env.id=FrozenLake-v1",
    "env.kwargs={is_slippery: false}",
    "env.success_return=1.0",
    "run.env_steps=400",
    "eval.every=100",
    "eval.unit=env_steps",
    "eval.episodes=3",
    "logger.block_trials=10",
    "checkpoint.every_trials=20",
]
DQN = ["algo=dqn", "dqn.hidden=[16]", "dqn.batch_size=8", "dqn.buffer_size=1000", "dqn.learning_starts=32",
       "dqn.eps_unit=frames", "dqn.eps_anneal=300"]
FALCON = ["falcon.state_complement=false", "falcon.predict_vigilance=state_action", "falcon.td_rule=q_learning",
          "falcon.rho=[1.0,1.0,0.5]", "falcon.alpha=[0.1,0.1,0.1]", "epsilon.initial=1.0", "epsilon.decay=0.02"]


train_script = load_script("train_script_gym")
benchmarks = load_script("benchmarks_script", "benchmarks.py")


read = read_rows


# --------------------------------------------------------------------------- end to end
def test_gym_dqn_run_through_train_script(tmp_path, capsys) -> None:
    args = ["--logdir", str(tmp_path / "runs"), "--quiet", "--config", str(ROOT / "configs" / "gym" / "frozenlake_dqn.yaml")]
    for o in [*FL, *DQN, "run.name=fl"]:
        args += ["--set", o]
    assert train_script.main(args) == train_script.EXIT_OK
    (run_dir,) = (tmp_path / "runs" / "fl").iterdir()
    rows = read(run_dir / "metrics.csv")
    assert tuple(rows[0]) == GYM_METRICS_COLUMNS
    assert int(rows[-1]["env_steps"]) <= 400
    # every row holds at least one finished episode: no row of nan means at the step budget (issue 28)
    assert all(r["return"] != "nan" and r["length"] != "nan" for r in rows)
    assert all(r["return"] == r["success"] for r in rows)  # FrozenLake: return 1 iff success
    episodes = [int(r["episodes"]) for r in rows]
    assert episodes == sorted(episodes) and all(e % 10 == 0 for e in episodes[:-1])
    ev = read(run_dir / "eval.csv")
    assert [int(r["env_steps"]) for r in ev] == [100, 200, 300, 400]
    assert all(r["normalized_step"] == "nan" and 1.0 <= float(r["length"]) <= 100.0 for r in ev)
    assert (run_dir / CHECKPOINT_NAME).is_file()
    err = capsys.readouterr().err
    assert "done: " in err and " episodes in " in err

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"train/return", "train/length", "train/success_rate", "eval/return", "eval/success_rate", "eval/length", "dqn/loss"} <= tags
    assert [e.step for e in acc.Scalars("eval/return")] == [100, 200, 300, 400]  # x-axis: env steps


def test_gym_falcon_run_learns_nodes(tmp_path) -> None:
    cfg = load_train_config(None, [*FL, *FALCON, "logger.tensorboard=false", "run.env_steps=300"])
    tr = make_trainer(cfg, tmp_path / "f", quiet=True, stream=sys.stdout)
    res = tr.train()
    assert res.status == "completed" and res.env_steps == 300
    assert float(read(tmp_path / "f" / "metrics.csv")[-1]["nodes"]) > 4  # state-action nodes of the visited cells
    assert len(read(tmp_path / "f" / "eval.csv")) == 3


@pytest.mark.parametrize("algo", [DQN, FALCON], ids=["dqn", "falcon"])
def test_gym_resume_restarts_the_episode_and_finishes_the_budget(tmp_path, capsys, algo) -> None:
    cfg = load_train_config(None, [*FL, *algo, "logger.tensorboard=false"])

    def stop(tr) -> None:
        if tr.env_steps == 150:
            tr.request_stop("test stop")

    part = make_trainer(cfg, tmp_path / "r", quiet=True, callbacks=[stop], stream=sys.stderr)
    assert part.train().status == "interrupted"
    resumed = make_trainer(cfg, tmp_path / "r", resume=True, quiet=True, stream=sys.stderr)
    assert resumed.env_steps == 150 and len(resumed.eval_rows) == 1
    assert "the episode in flight restarts" in capsys.readouterr().err
    assert resumed.train().status == "completed"
    assert resumed.env_steps == 400
    assert [int(r["env_steps"]) for r in read(tmp_path / "r" / "eval.csv")] == [100, 200, 300, 400]


def test_episode_records_hand_computed() -> None:
    returns = torch.tensor([2.0, -13.0, 5.0], dtype=torch.float64)
    lengths = torch.tensor([4.0, 13.0, 1.0], dtype=torch.float64)
    nxt = TensorDict({"done": torch.tensor([[False], [True], [True]])}, batch_size=[3])
    recs = episode_records(nxt, returns, lengths, success_return=-13.0)
    assert [(r["return"], r["length"], r["success"]) for r in recs] == [(-13.0, 13.0, 1.0), (5.0, 1.0, 1.0)]
    assert returns.tolist() == [2.0, 0.0, 0.0] and lengths.tolist() == [4.0, 0.0, 0.0]  # the next episodes start
    recs = episode_records(nxt, torch.tensor([0.0, -14.0, 0.0], dtype=torch.float64), torch.ones(3, dtype=torch.float64), None)
    assert recs[0]["return"] == -14.0 and recs[0]["success"] != recs[0]["success"]  # nan without success_return


# --------------------------------------------------------------------------- config errors
@pytest.mark.parametrize(
    ("overrides", "expect"),
    [
        (["env.kind=gym"], "env.kind is 'gym' but env.id is not set"),
        (["env.kind=gym", "env.id=CartPole-v1", "env.grid_size=8"], "env.grid_size=8 is a minefield key but env.kind is 'gym'"),
        (["env.id=CartPole-v1"], "env.id is set but env.kind is 'minefield'"),
        (["run.env_steps=100"], "run.env_steps=100 is set but env.kind is 'minefield'"),
        (["env.kind=gymm"], "did you mean 'gym'"),
        (["env.kind=gym", "env.id=CartPole-v1", "env.inputs=raw", "env.obs_clamp=true"], "env.obs_clamp is set but env.inputs is 'raw'"),
        (["env.kind=gym", "env.id=CartPole-v1", "collector.kind=torchrl"], "uses collector.kind: falcon"),
    ],
)
def test_gym_config_errors(overrides, expect) -> None:
    with pytest.raises(ConfigError) as info:
        load_train_config(None, overrides)
    assert expect in str(info.value)


@pytest.mark.parametrize(
    ("overrides", "expect"),
    [
        (["env.id=CartPole-v1"], "unbounded"),
        (["env.id=CliffWalking-v1"], "has no registered time limit: set env.max_episode_steps"),
        (["env.id=FrozenLake-v1", "env.num_envs=2"], "env.num_envs=2 is not supported for env.kind gym"),
        (["env.id=FrozenLake-v1", "env.inputs=raw"], "env.inputs='raw' needs a Box observation"),
        (["env.id=NoSuchEnv-v0"], "is not a registered gymnasium env"),
        (["env.id=FrozenLake-v1", "env.kwargs={slippery: true}"], "do not fit 'FrozenLake-v1'"),
    ],
)
def test_gym_env_build_errors(overrides, expect) -> None:
    cfg = load_train_config(None, ["env.kind=gym", *overrides])
    with pytest.raises(ValueError) as info:
        make_env(cfg)
    assert expect in str(info.value)


def test_minefield_configs_are_unchanged_by_the_gym_keys() -> None:
    cfg = load_train_config(ROOT / "configs" / "quick.yaml")
    assert cfg.env.kind == "minefield" and cfg.run.env_steps is None and cfg.eval.every == 100
    assert type(make_env(cfg)).__name__ == "MinefieldEnv"


# --------------------------------------------------------------------------- shipped configs and benchmarks
def test_gym_configs_validate_and_pair_up() -> None:
    names = sorted(p.stem for p in (ROOT / "configs" / "gym").glob("*.yaml"))
    for env in benchmarks.ENVS:
        for algo in benchmarks.ALGOS:
            if f"{env}_{algo}" not in names:
                pytest.fail(f"configs/gym/{env}_{algo}.yaml is missing")
        budget, ev = benchmarks.check_same_budget(env)
        assert budget >= 1000 and ev["unit"] == "env_steps" and ev["every"] <= budget
    for name in names:
        cfg = load_train_config(ROOT / "configs" / "gym" / f"{name}.yaml")
        assert cfg.env.kind == "gym" and cfg.algo == name.rsplit("_", 1)[1]
        make_env(cfg)


def test_benchmark_statistics_hand_computed() -> None:
    evals = [(100, -50.0), (200, -13.000000000000002), (300, -13.0)]
    assert benchmarks.steps_to_threshold(evals, -13.0) == 200
    assert benchmarks.steps_to_threshold(evals, -12.0) is None
    assert benchmarks.iqm([1.0, 2.0, 3.0, 4.0, 100.0]) == 3.0  # drops 1 and 100
    assert benchmarks.iqm([1.0, 5.0]) == 3.0
    assert benchmarks.median([3.0, 1.0, 2.0]) == 2.0 and benchmarks.median([1.0, 2.0, 3.0, 4.0]) == 2.5


@pytest.mark.slow
def test_benchmark_script_one_seed_tiny_budget(tmp_path) -> None:
    out = tmp_path / "bench.md"
    assert benchmarks.main(["--envs", "frozenlake", "--seeds", "1", "--steps", "200", "--logdir", str(tmp_path / "runs"),
                            "--out", str(out)]) == 0
    text = out.read_text()
    assert "| FrozenLake-v1 (deterministic) (>= 1) | 200 | falcon |" in text
    assert "| FrozenLake-v1 (deterministic) (>= 1) | 200 | dqn |" in text
    assert "from runs at commit `" in text and "parameters" in text and "nodes" in text and "Smoke run" in text
    assert out.with_suffix(".json").is_file()



def test_benchmark_merge_of_saved_runs(tmp_path) -> None:
    import json

    budget, _ = benchmarks.check_same_budget("frozenlake")

    def run(algo: str, seed: int, evals: list, steps: int = budget, load: float | None = None) -> dict:
        d = dict(env="frozenlake", algo=algo, seed=seed, run_dir="r", evals=evals, env_steps=steps, wall_s=2.0,
                 size_kind="nodes" if algo == "falcon" else "parameters", size=10.0)
        if load is not None:  # older .json files have no load
            d["load"] = load
        return d

    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps([run("falcon", 0, [[250, 0.0], [500, 1.0]], load=3.0),
                             run("falcon", 1, [[250, 1.0], [500, 1.0]], load=5.0)]))
    b.write_text(json.dumps([run("dqn", 0, [[250, 0.0], [500, 0.0]])]))
    out, notes = tmp_path / "m.md", tmp_path / "notes.md"
    notes.write_text("## Reading the table\n\nDQN wins nowhere here.\n")
    assert benchmarks.main(["--merge", str(a), str(b), "--out", str(out), "--notes", str(notes)]) == 0
    text = out.read_text()
    # falcon: seeds reach 1.0 at 500 and 250 -> median 375 over 2/2; wall 1000 * 2 s / budget; load median of 3, 5.
    wall = f"{1000 * 2.0 / budget:.1f}"
    assert f"| FrozenLake-v1 (deterministic) (>= 1) | {budget:,} | falcon | 375 (250–500), 2/2 | 1.00 (1.00 – 1.00) | 10 nodes | {wall} | 4.0 |" in text
    assert f"| FrozenLake-v1 (deterministic) (>= 1) | {budget:,} | dqn | not reached, 0/1 | 0.00 (0.00 – 0.00) | 10 parameters | {wall} | n/a |" in text
    assert "Smoke run" in text  # fewer than 5 seeds
    assert "seeds per row" in text and "Incomplete" not in text  # falcon 0-1, dqn 0: both rows present
    assert text.endswith("## Reading the table\n\nDQN wins nowhere here.\n") and f"--notes {notes}" in text
    # five seeds of falcon only: a full table for the rows it has, the missing dqn row named
    a.write_text(json.dumps([run("falcon", k, [[250, 0.0], [500, 1.0]]) for k in range(5)]))
    assert benchmarks.main(["--merge", str(a), "--out", str(out)]) == 0
    text = out.read_text()
    assert "Smoke run" not in text and "(seeds 0..4)" in text
    assert "**Incomplete:** no finished runs of FrozenLake-v1 (deterministic) / dqn" in text
    assert "| dqn |" not in text
    b.write_text(json.dumps([run("dqn", 0, [[250, 0.0]], steps=budget + 1)]))
    with pytest.raises(SystemExit, match="merge runs of the current configs"):
        benchmarks.main(["--merge", str(a), str(b), "--out", str(out)])


@pytest.mark.slow
def test_cliffwalking_falcon_reaches_the_optimal_return(tmp_path) -> None:
    from torchrl_falcon.td_falcon import TDFalconConfig

    if "q_range" not in TDFalconConfig.__dataclass_fields__:
        pytest.skip("needs TDFalconConfig.q_range (branch core)")
    args = ["--config", str(ROOT / "configs" / "gym" / "cliffwalking_falcon.yaml"), "--logdir", str(tmp_path / "runs"),
            "--quiet", "--set", "run.env_steps=4000", "--set", "logger.tensorboard=false"]
    assert train_script.main(args) == train_script.EXIT_OK
    (run_dir,) = (tmp_path / "runs" / "cliffwalking_falcon").iterdir()
    rows = read(run_dir / "metrics.csv")
    assert any(float(r["return"]) == -13.0 for r in rows)  # a block of 20 episodes all on the optimal path
    assert float(read(run_dir / "eval.csv")[-1]["return"]) == -13.0


def test_benchmark_collect_names_each_runs_commit(tmp_path) -> None:
    import json

    budget, _ = benchmarks.check_same_budget("frozenlake")
    logdir = tmp_path / "runs"
    for seed, commit in ((0, "1234567890abcdef"), (1, None)):
        run_dir = logdir / f"frozenlake_falcon_s{seed}" / "20261217-000000"
        run_dir.mkdir(parents=True)
        (run_dir / "eval.csv").write_text(f"env_steps,return\n{budget // 2},0.0\n{budget},1.0\n")
        (run_dir / "metrics.csv").write_text(f"env_steps,wall_s,nodes\n{budget},2.0,10\n")
        if commit is not None:  # what FalconTrainer writes at a run's start
            (run_dir / "provenance.json").write_text(json.dumps([{"commit": commit, "dirty": False}]))
    out = tmp_path / "c.md"
    assert benchmarks.main(["--collect", str(logdir), "--out", str(out)]) == 0
    text = out.read_text()
    assert "from runs at commit `1234567` (1 of 2 runs recorded no commit; the checkout at writing: `" in text
    assert benchmarks.main(["--collect", str(logdir), "--runs-commit", "cea6a01", "--out", str(out)]) == 0
    text = out.read_text()
    assert "from runs at commit `1234567`, `cea6a01`" in text and "--runs-commit cea6a01" in text
    assert "| FrozenLake-v1 (deterministic) (>= 1) |" in text and "2/2" in text
