"""Greedy evaluation on held-out episodes, for every learner (FALCON and DQN alike).

Every ``eval.every`` trials (gym: episodes) or env steps (``eval.unit``), and once more at the
end of a completed run, the trainer runs its policy **greedily** (epsilon 0, no learning) on
a fixed set of ``eval.episodes`` held-out episodes and logs the mean results
(``eval.csv``, TensorBoard ``eval/*``):

- minefield: a separate :class:`~torchrl_falcon.envs.MinefieldEnv` with the run's env config
  and ``eval.num_envs`` fields (default: all ``eval.episodes`` at once). Before each wave it
  is re-seeded with ``eval.seed + wave`` and reset, so the held-out fields are the same at
  every evaluation, for every ``run.seed`` and every algorithm. Each field counts its first
  trial (success, normalized step, return: the definitions of the training statistics,
  :func:`~torchrl_falcon.trainer.trial_records`).
- gym: ``eval.episodes`` gymnasium envs of ``env.id`` (the same kwargs and time limit, or
  ``eval.max_steps``), episode ``i`` reset with seed ``eval.seed + i``; observations pass
  through the training env's input transform; one batched policy call per step for the
  episodes still running. Return, length and success (``env.success_return``).

Evaluation does not disturb training: the torch, Python and numpy global RNG states and
the learner's own generators are saved before and restored after (a run with evaluation
makes the same training decisions as one without; ``tests/test_evaluation.py``), and the
policy's epsilon is restored. The same policy and seed give the same numbers.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import random
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_falcon.train_config import TrainConfig

__all__ = ["EVAL_COLUMNS", "Evaluator", "rng_guard"]

#: ``eval.csv`` columns: the training point (trials or episodes done, env steps), then the
#: held-out means; ``normalized_step`` is nan for gym envs and ``success_rate`` nan without
#: ``env.success_return``.
EVAL_COLUMNS = ("trials", "env_steps", "episodes", "success_rate", "normalized_step", "return", "length", "eval_wall_s")

Policy = Callable[[TensorDictBase], TensorDictBase]


@contextlib.contextmanager
def rng_guard(generators: Sequence[torch.Generator] = ()) -> Iterator[None]:
    """Restore the torch/Python/numpy global RNG states and ``generators`` on exit."""
    torch_state = torch.get_rng_state()
    py_state = random.getstate()
    np_state = np.random.get_state()
    gen_states = [g.get_state() for g in generators]
    try:
        yield
    finally:
        torch.set_rng_state(torch_state)
        random.setstate(py_state)
        np.random.set_state(np_state)
        for g, s in zip(generators, gen_states, strict=True):
            g.set_state(s)


class Evaluator:
    """Greedy evaluation of a policy on the held-out episodes of ``cfg.eval``.

    Args:
        cfg: the run's config (``env`` and ``eval`` sections, ``run.device``).
        transform: gym only: the training env's observation transform (a TorchRL
            ``Transform`` reading and writing ``"observation"``), applied to the raw
            gymnasium observations; None for raw observations.
    """

    def __init__(self, cfg: TrainConfig, transform: Any = None) -> None:
        self.cfg = cfg
        self.gym = cfg.env.kind == "gym"
        self.episodes = int(cfg.eval.episodes)
        self.seed = int(cfg.eval.seed)
        self.device = torch.device(cfg.run.device)
        self.transform = transform
        with rng_guard():
            self._build()

    def _build(self) -> None:
        cfg = self.cfg
        if self.gym:
            import gymnasium as gym

            limit = cfg.eval.max_steps or cfg.env.max_episode_steps or gym.spec(cfg.env.id).max_episode_steps
            self.envs = [gym.make(cfg.env.id, max_episode_steps=limit, **cfg.env.kwargs) for _ in range(self.episodes)]
            self.max_steps = int(limit)
            return
        from torchrl_falcon.envs import MinefieldEnv

        self.wave = int(cfg.eval.num_envs or self.episodes)
        kwargs = {**dataclasses.asdict(cfg.env.minefield()), "num_envs": self.wave, "seed": self.seed, "record_trails": False}
        kwargs["device"] = cfg.run.device
        self.env = MinefieldEnv(**kwargs)
        self.pursuit = cfg.env.task == "pursuit"
        # A trial ends within max_steps rounds (a round is n_agents env steps under sequential
        # moves); the cap only guards against an env that never ends a trial.
        self.max_steps = 2 * cfg.env.max_steps * cfg.env.n_agents + 2

    # ------------------------------------------------------------------ public
    def evaluate(self, policy: Policy, generators: Sequence[torch.Generator] = ()) -> dict[str, float]:
        """Run ``policy`` (already greedy) on every held-out episode; return the means.

        ``generators``: the learner's own generators (restored afterwards, with the global
        RNGs). Keys: ``episodes``, ``success_rate``, ``normalized_step``, ``return``,
        ``length``, ``eval_wall_s``.
        """
        t0 = time.perf_counter()
        with rng_guard(generators), torch.no_grad():
            out = self._gym(policy) if self.gym else self._minefield(policy)
        out["eval_wall_s"] = time.perf_counter() - t0
        return out

    # ------------------------------------------------------------------ minefield
    def _minefield(self, policy: Policy) -> dict[str, float]:
        from torchrl_falcon.trainer import trial_records  # the training statistics' definitions

        env, B = self.env, self.wave
        n_agents = self.cfg.env.n_agents
        recs: list[dict[str, float]] = []
        returns, lengths = [], []
        for w in range(self.episodes // B):
            env.set_seed(self.seed + w)
            td = env.reset()
            finished = torch.zeros(B, dtype=torch.bool, device=env.device)
            ret = torch.zeros(B, dtype=torch.float64, device=env.device)
            length = torch.zeros(B, dtype=torch.float64, device=env.device)
            for _ in range(self.max_steps):
                td = policy(td)
                td, nxt = env.step_and_maybe_reset(td)
                running = ~finished
                reward = td.get(("next", "agents", "reward")).reshape(B, n_agents).to(torch.float64)
                ret += torch.where(running, reward.mean(-1), 0.0)  # mean over agents of each one's sum
                length += running.to(torch.float64)
                stats = td.get(("next", "stats"))
                ended = stats.get("valid").reshape(B) & running
                if bool(ended.any()):
                    first = stats.clone()
                    first.set("valid", ended.reshape(stats.get("valid").shape))
                    recs.extend(trial_records(TensorDict({"stats": first}, batch_size=td.batch_size), self.pursuit))
                    returns.extend(ret[ended].tolist())
                    lengths.extend(length[ended].tolist())
                    finished |= ended
                if bool(finished.all()):
                    break
                td = nxt
            else:
                raise RuntimeError(f"evaluation: {int((~finished).sum())} held-out fields did not end a trial in {self.max_steps} steps")
        ok = sum(r["nstep_count"] for r in recs)
        return {
            "episodes": len(recs),
            "success_rate": sum(r["success"] for r in recs) / len(recs),
            "normalized_step": sum(r["nstep_sum"] for r in recs) / ok if ok else math.nan,
            "return": sum(returns) / len(returns),
            "length": sum(lengths) / len(lengths),
        }

    # ------------------------------------------------------------------ gym
    def _gym(self, policy: Policy) -> dict[str, float]:
        n = self.episodes
        obs = [torch.as_tensor(np.asarray(e.reset(seed=self.seed + i)[0])) for i, e in enumerate(self.envs)]
        running = list(range(n))
        ret = [0.0] * n
        length = [0] * n
        for _ in range(self.max_steps + 1):
            if not running:
                break
            x = torch.stack([obs[i] for i in running]).to(self.device)
            td = TensorDict({"observation": x}, batch_size=[len(running)], device=self.device)
            if self.transform is not None:
                td = self.transform(td)
            action = policy(td).get("action").reshape(len(running)).tolist()
            still = []
            for i, a in zip(running, action, strict=True):
                o, r, term, trunc, _ = self.envs[i].step(int(a))
                ret[i] += float(r)
                length[i] += 1
                if term or trunc:
                    continue
                obs[i] = torch.as_tensor(np.asarray(o))
                still.append(i)
            running = still
        if running:
            raise RuntimeError(f"evaluation: {len(running)} held-out episodes did not end in {self.max_steps} steps")
        thr = self.cfg.env.success_return
        success = math.nan if thr is None else sum(r >= thr for r in ret) / n
        return {
            "episodes": n,
            "success_rate": success,
            "normalized_step": math.nan,
            "return": sum(ret) / n,
            "length": sum(length) / n,
        }
