"""Across-seed statistics for learning curves and final performance.

Follows Agarwal et al. 2021, "Deep Reinforcement Learning at the Edge of the
Statistical Precipice" (the ``rliable`` library): point estimates of the
interquartile mean (IQM), mean, median and success rate, each with a
stratified percentile-bootstrap confidence interval; and rliable's comparisons
(:func:`probability_of_improvement`, :func:`performance_profile`,
:func:`optimality_gap`, :func:`rank_distribution`), whose correspondence with
rliable is set out above their definitions.

Pure numpy; no jax and no I/O, so it can be used on saved results anywhere.

Conventions:
    * A score vector of shape ``(seeds,)`` is one *stratum* (one configuration
      or task). A score matrix of shape ``(seeds, tasks)`` has one stratum per
      column; stratified bootstrap resamples seeds with replacement
      independently within each column, exactly as rliable's
      ``StratifiedBootstrap`` does with its ``(runs, tasks)`` matrices.
    * Confidence intervals use the percentile method: the
      ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` quantiles (numpy's
      default linear interpolation) of the bootstrap distribution.
    * All randomness comes from an explicit ``numpy.random.Generator`` (or an
      integer ``seed``), so every result is deterministic.

NaN policy (NaN means "missing", never "bad value"):
    * :func:`iqm` propagates NaN like ``scipy.stats.trim_mean`` (any NaN in a
      reduced slice gives NaN); an empty slice gives NaN.
    * :func:`bootstrap_ci` rejects NaN input with ``ValueError``: callers
      decide what missing means before bootstrapping.
    * :func:`summarize`: ``episodes_to_threshold`` uses NaN for "this seed
      never reached the threshold". That is treated as a *censored* outcome,
      not as a number: the success rate (fraction of non-NaN seeds) carries
      the information about failures, while the ``episodes_*`` statistics and
      their CIs are conditional on success, i.e. computed over the successful
      seeds only (resampling only among them). With zero successes all
      ``episodes_*`` entries are NaN. ``final_scores`` must be NaN-free.
      (Treating failures as +inf would make means infinite and the median
      depend on the run budget; conditioning keeps every number finite and
      interpretable as long as it is read together with the success rate.)
    * :func:`iqm_curve`: NaN marks episodes a seed did not run (e.g. past its
      last episode). Each episode is its own stratum and statistics use only
      the seeds valid at that episode; an episode with no valid seed is NaN.
    * :func:`rolling_mean`: NaN entries are skipped inside each window and
      stay NaN in the output.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "area_under_curve",
    "bootstrap_ci",
    "curve_statistic",
    "curve_with_ci",
    "descending_order",
    "intervals_overlap",
    "iqm",
    "iqm_curve",
    "iqm_with_ci",
    "last_finite",
    "optimality_gap",
    "performance_profile",
    "probability_of_improvement",
    "probability_of_improvement_matrix",
    "rank_configs",
    "rank_distribution",
    "rolling_mean",
    "sensitivity_table",
    "statistic_curves",
    "summarize",
]

Statistic = Literal["iqm", "mean"]
"""The across-seed statistic of a learning curve or a pooled cell."""

# iqm_curve evaluates at most this many bootstrap statistics at once, so memory
# stays bounded (~64 MB of float64) for long curves.
_MAX_CHUNK_ELEMENTS = 8_000_000

Axis = int | Sequence[int] | None


def episodes_or_nan(values: ArrayLike) -> NDArray[np.float64]:
    """Episodes (or steps) to threshold as floats, NaN where never reached.

    The trainer and ``results.nc`` store "never" as -1; every statistic here
    wants NaN (see the NaN policy above). Any shape.
    """
    values = np.asarray(values, dtype=np.float64)
    return np.where(values >= 0, values, np.nan)


def _trim_count(n: int) -> int:
    """Number of elements cut from *each* end, as scipy.stats.trim_mean does."""
    return int(0.25 * n)


def iqm(scores: ArrayLike, axis: Axis = None) -> float | NDArray[np.float64]:
    """Interquartile mean: the 25%-trimmed mean, as used by rliable.

    Sorts along ``axis`` and averages the sorted values after cutting
    ``int(0.25 * n)`` values from each end (``n`` = number of values reduced),
    i.e. ``scipy.stats.trim_mean(scores, 0.25, axis=axis)`` semantics.

    Args:
        scores: Array of any shape, real values.
        axis: Axis or tuple of axes to reduce; ``None`` reduces all of them
            (the rliable aggregate IQM over a flattened ``(runs, tasks)``
            matrix). Negative axes are allowed.

    Returns:
        A Python float when every axis is reduced, otherwise an array of
        ``scores.shape`` with the reduced axes removed. NaN for an empty
        slice or a slice containing NaN.
    """
    x = np.asarray(scores, dtype=np.float64)
    if axis is None:
        x = x.reshape(-1)
        ax: tuple[int, ...] = (0,)
    elif isinstance(axis, (int, np.integer)):
        ax = (int(axis),)
    else:
        ax = tuple(int(a) for a in axis)
    if any(not -x.ndim <= a < x.ndim for a in ax):
        raise ValueError(f"axis {axis} out of range for shape {x.shape}")
    ax = tuple(a % x.ndim for a in ax)
    if len(set(ax)) != len(ax):
        raise ValueError(f"repeated axis in {axis}")
    # Move reduced axes to the end and flatten them into one.
    x = np.moveaxis(x, ax, tuple(range(-len(ax), 0)))
    lead = x.shape[: x.ndim - len(ax)]
    n = int(np.prod(x.shape[x.ndim - len(ax) :], dtype=np.int64))
    x = x.reshape(*lead, n)
    if n == 0:
        out = np.full(lead, np.nan)
    else:
        k = _trim_count(n)
        srt = np.sort(x, axis=-1)  # NaN sorts to the end
        out = srt[..., k : n - k].mean(axis=-1)
        out = np.where(np.isnan(x).any(axis=-1), np.nan, out)
    if out.ndim == 0:
        return float(out)
    return out


def _percentile_interval(boot: NDArray[np.float64], confidence: float, axis: int = 0) -> tuple[Any, Any]:
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(boot, [alpha, 1.0 - alpha], axis=axis)
    return low, high


def _check_confidence(confidence: float, reps: int) -> None:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if int(reps) != reps or reps < 1:
        raise ValueError(f"reps must be a positive integer, got {reps}")


def bootstrap_ci(
    scores: ArrayLike,
    statistic: Callable[..., Any],
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    rng: np.random.Generator,
) -> tuple[float, float]:
    """Stratified percentile-bootstrap confidence interval of a statistic.

    All ``reps`` resamples are drawn at once as an index array and the
    statistic is evaluated on them in one vectorised call (no Python loop
    over replicates).

    Args:
        scores: Shape ``(n,)`` (one stratum, e.g. the seeds of one
            configuration) or ``(n, tasks)`` (one stratum per column; seeds are
            resampled with replacement independently within each column).
            Must not contain NaN.
        statistic: Vectorised statistic called as ``statistic(x, axis=axis)``.
            For 1-D ``scores``, ``x`` has shape ``(m, n)`` and ``axis=-1``; for
            2-D ``scores``, ``x`` has shape ``(m, n, tasks)`` and
            ``axis=(-2, -1)`` (it must reduce each ``(n, tasks)`` matrix to a
            scalar, e.g. ``np.mean``, ``np.median``, :func:`iqm`, or
            ``lambda x, axis: np.median(x.mean(-2), -1)`` for rliable's
            median of per-task means). It is called exactly once, with
            ``m = reps``, and must return shape ``(reps,)``.
        reps: Number of bootstrap resamples, >= 1.
        confidence: Coverage of the two-sided interval, in (0, 1).
        rng: Source of randomness; the result is a deterministic function of
            its state.

    Returns:
        ``(low, high)`` as floats with ``low <= high``. With ``n == 1`` (or
        every column constant) each resample equals the data, so the interval
        collapses to the point estimate. With ``n == 0`` both are NaN.

    Raises:
        ValueError: On NaN input, ``ndim`` not in {1, 2}, or bad
            ``reps``/``confidence``.
    """
    _check_confidence(confidence, reps)
    x = np.asarray(scores, dtype=np.float64)
    if x.ndim not in (1, 2):
        raise ValueError(f"scores must be 1-D or 2-D, got shape {x.shape}")
    if np.isnan(x).any():
        raise ValueError("scores contain NaN; drop or impute missing values first")
    n = x.shape[0]
    if x.size == 0:
        return float("nan"), float("nan")
    if x.ndim == 1:
        idx = rng.integers(0, n, size=(reps, n))
        boot = statistic(x[idx], axis=-1)
    else:
        tasks = x.shape[1]
        idx = rng.integers(0, n, size=(reps, n, tasks))
        boot = statistic(x[idx, np.arange(tasks)], axis=(-2, -1))
    boot = np.asarray(boot, dtype=np.float64).reshape(reps)
    low, high = _percentile_interval(boot, confidence)
    return float(low), float(high)


def _point(x: NDArray[np.float64], statistic: Callable[..., Any]) -> float:
    return float(np.asarray(statistic(x[None, :], axis=-1)).reshape(()))


def summarize(
    final_scores: ArrayLike,
    episodes_to_threshold: ArrayLike,
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, float]:
    """Point estimates and bootstrap CIs for one configuration.

    Args:
        final_scores: Shape ``(seeds,)``: final performance of each seed
            (e.g. mean return of the last evaluation). Must be NaN-free.
        episodes_to_threshold: Shape ``(seeds,)``, float: episodes each seed
            needed to reach the success threshold, NaN if it never did.
        reps: Bootstrap resamples per statistic.
        confidence: CI coverage in (0, 1).
        seed: Seed for the bootstrap. Each statistic gets its own child
            stream of ``numpy.random.SeedSequence(seed)`` (in a fixed order),
            so results are deterministic and the statistics' resamples are
            mutually independent.

    Returns:
        Flat dict of floats (counts too, so the dict is homogeneous):
        ``n_seeds``, ``n_success``; ``success_rate`` in [0, 1] (fraction of
        seeds with non-NaN episodes); ``final_{mean,median,iqm}``; and
        ``episodes_{mean,median,iqm}`` computed over the successful seeds only
        (NaN when none succeeded). Every statistic ``s`` (all but the counts)
        also has ``s_ci_low`` and ``s_ci_high``. The success-rate CI is the
        bootstrap of the 0/1 success indicators and therefore collapses to
        (0, 0) or (1, 1) when all seeds fail or all succeed.

    Raises:
        ValueError: If the inputs are not 1-D of equal length, or
            ``final_scores`` contains NaN.
    """
    _check_confidence(confidence, reps)
    final = np.asarray(final_scores, dtype=np.float64)
    eps = np.asarray(episodes_to_threshold, dtype=np.float64)
    if final.ndim != 1 or eps.ndim != 1 or final.shape != eps.shape:
        raise ValueError(
            f"final_scores and episodes_to_threshold must be 1-D of equal length, got {final.shape} and {eps.shape}"
        )
    if np.isnan(final).any():
        raise ValueError("final_scores contain NaN")
    reached = ~np.isnan(eps)
    successes = eps[reached]
    stats: dict[str, Callable[..., Any]] = {
        "mean": np.mean,
        "median": np.median,
        "iqm": iqm,
    }
    streams = iter(np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(7))
    out: dict[str, float] = {
        "n_seeds": float(final.size),
        "n_success": float(reached.sum()),
    }

    def add(name: str, data: NDArray[np.float64], fn: Callable[..., Any]) -> None:
        rng = next(streams)
        if data.size == 0:
            out[name] = out[f"{name}_ci_low"] = out[f"{name}_ci_high"] = float("nan")
            return
        out[name] = _point(data, fn)
        lo, hi = bootstrap_ci(data, fn, reps=reps, confidence=confidence, rng=rng)
        out[f"{name}_ci_low"], out[f"{name}_ci_high"] = lo, hi

    add("success_rate", reached.astype(np.float64), np.mean)
    for key, fn in stats.items():
        add(f"final_{key}", final, fn)
    for key, fn in stats.items():
        add(f"episodes_{key}", successes, fn)
    return out


def _trimmed_mean_curve(
    curves: ArrayLike, proportion: float, reps: int, confidence: float, seed: int
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Pointwise trimmed mean across seeds (``proportion`` of the values cut
    from each end: 0.25 is the IQM, 0 the mean) with a per-episode bootstrap CI.

    Each episode (column) is its own stratum: at episode ``t`` the ``m_t``
    seeds with a non-NaN value are resampled with replacement (``m_t`` draws)
    and each resample's IQM uses ``int(0.25 * m_t)`` trimming, exactly as
    ``bootstrap_ci(valid_values, iqm, ...)`` would do for that column alone.

    Vectorisation: columns are sorted once and grouped by ``m_t``. Within a
    group, one set of ``reps`` sorted resample patterns (indices into the
    sorted column) is drawn and shared by all its columns, so the bootstrap
    IQMs of the whole group are one ``(reps, m) @ (m, columns)`` matrix
    product. Sharing resamples across episodes is the common-random-numbers
    scheme rliable uses for sample-efficiency curves (runs are resampled once
    for all frames); each episode's marginal bootstrap distribution is exact,
    and the Monte Carlo noise of the band is smooth across episodes.

    Args:
        curves: Shape ``(seeds, episodes)`` (1-D is treated as one seed). NaN
            marks missing entries, e.g. episodes after a seed stopped.
        reps: Bootstrap resamples per episode, >= 1.
        confidence: CI coverage in (0, 1).
        seed: Seed for ``numpy.random.default_rng``; deterministic output.

    Returns:
        ``(iqm, low, high)``, each of shape ``(episodes,)``. All three are NaN
        where an episode has no valid seed; ``low == iqm == high`` where it
        has exactly one.
    """
    _check_confidence(confidence, reps)
    x = np.asarray(curves, dtype=np.float64)
    if x.ndim == 1:
        x = x[None, :]
    if x.ndim != 2:
        raise ValueError(f"curves must be (seeds, episodes), got shape {x.shape}")
    rng = np.random.default_rng(seed)
    n_ep = x.shape[1]
    srt = np.sort(x, axis=0)  # per column: valid values ascending, then NaN
    counts = (~np.isnan(x)).sum(axis=0)
    point = np.full(n_ep, np.nan)
    low = np.full(n_ep, np.nan)
    high = np.full(n_ep, np.nan)
    step = max(1, _MAX_CHUNK_ELEMENTS // reps)  # columns per chunk
    for m in (int(v) for v in np.unique(counts)):
        if m == 0:
            continue
        cols = np.flatnonzero(counts == m)
        k = int(proportion * m)
        vals = srt[:m, cols]  # (m, ncols)
        point[cols] = vals[k : m - k].mean(axis=0)
        # Sorted resample indices -> the ranks that survive trimming -> a
        # weight on each sorted position: the resample IQM is weights @ vals.
        idx = np.sort(rng.integers(0, m, size=(reps, m)), axis=-1)[:, k : m - k]
        weights = (idx[:, :, None] == np.arange(m)).sum(axis=1) / (m - 2 * k)
        for start in range(0, cols.size, step):
            boot = weights @ vals[:, start : start + step]  # (reps, chunk)
            lo, hi = _percentile_interval(boot, confidence, axis=0)
            sel = cols[start : start + step]
            low[sel], high[sel] = lo, hi
        if m == 1:  # exact collapse (avoid 1-ulp matmul/quantile noise)
            low[cols] = high[cols] = point[cols]
    return point, low, high


def iqm_curve(
    curves: ArrayLike,
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Pointwise IQM across seeds with a per-episode bootstrap CI; see
    :func:`_trimmed_mean_curve` for the method (25% trimmed each side)."""
    return _trimmed_mean_curve(curves, 0.25, reps, confidence, seed)


def mean_curve(
    curves: ArrayLike,
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Pointwise mean across seeds with a per-episode bootstrap CI: the same
    method as :func:`iqm_curve`, untrimmed."""
    return _trimmed_mean_curve(curves, 0.0, reps, confidence, seed)


def rolling_mean(returns: ArrayLike, window: int = 100) -> NDArray[np.float64]:
    """Trailing NaN-aware moving average along the last axis.

    Output ``t`` is the mean of the non-NaN values among inputs
    ``t - window + 1 .. t``. For the first ``window - 1`` episodes the window
    is truncated at the start, i.e. it is the mean over the episodes
    available so far (no zero padding, no NaN warm-up). Wherever the input is
    NaN (e.g. after an agent stopped) the output is NaN too.

    Args:
        returns: Shape ``(..., episodes)``, e.g. ``(episodes,)`` or
            ``(seeds, episodes)``.
        window: Window length in episodes, >= 1.

    Returns:
        Float64 array of the same shape as ``returns``.
    """
    if int(window) != window or window < 1:
        raise ValueError(f"window must be a positive integer, got {window}")
    window = int(window)
    x = np.asarray(returns, dtype=np.float64)
    if x.ndim == 0:
        raise ValueError("returns must have at least one axis")
    valid = ~np.isnan(x)
    csum = np.cumsum(np.where(valid, x, 0.0), axis=-1)
    ccnt = np.cumsum(valid, axis=-1)
    if window < x.shape[-1]:
        csum[..., window:] = csum[..., window:] - csum[..., :-window]
        ccnt[..., window:] = ccnt[..., window:] - ccnt[..., :-window]
    with np.errstate(invalid="ignore", divide="ignore"):
        out = csum / ccnt
    out[~valid] = np.nan
    return out


def area_under_curve(returns: ArrayLike, fill: ArrayLike | None = None) -> NDArray[np.float64]:
    """Normalised area under each learning curve: the mean return per episode
    over the whole episode budget (a sample-efficiency score: an agent that
    learns sooner has a larger area at the same final return).

    Args:
        returns: Shape ``(..., episodes)``, per-episode returns; NaN marks
            episodes an agent did not run (after it stopped).
        fill: Shape ``returns.shape[:-1]``: the value an agent is held at
            after it stopped (e.g. its final ``window``-episode mean, so that
            stopping at the threshold is not scored as zero). None: NaN
            episodes are skipped (the mean over the episodes run).

    Returns:
        Shape ``returns.shape[:-1]``; NaN for an agent without any episode
        and no ``fill``.
    """
    x = np.asarray(returns, dtype=np.float64)
    if x.ndim == 0:
        raise ValueError("returns must have at least one axis")
    if fill is not None:
        held = np.broadcast_to(np.asarray(fill, dtype=np.float64)[..., None], x.shape)
        x = np.where(np.isnan(x), held, x)
    valid = ~np.isnan(x)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(valid, x, 0.0).sum(axis=-1) / valid.sum(axis=-1)


def iqm_with_ci(
    scores: ArrayLike, *, reps: int = 2000, confidence: float = 0.95, seed: int = 0
) -> tuple[float, float, float]:
    """IQM and its stratified percentile-bootstrap CI, as rliable reports an
    aggregate.

    Args:
        scores: Shape ``(runs,)`` (one stratum) or ``(runs, tasks)`` (seeds
            resampled within each task's column; the IQM pools the whole
            matrix). Must not contain NaN.
        reps, confidence: As :func:`bootstrap_ci`.
        seed: Seed of ``numpy.random.default_rng`` for the resamples; the same
            seed gives the same resample indices for every ``scores`` of one
            shape (common random numbers when comparing methods).

    Returns:
        ``(iqm, low, high)``; all NaN for empty ``scores``.
    """
    x = np.asarray(scores, dtype=np.float64)
    if x.size == 0:
        return float("nan"), float("nan"), float("nan")
    low, high = bootstrap_ci(x, iqm, reps=reps, confidence=confidence, rng=np.random.default_rng(seed))
    return float(iqm(x)), low, high


def intervals_overlap(low: ArrayLike, high: ArrayLike) -> NDArray[np.bool_]:
    """Which pairs of intervals ``[low[i], high[i]]`` share a point.

    Two confidence intervals that overlap do not separate the two estimates
    (the converse is not a test: intervals that just overlap can still differ
    significantly), so methods whose CIs overlap are reported as not
    distinguishable.

    Args:
        low, high: Shape ``(n,)``, ``low <= high``; NaN bounds overlap nothing.

    Returns:
        Shape ``(n, n)``, symmetric; ``[i, i]`` is true unless interval ``i``
        has a NaN bound.
    """
    lo = np.asarray(low, dtype=np.float64)
    hi = np.asarray(high, dtype=np.float64)
    if lo.ndim != 1 or lo.shape != hi.shape:
        raise ValueError(f"low and high must be 1-D of equal length, got {lo.shape} and {hi.shape}")
    return (lo[:, None] <= hi[None, :]) & (lo[None, :] <= hi[:, None])


# --------------------------------------------------------------------------
# rliable's comparisons: probability of improvement, performance profiles,
# optimality gap and rank distributions, each with a stratified bootstrap CI.
#
# Correspondence with rliable (Agarwal et al. 2021, ``rliable`` 1.2):
#   * scores are ``(runs,)`` (one task, e.g. the seeds of one configuration)
#     or ``(runs, tasks)``, rliable's layout; a 1-D vector is one task;
#   * resampling is stratified: each task's runs are resampled with
#     replacement independently (rliable's ``StratifiedBootstrap``); when a
#     statistic takes several score arrays (probability of improvement, ranks)
#     each array is resampled independently as well
#     (``StratifiedIndependentBootstrap``);
#   * CIs are percentile intervals of the bootstrap distribution, as
#     :func:`bootstrap_ci` (rliable's default ``method='percentile'``);
#   * the resample indices come from the ``rng`` passed in, drawn at once as
#     ``rng.integers(0, runs, size=(reps, runs, tasks))`` per array, in
#     argument order; rliable draws the same index arrays from NumPy's global
#     legacy generator one replicate at a time, so the two agree exactly when
#     given the same indices (the tests do that) and otherwise up to Monte Carlo
#     error;
#   * NaN is rejected with ``ValueError`` (as :func:`bootstrap_ci`); empty
#     scores give NaN.
# --------------------------------------------------------------------------


def _scores_2d(scores: ArrayLike, name: str = "scores") -> NDArray[np.float64]:
    """``scores`` as ``(runs, tasks)`` float64 (a 1-D vector is one task)."""
    x = np.asarray(scores, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2:
        raise ValueError(f"{name} must be (runs,) or (runs, tasks), got shape {x.shape}")
    if np.isnan(x).any():
        raise ValueError(f"{name} contain NaN; drop or impute missing values first")
    return x


def _resample_counts(rng: np.random.Generator, reps: int, runs: int, tasks: int) -> NDArray[np.float64]:
    """How often each run is drawn in each stratified resample: shape
    ``(reps, runs, tasks)``, every ``[r, :, t]`` summing to ``runs``. The
    indices are ``rng.integers(0, runs, size=(reps, runs, tasks))``, the same
    draw as :func:`bootstrap_ci` makes."""
    idx = rng.integers(0, runs, size=(reps, runs, tasks))  # (reps, runs, tasks)
    cell = (np.arange(reps)[:, None, None] * tasks + np.arange(tasks)[None, None, :]) * runs + idx
    counts = np.bincount(cell.reshape(-1), minlength=reps * tasks * runs).reshape(reps, tasks, runs)
    return np.swapaxes(counts, 1, 2).astype(np.float64)


def _win_matrix(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """``[t, a, b]``: 1 if ``x[a, t] > y[b, t]``, 1/2 if equal, else 0; shape (tasks, runs_x, runs_y)."""
    xa, yb = x.T[:, :, None], y.T[:, None, :]
    return (xa > yb) + 0.5 * (xa == yb)


def probability_of_improvement(
    x: ArrayLike,
    y: ArrayLike,
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    rng: np.random.Generator,
) -> tuple[float, float, float]:
    """Probability that a run of X scores higher than a run of Y, with its CI.

    ``P(X > Y) + ½ P(X = Y)`` for one run drawn from each, per task, averaged
    over tasks: the Mann–Whitney U statistic over ``runs_x · runs_y``, exactly
    rliable's ``metrics.probability_of_improvement`` (which also gives 0.5 for
    identical score arrays, as this formula does). 0.5 means neither is
    better; ``P(Y > X) = 1 - P(X > Y)``.

    Args:
        x, y: Shapes ``(runs_x,)``/``(runs_y,)`` or ``(runs_x, tasks)`` /
            ``(runs_y, tasks)``; the number of runs may differ, the tasks
            must not. NaN-free.
        reps, confidence: As :func:`bootstrap_ci`.
        rng: Draws X's resample indices first, then Y's
            (``StratifiedIndependentBootstrap``).

    Returns:
        ``(probability, low, high)`` in [0, 1]; NaN for empty input.
    """
    _check_confidence(confidence, reps)
    a, b = _scores_2d(x, "x"), _scores_2d(y, "y")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"x and y must have the same tasks, got shapes {a.shape} and {b.shape}")
    if a.size == 0 or b.size == 0:
        return float("nan"), float("nan"), float("nan")
    wins = _win_matrix(a, b)  # (tasks, runs_x, runs_y)
    point = float(wins.mean(axis=(1, 2)).mean())
    wx = _resample_counts(rng, reps, a.shape[0], a.shape[1])  # (reps, runs_x, tasks)
    wy = _resample_counts(rng, reps, b.shape[0], b.shape[1])  # (reps, runs_y, tasks)
    boot = np.einsum("rat,tab,rbt->r", wx, wins, wy) / (a.shape[0] * b.shape[0] * a.shape[1])
    low, high = _percentile_interval(boot, confidence)
    return point, float(low), float(high)


def probability_of_improvement_matrix(
    scores: Sequence[ArrayLike],
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    rng: np.random.Generator,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """:func:`probability_of_improvement` of every ordered pair of methods.

    Each method's runs are resampled once per replicate and that resample
    serves all its pairs (common random numbers: the marginal bootstrap of
    each pair is the one :func:`probability_of_improvement` makes), so
    ``P[j, i] = 1 - P[i, j]`` holds for the estimates and the CIs alike.

    Args:
        scores: ``K`` arrays, each ``(runs_k,)`` or ``(runs_k, tasks)``.
        reps, confidence: As :func:`bootstrap_ci`.
        rng: Draws method 0's indices, then method 1's, and so on.

    Returns:
        ``(probability, low, high)``, each ``(K, K)``: ``[i, j]`` is
        ``P(X_i > X_j)``; the diagonal is 0.5 with a collapsed interval.
    """
    _check_confidence(confidence, reps)
    arrays = [_scores_2d(s, f"scores[{k}]") for k, s in enumerate(scores)]
    if len({a.shape[1] for a in arrays}) > 1:
        raise ValueError("every score array must have the same tasks")
    k = len(arrays)
    point = np.full((k, k), 0.5)
    low, high = point.copy(), point.copy()
    if any(a.size == 0 for a in arrays):
        nan = np.full((k, k), np.nan)
        return nan, nan.copy(), nan.copy()
    counts = [_resample_counts(rng, reps, a.shape[0], a.shape[1]) for a in arrays]  # (reps, runs_k, tasks)
    for i in range(k):
        for j in range(i + 1, k):
            wins = _win_matrix(arrays[i], arrays[j])  # (tasks, runs_i, runs_j)
            scale = arrays[i].shape[0] * arrays[j].shape[0] * arrays[i].shape[1]
            point[i, j] = wins.mean(axis=(1, 2)).mean()
            boot = np.einsum("rat,tab,rbt->r", counts[i], wins, counts[j]) / scale
            lo, hi = _percentile_interval(boot, confidence)
            low[i, j], high[i, j] = lo, hi
            point[j, i] = 1.0 - point[i, j]
            low[j, i], high[j, i] = 1.0 - hi, 1.0 - lo
    return point, low, high


def performance_profile(
    scores: ArrayLike,
    taus: ArrayLike,
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    rng: np.random.Generator,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Score distribution: the fraction of runs (over all tasks) scoring
    strictly above each threshold τ, with pointwise CIs.

    rliable's ``create_performance_profile`` with its default
    ``use_score_distribution=True`` (``np.mean(scores > tau)`` over the whole
    ``(runs, tasks)`` matrix). One resample per replicate serves every τ, as
    in rliable, so each band is a pointwise interval.

    Args:
        scores: ``(runs,)`` or ``(runs, tasks)``, NaN-free (e.g. returns, no
            normalisation needed for a single task).
        taus: ``(thresholds,)``, in the units of ``scores``.
        reps, confidence, rng: As :func:`bootstrap_ci` (the same index draw).

    Returns:
        ``(profile, low, high)``, each ``(thresholds,)``, fractions in [0, 1],
        non-increasing in τ; NaN for empty scores.
    """
    _check_confidence(confidence, reps)
    x = _scores_2d(scores)
    t = np.asarray(taus, dtype=np.float64).reshape(-1)
    if x.size == 0:
        nan = np.full(t.shape, np.nan)
        return nan, nan.copy(), nan.copy()
    above = (x[:, :, None] > t[None, None, :]).astype(np.float64)  # (runs, tasks, thresholds)
    point = above.mean(axis=(0, 1))
    counts = _resample_counts(rng, reps, x.shape[0], x.shape[1])  # (reps, runs, tasks)
    boot = np.einsum("rnt,ntk->rk", counts, above) / x.size  # (reps, thresholds)
    low, high = _percentile_interval(boot, confidence, axis=0)
    return point, np.asarray(low), np.asarray(high)


def optimality_gap(
    scores: ArrayLike,
    target: float,
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    rng: np.random.Generator,
) -> tuple[float, float, float]:
    """How far the runs fall short of ``target``: ``target - mean(min(scores,
    target))`` over all runs and tasks, with its CI.

    rliable's ``metrics.aggregate_optimality_gap`` with ``gamma = target``
    (rliable works on human-normalised scores and defaults to ``gamma = 1``;
    here scores stay in return units, and the natural target is the most a
    CartPole episode can return, ``max_episode_steps``). Scores above the
    target count as the target: a gap of 0 means every run reached it.

    Args:
        scores: ``(runs,)`` or ``(runs, tasks)``, NaN-free.
        target: The score that counts as optimal, in the units of ``scores``.
        reps, confidence, rng: As :func:`bootstrap_ci` (the same index draw).

    Returns:
        ``(gap, low, high)``, in the units of ``scores``, each in
        ``[0, target - min(scores)]``; NaN for empty scores.
    """
    x = np.asarray(scores, dtype=np.float64)
    if x.size == 0:
        return float("nan"), float("nan"), float("nan")

    def gap(a: NDArray[np.float64], axis: Axis) -> Any:
        return target - np.mean(np.minimum(a, target), axis=axis)

    low, high = bootstrap_ci(x, gap, reps=reps, confidence=confidence, rng=rng)
    return float(gap(x, None)), low, high


def _poisson_binomial(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """``P(sum of independent Bernoulli(q[j]) = r)`` for ``q`` of shape ``(J, ...)``:
    shape ``(J + 1, ...)``, the count first (contiguous rows for the recursion)."""
    dist = np.zeros((q.shape[0] + 1, *q.shape[1:]))
    dist[0] = 1.0
    for j in range(q.shape[0]):
        moved = dist[: j + 1] * q[j]
        dist[: j + 2] *= 1.0 - q[j]
        dist[1 : j + 2] += moved
    return dist


def _shared_counts(values: NDArray[np.float64], owner: NDArray[np.int_], k: int) -> NDArray[np.int_]:
    """For each value, how many other methods have a run equal to it (in the data, so in every
    resample at most as many): shape ``(values,)``."""
    equal = values[:, None] == values[None, :]  # (values, values)
    methods = equal.astype(np.float64) @ (owner[:, None] == np.arange(k)[None, :])  # (values, K)
    methods[np.arange(values.size), owner] = 0.0
    return (methods > 0).sum(axis=1)


def _rank_point(arrays: list[NDArray[np.float64]], weights: list[NDArray[np.float64]]) -> NDArray[np.float64]:
    """Rank probabilities ``(reps, K, K)`` (``[r, i, rank]``, averaged over
    tasks) of methods whose runs carry ``weights[k]`` of shape ``(reps, runs_k,
    tasks)`` (resample counts, or ones for the data itself).

    Method ``i`` with run value ``v`` and tie-breaking key ``u ~ U(0, 1)`` is
    beaten by method ``j`` with probability ``q_j = P(X_j > v) + P(X_j = v)(1 -
    u)`` (random keys order tied methods uniformly), independently over ``j``;
    its rank is then Poisson-binomial in ``q``, and integrating over ``u`` is
    exact with ``ceil(K / 2)`` Gauss–Legendre nodes (the integrand is a
    polynomial of degree ``K - 1``). Values that no other method shares need
    one node: their ``q`` does not depend on ``u``.
    """
    k = len(arrays)
    reps, tasks = weights[0].shape[0], arrays[0].shape[1]
    out = np.zeros((reps, k, k))
    for t in range(tasks):
        values = np.concatenate([a[:, t] for a in arrays])  # (values,)
        owner = np.concatenate([np.full(a.shape[0], i) for i, a in enumerate(arrays)])  # (values,)
        vweight = np.concatenate([w[:, :, t] / a.shape[0] for a, w in zip(arrays, weights, strict=True)], axis=1)
        others = (owner[None, :] != np.arange(k)[:, None]).astype(np.float64)  # (K, values)
        # P(X_j > v) and P(X_j = v) for every method j and value v: (K, reps, values)
        greater = (
            np.stack(
                [
                    w[:, :, t] @ (a[:, t, None] > values[None, :]).astype(np.float64) / a.shape[0]
                    for a, w in zip(arrays, weights, strict=True)
                ]
            )
            * others[:, None, :]
        )
        equal = (
            np.stack(
                [
                    w[:, :, t] @ (a[:, t, None] == values[None, :]).astype(np.float64) / a.shape[0]
                    for a, w in zip(arrays, weights, strict=True)
                ]
            )
            * others[:, None, :]
        )
        # Nodes per value: the integrand's degree in u is the number of other methods sharing the value.
        shared = _shared_counts(values, owner, k)
        nodes_of = shared // 2 + 1  # (values,): exact for a polynomial of degree `shared`
        per_value = np.zeros((reps, values.size, k))  # P(rank = r) of each value
        for nodes in np.unique(nodes_of):
            sel = nodes_of == nodes
            u, wu = np.polynomial.legendre.leggauss(int(nodes))
            u, wu = (u + 1.0) / 2.0, wu / 2.0  # on [0, 1]
            q = greater[:, :, sel, None] + equal[:, :, sel, None] * (1.0 - u)  # (K, reps, values, nodes)
            dist = _poisson_binomial(q)  # (K + 1, reps, values, nodes)
            per_value[:, sel, :] = np.moveaxis(dist[:k] @ wu, 0, -1)  # (reps, values, K)
        for i in range(k):
            sel = owner == i
            out[:, i, :] += np.einsum("rv,rvk->rk", vweight[:, sel], per_value[:, sel, :])
    return out / tasks


def rank_distribution(
    scores: Sequence[ArrayLike],
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    rng: np.random.Generator,
    chunk: int = 200,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The probability of each method's rank, averaged over tasks, with CIs.

    Rank 0 is the best. ``[i, r]`` is the probability that, drawing one run
    of every method on a task, method ``i`` has exactly ``r`` methods scoring
    above it, ties broken uniformly at random; averaged over tasks. This is
    the rank comparison of the rliable paper (its Colab's
    ``get_rank_matrix``, which rliable 1.2's package does not ship): there it
    is a Monte Carlo estimate from 100,000 draws; here it is computed exactly
    (the limit of those draws), and bootstrapped like
    :func:`probability_of_improvement_matrix` (each method's runs resampled
    independently, per task).

    Args:
        scores: ``K`` arrays, each ``(runs_k,)`` or ``(runs_k, tasks)``, NaN-free.
        reps, confidence: As :func:`bootstrap_ci`.
        rng: Draws method 0's indices, then method 1's, and so on.
        chunk: Replicates computed at once (memory: about ``chunk · K · runs ·
            K²/2 · 8`` bytes).

    Returns:
        ``(probability, low, high)``, each ``(K, K ranks)``; every row of
        ``probability`` and every column sums to 1 (up to rounding).
    """
    _check_confidence(confidence, reps)
    arrays = [_scores_2d(s, f"scores[{k}]") for k, s in enumerate(scores)]
    if len({a.shape[1] for a in arrays}) > 1:
        raise ValueError("every score array must have the same tasks")
    k = len(arrays)
    if k == 0 or any(a.size == 0 for a in arrays):
        nan = np.full((k, k), np.nan)
        return nan, nan.copy(), nan.copy()
    point = _rank_point(arrays, [np.ones((1, *a.shape)) for a in arrays])[0]
    counts = [_resample_counts(rng, reps, a.shape[0], a.shape[1]) for a in arrays]  # (reps, runs_k, tasks)
    boot = np.concatenate(
        [_rank_point(arrays, [c[s : s + chunk] for c in counts]) for s in range(0, reps, chunk)]
    )  # (reps, K, K)
    low, high = _percentile_interval(boot, confidence, axis=0)
    return point, np.asarray(low), np.asarray(high)


# ------------------------------------------- learning curves and rankings


def check_statistic(statistic: str) -> None:
    """Refuses a curve statistic other than :data:`Statistic`'s (``ValueError``)."""
    if statistic not in ("iqm", "mean"):
        raise ValueError(f"statistic must be 'iqm' or 'mean', got {statistic!r}")


def curve_with_ci(
    curves: NDArray[np.float64], statistic: str, reps: int, seed: int
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(seeds, episodes) -> the pointwise ``statistic`` (:func:`iqm_curve` or
    :func:`mean_curve`) with its 95% bootstrap band: ``(point, low, high)``."""
    if statistic == "iqm":
        return iqm_curve(curves, reps=reps, confidence=0.95, seed=seed)
    return mean_curve(curves, reps=reps, confidence=0.95, seed=seed)


def statistic_curves(returns: ArrayLike, window: int = 100, statistic: Statistic = "iqm") -> NDArray[np.float64]:
    """Per configuration, the across-seed statistic of the per-seed rolling mean.

    Args:
        returns: Shape ``(configs, seeds, episodes)``; NaN = no record.
        window: Trailing window of :func:`rolling_mean`.
        statistic: ``"iqm"`` (pointwise IQM over the seeds with a value) or
            ``"mean"``.

    Returns:
        Shape ``(configs, episodes)``; NaN where no seed has a value.
    """
    check_statistic(statistic)
    x = np.asarray(returns, dtype=np.float64)
    if x.ndim != 3:
        raise ValueError(f"returns must be (configs, seeds, episodes), got shape {x.shape}")
    return curve_statistic(rolling_mean(x, window), statistic)


def curve_statistic(smoothed: NDArray[np.float64], statistic: str) -> NDArray[np.float64]:
    """(configs, seeds, episodes) -> (configs, episodes): the across-seed point
    ``statistic`` of each episode over the seeds with a value (NaN: none)."""
    if statistic == "mean":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns
            return np.nanmean(smoothed, axis=1)
    # reps does not affect the point estimate; 1 keeps this cheap.
    return np.stack([iqm_curve(c, reps=1, seed=0)[0] for c in smoothed])


def last_finite(curves: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """Per row of (rows, episodes): last finite value (NaN if none) and its index (-1)."""
    finite = np.isfinite(curves)
    n = curves.shape[-1]
    last = np.where(finite.any(axis=-1), n - 1 - np.argmax(finite[:, ::-1], axis=-1), -1)
    values = np.where(last >= 0, curves[np.arange(len(curves)), np.maximum(last, 0)], np.nan)
    return values, last


def descending_order(final: NDArray[np.float64]) -> NDArray[np.intp]:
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
    final, _ = last_finite(statistic_curves(returns, window, statistic))
    return descending_order(final), final


def _distinct(values: Sequence[str]) -> list[str]:
    return list(dict.fromkeys(values))


def _pooled_statistic(values: NDArray[np.float64], statistic: str) -> float:
    v = values[~np.isnan(values)]
    if v.size == 0:
        return float("nan")
    return float(iqm(v)) if statistic == "iqm" else float(v.mean())


def _scores_by_config(
    final_scores: ArrayLike, axis_values: Mapping[str, Sequence[str]], axes: Sequence[str]
) -> NDArray[np.float64]:
    """``final_scores`` as (configs, seeds), checked against ``axis_values[axis]`` for ``axes``."""
    scores = np.asarray(final_scores, dtype=np.float64)
    if scores.ndim == 1:
        scores = scores[:, None]
    if scores.ndim != 2:
        raise ValueError(f"final_scores must be (configs, seeds), got shape {scores.shape}")
    n_cfg = scores.shape[0]
    for axis in axes:
        if axis not in axis_values:
            raise KeyError(f"unknown axis {axis!r}; known: {', '.join(axis_values)}")
        if len(axis_values[axis]) != n_cfg:
            raise ValueError(f"axis {axis!r} has {len(axis_values[axis])} values for {n_cfg} configurations")
    return scores


def sensitivity_table(
    final_scores: ArrayLike,
    axis_values: Mapping[str, Sequence[str]],
    x_axis: str,
    y_axis: str,
    statistic: Statistic = "iqm",
) -> tuple[list[str], list[str], NDArray[np.float64], NDArray[np.int64]]:
    """The cells of :func:`cartq_jax.sweep.plots.sensitivity_figure`.

    Args:
        final_scores: Shape ``(configs, seeds)``, e.g. each agent's mean return
            over its last 100 episodes; NaN entries are ignored.
        axis_values: Axis name -> ``configs`` value labels (strings).
        x_axis, y_axis: Keys of ``axis_values``. If equal, the table has one
            row (``y_values == ["all"]``) pooling only by ``x_axis``.
        statistic: ``"iqm"`` (:func:`iqm` of the pooled
            agents) or ``"mean"``.

    Returns:
        ``(x_values, y_values, table, counts)``: distinct values in order of
        first appearance; ``table`` of shape ``(ny, nx)`` with the statistic
        over all agents (all seeds of all configurations) having that pair of
        values, NaN for a cell without any finite score; ``counts`` of shape
        ``(ny, nx)``, the number of configurations pooled in each cell.
    """
    check_statistic(statistic)
    scores = _scores_by_config(final_scores, axis_values, (x_axis, y_axis))  # (configs, seeds)
    n_cfg = scores.shape[0]
    xs = [str(v) for v in axis_values[x_axis]]
    ys = ["all"] * n_cfg if y_axis == x_axis else [str(v) for v in axis_values[y_axis]]
    x_values, y_values = _distinct(xs), _distinct(ys)
    table = np.full((len(y_values), len(x_values)), np.nan)
    counts = np.zeros((len(y_values), len(x_values)), dtype=np.int64)
    xi = np.array([x_values.index(v) for v in xs], dtype=np.intp)  # (configs,)
    yi = np.array([y_values.index(v) for v in ys], dtype=np.intp)  # (configs,)
    for r in range(len(y_values)):
        for c in range(len(x_values)):
            sel = (yi == r) & (xi == c)
            counts[r, c] = int(sel.sum())
            if counts[r, c]:
                table[r, c] = _pooled_statistic(scores[sel].ravel(), statistic)
    return x_values, y_values, table, counts
