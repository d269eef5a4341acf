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

**Fast path** (``fast=True``; what ``scripts/train.py`` uses on the minefield): when the env
offers the tensor-level protocol (``step_tensors``, ``reset_fields``, ``snapshot``,
``snapshot_parts``, ``as_tensordict``: :class:`~torchrl_falcon.envs.MinefieldEnv`) and the
policy is a :class:`~torchrl_falcon.policy.FalconPolicy` (``act`` on tensors), a step is
``policy.act -> env.step_tensors -> env.snapshot_parts`` (+ ``env.reset_fields`` where a
trial ended), with no TensorDict, no ``step_mdp`` and no ``maybe_reset``; the done flags
no FALCON step reads are made only when something reads them. It yields a
:class:`Transition`: ``get(key)`` returns the entries of the TensorDict the generic path
yields (the same tensors, the same values, the same random draws: tested bit for bit), and
the TensorDict itself is built only for a key outside the snapshot or any other use
(:meth:`Transition.to_tensordict`). :meth:`FalconLoss.learn
<torchrl_falcon.objectives.FalconLoss.learn>` reads it directly. If the fast path is asked
for and cannot be used, the collector says why once (a ``RuntimeWarning``) and runs the
generic path; :attr:`FalconCollector.fast` says which path runs. See ``docs/performance.md``.
"""

from __future__ import annotations

import warnings
from collections import OrderedDict
from collections.abc import Callable, Iterator
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.collectors import BaseCollector
from torchrl.envs import EnvBase

from torchrl_falcon.envs import MinefieldEnv
from torchrl_falcon.envs.dynamics import STATE_FORMAT, STATE_TENSORS

__all__ = ["FalconCollector", "Transition", "env_state", "load_env_state"]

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


# ---------------------------------------------------------------------- the fast path's batch
NestedKey = str | tuple[str, ...]
_MISSING = object()
#: The methods an env offers for the fast path (looked up on its class, so that a wrapper that
#: forwards attributes to the env it wraps, e.g. ``TransformedEnv``, does not pass for it).
FAST_ENV_METHODS = ("step_tensors", "reset_fields", "snapshot", "snapshot_parts", "as_tensordict")


def any_true(x: torch.Tensor) -> bool:
    """``bool(x.any())``, without the reduction for a one-element tensor (the usual per-step check)."""
    return bool(x) if x.numel() == 1 else bool(x.any())


def _norm(key: NestedKey) -> NestedKey:
    """``("a",)`` -> ``"a"``; other keys as they are (the snapshot's key convention)."""
    if isinstance(key, tuple) and len(key) == 1:
        return key[0]
    return key


class _Entries:
    """Entries of one TensorDict level as a ``{key: tensor}`` dict (a snapshot, plus extras such
    as the action), with the TensorDict built on first need.

    ``rest``: the snapshot's other entries, made on first need (``MinefieldEnv.snapshot_parts``).
    """

    __slots__ = ("_td", "entries", "env", "extra", "rest")

    def __init__(self, env: Any, entries: dict, extra: dict | None = None, rest: Callable[[], dict] | None = None) -> None:
        self.env = env
        self.entries = entries
        self.extra = {} if extra is None else extra
        self.rest = rest
        self._td: TensorDictBase | None = None

    def complete(self) -> bool:
        """Add the ``rest`` entries (a new dict: ``entries`` may be shared); False if there were none left."""
        if self.rest is None:
            return False
        self.entries = {**self.entries, **self.rest()}
        self.rest = None
        return True

    def lookup(self, key: NestedKey) -> Any:
        return self.find(_norm(key))

    def find(self, key: NestedKey) -> Any:
        """The entry at ``key`` (already in the snapshot's convention, :func:`_norm`), or ``_MISSING``."""
        value = self.extra.get(key, _MISSING)
        if value is _MISSING:
            value = self.entries.get(key, _MISSING)
            if value is _MISSING and self.complete():
                value = self.entries.get(key, _MISSING)
        return value

    def add(self, key: NestedKey, value: torch.Tensor) -> None:
        """One more extra entry (also in the TensorDict, if a reader built it already)."""
        self.extra[key] = value
        if self._td is not None:
            self._td.set(key, value)

    def tensordict(self) -> TensorDictBase:
        if self._td is None:
            self.complete()
            td = self.env.as_tensordict(self.entries)
            for key, value in self.extra.items():
                td.set(key, value)
            self._td = td
        return self._td

    @classmethod
    def from_tensordict(cls, env: Any, td: TensorDictBase) -> _Entries:
        """The entries of ``td`` (a carried state from a checkpoint): snapshot keys vs extras."""
        parts = {("agents", name) for name in getattr(env, "observation_parts", {})}
        snap_keys = set(env.snapshot().keys())  # the env's own entries (values unused)
        entries, extra = {}, {}
        for key, value in td.items(include_nested=True, leaves_only=True):
            key = _norm(key)
            if key in parts:
                continue  # views of the observation, rebuilt by as_tensordict
            (entries if key in snap_keys else extra)[key] = value
        return cls(env, entries, extra)


class Transition:
    """One step of every env (``FalconCollector(fast=True)``): tensors, the TensorDict on demand.

    ``get(key)`` / ``batch[key]`` return what the generic path's TensorDict holds at ``key``:
    root keys are the state the action was chosen in and the policy's outputs
    (``("agents", "action")``, ``("agents", "action_value")``), ``("next", ...)`` the step's
    result (reward, s', done flags, ``("next", "stats", ...)``). The env's snapshot entries
    and the policy's outputs are served as they are, with no TensorDict; any other key (e.g.
    the named observation parts, or a group such as ``"next"``) and any other attribute
    (``select``, ``exclude``, ``keys``, ...) use :meth:`to_tensordict`, built once.
    """

    __slots__ = ("_next", "_root", "_td", "batch_size")

    def __init__(self, root: _Entries, nxt: _Entries, batch_size: torch.Size) -> None:
        self._root = root
        self._next = nxt
        self._td: TensorDictBase | None = None
        self.batch_size = batch_size

    @property
    def ndim(self) -> int:
        return len(self.batch_size)

    def numel(self) -> int:
        return self.batch_size.numel()

    def get(self, key: NestedKey, default: Any = _MISSING) -> Any:
        """The entry at ``key`` (a tensor, or a TensorDict for a group), like ``TensorDict.get``."""
        # (the key split and _norm inline: a loss and the trainer read ~10 entries per step)
        if type(key) is tuple and len(key) > 1 and key[0] == "next":
            value = self._next.find(key[1] if len(key) == 2 else key[1:])
        else:
            value = self._root.find(key[0] if type(key) is tuple and len(key) == 1 else key)
        if value is not _MISSING:
            return value
        td = self.to_tensordict()
        return td.get(key) if default is _MISSING else td.get(key, default)

    def __getitem__(self, key: NestedKey) -> Any:
        return self.get(key)

    def to_tensordict(self) -> TensorDictBase:
        """The TensorDict the generic path yields for this step (built once; shares the tensors)."""
        if self._td is None:
            td = self._root.tensordict()  # this step's own (the carried state + the policy's outputs)
            td.set("next", self._next.tensordict())
            self._td = td
        return self._td

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.to_tensordict(), name)

    def __repr__(self) -> str:
        return f"Transition(batch_size={list(self.batch_size)}, keys={[*self._root.entries, *self._root.extra]} + next)"


class FalconCollector(BaseCollector):
    """Single-process collector yielding one step of every env per batch.

    Args:
        env: a batched env (``MinefieldEnv``); batches have ``env.batch_size``.
        policy: a TensorDict module writing ``action_key`` (e.g. :class:`FalconPolicy`),
            used as is (no copy): the learner updates it in place between batches.
        total_frames: stop after this many frames (env steps x num_envs); -1 = never.
        next_action: choose the next action before learning (SARSA; see module doc).
        action_key: where the next action goes (SARSA) and is kept; None (default): the
            policy's ``action_key`` (a :class:`FalconPolicy` reads it from the env's specs,
            e.g. ``"action"`` on a flat gym env), else the env's.
        pre_reset_hook: ``hook(env, step_td)`` called after each step, before done
            fields are reset (on the fast path ``step_td`` is the :class:`Transition`).
        fast: use the tensor-level fast path (see the module doc) when the env and the
            policy offer it; if they do not, a one-time ``RuntimeWarning`` says why and the
            generic path runs. False (default): the generic path, which yields TensorDicts.

    Examples:
        >>> from torchrl_falcon import FalconCollector, FalconLoss, FalconPolicy
        >>> from torchrl_falcon.envs import MinefieldEnv
        >>> env = MinefieldEnv(num_envs=2, n_agents=2, grid_size=8, n_mines=3, seed=0)
        >>> policy = FalconPolicy.from_env(env, epsilon=0.1, seed=0)
        >>> loss = FalconLoss(policy)
        >>> sizes = []
        >>> for batch in FalconCollector(env, policy, total_frames=8):  # 4 steps of 2 envs
        ...     metrics = loss(batch)  # learn each step in place
        ...     sizes.append(tuple(batch.batch_size))
        >>> sizes
        [(2,), (2,), (2,), (2,)]
        >>> batch["next", "agents", "reward"].shape
        torch.Size([2, 2, 1])
    """

    def __init__(
        self,
        env: EnvBase,
        policy: Callable[[TensorDictBase], TensorDictBase],
        *,
        total_frames: int = -1,
        next_action: bool = False,
        action_key: str | tuple[str, ...] | None = None,
        pre_reset_hook: Callable[[EnvBase, TensorDictBase], None] | None = None,
        fast: bool = False,
    ) -> None:
        super().__init__()
        self.env = env
        self.policy = policy
        self.frames_per_batch = int(env.batch_size.numel())
        self.requested_frames_per_batch = self.frames_per_batch
        self.total_frames = int(total_frames) if total_frames > 0 else float("inf")
        self.init_random_frames = 0
        self.next_action = bool(next_action)
        if action_key is None:  # where the policy writes its action (FalconPolicy: from the env's specs), else the env's
            action_key = getattr(policy, "action_key", None) or env.action_key
        self.action_key = action_key
        self.pre_reset_hook = pre_reset_hook
        self._carrier: TensorDictBase | None = None
        self._pending: torch.Tensor | None = None  # [B] bool: carrier holds a chosen action
        self._frames = 0
        self._iter = 0
        self._iterator = None
        self._state: _Entries | None = None  # fast path: the carried state (the carrier's entries)
        #: Why the fast path is off although it was asked for (None: it runs, or was not asked for).
        self.fast_refusal: str | None = self._fast_refusal() if fast else None
        #: Whether :meth:`step` runs the tensor-level fast path.
        self.fast = bool(fast) and self.fast_refusal is None
        if self.fast:  # (action key, action value key, batch size), looked up once
            self._fast_keys = (_norm(policy.action_key), _norm(policy.action_value_key), torch.Size(env.batch_size))
        if self.fast_refusal is not None:
            warnings.warn(
                f"FalconCollector: the fast path is off ({self.fast_refusal}); using the generic TorchRL path "
                "(TensorDicts, step_mdp, maybe_reset): same results, slower. Pass fast=False to choose it explicitly.",
                RuntimeWarning,
                stacklevel=2,
            )

    def _fast_refusal(self) -> str | None:
        """Why the fast path cannot run with this env and policy (None: it can)."""
        from torchrl_falcon.policy import FalconPolicy

        env, policy = self.env, self.policy
        missing = [m for m in FAST_ENV_METHODS if not callable(getattr(type(env), m, None))]
        if missing:
            return (
                f"the env, a {type(env).__name__}, has no tensor-level protocol ({', '.join(missing)}; "
                "MinefieldEnv has it, a TransformedEnv or another env does not)"
            )
        if not isinstance(policy, FalconPolicy):
            return f"the policy is a {type(policy).__name__}, not a FalconPolicy (which has act(observation, action_mask, acting))"
        env_action = _norm(tuple(env.action_key) if isinstance(env.action_key, tuple) else env.action_key)
        if _norm(policy.action_key) != env_action:
            return f"the policy writes its action at {policy.action_key!r} but the env reads {env.action_key!r}"
        if self.next_action and _norm(self.action_key) != env_action:
            return f"next_action=True with action_key={self.action_key!r}, but the env's action is at {env.action_key!r}"
        return None

    # ------------------------------------------------------------------ stepping
    @property
    def carrier(self) -> TensorDictBase:
        """The current observation TensorDict (reset on first use)."""
        if self._carrier is None:
            if self._state is not None:  # fast path: the carried entries' TensorDict
                return self._state.tensordict()
            self._carrier = self.env.reset()
        return self._carrier

    def step(self) -> TensorDictBase:
        """Act in every env once; return the transition TensorDict ``[num_envs]`` (fast path: a :class:`Transition`)."""
        if self.fast:
            return self._step_fast()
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

    def _step_fast(self) -> Transition:
        """:meth:`step` on the env's and the policy's tensor-level methods (see the module doc).

        The same calls in the same order as the generic path (policy, env step, hook, SARSA's
        next action, reset of the ended fields), so the same random draws and the same values.
        """
        env, policy = self.env, self.policy
        state = self._state
        if state is None:
            if self._carrier is not None:  # a carried TensorDict (load_state_dict, or the carrier property)
                state = _Entries.from_tensordict(env, self._carrier)
            else:
                env.reset_fields(None)
                entries, rest = env.snapshot_parts()
                state = _Entries(env, entries, rest=rest)
        action, q = policy.act(*self._policy_inputs(state))
        if self._pending is not None:
            chosen = state.lookup(self.action_key)
            if bool(self._pending.any()):
                keep = self._pending.reshape(*self._pending.shape, *([1] * (chosen.dim() - self._pending.dim())))
                action = torch.where(keep, chosen, action)
        akey, qkey, batch = self._fast_keys
        root = _Entries(env, state.entries, {**state.extra, akey: action, qkey: q}, state.rest)
        reward = env.step_tensors(action)
        entries, rest = env.snapshot_parts(reward)
        nxt = _Entries(env, entries, rest=rest)
        out = Transition(root, nxt, batch)
        if self.pre_reset_hook is not None:
            self.pre_reset_hook(env, out)
        done = nxt.entries["done"]  # [*batch, 1]
        extra = {}
        if self.next_action:
            chosen, _ = policy.act(*self._policy_inputs(nxt))
            nxt.add(akey, chosen)  # (after the hook: a TensorDict it built gets the entry too)
            extra[akey] = chosen.clone()
            self._pending = ~done.reshape(batch)
        if any_true(done):
            env.reset_fields(done.reshape(batch))
            entries, rest = env.snapshot_parts()
            self._state = _Entries(env, entries, extra, rest)
        else:
            entries = dict(nxt.entries)
            del entries["agents", "reward"]  # step_mdp drops the reward
            self._state = _Entries(env, entries, extra, nxt.rest)
        self._carrier = None
        self._frames += self.frames_per_batch
        self._iter += 1
        return out

    def _policy_inputs(self, state: _Entries) -> tuple[Any, Any, Any]:
        """``(observation, action_mask, acting)`` for ``policy.act``, as its ``forward`` reads them."""
        policy = self.policy
        look = state.lookup
        obs = look(policy.observation_key)
        mask = None if policy.action_mask_key is None else look(policy.action_mask_key)
        acting = None if policy.acting_key is None else look(policy.acting_key)
        if obs is _MISSING or mask is _MISSING or acting is _MISSING:  # a key outside the snapshot
            td = state.tensordict()
            obs = td.get(policy.observation_key, None)
            if obs is None:
                from torchrl_falcon.policy import missing_key_error

                raise missing_key_error(td, policy.observation_key, "observation", "observation_key", "FalconPolicy")
            mask = None if policy.action_mask_key is None else td.get(policy.action_mask_key, None)
            acting = None if policy.acting_key is None else td.get(policy.acting_key, None)
        return obs, mask, acting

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
        self._state = None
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
        self._state = None  # the fast path reads the entries of the loaded carrier on its next step
        self._pending = state_dict.get("pending")
        self._frames = int(state_dict["frames"])
        self._iter = int(state_dict["iter"])

    def __repr__(self) -> str:
        return f"FalconCollector(env={type(self.env).__name__}{list(self.env.batch_size)}, frames={self._frames})"
