"""Per-dimension bin discretizer with ``numpy.linspace`` edges and
``numpy.digitize`` semantics, for traced, per-agent bin counts.

A dimension with bin count ``b`` and bounds ``(low, high)`` has the ``b - 1``
edges ``np.linspace(low, high, b - 1)``; an observation value ``v`` falls in
bin ``np.digitize(v, edges)``, i.e. the number of edges ``<= v``, in
``0 .. b - 1``. Values below ``low`` land in bin 0, values at or above ``high``
in bin ``b - 1``; ``b = 1`` ignores the dimension. (XLA on CPU flushes
subnormal floats to zero, so a value within ~1e-38 of an edge at 0 counts as
0; CartPole observations never are subnormal.) The seed paper's "10
segments" per observation is ``bins = (11, 11, 11, 11)``.

Bin counts and bounds are traced values, so agents with different bins share
one compiled program: the edges are padded with NaN to a static maximum
(``max_edges``, compared false against every value) and the per-dimension bin
indices are combined into one mixed-radix index into a table padded to a
static ``num_states``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from cartq_jax._struct import pytree_dataclass

PAPER_BINS = (11, 11, 11, 11)
"""The seed paper's bin counts (10 segments cut by ``np.linspace``)."""

PAPER_BOUNDS = ((-2.4, 2.4), (-4.0, 4.0), (-0.2095, 0.2095), (-4.0, 4.0))
"""The seed paper's bounds for ``(x, x_dot, theta, theta_dot)``."""


@pytree_dataclass
class Discretizer:
    """Edges and strides of one agent's discretizer.

    Attributes:
        edges: Bin edges, NaN-padded past each dimension's ``bins - 1``;
            shape (dims, max_edges).
        strides: C-order mixed-radix strides, ``strides[d] = prod(bins[d+1:])``;
            shape (dims,), int32.
        num_states: ``prod(bins)``, the number of table rows this agent uses;
            shape (), int32.
    """

    edges: jax.Array  # (dims, max_edges)
    strides: jax.Array  # (dims,)
    num_states: jax.Array  # ()


def linspace_edges(bins: jax.Array, bounds: jax.Array, max_edges: int) -> jax.Array:
    """``np.linspace(low, high, bins - 1)`` per dimension, NaN-padded.

    Computed with NumPy's own operation order (``j * step + low``, last edge
    set to ``high``) so the edges are bit-identical to ``np.linspace`` for
    bounds of the same dtype: float32 by default (NumPy 2 computes a float32
    linspace in float32), float64 under ``jax_enable_x64``.

    Args:
        bins: Bin counts, shape (dims,), each >= 1.
        bounds: ``(low, high)`` per dimension, shape (dims, 2), low < high.
        max_edges: Static padded width, at least ``max(bins) - 1``.

    Returns:
        Edges, shape (dims, max_edges).
    """
    num_edges = bins[:, None] - 1  # (dims, 1)
    div = num_edges - 1
    low, high = bounds[:, :1], bounds[:, 1:]  # (dims, 1)
    j = jnp.arange(max_edges)[None, :]  # (1, max_edges)
    step = (high - low) / jnp.maximum(div, 1).astype(bounds.dtype)
    edges = j.astype(bounds.dtype) * step + low
    edges = jnp.where((j == div) & (div > 0), high, edges)
    return jnp.where(j < num_edges, edges, jnp.nan)


def make_discretizer(bins: jax.Array, bounds: jax.Array, max_edges: int) -> Discretizer:
    """Build a discretizer from traced bin counts and bounds.

    Args:
        bins: Bin counts, shape (dims,), int, each >= 1.
        bounds: ``(low, high)`` per dimension, shape (dims, 2).
        max_edges: Static padded edge count, ``>= max(bins) - 1`` (may be 0).

    Returns:
        The :class:`Discretizer`.
    """
    bins = jnp.asarray(bins, jnp.int32)
    bounds = jnp.asarray(bounds, dtype=jnp.result_type(float))
    suffix_products = jnp.cumprod(bins[::-1])[::-1]  # prod(bins[d:])
    strides = jnp.concatenate([suffix_products[1:], jnp.ones((1,), jnp.int32)])
    return Discretizer(
        edges=linspace_edges(bins, bounds, max_edges),
        strides=strides,
        num_states=suffix_products[0],
    )


def digitize(discretizer: Discretizer, obs: jax.Array) -> jax.Array:
    """Per-dimension bin indices, ``np.digitize(obs[d], edges[d])``: the
    number of edges ``<= obs[d]`` (NaN padding compares false).

    Args:
        discretizer: From :func:`make_discretizer`.
        obs: Observation, shape (dims,).

    Returns:
        Bin indices, shape (dims,), int32, each in ``0 .. bins[d] - 1``.
    """
    obs = jnp.asarray(obs)
    return jnp.sum(discretizer.edges <= obs[:, None], axis=1, dtype=jnp.int32)


def state_index(discretizer: Discretizer, obs: jax.Array) -> jax.Array:
    """Flat table row of ``obs`` (shape (dims,)): the C-order index of its
    bin tuple, int32 ()."""
    return jnp.sum(digitize(discretizer, obs) * discretizer.strides, dtype=jnp.int32)


def num_states(bins) -> int:
    """``prod(bins)`` for concrete bin counts: the table rows an agent needs."""
    return int(np.prod(np.asarray(bins, dtype=np.int64)))
