#!/usr/bin/env python
"""Train TD-FALCON (or the TorchRL DQN baseline, ``algo: dqn``) on the minefield.

    python scripts/train.py --config configs/quick.yaml [--set key.sub=value ...]
                            [--logdir DIR] [--resume RUN_DIR] [--quiet] [--describe]

The config is validated before anything is written (unknown keys with a suggestion, wrong
types, out-of-range values, cross-key combinations: exit status 2). Output:
``<logdir>/<run.name>/<timestamp>/`` with ``config.yaml``, ``metrics.csv``, TensorBoard event
files and ``checkpoints/``. ``--resume RUN_DIR`` continues that run from its checkpoint with
its saved ``config.yaml`` (``--set`` of run.trials, run.threads, ... still applies, e.g.
``--set run.trials=4000`` to train longer). Ctrl-C or SIGTERM saves a checkpoint and exits
with status 130.

Exit status: 0 done, 1 internal error (a bug: traceback), 2 config error, 3 unusable
checkpoint, 4 I/O error (read-only, disk full, a path that is a file), 5 the run directory is
in use by another process, 6 the networks reached falcon.max_nodes with capacity_policy
error (checkpoint saved), 130 interrupted (checkpoint saved). See docs/training.md,
"Reliability".
"""

from __future__ import annotations

import argparse
import gc
import sys
from pathlib import Path

# Start-up of the script (a fresh process): the imports build ~0.6 M objects (torch, tensordict,
# TorchRL), and the cyclic collector re-scans all of them each time the heap grows by a quarter:
# ~8 full collections, ~1 s of a 4-6 s tiny run on 2 cores. So it is off until the trainer has
# imported, then the start-up objects are frozen (later collections skip them: modules, classes,
# functions, never garbage; the ~10 k unreachable ones among them, ~1 MB, stay) and it is back
# on (_end_startup). Only as a script: main() called from another program leaves its gc alone.
_GC_PAUSED = __name__ == "__main__" and gc.isenabled()
if _GC_PAUSED:
    gc.disable()

# Run from a checkout without installing: make the repository root importable.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchrl_falcon.checkpoint import CheckpointError  # noqa: E402  (after the gc pause)
from torchrl_falcon.config import ConfigError, describe, load_config  # noqa: E402  (after the gc pause)
from torchrl_falcon.fusion_art import CapacityError  # noqa: E402  (after the gc pause)
from torchrl_falcon.run_guard import (  # noqa: E402
    EXIT_CAPACITY,
    EXIT_CHECKPOINT,
    EXIT_CONFIG,
    EXIT_DATA,
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    EXIT_IO,
    EXIT_LOCKED,
    EXIT_OK,
    RunLockedError,
    check_train_config,
    io_error_message,
)
from torchrl_falcon.train_config import TrainConfig  # noqa: E402  (after the gc pause)
from torchrl_falcon.validation import OutOfRangeError  # noqa: E402  (after the gc pause)

EXIT_ERROR = EXIT_INTERNAL  # the name before distinct codes existed
__all__ = ["EXIT_CAPACITY", "EXIT_CHECKPOINT", "EXIT_CONFIG", "EXIT_DATA", "EXIT_INTERNAL", "EXIT_INTERRUPTED", "EXIT_IO", "EXIT_LOCKED", "EXIT_OK", "main"]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, help="YAML config (see configs/ and docs/training.md)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set falcon.rho=[0.5,0.2,0.5] (repeatable)")
    p.add_argument("--logdir", help="root of the run directories (default: run.logdir, 'runs')")
    p.add_argument("--resume", type=Path, metavar="RUN_DIR", help="continue the run in RUN_DIR from its checkpoint")
    p.add_argument("--quiet", action="store_true", help="no progress bar: one line per block of logger.block_trials trials, one per greedy evaluation and a closing line")
    p.add_argument("--describe", action="store_true", help="print every config key with type, default and range, then exit")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Run scripts/train.py; returns the exit status (see the module docstring)."""
    try:
        return _main(argv)
    except SystemExit:
        raise
    except BaseException:  # a bug: show it, with its own exit status
        import traceback

        traceback.print_exc()
        print("error: internal error (the traceback above); please report it", file=sys.stderr)
        return EXIT_INTERNAL


def _main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.describe:
        print(describe(TrainConfig))
        return EXIT_OK

    try:
        if args.resume is not None:
            if args.config is not None:
                raise ConfigError(f"--resume uses {args.resume / 'config.yaml'}; do not pass --config with it")
            saved = args.resume / "config.yaml"
            if not saved.is_file():
                raise ConfigError(f"--resume {args.resume}: no config.yaml there (not a run directory)")
            cfg = load_config(TrainConfig, saved, args.overrides)
        else:
            if args.config is None:
                raise ConfigError("no config given: pass --config configs/quick.yaml (or --resume RUN_DIR)")
            cfg = load_config(TrainConfig, args.config, args.overrides)
        _end_startup()
        check_train_config(cfg)  # cross-key combinations and bounds: before any file is written
        logdir = Path(args.logdir or cfg.run.logdir)
        if args.resume is None and logdir.exists() and not logdir.is_dir():
            raise ConfigError(f"--logdir {logdir} is a file, not a directory; pass a directory")
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_CONFIG

    # The trainer (TorchRL: ~1.5 s of imports) only once the config loaded: a mistyped key, a
    # wrong type or a missing --config exits 2 without it (load_config(TrainConfig, ...) is
    # trainer.load_train_config); _end_startup has imported it.
    from torchrl_falcon.trainer import make_trainer, new_run_dir

    trainer = None
    try:
        if args.resume is not None:
            trainer = make_trainer(cfg, args.resume, resume=True, quiet=args.quiet)
            if args.overrides:
                from torchrl_falcon.config import save_config

                save_config(cfg, args.resume / "config.yaml")
        else:
            run_dir = new_run_dir(logdir, cfg.run.name)
            print(f"run dir: {run_dir}", file=sys.stderr)
            trainer = make_trainer(cfg, run_dir, quiet=args.quiet)
        result = trainer.train()
    except CapacityError as exc:  # falcon.max_nodes reached: the trainer saved a checkpoint first
        saved = trainer is not None and cfg.checkpoint.enabled
        where = f" at trial {trainer.trials}; the networks so far are in {trainer.checkpoint_path}" if saved else ""
        print(f"error: {_first_line(exc)} (falcon.max_nodes={cfg.falcon.max_nodes}, falcon.capacity_policy='error')"
              f"{where}; start a new run with a larger falcon.max_nodes (it cannot change at --resume)", file=sys.stderr)
        return EXIT_CAPACITY
    except OutOfRangeError as exc:  # the env's data, not the code: one line naming what to change
        print(f"error: the env produced a value this config does not cover: {_first_line(exc)}; the run dir keeps "
              "what was written before that step (the last periodic checkpoint included)", file=sys.stderr)
        return EXIT_DATA
    except CheckpointError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_CHECKPOINT
    except RunLockedError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_LOCKED
    except OSError as exc:
        print(f"error: {io_error_message(exc)}", file=sys.stderr)
        return EXIT_IO
    except KeyboardInterrupt:  # a second Ctrl-C/SIGTERM before the stop was reached
        print("error: interrupted again before the checkpoint could be written; the last periodic "
              "checkpoint (if any) is kept: continue with --resume", file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_OK if result.status == "completed" else EXIT_INTERRUPTED


def _end_startup() -> None:
    """Import the trainer; as a script, then freeze the start-up objects and turn gc back on (see _GC_PAUSED)."""
    global _GC_PAUSED
    import torchrl_falcon.trainer  # noqa: F401  (TorchRL, ~1.5 s: only once the config has loaded)

    if _GC_PAUSED:
        gc.freeze()
        gc.enable()
        _GC_PAUSED = False


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


if __name__ == "__main__":
    sys.exit(main())
