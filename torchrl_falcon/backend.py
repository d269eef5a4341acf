"""The backend seam of :class:`~torchrl_falcon.td_falcon.TDFalcon`.

``TDFalcon.act``, ``q_values`` and ``update`` are served by a *backend*: an object with
the three methods of :class:`FalconBackend`. Two exist:

* :class:`TorchBackend`: the eager torch path (``TDFalcon.act_torch`` / ``q_values_torch``
  / ``update_torch``, built on :class:`~torchrl_falcon.fusion_art.FusionART`'s public
  methods); device-agnostic, and the one that raises the precise error for bad input;
* ``kernels.NumbaBackend``: fused numba CPU kernels, one compiled call per ``act`` and per
  ``update``, bitwise equal to the torch path where torch's summation order is reproduced.

A backend that cannot serve a particular call (another device, a batch shape it does not
take, bad input it detects) returns ``None`` and the torch backend serves it: one set of
rules for both. ``TDFalcon.update_and_act`` (an update, then the act at the state it
reached) is offered to the numba backend's ``update_and_act`` as one call; anything it does
not take is the two calls above, each served as usual. The numba backend is built from a
:class:`FalconSpec` (plain, frozen numbers: widths, parameters, masks) and the module's
public node buffers, never from private attributes; one :class:`Transition` carries an
update's arguments to either.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import torch

from torchrl_falcon.rules import TDRule, get_rule

if TYPE_CHECKING:
    from torchrl_falcon.td_falcon import TDFalcon, TDUpdate


@dataclass(frozen=True)
class FalconSpec:
    """Everything a backend needs to know about one TDFalcon, fixed at construction.

    Made once by ``TDFalcon.__init__`` from its (frozen) config and its FusionART. Channel
    tuples run over the FusionART channels: the state groups, then the action, then the
    reward.
    """

    state_dim: int
    n_actions: int
    n_networks: int
    state_groups: tuple[int, ...]
    widths: tuple[int, ...]  # encoded width per channel
    offsets: tuple[int, ...]  # start of each channel in a node template, then the total width
    complement_masks: tuple[tuple[bool, ...], ...]  # per channel, per raw dim: complement-coded?
    alpha: tuple[float, ...]  # eq. (1)
    beta: tuple[float, ...]  # eq. (5); the "mean" reward channel's: the floor of its step
    gamma: tuple[float, ...]  # eq. (1)
    rho: tuple[float, ...]  # eq. (4)
    learning: tuple[str, ...]  # per channel: "fuzzy_and" (eq. 5), "average" or "mean"
    tie_break: str
    match_tracking: bool
    match_tracking_eps: float
    exact_overwrite: bool  # state_overwrite (issue 15)
    max_nodes: int | None
    capacity_policy: str
    td_rule: str  # a name in torchrl_falcon.rules.RULES (the spec stays plain data: ``rule`` looks it up)
    td_alpha: float  # eq. (6)
    discount: float  # eq. (7)
    initial_q: float
    q_range: tuple[float, float]
    q_readout: str
    predict_vigilance: str
    failure_target: str
    success_target: str
    success_threshold: float
    action_selection: str  # "per_action" or "direct_access"
    action_complemented: bool
    action_norm: float  # |e_a| of an encoded one-hot action

    @property
    def n_channels(self) -> int:
        return len(self.widths)

    @property
    def action_channel(self) -> int:
        return len(self.state_groups)

    @property
    def reward_channel(self) -> int:
        return len(self.state_groups) + 1

    @property
    def total_width(self) -> int:
        return self.offsets[-1]

    @property
    def q_scaled(self) -> bool:
        return self.q_range != (0.0, 1.0)

    @property
    def q_scale(self) -> float:
        return self.q_range[1] - self.q_range[0]

    @property
    def rule(self) -> TDRule:
        """The TD rule object of ``td_rule`` (:func:`torchrl_falcon.rules.get_rule`)."""
        return get_rule(self.td_rule)


@dataclass(slots=True)
class Transition:
    """One update's inputs, per network (``TDFalcon.update``'s arguments, in its order).

    ``state``/``next_state`` ``[N, state_dim]``; ``action``/``reward``/``terminated``
    ``[N]``; ``next_action_mask`` ``[N, n_actions]``; ``next_action`` ``[N]`` (SARSA);
    ``active`` ``[N]`` bool; ``q_values`` ``[N, n_actions]``: Q(s, .) as computed when
    acting; ``next_epsilon``: the policy's exploration rate at s' (a number or ``[N]``; the
    rules with ``needs_policy``). Built as given; ``TDFalcon.check_transition`` validates it (the torch backend
    does so before learning; the numba kernels check the values themselves and hand bad
    input to the torch backend, which raises).
    """

    state: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_state: torch.Tensor
    terminated: torch.Tensor
    next_action_mask: torch.Tensor | None = None
    next_action: torch.Tensor | None = None
    active: torch.Tensor | None = None
    q_values: torch.Tensor | None = None
    next_epsilon: float | torch.Tensor | None = None


class FalconBackend(Protocol):
    """What serves ``TDFalcon.act`` / ``q_values`` / ``update``; ``None``: not this call."""

    name: str

    def act(self, state: torch.Tensor, epsilon: Any, action_mask: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Epsilon-greedy actions and Q(s, .) (eqs. 1-3, section 3.1)."""
        ...

    def q_values(self, state: torch.Tensor) -> torch.Tensor | None:
        """Q(s, a) for every action (eqs. 1-3)."""
        ...

    def update(self, tr: Transition) -> TDUpdate | None:
        """TD target (eqs. 6-8) and learning (eqs. 1, 2, 4, 5)."""
        ...


class TorchBackend:
    """The eager torch path: serves every call (any device), raises for bad input."""

    name = "torch"

    def __init__(self, falcon: TDFalcon) -> None:
        self.falcon = falcon

    def act(self, state: torch.Tensor, epsilon: Any, action_mask: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        return self.falcon.act_torch(state, epsilon, action_mask)

    def q_values(self, state: torch.Tensor) -> torch.Tensor:
        return self.falcon.q_values_torch(state)

    def update(self, tr: Transition) -> TDUpdate:
        return self.falcon.update_torch(tr)
