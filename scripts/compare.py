#!/usr/bin/env python
"""Run configs side by side on the same seeds and write a comparison (table + learning curves).

    python scripts/compare.py --configs configs/navigation_1agents.yaml configs/navigation_1agents_dqn.yaml
                              --seeds 3 [--trials T] [--jobs J] [--out docs/comparison.md]
                              [--logdir runs/compare] [--set key=value ...]

Every (config, seed) is one normal training run (``run.seed = seed``, output in
``<logdir>/<run.name>/<timestamp>/`` with its ``metrics.csv``, events and checkpoints, plus a
``summary.json``). Runs go in ``--jobs`` subprocesses (default 1; ``--jobs 0`` runs them in
this process). The markdown table holds, per config: success after 500/1000/2000 trials (the
100-trial block ending there; mean ± std over seeds, [min, max]), trials to first reach 90%
success in a block, wall seconds per 1000 trials, env steps, and model size (FALCON: mean
nodes per network; DQN: parameters); one PNG per task overlays the configs' mean curves
(shaded: min-max over seeds). ``--run-one`` runs a single (config, seed) and prints its
summary as JSON (what the subprocesses and ``scripts/sweep.py`` call).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import statistics
import subprocess
import sys
import time
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CHECKPOINTS = (500, 1000, 2000)
TARGET = 0.9
SUMMARY_NAME = "summary.json"


# ============================================================================================
# One run
# ============================================================================================


def run_one(config: str | os.PathLike[str], overrides: Sequence[str] = (), logdir: str | os.PathLike[str] = "runs/compare") -> dict[str, Any]:
    """Train one config (with ``overrides``) in a new run dir; returns (and saves) its summary."""
    import torch

    from torchrl_falcon.trainer import load_train_config, make_trainer, new_run_dir

    cfg = load_train_config(config, list(overrides))
    torch.set_num_threads(cfg.run.threads)
    run_dir = new_run_dir(logdir, cfg.run.name)
    trainer = make_trainer(cfg, run_dir, quiet=True, handle_sigint=False, stream=open(os.devnull, "w"))  # noqa: SIM115
    result = trainer.train()
    summary = summarize(
        result.rows,
        config=str(config),
        overrides=list(overrides),
        algo=cfg.algo,
        task=cfg.env.task,
        n_agents=cfg.env.n_agents,
        seed=cfg.run.seed,
        status=result.status,
        run_dir=str(run_dir),
        model=trainer.model_size(),
        block_trials=cfg.logger.block_trials,
    )
    (run_dir / SUMMARY_NAME).write_text(json.dumps(summary, indent=1))
    return summary


def summarize(rows: list[dict[str, float]], **info: Any) -> dict[str, Any]:
    """Per-run numbers from the metrics rows (one per block)."""
    by_trials = {int(r["trials"]): r for r in rows}
    success_at = {str(t): (by_trials[t]["success"] if t in by_trials else None) for t in CHECKPOINTS}
    first_90 = next((int(r["trials"]) for r in rows if r["success"] >= TARGET), None)
    last = rows[-1] if rows else {}
    trials = int(last.get("trials", 0))
    wall = float(last.get("wall_s", math.nan))
    return {
        **info,
        "trials": trials,
        "env_steps": int(last.get("env_steps", 0)),
        "wall_s": wall,
        "wall_s_per_1000_trials": 1000 * wall / trials if trials else math.nan,
        "success_at": success_at,
        "final_success": float(last.get("success", math.nan)),
        "trials_to_90": first_90,
        "curve": [[int(r["trials"]), float(r["success"])] for r in rows],
    }


# ============================================================================================
# Many runs
# ============================================================================================


def _run_cmd(config: str, overrides: Sequence[str], logdir: str) -> list[str]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--run-one", str(config), "--logdir", str(logdir)]
    for o in overrides:
        cmd += ["--set", o]
    return cmd


def run_many(jobs_spec: list[tuple[str, list[str]]], logdir: str, jobs: int = 1, say=print) -> list[dict[str, Any]]:
    """Run (config, overrides) pairs; a failed run is reported with its error, the others kept."""
    results: list[dict[str, Any] | None] = [None] * len(jobs_spec)
    if jobs <= 0:
        for i, (config, overrides) in enumerate(jobs_spec):
            t0 = time.perf_counter()
            try:
                results[i] = run_one(config, overrides, logdir)
            except Exception as exc:  # reported; the others go on
                results[i] = _failure(config, overrides, f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=3)}")
            say(_progress_line(results[i], time.perf_counter() - t0))
        return results  # type: ignore[return-value]
    pending = list(enumerate(jobs_spec))
    running: list[tuple[int, subprocess.Popen, float]] = []
    while pending or running:
        while pending and len(running) < jobs:
            i, (config, overrides) = pending.pop(0)
            proc = subprocess.Popen(_run_cmd(config, overrides, logdir), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            running.append((i, proc, time.perf_counter()))
        time.sleep(0.2)
        for item in list(running):
            i, proc, t0 = item
            if proc.poll() is None:
                continue
            running.remove(item)
            out, err = proc.communicate()
            config, overrides = jobs_spec[i]
            results[i] = _parse_result(out, err, proc.returncode, config, overrides)
            say(_progress_line(results[i], time.perf_counter() - t0))
    return results  # type: ignore[return-value]


def _parse_result(out: str, err: str, rc: int, config: str, overrides: Sequence[str]) -> dict[str, Any]:
    if rc == 0:
        for line in reversed(out.strip().splitlines()):
            if line.startswith("{"):
                return json.loads(line)
    tail = "\n".join(err.strip().splitlines()[-8:])
    return _failure(config, overrides, f"exit status {rc}: {tail}")


def _failure(config: str, overrides: Sequence[str], error: str) -> dict[str, Any]:
    seed = next((o.split("=", 1)[1] for o in overrides if o.startswith("run.seed=")), None)
    return {"config": str(config), "overrides": list(overrides), "seed": seed, "status": "failed", "error": error}


def _progress_line(r: dict[str, Any], dt: float) -> str:
    name = f"{Path(r['config']).name} seed {r.get('seed')}"
    if r.get("status") == "failed":
        return f"FAILED {name}: {r['error'].splitlines()[0] if r['error'] else ''}"
    return f"done {name}: {r['trials']} trials, final block success {100 * r['final_success']:.1f}%, {dt:.0f} s ({r['run_dir']})"


# ============================================================================================
# Report
# ============================================================================================


def _stats(values: list[float]) -> str:
    vals = [v for v in values if v is not None and not math.isnan(v)]
    if not vals:
        return "-"
    mean = statistics.fmean(vals)
    sd = statistics.stdev(vals) if len(vals) > 1 else 0.0
    return f"{100 * mean:.1f} ± {100 * sd:.1f} [{100 * min(vals):.0f}, {100 * max(vals):.0f}]"


def _model_text(runs: list[dict[str, Any]]) -> str:
    models = [r["model"] for r in runs]
    kind = models[0]["kind"]
    vals = [m["value"] for m in models]
    if kind == "nodes":
        floats = statistics.fmean(m["floats"] for m in models)
        return f"{statistics.fmean(vals):.0f} nodes/net ({floats:,.0f} floats)"
    return f"{vals[0]:,.0f} parameters"


def group_runs(results: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in results:
        groups.setdefault(r["config"], []).append(r)
    return groups


def table(results: list[dict[str, Any]]) -> str:
    head = (
        "| config | algo | task | agents | seeds | success @500 | success @1000 | success @2000 | trials to 90% "
        "| wall s / 1000 trials | env steps | model size |\n|---|---|---|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for config, runs in group_runs(results).items():
        ok = [r for r in runs if r.get("status") != "failed"]
        if not ok:
            lines.append(f"| `{Path(config).name}` | | | | 0/{len(runs)} (all failed) | | | | | | | |")
            continue
        first = ok[0]
        reached = [r["trials_to_90"] for r in ok if r["trials_to_90"] is not None]
        to90 = f"{statistics.fmean(reached):.0f} ({len(reached)}/{len(ok)} seeds)" if reached else f"never (0/{len(ok)})"
        cells = [
            f"`{Path(config).name}`",
            first["algo"],
            first["task"],
            str(first["n_agents"]),
            f"{len(ok)}" + (f" (+{len(runs) - len(ok)} failed)" if len(ok) < len(runs) else ""),
            *[_stats([r["success_at"][str(t)] for r in ok]) for t in CHECKPOINTS],
            to90,
            f"{statistics.fmean(r['wall_s_per_1000_trials'] for r in ok):.0f}",
            f"{statistics.fmean(r['env_steps'] for r in ok):,.0f}",
            _model_text(ok),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(results: list[dict[str, Any]], out_dir: Path, stem: str) -> list[Path]:
    """One PNG per (task, n_agents): mean success per block over seeds, shaded min-max."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    ok = [r for r in results if r.get("status") != "failed"]
    tasks = sorted({(r["task"], r["n_agents"]) for r in ok})
    paths = []
    for task, n in tasks:
        fig, ax = plt.subplots(figsize=(6.4, 3.8), dpi=110)
        for config, runs in group_runs([r for r in ok if (r["task"], r["n_agents"]) == (task, n)]).items():
            length = min(len(r["curve"]) for r in runs)
            x = np.array([p[0] for p in runs[0]["curve"][:length]])
            y = np.array([[p[1] for p in r["curve"][:length]] for r in runs]) * 100
            line = ax.plot(x, y.mean(0), label=f"{Path(config).stem} ({runs[0]['algo']}, {len(runs)} seeds)")[0]
            ax.fill_between(x, y.min(0), y.max(0), color=line.get_color(), alpha=0.2)
        ax.axhline(100 * TARGET, color="grey", lw=0.8, ls="--")
        ax.set_xlabel("trials")
        ax.set_ylabel("success per 100-trial block (%)")
        ax.set_ylim(0, 100)
        ax.set_title(f"{task}, {n} agent{'s' if n > 1 else ''}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
        fig.tight_layout()
        path = out_dir / f"{stem}_{task}_{n}agents.png"
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths


def write_report(results: list[dict[str, Any]], out: Path, command: str, notes: str = "") -> Path:
    out.parent.mkdir(parents=True, exist_ok=True)
    pngs = plot(results, out.parent, out.stem)
    failed = [r for r in results if r.get("status") == "failed"]
    parts = [
        "# FALCON vs DQN: side-by-side comparison",
        "",
        f"Produced by `scripts/compare.py` ({time.strftime('%Y-%m-%d %H:%M')}):",
        "",
        f"```\n{command}\n```",
        "",
        "Success: navigation = share of the team's agents that reach the target, pursuit = capture "
        "(docs/training.md), per 100-trial block; `@N` = the block ending at trial N, mean ± std over "
        "seeds [min, max] (%). Trials to 90%: end of the first block with success >= 90% (mean over "
        "the seeds that got there). Wall s / 1000 trials: this machine, at the time (timings depend on "
        "the load). Model size: FALCON committed nodes per network (and the floats they hold, all "
        "networks); DQN trainable parameters.",
        "",
        table(results),
        "",
    ]
    if notes:
        parts += [notes, ""]
    for p in pngs:
        parts += [f"![{p.stem}]({p.name})", ""]
    if failed:
        parts += ["## Failed runs", ""]
        for r in failed:
            parts += [f"- `{Path(r['config']).name}` seed {r.get('seed')}: `{r['error'].splitlines()[0]}`"]
        parts.append("")
    parts += ["Run directories:", ""]
    for r in results:
        if r.get("status") != "failed":
            parts.append(f"- `{Path(r['config']).name}` seed {r['seed']}: `{r['run_dir']}`")
    out.write_text("\n".join(parts) + "\n")
    (out.with_suffix(".json")).write_text(json.dumps(results, indent=1))
    return out


# ============================================================================================
# CLI
# ============================================================================================


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", nargs="+", type=Path, help="YAML configs to compare")
    p.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 for every config (default 3)")
    p.add_argument("--trials", type=int, help="override run.trials of every config")
    p.add_argument("--jobs", type=int, default=1, help="runs at once, each in a subprocess (0: in this process)")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "comparison.md", help="markdown report (PNGs next to it)")
    p.add_argument("--logdir", default="runs/compare", help="root of the run directories")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="override for every config")
    p.add_argument("--notes", default="", help="text added under the table")
    p.add_argument("--reuse", type=Path, metavar="JSON",
                   help="take the completed runs of the same (config, overrides) from a previous report's .json instead of rerunning them")
    p.add_argument("--run-one", type=Path, metavar="CONFIG", help=argparse.SUPPRESS)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from torchrl_falcon.config import ConfigError
    from torchrl_falcon.run_guard import check_train_config
    from torchrl_falcon.trainer import load_train_config

    if args.run_one is not None:
        summary = run_one(args.run_one, args.overrides, args.logdir)
        print(json.dumps(summary))
        return 0
    if not args.configs:
        print("error: pass --configs A.yaml B.yaml ...", file=sys.stderr)
        return 2
    common = [*(["logger.image_every_trials=0"]), *([f"run.trials={args.trials}"] if args.trials else []), *args.overrides]
    spec = []
    try:
        for config in args.configs:
            for seed in range(args.seeds):
                overrides = [*common, f"run.seed={seed}"]
                # validate everything before running anything: keys, then cross-key combinations
                # and bounds (as scripts/train.py and scripts/sweep.py do)
                check_train_config(load_train_config(config, overrides))
                spec.append((str(config), overrides))
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    say = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    reused: dict[tuple[str, tuple[str, ...]], dict[str, Any]] = {}
    if args.reuse is not None:
        for r in json.loads(args.reuse.read_text()):
            if r.get("status") == "completed":
                reused[(r["config"], tuple(r["overrides"]))] = r
    todo = [s for s in spec if (s[0], tuple(s[1])) not in reused]
    print(f"{len(spec)} runs ({len(args.configs)} configs x {args.seeds} seeds), {len(spec) - len(todo)} reused from "
          f"{args.reuse}, {max(args.jobs, 1)} at a time", file=sys.stderr)
    fresh = iter(run_many(todo, args.logdir, args.jobs, say=say))
    results = [reused[key] if (key := (s[0], tuple(s[1]))) in reused else next(fresh) for s in spec]
    command = "python scripts/compare.py " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    out = write_report(results, args.out, command, args.notes)
    print(f"wrote {out}", file=sys.stderr)
    return 0 if all(r.get("status") != "failed" for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
