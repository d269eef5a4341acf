#!/usr/bin/env python
"""A plain (Ray-free) DQN sweep with batched seeds: one process, one run per setting.

    python scripts/dqn_sweep.py --config configs/navigation_1agents_dqn.yaml --seeds 3 --trials 800 \\
        --point base: --point lr3e-4:dqn.lr=0.0003 --point g95:dqn.gamma=0.95,dqn.eps_anneal=300 \\
        --out runs/dqn_sweep [--eval-every 100]
    python scripts/dqn_sweep.py --table runs/dqn_sweep/results.jsonl     # the markdown table

Each ``--point NAME:KEY=V,KEY=V`` is one run of the config with ``run.seeds = --seeds``
(batched seeds through ``make_trainer``, the path of ``scripts/train.py``), values parsed as
YAML. Every ``--eval-every`` trials the trainer evaluates every seed's greedy policy on the
held-out fields (``eval.episodes``, ``eval.seed``: the same fields for every seed, setting
and algorithm; the run dir's ``eval.csv``). One JSON line per setting goes to ``<out>/results.jsonl``: per seed the training
success of every block, the evaluation curve, trials to 90% evaluation success, and the wall time.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchrl_falcon.config import split_top_level  # noqa: E402
from torchrl_falcon.trainer import load_train_config, make_trainer  # noqa: E402


def _point(text: str) -> tuple[str, list[str]]:
    name, sep, sets = text.partition(":")
    if not sep or not name:
        raise SystemExit(f"--point {text!r} is invalid: expected NAME:KEY=V[,KEY=V...] (NAME: for the config as is)")
    overrides = [s for s in split_top_level(sets) if s]  # dqn.hidden=[128,128] stays one override
    for o in overrides:
        if "=" not in o:
            raise SystemExit(f"--point {text!r}: {o!r} is not KEY=VALUE")
    return name, overrides


def run_point(args: argparse.Namespace, name: str, overrides: list[str]) -> dict:
    sets = [
        *args.set, *overrides, f"run.seeds={args.seeds}", f"run.trials={args.trials}", f"eval.every={args.eval_every}",
        "logger.tensorboard=false", "logger.image_every_trials=0", "checkpoint.enabled=false", f"run.name={name}",
    ]
    cfg = load_train_config(args.config, sets)
    run_dir = Path(args.out) / name
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    with (run_dir.parent / f"{name}.log").open("w") as log:
        trainer = make_trainer(cfg, run_dir, quiet=True, handle_sigint=False, stream=log)
        t0 = time.perf_counter()
        trainer.train()
        wall = time.perf_counter() - t0
    per_seed = []
    for k in range(args.seeds):
        rows = sorted((r for r in trainer.rows if int(r["seed"]) == k), key=lambda r: r["trials"])
        # the trainer's own greedy evaluations (eval.csv; the point = the slowest seed's trials)
        ev = [(int(r["trials"]), float(r["success_rate"]), float(r["normalized_step"])) for r in trainer.eval_rows if int(r["seed"]) == k]
        to90 = next((t for t, s, _ in ev if s >= 0.9), None)
        per_seed.append({
            "seed": k,
            "train_success": [r["success"] for r in rows],
            "eval": ev,
            "eval_final": ev[-1][1] if ev else math.nan,
            "eval_norm_step_final": ev[-1][2] if ev else math.nan,
            "eval_to90": to90,
            "eval_auc": statistics.fmean(s for _, s, _ in ev) if ev else math.nan,
        })
    out = {"name": name, "overrides": overrides, "seeds": args.seeds, "trials": args.trials, "wall_s": wall,
           "config": str(args.config), "per_seed": per_seed}
    with (Path(args.out) / "results.jsonl").open("a") as f:
        f.write(json.dumps(out) + "\n")
    return out


def table(path: Path) -> str:
    lines = [
        "| setting | overrides | seeds x trials | eval success at 200/400/600/800 (mean) | final eval (per seed) | trials to 90% eval (per seed) | eval AUC | train success last block | wall s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for line in path.read_text().splitlines():
        r = json.loads(line)
        ps = r["per_seed"]
        at = []
        for t in (200, 400, 600, 800):
            vals = [s for p in ps for (tt, s, _) in p["eval"] if tt == t]
            at.append(f"{100 * statistics.fmean(vals):.0f}" if len(vals) == len(ps) else "-")
        final = " ".join(f"{100 * p['eval_final']:.0f}" for p in ps)
        to90 = " ".join(str(p["eval_to90"]) if p["eval_to90"] is not None else ">" + str(r["trials"]) for p in ps)
        auc = statistics.fmean(p["eval_auc"] for p in ps)
        last = statistics.fmean(p["train_success"][-1] for p in ps)
        lines.append(
            f"| {r['name']} | {' '.join(r['overrides']) or '(config)'} | {r['seeds']} x {r['trials']} | {' / '.join(at)} | {final} | {to90} | "
            f"{100 * auc:.1f} | {100 * last:.0f} | {r['wall_s']:.0f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--trials", type=int, default=800)
    p.add_argument("--eval-every", type=int, default=100)
    p.add_argument("--point", action="append", default=[], help="NAME:KEY=V,KEY=V (repeatable)")
    p.add_argument("--set", action="append", default=[], help="KEY=V for every point")
    p.add_argument("--out", default="runs/dqn_sweep")
    p.add_argument("--table", type=Path, help="print the markdown table of a results.jsonl and exit")
    args = p.parse_args(argv)
    if args.table is not None:
        print(table(args.table))
        return
    if args.config is None or not args.point:
        p.error("--config and at least one --point are required")
    for text in args.point:
        name, overrides = _point(text)
        r = run_point(args, name, overrides)
        ps = r["per_seed"]
        print(f"{name}: final eval {[round(x['eval_final'], 3) for x in ps]} to90 {[x['eval_to90'] for x in ps]} "
              f"auc {statistics.fmean(x['eval_auc'] for x in ps):.3f} wall {r['wall_s']:.0f}s", flush=True)


if __name__ == "__main__":
    main()
