#!/usr/bin/env python
"""Seed and parameter sweeps as Ray tasks (local Ray by default, a cluster with --address).

    python scripts/sweep.py --config configs/navigation_1agents_dqn.yaml --seeds 10
                            [--grid dqn.lr=0.001,0.0003 --grid dqn.gamma=0.3,0.5 ...]
                            [--trials T] [--set key=value ...] [--address ADDR] [--num-cpus N]
                            [--logdir runs/sweep] [--name NAME]

Runs = seeds 0..N-1 x the cartesian product of the ``--grid`` values; each is one normal
training run (``scripts/compare.py``'s ``run_one``: its own run directory with
``metrics.csv``, events, checkpoints and ``summary.json``) executed as a Ray task that asks
for ``run.threads`` CPUs. Without ``--address`` a local Ray instance is started on this
machine's cores (``--num-cpus`` caps it); ``--address auto`` or ``HOST:PORT`` joins a running
cluster (every node needs this repository and its environment at the same path). The sweep
writes ``<logdir>/<name>/sweep-<timestamp>/summary.csv`` and ``summary.md`` (one row per run;
a failed run is listed with its error and the others are kept), even if some runs fail.

Ray is an optional extra: ``pip install -e ".[sweep]"``.
"""

from __future__ import annotations

import argparse
import csv
import datetime as _dt
import itertools
import math
import statistics
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

SCRIPTS = Path(__file__).resolve().parent
ROOT = SCRIPTS.parent
sys.path.insert(0, str(ROOT))

INSTALL_HINT = 'Ray is not installed: the sweep needs it (an optional extra). Install it with\n    pip install -e ".[sweep]"\n(or: pip install "ray>=2.9").'

COLUMNS = ("run", "seed", "grid", "status", "success_500", "success_1000", "success_2000", "final_success",
           "trials_to_90", "trials", "env_steps", "wall_s", "model", "run_dir", "error")


def parse_grid(items: Sequence[str]) -> dict[str, list[str]]:
    """``["dqn.lr=0.001,0.0003"]`` -> ``{"dqn.lr": ["0.001", "0.0003"]}`` (values kept as YAML text)."""
    grid: dict[str, list[str]] = {}
    for item in items:
        key, sep, values = item.partition("=")
        if not sep or not key or not values:
            raise ValueError(f"--grid {item!r} is invalid: expected KEY=V1,V2,... e.g. dqn.lr=0.001,0.0003")
        grid[key.strip()] = _split_values(values)
    return grid


def _split_values(text: str) -> list[str]:
    """Split on commas outside brackets: ``[64,64],[128]`` -> ``["[64,64]", "[128]"]``."""
    out, depth, cur = [], 0, ""
    for ch in text:
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        if ch == "," and depth == 0:
            out.append(cur)
            cur = ""
        else:
            cur += ch
    out.append(cur)
    return [v.strip() for v in out if v.strip()]


def plan(grid: dict[str, list[str]], seeds: int, common: Sequence[str]) -> list[dict[str, Any]]:
    """One entry per run: its overrides, seed and grid point."""
    keys = list(grid)
    runs = []
    for point in itertools.product(*(grid[k] for k in keys)) if keys else [()]:
        assignment = dict(zip(keys, point, strict=True))
        for seed in range(seeds):
            overrides = [*common, *(f"{k}={v}" for k, v in assignment.items()), f"run.seed={seed}"]
            runs.append({"seed": seed, "grid": assignment, "overrides": overrides})
    return runs


def _task(config: str, overrides: list[str], logdir: str, scripts_dir: str) -> dict[str, Any]:
    """The Ray task body (defined at module level, shipped by value; see ``make_remote``)."""
    import sys as _sys

    if scripts_dir not in _sys.path:
        _sys.path.insert(0, scripts_dir)
    if str(Path(scripts_dir).parent) not in _sys.path:
        _sys.path.insert(0, str(Path(scripts_dir).parent))
    import compare  # scripts/compare.py

    return compare.run_one(config, overrides, logdir)


def run_sweep(
    config: str,
    runs: list[dict[str, Any]],
    logdir: str,
    *,
    address: str | None = None,
    num_cpus: int | None = None,
    cpus_per_run: float = 1.0,
    say=print,
) -> list[dict[str, Any]]:
    """Run every planned run as a Ray task; failures are recorded, never raised."""
    import ray
    import ray.cloudpickle

    started, by_value, module = False, False, None
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address is not None:
            ray.init(address=address, **kwargs)
        else:
            ray.init(num_cpus=num_cpus, **kwargs)
        started = True
    try:
        # This file may be imported under any name (tests load it from its path): ship the
        # task function by value so workers need not import this module. (As __main__, or
        # when not in sys.modules, cloudpickle does that by itself.)
        module = sys.modules.get(__name__)
        by_value = module is not None and __name__ != "__main__"
        if by_value:
            ray.cloudpickle.register_pickle_by_value(module)
        remote = ray.remote(num_cpus=cpus_per_run, max_retries=0)(_task)
        refs = [remote.remote(config, r["overrides"], logdir, str(SCRIPTS)) for r in runs]
        results = []
        for r, ref in zip(runs, refs, strict=True):
            try:
                summary = ray.get(ref)
                summary.update(status=summary.get("status", "completed"), grid=r["grid"])
            except Exception as exc:  # RayTaskError, worker deaths: reported, others kept
                summary = {"status": "failed", "seed": r["seed"], "grid": r["grid"], "config": config,
                           "error": _short_error(exc)}
            say(_line(summary))
            results.append(summary)
        return results
    finally:
        if by_value:
            ray.cloudpickle.unregister_pickle_by_value(module)
        if started:
            ray.shutdown()


def _short_error(exc: BaseException) -> str:
    cause = getattr(exc, "cause", None)
    base = cause if isinstance(cause, BaseException) else exc
    text = f"{type(base).__name__}: {base}".strip()
    return " ".join(text.split())[:500]


def _line(s: dict[str, Any]) -> str:
    grid = " ".join(f"{k}={v}" for k, v in s["grid"].items())
    if s["status"] == "failed":
        return f"FAILED seed {s['seed']} {grid}: {s['error']}"
    return f"done seed {s['seed']} {grid}: final block success {100 * s['final_success']:.1f}% ({s['run_dir']})"


def _row(i: int, s: dict[str, Any]) -> dict[str, Any]:
    at = s.get("success_at", {})
    model = s.get("model")
    return {
        "run": i,
        "seed": s.get("seed"),
        "grid": " ".join(f"{k}={v}" for k, v in s["grid"].items()),
        "status": s["status"],
        "success_500": at.get("500"),
        "success_1000": at.get("1000"),
        "success_2000": at.get("2000"),
        "final_success": s.get("final_success"),
        "trials_to_90": s.get("trials_to_90"),
        "trials": s.get("trials"),
        "env_steps": s.get("env_steps"),
        "wall_s": s.get("wall_s"),
        "model": f"{model['value']:.0f} {model['kind']}" if model else None,
        "run_dir": s.get("run_dir"),
        "error": s.get("error"),
    }


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.4g}"
    return str(v)


def write_summary(results: list[dict[str, Any]], out_dir: Path, title: str) -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = [_row(i, s) for i, s in enumerate(results)]
    csv_path = out_dir / "summary.csv"
    with csv_path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r[k]) for k in COLUMNS})
    md = [f"# Sweep: {title}", "", f"{len(rows)} runs, {sum(r['status'] == 'failed' for r in rows)} failed.", ""]
    # per grid point: mean final success over seeds
    points: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        points.setdefault(r["grid"], []).append(r)
    md += ["| grid point | seeds ok | final success (mean ± std) | success @1000 | trials to 90% |", "|---|---|---|---|---|"]
    for grid, rs in points.items():
        ok = [r for r in rs if r["status"] != "failed"]
        fin = [r["final_success"] for r in ok if r["final_success"] is not None]
        at1k = [r["success_1000"] for r in ok if r["success_1000"] is not None]
        t90 = [r["trials_to_90"] for r in ok if r["trials_to_90"] is not None]
        ms = lambda v: f"{100 * statistics.fmean(v):.1f} ± {100 * (statistics.stdev(v) if len(v) > 1 else 0):.1f}" if v else "-"  # noqa: E731
        md.append(f"| {grid or '(none)'} | {len(ok)}/{len(rs)} | {ms(fin)} | {ms(at1k)} | "
                  f"{f'{statistics.fmean(t90):.0f} ({len(t90)}/{len(ok)})' if t90 else '-'} |")
    md += ["", "| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        md.append("| " + " | ".join(_fmt(r[k]).replace("|", "/") for k in COLUMNS) + " |")
    md_path = out_dir / "summary.md"
    md_path.write_text("\n".join(md) + "\n")
    return csv_path, md_path


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", required=True, type=Path, help="YAML config")
    p.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1 per grid point (default 10)")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2", help="values to sweep (repeatable: cartesian product)")
    p.add_argument("--trials", type=int, help="override run.trials")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="override for every run")
    p.add_argument("--address", help="Ray cluster address (auto, HOST:PORT); default: start a local Ray")
    p.add_argument("--num-cpus", type=int, help="CPUs of the local Ray instance (default: all cores)")
    p.add_argument("--logdir", default="runs/sweep", help="root of the run directories")
    p.add_argument("--name", help="sweep name (default: the config's run.name)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        import ray  # noqa: F401
    except ImportError:
        print(f"error: {INSTALL_HINT}", file=sys.stderr)
        return 3
    from torchrl_falcon.config import ConfigError
    from torchrl_falcon.trainer import load_train_config

    try:
        grid = parse_grid(args.grid)
        common = [*(["logger.image_every_trials=0"]), *([f"run.trials={args.trials}"] if args.trials else []), *args.overrides]
        runs = plan(grid, args.seeds, common)
        cfgs = [load_train_config(args.config, r["overrides"]) for r in runs]  # validate all first
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    name = args.name or cfgs[0].run.name
    out_dir = Path(args.logdir) / name / ("sweep-" + _dt.datetime.now().strftime("%Y%m%d-%H%M%S"))
    print(f"{len(runs)} runs ({args.seeds} seeds x {len(runs) // max(args.seeds, 1)} grid points) on Ray; summary in {out_dir}", file=sys.stderr)
    results = run_sweep(str(args.config), runs, str(Path(args.logdir) / name), address=args.address,
                        num_cpus=args.num_cpus, cpus_per_run=float(cfgs[0].run.threads),
                        say=lambda s: print(s, file=sys.stderr, flush=True))
    csv_path, md_path = write_summary(results, out_dir, f"{args.config} ({' '.join(args.grid) or 'seeds only'})")
    print(f"wrote {csv_path} and {md_path}", file=sys.stderr)
    return 0 if all(r["status"] != "failed" for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
