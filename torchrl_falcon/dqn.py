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
from torchrl_falcon.envs import MinefieldEnv
from torchrl_falcon.objectives import flatten_transitions
from torchrl_falcon.train_config import DQNConfig, TrainConfig
from torchrl_falcon.trainer import FalconTrainer, make_collector

__all__ = [
    "FLAT_REPLAY_KEYS",
    "REPLAY_KEYS",
    "DQNTrainer",
    "make_dqn_loss",
    "make_dqn_policy",
    "make_replay_buffer",
    "num_parameters",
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


def make_dqn_policy(cfg: TrainConfig, env: MinefieldEnv) -> tuple[TensorDictSequential, TensorDictSequential, EGreedyModule]:
    """``(qnet, policy, egreedy)``: the greedy masked Q network and the exploring policy.

    ``qnet`` = MultiAgentMLP -> QValueModule (what the loss trains); ``policy`` = qnet ->
    EGreedyModule (what the collector runs). ``agents.shared`` (the usual choice for DQN)
    shares one MLP between the agents; otherwise each agent has its own.
    """
    d: DQNConfig = cfg.dqn
    n_actions = int(env.full_action_spec["agents", "action"].space.n)
    mlp = MultiAgentMLP(
        n_agent_inputs=env.obs_dim,
        n_agent_outputs=n_actions,
        n_agents=env.n_agents,
        centralised=False,
        share_params=cfg.agents.shared,
        depth=len(d.hidden),
        num_cells=list(d.hidden),
        activation_class=_ACTIVATIONS[d.activation],
        device=cfg.run.device,
    )
    net = TensorDictModule(mlp, in_keys=[OBS], out_keys=[ACTION_VALUE])
    qvalue = QValueModule(
        action_value_key=ACTION_VALUE,
        action_mask_key=ACTION_MASK,
        out_keys=[ACTION, ACTION_VALUE, CHOSEN_VALUE],
        action_space="categorical",
    )
    qnet = TensorDictSequential(net, qvalue)
    # EGreedyModule.update_mask() writes into its spec: give it a copy of the env's spec.
    egreedy = EGreedyModule(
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
    """``(DQNLoss, target updater)`` with multi-agent keys and dead agents masked out (gym: root keys)."""
    d = cfg.dqn
    loss = DQNLoss(qnet, delay_value=True, double_dqn=d.double_dqn, loss_function=d.loss, action_space="categorical")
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


def make_replay_buffer(cfg: TrainConfig) -> TensorDictReplayBuffer:
    d = cfg.dqn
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

    def _update(self) -> dict[str, float]:
        d = self.cfg.dqn
        sample = self.buffer.sample()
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
        progress = self.trials if self.cfg.dqn.eps_unit == "trials" else self.frames
        if progress > self.eps_progress:
            self.egreedy.step(progress - self.eps_progress)
            self.eps_progress = progress

    def _epsilon(self) -> float:
        return float(self.egreedy.eps)

    def _model_size(self) -> float:
        return math.nan  # the metrics.csv `nodes` column: a DQN has no nodes

    def model_size(self) -> dict[str, Any]:
        n = num_parameters(self.qnet)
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
        n = len(self.buffer)
        data = self.buffer.storage.get(torch.arange(n)) if n else None
        flat = {} if data is None else {_join(k): v.clone() for k in self._replay_keys if (v := data.get(k)) is not None}
        w = self.buffer._writer
        return {"len": n, "data": flat, "cursor": int(w._cursor), "write_count": int(getattr(w, "_write_count", n))}

    def _load_buffer_state(self, state: dict[str, Any]) -> None:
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
