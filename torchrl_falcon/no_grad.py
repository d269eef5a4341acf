"""``no_grad``: ``torch.no_grad()`` as a decorator that costs nothing when gradients are already off.

FALCON learns without gradients, and its per-step calls (``FalconPolicy.act``,
``FalconLoss.learn``) run tens of thousands of times per run. ``@torch.no_grad()`` enters and
leaves a context on every call (a few us each on a slow CPU, a sizeable share of a ~100 us
decision); this one checks ``torch.is_grad_enabled()`` and enters the context only when
gradients are on, so a loop that already runs under ``torch.no_grad()`` (``FalconTrainer``)
pays one flag read per call. The result is the same either way: no autograd graph.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

import torch

F = TypeVar("F", bound=Callable[..., Any])


def no_grad(fn: F) -> F:
    """Run ``fn`` with gradients off (like ``@torch.no_grad()``), entering the context only if they are on."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        if not torch.is_grad_enabled():
            return fn(*args, **kwargs)
        with torch.no_grad():
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
