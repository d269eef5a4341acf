"""Gymnasium envs for the trainer (``env.kind: gym``): ``GymEnv`` + an input transform.

:func:`make_gym_env` builds ``TransformedEnv(GymEnv(env.id, **env.kwargs), inputs)`` for a
flat single-agent env with a discrete action space (categorical actions, key ``"action"``):

- ``env.inputs: falcon`` (default): a discrete observation (FrozenLake's cell, Taxi's state)
  becomes a one-hot float vector; a Box observation is scaled to [0, 1] per dimension with
  the space's bounds, or ``env.obs_low`` / ``env.obs_high`` where given (required for
  unbounded dimensions such as CartPole's velocities; values outside those bounds are
  clipped to them, which is what the bounds mean). FALCON's fuzzy ART needs inputs in
  [0, 1]; the DQN baseline gets the same inputs so both learn from the same features.
- ``env.inputs: raw``: a Box observation as the env gives it (DQN only).

An env registered without a time limit (CliffWalking-v1) needs ``env.max_episode_steps``:
a greedy policy that walks in circles would otherwise never end an episode.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical, Composite
from torchrl.envs import EnvBase, GymEnv, TransformedEnv
from torchrl.envs.transforms import Transform

__all__ = ["GymInputs", "make_gym_env"]


class GymInputs(Transform):
    """``"observation"`` -> float [0, 1] features: one-hot of a discrete obs, or a scaled Box.

    Args:
        n: number of discrete observations (one-hot width); None for a Box observation.
        low, high: per-dimension bounds of a Box observation (finite); values are clipped
            into them before scaling.
    """

    def __init__(self, n: int | None = None, low: torch.Tensor | None = None, high: torch.Tensor | None = None) -> None:
        super().__init__(in_keys=["observation"], out_keys=["observation"])
        if (n is None) == (low is None or high is None):
            raise ValueError("GymInputs: give n (discrete observation) or low and high (Box observation), not both")
        self.n = n
        if low is not None:
            low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
            if not bool(torch.isfinite(low).all() and torch.isfinite(high).all()) or not bool((high > low).all()):
                raise ValueError(f"GymInputs: bounds must be finite with high > low, got low={low.tolist()}, high={high.tolist()}")
            self.register_buffer("low", low)
            self.register_buffer("high", high)
        else:
            self.low = self.high = None

    @property
    def width(self) -> int:
        return int(self.n) if self.n is not None else int(self.low.numel())

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        if self.n is not None:
            return torch.nn.functional.one_hot(obs.long(), self.n).to(torch.float32)
        x = obs.to(torch.float32)
        return ((torch.minimum(torch.maximum(x, self.low), self.high) - self.low) / (self.high - self.low)).clamp(0.0, 1.0)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = observation_spec["observation"]
        lead = spec.shape if self.n is not None else spec.shape[:-1]
        observation_spec["observation"] = Bounded(
            low=0.0, high=1.0, shape=(*lead, self.width), dtype=torch.float32, device=spec.device
        )
        return observation_spec


def make_gym_env(
    env_cfg: Any,
    *,
    device: str | torch.device = "cpu",
    seed: int | None = None,
    num_envs: int | None = None,
) -> EnvBase:
    """``TransformedEnv(GymEnv(...), GymInputs)`` from an ``env`` section with ``kind: gym``.

    Args:
        env_cfg: :class:`~torchrl_falcon.train_config.EnvConfig` (``id``, ``kwargs``,
            ``max_episode_steps``, ``inputs``, ``obs_low``, ``obs_high``, ``num_envs``).
        device: torch device of the tensors.
        seed: seeds the env (``env.set_seed``); None: unseeded.
        num_envs: overrides ``env_cfg.num_envs`` (the evaluator uses 1).
    """
    import gymnasium as gym

    env_id = env_cfg.id
    try:
        spec = gym.spec(env_id)
    except gym.error.Error as exc:
        raise ValueError(f"env.id={env_id!r} is not a registered gymnasium env ({exc})") from None
    limit = env_cfg.max_episode_steps if env_cfg.max_episode_steps is not None else spec.max_episode_steps
    if limit is None:
        raise ValueError(
            f"env.id={env_id!r} has no registered time limit: set env.max_episode_steps (e.g. 200), "
            "or an episode of a policy that never reaches a terminal state never ends"
        )
    n = int(num_envs if num_envs is not None else env_cfg.num_envs)
    if n != 1:
        raise ValueError(
            f"env.num_envs={n} is not supported for env.kind gym yet: allowed value 1 "
            "(the learner learns after every step of one env, as on the minefield)"
        )
    kwargs = dict(env_cfg.kwargs)
    kwargs["max_episode_steps"] = int(limit)
    try:
        base = GymEnv(env_id, categorical_action_encoding=True, device=device, **kwargs)
    except TypeError as exc:
        raise ValueError(f"env.kwargs={env_cfg.kwargs!r} do not fit {env_id!r}: {exc}") from None
    act = base.full_action_spec["action"]
    if not isinstance(act, Categorical):
        raise ValueError(f"env.id={env_id!r} has action spec {type(act).__name__}: the trainer needs a discrete (Categorical) action space")
    obs = base.observation_spec["observation"]
    if env_cfg.inputs == "raw":
        if isinstance(obs, Categorical):
            raise ValueError(f"env.inputs='raw' needs a Box observation; {env_id!r} has a discrete one: use env.inputs: falcon (one-hot)")
        env: EnvBase = base
    elif isinstance(obs, Categorical):
        if env_cfg.obs_low is not None or env_cfg.obs_high is not None:
            raise ValueError(f"env.obs_low/obs_high are for Box observations; {env_id!r} has a discrete one (remove them)")
        env = TransformedEnv(base, GymInputs(n=int(obs.space.n)))
    else:
        low, high = _bounds(env_id, obs, env_cfg.obs_low, env_cfg.obs_high)
        env = TransformedEnv(base, GymInputs(low=low, high=high))
    if seed is not None:
        env.set_seed(int(seed))
    return env


def _bounds(env_id: str, spec: Any, low_cfg: list[float] | None, high_cfg: list[float] | None) -> tuple[torch.Tensor, torch.Tensor]:
    d = int(spec.shape[-1]) if len(spec.shape) else 1
    low = spec.space.low.reshape(-1).to(torch.float64).clone()
    high = spec.space.high.reshape(-1).to(torch.float64).clone()
    for name, given, target in (("obs_low", low_cfg, low), ("obs_high", high_cfg, high)):
        if given is None:
            continue
        if len(given) != d:
            raise ValueError(f"env.{name} has {len(given)} values but {env_id!r} observations have {d} dimensions")
        target.copy_(torch.tensor(given, dtype=torch.float64))
    # float32 spaces use +-3.4e38 for "unbounded" (CartPole's velocities): treat as infinite.
    bad = [i for i in range(d) if not (math.isfinite(low[i]) and math.isfinite(high[i])) or abs(low[i]) > 1e30 or abs(high[i]) > 1e30]
    if bad:
        raise ValueError(
            f"{env_id!r} observation dimensions {bad} are unbounded: give finite bounds for every dimension in "
            f"env.obs_low and env.obs_high (space low={low.tolist()}, high={high.tolist()})"
        )
    if not bool((high > low).all()):
        raise ValueError(f"env.obs_low must be below env.obs_high in every dimension (low={low.tolist()}, high={high.tolist()})")
    return low.float(), high.float()
