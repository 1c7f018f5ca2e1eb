"""Tests for cartq_jax.sweep.search_report: the anytime PNG is a real image whose
curves step on to the right edge on the right scale, and the Markdown report
states the winner, its held-out CI, the cost against the grid and one table row
per rung and configuration."""

from __future__ import annotations

import math
import re

import matplotlib.image
import numpy as np
import pandas as pd
import pytest
from matplotlib.container import ErrorbarContainer

from cartq_jax.sweep import search_report
from cartq_jax.sweep.search_report import plot_anytime, write_report

RUNGS = [10, 30, 90]

CURVES = [
    {
        "label": "halving",
        "agent_steps": [2_000.0, 9_000.0, 40_000.0],
        "iqm": [150.0, 320.5, 480.25],
        "ci_low": [120.0, 300.0, 470.0],
        "ci_high": [170.0, 340.0, 490.0],
    },
    {
        "label": "random",
        "agent_steps": [5_000.0, 60_000.0],
        "iqm": [100.0, 400.0],
        "ci_low": [80.0, 380.0],
        "ci_high": [130.0, 420.0],
    },
]
REFERENCE = {"label": "full grid", "agent_steps": 200_000.0, "iqm": 490.0, "ci_low": 480.0, "ci_high": 495.0}


def _search_table() -> pd.DataFrame:
    """5 configurations over 3 rungs: 0 and 3 stopped at rung 0, 4 at rung 1, 1 and 2 finished (2 best)."""
    nan = math.nan
    return pd.DataFrame(
        {
            "config": [0, 1, 2, 3, 4],
            "label": ["α=0.1", "α=0.2", "α=0.3 bins=11·11|±2.4", "α=0.4", "α=0.5"],
            "bracket": [0, 0, 0, 0, 0],
            "status": ["stopped", "finished", "finished", "stopped", "stopped"],
            "rung_reached": [10, 90, 90, 10, 30],
            "agent_steps": [1_000, 9_000, 9_500, 900, 3_100],
            "score_at_10": [20.0, 40.0, 35.0, 15.0, 30.0],
            "score_at_30": [nan, 90.0, 95.0, nan, 60.0],
            "score_at_90": [nan, 200.0, 310.44, nan, nan],
        }
    )


def _info(**overrides):
    info = {
        "method": "halving",
        "settings": {"reduction_factor": 3, "min_episodes": 10, "asynchronous": False, "metric": "iqm"},
        "rungs": RUNGS,
        "configs": 5,
        "seeds": 4,
        "heldout_seeds": 8,
        "first_heldout_seed": 1000,
        "search": _search_table(),
        "winner": {"config": 2, "label": "α=0.3 bins=11·11|±2.4", "score": 310.44},
        "heldout": {
            "iqm": 287.34,
            "iqm_ci": [250.06, 301.96],
            "mean": 270.0,
            "mean_ci": [240.0, 295.0],
            "median": 290.0,
            "median_ci": [260.0, 305.0],
            "success_rate": 0.625,
            "n": 8,
        },
        "agent_steps_search": 25,
        "agent_steps_heldout": 1_234_567,
        "grid_agent_steps": 100,
        "wall_s": 754.25,
        "timings_s": {"search": 700.0, "heldout": 54.25},
        "anytime": [
            {"config": 1, "label": "α=0.2", "agent_steps": 4_000, "iqm": 180.0, "ci_low": 150.0, "ci_high": 200.0},
            {"config": 2, "label": "α=0.3 bins=11·11|±2.4", "agent_steps": 23_500, "iqm": 287.34,
             "ci_low": 250.06, "ci_high": 301.96},
        ],
    }  # fmt: skip
    info.update(overrides)
    return info


def _section(text: str, title: str) -> str:
    """The body of one ``## title`` section of the report."""
    match = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", text, flags=re.M | re.S)
    assert match, f"no section {title!r} in\n{text}"
    return match.group(1)


def _table_rows(section: str) -> list[list[str]]:
    """The body rows of the Markdown table in ``section``, split into cells (escaped pipes kept inside cells)."""
    lines = [line for line in section.splitlines() if line.startswith("|")]
    assert len(lines) >= 2 and set(lines[1]) <= set("|:- "), "no table header and separator"
    return [[c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]] for line in lines[2:]]


# ------------------------------------------------------------------ anytime


def test_plot_anytime_writes_a_png_of_the_figure_size(tmp_path):
    path = plot_anytime(tmp_path / "plots" / "anytime.png", CURVES, REFERENCE)
    assert path == tmp_path / "plots" / "anytime.png"
    image = matplotlib.image.imread(path)
    assert image.ndim == 3 and image.shape[2] in (3, 4)
    assert image.shape[:2] == (720, 1200)  # 10 x 6 inches at 120 dpi
    assert image[..., :3].std() > 0.05  # something is drawn, not a blank canvas
    assert not list(path.parent.glob(".*tmp*")), "the atomic write left a temporary file"


def test_anytime_steps_continue_flat_to_the_reference_on_a_log_axis():
    fig = search_report._anytime_figure(CURVES, REFERENCE)
    ax = fig.axes[0]
    assert ax.get_xscale() == "log"  # 2,000 .. 200,000 agent-steps: 100×
    assert ax.get_xlabel() == "agent-steps spent (search)"
    assert ax.get_ylabel() == "held-out IQM of the final 100-episode mean return"
    steps = [line for line in ax.get_lines() if line.get_drawstyle() == "steps-post"]
    assert len(steps) == 2
    for line, curve in zip(steps, CURVES, strict=True):
        x, y = line.get_xdata(), line.get_ydata()
        np.testing.assert_array_equal(x, [*curve["agent_steps"], REFERENCE["agent_steps"]])
        np.testing.assert_array_equal(y, [*curve["iqm"], curve["iqm"][-1]])  # held flat after the last point
        assert line.get_markevery() == list(range(len(curve["agent_steps"])))  # no marker on the extension
    dashed = [line for line in ax.get_lines() if line.get_linestyle() == "--"]
    dotted = [line for line in ax.get_lines() if line.get_linestyle() == ":"]
    assert [tuple(line.get_ydata()) for line in dashed] == [(490.0, 490.0)]
    assert [tuple(line.get_xdata()) for line in dotted] == [(200_000.0, 200_000.0)]
    assert "full grid" in [t.get_text() for t in ax.texts]
    legend = "\n".join(t.get_text() for t in fig.legends[0].get_texts())
    assert "halving: last 480.2 [470.0, 490.0]" in legend
    assert "full grid: held-out IQM 490.0 [480.0, 495.0]" in legend


def test_anytime_single_point_without_reference_is_linear(tmp_path):
    curve = {"label": "halving", "agent_steps": [5_000], "iqm": [300.0], "ci_low": [280.0], "ci_high": [310.0]}
    fig = search_report._anytime_figure([curve])
    ax = fig.axes[0]
    assert ax.get_xscale() == "linear"
    (line,) = [line for line in ax.get_lines() if line.get_drawstyle() == "steps-post"]
    np.testing.assert_array_equal(line.get_xdata(), [5_000.0])
    low, high = ax.get_xlim()
    assert low == 0 and high > 5_000  # linear cost axis from zero, the lone point inside it
    (bar,) = [c for c in ax.containers if isinstance(c, ErrorbarContainer)]  # its CI, as the band has no width
    np.testing.assert_allclose(bar.lines[2][0].get_segments()[0], [[5_000, 280], [5_000, 310]])
    image = matplotlib.image.imread(plot_anytime(tmp_path / "one.png", [curve], reference=None))
    assert image.shape[:2] == (720, 1200)


def test_anytime_x_axis_is_linear_within_20x():
    curve = {**CURVES[0], "agent_steps": [2_000.0, 9_000.0, 39_000.0]}  # 19.5×
    assert search_report._anytime_figure([curve]).axes[0].get_xscale() == "linear"


@pytest.mark.parametrize(
    "bad, message",
    [
        ({"iqm": [1.0, 2.0]}, "as many points"),
        ({"agent_steps": [3.0, 2.0, 4.0]}, "increasing"),
        ({"agent_steps": [], "iqm": [], "ci_low": [], "ci_high": []}, "at least one"),
    ],
)
def test_anytime_rejects_malformed_curves(bad, message, tmp_path):
    with pytest.raises(ValueError, match=message):
        plot_anytime(tmp_path / "bad.png", [{**CURVES[0], **bad}])
    assert not (tmp_path / "bad.png").exists()


# ------------------------------------------------------------------- report


def test_report_states_winner_heldout_ci_and_cost(tmp_path):
    path = write_report(tmp_path / "out" / "report.md", _info())
    assert path == tmp_path / "out" / "report.md"
    text = path.read_text(encoding="utf-8")
    assert text.startswith("# ")
    searched = _section(text, "What was searched")
    assert "halving" in searched and "`reduction_factor` = `3`" in searched and "`asynchronous` = `false`" in searched
    assert "5 configurations × 4 tuning seeds" in searched
    assert "10, 30, 90 episodes" in searched
    assert "seeds 1,000 to 1,007" in searched
    assert "disjoint" in searched
    won = _section(text, "What won")
    assert "α=0.3 bins=11·11|±2.4" in won
    assert "tuning score at the last rung: 310.4" in won
    assert "held-out IQM: 287.3 [250.1, 302.0]" in won
    assert "held-out mean: 270.0 [240.0, 295.0]" in won
    assert "held-out median: 290.0 [260.0, 305.0]" in won
    assert "success rate: 62.5%" in won
    assert "On 8 held-out seeds" in won
    cost = _section(text, "What it cost")
    assert "search: 25\n" in cost
    assert "held-out evaluation: 1,234,567" in cost
    assert "total: 1,234,592" in cost
    assert "25.0% of the 100 agent-steps" in cost
    assert "wall time: 754.2 s (12.6 min)" in cost
    assert "heldout: 54.2 s" in cost


def test_report_rungs_table_has_one_row_per_rung(tmp_path):
    text = write_report(tmp_path / "report.md", _info()).read_text(encoding="utf-8")
    rows = _table_rows(_section(text, "Rungs"))
    assert [r[1] for r in rows] == ["10", "30", "90"]
    assert [int(r[2]) for r in rows] == [5, 3, 2]  # configurations that reached each rung
    assert [int(r[3]) for r in rows] == [2, 1, 0]  # stopped there
    assert [r[4] for r in rows] == ["40.0", "95.0", "310.4"]  # best score at each rung
    assert rows[2][5].startswith("2: ")


def test_report_lists_configurations_deepest_rung_then_score(tmp_path):
    text = write_report(tmp_path / "report.md", _info()).read_text(encoding="utf-8")
    section = _section(text, "Every configuration")
    rows = _table_rows(section)
    assert [int(r[0]) for r in rows] == [2, 1, 4, 0, 3]
    assert all(len(r) == 6 + len(RUNGS) for r in rows)  # the label's "|" is escaped, not a column break
    assert rows[0][1] == "α=0.3 bins=11·11\\|±2.4"
    assert rows[0][-3:] == ["35.0", "95.0", "310.4"]
    assert rows[3][-2:] == ["n/a", "n/a"]  # not reached
    assert "search.csv" in section
    incumbents = _table_rows(_section(text, "Incumbents"))
    assert [r[0] for r in incumbents] == ["4,000", "23,500"]
    assert incumbents[1][3] == "287.3 [250.1, 302.0]"


def test_report_keeps_the_top_20_and_points_to_search_csv(tmp_path):
    n = 25
    search = pd.DataFrame(
        {
            "config": range(n),
            "label": [f"c{i}" for i in range(n)],
            "bracket": 0,
            "status": "stopped",
            "rung_reached": 10,
            "agent_steps": 100,
            "score_at_10": np.arange(n, dtype=float),
            "score_at_30": math.nan,
            "score_at_90": math.nan,
        }
    )
    text = write_report(tmp_path / "report.md", _info(search=search, configs=n)).read_text(encoding="utf-8")
    section = _section(text, "Every configuration")
    rows = _table_rows(section)
    assert [int(r[0]) for r in rows] == list(range(24, 4, -1))  # the 20 best, best first
    assert "the other 5 are in [search.csv](search.csv)" in section


def test_report_without_grid_cost_or_incumbents(tmp_path):
    text = write_report(tmp_path / "report.md", _info(grid_agent_steps=None, anytime=[])).read_text(encoding="utf-8")
    assert "%" not in _section(text, "What it cost")
    assert "## Incumbents" not in text
    assert "## Every configuration" in text


def test_report_rejects_a_table_without_a_rung_column(tmp_path):
    info = _info(search=_search_table().drop(columns="score_at_30"))
    with pytest.raises(ValueError, match="score_at_30"):
        write_report(tmp_path / "report.md", info)
    assert not (tmp_path / "report.md").exists()
