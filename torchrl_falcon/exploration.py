"""Action selection for TD-FALCON (paper section 3.1): masked greedy and (decayed) epsilon-greedy.

Greedy ties are broken uniformly at random: a public Java TD-FALCON breaks them toward the
first action, and with bounded Q (nodes frozen at Q = 1) that bias makes runs collapse to
circling. Infeasible actions (``action_mask`` False) are never chosen, neither greedily nor
when exploring.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import torch

from torchrl_falcon.validation import as_bool_flags, broadcasts_to, check_epsilon

TieBreak = Literal["random", "index"]

@dataclass
class EpsilonConfig:
    """The decayed epsilon-greedy schedule (paper 3.1; minefield values in 4.1).

    ``linear``: eps(t) = max(floor, initial - decay * t); ``exponential``:
    eps(t) = max(floor, initial * (1 - decay) ** t); ``constant``: eps = initial.
    ``t`` counts completed trials.

    Args:
        initial: epsilon at trial 0, in [0, 1] (the minefield's 0.6).
        decay: the decay per completed trial, in [0, 1]: subtracted (``linear``) or the
            fraction lost (``exponential``); unused by ``constant``.
        floor: the lowest epsilon, in [0, initial].
        schedule: ``"linear"``, ``"exponential"`` or ``"constant"``.

    Raises:
        ValueError: ``floor`` above ``initial``, or an unknown ``schedule``.

    Examples:
        >>> from torchrl_falcon import EpsilonConfig
        >>> eps = EpsilonConfig(initial=0.6, decay=0.002)  # the paper's linear decay
        >>> [round(eps.value(t), 6) for t in (0, 100, 1000)]
        [0.6, 0.4, 0.0]
        >>> EpsilonConfig(initial=0.5, decay=0.5, floor=0.1, schedule="exponential").value(2)
        0.125
    """

    initial: float = field(default=0.6, metadata={"range": (0.0, 1.0), "help": "epsilon at trial 0"})
    decay: float = field(default=0.002, metadata={"range": (0.0, 1.0), "help": "decay per completed trial"})
    floor: float = field(default=0.0, metadata={"range": (0.0, 1.0), "help": "lowest epsilon"})
    schedule: Literal["linear", "exponential", "constant"] = "linear"

    def __post_init__(self) -> None:
        if self.floor > self.initial:
            raise ValueError(f"epsilon floor ({self.floor}) must not exceed epsilon initial ({self.initial})")
        if self.schedule not in ("linear", "exponential", "constant"):
            raise ValueError(f"epsilon schedule must be 'linear', 'exponential' or 'constant', got {self.schedule!r}")

    def value(self, trials_completed: int) -> float:
        """Epsilon after ``trials_completed`` trials."""
        if trials_completed < 0:
            raise ValueError(f"trials_completed must be >= 0, got {trials_completed}")
        if self.schedule == "constant":
            return self.initial
        if self.schedule == "linear":
            eps = self.initial - self.decay * trials_completed
        else:
            eps = self.initial * math.exp(trials_completed * math.log1p(-self.decay)) if self.decay < 1 else 0.0
        return max(self.floor, eps)


# A mask with at most this many entries (a single decision) is checked on a host list: one
# read instead of three ops and a sync.
_SMALL = 64


def check_action_mask(mask: torch.Tensor | None, shape: torch.Size, name: str = "action_mask") -> torch.Tensor | None:
    """Check a feasibility mask matches ``shape`` and leaves at least one action everywhere."""
    if mask is None:
        return None
    if not isinstance(mask, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor of bools (one per action), got {type(mask).__name__}")
    if mask.shape != shape:
        raise ValueError(f"{name} has shape {tuple(mask.shape)}, expected {tuple(shape)} (one bool per action)")
    if mask.dtype != torch.bool:
        mask = as_bool_flags(name, mask)  # 0.5 or NaN is an error, not True
    if mask.numel() <= _SMALL and all(any(row) for row in mask.reshape(-1, mask.shape[-1]).tolist()):
        return mask
    empty = ~mask.any(-1)
    if bool(empty.any()):
        idx = tuple(int(i) for i in empty.nonzero()[0])
        raise ValueError(f"{name} at index {idx} marks every action infeasible; at least one action must be allowed")
    return mask


def masked_argmax(
    values: torch.Tensor, mask: torch.Tensor | None = None, generator: torch.Generator | None = None,
    tie_break: TieBreak = "random",
) -> torch.Tensor:
    """Argmax over the last dim among feasible entries; ties uniformly at random, or the
    lowest index with ``tie_break="index"`` (the keys are drawn either way, so the random
    stream does not depend on the tie-break rule).

    Args:
        values: the values ``[..., A]``; the argmax runs over the last dim.
        mask: the feasible entries, bool ``[..., A]`` (None: all feasible).
        generator: the generator of the tie-breaking keys (None: torch's default one).
        tie_break: ``"random"`` (uniform among the maxima) or ``"index"`` (the lowest).

    Returns:
        The chosen index per row, int64 ``[...]``.

    Examples:
        >>> import torch
        >>> from torchrl_falcon import masked_argmax
        >>> values = torch.tensor([[0.1, 0.9, 0.9], [0.5, 0.2, 0.7]])
        >>> mask = torch.tensor([[True, True, True], [True, True, False]])
        >>> masked_argmax(values, mask, tie_break="index")  # row 1: 0.7 is infeasible
        tensor([1, 0])
    """
    if mask is not None:
        values = values.masked_fill(~mask, float("-inf"))
    is_max = values == values.max(-1, keepdim=True).values
    if mask is not None:
        is_max &= mask
    keys = torch.rand(values.shape, generator=generator).to(values.device)
    if tie_break == "index":
        return is_max.to(torch.int8).argmax(-1)  # first maximal feasible index
    return keys.masked_fill(~is_max, -1.0).argmax(-1)


def random_action(
    shape: torch.Size, n_actions: int, mask: torch.Tensor | None, generator: torch.Generator | None, device: torch.device
) -> torch.Tensor:
    """Uniform random feasible action of the given batch shape."""
    keys = torch.rand((*shape, n_actions), generator=generator).to(device)
    if mask is not None:
        keys = keys.masked_fill(~mask, -1.0)
    return keys.argmax(-1)


def epsilon_greedy(
    values: torch.Tensor,
    epsilon: float | torch.Tensor,
    mask: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    *,
    mask_checked: bool = False,
    tie_break: TieBreak = "random",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Epsilon-greedy over the last dim (paper 3.1): returns ``(action, explored)``.

    With probability ``epsilon`` a uniformly random feasible action, else the greedy one; so
    the greedy action has total probability 1 - eps + eps/|A(s)|, as in the paper.
    ``mask_checked=True``: the caller already ran :func:`check_action_mask` on ``mask``.
    ``tie_break``: greedy ties uniformly at random (default) or the lowest action index
    (deterministic; the same random draws are made either way).

    Args:
        values: the action values ``[..., A]`` (e.g. Q(s, .)).
        epsilon: the exploration probability in [0, 1]: a number, or a tensor that
            broadcasts to the batch ``[...]`` (e.g. one value per network).
        mask: the feasible actions, bool ``[..., A]`` (None: all feasible); every row must
            leave one.
        generator: the generator of the random draws (None: torch's default one).
        mask_checked: skip the mask check (the caller ran it).
        tie_break: ``"random"`` or ``"index"``.

    Returns:
        ``(action, explored)``: int64 ``[...]`` actions and bool ``[...]``, True where the
        action was drawn at random.

    Raises:
        ValueError: ``epsilon`` outside [0, 1] or not broadcasting to the batch, or a bad
            mask (wrong shape, a row with no feasible action).

    Examples:
        >>> import torch
        >>> from torchrl_falcon import epsilon_greedy
        >>> q = torch.tensor([[0.2, 0.8, 0.5], [0.9, 0.1, 0.3]])
        >>> epsilon_greedy(q, 0.0)  # greedy
        (tensor([1, 0]), tensor([False, False]))
        >>> mask = torch.tensor([[True, False, True], [False, True, True]])
        >>> action, explored = epsilon_greedy(q, 1.0, mask, torch.Generator().manual_seed(0))
        >>> explored, bool(mask.gather(1, action[:, None]).all())  # random, but feasible
        (tensor([True, True]), True)
    """
    eps = check_epsilon(epsilon)
    batch = values.shape[:-1]
    if eps.numel() == 1:
        eps = eps.reshape(())  # one value, in any layout: it must not change the action's shape
    if not broadcasts_to(eps.shape, batch):
        raise ValueError(
            f"epsilon has shape {tuple(eps.shape)}, which does not broadcast to the batch shape {tuple(batch)}; "
            "pass a float, or a tensor laid out like the query's batch (e.g. one value per network)"
        )
    if not mask_checked:
        mask = check_action_mask(mask, values.shape)
    greedy = masked_argmax(values, mask, generator, tie_break)
    explore = torch.rand(batch, generator=generator).to(values.device) < eps.to(values.device)
    if not bool(explore.any()):
        return greedy, explore
    rand = random_action(batch, values.shape[-1], mask, generator, values.device)
    return torch.where(explore, rand, greedy), explore
