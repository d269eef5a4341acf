"""The one batched implementation of the minefield rules (Tan & Xiao, section 4).

Every front end (:class:`~torchrl_falcon.envs.MinefieldEnv` for TorchRL, and
:class:`~torchrl_falcon.envs.MinefieldParallelEnv` for PettingZoo) drives a
:class:`MinefieldDynamics`; no other module re-implements a rule.

Geometry. Cells are ``(row, col)`` with row 0 at the top. The 8 headings are
numbered clockwise from north: ``0 N, 1 NE, 2 E, 3 SE, 4 S, 5 SW, 6 W, 7 NW``.
Action ``a`` in ``0..4`` turns by ``(a - 2) * 45`` degrees (negative = left,
counter-clockwise) and then moves one cell along the new heading; a diagonal
move is one step (section 4.1: "move left, move diagonally left, move straight
ahead, move diagonally right, and move right").

All state lives in tensors of shape ``[num_envs, ...]`` on the configured
device; the only Python loops are over constant, tiny ranges.
"""

from __future__ import annotations

import difflib
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from enum import IntEnum
from typing import Any, Literal

import numpy as np
import torch

__all__ = [
    "ACTION_NAMES",
    "BACKENDS",
    "HEADING_DELTAS",
    "HEADING_NAMES",
    "MASKED_ACTIONS",
    "MAX_SEED",
    "MOVE_ORDERS",
    "N_ACTIONS",
    "N_BEARINGS",
    "N_SONARS",
    "PART_NAMES",
    "REWARD_MODES",
    "SONAR_CODINGS",
    "STATE_FORMAT",
    "STATE_TENSORS",
    "TASKS",
    "TIMEOUT_REWARDS",
    "MinefieldConfig",
    "MinefieldDynamics",
    "Outcome",
    "bearing_index",
    "chebyshev",
    "check_device",
    "check_seed",
    "observation_parts",
    "resolve_backend",
]

HEADING_NAMES: tuple[str, ...] = ("N", "NE", "E", "SE", "S", "SW", "W", "NW")
"""The eight headings, clockwise from north (the order of ``HEADING_DELTAS``)."""
HEADING_DELTAS: tuple[tuple[int, int], ...] = (
    (-1, 0),
    (-1, 1),
    (0, 1),
    (1, 1),
    (1, 0),
    (1, -1),
    (0, -1),
    (-1, -1),
)
"""``(d_row, d_col)`` of one move per heading (``HEADING_NAMES`` order); rows grow downwards."""
N_ACTIONS = 5
"""The five moves of section 4.1, relative to the heading (see ``ACTION_NAMES``)."""
ACTION_NAMES: tuple[str, ...] = ("left", "front_left", "front", "front_right", "right")
"""Action ``a``'s name: a turn of ``(a - 2) * 45`` degrees, then one cell forward."""
N_SONARS = 5  # left, front-left, front, front-right, right: same offsets as the actions
N_BEARINGS = 8

TASKS: tuple[str, ...] = ("navigation", "pursuit")
REWARD_MODES: tuple[str, ...] = ("immediate", "delayed")
MASKED_ACTIONS: tuple[str, ...] = ("error", "noop")
BACKENDS: tuple[str, ...] = ("auto", "torch", "numba")
MOVE_ORDERS: tuple[str, ...] = ("simultaneous", "sequential")
SONAR_CODINGS: tuple[str, ...] = ("inverse_plus_one", "inverse")
TIMEOUT_REWARDS: tuple[str, ...] = ("utility", "zero")
#: The observation parts, in layout order (``MinefieldConfig.obs_parts`` selects some).
PART_NAMES: tuple[str, ...] = ("mine_sonar", "agent_sonar", "target_bearing", "target_range")
# "auto" picks numba on CPU up to this many fields. Measured with scripts/bench_env.py
# (docs/performance.md): numba wins at every batch size tried on CPU.
AUTO_NUMBA_MAX_ENVS: int | None = None


class Outcome(IntEnum):
    """Per-agent outcome codes written to ``("stats", "outcome")``.

    Examples:
        >>> import torch
        >>> from torchrl_falcon.envs import Outcome
        >>> Outcome(4), int(Outcome.MINE)
        (<Outcome.TIMEOUT: 4>, 2)
        >>> outcome = torch.tensor([[1, 2], [0, 4]])  # a ("stats", "outcome") [B, n] entry
        >>> (outcome == Outcome.SUCCESS).sum().item()
        1
    """

    RUNNING = 0  #: still active (or the field has not been reset yet)
    SUCCESS = 1  #: reached the target (navigation) / captured the prey (pursuit)
    MINE = 2  #: stepped onto a mine
    COLLISION = 3  #: shared a non-target cell with, or swapped cells with, another agent
    TIMEOUT = 4  #: still active after ``max_steps`` steps (truncated)
    TEAM_CAPTURE = 5  #: pursuit only: another predator captured the prey; trial over


def _check_int(name: str, value: Any, low: int, high: int | None = None) -> int:
    allowed = f"an integer >= {low}" if high is None else f"an integer in {low}..{high}"
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name}={value!r} is invalid: allowed values are {allowed}")
    if value < low or (high is not None and value > high):
        raise ValueError(f"{name}={value!r} is invalid: allowed values are {allowed}")
    return int(value)


#: Largest seed (``torch.Generator.manual_seed`` takes 64-bit seeds).
MAX_SEED = 2**64 - 1


def check_seed(seed: Any) -> int:
    """``seed`` as an ``int`` in ``0..MAX_SEED``; else ``ValueError`` (the constructor's message)."""
    return _check_int("seed", seed, 0, MAX_SEED)


#: Largest ``max_steps``: the step counters, the trail rows and the ``("stats", "steps")`` spec
#: bound stay in 32-bit range (a larger value is a mistyped size, not a trial length).
MAX_STEPS = 2**31 - 1
#: Largest memory (bytes) a minefield's state may need, estimated before anything is allocated
#: (:func:`_check_memory`): a mistyped ``grid_size`` or ``num_envs`` is refused with the estimate
#: instead of reaching the allocator (``grid_size=100000`` asked for 80 GB, ``num_envs=10**9`` 256 GB).
MAX_ENV_BYTES = 8 * 2**30


def _check_memory(num_envs: int, n_agents: int, grid_size: int, max_steps: int, record_trails: bool) -> None:
    """``ValueError`` when the estimated state of these sizes exceeds :data:`MAX_ENV_BYTES`.

    The estimate's terms: the sonar ray table built once (``[G*G*8, G]`` int64, 64 G^3 bytes), each
    field's cells (a bool mine map and the float32 placement scores, 5 G^2 bytes per field), each
    agent's state and observation (~256 bytes), and with ``record_trails`` the trails
    (``[B, max_steps + 1, n + 1, 2]`` int64)."""
    G, B, n = grid_size, num_envs, n_agents
    parts = {
        "sonar ray table (64 * grid_size**3)": 64 * G**3,
        "fields (5 * num_envs * grid_size**2)": 5 * B * G * G,
        "agents (256 * num_envs * n_agents)": 256 * B * n,
        "trails (16 * num_envs * (max_steps + 1) * (n_agents + 1), record_trails=True)": 16 * B * (max_steps + 1) * (n + 1)
        if record_trails else 0,
    }
    total = sum(parts.values())
    if total > MAX_ENV_BYTES:
        big = max(parts, key=parts.__getitem__)
        raise ValueError(
            f"num_envs={B}, n_agents={n}, grid_size={G}, max_steps={max_steps} would need about {total / 2**30:.3g} GiB "
            f"(mostly the {big}: {parts[big] / 2**30:.3g} GiB), more than the {MAX_ENV_BYTES // 2**30} GiB bound "
            "(torchrl_falcon.envs.dynamics.MAX_ENV_BYTES, which keeps a mistyped size from exhausting memory): "
            "lower that size" + (" or set record_trails=False" if big.startswith("trails") else "")
        )


#: Version of :meth:`MinefieldDynamics.state_dict` (``"format"``).
STATE_FORMAT = 1
#: The state tensors in :meth:`MinefieldDynamics.state_dict` (lookup tables are rebuilt).
STATE_TENSORS: tuple[str, ...] = (
    "mines", "target", "target_start", "pos", "heading", "active", "outcome", "steps",
    "start_dist", "terminated", "truncated", "t", "turn", "obs", "trail", "target_trail",
)


def _check_parts(parts: Any, agent_sonar: bool | None) -> list[str]:
    """``obs_parts`` as a list: known, distinct, non-empty, in layout order, agreeing with ``agent_sonar``."""
    allowed = f"a non-empty list of distinct names from {list(PART_NAMES)}, in that order"
    if isinstance(parts, str) or not isinstance(parts, (list, tuple)) or not parts:
        raise ValueError(f"obs_parts={parts!r} is invalid: allowed values are null or {allowed}")
    unknown = [p for p in parts if p not in PART_NAMES]
    if unknown:
        close = {str(p): difflib.get_close_matches(str(p), PART_NAMES, n=1) for p in unknown}
        hint = ", ".join(f"{p!r} -> {c[0]!r}" for p, c in close.items() if c)
        raise ValueError(
            f"obs_parts={list(parts)!r} is invalid: unknown part(s) {unknown}"
            + (f" (did you mean {hint}?)" if hint else "") + f"; allowed values are {allowed}"
        )
    ordered = [p for p in PART_NAMES if p in parts]
    if list(parts) != ordered:
        raise ValueError(f"obs_parts={list(parts)!r} is invalid: allowed values are {allowed} (here: {ordered})")
    has = "agent_sonar" in parts
    if agent_sonar is not None and agent_sonar != has:
        raise ValueError(
            f"obs_parts={list(parts)!r} is invalid with agent_sonar={agent_sonar}: "
            + ("list 'agent_sonar' too" if agent_sonar else "leave 'agent_sonar' out")
            + " or set agent_sonar=null (obs_parts then decides)"
        )
    return list(parts)


def _check_choice(name: str, value: Any, allowed: tuple[Any, ...]) -> Any:
    if value not in allowed:
        raise ValueError(f"{name}={value!r} is invalid: allowed values are {list(allowed)}")
    return value


def _check_bool(name: str, value: Any, allow_none: bool = False) -> Any:
    if value is None and allow_none:
        return value
    if not isinstance(value, bool):
        allowed = "True, False or None" if allow_none else "True or False"
        raise ValueError(f"{name}={value!r} is invalid: allowed values are {allowed}")
    return value


@dataclass
class MinefieldConfig:
    """Every parameter of the minefield, with the paper's defaults (section 4.1).

    The field names are exactly the keyword arguments of
    :class:`~torchrl_falcon.envs.MinefieldEnv`, so a YAML section with these
    names builds the env via ``MinefieldEnv.from_config(cfg)`` or
    ``MinefieldEnv(**dataclasses.asdict(cfg))``. Construction validates every
    field and raises ``ValueError`` naming the field, the value and what is
    allowed.

    Attributes:
        num_envs: independent fields stepped at once (the batch size); 1 is the paper.
        n_agents: agents per field (the paper uses 1, 2, 4 and 8).
        grid_size: side of the square grid (paper: 16).
        n_mines: mines per field (paper: 10).
        max_steps: sense-act-learn cycles per trial before a timeout (paper: 30).
        task: ``"navigation"`` (section 4.1) or ``"pursuit"`` (section 4.2).
        reward_mode: ``"immediate"`` (the paper: utility ``1/(1+rd)`` each step)
            or ``"delayed"`` (0 on ordinary steps; terminal rewards unchanged).
        agent_sonar: the 5 extra sonars that sense other agents; ``None`` means
            on iff ``n_agents > 1`` (section 4.1 adds them for teams).
        masked_action: what an off-grid (masked) move does: ``"error"`` raises
            ``ValueError``; ``"noop"`` leaves the agent where it is with its
            heading unchanged (the step still counts).
        check_actions: also reject masked (off-grid) moves of active agents. Off skips
            that check (the action mask it needs); a masked move then acts as
            ``"noop"``. The type, shape, dtype and range (0..4) of the actions are
            checked either way: an action outside 0..4 is never applied.
        record_trails: keep each trial's positions for :func:`render`.
        device: torch device of all state tensors.
        seed: seed of the env's ``torch.Generator``; ``None`` draws a random one.
        backend: who runs the rules: ``"torch"`` (batched torch ops, any device),
            ``"numba"`` (compiled CPU kernels, same results and random stream; see
            ``torchrl_falcon/envs/fast_dynamics.py``) or ``"auto"`` (numba on CPU when
            it imports, else torch; :func:`resolve_backend`).
        agent_sonar_range: how many cells the agent sonars reach; an agent farther along
            the ray reads 0 (``None``: the whole ray, the paper). 1 makes them proximity
            sensors (an agent in the adjacent cell reads 1/2). Not in the paper.
        move_order: ``"simultaneous"``: every active agent moves on every step, all at
            once, from the observations of the step's start (a ``ParallelEnv``).
            ``"sequential"``: the agents take turns, one move per step, in index order
            (the paper's simulator runs each AV's sense-act-learn cycle in turn); the
            agent that moves next is ``turn``, ``acting()`` marks it, and the others'
            actions are ignored. A round (one move of every active agent) is one of the
            ``max_steps`` cycles; see ``docs/minefield.md``.
        sonar_coding: how a sonar codes the distance ``d`` (cells along the ray to the
            obstacle; adjacent = 1): ``"inverse_plus_one"`` ``1/(1+d)`` (section 4.1: an
            adjacent mine or border reads 1/2) or ``"inverse"`` ``1/d`` (the lab's Java
            simulator: adjacent reads 1). Both sonar kinds; an agent sonar with nothing in
            reach reads 0 either way (a mine sonar always meets the border, ``d <= G``).
        timeout_reward: the reward of the step on which an agent times out: ``"utility"``
            ``1/(1+rd)`` (both reward modes) or ``"zero"`` (the Java simulator's, which pays
            nothing for running out of time). Applies in both reward modes.
        obs_parts: the observation parts to include, a sub-list of :data:`PART_NAMES` in
            that (layout) order; ``None``: all (``agent_sonar`` decides the agent sonars).
            Listing ``"agent_sonar"`` turns the agent sonars on (``agent_sonar`` must not be
            False); leaving it out turns them off (``agent_sonar`` must not be True). The
            Java simulator's state is ``["mine_sonar", "target_bearing"]`` (no range).

    Raises:
        ValueError: a field out of its range or choices (the message names the field, the
            value and what is allowed).

    Examples:
        >>> from torchrl_falcon.envs import MinefieldConfig
        >>> cfg = MinefieldConfig(n_agents=2, grid_size=8)
        >>> cfg.n_agents, cfg.grid_size, cfg.n_mines, cfg.max_steps, cfg.task  # the rest: the paper's
        (2, 8, 10, 30, 'navigation')
        >>> MinefieldConfig(n_agents=0)
        Traceback (most recent call last):
            ...
        ValueError: n_agents=0 is invalid: allowed values are an integer in 1..255
    """

    # The metadata feeds the YAML loader (torchrl_falcon.config): ranges and help text in its
    # error messages and in `scripts/train.py --describe`; __post_init__ still checks all.
    num_envs: int = field(default=1, metadata={"range": (1, None), "help": "independent fields stepped at once"})
    n_agents: int = field(default=1, metadata={"range": (1, None), "help": "agents per field (paper: 1, 2, 4, 8)"})
    grid_size: int = field(default=16, metadata={"range": (2, None), "help": "side of the square grid (paper: 16)"})
    n_mines: int = field(default=10, metadata={"range": (0, None), "help": "mines per field (paper: 10)"})
    max_steps: int = field(default=30, metadata={"range": (1, None), "help": "steps per trial before a timeout (paper: 30)"})
    task: Literal["navigation", "pursuit"] = field(default="navigation", metadata={"help": "paper 4.1 or 4.2"})
    reward_mode: Literal["immediate", "delayed"] = field(
        default="immediate", metadata={"help": "immediate: utility 1/(1+rd) each step (paper); delayed: 0 except terminal rewards"}
    )
    agent_sonar: bool | None = field(default=None, metadata={"help": "5 agent sonars; null: on iff n_agents > 1"})
    masked_action: Literal["error", "noop"] = field(default="error", metadata={"help": "what an off-grid move does"})
    check_actions: bool = field(
        default=True, metadata={"help": "reject masked moves (false: they act as noop); range/shape/dtype are always checked"}
    )
    record_trails: bool = field(default=True, metadata={"help": "keep positions for rendering trails"})
    device: str | torch.device = field(default="cpu", metadata={"help": "torch device of the state tensors"})
    seed: int | None = field(default=None, metadata={"range": (0, MAX_SEED), "help": "env generator seed (null: random)"})
    backend: Literal["auto", "torch", "numba"] = field(
        default="auto", metadata={"help": "rules on torch ops or numba CPU kernels (same results); auto: numba on CPU"}
    )
    agent_sonar_range: int | None = field(
        default=None,
        metadata={"range": (1, None), "help": "cells the agent sonars reach (null: the whole ray, paper); farther agents read 0"},
    )
    move_order: Literal["simultaneous", "sequential"] = field(
        default="simultaneous",
        metadata={"help": "simultaneous: all agents move each step; sequential: one agent per step, in turn (the paper's simulator)"},
    )

    sonar_coding: Literal["inverse_plus_one", "inverse"] = field(
        default="inverse_plus_one",
        metadata={"help": "sonar reading of an obstacle d cells away: 1/(1+d) (paper) or 1/d (the Java simulator)"},
    )
    timeout_reward: Literal["utility", "zero"] = field(
        default="utility", metadata={"help": "reward of the step an agent times out on: utility 1/(1+rd) or 0 (the Java simulator)"}
    )
    obs_parts: list[str] | None = field(
        default=None,
        metadata={
            "choices": PART_NAMES,
            "help": "observation parts to include, in layout order (null: all; agent_sonar decides the agent sonars)",
        },
    )

    def __post_init__(self) -> None:
        self.num_envs = _check_int("num_envs", self.num_envs, 1)
        self.grid_size = _check_int("grid_size", self.grid_size, 2)
        cells = self.grid_size**2
        # Agents, target and mines occupy distinct cells, so they must fit.
        self.n_agents = _check_int("n_agents", self.n_agents, 1, cells - 1)
        self.n_mines = _check_int("n_mines", self.n_mines, 0, cells - 1 - self.n_agents)
        self.max_steps = _check_int("max_steps", self.max_steps, 1, MAX_STEPS)
        _check_choice("task", self.task, TASKS)
        _check_choice("reward_mode", self.reward_mode, REWARD_MODES)
        _check_bool("agent_sonar", self.agent_sonar, allow_none=True)
        _check_choice("masked_action", self.masked_action, MASKED_ACTIONS)
        _check_bool("check_actions", self.check_actions)
        _check_bool("record_trails", self.record_trails)
        if self.seed is not None:
            self.seed = check_seed(self.seed)
        _check_choice("backend", self.backend, BACKENDS)
        _check_choice("move_order", self.move_order, MOVE_ORDERS)
        _check_choice("sonar_coding", self.sonar_coding, SONAR_CODINGS)
        _check_choice("timeout_reward", self.timeout_reward, TIMEOUT_REWARDS)
        if self.obs_parts is not None:
            self.obs_parts = _check_parts(self.obs_parts, self.agent_sonar)
        if self.agent_sonar_range is not None:
            self.agent_sonar_range = _check_int("agent_sonar_range", self.agent_sonar_range, 1)
        if not isinstance(self.device, (str, torch.device)):
            raise ValueError(
                f"device={self.device!r} is invalid: allowed values are a torch.device or "
                "a device string such as 'cpu' or 'cuda:0'"
            )
        try:
            dev = torch.device(self.device)
        except (RuntimeError, TypeError) as err:
            raise ValueError(
                f"device={self.device!r} is invalid: allowed values are a torch.device or "
                "a device string such as 'cpu' or 'cuda:0'"
            ) from err
        if self.backend == "numba" and dev.type != "cpu":
            raise ValueError(
                f"backend='numba' is invalid with device={str(dev)!r}: allowed values are "
                "'auto' or 'torch' (the numba kernels run on CPU tensors only)"
            )

    @classmethod
    def check_names(cls, names: Any) -> None:
        """``ValueError`` naming every unknown parameter name, with a did-you-mean."""
        known = [f.name for f in fields(cls)]
        unknown = sorted(set(names) - set(known), key=str)
        if unknown:
            close = {n: difflib.get_close_matches(str(n), known, n=1) for n in unknown}
            hints = [f"{n!r} -> {c[0]!r}" for n, c in close.items() if c]
            hint = f" (did you mean {', '.join(hints)}?)" if hints else ""
            raise ValueError(
                f"unknown minefield parameter(s) {unknown}{hint}: allowed names are {sorted(known)}"
            )

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Any]) -> MinefieldConfig:
        """Build from a plain mapping (e.g. a YAML section), rejecting unknown keys."""
        cls.check_names(mapping)
        return cls(**dict(mapping))

    @classmethod
    def build(cls, config: MinefieldConfig | Mapping[str, Any] | None = None, **overrides: Any) -> MinefieldConfig:
        """A new, validated config: ``config`` (defaults if None; a config or a mapping of
        its field names) with the fields in ``overrides`` replaced.

        Unknown names (in the mapping or the overrides) raise ``ValueError`` with a
        did-you-mean; ``config`` itself is not modified.
        """
        if config is None:
            base: dict[str, Any] = {}
        elif isinstance(config, MinefieldConfig):
            base = {f.name: getattr(config, f.name) for f in fields(cls)}
        elif isinstance(config, Mapping):
            cls.check_names(config)
            base = dict(config)
        else:
            raise ValueError(
                f"config={config!r} is invalid: allowed values are None, a MinefieldConfig "
                "or a mapping of its field names"
            )
        cls.check_names(overrides)
        base.update(overrides)
        return cls(**base)

    @property
    def use_agent_sonar(self) -> bool:
        """Whether the observation holds the 5 agent sonars (``obs_parts``, else ``agent_sonar``, resolved)."""
        if self.obs_parts is not None:
            return "agent_sonar" in self.obs_parts
        return self.n_agents > 1 if self.agent_sonar is None else bool(self.agent_sonar)

    @property
    def included_parts(self) -> tuple[str, ...]:
        """The names of the observation parts, in layout order (``obs_parts`` resolved)."""
        if self.obs_parts is not None:
            return tuple(self.obs_parts)
        return tuple(p for p in PART_NAMES if p != "agent_sonar" or self.use_agent_sonar)

    @property
    def obs_dim(self) -> int:
        """Length of one agent's flat observation (all parts: 14 without agent sonars, 19 with)."""
        return sum(sl.stop - sl.start for sl in self.observation_parts.values())

    @property
    def observation_parts(self) -> dict[str, slice]:
        """Named slices of the flat observation, in layout order."""
        return observation_parts(self.use_agent_sonar, self.included_parts)


def resolve_backend(config: MinefieldConfig) -> str:
    """The backend a :class:`MinefieldDynamics` of ``config`` uses: ``"torch"`` or ``"numba"``.

    ``"auto"``: numba when it imports, the device is the CPU and ``num_envs`` is at most
    ``AUTO_NUMBA_MAX_ENVS`` (``None``: no limit); otherwise torch (always on CUDA).
    ``"numba"`` without an importable numba raises ``ImportError`` naming the fix.
    """
    if config.backend == "torch":
        return "torch"
    on_cpu = torch.device(config.device).type == "cpu"
    if config.backend == "numba":
        from .fast_dynamics import require_numba

        require_numba()
        return "numba"
    if not on_cpu or (AUTO_NUMBA_MAX_ENVS is not None and config.num_envs > AUTO_NUMBA_MAX_ENVS):
        return "torch"
    from .fast_dynamics import numba_available

    return "numba" if numba_available() else "torch"


def check_device(device: str | torch.device) -> torch.device:
    """``torch.device(device)`` after checking that tensors can be made there.

    Torch's own error for a missing CUDA is a bare ``AssertionError`` ("Torch not compiled
    with CUDA enabled") raised deep inside the first allocation; this names the parameter.
    """
    dev = torch.device(device)
    if dev.type == "cpu":
        return dev
    try:
        torch.empty(0, device=dev)
    except (AssertionError, RuntimeError) as err:
        cuda = torch.cuda.is_available()
        hint = (
            f"{torch.cuda.device_count()} CUDA device(s) visible: use 'cuda:0'.." if cuda
            else "CUDA is not available here (torch.cuda.is_available() is False): use 'cpu'"
        )
        raise ValueError(f"device={str(dev)!r} is invalid: it cannot hold tensors ({err}); {hint}") from err
    return dev


_PART_SIZES = {"mine_sonar": N_SONARS, "agent_sonar": N_SONARS, "target_bearing": N_BEARINGS, "target_range": 1}


def observation_parts(agent_sonar: bool, include: tuple[str, ...] | list[str] | None = None) -> dict[str, slice]:
    """Layout of one agent's observation: mine sonars, [agent sonars], bearing, range.

    ``include`` (default: all) keeps only those parts, in this order; ``agent_sonar``
    decides whether the agent sonars are among them.

    Args:
        agent_sonar: include the 5 agent sonars.
        include: the parts to keep, names of :data:`PART_NAMES` (None: all).

    Returns:
        Each part's name -> its slice of the observation vector, in layout order.

    Examples:
        >>> from torchrl_falcon.envs import observation_parts
        >>> observation_parts(agent_sonar=False)
        {'mine_sonar': slice(0, 5, None), 'target_bearing': slice(5, 13, None), 'target_range': slice(13, 14, None)}
        >>> observation_parts(agent_sonar=True, include=["mine_sonar", "agent_sonar"])
        {'mine_sonar': slice(0, 5, None), 'agent_sonar': slice(5, 10, None)}
    """
    parts: dict[str, slice] = {}
    start = 0
    for name in PART_NAMES:
        if (include is not None and name not in include) or (name == "agent_sonar" and not agent_sonar):
            continue
        parts[name] = slice(start, start + _PART_SIZES[name])
        start += _PART_SIZES[name]
    return parts


def _lookup(table: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``table[index]`` via ``index_select`` (about 2x faster than advanced indexing on CPU)."""
    rows = torch.index_select(table, 0, index.reshape(-1))
    return rows.view(*index.shape, *table.shape[1:])


def chebyshev(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Chebyshev (king-move) distance between cells ``[..., 2]``: the steps of 8-connected moves."""
    return (a - b).abs().amax(-1)


def bearing_index(offset: torch.Tensor) -> torch.Tensor:
    """Absolute heading (0..7, clockwise from N) nearest to the direction of ``offset``.

    ``offset = (d_row, d_col)``. Integer offsets never fall exactly on a sector
    boundary (tan 22.5 degrees is irrational), so float rounding cannot flip the
    result; a zero offset maps to 0 (N).
    """
    d_row = offset[..., 0].to(torch.float64)
    d_col = offset[..., 1].to(torch.float64)
    # atan2(east, north) measures the angle clockwise from north.
    angle = torch.atan2(d_col, -d_row)
    return torch.round(angle / (math.pi / 4)).to(torch.long) % 8


class MinefieldDynamics:
    """Batched state and rules of ``num_envs`` independent minefields.

    Section 4.1 (navigation) and 4.2 (pursuit) of Tan & Xiao. Public state
    tensors (read them, do not write them): ``pos [B,n,2]``, ``heading [B,n]``,
    ``target [B,2]``, ``mines [B,G,G]``, ``active [B,n]``, ``outcome [B,n]``,
    ``steps [B,n]``, ``start_dist [B,n]``, ``terminated``/``truncated [B,n]``,
    ``t [B]`` (steps of the current trial), ``obs [B,n,D]``,
    ``stats_valid [B]`` (a trial ended at the last step). :meth:`step` rebinds
    them to new tensors, but :meth:`reset` and :meth:`set_state` write the
    reset rows in place: clone what you keep across a reset.

    Randomness comes from one CPU ``torch.Generator`` (seeded by :meth:`seed`);
    draws are moved to the device afterwards so one seed gives the same fields
    on every device.

    ``backend`` (``"torch"`` or ``"numba"``, resolved from ``config.backend`` by
    :func:`resolve_backend`) says who runs step, reset, action mask and action
    checks; both give identical tensors and the same random stream. The numba
    kernels work on numpy views of these same CPU tensors.

    Args:
        config: the :class:`MinefieldConfig` (sizes, task, rewards, seed, backend).

    Raises:
        ValueError: a configuration whose state would not fit in memory (the message
            names the sizes).

    Examples:
        >>> import torch
        >>> from torchrl_falcon.envs import MinefieldConfig, MinefieldDynamics
        >>> dyn = MinefieldDynamics(MinefieldConfig(num_envs=2, n_agents=1, grid_size=8, n_mines=3, seed=0))
        >>> dyn.reset()
        >>> dyn.pos.shape, dyn.obs.shape, dyn.action_mask().shape  # [B, n, 2], [B, n, D], [B, n, 5]
        (torch.Size([2, 1, 2]), torch.Size([2, 1, 14]), torch.Size([2, 1, 5]))
        >>> reward = dyn.step(torch.zeros(2, 1, dtype=torch.long))  # action 0 ("left") everywhere
        >>> reward.shape, dyn.steps.tolist()
        (torch.Size([2, 1]), [[1], [1]])
    """

    def __init__(self, config: MinefieldConfig) -> None:
        # Before any allocation (not in MinefieldConfig: a training config's own, tighter bounds,
        # run_guard.check_train_config, report first there).
        _check_memory(config.num_envs, config.n_agents, config.grid_size, config.max_steps, config.record_trails)
        self.config = config
        self.device = check_device(config.device)
        self.num_envs = config.num_envs
        self.n_agents = config.n_agents
        self.grid_size = config.grid_size
        self.n_mines = config.n_mines
        self.max_steps = config.max_steps
        self.pursuit = config.task == "pursuit"
        self.immediate = config.reward_mode == "immediate"
        self.sequential = config.move_order == "sequential"
        self.agent_sonar = config.use_agent_sonar
        # Farthest agent the agent sonars report (0: no agent sonars; G: the whole ray).
        reach = config.agent_sonar_range if config.agent_sonar_range is not None else config.grid_size
        self.agent_sonar_reach = min(reach, config.grid_size) if self.agent_sonar else 0
        self.obs_dim = config.obs_dim
        self.parts = config.observation_parts
        self.timeout_pays = config.timeout_reward == "utility"
        # Start column of each part in the flat observation, -1 if left out (PART_NAMES order).
        self.part_offsets = tuple(self.parts[p].start if p in self.parts else -1 for p in PART_NAMES)

        self.generator = torch.Generator(device="cpu")
        if config.seed is None:
            self.generator.seed()
        else:
            self.generator.manual_seed(config.seed)

        dev = self.device
        B, n, G = self.num_envs, self.n_agents, self.grid_size
        self._deltas = torch.tensor(HEADING_DELTAS, dtype=torch.long, device=dev)
        self._turns = torch.arange(-2, 3, device=dev)  # action offsets in 45-degree units
        self._arange_b = torch.arange(B, device=dev)
        self._eye = torch.eye(n, dtype=torch.bool, device=dev)
        self._one_hot8 = torch.eye(N_BEARINGS, dtype=torch.float32, device=dev)
        self._build_tables()

        self.mines = torch.zeros(B, G, G, dtype=torch.bool, device=dev)
        # The same mines as a list of cells (what the sonars use); valid=False pads.
        self.mine_cells = torch.zeros(B, self.n_mines, dtype=torch.long, device=dev)
        self.mine_valid = torch.zeros(B, self.n_mines, dtype=torch.bool, device=dev)
        self.target = torch.zeros(B, 2, dtype=torch.long, device=dev)
        self.target_start = torch.zeros(B, 2, dtype=torch.long, device=dev)
        self.pos = torch.zeros(B, n, 2, dtype=torch.long, device=dev)
        self.heading = torch.zeros(B, n, dtype=torch.long, device=dev)
        self.active = torch.zeros(B, n, dtype=torch.bool, device=dev)
        self.outcome = torch.zeros(B, n, dtype=torch.long, device=dev)
        self.steps = torch.zeros(B, n, dtype=torch.long, device=dev)
        self.start_dist = torch.zeros(B, n, dtype=torch.long, device=dev)
        self.terminated = torch.zeros(B, n, dtype=torch.bool, device=dev)
        self.truncated = torch.zeros(B, n, dtype=torch.bool, device=dev)
        self.t = torch.zeros(B, dtype=torch.long, device=dev)
        # move_order="sequential": the agent whose move is next (an active one while the
        # field runs); always 0 in simultaneous mode.
        self.turn = torch.zeros(B, dtype=torch.long, device=dev)
        self._arange_n = torch.arange(n, device=dev)
        self.obs = torch.zeros(B, n, self.obs_dim, dtype=torch.float32, device=dev)
        self.stats_valid = torch.zeros(B, dtype=torch.bool, device=dev)
        self.last_reward = torch.zeros(B, n, dtype=torch.float32, device=dev)
        # Trails for rendering: row k is the position after k steps of the trial.
        T = self.max_steps + 1 if config.record_trails else 1
        self.trail = torch.zeros(B, T, n, 2, dtype=torch.long, device=dev)
        self.target_trail = torch.zeros(B, T, 2, dtype=torch.long, device=dev)
        self.has_been_reset = False
        # In-place edits (reset, set_state) bump _version so cached masks are rebuilt.
        self._version = 0
        self._mask_key: tuple | None = None
        self._mask = torch.ones(B, n, N_ACTIONS, dtype=torch.bool, device=dev)
        self.backend = resolve_backend(config)
        self._fast: Any = None
        if self.backend == "numba":
            from .fast_dynamics import NumbaBackend

            self._fast = NumbaBackend(self)

    def _build_tables(self) -> None:
        """Lookup tables over (cell, heading) and over target offsets.

        The grid is small, so moves, wall distances and "which ray does this
        offset lie on, how far" are precomputed once; per step the sonars then
        cost table lookups on ``[B,n,M]`` and ``[B,n,n]`` pairs instead of
        walking ``[B,n,5,G]`` rays (profiled: ~10x less time on CPU). Cell
        ``G*G`` is a sentinel for "off the grid".
        """
        G, dev = self.grid_size, self.device
        self._NO_HIT = G + 1  # "nothing on this ray": farther than any cell or wall
        cells = torch.arange(G * G)
        r, c = (cells // G)[:, None, None], (cells % G)[:, None, None]
        k = torch.arange(1, G + 1)[None, None, :]
        deltas = torch.tensor(HEADING_DELTAS)
        ray_r = r + k * deltas[None, :, None, 0]
        ray_c = c + k * deltas[None, :, None, 1]
        inside = (ray_r >= 0) & (ray_r < G) & (ray_c >= 0) & (ray_c < G)
        # ray[cell * 8 + h, k - 1]: the cell k steps from `cell` along h (or the sentinel).
        ray = torch.where(inside, ray_r * G + ray_c, G * G).view(G * G * 8, G)
        self._move_table = ray[:, 0].contiguous().to(dev)  # one move along h
        dirs = (torch.arange(8)[:, None] + torch.arange(-2, 3)) % 8  # [heading, action]
        state_dirs = cells[:, None, None] * 8 + dirs[None]  # [cell, heading, action]
        feasible = ray[:, 0][state_dirs] != G * G
        self._feasible_table = feasible.view(G * G * 8, N_ACTIONS).to(dev)
        self._stuck_table = ~self._feasible_table.any(-1)  # corner cell facing its corner
        # Target offsets (d_row, d_col) in [-(G-1), G-1]^2 -> absolute bearing and range.
        span = torch.arange(-(G - 1), G)
        offsets = torch.stack(torch.meshgrid(span, span, indexing="ij"), dim=-1).view(-1, 2)
        self._bearing_table = bearing_index(offsets).to(dev)
        cheb = offsets.abs().amax(-1)
        self._range_table = (1.0 / (1.0 + cheb.to(torch.float64))).to(torch.float32).to(dev)
        self._on_target_table = (cheb == 0).to(dev)
        # Sonar code of an object at offset `off` from an agent with heading h, at
        # row 8 * off + h: length * 8 + sonar (0..4) if the offset lies on one of
        # the agent's 5 rays, else UNSEEN. A second, all-UNSEEN half serves
        # objects that must not be sensed (padding, done agents).
        aligned = (offsets[:, 0] == 0) | (offsets[:, 1] == 0)
        aligned = (aligned | (offsets[:, 0].abs() == offsets[:, 1].abs())) & (cheb > 0)
        ray_dir = torch.where(aligned, bearing_index(offsets), -1)
        sonar = (ray_dir[:, None] - torch.arange(8)[None, :] + 2) % 8
        seen = aligned[:, None] & (sonar < N_SONARS)
        unseen = self._NO_HIT * 8 + N_SONARS
        code = torch.where(seen, cheb[:, None] * 8 + sonar, unseen).view(-1)
        self._sonar_code_table = torch.cat((code, torch.full_like(code, unseen))).to(dev)
        self._offset_rows = code.numel()  # offset of the all-UNSEEN half
        # Distance to the first off-grid cell along each (cell, heading).
        self._wall_table = ((ray == G * G).to(torch.uint8).argmax(-1) + 1).to(dev)
        # Sonar reading per distance d = 0..G+1 (d = 0 never occurs: an object's own cell is
        # on no ray; G + 1 = "nothing on this ray", which agent sonars map to 0).
        d = torch.arange(G + 2, dtype=torch.float64)
        # "inverse": 1/d, adjacent (d = 1) reads 1; else 1/(1+d), section 4.1: adjacent reads 1/2.
        inv = 1.0 / d.clamp(min=1.0) if self.config.sonar_coding == "inverse" else 1.0 / (1.0 + d)
        self._inv_dist = inv.to(torch.float32).to(dev)

    def _flat(self, pos: torch.Tensor) -> torch.Tensor:
        return pos[..., 0] * self.grid_size + pos[..., 1]

    def _unflat(self, flat: torch.Tensor) -> torch.Tensor:
        return torch.stack((flat // self.grid_size, flat % self.grid_size), dim=-1)

    def _offset_index(self, pos: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Row of the offset tables for ``target - pos`` (``pos [b,n,2]``, ``target [b,2]``)."""
        G = self.grid_size
        off = target.unsqueeze(-2) - pos + (G - 1)
        return off[..., 0] * (2 * G - 1) + off[..., 1]

    # ------------------------------------------------------------------ seeding
    def seed(self, seed: int) -> None:
        """Re-seed the generator all placement and prey moves draw from.

        ``seed`` must be an integer in ``0..2**64-1`` (``ValueError`` otherwise, as the
        constructor's ``seed``).
        """
        self.generator.manual_seed(check_seed(seed))

    def _rand(self, *shape: int) -> torch.Tensor:
        """Uniform [0, 1) draws of ``shape`` on the device."""
        # Drawn on the CPU so that the same seed gives the same stream on any device.
        return torch.rand(shape, generator=self.generator).to(self.device)

    # ------------------------------------------------------------------ derived quantities
    @property
    def mines_flat(self) -> torch.Tensor:
        return self.mines.view(self.num_envs, -1)

    @property
    def field_done(self) -> torch.Tensor:
        """``[B]`` bool: every agent of the field is done (the field waits for a reset)."""
        return ~self.active.any(-1)

    @property
    def field_truncated(self) -> torch.Tensor:
        """``[B]`` bool: the field is done and its trial ended on the step limit."""
        return self.field_done & self.truncated.any(-1)

    @property
    def field_terminated(self) -> torch.Tensor:
        """``[B]`` bool: the field is done and not truncated (done = terminated | truncated)."""
        return self.field_done & ~self.truncated.any(-1)

    def _inside(self, cells: torch.Tensor) -> torch.Tensor:
        return ((cells >= 0) & (cells < self.grid_size)).all(-1)

    def _sensor_dirs(self, heading: torch.Tensor) -> torch.Tensor:
        """``[..., 5]`` absolute directions of the 5 sonars / 5 moves for each heading."""
        return (heading.unsqueeze(-1) + self._turns) % 8

    def feasible_moves(
        self, pos: torch.Tensor | None = None, heading: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``[B,n,5]`` bool: the move of each action stays on the grid."""
        pos = self.pos if pos is None else pos
        heading = self.heading if heading is None else heading
        return _lookup(self._feasible_table, self._flat(pos) * 8 + heading)

    def action_mask(self, copy: bool = True) -> torch.Tensor:
        """``[B,n,5]`` bool mask of allowed actions.

        Feasible = the move stays on the grid. Two cases the paper does not
        cover: an agent in a corner facing it (all 5 moves leave the grid) may
        take any action, which then turns it in place; a done agent's actions
        are ignored, so its mask is all True (a masked policy always has a choice).
        ``copy=False``: the cached tensor itself, to be read only (every step and reset
        makes a new one and never writes into an old one; ``MinefieldEnv.snapshot``).
        """
        # Cached per state (the env asks for it several times a step); rebuilt
        # after every step/reset. Callers get a fresh tensor each time (unless copy=False).
        key = (self.pos, self.heading, self.active, self._version)
        if self._mask_key is None or any(
            a is not b for a, b in zip(key, self._mask_key, strict=True)
        ):
            if self._fast is not None:
                self._mask, self._mask_key = self._fast.action_mask(self), key
            else:
                feasible = self.feasible_moves()
                free = (~feasible.any(-1) | ~self.active).unsqueeze(-1)
                self._mask, self._mask_key = feasible | free, key
        return self._mask.clone() if copy else self._mask

    # ------------------------------------------------------------------ observation
    def _nearest_on_rays(
        self,
        pos: torch.Tensor,
        heading: torch.Tensor,
        obj_flat: torch.Tensor,
        obj_valid: torch.Tensor,
    ) -> torch.Tensor:
        """``[b,n,5]`` distance from each agent to the nearest valid object on each sonar ray.

        ``obj_flat``/``obj_valid`` are ``[b,m]``; no object on a ray gives
        ``G + 1``. The pair work is one subtraction, one table lookup and one
        scatter-min on ``[b,n,m]``: all offsets are folded into the row index.
        """
        G = self.grid_size
        b, n = pos.shape[0], pos.shape[1]
        wide = 2 * G - 1  # offsets live on a (2G-1)^2 board
        centre = (G - 1) * wide + (G - 1)
        obj_key = ((obj_flat // G) * wide + obj_flat % G) * 8
        obj_key = torch.where(obj_valid, obj_key, obj_key + self._offset_rows)
        agent_key = (pos[..., 0] * wide + pos[..., 1] - centre) * 8 - heading
        code = _lookup(self._sonar_code_table, obj_key.unsqueeze(1) - agent_key.unsqueeze(-1))
        nearest = torch.full(
            (b, n, N_SONARS + 1), self._NO_HIT, dtype=torch.long, device=pos.device
        )
        nearest.scatter_reduce_(2, code & 7, code >> 3, reduce="amin")
        return nearest[..., :N_SONARS]

    def compute_obs(
        self,
        pos: torch.Tensor,
        heading: torch.Tensor,
        target: torch.Tensor,
        mine_cells: torch.Tensor,
        mine_valid: torch.Tensor,
        active: torch.Tensor,
    ) -> torch.Tensor:
        """Observations ``[b,n,D]`` for the given (sub-batch of) state.

        Section 4.1: sonar ``s = 1/(1+d)``, ``d`` the cells to the nearest mine or
        to the first cell outside the grid along the ray (adjacent mine: 1/2).
        Agent sonars: same rays, sensing other *active* agents only (mines do
        not block them); no agent on the ray reads 0. Bearing: one-hot of the
        target direction relative to the heading (index 0 = ahead, 1 =
        front-right, ..., 4 = behind, ..., 7 = front-left; on the target cell it
        reads 0). Range: ``1/(1 + Chebyshev distance)``.
        """
        parts = []
        if "mine_sonar" in self.parts:
            dirs = self._sensor_dirs(heading)
            wall = _lookup(self._wall_table, self._flat(pos).unsqueeze(-1) * 8 + dirs)
            mine = self._nearest_on_rays(pos, heading, mine_cells, mine_valid)
            parts.append(_lookup(self._inv_dist, torch.minimum(wall, mine)))
        if self.agent_sonar:
            # An agent's own offset is 0, which lies on no ray: no need to exclude it.
            near = self._nearest_on_rays(pos, heading, self._flat(pos), active)
            parts.append(torch.where(near <= self.agent_sonar_reach, _lookup(self._inv_dist, near), 0.0))
        off = self._offset_index(pos, target)
        if "target_bearing" in self.parts:
            rel = (_lookup(self._bearing_table, off) - heading) % 8
            rel = torch.where(_lookup(self._on_target_table, off), 0, rel)
            parts.append(_lookup(self._one_hot8, rel))
        if "target_range" in self.parts:
            parts.append(_lookup(self._range_table, off).unsqueeze(-1))
        return torch.cat(parts, dim=-1)

    def observe(self) -> torch.Tensor:
        """Fresh observations ``[B,n,D]`` of the current state (done agents included, unfrozen)."""
        return self.compute_obs(
            self.pos, self.heading, self.target, self.mine_cells, self.mine_valid, self.active
        )

    # ------------------------------------------------------------------ reset
    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Start a new trial in the fields where ``mask`` (``[B]`` bool) is True (all if None).

        Section 4.1: agents, target and mines on distinct uniformly random cells
        (the top-k of i.i.d. uniform scores over the cells is a uniform random
        ordered sample without replacement); each agent starts facing the target,
        snapped to the nearest of the 8 headings.
        """
        self._detach_outputs()
        if self._fast is not None:
            self._reset_fast(mask)
            return
        if mask is None:
            idx = self._arange_b
        else:
            idx = mask.to(self.device).reshape(self.num_envs).nonzero().squeeze(-1)
        self.has_been_reset = True
        self._version += 1
        k = int(idx.numel())
        if k == 0:
            return
        G, n, M = self.grid_size, self.n_agents, self.n_mines
        cells = self._rand(k, G * G).topk(n + 1 + M, dim=1).indices
        agent_cells, target_cell, mine_cells = cells[:, :n], cells[:, n], cells[:, n + 1 :]
        pos = torch.stack((agent_cells // G, agent_cells % G), dim=-1)
        target = torch.stack((target_cell // G, target_cell % G), dim=-1)
        mines = torch.zeros(k, G * G, dtype=torch.bool, device=self.device)
        mines.scatter_(1, mine_cells, True)
        heading = _lookup(self._bearing_table, self._offset_index(pos, target))
        active = torch.ones(k, n, dtype=torch.bool, device=self.device)
        valid = torch.ones(k, M, dtype=torch.bool, device=self.device)
        extra = self.mine_cells.shape[1] - M  # > 0 after set_state widened the list
        if extra > 0:
            mine_cells = torch.cat((mine_cells, mine_cells.new_zeros(k, extra)), dim=1)
            valid = torch.cat((valid, valid.new_zeros(k, extra)), dim=1)

        self.mines[idx] = mines.view(k, G, G)
        self.mine_cells[idx] = mine_cells
        self.mine_valid[idx] = valid
        self._start_trials(idx, target, pos, heading)
        self.obs[idx] = self.compute_obs(pos, heading, target, mine_cells, valid, active)
        self.trail[idx] = pos.unsqueeze(1).expand(-1, self.trail.shape[1], -1, -1)
        self.target_trail[idx] = target.unsqueeze(1).expand(-1, self.trail.shape[1], -1)

    def _reset_fast(self, mask: torch.Tensor | None) -> None:
        """:meth:`reset` on the numba backend: the same placement draw, one kernel for the rest."""
        if mask is None:
            idx = np.arange(self.num_envs, dtype=np.int64)
        else:
            idx = np.flatnonzero(mask.to(self.device).reshape(self.num_envs).numpy())
        self.has_been_reset = True
        self._version += 1
        if idx.size == 0:
            return
        G, n, M = self.grid_size, self.n_agents, self.n_mines
        # topk stays in torch: its order among tied scores decides placement.
        cells = self._rand(idx.size, G * G).topk(n + 1 + M, dim=1).indices
        self._fast.reset(self, idx, cells)
        self.turn[torch.from_numpy(idx)] = 0

    #: The state tensors ``MinefieldEnv.snapshot`` hands out as they are (no copy): a step
    #: rebinds them to new tensors, never writes into them; a reset or ``set_state`` writes into
    #: them in place, so it first rebinds them to copies (:meth:`_detach_outputs`).
    OUTPUT_TENSORS: tuple[str, ...] = ("obs", "active", "terminated", "truncated", "stats_valid", "outcome", "steps", "start_dist")

    def _detach_outputs(self) -> None:
        """Rebind :attr:`OUTPUT_TENSORS` to copies before an in-place write (reset, ``set_state``),
        so that tensors handed out earlier (observations, done flags, trial stats) keep their values."""
        for name in self.OUTPUT_TENSORS:
            setattr(self, name, getattr(self, name).clone())

    def _start_trials(self, idx: torch.Tensor | int, target: torch.Tensor, pos: torch.Tensor, heading: torch.Tensor) -> None:
        """The per-trial state a new trial starts from in the fields ``idx`` (a random
        :meth:`reset` or :meth:`set_state`): placement, every agent active, counters cleared."""
        self.target[idx] = target
        self.target_start[idx] = target
        self.pos[idx] = pos
        self.heading[idx] = heading
        self.active[idx] = True
        self.outcome[idx] = Outcome.RUNNING
        self.steps[idx] = 0
        self.start_dist[idx] = chebyshev(pos, target.unsqueeze(-2))
        self.terminated[idx] = False
        self.truncated[idx] = False
        self.t[idx] = 0
        self.turn[idx] = 0
        self.stats_valid[idx] = False
        self.last_reward[idx] = 0.0

    def set_state(
        self,
        mines: torch.Tensor,
        target: torch.Tensor,
        pos: torch.Tensor,
        heading: torch.Tensor | None = None,
        field: int = 0,
    ) -> None:
        """Place a hand-built trial in one field (tests, demos).

        ``mines`` is ``[G,G]`` bool, ``target`` ``[2]``, ``pos`` ``[n,2]``,
        ``heading`` ``[n]`` (default: facing the target, as a random reset).
        Raises ``ValueError`` if the layout breaks a placement rule.
        """
        G, n, dev = self.grid_size, self.n_agents, self.device
        mines = torch.as_tensor(mines, dtype=torch.bool, device=dev)
        target = torch.as_tensor(target, dtype=torch.long, device=dev)
        pos = torch.as_tensor(pos, dtype=torch.long, device=dev)
        if mines.shape != (G, G) or target.shape != (2,) or pos.shape != (n, 2):
            raise ValueError(
                f"set_state expects mines [{G},{G}], target [2], pos [{n},2]; got "
                f"{list(mines.shape)}, {list(target.shape)}, {list(pos.shape)}"
            )
        if not (0 <= field < self.num_envs):
            raise ValueError(f"field={field} is invalid: allowed values are 0..{self.num_envs - 1}")
        cells = torch.cat((pos, target.unsqueeze(0)))
        if not self._inside(cells).all():
            raise ValueError("set_state: every agent and the target must lie on the grid")
        flat = cells[:, 0] * G + cells[:, 1]
        if flat.unique().numel() != n + 1 or mines.view(-1)[flat].any():
            raise ValueError("set_state: agents, target and mines must be on distinct cells")
        if heading is None:
            heading = _lookup(self._bearing_table, self._offset_index(pos[None], target[None]))[0]
        heading = torch.as_tensor(heading, dtype=torch.long, device=dev).reshape(n) % 8
        self.has_been_reset = True
        self._version += 1
        self._detach_outputs()
        self.mines[field] = mines
        self._start_trials(field, target, pos, heading)
        cells_list = mines.view(-1).nonzero().squeeze(-1)
        count = int(cells_list.numel())
        if count > self.mine_cells.shape[1]:
            # A hand-built field may hold more mines than n_mines: widen the list.
            extra = count - self.mine_cells.shape[1]
            self.mine_cells = torch.cat(
                (self.mine_cells, self.mine_cells.new_zeros(self.num_envs, extra)), 1
            )
            self.mine_valid = torch.cat(
                (self.mine_valid, self.mine_valid.new_zeros(self.num_envs, extra)), 1
            )
        self.mine_cells[field] = 0
        self.mine_cells[field, :count] = cells_list
        self.mine_valid[field] = False
        self.mine_valid[field, :count] = True
        self.obs[field] = self.compute_obs(
            pos[None],
            heading[None],
            target[None],
            self.mine_cells[field][None],
            self.mine_valid[field][None],
            self.active[field][None],
        )[0]
        self.trail[field] = pos
        self.target_trail[field] = target

    # ------------------------------------------------------------------ state as an API
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue these fields exactly, as fresh tensors.

        Keys: :data:`STATE_FORMAT` under ``"format"``; the per-field state tensors of
        :data:`STATE_TENSORS` (their dtypes and shapes are in :meth:`_state_specs`); the
        generator state ``"generator"`` (uint8) and ``"has_been_reset"`` (bool). Left out,
        because they are rebuilt: every lookup table (from the config), the mine list
        ``mine_cells``/``mine_valid`` (from ``mines``), the caches, and the last step's
        reports ``last_reward``/``stats_valid`` (outputs, not state: after a load they
        read 0/False until the next step).
        """
        state: dict[str, Any] = {"format": STATE_FORMAT}
        for name in STATE_TENSORS:
            state[name] = getattr(self, name).clone()
        state["generator"] = self.generator.get_state()
        state["has_been_reset"] = bool(self.has_been_reset)
        return state

    def _state_specs(self) -> dict[str, tuple[torch.dtype, tuple[int, ...], int, int]]:
        """``name -> (dtype, shape, low, high)`` of every state tensor (inclusive bounds)."""
        B, n, G, T = self.num_envs, self.n_agents, self.grid_size, self.max_steps
        i64, b8 = torch.int64, torch.bool
        rows = self.trail.shape[1]
        return {
            "mines": (b8, (B, G, G), 0, 1),
            "target": (i64, (B, 2), 0, G - 1),
            "target_start": (i64, (B, 2), 0, G - 1),
            "pos": (i64, (B, n, 2), 0, G - 1),
            "heading": (i64, (B, n), 0, 7),
            "active": (b8, (B, n), 0, 1),
            "outcome": (i64, (B, n), 0, max(Outcome)),
            "steps": (i64, (B, n), 0, T),
            "start_dist": (i64, (B, n), 0, G - 1),
            "terminated": (b8, (B, n), 0, 1),
            "truncated": (b8, (B, n), 0, 1),
            "t": (i64, (B,), 0, T),
            "turn": (i64, (B,), 0, n - 1),
            "obs": (torch.float32, (B, n, self.obs_dim), 0, 1),
            "trail": (i64, (B, rows, n, 2), 0, G - 1),
            "target_trail": (i64, (B, rows, 2), 0, G - 1),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Continue from :meth:`state_dict` (of an env with the same configuration).

        Everything is checked before anything is written: the keys, the format, each
        tensor's dtype, shape and value range (cells on the grid, headings 0..7, step
        counters 0..max_steps, observations in [0, 1], ...), the generator state, and that
        the observation of every active agent is the one its state gives (which catches a
        state saved with other observation rules). A failed check raises ``ValueError``
        naming the entry and leaves the env unchanged.
        """
        if not isinstance(state, Mapping):
            raise ValueError(f"env state must be a mapping from state_dict(), got {type(state).__name__}")
        expected = {"format", "generator", "has_been_reset", *STATE_TENSORS}
        missing, unexpected = sorted(expected - set(state)), sorted(set(state) - expected, key=str)
        if missing or unexpected:
            raise ValueError(
                f"env state keys do not match: missing {missing}, unexpected {unexpected} "
                "(state_dict() of a MinefieldEnv / MinefieldDynamics is expected)"
            )
        if state["format"] != STATE_FORMAT:
            raise ValueError(
                f"env state format={state['format']!r} is invalid: allowed values are [{STATE_FORMAT}]"
            )
        new: dict[str, torch.Tensor] = {}
        for name, (dtype, shape, low, high) in self._state_specs().items():
            value = state[name]
            where = f"env state {name!r}"
            if not isinstance(value, torch.Tensor):
                raise ValueError(f"{where} must be a tensor, got {type(value).__name__}")
            if value.dtype != dtype:
                raise ValueError(f"{where} has dtype {value.dtype}; this env needs {dtype}")
            if tuple(value.shape) != shape:
                raise ValueError(
                    f"{where} has shape {list(value.shape)} but this env needs {list(shape)}: the state "
                    "was saved with another configuration (num_envs, n_agents, grid_size, max_steps, "
                    "observation parts or record_trails)"
                )
            value = value.detach().to(self.device).clone()
            if dtype != torch.bool:
                bad = ~torch.isfinite(value) | (value < low) | (value > high)
                if bool(bad.any()):
                    index = [int(i) for i in bad.nonzero()[0]]
                    raise ValueError(
                        f"{where}{index} = {value[tuple(index)].item()} is invalid: allowed values are "
                        f"{low}..{high}"
                    )
            new[name] = value
        generator = torch.Generator(device="cpu")
        gen_state = state["generator"]
        try:
            if not isinstance(gen_state, torch.Tensor) or gen_state.dtype != torch.uint8:
                raise TypeError("not a uint8 tensor")
            generator.set_state(gen_state.cpu())
        except (TypeError, RuntimeError) as err:
            raise ValueError(
                f"env state 'generator' is invalid ({err}): a torch.Generator.get_state() of a CPU "
                "generator is expected"
            ) from err
        if not isinstance(state["has_been_reset"], bool):
            raise ValueError(
                f"env state has_been_reset={state['has_been_reset']!r} is invalid: allowed values are True or False"
            )
        # The mine list the sonars read, rebuilt from the mine grid.
        flat = new["mines"].view(self.num_envs, -1)
        width = max(self.n_mines, int(flat.sum(-1).max()) if self.num_envs else 0)
        order = torch.sort(flat.to(torch.uint8), dim=1, descending=True, stable=True).indices[:, :width]
        valid = flat.gather(1, order)
        mine_cells = torch.where(valid, order, torch.zeros_like(order))
        act = new["active"]
        if bool(act.any()):
            fresh = self.compute_obs(new["pos"], new["heading"], new["target"], mine_cells, valid, act)
            wrong = act & (fresh != new["obs"]).any(-1)
            if bool(wrong.any()):
                b, i = (int(x) for x in wrong.nonzero()[0])
                raise ValueError(
                    f"env state 'obs' of active agent {i} in field {b} is not the observation its "
                    "state gives: the state was saved with other observation rules (sonar_coding, "
                    "obs_parts, agent_sonar, agent_sonar_range) or is corrupt"
                )
        for name, value in new.items():
            setattr(self, name, value)
        self.mine_cells, self.mine_valid = mine_cells, valid
        self.stats_valid = torch.zeros_like(self.stats_valid)
        self.last_reward = torch.zeros_like(self.last_reward)
        self.generator.set_state(generator.get_state())
        self.has_been_reset = state["has_been_reset"]
        self._version += 1  # cached action masks are stale

    # ------------------------------------------------------------------ step
    def check_actions(self, action: Any, check_mask: bool | None = None) -> torch.Tensor:
        """Validate an action tensor; raise ``ValueError`` naming the agent and the field.

        Type, shape, dtype and the range 0..4 are always checked: a value outside 0..4 is
        never applied (action 7 would turn 225 degrees). ``check_mask`` (default:
        ``config.check_actions and config.masked_action == "error"``) also rejects masked
        moves of active agents; that is the part ``check_actions=False`` skips.
        """
        if check_mask is None:
            check_mask = self.config.check_actions and self.config.masked_action == "error"
        B, n = self.num_envs, self.n_agents
        if not isinstance(action, torch.Tensor):
            raise ValueError(
                f"action must be a torch.int64 tensor of shape [{B}, {n}], got {type(action).__name__}"
            )
        if action.shape != (B, n):
            raise ValueError(
                f"action must have shape [num_envs, n_agents] = [{B}, {n}] "
                f"(categorical indices, no trailing dim), got {list(action.shape)}"
            )
        if action.dtype != torch.int64:
            raise ValueError(f"action dtype must be torch.int64, got {action.dtype}")
        action = action.to(self.device)
        if self._fast is not None and self._fast.actions_ok(self, action, check_mask):
            return action  # the common case in one kernel call; errors are built below
        bad = (action < 0) | (action >= N_ACTIONS)
        if bool(bad.any()):
            b, i = (int(x) for x in bad.nonzero()[0])
            raise ValueError(
                f"action {int(action[b, i])} of agent {i} in field {b} is invalid: "
                f"allowed values are 0..{N_ACTIONS - 1} {list(ACTION_NAMES)}"
            )
        if check_mask:
            allowed = self.action_mask()
            ok = allowed.gather(-1, action.unsqueeze(-1)).squeeze(-1)
            if not bool(ok.all()):
                b, i = (int(x) for x in (~ok).nonzero()[0])
                a = int(action[b, i])
                legal = allowed[b, i].nonzero().squeeze(-1).tolist()
                raise ValueError(
                    f"action {a} ({ACTION_NAMES[a]}) of agent {i} in field {b} is masked: it "
                    f"leaves the grid from cell {self.pos[b, i].tolist()} heading "
                    f"{HEADING_NAMES[int(self.heading[b, i])]}; allowed actions are {legal} "
                    "(masked_action='noop' makes masked moves a no-op)"
                )
        return action

    def acting(self, copy: bool = True) -> torch.Tensor:
        """``[B,n]`` bool: the agents whose action the next :meth:`step` applies.

        Simultaneous mode: every active agent. Sequential mode: the active agent whose
        turn it is (``turn``), one per running field. Only these agents' transitions
        are experience: the env writes this as ``("agents", "mask")``. ``copy=False``
        (simultaneous mode): ``active`` itself, to be read only (an output tensor: a
        step rebinds it, a reset writes into a copy).
        """
        if not self.sequential:
            return self.active.clone() if copy else self.active
        return self.active & (self._arange_n == self.turn.unsqueeze(-1))

    def step(self, action: torch.Tensor) -> torch.Tensor:
        """Advance every field by one step; return the rewards ``[B,n]`` (a fresh tensor).

        Order within a step: all active agents turn and move at once; then per
        agent, mine (reward 0) beats target (reward 1) beats collision (reward
        0, both agents; same non-target cell or swapped cells); pursuit: a
        capture ends the trial for every predator (others: TEAM_CAPTURE), else
        the prey moves; then agents still active at ``max_steps`` time out
        (truncated, reward = utility). Every other active agent gets the utility
        ``1/(1+rd)`` (immediate mode) or 0 (delayed). Done agents are absorbing:
        frozen, reward 0.
        """
        if not self.has_been_reset:
            raise RuntimeError(
                "step() called before any reset: the fields hold no trial yet; call env.reset() first"
            )
        if self.sequential:
            return self._step_sequential(action)
        action = self.check_actions(action)
        if self._fast is not None:
            # The same single draw per step as _move_prey, so the stream matches.
            prey_rand = self._rand(self.num_envs, 8) if self.pursuit else None
            reward, mask = self._fast.step(self, action, prey_rand)
            # The kernel computed the new state's mask on the way: prime the cache.
            self._mask, self._mask_key = mask, (self.pos, self.heading, self.active, self._version)
            return reward
        B, G = self.num_envs, self.grid_size
        was_active = self.active
        pos_flat, flat, moves, new_pos, new_heading = self._turn_and_move(action, was_active)

        running = was_active.any(-1)
        t = self.t + running.long()
        steps = self.steps + was_active.long()

        on_mine = self.mines_flat.gather(1, flat) & was_active
        at_target = (flat == self._flat(self.target).unsqueeze(-1)) & was_active & ~on_mine
        eligible = was_active & ~on_mine & ~at_target
        occupancy = torch.zeros(B, G * G, dtype=torch.uint8, device=self.device)
        occupancy.scatter_add_(1, flat, eligible.to(torch.uint8))
        same_cell = eligible & (occupancy.gather(1, flat) >= 2)
        # swap[b,i,j]: i moved onto j's old cell while j moved onto i's old cell.
        swap = flat.unsqueeze(2) == pos_flat.unsqueeze(1)
        swap = swap & swap.transpose(1, 2) & ~self._eye
        mover = eligible & moves
        swapped = (swap & mover.unsqueeze(2) & mover.unsqueeze(1)).any(-1)
        collide = same_cell | swapped

        outcome, still = self._ended(was_active, at_target, on_mine, collide)

        target = self.target
        team = torch.zeros_like(still)
        if self.pursuit:
            captured = at_target.any(-1)
            team = still & captured.unsqueeze(-1)
            outcome = torch.where(team, Outcome.TEAM_CAPTURE, outcome)
            still = still & ~team
            target = self._move_prey(target, new_pos, still, running & ~captured)

        timeout = still & (t >= self.max_steps).unsqueeze(-1)
        outcome = torch.where(timeout, Outcome.TIMEOUT, outcome)
        still = still & ~timeout
        return self._commit(
            was_active, still, still, new_pos, new_heading, target, outcome, steps, t,
            at_target, at_target | on_mine | collide | team, timeout, team,
        )

    def _turn_and_move(
        self, action: torch.Tensor, movers: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Turn and move the ``movers`` (``[B,n]`` bool) by ``action``; the others stay.

        Returns ``(old flat cell, new flat cell, moved, new pos, new heading)``. A stuck agent
        (corner, facing it) turns in place; a masked move in "noop" mode neither turns nor
        moves.
        """
        pos_flat = self._flat(self.pos)
        turned = (self.heading + action - 2) % 8
        dest = _lookup(self._move_table, pos_flat * 8 + turned)
        inside = dest != self.grid_size**2  # not the off-grid sentinel
        stuck = _lookup(self._stuck_table, pos_flat * 8 + self.heading)
        moves = movers & inside
        turns = movers & (inside | stuck)
        flat = torch.where(moves, dest, pos_flat)
        return pos_flat, flat, moves, self._unflat(flat), torch.where(turns, turned, self.heading)

    def _ended(
        self, was_active: torch.Tensor, at_target: torch.Tensor, on_mine: torch.Tensor, collide: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(outcome, still active)`` after a move: mine beats target beats collision."""
        outcome = torch.where(at_target, Outcome.SUCCESS, self.outcome)
        outcome = torch.where(on_mine, Outcome.MINE, outcome)
        outcome = torch.where(collide, Outcome.COLLISION, outcome)
        return outcome, was_active & ~(at_target | on_mine | collide)

    def _commit(
        self,
        was_active: torch.Tensor,
        still: torch.Tensor,
        earns: torch.Tensor,
        new_pos: torch.Tensor,
        new_heading: torch.Tensor,
        target: torch.Tensor,
        outcome: torch.Tensor,
        steps: torch.Tensor,
        t: torch.Tensor,
        at_target: torch.Tensor,
        terminal: torch.Tensor,
        timeout: torch.Tensor,
        team: torch.Tensor,
    ) -> torch.Tensor:
        """Rewards, observations and the new state of a step (both move orders); returns the rewards.

        ``earns``: the still-active agents paid the utility in immediate mode; ``terminal``:
        the agents that ended with ``terminated`` this step.
        """
        utility = _lookup(self._range_table, self._offset_index(new_pos, target))  # 1 / (1 + rd)
        zero = torch.zeros_like(utility)
        reward = torch.where(earns, utility, zero) if self.immediate else zero
        # A timeout pays the utility unless timeout_reward="zero" (then 0: not in `earns`).
        reward = torch.where((timeout | team) if self.timeout_pays else team, utility, reward)
        reward = torch.where(at_target, torch.ones_like(utility), reward)
        new_obs = self.compute_obs(
            new_pos, new_heading, target, self.mine_cells, self.mine_valid, still
        )
        # Rebind (never mutate) so tensors handed out earlier keep their values.
        self.pos, self.heading, self.target = new_pos, new_heading, target
        self.active, self.outcome, self.steps, self.t = still, outcome, steps, t
        self.terminated = self.terminated | terminal
        self.truncated = self.truncated | timeout
        self.obs = torch.where(was_active.unsqueeze(-1), new_obs, self.obs)
        self.stats_valid = was_active.any(-1) & ~still.any(-1)
        self.last_reward = reward
        if self.config.record_trails:
            # Row k: the positions after the k-th step (sequential: the k-th round, rewritten
            # by each move of the round).
            row = t.clamp(max=self.max_steps)
            self.trail[self._arange_b, row] = new_pos
            self.target_trail[self._arange_b, row] = target
        return reward.clone()

    def _step_sequential(self, action: torch.Tensor) -> torch.Tensor:
        """One move of the agent whose turn it is, in every running field (``move_order="sequential"``).

        The paper's simulator runs each AV's sense-act-learn cycle in turn, so every
        agent senses the others where they are when it moves. Rules of a move: the
        mover turns and moves as in :meth:`step`; mine beats target beats collision;
        a collision is a move onto a cell where another active agent stands, and both
        fail (reward 0). Pursuit: a capture ends the trial for every predator. The
        mover times out after its ``max_steps``-th move. When every active agent has
        moved once (the round ends), the prey moves (pursuit) and the turn goes back to
        the first active agent. Only the mover's reward is its transition's; the other
        agents get 0 (TEAM_CAPTURE: the utility, as in simultaneous mode).
        """
        B, n = self.num_envs, self.n_agents
        mover = self.acting()
        if not isinstance(action, torch.Tensor) or action.shape != (B, n) or action.dtype != torch.int64:
            action = self.check_actions(action)  # raises the shape / dtype error
        action = action.to(self.device)
        # Only the movers' actions are applied, so only theirs are checked: the others get
        # an allowed filler (any in-range value when masks are not checked).
        if self.config.check_actions and self.config.masked_action == "error":
            filler = self.action_mask().to(torch.uint8).argmax(-1)
        else:
            filler = torch.full_like(action, 2)
        action = self.check_actions(torch.where(mover, action, filler))
        if self._fast is not None:
            # The same single draw per step as the torch rules below, so the stream matches.
            prey_rand = self._rand(B, 8) if self.pursuit else None
            reward, mask = self._fast.step_sequential(self, action, prey_rand)
            # The kernel computed the new state's mask on the way: prime the cache.
            self._mask, self._mask_key = mask, (self.pos, self.heading, self.active, self._version)
            return reward
        was_active = self.active
        pos_flat, flat, moves, new_pos, new_heading = self._turn_and_move(action, mover)
        running = was_active.any(-1)
        steps = self.steps + mover.long()

        on_mine = self.mines_flat.gather(1, flat) & mover
        at_target = (flat == self._flat(self.target).unsqueeze(-1)) & mover & ~on_mine
        # The mover's cell after its move (one mover per running field; -1 if none moved).
        entered = torch.where(moves & ~on_mine & ~at_target, flat, -1).amax(-1, keepdim=True)
        hit = was_active & ~mover & (pos_flat == entered)
        collide = hit | (mover & hit.any(-1, keepdim=True))

        outcome, still = self._ended(was_active, at_target, on_mine, collide)

        # The next turn: the first still-active agent after the mover; none left = round over.
        after = still & (self._arange_n > self.turn.unsqueeze(-1))
        has_after = after.any(-1)
        next_turn = torch.where(has_after, after.to(torch.uint8).argmax(-1), still.to(torch.uint8).argmax(-1))
        round_end = running & ~has_after

        target = self.target
        team = torch.zeros_like(still)
        captured = at_target.any(-1)
        prey_rand = self._rand(B, 8) if self.pursuit else None
        if self.pursuit:
            team = still & captured.unsqueeze(-1)
            outcome = torch.where(team, Outcome.TEAM_CAPTURE, outcome)
            still = still & ~team
            # As in step: the prey moves before the timeouts, so a mover that times out on
            # this move still blocks its cell (the prey never lands on it).
            target = self._move_prey(target, new_pos, still, round_end & ~captured, prey_rand)

        timeout = still & mover & (steps >= self.max_steps)
        outcome = torch.where(timeout, Outcome.TIMEOUT, outcome)
        still = still & ~timeout
        self.turn = torch.where(still.any(-1), next_turn, torch.zeros_like(next_turn))
        return self._commit(
            was_active, still, still & mover, new_pos, new_heading, target, outcome, steps,
            steps.amax(-1),  # t: rounds begun
            at_target, at_target | on_mine | collide | team, timeout, team,
        )

    def _move_prey(
        self,
        target: torch.Tensor,
        agent_pos: torch.Tensor,
        agent_active: torch.Tensor,
        moving: torch.Tensor,
        rand: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Section 4.2: the prey moves one cell in a uniformly random direction of 8.

        Never off-grid, onto a mine or onto an active agent; it stays when no
        move is legal. Draws 8 scores per field every step (also for fields that
        do not move) so the random stream does not depend on other fields.
        """
        B, G = self.num_envs, self.grid_size
        dest = _lookup(
            self._move_table,
            self._flat(target).unsqueeze(-1) * 8 + torch.arange(8, device=self.device),
        )
        # Sentinel column True: moving off the grid is as illegal as moving onto a mine.
        blocked = torch.cat((self.mines_flat, self.mines_flat.new_ones(B, 1)), dim=1).gather(
            1, dest
        )
        occupancy = torch.zeros(B, G * G + 1, dtype=torch.uint8, device=self.device)
        occupancy.scatter_add_(1, self._flat(agent_pos), agent_active.to(torch.uint8))
        legal = ~blocked & (occupancy.gather(1, dest) == 0)
        scores = torch.where(
            legal, self._rand(B, 8) if rand is None else rand, torch.full_like(legal, -1.0, dtype=torch.float32)
        )
        choice = scores.argmax(-1)
        go = moving & legal.any(-1)
        new = self._unflat(dest[self._arange_b, choice])
        return torch.where(go.unsqueeze(-1), new, target)
