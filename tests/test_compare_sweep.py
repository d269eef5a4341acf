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


@pytest.mark.slow
def test_sweep_two_runs_on_local_ray(tmp_path) -> None:
    pytest.importorskip("ray")
    _, d = _configs(tmp_path)
    logdir = tmp_path / "sweep"
    # 2 runs: seed 0 on cpu succeeds, the bogus device fails at run time; both are reported
    rc = sweep.main(["--config", str(d), "--seeds", "1", "--grid", "run.device=cpu,bogus", "--logdir", str(logdir),
                     "--num-cpus", "2", "--name", "t"])
    assert rc == 1  # one run failed
    (out_dir,) = (logdir / "t").glob("sweep-*")
    with (out_dir / "summary.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["status"] for r in rows] == ["completed", "failed"]
    assert "device" in rows[1]["error"]
    assert Path(rows[0]["run_dir"], "metrics.csv").is_file()
    md = (out_dir / "summary.md").read_text()
    assert "1 failed" in md and "run.device=cpu" in md
