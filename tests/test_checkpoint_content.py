"""Issue 27: checkpoints with a valid digest but inconsistent content are refused before use.

Each case re-saves a real checkpoint with :func:`save_checkpoint` (so its digest is valid) after
one edit, then resumes it through ``scripts/train.py --resume``: exit status 3, one line naming
the entry, and the run directory byte for byte as it was (no tmp file, provenance.json not
appended, metrics.csv untouched). Before the fix these were tracebacks (exit 1) after
provenance.json had grown, or, for ``trials = 10**9``, a run "done" with a billion trials.
"""

from __future__ import annotations

import io
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import ROOT, load_script, tiny_minefield

from torchrl_falcon.checkpoint import load_checkpoint, save_checkpoint
from torchrl_falcon.run_guard import EXIT_CHECKPOINT, LOCK_NAME
from torchrl_falcon.trainer import CHECKPOINT_NAME, FalconTrainer, load_train_config

train_script = load_script("train_script_content")
TINY = tiny_minefield("epsilon.decay=0.02", trials=20, image_every=0)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A finished tiny run (rows at 10 and 20, checkpoint at 20)."""
    run_dir = tmp_path_factory.mktemp("content") / "run"
    FalconTrainer(load_train_config(None, TINY), run_dir, quiet=True, stream=io.StringIO()).train()
    return run_dir


def _snapshot(run_dir: Path) -> dict[str, bytes]:
    """Every file's bytes; the lock file only by name (taking the lock writes the taker's pid)."""
    return {
        str(p.relative_to(run_dir)): (b"" if p.name == LOCK_NAME else p.read_bytes())
        for p in sorted(run_dir.rglob("*"))
        if p.is_file()
    }


def _edited(trained: Path, tmp_path: Path, edit: Callable[[dict], None]) -> Path:
    run_dir = tmp_path / "run"
    shutil.copytree(trained, run_dir)
    path = run_dir / CHECKPOINT_NAME
    data = load_checkpoint(path)
    edit(data)
    save_checkpoint(data, path, keep_previous=False)  # a valid digest over the edited content
    return run_dir


def _set(*keys: str, value) -> Callable[[dict], None]:
    def edit(data: dict) -> None:
        node = data
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value(node[keys[-1]]) if callable(value) else value

    return edit


def _del(*keys: str) -> Callable[[dict], None]:
    def edit(data: dict) -> None:
        node = data
        for k in keys[:-1]:
            node = node[k]
        del node[keys[-1]]

    return edit


def _last_row_trials(data: dict) -> None:
    data["trainer"]["rows"][-1]["trials"] = 5


def _first_carrier_entry_reshaped(data: dict) -> None:
    carrier = data["collector"]["carrier"]
    key = next(iter(carrier))
    carrier[key] = torch.zeros(3, 7)


def _policy_nodes_resized(data: dict) -> None:
    key = next(k for k in data["policy"] if k.endswith("num_nodes"))
    data["policy"][key] = torch.zeros(5, dtype=data["policy"][key].dtype)


CASES = {
    # the fault campaign's findings
    "negative trials": (_set("trainer", "trials", value=-5), "trainer.trials is -5; expected an int >= 0"),
    "rows without columns": (_set("trainer", "rows", value=[{"foo": 1}]), "trainer.rows[0] lacks the columns"),
    "truncated torch rng": (_set("rng", "torch", value=lambda s: s[:100].clone()), "rng.torch is torch.uint8 [100]"),
    "a billion trials": (_set("trainer", "trials", value=10**9), "trainer.trials is 1000000000, more than the run.trials 20"),
    # more of what the resume indexes
    "trials past the rows": (_set("trainer", "trials", value=19), "trainer.trials is 19, fewer than the last metrics row's"),
    "trials not the rows + block": (_set("trainer", "block", "trials", value=3), "the open block holds 3 trials"),
    "rows out of order": (_last_row_trials, "trainer.rows[1].trials is 5, not after the previous row's"),
    "trials a float": (_set("trainer", "trials", value=20.0), "trainer.trials is 20.0; expected an int"),
    "env steps before a row": (_set("trainer", "env_steps", value=1), "more than trainer.env_steps 1"),
    "nan wall time": (_set("trainer", "wall_s", value=float("nan")), "trainer.wall_s is nan; expected a finite number"),
    "row value a string": (_set("trainer", "rows", value=lambda rows: [{**rows[0], "success": "high"}]),
                           "trainer.rows[0].success is 'high'; expected a number"),
    "unknown block field": (_set("trainer", "block", value={"trials": 0, "bogus": 1}), "trainer.block has unknown fields ['bogus']"),
    "image_due not a bool": (_set("trainer", "image_due", value="yes"), "trainer.image_due is 'yes'; expected a bool"),
    "no rows entry": (_del("trainer", "rows"), "trainer lacks the entry 'rows'"),
    "negative next checkpoint": (_set("trainer", "next_checkpoint_trial", value=-1), "trainer.next_checkpoint_trial is -1"),
    "eval rows without columns": (_set("trainer", "eval_rows", value=[{"trials": 10}]), "trainer.eval_rows[0] lacks the columns"),
    "torch rng of another dtype": (_set("rng", "torch", value=lambda s: s.to(torch.int64)), "rng.torch is torch.int64"),
    "python rng too short": (_set("rng", "python", value=(3, (1, 2, 3), None)), "rng.python is not a valid random.getstate()"),
    "numpy rng too short": (_set("rng", "numpy", value=("MT19937", np.zeros(3, np.uint32), 0, 0, 0.0)),
                            "rng.numpy is not a valid numpy.random.get_state()"),
    "no numpy rng": (_del("rng", "numpy"), "rng lacks the 'numpy' state"),
    "collector frames negative": (_set("collector", "frames", value=-1), "collector.frames is -1"),
    "collector carrier not a dict": (_set("collector", "carrier", value=[1, 2]), "collector.carrier is a list; expected a dict"),
    "policy not a dict": (_set("policy", value=[1]), "policy is a list; expected a dict"),
    "config not a dict": (_set("config", value="yes"), "config is 'yes'; expected a dict"),
    # what the modules' own load_state_dict refuse (their messages, on one line)
    "carrier tensor of another shape": (_first_carrier_entry_reshaped, "the env state does not fit this config"),
    "env positions of another shape": (_set("collector", "env", "pos", value=torch.zeros(1, 1, dtype=torch.long)),
                                       "the env state does not fit this config"),
    "networks of another size": (_policy_nodes_resized, "the networks do not fit this config"),
}


def assert_resume_refused(run_dir: Path, capsys, expected: str) -> None:
    """``--resume`` of ``run_dir`` exits 3 with one line naming ``expected``, the run dir unchanged."""
    before = _snapshot(run_dir)
    capsys.readouterr()
    rc = train_script.main(["--resume", str(run_dir), "--quiet"])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == EXIT_CHECKPOINT, err
    assert len(lines) == 1 and lines[0].startswith(f"error: checkpoint {run_dir / CHECKPOINT_NAME}: "), err
    assert expected in lines[0], err
    assert _snapshot(run_dir) == before  # no .metrics.csv.tmp, provenance.json not appended, metrics.csv as it was


@pytest.mark.parametrize("case", list(CASES))
def test_inconsistent_checkpoint_is_refused_with_one_line_and_nothing_changed(trained, tmp_path, capsys, case) -> None:
    edit, expected = CASES[case]
    assert_resume_refused(_edited(trained, tmp_path, edit), capsys, expected)


def test_sound_checkpoint_still_resumes(trained, tmp_path, capsys) -> None:
    """The check refuses only what is wrong: the unedited re-saved checkpoint resumes to 30 trials."""
    run_dir = _edited(trained, tmp_path, lambda data: None)
    assert train_script.main(["--resume", str(run_dir), "--quiet", "--set", "run.trials=30"]) == 0
    assert load_checkpoint(run_dir / CHECKPOINT_NAME)["trainer"]["trials"] == 30


@pytest.mark.slow  # a fresh interpreter (torch, numba cache): ~5-10 s; the in-process case above runs in `make test`
def test_a_billion_trials_through_the_train_script_process(trained, tmp_path) -> None:
    """The reported case end to end in its own process: exit 3, one line on stderr, the run dir unchanged."""
    run_dir = _edited(trained, tmp_path, _set("trainer", "trials", value=10**9))
    before = _snapshot(run_dir)
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "train.py"), "--resume", str(run_dir), "--quiet"],
        capture_output=True, text=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=300,
    )
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == EXIT_CHECKPOINT, proc.stderr
    assert len(lines) == 1 and "trainer.trials is 1000000000" in lines[0], proc.stderr
    assert "done:" not in proc.stdout + proc.stderr
    assert _snapshot(run_dir) == before


@pytest.fixture(scope="module")
def trained_seeds(tmp_path_factory) -> Path:
    """A finished batched-seeds run (run.seeds = 2): per-seed counters, blocks and rows."""
    run_dir = tmp_path_factory.mktemp("content_seeds") / "run"
    FalconTrainer(load_train_config(None, [*TINY, "run.seeds=2", "env.num_envs=1"]), run_dir, quiet=True, stream=io.StringIO()).train()
    return run_dir


def _seed_block_trials(data: dict) -> None:
    data["trainer"]["seed_blocks"][1]["trials"] = 4


SEED_CASES = {
    "one seed count for two seeds": (_set("trainer", "seed_trials", value=lambda v: v[:1]),
                                     "trainer.seed_trials has 1 entries; expected 2 (one per seed)"),
    "trials not the slowest seed's": (_set("trainer", "trials", value=5), "trainer.trials is 5, but the slowest seed has 20"),
    "a seed's rows and block disagree": (_seed_block_trials, "trainer.seed_trials[1] is 20, but the last row is at 20 and the open block holds 4"),
    "a row of a third seed": (_set("trainer", "rows", value=lambda rows: [*rows[:-1], {**rows[-1], "seed": 2}]),
                              "trainer.rows[3].seed is 2; expected 0..1"),
}


@pytest.mark.parametrize("case", list(SEED_CASES))
def test_inconsistent_batched_seeds_checkpoint_is_refused(trained_seeds, tmp_path, capsys, case) -> None:
    edit, expected = SEED_CASES[case]
    assert_resume_refused(_edited(trained_seeds, tmp_path, edit), capsys, expected)


DQN = [
    "algo=dqn", "agents.shared=true", "collector.kind=torchrl", "dqn.hidden=[8]", "dqn.batch_size=8",
    "dqn.buffer_size=200", "dqn.learning_starts=16", "dqn.eps_anneal=10",
]


@pytest.fixture(scope="module")
def trained_dqn(tmp_path_factory) -> Path:
    """A finished DQN run: its ``dqn`` entry (optimizer, counters, replay buffer)."""
    from torchrl_falcon.trainer import make_trainer

    run_dir = tmp_path_factory.mktemp("content_dqn") / "run"
    make_trainer(load_train_config(None, [*TINY, *DQN]), run_dir, quiet=True, stream=io.StringIO()).train()
    return run_dir


DQN_CASES = {
    "negative updates": (_set("dqn", "counters", "updates", value=-1), "dqn.counters.updates is -1; expected an int >= 0"),
    "no counters": (_del("dqn", "counters"), "dqn lacks the entry 'counters'"),
    "infinite update credit": (_set("dqn", "counters", "update_credit", value=float("inf")),
                               "dqn.counters.update_credit is inf; expected a finite number"),
    "buffer length a string": (_set("dqn", "buffer", "len", value="many"), "dqn.buffer.len is 'many'; expected an int"),
}


@pytest.mark.parametrize("case", list(DQN_CASES))
def test_inconsistent_dqn_checkpoint_is_refused(trained_dqn, tmp_path, capsys, case) -> None:
    edit, expected = DQN_CASES[case]
    assert_resume_refused(_edited(trained_dqn, tmp_path, edit), capsys, expected)
