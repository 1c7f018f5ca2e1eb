"""The reference trainer: one agent's tabular Q-learning, one plain ``lax.scan``.

This module is the readable statement of what training does, written to be
checked against Sutton & Barto (§6.5, Q-learning) line by line. The fast,
batched engine (:mod:`cartq_jax.engine`) computes exactly the same values, bit
for bit (``tests/test_engine.py``), with its layout tuned for XLA:CPU.

A training step, for an agent with state ``s`` (table row ``state_row``):

1. Draw the step's uniforms: the counter-RNG words of ``(key, step)``
   (:func:`cartq_jax.counter_rng.step_bits`; lane 0 for the action, lanes 1-2
   for the next start state).
2. Act ε-greedily with the episode's ε (:func:`cartq_jax.agent.epsilon_greedy_from_uniform`).
3. Move the cart (:func:`cartq_jax.env.step_env`) and discretize the next
   observation.
4. ``Q(s, a) ← Q(s, a) + α (r + γ max_a' Q(s', a') − Q(s, a))``, the bootstrap
   cut on termination (unless ``bootstrap_terminal``), not on truncation.
5. If the episode ended: record its return and length, move the rolling
   window and the threshold bookkeeping on, restart from the start state of
   this step's draw, and take ε and α for the next episode.

An agent runs until it spends its episode or step budget, or (with
``stop_on_threshold``) reaches its threshold; from then on its state no longer
changes. Time can be cut into pieces (:func:`run` called repeatedly) without
changing any result: step ``t`` draws from the agent's key and ``t`` alone.

Memory per agent is bounded and independent of the run length: the padded
Q-table (``shapes.num_states * 2`` floats) and the per-episode records
(``shapes.max_episodes`` returns and lengths); the rolling mean over the last
``shapes.window`` episodes is a running sum over those records.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from cartq_jax import agent, counter_rng, env, schedules
from cartq_jax._struct import pytree_dataclass, replace
from cartq_jax.discretize import Discretizer, make_discretizer, state_index
from cartq_jax.hparams import HParams, Shapes

NUM_WORDS = 6
"""Counter-RNG words drawn per step: explore and action (lane 0), then the
four start-state uniforms (lanes 1 and 2)."""


@pytree_dataclass
class TrainState:
    """One agent's training state (leading agent axis when batched).

    Attributes:
        q_table: Action values, shape (num_states, 2).
        env_state: The environment's current state.
        state_row: Table row of the current observation, int32.
        key: The agent's typed key, never changed; step ``t`` draws
            ``counter_rng.step_bits(key, t, 6)``: words 0-1 for exploration
            and the random action, words 2-5 for the start state if step
            ``t`` ends the episode.
        step: Environment steps taken, int32.
        episode: Episodes finished, int32.
        episode_return: Return of the running episode so far.
        records: Row ``k`` holds episode ``k``'s return and length (steps,
            as a float: exact, as lengths are at most
            :data:`~cartq_jax.hparams.MAX_EPISODE_STEPS`); NaN and 0 until
            recorded; shape (max_episodes, 2). Read it through
            :attr:`returns` and :attr:`lengths`.
        recent_sum: Sum of the last ``min(window, episode)`` recorded returns.
        episodes_to_threshold: Episodes finished when the mean of the last
            ``window`` returns first reached ``threshold``; -1 if never.
        steps_to_threshold: Environment steps taken at that moment; -1 if never.
        epsilon: The exploration rate of the running episode,
            ``schedules.value(hparams.epsilon, episode)``, in [0, 1].
        alpha: The learning rate of the running episode,
            ``schedules.value(hparams.alpha, episode)``, in (0, 1].
    """

    q_table: jax.Array  # (num_states, 2)
    env_state: env.EnvState
    state_row: jax.Array  # ()
    key: jax.Array  # ()
    step: jax.Array  # ()
    episode: jax.Array  # ()
    episode_return: jax.Array  # ()
    records: jax.Array  # (max_episodes, 2)
    recent_sum: jax.Array  # ()
    episodes_to_threshold: jax.Array  # ()
    steps_to_threshold: jax.Array  # ()
    epsilon: jax.Array  # ()
    alpha: jax.Array  # ()

    @property
    def returns(self) -> jax.Array:
        """Return of episode ``k`` at index ``k``, NaN until recorded; shape
        (..., max_episodes)."""
        return self.records[..., 0]

    @property
    def lengths(self) -> jax.Array:
        """Length (steps) of episode ``k`` at index ``k``, 0 until recorded;
        shape (..., max_episodes), int32."""
        return self.records[..., 1].astype(np.int32)


def discretizer(hparams: HParams, shapes: Shapes) -> Discretizer:
    """The agent's discretizer, padded to the batch's static shapes."""
    return make_discretizer(hparams.bins, hparams.bounds, shapes.max_edges)


def init(key: jax.Array, hparams: HParams, shapes: Shapes) -> TrainState:
    """A fresh agent: table at ``q_init``, first episode reset.

    Args:
        key: The agent's typed PRNG key (``jax.random.key``); split here into
            the first reset's key and the stream for all later steps.
        hparams: The agent's hyperparameters (unbatched).
        shapes: Static array sizes of the batch.
    """
    reset_key, stream_key = jax.random.split(key)
    obs, env_state = env.reset(reset_key, hparams.env)
    float_dtype = jnp.result_type(float)
    return TrainState(
        q_table=agent.init_q_table(shapes.num_states, hparams.q_init),
        env_state=env_state,
        state_row=state_index(discretizer(hparams, shapes), obs),
        key=stream_key,
        step=jnp.int32(0),
        episode=jnp.int32(0),
        episode_return=jnp.zeros((), float_dtype),
        records=jnp.zeros((shapes.max_episodes, 2), float_dtype).at[:, 0].set(jnp.nan),
        recent_sum=jnp.zeros((), float_dtype),
        episodes_to_threshold=jnp.int32(-1),
        steps_to_threshold=jnp.int32(-1),
        epsilon=schedules.value(hparams.epsilon, jnp.int32(0)),
        alpha=schedules.value(hparams.alpha, jnp.int32(0)),
    )


def is_active(state: TrainState, hparams: HParams) -> jax.Array:
    """Whether the agent still trains: budget left and not stopped at threshold."""
    stopped = hparams.stop_on_threshold & (state.episodes_to_threshold >= 0)
    return (state.episode < hparams.max_episodes) & (state.step < hparams.total_steps) & jnp.logical_not(stopped)


def step(state: TrainState, hparams: HParams, shapes: Shapes) -> TrainState:
    """One environment step of one agent (see the module docstring).

    An inactive agent (:func:`is_active` false) is returned unchanged.
    """
    active = is_active(state, hparams)
    disc = discretizer(hparams, shapes)
    uniforms = counter_rng.uniform_from_bits(counter_rng.step_bits(state.key, state.step, NUM_WORDS))  # (6,)

    # Act, move, learn.
    action = agent.epsilon_greedy_from_uniform(uniforms[0], uniforms[1], state.q_table[state.state_row], state.epsilon)
    obs, next_env, reward, terminated, truncated = env.step_env(state.env_state, action, hparams.env)
    next_row = state_index(disc, obs)
    target = agent.td_target(state.q_table[next_row], reward, terminated, hparams.gamma, hparams.bootstrap_terminal)
    q_table = agent.q_update(state.q_table, state.state_row, action, target, state.alpha)
    episode_return = state.episode_return + reward

    # The episode's end: record, roll the window, check the threshold, restart.
    done = terminated | truncated
    episode = state.episode
    finished = episode + done.astype(jnp.int32)
    # The return leaving the window (0 before the window fills).
    leaving = jnp.where(episode >= shapes.window, state.records[episode - shapes.window, 0], 0.0)
    recent_sum = jnp.where(done, state.recent_sum + episode_return - leaving, state.recent_sum)
    reached = (
        done
        & (finished >= shapes.window)
        & (recent_sum >= hparams.threshold * shapes.window)
        & (state.episodes_to_threshold < 0)
    )
    length = next_env.time.astype(episode_return.dtype)
    records = jnp.where(
        done, state.records.at[episode].set(jnp.stack([episode_return, length]), mode="drop"), state.records
    )
    start_obs, start = env.start_from_uniform(uniforms[2:])
    new = dict(
        q_table=q_table,
        env_state=env.reset_where(done, start, next_env),
        state_row=jnp.where(done, state_index(disc, start_obs), next_row),
        step=state.step + 1,
        episode=finished,
        episode_return=jnp.where(done, 0.0, episode_return),
        records=records,
        recent_sum=recent_sum,
        episodes_to_threshold=jnp.where(reached, finished, state.episodes_to_threshold),
        steps_to_threshold=jnp.where(reached, state.step + 1, state.steps_to_threshold),
        epsilon=jnp.where(done, schedules.value(hparams.epsilon, finished), state.epsilon),
        alpha=jnp.where(done, schedules.value(hparams.alpha, finished), state.alpha),
    )
    # An inactive agent keeps every field; the key never changes.
    keep = {
        name: jax.tree.map(lambda n, o: jnp.where(active, n, o), value, getattr(state, name))
        for name, value in new.items()
    }
    return replace(state, **keep)


def run(state: TrainState, hparams: HParams, shapes: Shapes, num_steps: int) -> TrainState:
    """Advance one agent by ``num_steps`` environment steps (fewer if it
    finishes its budget: later steps leave the state unchanged)."""

    def body(carry: TrainState, _) -> tuple[TrainState, None]:
        return step(carry, hparams, shapes), None

    state, _ = jax.lax.scan(body, state, None, length=num_steps)
    return state


def train(key: jax.Array, hparams: HParams, shapes: Shapes, num_steps: int) -> TrainState:
    """Train one agent for ``num_steps`` steps from ``key``; pure, vmappable.

    The reference for :func:`cartq_jax.engine.run_batch`, which gives the same
    state bit for bit."""
    return run(init(key, hparams, shapes), hparams, shapes, num_steps)


def rolling_mean(state: TrainState, shapes: Shapes) -> jax.Array:
    """Mean return of the last ``min(shapes.window, episodes)`` episodes (NaN
    before the first episode ends), per agent."""
    count = jnp.minimum(state.episode, shapes.window)
    return jnp.where(count > 0, state.recent_sum / jnp.maximum(count, 1), jnp.nan)
