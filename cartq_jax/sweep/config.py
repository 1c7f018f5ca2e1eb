"""Sweep grid files: parse, validate, expand and re-emit TOML sweep configurations.

This is the file layer of ``python -m experiments.sweep``. It is pure Python (no JAX):
it reads a TOML file, checks its structure and types, fills in every default, and
expands the grid into one plain dict of hyperparameters per configuration. Numeric
range checks of hyperparameters (``0 < gamma <= 1`` and so on) belong to the
training code; this module checks only what it needs to (types, shapes, ``[run]``
ranges).

File format::

    [run]                    # every key optional; see RunConfig for all of them
    seed = 0                 # master seed
    seeds = 16               # seeds per configuration
    max_episodes = 2000      # episode budget per agent (and/or total_steps)
    max_episode_steps = 500
    threshold = 475.0        # on the mean of the last `window` episodes
    stop_on_threshold = false

    [grid]                   # cartesian product of every list
    alpha = [0.1, {schedule = "log", minimum = 0.1, divisor = 25}]
    gamma = [0.99, 1.0]
    epsilon = [{schedule = "linear", start = 1.0, end = 0.0, step = 1e-5}]
    bins = [[11, 11, 11, 11], [1, 1, 6, 12]]
    bounds = [[[-2.4, 2.4], [-4, 4], [-0.2095, 0.2095], [-4, 4]]]
    bootstrap_terminal = [false, true]

Every ``[grid]`` value is a non-empty list of choices; a key missing from ``[grid]``
takes its single default value (see ``GRID_DEFAULTS``). Grid keys:

* ``alpha``, ``epsilon``: schedule specs (below).
* ``gamma``, ``q_init``: numbers.
* ``bins``: 4 positive integers (bins per observation dimension: x, x_dot, theta,
  theta_dot); ``bounds``: 4 ``[low, high]`` pairs, the clipping range per dimension.
* ``discretizer``: zipped ``bins`` + ``bounds`` (below).
* ``bootstrap_terminal``: bool.
* CartPole parameters: ``gravity``, ``masscart``, ``masspole``, ``length``,
  ``force_mag``, ``tau``, ``theta_threshold_radians``, ``x_threshold`` (numbers) and
  ``semi_implicit``, ``sutton_barto_reward`` (bools).

Integers are accepted wherever a number is expected and become floats; booleans are
never accepted as numbers, and floats never as integers. Non-finite floats
(``inf``, ``nan``) are rejected. Duplicate choices within one list are rejected.

Schedule specs (``alpha``, ``epsilon``), a function of the episode index ``k``:

* a bare number ``x``: constant, same as ``{schedule = "constant", value = x}``;
* ``{schedule = "linear", start, end, step}``: ``max(end, start - step * k)``;
* ``{schedule = "exponential", start, end, rate}``: decays from ``start`` to ``end``
  at ``rate``;
* ``{schedule = "log", minimum, divisor}``: the logarithmic decay of the classic
  CartPole Q-learning scripts, ``max(minimum, min(1, 1 - log10((k + 1) / divisor)))``.

The formulas are implemented (and authoritative) in the training code; this module
only normalises every spec to a canonical dict with float parameters in the order
above, e.g. ``{"schedule": "constant", "value": 0.1}``.

The zipped ``discretizer`` axis. ``bounds`` only make sense together with ``bins``
(a coarse 1-1-6-12 grid wants wider velocity bounds than an 11-11-11-11 grid), but
separate ``bins`` and ``bounds`` lists pair every bins with every bounds. A
``discretizer`` list sets both together, one entry per pairing, as inline tables
(``discretizer = [{bins = [...], bounds = [...]}, ...]``, one entry per line, as in
``configs/default.toml``) or, equivalently, as an array of tables::

    [[grid.discretizer]]
    bins = [11, 11, 11, 11]
    bounds = [[-2.4, 2.4], [-4, 4], [-0.2095, 0.2095], [-4, 4]]

    [[grid.discretizer]]
    bins = [1, 1, 6, 12]
    bounds = [[-4.8, 4.8], [-0.5, 0.5], [-0.418879, 0.418879], [-0.872665, 0.872665]]

Both keys are required in each entry. A file gives either ``discretizer`` or
``bins``/``bounds``, never both. Internally the discretizer is always one grid axis
(``SweepConfig.grid["discretizer"]``, values ``{"bins": ..., "bounds": ...}``):
separate ``bins``/``bounds`` lists are shorthand for their cartesian product (bins
varying slowest). ``expand`` flattens it back into ``bins`` and ``bounds`` keys, and
``SweepConfig.varied`` names ``bins``/``bounds``, so downstream code never sees the
word "discretizer".

Errors raise ``ConfigError`` with a one-line message that names the file and the
place, e.g. ``sweep.toml:3:7: TOML syntax error: ...``,
``sweep.toml:12: grid.bins[1]: expected 4 integers, got [1, 2]`` or
``sweep.toml:4: run.seeds must be >= 1, got 0``.

Example:
    >>> cfg = parse_config("[grid]\\ngamma = [0.9, 1]\\n")
    >>> cfg.varied, len(expand(cfg)), expand(cfg)[1]["gamma"]
    (('gamma',), 2, 1.0)
"""

from __future__ import annotations

import dataclasses
import difflib
import itertools
import json
import math
import re
import tomllib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "AXES",
    "ENV_PARAMS",
    "GRID_DEFAULTS",
    "GRID_KEYS",
    "PARAMS",
    "PRESETS_DIR",
    "SCHEDULES",
    "ConfigError",
    "RunConfig",
    "SweepConfig",
    "expand",
    "load_config",
    "load_preset",
    "parse_config",
    "preset_names",
    "to_toml",
    "with_run_overrides",
]

PRESETS_DIR = Path(__file__).resolve().parent / "configs"
"""Directory of the preset grid files (``default.toml``, ``paper.toml``, ``tiny.toml``)."""


class ConfigError(ValueError):
    """A sweep configuration that cannot be read; the message is one line."""


# --------------------------------------------------------------------------- [run]


@dataclass(frozen=True)
class RunConfig:
    """How each configuration of a sweep is run (the ``[run]`` table)."""

    seed: int = 0
    """Master seed; every agent's key is derived from it (0 <= seed < 2**32)."""
    seeds: int = 16
    """Seeds (independent agents) per configuration (>= 1)."""
    max_episodes: int = 2000
    """Episode budget per agent (>= 1); also sizes the per-episode record arrays."""
    total_steps: int | None = None
    """Optional env-step budget per agent (>= 1); None means no step budget."""
    max_episode_steps: int = 500
    """Episode truncation length in env steps (>= 1)."""
    threshold: float = 475.0
    """Solved threshold on the rolling mean return over the last `window` episodes."""
    stop_on_threshold: bool = False
    """Stop an agent's training once it reaches the threshold."""
    window: int = 100
    """Rolling-mean window in episodes (>= 1)."""
    eval_episodes: int = 100
    """Greedy evaluation episodes per agent under the official CartPole-v1 rules (>= 0)."""
    chunk_steps: int = 20000
    """Env steps per compiled chunk; progress and checkpoints happen between chunks (>= 1)."""
    checkpoint_seconds: float = 30.0
    """Wall-clock seconds between checkpoints, written at the end of the first chunk past them (>= 0; 0: after
    every chunk). A killed run resumes from its last checkpoint."""
    save_q_tables: bool = False
    """Save every agent's final Q-table with the results."""


# name -> (kind, minimum, maximum); kinds: int, optional_int, float, bool.
_RUN_RULES: dict[str, tuple[str, int | None, int | None]] = {
    "seed": ("int", 0, 2**32 - 1),
    "seeds": ("int", 1, None),
    "max_episodes": ("int", 1, None),
    "total_steps": ("optional_int", 1, None),
    "max_episode_steps": ("int", 1, None),
    "threshold": ("float", None, None),
    "stop_on_threshold": ("bool", None, None),
    "window": ("int", 1, None),
    "eval_episodes": ("int", 0, None),
    "chunk_steps": ("int", 1, None),
    "checkpoint_seconds": ("float", 0, None),
    "save_q_tables": ("bool", None, None),
}
_RUN_FIELDS = tuple(f.name for f in dataclasses.fields(RunConfig))
assert tuple(_RUN_RULES) == _RUN_FIELDS


# --------------------------------------------------------------------------- [grid]

SCHEDULES: dict[str, tuple[str, ...]] = {
    "constant": ("value",),
    "linear": ("start", "end", "step"),
    "exponential": ("start", "end", "rate"),
    "log": ("minimum", "divisor"),
}
"""Schedule name -> its parameters, in canonical order."""

ENV_PARAMS = (
    "gravity",
    "masscart",
    "masspole",
    "length",
    "force_mag",
    "tau",
    "theta_threshold_radians",
    "x_threshold",
    "semi_implicit",
    "sutton_barto_reward",
)
"""The CartPole environment parameters among ``PARAMS``."""

PARAMS = (
    "alpha",
    "epsilon",
    "gamma",
    "bins",
    "bounds",
    "bootstrap_terminal",
    "q_init",
    *ENV_PARAMS,
)
"""Keys of every dict returned by ``expand``, in this order."""

AXES = tuple("discretizer" if p == "bins" else p for p in PARAMS if p != "bounds")
"""Keys of ``SweepConfig.grid``, in canonical order (``expand``'s first varies slowest)."""

GRID_KEYS = (*PARAMS[:5], "discretizer", *PARAMS[5:])
"""Keys allowed in a file's ``[grid]`` table."""

_DEFAULT_BOUNDS = ((-2.4, 2.4), (-4.0, 4.0), (-0.2095, 0.2095), (-4.0, 4.0))

GRID_DEFAULTS: dict[str, Any] = {
    "alpha": {"schedule": "constant", "value": 0.1},
    "epsilon": {"schedule": "linear", "start": 1.0, "end": 0.0, "step": 1e-5},
    "gamma": 0.99,
    "bins": (11, 11, 11, 11),
    "bounds": _DEFAULT_BOUNDS,
    "bootstrap_terminal": False,
    "q_init": 0.0,
    "gravity": 9.8,
    "masscart": 1.0,
    "masspole": 0.1,
    "length": 0.5,
    "force_mag": 10.0,
    "tau": 0.02,
    "theta_threshold_radians": 12 * 2 * math.pi / 360,
    "x_threshold": 2.4,
    "semi_implicit": False,
    "sutton_barto_reward": False,
}
"""Default (normalised) value of every parameter missing from ``[grid]``."""
assert tuple(GRID_DEFAULTS) == PARAMS


@dataclass(frozen=True)
class SweepConfig:
    """A parsed, validated sweep: run settings plus the grid of hyperparameters.

    Attributes:
        run: how each configuration is run.
        grid: every axis of ``AXES`` (in that order) -> tuple of normalised choices.
            ``grid["discretizer"]`` holds ``{"bins": ..., "bounds": ...}`` dicts.
        varied: names from ``PARAMS`` that take more than one value across the
            grid, in ``PARAMS`` order (``bins``/``bounds`` rather than
            ``discretizer``); use them to label configurations.
        source: where the config came from (file path or ``"<string>"``); not
            compared by ``==``.
    """

    run: RunConfig
    grid: dict[str, tuple[Any, ...]]
    varied: tuple[str, ...]
    source: str = field(default="<string>", compare=False)

    @property
    def num_configs(self) -> int:
        """Number of configurations (size of the cartesian product)."""
        return math.prod(len(v) for v in self.grid.values())

    @property
    def num_agents(self) -> int:
        """Number of agents trained: configurations times seeds."""
        return self.num_configs * self.run.seeds


# ----------------------------------------------------------------- value checkers


class _Invalid(Exception):
    """Internal: a value error whose message starts with its dotted place."""


def _show(value: Any, limit: int = 100) -> str:
    """A value as (roughly) TOML text, for error messages; one line, truncated."""
    try:
        text = _toml_value(value, strict=False)
    except Exception:  # pragma: no cover - defensive, e.g. TOML datetimes
        text = repr(value)
    text = text.replace("\n", " ")
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _as_float(value: Any, where: str) -> float:
    if not _is_number(value):
        raise _Invalid(f"{where}: expected a number, got {_show(value)}")
    result = float(value)
    if not math.isfinite(result):
        raise _Invalid(f"{where}: expected a finite number, got {_show(value)}")
    return result


def _as_int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _Invalid(f"{where}: expected an integer, got {_show(value)}")
    return value


def _as_bool(value: Any, where: str) -> bool:
    if not isinstance(value, bool):
        raise _Invalid(f"{where}: expected true or false, got {_show(value)}")
    return value


def _suggest(name: str, valid: Iterable[str]) -> str:
    close = difflib.get_close_matches(name, list(valid), n=1)
    return f" (did you mean '{close[0]}'?)" if close else ""


def _as_schedule(value: Any, where: str) -> dict[str, Any]:
    names = ", ".join(SCHEDULES)
    if _is_number(value):
        return {"schedule": "constant", "value": _as_float(value, where)}
    if not isinstance(value, dict):
        raise _Invalid(f"{where}: expected a number or a schedule table {{schedule = ..., ...}}, got {_show(value)}")
    if "schedule" not in value:
        raise _Invalid(f"{where}: schedule table has no 'schedule' key; valid schedules: {names}; got {_show(value)}")
    name = value["schedule"]
    if not isinstance(name, str) or name not in SCHEDULES:
        hint = _suggest(name, SCHEDULES) if isinstance(name, str) else ""
        raise _Invalid(f"{where}: unknown schedule {_show(name)}{hint}; valid schedules: {names}")
    params = SCHEDULES[name]
    keys = ", ".join(params)
    for key in value:
        if key != "schedule" and key not in params:
            raise _Invalid(
                f"{where}: schedule '{name}' has unknown key '{key}'{_suggest(key, params)}; keys for '{name}': {keys}"
            )
    missing = [p for p in params if p not in value]
    if missing:
        raise _Invalid(f"{where}: schedule '{name}' is missing key '{missing[0]}'; keys for '{name}': {keys}")
    out: dict[str, Any] = {"schedule": name}
    for p in params:
        out[p] = _as_float(value[p], f"{where}.{p}")
    return out


def _as_bins(value: Any, where: str) -> tuple[int, ...]:
    if (
        not isinstance(value, list)
        or len(value) != 4
        or any(isinstance(b, bool) or not isinstance(b, int) for b in value)
    ):
        hint = ""
        if _is_number(value):
            hint = " (each grid value is a list of choices: write bins = [[11, 11, 11, 11]])"
        raise _Invalid(f"{where}: expected 4 integers, got {_show(value)}{hint}")
    for i, b in enumerate(value):
        if b < 1:
            raise _Invalid(f"{where}[{i}]: bin count must be >= 1, got {b}")
    return tuple(value)


def _as_bounds(value: Any, where: str) -> tuple[tuple[float, float], ...]:
    if not isinstance(value, list) or len(value) != 4:
        hint = ""
        if isinstance(value, list) and len(value) == 2 and all(map(_is_number, value)):
            hint = " (each grid value is a list of choices: write bounds = [[[lo, hi], ...]])"
        raise _Invalid(f"{where}: expected 4 [low, high] pairs, got {_show(value)}{hint}")
    pairs = []
    for i, pair in enumerate(value):
        if not isinstance(pair, list) or len(pair) != 2:
            raise _Invalid(f"{where}[{i}]: expected a [low, high] pair, got {_show(pair)}")
        low = _as_float(pair[0], f"{where}[{i}][0]")
        high = _as_float(pair[1], f"{where}[{i}][1]")
        if not low < high:
            raise _Invalid(f"{where}[{i}]: expected low < high, got {_show(pair)}")
        pairs.append((low, high))
    return tuple(pairs)


def _as_discretizer(value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise _Invalid(f"{where}: expected a table {{bins = [...], bounds = [...]}}, got {_show(value)}")
    for key in value:
        if key not in ("bins", "bounds"):
            raise _Invalid(f"{where}: unknown key '{key}'{_suggest(key, ('bins', 'bounds'))}; valid keys: bins, bounds")
    for key in ("bins", "bounds"):
        if key not in value:
            raise _Invalid(f"{where}: missing key '{key}'; a discretizer needs bins and bounds")
    return {
        "bins": _as_bins(value["bins"], f"{where}.bins"),
        "bounds": _as_bounds(value["bounds"], f"{where}.bounds"),
    }


_SCHEDULE_AXES = ("alpha", "epsilon")
_BOOL_AXES = ("bootstrap_terminal", "semi_implicit", "sutton_barto_reward")

_CHECKERS: dict[str, Callable[[Any, str], Any]] = {
    **dict.fromkeys(_SCHEDULE_AXES, _as_schedule),
    **dict.fromkeys(_BOOL_AXES, _as_bool),
    "bins": _as_bins,
    "bounds": _as_bounds,
    "discretizer": _as_discretizer,
}


def _checker(key: str) -> Callable[[Any, str], Any]:
    return _CHECKERS.get(key, _as_float)


def _check_run_field(name: str, value: Any, where: str) -> Any:
    kind, low, high = _RUN_RULES[name]
    if kind == "bool":
        return _as_bool(value, where)
    if kind == "float":
        number = _as_float(value, where)
        if low is not None and not number >= low:
            raise _Invalid(f"{where} must be >= {low}, got {number}")
        return number
    if kind == "optional_int" and value is None:
        return None
    result = _as_int(value, where)
    if low is not None and result < low:
        raise _Invalid(f"{where} must be >= {low}, got {result}")
    if high is not None and result > high:
        raise _Invalid(f"{where} must be <= {high}, got {result}")
    return result


# ------------------------------------------------------------------------ parsing

_HEADER_RE = re.compile(r"""^\s*\[\[?\s*([A-Za-z0-9_"'][A-Za-z0-9_.\-"' ]*?)\s*\]\]?\s*(#.*)?$""")
_KEY_RE = re.compile(r"""^\s*([A-Za-z0-9_"'][A-Za-z0-9_.\-"' ]*?)\s*=""")
_SYNTAX_RE = re.compile(r"^(.*?)\s*\(at line (\d+), column (\d+)\)\s*$")


def _dotted(text: str) -> str:
    return ".".join(part.strip().strip("\"'").strip() for part in text.split("."))


def _find_line(text: str, target: str) -> int | None:
    """Line (1-based) where dotted key ``target`` (or its table header) is defined.

    A cheap scan, not a TOML parser: good for ordinary files, may miss odd ones.
    """
    header = ""
    for lineno, line in enumerate(text.splitlines(), 1):
        match = _HEADER_RE.match(line)
        if match:
            header = _dotted(match.group(1))
            if header == target or header.startswith(target + "."):
                return lineno
            continue
        match = _KEY_RE.match(line)
        if match:
            key = _dotted(match.group(1))
            full = f"{header}.{key}" if header else key
            if full == target or full.startswith(target + "."):
                return lineno
    return None


class _Reader:
    """Turns ``_Invalid`` into ``ConfigError`` with the file name and line."""

    def __init__(self, text: str, source: str) -> None:
        self.text = text
        self.source = source

    def error(self, message: str, target: str | None = None) -> ConfigError:
        line = _find_line(self.text, target) if target else None
        place = f"{self.source}:{line}" if line else self.source
        return ConfigError(f"{place}: {message}".replace("\n", " "))


def parse_config(text: str, source: str = "<string>") -> SweepConfig:
    """Parses TOML sweep-configuration text.

    Args:
        text: the TOML text.
        source: the file name used in error messages and kept as
            ``SweepConfig.source``.

    Returns:
        The validated config, every default filled in.

    Raises:
        ConfigError: with a one-line message naming ``source`` and the place.
    """
    reader = _Reader(text, source)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        message = str(exc).replace("\n", " ")
        match = _SYNTAX_RE.match(message)
        if match:
            what, line, col = match.groups()
            raise ConfigError(f"{source}:{line}:{col}: TOML syntax error: {what}") from None
        if message.endswith("(at end of document)"):
            lines = text.splitlines() or [""]
            what = message.removesuffix("(at end of document)").rstrip()
            raise ConfigError(
                f"{source}:{len(lines)}:{len(lines[-1]) + 1}: TOML syntax error: {what} (at end of document)"
            ) from None
        raise ConfigError(f"{source}: TOML syntax error: {message}") from None

    sections = ("run", "grid")
    valid = ", ".join(f"[{s}]" for s in sections)
    for key, value in data.items():
        if key not in sections:
            kind = "section" if isinstance(value, dict) else "top-level key"
            hint = _suggest(key, sections)
            if not hint and kind == "top-level key" and (key in _RUN_FIELDS or key in GRID_KEYS):
                hint = f" (put it under [{'run' if key in _RUN_FIELDS else 'grid'}])"
            raise reader.error(f"unknown {kind} '{key}'{hint}; valid sections: {valid}", key)
        if not isinstance(value, dict):
            raise reader.error(f"{key} must be a table [{key}], got {_show(value)}", key)

    run_raw: dict[str, Any] = data.get("run", {})
    run_values = {}
    for key, value in run_raw.items():
        if key not in _RUN_RULES:
            raise reader.error(
                f"[run] unknown key '{key}'{_suggest(key, _RUN_FIELDS)}; valid keys: {', '.join(_RUN_FIELDS)}",
                f"run.{key}",
            )
        try:
            run_values[key] = _check_run_field(key, value, f"run.{key}")
        except _Invalid as exc:
            raise reader.error(str(exc), f"run.{key}") from None
    run = RunConfig(**run_values)

    grid_raw: dict[str, Any] = data.get("grid", {})
    choices: dict[str, tuple[Any, ...]] = {}
    for key, values in grid_raw.items():
        target = f"grid.{key}"
        if key not in GRID_KEYS:
            raise reader.error(
                f"[grid] unknown key '{key}'{_suggest(key, GRID_KEYS)}; valid keys: {', '.join(GRID_KEYS)}",
                target,
            )
        if key in ("bins", "bounds") and "discretizer" in grid_raw:
            raise reader.error(
                f"grid.{key} cannot be combined with grid.discretizer; "
                "give bins and bounds inside each discretizer entry",
                target,
            )
        if not isinstance(values, list):
            try:
                _checker(key)(values, key)
                hint = f" (write {key} = [{_show(values)}] for a single value)"
            except _Invalid:
                hint = ""
            raise reader.error(f"grid.{key}: expected a list of values, got {_show(values)}{hint}", target)
        if not values:
            raise reader.error(f"grid.{key} is empty; give at least one value", target)
        check = _checker(key)
        normalised: list[Any] = []
        for i, value in enumerate(values):
            where = f"grid.{key}[{i}]"
            try:
                item = check(value, where)
            except _Invalid as exc:
                raise reader.error(str(exc), target) from None
            if item in normalised:
                j = normalised.index(item)
                raise reader.error(
                    f"{where}: duplicate value {_show(value)} (same as grid.{key}[{j}])",
                    target,
                )
            normalised.append(item)
        choices[key] = tuple(normalised)

    return _build(run, choices, source)


def _build(run: RunConfig, choices: dict[str, tuple[Any, ...]], source: str) -> SweepConfig:
    """Assembles a SweepConfig from normalised choices (missing keys -> defaults)."""
    if "discretizer" not in choices:
        bins = choices.get("bins", (GRID_DEFAULTS["bins"],))
        bounds = choices.get("bounds", (GRID_DEFAULTS["bounds"],))
        choices["discretizer"] = tuple({"bins": b, "bounds": d} for b, d in itertools.product(bins, bounds))
    grid = {axis: choices.get(axis, (GRID_DEFAULTS.get(axis),)) for axis in AXES}
    discretizers = grid["discretizer"]
    counts = {
        **{axis: len(values) for axis, values in grid.items()},
        "bins": len({d["bins"] for d in discretizers}),
        "bounds": len({d["bounds"] for d in discretizers}),
    }
    varied = tuple(p for p in PARAMS if counts[p] > 1)
    return SweepConfig(run=run, grid=grid, varied=varied, source=source)


def load_config(path: str | Path) -> SweepConfig:
    """Reads and parses a TOML sweep-configuration file.

    Args:
        path: the file; its name (as given) appears in error messages.

    Raises:
        ConfigError: if the file cannot be read or is not a valid configuration.
    """
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise ConfigError(f"{source}: cannot read config file: {reason}") from None
    return parse_config(text, source)


def preset_names() -> tuple[str, ...]:
    """Names of the preset files in ``PRESETS_DIR`` (without ``.toml``), sorted."""
    return tuple(sorted(p.stem for p in PRESETS_DIR.glob("*.toml")))


def load_preset(name: str) -> SweepConfig:
    """Loads the preset ``PRESETS_DIR / f"{name}.toml"`` (e.g. ``"default"``)."""
    names = preset_names()
    if name not in names:
        raise ConfigError(
            f"{PRESETS_DIR}: unknown preset '{name}'{_suggest(name, names)}; valid presets: {', '.join(names)}"
        )
    return load_config(PRESETS_DIR / f"{name}.toml")


def with_run_overrides(config: SweepConfig, **fields: Any) -> SweepConfig:
    """Returns ``config`` with some ``[run]`` fields replaced (e.g. from the CLI).

    Pass only the fields to change; they are checked like the file's values
    (``total_steps=None`` removes the step budget).

    Raises:
        ConfigError: for an unknown field or an invalid value, with a message
            starting ``override:``.
    """
    values = {}
    for name, value in fields.items():
        if name not in _RUN_RULES:
            raise ConfigError(
                f"override: unknown run field '{name}'{_suggest(name, _RUN_FIELDS)}; "
                f"valid fields: {', '.join(_RUN_FIELDS)}"
            )
        try:
            values[name] = _check_run_field(name, value, f"run.{name}")
        except _Invalid as exc:
            raise ConfigError(f"override: {exc}") from None
    return dataclasses.replace(config, run=dataclasses.replace(config.run, **values))


# ---------------------------------------------------------------------- expanding


def expand(config: SweepConfig) -> list[dict[str, Any]]:
    """The cartesian product of the grid, one dict per configuration.

    The first axis of ``AXES`` varies slowest. Each dict maps every name of
    ``PARAMS`` (in that order) to a normalised value: schedules as canonical dicts
    (fresh copies), ``bins`` as a tuple of 4 ints, ``bounds`` as 4 ``(low, high)``
    float tuples, numbers as floats, flags as bools.
    """
    configs = []
    for combo in itertools.product(*config.grid.values()):
        params: dict[str, Any] = {}
        for axis, value in zip(config.grid, combo, strict=True):
            if axis == "discretizer":
                params["bins"] = value["bins"]
                params["bounds"] = value["bounds"]
            elif isinstance(value, dict):
                params[axis] = dict(value)
            else:
                params[axis] = value
        configs.append(params)
    return configs


# --------------------------------------------------------------------- emitting


def _toml_value(value: Any, strict: bool = True) -> str:
    """A value as inline TOML: ints, finite floats, bools, strings, lists, tables."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            if strict:
                raise ValueError(f"cannot write non-finite float {value!r} as TOML")
            return repr(value)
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


def _emit_schedule(value: dict[str, Any]) -> Any:
    return value["value"] if value["schedule"] == "constant" else value


def to_toml(config: SweepConfig) -> str:
    """The resolved config as TOML text: every ``[run]`` field and every grid axis.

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
        if value is None:
            lines.append(f"# {name} is not set (no limit)")
        else:
            lines.append(f"{name} = {_toml_value(value)}")
    lines += ["", "[grid]"]
    for axis, values in config.grid.items():
        if axis in _SCHEDULE_AXES:
            lines.append(_toml_choices(axis, [_emit_schedule(v) for v in values]))
        elif axis == "discretizer":
            bins = list(dict.fromkeys(d["bins"] for d in values))
            bounds = list(dict.fromkeys(d["bounds"] for d in values))
            product = [{"bins": b, "bounds": d} for b, d in itertools.product(bins, bounds)]
            if list(values) == product:
                lines.append(_toml_choices("bins", bins))
                lines.append(_toml_choices("bounds", bounds))
            else:
                lines.append(_toml_choices(axis, values, width=0))
        else:
            lines.append(_toml_choices(axis, values))
    return "\n".join(lines) + "\n"
