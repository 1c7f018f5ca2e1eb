"""Fast greedy evaluation: :func:`cartq_jax.evaluation.evaluate_batch`, laid
out for XLA:CPU as the training engine is (:mod:`cartq_jax.engine.step`).

Every return and length here equals the reference's, bit for bit
(``tests/test_greedy.py``); only the layout and the control flow differ:

* **Lanes take jobs.** The reference plays every (agent, episode) pair as one
  element of a flat ``vmap`` of a ``while_loop``, so each step costs every
  pair, finished or not, until the longest episode ends. Here a fixed number
  of *lanes* play the pairs in order: a lane whose episode ends takes the
  next pair not yet started, so the steps run are the episodes' own lengths
  plus one tail of at most one episode per lane.
* **Per-lane scalars.** The lanes' bin edges and strides are rows of two
  arrays with a column per lane (:class:`_PackedDiscretizers`), read as
  (lanes,) vectors (:class:`~cartq_jax.engine.step.ScalarDiscretizer`), so
  the discretizer vectorizes across lanes instead of looping over a short
  per-lane axis of edges, and a lane that starts a new pair takes its
  agent's column with one gather per array.
* **Episode-end work on demand.** Recording an episode and taking the next
  pair (its start state, drawn for every pair before the loop, and its
  agent's edges) run in a ``lax.cond``, only on steps where some lane's
  episode ends.

An episode's result depends only on its key, its agent's table and
hyperparameters, so the lane count and the pairs beside it never change it.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cartq_jax import agent as agent_lib
from cartq_jax import env
from cartq_jax.discretize import Discretizer
from cartq_jax.engine.step import ScalarDiscretizer
from cartq_jax.hparams import HParams, Shapes
from cartq_jax.trainer import discretizers, tiling_rows

CPU_LANES = 16
"""Lanes per CPU device (episodes played at once): as for the training
slots, a native loop over a few lanes beats a wide one
(``docs/performance.md``)."""

MIN_LANES = 2
"""Fewest lanes: one lane compiles to scalar code whose physics round
otherwise than the reference's (``tests/test_greedy.py`` tests 2 and more)."""

GROUP = 64
"""Most agents per evaluation call of the streaming engine (one program per
executor serves every group up to this size)."""


def lanes(backend: str | None = None) -> int:
    """Lanes per device on ``backend`` (default JAX's): :data:`CPU_LANES` on
    CPU; elsewhere every pair of a group at once, as the reference plays them."""
    backend = backend or jax.default_backend()
    return CPU_LANES if backend == "cpu" else 1 << 30


def evaluation_shapes(shapes: Shapes) -> Shapes:
    """The part of ``shapes`` greedy play depends on (the table's layout:
    rows, tilings, edges), the rest set to fixed values: classes and runs that
    differ only in what training needs (episodes, window, history, features)
    share one evaluation program."""
    return Shapes(num_states=shapes.num_states, max_edges=shapes.max_edges, max_episodes=1, window=1,
                  tilings=shapes.tilings)  # fmt: skip


class _PackedDiscretizers(NamedTuple):
    """Every tiling's discretizer of one agent per column, packed into two arrays.

    A lane that takes a new pair takes its agent's column with one gather per
    array, and the loop carries two arrays, where a :class:`ScalarDiscretizer`
    per lane would carry a leaf per edge and stride (48 per tiling: 4
    dimensions of 11 edges, and 4 strides), each gathered and selected apart
    at every episode's end: XLA then compiled a much larger loop
    (``docs/performance.md``).
    """

    edges: jax.Array  # (tilings, dims, max_edges, columns)
    strides: jax.Array  # (tilings, dims, columns) int32

    @classmethod
    def of(cls, discs: list[Discretizer]) -> _PackedDiscretizers:
        """From :func:`~cartq_jax.trainer.discretizers`' list (one per tiling), vmapped over
        the agents (leaves (agents, ...))."""
        edges = jnp.stack([d.edges for d in discs], axis=1)  # (agents, tilings, dims, max_edges)
        strides = jnp.stack([d.strides for d in discs], axis=1)  # (agents, tilings, dims)
        return cls(jnp.moveaxis(edges, 0, -1), jnp.moveaxis(strides, 0, -1))

    def take(self, columns: jax.Array) -> _PackedDiscretizers:
        """The columns ``columns`` (an int array of agents), in that order."""
        return _PackedDiscretizers(self.edges[..., columns], self.strides[..., columns])

    def scalar(self) -> tuple[ScalarDiscretizer, ...]:
        """One :class:`ScalarDiscretizer` per tiling, each edge and stride a (columns,) row."""
        return tuple(
            ScalarDiscretizer(edges=tuple(tuple(row) for row in edges), strides=tuple(strides))
            for edges, strides in zip(self.edges, self.strides, strict=True)
        )


def _lane_rows(discs: _PackedDiscretizers, tilings: jax.Array, state: env.EnvState, shapes: Shapes):
    """The (lanes, tilings) table rows of each lane's state."""
    obs = env.state_values(state)
    scalar = discs.scalar()
    return jax.vmap(lambda d, t, o: tiling_rows([disc.row(o) for disc in d], t, shapes))(scalar, tilings, obs)


def _greedy(q_tables: jax.Array, agent: jax.Array, rows: jax.Array, tilings: jax.Array) -> jax.Array:
    """Each lane's greedy action: :func:`cartq_jax.learning.action_values`'
    sum over the tilings, then :func:`cartq_jax.agent.greedy_action`."""
    values = tuple(q_tables[agent, rows[:, 0], a] for a in range(q_tables.shape[-1]))
    for t in range(1, rows.shape[1]):
        values = tuple(jnp.where(t < tilings, v + q_tables[agent, rows[:, t], a], v) for a, v in enumerate(values))
    return jax.vmap(agent_lib.greedy_action)(values)


@functools.partial(jax.jit, static_argnames=("shapes", "num_episodes", "lanes"))
def evaluate_lanes(
    keys: jax.Array,
    q_tables: jax.Array,
    hparams: HParams,
    shapes: Shapes,
    num_episodes: int,
    env_params: env.EnvParams,
    lanes: int = CPU_LANES,
    count: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """:func:`cartq_jax.evaluation.evaluate_batch` (the same returns and
    lengths, bit for bit), played by ``lanes`` lanes that take the
    (agent, episode) pairs in order.

    Args:
        keys: Typed keys, shape (agents,); each is split into one key per
            episode, as the reference does.
        q_tables: Policy tables, shape (agents, tilings * num_states, 2).
        hparams: Batched hyperparameters (the discretizers).
        shapes: The static shapes the tables were trained with.
        num_episodes: Evaluation episodes per agent, >= 1 (static).
        env_params: Unbatched rules shared by every agent, e.g. the official
            ``EnvParams()``. Bind them as constants (``functools.partial``
            under ``jit``), as the streaming engine does, and compare with a
            reference that binds them so too: XLA rounds the physics of
            constant and traced rules differently, and of per-agent rules
            differently again in different programs, so each agent's own
            rules are not offered here.
        lanes: Episodes played at once, >= :data:`MIN_LANES` (static; at
            most the pairs are used); lanes with no pair left idle.
        count: How many of the agents to play, an int32 scalar or (1,)
            array (traced: one program serves every group size up to the
            batch's); the others' returns and lengths are 0. Default all.

    Returns:
        ``(returns, lengths)``, each shape (agents, num_episodes).
    """
    num_agents = q_tables.shape[0]
    pairs = num_agents * num_episodes
    if lanes < MIN_LANES:
        raise ValueError(f"evaluate_lanes: lanes must be >= {MIN_LANES}, got {lanes}")
    lanes = min(lanes, max(pairs, MIN_LANES))
    jobs = num_agents if count is None else jnp.reshape(count, ()).astype(jnp.int32)
    episode_keys = jax.vmap(lambda k: jax.random.split(k, num_episodes))(keys).reshape(-1)  # (pairs,)
    pairs_of = _Pairs(
        starts=jax.vmap(lambda k: env.reset(k, env_params)[1])(episode_keys),  # every pair's, at once
        discs=_PackedDiscretizers.of(jax.vmap(lambda h: discretizers(h, shapes))(hparams)),
        tilings=hparams.tilings,
        jobs=jobs * num_episodes,  # the first ``count`` agents' pairs
        num_episodes=num_episodes,
        env_params=env_params,
    )
    job = jnp.arange(lanes, dtype=jnp.int32)
    carry = _Lanes(
        job=job,
        taken=jnp.int32(lanes),
        **pairs_of.start(job)._asdict(),
        total=jnp.zeros((lanes,), jnp.result_type(float)),
        returns=jnp.zeros((pairs,), jnp.result_type(float)),
        lengths=jnp.zeros((pairs,), jnp.int32),
    )
    body = functools.partial(_lane_step, q_tables=q_tables, pairs_of=pairs_of, shapes=shapes)
    done = jax.lax.while_loop(lambda c: jnp.any(c.job < pairs_of.jobs), body, carry)
    return done.returns.reshape(num_agents, num_episodes), done.lengths.reshape(num_agents, num_episodes)


class _Start(NamedTuple):
    """What a lane holds of the pair it plays."""

    agent: jax.Array  # (lanes,) int32
    state: env.EnvState  # (lanes,) leaves
    discs: _PackedDiscretizers  # (..., lanes)
    tilings: jax.Array  # (lanes,) int32


class _Lanes(NamedTuple):
    """The loop's carry: each lane's pair and episode so far, and the results."""

    job: jax.Array  # (lanes,) int32: the pair each lane plays; >= jobs: none left
    taken: jax.Array  # () int32: pairs handed out so far
    agent: jax.Array
    state: env.EnvState
    discs: _PackedDiscretizers
    tilings: jax.Array
    total: jax.Array  # (lanes,): the running episode's return
    returns: jax.Array  # (pairs,)
    lengths: jax.Array  # (pairs,) int32


class _Pairs(NamedTuple):
    """The (agent, episode) pairs to play, agent-major, and the agents' data."""

    starts: env.EnvState  # (pairs,) leaves: each pair's start state
    discs: _PackedDiscretizers  # (..., agents)
    tilings: jax.Array  # (agents,)
    jobs: jax.Array  # () int32: pairs to play (the first ones)
    num_episodes: int
    env_params: env.EnvParams

    def start(self, job: jax.Array) -> _Start:
        """Lane data for (lanes,) pairs ``job`` (clipped into range): the
        agent, its start state and its discretizers."""
        job = jnp.clip(job, 0, jnp.maximum(self.jobs - 1, 0))
        agent = job // self.num_episodes
        state = jax.tree.map(lambda leaf: leaf[job], self.starts)
        return _Start(agent, state, self.discs.take(agent), self.tilings[agent])


def _lane_step(carry: _Lanes, *, q_tables: jax.Array, pairs_of: _Pairs, shapes: Shapes) -> _Lanes:
    """One greedy step of every lane; lanes whose episode ended record it and
    take the next pairs (in a ``cond``: only on steps where some lane ends)."""
    live = carry.job < pairs_of.jobs
    action = _greedy(q_tables, carry.agent, _lane_rows(carry.discs, carry.tilings, carry.state, shapes), carry.tilings)
    # The rules unbatched: a broadcast copy compiles to other roundings than the reference's.
    step = jax.vmap(lambda s, a: env.step_env(s, a, pairs_of.env_params))
    _, stepped, reward, terminated, truncated = step(carry.state, action)
    carry = carry._replace(
        state=env.reset_where(live, stepped, carry.state), total=jnp.where(live, carry.total + reward, carry.total)
    )
    done = live & (terminated | truncated)

    def end_episodes(carry: _Lanes) -> _Lanes:
        where = jnp.where(done, carry.job, carry.returns.shape[0])
        next_job = jnp.where(done, carry.taken + jnp.cumsum(done.astype(jnp.int32)) - 1, carry.job)
        new = pairs_of.start(next_job)
        kept = _Start(carry.agent, carry.state, carry.discs, carry.tilings)
        # ``done`` (lanes,) broadcasts over the packed discretizers' leading axes.
        start = jax.tree.map(lambda a, b: jnp.where(done, a, b), new, kept)
        return carry._replace(
            job=next_job,
            taken=carry.taken + jnp.sum(done.astype(jnp.int32)),
            **start._asdict(),
            total=jnp.where(done, 0.0, carry.total),
            returns=carry.returns.at[where].set(carry.total, mode="drop"),
            lengths=carry.lengths.at[where].set(carry.state.time, mode="drop"),
        )

    return jax.lax.cond(jnp.any(done), end_episodes, lambda c: c, carry)
