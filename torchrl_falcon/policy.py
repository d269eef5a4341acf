"""``FalconPolicy``: TD-FALCON as a TorchRL policy module (TensorDict in, TensorDict out).

Reads ``("agents", "observation")`` ``[*B, n, d]`` and ``("agents", "action_mask")``
``[*B, n, A]``; writes ``("agents", "action")`` ``[*B, n]`` (int64) and
``("agents", "action_value")`` ``[*B, n, A]`` (Q of every action, paper 3.1).

Agents map onto the networks of one :class:`~torchrl_falcon.td_falcon.TDFalcon` (no Python
list of networks):

- independent (the paper): ``n_networks = n_agents``; agent ``i`` is network ``i`` and the
  env batch becomes the network's batch: ``[*B, n, d] -> [n, prod(B), d]``;
- ``shared=True``: one network for every agent: ``[*B, n, d] -> [1, prod(B) * n, d]``.

``acting_key`` (shared network only; default None: off) names a ``[*B, n]`` bool entry,
e.g. ``("agents", "mask")`` under ``move_order="sequential"``, marking the agents whose
action the env applies. Then only those agents are queried (one mover per field and one
field: a single query, the fused one-query kernel path) and the others get placeholders:
``action`` = their first allowed action (0 without an action mask), ``action_value`` = 0.
The acting agents' actions and Q values are what the full computation gives for the same
random draws, but fewer draws are made (epsilon-greedy and tie-break keys of the acting
agents only), so the random stream differs from the full computation's. The trainer turns
it on for sequential moves with a shared network and a Q-learning rule (SARSA bootstraps
from the next action chosen for every agent, so it keeps the full computation).

``epsilon`` is a registered buffer (a 0-d float tensor), so it travels with the weights
when a multi-process collector syncs them (see ``docs/training.md``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_falcon.td_falcon import TDFalcon, TDFalconConfig

__all__ = ["FalconPolicy"]

NestedKey = str | tuple[str, ...]


class FalconPolicy(TensorDictModuleBase):
    """Epsilon-greedy TD-FALCON policy over ``n_agents`` agents (independent or shared).

    Args:
        falcon: the networks; ``falcon.n_networks`` must be ``n_agents`` (independent) or 1
            (``shared=True``).
        n_agents: agents per field.
        shared: one network for all agents.
        epsilon: exploration rate in [0, 1] (settable later: ``policy.epsilon = 0.1``).
        observation_key, action_mask_key, action_key, action_value_key: TensorDict keys.
        acting_key: query only the agents this ``[*B, n]`` bool entry marks (see the
            module doc); needs ``shared=True``. None: every agent is queried.
    """

    def __init__(
        self,
        falcon: TDFalcon,
        n_agents: int,
        *,
        shared: bool = False,
        epsilon: float = 0.0,
        observation_key: NestedKey = ("agents", "observation"),
        action_mask_key: NestedKey | None = ("agents", "action_mask"),
        action_key: NestedKey = ("agents", "action"),
        action_value_key: NestedKey = ("agents", "action_value"),
        acting_key: NestedKey | None = None,
    ) -> None:
        super().__init__()
        if acting_key is not None and not shared:
            raise ValueError("FalconPolicy: acting_key (query only the acting agents) needs shared=True")
        expected = 1 if shared else n_agents
        if falcon.n_networks != expected:
            mode = "shared=True needs 1 network" if shared else f"independent agents need n_networks = n_agents = {n_agents}"
            raise ValueError(f"FalconPolicy: {mode}, but the TDFalcon has {falcon.n_networks}")
        self.falcon = falcon
        self.n_agents = int(n_agents)
        self.shared = bool(shared)
        self.observation_key = observation_key
        self.action_mask_key = action_mask_key
        self.action_key = action_key
        self.action_value_key = action_value_key
        self.acting_key = acting_key
        self.in_keys = [observation_key] + ([action_mask_key] if action_mask_key is not None else [])
        if acting_key is not None:
            self.in_keys.append(acting_key)
        self.out_keys = [action_key, action_value_key]
        self.register_buffer("_epsilon", torch.tensor(0.0, dtype=torch.float32, device=falcon.art.device))
        self.epsilon = epsilon

    @classmethod
    def build(
        cls,
        state_dim: int,
        n_actions: int,
        n_agents: int,
        config: TDFalconConfig | None = None,
        *,
        shared: bool = False,
        epsilon: float = 0.0,
        state_complement_mask: Sequence[bool] | None = None,
        seed: int | None = None,
        device: torch.device | str | None = None,
        **keys: Any,
    ) -> FalconPolicy:
        """Build the TDFalcon (``n_agents`` networks, or one if ``shared``) and wrap it."""
        falcon = TDFalcon(
            state_dim,
            n_actions,
            config,
            n_networks=1 if shared else n_agents,
            state_complement_mask=None if state_complement_mask is None else list(state_complement_mask),
            seed=seed,
            device=device,
        )
        return cls(falcon, n_agents, shared=shared, epsilon=epsilon, **keys)

    # ------------------------------------------------------------------ epsilon
    @property
    def epsilon(self) -> float:
        return float(self._epsilon)

    @epsilon.setter
    def epsilon(self, value: float) -> None:
        value = float(value)
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {value}")
        self._epsilon.fill_(value)

    @property
    def num_nodes(self) -> torch.Tensor:
        """Committed nodes per network ``[N]`` (``N = n_agents``, or 1 if shared)."""
        return self.falcon.num_nodes

    # ------------------------------------------------------------------ layout
    def to_networks(self, x: torch.Tensor) -> torch.Tensor:
        """Agent layout ``[*B, n, ...]`` -> network layout ``[N, M, ...]`` (see module doc)."""
        n = self.n_agents
        if x.dim() < 2 or x.shape[-2] != n:
            # Per-agent tensors have the agent dim right before the feature dim.
            raise ValueError(f"expected a per-agent tensor [..., n_agents={n}, features], got shape {tuple(x.shape)}")
        feat = x.shape[-1:]
        if self.shared:
            return x.reshape(1, -1, *feat)
        if x.dim() == 2 or x.shape[:-2].numel() == 1:  # one field: [1, n, d] -> [n, 1, d], no transpose needed
            return x.reshape(n, 1, *feat)
        return x.reshape(-1, n, *feat).transpose(0, 1)

    def from_networks(self, y: torch.Tensor, batch: torch.Size) -> torch.Tensor:
        """Inverse of :meth:`to_networks` for outputs ``[N, M, *tail]`` -> ``[*batch, n, *tail]``."""
        tail = y.shape[2:]
        if self.shared or y.shape[1] == 1:  # shared, or one field per network: a plain reshape
            return y.reshape(*batch, self.n_agents, *tail)
        return y.transpose(0, 1).reshape(*batch, self.n_agents, *tail)

    # ------------------------------------------------------------------ acting
    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        falcon = self.falcon
        obs = tensordict.get(self.observation_key)
        batch = obs.shape[:-2]
        mask = None if self.action_mask_key is None else tensordict.get(self.action_mask_key, None)
        dtype = falcon.art.weight.dtype
        state = self.to_networks(obs if obs.dtype is dtype else obs.to(dtype))
        net_mask = None if mask is None else self.to_networks(mask if mask.dtype is torch.bool else mask.bool())
        acting = None if self.acting_key is None else tensordict.get(self.acting_key, None)
        if acting is not None:
            action, q = self._act_acting(state, net_mask, acting)
            tensordict.set(self.action_key, action.reshape(*batch, self.n_agents))
            tensordict.set(self.action_value_key, q.reshape(*batch, self.n_agents, q.shape[-1]))
            return tensordict
        action, q = falcon.act(state, self.epsilon, net_mask)
        # action is [N, M]: give it a trailing unit dim so the layout helpers treat it per agent.
        if self.shared or action.shape[1] == 1:
            action = action.reshape(*batch, self.n_agents)  # what from_networks does for these layouts
        else:
            action = self.from_networks(action.unsqueeze(-1), batch).squeeze(-1)
        tensordict.set(self.action_key, action)
        tensordict.set(self.action_value_key, self.from_networks(q, batch))
        return tensordict

    def _act_acting(
        self, state: torch.Tensor, net_mask: torch.Tensor | None, acting: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Shared network, ``state`` ``[1, M, d]``: query the acting agents only (see the module doc).

        Returns ``action`` ``[M]`` and ``q`` ``[M, A]`` with the placeholders for the others.
        """
        falcon = self.falcon
        m = state.shape[1]
        flat = acting.reshape(m)
        if flat.dtype is not torch.bool:
            flat = flat.bool()
        idx = flat.nonzero().squeeze(-1)
        if net_mask is None:
            action = torch.zeros(m, dtype=torch.long, device=state.device)
        else:  # the first allowed action: a legal placeholder (argmax gives the first maximum)
            action = net_mask[0].to(torch.uint8).argmax(-1)
        q = torch.zeros(m, falcon.n_actions, dtype=falcon.art.weight.dtype, device=state.device)
        if idx.numel() > 0:
            sub_mask = None if net_mask is None else net_mask[:, idx]
            sub_action, sub_q = falcon.act(state[:, idx], self.epsilon, sub_mask)
            action[idx] = sub_action[0]
            q[idx] = sub_q[0].to(q.dtype)
        return action, q

    # ------------------------------------------------------------------ persistence
    def load_state_dict(self, state_dict: Any, strict: bool = True, assign: bool = False) -> Any:
        """Load weights of any node count; keep at least the configured preallocated capacity.

        FusionART's loader shrinks its buffer to the saved rows; a policy whose buffers are
        shared with collector workers (``initial_capacity = max_nodes``) must keep the full
        preallocated shape, so it is grown back here.
        """
        out = super().load_state_dict(state_dict, strict=strict, assign=assign)
        self.reserve_capacity()
        return out

    def check_fixed_shape(self) -> None:
        """Raise unless the node buffers can never change shape (needed by multi-process collectors).

        TorchRL's weight sync copies tensors in place into buffers of a fixed shape; a
        FusionART buffer that grows (doubling) makes ``update_policy_weights_()`` fail with a
        shape error. Preallocate: ``initial_capacity = max_nodes``.
        """
        cfg = self.falcon.config
        if cfg.max_nodes is None or cfg.initial_capacity < cfg.max_nodes or self.falcon.art.capacity != cfg.max_nodes:
            raise ValueError(
                "multi-process weight sync needs fixed-shape node buffers: set falcon.initial_capacity = "
                f"falcon.max_nodes (got initial_capacity={cfg.initial_capacity}, max_nodes={cfg.max_nodes}, "
                f"current capacity {self.falcon.art.capacity}); choose capacity_policy 'freeze' or 'error' for a full network"
            )

    def reserve_capacity(self) -> None:
        """Grow the node buffers to ``initial_capacity`` (capped by ``max_nodes``) if smaller."""
        cfg = self.falcon.config
        want = cfg.initial_capacity if cfg.max_nodes is None else min(cfg.initial_capacity, cfg.max_nodes)
        art = self.falcon.art
        if art.capacity < want:
            art.reserve(want)
