"""Text for configurations and axes: compact labels (``α=log(0.1,25) γ=0.99
bins=11·11·11·11``), single values, axis titles, and a line wrap that breaks
where these labels can break.

Every description is exact (numbers in their shortest round-trip form), so two
different values never get the same text. Figures, reports and tables all read
their labels from here.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["AXIS_NAMES", "AXIS_SYMBOLS", "describe_representation", "describe_value", "short_label", "wrap"]

AXIS_SYMBOLS: dict[str, str] = {
    "alpha": "α",
    "epsilon": "ε",
    "gamma": "γ",
    "bins": "bins",
    "bounds": "bounds",
    "discretizer": "disc",
    "bootstrap_terminal": "boot_term",
    "q_init": "Q0",
    "theta_threshold_radians": "θ_max",
    "x_threshold": "x_max",
    "semi_implicit": "semi_impl",
    "sutton_barto_reward": "sb_reward",
    "force_mag": "force",
    "algorithm": "alg",
    "n_step": "n",
    "lambda_": "λ",
    "exploration": "explore",
    "temperature": "τ",
    "shaping_x": "w_x",
    "shaping_theta": "w_θ",
    "representation": "repr",
}
"""Short names used by :func:`short_label`; other axes keep their own name."""

AXIS_NAMES: dict[str, str] = {
    "alpha": "α (learning rate)",
    "epsilon": "ε (exploration rate)",
    "gamma": "γ (discount)",
    "bins": "bins per observation dimension (x·ẋ·θ·θ̇)",
    "bounds": "clipping bounds (x, ẋ, θ, θ̇)",
    "discretizer": "discretizer (bins | bounds)",
    "bootstrap_terminal": "bootstrap from terminal states",
    "q_init": "initial Q value",
    "theta_threshold_radians": "pole angle limit (rad)",
    "x_threshold": "cart position limit",
    "semi_implicit": "semi-implicit Euler",
    "sutton_barto_reward": "Sutton-Barto reward",
    "force_mag": "push force",
    "algorithm": "algorithm",
    "n_step": "n-step return length",
    "lambda_": "λ (trace decay)",
    "exploration": "exploration",
    "temperature": "τ (softmax temperature)",
    "shaping_x": "shaping weight w_x (1/m²)",
    "shaping_theta": "shaping weight w_θ (1/rad²)",
    "tilings": "tilings",
    "edges": "explicit bin edges",
    "representation": "state representation",
}
"""Human-readable axis titles for figures; other axes keep their own name."""


def _num(x: float) -> str:
    """Shortest round-trip text of a number, without a trailing ``.0``."""
    x = float(x)
    if math.isfinite(x) and x == int(x) and abs(x) < 1e15:
        return str(int(x))
    return repr(x)


def _bounds_text(bounds: Sequence[Sequence[float]]) -> str:
    parts = []
    for low, high in bounds:
        if float(low) == -float(high):
            parts.append(f"±{_num(high)}")
        else:
            parts.append(f"[{_num(low)},{_num(high)}]")
    return ",".join(parts)


_REPRESENTATION_KEYS = ("bins", "bounds", "tilings", "edges")


def describe_representation(config: Mapping[str, Any], with_bounds: bool = False) -> str:
    """A state representation in a few characters: ``"11·11·11·11"`` (bins),
    ``"8×1·1·6·12"`` (8 tilings), ``"boxes162"`` (the 1983 boxes) or
    ``"edges3·3·6·3"`` (other explicit edges); ``with_bounds`` appends a
    bins representation's bounds after ``|``."""
    from cartq_jax.sweep.config import representation_preset

    bins = describe_value("bins", config["bins"])
    if config.get("edges") is not None:
        return representation_preset(config["edges"]) or f"edges{bins}"
    text = f"{config['tilings']}×{bins}" if config.get("tilings", 1) > 1 else bins
    return f"{text}|{describe_value('bounds', config['bounds'])}" if with_bounds else text


def describe_value(axis: str, value: Any) -> str:
    """Compact, space-free text of one hyperparameter value.

    The text is exact (numbers use their shortest round-trip form), so two
    different values never get the same description.

    Args:
        axis: The parameter name (``"alpha"``, ``"bins"``, ...). It only matters
            for ``"bins"`` / ``"bounds"`` / ``"discretizer"``; values are
            otherwise described by their type.
        value: A normalised value as produced by ``cartq_jax.sweep.config.expand``:
            a schedule dict, a bins tuple of ints, a bounds tuple of
            ``(low, high)`` pairs, a ``{"bins", "bounds"}`` dict, a float, a
            bool, or anything else (shown with ``str``).

    Returns:
        E.g. ``"0.1"`` for ``{"schedule": "constant", "value": 0.1}`` or
        ``0.1``; ``"log(0.1,25)"``; ``"linear(1,0,1e-05)"``;
        ``"11·11·11·11"``; ``"±2.4,±4,±0.2095,±4"``; ``"T"`` / ``"F"``.
    """
    if isinstance(value, bool | np.bool_):
        return "T" if value else "F"
    if axis == "edges" and value is not None:
        return "|".join(",".join(_num(e) for e in dim) or "-" for dim in value)
    if isinstance(value, Mapping):
        if "schedule" in value:
            params = [v for k, v in value.items() if k != "schedule"]
            if value["schedule"] == "constant" and len(params) == 1:
                return _num(params[0])
            return f"{value['schedule']}({','.join(_num(p) for p in params)})"
        if set(value) == {"bins", "bounds"}:
            return f"{describe_value('bins', value['bins'])}|{describe_value('bounds', value['bounds'])}"
        return ",".join(f"{k}:{describe_value(str(k), v)}" for k, v in value.items())
    if isinstance(value, int | float | np.integer | np.floating):
        return _num(value)
    if isinstance(value, Sequence) and not isinstance(value, str):
        if axis == "bounds" or (value and all(isinstance(p, Sequence) and len(p) == 2 for p in value)):
            return _bounds_text(value)
        return "·".join(describe_value(axis, v) for v in value)
    return str(value)


def short_label(config: Mapping[str, Any], axes: Sequence[str]) -> str:
    """A compact one-line label of a configuration, naming only ``axes``.

    Args:
        config: One dict of ``cartq_jax.sweep.config.expand`` (parameter -> value).
            ``"discretizer"`` in ``axes`` is read from ``config["bins"]`` and
            ``config["bounds"]`` when the dict has no such key.
        axes: The parameters to show, in order (typically
            ``SweepConfig.varied``).

    Returns:
        ``"α=log(0.1,25) γ=0.99 ε=linear(1,0,1e-05) bins=11·11·11·11
        boot_term=T"``: ``symbol=value`` pairs separated by single spaces,
        symbols from :data:`AXIS_SYMBOLS`, values from :func:`describe_value`.
        ``"default"`` when ``axes`` is empty (nothing is varied).
    """
    parts = []
    # A grid of tilings or edges gets one representation label for bins, bounds, tilings and edges
    # (without the bounds: representations that differ only in bounds share a label).
    if "tilings" in axes or "edges" in axes:
        at = min(axes.index(a) for a in _REPRESENTATION_KEYS if a in axes)
        rest = [a for a in axes if a not in _REPRESENTATION_KEYS]
        axes = [*rest[:at], "representation", *rest[at:]]
    for axis in axes:
        if axis == "representation":
            parts.append(f"repr={describe_representation(config)}")
            continue
        if axis == "discretizer" and axis not in config:
            value: Any = {"bins": config["bins"], "bounds": config["bounds"]}
        else:
            value = config[axis]
        parts.append(f"{AXIS_SYMBOLS.get(axis, axis)}={describe_value(axis, value)}")
    return " ".join(parts) if parts else "default"


def wrap(text: str, width: int) -> str:
    """Greedy line wrap that may break after spaces, commas, ``·`` and ``|``.

    Pieces longer than ``width`` without such a break are cut every ``width``
    characters.
    """
    pieces = [t for t in re.split(r"(?<=[ ,·|])", text) if t]
    tokens = [p[i : i + width] for p in pieces for i in range(0, len(p), max(width, 1))]
    lines: list[str] = []
    line = ""
    for tok in tokens:
        if line and len(line) + len(tok.rstrip()) > width:
            lines.append(line.rstrip())
            line = ""
        line += tok
    if line.strip():
        lines.append(line.rstrip())
    return "\n".join(lines) if lines else text
