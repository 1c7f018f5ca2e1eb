"""``[space]``: what ``search.method = "optuna"``, ``"pbt"`` and ``"race"`` search, parsed once into
:class:`Range`, :class:`Choices` and :class:`ScheduleSpace`, and flattened once by :func:`space_params`,
whose form the samplers, PBT and the race all read.

Why not ``optuna.distributions``: a choice here is any ``[grid]`` value (a discretizer or a schedule
table), while Optuna's ``CategoricalDistribution`` holds only None, bools, numbers and strings; and PBT and
the race draw without Optuna. :func:`cartq_jax.sweep.samplers.suggest` maps each dimension onto Optuna's
``suggest_*`` calls.
"""

from __future__ import annotations

import dataclasses
from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, TypeAdapter, create_model, model_validator

from cartq_jax.sweep.config.schema import _REPRESENTATION, _SCHEDULE_AXES, AXES, SweepConfig, _configuration
from cartq_jax.sweep.config.text import _show, _suggest
from cartq_jax.sweep.config.values import (
    _AXIS_TYPES,
    _HINTS,
    SCHEDULES,
    _axis_type,
    _Bins,
    _distinct,
    _Flag,
    _invalid,
    _Number,
    _Schedule,
    _Table,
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


def _space_key(config: SweepConfig, axis: str) -> str:
    """The ``[space]`` key of ``config.space[axis]``: ``bins`` for discretizer choices that are plain bins on
    the grid's one ``bounds`` (what a ``bins`` entry reads as), else the axis."""
    dimension = config.space.get(axis)
    if axis != "discretizer" or not isinstance(dimension, Choices):
        return axis
    bounds = list(dict.fromkeys(d["bounds"] for d in config.grid["discretizer"]))
    plain = [{"bins": d["bins"], "bounds": bounds[0], "tilings": 1, "edges": None} for d in dimension.values]
    return "bins" if len(bounds) == 1 and bounds[0] is not None and list(dimension.values) == plain else axis
