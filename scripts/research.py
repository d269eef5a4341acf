"""Fast parameter studies: many seeds of TD-FALCON on the minefield in one process.

Each seed is its own field (``num_envs = seeds``) with its own networks (one per agent),
so ``--seeds 5`` costs little more than one run: the networks are independent and stepped
together by the vectorized FusionART. Prints success / normalized step per block of trials.

    python scripts/research.py --agents 1 --seeds 5 --trials 1000 \
        --falcon rho=[0.9,0.2,0.5] reward_learning=overwrite
"""

from __future__ import annotations

import argparse
import json
import time

import torch
import yaml

from torchrl_falcon import EpsilonConfig, TDFalcon, TDFalconConfig
from torchrl_falcon.envs.dynamics import MinefieldConfig, MinefieldDynamics, Outcome


def parse_kv(items: list[str]) -> dict:
    out = {}
    for item in items:
        key, _, value = item.partition("=")
        out[key] = yaml.safe_load(value)
    return out


def run(
    agents: int,
    seeds: int,
    trials: int,
    task: str,
    falcon: dict,
    eps: dict,
    block: int,
    bootstrap_truncated: bool,
    complement_parts: list[str] | None,
    env_kw: dict,
    seed0: int,
    quiet: bool = False,
) -> dict:
    torch.manual_seed(seed0)
    env_cfg = MinefieldConfig(num_envs=seeds, n_agents=agents, task=task, seed=seed0, record_trails=False, **env_kw)
    dyn = MinefieldDynamics(env_cfg)
    dyn.reset()
    d = env_cfg.obs_dim
    mask_c = None
    if complement_parts is not None:
        mask_c = [False] * d
        for name, sl in env_cfg.observation_parts.items():
            if name in complement_parts:
                for i in range(sl.start, sl.stop):
                    mask_c[i] = True
    cfg = TDFalconConfig(**falcon)
    n = seeds * agents
    net = TDFalcon(d, 5, cfg, n_networks=n, seed=seed0, state_complement_mask=mask_c)
    sched = EpsilonConfig(**eps)
    done_trials = torch.zeros(seeds, dtype=torch.long)
    succ = [[] for _ in range(seeds)]
    nstep = [[] for _ in range(seeds)]
    outcomes = [[] for _ in range(seeds)]
    t0 = time.time()
    decisions = 0
    while int(done_trials.min()) < trials:
        obs = dyn.obs.reshape(n, 1, d)
        mask = dyn.action_mask().reshape(n, 1, 5)
        active = dyn.active.reshape(n).clone()
        epsilon = torch.tensor([sched.value(int(t)) for t in done_trials]).repeat_interleave(agents).unsqueeze(1)
        action, q = net.act(obs, epsilon, mask)
        reward = dyn.step(action.reshape(seeds, agents))
        decisions += int(active.sum())
        nobs = dyn.obs.reshape(n, d)
        term = dyn.terminated.reshape(n)
        if not bootstrap_truncated:
            term = term | dyn.truncated.reshape(n)
        net.update(
            obs.reshape(n, d), action.reshape(n), reward.reshape(n), nobs, term,
            next_action_mask=dyn.action_mask().reshape(n, 5), active=active, q_values=q.reshape(n, 5),
        )
        ended = dyn.stats_valid.clone()
        if bool(ended.any()):
            for b in ended.nonzero().flatten().tolist():
                if int(done_trials[b]) >= trials:
                    continue
                out = dyn.outcome[b]
                outcomes[b].extend(out.tolist())
                if task == "navigation":
                    s = float((out == Outcome.SUCCESS).float().mean())
                else:
                    s = float((out == Outcome.SUCCESS).any())
                succ[b].append(s)
                ok = out == Outcome.SUCCESS
                if bool(ok.any()):
                    ns = (dyn.steps[b][ok].float() / dyn.start_dist[b][ok].float().clamp_min(1)).mean()
                    nstep[b].append(float(ns))
                done_trials[b] += 1
            dyn.reset(ended)
    wall = time.time() - t0
    blocks = trials // block
    res = {"success": [], "success_min": [], "nodes": net.num_nodes.reshape(seeds, agents).float().mean(1).tolist()}
    per_seed = torch.tensor([s[: blocks * block] for s in succ]).reshape(seeds, blocks, block).mean(-1)
    res["success"] = per_seed.mean(0).mul(100).round().tolist()
    res["success_min"] = per_seed.min(0).values.mul(100).round().tolist()
    res["per_seed_last"] = per_seed[:, -1].mul(100).round().tolist()
    last = torch.tensor([o[-block * agents :] for o in outcomes]).flatten()
    res["last_block_outcomes"] = {k.name: round(float((last == k.value).float().mean()) * 100, 1) for k in Outcome if k.value}
    res["normalized_step_last"] = sum(sum(x[-100:]) / max(1, len(x[-100:])) for x in nstep) / seeds
    res["wall_s"] = round(wall, 1)
    res["decisions_per_s"] = round(decisions / wall)
    if not quiet:
        print(json.dumps(res))
    return res


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agents", type=int, default=1)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--trials", type=int, default=1000)
    p.add_argument("--task", default="navigation")
    p.add_argument("--block", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--falcon", nargs="*", default=[], help="TDFalconConfig key=value")
    p.add_argument("--eps", nargs="*", default=[], help="EpsilonConfig key=value")
    p.add_argument("--env", nargs="*", default=[], help="MinefieldConfig key=value")
    p.add_argument("--no-bootstrap-truncated", action="store_true")
    p.add_argument("--complement", default=None, help="comma list of observation parts to complement-code")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    run(
        a.agents, a.seeds, a.trials, a.task, parse_kv(a.falcon), parse_kv(a.eps), a.block,
        not a.no_bootstrap_truncated, a.complement.split(",") if a.complement else None, parse_kv(a.env), a.seed,
    )


if __name__ == "__main__":
    main()
