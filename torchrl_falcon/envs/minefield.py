"""``MinefieldEnv``: the batched TorchRL front end of the minefield (Tan & Xiao, section 4).

All rules live in :mod:`torchrl_falcon.envs.dynamics`; this module only maps the
dynamics' tensors to TorchRL's multi-agent key conventions and specs.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from .dynamics import (
    N_ACTIONS,
    MinefieldConfig,
    MinefieldDynamics,
    Outcome,
    check_device,
)
from .render import render_rgb, render_text

__all__ = ["MinefieldEnv", "masked_random_action"]


def masked_random_action(
    action_mask: torch.Tensor, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Uniformly random allowed action per agent: ``[..., 5]`` bool mask -> ``[...]`` int64.

    Args:
        action_mask: the allowed actions, bool ``[..., 5]`` (every row must allow one).
        generator: the generator of the draws (None: torch's default one).

    Returns:
        One allowed action per row, int64 ``[...]``.

    Examples:
        >>> import torch
        >>> from torchrl_falcon.envs import masked_random_action
        >>> mask = torch.tensor([[True, False, False, True, False], [False, False, True, False, False]])
        >>> masked_random_action(mask, torch.Generator().manual_seed(0))
        tensor([0, 2])
    """
    scores = torch.rand(action_mask.shape, generator=generator).to(action_mask.device)
    return torch.where(action_mask, scores, torch.full_like(scores, -1.0)).argmax(-1)


class MinefieldEnv(EnvBase):
    """Batched multi-agent minefield navigation / pursuit (Tan & Xiao, section 4).

    ``batch_size=[num_envs]``: independent fields stepped together on torch
    tensors. Keys (``B = num_envs``, ``n = n_agents``, ``D = obs_dim``):

    - ``("agents", "observation")`` ``[B,n,D]`` float32 in [0, 1], plus its named
      parts ``("agents", name)`` for ``name`` in :attr:`observation_parts`
    - ``("agents", "action_mask")`` ``[B,n,5]`` bool, ``("agents", "mask")``
      ``[B,n]`` bool: the agents whose action the next step applies (the active
      agents; with ``move_order="sequential"`` only the one whose turn it is). Only
      these agents' transitions are experience (FalconLoss, DQNLoss's loss mask).
    - ``("agents", "action")`` ``[B,n]`` int64 in 0..4 (input)
    - ``("agents", "reward")`` ``[B,n,1]``; ``("agents", "done"|"terminated"|"truncated")``
      ``[B,n,1]``; root ``"done"|"terminated"|"truncated"`` ``[B,1]``
    - ``("stats", "valid")`` ``[B,1]`` (a trial ended at this step) and per-agent
      ``("stats", "outcome"|"steps"|"start_dist")`` ``[B,n]`` int64 (see
      :class:`~torchrl_falcon.envs.Outcome`)

    Built from a :class:`MinefieldConfig` (or a mapping of its field names; ``None``: the
    paper's defaults) plus keyword overrides of its fields (see there and
    ``docs/minefield.md``): ``MinefieldEnv(num_envs=8, n_agents=4, seed=0)``,
    ``MinefieldEnv(cfg, seed=1)``. Unknown names raise ``ValueError`` with a did-you-mean.

    Args:
        config: a :class:`MinefieldConfig`, a mapping of its field names, or None (the
            paper's defaults).
        **overrides: :class:`MinefieldConfig` fields that replace the config's.

    Raises:
        ValueError: an unknown field name or a field out of its range (the message names it).

    Examples:
        >>> from torchrl_falcon.envs import MinefieldEnv
        >>> env = MinefieldEnv(num_envs=2, n_agents=2, grid_size=8, n_mines=3, seed=0)
        >>> td = env.reset()
        >>> env.batch_size, td["agents", "observation"].shape, td["agents", "action_mask"].shape
        (torch.Size([2]), torch.Size([2, 2, 19]), torch.Size([2, 2, 5]))
        >>> td = env.rand_step(td)
        >>> td["next", "agents", "reward"].shape
        torch.Size([2, 2, 1])
    """

    def __init__(self, config: MinefieldConfig | Mapping[str, Any] | None = None, **overrides: Any) -> None:
        config = MinefieldConfig.build(config, **overrides)
        check_device(config.device)  # before EnvBase, whose own error is a bare AssertionError
        super().__init__(device=config.device, batch_size=torch.Size([config.num_envs]))
        self.config = config
        self.dynamics = MinefieldDynamics(config)
        self.n_agents = config.n_agents
        self._agents_batch = torch.Size([config.num_envs, config.n_agents])
        # (name, start, width) of each observation part, for the per-step views.
        self._obs_parts = tuple((name, sl.start, sl.stop - sl.start) for name, sl in config.observation_parts.items())
        self._make_specs()

    @classmethod
    def from_config(
        cls, config: MinefieldConfig | Mapping[str, Any], **overrides: Any
    ) -> MinefieldEnv:
        """Build from a :class:`MinefieldConfig` or a mapping with its field names (same as
        ``MinefieldEnv(config, **overrides)``)."""
        return cls(config, **overrides)

    # ------------------------------------------------------------------ layout
    @property
    def obs_dim(self) -> int:
        """Length of one agent's flat observation."""
        return self.config.obs_dim

    @property
    def observation_parts(self) -> dict[str, slice]:
        """Named slices of ``("agents", "observation")``, in layout order."""
        return self.config.observation_parts

    def _make_specs(self) -> None:
        n, D, G, T = self.n_agents, self.obs_dim, self.config.grid_size, self.config.max_steps
        dev = self.device
        agents_obs: dict[str, Any] = {
            "observation": Bounded(0.0, 1.0, shape=(n, D), dtype=torch.float32, device=dev)
        }
        for name, sl in self.observation_parts.items():
            width = sl.stop - sl.start
            agents_obs[name] = Bounded(0.0, 1.0, shape=(n, width), dtype=torch.float32, device=dev)
        agents_obs["action_mask"] = Categorical(
            2, shape=(n, N_ACTIONS), dtype=torch.bool, device=dev
        )
        agents_obs["mask"] = Categorical(2, shape=(n,), dtype=torch.bool, device=dev)
        stats = Composite(
            valid=Categorical(2, shape=(1,), dtype=torch.bool, device=dev),
            outcome=Bounded(0, max(Outcome), shape=(n,), dtype=torch.int64, device=dev),
            steps=Bounded(0, T, shape=(n,), dtype=torch.int64, device=dev),
            start_dist=Bounded(0, G - 1, shape=(n,), dtype=torch.int64, device=dev),
            shape=(),
            device=dev,
        )
        self.full_observation_spec_unbatched = Composite(
            agents=Composite(agents_obs, shape=(n,), device=dev), stats=stats, device=dev
        )
        self.full_action_spec_unbatched = Composite(
            agents=Composite(
                action=Categorical(N_ACTIONS, shape=(n,), dtype=torch.int64, device=dev),
                shape=(n,),
                device=dev,
            ),
            device=dev,
        )
        self.full_reward_spec_unbatched = Composite(
            agents=Composite(
                reward=Unbounded(shape=(n, 1), dtype=torch.float32, device=dev),
                shape=(n,),
                device=dev,
            ),
            device=dev,
        )

        def flag(shape: tuple[int, ...]) -> Categorical:
            return Categorical(2, shape=shape, dtype=torch.bool, device=dev)

        self.full_done_spec_unbatched = Composite(
            done=flag((1,)),
            terminated=flag((1,)),
            truncated=flag((1,)),
            agents=Composite(
                done=flag((n, 1)),
                terminated=flag((n, 1)),
                truncated=flag((n, 1)),
                shape=(n,),
                device=dev,
            ),
            device=dev,
        )

    # ------------------------------------------------------------------ tensor-level protocol
    # The TensorDict-free interface FalconCollector(fast=True) drives (docs/performance.md):
    # step_tensors / reset_fields / snapshot hold every rule of _step / _reset, and
    # as_tensordict turns a snapshot into exactly what _step / _reset return.
    def step_tensors(self, action: torch.Tensor) -> torch.Tensor:
        """Apply ``action`` (``[B, n]`` int64) to every field; return the rewards ``[B, n]`` (fresh).

        What :meth:`_step` does before it builds its TensorDict (same checks, same random
        draws); read the new state with :meth:`snapshot`.
        """
        return self.dynamics.step(action)

    def reset_fields(self, mask: torch.Tensor | None = None) -> None:
        """Start new trials in the fields where ``mask`` (``[B]`` bool; None: all) is True.

        What :meth:`_reset` does with a ``"_reset"`` entry: the very first reset places
        every field whatever ``mask`` says.
        """
        if mask is not None:
            mask = mask.reshape(self.batch_size)
        if not self.dynamics.has_been_reset:
            mask = None
        self.dynamics.reset(mask)

    def snapshot(self, reward: torch.Tensor | None = None) -> dict[str | tuple[str, ...], torch.Tensor]:
        """The current state's entries, keyed as in the specs; a later step or reset leaves them as they are.

        ``("agents", "observation" | "action_mask" | "mask" | "terminated" | "truncated" |
        "done")``, ``("agents", "reward")`` (``reward`` ``[B, n]`` given), the root
        ``"done" | "terminated" | "truncated"`` and ``("stats", ...)``; the named observation
        parts are left to :meth:`as_tensordict` (views of the observation). The state tensors
        and the action mask are handed out without a copy: a step rebinds the dynamics to new
        tensors, and a reset (or ``set_state``) rebinds them to copies before it writes
        (``MinefieldDynamics.OUTPUT_TENSORS``); the mask cache is a new tensor per state.
        """
        entries, rest = self.snapshot_parts(reward)
        entries.update(rest())
        return entries

    def snapshot_parts(
        self, reward: torch.Tensor | None = None
    ) -> tuple[dict[str | tuple[str, ...], torch.Tensor], Callable[[], dict[str | tuple[str, ...], torch.Tensor]]]:
        """:meth:`snapshot` in two parts: ``(entries, rest)``; ``rest()`` gives the other entries.

        ``rest`` holds the done flags a FALCON step does not read (the agents' ``truncated``
        and ``done``, the root ``terminated`` and ``truncated``), computed when called, from
        this state's tensors (the same values whenever it is called):
        ``FalconCollector(fast=True)`` calls it only when a reader asks for one of them.
        """
        d = self.dynamics
        terminated = d.terminated.unsqueeze(-1)
        # d.field_done: no reduction for one agent (its [B, 1] flags are the field's own)
        field_done = ~d.active if self.n_agents == 1 else ~d.active.any(-1, keepdim=True)
        out: dict[str | tuple[str, ...], torch.Tensor] = {
            ("agents", "observation"): d.obs,
            # The mask and the acting flags as they are, like the state tensors (see above).
            ("agents", "action_mask"): d.action_mask(copy=False),
            ("agents", "mask"): d.acting(copy=False),  # sequential mode: only the agent whose turn it is
            ("agents", "terminated"): terminated,
        }
        if reward is not None:
            out["agents", "reward"] = reward.unsqueeze(-1)
        out["done"] = field_done  # = field_truncated | field_terminated
        out["stats", "valid"] = d.stats_valid.unsqueeze(-1)
        out["stats", "outcome"] = d.outcome
        out["stats", "steps"] = d.steps
        out["stats", "start_dist"] = d.start_dist
        truncated_now, one = d.truncated, self.n_agents == 1

        def rest() -> dict[str | tuple[str, ...], torch.Tensor]:
            # d.field_truncated / d.field_terminated, with the reduction done once
            truncated = truncated_now.unsqueeze(-1)
            timed_out = truncated_now if one else truncated_now.any(-1, keepdim=True)
            return {
                ("agents", "truncated"): truncated,
                ("agents", "done"): terminated | truncated,
                "terminated": field_done & ~timed_out,
                "truncated": field_done & timed_out,
            }

        return out, rest

    def as_tensordict(self, entries: dict[str | tuple[str, ...], torch.Tensor]) -> TensorDictBase:
        """The TensorDict of a :meth:`snapshot` (what :meth:`_step` / :meth:`_reset` return).

        Adds the named observation parts as views of the observation. Every key of the specs
        is present with its spec's shape and dtype, so it is built without re-validating its
        entries. The tensors are used as they are (not copied).
        """
        B, dev = self.batch_size, self.device
        agents: dict[str, torch.Tensor] = {}
        stats: dict[str, torch.Tensor] = {}
        out: dict[str, Any] = {"agents": agents}
        for key, value in entries.items():
            if isinstance(key, str):
                out[key] = value
            elif key[0] == "agents":
                agents[key[1]] = value
                if key[1] == "observation":
                    for name, start, width in self._obs_parts:
                        # Views of the fresh observation copy (obs[..., start:start + width]).
                        agents[name] = value.narrow(-1, start, width)
            else:
                stats[key[1]] = value
        out["agents"] = TensorDict._new_unsafe(agents, batch_size=self._agents_batch, device=dev)
        out["stats"] = TensorDict._new_unsafe(stats, batch_size=B, device=dev)
        return TensorDict._new_unsafe(out, batch_size=B, device=dev)

    # ------------------------------------------------------------------ TorchRL hooks
    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self.dynamics.seed(seed)

    def _output(self, reward: torch.Tensor | None) -> TensorDictBase:
        """A TensorDict of the current state (:meth:`snapshot`: a later step or reset leaves it as it is)."""
        return self.as_tensordict(self.snapshot(reward))

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        seed = kwargs.pop("seed", None)
        if seed is not None:
            # EnvBase.reset passes reset(seed=...) on as a keyword: the fields placed by this
            # reset come from that seed (as set_seed(seed) then reset()), checked as set_seed checks it.
            self.dynamics.seed(seed)
        mask = None
        if tensordict is not None:
            reset = tensordict.get("_reset", None)
            if reset is None:
                # Only the root "_reset" is expected; a lone per-agent one asks
                # for its whole field (TorchRL requires done=False where _reset).
                reset = tensordict.get(("agents", "_reset"), None)
                if reset is not None:
                    reset = reset.reshape(*self.batch_size, -1).any(-1)
            if reset is not None:
                mask = reset.reshape(self.batch_size)
        if not self.dynamics.has_been_reset:
            mask = None  # the very first reset places every field
        self.dynamics.reset(mask)
        return self._output(reward=None)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._output(self.step_tensors(tensordict.get(("agents", "action"))))

    def _step_proc_data(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        """:meth:`_step` output is complete: every reward and done key of the specs, shaped.

        ``EnvBase`` would reshape the rewards and fill missing done keys (a walk over the
        done spec per step); only its optional type checks are kept.
        """
        if self.run_type_checks:
            return super()._step_proc_data(next_tensordict)
        return next_tensordict

    def any_done(self, tensordict: TensorDictBase) -> bool:
        """``EnvBase.any_done`` with a fast "no" (the usual step: no field ended).

        TorchRL's rule: the root done flags prevail over the agents' ones, so no root flag set
        means nothing to reset (and no ``"_reset"`` key is left behind); otherwise the
        generic walk over the done spec writes the ``"_reset"`` entries.
        """
        flags = [tensordict._get_str(k, None) for k in ("done", "terminated", "truncated")]
        if all(f is not None for f in flags) and not bool((flags[0] | flags[1] | flags[2]).any()):
            return False
        return super().any_done(tensordict)

    def rand_action(self, tensordict: TensorDictBase | None = None) -> TensorDictBase:
        """Random *allowed* actions (the default sampler ignores the action mask)."""
        action = masked_random_action(self.dynamics.action_mask())
        if tensordict is None:
            tensordict = TensorDict({}, batch_size=self.batch_size, device=self.device)
        tensordict.set(("agents", "action"), action)
        return tensordict

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:  # type: ignore[override]
        """The fields' state: everything needed to continue exactly (fresh tensors).

        See :meth:`MinefieldDynamics.state_dict`: the state tensors (fields, positions,
        trails, step counters, observations), the generator state and ``has_been_reset``,
        under a ``"format"`` version; no lookup table (they are rebuilt from the config).
        TorchRL's ``SerialEnv``/``ParallelEnv`` call this per worker.
        """
        return self.dynamics.state_dict()

    def load_state_dict(self, state_dict: Mapping[str, Any], strict: bool = True) -> None:  # type: ignore[override]
        """Continue from :meth:`state_dict` of an env with the same configuration.

        Validated before anything is written (keys, format, dtypes, shapes, value ranges,
        generator state, observations): a bad state raises ``ValueError`` naming the entry
        and leaves the env unchanged. ``strict`` is accepted for ``nn.Module`` callers; the
        state is always checked in full.
        """
        self.dynamics.load_state_dict(state_dict)

    # ------------------------------------------------------------------ rendering
    def render(self, index: int = 0, mode: str = "rgb_array", cell: int = 12) -> np.ndarray | str:
        """Frame of field ``index``: ``"rgb_array"`` -> ``[H,W,3]`` uint8, ``"ansi"`` -> str."""
        if mode == "rgb_array":
            return render_rgb(self.dynamics, index, cell=cell)
        if mode == "ansi":
            return render_text(self.dynamics, index)
        raise ValueError(f"mode={mode!r} is invalid: allowed values are ['rgb_array', 'ansi']")

    def render_text(self, index: int = 0) -> str:
        """Plain-text view of field ``index`` (see :func:`~torchrl_falcon.envs.render.render_text`)."""
        return render_text(self.dynamics, index)
