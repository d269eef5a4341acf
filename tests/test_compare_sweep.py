"""scripts/compare.py (IQM, bootstrap CIs, trials to 90%, the report from batched-seed runs) and scripts/sweep.py (Ray; skipped without ray)."""

from __future__ import annotations

import csv
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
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
collector: {kind: torchrl}
logger: {block_trials: 10, tensorboard: false}
checkpoint: {enabled: false}
dqn: {hidden: [8], batch_size: 8, buffer_size: 200, learning_starts: 16, eps_anneal: 10}
"""


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"{name}_script", ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# compare.py needs rliable (the "stats" extra; CI installs it): without it this file skips, as the Ray tests do without ray.
pytest.importorskip("rliable", reason='scripts/compare.py needs the "stats" extra: pip install -c constraints.txt -e ".[stats]"')
compare = _load("compare")
sweep = _load("sweep")


def _configs(tmp_path: Path) -> tuple[Path, Path]:
    f, d = tmp_path / "f.yaml", tmp_path / "d.yaml"
    f.write_text(FALCON)
    d.write_text(DQN)
    return f, d


TINY_EVAL = ["eval.every=10", "eval.episodes=20", "env.num_envs=1"]


def _fake_seed(label: str, success: list[float], every: int = 100, ns: float = 1.2) -> dict:
    points = [every * (i + 1) for i in range(len(success))]
    return {"label": label, "algo": "falcon", "task": "navigation", "n_agents": 1, "seed": "0", "batched": 1,
            "run_dir": "x", "commit": "abc", "eval_every": every, "trials": points[-1], "train_ns": ns, "model": 10.0,
            "wall_s": 5.0, "eval": {p: {"success_rate": s, "normalized_step": ns} for p, s in zip(points, success, strict=True)}}


def test_iqm_of_known_arrays() -> None:
    assert compare.iqm(np.arange(1, 9)) == pytest.approx(4.5)  # middle four of 1..8: 3, 4, 5, 6
    assert compare.iqm(np.array([0, 0, 1, 2, 3, 4, 100, 100])) == pytest.approx(2.5)  # outliers trimmed: 1, 2, 3, 4
    assert compare.iqm(np.arange(10)) == pytest.approx(4.5)  # 10 values: 2 cut at each end, mean of 2..7
    est = compare.interval_estimates(np.array([[0.0, 1.0], [0.0, 1.0], [1.0, 1.0], [1.0, np.nan]]), reps=200)
    assert est["iqm"][0] == pytest.approx(0.5) and list(est["n"]) == [4, 3]  # nan left out
    assert est["iqm"][1] == est["lo"][1] == est["hi"][1] == 1.0  # every seed at 1: a point interval


def test_ci_brackets_the_iqm() -> None:
    rng = np.random.default_rng(3)
    scores = rng.uniform(0.5, 1.0, size=(10, 4))
    scores[:, 3] = 0.8
    est = compare.interval_estimates(scores, reps=2000)
    for p in range(4):
        assert est["lo"][p] <= est["iqm"][p] <= est["hi"][p]
        assert est["iqm"][p] == pytest.approx(compare.iqm(scores[:, p]))
    assert all(est["hi"][p] - est["lo"][p] > 0.02 for p in range(3)) and est["lo"][3] == est["hi"][3] == pytest.approx(0.8)
    # rliable's stratified bootstrap: the IQM of resampled runs, bounded by the data, seeded
    one = compare.interval_estimates(scores[:, :1], reps=4000, seed=1)
    assert scores[:, 0].min() <= one["lo"][0] < compare.iqm(scores[:, 0]) < one["hi"][0] <= scores[:, 0].max()
    assert compare.interval_estimates(scores[:, :1], reps=500, seed=1) == compare.interval_estimates(scores[:, :1], reps=500, seed=1)
    assert est["method"].startswith("rliable.library.get_interval_estimates")
    with pytest.raises(ValueError, match="runs, points"):
        compare.interval_estimates(scores[:, 0])


def test_the_stats_extra_gives_rliable_metrics_and_library() -> None:
    # issue 28: rliable.library failed to import (arch 7.2 on pandas 3); the extra pins pandas < 3
    from rliable import library, metrics

    # hand-computed IQM: 8 values, the middle four (3, 4, 5, 6) -> 4.5; one task of 8 runs
    scores = np.array([[1.0], [2.0], [3.0], [4.0], [5.0], [6.0], [7.0], [8.0]])
    point, ci = library.get_interval_estimates({"a": scores}, lambda s: np.array([metrics.aggregate_iqm(s)]), reps=2000,
                                               random_state=np.random.RandomState(0))
    assert float(point["a"][0]) == pytest.approx(4.5) and compare.iqm(scores) == pytest.approx(4.5)
    assert 1.0 <= float(ci["a"][0][0]) < 4.5 < float(ci["a"][1][0]) <= 8.0


def test_trials_to_target_per_seed_and_censored() -> None:
    assert compare.first_reach([100, 200, 300], [0.5, 0.91, 0.8]) == 200
    assert compare.first_reach([100, 200], [0.5, 0.89]) is None
    seeds = [_fake_seed("a", s) for s in ([0.5, 0.9, 0.95], [0.95, 0.9, 0.9], [0.2, 0.5, 0.92], [0.1, 0.2, 0.3])]
    a = compare.aggregate(seeds, reps=500)
    t = a["trials_to_target"]
    assert t["per_seed"] == [200, 100, 300, None] and t["reached"] == 3 and t["censored_at"] == 400
    assert t["iqm"] == pytest.approx(250.0)  # IQM of 100, 200, 300, 400 (never = one interval past the budget)
    assert t["lo"] <= t["iqm"] <= t["hi"]
    assert a["points"] == [100, 200, 300] and a["success"]["iqm"][1] == pytest.approx(0.7)  # 0.2, [0.5, 0.9], 0.9
    assert compare._trials_text({**t, "iqm": 400.0, "lo": 300.0, "hi": 400.0}, 4) == "> 300 [300, > 300] (3/4 seeds)"


def test_compare_launches_batched_seeds_and_regenerates_the_doc(tmp_path) -> None:
    f, d = _configs(tmp_path)
    out = tmp_path / "docs" / "comparison.md"
    logdir = tmp_path / "runs"
    args = ["--seeds", "3", "--trials", "20", "--jobs", "0", "--reps", "300", *[a for o in TINY_EVAL for a in ("--set", o)]]
    rc = compare.main(["--configs", str(f), str(d), *args, "--out", str(out), "--logdir", str(logdir)])
    assert rc == 0
    text = out.read_text()
    commit = compare.git_commit()
    assert f"from runs at commit `{commit}`" in text and "python scripts/compare.py --configs" in text
    assert "| `f` | falcon | navigation | 1 | 3 (batched 3) |" in text  # FALCON: one process, run.seeds=3
    assert "| `d` | dqn | navigation | 1 | 3 |" in text  # collector.kind torchrl refuses run.seeds: one run per seed
    assert "Fewer than 10 seeds" in text and "trials to 90% eval success" in text and "## Per evaluation point" in text
    assert (out.parent / "comparison_navigation_1agents.png").stat().st_size > 1000
    data = json.loads(out.with_suffix(".json").read_text())
    by = {a["label"]: a for a in data["configs"]}
    assert by["f"]["points"] == [10, 20] and by["f"]["seeds"] == 3 and by["f"]["batched"] == [3]
    assert len(by["f"]["run_dirs"]) == 1 and len(by["d"]["run_dirs"]) == 3
    for a in by.values():
        for k in range(2):
            assert a["success"]["lo"][k] <= a["success"]["iqm"][k] <= a["success"]["hi"][k]
            assert a["success"]["iqm"][k] == pytest.approx(compare.iqm(np.array(a["per_seed_success"])[:, k]))
    # the same report again from the run dirs alone (no training)
    dirs = [str(p) for a in by.values() for p in a["run_dirs"]]
    again = tmp_path / "again.md"
    assert compare.main(["--runs", *dirs, "--out", str(again), "--reps", "300"]) == 0
    notes, annotated = tmp_path / "notes.md", tmp_path / "annotated.md"
    notes.write_text("## Reading the table\n\nDQN is ahead here.\n")
    assert compare.main(["--runs", *dirs, "--out", str(annotated), "--reps", "300", "--notes", f"@{tmp_path / 'none.md'}"]) == 2
    assert compare.main(["--runs", *dirs, "--out", str(annotated), "--reps", "300", "--notes", f"@{notes}"]) == 0
    assert "## Reading the table\n\nDQN is ahead here." in annotated.read_text()
    regenerated = json.loads(again.with_suffix(".json").read_text())["configs"]
    assert json.dumps(regenerated) == json.dumps(data["configs"])  # as text: nan (no success yet) equals itself
    tables = lambda t: t.split("Protocol:")[1].split("![")[0] + t.split("## Per evaluation point")[1].split("## Runs")[0]  # noqa: E731
    assert tables(text) == tables(again.read_text())
    # runs of another commit are refused unless allowed
    info = Path(dirs[0]) / compare.RUN_INFO
    info.write_text(json.dumps({**json.loads(info.read_text()), "commit": "0" * 40}))
    assert compare.main(["--runs", *dirs, "--out", str(again), "--reps", "300"]) == 2
    assert compare.main(["--runs", *dirs, "--out", str(again), "--reps", "300", "--allow-mixed-commits"]) == 0


def test_compare_errors(tmp_path, capsys, monkeypatch) -> None:
    f, _ = _configs(tmp_path)
    logdir = tmp_path / "runs"
    # the keys load; the combination is what check_train_config refuses: nothing runs
    rc = compare.main(["--configs", str(f), "--seeds", "1", "--jobs", "0", "--out", str(tmp_path / "c.md"),
                       "--logdir", str(logdir), "--set", "falcon.state_groups=[1,2]"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "falcon.state_groups [1, 2] sum to 3, but the observation" in err and "Traceback" not in err
    assert not logdir.exists() and not (tmp_path / "c.md").exists()
    run = tmp_path / "r"
    run.mkdir()
    (run / "config.yaml").write_text("run: {name: x}\n")
    assert compare.main(["--runs", str(run), "--out", str(tmp_path / "c.md")]) == 2
    assert "no eval.csv (the run had eval.every: 0)" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "rliable", None)  # the stats extra missing
    with pytest.raises(SystemExit, match=r'pip install -c constraints.txt -e "\.\[stats\]"'):
        compare.main(["--runs", str(run)])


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


def test_sweep_trial_run_dir_is_in_the_sweep_dir_whatever_the_worker_dir(tmp_path) -> None:
    """Issue 27: a reused actor's or remote node's trial dir is a staging copy under Ray's session
    dir; the run goes to the trial's directory in the sweep's experiment dir instead."""
    exp = tmp_path / "sweep-1" / "tune"
    exp.mkdir(parents=True)
    staged = "/tmp/ray/session_2026/artifacts/2026-01-01/tune/working_dirs/_trial_ab_00001_1_seed=1"
    assert sweep._trial_run_dir(staged, str(exp)) == exp / "_trial_ab_00001_1_seed=1" / "run"
    with pytest.raises(RuntimeError, match="needs its --logdir on a file system shared by every node"):
        sweep._trial_run_dir(staged, str(tmp_path / "elsewhere"))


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
        # issue 27: every trial's run is in the sweep dir (one directory per trial with its run),
        # also those on reused actors and on the second node (before: Ray's session temp dir)
        trial_dirs = sorted(p.parent for p in out_dir.glob("tune/*/params.json"))
        assert len(trial_dirs) == 4
        assert sorted(Path(r["run_dir"]) for r in rows) == [d / "run" for d in trial_dirs]
        for d in trial_dirs:
            assert len((d / "run" / "metrics.csv").read_text().splitlines()) == 3  # header, blocks at 10 and 20
            assert (d / "run" / "config.yaml").is_file() and (d / "run" / "checkpoints" / "checkpoint.pt").is_file()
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


def test_compare_plan_batches_and_labels_variants(tmp_path) -> None:
    f, d = _configs(tmp_path)
    jobs = compare.plan([f, d], 3, ["run.trials=20", "env.num_envs=1"], suffix="+br")
    assert [(Path(c).stem, label) for c, _, label in jobs] == [("f", "f+br")] + [("d", "d+br")] * 3  # d: torchrl collector, one run per seed
    assert "run.seeds=3" in jobs[0][1] and [o for o in jobs[1][1] if o.startswith("run.seed=")] == ["run.seed=0"]


def test_launch_survives_more_output_than_a_pipe_holds(tmp_path, monkeypatch) -> None:
    """A 10-seed run prints > 64 KB; launch() must not block it (its output goes to a log file)."""
    run_dir = tmp_path / "runs" / "r" / "t0"
    run_dir.mkdir(parents=True)
    script = f"import sys\nfor i in range(3000): print('x' * 100)\nprint('done: run dir {run_dir}')\n"
    monkeypatch.setattr(compare, "_train_cmd", lambda config, overrides, logdir: [sys.executable, "-c", script])
    said: list[str] = []
    dirs = compare.launch([("c.yaml", ["run.seeds=10"], "c")], str(tmp_path / "runs"), parallel=1, say=said.append)
    assert dirs == [run_dir] and said and json.loads((run_dir / compare.RUN_INFO).read_text())["label"] == "c"
    (log,) = (tmp_path / "runs" / "compare-logs").iterdir()
    assert log.stat().st_size > 300_000  # every line kept, none lost
