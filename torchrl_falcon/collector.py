"""``FalconCollector``: one env step per batch, for the paper's sense-act-learn cycle.

TD-FALCON learns after *every* step (paper Table 1), so a batch is one step of every env
(``frames_per_batch = num_envs``): the trainer learns on it before the next action is
chosen. Why not ``torchrl.collectors.Collector(frames_per_batch=num_envs)`` (which the
policy and loss also work with; see ``docs/training.md`` for the numbers):

- per-step overhead: the generic collector costs ~1.1 ms more per step than this loop on
  the 2-core dev machine (2.2 vs 1.1 ms per step with a trivial policy), i.e. it would cost
  about as much as FALCON itself once FALCON is optimized;
- exact resume: ``Collector`` re-resets the env when built and does not checkpoint the
  carried observation ("runtime environment state is not generally serializable"), so a
  resumed run would start new trials. Here :meth:`state_dict` holds the carried
  TensorDict and ``MinefieldEnv.state_dict()`` (fields, positions, trails, RNG);
- SARSA: with ``next_action=True`` the next action is chosen *before* learning and written
  to ``("next", "agents", "action")``, then used as the next step's action;
- a ``pre_reset_hook`` sees the env after a trial ended and before its field is reset
  (the trainer renders the finished trial's trails there).

Iterating yields TensorDicts of batch ``[num_envs]`` (root: s, a; ``"next"``: r, s', done
flags, trial stats), the same content ``Collector`` yields without its time dim.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Iterator
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.collectors import BaseCollector
from torchrl.envs import EnvBase

from torchrl_falcon.envs import MinefieldEnv
from torchrl_falcon.envs.dynamics import STATE_FORMAT, STATE_TENSORS

__all__ = ["FalconCollector", "env_state", "load_env_state"]

_SEP = "\x1f"


def _flat_key(key: str | tuple[str, ...]) -> str:
    return key if isinstance(key, str) else _SEP.join(key)


def _split_key(key: str) -> str | tuple[str, ...]:
    parts = key.split(_SEP)
    return parts[0] if len(parts) == 1 else tuple(parts)


def _minefield(env: EnvBase) -> MinefieldEnv | None:
    """The :class:`MinefieldEnv` under ``env`` (itself or below ``TransformedEnv`` layers)."""
    seen = 0
    while not isinstance(env, MinefieldEnv) and seen < 64:
        inner = getattr(env, "base_env", None)
        if inner is None or inner is env:
            return None
        env, seen = inner, seen + 1
    return env if isinstance(env, MinefieldEnv) else None


#: Keys of the first collector env-state format (before ``MinefieldEnv.state_dict``): a copy
#: of every tensor attribute of the dynamics, lookup tables included.
_LEGACY_KEYS = ("tensors", "generator", "has_been_reset")


def env_state(env: EnvBase) -> dict[str, Any]:
    """``MinefieldEnv.state_dict()`` of ``env`` (or of the MinefieldEnv under its transforms).

    Everything needed to continue exactly (fields, positions, trails, step counters, RNG;
    no lookup tables). Other envs give an empty dict (their trials restart on resume).
    """
    base = _minefield(env)
    return {} if base is None else base.state_dict()


def load_env_state(env: EnvBase, state: dict[str, Any]) -> None:
    """Restore what :func:`env_state` saved; ``MinefieldEnv.load_state_dict`` validates it.

    The first format (``{"tensors", "generator", "has_been_reset"}``, checkpoints written
    before ``MinefieldEnv.state_dict``) is converted: its state tensors are taken, and its
    copies of the lookup tables, mine list and caches are ignored (they are rebuilt).
    """
    if not state:
        return
    base = _minefield(env)
    if base is None:
        raise ValueError(
            f"the checkpoint holds a minefield env state but the env is a {type(env).__name__}: "
            "the checkpoint was written with another env"
        )
    if set(state) == set(_LEGACY_KEYS):
        tensors = state["tensors"]
        missing = [k for k in STATE_TENSORS if k not in tensors]
        if missing:
            raise ValueError(f"the env state (first format) lacks the tensors {missing}")
        state = {
            "format": STATE_FORMAT,
            **{k: tensors[k] for k in STATE_TENSORS},
            "generator": state["generator"],
            "has_been_reset": bool(state["has_been_reset"]),
        }
    base.load_state_dict(state)


class FalconCollector(BaseCollector):
    """Single-process collector yielding one step of every env per batch.

    Args:
        env: a batched env (``MinefieldEnv``); batches have ``env.batch_size``.
        policy: a TensorDict module writing ``action_key`` (e.g. :class:`FalconPolicy`),
            used as is (no copy): the learner updates it in place between batches.
        total_frames: stop after this many frames (env steps x num_envs); -1 = never.
        next_action: choose the next action before learning (SARSA; see module doc).
        pre_reset_hook: ``hook(env, step_td)`` called after each step, before done
            fields are reset.
    """

    def __init__(
        self,
        env: EnvBase,
        policy: Callable[[TensorDictBase], TensorDictBase],
        *,
        total_frames: int = -1,
        next_action: bool = False,
        action_key: str | tuple[str, ...] = ("agents", "action"),
        pre_reset_hook: Callable[[EnvBase, TensorDictBase], None] | None = None,
    ) -> None:
        super().__init__()
        self.env = env
        self.policy = policy
        self.frames_per_batch = int(env.batch_size.numel())
        self.requested_frames_per_batch = self.frames_per_batch
        self.total_frames = int(total_frames) if total_frames > 0 else float("inf")
        self.init_random_frames = 0
        self.next_action = bool(next_action)
        self.action_key = action_key
        self.pre_reset_hook = pre_reset_hook
        self._carrier: TensorDictBase | None = None
        self._pending: torch.Tensor | None = None  # [B] bool: carrier holds a chosen action
        self._frames = 0
        self._iter = 0
        self._iterator = None

    # ------------------------------------------------------------------ stepping
    @property
    def carrier(self) -> TensorDictBase:
        """The current observation TensorDict (reset on first use)."""
        if self._carrier is None:
            self._carrier = self.env.reset()
        return self._carrier

    def step(self) -> TensorDictBase:
        """Act in every env once; return the transition TensorDict ``[num_envs]``."""
        env = self.env
        td = self.carrier
        if self._pending is None:
            td = self.policy(td)
        else:
            chosen = td.get(self.action_key)
            td = self.policy(td)
            if bool(self._pending.any()):
                keep = self._pending.reshape(*self._pending.shape, *([1] * (chosen.dim() - self._pending.dim())))
                td.set(self.action_key, torch.where(keep, chosen, td.get(self.action_key)))
        out = env.step(td)
        if self.pre_reset_hook is not None:
            self.pre_reset_hook(env, out)
        nxt = env._step_mdp(out)  # what EnvBase.step_and_maybe_reset does, with a hook between
        if self.next_action:
            # Choose a' on the true s' (before any reset) so SARSA can bootstrap from it.
            s_next = out.get("next")
            chosen = self.policy(s_next.clone(recurse=True)).get(self.action_key)
            s_next.set(self.action_key, chosen)
            done = out.get(("next", "done")).reshape(env.batch_size)
            nxt.set(self.action_key, chosen.clone())
            self._pending = ~done
        nxt = env.maybe_reset(nxt)
        self._carrier = nxt
        self._frames += self.frames_per_batch
        self._iter += 1
        return out

    def iterator(self) -> Iterator[TensorDictBase]:
        while self._frames < self.total_frames:
            yield self.step()

    def rollout(self) -> TensorDictBase:
        return self.step()

    # ------------------------------------------------------------------ BaseCollector API
    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        return self.env.set_seed(seed, static_seed=static_seed)

    def shutdown(self, timeout: float | None = None, close_env: bool = True, raise_on_error: bool = True) -> None:
        if close_env and not self.env.is_closed:
            self.env.close(raise_if_closed=False)

    def reset(self) -> None:
        """Start new trials in every env (drops the carried state)."""
        self._carrier = None
        self._pending = None

    def state_dict(self) -> OrderedDict:
        """Carried TensorDict, env state and counters: enough to continue exactly."""
        carrier = self.carrier
        flat = {_flat_key(k): v.clone() for k, v in carrier.items(include_nested=True, leaves_only=True)}
        return OrderedDict(
            carrier=flat,
            pending=None if self._pending is None else self._pending.clone(),
            env=env_state(self.env),
            frames=self._frames,
            iter=self._iter,
        )

    def load_state_dict(self, state_dict: OrderedDict) -> None:
        # A reset gives a TensorDict of the right structure; every value is then overwritten.
        template = self.env.reset()
        load_env_state(self.env, state_dict["env"])
        for k, v in state_dict["carrier"].items():
            template.set(_split_key(k), v.clone())
        self._carrier = template
        self._pending = state_dict.get("pending")
        self._frames = int(state_dict["frames"])
        self._iter = int(state_dict["iter"])

    def __repr__(self) -> str:
        return f"FalconCollector(env={type(self.env).__name__}{list(self.env.batch_size)}, frames={self._frames})"
