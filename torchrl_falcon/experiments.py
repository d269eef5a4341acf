"""Many seeds of one training config in one process (parameter studies, reproduction).

Each seed is its own field (``num_envs = seeds``) with its own networks, so the seeds are
independent runs stepped together by the vectorized FusionART: ``seeds=5`` costs little
more than one run. The step is the paper's sense-act-learn cycle (Table 1) with the same
pieces as ``scripts/train.py`` (``MinefieldDynamics``, ``TDFalcon``, ``EpsilonConfig``), but
the random streams differ from a ``train.py`` run, so seed k here is statistically, not
numerically, the same as ``train.py --set run.seed=k``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace

import torch

from torchrl_falcon.envs.dynamics import MinefieldConfig, MinefieldDynamics, Outcome
from torchrl_falcon.td_falcon import TDFalcon
from torchrl_falcon.train_config import TrainConfig
from torchrl_falcon.trainer import complement_mask


@dataclass
class SeedRuns:
    """Per-seed, per-trial results of :func:`run_seeds` (lists indexed ``[seed][trial]``)."""

    success: list[list[float]]
    normalized_step: list[list[float]]  # nan where no agent of the trial succeeded
    outcomes: list[list[list[int]]]  # per agent Outcome codes
    nodes: list[float]  # mean committed nodes per network, per seed
    wall_s: float
    decisions: int
    trials: int
    block: int = 100
    extra: dict = field(default_factory=dict)

    def block_means(self, values: list[list[float]] | None = None) -> torch.Tensor:
        """``[seeds, blocks]`` mean per block of ``block`` trials (nan-aware)."""
        values = self.success if values is None else values
        blocks = self.trials // self.block
        x = torch.tensor([v[: blocks * self.block] for v in values], dtype=torch.float64)
        return x.reshape(len(values), blocks, self.block).nanmean(-1)


@dataclass
class StepInfo:
    """One env step of :func:`run_seeds`, for an ``on_step`` hook (called after the env step,
    before learning). Per-agent tensors are flat ``[seeds * n_agents]`` (agent i of seed b at
    ``b * n_agents + i``)."""

    dynamics: MinefieldDynamics  # the state after the step
    obs: torch.Tensor  # [seeds * n, D] the observations acted on
    action: torch.Tensor  # [seeds * n]
    active: torch.Tensor  # [seeds * n] active before the step
    pos_before: torch.Tensor  # [seeds, n, 2]
    done_trials: list[int]  # trials each seed had completed before the step


def run_seeds(
    cfg: TrainConfig,
    seeds: int,
    *,
    trials: int | None = None,
    block: int = 100,
    on_step: Callable[[StepInfo], None] | None = None,
) -> SeedRuns:
    """Run ``seeds`` independent copies of ``cfg`` (seeds ``cfg.run.seed + 0..seeds-1`` of one stream).

    ``on_step``: called once per env step with a :class:`StepInfo` (diagnostics,
    ``scripts/diagnose_failures.py``); it must not change the dynamics.
    """
    trials = cfg.run.trials if trials is None else trials
    torch.manual_seed(cfg.run.seed)
    env_cfg = replace(cfg.env, num_envs=seeds, seed=cfg.run.seed, record_trails=False)
    env_cfg = MinefieldConfig(**{f.name: getattr(env_cfg, f.name) for f in fields(MinefieldConfig)})  # cfg.env may be an EnvConfig
    dyn = MinefieldDynamics(env_cfg)
    dyn.reset()
    n_agents, d = env_cfg.n_agents, env_cfg.obs_dim
    shared = cfg.agents.shared
    n_nets, batch = (seeds, n_agents) if shared else (seeds * n_agents, 1)
    net = TDFalcon(
        d, 5, cfg.falcon, n_networks=n_nets, seed=cfg.run.seed,
        state_complement_mask=complement_mask(cfg, env_cfg), device=env_cfg.device,
    )
    sched = cfg.epsilon
    turn_only = dyn.sequential and shared and n_agents > 1
    seed_idx = torch.arange(seeds, device=dyn.device)
    pursuit = env_cfg.task == "pursuit"
    done_trials = [0] * seeds
    success: list[list[float]] = [[] for _ in range(seeds)]
    nstep: list[list[float]] = [[] for _ in range(seeds)]
    outcomes: list[list[list[int]]] = [[] for _ in range(seeds)]
    decisions = 0
    t0 = time.time()
    while min(done_trials) < trials:
        obs = dyn.obs.reshape(n_nets, batch, d)
        mask = dyn.action_mask().reshape(n_nets, batch, 5)
        active = dyn.acting().reshape(n_nets, batch)  # who moves now (sequential: one agent per field)
        eps = torch.tensor([sched.value(t) for t in done_trials], device=obs.device)
        eps = eps.reshape(seeds, 1).expand(seeds, n_agents).reshape(n_nets, batch)
        if turn_only:
            # Sequential moves with a shared network: only the mover's action is applied, so
            # only its query is answered (one query per network: the fused kernel path).
            turn = dyn.turn
            mover_action, _ = net.act(obs[seed_idx, turn].unsqueeze(1), eps[:, :1], mask[seed_idx, turn].unsqueeze(1))
            action = torch.full((seeds, n_agents), 2, dtype=torch.long, device=obs.device)
            action[seed_idx, turn] = mover_action[:, 0]
            q = None
        else:
            action, q = net.act(obs, eps, mask)
        pos_before = dyn.pos.clone() if on_step is not None else None
        reward = dyn.step(action.reshape(seeds, n_agents))
        if on_step is not None:
            on_step(StepInfo(dyn, obs.reshape(-1, d), action.reshape(-1), active.reshape(-1), pos_before, list(done_trials)))
        decisions += int(active.sum())
        terminated = dyn.terminated.reshape(n_nets, batch)
        if not cfg.td.bootstrap_on_truncation:
            terminated = terminated | dyn.truncated.reshape(n_nets, batch)
        next_mask = dyn.action_mask().reshape(n_nets, batch, 5)
        next_obs = dyn.obs.reshape(n_nets, batch, d)
        if turn_only:  # the mover's transition is the only one (the others are inactive)
            m = (seed_idx, turn)
            net.update(obs[m], action[m], reward.reshape(n_nets, batch)[m], next_obs[m], terminated[m],
                       next_action_mask=next_mask[m], active=active[m])
        elif batch == 1:
            net.update(obs[:, 0], action[:, 0], reward.reshape(n_nets), next_obs[:, 0], terminated[:, 0],
                       next_action_mask=next_mask[:, 0], active=active[:, 0], q_values=q[:, 0])
        else:  # a shared network learns its agents' transitions one after another
            net.update_sequence(obs, action, reward.reshape(n_nets, batch), next_obs, terminated,
                                next_action_mask=next_mask, active=active)
        ended = dyn.stats_valid.clone()
        if bool(ended.any()):
            for b in ended.nonzero().flatten().tolist():
                if done_trials[b] >= trials:
                    continue
                out = dyn.outcome[b].clone()
                ok = out == Outcome.SUCCESS
                success[b].append(float(ok.any()) if pursuit else float(ok.float().mean()))
                steps, dist = dyn.steps[b][ok].double(), dyn.start_dist[b][ok].double().clamp_min(1)
                nstep[b].append(float((steps / dist).mean()) if bool(ok.any()) else float("nan"))
                outcomes[b].append(out.tolist())
                done_trials[b] += 1
            dyn.reset(ended)
    nodes = net.num_nodes.reshape(seeds, -1).double().mean(1).tolist()
    return SeedRuns(success, nstep, outcomes, nodes, time.time() - t0, decisions, trials, block)
