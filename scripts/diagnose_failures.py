"""Why agents fail: a breakdown of the mine hits and collisions of the last trials of a run.

Runs ``--seeds`` independent seeds of a training config (each seed its own field with its own
networks, as ``scripts/research.py``), and for every agent that ends its trial in the last
``--last`` trials records what it sensed just before the failing move:

* mine hits: whether the mine sonar on the ray of the chosen move read "adjacent"
  (``1/2``): then the hit was avoidable from the observation alone;
* collisions: same cell or swap, how far the nearest other active agent was before the move
  (Chebyshev), whether an agent showed on the agent sonar of the chosen ray, on any ray, or
  on none (then no reactive policy on these sensors could have seen it coming), and the
  range to the target.

Prints one JSON object. Example (docs/results.md, section 4)::

    python scripts/diagnose_failures.py --config configs/tuned_navigation_4agents.yaml --seeds 4 --trials 500
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from dataclasses import asdict, replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchrl_falcon.envs.dynamics import MinefieldConfig, MinefieldDynamics, Outcome
from torchrl_falcon.td_falcon import TDFalcon
from torchrl_falcon.trainer import complement_mask, load_train_config

ADJACENT = 0.5  # sonar 1/(1+d) at d = 1


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", required=True)
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--trials", type=int, default=500)
    p.add_argument("--last", type=int, default=100, help="trials at the end whose failures are analysed")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    cfg = load_train_config(a.config, a.overrides)
    if cfg.algo != "falcon":
        p.error("needs algo: falcon")
    torch.manual_seed(cfg.run.seed)
    env_cfg = MinefieldConfig(**asdict(replace(cfg.env, num_envs=a.seeds, seed=cfg.run.seed, record_trails=False)))
    dyn = MinefieldDynamics(env_cfg)
    dyn.reset()
    n, d, seeds = env_cfg.n_agents, env_cfg.obs_dim, a.seeds
    parts = env_cfg.observation_parts
    mine_sl, agent_sl = parts["mine_sonar"], parts.get("agent_sonar")
    nets = seeds * n  # agent slots, flat
    shared = cfg.agents.shared
    n_net, batch = (seeds, n) if shared else (nets, 1)
    net = TDFalcon(d, 5, cfg.falcon, n_networks=n_net, seed=cfg.run.seed,
                   state_complement_mask=complement_mask(cfg, env_cfg), device=env_cfg.device)
    done = [0] * seeds
    c: collections.Counter = collections.Counter()
    ranges: collections.Counter = collections.Counter()
    while min(done) < a.trials:
        obs = dyn.obs.reshape(n_net, batch, d)
        active = dyn.active.reshape(n_net, batch).clone()
        eps = torch.tensor([cfg.epsilon.value(t) for t in done]).repeat_interleave(n).reshape(n_net, batch)
        action, q = net.act(obs, eps, dyn.action_mask().reshape(n_net, batch, 5))
        pos0 = dyn.pos.clone()
        reward = dyn.step(action.reshape(seeds, n))
        pos1, out = dyn.pos, dyn.outcome.reshape(nets)
        ended_now = (active.reshape(nets) & ~dyn.active.reshape(nets)).nonzero().flatten().tolist()
        for k in ended_now:
            b, i = divmod(k, n)
            if not a.trials - a.last <= done[b] < a.trials:  # outside the window, or this seed is finished
                continue
            o, act, x = int(out[k]), int(action.reshape(nets)[k]), obs.reshape(nets, d)[k]
            c[Outcome(o).name] += 1
            if o == Outcome.MINE:
                c["mine: chosen ray read adjacent"] += int(abs(float(x[mine_sl][act]) - ADJACENT) < 1e-6)
            elif o == Outcome.COLLISION:
                same = any(torch.equal(pos1[b, i], pos1[b, j]) for j in range(n) if j != i)
                c["collision: same cell" if same else "collision: swap"] += 1
                was_active = active.reshape(seeds, n)[b]
                dists = [int((pos0[b, i] - pos0[b, j]).abs().max()) for j in range(n) if j != i and bool(was_active[j])]
                near = min(dists) if dists else -1
                c[f"collision: nearest agent {near} cell(s) away before the move"] += 1
                if agent_sl is not None:
                    sonar = x[agent_sl]
                    if float(sonar[act]) > 0:
                        c["collision: an agent on the chosen ray"] += 1
                    elif bool((sonar > 0).any()):
                        c["collision: agents seen, none on the chosen ray"] += 1
                    else:
                        c["collision: no agent on any ray"] += 1
                ranges[round(float(x[parts["target_range"]][0]), 2)] += 1
        terminated = dyn.terminated.reshape(n_net, batch)
        if not cfg.td.bootstrap_on_truncation:
            terminated = terminated | dyn.truncated.reshape(n_net, batch)
        next_obs, next_mask = dyn.obs.reshape(n_net, batch, d), dyn.action_mask().reshape(n_net, batch, 5)
        if batch == 1:
            net.update(obs[:, 0], action[:, 0], reward.reshape(n_net), next_obs[:, 0], terminated[:, 0],
                       next_action_mask=next_mask[:, 0], active=active[:, 0], q_values=q[:, 0])
        else:  # a shared network learns its agents' transitions one after another
            net.update_sequence(obs, action, reward.reshape(n_net, batch), next_obs, terminated,
                                next_action_mask=next_mask, active=active)
        ended = dyn.stats_valid.clone()
        for b in ended.nonzero().flatten().tolist():
            done[b] = min(a.trials, done[b] + 1)
        dyn.reset(ended)
    agents_ended = sum(v for k, v in c.items() if k in Outcome.__members__)
    result = {
        "config": a.config, "overrides": a.overrides, "seeds": seeds, "trials": a.trials, "last": a.last,
        "agent_trials": agents_ended,
        "counts": dict(sorted(c.items())),
        "collision_target_range": {str(k): v for k, v in sorted(ranges.items())},
    }
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
