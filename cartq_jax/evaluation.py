"""Greedy evaluation and rollouts of trained Q-tables.

Evaluation plays the table's greedy policy (no exploration, no learning) from
fresh resets under any :class:`~cartq_jax.env.EnvParams`, e.g. the official
CartPole-v1 rules (500-step cap) or the seed paper's 10,000-step cap.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from cartq_jax import agent, env
from cartq_jax.discretize import Discretizer, state_index
from cartq_jax.hparams import HParams, Shapes
from cartq_jax.trainer import discretizer


def greedy_episode(
    key: jax.Array, q_table: jax.Array, disc: Discretizer, env_params: env.EnvParams
) -> tuple[jax.Array, jax.Array]:
    """Play one greedy episode until termination or truncation.

    Returns:
        ``(return, length)`` scalars.
    """
    _, state = env.reset(key, env_params)

    def cond(carry):
        return jnp.logical_not(carry[2])

    def body(carry):
        state, total, _ = carry
        action = agent.greedy_action(q_table[state_index(disc, env.observation(state))])
        _, state, reward, terminated, truncated = env.step_env(state, action, env_params)
        return state, total + reward, terminated | truncated

    state, total, _ = jax.lax.while_loop(
        cond, body, (state, jnp.zeros((), jnp.result_type(float)), jnp.bool_(False))
    )
    return total, state.time


def evaluate(
    key: jax.Array,
    q_table: jax.Array,
    hparams: HParams,
    shapes: Shapes,
    num_episodes: int,
    env_params: env.EnvParams | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Greedy returns of one agent's table over ``num_episodes`` episodes.

    Args:
        key: Typed key, split into one key per episode.
        q_table: Shape (num_states, 2).
        hparams: The agent's hyperparameters (its discretizer, and its
            environment unless ``env_params`` is given).
        shapes: The static shapes the table was trained with.
        num_episodes: Evaluation episodes, >= 1 (static).
        env_params: Rules to evaluate under; default the training rules.

    Returns:
        ``(returns, lengths)``, each shape (num_episodes,).
    """
    params = hparams.env if env_params is None else env_params
    keys = jax.random.split(key, num_episodes)
    disc = discretizer(hparams, shapes)
    return jax.vmap(greedy_episode, in_axes=(0, None, None, None))(keys, q_table, disc, params)


@functools.partial(jax.jit, static_argnames=("shapes", "num_episodes"))
def evaluate_batch(
    keys: jax.Array,
    q_tables: jax.Array,
    hparams: HParams,
    shapes: Shapes,
    num_episodes: int,
    env_params: env.EnvParams | None = None,
) -> tuple[jax.Array, jax.Array]:
    """:func:`evaluate` for a batch of agents: keys (agents,), tables
    (agents, num_states, 2), batched hparams; ``env_params`` unbatched and
    shared by all agents (None: each agent's own rules). Returns arrays of
    shape (agents, num_episodes)."""
    one = functools.partial(evaluate, shapes=shapes, num_episodes=num_episodes, env_params=env_params)
    return jax.vmap(one)(keys, q_tables, hparams)


@functools.partial(jax.jit, static_argnames=("shapes", "max_steps"))
def rollout(
    key: jax.Array,
    q_table: jax.Array,
    hparams: HParams,
    shapes: Shapes,
    max_steps: int,
    env_params: env.EnvParams | None = None,
) -> dict[str, jax.Array]:
    """One greedy episode recorded step by step, for plotting and rendering.

    Returns:
        A dict of arrays of shape (max_steps + 1,): ``x``, ``theta`` (the
        state before each step, the start state first), ``action`` (the
        action taken from that state) and ``alive`` (true while the episode
        runs; frames after the end repeat the final state). ``length`` is the
        episode length, a scalar.
    """
    params = hparams.env if env_params is None else env_params
    disc = discretizer(hparams, shapes)
    _, start = env.reset(key, params)

    def body(carry, _):
        state, done = carry
        action = agent.greedy_action(q_table[state_index(disc, env.observation(state))])
        _, nxt, _, terminated, truncated = env.step_env(state, action, params)
        out = {"x": state.x, "theta": state.theta, "action": action, "alive": jnp.logical_not(done)}
        nxt = jax.tree.map(lambda a, b: jnp.where(done, b, a), nxt, state)
        return (nxt, done | terminated | truncated), out

    (final, _), frames = jax.lax.scan(body, (start, jnp.bool_(False)), None, length=max_steps + 1)
    frames["length"] = final.time
    return frames
