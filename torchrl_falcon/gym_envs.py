"""Gymnasium envs for the trainer (``env.kind: gym``): ``GymEnv`` + the input transform.

:func:`make_gym_env` builds ``TransformedEnv(GymEnv(env.id, **env.kwargs), FalconInputs)``
for a flat single-agent env with a discrete action space (categorical actions, key
``"action"``):

- ``env.inputs: falcon`` (default): :class:`~torchrl_falcon.transforms.FalconInputs`: a
  discrete observation (FrozenLake's cell, Taxi's state) becomes a one-hot float vector; a
  Box observation is scaled to [0, 1] per dimension with the space's bounds, or
  ``env.obs_low`` / ``env.obs_high`` where given (required for unbounded dimensions such
  as CartPole's velocities). A value outside the bounds raises unless ``env.obs_clamp:
  true`` clips it. FALCON's fuzzy ART needs inputs in [0, 1]; the DQN baseline gets the
  same inputs so both learn from the same features.
- ``env.inputs: raw``: a Box observation as the env gives it (DQN only).

An env registered without a time limit (CliffWalking-v1) needs ``env.max_episode_steps``:
a greedy policy that walks in circles would otherwise never end an episode.
"""

from __future__ import annotations

from typing import Any

import torch
from torchrl.data import Categorical
from torchrl.envs import EnvBase, GymEnv, TransformedEnv

from torchrl_falcon.transforms import FalconInputs

__all__ = ["make_gym_env"]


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
    else:
        if isinstance(obs, Categorical) and (env_cfg.obs_low is not None or env_cfg.obs_high is not None):
            raise ValueError(f"env.obs_low/obs_high are for Box observations; {env_id!r} has a discrete one (remove them)")
        try:
            env = TransformedEnv(base, FalconInputs(low=env_cfg.obs_low, high=env_cfg.obs_high, clamp=env_cfg.obs_clamp))
            env.observation_spec  # noqa: B018  (the transformed spec is built lazily: fail here, not at the first step)
        except ValueError as exc:  # e.g. unbounded dimensions without env.obs_low / env.obs_high
            raise ValueError(f"env.id={env_id!r}: {exc} (config: env.obs_low / env.obs_high, env.obs_clamp)") from None
    if seed is not None:
        env.set_seed(int(seed))
    return env
