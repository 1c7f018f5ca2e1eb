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
   this step's draw, and take ε and α for the next episode (:func:`restart`,
   which the engine calls too).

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

import dataclasses
import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cartq_jax import agent, counter_rng, env, learning, schedules
from cartq_jax._fp import after
from cartq_jax._struct import pytree_dataclass, replace
from cartq_jax.discretize import Discretizer, make_discretizer, state_index, tile_offsets
from cartq_jax.hparams import HParams, Shapes

NUM_WORDS = 6
"""Counter-RNG words drawn per step: explore and action (lane 0), then the
four start-state uniforms (lanes 1 and 2)."""


@pytree_dataclass
class TrainState:
    """One agent's training state (leading agent axis when batched).

    Attributes:
        q_table: Action values, shape (tables * tilings * num_states, 2):
            tiling ``t`` owns rows ``t * num_states`` on (one tiling: the plain
            table). ``tables`` is 2 when some agent of the batch uses double
            Q: its second table Q_B is the second half (rows
            ``tilings * num_states`` on), unused by the other agents.
        env_state: The environment's current state.
        state_row: Table row of the current observation per tiling, shape
            (tilings,), int32; tilings past the agent's own hold
            ``tilings * num_states`` (outside the table).
        next_action: The action SARSA drew for the next step, -1 if none.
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
        temperature: The softmax temperature of the running episode.
        buffer: Recent transitions for n-step returns and traces
            (:class:`cartq_jax.learning.Buffer`, ``shapes.history`` rows, or
            one unused row).
    """

    q_table: jax.Array  # (tables * tilings * num_states, 2)
    env_state: env.EnvState
    state_row: jax.Array  # (tilings,)
    next_action: jax.Array  # ()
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
    temperature: jax.Array  # ()
    buffer: learning.Buffer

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
    """The agent's discretizer (tiling 0), padded to the batch's static shapes."""
    return make_discretizer(
        hparams.bins, hparams.bounds, shapes.max_edges, explicit_edges=(hparams.explicit_edges, hparams.edges)
    )


def discretizers(hparams: HParams, shapes: Shapes) -> list[Discretizer]:
    """One discretizer per tiling of the batch (``shapes.tilings``): tiling 0
    is :func:`discretizer`, tiling ``t`` its edges displaced by
    :func:`cartq_jax.discretize.tile_offsets`."""
    offsets = tile_offsets(hparams.tilings, shapes.tilings, len(hparams.bins))  # (tilings, dims)
    more = [
        make_discretizer(hparams.bins, hparams.bounds, shapes.max_edges, offset=offsets[t])
        for t in range(1, shapes.tilings)
    ]
    return [discretizer(hparams, shapes), *more]


def tiling_rows(indices, tilings: jax.Array, shapes: Shapes) -> jax.Array:
    """Table rows of one state from its per-tiling bin indices: tiling ``t``'s
    row is ``t * num_states + index``, outside the table for ``t >= tilings``;
    shape (shapes.tilings,)."""
    outside = shapes.tilings * shapes.num_states
    return jnp.stack(
        [
            indices[0],
            *(jnp.where(t < tilings, t * shapes.num_states + indices[t], outside) for t in range(1, len(indices))),
        ]
    ).astype(jnp.int32)


def state_rows(discs: list[Discretizer], obs: jax.Array, hparams: HParams, shapes: Shapes) -> jax.Array:
    """:func:`tiling_rows` of observation ``obs`` (shape (4,))."""
    return tiling_rows([state_index(d, obs) for d in discs], hparams.tilings, shapes)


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
    table_rows = shapes.tilings * shapes.num_states
    # An unused buffer keeps one placeholder row: XLA gives zero-size outputs
    # no sharding, so they could not go back into a sharded chunk.
    history = max(shapes.history, 1)
    return TrainState(
        q_table=agent.init_q_table(shapes.tables * table_rows, hparams.q_init),
        env_state=env_state,
        state_row=state_rows(discretizers(hparams, shapes), obs, hparams, shapes),
        next_action=jnp.int32(-1),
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
        temperature=schedules.value(hparams.temperature, jnp.int32(0)),
        buffer=learning.Buffer(
            rows=jnp.full((history, shapes.tilings), table_rows, jnp.int32),
            actions=jnp.zeros((history,), jnp.int32),
            values=jnp.zeros((history,), float_dtype),
            count=jnp.int32(0),
        ),
    )


def is_active(state: TrainState, hparams: HParams) -> jax.Array:
    """Whether the agent still trains: budget left and not stopped at threshold."""
    stopped = hparams.stop_on_threshold & (state.episodes_to_threshold >= 0)
    return (state.episode < hparams.max_episodes) & (state.step < hparams.total_steps) & jnp.logical_not(stopped)


class Draws(NamedTuple):
    """The uniforms one step reads, in [0, 1).

    Attributes:
        explore_u, action_u: This step's action draw (lane 0 of the step).
        coin_u: Double Q's coin (lane 3, word 0), None when no agent of the
            batch uses double Q.
        next_explore_u, next_action_u: The next step's action draw (lane 0
            of step + 1), from which SARSA draws its next action now; None
            when no agent uses SARSA.
    """

    explore_u: jax.Array
    action_u: jax.Array
    coin_u: jax.Array | None = None
    next_explore_u: jax.Array | None = None
    next_action_u: jax.Array | None = None


class Moved(NamedTuple):
    """What :func:`act_and_learn` returns: the step up to the episode's end."""

    q_table: jax.Array
    buffer: learning.Buffer
    env_state: env.EnvState
    next_rows: jax.Array  # (tilings,)
    next_action: jax.Array
    reward: jax.Array
    done: jax.Array


def _policy_values(q_table, rows, hparams: HParams, shapes: Shapes) -> learning.Values:
    """The values the policy acts on: Q_A, or Q_A + Q_B for double Q."""
    values = learning.action_values(q_table, rows, hparams.tilings)
    if not shapes.uses("double_q"):
        return values
    other = learning.action_values(q_table, rows + shapes.tilings * shapes.num_states, hparams.tilings)
    double = hparams.algorithm == learning.DOUBLE_Q
    return tuple(jnp.where(double, a + b, a) for a, b in zip(values, other, strict=True))


class _Bootstrap(NamedTuple):
    value: jax.Array  # V(s') of the agent's algorithm
    offset: jax.Array  # first row of the table this step updates: Q_B is the table's second half
    sarsa_action: jax.Array | None  # SARSA's next action, None when no agent uses SARSA


def _bootstrap(state: TrainState, hparams: HParams, shapes: Shapes, draws: Draws, next_rows) -> _Bootstrap:
    """The bootstrap value V(s') of each agent's algorithm, from the table it updates."""
    use, softmax = shapes.uses, shapes.uses("softmax")
    values_a = learning.action_values(state.q_table, next_rows, hparams.tilings)
    learn_a, values, other, policy_next = jnp.bool_(True), values_a, None, values_a
    offset = jnp.int32(0)
    if use("double_q"):
        half = shapes.tilings * shapes.num_states
        values_b = learning.action_values(state.q_table, next_rows + half, hparams.tilings)
        double = hparams.algorithm == learning.DOUBLE_Q
        learn_a = jnp.logical_not(double) | (draws.coin_u < 0.5)
        offset = jnp.where(learn_a, 0, half).astype(jnp.int32)
        values = tuple(jnp.where(learn_a, a, b) for a, b in zip(values_a, values_b, strict=True))
        other = tuple(jnp.where(learn_a, b, a) for a, b in zip(values_a, values_b, strict=True))
        policy_next = tuple(jnp.where(double, a + b, a) for a, b in zip(values_a, values_b, strict=True))
    sarsa_action = None
    if use("sarsa"):  # drawn now, from the next step's uniforms, and taken then
        sarsa_action = learning.select_action(
            draws.next_explore_u,
            draws.next_action_u,
            policy_next,
            state.epsilon,
            state.temperature,
            hparams.exploration,
            softmax,
        )
    probs = None
    if use("expected_sarsa"):
        probs = learning.policy_probs(policy_next, state.epsilon, state.temperature, hparams.exploration, softmax)
    value = learning.bootstrap_value(hparams.algorithm, values, other, sarsa_action, probs)
    return _Bootstrap(value, offset, sarsa_action)


def _seen_reward(env_state, next_env, reward, cut, hparams: HParams, shapes: Shapes) -> jax.Array:
    """The reward the target sees: shaped where the agent shapes (see :mod:`cartq_jax.learning`)."""
    if not shapes.uses("shaping"):
        return reward
    phi = learning.potential(env_state.x, env_state.theta, hparams.shaping_x, hparams.shaping_theta)
    phi_next = learning.potential(next_env.x, next_env.theta, hparams.shaping_x, hparams.shaping_theta)
    shaped = (hparams.shaping_x != 0) | (hparams.shaping_theta != 0)
    return jnp.where(shaped, learning.shaped_reward(reward, phi, phi_next, hparams.gamma, cut), reward)


def _learn(state: TrainState, hparams: HParams, shapes: Shapes, step, active, offset, store):
    """:func:`cartq_jax.learning.learn` of this step, ``step`` = (action, seen reward, target,
    policy values, done), with the agent's step size (α, or α / tilings) and learner."""
    action, seen, target, policy, done = step
    step_size = state.alpha
    if shapes.tilings > 1:
        step_size = state.alpha / hparams.tilings.astype(state.alpha.dtype)
    transition = learning.Transition(
        rows=state.state_row,
        action=action,
        reward=seen,
        target=target,
        greedy=action == agent.greedy_action(policy),
        done=done,
    )
    learner = learning.Learner(
        algorithm=hparams.algorithm,
        n_step=hparams.n_step,
        lambda_=hparams.lambda_,
        gamma=hparams.gamma,
        tilings=hparams.tilings,
    )
    use = shapes.uses
    return learning.learn(
        state.q_table,
        state.buffer,
        transition,
        learner,
        step_size,
        active,
        offset,
        n_step=use("n_step"),
        traces=use("traces"),
        store=store,
    )


def act_and_learn(
    state: TrainState,
    hparams: HParams,
    shapes: Shapes,
    draws: Draws,
    rows_of,
    active: jax.Array,
    store=learning._same,
) -> Moved:
    """Act, move the cart and learn: one step short of the episode's end.

    Shared by :func:`step` and the engine, which differ only in how they lay
    out the discretizer (``rows_of``: the four observation scalars to the
    (tilings,) rows), in when they do the episode-end work, and in ``store``:
    a function that returns its argument unchanged, through which the action
    passes (many parts of the step read it). The engine's keeps the value in
    one buffer, so that XLA does not recompute it inside each of its readers.
    Tables of an inactive agent are left unchanged.
    """
    use = shapes.uses
    policy = _policy_values(state.q_table, state.state_row, hparams, shapes)
    softmax = use("softmax")
    action = learning.select_action(
        draws.explore_u, draws.action_u, policy, state.epsilon, state.temperature, hparams.exploration, softmax
    )
    if use("sarsa"):
        action = jnp.where(state.next_action >= 0, state.next_action, action)
    action = store(action)
    _, next_env, reward, terminated, truncated = env.step_env(state.env_state, action, hparams.env)
    next_rows = rows_of(env.state_values(next_env))
    cut = terminated & jnp.logical_not(hparams.bootstrap_terminal)

    value, offset, sarsa_action = _bootstrap(state, hparams, shapes, draws, next_rows)

    seen = _seen_reward(state.env_state, next_env, reward, cut, hparams, shapes)
    target = store(learning.one_step_target(seen, value, hparams.gamma, cut))

    done = terminated | truncated
    q_table, buffer = _learn(state, hparams, shapes, (action, seen, target, policy, done), active, offset, store)
    next_action = state.next_action
    if use("sarsa"):
        next_action = jnp.where(
            (hparams.algorithm == learning.SARSA) & jnp.logical_not(done), sarsa_action, jnp.int32(-1)
        )
    return Moved(
        q_table=q_table,
        buffer=buffer,
        env_state=next_env,
        next_rows=next_rows,
        next_action=next_action,
        reward=reward,
        done=done,
    )


def draws_for(key: jax.Array, step: jax.Array, shapes: Shapes) -> tuple[Draws, jax.Array]:
    """This step's :class:`Draws` and the four start-state uniforms."""
    uniforms = counter_rng.uniform_from_bits(counter_rng.step_bits(key, step, NUM_WORDS + 2))  # (8,)
    following = counter_rng.uniform_from_bits(counter_rng.step_bits(key, step + 1, 2))  # (2,)
    draws = Draws(
        explore_u=uniforms[0],
        action_u=uniforms[1],
        coin_u=uniforms[6] if shapes.uses("double_q") else None,
        next_explore_u=following[0] if shapes.uses("sarsa") else None,
        next_action_u=following[1] if shapes.uses("sarsa") else None,
    )
    return draws, uniforms[2:6]


class EpisodeEnd(NamedTuple):
    """The bookkeeping of the episode a step may end (:func:`end_of_episode`); where
    ``done`` is False every field keeps the state's value."""

    leaving: jax.Array  # () float: the return leaving the rolling window (0 before it fills)
    recent_sum: jax.Array  # () float: the sum of the window's returns after the step
    finished: jax.Array  # () int32: episodes finished after the step
    episodes_to_threshold: jax.Array  # () int32: the episode the threshold was first reached at, -1: not yet
    steps_to_threshold: jax.Array  # () int32: the step it was first reached at, -1: not yet


def end_of_episode(
    state: TrainState, done: jax.Array, episode_return: jax.Array, hparams: HParams, shapes: Shapes
) -> EpisodeEnd:
    """Step 5's bookkeeping, for the reference and the engine alike: when ``done``,
    the episode's return ``episode_return`` enters the rolling window of the last
    ``shapes.window`` returns and the oldest leaves it; the threshold counts as
    reached at the first episode whose window is full and averages at least
    ``hparams.threshold``."""
    episode = state.episode
    leaving = jnp.where(episode >= shapes.window, state.records[episode - shapes.window, 0], 0.0)
    recent_sum = jnp.where(done, state.recent_sum + episode_return - leaving, state.recent_sum)
    finished = episode + done.astype(jnp.int32)
    reached = (
        done
        & (finished >= shapes.window)
        & (recent_sum >= hparams.threshold * shapes.window)
        & (state.episodes_to_threshold < 0)
    )
    return EpisodeEnd(
        leaving=leaving,
        recent_sum=recent_sum,
        finished=finished,
        episodes_to_threshold=jnp.where(reached, finished, state.episodes_to_threshold),
        steps_to_threshold=jnp.where(reached, state.step + 1, state.steps_to_threshold),
    )


def restart(
    stepped: TrainState,
    state: TrainState,
    done: jax.Array,
    start: env.EnvState,
    rows_of: Callable[[tuple[jax.Array, ...]], jax.Array],
    schedule_values: tuple[Callable[[jax.Array], jax.Array], ...],
    hparams: HParams,
    shapes: Shapes,
) -> TrainState:
    """Step 5, for the reference and the engine alike: ``stepped`` (the state
    after step 4) with the episode ``done`` ended, unchanged where it is not.
    The episode's return and length are recorded, the rolling window and the
    threshold move (:func:`end_of_episode`), the environment restarts from
    ``start`` (its table rows ``rows_of(env.state_values(start))``), and ε, α
    and τ take their next episode's values (``schedule_values``: ε's, α's and
    τ's value at an episode count).

    ``state`` is the state before the step (its records, window and episode
    count). Past the end of the records the write is dropped: an agent stops
    once its episode budget is spent."""
    episode_return = stepped.episode_return
    record = jnp.where(done, state.episode, shapes.max_episodes)
    ended = end_of_episode(state, done, episode_return, hparams, shapes)
    recorded = after(episode_return, ended.leaving)  # the record write waits for the read: no copy of the records
    length = stepped.env_state.time.astype(recorded.dtype)
    finished = ended.finished
    epsilon, alpha, temperature = schedule_values

    def on_done(new, old):
        return jnp.where(done, new, old)

    return replace(
        stepped,
        env_state=env.reset_where(done, start, stepped.env_state),
        state_row=on_done(rows_of(env.state_values(start)), stepped.state_row),
        episode=finished,
        episode_return=on_done(0.0, episode_return),
        records=state.records.at[record].set(jnp.stack([recorded, length]), mode="drop"),
        recent_sum=ended.recent_sum,
        episodes_to_threshold=ended.episodes_to_threshold,
        steps_to_threshold=ended.steps_to_threshold,
        epsilon=on_done(epsilon(finished), state.epsilon),
        alpha=on_done(alpha(finished), state.alpha),
        temperature=on_done(temperature(finished), state.temperature),
    )


_STEPPED = tuple(f.name for f in dataclasses.fields(TrainState) if f.name != "key")
"""The fields a step changes (all but the key)."""


def step(state: TrainState, hparams: HParams, shapes: Shapes) -> TrainState:
    """One environment step of one agent (see the module docstring).

    An inactive agent (:func:`is_active` false) is returned unchanged.
    """
    active = is_active(state, hparams)
    discs = discretizers(hparams, shapes)
    draws, start_uniforms = draws_for(state.key, state.step, shapes)

    def rows_of(obs):
        return state_rows(discs, jnp.stack(obs), hparams, shapes)

    moved = act_and_learn(state, hparams, shapes, draws, rows_of, active)
    stepped = replace(
        state,
        q_table=moved.q_table,
        buffer=moved.buffer,
        env_state=moved.env_state,
        state_row=moved.next_rows,
        next_action=moved.next_action,
        step=state.step + 1,
        episode_return=state.episode_return + moved.reward,
    )
    start = env.start_from_uniform(start_uniforms)[1]
    values = tuple(functools.partial(schedules.value, s) for s in (hparams.epsilon, hparams.alpha, hparams.temperature))
    new = restart(stepped, state, moved.done, start, rows_of, values, hparams, shapes)
    # An inactive agent keeps every field; the key never changes.
    keep = {
        name: jax.tree.map(lambda n, o: jnp.where(active, n, o), getattr(new, name), getattr(state, name))
        for name in _STEPPED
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


def policy_table(state: TrainState, hparams: HParams, shapes: Shapes) -> jax.Array:
    """The table the greedy policy reads, shape (..., tilings * num_states, 2):
    ``q_table``, or for double Q the sum of its two halves Q_A + Q_B
    (batched or not)."""
    if not shapes.uses("double_q"):
        return state.q_table
    half = shapes.tilings * shapes.num_states
    q_a, q_b = state.q_table[..., :half, :], state.q_table[..., half:, :]
    double = (hparams.algorithm == learning.DOUBLE_Q)[..., None, None]
    return jnp.where(double, q_a + q_b, q_a)


def rolling_mean(state: TrainState, shapes: Shapes) -> jax.Array:
    """Mean return of the last ``min(shapes.window, episodes)`` episodes (NaN
    before the first episode ends), per agent."""
    count = jnp.minimum(state.episode, shapes.window)
    return jnp.where(count > 0, state.recent_sum / jnp.maximum(count, 1), jnp.nan)
