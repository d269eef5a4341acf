"""What a training checkpoint's content must be before a resume uses any of it.

The digest (:mod:`torchrl_falcon.checkpoint`) proves that a file holds what was written; it
does not prove that what was written makes sense (a bug, another tool, or an edit re-saved with
:func:`~torchrl_falcon.checkpoint.save_checkpoint` has a valid digest). The resume path indexes
the trainer's counters, rows and RNG states directly, and a bad value there used to surface
late: as a ``ValueError``/``KeyError``/``RuntimeError`` traceback after ``provenance.json`` had
been appended and ``.metrics.csv.tmp`` written, or not at all (``trials = 10**9`` "finished" a
run). :func:`check_training_state` checks every such entry first, without changing anything
(the RNG states are tried on scratch generators, not the global ones), and raises
:class:`~torchrl_falcon.checkpoint.CheckpointError` with one line naming the entry.
"""

from __future__ import annotations

import dataclasses
import math
import os
import random
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from torchrl_falcon.checkpoint import PREV_SUFFIX, CheckpointError, previous_path

__all__ = ["check_dqn_state", "check_training_state"]


class _Bad(Exception):
    """Internal: ``(entry, what is wrong)``."""

    def __init__(self, entry: str, problem: str) -> None:
        super().__init__(f"{entry} {problem}")
        self.entry = entry
        self.problem = problem


def _count(v: Any, entry: str, *, low: int = 0) -> int:
    if type(v) is not int or v < low:
        raise _Bad(entry, f"is {_show(v)}; expected an int >= {low}")
    return v


def _number(v: Any, entry: str, *, finite: bool = False, low: float | None = None) -> float:
    if type(v) not in (int, float):
        raise _Bad(entry, f"is {_show(v)}; expected a number")
    if finite and not math.isfinite(v):
        raise _Bad(entry, f"is {_show(v)}; expected a finite number")
    if low is not None and not v >= low:  # `not >=`: nan fails too
        raise _Bad(entry, f"is {_show(v)}; expected a number >= {low}")
    return float(v)


def _show(v: Any) -> str:
    text = repr(v) if type(v) in (int, float, bool, str, type(None)) else f"a {type(v).__name__}"
    return text if len(text) <= 60 else text[:57] + "..."


def _mapping(v: Any, entry: str) -> Mapping[str, Any]:
    if not isinstance(v, Mapping):
        raise _Bad(entry, f"is {_show(v)}; expected a dict")
    return v


def _list(v: Any, entry: str, length: int | None = None) -> Sequence[Any]:
    if type(v) not in (list, tuple):
        raise _Bad(entry, f"is {_show(v)}; expected a list")
    if length is not None and len(v) != length:
        raise _Bad(entry, f"has {len(v)} entries; expected {length} (one per seed)")
    return v


def _block(v: Any, entry: str) -> int:
    """A ``BlockStats`` dict: known fields of the right types; returns its ``trials``."""
    from torchrl_falcon.trainer import BlockStats

    b = _mapping(v, entry)
    fields = {f.name: f for f in dataclasses.fields(BlockStats)}
    unknown = sorted(str(k) for k in b if k not in fields)
    if unknown:
        raise _Bad(entry, f"has unknown fields {unknown}; expected some of {sorted(fields)}")
    for name, x in b.items():
        if name == "learner":
            for k, y in _mapping(x, f"{entry}.learner").items():
                _number(y, f"{entry}.learner.{k}")
        elif name == "trials":
            _count(x, f"{entry}.trials")
        elif fields[name].type in ("int", int):
            _number(x, f"{entry}.{name}", low=0)
        else:
            _number(x, f"{entry}.{name}")
    return int(b.get("trials", 0))


def _rows(v: Any, entry: str, columns: Sequence[str], counts: Sequence[str]) -> list[Mapping[str, Any]]:
    rows = _list(v, entry)
    for i, r in enumerate(rows):
        r = _mapping(r, f"{entry}[{i}]")
        missing = [c for c in columns if c not in r]
        if missing:
            raise _Bad(f"{entry}[{i}]", f"lacks the columns {missing} (it has {sorted(map(str, r))}); expected {list(columns)}")
        for c in columns:
            if c in counts:
                _count(r[c], f"{entry}[{i}].{c}")
            else:
                _number(r[c], f"{entry}[{i}].{c}")
    return list(rows)


def _check_rng(rng: Any) -> None:
    """Each state is tried on a scratch generator (the global ones are set only after every check)."""
    rng = _mapping(rng, "rng")
    for key in ("torch", "python", "numpy"):
        if key not in rng:
            raise _Bad("rng", f"lacks the {key!r} state")
    ref = torch.get_rng_state()
    state = rng["torch"]
    if not isinstance(state, torch.Tensor) or state.dtype != ref.dtype or state.shape != ref.shape:
        got = f"{state.dtype} {list(state.shape)}" if isinstance(state, torch.Tensor) else _show(state)
        raise _Bad("rng.torch", f"is {got}; expected the {ref.dtype} {list(ref.shape)} tensor of torch.get_rng_state()")
    try:
        torch.Generator().set_state(state.cpu())
    except (RuntimeError, ValueError, TypeError) as exc:
        raise _Bad("rng.torch", f"is not a valid generator state ({_first_line(exc)})") from exc
    try:
        version, internal, gauss = rng["python"]
        random.Random().setstate((version, tuple(internal), gauss))
    except (TypeError, ValueError, OverflowError) as exc:
        raise _Bad("rng.python", f"is not a valid random.getstate() ({_first_line(exc)})") from exc
    try:
        np.random.RandomState().set_state(rng["numpy"])
    except (TypeError, ValueError, KeyError, IndexError) as exc:
        raise _Bad("rng.numpy", f"is not a valid numpy.random.get_state() ({_first_line(exc)})") from exc


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return (text.splitlines()[0] if text else type(exc).__name__)[:200]


def _check_counters_against_rows(
    trials: int, block_trials: int, rows: list[Mapping[str, Any]], key: str, entry: str, budget: int | None, env_steps: int
) -> None:
    """One seed's trial count, its rows and its open block must tell the same story: rows in
    increasing trial order, none past ``trials``, and the open block holding exactly the trials
    since the last row; no more trials than the budget the checkpoint's run had."""
    if budget is not None and trials > budget:
        raise _Bad(entry, f"is {trials}, more than the run.trials {budget} the checkpoint was written with")
    last = 0
    for i, r in enumerate(rows):
        t = r[key]
        # gym may end with a row at the step budget without a new episode: equal counts there
        if t < last or (i and t == last and key != "episodes"):
            raise _Bad(f"trainer.rows[{i}].{key}", f"is {t}, not after the previous row's {last}")
        if r["env_steps"] > env_steps:
            raise _Bad(f"trainer.rows[{i}].env_steps", f"is {r['env_steps']}, more than trainer.env_steps {env_steps}")
        last = t
    if last > trials:
        raise _Bad(entry, f"is {trials}, fewer than the last metrics row's {key} {last}")
    if block_trials != trials - last:
        raise _Bad(
            entry,
            f"is {trials}, but the last row is at {last} and the open block holds {block_trials} trials "
            f"(they must add up)",
        )


def check_training_state(
    data: Mapping[str, Any],
    path: str | os.PathLike[str],
    *,
    columns: Sequence[str],
    eval_columns: Sequence[str],
    n_seeds: int = 1,
    gym: bool = False,
    collector: bool = True,
) -> None:
    """Check a loaded training checkpoint (``FalconTrainer.state_dict``) before resuming from it.

    ``columns`` / ``eval_columns``: the metrics.csv / eval.csv columns every row must have;
    ``n_seeds``: ``run.seeds`` (per-seed counters and blocks); ``gym``: rows count episodes;
    ``collector``: the checkpoint carries a ``FalconCollector`` state. Raises
    :class:`CheckpointError` (one line: the file, the entry, what is wrong, what to do).
    """
    try:
        _check(data, columns, eval_columns, n_seeds, gym, collector)
    except _Bad as exc:
        prev = previous_path(path)
        fix = (f"resume from the kept previous checkpoint (cp '{prev}' '{path}') if it is sound, or start a new run"
               if prev.is_file() and not str(path).endswith(PREV_SUFFIX) else "start a new run")
        raise CheckpointError(
            f"checkpoint {path}: {exc.entry} {exc.problem}: the content is inconsistent (written by another tool "
            f"or edited; its digest only proves it was saved so); nothing was changed; {fix}"
        ) from exc


def _check(data: Mapping[str, Any], columns: Sequence[str], eval_columns: Sequence[str], n_seeds: int, gym: bool,
           collector: bool) -> None:
    config = _mapping(data.get("config"), "config")
    _mapping(data.get("policy"), "policy")
    run = config.get("run")
    budget = run.get("trials") if isinstance(run, Mapping) else None
    env_steps_budget = run.get("env_steps") if isinstance(run, Mapping) else None
    if type(budget) is not int or budget < 0 or (gym and env_steps_budget):
        budget = None  # gym with run.env_steps: episodes are not bounded by run.trials

    t = _mapping(data.get("trainer"), "trainer")
    for key in ("trials", "env_steps", "decisions", "wall_s", "block", "next_image_trial", "next_checkpoint_trial",
                "image_due", "rows"):
        if key not in t:
            raise _Bad("trainer", f"lacks the entry {key!r}")
    trials = _count(t["trials"], "trainer.trials")
    env_steps = _count(t["env_steps"], "trainer.env_steps")
    _count(t["decisions"], "trainer.decisions")
    _number(t["wall_s"], "trainer.wall_s", finite=True, low=0.0)
    _count(t["next_image_trial"], "trainer.next_image_trial")
    _count(t["next_checkpoint_trial"], "trainer.next_checkpoint_trial")
    if type(t["image_due"]) is not bool:
        raise _Bad("trainer.image_due", f"is {_show(t['image_due'])}; expected a bool")
    if "next_eval" in t:
        _count(t["next_eval"], "trainer.next_eval")
    block_trials = _block(t["block"], "trainer.block")
    key = "episodes" if gym else "trials"
    counts = tuple(c for c in (key, "env_steps", "seed") if c in columns)
    rows = _rows(t["rows"], "trainer.rows", columns, counts)
    eval_counts = tuple(c for c in ("trials", "env_steps", "seed", "seed_trials") if c in eval_columns)
    eval_rows = _rows(t.get("eval_rows", []), "trainer.eval_rows", eval_columns, eval_counts)
    for i, r in enumerate(eval_rows):
        if r["env_steps"] > env_steps:
            raise _Bad(f"trainer.eval_rows[{i}].env_steps", f"is {r['env_steps']}, more than trainer.env_steps {env_steps}")

    if n_seeds > 1:
        for k in ("seed_trials", "seed_blocks"):
            if k not in t:
                raise _Bad("trainer", f"lacks the entry {k!r} (run.seeds = {n_seeds})")
        seed_trials = [_count(v, f"trainer.seed_trials[{k}]") for k, v in enumerate(_list(t["seed_trials"], "trainer.seed_trials", n_seeds))]
        seed_blocks = [_block(b, f"trainer.seed_blocks[{k}]") for k, b in enumerate(_list(t["seed_blocks"], "trainer.seed_blocks", n_seeds))]
        if "seed_last_eval" in t:
            for k, v in enumerate(_list(t["seed_last_eval"], "trainer.seed_last_eval", n_seeds)):
                _count(v, f"trainer.seed_last_eval[{k}]")
        if trials != min(seed_trials):
            raise _Bad("trainer.trials", f"is {trials}, but the slowest seed has {min(seed_trials)} (trainer.seed_trials)")
        per_seed: list[list[Mapping[str, Any]]] = [[] for _ in range(n_seeds)]
        for i, r in enumerate(rows):
            if r["seed"] >= n_seeds:
                raise _Bad(f"trainer.rows[{i}].seed", f"is {r['seed']}; expected 0..{n_seeds - 1} (run.seeds = {n_seeds})")
            per_seed[r["seed"]].append(r)
        for k in range(n_seeds):
            _check_counters_against_rows(seed_trials[k], seed_blocks[k], per_seed[k], key, f"trainer.seed_trials[{k}]",
                                         budget, env_steps)
    else:
        _check_counters_against_rows(trials, block_trials, rows, key, "trainer.trials", budget, env_steps)

    _check_rng(data.get("rng"))
    state = data.get("collector")
    _mapping(state, "collector")
    if collector:
        for k in ("carrier", "env", "frames", "iter"):
            if k not in state:
                raise _Bad("collector", f"lacks the entry {k!r}")
        carrier = _mapping(state["carrier"], "collector.carrier")
        for k, v in carrier.items():
            if not isinstance(v, torch.Tensor):
                raise _Bad(f"collector.carrier.{k}", f"is {_show(v)}; expected a tensor")
        _mapping(state["env"], "collector.env")
        _count(state["frames"], "collector.frames")
        _count(state["iter"], "collector.iter")
        if state.get("pending") is not None and not isinstance(state["pending"], torch.Tensor):
            raise _Bad("collector.pending", f"is {_show(state['pending'])}; expected a tensor or None")


def check_dqn_state(state: Any, path: str | os.PathLike[str], *, seeds: int = 1) -> None:
    """Check a DQN checkpoint's ``dqn`` entry (``DQNTrainer._learner_state``) like
    :func:`check_training_state`: counters, the replay buffer's counts, the containers the
    modules load from. Raises :class:`CheckpointError` (one line)."""
    try:
        _check_dqn(state, seeds)
    except _Bad as exc:
        raise CheckpointError(
            f"checkpoint {path}: {exc.entry} {exc.problem}: the content is inconsistent (written by another tool "
            "or edited; its digest only proves it was saved so); nothing was changed; start a new run"
        ) from exc


def _check_dqn(state: Any, seeds: int) -> None:
    state = _mapping(state, "dqn")
    for key in ("loss", "optimizer", "counters"):
        if key not in state:
            raise _Bad("dqn", f"lacks the entry {key!r}")
        _mapping(state[key], f"dqn.{key}")
    c = state["counters"]
    for key in ("updates", "eps_progress", "frames"):
        if key not in c:
            raise _Bad("dqn.counters", f"lacks the entry {key!r}")
        _count(c[key], f"dqn.counters.{key}")
    if "update_credit" not in c:
        raise _Bad("dqn.counters", "lacks the entry 'update_credit'")
    _number(c["update_credit"], "dqn.counters.update_credit", finite=True)
    if "seed_eps_progress" in c:
        progress = _list(c["seed_eps_progress"], "dqn.counters.seed_eps_progress", seeds if seeds > 1 else None)
        for k, v in enumerate(progress):
            _count(v, f"dqn.counters.seed_eps_progress[{k}]")
    if c.get("hard_counter") is not None:
        _count(c["hard_counter"], "dqn.counters.hard_counter")
    buffer = state.get("buffer")
    if buffer is None:
        return
    buffer = _mapping(buffer, "dqn.buffer")
    counts = ("len", "cursor", "write_count") if "len" in buffer else ("rows", "cursor")  # plain / per-seed buffer
    for key in counts:
        if key in buffer or key != "write_count":
            _count(buffer.get(key), f"dqn.buffer.{key}")
    data = buffer.get("data")
    if data is not None:
        for k, v in _mapping(data, "dqn.buffer.data").items():
            if not isinstance(v, torch.Tensor):
                raise _Bad(f"dqn.buffer.data.{k}", f"is {_show(v)}; expected a tensor")
