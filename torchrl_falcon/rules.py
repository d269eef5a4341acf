"""The TD rules of TD-FALCON (paper section 3, eqs. 6-8) as objects in one registry.

A rule is a :class:`TDRule`: what it needs from the transition (the next action a'? the
policy's exploration rate at s'?), its next-state value V(s') from Q(s', .), and its target:

* TD error (eq. 7): ``TD_err = r + gamma V(s') - Q(s, a)`` (no bootstrap where s' is terminal);
* delta Q = alpha TD_err (eq. 6), or the bounded form alpha TD_err (1 - Q) (eq. 8, Q
  normalized to [0, 1] by ``q_range``); Q_new = Q + delta Q.

The registry :data:`RULES` maps ``TDFalconConfig.td_rule`` names to rules; :func:`get_rule`
looks one up (a ``ValueError`` names the valid ones). Registered here:

========================  =====================================================  =========
name                      V(s')                                                  bound
========================  =====================================================  =========
``q_learning``            max over feasible a' of Q(s', a') (eq. 7)               none
``sarsa``                 Q(s', a') of the next action taken                      none
``bounded_q``             as ``q_learning``                                       eq. 8
``bounded_sarsa``         as ``sarsa``                                            eq. 8
``expected_sarsa``        sum_a' pi(a' | s') Q(s', a'), pi the epsilon-greedy     none
                          policy over the feasible actions
========================  =====================================================  =========

The torch path (``TDFalcon.update_torch``, ``td_target``, ``ValuePropagation``) computes
every rule through these objects. The numba kernels implement a fixed set of rules
(``kernels.IMPLEMENTED_RULES``, by name); a module whose rule is not in it runs the torch
path, with a one-time warning naming the rule (``kernels.unsupported_reason``). Adding a
rule is a class here and one :func:`register` call (docs/extending.md).
"""

from __future__ import annotations

import difflib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any, overload

import torch

__all__ = ["RULES", "RULE_NAMES", "ExpectedSarsa", "QLearning", "Sarsa", "TDRule", "get_rule", "register"]


@dataclass(frozen=True)
class TDRule:
    """A TD rule: its requirements, its next-state value and its target (eqs. 6-8).

    Attributes:
        name: the ``TDFalconConfig.td_rule`` name it is registered under.
        help: one line for messages and docs.
        bounded: eq. (8): delta Q = alpha TD_err (1 - Q), so Q stays in [0, 1] (normalized).
        needs_next_action: V(s') reads the next action a' actually taken (the update needs
            ``next_action``; the collector must choose a' before learning).
        needs_policy: V(s') reads the acting policy's exploration rate at s' (the update
            needs ``next_epsilon``).

    Examples:
        >>> import torch
        >>> from torchrl_falcon.rules import get_rule
        >>> rule = get_rule("bounded_q")
        >>> v = rule.next_value(torch.tensor([[0.2, 0.6, 0.9]]), mask=torch.tensor([[True, True, False]]))
        >>> v  # the max over the feasible actions
        tensor([0.6000])
        >>> q_new, td_error = rule.target(torch.tensor([0.5]), torch.tensor([0.0]), v, torch.tensor([False]),
        ...                               discount=0.9, td_alpha=0.5)
        >>> td_error, q_new  # 0 + 0.9 * 0.6 - 0.5; 0.5 + 0.5 * 0.04 * (1 - 0.5) (eq. 8)
        (tensor([0.0400]), tensor([0.5100]))
    """

    name: str
    help: str = ""
    bounded: bool = False
    needs_next_action: bool = False
    needs_policy: bool = False

    def next_value(
        self,
        q_next: torch.Tensor,
        *,
        mask: torch.Tensor | None = None,
        next_action: torch.Tensor | None = None,
        epsilon: float | torch.Tensor | None = None,
    ) -> torch.Tensor:
        """V(s') from ``q_next`` = Q(s', .) ``[..., A]``: ``[...]``.

        Args:
            q_next: Q(s', a') for every action, ``[..., A]``.
            mask: the feasible actions at s', bool ``[..., A]`` (None: all).
            next_action: a', int ``[...]`` (rules with ``needs_next_action``).
            epsilon: the policy's exploration rate at s', a number or a tensor ``[...]``
                (rules with ``needs_policy``).
        """
        raise NotImplementedError(f"TD rule {self.name!r} defines no next_value")

    def target(
        self,
        q: torch.Tensor,
        reward: torch.Tensor,
        next_value: torch.Tensor,
        terminated: torch.Tensor,
        *,
        discount: float,
        td_alpha: float,
        q_lo: float = 0.0,
        q_inv: float = 1.0,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(q_new, td_error)`` from eqs. (6)-(8), in raw (``q_range``) units, not clipped.

        ``next_value`` is ignored where ``terminated`` (a terminal bootstrap is a raw 0);
        eq. (8)'s factor ``1 - Q`` uses the normalized ``(Q - q_lo) * q_inv``.
        """
        bootstrap = torch.where(terminated.bool(), torch.zeros_like(next_value), discount * next_value)
        td_error = reward + bootstrap - q  # eq. (7)
        delta = td_alpha * td_error  # eq. (6)
        if self.bounded:
            qn = (q - q_lo) * q_inv if (q_lo != 0.0 or q_inv != 1.0) else q
            delta = delta * (1.0 - qn)  # eq. (8)
        return q + delta, td_error


@dataclass(frozen=True)
class QLearning(TDRule):
    """V(s') = max over the feasible a' of Q(s', a') (eq. 7); a row with no feasible action is -inf."""

    def next_value(
        self,
        q_next: torch.Tensor,
        *,
        mask: torch.Tensor | None = None,
        next_action: torch.Tensor | None = None,
        epsilon: float | torch.Tensor | None = None,
    ) -> torch.Tensor:
        if mask is not None:
            q_next = q_next.masked_fill(~mask, float("-inf"))
        return q_next.amax(-1)


@dataclass(frozen=True)
class Sarsa(TDRule):
    """V(s') = Q(s', a') of the next action a' actually taken (on-policy)."""

    needs_next_action: bool = True

    def next_value(
        self,
        q_next: torch.Tensor,
        *,
        mask: torch.Tensor | None = None,
        next_action: torch.Tensor | None = None,
        epsilon: float | torch.Tensor | None = None,
    ) -> torch.Tensor:
        if next_action is None:
            raise ValueError(f"td_rule={self.name!r} needs next_action (the action taken in s')")
        return q_next.gather(-1, next_action.unsqueeze(-1)).squeeze(-1)


@dataclass(frozen=True)
class ExpectedSarsa(TDRule):
    """V(s') = sum_a' pi(a' | s') Q(s', a'), pi the epsilon-greedy policy that acts at s'.

    Over the feasible actions F (the mask at s'; all without one) with greedy set
    G = argmax_F Q(s', .): pi(a) = (1 - eps) 1[a in G] / |G| + eps / |F| for a in F, 0 outside
    F: exactly the distribution of ``epsilon_greedy`` (a random action is uniform over F;
    greedy ties are split evenly, and with ``tie_break="index"`` all greedy mass on one of the
    tied actions gives the same V). A row with no feasible action has V = 0.

    Attributes:
        name: the ``td_rule`` name (``expected_sarsa``).
        help: one line for messages and docs.
        bounded: eq. (8)'s bound (not registered bounded).
        needs_next_action: False: the expectation replaces the next action.
        needs_policy: True: the update needs the policy's ``next_epsilon``.

    Examples:
        >>> import torch
        >>> from torchrl_falcon.rules import get_rule
        >>> rule = get_rule("expected_sarsa")
        >>> q = torch.tensor([[0.8, 0.8, 0.2, 0.5]])
        >>> mask = torch.tensor([[True, True, True, False]])
        >>> rule.policy_probs(q, mask, 0.4)  # 0.6 / 2 + 0.4 / 3 on the tied greedy pair
        tensor([[0.4333, 0.4333, 0.1333, 0.0000]])
        >>> rule.next_value(q, mask=mask, epsilon=0.4)
        tensor([0.7200])
    """

    needs_policy: bool = True

    def policy_probs(self, q_next: torch.Tensor, mask: torch.Tensor | None, epsilon: float | torch.Tensor) -> torch.Tensor:
        """pi(. | s') ``[..., A]`` of the epsilon-greedy policy (rows sum to 1, or 0 with no feasible action)."""
        feasible = torch.ones_like(q_next, dtype=torch.bool) if mask is None else mask
        qm = q_next.masked_fill(~feasible, float("-inf"))
        greedy = feasible & (qm == qm.amax(-1, keepdim=True))
        dt = q_next.dtype
        n_feasible = feasible.sum(-1, keepdim=True).clamp_min(1).to(dt)
        n_greedy = greedy.sum(-1, keepdim=True).clamp_min(1).to(dt)
        eps = torch.as_tensor(epsilon, dtype=dt, device=q_next.device)
        if eps.dim() > 0:
            eps = eps.reshape(*q_next.shape[:-1], 1)  # one rate per row
        return (1.0 - eps) * greedy.to(dt) / n_greedy + eps * feasible.to(dt) / n_feasible

    def next_value(
        self,
        q_next: torch.Tensor,
        *,
        mask: torch.Tensor | None = None,
        next_action: torch.Tensor | None = None,
        epsilon: float | torch.Tensor | None = None,
    ) -> torch.Tensor:
        if epsilon is None:
            raise ValueError(
                f"td_rule={self.name!r} needs next_epsilon (the exploration rate of the policy acting at s')"
            )
        probs = self.policy_probs(q_next, mask, epsilon)
        return (probs * q_next).sum(-1)


# ============================================================================ the registry
RULES: dict[str, TDRule] = {}
"""name -> the registered :class:`TDRule` (:func:`register` adds one, :func:`get_rule` looks one up)."""


class _RuleNames(Sequence[str]):
    """A live view of the registered names (the ``td_rule`` config field's choices): a rule
    registered later is a valid choice at once."""

    @overload
    def __getitem__(self, i: int) -> str: ...
    @overload
    def __getitem__(self, i: slice) -> Sequence[str]: ...
    def __getitem__(self, i: Any) -> Any:
        return list(RULES)[i]

    def __len__(self) -> int:
        return len(RULES)

    def __iter__(self) -> Iterator[str]:
        return iter(list(RULES))

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and name in RULES

    def __repr__(self) -> str:
        return repr(tuple(RULES))


#: The registered rule names, in registration order (a live view of :data:`RULES`).
RULE_NAMES: Sequence[str] = _RuleNames()


def register(rule: TDRule) -> TDRule:
    """Add ``rule`` to :data:`RULES` under ``rule.name``; returns it. A taken name is a ``ValueError``.

    Args:
        rule: the rule instance; its ``name`` becomes a valid ``TDFalconConfig.td_rule`` value.

    Returns:
        ``rule``.

    Raises:
        TypeError: ``rule`` is not a :class:`TDRule`.
        ValueError: the name is taken, or not an identifier.

    Examples:
        >>> from torchrl_falcon.rules import RULES, QLearning, register
        >>> rule = register(QLearning("greedy_q", help="Q-learning, registered a second time"))
        >>> "greedy_q" in RULES, rule.bounded
        (True, False)
        >>> register(QLearning("greedy_q"))
        Traceback (most recent call last):
            ...
        ValueError: a TD rule named 'greedy_q' is registered already (...)
        >>> del RULES["greedy_q"]  # (the example leaves the registry as it found it)
    """
    if not isinstance(rule, TDRule):
        raise TypeError(f"register takes a TDRule instance, got {type(rule).__name__}")
    if not rule.name.isidentifier():
        raise ValueError(f"a TD rule's name must be an identifier (a config value), got {rule.name!r}")
    if rule.name in RULES:
        raise ValueError(f"a TD rule named {rule.name!r} is registered already ({RULES[rule.name]!r})")
    RULES[rule.name] = rule
    return rule


def get_rule(name: str) -> TDRule:
    """The registered rule ``name``; an unknown name is a ``ValueError`` naming the valid ones.

    Args:
        name: a ``TDFalconConfig.td_rule`` value.

    Returns:
        The :class:`TDRule` registered under ``name``.

    Examples:
        >>> from torchrl_falcon.rules import get_rule
        >>> rule = get_rule("bounded_sarsa")
        >>> rule.bounded, rule.needs_next_action, rule.needs_policy
        (True, True, False)
        >>> get_rule("expected_sarso")
        Traceback (most recent call last):
            ...
        ValueError: td_rule must be one of 'q_learning', 'sarsa', 'bounded_q', 'bounded_sarsa', 'expected_sarsa'; got 'expected_sarso' (did you mean 'expected_sarsa'?)
    """
    rule = RULES.get(name) if isinstance(name, str) else None
    if rule is not None:
        return rule
    msg = f"td_rule must be one of {', '.join(repr(n) for n in RULES)}; got {name!r}"
    if isinstance(name, str):
        close = difflib.get_close_matches(name, list(RULES), n=1, cutoff=0.6)
        if close:
            msg += f" (did you mean {close[0]!r}?)"
    raise ValueError(msg)


register(QLearning("q_learning", help="eq. 7: r + gamma max_a' Q(s', a') over the feasible a'"))
register(Sarsa("sarsa", help="r + gamma Q(s', a'), a' the next action taken"))
register(QLearning("bounded_q", help="eq. 7 with eq. 8's bound: delta Q = alpha TD_err (1 - Q)", bounded=True))
register(Sarsa("bounded_sarsa", help="SARSA with eq. 8's bound", bounded=True))
register(ExpectedSarsa("expected_sarsa", help="r + gamma sum_a' pi(a'|s') Q(s', a'), pi the epsilon-greedy policy at s'"))
