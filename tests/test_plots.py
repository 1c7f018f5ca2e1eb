"""Tests for experiments.plots: figures are valid PNGs, helpers compute the right numbers."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from cartq_jax import stats
from experiments import plots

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
    assert plots.describe_value(axis, value) == text
    assert " " not in plots.describe_value(axis, value)


def test_describe_value_is_exact():
    a, b = 0.20943951023931953, 0.2094395
    assert plots.describe_value("theta_threshold_radians", a) != plots.describe_value("x", b)
    assert float(plots.describe_value("gamma", a)) == a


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
    assert plots.short_label(config, axes) == "α=log(0.1,25) γ=0.99 ε=linear(1,0,1e-05) bins=11·11·11·11 boot_term=T"
    config["alpha"] = {"schedule": "constant", "value": 0.1}
    assert plots.short_label(config, ["alpha"]) == "α=0.1"
    assert plots.short_label(config, ["q_init", "bounds"]) == "Q0=0 bounds=±2.4,±4,±0.2095,±4"
    assert plots.short_label(config, ["discretizer"]) == "disc=11·11·11·11|±2.4,±4,±0.2095,±4"
    assert plots.short_label(config, []) == "default"


def test_short_label_on_expanded_config():
    from experiments.config import expand, load_preset

    cfg = load_preset("default")
    labels = [plots.short_label(c, cfg.varied) for c in expand(cfg)]
    assert len(set(labels)) == len(labels)  # distinct configs, distinct labels


def test_wrap():
    assert plots._wrap("short", 10) == "short"
    wrapped = plots._wrap("α=0.1 ε=linear(1,0,1e-05) γ=0.99", 12)
    assert all(len(line) <= 18 for line in wrapped.split("\n"))
    assert wrapped.replace("\n", "").replace(" ", "") == "α=0.1ε=linear(1,0,1e-05)γ=0.99"
    assert plots._wrap("abcdefghij", 4) == "abcd\nefgh\nij"  # no break point: hard cut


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
        curves = plots.statistic_curves(x, 10, statistic)
        assert curves.shape == (3, 50)
        sm = stats.rolling_mean(x, 10)
        c, t = 1, 40  # 5 valid seeds
        v = sm[c, 3:, t]
        expect = stats.iqm(v) if statistic == "iqm" else v.mean()
        assert curves[c, t] == pytest.approx(expect)
    with pytest.raises(ValueError, match="statistic"):
        plots.statistic_curves(x, 10, "median")


def test_rank_configs_known_order():
    x = _curves(6, 8, 300)  # config c better for larger c
    perm = np.array([3, 0, 5, 1, 4, 2])
    order, final = plots.rank_configs(x[perm], window=50, statistic="iqm")
    np.testing.assert_array_equal(order, np.argsort(-perm))  # best = where perm is largest
    assert final.shape == (6,)
    assert np.all(np.diff(final[order]) <= 0)
    order_mean, _ = plots.rank_configs(x[perm], window=50, statistic="mean")
    np.testing.assert_array_equal(order_mean, order)


def test_rank_configs_nan_tails_and_empty_config():
    x = np.zeros((4, 3, 20))
    x[0] = 10.0
    x[1, :, :] = 5.0
    x[1, :, 15:] = np.nan  # stopped early, but a 100 is recorded before it stopped
    x[1, :, 10:15] = 100.0
    x[2] = np.nan  # no record at all
    x[3] = 1.0
    order, final = plots.rank_configs(x, window=1, statistic="mean")
    assert list(order) == [1, 0, 3, 2]
    assert final[1] == 100.0 and np.isnan(final[2])


def test_rank_configs_outlier_seed_iqm_vs_mean():
    x = np.full((2, 8, 10), 100.0)
    x[1] = 90.0
    x[1, 0] = 1000.0  # one outlier seed: wins on the mean, not on the IQM
    assert list(plots.rank_configs(x, 5, "iqm")[0]) == [0, 1]
    assert list(plots.rank_configs(x, 5, "mean")[0]) == [1, 0]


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
        xs, ys, table, counts = plots.sensitivity_table(scores, axis_values, "alpha", "gamma", statistic)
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
    xs, ys, table, counts = plots.sensitivity_table(scores, axis_values, "gamma", "gamma")
    assert xs == gammas and ys == ["all"] and table.shape == (1, 2)
    np.testing.assert_array_equal(counts, [[4, 4]])
    v = scores[[i for i, (_, g, _) in enumerate(grid) if g == "1"]].ravel()
    assert table[0, 1] == pytest.approx(stats.iqm(v))


def test_sensitivity_table_first_appearance_order_and_empty_cells():
    axis_values = {"a": ["z", "y", "z"], "b": ["p", "q", "q"]}
    scores = np.array([[1.0, 2.0], [3.0, np.nan], [np.nan, np.nan]])
    xs, ys, table, counts = plots.sensitivity_table(scores, axis_values, "a", "b", "mean")
    assert xs == ["z", "y"] and ys == ["p", "q"]
    np.testing.assert_array_equal(counts, [[1, 0], [1, 1]])
    assert table[0, 0] == 1.5 and table[1, 1] == 3.0
    assert np.isnan(table[0, 1]) and np.isnan(table[1, 0])  # no config / only NaN
    with pytest.raises(KeyError):
        plots.sensitivity_table(scores, axis_values, "a", "nope")
    with pytest.raises(ValueError):
        plots.sensitivity_table(scores[:2], axis_values, "a", "b")


# -------------------------------------------------------------------- figures


def test_learning_curves_png(tmp_path):
    x = _curves(5, 6, 400)
    x[0, :2, 250:] = np.nan  # NaN tails
    x[2] = np.nan  # config without any record
    labels = [f"α={a} γ=0.99 ε=linear(1,0,1e-05) bins=11·11·11·11" for a in range(5)]
    out = plots.plot_learning_curves(tmp_path / "curves.png", x, labels, window=50, threshold=475.0)
    assert out == tmp_path / "curves.png"
    w, h = _check_png(out)
    assert (w, h) == (1200, 720)  # 10x6 in at dpi 120
    out = plots.plot_learning_curves(tmp_path / "mean.png", x, labels, statistic="mean", highlight=10)
    _check_png(out)


@pytest.mark.parametrize(
    "shape",
    [(1, 1, 50), (1, 5, 50), (3, 1, 50), (2, 4, 1), (2, 3, 5000)],
    ids=lambda s: "x".join(map(str, s)),
)
def test_learning_curves_edge_shapes(tmp_path, shape):
    x = _curves(*shape)
    out = plots.plot_learning_curves(
        tmp_path / "sub" / "c.png", x, [f"config {i}" for i in range(shape[0])], highlight=2, max_curves=1
    )
    _check_png(out)


def test_learning_curves_all_nan_and_no_highlight(tmp_path):
    x = np.full((2, 3, 20), np.nan)
    _check_png(plots.plot_learning_curves(tmp_path / "a.png", x, ["a", "b"], threshold=1.0))
    _check_png(plots.plot_learning_curves(tmp_path / "b.png", _curves(3, 2, 20), ["a", "b", "c"], highlight=0))


def test_learning_curves_validation(tmp_path):
    with pytest.raises(ValueError, match="labels"):
        plots.plot_learning_curves(tmp_path / "a.png", _curves(2, 2, 10), ["a"])
    with pytest.raises(ValueError, match="configs, seeds, episodes"):
        plots.plot_learning_curves(tmp_path / "a.png", np.zeros((2, 10)), ["a", "b"])
    with pytest.raises(ValueError, match="statistic"):
        plots.plot_learning_curves(tmp_path / "a.png", _curves(2, 2, 10), ["a", "b"], statistic="max")
    assert not list(tmp_path.iterdir())


def test_learning_curves_at_default_sweep_size(tmp_path):
    x = _curves(32, 16, 1000)
    path = plots.plot_learning_curves(tmp_path / "c.png", x, [f"c{i}" for i in range(32)], threshold=475.0)
    with Image.open(path) as img:
        assert img.format == "PNG" and img.size[0] > 600


def test_output_is_deterministic_and_overwrites(tmp_path):
    x = _curves(4, 5, 200)
    a = plots.plot_learning_curves(tmp_path / "a.png", x, list("abcd")).read_bytes()
    target = tmp_path / "b.png"
    target.write_bytes(b"old")
    b = plots.plot_learning_curves(target, x, list("abcd")).read_bytes()
    assert a == b
    final = x[:, :, -20:].mean(axis=2)
    av = {"k": list("aabb"), "j": list("xyxy")}
    s1 = plots.plot_sensitivity(tmp_path / "s1.png", final, av, "k", "j").read_bytes()
    s2 = plots.plot_sensitivity(tmp_path / "s2.png", final, av, "k", "j").read_bytes()
    assert s1 == s2
    eps = np.where(final > 300, 100.0, np.nan)
    e1 = plots.plot_episodes_to_threshold(tmp_path / "e1.png", eps, list("abcd"), max_episodes=200, threshold=3)
    e2 = plots.plot_episodes_to_threshold(tmp_path / "e2.png", eps, list("abcd"), max_episodes=200, threshold=3)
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
    _check_png(plots.plot_sensitivity(tmp_path / "s.png", scores, av, "epsilon", "alpha"), (500, 300))
    _check_png(plots.plot_sensitivity(tmp_path / "same.png", scores, av, "alpha", "alpha"), (500, 250))
    _check_png(plots.plot_sensitivity(tmp_path / "single.png", scores, av, "gamma", "alpha"), (400, 250))
    _check_png(
        plots.plot_sensitivity(tmp_path / "m.png", scores, av, "alpha", "epsilon", statistic="mean", vmin=0, vmax=500)
    )
    _check_png(plots.plot_sensitivity(tmp_path / "one.png", scores[:1, :1], {"a": ["x"]}, "a", "a"), (400, 250))
    _check_png(plots.plot_sensitivity(tmp_path / "nan.png", np.full((2, 2), np.nan), {"a": ["x", "y"]}, "a", "a"))


def test_episodes_to_threshold_png(tmp_path):
    rng = np.random.default_rng(2)
    n = 32
    eps = rng.uniform(100, 900, size=(n, 16)).round()
    eps[rng.random((n, 16)) < np.linspace(0, 1, n)[:, None]] = np.nan
    eps[-3:] = np.nan
    labels = [f"α=log(0.1,25) ε=linear(1,0,1e-05) γ=0.99 bins=11·11·11·11 boot_term=T #{i}" for i in range(n)]
    _, h = _check_png(
        plots.plot_episodes_to_threshold(tmp_path / "e.png", eps, labels, max_episodes=1000, threshold=475)
    )
    _, h8 = _check_png(
        plots.plot_episodes_to_threshold(tmp_path / "e8.png", eps[:8], labels[:8], max_episodes=1000, threshold=475)
    )
    assert h > 2 * h8  # height grows with the number of configs
    assert h / n >= 30  # about 0.3 in (36 px) per row at dpi 120
    _check_png(
        plots.plot_episodes_to_threshold(
            tmp_path / "none.png", np.full((3, 4), np.nan), ["a", "b", "c"], max_episodes=500, threshold=475
        ),
        (400, 250),
    )
    _check_png(
        plots.plot_episodes_to_threshold(
            tmp_path / "one.png", np.array([[42.0]]), ["x"], max_episodes=100, threshold=1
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
        plots.plot_learning_curves(target, _curves(2, 2, 10), ["a", "b"])
    assert target.read_bytes() == b"previous"
    assert [p.name for p in tmp_path.iterdir()] == ["c.png"]
