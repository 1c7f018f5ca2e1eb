"""Per-episode schedules for the exploration rate and the learning rate.

A :class:`Schedule` is a pytree whose kind and parameters are all traced, so
agents with different schedules (even of different kinds) share one compiled
program. Values are functions of the episode index ``k = 0, 1, 2, ...`` (the
number of episodes the agent has finished).

optax's schedule factories (``linear_schedule``, ``exponential_decay``) branch
in Python on their arguments, so they cannot take traced, per-agent
parameters; the formulas below are written out and tested against optax for
concrete values (``tests/test_schedules.py``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from cartq_jax._struct import pytree_dataclass

CONSTANT, LINEAR, EXPONENTIAL, LOG = 0, 1, 2, 3
KIND_NAMES = ("constant", "linear", "exponential", "log")
PARAM_NAMES = {
    "constant": ("value",),
    "linear": ("start", "end", "step"),
    "exponential": ("start", "end", "rate"),
    "log": ("minimum", "divisor"),
}
"""Parameter names of each schedule kind, in the order they are stored."""


@pytree_dataclass
class Schedule:
    """A per-episode schedule: ``kind`` selects the formula, ``p`` holds its
    parameters in :data:`PARAM_NAMES` order (unused entries are 0).

    Attributes:
        kind: One of :data:`CONSTANT`, :data:`LINEAR`, :data:`EXPONENTIAL`,
            :data:`LOG`; int32 scalar.
        p: Parameters, shape (3,).
    """

    kind: jax.Array
    p: jax.Array  # (3,)


def _make(kind: int, *params: float) -> Schedule:
    p = np.zeros(3, dtype=jax.dtypes.canonicalize_dtype(np.float64))
    p[: len(params)] = params
    return Schedule(kind=np.int32(kind), p=p)


def constant(value: float) -> Schedule:
    """``value`` at every episode."""
    return _make(CONSTANT, value)


def linear(start: float, end: float, step: float) -> Schedule:
    """``max(end, start - step * k)``: the seed paper's ε is ``linear(1, 0, 1e-5)``."""
    return _make(LINEAR, start, end, step)


def exponential(start: float, end: float, rate: float) -> Schedule:
    """``start * rate**k``, never below ``end`` if rate < 1 (decay) and never
    above it if rate > 1 (growth), as ``optax.exponential_decay(start, 1, rate,
    end_value=end)``."""
    return _make(EXPONENTIAL, start, end, rate)


def log(minimum: float, divisor: float) -> Schedule:
    """``clip(1 - log10((k + 1) / divisor), minimum, 1)``, common in tabular
    CartPole code (e.g. ``minimum = 0.1, divisor = 25``)."""
    return _make(LOG, minimum, divisor)


def from_spec(spec: float | dict) -> Schedule:
    """Build a schedule from a number (constant) or a dict such as
    ``{"schedule": "log", "minimum": 0.1, "divisor": 25}``."""
    if not isinstance(spec, dict):
        return constant(float(spec))
    kind = spec["schedule"]
    return _make(KIND_NAMES.index(kind), *(float(spec[name]) for name in PARAM_NAMES[kind]))


def value(schedule: Schedule, episode: jax.Array) -> jax.Array:
    """The schedule's value at episode ``episode`` (traced int), a float scalar."""
    return evaluate(schedule.kind, schedule.p[0], schedule.p[1], schedule.p[2], episode)


def evaluate(kind: jax.Array, a: jax.Array, b: jax.Array, c: jax.Array, episode: jax.Array) -> jax.Array:
    """Every schedule's formula: kind ``kind`` with parameters ``p = (a, b, c)``
    (in :data:`PARAM_NAMES` order) at episode ``episode``.

    ``c**k`` is computed as ``exp(k * log(c))``, which XLA vectorizes across
    agents (``pow`` is a scalar libm call on CPU); the exponential schedule
    then agrees with optax to about ``k * 6e-8`` relative in float32
    (``tests/test_schedules.py``).
    """
    k = jnp.asarray(episode).astype(jnp.result_type(a))
    decayed = a * jnp.exp(k * jnp.log(c))
    # Elementwise, not a stacked (kinds,) array indexed by kind: under vmap that
    # would put the short kind axis innermost and compute one agent at a time.
    return jax.lax.select_n(
        kind,
        optax.constant_schedule(a)(k),
        jnp.maximum(b, a - c * k),
        jnp.where(c < 1, jnp.maximum(decayed, b), jnp.minimum(decayed, b)),
        jnp.clip(1.0 - jnp.log10((k + 1.0) / b), a, 1.0),
    )
