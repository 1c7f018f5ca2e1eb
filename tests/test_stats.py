"""Tests for cartq_jax.stats: IQM, stratified bootstrap CIs, summaries, curves."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.stats
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from cartq_jax.stats import bootstrap_ci, iqm, iqm_curve, rolling_mean, summarize

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


def _close(a, b, scale):
    """Equality up to summation-order rounding (rtol 1e-12, atol relative to data scale)."""
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * max(1.0, scale))


# --------------------------------------------------------------------------- iqm


@pytest.mark.parametrize("n", range(1, 70))
def test_iqm_matches_trim_mean_every_small_n(n):
    rng = np.random.default_rng(n)
    for x in (rng.normal(size=n), rng.integers(0, 4, size=n).astype(float)):  # with ties
        _close(iqm(x), scipy.stats.trim_mean(x, 0.25, axis=None), np.abs(x).max())


@given(hnp.arrays(np.float64, st.integers(1, 300), elements=finite))
@settings(max_examples=150, deadline=None)
def test_iqm_matches_trim_mean_hypothesis(x):
    _close(iqm(x), scipy.stats.trim_mean(x, 0.25, axis=None), np.abs(x).max())


@given(
    hnp.arrays(np.float64, hnp.array_shapes(min_dims=2, max_dims=3, min_side=1, max_side=9), elements=finite),
    st.data(),
)
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_iqm_axis_matches_trim_mean(x, data):
    axis = data.draw(st.integers(-x.ndim, x.ndim - 1))
    scale = np.abs(x).max()
    _close(iqm(x, axis=axis), scipy.stats.trim_mean(x, 0.25, axis=axis), scale)
    _close(iqm(x), scipy.stats.trim_mean(x, 0.25, axis=None), scale)
    # Tuple axis == trim_mean over those axes flattened together.
    moved = np.moveaxis(x, (-2, -1), (0, 1)).reshape(x.shape[-2] * x.shape[-1], -1)
    _close(iqm(x, axis=(-2, -1)), scipy.stats.trim_mean(moved, 0.25, axis=0).reshape(x.shape[:-2]), scale)


def test_iqm_known_values_and_return_types():
    assert iqm([1.0, 2.0, 3.0, 4.0]) == 2.5
    assert iqm([1, 2, 3, 4, 5, 6, 7, 1000]) == 4.5  # robust to the outlier
    assert iqm([7.0]) == 7.0
    assert isinstance(iqm([1.0, 2.0]), float)
    out = iqm(np.arange(12.0).reshape(3, 4), axis=1)
    assert isinstance(out, np.ndarray)
    np.testing.assert_allclose(out, [1.5, 5.5, 9.5])


def test_iqm_nan_and_empty():
    assert math.isnan(iqm([1.0, 2.0, 3.0, np.nan]))  # NaN would be trimmed by position: must propagate
    assert math.isnan(iqm([]))
    out = iqm(np.array([[1.0, np.nan], [2.0, 3.0]]), axis=0)
    assert out[0] == 1.5 and math.isnan(out[1])
    with pytest.raises(ValueError):
        iqm(np.ones((2, 2)), axis=2)
    with pytest.raises(ValueError):
        iqm(np.ones((2, 2)), axis=(0, -2))


# ----------------------------------------------------------------- bootstrap_ci

STATS = {"mean": np.mean, "median": np.median, "iqm": iqm}


@pytest.mark.parametrize("name", list(STATS))
@pytest.mark.parametrize("confidence", [0.95, 0.8])
def test_bootstrap_ci_matches_scipy_percentile(name, confidence):
    """Different RNG streams: with 20k reps the endpoints' Monte Carlo error is ~1% of the
    width (measured worst over 30 data sets: 1.5%); a 90%-instead-of-95% bug moves them ~8%."""
    stat = STATS[name]
    data = np.random.default_rng(123).normal(3.0, 2.0, size=25)
    lo, hi = bootstrap_ci(data, stat, reps=20_000, confidence=confidence, rng=np.random.default_rng(0))
    ref = scipy.stats.bootstrap(
        (data,),
        stat,
        n_resamples=20_000,
        method="percentile",
        confidence_level=confidence,
        vectorized=True,
        rng=np.random.default_rng(1),
    ).confidence_interval
    width = ref.high - ref.low
    assert width > 0
    assert abs(lo - ref.low) < 0.04 * width
    assert abs(hi - ref.high) < 0.04 * width


def test_bootstrap_ci_2d_matches_scipy_multisample():
    """scipy resamples each of several samples independently: that is stratification."""
    rng = np.random.default_rng(7)
    x = np.stack([rng.normal(0, 1, 20), rng.normal(50, 5, 20), rng.exponential(10, 20)], axis=1)
    lo, hi = bootstrap_ci(x, np.mean, reps=20_000, rng=np.random.default_rng(0))
    ref = scipy.stats.bootstrap(
        tuple(x.T),
        lambda *cols, axis: np.mean([c.mean(axis=axis) for c in cols], axis=0),
        n_resamples=20_000,
        method="percentile",
        vectorized=True,
        rng=np.random.default_rng(1),
    ).confidence_interval
    width = ref.high - ref.low
    assert abs(lo - ref.low) < 0.04 * width
    assert abs(hi - ref.high) < 0.04 * width


def test_bootstrap_ci_vectorised_single_call_and_shapes():
    calls = []

    def stat(x, axis):
        calls.append((x.shape, axis))
        return np.mean(x, axis=axis)

    bootstrap_ci(np.arange(5.0), stat, reps=123, rng=np.random.default_rng(0))
    assert calls == [((123, 5), -1)]
    calls.clear()
    bootstrap_ci(np.ones((4, 3)), stat, reps=50, rng=np.random.default_rng(0))
    assert calls == [((50, 4, 3), (-2, -1))]


def test_stratified_resamples_stay_within_their_column():
    n, tasks = 6, 4
    x = 1000.0 * np.arange(tasks)[None, :] + np.arange(n)[:, None]  # column j in [1000j, 1000j+n)
    seen = []

    def stat(s, axis):
        seen.append(s.copy())
        return np.mean(s, axis=axis)

    bootstrap_ci(x, stat, reps=500, rng=np.random.default_rng(0))
    (s,) = seen
    assert s.shape == (500, n, tasks)
    np.testing.assert_array_equal(s // 1000, np.broadcast_to(np.arange(tasks), s.shape))
    # Resampling is with replacement and independent per column.
    assert any(len(np.unique(s[r, :, 0])) < n for r in range(500))
    assert not np.array_equal(s[:, :, 0] % 1000, s[:, :, 1] % 1000)


def test_stratified_ci_narrower_than_pooled():
    rng = np.random.default_rng(3)
    means = np.array([0.0, 100.0, 200.0, 300.0])
    x = means + rng.normal(0, 1, size=(10, 4))
    lo_s, hi_s = bootstrap_ci(x, np.mean, reps=4000, rng=np.random.default_rng(0))
    lo_p, hi_p = bootstrap_ci(x.ravel(), np.mean, reps=4000, rng=np.random.default_rng(0))
    assert hi_s - lo_s < 0.1 * (hi_p - lo_p)
    # Constant within each column: every stratified resample equals the data.
    c = np.broadcast_to(means, (10, 4))
    lo, hi = bootstrap_ci(c, np.mean, reps=1000, rng=np.random.default_rng(0))
    assert lo == pytest.approx(150.0, abs=1e-9) and hi == pytest.approx(150.0, abs=1e-9)
    lo, hi = bootstrap_ci(c.ravel(), np.mean, reps=1000, rng=np.random.default_rng(0))
    assert hi - lo > 50


@pytest.mark.parametrize("name", list(STATS))
def test_bootstrap_ci_single_seed_collapses(name):
    stat = STATS[name]
    assert bootstrap_ci([4.25], stat, rng=np.random.default_rng(0)) == (4.25, 4.25)
    lo, hi = bootstrap_ci(np.array([[1.0, 3.0]]), stat, rng=np.random.default_rng(0))  # 1 seed, 2 tasks
    assert lo == hi == pytest.approx(2.0)


def test_bootstrap_ci_empty_nan_and_validation():
    assert all(math.isnan(v) for v in bootstrap_ci([], np.mean, rng=np.random.default_rng(0)))
    with pytest.raises(ValueError, match="NaN"):
        bootstrap_ci([1.0, np.nan], np.mean, rng=np.random.default_rng(0))
    with pytest.raises(ValueError):
        bootstrap_ci([1.0, 2.0], np.mean, confidence=1.0, rng=np.random.default_rng(0))
    with pytest.raises(ValueError):
        bootstrap_ci([1.0, 2.0], np.mean, reps=0, rng=np.random.default_rng(0))
    with pytest.raises(ValueError):
        bootstrap_ci(np.ones((2, 2, 2)), np.mean, rng=np.random.default_rng(0))


def test_bootstrap_ci_deterministic_given_rng():
    x = np.random.default_rng(0).normal(size=16)
    a = bootstrap_ci(x, iqm, rng=np.random.default_rng(42))
    b = bootstrap_ci(x, iqm, rng=np.random.default_rng(42))
    c = bootstrap_ci(x, iqm, rng=np.random.default_rng(43))
    assert a == b
    assert a != c


@given(hnp.arrays(np.float64, st.integers(1, 40), elements=finite))
@settings(max_examples=40, deadline=None)
def test_bootstrap_ci_of_mean_covers_point_and_lies_in_data_range(x):
    lo, hi = bootstrap_ci(x, np.mean, reps=1000, rng=np.random.default_rng(0))
    tol = 1e-9 * max(1.0, np.abs(x).max())
    assert x.min() - tol <= lo <= x.mean() + tol
    assert x.mean() - tol <= hi <= x.max() + tol


@pytest.mark.parametrize("name", list(STATS))
def test_bootstrap_ci_covers_point_fixed_data(name):
    stat = STATS[name]
    for s in range(5):
        x = np.random.default_rng(s).gamma(2.0, 50.0, size=16)
        lo, hi = bootstrap_ci(x, stat, rng=np.random.default_rng(s))
        assert lo <= stat(x) <= hi
        assert lo < hi


# -------------------------------------------------------------------- rolling_mean


def _rolling_loop(x, window):
    out = np.full(len(x), np.nan)
    for t in range(len(x)):
        if math.isnan(x[t]):
            continue
        vals = [v for v in x[max(0, t - window + 1) : t + 1] if not math.isnan(v)]
        out[t] = sum(vals) / len(vals)
    return out


@pytest.mark.parametrize("window", [1, 2, 7, 100, 400])
def test_rolling_mean_matches_loop(window):
    rng = np.random.default_rng(window)
    x = rng.normal(100, 30, size=(3, 300))
    x[0, 250:] = np.nan  # agent stopped
    x[1, 40:45] = np.nan  # gap in the middle
    x[2, 0] = np.nan
    got = rolling_mean(x, window)
    assert got.shape == x.shape
    for i in range(3):
        np.testing.assert_allclose(got[i], _rolling_loop(x[i], window), rtol=1e-10, equal_nan=True)
    np.testing.assert_allclose(rolling_mean(x[1], window), got[1], rtol=1e-12, equal_nan=True)
    assert np.isnan(got[0, 250:]).all()


def test_rolling_mean_warmup_and_shapes():
    x = np.array([2.0, 4.0, 6.0, 8.0, 10.0])
    np.testing.assert_allclose(rolling_mean(x, 3), [2.0, 3.0, 4.0, 6.0, 8.0])
    np.testing.assert_allclose(rolling_mean(np.arange(5), 1), np.arange(5.0))
    assert rolling_mean(np.zeros((2, 3, 7)), 4).shape == (2, 3, 7)
    with pytest.raises(ValueError):
        rolling_mean(x, 0)


# ----------------------------------------------------------------------- summarize

KEYS = {"n_seeds", "n_success"} | {
    f"{base}{suffix}"
    for base in [
        "success_rate",
        "final_mean",
        "final_median",
        "final_iqm",
        "episodes_mean",
        "episodes_median",
        "episodes_iqm",
    ]
    for suffix in ["", "_ci_low", "_ci_high"]
}


def test_summarize_handcrafted():
    final = np.array([0.0, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0])
    eps = np.array([80.0, np.nan, 10.0, 160.0, np.nan, 40.0, 20.0, np.nan])
    out = summarize(final, eps, reps=3000, seed=1)
    assert set(out) == KEYS
    assert all(isinstance(v, float) for v in out.values())
    assert out["n_seeds"] == 8 and out["n_success"] == 5
    assert out["success_rate"] == 5 / 8
    assert out["final_mean"] == pytest.approx(15.875)
    assert out["final_median"] == pytest.approx(6.0)
    assert out["final_iqm"] == pytest.approx(7.5)  # mean of 2, 4, 8, 16
    # Over the 5 successful seeds only: 10, 20, 40, 80, 160.
    assert out["episodes_mean"] == pytest.approx(62.0)
    assert out["episodes_median"] == pytest.approx(40.0)
    assert out["episodes_iqm"] == pytest.approx(140.0 / 3)  # trims one each end
    for name, lo_bound, hi_bound in [
        ("success_rate", 0.0, 1.0),
        ("final_mean", 0.0, 64.0),
        ("final_median", 0.0, 64.0),
        ("final_iqm", 0.0, 64.0),
        ("episodes_mean", 10.0, 160.0),
        ("episodes_median", 10.0, 160.0),
        ("episodes_iqm", 10.0, 160.0),
    ]:
        lo, hi = out[f"{name}_ci_low"], out[f"{name}_ci_high"]
        assert lo_bound <= lo <= out[name] <= hi <= hi_bound, name
        assert lo < hi, name
    assert summarize(final, eps, reps=3000, seed=1) == out
    assert summarize(final, eps, reps=3000, seed=2) != out


def test_summarize_no_success_and_all_success():
    final = np.array([1.0, 2.0, 3.0])
    none = summarize(final, np.full(3, np.nan), reps=200)
    assert none["n_success"] == 0
    assert (none["success_rate"], none["success_rate_ci_low"], none["success_rate_ci_high"]) == (0, 0, 0)
    for k in KEYS:
        if k.startswith("episodes_"):
            assert math.isnan(none[k]), k
    assert none["final_mean"] == 2.0 and not math.isnan(none["final_mean_ci_low"])
    full = summarize(final, np.array([5.0, 6.0, 7.0]), reps=200)
    assert (full["success_rate"], full["success_rate_ci_low"], full["success_rate_ci_high"]) == (1, 1, 1)
    assert full["episodes_median"] == 6.0
    one = summarize([3.0], [12.0], reps=200)
    assert one["episodes_iqm_ci_low"] == one["episodes_iqm_ci_high"] == 12.0
    assert one["final_mean_ci_low"] == one["final_mean_ci_high"] == 3.0


def test_summarize_validation():
    with pytest.raises(ValueError):
        summarize([1.0, 2.0], [1.0])
    with pytest.raises(ValueError):
        summarize([1.0, np.nan], [1.0, 2.0])


# ----------------------------------------------------------------------- iqm_curve


def _nan_tail_curves(seeds, episodes, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(0, 1, size=(seeds, episodes)) + np.linspace(0, 5, episodes)
    for i in range(seeds):
        x[i, rng.integers(1, episodes + 1) :] = np.nan
    return x


def test_iqm_curve_point_matches_per_column_trim_mean():
    x = _nan_tail_curves(9, 60)
    x[:, -1] = np.nan  # no valid seed
    x[1:, -2] = np.nan  # exactly one valid seed
    x[0, -2] = 1.5
    point, low, high = iqm_curve(x, reps=500)
    assert point.shape == low.shape == high.shape == (60,)
    for t in range(60):
        v = x[:, t][~np.isnan(x[:, t])]
        if v.size == 0:
            assert np.isnan([point[t], low[t], high[t]]).all()
            continue
        np.testing.assert_allclose(point[t], scipy.stats.trim_mean(v, 0.25), rtol=1e-12, atol=1e-12)
        assert low[t] <= point[t] + 1e-12 and point[t] - 1e-12 <= high[t]
        assert v.min() - 1e-12 <= low[t] and high[t] <= v.max() + 1e-12
    assert low[-2] == point[-2] == high[-2] == 1.5


def test_iqm_curve_ci_matches_bootstrap_ci_per_column():
    """Same per-episode stratified bootstrap as bootstrap_ci(valid, iqm); different RNG streams."""
    rng = np.random.default_rng(5)
    x = rng.gamma(2.0, 10.0, size=(12, 3))
    x[8:, 1] = np.nan  # 8 valid seeds
    x[5:, 2] = np.nan  # 5 valid seeds
    _, low, high = iqm_curve(x, reps=20_000, seed=0)
    for t in range(3):
        v = x[:, t][~np.isnan(x[:, t])]
        lo, hi = bootstrap_ci(v, iqm, reps=20_000, rng=np.random.default_rng(1))
        width = hi - lo
        assert abs(low[t] - lo) < 0.05 * width, t
        assert abs(high[t] - hi) < 0.05 * width, t


def test_iqm_curve_deterministic_and_1d():
    x = _nan_tail_curves(16, 5000, seed=1)
    x[:, :2000] = np.random.default_rng(2).normal(size=(16, 2000))  # all seeds valid early on
    a = iqm_curve(x, reps=2000, seed=3)
    b = iqm_curve(x, reps=2000, seed=3)
    for u, v in zip(a, b, strict=True):
        np.testing.assert_array_equal(u, v)
    finite_cols = ~np.isnan(a[0])
    assert (a[1][finite_cols] <= a[2][finite_cols]).all()
    p, lo, hi = iqm_curve(np.array([1.0, 2.0, np.nan]))  # one seed
    np.testing.assert_array_equal(p[:2], [1.0, 2.0])
    np.testing.assert_array_equal(lo[:2], p[:2])
    np.testing.assert_array_equal(hi[:2], p[:2])
    assert np.isnan([p[2], lo[2], hi[2]]).all()
