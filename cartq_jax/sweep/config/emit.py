"""A resolved :class:`~cartq_jax.sweep.config.SweepConfig` as TOML text (``config.toml``, ``best.toml``):
``parse_config(to_toml(config)) == config``.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from cartq_jax.sweep.config.schema import (
    _RUN_FIELDS,
    _SCHEDULE_AXES,
    _SEARCH_FIELDS,
    RACE_DEFAULTS,
    SearchConfig,
    SweepConfig,
    _product,
    heldout_count,
)
from cartq_jax.sweep.config.space import Dimension, Range, ScheduleSpace, _space_key
from cartq_jax.sweep.config.text import _show, _toml_choices, _toml_value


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
