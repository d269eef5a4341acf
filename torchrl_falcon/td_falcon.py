"""TD-FALCON: FALCON learning Q(s, a) by temporal differences (paper section 3).

Three channels on a :class:`~torchrl_falcon.fusion_art.FusionART`: state S, action A
(one-hot), reward R = (r, 1 - r). The sense-act-learn cycle of the paper's Table 1:

1. Q(s, a) for every action: present (S, one-hot a, N) and read the winner's reward
   template (eqs. 1-3). The uncommitted node's Q is ``initial_q`` (paper: 0).
2. Pick an action: (decayed) epsilon-greedy over feasible actions (3.1).
3. After the step: TD error (eq. 7, or SARSA), delta Q = alpha * TD_err (eq. 6), bounded
   form delta Q = alpha * TD_err * (1 - Q) (eq. 8); Q_new = Q + delta Q.
4. Learn (S, A, (Q_new, 1 - Q_new)) (eqs. 1, 2, 4, 5).

Option beyond the paper (Tan 2007, "direct code access"): select the action with one
resonance search on (S, all-ones A, R = (1, 0)) and read the action from the winner.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import torch
from torch import nn

from torchrl_falcon.backend import FalconSpec, TorchBackend, Transition
from torchrl_falcon.exploration import (
    check_action_mask,
    epsilon_greedy,
    masked_argmax,
    random_action,
)
from torchrl_falcon.fusion_art import (
    REFUSALS,
    FusionART,
    LearnResult,
    channel_match,
    choice_term,
    keyed,
    readout,
)
from torchrl_falcon.rules import RULE_NAMES, TDRule, get_rule
from torchrl_falcon.validation import (
    MAX_NETWORKS,
    MAX_WIDTH,
    NETWORKS_WHY,
    WIDTH_WHY,
    as_bool_flags,
    as_int,
    broadcasts_to,
    check_epsilon,
    check_float_dtype,
    check_int,
    check_interval_tensor,
    check_seed,
    check_unit_tensor,
    laid_out,
)

if TYPE_CHECKING:
    from torchrl_falcon.cycle import FalconCycle

STATE, ACTION, REWARD = 0, 1, 2  # indices into TDFalconConfig's (state, action, reward) tuples
_Q_RANGE_FIX = "set falcon.q_range=[lo, hi] to cover your rewards/returns"
_FALLBACK_WARNED: set[str] = set()  # configurations the numba kernels cannot serve, warned about once
#: Largest ``n_actions`` (a ValueError names it): the action channel is one-hot, so each node
#: stores ``n_actions`` values, and ``act`` scores every action.
MAX_ACTIONS = 2**16


@dataclass
class TDFalconConfig:
    """TD-FALCON parameters; defaults are the paper's minefield values (section 4.1).

    Channel order in the 3-tuples: (state, action, reward). Construction validates every
    field (a ``ValueError`` names it), and the config is frozen once built (make a changed
    copy with ``dataclasses.replace``). ``docs/training.md`` lists the same fields as the
    trainer's ``falcon`` section.

    Args:
        alpha: choice parameters alpha > 0 (eq. 1).
        beta: learning rates in [0, 1] (eq. 5).
        gamma: contribution parameters in [0, 1] (eq. 1), summing to 1.
        rho: vigilance parameters in [0, 1] (eq. 4).
        state_complement: complement-code the state (s, 1 - s).
        action_complement: complement-code the one-hot action.
        td_rule: a name in :data:`torchrl_falcon.rules.RULES`: ``"q_learning"`` (eq. 7),
            ``"sarsa"``, ``"bounded_q"``, ``"bounded_sarsa"`` (eq. 8) or ``"expected_sarsa"``.
        td_alpha: the TD learning rate in [0, 1] (eq. 6).
        discount: the discount gamma in [0, 1] (eq. 7).
        initial_q: Q of the uncommitted node, in ``q_range`` units (paper: 0).
        q_range: ``(lo, hi)``, the units of rewards, Q values, ``initial_q`` and TD targets
            (beyond the paper; default the paper's [0, 1]); the reward field stores
            (Q - lo) / (hi - lo).
        q_readout: Q from the reward template: ``"lower"`` (w_r, the paper) or
            ``"midpoint"`` (the box midpoint).
        reward_learning: reward template learning: ``"fuzzy_and"`` (eq. 5, the paper),
            ``"overwrite"`` ((1 - beta_r) w + beta_r (Q, 1 - Q)) or ``"mean"`` (the running
            mean of the TD targets the node learned; beyond the paper).
        reward_lr: ``reward_learning="mean"`` only: the floor of the step 1 / n_j in [0, 1]
            (0: the exact mean).
        predict_vigilance: when predicting Q, nodes failing these channels' vigilance do
            not compete: ``"none"`` (the paper), ``"action"`` or ``"state_action"``.
        failure_target: a terminal transition whose reward is below its TD target learns
            the eqs. 6-8 target (``"td"``, the paper) or the reward itself (``"reward"``).
        success_target: a terminal transition whose reward is at least
            ``success_threshold`` learns the TD target (``"td"``) or the reward (``"reward"``).
        success_threshold: the reward from which a terminal transition is a success
            (``q_range`` units; None: ``q_range``'s hi).
        state_overwrite: in the learning search, overwrite (instead of reset) a node whose
            state match is exactly 1 but that fails another channel's vigilance (beyond the
            paper, issue 15).
        match_tracking: raise the state vigilance on a reset (off in the paper).
        match_tracking_eps: how far above the match the raised vigilance goes.
        state_groups: split the state into consecutive channels of these sizes, each with
            its own vigilance (beyond the paper; None: one state channel).
        state_rho: the vigilance of each state group (None: ``rho[0]`` for each).
        action_selection: ``"per_action"`` (epsilon-greedy over Q(s, .)) or
            ``"direct_access"`` (the action read from one resonance search).
        tie_break: greedy and node ties: ``"random"`` or ``"index"`` (the lowest).
        initial_capacity: nodes preallocated per network (the buffer doubles when full).
        max_nodes: a cap on the committed nodes per network (None: no cap).
        capacity_policy: at ``max_nodes``: ``"error"`` (raise :class:`CapacityError`) or
            ``"freeze"`` (commit nothing more).
        backend: ``"auto"``, ``"torch"`` or ``"numba"`` (fused CPU kernels); ``"auto"`` is
            numba when it imports, on CPU float32/float64, else torch.

    Raises:
        ValueError: a field out of its range or choices (the message names it).

    Examples:
        >>> import dataclasses
        >>> from torchrl_falcon import TDFalconConfig
        >>> cfg = TDFalconConfig(td_rule="q_learning", discount=0.9)
        >>> cfg.rho, cfg.td_rule, cfg.discount  # rho: the paper's minefield values
        ((0.5, 0.2, 0.5), 'q_learning', 0.9)
        >>> dataclasses.replace(cfg, td_alpha=0.2).td_alpha  # a changed copy
        0.2
        >>> TDFalconConfig(gamma=(0.5, 0.6, 0.0))
        Traceback (most recent call last):
            ...
        ValueError: gamma must sum to 1, got [0.5, 0.6, 0.0] (sum 1.1)
    """

    alpha: tuple[float, float, float] = field(
        default=(0.001, 0.001, 0.001), metadata={"range": (0.0, None), "exclusive_low": True, "help": "choice alpha (eq. 1)"}
    )
    beta: tuple[float, float, float] = field(default=(1.0, 1.0, 1.0), metadata={"range": (0.0, 1.0), "help": "learning rate (eq. 5)"})
    gamma: tuple[float, float, float] = field(default=(0.5, 0.5, 0.0), metadata={"range": (0.0, 1.0), "help": "contribution (eq. 1), sums to 1"})
    rho: tuple[float, float, float] = field(default=(0.5, 0.2, 0.5), metadata={"range": (0.0, 1.0), "help": "vigilance (eq. 4)"})
    state_complement: bool = field(default=True, metadata={"help": "complement-code the state (s, 1 - s)"})
    action_complement: bool = field(default=False, metadata={"help": "complement-code the one-hot action"})
    td_rule: str = field(
        default="bounded_q",
        metadata={
            "choices": RULE_NAMES,  # the registry's names (a live view: torchrl_falcon/rules.py)
            "help": "eq. 7 (q_learning), SARSA, eq. 8 (bounded_*), expected_sarsa (the epsilon-greedy policy's expected "
            "Q(s', .)); torchrl_falcon/rules.py",
        },
    )
    td_alpha: float = field(default=0.5, metadata={"range": (0.0, 1.0), "help": "TD learning rate (eq. 6)"})
    discount: float = field(default=0.95, metadata={"range": (0.0, 1.0), "help": "discount gamma (eq. 7)"})
    initial_q: float = field(default=0.0, metadata={"help": "Q of the uncommitted node, in q_range units (paper: 0)"})
    q_range: tuple[float, float] = field(
        default=(0.0, 1.0),
        metadata={
            "help": "[lo, hi]: the units of rewards, Q values, initial_q and TD targets (beyond the paper; default the paper's "
            "[0, 1]). The reward field stores (Q - lo) / (hi - lo); eq. (7) is computed in these raw units (a terminal "
            "bootstrap is a raw 0) and eq. (8)'s (1 - Q) factor uses the normalized Q"
        },
    )
    q_readout: Literal["lower", "midpoint"] = field(
        default="lower", metadata={"help": "Q from the reward template (w_r, w_rbar): w_r (paper), or the box midpoint"}
    )
    reward_learning: Literal["fuzzy_and", "overwrite", "mean"] = field(
        default="fuzzy_and",
        metadata={
            "help": "reward template learning: eq. 5 (paper); overwrite: (1-beta_r) w + beta_r (Q, 1-Q); mean: the running "
            "mean of the TD targets the node learned, w <- w + max(1/n_j, reward_lr) ((Q, 1-Q) - w), n_j its presentation "
            "count (averages stochastic outcomes; beyond the paper)"
        },
    )
    reward_lr: float = field(
        default=0.0,
        metadata={
            "range": (0.0, 1.0),
            "help": "reward_learning=mean only: floor of the step 1/n_j (0: the exact mean; e.g. 0.05: the mean, then a "
            "constant rate, so a node keeps following targets that change as the values downstream are learned)",
        },
    )
    predict_vigilance: Literal["none", "action", "state_action"] = field(
        default="none",
        metadata={"help": "when predicting Q, nodes failing these channels' vigilance do not compete (beyond the paper)"},
    )
    failure_target: Literal["td", "reward"] = field(
        default="td",
        metadata={
            "help": "a terminal transition whose reward is below its TD target (a mine, a collision): "
            "learn the eqs. 6-8 target (paper), or the reward itself, Q_new = r (beyond the paper, docs/results.md section 4)"
        },
    )
    success_target: Literal["td", "reward"] = field(
        default="td",
        metadata={
            "help": "a terminal transition whose reward is >= success_threshold (a success): learn the eqs. 6-8 target "
            "(paper), or the reward itself, Q_new = r (beyond the paper; mirrors failure_target, issue 15)"
        },
    )
    success_threshold: float | None = field(
        default=None, metadata={"help": "success_target=reward: the reward (q_range units) from which a terminal transition is a success; null: q_range's hi"}
    )
    state_overwrite: bool = field(
        default=False,
        metadata={
            "help": "learning search: a node whose state match is exactly 1 but that fails another channel's vigilance "
            "(another action's or reward's node for this very state) is overwritten whole with the current state, "
            "action and reward instead of being reset (beyond the paper, issue 15); with match_tracking the nodes reset "
            "before it raise the state vigilance as usual"
        },
    )
    match_tracking: bool = field(default=False, metadata={"help": "raise state vigilance on reset (off in the paper)"})
    match_tracking_eps: float = field(default=0.001, metadata={"range": (0.0, 1.0)})
    state_groups: list[int] | None = field(
        default=None,
        metadata={"range": (1, None), "help": "split the state into consecutive channels of these sizes, each with its own vigilance (beyond the paper); null: one state channel"},
    )
    state_rho: list[float] | None = field(
        default=None, metadata={"range": (0.0, 1.0), "help": "vigilance per state group (null: rho[0] for each)"}
    )
    action_selection: Literal["per_action", "direct_access"] = "per_action"
    tie_break: Literal["random", "index"] = "random"
    initial_capacity: int = field(default=64, metadata={"range": (1, None)})
    max_nodes: int | None = field(default=None, metadata={"range": (1, None)})
    capacity_policy: Literal["error", "freeze"] = "error"
    backend: Literal["auto", "torch", "numba"] = field(
        default="auto",
        metadata={
            "help": "CPU compute backend: numba = fused kernels, one call per act/update (torchrl_falcon/kernels.py), torch = eager ops; "
            "auto = numba when importable, on CPU float32/float64, else torch. Same decisions with tie_break=index"
        },
    )

    def __post_init__(self) -> None:
        for name in ("alpha", "beta", "gamma", "rho"):
            value = getattr(self, name)
            if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 3:
                raise ValueError(f"{name} must be 3 numbers (state, action, reward), got {value!r}")
            if any(isinstance(v, bool) or not isinstance(v, numbers.Real) for v in value):
                raise ValueError(f"{name} must be 3 numbers (state, action, reward), got {value!r}")
        self.alpha, self.beta, self.gamma, self.rho = (tuple(float(v) for v in t) for t in (self.alpha, self.beta, self.gamma, self.rho))
        # Integers stay integers (initial_capacity=1.5 is an error, not 1), as the YAML path's schema has them.
        self.initial_capacity = check_int("initial_capacity", self.initial_capacity, 1)
        if self.max_nodes is not None:
            self.max_nodes = check_int("max_nodes", self.max_nodes, 1)
        if self.state_groups is not None:
            if isinstance(self.state_groups, (str, bytes)) or not hasattr(self.state_groups, "__iter__"):
                raise ValueError(f"state_groups must be a list of positive sizes, got {self.state_groups!r}")
            self.state_groups = [check_int(f"state_groups[{i}]", g, 1) for i, g in enumerate(self.state_groups)]
        for name in ("td_alpha", "discount", "match_tracking_eps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ValueError(f"{name} must be a number, got {value!r}")
            object.__setattr__(self, name, float(value))
        for name in ("state_complement", "action_complement", "match_tracking", "state_overwrite"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if abs(sum(self.gamma) - 1.0) > 1e-6:
            raise ValueError(f"gamma must sum to 1, got {list(self.gamma)} (sum {sum(self.gamma):.6g})")
        if self.state_groups is not None:
            self.state_groups = [int(g) for g in self.state_groups]
            if not self.state_groups or any(g < 1 for g in self.state_groups):
                raise ValueError(f"state_groups must be positive sizes, got {self.state_groups}")
        if self.state_rho is not None:
            self.state_rho = [float(r) for r in self.state_rho]
            n_groups = len(self.state_groups) if self.state_groups is not None else 1
            if len(self.state_rho) != n_groups:
                raise ValueError(f"state_rho needs one vigilance per state group ({n_groups}), got {self.state_rho}")
        get_rule(self.td_rule)  # a ValueError naming the registered rules
        if self.reward_learning not in ("fuzzy_and", "overwrite", "mean"):
            raise ValueError(f"reward_learning must be 'fuzzy_and', 'overwrite' or 'mean', got {self.reward_learning!r}")
        self.reward_lr = float(self.reward_lr)
        if not 0.0 <= self.reward_lr <= 1.0:
            raise ValueError(f"reward_lr must be in [0, 1], got {self.reward_lr}")
        if self.reward_lr > 0 and self.reward_learning != "mean":
            raise ValueError(f"reward_lr is the floor of reward_learning='mean''s step; set reward_learning: mean (got {self.reward_learning!r})")
        if self.failure_target not in ("td", "reward"):
            raise ValueError(f"failure_target must be 'td' or 'reward', got {self.failure_target!r}")
        if self.backend not in ("auto", "torch", "numba"):
            raise ValueError(f"backend must be 'auto', 'torch' or 'numba', got {self.backend!r}")
        try:
            lo, hi = (float(v) for v in self.q_range)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"q_range must be two numbers [lo, hi], got {self.q_range!r}") from exc
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"q_range must be finite [lo, hi] with lo < hi, got {[lo, hi]}")
        self.q_range = (lo, hi)
        if self.success_target not in ("td", "reward"):
            raise ValueError(f"success_target must be 'td' or 'reward', got {self.success_target!r}")
        if self.success_threshold is not None:
            self.success_threshold = float(self.success_threshold)
            if not lo <= self.success_threshold <= hi:
                raise ValueError(f"success_threshold = {self.success_threshold} is outside q_range [{lo:g}, {hi:g}]")
        self.initial_q = float(self.initial_q)
        if not lo <= self.initial_q <= hi:  # NaN fails too
            raise ValueError(
                f"initial_q = {self.initial_q} is outside q_range [{lo:g}, {hi:g}]; set initial_q inside it "
                "(or widen falcon.q_range)"
            )
        # The per-key rules of the YAML path (ranges, choices, finite floats: this class's field
        # metadata), run by the YAML path's own checker: one set of rules, whichever way the
        # config is built (td_alpha=nan or discount=2.0 in code are refused as in a YAML file).
        from torchrl_falcon.config import check_fields

        check_fields(self, path="falcon")
        object.__setattr__(self, "_frozen", True)

    # Frozen once built: a TDFalcon and its backends read the config at construction (the
    # numba backend from a FalconSpec), so a later change would reach one path and not the other.
    def __setattr__(self, name: str, value: Any) -> None:
        if self.__dict__.get("_frozen", False):
            raise AttributeError(
                f"TDFalconConfig is frozen once built, so {name} cannot be set on it; make a new config, e.g. "
                f"dataclasses.replace(config, {name}=...), and build a new TDFalcon from it"
            )
        object.__setattr__(self, name, value)

    def __delattr__(self, name: str) -> None:
        raise AttributeError(f"TDFalconConfig is frozen once built; {name} cannot be deleted")

    @property
    def rule(self) -> TDRule:
        """The :class:`~torchrl_falcon.rules.TDRule` named by ``td_rule`` (what it needs, its bound)."""
        return get_rule(self.td_rule)


@dataclass
class TDUpdate:
    """What one TD-FALCON update did, per network (``[N]`` tensors, or ``[N, S]`` for sequences).

    Returned by :meth:`TDFalcon.update`, :meth:`TDFalcon.update_and_act`,
    :meth:`TDFalcon.update_sequence` and :meth:`FalconCycle.learn`.

    Attributes:
        q: Q(s, a) before the update.
        target: Q_new, the TD target presented to the reward field (eqs. 6-8).
        td_error: r + discount * Q(s', .) - Q(s, a), 0 where inactive.
        clipped: bool, Q_new fell outside ``q_range`` and was clipped into it.
        learn: the fusion-ART :class:`LearnResult` of the presentation.

    Examples:
        >>> import torch
        >>> from torchrl_falcon import TDFalcon
        >>> falcon = TDFalcon(state_dim=2, n_actions=3, seed=0)
        >>> s, s2 = torch.tensor([[0.2, 0.8]]), torch.tensor([[0.3, 0.7]])
        >>> upd = falcon.update(s, torch.tensor([1]), torch.tensor([1.0]), s2, torch.tensor([True]))
        >>> upd.q, upd.target, upd.td_error  # bounded Q (eq. 8): 0 + 0.5 * 1 * (1 - 0)
        (tensor([0.]), tensor([0.5000]), tensor([1.]))
        >>> upd.learn.created, upd.totals()
        (tensor([True]), (1.0, 1, 1, 0))
    """

    q: torch.Tensor  # Q(s, a) before the update
    target: torch.Tensor  # Q_new presented to the reward field
    td_error: torch.Tensor  # r + discount * Q(s', .) - Q(s, a), 0 where inactive
    clipped: torch.Tensor  # Q_new fell outside [0, 1] and was clipped into it
    learn: LearnResult

    def totals(self) -> tuple[float, int, int, int]:
        """The sums a training loop accumulates, as Python numbers.

        ``(sum of |td_error| over the transitions that learned (in float64), transitions that
        learned, nodes created, targets clipped)``. The numba backend's lazy result answers
        from its raw arrays without building the tensors.
        """
        learned = self.learn.learned.reshape(-1)
        if learned.numel() == 1:  # one network, one transition (the paper's cycle): no reductions
            count = int(learned)
            return (abs(float(self.td_error)) if count else 0.0), count, int(self.learn.created), int(self.clipped)
        count = int(learned.sum())
        abs_sum = float(torch.where(learned, self.td_error.reshape(-1).abs(), 0.0).sum(dtype=torch.float64)) if count else 0.0
        return abs_sum, count, int(self.learn.created.sum()), int(self.clipped.sum())


_FROZEN_FALCON = frozenset({
    "config", "spec", "art", "state_dim", "n_actions", "state_groups", "action_channel", "reward_channel",
    "success_threshold", "torch_backend", "rule",
})  # TDFalcon attributes fixed at construction


class TDFalcon(nn.Module):
    """One or several (``n_networks``) independent TD-FALCON agents in one module.

    All methods take a leading network dim: states are ``[N, *batch, state_dim]``.
    With ``n_networks=1`` use ``state.unsqueeze(0)``.

    Args:
        state_dim: the width of the state (features in [0, 1]).
        n_actions: the number of discrete actions (>= 2).
        config: the parameters (None: ``TDFalconConfig()``, the paper's).
        n_networks: independent networks held (the leading dim ``N`` of every input).
        state_complement_mask: per state dim, complement-code it (None: the config's
            ``state_complement`` for every dim).
        seed: seed of the module's generator (exploration, tie-breaks); None: a random one.
        device: the device of the networks (None: torch's default).
        dtype: the floating dtype of the templates.

    Raises:
        ValueError: a size out of its bounds, a config that is not a ``TDFalconConfig`` or
            ``state_groups`` that do not sum to ``state_dim``.
        ImportError: ``backend="numba"`` without numba.

    Examples:
        One network, 2 state features, 3 actions: learn one transition, then act greedily.

        >>> import torch
        >>> from torchrl_falcon import TDFalcon, TDFalconConfig
        >>> falcon = TDFalcon(state_dim=2, n_actions=3, seed=0)
        >>> s, s2 = torch.tensor([[0.2, 0.8]]), torch.tensor([[0.3, 0.7]])  # [N=1, state_dim]
        >>> action, q = falcon.act(s)  # no node yet: every Q is the uncommitted node's 0
        >>> q
        tensor([[0., 0., 0.]])
        >>> _ = falcon.update(s, action, torch.tensor([1.0]), s2, torch.tensor([True]))
        >>> falcon.num_nodes
        tensor([1])
        >>> falcon.q_values(s)  # the paper's predict_vigilance="none": the node answers every action
        tensor([[0.5000, 0.5000, 0.5000]])
    """

    def __init__(
        self,
        state_dim: int,
        n_actions: int,
        config: TDFalconConfig | None = None,
        *,
        n_networks: int = 1,
        state_complement_mask: list[bool] | None = None,
        seed: int | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__()
        cfg = config if config is not None else TDFalconConfig()
        if not isinstance(cfg, TDFalconConfig):
            raise ValueError(f"config must be a TDFalconConfig (or None: the paper's defaults), got {type(cfg).__name__}")
        # Integers only (1.5 is an error, not 1), sizes bounded before anything is allocated.
        state_dim = check_int("state_dim", state_dim, 1, MAX_WIDTH, WIDTH_WHY)
        n_actions = as_int("n_actions", n_actions)
        if n_actions < 2:
            raise ValueError(f"n_actions must be >= 2, got {n_actions}")
        n_actions = check_int("n_actions", n_actions, 2, MAX_ACTIONS,
                              "the one-hot action channel and a Q value per action are stored per node; more is almost surely a mistyped size")
        n_networks = check_int("n_networks", n_networks, 1, MAX_NETWORKS, NETWORKS_WHY)
        seed = check_seed(seed)
        dtype = check_float_dtype(dtype)
        self.config = cfg
        self.state_dim = state_dim
        self.n_actions = n_actions
        groups = list(cfg.state_groups) if cfg.state_groups is not None else [self.state_dim]
        if sum(groups) != self.state_dim:
            raise ValueError(f"state_groups {groups} sum to {sum(groups)}, but the state has {self.state_dim} dims")
        self.state_groups = groups
        n_groups = len(groups)
        self.action_channel, self.reward_channel = n_groups, n_groups + 1
        complement_state = state_complement_mask if state_complement_mask is not None else cfg.state_complement
        if isinstance(complement_state, bool):
            state_masks: list = [complement_state] * n_groups
        else:
            if len(complement_state) != self.state_dim:
                raise ValueError(f"state_complement_mask needs {self.state_dim} bools, got {len(complement_state)}")
            bounds = [sum(groups[:g]) for g in range(n_groups + 1)]
            state_masks = [list(complement_state[bounds[g] : bounds[g + 1]]) for g in range(n_groups)]
        state_rho = cfg.state_rho if cfg.state_rho is not None else [cfg.rho[STATE]] * n_groups
        self.art = FusionART(
            [*groups, n_actions, 2],
            alpha=[cfg.alpha[STATE]] * n_groups + [cfg.alpha[ACTION], cfg.alpha[REWARD]],
            # "mean": the reward channel's beta is the floor of its step 1 / n_j (reward_lr).
            beta=[cfg.beta[STATE]] * n_groups + [cfg.beta[ACTION], cfg.reward_lr if cfg.reward_learning == "mean" else cfg.beta[REWARD]],
            # The state's contribution is shared equally by its groups.
            gamma=[cfg.gamma[STATE] / n_groups] * n_groups + [cfg.gamma[ACTION], cfg.gamma[REWARD]],
            rho=[*state_rho, cfg.rho[ACTION], cfg.rho[REWARD]],
            complement=[*state_masks, cfg.action_complement, False],
            learning=["fuzzy_and"] * (n_groups + 1) + [{"fuzzy_and": "fuzzy_and", "overwrite": "average", "mean": "mean"}[cfg.reward_learning]],
            channel_names=(["state"] if n_groups == 1 else [f"state{g}" for g in range(n_groups)]) + ["action", "reward"],
            n_networks=n_networks,
            initial_capacity=cfg.initial_capacity,
            max_nodes=cfg.max_nodes,
            capacity_policy=cfg.capacity_policy,
            match_tracking=cfg.match_tracking,
            match_tracking_channel=0,
            match_tracking_eps=cfg.match_tracking_eps,
            exact_overwrite=list(range(n_groups)) if cfg.state_overwrite else [],
            tie_break=cfg.tie_break,
            seed=seed,
            dtype=dtype,
            device=device,
        )
        self.register_buffer("_eye", torch.eye(n_actions, dtype=dtype, device=device), persistent=False)
        # q_range: raw units lo..hi outside, (Q - lo) / (hi - lo) in the reward field. The
        # default [0, 1] skips both conversions (the paper's arithmetic, bit for bit).
        self._q_lo, self._q_hi = cfg.q_range
        self._q_scale = self._q_hi - self._q_lo
        self._q_inv = 1.0 / self._q_scale
        self._q_scaled = cfg.q_range != (0.0, 1.0)
        self.success_threshold = cfg.success_threshold if cfg.success_threshold is not None else self._q_hi
        # Largest [N, batch, actions, J + 1] choice tensor built at once; bigger batches are
        # done in chunks of queries.
        self.choice_chunk_elems = 1 << 20
        self._action_complemented = any(self.art.complement_masks[self.action_channel])
        # |x| > 0 for every presented input iff each state group has a complement-coded dim
        # (a coded pair sums to 1; one-hot action and (Q, 1 - Q) sum to 1); an uncoded group can
        # be all zero (e.g. agent sonars seeing no agent), and then it matches every node.
        self._state_norms_positive = all(any(m) for m in self.art.complement_masks[:n_groups])
        # |e_a| of an encoded one-hot action (the plain path's float(actions[0, 0].sum())).
        self._action_norm = float(self._encoded_actions()[0, 0].sum())
        art = self.art
        self.spec = FalconSpec(
            state_dim=self.state_dim, n_actions=self.n_actions, n_networks=art.n_networks, state_groups=tuple(groups),
            widths=tuple(art.widths), offsets=(*(sl.start for sl in art.slices), art.total_width),
            complement_masks=tuple(tuple(m) for m in art.complement_masks),
            alpha=tuple(art.alpha), beta=tuple(art.beta), gamma=tuple(art.gamma), rho=tuple(art.rho),
            learning=tuple(art.learning), tie_break=art.tie_break, match_tracking=art.match_tracking,
            match_tracking_eps=art.match_tracking_eps, exact_overwrite=bool(art.exact_overwrite), max_nodes=art.max_nodes,
            capacity_policy=art.capacity_policy, td_rule=cfg.td_rule, td_alpha=cfg.td_alpha, discount=cfg.discount,
            initial_q=cfg.initial_q, q_range=cfg.q_range, q_readout=cfg.q_readout, predict_vigilance=cfg.predict_vigilance,
            failure_target=cfg.failure_target, success_target=cfg.success_target, success_threshold=self.success_threshold,
            action_selection=cfg.action_selection, action_complemented=self._action_complemented, action_norm=self._action_norm,
        )
        self.rule: TDRule = get_rule(cfg.td_rule)  # the TD rule object (torchrl_falcon/rules.py): eqs. 6-8
        self.torch_backend = TorchBackend(self)
        self._frozen = True
        self._halted: tuple[bool, ...] | None = None  # freeze_networks: networks that learn nothing
        self._fast: Any = None  # kernels.NumbaBackend, built at the first call that uses it
        self.fast_backend_reason: str | None = None  # why the numba backend cannot serve this module (None: it can)
        self._drop_caches()
        if cfg.backend == "numba":
            from torchrl_falcon import kernels

            if not kernels.NUMBA_AVAILABLE:
                raise ImportError(kernels.NUMBA_MISSING.format(err=kernels.NUMBA_IMPORT_ERROR))

    def __setattr__(self, name: str, value: Any) -> None:
        # The configuration is fixed at construction: the spec (and the numba backend built
        # from it) would not see a change the torch path sees.
        if name in _FROZEN_FALCON and self.__dict__.get("_frozen", False):
            raise AttributeError(
                f"TDFalcon.{name} is fixed at construction (both backends are built from it); "
                "build a new TDFalcon from a new TDFalconConfig (dataclasses.replace(config, ...))"
            )
        super().__setattr__(name, value)

    # ------------------------------------------------------------------ per-node terms, scan cache
    # Per call, the action and reward channels need no scan: with one-hot actions and no
    # action complement, |e_a ^ w_j| = w_ja exactly (min(1, w) = w, min(0, w) = 0, and
    # adding zeros is exact), a view of the templates; the unpresented reward channel's
    # |1 ^ w_r| is its cached norm... computed by the same min-sum as the plain path. The
    # state scans of the last two small queries are cached (state, encoding, overlaps): the
    # next state scanned for the TD target is the state of the next decision, and the state
    # acted on is the state learned; a learning step changes one row per network, so a
    # cached scan gets that one column recomputed instead of a new full scan. The cache is
    # keyed on FusionART's buffer key (token, identities, version counters).
    def _drop_caches(self) -> None:
        self._scans: list[dict[str, Any]] = []
        self._fast = None  # rebuilt for the new device/dtype/buffers at the next call
        self._fast_checked = False
        self.serving_epoch += 1

    serving_epoch: int = 0
    """Bumped whenever the numba backend is built or dropped and whenever :meth:`freeze_networks`
    runs: a caller bound to the backend (``FalconCycle``) checks that its binding still serves in
    one attribute read."""

    # ------------------------------------------------------------------ backend selection
    # The fused numba kernels (torchrl_falcon/kernels.py) serve a call when the backend is
    # "numba" or "auto", the module's buffers are CPU float32/float64, the configuration is
    # one they implement (not action_complement; see kernels.unsupported_reason), and the
    # call is: act with per_action selection and one query per network and a float
    # epsilon, any update, q_values of any batch. Everything else runs the torch path (CUDA
    # always: the torch path is device-agnostic). Bad input detected by a kernel is re-run
    # on the torch path, which raises the precise error.
    def fast_backend(self) -> Any:
        """The numba backend serving this module's calls (``kernels.NumbaBackend``), or None:
        the torch backend serves them (``fast_backend_reason`` says why, when it is the
        configuration)."""
        fast = self._fast
        if fast is not None:
            return fast
        if self._fast_checked:
            return None
        self._fast_checked = True
        backend = self.config.backend
        if backend == "torch" or self.art.weight.device.type != "cpu":
            return None
        from torchrl_falcon import kernels

        reason = kernels.unsupported_reason(self.spec, self.art.weight.dtype)
        self.fast_backend_reason = reason
        if reason is not None:
            if backend == "numba" and not kernels.NUMBA_AVAILABLE:
                raise ImportError(reason)
            if kernels.NUMBA_AVAILABLE and reason not in _FALLBACK_WARNED:
                # Never silently ~30x slower: the configuration the kernels cannot do is named once.
                _FALLBACK_WARNED.add(reason)
                warnings.warn(
                    f"falcon.backend={backend}: the numba kernels do not implement this configuration ({reason}); "
                    "this TDFalcon runs the torch path (same results, ~30x slower per decision)",
                    RuntimeWarning,
                    stacklevel=4,
                )
            return None
        self._fast = kernels.NumbaBackend(self.spec, self.art)
        self.serving_epoch += 1
        return self._fast

    # ------------------------------------------------------------------ frozen networks
    def freeze_networks(self, frozen: Sequence[bool] | torch.Tensor | None) -> None:
        """Stop individual networks from learning: ``frozen`` ``[N]`` bool (True: frozen), None: all learn.

        Every later :meth:`update` / :meth:`update_sequence` (and so ``FalconLoss``, the
        propagation options and replay) treats a frozen network's transitions as inactive on
        both backends: its nodes stay exactly as they are. It still acts. E.g. batched seeds
        (``run.seeds``) freeze a seed's networks when it reaches its trial budget. Not saved
        in the state dict (the trainer sets it again from its counters after a load).
        """
        self.serving_epoch += 1
        if frozen is None:
            self._halted = None
            return
        flags = torch.as_tensor(frozen)
        if flags.shape != (self.n_networks,) or flags.dtype not in (torch.bool, torch.uint8, torch.int64, torch.int32):
            raise ValueError(f"freeze_networks: expected {self.n_networks} bools (one per network), got {tuple(flags.shape)} {flags.dtype}")
        halted = tuple(bool(v) for v in as_bool_flags("frozen", flags).tolist())
        self._halted = halted if any(halted) else None

    @property
    def any_frozen(self) -> bool:
        """Whether :meth:`freeze_networks` froze any network (cheap: checked per call by FalconCycle)."""
        return self._halted is not None

    @property
    def frozen_networks(self) -> tuple[bool, ...]:
        """Per network: True if :meth:`freeze_networks` froze it."""
        return self._halted if self._halted is not None else (False,) * self.n_networks

    def _unfrozen_active(self, active: Any, like: torch.Tensor) -> Any:
        """``active`` [N] with the frozen networks switched off (anything malformed is left for check_transition)."""
        keep = torch.tensor([not h for h in self._halted], dtype=torch.bool, device=getattr(like, "device", None))
        if active is None:
            return keep
        if isinstance(active, torch.Tensor) and active.shape == keep.shape:
            return as_bool_flags("active", active) & keep
        return active

    def _serve(self, call: str, *args: Any) -> Any:
        """One backend call: the numba backend's when it takes it (not None), else the torch backend's."""
        if call == "update" and self._halted is not None:
            tr = args[0]
            args = (dataclasses.replace(tr, active=self._unfrozen_active(tr.active, tr.state)),)
        # A refused call leaves the generator where it was (the numba path draws its uniforms
        # before its kernel checks the values; the torch path draws tie keys before it checks a
        # mask): the state is saved first (~1.5 us) and put back on a refusal, so a caught error
        # changes no later decision.
        saved = self.art.generator.get_state()
        try:
            fast = self._fast if self._fast is not None else self.fast_backend()
            if fast is not None:
                out = getattr(fast, call)(*args)
                if out is not None:
                    return out
            return getattr(self.torch_backend, call)(*args)
        except REFUSALS:
            self.art.generator.set_state(saved)
            raise

    def __getstate__(self) -> dict[str, Any]:
        # Copies and pickles rebuild the numba backend (it holds views of these buffers).
        state = dict(super().__getstate__())
        state["_fast"], state["_fast_checked"] = None, False
        return state

    def _apply(self, fn: Any, recurse: bool = True) -> TDFalcon:
        self._drop_caches()
        return super()._apply(fn, recurse)

    def _load_from_state_dict(self, *args: Any, **kwargs: Any) -> None:
        self._drop_caches()
        super()._load_from_state_dict(*args, **kwargs)

    def _encoded_actions(self) -> torch.Tensor:
        art = self.art
        eye = self._eye.expand(self.n_networks, -1, -1)
        return art.complement(self.action_channel, eye) if self._action_complemented else eye

    def _node_rows(self, j: int, channel: int) -> torch.Tensor:
        """Templates ``[N, J + 1, w]`` of ``channel``, row J the uncommitted node's (ones)."""
        art = self.art
        sl = art.slices[channel]
        if j < art.capacity:  # row J exists and is all ones (rows past a count are)
            return art.weight[:, : j + 1, sl]
        w = art.weight[:, :j, sl]
        return torch.cat([w, w.new_ones(w.shape[0], 1, w.shape[2])], dim=1)

    def _action_overlaps(self, j: int) -> torch.Tensor:
        """``[N, A, J + 1]``: |a ^ w_ja| of every one-hot action with every node (uncommitted last)."""
        if not self._action_complemented:
            return self._node_rows(j, self.action_channel).transpose(1, 2)  # exact: see above
        return self.art.channel_overlap(self.action_channel, self._encoded_actions(), j)

    def _node_terms(self, j: int) -> dict[str, Any]:
        art = self.art
        ka, kr = self.action_channel, self.reward_channel
        den = art.denominators(j)  # [N, J+1, K]
        terms: dict[str, Any] = {"den": den, "o_a": self._action_overlaps(j), "term_a": None, "term_r": None}
        if art.gamma[ka] != 0.0:
            terms["term_a"] = choice_term(art.gamma[ka], terms["o_a"], den[..., ka].unsqueeze(1))
        if art.gamma[kr] != 0.0:
            ones_r = art.weight.new_ones(self.n_networks, 1, art.widths[kr])
            terms["term_r"] = choice_term(art.gamma[kr], art.channel_overlap(kr, ones_r, j), den[..., kr].unsqueeze(1))
        return terms

    def _q_of_winner(self, winner: torch.Tensor, j: int) -> torch.Tensor:
        """Q read from the winners' reward templates; the uncommitted node (index J) gives initial_q."""
        art, cfg = self.art, self.config
        n = self.n_networks
        flat = winner.reshape(n, -1)
        w = art.weight[:, :, art.slices[self.reward_channel]]  # [N, cap, 2]
        idx = flat if j < art.capacity else flat.clamp_max(art.capacity - 1)
        # Eq. (3) with the reward field not presented (N = all ones): the winner's template itself.
        r = readout(None, w.gather(1, idx.unsqueeze(-1).expand(-1, -1, w.shape[-1])))  # [N, M, 2]
        q = r[..., 0] if cfg.q_readout == "lower" else 0.5 * (r[..., 0] + 1.0 - r[..., 1])
        q = self._raw_q(q)
        return torch.where(flat == j, cfg.initial_q, q).reshape(winner.shape)

    def _raw_q(self, qn: torch.Tensor) -> torch.Tensor:
        """Reward-field value in [0, 1] -> Q in q_range units (lo + (hi - lo) * qn)."""
        return self._q_lo + self._q_scale * qn if self._q_scaled else qn

    def normalized_q(self, q: torch.Tensor) -> torch.Tensor:
        """Q in q_range units -> the reward field's [0, 1] value (Q - lo) / (hi - lo), clamped
        against the last-ulp overshoot of the product with 1 / (hi - lo)."""
        return ((q - self._q_lo) * self._q_inv).clamp(0.0, 1.0) if self._q_scaled else q

    def _patch_scans(self, result: LearnResult, key_before: tuple | None) -> None:
        """After one learning step: recompute the learned row's column of the cached scans."""
        art = self.art
        key_after = art.cache_key()
        if key_before is None or key_after is None or not self._scans:
            self._scans = []
            return
        keep = [sc for sc in self._scans if sc["key"] == key_before]
        if not keep:
            self._scans = []
            return
        j = art.sync_counts()  # fresh: the learning step just restamped the counts
        if self.n_networks == 1:
            r = art.last_row if art.last_row is not None else int(result.winner[0])
            if r < 0:  # nothing learned
                for sc in keep:
                    sc["key"] = key_after
                self._scans = keep
                return
            wrow = art.weight[0, r]
            for sc in keep:
                for g, (e, o) in enumerate(zip(sc["enc"], sc["o_s"], strict=True)):
                    if j + 1 > o.shape[-1]:  # a new node: the old last column (|x|) is copied on
                        o = torch.cat([o, o[..., -1:]], dim=-1)
                    o[0, :, r] = torch.minimum(e[0], wrow[art.slices[g]]).sum(-1)
                    sc["o_s"][g] = o
                sc["key"], sc["j"] = key_after, j
            self._scans = keep
            return
        ar = art.network_index()
        rows = torch.where(result.learned, result.winner, 0)  # others: row 0, unchanged
        committed = rows < art.num_nodes
        weff = torch.where(committed.unsqueeze(-1), art.weight[ar, rows], 1.0).unsqueeze(1)  # [N, 1, W]
        for sc in keep:
            for g, (e, o) in enumerate(zip(sc["enc"], sc["o_s"], strict=True)):
                grow = j + 1 - o.shape[-1]
                if grow > 0:
                    o = torch.cat([o, o[..., -1:].expand(*o.shape[:-1], grow)], dim=-1)
                o[ar, :, rows] = art.min_sum(e, weff[..., art.slices[g]])[..., 0]
                sc["o_s"][g] = o
            sc["key"], sc["j"] = key_after, j
        self._scans = keep

    def _state_scan(self, state: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor], int]:
        """Encoded state groups ``[N, *B, w_g]`` and their overlaps ``[N, *B, J + 1]`` (cached)."""
        art = self.art
        key = art.cache_key()
        n = self.n_networks
        small = (
            isinstance(state, torch.Tensor) and state.dim() >= 2 and state.shape[0] == n
            and state.shape[-1] == self.state_dim and state.numel() <= 4096
        )
        if key is not None and small:
            flat = state.reshape(n, -1, self.state_dim)
            for sc in self._scans:
                st = sc["state"]
                if sc["key"] == key and st.shape == flat.shape and st.dtype == flat.dtype and st.device == flat.device and torch.equal(st, flat):
                    j = sc["j"]
                    batch = state.shape[1:-1]
                    return [e.view(n, *batch, e.shape[-1]) for e in sc["enc"]], [o.view(n, *batch, j + 1) for o in sc["o_s"]], j
        enc = self.encode_state(state)
        j = art.sync_counts()
        o_s = [art.channel_overlap(g, e, j) for g, e in enumerate(enc)]
        if key is not None and small:
            sc = {
                "state": flat.clone(),
                # Owned copies: without complement coding an encoding is a view of the caller's
                # tensor, which the caller may overwrite before the cached state comes again.
                "enc": [e.reshape(n, -1, e.shape[-1]).clone() for e in enc],
                "o_s": [o.reshape(n, -1, j + 1) for o in o_s],
                "j": j,
                "key": key,
            }
            self._scans = [sc, *self._scans[:1]]
        return enc, o_s, j

    @property
    def n_networks(self) -> int:
        return self.art.n_networks

    @property
    def generator(self) -> torch.Generator:
        return self.art.generator

    def encode_state(self, state: torch.Tensor) -> list[torch.Tensor]:
        """Validate and complement-code a state ``[N, *batch, state_dim]``, one tensor per state group."""
        if not isinstance(state, torch.Tensor) or state.shape[-1:] != (self.state_dim,):
            shape = tuple(state.shape) if isinstance(state, torch.Tensor) else type(state).__name__
            raise ValueError(f"state input has shape {shape}; expected [n_networks={self.n_networks}, *batch, {self.state_dim}]")
        parts = torch.split(state, self.state_groups, dim=-1)
        return [self.art.encode(g, p) for g, p in enumerate(parts)]

    @property
    def num_nodes(self) -> torch.Tensor:
        """Committed category nodes per network ``[N]``."""
        return self.art.num_nodes

    # ------------------------------------------------------------------ Q values (eqs. 1-3)
    def node_q(self, n_cols: int) -> torch.Tensor:
        """Q read from each node's reward template, uncommitted (``initial_q``) last: ``[N, J + 1]``."""
        w = self.art.weight[:, :n_cols, self.art.slices[self.reward_channel]]
        q = self._raw_q(w[..., 0] if self.config.q_readout == "lower" else 0.5 * (w[..., 0] + 1.0 - w[..., 1]))
        unc = torch.full((q.shape[0], 1), self.config.initial_q, dtype=q.dtype, device=q.device)
        return torch.cat([q, unc], dim=1)

    def q_values(self, state: torch.Tensor) -> torch.Tensor:
        """Q(s, a) for every action: ``[N, *batch, state_dim] -> [N, *batch, n_actions]``.

        Runs the fused kernel when the backend allows (see the backend notes), else
        :meth:`_q_values_torch`.

        Args:
            state: ``[N, *batch, state_dim]`` features in [0, 1].

        Returns:
            Q(s, .) ``[N, *batch, n_actions]`` in ``q_range`` units.

        Raises:
            ValueError: a state of the wrong shape or outside [0, 1].

        Examples:
            >>> import torch
            >>> from torchrl_falcon import TDFalcon, TDFalconConfig
            >>> falcon = TDFalcon(2, 3, TDFalconConfig(predict_vigilance="action"), seed=0)
            >>> s = torch.tensor([[0.2, 0.8]])
            >>> _ = falcon.update(s, torch.tensor([1]), torch.tensor([1.0]), s, torch.tensor([True]))
            >>> falcon.q_values(torch.tensor([[[0.2, 0.8], [0.9, 0.1]]]))  # a batch of 2 states
            tensor([[[0.0000, 0.5000, 0.0000],
                     [0.0000, 0.5000, 0.0000]]])
        """
        return self._serve("q_values", state)

    @torch.no_grad()
    @keyed
    def q_values_torch(self, state: torch.Tensor) -> torch.Tensor:
        """Q(s, a) for every action on the torch path (eqs. 1-3).

        One scan of the state channel per state (reused from the previous call when the
        same state comes again and nothing else changed the network); the action channel's
        overlap with each one-hot action and the unpresented reward channel (N) are per-node
        tables kept between calls, so Q for every action costs one (nodes x state-dims)
        scan plus (actions x nodes) adds.
        """
        enc, o_s, j = self._state_scan(state)
        return self._q_from_scan(enc, o_s, j)

    def _choice_terms(self, enc: list[torch.Tensor], o_s: list[torch.Tensor], j: int, terms: dict[str, Any]) -> torch.Tensor:
        """Eq. (1) for every action ``[N, *B, A, J + 1]`` (invalid columns -inf, predict vigilance applied)."""
        art = self.art
        n, nb = self.n_networks, o_s[0].dim() - 2
        den = terms["den"]
        ones = [1] * nb
        t: torch.Tensor | None = None
        for g, o in enumerate(o_s):
            if art.gamma[g] == 0.0:
                continue
            term = choice_term(art.gamma[g], o.unsqueeze(-2), den[..., g].reshape(n, *ones, 1, j + 1))
            t = term if t is None else t + term
        if terms["term_a"] is not None:
            term = terms["term_a"][(slice(None), *([None] * nb))]  # a view: the term is transposed
            t = term if t is None else t + term
        if terms["term_r"] is not None:
            term = terms["term_r"][(slice(None), *([None] * nb))]
            t = term if t is None else t + term
        if t is None:
            raise ValueError("every channel has gamma = 0; at least one channel must contribute to the choice")
        # With gamma_a = 0 no term carries the action axis: every action sees the same choice
        # values (eq. 1 without the action channel), one row per action all the same.
        t = art.mask_invalid(t.expand(*t.shape[:-2], self.n_actions, j + 1), j)
        if self.config.predict_vigilance != "none":
            # Vigilance (eq. 4) in predict mode: a node that fails it does not answer; the
            # uncommitted node always passes, so Q falls back to initial_q.
            o_a = terms["o_a"][(slice(None), *([None] * nb))]
            # (a |x| = 0 state group: 0 / 0 = nan, not < rho, so it matches, as channel_match's guard says)
            fails = channel_match(o_a, self._action_norm, norms_positive=True) < art.rho[self.action_channel]
            if self.config.predict_vigilance == "state_action":
                for g, (o, e) in enumerate(zip(o_s, enc, strict=True)):
                    norm = e.sum(-1, keepdim=True).unsqueeze(-1)
                    fails = fails | (channel_match(o.unsqueeze(-2), norm, norms_positive=True) < art.rho[g])
            fails[..., -1] = False
            t = t.masked_fill(fails, float("-inf"))
        return t

    def _q_from_scan(self, enc: list[torch.Tensor], o_s: list[torch.Tensor], j: int) -> torch.Tensor:
        art = self.art
        terms = self._node_terms(j)
        n, a = self.n_networks, self.n_actions
        lead = o_s[0].shape[:-1]  # [N, *B]
        b = lead[1:].numel()
        step = max(1, self.choice_chunk_elems // (n * a * (j + 1)))
        if b <= step:
            return self._q_of_winner(art.argmax_ties(self._choice_terms(enc, o_s, j, terms)), j)
        return self._q_chunked(enc, o_s, j, terms, step).reshape(*lead, a)

    def _q_chunked(self, enc: list[torch.Tensor], o_s: list[torch.Tensor], j: int, terms: dict[str, Any], step: int) -> torch.Tensor:
        """Q for a big batch in chunks of ``step`` queries: ``[N, B, A]``.

        Same winners and random stream as one :meth:`FusionART.argmax_ties` over the whole
        ``[N, B, A, J + 1]`` choice tensor: it draws keys of that shape only if some row is
        tied; so a first pass finds the first maxima and whether any row ties, and only then
        a second pass draws the keys (chunk by chunk when N = 1, where that is the same
        stream; else all at once) and breaks the ties.
        """
        art = self.art
        n, a = self.n_networks, self.n_actions
        enc = [e.reshape(n, -1, e.shape[-1]) for e in enc]
        o_s = [o.reshape(n, -1, j + 1) for o in o_s]
        b = o_s[0].shape[1]
        chunks = [slice(i, min(i + step, b)) for i in range(0, b, step)]

        def choice(c: slice) -> torch.Tensor:
            return self._choice_terms([e[:, c] for e in enc], [o[:, c] for o in o_s], j, terms)

        winners, tied = [], False
        for c in chunks:
            t = choice(c)
            best, win = t.max(-1)
            winners.append(win)
            if art.tie_break == "random" and not tied:
                tied = int((t == best.unsqueeze(-1)).sum()) > best.numel()
        if tied:
            full_keys = None if n == 1 else torch.rand((n, b, a, j + 1), generator=art.generator)
            for i, c in enumerate(chunks):
                t = choice(c)
                is_max = t == t.amax(-1, keepdim=True)
                keys = torch.rand(t.shape, generator=art.generator) if full_keys is None else full_keys[:, c]
                random_winner = keys.to(t.device).masked_fill(~is_max, -1.0).argmax(-1)
                winners[i] = torch.where(is_max.sum(-1) > 1, random_winner, winners[i])
        return self._q_of_winner(torch.cat(winners, dim=1), j)  # [N, B, A]

    # ------------------------------------------------------------------ acting (3.1)
    def act(
        self,
        state: torch.Tensor,
        epsilon: float = 0.0,
        action_mask: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Choose actions ``[N, *batch]``; returns ``(action, q_values [N, *batch, n_actions])``.

        ``per_action`` (default): epsilon-greedy over Q(s, .). ``direct_access``: with
        probability 1 - epsilon the action read from one resonance search (see module doc),
        a random feasible action when nothing but the uncommitted node resonates.
        One query per network runs as one fused kernel call when the backend allows
        (same epsilon-greedy draws as the torch path); ``direct_access`` always runs on
        the torch path.

        Args:
            state: ``[N, *batch, state_dim]`` features in [0, 1].
            epsilon: the exploration rate in [0, 1]: a number or a tensor that broadcasts
                to the batch ``[N, *batch]`` (e.g. one value per network).
            action_mask: the feasible actions, bool ``[N, *batch, n_actions]`` (None: all).

        Returns:
            ``(action, q_values)``: int64 ``[N, *batch]`` and ``[N, *batch, n_actions]``
            (Q(s, .), in ``q_range`` units).

        Raises:
            ValueError: a state of the wrong shape or outside [0, 1], a bad epsilon or mask.

        Examples:
            >>> import torch
            >>> from torchrl_falcon import TDFalcon, TDFalconConfig
            >>> falcon = TDFalcon(2, 3, TDFalconConfig(predict_vigilance="action"), seed=0)
            >>> s = torch.tensor([[0.2, 0.8]])
            >>> _ = falcon.update(s, torch.tensor([1]), torch.tensor([1.0]), s, torch.tensor([True]))
            >>> falcon.act(s)  # greedy: action 1 learned Q = 0.5
            (tensor([1]), tensor([[0.0000, 0.5000, 0.0000]]))
            >>> falcon.act(s, action_mask=torch.tensor([[True, False, True]]))[0]  # a 0-2 tie, seeded
            tensor([0])
            >>> falcon.act(torch.rand(1, 4, 2, generator=torch.Generator().manual_seed(0)))[0].shape
            torch.Size([1, 4])
        """
        return self._serve("act", state, epsilon, action_mask)

    @torch.no_grad()
    @keyed
    def act_torch(
        self,
        state: torch.Tensor,
        epsilon: float = 0.0,
        action_mask: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`act` on the torch path."""
        q = self.q_values(state)
        mask = check_action_mask(action_mask, q.shape)
        tie = self.config.tie_break
        if self.config.action_selection == "per_action":
            action, _ = epsilon_greedy(q, epsilon, mask, self.generator, mask_checked=True, tie_break=tie)
            return action, q
        greedy = self.direct_access(state, mask)
        action, explored = epsilon_greedy(q, epsilon, mask, self.generator, mask_checked=True, tie_break=tie)
        return torch.where(explored, action, greedy), q

    @torch.no_grad()
    @keyed
    def direct_access(self, state: torch.Tensor, action_mask: torch.Tensor | None = None) -> torch.Tensor:
        """Direct code access (Tan 2007): search (S, all-ones A, R = (1, 0)), read the action."""
        art = self.art
        enc = self.encode_state(state)
        lead, dt, dev = enc[0].shape[:-1], enc[0].dtype, enc[0].device
        a = art.encode(self.action_channel, torch.ones(*lead, self.n_actions, dtype=dt, device=dev))
        r = art.encode(self.reward_channel, torch.tensor([1.0, 0.0], dtype=dt, device=dev).expand(*lead, 2))
        winner, _, j = art.resonance_search([*enc, a, r])
        rows = art.gather_nodes(winner, j)[..., art.slices[self.action_channel]][..., : self.n_actions]
        rows = rows.masked_fill(winner.unsqueeze(-1) == j, 0.0)
        if action_mask is not None:
            rows = rows.masked_fill(~action_mask, 0.0)
        read = masked_argmax(rows, action_mask, self.generator, self.config.tie_break)
        nothing = rows.amax(-1) <= 0
        rand = random_action(lead, self.n_actions, action_mask, self.generator, dev)
        return torch.where(nothing, rand, read)

    # ------------------------------------------------------------------ TD target (eqs. 6-8)
    def td_target(
        self,
        q: torch.Tensor,
        reward: torch.Tensor,
        next_value: torch.Tensor,
        terminated: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Q_new from eqs. (6)-(8); returns ``(q_new, td_error, clipped)``.

        ``next_value`` is the rule's V(s') (:meth:`TDRule.next_value
        <torchrl_falcon.rules.TDRule.next_value>`: max_a' Q(s', a') for Q-learning, eq. 7;
        Q(s', a') of the next chosen action for SARSA; ...); it is ignored where ``terminated``. Everything is in
        ``q_range`` units ([lo, hi], default [0, 1]): eq. (7) in raw units (a terminal
        bootstrap is a raw 0), eq. (8)'s factor ``1 - Q`` with the normalized
        (Q - lo) / (hi - lo). The reward field holds [lo, hi]: a Q_new outside it (possible
        with the unbounded rules) is clipped into it and reported in ``clipped``, never
        silently.
        """
        cfg = self.config
        q_new, td_error = self.rule.target(  # eqs. (6)-(8), the rule's own (torchrl_falcon/rules.py)
            q, reward, next_value, terminated, discount=cfg.discount, td_alpha=cfg.td_alpha,
            q_lo=self._q_lo if self._q_scaled else 0.0, q_inv=self._q_inv if self._q_scaled else 1.0,
        )
        lo, hi = self._q_lo, self._q_hi
        clipped = (q_new < lo) | (q_new > hi)
        q_new = q_new.clamp(lo, hi)
        if cfg.failure_target == "reward":
            # Under eq. (8) a terminal 0 moves Q by at most td_alpha * Q (1 - Q) <= 0.125, so
            # the reward match 1 - (Q - Q_new) passes rho_r = 0.8 and the failure merges into
            # the general node that answered; presenting r itself resets that node and gives
            # the failure its own node. Only failures: presenting r = 1 at a success would
            # write Q = 1, a fixed point of eq. (8) (docs/results.md, section 4).
            q_new = torch.where(terminated.bool() & (reward < q_new), reward, q_new)
        if cfg.success_target == "reward":
            # A success learned as its reward outright (issue 15): under eq. (8) a terminal
            # success only creeps towards r, so an action that reached the goal once still
            # reads a low Q next to others; r itself is the exact value of the transition.
            q_new = torch.where(terminated.bool() & (reward >= self.success_threshold), reward, q_new)
        return q_new, td_error, clipped

    def _check_action(self, action: torch.Tensor, shape: torch.Size, name: str = "action") -> torch.Tensor:
        if action.shape != shape:
            raise ValueError(f"{name} has shape {tuple(action.shape)}, expected {tuple(shape)}")
        if action.dtype.is_floating_point or action.dtype == torch.bool:
            raise ValueError(f"{name} must be an integer tensor of action indices, got dtype {action.dtype}")
        if action.numel() == 0:
            return action.long()
        if action.numel() <= 64:  # one host read; the detailed check only on failure
            if all(0 <= v < self.n_actions for v in action.reshape(-1).tolist()):
                return action if action.dtype == torch.long else action.long()
        else:
            lo, hi = torch.aminmax(action)
            if int(lo) >= 0 and int(hi) < self.n_actions:
                return action.long()
        bad = (action < 0) | (action >= self.n_actions)
        if bool(bad.any()):
            idx = tuple(int(i) for i in bad.nonzero()[0])
            raise ValueError(f"{name} {int(action[idx])} at index {idx} is out of range; allowed 0..{self.n_actions - 1}")
        return action.long()

    @keyed
    def learn_target(self, state: torch.Tensor, action: torch.Tensor, q_new: torch.Tensor, active: torch.Tensor | None = None) -> LearnResult:
        """Present (S, one-hot A, (Q_new, 1 - Q_new)) for learning (step 6 of Table 1): ``[N, ...]``.

        ``q_new`` is in ``q_range`` units; the reward field gets its normalized value.
        """
        action = self._check_action(action, state.shape[:-1])
        onehot = self._eye[action]
        q_new = self.normalized_q(q_new)
        reward = torch.stack([q_new, 1.0 - q_new], dim=-1)
        parts = torch.split(state, self.state_groups, dim=-1)
        art = self.art
        key_before = art.cache_key()
        result = art.learn([*parts, onehot, reward.to(onehot.dtype)], active)
        self._patch_scans(result, key_before)
        return result

    def _check_shape(self, name: str, x: Any, shape: tuple[int, ...]) -> torch.Tensor:
        """``x`` must be a tensor of ``prod(shape)`` entries laid out as ``shape`` (a trailing
        or inner dim of 1 is accepted: ``[N, 1]`` for ``[N]``); returns it reshaped."""
        want = "[" + ", ".join(("n_networks=" if i == 0 else "") + str(d) for i, d in enumerate(shape)) + "]"
        if not isinstance(x, torch.Tensor):
            raise ValueError(f"{name} must be a torch.Tensor of shape {want}, got {type(x).__name__}")
        if not laid_out(x, shape[0], math.prod(shape)):
            raise ValueError(f"{name} has shape {tuple(x.shape)}; expected {want}")
        return x.reshape(shape)

    def check_transition(self, tr: Transition, check_states: bool = True) -> Transition:
        """Validate one update's inputs before anything is learned; returns them canonical
        (integer actions as long, flags as bool, rewards and Q values in the weights' dtype).

        Every problem is a ``ValueError`` naming the argument: wrong shapes, a reward or
        ``q_values`` outside ``q_range`` or non-finite, flags (``terminated``, ``active``,
        masks) that are not bools or exact 0/1, out-of-range actions, states outside [0, 1]
        (``check_states``; the torch path checks them when encoding, still before learning).
        """
        n, a = self.n_networks, self.n_actions
        dt = self.art.weight.dtype
        lead = torch.Size([n])
        state, action, reward, next_state, terminated = tr.state, tr.action, tr.reward, tr.next_state, tr.terminated
        next_action_mask, next_action, active, q_values = tr.next_action_mask, tr.next_action, tr.active, tr.q_values
        next_epsilon = tr.next_epsilon
        rule = self.rule
        for name, x in (("state", state), ("next_state", next_state)):
            if not isinstance(x, torch.Tensor) or x.dim() < 2 or x.shape[0] != n or x.shape[-1] != self.state_dim \
                    or x.numel() != n * self.state_dim:
                shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
                raise ValueError(f"{name} has shape {shape}; expected [n_networks={n}, {self.state_dim}]")
            if check_states:
                check_unit_tensor(name, x)
        if not isinstance(action, torch.Tensor):
            raise ValueError(f"action must be a torch.Tensor of shape [n_networks={n}], got {type(action).__name__}")
        action = self._check_action(action, lead)
        reward = self._check_shape("reward", reward, (n,))
        if reward.dtype != dt:
            if reward.dtype == torch.bool or reward.is_complex():
                raise ValueError(f"reward must be a real-valued tensor, got dtype {reward.dtype}")
            reward = reward.to(dt)  # integer rewards are exact numbers, as the kernels take them
        check_interval_tensor("reward", reward, self._q_lo, self._q_hi, _Q_RANGE_FIX)
        terminated = as_bool_flags("terminated", self._check_shape("terminated", terminated, (n,)))
        if active is not None:
            active = as_bool_flags("active", self._check_shape("active", active, (n,)))
        if rule.needs_next_action:
            if next_action is None:
                raise ValueError(f"td_rule={rule.name!r} needs next_action (the action taken in s')")
            next_action = self._check_action(self._check_shape("next_action", next_action, (n,)), lead, "next_action")
        elif next_action_mask is not None:
            next_action_mask = as_bool_flags("next_action_mask", self._check_shape("next_action_mask", next_action_mask, (n, a)))
            check_action_mask(next_action_mask | terminated.unsqueeze(-1), torch.Size([n, a]), "next_action_mask")
        if q_values is not None:
            q_values = self._check_shape("q_values", q_values, (n, a))
            if q_values.dtype != dt:
                if not q_values.is_floating_point():  # the kernels take only floats: one rule for both backends
                    raise ValueError(f"q_values must be a floating-point tensor, got dtype {q_values.dtype}")
                q_values = q_values.to(dt)
            check_interval_tensor(
                "q_values", q_values, self._q_lo, self._q_hi,
                "pass the Q values act() returned for this state (in q_range units), or None to recompute them",
            )
        if rule.needs_policy:
            next_epsilon = self._check_next_epsilon(next_epsilon, dt)
        return Transition(state, action, reward, next_state, terminated, next_action_mask, next_action, active, q_values, next_epsilon)

    def _check_next_epsilon(self, eps: Any, dt: torch.dtype) -> torch.Tensor:
        """``next_epsilon`` as ``[N]`` in the weights' dtype: a number, or one per network, in [0, 1]."""
        n = self.n_networks
        if eps is None:
            raise ValueError(
                f"td_rule={self.rule.name!r} needs next_epsilon (the exploration rate of the policy acting at s', "
                "a number or one per network): pass update(..., next_epsilon=policy's epsilon)"
            )
        try:
            t = check_epsilon(eps)
        except ValueError as exc:
            raise ValueError(f"next_epsilon: {exc}") from None
        if isinstance(eps, numbers.Real):  # a number keeps its precision in a float64 network
            t = torch.tensor(float(eps), dtype=dt)
        if t.numel() == 1:
            return t.reshape(()).to(device=self.art.weight.device, dtype=dt).expand(n)
        if t.numel() != n:
            raise ValueError(f"next_epsilon has shape {tuple(t.shape)}; expected a number or one per network [n_networks={n}]")
        return t.reshape(n).to(device=self.art.weight.device, dtype=dt)

    def update(
        self,
        state: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_state: torch.Tensor,
        terminated: torch.Tensor,
        next_action_mask: torch.Tensor | None = None,
        next_action: torch.Tensor | None = None,
        active: torch.Tensor | None = None,
        q_values: torch.Tensor | None = None,
        next_epsilon: float | torch.Tensor | None = None,
    ) -> TDUpdate:
        """One sense-act-learn update per network (steps 5-6 of Table 1): tensors ``[N, ...]``.

        ``state``/``next_state`` ``[N, state_dim]``; ``action``/``reward``/``terminated``
        ``[N]``; ``next_action_mask`` ``[N, n_actions]`` honoured in the max over next
        actions; ``next_action`` ``[N]`` for the SARSA rules; ``active`` ``[N]`` bool.
        ``q_values`` ``[N, n_actions]``: Q(s, .) as computed when acting; pass it when the
        network has not learned since (the paper's cycle), to skip recomputing it.
        One fused kernel call when the backend allows (see the backend notes).

        Args:
            state: the states s, ``[N, state_dim]`` in [0, 1].
            action: the actions taken at s, int ``[N]``.
            reward: the rewards r, ``[N]`` in ``q_range``.
            next_state: the states s' reached, ``[N, state_dim]``.
            terminated: bool ``[N]``, s' is terminal (no bootstrap).
            next_action_mask: the feasible actions at s', bool ``[N, n_actions]`` (None: all).
            next_action: the next actions a', int ``[N]`` (the SARSA rules need them).
            active: bool ``[N]``, the networks that learn (None: all).
            q_values: Q(s, .) ``[N, n_actions]`` from acting at s (None: recomputed).
            next_epsilon: the exploration rate of the policy acting at s' (a number or one
                per network; the rules with ``needs_policy``, e.g. ``expected_sarsa``, need it).

        Returns:
            The :class:`TDUpdate` (``[N]`` tensors: q, target, td_error, clipped, learn).

        Raises:
            ValueError: an input of the wrong shape or out of its range (the message names it).
            CapacityError: a network must commit a node beyond ``max_nodes``.

        Examples:
            >>> import torch
            >>> from torchrl_falcon import TDFalcon
            >>> falcon = TDFalcon(state_dim=2, n_actions=3, seed=0)
            >>> s, s2 = torch.tensor([[0.2, 0.8]]), torch.tensor([[0.3, 0.7]])
            >>> upd = falcon.update(s, torch.tensor([1]), torch.tensor([1.0]), s2, torch.tensor([True]))
            >>> upd.target, upd.learn.created  # bounded Q: 0 + 0.5 * (1 - 0) * (1 - 0)
            (tensor([0.5000]), tensor([True]))
            >>> falcon.update(s, torch.tensor([1]), torch.tensor([1.0]), s2, torch.tensor([True])).target
            tensor([0.6250])
        """
        return self._serve("update", Transition(state, action, reward, next_state, terminated, next_action_mask, next_action, active, q_values,
                                                next_epsilon))

    def update_and_act(
        self,
        state: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_state: torch.Tensor,
        terminated: torch.Tensor,
        next_action_mask: torch.Tensor | None = None,
        active: torch.Tensor | None = None,
        q_values: torch.Tensor | None = None,
        *,
        epsilon: float = 0.0,
        act_state: torch.Tensor | None = None,
        act_mask: torch.Tensor | None = None,
    ) -> tuple[TDUpdate, torch.Tensor, torch.Tensor]:
        """:meth:`update` then :meth:`act`, as one call: the sense-act-learn cycle's learn step
        for the transition just made, then the choice at the state it reached (Table 1, steps
        5-6 then 2-4). Returns ``(update, action, q_values)``, exactly what
        ``update(state, action, reward, next_state, terminated, next_action_mask, active=active,
        q_values=q_values)`` followed by ``act(act_state, epsilon, act_mask)`` return (same random
        draws, same order, same errors).

        ``act_state`` defaults to ``next_state`` and ``act_mask`` then to ``next_action_mask``;
        where an episode ended, pass the reset state (and its mask, if any) as ``act_state``
        (``act_mask`` then defaults to None). The returned ``q_values`` are the Q values to pass
        to the next call. One fused kernel call on the numba backend (6-10 us less per decision
        than the two calls up to 1,000 nodes: docs/performance.md); the two calls elsewhere.
        Not for the rules that read the next action (SARSA: its update needs a' before it learns;
        call :meth:`act`, then :meth:`update` with ``next_action``); a rule that reads the policy
        (expected SARSA) takes ``epsilon``, the act's rate at s', as its ``next_epsilon``. Atomic: the act's inputs are
        checked before the update learns, so a call that raises (bad input, :class:`CapacityError`)
        has learned nothing and leaves the random generator where it was.

        Args:
            state: the states s, ``[N, state_dim]``.
            action: the actions taken at s, int ``[N]``.
            reward: the rewards r, ``[N]``.
            next_state: the states s' reached, ``[N, state_dim]``.
            terminated: bool ``[N]``, s' is terminal.
            next_action_mask: the feasible actions at s', bool ``[N, n_actions]`` (None: all).
            active: bool ``[N]``, the networks that learn (None: all).
            q_values: Q(s, .) from the act at s (None: recomputed).
            epsilon: the exploration rate of the act.
            act_state: where to act (None: ``next_state``), e.g. the reset state.
            act_mask: the feasible actions at ``act_state`` (None: see above).

        Returns:
            ``(update, action, q_values)``: the :class:`TDUpdate`, the next actions
            ``[N]`` and their Q values ``[N, n_actions]``.

        Raises:
            ValueError: bad input (as :meth:`update` and :meth:`act`), or a ``td_rule`` that
                needs the next action (SARSA).
            CapacityError: a network must commit a node beyond ``max_nodes``.

        Examples:
            >>> import torch
            >>> from torchrl_falcon import TDFalcon
            >>> falcon = TDFalcon(state_dim=2, n_actions=3, seed=0)
            >>> s, s2 = torch.tensor([[0.2, 0.8]]), torch.tensor([[0.3, 0.7]])
            >>> action, q = falcon.act(s)
            >>> upd, action, q = falcon.update_and_act(
            ...     s, action, torch.tensor([1.0]), s2, torch.tensor([False]), q_values=q)
            >>> upd.target, action, q  # learned s -> s2, then acted at s2
            (tensor([0.5000]), tensor([1]), tensor([[0.5000, 0.5000, 0.5000]]))
        """
        if self.rule.needs_next_action:
            raise ValueError(
                f"update_and_act runs the update before the act, but td_rule={self.config.td_rule!r} needs the next action "
                "to update: call act(next_state) first, then update(..., next_action=...)"
            )
        if act_state is None:
            act_state = next_state
            if act_mask is None:
                act_mask = next_action_mask
        # The act's epsilon is the policy's at s': what a rule that reads the policy needs.
        next_epsilon = epsilon if self.rule.needs_policy else None
        tr = Transition(state, action, reward, next_state, terminated, next_action_mask, None, active, q_values, next_epsilon)
        saved = self.art.generator.get_state()  # a refused call leaves the generator as it was (see _serve)
        try:
            fast = self._fast if self._fast is not None else self.fast_backend()
            if fast is not None:
                if self._halted is not None:
                    tr = dataclasses.replace(tr, active=self._unfrozen_active(tr.active, tr.state))
                # (the kernel checks the act's state and mask before it learns: BAD_INPUT, nothing done)
                out = fast.update_and_act(tr, epsilon, act_state, act_mask)
                if out is not None:
                    if out[1] is None:  # learned; the act is the torch path's
                        return (out[0], *self.torch_backend.act(act_state, epsilon, act_mask))
                    return out
            # The two calls, the act's inputs checked first: an act that would refuse must not
            # leave the update learned.
            self.check_transition(tr)  # (the update's error first, as the two calls raise it)
            self.check_act_inputs(act_state, epsilon, act_mask)
            upd = self.update(state, action, reward, next_state, terminated, next_action_mask, active=active, q_values=q_values,
                              next_epsilon=next_epsilon)
            return (upd, *self.act(act_state, epsilon, act_mask))
        except REFUSALS:
            self.art.generator.set_state(saved)
            raise

    def check_act_inputs(self, state: Any, epsilon: Any, action_mask: Any) -> None:
        """Raise the ``ValueError`` :meth:`act` would raise for these inputs, drawing nothing:
        a state ``[N, *batch, state_dim]`` of floats in [0, 1], ``epsilon`` in [0, 1] (a number or
        a tensor laid out like the batch), a mask of bools (or exact 0/1) leaving an action per row."""
        n = self.n_networks
        if not isinstance(state, torch.Tensor) or state.dim() < 2 or state.shape[0] != n or state.shape[-1] != self.state_dim:
            shape = tuple(state.shape) if isinstance(state, torch.Tensor) else type(state).__name__
            raise ValueError(f"state input has shape {shape}; expected [n_networks={n}, *batch, {self.state_dim}]")
        check_unit_tensor("state", state)
        eps = check_epsilon(epsilon)
        batch = state.shape[:-1]
        if eps.numel() != 1 and not broadcasts_to(eps.shape, batch):
            raise ValueError(
                f"epsilon has shape {tuple(eps.shape)}, which does not broadcast to the batch shape {tuple(batch)}; "
                "pass a float, or a tensor laid out like the query's batch (e.g. one value per network)"
            )
        check_action_mask(action_mask, torch.Size([*batch, self.n_actions]))

    def cycle(
        self,
        epsilon: float | Sequence[float] | torch.Tensor = 0.0,
        *,
        action_mask: bool = False,
        active: bool = False,
        pool_decisions: int = 64,
    ) -> FalconCycle:
        """The sense-act-learn cycle on buffers it owns (:class:`~torchrl_falcon.cycle.FalconCycle`):
        one call per decision, the decisions of :meth:`update_and_act`, at about a third of its
        cost at small networks on the numba backend.

        Args:
            epsilon: the exploration rate: one number, or one per network.
            action_mask: the cycle keeps a ``mask`` buffer (feasible actions at ``obs``).
            active: the cycle keeps an ``active`` buffer (the networks that learn).
            pool_decisions: decisions per random draw on the numba backend.

        Returns:
            A new :class:`~torchrl_falcon.cycle.FalconCycle` bound to this module.

        Examples:
            >>> import torch
            >>> from torchrl_falcon import TDFalcon
            >>> falcon = TDFalcon(state_dim=2, n_actions=3, seed=0)
            >>> with falcon.cycle(epsilon=0.0) as cycle:
            ...     cycle.obs[0] = torch.tensor([0.2, 0.8])
            ...     first = cycle.begin()  # act at obs
            ...     second = cycle.step(obs=[[0.3, 0.7]], reward=[0.5], terminated=[False])
            ...     last = cycle.learn(obs=[[0.4, 0.6]], reward=[1.0], terminated=[True])
            >>> first, second, last.target, falcon.num_nodes
            (tensor([1]), tensor([1]), tensor([0.5312]), tensor([1]))
        """
        from torchrl_falcon.cycle import FalconCycle

        return FalconCycle(self, epsilon, action_mask=action_mask, active=active, pool_decisions=pool_decisions)

    @torch.no_grad()
    @keyed
    def update_torch(self, tr: Transition) -> TDUpdate:
        """:meth:`update` on the torch path."""
        n = self.n_networks
        art = self.art
        tr = self.check_transition(tr, check_states=False)
        state, action, reward, next_state, terminated = tr.state, tr.action, tr.reward, tr.next_state, tr.terminated
        next_action_mask, next_action, active, q_values = tr.next_action_mask, tr.next_action, tr.active, tr.q_values
        rule = self.rule
        # The state's scan is usually cached from acting on it; the next state's scan is
        # kept for the next decision (see the cache notes).
        enc, o_s, j = self._state_scan(state.reshape(n, 1, -1))
        q_all = self._q_from_scan(enc, o_s, j).squeeze(1) if q_values is None else q_values  # [N, A]
        q = q_all.gather(-1, action.unsqueeze(-1)).squeeze(-1)
        enc_next, o_next, j_next = self._state_scan(next_state.reshape(n, 1, -1))
        q_next = self._q_from_scan(enc_next, o_next, j_next).squeeze(1)
        if next_action_mask is not None and not rule.needs_next_action:
            # A terminal next state needs no feasible action: its value is not used.
            next_action_mask = next_action_mask | terminated.unsqueeze(-1)  # checked in check_transition
        next_value = rule.next_value(q_next, mask=next_action_mask, next_action=next_action, epsilon=tr.next_epsilon)
        q_new, td_error, clipped = self.td_target(q, reward, next_value, terminated)
        result = self._learn_scanned(enc, o_s, j, action, q_new, active)
        if active is None and art.max_nodes is None:  # every network learned
            return TDUpdate(q=q, target=q_new, td_error=td_error, clipped=clipped, learn=result)
        learned = result.learned
        return TDUpdate(q=q, target=q_new, td_error=torch.where(learned, td_error, 0.0), clipped=clipped & learned, learn=result)

    def _learn_scanned(
        self,
        enc: list[torch.Tensor],
        o_s: list[torch.Tensor],
        j: int,
        action: torch.Tensor,
        q_new: torch.Tensor,
        active: torch.Tensor | None,
    ) -> LearnResult:
        """:meth:`learn_target` for one presentation per network whose state was scanned.

        The state's overlaps come from the scan, the one-hot action's from the node table
        (a gather), so only the 2-dim reward channel is scanned here. Inputs are the
        validated state and internally built action/reward fields: no re-validation.
        """
        art = self.art
        n = self.n_networks
        ka, kr = self.action_channel, self.reward_channel
        enc_a = art.complement(ka, self._eye[action])  # [N, w_a]
        q_new = self.normalized_q(q_new)
        reward = torch.stack([q_new, 1.0 - q_new], dim=-1).to(art.weight.dtype)
        enc_r = art.complement(kr, reward)
        if self._action_complemented:
            o_a = art.channel_overlap(ka, enc_a.unsqueeze(1), j).squeeze(1)
        else:  # |e_a ^ w_j| = w_ja exactly (see the notes above)
            o_a = self._node_rows(j, ka).gather(2, action.view(n, 1, 1).expand(n, j + 1, 1)).squeeze(2)
        o_r = art.channel_overlap(kr, enc_r.unsqueeze(1), j).squeeze(1)
        key_before = art.cache_key()
        result = art.learn_encoded(
            [*(e.reshape(n, -1) for e in enc), enc_a, enc_r], active, [*(o.reshape(n, -1) for o in o_s), o_a, o_r],
            norms_positive=self._state_norms_positive,
        )
        self._patch_scans(result, key_before)
        return result

    @torch.no_grad()
    @keyed
    def update_sequence(
        self,
        state: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_state: torch.Tensor,
        terminated: torch.Tensor,
        next_action_mask: torch.Tensor | None = None,
        next_action: torch.Tensor | None = None,
        active: torch.Tensor | None = None,
        next_epsilon: float | torch.Tensor | None = None,
    ) -> TDUpdate:
        """``S`` transitions per network learned in order (exact sequential semantics): ``[N, S, ...]``.

        Atomic: every step's inputs are validated before any step is learned, so a bad input
        at step 2 raises with steps 0-1 not learned either; a :class:`CapacityError` at a later
        step puts the network (nodes, counts) and the random generator back as they were.

        Args:
            state: the states, ``[N, S, state_dim]``.
            action: the actions, int ``[N, S]``.
            reward: the rewards, ``[N, S]``.
            next_state: the states reached, ``[N, S, state_dim]``.
            terminated: bool ``[N, S]``.
            next_action_mask: the feasible actions at each next state, bool
                ``[N, S, n_actions]`` (None: all).
            next_action: the next actions, int ``[N, S]`` (the SARSA rules).
            active: bool ``[N, S]``, the transitions that are learned (None: all).
            next_epsilon: the exploration rate of the policy at each next state (the rules
                with ``needs_policy``): a number, one per network ``[N]``, or ``[N, S]``.

        Returns:
            The :class:`TDUpdate` of every step (``[N, S]`` tensors).

        Raises:
            ValueError: an input of the wrong shape or range (nothing is learned).
            CapacityError: a network must commit a node beyond ``max_nodes`` (nothing kept).

        Examples:
            >>> import torch
            >>> from torchrl_falcon import TDFalcon
            >>> falcon = TDFalcon(state_dim=2, n_actions=3, seed=0)
            >>> state = torch.tensor([[[0.2, 0.8], [0.3, 0.7]]])  # N=1, S=2
            >>> next_state = torch.tensor([[[0.3, 0.7], [0.4, 0.6]]])
            >>> upd = falcon.update_sequence(state, torch.tensor([[1, 2]]), torch.tensor([[0.0, 1.0]]),
            ...                              next_state, torch.tensor([[False, True]]))
            >>> upd.target, upd.learn.created, falcon.num_nodes
            (tensor([[0.0000, 0.5000]]), tensor([[True, True]]), tensor([2]))
        """
        n = self.n_networks
        if not isinstance(state, torch.Tensor) or state.dim() != 3 or state.shape[0] != n or state.shape[-1] != self.state_dim:
            shape = tuple(state.shape) if isinstance(state, torch.Tensor) else type(state).__name__
            raise ValueError(f"state has shape {shape}; expected [n_networks={n}, steps, {self.state_dim}]")
        steps = state.shape[1]
        seq = {"action": action, "reward": reward, "next_state": next_state, "terminated": terminated,
               "next_action_mask": next_action_mask, "next_action": next_action, "active": active}
        for name, x in seq.items():
            if x is not None and (not isinstance(x, torch.Tensor) or x.dim() < 2 or x.shape[0] != n or x.shape[1] != steps):
                shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
                raise ValueError(f"{name} has shape {shape}; expected [n_networks={n}, steps={steps}, ...]")

        def pick(x: torch.Tensor | None, s: int) -> torch.Tensor | None:
            return None if x is None else x[:, s]

        eps_steps: list[Any] = [None] * steps
        if next_epsilon is not None and not isinstance(next_epsilon, numbers.Real):
            try:
                eps = check_epsilon(next_epsilon)
            except ValueError as exc:
                raise ValueError(f"next_epsilon: {exc}") from None
            if eps.numel() == n * steps and eps.numel() != n:
                eps_steps = [eps.reshape(n, steps)[:, s] for s in range(steps)]
            elif eps.numel() in (1, n):  # one rate for every step (checked per step)
                eps_steps = [eps] * steps
            else:
                raise ValueError(f"next_epsilon has shape {tuple(eps.shape)}; expected a number, [n_networks={n}] or "
                                 f"[n_networks={n}, steps={steps}]")
        elif next_epsilon is not None:
            eps_steps = [next_epsilon] * steps
        transitions = [
            Transition(state[:, s], action[:, s], reward[:, s], next_state[:, s], terminated[:, s],
                       pick(next_action_mask, s), pick(next_action, s), pick(active, s), None, eps_steps[s])
            for s in range(steps)
        ]
        for tr in transitions:
            self.check_transition(tr)
        # A CapacityError (or any refusal) at step k must not keep steps 0..k-1 learned: the nodes,
        # counts and generator are put back as they were (both backends learn in these buffers).
        snap = self.art.snapshot()
        try:
            outs = [self._serve("update", tr) for tr in transitions]
        except REFUSALS:
            self.art.restore(snap)
            self._scans = []  # (keyed on the buffers: they miss anyway; dropped to free them)
            raise
        learn = LearnResult(*(torch.stack([getattr(o.learn, f) for o in outs], 1) for f in LearnResult.__dataclass_fields__))
        return TDUpdate(*(torch.stack([getattr(o, f) for o in outs], 1) for f in ("q", "target", "td_error", "clipped")), learn=learn)
