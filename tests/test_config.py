"""The config system: defaults, coercion from strings, ranges, unknown keys, YAML round trip."""

import math
import re
from dataclasses import dataclass

import pytest

from bumarl.config import (
    ConfigError,
    describe,
    dump_yaml,
    from_dict,
    load_yaml,
    param,
    parse_overrides,
    to_dict,
    validate,
)


@dataclass(frozen=True)
class Inner:
    lr: float = param(1e-3, "learning rate", low=0.0, low_open=True)
    n: int = param(3, "count", low=1, high=10)


@dataclass(frozen=True)
class Outer:
    name: str = param("a", "a name", choices=("a", "b"))
    flag: bool = param(False, "a switch")
    sizes: tuple[int, ...] = param((1, 2), "sizes", low=1)
    inner: Inner = param(Inner(), "nested")


def test_defaults_and_nesting():
    cfg = from_dict(Outer, {})
    assert cfg == Outer()
    assert from_dict(Outer, {"inner": {"n": 5}}).inner.n == 5


def test_strings_from_the_command_line_are_coerced():
    cfg = from_dict(Outer, parse_overrides(["inner.lr=0.5", "flag=true", "sizes=3,4", "name=b"]))
    assert cfg.inner.lr == 0.5 and cfg.flag is True and cfg.sizes == (3, 4) and cfg.name == "b"


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"inner": {"lr": 0.0}}, r"inner\.lr=0\.0 is out of range; allowed: > 0\.0"),
        ({"inner": {"n": 11}}, r"inner\.n=11 is out of range; allowed: >= 1 and <= 10"),
        ({"inner": {"n": "x"}}, r"inner\.n: expected an integer"),
        ({"inner": {"n": 2.5}}, r"inner\.n: expected an integer"),
        ({"flag": "maybe"}, r"flag: expected true or false"),
        ({"name": "c"}, r"name='c' is not allowed; allowed: one of 'a', 'b'"),
        ({"sizes": [0]}, r"sizes=\(0,\) is out of range"),
        (
            {"inner": {"lrr": 1.0}},
            r"unknown key 'inner\.lrr' in Inner \(did you mean 'inner\.lr'\?\)",
        ),
        ({"inner": {"lr": "nan"}}, r"inner\.lr=nan: NaN is not allowed; allowed: > 0\.0"),
        ({"inner": {"lr": int("1" * 400)}}, r"inner\.lr: 1{400} is beyond a float64"),
    ],
)
def test_bad_values_name_the_key_and_what_is_allowed(data, message):
    with pytest.raises(ConfigError, match=message):
        from_dict(Outer, data)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("sizes=3,,4", r"sizes: an empty item in the list '3,,4'"),
        ("sizes=3,,", r"sizes: an empty item in the list '3,,'"),
        ("inner.n=1_0", r"inner\.n: expected an integer, got '1_0'"),
        ("inner.n=\u0663", r"inner\.n: expected an integer"),  # an Arabic-Indic 3
        ("inner.lr=1_0.5", r"inner\.lr: expected a number, got '1_0\.5'"),
        ("sizes=[3", r"sizes: unmatched brackets in the list '\[3'"),
        ("sizes=3]", r"sizes: unmatched brackets in the list '3\]'"),
        ("sizes=[3)", r"sizes: unmatched brackets in the list '\[3\)'"),
    ],
)
def test_typos_that_int_and_float_would_take_are_refused(override, message):
    """int() and float() read digit groups and other scripts' digits; an empty list item was
    dropped silently."""
    with pytest.raises(ConfigError, match=message):
        from_dict(Outer, parse_overrides([override]))


def test_a_trailing_comma_makes_a_one_item_list():
    assert from_dict(Outer, parse_overrides(["sizes=3,"])).sizes == (3,)


@pytest.mark.parametrize("typed", ["[3, 4]", "(3, 4)", " [ 3,4 ] ", "3, 4"])
def test_a_list_may_be_typed_in_one_pair_of_brackets(typed):
    assert from_dict(Outer, parse_overrides([f"sizes={typed}"])).sizes == (3, 4)


def test_yaml_spellings_of_infinity_and_nan_are_numbers():
    """config.yaml writes .inf; a --set of it was refused as "expected a number"."""

    def lr(typed: str) -> float:
        return from_dict(Outer, parse_overrides([f"inner.lr={typed}"]), check_values=False).inner.lr

    assert math.isnan(lr(".NaN"))
    for typed, value in ((".inf", float("inf")), ("-.INF", float("-inf")), (" 2.5 ", 2.5)):
        assert lr(typed) == value


def test_a_yaml_error_is_one_line_naming_the_file_and_line():
    with pytest.raises(ConfigError) as err:
        load_yaml("a: 1\nb: !!python/tuple [1]\n", "run/config.yaml")
    message = str(err.value)
    assert message.startswith("run/config.yaml is not valid YAML (line 2, column 4): ")
    assert "\n" not in message
    with pytest.raises(ConfigError, match=r"^run/config\.yaml does not hold a mapping$"):
        load_yaml("- 1\n", "run/config.yaml")
    # PyYAML keeps the last of a key given twice: a hand edit read silently
    with pytest.raises(
        ConfigError, match=r"\(line 3, column 3\): the key 'trials' is given twice$"
    ):
        load_yaml("a:\n  trials: 2\n  trials: 3\n", "run/config.yaml")


def test_yaml_round_trip():
    cfg = from_dict(Outer, {"sizes": [5], "inner": {"lr": 0.25}})
    assert from_dict(Outer, load_yaml(dump_yaml(cfg))) == cfg
    assert to_dict(cfg)["sizes"] == [5]


def test_describe_lists_every_leaf_with_help_and_range():
    rows = {key: help_ for key, _, _, help_ in describe(Outer)}
    assert set(rows) == {"name", "flag", "sizes", "inner.lr", "inner.n"}
    assert rows["inner.n"] == "count (>= 1 and <= 10)"


def test_override_syntax_errors():
    with pytest.raises(ConfigError, match="expects key=value"):
        parse_overrides(["novalue"])


@dataclass(frozen=True)
class Unbounded:
    x: float = param(0.0, "any number")


def test_validate_rejects_nan_given_directly():
    with pytest.raises(ConfigError, match=r"inner\.lr=nan: NaN is not allowed; allowed: > 0\.0"):
        validate(Outer(inner=Inner(lr=float("nan"))))
    with pytest.raises(ConfigError, match=r"^x=nan: NaN is not allowed; allowed: any number$"):
        validate(Unbounded(x=float("nan")))
    with pytest.raises(ConfigError, match=r"^x=nan: NaN is not allowed; allowed: any number$"):
        from_dict(Unbounded, {"x": "nan"})


@dataclass(frozen=True)
class Optional_:
    seed: int | None = param(None, "a seed or none")


@pytest.mark.parametrize(
    ("cfg", "message"),
    [
        (Outer(inner=Inner(n=1.5)), r"^inner\.n: expected an integer, got 1\.5$"),  # not truncated
        (Outer(inner=Inner(n=True)), r"^inner\.n: expected an integer, got True$"),
        (Outer(inner=Inner(lr="0.1")), r"^inner\.lr: expected a number, got '0\.1'$"),
        (Outer(flag=1), r"^flag: expected true or false, got 1$"),
        (Outer(sizes=[1, 2]), r"^sizes: expected a tuple, got \[1, 2\]$"),
        (
            Outer(sizes=(1, 2.5)),
            r"^sizes: expected a tuple, each item an integer, got \(1, 2\.5\)$",
        ),
        (Optional_(seed=0.5), r"^seed: expected an integer or none, got 0\.5$"),
        (Outer(inner={"n": 2}), r"^inner: expected an instance of Inner, got \{'n': 2\}$"),
        (Outer(inner=Optional_()), r"^inner: expected an instance of Inner, got Optional_"),
    ],
)
def test_validate_rejects_values_of_the_wrong_type_given_directly(cfg, message):
    with pytest.raises(ConfigError, match=message):
        validate(cfg)


def test_validate_takes_an_int_for_a_float_and_none_where_allowed():
    validate(Outer(inner=Inner(lr=1)))
    validate(Optional_(seed=None))
    validate(Optional_(seed=3))


def _components():
    """Each component built from a config given directly (not through from_dict), with a bad
    field and the message it must raise."""
    import torch

    from bumarl.agents.reservoir import EchoStateNetwork, ReservoirConfig
    from bumarl.comm.exchange import CommConfig, RewardExchange
    from bumarl.dynamics.trainer import ModelTrainer, TrainerConfig
    from bumarl.rng import TrialRNG
    from bumarl.shaping.bonus import BonusConfig, ExplorationBonus
    from bumarl.shaping.interests import InterestConfig, InterestEstimator
    from bumarl.shaping.predictor import PredictorConfig, RewardPredictor
    from bumarl.shaping.shaper import RewardShaper, ShaperConfig

    data = [torch.zeros(8, 3), torch.zeros(8, 1), torch.zeros(8, 3)]
    return [
        (
            lambda: EchoStateNetwork(2, 1, 1, ReservoirConfig(spectral_radius=1.5), seed=0),
            r"spectral_radius=1\.5 is out of range; allowed: >= 0\.0 and < 1\.0",
        ),
        (
            lambda: EchoStateNetwork(2, 1, 1, ReservoirConfig(n_res=0), seed=0),
            r"n_res=0 is out of range; allowed: >= 1",
        ),
        (
            lambda: EchoStateNetwork(2, 1, 1, ReservoirConfig(n_res=1.5), seed=0),
            r"n_res: expected an integer, got 1\.5",
        ),
        (
            lambda: RewardPredictor(2, 2, 1, 1, PredictorConfig(backbone="foo"), seed=0),
            r"backbone='foo' is not allowed; allowed: one of 'reservoir', 'mlp'",
        ),
        (
            lambda: RewardShaper(
                2, [0], 2, 1, ShaperConfig(predictor=PredictorConfig(lr=-1.0)), seed=0
            ),
            r"predictor\.lr=-1\.0 is out of range; allowed: > 0\.0",
        ),
        (lambda: ExplorationBonus(1, 1, BonusConfig(alpha2=2.0)), r"alpha2=2\.0 is out of range"),
        (
            lambda: InterestEstimator(1, [0], 2, InterestConfig(t_max=0)),
            r"t_max=0 is out of range; allowed: >= 1",
        ),
        (
            lambda: RewardExchange(1, [0], 2, 5, CommConfig(noise=-1.0), TrialRNG(0, 1, 0)),
            r"noise=-1\.0 is out of range; allowed: >= 0\.0",
        ),
        (
            lambda: ModelTrainer(data, None, TrainerConfig(alpha=1.5)),  # type: ignore[arg-type]
            r"alpha=1\.5 is out of range; allowed: >= 0\.0 and <= 1\.0",
        ),
    ]


@pytest.mark.parametrize(("build", "message"), _components())
def test_components_validate_configs_given_directly(build, message):
    with pytest.raises(ConfigError, match=message):
        build()


@dataclass(frozen=True)
class Related:
    low: float = param(0.0, "lower end")
    high: float = param(1.0, "upper end")
    dof: float = param(1.0, "inf allowed", low=0.0, low_open=True, allow_inf=True)
    grid: tuple[float, ...] = param((0.0, 1.0), "settings")

    def check_relations(self, prefix: str) -> None:
        from bumarl.config import check_unique

        if not self.low < self.high:
            raise ConfigError(f"{prefix}low={self.low} must be < {prefix}high={self.high}")
        check_unique(self, prefix, "grid")


@dataclass(frozen=True)
class HoldsRelated:
    part: Related = param(Related(), "nested")


def test_relations_are_checked_with_the_nested_key_names():
    with pytest.raises(ConfigError, match=r"^part\.low=2\.0 must be < part\.high=1\.0$"):
        from_dict(HoldsRelated, {"part": {"low": 2.0}})
    with pytest.raises(ConfigError, match=r"^low=1\.0 must be < high=1\.0$"):
        validate(Related(low=1.0))
    with pytest.raises(ConfigError, match=r"^part\.grid repeats 0\.5; list each value once$"):
        from_dict(HoldsRelated, {"part": {"grid": "0.5,1,0.5"}})
    assert from_dict(HoldsRelated, {"part": {"grid": "0.5,1"}}).part.grid == (0.5, 1.0)


def test_infinity_only_where_the_field_allows_it():
    with pytest.raises(ConfigError, match=r"^inner\.lr=inf must be finite; allowed: > 0\.0$"):
        from_dict(Outer, {"inner": {"lr": "inf"}})
    with pytest.raises(ConfigError, match=r"^low=-inf must be finite; allowed: any number$"):
        from_dict(Related, {"low": "-inf"})
    assert from_dict(Related, {"dof": "inf"}).dof == float("inf")


def test_component_configs_check_their_relations_given_directly():
    from bumarl.agents.actor_critic import ActorCriticConfig
    from bumarl.dynamics.trainer import TrainerConfig
    from bumarl.shaping.predictor import PredictorConfig

    for cfg, message in (
        (PredictorConfig(sigma_init=0.1), r"sigma_init=0\.1 must be > sigma_min=0\.1"),
        (PredictorConfig(nu_init=2.001), r"nu_init=2\.001 must be > 2 \+ nu_eps = 2\.001"),
        (ActorCriticConfig(max_scale=0.3), r"init_scale=0\.4 must lie in \[min_scale, max_"),
        (TrainerConfig(min_log_var=0.5), r"min_log_var=0\.5 must be < max_log_var=0\.5"),
    ):
        with pytest.raises(ConfigError, match=message):
            validate(cfg)
    validate(TrainerConfig(k_dof=float("inf")))  # t-Adam's inf is Adam


@pytest.mark.parametrize("value", ["1e300", "-1e39", "1e-300", "-1e-40"])
def test_reals_beyond_float32_are_refused(value):
    """The runs compute in float32: a real that overflows there or rounds to 0 is refused."""
    with pytest.raises(ConfigError, match=rf"^x={re.escape(repr(float(value)))} is beyond float32"):
        from_dict(Unbounded, {"x": value})


def test_reals_within_float32_and_zero_pass():
    for value in (0.0, 3.4e38, -1.2e-38, 1e-30, 12.5):
        assert from_dict(Unbounded, {"x": value}).x == value
    # Integers are not reals: no float32 limits, but int64's.
    assert from_dict(Outer, {"sizes": [2**63 - 1]}).sizes == (2**63 - 1,)
    with pytest.raises(ConfigError, match=r"sizes=\(9223372036854775808,\) is beyond a 64-bit"):
        from_dict(Outer, {"sizes": [2**63]})


def test_list_items_typed_with_spaces_are_stripped():
    """``--set "names=a, b"`` is how one types a list: strings are stripped as numbers are."""

    @dataclass(frozen=True)
    class Names:
        names: tuple[str, ...] = param(("a",), "names", choices=("a", "b"))

    assert from_dict(Names, parse_overrides(["names= a, b "])).names == ("a", "b")
    assert from_dict(Outer, parse_overrides(["sizes=( 3 , 4 )"])).sizes == (3, 4)


def test_an_empty_list_of_settings_is_refused_naming_what_is_allowed():
    from bumarl.config import check_not_empty

    @dataclass(frozen=True)
    class Grid:
        names: tuple[str, ...] = param(("a",), "names", choices=("a", "b"))
        sizes: tuple[int, ...] = param((1,), "sizes", low=1)

        def check_relations(self, prefix: str) -> None:
            check_not_empty(self, prefix, "names", "sizes")

    with pytest.raises(ConfigError, match=r"^names is empty; allowed: one or more of 'a', 'b'$"):
        from_dict(Grid, parse_overrides(["names="]))
    with pytest.raises(
        ConfigError, match=r"^sizes is empty; allowed: one or more values, each >= 1$"
    ):
        from_dict(Grid, {"sizes": []})
    assert from_dict(Grid, {"names": ["b"]}).names == ("b",)
