"""Per-dimension bin discretizer with ``numpy.linspace`` edges and
``numpy.digitize`` semantics, for traced, per-agent bin counts.

A dimension with bin count ``b`` and bounds ``(low, high)`` has the ``b - 1``
edges ``np.linspace(low, high, b - 1)``; an observation value ``v`` falls in
bin ``np.digitize(v, edges)``, i.e. the number of edges ``<= v``, in
``0 .. b - 1``. Values below ``low`` land in bin 0, values at or above ``high``
in bin ``b - 1``; ``b = 1`` ignores the dimension. Explicit edges (any
increasing sequence, e.g. the 162 boxes of :data:`BOXES_162_EDGES`) may
replace the ``linspace`` ones, and tile coding uses offset copies of them
(:func:`tile_offsets`). (XLA on CPU flushes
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

from cartq_jax._fp import rounded
from cartq_jax._struct import pytree_dataclass

PAPER_BINS = (11, 11, 11, 11)
"""The seed paper's bin counts (10 segments cut by ``np.linspace``)."""

PAPER_BOUNDS = ((-2.4, 2.4), (-4.0, 4.0), (-0.2095, 0.2095), (-4.0, 4.0))
"""The seed paper's bounds for ``(x, x_dot, theta, theta_dot)``."""


_DEG = float(np.pi / 180.0)

BOXES_162_EDGES = (
    (-0.8, 0.8),
    (-0.5, 0.5),
    (-6 * _DEG, -1 * _DEG, 0.0, 1 * _DEG, 6 * _DEG),
    (-50 * _DEG, 50 * _DEG),
)
"""The 3·3·6·3 = 162 boxes of Barto, Sutton & Anderson (1983), as edges for
``(x, x_dot, theta, theta_dot)``: x at ±0.8 m, ẋ at ±0.5 m/s, θ at 0, ±1°
and ±6°, θ̇ at ±50°/s (angles in radians)."""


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


def tile_offsets(tilings: jax.Array, num_tilings: int, dims: int) -> jax.Array:
    """Displacement of each tiling as a fraction of one bin width, in [0, 1).

    Tiling ``t`` is moved by ``t * (1, 3, 5, 7) / tilings`` bin widths modulo
    one (Sutton & Barto §9.5.4: odd, asymmetric displacements, so the tilings
    do not all shift along the diagonal). Tilings ``>= tilings`` get 0.

    Args:
        tilings: The agent's tiling count, int scalar >= 1.
        num_tilings: Static number of tilings to give offsets for.
        dims: Static number of dimensions.

    Returns:
        Shape (num_tilings, dims).
    """
    t = jnp.arange(num_tilings)[:, None]  # (num_tilings, 1)
    odd = 2 * jnp.arange(dims)[None, :] + 1  # (1, dims)
    count = jnp.maximum(tilings, 1)
    return jnp.where(t < count, ((t * odd) % count) / count.astype(jnp.result_type(float)), 0.0)


def make_discretizer(
    bins: jax.Array,
    bounds: jax.Array,
    max_edges: int,
    offset: jax.Array | None = None,
    explicit_edges: jax.Array | None = None,
) -> Discretizer:
    """Build a discretizer from traced bin counts and bounds.

    Args:
        bins: Bin counts, shape (dims,), int, each >= 1.
        bounds: ``(low, high)`` per dimension, shape (dims, 2).
        max_edges: Static padded edge count, ``>= max(bins) - 1`` (may be 0).
        offset: Optional displacement per dimension in bin widths (one row
            of :func:`tile_offsets`), shape (dims,): every edge moves up by
            ``offset * (high - low) / (bins - 2)`` (by ``high - low`` for 2
            bins). None: the plain ``linspace`` edges.
        explicit_edges: Optional edges to use instead of ``linspace``,
            NaN-padded, shape (dims, E); with ``use`` from the tuple
            ``(use, edges)``: ``use`` a bool scalar.

    Returns:
        The :class:`Discretizer`.
    """
    bins = jnp.asarray(bins, jnp.int32)
    bounds = jnp.asarray(bounds, dtype=jnp.result_type(float))
    suffix_products = jnp.cumprod(bins[::-1])[::-1]  # prod(bins[d:])
    strides = jnp.concatenate([suffix_products[1:], jnp.ones((1,), jnp.int32)])
    edges = linspace_edges(bins, bounds, max_edges)
    if offset is not None:
        width = (bounds[:, 1] - bounds[:, 0]) / jnp.maximum(bins - 2, 1).astype(bounds.dtype)  # (dims,)
        edges = edges + rounded(offset * width)[:, None]  # no FMA: the same edges in every program
    if explicit_edges is not None:
        use, given = explicit_edges
        given = jnp.asarray(given, bounds.dtype)
        width = given.shape[-1]
        given = (
            given[:, :max_edges]
            if width >= max_edges
            else jnp.pad(given, ((0, 0), (0, max_edges - width)), constant_values=jnp.nan)
        )
        edges = jnp.where(use, given, edges)
    return Discretizer(edges=edges, strides=strides, num_states=suffix_products[0])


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
