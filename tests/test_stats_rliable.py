"""cartq_jax.stats' probability of improvement, performance profiles,
optimality gap and rank distributions against rliable 1.2 itself.

rliable draws its stratified resample indices from NumPy's global generator,
one ``np.random.choice`` per replicate and score array; the tests record them
and hand the same indices to ``cartq_jax.stats`` (``tests._rliable.Replay``),
so point estimates and CI endpoints must agree to rounding, far inside the
1%-of-the-CI-width the issue asks for."""

import itertools
import math

import numpy as np
import pytest
import scipy.stats

from cartq_jax import stats
from tests._rliable import Replay, import_rliable, recorded_choices

library, metrics = import_rliable()
REPS = 400


def _scores(seed: int, runs: int, tasks: int, shift: float = 0.0) -> np.ndarray:
    """(runs, tasks) scores rounded to one decimal, so that ties occur within and across arrays."""
    return np.round(np.random.default_rng(seed).normal(shift, 1.0, size=(runs, tasks)), 1)


def _close_ci(ours, low, high, width):
    assert abs(ours[0] - low) <= 1e-9 * max(width, 1.0)
    assert abs(ours[1] - high) <= 1e-9 * max(width, 1.0)


def test_probability_of_improvement_equals_rliable():
    x, y = _scores(0, 10, 3), _scores(1, 7, 3, shift=0.4)
    np.random.seed(3)  # noqa: NPY002 (rliable draws from the legacy global generator)
    with recorded_choices() as calls:
        point, ci = library.get_interval_estimates(
            {"xy": [x, y]}, lambda a, b: np.array([metrics.probability_of_improvement(a, b)]), reps=REPS
        )
    assert len(calls) == 2 * REPS and calls[0].shape == x.shape and calls[1].shape == y.shape
    ours = stats.probability_of_improvement(x, y, reps=REPS, rng=Replay(np.stack(calls[0::2]), np.stack(calls[1::2])))
    (low,), (high,) = ci["xy"]
    assert 0.0 < low < high < 1.0
    assert ours[0] == pytest.approx(float(point["xy"][0]), abs=1e-12)
    _close_ci(ours[1:], low, high, high - low)
    # One task: Mann-Whitney U / (n_x n_y), ties counting one half.
    u = scipy.stats.mannwhitneyu(x[:, 0], y[:, 0], alternative="greater").statistic
    assert stats.probability_of_improvement(x[:, 0], y[:, 0], reps=10, rng=np.random.default_rng(0))[0] == (
        pytest.approx(u / (10 * 7), abs=1e-12)
    )
    same = stats.probability_of_improvement(x, x, reps=50, rng=np.random.default_rng(0))
    assert same[0] == 0.5 == metrics.probability_of_improvement(x, x)


def test_probability_of_improvement_matrix_is_every_pair():
    arrays = [_scores(s, 6 + s, 2, shift=0.3 * s) for s in range(4)]
    rng = np.random.default_rng(5)
    draws = [rng.integers(0, a.shape[0], size=(REPS, *a.shape)) for a in arrays]
    p, low, high = stats.probability_of_improvement_matrix(arrays, reps=REPS, rng=Replay(*draws))
    assert np.all(np.diag(p) == 0.5)
    np.testing.assert_allclose(p + p.T, 1.0, atol=1e-12)
    np.testing.assert_allclose(low + high.T, 1.0, atol=1e-12)  # the mirrored pair's CI
    for i, j in itertools.permutations(range(4), 2):
        assert p[i, j] == pytest.approx(metrics.probability_of_improvement(arrays[i], arrays[j]), abs=1e-12)
    for i, j in itertools.combinations(range(4), 2):  # the same indices give the pair's own bootstrap
        single = stats.probability_of_improvement(arrays[i], arrays[j], reps=REPS, rng=Replay(draws[i], draws[j]))
        assert (p[i, j], low[i, j], high[i, j]) == pytest.approx(single, abs=1e-12)


def test_performance_profile_equals_rliable():
    x = _scores(7, 12, 3)
    taus = np.linspace(-2.5, 2.5, 41)
    np.random.seed(4)  # noqa: NPY002 (rliable draws from the legacy global generator)
    with recorded_choices() as calls:
        profiles, cis = library.create_performance_profile({"x": x}, taus, reps=REPS)
    assert len(calls) == REPS
    profile, low, high = stats.performance_profile(x, taus, reps=REPS, rng=Replay(np.stack(calls)))
    np.testing.assert_allclose(profile, profiles["x"], atol=1e-12)
    np.testing.assert_allclose(low, cis["x"][0], atol=1e-12)
    np.testing.assert_allclose(high, cis["x"][1], atol=1e-12)
    assert np.all(np.diff(profile) <= 0) and (cis["x"][1] - cis["x"][0]).max() > 0.1


def test_optimality_gap_equals_rliable():
    x = _scores(8, 9, 4)
    np.random.seed(5)  # noqa: NPY002 (rliable draws from the legacy global generator)
    with recorded_choices() as calls:
        point, ci = library.get_interval_estimates(
            {"x": x}, lambda s: np.array([metrics.aggregate_optimality_gap(s, 0.5)]), reps=REPS
        )
    gap, low, high = stats.optimality_gap(x, 0.5, reps=REPS, rng=Replay(np.stack(calls)))
    assert gap == pytest.approx(float(point["x"][0]), abs=1e-12)
    _close_ci((low, high), ci["x"][0][0], ci["x"][1][0], ci["x"][1][0] - ci["x"][0][0])
    # A 1-D vector is one task: rliable's (runs, 1).
    one = stats.optimality_gap(x[:, 0], 0.5, reps=10, rng=np.random.default_rng(0))
    assert one[0] == pytest.approx(metrics.aggregate_optimality_gap(x[:, :1], 0.5), abs=1e-12)
    assert stats.optimality_gap([600.0, 500.0], 500.0, reps=10, rng=np.random.default_rng(0)) == (0.0, 0.0, 0.0)


def _ranks_by_enumeration(arrays: list[np.ndarray]) -> np.ndarray:
    """The rank distribution by its definition (the rliable Colab's ``get_rank_matrix`` without Monte
    Carlo): every choice of one run per method, every order of tied methods equally likely, averaged
    over tasks."""
    k, tasks = len(arrays), arrays[0].shape[1]
    out = np.zeros((k, k))
    for t in range(tasks):
        for runs in itertools.product(*(range(a.shape[0]) for a in arrays)):
            weight = math.prod(1.0 / a.shape[0] for a in arrays)
            values = [a[r, t] for a, r in zip(arrays, runs, strict=True)]
            orders = list(itertools.permutations(range(k)))  # random tie-breaking keys
            for keys in orders:
                ranked = sorted(range(k), key=lambda i: (-values[i], keys[i]))
                for rank, i in enumerate(ranked):
                    out[i, rank] += weight / len(orders)
    return out / tasks


def test_rank_distribution_is_its_definition():
    arrays = [
        np.array([[1.0, 0.0], [2.0, 1.0], [2.0, 3.0]]),
        np.array([[2.0, 1.0], [0.5, 1.0]]),
        np.array([[2.0, 5.0], [1.0, 1.0], [1.0, 0.0]]),
        np.array([[1.0, 1.0], [3.0, 1.0]]),
    ]  # ties of two, three and four methods
    p, _, _ = stats.rank_distribution(arrays, reps=10, rng=np.random.default_rng(0))
    np.testing.assert_allclose(p, _ranks_by_enumeration(arrays), atol=1e-12)
    np.testing.assert_allclose(p.sum(axis=0), 1.0, atol=1e-12)
    np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-12)
    clear, _, _ = stats.rank_distribution([[3.0, 4.0], [1.0, 2.0]], reps=10, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(clear, [[1.0, 0.0], [0.0, 1.0]])


def test_rank_distribution_bootstrap_equals_rliables():
    arrays = [_scores(10 + s, 5, 2, shift=0.5 * s) for s in range(3)]

    def point(*a):
        return stats.rank_distribution(list(a), reps=1, rng=np.random.default_rng(0))[0].ravel()

    reps = 150
    np.random.seed(6)  # noqa: NPY002 (rliable draws from the legacy global generator)
    with recorded_choices() as calls:
        estimate, ci = library.get_interval_estimates({"ranks": arrays}, point, reps=reps)
    draws = [np.stack(calls[m::3]) for m in range(3)]
    p, low, high = stats.rank_distribution(arrays, reps=reps, rng=Replay(*draws), chunk=64)
    np.testing.assert_allclose(p.ravel(), estimate["ranks"], atol=1e-12)
    np.testing.assert_allclose(low.ravel(), ci["ranks"][0], atol=1e-9)
    np.testing.assert_allclose(high.ravel(), ci["ranks"][1], atol=1e-9)
    assert (ci["ranks"][1] - ci["ranks"][0]).max() > 0.1


def test_bad_input_and_empty():
    rng = np.random.default_rng(0)
    for call in (
        lambda: stats.probability_of_improvement([1.0, np.nan], [1.0], rng=rng),
        lambda: stats.performance_profile([np.nan], [0.0], rng=rng),
        lambda: stats.optimality_gap([np.nan, 1.0], 1.0, rng=rng),
        lambda: stats.rank_distribution([[1.0], [np.nan]], rng=rng),
        lambda: stats.probability_of_improvement(np.ones((3, 2)), np.ones((3, 3)), rng=rng),
        lambda: stats.probability_of_improvement([1.0], [2.0], reps=0, rng=rng),
    ):
        with pytest.raises(ValueError):
            call()
    assert all(math.isnan(v) for v in stats.probability_of_improvement([], [1.0], rng=rng))
    assert all(math.isnan(v) for v in stats.optimality_gap([], 1.0, rng=rng))
    assert np.isnan(stats.performance_profile([], [0.0, 1.0], rng=rng)[0]).all()
