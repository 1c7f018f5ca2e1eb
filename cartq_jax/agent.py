"""Tabular Q-learning: the table, ε-greedy action selection and the TD update.

The table has shape (num_states, num_actions) and is float32 (the default JAX
float; float64 under ``jax_enable_x64``). Rows past an agent's own
``prod(bins)`` are padding and are never read or written.

On CPUs with FMA instructions XLA contracts ``a + b * c`` into one fused
multiply-add, so an update can differ from a plain-Python loop in the last bit
(``tests/test_agent.py`` checks exact equality with FMA disabled). Runs stay
bit-for-bit reproducible on the same machine.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from cartq_jax.env import NUM_ACTIONS


def init_q_table(num_states: int, q_init: jax.Array = 0.0) -> jax.Array:
    """A table filled with ``q_init``; shape (num_states, NUM_ACTIONS)."""
    return jnp.full((num_states, NUM_ACTIONS), q_init, dtype=jnp.result_type(float))


def greedy_action(q_row) -> jax.Array:
    """``argmax`` over actions with ties to the lowest action (NumPy's rule).

    Args:
        q_row: Action values of one state, shape (num_actions,), or a sequence
            of num_actions scalars; finite (tables never hold NaN).

    Returns:
        The action, int32 scalar.
    """
    best_value, best_action = q_row[0], jnp.int32(0)
    for a in range(1, len(q_row)):
        better = q_row[a] > best_value
        best_value = jnp.where(better, q_row[a], best_value)
        best_action = jnp.where(better, jnp.int32(a), best_action)
    return best_action


def epsilon_greedy(key: jax.Array, q_row: jax.Array, epsilon: jax.Array) -> jax.Array:
    """With probability ``epsilon`` a uniformly random action, else greedy.

    Args:
        key: Typed PRNG key, consumed here (one draw of two uniforms).
        q_row: Action values of the current state, shape (num_actions,).
        epsilon: Exploration rate in [0, 1].

    Returns:
        The action, int32 scalar.
    """
    explore_u, action_u = jax.random.uniform(key, (2,))
    return epsilon_greedy_from_uniform(explore_u, action_u, q_row, epsilon)


def epsilon_greedy_from_uniform(explore_u: jax.Array, action_u: jax.Array, q_row, epsilon: jax.Array) -> jax.Array:
    """:func:`epsilon_greedy` from two given uniform draws in [0, 1): explore
    if ``explore_u < epsilon``, then take action ``floor(action_u * actions)``."""
    random_action = jnp.floor(action_u * len(q_row)).astype(jnp.int32)
    return jnp.where(explore_u < epsilon, random_action, greedy_action(q_row))


def td_target(
    q_next_row,
    reward: jax.Array,
    terminated: jax.Array,
    gamma: jax.Array,
    bootstrap_terminal: jax.Array,
) -> jax.Array:
    """``r + γ · max_a' Q(s', a') · (1 − terminated)``, Q-learning's target.

    ``q_next_row`` holds the next state's action values, as in
    :func:`greedy_action`.

    Truncation does not stop the bootstrap; termination does, unless
    ``bootstrap_terminal`` (the common tutorial update that bootstraps through
    termination as well).
    """
    cut = terminated & jnp.logical_not(bootstrap_terminal)
    best_next = functools.reduce(jnp.maximum, q_next_row)
    return reward + gamma * best_next * (1.0 - cut.astype(best_next.dtype))


def q_update(
    q_table: jax.Array,
    state: jax.Array,
    action: jax.Array,
    target: jax.Array,
    alpha: jax.Array,
) -> jax.Array:
    """``Q(s,a) ← Q(s,a) + α · (target − Q(s,a))`` for one transition.

    Args:
        q_table: Shape (num_states, num_actions).
        state, action: The transition's table row and action (int scalars).
            A ``state`` outside the table leaves it unchanged.
        target: The TD target (:func:`td_target`).
        alpha: Learning rate in (0, 1].

    Returns:
        The updated table, same shape.
    """
    current = q_table[state, action]
    return q_table.at[state, action].set(current + alpha * (target - current), mode="drop")
