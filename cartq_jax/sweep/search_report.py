"""What a hyperparameter search found and what it cost: an anytime figure and a Markdown report.

A search (successive halving, Hyperband, ASHA; :mod:`cartq_jax.sweep.halving`)
picks its winner on *tuning* seeds, then the winner is scored again on
*held-out* seeds it was never selected on, so that the reported number is not
inflated by the selection. These two functions present the result:

* :func:`plot_anytime`: per search method, the held-out IQM of the incumbent
  (the configuration the search held as its best) against the agent-steps the
  search had spent when it held it, as a step function with its 95% CI band,
  optionally against a reference such as the full grid's best configuration.
* :func:`write_report`: ``report.md``: what was searched, what won (tuning
  score and held-out statistics with their CIs), what it cost (agent-steps,
  against the full grid's when known, and wall time), the rungs, the
  incumbents and the best configurations.

Units: agent-steps are environment steps summed over every agent (one agent is
one configuration on one seed); scores and IQMs are episode returns (CartPole:
one point per step the pole stays up), a score being the seeds' statistic of
their rung scores (the trailing 100-episode mean return at the last rung;
below it, ``rung_metric``'s); times are wall-clock seconds.

Both files are written atomically (:func:`cartq_jax._files.write_text` and
:func:`cartq_jax.sweep.plots.save`), so a reader never sees half a file.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from cartq_jax import _tables
from cartq_jax._files import write_text
from cartq_jax.sweep.plots import HIGHLIGHT_COLORS, bottom_legend, fit_title, new_figure, save

__all__ = ["plot_anytime", "write_report"]

LOG_SPAN = 20.0
"""The anytime figure's x axis is logarithmic when its largest agent-steps are
more than this many times its smallest."""

TOP_ROWS = 20
"""Configurations listed in the report's "Every configuration" table."""

_CURVE_KEYS = ("label", "agent_steps", "iqm", "ci_low", "ci_high")


# ------------------------------------------------------------------ anytime


def _check_curve(curve: Mapping[str, Any], index: int) -> dict[str, Any]:
    """One curve as float arrays, after checking its keys, lengths and x order."""
    missing = [k for k in _CURVE_KEYS if k not in curve]
    if missing:
        raise ValueError(f"curve {index} lacks {', '.join(missing)}")
    arrays = {k: np.asarray(curve[k], dtype=np.float64).reshape(-1) for k in _CURVE_KEYS[1:]}
    lengths = {len(a) for a in arrays.values()}
    if len(lengths) != 1 or 0 in lengths:
        sizes = ", ".join(f"{k}={len(a)}" for k, a in arrays.items())
        raise ValueError(f"curve {index} ({curve['label']}) needs as many points, at least one, in each list: {sizes}")
    x = arrays["agent_steps"]
    if not np.all(np.isfinite(x)) or np.any(np.diff(x) <= 0):
        raise ValueError(f"curve {index} ({curve['label']}): agent_steps must be finite and increasing")
    return {"label": str(curve["label"]), **arrays}


def _ci_text(value: float, low: float, high: float) -> str:
    return f"{_score(value)} [{_score(low)}, {_score(high)}]"


def _draw_anytime_curve(ax: Axes, c: Mapping[str, Any], color: str, x_end: float) -> None:
    """One method's incumbent curve: a step line with its CI band, held to ``x_end``."""
    x = c["agent_steps"]
    n = len(x)
    # The incumbent is held until the next point, and after the last one to the right edge.
    extend = x_end > x[-1]
    step_x = np.append(x, x_end) if extend else x
    y, low, high = (np.append(c[k], c[k][-1]) if extend else c[k] for k in ("iqm", "ci_low", "ci_high"))
    ax.fill_between(step_x, low, high, step="post", color=color, alpha=0.18, linewidth=0)
    ax.plot(
        step_x,
        y,
        drawstyle="steps-post",
        marker="o",
        markevery=list(range(n)),
        markersize=5,
        color=color,
        lw=1.8,
        label=f"{c['label']}: last {_ci_text(c['iqm'][-1], c['ci_low'][-1], c['ci_high'][-1])}",
    )
    if not extend:  # the band has no width at a point on the right edge: show its CI as an error bar
        ax.errorbar(
            x[-1:],
            c["iqm"][-1:],
            yerr=[c["iqm"][-1:] - c["ci_low"][-1:], c["ci_high"][-1:] - c["iqm"][-1:]],
            fmt="none",
            ecolor=color,
            elinewidth=1.2,
            capsize=4,
        )


def _draw_anytime_reference(ax: Axes, reference: Mapping[str, Any]) -> None:
    """A reference run: its held-out IQM and CI as a band, its cost as a vertical line."""
    label = str(reference["label"])
    iqm, low, high = (float(reference[k]) for k in ("iqm", "ci_low", "ci_high"))
    steps = float(reference["agent_steps"])
    ax.axhspan(low, high, color="0.5", alpha=0.12, linewidth=0)
    ax.axhline(iqm, ls="--", color="0.25", lw=1.4, label=f"{label}: held-out IQM {_ci_text(iqm, low, high)}")
    ax.axvline(steps, ls=":", color="0.25", lw=1.4, label=f"{label}: {_steps(steps)} agent-steps")
    ax.annotate(
        label,
        (steps, 0.0),
        xycoords=("data", "axes fraction"),
        xytext=(-3, 4),  # at the bottom, clear of the dashed line of a good reference at the top
        textcoords="offset points",
        rotation=90,
        ha="right",
        va="bottom",
        fontsize=8,
        color="0.25",
    )


def _anytime_figure(
    curves: Sequence[Mapping[str, Any]],
    reference: Mapping[str, Any] | None = None,
    title: str = "Best held-out score so far",
) -> Figure:
    """The figure of :func:`plot_anytime`, laid out, without writing it."""
    checked = [_check_curve(c, i) for i, c in enumerate(curves)]
    if not checked and reference is None:
        raise ValueError("plot_anytime needs at least one curve or a reference")
    xs = [c["agent_steps"] for c in checked]
    if reference is not None:
        xs.append(np.array([float(reference["agent_steps"])]))
    every_x = np.concatenate(xs)
    x_end = float(every_x.max())
    x_min = float(every_x.min())

    fig = new_figure(10, 6)
    ax = fig.add_subplot()
    for i, c in enumerate(checked):
        _draw_anytime_curve(ax, c, HIGHLIGHT_COLORS[i % len(HIGHLIGHT_COLORS)], x_end)
    if reference is not None:
        _draw_anytime_reference(ax, reference)
    if x_min > 0 and x_end / x_min > LOG_SPAN:
        ax.set_xscale("log")
    else:
        ax.set_xlim(left=min(0.0, x_min))  # linear: cost measured from zero, so gaps in it read as ratios
    ax.set_xlabel("agent-steps spent (search)")
    ax.set_ylabel("held-out IQM of the final 100-episode mean return")
    ax.grid(True, alpha=0.3)
    title_text = ax.set_title(title)
    caption = (
        "Each point: the held-out IQM of the configuration the search held as its best once it had spent that "
        "many agent-steps; the line stays flat until the incumbent changes; shaded: 95% confidence interval"
    )
    bottom_legend(fig, caption)
    fit_title(fig, title_text)
    return fig


def plot_anytime(
    path: str | os.PathLike[str],
    curves: Sequence[Mapping[str, Any]],
    reference: Mapping[str, Any] | None = None,
    title: str = "Best held-out score so far",
) -> Path:
    """Writes the anytime figure of one or more searches as a PNG: how good the
    search's pick was, on held-out seeds, after each amount of compute.

    A search's incumbent is only worth what it scores on seeds it was not
    selected on, and a search is only worth what that costs; this figure shows
    both at once, so methods (and the full grid) compare at equal agent-steps.

    Args:
        path: The PNG to write, atomically; parent folders are created.
        curves: One dict per search method: ``"label"`` (str), ``"agent_steps"``
            (increasing agent-steps spent by the search, x), ``"iqm"``,
            ``"ci_low"``, ``"ci_high"`` (the incumbent's held-out IQM of the
            final 100-episode mean return and its 95% CI, episode return
            units), all lists of the same length (one point is fine). Each is
            drawn as a step function (``where="post"``) with a stepped CI band
            and markers at its points, continued flat to the largest
            agent-steps of all curves and the reference.
        reference: Optional dict ``"label"``, ``"agent_steps"``, ``"iqm"``,
            ``"ci_low"``, ``"ci_high"`` (floats), e.g. the full grid's best
            configuration on the held-out seeds: a dashed horizontal line at its
            IQM with a light CI band across the plot, and a dotted vertical line
            at its agent-steps, labelled.
        title: Figure title, wrapped to the figure's width.

    Returns:
        ``Path(path)``. The x axis is logarithmic when the agent-steps span more
        than :data:`LOG_SPAN` (20×) and are all positive, otherwise linear and
        starting at 0. A point on the right edge (no flat extension to carry
        its band) shows its CI as an error bar.

    Raises:
        ValueError: A curve lacks a key, its lists differ in length or are
            empty, or its agent-steps are not increasing; or there is neither a
            curve nor a reference.
    """
    return save(_anytime_figure(curves, reference, title), path)


# ------------------------------------------------------------------- report


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float | np.integer | np.floating) and not isinstance(x, bool | np.bool_)


def _score(x: Any) -> str:
    """A score (episode return) with one decimal; ``n/a`` for NaN or None."""
    if x is None or (_is_number(x) and not math.isfinite(float(x))):
        return "n/a"
    return f"{float(x):.1f}"


def _steps(x: Any) -> str:
    """Agent-steps with thousands separators: ``1,234,567``."""
    if x is None or not math.isfinite(float(x)):
        return "n/a"
    return f"{round(float(x)):,}"


def _percent(fraction: float) -> str:
    """A fraction in [0, 1] as a percentage with one decimal: ``25.0%``."""
    return f"{100.0 * float(fraction):.1f}%" if math.isfinite(float(fraction)) else "n/a"


def _seconds(s: float) -> str:
    """Seconds with one decimal, plus minutes or hours when long: ``754.2 s (12.6 min)``."""
    s = float(s)
    text = f"{s:,.1f} s"
    if s >= 3600:
        return f"{text} ({s / 3600:.2f} h)"
    if s >= 60:
        return f"{text} ({s / 60:.1f} min)"
    return text


def _setting(value: Any) -> str:
    """A [search] setting as it would be written in TOML."""
    if isinstance(value, bool | np.bool_):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_setting(v) for v in value) + "]"
    return str(value)


def _ci(value: float, ci: Sequence[float]) -> str:
    return _ci_text(value, ci[0], ci[1])


def _score_columns(search: pd.DataFrame, rungs: Sequence[int]) -> list[str]:
    columns = [f"score_at_{r}" for r in rungs]
    needed = ["config", "label", "bracket", "status", "rung_reached", "agent_steps", *columns]
    missing = [c for c in needed if c not in search.columns]
    if missing:
        raise ValueError(f"the search table lacks the columns {', '.join(missing)}")
    return columns


def _searched(info: Mapping[str, Any]) -> list[str]:
    rungs = [int(r) for r in info["rungs"]]
    settings = info.get("settings") or {}
    first, count = int(info["first_heldout_seed"]), int(info["heldout_seeds"])
    lines = ["## What was searched", "", f"Method: **{info['method']}**, with the [search] settings:", ""]
    lines += [f"- `{k}` = `{_setting(v)}`" for k, v in settings.items()] or ["- (all defaults)"]
    lines += [
        "",
        f"{int(info['configs'])} configurations × {int(info['seeds'])} tuning seeds each, "
        f"scored at {len(rungs)} rung{'s' * (len(rungs) != 1)}: "
        f"{', '.join(f'{r:,}' for r in rungs)} episodes.",
        f"The winner was then trained again on {count} held-out seed{'s' * (count != 1)}, "
        f"seeds {first:,} to {first + count - 1:,}.",
        "Held-out seeds are disjoint from the tuning seeds, so the held-out numbers are not inflated "
        "by the selection that picked the winner.",
        "",
    ]
    return lines


def _won(info: Mapping[str, Any]) -> list[str]:
    winner, h = info["winner"], info["heldout"]
    n = int(h["n"])
    return [
        "## What won",
        "",
        f"Configuration {int(winner['config'])}: **{winner['label']}**",
        "",
        f"- tuning score at the last rung: {_score(winner['score'])}",
        f"- held-out IQM: {_ci(h['iqm'], h['iqm_ci'])}",
        f"- held-out mean: {_ci(h['mean'], h['mean_ci'])}",
        f"- held-out median: {_ci(h['median'], h['median_ci'])}",
        f"- success rate: {_percent(h['success_rate'])}",
        "",
        f"On {n} held-out seed{'s' * (n != 1)}; each statistic is over the seeds' final 100-episode mean "
        "return (episode return units), with its 95% confidence interval in brackets.",
        "",
    ]


def _cost(info: Mapping[str, Any]) -> list[str]:
    search, heldout = int(info["agent_steps_search"]), int(info["agent_steps_heldout"])
    lines = [
        "## What it cost",
        "",
        f"- agent-steps, search: {_steps(search)}",
        f"- agent-steps, held-out evaluation: {_steps(heldout)}",
        f"- agent-steps, total: {_steps(search + heldout)}",
    ]
    grid = info.get("grid_agent_steps")
    if grid is not None and int(grid) > 0:
        lines.append(
            f"- the search spent {_percent(search / int(grid))} of the {_steps(grid)} agent-steps "
            "the full grid would have cost"
        )
    lines.append(f"- wall time: {_seconds(info['wall_s'])}")
    lines += [f"  - {name}: {_seconds(s)}" for name, s in (info.get("timings_s") or {}).items()]
    lines.append("")
    return lines


def _rungs(search: pd.DataFrame, rungs: Sequence[int], columns: Sequence[str], rung_metric: str) -> list[str]:
    rows = []
    for k, (rung, column) in enumerate(zip(rungs, columns, strict=True)):
        scores = pd.to_numeric(search[column], errors="coerce")
        reached = int(scores.notna().sum())
        stopped = int(((search["rung_reached"] == rung) & (search["status"] == "stopped")).sum())
        if reached:
            best = search.loc[scores.idxmax()]
            best_text, best_label = _score(scores.max()), f"{int(best['config'])}: {best['label']}"
        else:
            best_text, best_label = "n/a", ""
        rows.append([k, f"{int(rung):,}", reached, stopped, best_text, best_label])
    return [
        "## Rungs",
        "",
        *_tables.markdown(
            ["rung", "episodes", "configurations reached", "stopped there", "best score", "best configuration"],
            rows,
            "rrrrrl",
        ),
        "",
        "A configuration's score at a rung is the statistic over its tuning seeds of each seed's score once every "
        "seed had trained that many episodes: "
        + (
            'below the last rung, the mean return of all its episodes so far (`rung_metric = "auc"`); at the '
            "last rung, or once a seed finished early, its trailing 100-episode mean return."
            if rung_metric == "auc"
            else "its trailing 100-episode mean return."
        ),
        "",
    ]


def _stages(stages: Sequence[Mapping[str, Any]]) -> list[str]:
    """A race's stages: seeds and episodes, configurations in the race and out of it after the test."""
    if not stages:
        return []
    rows = [
        [
            int(s["stage"]),
            int(s["seeds"]),
            f"{int(s['episodes']):,}",
            int(s["alive"]),
            int(s["eliminated"]),
            int(s["incumbent"]),
            _steps(s["agent_steps"]),
        ]
        for s in stages
    ]
    headers = ["stage", "seeds", "episodes", "in the race", "eliminated", "incumbent", "agent-steps by then"]
    return [
        "## Stages",
        "",
        "Each stage trains the configurations still in the race on the seeds shown, then tests them against "
        "the incumbent; those found worse leave the race.",
        "",
        *_tables.markdown(headers, rows, "rrrrrrr"),
        "",
    ]


def _incumbents(anytime: Sequence[Mapping[str, Any]]) -> list[str]:
    if not anytime:
        return []
    rows = [
        [_steps(a["agent_steps"]), int(a["config"]), a["label"], _ci_text(a["iqm"], a["ci_low"], a["ci_high"])]
        for a in anytime
    ]
    return [
        "## Incumbents",
        "",
        "The configuration the search held as its best after each amount of agent-steps, scored on the held-out seeds.",
        "",
        *_tables.markdown(["agent-steps", "config", "label", "held-out IQM [95% CI]"], rows, "rrlr"),
        "",
    ]


def _every_config(search: pd.DataFrame, rungs: Sequence[int], columns: Sequence[str]) -> list[str]:
    # Deepest rung first, then the score at that rung (NaN last), then config index.
    at = {int(r): c for r, c in zip(rungs, columns, strict=True)}
    reached = pd.to_numeric(search["rung_reached"], errors="coerce")
    final = [
        float(search.at[i, at[int(r)]]) if math.isfinite(r) and int(r) in at else math.nan
        for i, r in zip(search.index, reached, strict=True)
    ]
    key = pd.DataFrame(
        {
            "rung": reached.fillna(-1).to_numpy(),
            "score": np.nan_to_num(np.asarray(final, dtype=np.float64), nan=-np.inf),
            "config": pd.to_numeric(search["config"]).to_numpy(),
        }
    )
    order = key.sort_values(["rung", "score", "config"], ascending=[False, False, True], kind="stable").index
    top = search.iloc[order[:TOP_ROWS]]
    rows = [
        [
            int(r["config"]),
            r["label"],
            int(r["bracket"]),
            r["status"],
            f"{int(r['rung_reached']):,}",
            _steps(r["agent_steps"]),
            *(_score(r[c]) for c in columns),
        ]
        for _, r in top.iterrows()
    ]
    headers = [
        "config",
        "label",
        "bracket",
        "status",
        "rung reached (episodes)",
        "agent-steps",
        *(f"score at {int(r):,}" for r in rungs),
    ]
    total, shown = len(search), len(rows)
    note = (
        f"The top {shown} of {total} configurations, by the rung they reached, then their score there; "
        f"the other {total - shown} are in [search.csv](search.csv)."
        if total > shown
        else f"All {total} configurations, by the rung they reached, then their score there; "
        "the same table is in [search.csv](search.csv)."
    )
    return [
        "## Every configuration",
        "",
        note,
        "",
        *_tables.markdown(headers, rows, "rlrlrr" + "r" * len(columns)),
        "",
    ]


def write_report(path: str | os.PathLike[str], info: Mapping[str, Any]) -> Path:
    """Writes a search's Markdown report (``report.md``), atomically.

    The report is what a reader needs to trust and reuse the result without the
    code: what was searched, what won and how it did on held-out seeds (with
    confidence intervals, since the tuning score of a selected winner is
    optimistic), what it cost against the full grid, and how the
    configurations fared at each rung.

    Args:
        path: The Markdown file to write; parent folders are created.
        info: A dict with
            ``"method"`` (str, e.g. ``"halving"``), ``"settings"`` (the [search]
            settings, name -> value), ``"rungs"`` (episodes of each rung),
            ``"configs"`` (int), ``"seeds"`` (tuning seeds per configuration),
            ``"heldout_seeds"`` (int), ``"first_heldout_seed"`` (int);
            ``"search"``: a DataFrame with one row per configuration and the
            columns ``config``, ``label``, ``bracket``, ``status``
            (finished / stopped), ``rung_reached`` (episodes), ``agent_steps``
            and ``score_at_<episodes>`` per rung (NaN where not reached);
            ``"winner"``: ``{"config", "label", "score"}`` (tuning score at the
            last rung);
            ``"heldout"``: ``{"iqm", "iqm_ci", "mean", "mean_ci", "median",
            "median_ci", "success_rate" (fraction in [0, 1]), "n"}``, the CIs
            ``[low, high]``;
            ``"agent_steps_search"``, ``"agent_steps_heldout"`` (ints),
            ``"grid_agent_steps"`` (int, or None when unknown);
            ``"wall_s"`` (seconds), ``"timings_s"`` (name -> seconds);
            ``"anytime"``: the incumbents, dicts ``{"config", "label",
            "agent_steps", "iqm", "ci_low", "ci_high"}`` (may be empty);
            optional ``"stages"``: a race's stages, dicts ``{"stage",
            "seeds", "episodes", "alive", "eliminated", "incumbent",
            "agent_steps"}``.

    Returns:
        ``Path(path)``. Scores have one decimal, CIs read ``487.3 [470.1,
        495.0]``, agent-steps have thousands separators, percentages one
        decimal. A configuration "reached" a rung when its score there is not
        NaN. Table cells escape ``|``.

    Raises:
        KeyError: ``info`` lacks a key.
        ValueError: The search table lacks a column.
    """
    search: pd.DataFrame = info["search"].reset_index(drop=True)
    rungs = [int(r) for r in info["rungs"]]
    columns = _score_columns(search, rungs)
    lines = [
        f"# Hyperparameter search: {info['method']}",
        "",
        *_searched(info),
        *_won(info),
        *_cost(info),
        *_rungs(search, rungs, columns, (info.get("settings") or {}).get("rung_metric", "rolling")),
        *_stages(info.get("stages") or []),
        *_incumbents(info.get("anytime") or []),
        *_every_config(search, rungs, columns),
    ]
    return write_text(path, "\n".join(lines).rstrip("\n") + "\n")
