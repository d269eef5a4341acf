"""Every config value bounded, config files read with limits (issue 27, config part).

Each value below was accepted by the config layer and then broke the run later (an allocator
or overflow traceback, often after the run directory existed, or a loop Ctrl-C could not
stop). Now each is refused before any file is written: exit 2, one line naming the key, the
value and the bound. The subprocess runs (``scripts/train.py``) are where a hang, a blocking
read or the memory of the process matter; they run under a timeout and an address-space limit.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import resource
import subprocess
import sys
import textwrap
import threading
import typing
from pathlib import Path

import pytest
from helpers import ROOT, load_script, tiny_minefield

from torchrl_falcon import config as config_mod
from torchrl_falcon import run_guard
from torchrl_falcon.config import ConfigError, describe, load_config
from torchrl_falcon.run_guard import check_train_config
from torchrl_falcon.train_config import TrainConfig
from torchrl_falcon.trainer import load_train_config

train_script = load_script("train_script_bounds")

#: config.MAX_FILE_BYTES and config.MAX_DEPTH, written out: the tests must fail on the code before them by what it does
MAX_FILE_BYTES = 1 << 20
MAX_DEPTH = 32

#: Address-space limit of the subprocess runs: a regression that reads /dev/zero or allocates
#: 1e15 elements ends in a MemoryError there instead of filling the shared machine.
_AS_LIMIT = 12 * 2**30


def _limit_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (_AS_LIMIT, _AS_LIMIT))


def run_train(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """``scripts/train.py ARGS`` in a subprocess (``--quiet``), under a timeout and a memory limit."""
    return subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "train.py"), *args, "--quiet"],
        capture_output=True, text=True, timeout=timeout, cwd=ROOT, preexec_fn=_limit_memory,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )


def tiny_yaml(tmp_path: Path, *extra: str) -> Path:
    """A tiny run's config file (overrides folded into YAML by the loader's own writer)."""
    cfg = load_train_config(None, tiny_minefield(*extra, trials=4, image_every=0))
    path = tmp_path / "tiny.yaml"
    config_mod.save_config(cfg, path)
    return path


def assert_one_line_refusal(err: str, *needles: str) -> None:
    """stderr is one ``error:`` line, without a traceback, holding every needle."""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err[-3000:]
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


def refuse_in_process(tmp_path: Path, capsys, args: list[str]) -> str:
    """``train.main(args + --logdir)`` must exit 2 with nothing created; returns stderr."""
    logdir = tmp_path / "logs"
    assert train_script.main([*args, "--logdir", str(logdir), "--quiet"]) == train_script.EXIT_CONFIG
    assert not logdir.exists()  # nothing written, not even the logdir
    return capsys.readouterr().err


# ============================================================================ accepted, then broken

ACCEPTED_THEN_BROKEN = [
    # (overrides, key, value as echoed, bound as echoed)
    (["falcon.q_range=[0.0,1e300]"], "falcon.q_range[1]", "1e+300", "-1000000000.0 <= value <= 1000000000.0"),
    (["algo=dqn", "dqn.lr=1e300"], "dqn.lr", "1e+300", "0.0 < value <= 1.0"),
    (["run.seeds=1000000", "env.num_envs=1"], "run.seeds", "1000000", "1 <= value <= 4096"),
    (["env.max_steps=1000000000000000"], "env.max_steps", "1000000000000000", "1 <= value <= 1048576"),
    (["falcon.initial_capacity=1000000000"], "falcon.initial_capacity", "1000000000", "1 <= value <= 65536"),
    (["eval.episodes=1000000000"], "eval.episodes", "1000000000", "1 <= value <= 1048576"),
    (["propagation.replay_k=1000000000000000"], "propagation.replay_k", "1000000000000000", "0 <= value <= 1024"),
    (["algo=dqn", "dqn.hidden=[1000000000000000]"], "dqn.hidden[0]", "1000000000000000", "1 <= value <= 16384"),
    (["algo=dqn", "dqn.batch_size=1000000000000000"], "dqn.batch_size", "1000000000000000", "1 <= value <= 65536"),
    (["algo=dqn", "dqn.buffer_size=1000000000000000"], "dqn.buffer_size", "1000000000000000", "1 <= value <= 16777216"),
    # the three hangs that ignored SIGINT
    (["algo=dqn", "dqn.updates_per_step=1e300"], "dqn.updates_per_step", "1e+300", "0.0 <= value <= 1024.0"),
    (["propagation.backward_replay=true", "propagation.passes=1000000000000000"], "propagation.passes", "1000000000000000",
     "1 <= value <= 1024"),
    (["propagation.n_step=1000000000000000"], "propagation.n_step", "1000000000000000", "1 <= value <= 1024"),
]


@pytest.mark.parametrize(("overrides", "key", "value", "bound"), ACCEPTED_THEN_BROKEN, ids=[c[1] for c in ACCEPTED_THEN_BROKEN])
def test_values_that_broke_the_run_later_are_refused_up_front(tmp_path: Path, capsys, overrides, key, value, bound) -> None:
    # The validation train.py runs (load + check_train_config): in-process, safe on the old
    # code too (the dry build allocates one field; none of these loops ran there).
    with pytest.raises(ConfigError) as info:
        check_train_config(load_train_config(tiny_yaml(tmp_path), overrides))
    assert f"{key}: value {value} is out of range; allowed: {bound}" in str(info.value)
    # and the script: exit 2, one line, nothing created
    args = ["--config", str(tiny_yaml(tmp_path))]
    for o in overrides:
        args += ["--set", o]
    assert_one_line_refusal(refuse_in_process(tmp_path, capsys, args), key, value, bound)


@pytest.mark.parametrize("q_range", ["[0.0, 1e-300]", "[999999999.0, 1000000000.0]"])
def test_q_range_too_narrow_for_float32_is_refused(tmp_path: Path, capsys, q_range: str) -> None:
    """The other end of q_range=[0, 1e300]: a span float32 cannot hold made NaN Q values and
    then a masked-action ValueError (exit 1) in the first trial."""
    with pytest.raises(ConfigError, match=r"falcon.q_range \[.*\] is too narrow: allowed hi - lo >= 1e-06 \* max\(1, \|lo\|, \|hi\|\)"):
        check_train_config(load_train_config(tiny_yaml(tmp_path), [f"falcon.q_range={q_range}", f"falcon.initial_q={q_range[1:].split(',')[0]}"]))
    check_train_config(load_train_config(tiny_yaml(tmp_path), ["falcon.q_range=[0.0, 1e-6]"]))  # the narrowest allowed


def test_hangs_that_ignored_sigint_are_exit_2_in_a_subprocess(tmp_path: Path) -> None:
    """The old code looped 1e300 gradient updates inside one env step (killed after 40 s)."""
    logdir = tmp_path / "logs"
    proc = run_train("--config", str(tiny_yaml(tmp_path)), "--logdir", str(logdir),
                     "--set", "algo=dqn", "--set", "dqn.updates_per_step=1e300", "--set", "dqn.learning_starts=1",
                     "--set", "dqn.batch_size=4", timeout=60)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert_one_line_refusal(proc.stderr, "dqn.updates_per_step", "1e+300", "<= 1024.0")
    assert not logdir.exists()


def test_max_nodes_reached_ends_with_one_line_and_a_checkpoint(tmp_path: Path, capsys) -> None:
    """falcon.max_nodes=2 cannot be refused up front (what a run commits depends on what it
    sees); reaching it was a CapacityError traceback without a checkpoint: now exit 6."""
    logdir = tmp_path / "logs"
    cfg = tiny_yaml(tmp_path, "falcon.max_nodes=2", "checkpoint.every_trials=0", "logger.tensorboard=false")
    code = train_script.main(["--config", str(cfg), "--logdir", str(logdir), "--quiet"])
    err = capsys.readouterr().err
    assert code == 6, err[-3000:]  # run_guard.EXIT_CAPACITY
    lines = [line for line in err.strip().splitlines() if not line.startswith("run dir:")]
    assert len(lines) == 1 and "Traceback" not in err, err[-3000:]
    assert "must commit a new node but hold max_nodes=2" in lines[0] and "falcon.max_nodes=2" in lines[0]
    (ckpt,) = logdir.glob("tiny/*/checkpoints/checkpoint.pt")  # written at the failure
    assert str(ckpt) in lines[0]


# ============================================================================ config files


def test_config_file_must_be_a_regular_file(tmp_path: Path, capsys) -> None:
    # /dev/zero in a subprocess under the memory limit: the old code read it into a MemoryError
    logdir = tmp_path / "logs"
    proc = run_train("--config", "/dev/zero", "--logdir", str(logdir), timeout=60)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert_one_line_refusal(proc.stderr, "config file /dev/zero is a character device, not a regular file")
    assert not logdir.exists()
    # a FIFO without a writer: the old code blocked in open() for ever. In-process, with a
    # watchdog that unblocks such an open after 10 s (then the test fails instead of hanging)
    fifo = tmp_path / "cfg.fifo"
    os.mkfifo(fifo)
    done = threading.Event()

    def unblock() -> None:
        if not done.wait(10):
            with open(fifo, "w") as f:
                f.write("{}\n")

    watchdog = threading.Thread(target=unblock, daemon=True)
    watchdog.start()
    try:
        err = refuse_in_process(tmp_path, capsys, ["--config", str(fifo)])
    finally:
        done.set()
    assert_one_line_refusal(err, f"config file {fifo} is a FIFO (named pipe), not a regular file")
    assert_one_line_refusal(refuse_in_process(tmp_path, capsys, ["--config", str(tmp_path)]), "is a directory")


def test_config_file_size_is_limited(tmp_path: Path, capsys) -> None:
    """A 50 MB one-list YAML reached 7.9 GB RSS before any check; a 50 MB run.name was echoed whole."""
    assert getattr(config_mod, "MAX_FILE_BYTES", MAX_FILE_BYTES) == MAX_FILE_BYTES
    assert getattr(config_mod, "MAX_DEPTH", MAX_DEPTH) == MAX_DEPTH
    big = tmp_path / "big.yaml"
    big.write_text("falcon:\n  state_groups: [" + "1, " * (MAX_FILE_BYTES // 3 + 10) + "1]\n")
    err = refuse_in_process(tmp_path, capsys, ["--config", str(big)])
    assert_one_line_refusal(err, f"allowed: at most {MAX_FILE_BYTES} bytes")
    name = tmp_path / "name.yaml"
    name.write_text("run:\n  name: " + "x" * 50_000_000 + "\n")
    err = refuse_in_process(tmp_path, capsys, ["--config", str(name)])
    assert_one_line_refusal(err, "bytes; allowed: at most")
    assert len(err) < 400


@pytest.mark.parametrize("text", [
    "run: " + "[" * 20_000 + "]" * 20_000 + "\n",                      # flow, 20k deep
    "env:\n  kwargs: " + "{a: " * 20_000 + "1" + "}" * 20_000 + "\n",  # flow mappings
    "".join(" " * i + "a:\n" for i in range(60)) + " " * 60 + "a: 1\n",  # block mappings
], ids=["brackets", "braces", "block"])
def test_yaml_nesting_is_limited_in_files(tmp_path: Path, capsys, text: str) -> None:
    path = tmp_path / "deep.yaml"
    path.write_text(text)
    err = refuse_in_process(tmp_path, capsys, ["--config", str(path)])
    assert_one_line_refusal(err, f"YAML nests deeper than {MAX_DEPTH} levels")


def test_yaml_nesting_is_limited_in_overrides(tmp_path: Path, capsys) -> None:
    args = ["--config", str(tiny_yaml(tmp_path)), "--set", "falcon.rho=" + "[" * 5000 + "]" * 5000]
    err = refuse_in_process(tmp_path, capsys, args)
    assert_one_line_refusal(err, "override 'falcon.rho=[[[", f"nests deeper than {MAX_DEPTH} levels")
    assert len(err) < 400  # the 10,000-character override is not echoed whole
    # what configs need still loads: 3 levels, and lists in env.kwargs
    cfg = load_config(TrainConfig, None, ["env.kind=gym", "env.id=FrozenLake-v1", "env.kwargs={a: {b: [[1, 2], [3]]}}"])
    assert cfg.env.kwargs == {"a": {"b": [[1, 2], [3]]}}


# ============================================================================ dry build, overrides, names


def test_dqn_env_that_cannot_be_built_is_refused_before_the_run_dir(tmp_path: Path, capsys) -> None:
    """An env the inputs cannot be made for (CartPole's unbounded velocities without
    env.obs_low/obs_high; the issue's case, Blackjack's Tuple observation, is flattened now): the
    dry build ran only for algo falcon, so a DQN run created its directory and then failed with a
    traceback (exit 1)."""
    path = tmp_path / "cp.yaml"
    path.write_text(textwrap.dedent("""\
        algo: dqn
        run: {name: cp, trials: 2}
        env: {kind: gym, id: CartPole-v1}
        logger: {tensorboard: false}
    """))
    err = refuse_in_process(tmp_path, capsys, ["--config", str(path)])
    assert_one_line_refusal(err, "config cannot be built", "CartPole-v1", "FalconInputs", "unbounded")


def test_dry_build_covers_dqn_learner(monkeypatch) -> None:
    from torchrl_falcon import dqn as dqn_mod

    def refuse(*args, **kwargs):
        raise ValueError("made-up refusal of the DQN loss")

    monkeypatch.setattr(dqn_mod, "make_dqn_loss", refuse)
    with pytest.raises(ConfigError, match="config cannot be built: made-up refusal of the DQN loss"):
        check_train_config(load_train_config(None, [*tiny_minefield(), "algo=dqn"]))


def test_override_below_an_invalid_section_does_not_replace_it(tmp_path: Path, capsys) -> None:
    """``--set run=3 --set run.trials=20`` exited 0: the second override replaced the invalid
    section with {trials: 20}, dropping the file's run.name."""
    cfg = tiny_yaml(tmp_path)
    with pytest.raises(ConfigError) as info:
        load_train_config(cfg, ["run=3", "run.trials=20"])
    assert "override 'run.trials=20': 'run' was set to int 3" in str(info.value)
    assert "run: expected a mapping (section RunConfig), got int 3" in str(info.value)
    assert train_script.main(["--config", str(cfg), "--set", "run=3", "--set", "run.trials=20",
                              "--logdir", str(tmp_path / "logs"), "--quiet"]) == 2
    assert not (tmp_path / "logs").exists()
    # a null (emptied) section still takes keys, and the file's other keys stay
    assert load_train_config(cfg, ["logger=", "logger.block_trials=7"]).logger.block_trials == 7
    assert load_train_config(cfg, ["run.trials=20"]).run.name == "tiny"


def test_run_name_length_is_bounded_and_echoed_truncated(tmp_path: Path, capsys) -> None:
    err = refuse_in_process(tmp_path, capsys, ["--config", str(tiny_yaml(tmp_path)), "--set", "run.name=" + "n" * 100_000])
    assert_one_line_refusal(err, "run.name: value 'nnnn", "is too long (100000 characters); allowed: at most 128 characters")
    assert len(err) < 600
    assert load_train_config(None, ["run.name=" + "n" * 128]).run.name == "n" * 128
    with pytest.raises(ConfigError, match=r"255 bytes in UTF-8"):
        load_train_config(None, ["run.name=" + "\u00e9" * 128])  # 128 characters, 256 bytes


def _describe_range(key: str) -> tuple[int, int]:
    (line,) = [line for line in describe(TrainConfig).splitlines() if line.startswith(f"{key}: ")]
    lo, hi = re.search(r"(\d+) <= value <= (\d+)", line).groups()
    return int(lo), int(hi)


def test_seed_bounds_in_describe_are_what_is_accepted() -> None:
    """--describe said env.seed takes 0..2**64-1, but 2**64-1 was refused (|value| <= 2**63-1)."""
    for key in ("env.seed", "run.seed", "eval.seed"):
        lo, hi = _describe_range(key) if key != "eval.seed" else (0, config_mod.INT_LIMIT)
        section, name = key.split(".")
        assert getattr(getattr(load_train_config(None, [f"{key}={hi}"]), section), name) == hi
        assert getattr(getattr(load_train_config(None, [f"{key}={lo}"]), section), name) == lo
        for bad in (hi + 1, lo - 1):
            with pytest.raises(ConfigError, match=re.escape(key)):
                load_train_config(None, [f"{key}={bad}"])


def test_docs_exit_codes_agree_with_the_code() -> None:
    text = (ROOT / "docs" / "training.md").read_text()
    summary = text[text.index("Exit status: 0 done"):].split("\n\n")[0]
    codes = {name: getattr(run_guard, name) for name in dir(run_guard) if name.startswith("EXIT_")}
    codes.setdefault("EXIT_CAPACITY", 6)
    assert "3 unusable checkpoint" in summary and "1 unusable" not in summary
    for code in codes.values():
        assert re.search(rf"(^|\s){code} ", summary), (code, summary)
        assert f"\n| {code} |" in text, f"exit {code} has no row in the Reliability table"
    for code, doc in ((codes["EXIT_CHECKPOINT"], "unusable checkpoint"), (codes["EXIT_CONFIG"], "config error"),
                      (codes["EXIT_CAPACITY"], "falcon.max_nodes")):
        (row,) = [line for line in text.splitlines() if line.startswith(f"| {code} |")]
        assert doc in row


# ============================================================================ every numeric key bounded

#: Numeric keys without an upper bound, and why none is needed: their size allocates nothing
#: and loops only over env steps, where Ctrl-C stops the run with a checkpoint.
UNBOUNDED_OK = {
    "run.trials": "the run's length (Ctrl-C stops it)",
    "run.env_steps": "the run's length (Ctrl-C stops it)",
    "eval.every": "a period",
    "eval.seed": "a seed (int64)",
    "logger.block_trials": "a period",
    "logger.image_every_trials": "a period",
    "logger.progress_every_steps": "a period",
    "checkpoint.every_trials": "a period",
    "dqn.learning_starts": "<= dqn.buffer_size",
    "dqn.hard_update_every": "a period",
    "dqn.eps_anneal": "an annealing length",
}


def numeric_keys(cls: type = TrainConfig, prefix: str = "") -> list[tuple[str, type, typing.Any, int | None]]:
    """``(key, scalar type, default, element count)`` of every int/float leaf of the schema;
    element count: None for a scalar, n for a list or tuple value (-1: a list, default null)."""
    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        tp, key = hints[f.name], prefix + f.name
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if dataclasses.is_dataclass(tp):
            out += numeric_keys(tp, key + ".")
            continue
        inner = config_mod._strip_none(tp)
        args = typing.get_args(inner)
        if inner in (int, float):
            out.append((key, inner, default, None))
        elif typing.get_origin(inner) in (list, tuple) and args and args[0] in (int, float):
            out.append((key, args[0], default, len(default) if default is not None else -1))
    return out


def test_every_numeric_key_has_an_upper_bound_or_a_reason() -> None:
    extra = getattr(TrainConfig, "__config_metadata__", {})
    missing = []
    for key, _, _, _ in numeric_keys():
        section, name = key.split(".") if "." in key else ("", key)
        cls = typing.get_type_hints(TrainConfig)[section] if section else TrainConfig
        (f,) = [f for f in dataclasses.fields(cls) if f.name == name]
        meta = {**f.metadata, **extra.get(key, {})}
        rng = meta.get("range")
        bounded = rng is not None and (rng[1] is not None if not isinstance(rng[0], (tuple, list)) else all(r[1] is not None for r in rng))
        if not bounded and key not in UNBOUNDED_OK:
            missing.append(key)
    assert not missing, f"numeric keys without an upper bound: {missing}"


SWEEP_VALUES = (math.nan, math.inf, -1, 0, 1e15, 1e300)


def _literal(v: float, tp: type) -> str:
    if math.isnan(v):
        return ".nan"
    if math.isinf(v):
        return ".inf"
    if tp is int:
        return str(int(v))  # 1e15 as the int 1000000000000000, 1e300 as a 301-digit int
    return repr(float(v))


def _base(key: str) -> list[str]:
    """The tiny run a sweep value is tried in (its own section's learner or env kind)."""
    base = [*tiny_minefield(trials=2, image_every=0), "eval.episodes=2", "eval.every=0", "logger.tensorboard=false",
            "checkpoint.every_trials=0", "logger.block_trials=1"]
    name = key.split(".")[-1]
    if key.startswith("dqn."):
        base += ["algo=dqn", "dqn.learning_starts=1", "dqn.batch_size=4", "dqn.buffer_size=100"]
    if key.startswith("propagation."):
        base += ["propagation.backward_replay=true"]
    if (key.startswith("env.") and name in {"max_episode_steps", "obs_low", "obs_high", "success_return"}) or key in (
        "run.env_steps", "eval.max_steps"
    ):
        base = ["env.kind=gym", "env.id=FrozenLake-v1", "run.trials=2", "eval.episodes=2", "eval.every=0",
                "logger.tensorboard=false", "checkpoint.every_trials=0", "logger.block_trials=1"]
        if name in ("obs_low", "obs_high"):  # configs/gym/cartpole_falcon.yaml's bounds and reward units
            base += ["env.id=CartPole-v1", "env.obs_clamp=true", "falcon.q_range=[0.0, 20.0]",
                     *(f"{k}=[{', '.join(map(str, v))}]" for k, v in _GYM_LISTS.items())]
    return base


#: Defaults of the sweep's list keys whose schema default is null.
_GYM_LISTS = {"env.obs_low": [-2.4, -3.0, -0.21, -3.5], "env.obs_high": [2.4, 3.0, 0.21, 3.5]}


def sweep_cases() -> list[tuple[str, list[str]]]:
    cases = []
    for key, tp, default, n in numeric_keys():
        for v in SWEEP_VALUES:
            lit = _literal(v, tp)
            if n is None:
                cases.append((f"{key}={lit}", [*_base(key), f"{key}={lit}"]))
            else:
                values = list(default) if n > 0 else _GYM_LISTS.get(key, [0])
                for i in range(len(values)):
                    vals = [_literal(x, tp) if isinstance(x, (int, float)) else str(x) for x in values]
                    vals[i] = lit
                    text = f"{key}=[{', '.join(vals)}]"
                    cases.append((text, [*_base(key), text]))
    return cases


_CHILD = r'''
import contextlib, io, json, os, signal, sys, tempfile
from pathlib import Path
sys.path.insert(0, os.environ["ROOT"] + "/tests")
from helpers import load_script
from torchrl_falcon import trainer as trainer_mod
train = load_script("train_child")
def interrupt(*_):  # Ctrl-C a few seconds into the loop: a run that is long but responsive ends with 130
    os.kill(os.getpid(), signal.SIGINT)
signal.signal(signal.SIGALRM, interrupt)
_train = trainer_mod.FalconTrainer.train
def timed_train(self):
    signal.alarm(8)  # from the loop's start (the first build compiles numba kernels)
    return _train(self)
trainer_mod.FalconTrainer.train = timed_train
for line in sys.stdin:
    name, overrides = json.loads(line)
    logdir = Path(tempfile.mkdtemp()) / "logs"
    args = ["--config", os.environ["BASE_CFG"], "--logdir", str(logdir), "--quiet"]
    for o in overrides:
        args += ["--set", o]
    print("START", name, flush=True)
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = train.main(args)
    signal.alarm(0)
    created = sorted(str(p.relative_to(logdir)) for p in logdir.rglob("*")) if logdir.exists() else []
    print("END", json.dumps([name, code, created, err.getvalue()[-1500:]]), flush=True)
'''


@pytest.mark.slow
def test_sweep_every_numeric_key_is_exit_0_or_2_never_1_never_a_hang(tmp_path: Path) -> None:
    """NaN, inf, -1, 0, 1e15 and 1e300 in every numeric key (each list position): refused with
    exit 2 before anything exists, or accepted and then a tiny run that ends (0, or 130 from
    the Ctrl-C sent after 8 s to a long run; 6 only for falcon.max_nodes, documented), never
    exit 1 and never a loop that ignores SIGINT."""
    import json

    cases = sweep_cases()
    assert len(cases) > 300
    base_cfg = tmp_path / "base.yaml"
    base_cfg.write_text("{}\n")  # every key from the overrides
    accepted, refused = [], 0
    for name, overrides in cases:  # the validation train.py runs, in-process: most values stop here
        try:
            check_train_config(load_train_config(None, overrides))
        except ConfigError as exc:
            refused += 1
            assert all("\n" not in e for e in exc.errors), (name, exc.errors)  # each problem one line
            continue
        accepted.append((name, overrides))
    assert refused > len(cases) // 2 and accepted
    # a small subprocess sample of refused values: the real script, its exit code, nothing created
    for key in ("falcon.q_range=[1e+300, 1.0]", "dqn.lr=1e+300", "propagation.n_step=1000000000000000"):
        (overrides,) = [o for n, o in cases if n == key]
        args = [a for o in overrides for a in ("--set", o)]
        proc = run_train("--config", str(base_cfg), *args, "--logdir", str(tmp_path / "sample"), timeout=120)
        assert proc.returncode == 2 and not (tmp_path / "sample").exists(), (key, proc.stderr[-2000:])
    # every accepted value runs for real in one child process (one numba warm-up), each under
    # an 8 s Ctrl-C; the whole child under a timeout, so a loop that ignores SIGINT fails here
    feed = "".join(json.dumps([n, o]) + "\n" for n, o in accepted)
    proc = subprocess.run([sys.executable, "-c", _CHILD], input=feed, capture_output=True, text=True,
                          timeout=60 + 20 * len(accepted), cwd=ROOT, preexec_fn=_limit_memory,
                          env={**os.environ, "PYTHONPATH": str(ROOT), "ROOT": str(ROOT), "BASE_CFG": str(base_cfg)})
    ends = [json.loads(line[4:]) for line in proc.stdout.splitlines() if line.startswith("END ")]
    starts = [line[6:] for line in proc.stdout.splitlines() if line.startswith("START ")]
    assert len(ends) == len(accepted), f"stuck in {starts[-1] if starts else '?'}: {proc.stderr[-3000:]}"
    bad = []
    for name, code, created, err in ends:
        ok = code in (0, 130) or (code == 6 and name.startswith("falcon.max_nodes")) or (code == 2 and not created)
        if not ok:
            bad.append((name, code, err))
    assert not bad, bad[:5]
