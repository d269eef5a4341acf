#!/usr/bin/env python
"""Seed and parameter sweeps with Ray Tune (local Ray by default, a cluster with --address).

    python scripts/sweep.py --config configs/navigation_1agents_dqn.yaml --seeds 10
                            [--grid dqn.lr=0.001,0.0003 --grid dqn.gamma=0.3,0.5 ...]
                            [--space sweep.yaml] [--samples N]
                            [--trials T] [--set key=value ...] [--address ADDR] [--num-cpus N]
                            [--logdir runs/sweep] [--name NAME] [--resume SWEEP_DIR]

Search space: seeds ``0..N-1`` (a grid), ``--grid KEY=V1,V2`` (a grid; values are YAML) and a
``sweep:`` mapping, in the config file itself or in ``--space FILE``, with one entry per dotted
key::

    sweep:
      dqn.gamma: {grid: [0.3, 0.5]}              # every value (cartesian product with the rest)
      dqn.hidden: {choice: [[64, 64], [128]]}    # sampled, like the next ones
      dqn.lr: {loguniform: [1.0e-4, 1.0e-2]}
      epsilon.decay: {uniform: [0.001, 0.005]}
      env.n_mines: {randint: [5, 11]}            # upper bound excluded

``--samples N`` draws the sampled keys N times per grid point (Ray Tune ``num_samples``). Each
trial is one normal training run (its own run directory with ``metrics.csv``, events,
checkpoints and ``summary.json``) asking for ``run.threads`` CPUs. Block results are reported
to Tune as they happen, with the run's checkpoint, so ``--resume SWEEP_DIR`` continues an
interrupted sweep: finished trials are kept, unfinished and failed ones continue from their
last checkpoint (``Tuner.restore(resume_errored=True)``).

Runs on a cluster do not need this repository on the nodes: the config's *contents* (not its
path) go to the trials and the repository is shipped to every worker
(``runtime_env={"working_dir": <repo>, "excludes": [...]}``). Output:
``<logdir>/<name>/sweep-<timestamp>/`` holds Tune's experiment (one directory per trial with
its run in ``run/``, whichever actor or node ran it; on a cluster the logdir must be on a file
system every node sees, as Ray Tune asks of a local storage path) and ``summary.csv`` /
``summary.md`` (one row per trial; a failed trial is listed with its error and the others are
kept). Without ``--address`` a local Ray instance is started on
this machine's cores (``--num-cpus`` caps it); ``--address auto`` or ``HOST:PORT`` joins a
running cluster.

Ray Tune is an optional extra: ``pip install -e ".[sweep]"``. Exit status: 0 every trial
completed, 1 some failed, 2 invalid config/space, 3 Ray is not installed.
"""

from __future__ import annotations

import argparse
import csv
import datetime as _dt
import itertools
import json
import math
import os
import shutil
import statistics
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

SCRIPTS = Path(__file__).resolve().parent
ROOT = SCRIPTS.parent
sys.path.insert(0, str(ROOT))

INSTALL_HINT = 'Ray Tune is not installed: the sweep needs it (an optional extra). Install it with\n    pip install -e ".[sweep]"\n(or: pip install "ray[tune]>=2.9").'

COLUMNS = ("run", "seed", "grid", "status", "success_500", "success_1000", "success_2000", "final_success",
           "trials_to_90", "trials", "env_steps", "wall_s", "model", "run_dir", "error")

#: What is not shipped to the workers (the runtime_env working_dir upload; limit 512 MiB).
WORKING_DIR_EXCLUDES = [
    ".git", ".venv", "runs", "**/__pycache__", "*.egg-info", ".pytest_cache", ".ruff_cache", ".hypothesis",
    "*.pt", "*.pt.prev", "*.png", "docs/reproduction",
]
SPACE_KINDS = ("grid", "choice", "uniform", "loguniform", "randint")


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
    from torchrl_falcon.config import split_top_level

    return [v.strip() for v in split_top_level(text) if v.strip()]


def plan(grid: dict[str, list[str]], seeds: int, common: Sequence[str]) -> list[dict[str, Any]]:
    """One entry per run of a grid (no sampled keys): its overrides, seed and grid point."""
    keys = list(grid)
    runs = []
    for point in itertools.product(*(grid[k] for k in keys)) if keys else [()]:
        assignment = dict(zip(keys, point, strict=True))
        for seed in range(seeds):
            overrides = [*common, *(f"{k}={v}" for k, v in assignment.items()), f"run.seed={seed}"]
            runs.append({"seed": seed, "grid": assignment, "overrides": overrides})
    return runs


def parse_space(data: Any, source: str = "sweep") -> dict[str, tuple[str, list[Any]]]:
    """A ``sweep:`` mapping -> ``{dotted key: (kind, values)}``; raises ``ValueError`` naming the problem."""
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ValueError(f"{source}: expected a mapping of dotted keys to {{grid|choice|uniform|loguniform|randint: ...}}")
    out: dict[str, tuple[str, list[Any]]] = {}
    for key, spec in data.items():
        where = f"{source}.{key}"
        if not isinstance(spec, Mapping) or len(spec) != 1 or next(iter(spec)) not in SPACE_KINDS:
            raise ValueError(f"{where}: expected one of {', '.join(f'{{{k}: [...]}}' for k in SPACE_KINDS)}, got {spec!r}")
        kind, values = next(iter(spec.items()))
        if not isinstance(values, list) or not values:
            raise ValueError(f"{where}.{kind}: expected a non-empty list, got {values!r}")
        if kind in ("uniform", "loguniform", "randint"):
            numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values)
            if len(values) != 2 or not numeric or not values[0] < values[1]:
                raise ValueError(f"{where}.{kind}: expected [low, high] with finite low < high, got {values!r}")
            if kind == "loguniform" and values[0] <= 0:
                raise ValueError(f"{where}.loguniform: low must be > 0, got {values[0]!r}")
            if kind == "randint" and not all(isinstance(v, int) for v in values):
                raise ValueError(f"{where}.randint: expected two ints [low, high) , got {values!r}")
        out[str(key)] = (kind, list(values))
    return out


def _yaml_text(value: Any) -> str:
    """A value as override text (JSON is YAML: lists, numbers, strings, booleans, null)."""
    return json.dumps(value)


def _values_to_check(kind: str, values: list[Any]) -> list[Any]:
    if kind in ("grid", "choice"):
        return values
    if kind == "randint":
        return [values[0], values[1] - 1]
    return values


def split_config(path: Path) -> tuple[dict[str, Any], dict[str, tuple[str, list[Any]]]]:
    """Read a config file: ``(config data without 'sweep', parsed 'sweep' space)``."""
    from torchrl_falcon.config import ConfigError, load_yaml

    try:
        data = load_yaml(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except Exception as exc:
        raise ConfigError(f"config file {path} cannot be read: {exc}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must contain a mapping at the top level")
    space = parse_space(data.pop("sweep", None), "sweep")
    return data, space


def validate(base: dict[str, Any], common: Sequence[str], space: dict[str, tuple[str, list[Any]]], seeds: int) -> Any:
    """Check the base config, and every grid/choice value and range end of each key, before Ray starts.

    Returns the base :class:`TrainConfig` (with the common overrides). Combinations of values
    are checked by each trial (a bad one fails that trial, reported in the summary).
    """
    from torchrl_falcon.config import ConfigError, apply_overrides, from_dict
    from torchrl_falcon.run_guard import check_train_config
    from torchrl_falcon.train_config import TrainConfig

    def build(extra: Sequence[str]) -> Any:
        data, errors = apply_overrides(TrainConfig, base, [*common, *extra])
        if errors:
            raise ConfigError(errors)
        return check_train_config(from_dict(TrainConfig, data))

    cfg = build([])
    problems: list[str] = []
    for key, (kind, values) in space.items():
        for v in _values_to_check(kind, values):
            try:
                build([f"{key}={_yaml_text(v)}", *([f"run.seed={seeds - 1}"] if seeds else [])])
            except ConfigError as exc:
                problems.extend(f"sweep {key} ({kind}) value {v!r}: {e}" for e in exc.errors)
    if problems:
        raise ConfigError(problems)
    return cfg


def tune_space(space: dict[str, tuple[str, list[Any]]], seeds: int) -> dict[str, Any]:
    """The Ray Tune ``param_space`` of the overrides (``run.seed`` a grid of ``seeds``)."""
    from ray import tune

    make = {"grid": tune.grid_search, "choice": tune.choice,
            "uniform": lambda v: tune.uniform(*v), "loguniform": lambda v: tune.loguniform(*v),
            "randint": lambda v: tune.randint(*v)}
    out = {key: make[kind](values) for key, (kind, values) in space.items()}
    if seeds:
        out["run.seed"] = tune.grid_search(list(range(seeds)))
    return {"overrides": out}


def _trial(params: dict[str, Any], base: dict[str, Any], common: list[str], experiment: str | None = None) -> None:
    """One Tune trial: a training run of ``base`` + ``common`` + this trial's overrides.

    Defined at module level and shipped by value (see ``run_sweep``); it needs only
    ``torchrl_falcon`` on the worker (the shipped working_dir) and the config *contents*.
    ``experiment``: the Tune experiment directory inside the sweep dir; the run goes to
    ``<experiment>/<trial dir>/run`` (see :func:`_trial_run_dir`).
    """
    import tempfile as _tempfile

    from ray import tune

    from torchrl_falcon.config import apply_overrides, from_dict, save_config
    from torchrl_falcon.run_guard import check_train_config
    from torchrl_falcon.train_config import TrainConfig
    from torchrl_falcon.trainer import CHECKPOINT_NAME, make_trainer

    assignment = params["overrides"]
    overrides = [*common, *(f"{k}={_yaml_text(v)}" for k, v in assignment.items())]
    data, errors = apply_overrides(TrainConfig, base, overrides)
    if errors:
        raise ValueError("; ".join(errors))
    cfg = check_train_config(from_dict(TrainConfig, data))  # combinations of the sampled values
    import torch

    torch.set_num_threads(cfg.run.threads)
    run_dir = _trial_run_dir(tune.get_context().get_trial_dir(), experiment)
    resume = False
    ckpt = tune.get_checkpoint()
    if ckpt is not None:  # a restored trial: continue from its last reported checkpoint
        with ckpt.as_directory() as d:
            src = Path(d) / "checkpoint.pt"
            if src.is_file():
                (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
                shutil.copy2(src, run_dir / CHECKPOINT_NAME)
                resume = True
    if not resume:
        run_dir.mkdir(parents=True, exist_ok=True)
    state = {"rows": 0, "ckpt_mtime": None}
    ckpt_path = run_dir / CHECKPOINT_NAME

    def report(tr: Any) -> None:
        if len(tr.rows) == state["rows"]:
            return
        state["rows"] = len(tr.rows)
        row = tr.rows[-1]
        metrics = {"trials": int(row["trials"]), "success": float(row["success"]), "env_steps": int(row["env_steps"]),
                   "done": False}
        mtime = ckpt_path.stat().st_mtime_ns if ckpt_path.exists() else None
        if mtime is not None and mtime != state["ckpt_mtime"]:  # a new checkpoint: hand it to Tune
            state["ckpt_mtime"] = mtime
            with _tempfile.TemporaryDirectory() as tmp:
                shutil.copy2(ckpt_path, Path(tmp) / "checkpoint.pt")
                tune.report(metrics, checkpoint=tune.Checkpoint.from_directory(tmp))
        else:
            tune.report(metrics)

    trainer = make_trainer(cfg, run_dir, resume=resume, quiet=True, handle_sigint=False, callbacks=[report],
                           stream=open(os.devnull, "w"))  # noqa: SIM115
    if not resume:
        save_config(cfg, run_dir / "config.yaml")
    result = trainer.train()
    summary = _summarize(result.rows, cfg, result.status, run_dir, trainer.model_size())
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    tune.report({**{k: v for k, v in summary.items() if k not in ("success_at", "model")},
                 **{f"success_{k}": v for k, v in summary["success_at"].items()},
                 "model_value": summary["model"]["value"], "model_kind": summary["model"]["kind"], "done": True})


def _trial_run_dir(trial_dir: str, experiment: str | None) -> Path:
    """``<experiment>/<trial dir name>/run``: the trial's run inside the sweep dir.

    ``get_trial_dir()`` is the trial's directory *on the worker*: on a reused actor, or on a node
    other than the driver's, that is a staging copy under Ray's session temp dir
    (``/tmp/ray/session_*/artifacts/...``), which Tune does not sync back (artifacts are off) and
    which goes away with the session. Only its name (the trial dir name, the same in Tune's
    experiment directory) is used. The sweep dir must be visible to every node (one machine, or
    a shared file system: what Ray Tune asks of a local ``storage_path`` on a cluster).
    """
    if experiment is None:  # called outside run_sweep: Tune's own trial dir
        return Path(trial_dir) / "run"
    exp = Path(experiment)
    if not exp.is_dir():
        import socket

        raise RuntimeError(
            f"the sweep's experiment directory {exp} does not exist on node {socket.gethostname()}: a sweep on a "
            "cluster needs its --logdir on a file system shared by every node (e.g. NFS)"
        )
    return exp / Path(trial_dir).name / "run"


def _summarize(rows: list[dict[str, float]], cfg: Any, status: str, run_dir: Path, model: dict[str, Any]) -> dict[str, Any]:
    """The per-run numbers of scripts/compare.py's summary (success at 500/1000/2000, trials to 90%)."""
    by_trials = {int(r["trials"]): r for r in rows}
    last = rows[-1] if rows else {}
    return {
        "status": status,
        "seed": cfg.run.seed,
        "success_at": {str(t): (by_trials[t]["success"] if t in by_trials else None) for t in (500, 1000, 2000)},
        "final_success": last.get("success"),
        "trials_to_90": next((int(r["trials"]) for r in rows if r["success"] >= 0.9), None),
        "trials": int(last.get("trials", 0)),
        "env_steps": int(last.get("env_steps", 0)),
        "wall_s": float(last.get("wall_s", 0.0)),
        "model": {"kind": model["kind"], "value": float(model["value"])},
        "run_dir": str(run_dir),
    }


def run_sweep(
    base: dict[str, Any],
    space: dict[str, tuple[str, list[Any]]],
    common: Sequence[str],
    storage: Path,
    name: str,
    *,
    seeds: int = 1,
    samples: int = 1,
    address: str | None = None,
    num_cpus: int | None = None,
    cpus_per_run: float = 1.0,
    resume: bool = False,
    say=print,
) -> list[dict[str, Any]]:
    """Run the sweep with Ray Tune (or continue it: ``resume``); failures are recorded, never raised.

    Returns one summary per trial (``status`` 'completed' / 'interrupted' / 'failed').
    """
    import ray
    import ray.cloudpickle
    from ray import tune

    started, by_value, module = False, False, None
    if not ray.is_initialized():
        runtime_env = {"working_dir": str(ROOT), "excludes": WORKING_DIR_EXCLUDES}
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "runtime_env": runtime_env}
        if address is not None:
            ray.init(address=address, **kwargs)
        else:
            ray.init(num_cpus=num_cpus, **kwargs)
        started = True
    try:
        # This file may be imported under any name (tests load it from its path): ship the
        # trial function by value so workers need not import this module. (As __main__, or
        # when not in sys.modules, cloudpickle does that by itself.)
        module = sys.modules.get(__name__)
        by_value = module is not None and __name__ != "__main__"
        if by_value:
            ray.cloudpickle.register_pickle_by_value(module)
        path = storage / name
        # every trial's run inside the sweep dir, whichever actor or node runs it (_trial_run_dir)
        trainable = tune.with_resources(
            tune.with_parameters(_trial, base=base, common=list(common), experiment=str(path.resolve())),
            {"cpu": cpus_per_run})
        if resume:
            tuner = tune.Tuner.restore(str(path), trainable=trainable, resume_unfinished=True, resume_errored=True)
        else:
            tuner = tune.Tuner(
                trainable,
                param_space=tune_space(space, seeds),
                tune_config=tune.TuneConfig(num_samples=samples, reuse_actors=True),  # one process per CPU, not per trial
                run_config=tune.RunConfig(
                    name=name,
                    storage_path=str(storage.resolve()),
                    failure_config=tune.FailureConfig(max_failures=0),
                    checkpoint_config=tune.CheckpointConfig(num_to_keep=1),
                    verbose=0,
                ),
            )
        grid = tuner.fit()
        results = []
        for res in grid:
            assignment = dict(res.config.get("overrides", {}))
            seed = assignment.pop("run.seed", None)
            point = {k: _yaml_text(v) for k, v in assignment.items()}
            m = res.metrics or {}
            if res.error is not None or not m.get("done"):
                summary = {"status": "failed", "seed": seed, "grid": point,
                           "error": _short_error(res.error) if res.error is not None else "no final result"}
            else:
                summary = {**m, "grid": point, "seed": seed,
                           "success_at": {k: m.get(f"success_{k}") for k in ("500", "1000", "2000")},
                           "model": {"kind": m.get("model_kind"), "value": m.get("model_value")}}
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
    p.add_argument("--config", type=Path, help="YAML config (may hold a 'sweep:' space)")
    p.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1 per grid point (default 10)")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2", help="values to sweep (repeatable: cartesian product)")
    p.add_argument("--space", type=Path, help="YAML file with a 'sweep:' mapping (grid/choice/uniform/loguniform/randint per key)")
    p.add_argument("--samples", type=int, default=1, help="draws of the sampled keys per grid point (Tune num_samples)")
    p.add_argument("--trials", type=int, help="override run.trials")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="override for every run")
    p.add_argument("--address", help="Ray cluster address (auto, HOST:PORT); default: start a local Ray")
    p.add_argument("--num-cpus", type=int, help="CPUs of the local Ray instance (default: all cores)")
    p.add_argument("--logdir", default="runs/sweep", help="root of the sweep directories")
    p.add_argument("--name", help="sweep name (default: the config's run.name)")
    p.add_argument("--resume", type=Path, metavar="SWEEP_DIR", help="continue the sweep in SWEEP_DIR (its summary is rewritten)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from torchrl_falcon.config import ConfigError, load_yaml

    try:
        if args.resume is not None:
            state = json.loads((args.resume / "sweep.json").read_text())
            base, common, space = state["base"], state["common"], {k: tuple(v) for k, v in state["space"].items()}
            seeds, samples = state["seeds"], state["samples"]
        else:
            if args.config is None:
                raise ConfigError("pass --config FILE (or --resume SWEEP_DIR)")
            if args.seeds < 0 or args.samples < 1:
                raise ConfigError("--seeds must be >= 0 and --samples >= 1")
            base, space = split_config(args.config)
            if args.space is not None:
                extra = load_yaml(args.space.read_text(encoding="utf-8")) or {}
                space.update(parse_space(extra.get("sweep") if isinstance(extra, dict) else extra, f"{args.space}: sweep"))
            for key, values in parse_grid(args.grid).items():
                space[key] = ("grid", [load_yaml(v) for v in values])
            common = ["logger.image_every_trials=0", *([f"run.trials={args.trials}"] if args.trials else []), *args.overrides]
            seeds, samples = args.seeds, args.samples
        cfg = validate(base, common, space, seeds)
    except (ConfigError, ValueError, OSError, KeyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:  # after validating: a config error is worth knowing without Ray too
        import ray
        import ray.tune  # noqa: F401
    except ImportError:
        print(f"error: {INSTALL_HINT}", file=sys.stderr)
        return 3
    if args.resume is not None:
        out_dir = args.resume
    else:
        name = args.name or cfg.run.name
        out_dir = Path(args.logdir) / name / ("sweep-" + _dt.datetime.now().strftime("%Y%m%d-%H%M%S"))
        out_dir.mkdir(parents=True, exist_ok=False)
        (out_dir / "sweep.json").write_text(json.dumps({"base": base, "common": common, "seeds": seeds, "samples": samples,
                                                        "space": {k: list(v) for k, v in space.items()}}, indent=1))
    n_grid = math.prod(len(v) for kind, v in space.values() if kind == "grid") * max(seeds, 1)
    print(f"{n_grid * samples} trials on Ray Tune; sweep dir {out_dir}", file=sys.stderr)
    results = run_sweep(base, space, common, out_dir.resolve(), "tune", seeds=seeds, samples=samples,
                        address=args.address, num_cpus=args.num_cpus, cpus_per_run=float(cfg.run.threads),
                        resume=args.resume is not None, say=lambda s: print(s, file=sys.stderr, flush=True))
    title = f"{args.config or args.resume} ({' '.join(f'{k}:{kind}' for k, (kind, _) in space.items()) or 'seeds only'})"
    csv_path, md_path = write_summary(results, out_dir, title)
    print(f"wrote {csv_path} and {md_path}", file=sys.stderr)
    return 0 if all(r["status"] != "failed" for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
