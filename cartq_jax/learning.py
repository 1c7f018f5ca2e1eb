"""The TD machinery of every algorithm, shared by the reference trainer and the engine.

One step, the target a parameter (as in MushroomRL's ``TD`` base): the
algorithm only changes the bootstrap value :math:`V(s')` the target is built
from (Sutton & Barto, 2nd ed.):

========================  =====================================================
``q_learning`` (§6.5)     :math:`\\max_{a'} Q(s', a')`
``sarsa`` (§6.4)          :math:`Q(s', a')`, ``a'`` the action drawn now and
                          taken on the next step
``expected_sarsa`` (§6.6) :math:`\\sum_{a'} \\pi(a'|s') Q(s', a')`, π the
                          agent's current policy (ε-greedy or softmax)
``double_q`` (§6.7)       :math:`Q_B(s', \\arg\\max_{a'} Q_A(s', a'))` for the
                          table A a fair coin picks to update (van Hasselt
                          2010); the policy acts on :math:`Q_A + Q_B`
========================  =====================================================

Multi-step methods build on the same value (:func:`n_step_returns`):

* **n-step returns** (§7.1-7.2) :math:`G = \\sum_{k<n} \\gamma^k r_{t+k} +
  \\gamma^n V(s_{t+n})`. For ``q_learning`` and ``double_q`` they are
  *uncorrected* (no importance sampling, as in Rainbow), so they are not the
  greedy policy's returns once exploration acts. An episode's end flushes every
  pending update: termination with no bootstrap, truncation bootstrapping from
  the last state.
* **Eligibility traces** with replacing traces (§12.7, §12.10): SARSA(λ) for
  ``sarsa``/``expected_sarsa`` and Watkins's Q(λ) for ``q_learning``/``double_q``
  (traces are cut after an exploratory action, judged against the table when
  the action is taken). Traces keep the most recent K (state, action) pairs
  (:func:`cartq_jax.hparams.trace_length`).

Tile coding (§9.5.4) sums the values of ``tilings`` offset tables and splits
each update's step α/T across them. Potential-based shaping (Ng, Harada &
Russell 1999) adds :math:`F = \\gamma \\Phi(s') - \\Phi(s)` to the reward the
target sees, :math:`\\Phi(s) = -(w_x x^2 + w_\\theta \\theta^2)`, with
:math:`\\Phi = 0` past termination.

Action values are tuples of scalars, one per action (:func:`row_values`), so the
same functions serve the readable reference and the engine's scalar layout.
Every optional mechanism is a ``where`` over traced per-agent choices, compiled
in only when :class:`~cartq_jax.hparams.Shapes` says some agent of the batch
uses it; an agent that does not use it gets exactly the values it would alone.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cartq_jax import agent
from cartq_jax._fp import after, rounded
from cartq_jax.hparams import ALGORITHMS, EXPLORATIONS

Q_LEARNING, SARSA, EXPECTED_SARSA, DOUBLE_Q = (ALGORITHMS.index(name) for name in ALGORITHMS)
EPSILON_GREEDY, SOFTMAX = (EXPLORATIONS.index(name) for name in EXPLORATIONS)

Values = tuple[jax.Array, ...]
"""Action values of one state, one scalar per action."""


def _same(value):
    return value


def row_values(q_table: jax.Array, row: jax.Array) -> Values:
    """The action values of table row ``row``, one scalar per action."""
    return tuple(q_table[row, a] for a in range(q_table.shape[-1]))


def action_values(q_table: jax.Array, rows: jax.Array, tilings: jax.Array) -> Values:
    """``Q(s, ·)``: the sum of the first ``tilings`` rows' values (one row per
    tiling, ``rows``: shape (num_tilings,)); exactly ``q_table[rows[0]]`` for
    one tiling."""
    values = row_values(q_table, rows[0])
    if rows.shape[0] > 1:
        more = q_table[rows[1:]]  # (num_tilings - 1, actions)
        for t in range(1, rows.shape[0]):
            values = tuple(jnp.where(t < tilings, v + more[t - 1, a], v) for a, v in enumerate(values))
    return values


def pick(values: Values, action: jax.Array) -> jax.Array:
    """``values[action]`` for a traced action."""
    chosen = values[0]
    for a in range(1, len(values)):
        chosen = jnp.where(action == a, values[a], chosen)
    return chosen


def _softmax(values: Values, temperature: jax.Array) -> Values:
    top = functools.reduce(jnp.maximum, values)
    weights = tuple(jnp.exp((v - top) / temperature) for v in values)
    total = functools.reduce(jnp.add, weights)
    return tuple(w / total for w in weights)


def policy_probs(
    values: Values, epsilon: jax.Array, temperature: jax.Array, exploration: jax.Array, softmax: bool
) -> Values:
    """π(·|s) of the agent's behaviour policy: ε-greedy (ties to the lowest
    action, as :func:`~cartq_jax.agent.greedy_action`) or, where
    ``exploration`` is softmax, ``exp(Q/τ)`` normalised (``softmax``: static,
    whether any agent of the batch uses it)."""
    n = len(values)
    greedy = agent.greedy_action(values)
    probs = tuple(jnp.where(greedy == a, 1.0 - epsilon + epsilon / n, epsilon / n) for a in range(n))
    if softmax:
        soft = _softmax(values, temperature)
        probs = tuple(jnp.where(exploration == SOFTMAX, s, p) for s, p in zip(soft, probs, strict=True))
    return probs


def select_action(
    explore_u: jax.Array,
    action_u: jax.Array,
    values: Values,
    epsilon: jax.Array,
    temperature: jax.Array,
    exploration: jax.Array,
    softmax: bool,
) -> jax.Array:
    """The behaviour policy's action from two uniforms in [0, 1).

    ε-greedy: :func:`~cartq_jax.agent.epsilon_greedy_from_uniform`. Softmax:
    the first action whose cumulative probability exceeds ``action_u``
    (``explore_u`` unused).
    """
    action = agent.epsilon_greedy_from_uniform(explore_u, action_u, values, epsilon)
    if softmax:
        cumulative, soft_action = 0.0, jnp.int32(0)
        for p in _softmax(values, temperature)[:-1]:
            cumulative = cumulative + p
            soft_action = soft_action + (action_u >= cumulative).astype(jnp.int32)
        action = jnp.where(exploration == SOFTMAX, soft_action, action)
    return action


def bootstrap_value(
    algorithm: jax.Array,
    values: Values,
    other_values: Values | None,
    next_action: jax.Array | None,
    probs: Values | None,
) -> jax.Array:
    """:math:`V(s')` of the algorithm (see the module docstring).

    Args:
        algorithm: Index into :data:`~cartq_jax.hparams.ALGORITHMS`.
        values: The next state's values under the table being updated.
        other_values: Double Q's other table at the next state (None when no
            agent of the batch uses double Q).
        next_action: SARSA's next action (None when no agent uses SARSA).
        probs: The policy at the next state (None when no agent uses
            Expected SARSA).
    """
    value = functools.reduce(jnp.maximum, values)
    if next_action is not None:
        value = jnp.where(algorithm == SARSA, pick(values, next_action), value)
    if probs is not None:
        expected = functools.reduce(jnp.add, (rounded(p * v) for p, v in zip(probs, values, strict=True)))
        value = jnp.where(algorithm == EXPECTED_SARSA, expected, value)
    if other_values is not None:
        value = jnp.where(algorithm == DOUBLE_Q, pick(other_values, agent.greedy_action(values)), value)
    return value


def one_step_target(reward: jax.Array, value: jax.Array, gamma: jax.Array, cut: jax.Array) -> jax.Array:
    """``r + γ · V(s') · (1 − cut)``: the one-step TD target, the bootstrap cut
    on termination (``cut``) but not on truncation."""
    return reward + gamma * value * (1.0 - cut.astype(value.dtype))


def n_step_returns(rewards: Sequence[jax.Array], first: jax.Array, gamma: jax.Array) -> list[jax.Array]:
    """The returns of every pending transition, newest first.

    ``rewards[k]`` is the reward of the transition ``k`` steps ago and
    ``first`` the newest one's one-step target (:func:`one_step_target`, the
    bootstrap folded in); the transition ``k`` steps ago gets
    ``G_k = r_k + γ G_{k-1}``, ``G_0 = first``.
    """
    returns = [first]
    for reward in rewards[1:]:
        returns.append(reward + rounded(gamma * returns[-1]))
    return returns


def td_update(
    q_table: jax.Array,
    rows: jax.Array,
    action: jax.Array,
    target: jax.Array,
    step_size: jax.Array,
    tilings: jax.Array,
) -> jax.Array:
    """``Q(s,a) ← Q(s,a) + step · (target − Q(s,a))``, ``Q(s,a)`` summed over
    the tilings: each tiling's entry moves by ``step · (target − Q(s,a))``.

    With one tiling this is exactly :func:`cartq_jax.agent.q_update`. Rows
    outside the table (``rows[t] >= q_table.shape[0]``) are left unchanged,
    and so are tilings ``>= tilings``.

    Args:
        rows: The state's row per tiling, shape (num_tilings,) (distinct).
    """
    error = target - action_values_at(q_table, rows, action, tilings)
    return move(q_table, rows, action, step_size, error, tilings)


def action_values_at(q_table: jax.Array, rows: jax.Array, action: jax.Array, tilings: jax.Array) -> jax.Array:
    """``Q(s, a)`` for one traced action, summed over the tilings."""
    value = q_table[rows[0], action]
    if rows.shape[0] > 1:
        more = q_table[rows[1:], action]  # (num_tilings - 1,)
        for t in range(1, rows.shape[0]):
            value = jnp.where(t < tilings, value + more[t - 1], value)
    return value


def move(
    q_table: jax.Array, rows: jax.Array, action: jax.Array, scale: jax.Array, error: jax.Array, tilings: jax.Array
) -> jax.Array:
    """Every tiling's entry of ``(rows, action)`` moves by ``scale * error``
    (rows distinct; out-of-table rows and tilings ``>= tilings`` are dropped).

    Tiling 0 is written exactly as :func:`cartq_jax.agent.q_update` writes
    its entry, ``q + scale * error`` with a product used once, which XLA:CPU
    turns into the same fused multiply-add in every program, so a one-tiling
    agent gets the same table whatever its batch compiles in. The other
    tilings move by the :func:`~cartq_jax._fp.rounded` product.
    """
    row = rows[0]
    q_table = q_table.at[row, action].set(q_table[row, action] + scale * error, mode="drop")
    if rows.shape[0] > 1:
        others = jnp.where(jnp.arange(1, rows.shape[0]) < tilings, rows[1:], q_table.shape[0])
        change = rounded(rounded(scale) * error)
        q_table = q_table.at[others, action].set(q_table[others, action] + change, mode="drop")
    return q_table


def potential(x: jax.Array, theta: jax.Array, w_x: jax.Array, w_theta: jax.Array) -> jax.Array:
    """The shaping potential ``Φ(s) = −(w_x x² + w_θ θ²)``."""
    return -(rounded(w_x * x * x) + rounded(w_theta * theta * theta))


def shaped_reward(
    reward: jax.Array, phi: jax.Array, phi_next: jax.Array, gamma: jax.Array, cut: jax.Array
) -> jax.Array:
    """``r + γ Φ(s') − Φ(s)``, ``Φ(s') = 0`` past a termination that cuts the
    bootstrap (Ng, Harada & Russell 1999)."""
    return reward + (rounded(gamma * jnp.where(cut, 0.0, phi_next)) - phi)


class Buffer(NamedTuple):
    """The most recent transitions of one agent, newest first (index 0).

    n-step agents keep the pending transitions of the running episode (their
    shaped rewards in ``values``, ``count`` of them valid); trace agents keep
    the last K (state, action) pairs with their trace weights in ``values``.
    Shapes have ``history`` rows (:attr:`~cartq_jax.hparams.Shapes.history`),
    0 when no agent of the batch uses either.

    Attributes:
        rows: Table rows per tiling, shape (history, tilings), int32.
        actions: Shape (history,), int32.
        values: Rewards (n-step) or weights (traces), shape (history,).
        count: Pending n-step transitions, int32 scalar.
    """

    rows: jax.Array  # (history, tilings)
    actions: jax.Array  # (history,)
    values: jax.Array  # (history,)
    count: jax.Array  # ()


class Transition(NamedTuple):
    """What one step learns from.

    Attributes:
        rows: The state's table row per tiling, shape (tilings,) (rows past
            the agent's tilings lie outside the table).
        action: The action taken, int32.
        reward: The (shaped) reward the target sees.
        target: The one-step target (:func:`one_step_target`).
        greedy: Whether the action was greedy (Watkins's trace cut).
        done: Whether the episode ended (termination or truncation).
    """

    rows: jax.Array  # (tilings,)
    action: jax.Array
    reward: jax.Array
    target: jax.Array
    greedy: jax.Array
    done: jax.Array


class Learner(NamedTuple):
    """The per-agent hyperparameters :func:`learn` reads."""

    algorithm: jax.Array
    n_step: jax.Array
    lambda_: jax.Array
    gamma: jax.Array
    tilings: jax.Array


def learn(
    q_table: jax.Array,
    buffer: Buffer,
    transition: Transition,
    learner: Learner,
    step_size: jax.Array,
    writes: jax.Array,
    offset: jax.Array,
    n_step: bool,
    traces: bool,
    store=_same,
) -> tuple[jax.Array, Buffer]:
    """Apply one step's updates to ``q_table`` and move the buffer on.

    In order: the n-step updates of older pending transitions (oldest first;
    all of them when the episode ends, else none but the one whose window
    just filled), the newest transition's update (the one-step update for
    one-step agents), then the older traced pairs, newest first, each moved
    by the :func:`~cartq_jax._fp.rounded` ``α δ e``.

    Args:
        q_table: The table this step updates, shape (rows, actions).
        buffer: The agent's :class:`Buffer` (ignored unless ``n_step`` or
            ``traces``).
        transition: The step's :class:`Transition`.
        learner: The agent's :class:`Learner` hyperparameters.
        step_size: α, or α / tilings under tile coding.
        writes: Whether the agent learns at all this step (false when inactive).
        offset: Added to every row written: 0, or the first row of double
            Q's second table when the coin picked it.
        n_step, traces: Static: whether any agent of the batch uses n-step
            returns or traces.
        store: Returns its argument unchanged; the values that the many
            row updates read (rows, actions, returns, trace weights) pass
            through it (see :func:`cartq_jax.trainer.act_and_learn`).

    Returns:
        The table and the buffer after the step (the buffer is cleared of
        pending transitions and traces when the episode ends).
    """
    outside = q_table.shape[0]

    def masked(rows, on):  # rows rise by the offset; unused tilings' rows stay outside the table
        return jnp.where(on & writes, jnp.minimum(rows + offset, outside), outside)

    t = transition
    if not (n_step or traces):
        return td_update(q_table, masked(t.rows, True), t.action, t.target, step_size, learner.tilings), buffer

    # Static: a batch without traces compiles none of their work.
    uses_traces = (learner.lambda_ > 0) if traces else jnp.bool_(False)
    history = buffer.actions.shape[0]
    rows = jnp.concatenate([t.rows[None, :], buffer.rows[:-1]])
    actions = jnp.concatenate([t.action[None], buffer.actions[:-1]])
    count = jnp.minimum(buffer.count + 1, learner.n_step)
    if traces:
        # Traces decay by γλ before the new pair enters (cut to 0 after an
        # exploratory action under Watkins's rule), and the pair's older copy
        # is replaced.
        on_policy = (learner.algorithm == SARSA) | (learner.algorithm == EXPECTED_SARSA)
        decay = learner.gamma * learner.lambda_ * (on_policy | t.greedy).astype(buffer.values.dtype)
        same = jnp.all(buffer.rows == t.rows[None, :], axis=1) & (buffer.actions == t.action)
        weights = jnp.where(same, 0.0, buffer.values * decay)
        values = jnp.concatenate(
            [jnp.where(uses_traces, 1.0, t.reward)[None], jnp.where(uses_traces, weights, buffer.values)[:-1]]
        )
    else:
        values = jnp.concatenate([t.reward[None], buffer.values[:-1]])
    rows, actions, values = store((rows, actions, values))

    if n_step:
        # Pending transitions, oldest first (k = history - 1 .. 1), each update
        # reading the table the previous one left (a loop written out: a
        # ``fori_loop`` would copy the whole table on every iteration).
        returns = n_step_returns([values[k] for k in range(history)], t.target, learner.gamma)
        ks = range(history - 1, 0, -1)
        due = [(k < count) & ((k == learner.n_step - 1) | t.done) & jnp.logical_not(uses_traces) for k in ks]
        written, returns = store(([masked(rows[k], d) for k, d in zip(ks, due, strict=True)], returns))
        for k, k_rows in zip(ks, written, strict=True):
            q_table = td_update(q_table, k_rows, actions[k], returns[k], step_size, learner.tilings)
    newest_due = (learner.n_step == 1) | t.done
    target = t.target
    if traces:
        error = t.target - action_values_at(q_table, jnp.minimum(t.rows + offset, outside), t.action, learner.tilings)
        target = after(target, error)  # the update waits for the read above: no copy of the table
    q_table = td_update(q_table, masked(t.rows, newest_due), t.action, target, step_size, learner.tilings)
    if traces:
        ks = range(1, history)  # the older traced pairs, newest first
        step_error = rounded(step_size * error)
        changes = [rounded(step_error * values[k]) for k in ks]
        written = [masked(rows[k], uses_traces & (values[k] > 0)) for k in ks]
        changes, written = store((changes, written))
        for k, k_rows, change in zip(ks, written, changes, strict=True):
            q_table = move(q_table, k_rows, actions[k], change, 1.0, learner.tilings)
    cleared = jnp.where(t.done, 0, count)
    values = jnp.where(t.done & uses_traces, 0.0, values)
    return q_table, Buffer(rows=rows, actions=actions, values=values, count=cleared)
