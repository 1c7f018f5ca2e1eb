"""Figures of a sweep: learning curves, sensitivity heatmaps, episodes to threshold.

These are the PNGs that ``python -m experiments.sweep`` writes into its ``plots/``
folder. Each one is meant to be understood without reading code: axes say what is
plotted and how it was aggregated over seeds, legends sit outside the data, and
long configuration labels are wrapped.

* :func:`learning_curves_figure`: per configuration, the per-seed trailing mean
  over ``window`` episodes, aggregated over seeds (IQM or mean) with a 95%
  bootstrap band. The ``highlight`` best configurations (by their final value)
  are drawn in colour and named in the legend; the others are thin grey lines
  for context.
* :func:`sensitivity_figure`: a heatmap of the final score over two grid axes,
  each cell pooling every agent (all seeds of all configurations) with that pair
  of values, i.e. marginalising over the other axes.
* :func:`episodes_to_threshold_figure`: per configuration, a box and strip plot
  of the episodes each seed needed to reach the threshold, with ``k/n reached``.
* :func:`comparison_curves_figure`: one learning curve per method (e.g. each
  algorithm at its best configuration), every one in colour with its band.
* :func:`comparison_heatmap_figure`: a table of scores over two factors (e.g.
  algorithm × representation), each cell with its CI and a note, the best
  cell of each column outlined.
* :func:`save`: any of these figures (or another, built with
  :func:`new_figure`, :func:`bottom_legend` and :func:`fit_title`) as a PNG.

The statistics behind the figures are :mod:`cartq_jax.stats`'
(:func:`~cartq_jax.stats.statistic_curves`, :func:`~cartq_jax.stats.rank_configs`,
:func:`~cartq_jax.stats.sensitivity_table`); their labels are
:mod:`cartq_jax.sweep.labels`'.

Rendering uses matplotlib's Agg canvas through :class:`matplotlib.figure.Figure`
(no ``pyplot`` and no global state, so it is safe in threads and in headless
runs). Each ``*_figure`` function returns its laid-out figure without writing
anything; titles too wide for the figure are wrapped onto more lines, so none is
cut at the figure's edge. Output is deterministic (fixed bootstrap seeds, fixed
jitter, no time stamps in the PNG metadata). Every file is written atomically
with :func:`cartq_jax._files.atomic_path` (a temporary file in the target
directory, renamed into place), so a reader never sees a half-written PNG.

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
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import Colormap, Normalize
from matplotlib.figure import Figure
from matplotlib.image import AxesImage
from matplotlib.patches import Rectangle
from matplotlib.text import Text
from matplotlib.transforms import Bbox
from numpy.typing import ArrayLike, NDArray

from cartq_jax import stats
from cartq_jax._files import atomic_path
from cartq_jax.sweep.labels import AXIS_NAMES, wrap

__all__ = [
    "HIGHLIGHT_COLORS",
    "bottom_legend",
    "comparison_curves_figure",
    "comparison_heatmap_figure",
    "episodes_to_threshold_figure",
    "fit_title",
    "learning_curves_figure",
    "new_figure",
    "save",
    "sensitivity_figure",
]

MAX_POINTS = 2000
"""Learning curves longer than this are drawn at about this many episodes (the
statistics are computed at full resolution first)."""

HIGHLIGHT_COLORS = (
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


# ------------------------------------------------------------------- output

_TITLE_MARGIN_PX = 4.0
"""Least room between a title and the figure's left and right edges, in pixels."""


def save(fig: Figure, path: str | os.PathLike[str]) -> Path:
    """Render ``fig`` as PNG to ``path`` atomically (:func:`cartq_jax._files.atomic_path`)."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", metadata={"Software": None})
    return Path(path)


def new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=120, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _fmt(x: float) -> str:
    if not math.isfinite(x):
        return "n/a"
    return f"{x:.0f}" if abs(x) >= 100 else f"{x:.3g}"


def _title_room(figure: Bbox, title: Bbox, ha: str) -> float:
    """Widest ``title`` (pixels) that fits in ``figure`` with the same anchor."""
    left, right = figure.x0 + _TITLE_MARGIN_PX, figure.x1 - _TITLE_MARGIN_PX
    if ha == "left":
        return right - title.x0
    if ha == "right":
        return title.x1 - left
    centre = 0.5 * (title.x0 + title.x1)
    return 2.0 * min(centre - left, right - centre)


def bottom_legend(fig: Figure, title: str, handles: Sequence[Artist] | None = None) -> None:
    """The figure's legend in one column below the axes, ``title`` (what the
    marks mean) wrapped above its entries."""
    kwargs = {} if handles is None else {"handles": handles}
    fig.legend(
        **kwargs,
        loc="outside lower center",
        ncols=1,
        fontsize=8,
        title=wrap(title, 140),
        title_fontsize=8,
        frameon=False,
        alignment="left",
    )


def fit_title(fig: Figure, title: Text) -> None:
    """Re-wrap ``title`` (with :func:`~cartq_jax.sweep.labels.wrap`) so that it lies within the figure's
    width, and lay the figure out for good.

    A title is anchored to its axes, so a long one runs past the figure edge,
    where the PNG cuts it: constrained layout reserves a title's height, not
    its width. Call this last, when everything else is in place. A title no
    wider than the figure is tried in place: if it fits, that layout is kept
    (saving lays nothing out again). Otherwise the axes are laid out once
    without the title (a title too wide for the figure would collapse the
    layout; its width does not move its anchor), then the title is wrapped to
    ever fewer characters per line until it fits. Given line breaks are kept.
    """
    engine, renderer = fig.get_layout_engine(), fig.canvas.get_renderer()
    ha = title.get_horizontalalignment()
    if title.get_window_extent(renderer).width <= fig.bbox.width - 2 * _TITLE_MARGIN_PX:
        engine.execute(fig)
        box = title.get_window_extent(renderer)
        if box.width <= _title_room(fig.bbox, box, ha):
            fig.set_layout_engine(None)  # laid out: saving draws it once, as it is
            return
    text = title.get_text()
    title.set_text("")
    engine.execute(fig)
    title.set_text(text)
    lines = text.split("\n")
    chars = max(len(line) for line in lines)
    box = title.get_window_extent(renderer)
    while box.width > (room := _title_room(fig.bbox, box, ha)) and chars > 8:
        chars = max(8, min(chars - 1, int(chars * room / box.width)))
        title.set_text("\n".join(wrap(line, chars) for line in lines))
        box = title.get_window_extent(renderer)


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


@dataclass(frozen=True)
class _Curves:
    """What :func:`learning_curves_figure` draws, computed at full resolution."""

    smoothed: NDArray[np.float64]  # (configs, seeds, episodes): per-seed trailing mean
    curves: NDArray[np.float64]  # (configs, episodes): across-seed statistic of ``smoothed``
    final: NDArray[np.float64]  # (configs,): last finite value of each curve, NaN if none
    last: NDArray[np.intp]  # (configs,): episode index of ``final``, -1 if none
    best: list[int]  # highlighted configurations, best first
    rest: list[int]  # the other configurations, best first
    grey: list[int]  # the ones of ``rest`` drawn in grey, best first
    idx: NDArray[np.intp]  # (points,): drawn episode indices, 0-based, ascending

    @property
    def episodes(self) -> NDArray[np.intp]:
        """(points,): the drawn episodes' 1-based numbers, the x data of every curve."""
        return self.idx + 1


def _curve_data(
    returns: ArrayLike, n_labels: int, window: int, statistic: str, highlight: int, max_curves: int
) -> _Curves:
    stats.check_statistic(statistic)
    x = np.asarray(returns, dtype=np.float64)  # (configs, seeds, episodes)
    if x.ndim != 3:
        raise ValueError(f"returns must be (configs, seeds, episodes), got shape {x.shape}")
    n_cfg, _, n_ep = x.shape
    if n_labels != n_cfg:
        raise ValueError(f"{n_labels} labels for {n_cfg} configurations")
    smoothed = stats.rolling_mean(x, window)
    curves = stats.curve_statistic(smoothed, statistic)
    final, last = stats.last_finite(curves)
    order = [int(i) for i in stats.descending_order(final)]
    best = order[: max(0, highlight)]
    rest = order[len(best) :]
    grey = _spread([c for c in rest if last[c] >= 0], max(0, max_curves))
    idx = _plot_indices(n_ep, last, MAX_POINTS)
    return _Curves(smoothed, curves, final, last, best, rest, grey, idx)


def _draw_grey(ax: Axes, data: _Curves) -> list[Artist]:
    """The thin grey context curves; returns their legend entry (none without others)."""
    for c in reversed(data.grey):
        ax.plot(data.episodes, data.curves[c, data.idx], color="0.6", lw=0.8, alpha=0.8, zorder=1)
    if not data.rest:
        return []
    empty = sum(1 for c in data.rest if data.last[c] < 0)
    shown = f"{len(data.grey)} of {len(data.rest)} shown" if len(data.grey) < len(data.rest) else "all shown"
    if empty:
        shown += f"; {empty} without any recorded episode"
    (h,) = ax.plot([], [], color="0.6", lw=0.8, label=f"other configurations ({shown})")
    return [h]


def _draw_highlight(
    ax: Axes, data: _Curves, rank: int, c: int, label: str, statistic: str, reps: int, seed: int
) -> Artist:
    """Config ``c``, ranked ``rank`` (0 = best), in colour with its band; returns its line."""
    color = HIGHLIGHT_COLORS[rank % len(HIGHLIGHT_COLORS)]
    name = wrap(str(label), 100)
    if data.last[c] < 0:
        (h,) = ax.plot([], [], color=color, lw=2, label=f"#{rank + 1}  no recorded episodes:  {name}")
        return h
    episodes = data.episodes
    point, low, high = stats.curve_with_ci(data.smoothed[c][:, data.idx], statistic, reps, seed)  # (points,) each
    ax.fill_between(episodes, low, high, color=color, alpha=0.18, lw=0, zorder=2 + rank)
    j = int(np.searchsorted(data.idx, data.last[c]))  # drawn position of the final value
    ci = f" (CI {_fmt(low[j])}–{_fmt(high[j])})" if data.smoothed.shape[1] > 1 else ""
    label_text = f"#{rank + 1}  final {_fmt(data.final[c])}{ci}:  {name}"
    (h,) = ax.plot(episodes, point, color=color, lw=2, zorder=20 - rank, label=label_text)
    ax.plot(episodes[j], point[j], "o", color=color, ms=5, zorder=30)
    return h


def _draw_curves(
    ax: Axes, data: _Curves, labels: Sequence[str], threshold: float | None, statistic: str, reps: int, seed: int
) -> list[Artist]:
    """Every curve and the threshold line; returns the legend entries, best first."""
    handles = _draw_grey(ax, data)
    for rank, c in reversed(list(enumerate(data.best))):  # best on top
        handles.append(_draw_highlight(ax, data, rank, c, labels[c], statistic, reps, seed))
    handles.reverse()
    if threshold is not None:
        h = ax.axhline(threshold, color="black", ls="--", lw=1, zorder=25, label=f"threshold {threshold:g}")
        handles.append(h)
    if not np.isfinite(data.curves).any():
        ax.text(0.5, 0.5, "no recorded episodes", transform=ax.transAxes, ha="center", va="center", color="0.4")
    return handles


def _curve_limits(ax: Axes, data: _Curves, threshold: float | None) -> None:
    ax.set_xlim(1, max(data.curves.shape[1], 2))
    drawn = data.curves[data.best + data.grey][:, data.idx]  # (drawn configs, points)
    if np.isfinite(drawn).any():  # headroom so the threshold line is not on the frame
        top = max(float(np.nanmax(drawn)), threshold if threshold is not None else -np.inf)
        bottom = min(float(np.nanmin(drawn)), threshold if threshold is not None else np.inf)
        pad = 0.05 * max(top - bottom, 1.0)
        ax.set_ylim(min(0.0, bottom) - 0.5 * pad, top + pad)


def _decorate_curves(
    fig: Figure, ax: Axes, data: _Curves, handles: list[Artist], window: int, statistic: str, title: str | None
) -> Text:
    """Axis labels, title and the legend below the axes; returns the title."""
    n_cfg, n_seeds = data.smoothed.shape[:2]
    ax.set_xlabel("episode")
    ax.set_ylabel(f"return, {statistic.upper()} over seeds of the {window}-episode mean")
    ax.grid(True, alpha=0.3)
    if title is None:
        configs_text = f"{n_cfg} configuration{'s' * (n_cfg != 1)}"
        title = f"Learning curves: {configs_text} × {n_seeds} seed{'s' * (n_seeds != 1)}"
    title_text = ax.set_title(title)
    band = "; CI and shaded band: 95% bootstrap confidence interval over seeds" if n_seeds > 1 else ""
    if data.best:
        legend_title = (
            f"In colour: the best {len(data.best)} of {n_cfg} configurations, ranked by their final "
            f"{statistic.upper()} (the value at the last recorded episode, dot){band}"
        )
    else:
        legend_title = f"{n_cfg} configurations, none highlighted"
    bottom_legend(fig, legend_title, handles)
    return title_text


def learning_curves_figure(
    returns: ArrayLike,
    labels: Sequence[str],
    *,
    window: int = 100,
    threshold: float | None = None,
    statistic: stats.Statistic = "iqm",
    highlight: int = 3,
    reps: int = 1000,
    seed: int = 0,
    title: str | None = None,
    max_curves: int = 12,
) -> Figure:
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
        returns: Shape ``(configs, seeds, episodes)``, episode returns; NaN
            where an agent has no record.
        labels: ``configs`` strings, e.g. from :func:`~cartq_jax.sweep.labels.short_label`.
        window: Rolling-mean window in episodes.
        threshold: If given, drawn as a dashed horizontal line.
        statistic: ``"iqm"`` or ``"mean"`` across seeds.
        highlight: Number of best configurations drawn in colour.
        reps: Bootstrap resamples for the bands.
        seed: Bootstrap seed (the same for every configuration).
        title: Figure title, wrapped to the figure's width; a default one
            describes the sweep.
        max_curves: Most grey (non-highlighted) curves drawn.

    Returns:
        A 10 x 6 inch, 120 dpi figure on an Agg canvas, laid out.
    """
    data = _curve_data(returns, len(labels), window, statistic, highlight, max_curves)
    fig = new_figure(10, 6)
    ax = fig.add_subplot()
    handles = _draw_curves(ax, data, labels, threshold, statistic, reps, seed)
    _curve_limits(ax, data, threshold)
    fit_title(fig, _decorate_curves(fig, ax, data, handles, window, statistic, title))
    return fig


# -------------------------------------------------------------- sensitivity


def _text_color(rgba: Sequence[float]) -> str:
    r, g, b = rgba[:3]
    return "black" if 0.299 * r + 0.587 * g + 0.114 * b > 0.5 else "white"


@dataclass(frozen=True)
class _HeatmapLayout:
    """Figure size and tick labels of a ``(ny, nx)`` heatmap."""

    x_ticks: list[str]
    y_ticks: list[str]
    rotate: bool  # x tick labels rotated (they are wider than their cells)
    width: float  # inches
    height: float  # inches


def _heatmap_layout(x_values: Sequence[str], y_values: Sequence[str]) -> _HeatmapLayout:
    nx, ny = len(x_values), len(y_values)
    x_ticks = [wrap(v, 16) for v in x_values]
    longest_x = max((len(line) for t in x_ticks for line in t.split("\n")), default=1)
    width = min(max(6.0, 1.05 * nx + 4.0), 18.0)
    rotate = longest_x * 0.085 > 0.95 * (width - 3.5) / nx  # tick labels wider than their cells
    if rotate:  # rotated labels read better on one line
        x_ticks = [wrap(v, 40) for v in x_values]
    height = min(max(3.6, 0.62 * ny + 2.6), 14.0)
    return _HeatmapLayout(x_ticks, [wrap(v, 22) for v in y_values], rotate, width, height)


def _heatmap_norm(table: NDArray[np.float64], vmin: float | None, vmax: float | None) -> Normalize:
    """Colour scale: ``vmin``/``vmax`` where given, else the range of the finite cells."""
    finite = table[np.isfinite(table)]
    if finite.size:
        lo, hi = float(finite.min()), float(finite.max())
        if lo == hi:
            lo, hi = lo - 1.0, hi + 1.0
    else:
        lo, hi = 0.0, 1.0
    return Normalize(lo if vmin is None else float(vmin), hi if vmax is None else float(vmax))


def _annotate_cells(
    ax: Axes, table: NDArray[np.float64], counts: NDArray[np.int64], cmap: Colormap, norm: Normalize
) -> None:
    """Each cell's value (bold, above its centre) and number of configurations (below)."""
    ny, nx = table.shape
    fs = 10 if max(nx, ny) <= 6 else 9
    for r in range(ny):
        for c in range(nx):
            value = table[r, c]
            if np.isfinite(value):
                color, text = _text_color(cmap(norm(value))), _fmt(value)
            else:
                color, text = "0.3", "no data"
            cell: dict[str, Any] = {"textcoords": "offset points", "ha": "center", "color": color}
            ax.annotate(text, (c, r), xytext=(0, 4), va="bottom", fontsize=fs, weight="bold", **cell)
            n = int(counts[r, c])
            ax.annotate(f"{n} config{'s' * (n != 1)}", (c, r), xytext=(0, -3), va="top", fontsize=fs - 2, **cell)


def _decorate_heatmap(
    fig: Figure,
    ax: Axes,
    image: AxesImage,
    layout: _HeatmapLayout,
    x_axis: str,
    y_axis: str,
    statistic: str,
    score_label: str,
    title: str | None,
) -> Text:
    """Ticks, axis labels, colorbar, title and caption; returns the title."""
    ny, nx = image.get_array().shape
    one_row = y_axis == x_axis
    rotate = layout.rotate
    ax.set_xticks(range(nx), layout.x_ticks, rotation=30 if rotate else 0, ha="right" if rotate else "center")
    ax.set_yticks(range(ny), ["all configurations"] if one_row else layout.y_ticks)
    ax.set_xlabel(AXIS_NAMES.get(x_axis, x_axis))
    if not one_row:
        ax.set_ylabel(AXIS_NAMES.get(y_axis, y_axis))
    ax.tick_params(length=0)
    for spine in ax.spines.values():
        spine.set_visible(False)
    cbar = fig.colorbar(image, ax=ax, shrink=0.9)
    cbar.set_label(f"{score_label}, {statistic.upper()} over agents")
    if title is None:
        title = f"Sensitivity of the {score_label} to {x_axis if one_row else f'{y_axis} × {x_axis}'}"
    what = "that value" if one_row or min(nx, ny) == 1 else "those values"
    caption = (
        f"each cell: {statistic.upper()} over all seeds of the configurations with {what}, pooled over the other axes"
    )
    title_text = ax.set_title(title, fontsize=11, loc="left")
    fig.supxlabel(wrap(caption, int(layout.width * 17)), fontsize=8, color="0.3")
    return title_text


def sensitivity_figure(
    final_scores: ArrayLike,
    axis_values: Mapping[str, Sequence[str]],
    x_axis: str,
    y_axis: str,
    *,
    title: str | None = None,
    statistic: stats.Statistic = "iqm",
    score_label: str = "final return",
    vmin: float | None = None,
    vmax: float | None = None,
) -> Figure:
    """Heatmap of the final score over two grid axes, pooled over the others.

    Each cell is :func:`sensitivity_table`'s statistic over all agents whose
    configuration has that ``x_axis`` and ``y_axis`` value, annotated with the
    number and the count of configurations pooled. ``x_axis == y_axis`` or a
    single-valued axis gives a one-row / one-column heatmap.

    Args:
        final_scores: Shape ``(configs, seeds)``; NaN ignored.
        axis_values: Axis name -> ``configs`` value labels (strings).
        x_axis, y_axis: Axes of the columns and rows.
        title: Figure title, wrapped to the figure's width; a default one
            names the axes.
        statistic: ``"iqm"`` or ``"mean"`` over the pooled agents.
        score_label: What ``final_scores`` are, for the colorbar label.
        vmin, vmax: Colour scale limits (e.g. 0 and 500 for CartPole returns);
            default: the range of the cells, which exaggerates small
            differences.

    Returns:
        A 120 dpi figure on an Agg canvas, laid out, sized to the table.
    """
    x_values, y_values, table, counts = stats.sensitivity_table(final_scores, axis_values, x_axis, y_axis, statistic)
    layout = _heatmap_layout(x_values, y_values)
    fig = new_figure(layout.width, layout.height)
    ax = fig.add_subplot()
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="0.85")
    norm = _heatmap_norm(table, vmin, vmax)
    image = ax.imshow(np.ma.masked_invalid(table), cmap=cmap, norm=norm, aspect="auto")  # (ny, nx)
    _annotate_cells(ax, table, counts, cmap, norm)
    title_text = _decorate_heatmap(fig, ax, image, layout, x_axis, y_axis, statistic, score_label, title)
    fit_title(fig, title_text)
    return fig


# ------------------------------------------------------- episodes to threshold


@dataclass(frozen=True)
class _ThresholdRows:
    """The episodes to threshold of each configuration, in drawing order."""

    eps: NDArray[np.float64]  # (configs, seeds): NaN = never reached
    reached: NDArray[np.bool_]  # (configs, seeds)
    k: NDArray[np.intp]  # (configs,): seeds that reached the threshold
    order: list[int]  # (configs,): the configuration drawn in each row, top first


def _threshold_rows(episodes: ArrayLike, n_labels: int) -> _ThresholdRows:
    """Rows by median over the successful seeds (ties: more successes, then index), none last."""
    eps = np.asarray(episodes, dtype=np.float64)
    if eps.ndim == 1:
        eps = eps[:, None]
    if eps.ndim != 2:
        raise ValueError(f"episodes must be (configs, seeds), got shape {eps.shape}")
    n_cfg = eps.shape[0]
    if n_labels != n_cfg:
        raise ValueError(f"{n_labels} labels for {n_cfg} configurations")
    reached = ~np.isnan(eps)
    k = reached.sum(axis=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows
        med = np.nanmedian(eps, axis=1)
    order = sorted(range(n_cfg), key=lambda c: (k[c] == 0, med[c] if k[c] else 0.0, -k[c], c))
    return _ThresholdRows(eps, reached, k, order)


def _draw_seeds(ax: Axes, rows: _ThresholdRows, max_episodes: int) -> tuple[list[NDArray[np.float64]], list[int]]:
    """Jittered dots of the successful seeds, "never reached" elsewhere.

    Returns the box plot input: per row with a success its values, and the rows.
    """
    rng = np.random.default_rng(0)
    data, positions, dots = [], [], []
    for row, c in enumerate(rows.order):
        vals = rows.eps[c][rows.reached[c]]  # (k[c],)
        if vals.size:
            data.append(vals)
            positions.append(row)
            dots.append((vals, row + rng.uniform(-0.22, 0.22, size=vals.size)))
        elif rows.k.any():
            never = {"va": "center", "ha": "left", "color": "0.45", "style": "italic", "fontsize": 8}
            ax.text(0.01 * max_episodes, row, "never reached", **never)
    if dots:  # one collection, drawn row after row as separate ones were
        x, y = (np.concatenate(parts) for parts in zip(*dots, strict=True))
        ax.scatter(x, y, s=12, color="#1f77b4", alpha=0.6, lw=0, zorder=3)
    return data, positions


def _draw_boxes(ax: Axes, data: list[NDArray[np.float64]], positions: list[int]) -> None:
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


def _draw_none_reached(ax: Axes, threshold: float, max_episodes: int) -> None:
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


def _decorate_threshold(
    fig: Figure,
    ax: Axes,
    rows: _ThresholdRows,
    labels: Sequence[str],
    wrap_at: int,
    max_episodes: int,
    threshold: float,
    title: str | None,
) -> Text:
    """Limits, row labels, "k/n reached", budget line, stripes, title, caption; returns the title."""
    n_cfg, n_seeds = rows.eps.shape
    ax.set_ylim(n_cfg - 0.5, -0.5)
    ax.set_xlim(0, max_episodes * 1.02)
    row_labels = [wrap(str(labels[c]), wrap_at) for c in rows.order]
    ax.set_yticks(range(n_cfg), row_labels, fontsize=8 if n_cfg > 12 else 9)
    right = ax.secondary_yaxis("right")
    right.set_yticks(range(n_cfg), [f"{rows.k[c]}/{n_seeds} reached" for c in rows.order], fontsize=8)
    right.tick_params(length=0)
    ax.axvline(max_episodes, color="0.3", ls=":", lw=1)
    ax.set_xlabel(f"episodes until the threshold {threshold:g} was first reached (budget: {max_episodes} episodes)")
    ax.grid(True, axis="x", alpha=0.3)
    for row in range(1, n_cfg, 2):
        ax.axhspan(row - 0.5, row + 0.5, color="0.95", zorder=0, lw=0)
    if title is None:
        title = f"Episodes to reach the threshold {threshold:g}"
    title_text = ax.set_title(title, fontsize=11, loc="left")
    caption = (
        "rows: fastest median first, configurations where no seed reached the threshold last; "
        "dots: seeds; box: quartiles and median (red) of the seeds that reached it; whiskers: min to max"
    )
    fig.supxlabel(wrap(caption, 150), fontsize=8, color="0.3")
    return title_text


def episodes_to_threshold_figure(
    episodes: ArrayLike,
    labels: Sequence[str],
    *,
    max_episodes: int,
    threshold: float,
    title: str | None = None,
) -> Figure:
    """Episodes each seed needed to reach the threshold, one row per configuration.

    Rows are sorted by the median over the seeds that reached the threshold
    (fastest on top; ties by more successes); configurations where no seed
    reached it are at the bottom, marked "never reached". Each row has a box
    plot of the successful seeds, the seeds themselves as deterministically
    jittered points, and "k/n reached" on the right.

    Args:
        episodes: Shape ``(configs, seeds)``, episodes to reach the threshold;
            NaN = never reached within the budget.
        labels: ``configs`` strings.
        max_episodes: The episode budget (right end of the x axis).
        threshold: The threshold, for the axis label.
        title: Figure title, wrapped to the figure's width; a default one
            states the threshold.

    Returns:
        A 120 dpi figure on an Agg canvas, laid out, its height growing with
        the number of configurations.
    """
    rows = _threshold_rows(episodes, len(labels))
    n_cfg = rows.eps.shape[0]
    longest = max((len(str(lb)) for lb in labels), default=0)
    fig = new_figure(12 if longest > 45 else 10, min(max(3.4, 0.32 * n_cfg + 2.1), 40.0))
    ax = fig.add_subplot()
    data, positions = _draw_seeds(ax, rows, max_episodes)
    if data:
        _draw_boxes(ax, data, positions)
    else:
        _draw_none_reached(ax, threshold, max_episodes)
    wrap_at = 60 if longest > 60 else max(longest, 1)
    fit_title(fig, _decorate_threshold(fig, ax, rows, labels, wrap_at, max_episodes, threshold, title))
    return fig


# ------------------------------------------------------------- comparisons


def comparison_curves_figure(
    returns: ArrayLike,
    labels: Sequence[str],
    *,
    window: int = 100,
    threshold: float | None = None,
    statistic: stats.Statistic = "mean",
    reps: int = 1000,
    seed: int = 0,
    title: str | None = None,
) -> Figure:
    """Learning curves of a few methods, each one in colour with its band.

    The curves are computed as in :func:`learning_curves_figure` (per-seed
    trailing mean over ``window`` episodes, then the across-seed ``statistic``
    with a 95% percentile-bootstrap band); every method is drawn and named in
    the legend, which lists them by their final value.

    Args:
        returns: Shape ``(methods, seeds, episodes)``, episode returns (e.g.
            each algorithm's best configuration); NaN where an agent has no
            record.
        labels: ``methods`` strings, e.g. ``"q_learning: α=0.1 λ=0.8"``.
        window, threshold, statistic, reps, seed: As
            :func:`learning_curves_figure` (here the mean is the default).
        title: Figure title, wrapped to the figure's width; a default one
            counts the methods and seeds.

    Returns:
        A 10 x 6 inch, 120 dpi figure on an Agg canvas, laid out.
    """
    data = _curve_data(returns, len(labels), window, statistic, len(labels), 0)
    fig = new_figure(10, 6)
    ax = fig.add_subplot()
    handles = _draw_curves(ax, data, labels, threshold, statistic, reps, seed)
    _curve_limits(ax, data, threshold)
    n_methods, n_seeds = data.smoothed.shape[:2]
    ax.set_xlabel("episode")
    ax.set_ylabel(f"return, {statistic.upper()} over seeds of the {window}-episode mean")
    ax.grid(True, alpha=0.3)
    if title is None:
        title = f"Learning curves: {n_methods} method{'s' * (n_methods != 1)} × {n_seeds} seed{'s' * (n_seeds != 1)}"
    title_text = ax.set_title(title)
    band = "; CI and shaded band: 95% bootstrap confidence interval over seeds" if n_seeds > 1 else ""
    legend_title = f"Ranked by the final {statistic.upper()} (the value at the last recorded episode, dot){band}"
    bottom_legend(fig, legend_title, handles)
    fit_title(fig, title_text)
    return fig


def _column_best(table: NDArray[np.float64]) -> NDArray[np.bool_]:
    """(rows, cols): the first largest finite cell of each column."""
    marks = np.zeros(table.shape, dtype=bool)
    for c in range(table.shape[1]):
        column = table[:, c]
        if np.isfinite(column).any():
            marks[int(np.nanargmax(np.where(np.isfinite(column), column, -np.inf))), c] = True
    return marks


def _comparison_cells(
    ax: Axes,
    table: NDArray[np.float64],
    low: NDArray[np.float64] | None,
    high: NDArray[np.float64] | None,
    notes: Sequence[Sequence[str]] | None,
    cmap: Colormap,
    norm: Normalize,
    width_chars: int,
) -> None:
    """Each cell's value (bold), its CI and its note, stacked about the centre."""
    ny, nx = table.shape
    fs = 10 if max(nx, ny) <= 6 else 9
    for r in range(ny):
        for c in range(nx):
            value = table[r, c]
            finite = bool(np.isfinite(value))
            color = _text_color(cmap(norm(value))) if finite else "0.3"
            texts: list[tuple[str, dict[str, Any]]] = [
                (_fmt(value) if finite else "no data", {"weight": "bold", "fontsize": fs})
            ]
            if finite and low is not None and high is not None and np.isfinite(low[r, c]):
                texts.append((f"[{_fmt(low[r, c])}–{_fmt(high[r, c])}]", {"fontsize": fs - 2}))
            if notes is not None and notes[r][c]:
                texts.append((wrap(str(notes[r][c]), width_chars), {"fontsize": fs - 3}))
            heights = [1.25 * style["fontsize"] * (1 + t.count("\n")) for t, style in texts]  # points
            top = sum(heights) / 2.0
            for (t, style), h in zip(texts, heights, strict=True):
                ax.annotate(
                    t,
                    (c, r),
                    xytext=(0, top - h / 2.0),
                    textcoords="offset points",
                    ha="center",
                    va="center",
                    color=color,
                    **style,
                )
                top -= h


def _checked_cells(
    values: NDArray[np.float64],
    row_labels: Sequence[str],
    column_labels: Sequence[str],
    low: ArrayLike | None,
    high: ArrayLike | None,
    notes: Sequence[Sequence[str]] | None,
) -> list[NDArray[np.float64] | None]:
    """:func:`comparison_heatmap_figure`'s inputs checked against the table's shape; ``[low, high]`` as arrays.

    Raises:
        ValueError: a table that is not 2-D, or labels, bounds or notes of another shape.
    """
    if values.ndim != 2:
        raise ValueError(f"table must be (rows, columns), got shape {values.shape}")
    ny, nx = values.shape
    if len(row_labels) != ny or len(column_labels) != nx:
        raise ValueError(f"{len(row_labels)} x {len(column_labels)} labels for a {ny} x {nx} table")
    bounds = [None if b is None else np.asarray(b, dtype=np.float64) for b in (low, high)]
    for b in bounds:
        if b is not None and b.shape != values.shape:
            raise ValueError(f"low/high must have the table's shape {values.shape}, got {b.shape}")
    if notes is not None and (len(notes) != ny or any(len(row) != nx for row in notes)):
        raise ValueError(f"notes must be {ny} lists of {nx} strings")
    return bounds


def comparison_heatmap_figure(
    table: ArrayLike,
    row_labels: Sequence[str],
    column_labels: Sequence[str],
    *,
    low: ArrayLike | None = None,
    high: ArrayLike | None = None,
    notes: Sequence[Sequence[str]] | None = None,
    row_title: str = "algorithm",
    column_title: str = "representation",
    score_label: str = "final return",
    title: str | None = None,
    caption: str | None = None,
    vmin: float | None = None,
    vmax: float | None = None,
) -> Figure:
    """A heatmap of one score per (row, column) pair, e.g. each algorithm's
    best IQM on each representation.

    Unlike :func:`sensitivity_figure`, which pools agents, each cell here is
    given: its value (bold), its confidence interval ``[low–high]`` and a note
    (e.g. the hyperparameters of the configuration it comes from). The largest
    finite cell of each column is outlined.

    Args:
        table: Shape ``(rows, columns)``; NaN cells are drawn grey, "no data".
        row_labels, column_labels: ``rows`` and ``columns`` strings.
        low, high: Shape ``(rows, columns)``: each cell's interval, or None.
        notes: ``rows`` lists of ``columns`` strings, or None.
        row_title, column_title: Axis titles.
        score_label: What the cells are, for the colorbar.
        title: Figure title, wrapped to the figure's width; a default one
            names the score and the factors.
        caption: Small text under the figure; a default one says what the
            cell texts and the outline are.
        vmin, vmax: Colour scale limits; default: the range of the cells.

    Returns:
        A 120 dpi figure on an Agg canvas, laid out, sized to the table.
    """
    values = np.asarray(table, dtype=np.float64)
    bounds = _checked_cells(values, row_labels, column_labels, low, high, notes)
    ny, nx = values.shape
    layout = _heatmap_layout([str(v) for v in column_labels], [str(v) for v in row_labels])
    lines = 1 + (low is not None) + 2 * (notes is not None)
    height = min(max(3.6, (0.3 + 0.27 * lines) * ny + 2.6), 16.0)
    fig = new_figure(max(layout.width, 1.9 * nx + 3.0), height)
    ax = fig.add_subplot()
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="0.85")
    norm = _heatmap_norm(values, vmin, vmax)
    image = ax.imshow(np.ma.masked_invalid(values), cmap=cmap, norm=norm, aspect="auto")
    _comparison_cells(ax, values, bounds[0], bounds[1], notes, cmap, norm, 24)
    for r, c in zip(*np.nonzero(_column_best(values)), strict=True):
        ax.add_patch(Rectangle((c - 0.48, r - 0.48), 0.96, 0.96, fill=False, edgecolor="#d62728", lw=2.5))
    rotate = layout.rotate
    ax.set_xticks(range(nx), layout.x_ticks, rotation=30 if rotate else 0, ha="right" if rotate else "center")
    ax.set_yticks(range(ny), layout.y_ticks)
    ax.set_xlabel(column_title)
    ax.set_ylabel(row_title)
    ax.tick_params(length=0)
    for spine in ax.spines.values():
        spine.set_visible(False)
    cbar = fig.colorbar(image, ax=ax, shrink=0.9)
    cbar.set_label(score_label)
    if title is None:
        title = f"{score_label[:1].upper()}{score_label[1:]} by {row_title} × {column_title}"
    title_text = ax.set_title(title, fontsize=11, loc="left")
    if caption is None:
        parts = ["each cell: the value (bold)"]
        if low is not None:
            parts.append("[its confidence interval]")
        if notes is not None:
            parts.append("and where it comes from")
        caption = " ".join(parts) + f"; outlined: the best {row_title} of each {column_title}"
    fig.supxlabel(wrap(caption, int(fig.get_figwidth() * 17)), fontsize=8, color="0.3")
    fit_title(fig, title_text)
    return fig
