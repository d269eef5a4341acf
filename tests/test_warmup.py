"""``python -m torchrl_falcon.warmup`` (the set-up step) compiles what a run then uses: after it, a
training run through scripts/train.py compiles nothing (no numba cache index is written)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import ROOT

from torchrl_falcon import kernels


def _indexes(cache: Path) -> dict[str, float]:
    return {str(p): p.stat().st_mtime for p in cache.rglob("*.nbi")}


@pytest.mark.slow  # a cold compile of every kernel: 1-3 min
@pytest.mark.skipif(not kernels.NUMBA_AVAILABLE, reason="numba not installed")
def test_after_the_warmup_a_training_run_compiles_nothing(tmp_path: Path) -> None:
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache")}
    env.pop("NUMBA_CACHE_DIR", None)
    warm = subprocess.run([sys.executable, "-m", "torchrl_falcon.warmup"], env=env, capture_output=True, text=True,
                          timeout=900, cwd=ROOT)
    assert warm.returncode == 0, warm.stderr
    assert "numba kernels ready" in warm.stderr.splitlines()[-1]
    before = _indexes(tmp_path / "cache")
    assert before  # the warm-up filled the cache
    for cfg, extra in (("configs/quick.yaml", []), ("configs/tuned_navigation_2agents.yaml", []),
                       ("configs/tuned_pursuit_1agents.yaml", ["env.move_order=simultaneous"])):
        args = ["--config", cfg, "--logdir", str(tmp_path / "runs"), "--quiet", "--set", "run.trials=12",
                "--set", "eval.every=6", "--set", "eval.episodes=2"]
        for o in extra:
            args += ["--set", o]
        run = subprocess.run([sys.executable, "scripts/train.py", *args], env=env, capture_output=True, text=True,
                             timeout=600, cwd=ROOT)
        assert run.returncode == 0, run.stderr
        assert "compiling" not in run.stderr, run.stderr  # the first-compile notice stays silent
    assert _indexes(tmp_path / "cache") == before  # nothing compiled, nothing re-cached
