"""Fusion ART: the K-channel self-organizing network at the heart of FALCON.

Tan & Xiao, "Self-Organizing Cognitive Agents and Reinforcement Learning in Multi-Agent
Environment", section 2. Equation numbers below refer to that paper:

* (1) choice   T_j = sum_k gamma_k |x_k ^ w_jk| / (alpha_k + |w_jk|)
* (2) winner   J = argmax_j T_j (winner-take-all)
* (3) readout  x_k(new) = x_k ^ w_Jk
* (4) match    m_Jk = |x_k ^ w_Jk| / |x_k| >= rho_k, else mismatch reset of J
* (5) learning w_Jk(new) = (1 - beta_k) w_Jk + beta_k (x_k ^ w_Jk), computed as
  w + beta ((x ^ w) - w) (exactly w when x ^ w = w; exactly x ^ w when beta = 1)

``^`` is the fuzzy AND (element-wise min) and ``|.|`` the L1 norm.

Design (see docs/architecture.md for the reasons):

* **Several independent networks at once.** Every buffer has a leading network dimension
  ``N`` (``n_networks``), so one module holds e.g. one TD-FALCON per agent and all of them
  predict and learn in the same torch ops. Inputs are therefore ``[N, *batch, dim]``.
* **Growing category buffer.** The cognitive field F2 is a preallocated tensor
  ``weight[N, capacity, width]`` plus a committed count per network. Capacity doubles when
  full (amortized O(1) per new node), up to an optional hard ``max_nodes``.
* **The uncommitted node** (all-ones weights) is never stored: its overlap with any input is
  ``|x|`` and its norm the channel width, so it is appended analytically as the last column
  of every choice computation. It always resonates (its match is 1 on every channel).
* **Tie-breaking.** Equal choice values are broken uniformly at random (seeded generator)
  by default, so no node, and through it no action, is favoured by its index.
  ``tie_break="index"`` takes the lowest index instead (deterministic; used by tests that
  compare against a sequential reference).
"""

from __future__ import annotations

import functools
import itertools
import os
import random
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
from torch import nn

from torchrl_falcon.validation import (
    MAX_NETWORKS,
    MAX_WIDTH,
    NETWORKS_WHY,
    WIDTH_WHY,
    as_bool_flags,
    as_int,
    check_float_dtype,
    check_int,
    check_range,
    check_seed,
    check_unit_tensor,
    per_channel,
)

TieBreak = Literal["random", "index"]
CapacityPolicy = Literal["error", "freeze"]
LearningRule = Literal["fuzzy_and", "average", "mean"]


# The token's values: odd numbers counted from a random start (never 0, a fresh module's;
# unique in this process, and another process's start lies elsewhere in 2^56: a start from the
# OS's entropy, not the global ``random``, which a user may seed alike in several processes; a
# forked child restarts). A counter, not a random draw per value: ~0.15 us less per learning
# decision on the numba path.
def _restart_tokens() -> None:
    global _next_token
    _next_token = itertools.count(random.SystemRandom().getrandbits(55) * 2 + 1, 2).__next__


_next_token: Callable[[], int]
_restart_tokens()
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_restart_tokens)


def keyed(fn: Callable) -> Callable:
    """Compute the FusionART cache key once for a whole public call (see the cache notes).

    ``self`` is a FusionART or has one in ``.art``. Nested keyed calls reuse the outer key;
    this module's own learning, and :meth:`FusionART.mark_changed`, replace it.
    """

    @functools.wraps(fn)
    def wrapper(self: Any, *args: Any, **kwargs: Any) -> Any:
        art = self if isinstance(self, FusionART) else self.art
        if not art.pin_cache_key():
            return fn(self, *args, **kwargs)
        try:
            return fn(self, *args, **kwargs)
        finally:
            art.unpin_cache_key()

    return wrapper


# ---------------------------------------------------------------------------------------------
# Eqs. (1), (3), (4): the one torch copy of each. FusionART's generic forms and TDFalcon's
# Q-for-all-actions form compute every choice term, match and readout through these three;
# the numba backend (kernels.py) has its own compiled copy, held to the same bits by the tests.
def choice_term(gamma: float, overlap: torch.Tensor, denominator: torch.Tensor) -> torch.Tensor:
    """One channel's term of eq. (1): ``gamma_k |x_k ^ w_jk| / (alpha_k + |w_jk|)``.

    ``overlap`` is ``|x_k ^ w_jk|`` and ``denominator`` ``alpha_k + |w_jk|``, broadcastable;
    the choice value T_j is the sum of the terms in channel order (gamma_k = 0 terms left out).
    """
    return gamma * overlap / denominator


def channel_match(overlap: torch.Tensor, norm_x: torch.Tensor, norms_positive: bool = False) -> torch.Tensor:
    """Eq. (4)'s match of one channel, ``|x_k ^ w_jk| / |x_k|`` (a node passes when it is >= rho_k).

    ``|x_k| = 0`` (an all-zero input without complement coding) matches every node (1).
    ``norms_positive=True``: the caller knows ``|x_k| > 0`` and the guard is skipped (where it
    is not, 0 / 0 is nan, which fails ``>= rho`` and passes ``< rho``: callers that test
    failure with ``<`` get the guard's answer for free).
    """
    if norms_positive:
        return overlap / norm_x
    return torch.where(norm_x > 0, overlap / norm_x.clamp_min(torch.finfo(overlap.dtype).tiny), torch.ones_like(overlap))


def readout(x: torch.Tensor | None, template: torch.Tensor) -> torch.Tensor:
    """Eq. (3), a channel's readout ``x_k ^ w_Jk`` of the winner J; a channel not presented
    (``x`` None: the all-ones N) reads the template itself."""
    return template if x is None else torch.minimum(x, template)


class CapacityError(RuntimeError):
    """Raised when a network must commit a node but has reached ``max_nodes``.

    Only under ``capacity_policy="error"`` (the default); ``"freeze"`` learns nothing instead.

    Examples:
        >>> import torch
        >>> from torchrl_falcon import FusionART
        >>> art = FusionART([1], rho=1.0, max_nodes=1, seed=0)
        >>> art.learn([torch.tensor([[0.3]])]).created
        tensor([True])
        >>> art.learn([torch.tensor([[0.7]])])  # needs a second node
        Traceback (most recent call last):
            ...
        torchrl_falcon.fusion_art.CapacityError: network(s) [0] must commit a new node but hold max_nodes=1; ...
    """


#: The errors of a refused call: bad input (``ValueError`` / ``TypeError``) or a network at
#: ``max_nodes`` (:class:`CapacityError`). TDFalcon's public calls and FalconCycle put the random
#: generator back where it was when one of these is raised (nothing learned, no draw kept).
REFUSALS = (ValueError, TypeError, CapacityError)


#: Bounds on the sizes a FusionART is built with (refused with a ValueError naming the bound):
#: the preallocated node buffer ``[n_networks, initial_capacity, total_width]``, one channel's
#: width and the number of networks.
#: (The width and network bounds are validation.MAX_WIDTH and MAX_NETWORKS.)
MAX_BUFFER_BYTES = 8 * 2**30


@dataclass
class Prediction:
    """Result of :meth:`FusionART.predict` (eqs. 1-3).

    Attributes:
        winner: ``[N, *batch]`` index of the winning node; ``== num_nodes[n]`` means the
            uncommitted node won.
        committed: ``[N, *batch]`` bool, False where the uncommitted node won.
        readout: per channel, ``[N, *batch, width_k]`` = x_k ^ w_Jk (eq. 3).
        choice: ``[N, *batch]`` the winner's choice value T_J.

    Examples:
        >>> import torch
        >>> from torchrl_falcon import FusionART
        >>> art = FusionART([2, 1], rho=[0.9, 0.0], complement=[True, False], seed=0)
        >>> _ = art.learn([torch.tensor([[0.2, 0.8]]), torch.tensor([[0.7]])])
        >>> p = art.predict([torch.tensor([[0.2, 0.8]]), None])  # reward channel not presented
        >>> p.winner, p.committed
        (tensor([0]), tensor([True]))
        >>> p.readout[1]  # the winner's reward template, read out
        tensor([[0.7000]])
    """

    winner: torch.Tensor
    committed: torch.Tensor
    readout: list[torch.Tensor]
    choice: torch.Tensor


@dataclass
class LearnResult:
    """Result of one :meth:`FusionART.learn` presentation (eqs. 1, 2, 4, 5).

    Attributes:
        winner: ``[N]`` index of the node that learned (a new node's index when created).
        created: ``[N]`` bool, a new node was committed.
        learned: ``[N]`` bool, some node learned (False for inactive networks, and under
            ``capacity_policy="freeze"`` when the network was full and nothing resonated).
        resets: ``[N]`` number of mismatch resets before resonance.

    Examples:
        >>> import torch
        >>> from torchrl_falcon import FusionART
        >>> art = FusionART([2], rho=0.9, complement=True, seed=0)
        >>> art.learn([torch.tensor([[0.2, 0.8]])])
        LearnResult(winner=tensor([0]), created=tensor([True]), learned=tensor([True]), resets=tensor([0]))
    """

    winner: torch.Tensor
    created: torch.Tensor
    learned: torch.Tensor
    resets: torch.Tensor


def _complement_mask(spec: bool | Sequence[bool], dim: int, name: str) -> list[bool]:
    if isinstance(spec, bool):
        return [spec] * dim
    mask = [bool(v) for v in spec]
    if len(mask) != dim:
        raise ValueError(f"{name} must be a bool or {dim} bools (one per input dim), got {len(mask)}")
    return mask


FROZEN_PARAMS = frozenset({
    "channel_dims", "alpha", "beta", "gamma", "rho", "learning", "complement_masks", "widths", "slices",
    "total_width", "n_networks", "max_nodes", "capacity_policy", "match_tracking", "match_tracking_channel",
    "match_tracking_eps", "exact_overwrite", "tie_break", "has_mean",
})  # FusionART attributes fixed at construction


class FusionART(nn.Module):
    """K-channel fusion ART network (FALCON's F1 fields and cognitive field F2).

    Args:
        channel_dims: raw input width of each channel (before complement coding).
        alpha: choice parameters alpha_k > 0 (eq. 1), scalar or one per channel.
        beta: learning rates beta_k in [0, 1] (eq. 5) for committed nodes; an uncommitted
            node always learns with beta = 1 (it commits the input), as in the paper.
        gamma: contribution parameters gamma_k in [0, 1] summing to 1 (eq. 1).
        rho: vigilance parameters rho_k in [0, 1] (eq. 4).
        complement: per channel, complement-code the input (x -> (x, 1 - x))? A bool for
            the whole channel or a sequence of bools, one per input dim (only those dims get
            a complement).
        learning: per channel template learning of committed nodes: ``"fuzzy_and"`` is
            eq. (5); ``"average"`` is w <- (1 - beta) w + beta x (beta = 1 overwrites the
            template with the input; a choice beyond the paper, useful for the reward field
            whose fuzzy-AND box can only widen, so its lower edge, the Q readout, only falls);
            ``"mean"`` is the running mean of the inputs a node learned,
            w <- w + max(1 / n_j, beta) (x - w) with n_j the node's presentation count
            (``node_count``, saved in the state_dict); beta is the step's floor (0: the
            exact mean; > 0: the mean, then a constant rate once 1 / n_j < beta).
        channel_names: names used in error messages (default ``channel0``...).
        n_networks: number of independent networks held (leading dim of every input).
        initial_capacity: preallocated nodes per network; doubles when full.
        max_nodes: optional hard cap on committed nodes per network.
        capacity_policy: at ``max_nodes``: ``"error"`` raises :class:`CapacityError`;
            ``"freeze"`` commits nothing more (an input that only the uncommitted node would
            take is not learned; :class:`LearnResult` ``learned`` is False for it).
        match_tracking: on a mismatch reset raise the vigilance of ``match_tracking_channel``
            to ``max(rho, m + match_tracking_eps)`` for the rest of the search (off in the
            paper).
        exact_overwrite: channels (e.g. the state's): in the learning search a node whose
            match is exactly 1 on all of them but that fails another channel's vigilance is
            not reset but overwritten whole with the input (beyond the paper, issue 15). With
            match tracking such a node stops the search whatever the raised vigilance, and the
            nodes reset before it raise the vigilance as usual (the Java navigator's order:
            test resonance, else test the exact match, else reset and raise). Empty (default):
            the paper's search.
        tie_break: ``"random"`` (default) or ``"index"`` (lowest node index).
        seed: seed of the module's generator (tie-breaking).
        match_tracking_channel: the channel whose vigilance match tracking raises.
        match_tracking_eps: how far above the match the raised vigilance goes.
        validate: check every input is finite and in [0, 1] (raises ValueError).
        dtype: the floating dtype of the templates.
        device: the device of the templates (None: torch's default).

    Raises:
        ValueError: a parameter out of its range or with the wrong number of entries (the
            message names it), or a buffer beyond the size bounds.

    Examples:
        A state channel of 2 dims (complement-coded) and a 1-dim reward channel:

        >>> import torch
        >>> from torchrl_falcon import FusionART
        >>> art = FusionART([2, 1], rho=[0.9, 0.0], complement=[True, False], seed=0)
        >>> art.widths, art.num_nodes  # complement coding doubles the state channel
        ((4, 1), tensor([0]))
        >>> _ = art.learn([torch.tensor([[0.2, 0.8]]), torch.tensor([[0.7]])])
        >>> art.predict([torch.tensor([[0.2, 0.8]]), None]).readout[1]
        tensor([[0.7000]])
    """

    weight: torch.Tensor
    weight_norm: torch.Tensor
    num_nodes: torch.Tensor

    def __init__(
        self,
        channel_dims: Sequence[int],
        *,
        alpha: float | Sequence[float] = 0.001,
        beta: float | Sequence[float] = 1.0,
        gamma: float | Sequence[float] | None = None,
        rho: float | Sequence[float] = 0.0,
        complement: bool | Sequence[bool | Sequence[bool]] = False,
        learning: LearningRule | Sequence[LearningRule] = "fuzzy_and",
        channel_names: Sequence[str] | None = None,
        n_networks: int = 1,
        initial_capacity: int = 64,
        max_nodes: int | None = None,
        capacity_policy: CapacityPolicy = "error",
        match_tracking: bool = False,
        match_tracking_channel: int = 0,
        match_tracking_eps: float = 1e-3,
        exact_overwrite: Sequence[int] = (),
        tie_break: TieBreak = "random",
        seed: int | None = None,
        validate: bool = True,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        try:
            items = list(channel_dims) if not isinstance(channel_dims, (str, bytes)) else None
        except TypeError:
            items = None
        if items is None:
            raise ValueError(f"channel_dims must be a sequence of positive integer widths, got {channel_dims!r}")
        dims = [check_int(f"channel_dims[{i}]", d, 1, MAX_WIDTH, WIDTH_WHY) for i, d in enumerate(items)]
        if not dims:
            raise ValueError(f"channel_dims must be positive widths, got {list(channel_dims)}")
        # (integers only; the range checks below keep their messages)
        n_networks = as_int("n_networks", n_networks)
        if n_networks > MAX_NETWORKS:
            raise ValueError(f"n_networks={n_networks} is invalid: allowed values are an integer in 1..{MAX_NETWORKS} ({NETWORKS_WHY})")
        initial_capacity = as_int("initial_capacity", initial_capacity)
        if max_nodes is not None:
            max_nodes = as_int("max_nodes", max_nodes)
        seed = check_seed(seed)
        dtype = check_float_dtype(dtype)
        k = len(dims)
        self.channel_dims = dims
        self.channel_names = list(channel_names) if channel_names is not None else [f"channel{i}" for i in range(k)]
        if len(self.channel_names) != k:
            raise ValueError(f"channel_names needs {k} names, got {len(self.channel_names)}")

        self.alpha = per_channel("alpha", alpha, k)
        check_range("alpha", self.alpha, 0.0, None, low_inclusive=False)
        self.beta = per_channel("beta", beta, k)
        check_range("beta", self.beta, 0.0, 1.0)
        self.gamma = per_channel("gamma", gamma if gamma is not None else 1.0 / k, k)
        check_range("gamma", self.gamma, 0.0, 1.0)
        if abs(sum(self.gamma) - 1.0) > 1e-6:
            raise ValueError(f"gamma must sum to 1 (paper section 2), got {self.gamma} summing to {sum(self.gamma):.6g}")
        self.rho = per_channel("rho", rho, k)
        check_range("rho", self.rho, 0.0, 1.0)

        if isinstance(learning, str):
            learning = [learning] * k
        self.learning = tuple(learning)
        if len(self.learning) != k or any(r not in ("fuzzy_and", "average", "mean") for r in self.learning):
            raise ValueError(f"learning must be 'fuzzy_and' or 'average' (or 'mean') per channel ({k}), got {learning!r}")
        if isinstance(complement, bool):
            complement = [complement] * k
        if len(complement) != k:
            raise ValueError(f"complement needs one entry per channel ({k}), got {len(complement)}")
        self.complement_masks = tuple(
            tuple(_complement_mask(c, d, f"complement[{i}]")) for i, (c, d) in enumerate(zip(complement, dims, strict=True))
        )
        self.widths = tuple(d + sum(m) for d, m in zip(dims, self.complement_masks, strict=True))
        offsets = [0]
        for w in self.widths:
            offsets.append(offsets[-1] + w)
        self.slices = tuple(slice(offsets[i], offsets[i + 1]) for i in range(k))
        self.total_width = offsets[-1]

        if n_networks < 1:
            raise ValueError(f"n_networks must be >= 1, got {n_networks}")
        if initial_capacity < 1:
            raise ValueError(f"initial_capacity must be >= 1, got {initial_capacity}")
        if max_nodes is not None and max_nodes < 1:
            raise ValueError(f"max_nodes must be >= 1 or None, got {max_nodes}")
        if capacity_policy not in ("error", "freeze"):
            raise ValueError(f"capacity_policy must be 'error' or 'freeze', got {capacity_policy!r}")
        if tie_break not in ("random", "index"):
            raise ValueError(f"tie_break must be 'random' or 'index', got {tie_break!r}")
        if not 0 <= match_tracking_channel < k:
            raise ValueError(f"match_tracking_channel must be in 0..{k - 1}, got {match_tracking_channel}")
        if match_tracking_eps < 0:
            raise ValueError(f"match_tracking_eps must be >= 0, got {match_tracking_eps}")
        self.n_networks = int(n_networks)
        self.max_nodes = max_nodes
        self.capacity_policy = capacity_policy
        self.match_tracking = bool(match_tracking)
        self.match_tracking_channel = int(match_tracking_channel)
        self.match_tracking_eps = float(match_tracking_eps)
        self.exact_overwrite = tuple(sorted({int(c) for c in exact_overwrite}))
        if any(not 0 <= c < k for c in self.exact_overwrite):
            raise ValueError(f"exact_overwrite channels must be in 0..{k - 1}, got {list(exact_overwrite)}")
        self.tie_break = tie_break
        self.validate = validate

        cap = initial_capacity if max_nodes is None else min(initial_capacity, max_nodes)
        # Refused before the allocator sees it: a typo (an extra digit) would otherwise ask for
        # tens of GB and fail, or swap, deep inside torch.
        nbytes = n_networks * cap * self.total_width * torch.empty((), dtype=dtype).element_size()
        if nbytes > MAX_BUFFER_BYTES:
            raise ValueError(
                f"the node buffer [n_networks={n_networks}, initial_capacity={cap}, total_width={self.total_width}] "
                f"would take {nbytes / 2**30:.1f} GiB, more than the {MAX_BUFFER_BYTES // 2**30} GiB bound "
                "(torchrl_falcon.fusion_art.MAX_BUFFER_BYTES, which keeps a mistyped size from exhausting memory); "
                "lower initial_capacity (the buffer grows on demand), n_networks or the channel widths"
            )
        self.register_buffer("weight", torch.ones(n_networks, cap, self.total_width, dtype=dtype, device=device))
        self.register_buffer("weight_norm", torch.zeros(n_networks, cap, k, dtype=dtype, device=device))
        self.register_buffer("num_nodes", torch.zeros(n_networks, dtype=torch.long, device=device))
        # Random token replaced on every change this module makes to its nodes. Not in the
        # state_dict, but a buffer: whole-module weight copies (TorchRL weight sync writes
        # through ``.data``, which bumps no version counter) carry it along, so the derived
        # caches below see that the nodes changed.
        self.register_buffer("_token", torch.zeros((), dtype=torch.long, device=device), persistent=False)
        # Per-dim learning rate of committed nodes, laid out like the encoded input.
        beta_vec = torch.cat([torch.full((w,), b, dtype=dtype) for w, b in zip(self.widths, self.beta, strict=True)])
        self.register_buffer("_beta_vec", beta_vec.to(device), persistent=False)
        fuzzy = torch.cat([torch.full((w,), r == "fuzzy_and") for w, r in zip(self.widths, self.learning, strict=True)])
        self.register_buffer("_fuzzy_vec", fuzzy.to(device), persistent=False)
        self.register_buffer("_beta_one", (beta_vec == 1.0).to(device), persistent=False)
        # "mean" channels: per-node presentation counts (only when some channel uses it, so
        # the state_dict of every other configuration is unchanged).
        self.has_mean = "mean" in self.learning
        mean = torch.cat([torch.full((w,), r == "mean") for w, r in zip(self.widths, self.learning, strict=True)])
        self.register_buffer("_mean_vec", mean.to(device), persistent=False)
        if self.has_mean:
            self.register_buffer("node_count", torch.zeros(n_networks, cap, dtype=torch.long, device=device))
        self.register_buffer("_alpha_vec", torch.tensor(self.alpha, dtype=dtype, device=device), persistent=False)
        self._lease: Callable[[torch.Generator], None] | None = None  # a block-drawing user's release (lease_generator)
        self.generator = torch.Generator()
        if seed is not None:
            self.generator.manual_seed(seed)
        # Elements of the [chunk, nodes, width] min temporary of one overlap chunk: big
        # batches are scanned in cache-sized chunks instead of one [N, B, J, w] tensor.
        self.overlap_chunk_elems = 1 << 16
        self._invalidate_caches()
        self._new_token()
        self._frozen = True

    # The parameters are fixed at construction (FROZEN_PARAMS): TDFalcon's FalconSpec (and
    # with it the numba backend) and the derived per-dim vectors above are built from them, so
    # a later change would reach one path and not the other. Tuples, and no re-assignment.
    def __setattr__(self, name: str, value: Any) -> None:
        if name in FROZEN_PARAMS and self.__dict__.get("_frozen", False):
            raise AttributeError(
                f"FusionART.{name} is fixed at construction (the backends and caches are built from it); "
                f"build a new FusionART (or TDFalcon from a new TDFalconConfig) with {name}={value!r}"
            )
        super().__setattr__(name, value)

    # ------------------------------------------------------------------ the cache key
    # One mechanism for every cache derived from the node buffers, owned here: this
    # module's ``_counts``/``_jmax``/``_uniform`` (Python mirror of ``num_nodes``, no host
    # sync per call) and ``_den`` (``[N, capacity + 1, K]`` choice denominators), the torch
    # path's state scans (``TDFalcon``) and the numba backend's node tables
    # (``kernels.NumbaBackend``) each store the :meth:`cache_key` they were built at and
    # rebuild when it differs. The key holds the identity and version counter of each node
    # buffer, its memory's address, and the value of a token: an in-place change
    # (``load_state_dict``, a manual edit) bumps a counter, ``share_memory_()`` (as TorchRL's
    # multi-process collectors do) moves the memory, ``_resize``/``_apply`` replace the tensors, this
    # module's learning and every other writer (:meth:`mark_changed`: the numba backend's
    # learning) replace the token, and a whole-module copy (TorchRL weight sync writes
    # through ``.data``, also across processes through shared memory) copies the token
    # along. A write through ``.data`` of one buffer alone bumps no counter: call
    # :meth:`mark_changed` after it.
    def _invalidate_caches(self) -> None:
        self._counts_key: tuple | None = None
        self._counts: list[int] = [0] * self.n_networks
        self._jmax = 0
        self._uniform = True
        self._den: torch.Tensor | None = None
        self._den_key: tuple | None = None
        self._arange_n: torch.Tensor | None = None
        self._key_now: tuple | None = None
        self._tok_view: tuple | None = None  # (token tensor, a memoryview of it): the token's value without a torch op
        self.last_row: int | None = None  # row the last one-network commit wrote (host int)

    def _apply(self, fn: Any, recurse: bool = True) -> FusionART:
        self._invalidate_caches()
        return super()._apply(fn, recurse)

    def __getstate__(self) -> dict[str, Any]:
        # A copy's token is another tensor: the numpy view is re-taken from it. A copy's
        # generator is where the draws made one call at a time would have left it.
        self.end_lease()
        state = dict(super().__getstate__())
        state["_tok_view"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        if "generator" in state and "_generator" not in state:  # pickled before the generator's lease (a property)
            state = dict(state)
            state["_generator"] = state.pop("generator")
        state.setdefault("_lease", None)
        super().__setstate__(state)

    # ------------------------------------------------------------------ the generator
    # One stream for every random draw of this module and of the TDFalcon around it (ties,
    # epsilon-greedy). A user that draws ahead in blocks (FalconCycle: its decisions take
    # their uniforms from a pool, one torch call per many decisions) holds a lease: the
    # first other use of ``generator`` (any draw, a checkpoint's get_state) ends it, and the
    # release callback puts the generator where the draws made one call at a time would
    # have left it (torch's CPU uniform_ is serial: k draws then m equal k + m draws, and
    # leave the same state). So a stream never depends on whether draws were pooled.
    @property
    def generator(self) -> torch.Generator:
        """The module's ``torch.Generator`` (ends a pending :meth:`lease_generator` first)."""
        if self._lease is not None:
            self.end_lease()
        return self._generator

    @generator.setter
    def generator(self, value: torch.Generator) -> None:
        self.end_lease()
        self._generator = value

    def lease_generator(self, release: Callable[[torch.Generator], None]) -> torch.Generator:
        """The generator, for a user that draws ahead of its use (see the notes above): ``release``
        (pass the same object each time) is called once with the generator, at the first other use
        of :attr:`generator` (or :meth:`end_lease`), and must rewind it past exactly the draws used.
        Ends another holder's lease first."""
        if self._lease is not release:
            self.end_lease()
            self._lease = release
        return self._generator

    def end_lease(self) -> None:
        """End the pending generator lease, if any (its holder rewinds the generator)."""
        release = self.__dict__.get("_lease")
        if release is not None:
            self._lease = None
            release(self._generator)

    def _token_view(self, tok: torch.Tensor) -> Any:
        """A one-item memoryview of the (CPU) token's memory, None on another device: the
        value read and written with no torch op and no numpy scalar (~0.1 us, not ~1.5).
        Re-taken when the token's memory moved (``share_memory_()`` keeps the tensor, not its
        address: the old view would read and write freed memory)."""
        view = self._tok_view
        ptr = tok.data_ptr()
        if view is None or view[0] is not tok or view[2] != ptr:
            mv = memoryview(tok.detach().reshape(1).numpy()) if tok.device.type == "cpu" else None
            view = self._tok_view = (tok, mv, ptr)
        return view[1]

    def _new_token(self) -> int | None:
        """A fresh token; returns its value when written without a torch op (the version counters unchanged)."""
        value = _next_token()
        tok = self._buffers["_token"]
        view = self._tok_view  # (_token_view inlined: this runs once per learning decision)
        if view is None or view[0] is not tok or view[2] != tok.data_ptr():
            self._token_view(tok)
            view = self._tok_view
        if view[1] is not None:
            view[1][0] = value  # no torch op (a few us per decision on the numba path); the value is the key
            return value
        tok.fill_(value)  # bumps the token's version counter
        return None

    def _buffers_key(self) -> tuple | None:
        """Token value, then identity, version and address of each node buffer (None: do not
        cache). The token's own identity and version add nothing: its value is read from the
        current token. ``node_count`` (mean learning) adds its address: it is written in place
        with the weights, whose versions and the token tell."""
        b = self._buffers  # this module's own buffer dict (nn.Module attribute lookups cost ~0.3 us each)
        tok = b["_token"]
        view = self._tok_view  # (_token_view inlined: this runs at every keyed call)
        if view is None or view[0] is not tok or view[2] != tok.data_ptr():
            self._token_view(tok)
            view = self._tok_view
        w, wn, c = b["weight"], b["weight_norm"], b["num_nodes"]
        mv = view[1]
        try:
            key = (mv[0] if mv is not None else int(tok), id(w), w._version, w.data_ptr(), id(wn), wn._version,
                   wn.data_ptr(), id(c), c._version, c.data_ptr())
        except RuntimeError:  # inference tensors have no version counter
            return None
        if self.has_mean:
            key += (b["node_count"].data_ptr(),)
        return key

    def cache_key(self) -> tuple | None:
        """The key of every cache derived from the node buffers (see the notes above; None: do
        not cache). Computed once per keyed public call, else now."""
        return self._key_now if self._key_now is not None else self._buffers_key()

    def mark_changed(self, key: tuple | None = None) -> tuple | None:
        """Declare that the node buffers were changed by another writer (the numba backend's
        learning, a write through ``.data``): every derived cache misses at its next use.
        Returns the new :meth:`cache_key`. ``key``: the cache key the writer read before
        writing, when its writes replaced no buffer and bumped no version counter (raw
        pointer writes): the new key is then that key with the new token (no recomputation)."""
        value = self._new_token()
        key = (value, *key[1:]) if key is not None and value is not None else self._buffers_key()
        if self._key_now is not None:  # inside a keyed call: its key follows
            self._key_now = key
        return key

    def pin_cache_key(self) -> bool:
        """Compute the cache key once for a whole call (:func:`keyed`); False if already pinned."""
        if self._key_now is not None:
            return False
        self._key_now = self._buffers_key()
        return True

    def unpin_cache_key(self) -> None:
        self._key_now = None

    def sync_counts(self) -> int:
        """Largest committed count (refreshing the Python mirror of ``num_nodes`` if stale)."""
        key = self.cache_key()
        if key is None or key != self._counts_key:
            self._set_counts(self.num_nodes.tolist())
            self._counts_key = key
        return self._jmax

    def _set_counts(self, counts: list[int]) -> None:
        self._counts = counts
        self._jmax = max(counts)
        self._uniform = min(counts) == self._jmax

    def _stamp(self) -> None:
        """After this module's own edit (mirror and den table already updated): new token, restamp."""
        self._new_token()
        key = self._buffers_key()
        self._counts_key = key
        self._den_key = key
        if self._key_now is not None:
            self._key_now = key

    def _den_table(self) -> torch.Tensor:
        """``[N, capacity + 1, K]`` choice denominators alpha_k + |w_jk| (see the cache notes)."""
        key = self.cache_key()
        if key is None or key != self._den_key or self._den is None:
            n, cap, k = self.weight_norm.shape
            rows = torch.arange(cap + 1, device=self.device)
            committed = (rows < self.num_nodes.unsqueeze(1)).unsqueeze(-1)  # [N, cap+1, 1]
            norms = torch.cat([self.weight_norm, self.weight_norm.new_zeros(n, 1, k)], dim=1)
            widths = torch.tensor(self.widths, dtype=self.weight.dtype, device=self.device)
            eff = torch.where(committed, norms, widths)
            # Same scalar-plus-tensor op per channel as the plain computation (bitwise equal).
            self._den = torch.stack([self.alpha[c] + eff[..., c] for c in range(k)], dim=-1)
            self._den_key = key
        return self._den

    def network_index(self) -> torch.Tensor:
        if self._arange_n is None or self._arange_n.device != self.device:
            self._arange_n = torch.arange(self.n_networks, device=self.device)
        return self._arange_n

    # ------------------------------------------------------------------ properties
    @property
    def capacity(self) -> int:
        """Nodes preallocated per network (committed or not)."""
        return self.weight.shape[1]

    @property
    def num_channels(self) -> int:
        return len(self.channel_dims)

    @property
    def device(self) -> torch.device:
        return self.weight.device

    def channel_weight(self, k: int) -> torch.Tensor:
        """``[N, capacity, width_k]`` view of channel ``k``'s templates (rows past ``num_nodes`` are ones)."""
        return self.weight[..., self.slices[k]]

    # ------------------------------------------------------------------ encoding
    def encode(self, k: int, x: torch.Tensor) -> torch.Tensor:
        """Validate channel ``k``'s raw input ``[N, *batch, dim_k]`` and complement-code it."""
        name = self.channel_names[k]
        if not isinstance(x, torch.Tensor):
            raise ValueError(f"{name} input must be a torch.Tensor, got {type(x).__name__}")
        if x.dim() < 2 or x.shape[0] != self.n_networks or x.shape[-1] != self.channel_dims[k]:
            raise ValueError(
                f"{name} input has shape {tuple(x.shape)}; expected [n_networks={self.n_networks}, *batch, "
                f"{self.channel_dims[k]}]"
            )
        if self.validate:
            check_unit_tensor(name, x)
        return self.complement(k, x)

    def complement(self, k: int, x: torch.Tensor) -> torch.Tensor:
        """Complement-code channel ``k``'s raw input (no checks: :meth:`encode` without validation)."""
        w = self.weight
        if x.dtype != w.dtype or x.device != w.device:
            x = x.to(device=w.device, dtype=w.dtype)
        mask = self.complement_masks[k]
        if not any(mask):
            return x
        if all(mask):
            return torch.cat([x, 1.0 - x], dim=-1)
        idx = torch.tensor([i for i, m in enumerate(mask) if m], device=x.device)
        return torch.cat([x, 1.0 - x.index_select(-1, idx)], dim=-1)

    def encode_all(self, inputs: Sequence[torch.Tensor | None], batch_shape: torch.Size | None = None) -> list[torch.Tensor]:
        """Encode every channel; ``None`` means "not presented": all ones (the paper's N)."""
        if len(inputs) != self.num_channels:
            raise ValueError(f"expected {self.num_channels} channel inputs ({self.channel_names}), got {len(inputs)}")
        encoded: list[torch.Tensor | None] = [None if x is None else self.encode(k, x) for k, x in enumerate(inputs)]
        shapes = {tuple(e.shape[:-1]) for e in encoded if e is not None}
        if batch_shape is not None:
            shapes.add((self.n_networks, *batch_shape))
        if len(shapes) != 1:
            raise ValueError(f"channel inputs disagree on their leading shape [n_networks, *batch]: {sorted(shapes)}")
        lead = shapes.pop()
        return [
            e if e is not None else torch.ones(*lead, self.widths[k], dtype=self.weight.dtype, device=self.device)
            for k, e in enumerate(encoded)
        ]

    # ------------------------------------------------------------------ eq. (1)
    def channel_overlap(self, k: int, xk: torch.Tensor, n_cols: int | None = None) -> torch.Tensor:
        """|x_k ^ w_jk| for every node, uncommitted last: ``[N, *batch, J + 1]``.

        ``xk`` is an encoded input ``[N, *batch, width_k]``; ``J = n_cols`` (default: the
        largest committed count) committed columns are scanned.
        """
        jmax = self.sync_counts()
        j = jmax if n_cols is None else n_cols
        n, *batch, w = xk.shape
        flat = xk.reshape(n, -1, w)
        # Rows past a network's count are all ones (the uncommitted template), and
        # min(x, 1) = x: when row J exists and J is the largest count, scanning it gives the
        # uncommitted column |x ^ 1| = |x| bitwise as flat.sum(-1) does, without a cat.
        spare = j == jmax and j < self.capacity
        rows = j + 1 if spare else j
        overlap = self.min_sum(flat, self.weight[:, :rows, self.slices[k]])  # [N, B, rows]
        if not spare:
            overlap = torch.cat([overlap, flat.sum(-1, keepdim=True)], dim=-1)
        return overlap.reshape(n, *batch, j + 1)

    def min_sum(self, flat: torch.Tensor, wk: torch.Tensor) -> torch.Tensor:
        """``sum(min(x, w))`` of queries ``[N, B, w]`` against nodes ``[N, J, w]``: ``[N, B, J]``.

        The plain broadcast ``minimum(x[:, :, None], w[:, None]).sum(-1)``, run in chunks of
        whole networks or of queries so the min temporary stays about
        ``overlap_chunk_elems`` elements. Each output is the same row reduction in every
        chunking, so the result is bitwise the unchunked one.
        """
        n, b, w = flat.shape
        j = wk.shape[1]
        per_net = b * j * w
        budget = self.overlap_chunk_elems
        if n * per_net <= budget or j == 0:
            return torch.minimum(flat.unsqueeze(2), wk.unsqueeze(1)).sum(-1)
        out = torch.empty(n, b, j, dtype=flat.dtype, device=flat.device)
        if per_net <= budget:
            step = max(1, budget // per_net)
            for i in range(0, n, step):
                torch.sum(torch.minimum(flat[i : i + step].unsqueeze(2), wk[i : i + step].unsqueeze(1)), -1, out=out[i : i + step])
            return out
        step = max(1, budget // (j * w))
        for i in range(n):
            wi = wk[i].unsqueeze(0)
            for s0 in range(0, b, step):
                torch.sum(torch.minimum(flat[i, s0 : s0 + step].unsqueeze(1), wi), -1, out=out[i, s0 : s0 + step])
        return out

    def node_norms(self, n_cols: int | None = None) -> torch.Tensor:
        """|w_jk| for every node, uncommitted (norm = width) last: ``[N, J + 1, K]``."""
        j = self.sync_counts() if n_cols is None else n_cols
        unc = torch.tensor(self.widths, dtype=self.weight.dtype, device=self.device).expand(self.n_networks, 1, -1)
        return torch.cat([self.weight_norm[:, :j], unc], dim=1)

    def denominators(self, j: int) -> torch.Tensor:
        """``[N, J + 1, K]`` alpha_k + |w_jk|, uncommitted (alpha_k + width_k) in column J.

        Read from the cached table when ``J`` is the largest count (its row J is the
        uncommitted node's); otherwise built like the plain formula.
        """
        if j == self.sync_counts():
            return self._den_table()[:, : j + 1]
        norms = self.node_norms(j)
        return torch.stack([self.alpha[c] + norms[..., c] for c in range(self.num_channels)], dim=-1)

    def valid_columns(self, n_cols: int | None = None) -> torch.Tensor:
        """``[N, J + 1]`` bool: committed nodes of each network, and the uncommitted one."""
        j = self.sync_counts() if n_cols is None else n_cols
        cols = torch.arange(j + 1, device=self.device)
        return (cols < self.num_nodes.unsqueeze(1)) | (cols == j)

    def _all_columns_valid(self, j: int) -> bool:
        """Every column 0..J is a node of every network (all counts equal J)."""
        return self._uniform and j == self.sync_counts()

    def choice_from_overlaps(
        self,
        overlaps: Sequence[torch.Tensor],
        gamma: Sequence[float] | None = None,
        n_cols: int | None = None,
    ) -> torch.Tensor:
        """Eq. (1) from per-channel overlaps ``[N, *batch, J + 1]`` (broadcastable).

        Columns that are not committed nodes of a network get ``-inf``.
        """
        gamma = self.gamma if gamma is None else gamma
        j = self.sync_counts() if n_cols is None else n_cols
        den = self.denominators(j)  # [N, J+1, K]
        t: torch.Tensor | None = None
        for k, ok in enumerate(overlaps):
            if gamma[k] == 0.0:
                continue
            term = choice_term(gamma[k], ok, den[..., k].reshape(self.n_networks, *([1] * (ok.dim() - 2)), j + 1))
            t = term if t is None else t + term
        if t is None:
            raise ValueError("every channel has gamma = 0; at least one channel must contribute to the choice")
        return self.mask_invalid(t, j)

    def mask_invalid(self, t: torch.Tensor, j: int) -> torch.Tensor:
        """``-inf`` in the columns of ``t [N, ..., J + 1]`` that are not nodes of a network."""
        if self._all_columns_valid(j):
            return t
        valid = self.valid_columns(j).reshape(self.n_networks, *([1] * (t.dim() - 2)), j + 1)
        return t.masked_fill(~valid, float("-inf"))

    @keyed
    def choice(self, inputs: Sequence[torch.Tensor | None]) -> torch.Tensor:
        """Eq. (1): choice values ``[N, *batch, J + 1]`` of raw inputs (None = all ones)."""
        enc = self.encode_all(inputs)
        j = self.sync_counts()
        return self.choice_from_overlaps([self.channel_overlap(k, e, j) for k, e in enumerate(enc)], n_cols=j)

    # ------------------------------------------------------------------ eq. (2)
    def argmax_ties(self, t: torch.Tensor) -> torch.Tensor:
        """Winner-take-all over the last dim (eq. 2) with the module's tie-breaking."""
        if self.tie_break == "index":
            return t.argmax(-1)  # torch returns the first maximal index
        best, winner = t.max(-1)  # values and the first maximal index
        is_max = t == best.unsqueeze(-1)
        # One host read: some row is tied iff there are more maxima than rows.
        if int(is_max.sum()) <= best.numel():
            return winner
        tied = is_max.sum(-1) > 1
        keys = torch.rand(t.shape, generator=self.generator).to(t.device)
        random_winner = keys.masked_fill(~is_max, -1.0).argmax(-1)
        return torch.where(tied, random_winner, winner)

    # ------------------------------------------------------------------ predict, eqs. (1)-(3)
    def gather_nodes(self, winner: torch.Tensor, j: int) -> torch.Tensor:
        """Templates ``[N, *batch, total_width]`` of winners (index ``j`` = uncommitted: ones)."""
        n = self.n_networks
        flat = winner.reshape(n, -1)
        padded = torch.cat([self.weight[:, :j], torch.ones_like(self.weight[:, :1])], dim=1)  # [N, J+1, W]
        rows = torch.gather(padded, 1, flat.unsqueeze(-1).expand(-1, -1, self.total_width))
        return rows.reshape(*winner.shape, self.total_width)

    @torch.no_grad()
    @keyed
    def predict(self, inputs: Sequence[torch.Tensor | None]) -> Prediction:
        """Predicting mode (paper 2.1): choice (1), competition (2), readout (3).

        Channels given as ``None`` are not presented (all-ones N); every committed node and
        the uncommitted node compete.

        Args:
            inputs: one raw input per channel, ``[N, *batch, dim_k]`` in [0, 1]; ``None``
                for a channel not presented (its readout is then the winner's template).

        Returns:
            The :class:`Prediction` (winner, committed, readout per channel, choice).

        Raises:
            ValueError: an input of the wrong shape, or (``validate``) outside [0, 1].

        Examples:
            >>> import torch
            >>> from torchrl_falcon import FusionART
            >>> art = FusionART([2], rho=0.9, complement=True, seed=0)
            >>> _ = art.learn([torch.tensor([[0.2, 0.8]])])
            >>> _ = art.learn([torch.tensor([[0.9, 0.1]])])
            >>> p = art.predict([torch.tensor([[[0.2, 0.8], [0.85, 0.1]]])])  # a batch of 2
            >>> p.winner, p.committed
            (tensor([[0, 1]]), tensor([[True, True]]))
            >>> p.readout[0].shape  # [N, batch, complement-coded width]
            torch.Size([1, 2, 4])
        """
        enc = self.encode_all(inputs)
        j = self.sync_counts()
        t = self.choice_from_overlaps([self.channel_overlap(k, e, j) for k, e in enumerate(enc)], n_cols=j)
        winner = self.argmax_ties(t)
        rows = self.gather_nodes(winner, j)
        out = [readout(e, rows[..., self.slices[k]]) for k, e in enumerate(enc)]
        committed = winner < j
        lead = (self.n_networks,) + (1,) * (winner.dim() - 1)
        # Public index of the uncommitted node is each network's own count.
        index = torch.where(committed, winner, self.num_nodes.reshape(lead).expand_as(winner))
        return Prediction(index, committed, out, t.gather(-1, winner.unsqueeze(-1)).squeeze(-1))

    # ------------------------------------------------------------------ learn, eqs. (1), (2), (4), (5)
    def _search_order(self, t: torch.Tensor) -> torch.Tensor:
        """Node indices by descending choice, ties by the tie-break rule: ``[N, *batch, J + 1]``."""
        if self.tie_break == "index":
            return torch.sort(t, dim=-1, descending=True, stable=True).indices
        perm = torch.argsort(torch.rand(t.shape, generator=self.generator).to(t.device), dim=-1)
        order = torch.sort(t.gather(-1, perm), dim=-1, descending=True, stable=True).indices
        return perm.gather(-1, order)

    @keyed
    def resonance_search(
        self,
        enc: Sequence[torch.Tensor],
        rho: Sequence[float] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, int]:
        """The paper's sequential search (2.2), vectorized over nodes and networks.

        ``enc``: encoded inputs ``[N, *batch, width_k]`` (each presentation is searched
        independently against the current nodes; nothing is learned here). Nodes are
        tried in order of decreasing T; a node resonates when every channel passes eq. (4);
        the first resonating node wins and the uncommitted node always resonates. Returns
        ``(winner [N, *batch] in 0..J with J = uncommitted, resets [N, *batch], J)``.

        Exactness: "try in order, reset on failure, stop at the first success" equals "the
        first position in the sorted order whose node passes". With match tracking the
        vigilance at a position is ``max(rho, max over earlier positions of m + eps)``: every
        earlier node was reset, so an exclusive cumulative max gives it.
        """
        rho = self.rho if rho is None else rho
        j = self.sync_counts()
        overlaps = [self.channel_overlap(k, e, j) for k, e in enumerate(enc)]  # each [N, *batch, J+1]
        t = self.choice_from_overlaps(overlaps, n_cols=j)
        if not self.match_tracking:
            winner, resets = self._first_resonating(t, enc, overlaps, rho, j)
        else:
            winner, resets, _ = self._sorted_search(t, enc, overlaps, rho, j)
        return winner, resets, j

    def _sorted_search(
        self,
        t: torch.Tensor,
        enc: Sequence[torch.Tensor],
        overlaps: Sequence[torch.Tensor],
        rho: Sequence[float],
        j: int,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The search by sorting (any vigilance rule, match tracking included): ``(winner, resets, over)``.

        ``over [N, ...]``: with ``exact_overwrite`` channels, the winner is a node matching
        them exactly (m = 1) that fails the (possibly raised) vigilance of a channel, to be
        overwritten (None when the option is off). Such a node ends the search where it
        stands in the order; the nodes ahead of it were reset (and raised the vigilance).
        """
        order = self._search_order(t)  # [N, *batch, J+1]
        passes = torch.ones_like(t, dtype=torch.bool)
        exact: torch.Tensor | None = None
        for k, ok in enumerate(overlaps):
            match = channel_match(ok, enc[k].sum(-1, keepdim=True)).gather(-1, order)
            if k in self.exact_overwrite:
                e = match >= 1.0
                exact = e if exact is None else exact & e
            if self.match_tracking and k == self.match_tracking_channel:
                raised = torch.cummax(match + self.match_tracking_eps, dim=-1).values
                raised = torch.cat([torch.full_like(raised[..., :1], -1.0), raised[..., :-1]], dim=-1)
                vigilance = raised.clamp_min(rho[k])
                passes &= match >= vigilance
            elif rho[k] > 0:
                passes &= match >= rho[k]
        sorted_t = t.gather(-1, order)
        valid = sorted_t > float("-inf")  # a node of this network
        passes &= valid
        if exact is not None:
            exact = exact & ~passes & valid & (order != j)
            passes |= exact
        passes |= order == j  # the uncommitted node always resonates
        first = passes.to(torch.int8).argmax(-1)  # first True
        winner = order.gather(-1, first.unsqueeze(-1)).squeeze(-1)
        over = None if exact is None else exact.gather(-1, first.unsqueeze(-1)).squeeze(-1)
        return winner, first, over

    def _matches(
        self, enc: Sequence[torch.Tensor], overlaps: Sequence[torch.Tensor], rho: Sequence[float], norms_positive: bool = False
    ) -> torch.Tensor | None:
        """``[N, *batch, J + 1]`` bool: every channel passes its vigilance (eq. 4); None if all pass.

        ``norms_positive``: the caller knows every |x_k| > 0 (then the guard for |x| = 0,
        which does not change the quotient of a positive norm, is skipped).
        """
        passes: torch.Tensor | None = None
        for k, ok in enumerate(overlaps):
            if rho[k] <= 0:
                continue  # match >= 0 always holds
            p = channel_match(ok, enc[k].sum(-1, keepdim=True), norms_positive) >= rho[k]
            passes = p if passes is None else passes & p
        return passes

    def _first_resonating(
        self,
        t: torch.Tensor,
        enc: Sequence[torch.Tensor],
        overlaps: Sequence[torch.Tensor],
        rho: Sequence[float],
        j: int,
        norms_positive: bool = False,
        overwrite: bool = False,
    ) -> Any:
        """The search without match tracking, without sorting: ``(winner, resets)``.

        ``overwrite=True`` returns ``(winner, resets, over)``: with ``exact_overwrite``
        channels, a node matching them exactly (m = 1) but failing another channel's
        vigilance is a candidate too, and ``over [N, ...]`` says the winner is such a node
        (None when the option is off).

        Without match tracking the vigilance does not change during the search, so the
        first resonating node in the search order is the best resonating node under that
        order's key (T descending, then the tie-break key), and the resets are the nodes
        ranked ahead of it. ``random`` draws the same keys as the sorting search
        (``rand(t.shape)``: a lower key is tried first); equal keys, which that search's
        unstable argsort leaves in an unspecified order, go by index here (two tied nodes
        drawing one 24-bit float32 key: probability about 6e-8 per tied pair).
        """
        passes = self._matches(enc, overlaps, rho, norms_positive)
        exact = None
        if self.exact_overwrite and passes is not None:
            for c in self.exact_overwrite:
                e = channel_match(overlaps[c], enc[c].sum(-1, keepdim=True), norms_positive) >= 1.0
                exact = e if exact is None else exact & e
            exact = exact & ~passes
            exact[..., j] = False
            passes = passes | exact
        if passes is None:
            cand_t = t
        else:
            passes[..., j] = True  # the uncommitted node always resonates
            cand_t = t.masked_fill(~passes, float("-inf"))  # invalid columns are -inf already
        best = cand_t.amax(-1, keepdim=True)  # finite: the uncommitted node competes
        cand = cand_t == best
        idx = torch.arange(j + 1, device=t.device)
        if self.tie_break == "index":
            winner = cand.to(torch.int8).argmax(-1)  # first maximal index
            w = winner.unsqueeze(-1)
            ahead = (t > best) | ((t == best) & (idx < w))
        else:
            keys = torch.rand(t.shape, generator=self.generator).to(t.device)
            winner = keys.masked_fill(~cand, 2.0).argmin(-1)  # lowest key; equal keys: first index
            w = winner.unsqueeze(-1)
            kw = keys.gather(-1, w)
            ahead = (t > best) | ((t == best) & ((keys < kw) | ((keys == kw) & (idx < w))))
        if not overwrite:
            return winner, ahead.sum(-1)
        over = None if exact is None else exact.gather(-1, winner.unsqueeze(-1)).squeeze(-1)
        return winner, ahead.sum(-1), over

    # ------------------------------------------------------------------ eq. (5): the one torch copy
    def learning_target(self, x: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
        """Eq. (5)'s target per dim: ``x ^ w`` (fuzzy AND) or ``x`` ("average"/"mean")."""
        return torch.where(self._fuzzy_vec, torch.minimum(x, old), x)

    def mean_beta(self, n_new: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
        """"mean" learning's rate: ``max(1 / n_j, beta)`` on its dims (``n_j`` presentations), beta elsewhere."""
        return torch.where(self._mean_vec, torch.maximum(1.0 / n_new, beta), beta)

    @staticmethod
    def learning_step(old: torch.Tensor, target: torch.Tensor, beta: torch.Tensor, beta_one: torch.Tensor | None = None) -> torch.Tensor:
        """Eq. (5) as ``w + beta (target - w)``: no drift when target = w (``(1 - beta) w + beta w``
        can move w by an ulp); beta = 1 gives the target exactly."""
        return torch.where(beta == 1.0 if beta_one is None else beta_one, target, old + beta * (target - old))

    def ensure_capacity(self, needed: int) -> None:
        """Grow the category buffer (doubling) so every network can hold ``needed`` nodes."""
        cap = self.capacity
        if needed <= cap:
            return
        new_cap = max(needed, 2 * cap)
        if self.max_nodes is not None:
            new_cap = min(new_cap, self.max_nodes)
        self._resize(new_cap)

    def reserve(self, capacity: int) -> None:
        """Preallocate node rows so every network can hold ``capacity`` nodes without growing.

        Never shrinks (committed rows are kept) and never exceeds ``max_nodes``: a
        ``capacity`` above it raises ``ValueError``. Use it before a run whose buffers must
        keep a fixed shape (multi-process weight sync) or to avoid regrowth copies.
        """
        capacity = int(capacity)
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        if self.max_nodes is not None and capacity > self.max_nodes:
            raise ValueError(f"capacity {capacity} exceeds max_nodes={self.max_nodes}; reserve at most max_nodes rows")
        if capacity > self.capacity:
            self._resize(capacity)

    def _resize(self, new_cap: int) -> None:
        n, cap, w = self.weight.shape
        keep = min(cap, new_cap)
        weight = torch.ones(n, new_cap, w, dtype=self.weight.dtype, device=self.device)
        weight[:, :keep] = self.weight[:, :keep]
        norm = torch.zeros(n, new_cap, self.num_channels, dtype=self.weight.dtype, device=self.device)
        norm[:, :keep] = self.weight_norm[:, :keep]
        self.weight = weight
        self.weight_norm = norm
        if self.has_mean:
            count = torch.zeros(n, new_cap, dtype=torch.long, device=self.device)
            count[:, :keep] = self.node_count[:, :keep]
            self.node_count = count
        self._den = None
        self._den_key = None
        self._new_token()
        if self._key_now is not None:  # inside a keyed call: its key follows the new tensors
            self._key_now = self._buffers_key()

    def snapshot(self) -> dict[str, Any]:
        """A copy of everything learning and drawing change (node buffers, counts, generator) for
        :meth:`restore`: a caller that must undo a partly done run of learning steps when a later
        one raises (``TDFalcon.update_sequence`` is atomic)."""
        snap: dict[str, Any] = {
            "weight": self.weight.clone(), "weight_norm": self.weight_norm.clone(), "num_nodes": self.num_nodes.clone(),
            "generator": self.generator.get_state(),
        }
        if self.has_mean:
            snap["node_count"] = self.node_count.clone()
        return snap

    @torch.no_grad()
    def restore(self, snap: dict[str, Any]) -> None:
        """Put the module back to a :meth:`snapshot` (same capacity, nodes, counts and generator).

        Every cache keyed on the buffers misses afterwards (the copies bump the version counters
        and the token is replaced), the numba backend's tables included."""
        cap = snap["weight"].shape[1]
        if cap != self.capacity:
            self._resize(cap)  # a grown buffer back to the rows it had (same tensors otherwise)
        self.weight.copy_(snap["weight"])
        self.weight_norm.copy_(snap["weight_norm"])
        self.num_nodes.copy_(snap["num_nodes"])
        if self.has_mean:
            self.node_count.copy_(snap["node_count"])
        self._set_counts(self.num_nodes.tolist())
        self._den = None
        self._den_key = None
        self.last_row = None
        self.mark_changed()
        self.generator.set_state(snap["generator"])

    @torch.no_grad()
    @keyed
    def learn(self, inputs: Sequence[torch.Tensor | None], active: torch.Tensor | None = None) -> LearnResult:
        """Learning mode (paper 2.2): one presentation ``[N, dim_k]`` per network.

        Choice over all channels (1), search with vigilance and mismatch reset (2, 4),
        template learning (5). ``active`` ``[N]`` bool selects the networks that learn.

        Args:
            inputs: one raw (not complement-coded) input per channel, ``[N, dim_k]`` in
                [0, 1]; ``None`` for a channel not presented.
            active: bool ``[N]``, the networks that learn (None: all).

        Returns:
            The :class:`LearnResult` (``[N]`` tensors: winner, created, learned, resets).

        Raises:
            ValueError: an input of the wrong shape, or (``validate``) outside [0, 1].
            CapacityError: a network must commit a node beyond ``max_nodes``.

        Examples:
            >>> import torch
            >>> from torchrl_falcon import FusionART
            >>> art = FusionART([2], rho=0.9, complement=True, seed=0)
            >>> art.learn([torch.tensor([[0.2, 0.8]])]).created  # the first node
            tensor([True])
            >>> art.learn([torch.tensor([[0.25, 0.8]])]).winner  # close: node 0 learns it
            tensor([0])
            >>> r = art.learn([torch.tensor([[0.9, 0.1]])])  # far: a new node
            >>> r.winner, r.created, art.num_nodes
            (tensor([1]), tensor([True]), tensor([2]))
        """
        enc = self.encode_all(inputs)
        if enc[0].dim() != 2:
            raise ValueError(
                f"learn takes one presentation per network, inputs [n_networks, dim]; got leading shape "
                f"{tuple(enc[0].shape[:-1])} (use learn_sequence for several)"
            )
        return self.learn_encoded(enc, active)

    def learn_encoded(
        self,
        enc: Sequence[torch.Tensor],
        active: torch.Tensor | None = None,
        overlaps: Sequence[torch.Tensor] | None = None,
        norms_positive: bool = False,
    ) -> LearnResult:
        """:meth:`learn` on encoded inputs ``[N, width_k]``, optionally with their overlaps ``[N, J + 1]``."""
        n = self.n_networks
        all_active = active is None
        if all_active:
            active = torch.ones(n, dtype=torch.bool, device=self.device)
        else:
            active = as_bool_flags("active", active).to(self.device).reshape(n)
        j = self.sync_counts()
        if overlaps is None:
            overlaps = [self.channel_overlap(k, e, j) for k, e in enumerate(enc)]
        t = self.choice_from_overlaps(overlaps, n_cols=j)
        if self.match_tracking:
            winner, resets, over = self._sorted_search(t, enc, overlaps, self.rho, j)
        else:
            winner, resets, over = self._first_resonating(t, enc, overlaps, self.rho, j, norms_positive, overwrite=True)
        self.last_row = None
        if n == 1:
            return self._commit_one(enc, winner, resets, j, None if all_active else active, over)
        uncommitted = winner == j
        counts = self.num_nodes
        if self.max_nodes is None:
            blocked = None
            create = uncommitted if all_active else uncommitted & active
            learned = active
            any_create = bool(create.any())
        else:
            full = counts >= self.max_nodes
            blocked = uncommitted & active & full
            create = uncommitted & active & ~full
            learned = active & ~blocked
            any_blocked, any_create = torch.stack((blocked.any(), create.any())).tolist()
            if any_blocked and self.capacity_policy == "error":
                nets = blocked.nonzero().flatten().tolist()
                raise CapacityError(
                    f"network(s) {nets} must commit a new node but hold max_nodes={self.max_nodes}; raise max_nodes, "
                    "raise vigilance-free generalization (lower rho), or set capacity_policy='freeze'"
                )
        new_counts = (counts + create.long()).tolist() if any_create else None
        if new_counts is not None:
            self.ensure_capacity(max(new_counts))
        row = torch.where(uncommitted, counts, winner)  # a new node goes to index num_nodes
        rowc = row.clamp_max(self.capacity - 1)
        ar = self.network_index()
        x = torch.cat(list(enc), dim=-1)  # [N, W]
        cur = self.weight[ar, rowc]
        old = torch.where(uncommitted.unsqueeze(-1), torch.ones_like(cur), cur)
        beta = torch.where(uncommitted.unsqueeze(-1), torch.ones_like(self._beta_vec), self._beta_vec)
        target = self.learning_target(x, old)
        if over is not None:  # exact_overwrite: the node takes the input whole
            target = torch.where(over.unsqueeze(-1), x, target)
            beta = torch.where(over.unsqueeze(-1), torch.ones_like(beta), beta)
        if self.has_mean:
            n_old = self.node_count[ar, rowc]
            fresh = uncommitted if over is None else uncommitted | over
            n_new = torch.where(fresh, torch.ones_like(n_old), n_old + 1)
            beta = self.mean_beta(n_new.to(x.dtype).unsqueeze(-1), beta)  # [N, W]: 1 for a new node
        new = self.learning_step(old, target, beta)
        norms = torch.stack([new[:, sl].sum(-1) for sl in self.slices], dim=-1)
        den = self._den_table()  # valid for the buffers before this write
        den_new = torch.stack([self.alpha[c] + norms[:, c] for c in range(self.num_channels)], dim=-1)
        every = all_active and blocked is None
        if not every:
            # Networks that do not learn write their row back unchanged (no host sync).
            keep = ~learned.unsqueeze(-1)
            new = torch.where(keep, cur, new)
            norms = torch.where(keep, self.weight_norm[ar, rowc], norms)
            den_new = torch.where(keep, den[ar, rowc], den_new)
        self.weight[ar, rowc] = new
        self.weight_norm[ar, rowc] = norms
        den[ar, rowc] = den_new
        if self.has_mean:
            self.node_count[ar, rowc] = n_new if every else torch.where(learned, n_new, n_old)
        if new_counts is not None:
            self.num_nodes += create.long()
            self._set_counts(new_counts)
        self._stamp()
        if every:
            return LearnResult(winner=row, created=create, learned=learned, resets=resets)
        return LearnResult(
            winner=torch.where(learned, row, torch.full_like(row, -1)),
            created=create,
            learned=learned,
            resets=torch.where(learned, resets, torch.zeros_like(resets)),
        )

    def _commit_one(
        self, enc: Sequence[torch.Tensor], winner: torch.Tensor, resets: torch.Tensor, j: int, active: torch.Tensor | None,
        over: torch.Tensor | None = None,
    ) -> LearnResult:
        """Eq. (5) for a single network: host reads of the winner (and ``active``), Python branches.

        The same arithmetic and outcomes as the batched commit: a new node takes
        ``1 ^ x = x`` (beta = 1), a resonating node ``(1 - beta) w + beta target``; an inactive
        network, or one at ``max_nodes`` under ``"freeze"`` that only the uncommitted node
        takes, learns nothing.
        """
        w = int(winner)
        created = w == j
        is_active = active is None or bool(active[0])
        blocked = is_active and created and self.max_nodes is not None and self._counts[0] >= self.max_nodes
        if not is_active or blocked:
            if blocked and self.capacity_policy == "error":
                raise CapacityError(
                    f"network(s) [0] must commit a new node but hold max_nodes={self.max_nodes}; raise max_nodes, "
                    "raise vigilance-free generalization (lower rho), or set capacity_policy='freeze'"
                )
            self._stamp()
            self.last_row = -1
            no = torch.zeros_like(winner, dtype=torch.bool)
            return LearnResult(winner=torch.full_like(winner, -1), created=no, learned=no.clone(), resets=torch.zeros_like(resets))
        x = torch.cat(list(enc), dim=-1)[0]  # [W]
        if created or (over is not None and bool(over[0])):  # a new node, or exact_overwrite: the input whole
            row = self._counts[0] if created else w
            if created:
                self.ensure_capacity(row + 1)
            new = x
            n_new = 1
        else:
            row = w
            old = self.weight[0, row]
            target = self.learning_target(x, old)
            beta, beta_one = self._beta_vec, self._beta_one
            if self.has_mean:
                n_new = int(self.node_count[0, row]) + 1
                beta = self.mean_beta(torch.tensor(n_new, dtype=x.dtype, device=x.device), beta)
                beta_one = None
            new = self.learning_step(old, target, beta, beta_one)
        norms = torch.stack([new[sl].sum(-1) for sl in self.slices], dim=-1)
        den = self._den_table()
        self.weight[0, row] = new
        self.weight_norm[0, row] = norms
        den[0, row] = self._alpha_vec + norms  # = alpha_k + |w_k| per channel, bitwise
        if self.has_mean:
            self.node_count[0, row] = n_new
        if created:
            self.num_nodes += 1
            self._set_counts([row + 1])
        self._stamp()
        self.last_row = row
        # With one network the new node's index is the count J, the uncommitted index: the
        # winner tensor is the row either way.
        return LearnResult(winner=winner, created=winner == j, learned=torch.ones_like(winner, dtype=torch.bool), resets=resets)

    @torch.no_grad()
    @keyed
    def learn_sequence(self, inputs: Sequence[torch.Tensor | None], active: torch.Tensor | None = None) -> LearnResult:
        """Learn ``S`` presentations per network in order: inputs ``[N, S, dim_k]``.

        Exact sequential semantics (each presentation sees the previous ones' nodes); the
        loop runs over presentations, never over nodes. Returns results stacked ``[N, S]``.
        """
        seq = next(x for x in inputs if x is not None).shape[1]
        results = [
            self.learn(
                [None if x is None else x[:, s] for x in inputs],
                None if active is None else active[:, s],
            )
            for s in range(seq)
        ]
        return LearnResult(*(torch.stack([getattr(r, f) for r in results], dim=1) for f in LearnResult.__dataclass_fields__))

    @torch.no_grad()
    def insert_nodes(self, inputs: Sequence[torch.Tensor]) -> torch.Tensor:
        """Commit ``M`` nodes per network directly from raw inputs ``[N, M, dim_k]``.

        Each node's templates are the encoded inputs (what learning an input into an
        uncommitted node gives). Useful for rule insertion and for building large networks
        in tests and benchmarks. Returns the new node indices ``[N, M]``.
        """
        if any(x is None for x in inputs):
            raise ValueError("insert_nodes needs every channel's input (a template per channel)")
        enc = self.encode_all(inputs)
        if enc[0].dim() != 3:
            raise ValueError(f"insert_nodes takes inputs [n_networks, M, dim]; got leading shape {tuple(enc[0].shape[:-1])}")
        m = enc[0].shape[1]
        start = self.num_nodes.clone()
        needed = self.sync_counts() + m
        if self.max_nodes is not None and needed > self.max_nodes:
            raise CapacityError(f"inserting {m} nodes needs {needed} > max_nodes={self.max_nodes}")
        self.ensure_capacity(needed)
        x = torch.cat(enc, dim=-1)
        rows = start.unsqueeze(1) + torch.arange(m, device=self.device)
        ar = torch.arange(self.n_networks, device=self.device).unsqueeze(1).expand_as(rows)
        self.weight[ar, rows] = x
        self.weight_norm[ar, rows] = torch.stack([x[..., s].sum(-1) for s in self.slices], dim=-1)
        if self.has_mean:
            self.node_count[ar, rows] = 1  # each inserted template counts as one presentation
        self.num_nodes += m
        self._new_token()
        return rows

    # ------------------------------------------------------------------ persistence
    def committed_weights(self, network: int = 0) -> list[torch.Tensor]:
        """Committed templates of one network, per channel: ``[num_nodes, width_k]``."""
        c = int(self.num_nodes[network])
        return [self.weight[network, :c, s].clone() for s in self.slices]

    def get_extra_state(self) -> dict[str, Any]:
        return {
            "channel_dims": self.channel_dims,
            "widths": self.widths,
            "n_networks": self.n_networks,
            "generator": self.generator.get_state(),
        }

    def set_extra_state(self, state: dict[str, Any]) -> None:
        for key in ("channel_dims", "widths", "n_networks"):
            if state.get(key) != getattr(self, key):
                raise ValueError(
                    f"checkpoint has {key}={state.get(key)} but this FusionART has {key}={getattr(self, key)}; "
                    "build the module with the configuration the checkpoint was saved with"
                )
        if "generator" in state:
            self.generator.set_state(state["generator"])

    def _save_to_state_dict(self, destination: dict, prefix: str, keep_vars: bool) -> None:
        super()._save_to_state_dict(destination, prefix, keep_vars)
        # Save only the committed part of the buffer: a 10-node network is small on disk.
        used = max(int(self.num_nodes.max()), 1)
        for name in ("weight", "weight_norm", "node_count"):
            if prefix + name in destination:
                destination[prefix + name] = destination[prefix + name][:, :used].clone()

    def _load_from_state_dict(self, state_dict: dict, prefix: str, *args: Any, **kwargs: Any) -> None:
        key = prefix + "weight"
        if key in state_dict:
            saved = state_dict[key]
            if saved.dim() != 3 or saved.shape[0] != self.n_networks or saved.shape[2] != self.total_width:
                raise ValueError(
                    f"{key} has shape {tuple(saved.shape)}; this FusionART expects [n_networks={self.n_networks}, "
                    f"nodes, total_width={self.total_width}]: the checkpoint was saved with another configuration"
                )
            counts = state_dict.get(prefix + "num_nodes")
            if counts is not None and (int(counts.max()) > saved.shape[1] or int(counts.min()) < 0):
                raise ValueError(f"{prefix}num_nodes {counts.tolist()} is inconsistent with {key} of {saved.shape[1]} rows: corrupt checkpoint")
            if not bool(torch.isfinite(saved).all()) or bool((saved < 0).any()) or bool((saved > 1).any()):
                raise ValueError(f"{key} holds values outside [0, 1] or non-finite: corrupt checkpoint")
            if self.max_nodes is not None and counts is not None and int(counts.max()) > self.max_nodes:
                raise ValueError(f"checkpoint holds {int(counts.max())} nodes, more than max_nodes={self.max_nodes}")
            if self.has_mean:
                cnt_key = prefix + "node_count"
                if cnt_key not in state_dict:
                    raise ValueError(
                        f"{cnt_key} is missing: this FusionART learns a channel by 'mean' and needs the per-node "
                        "presentation counts; the checkpoint was saved with another learning rule"
                    )
                nc = state_dict[cnt_key]
                if tuple(nc.shape) != (self.n_networks, saved.shape[1]) or bool((nc < 0).any()):
                    raise ValueError(f"{cnt_key} has shape {tuple(nc.shape)} or negative counts: corrupt checkpoint")
            # Resize to the saved row count so the default loader's shape check passes; the
            # buffer grows again (doubling) on the next new node.
            self._resize(saved.shape[1])
        elif prefix + "num_nodes" in state_dict:  # counts without templates: they must fit the buffers held
            counts = state_dict[prefix + "num_nodes"]
            if isinstance(counts, torch.Tensor) and counts.numel() and (int(counts.max()) > self.capacity or int(counts.min()) < 0):
                raise ValueError(
                    f"{prefix}num_nodes {counts.tolist()} does not fit this FusionART's {self.capacity} node rows "
                    f"and the state dict has no {key} to resize them: load the whole state dict (weight with num_nodes)"
                )
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        if key in state_dict:
            # Rows past each network's count are the uncommitted template (ones, norm 0);
            # the choice computation relies on it, so a checkpoint cannot break it.
            with torch.no_grad():
                spare = torch.arange(self.capacity, device=self.device) >= self.num_nodes.unsqueeze(1)
                self.weight.masked_fill_(spare.unsqueeze(-1), 1.0)
                self.weight_norm.masked_fill_(spare.unsqueeze(-1), 0.0)
                if self.has_mean:
                    self.node_count.masked_fill_(spare, 0)
            self._new_token()
