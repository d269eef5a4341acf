"""scripts/compare.py (table, curves, failed runs) and scripts/sweep.py (Ray; skipped without ray)."""

from __future__ import annotations

import csv
import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

FALCON = """
run: {name: cmpf, trials: 20}
env: {num_envs: 2, n_agents: 1, grid_size: 8, n_mines: 3, max_steps: 8}
logger: {block_trials: 10, tensorboard: false}
checkpoint: {enabled: false}
epsilon: {decay: 0.02}
"""
DQN = """
algo: dqn
run: {name: cmpd, trials: 20}
env: {num_envs: 2, n_agents: 1, grid_size: 8, n_mines: 3, max_steps: 8}
agents: {shared: true}
logger: {block_trials: 10, tensorboard: false}
checkpoint: {enabled: false}
dqn: {hidden: [8], batch_size: 8, buffer_size: 200, learning_starts: 16, eps_anneal: 10}
"""


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"{name}_script", ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


compare = _load("compare")
sweep = _load("sweep")


def _configs(tmp_path: Path) -> tuple[Path, Path]:
    f, d = tmp_path / "f.yaml", tmp_path / "d.yaml"
    f.write_text(FALCON)
    d.write_text(DQN)
    return f, d


def test_compare_writes_table_and_plots(tmp_path) -> None:
    f, d = _configs(tmp_path)
    out = tmp_path / "docs" / "comparison.md"
    rc = compare.main(["--configs", str(f), str(d), "--seeds", "2", "--trials", "10", "--jobs", "0", "--out", str(out),
                       "--logdir", str(tmp_path / "runs")])
    assert rc == 0
    text = out.read_text()
    assert "| config | algo |" in text and "success @500" in text and "trials to 90%" in text
    assert "`f.yaml` | falcon | navigation | 1 | 2 |" in text
    assert "`d.yaml` | dqn | navigation | 1 | 2 |" in text
    assert "parameters" in text and "nodes/net" in text
    assert "python scripts/compare.py --configs" in text  # the command that produced it
    assert (out.parent / "comparison_navigation_1agents.png").stat().st_size > 1000
    results = json.loads(out.with_suffix(".json").read_text())
    assert sorted((r["algo"], r["seed"]) for r in results) == [("dqn", 0), ("dqn", 1), ("falcon", 0), ("falcon", 1)]
    for r in results:
        assert r["trials"] == 10 and r["env_steps"] > 0 and len(r["curve"]) == 1
        assert (Path(r["run_dir"]) / "metrics.csv").is_file() and (Path(r["run_dir"]) / "summary.json").is_file()


def test_compare_checks_cross_key_combinations_before_any_run(tmp_path, capsys) -> None:
    f, _ = _configs(tmp_path)
    logdir = tmp_path / "runs"
    # the keys load; the combination is what check_train_config refuses
    rc = compare.main(["--configs", str(f), "--seeds", "1", "--jobs", "0", "--out", str(tmp_path / "c.md"),
                       "--logdir", str(logdir), "--set", "falcon.state_groups=[1,2]"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "falcon.state_groups [1, 2] sum to 3, but the observation" in err and "Traceback" not in err
    assert not logdir.exists() and not (tmp_path / "c.md").exists()  # nothing ran, nothing written


def test_summarize_success_points_and_first_90() -> None:
    rows = [{"trials": t, "success": s, "wall_s": t / 10, "env_steps": t * 20}
            for t, s in [(500, 0.5), (1000, 0.92), (1500, 0.8), (2000, 0.95)]]
    s = compare.summarize(rows, algo="dqn")
    assert s["success_at"] == {"500": 0.5, "1000": 0.92, "2000": 0.95}
    assert s["trials_to_90"] == 1000 and s["wall_s_per_1000_trials"] == pytest.approx(100.0)


def test_compare_reports_a_failed_run_and_keeps_the_others(tmp_path) -> None:
    f, _ = _configs(tmp_path)
    out = tmp_path / "c.md"
    # run.device is validated only when the env is built: this run fails at run time
    results = compare.run_many([(str(f), ["run.seed=0"]), (str(f), ["run.seed=1", "run.device=bogus"])],
                               str(tmp_path / "runs"), jobs=0, say=lambda s: None)
    assert [r["status"] for r in results] == ["completed", "failed"]
    assert "device" in results[1]["error"]
    compare.write_report(results, out, "cmd")
    text = out.read_text()
    assert "(+1 failed)" in text and "## Failed runs" in text


def test_sweep_grid_parsing_and_plan() -> None:
    grid = sweep.parse_grid(["dqn.lr=0.001,0.0003", "dqn.hidden=[64,64],[128]"])
    assert grid == {"dqn.lr": ["0.001", "0.0003"], "dqn.hidden": ["[64,64]", "[128]"]}
    runs = sweep.plan(grid, 3, ["run.trials=10"])
    assert len(runs) == 12 and runs[0]["overrides"] == ["run.trials=10", "dqn.lr=0.001", "dqn.hidden=[64,64]", "run.seed=0"]
    with pytest.raises(ValueError, match="KEY=V1,V2"):
        sweep.parse_grid(["dqn.lr"])


def test_sweep_without_ray_says_how_to_install(monkeypatch, capsys, tmp_path) -> None:
    import builtins

    real_import = builtins.__import__

    def no_ray(name, *args, **kwargs):
        if name == "ray" or name.startswith("ray."):
            raise ImportError("No module named 'ray'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    f, _ = _configs(tmp_path)
    assert sweep.main(["--config", str(f), "--seeds", "2"]) == 3
    assert 'pip install -e ".[sweep]"' in capsys.readouterr().err


def test_sweep_space_from_the_config_and_its_errors(tmp_path) -> None:
    cfg = tmp_path / "s.yaml"
    cfg.write_text(FALCON + "sweep:\n  epsilon.decay: {grid: [0.02, 0.05]}\n  falcon.discount: {uniform: [0.5, 0.99]}\n")
    base, space = sweep.split_config(cfg)
    assert "sweep" not in base and space == {"epsilon.decay": ("grid", [0.02, 0.05]), "falcon.discount": ("uniform", [0.5, 0.99])}
    assert sweep.validate(base, [], space, 2).run.name == "cmpf"
    with pytest.raises(ValueError, match=r"sweep.lr: expected one of \{grid: \[...\]\}"):
        sweep.parse_space({"lr": [1, 2]})
    with pytest.raises(ValueError, match=r"expected \[low, high\] with finite low < high"):
        sweep.parse_space({"dqn.lr": {"uniform": [1.0, 0.1]}})
    from torchrl_falcon.config import ConfigError

    # every grid value and range end is validated before Ray starts, naming the value
    with pytest.raises(ConfigError, match=r"sweep run.device \(grid\) value 'bogus': run.device: invalid value 'bogus'"):
        sweep.validate(base, [], {"run.device": ("grid", ["cpu", "bogus"])}, 1)
    with pytest.raises(ConfigError, match=r"sweep epsilon.decay \(uniform\) value -1.0: epsilon.decay"):
        sweep.validate(base, [], {"epsilon.decay": ("uniform", [-1.0, 0.1])}, 1)
    assert sweep.main(["--config", str(cfg), "--seeds", "1", "--grid", "run.device=cpu,bogus",
                       "--logdir", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_sweep_2x2_on_a_two_node_ray_cluster_via_address(tmp_path, monkeypatch) -> None:
    """A 2-node local cluster (ray.cluster_utils.Cluster); the driver runs outside the repository,
    so a worker that needed the repository's relative paths would fail (the reported bug)."""
    pytest.importorskip("ray.tune")
    from ray.cluster_utils import Cluster

    from torchrl_falcon.checkpoint import load_checkpoint

    cfg = tmp_path / "cfg" / "s.yaml"
    cfg.parent.mkdir()
    cfg.write_text(FALCON + "sweep:\n  epsilon.decay: {grid: [0.02, 0.05]}\n")
    monkeypatch.chdir(tmp_path)
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    cluster.add_node(num_cpus=1)
    try:
        cluster.wait_for_nodes()
        logdir = tmp_path / "sweeps"
        # torch backends: the workers' shipped copy has no numba cache (it would compile per worker)
        rc = sweep.main(["--config", "cfg/s.yaml", "--seeds", "2", "--address", cluster.address,
                         "--set", "falcon.backend=torch", "--set", "env.backend=torch",
                         "--set", "checkpoint.enabled=true", "--set", "checkpoint.every_trials=10",
                         "--logdir", str(logdir), "--name", "t"])
        assert rc == 0
        (out_dir,) = (logdir / "t").glob("sweep-*")
        with (out_dir / "summary.csv").open() as fh:
            rows = list(csv.DictReader(fh))
        assert sorted((r["seed"], r["grid"]) for r in rows) == [
            ("0", "epsilon.decay=0.02"), ("0", "epsilon.decay=0.05"), ("1", "epsilon.decay=0.02"), ("1", "epsilon.decay=0.05")]
        assert all(r["status"] == "completed" and r["trials"] == "20" for r in rows)
        for r in rows:
            run_dir = Path(r["run_dir"])
            assert (run_dir / "metrics.csv").is_file() and (run_dir / "summary.json").is_file()
        # each trial handed its latest checkpoint to Tune (what --resume continues a trial from)
        kept = list(out_dir.glob("tune/*/checkpoint_*/checkpoint.pt"))
        assert len(kept) == 4 and all(load_checkpoint(p)["trainer"]["trials"] in (10, 20) for p in kept)
        md = (out_dir / "summary.md").read_text()
        assert "4 runs, 0 failed" in md and "| epsilon.decay=0.02 | 2/2 |" in md
        # the finished sweep resumes to the same table without training again
        assert sweep.main(["--resume", str(out_dir), "--address", cluster.address]) == 0
        with (out_dir / "summary.csv").open() as fh:
            again = list(csv.DictReader(fh))
        assert sorted(r["run_dir"] for r in again) == sorted(r["run_dir"] for r in rows)
    finally:
        cluster.shutdown()
