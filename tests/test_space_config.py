"""The ``[space]`` table and the optuna/pbt ``[search]`` settings: parsing every form, the one-line errors
(exact text and line), the checks against ``[search]`` and ``[grid]``, the round trip through ``to_toml``,
``space_values``, ``space_probes`` and ``validate_space``."""

import dataclasses
from pathlib import Path

import pytest

from cartq_jax import InputError
from cartq_jax import hparams as hparams_lib
from cartq_jax.sweep import config as config_lib
from cartq_jax.sweep.agents import validate_space
from cartq_jax.sweep.config import (
    AXES,
    GRID_DEFAULTS,
    PARAMS,
    PRUNERS,
    SAMPLERS,
    SEARCH_METHODS,
    SPACE_KEYS,
    Choices,
    ConfigError,
    Range,
    ScheduleSpace,
    SearchConfig,
    SweepConfig,
    expand,
    heldout_count,
    parse_config,
    space_params,
    space_probes,
    space_values,
    to_toml,
    with_search_overrides,
)

ROOT = Path(__file__).resolve().parents[1]

OPTUNA = '[search]\nmethod = "optuna"\n\n[space]\n'
"""A search of [space], whose entries start at line 5."""

PAPER_BOUNDS = ((-2.4, 2.4), (-4.0, 4.0), (-0.2095, 0.2095), (-4.0, 4.0))

EXAMPLE = """\
[run]
seeds = 2
max_episodes = 200

[search]
method = "optuna"
sampler = "tpe"
trials = 64
pruner = "halving"

[space]
alpha = {schedule = "log", minimum = {low = 0.05, high = 0.5}, divisor = {low = 5, high = 200, log = true}}
gamma = {low = 0.9, high = 1.0}
bins = {choices = [[1, 1, 6, 12], [3, 3, 6, 12], [11, 11, 11, 11]]}
"""
"""The docs' example."""


def parse_error(text: str, **kwargs) -> str:
    with pytest.raises(ConfigError) as info:
        parse_config(text, "sweep.toml", **kwargs)
    assert "\n" not in str(info.value)
    return str(info.value)


def space(body: str) -> dict:
    return parse_config(OPTUNA + body).space


# ------------------------------------------------------------------------ [search]


def test_new_search_fields_and_defaults():
    assert SEARCH_METHODS == ("grid", "halving", "optuna", "pbt", "race")
    assert SAMPLERS == ("tpe", "cmaes", "random", "qmc") and PRUNERS == ("none", "halving", "hyperband")
    search = SearchConfig()
    assert (search.sampler, search.trials, search.pruner, search.interval) == ("tpe", 64, "none", 100)
    assert (search.quantile, search.resample_probability) == (0.25, 0.25)
    names = [f.name for f in dataclasses.fields(SearchConfig)]
    assert names[names.index("heldout_seeds") :] == [
        "heldout_seeds",
        "sampler",
        "trials",
        "pruner",
        "interval",
        "quantile",
        "resample_probability",
        "agent_steps",
        "min_seeds",
        "step_seeds",
        "max_seeds",
        "test",
        "confidence",
        "episode_rungs",
        "rung_metric",
    ]
    for method, count in (("grid", 0), ("halving", 32), ("optuna", 32), ("pbt", 32), ("race", 32)):
        assert heldout_count(SearchConfig(method=method)) == count
    assert heldout_count(SearchConfig(method="pbt", heldout_seeds=4)) == 4


def test_parse_new_search_fields():
    text = (
        '[search]\nsampler = "cmaes"\ntrials = 8\npruner = "hyperband"\ninterval = 50\nquantile = 0.5\n'
        "resample_probability = 1\n"
    )
    search = parse_config(text).search
    assert search == SearchConfig(
        sampler="cmaes", trials=8, pruner="hyperband", interval=50, quantile=0.5, resample_probability=1.0
    )
    assert isinstance(search.resample_probability, float)
    assert config_lib.search_changes(SearchConfig(), search).startswith("sampler: tpe -> cmaes, trials: 64 -> 8")


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (
            '[search]\nsampler = "x"\n',
            'sweep.toml:2: search.sampler: unknown sampler "x"; valid: tpe, cmaes, random, qmc',
        ),
        (
            '[search]\n\npruner = "hyperbnd"\n',
            "sweep.toml:3: search.pruner: unknown pruner \"hyperbnd\" (did you mean 'hyperband'?); "
            "valid: none, halving, hyperband",
        ),
        ("[search]\ntrials = 0\n", "sweep.toml:2: search.trials must be >= 1, got 0"),
        ("[search]\ninterval = 0\n", "sweep.toml:2: search.interval must be >= 1, got 0"),
        ("[search]\nquantile = 0.6\n", "sweep.toml:2: search.quantile must be <= 0.5, got 0.6"),
        ("[search]\nquantile = 0\n", "sweep.toml:2: search.quantile must be > 0, got 0"),
        ("[search]\nresample_probability = 1.5\n", "sweep.toml:2: search.resample_probability must be <= 1, got 1.5"),
        ("[search]\nresample_probability = -0.1\n", "sweep.toml:2: search.resample_probability must be >= 0, got -0.1"),
        (
            '[search]\nmethod = "pbtt"\n',
            "sweep.toml:2: search.method: unknown method \"pbtt\" (did you mean 'pbt'?); "
            "valid: grid, halving, optuna, pbt, race",
        ),
    ],
)
def test_new_search_field_errors(text, expected):
    assert parse_error(text) == expected


def test_to_toml_round_trips_the_new_search_fields():
    config = parse_config(EXAMPLE.replace('pruner = "halving"', 'pruner = "halving"\nquantile = 0.125\ninterval = 7'))
    text = to_toml(config)
    assert 'sampler = "tpe"' in text and "trials = 64" in text and "quantile = 0.125" in text
    assert parse_config(text) == config and config.search.interval == 7


# ------------------------------------------------------------------- no [space]


@pytest.mark.parametrize("name", ["default", "paper", "tiny", "algorithms"])
def test_configs_without_space_parse_as_before(name):
    path = ROOT / "experiments" / "configs" / f"{name}.toml"
    config = config_lib.load_config(path)
    assert config.space == {}
    old = SweepConfig(run=config.run, grid=config.grid, varied=config.varied, search=config.search)
    fields = [f.name for f in dataclasses.fields(SweepConfig)]
    assert config == old and fields[:5] == ["run", "grid", "varied", "search", "space"]
    text = to_toml(config)
    assert "[space]" not in text and parse_config(text) == config


def test_space_keys():
    assert SPACE_KEYS[:5] == ("alpha", "epsilon", "gamma", "bins", "discretizer")
    assert set(SPACE_KEYS) == {*AXES, "bins"}


# ----------------------------------------------------------------------- the forms


def test_ranges():
    got = space(
        "gamma = {low = 0.9, high = 1}\nq_init = {low = -1, high = 10.5}\nlength = {low = 0.25, high = 2, log = true}\n"
        "n_step = {low = 1, high = 4}\nalpha = {low = 0.05, high = 0.5, log = true}\n"
    )
    assert got == {
        "alpha": Range(0.05, 0.5, log=True),
        "gamma": Range(0.9, 1.0),
        "q_init": Range(-1.0, 10.5),
        "n_step": Range(1, 4, integer=True),
        "length": Range(0.25, 2.0, log=True),
    }
    assert list(got) == ["alpha", "gamma", "q_init", "n_step", "length"]  # AXES order
    assert type(got["gamma"].high) is float and type(got["n_step"].high) is int
    assert space("n_step = {low = 1, high = 16, log = true}\n")["n_step"] == Range(1, 16, log=True, integer=True)


def test_choices_are_normalised_like_the_grid():
    got = space(
        'epsilon = {choices = [0.1, {schedule = "linear", start = 1, end = 0, step = 1e-5}]}\n'
        "gamma = {choices = [0.9, 1]}\n"
        'algorithm = {choices = ["sarsa", "q_learning"]}\n'
        "bootstrap_terminal = {choices = [true, false]}\n"
        "n_step = {choices = [1, 3]}\n"
        'discretizer = {choices = ["boxes162", {bins = [1, 1, 6, 12], bounds = '
        "[[-1, 1], [-1, 1], [-1, 1], [-1, 1]], tilings = 4}]}\n"
    )
    grid = parse_config(
        '[grid]\nepsilon = [0.1, {schedule = "linear", start = 1, end = 0, step = 1e-5}]\n'
        'discretizer = ["boxes162", {bins = [1, 1, 6, 12], bounds = [[-1, 1], [-1, 1], [-1, 1], [-1, 1]], '
        "tilings = 4}]\n"
    ).grid
    assert got["epsilon"] == Choices(grid["epsilon"])
    assert got["epsilon"].values[0] == {"schedule": "constant", "value": 0.1}
    assert got["discretizer"] == Choices(grid["discretizer"])
    assert got["gamma"] == Choices((0.9, 1.0)) and type(got["gamma"].values[1]) is float
    assert got["algorithm"] == Choices(("sarsa", "q_learning"))
    assert got["bootstrap_terminal"] == Choices((True, False))
    assert got["n_step"] == Choices((1, 3))


def test_bins_choices_use_the_grid_bounds():
    assert space("bins = {choices = [[1, 1, 6, 12], [11, 11, 11, 11]]}\n") == {
        "discretizer": Choices(
            tuple({"bins": b, "bounds": PAPER_BOUNDS, "tilings": 1, "edges": None} for b in ((1, 1, 6, 12), (11,) * 4))
        )
    }
    bounds = ((-1.0, 1.0),) * 4
    got = parse_config(
        "[grid]\nbounds = [[[-1, 1], [-1, 1], [-1, 1], [-1, 1]]]\n" + OPTUNA + "bins = {choices = [[3, 3, 3, 3]]}\n"
    )
    assert got.space["discretizer"].values == ({"bins": (3, 3, 3, 3), "bounds": bounds, "tilings": 1, "edges": None},)
    assert GRID_DEFAULTS["bounds"] == PAPER_BOUNDS


def test_schedule_spaces():
    got = space(
        'alpha = {schedule = "log", minimum = {low = 0.05, high = 0.5}, divisor = {low = 5, high = 200, log = true}}\n'
        'epsilon = {schedule = "linear", start = 1, end = {low = 0, high = 0.1}, step = 1e-5}\n'
        'temperature = {schedule = "constant", value = {low = 0.5, high = 2}}\n'
    )
    assert got == {
        "alpha": ScheduleSpace("log", (("minimum", Range(0.05, 0.5)), ("divisor", Range(5.0, 200.0, log=True)))),
        "epsilon": ScheduleSpace("linear", (("start", 1.0), ("end", Range(0.0, 0.1)), ("step", 1e-5))),
        "temperature": ScheduleSpace("constant", (("value", Range(0.5, 2.0)),)),
    }
    # Parameters in the schedule's own order, whatever the file's.
    again = space('alpha = {divisor = 25, minimum = {low = 0.05, high = 0.5}, schedule = "log"}\n')["alpha"]
    assert again == ScheduleSpace("log", (("minimum", Range(0.05, 0.5)), ("divisor", 25.0)))


# -------------------------------------------------------------------------- errors

VALID = ", ".join(SPACE_KEYS)


@pytest.mark.parametrize(
    ("body", "expected"),
    [
        (
            "gama = {low = 0.9, high = 1}\n",
            f"5: [space] unknown key 'gama' (did you mean 'gamma'?); valid keys: {VALID}",
        ),
        (
            "bounds = {choices = [[[-1, 1], [-1, 1], [-1, 1], [-1, 1]]]}\n",
            f"5: [space] unknown key 'bounds' (did you mean 'bins'?); valid keys: {VALID}",
        ),
        (
            "epsilon = {low = 0.1, high = 0.2}\n\ngamma = {low = 1.0, high = 0.9}\n",
            "7: space.gamma: low must be < high, got low 1.0, high 0.9",
        ),
        ("gamma = {low = 1, high = 1}\n", "5: space.gamma: low must be < high, got low 1.0, high 1.0"),
        ("n_step = {low = 4, high = 2}\n", "5: space.n_step: low must be < high, got low 4, high 2"),
        (
            'alpha = {schedule = "log", minimum = {low = 0.5, high = 0.05}, divisor = 25}\n',
            "5: space.alpha.minimum: low must be < high, got low 0.5, high 0.05",
        ),
        ("alpha = {low = 0.0, high = 0.5, log = true}\n", "5: space.alpha: log = true needs low > 0, got 0.0"),
        (
            'alpha = {schedule = "log", minimum = 0.1, divisor = {low = 0, high = 9, log = true}}\n',
            "5: space.alpha.divisor: log = true needs low > 0, got 0.0",
        ),
        ('gamma = {low = "a", high = 1}\n', '5: space.gamma.low: expected a number, got "a"'),
        ("gamma = {low = 0.5, high = true}\n", "5: space.gamma.high: expected a number, got true"),
        ("gamma = {low = 0.5, high = nan}\n", "5: space.gamma.high: expected a finite number, got nan"),
        ("gamma = {low = 0.1, high = 1, log = 1}\n", "5: space.gamma.log: expected true or false, got 1"),
        (
            "gamma = {low = 0.1, high = 1, lg = true}\n",
            "5: space.gamma: unknown key 'lg' (did you mean 'log'?); valid keys: low, high, log",
        ),
        ("gamma = {low = 0.1}\n", "5: space.gamma: missing key 'high'; required keys: low, high"),
        ("gamma = {low = 0.1, high = 1, choices = [0.9]}\n", "5: space.gamma: unknown key 'low'; valid keys: choices"),
        ("gamma = 0.9\n", "5: space.gamma: expected {low = ..., high = ...} or {choices = [...]}, got 0.9"),
        (
            "gamma = [0.9, 0.99]\n",
            "5: space.gamma: expected {low = ..., high = ...} or {choices = [...]}, got [0.9, 0.99]",
        ),
        (
            "alpha = 0.1\n",
            "5: space.alpha: expected {low = ..., high = ...}, {schedule = ..., ...} or {choices = [...]}, got 0.1",
        ),
        ("n_step = {low = 1.5, high = 4}\n", "5: space.n_step.low: expected an integer, got 1.5"),
        ("n_step = {low = 0, high = 4}\n", "5: space.n_step.low must be >= 1, got 0"),
        ("n_step = {low = 1, high = 17}\n", "5: space.n_step.high must be <= 16, got 17"),
        (
            "algorithm = {low = 0, high = 1}\n",
            "5: space.algorithm: expected {choices = [...]}, got {low = 0, high = 1}",
        ),
        (
            "semi_implicit = {low = 0, high = 1}\n",
            "5: space.semi_implicit: expected {choices = [...]}, got {low = 0, high = 1}",
        ),
        ("bins = {low = 1, high = 4}\n", "5: space.bins: expected {choices = [...]}, got {low = 1, high = 4}"),
        ('discretizer = "boxes162"\n', '5: space.discretizer: expected {choices = [...]}, got "boxes162"'),
        (
            'algorithm = {choices = ["sarsa", "sarsa"]}\n',
            '5: space.algorithm.choices[1]: duplicate value "sarsa" (same as space.algorithm.choices[0])',
        ),
        (
            "gamma = {choices = [1, 1.0]}\n",
            "5: space.gamma.choices[1]: duplicate value 1.0 (same as space.gamma.choices[0])",
        ),
        ("algorithm = {choices = []}\n", "5: space.algorithm.choices is empty; give at least one value"),
        ("gamma = {choices = 0.9}\n", "5: space.gamma.choices: expected a list of values, got 0.9"),
        (
            'algorithm = {choices = ["sarsaa"]}\n',
            '5: space.algorithm.choices[0]: unknown algorithm "sarsaa" '
            "(did you mean 'sarsa'?); valid: q_learning, sarsa, expected_sarsa, double_q",
        ),
        ("bins = {choices = [[1, 2, 3]]}\n", "5: space.bins.choices[0]: expected 4 integers, got [1, 2, 3]"),
        (
            'discretizer = {choices = ["boxes16"]}\n',
            "5: space.discretizer.choices[0]: unknown representation "
            "\"boxes16\" (did you mean 'boxes162'?); valid: boxes162",
        ),
        (
            'epsilon = {choices = [{schedule = "lin", start = 1}]}\n',
            "5: space.epsilon.choices[0]: unknown schedule "
            "\"lin\" (did you mean 'linear'?); valid schedules: constant, linear, exponential, log",
        ),
        (
            'alpha = {schedule = "log", minimum = {low = 0.05, high = 0.5}}\n',
            "5: space.alpha: schedule 'log' is missing key 'divisor'; required keys: schedule, minimum, divisor",
        ),
        (
            'alpha = {schedule = "log", minimum = 0.1, divisor = 2, mnimum = 3}\n',
            "5: space.alpha: schedule 'log' has unknown key 'mnimum' (did you mean 'minimum'?); "
            "valid keys: schedule, minimum, divisor",
        ),
        (
            'alpha = {schedule = "lg", minimum = 0.1}\n',
            "5: space.alpha: unknown schedule \"lg\" (did you mean 'log'?); "
            "valid schedules: constant, linear, exponential, log",
        ),
        (
            'alpha = {schedule = "log", minimum = "x", divisor = 2}\n',
            '5: space.alpha.minimum: expected a number or {low = ..., high = ...}, got "x"',
        ),
        (
            'alpha = {schedule = "log", minimum = 0.1, divisor = {low = 1, hi = 2}}\n',
            "5: space.alpha.divisor: unknown key 'hi' (did you mean 'high'?); valid keys: low, high, log",
        ),
        (
            'gamma = {schedule = "log", minimum = 0.1, divisor = 2}\n',
            "5: space.gamma: unknown key 'schedule'; valid keys: low, high, log",
        ),
        (
            'bins = {choices = [[1, 1, 6, 12]]}\ndiscretizer = {choices = ["boxes162"]}\n',
            "5: space.bins cannot be combined with space.discretizer; "
            "give bins and bounds inside each discretizer choice",
        ),
    ],
)
def test_space_errors(body, expected):
    assert parse_error(OPTUNA + body) == f"sweep.toml:{expected}"


def test_space_table_errors():
    assert parse_error("space = 1\n") == "sweep.toml:1: space must be a table [space], got 1"
    assert parse_error("[run]\n[spce]\n") == (
        "sweep.toml:2: unknown section 'spce' (did you mean 'space'?); valid sections: [run], [grid], [search], [space]"
    )
    assert parse_error("gamma = {low = 0.9, high = 1.0}\n") == (
        "sweep.toml:1: unknown section 'gamma' (put it under [space]); valid sections: [run], [grid], [search], [space]"
    )
    assert parse_error("gamma = [0.9]\n").startswith(
        "sweep.toml:1: unknown top-level key 'gamma' (put it under [grid])"
    )
    # [space.alpha] tables are found too.
    text = OPTUNA + '\n[space.alpha]\nschedule = "log"\nminimum = {low = 0.5, high = 0.1}\ndivisor = 2\n'
    assert parse_error(text) == "sweep.toml:6: space.alpha.minimum: low must be < high, got low 0.5, high 0.1"


@pytest.mark.parametrize(
    ("grid", "expected"),
    [
        ("bounds = [[[-1, 1], [-1, 1], [-1, 1], [-1, 1]], [[-2, 2], [-1, 1], [-1, 1], [-1, 1]]]", "got 2 bounds"),
        ('discretizer = ["boxes162"]', "got explicit edges"),
    ],
)
def test_space_bins_need_one_grid_bounds(grid, expected):
    message = parse_error(f"[grid]\n{grid}\n" + OPTUNA + "bins = {choices = [[1, 1, 6, 12]]}\n")
    advice = "give space.discretizer = {choices = [{bins = [...], bounds = [...]}, ...]} instead"
    assert message == f"sweep.toml:7: space.bins needs one grid.bounds to put the bins on, {expected}; {advice}"


# ------------------------------------------------------- [space] against [search]

RANGE = "\n[space]\nalpha = {low = 0.1, high = 0.5}\n"


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (RANGE, 'sweep.toml:2: [space] needs search.method = "optuna", "pbt" or "race", got "grid"'),
        (
            '[search]\nmethod = "halving"\nmin_episodes = 10\n' + RANGE,
            'sweep.toml:5: [space] needs search.method = "optuna", "pbt" or "race", got "halving"',
        ),
        ('[search]\nmethod = "pbt"\n', 'sweep.toml:2: search.method = "pbt" needs a [space] table'),
        (
            '[run]\nseeds = 2\n[search]\ntrials = 3\nmethod = "optuna"\n',
            'sweep.toml:5: search.method = "optuna" needs a [space] table',
        ),
        (
            '[grid]\ngamma = [0.9, 0.99]\nalpha = [0.1, 0.2]\n[search]\nmethod = "pbt"\n' + RANGE,
            'sweep.toml:2: grid.gamma has 2 values; with search.method = "pbt" give one, or search it in [space]',
        ),
        (
            '[grid]\nbins = [[1, 1, 6, 12], [1, 1, 3, 3]]\n[search]\nmethod = "optuna"\n' + RANGE,
            'sweep.toml:2: grid.bins has 2 values; with search.method = "optuna" give one, or search it in [space]',
        ),
        (
            '[grid]\ndiscretizer = ["boxes162", {bins = [1, 1, 3, 3], bounds = [[-1, 1], [-1, 1], [-1, 1], [-1, 1]]}]\n'
            '[search]\nmethod = "optuna"\n' + RANGE,
            "sweep.toml:2: grid.discretizer has 2 values; "
            'with search.method = "optuna" give one, or search it in [space]',
        ),
        (
            '[search]\nmethod = "pbt"\ninterval = 1000\n' + RANGE,
            "sweep.toml:3: search.interval must be < run.max_episodes (1000), got 1000",
        ),
        (
            '[run]\nmax_episodes = 100\n[search]\nmethod = "pbt"\n' + RANGE,
            "sweep.toml:3: search.interval must be < run.max_episodes (100), got 100",
        ),
        (
            '[search]\nmethod = "optuna"\npruner = "halving"\nmin_episodes = 1000\n' + RANGE,
            "sweep.toml:4: search.min_episodes must be < run.max_episodes (1000), got 1000",
        ),
        (
            '[run]\nmax_episodes = 100\n[search]\nmethod = "optuna"\npruner = "hyperband"\n' + RANGE,
            "sweep.toml:3: search.min_episodes must be < run.max_episodes (100), got 100",
        ),
    ],
)
def test_space_search_problems(tmp_path, text, expected):
    assert parse_error(text) == expected
    path = tmp_path / "sweep.toml"
    path.write_text(text)
    config = config_lib.load_config(path, check_search=False)  # left to with_overrides, at the file's line
    with pytest.raises(ConfigError) as info:
        config_lib.with_overrides(config)
    assert str(info.value) == expected.replace("sweep.toml", str(path), 1)


def test_checks_that_pass():
    grid_axes = '[grid]\ngamma = [0.9, 0.99]\nalpha = [0.1, 0.2]\n[search]\nmethod = "pbt"\n'
    config = parse_config(grid_axes + RANGE + "gamma = {choices = [0.9, 0.99]}\n")  # [space] overrides the grid
    assert set(config.space) == {"alpha", "gamma"} and config.varied == ("alpha", "gamma")
    # Without a pruner, optuna needs no min_episodes < max_episodes; pbt needs none at all.
    parse_config('[run]\nmax_episodes = 50\n[search]\nmethod = "optuna"\n' + RANGE)
    parse_config('[run]\nmax_episodes = 500\n[search]\nmethod = "pbt"\nmin_episodes = 600\n' + RANGE)


def test_overrides_recheck_the_space(tmp_path):
    path = tmp_path / "grid.toml"
    path.write_text("[run]\nmax_episodes = 100\n" + RANGE)
    message = parse_error(path.read_text())
    assert message == 'sweep.toml:4: [space] needs search.method = "optuna", "pbt" or "race", got "grid"'
    config = config_lib.load_config(path, check_search=False)
    with pytest.raises(ConfigError) as info:
        with_search_overrides(config, trials=3)  # the file's own problem, at its line
    assert str(info.value) == f'{path}:4: [space] needs search.method = "optuna", "pbt" or "race", got "grid"'
    fixed = with_search_overrides(config, method="optuna")
    assert fixed.search.method == "optuna" and fixed.space == config.space
    with pytest.raises(ConfigError) as info:
        with_search_overrides(config, method="pbt")  # interval 100 >= max_episodes 100: the override's
    assert str(info.value) == "override: search.interval must be < run.max_episodes (100), got 100"
    assert with_search_overrides(config, method="pbt", interval=10).search.interval == 10
    with pytest.raises(ConfigError) as info:
        with_search_overrides(fixed, method="halving", min_episodes=10)
    assert str(info.value) == 'override: [space] needs search.method = "optuna", "pbt" or "race", got "halving"'
    plain = parse_config("[run]\nmax_episodes = 100\n")
    with pytest.raises(ConfigError) as info:
        with_search_overrides(plain, method="optuna")
    assert str(info.value) == 'override: search.method = "optuna" needs a [space] table'


# ----------------------------------------------------------------------- round trip

ROUND_TRIPS = [
    EXAMPLE,
    OPTUNA + "gamma = {low = 0.9, high = 1}\nn_step = {low = 1, high = 8, log = true}\nq_init = {choices = [0, 5.5]}\n",
    OPTUNA + 'epsilon = {choices = [0.1, {schedule = "exponential", start = 1, end = 0.01, rate = 0.999}]}\n'
    "temperature = {low = 0.1, high = 10, log = true}\n",
    OPTUNA + 'discretizer = {choices = ["boxes162", {bins = [1, 1, 2, 2], bounds = [[-1, 1], [-1, 1], [-1, 1], '
    "[-1, 1]], tilings = 2}, {bins = [3, 3, 3, 3], bounds = [[-2.4, 2.4], [-4, 4], [-0.2095, 0.2095], [-4, 4]]}]}\n",
    '[grid]\nbounds = [[[-1, 1], [-1, 1], [-1, 1], [-1, 1]]]\n[search]\nmethod = "pbt"\ntrials = 8\n\n[space]\n'
    "bins = {choices = [[1, 1, 6, 12], [3, 3, 3, 3]]}\n",
    OPTUNA
    + 'alpha = {schedule = "linear", start = {low = 0.5, high = 1}, end = 0.01, step = {low = 1e-6, high = 1e-3, '
    'log = true}}\nalgorithm = {choices = ["sarsa", "double_q"]}\nsemi_implicit = {choices = [true, false]}\n'
    'temperature = {schedule = "constant", value = {low = 1, high = 2}}\n',
]


@pytest.mark.parametrize("text", ROUND_TRIPS)
def test_to_toml_round_trips_a_space(text):
    config = parse_config(text)
    assert config.space
    written = to_toml(config)
    assert "\n[space]\n" in written
    again = parse_config(written)
    assert again == config and again.space == config.space
    assert to_toml(again) == written
    assert len(written.split("\n[space]\n")[1].strip().splitlines()) == len(config.space)  # one key per line


def test_to_toml_writes_bins_as_bins():
    written = to_toml(parse_config(EXAMPLE))
    assert "bins = {choices = [[1, 1, 6, 12], [3, 3, 6, 12], [11, 11, 11, 11]]}" in written
    assert "divisor = {low = 5.0, high = 200.0, log = true}" in written
    assert "n_step = {low = 1, high = 8, log = true}" in to_toml(parse_config(ROUND_TRIPS[1]))


# ---------------------------------------------------------------------- space_values


def test_space_values_is_a_configuration_like_expand():
    config = parse_config(ROUND_TRIPS[1])
    assert space_params(config) == config.space
    values = space_values(config, {"gamma": 0.95, "n_step": 3, "q_init": 5.5})
    assert list(values) == list(PARAMS)
    grid = parse_config("[grid]\ngamma = [0.95]\nn_step = [3]\nq_init = [5.5]\n")
    assert values == expand(grid)[0]
    assert type(values["n_step"]) is int and type(values["gamma"]) is float
    assert type(space_values(config, {"gamma": 1, "n_step": 2.0, "q_init": 0.0})["n_step"]) is int


def test_space_values_of_schedules_and_bins():
    config = parse_config(EXAMPLE)
    assert list(space_params(config)) == ["alpha.minimum", "alpha.divisor", "gamma", "discretizer"]
    choice = config.space["discretizer"].values[1]
    values = space_values(config, {"alpha.minimum": 0.2, "alpha.divisor": 50, "gamma": 0.99, "discretizer": choice})
    assert values["alpha"] == {"schedule": "log", "minimum": 0.2, "divisor": 50.0}
    assert (values["gamma"], values["bins"], values["bounds"]) == (0.99, (3, 3, 6, 12), PAPER_BOUNDS)
    assert (values["tilings"], values["edges"]) == (1, None)
    assert values["epsilon"] == GRID_DEFAULTS["epsilon"]  # not searched: the grid's
    fixed = parse_config(OPTUNA + 'alpha = {schedule = "log", minimum = {low = 0.05, high = 0.5}, divisor = 25}\n')
    assert space_values(fixed, {"alpha.minimum": 0.1})["alpha"] == {"schedule": "log", "minimum": 0.1, "divisor": 25.0}
    constant = parse_config(OPTUNA + "alpha = {low = 0.05, high = 0.5}\n")
    assert space_values(constant, {"alpha": 0.3})["alpha"] == {"schedule": "constant", "value": 0.3}
    epsilon = parse_config(ROUND_TRIPS[2])
    chosen = epsilon.space["epsilon"].values[1]
    got = space_values(epsilon, {"epsilon": chosen, "temperature": 2})
    assert got["epsilon"] == chosen and got["epsilon"] is not chosen  # a fresh copy, as expand's
    assert got["temperature"] == {"schedule": "constant", "value": 2.0}


def test_space_values_missing_or_unknown_keys():
    config = parse_config(EXAMPLE)
    with pytest.raises(KeyError, match=r"alpha\.divisor"):
        space_values(
            config, {"alpha.minimum": 0.2, "gamma": 0.99, "discretizer": config.space["discretizer"].values[0]}
        )
    with pytest.raises(KeyError, match="alpha"):
        space_values(config, {"alpha": 0.1})


# ---------------------------------------------------------------------- space_probes


def test_space_probes_cover_choices_ends_and_corners():
    config = parse_config(EXAMPLE)
    probes = space_probes(config)
    low, high = probes[0], probes[-1]
    assert low["alpha"] == {"schedule": "log", "minimum": 0.05, "divisor": 5.0} and low["gamma"] == 0.9
    assert low["bins"] == (1, 1, 6, 12) and high["bins"] == (11, 11, 11, 11)
    assert high["alpha"] == {"schedule": "log", "minimum": 0.5, "divisor": 200.0} and high["gamma"] == 1.0
    # Each other choice or end alone over the low corner: 1 + (1 + 1 + 1 + 2) + 1.
    assert len(probes) == 7
    assert {p["bins"] for p in probes} == {(1, 1, 6, 12), (3, 3, 6, 12), (11, 11, 11, 11)}
    assert {p["gamma"] for p in probes} == {0.9, 1.0}
    assert {p["alpha"]["minimum"] for p in probes} == {0.05, 0.5}
    assert {p["alpha"]["divisor"] for p in probes} == {5.0, 200.0}
    single = [p for p in probes[1:-1] if p["gamma"] == 1.0]
    assert len(single) == 1 and {k: v for k, v in single[0].items() if k != "gamma"} == {
        k: v for k, v in low.items() if k != "gamma"
    }
    assert all(list(p) == list(PARAMS) for p in probes)
    # Distinct: a single choice gives one probe.
    one = parse_config(OPTUNA + 'algorithm = {choices = ["sarsa"]}\n')
    assert [p["algorithm"] for p in space_probes(one)] == ["sarsa"]
    ints = space_probes(parse_config(OPTUNA + "n_step = {low = 1, high = 4}\n"))
    assert [p["n_step"] for p in ints] == [1, 4] and all(type(p["n_step"]) is int for p in ints)


# --------------------------------------------------------------------- validate_space


def test_validate_space_returns_one_hparams_per_probe():
    config = parse_config(EXAMPLE)
    hparams = validate_space(config, 2**30)
    assert len(hparams) == len(space_probes(config)) == 7
    shapes = hparams_lib.Shapes.for_batch(hparams_lib.stack(hparams))
    assert shapes.num_states == 11**4


@pytest.mark.parametrize(
    ("body", "expected"),
    [
        ("\nmasspole = {low = -0.5, high = 0.5}\n", "6: space.masspole: env.masspole must be >= 0, got -0.5"),
        (
            'alpha = {schedule = "log", minimum = {low = 0.05, high = 1.5}, divisor = 25}\n',
            "5: space.alpha: alpha.minimum must be in (0, 1], got 1.5",
        ),
        (
            "bins = {choices = [[11, 11, 11, 11], [50, 50, 50, 50]]}\n",
            "5: space.bins: bins give a Q-table of 47.7 MiB, must be <= 1 MiB (bins [50, 50, 50, 50], agent 0)",
        ),
        ("length = {low = -1, high = 1}\n", "5: space.length: env.length must be > 0, got -1.0"),
        (
            "n_step = {low = 1, high = 4}\nlambda_ = {low = 0.0, high = 0.5}\n",
            "6: space.lambda_: lambda_ must be 0 with n_step > 1 (n-step returns and traces are alternatives)",
        ),
    ],
)
def test_validate_space_names_the_space_key(tmp_path, body, expected):
    path = tmp_path / "sweep.toml"
    path.write_text(OPTUNA + body)
    config = config_lib.load_config(path)
    with pytest.raises(InputError) as info:
        validate_space(config, 2**20)
    assert str(info.value) == f"{path}:{expected}"
    # The line was found when the file was parsed, not by reading it again: a file
    # gone since keeps it, and a config that knows no lines names the file alone.
    path.unlink()
    with pytest.raises(InputError) as info:
        validate_space(dataclasses.replace(config, source="gone.toml"), 2**20)
    assert str(info.value) == f"gone.toml:{expected}"
    with pytest.raises(InputError) as info:
        validate_space(dataclasses.replace(config, source="gone.toml", lines={}), 2**20)
    assert str(info.value) == "gone.toml: " + expected.split(": ", 1)[1]


def test_validate_space_names_the_grid_when_its_values_fail(tmp_path):
    path = tmp_path / "sweep.toml"
    path.write_text("[grid]\nlength = [-0.5]\n" + OPTUNA + "alpha = {low = 0.1, high = 0.5}\n")
    with pytest.raises(InputError) as info:
        validate_space(config_lib.load_config(path), 2**30)
    assert str(info.value) == f"{path}:2: grid.length[0]: env.length must be > 0, got -0.5"
