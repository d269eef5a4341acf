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

Batched seeds (``run.seeds = S > 1``, minefield): ``Evaluator(cfg, seeds=S)`` holds S
copies of the held-out env, each built and re-seeded exactly as a single run's, and
:meth:`Evaluator.evaluate_seeds` steps them together with **one batched greedy policy over a
seed dim**: it reads a TensorDict of batch ``[S, W]`` (``W`` = ``eval.num_envs`` fields of a
wave; index ``k`` is seed k's copy) and writes ``("agents", "action")`` ``[S, W, n_agents]``
from seed k's networks (FALCON: :meth:`FalconTrainer._greedy_policy`; a DQN with one
parameter set per seed: its Q network over the seed dim). Results: one dict per seed. Seed
k's numbers are exactly what :meth:`Evaluator.evaluate` gives for a policy that acts as seed
k's networks do (each copy's fields, resets and prey moves depend only on its own actions),
whenever those actions do not depend on the RNG (``falcon.tie_break: index``, DQN's argmax);
with random tie breaks the draws come from one generator in another order, so they are equal
in distribution, not numerically. A learner without a batched policy can call
:meth:`Evaluator.evaluate` once per seed instead (a policy of batch ``[W]``), on the same
fields.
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

__all__ = ["EVAL_COLUMNS", "SEEDS_EVAL_COLUMNS", "Evaluator", "rng_guard"]

#: ``eval.csv`` columns: the training point (trials or episodes done, env steps), then the
#: held-out means; ``normalized_step`` is nan for gym envs and ``success_rate`` nan without
#: ``env.success_return``.
EVAL_COLUMNS = ("trials", "env_steps", "episodes", "success_rate", "normalized_step", "return", "length", "eval_wall_s")
#: ``eval.csv`` columns with ``run.seeds > 1``: one row per seed and evaluation. With ``eval.unit:
#: trials`` each seed is evaluated when *its own* completed trials reach the point (``trials``), so
#: ``seed_trials`` (that seed's trials when it was evaluated) equals ``trials``: a seed with shorter
#: trials is not evaluated after more training than a slower one. With ``eval.unit: env_steps``
#: every seed is evaluated at the same env step (``seed_trials``: its trials then).
SEEDS_EVAL_COLUMNS = ("seed", "trials", "seed_trials", *EVAL_COLUMNS[1:])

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
        seeds: minefield only: copies of the held-out env for :meth:`evaluate_seeds` (one
            per batched seed, ``run.seeds``); 1 for a single run.
    """

    def __init__(self, cfg: TrainConfig, transform: Any = None, seeds: int = 1) -> None:
        if not isinstance(seeds, int) or isinstance(seeds, bool) or seeds < 1:
            raise ValueError(f"Evaluator: seeds must be a positive int (one held-out env copy per batched seed), got {seeds!r}")
        if seeds > 1 and cfg.env.kind == "gym":
            raise ValueError(f"Evaluator: seeds={seeds} needs env.kind: minefield (gym evaluation is per run; use seeds=1)")
        self.cfg = cfg
        self.seeds = seeds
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
            from torchrl_falcon.gym_envs import make_gymnasium_env, registered_spec

            # the training env's gymnasium env (env.wrappers, FlattenSpaces), with the eval time limit
            limit = cfg.eval.max_steps or cfg.env.max_episode_steps or registered_spec(cfg.env.id).max_episode_steps
            self.envs = [make_gymnasium_env(cfg.env, max_episode_steps=limit) for _ in range(self.episodes)]
            self.max_steps = int(limit)
            return
        from torchrl_falcon.envs import MinefieldEnv

        self.wave = int(cfg.eval.num_envs or self.episodes)
        kwargs = {**dataclasses.asdict(cfg.env.minefield()), "num_envs": self.wave, "seed": self.seed, "record_trails": False}
        kwargs["device"] = cfg.run.device
        # One copy per batched seed: every copy is built and re-seeded as a single run's env,
        # so seed k's fields, resets and prey moves depend on seed k's actions only.
        self.envs = [MinefieldEnv(**kwargs) for _ in range(self.seeds)]
        self.env = self.envs[0]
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
            out = self._gym(policy) if self.gym else self._minefield(policy, batched=False)[0]
        out["eval_wall_s"] = time.perf_counter() - t0
        return out

    def evaluate_seeds(
        self, policy: Policy, generators: Sequence[torch.Generator] = (), only: Sequence[int] | None = None
    ) -> list[dict[str, float]]:
        """Batched seeds: one greedy ``policy`` over a seed dim on every seed's held-out fields.

        ``policy`` reads a TensorDict of batch ``[seeds, W]`` (index k: seed k's copy of the
        wave's W fields) and writes ``("agents", "action")`` ``[seeds, W, n_agents]`` (see the
        module doc). Returns one dict per seed with the keys of :meth:`evaluate`
        (``eval_wall_s``: the whole batched evaluation's time, the same in every dict).

        ``only``: evaluate these seeds (indices, in this order; one dict each); the other
        copies rest (the policy still sees every row: it is one batched call). The trainer
        evaluates each seed when *it* reaches an evaluation point, so no seed is evaluated
        after more training than the point says.
        """
        if self.gym:
            raise ValueError("Evaluator.evaluate_seeds: batched seeds are minefield only; call evaluate() for a gym env")
        if only is not None:
            only = [int(k) for k in only]
            bad = [k for k in only if not 0 <= k < self.seeds]
            if bad or len(set(only)) != len(only) or not only:
                raise ValueError(f"Evaluator.evaluate_seeds: only must list distinct seeds in [0, {self.seeds}), got {only}")
        t0 = time.perf_counter()
        with rng_guard(generators), torch.no_grad():
            out = self._minefield(policy, batched=True, only=only)
        wall = time.perf_counter() - t0
        for o in out:
            o["eval_wall_s"] = wall
        return out

    # ------------------------------------------------------------------ minefield
    def _minefield(self, policy: Policy, batched: bool, only: Sequence[int] | None = None) -> list[dict[str, float]]:
        """One results dict per env copy (``only``: per listed copy); ``batched``: ``policy`` sees the copies stacked ``[S, W]``."""
        from torchrl_falcon.trainer import trial_records  # the training statistics' definitions

        envs, B, S = self.envs, self.wave, self.seeds
        if not batched and S != 1:
            raise ValueError(f"Evaluator.evaluate: this evaluator holds {S} seeds' envs; call evaluate_seeds()")
        n_agents = self.cfg.env.n_agents
        key = ("agents", "action")
        recs: list[list[dict[str, float]]] = [[] for _ in range(S)]
        returns: list[list[float]] = [[] for _ in range(S)]
        lengths: list[list[float]] = [[] for _ in range(S)]
        dev = self.env.device
        for w in range(self.episodes // B):
            tds = []
            for env in envs:
                env.set_seed(self.seed + w)
                tds.append(env.reset())
            finished = torch.zeros(S, B, dtype=torch.bool, device=dev)
            if only is not None:  # the copies not asked for rest from the start
                finished[[k for k in range(S) if k not in only]] = True
            ret = torch.zeros(S, B, dtype=torch.float64, device=dev)
            length = torch.zeros(S, B, dtype=torch.float64, device=dev)
            for _ in range(self.max_steps):
                if batched:  # one policy call for every seed: [S, W]
                    stacked = _stack_agents(tds)
                    resting = finished.all(-1)
                    acting = stacked.get(("agents", "mask"), None)
                    if acting is not None and bool(resting.any()):
                        # a resting copy's env is not stepped: no agent of it needs an action
                        # (SeedBatchedGreedy queries only the agents marked here)
                        acting = acting.clone()
                        acting[resting] = False
                        stacked.set(("agents", "mask"), acting)
                    action = policy(stacked).get(key)
                    for k in range(S):
                        tds[k].set(key, action[k])
                else:
                    tds[0] = policy(tds[0])
                for k, env in enumerate(envs):
                    if bool(finished[k].all()):
                        continue  # this seed's first trials are all counted; its env rests
                    td, nxt = env.step_and_maybe_reset(tds[k])
                    running = ~finished[k]
                    reward = td.get(("next", "agents", "reward")).reshape(B, n_agents).to(torch.float64)
                    ret[k] += torch.where(running, reward.mean(-1), 0.0)  # mean over agents of each one's sum
                    length[k] += running.to(torch.float64)
                    stats = td.get(("next", "stats"))
                    ended = stats.get("valid").reshape(B) & running
                    if bool(ended.any()):
                        first = stats.clone()
                        first.set("valid", ended.reshape(stats.get("valid").shape))
                        recs[k].extend(trial_records(TensorDict({"stats": first}, batch_size=td.batch_size), self.pursuit))
                        returns[k].extend(ret[k][ended].tolist())
                        lengths[k].extend(length[k][ended].tolist())
                        finished[k] |= ended
                    tds[k] = nxt
                if bool(finished.all()):
                    break
            else:
                raise RuntimeError(f"evaluation: {int((~finished).sum())} held-out fields did not end a trial in {self.max_steps} steps")
        return [_means(recs[k], returns[k], lengths[k]) for k in (range(S) if only is None else only)]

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


def _means(recs: list[dict[str, float]], returns: list[float], lengths: list[float]) -> dict[str, float]:
    """The held-out means of one policy's first trials (the training statistics' definitions)."""
    ok = sum(r["nstep_count"] for r in recs)
    return {
        "episodes": len(recs),
        "success_rate": sum(r["success"] for r in recs) / len(recs),
        "normalized_step": sum(r["nstep_sum"] for r in recs) / ok if ok else math.nan,
        "return": sum(returns) / len(returns),
        "length": sum(lengths) / len(lengths),
    }


def _stack_agents(tds: Sequence[TensorDictBase]) -> TensorDictBase:
    """The copies' ``"agents"`` entries (observations, masks: what a policy reads) stacked ``[S, W]``.

    Only the keys every copy has (a copy that just reset some fields may carry extra flags).
    """
    sub = [td.select("agents") for td in tds]
    keys = set(sub[0].keys(True, True))
    if any(set(t.keys(True, True)) != keys for t in sub[1:]):
        common = keys.intersection(*(set(t.keys(True, True)) for t in sub[1:]))
        sub = [t.select(*common) for t in sub]
    return torch.stack(sub)
