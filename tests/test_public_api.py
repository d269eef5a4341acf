"""The public API: imports, FalconPolicy.from_env on flat / grouped envs, FalconLoss keys, exploration type."""

from __future__ import annotations

import copy
import doctest
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, MultiCategorical, OneHot, Unbounded
from torchrl.envs import EnvBase, GymEnv, TransformedEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

import torchrl_falcon
from torchrl_falcon import (
    FalconCollector,
    FalconInputs,
    FalconLoss,
    FalconPolicy,
    FusionART,
    TDFalcon,
    TDFalconConfig,
    falcon_preset,
)
from torchrl_falcon.envs import MinefieldEnv

A = 3  # actions of the toy env


class ToyEnv(EnvBase):
    """A contextual bandit: the observation one-hot codes the rewarded action; one step per trial.

    ``group=None``: flat (``"observation"`` ``[B, A]``); else ``(group, ...)`` entries with
    ``n_agents`` agents. ``action``: ``"categorical"`` | ``"one_hot"`` | ``"multi"`` |
    ``"continuous"`` | ``"bad_shape"``. ``team_reward``: one root reward for every agent.
    ``_step`` rejects an action its spec does not contain (the silent-action-0 bug).
    """

    def __init__(self, group: str | None = "team", n_agents: int = 2, action: str = "categorical",
                 num_envs: int = 4, team_reward: bool = False, obs_name: str = "observation", seed: int = 0,
                 only: int | None = None) -> None:
        super().__init__(batch_size=torch.Size([num_envs]))
        self.group, self.n, self.kind, self.team_reward, self.obs_name = group, n_agents, action, team_reward, obs_name
        agent = () if group is None else (n_agents,)
        self.agent = agent
        if action == "categorical":
            act = Categorical(A, shape=agent)
        elif action == "one_hot":
            act = OneHot(A, shape=(*agent, A))
        elif action == "multi":
            act = MultiCategorical(nvec=[A, A], shape=(*agent, 2))
        elif action == "continuous":
            act = Bounded(-1.0, 1.0, shape=(*agent, 1))
        else:  # bad_shape: a Categorical with a trailing dim the policy cannot fill
            act = Categorical(A, shape=(*agent, 2))
        obs = Bounded(0.0, 1.0, shape=(*agent, A))
        mask = Categorical(2, shape=(*agent, A), dtype=torch.bool)
        rew = Unbounded(shape=(1,) if (team_reward or group is None) else (*agent, 1))
        if group is None:
            self.observation_spec_unbatched = Composite({obs_name: obs, "action_mask": mask})
            self.action_spec_unbatched = Composite(action=act)
            self.reward_spec_unbatched = Composite(reward=rew)
        else:
            self.observation_spec_unbatched = Composite({group: Composite({obs_name: obs, "action_mask": mask}, shape=agent)})
            self.action_spec_unbatched = Composite({group: Composite(action=act, shape=agent)})
            if team_reward:
                self.reward_spec_unbatched = Composite(reward=rew)
            else:
                self.reward_spec_unbatched = Composite({group: Composite(reward=rew, shape=agent)})
        self.gen = torch.Generator().manual_seed(seed)
        self._target = None
        self.only = only  # the action mask allows this action only (None: all)

    def _key(self, name: str):
        return name if self.group is None else (self.group, name)

    def _obs(self) -> TensorDict:
        shape = (*self.batch_size, *self.agent)
        self._target = torch.randint(0, A, shape, generator=self.gen)
        obs = torch.nn.functional.one_hot(self._target, A).float()
        mask = torch.ones(*shape, A, dtype=torch.bool)
        if self.only is not None:
            mask[:] = torch.arange(A) == self.only
        entries = {self.obs_name: obs, "action_mask": mask}
        if self.group is None:
            return TensorDict(entries, batch_size=self.batch_size)
        return TensorDict({self.group: TensorDict(entries, batch_size=shape)}, batch_size=self.batch_size)

    def _reset(self, tensordict, **kwargs):
        td = self._obs()
        td.update(self.full_done_spec.zero())
        return td

    def _step(self, tensordict):
        key = self._key("action")
        action = tensordict.get(key)
        if not self.full_action_spec[key].is_in(action):
            raise ValueError(f"action {action} is not in the spec {self.full_action_spec[key]}")
        idx = action.long().argmax(-1) if self.kind == "one_hot" else action
        reward = (idx == self._target).float()
        if self.team_reward or self.group is None:
            reward = reward.reshape(*self.batch_size, -1).mean(-1, keepdim=True)
        else:
            reward = reward.unsqueeze(-1)
        td = self._obs()
        td.set(self._key("reward") if not (self.team_reward or self.group is None) else "reward", reward)
        td.update(self.full_done_spec.zero())
        td.set("terminated", torch.ones(*self.batch_size, 1, dtype=torch.bool))
        td.set("done", torch.ones(*self.batch_size, 1, dtype=torch.bool))
        return td

    def _set_seed(self, seed):
        self.gen.manual_seed(int(seed or 0))


# ---------------------------------------------------------------------- imports
def test_public_names() -> None:
    from torchrl_falcon.collector import FalconCollector as C
    from torchrl_falcon.objectives import FalconLoss as L
    from torchrl_falcon.policy import FalconPolicy as P
    from torchrl_falcon.transforms import FalconInputs as T

    assert (FalconPolicy, FalconLoss, FalconCollector, FalconInputs) == (P, L, C, T)
    assert FusionART.__module__ == "torchrl_falcon.fusion_art" and TDFalcon.__module__ == "torchrl_falcon.td_falcon"
    for name in ("FalconPolicy", "FalconLoss", "FalconCollector", "FalconInputs", "TDFalcon", "TDFalconConfig", "FusionART", "falcon_preset"):
        assert name in torchrl_falcon.__all__ and name in dir(torchrl_falcon)
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        torchrl_falcon.Nope  # noqa: B018


def test_import_is_light_and_has_no_cycles() -> None:
    """``import torchrl_falcon`` loads no TorchRL-facing module; each module imports first on its own."""
    code = r"""
import sys, importlib, torch, torchrl, tensordict
import torchrl_falcon
assert "torchrl_falcon.policy" not in sys.modules and "torchrl_falcon.objectives" not in sys.modules, sorted(sys.modules)
mods = ["torchrl_falcon.objectives", "torchrl_falcon.policy", "torchrl_falcon.collector", "torchrl_falcon.transforms",
        "torchrl_falcon.presets", "torchrl_falcon.kernels", "torchrl_falcon.envs", "torchrl_falcon.trainer"]
for m in mods:
    for k in [k for k in sys.modules if k.startswith("torchrl_falcon")]:
        del sys.modules[k]
    importlib.import_module(m)  # a cycle shows up as ImportError (partially initialized module)
from torchrl_falcon import FalconPolicy, FalconLoss, FalconCollector, FalconInputs
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-2000:]


# ---------------------------------------------------------------------- from_env: layout and keys
def test_from_env_minefield_reads_sizes_and_keys() -> None:
    env = MinefieldEnv(num_envs=3, n_agents=2, grid_size=8, n_mines=3, max_steps=8, seed=0)
    policy = FalconPolicy.from_env(env, epsilon=0.3, seed=1)
    assert (policy.falcon.state_dim, policy.falcon.n_actions, policy.n_agents, policy.falcon.n_networks) == (env.obs_dim, 5, 2, 2)
    assert policy.agent_dim and policy.action_encoding == "categorical" and policy.epsilon == pytest.approx(0.3)
    assert policy.observation_key == ("agents", "observation") and policy.action_mask_key == ("agents", "action_mask")
    assert policy.mask_key == ("agents", "mask") and policy.reward_key == ("agents", "reward")
    assert policy.terminated_key == ("agents", "terminated") and policy.truncated_key == ("agents", "truncated")
    # same networks and decisions as the hand-built policy of tests/test_train_policy_loss.py
    ref = FalconPolicy.build(env.obs_dim, 5, 2, shared=False, epsilon=0.3, seed=1)
    td = env.reset()
    assert torch.equal(policy(td.clone())["agents", "action"], ref(td.clone())["agents", "action"])
    shared = FalconPolicy.from_env(env, shared=True)
    assert shared.falcon.n_networks == 1 and shared.n_agents == 2


@pytest.mark.parametrize("encoding", ["categorical", "one_hot"])
def test_from_env_any_group_name_and_both_encodings(encoding: str) -> None:
    env = ToyEnv(group="team", n_agents=2, action=encoding)
    check_env_specs(env)
    policy = FalconPolicy.from_env(env, epsilon=1.0, seed=0)
    assert policy.group == ("team",) and policy.n_agents == 2 and policy.action_encoding == encoding
    assert policy.observation_key == ("team", "observation") and policy.action_mask_key == ("team", "action_mask")
    assert policy.mask_key is None or policy.mask_key == ("team", "mask")
    assert policy.reward_key == ("team", "reward") and policy.terminated_key == "terminated"
    td = policy(env.reset())
    action = td["team", "action"]
    assert action.shape == ((4, 2) if encoding == "categorical" else (4, 2, A))
    assert env.full_action_spec["team", "action"].is_in(action)
    assert td["team", "action_value"].shape == (4, 2, A)
    env.step(td)  # the env checks the action is in its spec


@pytest.mark.parametrize("encoding", ["categorical", "one_hot"])
def test_flat_env_learns_through_public_api(encoding: str) -> None:
    """A flat env (no agent dim): the policy writes [B] / [B, A] actions and the loss learns them."""
    env = ToyEnv(group=None, action=encoding)
    policy = FalconPolicy.from_env(env, falcon_preset("tabular"), epsilon=0.5, seed=0)
    assert not policy.agent_dim and policy.n_agents == 1 and policy.reward_key == "reward"
    assert policy.mask_key is None and policy.observation_key == "observation"
    loss = FalconLoss(policy)
    for batch in FalconCollector(env, policy, total_frames=4 * 40):
        loss(batch)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = policy(env.reset())
    idx = td["action"].long().argmax(-1) if encoding == "one_hot" else td["action"]
    assert td["action"].shape == ((4,) if encoding == "categorical" else (4, A))
    assert torch.equal(idx, td["observation"].argmax(-1))  # every context answered right


@pytest.mark.parametrize("group", [None, "team"])
def test_sarsa_collector_takes_the_action_key_from_the_policy(group: str | None) -> None:
    """next_action=True without action_key: the next action goes where the policy writes actions."""
    env = ToyEnv(group=group)
    policy = FalconPolicy.from_env(env, falcon_preset("tabular", td_rule="sarsa"), epsilon=0.5, seed=0)
    col = FalconCollector(env, policy, next_action=True)
    assert col.action_key == policy.action_key == ("action" if group is None else (group, "action"))
    loss = FalconLoss(policy)
    for _ in range(3):
        batch = col.step()
        assert batch.get(("next", *((policy.action_key,) if group is None else policy.action_key))).shape == batch.get(policy.action_key).shape
        loss(batch)  # SARSA reads the next action at ("next", action_key): a wrong key would raise KeyError


@pytest.mark.parametrize("group", [None, "team"])
def test_action_mask_from_the_specs_is_honoured(group: str | None) -> None:
    env = ToyEnv(group=group, only=2, action="one_hot")
    policy = FalconPolicy.from_env(env, epsilon=1.0, seed=0)
    assert policy.action_mask_key == ("action_mask" if group is None else (group, "action_mask"))
    td = env.rollout(10, policy)
    action = td["action" if group is None else (group, "action")]
    assert bool((action.long().argmax(-1) == 2).all())  # random actions, but only the allowed one


def test_flat_gym_one_hot_action_is_not_always_zero() -> None:
    """GymEnv's default OneHot action: the policy writes one-hot vectors; random actions vary."""
    env = TransformedEnv(GymEnv("FrozenLake-v1", is_slippery=False), FalconInputs())
    policy = FalconPolicy.from_env(env, epsilon=1.0, seed=0)
    assert policy.action_encoding == "one_hot" and policy.falcon.n_actions == 4 and policy.falcon.state_dim == 16
    td = env.rollout(60, policy, break_when_any_done=False)
    assert td["action"].shape == (60, 4) and bool((td["action"].sum(-1) == 1).all())
    assert td["action"].argmax(-1).unique().numel() == 4
    assert td["next", "observation"].argmax(-1).unique().numel() > 1  # the agent moved


def test_flat_loss_equals_tdfalcon_update() -> None:
    env = TransformedEnv(GymEnv("FrozenLake-v1", is_slippery=False), FalconInputs())
    policy = FalconPolicy.from_env(env, falcon_preset("tabular"), epsilon=0.5, seed=0)
    ref = copy.deepcopy(policy.falcon)
    batch = env.rollout(30, policy, break_when_any_done=False)
    FalconLoss(policy)(batch)
    for t in range(30):
        s = batch[t]
        ref.update(s["observation"].unsqueeze(0), s["action"].argmax(-1).reshape(1), s["next", "reward"].reshape(1),
                   s["next", "observation"].unsqueeze(0), s["next", "terminated"].reshape(1))
    n = int(ref.num_nodes.max())
    assert n > 1 and torch.equal(policy.falcon.art.weight[:, :n], ref.art.weight[:, :n])


def test_team_reward_applies_to_every_agent() -> None:
    env = ToyEnv(group="team", n_agents=2, team_reward=True)
    policy = FalconPolicy.from_env(env, falcon_preset("tabular"), epsilon=0.5, seed=0)
    assert policy.reward_key == "reward"
    ref = copy.deepcopy(policy.falcon)
    batch = FalconCollector(env, policy).step()
    FalconLoss(policy)(batch)
    for b in range(4):
        t = batch[b]
        ref.update(t["team", "observation"], t["team", "action"], t["next", "reward"].expand(2),
                   t["next", "team", "observation"], t["next", "terminated"].expand(2), t["next", "team", "action_mask"])
    n = int(ref.num_nodes.max())
    assert torch.equal(policy.falcon.art.weight[:, :n], ref.art.weight[:, :n])


# ---------------------------------------------------------------------- from_env: errors
@pytest.mark.parametrize(("kind", "match"), [
    ("continuous", "Continuous .*not supported"),
    ("multi", "MultiDiscrete"),
    ("bad_shape", r"per-env shape \[2\]"),
])
def test_unwritable_action_spec_is_an_error(kind: str, match: str) -> None:
    with pytest.raises(ValueError, match=match) as info:
        FalconPolicy.from_env(ToyEnv(group="team", action=kind))
    assert "Categorical" in str(info.value) and "OneHot" in str(info.value)  # says what is supported


def test_gym_continuous_action_is_an_error() -> None:
    with pytest.raises(ValueError, match="Continuous"):
        FalconPolicy.from_env(TransformedEnv(GymEnv("Pendulum-v1"), FalconInputs(low=-8.0, high=8.0)))


def test_missing_keys_name_the_key_and_list_the_present_ones() -> None:
    env = ToyEnv(group="team", obs_name="obs")
    with pytest.raises(KeyError, match=r"\('team', 'observation'\).*\('team', 'obs'\)"):
        FalconPolicy.from_env(env)
    policy = FalconPolicy.from_env(env, observation_key=("team", "obs"))
    assert policy.falcon.state_dim == A
    with pytest.raises(KeyError, match=r"no action spec at 'act'.*'team', 'action'"):
        FalconPolicy.from_env(env, action_key="act", observation_key=("team", "obs"))
    with pytest.raises(TypeError, match="observation_kee"):
        FalconPolicy.from_env(env, observation_kee="x")
    # at run time: a missing entry names the key, not "'NoneType' object has no attribute 'shape'"
    td = env.reset().exclude(("team", "obs"))
    with pytest.raises(KeyError, match=r"no observation at \('team', 'obs'\).*\('team', 'action_mask'\)"):
        policy(td)
    batch = FalconCollector(env, policy).step().exclude(("next", "team", "reward"))
    with pytest.raises(KeyError, match=r"FalconLoss: no reward at \('next', 'team', 'reward'\)"):
        FalconLoss(policy)(batch)


def test_observation_outside_unit_box_names_falcon_inputs() -> None:
    with pytest.raises(ValueError, match="FalconInputs") as info:
        FalconPolicy.from_env(GymEnv("CartPole-v1"))
    assert "[0, 1]" in str(info.value)
    with pytest.raises(ValueError, match=r"OneHot.*FalconInputs"):
        FalconPolicy.from_env(GymEnv("FrozenLake-v1"))  # int one-hot observation: not a float Box


def test_preset_and_config_choice() -> None:
    env = ToyEnv()
    assert FalconPolicy.from_env(env, preset="tabular").falcon.config == falcon_preset("tabular")
    with pytest.raises(ValueError, match="config or preset"):
        FalconPolicy.from_env(env, TDFalconConfig(), preset="tabular")
    with pytest.raises(ValueError, match=r"unknown FALCON preset 'tabularr'.*\['continuous', 'tabular'\]"):
        FalconPolicy.from_env(env, preset="tabularr")
    with pytest.raises(TypeError, match="td_alfa"):
        falcon_preset("tabular", td_alfa=0.1)
    assert falcon_preset("tabular", td_alpha=0.1).td_alpha == 0.1
    cfg = falcon_preset("tabular")
    assert (cfg.state_complement, cfg.predict_vigilance, cfg.td_rule) == (False, "state_action", "q_learning")


# ---------------------------------------------------------------------- exploration type
def test_deterministic_exploration_type_is_greedy() -> None:
    env = ToyEnv(group="team", n_agents=2, num_envs=16)
    policy = FalconPolicy.from_env(env, falcon_preset("tabular"), epsilon=0.3, seed=0)
    loss = FalconLoss(policy)
    for batch in FalconCollector(env, policy, total_frames=16 * 30):
        loss(batch)
    policy.epsilon = 1.0  # all random unless greedy
    td = env.reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        greedy = policy(td.clone())
    target = td["team", "observation"].argmax(-1)
    assert torch.equal(greedy["team", "action"], target)
    assert torch.equal(greedy["team", "action"], greedy["team", "action_value"].argmax(-1))
    with set_exploration_type(ExplorationType.RANDOM):
        rand = policy(td.clone())
    default = policy(td.clone())
    for out in (rand, default):  # epsilon 1: uniform actions, so some of the 32 differ from greedy
        assert not torch.equal(out["team", "action"], target)
    assert policy.epsilon == 1.0


# ---------------------------------------------------------------------- FalconLoss keys
def test_loss_takes_keys_from_policy_and_set_keys_overrides() -> None:
    env = ToyEnv(group="team")
    policy = FalconPolicy.from_env(env)
    loss = FalconLoss(policy)
    k = loss.tensor_keys
    assert (k.observation, k.action, k.reward, k.terminated) == (("team", "observation"), ("team", "action"), ("team", "reward"), "terminated")
    assert loss.in_keys[:2] == [("team", "observation"), ("team", "action")]
    assert ("next", "team", "reward") in loss.in_keys and ("next", "terminated") in loss.in_keys
    assert ("next", "team", "action_mask") in loss.in_keys
    assert "num_updates" in loss.out_keys and not [o for o in loss.out_keys if o.startswith("loss")]
    metrics = loss(FalconCollector(env, policy).step())
    assert set(metrics.keys()) == set(loss.out_keys)
    loss.set_keys(reward="r")
    assert loss.tensor_keys.reward == "r" and ("next", "r") in loss.in_keys
    loss.set_keys(reward=None)  # back to the policy's key, not a hard-coded default
    assert loss.tensor_keys.reward == ("team", "reward")
    sarsa = FalconLoss(FalconPolicy.from_env(env, TDFalconConfig(td_rule="sarsa")))
    assert ("next", "team", "action") in sarsa.in_keys


def test_loss_docstring_example_runs() -> None:
    tests = doctest.DocTestFinder().find(FalconLoss, "FalconLoss", globs={})
    examples = [t for t in tests if t.examples]
    assert examples, "FalconLoss's docstring has no >>> example"
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    for t in examples:
        runner.run(t)
    result = runner.summarize(verbose=False)
    assert result.failed == 0 and result.attempted >= 5


# ---------------------------------------------------------------------- README snippet
def _readme_snippet() -> str:
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = text.split("## FALCON in your own TorchRL loop", 1)[1]
    return section.split("```python\n", 1)[1].split("```", 1)[0]


# Not slow on purpose: `make test` (CI's fast set) keeps this real learning check (-13, the optimum).
def test_readme_snippet_trains_cliffwalking(capsys: pytest.CaptureFixture[str]) -> None:
    """The README's "FALCON in your own TorchRL loop" snippet, run as is: the greedy path is optimal."""
    if "q_range" not in TDFalconConfig.__dataclass_fields__:
        pytest.skip("needs TDFalconConfig.q_range (branch core)")
    code = _readme_snippet()
    assert len(code.strip().splitlines()) <= 10
    assert "torchrl_falcon." not in code  # public imports only
    exec(compile(code, "README.md", "exec"), {})
    ret = float(capsys.readouterr().out.strip().splitlines()[-1].removeprefix("tensor(").removesuffix(")"))
    assert ret == -13.0
