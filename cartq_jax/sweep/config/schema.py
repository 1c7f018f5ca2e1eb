"""The sweep file's tables: ``[run]`` (:class:`RunConfig`), ``[search]`` (:class:`SearchConfig`) and
``[grid]``, whose keys and defaults are the library's (:func:`cartq_jax.hparams.make_hparams`,
:class:`cartq_jax.env.EnvParams`); and :class:`SweepConfig`, what a parsed file is.
"""

from __future__ import annotations

import dataclasses
import inspect
import itertools
import math
import typing
from collections.abc import Iterable
from typing import Annotated, Any

import jax
from pydantic import BeforeValidator, ConfigDict, Field, TypeAdapter, create_model, model_validator

from cartq_jax import schedules
from cartq_jax.engine import scheduler as _scheduler
from cartq_jax.hparams import Shapes, make_hparams
from cartq_jax.sweep.config.values import (
    _AXIS_TYPES,
    _ENV,
    _HPARAMS,
    ENV_PARAMS,
    SCHEDULES,
    _axis_type,
    _check_keys,
    _distinct,
    _Flag,
    _Int,
    _invalid,
    _limited,
    _name_of,
    _Number,
    _Schedule,
    _Table,
)

if typing.TYPE_CHECKING:
    from cartq_jax.sweep.config.space import Dimension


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
    max_episodes: Annotated[_Int, _limited("max_episodes")] = _HPARAMS["max_episodes"].default
    """Episode budget per agent (>= 1); also sizes the per-episode record arrays."""
    total_steps: Annotated[_Int, _limited("total_steps")] | None = _HPARAMS["total_steps"].default
    """Optional env-step budget per agent (>= 1); None means no step budget."""
    max_episode_steps: Annotated[_Int, _limited("env.max_steps_in_episode")] = _ENV["max_steps_in_episode"].default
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
            (:func:`.text._key_lines`, empty for a config not parsed from text): error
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


def _configuration(values: dict[str, Any]) -> dict[str, Any]:
    """One configuration dict (as :func:`expand`'s) from one value per axis of ``AXES``."""
    params: dict[str, Any] = {}
    for axis, value in values.items():
        params.update(value if axis == "discretizer" else {axis: dict(value) if isinstance(value, dict) else value})
    return {name: params[name] for name in PARAMS}


def _product(values: Iterable[dict[str, Any]]) -> tuple[list[Any], list[Any]] | None:
    """The distinct bins and bounds of discretizer choices ``values``, if ``values`` are their cartesian
    product (in order, plain bins: the ``[grid]`` file's ``bins`` and ``bounds`` lists)."""
    values = list(values)
    bins = list(dict.fromkeys(d["bins"] for d in values))
    bounds = list(dict.fromkeys(d["bounds"] for d in values))
    product = [{"bins": b, "bounds": d, "tilings": 1, "edges": None} for b, d in itertools.product(bins, bounds)]
    return (bins, bounds) if values == product else None
