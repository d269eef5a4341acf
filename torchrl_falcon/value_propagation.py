"""Faster value propagation for TD-FALCON: backward trial replay, n-step targets, experience replay.

With a delayed reward (0 except 1 at the target) the one-step TD update (eqs. 6-8) moves the
terminal value back one state per visit: a ~10-step path needs many trials before its first
state learns anything. :class:`ValuePropagation` wraps :class:`~torchrl_falcon.objectives.FalconLoss`
(it is what ``FalconTrainer`` calls to learn a collector batch when any ``propagation`` option is
on) and adds, each option off by default (``PropagationConfig``):

- ``backward_replay`` (``passes: k``): when an agent's trial ends (its own terminal step, or the
  field's end), its transitions are re-presented last to first, ``k`` times, each with the TD
  target recomputed from the current network (:meth:`TDFalcon.update`). The terminal value
  reaches the first state in one pass: with ``td_alpha = 1`` and eq. (7) the first state of a
  3-step trial ending in reward 1 learns ``discount ** 2``.
- ``n_step: n``: the online update learns transition ``t`` at step ``t + n - 1`` with the target
  ``G = r_t + g r_(t+1) + ... + g^(k-1) r_(t+k-1) + g^k V(s_(t+k))``, ``k = n`` or less
  where the trial ends first (no bootstrap after a terminal step; a timeout bootstraps as
  ``td.bootstrap_on_truncation`` says); V is the rule's next-state value (``max_a Q`` for
  Q-learning, the epsilon-greedy expectation for expected SARSA). The bounded rule (eq. 8) applies to ``G`` as to the
  one-step target. ``falcon.failure_target: reward`` (a failure learned as Q = r) applies only to
  a window of one step that ends in the failure: a state k > 1 steps before a mine keeps the TD
  target (its return under the actions taken, exploration included, is not its value).
- ``replay_k: k`` (``replay_size``): every learned transition goes to a TorchRL
  ``TensorDictReplayBuffer(LazyTensorStorage(replay_size))``; after each env step ``k`` sampled
  ones are re-learned one after another with targets from the current network
  (:meth:`TDFalcon.update_sequence`, one-step rule).

Re-presentations use the same rule as the online update (``falcon.td_rule`` eqs. 7/8,
``failure_target``): re-presenting a failure is idempotent (Q = 0 again), and a success's
``Q -> 1`` under eq. (8) is its true value, so repetition never pushes a value past its target.
An agent's trial is one stream: its own active transitions in one field (a shared network with
several agents per field keeps one stream per agent). Several streams of one network that end
at the same step are replayed one after another (env order, then agent order), different
networks in parallel.

Everything the options keep between steps (trial buffers, the replay buffer and its sampler's
generator) is in :meth:`ValuePropagation.state_dict`, so a resumed run is the same run.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_falcon.objectives import FalconLoss, flatten_transitions
from torchrl_falcon.rules import RULES
from torchrl_falcon.td_falcon import TDUpdate
from torchrl_falcon.train_config import PropagationConfig

__all__ = ["ValuePropagation"]

NestedKey = str | tuple[str, ...]
# Trial-buffer fields, network layout [N, S, L, ...] (N networks, S streams, L steps).
_FIELDS = ("state", "action", "reward", "next_state", "terminal", "next_mask")


def _next(key: NestedKey) -> tuple[str, ...]:
    return ("next", key) if isinstance(key, str) else ("next", *key)


def _per_agent(x: torch.Tensor, m: int, n: int, key: NestedKey) -> torch.Tensor:
    """``[M, n]`` from ``[M, n]`` / ``[M, n, 1]``, or a per-env ``[M]`` / ``[M, 1]`` expanded to every agent."""
    if x.numel() == m * n and x.shape[:1] == (m,):
        return x.reshape(m, n)
    if x.numel() == m:
        return x.reshape(m, 1).expand(m, n)
    raise ValueError(f"ValuePropagation: the entry at {key!r} has shape {list(x.shape)}; expected one value per agent [{m}, {n}] or per env [{m}, 1]")


class ValuePropagation:
    """``FalconLoss`` plus the ``propagation`` options (see the module doc); call it on a collector batch.

    Args:
        loss: the :class:`FalconLoss` of the policy (its keys and ``bootstrap_on_truncation``).
        cfg: the ``propagation`` section.
        seed: seeds the replay sampler's generator.

    Returns (``__call__``): the loss's metrics TensorDict; ``nodes_created`` and ``q_clipped``
    also count the re-presentations, ``re_presented`` counts them (``td_error*``, ``q``,
    ``target`` and ``num_updates`` stay those of the online update).
    """

    def __init__(self, loss: FalconLoss, cfg: PropagationConfig, seed: int = 0) -> None:
        if loss.needs_next_action and cfg.enabled:
            ok = ", ".join(name for name, rule in RULES.items() if not rule.needs_next_action)
            raise ValueError(
                f"propagation options need a rule that does not read the next action taken (falcon.td_rule one of {ok}), got "
                f"{loss.falcon.config.td_rule!r}: a re-presented SARSA target needs the action the current policy would take"
            )
        self.loss = loss
        self.policy = loss.policy
        self.falcon = loss.policy.falcon
        self.cfg = cfg
        self.device = self.falcon.art.weight.device
        self.dtype = self.falcon.art.weight.dtype
        self.keep_trials = cfg.backward_replay or cfg.n_step > 1
        self.buffers: dict[str, torch.Tensor] | None = None  # [N, S, L, ...], made at the first batch
        self.length: torch.Tensor | None = None  # [N, S] transitions stored in the current trial
        self.head: torch.Tensor | None = None  # [N, S] n-step: transitions already learned online
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(int(seed))
        self.replay = None
        if cfg.replay_k > 0:
            from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

            self.replay = TensorDictReplayBuffer(
                storage=LazyTensorStorage(cfg.replay_size, device=self.device), batch_size=cfg.replay_k, generator=self.generator
            )
        self._created = torch.zeros((), device=self.device)
        self._clipped = torch.zeros((), device=self.device)
        self._re_presented = 0

    # ------------------------------------------------------------------ one env step
    @torch.no_grad()
    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        self._created = torch.zeros((), device=self.device)
        self._clipped = torch.zeros((), device=self.device)
        self._re_presented = 0
        tr = self.transitions(batch)
        if self.cfg.n_step > 1:
            metrics = self._n_step_online(tr)
        else:
            metrics = self.loss(batch)
            if self.keep_trials:
                self._append(tr)
        if self.keep_trials:
            self._end_trials(tr["done"])
        if self.replay is not None:
            self._experience_replay(tr)
        metrics = metrics.clone()
        metrics.set("nodes_created", metrics.get("nodes_created") + self._created.to(metrics.get("nodes_created").dtype))
        metrics.set("q_clipped", metrics.get("q_clipped") + self._clipped.to(metrics.get("q_clipped").dtype))
        metrics.set("re_presented", torch.tensor(float(self._re_presented), device=metrics.device))
        nodes = self.falcon.num_nodes.to(torch.float32)  # after the re-presentations
        metrics.set("num_nodes", nodes)
        metrics.set("num_nodes_mean", nodes.mean())
        return metrics

    def transitions(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """The batch's transitions in network layout ``[N, S, ...]`` (what ``FalconLoss`` learns).

        ``terminal``: no bootstrap (terminated, or truncated without ``bootstrap_on_truncation``);
        ``done``: the stream's trial ends here (terminated, truncated or the field's ``done``);
        ``next_mask``: all True where there is no mask, or the transition is inactive or terminal
        (its value is never used there, and :meth:`TDFalcon.update` wants a feasible action).
        """
        keys = self.loss.tensor_keys
        policy = self.policy
        flat = flatten_transitions(batch)

        def need(key: NestedKey) -> torch.Tensor:
            x = flat.get(key, None)
            if x is None:
                raise KeyError(f"ValuePropagation: the batch has no entry {key!r} (keys: {list(flat.keys(True, True))})")
            return x

        obs = need(keys.observation)
        next_obs = need(_next(keys.observation))
        action = policy.action_index(need(keys.action))
        next_mask = None if keys.action_mask is None else flat.get(_next(keys.action_mask), None)
        if not policy.agent_dim:
            obs, next_obs, action = obs.unsqueeze(-2), next_obs.unsqueeze(-2), action.unsqueeze(-1)
            next_mask = None if next_mask is None else next_mask.unsqueeze(-2)
        m, n = obs.shape[0], obs.shape[1]
        reward = _per_agent(need(_next(keys.reward)), m, n, keys.reward).to(self.dtype)
        terminated = _per_agent(need(_next(keys.terminated)), m, n, keys.terminated).bool()
        truncated = flat.get(_next(keys.truncated), None) if keys.truncated is not None else None
        truncated = torch.zeros_like(terminated) if truncated is None else _per_agent(truncated, m, n, keys.truncated).bool()
        root_done = flat.get(("next", "done"), None)
        done = terminated | truncated
        if root_done is not None:
            done = done | _per_agent(root_done, m, n, "done").bool()
        terminal = terminated if self.loss.bootstrap_on_truncation else terminated | truncated
        active = flat.get(keys.mask, None) if keys.mask is not None else None
        active = torch.ones(m, n, dtype=torch.bool, device=obs.device) if active is None else _per_agent(active, m, n, keys.mask).bool()

        def net1(x: torch.Tensor) -> torch.Tensor:
            return policy.to_networks(x.reshape(m, n, 1)).squeeze(-1)

        out = {
            "state": policy.to_networks(obs.to(self.dtype)),
            "next_state": policy.to_networks(next_obs.to(self.dtype)),
            "action": net1(action.long()),
            "reward": net1(reward),
            "terminal": net1(terminal),
            "done": net1(done),
            "active": net1(active),
        }
        mask_ok = (~out["active"] | out["terminal"]).unsqueeze(-1)
        if next_mask is None:
            out["next_mask"] = torch.ones(*out["action"].shape, self.falcon.n_actions, dtype=torch.bool, device=obs.device)
        else:
            out["next_mask"] = policy.to_networks(next_mask.bool()) | mask_ok
        return out

    # ------------------------------------------------------------------ trial buffers
    def _append(self, tr: dict[str, torch.Tensor]) -> None:
        """Store each active transition at its stream's next position (grows the buffer by doubling)."""
        n, s = tr["action"].shape
        if self.buffers is None:
            self.buffers = {k: torch.zeros(n, s, 16, *tr[k].shape[2:], dtype=tr[k].dtype, device=self.device) for k in _FIELDS}
            self.length = torch.zeros(n, s, dtype=torch.long, device=self.device)
            self.head = torch.zeros(n, s, dtype=torch.long, device=self.device)
        if tuple(self.length.shape) != (n, s):
            raise ValueError(f"ValuePropagation: a batch of {s} streams per network, the trial buffers hold {self.length.shape[1]}")
        active = tr["active"]
        cap = self.buffers["action"].shape[2]
        if int(self.length.max()) >= cap:
            self.buffers = {k: torch.cat([b, torch.zeros_like(b)], dim=2) for k, b in self.buffers.items()}
        net, slot = active.nonzero(as_tuple=True)
        pos = self.length[net, slot]
        for k in _FIELDS:
            self.buffers[k][net, slot, pos] = tr[k][net, slot]
        self.length[net, slot] += 1

    def _rounds(self, due: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Split the due streams ``[N, S]`` into rounds of at most one stream per network.

        Round r holds each network's r-th due stream (stream order): ``(slot [N], present [N])``.
        """
        rank = due.long().cumsum(1) - 1
        rounds = []
        for r in range(int(due.sum(1).max()) if due.any() else 0):
            hit = due & (rank == r)
            rounds.append((hit.long().argmax(1), hit.any(1)))
        return rounds

    def _gather(self, slot: torch.Tensor, pos: torch.Tensor) -> dict[str, torch.Tensor]:
        """Each network's transition ``pos`` of stream ``slot`` (``[N]`` indices; clamped into the buffer)."""
        nets = torch.arange(slot.shape[0], device=self.device)
        pos = pos.clamp(0, self.buffers["action"].shape[2] - 1)
        return {k: b[nets, slot, pos] for k, b in self.buffers.items()}

    def _count(self, out: Any, active: torch.Tensor, re_presented: bool = True) -> None:
        learn = out.learn
        self._created = self._created + learn.created.sum(dtype=torch.float32)
        self._clipped = self._clipped + (out.clipped & learn.learned).sum(dtype=torch.float32)
        if re_presented:
            self._re_presented += int(active.sum())

    def _end_trials(self, done: torch.Tensor) -> None:
        """Streams whose trial ended: n-step flush, then backward replay; then the stream starts afresh."""
        if self.buffers is None:
            return
        ended = done & (self.length > 0)
        if not bool(ended.any()):
            return
        for slot, present in self._rounds(ended):
            nets = torch.arange(slot.shape[0], device=self.device)
            length = torch.where(present, self.length[nets, slot], 0)
            if self.cfg.n_step > 1:  # the trial's last transitions, windows cut at its end, oldest first
                head = self.head[nets, slot]
                for i in range(int((length - head).clamp_min(0).max())):
                    pos = head + i
                    self._learn_n_step(slot, pos, (pos < length) & present, length, re_presented=False)
            if self.cfg.backward_replay:
                for _ in range(self.cfg.passes):
                    for t in range(int(length.max())):
                        pos = length - 1 - t
                        self._re_present(self._gather(slot, pos), (pos >= 0) & present)
        self.length[ended] = 0
        self.head[ended] = 0

    def _re_present(self, tr: dict[str, torch.Tensor], active: torch.Tensor) -> None:
        """One stored transition per network, one-step target from the current network (eqs. 6-8)."""
        if not bool(active.any()):
            return
        out = self.falcon.update(
            tr["state"], tr["action"], tr["reward"], tr["next_state"], tr["terminal"], tr["next_mask"] | ~active.unsqueeze(-1), None, active,
            next_epsilon=self.loss.next_epsilon(),
        )
        self._count(out, active)

    # ------------------------------------------------------------------ n-step
    def _n_step_online(self, tr: dict[str, torch.Tensor]) -> TensorDictBase:
        """Store the step, then learn each stream's transition that now has n steps after it (one per stream)."""
        self._append(tr)
        n = self.cfg.n_step
        due = (self.length - self.head) >= n
        qs, targets, errors, learned = [], [], [], []
        created = torch.zeros((), device=self.device)
        clipped = torch.zeros((), device=self.device)
        for slot, present in self._rounds(due):
            nets = torch.arange(slot.shape[0], device=self.device)
            pos = self.head[nets, slot]
            out = self._learn_n_step(slot, pos, present, self.length[nets, slot], count=False)
            self.head[nets[present], slot[present]] += 1
            ok = out.learn.learned
            qs.append(out.q[ok]), targets.append(out.target[ok]), errors.append(out.td_error[ok]), learned.append(ok)
            created = created + out.learn.created.sum(dtype=torch.float32)
            clipped = clipped + (out.clipped & ok).sum(dtype=torch.float32)
        return self._metrics(qs, targets, errors, learned, created, clipped)

    def _learn_n_step(
        self, slot: torch.Tensor, pos: torch.Tensor, active: torch.Tensor, end: torch.Tensor, count: bool = True, re_presented: bool = True
    ) -> Any:
        """Learn transition ``pos`` of stream ``slot`` (per network) with the n-step target.

        The window is ``pos .. min(pos + n, end) - 1`` (``end``: the stream's stored length).
        Through :meth:`TDFalcon.td_target` with reward ``G`` and next value ``g^(k-1) max Q``, so
        its ``g *`` makes ``g^k``; a window of k > 1 steps ending in a terminal step passes
        ``terminated=False`` and next value 0 (no bootstrap, and no ``failure_target`` override).
        """
        falcon, n, g = self.falcon, self.cfg.n_step, self.falcon.config.discount
        k = (end - pos).clamp(1, n)  # [N] window lengths
        ret = torch.zeros(pos.shape[0], dtype=self.dtype, device=self.device)
        for i in range(n):  # G = sum_i g^i r_(pos+i) over the window
            r = self._gather(slot, pos + i)["reward"]
            ret = ret + torch.where(i < k, (g**i) * r, torch.zeros_like(r))
        first = self._gather(slot, pos)
        last = self._gather(slot, pos + k - 1)
        q_all = falcon.q_values(first["state"])
        q = q_all.gather(-1, first["action"].unsqueeze(-1)).squeeze(-1)
        # V(s_(t+k)) by the rule (torchrl_falcon/rules.py): max_a Q for Q-learning, the policy's expectation for
        # expected SARSA; a row with no feasible action (a terminal step) is not finite or unused.
        q_next = falcon.rule.next_value(falcon.q_values(last["next_state"]), mask=last["next_mask"], epsilon=self.loss.next_epsilon())
        terminal = last["terminal"]
        value = torch.where(terminal | ~torch.isfinite(q_next), torch.zeros_like(q_next), q_next) * torch.pow(torch.full_like(q_next, g), (k - 1).to(self.dtype))
        q_new, td_error, clipped = falcon.td_target(q, ret, value, terminal & (k == 1))
        learn = falcon.learn_target(first["state"], first["action"], q_new, active)
        out = TDUpdate(q=q, target=q_new, td_error=torch.where(learn.learned, td_error, 0.0), clipped=clipped & learn.learned, learn=learn)
        if count:
            self._count(out, active, re_presented)
        return out

    def _metrics(self, qs, targets, errors, learned, created, clipped) -> TensorDictBase:
        """The online update's metrics, as ``FalconLoss`` reports them."""
        dev = self.device
        nodes = self.falcon.num_nodes.to(torch.float32)

        def mean(xs: list[torch.Tensor]) -> torch.Tensor:
            x = torch.cat(xs).to(torch.float32) if xs else torch.zeros(0, device=dev)
            return x.mean() if x.numel() else torch.zeros((), device=dev)

        count = float(sum(int(x.sum()) for x in learned))
        vals = {
            "td_error": mean(errors),
            "td_error_abs": mean([e.abs() for e in errors]),
            "q": mean(qs),
            "target": mean(targets),
            "resets": torch.zeros((), device=dev),
            "nodes_created": created,
            "q_clipped": clipped,
            "num_updates": torch.tensor(count, device=dev),
            "num_nodes": nodes,
            "num_nodes_mean": nodes.mean(),
        }
        return TensorDict(vals, batch_size=[], device=dev)

    # ------------------------------------------------------------------ experience replay
    def _experience_replay(self, tr: dict[str, torch.Tensor]) -> None:
        """Store this step's active transitions, then re-learn ``replay_k`` sampled ones in order."""
        keep = tr["active"].any(0)  # stream positions where some network learned
        if bool(keep.any()):
            idx = keep.nonzero().squeeze(-1)
            fields = (*_FIELDS, "active")
            entry = {k: tr[k].index_select(1, idx).transpose(0, 1) for k in fields}  # [S', N, ...]
            self.replay.extend(TensorDict(entry, batch_size=[idx.numel()], device=self.device))
        if len(self.replay) == 0:
            return
        sample = self.replay.sample()
        seq = {k: sample.get(k).transpose(0, 1) for k in (*_FIELDS, "active")}  # [N, k, ...]
        active = seq["active"]
        out = self.falcon.update_sequence(
            seq["state"], seq["action"], seq["reward"], seq["next_state"], seq["terminal"],
            seq["next_mask"] | ~active.unsqueeze(-1), None, active, next_epsilon=self.loss.next_epsilon(),
        )
        self._count(out, active)

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Trial buffers, the replay buffer and the sampler's generator (exact resume)."""
        state: dict[str, Any] = {"generator": self.generator.get_state()}
        if self.buffers is not None:
            state["trials"] = {"buffers": dict(self.buffers), "length": self.length, "head": self.head}
        if self.replay is not None:
            # By hand, as plain tensors: the buffer's own state_dict does not survive the
            # checkpoint's weights_only round trip (the storage comes back 0-dim).
            n = len(self.replay)
            data = self.replay.storage.get(torch.arange(n)) if n else None
            state["replay"] = {
                "len": n,
                "data": {} if data is None else {k: data.get(k).clone() for k in (*_FIELDS, "active")},
                "writer": {k: int(v) for k, v in self.replay.writer.state_dict().items()},
            }
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.generator.set_state(state["generator"].cpu() if isinstance(state["generator"], torch.Tensor) else state["generator"])
        trials = state.get("trials")
        if trials is not None:
            # copies: the state may be another live learner's (its tensors change in place)
            self.buffers = {k: trials["buffers"][k].to(self.device, copy=True) for k in _FIELDS}
            self.length = trials["length"].to(self.device, copy=True)
            self.head = trials["head"].to(self.device, copy=True)
        elif self.keep_trials:
            self.buffers = self.length = self.head = None
        if self.replay is not None:
            if "replay" not in state:
                raise KeyError("replay")
            rep = state["replay"]
            n = int(rep["len"])
            if n:
                data = {k: rep["data"][k].to(self.device, copy=True) for k in (*_FIELDS, "active")}
                self.replay.extend(TensorDict(data, batch_size=[n], device=self.device))  # storage order kept
            self.replay.writer.load_state_dict(dict(rep["writer"]))
