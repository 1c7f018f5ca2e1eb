"""What a value in a sweep file may be: pydantic types for numbers, flags, schedules, bins, bounds and
representations, built from the library's own facts (``make_hparams``' signature and hints, ``EnvParams``'
fields, :data:`cartq_jax.schedules.PARAM_NAMES`), and the checks that turn a bad value into one line.
"""

from __future__ import annotations

import dataclasses
import inspect
import typing
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    AllowInfNan,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    Strict,
    ValidationError,
    create_model,
    model_validator,
)
from pydantic_core import PydanticCustomError

from cartq_jax import schedules
from cartq_jax.discretize import BOXES_162_EDGES
from cartq_jax.env import OBS_DIM, EnvParams
from cartq_jax.hparams import (
    ALGORITHMS,
    EXPLORATIONS,
    LIMITS,
    MAX_EXPLICIT_EDGES,
    make_hparams,
)
from cartq_jax.sweep.config.text import _show, _suggest

# ------------------------------------------------------------- the library's facts

_HPARAMS = inspect.signature(make_hparams).parameters
_ENV = {f.name: f for f in dataclasses.fields(EnvParams)}
_HINTS = {**typing.get_type_hints(make_hparams), **typing.get_type_hints(EnvParams)}

SCHEDULES: dict[str, tuple[str, ...]] = {kind: schedules.PARAM_NAMES[kind] for kind in schedules.KIND_NAMES}
"""Schedule kind -> its parameters, in canonical order (``cartq_jax.schedules``)."""

ENV_PARAMS = tuple(name for name in _ENV if name != "max_steps_in_episode")
"""The CartPole environment parameters among ``PARAMS`` (``EnvParams`` fields)."""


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


def _limited(field: str) -> Any:
    """The range of :data:`cartq_jax.hparams.LIMITS` for ``field`` (dotted, as validate names it)."""
    low, high = LIMITS[field]
    return Field(ge=low, le=high)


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


_Bins = Annotated[tuple[Annotated[_Int, _limited("bins")], ...], _sized(OBS_DIM, f"{OBS_DIM} integers")]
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
    tilings: Annotated[_Int, _limited("tilings")] = 1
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
    "edges": Any,
    "bins": _Bins,
    "bounds": _Bounds,
    "discretizer": Annotated[_Discretizer, BeforeValidator(_preset_entry), AfterValidator(_discretizer_dict)],
}
"""Types of the grid values that are not plain numbers or flags."""


def _axis_type(name: str) -> Any:
    """A grid value's type: its own, or its hint's, within its :data:`~cartq_jax.hparams.LIMITS`."""
    if name in _AXIS_TYPES:
        return _AXIS_TYPES[name]
    plain = {float: _Number, bool: _Flag, int: _Int}[_HINTS[name]]
    return Annotated[plain, _limited(name)] if name in LIMITS else plain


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
