"""Floating-point rounding that does not depend on the compiled program."""

from __future__ import annotations

import jax
import jax.numpy as jnp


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
