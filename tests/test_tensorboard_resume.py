"""Issue 27: TensorBoard shows every block scalar and image once after any interruption, in both readers.

The legacy reader (``event_accumulator``) honours every ``SessionLog.START``; the web UI's
(``plugin_event_accumulator``) takes the first START of a run for its beginning and purges only
from the second on. SummaryWriter writes a START only with ``purge_step`` (on resume), so before
the fix the UI kept the events a resume had logged again: after a SIGKILL during a checkpoint
write every block scalar was doubled, and ``field/trails`` after every SIGKILL resume. Each
scenario here ends at 40 trials and is compared, tag by tag, step by step, in both readers, with
an uninterrupted run of the same config.
"""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import ROOT, tiny_minefield

from torchrl_falcon.trainer import FalconTrainer, load_train_config

# images every 10 trials (field/trails at 11, 21, 31), blocks and checkpoints every 10
OVERRIDES = tiny_minefield("epsilon.decay=0.02", "eval.every=0", trials=40, image_every=10)
READERS = ("legacy", "plugin")


def _cfg(*extra: str):
    return load_train_config(None, [*OVERRIDES, *extra])


def _train(run_dir: Path, *extra: str, **kwargs):
    return FalconTrainer(_cfg(*extra), run_dir, quiet=True, stream=io.StringIO(), **kwargs).train()


def steps(run_dir: Path, reader: str) -> dict[str, list[int]]:
    """``{tag: steps}`` of every scalar and image (plugin reader: every tensor) as ``reader`` shows them."""
    if reader == "legacy":
        from tensorboard.backend.event_processing import event_accumulator as ea

        acc = ea.EventAccumulator(str(run_dir), size_guidance={ea.SCALARS: 0, ea.IMAGES: 0, ea.TENSORS: 0})
        acc.Reload()
        tags = acc.Tags()
        out = {t: [e.step for e in acc.Scalars(t)] for t in tags["scalars"]}
        out.update({t: [e.step for e in acc.Images(t)] for t in tags["images"]})
        out.update({t: [e.step for e in acc.Tensors(t)] for t in tags["tensors"]})
        return out
    from tensorboard.backend.event_processing import plugin_event_accumulator as pea

    acc = pea.EventAccumulator(str(run_dir), size_guidance={pea.TENSORS: 0})
    acc.Reload()
    return {t: [e.step for e in acc.Tensors(t)] for t in acc.Tags()["tensors"]}


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict[str, dict[str, list[int]]]:
    """Both readers' view of an uninterrupted 40-trial run."""
    run_dir = tmp_path_factory.mktemp("tb") / "ref"
    _train(run_dir)
    ref = {r: steps(run_dir, r) for r in READERS}
    for view in ref.values():  # what the scenarios must reproduce, once each
        assert view["train/success_rate"] == [10, 20, 30, 40]
        assert view["field/trails"] == [11, 21, 31]
        assert len(view["hparam/trials"]) == 1
    return ref


def _assert_once(run_dir: Path, reference: dict[str, dict[str, list[int]]]) -> None:
    for reader in READERS:
        got = steps(run_dir, reader)
        assert got == reference[reader], (reader, {t: s for t, s in got.items() if s != reference[reader].get(t)})


def test_plugin_reader_purges_a_plain_resume(tmp_path, reference) -> None:
    """Stopped at 25 (the Ctrl-C path: a checkpoint at 25), resumed to 40."""

    def stop(tr: FalconTrainer) -> None:
        if tr.trials >= 25:
            tr.request_stop("test stop")

    run_dir = tmp_path / "run"
    assert _train(run_dir, callbacks=[stop]).status == "interrupted"
    time.sleep(1.1)  # a new events file name (it carries the second)
    _train(run_dir, resume=True)
    _assert_once(run_dir, reference)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_then_resume_shows_everything_once(tmp_path, reference, sig) -> None:
    def send(tr: FalconTrainer) -> None:
        if tr.trials >= 15 and tr._stop_reason is None:
            tr.logger.experiment.flush()  # the events so far on disk (as after flush_secs)
            os.kill(os.getpid(), sig)

    run_dir = tmp_path / "run"
    assert _train(run_dir, callbacks=[send]).status == "interrupted"
    time.sleep(1.1)
    _train(run_dir, resume=True)
    _assert_once(run_dir, reference)


def test_resuming_a_finished_run_logs_hparams_once(tmp_path, reference) -> None:
    run_dir = tmp_path / "run"
    _train(run_dir)
    time.sleep(1.1)
    _train(run_dir, resume=True)  # nothing left to train: it only logs its hparams again
    _assert_once(run_dir, reference)
    # the hparams plugin's own summaries (only the UI's reader keeps them)
    view = steps(run_dir, "plugin")
    assert len(view["_hparams_/session_start_info"]) == len(view["_hparams_/experiment"]) == 1


def test_run_dir_from_before_the_first_start_event_purges_too(tmp_path, reference, monkeypatch) -> None:
    """A run dir written before runs began with a START (the UI's reader saw none to skip): the
    resume's extra START still purges in the UI's reader."""
    from torch.utils.tensorboard.writer import FileWriter

    real = FileWriter.add_event

    def without_first_start(self, event, *args, **kwargs):
        if event.HasField("session_log") and event.step == 0:
            return None  # what the earlier code wrote: no START at a run's beginning
        return real(self, event, *args, **kwargs)

    def stop(tr: FalconTrainer) -> None:
        if tr.trials >= 25:
            tr.request_stop("test stop")

    run_dir = tmp_path / "run"
    with monkeypatch.context() as m:
        m.setattr(FileWriter, "add_event", without_first_start)
        _train(run_dir, callbacks=[stop])
    assert "train/success_rate" in steps(run_dir, "plugin")
    time.sleep(1.1)
    _train(run_dir, resume=True)
    _assert_once(run_dir, reference)


_KILLED_RUN = r"""
import json, os, signal, sys
import torchrl_falcon.checkpoint as ckpt
from torchrl_falcon.trainer import FalconTrainer, load_train_config

run_dir, overrides, mode = sys.argv[1], json.loads(sys.argv[2]), sys.argv[3]
callbacks = []
if mode == "during":
    # the second checkpoint (at 20) is written to its temporary file; killed before the rename
    ckpt._keep_previous = lambda path: os.kill(os.getpid(), signal.SIGKILL)
else:
    def kill(tr):
        if tr.trials >= 25:
            tr.logger.experiment.flush()  # the events after the checkpoint at 20 on disk, as they may be
            os.kill(os.getpid(), signal.SIGKILL)
    callbacks.append(kill)
FalconTrainer(load_train_config(None, overrides), run_dir, quiet=True, callbacks=callbacks).train()
"""


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["during", "after"])
def test_sigkill_during_or_after_a_checkpoint_write_then_resume(tmp_path, reference, mode) -> None:
    run_dir = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-c", _KILLED_RUN, str(run_dir), json.dumps(OVERRIDES), mode],
                          capture_output=True, text=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    time.sleep(1.1)
    _train(run_dir, resume=True)
    _assert_once(run_dir, reference)
