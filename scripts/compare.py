#!/usr/bin/env python
"""Compare configs on greedy evaluation: IQM over seeds with 95% stratified-bootstrap CIs.

    # launch and report: every config on seeds 0..N-1, batched in one process per config
    # (run.seeds = N) where the config allows it, else one run per seed
    python scripts/compare.py --configs configs/tuned_navigation_1agents.yaml configs/navigation_1agents_dqn.yaml \\
        --seeds 10 [--trials T] [--jobs J] [--no-batch] [--set key=value ...] [--logdir runs/compare] \\
        [--out docs/comparison.md]
    # report on existing run dirs (scripts/train.py or compare.py runs, batched or single)
    python scripts/compare.py --runs runs/compare/*/* [--out docs/comparison.md] [--allow-mixed-commits]

Every run evaluates its policy greedily on the held-out fields of ``eval`` (the same fields for
every run and algorithm; ``torchrl_falcon/evaluation.py``) every ``eval.every`` trials; this
script reads each run dir's ``eval.csv`` (one row per evaluation, or per seed and evaluation
for a batched run) and aggregates, per config and evaluation point, over the seeds:

- the **interquartile mean** (IQM: the mean of the middle 50% of the seeds' values,
  ``rliable.metrics.aggregate_iqm``) of eval success and eval normalized step, with **95%
  stratified-bootstrap confidence intervals** (percentile method, runs resampled with
  replacement; ``rliable.library.get_interval_estimates``);
- **trials to 90% eval success**: per seed the first evaluation point with success >= 90%
  (a seed that never gets there counts as ``budget + eval.every``, reported as ``> budget``),
  IQM with its CI;
- sample-efficiency curves (IQM, CI band) as one PNG per task and team size.

The report (``--out``, default ``docs/comparison.md``, plus a ``.json`` with every number) holds
the git commit of the runs (``compare_run.json`` in each run dir this script launched; with
``--runs``, mixed commits are refused unless ``--allow-mixed-commits``) and the command.
rliable is the ``stats`` extra: ``pip install -c constraints.txt -e ".[stats]"``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
import shlex
import subprocess
import sys
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchrl_falcon.provenance import run_commit, source_commit  # noqa: E402  (after the path insert)

TARGET = 0.9
RUN_INFO = "compare_run.json"
INSTALL_HINT = 'pip install -c constraints.txt -e ".[stats]"'
MIN_SEEDS = 10  # the protocol: >= 10 seeds per config


# ============================================================================================
# Statistics: IQM and stratified-bootstrap CIs
# ============================================================================================


def _rliable() -> tuple[Any, Any]:
    """rliable's ``metrics`` (IQM) and ``library`` (stratified bootstrap): the ``stats`` extra.

    ``library`` imports ``arch``, which fails on pandas 3 (``deprecate_kwarg``): the extra pins
    ``pandas<3`` for it, so a failure here means an environment not installed from constraints.txt.
    """
    try:
        from rliable import library, metrics
    except Exception as exc:  # ImportError, or arch's TypeError on pandas 3
        raise SystemExit(
            f"scripts/compare.py needs rliable's metrics and library (the 'stats' extra): {INSTALL_HINT} "
            f"(importing them failed: {type(exc).__name__}: {exc})"
        ) from exc
    return metrics, library


def iqm(scores: np.ndarray) -> float:
    """Interquartile mean of all values (``rliable.metrics.aggregate_iqm``: 25% trimmed mean)."""
    return float(_rliable()[0].aggregate_iqm(np.asarray(scores, dtype=np.float64)))


def interval_estimates(scores: np.ndarray, reps: int = 10000, seed: int = 0) -> dict[str, Any]:
    """IQM and 95% CI per column of ``scores`` ``[runs, points]`` (nan entries are left out).

    Returns ``{"iqm": [P], "lo": [P], "hi": [P], "n": [P], "method": str}``.
    """
    metrics, library = _rliable()
    x = np.asarray(scores, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"interval_estimates: scores must be [runs, points], got shape {x.shape}")
    points = x.shape[1]
    out = {"iqm": np.full(points, np.nan), "lo": np.full(points, np.nan), "hi": np.full(points, np.nan),
           "n": np.zeros(points, dtype=int)}
    method = "rliable.library.get_interval_estimates (stratified bootstrap, percentile)"
    one = lambda s: np.array([metrics.aggregate_iqm(s)])  # noqa: E731
    for p in range(points):
        col = x[:, p]
        col = col[np.isfinite(col)]
        out["n"][p] = col.size
        if col.size == 0:
            continue
        s = col.reshape(-1, 1)  # [runs, 1 task]
        out["iqm"][p] = float(metrics.aggregate_iqm(s))
        if col.size == 1:
            out["lo"][p] = out["hi"][p] = out["iqm"][p]
            continue
        # rliable 1.2's StratifiedBootstrap.update_indices draws from numpy's global generator
        # (np.random.choice), not from random_state: seed that one for the call, then restore it.
        saved = np.random.get_state()
        np.random.seed(seed)
        try:
            with warnings.catch_warnings():  # arch's notice that rliable passes random_state, not seed
                warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)
                _, ci = library.get_interval_estimates({"a": s}, one, reps=reps, random_state=np.random.RandomState(seed))
        finally:
            np.random.set_state(saved)
        out["lo"][p], out["hi"][p] = float(np.ravel(ci["a"][0])[0]), float(np.ravel(ci["a"][1])[0])
    out["method"] = method
    return out


# ============================================================================================
# Run directories
# ============================================================================================


def git_commit(root: Path = ROOT) -> str:
    """``HEAD``'s hash, ``+dirty`` if tracked files differ from it; ``unknown`` outside git."""
    head, dirty = source_commit(root)
    return "unknown" if head is None else head + ("+dirty" if dirty else "")


def _read_csv(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def _num(v: str) -> float:
    return float(v) if v not in ("", "nan", None) else math.nan


def load_run(run_dir: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The seeds of one run dir: one dict per seed with its evaluations and final training numbers.

    Keys: ``label`` (the config's ``run.name``), ``algo``, ``task``, ``n_agents``, ``seed``,
    ``batched`` (seeds in the run), ``run_dir``, ``commit``, ``eval`` (``{point: row}``, row
    with ``success_rate`` and ``normalized_step``), ``eval_every``, ``trials``, ``train_ns``
    (the last block's training normalized step), ``model`` (nodes per network, nan for DQN),
    ``wall_s`` (training time of the whole run: all its seeds together).
    """
    import yaml

    run_dir = Path(run_dir)
    cfg_path, eval_path = run_dir / "config.yaml", run_dir / "eval.csv"
    if not cfg_path.is_file():
        raise FileNotFoundError(f"{run_dir}: no config.yaml (not a run directory of scripts/train.py)")
    if not eval_path.is_file():
        raise FileNotFoundError(f"{run_dir}: no eval.csv (the run had eval.every: 0); rerun it with evaluation on")
    cfg = yaml.safe_load(cfg_path.read_text()) or {}
    run, env, ev = cfg.get("run", {}), cfg.get("env", {}), cfg.get("eval", {})
    seeds = int(run.get("seeds", 1))
    info_path = run_dir / RUN_INFO
    info = json.loads(info_path.read_text()) if info_path.is_file() else {}
    label = info.get("label") or run.get("name") or run_dir.parent.name
    per: dict[int, dict[int, dict[str, float]]] = {}
    for r in _read_csv(eval_path):
        k = int(r["seed"]) if "seed" in r else 0
        per.setdefault(k, {})[int(r["trials"])] = {"success_rate": _num(r["success_rate"]),
                                                   "normalized_step": _num(r["normalized_step"])}
    metrics_rows = _read_csv(run_dir / "metrics.csv") if (run_dir / "metrics.csv").is_file() else []
    last: dict[int, dict[str, str]] = {}
    for r in metrics_rows:
        last[int(r["seed"]) if "seed" in r else 0] = r
    wall = max((_num(r.get("wall_s", "nan")) for r in metrics_rows), default=math.nan)
    out = []
    for k in range(seeds):
        m = last.get(k, {})
        out.append({
            "label": label,
            "algo": cfg.get("algo", "falcon"),
            "task": env.get("task", "navigation"),
            "n_agents": int(env.get("n_agents", 1)),
            "seed": f"{run.get('seed', 0)}:{k}" if seeds > 1 else str(run.get("seed", 0)),
            "batched": seeds,
            "run_dir": str(run_dir),
            "commit": info.get("commit") or run_commit(run_dir) or "unknown",
            "eval": per.get(k, {}),
            "eval_every": int(ev.get("every", 100)),
            "trials": int(m["trials"]) if m else int(run.get("trials", 0)),
            "train_ns": _num(m.get("normalized_step", "nan")) if m else math.nan,
            "model": _num(m.get("nodes", "nan")) if m else math.nan,
            "wall_s": wall,
        })
    return out


def first_reach(points: Sequence[int], success: Sequence[float], target: float = TARGET) -> int | None:
    """The first evaluation point with success >= ``target`` (None: never)."""
    return next((p for p, s in zip(points, success, strict=True) if s >= target), None)


def aggregate(seeds: list[dict[str, Any]], reps: int = 10000, seed: int = 0, target: float = TARGET) -> dict[str, Any]:
    """One config's numbers over its seeds (see the module doc): curves, final, trials to 90%."""
    common = sorted(set.intersection(*(set(s["eval"]) for s in seeds)))
    if not common:
        raise ValueError(f"{seeds[0]['label']}: its seeds share no evaluation point (eval.every differs?)")
    succ = np.array([[s["eval"][p]["success_rate"] for p in common] for s in seeds])
    nstep = np.array([[s["eval"][p]["normalized_step"] for p in common] for s in seeds])
    budget = common[-1]
    every = seeds[0]["eval_every"] or (common[1] - common[0] if len(common) > 1 else budget)
    reached = [first_reach(common, row, target) for row in succ]
    censored = budget + every  # "never": one evaluation interval past the budget
    to90 = np.array([[r if r is not None else censored] for r in reached], dtype=np.float64)
    s_est = interval_estimates(succ, reps, seed)
    n_est = interval_estimates(nstep, reps, seed)
    t_est = interval_estimates(to90, reps, seed)
    first = seeds[0]
    commits = sorted({s["commit"] for s in seeds})
    return {
        "label": first["label"], "algo": first["algo"], "task": first["task"], "n_agents": first["n_agents"],
        "seeds": len(seeds), "batched": sorted({s["batched"] for s in seeds}), "commits": commits,
        "points": common,
        "success": {k: np.asarray(v).tolist() for k, v in s_est.items() if k != "method"},
        "normalized_step": {k: np.asarray(v).tolist() for k, v in n_est.items() if k != "method"},
        "trials_to_target": {"iqm": float(t_est["iqm"][0]), "lo": float(t_est["lo"][0]), "hi": float(t_est["hi"][0]),
                             "reached": sum(r is not None for r in reached), "censored_at": censored, "budget": budget,
                             "per_seed": reached, "target": target},
        "per_seed_success": succ.tolist(),
        "train_normalized_step_last_block": _finite_mean([s["train_ns"] for s in seeds]),
        "model": _finite_mean([s["model"] for s in seeds]),
        "wall_s_per_1000_trials_per_run": _finite_mean([1000 * s["wall_s"] / s["trials"] for s in seeds if s["trials"]]),
        "method": s_est["method"],
        "run_dirs": sorted({s["run_dir"] for s in seeds}),
    }


def _finite_mean(vals: Sequence[float]) -> float:
    v = [x for x in vals if x is not None and math.isfinite(x)]
    return float(np.mean(v)) if v else math.nan


def group(seeds: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    groups: dict[str, list[dict[str, Any]]] = {}
    for s in seeds:
        groups.setdefault(s["label"], []).append(s)
    return groups


# ============================================================================================
# Launching runs (scripts/train.py, batched seeds)
# ============================================================================================


def plan(
    configs: Sequence[Path], seeds: int, overrides: Sequence[str], batch: bool = True, suffix: str = ""
) -> list[tuple[str, list[str], str]]:
    """``(config, overrides, label)`` per run: one batched run (``run.seeds = seeds``) per config
    where its config allows it, else ``seeds`` runs with ``run.seed = 0..seeds-1``. The label is
    the config's file stem plus ``suffix`` (a variant of a config, e.g. ``--set`` an option on).

    Everything is validated first (``check_train_config``), so a bad key fails before any run.
    """
    from torchrl_falcon.config import ConfigError
    from torchrl_falcon.run_guard import check_train_config
    from torchrl_falcon.trainer import load_train_config

    jobs = []
    for config in configs:
        label = Path(config).stem + suffix
        batched = None
        if batch and seeds > 1:
            ov = [*overrides, f"run.seeds={seeds}", "run.seed=0"]
            try:
                check_train_config(load_train_config(config, ov))
                batched = ov
            except (ConfigError, ValueError) as exc:
                if "run.seeds" not in str(exc):
                    raise
        if batched is not None:
            jobs.append((str(config), batched, label))
            continue
        for k in range(seeds):
            ov = [*overrides, f"run.seed={k}"]
            check_train_config(load_train_config(config, ov))
            jobs.append((str(config), ov, label))
    return jobs


def _train_cmd(config: str, overrides: Sequence[str], logdir: str) -> list[str]:
    cmd = [sys.executable, str(ROOT / "scripts" / "train.py"), "--config", str(config), "--quiet", "--logdir", str(logdir)]
    for o in overrides:
        cmd += ["--set", o]
    return cmd


def _record(run_dir: Path, config: str, overrides: Sequence[str], label: str, commit: str) -> None:
    info = {"label": label, "config": config, "overrides": list(overrides), "commit": commit,
            "command": shlex.join(_train_cmd(config, overrides, str(run_dir.parent.parent)))}
    (run_dir / RUN_INFO).write_text(json.dumps(info, indent=1))


def launch(jobs: list[tuple[str, list[str], str]], logdir: str, parallel: int = 1, say=print) -> list[Path]:
    """Run every job through scripts/train.py (``parallel`` subprocesses; 0: in this process
    through the trainer); returns the run dirs (each gets a ``compare_run.json`` with the commit)."""
    commit = git_commit()
    dirs: list[Path] = []
    if parallel <= 0:
        from torchrl_falcon.trainer import load_train_config, make_trainer, new_run_dir

        for config, overrides, label in jobs:
            cfg = load_train_config(config, overrides)
            run_dir = new_run_dir(logdir, cfg.run.name)
            with open(os.devnull, "w") as null:
                res = make_trainer(cfg, run_dir, quiet=True, handle_sigint=False, stream=null).train()
            if res.status != "completed":
                raise RuntimeError(f"{config} {overrides}: the run ended {res.status}")
            _record(run_dir, config, overrides, label, commit)
            say(f"done {label} {' '.join(overrides)}: {run_dir}")
            dirs.append(run_dir)
        return dirs
    # Each subprocess writes into its own log file, read when it ends: a pipe that is only read at
    # the end blocks the run once its output passes the pipe buffer (64 KB: a 10-seed run's lines).
    logs = Path(logdir) / "compare-logs"
    logs.mkdir(parents=True, exist_ok=True)
    pending = list(enumerate(jobs))
    running: list[tuple[tuple[str, list[str], str], subprocess.Popen, Path]] = []
    while pending or running:
        while pending and len(running) < parallel:
            i, job = pending.pop(0)
            log = logs / f"{time.strftime('%Y%m%d-%H%M%S')}-{i}-{job[2]}.log"
            with log.open("w") as f:
                proc = subprocess.Popen(_train_cmd(job[0], job[1], logdir), stdout=f, stderr=subprocess.STDOUT, text=True)
            running.append((job, proc, log))
        time.sleep(0.5)
        for item in list(running):
            job, proc, log = item
            if proc.poll() is None:
                continue
            running.remove(item)
            out = log.read_text()
            match = re.findall(r"run dir:? (\S+)\s*$", out, flags=re.M)
            if proc.returncode != 0 or not match:
                tail = "\n".join(out.strip().splitlines()[-8:])
                raise RuntimeError(f"{job[0]} {job[1]}: scripts/train.py exited {proc.returncode}:\n{tail}")
            run_dir = Path(match[-1])
            _record(run_dir, *job, commit)
            say(f"done {job[2]} {' '.join(job[1])}: {run_dir}")
            dirs.append(run_dir)
    return dirs


# ============================================================================================
# Report
# ============================================================================================


def _pct(v: float) -> str:
    return "-" if not math.isfinite(v) else f"{100 * v:.1f}"


def _ci(est: dict[str, Any], i: int, pct: bool = True, digits: int = 3) -> str:
    f = _pct if pct else (lambda v: "-" if not math.isfinite(v) else f"{v:.{digits}f}")
    return f"{f(est['iqm'][i])} [{f(est['lo'][i])}, {f(est['hi'][i])}]"


def _trials_text(t: dict[str, Any], seeds: int) -> str:
    cens, budget = t["censored_at"], t["budget"]
    fmt = lambda v: f"> {budget}" if v >= cens else f"{v:.0f}"  # noqa: E731
    return f"{fmt(t['iqm'])} [{fmt(t['lo'])}, {fmt(t['hi'])}] ({t['reached']}/{seeds} seeds)"


def table(aggs: list[dict[str, Any]]) -> str:
    head = ("| config | algo | task | agents | seeds | eval success % at the last point | trials to 90% eval success "
            "| eval normalized step at the last point | train normalized step (last block) | model | train s / 1000 trials |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    for a in aggs:
        last = len(a["points"]) - 1
        batched = [b for b in a["batched"] if b > 1]
        model = "-" if not math.isfinite(a["model"]) else f"{a['model']:.0f} nodes/net"
        cells = [
            f"`{a['label']}`", a["algo"], a["task"], str(a["n_agents"]),
            f"{a['seeds']}" + (f" (batched {batched[0]})" if batched else ""),
            f"{_ci(a['success'], last)} @ {a['points'][last]}",
            _trials_text(a["trials_to_target"], a["seeds"]),
            _ci(a["normalized_step"], last, pct=False),
            "-" if not math.isfinite(a["train_normalized_step_last_block"]) else f"{a['train_normalized_step_last_block']:.3f}",
            model,
            "-" if not math.isfinite(a["wall_s_per_1000_trials_per_run"]) else f"{a['wall_s_per_1000_trials_per_run']:.0f}"
            + (" (all seeds)" if batched else ""),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def points_table(a: dict[str, Any]) -> str:
    lines = [f"`{a['label']}` ({a['algo']}, {a['seeds']} seeds)", "",
             "| trials | eval success % IQM [95% CI] | eval normalized step IQM [95% CI] |", "|---|---|---|"]
    for i, p in enumerate(a["points"]):
        lines.append(f"| {p} | {_ci(a['success'], i)} | {_ci(a['normalized_step'], i, pct=False)} |")
    return "\n".join(lines)


def plot(aggs: list[dict[str, Any]], out_dir: Path, stem: str) -> list[Path]:
    """One PNG per (task, n_agents): IQM eval success and normalized step with 95% CI bands."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for task, n in sorted({(a["task"], a["n_agents"]) for a in aggs}):
        fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 3.8), dpi=110)
        for a in [a for a in aggs if (a["task"], a["n_agents"]) == (task, n)]:
            x = np.array(a["points"])
            s = {k: 100 * np.array(v, dtype=float) for k, v in a["success"].items() if k != "n"}
            line = ax.plot(x, s["iqm"], label=f"{a['label']} ({a['algo']}, {a['seeds']} seeds)")[0]
            ax.fill_between(x, s["lo"], s["hi"], color=line.get_color(), alpha=0.2)
            ns = {k: np.array(v, dtype=float) for k, v in a["normalized_step"].items() if k != "n"}
            bx.plot(x, ns["iqm"], color=line.get_color())
            bx.fill_between(x, ns["lo"], ns["hi"], color=line.get_color(), alpha=0.2)
        ax.axhline(100 * TARGET, color="grey", lw=0.8, ls="--")
        ax.set(xlabel="training trials", ylabel="greedy eval success (%), IQM", ylim=(0, 100))
        bx.set(xlabel="training trials", ylabel="eval normalized step, IQM")
        title = f"{task}, {n} agent{'s' if n > 1 else ''}: IQM over seeds, 95% stratified-bootstrap CI"
        fig.suptitle(title, fontsize=10)
        for a_ in (ax, bx):
            a_.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
        fig.tight_layout()
        path = out_dir / f"{stem}_{task}_{n}agents.png"
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths


def write_report(aggs: list[dict[str, Any]], out: Path, command: str, commit: str, notes: str = "") -> Path:
    """``out`` (markdown), its PNGs next to it and ``out.with_suffix('.json')`` (every number)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    pngs = plot(aggs, out.parent, out.stem)
    few = [a["label"] for a in aggs if a["seeds"] < MIN_SEEDS]
    parts = [
        "# FALCON vs DQN: greedy evaluation, IQM over seeds with 95% CIs",
        "",
        f"Generated by `scripts/compare.py` from runs at commit `{commit}` ({time.strftime('%Y-%m-%d %H:%M')}):",
        "",
        f"```\n{command}\n```",
        "",
        "Protocol: every run is evaluated greedily (no exploration, no learning) on the same "
        "held-out fields (`eval.episodes` fields drawn from `eval.seed`, the same for every run "
        "and algorithm) every `eval.every` training trials; batched seeds (`run.seeds`) evaluate "
        "every seed's networks on their own copy of those fields. Per evaluation point the "
        "interquartile mean (IQM) over the seeds, with a 95% stratified-bootstrap confidence "
        f"interval ({aggs[0]['method'] if aggs else ''}). Trials to 90%: per seed the first "
        "evaluation point with eval success >= 90% (never: one interval past the budget, shown "
        "as `> budget`), IQM [95% CI] over seeds. Normalized step: steps / shortest distance over "
        "the successful agents (1 is optimal). Train s / 1000 trials: training time of one run "
        "(of all its batched seeds together), on this machine at the time.",
        "",
    ]
    if few:
        parts += [f"**Fewer than {MIN_SEEDS} seeds** (not the protocol's minimum): {', '.join(f'`{x}`' for x in few)}.", ""]
    parts += [table(aggs), ""]
    if notes:
        parts += [notes, ""]
    for p in pngs:
        parts += [f"![{p.stem}]({p.name})", ""]
    parts += ["## Per evaluation point", ""]
    for a in aggs:
        parts += [points_table(a), ""]
    parts += ["## Runs", ""]
    for a in aggs:
        for d in a["run_dirs"]:
            parts.append(f"- `{a['label']}`: `{d}`")
    out.write_text("\n".join(parts) + "\n")
    out.with_suffix(".json").write_text(json.dumps({"commit": commit, "command": command, "configs": aggs}, indent=1))
    return out


# ============================================================================================
# CLI
# ============================================================================================


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--configs", nargs="+", type=Path, help="YAML configs to train and compare")
    src.add_argument("--runs", nargs="+", type=Path, help="existing run directories to aggregate (no training)")
    p.add_argument("--seeds", type=int, default=MIN_SEEDS, help=f"seeds per config (default {MIN_SEEDS})")
    p.add_argument("--trials", type=int, help="override run.trials of every config")
    p.add_argument("--no-batch", action="store_true", help="one process per seed even where run.seeds could batch them")
    p.add_argument("--label-suffix", default="", help="appended to each config's label (a variant: e.g. +br with --set propagation.backward_replay=true)")
    p.add_argument("--jobs", type=int, default=1, help="training processes at once (0: in this process)")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "comparison.md", help="markdown report (PNGs and .json next to it)")
    p.add_argument("--logdir", default="runs/compare", help="root of the run directories (--configs)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="override for every config")
    p.add_argument("--reps", type=int, default=10000, help="bootstrap replications (default 10000)")
    p.add_argument("--target", type=float, default=TARGET, help="success level of 'trials to' (default 0.9)")
    p.add_argument("--allow-mixed-commits", action="store_true", help="--runs: accept runs from different commits")
    p.add_argument("--notes", default="", help="text added under the table (@FILE: the markdown of FILE)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from torchrl_falcon.config import ConfigError

    _rliable()  # fail before any training if the stats extra is missing (or its library does not import)
    say = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    if args.seeds < 1:
        print(f"error: --seeds must be >= 1, got {args.seeds}", file=sys.stderr)
        return 2
    if args.configs:
        common = ["logger.image_every_trials=0", *([f"run.trials={args.trials}"] if args.trials else []), *args.overrides]
        try:
            jobs = plan(args.configs, args.seeds, common, batch=not args.no_batch, suffix=args.label_suffix)
        except (ConfigError, ValueError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        say(f"{len(jobs)} runs for {len(args.configs)} configs x {args.seeds} seeds "
            f"({sum('run.seeds=' in ' '.join(j[1]) for j in jobs)} batched), {max(args.jobs, 1)} at a time")
        dirs = launch(jobs, args.logdir, args.jobs, say=say)
    elif args.runs:
        dirs = args.runs
    else:
        print("error: pass --configs A.yaml B.yaml ... (train and compare) or --runs DIR ... (aggregate)", file=sys.stderr)
        return 2
    try:
        seeds = [s for d in dirs for s in load_run(d)]
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    commits = sorted({s["commit"] for s in seeds})
    if len(commits) > 1 and not args.allow_mixed_commits:
        print(f"error: the runs come from {len(commits)} commits ({', '.join(commits)}); compare runs of one commit "
              "(or pass --allow-mixed-commits)", file=sys.stderr)
        return 2
    aggs = [aggregate(g, reps=args.reps, target=args.target) for g in group(seeds).values()]
    command = "python scripts/compare.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    notes = args.notes
    if notes.startswith("@"):
        path = Path(notes[1:])
        if not path.is_file():
            print(f"error: --notes {notes}: no such file (pass @FILE with an existing markdown file, or the text itself)", file=sys.stderr)
            return 2
        notes = path.read_text().strip()
    out = write_report(aggs, args.out, command, ", ".join(commits), notes)
    say(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
