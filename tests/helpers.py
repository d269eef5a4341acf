"""Helpers shared by the training-run tests (tiny configs, scripts loaded by path, CSV rows).

Imported as ``from helpers import ...``: pytest puts ``tests/`` on ``sys.path`` (no ``__init__.py``).
"""

from __future__ import annotations

import csv
import importlib.util
import sys
from pathlib import Path
from types import ModuleType

from torchrl_falcon.train_config import TrainConfig
from torchrl_falcon.trainer import TIMING_COLUMNS, FalconTrainer, TrainResult, load_train_config

ROOT = Path(__file__).resolve().parents[1]

#: The tiny minefield (2 fields of 2 agents on an 8x8 grid, 3 mines, 8 steps) without the
#: run length, image or checkpoint cadence, which the test files choose (see :func:`tiny_minefield`).
TINY_FIELD = [
    "env.num_envs=2",
    "env.n_agents=2",
    "env.grid_size=8",
    "env.n_mines=3",
    "env.max_steps=8",
]


def tiny_minefield(*extra: str, name: str = "tiny", trials: int = 30, image_every: int = 10) -> list[str]:
    """Overrides for a tiny run: ``name``, ``trials``, the tiny field, blocks of 10 trials,
    an image every ``image_every`` trials (0: none), a checkpoint every 10 trials, then ``extra``."""
    return [
        f"run.name={name}",
        f"run.trials={trials}",
        *TINY_FIELD,
        "logger.block_trials=10",
        f"logger.image_every_trials={image_every}",
        "checkpoint.every_trials=10",
        *extra,
    ]


def load_script(module_name: str, script: str = "train.py") -> ModuleType:
    """``scripts/<script>`` imported as ``module_name`` (registered in ``sys.modules``, where
    dataclasses look their module up)."""
    spec = importlib.util.spec_from_file_location(module_name, ROOT / "scripts" / script)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = mod
    spec.loader.exec_module(mod)
    return mod


def read_rows(path: Path) -> list[dict[str, str]]:
    """A CSV file's rows as dicts."""
    with path.open() as f:
        return list(csv.DictReader(f))


def strip_timing(rows: list[dict[str, str]], drop: tuple[str, ...] = TIMING_COLUMNS) -> list[dict[str, str]]:
    """``rows`` without the wall-clock columns (``drop``), which differ between equal runs."""
    return [{k: v for k, v in r.items() if k not in drop} for r in rows]


#: A learning-curve run's quiet outputs: no TensorBoard, no images, no checkpoints.
QUIET_RUN = ("logger.tensorboard=false", "logger.image_every_trials=0", "checkpoint.every_trials=0")


def train_curve(config: Path, trials: int, run_dir: Path) -> tuple[TrainConfig, TrainResult]:
    """``(cfg, result)`` of ``config`` trained ``trials`` trials quietly through ``FalconTrainer``
    (scripts/train.py's path); the run must complete every trial. ``result.rows``: one per block."""
    cfg = load_train_config(config, [f"run.trials={trials}", *QUIET_RUN])
    result = FalconTrainer(cfg, run_dir, quiet=True, handle_sigint=False).train()
    assert result.status == "completed" and result.trials == trials
    return cfg, result

