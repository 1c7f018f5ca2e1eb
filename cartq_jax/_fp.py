"""Every trick that keeps an agent's floating-point results independent of
the compiled program around it, each with its reason.

An agent's results must depend only on its seed and its own hyperparameters,
never on the batch it trains in, the other agents, the number of devices or
the chunk length. XLA:CPU compiles each of those into another program, and
three things differ between programs unless they are pinned here:

* **Fused multiply-adds** (:func:`rounded`). LLVM contracts ``a + b * c``
  into one FMA wherever the two operations meet, and where they meet depends
  on the whole program.
* **Copies forced by buffer reuse** (:func:`after`). An in-place update that
  XLA cannot order after a read of the same buffer makes XLA copy the buffer
  (a whole Q-table or record array, every step), which changes the program's
  fusions and so its roundings, besides its speed.
* **Degenerate batch sizes** (:data:`MIN_AGENTS_PER_DEVICE`,
  :data:`MIN_AGENTS_PER_DEVICE_METHODS`, :func:`min_agents_per_device`): a
  chunk compiled for too few agents per device is rewritten into another
  program, so batches are padded with copies of an agent up to a minimum.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

if TYPE_CHECKING:
    from cartq_jax.hparams import Shapes


def rounded(x: jax.Array) -> jax.Array:
    """``x``, rounded to its dtype before any use (a product, say).

    XLA:CPU lets LLVM contract ``a + b * c`` into one fused multiply-add
    wherever the two operations meet, and where they meet depends on the whole
    program (its fusions, its loops, which other methods it compiles in;
    ``optimization_barrier`` does not stop LLVM inside a native loop). A value
    that goes through here reaches its users through a select on a condition
    the compiler cannot decide (``x != x``, false for the finite values
    training sees), so it is rounded first in every program and an agent's
    values do not depend on its batch.
    """
    return jnp.where(x != x, jnp.zeros_like(x), x)


def after(value: jax.Array, read: jax.Array) -> jax.Array:
    """``value``, exactly, but computed only once ``read`` is: ``value + read * 0``.

    ``read * 0`` is exactly 0 for the finite values training reads, so the
    result is ``value`` bit for bit. The dependency makes the write that uses
    the result wait for ``read`` (a read of the buffer being written), so XLA
    updates the buffer in place instead of copying it to keep the old values.
    """
    return value + read * 0.0


MIN_AGENTS_PER_DEVICE = 8
"""Fewest agents per device a chunk is compiled for; smaller batches are padded
with copies of an agent. With one agent XLA rewrites the record scatter into a
dynamic-update-slice that copies the whole record array every step; with
exactly two, the chunk compiled as one native loop gave the second agent other
results than the reference (``tests/test_engine.py`` pins this); and a step
costs about the same for 2 agents as for 8."""

MIN_AGENTS_PER_DEVICE_METHODS = 16
"""The same minimum for a batch that compiles in a new method (some
:attr:`~cartq_jax.hparams.Shapes.features`, or tile coding): compiled for
exactly 8 agents per device, such a chunk gave every agent other values than
the reference (tile coding, Double Q, 3-step returns and shaping together;
measured with 8, 12, 16, 24 and 32 agents, only 8 differed)."""


def min_agents_per_device(shapes: Shapes) -> int:
    """:data:`MIN_AGENTS_PER_DEVICE`, or :data:`MIN_AGENTS_PER_DEVICE_METHODS`
    for a batch with new methods."""
    plain = not shapes.features and shapes.tilings == 1
    return MIN_AGENTS_PER_DEVICE if plain else MIN_AGENTS_PER_DEVICE_METHODS
