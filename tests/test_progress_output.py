"""What a run prints (issue 28, item 6): no nan in the progress bar, the block lines or the closing
line, the latest greedy evaluation in the bar, and ``--quiet``'s one line per block and per
evaluation."""

from __future__ import annotations

import io
import re
from pathlib import Path

import pytest
from helpers import tiny_minefield

from torchrl_falcon.trainer import load_train_config, make_trainer, new_run_dir

EVAL = ["eval.every=10", "eval.episodes=4"]
DQN = ["algo=dqn", "agents.shared=true", "collector.kind=torchrl", "dqn.hidden=[8]", "dqn.batch_size=8",
       "dqn.buffer_size=200", "dqn.learning_starts=16", "dqn.eps_anneal=10"]
# CliffWalking has no success threshold (env.success_return unset): success is undefined there
CLIFF = ["env.kind=gym", "env.id=CliffWalking-v1", "run.env_steps=300", "falcon.q_range=[-100,0]",
         "logger.block_trials=2", "eval.every=100", "eval.unit=env_steps", "eval.episodes=1", "env.max_episode_steps=60"]


def run(tmp_path: Path, overrides: list[str], quiet: bool) -> str:
    cfg = load_train_config(None, overrides)
    stream = io.StringIO()
    make_trainer(cfg, new_run_dir(tmp_path / "runs", cfg.run.name), quiet=quiet, stream=stream).train()
    return stream.getvalue()


@pytest.mark.parametrize("learner", ["falcon", "dqn"])
def test_the_progress_bar_shows_the_latest_evaluation_and_no_nan(tmp_path: Path, learner: str) -> None:
    # DQN's first refreshes come before any loss (nan) and it has no nodes (nan): left out, not printed
    text = run(tmp_path, tiny_minefield(*EVAL, *(DQN if learner == "dqn" else [])), quiet=False)
    assert "nan" not in text, text
    shown = re.findall(r"eval=(\d+\.\d)%@(\d+)", text)
    assert shown and int(shown[-1][1]) == 30  # the last evaluation, at the budget
    assert "done: 30 trials" in text and "last block success" in text


def test_quiet_prints_one_line_per_block_and_per_evaluation(tmp_path: Path) -> None:
    lines = run(tmp_path, tiny_minefield(*EVAL, *DQN), quiet=True).splitlines()
    blocks = [ln for ln in lines if ln.startswith("trials ")]
    evals = [ln for ln in lines if ln.startswith("eval at ")]
    assert [ln.split()[1] for ln in blocks] == ["10", "20", "30"]
    assert [ln.split()[2] for ln in evals] == ["10", "20", "30"]
    assert len(lines) == len(blocks) + len(evals) + 1 and lines[-1].startswith("done: 30 trials")
    assert all("nan" not in ln for ln in lines), lines  # DQN: no "nodes nan"


def test_a_gym_run_without_success_ends_with_its_return_not_nan(tmp_path: Path) -> None:
    text = run(tmp_path, ["run.name=cliff", *CLIFF], quiet=True)
    assert "nan" not in text, text
    assert re.search(r"done: \d+ episodes in .*last block return -\d", text), text
