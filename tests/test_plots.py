"""Tests for cartq_jax.sweep.plots: helpers compute the right numbers, the figures
show them (checked on the matplotlib objects against pandas / scipy), and the
PNGs are written atomically."""

from __future__ import annotations

import contextlib
import dataclasses
import re

import numpy as np
import pandas as pd
import pytest
import scipy.stats
from matplotlib.axes import Axes
from matplotlib.collections import PathCollection, PolyCollection
from matplotlib.colors import to_hex
from matplotlib.figure import Figure
from matplotlib.image import AxesImage
from matplotlib.lines import Line2D
from matplotlib.text import Annotation, Text
from PIL import Image

from cartq_jax import _files, stats
from cartq_jax.sweep import labels as labels_lib
from cartq_jax.sweep import plots

SCHED_LOG = {"schedule": "log", "minimum": 0.1, "divisor": 25.0}
SCHED_LIN = {"schedule": "linear", "start": 1.0, "end": 0.0, "step": 1e-5}
SCHED_EXP = {"schedule": "exponential", "start": 1.0, "end": 0.05, "rate": 0.001}
BOUNDS = ((-2.4, 2.4), (-4.0, 4.0), (-0.2095, 0.2095), (-4.0, 4.0))


def _curves(configs: int, seeds: int, episodes: int, seed: int = 0) -> np.ndarray:
    """Rising synthetic returns; config c learns faster and higher for larger c."""
    rng = np.random.default_rng(seed)
    t = np.arange(episodes)
    out = np.empty((configs, seeds, episodes))
    for c in range(configs):
        ceiling = 150 + 300 * c / max(configs - 1, 1)
        rate = (1 + c) / episodes * 3
        out[c] = ceiling * (1 - np.exp(-rate * t)) + rng.normal(0, 20, (seeds, episodes))
    return np.clip(out, 0, 500)


def _check_png(path, min_size=(400, 300)):
    assert path.exists()
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        assert im.format == "PNG"
        w, h = im.size
        assert w >= min_size[0] and h >= min_size[1]
        assert w <= 4000 and h <= 6000
        # not blank: some dark pixels (text, lines)
        arr = np.asarray(im.convert("L"))
        assert (arr < 100).mean() > 0.001
    assert not [p for p in path.parent.iterdir() if ".tmp" in p.name]
    return w, h


# --------------------------------------------------------------------- labels


@pytest.mark.parametrize(
    ("axis", "value", "text"),
    [
        ("alpha", {"schedule": "constant", "value": 0.1}, "0.1"),
        ("alpha", SCHED_LOG, "log(0.1,25)"),
        ("epsilon", SCHED_LIN, "linear(1,0,1e-05)"),
        ("epsilon", SCHED_EXP, "exponential(1,0.05,0.001)"),
        ("gamma", 0.99, "0.99"),
        ("gamma", 1.0, "1"),
        ("q_init", -0.5, "-0.5"),
        ("bins", (11, 11, 11, 11), "11·11·11·11"),
        ("bins", (1, 1, 6, 12), "1·1·6·12"),
        ("bounds", BOUNDS, "±2.4,±4,±0.2095,±4"),
        ("bounds", ((-1.0, 2.0), (-4.0, 4.0)), "[-1,2],±4"),
        ("bootstrap_terminal", True, "T"),
        ("semi_implicit", False, "F"),
        ("discretizer", {"bins": (1, 1, 6, 12), "bounds": BOUNDS}, "1·1·6·12|±2.4,±4,±0.2095,±4"),
    ],
)
def test_describe_value(axis, value, text):
    assert labels_lib.describe_value(axis, value) == text
    assert " " not in labels_lib.describe_value(axis, value)


def test_describe_value_is_exact():
    a, b = 0.20943951023931953, 0.2094395
    assert labels_lib.describe_value("theta_threshold_radians", a) != labels_lib.describe_value("x", b)
    assert float(labels_lib.describe_value("gamma", a)) == a


def test_short_label():
    config = {
        "alpha": SCHED_LOG,
        "epsilon": SCHED_LIN,
        "gamma": 0.99,
        "bins": (11, 11, 11, 11),
        "bounds": BOUNDS,
        "bootstrap_terminal": True,
        "q_init": 0.0,
    }
    axes = ("alpha", "gamma", "epsilon", "bins", "bootstrap_terminal")
    assert (
        labels_lib.short_label(config, axes) == "α=log(0.1,25) γ=0.99 ε=linear(1,0,1e-05) bins=11·11·11·11 boot_term=T"
    )
    config["alpha"] = {"schedule": "constant", "value": 0.1}
    assert labels_lib.short_label(config, ["alpha"]) == "α=0.1"
    assert labels_lib.short_label(config, ["q_init", "bounds"]) == "Q0=0 bounds=±2.4,±4,±0.2095,±4"
    assert labels_lib.short_label(config, ["discretizer"]) == "disc=11·11·11·11|±2.4,±4,±0.2095,±4"
    assert labels_lib.short_label(config, []) == "default"


def test_short_label_on_expanded_config():
    # Imported here: cartq_jax.sweep.config is being reworked; only this test needs it.
    from cartq_jax.sweep.config import expand
    from experiments.presets import load_preset

    cfg = load_preset("default")
    labels = [labels_lib.short_label(c, cfg.varied) for c in expand(cfg)]
    assert len(set(labels)) == len(labels)  # distinct configs, distinct labels


def test_wrap():
    assert labels_lib.wrap("short", 10) == "short"
    wrapped = labels_lib.wrap("α=0.1 ε=linear(1,0,1e-05) γ=0.99", 12)
    assert all(len(line) <= 18 for line in wrapped.split("\n"))
    assert wrapped.replace("\n", "").replace(" ", "") == "α=0.1ε=linear(1,0,1e-05)γ=0.99"
    assert labels_lib.wrap("abcdefghij", 4) == "abcd\nefgh\nij"  # no break point: hard cut


# ----------------------------------------------------------------- statistics


def test_mean_curve_matches_direct_bootstrap():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(9, 5))
    x[7:, 3:] = np.nan
    x[:, 4] = np.nan
    x[1:, 2] = np.nan  # one valid seed
    point, low, high = stats.mean_curve(x, reps=4000, seed=1)
    np.testing.assert_allclose(point[:2], x.mean(axis=0)[:2])
    np.testing.assert_allclose(point[3], x[:7, 3].mean())
    assert point[2] == low[2] == high[2] == x[0, 2]
    assert np.isnan([point[4], low[4], high[4]]).all()
    for t in (0, 1, 3):
        v = x[~np.isnan(x[:, t]), t]
        lo, hi = stats.bootstrap_ci(v, np.mean, reps=4000, rng=np.random.default_rng(9))
        assert low[t] <= point[t] <= high[t]
        assert abs(low[t] - lo) < 0.15 and abs(high[t] - hi) < 0.15  # same distribution
    again = stats.mean_curve(x, reps=4000, seed=1)
    for a, b in zip((point, low, high), again, strict=True):
        np.testing.assert_array_equal(a, b)


def test_statistic_curves():
    x = _curves(3, 8, 50)
    x[1, :3, 30:] = np.nan
    for statistic in ("iqm", "mean"):
        curves = stats.statistic_curves(x, 10, statistic)
        assert curves.shape == (3, 50)
        sm = stats.rolling_mean(x, 10)
        c, t = 1, 40  # 5 valid seeds
        v = sm[c, 3:, t]
        expect = stats.iqm(v) if statistic == "iqm" else v.mean()
        assert curves[c, t] == pytest.approx(expect)
    with pytest.raises(ValueError, match="statistic"):
        stats.statistic_curves(x, 10, "median")


def test_rank_configs_known_order():
    x = _curves(6, 8, 300)  # config c better for larger c
    perm = np.array([3, 0, 5, 1, 4, 2])
    order, final = stats.rank_configs(x[perm], window=50, statistic="iqm")
    np.testing.assert_array_equal(order, np.argsort(-perm))  # best = where perm is largest
    assert final.shape == (6,)
    assert np.all(np.diff(final[order]) <= 0)
    order_mean, _ = stats.rank_configs(x[perm], window=50, statistic="mean")
    np.testing.assert_array_equal(order_mean, order)


def test_rank_configs_nan_tails_and_empty_config():
    x = np.zeros((4, 3, 20))
    x[0] = 10.0
    x[1, :, :] = 5.0
    x[1, :, 15:] = np.nan  # stopped early, but a 100 is recorded before it stopped
    x[1, :, 10:15] = 100.0
    x[2] = np.nan  # no record at all
    x[3] = 1.0
    order, final = stats.rank_configs(x, window=1, statistic="mean")
    assert list(order) == [1, 0, 3, 2]
    assert final[1] == 100.0 and np.isnan(final[2])


def test_rank_configs_outlier_seed_iqm_vs_mean():
    x = np.full((2, 8, 10), 100.0)
    x[1] = 90.0
    x[1, 0] = 1000.0  # one outlier seed: wins on the mean, not on the IQM
    assert list(stats.rank_configs(x, 5, "iqm")[0]) == [0, 1]
    assert list(stats.rank_configs(x, 5, "mean")[0]) == [1, 0]


def test_sensitivity_table_matches_direct_computation():
    rng = np.random.default_rng(0)
    alphas = ["0.1", "log(0.1,25)"]
    gammas = ["0.99", "1"]
    boots = ["F", "T"]
    grid = [(a, g, b) for a in alphas for g in gammas for b in boots]
    axis_values = {
        "alpha": [a for a, _, _ in grid],
        "gamma": [g for _, g, _ in grid],
        "bootstrap_terminal": [b for _, _, b in grid],
    }
    scores = rng.normal(300, 50, size=(len(grid), 5))
    scores[0, 0] = np.nan  # ignored
    for statistic in ("iqm", "mean"):
        xs, ys, table, counts = stats.sensitivity_table(scores, axis_values, "alpha", "gamma", statistic)
        assert xs == alphas and ys == gammas
        assert table.shape == counts.shape == (2, 2)
        np.testing.assert_array_equal(counts, 2)
        for r, g in enumerate(gammas):
            for c, a in enumerate(alphas):
                sel = [i for i, (aa, gg, _) in enumerate(grid) if aa == a and gg == g]
                v = scores[sel].ravel()
                v = v[~np.isnan(v)]
                expect = stats.iqm(v) if statistic == "iqm" else v.mean()
                assert table[r, c] == pytest.approx(expect)
    # same axis twice: one row, pooled by x only
    xs, ys, table, counts = stats.sensitivity_table(scores, axis_values, "gamma", "gamma")
    assert xs == gammas and ys == ["all"] and table.shape == (1, 2)
    np.testing.assert_array_equal(counts, [[4, 4]])
    v = scores[[i for i, (_, g, _) in enumerate(grid) if g == "1"]].ravel()
    assert table[0, 1] == pytest.approx(stats.iqm(v))


def test_sensitivity_table_first_appearance_order_and_empty_cells():
    axis_values = {"a": ["z", "y", "z"], "b": ["p", "q", "q"]}
    scores = np.array([[1.0, 2.0], [3.0, np.nan], [np.nan, np.nan]])
    xs, ys, table, counts = stats.sensitivity_table(scores, axis_values, "a", "b", "mean")
    assert xs == ["z", "y"] and ys == ["p", "q"]
    np.testing.assert_array_equal(counts, [[1, 0], [1, 1]])
    assert table[0, 0] == 1.5 and table[1, 1] == 3.0
    assert np.isnan(table[0, 1]) and np.isnan(table[1, 0])  # no config / only NaN
    with pytest.raises(KeyError):
        stats.sensitivity_table(scores, axis_values, "a", "nope")
    with pytest.raises(ValueError):
        stats.sensitivity_table(scores[:2], axis_values, "a", "b")


# -------------------------------------------------------------------- figures


def test_learning_curves_png(tmp_path):
    x = _curves(5, 6, 400)
    x[0, :2, 250:] = np.nan  # NaN tails
    x[2] = np.nan  # config without any record
    labels = [f"α={a} γ=0.99 ε=linear(1,0,1e-05) bins=11·11·11·11" for a in range(5)]
    out = plots.save(plots.learning_curves_figure(x, labels, window=50, threshold=475.0), tmp_path / "curves.png")
    assert out == tmp_path / "curves.png"
    w, h = _check_png(out)
    assert (w, h) == (1200, 720)  # 10x6 in at dpi 120
    out = plots.save(plots.learning_curves_figure(x, labels, statistic="mean", highlight=10), tmp_path / "mean.png")
    _check_png(out)


@pytest.mark.parametrize(
    "shape",
    [(1, 1, 50), (1, 5, 50), (3, 1, 50), (2, 4, 1), (2, 3, 5000)],
    ids=lambda s: "x".join(map(str, s)),
)
def test_learning_curves_edge_shapes(tmp_path, shape):
    x = _curves(*shape)
    out = plots.save(
        plots.learning_curves_figure(x, [f"config {i}" for i in range(shape[0])], highlight=2, max_curves=1),
        tmp_path / "sub" / "c.png",
    )
    _check_png(out)


def test_learning_curves_all_nan_and_no_highlight(tmp_path):
    x = np.full((2, 3, 20), np.nan)
    _check_png(plots.save(plots.learning_curves_figure(x, ["a", "b"], threshold=1.0), tmp_path / "a.png"))
    _check_png(
        plots.save(plots.learning_curves_figure(_curves(3, 2, 20), ["a", "b", "c"], highlight=0), tmp_path / "b.png")
    )


def test_learning_curves_validation(tmp_path):
    with pytest.raises(ValueError, match="labels"):
        plots.save(plots.learning_curves_figure(_curves(2, 2, 10), ["a"]), tmp_path / "a.png")
    with pytest.raises(ValueError, match="configs, seeds, episodes"):
        plots.save(plots.learning_curves_figure(np.zeros((2, 10)), ["a", "b"]), tmp_path / "a.png")
    with pytest.raises(ValueError, match="statistic"):
        plots.save(plots.learning_curves_figure(_curves(2, 2, 10), ["a", "b"], statistic="max"), tmp_path / "a.png")
    assert not list(tmp_path.iterdir())


def test_learning_curves_at_default_sweep_size(tmp_path):
    x = _curves(32, 16, 1000)
    path = plots.save(
        plots.learning_curves_figure(x, [f"c{i}" for i in range(32)], threshold=475.0), tmp_path / "c.png"
    )
    with Image.open(path) as img:
        assert img.format == "PNG" and img.size[0] > 600


def test_output_is_deterministic_and_overwrites(tmp_path):
    x = _curves(4, 5, 200)
    a = plots.save(plots.learning_curves_figure(x, list("abcd")), tmp_path / "a.png").read_bytes()
    target = tmp_path / "b.png"
    target.write_bytes(b"old")
    b = plots.save(plots.learning_curves_figure(x, list("abcd")), target).read_bytes()
    assert a == b
    final = x[:, :, -20:].mean(axis=2)
    av = {"k": list("aabb"), "j": list("xyxy")}
    s1 = plots.save(plots.sensitivity_figure(final, av, "k", "j"), tmp_path / "s1.png").read_bytes()
    s2 = plots.save(plots.sensitivity_figure(final, av, "k", "j"), tmp_path / "s2.png").read_bytes()
    assert s1 == s2
    eps = np.where(final > 300, 100.0, np.nan)
    e1 = plots.save(
        plots.episodes_to_threshold_figure(eps, list("abcd"), max_episodes=200, threshold=3), tmp_path / "e1.png"
    )
    e2 = plots.save(
        plots.episodes_to_threshold_figure(eps, list("abcd"), max_episodes=200, threshold=3), tmp_path / "e2.png"
    )
    assert e1.read_bytes() == e2.read_bytes()


def test_sensitivity_png(tmp_path):
    rng = np.random.default_rng(1)
    av = {
        "alpha": ["0.1", "0.1", "log(0.1,25)", "log(0.1,25)"] * 2,
        "epsilon": ["linear(1,0,1e-05)", "exponential(1,0.05,0.001)"] * 4,
        "gamma": ["0.99"] * 8,
    }
    scores = rng.uniform(0, 500, size=(8, 4))
    scores[3] = np.nan
    _check_png(plots.save(plots.sensitivity_figure(scores, av, "epsilon", "alpha"), tmp_path / "s.png"), (500, 300))
    _check_png(plots.save(plots.sensitivity_figure(scores, av, "alpha", "alpha"), tmp_path / "same.png"), (500, 250))
    _check_png(plots.save(plots.sensitivity_figure(scores, av, "gamma", "alpha"), tmp_path / "single.png"), (400, 250))
    _check_png(
        plots.save(
            plots.sensitivity_figure(scores, av, "alpha", "epsilon", statistic="mean", vmin=0, vmax=500),
            tmp_path / "m.png",
        )
    )
    _check_png(
        plots.save(plots.sensitivity_figure(scores[:1, :1], {"a": ["x"]}, "a", "a"), tmp_path / "one.png"), (400, 250)
    )
    _check_png(
        plots.save(plots.sensitivity_figure(np.full((2, 2), np.nan), {"a": ["x", "y"]}, "a", "a"), tmp_path / "nan.png")
    )


def test_episodes_to_threshold_png(tmp_path):
    rng = np.random.default_rng(2)
    n = 32
    eps = rng.uniform(100, 900, size=(n, 16)).round()
    eps[rng.random((n, 16)) < np.linspace(0, 1, n)[:, None]] = np.nan
    eps[-3:] = np.nan
    labels = [f"α=log(0.1,25) ε=linear(1,0,1e-05) γ=0.99 bins=11·11·11·11 boot_term=T #{i}" for i in range(n)]
    _, h = _check_png(
        plots.save(
            plots.episodes_to_threshold_figure(eps, labels, max_episodes=1000, threshold=475), tmp_path / "e.png"
        )
    )
    _, h8 = _check_png(
        plots.save(
            plots.episodes_to_threshold_figure(eps[:8], labels[:8], max_episodes=1000, threshold=475),
            tmp_path / "e8.png",
        )
    )
    assert h > 2 * h8  # height grows with the number of configs
    assert h / n >= 30  # about 0.3 in (36 px) per row at dpi 120
    _check_png(
        plots.save(
            plots.episodes_to_threshold_figure(
                np.full((3, 4), np.nan), ["a", "b", "c"], max_episodes=500, threshold=475
            ),
            tmp_path / "none.png",
        ),
        (400, 250),
    )
    _check_png(
        plots.save(
            plots.episodes_to_threshold_figure(np.array([[42.0]]), ["x"], max_episodes=100, threshold=1),
            tmp_path / "one.png",
        ),
        (400, 250),
    )


def test_atomic_write_cleans_up_on_error(tmp_path, monkeypatch):
    def boom(fig, fname, **kwargs):
        with open(fname, "wb") as f:
            f.write(b"partial")
        raise RuntimeError("disk full")

    monkeypatch.setattr(plots.Figure, "savefig", boom)
    target = tmp_path / "c.png"
    target.write_bytes(b"previous")
    with pytest.raises(RuntimeError, match="disk full"):
        plots.save(plots.learning_curves_figure(_curves(2, 2, 10), ["a", "b"]), target)
    assert target.read_bytes() == b"previous"
    assert [p.name for p in tmp_path.iterdir()] == ["c.png"]


def test_pngs_are_written_through_atomic_path(tmp_path, monkeypatch):
    used = []

    def recording(path):
        with _files.atomic_path(path) as tmp:
            used.append((tmp, path))
            yield tmp

    monkeypatch.setattr(plots, "atomic_path", contextlib.contextmanager(recording))
    x = _curves(2, 3, 20)
    out = [
        plots.save(plots.learning_curves_figure(x, ["a", "b"], window=5, reps=20), tmp_path / "c.png"),
        plots.save(plots.sensitivity_figure(x[:, :, -1], {"k": ["p", "q"]}, "k", "k"), tmp_path / "s.png"),
        plots.save(
            plots.episodes_to_threshold_figure(x[:, :, 0], ["a", "b"], max_episodes=20, threshold=1), tmp_path / "e.png"
        ),
    ]
    assert [path for _, path in used] == out
    assert all(tmp.parent == path.parent and tmp.suffix == ".png" and not tmp.exists() for tmp, path in used)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.png", "e.png", "s.png"]


# ------------------------------------------------------------ figure contents
#
# The expectations below are computed from the inputs with pandas / scipy, not
# with the module's helpers, and compared with what the matplotlib objects of
# the figure hold.


def _trailing_mean(x: np.ndarray, window: int) -> np.ndarray:
    """(..., episodes) -> same shape: pandas' trailing mean of the non-NaN values, NaN where ``x`` is."""
    frame = pd.DataFrame(x.reshape(-1, x.shape[-1]).T)  # (episodes, series)
    smoothed = frame.rolling(window, min_periods=1).mean().where(frame.notna())
    return smoothed.to_numpy().T.reshape(x.shape)


def _across_seeds(smoothed: np.ndarray, statistic: str) -> np.ndarray:
    """(configs, seeds, episodes) -> (configs, episodes): scipy's IQM, or the mean, of the seeds with a value."""

    def one(v: np.ndarray) -> float:
        v = v[~np.isnan(v)]
        if v.size == 0:
            return np.nan
        return scipy.stats.trim_mean(v, 0.25) if statistic == "iqm" else v.mean()

    return np.apply_along_axis(one, 1, smoothed)


def _last_valid(curves: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(configs, episodes) -> per config the last non-NaN value and its 0-based episode (NaN, -1 if none)."""
    final, last = [], []
    for row in curves:
        i = pd.Series(row).last_valid_index()
        final.append(np.nan if i is None else row[i])
        last.append(-1 if i is None else i)
    return np.array(final), np.array(last)


def _band(poly: PolyCollection) -> pd.DataFrame:
    """The (low, high) of a fill_between band at each x, from its polygon vertices."""
    vertices = np.concatenate([path.vertices for path in poly.get_paths()])  # (points, 2)
    return pd.DataFrame(vertices, columns=["x", "y"]).groupby("x")["y"].agg(low="min", high="max")


def _title(ax: Axes, text: str) -> Text:
    """The title (centre, left or right) of ``ax`` whose text is ``text`` up to line breaks."""
    (title,) = [
        t
        for t in ax.get_children()
        if isinstance(t, Text) and t.get_text() and re.sub(r"\s", "", t.get_text()) == re.sub(r"\s", "", text)
    ]
    return title


@dataclasses.dataclass
class _Ranked:
    """A learning-curves figure and what it should show, computed independently."""

    fig: Figure
    labels: list[str]
    smoothed: np.ndarray  # (configs, seeds, episodes)
    curves: np.ndarray  # (configs, episodes)
    final: np.ndarray  # (configs,)
    last: np.ndarray  # (configs,), 0-based
    ranking: list[int]  # configurations, best first
    reps: int
    seed: int

    def highlighted(self) -> list[Line2D]:
        """The coloured curves, best first."""
        lines = [line for line in self.fig.axes[0].get_lines() if line.get_label().startswith("#")]
        return sorted(lines, key=lambda line: int(line.get_label()[1:].split()[0]))


@pytest.fixture(scope="module")
def ranked() -> _Ranked:
    x = _curves(5, 6, 400)[[2, 4, 0, 3, 1]]  # the best configuration is not the last index
    x[1, :2, 250:] = np.nan  # two seeds of the best one stop early
    x[3] = np.nan  # a configuration without any record
    labels = [f"cfg-{c}" for c in range(5)]
    window, reps, seed = 50, 2000, 3
    fig = plots.learning_curves_figure(x, labels, window=window, threshold=475.0, reps=reps, seed=seed)
    smoothed = _trailing_mean(x, window)
    curves = _across_seeds(smoothed, "iqm")
    np.testing.assert_allclose(stats.statistic_curves(x, window), curves, rtol=1e-12, equal_nan=True)
    final, last = _last_valid(curves)
    ranking = pd.Series(final).sort_values(ascending=False, na_position="last", kind="stable").index.tolist()
    assert ranking == [1, 0, 4, 2, 3]  # by construction of the data; 3 has no record
    return _Ranked(fig, labels, smoothed, curves, final, last, ranking, reps, seed)


def test_learning_curves_figure_lines_legend_and_threshold(ranked):
    ax = ranked.fig.axes[0]
    highlighted = ranked.highlighted()
    assert len(highlighted) == 3
    for rank, (line, c) in enumerate(zip(highlighted, ranked.ranking[:3], strict=True)):
        assert line.get_label().startswith(f"#{rank + 1}  final {ranked.final[c]:.0f} (CI ")
        assert line.get_label().endswith(f":  {ranked.labels[c]}")
        np.testing.assert_array_equal(line.get_xdata(), np.arange(1, 401))
        np.testing.assert_allclose(line.get_ydata(), ranked.curves[c], rtol=1e-12)
        (dot,) = [d for d in ax.get_lines() if d.get_marker() == "o" and d.get_color() == line.get_color()]
        assert (dot.get_xdata()[0], dot.get_ydata()[0]) == (ranked.last[c] + 1, pytest.approx(ranked.final[c]))
    (grey,) = [line for line in ax.get_lines() if line.get_color() == "0.6" and len(line.get_xdata())]
    np.testing.assert_allclose(grey.get_ydata(), ranked.curves[ranked.ranking[3]], rtol=1e-12)
    (threshold,) = [line for line in ax.get_lines() if line.get_label() == "threshold 475"]
    np.testing.assert_array_equal(threshold.get_ydata(), [475.0, 475.0])
    assert threshold.get_linestyle() == "--"
    assert ax.get_ylim()[1] > 475.0  # the threshold line is inside the axes
    legend = [t.get_text() for t in ranked.fig.legends[0].get_texts()]
    assert legend == [line.get_label() for line in highlighted] + [
        "other configurations (1 of 2 shown; 1 without any recorded episode)",
        "threshold 475",
    ]


def test_learning_curves_figure_bands_match_the_bootstrap(ranked):
    bands = [c for c in ranked.fig.axes[0].collections if isinstance(c, PolyCollection)]
    assert len(bands) == 3  # the highlighted configurations only
    for line, c in zip(ranked.highlighted(), ranked.ranking[:3], strict=True):
        (poly,) = [p for p in bands if to_hex(p.get_facecolor()[0]) == to_hex(line.get_color())]
        band = _band(poly)
        np.testing.assert_array_equal(band.index, np.arange(1, 401))
        _, low, high = stats.iqm_curve(ranked.smoothed[c], reps=ranked.reps, seed=ranked.seed)
        np.testing.assert_allclose(band["low"], low, rtol=1e-12)
        np.testing.assert_allclose(band["high"], high, rtol=1e-12)
        assert (band["low"] <= ranked.curves[c] + 1e-9).all() and (ranked.curves[c] <= band["high"] + 1e-9).all()
        # The band's final values against scipy's own percentile bootstrap of the IQM there.
        v = ranked.smoothed[c, :, ranked.last[c]]
        ci = scipy.stats.bootstrap(
            (v[~np.isnan(v)],),
            lambda s, axis: scipy.stats.trim_mean(s, 0.25, axis=axis),
            n_resamples=ranked.reps,
            method="percentile",
            rng=np.random.default_rng(11),
        ).confidence_interval
        lo, hi = band["low"].iloc[ranked.last[c]], band["high"].iloc[ranked.last[c]]
        assert abs(lo - ci.low) <= 0.2 * (hi - lo) and abs(hi - ci.high) <= 0.2 * (hi - lo)
        assert f"(CI {lo:.0f}–{hi:.0f})" in line.get_label()


def test_learning_curves_figure_subsamples_long_runs_after_the_statistics():
    x = _curves(3, 4, 5000, seed=1)
    x[2, :, 4322:] = np.nan  # the best one's last record, episode 4322, is off the even drawing grid
    window, reps, seed = 100, 300, 5
    fig = plots.learning_curves_figure(
        x, ["a", "b", "c"], window=window, statistic="mean", highlight=1, max_curves=1, reps=reps, seed=seed
    )
    ax = fig.axes[0]
    smoothed = _trailing_mean(x, window)  # (configs, seeds, episodes)
    curves = _across_seeds(smoothed, "mean")  # (configs, episodes)
    (best,) = [line for line in ax.get_lines() if line.get_label().startswith("#1  final")]
    assert best.get_label().endswith(":  c")
    episodes = np.asarray(best.get_xdata())
    assert episodes[0] == 1 and episodes[-1] == 5000 and 4322 in episodes
    assert np.all(np.diff(episodes) > 0) and len(episodes) <= plots.MAX_POINTS + 3
    np.testing.assert_allclose(best.get_ydata(), curves[2, episodes - 1], rtol=1e-12, equal_nan=True)
    (dot,) = [d for d in ax.get_lines() if d.get_marker() == "o"]
    assert dot.get_xdata()[0] == 4322
    (grey,) = [line for line in ax.get_lines() if line.get_color() == "0.6" and len(line.get_xdata())]
    np.testing.assert_array_equal(grey.get_xdata(), episodes)
    np.testing.assert_allclose(grey.get_ydata(), curves[1, episodes - 1], rtol=1e-12)
    (poly,) = [c for c in ax.collections if isinstance(c, PolyCollection)]
    band = _band(poly)  # only where the curve is finite
    _, low, high = stats.mean_curve(smoothed[2][:, episodes - 1], reps=reps, seed=seed)
    finite = np.isfinite(low)
    np.testing.assert_array_equal(band.index, episodes[finite])
    np.testing.assert_allclose(band["low"], low[finite], rtol=1e-12)
    np.testing.assert_allclose(band["high"], high[finite], rtol=1e-12)
    assert "other configurations (1 of 2 shown)" in [t.get_text() for t in fig.legends[0].get_texts()]
    assert "MEAN over seeds of the 100-episode mean" in ax.get_ylabel()


def _sensitivity_grid() -> tuple[np.ndarray, dict[str, list[str]]]:
    """12 configurations of (alpha, gamma, boot) x 5 seeds, with missing agents, configurations and cells."""
    rng = np.random.default_rng(5)
    grid = [(a, g, b) for a in ("0.1", "log(0.1,25)", "0.5") for g in ("0.99", "1") for b in ("F", "T")]
    grid = [cfg for cfg in grid if cfg[:2] != ("0.5", "1")]  # a cell without any configuration
    scores = rng.uniform(100, 500, size=(len(grid), 5))
    scores[0, :2] = np.nan  # missing agents are skipped
    scores[1] = np.nan  # a configuration without any score
    scores[[i for i, cfg in enumerate(grid) if cfg[:2] == ("0.5", "0.99")]] = np.nan  # a cell without scores
    names = ("alpha", "gamma", "bootstrap_terminal")
    return scores, {name: [cfg[i] for cfg in grid] for i, name in enumerate(names)}


def _agents(scores: np.ndarray, axis_values: dict[str, list[str]]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(one row per configuration, one row per agent with a score)."""
    configs = pd.DataFrame(axis_values)
    agents = configs.loc[configs.index.repeat(scores.shape[1])].assign(score=scores.ravel())
    return configs, agents.dropna(subset=["score"])


def _cell_texts(ax: Axes) -> dict[tuple[int, int], tuple[str, str]]:
    """(column, row) -> (bold value text, count text) of the heatmap annotations."""
    cells: dict[tuple[int, int], dict[str, str]] = {}
    for a in ax.texts:
        if isinstance(a, Annotation):
            cells.setdefault(tuple(a.xy), {})["value" if a.get_fontweight() == "bold" else "count"] = a.get_text()
    return {xy: (texts["value"], texts["count"]) for xy, texts in cells.items()}


def _check_cell(value_text: str, count_text: str, expected: float, count: int) -> None:
    if np.isnan(expected):
        assert value_text == "no data"
    else:
        assert re.fullmatch(r"\d+", value_text) and abs(int(value_text) - expected) <= 0.5
    assert count_text == f"{count} config{'s' * (count != 1)}"


@pytest.mark.parametrize("statistic", ["iqm", "mean"])
def test_sensitivity_figure_cells_match_a_pandas_pivot(statistic):
    scores, axis_values = _sensitivity_grid()
    fig = plots.sensitivity_figure(scores, axis_values, "alpha", "gamma", statistic=statistic)
    ax = fig.axes[0]
    configs, agents = _agents(scores, axis_values)
    rows, columns = pd.unique(configs["gamma"]), pd.unique(configs["alpha"])
    aggfunc = stats.iqm if statistic == "iqm" else "mean"
    expected = agents.pivot_table(index="gamma", columns="alpha", values="score", aggfunc=aggfunc)
    expected = expected.reindex(index=rows, columns=columns)  # rows and columns in order of first appearance
    counts = pd.crosstab(configs["gamma"], configs["alpha"]).reindex(index=rows, columns=columns, fill_value=0)
    assert expected.isna().sum().sum() == 2 and counts.loc["1", "0.5"] == 0  # data sanity

    (image,) = ax.get_images()
    assert isinstance(image, AxesImage)
    cells = image.get_array()  # (rows, columns), masked where there is no data
    np.testing.assert_allclose(cells.filled(np.nan), expected.to_numpy(), rtol=1e-12, equal_nan=True)
    np.testing.assert_array_equal(np.ma.getmaskarray(cells), expected.isna().to_numpy())
    assert (image.norm.vmin, image.norm.vmax) == pytest.approx((np.nanmin(expected), np.nanmax(expected)))
    assert [t.get_text() for t in ax.get_xticklabels()] == list(columns)
    assert [t.get_text() for t in ax.get_yticklabels()] == list(rows)
    assert (ax.get_xlabel(), ax.get_ylabel()) == (labels_lib.AXIS_NAMES["alpha"], labels_lib.AXIS_NAMES["gamma"])
    texts = _cell_texts(ax)
    assert len(texts) == expected.size
    for r in range(len(rows)):
        for c in range(len(columns)):
            _check_cell(*texts[(c, r)], expected.iat[r, c], int(counts.iat[r, c]))
    assert fig.axes[1].get_ylabel() == f"final return, {statistic.upper()} over agents"  # the colorbar

    fixed = plots.sensitivity_figure(scores, axis_values, "alpha", "gamma", vmin=0, vmax=500).get_axes()[0]
    assert (fixed.get_images()[0].norm.vmin, fixed.get_images()[0].norm.vmax) == (0.0, 500.0)


def test_sensitivity_figure_one_row_pools_by_one_axis():
    scores, axis_values = _sensitivity_grid()
    ax = plots.sensitivity_figure(scores, axis_values, "alpha", "alpha").axes[0]
    configs, agents = _agents(scores, axis_values)
    columns = pd.unique(configs["alpha"])
    expected = agents.groupby("alpha")["score"].agg(stats.iqm).reindex(columns)
    counts = configs["alpha"].value_counts().reindex(columns)
    cells = ax.get_images()[0].get_array()
    assert cells.shape == (1, len(columns))
    np.testing.assert_allclose(cells.filled(np.nan)[0], expected.to_numpy(), rtol=1e-12, equal_nan=True)
    assert [t.get_text() for t in ax.get_yticklabels()] == ["all configurations"]
    texts = _cell_texts(ax)
    for c in range(len(columns)):
        _check_cell(*texts[(c, 0)], expected.iat[c], int(counts.iat[c]))


def test_episodes_to_threshold_figure_rows_points_medians_and_counts():
    rng = np.random.default_rng(7)
    n_cfg, n_seeds = 9, 6
    eps = rng.uniform(50, 950, size=(n_cfg, n_seeds)).round()
    eps[rng.random(eps.shape) < 0.3] = np.nan
    eps[[4, 7]] = np.nan  # never reached
    eps[2, 1:] = np.nan  # reached by one seed
    labels = [f"config {c}" for c in range(n_cfg)]
    ax = plots.episodes_to_threshold_figure(eps, labels, max_episodes=1000, threshold=475).axes[0]

    frame = pd.DataFrame(eps, index=labels)  # (configs, seeds)
    table = pd.DataFrame({"k": frame.notna().sum(axis=1), "median": frame.median(axis=1), "index": range(n_cfg)})
    table["none"] = table["k"] == 0
    rows = table.sort_values(["none", "median", "k", "index"], ascending=[True, True, False, True]).index.tolist()
    assert [t.get_text() for t in ax.get_yticklabels()] == rows
    (right,) = ax.child_axes
    assert [t.get_text() for t in right.get_yticklabels()] == [f"{table.k[c]}/{n_seeds} reached" for c in rows]
    assert table["k"].sum() == np.isfinite(eps).sum()

    never = [t for t in ax.texts if t.get_text() == "never reached"]
    assert sorted(t.get_position()[1] for t in never) == [rows.index("config 4"), rows.index("config 7")]
    medians = [line for line in ax.get_lines() if line.get_color() == "#d62728"]
    assert len(medians) == n_cfg - 2
    for line in medians:
        row = round(float(np.mean(line.get_ydata())))
        assert line.get_xdata()[0] == line.get_xdata()[1] == pytest.approx(table["median"][rows[row]])
    (dots,) = [c for c in ax.collections if isinstance(c, PathCollection)]  # every seed's dot, row after row
    xy = np.asarray(dots.get_offsets())  # (seeds that reached it, 2)
    row_of = np.round(xy[:, 1]).astype(int)
    assert len(xy) == table["k"].sum() and np.all(np.abs(xy[:, 1] - row_of) <= 0.22)
    assert np.all(np.diff(row_of) >= 0)  # drawn row after row, top first
    assert sorted(set(row_of)) == [r for r, c in enumerate(rows) if table.k[c] > 0]
    for row in set(row_of):
        np.testing.assert_array_equal(np.sort(xy[row_of == row, 0]), np.sort(frame.loc[rows[row]].dropna().to_numpy()))
    assert ax.get_ylim() == (n_cfg - 0.5, -0.5)  # first row on top
    assert [line.get_xdata()[0] for line in ax.get_lines() if line.get_linestyle() == ":"] == [1000]


def test_episodes_to_threshold_figure_when_no_seed_reached():
    ax = plots.episodes_to_threshold_figure(
        np.full((3, 4), np.nan), ["a", "b", "c"], max_episodes=500, threshold=475
    ).axes[0]
    assert [t.get_text() for t in ax.child_axes[0].get_yticklabels()] == ["0/4 reached"] * 3
    assert [t.get_text() for t in ax.texts] == ["No seed of any configuration reached 475\nwithin 500 episodes"]
    assert not [c for c in ax.collections if isinstance(c, PathCollection)]


# --------------------------------------------------------------------- titles

_DISCRETIZERS = ["11·11·11·11|±2.4,±4,±0.2095,±4", "1·1·6·12|±4.8,±0.5,±0.418879,±0.872665"]


def _figure_titled(kind: str, title: str | None) -> Figure:
    if kind == "learning_curves":
        return plots.learning_curves_figure(_curves(3, 2, 30), ["a", "b", "c"], window=5, reps=50, title=title)
    if kind == "sensitivity":  # the tiny preset's axes: its title used to be cut at the right edge
        axis_values = {
            "alpha": ["0.1", "log(0.1,25)"] * 2,
            "discretizer": [_DISCRETIZERS[0]] * 2 + [_DISCRETIZERS[1]] * 2,
        }
        scores = np.random.default_rng(0).uniform(0, 500, (4, 2))
        return plots.sensitivity_figure(scores, axis_values, "alpha", "discretizer", title=title)
    eps = np.array([[10.0, np.nan], [20.0, 30.0]])
    return plots.episodes_to_threshold_figure(eps, ["a", "b"], max_episodes=50, threshold=475, title=title)


KINDS = ("learning_curves", "sensitivity", "episodes_to_threshold")


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize(
    "title",
    [
        "Final 10-episode mean return (IQM over seeds and other axes)",  # write_plots' sensitivity title
        "Mean reward over the last 100 episodes (16 seeds, 95% CI), paper's rules;\n"
        "a seed that has crossed the threshold is held at its final value",  # write_paper_outputs' title
        "A title far too long for any of the figures " * 6,
        "no_break_point_in_this_title_" * 8,
    ],
    ids=["sweep", "paper", "long", "unbroken"],
)
def test_titles_lie_within_the_figure(kind, title):
    fig = _figure_titled(kind, title)
    ax = fig.axes[0]
    text = _title(ax, title)  # all of the title's characters are still there
    fig.canvas.draw()
    box = text.get_window_extent(fig.canvas.get_renderer())
    assert fig.bbox.x0 <= box.x0 and box.x1 <= fig.bbox.x1, (box, fig.bbox)
    assert fig.bbox.y0 <= box.y0 and box.y1 <= fig.bbox.y1, (box, fig.bbox)
    assert box.y0 >= ax.get_window_extent(fig.canvas.get_renderer()).y1  # above the axes, not over them
    if "\n" in title:  # a given line break is kept
        assert "rules;\na seed" in text.get_text()


DEFAULT_TITLES = {
    "learning_curves": "Learning curves: 3 configurations × 2 seeds",
    "sensitivity": "Sensitivity of the final return to discretizer × alpha",
    "episodes_to_threshold": "Episodes to reach the threshold 475",
}


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("title", [None, "short"], ids=["default", "short"])
def test_titles_that_fit_are_not_wrapped(kind, title):
    expected = DEFAULT_TITLES[kind] if title is None else title
    assert _title(_figure_titled(kind, title).axes[0], expected).get_text() == expected
