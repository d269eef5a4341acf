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

Usage: ``python scripts/bench_env.py [--threads 1] [--seconds 1.0] [--markdown]``
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import torch

from torchrl_falcon.envs import MinefieldEnv, MinefieldParallelEnv, masked_random_action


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


def bench_torchrl(num_envs: int, n_agents: int, seconds: float) -> float:
    env = MinefieldEnv(num_envs=num_envs, n_agents=n_agents, seed=0)
    gen = torch.Generator().manual_seed(0)
    state = {"td": env.reset()}

    def step() -> None:
        td = state["td"]
        td.set(("agents", "action"), masked_random_action(td.get(("agents", "action_mask")), gen))
        _, state["td"] = env.step_and_maybe_reset(td)

    steps, elapsed = _timed(step, seconds)
    return steps * num_envs * n_agents / elapsed


def bench_dynamics(num_envs: int, n_agents: int, seconds: float) -> float:
    dyn = MinefieldEnv(num_envs=num_envs, n_agents=n_agents, seed=0).dynamics
    dyn.reset()
    gen = torch.Generator().manual_seed(0)

    def step() -> None:
        dyn.step(masked_random_action(dyn.action_mask(), gen))
        done = dyn.field_done
        if bool(done.any()):
            dyn.reset(done)

    steps, elapsed = _timed(step, seconds)
    return steps * num_envs * n_agents / elapsed


def bench_pettingzoo(n_agents: int, seconds: float) -> float:
    env = MinefieldParallelEnv(n_agents=n_agents, seed=0)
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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--threads", type=int, default=1, help="torch.set_num_threads (0: leave as is)"
    )
    parser.add_argument("--seconds", type=float, default=1.0, help="timed seconds per row")
    parser.add_argument("--num-envs", type=int, nargs="+", default=[1, 64, 1024])
    parser.add_argument("--n-agents", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--markdown", action="store_true", help="print a markdown table")
    args = parser.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)

    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), "
        f"{platform.processor() or platform.machine()}, python {platform.python_version()}"
    )
    pz = {n: bench_pettingzoo(n, args.seconds) for n in args.n_agents}
    rows = []
    for n in args.n_agents:
        rows.append(("PettingZoo loop", 1, n, pz[n], float("nan"), 1.0))
        for b in args.num_envs:
            rate = bench_torchrl(b, n, args.seconds)
            dyn = bench_dynamics(b, n, args.seconds)
            rows.append(("MinefieldEnv", b, n, rate, dyn, rate / pz[n]))

    if args.markdown:
        print("| env | num_envs | n_agents | agent-steps/s | dynamics only | x PettingZoo |")
        print("|---|---:|---:|---:|---:|---:|")
        for name, b, n, rate, dyn, ratio in rows:
            dyn_s = "" if np.isnan(dyn) else f"{dyn:,.0f}"
            print(f"| {name} | {b} | {n} | {rate:,.0f} | {dyn_s} | {ratio:,.1f} |")
    else:
        print(
            f"{'env':16s} {'num_envs':>8s} {'n_agents':>8s} {'agent-steps/s':>14s} {'dynamics':>12s} {'xPZ':>8s}"
        )
        for name, b, n, rate, dyn, ratio in rows:
            dyn_s = "" if np.isnan(dyn) else f"{dyn:,.0f}"
            print(f"{name:16s} {b:8d} {n:8d} {rate:14,.0f} {dyn_s:>12s} {ratio:8.1f}")


if __name__ == "__main__":
    main()
