#!/usr/bin/env python
"""Train TD-FALCON (or the TorchRL DQN baseline, ``algo: dqn``) on the minefield.

    python scripts/train.py --config configs/quick.yaml [--set key.sub=value ...]
                            [--logdir DIR] [--resume RUN_DIR] [--quiet] [--describe]

The config is validated before anything runs (unknown keys with a suggestion, wrong types,
out-of-range values: exit status 2). Output: ``<logdir>/<run.name>/<timestamp>/`` with
``config.yaml``, ``metrics.csv``, TensorBoard event files and ``checkpoints/``.
``--resume RUN_DIR`` continues that run from its checkpoint with its saved ``config.yaml``
(``--set`` still applies, e.g. ``--set run.trials=4000`` to train longer). Ctrl-C saves a
checkpoint and exits with status 130. See ``docs/training.md``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

# Run from a checkout without installing: make the repository root importable.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchrl_falcon.checkpoint import CheckpointError
from torchrl_falcon.config import ConfigError, describe
from torchrl_falcon.train_config import TrainConfig

EXIT_OK, EXIT_ERROR, EXIT_CONFIG, EXIT_INTERRUPTED = 0, 1, 2, 130


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, help="YAML config (see configs/ and docs/training.md)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set falcon.rho=[0.5,0.2,0.5] (repeatable)")
    p.add_argument("--logdir", help="root of the run directories (default: run.logdir, 'runs')")
    p.add_argument("--resume", type=Path, metavar="RUN_DIR", help="continue the run in RUN_DIR from its checkpoint")
    p.add_argument("--quiet", action="store_true", help="no progress bar; one log line per 100-trial block")
    p.add_argument("--describe", action="store_true", help="print every config key with type, default and range, then exit")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.describe:
        print(describe(TrainConfig))
        return EXIT_OK

    from torchrl_falcon.trainer import load_train_config, make_trainer, new_run_dir

    try:
        if args.resume is not None:
            if args.config is not None:
                raise ConfigError(f"--resume uses {args.resume / 'config.yaml'}; do not pass --config with it")
            saved = args.resume / "config.yaml"
            if not saved.is_file():
                raise ConfigError(f"--resume {args.resume}: no config.yaml there (not a run directory)")
            cfg = load_train_config(saved, args.overrides)
        else:
            if args.config is None:
                raise ConfigError("no config given: pass --config configs/quick.yaml (or --resume RUN_DIR)")
            cfg = load_train_config(args.config, args.overrides)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_CONFIG

    try:
        if args.resume is not None:
            trainer = make_trainer(cfg, args.resume, resume=True, quiet=args.quiet)
            if args.overrides:
                from torchrl_falcon.config import save_config

                save_config(cfg, args.resume / "config.yaml")
        else:
            run_dir = new_run_dir(args.logdir or cfg.run.logdir, cfg.run.name)
            print(f"run dir: {run_dir}", file=sys.stderr)
            trainer = make_trainer(cfg, run_dir, quiet=args.quiet)
        result = trainer.train()
    except CheckpointError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    return EXIT_OK if result.status == "completed" else EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
