"""``FalconInputs``: a TorchRL transform that turns an env's observation into fusion ART input.

Fusion ART codes every input as a vector in [0, 1] (paper section 2: the fuzzy AND of
eq. 2 and complement coding need it), so :meth:`FalconPolicy.from_env` accepts only a
float observation spec bounded in [0, 1]. ``FalconInputs`` maps the usual gymnasium /
TorchRL observations there and rewrites the observation spec to match:

- a bounded Box (``Bounded``, float or integer): ``(x - low) / (high - low)`` per dimension
  from the spec's bounds. A dimension without finite bounds (gymnasium marks them with
  +-inf or +-float32 max, e.g. CartPole's velocities) needs explicit ``low=`` / ``high=``:
  without them construction on the env fails with an error that says so;
- a discrete observation (``Categorical``, e.g. FrozenLake's, CliffWalking's or Taxi's state
  index with ``categorical_action_encoding=True``): one-hot, ``[*B] -> [*B, n]``;
  ``MultiCategorical``: one one-hot block per entry, concatenated;
- an already one-hot observation (``OneHot``/``MultiOneHot``/``Binary``, GymEnv's default
  for a ``Discrete`` space): cast to float.

A value outside the bounds raises (nothing is silently clamped) unless ``clamp=True``.

Example::

    from torchrl.envs import GymEnv, TransformedEnv
    from torchrl_falcon import FalconInputs, FalconPolicy

    env = TransformedEnv(GymEnv("CartPole-v1"), FalconInputs(low=[-4.8, -5, -0.42, -5], high=[4.8, 5, 0.42, 5], clamp=True))
    policy = FalconPolicy.from_env(env, preset="continuous")
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.data import (
    Binary,
    Bounded,
    Categorical,
    Composite,
    MultiCategorical,
    MultiOneHot,
    OneHot,
    TensorSpec,
    Unbounded,
)
from torchrl.envs.transforms import Transform

__all__ = ["FalconInputs"]

NestedKey = str | tuple[str, ...]
Bound = float | Sequence[float | None] | torch.Tensor | None

# gymnasium writes an unbounded Box dimension as +-float32 max (finite), TorchRL's Unbounded as +-inf
_HUGE = torch.finfo(torch.float32).max / 2


@dataclass
class _Map:
    """How one entry maps into [0, 1]."""

    kind: str  # "scale" | "one_hot" | "multi_one_hot" | "cast"
    low: torch.Tensor | None = None  # scale
    span: torch.Tensor | None = None  # scale: high - low
    n: int = 0  # one_hot: categories; multi_one_hot: total width
    offsets: torch.Tensor | None = None  # multi_one_hot: first column of each entry's block


def _bound(value: Bound, like: torch.Tensor, name: str) -> torch.Tensor:
    """An explicit bound broadcast to the spec's bound tensor; None / nan entries keep the spec's."""
    if value is None:
        return like
    if isinstance(value, torch.Tensor):
        t = value.to(dtype=torch.float64, device=like.device)
    elif isinstance(value, (int, float)):
        t = torch.tensor(float(value), dtype=torch.float64, device=like.device)
    else:
        t = torch.tensor([float("nan") if v is None else float(v) for v in value], dtype=torch.float64, device=like.device)
    try:
        t = torch.broadcast_to(t, like.shape)
    except RuntimeError as exc:
        raise ValueError(
            f"FalconInputs: {name} has shape {list(t.shape)}, which does not broadcast to the observation's "
            f"shape {list(like.shape)} (give a number or one entry per observation dimension)"
        ) from exc
    return torch.where(torch.isnan(t), like, t)


class FalconInputs(Transform):
    """Map observations into [0, 1] for fusion ART (see the module doc).

    Args:
        in_keys: the observation entries to map (default ``["observation"]``; a grouped env:
            ``[("agents", "observation")]``).
        out_keys: where to write them (default: in place).
        low: explicit lower bounds for a Box observation: a number or one entry per dimension,
            ``None`` (or nan) entries keep the spec's bound; needed for dimensions the spec
            leaves unbounded. They replace the spec's bounds where given.
        high: explicit upper bounds, as ``low``.
        clamp: clip values outside the bounds into [0, 1] instead of raising.
    """

    def __init__(
        self,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        *,
        low: Bound = None,
        high: Bound = None,
        clamp: bool = False,
    ) -> None:
        in_keys = ["observation"] if in_keys is None else list(in_keys)
        out_keys = list(in_keys) if out_keys is None else list(out_keys)
        if len(out_keys) != len(in_keys):
            raise ValueError(f"FalconInputs: {len(in_keys)} in_keys but {len(out_keys)} out_keys")
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.low = low
        self.high = high
        self.clamp = bool(clamp)
        self._maps: dict[NestedKey, _Map] = {}

    # ------------------------------------------------------------------ specs
    def _make_map(self, spec: TensorSpec, key: NestedKey) -> _Map:
        name = type(spec).__name__
        if isinstance(spec, (OneHot, MultiOneHot, Binary)):
            return _Map("cast")
        if isinstance(spec, MultiCategorical):
            nvec = spec.nvec.reshape(-1, spec.shape[-1])
            if not bool((nvec == nvec[0]).all()):
                raise ValueError(f"FalconInputs: the MultiCategorical observation at {key!r} has different nvec per batch entry")
            nvec = nvec[0].long()
            offsets = torch.cumsum(nvec, 0) - nvec
            return _Map("multi_one_hot", n=int(nvec.sum()), offsets=offsets.to(spec.device))
        if isinstance(spec, Categorical):
            return _Map("one_hot", n=int(spec.space.n))
        if isinstance(spec, (Bounded, Unbounded)):
            like_low = spec.space.low.double() if isinstance(spec, Bounded) else torch.full(spec.shape, -torch.inf, dtype=torch.float64)
            like_high = spec.space.high.double() if isinstance(spec, Bounded) else torch.full(spec.shape, torch.inf, dtype=torch.float64)
            low = _bound(self.low, like_low, "low")
            high = _bound(self.high, like_high, "high")
            unbounded = ~torch.isfinite(low) | ~torch.isfinite(high) | (low.abs() >= _HUGE) | (high.abs() >= _HUGE)
            if bool(unbounded.any()):
                dims = unbounded.reshape(-1, unbounded.shape[-1]).any(0).nonzero().flatten().tolist() if unbounded.dim() else [0]
                raise ValueError(
                    f"FalconInputs: the {name} observation at {key!r} is unbounded in dimension(s) {dims} "
                    "(no explicit bound, and the spec's is +-inf or +-float32 max), so it cannot be scaled into [0, 1]. "
                    "Pass explicit bounds: FalconInputs(low=..., high=...) (a number or one entry per "
                    "dimension; None keeps the spec's bound), and clamp=True if values may exceed them"
                )
            if bool((high <= low).any()):
                raise ValueError(f"FalconInputs: the bounds of {key!r} need low < high in every dimension, got low={low.tolist()} high={high.tolist()}")
            dtype = torch.get_default_dtype()
            return _Map("scale", low=low.to(dtype), span=(high - low).to(dtype))
        raise ValueError(
            f"FalconInputs: cannot map the {name} observation at {key!r} ({spec.dtype}, shape {list(spec.shape)}) "
            "into [0, 1]: supported are Boxes (Bounded, or Unbounded with explicit low= and high=), "
            "Categorical / MultiCategorical (one-hot encoded) and OneHot / Binary (cast to float)"
        )

    def _out_spec(self, spec: TensorSpec, m: _Map) -> Bounded:
        shape = spec.shape
        if m.kind == "one_hot":
            shape = (*shape, m.n)
        elif m.kind == "multi_one_hot":
            shape = (*shape[:-1], m.n)
        dtype = torch.get_default_dtype()
        return Bounded(low=0.0, high=1.0, shape=torch.Size(shape), dtype=dtype, device=spec.device)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        maps = {}
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            try:
                spec = observation_spec[in_key]
            except KeyError:
                present = list(observation_spec.keys(include_nested=True, leaves_only=True))
                raise KeyError(f"FalconInputs: the env has no observation spec at {in_key!r}; its observation specs are {present}; pass in_keys=[...]") from None
            m = self._make_map(spec, in_key)
            maps[in_key] = m
            observation_spec[out_key] = self._out_spec(spec, m)
        self._maps = maps
        return observation_spec

    def _ensure_maps(self) -> None:
        if not self._maps:
            parent = self.parent
            if parent is None:
                raise RuntimeError("FalconInputs reads its mapping from the env's specs: use it inside a TransformedEnv")
            self.transform_observation_spec(parent.full_observation_spec.clone())

    # ------------------------------------------------------------------ data
    def _map(self, x: torch.Tensor, key: NestedKey) -> torch.Tensor:
        m = self._maps[key]
        dtype = torch.get_default_dtype()
        if m.kind == "cast":
            return x.to(dtype)
        if m.kind == "one_hot":
            return torch.nn.functional.one_hot(x.long(), m.n).to(dtype)
        if m.kind == "multi_one_hot":
            out = torch.zeros(*x.shape[:-1], m.n, dtype=dtype, device=x.device)
            return out.scatter_(-1, x.long() + m.offsets.to(x.device), 1.0)
        low, span = m.low.to(x.device), m.span.to(x.device)
        y = (x.to(dtype) - low) / span
        if self.clamp:
            return y.clamp(0.0, 1.0)
        bad = (y < 0) | (y > 1) | torch.isnan(y)
        if bool(bad.any()):
            idx = tuple(int(i) for i in bad.nonzero()[0])
            raise ValueError(
                f"FalconInputs: the observation at {key!r} has {float(x[idx]):.6g} at index {list(idx)}, outside its "
                f"bounds [{float(low[idx]):.6g}, {float(low[idx] + span[idx]):.6g}]: widen low=/high= or pass clamp=True"
            )
        return y

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._ensure_maps()
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            value = next_tensordict.get(in_key, None)
            if value is None:
                if self.missing_tolerance:
                    continue
                raise KeyError(f"FalconInputs: no {in_key!r} in {list(next_tensordict.keys(True, True))}")
            next_tensordict.set(out_key, self._map(value, in_key))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Map the entries of a stored TensorDict (e.g. a replay-buffer sample)."""
        return self._call(tensordict)
