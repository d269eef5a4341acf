"""The training config schema: ``TrainConfig`` and its sections (YAML via ``config.load_config``).

Every key is documented in ``docs/training.md`` (generated with ``config.describe``). The
``falcon``, ``epsilon`` and ``env`` sections are the library's own dataclasses
(:class:`TDFalconConfig`, :class:`EpsilonConfig`, :class:`MinefieldConfig`), so a new
parameter there is a config key here without any change to this file.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

from torchrl_falcon.config import INT_LIMIT
from torchrl_falcon.envs import MinefieldConfig
from torchrl_falcon.exploration import EpsilonConfig
from torchrl_falcon.td_falcon import TDFalconConfig

__all__ = [
    "MAX_BATCH",
    "MAX_BUFFER",
    "MAX_EPISODE_STEPS",
    "MAX_EVAL_EPISODES",
    "MAX_GRID",
    "MAX_INITIAL_CAPACITY",
    "MAX_LOOP",
    "MAX_LR",
    "MAX_MAX_NODES",
    "MAX_NAME_LEN",
    "MAX_Q",
    "MAX_SEED",
    "MAX_SEEDS",
    "MAX_THREADS",
    "MAX_WIDTH",
    "OBS_PARTS",
    "AgentsConfig",
    "CheckpointConfig",
    "CollectorConfig",
    "DQNConfig",
    "EnvConfig",
    "EvalConfig",
    "LoggerConfig",
    "PropagationConfig",
    "RunConfig",
    "TDConfig",
    "TrainConfig",
]

#: Largest ``run.seed``: numpy's global seed takes 32 bits (larger seeds alias), and the
#: networks use ``seed + 1``.
MAX_SEED = 2**32 - 2
#: Largest ``run.threads`` (``torch.set_num_threads``; beyond the cores it only slows down).
MAX_THREADS = 1024

# Upper bounds of the sizes, counts and floats of a training run (field metadata "range", the
# reason in "limit": `scripts/train.py --describe` and every message show it). Without them a
# value the library accepts started a run that ended in an allocator traceback, an overflow
# or a loop Ctrl-C cannot stop (issue 27). Fixed numbers, not this machine's memory: a config
# valid here is valid on the machine a sweep runs it on. run_guard.check_train_config adds the
# products (cells, replay bytes, node rows) of keys that are each within bounds.
#: ``run.seeds``: each seed is a field with its own networks (DQN: its replay buffer) in one process.
MAX_SEEDS = 4096
#: ``env.grid_size``: one field of ``grid_size**2`` cells is at most ``run_guard.MAX_CELLS`` (2**28).
MAX_GRID = 2**14
#: ``env.max_steps``, ``env.max_episode_steps``, ``eval.max_steps``: the trails tensor holds
#: ``max_steps + 1`` positions per agent and field; an evaluation episode runs to its time
#: limit without looking at Ctrl-C.
MAX_EPISODE_STEPS = 2**20
#: ``eval.episodes``: the held-out minefield fields are stepped at once (``eval.num_envs`` null).
MAX_EVAL_EPISODES = 2**20
#: ``dqn.batch_size``: one sampled batch of transitions per update.
MAX_BATCH = 2**16
#: ``dqn.buffer_size``, ``propagation.replay_size``: transitions preallocated by LazyTensorStorage.
MAX_BUFFER = 2**24
#: ``dqn.hidden`` widths: a 16384 x 16384 float32 layer is 1 GiB, with Adam's two moments and
#: the target network 4 GiB.
MAX_WIDTH = 2**14
#: ``falcon.initial_capacity``: node rows preallocated per network (it doubles when full).
MAX_INITIAL_CAPACITY = 2**16
#: ``falcon.max_nodes``: committed nodes per network (node rows of float64 templates).
MAX_MAX_NODES = 2**24
#: ``dqn.updates_per_step``, ``propagation.passes``, ``propagation.n_step``, ``propagation.replay_k``:
#: work done inside one env step, where Ctrl-C is only seen at the step's end.
MAX_LOOP = 1024
#: ``dqn.lr``: Adam's step is ~lr per weight; beyond 1 every weight jumps by more than its scale.
MAX_LR = 1.0
#: ``|falcon.q_range|``: Q values, rewards and TD targets are float32 in the networks; the
#: reward field stores ``(Q - lo) / (hi - lo)``, so ``1e300`` overflowed to inf in the cast.
MAX_Q = 1e9
#: ``run.name``: a path component (NAME_MAX is 255 bytes) with room for the timestamp below it.
MAX_NAME_LEN = 128

#: Names of the observation parts (``MinefieldConfig.observation_parts``).
OBS_PARTS = ("mine_sonar", "agent_sonar", "target_bearing", "target_range")


@dataclass
class RunConfig:
    name: str = field(
        default="run",
        metadata={"max_len": MAX_NAME_LEN, "help": "run name: output goes to <logdir>/<name>/<timestamp>/", "limit": "a directory name"},
    )
    seed: int = field(default=0, metadata={"range": (0, MAX_SEED), "help": "seeds the env, the networks and every RNG"})
    trials: int = field(default=2000, metadata={"range": (1, None), "help": "trials (one field's episode) to train; gym: episodes, used when run.env_steps is null"})
    env_steps: int | None = field(
        default=None,
        metadata={"range": (1, None), "help": "env.kind gym: train this many env steps (null: run.trials episodes); the minefield counts run.trials"},
    )
    seeds: int = field(
        default=1,
        metadata={
            "range": (1, MAX_SEEDS),
            "limit": "one field, its networks and (DQN) replay buffer per seed, in one process",
            "help": "independent seeds trained in one process: S fields (env.num_envs = S), each with its own networks and "
            "epsilon; metrics.csv gets a seed column (docs/training.md, batched seeds)",
        },
    )
    device: str = field(default="cpu", metadata={"max_len": 64, "help": "torch device of the networks and the env"})
    threads: int = field(
        default=1, metadata={"range": (1, MAX_THREADS), "help": "torch.set_num_threads (beyond the machine's cores it only slows down)"}
    )
    logdir: str = field(default="runs", metadata={"max_len": 4096, "help": "root of the run directories (--logdir overrides)", "limit": "PATH_MAX"})

    def __post_init__(self) -> None:
        shown = repr(self.name) if len(self.name) <= 80 else repr(self.name[:77]) + "..."
        if not self.name or any(c in self.name for c in "/\\\0") or self.name in (".", ".."):
            raise ValueError(f"run.name={shown} is invalid: allowed values are a non-empty name without '/', '\\' or NUL")
        if len(self.name) > MAX_NAME_LEN or len(self.name.encode("utf-8", "surrogatepass")) > 255:
            raise ValueError(
                f"run.name={shown} is too long ({len(self.name)} characters): allowed at most {MAX_NAME_LEN} characters "
                "and 255 bytes in UTF-8 (a directory name)"
            )


#: The gym-only keys of ``env`` (every other ``env`` key is :class:`MinefieldConfig`'s).
GYM_KEYS = ("kind", "id", "kwargs", "max_episode_steps", "inputs", "obs_low", "obs_high", "obs_clamp", "success_return", "wrappers")
#: MinefieldConfig keys that also apply to gym envs.
_SHARED_ENV_KEYS = ("num_envs", "seed", "device")


@dataclass
class EnvConfig(MinefieldConfig):
    """The ``env`` section: the minefield (:class:`MinefieldConfig`, default) or a gymnasium env.

    ``kind: gym`` builds ``torchrl.envs.GymEnv(id, **kwargs)`` (see
    :func:`torchrl_falcon.gym_envs.make_gym_env`); of the minefield keys only ``num_envs``
    and ``seed`` apply then, and setting another one is an error.
    """

    kind: Literal["minefield", "gym"] = field(default="minefield", metadata={"help": "minefield (the paper's env) or gym (a gymnasium env id)"})
    id: str | None = field(default=None, metadata={"max_len": 256, "help": "gym: the gymnasium env id, e.g. FrozenLake-v1"})
    kwargs: dict[str, Any] = field(default_factory=dict, metadata={"help": "gym: keyword arguments of gymnasium.make, e.g. {is_slippery: false}"})
    max_episode_steps: int | None = field(
        default=None,
        metadata={
            "range": (1, MAX_EPISODE_STEPS),
            "help": "gym: TimeLimit in steps (null: the registered one; required if there is none)",
            "limit": "an evaluation episode runs to it without looking at Ctrl-C",
        },
    )
    inputs: Literal["falcon", "raw"] = field(
        default="falcon",
        metadata={"help": "gym: falcon: discrete obs one-hot, bounded Box scaled to [0, 1] (needed by FALCON); raw: as the env gives them (Box only)"},
    )
    obs_low: list[float] | None = field(
        default=None,
        metadata={"range": (-MAX_Q, MAX_Q), "max_len": 4096, "help": "gym, inputs falcon: Box lower bounds replacing the space's (needed for unbounded dims)",
                  "limit": "scaled to [0, 1] in float32"},
    )
    obs_high: list[float] | None = field(
        default=None,
        metadata={"range": (-MAX_Q, MAX_Q), "max_len": 4096, "help": "gym, inputs falcon: Box upper bounds replacing the space's",
                  "limit": "scaled to [0, 1] in float32"},
    )
    obs_clamp: bool = field(default=False, metadata={"help": "gym, inputs falcon: clip observations outside the bounds into [0, 1] (false: raise)"})
    success_return: float | None = field(
        default=None, metadata={"range": (-1e300, 1e300), "help": "gym: an episode succeeds when its return >= this (null: no success rate)"}
    )
    wrappers: list[dict[str, Any]] = field(
        default_factory=list,
        metadata={
            "help": "gym: gymnasium wrappers applied in order after gymnasium.make, each {path: package.module.Wrapper, "
            "kwargs: {...}}, e.g. [{path: gymnasium.wrappers.FlattenObservation}]; a Tuple / Dict observation is then "
            "flattened by torchrl_falcon.gym_envs.FlattenSpaces (docs/your_env.md)"
        },
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.kind == "minefield":
            set_gym = [k for k in GYM_KEYS[1:] if getattr(self, k) != _ENV_DEFAULTS[k]]
            if set_gym:
                raise ValueError(
                    f"env.{set_gym[0]} is set but env.kind is 'minefield': the keys {list(GYM_KEYS[1:])} are for "
                    "env.kind: gym (set env.kind: gym, or remove them)"
                )
            return
        if not self.id:
            raise ValueError("env.kind is 'gym' but env.id is not set: give a gymnasium env id, e.g. env.id: FrozenLake-v1")
        set_mf = [
            f.name
            for f in dataclasses.fields(MinefieldConfig)
            if f.name not in _SHARED_ENV_KEYS and getattr(self, f.name) != _ENV_DEFAULTS[f.name]
        ]
        if set_mf:
            raise ValueError(
                f"env.{set_mf[0]}={getattr(self, set_mf[0])!r} is a minefield key but env.kind is 'gym': "
                f"only {list(_SHARED_ENV_KEYS[:2])} and the gym keys {list(GYM_KEYS[1:])} apply (remove it)"
            )
        for name in ("obs_low", "obs_high", "obs_clamp"):
            if getattr(self, name) not in (None, False) and self.inputs != "falcon":
                raise ValueError(f"env.{name} is set but env.inputs is {self.inputs!r}: bounds are used by inputs: falcon only")
        if self.wrappers:
            self._check_wrappers()

    def _check_wrappers(self) -> None:
        """Each ``env.wrappers`` entry imports and takes its kwargs: checked by building the
        gymnasium env with them once (closed again), so a refusal is a config error at load."""
        from torchrl_falcon.gym_envs import make_gymnasium_env, wrapper_problem

        for i, entry in enumerate(self.wrappers):
            found = wrapper_problem(i, entry)
            if isinstance(found, str):
                raise ValueError(found)
        make_gymnasium_env(self).close()

    def minefield(self) -> MinefieldConfig:
        """The :class:`MinefieldConfig` part (what ``MinefieldEnv`` takes)."""
        return MinefieldConfig(**{f.name: getattr(self, f.name) for f in dataclasses.fields(MinefieldConfig) if f.init})


def _gym_blocks(env: Any) -> int:
    """One-hot blocks of a gym env section's observation (0 where it cannot be built)."""
    if not isinstance(env, dict) or env.get("kind") != "gym" or not isinstance(env.get("id"), str):
        return 0
    from torchrl_falcon.gym_envs import make_gymnasium_env
    from torchrl_falcon.presets import space_blocks

    try:
        cfg = EnvConfig(**{k: v for k, v in env.items() if k in _ENV_DEFAULTS})
        gym_env = make_gymnasium_env(cfg)
    except Exception:  # validation reports the env's problem with its own message
        return 0
    try:
        return space_blocks(gym_env.observation_space)
    finally:
        gym_env.close()


_ENV_DEFAULTS: dict[str, Any] = {
    f.name: (f.default if f.default is not dataclasses.MISSING else f.default_factory())  # type: ignore[misc]
    for f in dataclasses.fields(EnvConfig)
}


@dataclass
class FalconSection(TDFalconConfig):
    """The ``falcon`` section: :class:`TDFalconConfig` plus ``preset``.

    ``preset`` fills every ``falcon`` key the config does not set with the preset's value
    (:func:`torchrl_falcon.presets.preset_fields`; ``tabular``: the state vigilance counted
    from the gym env's observation) when the config is loaded (:meth:`TrainConfig.config_prepare`),
    so the saved ``config.yaml`` lists the values used.
    """

    preset: Literal["tabular", "continuous"] | None = field(
        default=None,
        metadata={
            "help": "fill the falcon keys this config does not set from a preset (torchrl_falcon/presets.py): tabular "
            "(one-hot states; rho[0] from the gym observation's one-hot blocks) or continuous (a Box); null: none"
        },
    )


@dataclass
class EvalConfig:
    """Greedy evaluation (no exploration, no learning) on held-out episodes (``evaluation.Evaluator``)."""

    every: int = field(default=100, metadata={"range": (0, None), "help": "evaluate every N units (eval.unit) and at the end of a completed run; 0: never"})
    unit: Literal["trials", "env_steps"] = field(default="trials", metadata={"help": "eval.every counts trials (gym: episodes) or env steps"})
    episodes: int = field(
        default=200,
        metadata={"range": (1, MAX_EVAL_EPISODES), "help": "held-out episodes per evaluation (minefield: fields)",
                  "limit": "minefield: the fields are stepped at once (eval.num_envs null); an evaluation does not look at Ctrl-C"},
    )
    seed: int = field(default=12345, metadata={"range": (0, None), "help": "seed of the held-out episodes: the same ones at every evaluation, for every run.seed and algo"})
    num_envs: int | None = field(
        default=None, metadata={"range": (1, MAX_EVAL_EPISODES), "help": "minefield: fields evaluated at once, in waves seeded eval.seed + wave (must divide eval.episodes; null: all at once); gym: all episodes are batched"}
    )
    max_steps: int | None = field(
        default=None,
        metadata={"range": (1, MAX_EPISODE_STEPS), "help": "gym: stop an eval episode after this many steps (null: the env's time limit)",
                  "limit": "an evaluation episode runs to it without looking at Ctrl-C"},
    )

    def __post_init__(self) -> None:
        if self.num_envs is not None and self.episodes % self.num_envs:
            raise ValueError(
                f"eval.num_envs={self.num_envs} is invalid: allowed values divide eval.episodes={self.episodes} "
                "(the held-out fields run in equal waves)"
            )


@dataclass
class AgentsConfig:
    shared: bool = field(default=False, metadata={"help": "one network for all agents (false: one per agent, the paper)"})
    complement_parts: list[str] | None = field(
        default=None,
        metadata={
            "choices": OBS_PARTS,
            "help": "observation parts to complement-code; null: all or none per falcon.state_complement",
        },
    )


@dataclass
class TDConfig:
    bootstrap_on_truncation: bool = field(
        default=True, metadata={"help": "a timeout bootstraps from s' (true) or is terminal (false)"}
    )


@dataclass
class CollectorConfig:
    kind: Literal["falcon", "torchrl"] = field(
        default="falcon",
        metadata={"help": "falcon: FalconCollector (exact resume); torchrl: torchrl.collectors.Collector (resume restarts trials)"},
    )


@dataclass
class LoggerConfig:
    block_trials: int = field(default=100, metadata={"range": (1, None), "help": "trials per metrics block (metrics.csv row, scalars)"})
    tensorboard: bool = field(default=True, metadata={"help": "write TensorBoard event files"})
    image_every_trials: int = field(
        default=500, metadata={"range": (0, None), "help": "log a rendered field with trails every K trials (0: never)"}
    )
    image_cell: int = field(default=12, metadata={"range": (2, 64), "help": "pixels per grid cell of the image"})
    progress_every_steps: int = field(default=20, metadata={"range": (1, None), "help": "progress bar refresh period (env steps)"})


@dataclass
class CheckpointConfig:
    every_trials: int = field(default=500, metadata={"range": (0, None), "help": "checkpoint every N trials (0: only at the end)"})
    enabled: bool = field(default=True, metadata={"help": "write checkpoints at all"})


@dataclass
class DQNConfig:
    """The TorchRL DQN baseline (``algo: dqn``; see ``docs/baselines.md``). Ignored by FALCON."""

    lr: float = field(
        default=1e-3,
        metadata={"range": (0.0, MAX_LR), "exclusive_low": True, "help": "Adam learning rate",
                  "limit": "Adam's step is ~lr per weight (1e300 failed inside Adam)"},
    )
    hidden: list[int] = field(
        default_factory=lambda: [64, 64],
        metadata={"range": (1, MAX_WIDTH), "max_len": 64, "help": "hidden layer widths of the Q MLP (MultiAgentMLP num_cells)",
                  "limit": "a 16384 x 16384 float32 layer is 1 GiB (4 with Adam and the target net)"},
    )
    activation: Literal["relu", "tanh"] = field(default="relu", metadata={"help": "hidden activation"})
    batch_size: int = field(
        default=64, metadata={"range": (1, MAX_BATCH), "help": "transitions per gradient update", "limit": "one sampled batch in memory"}
    )
    buffer_size: int = field(
        default=50_000,
        metadata={"range": (1, MAX_BUFFER), "help": "replay capacity in transitions (LazyTensorStorage)",
                  "limit": "preallocated in full at the first step"},
    )
    learning_starts: int = field(default=500, metadata={"range": (1, None), "help": "transitions stored before the first update"})
    updates_per_step: float = field(
        default=1.0,
        metadata={"range": (0.0, float(MAX_LOOP)), "help": "gradient updates per env step (fractions accumulate: 0.25 = one every 4 steps)",
                  "limit": "done inside one env step, where Ctrl-C is only seen at the step's end"},
    )
    gamma: float = field(default=0.95, metadata={"range": (0.0, 1.0), "help": "discount (TD0 value estimator)"})
    loss: Literal["l2", "smooth_l1"] = field(default="smooth_l1", metadata={"help": "DQNLoss loss_function"})
    double_dqn: bool = field(default=True, metadata={"help": "double DQN: online net picks a', target net values it"})
    target_update: Literal["soft", "hard"] = field(default="soft", metadata={"help": "SoftUpdate (tau) or HardUpdate (hard_update_every)"})
    tau: float = field(default=0.01, metadata={"range": (0.0, 1.0), "exclusive_low": True, "help": "SoftUpdate: target <- (1-tau) target + tau online"})
    hard_update_every: int = field(default=500, metadata={"range": (1, None), "help": "HardUpdate: copy every N gradient updates"})
    grad_clip: float = field(default=10.0, metadata={"range": (0.0, 1e30), "help": "max gradient norm (0: no clipping)", "limit": "float32 gradients"})
    eps_init: float = field(default=1.0, metadata={"range": (0.0, 1.0), "help": "EGreedyModule epsilon at the start"})
    eps_end: float = field(default=0.05, metadata={"range": (0.0, 1.0), "help": "epsilon after annealing"})
    eps_anneal: int = field(default=500, metadata={"range": (1, None), "help": "annealing length, in eps_unit"})
    eps_unit: Literal["trials", "frames"] = field(default="trials", metadata={"help": "eps_anneal counts completed trials or frames (fields stepped)"})
    checkpoint_buffer: bool = field(default=True, metadata={"help": "save the replay buffer in checkpoints (exact resume; larger files)"})

    def __post_init__(self) -> None:
        if not self.hidden:
            raise ValueError("dqn.hidden=[] is invalid: allowed values are a non-empty list of widths, e.g. [64, 64]")
        if self.eps_end > self.eps_init:
            raise ValueError(f"dqn.eps_end={self.eps_end} is invalid: allowed values are <= dqn.eps_init={self.eps_init}")
        if self.learning_starts > self.buffer_size:
            raise ValueError(
                f"dqn.learning_starts={self.learning_starts} is invalid: allowed values are <= dqn.buffer_size={self.buffer_size}"
            )


@dataclass
class PropagationConfig:
    """Faster value propagation for FALCON (``torchrl_falcon.value_propagation``; docs/results.md section 6).

    Every option is off by default (the paper's one-step TD update, eqs. 6-8); ignored by ``algo: dqn``.
    """

    backward_replay: bool = field(
        default=False,
        metadata={"help": "at the end of each agent's trial, re-present its transitions last to first with TD targets from the current network"},
    )
    passes: int = field(
        default=1,
        metadata={"range": (1, MAX_LOOP), "help": "backward_replay: backward passes over the trial",
                  "limit": "done inside one env step, where Ctrl-C is only seen at the step's end"},
    )
    n_step: int = field(
        default=1,
        metadata={"range": (1, MAX_LOOP), "limit": "n rewards summed per update, inside one env step", "help": "TD target r_t + ... + g^(n-1) r_(t+n-1) + g^n max Q(s_(t+n)); learned n steps late (1: eq. 7)"},
    )
    replay_k: int = field(
        default=0,
        metadata={"range": (0, MAX_LOOP), "help": "experience replay: re-learn k sampled transitions after each env step (0: off)",
                  "limit": "done inside one env step, where Ctrl-C is only seen at the step's end"},
    )
    replay_size: int = field(
        default=10_000,
        metadata={"range": (1, MAX_BUFFER), "help": "experience replay: capacity in transitions (LazyTensorStorage)",
                  "limit": "preallocated in full at the first step"},
    )

    def __post_init__(self) -> None:
        if self.passes != 1 and not self.backward_replay:
            raise ValueError(
                f"propagation.passes={self.passes} is set but propagation.backward_replay is false: "
                "set propagation.backward_replay: true, or remove propagation.passes"
            )

    @property
    def enabled(self) -> bool:
        """Any option on (off: the learner is ``FalconLoss`` alone)."""
        return self.backward_replay or self.n_step > 1 or self.replay_k > 0


#: Bounds a training run adds to the keys of the library's own sections (their dataclasses
#: state what the Python API accepts; config.py merges these over their field metadata).
_SECTION_BOUNDS: dict[str, dict[str, Any]] = {
    "env.num_envs": {"range": (1, 2**20), "limit": "the env's tables are per cell and field (run_guard.MAX_NUM_ENVS)"},
    "env.grid_size": {"range": (2, MAX_GRID), "limit": "grid_size**2 cells per field, at most 2**28"},
    "env.n_agents": {"range": (1, 2**16), "limit": "one observation, trail and (agents.shared false) network per agent"},
    "env.n_mines": {"range": (0, 2**28), "limit": "mines occupy distinct cells (grid_size**2 - 1 - n_agents)"},
    "env.max_steps": {"range": (1, MAX_EPISODE_STEPS), "limit": "the trails hold max_steps + 1 positions per agent and field"},
    "env.seed": {"range": (0, INT_LIMIT), "limit": "stored as a 64-bit signed integer (int64)"},
    "env.agent_sonar_range": {"range": (1, MAX_GRID), "limit": "at most the grid side"},
    "falcon.q_range": {"range": (-MAX_Q, MAX_Q), "limit": "Q values are float32 in the networks (1e300 overflowed)"},
    "falcon.initial_q": {"range": (-MAX_Q, MAX_Q)},
    "falcon.success_threshold": {"range": (-MAX_Q, MAX_Q)},
    "falcon.alpha": {"range": (0.0, 1e6), "exclusive_low": True, "limit": "float32 choice function"},
    "falcon.state_groups": {"range": (1, 2**16), "max_len": 4096},
    "falcon.state_rho": {"range": (0.0, 1.0), "max_len": 4096},
    "falcon.initial_capacity": {"range": (1, MAX_INITIAL_CAPACITY), "limit": "node rows preallocated per network (they double when full)"},
    "falcon.max_nodes": {"range": (1, MAX_MAX_NODES), "limit": "node rows of float64 templates per network"},
}


@dataclass
class TrainConfig:
    __config_metadata__ = _SECTION_BOUNDS

    algo: Literal["falcon", "dqn"] = field(
        default="falcon", metadata={"help": "learner: falcon (TD-FALCON) or dqn (TorchRL DQN baseline, section dqn)"}
    )
    run: RunConfig = field(default_factory=RunConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    falcon: FalconSection = field(default_factory=FalconSection)
    epsilon: EpsilonConfig = field(default_factory=EpsilonConfig)
    agents: AgentsConfig = field(default_factory=AgentsConfig)
    td: TDConfig = field(default_factory=TDConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    dqn: DQNConfig = field(default_factory=DQNConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    propagation: PropagationConfig = field(default_factory=PropagationConfig)

    def __post_init__(self) -> None:
        if type(self.env) is MinefieldConfig:  # built in code with the plain minefield config
            self.env = EnvConfig(**{f.name: getattr(self.env, f.name) for f in dataclasses.fields(MinefieldConfig) if f.init})
        if type(self.falcon) is TDFalconConfig:  # likewise: the section has the preset key too
            self.falcon = FalconSection(**{f.name: getattr(self.falcon, f.name) for f in dataclasses.fields(TDFalconConfig) if f.init})
        gym = self.env.kind == "gym"
        if self.run.env_steps is not None and not gym:
            raise ValueError(
                f"run.env_steps={self.run.env_steps} is set but env.kind is 'minefield': a minefield run trains run.trials trials "
                "(remove run.env_steps, or set env.kind: gym)"
            )
        if gym and self.agents.complement_parts is not None:
            raise ValueError("agents.complement_parts names minefield observation parts; env.kind 'gym' has none (remove it)")
        if gym and self.collector.kind != "falcon":
            raise ValueError("collector.kind='torchrl' is for the minefield; env.kind 'gym' uses collector.kind: falcon")
        if self.algo == "dqn" and self.propagation.enabled:
            raise ValueError(
                "propagation.* options are FALCON's (value_propagation.py); algo 'dqn' has its own replay buffer "
                "(dqn.buffer_size, dqn.updates_per_step): remove the propagation section or set algo: falcon"
            )
        if self.run.seeds > 1:
            self._check_batched_seeds()
        parts = self.agents.complement_parts
        if parts is not None and "agent_sonar" in parts and not self.env.use_agent_sonar:
            raise ValueError(
                "agents.complement_parts lists 'agent_sonar' but the observation has no agent sonars "
                f"(env.n_agents={self.env.n_agents}, env.agent_sonar={self.env.agent_sonar}); "
                f"allowed parts here: {[p for p in OBS_PARTS if p != 'agent_sonar']}"
            )
        missing = [p for p in parts or () if p not in self.env.included_parts]
        if missing:  # complement_mask would skip them silently
            raise ValueError(
                f"agents.complement_parts lists {missing} but env.obs_parts={self.env.obs_parts} leaves them out of the "
                f"observation; allowed parts here: {list(self.env.included_parts)}"
            )

    @classmethod
    def config_prepare(cls, data: Any) -> Any:
        """Plain config data before validation (``config.from_dict`` calls it): ``falcon.preset``
        fills the falcon keys not given. Anything invalid is left for validation to report."""
        falcon = data.get("falcon") if isinstance(data, dict) else None
        if not isinstance(falcon, dict) or falcon.get("preset") not in ("tabular", "continuous"):
            return data
        from torchrl_falcon.presets import preset_fields

        name = falcon["preset"]
        blocks = _gym_blocks(data.get("env")) if name == "tabular" and "rho" not in falcon else 1
        filled = {k: list(v) if isinstance(v, tuple) else v for k, v in preset_fields(name, one_hot_blocks=blocks or 1).items()}
        return {**data, "falcon": {**filled, **falcon}}

    def _check_batched_seeds(self) -> None:
        """``run.seeds > 1``: one minefield field per seed, FALCON networks (DQN: parameters, replay) per field."""
        s = self.run.seeds
        if self.env.kind != "minefield":
            raise ValueError(f"run.seeds={s} needs env.kind: minefield (set run.seeds: 1 for a gym env)")
        if self.env.num_envs != 1:
            raise ValueError(
                f"run.seeds={s} with env.num_envs={self.env.num_envs}: each seed is one field (num_envs becomes run.seeds); "
                "set env.num_envs: 1"
            )
        if self.collector.kind != "falcon":
            raise ValueError(f"run.seeds={s} needs collector.kind: falcon")
