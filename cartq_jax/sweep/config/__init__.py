"""Sweep grid files: parse, validate, expand and re-emit TOML sweep configurations.

The package is split by job: :mod:`.text` (TOML text in and out, key lines), :mod:`.values` (what a
value may be), :mod:`.schema` (the tables and :class:`SweepConfig`), :mod:`.space` (``[space]``),
:mod:`.parse` (reading, checks, overrides, expansion) and :mod:`.emit` (:func:`to_toml`). Everything
public is imported from here.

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

from cartq_jax.sweep.config.emit import to_toml
from cartq_jax.sweep.config.parse import (
    RESUME_RUN_SETTINGS,
    expand,
    grid_entry,
    load_config,
    parse_config,
    place,
    run_changes,
    search_changes,
    with_overrides,
    with_run_overrides,
    with_search_overrides,
)
from cartq_jax.sweep.config.schema import (
    AXES,
    DEFAULT_HELDOUT_SEEDS,
    GRID_DEFAULTS,
    GRID_KEYS,
    PARAMS,
    PRUNERS,
    RACE_DEFAULTS,
    RACE_TESTS,
    RUNG_METRICS,
    SAMPLERS,
    SEARCH_METHODS,
    SEARCH_METRICS,
    RunConfig,
    SearchConfig,
    SweepConfig,
    heldout_count,
    race_settings,
)
from cartq_jax.sweep.config.space import (
    SPACE_KEYS,
    Choices,
    Dimension,
    Range,
    ScheduleSpace,
    space_entry,
    space_params,
    space_probes,
    space_values,
)
from cartq_jax.sweep.config.text import ConfigError
from cartq_jax.sweep.config.values import ENV_PARAMS, REPRESENTATION_PRESETS, SCHEDULES, representation_preset

__all__ = [
    "AXES",
    "DEFAULT_HELDOUT_SEEDS",
    "ENV_PARAMS",
    "GRID_DEFAULTS",
    "GRID_KEYS",
    "PARAMS",
    "PRUNERS",
    "RACE_DEFAULTS",
    "RACE_TESTS",
    "REPRESENTATION_PRESETS",
    "RESUME_RUN_SETTINGS",
    "RUNG_METRICS",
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
    "place",
    "race_settings",
    "representation_preset",
    "run_changes",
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
