"""The discretizer equals np.digitize over np.linspace edges, bit for bit."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from cartq_jax.discretize import PAPER_BINS, PAPER_BOUNDS, digitize, make_discretizer, state_index

MAX_BINS = 16


@st.composite
def dimension(draw, dtype):
    bins = draw(st.integers(1, MAX_BINS))
    low = draw(st.floats(-10, 10, allow_nan=False, allow_subnormal=False, width=32))
    width = draw(st.floats(2.0**-10, 20, allow_nan=False, width=32))
    low, high = dtype(low), dtype(low) + dtype(width)
    edges = np.linspace(low, high, bins - 1)
    assert edges.dtype == dtype
    # XLA on CPU flushes subnormals to zero (documented): no subnormal edges either.
    assume(not np.any((edges != 0) & (np.abs(edges) < np.finfo(dtype).tiny)))
    # Values on the edges exactly, just beside them, inside and far outside.
    candidates = [*edges, *np.nextafter(edges, np.inf), *np.nextafter(edges, -np.inf)]
    candidates += [low - 100, high + 100, (low + high) / 2]
    # XLA on CPU flushes subnormals to zero; observations never are subnormal.
    candidates = [v for v in candidates if not 0 < abs(v) < np.finfo(dtype).tiny]
    floats = st.floats(-50, 50, width=32, allow_subnormal=False)
    values = draw(st.lists(st.sampled_from(candidates) | floats, min_size=1, max_size=8))
    return bins, (low, high), np.asarray(values, dtype=dtype)


# Compiled once per observation count (the discretizer is an argument, not a constant).
_digitize_all = jax.jit(jax.vmap(digitize, in_axes=(None, 0)))
_state_index_all = jax.jit(jax.vmap(state_index, in_axes=(None, 0)))


def _check(dims, dtype):
    bins = np.array([d[0] for d in dims])
    bounds = np.array([d[1] for d in dims], dtype=dtype)
    disc = make_discretizer(jnp.asarray(bins), jnp.asarray(bounds), MAX_BINS - 1)
    n = min(len(d[2]) for d in dims)
    obs = np.stack([d[2][:n] for d in dims], axis=1)  # (n, dims)
    got = np.asarray(_digitize_all(disc, jnp.asarray(obs)))
    for k, (b, (low, high), _) in enumerate(dims):
        want = np.digitize(obs[:, k], np.linspace(low, high, b - 1))
        np.testing.assert_array_equal(got[:, k], want)
    flat = np.asarray(_state_index_all(disc, jnp.asarray(obs)))
    np.testing.assert_array_equal(flat, np.ravel_multi_index(tuple(got.T), tuple(bins)))


@settings(max_examples=150, deadline=None, derandomize=True)
@given(st.lists(dimension(np.float32), min_size=4, max_size=4))
def test_digitize_equals_numpy_float32(dims):
    _check(dims, np.float32)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(st.lists(dimension(np.float64), min_size=4, max_size=4))
def test_digitize_equals_numpy_float64(dims):
    with jax.enable_x64(True):
        _check(dims, np.float64)


def test_paper_discretizer_shape_and_corners():
    disc = make_discretizer(jnp.asarray(PAPER_BINS), jnp.asarray(PAPER_BOUNDS), 10)
    assert int(disc.num_states) == 11**4
    assert tuple(np.asarray(disc.strides)) == (1331, 121, 11, 1)
    assert int(state_index(disc, jnp.array([-9.0, -9.0, -9.0, -9.0]))) == 0
    assert int(state_index(disc, jnp.array([9.0, 9.0, 9.0, 9.0]))) == 11**4 - 1
    edges = np.asarray(disc.edges)
    # In the working dtype, as np.linspace computes for float32 bounds.
    np.testing.assert_array_equal(edges[0], np.linspace(np.float32(-2.4), np.float32(2.4), 10))


def test_one_bin_ignores_the_dimension_and_padding_is_never_counted():
    bins = jnp.array([1, 1, 6, 12])
    bounds = jnp.array([[-4.8, 4.8], [-0.5, 0.5], [-0.418879, 0.418879], [-0.872665, 0.872665]])
    disc = make_discretizer(bins, bounds, 15)  # padded wider than this agent needs
    idx = digitize(disc, jnp.array([1e6, -1e6, 1e6, 1e6]))
    assert idx.tolist() == [0, 0, 5, 11]
    assert int(disc.num_states) == 72
