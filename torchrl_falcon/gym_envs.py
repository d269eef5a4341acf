"""Gymnasium envs for the trainer (``env.kind: gym``): ``GymWrapper`` + the input transform.

:func:`make_gym_env` builds ``TransformedEnv(GymWrapper(make_gymnasium_env(env)), FalconInputs)``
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

The gymnasium env is :func:`make_gymnasium_env`'s: ``gymnasium.make(env.id, **env.kwargs)``
(an id ``pkg:EnvId`` imports ``pkg`` first, as ``gymnasium.make`` does), then the
``env.wrappers`` in order (``{path: gymnasium.wrappers.FlattenObservation, kwargs: {}}``),
then, for a ``Tuple`` or ``Dict`` observation, :class:`FlattenSpaces`. The evaluator builds
its held-out envs with the same function. See docs/your_env.md.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from torchrl.data import Categorical
from torchrl.envs import EnvBase, GymWrapper, TransformedEnv

from torchrl_falcon.transforms import FalconInputs

__all__ = ["FlattenSpaces", "import_object", "make_gym_env", "make_gymnasium_env", "registered_spec", "wrapper_problem"]

_DISCRETE = (spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary)


def _leaves(space: spaces.Space, where: str = "") -> list[tuple[str, spaces.Space]]:
    """The non-composite subspaces of a (nested) Tuple / Dict space, in gymnasium's order."""
    if isinstance(space, spaces.Tuple):
        return [leaf for i, sub in enumerate(space.spaces) for leaf in _leaves(sub, f"{where}[{i}]")]
    if isinstance(space, spaces.Dict):
        return [leaf for key, sub in space.spaces.items() for leaf in _leaves(sub, f"{where}[{key!r}]")]
    if isinstance(space, (*_DISCRETE, spaces.Box)):
        return [(where, space)]
    raise ValueError(
        f"FlattenSpaces: the observation subspace {where or '(root)'} is {space}: supported are Discrete, "
        "MultiDiscrete, MultiBinary and Box inside Tuple / Dict"
    )


def _values(obs: Any, space: spaces.Space) -> list[Any]:
    """The leaf values of ``obs`` in the order of :func:`_leaves`."""
    if isinstance(space, spaces.Tuple):
        return [v for sub, o in zip(space.spaces, obs, strict=True) for v in _values(o, sub)]
    if isinstance(space, spaces.Dict):
        return [v for key, sub in space.spaces.items() for v in _values(obs[key], sub)]
    return [obs]


class FlattenSpaces(gym.ObservationWrapper):
    """A gymnasium wrapper: a ``Tuple`` / ``Dict`` observation (nested too) as one flat vector.

    TorchRL's ``GymWrapper`` cannot step a ``Tuple`` observation (Blackjack-v1's
    ``Tuple(Discrete(32), Discrete(11), Discrete(2))`` fails at reset) and turns a ``Dict``
    into separate entries; FALCON wants one ``"observation"`` vector. Apply this wrapper to
    the gymnasium env before ``GymWrapper``; ``env.kind: gym`` does it itself.

    - Every leaf discrete (``Discrete``, ``MultiDiscrete``, ``MultiBinary``): the observation
      is ``MultiDiscrete(nvec)``, one entry per discrete value (a ``Discrete(n, start=s)``
      shifted to ``0 .. n-1``; a ``MultiBinary`` bit is a ``Discrete(2)``).
      :class:`~torchrl_falcon.transforms.FalconInputs` one-hot codes each entry: one block
      per entry (``FalconInputs.layout.blocks``), which the ``tabular`` preset counts.
    - Otherwise (a ``Box`` leaf among them): a float32 ``Box``; each discrete value one-hot
      (bounds [0, 1]), each Box leaf raveled with its own bounds (an unbounded one needs
      ``FalconInputs(low=..., high=...)``, i.e. ``env.obs_low`` / ``env.obs_high``).

    ``blocks`` is the number of one-hot blocks, ``names`` the leaf of each flat entry
    (``[0]``, ``['agent']``) for messages.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        space = env.observation_space
        if not isinstance(space, (spaces.Tuple, spaces.Dict)):
            raise ValueError(f"FlattenSpaces: the observation space is {space}, not a Tuple or Dict: nothing to flatten")
        self._space = space
        leaves = _leaves(space)
        # (start, n) of every discrete value, in order: a Discrete is one, MultiDiscrete / MultiBinary one per entry
        self._nvec: list[int] = []
        self.names: list[str] = []
        self.discrete = all(isinstance(s, _DISCRETE) for _, s in leaves)
        lows: list[np.ndarray] = []
        highs: list[np.ndarray] = []
        for where, s in leaves:
            if isinstance(s, spaces.Discrete):
                nvec = [int(s.n)]
            elif isinstance(s, spaces.MultiDiscrete):
                if np.any(s.start != 0):
                    raise ValueError(f"FlattenSpaces: the MultiDiscrete at {where} has start={s.start.tolist()}; only start 0 is supported")
                nvec = [int(n) for n in np.asarray(s.nvec).ravel()]
            elif isinstance(s, spaces.MultiBinary):
                nvec = [2] * int(np.prod(s.shape))
            else:
                n = int(np.prod(s.shape))
                lows.append(np.asarray(s.low, dtype=np.float64).ravel())
                highs.append(np.asarray(s.high, dtype=np.float64).ravel())
                self.names += [where] * n
                continue
            self._nvec += nvec
            self.names += [where] * (len(nvec) if self.discrete else sum(nvec))
            if not self.discrete:
                lows.append(np.zeros(sum(nvec)))
                highs.append(np.ones(sum(nvec)))
        self.blocks = len(self._nvec)
        self._leaf_spaces = [s for _, s in leaves]
        if self.discrete:
            self.observation_space = spaces.MultiDiscrete(np.asarray(self._nvec, dtype=np.int64))
        else:
            self.observation_space = spaces.Box(np.concatenate(lows), np.concatenate(highs), dtype=np.float32)

    def observation(self, observation: Any) -> np.ndarray:
        """The flat observation (``MultiDiscrete`` entries, or the ``Box`` vector)."""
        parts: list[np.ndarray] = []
        for v, s in zip(_values(observation, self._space), self._leaf_spaces, strict=True):
            if isinstance(s, spaces.Discrete):
                codes = np.asarray([int(v) - int(s.start)], dtype=np.int64)
                nvec = [int(s.n)]
            elif isinstance(s, (spaces.MultiDiscrete, spaces.MultiBinary)):
                codes = np.asarray(v, dtype=np.int64).ravel()
                nvec = [int(n) for n in np.asarray(s.nvec).ravel()] if isinstance(s, spaces.MultiDiscrete) else [2] * codes.size
            else:
                parts.append(np.asarray(v, dtype=np.float32).ravel())
                continue
            if self.discrete:
                parts.append(codes)
            else:
                parts.append(np.concatenate([np.eye(n, dtype=np.float32)[c] for c, n in zip(codes, nvec, strict=True)]))
        return np.concatenate(parts)


def import_object(path: str) -> Any:
    """``"pkg.mod.Name"`` or ``"pkg.mod:Name"`` -> the object (raises ``ValueError`` naming the path)."""
    if not isinstance(path, str) or not path.strip():
        raise ValueError(f"expected an import path like gymnasium.wrappers.FlattenObservation, got {path!r}")
    module, sep, attr = path.partition(":") if ":" in path else path.rpartition(".")
    if not module or not attr:
        raise ValueError(f"{path!r} is not an import path: write package.module.Name (or package.module:Name)")
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        raise ValueError(f"{path!r} does not import: {exc}") from None
    obj = mod
    for part in attr.split("."):
        if not hasattr(obj, part):
            names = [n for n in dir(mod) if not n.startswith("_")]
            import difflib

            close = difflib.get_close_matches(part, names, n=1)
            hint = f"; did you mean {module}{sep or '.'}{close[0]}?" if close else ""
            raise ValueError(f"{path!r}: module {module!r} has no attribute {part!r}{hint}")
        obj = getattr(obj, part)
    return obj


#: The keys of one ``env.wrappers`` entry.
WRAPPER_KEYS = ("path", "kwargs")


def wrapper_problem(index: int, entry: Any) -> tuple[Any, dict[str, Any]] | str:
    """``(wrapper class, kwargs)`` of the ``env.wrappers[index]`` entry, or the problem (one line)."""
    import difflib

    key = f"env.wrappers[{index}]"
    if not isinstance(entry, Mapping):
        return f"{key}: expected a mapping {{path: package.module.Wrapper, kwargs: {{...}}}}, got {type(entry).__name__} {entry!r}"
    unknown = [k for k in entry if k not in WRAPPER_KEYS]
    if unknown:
        close = difflib.get_close_matches(str(unknown[0]), WRAPPER_KEYS, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        return f"{key}: unknown key {unknown[0]!r}{hint} valid keys: {', '.join(WRAPPER_KEYS)}"
    if "path" not in entry:
        return f"{key}: missing key 'path' (the wrapper's import path, e.g. gymnasium.wrappers.FlattenObservation)"
    kwargs = entry.get("kwargs") or {}
    if not isinstance(kwargs, Mapping) or not all(isinstance(k, str) for k in kwargs):
        return f"{key}.kwargs: expected a mapping of argument names to values, got {kwargs!r}"
    try:
        cls = import_object(entry["path"])
    except ValueError as exc:
        return f"{key}.path: {exc}"
    if not callable(cls):
        return f"{key}.path: {entry['path']!r} is a {type(cls).__name__}, not a wrapper class (a callable taking the env)"
    try:
        inspect.signature(cls).bind(None, **kwargs)  # None stands for the env
    except TypeError as exc:
        return f"{key}: {entry['path']}(env, **{dict(kwargs)!r}) does not fit its signature: {exc}"
    except ValueError:  # no signature to inspect (a builtin): construction tells
        pass
    return cls, dict(kwargs)


def registered_spec(env_id: str) -> Any:
    """The ``EnvSpec`` of ``env_id``; ``pkg:EnvId`` imports ``pkg`` first, as ``gymnasium.make`` does.

    Raises ``ValueError`` naming the id (and the package that did not import).
    """
    module, _, name = env_id.rpartition(":")
    if module:
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise ValueError(
                f"env.id={env_id!r}: the package {module!r} before the ':' does not import ({exc}); "
                "install it, or check the spelling (package:EnvId)"
            ) from None
    try:
        return gym.spec(name)
    except gym.error.Error as exc:
        where = f" (after importing {module!r})" if module else ""
        raise ValueError(f"env.id={env_id!r} is not a registered gymnasium env{where} ({exc})") from None


def make_gymnasium_env(env_cfg: Any, *, max_episode_steps: int | None = None) -> gym.Env:
    """``gymnasium.make(env.id, **env.kwargs)``, then ``env.wrappers`` in order, then
    :class:`FlattenSpaces` for a ``Tuple`` / ``Dict`` observation.

    ``max_episode_steps``: the TimeLimit (None: ``env.max_episode_steps``, else the registered
    one; an env registered without one raises). Raises ``ValueError`` naming the config key.
    """
    env_id = env_cfg.id
    spec = registered_spec(env_id)
    limit = max_episode_steps or env_cfg.max_episode_steps or spec.max_episode_steps
    if limit is None:
        raise ValueError(
            f"env.id={env_id!r} has no registered time limit: set env.max_episode_steps (e.g. 200), "
            "or an episode of a policy that never reaches a terminal state never ends"
        )
    try:
        env = gym.make(env_id, max_episode_steps=int(limit), **env_cfg.kwargs)
    except TypeError as exc:
        raise ValueError(f"env.kwargs={env_cfg.kwargs!r} do not fit {env_id!r}: {exc}") from None
    for i, entry in enumerate(getattr(env_cfg, "wrappers", None) or []):
        found = wrapper_problem(i, entry)
        if isinstance(found, str):
            env.close()
            raise ValueError(found)
        cls, kwargs = found
        try:
            env = cls(env, **kwargs)
        except Exception as exc:  # any refusal of the wrapper is a config problem
            env.close()
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise ValueError(
                f"env.wrappers[{i}]: {entry['path']}(env, **{kwargs!r}) failed on {env_id!r} "
                f"(observation space {env.observation_space}): {type(exc).__name__}: {first}"
            ) from None
    if isinstance(env.observation_space, (spaces.Tuple, spaces.Dict)):
        env = FlattenSpaces(env)
    return env


def make_gym_env(
    env_cfg: Any,
    *,
    device: str | torch.device = "cpu",
    seed: int | None = None,
    num_envs: int | None = None,
) -> EnvBase:
    """``TransformedEnv(GymWrapper(make_gymnasium_env(...)), FalconInputs)`` from an ``env``
    section with ``kind: gym``.

    Args:
        env_cfg: :class:`~torchrl_falcon.train_config.EnvConfig` (``id``, ``kwargs``,
            ``wrappers``, ``max_episode_steps``, ``inputs``, ``obs_low``, ``obs_high``, ``num_envs``).
        device: torch device of the tensors.
        seed: seeds the env (``env.set_seed``); None: unseeded.
        num_envs: overrides ``env_cfg.num_envs`` (the evaluator uses 1).
    """
    env_id = env_cfg.id
    n = int(num_envs if num_envs is not None else env_cfg.num_envs)
    if n != 1:
        raise ValueError(
            f"env.num_envs={n} is not supported for env.kind gym yet: allowed value 1 "
            "(the learner learns after every step of one env, as on the minefield)"
        )
    base = GymWrapper(make_gymnasium_env(env_cfg), categorical_action_encoding=True, device=device)
    if "observation" not in base.observation_spec:
        present = list(base.observation_spec.keys(True, True))
        raise ValueError(
            f"env.id={env_id!r}: TorchRL names its observation {present} (an image: 'pixels'), not 'observation': "
            "FALCON needs a flat vector; add {path: gymnasium.wrappers.FlattenObservation} to env.wrappers"
        )
    if len(base.observation_spec["observation"].shape) > 1:  # a Discrete state is 0-d
        shape = list(base.observation_spec["observation"].shape)
        raise ValueError(
            f"env.id={env_id!r}: the observation has shape {shape}; FALCON needs a flat vector: "
            "add {path: gymnasium.wrappers.FlattenObservation} to env.wrappers (last)"
        )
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
