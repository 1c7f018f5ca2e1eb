"""TOML text of sweep files: reading it (syntax errors with their line and column), writing values, and
the line of every key, found once when a file is parsed (:attr:`~cartq_jax.sweep.config.SweepConfig.lines`).

The writer is hand-written on purpose: ``tomli-w`` spreads every array over several lines (``bins =
[11, 11, 11, 11]`` would take six) and ``tomlkit`` writes lists of tables as ``[[grid.alpha]]`` arrays, so
neither writes ``config.toml`` and ``best.toml`` as they read today.
"""

from __future__ import annotations

import difflib
import json
import math
import re
import tomllib
from collections.abc import Iterable
from typing import Any

from cartq_jax._errors import InputError


class ConfigError(InputError):
    """A sweep configuration that cannot be read; the message is one line."""


# ----------------------------------------------------------------------------- messages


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


# ------------------------------------------------------------------- reading, key lines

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


# ----------------------------------------------------------------------- writing values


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
