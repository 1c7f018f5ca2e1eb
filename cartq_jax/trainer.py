"""The trainer: one pure function trains one agent; vmap it over a batch.

``train(key, hparams, shapes, num_steps)`` is a step-major ``lax.scan`` over
environment steps with automatic reset; :func:`init_batch` / :func:`run_batch`
are the same functions under ``jax.jit(jax.vmap(...))`` for a struct-of-arrays
batch of agents, each with its own key and :class:`~cartq_jax.hparams.HParams`.
Time can be cut into chunks (``run_batch`` called repeatedly) without changing
any result: step ``t`` draws its uniforms from the agent's key and ``t``
alone (:func:`cartq_jax.counter_rng.step_bits`, one Threefry block per lane).

Inside the step every per-agent value is a scalar: the Threefry words, each bin
edge (:func:`cartq_jax.discretize.unstacked`), each action value
(:func:`cartq_jax.agent.row_values`), each schedule parameter. Under ``vmap``
each is then one contiguous (agents,) array and XLA:CPU vectorizes the whole
step across agents; a short per-agent axis (lanes, edges, actions) would be the
innermost loop and leave the step scalar.

A step has two parts. Every step acts, moves the cart and updates the table;
the step that ends an episode also restarts the environment, writes the
episode's record, moves the rolling window and the threshold bookkeeping on,
and sets ε and α for the next episode (they are kept in the state).
:func:`run_batch` names its agent axis, and on CPU does that second part only
on steps where some agent of the batch ends an episode (a ``lax.cond`` on a
``psum`` over that axis): with 8 agents per core and ε near 1 that skips it
on about 70% of the steps, and one core ran 8 agents 1.35x faster. Every
agent gets the same values either way; ``tests/test_train.py`` checks the
batch program against :func:`train` bit for bit.

An agent runs until it spends its episode or step budget, or (with
``stop_on_threshold``) reaches its threshold; from then on it is frozen (its
state no longer changes) while the rest of the batch continues.

Memory per agent, bounded and independent of the run length: the padded
Q-table (``shapes.num_states * 2`` floats), the per-episode records
(``shapes.max_episodes`` returns and lengths); the rolling mean over the last
``shapes.window`` episodes is kept as a running sum over those records.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from cartq_jax import agent, counter_rng, env, schedules
from cartq_jax._struct import pytree_dataclass, replace
from cartq_jax.discretize import Discretizer, make_discretizer, state_index, unstacked
from cartq_jax.hparams import HParams, Shapes
from cartq_jax.hparams import validate as validate_hparams


@pytree_dataclass
class TrainState:
    """One agent's training state (leading agent axis when batched).

    Attributes:
        q_table: Action values, shape (num_states, 2).
        env_state: The environment's current state.
        state_row: Table row of the current observation, int32.
        key: The agent's typed key, never changed; step ``t`` draws
            ``counter_rng.step_bits(key, t, 6)``: lane 0 for exploration and
            the random action, lanes 1-2 for the start state if step ``t``
            ends the episode.
        step: Environment steps taken, int32.
        episode: Episodes finished, int32.
        episode_return: Return of the running episode so far.
        records: Row ``k`` holds episode ``k``'s return and length (steps,
            as a float: exact, as lengths are at most
            :data:`~cartq_jax.hparams.MAX_EPISODE_STEPS`);
            NaN and 0 until recorded; shape (max_episodes, 2). One array, so
            an episode's end is one table write, not two. Read it through
            :attr:`returns` and :attr:`lengths`.
        recent_sum: Sum of the last ``min(window, episode)`` recorded returns.
        episodes_to_threshold: Episodes finished when the mean of the last
            ``window`` returns first reached ``threshold``; -1 if never.
        steps_to_threshold: Environment steps taken at that moment; -1 if never.
        epsilon: The exploration rate of the running episode,
            ``schedules.value(hparams.epsilon, episode)``, in [0, 1].
        alpha: The learning rate of the running episode,
            ``schedules.value(hparams.alpha, episode)``.
    """

    q_table: jax.Array  # (num_states, 2)
    env_state: env.EnvState
    state_row: jax.Array
    key: jax.Array
    step: jax.Array
    episode: jax.Array
    episode_return: jax.Array
    records: jax.Array  # (max_episodes, 2)
    recent_sum: jax.Array
    episodes_to_threshold: jax.Array
    steps_to_threshold: jax.Array
    epsilon: jax.Array
    alpha: jax.Array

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


def _uniforms(words) -> list[jax.Array]:
    """Uniforms in [0, 1), one per Threefry word."""
    return [counter_rng.uniform_from_bits(w) for w in words]


def _start_words(key_words, step: jax.Array) -> tuple[jax.Array, ...]:
    """The four Threefry words of the start state drawn at step ``step``
    (lanes 1-2; taken if that step ends its episode). Lane 0 holds
    exploration and the random action."""
    return counter_rng.step_words(key_words, step, env.OBS_DIM, 1)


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
        # The same function of the same episode as _end_episodes uses later.
        epsilon=schedules.value(schedules.unstacked(hparams.epsilon), jnp.int32(0)),
        alpha=schedules.value(schedules.unstacked(hparams.alpha), jnp.int32(0)),
    )


def is_active(state: TrainState, hparams: HParams) -> jax.Array:
    """Whether the agent still trains: budget left and not stopped at threshold."""
    stopped = hparams.stop_on_threshold & (state.episodes_to_threshold >= 0)
    return (state.episode < hparams.max_episodes) & (state.step < hparams.total_steps) & jnp.logical_not(stopped)


def _step(
    state: TrainState,
    hparams: HParams,
    disc: Discretizer,
    key_words,
    shapes: Shapes,
    axis_name: str | None,
) -> TrainState:
    # Per agent, everything here is a scalar (or a table): under vmap each value
    # is one contiguous (agents,) array and the step vectorizes across agents.
    active = is_active(state, hparams)
    explore_u, action_u = _uniforms(counter_rng.step_words(key_words, state.step, 2, 0))
    q_row = agent.row_values(state.q_table, state.state_row)
    action = agent.epsilon_greedy_from_uniform(explore_u, action_u, q_row, state.epsilon)
    _, state_step, reward, terminated, truncated = env.step_env(state.env_state, action, hparams.env)
    next_row = state_index(disc, env.state_values(state_step))
    # Frozen agents write out of bounds, which every update below drops.
    row = jnp.where(active, state.state_row, shapes.num_states)
    q_table = agent.q_update(
        state.q_table,
        row,
        action,
        reward,
        next_row,
        terminated,
        state.alpha,
        hparams.gamma,
        hparams.bootstrap_terminal,
    )

    def keep(new, old):
        return jnp.where(active, new, old)

    stepped = replace(
        state,
        q_table=q_table,
        env_state=jax.tree.map(keep, state_step, state.env_state),
        state_row=keep(next_row, state.state_row),
        step=state.step + active.astype(jnp.int32),
        episode_return=keep(state.episode_return + reward, state.episode_return),
    )
    done = (terminated | truncated) & active

    def end_episodes(stepped: TrainState) -> TrainState:
        return _end_episodes(stepped, state, done, _start_words(key_words, state.step), hparams, disc, shapes)

    if axis_name is None:
        return end_episodes(stepped)
    # Under run_batch's vmap, on CPU: most steps end no agent's episode, so
    # the episode-end work (start-state draw and row, record write, schedules)
    # runs only on steps where some agent of the batch needs it. Both branches
    # give every agent the same values: results do not depend on the batch.
    any_done = jax.lax.psum(done.astype(jnp.int32), axis_name) > 0

    def end_some_episodes(stepped: TrainState) -> TrainState:
        # XLA:CPU fuses the (integer, "cheap") Threefry hash into each of the
        # start words' five consumers; a conditional's result is a stored
        # buffer, so routed through one the words are hashed once.
        words = _start_words(key_words, state.step)
        words = jax.lax.cond(any_done, lambda: words, lambda: words)
        return _end_episodes(stepped, state, done, words, hparams, disc, shapes)

    return jax.lax.platform_dependent(
        stepped,
        cpu=lambda stepped: jax.lax.cond(any_done, end_some_episodes, lambda stepped: stepped, stepped),
        default=end_episodes,
    )


def _end_episodes(
    stepped: TrainState,
    state: TrainState,
    done: jax.Array,
    start_words,
    hparams: HParams,
    disc: Discretizer,
    shapes: Shapes,
) -> TrainState:
    """``stepped`` (``state`` after this step's move and Q-update) with the
    episode that ``done`` ended, and unchanged where ``done`` is False: the
    environment restarts from the start state of ``start_words`` (this
    step's, see :func:`_start_words`), the episode is recorded, the rolling
    window and the threshold bookkeeping move on, and ε and α take their
    values for the next episode."""
    start = env.start_from_uniform(_uniforms(start_words))[1]
    episode = state.episode
    episode_return = stepped.episode_return
    record = jnp.where(done, episode, shapes.max_episodes)
    # The return leaving the window is still in the records (0 before it fills).
    leaving = jnp.where(episode >= shapes.window, state.records[episode - shapes.window, 0], 0.0)
    # The record write below must visibly depend on this read, or XLA copies
    # the whole record array every step to keep the read safe: ``leaving * 0``
    # is exactly 0 (leaving is finite) and makes the write wait for the read.
    recorded = episode_return + leaving * 0.0
    length = stepped.env_state.time.astype(recorded.dtype)
    recent_sum = jnp.where(done, state.recent_sum + episode_return - leaving, state.recent_sum)
    finished = episode + done.astype(jnp.int32)
    reached = (
        done
        & (finished >= shapes.window)
        & (recent_sum >= hparams.threshold * shapes.window)
        & (state.episodes_to_threshold < 0)
    )

    def on_done(new, old):
        return jnp.where(done, new, old)

    return replace(
        stepped,
        env_state=env.reset_where(done, start, stepped.env_state),
        state_row=on_done(state_index(disc, env.state_values(start)), stepped.state_row),
        episode=finished,
        episode_return=on_done(0.0, episode_return),
        records=state.records.at[record].set(jnp.stack([recorded, length]), mode="drop"),
        recent_sum=recent_sum,
        episodes_to_threshold=jnp.where(reached, finished, state.episodes_to_threshold),
        steps_to_threshold=jnp.where(reached, state.step + 1, state.steps_to_threshold),
        epsilon=on_done(schedules.value(hparams.epsilon, finished), state.epsilon),
        alpha=on_done(schedules.value(hparams.alpha, finished), state.alpha),
    )


def run(
    state: TrainState, hparams: HParams, shapes: Shapes, num_steps: int, axis_name: str | None = None
) -> TrainState:
    """Advance one agent by ``num_steps`` environment steps (fewer if it
    finishes its budget: later steps leave the state unchanged).

    ``axis_name``: the name of a ``vmap`` axis over agents that this call runs
    under (as in :func:`run_batch`); on CPU each step then does the
    episode-end work only where some agent of that axis ends an episode.
    Results are the same either way.
    """
    # Made once, outside the loop, as separate scalars (see discretize.unstacked).
    disc = unstacked(discretizer(hparams, shapes))
    hparams = replace(hparams, alpha=schedules.unstacked(hparams.alpha), epsilon=schedules.unstacked(hparams.epsilon))
    words = counter_rng.threefry_words(state.key)
    key_words = (words[0], words[1])

    def body(carry: TrainState, _) -> tuple[TrainState, None]:
        return _step(carry, hparams, disc, key_words, shapes, axis_name), None

    state, _ = jax.lax.scan(body, state, None, length=num_steps)
    return state


def train(key: jax.Array, hparams: HParams, shapes: Shapes, num_steps: int) -> TrainState:
    """Train one agent for ``num_steps`` steps from ``key``; pure, vmappable."""
    return run(init(key, hparams, shapes), hparams, shapes, num_steps)


@functools.partial(jax.jit, static_argnames=("shapes",))
def init_batch(keys: jax.Array, hparams: HParams, shapes: Shapes) -> TrainState:
    """:func:`init` for a batch: ``keys`` shape (agents,), batched ``hparams``."""
    return jax.vmap(functools.partial(init, shapes=shapes))(keys, hparams)


_AGENTS = "cartq_jax_agents"
"""Name of :func:`run_batch`'s ``vmap`` axis over agents."""


@functools.partial(jax.jit, static_argnames=("shapes", "num_steps"), donate_argnames=("state",))
def run_batch(state: TrainState, hparams: HParams, shapes: Shapes, num_steps: int) -> TrainState:
    """:func:`run` for a batch, in one compiled program. ``state`` is donated:
    its buffers (the tables above all) are reused for the result."""
    run_agent = functools.partial(run, shapes=shapes, num_steps=num_steps, axis_name=_AGENTS)
    return jax.vmap(run_agent, axis_name=_AGENTS)(state, hparams)


MIN_AGENTS_PER_DEVICE = 2
"""Smallest batch per device worth compiling: with one agent XLA rewrites the
record scatter into a dynamic-update-slice and copies the whole record array
every step (about 25x slower than two agents); pad with a repeated agent."""


@jax.jit
def active_batch(state: TrainState, hparams: HParams) -> jax.Array:
    """:func:`is_active` per agent, shape (agents,)."""
    return jax.vmap(is_active)(state, hparams)


def rolling_mean(state: TrainState, shapes: Shapes) -> jax.Array:
    """Mean return of the last ``min(shapes.window, episodes)`` episodes (NaN
    before the first episode ends), per agent."""
    count = jnp.minimum(state.episode, shapes.window)
    return jnp.where(count > 0, state.recent_sum / jnp.maximum(count, 1), jnp.nan)


def train_batch(
    keys: jax.Array,
    hparams: HParams,
    *,
    shapes: Shapes | None = None,
    chunk_steps: int = 10_000,
    validate: bool = True,
) -> TrainState:
    """Train a whole batch until every agent has spent its budget.

    A convenience loop for notebooks and scripts: chunks of ``chunk_steps``
    steps of :func:`run_batch`, stopping once no agent is active. The result
    does not depend on ``chunk_steps``.

    Args:
        keys: Typed keys, shape (agents,), e.g. ``jax.random.split(jax.random.key(0), n)``.
        hparams: Batched hyperparameters (see :func:`cartq_jax.hparams.stack`).
        shapes: Static sizes; by default the smallest that fit the batch.
        chunk_steps: Steps per compiled chunk, >= 1.
        validate: Check ``hparams`` first (:func:`cartq_jax.hparams.validate`).

    Returns:
        The final batched :class:`TrainState`.
    """
    if validate:
        validate_hparams(hparams)
    if chunk_steps < 1:
        raise ValueError(f"chunk_steps must be >= 1, got {chunk_steps}")
    shapes = shapes or Shapes.for_batch(hparams)
    num_agents = keys.shape[0]
    if num_agents < MIN_AGENTS_PER_DEVICE:  # agents are independent: train a copy alongside
        rows = np.zeros(MIN_AGENTS_PER_DEVICE, dtype=np.int32)
        keys, hparams = keys[rows], jax.tree.map(lambda x: np.asarray(x)[rows], hparams)
    state = init_batch(keys, hparams, shapes)
    while bool(np.any(active_batch(state, hparams))):
        state = run_batch(state, hparams, shapes, chunk_steps)
    return jax.tree.map(lambda x: x[:num_agents], state)
