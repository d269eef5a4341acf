"""Tests for torchrl_falcon.config: validation messages, overrides, files, round trips."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_falcon.config import (
    ConfigError,
    describe,
    dump_yaml,
    from_dict,
    load_config,
    load_yaml,
    parse_override,
    save_config,
    to_dict,
)


@dataclass
class FalconSchema:
    rho: tuple[float, float, float] = field(
        default=(0.5, 0.2, 0.5), metadata={"range": (0.0, 1.0), "help": "vigilance per channel"}
    )
    alpha: tuple[float, ...] = field(
        default=(0.001, 0.001, 0.001), metadata={"range": (0.0, None), "exclusive_low": True}
    )
    beta: tuple[float, float] = field(
        default=(1.0, 5.0), metadata={"range": ((0.0, 1.0), (0.0, None))}
    )
    td_rule: Literal["q_learning", "sarsa", "bounded_q"] = "bounded_q"
    gamma: float = field(default=0.9, metadata={"range": (0.0, 1.0), "exclusive_high": True})
    capacity: int = field(default=1024, metadata={"range": (1, None)})

    def __post_init__(self) -> None:
        if self.td_rule == "sarsa" and self.gamma > 0.95:
            raise ValueError(f"sarsa needs gamma <= 0.95, got {self.gamma}")


@dataclass
class EnvSchema:
    size: tuple[int, int] = (16, 16)
    num_agents: int = field(default=1, metadata={"choices": (1, 2, 4, 8)})
    task: Literal["navigation", "pursuit"] = "navigation"


@dataclass
class TrainSchema:
    name: str = "quick"
    seed: int = 0
    trials: int = field(default=2000, metadata={"range": (1, None), "help": "episodes to run"})
    render: bool = False
    logdir: str | None = None
    tags: list[str] = field(default_factory=list)
    weights: dict[str, float] = field(default_factory=dict)
    falcon: FalconSchema = field(default_factory=FalconSchema)
    env: EnvSchema = field(default_factory=EnvSchema)


@dataclass
class RequiredSchema:
    steps: int
    lr: float = 0.1


def errors_of(data: dict, schema: type = TrainSchema) -> list[str]:
    with pytest.raises(ConfigError) as info:
        from_dict(schema, data)
    return info.value.errors


def one_error(data: dict, schema: type = TrainSchema) -> str:
    errors = errors_of(data, schema)
    assert len(errors) == 1, errors
    return errors[0]


# ---------------------------------------------------------------- valid input and conversion


def test_defaults_and_nested_values() -> None:
    cfg = from_dict(TrainSchema, {"seed": 3, "falcon": {"rho": [0.6, 0.2, 0.5]}})
    assert cfg.seed == 3
    assert cfg.falcon.rho == (0.6, 0.2, 0.5)
    assert isinstance(cfg.falcon.rho, tuple)
    assert cfg.falcon.td_rule == "bounded_q"  # untouched default
    assert cfg.env == EnvSchema()


def test_int_accepted_for_float_and_converted() -> None:
    cfg = from_dict(TrainSchema, {"falcon": {"rho": [1, 0, 1], "gamma": 0}})
    assert cfg.falcon.rho == (1.0, 0.0, 1.0)
    assert all(type(v) is float for v in cfg.falcon.rho)
    assert type(cfg.falcon.gamma) is float


def test_scientific_strings_are_floats_only_for_float_fields() -> None:
    cfg = from_dict(TrainSchema, {"falcon": {"alpha": ["1e-3", "2.5E-2"]}, "name": "1e-3"})
    assert cfg.falcon.alpha == (0.001, 0.025)
    assert cfg.name == "1e-3"  # a str field keeps the string
    msg = one_error({"seed": "1e3"})
    assert "seed" in msg and "expected int" in msg and "'1e3'" in msg


def test_yaml_loader_reads_exponent_numbers_as_floats() -> None:
    assert yaml.safe_load("x: 1e-3")["x"] == "1e-3"  # the YAML 1.1 behaviour we work around
    data = load_yaml("a: 1e-3\nb: 1.0e3\nc: -5E+2\nd: 10\ne: 0.5\nf: 3e\ng: '1e-3'\nh: 1_000")
    assert data == {"a": 0.001, "b": 1000.0, "c": -500.0, "d": 10, "e": 0.5, "f": "3e",
                    "g": "1e-3", "h": 1000}  # fmt: skip
    assert type(data["d"]) is int


def test_optional_list_dict_fields() -> None:
    cfg = from_dict(
        TrainSchema, {"logdir": None, "tags": ["a", "b"], "weights": {"x": 1, "y": 0.5}}
    )
    assert cfg.logdir is None
    assert cfg.tags == ["a", "b"]
    assert cfg.weights == {"x": 1.0, "y": 0.5}
    assert from_dict(TrainSchema, {"logdir": "runs"}).logdir == "runs"


def test_path_prefix_in_messages() -> None:
    with pytest.raises(ConfigError) as info:
        from_dict(FalconSchema, {"gamma": 2.0}, path="falcon")
    assert info.value.errors[0].startswith("falcon.gamma:")


# ---------------------------------------------------------------- error messages


def test_unknown_key_suggests_nearest_and_lists_valid_keys() -> None:
    msg = one_error({"falcon": {"rhoo": [0.5, 0.5, 0.5]}})
    assert "unknown key 'falcon.rhoo'" in msg
    assert "did you mean 'falcon.rho'?" in msg
    assert "valid keys in section 'falcon': rho, alpha, beta, td_rule, gamma, capacity" in msg


def test_unknown_top_level_key_suggests_key_in_other_section() -> None:
    msg = one_error({"td_rule": "sarsa"})
    assert "unknown key 'td_rule'" in msg
    assert "did you mean 'falcon.td_rule'?" in msg
    msg = one_error({"zzzz": 1})
    assert "did you mean" not in msg
    assert "valid keys: name, seed, trials" in msg


def test_wrong_type_names_key_value_and_expected_type() -> None:
    msg = one_error({"seed": "abc"})
    assert msg == "seed: expected int, got str 'abc'"
    msg = one_error({"render": 1})
    assert msg == "render: expected bool (true or false), got int 1"
    msg = one_error({"name": 12})
    assert "name: expected str" in msg and "quote it" in msg and "12" in msg


def test_bool_is_not_a_number() -> None:
    assert one_error({"seed": True}) == "seed: expected int, got bool true"
    msg = one_error({"falcon": {"gamma": False}})
    assert msg.startswith("falcon.gamma: expected float, got bool false")


def test_float_is_not_an_int() -> None:
    assert one_error({"trials": 10.0}).startswith("trials: expected int, got float 10.0")


def test_out_of_range_names_key_value_and_range() -> None:
    msg = one_error({"falcon": {"rho": [0.5, 1.5, 0.5]}})
    assert msg == (
        "falcon.rho[1]: value 1.5 is out of range; allowed: 0.0 <= value <= 1.0 "
        "[vigilance per channel]"
    )
    msg = one_error({"trials": 0})
    assert msg == "trials: value 0 is out of range; allowed: value >= 1 [episodes to run]"


def test_exclusive_bounds() -> None:
    msg = one_error({"falcon": {"alpha": [0.1, 0.0]}})
    assert msg == "falcon.alpha[1]: value 0.0 is out of range; allowed: value > 0.0"
    msg = one_error({"falcon": {"gamma": 1.0}})
    assert msg == "falcon.gamma: value 1.0 is out of range; allowed: 0.0 <= value < 1.0"
    assert from_dict(TrainSchema, {"falcon": {"gamma": 0.0}}).falcon.gamma == 0.0


def test_per_position_ranges() -> None:
    assert from_dict(TrainSchema, {"falcon": {"beta": [1.0, 50.0]}}).falcon.beta == (1.0, 50.0)
    msg = one_error({"falcon": {"beta": [1.5, 50.0]}})
    assert msg.startswith("falcon.beta[0]: value 1.5 is out of range; allowed: 0.0 <= value <= 1.0")
    msg = one_error({"falcon": {"beta": [0.5, -1]}})
    assert msg.startswith("falcon.beta[1]: value -1.0 is out of range; allowed: value >= 0.0")


def test_nan_is_refused_as_non_finite() -> None:
    assert one_error({"falcon": {"gamma": float("nan")}}).startswith(
        "falcon.gamma: value nan is not a finite number; allowed: finite floats"
    )


def test_literal_lists_allowed_values_and_suggests() -> None:
    msg = one_error({"falcon": {"td_rule": "qlearning"}})
    assert msg == (
        "falcon.td_rule: invalid value 'qlearning'; allowed values: 'q_learning', 'sarsa', "
        "'bounded_q' (did you mean 'q_learning'?)"
    )


def test_choices_metadata() -> None:
    msg = one_error({"env": {"num_agents": 3}})
    assert msg == "env.num_agents: invalid value 3; allowed values: 1, 2, 4, 8"
    assert from_dict(TrainSchema, {"env": {"num_agents": 8}}).env.num_agents == 8


def test_tuple_length_mismatch() -> None:
    msg = one_error({"falcon": {"rho": [0.5, 0.5]}})
    assert msg.startswith("falcon.rho: expected a list of 3 floats, got 2 values [0.5, 0.5]")


def test_null_value_and_empty_section() -> None:
    assert one_error({"seed": None}) == "seed: expected int, got null"
    cfg = from_dict(TrainSchema, {"falcon": None})  # YAML "falcon:" with all keys commented out
    assert cfg.falcon == FalconSchema()


def test_section_must_be_mapping() -> None:
    msg = one_error({"falcon": 3})
    assert msg == "falcon: expected a mapping (section FalconSchema), got int 3"


def test_dict_values_and_list_elements_validated() -> None:
    errs = errors_of({"weights": {"a": "x"}, "tags": ["ok", 3]})
    assert "weights.a: expected float, got str 'x'" in errs
    assert (
        "tags[1]: expected str (quote it if it looks like a number or a boolean), got int 3" in errs
    )


def test_missing_required_key() -> None:
    msg = one_error({"lr": 0.5}, RequiredSchema)
    assert msg == "missing required key 'steps' (expected int)"


def test_post_init_error_names_section() -> None:
    msg = one_error({"falcon": {"td_rule": "sarsa", "gamma": 0.99}})
    assert msg == "section 'falcon': sarsa needs gamma <= 0.95, got 0.99"


def test_all_errors_collected_in_one_pass() -> None:
    data = {
        "seed": "x",
        "trials": -5,
        "falcon": {"rhoo": 1, "td_rule": "nope", "rho": [2, 0.5, -1]},
        "env": {"num_agents": 3, "task": "pursuitt"},
        "vigilance": 1,
    }
    with pytest.raises(ConfigError) as info:
        from_dict(TrainSchema, data)
    errs = info.value.errors
    assert len(errs) == 9, errs
    text = str(info.value)
    assert text.startswith("invalid config: 9 errors:\n  - ")
    for needle in [
        "seed: expected int",
        "trials: value -5",
        "unknown key 'falcon.rhoo'",
        "falcon.td_rule: invalid value 'nope'",
        "falcon.rho[0]: value 2.0",
        "falcon.rho[2]: value -1.0",
        "env.num_agents: invalid value 3",
        "(did you mean 'pursuit'?)",
        "unknown key 'vigilance'",
    ]:
        assert needle in text, needle
    assert isinstance(info.value, ValueError)


def test_non_mapping_root() -> None:
    with pytest.raises(ConfigError, match=r"config: expected a mapping \(key: value\), got list"):
        from_dict(TrainSchema, [1, 2])  # type: ignore[arg-type]


# ---------------------------------------------------------------- overrides


def test_parse_override_values() -> None:
    assert parse_override("falcon.alpha=1e-3") == (["falcon", "alpha"], 0.001)
    assert parse_override("render=true") == (["render"], True)
    assert parse_override("falcon.rho=[0.5, 0.2, 0.5]") == (["falcon", "rho"], [0.5, 0.2, 0.5])
    assert parse_override(" name = a=b") == (["name"], "a=b")
    assert parse_override("logdir=") == (["logdir"], None)
    assert parse_override("seed=7") == (["seed"], 7)


def test_parse_override_errors() -> None:
    with pytest.raises(ConfigError, match=r"override 'falcon\.rho' has no '='; expected KEY=VALUE"):
        parse_override("falcon.rho")
    with pytest.raises(ConfigError, match=r"override '=3': invalid key ''"):
        parse_override("=3")
    with pytest.raises(ConfigError, match=r"override 'a\.\.b=3': invalid key 'a\.\.b'"):
        parse_override("a..b=3")
    with pytest.raises(ConfigError, match=r"value '\[1,' is not valid YAML"):
        parse_override("falcon.rho=[1,")


def write(tmp_path: Path, text: str, name: str = "c.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_load_config_with_overrides(tmp_path: Path) -> None:
    p = write(tmp_path, "seed: 3\nfalcon:\n  alpha: [1e-3, 2e-3, 3e-3]\n  td_rule: sarsa\n")
    cfg = load_config(
        TrainSchema,
        p,
        ["falcon.rho=[0.6, 0.2, 0.5]", "seed=4", "seed=5", "env.task=pursuit", "logdir=out"],
    )
    assert cfg.seed == 5  # later override wins
    assert cfg.falcon.alpha == (0.001, 0.002, 0.003)
    assert cfg.falcon.td_rule == "sarsa"  # from the file
    assert cfg.falcon.rho == (0.6, 0.2, 0.5)
    assert cfg.env.task == "pursuit"
    assert cfg.logdir == "out"


def test_override_creates_missing_or_null_section(tmp_path: Path) -> None:
    p = write(tmp_path, "falcon:\n")  # falcon: null
    cfg = load_config(TrainSchema, p, ["falcon.gamma=0.5", "weights.extra=2"])
    assert cfg.falcon.gamma == 0.5
    assert cfg.weights == {"extra": 2.0}
    assert load_config(TrainSchema, None, ["env.num_agents=4"]).env.num_agents == 4


def test_override_unknown_key_suggestion() -> None:
    with pytest.raises(ConfigError) as info:
        load_config(TrainSchema, None, ["falcon.rhoo=[0.5,0.5,0.5]"])
    (msg,) = info.value.errors
    assert msg.startswith(
        "override 'falcon.rhoo=[0.5,0.5,0.5]': unknown key 'falcon.rhoo'; did you mean 'falcon.rho'?"
    )


def test_override_into_a_value_is_an_error() -> None:
    with pytest.raises(ConfigError) as info:
        load_config(TrainSchema, None, ["seed.x=1"])
    assert info.value.errors == [
        "override 'seed.x=1': 'seed' is a value of type int, not a section; set it as seed=VALUE"
    ]


def test_override_and_file_errors_reported_together(tmp_path: Path) -> None:
    p = write(tmp_path, "seed: x\n")
    with pytest.raises(ConfigError) as info:
        load_config(TrainSchema, p, ["nope=1", "trials", "falcon.gamma=5"])
    err = info.value
    assert len(err.errors) == 4
    text = str(err)
    assert text.startswith(f"invalid config {p}: 4 errors:")
    assert "override 'nope=1': unknown key 'nope'" in text
    assert "override 'trials' has no '='" in text
    assert "falcon.gamma: value 5.0 is out of range" in text
    assert "seed: expected int, got str 'x'" in text


def test_override_value_validated_like_file_value() -> None:
    with pytest.raises(ConfigError) as info:
        load_config(TrainSchema, None, ["falcon.td_rule=bounded"])
    assert "falcon.td_rule: invalid value 'bounded'" in str(info.value)
    assert "did you mean 'bounded_q'?" in str(info.value)


# ---------------------------------------------------------------- files


def test_missing_file(tmp_path: Path) -> None:
    missing = tmp_path / "nope.yaml"
    with pytest.raises(ConfigError, match=f"config file not found: {missing}"):
        load_config(TrainSchema, missing)


@pytest.mark.parametrize("text", ["", "   \n# only a comment\n"])
def test_empty_file(tmp_path: Path, text: str) -> None:
    p = write(tmp_path, text)
    with pytest.raises(ConfigError, match=r"is empty; expected a mapping"):
        load_config(TrainSchema, p)


def test_empty_mapping_file_gives_defaults(tmp_path: Path) -> None:
    assert load_config(TrainSchema, write(tmp_path, "{}\n")) == TrainSchema()


@pytest.mark.parametrize(
    ("text", "kind"), [("- 1\n- 2\n", "list"), ("hello\n", "str"), ("3\n", "int")]
)
def test_non_mapping_file(tmp_path: Path, text: str, kind: str) -> None:
    p = write(tmp_path, text)
    with pytest.raises(
        ConfigError, match=f"must contain a mapping .* at the top level, got {kind}"
    ):
        load_config(TrainSchema, p)


def test_invalid_yaml_file(tmp_path: Path) -> None:
    p = write(tmp_path, "seed: [1, 2\n")
    with pytest.raises(ConfigError, match=f"config file {p} is not valid YAML"):
        load_config(TrainSchema, p)


def test_duplicate_key_in_file(tmp_path: Path) -> None:
    p = write(tmp_path, "seed: 1\ntrials: 5\nseed: 2\n")
    with pytest.raises(ConfigError, match=r"found duplicate key 'seed' \(first at line 1\)"):
        load_config(TrainSchema, p)


def test_file_errors_name_the_file(tmp_path: Path) -> None:
    p = write(tmp_path, "falcon:\n  rhoo: 1\n")
    with pytest.raises(ConfigError) as info:
        load_config(TrainSchema, p)
    assert str(info.value).startswith(f"invalid config {p}: unknown key 'falcon.rhoo'")
    assert info.value.source == str(p)


# ---------------------------------------------------------------- round trips, saving


def test_to_dict_is_plain_yaml_safe() -> None:
    d = to_dict(TrainSchema())
    assert d["falcon"]["rho"] == [0.5, 0.2, 0.5]
    assert isinstance(d["env"]["size"], list)
    assert yaml.safe_load(yaml.safe_dump(d)) == d  # safe_dump would fail on tuples/objects
    with pytest.raises(TypeError, match="dataclass instance"):
        to_dict(TrainSchema)


def test_save_and_reload(tmp_path: Path) -> None:
    cfg = load_config(TrainSchema, None, ["falcon.alpha=[1e-5, 2e-7]", "tags=[x, y]", "seed=9"])
    out = save_config(cfg, tmp_path / "run" / "config.yaml")
    assert out.exists()
    assert [p.name for p in out.parent.iterdir()] == ["config.yaml"]  # no temp file left
    text = out.read_text()
    assert "seed: 9" in text
    assert load_config(TrainSchema, out) == cfg
    # also readable by a plain YAML 1.1 loader with the right types
    assert yaml.safe_load(text)["falcon"]["alpha"] == [1e-5, 2e-7]


def test_saved_strings_that_look_like_numbers_stay_strings(tmp_path: Path) -> None:
    cfg = TrainSchema(name="1e-3", tags=["5E+2", "true", "10", "null"])
    out = save_config(cfg, tmp_path / "config.yaml")
    assert "'1e-3'" in out.read_text()
    assert load_config(TrainSchema, out) == cfg


finite = st.floats(min_value=0.0, max_value=1.0, allow_nan=False)


@settings(max_examples=40, deadline=None)
@given(
    rho=st.tuples(finite, finite, finite),
    alpha=st.lists(st.floats(min_value=1e-9, max_value=1e6), min_size=0, max_size=4),
    td_rule=st.sampled_from(["q_learning", "sarsa", "bounded_q"]),
    gamma=st.floats(min_value=0.0, max_value=0.95),
    seed=st.integers(min_value=-(2**40), max_value=2**40),
    name=st.text(max_size=8) | st.sampled_from(["1e-3", "-2.5E+4", "1.0e3", ".5e1", "yes"]),
    logdir=st.none() | st.text(max_size=5),
    weights=st.dictionaries(st.text(max_size=3), st.floats(allow_nan=False, allow_infinity=False), max_size=3),
    agents=st.sampled_from([1, 2, 4, 8]),
)
def test_round_trip_property(
    rho, alpha, td_rule, gamma, seed, name, logdir, weights, agents
) -> None:
    cfg = TrainSchema(
        name=name,
        seed=seed,
        logdir=logdir,
        weights=weights,
        falcon=FalconSchema(rho=rho, alpha=tuple(alpha), td_rule=td_rule, gamma=gamma),
        env=EnvSchema(num_agents=agents),
    )
    assert from_dict(TrainSchema, to_dict(cfg)) == cfg
    # and through the YAML text save_config writes
    assert from_dict(TrainSchema, load_yaml(dump_yaml(to_dict(cfg)))) == cfg


def test_describe_lists_keys_types_ranges_help() -> None:
    text = describe(TrainSchema)
    assert (
        "falcon.rho: a list of 3 floats,  default [0.5, 0.2, 0.5],  0.0 <= value <= 1.0,  vigilance per channel"
        in text
    )
    assert "env.num_agents: int,  default 1,  choices 1, 2, 4, 8" in text
    assert "falcon.gamma: float,  default 0.9,  0.0 <= value < 1.0" in text


def test_init_false_fields_are_not_keys() -> None:
    @dataclass
    class WithDerived:
        a: int = 1
        b: int = field(init=False, default=0)

        def __post_init__(self) -> None:
            self.b = self.a * 2

    WithDerived.__module__ = __name__
    msg = one_error({"b": 3}, WithDerived)
    assert "unknown key 'b'" in msg
    x = from_dict(WithDerived, {"a": 4})
    assert x.b == 8
    assert to_dict(x) == {"a": 4}
    assert dataclasses.replace(x) == x


def test_yaml_round_trip_of_line_separator_characters() -> None:
    # Found by the round-trip property: NEL (U+0085) written raw came back as a space.
    for text in ("\x85", "a\u2028b", "caf\u00e9"):
        assert load_yaml(dump_yaml({"name": text}))["name"] == text


def test_complement_parts_must_be_in_the_observation() -> None:
    """A part ``env.obs_parts`` leaves out was skipped silently by ``complement_mask``."""
    from torchrl_falcon.trainer import complement_mask, load_train_config

    obs = "env.obs_parts=[mine_sonar,target_bearing]"
    with pytest.raises(ConfigError) as err:
        load_train_config(None, [obs, "agents.complement_parts=[mine_sonar,target_range]"])
    assert "agents.complement_parts lists ['target_range'] but env.obs_parts=['mine_sonar', 'target_bearing'] leaves them out" in str(err.value)
    assert "allowed parts here: ['mine_sonar', 'target_bearing']" in str(err.value)
    cfg = load_train_config(None, [obs, "agents.complement_parts=[target_bearing]"])
    assert complement_mask(cfg, cfg.env) == [False] * 5 + [True] * 8  # 5 mine sonars, 8 bearing bits


def test_split_top_level_keeps_bracketed_commas() -> None:
    from torchrl_falcon.config import split_top_level

    assert split_top_level("dqn.hidden=[128,128],dqn.lr=0.001") == ["dqn.hidden=[128,128]", "dqn.lr=0.001"]
    assert split_top_level("[64,64],{a: 1, b: 2}, x") == ["[64,64]", "{a: 1, b: 2}", " x"]  # pieces as written
    assert split_top_level("") == [""]
