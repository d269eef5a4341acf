"""Training TD-FALCON on the minefield: builders, trial statistics and the training loop.

Layout (as TorchRL's ``sota-implementations``): the ``make_*`` builders first, then the
per-trial bookkeeping, then :class:`FalconTrainer` whose :meth:`~FalconTrainer.train` is the
readable top-level loop::

    for batch in collector:          # one step of every env (sense, act)
        loss(batch)                  # learn, in place (TD target + ART learning)
        stats.add(batch)             # trials that ended at this step
        policy.epsilon = eps(trials) # decays per completed trial
        ... log a block every 100 trials, checkpoint every N trials

A run directory holds ``config.yaml``, ``provenance.json`` (commit, versions), ``metrics.csv``, TensorBoard event files and
``checkpoints/checkpoint.pt`` (see ``docs/training.md``).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import datetime as _dt
import math
import os
import random
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_falcon import provenance, run_guard
from torchrl_falcon.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from torchrl_falcon.checkpoint_schema import check_training_state
from torchrl_falcon.collector import FalconCollector, any_true
from torchrl_falcon.config import flatten_keys, load_config, save_config, to_dict
from torchrl_falcon.envs import MinefieldConfig, MinefieldEnv, Outcome
from torchrl_falcon.fusion_art import CapacityError
from torchrl_falcon.objectives import FalconLoss, flatten_transitions
from torchrl_falcon.policy import FalconPolicy
from torchrl_falcon.train_config import TrainConfig

__all__ = [
    "CHECKPOINT_NAME",
    "METRICS_COLUMNS",
    "BlockStats",
    "FalconTrainer",
    "SeedBatchedGreedy",
    "SeedBlocks",
    "TrainResult",
    "load_train_config",
    "make_collector",
    "make_env",
    "make_loss",
    "make_policy",
    "make_trainer",
    "new_run_dir",
    "seed_everything",
    "train_seeds",
]

CHECKPOINT_NAME = "checkpoints/checkpoint.pt"
METRICS_COLUMNS = (
    "trials",
    "success",
    "hit_mine",
    "collision",
    "timeout",
    "normalized_step",
    "nodes",
    "epsilon",
    "wall_s",
    "env_steps",
    "decisions_per_s",
)
#: metrics.csv columns of a gym run (env.kind: gym): per block of episodes.
GYM_METRICS_COLUMNS = (
    "episodes",
    "return",
    "length",
    "success",
    "nodes",
    "epsilon",
    "wall_s",
    "env_steps",
    "decisions_per_s",
)
#: metrics.csv columns with ``run.seeds > 1``: one row per seed and block.
SEEDS_METRICS_COLUMNS = ("seed", *METRICS_COLUMNS)
EVAL_NAME = "eval.csv"
#: Columns that depend on the machine's speed, not on the run's randomness.
TIMING_COLUMNS = ("wall_s", "decisions_per_s")
_REQUIRED_KEYS = ("trainer", "policy", "collector", "rng", "config")


# ============================================================================================
# Builders
# ============================================================================================


def load_train_config(path: str | os.PathLike[str] | None, overrides: Sequence[str] = ()) -> TrainConfig:
    """Load and validate a training config (raises ``ConfigError`` before any work)."""
    return load_config(TrainConfig, path, overrides)


def seed_everything(seed: int) -> None:
    """Seed torch's, Python's and numpy's global RNGs (components have their own generators)."""
    torch.manual_seed(seed)
    random.seed(seed)
    np.random.seed(seed % (2**32))


def make_env(cfg: TrainConfig) -> MinefieldEnv:
    """The batched minefield of ``cfg.env``; device from ``run.device``, seed from ``run.seed``.

    ``env.kind: gym``: ``TransformedEnv(GymEnv(env.id), inputs)`` (:func:`~torchrl_falcon.gym_envs.make_gym_env`).
    """
    if cfg.env.kind == "gym":
        from torchrl_falcon.gym_envs import make_gym_env

        seed = cfg.env.seed if cfg.env.seed is not None else cfg.run.seed
        return make_gym_env(cfg.env, device=cfg.run.device, seed=seed)
    kwargs = dataclasses.asdict(cfg.env.minefield())
    kwargs["device"] = cfg.run.device
    if kwargs["seed"] is None:
        kwargs["seed"] = cfg.run.seed
    if cfg.run.seeds > 1:  # batched seeds: field k is seed k (its fields drawn from the env's one stream)
        kwargs["num_envs"] = cfg.run.seeds
    return MinefieldEnv(**kwargs)


def complement_mask(cfg: TrainConfig, env: MinefieldEnv | MinefieldConfig) -> list[bool] | None:
    """Per-dimension state complement coding from ``agents.complement_parts`` (None: config).

    ``env`` is anything with ``obs_dim`` and ``observation_parts``: the env or its config.
    """
    parts = cfg.agents.complement_parts
    if parts is None:
        return None
    mask = [False] * env.obs_dim
    for name, sl in env.observation_parts.items():
        if name in parts:
            mask[sl] = [True] * (sl.stop - sl.start)
    return mask


def make_policy(cfg: TrainConfig, env: MinefieldEnv) -> FalconPolicy:
    """One TD-FALCON network per agent (or one shared), epsilon at its trial-0 value.

    Sequential moves with a shared network and a Q-learning rule: the policy queries only
    the mover (``acting_key=("agents", "mask")``, see :class:`FalconPolicy`); the others'
    actions are ignored by the env and their transitions are not learned.

    ``env.kind: gym``: ``FalconPolicy.from_env`` (flat single-agent env).

    ``run.seeds > 1``: one set of networks per field (``FalconPolicy(per_env=True)``), field
    k being seed k; the mover-only query then runs per field.
    """
    if cfg.env.kind == "gym":
        if not hasattr(FalconPolicy, "from_env"):
            raise NotImplementedError("algo: falcon on env.kind: gym needs FalconPolicy.from_env (branch api); use algo: dqn meanwhile")
        return FalconPolicy.from_env(env, cfg.falcon, epsilon=cfg.epsilon.value(0), seed=cfg.run.seed + 1)
    sequential = bool(getattr(getattr(env, "dynamics", None), "sequential", False))
    turn_only = sequential and cfg.agents.shared and env.n_agents > 1 and not cfg.falcon.rule.needs_next_action
    return FalconPolicy.build(
        env.obs_dim,
        int(env.full_action_spec["agents", "action"].space.n),
        env.n_agents,
        cfg.falcon,
        shared=cfg.agents.shared,
        epsilon=cfg.epsilon.value(0),
        state_complement_mask=complement_mask(cfg, env),
        seed=cfg.run.seed + 1,
        device=cfg.run.device,
        acting_key=("agents", "mask") if turn_only else None,
        num_envs=cfg.run.seeds if cfg.run.seeds > 1 else None,
    )


def make_loss(cfg: TrainConfig, policy: FalconPolicy) -> FalconLoss:
    return FalconLoss(policy, bootstrap_on_truncation=cfg.td.bootstrap_on_truncation)


def make_collector(
    cfg: TrainConfig,
    env: MinefieldEnv,
    policy: FalconPolicy,
    pre_reset_hook: Callable[[Any, TensorDictBase], None] | None = None,
):
    """``FalconCollector`` (default) or ``torchrl.collectors.Collector``, one env step per batch.

    FALCON on the minefield asks for the collector's tensor-level fast path (``fast=True``:
    no TensorDict per step, same results; it warns once if it cannot run). Gym envs and DQN
    run the generic path (their env or policy has no tensor-level protocol).
    """
    sarsa = cfg.algo == "falcon" and cfg.falcon.rule.needs_next_action
    if cfg.env.kind == "gym":  # flat keys; no trail images
        return FalconCollector(env, policy, next_action=sarsa)  # the action key from the policy (flat: "action")
    if cfg.collector.kind == "falcon":
        return FalconCollector(env, policy, next_action=sarsa, pre_reset_hook=pre_reset_hook, fast=cfg.algo == "falcon")
    if sarsa:
        raise ValueError("collector.kind='torchrl' cannot provide the next action SARSA needs; use collector.kind='falcon'")
    from torchrl.collectors import Collector

    frames = int(env.batch_size.numel())
    return Collector(env, policy, frames_per_batch=frames, total_frames=-1, auto_register_policy_transforms=False)


def new_run_dir(logdir: str | os.PathLike[str], name: str) -> Path:
    """``<logdir>/<name>/<timestamp>/`` (a ``-k`` suffix if that second is taken)."""
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return run_guard.make_unique_dir(Path(logdir) / name, stamp)  # atomic: parallel starts never collide


# ============================================================================================
# Trial statistics
# ============================================================================================


@dataclasses.dataclass
class BlockStats:
    """Sums over the trials of the current block (rates are means over trials)."""

    trials: int = 0
    success: float = 0.0
    hit_mine: float = 0.0
    collision: float = 0.0
    timeout: float = 0.0
    nstep_sum: float = 0.0
    nstep_count: int = 0
    decisions: int = 0
    env_steps: int = 0
    wall_s: float = 0.0
    abs_td_error: float = 0.0
    updates: int = 0
    nodes_created: int = 0
    q_clipped: int = 0
    learner: dict[str, float] = dataclasses.field(default_factory=dict)  # other learners' sums (DQN)
    return_sum: float = 0.0  # gym: episode returns and lengths
    length_sum: float = 0.0

    def add_trial(self, rec: dict[str, float], episode: bool = False) -> None:
        """Count one ended trial's record (``trial_records`` / ``episode_records``); ``episode``:
        also its return and length (gym)."""
        self.trials += 1
        self.success += rec["success"]
        self.hit_mine += rec["hit_mine"]
        self.collision += rec["collision"]
        self.timeout += rec["timeout"]
        self.nstep_sum += rec["nstep_sum"]
        self.nstep_count += rec["nstep_count"]
        if episode:
            self.return_sum += rec["return"]
            self.length_sum += rec["length"]

    def rates(self) -> dict[str, float]:
        t = max(self.trials, 1)
        return {
            "success": self.success / t,
            "hit_mine": self.hit_mine / t,
            "collision": self.collision / t,
            "timeout": self.timeout / t,
            "normalized_step": self.nstep_sum / self.nstep_count if self.nstep_count else math.nan,
        }


class NextEntries:
    """The ``"next"`` entries of a collector batch, read one by one: ``get(("stats", "valid"))``
    is ``batch.get(("next", "stats", "valid"))`` (the fast path's batch builds no TensorDict for it)."""

    __slots__ = ("batch",)

    def __init__(self, batch: Any) -> None:
        self.batch = batch

    def get(self, key: str | tuple[str, ...]) -> Any:
        return self.batch.get(("next", key) if isinstance(key, str) else ("next", *key))


def trial_records(next_td: TensorDictBase | NextEntries, pursuit: bool, with_env: bool = False) -> list[dict[str, float]]:
    """One record per trial that ended at this step (env order): rates and normalized steps.

    Navigation: success = share of the team's agents that reached the target (paper 4.1).
    Pursuit: success = 1 if any predator captured the prey (paper 4.2). hit_mine, collision
    and timeout are shares of agents in both tasks. Normalized step = steps / shortest
    distance, over the successful agents. ``with_env``: each record also holds ``"env"``,
    the index of its field (batched seeds: the seed). ``next_td``: the step's ``"next"``
    entries, anything whose ``get`` takes the nested ``("stats", name)`` keys (a TensorDict,
    or :class:`NextEntries` of a collector batch).
    """
    valid = next_td.get(("stats", "valid")).reshape(-1)
    if not bool(valid.any()):
        return []
    idx = valid.nonzero().squeeze(-1)
    outcome = next_td.get(("stats", "outcome")).reshape(valid.shape[0], -1)[idx].cpu()
    steps = next_td.get(("stats", "steps")).reshape(valid.shape[0], -1)[idx].cpu().double()
    dist = next_td.get(("stats", "start_dist")).reshape(valid.shape[0], -1)[idx].cpu().double()
    ok = outcome == Outcome.SUCCESS
    share = lambda code: (outcome == code).double().mean(-1)  # noqa: E731
    success = ok.any(-1).double() if pursuit else ok.double().mean(-1)
    mine, coll, tout = share(Outcome.MINE), share(Outcome.COLLISION), share(Outcome.TIMEOUT)
    nstep = torch.where(ok, steps / dist.clamp_min(1.0), 0.0)
    out = []
    envs = idx.tolist() if with_env else None
    for i in range(idx.numel()):
        out.append(
            {
                **({"env": envs[i]} if with_env else {}),
                "success": float(success[i]),
                "hit_mine": float(mine[i]),
                "collision": float(coll[i]),
                "timeout": float(tout[i]),
                "nstep_sum": float(nstep[i].sum()),
                "nstep_count": int(ok[i].sum()),
            }
        )
    return out


def episode_records(next_td: TensorDictBase, returns: torch.Tensor, lengths: torch.Tensor, success_return: float | None) -> list[dict[str, float]]:
    """Gym: one record per episode that ended at this step (env order), from the running sums.

    ``returns`` / ``lengths`` ``[num_envs]`` already include this step; the ended entries are
    zeroed here (the next episode starts). ``success``: return >= ``success_return`` (nan if None).
    """
    done = next_td.get("done").reshape(-1)
    if not bool(done.any()):
        return []
    idx = done.nonzero().squeeze(-1)
    out = []
    for i in idx.tolist():
        r = float(returns[i])
        rec = {"success": math.nan if success_return is None else float(r >= success_return), "return": r, "length": float(lengths[i])}
        out.append({"hit_mine": 0.0, "collision": 0.0, "timeout": 0.0, "nstep_sum": 0.0, "nstep_count": 0, **rec})
    returns[idx] = 0.0
    lengths[idx] = 0.0
    return out


@dataclasses.dataclass
class TrainResult:
    status: str  # "completed" | "interrupted"
    run_dir: Path
    trials: int
    env_steps: int
    checkpoint: Path | None
    rows: list[dict[str, float]]


class _StopRequested(Exception):
    pass


# ============================================================================================
# The trainer
# ============================================================================================


def make_trainer(cfg: TrainConfig, run_dir: str | os.PathLike[str], **kwargs: Any) -> FalconTrainer:
    """The trainer of ``cfg.algo``: :class:`FalconTrainer` or :class:`~torchrl_falcon.dqn.DQNTrainer`."""
    if cfg.algo == "dqn":
        from torchrl_falcon.dqn import DQNTrainer

        return DQNTrainer(cfg, run_dir, **kwargs)
    return FalconTrainer(cfg, run_dir, **kwargs)


class FalconTrainer:
    """Runs one training run of ``cfg`` in ``run_dir`` (new, or resumed from its checkpoint).

    The loop, trial statistics, metrics, TensorBoard, checkpoints and progress bar serve every
    learner: a subclass (:class:`~torchrl_falcon.dqn.DQNTrainer`) overrides only the
    learner hooks (``_build_learner``, ``_learn``, ``_account_learner``, ``_set_exploration``,
    ``_epsilon``, ``_model_size``, ``_log_learner``, ``_bar_learner``, ``_learner_state``,
    ``_load_learner_state``).

    Args:
        cfg: validated :class:`TrainConfig`.
        run_dir: the run directory (created by :func:`new_run_dir`, or an existing one to
            resume).
        resume: load ``run_dir/checkpoints/checkpoint.pt`` and continue.
        quiet: no progress bar; one log line per block instead.
        callbacks: ``fn(trainer)`` called after every env step (at a consistent state);
            may call :meth:`request_stop` (or raise ``KeyboardInterrupt``) to stop with a
            checkpoint.
        handle_sigint: the first Ctrl-C stops at the next step boundary with a checkpoint.
    """

    #: Whether the training loop needs autograd (DQN's gradient updates); FALCON learns without it.
    needs_grad = False

    def __init__(
        self,
        cfg: TrainConfig,
        run_dir: str | os.PathLike[str],
        *,
        resume: bool = False,
        quiet: bool = False,
        callbacks: Sequence[Callable[[FalconTrainer], None]] = (),
        handle_sigint: bool = True,
        stream: Any = None,
    ) -> None:
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.quiet = quiet
        self.callbacks = list(callbacks)
        self.handle_sigint = handle_sigint
        self.stream = stream if stream is not None else sys.stderr
        self._stop_reason: str | None = None

        torch.set_num_threads(cfg.run.threads)
        seed_everything(cfg.run.seed)
        self.env = make_env(cfg)
        self._build_learner()  # policy, loss, collector
        self.pursuit = cfg.env.task == "pursuit"
        self.gym = cfg.env.kind == "gym"
        self.n_seeds = cfg.run.seeds
        self.metrics_columns = GYM_METRICS_COLUMNS if self.gym else (SEEDS_METRICS_COLUMNS if self.n_seeds > 1 else METRICS_COLUMNS)
        self._action_key = "action" if self.gym else ("agents", "action")
        if self.gym:  # running sums of the episodes in flight
            n = int(self.env.batch_size.numel()) or 1
            self._ep_return = torch.zeros(n, dtype=torch.float64)
            self._ep_length = torch.zeros(n, dtype=torch.float64)
        self.evaluator = None
        if cfg.eval.every:
            from torchrl_falcon.evaluation import Evaluator

            # run.seeds > 1: one copy of the held-out fields per seed (Evaluator.evaluate_seeds)
            self.evaluator = Evaluator(cfg, transform=getattr(self.env, "transform", None), seeds=self.n_seeds)

        # counters (all in the checkpoint)
        self.trials = 0
        self.env_steps = 0
        self.decisions = 0
        self.wall_s = 0.0
        self.block = BlockStats()
        self.next_image_trial = cfg.logger.image_every_trials or 0
        self.next_checkpoint_trial = cfg.checkpoint.every_trials or 0
        self.rows: list[dict[str, float]] = []
        # run.seeds > 1: trials and the current block per seed (self.trials: the slowest seed's)
        self.seed_trials = [0] * self.n_seeds
        self._seeds_frozen: tuple[bool, ...] | None = None  # the seeds at their budget, as last frozen
        self._eps_set: tuple[int, float] | None = None  # (trials, policy epsilon) at the last epsilon set
        self.seed_blocks = [BlockStats() for _ in range(self.n_seeds)]
        self._image_due = False
        self.next_eval = cfg.eval.every  # trials/episodes or env steps (eval.unit)
        self.eval_rows: list[dict[str, float]] = []
        # run.seeds > 1 with eval.unit trials: each seed's last evaluated point (each seed is
        # evaluated at its own trial count: _due_seeds)
        self.seed_last_eval = [0] * self.n_seeds

        self.checkpoint_path = self.run_dir / CHECKPOINT_NAME
        self.metrics_path = self.run_dir / "metrics.csv"
        self.eval_path = self.run_dir / EVAL_NAME
        self._run_lock = run_guard.RunLock(self.run_dir, create=not resume)  # one process per run dir; drops stale tmp files
        if resume:
            self.load(self.checkpoint_path)
        else:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            save_config(cfg, self.run_dir / "config.yaml")
        provenance.record(self.run_dir)  # the commit and versions of this start (each resume adds one)
        self._truncate_metrics()
        self.logger = self._make_logger() if cfg.logger.tensorboard else None

    # ------------------------------------------------------------------ the loop
    def train(self) -> TrainResult:
        """Train until ``run.trials`` trials (gym: ``run.env_steps`` steps if set); returns how it ended."""
        cfg = self.cfg
        total = math.inf if self.gym and cfg.run.env_steps else cfg.run.trials
        pbar = self._progress_bar()
        old_handler = self._install_sigint()
        status = "completed"
        t_last = time.perf_counter()
        grad_before = torch.is_grad_enabled()
        torch.set_grad_enabled(self.needs_grad)  # FALCON: no autograd anywhere in the loop (no per-call no_grad contexts)
        try:
            collector = iter(self.collector)
            while not self._finished(total):
                batch = next(collector)                    # sense + act (every env, one step)
                metrics = self._learn(batch)               # learn (FALCON: TD target + ART, in place)
                self._account(batch, metrics, total)       # trials ended, blocks, epsilon
                now = time.perf_counter()
                self.block.wall_s += now - t_last
                self.wall_s += now - t_last
                if self.n_seeds > 1:
                    for b in self.seed_blocks:
                        b.wall_s += now - t_last
                    self._end_seed_blocks(total)  # rows per seed
                t_last = now
                if self.n_seeds == 1 and (self.block.trials >= cfg.logger.block_trials or (
                    self._finished(total) and self.block.trials
                )):  # a last, partial block only if an episode ended in it (no row of nan means)
                    self._end_block()
                if self._per_seed_eval:
                    due = self._due_seeds(total)
                    if due:
                        self.evaluate(seeds=due)
                        t_last = time.perf_counter()  # evaluation time is not training time
                elif self._eval_due():
                    self.evaluate()
                    t_last = time.perf_counter()  # evaluation time is not training time
                if self._checkpoint_due(total):
                    self.save()
                if pbar is not None and (self.env_steps % cfg.logger.progress_every_steps == 0 or self._finished(total)):
                    self._update_bar(pbar)
                self._run_callbacks()
                if self._stop_reason is not None:
                    raise _StopRequested
            if self._per_seed_eval:
                due = self._due_seeds(total)  # every seed was evaluated at its budget when it got there
                if due:
                    self.evaluate(seeds=due)
            elif self.evaluator is not None and self._eval_point() not in {r[self._eval_unit_key()] for r in self.eval_rows}:
                self.evaluate()  # a completed run ends with an evaluation
            self.save()
        except CapacityError:
            # falcon.max_nodes reached (capacity_policy error): keep what was learned; the
            # failed step's learning may be partial, so this is a record, not a resume point.
            self.save()
            raise
        except _StopRequested:
            status = "interrupted"
            self.save()
            self._say(
                f"{self._stop_reason}: stopped at trial {self.trials} (step {self.env_steps}); "
                f"checkpoint saved to {self.checkpoint_path}; continue with --resume {self.run_dir}"
            )
        finally:
            torch.set_grad_enabled(grad_before)
            self._restore_sigint(old_handler)
            if pbar is not None:
                pbar.close()
            if self.logger is not None:
                self._log_hparams()
                self.logger.experiment.flush()
                self.logger.experiment.close()
            self.collector.shutdown(close_env=False)
            self._run_lock.release()  # last: the run dir is ours until every file is closed
        if status == "completed":
            self._say(f"done: {self.trials} {'episodes' if self.gym else 'trials'} in {self.wall_s:.1f} s; "
                      f"{self._last_block_text()}run dir {self.run_dir}")
        return TrainResult(status, self.run_dir, self.trials, self.env_steps, self.checkpoint_path, list(self.rows))

    def _last_block_text(self) -> str:
        """What the last block reached, for the closing line: its success (the mean of every seed's
        last block with batched seeds), or its mean return where success is undefined (a gym env
        without ``env.success_return``); empty when no block ended."""
        if not self.rows:
            return ""
        last = {int(r.get("seed", 0)): r for r in self.rows}  # each seed's last row
        seeds = f" (mean over {len(last)} seeds)" if self.n_seeds > 1 else ""
        success = sum(r["success"] for r in last.values()) / len(last)
        if not math.isnan(success):
            return f"last block success {100 * success:.1f}%{seeds}; "
        ret = sum(r.get("return", math.nan) for r in last.values()) / len(last)
        return "" if math.isnan(ret) else f"last block return {ret:.3f}{seeds}; "

    @property
    def trials_per_seed(self) -> list[int]:
        """Completed (counted) trials of each seed: ``[trials]`` for one seed (``run.seeds``)."""
        return list(self.seed_trials) if self.n_seeds > 1 else [self.trials]

    def request_stop(self, reason: str = "stop requested") -> None:
        """Stop at the next step boundary, with a checkpoint (what Ctrl-C does)."""
        self._stop_reason = reason

    def _finished(self, total: float) -> bool:
        if self.gym and self.cfg.run.env_steps:
            return self.env_steps >= self.cfg.run.env_steps
        return self.trials >= total

    # ------------------------------------------------------------------ evaluation
    def _eval_unit_key(self) -> str:
        return "env_steps" if self.cfg.eval.unit == "env_steps" else "trials"

    def _eval_point(self) -> int:
        return self.env_steps if self.cfg.eval.unit == "env_steps" else self.trials

    def _eval_due(self) -> bool:
        if self.evaluator is None or self._eval_point() < self.next_eval:
            return False
        while self.next_eval <= self._eval_point():
            self.next_eval += self.cfg.eval.every
        return True

    @property
    def _per_seed_eval(self) -> bool:
        """Batched seeds evaluated at their own trial counts (``run.seeds > 1``, ``eval.unit: trials``)."""
        return self.evaluator is not None and self.n_seeds > 1 and self.cfg.eval.unit != "env_steps"

    def _due_seeds(self, total: float) -> dict[int, int]:
        """``{seed: evaluation point}`` for the seeds due now (``run.seeds > 1``, ``eval.unit: trials``).

        A seed is due when its own completed trials reach its next multiple of ``eval.every``,
        or its budget (``run.trials``: the run's final evaluation, for that seed, the moment it
        finishes). The seeds' fields run in lockstep, so a seed with shorter trials reaches a
        point earlier; evaluating it then (not when the slowest seed gets there) keeps every
        evaluation at exactly the training the point says (``seed_trials == trials``).
        """
        due: dict[int, int] = {}
        every = self.cfg.eval.every
        for k, t in enumerate(self.seed_trials):
            # the budget, or the last multiple of eval.every reached (one field per seed: t itself)
            point = int(total) if t >= total else t - t % every
            if point > self.seed_last_eval[k]:
                due[k] = point
                self.seed_last_eval[k] = point
        return due

    def evaluate(self, seeds: dict[int, int] | None = None) -> dict[str, float] | list[dict[str, float]]:
        """Greedy evaluation on the held-out episodes now (``evaluation.Evaluator``); logged and returned.

        ``run.seeds > 1``: the seeds' networks on the same held-out fields, in one batched
        pass (:meth:`Evaluator.evaluate_seeds` with :meth:`_greedy_policy`); one row per seed
        (``seed``, ``trials`` = the evaluation point, ``seed_trials`` = that seed's own trials),
        returned as a list; TensorBoard ``eval/<name>/seed_<k>``. ``seeds``: ``{seed: point}``,
        only those seeds, each row at its own point (the training loop's per-seed evaluation,
        :meth:`_due_seeds`); None: every seed now (``trials`` = the slowest seed's trials).
        """
        if self.evaluator is None:
            raise RuntimeError("evaluation is off (eval.every: 0)")
        if seeds is not None and self.n_seeds == 1:
            raise ValueError("evaluate(seeds=...) needs run.seeds > 1")
        order = list(range(self.n_seeds)) if seeds is None else sorted(seeds)
        with self._greedy_policy() as policy:
            if self.n_seeds > 1:
                results = self.evaluator.evaluate_seeds(policy, self._eval_generators(), only=None if seeds is None else order)
            else:
                results = [self.evaluator.evaluate(policy, self._eval_generators())]
        rows = []
        for k, res in zip(order, results, strict=True):
            if self.n_seeds > 1:
                point = self.trials if seeds is None else seeds[k]
                lead = {"seed": k, "trials": point, "seed_trials": self.seed_trials[k]}
            else:
                lead = {"trials": self.trials}
            rows.append({**lead, "env_steps": self.env_steps, **res})
        cols = self._eval_columns()
        self.eval_rows.extend(rows)
        with self.eval_path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=cols)
            for row in rows:
                w.writerow({k: _fmt_num(row[k]) for k in cols})
        for row in rows:
            suffix = f"/seed_{row['seed']}" if self.n_seeds > 1 else ""
            if self.logger is not None:
                step = row["trials"] if self.n_seeds > 1 else self._tb_step()  # batched seeds: minefield only
                for key, tag in (("success_rate", "eval/success_rate"), ("normalized_step", "eval/normalized_step"),
                                 ("return", "eval/return"), ("length", "eval/length")):
                    if not math.isnan(row[key]):
                        self.logger.log_scalar(tag + suffix, row[key], step)
            if self.quiet:
                ns, sr = row["normalized_step"], row["success_rate"]
                self._say(
                    (f"seed {row['seed']:>3d}  " if self.n_seeds > 1 else "")
                    + f"eval at {row['trials']} {'episodes' if self.gym else 'trials'} / {self.env_steps} steps: "
                    f"success {'n/a' if math.isnan(sr) else f'{100 * sr:.1f}%'}  return {row['return']:.3f}  "
                    f"length {row['length']:.1f}" + ("" if math.isnan(ns) else f"  norm_step {ns:.3f}")
                )
        return rows if self.n_seeds > 1 else rows[0]

    def _eval_columns(self) -> tuple[str, ...]:
        """``eval.csv``'s columns: ``EVAL_COLUMNS``, or ``SEEDS_EVAL_COLUMNS`` with ``run.seeds > 1``."""
        from torchrl_falcon.evaluation import EVAL_COLUMNS, SEEDS_EVAL_COLUMNS

        return SEEDS_EVAL_COLUMNS if self.n_seeds > 1 else EVAL_COLUMNS

    def _tb_step(self) -> int:
        """TensorBoard x-axis: trials (minefield) or env steps (gym)."""
        return self.env_steps if self.gym else self.trials

    # ------------------------------------------------------------------ per step
    def _account(self, batch: TensorDictBase, metrics: TensorDictBase, total: int) -> None:
        flat = flatten_transitions(batch)
        if self.n_seeds > 1:
            return self._account_seeds(flat, metrics, total)
        self.env_steps += 1
        active = flat.get(("agents", "mask"), None)
        if active is None:
            n_dec = int(flat.get(self._action_key).numel())
        else:
            n_dec = int(active) if active.numel() == 1 else int(active.sum())
        self.decisions += n_dec
        b = self.block
        b.decisions += n_dec
        b.env_steps += 1
        self._account_learner(metrics)
        for rec in self._episode_records(flat):
            if self.trials >= total:
                break  # several fields may finish in the last step: count only `total` trials
            self.trials += 1
            b.add_trial(rec, episode=self.gym)
            if self.next_image_trial and self.trials >= self.next_image_trial:
                self._image_due = True
        self._set_exploration()

    def _account_seeds(self, flat: TensorDictBase, metrics: TensorDictBase, total: int) -> None:
        """``run.seeds > 1``: every seed (field) counts its own trials, up to ``run.trials`` each."""
        self.env_steps += 1
        per_seed = flat.get(("agents", "mask")).reshape(self.n_seeds, -1).sum(-1).tolist()
        n_dec = sum(per_seed)
        self.decisions += n_dec
        self.block.decisions += n_dec
        self.block.env_steps += 1
        self._account_learner(metrics)  # learner sums over all seeds (TensorBoard falcon/*)
        for b, d in zip(self.seed_blocks, per_seed, strict=True):
            b.decisions += d
            b.env_steps += 1
        ended = any_true(flat.get(("next", "stats", "valid")))
        for rec in trial_records(NextEntries(flat), self.pursuit, with_env=True) if ended else ():
            k = rec["env"]
            if self.seed_trials[k] >= total:
                continue  # this seed is done; its field runs on until every seed is
            self.seed_trials[k] += 1
            self.seed_blocks[k].add_trial(rec)
        self.trials = min(self.seed_trials)
        if self.next_image_trial and self.trials >= self.next_image_trial:
            self._image_due = True
        self._freeze_finished_seeds()
        self._set_exploration()

    def _block_row(self, b: BlockStats, trials: int, nodes: float, epsilon: float, **lead: Any) -> dict[str, Any]:
        """One metrics.csv row for block ``b`` (``lead``: columns before ``trials``, e.g. ``seed``)."""
        return {
            **lead,
            "trials": trials,
            **b.rates(),
            "nodes": nodes,
            "epsilon": epsilon,
            "wall_s": self.wall_s,
            "env_steps": self.env_steps,
            "decisions_per_s": b.decisions / b.wall_s if b.wall_s > 0 else math.nan,
        }

    def _end_seed_blocks(self, total: int) -> None:
        """``run.seeds > 1``: a metrics row for every seed whose block is full (or whose budget is done)."""
        every = self.cfg.logger.block_trials
        nodes = None
        wrote = None
        for k, b in enumerate(self.seed_blocks):
            if not (b.trials >= every or (self.seed_trials[k] >= total and b.trials)):
                continue
            if nodes is None:
                nodes = self._seed_model_sizes()
            row = self._block_row(b, self.seed_trials[k], nodes[k], self._seed_epsilon(k), seed=k)
            self.rows.append(row)
            self._write_row(row)
            if self.logger is not None:
                log, step = self.logger.log_scalar, row["trials"]
                for key in ("success", "hit_mine", "collision", "timeout"):
                    log(f"train/{key}_rate/seed_{k}", row[key], step)
                if not math.isnan(row["normalized_step"]):
                    log(f"train/normalized_step/seed_{k}", row["normalized_step"], step)
                log(f"policy/epsilon/seed_{k}", row["epsilon"], step)
            if self.quiet:
                self._say(f"seed {k:>3d}  " + self._row_text(row))
            self.seed_blocks[k] = BlockStats()
            wrote = row
        if wrote is not None and self.logger is not None:  # learner sums over all seeds since the last rows
            self._log_learner(self.logger.log_scalar, self.trials, wrote)
            self.block = BlockStats()

    def _episode_records(self, flat: TensorDictBase) -> list[dict[str, float]]:
        """Records of the trials (gym: episodes) that ended at this step."""
        if not self.gym:
            if not any_true(flat.get(("next", "stats", "valid"))):
                return []  # the usual step (no trial ended): no "next" group read (the fast path builds none)
            return trial_records(NextEntries(flat), self.pursuit)
        nxt = flat.get("next")
        self._ep_return += nxt.get("reward").reshape(-1).to(torch.float64).cpu()
        self._ep_length += 1
        return episode_records(nxt, self._ep_return, self._ep_length, self.cfg.env.success_return)

    # ------------------------------------------------------------------ learner hooks (FALCON)
    def _build_learner(self) -> None:
        """Set ``self.policy`` (what the collector runs), ``self.loss`` and ``self.collector``."""
        self.policy = make_policy(self.cfg, self.env)
        self.loss = make_loss(self.cfg, self.policy)
        self.collector = make_collector(self.cfg, self.env, self.policy, self._pre_reset)
        self.propagation = None  # the propagation options (docs/results.md section 6), off by default
        if self.cfg.propagation.enabled:
            from torchrl_falcon.value_propagation import ValuePropagation

            self.propagation = ValuePropagation(self.loss, self.cfg.propagation, seed=self.cfg.run.seed + 3)

    def _learn(self, batch: TensorDictBase) -> Any:
        """Learn from one collector batch; returns the learner's sums (:meth:`FalconLoss.summary`).

        ``FalconLoss.learn`` reads the collector's batch, a TensorDict or the fast path's
        ``Transition``, and no metrics TensorDict is built per step.
        """
        if self.propagation is not None:
            m = self.propagation(batch)
            return {
                "td_error_abs_sum": float(m["td_error_abs"] * m["num_updates"]),
                "num_updates": int(m["num_updates"]),
                "nodes_created": int(m["nodes_created"]),
                "q_clipped": int(m["q_clipped"]),
            }
        return self.loss.summary(self.loss.learn(batch))

    def _account_learner(self, metrics: Any) -> None:
        b = self.block
        b.abs_td_error += metrics["td_error_abs_sum"]
        b.updates += metrics["num_updates"]
        b.nodes_created += metrics["nodes_created"]
        b.q_clipped += metrics["q_clipped"]

    def _freeze_finished_seeds(self) -> None:
        """``run.seeds > 1``: a seed at its budget (``run.trials``) learns nothing more, so its networks
        (checkpoint, final evaluation) are a single run's at its budget; its field keeps stepping
        until the slowest seed is done (after a step and after a load)."""
        if self.n_seeds == 1:
            return
        done = tuple(t >= self.cfg.run.trials for t in self.seed_trials)
        if done != self._seeds_frozen:
            self._seeds_frozen = done
            self._freeze_seeds(done)

    def _freeze_seeds(self, done: tuple[bool, ...]) -> None:
        """Freeze the networks of the seeds marked in ``done`` (FALCON: :meth:`TDFalcon.freeze_networks`)."""
        policy = self.policy
        n = policy.n_agents
        flags = torch.tensor(done, dtype=torch.bool, device=policy.falcon.art.device).reshape(-1, 1, 1).expand(-1, n, 1)
        nets = policy.to_networks(flags)  # seed k's fields -> its networks ([N, rows, 1])
        policy.falcon.freeze_networks(nets.reshape(nets.shape[0], -1).any(-1))

    def _set_exploration(self) -> None:
        """Bring epsilon up to date with the counters (after every step and after a load).

        ``run.seeds > 1``: each seed's epsilon from its own completed trials."""
        if self.n_seeds > 1:
            value = self.cfg.epsilon.value
            self.policy.epsilon = [value(t) for t in self.seed_trials]
            return
        # It changes at most once per trial (the schedule is a function of the trial count):
        # skip the setter (an nn.Module attribute, the largest per-step cost of the accounting)
        # while both the trial count and the policy's (float32) value are what they were after
        # the last set.
        last = self._eps_set
        if last is not None and last[0] == self.trials and last[1] == self.policy.epsilon:
            return
        self.policy.epsilon = self.cfg.epsilon.value(self.trials)
        self._eps_set = (self.trials, self.policy.epsilon)

    def _epsilon(self) -> float:
        if self.n_seeds > 1:
            return sum(self.cfg.epsilon.value(t) for t in self.seed_trials) / self.n_seeds
        return self.cfg.epsilon.value(self.trials)

    def _seed_epsilon(self, k: int) -> float:
        """``run.seeds > 1``: seed ``k``'s epsilon (its metrics rows' ``epsilon`` column)."""
        return self.cfg.epsilon.value(self.seed_trials[k])

    def _seed_model_sizes(self) -> list[float]:
        """``run.seeds > 1``: each seed's ``nodes`` column (mean committed nodes per network)."""
        return self.policy.num_nodes.to(torch.float64).reshape(self.n_seeds, -1).mean(-1).tolist()

    def _model_size(self) -> float:
        """The ``nodes`` column: mean committed nodes per network (nan for a learner without nodes)."""
        return float(self.policy.num_nodes.to(torch.float64).mean())

    def model_size(self) -> dict[str, Any]:
        """What the model holds: ``kind`` ('nodes' / 'parameters'), ``value``, ``floats``."""
        art = self.policy.falcon.art
        nodes = self.policy.num_nodes.to(torch.float64)
        return {"kind": "nodes", "value": float(nodes.mean()), "floats": float(nodes.sum()) * art.total_width}

    def _log_learner(self, log: Callable[[str, float, int], Any], step: int, row: dict[str, float]) -> None:
        b = self.block
        nodes = self.policy.num_nodes.to(torch.float64)
        log("falcon/num_nodes", row["nodes"], step)
        if not self.policy.shared and nodes.numel() > 1:
            for i, v in enumerate(nodes.tolist()):
                log(f"falcon/num_nodes/agent_{i}", v, step)
        log("falcon/abs_td_error", b.abs_td_error / max(b.updates, 1), step)
        log("falcon/nodes_created", b.nodes_created, step)
        log("falcon/q_clipped", b.q_clipped, step)

    def _bar_learner(self) -> dict[str, str]:
        return {"eps": f"{self.policy.epsilon:.3f}", "nodes": f"{float(self.policy.num_nodes.double().mean()):.0f}"}

    @contextlib.contextmanager
    def _greedy_policy(self):
        """The policy without exploration, for evaluation (epsilon restored afterwards).

        The evaluation hook of every learner. ``run.seeds = 1``: a policy of the held-out
        batch ``[W]``. ``run.seeds = S > 1``: a batched greedy policy over a seed dim, reading
        ``[S, W]`` (row k: seed k's copy of the fields) and writing ``("agents", "action")``
        ``[S, W, n]`` from seed k's networks (FALCON: :class:`SeedBatchedGreedy`; see
        ``evaluation.py``'s module doc for the contract).
        """
        eps = self.policy.epsilons
        self.policy.epsilon = 0.0
        try:
            yield SeedBatchedGreedy(self.policy) if self.n_seeds > 1 else self.policy
        finally:
            self.policy.epsilon = eps

    def _eval_generators(self) -> list[torch.Generator]:
        """The learner's own generators (tie breaks), restored after an evaluation."""
        return [self.policy.falcon.generator]

    def _learner_state(self) -> dict[str, Any]:
        """Checkpoint entries besides ``policy`` (FALCON: the propagation options' buffers, if on)."""
        if self.propagation is None:
            return {}
        return {"propagation": self.propagation.state_dict()}

    def _check_learner_state(self, data: dict[str, Any], path: str | os.PathLike[str]) -> None:
        """Check the learner's checkpoint entries before anything is restored (raise ``CheckpointError``).

        FALCON's networks are checked by their own ``load_state_dict`` and
        ``run_guard.verify_derived_state``; a learner with counters of its own checks them here.
        """

    def _load_learner_state(self, data: dict[str, Any], path: str | os.PathLike[str]) -> None:
        if self.propagation is None:
            return
        state = data.get("propagation")
        if state is None:
            raise CheckpointError(f"checkpoint {path}: no 'propagation' entry (written with the propagation options off); cannot resume this run from it")
        try:
            self.propagation.load_state_dict(state)
        except (KeyError, ValueError, RuntimeError) as exc:
            raise CheckpointError(f"checkpoint {path}: the propagation buffers do not fit this config ({_one_line(exc)})") from exc

    def _pre_reset(self, env: MinefieldEnv, step_td: TensorDictBase) -> None:
        """After a step, before reset: render a field whose trial just ended, if an image is due."""
        if not self._image_due or self.logger is None:
            return
        valid = step_td.get(("next", "stats", "valid")).reshape(-1)
        if not bool(valid.any()):
            return
        field = int(valid.nonzero()[0, 0])
        img = env.render(index=field, mode="rgb_array", cell=self.cfg.logger.image_cell)
        step = self.trials + 1
        self.logger.experiment.add_image("field/trails", img, global_step=step, dataformats="HWC")
        self._image_due = False
        every = self.cfg.logger.image_every_trials
        while self.next_image_trial <= step:
            self.next_image_trial += every

    def _end_block(self) -> None:
        if self.gym:
            return self._end_block_gym()
        b = self.block
        row = self._block_row(b, self.trials, self._model_size(), self._epsilon())
        self.rows.append(row)
        self._write_row(row)
        if self.logger is not None:
            step = self.trials
            log = self.logger.log_scalar
            log("train/success_rate", row["success"], step)
            log("train/hit_mine_rate", row["hit_mine"], step)
            log("train/collision_rate", row["collision"], step)
            log("train/timeout_rate", row["timeout"], step)
            if not math.isnan(row["normalized_step"]):
                log("train/normalized_step", row["normalized_step"], step)
            self._log_learner(log, step, row)
            log("policy/epsilon", row["epsilon"], step)
            if not math.isnan(row["decisions_per_s"]):
                log("perf/decisions_per_s", row["decisions_per_s"], step)
        if self.quiet:
            self._say(self._row_text(row))
        self.block = BlockStats()

    def _end_block_gym(self) -> None:
        b = self.block
        t = b.trials if b.trials else math.nan  # a last row at the budget may hold no finished episode
        row = {
            "episodes": self.trials,
            "return": b.return_sum / t,
            "length": b.length_sum / t,
            "success": b.success / t,  # nan without env.success_return
            "nodes": self._model_size(),
            "epsilon": self._epsilon(),
            "wall_s": self.wall_s,
            "env_steps": self.env_steps,
            "decisions_per_s": b.decisions / b.wall_s if b.wall_s > 0 else math.nan,
        }
        self.rows.append(row)
        self._write_row(row)
        if self.logger is not None:
            step, log = self.env_steps, self.logger.log_scalar
            for key, tag in (("return", "train/return"), ("length", "train/length"), ("success", "train/success_rate")):
                if not math.isnan(row[key]):
                    log(tag, row[key], step)
            self._log_learner(log, step, row)
            log("policy/epsilon", row["epsilon"], step)
            if not math.isnan(row["decisions_per_s"]):
                log("perf/decisions_per_s", row["decisions_per_s"], step)
        if self.quiet:
            self._say(
                f"episodes {row['episodes']:>6d}  steps {row['env_steps']:>8d}  return {row['return']:8.3f}  "
                f"length {row['length']:6.1f}  " + ("" if math.isnan(row["success"]) else f"success {100 * row['success']:5.1f}%  ")
                + f"{_nodes_text(row['nodes'])}eps {row['epsilon']:.3f}  {row['decisions_per_s']:7.0f} steps/s  {row['wall_s']:7.1f} s"
            )
        self.block = BlockStats()

    def _checkpoint_due(self, total: int) -> bool:
        every = self.cfg.checkpoint.every_trials
        if not self.cfg.checkpoint.enabled or not every or self.trials >= total:
            return False
        if self.trials >= self.next_checkpoint_trial:
            while self.next_checkpoint_trial <= self.trials:
                self.next_checkpoint_trial += every
            return True
        return False

    def _run_callbacks(self) -> None:
        for cb in self.callbacks:
            try:
                cb(self)
            except KeyboardInterrupt:
                self.request_stop("interrupted (KeyboardInterrupt)")

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        return {
            "trainer": {
                "trials": self.trials,
                "env_steps": self.env_steps,
                "decisions": self.decisions,
                "wall_s": self.wall_s,
                "block": dataclasses.asdict(self.block),
                "next_image_trial": self.next_image_trial,
                "next_checkpoint_trial": self.next_checkpoint_trial,
                "image_due": self._image_due,
                "rows": [dict(r) for r in self.rows],
                "next_eval": self.next_eval,
                "eval_rows": [dict(r) for r in self.eval_rows],
                **(
                    {"seed_trials": list(self.seed_trials), "seed_blocks": [dataclasses.asdict(b) for b in self.seed_blocks],
                     "seed_last_eval": list(self.seed_last_eval)}
                    if self.n_seeds > 1
                    else {}
                ),
            },
            "policy": self.policy.state_dict(),
            "collector": self._collector_state(),
            "rng": {
                "torch": torch.get_rng_state(),
                "python": random.getstate(),
                "numpy": np.random.get_state(),
            },
            "config": to_dict(self.cfg),
            **self._learner_state(),
        }

    def save(self, path: str | os.PathLike[str] | None = None) -> Path | None:
        """Write the checkpoint atomically (the previous one is kept as ``.prev``)."""
        if not self.cfg.checkpoint.enabled and path is None:
            return None
        if self.logger is not None:
            # The events up to this checkpoint reach the disk first: a resume from it logs only
            # later steps again, so any of them still in the writer's queue when the process is
            # killed would be lost for good.
            self.logger.experiment.flush()
        with run_guard.signals_deferred():  # a Ctrl-C/SIGTERM during the write waits for it
            return save_checkpoint(self.state_dict(), Path(path) if path is not None else self.checkpoint_path)

    def load(self, path: str | os.PathLike[str]) -> None:
        """Continue from a checkpoint (raises ``CheckpointError`` with what is wrong)."""
        data = load_checkpoint(path, map_location=self.cfg.run.device, required_keys=_REQUIRED_KEYS)
        # A valid digest proves the file is what was saved, not that it makes sense: check every
        # entry the resume indexes before anything is restored or written (checkpoint_schema).
        check_training_state(data, path, columns=self.metrics_columns, eval_columns=self._eval_columns(),
                             n_seeds=self.n_seeds, gym=self.gym,
                             collector=not self.gym and isinstance(self.collector, FalconCollector))
        self._check_learner_state(data, path)
        run_guard.check_resume_config(data["config"], self.cfg, path)  # same run: only run.trials & co. may change
        try:
            run_guard.verify_derived_state(data["policy"], path)  # cached template norms match the templates
            self.policy.load_state_dict(data["policy"])
        except CheckpointError:
            raise
        except (RuntimeError, ValueError, TypeError, KeyError, IndexError) as exc:  # e.g. tensors that do not broadcast
            raise CheckpointError(f"checkpoint {path}: the networks do not fit this config ({_one_line(exc)})") from exc
        t = data["trainer"]
        self.trials, self.env_steps, self.decisions = int(t["trials"]), int(t["env_steps"]), int(t["decisions"])
        self.wall_s = float(t["wall_s"])
        self.block = BlockStats(**t["block"])
        self.next_image_trial = int(t["next_image_trial"])
        self.next_checkpoint_trial = int(t["next_checkpoint_trial"])
        self._image_due = bool(t["image_due"])
        self.rows = [dict(r) for r in t["rows"]]
        self.next_eval = int(t.get("next_eval", self.cfg.eval.every))
        self.eval_rows = [dict(r) for r in t.get("eval_rows", [])]
        if self.n_seeds > 1:
            self.seed_trials = [int(v) for v in t["seed_trials"]]
            self.seed_blocks = [BlockStats(**b) for b in t["seed_blocks"]]
            # checkpoints before per-seed evaluation: every seed at the run's last point
            self.seed_last_eval = [int(v) for v in t.get("seed_last_eval", [self.next_eval - self.cfg.eval.every] * self.n_seeds)]
        if self.gym:
            self._say("note: a gym env's state cannot be checkpointed; the episode in flight restarts")
        elif isinstance(self.collector, FalconCollector):
            try:
                self.collector.load_state_dict(data["collector"])
            except (KeyError, ValueError, RuntimeError, TypeError, AttributeError, IndexError) as exc:
                raise CheckpointError(f"checkpoint {path}: the env state does not fit this config ({_one_line(exc)})") from exc
        else:
            self._say("note: collector.kind='torchrl' cannot restore the trials in flight; they restart")
        self._load_learner_state(data, path)
        rng = data["rng"]
        torch.set_rng_state(rng["torch"])
        random.setstate(_as_random_state(rng["python"]))
        np.random.set_state(rng["numpy"])
        self._freeze_finished_seeds()
        self._set_exploration()
        if self.gym:
            self.collector.reset()  # new episodes (the env and running sums start afresh)

    def _collector_state(self) -> dict[str, Any]:
        if isinstance(self.collector, FalconCollector):
            return dict(self.collector.state_dict())
        return {}

    # ------------------------------------------------------------------ outputs
    def _make_logger(self):
        from torchrl.record.loggers import TensorboardLogger

        purge = self._purge_step() if self.trials > 0 or self.env_steps > 0 else None

        class _Logger(TensorboardLogger):
            """TensorboardLogger writing into the run dir; on resume, events after the checkpoint are purged."""

            def _create_experiment(self):
                from tensorboard.compat.proto.event_pb2 import Event, SessionLog
                from torch.utils.tensorboard import SummaryWriter

                writer = SummaryWriter(log_dir=os.path.join(self.log_dir, self.exp_name), purge_step=purge)
                # Both TensorBoard readers drop the events at and after a SessionLog.START's step,
                # but the web UI's (plugin_event_accumulator) takes the *first* START of a run
                # for its beginning and purges only from the second on. SummaryWriter writes a
                # START only with purge_step, so a run gets one at step 0 when it starts (the
                # one the UI's reader skips), and a resume one more at its purge step besides
                # SummaryWriter's: run dirs written before this START existed purge too (a
                # second START at the same step drops nothing more).
                start = Event(step=0 if purge is None else purge, wall_time=time.time(),
                              session_log=SessionLog(status=SessionLog.START))
                writer._get_file_writer().add_event(start)
                writer.flush()
                return writer

        return _Logger(exp_name=self.run_dir.name, log_dir=str(self.run_dir.parent))

    def _purge_step(self) -> int:
        """The first TensorBoard step a resume from the current state drops (and logs again).

        The checkpoint at step T is written after the events of step T: purge only later ones.
        Batched seeds log each seed's rows at its own trial count: the fastest seed's is the
        last step written before the checkpoint (purging from the slowest one's would drop the
        faster seeds' events for good: they are not logged again).
        """
        return (max(self.seed_trials) if self.n_seeds > 1 else self._tb_step()) + 1

    def _log_hparams(self) -> None:
        flat = flatten_keys(to_dict(self.cfg), _hparam_value)
        last = self.rows[-1] if self.rows else None
        metrics = {}
        if last is not None:
            if not math.isnan(last["success"]):  # nan: a gym env without env.success_return
                metrics["hparam/success_rate"] = last["success"]
            if not math.isnan(last.get("normalized_step", math.nan)):
                metrics["hparam/normalized_step"] = last["normalized_step"]
        metrics["hparam/trials"] = float(self.trials)
        if self.eval_rows:
            metrics["hparam/eval_return"] = self.eval_rows[-1]["return"]
            if not math.isnan(self.eval_rows[-1]["success_rate"]):
                metrics["hparam/eval_success_rate"] = self.eval_rows[-1]["success_rate"]
        # At the step a resume purges from (one past the last checkpoint's): every start of the
        # run (interrupted, finished, resumed when finished) logs them, and the next resume drops
        # the earlier ones, so the run shows its hparams once, with its latest metrics.
        step = self._purge_step()
        try:
            self.logger.experiment.add_hparams(flat, metrics, run_name=".", global_step=step)
        except TypeError:  # older torch: no global_step
            self.logger.experiment.add_hparams(flat, metrics, run_name=".")

    def _truncate_metrics(self) -> None:
        """Rewrite metrics.csv with exactly the rows of the current state (after a resume too)."""
        tmp = self.metrics_path.with_name(".metrics.csv.tmp")
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.metrics_columns)
            w.writeheader()
            for r in self.rows:
                w.writerow({k: _fmt_num(r[k]) for k in self.metrics_columns})
        os.replace(tmp, self.metrics_path)
        if self.evaluator is not None:
            tmp = self.eval_path.with_name(".eval.csv.tmp")
            with tmp.open("w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=self._eval_columns())
                w.writeheader()
                for r in self.eval_rows:
                    w.writerow({k: _fmt_num(r[k]) for k in self._eval_columns()})
            os.replace(tmp, self.eval_path)

    def _write_row(self, row: dict[str, float]) -> None:
        with self.metrics_path.open("a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.metrics_columns).writerow({k: _fmt_num(row[k]) for k in self.metrics_columns})

    def _row_text(self, row: dict[str, float]) -> str:
        ns = row["normalized_step"]
        return (
            f"trials {row['trials']:>6d}  success {100 * row['success']:5.1f}%  mine {100 * row['hit_mine']:5.1f}%  "
            f"collision {100 * row['collision']:5.1f}%  timeout {100 * row['timeout']:5.1f}%  "
            f"norm_step {'  n/a' if math.isnan(ns) else f'{ns:5.3f}'}  {_nodes_text(row['nodes'])}"
            f"eps {row['epsilon']:.3f}  {row['decisions_per_s']:7.0f} dec/s  {row['wall_s']:7.1f} s"
        )

    def _say(self, text: str) -> None:
        print(text, file=self.stream, flush=True)

    def _progress_bar(self):
        if self.quiet:
            return None
        from tqdm import tqdm

        if self.gym:
            steps = self.cfg.run.env_steps
            total, initial, unit = (steps, self.env_steps, "step") if steps else (self.cfg.run.trials, self.trials, "episode")
        else:
            total, initial, unit = self.cfg.run.trials, self.trials, "trial"
        return tqdm(
            total=total,
            initial=initial,
            unit=unit,
            desc=self.cfg.run.name,
            file=self.stream,
            dynamic_ncols=True,
        )

    def _update_bar(self, pbar) -> None:
        """The bar's figures: the running block's success (else the last block's), the learner's,
        the speed and the latest greedy evaluation; a figure not yet known is left out, not nan."""
        b = self.block
        last = self.rows[-1] if self.rows else {}
        success = b.success / b.trials if b.trials else last.get("success", math.nan)
        dps = b.decisions / b.wall_s if b.wall_s > 0 else last.get("decisions_per_s", math.nan)
        shown = {"success": f"{100 * success:.1f}%", **self._bar_learner(), "dec_s": f"{dps:.0f}", "eval": self._eval_text()}
        pbar.n = self.env_steps if self.gym and self.cfg.run.env_steps else self.trials
        pbar.set_postfix({k: v for k, v in shown.items() if v and "nan" not in v}, refresh=False)
        pbar.refresh()

    def _eval_text(self) -> str:
        """The latest greedy evaluation for the bar: success (mean over seeds), else the mean return."""
        if not self.eval_rows:
            return ""
        unit = self._eval_unit_key()
        latest = max(r[unit] for r in self.eval_rows)
        rows = [r for r in self.eval_rows if r[unit] == latest]
        success = sum(r["success_rate"] for r in rows) / len(rows)
        if not math.isnan(success):
            return f"{100 * success:.1f}%@{latest}"
        return f"{sum(r['return'] for r in rows) / len(rows):.3g}@{latest}"

    # ------------------------------------------------------------------ Ctrl-C
    def _install_sigint(self):
        if not self.handle_sigint or threading.current_thread() is not threading.main_thread():
            return None

        # SIGINT and SIGTERM stop with a checkpoint; a second one gives up, except during a save
        return run_guard.StopSignals(self.request_stop, lambda: self._stop_reason is not None)

    def _restore_sigint(self, old) -> None:
        if old is not None:
            old.restore()


# ============================================================================================
# helpers
# ============================================================================================


def _nodes_text(nodes: float) -> str:
    """The block line's node count; nothing for a learner without nodes (DQN: nan)."""
    return "" if math.isnan(nodes) else f"nodes {nodes:7.1f}  "


def _fmt_num(v: Any) -> str:
    if isinstance(v, (bool, int)):
        return str(v)
    v = float(v)
    return "nan" if math.isnan(v) else repr(v)


def _hparam_value(v: Any) -> Any:
    """TensorBoard hparams take bool/int/float/str; anything else (lists, None) as its text."""
    return v if isinstance(v, (bool, int, float, str)) else str(v)


def _one_line(exc: BaseException) -> str:
    """An exception's text on one line (``load_state_dict`` lists its mismatches on many):
    scripts/train.py reports an unusable checkpoint in one line."""
    text = "; ".join(ln.strip() for ln in str(exc).splitlines() if ln.strip())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _as_random_state(state: Any) -> tuple:
    """``random.setstate`` wants tuples; a checkpoint round trip keeps them, but be lenient."""
    version, internal, gauss = state
    return (version, tuple(internal), gauss)


# ============================================================================================
# Batched seeds (parameter studies, reproduction): the trainer with run.seeds
# ============================================================================================


class SeedBatchedGreedy:
    """Greedy actions of a ``per_env`` :class:`FalconPolicy` (``run.seeds``) for a ``[S, W]`` batch.

    Row k of the batch (W fields: seed k's copy of the held-out fields) is answered by seed k's
    networks (network ``k * n + i`` for agent i, or ``k`` if shared), all seeds in one
    :meth:`TDFalcon.act` call with epsilon 0 (greedy Q, eqs. 1-4, per action). Reads the
    policy's observation and action-mask keys ``[S, W, n, d]`` / ``[S, W, n, A]``; writes its
    action key ``[S, W, n]``.

    Only the agents at ``acting_key`` (``[S, W, n]`` bool; the env's ``("agents", "mask")``:
    the agents whose action the step applies) are queried: with sequential moves one agent per
    field instead of all n. The others get the first allowed action, which the env ignores.
    Each network's acting rows are queried in their order, padded to the largest count with
    its other rows; without the entry every agent is queried.
    """

    def __init__(self, policy: FalconPolicy, acting_key: Any = ("agents", "mask")) -> None:
        if not policy.per_env:
            raise ValueError("SeedBatchedGreedy needs a FalconPolicy with per_env=True (one set of networks per seed)")
        self.policy = policy
        self.acting_key = acting_key

    @torch.no_grad()
    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        pol = self.policy
        obs = td.get(pol.observation_key)
        if obs.dim() != 4 or obs.shape[0] != pol.num_envs or obs.shape[2] != pol.n_agents:
            raise ValueError(
                f"SeedBatchedGreedy: expected observations [seeds={pol.num_envs}, fields, n_agents={pol.n_agents}, d], "
                f"got {list(obs.shape)}"
            )
        s, w, n, d = obs.shape
        mask = None if pol.action_mask_key is None else td.get(pol.action_mask_key, None)
        acting = None if self.acting_key is None else td.get(self.acting_key, None)
        x = obs.to(pol.falcon.art.weight.dtype)
        if mask is not None and mask.dtype is not torch.bool:
            mask = mask.bool()

        def nets(t: torch.Tensor) -> torch.Tensor:  # [S, W, n, ...] -> [networks, rows, ...]
            if pol.shared:  # network k answers all W * n agents of its seed
                return t.reshape(s, w * n, *t.shape[3:])
            return t.movedim(2, 1).reshape(s * n, w, *t.shape[3:])  # network k * n + i: agent i of the W fields

        state, m = nets(x), None if mask is None else nets(mask)
        if acting is None:
            action, _ = pol.falcon.act(state, 0.0, m)
        else:
            sel = nets(acting.reshape(s, w, n).bool())  # [networks, rows]
            rows = int(sel.sum(1).max())
            action = (m.to(torch.uint8).argmax(-1) if m is not None  # placeholder: the first allowed action
                      else torch.zeros(sel.shape, dtype=torch.long, device=state.device))
            if rows > 0:
                idx = torch.argsort((~sel).to(torch.uint8), dim=1, stable=True)[:, :rows]  # acting rows first, in order
                sub_m = None if m is None else m.gather(1, idx.unsqueeze(-1).expand(-1, -1, m.shape[-1]))
                sub, _ = pol.falcon.act(state.gather(1, idx.unsqueeze(-1).expand(-1, -1, d)), 0.0, sub_m)
                sub = torch.where(sel.gather(1, idx), sub, action.gather(1, idx))  # padding rows keep the placeholder
                action = action.scatter(1, idx, sub)
        action = action.reshape(s, w, n) if pol.shared else action.reshape(s, n, w).permute(0, 2, 1)
        if pol.action_encoding == "one_hot":
            action = torch.nn.functional.one_hot(action, pol.falcon.n_actions)
        td.set(pol.action_key, action.to(pol.action_dtype))
        return td



@dataclasses.dataclass
class SeedBlocks:
    """Per-seed block metrics of a batched-seeds run (:func:`train_seeds`), from metrics.csv's rows.

    ``values[column]`` is ``[seeds, blocks]`` (float64; nan where a block had no successful
    agent, for ``normalized_step``) for every column of :data:`METRICS_COLUMNS` but
    ``trials``; ``nodes`` the mean committed nodes per network of each seed at the end.
    """

    values: dict[str, torch.Tensor]
    nodes: list[float]
    trials: int
    block: int
    wall_s: float
    decisions: int
    env_steps: int

    def block_means(self, column: str = "success") -> torch.Tensor:
        """``[seeds, blocks]``: the column's value per seed and block of ``block`` trials."""
        return self.values[column]


def seed_blocks(rows: Sequence[dict[str, float]], seeds: int, block: int) -> dict[str, torch.Tensor]:
    """Per-seed rows (``"seed"`` key; none for one seed) -> ``{column: [seeds, blocks]}`` in trial order."""
    per: list[list[dict[str, float]]] = [[] for _ in range(seeds)]
    for r in rows:
        per[int(r.get("seed", 0))].append(r)
    for p in per:
        p.sort(key=lambda r: r["trials"])
    blocks = min(len(p) for p in per)
    return {
        col: torch.tensor([[p[b][col] for b in range(blocks)] for p in per], dtype=torch.float64)
        for col in METRICS_COLUMNS
        if col != "trials"
    }


def train_seeds(
    cfg: TrainConfig,
    seeds: int,
    *,
    trials: int | None = None,
    run_dir: str | os.PathLike[str] | None = None,
    callbacks: Sequence[Callable[[FalconTrainer], None]] = (),
    setup: Callable[[FalconTrainer], None] | None = None,
    quiet: bool = True,
    stream: Any = None,
) -> SeedBlocks:
    """Train ``seeds`` independent seeds of ``cfg`` in one :class:`FalconTrainer` (``run.seeds``).

    The run is ``cfg`` with ``run.seeds = seeds`` (and ``run.trials = trials`` if given),
    without TensorBoard, checkpoints, trail images and evaluation (a study's outputs are the
    per-seed rows). ``run_dir``: keep the run directory there (default: a temporary one,
    removed afterwards). ``setup(trainer)`` runs once before training (e.g. to chain a
    collector ``pre_reset_hook``); ``callbacks`` are the trainer's (after every step).
    """
    import tempfile

    if not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"train_seeds: seeds must be a positive int, got {seeds!r}")
    run = dataclasses.replace(cfg.run, seeds=seeds, trials=cfg.run.trials if trials is None else int(trials))
    env = dataclasses.replace(cfg.env, record_trails=False)
    cfg = dataclasses.replace(
        cfg,
        run=run,
        env=env,
        eval=dataclasses.replace(cfg.eval, every=0),
        logger=dataclasses.replace(cfg.logger, tensorboard=False, image_every_trials=0),
        checkpoint=dataclasses.replace(cfg.checkpoint, enabled=False),
    )
    with contextlib.ExitStack() as stack:
        if run_dir is None:
            run_dir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="falcon-seeds-"))) / "run"
        trainer = make_trainer(cfg, run_dir, quiet=quiet, callbacks=callbacks, handle_sigint=False, stream=stream)
        if setup is not None:
            setup(trainer)
        trainer.train()
        nodes = trainer._seed_model_sizes() if seeds > 1 else [trainer._model_size()]
        return SeedBlocks(
            values=seed_blocks(trainer.rows, seeds, cfg.logger.block_trials),
            nodes=nodes,
            trials=cfg.run.trials,
            block=cfg.logger.block_trials,
            wall_s=trainer.wall_s,
            decisions=trainer.decisions,
            env_steps=trainer.env_steps,
        )
