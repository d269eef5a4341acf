"""``FalconPolicy``: TD-FALCON as a TorchRL policy module (TensorDict in, TensorDict out).

Build it from an env's specs with :meth:`FalconPolicy.from_env` (reads the state width,
action count, agent count and every key), or by hand with :meth:`FalconPolicy.build`.

Grouped (multi-agent) envs, any group name: reads ``(group, "observation")`` ``[*B, n, d]``
and ``(group, "action_mask")`` ``[*B, n, A]``; writes ``(group, "action")`` (``[*B, n]``
int64 for a Categorical spec, ``[*B, n, A]`` for OneHot) and ``(group, "action_value")``
``[*B, n, A]`` (Q of every action, paper 3.1). Flat (single-agent) envs: ``"observation"``
``[*B, d]``, ``"action"`` ``[*B]`` (or ``[*B, A]`` one-hot), ``"action_value"`` ``[*B, A]``;
a flat env is one agent without the agent dim (``agent_dim=False``): the agent dim is added
on entry and dropped on exit, and the same layout code below serves both.

Agents map onto the networks of one :class:`~torchrl_falcon.td_falcon.TDFalcon` (no Python
list of networks):

- independent (the paper): ``n_networks = n_agents``; agent ``i`` is network ``i`` and the
  env batch becomes the network's batch: ``[*B, n, d] -> [n, prod(B), d]``;
- ``shared=True``: one network for every agent: ``[*B, n, d] -> [1, prod(B) * n, d]``;
- ``per_env=True`` (independent seeds batched as fields, ``run.seeds``): one network per
  field and agent, or per field if ``shared``: ``n_networks = E * n`` (network ``e * n + i``
  is agent ``i`` of field ``e``; ``[E, n, d] -> [E * n, 1, d]``) or ``E`` (``[E, n, d]``
  as is). Nothing crosses fields: field ``e``'s networks act on and learn from field ``e``
  only. ``epsilon`` is then one value per field (each seed's own schedule).

Exploration follows TorchRL's convention: epsilon-greedy under
``set_exploration_type(ExplorationType.RANDOM)`` or when no type is set; greedy (epsilon
ignored) under ``DETERMINISTIC`` / ``MODE`` / ``MEAN`` / ``MEDIAN`` (evaluation), as
``torchrl.modules.EGreedyModule`` does.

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

The policy also records the transition keys :class:`~torchrl_falcon.objectives.FalconLoss`
reads (``mask_key``, ``reward_key``, ``terminated_key``, ``truncated_key``): by default the
group's ``"mask"``/``"reward"``/``"terminated"``/``"truncated"``; ``from_env`` takes them from
the env's specs, so the keys are set in one place.

``epsilon`` is a registered buffer (a 0-d float tensor), so it travels with the weights
when a multi-process collector syncs them (see ``docs/training.md``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase, interaction_type

from torchrl_falcon.no_grad import no_grad
from torchrl_falcon.td_falcon import TDFalcon, TDFalconConfig
from torchrl_falcon.validation import as_bool_flags

if TYPE_CHECKING:
    from torchrl.data import TensorSpec
    from torchrl.envs import EnvBase

__all__ = ["EnvLayout", "FalconPolicy", "env_layout"]

NestedKey = str | tuple[str, ...]
ActionEncoding = Literal["categorical", "one_hot"]

#: The keyword arguments ``FalconPolicy.from_env`` accepts to override a key read from the specs.
KEY_OPTIONS = (
    "observation_key",
    "action_key",
    "action_mask_key",
    "action_value_key",
    "acting_key",
    "mask_key",
    "reward_key",
    "terminated_key",
    "truncated_key",
)


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def _in_group(group: tuple[str, ...], name: str) -> NestedKey:
    return (*group, name) if group else name


def missing_key_error(td: TensorDictBase, key: NestedKey, what: str, option: str, owner: str) -> KeyError:
    """A KeyError naming the missing entry, the keys present and the option that renames it."""
    present = [k for k in td.keys(include_nested=True, leaves_only=True)]
    return KeyError(
        f"{owner}: no {what} at {key!r}; the TensorDict has {present}. "
        f"Name the entry with {option}=... (FalconPolicy.from_env(env, {option}=...) or loss.set_keys)"
    )


class FalconPolicy(TensorDictModuleBase):
    """Epsilon-greedy TD-FALCON policy over ``n_agents`` agents (independent or shared).

    Args:
        falcon: the networks; ``falcon.n_networks`` must be ``n_agents`` (independent) or 1
            (``shared=True``).
        n_agents: agents per field (1 for a flat env).
        shared: one network for all agents.
        epsilon: exploration rate in [0, 1] (settable later: ``policy.epsilon = 0.1``).
        observation_key: the TensorDict key of the observation.
        action_mask_key: the key of the feasible-action mask (None: every action is feasible).
        action_key: the key the action is written to.
        action_value_key: the key Q(s, .) is written to.
        acting_key: query only the agents this ``[*B, n]`` bool entry marks (see the
            module doc); needs ``shared=True``. None: every agent is queried.
        agent_dim: False for a flat env (no agent dim; ``n_agents`` must be 1).
        per_env: one network per env (field) and agent, or per env if ``shared``
            (see the module doc); the env batch must be ``[num_envs]`` with
            ``num_envs = falcon.n_networks / (1 if shared else n_agents)``.
        action_encoding: ``"categorical"`` writes the action index, ``"one_hot"`` a one-hot
            vector (what the env's action spec expects), as ``action_dtype``.
        mask_key: the transition key of the per-agent active mask the loss reads (None: the
            group's ``"mask"``, the group being ``action_key`` without its last name; no
            active mask for a flat env).
        reward_key: the reward key the loss reads (None: the group's ``"reward"``).
        terminated_key: the terminated key the loss reads (None: the group's ``"terminated"``).
        truncated_key: the truncated key the loss reads (None: the group's ``"truncated"``).
        action_dtype: the dtype of the written action.

    Raises:
        ValueError: sizes or options that do not fit together (the message says which).

    Examples:
        Usually built by :meth:`from_env` or :meth:`build`; here two agents of one network
        each, the observations ``[batch, agents, state_dim]``:

        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_falcon import FalconPolicy, TDFalcon
        >>> falcon = TDFalcon(state_dim=4, n_actions=3, n_networks=2, seed=0)
        >>> policy = FalconPolicy(falcon, n_agents=2, action_mask_key=None)
        >>> policy.in_keys, policy.out_keys
        ([('agents', 'observation')], [('agents', 'action'), ('agents', 'action_value')])
        >>> td = policy(TensorDict({("agents", "observation"): torch.full((5, 2, 4), 0.5)}, batch_size=[5]))
        >>> td["agents", "action"].shape, td["agents", "action_value"].shape
        (torch.Size([5, 2]), torch.Size([5, 2, 3]))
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
        agent_dim: bool = True,
        action_encoding: ActionEncoding = "categorical",
        action_dtype: torch.dtype = torch.int64,
        mask_key: NestedKey | None = None,
        reward_key: NestedKey | None = None,
        terminated_key: NestedKey | None = None,
        truncated_key: NestedKey | None = None,
        per_env: bool = False,
    ) -> None:
        super().__init__()
        if acting_key is not None and not shared:
            raise ValueError("FalconPolicy: acting_key (query only the acting agents) needs shared=True")
        if not agent_dim and n_agents != 1:
            raise ValueError(f"FalconPolicy: agent_dim=False (a flat, single-agent env) needs n_agents=1, got {n_agents}")
        if action_encoding not in ("categorical", "one_hot"):
            raise ValueError(f"FalconPolicy: action_encoding must be 'categorical' or 'one_hot', got {action_encoding!r}")
        per_field = 1 if shared else n_agents
        if per_env:
            if falcon.n_networks % per_field:
                raise ValueError(
                    f"FalconPolicy: per_env=True needs n_networks = num_envs * {per_field} "
                    f"({'shared: one per env' if shared else f'{n_agents} agents per env'}), but the TDFalcon has {falcon.n_networks}"
                )
            self.num_envs = falcon.n_networks // per_field
        elif falcon.n_networks != per_field:
            mode = "shared=True needs 1 network" if shared else f"independent agents need n_networks = n_agents = {n_agents}"
            raise ValueError(f"FalconPolicy: {mode} (or per_env=True for one per env), but the TDFalcon has {falcon.n_networks}")
        else:
            self.num_envs = None
        self.per_env = bool(per_env)
        self.falcon = falcon
        self.n_agents = int(n_agents)
        self.shared = bool(shared)
        self.agent_dim = bool(agent_dim)
        self.action_encoding = action_encoding
        self.action_dtype = action_dtype
        self.observation_key = observation_key
        self.action_mask_key = action_mask_key
        self.action_key = action_key
        self.action_value_key = action_value_key
        self.acting_key = acting_key
        group = _as_tuple(action_key)[:-1]
        self.group = group
        if mask_key is None and group:
            mask_key = (*group, "mask")
        self.mask_key = mask_key
        self.reward_key = reward_key if reward_key is not None else _in_group(group, "reward")
        self.terminated_key = terminated_key if terminated_key is not None else _in_group(group, "terminated")
        self.truncated_key = truncated_key if truncated_key is not None else _in_group(group, "truncated")
        self.in_keys = [observation_key] + ([action_mask_key] if action_mask_key is not None else [])
        if acting_key is not None:
            self.in_keys.append(acting_key)
        self.out_keys = [action_key, action_value_key]
        eps_shape = (self.num_envs,) if self.per_env else ()
        self.register_buffer("_epsilon", torch.zeros(eps_shape, dtype=torch.float32, device=falcon.art.device))
        self._eps_scalar: float | None = None  # per_env: the common value when every env has the same epsilon
        self.epsilon = epsilon
        self._sync_dtype()

    # The two attributes read on every step, looked up in the registries directly:
    # TensorDictModuleBase's attribute fallback costs ~4 us per read, a quarter of act's own
    # work. (Assigning ``policy.falcon = other`` still registers it as a submodule.)
    @property
    def falcon(self) -> TDFalcon:
        """The networks (a registered submodule)."""
        try:
            return self._modules["falcon"]  # type: ignore[return-value]
        except KeyError:
            raise AttributeError("falcon") from None

    @property
    def _epsilon(self) -> torch.Tensor:
        try:
            return self._buffers["_epsilon"]  # type: ignore[return-value]
        except KeyError:  # (register_buffer asks hasattr before registering it)
            raise AttributeError("_epsilon") from None

    @property
    def state_dtype(self) -> torch.dtype:
        """The dtype the networks read states in (their templates'; observations are cast to it)."""
        return self.__dict__["_state_dtype"]

    def _sync_dtype(self) -> None:
        # Cached (a plain attribute, no nn.Module lookup per step); refreshed by .to()/.double()
        # (_apply) and load_state_dict, the only ways the templates' dtype changes.
        self.__dict__["_state_dtype"] = self.falcon.art.weight.dtype

    def _apply(self, fn: Any, recurse: bool = True) -> Any:  # type: ignore[override]
        out = super()._apply(fn, recurse)
        self._sync_dtype()
        return out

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
        num_envs: int | None = None,
        **keys: Any,
    ) -> FalconPolicy:
        """Build the TDFalcon (``n_agents`` networks, or one if ``shared``) and wrap it.

        ``num_envs``: one set of networks per env (``per_env=True``, see the module doc):
        ``num_envs * n_agents`` networks, or ``num_envs`` if ``shared``.

        Args:
            state_dim: the width of one agent's observation (features in [0, 1]).
            n_actions: the number of discrete actions.
            n_agents: agents per field (1 for a flat env).
            config: the TD-FALCON parameters (None: the paper's).
            shared: one network for all agents.
            epsilon: exploration rate in [0, 1].
            state_complement_mask: per state dim, complement-code it (None: the config's).
            seed: seeds the networks' generator.
            device: the networks' device.
            num_envs: one set of networks per env (None: one set for all envs).
            **keys: the keyword arguments of :class:`FalconPolicy` (keys, ``agent_dim``, ...).

        Returns:
            The policy, its :class:`TDFalcon` at ``policy.falcon``.

        Raises:
            ValueError: a bad size, ``num_envs`` or option (the message names it).

        Examples:
            >>> from torchrl_falcon import FalconPolicy
            >>> policy = FalconPolicy.build(state_dim=4, n_actions=3, n_agents=2, seed=0)
            >>> policy.falcon.n_networks, policy.in_keys
            (2, [('agents', 'observation'), ('agents', 'action_mask')])
            >>> FalconPolicy.build(4, 3, n_agents=2, shared=True).falcon.n_networks
            1
            >>> FalconPolicy.build(4, 3, n_agents=2, num_envs=8).falcon.n_networks  # per env and agent
            16
        """
        if num_envs is not None and (not isinstance(num_envs, int) or num_envs < 1):
            raise ValueError(f"FalconPolicy.build: num_envs must be a positive int (networks per env) or None, got {num_envs!r}")
        per_field = 1 if shared else n_agents
        falcon = TDFalcon(
            state_dim,
            n_actions,
            config,
            n_networks=per_field * (num_envs or 1),
            state_complement_mask=None if state_complement_mask is None else list(state_complement_mask),
            seed=seed,
            device=device,
        )
        return cls(falcon, n_agents, shared=shared, epsilon=epsilon, per_env=num_envs is not None, **keys)

    @classmethod
    def from_env(
        cls,
        env: EnvBase,
        config: TDFalconConfig | None = None,
        *,
        shared: bool = False,
        preset: str | None = None,
        epsilon: float = 0.0,
        seed: int | None = None,
        networks_per_env: bool = False,
        **key_overrides: Any,
    ) -> FalconPolicy:
        """A policy for ``env``, with sizes and keys read from its specs (see :func:`env_layout`).

        Args:
            env: a TorchRL env: flat (``"observation"`` ``[*B, d]``, a Categorical ``[*B]`` or
                OneHot ``[*B, A]`` ``"action"``) or grouped (``(group, "observation")``
                ``[*B, n, d]``, ``(group, "action")``); the observation must be a float spec
                in [0, 1] (wrap the env in :class:`~torchrl_falcon.transforms.FalconInputs`).
            config: the TD-FALCON parameters (default ``TDFalconConfig()``: the paper's).
            shared: one network for all agents (default: one per agent, the paper).
            preset: ``"tabular"`` or ``"continuous"``: a config from
                :func:`torchrl_falcon.presets.preset_for_env` (instead of ``config``): the
                tabular state vigilance counted from the env's one-hot blocks, and a warning
                when the input breaks the preset's assumptions (also for a ``config`` whose
                ``preset`` attribute names one, as the trainer's ``falcon`` section).
            epsilon: exploration rate in [0, 1].
            seed: seeds the networks' generator (exploration, tie-breaks).
            networks_per_env: one set of networks per env of the batch (``per_env=True``;
                the env's batch must be ``[num_envs]``): independent seeds as fields.
            **key_overrides: any of :data:`KEY_OPTIONS` to name an entry the specs do not
                reveal or to pick another one.

        Raises:
            KeyError: a key is not in the specs (the message lists the keys present).
            ValueError: an action spec the policy cannot write (continuous, MultiDiscrete,
                Binary, a shape that is not one action per agent), several action keys, or an
                observation that is not a float vector in [0, 1].

        Returns:
            The policy, sized and keyed for ``env``.

        Examples:
            >>> from torchrl_falcon import FalconPolicy
            >>> from torchrl_falcon.envs import MinefieldEnv
            >>> env = MinefieldEnv(num_envs=2, n_agents=2, grid_size=8, n_mines=3, seed=0)
            >>> policy = FalconPolicy.from_env(env, epsilon=0.1, seed=0)
            >>> policy.falcon.n_networks, policy.falcon.state_dim, policy.falcon.n_actions
            (2, 19, 5)
            >>> policy.in_keys
            [('agents', 'observation'), ('agents', 'action_mask')]
            >>> policy(env.reset())["agents", "action"].shape  # [num_envs, n_agents]
            torch.Size([2, 2])
        """
        if preset is not None:
            if config is not None:
                raise ValueError(
                    "FalconPolicy.from_env: pass config or preset, not both "
                    "(falcon_preset(name, **changes) gives a preset with changed fields)"
                )
            from torchrl_falcon.presets import preset_for_env

            config = preset_for_env(preset, env)
        elif getattr(config, "preset", None) is not None:
            from torchrl_falcon.presets import check_env

            check_env(config.preset, config, env)
        layout = env_layout(env, **key_overrides)
        num_envs = None
        if networks_per_env:
            if len(env.batch_size) != 1:
                raise ValueError(
                    f"FalconPolicy.from_env: networks_per_env=True needs an env batch [num_envs], got {list(env.batch_size)}"
                )
            num_envs = int(env.batch_size[0])
        return cls.build(
            layout.state_dim,
            layout.n_actions,
            layout.n_agents,
            config,
            shared=shared,
            epsilon=epsilon,
            seed=seed,
            device=layout.device,
            num_envs=num_envs,
            **layout.policy_kwargs(),
        )

    # ------------------------------------------------------------------ epsilon
    @property
    def epsilon(self) -> float:
        """The exploration rate; ``per_env``: the mean over envs (see :attr:`epsilons`)."""
        return float(self._epsilon.mean()) if self.per_env else float(self._epsilon)

    @epsilon.setter
    def epsilon(self, value: float | Sequence[float] | torch.Tensor) -> None:
        """A float (every env), or ``per_env``: one value per env (``[num_envs]``)."""
        if not self.per_env or (isinstance(value, (int, float)) and not isinstance(value, bool)):
            values = [float(value)]  # a per-env list without per_env=True fails here (float of a list)
        else:
            values = [float(v) for v in (value.tolist() if isinstance(value, torch.Tensor) else value)]
            if len(values) != self.num_envs:
                raise ValueError(f"epsilon: expected {self.num_envs} values (one per env), got {len(values)}")
        bad = [v for v in values if not 0.0 <= v <= 1.0]
        if bad:
            raise ValueError(f"epsilon must be in [0, 1], got {bad[0]}")
        if len(values) == 1:
            self._epsilon.fill_(values[0])
        else:
            self._epsilon.copy_(torch.tensor(values, dtype=torch.float32))
        self._sync_epsilon()

    @property
    def epsilons(self) -> torch.Tensor:
        """Epsilon per env ``[num_envs]`` (``per_env``) or the 0-d value."""
        return self._epsilon.clone()

    def _sync_epsilon(self) -> None:
        """Cache the common value of a per-env epsilon (a float takes the fused one-query kernel path)."""
        if self.per_env:
            e = self._epsilon
            self._eps_scalar = float(e[0]) if bool((e == e[0]).all()) else None

    def _network_epsilon(self) -> float | torch.Tensor:
        """Epsilon in the network layout: a float, or ``[N, 1]`` (independent) / ``[N, n]`` (shared) per env."""
        if not self.per_env:
            return self.epsilon
        if self._eps_scalar is not None:
            return self._eps_scalar
        e = self._epsilon
        if self.shared:
            return e.reshape(-1, 1).expand(-1, self.n_agents)
        return e.repeat_interleave(self.n_agents).reshape(-1, 1)

    @property
    def num_nodes(self) -> torch.Tensor:
        """Committed nodes per network ``[N]`` (``N = n_agents``, or 1 if shared; ``per_env``: times ``num_envs``)."""
        return self.falcon.num_nodes

    # ------------------------------------------------------------------ layout
    def to_networks(self, x: torch.Tensor) -> torch.Tensor:
        """Agent layout ``[*B, n, ...]`` -> network layout ``[N, M, ...]`` (see module doc)."""
        n = self.n_agents
        shape = x.shape
        if len(shape) < 2 or shape[-2] != n:
            # Per-agent tensors have the agent dim right before the feature dim.
            raise ValueError(f"expected a per-agent tensor [..., n_agents={n}, features], got shape {tuple(x.shape)}")
        if len(shape) == 3 and shape[0] == 1 and not self.per_env and (n == 1 or self.shared):
            return x  # one field [1, n, d] is already the network layout ([n = 1, 1, d], shared [1, n, d])
        feat = shape[-1:]
        if self.per_env:
            if x.shape[:-2].numel() != self.num_envs:
                raise ValueError(
                    f"FalconPolicy(per_env=True) has networks for {self.num_envs} envs, got a batch of "
                    f"{list(x.shape[:-2])}: pass one step of the {self.num_envs}-env batch"
                )
            return x.reshape(self.num_envs, n, *feat) if self.shared else x.reshape(self.num_envs * n, 1, *feat)
        if self.shared:
            return x.reshape(1, -1, *feat)
        if x.dim() == 2 or x.shape[:-2].numel() == 1:  # one field: [1, n, d] -> [n, 1, d], no transpose needed
            return x.reshape(n, 1, *feat)
        return x.reshape(-1, n, *feat).transpose(0, 1)

    def from_networks(self, y: torch.Tensor, batch: torch.Size) -> torch.Tensor:
        """Inverse of :meth:`to_networks` for outputs ``[N, M, *tail]`` -> ``[*batch, n, *tail]``."""
        if self.per_env or self.shared or y.shape[1] == 1:  # shared, or one field per network: a plain reshape
            return _reshaped(y, batch, self.n_agents)
        tail = y.shape[2:]
        return y.transpose(0, 1).reshape(*batch, self.n_agents, *tail)

    # ------------------------------------------------------------------ acting
    @staticmethod
    def explores() -> bool:
        """Epsilon applies: exploration type RANDOM or unset (TorchRL's ``EGreedyModule`` rule)."""
        kind = interaction_type()
        return kind is None or kind == InteractionType.RANDOM

    def action_index(self, action: torch.Tensor) -> torch.Tensor:
        """The action index (int64) of an ``action`` entry in this policy's encoding."""
        if self.action_encoding == "one_hot":  # argmax has no bool kernel (OneHot's default dtype)
            return (action.to(torch.uint8) if action.dtype is torch.bool else action).argmax(-1)
        return action if action.dtype is torch.long else action.long()

    @no_grad
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.observation_key, None)
        if obs is None:
            raise missing_key_error(tensordict, self.observation_key, "observation", "observation_key", "FalconPolicy")
        mask = None if self.action_mask_key is None else tensordict.get(self.action_mask_key, None)
        acting = None if self.acting_key is None else tensordict.get(self.acting_key, None)
        action, q = self.act(obs, mask, acting)
        tensordict.set(self.action_key, action)
        tensordict.set(self.action_value_key, q)
        return tensordict

    @no_grad
    def act(
        self,
        observation: torch.Tensor,
        action_mask: torch.Tensor | None = None,
        acting: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`forward` on tensors: ``(action, action_value)`` in the env's layout and encoding.

        ``observation`` ``[*B, n, d]`` (flat env: ``[*B, d]``), ``action_mask`` ``[*B, n, A]``
        (or None), ``acting`` ``[*B, n]`` (read only with ``acting_key`` set; see the module
        doc). Returns what :meth:`forward` writes at ``action_key`` and ``action_value_key``,
        with the same random draws (it is the same code): the tensor-level entry point of
        ``FalconCollector(fast=True)``.
        """
        falcon = self.falcon
        obs, mask = observation, action_mask
        if self.acting_key is None:
            acting = None
        if not self.agent_dim:  # a flat env is one agent without the agent dim: add it here, drop it in _encode
            obs = obs.unsqueeze(-2)
            mask = None if mask is None else mask.unsqueeze(-2)
            acting = None if acting is None else acting.unsqueeze(-1)
        epsilon = self._network_epsilon() if self.explores() else 0.0
        batch = obs.shape[:-2]
        dtype = self.state_dtype
        state = self.to_networks(obs if obs.dtype is dtype else obs.to(dtype))
        # Bools, or exact 0/1 numbers (the rule of TDFalcon.act): a float 0.5 or NaN is an error,
        # not "nonzero, so allowed".
        net_mask = None if mask is None else self.to_networks(mask if mask.dtype is torch.bool else as_bool_flags("action_mask", mask))
        if acting is not None:
            action, q = self._act_acting(state, net_mask, acting, epsilon)
            return self._encode(action.reshape(*batch, self.n_agents), q.reshape(*batch, self.n_agents, q.shape[-1]))
        action, q = falcon.act(state, epsilon, net_mask)
        # action is [N, M]: give it a trailing unit dim so the layout helpers treat it per agent.
        if self.per_env or self.shared or action.shape[1] == 1:
            action = _reshaped(action, batch, self.n_agents)  # what from_networks does for these layouts
        else:
            action = self.from_networks(action.unsqueeze(-1), batch).squeeze(-1)
        return self._encode(action, self.from_networks(q, batch))

    def _encode(self, action: torch.Tensor, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``action`` ``[*B, n]`` and ``q`` ``[*B, n, A]`` in the env's layout and encoding."""
        if not self.agent_dim:
            action, q = action.squeeze(-1), q.squeeze(-2)
        if self.action_encoding == "one_hot":
            action = torch.nn.functional.one_hot(action, self.falcon.n_actions).to(self.action_dtype)
        elif action.dtype is not self.action_dtype:
            action = action.to(self.action_dtype)
        return action, q

    def _act_acting(
        self, state: torch.Tensor, net_mask: torch.Tensor | None, acting: torch.Tensor, epsilon: float | torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Shared network, ``state`` ``[1, M, d]``: query the acting agents only (see the module doc).

        Returns ``action`` ``[M]`` and ``q`` ``[M, A]`` with the placeholders for the others.
        ``per_env``: ``state`` ``[E, n, d]``, one network per field; see :meth:`_act_acting_per_env`.
        """
        if self.per_env:
            return self._act_acting_per_env(state, net_mask, acting, epsilon)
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
            sub_action, sub_q = falcon.act(state[:, idx], epsilon, sub_mask)
            action[idx] = sub_action[0]
            q[idx] = sub_q[0].to(q.dtype)
        return action, q

    def _act_acting_per_env(
        self, state: torch.Tensor, net_mask: torch.Tensor | None, acting: torch.Tensor, epsilon: float | torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``per_env`` and shared: ``state`` ``[E, n, d]``, network ``e`` for field ``e``.

        Sequential moves give one mover per field: then each network answers one query (the
        mover's), all fields in one call. Otherwise (another count of acting agents in some
        field) every agent is queried and the non-acting ones get the placeholders.
        """
        falcon = self.falcon
        e, n = state.shape[0], state.shape[1]
        flat = acting.reshape(e, n)
        if flat.dtype is not torch.bool:
            flat = flat.bool()
        if net_mask is None:
            action = torch.zeros(e, n, dtype=torch.long, device=state.device)
        else:
            action = net_mask.to(torch.uint8).argmax(-1)
        q = torch.zeros(e, n, falcon.n_actions, dtype=falcon.art.weight.dtype, device=state.device)
        if bool((flat.sum(-1) == 1).all()):
            rows = torch.arange(e, device=state.device)
            mover = flat.to(torch.uint8).argmax(-1)
            eps = epsilon if not isinstance(epsilon, torch.Tensor) else epsilon[:, :1]
            sub_mask = None if net_mask is None else net_mask[rows, mover].unsqueeze(1)
            sub_action, sub_q = falcon.act(state[rows, mover].unsqueeze(1), eps, sub_mask)
            action[rows, mover] = sub_action[:, 0]
            q[rows, mover] = sub_q[:, 0].to(q.dtype)
        else:
            full_action, full_q = falcon.act(state, epsilon, net_mask)
            action = torch.where(flat, full_action, action)
            q = torch.where(flat.unsqueeze(-1), full_q.to(q.dtype), q)
        return action.reshape(-1), q.reshape(e * n, -1)

    # ------------------------------------------------------------------ persistence
    def load_state_dict(self, state_dict: Any, strict: bool = True, assign: bool = False) -> Any:
        """Load weights of any node count; keep at least the configured preallocated capacity.

        FusionART's loader shrinks its buffer to the saved rows; a policy whose buffers are
        shared with collector workers (``initial_capacity = max_nodes``) must keep the full
        preallocated shape, so it is grown back here.
        """
        out = super().load_state_dict(state_dict, strict=strict, assign=assign)
        self.reserve_capacity()
        self._sync_epsilon()
        self._sync_dtype()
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


# ---------------------------------------------------------------------- reading an env's specs
@dataclass
class EnvLayout:
    """What :meth:`FalconPolicy.from_env` read from an env's specs."""

    state_dim: int
    n_actions: int
    n_agents: int
    agent_dim: bool  # False: a flat env (no agent dim)
    action_encoding: ActionEncoding
    action_dtype: torch.dtype
    observation_key: NestedKey
    action_key: NestedKey
    action_mask_key: NestedKey | None
    action_value_key: NestedKey
    acting_key: NestedKey | None
    mask_key: NestedKey | None
    reward_key: NestedKey
    terminated_key: NestedKey
    truncated_key: NestedKey | None
    device: torch.device | None

    def policy_kwargs(self) -> dict[str, Any]:
        """The :class:`FalconPolicy` keyword arguments (keys, layout and encoding)."""
        names = ("observation_key", "action_key", "action_mask_key", "action_value_key", "acting_key",
                 "mask_key", "reward_key", "terminated_key", "truncated_key", "agent_dim",
                 "action_encoding", "action_dtype")
        return {k: getattr(self, k) for k in names}


def _spec_at(spec: Any, key: NestedKey, what: str, option: str) -> TensorSpec:
    try:
        return spec[key]
    except KeyError:
        pass
    present = list(spec.keys(include_nested=True, leaves_only=True))
    raise KeyError(
        f"FalconPolicy.from_env: the env has no {what} spec at {key!r}; its {what} specs are {present}. "
        f"Name the entry with FalconPolicy.from_env(env, {option}=...)"
    )


def _has(spec: Any, key: NestedKey) -> bool:
    try:
        spec[key]
    except KeyError:
        return False
    return True


def _action_encoding(spec: TensorSpec, key: NestedKey, batch: int, agent_dims: tuple[int, ...]) -> tuple[ActionEncoding, int]:
    """``("categorical" | "one_hot", n_actions)`` of a discrete action spec, or a ValueError."""
    from torchrl.data import Binary, Categorical, MultiCategorical, MultiOneHot, OneHot

    rest = tuple(spec.shape[batch:])
    supported = (
        "FalconPolicy writes one discrete action per agent: a Categorical (integer index, shape [*B] flat or "
        "[*B, n_agents] grouped) or OneHot (shape [*B, A] or [*B, n_agents, A]) action spec"
    )
    if isinstance(spec, (MultiOneHot, MultiCategorical, Binary)) or not isinstance(spec, (OneHot, Categorical)):
        raise ValueError(
            f"{supported}; the action at {key!r} is {type(spec).__name__} (shape {list(spec.shape)}, {spec.dtype}). "
            "Continuous (Box / Bounded / Unbounded), MultiDiscrete (MultiCategorical / MultiOneHot) and Binary "
            "actions are not supported: discretize the action space (e.g. one action per combination)"
        )
    encoding: ActionEncoding = "one_hot" if isinstance(spec, OneHot) else "categorical"
    n = int(spec.space.n)
    expected = (*agent_dims, n) if encoding == "one_hot" else agent_dims
    if rest != expected:
        raise ValueError(
            f"{supported}; the {type(spec).__name__} action at {key!r} has shape {list(spec.shape)} "
            f"(per env {list(rest)}), but one action per agent needs per-env shape {list(expected)} "
            f"({'flat env' if not agent_dims else f'{agent_dims[0]} agents'}): is the encoding or the group right?"
        )
    if n < 2:
        raise ValueError(f"FalconPolicy needs at least 2 actions; the action at {key!r} has {n}")
    return encoding, n


def _check_unit_box(spec: TensorSpec, key: NestedKey) -> None:
    """The observation must be a float spec bounded in [0, 1] (fusion ART's input domain)."""
    from torchrl.data import Bounded

    fix = (
        f"Wrap the env: TransformedEnv(env, FalconInputs(in_keys=[{key!r}])) (from torchrl_falcon import "
        "FalconInputs) scales a bounded Box into [0, 1] from its bounds (pass low=/high= for unbounded "
        "dimensions) and one-hot encodes a discrete observation"
    )
    if not isinstance(spec, Bounded) or not spec.dtype.is_floating_point:
        raise ValueError(
            f"FalconPolicy needs the observation at {key!r} as a float vector in [0, 1] (a Bounded float spec "
            f"with low >= 0 and high <= 1); it is {type(spec).__name__} ({spec.dtype}). {fix}"
        )
    low, high = spec.space.low, spec.space.high
    if bool((low < 0).any()) or bool((high > 1).any()):
        raise ValueError(
            f"FalconPolicy needs the observation at {key!r} in [0, 1]; its spec bounds are "
            f"[{float(low.min()):.6g}, {float(high.max()):.6g}]. {fix}"
        )


def env_layout(env: EnvBase, **overrides: Any) -> EnvLayout:
    """Read sizes, layout and keys from ``env``'s specs (see :meth:`FalconPolicy.from_env`).

    The group is ``action_key`` without its last name (``("agents", "action")`` -> ``agents``;
    any name works); a group's Composite shape beyond the env batch is the agent dim. Other
    keys default to names in that group (``"observation"``, ``"action_mask"`` and ``"mask"``
    if the observation specs have them, ``"reward"``, ``"terminated"``, ``"truncated"``),
    else to the root entries (a team reward or root done flags apply to every agent).
    """
    unknown = sorted(set(overrides) - set(KEY_OPTIONS))
    if unknown:
        raise TypeError(f"FalconPolicy.from_env got unexpected keyword arguments {unknown}; the key overrides are {list(KEY_OPTIONS)}")
    batch = len(env.batch_size)
    action_specs = env.full_action_spec
    obs_specs = env.full_observation_spec

    action_key = overrides.get("action_key")
    if action_key is None:
        keys = list(env.action_keys)
        if len(keys) != 1:
            raise ValueError(
                f"FalconPolicy drives one action entry; the env has {keys}. Pick one with "
                "FalconPolicy.from_env(env, action_key=...) (one policy per group)"
            )
        action_key = keys[0]
    action_spec = _spec_at(action_specs, action_key, "action", "action_key")
    group = _as_tuple(action_key)[:-1]
    agent_dims: tuple[int, ...] = ()
    if group:
        agent_dims = tuple(action_specs[group].shape[batch:])
        if len(agent_dims) > 1:
            raise ValueError(f"FalconPolicy supports one agent dim; the group {group} has per-env shape {list(agent_dims)}")
    n_agents = agent_dims[0] if agent_dims else 1
    encoding, n_actions = _action_encoding(action_spec, action_key, batch, agent_dims)

    def pick(option: str, name: str, specs: Any, required: bool) -> NestedKey | None:
        """An override, else ``name`` in the group, else at the root (None if absent and optional)."""
        if option in overrides:
            key = overrides[option]
            if key is not None:
                _spec_at(specs, key, name, option)
            return key
        for key in ([_in_group(group, name)] if group else []) + [name]:
            if _has(specs, key):
                return key
        if required:
            _spec_at(specs, _in_group(group, name), name, option)  # raises, listing the keys present
        return None

    obs_key = pick("observation_key", "observation", obs_specs, True)
    obs_spec = obs_specs[obs_key]
    _check_unit_box(obs_spec, obs_key)
    rest = tuple(obs_spec.shape[batch:])
    if len(rest) != len(agent_dims) + 1 or rest[:-1] != agent_dims:
        raise ValueError(
            f"FalconPolicy needs the observation at {obs_key!r} as one vector per agent (per-env shape "
            f"{[*agent_dims, 'd']}); its spec has per-env shape {list(rest)}"
        )

    # Per-agent entries: the group's (or the root's for a flat env) if the specs have them.
    mask_key = pick("action_mask_key", "action_mask", obs_specs, False)
    if "mask_key" in overrides:
        active_key = pick("mask_key", "mask", obs_specs, False)
    else:  # the active-agent mask of a group (a flat env's only agent is always active)
        active_key = (*group, "mask") if group and _has(obs_specs, (*group, "mask")) else None
    if mask_key is not None:
        mrest = tuple(obs_specs[mask_key].shape[batch:])
        if mrest != (*agent_dims, n_actions):
            raise ValueError(
                f"the action mask at {mask_key!r} has per-env shape {list(mrest)}; FalconPolicy needs "
                f"{[*agent_dims, n_actions]} (one bool per action and agent)"
            )
    reward_key = pick("reward_key", "reward", env.full_reward_spec, True)
    done_specs = env.full_done_spec
    terminated_key = pick("terminated_key", "terminated", done_specs, True)
    truncated_key = pick("truncated_key", "truncated", done_specs, False)
    value_key = overrides.get("action_value_key") or _in_group(group, "action_value")
    device = obs_spec.device if obs_spec.device is not None else env.device
    return EnvLayout(
        state_dim=int(rest[-1]),
        n_actions=n_actions,
        n_agents=n_agents,
        agent_dim=bool(agent_dims),
        action_encoding=encoding,
        action_dtype=action_spec.dtype,
        observation_key=obs_key,
        action_key=action_key,
        action_mask_key=mask_key,
        action_value_key=value_key,
        acting_key=overrides.get("acting_key"),
        mask_key=active_key,
        reward_key=reward_key,
        terminated_key=terminated_key,
        truncated_key=truncated_key,
        device=device,
    )


def _reshaped(y: torch.Tensor, batch: torch.Size, n: int) -> torch.Tensor:
    """``y`` ``[N, M, *tail]`` as ``[*batch, n, *tail]`` (same elements); ``y`` itself when it has that shape already.

    (One field: ``[1, n, *tail]`` both ways; a reshape costs more than the whole check.)
    """
    if len(batch) == 1 and y.shape[0] == batch[0] and y.shape[1] == n:
        return y
    return y.reshape(*batch, n, *y.shape[2:])
