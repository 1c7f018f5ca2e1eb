"""Tests for cartq_jax.sweep.config: grid-file parsing, validation, expansion, round trip."""

from __future__ import annotations

import dataclasses
import inspect
import itertools
import math
import tomllib

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import cartq_jax as cq
from cartq_jax import InputError
from cartq_jax import hparams as hparams_lib
from cartq_jax.sweep.config import (
    AXES,
    ENV_PARAMS,
    GRID_DEFAULTS,
    GRID_KEYS,
    PARAMS,
    SCHEDULES,
    ConfigError,
    RunConfig,
    SweepConfig,
    expand,
    grid_entry,
    load_config,
    parse_config,
    to_toml,
    with_run_overrides,
)
from experiments.presets import PRESETS_DIR, load_preset, preset_names

PLAIN = {"tilings": 1, "edges": None}  # a bins representation's other keys
FINE = {"bins": (11, 11, 11, 11), "bounds": ((-2.4, 2.4), (-4.0, 4.0), (-0.2095, 0.2095), (-4.0, 4.0)), **PLAIN}
COARSE = {
    "bins": (1, 1, 6, 12),
    "bounds": ((-4.8, 4.8), (-0.5, 0.5), (-0.418879, 0.418879), (-0.872665, 0.872665)),
    **PLAIN,
}
LOG = {"schedule": "log", "minimum": 0.1, "divisor": 25.0}
PAPER_EPS = {"schedule": "linear", "start": 1.0, "end": 0.0, "step": 1e-5}

EXAMPLE = """\
[run]
seed = 0                 # master seed
seeds = 16               # seeds per configuration
max_episodes = 2000
max_episode_steps = 500
threshold = 475.0
stop_on_threshold = false
[grid]                   # cartesian product of every list
alpha = [0.1, {schedule = "log", minimum = 0.1, divisor = 25}]
gamma = [0.99, 1.0]
epsilon = [{schedule = "linear", start = 1.0, end = 0.0, step = 1e-5}]
bins = [[11, 11, 11, 11], [1, 1, 6, 12]]
bounds = [[[-2.4, 2.4], [-4, 4], [-0.2095, 0.2095], [-4, 4]]]
bootstrap_terminal = [false, true]
"""


def error_of(text: str, source: str = "sweep.toml") -> str:
    """The ConfigError message parse_config raises for ``text``; checks it is one line."""
    with pytest.raises(ConfigError) as info:
        parse_config(text, source)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(source + ":")
    return message


# ------------------------------------------------------------------------ presets


def test_presets_are_listed():
    assert {"default", "paper", "tiny"} <= set(preset_names())


@pytest.mark.parametrize("name", ["default", "paper", "tiny"])
def test_preset_loads_and_round_trips(name):
    config = load_preset(name)
    assert config.source == str(PRESETS_DIR / f"{name}.toml")
    assert tuple(config.grid) == AXES
    assert parse_config(to_toml(config)) == config
    assert len(expand(config)) == config.num_configs


def test_default_preset():
    config = load_preset("default")
    assert config.run.seeds == 16
    assert config.num_configs == 32
    assert 256 <= config.num_agents <= 512
    assert config.grid["discretizer"] == (FINE, COARSE)
    assert config.grid["alpha"] == ({"schedule": "constant", "value": 0.1}, LOG)
    assert config.grid["epsilon"] == (PAPER_EPS, LOG)
    assert config.varied == ("alpha", "epsilon", "gamma", "bins", "bounds", "bootstrap_terminal")
    # Zipped: each bins comes only with its own bounds.
    pairs = {(c["bins"], c["bounds"]) for c in expand(config)}
    assert pairs == {(FINE["bins"], FINE["bounds"]), (COARSE["bins"], COARSE["bounds"])}


def test_paper_preset():
    config = load_preset("paper")
    run = config.run
    assert (run.seeds, run.max_episodes, run.max_episode_steps) == (32, 100000, 10000)
    assert (run.threshold, run.stop_on_threshold) == (1000.0, True)
    (params,) = expand(config)
    assert params["bins"] == FINE["bins"] and params["bounds"] == FINE["bounds"]
    assert params["alpha"] == {"schedule": "constant", "value": 0.1}
    assert params["epsilon"] == PAPER_EPS
    assert params["gamma"] == 0.99
    assert params["bootstrap_terminal"] is True
    assert config.varied == ()


def test_tiny_preset():
    config = load_preset("tiny")
    assert config.num_configs == 4 and config.run.seeds == 2 and config.num_agents == 8
    assert config.run.max_episodes == 30


def test_unknown_preset():
    with pytest.raises(ConfigError, match=r"unknown preset 'defualt'.*did you mean 'default'"):
        load_preset("defualt")


# ----------------------------------------------------------------- defaults, expand


def test_empty_file_is_all_defaults():
    config = parse_config("")
    assert config.run == RunConfig()
    assert config.varied == ()
    (params,) = expand(config)
    assert params == GRID_DEFAULTS
    assert tuple(params) == PARAMS
    assert params["theta_threshold_radians"] == pytest.approx(12 * 2 * math.pi / 360)


def test_run_defaults():
    run = RunConfig()
    assert (run.seed, run.seeds, run.max_episodes, run.total_steps) == (0, 16, 1000, None)
    assert (run.max_episode_steps, run.threshold, run.stop_on_threshold) == (500, 475.0, False)
    assert (run.window, run.eval_episodes, run.chunk_steps, run.save_q_tables) == (
        100,
        100,
        10000,
        False,
    )
    assert dataclasses.is_dataclass(run)
    with pytest.raises(dataclasses.FrozenInstanceError):
        run.seeds = 3  # type: ignore[misc]


def test_defaults_come_from_the_library():
    from cartq_jax import schedules
    from cartq_jax.env import EnvParams
    from cartq_jax.hparams import make_hparams

    signature = inspect.signature(make_hparams).parameters
    run = RunConfig()
    for name in ("max_episodes", "total_steps", "threshold", "stop_on_threshold"):
        assert getattr(run, name) == signature[name].default
    assert run.max_episode_steps == EnvParams().max_steps_in_episode
    env = EnvParams()
    assert tuple(f.name for f in dataclasses.fields(EnvParams) if f.name != "max_steps_in_episode") == ENV_PARAMS
    assert all(GRID_DEFAULTS[name] == getattr(env, name) for name in ENV_PARAMS)
    assert SCHEDULES == schedules.PARAM_NAMES and tuple(SCHEDULES) == schedules.KIND_NAMES
    for name in ("gamma", "bins", "bounds", "bootstrap_terminal", "q_init"):
        assert GRID_DEFAULTS[name] == signature[name].default
    # epsilon=None in make_hparams means its own schedule; the grid default is that schedule.
    assert signature["epsilon"].default is None
    default, ours = make_hparams().epsilon, schedules.from_spec(GRID_DEFAULTS["epsilon"])
    assert int(default.kind) == int(ours.kind) and default.p.tolist() == ours.p.tolist()
    assert GRID_DEFAULTS["alpha"] == {"schedule": "constant", "value": signature["alpha"].default}


def test_config_error_is_input_error():
    from cartq_jax._errors import InputError

    assert issubclass(ConfigError, InputError)


def test_example_file():
    config = parse_config(EXAMPLE, "example.toml")
    assert config.source == "example.toml"
    assert config.run.seeds == 16 and config.run.max_episodes == 2000
    assert config.num_configs == 2 * 2 * 1 * 2 * 2
    assert config.varied == ("alpha", "gamma", "bins", "bootstrap_terminal")
    # Unmentioned axes present with their default.
    assert config.grid["q_init"] == (0.0,)
    assert all(config.grid[p] == (GRID_DEFAULTS[p],) for p in ENV_PARAMS)
    # Separate bins and bounds lists: their product, bins slowest.
    assert [d["bins"] for d in config.grid["discretizer"]] == [(11, 11, 11, 11), (1, 1, 6, 12)]


def test_expand_order_first_axis_slowest():
    config = parse_config("[grid]\nalpha = [0.1, 0.2]\ngamma = [0.9, 0.95, 1.0]\n")
    got = [(c["alpha"]["value"], c["gamma"]) for c in expand(config)]
    assert got == [(a, g) for a in (0.1, 0.2) for g in (0.9, 0.95, 1.0)]


def test_expand_order_is_canonical_not_file_order():
    # gamma comes first in the file, but alpha precedes it in AXES.
    config = parse_config("[grid]\ngamma = [0.9, 1.0]\nalpha = [0.1, 0.2]\n")
    assert tuple(config.grid) == AXES
    got = [(c["alpha"]["value"], c["gamma"]) for c in expand(config)]
    assert got == [(0.1, 0.9), (0.1, 1.0), (0.2, 0.9), (0.2, 1.0)]
    assert config.varied == ("alpha", "gamma")


def test_expand_values_are_normalised_types():
    config = parse_config(EXAMPLE)
    for params in expand(config):
        assert tuple(params) == PARAMS
        assert isinstance(params["bins"], tuple) and all(type(b) is int for b in params["bins"])
        assert isinstance(params["bounds"], tuple) and len(params["bounds"]) == 4
        for pair in params["bounds"]:
            assert isinstance(pair, tuple) and all(type(x) is float for x in pair)
        for p in ("gamma", "q_init", "gravity", "tau"):
            assert type(params[p]) is float
        for p in ("bootstrap_terminal", "semi_implicit", "sutton_barto_reward"):
            assert type(params[p]) is bool


def test_expand_returns_fresh_schedule_dicts():
    config = parse_config("")
    expand(config)[0]["alpha"]["value"] = 123.0
    assert expand(config)[0]["alpha"]["value"] == 0.1


def test_separate_bins_and_bounds_are_a_product():
    text = (
        "[grid]\nbins = [[2, 2, 2, 2], [3, 3, 3, 3]]\n"
        "bounds = [[[-1, 1], [-1, 1], [-1, 1], [-1, 1]], [[-2, 2], [-2, 2], [-2, 2], [-2, 2]]]\n"
    )
    config = parse_config(text)
    got = [(c["bins"][0], c["bounds"][0][1]) for c in expand(config)]
    assert got == [(2, 1.0), (2, 2.0), (3, 1.0), (3, 2.0)]
    assert config.varied == ("bins", "bounds")


def test_bins_alone_take_default_bounds():
    config = parse_config("[grid]\nbins = [[1, 1, 6, 12]]\n")
    (params,) = expand(config)
    assert params["bins"] == (1, 1, 6, 12)
    assert params["bounds"] == GRID_DEFAULTS["bounds"]


def test_discretizer_as_array_of_tables():
    text = """
[[grid.discretizer]]
bins = [11, 11, 11, 11]
bounds = [[-2.4, 2.4], [-4, 4], [-0.2095, 0.2095], [-4, 4]]

[[grid.discretizer]]
bins = [1, 1, 6, 12]
bounds = [[-4.8, 4.8], [-0.5, 0.5], [-0.418879, 0.418879], [-0.872665, 0.872665]]
"""
    config = parse_config(text)
    assert config.grid["discretizer"] == (FINE, COARSE)
    assert config.varied == ("bins", "bounds")


def test_discretizer_varying_bins_only():
    text = (
        "[grid]\ndiscretizer = [\n"
        "  {bins = [2, 2, 2, 2], bounds = [[-1, 1], [-1, 1], [-1, 1], [-1, 1]]},\n"
        "  {bins = [3, 3, 3, 3], bounds = [[-1, 1], [-1, 1], [-1, 1], [-1, 1]]},\n]\n"
    )
    assert parse_config(text).varied == ("bins",)


def test_num_configs_and_agents():
    config = parse_config("[run]\nseeds = 3\n[grid]\ngamma = [0.9, 1.0]\nq_init = [0, 1, 2]\n")
    assert (config.num_configs, config.num_agents) == (6, 18)


# ------------------------------------------------------------------- value coercion


def test_bare_numbers_are_constant_schedules():
    config = parse_config("[grid]\nalpha = [0.5, 1]\nepsilon = [0]\n")
    assert config.grid["alpha"] == (
        {"schedule": "constant", "value": 0.5},
        {"schedule": "constant", "value": 1.0},
    )
    assert config.grid["epsilon"] == ({"schedule": "constant", "value": 0.0},)
    assert type(config.grid["alpha"][1]["value"]) is float


def test_explicit_constant_equals_bare_number():
    a = parse_config('[grid]\nalpha = [{schedule = "constant", value = 0.3}]\n')
    b = parse_config("[grid]\nalpha = [0.3]\n")
    assert a == b


def test_schedules_are_canonical():
    text = """[grid]
epsilon = [
  {step = 1, end = 0, start = 1, schedule = "linear"},
  {schedule = "exponential", start = 1, end = 0.01, rate = 0.001},
  {schedule = "log", divisor = 25, minimum = 0.1},
]
"""
    lin, exp, log = parse_config(text).grid["epsilon"]
    assert list(lin.items()) == [("schedule", "linear"), ("start", 1.0), ("end", 0.0), ("step", 1.0)]
    assert list(exp) == ["schedule", "start", "end", "rate"]
    assert log == LOG and list(log) == ["schedule", "minimum", "divisor"]
    assert all(type(v) is float for s in (lin, exp, log) for k, v in s.items() if k != "schedule")


def test_ints_become_floats():
    config = parse_config("[run]\nthreshold = 500\n[grid]\ngamma = [1]\ngravity = [10]\n")
    assert config.run.threshold == 500.0 and type(config.run.threshold) is float
    (params,) = expand(config)
    assert type(params["gamma"]) is float and params["gamma"] == 1.0
    assert type(params["gravity"]) is float
    assert type(params["bounds"][1][0]) is float


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[run]\nseeds = true\n", "run.seeds: expected an integer, got true"),
        ("[run]\nseeds = 2.0\n", "run.seeds: expected an integer, got 2.0"),
        ("[grid]\nbins = [[11, true, 11, 11]]\n", "grid.bins[0][1]: expected an integer, got true"),
        ("[grid]\ngamma = [true]\n", "grid.gamma[0]: expected a number, got true"),
        ("[grid]\nalpha = [false]\n", "grid.alpha[0]: expected a number or a schedule table"),
        ("[grid]\nbootstrap_terminal = [1]\n", "grid.bootstrap_terminal[0]: expected true or false"),
        ("[run]\nstop_on_threshold = 0\n", "run.stop_on_threshold: expected true or false"),
    ],
)
def test_bools_and_numbers_are_not_interchangeable(text, needle):
    assert needle in error_of(text)


# ---------------------------------------------------------------------- round trip


def test_round_trip_example():
    config = parse_config(EXAMPLE, "example.toml")
    text = to_toml(config)
    again = parse_config(text, "again.toml")
    assert again == config
    assert again.varied == config.varied
    assert expand(again) == expand(config)
    # Every run field and every grid axis is written out.
    data = tomllib.loads(text)
    assert set(data["run"]) == {f.name for f in dataclasses.fields(RunConfig)} - {"total_steps"}
    assert set(data["grid"]) == set(AXES) - {"discretizer"} | {"bins", "bounds"}


def test_round_trip_discretizer_and_total_steps():
    text = (
        "[run]\ntotal_steps = 12345\nsave_q_tables = true\n"
        "[grid]\ndiscretizer = [\n"
        "  {bins = [2, 2, 2, 2], bounds = [[-1, 1], [-1, 1], [-1, 1], [-1, 1]]},\n"
        "  {bins = [3, 3, 3, 3], bounds = [[-2, 2], [-2, 2], [-2, 2], [-2, 2]]},\n]\n"
        'epsilon = [{schedule = "exponential", start = 1, end = 0.05, rate = 0.999}]\n'
    )
    config = parse_config(text)
    out = to_toml(config)
    assert "discretizer = [" in out
    assert parse_config(out) == config
    assert parse_config(out).run.total_steps == 12345


def test_source_is_not_compared():
    assert parse_config("", "a.toml") == parse_config("", "b.toml")


finite = st.floats(allow_nan=False, allow_infinity=False)


@given(st.lists(finite, min_size=1, max_size=4, unique=True), finite)
def test_round_trip_floats(values, threshold):
    values = list(dict.fromkeys(v + 0.0 for v in values))  # -0.0 == 0.0 duplicates
    text = f"[run]\nthreshold = {threshold!r}\n[grid]\nq_init = [{', '.join(map(repr, values))}]\n"
    config = parse_config(text)
    assert parse_config(to_toml(config)) == config
    assert [c["q_init"] for c in expand(config)] == values


def test_to_toml_rejects_non_finite():
    config = parse_config("")
    bad = dataclasses.replace(config, grid={**config.grid, "gamma": (math.inf,)})
    with pytest.raises(ValueError, match="non-finite"):
        to_toml(bad)


# -------------------------------------------------------------------------- errors


def test_syntax_error_has_line_and_column():
    message = error_of("[run]\nseeds = 16\nmax_episodes = = 3\n")
    assert message.startswith("sweep.toml:3:")
    assert "TOML syntax error" in message
    assert "(at line" not in message


def test_syntax_error_at_end_of_document():
    message = error_of("[grid]\ngamma = [1,\n")
    assert message.startswith("sweep.toml:2:") and "TOML syntax error" in message


def test_single_value_hint_only_for_valid_values():
    assert "write gamma = [0.99] for a single value" in error_of("[grid]\ngamma = 0.99\n")
    assert "for a single value" not in error_of("[grid]\n[grid.bins]\nx = 1\n")


def test_syntax_error_duplicate_key():
    message = error_of("[grid]\ngamma = [0.9]\ngamma = [1.0]\n")
    assert message.startswith("sweep.toml:3:") and "TOML syntax error" in message


def test_unknown_grid_key():
    message = error_of("[grid]\ngamma = [0.9]\nalpah = [0.1]\n")
    assert message.startswith("sweep.toml:3: [grid] unknown key 'alpah'")
    assert "did you mean 'alpha'" in message
    assert "valid keys: " + ", ".join(GRID_KEYS) in message


def test_unknown_run_key():
    message = error_of("[run]\nseed = 1\nsteps = 5\n")
    assert message.startswith("sweep.toml:3: [run] unknown key 'steps'")
    assert "valid keys: seed, seeds, first_seed, max_episodes, total_steps" in message


def test_unknown_section():
    message = error_of("[run]\n[grdi]\ngamma = [1.0]\n")
    assert message.startswith("sweep.toml:2: unknown section 'grdi'")
    assert "did you mean 'grid'" in message and "valid sections: [run], [grid]" in message


def test_top_level_key():
    message = error_of("seeds = 4\n[run]\n")
    assert message.startswith("sweep.toml:1: unknown top-level key 'seeds'")
    assert "put it under [run]" in message


def test_section_must_be_table():
    assert "grid must be a table" in error_of("grid = 3\n")


def test_wrong_shape_names_key_and_index():
    message = error_of("[grid]\nbins = [\n  [11, 11, 11, 11],\n  [1, 2],\n]\n")
    assert message == "sweep.toml:2: grid.bins[1]: expected 4 integers, got [1, 2]"


def test_flat_bins_hint():
    message = error_of("[grid]\nbins = [11, 11, 11, 11]\n")
    assert "grid.bins[0]: expected 4 integers, got 11" in message
    assert "[[11, 11, 11, 11]]" in message


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[grid]\nbounds = [[[-1, 1], [-1, 1], [-1, 1]]]\n", "grid.bounds[0]: expected 4 [low, high]"),
        (
            "[grid]\nbounds = [[[-1, 1], [-1, 1], [1, -1], [-1, 1]]]\n",
            "grid.bounds[0][2]: expected low < high",
        ),
        (
            '[grid]\nbounds = [[[-1, 1], [-1, 1], [-1, "1"], [-1, 1]]]\n',
            'grid.bounds[0][2][1]: expected a number, got "1"',
        ),
        ("[grid]\nbins = [[0, 1, 1, 1]]\n", "grid.bins[0][0] must be >= 1, got 0"),
        ("[grid]\ngamma = [nan]\n", "grid.gamma[0]: expected a finite number, got nan"),
        ("[grid]\ngamma = 0.99\n", "grid.gamma: expected a list of values"),
        ("[grid]\ngamma = [0.99, 0.99]\n", "grid.gamma[1]: duplicate value 0.99"),
        ("[grid]\ngamma = [1, 1.0]\n", "grid.gamma[1]: duplicate value"),
    ],
)
def test_grid_value_errors(text, needle):
    message = error_of(text)
    assert message.startswith("sweep.toml:2: ")
    assert needle in message


def test_empty_grid_list():
    message = error_of("[run]\nseeds = 2\n[grid]\ngamma = []\n")
    assert message.startswith("sweep.toml:4: grid.gamma is empty")


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ('[grid]\nalpha = [0.1, 0.2, {schedule = "lin"}]\n', "grid.alpha[2]: unknown schedule"),
        ('[grid]\nalpha = [{schedule = "lin"}]\n', "valid schedules: constant, linear, exponential, log"),
        ("[grid]\nalpha = [{value = 0.1}]\n", "grid.alpha[0]: schedule table has no 'schedule' key"),
        (
            '[grid]\nepsilon = [{schedule = "linear", start = 1, end = 0}]\n',
            "grid.epsilon[0]: schedule 'linear' is missing key 'step'; required keys: schedule, start, end, step",
        ),
        (
            '[grid]\nalpha = [{schedule = "log", min = 0.1, divisor = 25}]\n',
            "grid.alpha[0]: schedule 'log' has unknown key 'min' (did you mean 'minimum'?); "
            "valid keys: schedule, minimum, divisor",
        ),
        (
            '[grid]\nalpha = [{schedule = "constant", value = "0.1"}]\n',
            'grid.alpha[0].value: expected a number, got "0.1"',
        ),
        ('[grid]\nalpha = ["0.1"]\n', "grid.alpha[0]: expected a number or a schedule table"),
    ],
)
def test_schedule_errors(text, needle):
    message = error_of(text)
    assert message.startswith("sweep.toml:2: ")
    assert needle in message


def test_discretizer_errors():
    both = "[grid]\nbins = [[1, 1, 1, 1]]\ndiscretizer = [{bins = [1, 1, 1, 1], bounds = []}]\n"
    assert "grid.bins cannot be combined with grid.discretizer" in error_of(both)
    missing = "[grid]\ndiscretizer = [{bins = [1, 1, 1, 1]}]\n"
    assert "grid.discretizer[0]: missing key 'bounds'" in error_of(missing)
    extra = "[grid]\ndiscretizer = [{bins = [1, 1, 1, 1], bouns = 1}]\n"
    assert "grid.discretizer[0]: unknown key 'bouns' (did you mean 'bounds'?)" in error_of(extra)
    inner = "[grid]\ndiscretizer = [{bins = [1, 1], bounds = [[0, 1], [0, 1], [0, 1], [0, 1]]}]\n"
    assert "grid.discretizer[0].bins: expected 4 integers, got [1, 1]" in error_of(inner)
    assert "grid.discretizer[0]: expected a table" in error_of("[grid]\ndiscretizer = [3]\n")


def test_array_of_tables_error_has_header_line():
    text = "[grid]\ngamma = [1.0]\n\n[[grid.discretizer]]\nbins = [1, 1, 1, 1]\n"
    message = error_of(text)
    assert message.startswith("sweep.toml:4: grid.discretizer[0]: missing key 'bounds'")


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[run]\nseeds = 0\n", "run.seeds must be >= 1, got 0"),
        ("[run]\nmax_episodes = 0\n", "run.max_episodes must be >= 1, got 0"),
        ("[run]\ntotal_steps = 0\n", "run.total_steps must be >= 1, got 0"),
        ("[run]\nmax_episode_steps = -1\n", "run.max_episode_steps must be >= 1, got -1"),
        ("[run]\nmax_episode_steps = 16777217\n", "run.max_episode_steps must be <= 16777216, got 16777217"),
        ("[run]\nwindow = 0\n", "run.window must be >= 1, got 0"),
        ("[run]\neval_episodes = -1\n", "run.eval_episodes must be >= 0, got -1"),
        ("[run]\nchunk_steps = 0\n", "run.chunk_steps must be >= 1, got 0"),
        ("[run]\ncheckpoint_seconds = -1\n", "run.checkpoint_seconds must be >= 0, got -1"),
        ("[run]\ncheckpoint_seconds = nan\n", "run.checkpoint_seconds: expected a finite number, got nan"),
        ("[run]\nseed = -1\n", "run.seed must be >= 0, got -1"),
        ("[run]\nthreshold = inf\n", "run.threshold: expected a finite number, got inf"),
    ],
)
def test_run_range_errors(text, needle):
    message = error_of(text)
    assert message == f"sweep.toml:2: {needle}"


def test_eval_episodes_zero_allowed():
    assert parse_config("[run]\neval_episodes = 0\n").run.eval_episodes == 0


def test_string_source_default():
    with pytest.raises(ConfigError, match=r"^<string>:2: \[grid\] unknown key"):
        parse_config("[grid]\nfoo = [1]\n")


def test_load_config_names_the_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[grid]\ngamma = [0.9]\nbins = [[1, 2]]\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(info.value) == f"{path}:3: grid.bins[0]: expected 4 integers, got [1, 2]"
    path.write_text("[grid]\ngamma = [0.5]\n")
    assert load_config(path).source == str(path)


def test_load_config_missing_file(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match=r"nope\.toml: cannot read config file"):
        load_config(path)


# ------------------------------------------------------------------------ overrides


def test_with_run_overrides():
    config = load_preset("tiny")
    new = with_run_overrides(config, seeds=5, threshold=100, total_steps=1000)
    assert isinstance(new, SweepConfig)
    assert (new.run.seeds, new.run.threshold, new.run.total_steps) == (5, 100.0, 1000)
    assert type(new.run.threshold) is float
    assert new.grid == config.grid and new.varied == config.varied
    assert new.source == config.source
    assert config.run.seeds == 2  # original untouched
    assert with_run_overrides(new, total_steps=None).run.total_steps is None
    assert with_run_overrides(config) == config


@pytest.mark.parametrize(
    ("fields", "needle"),
    [
        ({"seeds": 0}, "override: run.seeds must be >= 1, got 0"),
        ({"seeds": True}, "override: run.seeds: expected an integer, got true"),
        ({"seeds": None}, "override: run.seeds: expected an integer"),
        ({"stop_on_threshold": 1}, "override: run.stop_on_threshold: expected true or false"),
        ({"sedes": 3}, "override: [run] unknown key 'sedes' (did you mean 'seeds'?); valid keys: seed, seeds"),
    ],
)
def test_with_run_overrides_errors(fields, needle):
    with pytest.raises(ConfigError) as info:
        with_run_overrides(load_preset("tiny"), **fields)
    assert str(info.value).startswith(needle)
    assert "\n" not in str(info.value)


# ------------------------------------------------------------------------- ranges

# Where each field of ``LIMITS`` is written in a sweep file, and the value's own entry there.
_RANGED = {
    "gamma": ("[grid]\ngamma = [{v}]\n", "grid.gamma[0]"),
    "lambda_": ("[grid]\nlambda_ = [{v}]\n", "grid.lambda_[0]"),
    "shaping_x": ("[grid]\nshaping_x = [{v}]\n", "grid.shaping_x[0]"),
    "shaping_theta": ("[grid]\nshaping_theta = [{v}]\n", "grid.shaping_theta[0]"),
    "n_step": ("[grid]\nn_step = [{v}]\n", "grid.n_step[0]"),
    "bins": ("[grid]\nbins = [[{v}, 1, 1, 1]]\n", "grid.bins[0][0]"),
    "tilings": (
        "[grid]\ndiscretizer = [{{bins = [2, 2, 2, 2], bounds = [[-1, 1], [-1, 1], [-1, 1], [-1, 1]], "
        "tilings = {v}}}]\n",
        "grid.discretizer[0].tilings",
    ),
    "max_episodes": ("[run]\nmax_episodes = {v}\n", "run.max_episodes"),
    "total_steps": ("[run]\ntotal_steps = {v}\n", "run.total_steps"),
    "env.max_steps_in_episode": ("[run]\nmax_episode_steps = {v}\n", "run.max_episode_steps"),
}


def _hparams_with(field: str, value) -> cq.HParams:
    if field == "bins":
        return cq.make_hparams(bins=(value, 1, 1, 1))
    if field == "env.max_steps_in_episode":
        return cq.make_hparams(env=cq.EnvParams(max_steps_in_episode=value))
    return cq.make_hparams(**{field: value})


@pytest.mark.parametrize("field", sorted(hparams_lib.LIMITS))
def test_one_table_of_ranges_serves_validate_and_the_sweep_file(field):
    """Each range of ``LIMITS`` is ``validate``'s rule and the sweep file's: a value just past either
    end is refused by both, the file's at its own entry; the ends themselves are read from a file, and
    the low end passes validate (``lambda_ = 1`` would fail its rule with gamma, traces too long)."""
    assert set(_RANGED) == set(hparams_lib.LIMITS)
    low, high = hparams_lib.LIMITS[field]
    text, entry = _RANGED[field]
    step, show = (1, str) if isinstance(low, int) else (0.5, "{:g}".format)
    ends = [(low - step, f">= {show(low)}")] + ([] if high is None else [(high + step, f"<= {show(high)}")])
    for bad, rule in ends:
        with pytest.raises(hparams_lib.HParamsError, match=f"^{field} must be ") as info:
            hparams_lib.validate(_hparams_with(field, bad))
        assert info.value.field == field
        with pytest.raises(ConfigError) as info:
            parse_config(text.format(v=bad), source="sweep.toml")
        assert str(info.value) == f"sweep.toml:2: {entry} must be {rule}, got {bad}"
    hparams_lib.validate(_hparams_with(field, low))
    for good in (low, high):
        if good is not None:
            parse_config(text.format(v=good))


# ---------------------------------------------------------------------- grid_entry


def test_grid_entry():
    text = (
        "[grid]\ngamma = [0.9, 0.95]\nalpha = [0.1, {schedule = 'linear', start = 1, end = 0, step = -1}]\n"
        "length = [0.5, -1]\nbins = [[2, 2, 2, 2], [3, 3, 3, 3]]\n"
    )
    config = parse_config(text)
    configs = expand(config)
    last = configs[-1]
    assert grid_entry(config, "gamma", last) == "grid.gamma[1]"
    assert grid_entry(config, "gamma", configs[0]) == "grid.gamma[0]"
    assert grid_entry(config, "alpha.step", last) == "grid.alpha[1]"
    assert grid_entry(config, "alpha.kind", configs[0]) == "grid.alpha[0]"
    assert grid_entry(config, "env.length", last) == "grid.length[1]"
    assert grid_entry(config, "bins", last) == "grid.discretizer[1]"
    assert grid_entry(config, "bounds", configs[0]) == "grid.discretizer[0]"
    for field in ("max_episodes", "total_steps", "threshold", "env.max_steps_in_episode"):
        assert grid_entry(config, field, last) is None


# --------------------------------------------------------------------- run docs


def test_every_run_field_has_a_docstring():
    import ast

    import cartq_jax.sweep.config.schema as module

    tree = ast.parse(inspect.getsource(module))
    (cls,) = [n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "RunConfig"]
    body = cls.body
    documented = set()
    for node, after in itertools.pairwise(body):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        ):
            documented.add(node.target.id)  # type: ignore[union-attr]
    assert documented == {f.name for f in dataclasses.fields(RunConfig)}


def test_run_config_is_a_tyro_argument(capsys):
    import tyro

    @dataclasses.dataclass(frozen=True)
    class Args:
        run: RunConfig = dataclasses.field(default_factory=RunConfig)

    default = Args(run=RunConfig(seeds=3))
    args = tyro.cli(Args, args=["--run.total-steps", "50", "--run.save-q-tables"], default=default)
    assert args.run == RunConfig(seeds=3, total_steps=50, save_q_tables=True)
    assert with_run_overrides(parse_config(""), **dataclasses.asdict(args.run)).run == args.run
    with pytest.raises(SystemExit):
        tyro.cli(Args, args=["--help"])
    assert "Seeds (independent agents) per configuration" in capsys.readouterr().out


# ------------------------------------------------------ algorithms and representations

ALGORITHMS_GRID = """\
[grid]
algorithm = ["q_learning", "sarsa", "expected_sarsa", "double_q"]
n_step = [1, 4]
lambda_ = [0.0]
exploration = ["epsilon_greedy", "softmax"]
temperature = [{schedule = "log", minimum = 0.1, divisor = 25}]
shaping_x = [0.0, 0.5]
discretizer = [
    {bins = [1, 1, 6, 12], bounds = [[-4.8, 4.8], [-0.5, 0.5], [-0.418879, 0.418879], [-0.872665, 0.872665]]},
    {bins = [1, 1, 6, 12], bounds = [[-4.8, 4.8], [-0.5, 0.5], [-0.4, 0.4], [-0.9, 0.9]], tilings = 8},
    "boxes162",
]
"""


def test_algorithm_and_representation_axes_expand_and_round_trip():
    """The new axes are grid axes like alpha: expanded, varied, written back by to_toml."""
    config = parse_config(ALGORITHMS_GRID)
    assert config.num_configs == 4 * 2 * 2 * 2 * 3
    assert {"algorithm", "n_step", "exploration", "shaping_x", "tilings", "edges", "bins"} <= set(config.varied)
    tiled = next(c for c in expand(config) if c["tilings"] > 1)
    boxes = next(c for c in expand(config) if c["edges"] is not None)
    assert tiled["tilings"] == 8 and tiled["edges"] is None
    assert boxes["bins"] == (3, 3, 6, 3) and boxes["bounds"] is None and boxes["tilings"] == 1
    assert boxes["edges"][2] == pytest.approx(tuple(np.deg2rad([-6, -1, 0, 1, 6])))
    assert parse_config(to_toml(config)) == config


def test_boxes162_trains_as_162_rows():
    """The 162-boxes preset gives agents with 3·3·6·3 explicit-edge bins."""
    from cartq_jax.sweep.agents import build_agents

    _, agents = build_agents(parse_config('[run]\nseeds = 1\n[grid]\ndiscretizer = ["boxes162"]\n'), 1 << 30)
    (hp,) = agents
    assert np.prod(hp.bins) == 162 and bool(hp.explicit_edges)


@pytest.mark.parametrize(
    ("grid", "expected"),
    [
        (
            'algorithm = ["q_learning", "sarsaa"]',
            "sweep.toml:2: grid.algorithm[1]: unknown algorithm \"sarsaa\" (did you mean 'sarsa'?); "
            "valid: q_learning, sarsa, expected_sarsa, double_q",
        ),
        (
            'exploration = ["soft"]',
            'grid.exploration[0]: unknown exploration "soft"',
        ),
        ("n_step = [1, 17]", "sweep.toml:2: grid.n_step[1] must be <= 16, got 17"),
        ("n_step = [0]", "grid.n_step[0] must be >= 1, got 0"),
        ("lambda_ = [0.0, 1.5]", "sweep.toml:2: grid.lambda_[1] must be <= 1, got 1.5"),
        ("lambda_ = [-0.1]", "grid.lambda_[0] must be >= 0, got -0.1"),
        (
            "n_step = [3]\nlambda_ = [0.5]",
            "sweep.toml:3: grid.lambda_[0]: lambda_ must be 0 with n_step > 1",
        ),
        ("gamma = [1.0]\nlambda_ = [0.99]", "grid.lambda_[0]: lambda_ * gamma = 0.99 needs traces longer than 64"),
        (
            "discretizer = [{edges = [[0.0], [], [], []], tilings = 2}]",
            "sweep.toml:2: grid.discretizer[0]: tilings needs bins and bounds",
        ),
        (
            "discretizer = [{edges = [[0.5, 0.1], [], [], []]}]",
            "grid.discretizer[0].edges[0]: edges must be strictly increasing, got [0.5, 0.1]",
        ),
        ("discretizer = [{edges = [[0.1], [], []]}]", "grid.discretizer[0].edges: expected 4 lists of edges"),
        (
            "discretizer = [{edges = [[0.1], [], [], []], bins = [2, 1, 1, 1]}]",
            "grid.discretizer[0]: give either edges or bins and bounds, not both",
        ),
        ('discretizer = ["boxes16"]', "unknown representation \"boxes16\" (did you mean 'boxes162'?); valid: boxes162"),
        (
            "discretizer = [{bins = [3, 1, 1, 1], bounds = [[-1, 1], [-1, 1], [-1, 1], [-1, 1]], tilings = 33}]",
            "grid.discretizer[0].tilings must be <= 32, got 33",
        ),
        ("temperature = [0.0]", "sweep.toml:2: grid.temperature[0]: temperature must be finite and > 0, got 0.0"),
        ("shaping_theta = [-1.0]", "grid.shaping_theta[0] must be >= 0, got -1.0"),
    ],
)
def test_algorithm_axis_errors_are_one_line_naming_the_entry(tmp_path, grid, expected):
    """Bad values of the new axes get one line naming file, line, entry and the valid values."""
    path = tmp_path / "sweep.toml"
    path.write_text(f"[grid]\n{grid}\n")
    try:
        from cartq_jax.sweep.agents import build_agents

        build_agents(load_config(path), 1 << 30)
    except InputError as exc:
        message = str(exc)
    else:
        pytest.fail("no error")
    assert "\n" not in message
    assert expected in message.replace(str(tmp_path) + "/", ""), message
