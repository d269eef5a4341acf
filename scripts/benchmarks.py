#!/usr/bin/env python
"""FALCON vs DQN on five gymnasium envs at the same env-step budget; writes docs/benchmarks.md.

    python scripts/benchmarks.py                          # every env, both algos, 5 seeds (long!)
    python scripts/benchmarks.py --seeds 1 --steps small  # smoke: 1 seed, 1,000 steps per run
    python scripts/benchmarks.py --envs cliffwalking,taxi --seeds 5 --jobs 2 --out /tmp/b.md

Each run is ``scripts/train.py --config configs/gym/<env>_<algo>.yaml --set run.seed=<s>``
in its own process (``--jobs`` at once, default 1: the dev machine has 2 cores), i.e. the
trainer class with its greedy evaluation protocol (``eval.*``: every N env steps on fixed
held-out episodes). The FALCON and DQN configs of an env must have the same
``run.env_steps`` and ``eval`` section (checked). Per env and algo the table reports, over
the seeds:

- env steps to the threshold: the first evaluation whose greedy mean return reaches it;
  median and range over the seeds that reached it, and how many did;
- final greedy return: the last evaluation's mean return, IQM (mean of the middle half of
  the seeds) and range;
- model size: FALCON's committed nodes (mean over seeds), DQN's parameters;
- wall seconds per 1,000 training env steps (evaluation excluded), median over seeds.

Raw per-run numbers go to ``--json`` (default next to ``--out``).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import csv
import datetime as _dt
import json
import math
import os
import platform
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchrl_falcon.provenance import run_commit, source_commit  # noqa: E402  (after the path insert)

#: env name -> (title, threshold on the greedy mean return)
ENVS: dict[str, tuple[str, float]] = {
    "frozenlake": ("FrozenLake-v1 (deterministic)", 1.0),
    "frozenlake_slippery": ("FrozenLake-v1 (slippery)", 0.70),
    "cliffwalking": ("CliffWalking-v1", -13.0),
    "taxi": ("Taxi-v4", 7.0),
    "cartpole": ("CartPole-v1", 195.0),
}
ALGOS = ("falcon", "dqn")
SMALL_STEPS = 1000


@dataclass
class RunResult:
    env: str
    algo: str
    seed: int
    run_dir: str
    evals: list[tuple[int, float]]  # (env_steps, greedy mean return)
    env_steps: int
    wall_s: float
    size_kind: str
    size: float
    load: float | None = None  # the machine's 5-minute load average, mean of the run's start and end (None: not recorded)
    commit: str | None = None  # the checkout's commit when the run started (None: not recorded)

    def steps_to(self, threshold: float) -> int | None:
        return steps_to_threshold(self.evals, threshold)


# --------------------------------------------------------------------------- statistics
def steps_to_threshold(evals: list[tuple[int, float]], threshold: float) -> int | None:
    """Env steps of the first evaluation whose return reaches ``threshold`` (None: never).

    A small tolerance (1e-9) absorbs float noise in means such as -13.000000000000002.
    """
    for steps, ret in evals:
        if ret >= threshold - 1e-9:
            return steps
    return None


def iqm(values: list[float]) -> float:
    """Interquartile mean: the mean of the middle half (25% trimmed each side; all values for n < 4)."""
    v = sorted(values)
    n = len(v)
    if n == 0:
        return math.nan
    k = n // 4
    mid = v[k : n - k]
    return sum(mid) / len(mid)


def median(values: list[float]) -> float:
    v = sorted(values)
    n = len(v)
    if n == 0:
        return math.nan
    return v[n // 2] if n % 2 else (v[n // 2 - 1] + v[n // 2]) / 2


# --------------------------------------------------------------------------- runs
def config_path(env: str, algo: str) -> Path:
    return ROOT / "configs" / "gym" / f"{env}_{algo}.yaml"


def check_same_budget(env: str) -> tuple[int, dict]:
    """The env-step budget and eval section shared by the env's configs (raises if they differ)."""
    from torchrl_falcon.config import to_dict
    from torchrl_falcon.trainer import load_train_config

    cfgs = {a: load_train_config(config_path(env, a)) for a in ALGOS}
    budgets = {a: c.run.env_steps for a, c in cfgs.items()}
    evals = {a: to_dict(c.eval) for a, c in cfgs.items()}
    envs = {a: {k: v for k, v in to_dict(c.env).items() if k != "seed"} for a, c in cfgs.items()}
    if len(set(budgets.values())) != 1 or budgets["falcon"] is None:
        raise SystemExit(f"{env}: the configs must share run.env_steps, got {budgets}")
    if evals["falcon"] != evals["dqn"] or envs["falcon"] != envs["dqn"]:
        raise SystemExit(f"{env}: the FALCON and DQN configs must have the same env and eval sections")
    return int(budgets["falcon"]), evals["falcon"]


def run_one(env: str, algo: str, seed: int, steps: int | None, logdir: Path) -> RunResult:
    """One ``scripts/train.py`` process; returns what its eval.csv and metrics.csv say."""
    sets = [f"run.seed={seed}", "logger.tensorboard=false", f"run.name={env}_{algo}_s{seed}"]
    if steps is not None:
        sets += [f"run.env_steps={steps}", f"eval.every={max(steps // 4, 1)}"]
    cmd = [sys.executable, str(ROOT / "scripts" / "train.py"), "--config", str(config_path(env, algo)),
           "--logdir", str(logdir), "--quiet"]
    for s in sets:
        cmd += ["--set", s]
    load0 = os.getloadavg()[1]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    m = re.search(r"run dir: (.+)", proc.stderr)
    if proc.returncode != 0 or m is None:
        raise RuntimeError(f"{env} {algo} seed {seed} failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    r = read_run(env, algo, seed, Path(m.group(1).strip()))
    r.load = (load0 + os.getloadavg()[1]) / 2
    r.commit = r.commit or _COMMIT or commit()
    return r


def read_run(env: str, algo: str, seed: int, run_dir: Path) -> RunResult:
    """A finished run's result from its directory (``eval.csv``, ``metrics.csv``, ``config.yaml``)."""
    with (run_dir / "eval.csv").open() as f:
        evals = [(int(r["env_steps"]), float(r["return"])) for r in csv.DictReader(f)]
    with (run_dir / "metrics.csv").open() as f:
        last = list(csv.DictReader(f))[-1]
    if algo == "falcon":
        kind, size = "nodes", float(last["nodes"])
    else:
        kind, size = "parameters", float(dqn_parameters(run_dir / "config.yaml"))
    r = RunResult(env, algo, seed, str(run_dir), evals, int(last["env_steps"]), float(last["wall_s"]), kind, size)
    r.commit = run_commit(run_dir)  # the commit that ran it (None: a run dir from before provenance.json)
    return r


def dqn_parameters(config: Path) -> int:
    from torchrl_falcon.dqn import make_flat_dqn_policy, num_parameters
    from torchrl_falcon.trainer import load_train_config, make_env

    cfg = load_train_config(config)
    qnet, _, _ = make_flat_dqn_policy(cfg, make_env(cfg))
    return num_parameters(qnet)


# --------------------------------------------------------------------------- report
def _num(x: float) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    return f"{x:,.0f}" if abs(x) >= 100 else f"{x:.2f}"


def table(results: list[RunResult], envs: list[str], budgets: dict[str, int]) -> str:
    lines = [
        "| env | budget (steps) | algo | steps to threshold: median (range), reached | final greedy return: IQM (range) | nodes / parameters | wall s per 1,000 steps | load |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for env in envs:
        title, thr = ENVS[env]
        for algo in ALGOS:
            rs = [r for r in results if r.env == env and r.algo == algo]
            if not rs:
                continue
            reached = [s for r in rs if (s := r.steps_to(thr)) is not None]
            if reached:
                hit = f"{_num(median(reached))} ({_num(min(reached))}–{_num(max(reached))}), {len(reached)}/{len(rs)}"
            else:
                hit = f"not reached, 0/{len(rs)}"
            finals = [r.evals[-1][1] for r in rs]
            final = f"{iqm(finals):.2f} ({min(finals):.2f} – {max(finals):.2f})"
            sizes = [r.size for r in rs]
            size = f"{sum(sizes) / len(sizes):,.0f} {rs[0].size_kind}"
            wall = median([1000 * r.wall_s / max(r.env_steps, 1) for r in rs])
            loads = [r.load for r in rs if r.load is not None]
            load = f"{median(loads):.1f}" if loads else "n/a"
            lines.append(f"| {title} (>= {thr:g}) | {budgets[env]:,} | {algo} | {hit} | {final} | {size} | {wall:.1f} | {load} |")
    return "\n".join(lines)


_COMMIT: str | None = None  # set once when main() starts runs: HEAD may move while they run


def commit() -> str:
    head, dirty = source_commit(ROOT)
    return "unknown" if head is None else head[:7] + (" (with uncommitted changes)" if dirty else "")


def seeds_text(results: list[RunResult]) -> str:
    """The seeds the rows hold: ``0..4`` if every (env, algo) row has the same consecutive seeds."""
    per = {(r.env, r.algo): set() for r in results}
    for r in results:
        per[(r.env, r.algo)].add(r.seed)
    sets = {tuple(sorted(v)) for v in per.values()}
    if len(sets) == 1:
        (only,) = sets
        if only == tuple(range(only[0], only[-1] + 1)):
            return f"seeds {only[0]}..{only[-1]}" if len(only) > 1 else f"seed {only[0]}"
        return "seeds " + ", ".join(map(str, only))
    return "seeds per row: the denominators of the 'reached' column"


def write_report(path: Path, results: list[RunResult], envs: list[str], budgets: dict[str, int], evals: dict[str, dict],
                 argv: list[str], full: bool = True, notes: Path | None = None,
                 missing: list[tuple[str, str]] = ()) -> None:
    cpus = os.cpu_count()
    commits = sorted({r.commit for r in results if r.commit})
    at = f"`{commits[0]}`" if len(commits) == 1 else ", ".join(f"`{c}`" for c in commits) if commits else f"`{commit()}` (the checkout at writing)"
    unknown = sum(1 for r in results if not r.commit)
    if commits and unknown:  # never credit a run to another run's commit
        at += f" ({unknown} of {len(results)} runs recorded no commit; the checkout at writing: `{commit()}`)"
    eval_lines = "\n".join(
        f"- {ENVS[e][0]}: every {evals[e]['every']:,} env steps, {evals[e]['episodes']} held-out episodes (seed {evals[e]['seed']})"
        for e in envs
    )
    smoke = "" if full else (
        "> **Smoke run** (fewer than 5 seeds or a reduced budget): it checks that the pipeline works; the "
        "numbers are not a benchmark result. The full run is `python scripts/benchmarks.py`.\n\n"
    )
    if missing:  # (env, algo) pairs of the listed envs without a finished run
        smoke += ("> **Incomplete:** no finished runs of " + ", ".join(f"{ENVS[e][0]} / {a}" for e, a in missing)
                  + " (those rows are missing).\n\n")
    text = f"""# Benchmarks: TD-FALCON vs DQN on gymnasium envs

{smoke}Generated by `python scripts/benchmarks.py {' '.join(argv)}` from runs at commit {at}; written on
{_dt.datetime.now(_dt.UTC).strftime('%Y-%m-%d %H:%M UTC')} ({platform.machine()}, {cpus} CPU cores, torch
threads 1 per run). Every run is `scripts/train.py --config configs/gym/<env>_<algo>.yaml
--set run.seed=<s>` ({seeds_text(results)}); the FALCON and DQN configs of an env share the env, the
env-step budget (`run.env_steps`) and the evaluation section (checked by the script).

Greedy evaluation (`eval.*`, docs/training.md "Evaluation"): no exploration, no learning, on
the same held-out episodes at every evaluation, for every seed and both algorithms:

{eval_lines}

Columns: env steps to the threshold = env steps of the first evaluation whose greedy mean
return reaches the threshold (median and range over the seeds that reached it; "reached" =
how many seeds did); final greedy return = the last evaluation (at the budget), IQM over
seeds (mean of the middle half) and range; FALCON's committed nodes or DQN's parameters
(mean over seeds); wall seconds per 1,000 training env steps (evaluation excluded; median
over seeds; the machine may be shared, so compare within a row of one run of this script);
load = the machine's 5-minute load average during the runs (median over seeds; with {cpus} cores,
a load above {cpus} means the runs shared the CPUs and their wall times are inflated).

{table(results, envs, budgets)}

Raw numbers (every evaluation of every run): `{path.with_suffix('.json').name}`.
"""
    if notes is not None:  # the author's reading of the table (--notes), appended verbatim
        text += "\n" + notes.read_text()
    path.write_text(text)
    path.with_suffix(".json").write_text(json.dumps([r.__dict__ for r in results], indent=1))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", default=",".join(ENVS), help=f"comma-separated subset of {','.join(ENVS)}")
    p.add_argument("--algos", default=",".join(ALGOS), help="falcon,dqn (default both)")
    p.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1 per env and algo (default 5)")
    p.add_argument("--steps", default="full", help="full (the configs' run.env_steps), small (1,000) or an integer; evaluation every quarter of a non-full budget")
    p.add_argument("--jobs", type=int, default=1, help="runs at once (default 1)")
    p.add_argument("--logdir", type=Path, default=ROOT / "runs" / "benchmarks", help="where the run directories go")
    p.add_argument("--merge", type=Path, nargs="+", metavar="JSON",
                   help="write the report from these runs' .json files (earlier invocations, e.g. one per group of envs) instead of running")
    p.add_argument("--first-seed", type=int, default=0, help="seeds --first-seed .. --first-seed + --seeds - 1 (default 0)")
    p.add_argument("--collect", type=Path, metavar="LOGDIR",
                   help="write the report from the finished runs under LOGDIR (<env>_<algo>_s<seed>/<time>/, as this script names "
                        "them; the latest finished one per seed) instead of running: invocations cut short or split over seeds")
    p.add_argument("--runs-commit", metavar="COMMIT",
                   help="with --collect: the commit of run dirs that hold no provenance.json (runs from before it was "
                        "written); without it such runs are reported at the checkout's commit, marked as such")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "benchmarks.md", help="the report (and its .json)")
    p.add_argument("--notes", type=Path, metavar="MD", help="a markdown file appended to the report (e.g. the reading of the table)")
    return p.parse_args(argv)


def collect(logdir: Path) -> list[RunResult]:
    """The finished runs under ``logdir``: per (env, algo, seed) the latest run directory whose
    last metrics row is at the config's budget (an interrupted run is skipped)."""
    found: dict[tuple[str, str, int], RunResult] = {}
    for run_dir in sorted(logdir.glob("*_s*/*/")):
        m = re.fullmatch(r"(.+)_(falcon|dqn)_s(\d+)", run_dir.parent.name)
        if m is None or m.group(1) not in ENVS or not (run_dir / "metrics.csv").is_file():
            continue
        env, algo, seed = m.group(1), m.group(2), int(m.group(3))
        try:
            r = read_run(env, algo, seed, run_dir)
        except (OSError, IndexError, KeyError, ValueError):
            continue  # started but not finished
        budget, _ = check_same_budget(env)
        if r.env_steps == budget and r.evals and r.evals[-1][0] == budget:
            found[(env, algo, seed)] = r  # sorted: a later directory replaces an earlier one
    return list(found.values())


def merge(args: argparse.Namespace) -> int:
    """``--merge``: one report from the per-run results of earlier invocations (their ``.json``)."""
    if args.collect:
        results = collect(args.collect)
        for r in results:
            r.commit = r.commit or args.runs_commit
    else:
        results = [RunResult(**{**d, "evals": [tuple(e) for e in d["evals"]]}) for p in args.merge for d in json.loads(p.read_text())]
    envs = [e for e in ENVS if any(r.env == e for r in results)]
    budgets, evals = {}, {}
    for env in envs:
        budgets[env], evals[env] = check_same_budget(env)
        ran = {r.env_steps for r in results if r.env == env}
        if ran != {budgets[env]}:
            raise SystemExit(f"{env}: the runs have env_steps {sorted(ran)}, the configs' budget is {budgets[env]}; merge runs of the current configs")
    algos = list(ALGOS)
    results.sort(key=lambda r: (envs.index(r.env), algos.index(r.algo), r.seed))
    present = [(e, a) for e in envs for a in algos if any(r.env == e and r.algo == a for r in results)]
    missing = [(e, a) for e in envs for a in algos if (e, a) not in present]
    seeds = min(len({r.seed for r in results if (r.env, r.algo) == pair}) for pair in present)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    how = ["--collect", str(args.collect)] if args.collect else ["--merge", *(str(p) for p in args.merge)]
    if args.collect and args.runs_commit:
        how += ["--runs-commit", args.runs_commit]
    if args.notes is not None:
        how += ["--notes", str(args.notes)]
    write_report(args.out, results, envs, budgets, evals, how, full=seeds >= 5, notes=args.notes, missing=missing)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    envs = [e for e in args.envs.split(",") if e]
    algos = [a for a in args.algos.split(",") if a]
    bad = [e for e in envs if e not in ENVS] + [a for a in algos if a not in ALGOS]
    if bad or args.seeds < 1 or args.jobs < 1:
        print(f"error: unknown env/algo {bad} (envs: {list(ENVS)}, algos: {list(ALGOS)}), or --seeds/--jobs < 1", file=sys.stderr)
        return 2
    if args.merge or args.collect:
        return merge(args)
    global _COMMIT
    _COMMIT = commit()
    steps = None if args.steps == "full" else SMALL_STEPS if args.steps == "small" else int(args.steps)
    budgets, evals = {}, {}
    for env in envs:
        budget, ev = check_same_budget(env)
        budgets[env] = budget if steps is None else steps
        evals[env] = ev if steps is None else {**ev, "every": max(steps // 4, 1)}
    jobs = [(e, a, s) for e in envs for a in algos for s in range(args.first_seed, args.first_seed + args.seeds)]
    # Longest budgets first: with --jobs > 1 the short runs fill the gaps at the end.
    jobs.sort(key=lambda j: -budgets[j[0]])
    results: list[RunResult] = []
    with cf.ThreadPoolExecutor(max_workers=args.jobs) as pool:
        futures = {pool.submit(run_one, e, a, s, steps, args.logdir): (e, a, s) for e, a, s in jobs}
        for fut in cf.as_completed(futures):
            r = fut.result()
            results.append(r)
            thr = ENVS[r.env][1]
            print(f"{r.env:20s} {r.algo:6s} seed {r.seed}: final return {r.evals[-1][1]:.3f}, "
                  f"steps to {thr:g}: {r.steps_to(thr)}, {r.wall_s:.1f} s", file=sys.stderr, flush=True)
            # The report so far after every run (marked as partial): a long run cut short keeps its results.
            args.out.parent.mkdir(parents=True, exist_ok=True)
            done = sorted(results, key=lambda r: (envs.index(r.env), algos.index(r.algo), r.seed))
            write_report(args.out, done, [e for e in envs if any(r.env == e for r in done)], budgets, evals, argv, full=False)
    results.sort(key=lambda r: (envs.index(r.env), algos.index(r.algo), r.seed))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_report(args.out, results, envs, budgets, evals, argv, full=steps is None and args.seeds >= 5, notes=args.notes)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
