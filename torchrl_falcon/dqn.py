"""The TorchRL DQN baseline on the minefield (``algo: dqn``), built from TorchRL parts only.

::

    obs ("agents","observation") [*B,n,D]
      -> MultiAgentMLP (per-agent, or one shared net: agents.shared)    ("agents","action_value") [*B,n,5]
      -> QValueModule(action_mask_key=("agents","action_mask"))         masked actions get finfo.min before the argmax
      -> EGreedyModule(action_mask_key=...)                             random actions drawn among the allowed ones
    DQNLoss(delay_value=True, double_dqn=...)  + SoftUpdate / HardUpdate  target network
      loss_mask_key = ("agents","mask")                                 dead (absorbing) agents do not learn
      TD0 value estimator, gamma = dqn.gamma; bootstrap unless ("next","agents","terminated")
    TensorDictReplayBuffer(LazyTensorStorage(dqn.buffer_size))

:class:`DQNTrainer` is :class:`~torchrl_falcon.trainer.FalconTrainer` with the learner hooks
replaced: the same loop, collector (``collector.kind``), trial statistics, ``metrics.csv``
columns (``nodes`` is nan: a DQN has no nodes), TensorBoard tags (``train/*``,
``policy/epsilon``, ``perf/*``; ``dqn/*`` instead of ``falcon/*``), checkpoints (+ the
optimizer, target network, replay buffer and update counters) and progress bar.
See ``docs/baselines.md``.

On a flat gym env (``env.kind: gym``) the Q network is a plain ``torchrl.modules.MLP``
(``observation`` -> ``action_value``) with the same ``QValueModule`` / ``EGreedyModule`` /
``DQNLoss`` pieces on the root keys (no masks).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import os
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import MLP, EGreedyModule, MultiAgentMLP, QValueModule
from torchrl.objectives import DQNLoss, HardUpdate, SoftUpdate, ValueEstimators

from torchrl_falcon.checkpoint import CheckpointError
from torchrl_falcon.checkpoint_schema import check_dqn_state
from torchrl_falcon.envs import MinefieldEnv
from torchrl_falcon.objectives import flatten_transitions
from torchrl_falcon.train_config import DQNConfig, TrainConfig
from torchrl_falcon.trainer import FalconTrainer, make_collector

__all__ = [
    "FLAT_REPLAY_KEYS",
    "REPLAY_KEYS",
    "DQNTrainer",
    "SeedEGreedyModule",
    "SeedMLP",
    "SeedReplayBuffer",
    "clip_grad_norm_per_seed_",
    "make_dqn_loss",
    "make_dqn_policy",
    "make_replay_buffer",
    "num_parameters",
    "seed_loss",
]

OBS = ("agents", "observation")
ACTION_MASK = ("agents", "action_mask")
ACTION = ("agents", "action")
ACTION_VALUE = ("agents", "action_value")
CHOSEN_VALUE = ("agents", "chosen_action_value")
MASK = ("agents", "mask")

#: What a transition keeps in the replay buffer (the named observation parts and the trial
#: statistics are not needed by the loss).
REPLAY_KEYS = (
    OBS,
    ACTION_MASK,
    MASK,
    ACTION,
    ("next", *OBS),
    ("next", *ACTION_MASK),
    ("next", "agents", "reward"),
    ("next", "agents", "done"),
    ("next", "agents", "terminated"),
)

#: The replay keys of a flat (gym) env.
FLAT_REPLAY_KEYS = (
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
)

_ACTIVATIONS = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh}


def make_flat_dqn_policy(cfg: TrainConfig, env: Any) -> tuple[TensorDictSequential, TensorDictSequential, EGreedyModule]:
    """``(qnet, policy, egreedy)`` for a flat env: MLP -> QValueModule (-> EGreedyModule)."""
    d: DQNConfig = cfg.dqn
    spec = env.full_action_spec["action"]
    n_actions = int(spec.space.n)
    obs_dim = int(env.observation_spec["observation"].shape[-1])
    mlp = MLP(
        in_features=obs_dim,
        out_features=n_actions,
        num_cells=list(d.hidden),
        activation_class=_ACTIVATIONS[d.activation],
        device=cfg.run.device,
    )
    net = TensorDictModule(mlp, in_keys=["observation"], out_keys=["action_value"])
    qnet = TensorDictSequential(net, QValueModule(action_space="categorical"))
    egreedy = EGreedyModule(
        spec.clone(),
        eps_init=float(d.eps_init),
        eps_end=float(d.eps_end),
        annealing_num_steps=int(d.eps_anneal),
        device=cfg.run.device,
    )
    return qnet, TensorDictSequential(qnet, egreedy), egreedy


def _agent_mlp(cfg: TrainConfig, obs_dim: int, n_actions: int, n_agents: int) -> MultiAgentMLP:
    """The Q MLP of one run: ``[*B, n, D] -> [*B, n, 5]``, one net shared by the agents or one each."""
    d: DQNConfig = cfg.dqn
    return MultiAgentMLP(
        n_agent_inputs=obs_dim,
        n_agent_outputs=n_actions,
        n_agents=n_agents,
        centralised=False,
        share_params=cfg.agents.shared,
        depth=len(d.hidden),
        num_cells=list(d.hidden),
        activation_class=_ACTIVATIONS[d.activation],
        device=cfg.run.device,
    )


class SeedMLP(torch.nn.Module):
    """``run.seeds = S`` independent Q MLPs, one parameter set per seed: ``[S, *B, n, D] -> [S, *B, n, 5]``.

    One ``MultiAgentMLP(share_params=False)`` whose "agents" are the seeds (``agents.shared``:
    ``S`` nets, each applied to its seed's ``n`` agents) or the seeds' agents (``S * n`` nets,
    network ``k * n + i`` is agent ``i`` of seed ``k``); :meth:`forward` evaluates them as one
    batched matrix product per layer over the net dim, so nothing mixes across seeds. Every parameter has the seed-major leading
    dim ``S`` or ``S * n`` (:meth:`per_seed` reshapes a gradient to ``[S, ...]``).

    Seed ``k`` starts from the very weights a single run with ``run.seed = cfg.run.seed + k``
    builds (its MLP is drawn from the torch RNG seeded so, then copied in).
    """

    def __init__(self, cfg: TrainConfig, obs_dim: int, n_actions: int, n_agents: int) -> None:
        super().__init__()
        self.seeds, self.n_agents, self.shared = int(cfg.run.seeds), int(n_agents), bool(cfg.agents.shared)
        nets = self.seeds if self.shared else self.seeds * self.n_agents
        one = dataclasses.replace(cfg, agents=dataclasses.replace(cfg.agents, shared=False))
        self.mlp = _agent_mlp(one, obs_dim, n_actions, nets)
        self.activation = _ACTIVATIONS[cfg.dqn.activation]()
        with torch.no_grad():
            for k in range(self.seeds):  # construction only: the single runs' initial weights
                with torch.random.fork_rng(devices=[]):
                    torch.manual_seed(cfg.run.seed + k)
                    single = _agent_mlp(cfg, obs_dim, n_actions, self.n_agents).params.data
                rows = slice(k, k + 1) if self.shared else slice(k * self.n_agents, (k + 1) * self.n_agents)
                target = self.mlp.params.data[rows]
                target.update_(single.unsqueeze(0) if self.shared else single)
                self.mlp.params.data[rows] = target

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.shape[0] != self.seeds or obs.shape[-2] != self.n_agents:
            raise ValueError(f"SeedMLP: expected observations [seeds={self.seeds}, *batch, n_agents={self.n_agents}, D], got {tuple(obs.shape)}")
        # The MLPs as batched matrix products over the net dim (one GEMM per net and layer), on
        # MultiAgentMLP's own parameters (``self.mlp.params``, the ones DQNLoss swaps for the
        # target's). Same maths as MultiAgentMLP's torch.vmap forward, ~10x cheaper per call at
        # these widths (vmap re-wraps every parameter on each call).
        batch = obs.shape[1:-2]
        if self.shared:  # net k = seed k, applied to its [*B, n] rows
            x = obs.reshape(self.seeds, -1, obs.shape[-1])
        else:  # net k * n + i = agent i of seed k, applied to its [*B] rows
            x = obs.movedim(-2, 1).reshape(self.seeds * self.n_agents, -1, obs.shape[-1])
        params = self.mlp.params
        layers = sorted(params.keys(), key=int)
        for i, name in enumerate(layers):
            x = torch.baddbmm(params[name, "bias"].unsqueeze(1), x, params[name, "weight"].transpose(1, 2))
            if i < len(layers) - 1:
                x = self.activation(x)
        if self.shared:
            return x.reshape(self.seeds, *batch, self.n_agents, -1)
        return x.reshape(self.seeds, self.n_agents, *batch, -1).movedim(1, -2)

    def per_seed(self, t: torch.Tensor) -> torch.Tensor:
        """A parameter-shaped tensor as ``[S, -1]`` (the seed-major leading dim split off)."""
        return t.reshape(self.seeds, -1)

    def seed_params(self, k: int) -> TensorDictBase:
        """Seed ``k``'s parameters in the layout of a single run's ``MultiAgentMLP`` (a copy)."""
        if not 0 <= k < self.seeds:
            raise ValueError(f"seed {k} is invalid: allowed values are 0..{self.seeds - 1}")
        p = self.mlp.params.data
        return (p[k] if self.shared else p[k * self.n_agents : (k + 1) * self.n_agents]).clone()


class SeedEGreedyModule(EGreedyModule):
    """TorchRL's ``EGreedyModule`` with one epsilon per seed (``eps`` is ``[S, 1]``).

    ``forward`` is TorchRL's (``rand([S, n]) < eps`` broadcasts seed ``k``'s epsilon over its
    agents; random actions drawn among the allowed ones); :meth:`step_seeds` anneals each
    seed by its own count, with the same float32 recurrence as ``EGreedyModule.step``, so
    seed ``k``'s epsilon after ``t`` steps equals a single run's.
    """

    def __init__(self, spec: Any, *, seeds: int, **kwargs: Any) -> None:
        super().__init__(spec, **kwargs)
        self.eps = self.eps.expand(seeds, 1).clone()

    def step(self, frames: int = 1) -> None:
        self.step_seeds(torch.full((self.eps.shape[0],), int(frames)))

    def step_seeds(self, frames: torch.Tensor | list[int]) -> None:
        """Anneal seed ``k`` by ``frames[k]`` steps (0: unchanged)."""
        left = torch.as_tensor(frames, dtype=torch.long, device=self.eps.device).reshape(-1, 1)
        if left.shape[0] != self.eps.shape[0] or bool((left < 0).any()):
            raise ValueError(f"step_seeds: expected {self.eps.shape[0]} non-negative counts, got {left.flatten().tolist()}")
        delta = (self.eps_init - self.eps_end) / self.annealing_num_steps
        for _ in range(int(left.max()) if left.numel() else 0):  # usually 0 or 1 step
            self.eps.data.copy_(torch.where(left > 0, torch.maximum(self.eps_end, self.eps - delta), self.eps))
            left = left - 1


class SeedReplayBuffer:
    """Per-seed replay for ``run.seeds = S``: seed ``k`` samples only its own transitions.

    A ``LazyTensorStorage(capacity * S, ndim=2)`` (its size counts elements) of ``[capacity, S]`` transitions: each env step
    writes one row (one transition per seed: every seed steps its one field). :meth:`sample`
    draws ``batch_size`` row indices per seed (uniform over the rows written, with
    replacement, as TorchRL's ``RandomSampler``) and returns ``[S, batch_size]``.
    """

    def __init__(self, capacity: int, seeds: int, batch_size: int, device: Any = None) -> None:
        self.capacity, self.seeds, self.batch_size = int(capacity), int(seeds), int(batch_size)
        self.storage = LazyTensorStorage(self.capacity * self.seeds, device=device if device is not None else "cpu", ndim=2)
        self.cursor = 0  # next row to write
        self.rows = 0  # rows written (<= capacity)

    def __len__(self) -> int:
        """Transitions stored per seed."""
        return self.rows

    def extend(self, data: TensorDictBase) -> None:
        """Store one env step: ``data`` has batch ``[S]`` (transition of seed ``k`` at ``k``)."""
        if data.batch_size[:1] != torch.Size([self.seeds]):
            raise ValueError(f"SeedReplayBuffer.extend: expected a batch of {self.seeds} transitions (one per seed), got {tuple(data.batch_size)}")
        self.storage.set(torch.tensor([self.cursor]), data.unsqueeze(0))
        self.cursor = (self.cursor + 1) % self.capacity
        self.rows = min(self.rows + 1, self.capacity)

    def sample(self) -> TensorDictBase:
        """``[S, batch_size]`` transitions, seed ``k``'s drawn from its own column only."""
        rows = torch.randint(self.rows, (self.seeds, self.batch_size), device=self.storage.device)
        cols = torch.arange(self.seeds, device=rows.device).unsqueeze(-1).expand_as(rows)
        return self.storage.get((rows, cols))

    def state_dict(self) -> dict[str, Any]:
        """The rows written (``"a/b"`` keys -> ``[rows, S, ...]`` tensors) and the cursor: plain tensors."""
        data = self.storage.get((torch.arange(self.rows),)) if self.rows else None
        flat = {} if data is None else {_join(k): v.clone() for k, v in data.items(include_nested=True, leaves_only=True)}
        return {"rows": self.rows, "cursor": self.cursor, "data": flat}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        rows = int(state["rows"])
        if rows:
            td = TensorDict({}, batch_size=[rows, self.seeds], device=self.storage.device)
            for k, v in state["data"].items():
                if tuple(v.shape[:2]) != (rows, self.seeds):
                    raise ValueError(f"replay entry {k!r} has shape {tuple(v.shape)}; expected [{rows}, {self.seeds}, ...] ({self.seeds} seeds)")
                td.set(tuple(k.split("/")), v)
            for group in (("agents",), ("next", "agents")):  # the agent dim of the nested groups
                sub = td.get(group, None)
                if sub is not None:  # every agent entry is [rows, S, n, ...]
                    sub.batch_size = next(iter(sub.values())).shape[:3]
            self.storage.set(torch.arange(rows), td)
        self.rows, self.cursor = rows, int(state["cursor"])


def make_dqn_policy(cfg: TrainConfig, env: MinefieldEnv) -> tuple[TensorDictSequential, TensorDictSequential, EGreedyModule]:
    """``(qnet, policy, egreedy)``: the greedy masked Q network and the exploring policy.

    ``qnet`` = MultiAgentMLP -> QValueModule (what the loss trains); ``policy`` = qnet ->
    EGreedyModule (what the collector runs). ``agents.shared`` (the usual choice for DQN)
    shares one MLP between the agents; otherwise each agent has its own.
    """
    d: DQNConfig = cfg.dqn
    n_actions = int(env.full_action_spec["agents", "action"].space.n)
    seeds = cfg.run.seeds
    mlp: torch.nn.Module = _agent_mlp(cfg, env.obs_dim, n_actions, env.n_agents) if seeds == 1 else SeedMLP(cfg, env.obs_dim, n_actions, env.n_agents)
    net = TensorDictModule(mlp, in_keys=[OBS], out_keys=[ACTION_VALUE])
    qvalue = QValueModule(
        action_value_key=ACTION_VALUE,
        action_mask_key=ACTION_MASK,
        out_keys=[ACTION, ACTION_VALUE, CHOSEN_VALUE],
        action_space="categorical",
    )
    qnet = TensorDictSequential(net, qvalue)
    # EGreedyModule.update_mask() writes into its spec: give it a copy of the env's spec.
    egreedy = (EGreedyModule if seeds == 1 else functools.partial(SeedEGreedyModule, seeds=seeds))(
        env.full_action_spec["agents", "action"].clone(),
        eps_init=float(d.eps_init),
        eps_end=float(d.eps_end),
        annealing_num_steps=int(d.eps_anneal),
        action_key=ACTION,
        action_mask_key=ACTION_MASK,
        device=cfg.run.device,
    )
    return qnet, TensorDictSequential(qnet, egreedy), egreedy


def make_dqn_loss(cfg: TrainConfig, qnet: TensorDictSequential) -> tuple[DQNLoss, SoftUpdate | HardUpdate]:
    """``(DQNLoss, target updater)`` with multi-agent keys and dead agents masked out (gym: root keys).

    ``run.seeds > 1``: ``reduction="none"`` (masked entries 0), reduced per seed by
    :func:`seed_loss`; the target parameters are the online ones' copy, seed dim included,
    so ``SoftUpdate``/``HardUpdate`` keep one target network per seed.
    """
    d = cfg.dqn
    reduction = "none" if cfg.run.seeds > 1 else None
    loss = DQNLoss(
        qnet, delay_value=True, double_dqn=d.double_dqn, loss_function=d.loss, action_space="categorical", reduction=reduction
    )
    if cfg.env.kind == "gym":
        loss.make_value_estimator(ValueEstimators.TD0, gamma=d.gamma)
        updater = SoftUpdate(loss, tau=d.tau) if d.target_update == "soft" else HardUpdate(loss, value_network_update_interval=d.hard_update_every)
        return loss, updater
    loss.set_keys(
        action_value=ACTION_VALUE,
        action=ACTION,
        value=CHOSEN_VALUE,
        reward=("agents", "reward"),
        done=("agents", "done"),
        terminated=("agents", "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=d.gamma)
    loss.loss_mask_key = MASK  # only agents active at s learn (absorbing dead agents do not)
    if d.target_update == "soft":
        updater: SoftUpdate | HardUpdate = SoftUpdate(loss, tau=d.tau)
    else:
        updater = HardUpdate(loss, value_network_update_interval=d.hard_update_every)
    return loss, updater


def seed_loss(loss: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``[S]``: each seed's mean loss over its active agents (``loss``/``mask`` ``[S, B, n]``).

    The sum of these is what is minimised: its gradient for seed ``k``'s parameters is the
    gradient of seed ``k``'s own mean (what a single run's ``DQNLoss`` mean gives), whatever
    the other seeds' batches hold.
    """
    dims = tuple(range(1, loss.ndim))
    count = mask.expand_as(loss).sum(dims).clamp_min(1)
    return torch.where(mask.expand_as(loss), loss, torch.zeros_like(loss)).sum(dims) / count


def clip_grad_norm_per_seed_(params: list[torch.Tensor], seeds: int, max_norm: float) -> torch.Tensor:
    """``clip_grad_norm_`` for each seed's own gradient; returns the ``[S]`` norms before clipping.

    Every parameter has the seed-major leading dim (:class:`SeedMLP`); seed ``k``'s norm is
    over its slices only, and its scale ``min(1, max_norm / (norm + 1e-6))`` is torch's.
    """
    grads = [p.grad for p in params if p.grad is not None]
    norm = torch.stack([g.reshape(seeds, -1).pow(2).sum(-1) for g in grads]).sum(0).sqrt()
    if max_norm > 0:
        coef = (max_norm / (norm + 1e-6)).clamp(max=1.0)
        for g in grads:  # leading dim S or S * n (seed-major): scale seed k's slice
            g.view(seeds, -1).mul_(coef.unsqueeze(-1).to(g.dtype))
    return norm


def make_replay_buffer(cfg: TrainConfig) -> TensorDictReplayBuffer | SeedReplayBuffer:
    """``TensorDictReplayBuffer(LazyTensorStorage)``; ``run.seeds > 1``: a :class:`SeedReplayBuffer`."""
    d = cfg.dqn
    if cfg.run.seeds > 1:
        return SeedReplayBuffer(d.buffer_size, cfg.run.seeds, d.batch_size, device=cfg.run.device)
    return TensorDictReplayBuffer(storage=LazyTensorStorage(d.buffer_size, device=cfg.run.device), batch_size=d.batch_size)


def num_parameters(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


class _NoGrad(TensorDictModuleBase):
    """Runs a module under ``torch.no_grad()`` (acting needs no graph; ``Collector`` does this itself)."""

    def __init__(self, module: TensorDictModuleBase) -> None:
        super().__init__()
        self.module = module
        self.in_keys, self.out_keys = list(module.in_keys), list(module.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():
            return self.module(tensordict)


class DQNTrainer(FalconTrainer):
    """:class:`FalconTrainer` with the DQN learner (same loop, outputs and checkpoints).

    Per collector batch (one env step of every field): store the transitions, then run
    ``dqn.updates_per_step`` gradient updates (fractions accumulate) once
    ``dqn.learning_starts`` transitions are stored, each followed by the target updater's
    ``step()``. Epsilon anneals with ``EGreedyModule.step`` per completed trial or per frame
    (``dqn.eps_unit``).
    """

    needs_grad = True  # gradient updates in the loop
    #: ``run.seeds > 1``: the seeds at their budget ([S] bool on the parameters' device; None: none yet).
    _frozen_seeds: torch.Tensor | None = None

    # ------------------------------------------------------------------ learner hooks
    def _build_learner(self) -> None:
        cfg = self.cfg
        gym = cfg.env.kind == "gym"
        self._replay_keys = FLAT_REPLAY_KEYS if gym else REPLAY_KEYS
        self.qnet, self.policy, self.egreedy = (make_flat_dqn_policy if gym else make_dqn_policy)(cfg, self.env)
        self.loss, self.target_updater = make_dqn_loss(cfg, self.qnet)
        self.optimizer = torch.optim.Adam(self.loss.parameters(), lr=cfg.dqn.lr)
        self.buffer = make_replay_buffer(cfg)
        self.collector = make_collector(cfg, self.env, _NoGrad(self.policy), self._pre_reset)
        self.updates = 0
        self.update_credit = 0.0
        self.eps_progress = 0  # trials or frames already passed to egreedy.step()
        self.frames = 0
        # run.seeds > 1: each seed's trials or frames already passed to egreedy.step_seeds()
        self.seed_eps_progress = [0] * self.cfg.run.seeds

    def _learn(self, batch: TensorDictBase) -> dict[str, float]:
        flat = flatten_transitions(batch)
        self.buffer.extend(flat.select(*self._replay_keys).to(self.buffer.storage.device))
        self.frames += flat.numel()
        # Greedy Q at s of the active agents, as the collector's policy computed it (free).
        if self._replay_keys is FLAT_REPLAY_KEYS:
            q_mean = float(flat.get("chosen_action_value").mean())
        else:
            q, mask = flat.get(CHOSEN_VALUE, None), flat.get(MASK)
            q_mean = float(q.squeeze(-1)[mask].mean()) if q is not None and bool(mask.any()) else math.nan
        out = {"updates": 0, "loss": 0.0, "grad_norm": 0.0, "q": q_mean}
        if len(self.buffer) < self.cfg.dqn.learning_starts:
            return out
        self.update_credit += self.cfg.dqn.updates_per_step
        while self.update_credit >= 1.0:
            self.update_credit -= 1.0
            m = self._update()
            out["updates"] += 1
            for k in ("loss", "grad_norm"):
                out[k] += m[k]
        return out

    def _update(self, sample: TensorDictBase | None = None) -> dict[str, float]:
        """One gradient update (on ``sample``, default a replay sample) + the target update."""
        d = self.cfg.dqn
        sample = self.buffer.sample() if sample is None else sample
        if self.seeds > 1:
            return self._update_seeds(sample)
        loss = self.loss(sample)["loss"]
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        params = [p for g in self.optimizer.param_groups for p in g["params"]]
        if d.grad_clip > 0:
            gn = float(torch.nn.utils.clip_grad_norm_(params, d.grad_clip))
        else:
            gn = math.sqrt(sum(float(p.grad.pow(2).sum()) for p in params if p.grad is not None))
        self.optimizer.step()
        self.target_updater.step()
        self.updates += 1
        return {"loss": float(loss.detach()), "grad_norm": gn}

    def _update_seeds(self, sample: TensorDictBase) -> dict[str, float]:
        """``run.seeds > 1``: seed ``k``'s update is a single run's on its ``sample[k]``.

        The loss is the sum of the per-seed means (:func:`seed_loss`), gradients are clipped
        per seed (:func:`clip_grad_norm_per_seed_`), and Adam and the target updater work
        elementwise, so no seed's step depends on another seed's data. Metrics: means over seeds.
        """
        d = self.cfg.dqn
        per_seed = seed_loss(self.loss(sample)["loss"], sample.get(MASK))
        self.optimizer.zero_grad(set_to_none=True)
        per_seed.sum().backward()
        params = [p for g in self.optimizer.param_groups for p in g["params"]]
        gn = clip_grad_norm_per_seed_(params, self.seeds, d.grad_clip)
        frozen = self._frozen_seeds
        kept = None if frozen is None else [(t, t.view(self.seeds, -1)[frozen].clone()) for t in self._seed_tensors(params)]
        self.optimizer.step()
        self.target_updater.step()
        for t, rows in kept or ():  # seeds past their budget: weights, Adam moments and targets as they were
            t.view(self.seeds, -1)[frozen] = rows
        self.updates += 1
        return {"loss": float(per_seed.detach().mean()), "grad_norm": float(gn.mean())}

    def _freeze_seeds(self, done: tuple[bool, ...]) -> None:
        """Seeds at their budget: their rows of every seed-major tensor are restored after each update."""
        device = self.optimizer.param_groups[0]["params"][0].device
        self._frozen_seeds = torch.tensor(done, dtype=torch.bool, device=device) if any(done) else None

    def _seed_tensors(self, params: list[torch.Tensor]) -> list[torch.Tensor]:
        """Every tensor with the seed-major leading dim an update writes: the parameters (their
        ``.data``), the optimizer's per-parameter state of the same shape (Adam's moments) and
        the target network's parameters."""
        out = [p.data for p in params]
        for p in params:
            out += [v for v in self.optimizer.state.get(p, {}).values() if isinstance(v, torch.Tensor) and v.shape == p.shape]
        out += [t.data for t in self.loss.target_value_network_params.values(True, True)]
        return out

    @property
    def seeds(self) -> int:
        """``run.seeds``: independent DQNs trained together (1: a single run)."""
        return self.cfg.run.seeds

    def seed_qnet(self, k: int) -> TensorDictSequential:
        """Seed ``k``'s greedy masked Q network as a single run's ``qnet`` (a copy of its current weights).

        Runs on a batch of any number of fields (``[*B, n, D]`` observations), e.g. the
        held-out fields of :class:`~torchrl_falcon.evaluation.Evaluator`.
        """
        if self.seeds == 1:
            if k != 0:
                raise ValueError(f"seed {k} is invalid: this run has one seed (0)")
            return self.qnet
        one = dataclasses.replace(self.cfg, run=dataclasses.replace(self.cfg.run, seeds=1))
        n_actions = int(self.env.full_action_spec["agents", "action"].space.n)
        mlp = _agent_mlp(one, self.env.obs_dim, n_actions, self.env.n_agents)
        seed_mlp: SeedMLP = self.qnet[0].module
        mlp.params.data.update_(seed_mlp.seed_params(k))
        return TensorDictSequential(TensorDictModule(mlp, in_keys=[OBS], out_keys=[ACTION_VALUE]), self.qnet[1])

    def _account_learner(self, metrics: dict[str, float]) -> None:
        acc = self.block.learner
        if not math.isnan(metrics["q"]):
            acc["q"] = acc.get("q", 0.0) + metrics["q"]
            acc["q_n"] = acc.get("q_n", 0.0) + 1
        n = int(metrics["updates"])
        if not n:
            return
        acc["updates"] = acc.get("updates", 0.0) + n
        for k in ("loss", "grad_norm"):  # sums over updates
            acc[k] = acc.get(k, 0.0) + float(metrics[k])
            acc[f"{k}_n"] = acc.get(f"{k}_n", 0.0) + n

    @contextlib.contextmanager
    def _greedy_policy(self):
        yield _NoGrad(self.qnet)  # the greedy (masked) Q network: no exploration, no RNG

    def _eval_generators(self) -> list[torch.Generator]:
        return []

    def _set_exploration(self) -> None:
        if self.seeds > 1:  # each seed anneals by its own trials (or frames: one per env step)
            unit = self.cfg.dqn.eps_unit
            progress = list(self.seed_trials) if unit == "trials" else [self.env_steps] * self.seeds
            delta = [max(p - q, 0) for p, q in zip(progress, self.seed_eps_progress, strict=True)]
            if any(delta):
                self.egreedy.step_seeds(delta)
                self.seed_eps_progress = [max(p, q) for p, q in zip(progress, self.seed_eps_progress, strict=True)]
            return
        progress = self.trials if self.cfg.dqn.eps_unit == "trials" else self.frames
        if progress > self.eps_progress:
            self.egreedy.step(progress - self.eps_progress)
            self.eps_progress = progress

    def _epsilon(self) -> float:
        return float(self.egreedy.eps.mean())  # run.seeds > 1: the mean over seeds

    def _seed_epsilon(self, k: int) -> float:
        return float(self.egreedy.eps.reshape(-1)[k])

    def _model_size(self) -> float:
        return math.nan  # the metrics.csv `nodes` column: a DQN has no nodes

    def _seed_model_sizes(self) -> list[float]:
        return [math.nan] * self.seeds

    def model_size(self) -> dict[str, Any]:
        """Trainable parameters of one run's Q network (``run.seeds > 1``: per seed)."""
        n = num_parameters(self.qnet) / self.seeds
        return {"kind": "parameters", "value": float(n), "floats": float(n)}

    def _log_learner(self, log, step: int, row: dict[str, float]) -> None:
        acc = self.block.learner
        for k in ("loss", "q", "grad_norm"):  # q: greedy max-Q at s of the active agents when acting
            if acc.get(f"{k}_n"):
                log(f"dqn/{k}", acc[k] / acc[f"{k}_n"], step)
        log("dqn/updates", acc.get("updates", 0.0), step)
        log("dqn/buffer_size", float(len(self.buffer)), step)
        log("dqn/num_params", float(num_parameters(self.qnet)), step)

    def _bar_learner(self) -> dict[str, str]:
        acc = self.block.learner
        loss = acc["loss"] / acc["loss_n"] if acc.get("loss_n") else math.nan
        return {"eps": f"{self._epsilon():.3f}", "loss": f"{loss:.4f}", "upd": str(self.updates)}

    def _learner_state(self) -> dict[str, Any]:
        state = {
            "loss": self.loss.state_dict(),  # online and target parameters
            "optimizer": self.optimizer.state_dict(),
            "counters": {
                "updates": self.updates,
                "update_credit": self.update_credit,
                "eps_progress": self.eps_progress,
                "frames": self.frames,
                "seed_eps_progress": list(self.seed_eps_progress),
                "hard_counter": getattr(self.target_updater, "counter", None),
            },
            "buffer": self._buffer_state() if self.cfg.dqn.checkpoint_buffer else None,
        }
        return {"dqn": state}

    def _buffer_state(self) -> dict[str, Any]:
        """The stored transitions (storage order) and the writer position, as plain tensors.

        (``TensorDictReplayBuffer.state_dict()`` round-trips flat keys into a storage whose
        nested ``agents`` batch dims are lost, so the buffer is saved by hand.)
        """
        if isinstance(self.buffer, SeedReplayBuffer):
            return self.buffer.state_dict()
        n = len(self.buffer)
        data = self.buffer.storage.get(torch.arange(n)) if n else None
        flat = {} if data is None else {_join(k): v.clone() for k in self._replay_keys if (v := data.get(k)) is not None}
        w = self.buffer._writer
        return {"len": n, "data": flat, "cursor": int(w._cursor), "write_count": int(getattr(w, "_write_count", n))}

    def _load_buffer_state(self, state: dict[str, Any]) -> None:
        if isinstance(self.buffer, SeedReplayBuffer):
            return self.buffer.load_state_dict(state)
        n = int(state["len"])
        if not n:
            return
        td = TensorDict({}, batch_size=[n], device=self.buffer.storage.device)
        for k, v in state["data"].items():
            td.set(tuple(k.split("/")), v)
        if self._replay_keys is REPLAY_KEYS:
            agents = self.env.n_agents
            td.get("agents").batch_size = torch.Size([n, agents])
            td.get(("next", "agents")).batch_size = torch.Size([n, agents])
        self.buffer.extend(td)
        w = self.buffer._writer
        w._cursor = int(state["cursor"])
        if hasattr(w, "_write_count"):
            w._write_count = int(state["write_count"])

    def _check_learner_state(self, data: dict[str, Any], path: str | os.PathLike[str]) -> None:
        if data.get("dqn") is None:
            raise CheckpointError(f"checkpoint {path}: no 'dqn' entry (written by algo: falcon?); cannot resume a DQN run from it")
        check_dqn_state(data["dqn"], path, seeds=self.seeds)  # counters and buffer counts, before anything is restored

    def _load_learner_state(self, data: dict[str, Any], path: str | os.PathLike[str]) -> None:
        state = data.get("dqn")
        if state is None:
            raise CheckpointError(f"checkpoint {path}: no 'dqn' entry (written by algo: falcon?); cannot resume a DQN run from it")
        try:
            self.loss.load_state_dict(state["loss"])
            self.optimizer.load_state_dict(state["optimizer"])
        except (RuntimeError, ValueError, KeyError) as exc:
            raise CheckpointError(f"checkpoint {path}: the DQN does not fit this config ({exc})") from exc
        c = state["counters"]
        self.updates = int(c["updates"])
        self.update_credit = float(c["update_credit"])
        self.eps_progress = int(c["eps_progress"])
        self.frames = int(c["frames"])
        self.seed_eps_progress = [int(v) for v in c.get("seed_eps_progress", [0] * self.seeds)]
        if c.get("hard_counter") is not None and hasattr(self.target_updater, "counter"):
            self.target_updater.counter = c["hard_counter"]
        if state.get("buffer") is not None:
            try:
                self._load_buffer_state(state["buffer"])
            except (RuntimeError, ValueError, KeyError, IndexError) as exc:
                raise CheckpointError(f"checkpoint {path}: the replay buffer does not fit this config ({exc})") from exc
        else:
            self._say("note: the checkpoint holds no replay buffer (dqn.checkpoint_buffer: false); it refills from empty")


def _join(key: str | tuple[str, ...]) -> str:
    return key if isinstance(key, str) else "/".join(key)
