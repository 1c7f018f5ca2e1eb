"""Figures of a sweep: learning curves, sensitivity heatmaps, episodes to threshold.

These are the PNGs that ``python -m experiments.sweep`` writes into its ``plots/``
folder. Each one is meant to be understood without reading code: axes say what is
plotted and how it was aggregated over seeds, legends sit outside the data, and
long configuration labels are wrapped.

* :func:`plot_learning_curves`: per configuration, the per-seed trailing mean over
  ``window`` episodes, aggregated over seeds (IQM or mean) with a 95% bootstrap
  band. The ``highlight`` best configurations (by their final value) are drawn in
  colour and named in the legend; the others are thin grey lines for context.
* :func:`plot_sensitivity`: a heatmap of the final score over two grid axes, each
  cell pooling every agent (all seeds of all configurations) with that pair of
  values, i.e. marginalising over the other axes.
* :func:`plot_episodes_to_threshold`: per configuration, a box and strip plot of
  the episodes each seed needed to reach the threshold, with ``k/n reached``.
* :func:`short_label`, :func:`describe_value`: compact text for configurations
  (``α=log(0.1,25) γ=0.99 bins=11·11·11·11 boot_term=T``) and single values.

The pure helpers behind the figures are public and tested on their own:
:func:`statistic_curves`, :func:`rank_configs`, :func:`sensitivity_table`.

Rendering uses matplotlib's Agg canvas through :class:`matplotlib.figure.Figure`
(no ``pyplot`` and no global state, so it is safe in threads and in headless
runs). Output is deterministic (fixed bootstrap seeds, fixed jitter, no time
stamps in the PNG metadata). Every file is written atomically: rendered to
``.{stem}.tmp.png`` in the target directory, then moved into place with
:func:`os.replace`, so a reader never sees a half-written PNG.

NaN convention (as in :mod:`cartq_jax.stats`): NaN means "no record", e.g. the
episodes after an agent stopped or past its step budget, or "never reached" for
episodes to threshold. It is skipped, never treated as a bad score. Note that
with ``stop_on_threshold`` the seeds still running late in a learning curve are
the ones that had not yet solved the task, so the late part of the curve is
conditioned on survival.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from numpy.typing import ArrayLike, NDArray

from cartq_jax import stats

__all__ = [
    "AXIS_NAMES",
    "AXIS_SYMBOLS",
    "describe_value",
    "plot_episodes_to_threshold",
    "plot_learning_curves",
    "plot_sensitivity",
    "rank_configs",
    "sensitivity_table",
    "short_label",
    "statistic_curves",
]

Statistic = Literal["iqm", "mean"]

MAX_POINTS = 2000
"""Learning curves longer than this are drawn at about this many episodes (the
statistics are computed at full resolution first)."""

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
}
"""Human-readable axis titles for figures; other axes keep their own name."""

_HIGHLIGHT_COLORS = (
    "#1f77b4",
    "#d62728",
    "#2ca02c",
    "#ff7f0e",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#17becf",
    "#bcbd22",
    "#7f7f7f",
)


# ------------------------------------------------------------------- labels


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


def describe_value(axis: str, value: Any) -> str:
    """Compact, space-free text of one hyperparameter value.

    The text is exact (numbers use their shortest round-trip form), so two
    different values never get the same description.

    Args:
        axis: The parameter name (``"alpha"``, ``"bins"``, ...). It only matters
            for ``"bins"`` / ``"bounds"`` / ``"discretizer"``; values are
            otherwise described by their type.
        value: A normalised value as produced by ``experiments.config.expand``:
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
        config: One dict of ``experiments.config.expand`` (parameter -> value).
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
    for axis in axes:
        if axis == "discretizer" and axis not in config:
            value: Any = {"bins": config["bins"], "bounds": config["bounds"]}
        else:
            value = config[axis]
        parts.append(f"{AXIS_SYMBOLS.get(axis, axis)}={describe_value(axis, value)}")
    return " ".join(parts) if parts else "default"


def _wrap(text: str, width: int) -> str:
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


# --------------------------------------------------------------- statistics


def _check_statistic(statistic: str) -> None:
    if statistic not in ("iqm", "mean"):
        raise ValueError(f"statistic must be 'iqm' or 'mean', got {statistic!r}")


def _curve_with_ci(
    curves: NDArray[np.float64], statistic: str, reps: int, seed: int
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    if statistic == "iqm":
        return stats.iqm_curve(curves, reps=reps, confidence=0.95, seed=seed)
    return stats.mean_curve(curves, reps=reps, confidence=0.95, seed=seed)


def statistic_curves(returns: ArrayLike, window: int = 100, statistic: Statistic = "iqm") -> NDArray[np.float64]:
    """Per configuration, the across-seed statistic of the per-seed rolling mean.

    Args:
        returns: Shape ``(configs, seeds, episodes)``; NaN = no record.
        window: Trailing window of :func:`cartq_jax.stats.rolling_mean`.
        statistic: ``"iqm"`` (pointwise IQM over the seeds with a value) or
            ``"mean"``.

    Returns:
        Shape ``(configs, episodes)``; NaN where no seed has a value.
    """
    _check_statistic(statistic)
    x = np.asarray(returns, dtype=np.float64)
    if x.ndim != 3:
        raise ValueError(f"returns must be (configs, seeds, episodes), got shape {x.shape}")
    return _point_curves(stats.rolling_mean(x, window), statistic)


def _point_curves(smoothed: NDArray[np.float64], statistic: str) -> NDArray[np.float64]:
    """(configs, seeds, episodes) -> (configs, episodes) point statistic, NaN-aware."""
    if statistic == "mean":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns
            return np.nanmean(smoothed, axis=1)
    # reps does not affect the point estimate; 1 keeps this cheap.
    return np.stack([stats.iqm_curve(c, reps=1, seed=0)[0] for c in smoothed])


def _last_finite(curves: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """Per row of (rows, episodes): last finite value (NaN if none) and its index (-1)."""
    finite = np.isfinite(curves)
    n = curves.shape[-1]
    last = np.where(finite.any(axis=-1), n - 1 - np.argmax(finite[:, ::-1], axis=-1), -1)
    values = np.where(last >= 0, curves[np.arange(len(curves)), np.maximum(last, 0)], np.nan)
    return values, last


def _order(final: NDArray[np.float64]) -> NDArray[np.intp]:
    """Indices by descending value, NaN last, ties by index (stable)."""
    key = np.where(np.isnan(final), np.inf, -final)
    return np.argsort(key, kind="stable")


def rank_configs(
    returns: ArrayLike, window: int = 100, statistic: Statistic = "iqm"
) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """Rank configurations by the final point of their learning curve.

    The curve of a configuration is :func:`statistic_curves` (the across-seed
    ``statistic`` of the per-seed ``window``-episode trailing mean); its final
    point is the last finite value, so a configuration whose seeds all stopped
    early is judged at the last episode any seed ran.

    Args:
        returns: Shape ``(configs, seeds, episodes)``; NaN = no record.
        window: Rolling-mean window in episodes.
        statistic: ``"iqm"`` or ``"mean"``.

    Returns:
        ``(order, final)``: ``order`` of shape ``(configs,)`` lists config
        indices best first (highest final value; configurations without any
        record last; ties keep index order); ``final`` of shape ``(configs,)``
        is each configuration's final value (NaN without any record).
    """
    final, _ = _last_finite(statistic_curves(returns, window, statistic))
    return _order(final), final


# ------------------------------------------------------------------- output


def _save(fig: Figure, path: str | os.PathLike[str]) -> Path:
    """Render ``fig`` as PNG to ``path`` atomically (temp file + os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    FigureCanvasAgg(fig)
    try:
        fig.savefig(tmp, format="png", metadata={"Software": None})
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=120, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _fmt(x: float) -> str:
    if not math.isfinite(x):
        return "n/a"
    return f"{x:.0f}" if abs(x) >= 100 else f"{x:.3g}"


# ---------------------------------------------------------- learning curves


def _plot_indices(n_ep: int, extra: NDArray[np.intp], max_points: int) -> NDArray[np.intp]:
    """Episode indices to draw: all if few, else ~max_points evenly spaced + ``extra``."""
    if n_ep <= max_points:
        return np.arange(n_ep)
    base = np.linspace(0, n_ep - 1, max_points).round().astype(np.intp)
    return np.unique(np.concatenate([base, extra[extra >= 0]]))


def _spread(items: Sequence[int], k: int) -> list[int]:
    """At most ``k`` items evenly spread over ``items`` (keeping both ends)."""
    if len(items) <= k:
        return list(items)
    if k <= 1:
        return list(items[:k])
    pos = np.unique(np.linspace(0, len(items) - 1, k).round().astype(int))
    return [items[p] for p in pos]


def plot_learning_curves(
    path: str | os.PathLike[str],
    returns: ArrayLike,
    labels: Sequence[str],
    *,
    window: int = 100,
    threshold: float | None = None,
    statistic: Statistic = "iqm",
    highlight: int = 3,
    reps: int = 1000,
    seed: int = 0,
    title: str | None = None,
    max_curves: int = 12,
) -> Path:
    """Learning curves of a sweep, the best configurations highlighted.

    For each configuration: the per-seed trailing mean over ``window``
    episodes (:func:`cartq_jax.stats.rolling_mean`), then across seeds the IQM
    (:func:`cartq_jax.stats.iqm_curve`) or the mean (:func:`cartq_jax.stats.mean_curve`) with
    a 95% percentile-bootstrap band. Configurations are ranked by
    :func:`rank_configs`; the ``highlight`` best are drawn in colour with
    bands and listed in the legend (rank, label, final value and its CI). Of
    the others at most ``max_curves``, evenly spread over the ranking (so the
    worst is included), are drawn as thin grey lines without bands. Curves
    longer than :data:`MAX_POINTS` episodes are subsampled for drawing after
    the statistics are computed; bands are computed only for drawn points of
    highlighted configurations.

    Args:
        path: Output PNG path (parent directories are created).
        returns: Shape ``(configs, seeds, episodes)``, episode returns; NaN
            where an agent has no record.
        labels: ``configs`` strings, e.g. from :func:`short_label`.
        window: Rolling-mean window in episodes.
        threshold: If given, drawn as a dashed horizontal line.
        statistic: ``"iqm"`` or ``"mean"`` across seeds.
        highlight: Number of best configurations drawn in colour.
        reps: Bootstrap resamples for the bands.
        seed: Bootstrap seed (the same for every configuration).
        title: Figure title; a default one describes the sweep.
        max_curves: Most grey (non-highlighted) curves drawn.

    Returns:
        ``Path(path)``.
    """
    _check_statistic(statistic)
    x = np.asarray(returns, dtype=np.float64)
    if x.ndim != 3:
        raise ValueError(f"returns must be (configs, seeds, episodes), got shape {x.shape}")
    n_cfg, n_seeds, n_ep = x.shape
    if len(labels) != n_cfg:
        raise ValueError(f"{len(labels)} labels for {n_cfg} configurations")
    smoothed = stats.rolling_mean(x, window)
    curves = _point_curves(smoothed, statistic)
    final, last = _last_finite(curves)
    order = [int(i) for i in _order(final)]
    best = order[: max(0, highlight)]
    rest = order[len(best) :]
    grey = _spread([c for c in rest if last[c] >= 0], max(0, max_curves))
    idx = _plot_indices(n_ep, last, MAX_POINTS)
    episodes = idx + 1  # 1-based episode numbers

    fig = _new_figure(10, 6)
    ax = fig.add_subplot()
    for c in reversed(grey):
        ax.plot(episodes, curves[c, idx], color="0.6", lw=0.8, alpha=0.8, zorder=1)
    handles = []
    empty = sum(1 for c in rest if last[c] < 0)
    if rest:
        shown = f"{len(grey)} of {len(rest)} shown" if len(grey) < len(rest) else "all shown"
        if empty:
            shown += f"; {empty} without any recorded episode"
        (h,) = ax.plot([], [], color="0.6", lw=0.8, label=f"other configurations ({shown})")
        handles.append(h)
    for rank, c in reversed(list(enumerate(best))):
        color = _HIGHLIGHT_COLORS[rank % len(_HIGHLIGHT_COLORS)]
        if last[c] < 0:
            (h,) = ax.plot(
                [],
                [],
                color=color,
                lw=2,
                label=f"#{rank + 1}  no recorded episodes:  {_wrap(str(labels[c]), 100)}",
            )
            handles.append(h)
            continue
        point, low, high = _curve_with_ci(smoothed[c][:, idx], statistic, reps, seed)
        ax.fill_between(episodes, low, high, color=color, alpha=0.18, lw=0, zorder=2 + rank)
        j = int(np.searchsorted(idx, last[c]))
        ci = f" (CI {_fmt(low[j])}–{_fmt(high[j])})" if n_seeds > 1 else ""
        (h,) = ax.plot(
            episodes,
            point,
            color=color,
            lw=2,
            zorder=20 - rank,
            label=f"#{rank + 1}  final {_fmt(final[c])}{ci}:  {_wrap(str(labels[c]), 100)}",
        )
        ax.plot(episodes[j], point[j], "o", color=color, ms=5, zorder=30)
        handles.append(h)
    handles.reverse()  # best first
    if threshold is not None:
        h = ax.axhline(threshold, color="black", ls="--", lw=1, zorder=25, label=f"threshold {threshold:g}")
        handles.append(h)
    if not np.isfinite(curves).any():
        ax.text(0.5, 0.5, "no recorded episodes", transform=ax.transAxes, ha="center", va="center", color="0.4")
    ax.set_xlim(1, max(n_ep, 2))
    drawn = curves[best + grey][:, idx]
    if np.isfinite(drawn).any():  # headroom so the threshold line is not on the frame
        top = max(float(np.nanmax(drawn)), threshold if threshold is not None else -np.inf)
        bottom = min(float(np.nanmin(drawn)), threshold if threshold is not None else np.inf)
        pad = 0.05 * max(top - bottom, 1.0)
        ax.set_ylim(min(0.0, bottom) - 0.5 * pad, top + pad)
    ax.set_xlabel("episode")
    ax.set_ylabel(f"return, {statistic.upper()} over seeds of the {window}-episode mean")
    ax.grid(True, alpha=0.3)
    if title is None:
        configs_text = f"{n_cfg} configuration{'s' * (n_cfg != 1)}"
        title = f"Learning curves: {configs_text} × {n_seeds} seed{'s' * (n_seeds != 1)}"
    ax.set_title(title)
    band = "; CI and shaded band: 95% bootstrap confidence interval over seeds" if n_seeds > 1 else ""
    if best:
        legend_title = (
            f"In colour: the best {len(best)} of {n_cfg} configurations, ranked by their final "
            f"{statistic.upper()} (the value at the last recorded episode, dot){band}"
        )
    else:
        legend_title = f"{n_cfg} configurations, none highlighted"

    fig.legend(
        handles=handles,
        loc="outside lower center",
        ncols=1,
        fontsize=8,
        title=_wrap(legend_title, 140),
        title_fontsize=8,
        frameon=False,
        alignment="left",
    )
    return _save(fig, path)


# -------------------------------------------------------------- sensitivity


def _distinct(values: Sequence[str]) -> list[str]:
    return list(dict.fromkeys(values))


def _pooled_statistic(values: NDArray[np.float64], statistic: str) -> float:
    v = values[~np.isnan(values)]
    if v.size == 0:
        return float("nan")
    return float(stats.iqm(v)) if statistic == "iqm" else float(v.mean())


def sensitivity_table(
    final_scores: ArrayLike,
    axis_values: Mapping[str, Sequence[str]],
    x_axis: str,
    y_axis: str,
    statistic: Statistic = "iqm",
) -> tuple[list[str], list[str], NDArray[np.float64], NDArray[np.int64]]:
    """The cells of :func:`plot_sensitivity`.

    Args:
        final_scores: Shape ``(configs, seeds)``, e.g. each agent's mean return
            over its last 100 episodes; NaN entries are ignored.
        axis_values: Axis name -> ``configs`` value labels (strings).
        x_axis, y_axis: Keys of ``axis_values``. If equal, the table has one
            row (``y_values == ["all"]``) pooling only by ``x_axis``.
        statistic: ``"iqm"`` (:func:`cartq_jax.stats.iqm` of the pooled
            agents) or ``"mean"``.

    Returns:
        ``(x_values, y_values, table, counts)``: distinct values in order of
        first appearance; ``table`` of shape ``(ny, nx)`` with the statistic
        over all agents (all seeds of all configurations) having that pair of
        values, NaN for a cell without any finite score; ``counts`` of shape
        ``(ny, nx)``, the number of configurations pooled in each cell.
    """
    _check_statistic(statistic)
    scores = np.asarray(final_scores, dtype=np.float64)
    if scores.ndim == 1:
        scores = scores[:, None]
    if scores.ndim != 2:
        raise ValueError(f"final_scores must be (configs, seeds), got shape {scores.shape}")
    n_cfg = scores.shape[0]
    for axis in (x_axis, y_axis):
        if axis not in axis_values:
            raise KeyError(f"unknown axis {axis!r}; known: {', '.join(axis_values)}")
        if len(axis_values[axis]) != n_cfg:
            raise ValueError(f"axis {axis!r} has {len(axis_values[axis])} values for {n_cfg} configurations")
    xs = [str(v) for v in axis_values[x_axis]]
    ys = ["all"] * n_cfg if y_axis == x_axis else [str(v) for v in axis_values[y_axis]]
    x_values, y_values = _distinct(xs), _distinct(ys)
    table = np.full((len(y_values), len(x_values)), np.nan)
    counts = np.zeros((len(y_values), len(x_values)), dtype=np.int64)
    xi = np.array([x_values.index(v) for v in xs], dtype=np.intp)
    yi = np.array([y_values.index(v) for v in ys], dtype=np.intp)
    for r in range(len(y_values)):
        for c in range(len(x_values)):
            sel = (yi == r) & (xi == c)
            counts[r, c] = int(sel.sum())
            if counts[r, c]:
                table[r, c] = _pooled_statistic(scores[sel].ravel(), statistic)
    return x_values, y_values, table, counts


def _text_color(rgba: Sequence[float]) -> str:
    r, g, b = rgba[:3]
    return "black" if 0.299 * r + 0.587 * g + 0.114 * b > 0.5 else "white"


def plot_sensitivity(
    path: str | os.PathLike[str],
    final_scores: ArrayLike,
    axis_values: Mapping[str, Sequence[str]],
    x_axis: str,
    y_axis: str,
    *,
    title: str | None = None,
    statistic: Statistic = "iqm",
    score_label: str = "final return",
    vmin: float | None = None,
    vmax: float | None = None,
) -> Path:
    """Heatmap of the final score over two grid axes, pooled over the others.

    Each cell is :func:`sensitivity_table`'s statistic over all agents whose
    configuration has that ``x_axis`` and ``y_axis`` value, annotated with the
    number and the count of configurations pooled. ``x_axis == y_axis`` or a
    single-valued axis gives a one-row / one-column heatmap.

    Args:
        path: Output PNG path.
        final_scores: Shape ``(configs, seeds)``; NaN ignored.
        axis_values: Axis name -> ``configs`` value labels (strings).
        x_axis, y_axis: Axes of the columns and rows.
        title: Figure title; a default one names the axes.
        statistic: ``"iqm"`` or ``"mean"`` over the pooled agents.
        score_label: What ``final_scores`` are, for the colorbar label.
        vmin, vmax: Colour scale limits (e.g. 0 and 500 for CartPole returns);
            default: the range of the cells, which exaggerates small
            differences.

    Returns:
        ``Path(path)``.
    """
    x_values, y_values, table, counts = sensitivity_table(final_scores, axis_values, x_axis, y_axis, statistic)
    ny, nx = table.shape
    one_row = y_axis == x_axis
    x_ticks = [_wrap(v, 16) for v in x_values]
    y_ticks = [_wrap(v, 22) for v in y_values]
    longest_x = max((len(line) for t in x_ticks for line in t.split("\n")), default=1)
    width = min(max(6.0, 1.05 * nx + 4.0), 18.0)
    rotate = longest_x * 0.085 > 0.95 * (width - 3.5) / nx  # tick labels wider than their cells
    if rotate:  # rotated labels read better on one line
        x_ticks = [_wrap(v, 40) for v in x_values]
    height = min(max(3.6, 0.62 * ny + 2.6), 14.0)
    fig = _new_figure(width, height)
    ax = fig.add_subplot()
    finite = table[np.isfinite(table)]
    if finite.size:
        lo, hi = float(finite.min()), float(finite.max())
        if lo == hi:
            lo, hi = lo - 1.0, hi + 1.0
    else:
        lo, hi = 0.0, 1.0
    lo = lo if vmin is None else float(vmin)
    hi = hi if vmax is None else float(vmax)
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="0.85")
    norm = Normalize(lo, hi)
    image = ax.imshow(np.ma.masked_invalid(table), cmap=cmap, norm=norm, aspect="auto")
    fs = 10 if max(nx, ny) <= 6 else 9
    for r in range(ny):
        for c in range(nx):
            value = table[r, c]
            if np.isfinite(value):
                color = _text_color(cmap(norm(value)))
                text = _fmt(value)
            else:
                color, text = "0.3", "no data"
            ax.annotate(
                text,
                (c, r),
                xytext=(0, 4),
                textcoords="offset points",
                ha="center",
                va="bottom",
                color=color,
                fontsize=fs,
                weight="bold",
            )
            n = int(counts[r, c])
            ax.annotate(
                f"{n} config{'s' * (n != 1)}",
                (c, r),
                xytext=(0, -3),
                textcoords="offset points",
                ha="center",
                va="top",
                color=color,
                fontsize=fs - 2,
            )
    ax.set_xticks(range(nx), x_ticks, rotation=30 if rotate else 0, ha="right" if rotate else "center")
    ax.set_yticks(range(ny), y_ticks)
    ax.set_xlabel(AXIS_NAMES.get(x_axis, x_axis))
    if one_row:
        ax.set_yticks(range(ny), ["all configurations"])
    else:
        ax.set_ylabel(AXIS_NAMES.get(y_axis, y_axis))
    ax.tick_params(length=0)
    for spine in ax.spines.values():
        spine.set_visible(False)
    cbar = fig.colorbar(image, ax=ax, shrink=0.9)
    cbar.set_label(f"{score_label}, {statistic.upper()} over agents")
    if title is None:
        pair = x_axis if one_row else f"{y_axis} × {x_axis}"
        title = f"Sensitivity of the {score_label} to {pair}"
    what = "that value" if one_row or min(nx, ny) == 1 else "those values"
    caption = (
        f"each cell: {statistic.upper()} over all seeds of the configurations with {what}, pooled over the other axes"
    )
    ax.set_title(title, fontsize=11, loc="left")
    fig.supxlabel(_wrap(caption, int(width * 17)), fontsize=8, color="0.3")
    return _save(fig, path)


# ------------------------------------------------------- episodes to threshold


def plot_episodes_to_threshold(
    path: str | os.PathLike[str],
    episodes: ArrayLike,
    labels: Sequence[str],
    *,
    max_episodes: int,
    threshold: float,
    title: str | None = None,
) -> Path:
    """Episodes each seed needed to reach the threshold, one row per configuration.

    Rows are sorted by the median over the seeds that reached the threshold
    (fastest on top; ties by more successes); configurations where no seed
    reached it are at the bottom, marked "never reached". Each row has a box
    plot of the successful seeds, the seeds themselves as deterministically
    jittered points, and "k/n reached" on the right.

    Args:
        path: Output PNG path.
        episodes: Shape ``(configs, seeds)``, episodes to reach the threshold;
            NaN = never reached within the budget.
        labels: ``configs`` strings.
        max_episodes: The episode budget (right end of the x axis).
        threshold: The threshold, for the axis label.
        title: Figure title; a default one states the threshold and budget.

    Returns:
        ``Path(path)``.
    """
    eps = np.asarray(episodes, dtype=np.float64)
    if eps.ndim == 1:
        eps = eps[:, None]
    if eps.ndim != 2:
        raise ValueError(f"episodes must be (configs, seeds), got shape {eps.shape}")
    n_cfg, n_seeds = eps.shape
    if len(labels) != n_cfg:
        raise ValueError(f"{len(labels)} labels for {n_cfg} configurations")
    reached = ~np.isnan(eps)
    k = reached.sum(axis=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(eps, axis=1)
    order = sorted(range(n_cfg), key=lambda c: (k[c] == 0, med[c] if k[c] else 0.0, -k[c], c))

    longest = max((len(str(lb)) for lb in labels), default=0)
    wrap_at = 60 if longest > 60 else max(longest, 1)
    height = min(max(3.4, 0.32 * n_cfg + 2.1), 40.0)
    fig = _new_figure(12 if longest > 45 else 10, height)
    ax = fig.add_subplot()
    rng = np.random.default_rng(0)
    rows = range(n_cfg)
    data, positions = [], []
    for row, c in zip(rows, order, strict=True):
        vals = eps[c][reached[c]]
        if vals.size:
            data.append(vals)
            positions.append(row)
            jitter = rng.uniform(-0.22, 0.22, size=vals.size)
            ax.scatter(vals, row + jitter, s=12, color="#1f77b4", alpha=0.6, lw=0, zorder=3)
        elif k.any():
            ax.text(
                0.01 * max_episodes,
                row,
                "never reached",
                va="center",
                ha="left",
                color="0.45",
                style="italic",
                fontsize=8,
            )
    if data:
        ax.boxplot(
            data,
            positions=positions,
            orientation="horizontal",
            widths=0.6,
            whis=(0, 100),
            showfliers=False,
            patch_artist=True,
            boxprops={"facecolor": "none", "edgecolor": "black", "lw": 1},
            medianprops={"color": "#d62728", "lw": 2},
            whiskerprops={"color": "black", "lw": 1},
            capprops={"color": "black", "lw": 1},
            zorder=4,
            manage_ticks=False,
        )
    else:
        ax.text(
            0.5,
            0.5,
            f"No seed of any configuration reached {threshold:g}\nwithin {max_episodes} episodes",
            transform=ax.transAxes,
            ha="center",
            va="center",
            fontsize=12,
            color="0.25",
            bbox={"facecolor": "white", "edgecolor": "0.6"},
            zorder=5,
        )
    ax.set_ylim(n_cfg - 0.5, -0.5)
    ax.set_xlim(0, max_episodes * 1.02)
    ax.set_yticks(list(rows), [_wrap(str(labels[c]), wrap_at) for c in order], fontsize=8 if n_cfg > 12 else 9)
    right = ax.secondary_yaxis("right")
    right.set_yticks(list(rows), [f"{k[c]}/{n_seeds} reached" for c in order], fontsize=8)
    right.tick_params(length=0)
    ax.axvline(max_episodes, color="0.3", ls=":", lw=1)
    ax.set_xlabel(f"episodes until the threshold {threshold:g} was first reached (budget: {max_episodes} episodes)")
    ax.grid(True, axis="x", alpha=0.3)
    for row in rows[1::2]:
        ax.axhspan(row - 0.5, row + 0.5, color="0.95", zorder=0, lw=0)
    if title is None:
        title = f"Episodes to reach the threshold {threshold:g}"
    ax.set_title(title, fontsize=11, loc="left")
    caption = (
        "rows: fastest median first, configurations where no seed reached the threshold last; "
        "dots: seeds; box: quartiles and median (red) of the seeds that reached it; whiskers: min to max"
    )
    fig.supxlabel(_wrap(caption, 150), fontsize=8, color="0.3")
    return _save(fig, path)
