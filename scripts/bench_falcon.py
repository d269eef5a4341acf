"""FALCON performance benchmark (issue 6): numbers, not timed tests.

Prints, in one run, medians over repeated calls on one thread (``torch.set_num_threads``):

1. ``latency``: per-decision latency, single stream (Q for 5 actions + epsilon-greedy + TD
   target + learn, i.e. ``TDFalcon.act`` + ``TDFalcon.update(q_values=...)``) at 100,
   1,000 and 10,000 nodes, for both backends (``numba``: the fused kernels of
   ``torchrl_falcon/kernels.py``, the ``auto`` default on CPU; ``torch``: the eager path),
   next to a naive eager-torch TD-FALCON written below (the broadcast version:
   ``[actions, nodes, dims]`` min per Q, norms re-summed, a sort per search), as a ratio;
   and artlib's TD-FALCON if ``artlib`` is importable (optional). Medians of wall time
   and of the thread's CPU time (the latter is less disturbed by other jobs on a shared
   machine). The numba kernels are warmed up first; their one-off compile time (a fresh
   cache directory, in a subprocess) and cache-load time are printed separately.
   ``profile``: where the numba decision's time goes (kernel calls vs Python around them).
   With ``--java scripts/java_falcon`` (its README: the Java sources and a JDK) also the Java
   TD-FALCON's latency at each size, alternating with ours ``--rounds`` times, best of each,
   and ours also timed as the Java times itself (median of 5 batch means). ``numba_fused``:
   the same decisions as ``TDFalcon.update_and_act`` (checked to end in the same state).
2. ``batched``: ``TDFalcon.q_values`` on ``[1, B, state_dim]`` states, B in {64, 1024,
   8192}, at 1,000 and 10,000 nodes, for both backends, as state-queries x nodes x state-dims per second,
   next to this machine's measured peak for a fused min-sum over the same bytes (a small
   C++ loop compiled with ``torch.utils.cpp_extension`` when a compiler is there, else
   ``torch.cdist(p=1)``, the closest fused kernel in torch), as a fraction of that peak.
3. ``navigation``: a full 1-agent minefield navigation run of 2,000 trials on
   ``configs/navigation_1agents.yaml`` (the paper's parameters; ``MinefieldDynamics`` +
   ``TDFalcon`` in a lean loop): wall seconds, decisions per second, final node count; with
   ``--trainer`` also ``scripts/train.py`` on the same config, trials, seeds and backends
   (``--backends``' first for TD-FALCON, ``--dynamics`` for the minefield), and the ratio of
   the two per-decision costs (target <= 1.5). Both make the same decisions.
4. ``memory``: bytes per node (buffers and caches) and peak RSS of a process holding a
   network of 10,000 and 100,000 nodes that has made decisions.

5. ``baseline`` (``--only baseline --baseline DIR``): the latency of 1. for this checkout
   next to another one's (``git worktree add /tmp/main main``), timed by this harness in
   alternating subprocesses (``--rounds``, best median kept): the before/after of a change
   in one run, under the same load.

Networks are built with ``FusionART.insert_nodes`` (rule insertion): ``J / 5`` random
states, each with every one of the 5 actions, so decisions on those states resonate with
an existing node and the node count stays at ``J`` while timing.

    python scripts/bench_falcon.py                 # everything
    python scripts/bench_falcon.py --only latency batched --json out.json
    python scripts/bench_falcon.py --only latency --backends torch   # the eager path alone
    python scripts/bench_falcon.py --only baseline --backends numba --nodes 20 100 1000 10000 --baseline /tmp/main
"""

from __future__ import annotations

import argparse
import io
import json
import os
import platform
import re
import resource
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
# ``--pkg-root DIR`` (the --baseline children): time DIR's torchrl_falcon with this harness.
PKG_ROOT = Path(sys.argv[sys.argv.index("--pkg-root") + 1]).resolve() if "--pkg-root" in sys.argv else ROOT
sys.path.insert(0, str(PKG_ROOT))

from torchrl_falcon import TDFalcon, TDFalconConfig  # noqa: E402
from torchrl_falcon.envs.dynamics import MinefieldDynamics, Outcome  # noqa: E402

STATE_DIM, N_ACTIONS = 14, 5  # 1-agent minefield observation; 5 moves


def median_us(fn, reps: int, warmup: int = 5) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter_ns()
        fn()
        times.append(time.perf_counter_ns() - t0)
    return statistics.median(times) / 1e3


def medians_us(fn, reps: int, warmup: int = 5) -> tuple[float, float]:
    """(wall, thread CPU) medians in us."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        fn()
        c1, t1 = time.thread_time_ns(), time.perf_counter_ns()
        wall.append(t1 - t0)
        cpu.append(c1 - c0)
    return statistics.median(wall) / 1e3, statistics.median(cpu) / 1e3


def batch_mean_us(fn, n: int, reps: int = 5) -> float:
    """The Java harness's statistic (scripts/java_falcon): the median over ``reps`` batches of
    the mean us per call in a batch of ``n`` calls (every call counted, slow ones included)."""
    means = []
    for _ in range(reps):
        t0 = time.perf_counter_ns()
        for _ in range(n):
            fn()
        means.append((time.perf_counter_ns() - t0) / n / 1e3)
    return statistics.median(means)


def node_pool(nodes: int, seed: int = 0) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """``nodes / 5`` random states x 5 actions: (states [P, D], insert_nodes inputs [1, J, .])."""
    g = torch.Generator().manual_seed(seed)
    p = max(1, -(-nodes // N_ACTIONS))  # ceil: the last state gets the remaining actions (nodes need not be a multiple of 5)
    states = torch.rand(p, STATE_DIM, generator=g)
    s = states.repeat_interleave(N_ACTIONS, 0)[:nodes]
    a = torch.eye(N_ACTIONS).repeat(p, 1)[:nodes]
    q = torch.rand(nodes, 1, generator=g)
    return states, [s.unsqueeze(0), a.unsqueeze(0), torch.cat([q, 1 - q], -1).unsqueeze(0)]


def build_falcon(nodes: int, seed: int = 0, backend: str = "auto") -> tuple[TDFalcon, torch.Tensor]:
    cfg = TDFalconConfig(initial_capacity=max(64, nodes + 64), backend=backend)
    net = TDFalcon(STATE_DIM, N_ACTIONS, cfg, seed=seed)
    states, rows = node_pool(nodes, seed)
    if nodes:
        net.art.insert_nodes(rows)
    return net, states


# ---------------------------------------------------------------------------- naive reference
class NaiveTDFalcon:
    """A plain eager-torch TD-FALCON, the broadcast version (paper defaults, bounded Q).

    Q: present (S, one-hot a, N) for all actions at once, ``min`` over [actions, nodes,
    dims], norms re-summed every call, argmax per action; learn: choice over all channels,
    sort by T, first node passing vigilance, eq. (5). Ties go to the lowest index.
    """

    def __init__(self, weights: torch.Tensor, seed: int = 0) -> None:
        self.w = weights.clone()  # [J, 2*14 + 5 + 2]
        self.alpha, self.gamma, self.rho = 0.001, (0.5, 0.5, 0.0), (0.5, 0.2, 0.5)
        self.sl = [slice(0, 28), slice(28, 33), slice(33, 35)]
        self.g = torch.Generator().manual_seed(seed)

    def _t(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        w = torch.cat([self.w, torch.ones(1, self.w.shape[1])])  # uncommitted node last
        t, ov = 0.0, []
        for k, s in enumerate(self.sl):
            o = torch.minimum(x[:, None, s], w[None, :, s]).sum(-1)  # [B, J+1]
            ov.append(o)
            t = t + self.gamma[k] * o / (self.alpha + w[:, s].sum(-1))
        return t, ov

    def q(self, s: torch.Tensor) -> torch.Tensor:
        x = torch.cat([torch.cat([s, 1 - s]).expand(N_ACTIONS, -1), torch.eye(N_ACTIONS), torch.ones(N_ACTIONS, 2)], -1)
        t, _ = self._t(x)
        win = t.argmax(-1)
        qn = torch.cat([self.w[:, 33], torch.zeros(1)])
        return qn[win]

    def decide(self, s: torch.Tensor, s2: torch.Tensor, eps: float = 0.1) -> None:
        q = self.q(s)
        a = int(torch.randint(0, N_ACTIONS, (1,), generator=self.g)) if float(torch.rand(1, generator=self.g)) < eps else int(q.argmax())
        r = 0.5
        qn = float(self.q(s2).max())
        qa = float(q[a])
        target = min(1.0, max(0.0, qa + 0.5 * (r + 0.95 * qn - qa) * (1 - qa)))
        x = torch.cat([s, 1 - s, torch.eye(N_ACTIONS)[a], torch.tensor([target, 1 - target])]).unsqueeze(0)
        t, ov = self._t(x)
        order = torch.argsort(t[0], descending=True)
        j = self.w.shape[0]
        for idx in order.tolist():
            if idx == j:
                self.w = torch.cat([self.w, x])
                return
            if all(float(ov[k][0, idx]) / float(x[0, sl].sum()) >= self.rho[k] for k, sl in enumerate(self.sl)):
                self.w[idx] = torch.minimum(self.w[idx], x[0])
                return


# ---------------------------------------------------------------------------- 1. latency
def decision_fn(net: TDFalcon, states: torch.Tensor, seed: int = 1, length: int = 4096, fused: bool | str = False):
    """One decision (act + update with the act's Q) on a pre-drawn stream of the pool's states.

    The stream, the reward and the masks are made beforehand and states are ``[1, D]``
    (so act returns ``[1]``/``[1, 5]``, the shapes update takes): nothing but the two calls
    is timed. (Until the numba backend the harness drew and reshaped per decision, ~10 us,
    which was noise next to 1 ms but is a quarter of the 45 us target.)
    """
    g = torch.Generator().manual_seed(seed)
    stream = [states[i].reshape(1, -1).clone() for i in torch.randint(0, len(states), (length,), generator=g).tolist()]
    mask = torch.ones(1, N_ACTIONS, dtype=torch.bool)
    next_mask = torch.ones(1, N_ACTIONS, dtype=torch.bool)
    term = torch.tensor([False])
    reward = torch.tensor([0.5])
    pos = [0]

    def decision() -> None:
        i = pos[0]
        s, nxt = stream[i], stream[i + 1]
        action, q = net.act(s, 0.1, mask)
        net.update(s, action, reward, nxt, term, next_action_mask=next_mask, q_values=q)
        pos[0] = i + 1 if i + 2 < length else 0

    if not fused:
        decision.state_now = lambda: stream[pos[0]]  # the state the next decision acts on
        return decision
    if fused == "cycle":
        # TDFalcon.cycle: the same decisions on the cycle's own buffers. Writing each observation
        # into them (a numpy copy) is part of the decision, as it is in a user's loop.
        cycle = net.cycle(0.1, action_mask=True)
        obs, rows = cycle.obs.numpy(), [x.numpy() for x in stream]
        cycle.reward[:] = reward
        obs[:] = rows[0]
        cycle.begin()
        step = cycle.step

        def cycle_decision() -> None:
            i = pos[0]
            obs[:] = rows[i + 1]
            if i + 2 < length:
                step()
                pos[0] = i + 1
            else:  # the stream wraps: learn the last transition, then act at the first state
                cycle.learn()
                obs[:] = rows[0]
                cycle.begin()
                pos[0] = 0

        cycle_decision.cycle = cycle
        return cycle_decision
    # update_and_act: the same calls, the update of one decision fused with the act of the next
    # (act on stream[i + 1] is the next decision's act), so the same decisions in the same order.
    carry = list(net.act(stream[0], 0.1, mask))

    def fused_decision() -> None:
        i = pos[0]
        j = i + 1 if i + 2 < length else 0  # where the next decision acts (the stream wraps as above)
        act_state, act_mask = (None, None) if j else (stream[0], mask)
        _, carry[0], carry[1] = net.update_and_act(stream[i], carry[0], reward, stream[i + 1], term, next_action_mask=next_mask,
                                                   q_values=carry[1], epsilon=0.1, act_state=act_state, act_mask=act_mask)
        pos[0] = j

    return fused_decision


_COMPILE_CHILD = r"""
import sys, time, torch
sys.path.insert(0, sys.argv[1])
t0 = time.perf_counter()
from torchrl_falcon import TDFalcon, TDFalconConfig
net = TDFalcon(14, 5, TDFalconConfig(backend="numba"), seed=0)
s = torch.rand(1, 1, 14)
a, q = net.act(s, 0.1)
net.update(s[0], a[0], torch.tensor([0.5]), s[0], torch.tensor([False]), q_values=q[0])
net.q_values(torch.rand(1, 8, 14))
print(time.perf_counter() - t0)
"""


def numba_compile_s() -> dict:
    """One-off numba cost: compiling into an empty cache (subprocess) and loading the cache."""
    import tempfile

    out = {}
    for label, cache in (("compile_s", tempfile.mkdtemp(prefix="numba_cache_")), ("cache_load_s", None)):
        env = dict(os.environ)
        if cache:
            env["NUMBA_CACHE_DIR"] = cache
        proc = subprocess.run([sys.executable, "-c", _COMPILE_CHILD, str(ROOT)], capture_output=True, text=True, env=env)
        try:
            out[label] = round(float(proc.stdout.strip().splitlines()[-1]), 2)
        except (ValueError, IndexError):
            out[label] = None
            print(f"  numba {label}: failed ({proc.stderr[-300:]})", flush=True)
        if cache:
            shutil.rmtree(cache, ignore_errors=True)
    print(f"numba one-off: compile into an empty cache {out['compile_s']} s, load from the cache {out['cache_load_s']} s "
          "(first act + update + batched q_values, imports included; the timed regions below are warm)", flush=True)
    return out


def java_latency(java_dir: str, nodes: int) -> dict:
    """The Java TD-FALCON's per-decision latency at ``nodes`` (scripts/java_falcon/run.sh's line)."""
    proc = subprocess.run([str(Path(java_dir) / "run.sh"), str(nodes)], capture_output=True, text=True)
    m = re.search(r"java nodes=\d+ before=\d+ after=(\d+) us/decision=([\d.]+)", proc.stdout)
    if proc.returncode != 0 or m is None:
        raise RuntimeError(f"{java_dir}/run.sh {nodes} failed (exit {proc.returncode}): {(proc.stderr or proc.stdout)[-500:]}")
    return {"us": float(m.group(2)), "after": int(m.group(1))}


def bench_latency(node_counts: list[int], reps: int, artlib_on: bool, backends: list[str], java: str | None = None,
                  rounds: int = 1) -> list[dict]:
    """Latency per node count; with ``java`` (scripts/java_falcon) the Java's too, each of ours and
    its ``rounds`` times in alternation, the best of each kept (both under the same load)."""
    out = []
    for nodes in node_counts:
        row: dict = {"nodes": nodes}
        for r in range(rounds if java else 1):
            for backend in backends:
                # numba also as TDFalcon.update_and_act (the act of the next decision fused with this update)
                for label, fused in ((backend, False), *((("numba_fused", True), ("numba_cycle", "cycle")) if backend == "numba" else ())):
                    net, states = build_falcon(nodes, backend=backend)
                    decision = decision_fn(net, states, fused=fused)
                    wall, cpu = medians_us(decision, reps, warmup=200)  # past first-call and cache effects
                    if r == 0 or wall < row[f"{label}_us"]:
                        row[f"{label}_us"], row[f"{label}_cpu_us"] = round(wall, 1), round(cpu, 1)
                        row[f"{label}_nodes_grown"] = int(net.num_nodes[0]) - nodes
                    if java:  # also the Java's statistic: batches of 1,000 (100 at > 1,000 nodes), median of 5 means
                        batch = batch_mean_us(decision, 1000 if nodes <= 1000 else 100)
                        if r == 0 or batch < row[f"{label}_batch_us"]:
                            row[f"{label}_batch_us"] = round(batch, 1)
            if java:
                got = java_latency(java, nodes)
                if r == 0 or got["us"] < row["java_us"]:
                    row["java_us"], row["java_nodes_after"] = got["us"], got["after"]
        net, states = build_falcon(nodes, backend="torch")
        w = torch.cat([x[0] for x in net.art.encode_all(node_pool(nodes)[1])], -1) if nodes else torch.ones(0, 35)
        naive = NaiveTDFalcon(w)
        g = torch.Generator().manual_seed(1)

        def naive_decision(naive: NaiveTDFalcon = naive, states: torch.Tensor = states, g: torch.Generator = g) -> None:
            i, k = (int(v) for v in torch.randint(0, len(states), (2,), generator=g))
            naive.decide(states[i], states[k])

        ref = median_us(naive_decision, max(20, reps // 4))
        ours = row[f"{backends[0]}_us"]  # the first backend listed (numba by default): "ours" in the plot
        row.update({"ours_us": ours, "naive_us": round(ref, 1), "speedup": round(ref / ours, 1)})
        if artlib_on:
            row["artlib_us"] = bench_artlib(nodes, states)
        out.append(row)
        labels = [*backends, *(["numba_fused", "numba_cycle"] if "numba" in backends else [])]
        parts = ", ".join(f"{b} {row[f'{b}_us']} us (cpu {row[f'{b}_cpu_us']})" for b in labels)
        if "numba" in backends:
            row["numba_fused_same_decisions"] = fused_same_decisions(nodes)
            row["numba_cycle_same_decisions"] = fused_same_decisions(nodes, mode="cycle")
            parts += (" (same decisions: fused " + ("yes" if row["numba_fused_same_decisions"] else "NO") + ", cycle "
                      + ("yes" if row["numba_cycle_same_decisions"] else "NO") + ")")
        extra = f", artlib {row['artlib_us']} us" if artlib_on else ""
        if java:
            row["java_over_ours"] = round(row["java_us"] / ours, 2)
            extra += (f", java {row['java_us']} us (grown to {row['java_nodes_after']} nodes), java/{backends[0]} "
                      f"x{row['java_over_ours']}")
            if "numba" in backends:
                row["java_over_fused"] = round(row["java_us"] / row["numba_fused_us"], 2)
                row["java_over_cycle"] = round(row["java_us"] / row["numba_cycle_us"], 2)
                extra += f", java/numba_fused x{row['java_over_fused']}, java/numba_cycle x{row['java_over_cycle']}"
            batches = ", ".join(f"{b} {row[f'{b}_batch_us']}" for b in labels)
            extra += f" (best of {rounds}, alternating); as the Java times itself (batch means): {batches} us"
            if "numba" in backends:  # the like-for-like ratio: the Java's statistic on both sides
                row["java_over_cycle_batch"] = round(row["java_us"] / row["numba_cycle_batch_us"], 2)
                extra += f", java/numba_cycle (batch means) x{row['java_over_cycle_batch']}"
        print(f"latency nodes={nodes}: {parts}, naive {ref:.1f} us, naive/{backends[0]} x{ref / ours:.1f}{extra}", flush=True)
    return out


def fused_same_decisions(nodes: int, steps: int = 300, mode: bool | str = True) -> bool:
    """The fused decision (``update_and_act``, or ``mode="cycle"``: ``TDFalcon.cycle``) and the two
    calls end in the same state after ``steps`` decisions: same nodes, same templates, same
    generator state (on a stream of 64, so it wraps, as the timed ones do)."""
    nets = []
    for fused in (False, mode):
        net, states = build_falcon(nodes, backend="numba")
        decision = decision_fn(net, states, fused=fused, length=64)
        for _ in range(steps):
            decision()
        if not fused:  # the fused decisions have made the next decision's act already
            net.act(decision.state_now(), 0.1, torch.ones(1, N_ACTIONS, dtype=torch.bool))
        if fused == "cycle":
            decision.cycle.close()  # hands the generator back (rewound past the draws used)
        nets.append(net)
    a, b = nets
    return (torch.equal(a.num_nodes, b.num_nodes) and torch.equal(a.art.weight, b.art.weight)
            and torch.equal(a.generator.get_state(), b.generator.get_state()))


def latency_child(nodes: int, reps: int, backend: str) -> None:
    """One latency figure of this process's package (``--pkg-root``), as a JSON line."""
    net, states = build_falcon(nodes, backend=backend)
    wall, cpu = medians_us(decision_fn(net, states), reps, warmup=200)
    print(json.dumps({"wall_us": wall, "cpu_us": cpu, "nodes_grown": int(net.num_nodes[0]) - nodes}), flush=True)


def bench_baseline(node_counts: list[int], reps: int, baseline: str, rounds: int, backend: str, threads: int) -> list[dict]:
    """Per-decision latency of this checkout next to another one's (``--baseline DIR``, e.g. a
    ``git worktree`` of main), timed by this same harness: one subprocess per figure, the two
    alternating ``rounds`` times per node count, the smallest median of each kept (the one
    least disturbed by other jobs on a shared machine)."""
    out = []
    for nodes in node_counts:
        best: dict[str, dict] = {}
        for _ in range(rounds):
            for label, root in (("baseline", baseline), ("ours", str(PKG_ROOT))):
                cmd = [sys.executable, str(Path(__file__).resolve()), "--latency-child", str(nodes), "--pkg-root", root,
                       "--reps", str(reps), "--backends", backend, "--threads", str(threads)]
                proc = subprocess.run(cmd, capture_output=True, text=True)
                try:
                    got = json.loads(proc.stdout.strip().splitlines()[-1])
                except (ValueError, IndexError):
                    raise RuntimeError(f"latency child for {root} failed: {proc.stderr[-500:]}") from None
                prev = best.get(label)
                best[label] = {k: min(got[k], prev[k]) if prev else got[k] for k in ("wall_us", "cpu_us")} | {"nodes_grown": got["nodes_grown"]}
        row = {"nodes": nodes, "backend": backend, "rounds": rounds, "baseline": baseline,
               **{f"{label}_{k}": round(v, 1) for label, d in best.items() for k, v in d.items()}}
        row["ours_over_baseline_cpu"] = round(best["ours"]["cpu_us"] / best["baseline"]["cpu_us"], 3)
        out.append(row)
        print(f"baseline nodes={nodes} ({backend}, best of {rounds}): ours {row['ours_wall_us']} us (cpu {row['ours_cpu_us']}), "
              f"baseline {row['baseline_wall_us']} us (cpu {row['baseline_cpu_us']}), ours/baseline (cpu) x{row['ours_over_baseline_cpu']}",
              flush=True)
    return out


def bench_profile(nodes: int, reps: int) -> dict:
    """Where a numba decision's time goes: the two kernel calls alone vs the whole act/update (CPU medians)."""
    from torchrl_falcon import kernels

    net, states = build_falcon(nodes, backend="numba")
    decision_fn(net, states)()  # builds the backend and its caches
    f = net.fast_backend()
    s = states[0].reshape(1, 1, -1)
    s2 = states[1].reshape(1, -1)
    act, q = net.act(s, 0.1)
    qq, aa = torch.empty(1, 1, N_ACTIONS), torch.empty(1, 1, dtype=torch.long)
    u = f._draw(f.n_act)

    def k_act() -> None:
        kernels.k_act(s.data_ptr(), 0, qq.data_ptr(), aa.data_ptr(), 1, u, f.eps, f.F, f.T, f.I)

    r, t, a1, q1, ss = torch.tensor([0.5]), torch.tensor([False]), act.reshape(1), q.reshape(1, -1), s.reshape(1, -1)
    fo, io = np.empty((5, 1), dtype=np.float32), np.empty((6, 1), dtype=np.int64)
    u2 = f._draw(2)

    def k_update() -> None:
        kernels.k_learn(ss.data_ptr(), s2.data_ptr(), a1.data_ptr(), r.data_ptr(), t.data_ptr(), 0, 0, 0, q1.data_ptr(), u2, fo, io,
                        f.F, f.T, f.I)

    res = {"nodes": nodes}
    res["act_us"] = medians_us(lambda: net.act(s, 0.1), reps)[1]
    res["k_act_us"] = medians_us(k_act, reps)[1]
    res["update_us"] = medians_us(lambda: net.update(ss, a1, r, s2, t, q_values=q1), reps)[1]
    res["k_update_us"] = medians_us(k_update, reps)[1]  # (the same transition again: both scans cached)
    res["draw_us"] = medians_us(lambda: f._draw(8), reps)[1]
    res["sync_us"] = medians_us(f._sync, reps)[1]
    res["empty_us"] = medians_us(lambda: torch.empty((1, 1, N_ACTIONS)), reps)[1]
    res["timer_us"] = medians_us(lambda: None, reps)[1]  # the timer's own cost, in every figure above
    res = {k: round(v, 2) if isinstance(v, float) else v for k, v in res.items()}
    print(f"profile (thread CPU medians, us) nodes={nodes}: {res}", flush=True)
    return res


def bench_artlib(nodes: int, states: torch.Tensor) -> float | None:
    """artlib's TD-FALCON Q for 5 actions (optional; None when its API differs)."""
    try:
        import numpy as np
        from artlib import TD_FALCON  # type: ignore[import-not-found]
        from artlib.elementary.FuzzyART import FuzzyART  # type: ignore[import-not-found]

        mods = [FuzzyART(0.5, 0.001, 1.0), FuzzyART(0.2, 0.001, 1.0), FuzzyART(0.5, 0.001, 1.0)]
        agent = TD_FALCON(mods[0], mods[1], mods[2], gamma_values=np.array([0.5, 0.5, 0.0]), channel_dims=[STATE_DIM, N_ACTIONS, 2])
        s = states[: max(1, -(-nodes // N_ACTIONS))].numpy().repeat(N_ACTIONS, 0)[:nodes]
        a = np.tile(np.eye(N_ACTIONS), (max(1, -(-nodes // N_ACTIONS)), 1))[:nodes]
        r = np.random.rand(nodes, 1)
        agent.fit(s, a, r)
        probe = states[:1].numpy()
        return round(median_us(lambda: agent.calculate_SARSA(probe, np.eye(N_ACTIONS), np.zeros((1,))), 5, 1), 1)
    except Exception as exc:  # an optional peer: report, never fail the benchmark
        print(f"  artlib: skipped ({type(exc).__name__}: {exc})", flush=True)
        return None


# ---------------------------------------------------------------------------- 2. batched
_CPP = r"""
#include <torch/extension.h>
// out[b, j] = sum_d min(x[b, d], w[j, d]): one pass, nothing materialised.
torch::Tensor min_sum(torch::Tensor x, torch::Tensor w) {
  auto B = x.size(0), J = w.size(0), D = x.size(1);
  auto out = torch::empty({B, J}, x.options());
  const float* xp = x.data_ptr<float>(); const float* wp = w.data_ptr<float>(); float* op = out.data_ptr<float>();
  for (int64_t b = 0; b < B; ++b) {
    const float* xb = xp + b * D;
    for (int64_t j = 0; j < J; ++j) {
      const float* wj = wp + j * D; float s = 0.f;
      #pragma omp simd reduction(+:s)
      for (int64_t d = 0; d < D; ++d) s += xb[d] < wj[d] ? xb[d] : wj[d];
      op[b * J + j] = s;
    }
  }
  return out;
}
"""


def fused_peak_kernel():
    """(name, fn(x [B, D], w [J, D]) -> [B, J]): a compiled fused min-sum, or cdist(p=1)."""
    if shutil.which("c++") or shutil.which("g++"):
        try:
            from torch.utils.cpp_extension import load_inline

            mod = load_inline("falcon_bench_min_sum", cpp_sources=_CPP, functions=["min_sum"],
                              extra_cflags=["-O3", "-march=native", "-fopenmp-simd"], verbose=False)
            return "C++ fused min-sum (-O3 -march=native)", mod.min_sum
        except Exception as exc:  # no working toolchain: fall back
            print(f"  C++ peak kernel unavailable ({type(exc).__name__}); using torch.cdist(p=1)", flush=True)
    return "torch.cdist(p=1)", lambda x, w: torch.cdist(x.unsqueeze(0), w.unsqueeze(0), p=1)[0]


def bench_batched(node_counts: list[int], batches: list[int], max_elems: float, backends: list[str]) -> tuple[str, list[dict]]:
    name, kernel = fused_peak_kernel()
    out = []
    for nodes in node_counts:
        nets = {b: build_falcon(nodes, backend=b) for b in backends}
        net, states = nets[backends[0]]
        w = net.art.weight[0, : nodes + 1, net.art.slices[0]].contiguous()  # the scanned bytes
        dims = w.shape[1]
        for b in batches:
            if b * nodes * dims > max_elems:
                print(f"batched nodes={nodes} B={b}: skipped (--max-elems)", flush=True)
                continue
            g = torch.Generator().manual_seed(2)
            x = states[torch.randint(0, len(states), (b,), generator=g)]
            x = (x + 0.01 * torch.rand(x.shape, generator=g)).clamp(0, 1).reshape(1, b, STATE_DIM)
            reps = max(3, min(50, int(2e8 / (b * nodes * dims))))
            xe = torch.cat([x[0], 1 - x[0]], -1).contiguous()
            t_peak = median_us(lambda xe=xe, w=w: kernel(xe, w), reps, warmup=1)
            work = b * (nodes + 1) * dims
            row = {"nodes": nodes, "queries": b, "peak_Gops": round(work / t_peak / 1e3, 3)}
            for backend in backends:
                t_b = median_us(lambda net=nets[backend][0], x=x: net.q_values(x), reps, warmup=1)
                row[f"{backend}_Gops"] = round(work / t_b / 1e3, 3)
                row[f"{backend}_fraction_of_peak"] = round(t_peak / t_b, 3)
                row[f"{backend}_ms"] = round(t_b / 1e3, 2)
            first = backends[0]
            row.update({"ours_Gops": row[f"{first}_Gops"], "fraction_of_peak": row[f"{first}_fraction_of_peak"], "ours_ms": row[f"{first}_ms"]})
            out.append(row)
            parts = ", ".join(f"{bk} {row[f'{bk}_Gops']} G(q*n*d)/s (fraction {row[f'{bk}_fraction_of_peak']:.2f})" for bk in backends)
            print(f"batched nodes={nodes} B={b}: {parts}, peak {row['peak_Gops']}", flush=True)
    return name, out


def bench_batched_cuda(node_counts: list[int], batches: list[int]) -> list[dict] | None:
    """The batched ``q_values`` on a CUDA GPU, when there is one (optional; None without)."""
    if not torch.cuda.is_available():
        print("batched on CUDA: skipped (no CUDA device)", flush=True)
        return None
    out = []
    for nodes in node_counts:
        net, states = build_falcon(nodes)
        net = net.to("cuda")
        for b in batches:
            g = torch.Generator().manual_seed(2)
            x = states[torch.randint(0, len(states), (b,), generator=g)].reshape(1, b, STATE_DIM).to("cuda")

            def call(net: TDFalcon = net, x: torch.Tensor = x) -> None:
                net.q_values(x)
                torch.cuda.synchronize()

            t = median_us(call, 20, warmup=3)
            work = b * (nodes + 1) * 2 * STATE_DIM
            out.append({"nodes": nodes, "queries": b, "cuda_Gops": round(work / t / 1e3, 3), "cuda_ms": round(t / 1e3, 3)})
            print(f"batched CUDA nodes={nodes} B={b}: {out[-1]}", flush=True)
    return out


# ---------------------------------------------------------------------------- 3. navigation
NAV_CONFIG = ROOT / "configs/navigation_1agents.yaml"


def navigation_overrides(trials: int, backend: str, dynamics: str) -> list[str]:
    """The ``--set`` overrides both sides of the navigation comparison run with."""
    return [f"run.trials={trials}", "eval.every=0", f"falcon.backend={backend}", f"env.backend={dynamics}"]


class LeanLoop:
    """The lean loop: ``MinefieldDynamics`` + ``TDFalcon`` on ``configs/navigation_1agents.yaml``.

    The config's env, TD-FALCON parameters, epsilon schedule, seeds (env ``run.seed``,
    networks ``run.seed + 1``, as the trainer) and threads, with the falcon backend
    ``backend`` and the dynamics backend ``dynamics``: what ``scripts/train.py`` runs on the
    same config, minus the TorchRL pieces, so the trainer makes the same decisions.
    """

    def __init__(self, trials: int, backend: str = "auto", dynamics: str = "numba") -> None:
        from torchrl_falcon.trainer import load_train_config

        cfg = self.cfg = load_train_config(NAV_CONFIG, navigation_overrides(trials, backend, dynamics))
        env = cfg.env.minefield()
        env.seed = cfg.run.seed if env.seed is None else env.seed
        if env.num_envs != 1 or env.n_agents != 1:
            raise ValueError(f"{NAV_CONFIG} must be one field with one agent for the lean loop, got {env.num_envs} x {env.n_agents}")
        torch.set_num_threads(cfg.run.threads)
        self.dyn = MinefieldDynamics(env)
        self.net = TDFalcon(env.obs_dim, 5, cfg.falcon, seed=cfg.run.seed + 1)
        self.trials, self.decisions, self.successes = 0, 0, 0

    def run(self, trials: int | None = None, decisions: int | None = None) -> None:
        """Until ``trials`` trials in all, or ``decisions`` more decisions (whichever is given); the
        first call starts with the first reset (as the trainer's first step does)."""
        dyn, net, cfg, d = self.dyn, self.net, self.cfg, self.dyn.obs_dim
        if not dyn.has_been_reset:
            dyn.reset()
        stop = None if decisions is None else self.decisions + decisions
        while (self.trials < trials) if stop is None else (self.decisions < stop):
            obs = dyn.obs.reshape(1, 1, d)
            eps = cfg.epsilon.value(self.trials)
            active = dyn.active.reshape(1).clone()
            action, q = net.act(obs, eps, dyn.action_mask().reshape(1, 1, 5))
            reward = dyn.step(action.reshape(1, 1))
            self.decisions += 1
            net.update(obs.reshape(1, d), action.reshape(1), reward.reshape(1), dyn.obs.reshape(1, d), dyn.terminated.reshape(1),
                       next_action_mask=dyn.action_mask().reshape(1, 5), active=active, q_values=q.reshape(1, 5))
            if bool(dyn.stats_valid[0]):
                self.successes += int((dyn.outcome[0] == Outcome.SUCCESS).all())
                self.trials += 1
                dyn.reset(dyn.stats_valid.clone())


def bench_navigation(trials: int, backend: str = "auto", dynamics: str = "numba") -> dict:
    """:class:`LeanLoop` for ``trials`` trials, timed from the first reset (numba cache loads included, as the trainer's)."""
    loop = LeanLoop(trials, backend, dynamics)
    t0 = time.perf_counter()  # from the first reset, as the trainer's wall_s (numba cache loads on both sides)
    loop.run(trials=trials)
    wall = time.perf_counter() - t0
    return {"backend": backend, "dynamics": loop.dyn.backend, "trials": trials, "wall_s": round(wall, 2), "decisions": loop.decisions,
            "decisions_per_s": round(loop.decisions / wall), "us_per_decision": round(1e6 * wall / loop.decisions, 1),
            "final_nodes": int(loop.net.num_nodes[0]), "success_rate_all_trials": round(loop.successes / trials, 3)}


def bench_trainer_interleaved(trials: int, chunk: int, backend: str = "auto", dynamics: str = "numba") -> dict:
    """``FalconTrainer.train()`` (what train.py runs) and the lean loop interleaved in one process.

    A trainer callback runs ``chunk`` lean-loop decisions after every ``chunk`` env steps, so
    the two sides alternate every few hundred ms and the machine's drift (up to 30% within a
    minute here) hits both alike. Per chunk: the trainer's thread time between callbacks (its
    steps, the callback call itself, logging and checkpoints) and the lean loop's thread time
    in the callback, per decision; their ratio per chunk, median and the ratio of the totals.
    The trainer runs ``configs/navigation_1agents.yaml`` with :func:`navigation_overrides` and
    no progress bar, as ``bench_trainer``; the lean loop its own field and networks, same seeds.
    """
    import tempfile

    from torchrl_falcon.trainer import load_train_config, make_trainer

    lean = LeanLoop(10**9, backend, dynamics)
    marks: list[tuple[int, int, int, int]] = []  # (thread ns on entry, on exit, trainer decisions, lean decisions)
    last = {"decisions": 0}

    def interleave(trainer) -> None:
        if trainer.decisions - last["decisions"] < chunk:
            return
        t_in = time.thread_time_ns()
        before = lean.decisions
        lean.run(decisions=chunk)
        marks.append((t_in, time.thread_time_ns(), trainer.decisions - last["decisions"], lean.decisions - before))
        last["decisions"] = trainer.decisions

    cfg = load_train_config(NAV_CONFIG, navigation_overrides(trials, backend, dynamics))
    logdir = Path(tempfile.mkdtemp(prefix="bench_interleaved_"))
    try:
        trainer = make_trainer(cfg, logdir / "run", quiet=True, callbacks=[interleave], handle_sigint=False, stream=io.StringIO())
        t0 = time.thread_time_ns()
        trainer.train()
    finally:
        shutil.rmtree(logdir, ignore_errors=True)
    ratios, tr_ns, lean_ns, tr_dec, lean_dec = [], 0, 0, 0, 0
    prev_out = t0
    for t_in, t_out, n_tr, n_lean in marks:
        t, ln = t_in - prev_out, t_out - t_in
        prev_out = t_out
        tr_ns, lean_ns, tr_dec, lean_dec = tr_ns + t, lean_ns + ln, tr_dec + n_tr, lean_dec + n_lean
        ratios.append((t / n_tr) / (ln / n_lean))
    ratios = ratios[1:]  # the first chunk: the trainer's first steps load the numba caches
    return {"backend": backend, "dynamics": dynamics, "trials": trials, "chunk": chunk, "chunks": len(ratios),
            "train_us_per_decision": round(tr_ns / tr_dec / 1e3, 1), "lean_us_per_decision": round(lean_ns / lean_dec / 1e3, 1),
            "ratio_median": round(statistics.median(ratios), 2), "ratio_range": [round(min(ratios), 2), round(max(ratios), 2)],
            "ratio_quartiles": [round(q, 2) for q in statistics.quantiles(ratios, n=4)]}


def bench_navigation_process(trials: int, backend: str, dynamics: str, threads: int) -> dict:
    """:func:`bench_navigation` in a fresh process (what :func:`bench_trainer` pays too: imports, cache loads)."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--lean-child", "--trials", str(trials), "--backends", backend,
           "--dynamics", dynamics, "--threads", str(threads)]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"the lean loop's process failed (exit {proc.returncode}):\n{(proc.stdout + proc.stderr)[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def bench_trainer(trials: int, backend: str = "auto", dynamics: str = "numba") -> dict:
    """``scripts/train.py --config configs/navigation_1agents.yaml --quiet`` with :func:`navigation_overrides`.

    The per-decision cost is the trainer's own training wall time (``wall_s``: every step's
    policy, env, loss, accounting, TensorBoard, images and checkpoints; not the process
    start, the imports nor evaluation) over its decisions, both read from its checkpoint.
    """
    import tempfile

    logdir = Path(tempfile.mkdtemp(prefix="bench_trainer_"))
    cmd = [sys.executable, str(ROOT / "scripts/train.py"), "--config", str(NAV_CONFIG), "--quiet", "--logdir", str(logdir)]
    for o in navigation_overrides(trials, backend, dynamics):
        cmd += ["--set", o]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    out = {"backend": backend, "dynamics": dynamics, "trials": trials, "process_wall_s": round(wall, 1), "returncode": proc.returncode}
    ckpts = sorted(logdir.rglob("checkpoint.pt"))
    if proc.returncode != 0 or not ckpts:
        out["tail"] = (proc.stdout + proc.stderr)[-600:]
        shutil.rmtree(logdir, ignore_errors=True)
        return out
    from torchrl_falcon.checkpoint import load_checkpoint

    state = load_checkpoint(ckpts[-1], map_location="cpu")["trainer"]
    rows = state["rows"]
    out.update({"wall_s": round(state["wall_s"], 2), "decisions": int(state["decisions"]),
                "decisions_per_s": round(state["decisions"] / state["wall_s"]),
                "us_per_decision": round(1e6 * state["wall_s"] / state["decisions"], 1),
                "final_nodes": rows[-1]["nodes"] if rows else None,
                "fast_path_warning": "fast path is off" in proc.stderr})
    shutil.rmtree(logdir, ignore_errors=True)
    return out


# ---------------------------------------------------------------------------- 4. memory
def memory_child(nodes: int) -> None:
    torch.set_num_threads(1)
    net, states = build_falcon(nodes)
    for i in range(5):  # decisions build the caches too
        s = states[i % len(states)].reshape(1, 1, -1)
        a, q = net.act(s, 0.0)
        net.update(s.reshape(1, -1), a.reshape(1), torch.tensor([0.5]), states[(i + 1) % len(states)].reshape(1, -1), torch.tensor([False]), q_values=q.reshape(1, -1))
    bufs = sum(t.numel() * t.element_size() for t in net.buffers())
    cache = net.art._den.numel() * net.art._den.element_size() if net.art._den is not None else 0
    for sc in net._scans:  # the cached state scans: 2 x (J + 1) overlaps
        cache += sum(o.numel() * o.element_size() for o in sc["o_s"])
    fused = net.fast_backend()  # the numba backend's node tables, scan slots and scratch (packed in F and I)
    if fused is not None:
        cache += fused.F.nbytes + fused.I.nbytes + fused.bo_.nbytes
    cap = net.art.capacity
    print(json.dumps({"nodes": nodes, "capacity": cap, "buffer_bytes_per_row": round(bufs / cap, 1), "cache_bytes_per_row": round(cache / cap, 1),
                      "peak_rss_mb": round(peak_rss_kb() / 1024, 1)}))


def peak_rss_kb() -> float:
    """This process's peak RSS. Linux's ru_maxrss also counts the parent's peak before the fork
    (a child of a big benchmark process would report the parent's), /proc's VmHWM does not."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1])
    except OSError:
        pass
    return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def bench_memory(node_counts: list[int]) -> list[dict]:
    out = []
    base = subprocess.run([sys.executable, __file__, "--memory-child", "0"], capture_output=True, text=True, check=True)
    base_rss = json.loads(base.stdout.strip().splitlines()[-1])["peak_rss_mb"]
    for nodes in node_counts:
        proc = subprocess.run([sys.executable, __file__, "--memory-child", str(nodes)], capture_output=True, text=True, check=True)
        row = json.loads(proc.stdout.strip().splitlines()[-1])
        row["rss_over_empty_mb"] = round(row["peak_rss_mb"] - base_rss, 1)
        row["rss_bytes_per_node"] = round(row["rss_over_empty_mb"] * 2**20 / nodes, 1)
        out.append(row)
        print(f"memory nodes={nodes}: {row}", flush=True)
    return out


def plot(after: str, before: str | None, out: str) -> None:
    """Latency against node count (log-log) from the ``--json`` files of this script."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [("this code", json.loads(Path(after).read_text()))]
    if before:
        runs.append(("before (eager, issue-6 start)", json.loads(Path(before).read_text())))
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, res in runs:
        rows = res["latency"]
        backends = [b for b in ("numba", "torch") if f"{b}_us" in rows[0]] or [None]
        for b in backends:
            key = "ours_us" if b is None else f"{b}_us"
            name = label if b is None else f"{label}, {b} backend"
            ax.plot([r["nodes"] for r in rows], [r[key] for r in rows], "o-", label=f"{name} ({res['commit']})")
    rows = runs[0][1]["latency"]
    ax.plot([r["nodes"] for r in rows], [r["naive_us"] for r in rows], "s--", label="naive eager broadcast (same run)")
    ax.plot([1000, 10000], [45, 200], "k*", markersize=12, label="targets (45 us @ 1k, 200 us @ 10k)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("category nodes")
    ax.set_ylabel("median us per decision (act + update)")
    load = runs[0][1].get("load_before")
    ax.set_title(f"TD-FALCON single stream, 1 thread (load {load[0]:.1f} on 2 cores)" if load else "TD-FALCON single stream")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=120)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", nargs="*", default=["latency", "profile", "batched", "navigation", "memory"])
    p.add_argument("--backends", nargs="+", default=["numba", "torch"], choices=["numba", "torch", "auto"],
                   help="TDFalcon backends to time (the first is 'ours' in the plot, navigation and memory)")
    p.add_argument("--nodes", nargs="*", type=int, default=[100, 1000, 10000])
    p.add_argument("--reps", type=int, default=300)
    p.add_argument("--batch-nodes", nargs="*", type=int, default=[1000, 10000])
    p.add_argument("--batches", nargs="*", type=int, default=[64, 1024, 8192])
    p.add_argument("--max-elems", type=float, default=4e9, help="skip batched cases with more queries*nodes*dims")
    p.add_argument("--trials", type=int, default=2000)
    p.add_argument("--trainer", action="store_true",
                   help="navigation: also time scripts/train.py on configs/navigation_1agents.yaml (same overrides) and print "
                        "both per-decision costs and their ratio")
    p.add_argument("--trainer-rounds", type=int, default=1,
                   help="navigation --trainer: alternate the lean loop and train.py this many times; the median ratio")
    p.add_argument("--interleaved", type=int, default=0, metavar="CHUNK",
                   help="navigation --trainer: also run FalconTrainer.train() in this process with the lean loop interleaved "
                        "every CHUNK decisions (thread time; the ratio per chunk is the figure least moved by the machine's drift)")
    p.add_argument("--dynamics", default="numba", choices=["numba", "torch", "auto"],
                   help="navigation: the minefield dynamics backend of both the lean loop and the trainer")
    p.add_argument("--memory-nodes", nargs="*", type=int, default=[10000, 100000])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--no-compile-time", action="store_true", help="skip the numba compile-time subprocesses (35 s)")
    p.add_argument("--json", default=None, help="write the results here")
    p.add_argument("--memory-child", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--baseline", default=None, metavar="DIR",
                   help="with --only baseline: another checkout (e.g. `git worktree add /tmp/main main`) timed next to this one")
    p.add_argument("--rounds", type=int, default=3, help="baseline, and latency with --java: alternating rounds per node count (best kept)")
    p.add_argument("--java", default=None, metavar="DIR",
                   help="latency: also time the Java TD-FALCON with DIR/run.sh (scripts/java_falcon, see its README), "
                        "alternating with ours")
    p.add_argument("--latency-child", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--lean-child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--pkg-root", default=None, help=argparse.SUPPRESS)
    p.add_argument("--plot", nargs="+", metavar=("AFTER_JSON", "BEFORE_JSON"), default=None,
                   help="only draw docs/falcon_latency.png (or --plot-out) from earlier --json files")
    p.add_argument("--plot-out", default=str(ROOT / "docs/falcon_latency.png"))
    a = p.parse_args()
    if a.plot:
        plot(a.plot[0], a.plot[1] if len(a.plot) > 1 else None, a.plot_out)
        return
    if a.memory_child is not None:
        memory_child(a.memory_child)
        return
    torch.set_num_threads(a.threads)
    if a.latency_child is not None:
        latency_child(a.latency_child, a.reps, a.backends[0])
        return
    if a.lean_child:
        print(json.dumps(bench_navigation(a.trials, backend=a.backends[0], dynamics=a.dynamics)), flush=True)
        return
    if a.trainer_rounds < 1:
        p.error(f"--trainer-rounds must be >= 1, got {a.trainer_rounds}")
    if "baseline" in a.only and not a.baseline:
        p.error("--only baseline needs --baseline DIR (a checkout of the version to compare with)")
    try:
        import artlib  # type: ignore[import-not-found]  # noqa: F401

        artlib_on = True
    except ImportError:
        artlib_on = False
        print("artlib not installed: its column is skipped", flush=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    dirty = bool(subprocess.run(["git", "status", "--porcelain", "--", "torchrl_falcon"], cwd=ROOT, capture_output=True, text=True).stdout.strip())
    res: dict = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
                            f"python {platform.python_version()}, threads {a.threads}",
                 "commit": commit + ("+dirty" if dirty else ""), "load_before": os.getloadavg()}
    print(json.dumps({k: res[k] for k in ("machine", "commit", "load_before")}), flush=True)
    if "numba" in a.backends and ("latency" in a.only or "batched" in a.only) and not a.no_compile_time:
        res["numba_one_off"] = numba_compile_s()
    if "latency" in a.only:
        res["latency"] = bench_latency(a.nodes, a.reps, artlib_on, a.backends, a.java, a.rounds)
    if "baseline" in a.only:
        res["baseline"] = bench_baseline(a.nodes, a.reps, a.baseline, a.rounds, a.backends[0], a.threads)
    if "profile" in a.only and "numba" in a.backends:
        res["profile"] = [bench_profile(n, a.reps) for n in a.nodes]
    if "batched" in a.only:
        res["peak_kernel"], res["batched"] = bench_batched(a.batch_nodes, a.batches, a.max_elems, a.backends)
        res["batched_cuda"] = bench_batched_cuda(a.batch_nodes, a.batches)
    if "navigation" in a.only and not a.trainer:
        res["navigation"] = nav = bench_navigation(a.trials, backend=a.backends[0], dynamics=a.dynamics)
        print(f"navigation (lean loop): {nav}", flush=True)
    elif "navigation" in a.only:
        # The lean loop and train.py alternately, --trainer-rounds times, each in a fresh process
        # (both load the numba caches in their timed regions): a ratio per adjacent pair and
        # their median (this machine's speed drifts by up to 30% over a minute).
        ratios = []
        for r in range(a.trainer_rounds):
            res["navigation"] = nav = bench_navigation_process(a.trials, backend=a.backends[0], dynamics=a.dynamics, threads=a.threads)
            print(f"navigation (lean loop): {nav}", flush=True)
            res["trainer"] = tr = bench_trainer(a.trials, backend=a.backends[0], dynamics=a.dynamics)
            print(f"trainer (scripts/train.py): {tr}", flush=True)
            if "us_per_decision" not in tr:
                continue
            ratio = tr["us_per_decision"] / nav["us_per_decision"]
            ratios.append(ratio)
            same = "same decisions" if tr["decisions"] == nav["decisions"] else f"decisions differ ({tr['decisions']} vs {nav['decisions']})"
            print(f"per decision, 1-agent navigation, {a.trials} trials, falcon backend {a.backends[0]}, dynamics backend "
                  f"{nav['dynamics']}: lean loop {nav['us_per_decision']} us, train.py {tr['us_per_decision']} us, "
                  f"ratio {ratio:.2f} (target <= 1.5); {same}; load {os.getloadavg()[0]:.1f}"
                  + (f" (round {r + 1}/{a.trainer_rounds})" if a.trainer_rounds > 1 else ""), flush=True)
        if a.interleaved:
            res["trainer_interleaved"] = inter = bench_trainer_interleaved(a.trials, a.interleaved, backend=a.backends[0], dynamics=a.dynamics)
            print(f"interleaved in one process (FalconTrainer.train with the lean loop every {a.interleaved} decisions, thread time): "
                  f"train {inter['train_us_per_decision']} us, lean {inter['lean_us_per_decision']} us per decision; ratio per chunk "
                  f"median {inter['ratio_median']} (quartiles {inter['ratio_quartiles'][0]}-{inter['ratio_quartiles'][2]}, range "
                  f"{inter['ratio_range'][0]}-{inter['ratio_range'][1]}, {inter['chunks']} chunks; target <= 1.5)", flush=True)
        if ratios:
            res["trainer_ratio"] = round(statistics.median(ratios), 2)
            res["trainer_ratios"] = [round(x, 2) for x in ratios]
            if len(ratios) > 1:
                print(f"train.py / lean loop over {len(ratios)} alternating rounds: median {statistics.median(ratios):.2f} "
                      f"(range {min(ratios):.2f}-{max(ratios):.2f}; target <= 1.5)", flush=True)
    if "memory" in a.only:
        res["memory"] = bench_memory(a.memory_nodes)
    res["load_after"] = os.getloadavg()
    print(json.dumps({"load_after": res["load_after"]}), flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
