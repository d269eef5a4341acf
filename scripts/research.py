"""Fast parameter studies: many seeds of one training config in one process.

Each seed is its own field with its own networks: ``FalconTrainer`` with ``run.seeds``
(``torchrl_falcon.trainer.train_seeds``, the path of ``scripts/train.py``), so ``--seeds 5``
costs little more than one run. Prints one JSON line: success per block (mean and min over
seeds), nodes, normalized step and the agents' outcome shares of the last block (mean over seeds).

    python scripts/research.py --config configs/navigation_1agents.yaml --seeds 4 --trials 500
    python scripts/research.py --config configs/tuned_navigation_2agents.yaml --set falcon.rho=[0.9,0.2,0.8]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchrl_falcon.trainer import load_train_config, train_seeds


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/navigation_1agents.yaml")
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--trials", type=int, default=None)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    cfg = load_train_config(a.config, a.overrides)
    runs = train_seeds(cfg, a.seeds, trials=a.trials)
    succ = runs.block_means() * 100

    def last(col: str) -> float:
        return round(100 * float(runs.block_means(col)[:, -1].mean()), 1)
    print(
        json.dumps(
            {
                "config": a.config,
                "overrides": a.overrides,
                "success": succ.nanmean(0).round().tolist(),
                "success_min": succ.min(0).values.round().tolist(),
                "nodes": [round(n) for n in runs.nodes],
                "normalized_step_last": round(float(runs.block_means("normalized_step")[:, -1].nanmean()), 3),
                "last_block_outcomes": {"MINE": last("hit_mine"), "COLLISION": last("collision"), "TIMEOUT": last("timeout")},
                "wall_s": round(runs.wall_s, 1),
                "decisions_per_s": round(runs.decisions / runs.wall_s),
            }
        )
    )


if __name__ == "__main__":
    main()
