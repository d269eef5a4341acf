"""Issue 13: what a careful user broke. One test (or group) per finding.

TensorBoard after resume, silent checkpoint corruption (digest, config mismatch, tampered
norms), config values that passed and produced garbage or hung, signals (SIGTERM, a second
Ctrl-C during the save), stale temporary files, the per-run lock, racing run directories, I/O
errors and the exit codes of scripts/train.py.
"""

from __future__ import annotations

import errno
import os
import random
import shutil
import signal
import subprocess
import sys
import threading
import time
import zipfile
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import ROOT, load_script, tiny_minefield

from torchrl_falcon import run_guard
from torchrl_falcon import trainer as trainer_mod
from torchrl_falcon.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from torchrl_falcon.config import ConfigError, dump_yaml, load_config, load_yaml
from torchrl_falcon.run_guard import CheckpointMismatchError, RunLock, check_train_config
from torchrl_falcon.trainer import CHECKPOINT_NAME, FalconTrainer, load_train_config, new_run_dir

TINY = tiny_minefield("epsilon.decay=0.02", trials=20, image_every=0)
train_script = load_script("train_script_rel")


def tiny_cfg(*extra: str):
    return load_train_config(None, [*TINY, *extra])


def tiny_yaml(tmp_path: Path, *extra: str) -> Path:
    """TINY as a config file (for scripts/train.py)."""
    data: dict = {}
    for item in [*TINY, *extra]:
        key, value = item.split("=", 1)
        *sections, leaf = key.split(".")
        node = data
        for s in sections:
            node = node.setdefault(s, {})
        node[leaf] = load_yaml(value)
    path = tmp_path / "tiny.yaml"
    path.write_text(dump_yaml(data))
    return path


def train_tiny(run_dir: Path, *extra: str, **kwargs) -> FalconTrainer:
    tr = FalconTrainer(tiny_cfg(*extra), run_dir, quiet=True, stream=sys.stdout, **kwargs)
    tr.train()
    return tr


# ============================================================================== TensorBoard


def _scalar_steps(run_dir: Path, tag: str) -> list[int]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return [e.step for e in acc.Scalars(tag)]


def test_tensorboard_keeps_every_block_exactly_once_after_resume(tmp_path: Path) -> None:
    """Train 20 trials, resume to 30 (and to 40): every block's scalar is there, once.

    Before the fix resume purged step T (the checkpoint's trial), so block 20 vanished.
    """
    run_dir = tmp_path / "tb"
    train_tiny(run_dir)
    assert _scalar_steps(run_dir, "train/success_rate") == [10, 20]
    for total in (30, 40):
        time.sleep(1.1)  # a new events file name (it carries the second)
        train_tiny(run_dir, f"run.trials={total}", resume=True)
    assert _scalar_steps(run_dir, "train/success_rate") == [10, 20, 30, 40]
    assert _scalar_steps(run_dir, "policy/epsilon") == [10, 20, 30, 40]


def test_tensorboard_resume_after_interrupt_drops_only_later_events(tmp_path: Path) -> None:
    """An interrupt at trial 15 keeps block 10; the resumed run writes 20 once."""

    def stop(tr: FalconTrainer) -> None:
        if tr.trials >= 15:
            tr.request_stop("test stop")

    run_dir = tmp_path / "tb"
    FalconTrainer(tiny_cfg(), run_dir, quiet=True, stream=sys.stdout, callbacks=[stop]).train()
    time.sleep(1.1)
    train_tiny(run_dir, resume=True)
    assert _scalar_steps(run_dir, "train/success_rate") == [10, 20]


# ============================================================================== corruption


def _same(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, (dict, OrderedDict)):
        return type(a) is type(b) and list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and a != a:
        return isinstance(b, float) and b != b
    return type(a) is type(b) and a == b


@pytest.fixture(scope="module")
def real_checkpoint(tmp_path_factory) -> tuple[bytes, dict]:
    """A real training checkpoint (env tables, FALCON weights, RNG states) and its content."""
    run_dir = tmp_path_factory.mktemp("ckpt") / "run"
    train_tiny(run_dir)
    path = run_dir / CHECKPOINT_NAME
    return path.read_bytes(), load_checkpoint(path)


def _flip_campaign(tmp_path: Path, raw: bytes, content: dict, flips: int, seed: int) -> tuple[int, int]:
    rng = random.Random(seed)
    path = tmp_path / "flipped.pt"
    refused = same = 0
    for _ in range(flips):
        buf = bytearray(raw)
        i = rng.randrange(len(buf))
        buf[i] = (buf[i] + rng.randrange(1, 256)) % 256  # a different byte value
        path.write_bytes(bytes(buf))
        try:
            out = load_checkpoint(path)
        except CheckpointError:
            refused += 1
            continue
        # loaded without error: then it must be exactly what was saved
        assert _same(out, content), f"flip at byte {i} of {len(buf)} changed the loaded content silently"
        same += 1
    return refused, same


def test_single_byte_flips_changing_content_are_all_refused(tmp_path: Path, real_checkpoint) -> None:
    raw, content = real_checkpoint
    refused, same = _flip_campaign(tmp_path, raw, content, flips=60, seed=0)
    # Every flip is refused or leaves the content exactly as saved (checked in _flip_campaign); the
    # share refused only says most bytes are content (49/60 with the layout of this checkout).
    assert refused + same == 60 and refused >= 45


@pytest.mark.slow
def test_single_byte_flip_campaign_300(tmp_path: Path, real_checkpoint) -> None:
    raw, content = real_checkpoint
    refused, same = _flip_campaign(tmp_path, raw, content, flips=300, seed=1)
    assert refused + same == 300 and refused >= 250


def test_inverted_bytes_in_every_tensor_record_are_refused(tmp_path: Path, real_checkpoint) -> None:
    """64 inverted bytes (the sonar table holding -4294967155 of the report) in each data record."""
    raw, _ = real_checkpoint
    path = tmp_path / "inverted.pt"
    src = tmp_path / "src.pt"
    src.write_bytes(raw)
    with zipfile.ZipFile(src) as z:
        records = [(i.header_offset, i.file_size, i.filename) for i in z.infolist() if "/data/" in i.filename]
    assert len(records) > 5
    for offset, size, name in records:
        if size < 8:
            continue
        header = raw[offset : offset + 30]
        start = offset + 30 + int.from_bytes(header[26:28], "little") + int.from_bytes(header[28:30], "little")
        n = min(64, size)
        buf = bytearray(raw)
        buf[start : start + n] = bytes(255 - b for b in buf[start : start + n])
        path.write_bytes(bytes(buf))
        with pytest.raises(CheckpointError, match="does not match its digest"):
            load_checkpoint(path)
        assert name  # (named for the failure message)


def test_checkpoint_of_another_seed_is_refused_naming_the_keys(tmp_path: Path) -> None:
    a, b = tmp_path / "seed1", tmp_path / "seed0"
    train_tiny(a, "run.seed=1")
    train_tiny(b, "run.seed=0")
    shutil.copy(a / CHECKPOINT_NAME, b / CHECKPOINT_NAME)
    with pytest.raises(CheckpointMismatchError) as info:
        FalconTrainer(tiny_cfg("run.seed=0", "run.trials=30"), b, resume=True, quiet=True)
    msg = str(info.value)
    assert "run.seed: checkpoint 1, run 0" in msg and "run.trials" not in msg.split("Only")[0]
    assert "Only run.trials, run.threads" in msg
    # through scripts/train.py: the unusable-checkpoint exit status
    assert train_script.main(["--resume", str(b), "--quiet"]) == train_script.EXIT_CHECKPOINT


def test_resume_may_change_only_the_documented_keys(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    train_tiny(run_dir)
    # run.trials, run.threads and checkpoint.every_trials may change ...
    train_tiny(run_dir, "run.trials=30", "run.threads=2", "checkpoint.every_trials=5", resume=True)
    # ... a learning parameter may not
    with pytest.raises(CheckpointMismatchError, match=r"falcon\.rho: checkpoint \[0\.5, 0\.2, 0\.5\], run \[0\.6, 0\.2, 0\.5\]"):
        FalconTrainer(tiny_cfg("run.trials=40", "falcon.rho=[0.6,0.2,0.5]"), run_dir, resume=True, quiet=True)


def test_tampered_template_norms_are_refused(tmp_path: Path) -> None:
    """A re-saved (valid digest) checkpoint whose cached |w_j^k| disagree with the templates."""
    run_dir = tmp_path / "run"
    train_tiny(run_dir)
    path = run_dir / CHECKPOINT_NAME
    data = load_checkpoint(path)
    keys = [k for k in data["policy"] if k.endswith("weight_norm")]
    assert keys
    data["policy"][keys[0]][0, 0, 0] += 0.5
    save_checkpoint(data, path, keep_previous=False)
    with pytest.raises(CheckpointError, match=r"weight_norm\[0, 0, 0\] = .* but the template .* sums to"):
        FalconTrainer(tiny_cfg(), run_dir, resume=True, quiet=True)


# ============================================================================== config values


@pytest.mark.parametrize(
    ("overrides", "expected"),
    [
        (["falcon.alpha=[.inf,1,1]"], "falcon.alpha[0]: value inf is not a finite number"),
        (["dqn.lr=.inf"], "dqn.lr: value inf is not a finite number"),
        (["dqn.updates_per_step=.inf"], "dqn.updates_per_step: value inf is not a finite number"),
        (["epsilon.decay=.nan"], "epsilon.decay: value nan is not a finite number"),
        (["run.seed=1e30"], "run.seed: expected int, got float"),
        (["run.seed=1000000000000000000000000000000"], "run.seed: value 1000000000000000000000000000000 is too large"),
        (["run.seed=4294967295"], "run.seed: value 4294967295 is out of range; allowed: 0 <= value <= 4294967294"),
        (["env.num_envs=1000000000000"], "env.num_envs: value 1000000000000 is out of range; allowed: 1 <= value <= 1048576"),
        (["env.grid_size=100000"], "env.grid_size: value 100000 is out of range; allowed: 2 <= value <= 16384"),
        (["env.grid_size=16384"], "env.num_envs * env.grid_size**2 = 536870912 cells is too large"),
        (["run.threads=1000000000"], "run.threads: value 1000000000 is out of range; allowed: 1 <= value <= 1024"),
        (["run.device=banana"], "run.device: invalid value 'banana'"),
        (["falcon.td_rule=sarsa", "collector.kind=torchrl"], "collector.kind='torchrl' cannot provide the next action"),
        (["falcon.state_groups=[1,2]"], "falcon.state_groups [1, 2] sum to 3, but the observation"),
    ],
)
def test_bad_values_are_config_errors_before_any_file(tmp_path: Path, capsys, overrides, expected) -> None:
    logdir = tmp_path / "logs"
    args = ["--config", str(tiny_yaml(tmp_path)), "--logdir", str(logdir), "--quiet"]
    for o in overrides:
        args += ["--set", o]
    assert train_script.main(args) == train_script.EXIT_CONFIG
    err = capsys.readouterr().err
    assert expected in err and "Traceback" not in err
    assert not logdir.exists()  # nothing written


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device exists here")
def test_unavailable_device_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match=r"run\.device: 'cuda' is not available on this machine"):
        check_train_config(tiny_cfg("run.device=cuda"))


def test_dry_build_reports_what_the_networks_refuse(monkeypatch) -> None:
    """A combination only the builders know about is still reported before any file."""

    def refuse(*args, **kwargs):
        raise ValueError("made-up combination refused by FalconPolicy.build")

    monkeypatch.setattr(trainer_mod, "make_policy", refuse)
    with pytest.raises(ConfigError, match="config cannot be built: made-up combination"):
        check_train_config(tiny_cfg())


def test_yaml_alias_bomb_is_refused(tmp_path: Path) -> None:
    bomb = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{c}: &{c} [{', '.join([f'*{p}'] * 9)}]\n" for p, c in zip("abcdefgh", "bcdefghi", strict=True)
    )
    assert len(bomb) < 400
    path = tmp_path / "bomb.yaml"
    path.write_text(bomb)
    with pytest.raises(ConfigError, match=r"found YAML anchor &a: anchors and aliases are not allowed"):
        load_train_config(path)
    with pytest.raises(ConfigError, match="found YAML alias"):
        load_train_config(None, ["falcon.rho=*x"])
    # and a config whose lists are one object is written without anchors (it reads back)
    shared = [0.5, 0.2, 0.5]
    assert "&" not in dump_yaml({"a": shared, "b": shared})


def test_unknown_section_suggests_sections_only() -> None:
    with pytest.raises(ConfigError) as info:
        load_train_config(None, ["foo.bar=1"])
    msg = str(info.value)
    assert "epsilon.floor" not in msg and "did you mean" not in msg
    assert "unknown key 'foo'; valid keys: algo, run, env, falcon" in msg
    with pytest.raises(ConfigError, match="unknown key 'falcn'; did you mean 'falcon'"):
        load_train_config(None, ["falcn.rho=[0.5,0.2,0.5]"])


def test_non_finite_floats_are_refused_everywhere() -> None:
    from dataclasses import dataclass, field

    @dataclass
    class Schema:
        weights: dict[str, float] = field(default_factory=dict)
        pair: tuple[float, float] = (0.0, 0.0)
        free: float = field(default=0.0, metadata={"allow_nonfinite": True})

    with pytest.raises(ConfigError) as info:
        load_config(Schema, None, ["weights.x=-.inf", "pair=[1, .nan]"])
    assert info.value.errors == [
        "weights.x: value -inf is not a finite number; allowed: finite floats",
        "pair[1]: value nan is not a finite number; allowed: finite floats",
    ]
    assert load_config(Schema, None, ["free=.inf"]).free == float("inf")


# ============================================================================== signals


def test_sigterm_stops_with_a_checkpoint_like_ctrl_c(tmp_path: Path) -> None:
    def term(tr: FalconTrainer) -> None:
        if tr.env_steps == 15:
            signal.raise_signal(signal.SIGTERM)

    before = signal.getsignal(signal.SIGTERM)
    run_dir = tmp_path / "term"
    out = FalconTrainer(tiny_cfg(), run_dir, quiet=True, callbacks=[term], stream=sys.stdout).train()
    assert out.status == "interrupted" and signal.getsignal(signal.SIGTERM) is before
    again = FalconTrainer(tiny_cfg(), run_dir, resume=True, quiet=True)
    assert again.env_steps == 15


def test_second_ctrl_c_during_the_interrupt_save_waits_for_it(tmp_path: Path, monkeypatch) -> None:
    """The save runs to the end and the run exits cleanly (was: KeyboardInterrupt, exit 1)."""
    calls = []

    def slow_save(obj, path, **kw):
        calls.append(path)
        if len(calls) == 1:  # the interrupt's save: the user presses Ctrl-C again
            signal.raise_signal(signal.SIGINT)
            signal.raise_signal(signal.SIGTERM)
        return save_checkpoint(obj, path, **kw)

    def first(tr: FalconTrainer) -> None:
        if tr.env_steps == 12:
            signal.raise_signal(signal.SIGINT)

    monkeypatch.setattr(trainer_mod, "save_checkpoint", slow_save)
    run_dir = tmp_path / "twice"
    tr = FalconTrainer(tiny_cfg("run.trials=200", "checkpoint.every_trials=0"), run_dir, quiet=True,
                       callbacks=[first], stream=sys.stdout)
    assert tr.train().status == "interrupted"
    assert len(calls) == 1 and tr.env_steps == 12
    assert load_checkpoint(run_dir / CHECKPOINT_NAME)["trainer"]["env_steps"] == 12


def test_a_signal_during_a_periodic_save_stops_after_it(tmp_path: Path, monkeypatch) -> None:
    calls = []

    def save(obj, path, **kw):
        calls.append(obj["trainer"]["env_steps"])
        if len(calls) == 1:
            signal.raise_signal(signal.SIGTERM)
        return save_checkpoint(obj, path, **kw)

    monkeypatch.setattr(trainer_mod, "save_checkpoint", save)
    tr = FalconTrainer(tiny_cfg("run.trials=200"), tmp_path / "p", quiet=True, stream=sys.stdout)
    assert tr.train().status == "interrupted"
    assert len(calls) == 2 and calls[1] == calls[0]  # stopped right after the deferred signal


def test_second_signal_outside_a_save_gives_up_and_train_script_exits_130(capsys, monkeypatch, tmp_path) -> None:
    reasons: list[str] = []
    guard = run_guard.StopSignals(reasons.append, lambda: bool(reasons))
    try:
        signal.raise_signal(signal.SIGTERM)  # first: ask to stop
        assert reasons == ["interrupted (SIGTERM)"]
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)  # second, not during a save: give up
    finally:
        guard.restore()

    class GivesUp:
        def train(self):
            raise KeyboardInterrupt

    monkeypatch.setattr(trainer_mod, "make_trainer", lambda *a, **k: GivesUp())
    args = ["--config", str(tiny_yaml(tmp_path)), "--logdir", str(tmp_path / "logs"), "--quiet"]
    assert train_script.main(args) == train_script.EXIT_INTERRUPTED
    err = capsys.readouterr().err
    assert "interrupted again before the checkpoint could be written" in err and "Traceback" not in err


def test_sigterm_to_train_script_exits_130_with_checkpoint(tmp_path: Path) -> None:
    """A real process: SIGTERM (timeout, docker stop, Slurm) -> checkpoint, exit status 130."""
    cfg = tiny_yaml(tmp_path, "run.trials=100000", "checkpoint.every_trials=0")
    logdir = tmp_path / "logs"
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "scripts" / "train.py"), "--config", str(cfg), "--logdir", str(logdir), "--quiet"],
        stderr=subprocess.PIPE, text=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    try:
        deadline = time.monotonic() + 120
        metrics = None
        while time.monotonic() < deadline:
            found = list(logdir.glob("tiny/*/metrics.csv"))
            if found and len(found[0].read_text().splitlines()) > 1:  # in the loop: a block logged
                metrics = found[0]
                break
            assert proc.poll() is None, proc.stderr.read()
            time.sleep(0.2)
        assert metrics is not None, "training did not start"
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == run_guard.EXIT_INTERRUPTED, err
    assert "interrupted (SIGTERM)" in err and "Traceback" not in err
    assert load_checkpoint(metrics.parent / CHECKPOINT_NAME)["trainer"]["trials"] > 0


# ============================================================================== files


def test_stale_tmp_files_are_removed_on_resume(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    train_tiny(run_dir)
    stale = [
        run_dir / "checkpoints" / ".checkpoint.pt.abc123.tmp",
        run_dir / "checkpoints" / ".checkpoint.pt.prev.4242.tmp",
        run_dir / ".metrics.csv.tmp",
    ]
    for p in stale:
        p.write_bytes(b"half a checkpoint")
    keep = run_dir / "checkpoints" / "notes.txt"
    keep.write_text("mine")
    train_tiny(run_dir, "run.trials=30", resume=True)
    assert not any(p.exists() for p in stale) and keep.exists()


def _hold_lock(run_dir: Path) -> subprocess.Popen:
    """Another process holding the run's lock (plain flock: no torch import, fast)."""
    code = (
        "import fcntl, os, sys; f = open(sys.argv[1], 'a+'); fcntl.flock(f, fcntl.LOCK_EX); "
        "f.seek(0); f.truncate(); f.write(str(os.getpid())); f.flush(); print('locked', flush=True); sys.stdin.read()"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(run_dir / run_guard.LOCK_NAME)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    return proc


def test_second_process_on_a_run_dir_is_refused(tmp_path: Path, capsys) -> None:
    run_dir = tmp_path / "run"
    train_tiny(run_dir)
    rows = (run_dir / "metrics.csv").read_text()
    holder = _hold_lock(run_dir)
    try:
        code = train_script.main(["--resume", str(run_dir), "--set", "run.trials=30", "--quiet"])
        assert code == train_script.EXIT_LOCKED
        err = capsys.readouterr().err
        assert f"is in use by another training process (pid {holder.pid})" in err
        assert (run_dir / "metrics.csv").read_text() == rows  # untouched
    finally:
        holder.communicate("")
    # the holder's exit released the lock (as a SIGKILL would): the resume runs now
    assert train_script.main(["--resume", str(run_dir), "--set", "run.trials=30", "--quiet"]) == train_script.EXIT_OK


def test_lock_is_released_after_training(tmp_path: Path) -> None:
    import fcntl

    run_dir = tmp_path / "run"
    train_tiny(run_dir)
    with (run_dir / run_guard.LOCK_NAME).open("a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)  # would raise BlockingIOError if still held
    with RunLock(run_dir), RunLock(run_dir):  # re-entrant within one process
        pass


def test_new_run_dir_is_atomic_under_concurrency(tmp_path: Path) -> None:
    """1,600 concurrent calls for the same name: all succeed with distinct directories."""
    with ThreadPoolExecutor(16) as pool:
        dirs = list(pool.map(lambda _: new_run_dir(tmp_path, "same"), range(1600)))
    assert len(set(dirs)) == 1600 and all(d.is_dir() for d in dirs)


def test_disk_full_is_a_one_line_io_error(tmp_path: Path, capsys, monkeypatch) -> None:
    def full(obj, path, **kw):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(trainer_mod, "save_checkpoint", full)
    args = ["--config", str(tiny_yaml(tmp_path)), "--logdir", str(tmp_path / "logs"), "--quiet"]
    assert train_script.main(args) == train_script.EXIT_IO
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("error: cannot write or read ") and "checkpoint.pt: No space left on device; free disk space" in err


@pytest.mark.skipif(not Path("/sys").is_dir(), reason="needs a read-only /sys (Linux)")
def test_unwritable_logdir_and_logdir_file_are_clear_errors(tmp_path: Path, capsys) -> None:
    cfg = str(tiny_yaml(tmp_path))
    assert train_script.main(["--config", cfg, "--logdir", "/sys/torchrl_falcon_test", "--quiet"]) == train_script.EXIT_IO
    err = capsys.readouterr().err
    assert "error: cannot write or read /sys/torchrl_falcon_test" in err and "Traceback" not in err
    a_file = tmp_path / "file"
    a_file.write_text("x")
    assert train_script.main(["--config", cfg, "--logdir", str(a_file), "--quiet"]) == train_script.EXIT_CONFIG
    assert f"--logdir {a_file} is a file, not a directory" in capsys.readouterr().err


def test_exit_codes_are_distinct_and_internal_errors_are_1(tmp_path: Path, capsys, monkeypatch) -> None:
    codes = [train_script.EXIT_OK, train_script.EXIT_INTERNAL, train_script.EXIT_CONFIG, train_script.EXIT_CHECKPOINT,
             train_script.EXIT_IO, train_script.EXIT_LOCKED, train_script.EXIT_INTERRUPTED]
    assert len(set(codes)) == len(codes) and train_script.EXIT_INTERRUPTED == 130

    def bug(*args, **kwargs):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(trainer_mod, "make_trainer", bug)
    args = ["--config", str(tiny_yaml(tmp_path)), "--logdir", str(tmp_path / "logs"), "--quiet"]
    assert train_script.main(args) == train_script.EXIT_INTERNAL
    err = capsys.readouterr().err
    assert "ZeroDivisionError: a bug" in err and "internal error" in err


def test_run_lock_is_shared_by_the_threads_of_one_process(tmp_path: Path) -> None:
    """RunLock is per process: threads of one process share it (documented)."""
    run_dir = tmp_path / "r"
    errors = []

    def take() -> None:
        try:
            with RunLock(run_dir):
                time.sleep(0.01)
        except Exception as exc:  # pragma: no cover - would be the failure
            errors.append(exc)

    threads = [threading.Thread(target=take) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
