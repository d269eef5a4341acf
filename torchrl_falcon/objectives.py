"""``FalconLoss``: the TD-FALCON update as a TorchRL ``LossModule`` without gradients.

``FalconLoss(policy)(batch)`` takes a batch of transitions (root: s, a, active mask;
``"next"``: r, s', terminated/truncated, next action mask), computes the TD target of the
configured rule (``TDFalconConfig.td_rule``, a :mod:`torchrl_falcon.rules` rule: Q-learning
eq. 7, SARSA, expected SARSA, or the bounded forms eq. 8) and applies ART learning *in place* on the policy's :class:`TDFalcon`. It returns a
TensorDict of metrics and no ``loss_*`` key: there is nothing to back-propagate.

Semantics:

- Transitions are learned one after another in the batch's order (exact sequential
  semantics, :meth:`TDFalcon.update_sequence`): time-major if the batch has a dim named
  ``"time"`` (TorchRL collectors), then env order. Independent networks learn their own
  agent's transitions (all agents in parallel, one network each); a shared network learns
  the agents of one env step in agent order.
- Only agents active at s (the policy's ``mask_key``, e.g. ``("agents", "mask")``) learn;
  an env step where no agent of any network is active is skipped.
- Terminal (no bootstrap) = ``("next", terminated_key)``. A timeout (``truncated_key``)
  bootstraps from s' by default; ``bootstrap_on_truncation=False`` treats it as terminal.
- The max over next actions honours ``("next", action_mask_key)``; the SARSA rules need
  the next action at ``("next", action_key)`` (``FalconCollector`` writes it with
  ``next_action=True``); expected SARSA reads the policy's current epsilon
  (:meth:`FalconLoss.next_epsilon`).
- Keys (the examples are the minefield's) come from the policy; a flat env (one agent
  without the agent dim) and one-hot actions are handled as the policy writes them.

:class:`FalconStepper` is the thin adapter that runs the loss under
``torchrl.trainers.Trainer(optimizer=None, optimization_stepper=FalconStepper())``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule
from torchrl.trainers import OptimizationStepper

from torchrl_falcon.collector import any_true
from torchrl_falcon.fusion_art import LearnResult
from torchrl_falcon.no_grad import no_grad
from torchrl_falcon.policy import FalconPolicy, missing_key_error
from torchrl_falcon.td_falcon import TDUpdate

__all__ = ["FalconLoss", "FalconStepper", "flatten_transitions"]

NestedKey = str | tuple[str, ...]


def _next(key: NestedKey) -> tuple[str, ...]:
    return ("next", key) if isinstance(key, str) else ("next", *key)


def flatten_transitions(batch: TensorDictBase) -> TensorDictBase:
    """A ``[M]`` view of a batch in learning order: time-major (dim named ``"time"``), then env."""
    if batch.ndim == 1:
        return batch  # already [M] (one dim: env or time, either is the learning order)
    if batch.ndim == 0:
        return batch.unsqueeze(0)
    names = list(batch.names)
    if "time" in names and names.index("time") != 0:
        batch = batch.transpose(0, names.index("time"))
    return batch.reshape(-1)


class FalconLoss(LossModule):
    """TD-FALCON update (paper Table 1, steps 5-6) over a batch of transitions.

    Every key comes from the policy (``policy.observation_key``, ``action_key``,
    ``action_mask_key``, ``mask_key``, ``reward_key``, ``terminated_key``,
    ``truncated_key``; :meth:`FalconPolicy.from_env` reads them from the env's specs), so
    they are set in one place. ``set_keys(name=key)`` still overrides one
    (``set_keys(name=None)`` goes back to the policy's). A root reward or done flag in a
    grouped env applies to every agent.

    Args:
        policy: the :class:`FalconPolicy` whose networks learn (in place).
        bootstrap_on_truncation: a timeout bootstraps from s' (default) or is terminal.

    Example (a flat gymnasium env; ``tests/test_public_api.py`` runs it)::

        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from torchrl_falcon import FalconCollector, FalconInputs, FalconLoss, FalconPolicy
        >>> env = TransformedEnv(GymEnv("FrozenLake-v1", is_slippery=False), FalconInputs())
        >>> policy = FalconPolicy.from_env(env, preset="tabular", epsilon=0.2, seed=1)
        >>> loss = FalconLoss(policy)  # keys from the policy
        >>> loss.in_keys[:2]
        ['observation', 'action']
        >>> for batch in FalconCollector(env, policy, total_frames=1000):  # one env step per batch
        ...     metrics = loss(batch)  # learns in place; metrics only, no loss_* key
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):  # greedy
        ...     episode = env.rollout(100, policy)
        >>> episode["next", "reward"].sum().item()  # the greedy episode reaches the goal
        1.0
    """

    @dataclass
    class _AcceptedKeys:
        """The entries read (the defaults are the policy's keys, see :class:`FalconLoss`)."""

        observation: NestedKey = ("agents", "observation")
        action: NestedKey = ("agents", "action")
        action_mask: NestedKey | None = ("agents", "action_mask")
        mask: NestedKey | None = ("agents", "mask")
        reward: NestedKey = ("agents", "reward")
        terminated: NestedKey = ("agents", "terminated")
        truncated: NestedKey | None = ("agents", "truncated")

    default_keys = _AcceptedKeys

    def __init__(self, policy: FalconPolicy, *, bootstrap_on_truncation: bool = True) -> None:
        super().__init__()
        self.policy = policy
        self.bootstrap_on_truncation = bool(bootstrap_on_truncation)
        # The policy is where keys are set (FalconPolicy.from_env reads them from the env's
        # specs); set_keys(name=None) goes back to the policy's key, not a hard-coded one.
        policy_keys = dict(
            observation=policy.observation_key,
            action=policy.action_key,
            action_mask=policy.action_mask_key,
            mask=policy.mask_key,
            reward=policy.reward_key,
            terminated=policy.terminated_key,
            truncated=policy.truncated_key,
        )
        self.default_keys = functools.partial(self._AcceptedKeys, **policy_keys)
        self._tensor_keys = self.default_keys()
        # (update, single): single = the update is [N] (one transition per network), unsqueezed on access.
        self._set_last(None, False)

    @property
    def in_keys(self) -> list[NestedKey]:
        """Entries read: s, a and the active mask at the root; r, s', done flags, next mask under ``"next"``."""
        k = self.tensor_keys
        keys: list[NestedKey] = [k.observation, k.action]
        if k.mask is not None:
            keys.append(k.mask)
        keys += [_next(k.observation), _next(k.reward), _next(k.terminated)]
        if k.truncated is not None:
            keys.append(_next(k.truncated))
        if k.action_mask is not None:
            keys.append(_next(k.action_mask))
        if self.needs_next_action:
            keys.append(_next(k.action))
        return keys

    @property
    def out_keys(self) -> list[str]:
        """The metrics :meth:`forward` returns (no ``loss_*`` key: nothing to back-propagate)."""
        return [*self._MEAN_KEYS, "nodes_created", "q_clipped", "num_updates", "num_nodes", "num_nodes_mean"]

    @property
    def last_update(self) -> TDUpdate | None:
        """What the last :meth:`forward` learned: ``[N, S]`` tensors, None if nothing was learned."""
        out, single = self._last
        if out is not None and single:
            learn = out.learn
            out = TDUpdate(
                q=out.q.unsqueeze(1),
                target=out.target.unsqueeze(1),
                td_error=out.td_error.unsqueeze(1),
                clipped=out.clipped.unsqueeze(1),
                learn=LearnResult(
                    winner=learn.winner.unsqueeze(1),
                    created=learn.created.unsqueeze(1),
                    learned=learn.learned.unsqueeze(1),
                    resets=learn.resets.unsqueeze(1),
                ),
            )
            self._set_last(out, False)
        return out

    def _set_last(self, out: TDUpdate | None, single: bool) -> None:
        # Not through LossModule.__setattr__ (its key bookkeeping costs more than a whole
        # kernel call, once per step): a plain attribute, never a parameter or buffer.
        self.__dict__["_last"] = (out, single)

    def _forward_value_estimator_keys(self, **kwargs: object) -> None:  # no value estimator
        return None

    @property
    def policy(self) -> FalconPolicy:
        """The policy whose networks learn (a registered submodule; read from the registry
        directly: LossModule's attribute fallback costs ~5 us, read on every step)."""
        try:
            return self._modules["policy"]  # type: ignore[return-value]
        except KeyError:
            raise AttributeError("policy") from None

    @property
    def falcon(self):
        return self.policy.falcon

    def _read_plan(self) -> tuple:
        """The entries :meth:`learn` reads, as full keys (built once per key set, not per step)."""
        k = self.tensor_keys
        falcon = self.falcon
        sig = (k.observation, k.action, k.action_mask, k.mask, k.reward, k.terminated, k.truncated, self.bootstrap_on_truncation, falcon)
        plan = self.__dict__.get("_plan")
        if plan is None or plan[0] != sig:
            plan = (sig, (
                k.observation, _next(k.observation), k.action, _next(k.reward), _next(k.terminated),
                # a timeout is read only when it ends bootstrapping
                None if k.truncated is None or self.bootstrap_on_truncation else _next(k.truncated),
                k.mask, None if k.action_mask is None else _next(k.action_mask),
                # the next action only for SARSA (the networks' config is frozen)
                _next(k.action) if self.needs_next_action else None,
            ))
            self.__dict__["_plan"] = plan
        return plan[1]

    @property
    def needs_next_action(self) -> bool:
        """The rule (SARSA) bootstraps from the next action actually taken (``TDRule.needs_next_action``)."""
        return self.falcon.rule.needs_next_action

    def next_epsilon(self) -> float | torch.Tensor | None:
        """The policy's exploration rate per network, for a rule that reads the policy at s'
        (``TDRule.needs_policy``: expected SARSA); None for the others.

        The policy's current epsilon (a float, or one per network with ``per_env``): the
        trainer sets it before each step, so it is the rate the policy acts with at s'.
        """
        policy = self.policy
        if not policy.falcon.rule.needs_policy:
            return None
        if not policy.per_env:
            return policy.epsilon
        e = policy.epsilons  # [num_envs]: one network per env (shared), else n_agents per env
        return e if policy.shared else e.repeat_interleave(policy.n_agents)

    def _net(self, x: torch.Tensor) -> torch.Tensor:
        """``[M, n, ...]`` agent layout -> ``[N, S, ...]`` network layout (S = M or M * n)."""
        return self.policy.to_networks(x)

    def _net1(self, x: torch.Tensor) -> torch.Tensor:
        """Per-agent scalars ``[M, n]`` or ``[M, n, 1]`` -> ``[N, S]``."""
        x = x.reshape(*x.shape[:2], 1)
        return self._net(x).squeeze(-1)

    def _need(self, td: TensorDictBase, key: NestedKey, what: str, option: str) -> torch.Tensor:
        x = td.get(key, None)
        if x is None:
            raise missing_key_error(td, key, what, option, "FalconLoss")
        return x

    @no_grad
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Learn from ``tensordict``'s transitions (in place); return the metrics (see :meth:`metrics`)."""
        return self.metrics(self.learn(tensordict))

    @no_grad
    def learn(self, batch: TensorDictBase) -> TDUpdate | None:
        """:meth:`forward` without the metrics: learn, return the raw update (None: nothing learned).

        ``batch``: a TensorDict of transitions, or anything with its ``get(key, default)`` and
        ``ndim`` (``FalconCollector(fast=True)``'s :class:`~torchrl_falcon.collector.Transition`).
        The update is ``[N]`` (one transition per network) or ``[N, S]``; :attr:`last_update`
        gives it as ``[N, S]``, :meth:`summary` as numbers, :meth:`metrics` as a TensorDict.
        """
        k_obs, k_next_obs, k_action, k_reward, k_terminated, k_truncated, k_mask, k_next_mask, k_next_action = self._read_plan()
        flat = flatten_transitions(batch)
        get = flat.get
        obs, next_obs, action, reward, terminated = (
            get(k_obs, None), get(k_next_obs, None), get(k_action, None), get(k_reward, None), get(k_terminated, None)
        )
        if obs is None or next_obs is None or action is None or reward is None or terminated is None:
            need = self._need  # the error naming the first missing key
            need(flat, k_obs, "observation", "observation")
            need(flat, k_next_obs, "next observation", "observation")
            need(flat, k_action, "action", "action")
            need(flat, k_reward, "reward", "reward")
            need(flat, k_terminated, "terminated flag", "terminated")
        truncated = None if k_truncated is None else flat.get(k_truncated, None)
        active = None if k_mask is None else flat.get(k_mask, None)
        next_mask = None if k_next_mask is None else flat.get(k_next_mask, None)
        next_action = None
        if k_next_action is not None:  # self.needs_next_action
            next_action = flat.get(k_next_action, None)
            if next_action is None:
                raise KeyError(
                    f"td_rule={self.falcon.config.td_rule!r} needs the next action at {k_next_action}; "
                    f"collect with FalconCollector(env, policy, next_action=True, action_key={k_action!r})"
                )
        return self._update(obs, action, reward, next_obs, terminated, truncated, active, next_mask, next_action)

    @no_grad
    def update(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_obs: torch.Tensor,
        terminated: torch.Tensor,
        *,
        truncated: torch.Tensor | None = None,
        active: torch.Tensor | None = None,
        next_action_mask: torch.Tensor | None = None,
        next_action: torch.Tensor | None = None,
    ) -> TDUpdate | None:
        """:meth:`learn` on tensors: ``[M]`` transitions in the batch's layout, in learning order.

        The entries :meth:`learn` reads, as the env and the policy write them: ``obs`` /
        ``next_obs`` ``[M, n, d]`` (flat env ``[M, d]``), ``action`` and ``next_action``
        (SARSA) in the policy's encoding, ``reward`` / ``terminated`` / ``truncated`` per
        agent ``[M, n]`` / ``[M, n, 1]`` or per env ``[M]`` / ``[M, 1]``, ``active`` (the
        policy's ``mask_key`` entry; None: every agent), ``next_action_mask`` ``[M, n, A]``.
        """
        return self._update(obs, action, reward, next_obs, terminated, truncated, active, next_action_mask, next_action)

    def _update(self, obs, action, reward, next_obs, terminated, truncated, active, next_mask, next_action) -> TDUpdate | None:
        """:meth:`update` (positional, no second ``no_grad``: :meth:`learn` and :meth:`update` hold one)."""
        keys = self.tensor_keys
        policy = self.policy
        action = policy.action_index(action)
        if next_action is not None:
            next_action = policy.action_index(next_action)
        if not policy.agent_dim:  # flat env: one agent without the agent dim, added here
            obs, next_obs, action = obs.unsqueeze(1), next_obs.unsqueeze(1), action.unsqueeze(1)
            next_mask = None if next_mask is None else next_mask.unsqueeze(1)
            next_action = None if next_action is None else next_action.unsqueeze(1)
        m, n = obs.shape[0], obs.shape[1]
        falcon = policy.falcon
        dtype = policy.state_dtype
        if m == 1 and (n == 1 or not policy.shared):
            return self._update_one(falcon, n, dtype, obs, next_obs, action, reward, terminated, truncated, active, next_mask, next_action)
        obs = _cast(obs, dtype)
        next_obs = _cast(next_obs, dtype)
        # Per-agent scalars [M, n] (a root/team entry [M, 1] applies to every agent).
        reward = _cast(_per_agent(reward, m, n, keys.reward), dtype)
        terminal = _cast(_per_agent(terminated, m, n, keys.terminated), torch.bool)
        if truncated is not None and not self.bootstrap_on_truncation:
            terminal = terminal | _per_agent(truncated, m, n, keys.truncated).bool()
        active = torch.ones(m, n, dtype=torch.bool, device=obs.device) if active is None else _cast(_per_agent(active, m, n, keys.mask), torch.bool)
        next_mask = None if next_mask is None else _cast(next_mask, torch.bool)

        state = self._net(obs)
        next_state = self._net(next_obs)
        action = self._net1(action)
        reward = self._net1(reward)
        terminal = self._net1(terminal)
        active = self._net1(active)
        next_mask = None if next_mask is None else self._net(next_mask)
        next_action = None if next_action is None else self._net1(next_action)

        if policy.per_env and policy.shared and active.shape[1] > 1 and int(active.sum(1).max()) <= 1:
            # One network per field, at most one acting agent per field (sequential moves: the
            # mover): each network's one transition, all networks in one update call, what
            # update_sequence would learn (the other positions are inactive).
            rows = torch.arange(active.shape[0], device=active.device)
            pos = active.to(torch.uint8).argmax(1)

            def mover(x: torch.Tensor | None) -> torch.Tensor | None:
                return None if x is None else x[rows, pos]

            out = self.falcon.update(
                mover(state), mover(action).long(), mover(reward), mover(next_state), mover(terminal),
                mover(next_mask), mover(next_action), mover(active), next_epsilon=self.next_epsilon(),
            )
            self._set_last(out, True)
            return out
        # Skip sequence positions where no network learns (dead agents, finished fields,
        # agents waiting for their turn under sequential moves).
        keep = active.any(0)
        n_keep = int(keep.sum())
        if n_keep == 0:
            self._set_last(None, False)
            return None
        if n_keep == 1:
            # One transition (sequential moves, shared network: the mover's): the call
            # update_sequence would make on it, on views, without stacking [N] into [N, 1].
            s = int(keep.nonzero()) if keep.numel() > 1 else 0

            def at(x: torch.Tensor | None) -> torch.Tensor | None:
                return None if x is None else x[:, s]

            out = self.falcon.update(
                at(state), at(action).long(), at(reward), at(next_state), at(terminal), at(next_mask), at(next_action), at(active),
                next_epsilon=self.next_epsilon(),
            )
            self._set_last(out, True)
            return out
        if n_keep < keep.numel():
            idx = keep.nonzero().squeeze(-1)

            def pick(x: torch.Tensor | None) -> torch.Tensor | None:
                return None if x is None else x.index_select(1, idx)

            state, next_state, action, reward, terminal, active, next_mask, next_action = (
                pick(x) for x in (state, next_state, action, reward, terminal, active, next_mask, next_action)
            )
        out = self.falcon.update_sequence(
            state, action.long(), reward, next_state, terminal, next_mask, next_action, active, next_epsilon=self.next_epsilon()
        )
        self._set_last(out, False)
        return out

    def _update_one(self, falcon: Any, n: int, dtype: torch.dtype, obs, next_obs, action, reward, terminated, truncated,
                    active, next_mask, next_action) -> TDUpdate | None:
        """One transition per network (one env step, independent networks or one agent).

        The network layout ``[N, 1, ...]`` is the agent layout ``[1, n, ...]`` with the unit
        dim dropped, so the entries go to :meth:`TDFalcon.update` as ``[N, ...]`` views (the
        per-agent scalars straight from ``[1, n]`` / ``[1, n, 1]`` or a root ``[1]`` / ``[1, 1]``):
        what :meth:`TDFalcon.update_sequence` would do for a sequence of one, without the stacking.
        """
        keys = self.tensor_keys
        # One agent: every entry is [1, 1, ...] (or a root [1] / [1, 1]), which TDFalcon.update
        # takes as it is (one network, inner unit dims); only the action must be [1]. That saves
        # six reshapes per step (~2 us each). Otherwise the agent dim becomes the network dim.
        per_net = _unit_of_one if n == 1 else _agents_of_one
        if active is not None:
            active = _cast(per_net(active, n, keys.mask), torch.bool)
            if not any_true(active):
                self._set_last(None, False)
                return None
        terminal = _cast(per_net(terminated, n, keys.terminated), torch.bool)
        if truncated is not None and not self.bootstrap_on_truncation:
            truncated = _agents_of_one(truncated, n, keys.truncated)
            if any_true(truncated):  # a timeout: no bootstrap (usually none: no op)
                terminal = terminal | truncated.bool()
        if n == 1:
            state, next_state = obs, next_obs  # [1, ..., D]: TDFalcon.update checks numel and the network dim
            mask = next_mask
        else:
            state, next_state = obs.reshape(n, -1), next_obs.reshape(n, -1)
            mask = None if next_mask is None else next_mask.reshape(n, -1)
        out = falcon.update(
            _cast(state, dtype), _cast(action.reshape(n), torch.long), _cast(per_net(reward, n, keys.reward), dtype),
            _cast(next_state, dtype), terminal, None if mask is None else _cast(mask, torch.bool),
            None if next_action is None else next_action.reshape(n), active, next_epsilon=self.next_epsilon(),
        )
        self._set_last(out, True)
        return out

    _MEAN_KEYS = ("td_error", "td_error_abs", "q", "target", "resets")

    def metrics(self, out: TDUpdate | None) -> TensorDictBase:
        """The metrics TensorDict of an update (:meth:`learn`'s result): :attr:`out_keys`.

        Means over the transitions that learned (``td_error``, ``td_error_abs``, ``q``,
        ``target``, ``resets``), counts (``nodes_created``, ``q_clipped``, ``num_updates``)
        and the committed nodes per network (``num_nodes``) and their mean.
        """
        falcon = self.policy.falcon
        dev = falcon.art.device
        nodes = _f32(falcon.num_nodes)
        if out is None:
            zero = torch.zeros((), device=dev)
            vals = dict(td_error=zero, td_error_abs=zero, q=zero, target=zero, nodes_created=zero,
                        q_clipped=zero, resets=zero, num_updates=zero)
        else:
            learn = out.learn
            learned = learn.learned.reshape(-1)
            count = learned.sum(dtype=torch.float32)
            # Means over the transitions that learned, all five in one masked reduction.
            td_error = _f32(out.td_error)
            per = torch.stack([td_error, td_error.abs(), _f32(out.q), _f32(out.target), _f32(learn.resets)])
            per = per.reshape(len(self._MEAN_KEYS), -1)
            means = (torch.where(learned, per, 0.0).sum(-1) / count.clamp_min(1.0)).unbind()
            vals = dict(zip(self._MEAN_KEYS, means, strict=True))
            vals.update(
                nodes_created=learn.created.sum(dtype=torch.float32),
                q_clipped=out.clipped.sum(dtype=torch.float32),
                num_updates=count,
            )
        vals["num_nodes"] = nodes
        vals["num_nodes_mean"] = nodes.mean()
        # Every value is a tensor on `dev`, made here: no validation needed.
        return TensorDict._new_unsafe(vals, batch_size=torch.Size([]), device=dev)

    @staticmethod
    def summary(out: TDUpdate | None) -> dict[str, float | int]:
        """The sums a training loop accumulates from an update, as Python numbers.

        ``td_error_abs_sum`` (sum of ``|td_error|`` over the transitions that learned, in
        float64), ``num_updates``, ``nodes_created``, ``q_clipped``: what :meth:`metrics`
        reports as means and counts, without building a TensorDict (the trainer's per-step
        accounting).
        """
        if out is None:
            return {"td_error_abs_sum": 0.0, "num_updates": 0, "nodes_created": 0, "q_clipped": 0}
        abs_sum, count, created, clipped = out.totals()
        return {"td_error_abs_sum": abs_sum, "num_updates": count, "nodes_created": created, "q_clipped": clipped}


def _per_agent(x: torch.Tensor, m: int, n: int, key: NestedKey) -> torch.Tensor:
    """``[M, n]`` from ``[M, n]`` / ``[M, n, 1]``, or ``[M]`` / ``[M, 1]`` expanded to every agent."""
    if x.shape[:2] == (m, n) and x.numel() == m * n:
        return x if x.dim() == 2 else x.reshape(m, n)
    if x.numel() == m:
        return x.reshape(m, 1).expand(m, n)
    raise ValueError(f"FalconLoss: the entry at {key!r} has shape {list(x.shape)}; expected one value per agent [{m}, {n}] or per env [{m}, 1]")


def _agents_of_one(x: torch.Tensor, n: int, key: NestedKey) -> torch.Tensor:
    """``[n]`` from one transition's per-agent ``[1, n]`` / ``[1, n, 1]``, or its root ``[1]`` / ``[1, 1]`` for every agent."""
    if x.numel() == n and x.dim() >= 2 and x.shape[:2] == (1, n):
        return x.reshape(n)
    if x.numel() == 1:  # a root entry (one agent: also its own [1] / [1, 1])
        x = x if x.dim() == 1 else x.reshape(1)
        return x if n == 1 else x.expand(n)
    raise ValueError(f"FalconLoss: the entry at {key!r} has shape {list(x.shape)}; expected one value per agent [1, {n}] or per env [1, 1]")


def _unit_of_one(x: torch.Tensor, n: int, key: NestedKey) -> torch.Tensor:
    """One agent's entry as it is (any shape of one value); :func:`_agents_of_one`'s error otherwise."""
    return x if x.numel() == 1 else _agents_of_one(x, n, key)


def _cast(x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``x.to(dtype)`` without the call when it is a no-op (a few us per call, per step)."""
    return x if x.dtype is dtype else x.to(dtype)


def _f32(x: torch.Tensor) -> torch.Tensor:
    return _cast(x, torch.float32)


class FalconStepper(OptimizationStepper):
    """Runs :class:`FalconLoss` as the "optimization" step of ``torchrl.trainers.Trainer``.

    Use ``Trainer(..., loss_module=FalconLoss(policy), optimizer=None,
    optimization_stepper=FalconStepper())``. Returns the scalar metrics (the per-network
    ``num_nodes`` vector is dropped so the Trainer can average and log them).

    Examples:
        ``step`` reads the trainer's ``loss_module`` (a stand-in trainer here):

        >>> from types import SimpleNamespace
        >>> from torchrl_falcon import FalconCollector, FalconLoss, FalconPolicy, FalconStepper
        >>> from torchrl_falcon.envs import MinefieldEnv
        >>> env = MinefieldEnv(num_envs=2, n_agents=2, grid_size=8, n_mines=3, seed=0)
        >>> policy = FalconPolicy.from_env(env, seed=0)
        >>> trainer = SimpleNamespace(loss_module=FalconLoss(policy))
        >>> metrics = FalconStepper().step(trainer, next(iter(FalconCollector(env, policy, total_frames=2))))
        >>> sorted(metrics.keys())  # scalars only: no num_nodes
        ['nodes_created', 'num_nodes_mean', 'num_updates', 'q', 'q_clipped', 'resets', 'target', 'td_error', 'td_error_abs']
    """

    def step(self, trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        metrics = trainer.loss_module(sub_batch)
        return metrics.exclude("num_nodes")
