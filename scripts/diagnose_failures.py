"""Why agents fail: a breakdown of the mine hits and collisions of the last trials of a run.

Runs ``--seeds`` independent seeds of a training config through ``FalconTrainer`` with
``run.seeds`` (each seed its own field with its own networks, as ``scripts/research.py``):
a collector ``pre_reset_hook`` sees each step before the finished fields are reset, and a
trainer callback keeps the positions the next step starts from. For every agent that ends its trial in the last
``--last`` trials records what it sensed just before the failing move:

* mine hits: whether the mine sonar on the ray of the chosen move read "adjacent"
  (``1/2``): then the hit was avoidable from the observation alone;
* collisions: same cell or swap, how far the nearest other active agent was before the move
  (Chebyshev), whether an agent showed on the agent sonar of the chosen ray, on any ray, or
  on none (then no reactive policy on these sensors could have seen it coming), and the
  range to the target.

With ``env.move_order: sequential`` only the movers are analysed (the agent a mover runs
into did not choose a move; it is not counted); every such collision is then a move onto an
adjacent agent's cell. Prints one JSON object. Example (docs/results.md, section 4)::

    python scripts/diagnose_failures.py --config configs/tuned_navigation_4agents.yaml --seeds 4 --trials 500
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchrl_falcon.envs.dynamics import Outcome
from torchrl_falcon.trainer import FalconTrainer, load_train_config, train_seeds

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
    n = cfg.env.n_agents
    parts = cfg.env.observation_parts  # the layout does not depend on num_envs
    mine_sl, agent_sl = parts["mine_sonar"], parts.get("agent_sonar")
    c: collections.Counter = collections.Counter()
    ranges: collections.Counter = collections.Counter()

    trainer_ref: list[FalconTrainer] = []
    pos_before: list[torch.Tensor] = []

    def on_step(env, step_td) -> None:
        """After the env step, before the finished fields are reset (collector pre_reset_hook)."""
        dyn = env.dynamics
        done_trials = trainer_ref[0].trials_per_seed  # counted before this step
        obs = step_td.get(("agents", "observation")).reshape(-1, dyn.obs.shape[-1])
        action = step_td.get(("agents", "action")).reshape(-1)
        active = step_td.get(("agents", "mask")).reshape(-1).bool()  # active before the step
        out, pos1, pos0 = dyn.outcome.reshape(-1), dyn.pos, pos_before[0]
        for k in (active & ~dyn.active.reshape(-1)).nonzero().flatten().tolist():
            b, i = divmod(k, n)
            if not a.trials - a.last <= done_trials[b] < a.trials:  # outside the window, or this seed is finished
                continue
            o, act, x = int(out[k]), int(action[k]), obs[k]
            c[Outcome(o).name] += 1
            if o == Outcome.MINE:
                c["mine: chosen ray read adjacent"] += int(abs(float(x[mine_sl][act]) - ADJACENT) < 1e-6)
            elif o == Outcome.COLLISION:
                same = any(torch.equal(pos1[b, i], pos1[b, j]) for j in range(n) if j != i)
                c["collision: same cell" if same else "collision: swap"] += 1
                was_active = active.reshape(-1, n)[b]
                dists = [int((pos0[b, i] - pos0[b, j]).abs().max()) for j in range(n) if j != i and bool(was_active[j])]
                c[f"collision: nearest agent {min(dists) if dists else -1} cell(s) away before the move"] += 1
                if agent_sl is not None:
                    sonar = x[agent_sl]
                    if float(sonar[act]) > 0:
                        c["collision: an agent on the chosen ray"] += 1
                    elif bool((sonar > 0).any()):
                        c["collision: agents seen, none on the chosen ray"] += 1
                    else:
                        c["collision: no agent on any ray"] += 1
                ranges[round(float(x[parts["target_range"]][0]), 2)] += 1

    def setup(trainer: FalconTrainer) -> None:
        trainer_ref.append(trainer)
        collector, hook = trainer.collector, trainer.collector.pre_reset_hook
        collector.carrier  # the first reset: the positions the first step starts from  # noqa: B018
        pos_before.append(trainer.env.dynamics.pos.clone())

        def chained(env, step_td) -> None:
            if hook is not None:
                hook(env, step_td)
            on_step(env, step_td)

        collector.pre_reset_hook = chained

    def after_step(trainer: FalconTrainer) -> None:  # the fields are reset: where the next step starts
        pos_before[0] = trainer.env.dynamics.pos.clone()

    runs = train_seeds(cfg, a.seeds, trials=a.trials, setup=setup, callbacks=[after_step])
    agents_ended = sum(v for k, v in c.items() if k in Outcome.__members__)
    result = {
        "config": a.config, "overrides": a.overrides, "seeds": a.seeds, "trials": a.trials, "last": a.last,
        "agent_trials": agents_ended,
        "success_last_block": round(float(runs.block_means()[:, -1].mean()), 4),
        "counts": dict(sorted(c.items())),
        "collision_target_range": {str(k): v for k, v in sorted(ranges.items())},
    }
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
