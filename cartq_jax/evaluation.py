"""Greedy evaluation and rollouts of trained Q-tables.

Evaluation plays the table's greedy policy (no exploration, no learning) from
fresh resets under any :class:`~cartq_jax.env.EnvParams`, e.g. the official
CartPole-v1 rules (500-step cap) or the seed paper's 10,000-step cap.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from cartq_jax import agent as agent_lib
from cartq_jax import env, learning
from cartq_jax.discretize import Discretizer, state_index
from cartq_jax.hparams import HParams, Shapes
from cartq_jax.trainer import discretizers, tiling_rows


def greedy_episode(
    key: jax.Array,
    q_tables: jax.Array,
    agent: jax.Array,
    discs: list[Discretizer],
    tilings: jax.Array,
    shapes: Shapes,
    env_params: env.EnvParams,
) -> tuple[jax.Array, jax.Array]:
    """Play one greedy episode of agent ``agent`` until termination or truncation.

    Args:
        key: Typed key for the start state.
        q_tables: Policy tables of all agents (:func:`cartq_jax.trainer.policy_table`),
            shape (agents, tilings * num_states, 2).
        agent: Which table to play, int scalar.
        discs: That agent's discretizer per tiling (:func:`cartq_jax.trainer.discretizers`).
        tilings: That agent's tiling count.
        shapes: The static shapes the tables were trained with.
        env_params: Rules to play under.

    Returns:
        ``(return, length)`` scalars.
    """
    _, state = env.reset(key, env_params)

    def cond(carry):
        return jnp.logical_not(carry[2])

    def body(carry):
        state, total, _ = carry
        rows = tiling_rows([state_index(d, env.observation(state)) for d in discs], tilings, shapes)
        action = agent_lib.greedy_action(learning.action_values(q_tables[agent], rows, tilings))
        _, state, reward, terminated, truncated = env.step_env(state, action, env_params)
        return state, total + reward, terminated | truncated

    state, total, _ = jax.lax.while_loop(cond, body, (state, jnp.zeros((), jnp.result_type(float)), jnp.bool_(False)))
    return total, state.time


@functools.partial(jax.jit, static_argnames=("shapes", "num_episodes"))
def evaluate_batch(
    keys: jax.Array,
    q_tables: jax.Array,
    hparams: HParams,
    shapes: Shapes,
    num_episodes: int,
    env_params: env.EnvParams | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Greedy returns of a batch of trained tables.

    Every (agent, episode) pair is one element of a single flat vmap, so an
    agent's evaluation is bit-identical whatever else is in the batch and
    however the batch is sharded.

    Args:
        keys: Typed keys, shape (agents,); each is split into one key per
            episode.
        q_tables: Policy tables (:func:`cartq_jax.trainer.policy_table`),
            shape (agents, tilings * num_states, 2).
        hparams: Batched hyperparameters (discretizers, and the rules unless
            ``env_params`` is given).
        shapes: The static shapes the tables were trained with.
        num_episodes: Evaluation episodes per agent, >= 1 (static).
        env_params: Unbatched rules shared by every agent (e.g. the official
            ``EnvParams()``); None: each agent's own training rules.

    Returns:
        ``(returns, lengths)``, each shape (agents, num_episodes).
    """
    num_agents = q_tables.shape[0]
    episode_keys = jax.vmap(lambda k: jax.random.split(k, num_episodes))(keys).reshape(-1)
    agents = jnp.repeat(jnp.arange(num_agents), num_episodes)  # (agents * num_episodes,)
    discs = jax.vmap(lambda h: discretizers(h, shapes))(hparams)

    def one(key, agent):
        disc = jax.tree.map(lambda leaf: leaf[agent], discs)
        params = jax.tree.map(lambda leaf: leaf[agent], hparams.env) if env_params is None else env_params
        return greedy_episode(key, q_tables, agent, disc, hparams.tilings[agent], shapes, params)

    returns, lengths = jax.vmap(one)(episode_keys, agents)
    return returns.reshape(num_agents, num_episodes), lengths.reshape(num_agents, num_episodes)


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
    discs = discretizers(hparams, shapes)
    _, start = env.reset(key, params)

    def body(carry, _):
        state, done = carry
        rows = tiling_rows([state_index(d, env.observation(state)) for d in discs], hparams.tilings, shapes)
        action = agent_lib.greedy_action(learning.action_values(q_table, rows, hparams.tilings))
        _, nxt, _, terminated, truncated = env.step_env(state, action, params)
        out = {"x": state.x, "theta": state.theta, "action": action, "alive": jnp.logical_not(done)}
        nxt = jax.tree.map(lambda a, b: jnp.where(done, b, a), nxt, state)
        return (nxt, done | terminated | truncated), out

    (final, _), frames = jax.lax.scan(body, (start, jnp.bool_(False)), None, length=max_steps + 1)
    frames["length"] = final.time
    return frames
