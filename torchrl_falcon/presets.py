"""Starting configurations for envs other than the minefield: ``falcon_preset(name)``.

The :class:`~torchrl_falcon.td_falcon.TDFalconConfig` defaults are the paper's minefield
values (section 4.1): complement-coded sonar readings, bounded Q-learning (eq. 8), rewards
in [0, 1]. Two kinds of gymnasium observation need other settings; both presets expect the
observation mapped into [0, 1] by :class:`~torchrl_falcon.transforms.FalconInputs`.
:func:`preset_for_env` builds a preset for an env and warns (``UserWarning``, via
:func:`preset_warnings`) when the env's input breaks what the preset assumes;
``FalconPolicy.from_env(env, preset=...)`` and the trainer's ``falcon.preset`` call it.

``"tabular"``: one-hot states (FrozenLake, CliffWalking, Taxi: a ``Discrete`` observation
one-hot encoded; Blackjack's ``Tuple`` of three ``Discrete``, a ``MultiDiscrete``: ``k``
one-hot blocks, one per discrete value). **Assumes**: every input dimension belongs to a
one-hot block (no Box or binary dimensions: without complement coding a 0 carries no
information, so such inputs do not tell states apart), and ``k`` blocks (counted by
``FalconInputs.layout.blocks``). Why each setting:

- ``state_complement=False``: complement coding ``(s, 1 - s)`` makes two different one-hot
  states of ``n`` match at ``(n - 2) / n`` (they differ in 2 of ``2n`` inputs): 0.958 for
  CliffWalking's 48 states, above any useful state vigilance, so states merge into one
  category and their Q values mix. Without it a state of ``k`` one-hot blocks matches a node
  of another state at (shared blocks) / ``k`` (eq. 4): 0 for one block, but two Blackjack
  states that share 2 of their 3 blocks match at 0.67.
- ``rho`` state ``1 - 1 / (2k)``: above ``(k - 1) / k``, so two different states never share
  a node (0.5 for one block, 0.833 for Blackjack's 3); ``falcon_preset("tabular",
  one_hot_blocks=k)``, and :func:`preset_for_env` counts ``k`` from the env.
- ``predict_vigilance="state_action"``: when reading Q(s, a), only nodes of this state and
  this action compete; an action never tried in ``s`` reads ``initial_q`` instead of the Q of
  a node learned elsewhere.
- ``td_rule="q_learning"`` (eq. 7): the plain TD target; the bounded rule (eq. 8) shrinks
  updates near the ends of [0, 1], which slows tables whose values sit near 0.
- ``rho`` reward 0 and ``reward_learning="overwrite"`` with ``beta`` 1: one node per
  (state, action) whose reward template is replaced by the TD target, i.e. a Q table
  updated by eq. 6-7 with rate ``td_alpha``. With the paper's fuzzy-AND reward learning
  (eq. 5) a template can only decrease, and a reward vigilance above 0 splits a pair into
  new nodes whenever its Q moves.
- ``initial_q=0.0``: the Q of an untried pair, in ``q_range`` units. Rewards outside
  [0, 1] (CliffWalking's -1 / -100, Taxi's -10 .. 20): pass ``q_range=(lo, hi)`` covering
  the rewards and returns, e.g. ``falcon_preset("tabular", q_range=(-100, 0))``; Q is then
  in raw reward units, 0 stays "no reward yet" (the shifted zero of the reward field), and
  with every reward <= 0 (a cost per step) it is optimistic, so untried moves are tried
  first. **Optimism needs a cost per step**: on a sparse-reward task (0 everywhere but the
  goal, FrozenLake) an ``initial_q`` above 0 makes a move that leaves the state unchanged
  (walking into a wall, a no-op) learn ``discount * max Q(s)``, which the untried optimistic
  moves keep high, so a greedy policy can repeat it forever; keep ``initial_q`` at the
  bottom of ``q_range`` there and explore with epsilon.
- ``td_alpha=0.5``. Stochastic transitions (slippery FrozenLake): average the outcomes,
  either with a small TD step and the default template overwrite (``td_alpha=0.1``, or 0.05)
  or with ``reward_learning="mean"`` (the template is the running mean of the TD targets,
  floored by ``reward_lr``, e.g. 0.05) and a full TD step, ``td_alpha=1.0``. Not both: the
  mean of targets that move Q by 0.1 of the TD error barely moves (measured through
  ``scripts/train.py`` on slippery FrozenLake: ``mean`` with ``td_alpha=0.1`` stays at 0.02
  greedy success over 8k steps; overwrite with ``td_alpha=0.1`` reaches 0.62-0.68 in 10k
  steps, docs/benchmarks.md; 0.72 over 100k steps in a lean loop, 5 seeds).

``"continuous"``: a Box observation scaled into [0, 1] by its bounds (CartPole, MountainCar).
**Assumes**: a low-dimensional Box whose states that must be told apart differ by more than
``(1 - rho_s) * d`` in L1 over the ``d`` scaled dimensions (a node's box may grow that
large). It warns for a one-hot (discrete) input (use ``"tabular"``) and when
``(1 - rho_s) * d >= 1`` (states that differ in one full-range dimension, a few pixels of an
image, a grid world's cell, may share a node: rho 0.9 merged every view of a small grid
world into 11 nodes); then raise ``rho`` state towards ``1 - 1 / (2d)``.

- ``state_complement=True``: each category is a box in state space (fuzzy ART, eq. 2 with
  complement coding); it is what lets a node cover a region of nearby states.
- ``rho`` state 0.9: a box may span at most 10% of the summed width of the dimensions
  (match = 1 - box size / d), so distinct regions get distinct nodes; lower values
  generalize more coarsely and learn faster but plateau lower.
- ``predict_vigilance="state_action"``, ``td_rule="q_learning"``, reward vigilance 0 with
  ``reward_learning="overwrite"``: as for ``"tabular"``, one Q value per (region, action).
- ``td_alpha=0.1``: a region holds many states, so each update moves its Q a little.
- Rewards: CartPole's +1 per step needs ``q_range=(0, 1 / (1 - discount))`` (= (0, 20)), else
  every target is clipped at 1 and nothing is learned. With such a range put ``initial_q`` at
  its top (optimistic, e.g. 20): at the preset's 0 every untried action looks worst, the
  greedy policy pushes one way and the return stays ~11 (configs/gym/cartpole_falcon.yaml).
  That works because CartPole pays every step; on a sparse reward keep ``initial_q`` at the
  bottom (see ``"tabular"``). Regions multiply with the dimensions:
  raise ``initial_capacity`` (e.g. 1024) to avoid re-allocations.
- Measured (CartPole-v1, ``FalconInputs`` bounds x 2.4, v 3, angle 0.21, angular v 3.5 with
  ``clamp=True``, ``q_range=(0, 20)``, epsilon 0.1, seed 0): the greedy return over 5 episodes
  rises from 10-12 (5k steps) to 30-100 (15k-30k steps), 304 nodes; it learns, but does
  not reach CartPole's 195 in 30k steps (rho 0.95 / discount 0.99 / td_alpha 0.2 did not do
  better). The tabular preset reaches the optimum: CliffWalking -13 in 3k steps (seeds 0-3,
  ``q_range=(-100, 0)``), deterministic FrozenLake 1.0 in 0.5-1.1k steps (seeds 0-2).

Every preset is a plain config: ``falcon_preset("tabular", td_alpha=0.1)`` changes fields.
In a training config, ``falcon.preset: tabular`` fills every ``falcon`` key the config does
not set with the preset's value (the state vigilance counted from the env's observation).
"""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING, Any

from torchrl_falcon.td_falcon import TDFalconConfig

if TYPE_CHECKING:
    from torchrl_falcon.transforms import InputLayout

__all__ = [
    "PRESETS",
    "check_env",
    "falcon_preset",
    "find_inputs",
    "preset_fields",
    "preset_for_env",
    "preset_warnings",
    "space_blocks",
    "tabular_rho",
]

_TABULAR: dict[str, Any] = dict(
    state_complement=False,
    predict_vigilance="state_action",
    td_rule="q_learning",
    rho=(0.5, 0.2, 0.0),
    beta=(1.0, 1.0, 1.0),
    reward_learning="overwrite",
    initial_q=0.0,
    td_alpha=0.5,
    discount=0.95,
)

#: Field values of each preset (documented in the module doc). "continuous" differs from
#: "tabular" only where a continuous state needs it: complement coding, a finer state
#: vigilance and a smaller TD step.
PRESETS: dict[str, dict[str, Any]] = {
    "tabular": _TABULAR,
    "continuous": {**_TABULAR, "state_complement": True, "rho": (0.9, 0.2, 0.0), "td_alpha": 0.1},
}
"""name -> the :class:`~torchrl_falcon.td_falcon.TDFalconConfig` settings of that preset (see the module doc)."""


def tabular_rho(one_hot_blocks: int) -> float:
    """The tabular preset's state vigilance for ``k`` one-hot blocks: ``1 - 1 / (2k)``.

    Two different states share at most ``k - 1`` blocks, so they match at most at
    ``(k - 1) / k`` < ``1 - 1 / (2k)``; the same state matches at 1.
    """
    k = int(one_hot_blocks)
    if k < 1:
        raise ValueError(f"one_hot_blocks must be >= 1 (the one-hot blocks of the state), got {one_hot_blocks!r}")
    return 1.0 - 1.0 / (2 * k)


def preset_fields(name: str, *, one_hot_blocks: int = 1) -> dict[str, Any]:
    """The field values of preset ``name`` (``"tabular"``: its state vigilance for ``one_hot_blocks``)."""
    if name not in PRESETS:
        raise ValueError(f"unknown FALCON preset {name!r}; the presets are {sorted(PRESETS)} (see torchrl_falcon.presets)")
    out = dict(PRESETS[name])
    if name == "tabular":
        out["rho"] = (tabular_rho(one_hot_blocks), *out["rho"][1:])
    return out


def falcon_preset(name: str, *, one_hot_blocks: int = 1, **changes: Any) -> TDFalconConfig:
    """The ``name`` preset as a :class:`TDFalconConfig`, with ``changes`` applied.

    ``one_hot_blocks``: ``"tabular"``: the one-hot blocks of the state (a Discrete: 1, the
    default; Blackjack's Tuple: 3); sets the state vigilance to :func:`tabular_rho`.

    Raises:
        ValueError: an unknown preset (the message lists the presets).
        TypeError: a change that is not a ``TDFalconConfig`` field.

    Args:
        name: the preset, a key of :data:`PRESETS` (``"tabular"``, ``"continuous"``).
        one_hot_blocks: ``"tabular"`` only: the one-hot blocks of the state.
        **changes: ``TDFalconConfig`` fields that replace the preset's.

    Returns:
        The config.

    Examples:
        >>> from torchrl_falcon import falcon_preset
        >>> falcon_preset("tabular").rho, falcon_preset("continuous").rho
        ((0.5, 0.2, 0.0), (0.9, 0.2, 0.0))
        >>> falcon_preset("tabular", one_hot_blocks=3).rho[0]  # Blackjack's 3 blocks
        0.8333333333333334
        >>> falcon_preset("tabular", discount=0.9).discount
        0.9
    """
    fields_ = preset_fields(name, one_hot_blocks=one_hot_blocks)
    unknown = sorted(set(changes) - set(TDFalconConfig.__dataclass_fields__))
    if unknown:
        raise TypeError(f"falcon_preset({name!r}): {unknown} are not TDFalconConfig fields")
    return TDFalconConfig(**{**fields_, **changes})


def find_inputs(env: Any) -> Any:
    """The env's :class:`~torchrl_falcon.transforms.FalconInputs` transform, or None."""
    from torchrl.envs import TransformedEnv

    from torchrl_falcon.transforms import FalconInputs

    while isinstance(env, TransformedEnv):
        t = env.transform
        for sub in (t, *getattr(t, "transforms", ())):
            if isinstance(sub, FalconInputs):
                return sub
        env = env.base_env
    return None


def preset_warnings(name: str, config: TDFalconConfig, layout: InputLayout) -> list[str]:
    """What in ``layout`` (``FalconInputs.layout``) breaks preset ``name``'s assumptions,
    given the ``config`` built from it (one message per problem, each with the fix)."""
    out: list[str] = []
    rho = float(config.rho[0])
    d, k = layout.dims, layout.blocks
    if name == "tabular":
        other = layout.scaled_dims + layout.binary_dims
        if other:
            out.append(
                f"falcon preset 'tabular' assumes one-hot states, but {other} of the {d} input dimensions are "
                f"{'Box' if layout.scaled_dims else 'binary'} values (without complement coding such inputs do not tell "
                "states apart): use preset 'continuous', or a discrete observation (docs/your_env.md)"
            )
        if k > 1 and not config.state_complement and rho <= (k - 1) / k:
            out.append(
                f"falcon preset 'tabular': the state has {k} one-hot blocks, so two states sharing {k - 1} of them "
                f"match at {(k - 1) / k:.3g} >= rho[0]={rho:.3g} and share a node: set rho[0] above {(k - 1) / k:.3g}, "
                f"e.g. {tabular_rho(k):.4g} (falcon_preset('tabular', one_hot_blocks={k}))"
            )
        if config.state_complement and k:
            out.append(
                "falcon preset 'tabular' with state_complement=True: one-hot states of n values match at (n - 2) / n and "
                "merge; set state_complement=False"
            )
    elif name == "continuous":
        if k and not layout.scaled_dims:
            out.append(
                f"falcon preset 'continuous' assumes a Box observation, but the input is {k} one-hot block(s): "
                "use preset 'tabular'"
            )
        elif d and (1.0 - rho) * d >= 1.0 - 1e-9:  # 0.1 * 10 is 0.999... in floats
            out.append(
                f"falcon preset 'continuous' with rho[0]={rho:.3g} on {d} input dimensions: a node may cover states "
                f"that differ by up to {(1.0 - rho) * d:.3g} (L1, in [0, 1] units), i.e. in whole dimensions (pixels of "
                f"an image, a grid world's cells), so such states share nodes: raise rho[0] towards 1 - 1/(2d) = "
                f"{1.0 - 1.0 / (2 * d):.4g}, or give a low-dimensional or discrete observation (docs/your_env.md)"
            )
    return out


def _warn(messages: list[str]) -> None:
    for msg in messages:
        warnings.warn(msg, UserWarning, stacklevel=3)


def preset_for_env(name: str, env: Any, **changes: Any) -> TDFalconConfig:
    """Preset ``name`` for ``env``: the tabular state vigilance counted from the env's
    :class:`~torchrl_falcon.transforms.FalconInputs` (its ``layout.blocks``), and a
    ``UserWarning`` for each assumption the input breaks (:func:`preset_warnings`).

    An env without ``FalconInputs`` (an observation already in [0, 1]) gets the preset as
    :func:`falcon_preset` gives it, unchecked.
    """
    inputs = find_inputs(env)
    layout = inputs.layout if inputs is not None else None
    blocks = layout.blocks if layout is not None and layout.blocks else 1
    config = falcon_preset(name, one_hot_blocks=blocks, **changes)
    if layout is not None:
        _warn(preset_warnings(name, config, layout))
    return config


def check_env(name: str, config: TDFalconConfig, env: Any) -> None:
    """Warn (``UserWarning``) for each assumption of preset ``name`` that ``env``'s input breaks."""
    inputs = find_inputs(env)
    if inputs is not None:
        _warn(preset_warnings(name, config, inputs.layout))


def space_blocks(space: Any) -> int:
    """One-hot blocks of a (flattened) gymnasium observation space: Discrete 1, MultiDiscrete one
    per entry, anything else 0 (what ``FalconInputs.layout.blocks`` will count)."""
    from gymnasium import spaces

    if isinstance(space, spaces.Discrete):
        return 1
    if isinstance(space, spaces.MultiDiscrete):
        return int(space.nvec.size)
    return 0
