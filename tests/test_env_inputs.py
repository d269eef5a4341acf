"""Envs as users have them (issue 28, item 5): env.wrappers, ``pkg:EnvId`` ids, Tuple / Dict
observations (FlattenSpaces), integer image bounds, FalconInputs.layout, falcon.preset and the
presets' assumption checks."""

from __future__ import annotations

import sys
import textwrap
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from helpers import ROOT, load_script
from torchrl.data import Bounded, Composite, UnboundedDiscrete
from torchrl.envs import GymEnv, GymWrapper, TransformedEnv

from torchrl_falcon import FalconInputs, FalconPolicy, TDFalcon, falcon_preset
from torchrl_falcon.config import ConfigError, from_dict, to_dict
from torchrl_falcon.gym_envs import FlattenSpaces, make_gym_env
from torchrl_falcon.presets import preset_warnings
from torchrl_falcon.train_config import EnvConfig, TrainConfig
from torchrl_falcon.trainer import load_train_config

train_script = load_script("train_script_env_inputs")


class _Env(gym.Env):
    """One observation space, a 2-action env that ends after ``steps`` steps (reward 1 on action 1)."""

    def __init__(self, space: spaces.Space, steps: int = 5) -> None:
        self.observation_space, self.action_space, self.steps = space, spaces.Discrete(2), steps

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.t = 0
        return self.observation_space.sample(), {}

    def step(self, action):
        self.t += 1
        return self.observation_space.sample(), float(action == 1), self.t >= self.steps, False, {}


def _wrapped(space: spaces.Space, **kw) -> TransformedEnv:
    return TransformedEnv(GymWrapper(_Env(space), categorical_action_encoding=True), FalconInputs(**kw))


# --------------------------------------------------------------------------- Tuple / Dict
def test_blackjack_tuple_is_flattened_into_three_one_hot_blocks() -> None:
    env = make_gym_env(EnvConfig(kind="gym", id="Blackjack-v1", max_episode_steps=20), seed=0)
    assert env.observation_spec["observation"].shape == (32 + 11 + 2,)
    layout = env.transform.layout
    assert (layout.blocks, layout.one_hot_dims, layout.scaled_dims) == (3, 45, 0)
    td = env.rollout(30, break_when_any_done=False)
    x = td["observation"]
    assert torch.equal(x[:, :32].sum(-1), torch.ones(30)) and torch.equal(x[:, 32:43].sum(-1), torch.ones(30))
    assert torch.equal(x.sum(-1), torch.full((30,), 3.0))  # one hot value per block


def test_flatten_spaces_nested_dict_and_mixed_box_by_hand() -> None:
    space = spaces.Dict({"pos": spaces.Tuple((spaces.Discrete(3, start=1), spaces.MultiDiscrete([2, 4]))), "flag": spaces.MultiBinary(2)})
    w = FlattenSpaces(_Env(space))
    assert w.observation_space == spaces.MultiDiscrete([2, 2, 3, 2, 4]) and w.blocks == 5
    # gymnasium's Dict sorts its keys: flag first
    obs = {"pos": (3, np.array([1, 2])), "flag": np.array([0, 1], dtype=np.int8)}
    assert w.observation(obs).tolist() == [0, 1, 2, 1, 2]  # flag bits, then Discrete(3, start=1): 3 -> 2, then [1, 2]
    mixed = FlattenSpaces(_Env(spaces.Tuple((spaces.Discrete(2), spaces.Box(-1.0, 3.0, (2,))))))
    assert isinstance(mixed.observation_space, spaces.Box) and mixed.blocks == 1
    assert mixed.observation_space.low.tolist() == [0, 0, -1, -1] and mixed.observation_space.high.tolist() == [1, 1, 3, 3]
    assert mixed.observation((1, np.array([0.5, -1.0], dtype=np.float32))).tolist() == [0.0, 1.0, 0.5, -1.0]
    env = TransformedEnv(GymWrapper(mixed, categorical_action_encoding=True), FalconInputs())
    assert (env.transform.layout.blocks, env.transform.layout.scaled_dims) == (0, 4)  # a Box: FalconInputs sees no blocks


def test_a_stacked_observation_names_the_fix() -> None:
    env = GymEnv("Blackjack-v1", categorical_action_encoding=True)
    with pytest.raises(ValueError, match=r"Stacked.*FlattenSpaces"):
        TransformedEnv(env, FalconInputs()).observation_spec  # noqa: B018
    as_dict = GymWrapper(_Env(spaces.Dict({"a": spaces.Discrete(2), "b": spaces.Discrete(3)})), categorical_action_encoding=True)
    with pytest.raises(KeyError, match=r"no observation spec at 'observation'.*FlattenSpaces"):
        TransformedEnv(as_dict, FalconInputs()).observation_spec  # noqa: B018


# --------------------------------------------------------------------------- integer images
def test_uint8_image_keeps_its_bounds_and_scales_by_255() -> None:
    env = _wrapped(spaces.Box(0, 255, (6,), np.uint8))
    assert isinstance(env.base_env.observation_spec["observation"], UnboundedDiscrete)  # what TorchRL calls it
    assert isinstance(env.observation_spec["observation"], Bounded)
    raw = torch.tensor([0, 51, 255, 3, 7, 128], dtype=torch.uint8)
    torch.testing.assert_close(env.transform._map(raw, "observation"), raw.float() / 255)
    assert float(env.rollout(3)["observation"].max()) <= 1.0
    assert env.transform.layout.integer_dims == 6
    # an explicit bound replaces the dtype's, on its side only
    tight = _wrapped(spaces.Box(0, 255, (2,), np.uint8), high=[15, None])
    tight.transform._ensure_maps()
    torch.testing.assert_close(tight.transform._map(torch.tensor([15, 51], dtype=torch.uint8), "observation"), torch.tensor([1.0, 0.2]))


def test_a_wide_integer_is_unbounded_and_the_message_names_the_missing_side() -> None:
    env = _wrapped(spaces.Box(np.iinfo(np.int64).min, np.iinfo(np.int64).max, (2,), np.int64), high=10)
    with pytest.raises(ValueError, match=r"unbounded in dimension\(s\) \[0, 1\] \(below \[0, 1\]: no low= given\)") as e:
        env.observation_spec  # noqa: B018
    assert "above" not in str(e.value)  # high= was given: not reported as unbounded


# --------------------------------------------------------------------------- presets
def _learned_nodes(config, states: list[list[float]]) -> int:
    """Nodes after learning each state once (action 0, reward 1, terminal)."""
    net = TDFalcon(len(states[0]), 2, config, seed=0)
    one, yes = torch.tensor([0]), torch.tensor([True])
    for s in states:
        x = torch.tensor([s], dtype=torch.float32)
        net.update(x, one, torch.tensor([1.0]), x, yes)
    return int(net.num_nodes)


def test_tabular_preset_keeps_states_of_three_blocks_apart() -> None:
    a = [1, 0, 1, 0, 1, 0]  # 3 blocks of 2
    b = [1, 0, 1, 0, 0, 1]  # shares 2 of the 3 blocks with a: match 2/3
    assert _learned_nodes(falcon_preset("tabular", one_hot_blocks=3), [a, b]) == 2
    assert falcon_preset("tabular", one_hot_blocks=3).rho[0] == pytest.approx(5 / 6)
    assert falcon_preset("tabular").rho[0] == 0.5  # one block: unchanged
    # the old preset (rho_s 0.5 for any input) merged them into one node
    assert _learned_nodes(falcon_preset("tabular", rho=(0.5, 0.2, 0.0)), [a, b]) == 1


def test_from_env_counts_the_blocks_and_warns_on_broken_assumptions() -> None:
    env = make_gym_env(EnvConfig(kind="gym", id="Blackjack-v1", max_episode_steps=20))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pol = FalconPolicy.from_env(env, preset="tabular")
    assert pol.falcon.config.rho[0] == pytest.approx(5 / 6)
    with pytest.warns(UserWarning, match=r"3 one-hot blocks.*0\.667 >= rho\[0\]=0\.5"):
        FalconPolicy.from_env(env, _preset_cfg("tabular", rho=(0.5, 0.2, 0.0)))  # a falcon section naming its preset
    cart = TransformedEnv(GymEnv("CartPole-v1", categorical_action_encoding=True), FalconInputs(low=-5, high=5, clamp=True))
    with pytest.warns(UserWarning, match="'tabular' assumes one-hot states, but 4 of the 4"):
        FalconPolicy.from_env(cart, preset="tabular")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        FalconPolicy.from_env(cart, preset="continuous")  # (1 - 0.9) * 4 < 1: fine
    with pytest.warns(UserWarning, match="'continuous' assumes a Box observation"):
        FalconPolicy.from_env(env, preset="continuous")
    image = _wrapped(spaces.Box(0, 255, (48,), np.uint8))
    with pytest.warns(UserWarning, match=r"rho\[0\]=0\.9 on 48 input dimensions.*differ by up to 4\.8"):
        FalconPolicy.from_env(image, preset="continuous")


def _preset_cfg(name: str, **changes):
    """A trainer-style falcon section: a config that names its preset."""
    from torchrl_falcon.train_config import FalconSection

    return FalconSection(**{**to_dict(falcon_preset(name, **changes)), "preset": name})


def test_preset_warnings_by_hand() -> None:
    from torchrl_falcon.transforms import InputLayout

    one = InputLayout(blocks=1, one_hot_dims=16)
    assert preset_warnings("tabular", falcon_preset("tabular"), one) == []
    two = InputLayout(blocks=2, one_hot_dims=16)
    (msg,) = preset_warnings("tabular", falcon_preset("tabular"), two)
    assert "match at 0.5 >= rho[0]=0.5" in msg and "e.g. 0.75" in msg
    assert preset_warnings("tabular", falcon_preset("tabular", one_hot_blocks=2), two) == []
    # (1 - rho) * d = 0.1 * 10 = 1: one full-range dimension no longer separates two states
    assert len(preset_warnings("continuous", falcon_preset("continuous"), InputLayout(scaled_dims=10))) == 1
    assert preset_warnings("continuous", falcon_preset("continuous"), InputLayout(scaled_dims=9)) == []


# --------------------------------------------------------------------------- falcon.preset
GYM_BJ = {"kind": "gym", "id": "Blackjack-v1", "max_episode_steps": 20}


def test_falcon_preset_key_fills_the_keys_not_set() -> None:
    cfg = from_dict(TrainConfig, {"env": GYM_BJ, "falcon": {"preset": "tabular", "td_alpha": 0.2}})
    assert cfg.falcon.preset == "tabular" and cfg.falcon.td_alpha == 0.2  # the config's value wins
    assert cfg.falcon.rho == pytest.approx((5 / 6, 0.2, 0.0))  # Blackjack: 3 blocks
    assert (cfg.falcon.state_complement, cfg.falcon.td_rule, cfg.falcon.reward_learning) == (False, "q_learning", "overwrite")
    again = from_dict(TrainConfig, to_dict(cfg))  # the saved config.yaml lists the values used
    assert again == cfg
    fl = load_train_config(None, ["env.kind=gym", "env.id=FrozenLake-v1", "falcon.preset=continuous"])
    assert fl.falcon.rho == (0.9, 0.2, 0.0) and fl.falcon.state_complement is True
    explicit = from_dict(TrainConfig, {"env": GYM_BJ, "falcon": {"preset": "tabular", "rho": [0.5, 0.2, 0.0]}})
    assert explicit.falcon.rho == (0.5, 0.2, 0.0)
    assert from_dict(TrainConfig, {}).falcon.rho == (0.5, 0.2, 0.5)  # no preset: the paper's defaults


def test_falcon_preset_errors_name_the_key_and_choices() -> None:
    with pytest.raises(ConfigError, match=r"falcon\.preset: invalid value 'tabluar'; allowed values: 'tabular', 'continuous'.*did you mean 'tabular'"):
        load_train_config(None, ["falcon.preset=tabluar"])
    with pytest.raises(ConfigError, match=r"unknown key 'falcon\.presett'; did you mean 'falcon\.preset'"):
        load_train_config(None, ["falcon.presett=tabular"])


# --------------------------------------------------------------------------- env.wrappers
FL = ["env.kind=gym", "env.id=FrozenLake-v1", "env.kwargs={is_slippery: false}"]


@pytest.mark.parametrize(
    ("wrappers", "expect"),
    [
        ("[{path: gymnasium.wrappers.FlattenObservatoin}]", r"env\.wrappers\[0\]\.path: .*has no attribute 'FlattenObservatoin'; did you mean gymnasium\.wrappers\.FlattenObservation"),
        ("[{path: no_such_pkg.Wrapper}]", r"env\.wrappers\[0\]\.path: 'no_such_pkg\.Wrapper' does not import"),
        ("[{path: gymnasium.wrappers.FlattenObservation, kwargs: {size: 3}}]", r"env\.wrappers\[0\]: .*does not fit its signature.*size"),
        ("[{path: gymnasium.wrappers.ReshapeObservation, kwargs: {shape: [2, 8]}}]", r"env\.wrappers\[0\]: gymnasium\.wrappers\.ReshapeObservation.*failed on 'FrozenLake-v1'"),
        ("[{pth: gymnasium.wrappers.FlattenObservation}]", r"env\.wrappers\[0\]: unknown key 'pth'; did you mean 'path'"),
        ("[gymnasium.wrappers.FlattenObservation]", r"env\.wrappers.*expected"),
    ],
)
def test_wrapper_errors_are_one_line_config_errors(wrappers: str, expect: str) -> None:
    with pytest.raises(ConfigError, match=expect) as e:
        load_train_config(None, [*FL, f"env.wrappers={wrappers}"])
    assert len(e.value.errors) == 1 and "\n" not in str(e.value)


def test_a_bad_wrapper_exits_2_before_any_run_dir(tmp_path, capsys) -> None:
    logdir = tmp_path / "runs"
    args = ["--config", str(ROOT / "configs" / "gym" / "frozenlake_dqn.yaml"), "--logdir", str(logdir), "--quiet",
            "--set", "env.wrappers=[{path: gymnasium.wrappers.ReshapeObservation, kwargs: {shape: [2, 8]}}]"]
    assert train_script.main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "env.wrappers[0]" in err
    assert not logdir.exists()


def test_wrappers_with_the_minefield_are_an_error() -> None:
    with pytest.raises(ConfigError, match=r"env\.wrappers is set but env\.kind is 'minefield'"):
        load_train_config(None, ["env.wrappers=[{path: gymnasium.wrappers.FlattenObservation}]"])


# --------------------------------------------------------------------------- pkg:EnvId
def test_a_package_env_id_is_imported_like_gym_make(tmp_path, monkeypatch) -> None:
    (tmp_path / "tiny_pkg_envs.py").write_text(textwrap.dedent("""
        import gymnasium as gym
        from gymnasium import spaces


        class Tiny(gym.Env):
            observation_space = spaces.Tuple((spaces.Discrete(3), spaces.Discrete(2)))
            action_space = spaces.Discrete(2)

            def reset(self, *, seed=None, options=None):
                super().reset(seed=seed)
                return (0, 0), {}

            def step(self, action):
                return (1, int(action)), float(action), True, False, {}


        gym.register("TinyPkg-v0", entry_point=Tiny, max_episode_steps=5)
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "tiny_pkg_envs", raising=False)
    cfg = load_train_config(None, ["env.kind=gym", "env.id=tiny_pkg_envs:TinyPkg-v0", "falcon.preset=tabular", "eval.episodes=2"])
    assert cfg.falcon.rho[0] == pytest.approx(0.75)  # 2 blocks, counted at load after importing the package
    env = make_gym_env(cfg.env, seed=0)
    assert env.observation_spec["observation"].shape == (5,)
    from torchrl_falcon.evaluation import Evaluator

    policy = FalconPolicy.from_env(env, cfg.falcon)
    out = Evaluator(cfg, transform=env.transform).evaluate(policy)
    assert out["episodes"] == 2 and out["length"] == 1.0
    with pytest.raises(ConfigError, match=r"the package 'no_such_pkg_xyz' before the ':' does not import"):
        load_train_config(None, ["env.kind=gym", "env.id=no_such_pkg_xyz:TinyPkg-v0", "env.wrappers=[{path: gymnasium.wrappers.FlattenObservation}]"])


def test_an_image_through_the_trainer_config(tmp_path, monkeypatch) -> None:
    """A 3-d uint8 image: GrayscaleObservation + FlattenObservation from env.wrappers, scaled by 255."""
    gym.register("TinyImage-v0", entry_point=lambda: _Env(spaces.Box(0, 255, (3, 3, 3), np.uint8)), max_episode_steps=5)
    try:
        base = ["env.kind=gym", "env.id=TinyImage-v0"]
        with pytest.raises(ValueError, match=r"'pixels'.*FlattenObservation"):
            make_gym_env(load_train_config(None, base).env)
        gray, flat = "{path: gymnasium.wrappers.GrayscaleObservation}", "{path: gymnasium.wrappers.FlattenObservation}"
        with pytest.raises(ConfigError, match=r"env\.wrappers\[1\]: gymnasium\.wrappers\.GrayscaleObservation"):
            load_train_config(None, [*base, f"env.wrappers=[{flat}, {gray}]"])  # applied in order: flat first, then no image
        wrappers = f"env.wrappers=[{gray}, {flat}]"
        env = make_gym_env(load_train_config(None, [*base, wrappers]).env, seed=0)
        assert env.observation_spec["observation"].shape == (9,)
        assert env.transform.layout.integer_dims == 9
        x = env.rollout(5)["observation"]
        assert bool(((x >= 0) & (x <= 1)).all()) and float(x.max()) > 0.1  # scaled by 255, not refused
        assert isinstance(env.observation_spec, Composite)
    finally:
        gym.registry.pop("TinyImage-v0")


# --------------------------------------------------------------------------- docs/your_env.md
def test_your_env_page_has_one_example_per_observation_kind() -> None:
    """The page's examples run in tests/test_docs.py (with the output each must print); here: every kind has one."""
    import re

    text = (ROOT / "docs" / "your_env.md").read_text(encoding="utf-8")
    sections = dict(re.findall(r"^## (\S+)[^\n]*\n(.*?)(?=^## |\Z)", text, re.S | re.M))
    for kind in ("Box", "Discrete", "MultiDiscrete", "Tuple", "Dict", "Image"):
        assert kind in sections, f"docs/your_env.md has no section '## {kind} ...'"
        assert "```python" in sections[kind] and "FalconPolicy.from_env" in sections[kind], kind
