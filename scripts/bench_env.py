"""Throughput of the minefield: batched ``MinefieldEnv`` vs the PettingZoo env in a Python loop.

Prints agent-steps per second for ``num_envs`` in {1, 64, 1024} x ``n_agents``
in {1, 8}, and the PettingZoo ``MinefieldParallelEnv`` (one field) stepped in a
Python loop, with the ratio of each batched row to the PettingZoo loop of the
same team size.

An agent-step is one agent slot of one field advanced by one env step, the
same unit on both sides (done agents waiting for their field to reset count,
on both sides). The batched env is driven the way a collector drives it:
``step_and_maybe_reset`` with uniformly random *allowed* actions, action
checks on (the default). The "dynamics" column times the rules alone
(``MinefieldDynamics.step`` + reset of done fields), without TorchRL's
TensorDict plumbing.

Every row runs once per dynamics backend (``--backends torch numba``, see
``MinefieldConfig.backend``); the PettingZoo loop too, and "x PettingZoo" divides
by the PettingZoo loop on the *same* backend, "x PZ (torch)" by the PettingZoo loop
on the torch backend (the baseline of issue 3's ">= 100x at 1024 x 8" target, set
before the numba backend existed). A second table gives the median
cost of one ``MinefieldDynamics.step`` (random allowed actions, checks on) and
one reset at ``num_envs=1``, timed one call at a time inside a play loop (the
way a single-stream agent uses the env), and which backend ``"auto"`` picks.

``--move-order sequential`` times the agents taking turns (``MinefieldConfig.move_order``:
one agent moves per step, so an agent-step there is one slot of one field per step too,
though only one agent per field moves in it).

Usage: ``python scripts/bench_env.py [--threads 1] [--seconds 1.0] [--markdown]
[--backends torch numba] [--num-envs 1 64 1024] [--n-agents 1 8]
[--move-order simultaneous]``
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import time

import numpy as np
import torch

from torchrl_falcon.envs import (
    MinefieldConfig,
    MinefieldDynamics,
    MinefieldEnv,
    MinefieldParallelEnv,
    masked_random_action,
)
from torchrl_falcon.envs.dynamics import resolve_backend


def _timed(step_fn, seconds: float, min_steps: int = 5) -> tuple[int, float]:
    """Run ``step_fn`` until ``seconds`` have passed (at least ``min_steps`` times)."""
    step_fn()  # warm-up (first-call allocations)
    steps, start = 0, time.perf_counter()
    while True:
        step_fn()
        steps += 1
        elapsed = time.perf_counter() - start
        if elapsed >= seconds and steps >= min_steps:
            return steps, elapsed


def bench_torchrl(
    num_envs: int, n_agents: int, seconds: float, backend: str, move_order: str = "simultaneous"
) -> float:
    env = MinefieldEnv(
        num_envs=num_envs, n_agents=n_agents, seed=0, backend=backend, move_order=move_order
    )
    gen = torch.Generator().manual_seed(0)
    state = {"td": env.reset()}

    def step() -> None:
        td = state["td"]
        td.set(("agents", "action"), masked_random_action(td.get(("agents", "action_mask")), gen))
        _, state["td"] = env.step_and_maybe_reset(td)

    steps, elapsed = _timed(step, seconds)
    return steps * num_envs * n_agents / elapsed


def bench_dynamics(
    num_envs: int, n_agents: int, seconds: float, backend: str, move_order: str = "simultaneous"
) -> float:
    dyn = MinefieldEnv(
        num_envs=num_envs, n_agents=n_agents, seed=0, backend=backend, move_order=move_order
    ).dynamics
    dyn.reset()
    gen = torch.Generator().manual_seed(0)

    def step() -> None:
        dyn.step(masked_random_action(dyn.action_mask(), gen))
        done = dyn.field_done
        if bool(done.any()):
            dyn.reset(done)

    steps, elapsed = _timed(step, seconds)
    return steps * num_envs * n_agents / elapsed


def bench_pettingzoo(
    n_agents: int, seconds: float, backend: str, move_order: str = "simultaneous"
) -> float:
    env = MinefieldParallelEnv(n_agents=n_agents, seed=0, backend=backend, move_order=move_order)
    rng = np.random.default_rng(0)
    state = {"obs": env.reset()[0]}

    def step() -> None:
        obs = state["obs"]
        actions = {a: int(rng.choice(np.flatnonzero(obs[a]["action_mask"]))) for a in env.agents}
        state["obs"] = env.step(actions)[0]
        if not env.agents:
            state["obs"] = env.reset()[0]

    steps, elapsed = _timed(step, seconds)
    return steps * n_agents / elapsed


def step_reset_costs(
    n_agents: int, task: str, backend: str, steps: int, move_order: str = "simultaneous"
) -> tuple[float, float]:
    """Median us of one ``step`` and of one (partial) ``reset`` at ``num_envs=1``, in play."""
    cfg = MinefieldConfig(
        n_agents=n_agents, task=task, seed=0, backend=backend, record_trails=False,
        move_order=move_order,
    )
    dyn = MinefieldDynamics(cfg)
    dyn.reset()
    gen = torch.Generator().manual_seed(0)
    step_s, reset_s = [], []
    for _ in range(steps):
        action = masked_random_action(dyn.action_mask(), gen)
        t0 = time.perf_counter()
        dyn.step(action)
        step_s.append(time.perf_counter() - t0)
        if bool(dyn.stats_valid[0]):
            mask = dyn.stats_valid.clone()
            t0 = time.perf_counter()
            dyn.reset(mask)
            reset_s.append(time.perf_counter() - t0)
    reset_us = float(np.median(reset_s)) * 1e6 if reset_s else float("nan")  # no trial ended
    return float(np.median(step_s)) * 1e6, reset_us


def _commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
        return out.stdout.strip() or "unknown"
    except OSError:
        return "unknown"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--threads", type=int, default=1, help="torch.set_num_threads (0: leave as is)"
    )
    parser.add_argument("--seconds", type=float, default=1.0, help="timed seconds per row")
    parser.add_argument("--num-envs", type=int, nargs="+", default=[1, 64, 1024])
    parser.add_argument("--n-agents", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--backends", nargs="+", default=["torch", "numba"], choices=["torch", "numba"])
    parser.add_argument("--cost-steps", type=int, default=3000, help="steps of the step/reset cost loop")
    parser.add_argument(
        "--move-order", default="simultaneous", choices=["simultaneous", "sequential"],
        help="MinefieldConfig.move_order of every env timed",
    )
    parser.add_argument("--markdown", action="store_true", help="print a markdown table")
    args = parser.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)

    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), "
        f"{platform.processor() or platform.machine()}, python {platform.python_version()}, "
        f"commit {_commit()}, load average {os.getloadavg()[0]:.2f}, move_order {args.move_order}"
    )
    order = args.move_order
    for backend in args.backends:  # compile (or load the numba cache) before any timing
        bench_dynamics(1, 1, 0.0, backend, order)
    rows = []
    for n in args.n_agents:
        pz_torch = float("nan")
        for backend in args.backends:
            pz = bench_pettingzoo(n, args.seconds, backend, order)
            if backend == "torch":
                pz_torch = pz
            rows.append(("PettingZoo loop", backend, 1, n, pz, float("nan"), 1.0, pz / pz_torch))
            for b in args.num_envs:
                rate = bench_torchrl(b, n, args.seconds, backend, order)
                dyn = bench_dynamics(b, n, args.seconds, backend, order)
                rows.append(("MinefieldEnv", backend, b, n, rate, dyn, rate / pz, rate / pz_torch))
    costs = []
    for n in args.n_agents:
        for task in ("navigation", "pursuit"):
            for backend in args.backends:
                costs.append((n, task, backend, *step_reset_costs(n, task, backend, args.cost_steps, order)))
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    auto = {
        (b, n): resolve_backend(MinefieldConfig(num_envs=b, n_agents=n))
        for b in args.num_envs
        for n in args.n_agents
    }
    print("backend='auto' picks: " + ", ".join(f"{b}x{n}: {v}" for (b, n), v in auto.items()))

    if args.markdown:
        print(
            "| env | backend | num_envs | n_agents | agent-steps/s | dynamics only "
            "| x PettingZoo | x PZ (torch) |"
        )
        print("|---|---|---:|---:|---:|---:|---:|---:|")
        for name, backend, b, n, rate, dyn, ratio, ratio_t in rows:
            dyn_s = "" if np.isnan(dyn) else f"{dyn:,.0f}"
            rt_s = "" if np.isnan(ratio_t) else f"{ratio_t:,.1f}"
            print(f"| {name} | {backend} | {b} | {n} | {rate:,.0f} | {dyn_s} | {ratio:,.1f} | {rt_s} |")
        print()
        print("| n_agents | task | backend | step us (median) | reset us (median) |")
        print("|---:|---|---|---:|---:|")
        for n, task, backend, step_us, reset_us in costs:
            print(f"| {n} | {task} | {backend} | {step_us:,.0f} | {reset_us:,.0f} |")
    else:
        print(
            f"{'env':16s} {'backend':8s} {'num_envs':>8s} {'n_agents':>8s} {'agent-steps/s':>14s} "
            f"{'dynamics':>12s} {'xPZ':>8s} {'xPZtorch':>8s}"
        )
        for name, backend, b, n, rate, dyn, ratio, ratio_t in rows:
            dyn_s = "" if np.isnan(dyn) else f"{dyn:,.0f}"
            print(
                f"{name:16s} {backend:8s} {b:8d} {n:8d} {rate:14,.0f} {dyn_s:>12s} {ratio:8.1f} "
                f"{ratio_t:8.1f}"
            )
        print(f"{'n_agents':>8s} {'task':12s} {'backend':8s} {'step us':>9s} {'reset us':>9s}")
        for n, task, backend, step_us, reset_us in costs:
            print(f"{n:8d} {task:12s} {backend:8s} {step_us:9,.0f} {reset_us:9,.0f}")


if __name__ == "__main__":
    main()
