"""Reading a sweep file: :func:`parse_config` and :func:`load_config`, the checks between tables,
overrides from the command line, the ``file:line`` of a grid entry, and :func:`expand`.
"""

from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path
from typing import Any

from pydantic import BaseModel, Field, ValidationError

from cartq_jax.sweep.config.schema import (
    _REPRESENTATION,
    _RUN,
    _RUN_FIELDS,
    _SEARCH,
    _SEARCH_FIELDS,
    AXES,
    GRID_DEFAULTS,
    GRID_KEYS,
    PARAMS,
    RACE_DEFAULTS,
    RunConfig,
    SearchConfig,
    SweepConfig,
    _configuration,
    _Grid,
    _product,
    heldout_count,
    race_settings,
)
from cartq_jax.sweep.config.space import SPACE_KEYS, Dimension, _Space, _space
from cartq_jax.sweep.config.text import ConfigError, _key_lines, _line, _load_toml, _show, _suggest
from cartq_jax.sweep.config.values import SCHEDULES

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
    same_count = heldout_count(saved) == heldout_count(given)
    return _changes(saved, given, _SEARCH_FIELDS, lambda name: name == "heldout_seeds" and same_count)


RESUME_RUN_SETTINGS = ("checkpoint_seconds",)
"""The ``[run]`` fields a resumed run may change: when it writes checkpoints, never what it computes."""


def run_changes(saved: RunConfig, given: RunConfig) -> str:
    """How ``given`` differs from ``saved`` in the fields a resume must keep (all but
    :data:`RESUME_RUN_SETTINGS`), e.g. ``"max_episodes: 90 -> 50"``; empty when none does."""
    return _changes(saved, given, _RUN_FIELDS, lambda name: name in RESUME_RUN_SETTINGS)


def _changes(saved, given, names: tuple[str, ...], alike) -> str:
    changes = []
    for name in names:
        before, after = getattr(saved, name), getattr(given, name)
        if before != after and not alike(name):
            changes.append(f"{name}: {_plain(before)} -> {_plain(after)}")
    return ", ".join(changes)


def _plain(value: Any) -> str:
    return value if isinstance(value, str) else _show(value)


class _File(BaseModel):
    run: RunConfig = Field(default_factory=RunConfig)
    grid: _Grid = Field(default_factory=_Grid)  # type: ignore[valid-type]
    search: SearchConfig = Field(default_factory=SearchConfig)
    space: _Space = Field(default_factory=_Space)  # type: ignore[valid-type]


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
