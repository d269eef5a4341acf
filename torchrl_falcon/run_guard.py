"""What keeps a training run safe to start, stop, resume and run beside others.

* :func:`check_train_config`: every cross-key combination and resource bound of a
  :class:`~torchrl_falcon.train_config.TrainConfig`, checked *before* any file is written
  (``scripts/train.py`` and ``scripts/sweep.py`` call it before creating a run directory).
* :class:`RunLock`: one process per run directory (``fcntl.flock`` on ``<run_dir>/.lock``,
  released on exit, also when the process is killed); a second gets :class:`RunLockedError`.
  Taking the lock also removes temporary files that a killed run left behind
  (:func:`remove_stale_tmp`).
* :class:`StopSignals`: SIGINT (Ctrl-C) and SIGTERM (``timeout``, ``docker stop``, Slurm)
  both ask the trainer to stop at the next step boundary with a checkpoint; while a checkpoint
  is written (:func:`signals_deferred`) signals wait, so a second Ctrl-C cannot cut a save.
* :func:`check_resume_config`: the checkpoint's config must equal the run's config except the
  keys in :data:`RESUME_MUTABLE_KEYS`.
* :func:`verify_derived_state`: values a checkpoint caches but that follow from others (the
  FusionART template norms ``|w_j^k|`` of eq. (1)) are recomputed and compared.
* :func:`make_unique_dir`: ``<base>/<stamp>`` or ``<base>/<stamp>-k``, created atomically.
* The exit codes of ``scripts/train.py`` (``EXIT_*``; see docs/training.md, Reliability).
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import math
import os
import signal
import threading
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any, ClassVar

import torch

from torchrl_falcon.checkpoint import CheckpointError
from torchrl_falcon.config import ConfigError, check_fields, flatten_keys, to_dict
from torchrl_falcon.train_config import MAX_SEED, MAX_THREADS

__all__ = [
    "EXIT_CAPACITY",
    "EXIT_CHECKPOINT",
    "EXIT_CONFIG",
    "EXIT_INTERNAL",
    "EXIT_INTERRUPTED",
    "EXIT_IO",
    "EXIT_LOCKED",
    "EXIT_OK",
    "LOCK_NAME",
    "MAX_CELLS",
    "MAX_NODE_ROWS",
    "MAX_NUM_ENVS",
    "MAX_REPLAY_BYTES",
    "MAX_SEED",
    "MAX_THREADS",
    "MIN_Q_SPAN",
    "RESUME_MUTABLE_KEYS",
    "CheckpointMismatchError",
    "RunLock",
    "RunLockedError",
    "StopSignals",
    "check_resume_config",
    "check_train_config",
    "io_error_message",
    "make_unique_dir",
    "remove_stale_tmp",
    "signals_deferred",
    "verify_derived_state",
]

#: Exit codes of ``scripts/train.py``.
EXIT_OK = 0
EXIT_INTERNAL = 1  # an unexpected error (a bug): traceback printed
EXIT_CONFIG = 2  # invalid config / arguments: nothing was written
EXIT_CHECKPOINT = 3  # the checkpoint to resume from is unusable (corrupt, tampered, mismatched)
EXIT_IO = 4  # a file could not be written/read (read-only, disk full, path is a file)
EXIT_LOCKED = 5  # another process is running this run directory
EXIT_CAPACITY = 6  # FALCON networks reached falcon.max_nodes (capacity_policy 'error'): checkpoint saved
EXIT_DATA = 7  # the env gave a value the config does not cover (a reward outside falcon.q_range, a NaN)
EXIT_INTERRUPTED = 130  # stopped by SIGINT/SIGTERM after saving a checkpoint (128 + SIGINT)

LOCK_NAME = ".lock"
#: Largest ``env.num_envs`` and ``env.num_envs * env.grid_size**2`` (the env's tables are
#: per cell and field: beyond this a run cannot fit in memory on any machine we target).
MAX_NUM_ENVS = 2**20
MAX_CELLS = 2**28
#: Largest preallocated replay storage (``dqn.buffer_size`` or ``propagation.replay_size``
#: transitions of every field and agent, float32): 8 GiB.
MAX_REPLAY_BYTES = 2**33
#: Largest node rows preallocated over all FALCON networks (``falcon.initial_capacity`` times
#: the networks: agents, or 1 shared, per seed); the templates are ~50 float64 per row.
MAX_NODE_ROWS = 2**24
#: Narrowest ``falcon.q_range`` span, relative to its magnitude (float32 Q values: ~7 digits).
MIN_Q_SPAN = 1e-6

#: Keys whose value may differ between a checkpoint and the run that resumes it (``--set`` at
#: resume): how long to train, how fast, where to write and how often to report. Anything
#: else changes the run's randomness or learning and makes the resumed run a different one.
RESUME_MUTABLE_KEYS = (
    "run.trials",
    "run.threads",
    "run.logdir",
    "run.name",
    "logger.progress_every_steps",
    "checkpoint.every_trials",
    "checkpoint.enabled",
)


class CheckpointMismatchError(CheckpointError):
    """The checkpoint belongs to another config than the run resuming it."""


class RunLockedError(RuntimeError):
    """Another process holds the run directory's lock."""


# ============================================================================================
# Config checks before anything is written
# ============================================================================================


def check_train_config(cfg: Any) -> Any:
    """Check cross-key combinations and bounds of a ``TrainConfig``; return it unchanged.

    Raises :class:`~torchrl_falcon.config.ConfigError` listing every problem: the per-key
    bounds of the field metadata (``train_config.MAX_*``, ``run.seed <= MAX_SEED``,
    ``run.threads <= MAX_THREADS`` among them; checked again here for a config built in code),
    a device torch cannot parse or that is not available, products of keys beyond what a run
    may allocate (:func:`_memory_errors`), SARSA with ``collector.kind='torchrl'``,
    ``falcon.state_groups`` not summing to the observation width, and anything else the env,
    the learner (FALCON or DQN) or the collector refuse when built (once, with one field and
    one seed, nothing written).
    """
    errors: list[str] = []
    try:  # the per-key bounds also for a config built in code (load_config has checked them already)
        check_fields(cfg)
    except ConfigError as exc:
        raise ConfigError(exc.errors) from None
    device_ok = True
    try:
        dev = torch.device(cfg.run.device)
    except (RuntimeError, TypeError, ValueError) as exc:
        device_ok = False
        errors.append(
            f"run.device: invalid value {cfg.run.device!r} ({_first_line(exc)}); allowed: a torch "
            "device such as 'cpu', 'cuda', 'cuda:0', 'mps'"
        )
    else:
        available = {
            "cpu": lambda: True,
            "cuda": torch.cuda.is_available,
            "mps": lambda: bool(getattr(torch.backends, "mps", None)) and torch.backends.mps.is_available(),
        }.get(dev.type)
        if available is None or not available():
            device_ok = False
            errors.append(f"run.device: {cfg.run.device!r} is not available on this machine; use 'cpu'")
        elif dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
            device_ok = False
            errors.append(
                f"run.device: {cfg.run.device!r} does not exist (this machine has "
                f"{torch.cuda.device_count()} CUDA devices)"
            )
    env = cfg.env
    if env.num_envs > MAX_NUM_ENVS:
        errors.append(f"env.num_envs: value {env.num_envs} is too large; allowed: 1 <= value <= {MAX_NUM_ENVS}")
    else:
        errors.extend(_memory_errors(cfg))
    lo, hi = cfg.falcon.q_range
    if cfg.algo == "falcon" and hi - lo < MIN_Q_SPAN * max(1.0, abs(lo), abs(hi)):
        # The reward field stores (Q - lo) / (hi - lo) in float32 (~7 digits): a narrower span
        # casts lo and hi to one number and the division makes NaN Q values (a span of 1e-300
        # chose masked actions).
        errors.append(
            f"falcon.q_range [{lo!r}, {hi!r}] is too narrow: allowed hi - lo >= {MIN_Q_SPAN} * max(1, |lo|, |hi|) "
            "(float32 Q values); widen it to cover your rewards/returns"
        )
    sarsa = cfg.algo == "falcon" and cfg.falcon.rule.needs_next_action
    if sarsa and cfg.collector.kind == "torchrl":
        errors.append(
            f"collector.kind='torchrl' cannot provide the next action that falcon.td_rule="
            f"{cfg.falcon.td_rule!r} needs; use collector.kind='falcon' or a Q-learning td_rule"
        )
    groups = cfg.falcon.state_groups
    if cfg.algo == "falcon" and groups is not None and sum(groups) != env.obs_dim:
        errors.append(
            f"falcon.state_groups {list(groups)} sum to {sum(groups)}, but the observation of this env "
            f"config has {env.obs_dim} dims ({_parts_text(env)}); make them sum to {env.obs_dim}"
        )
    if not errors and device_ok:
        errors.extend(_dry_build(cfg))
    if errors:
        raise ConfigError(errors)
    return cfg


def _parts_text(env: Any) -> str:
    return ", ".join(f"{k} {sl.stop - sl.start}" for k, sl in env.observation_parts.items())


def _memory_errors(cfg: Any) -> list[str]:
    """The products of keys that are each within their bounds (train_config.MAX_*) but together
    need more memory than a run may take: cells, trails, replay storage, node rows."""
    env, errors = cfg.env, []
    minefield = env.kind == "minefield"
    fields = max(env.num_envs, cfg.run.seeds)  # run.seeds > 1: one field per seed
    cells = env.grid_size**2
    if minefield:
        eval_fields = cfg.eval.num_envs or cfg.eval.episodes
        for what, n in (("env.num_envs" if cfg.run.seeds == 1 else "run.seeds", fields), ("eval.episodes (or eval.num_envs)", eval_fields)):
            if n * cells > MAX_CELLS:
                errors.append(f"{what} * env.grid_size**2 = {n * cells} cells is too large (allowed: <= {MAX_CELLS}); "
                              f"lower {what.split(' ')[0]} or env.grid_size")
            elif env.record_trails and n * env.n_agents * (env.max_steps + 1) > MAX_CELLS:
                errors.append(f"{what} * env.n_agents * (env.max_steps + 1) = {n * env.n_agents * (env.max_steps + 1)} trail "
                              f"positions is too large (allowed: <= {MAX_CELLS}); lower env.max_steps or set env.record_trails: false")
        width = 2 * env.obs_dim + 8  # obs, next obs, action, reward, flags (float32)
        if cfg.algo == "dqn":
            replay, key = cfg.dqn.buffer_size, "dqn.buffer_size"
        else:
            replay, key = (cfg.propagation.replay_size if cfg.propagation.replay_k > 0 else 0), "propagation.replay_size"
        need = replay * fields * env.n_agents * width * 4
        if need > MAX_REPLAY_BYTES:
            errors.append(f"{key} = {replay} transitions of {fields} field(s) x {env.n_agents} agent(s) need ~{need / 2**30:.1f} GiB "
                          f"(allowed: <= {MAX_REPLAY_BYTES / 2**30:.0f} GiB); lower {key}")
    if cfg.algo == "falcon":
        networks = (1 if cfg.agents.shared else (env.n_agents if minefield else 1)) * cfg.run.seeds
        rows = networks * cfg.falcon.initial_capacity
        if rows > MAX_NODE_ROWS:
            errors.append(f"falcon.initial_capacity * networks = {cfg.falcon.initial_capacity} * {networks} = {rows} node rows "
                          f"is too large (allowed: <= {MAX_NODE_ROWS}); lower falcon.initial_capacity (it doubles when full)")
    return errors


def _dry_build(cfg: Any) -> list[str]:
    """Build the env (one field, one seed), the learner and the collector; report what they refuse.

    Every learner (FALCON: policy, loss; DQN: Q network, loss, Adam, replay buffer) on every
    env kind, so a config that cannot run is refused before its run directory exists.
    """
    from torchrl_falcon import trainer as _trainer

    small = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, num_envs=1), run=dataclasses.replace(cfg.run, seeds=1))
    env = None
    try:
        env = _trainer.make_env(small)
        if cfg.algo == "dqn":
            from torchrl_falcon import dqn as _dqn

            make = _dqn.make_flat_dqn_policy if cfg.env.kind == "gym" else _dqn.make_dqn_policy
            qnet, policy, _ = make(small, env)
            loss, _ = _dqn.make_dqn_loss(small, qnet)
            torch.optim.Adam(loss.parameters(), lr=cfg.dqn.lr)
            collector = _trainer.make_collector(small, env, policy)
        else:
            policy = _trainer.make_policy(small, env)
            _trainer.make_loss(small, policy)
            collector = _trainer.make_collector(small, env, policy)
        collector.shutdown(close_env=True)
        env = None
    except Exception as exc:  # whatever a builder refuses: the config cannot run (the message says what)
        kind = "" if isinstance(exc, (ValueError, TypeError)) else f"{type(exc).__name__}: "
        return [f"config cannot be built: {kind}{_first_line(exc)}"]
    finally:
        if env is not None:
            with contextlib.suppress(Exception):
                env.close()
    return []


def _first_line(exc: BaseException, n: int = 300) -> str:
    text = str(exc).strip()
    line = text.splitlines()[0] if text else type(exc).__name__
    return line if len(line) <= n else line[: n - 3] + "..."


# ============================================================================================
# Resume checks
# ============================================================================================


def _resume_value(v: Any) -> Any:
    return list(v) if isinstance(v, tuple) else v  # a saved config's tuples come back as lists


def check_resume_config(saved: Mapping[str, Any], cfg: Any, path: str | os.PathLike[str]) -> None:
    """Raise :class:`CheckpointMismatchError` naming every key (outside
    :data:`RESUME_MUTABLE_KEYS`) whose value differs between the checkpoint and ``cfg``."""
    a, b = flatten_keys(saved, _resume_value), flatten_keys(to_dict(cfg), _resume_value)
    # A key the checkpoint lacks was added to the schema after it was written: it held the
    # key's default then, so compare against the default (an older checkpoint stays resumable).
    defaults = flatten_keys(to_dict(type(cfg)()), _resume_value)
    for k in set(b) - set(a):
        if k in defaults:
            a[k] = defaults[k]
    diff = [
        k
        for k in sorted(set(a) | set(b))
        if k not in RESUME_MUTABLE_KEYS and not _same(a.get(k, _MISSING), b.get(k, _MISSING))
    ]
    if diff:
        shown = "; ".join(f"{k}: checkpoint {_show(a.get(k, _MISSING))}, run {_show(b.get(k, _MISSING))}" for k in diff[:10])
        more = f" (and {len(diff) - 10} more)" if len(diff) > 10 else ""
        raise CheckpointMismatchError(
            f"checkpoint {path} was saved by a run with another config: {shown}{more}. "
            f"Only {', '.join(RESUME_MUTABLE_KEYS)} may change at --resume; resume with the "
            "config the checkpoint was written with, or start a new run"
        )


_MISSING = object()


def _same(x: Any, y: Any) -> bool:
    if isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y):
        return True
    if isinstance(x, bool) or isinstance(y, bool):
        return type(x) is type(y) and x == y
    if isinstance(x, (int, float)) and isinstance(y, (int, float)):
        return x == y  # 1 and 1.0 are one value (YAML writes floats like 1.0 as ints sometimes)
    return type(x) is type(y) and x == y


def _show(v: Any) -> str:
    return "(absent)" if v is _MISSING else repr(v)


def verify_derived_state(state: Mapping[str, Any], path: str | os.PathLike[str]) -> None:
    """Recompute cached values of a policy ``state_dict`` and refuse a checkpoint that disagrees.

    FusionART keeps ``weight_norm[n, j, k] = |w_j^k|`` (the l1 norm of node ``j``'s template in
    channel ``k``, eq. (1)) next to ``weight``; for every committed node the stored norm must
    equal the sum of the stored template (the channel widths come from the module's saved
    extra state). Raises :class:`~torchrl_falcon.checkpoint.CheckpointError`.
    """
    for key, norm in state.items():
        if not key.endswith("weight_norm") or not isinstance(norm, torch.Tensor):
            continue
        prefix = key[: -len("weight_norm")]
        weight, counts = state.get(prefix + "weight"), state.get(prefix + "num_nodes")
        extra = state.get(prefix + "_extra_state")
        widths = extra.get("widths") if isinstance(extra, Mapping) else None
        if not isinstance(weight, torch.Tensor) or widths is None:
            continue
        widths = [int(w) for w in widths]
        if weight.dim() != 3 or norm.shape != (*weight.shape[:2], len(widths)) or sum(widths) != weight.shape[-1]:
            raise CheckpointError(
                f"checkpoint {path}: {key} has shape {tuple(norm.shape)}, which does not fit {prefix}weight "
                f"{tuple(weight.shape)} with channel widths {widths}: corrupt checkpoint"
            )
        w = weight.detach().to("cpu", torch.float64)
        parts = torch.split(w, widths, dim=-1)
        recomputed = torch.stack([p.sum(-1) for p in parts], dim=-1)
        rows = torch.arange(w.shape[1])
        committed = rows.unsqueeze(0) < (counts.detach().cpu().reshape(-1, 1) if isinstance(counts, torch.Tensor) else w.shape[1])
        stored = norm.detach().to("cpu", torch.float64)
        tol = 1e-5 * torch.tensor(widths, dtype=torch.float64) + 1e-6
        bad = ((stored - recomputed).abs() > tol) & committed.unsqueeze(-1)
        if not torch.isfinite(stored).all() or bool(bad.any()):
            n, j, k = (int(i) for i in (bad | ~torch.isfinite(stored)).nonzero()[0])
            raise CheckpointError(
                f"checkpoint {path}: {key}[{n}, {j}, {k}] = {float(stored[n, j, k])!r} but the template "
                f"{prefix}weight sums to {float(recomputed[n, j, k])!r} there (|w_j^k| of eq. (1)): the file "
                "was altered or corrupted; resume from another checkpoint or start a new run"
            )


# ============================================================================================
# Run directories, lock, stale files
# ============================================================================================


def make_unique_dir(base: str | os.PathLike[str], stamp: str, *, attempts: int = 10_000) -> Path:
    """Create ``<base>/<stamp>`` or, if taken, ``<base>/<stamp>-1``, ``-2``, ...; atomically.

    ``mkdir`` either creates the directory or fails because it exists: no check-then-create
    race, so processes that start same-name runs in the same second each get their own.
    """
    base = Path(base)
    base.mkdir(parents=True, exist_ok=True)
    for k in range(attempts):
        path = base / (stamp if k == 0 else f"{stamp}-{k}")
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path
    raise FileExistsError(errno.EEXIST, f"no free run directory name after {attempts} tries", str(base / stamp))


#: Temporary files a killed process may leave in a run directory (patterns relative to it).
STALE_TMP_PATTERNS = (
    "checkpoints/.*.tmp",  # save_checkpoint: .checkpoint.pt.XXXX.tmp, .checkpoint.pt.prev.PID.tmp
    ".metrics.csv.tmp",
    ".config.yaml.*.tmp",
)


def remove_stale_tmp(run_dir: str | os.PathLike[str]) -> list[Path]:
    """Delete the temporary files of interrupted writes in ``run_dir``; return them.

    Call only while holding the run's :class:`RunLock` (then no other writer exists).
    """
    root = Path(run_dir)
    removed = []
    for pattern in STALE_TMP_PATTERNS:
        for p in root.glob(pattern):
            if p.is_file():
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
                    removed.append(p)
    return removed


class RunLock:
    """Exclusive lock of one run directory, held by one process (``fcntl.flock``).

    The lock is the open file ``<run_dir>/.lock``: the kernel releases it when the process
    exits, however it ends (also SIGKILL), so a stale lock file never blocks a later run.
    Within one process the lock is re-entrant (a second ``RunLock`` of the same directory
    shares it); it guards against *other* processes, e.g. two ``--resume`` of one run.
    Acquiring also removes stale temporary files (:func:`remove_stale_tmp`).
    """

    _held: ClassVar[dict[str, list[Any]]] = {}  # realpath -> [file object, count]
    _mutex: ClassVar[threading.Lock] = threading.Lock()

    def __init__(self, run_dir: str | os.PathLike[str], *, create: bool = True) -> None:
        self.run_dir = Path(run_dir)
        self._key: str | None = None
        if create:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        elif not self.run_dir.is_dir():
            return  # nothing to lock (resuming a missing run: loading the checkpoint reports it)
        self._acquire()
        remove_stale_tmp(self.run_dir)

    def _acquire(self) -> None:
        try:
            import fcntl
        except ImportError:  # not POSIX (Windows): no lock, documented
            return
        key = os.path.realpath(self.run_dir)
        with RunLock._mutex:
            held = RunLock._held.get(key)
            if held is not None:
                held[1] += 1
                self._key = key
                return
            f = open(self.run_dir / LOCK_NAME, "a+")  # noqa: SIM115  (kept open: it is the lock)
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                f.seek(0)
                owner = f.read().strip() or "unknown"
                f.close()
                raise RunLockedError(
                    f"run directory {self.run_dir} is in use by another training process (pid {owner}); "
                    "wait for it to finish or stop it, then run again"
                ) from None
            f.seek(0)
            f.truncate()
            f.write(f"{os.getpid()}\n")
            f.flush()
            RunLock._held[key] = [f, 1]
            self._key = key

    def release(self) -> None:
        """Release (idempotent); the file stays, unlocked."""
        key, self._key = self._key, None
        if key is None:
            return
        with RunLock._mutex:
            held = RunLock._held.get(key)
            if held is None:
                return
            held[1] -= 1
            if held[1] == 0:
                del RunLock._held[key]
                held[0].close()  # closing the file releases the flock

    def __enter__(self) -> RunLock:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()


# ============================================================================================
# Signals
# ============================================================================================

_deferring = threading.local()
_STOP_SIGNALS = tuple(s for s in (signal.SIGINT, getattr(signal, "SIGTERM", None)) if s is not None)


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """Hold back SIGINT/SIGTERM handled by :class:`StopSignals` until the block ends.

    Used around checkpoint writes: a signal arriving meanwhile is recorded and acted on
    after the write (a first one asks to stop; one after a stop request is dropped, since the
    trainer is already on its way out with this very checkpoint).
    """
    depth = getattr(_deferring, "depth", 0)
    _deferring.depth = depth + 1
    if depth == 0:
        _deferring.pending = []
    try:
        yield
    finally:
        _deferring.depth = depth
        if depth == 0:
            pending, _deferring.pending = _deferring.pending, []
            for fn in pending:
                fn()


class StopSignals:
    """Install handlers: SIGINT and SIGTERM call ``request_stop(reason)`` (stop with a checkpoint).

    A second signal before the trainer has stopped raises ``KeyboardInterrupt`` (give up at
    once) unless a checkpoint is being written (:func:`signals_deferred`): then it waits for
    the write and is dropped. Only in the main thread (Python delivers signals there);
    elsewhere nothing is installed. :meth:`restore` puts the previous handlers back.
    """

    def __init__(self, request_stop: Callable[[str], None], stop_requested: Callable[[], bool]) -> None:
        self._request_stop = request_stop
        self._stop_requested = stop_requested
        self._old: dict[int, Any] = {}
        if threading.current_thread() is not threading.main_thread():
            return
        for sig in _STOP_SIGNALS:
            self._old[sig] = signal.signal(sig, self._handler)

    def _handler(self, signum: int, frame: Any) -> None:
        name = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name

        def act() -> None:
            if self._stop_requested():
                return  # already stopping with a checkpoint: nothing more to do
            self._request_stop(f"interrupted ({name})")

        if getattr(_deferring, "depth", 0) > 0:
            _deferring.pending.append(act)
            return
        if self._stop_requested():  # second signal outside a save: give up at once
            raise KeyboardInterrupt
        act()

    def restore(self) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old if old is not None else signal.SIG_DFL)
        self._old = {}


# ============================================================================================
# Messages
# ============================================================================================


def io_error_message(exc: OSError) -> str:
    """One line for a failed file operation: what, where and what to do."""
    where = exc.filename or ""
    if exc.filename2:
        where = f"{where} -> {exc.filename2}"
    reason = exc.strerror or str(exc)
    hint = {
        errno.ENOSPC: "free disk space or pass --logdir on another disk",
        errno.EDQUOT: "free space within your quota or pass --logdir elsewhere",
        errno.EACCES: "the directory is not writable: pass --logdir to a writable directory",
        errno.EPERM: "the directory is not writable: pass --logdir to a writable directory",
        errno.EROFS: "the file system is read-only: pass --logdir to a writable directory",
        errno.ENOTDIR: "a path component is a file, not a directory: pass --logdir to a directory",
        errno.EEXIST: "a file is in the way: pass --logdir to a directory",
    }.get(exc.errno or -1, "check the path and the disk")
    return f"cannot write or read {where or 'a file'}: {reason}; {hint}"
