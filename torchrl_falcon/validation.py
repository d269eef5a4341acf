"""Input checks shared by the FALCON modules.

Every check raises a ``ValueError`` that names the offending argument and the allowed
range: nothing is silently clamped (see the developers' guide, "Bad input").
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from typing import Any

import torch


def broadcasts_to(shape: Sequence[int], target: Sequence[int]) -> bool:
    """``shape`` broadcasts to ``target`` unchanged (torch's rule; False, not an error, otherwise)."""
    if len(shape) > len(target):
        return False
    return all(d == 1 or d == t for d, t in zip(reversed(shape), reversed(target), strict=False))


def laid_out(x: torch.Tensor, n: int, numel: int) -> bool:
    """``x`` holds ``numel`` entries with the ``n`` networks first (or is one 0-dim value): the
    layout both backends take for per-network inputs (rewards, flags, masks, Q values)."""
    return x.numel() == numel and (x.dim() == 0 or x.shape[0] == n)


def per_channel(name: str, value: float | Sequence[float], n: int) -> tuple[float, ...]:
    """Broadcast a scalar to ``n`` channels or check a sequence has ``n`` entries."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return (float(value),) * n
    try:
        values = tuple(float(v) for v in value)  # type: ignore[union-attr]
    except TypeError as exc:
        raise ValueError(f"{name} must be a number or a sequence of {n} numbers, got {value!r}") from exc
    if len(values) != n:
        raise ValueError(f"{name} must have one entry per channel ({n}), got {len(values)}: {value!r}")
    return values


def check_range(
    name: str,
    values: Sequence[float],
    low: float,
    high: float | None,
    *,
    low_inclusive: bool = True,
) -> None:
    """Check every entry lies in [low, high] (or (low, high] when ``low_inclusive`` is False)."""
    for i, v in enumerate(values):
        bad_low = v < low if low_inclusive else v <= low
        bad_high = high is not None and v > high
        if bad_low or bad_high or v != v:  # v != v catches NaN
            lo = "[" if low_inclusive else "("
            hi = f"{high}]" if high is not None else "inf)"
            raise ValueError(f"{name}[{i}] = {v} is out of range; allowed {lo}{low}, {hi}")


def check_unit_tensor(name: str, x: torch.Tensor) -> None:
    """Check a tensor is finite and lies in [0, 1] (fuzzy ART inputs must).

    One fused reduction and one host read on the fast path: ``aminmax`` propagates NaN, and
    NaN or +-inf fail ``0 <= min`` and ``max <= 1``; only then are the detailed checks below
    run to name the offending entry.
    """
    if not torch.is_floating_point(x):
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    if x.numel() == 0:
        return
    if x.numel() <= 64:  # a single decision's input: one host read
        if all(0.0 <= v <= 1.0 for v in x.reshape(-1).tolist()):
            return
    else:
        lo, hi = torch.aminmax(x)
        if float(lo) >= 0.0 and float(hi) <= 1.0:
            return
    _explain_unit_tensor(name, x)


def check_interval_tensor(name: str, x: torch.Tensor, low: float, high: float, fix: str) -> None:
    """Check a tensor is finite and lies in [low, high]; the error names the entry and ``fix``.

    Same fast path as :func:`check_unit_tensor` (one host read for small tensors).
    """
    if not torch.is_floating_point(x):
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    if x.numel() == 0:
        return
    if x.numel() <= 64:
        if all(low <= v <= high for v in x.reshape(-1).tolist()):
            return
    else:
        lo, hi = torch.aminmax(x)
        if float(lo) >= low and float(hi) <= high:
            return
    _explain_unit_tensor(name, x, low, high, fix)


def as_bool_flags(name: str, x: torch.Tensor) -> torch.Tensor:
    """``x`` as a bool tensor: bool as is, numbers only when every entry is exactly 0 or 1.

    A float 0.5 or NaN is an error, not "nonzero, so True".
    """
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor of bools (or exact 0/1 numbers), got {type(x).__name__}")
    if x.dtype == torch.bool:
        return x
    if x.is_complex():
        raise ValueError(f"{name} must hold bools or exact 0/1 numbers, got dtype {x.dtype}")
    if x.numel() <= 64:
        ok = all(v == 0 or v == 1 for v in x.reshape(-1).tolist())
    else:
        ok = bool(((x == 0) | (x == 1)).all())
    if not ok:
        bad = ~((x == 0) | (x == 1))
        idx = tuple(int(i) for i in bad.nonzero()[0])
        raise ValueError(
            f"{name} has value {x[idx].item()} at index {idx}; it must be a bool (or exactly 0/1): pass a bool tensor"
        )
    return x.bool()


class OutOfRangeError(ValueError):
    """A value outside the range FALCON declares for it: an input outside [0, 1], a reward or Q
    value outside ``q_range``, a non-finite number. Raised by the input checks, so that a caller
    can tell data that does not fit the configuration (``scripts/train.py``: exit 7, one line)
    from a bug."""


def _explain_unit_tensor(
    name: str, x: torch.Tensor, low: float = 0.0, high: float = 1.0,
    fix: str = "scale the input into [0, 1] before presenting it (nothing is clamped for you)",
) -> None:
    """The detailed (slow) form of :func:`check_unit_tensor`: raise naming the bad entry."""
    finite = torch.isfinite(x)
    if not bool(finite.all()):
        idx = tuple(int(i) for i in (~finite).nonzero()[0])
        raise OutOfRangeError(
            f"{name} contains a non-finite value ({x[idx].item()}) at index {idx}; "
            f"FALCON inputs must be finite values in [{low:g}, {high:g}]"
        )
    outside = (x < low) | (x > high)
    if bool(outside.any()):
        idx = tuple(int(i) for i in outside.nonzero()[0])
        raise OutOfRangeError(f"{name} has value {x[idx].item():.6g} at index {idx} outside the allowed range [{low:g}, {high:g}]; {fix}")


# ---------------------------------------------------------------------- constructor arguments
#: Largest seed: ``torch.Generator.manual_seed`` takes unsigned 64-bit seeds (a negative one is
#: folded into that range, so -1 would silently be the seed 2**64 - 1).
MAX_SEED = 2**64 - 1
#: Size bounds of FALCON modules (a ValueError names the bound and the reason): one channel's
#: width (a state of ``state_dim`` features) and the number of networks in one module.
MAX_WIDTH = 2**20
MAX_NETWORKS = 2**20
WIDTH_WHY = "each node stores every input width; a wider channel is almost surely a mistyped size"
NETWORKS_WHY = "each network holds its own node buffer; more is almost surely a mistyped size"


def as_int(name: str, value: Any) -> int:
    """``value`` as an ``int``: a Python or numpy integer, never a bool or a float (1.5 is an error, not 1)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name}={value!r} is invalid: allowed values are integers (got a {type(value).__name__})")
    return int(value)


def check_int(name: str, value: Any, low: int, high: int | None = None, why: str = "") -> int:
    """``value`` as an ``int`` in ``low..high``: a Python or numpy integer, never a bool or a float
    (``1.5`` is an error, not 1). ``why`` (the reason for ``high``) is appended to the message."""
    allowed = f"an integer >= {low}" if high is None else f"an integer in {low}..{high}"
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name}={value!r} is invalid: allowed values are {allowed} (got a {type(value).__name__})")
    if value < low or (high is not None and value > high):
        raise ValueError(f"{name}={value!r} is invalid: allowed values are {allowed}" + (f" ({why})" if why else ""))
    return int(value)


def check_seed(seed: Any, name: str = "seed") -> int | None:
    """``seed`` as an ``int`` in ``0..MAX_SEED`` (None stays None: a random seed)."""
    if seed is None:
        return None
    return check_int(name, seed, 0, MAX_SEED, "torch.Generator seeds are unsigned 64-bit integers")


def check_float_dtype(dtype: Any, name: str = "dtype") -> torch.dtype:
    """``dtype`` must be a real floating-point ``torch.dtype`` (templates hold values in [0, 1])."""
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(
            f"{name}={dtype!r} is invalid: allowed values are floating-point torch dtypes (torch.float32, torch.float64, ...): "
            "the templates hold fractions in [0, 1]"
        )
    return dtype


def check_epsilon(epsilon: Any) -> torch.Tensor:
    """An exploration rate as a float32 tensor: a number or a tensor of numbers, each in [0, 1]."""
    if isinstance(epsilon, (int, float)) and not isinstance(epsilon, bool):
        eps = torch.tensor(float(epsilon), dtype=torch.float32)
        if not 0.0 <= eps.item() <= 1.0:  # NaN fails too
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
        return eps
    if isinstance(epsilon, (bool, str)) or epsilon is None:
        raise ValueError(f"epsilon must be a number in [0, 1] or a tensor of them, got {epsilon!r}")
    try:
        eps = torch.as_tensor(epsilon, dtype=torch.float32)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise ValueError(f"epsilon must be a number in [0, 1] or a tensor of them, got {epsilon!r}") from exc
    if bool(((eps < 0) | (eps > 1) | torch.isnan(eps)).any()):
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
    return eps
