"""FalconInputs: observations into [0, 1] (specs included) on gymnasium envs via GymEnv."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, MultiCategorical, Unbounded
from torchrl.envs import GymEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_falcon import FalconInputs, FalconPolicy
from torchrl_falcon.envs import MinefieldEnv


def _unit_spec(spec, shape) -> None:
    assert isinstance(spec, Bounded) and spec.dtype == torch.float32 and spec.shape == torch.Size(shape)
    assert bool((spec.space.low == 0).all()) and bool((spec.space.high == 1).all())


@pytest.mark.parametrize(("name", "n"), [("FrozenLake-v1", 16), ("CliffWalking-v1", 48), ("Taxi-v4", 500)])
def test_discrete_observation_is_one_hot(name: str, n: int) -> None:
    """Categorical state index -> one-hot [n]; written next to the raw index to compare them."""
    env = TransformedEnv(GymEnv(name, categorical_action_encoding=True), FalconInputs(out_keys=["falcon_obs"]))
    check_env_specs(env)
    _unit_spec(env.observation_spec["falcon_obs"], (n,))
    td = env.rollout(30, break_when_any_done=False)
    x = td["next", "falcon_obs"]
    assert x.shape == (30, n) and bool((x.sum(-1) == 1).all())
    assert torch.equal(x.argmax(-1), td["next", "observation"])
    policy = FalconPolicy.from_env(env, observation_key="falcon_obs")
    assert policy.falcon.state_dim == n and policy.action_encoding == "categorical"


def test_gym_default_one_hot_observation_is_cast() -> None:
    env = TransformedEnv(GymEnv("FrozenLake-v1"), FalconInputs())  # GymEnv's default: OneHot int64
    check_env_specs(env)
    _unit_spec(env.observation_spec["observation"], (16,))
    obs = env.reset()["observation"]
    assert obs.dtype == torch.float32 and torch.equal(obs, torch.nn.functional.one_hot(torch.tensor(0), 16).float())


def test_cartpole_unbounded_velocities_need_bounds() -> None:
    with pytest.raises(ValueError, match=r"unbounded in dimension\(s\) \[1, 3\].*low=.*high=") as info:
        TransformedEnv(GymEnv("CartPole-v1"), FalconInputs()).observation_spec  # noqa: B018
    assert "FalconInputs" in str(info.value)
    # None keeps the spec's bound (x: +-4.8, angle: +-0.418879 rad)
    env = TransformedEnv(GymEnv("CartPole-v1"), FalconInputs(low=[None, -5, None, -4], high=[None, 5, None, 4], out_keys=["x"]))
    check_env_specs(env)
    _unit_spec(env.observation_spec["x"], (4,))
    td = env.rollout(20)
    raw, x = td["observation"], td["x"]
    theta = 12 * 2 * torch.pi / 360 * 2  # gymnasium's angle bound: 2 * 12 degrees
    low = torch.tensor([-4.8, -5.0, -theta, -4.0])
    high = torch.tensor([4.8, 5.0, theta, 4.0])
    torch.testing.assert_close(x, (raw - low) / (high - low))
    assert float(x[0, 0]) == pytest.approx(0.5 + float(raw[0, 0]) / 9.6, abs=1e-6)
    policy = FalconPolicy.from_env(env, observation_key="x")
    assert policy.falcon.state_dim == 4 and policy.action_encoding == "one_hot"


def test_values_outside_the_bounds_raise_unless_clamped() -> None:
    spec = Composite(observation=Unbounded(shape=(2,)))
    t = FalconInputs(low=0.0, high=[1.0, 2.0])
    out_spec = t.transform_observation_spec(spec.clone())
    _unit_spec(out_spec["observation"], (2,))
    td = TensorDict(observation=torch.tensor([0.5, 1.0]))
    assert torch.equal(t._call(td.clone())["observation"], torch.tensor([0.5, 0.5]))
    with pytest.raises(ValueError, match=r"3 at index \[1\], outside its bounds \[0, 2\].*clamp=True"):
        t._call(TensorDict(observation=torch.tensor([0.5, 3.0])))
    c = FalconInputs(low=0.0, high=[1.0, 2.0], clamp=True)
    c.transform_observation_spec(spec.clone())
    assert torch.equal(c._call(TensorDict(observation=torch.tensor([-1.0, 3.0])))["observation"], torch.tensor([0.0, 1.0]))


def test_bad_bounds_and_unsupported_specs() -> None:
    with pytest.raises(ValueError, match=r"unbounded.*low="):
        FalconInputs().transform_observation_spec(Composite(observation=Unbounded(shape=(2,))))
    with pytest.raises(ValueError, match="low < high"):
        FalconInputs(low=1.0, high=1.0).transform_observation_spec(Composite(observation=Unbounded(shape=(2,))))
    with pytest.raises(ValueError, match="does not broadcast"):
        FalconInputs(low=[0, 0, 0], high=1.0).transform_observation_spec(Composite(observation=Unbounded(shape=(2,))))
    with pytest.raises(KeyError, match=r"no observation spec at 'obs'.*'observation'"):
        FalconInputs(in_keys=["obs"]).transform_observation_spec(Composite(observation=Unbounded(shape=(2,))))


def test_multi_categorical_is_one_hot_per_entry() -> None:
    t = FalconInputs()
    out = t.transform_observation_spec(Composite(observation=MultiCategorical(nvec=[3, 2], shape=(2,))))
    _unit_spec(out["observation"], (5,))
    x = t._call(TensorDict(observation=torch.tensor([[2, 0], [0, 1]]), batch_size=[2]))["observation"]
    assert torch.equal(x, torch.tensor([[0, 0, 1, 1, 0], [1, 0, 0, 0, 1.0]]))


def test_grouped_minefield_observation_passes_unchanged() -> None:
    """A [0, 1] Box (the minefield's per-agent sonar) maps onto itself; the spec stays [0, 1]."""
    base = MinefieldEnv(num_envs=2, n_agents=2, grid_size=8, n_mines=3, max_steps=8, seed=0)
    env = TransformedEnv(base, FalconInputs(in_keys=[("agents", "observation")], out_keys=[("agents", "x")]))
    _unit_spec(env.observation_spec["agents", "x"], (2, 2, base.obs_dim))
    td = env.reset()
    torch.testing.assert_close(td["agents", "x"], td["agents", "observation"])
