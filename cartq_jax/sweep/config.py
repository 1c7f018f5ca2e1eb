"""Sweep grid files: parse, validate, expand and re-emit TOML sweep configurations.

A grid file has four optional tables, ``[run]`` (the fields of :class:`RunConfig`), ``[grid]``
(lists of choices whose cartesian product is swept), ``[search]`` (how that product is searched,
the fields of :class:`SearchConfig`; by default every configuration is trained in full) and ``[space]``
(what ``search.method = "optuna"`` or ``"pbt"`` samples over the grid's single values)::

    [run]
    seeds = 16
    max_episodes = 2000

    [grid]
    alpha = [0.1, {schedule = "log", minimum = 0.1, divisor = 25}]
    gamma = [0.99, 1.0]
    bins = [[11, 11, 11, 11], [1, 1, 6, 12]]
    bounds = [[[-2.4, 2.4], [-4, 4], [-0.2095, 0.2095], [-4, 4]]]

The schema is read from the library, not copied: ``[grid]`` keys, types and defaults are the
hyperparameters of :func:`cartq_jax.hparams.make_hparams` and the fields of :class:`cartq_jax.env.EnvParams`
(but ``max_steps_in_episode``, which is ``[run] max_episode_steps``), and ``[run]`` shares ``make_hparams``'
defaults. A ``[grid]`` value is a non-empty list of distinct choices; a missing key takes its default
(``GRID_DEFAULTS``). A schedule (``alpha``, ``epsilon``) is a number (a constant) or a table
``{schedule = KIND, ...}`` with exactly the parameters ``cartq_jax.schedules.PARAM_NAMES[KIND]``.
``bins`` are 4 positive integers and ``bounds`` 4 ``[low, high]`` pairs, one per observation dimension;
``discretizer = [{bins = [...], bounds = [...]}, ...]`` (or ``[[grid.discretizer]]`` tables) zips them,
where separate ``bins`` and ``bounds`` lists pair every bins with every bounds. Internally this is one
axis, ``SweepConfig.grid["discretizer"]``; ``expand`` and ``SweepConfig.varied`` say ``bins``/``bounds``.

A ``[space]`` key is a ``[grid]`` axis (or ``bins``, bin lists on the grid's one ``bounds``) and its value
a table: ``{low = ..., high = ...}`` (optionally ``log = true``; a :class:`Range`) for a number, an integer
or a constant schedule, ``{choices = [...]}`` (a :class:`Choices` of ``[grid]`` values) for any axis, or, for
a schedule, ``{schedule = KIND, ...}`` with a number or a range per parameter (a :class:`ScheduleSpace`).
:func:`space_values` turns a sample into a configuration dict, :func:`space_probes` lists the corners.

Types are strict (booleans are not numbers, floats not integers; integers are numbers), numbers finite,
and values normalised to floats, tuples and canonical schedule dicts (``{"schedule": "constant", "value":
0.1}``). Errors raise :class:`ConfigError`, one line naming the file, line, field, allowed values and
value, e.g. ``sweep.toml:12: grid.bins[1]: expected 4 integers, got [1, 2]``.

Example:
    >>> cfg = parse_config("[grid]\\ngamma = [0.9, 1]\\n")
    >>> cfg.varied, len(expand(cfg)), expand(cfg)[1]["gamma"]
    (('gamma',), 2, 1.0)
"""

from __future__ import annotations

import dataclasses
import difflib
import inspect
import itertools
import json
import math
import re
import tomllib
import typing
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Any, Literal

import jax
from pydantic import (
    AfterValidator,
    AllowInfNan,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    Strict,
    TypeAdapter,
    ValidationError,
    create_model,
    model_validator,
)
from pydantic_core import PydanticCustomError

from cartq_jax import schedules
from cartq_jax._errors import InputError
from cartq_jax.discretize import BOXES_162_EDGES
from cartq_jax.engine import scheduler as _scheduler
from cartq_jax.env import OBS_DIM, EnvParams
from cartq_jax.hparams import (
    ALGORITHMS,
    EXPLORATIONS,
    MAX_EPISODE_STEPS,
    MAX_EXPLICIT_EDGES,
    MAX_N_STEP,
    MAX_TILINGS,
    Shapes,
    make_hparams,
)

__all__ = [
    "AXES",
    "DEFAULT_HELDOUT_SEEDS",
    "ENV_PARAMS",
    "GRID_DEFAULTS",
    "GRID_KEYS",
    "PARAMS",
    "PRUNERS",
    "SAMPLERS",
    "SCHEDULES",
    "SEARCH_METHODS",
    "SEARCH_METRICS",
    "SPACE_KEYS",
    "Choices",
    "ConfigError",
    "Dimension",
    "Range",
    "RunConfig",
    "ScheduleSpace",
    "SearchConfig",
    "SweepConfig",
    "expand",
    "grid_entry",
    "heldout_count",
    "load_config",
    "parse_config",
    "search_changes",
    "space_entry",
    "space_params",
    "space_probes",
    "space_values",
    "to_toml",
    "with_overrides",
    "with_run_overrides",
    "with_search_overrides",
]


class ConfigError(InputError):
    """A sweep configuration that cannot be read; the message is one line."""


# ------------------------------------------------------------- the library's facts

_HPARAMS = inspect.signature(make_hparams).parameters
_ENV = {f.name: f for f in dataclasses.fields(EnvParams)}
_HINTS = {**typing.get_type_hints(make_hparams), **typing.get_type_hints(EnvParams)}

SCHEDULES: dict[str, tuple[str, ...]] = {kind: schedules.PARAM_NAMES[kind] for kind in schedules.KIND_NAMES}
"""Schedule kind -> its parameters, in canonical order (``cartq_jax.schedules``)."""

ENV_PARAMS = tuple(name for name in _ENV if name != "max_steps_in_episode")
"""The CartPole environment parameters among ``PARAMS`` (``EnvParams`` fields)."""


# --------------------------------------------------------------------- validation


def _show(value: Any, limit: int = 100) -> str:
    """A value as (roughly) TOML text, for error messages; one line, truncated."""
    try:
        text = _toml_value(value, strict=False).replace("\n", " ")
    except TypeError:  # e.g. TOML datetimes
        text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _suggest(name: Any, valid: Iterable[str]) -> str:
    close = difflib.get_close_matches(name, list(valid), n=1) if isinstance(name, str) else []
    return f" (did you mean '{close[0]}'?)" if close else ""


def _invalid(text: str, value: Any, *loc: str | int, kind: str = "invalid") -> ValidationError:
    """An error to raise in a validator, with its text as is, at ``loc`` below the value validated."""
    error = PydanticCustomError(kind, "{text}", {"text": text})
    return ValidationError.from_exception_data("config", [{"type": error, "loc": loc, "input": value}])


def _check_keys(cls: type, data: Any) -> Any:
    """Every table's first check: unknown and missing keys, with the valid ones and a did-you-mean."""
    if not isinstance(data, dict):
        return data
    if dataclasses.is_dataclass(cls):
        fields = {f.name: f.default is f.default_factory is dataclasses.MISSING for f in dataclasses.fields(cls)}
    else:
        fields = {name: info.is_required() for name, info in cls.model_fields.items()}
    title = getattr(cls, "model_config", {}).get("title")
    for key, value in data.items():
        if key not in fields:
            text = f"unknown key '{key}'{_suggest(key, fields)}; valid keys: {', '.join(fields)}"
            raise _invalid(f"{title} has {text}" if title else text, value, key, kind="unknown_key")
    required = [name for name, needed in fields.items() if needed]
    for key in required:
        if key not in data:
            text = f"missing key '{key}'; required keys: {', '.join(required)}"
            raise _invalid(f"{title} is {text}" if title else text, data, key, kind="missing_key")
    return data


class _Table(BaseModel):
    """A TOML table: no unknown keys."""

    model_config = ConfigDict(extra="forbid")

    @model_validator(mode="before")
    @classmethod
    def _keys(cls, data: Any) -> Any:
        return _check_keys(cls, data)


_Int = Annotated[int, Strict()]
_Number = Annotated[float, Strict(), AllowInfNan(False)]
_Flag = Annotated[bool, Strict()]


def _sized(n: int, what: str) -> BeforeValidator:
    """Accepts only a list of ``n`` items (reported as 'expected {what}')."""

    def check(value: Any) -> Any:
        if not isinstance(value, list | tuple) or len(value) != n:
            raise _invalid(f"expected {what}, got {_show(value)}", value)
        return value

    return BeforeValidator(check)


def _ordered(pair: tuple[float, float]) -> tuple[float, float]:
    if not pair[0] < pair[1]:
        raise _invalid(f"expected low < high, got {_show(pair)}", pair)
    return pair


_Bins = Annotated[tuple[Annotated[_Int, Field(ge=1)], ...], _sized(OBS_DIM, f"{OBS_DIM} integers")]
_Pair = Annotated[tuple[_Number, _Number], _sized(2, "a [low, high] pair"), AfterValidator(_ordered)]
_Bounds = Annotated[tuple[_Pair, ...], _sized(OBS_DIM, f"{OBS_DIM} [low, high] pairs")]


def _schedule_table(value: Any) -> Any:
    """A bare number is a constant schedule; anything else must be a table of a known kind."""
    kinds = ", ".join(SCHEDULES)
    if isinstance(value, int | float) and not isinstance(value, bool):
        return {"schedule": "constant", "value": value}
    if not isinstance(value, dict):
        raise _invalid(f"expected a number or a schedule table {{schedule = ..., ...}}, got {_show(value)}", value)
    if "schedule" not in value:
        raise _invalid(f"schedule table has no 'schedule' key; valid schedules: {kinds}; got {_show(value)}", value)
    kind = value["schedule"]
    if not isinstance(kind, str) or kind not in SCHEDULES:
        raise _invalid(f"unknown schedule {_show(kind)}{_suggest(kind, SCHEDULES)}; valid schedules: {kinds}", value)
    return value


_SCHEDULE_MODELS = tuple(
    create_model(
        f"{kind.capitalize()}Schedule",
        __base__=_Table,
        __cls_kwargs__={"title": f"schedule '{kind}'"},
        schedule=(Literal[kind], ...),
        **{name: (_Number, ...) for name in params},
    )
    for kind, params in SCHEDULES.items()
)
_Schedule = Annotated[
    typing.Union[_SCHEDULE_MODELS],  # noqa: UP007 - a union of a tuple of classes
    Field(discriminator="schedule"),
    BeforeValidator(_schedule_table),
    AfterValidator(BaseModel.model_dump),
]


_Edges = Annotated[
    tuple[Annotated[tuple[_Number, ...], Field(max_length=MAX_EXPLICIT_EDGES)], ...],
    _sized(OBS_DIM, f"{OBS_DIM} lists of edges"),
]

REPRESENTATION_PRESETS: dict[str, dict[str, Any]] = {
    "boxes162": {"edges": tuple(tuple(float(e) for e in dim) for dim in BOXES_162_EDGES)},
}
"""Named ``discretizer`` entries: ``"boxes162"`` is Barto, Sutton & Anderson's
(1983) 162 boxes (:data:`cartq_jax.discretize.BOXES_162_EDGES`)."""


def representation_preset(edges: Any) -> str | None:
    """The name in :data:`REPRESENTATION_PRESETS` whose edges are ``edges``, if any."""
    if edges is None:
        return None
    given = tuple(map(tuple, edges))
    return next((name for name, preset in REPRESENTATION_PRESETS.items() if preset["edges"] == given), None)


def _preset_entry(value: Any) -> Any:
    if isinstance(value, str):
        if value not in REPRESENTATION_PRESETS:
            names = ", ".join(REPRESENTATION_PRESETS)
            raise _invalid(
                f"unknown representation {_show(value)}{_suggest(value, REPRESENTATION_PRESETS)}; valid: {names}", value
            )
        return dict(REPRESENTATION_PRESETS[value])
    return value


def _increasing(edges: tuple[tuple[float, ...], ...] | None) -> tuple[tuple[float, ...], ...] | None:
    for d, dim in enumerate(edges or ()):
        for j in range(1, len(dim)):
            if not dim[j - 1] < dim[j]:
                raise _invalid(f"edges must be strictly increasing, got {_show(list(dim))}", dim, d)
    return edges


class _Discretizer(_Table):
    """One entry of the zipped ``discretizer`` axis (the state representation):
    ``linspace`` bins on bounds, tile coding of them (``tilings``), or explicit
    ``edges`` per dimension."""

    bins: _Bins | None = None
    bounds: _Bounds | None = None
    tilings: Annotated[_Int, Field(ge=1, le=MAX_TILINGS)] = 1
    edges: Annotated[_Edges | None, AfterValidator(_increasing)] = None

    @model_validator(mode="after")
    def _representation(self) -> _Discretizer:
        if self.edges is not None:
            if self.bins is not None or self.bounds is not None:
                raise _invalid("give either edges or bins and bounds, not both", None)
            if self.tilings != 1:
                raise _invalid("tilings needs bins and bounds (tile coding offsets linspace bins, not edges)", None)
        elif self.bins is None or self.bounds is None:
            missing = "bins" if self.bins is None else "bounds"
            raise _invalid(f"missing key '{missing}' (a representation is bins and bounds, or edges)", None)
        return self


def _discretizer_dict(entry: _Discretizer) -> dict[str, Any]:
    """A normalised representation: bins, bounds (None for edges), tilings, edges (None for bins)."""
    if entry.edges is not None:
        return {"bins": tuple(len(e) + 1 for e in entry.edges), "bounds": None, "tilings": 1, "edges": entry.edges}
    return {"bins": entry.bins, "bounds": entry.bounds, "tilings": entry.tilings, "edges": None}


def _name_of(what: str, names: tuple[str, ...]) -> typing.Callable[[Any], str]:
    """Accepts one of ``names``; anything else names the valid ones."""

    def check(value: Any) -> str:
        if not isinstance(value, str) or value not in names:
            raise _invalid(f"unknown {what} {_show(value)}{_suggest(value, names)}; valid: {', '.join(names)}", value)
        return value

    return check


_AXIS_TYPES: dict[str, Any] = {
    "alpha": _Schedule,
    "epsilon": _Schedule,
    "temperature": _Schedule,
    "algorithm": Annotated[str, BeforeValidator(_name_of("algorithm", ALGORITHMS))],
    "exploration": Annotated[str, BeforeValidator(_name_of("exploration", EXPLORATIONS))],
    "n_step": Annotated[_Int, Field(ge=1, le=MAX_N_STEP)],
    "tilings": Annotated[_Int, Field(ge=1, le=MAX_TILINGS)],
    "edges": Any,
    "bins": _Bins,
    "bounds": _Bounds,
    "discretizer": Annotated[_Discretizer, BeforeValidator(_preset_entry), AfterValidator(_discretizer_dict)],
}
"""Types of the grid values that are not plain numbers or flags."""


def _axis_type(name: str) -> Any:
    return _AXIS_TYPES.get(name) or {float: _Number, bool: _Flag, int: _Int}[_HINTS[name]]


def _distinct(key: str, table: str = "grid") -> AfterValidator:
    """A ``[grid]`` list's check (or ``[space]``'s ``choices``, ``key`` ending ``.choices``): not empty, no
    value twice; makes it a tuple."""

    def check(values: list[Any]) -> tuple[Any, ...]:
        if not values:
            raise _invalid("is empty; give at least one value", values)
        for j, value in enumerate(values):
            if value in values[:j]:
                same = f"{table}.{key}[{values.index(value)}]"
                raise _invalid(f"duplicate value {_show(value)} (same as {same})", value, j)
        return tuple(values)

    return AfterValidator(check)


# --------------------------------------------------------------------------- [run]


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """How each configuration of a sweep is run (the ``[run]`` table).

    A plain frozen dataclass (a nested tyro argument of the CLIs) whose field types carry pydantic
    constraints: ``parse_config`` and ``with_run_overrides`` validate it, constructing it does not.
    """

    __pydantic_config__ = ConfigDict(extra="forbid")

    seed: Annotated[_Int, Field(ge=0, le=2**32 - 1)] = 0
    """Master seed; every agent's key is derived from it (0 <= seed < 2**32)."""
    seeds: Annotated[_Int, Field(ge=1)] = 16
    """Seeds (independent agents) per configuration (>= 1)."""
    first_seed: Annotated[_Int, Field(ge=0, le=2**32 - 1)] = 0
    """Index of the first seed: the agents use seeds first_seed .. first_seed + seeds - 1 (held-out retraining
    starts after the tuning seeds, so the two never overlap)."""
    max_episodes: Annotated[_Int, Field(ge=1)] = _HPARAMS["max_episodes"].default
    """Episode budget per agent (>= 1); also sizes the per-episode record arrays."""
    total_steps: Annotated[_Int, Field(ge=1)] | None = _HPARAMS["total_steps"].default
    """Optional env-step budget per agent (>= 1); None means no step budget."""
    max_episode_steps: Annotated[_Int, Field(ge=1, le=MAX_EPISODE_STEPS)] = _ENV["max_steps_in_episode"].default
    """Episode truncation length in env steps (1 to 2**24)."""
    threshold: _Number = _HPARAMS["threshold"].default
    """Solved threshold on the rolling mean return over the last `window` episodes."""
    stop_on_threshold: _Flag = _HPARAMS["stop_on_threshold"].default
    """Stop an agent's training once it reaches the threshold."""
    window: Annotated[_Int, Field(ge=1)] = inspect.signature(Shapes).parameters["window"].default
    """Rolling-mean window in episodes (>= 1)."""
    eval_episodes: Annotated[_Int, Field(ge=0)] = 100
    """Greedy evaluation episodes per agent under the official CartPole-v1 rules (>= 0)."""
    chunk_steps: Annotated[_Int, Field(ge=1)] = 10000
    """Env steps per compiled chunk; progress and checkpoints happen between chunks (>= 1)."""
    checkpoint_seconds: Annotated[_Number, Field(ge=0)] = 30.0
    """Wall-clock seconds between checkpoints, written at the end of the first chunk past them (>= 0; 0: after
    every chunk). A killed run resumes from its last checkpoint."""
    save_q_tables: _Flag = False
    """Save every agent's final Q-table with the results (without it, only the best configuration's, by final
    IQM, for all its seeds)."""

    @model_validator(mode="before")
    @classmethod
    def _keys(cls, data: Any) -> Any:
        return _check_keys(cls, data)

    @model_validator(mode="after")
    def _seed_indices(self) -> RunConfig:
        if self.first_seed + self.seeds > 2**32:  # seed indices are folded into the keys as uint32
            limit = 2**32 - self.seeds
            raise _invalid(f"must be <= 2**32 - run.seeds ({limit}), got {self.first_seed}", self, "first_seed")
        return self


_RUN_FIELDS = tuple(f.name for f in dataclasses.fields(RunConfig))
_RUN = TypeAdapter(RunConfig)

# ------------------------------------------------------------------------ [search]

SEARCH_METHODS = ("grid", "halving", "optuna", "pbt", "race")
"""Values of ``[search] method``: ``"grid"`` trains every configuration in full; ``"halving"`` is
successive halving (Hyperband with ``brackets > 1``, ASHA with ``asynchronous``); ``"optuna"`` asks an
Optuna sampler for ``trials`` configurations of ``[space]``; ``"pbt"`` is population-based training of
``trials`` configurations of ``[space]``; ``"race"`` races the grid's configurations over seeds (F-Race)."""

RACE_TESTS = ("bootstrap", "friedman")
"""Values of ``[search] test``: when a race drops a configuration (:mod:`cartq_jax.sweep.race`)."""

SAMPLERS = ("tpe", "cmaes", "random", "qmc")
"""Values of ``[search] sampler``, Optuna's ``TPESampler``, ``CmaEsSampler``, ``RandomSampler`` and
``QMCSampler``."""

PRUNERS = ("none", "halving", "hyperband")
"""Values of ``[search] pruner``: none, Optuna's ``SuccessiveHalvingPruner`` or ``HyperbandPruner``, with
``min_episodes`` as their ``min_resource`` and ``reduction_factor`` as their ``reduction_factor``."""

RUNG_METRICS = _scheduler.RUNG_METRICS
"""Values of ``[search] rung_metric`` (:data:`cartq_jax.engine.scheduler.RUNG_METRICS`)."""

SEARCH_METRICS = ("iqm", "mean", "median")
"""Values of ``[search] metric``: the statistic over a configuration's tuning seeds."""

DEFAULT_HELDOUT_SEEDS = 32
"""Held-out seeds that retrain a halving, optuna or pbt search's best configuration when ``heldout_seeds``
is not set."""


@dataclasses.dataclass(frozen=True)
class SearchConfig:
    """How the grid is searched (the ``[search]`` table); the defaults train every configuration in full.

    Like :class:`RunConfig`, a plain frozen dataclass (a nested tyro argument of the CLIs) whose field
    types carry pydantic constraints: ``parse_config`` and ``with_search_overrides`` validate it,
    constructing it does not. ``min_episodes < run.max_episodes`` is checked for ``method = "halving"`` and
    for ``"optuna"`` with a pruner, ``interval < run.max_episodes`` for ``"pbt"``, and ``[space]`` against
    the method and ``[grid]``.
    """

    __pydantic_config__ = ConfigDict(extra="forbid")

    method: Annotated[str, BeforeValidator(_name_of("method", SEARCH_METHODS))] = "grid"
    """"grid": train every configuration for run.max_episodes; "halving": successive halving (Hyperband with
    brackets > 1, ASHA with asynchronous); "optuna": an Optuna study of [space]; "pbt": population-based
    training of [space]."""
    min_episodes: Annotated[_Int, Field(ge=1)] = 100
    """Episodes of the first rung r, after which the first configurations are dropped (>= 1; with halving,
    < run.max_episodes)."""
    reduction_factor: Annotated[_Int, Field(ge=2)] = 3
    """The reduction factor eta: each rung keeps the best 1/eta of its configurations and trains them eta times
    as long (>= 2)."""
    brackets: Annotated[_Int, Field(ge=1)] = 1
    """Hyperband brackets, each starting its configurations at a later rung (>= 1; 1 is successive halving)."""
    asynchronous: _Flag = False
    """ASHA semantics: promote a configuration as soon as it is in the best 1/eta of those that reached its rung,
    instead of waiting for the whole rung."""
    metric: Annotated[str, BeforeValidator(_name_of("metric", SEARCH_METRICS))] = "iqm"
    """Statistic over a configuration's tuning seeds of their scores at the rung: "iqm", "mean" or "median"."""
    heldout_seeds: Annotated[_Int, Field(ge=2)] | None = None
    """Seeds that retrain the best configuration after the search, after the tuning seeds (>= 2); None: 32 for
    halving, optuna and pbt, no retraining for grid (a value asks grid to retrain its best too)."""
    sampler: Annotated[str, BeforeValidator(_name_of("sampler", SAMPLERS))] = "tpe"
    """Optuna's sampler: "tpe" (TPESampler), "cmaes" (CmaEsSampler), "random" (RandomSampler) or "qmc"
    (QMCSampler)."""
    trials: Annotated[_Int, Field(ge=1)] = 64
    """optuna: the trials (configurations asked of the sampler); pbt: the population size (configurations, each
    trained on run.seeds seeds); race over a [space]: the new configurations of all its races (>= 1)."""
    pruner: Annotated[str, BeforeValidator(_name_of("pruner", PRUNERS))] = "none"
    """Optuna's pruner: "none", "halving" (SuccessiveHalvingPruner) or "hyperband" (HyperbandPruner), with
    min_episodes as min_resource and reduction_factor as reduction_factor (with a pruner, min_episodes <
    run.max_episodes)."""
    interval: Annotated[_Int, Field(ge=1)] = 100
    """pbt: episodes between exploit/explore steps (>= 1, < run.max_episodes)."""
    quantile: Annotated[_Number, Field(gt=0, le=0.5)] = 0.25
    """pbt: the fraction of the population in the bottom quantile (which copies) and in the top one (which is
    copied), Ray Tune's quantile_fraction (0 < quantile <= 0.5)."""
    resample_probability: Annotated[_Number, Field(ge=0, le=1)] = 0.25
    """pbt: the chance that explore resamples a hyperparameter from [space] instead of perturbing it (0 to 1;
    Ray Tune's default 0.25)."""
    agent_steps: Annotated[_Int, Field(ge=1)] | None = None
    """optuna: ask no new trial once the search has spent this many agent-steps (>= 1; None: trials alone bound
    it); the trials running then finish, so the search spends a little more."""
    min_seeds: Annotated[_Int, Field(ge=2)] | None = None
    """race: the seeds every configuration starts on (>= 2, <= max_seeds; None: 2)."""
    step_seeds: Annotated[_Int, Field(ge=1)] | None = None
    """race: the seeds added to the configurations still in the race after each stage (>= 1; None: 1)."""
    max_seeds: Annotated[_Int, Field(ge=2)] | None = None
    """race: the seeds at which the race ends (<= run.seeds; None: run.seeds)."""
    test: Annotated[str, BeforeValidator(_name_of("test", RACE_TESTS))] | None = None
    """race: "bootstrap" drops a configuration when the upper CI bound of its probability of improvement over
    the incumbent is below 0.5; "friedman" is F-Race's Friedman test with Conover's post-hoc (None: bootstrap)."""
    confidence: Annotated[_Number, Field(gt=0, lt=1)] | None = None
    """race: the confidence level of the test (0 < confidence < 1; None: 0.95)."""
    episode_rungs: _Flag | None = None
    """race: race in two dimensions, seeds and episodes, on the rungs of min_episodes and reduction_factor
    (min_episodes < run.max_episodes); None: false, every stage trains to run.max_episodes."""
    rung_metric: Annotated[str, BeforeValidator(_name_of("rung_metric", RUNG_METRICS))] = "auc"
    """A seed's score at a rung below its budget (halving, the optuna pruners, a race's episode rungs): "auc", the
    mean return of all its episodes so far, or "rolling", the mean of its last run.window; at run.max_episodes
    (or once it finished early) always the rolling mean."""

    @model_validator(mode="before")
    @classmethod
    def _keys(cls, data: Any) -> Any:
        return _check_keys(cls, data)


_SEARCH_FIELDS = tuple(f.name for f in dataclasses.fields(SearchConfig))
_SEARCH = TypeAdapter(SearchConfig)

RACE_DEFAULTS = {"min_seeds": 2, "step_seeds": 1, "test": "bootstrap", "confidence": 0.95, "episode_rungs": False}
"""What an unset race field means (``max_seeds``: ``run.seeds``)."""


def race_settings(run: RunConfig, search: SearchConfig) -> dict[str, Any]:
    """A race's settings with the unset ones resolved (:data:`RACE_DEFAULTS`)."""
    given = {name: getattr(search, name) for name in (*RACE_DEFAULTS, "max_seeds")}
    resolved = {name: default if given[name] is None else given[name] for name, default in RACE_DEFAULTS.items()}
    return {**resolved, "max_seeds": run.seeds if given["max_seeds"] is None else given["max_seeds"]}


def heldout_count(search: SearchConfig) -> int:
    """Held-out seeds that retrain the best configuration: ``heldout_seeds``, else
    :data:`DEFAULT_HELDOUT_SEEDS` for halving, optuna and pbt and 0 (no retraining) for grid."""
    if search.heldout_seeds is not None:
        return search.heldout_seeds
    return 0 if search.method == "grid" else DEFAULT_HELDOUT_SEEDS


_SPACE_METHODS = ("optuna", "pbt")
"""The methods that search ``[space]`` (and need it)."""


def _search_problem(
    run: RunConfig, search: SearchConfig, space: dict[str, Dimension], grid: dict[str, tuple[Any, ...]]
) -> tuple[str, str] | None:
    """What is wrong between ``[search]`` and ``[run]``, ``[space]`` or ``[grid]``, as ``(key, message)``:
    the dotted key whose line the message belongs to, and one line starting with it; None if nothing is."""
    method = search.method
    if space and method not in (*_SPACE_METHODS, "race"):
        return "space", f'[space] needs search.method = "optuna", "pbt" or "race", got {_show(method)}'
    if method in _SPACE_METHODS and not space:
        return "search.method", f"search.method = {_show(method)} needs a [space] table"
    if method != "race":
        for name in (*RACE_DEFAULTS, "max_seeds"):
            if getattr(search, name) is not None:
                advice = f'give it with search.method = "race", not {_show(method)}'
                return f"search.{name}", f"search.{name} is a race setting: {advice}"
    else:
        race = race_settings(run, search)
        if race["max_seeds"] > run.seeds:
            return "search.max_seeds", f"search.max_seeds must be <= run.seeds ({run.seeds}), got {race['max_seeds']}"
        if race["min_seeds"] > race["max_seeds"]:
            limit = race["max_seeds"]
            return "search.min_seeds", f"search.min_seeds must be <= max_seeds ({limit}), got {race['min_seeds']}"
        if space and race["episode_rungs"]:
            return (
                "search.episode_rungs",
                "search.episode_rungs must be false for a race over [space], which races over seeds alone",
            )
    pruned = method == "halving" or (method == "optuna" and search.pruner != "none")
    pruned = pruned or (method == "race" and bool(search.episode_rungs))
    if pruned and not search.min_episodes < run.max_episodes:
        limit = f"run.max_episodes ({run.max_episodes})"
        return "search.min_episodes", f"search.min_episodes must be < {limit}, got {search.min_episodes}"
    if method == "pbt" and not search.interval < run.max_episodes:
        return (
            "search.interval",
            f"search.interval must be < run.max_episodes ({run.max_episodes}), got {search.interval}",
        )
    for axis, values in grid.items() if space else ():
        if len(values) > 1 and axis not in space:  # [space] overrides its axes
            advice = f"with search.method = {_show(method)} give one, or search it in [space]"
            key = f"grid.{_grid_name(axis, values)}"
            return key, f"{key} has {len(values)} values; {advice}"
    return None


def _grid_name(axis: str, values: tuple[Any, ...]) -> str:
    """The ``[grid]`` key that gives ``axis`` its ``values``: ``bins`` or ``bounds`` for a discretizer that is
    their product (the one that varies), else the axis."""
    product = _product(values) if axis == "discretizer" else None
    return axis if product is None else "bins" if len(product[0]) > 1 else "bounds"


def search_changes(saved: SearchConfig, given: SearchConfig) -> str:
    """How ``given`` differs from ``saved``, e.g. ``"method: halving -> grid"``; empty when they search
    alike (an unset ``heldout_seeds`` equals its :func:`heldout_count`)."""
    changes = []
    for name in _SEARCH_FIELDS:
        before, after = getattr(saved, name), getattr(given, name)
        same = before == after or (name == "heldout_seeds" and heldout_count(saved) == heldout_count(given))
        if not same:
            changes.append(f"{name}: {_plain(before)} -> {_plain(after)}")
    return ", ".join(changes)


def _plain(value: Any) -> str:
    return value if isinstance(value, str) else _show(value)


# --------------------------------------------------------------------------- [grid]

PARAMS = (*(name for name in _HPARAMS if name != "env" and name not in _RUN_FIELDS), *ENV_PARAMS)
"""Keys of every dict returned by ``expand``, in this order (``make_hparams`` order, then ``EnvParams``)."""

_REPRESENTATION = ("bins", "bounds", "tilings", "edges")
"""The parameters the zipped ``discretizer`` axis sets together."""

AXES = tuple("discretizer" if p == "bins" else p for p in PARAMS if p not in _REPRESENTATION[1:])
"""Keys of ``SweepConfig.grid``, in canonical order (``expand``'s first varies slowest)."""

GRID_KEYS = tuple(
    key for p in PARAMS if p not in ("tilings", "edges") for key in ((p, "discretizer") if p == "bounds" else (p,))
)
"""Keys allowed in a file's ``[grid]`` table."""

_Grid = create_model(
    "Grid",
    __base__=_Table,
    **{key: (Annotated[list[_axis_type(key)], _distinct(key)] | None, None) for key in GRID_KEYS},
)


# -------------------------------------------------------------------------- [space]


@dataclasses.dataclass(frozen=True)
class Range:
    """A searched interval, ``{low = ..., high = ...}`` (optionally ``log = true``): a ``[space]`` number, a
    constant schedule's value, or a parameter of a :class:`ScheduleSpace`.

    Attributes:
        low: the lower end (< high; > 0 for ``log``); an int for an ``integer`` range.
        high: the upper end; an int for an ``integer`` range.
        log: sample on a log scale.
        integer: an integer parameter (``n_step``): Optuna's ``suggest_int``.
    """

    low: float
    high: float
    log: bool = False
    integer: bool = False


@dataclasses.dataclass(frozen=True)
class Choices:
    """A ``[space]`` key's ``{choices = [...]}``: values normalised like that axis' ``[grid]`` values
    (canonical schedule dicts, ``{"bins", "bounds", "tilings", "edges"}`` discretizer dicts, floats, ints,
    bools, strings)."""

    values: tuple[Any, ...]


@dataclasses.dataclass(frozen=True)
class ScheduleSpace:
    """A schedule key's ``{schedule = KIND, ...}`` whose parameters may be searched, e.g. ``{schedule =
    "log", minimum = {low = 0.05, high = 0.5}, divisor = 25}``.

    Attributes:
        schedule: a kind of ``cartq_jax.schedules.KIND_NAMES``.
        params: every parameter of that kind, in ``SCHEDULES[schedule]`` order, with a number (fixed) or a
            :class:`Range` (searched).
    """

    schedule: str
    params: tuple[tuple[str, float | Range], ...]


Dimension = Range | Choices | ScheduleSpace
"""What one ``[space]`` key searches (the values of ``SweepConfig.space``)."""

SPACE_KEYS = tuple(key for axis in AXES for key in (("bins", "discretizer") if axis == "discretizer" else (axis,)))
"""Keys allowed in a file's ``[space]`` table: the axes, and ``bins`` (bin lists on ``[grid]``'s one
``bounds``) beside ``discretizer``."""


class _Ends(_Table):
    """A range table's check: low < high, and low > 0 on a log scale."""

    @model_validator(mode="after")
    def _ordered(self) -> _Ends:
        low, high = self.low, self.high  # type: ignore[attr-defined]
        if not low < high:
            raise _invalid(f"low must be < high, got low {_show(low)}, high {_show(high)}", None)
        if self.log and not low > 0:  # type: ignore[attr-defined]
            raise _invalid(f"log = true needs low > 0, got {_show(low)}", None)
        return self


def _range_table(item: Any) -> type[BaseModel]:
    """``{low = ..., high = ...}`` (and ``log``), both ends of type ``item``."""
    return create_model("Range", __base__=_Ends, low=(item, ...), high=(item, ...), log=(_Flag, False))


_NUMBER = TypeAdapter(_Number)
_NUMBER_RANGE = _range_table(_Number)


def _schedule_param(value: Any) -> float | Range:
    """A schedule parameter in ``[space]``: a number (fixed) or ``{low = ..., high = ...}`` (searched)."""
    if isinstance(value, dict):
        ends = _NUMBER_RANGE.model_validate(value)
        return Range(ends.low, ends.high, ends.log)  # type: ignore[attr-defined]
    if not isinstance(value, int | float) or isinstance(value, bool):
        raise _invalid(f"expected a number or {{low = ..., high = ...}}, got {_show(value)}", value)
    return _NUMBER.validate_python(value)


_SCHEDULE_SPACES = {
    kind: create_model(
        f"{kind.capitalize()}ScheduleSpace",
        __base__=_Table,
        __cls_kwargs__={"title": f"schedule '{kind}'"},
        schedule=(str, ...),
        **{name: (Annotated[Any, BeforeValidator(_schedule_param)], ...) for name in params},
    )
    for kind, params in SCHEDULES.items()
}


def _schedule_space(value: dict[str, Any]) -> ScheduleSpace:
    """A schedule key's ``{schedule = KIND, ...}``: every parameter of the kind, a number or a range."""
    kind = value["schedule"]
    if not isinstance(kind, str) or kind not in SCHEDULES:
        kinds = ", ".join(SCHEDULES)
        raise _invalid(f"unknown schedule {_show(kind)}{_suggest(kind, SCHEDULES)}; valid schedules: {kinds}", value)
    table = _SCHEDULE_SPACES[kind].model_validate(value)
    return ScheduleSpace(kind, tuple((name, getattr(table, name)) for name in SCHEDULES[kind]))


def _dimension(key: str) -> BeforeValidator:
    """Reads ``[space]`` entry ``key``: ``{choices = [...]}`` (each a ``[grid]`` value of the axis), a range
    (numbers, integers, a constant schedule's value) or, for a schedule, ``{schedule = KIND, ...}``."""
    item = _Bins if key == "bins" else _axis_type(key)
    schedule = _AXIS_TYPES.get(key) is _Schedule
    hint = None if schedule or key in ("bins", "discretizer") else _HINTS[key]
    ends = _range_table(_Number if schedule else item) if schedule or hint in (float, int) else None
    choices = create_model(
        "Choices", __base__=_Table, choices=(Annotated[list[item], _distinct(f"{key}.choices", "space")], ...)
    )
    forms = ("{low = ..., high = ...}", "{schedule = ..., ...}") if schedule else ("{low = ..., high = ...}",)
    expected = " or ".join((", ".join(forms), "{choices = [...]}")) if ends else "{choices = [...]}"

    def parse(value: Any) -> Dimension:
        if isinstance(value, dict) and "choices" in value:
            return Choices(choices.model_validate(value).choices)  # type: ignore[attr-defined]
        if schedule and isinstance(value, dict) and "schedule" in value:
            return _schedule_space(value)
        if ends is None or not isinstance(value, dict):
            raise _invalid(f"expected {expected}, got {_show(value)}", value)
        table = ends.model_validate(value)
        return Range(table.low, table.high, table.log, integer=hint is int)  # type: ignore[attr-defined]

    return BeforeValidator(parse)


_Space = create_model(
    "Space",
    __base__=_Table,
    **{key: (Annotated[Any, _dimension(key)], None) for key in SPACE_KEYS},
)


def _space(table: BaseModel, grid: dict[str, tuple[Any, ...]]) -> tuple[dict[str, Dimension], str | None]:
    """``SweepConfig.space`` from the parsed table (``bins`` -> ``discretizer`` choices on the grid's one
    ``bounds``), and what is wrong with ``space.bins`` (one line), if anything."""
    given = {key: getattr(table, key) for key in SPACE_KEYS if getattr(table, key) is not None}
    if "bins" in given:
        bounds = list(dict.fromkeys(d["bounds"] for d in grid["discretizer"]))
        if len(bounds) != 1 or bounds[0] is None:
            got = "explicit edges" if bounds == [None] else f"{len(bounds)} bounds"
            advice = "give space.discretizer = {choices = [{bins = [...], bounds = [...]}, ...]} instead"
            return {}, f"space.bins needs one grid.bounds to put the bins on, got {got}; {advice}"
        entries = ({"bins": b, "bounds": bounds[0], "tilings": 1, "edges": None} for b in given.pop("bins").values)
        given["discretizer"] = Choices(tuple(entries))
    return {axis: given[axis] for axis in AXES if axis in given}, None


class _File(BaseModel):
    run: RunConfig = Field(default_factory=RunConfig)
    grid: _Grid = Field(default_factory=_Grid)  # type: ignore[valid-type]
    search: SearchConfig = Field(default_factory=SearchConfig)
    space: _Space = Field(default_factory=_Space)  # type: ignore[valid-type]


def _library_default(name: str) -> Any:
    """``EnvParams``' or ``make_hparams``' default for grid key ``name`` (normalised below)."""
    default = _ENV[name].default if name in ENV_PARAMS else _HPARAMS[name].default
    if (
        default is None and _AXIS_TYPES.get(name) is _Schedule
    ):  # make_hparams fills it in (epsilon): read it off a default agent, at full precision
        with jax.enable_x64(True):
            schedule = getattr(make_hparams(), name)
        kind = schedules.KIND_NAMES[int(schedule.kind)]
        default = {"schedule": kind, **dict(zip(SCHEDULES[kind], schedule.p.tolist(), strict=False))}
    return default


_defaults = _Grid.model_validate({name: [_library_default(name)] for name in PARAMS if name in GRID_KEYS})
GRID_DEFAULTS: dict[str, Any] = {
    name: getattr(_defaults, name)[0] if name in GRID_KEYS else _library_default(name) for name in PARAMS
}
"""Default (normalised) value of every parameter missing from ``[grid]``."""
del _defaults

_SCHEDULE_AXES = tuple(name for name in PARAMS if _AXIS_TYPES.get(name) is _Schedule)


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """A parsed, validated sweep: run settings plus the grid of hyperparameters.

    Attributes:
        run: how each configuration is run.
        grid: every axis of ``AXES`` (in that order) -> tuple of normalised choices.
            ``grid["discretizer"]`` holds ``{"bins": ..., "bounds": ...}`` dicts.
        varied: names from ``PARAMS`` that take more than one value across the
            grid, in ``PARAMS`` order (``bins``/``bounds`` rather than
            ``discretizer``); use them to label configurations.
        search: how the grid is searched (the ``[search]`` table).
        space: what ``search.method = "optuna"`` or ``"pbt"`` searches (the
            ``[space]`` table): axes of ``AXES`` (in that order, ``discretizer``
            for ``bins``) -> :class:`Range`, :class:`Choices` or
            :class:`ScheduleSpace`, drawn over the grid's single values; empty
            without ``[space]``.
        source: where the config came from (file path or ``"<string>"``); not
            compared by ``==``.
        lines: the line of every table and key of the file, by dotted path
            (:func:`_key_lines`, empty for a config not parsed from text): error
            messages name ``source:line`` from it; not compared by ``==``.
    """

    run: RunConfig
    grid: dict[str, tuple[Any, ...]]
    varied: tuple[str, ...]
    search: SearchConfig = SearchConfig()
    space: dict[str, Dimension] = dataclasses.field(default_factory=dict)
    source: str = dataclasses.field(default="<string>", compare=False)
    lines: dict[str, int] = dataclasses.field(default_factory=dict, compare=False, repr=False)

    @property
    def num_configs(self) -> int:
        """Number of configurations (size of the cartesian product)."""
        return math.prod(len(v) for v in self.grid.values())

    @property
    def num_agents(self) -> int:
        """Number of agents trained: configurations times seeds."""
        return self.num_configs * self.run.seeds


def grid_entry(config: SweepConfig, field: str, values: dict[str, Any]) -> str | None:
    """The grid entry, e.g. ``"grid.gamma[1]"``, that gives configuration ``values`` (one dict of
    ``expand(config)``) its ``field``: a grid axis or a dotted field of :func:`cartq_jax.hparams.validate`'s
    errors (``"alpha.step"``, ``"env.length"``; ``"bins"`` and ``"bounds"`` are the ``discretizer``'s).
    None for a field that is no grid axis (a ``[run]`` setting such as ``max_episodes``)."""
    parts = field.split(".")
    axis = parts[1] if parts[0] == "env" and len(parts) > 1 else parts[0]
    if axis in (*_REPRESENTATION, "discretizer"):
        axis, value = "discretizer", {key: values[key] for key in _REPRESENTATION}
    elif axis in config.grid:
        value = values[axis]
    else:
        return None
    choices = config.grid[axis]
    return f"grid.{axis}[{choices.index(value)}]" if value in choices else f"grid.{axis}"


def place(config: SweepConfig, entry: str | None) -> str:
    """``source:line`` of a grid entry such as ``"grid.gamma[1]"`` (or a
    ``[space]`` key such as ``"space.gamma"``) in the file the config came
    from (:attr:`SweepConfig.lines`), or just ``source`` where the line is unknown."""
    line = None if entry is None else _line(config.lines, entry.split("[", 1)[0])
    return f"{config.source}:{line}" if line else config.source


def _located(config: SweepConfig, key: str, message: str) -> str:
    """``message`` prefixed by the ``source:line`` of ``key``, or of its table where the key is not in the file."""
    line = _line(config.lines, key) or _line(config.lines, key.split(".")[0])
    return f"{config.source}:{line}: {message}" if line else f"{config.source}: {message}"


# ------------------------------------------------------------------------ parsing

_EXPECTED = {
    "int_type": "expected an integer",
    "bool_type": "expected true or false",
    "float_type": "expected a number",
    "finite_number": "expected a finite number",
    "list_type": "expected a list of values",
    "model_type": "expected a table",
    "greater_than": "must be > {gt}",
    "greater_than_equal": "must be >= {ge}",
    "less_than_equal": "must be <= {le}",
    "less_than": "must be < {lt}",
}
"""What messages say for pydantic's error types; ours (made by ``_invalid``) carry their own text."""
_KEY_ERRORS = ("unknown_key", "missing_key")


def _describe(exc: ValidationError, *prefix: str) -> tuple[tuple[str | int, ...], str]:
    """The first error of ``exc``: its place, and one line naming the field, allowed values and value."""
    error = exc.errors(include_url=False)[0]
    raw = (*prefix, *error["loc"])
    # Without the discriminated union's tags: grid.alpha[0].value, not grid.alpha[0].constant.value.
    loc = tuple(p for i, p in enumerate(raw) if not (i and isinstance(raw[i - 1], int) and p in SCHEDULES))
    if error["type"] in (*_KEY_ERRORS, "invalid"):
        text = error["msg"]
    else:
        template = _EXPECTED.get(error["type"])
        ctx = {k: f"{v:g}" if isinstance(v, float) else v for k, v in error.get("ctx", {}).items()}
        text = f"{template.format(**ctx) if template else error['msg']}, got {_show(error['input'])}"
    place = loc[:-1] if error["type"] in _KEY_ERRORS else loc  # a key error is its table's
    where = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in place).lstrip(".")
    if len(place) == 1 and error["type"] in _KEY_ERRORS:
        return loc, f"[{where}] {text}"
    return loc, where + (" " if text.startswith(("is ", "must ")) else ": ") + text


_HEADER_RE = re.compile(r"""^\s*\[\[?\s*([A-Za-z0-9_"'][A-Za-z0-9_.\-"' ]*?)\s*\]\]?\s*(#.*)?$""")
_KEY_RE = re.compile(r"""^\s*([A-Za-z0-9_"'][A-Za-z0-9_.\-"' ]*?)\s*=""")
_SYNTAX_RE = re.compile(r"^(.*?)\s*\(at line (\d+), column (\d+)\)\s*$")


def _dotted(text: str) -> str:
    return ".".join(part.strip().strip("\"'").strip() for part in text.split("."))


def _key_lines(text: str) -> dict[str, int]:
    """The line (1-based) of every table header and key of TOML ``text``, by dotted path
    (``"grid"``, ``"grid.gamma"``, ``"space.alpha.low"``), the first where one repeats,
    in file order: computed once when a file is parsed (:attr:`SweepConfig.lines`).

    A scan of the lines, not a TOML parser: it finds what ordinary files hold
    (headers and ``key = value`` lines), not keys inside inline tables or arrays.
    """
    lines: dict[str, int] = {}
    header = ""
    for lineno, line in enumerate(text.splitlines(), 1):
        match = _HEADER_RE.match(line)
        if match:
            header = _dotted(match.group(1))
            lines.setdefault(header, lineno)
            continue
        match = _KEY_RE.match(line)
        if match:
            key = _dotted(match.group(1))
            lines.setdefault(f"{header}.{key}" if header else key, lineno)
    return lines


_LINE_ALIASES = {
    "grid.discretizer": ("grid.bins", "grid.bounds"),
    "grid.bins": ("grid.discretizer", "grid.bounds"),
    "grid.bounds": ("grid.discretizer", "grid.bins"),
    "space.bins": ("space.discretizer",),
    "space.discretizer": ("space.bins",),
}
"""Keys that give the same axis: where one is not in the file, the line of another is the place."""


def _line(lines: dict[str, int], key: str) -> int | None:
    """The line of dotted ``key`` (or the first key under it, or of an alias) in :func:`_key_lines`' map."""
    for target in (key, *_LINE_ALIASES.get(key, ())):
        for path, line in lines.items():
            if path == target or path.startswith(target + "."):
                return line
    return None


def _load_toml(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        message = str(exc).replace("\n", " ")
        match = _SYNTAX_RE.match(message)
        if match:
            what, line, col = match.groups()
            raise ConfigError(f"{source}:{line}:{col}: TOML syntax error: {what}") from None
        if message.endswith("(at end of document)"):
            lines = text.splitlines() or [""]
            raise ConfigError(f"{source}:{len(lines)}:{len(lines[-1]) + 1}: TOML syntax error: {message}") from None
        raise ConfigError(f"{source}: TOML syntax error: {message}") from None


def _accepts(key: str, value: Any) -> bool:
    try:
        _Grid.model_validate({key: value})
    except ValidationError:
        return False
    return True


def parse_config(text: str, source: str = "<string>", *, check_search: bool = True) -> SweepConfig:
    """Parses TOML sweep-configuration text.

    Args:
        text: the TOML text.
        source: the file name used in error messages and kept as
            ``SweepConfig.source``.
        check_search: check ``[search]`` against ``[run]``, ``[space]`` and
            ``[grid]`` (``min_episodes < max_episodes`` for halving, a ``[space]``
            for optuna and pbt, ...); False leaves that to :func:`with_overrides`,
            for a caller (the CLI) that applies overrides first.

    Returns:
        The validated config, every default filled in.

    Raises:
        ConfigError: with a one-line message naming ``source`` and the place.
    """
    data = _load_toml(text, source)
    lines = _key_lines(text)

    def error(message: str, target: str) -> ConfigError:
        line = _line(lines, target)
        return ConfigError((f"{source}:{line}: {message}" if line else f"{source}: {message}").replace("\n", " "))

    sections = ("run", "grid", "search", "space")
    tables = (("grid", GRID_KEYS), ("search", _SEARCH_FIELDS), ("run", _RUN_FIELDS))
    owners = {key: table for table, keys in tables for key in keys}  # where a stray top-level key belongs
    for key, value in data.items():
        if key not in sections:
            kind = "section" if isinstance(value, dict) else "top-level key"
            hint = _suggest(key, sections)
            if not hint and kind == "top-level key" and key in owners:
                hint = f" (put it under [{owners[key]}])"
            elif not hint and kind == "section" and key in SPACE_KEYS:  # e.g. gamma = {low = 0.9, high = 1}
                hint = " (put it under [space])"
            valid = ", ".join(f"[{name}]" for name in sections)
            raise error(f"unknown {kind} '{key}'{hint}; valid sections: {valid}", key)
        if not isinstance(value, dict):
            raise error(f"{key} must be a table [{key}], got {_show(value)}", key)
    grid = data.get("grid", {})
    for key in ("bins", "bounds"):
        if key in grid and "discretizer" in grid:
            advice = "give bins and bounds inside each discretizer entry"
            raise error(f"grid.{key} cannot be combined with grid.discretizer; {advice}", f"grid.{key}")
    if "bins" in data.get("space", {}) and "discretizer" in data["space"]:
        advice = "give bins and bounds inside each discretizer choice"
        raise error(f"space.bins cannot be combined with space.discretizer; {advice}", "space.bins")
    try:
        parsed = _File.model_validate(data)
    except ValidationError as exc:
        loc, message = _describe(exc)
        if loc[0] == "grid" and 2 <= len(loc) <= 3 and loc[1] in GRID_KEYS and _accepts(loc[1], [grid[loc[1]]]):
            message += f" (write {loc[1]} = [{_show(grid[loc[1]])}] for a single value)"
        raise error(message, ".".join(map(str, loc[:2]))) from None
    choices = {key: values for key, values in parsed.grid if values is not None}
    config = _build(parsed.run, choices, source, parsed.search)
    space, problem = _space(parsed.space, config.grid)
    if problem:
        raise error(problem, "space.bins")
    config = dataclasses.replace(config, space=space, lines=lines)
    problem = _search_problem(config.run, config.search, space, config.grid) if check_search else None
    if problem:
        raise ConfigError(_located(config, *problem))
    return config


def _build(
    run: RunConfig, choices: dict[str, tuple[Any, ...]], source: str, search: SearchConfig = SearchConfig()
) -> SweepConfig:
    """Assembles a SweepConfig from normalised choices (missing keys -> defaults)."""
    if "discretizer" not in choices:
        bins = choices.get("bins", (GRID_DEFAULTS["bins"],))
        bounds = choices.get("bounds", (GRID_DEFAULTS["bounds"],))
        choices["discretizer"] = tuple(
            {"bins": b, "bounds": d, "tilings": 1, "edges": None} for b, d in itertools.product(bins, bounds)
        )
    grid = {axis: choices.get(axis, (GRID_DEFAULTS.get(axis),)) for axis in AXES}
    discretizers = grid["discretizer"]
    counts = {
        **{axis: len(values) for axis, values in grid.items()},
        **{key: len({d[key] for d in discretizers}) for key in _REPRESENTATION},
    }
    varied = tuple(p for p in PARAMS if counts[p] > 1)
    return SweepConfig(run=run, grid=grid, varied=varied, search=search, source=source)


def load_config(path: str | Path, *, check_search: bool = True) -> SweepConfig:
    """Reads and parses a TOML sweep-configuration file.

    Args:
        path: the file; its name (as given) appears in error messages.
        check_search: as for :func:`parse_config`.

    Raises:
        ConfigError: if the file cannot be read or is not a valid configuration.
    """
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise ConfigError(f"{source}: cannot read config file: {reason}") from None
    return parse_config(text, source, check_search=check_search)


def with_overrides(
    config: SweepConfig, *, run: dict[str, Any] | None = None, search: dict[str, Any] | None = None
) -> SweepConfig:
    """Returns ``config`` with some ``[run]`` and ``[search]`` fields replaced (e.g. from the CLI).

    Pass only the fields to change; they are checked like the file's values, and
    then ``[search]`` against ``[run]``, ``[space]`` and ``[grid]`` (with both sets
    of overrides applied).

    Raises:
        ConfigError: for an unknown field or an invalid value, with a message
            starting ``override:``; for a ``[search]`` that does not fit the rest,
            starting ``override:`` when the overrides made the problem and with the
            file and line when the file's own values have it.
    """
    tables = {}
    for table, adapter, given, fields in (("run", _RUN, config.run, run), ("search", _SEARCH, config.search, search)):
        try:
            tables[table] = adapter.validate_python({**dataclasses.asdict(given), **(fields or {})})
        except ValidationError as exc:
            raise ConfigError(f"override: {_describe(exc, table)[1]}".replace("\n", " ")) from None
    new_run, new_search = tables["run"], tables["search"]
    problem = _search_problem(new_run, new_search, config.space, config.grid)
    if problem:
        if problem != _search_problem(config.run, config.search, config.space, config.grid):
            raise ConfigError(f"override: {problem[1]}")
        raise ConfigError(_located(config, *problem))
    return dataclasses.replace(config, run=new_run, search=new_search)


def with_run_overrides(config: SweepConfig, **fields: Any) -> SweepConfig:
    """Returns ``config`` with some ``[run]`` fields replaced (e.g. from the CLI).

    Pass only the fields to change; they are checked like the file's values
    (``total_steps=None`` removes the step budget), and ``[search]`` against them.

    Raises:
        ConfigError: for an unknown field or an invalid value, with a message
            starting ``override:``.
    """
    return with_overrides(config, run=fields)


def with_search_overrides(config: SweepConfig, **fields: Any) -> SweepConfig:
    """Returns ``config`` with some ``[search]`` fields replaced, checked like
    the file's values and against ``[run]`` (``heldout_seeds=None`` unsets it).

    Raises:
        ConfigError: for an unknown field or an invalid value, with a message
            starting ``override:``.
    """
    return with_overrides(config, search=fields)


# ---------------------------------------------------------------------- expanding


def expand(config: SweepConfig) -> list[dict[str, Any]]:
    """The cartesian product of the grid, one dict per configuration.

    The first axis of ``AXES`` varies slowest. Each dict maps every name of
    ``PARAMS`` (in that order) to a normalised value: schedules as canonical dicts
    (fresh copies), ``bins`` as a tuple of 4 ints, ``bounds`` as 4 ``(low, high)``
    float tuples, numbers as floats, flags as bools.
    """
    return [
        _configuration(dict(zip(config.grid, combo, strict=True))) for combo in itertools.product(*config.grid.values())
    ]


def _configuration(values: dict[str, Any]) -> dict[str, Any]:
    """One configuration dict (as :func:`expand`'s) from one value per axis of ``AXES``."""
    params: dict[str, Any] = {}
    for axis, value in values.items():
        params.update(value if axis == "discretizer" else {axis: dict(value) if isinstance(value, dict) else value})
    return {name: params[name] for name in PARAMS}


def space_params(config: SweepConfig) -> dict[str, Range | Choices]:
    """What a sampler draws, under the names :func:`space_values` takes: each :class:`Range` and
    :class:`Choices` of ``config.space`` under its key, and the searched parameters of a
    :class:`ScheduleSpace` as ``"alpha.minimum"`` (its fixed ones are not drawn)."""
    params: dict[str, Range | Choices] = {}
    for key, dimension in config.space.items():
        if isinstance(dimension, ScheduleSpace):
            params.update({f"{key}.{name}": p for name, p in dimension.params if isinstance(p, Range)})
        else:
            params[key] = dimension
    return params


def space_values(config: SweepConfig, sample: dict[str, Any]) -> dict[str, Any]:
    """One configuration dict, like an element of :func:`expand`'s: the grid's values (the first of an axis
    with several, which a checked optuna or pbt config does not have) with ``sample`` drawn over them.

    Args:
        config: the sweep.
        sample: a value for every name of :func:`space_params`: a number for a :class:`Range` (an int for an
            ``integer`` one; a constant schedule on a schedule key), the chosen normalised value itself for a
            :class:`Choices`, a number for a :class:`ScheduleSpace`'s ``"alpha.minimum"``.

    Raises:
        KeyError: for a name of :func:`space_params` missing from ``sample``, or a name in it that is none.
    """
    unknown = [name for name in sample if name not in space_params(config)]
    if unknown:
        raise KeyError(f"not [space] parameters: {', '.join(map(str, unknown))}")
    values = {axis: choices[0] for axis, choices in config.grid.items()}
    for key, dimension in config.space.items():
        if isinstance(dimension, ScheduleSpace):
            params = {n: float(sample[f"{key}.{n}"]) if isinstance(p, Range) else p for n, p in dimension.params}
            values[key] = {"schedule": dimension.schedule, **params}
        elif isinstance(dimension, Range):
            value = int(sample[key]) if dimension.integer else float(sample[key])
            values[key] = {"schedule": "constant", "value": value} if key in _SCHEDULE_AXES else value
        else:
            values[key] = sample[key]
    return _configuration(values)


def _corner(params: dict[str, Range | Choices], high: bool) -> dict[str, Any]:
    """The sample at every low end and first choice, or (``high``) every high end and last choice."""
    index = -1 if high else 0
    return {n: d.values[index] if isinstance(d, Choices) else (d.high if high else d.low) for n, d in params.items()}


def space_probes(config: SweepConfig) -> list[dict[str, Any]]:
    """Configuration dicts (as :func:`expand`'s, distinct) that hold every choice and both ends of every range
    of ``config.space``: first the all-low corner (every range at its low end, every choice list at its first),
    then each other choice and high end alone over it, then the all-high corner (high ends, last choices). They
    validate a space and size its compiled program (the largest table, every algorithm and feature)."""
    params = space_params(config)
    low = _corner(params, high=False)
    samples = [low]
    for name, dimension in params.items():
        others = dimension.values[1:] if isinstance(dimension, Choices) else (dimension.high,)
        samples += [{**low, name: value} for value in others]
    samples.append(_corner(params, high=True))
    probes: list[dict[str, Any]] = []
    for sample in samples:
        probe = space_values(config, sample)
        if probe not in probes:
            probes.append(probe)
    return probes


def space_entry(config: SweepConfig, field: str, values: dict[str, Any]) -> str | None:
    """The ``[space]`` key, e.g. ``"space.gamma"``, that gives configuration ``values`` (one of
    :func:`space_probes`) its invalid ``field`` (a dotted field of :func:`cartq_jax.hparams.validate`'s errors,
    as for :func:`grid_entry`): the field's own key when ``[space]`` searches it, else the first key whose value
    in ``values`` is not the all-low corner's; None if neither (the grid's values are at fault)."""
    parts = field.split(".")
    axis = parts[1] if parts[0] == "env" and len(parts) > 1 else parts[0]
    axis = "discretizer" if axis in _REPRESENTATION else axis
    if axis not in config.space:
        low = space_values(config, _corner(space_params(config), high=False))
        fields = {key: _REPRESENTATION if key == "discretizer" else (key,) for key in config.space}
        axis = next((key for key in config.space if any(values[f] != low[f] for f in fields[key])), None)
    return None if axis is None else f"space.{_space_key(config, axis)}"


# --------------------------------------------------------------------- emitting


def _toml_value(value: Any, strict: bool = True) -> str:
    """A value as inline TOML: ints, finite floats, bools, strings, lists, tables."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value) and strict:
            raise ValueError(f"cannot write non-finite float {value!r} as TOML")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v, strict) for v in value) + "]"
    if isinstance(value, dict):
        items = ", ".join(f"{_toml_key(k)} = {_toml_value(v, strict)}" for k, v in value.items())
        return "{" + items + "}"
    if value is None and not strict:
        return "None"
    raise TypeError(f"cannot write {type(value).__name__} as TOML: {value!r}")


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key)


def _toml_choices(key: str, values: Iterable[Any], width: int = 88) -> str:
    items = [_toml_value(v) for v in values]
    line = f"{key} = [{', '.join(items)}]"
    if len(line) <= width:
        return line
    return f"{key} = [\n" + "".join(f"    {item},\n" for item in items) + "]"


def to_toml(config: SweepConfig) -> str:
    """The resolved config as TOML text: every ``[run]`` field, every ``[search]``
    field unless all are defaults (then no ``[search]`` table), and every grid axis.

    ``parse_config(to_toml(config)) == config``. Constant schedules are written as
    bare numbers; the discretizer as ``bins``/``bounds`` lists when it is their
    cartesian product, else as a ``discretizer`` list.
    """
    source = config.source.replace("\n", " ")
    lines = [
        f"# Resolved sweep configuration, from {source}.",
        f"# configurations: {config.num_configs}, seeds: {config.run.seeds}, "
        f"agents: {config.num_agents}; varied: {', '.join(config.varied) or 'nothing'}.",
        "",
        "[run]",
    ]
    for name in _RUN_FIELDS:
        value = getattr(config.run, name)
        lines.append(f"# {name} is not set (no limit)" if value is None else f"{name} = {_toml_value(value)}")
    if config.search != SearchConfig():
        lines += ["", "[search]"]
        for name in _SEARCH_FIELDS:
            value = getattr(config.search, name)
            lines.append(_unset_search(config, name) if value is None else f"{name} = {_toml_value(value)}")
    lines += ["", "[grid]"]
    for axis, values in config.grid.items():
        product = _product(values) if axis == "discretizer" else None
        if axis in _SCHEDULE_AXES:
            lines.append(_toml_choices(axis, _schedule_entries(values)))
        elif product:
            lines.append(_toml_choices("bins", product[0]))
            lines.append(_toml_choices("bounds", product[1]))
        elif axis == "discretizer":
            lines.append(_toml_choices(axis, _discretizer_entries(values), width=0))
        else:
            lines.append(_toml_choices(axis, values))
    if config.space:
        lines += ["", "[space]"]
        for axis, dimension in config.space.items():
            key = _space_key(config, axis)
            lines.append(f"{key} = {_toml_value(_space_table(axis, key, dimension))}")
    return "\n".join(lines) + "\n"


def _unset_search(config: SweepConfig, name: str) -> str:
    """The comment ``to_toml`` writes for an unset ``[search]`` field: what it means."""
    if name == "heldout_seeds":
        return f"# heldout_seeds is not set ({heldout_count(config.search)} held-out seeds)"
    if name == "agent_steps":
        return "# agent_steps is not set (no budget)"
    meaning = config.run.seeds if name == "max_seeds" else RACE_DEFAULTS[name]
    if config.search.method != "race":
        return f"# {name} is not set (a race setting)"
    return f"# {name} is not set ({_show(meaning)})"


def _product(values: Iterable[dict[str, Any]]) -> tuple[list[Any], list[Any]] | None:
    """The distinct bins and bounds of discretizer choices ``values``, if ``values`` are their cartesian
    product (in order, plain bins: the ``[grid]`` file's ``bins`` and ``bounds`` lists)."""
    values = list(values)
    bins = list(dict.fromkeys(d["bins"] for d in values))
    bounds = list(dict.fromkeys(d["bounds"] for d in values))
    product = [{"bins": b, "bounds": d, "tilings": 1, "edges": None} for b, d in itertools.product(bins, bounds)]
    return (bins, bounds) if values == product else None


def _schedule_entries(values: Iterable[dict[str, Any]]) -> list[Any]:
    """Schedule choices as written: constants as bare numbers."""
    return [v["value"] if v["schedule"] == "constant" else v for v in values]


def _discretizer_entries(values: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """Discretizer choices as written: ``{edges = ...}`` or ``{bins = ..., bounds = ...}`` (and ``tilings``)."""
    return [
        {"edges": d["edges"]}
        if d["edges"] is not None
        else {"bins": d["bins"], "bounds": d["bounds"], **({"tilings": d["tilings"]} if d["tilings"] != 1 else {})}
        for d in values
    ]


def _space_key(config: SweepConfig, axis: str) -> str:
    """The ``[space]`` key of ``config.space[axis]``: ``bins`` for discretizer choices that are plain bins on
    the grid's one ``bounds`` (what a ``bins`` entry reads as), else the axis."""
    dimension = config.space.get(axis)
    if axis != "discretizer" or not isinstance(dimension, Choices):
        return axis
    bounds = list(dict.fromkeys(d["bounds"] for d in config.grid["discretizer"]))
    plain = [{"bins": d["bins"], "bounds": bounds[0], "tilings": 1, "edges": None} for d in dimension.values]
    return "bins" if len(bounds) == 1 and bounds[0] is not None and list(dimension.values) == plain else axis


def _range_entry(ends: Range) -> dict[str, Any]:
    """A :class:`Range` as written: ``{low = ..., high = ...}``, ``log = true`` only when set."""
    cast = int if ends.integer else float
    return {"low": cast(ends.low), "high": cast(ends.high), **({"log": True} if ends.log else {})}


def _space_table(axis: str, key: str, dimension: Dimension) -> dict[str, Any]:
    """``config.space[axis]`` as its ``[space]`` entry ``key`` (a TOML inline table)."""
    if isinstance(dimension, Range):
        return _range_entry(dimension)
    if isinstance(dimension, ScheduleSpace):
        params = {name: _range_entry(p) if isinstance(p, Range) else p for name, p in dimension.params}
        return {"schedule": dimension.schedule, **params}
    if key == "bins":
        return {"choices": [d["bins"] for d in dimension.values]}
    if axis == "discretizer":
        return {"choices": _discretizer_entries(dimension.values)}
    return {"choices": _schedule_entries(dimension.values) if axis in _SCHEDULE_AXES else list(dimension.values)}
