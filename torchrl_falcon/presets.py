"""Starting configurations for envs other than the minefield: ``falcon_preset(name)``.

The :class:`~torchrl_falcon.td_falcon.TDFalconConfig` defaults are the paper's minefield
values (section 4.1): complement-coded sonar readings, bounded Q-learning (eq. 8), rewards
in [0, 1]. Two kinds of gymnasium observation need other settings; both presets expect the
observation mapped into [0, 1] by :class:`~torchrl_falcon.transforms.FalconInputs`.

``"tabular"``: one-hot states (FrozenLake, CliffWalking, Taxi: a ``Discrete`` observation
one-hot encoded). Why each setting:

- ``state_complement=False``: complement coding ``(s, 1 - s)`` makes two different one-hot
  states of ``n`` match at ``(n - 2) / n`` (they differ in 2 of ``2n`` inputs): 0.958 for
  CliffWalking's 48 states, above any useful state vigilance, so states merge into one
  category and their Q values mix. Without it a one-hot state matches a node of another
  state at 0 (eq. 4), so every state keeps its own nodes at any ``rho_s > 0``.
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
  with every reward <= 0 it is optimistic, so untried moves are tried first.
- ``td_alpha=0.5``. Stochastic transitions (slippery FrozenLake): average the outcomes,
  either with a small TD step and the default template overwrite (``td_alpha=0.1``, or 0.05)
  or with ``reward_learning="mean"`` (the template is the running mean of the TD targets,
  floored by ``reward_lr``, e.g. 0.05) and a full TD step, ``td_alpha=1.0``. Not both: the
  mean of targets that move Q by 0.1 of the TD error barely moves (measured through
  ``scripts/train.py`` on slippery FrozenLake: ``mean`` with ``td_alpha=0.1`` stays at 0.02
  greedy success over 8k steps; overwrite with ``td_alpha=0.1`` reaches 0.62-0.68 in 10k
  steps, docs/benchmarks.md; 0.72 over 100k steps in a lean loop, 5 seeds).

``"continuous"``: a Box observation scaled into [0, 1] by its bounds (CartPole, MountainCar):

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
  greedy policy pushes one way and the return stays ~11 (configs/gym/cartpole_falcon.yaml). Regions multiply with the dimensions:
  raise ``initial_capacity`` (e.g. 1024) to avoid re-allocations.
- Measured (CartPole-v1, ``FalconInputs`` bounds x 2.4, v 3, angle 0.21, angular v 3.5 with
  ``clamp=True``, ``q_range=(0, 20)``, epsilon 0.1, seed 0): the greedy return over 5 episodes
  rises from 10-12 (5k steps) to 30-100 (15k-30k steps), 304 nodes; it learns, but does
  not reach CartPole's 195 in 30k steps (rho 0.95 / discount 0.99 / td_alpha 0.2 did not do
  better). The tabular preset reaches the optimum: CliffWalking -13 in 3k steps (seeds 0-3,
  ``q_range=(-100, 0)``), deterministic FrozenLake 1.0 in 0.5-1.1k steps (seeds 0-2).

Every preset is a plain config: ``falcon_preset("tabular", td_alpha=0.1)`` changes fields.
"""

from __future__ import annotations

from typing import Any

from torchrl_falcon.td_falcon import TDFalconConfig

__all__ = ["PRESETS", "falcon_preset"]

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


def falcon_preset(name: str, **changes: Any) -> TDFalconConfig:
    """The ``name`` preset as a :class:`TDFalconConfig`, with ``changes`` applied.

    Raises:
        ValueError: an unknown preset (the message lists the presets).
        TypeError: a change that is not a ``TDFalconConfig`` field.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown FALCON preset {name!r}; the presets are {sorted(PRESETS)} (see torchrl_falcon.presets)")
    fields = set(TDFalconConfig.__dataclass_fields__)
    unknown = sorted(set(changes) - fields)
    if unknown:
        raise TypeError(f"falcon_preset({name!r}): {unknown} are not TDFalconConfig fields")
    return TDFalconConfig(**{**PRESETS[name], **changes})
