"""The TD rules of every algorithm (``cartq_jax.learning``): against rlax, against
plain Python loops over real training runs, and against known answers.

1. **Targets against rlax** (the reference; float64, in this process):
   ``one_step_target`` + ``bootstrap_value`` (+ ``policy_probs``, checked
   against distrax's ``EpsilonGreedy`` and ``Softmax``, the distributions rlax
   points to) give ``rlax.q_learning``, ``sarsa``, ``expected_sarsa`` and
   ``double_q_learning``'s TD errors on random transitions, ties included;
   ``n_step_returns`` gives ``rlax.n_step_bootstrapped_returns`` over episodes
   that end in termination or truncation. ``learn``'s n-step buffer and its
   eligibility traces are compared with rlax's forward views
   (``n_step_bootstrapped_returns``, ``q_lambda``, ``sarsa_lambda``) through
   the offline equivalence (see :func:`_offline_changes`): with every target
   read from one fixed table and no (state, action) pair visited twice, the
   total change the backward view makes to each pair over an episode is α
   times the forward view's error, because a λ-return's error is the
   (γλ)-discounted sum of the one-step TD errors it spans (Sutton & Barto,
   2nd ed., §12.2 and Exercise 12.3; §12.7 SARSA(λ), §12.10 Watkins's Q(λ),
   whose cut ends both views at the first exploratory action; §7.1-7.2
   n-step). Then the same on transitions recorded from real CartPole runs of
   ``trainer.step``, whose own table updates are checked against rlax's TD
   errors step by step.
2. **Training against plain Python loops**: short real runs of
   ``trainer.step`` (jitted, one step at a time, float64, in a subprocess with
   FMA off) for every algorithm, n-step returns, Q(λ) and SARSA(λ), tile
   coding, softmax exploration and shaping; every step's draws, state rows and
   both actions' outcomes are recorded, and the updates replayed in Python from
   the rules of the ``learning`` and ``trainer`` docstrings, choosing the
   actions itself (no ``cartq_jax`` inside the loop; the discretizer, physics
   and random draws are checked in their own test files).
3. **Known answers** on a cliff MDP where the theory separates the
   algorithms: Q-learning learns Q*, SARSA and Expected SARSA the values of
   the ε-greedy policy, and their greedy choices differ at the cliff.

Exact or to tolerance: with ``XLA_FLAGS=--xla_cpu_max_isa=AVX`` XLA fuses no
multiply-adds, so every rounding of the updates is Python's and the replayed
tables must be identical bit for bit (see ``tests/test_replay.py``). The one
exception is softmax exploration: XLA's float64 ``exp`` differs from NumPy's
by up to an ulp (measured: on 402 of 3001 probe points), so softmax agents'
tables are compared to a relative 1e-12 (measured: one entry 1 ulp apart).
The rlax comparisons run at XLA's default ISA and compare to 1e-12 (rounding
only: rlax orders its sums its own way, and FMA may fuse). The cliff MDP is
stochastic learning: its tolerances are stated at the test.

Most of the file's time is the subprocess: four training programs compiled
(the one with 64-step traces the longest) and ~13,000 jitted steps; then the
cliff MDP, and small compiles of rlax's and cartq_jax's functions.
"""

from __future__ import annotations

import functools
import math
import os
import pathlib
import subprocess
import sys
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cartq_jax as cq
from cartq_jax import agent, env, learning, trainer
from cartq_jax.hparams import ALGORITHMS

# tensorflow_probability (under rlax's distrax) warns of a deprecated JAX attribute when imported.
pytestmark = pytest.mark.filterwarnings("ignore:jax.core.pytype_aval_mappings:DeprecationWarning")

ROOT = pathlib.Path(__file__).resolve().parents[1]
GAMMA = 0.99
RTOL = 1e-12  # float64 results through different operation orders (rlax) or XLA's exp (softmax)

COARSE = dict(
    bins=(1, 1, 6, 12),
    bounds=((-4.8, 4.8), (-0.5, 0.5), (-0.418879, 0.418879), (-0.872665, 0.872665)),
)
TEMPERATURE = {"schedule": "exponential", "start": 2.0, "end": 0.3, "rate": 0.9}
BASE: dict[str, Any] = dict(
    **COARSE,
    alpha=0.3,
    epsilon={"schedule": "linear", "start": 0.3, "end": 0.05, "step": 0.01},
    gamma=GAMMA,
    max_episodes=25,
    env=cq.EnvParams(max_steps_in_episode=15),  # truncations as well as terminations
)

# Two batches, each one compiled program: name -> (seed, make_hparams arguments over BASE).
ONE_STEP: dict[str, tuple[int, dict[str, Any]]] = {
    "q_learning": (0, {}),
    "sarsa": (1, dict(algorithm="sarsa")),
    "expected_sarsa": (2, dict(algorithm="expected_sarsa")),
    "double_q": (3, dict(algorithm="double_q", q_init=0.5)),
    "tilings": (4, dict(tilings=4)),
    "softmax_sarsa": (5, dict(algorithm="sarsa", exploration="softmax", temperature=TEMPERATURE)),
    "softmax_expected_sarsa": (6, dict(algorithm="expected_sarsa", exploration="softmax", temperature=TEMPERATURE)),
    "shaping": (7, dict(shaping_x=0.5, shaping_theta=20.0)),
}
# In the one-step agents' batch too: more tiling counts (the batch's 16 tilings: the others' past their
# own), and n-step returns in a batch without traces (their work compiled out).
ONE_STEP_MORE: dict[str, tuple[int, dict[str, Any]]] = {
    "tilings_2": (12, dict(tilings=2)),
    "tilings_3": (13, dict(tilings=3)),
    "tilings_8": (14, dict(tilings=8)),
    "tilings_16": (15, dict(tilings=16)),
    "n_step_plain": (19, dict(n_step=3)),
    "n_step_16": (20, dict(algorithm="sarsa", n_step=16, env=cq.EnvParams(max_steps_in_episode=40))),
}
MULTI_STEP: dict[str, tuple[int, dict[str, Any]]] = {
    "n_step": (8, dict(n_step=3)),
    "n_step_sarsa": (9, dict(algorithm="sarsa", n_step=3)),
    "lambda_q": (10, dict(lambda_=0.7)),
    "lambda_sarsa": (11, dict(algorithm="sarsa", lambda_=0.7)),
}
# The trace length K is the batch's (the longest its agents need), so K = 1 and K = 64 get batches of their own.
TRACE_K1: dict[str, tuple[int, dict[str, Any]]] = {
    "lambda_k1": (16, dict(lambda_=0.01)),
    "lambda_zero": (18, dict()),  # one-step Q-learning inside a traced batch
}
LONG = dict(lambda_=0.939, env=cq.EnvParams(max_steps_in_episode=200, tau=0.005))  # slow physics: long episodes
TRACE_K64: dict[str, tuple[int, dict[str, Any]]] = {
    "lambda_k64": (17, dict(LONG, algorithm="sarsa")),
    "lambda_k64_tilings": (21, dict(LONG, tilings=8)),
}
BATCHES = {
    "one_step": {**ONE_STEP, **ONE_STEP_MORE},
    "multi_step": MULTI_STEP,
    "trace_k1": TRACE_K1,
    "trace_k64": TRACE_K64,
}
AGENTS = {**ONE_STEP, **ONE_STEP_MORE, **MULTI_STEP, **TRACE_K1, **TRACE_K64}


def settings(name: str) -> dict[str, Any]:
    """Agent ``name``'s full make_hparams arguments."""
    return {**BASE, **AGENTS[name][1]}


@pytest.fixture(scope="module")
def rlax():
    """The rlax module, imported once (and not by the recording subprocess, which does not need it)."""
    import rlax

    return rlax


# --------------------------------------------------------------------------------------------
# 1. Targets against rlax, on random data.

ONE_STEP_CASES = ("q_learning", "sarsa", "expected_sarsa", "expected_sarsa_softmax", "double_q")


def _ours_td_error(algorithm, q_tm1, a_tm1, r, cut, q_t, q_t_b, a_t, epsilon, temperature, exploration):
    """cartq_jax's TD error of one transition: target − Q(s, a)."""
    values = learning.row_values(q_t[None], 0)
    other = learning.row_values(q_t_b[None], 0)
    probs = learning.policy_probs(values, epsilon, temperature, exploration, softmax=True)
    value = learning.bootstrap_value(algorithm, values, other, a_t, probs)
    return learning.one_step_target(r, value, GAMMA, cut) - q_tm1[a_tm1]


@pytest.mark.parametrize("case", ONE_STEP_CASES)
def test_one_step_td_errors_are_rlax(rlax, case):
    """Each algorithm's one-step TD error (target − Q(s,a)) is rlax's, cut at termination, ties to action 0."""
    import distrax

    rng = np.random.default_rng(ONE_STEP_CASES.index(case))
    n = 512
    q_tm1, q_t, q_t_b = (rng.normal(size=(n, 2)) for _ in range(3))
    tie = rng.random(n) < 0.25  # tied next values: greedy and argmax go to action 0
    q_t[tie, 1] = q_t[tie, 0]
    a_tm1, a_t = rng.integers(2, size=n), rng.integers(2, size=n)
    r = rng.normal(size=n)
    cut = rng.random(n) < 0.3
    epsilon = rng.uniform(0.0, 1.0, n)
    temperature = rng.uniform(0.2, 3.0, n)
    algorithm = "expected_sarsa" if case == "expected_sarsa_softmax" else case
    exploration = cq.hparams.EXPLORATIONS.index("softmax" if case == "expected_sarsa_softmax" else "epsilon_greedy")
    with jax.enable_x64(True):
        args = [jnp.asarray(x) for x in (q_tm1, a_tm1, r, cut, q_t, q_t_b, a_t, epsilon, temperature)]
        ours = jax.vmap(_ours_td_error, in_axes=(None, 0, 0, 0, 0, 0, 0, 0, 0, 0, None))(
            jnp.int32(ALGORITHMS.index(algorithm)), *args, jnp.int32(exploration)
        )
        q_tm1_, a_tm1_, r_, _, q_t_, q_t_b_, a_t_, eps_, temp_ = args
        discount = jnp.asarray(GAMMA * (1.0 - cut))
        if case == "q_learning":
            want = jax.vmap(rlax.q_learning)(q_tm1_, a_tm1_, r_, discount, q_t_)
        elif case == "sarsa":
            want = jax.vmap(rlax.sarsa)(q_tm1_, a_tm1_, r_, discount, q_t_, a_t_)
        elif case == "double_q":  # table A selects the action, B values it (van Hasselt 2010)
            want = jax.vmap(rlax.double_q_learning)(q_tm1_, a_tm1_, r_, discount, q_t_b_, q_t_)
        else:
            if case == "expected_sarsa":
                probs = jax.vmap(lambda q, e: distrax.EpsilonGreedy(q, e).probs)(q_t_, eps_)
            else:
                probs = jax.vmap(lambda q, t: distrax.Softmax(q, t).probs)(q_t_, temp_)
            want = jax.vmap(rlax.expected_sarsa)(q_tm1_, a_tm1_, r_, discount, q_t_, probs)
        assert ours.dtype == jnp.float64
        np.testing.assert_allclose(np.asarray(ours), np.asarray(want), rtol=RTOL, atol=RTOL)


def test_policy_probs_are_distrax_away_from_ties():
    """policy_probs is distrax's ε-greedy and softmax distribution (ties: all greedy mass to action 0)."""
    import distrax

    rng = np.random.default_rng(11)
    q = rng.normal(size=(300, 2))
    eps, temp = rng.uniform(0, 1, 300), rng.uniform(0.1, 5, 300)
    with jax.enable_x64(True):
        for exploration, want in (
            (0, jax.vmap(lambda v, e: distrax.EpsilonGreedy(v, e).probs)(q, eps)),
            (1, jax.vmap(lambda v, t: distrax.Softmax(v, t).probs)(q, temp)),
        ):
            got = jax.vmap(
                lambda v, e, t, x=exploration: jnp.stack(learning.policy_probs((v[0], v[1]), e, t, x, True))
            )(q, eps, temp)
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=RTOL, atol=RTOL)
        tied = jnp.stack(learning.policy_probs((jnp.float64(1.5), jnp.float64(1.5)), 0.2, 1.0, 0, False))
        np.testing.assert_array_equal(np.asarray(tied), [0.9, 0.1])


@functools.partial(jax.jit, static_argnames="n")
def _n_step_windows(rewards, values, cuts, lengths, n):
    """cartq_jax's n-step return of each window: ``rewards`` (windows, n) newest first (zero
    padded past ``lengths``), ``values`` V of the state after the newest, ``cuts`` whether it
    terminated."""

    def one(r, v, cut, length):
        first = learning.one_step_target(r[0], v, GAMMA, cut)
        return jnp.stack(learning.n_step_returns([r[k] for k in range(n)], first, GAMMA))[length - 1]

    return jax.vmap(one)(rewards, values, cuts, lengths)


def _windows(rewards, values, terminated, n):
    """The n-step window of every transition of one episode, as :func:`_n_step_windows` reads them:
    transition i's window ends at j = min(i + n − 1, T − 1), ``values[j]`` V of the state after
    transition j, the bootstrap cut if j ends the episode by termination."""
    rewards, values = np.asarray(rewards), np.asarray(values)
    T = len(rewards)
    windows, boot, cuts, lengths = np.zeros((T, n)), np.zeros(T), np.zeros(T, bool), np.zeros(T, np.int32)
    for i in range(T):
        j = min(i + n - 1, T - 1)
        windows[i, : j - i + 1] = rewards[i : j + 1][::-1]
        boot[i], cuts[i], lengths[i] = values[j], terminated and j == T - 1, j - i + 1
    return windows, boot, cuts, lengths


def _ours_n_step(rewards, values, terminated, n):
    """cartq_jax's n-step return of every transition of one episode."""
    return np.asarray(_n_step_windows(*_windows(rewards, values, terminated, n), n))


@pytest.mark.parametrize("n", [1, 2, 3, 5, 16])
def test_n_step_returns_are_rlax(rlax, n):
    """n_step_returns over an episode is rlax.n_step_bootstrapped_returns, ending in termination or truncation."""
    rng = np.random.default_rng(n)
    with jax.enable_x64(True):
        for terminated in (True, False):
            T = 11
            rewards, values = rng.normal(size=T), rng.normal(size=T)
            discount = np.full(T, GAMMA)
            discount[-1] = 0.0 if terminated else GAMMA
            want = rlax.n_step_bootstrapped_returns(jnp.asarray(rewards), jnp.asarray(discount), jnp.asarray(values), n)
            got = _ours_n_step(jnp.asarray(rewards), jnp.asarray(values), terminated, n)
            np.testing.assert_allclose(got, np.asarray(want), rtol=RTOL, atol=RTOL)


@functools.partial(jax.jit, static_argnames=("history", "n_step", "traces"))
def _learn_sequence(q_table, xs, learner, step_size, history, n_step, traces):
    """Run ``learning.learn`` over a sequence of transitions (1 tiling), from an empty buffer."""
    buffer = learning.Buffer(
        rows=jnp.full((history, 1), q_table.shape[0], jnp.int32),
        actions=jnp.zeros((history,), jnp.int32),
        values=jnp.zeros((history,), q_table.dtype),
        count=jnp.int32(0),
    )

    def body(carry, x):
        q_table, buffer = carry
        row, action, reward, target, greedy, done = x
        transition = learning.Transition(
            rows=row[None], action=action, reward=reward, target=target, greedy=greedy, done=done
        )
        learned = learning.learn(
            q_table, buffer, transition, learner, step_size, jnp.bool_(True), jnp.int32(0), n_step=n_step, traces=traces
        )
        return learned, None

    (q_table, _), _ = jax.lax.scan(body, (q_table, buffer), xs)
    return q_table


def _episodes(rng, lengths, num_states, q0, greedy_rate):
    """Random episodes over distinct states (so no pair repeats), each a dict of arrays: ``s`` (T + 1,)
    states including the one after the last transition, ``a`` (T + 1,) actions (the last one is
    SARSA's next action there), ``r`` (T,), ``terminated`` (bool). The greedy action (w.r.t. ``q0``,
    ties to 0) is taken with probability ``greedy_rate``."""
    states = rng.permutation(num_states)
    out, start = [], 0
    for k, T in enumerate(lengths):
        s = states[start : start + T + 1]
        start += T  # the next episode starts where this one ended (a state only read so far)
        greedy = q0[s].argmax(axis=1)  # (T + 1,): ties to 0, as NumPy
        a = np.where(rng.random(T + 1) < greedy_rate, greedy, 1 - greedy)
        out.append(dict(s=s, a=a, r=rng.normal(size=T), terminated=k % 2 == 0))
    return out


def _offline_changes(q0, episodes, algorithm, lam, n, history, alpha):
    """(Q after − Q0) / α per visited pair, from ``learning.learn`` with every target read from ``q0``.

    Offline equivalence: the targets come from ``q0``, and ``learn`` reads the running table only
    at Q(s_t, a_t) (for the error), which no earlier update touched as no pair repeats; so every
    error it computes is the fixed-table TD error δ_t, and with no revisits replacing traces are
    accumulating ones. So the change to pair k over its episode is α Σ_t δ_t e_t(k) (traces, all
    of them kept while the episode is at most ``history`` long) or α (G^(n)_k − Q0(s_k, a_k))
    (n-step), which is the forward view's α (G_k − Q0(s_k, a_k)): with the table fixed, a
    λ-return's error is the sum of the TD errors it spans, δ_j weighted (γλ)^(j−k) (Sutton &
    Barto, 2nd ed., §12.2, Exercise 12.3), and Watkins's cut ends both at the first exploratory
    action after k (§12.10).
    """
    rows, actions, rewards, targets, greedy, done = [], [], [], [], [], []
    for ep in episodes:
        s, a, r = ep["s"], ep["a"], ep["r"]
        T = len(r)
        boot = q0[s[1:], a[1:]] if algorithm == "sarsa" else q0[s[1:]].max(axis=1)  # V(s_{t+1})
        cut = np.zeros(T, bool)
        cut[-1] = ep["terminated"]
        targets.append(r + GAMMA * boot * (1.0 - cut))
        rows.append(s[:-1])
        actions.append(a[:-1])
        rewards.append(r)
        greedy.append(a[:-1] == q0[s[:-1]].argmax(axis=1))
        done.append(np.arange(T) == T - 1)
    xs = tuple(np.concatenate(c) for c in (rows, actions, rewards, targets, greedy, done))
    with jax.enable_x64(True):
        learner = learning.Learner(
            algorithm=jnp.int32(ALGORITHMS.index(algorithm)),
            n_step=jnp.int32(n),
            lambda_=jnp.float64(lam),
            gamma=jnp.float64(GAMMA),
            tilings=jnp.int32(1),
        )
        xs = (
            jnp.asarray(xs[0], jnp.int32),
            jnp.asarray(xs[1], jnp.int32),
            *(jnp.asarray(x) for x in xs[2:4]),
            jnp.asarray(xs[4]),
            jnp.asarray(xs[5]),
        )
        q = _learn_sequence(jnp.asarray(q0), xs, learner, jnp.float64(alpha), history, n > 1, lam > 0)
        q = np.asarray(q)
    visited = np.zeros(q0.shape, bool)
    for ep in episodes:
        visited[ep["s"][:-1], ep["a"][:-1]] = True
    np.testing.assert_array_equal(q[~visited], q0[~visited])  # nothing else moves
    return [(q[ep["s"][:-1], ep["a"][:-1]] - q0[ep["s"][:-1], ep["a"][:-1]]) / alpha for ep in episodes]


def _rlax_inputs(q0, ep):
    s, a, r = ep["s"], ep["a"], ep["r"]
    discount = np.full(len(r), GAMMA)
    discount[-1] = 0.0 if ep["terminated"] else GAMMA
    return jnp.asarray(q0[s[:-1]]), jnp.asarray(a[:-1]), jnp.asarray(r), jnp.asarray(discount), jnp.asarray(q0[s[1:]])


LENGTHS = (9, 12, 5, 10)  # episodes: terminated, truncated, terminated, truncated


def test_watkins_q_lambda_is_rlax_q_lambda_offline(rlax):
    """Q(λ) traces with Watkins's cut change each pair by α (λ-return − Q) of rlax.q_lambda (offline view)."""
    rng = np.random.default_rng(3)
    q0 = rng.normal(size=(60, 2))
    q0[:6, 1] = q0[:6, 0]  # some ties
    episodes = _episodes(rng, LENGTHS, 60, q0, greedy_rate=0.75)
    lam = 0.8
    got = _offline_changes(q0, episodes, "q_learning", lam, 1, max(LENGTHS), alpha=0.25)
    cuts = 0
    with jax.enable_x64(True):
        for ep, change in zip(episodes, got, strict=True):
            greedy_next = ep["a"][1:] == q0[ep["s"][1:]].argmax(axis=1)  # (T,): a_{t+1} greedy
            cuts += int((~greedy_next[:-1]).sum())
            want = rlax.q_lambda(*_rlax_inputs(q0, ep), jnp.asarray(lam * greedy_next, jnp.float64))
            np.testing.assert_allclose(change, np.asarray(want), rtol=RTOL, atol=RTOL)
    assert cuts >= 5  # the traces were cut, and not at every step
    assert sum(len(ep["r"]) for ep in episodes) - cuts > 20


def test_sarsa_lambda_is_rlax_sarsa_lambda_offline(rlax):
    """SARSA(λ) traces (never cut) change each pair by α (λ-return − Q) of rlax.sarsa_lambda (offline view)."""
    rng = np.random.default_rng(4)
    q0 = rng.normal(size=(60, 2))
    episodes = _episodes(rng, LENGTHS, 60, q0, greedy_rate=0.5)
    lam = 0.6
    got = _offline_changes(q0, episodes, "sarsa", lam, 1, max(LENGTHS), alpha=0.25)
    with jax.enable_x64(True):
        for ep, change in zip(episodes, got, strict=True):
            want = rlax.sarsa_lambda(*_rlax_inputs(q0, ep), jnp.asarray(ep["a"][1:]), lam)
            np.testing.assert_allclose(change, np.asarray(want), rtol=RTOL, atol=RTOL)


@pytest.mark.parametrize("algorithm", ["q_learning", "sarsa"])
def test_traces_keep_the_last_k_pairs(rlax, algorithm):
    """Traces of K = history pairs change pair k by α Σ_{j<k+K} (γλ)^{j−k} δ_j: the λ-return cut at K steps."""
    rng = np.random.default_rng(5)
    q0 = rng.normal(size=(60, 2))
    episodes = _episodes(rng, LENGTHS, 60, q0, greedy_rate=1.0 if algorithm == "q_learning" else 0.5)
    lam, K = 0.9, 4
    got = _offline_changes(q0, episodes, algorithm, lam, 1, K, alpha=0.5)
    with jax.enable_x64(True):
        for ep, change in zip(episodes, got, strict=True):
            args = _rlax_inputs(q0, ep)
            if algorithm == "sarsa":
                delta = np.asarray(jax.vmap(rlax.sarsa)(*args, jnp.asarray(ep["a"][1:])))
            else:
                delta = np.asarray(jax.vmap(rlax.q_learning)(*args))
            T = len(delta)
            want = [sum((GAMMA * lam) ** (j - k) * delta[j] for j in range(k, min(k + K, T))) for k in range(T)]
            np.testing.assert_allclose(change, want, rtol=RTOL, atol=RTOL)
            assert T > K  # the cut mattered


@pytest.mark.parametrize("n", [2, 3, 5])
def test_n_step_learning_is_rlax_offline(rlax, n):
    """n-step updates (windows filling, then the episode-end flush) move each pair to rlax's n-step return."""
    rng = np.random.default_rng(6 + n)
    q0 = rng.normal(size=(60, 2))
    episodes = _episodes(rng, LENGTHS, 60, q0, greedy_rate=0.5)
    got = _offline_changes(q0, episodes, "q_learning", 0.0, n, 5, alpha=0.25)
    with jax.enable_x64(True):
        for ep, change in zip(episodes, got, strict=True):
            q_tm1, _, r, discount, q_t = _rlax_inputs(q0, ep)
            returns = rlax.n_step_bootstrapped_returns(r, discount, jnp.max(q_t, axis=1), n)
            want = np.asarray(returns) - np.asarray(q_tm1)[np.arange(len(ep["r"])), ep["a"][:-1]]
            np.testing.assert_allclose(change, want, rtol=RTOL, atol=RTOL)


# --------------------------------------------------------------------------------------------
# The recorded runs: the JAX side, in a subprocess with FMA off and float64.


def _observe(state: trainer.TrainState, hparams: cq.HParams, shapes: cq.Shapes):
    """One ``trainer.step`` and what the replay needs to know of it: the step's draws, both
    actions' outcomes (``env.step_env`` from the same state, as the step does), the state before
    and after, and table values around the transition (tiling 0)."""
    draws, _ = trainer.draws_for(state.key, state.step, shapes)
    discs = trainer.discretizers(hparams, shapes)
    outcomes = []
    for a in range(2):
        _, moved, reward, terminated, truncated = env.step_env(state.env_state, jnp.int32(a), hparams.env)
        obs = env.observation(moved)
        rows = trainer.state_rows(discs, obs, hparams, shapes)
        outcomes.append(dict(rows=rows, reward=reward, terminated=terminated, truncated=truncated, env=obs))
    post = trainer.step(state, hparams, shapes)
    nan = jnp.asarray(jnp.nan, draws.explore_u.dtype)
    u = [draws.explore_u, draws.action_u]
    u += [nan if x is None else x for x in (draws.coin_u, draws.next_explore_u, draws.next_action_u)]
    cand_rows = jnp.stack([o["rows"] for o in outcomes])  # (2, tilings)
    info = dict(
        active=trainer.is_active(state, hparams),
        rows=state.state_row,
        x=state.env_state.x,
        theta=state.env_state.theta,
        epsilon=state.epsilon,
        alpha=state.alpha,
        temperature=state.temperature,
        u=jnp.stack(u),
        cand_rows=cand_rows,
        **{f"cand_{k}": jnp.stack([o[k] for o in outcomes]) for k in ("reward", "terminated", "truncated", "env")},
        post_rows=post.state_row,
        post_env=env.observation(post.env_state),
        post_time=post.env_state.time,
        post_next_action=post.next_action,
    )
    # Double Q's Q_B is the table's second half (rows from tilings * num_states on), in a batch with double Q.
    half = shapes.tilings * shapes.num_states
    row, next_rows = state.state_row[0], cand_rows[:, 0]
    for table, offset in (("qa", 0), ("qb", half)):
        on = shapes.uses("double_q") or table == "qa"
        info[table] = jnp.where(on, state.q_table[row + offset], 0.0)  # (2,)
        info[f"{table}_next"] = jnp.where(on, state.q_table[next_rows + offset], 0.0)  # (2, 2): per candidate
        info[f"{table}_post"] = jnp.where(on, post.q_table[row + offset], 0.0)  # (2,)
    return post, info


def _observe_flat(state: trainer.TrainState, hparams: cq.HParams, shapes: cq.Shapes):
    """:func:`_observe` with its record packed into one float64 vector (fields in sorted order;
    integers and flags are exact in float64), one transfer per step."""
    post, info = _observe(state, hparams, shapes)
    return post, jnp.concatenate([jnp.ravel(info[k]).astype(jnp.float64) for k in sorted(info)])


def _record_main(out: str) -> None:
    """Record every agent's run (one compile per batch) and save it to ``out`` (.npz)."""
    assert jax.config.jax_enable_x64
    saved: dict[str, np.ndarray] = {}
    for agents in BATCHES.values():
        hparams = {n: cq.make_hparams(**settings(n)) for n in agents}
        shapes = cq.Shapes.for_batch(cq.stack(list(hparams.values())))
        hparams = jax.device_put(hparams)  # device arrays: no host-to-device copy on every step
        init = jax.jit(trainer.init, static_argnames="shapes")
        observe = jax.jit(_observe_flat, static_argnames="shapes")
        layout = None
        for name, h in hparams.items():
            state = init(jax.random.key(agents[name][0]), h, shapes=shapes)
            if layout is None:  # the same for every agent of the batch
                layout = jax.eval_shape(functools.partial(_observe, shapes=shapes), state, h)[1]
                active_at = sum(math.prod(layout[k].shape) for k in sorted(layout) if k < "active")
            records = []  # one vector per step, left on the device until the run ends
            for _ in range(int(h.max_episodes) * int(h.env.max_steps_in_episode) + 1):
                state, record = observe(state, h, shapes=shapes)
                records.append(record)
                if len(records) % 64 == 0 and not bool(record[active_at]):
                    break  # (an inactive agent's steps change nothing)
            flat = np.stack(jax.device_get(records))  # (steps, fields)
            active = flat[:, active_at].astype(bool)
            steps = int(np.argmin(active))  # active up to here, and never again
            assert not active[-1] and active[:steps].all()
            start = 0
            for k in sorted(layout):
                size = math.prod(layout[k].shape)
                value = flat[:steps, start : start + size].reshape(steps, *layout[k].shape)
                saved[f"{name}:{k}"] = value.astype(layout[k].dtype)
                start += size
            saved[f"{name}:q_table"] = np.asarray(state.q_table)
            saved[f"{name}:episodes"] = np.asarray(state.episode)
            for f in ("num_states", "tilings", "history", "tables"):
                saved[f"{name}:shapes_{f}"] = np.asarray(getattr(shapes, f))
    saved["probe:exp"] = np.asarray(jax.jit(jnp.exp)(-np.linspace(0.0, 30.0, 3001)))
    np.savez(out, **saved)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> dict[str, dict[str, np.ndarray]]:
    """Every agent's recorded run, ``{agent: {field: array over steps}}``."""
    out = tmp_path_factory.mktemp("algorithms") / "runs.npz"
    sub_env = {
        **os.environ,
        # No FMA: every rounding is Python's. LLVM's optimisations are off too: without FMA they cannot
        # change an IEEE result, and the program with 64-step traces compiles faster without them.
        "XLA_FLAGS": "--xla_cpu_max_isa=AVX --xla_backend_optimization_level=0",
        "JAX_PLATFORMS": "cpu",
        "JAX_ENABLE_X64": "1",
        "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p),
    }
    script = f"from tests.test_algorithms import _record_main; _record_main({str(out)!r})"
    done = subprocess.run([sys.executable, "-c", script], env=sub_env, cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    with np.load(out) as data:
        flat = dict(data)
    runs: dict[str, dict[str, np.ndarray]] = {}
    for key, value in flat.items():
        name, field = key.split(":", 1)
        runs.setdefault(name, {})[field] = value
    return runs


# --------------------------------------------------------------------------------------------
# The plain-Python side: the documented rules, no cartq_jax.


def _argmax(values) -> int:
    """Greedy action, ties to the lowest."""
    best = 0
    for a in range(1, len(values)):
        if values[a] > values[best]:
            best = a
    return best


def _softmax(values, temperature) -> list[float]:
    top = max(values)
    weights = [math.exp((v - top) / temperature) for v in values]
    total = weights[0]
    for w in weights[1:]:
        total = total + w
    return [w / total for w in weights]


def _act(values, epsilon, temperature, softmax, explore_u, action_u) -> int:
    """The behaviour policy: ε-greedy (explore if u0 < ε, then action floor(2 u1)), or softmax (the
    first action whose cumulative probability exceeds u1)."""
    if softmax:
        cumulative, action = 0.0, 0
        for p in _softmax(values, temperature)[:-1]:
            cumulative = cumulative + p
            action += action_u >= cumulative
        return int(action)
    return math.floor(action_u * len(values)) if explore_u < epsilon else _argmax(values)


def _probs(values, epsilon, temperature, softmax) -> list[float]:
    """π(·|s): ε-greedy (greedy mass to the lowest tied action) or softmax."""
    if softmax:
        return _softmax(values, temperature)
    n, greedy = len(values), _argmax(values)
    return [1.0 - epsilon + epsilon / n if a == greedy else epsilon / n for a in range(n)]


def _add(a, b):
    return [x + y for x, y in zip(a, b, strict=True)]


class Replay:
    """One agent's updates replayed in Python from its recorded run: per step the rules of the
    ``learning`` and ``trainer`` docstrings, on its own tables (asserting on the way that its
    actions move the cart as the recorded step did); ``seen`` counts what it met, for the
    coverage test."""

    def __init__(self, name: str, run: dict[str, np.ndarray]):
        s = settings(name)
        self.name, self.run = name, run
        self.algorithm = s.get("algorithm", "q_learning")
        self.n = s.get("n_step", 1)
        self.lam = s.get("lambda_", 0.0)
        self.tilings = s.get("tilings", 1)
        self.softmax = s.get("exploration") == "softmax"
        self.w_x, self.w_theta = s.get("shaping_x", 0.0), s.get("shaping_theta", 0.0)
        self.K = int(run["shapes_history"])
        batch_tilings = int(run["shapes_tilings"])
        rows = batch_tilings * int(run["shapes_num_states"])
        q_init = s.get("q_init", 0.0)
        self.qa = np.full((rows, 2), q_init)
        self.qb = np.full((rows, 2), q_init) if self.algorithm == "double_q" else None
        self.seen = dict(terminated=0, truncated=0, explored=0, sarsa_stored=0, coin_a=0, coin_b=0, flush_end=0,
                         cuts=0, trace_updates=0, replaced=0, dropped=0)  # fmt: skip
        self.replay()

    def value(self, q, rows) -> list[float]:
        """Q(s, ·): the tilings' rows summed in order."""
        v = [q[rows[0], 0], q[rows[0], 1]]
        for r in rows[1:]:
            v = [v[0] + q[r, 0], v[1] + q[r, 1]]
        return v

    def update(self, q, rows, action, target, step) -> None:
        """Q(s,a) ← Q(s,a) + step (target − Q(s,a)), Q summed over tilings, each tiling's entry moved."""
        change = step * (target - self.value(q, rows)[action])
        for r in rows:
            q[r, action] = q[r, action] + change

    def replay(self) -> None:
        run, T = self.run, len(self.run["active"])
        gamma = GAMMA
        pending: list[tuple[tuple[int, ...], int, float]] = []  # n-step: (rows, action, reward), oldest first
        traces: list[tuple[tuple[int, ...], int, float]] = []  # (rows, action, weight), newest first
        next_action, expected_rows = -1, None
        for t in range(T):
            rows = tuple(int(r) for r in run["rows"][t][: self.tilings])
            if expected_rows is not None:
                assert rows == expected_rows, (self.name, t)
            eps, alpha, tau = float(run["epsilon"][t]), float(run["alpha"][t]), float(run["temperature"][t])
            u0, u1, coin, nu0, nu1 = (float(x) for x in run["u"][t])
            policy = self.value(self.qa, rows)
            if self.qb is not None:
                policy = _add(policy, self.value(self.qb, rows))
            if next_action >= 0:  # SARSA takes the action it drew on the previous step
                action = next_action
                self.seen["sarsa_stored"] += 1
            else:
                action = _act(policy, eps, tau, self.softmax, u0, u1)
            greedy = action == _argmax(policy)
            self.seen["explored"] += not greedy
            reward = float(run["cand_reward"][t][action])
            terminated, truncated = bool(run["cand_terminated"][t][action]), bool(run["cand_truncated"][t][action])
            done = terminated or truncated
            next_rows = tuple(int(r) for r in run["cand_rows"][t][action][: self.tilings])
            if not done:  # the recorded step moved the cart this way: the replay chose the step's action
                np.testing.assert_array_equal(run["post_env"][t], run["cand_env"][t][action], err_msg=f"{t}")
                assert tuple(run["post_rows"][t][: self.tilings]) == next_rows
            else:
                assert run["post_time"][t] == 0  # restarted
            self.seen["terminated"] += terminated
            self.seen["truncated"] += truncated and not terminated
            cut = terminated  # bootstrap_terminal is off

            # V(s') of the table this step updates.
            values_a = self.value(self.qa, next_rows)
            table, values, other, policy_next = self.qa, values_a, None, values_a
            if self.qb is not None:
                values_b = self.value(self.qb, next_rows)
                learn_a = coin < 0.5
                self.seen["coin_a" if learn_a else "coin_b"] += 1
                table = self.qa if learn_a else self.qb
                values, other = (values_a, values_b) if learn_a else (values_b, values_a)
                policy_next = _add(values_a, values_b)
            sarsa_action = _act(policy_next, eps, tau, self.softmax, nu0, nu1)
            if self.algorithm == "q_learning":
                boot = max(values)
            elif self.algorithm == "sarsa":
                boot = values[sarsa_action]
            elif self.algorithm == "expected_sarsa":
                probs = _probs(policy_next, eps, tau, self.softmax)
                boot = probs[0] * values[0] + probs[1] * values[1]
            else:
                boot = other[_argmax(values)]
            seen = reward
            if self.w_x or self.w_theta:  # F = γ Φ(s') − Φ(s), Φ(s') = 0 past termination
                x, theta = float(run["x"][t]), float(run["theta"][t])
                x2, theta2 = float(run["cand_env"][t][action][0]), float(run["cand_env"][t][action][2])
                phi = -(self.w_x * x * x + self.w_theta * theta * theta)
                phi_next = 0.0 if cut else -(self.w_x * x2 * x2 + self.w_theta * theta2 * theta2)
                seen = reward + (gamma * phi_next - phi)
            target = seen + gamma * boot * (0.0 if cut else 1.0)
            step = alpha / self.tilings  # each tiling's entry moves by (α / T)(target − Q)

            if self.n > 1:  # n-step: the oldest pending transition once its window is full, all at the end
                pending.append((rows, action, seen))
                returns = [target]  # newest first: G_0 = target, G_k = r_k + γ G_{k-1}
                for _, _, r in reversed(pending[:-1]):
                    returns.append(r + gamma * returns[-1])
                if done:
                    for i, (p_rows, p_action, _) in enumerate(pending):
                        self.update(table, p_rows, p_action, returns[len(pending) - 1 - i], step)
                    self.seen["flush_end"] += len(pending) > 1
                    pending = []
                elif len(pending) == self.n:
                    p_rows, p_action, _ = pending.pop(0)
                    self.update(table, p_rows, p_action, returns[self.n - 1], step)
            elif self.lam > 0:  # replacing traces, the last K steps' pairs
                on_policy = self.algorithm in ("sarsa", "expected_sarsa")
                decay = gamma * self.lam * (1.0 if (on_policy or greedy) else 0.0)
                self.seen["cuts"] += decay == 0.0 and bool(traces)
                older = []
                for p_rows, p_action, w in traces:
                    same = p_rows == rows and p_action == action
                    self.seen["replaced"] += same and w > 0
                    older.append((p_rows, p_action, 0.0 if same else w * decay))
                self.seen["dropped"] += any(w > 0 for _, _, w in older[self.K - 1 :])
                error = target - self.value(table, rows)[action]
                self.update(table, rows, action, target, step)
                for p_rows, p_action, w in older[: self.K - 1]:
                    if w > 0:
                        self.seen["trace_updates"] += 1
                        for r in p_rows:
                            table[r, p_action] = table[r, p_action] + step * error * w
                traces = [] if done else [(rows, action, 1.0), *older[: self.K - 1]]
            else:
                self.update(table, rows, action, target, step)

            next_action = sarsa_action if (self.algorithm == "sarsa" and not done) else -1
            assert next_action == int(run["post_next_action"][t]), (self.name, t)
            expected_rows = tuple(int(r) for r in run["post_rows"][t][: self.tilings])
        self.steps = T


@pytest.fixture(scope="module")
def replay(recorded):
    """Agent name -> its :class:`Replay` (computed once, on first use)."""
    return functools.cache(lambda name: Replay(name, recorded[name]))


@pytest.mark.parametrize("name", list(AGENTS))
def test_training_equals_the_python_loop(recorded, replay, name):
    """A short real training run's final table(s) are those of a plain Python loop over its transitions."""
    r = replay(name)
    run = recorded[name]
    assert r.steps == len(run["active"]) > 200
    assert int(run["episodes"]) == settings(name)["max_episodes"]
    # The table: Q_A, then (in a batch with double Q) Q_B, or padding left at q_init for the others.
    half = len(r.qa)
    tables = [("Q_A", run["q_table"][:half], r.qa)]
    if int(run["shapes_tables"]) == 2:
        q_b = r.qb if r.qb is not None else np.full_like(r.qa, settings(name).get("q_init", 0.0))
        tables.append(("Q_B", run["q_table"][half:], q_b))
    assert sum(len(t[1]) for t in tables) == len(run["q_table"])
    for what, got, want in tables:
        if settings(name).get("exploration") == "softmax":  # XLA's exp vs NumPy's: an ulp or two
            np.testing.assert_allclose(got, want, rtol=RTOL, atol=RTOL, err_msg=what)
        else:
            np.testing.assert_array_equal(got, want, err_msg=what)
    assert np.count_nonzero(r.qa != settings(name).get("q_init", 0.0)) >= 10  # it learned something


def test_the_runs_cover_what_they_claim(recorded, replay):
    """The recorded runs exercise terminations, truncations, exploration, both coins, n-step flushes and trace cuts."""
    seen = {n: replay(n).seen for n in AGENTS}
    for name, s in seen.items():
        ends = s["terminated"] + s["truncated"]
        assert ends == settings(name)["max_episodes"] and s["explored"] >= 10, (name, s)
    for name, s in ((n, seen[n]) for n in (*ONE_STEP, *MULTI_STEP)):
        assert s["truncated"] >= 3 and s["explored"] >= 10, (name, s)  # truncations bootstrap: every rule sees them
        if name not in ("tilings", "softmax_sarsa", "softmax_expected_sarsa"):  # these learn to last 15 steps
            assert s["terminated"] >= 5, (name, s)
    for name in ("n_step", "n_step_sarsa"):  # every episode's end flushes several pending transitions
        assert seen[name]["flush_end"] == settings(name)["max_episodes"], seen[name]
    assert seen["double_q"]["coin_a"] > 100 and seen["double_q"]["coin_b"] > 100
    for name in ("sarsa", "softmax_sarsa", "n_step_sarsa", "lambda_sarsa"):
        assert seen[name]["sarsa_stored"] > 200, name
    assert seen["lambda_q"]["cuts"] > 10 and seen["lambda_q"]["trace_updates"] > 500
    assert seen["lambda_sarsa"]["cuts"] == 0 and seen["lambda_sarsa"]["trace_updates"] > 500
    for name in ("lambda_q", "lambda_sarsa"):  # pairs revisited within their trace, traces past K dropped
        assert seen[name]["replaced"] > 10 and seen[name]["dropped"] > 0, seen[name]
    assert int(recorded["lambda_q"]["shapes_history"]) == 13  # K: (0.99 · 0.7)^13 <= 1%
    assert int(recorded["lambda_k1"]["shapes_history"]) == 1 and seen["lambda_k1"]["trace_updates"] == 0
    assert int(recorded["lambda_k64"]["shapes_history"]) == 64
    for name in ("lambda_k64", "lambda_k64_tilings"):  # episodes past 64 steps: the trace full, its oldest dropped
        assert seen[name]["dropped"] > 0 and seen[name]["trace_updates"] > 1000, seen[name]
    assert int(recorded["tilings_16"]["shapes_tilings"]) == 16
    assert int(recorded["n_step_16"]["shapes_history"]) == 16 and seen["n_step_16"]["flush_end"] > 0


def test_softmax_exp_probe(recorded):
    """XLA's float64 exp agrees with NumPy's to 1e-15 relative (the softmax agents' tolerance rests on it)."""
    x = -np.linspace(0.0, 30.0, 3001)
    np.testing.assert_allclose(recorded["probe"]["exp"], np.exp(x), rtol=1e-15, atol=0)


# --------------------------------------------------------------------------------------------
# 1 (continued). Targets against rlax on the recorded transitions.


def _recorded_transitions(run, algorithm):
    """Per step of a one-tiling ε-greedy agent's run: the action (the documented rule on the
    recorded table values, checked against the cart's motion), and its outcome."""
    steps = len(run["active"])
    out = {k: [] for k in ("a", "r", "terminated", "truncated", "q_next", "qb_next", "a_next")}
    stored = -1
    for t in range(steps):
        eps = float(run["epsilon"][t])
        u0, u1, _, nu0, nu1 = (float(x) for x in run["u"][t])
        policy = list(run["qa"][t]) if algorithm != "double_q" else list(run["qa"][t] + run["qb"][t])
        a = stored if stored >= 0 else _act(policy, eps, 1.0, False, u0, u1)
        terminated, truncated = bool(run["cand_terminated"][t][a]), bool(run["cand_truncated"][t][a])
        if not (terminated or truncated):
            np.testing.assert_array_equal(run["post_env"][t], run["cand_env"][t][a])
        q_next, qb_next = run["qa_next"][t][a], run["qb_next"][t][a]
        policy_next = list(q_next) if algorithm != "double_q" else list(q_next + qb_next)
        a_next = _act(policy_next, eps, 1.0, False, nu0, nu1)
        stored = a_next if (algorithm == "sarsa" and not (terminated or truncated)) else -1
        assert stored == int(run["post_next_action"][t])
        for k, v in dict(a=a, r=run["cand_reward"][t][a], terminated=terminated, truncated=truncated,
                         q_next=q_next, qb_next=qb_next, a_next=a_next).items():  # fmt: skip
            out[k].append(v)
    return {k: np.asarray(v) for k, v in out.items()}


@pytest.mark.parametrize("algorithm", ["q_learning", "sarsa", "expected_sarsa", "double_q"])
def test_recorded_updates_are_rlax_td_errors(rlax, recorded, algorithm):
    """On recorded CartPole transitions, trainer.step's own update is α × rlax's TD error, step by step."""
    import distrax

    run = recorded[algorithm]
    tr = _recorded_transitions(run, algorithm)
    n = len(tr["a"])
    coin_a = run["u"][:, 2] < 0.5 if algorithm == "double_q" else np.ones(n, bool)
    q_tm1 = np.where(coin_a[:, None], run["qa"], run["qb"])  # the table the step updates
    q_t = np.where(coin_a[:, None], tr["q_next"], tr["qb_next"])
    other = np.where(coin_a[:, None], tr["qb_next"], tr["q_next"])
    post = np.where(coin_a[:, None], run["qa_post"], run["qb_post"])
    discount = GAMMA * (1.0 - tr["terminated"])
    with jax.enable_x64(True):
        args = [jnp.asarray(x) for x in (q_tm1, tr["a"], tr["r"], discount, q_t)]
        if algorithm == "q_learning":
            want = jax.vmap(rlax.q_learning)(*args)
        elif algorithm == "sarsa":
            want = jax.vmap(rlax.sarsa)(*args, jnp.asarray(tr["a_next"]))
        elif algorithm == "expected_sarsa":
            probs = jax.vmap(lambda q, e: distrax.EpsilonGreedy(q, e).probs)(q_t, jnp.asarray(run["epsilon"]))
            want = jax.vmap(rlax.expected_sarsa)(*args, probs)
        else:
            want = jax.vmap(rlax.double_q_learning)(*args[:4], jnp.asarray(other), jnp.asarray(q_t))
        ours = jax.vmap(_ours_td_error, in_axes=(None, 0, 0, 0, 0, 0, 0, 0, 0, None, None))(
            jnp.int32(ALGORITHMS.index(algorithm)), jnp.asarray(q_tm1), jnp.asarray(tr["a"]), jnp.asarray(tr["r"]),
            jnp.asarray(tr["terminated"]), jnp.asarray(q_t), jnp.asarray(other), jnp.asarray(tr["a_next"]),
            jnp.asarray(run["epsilon"]), 1.0, jnp.int32(0),
        )  # fmt: skip
    want = np.asarray(want)
    np.testing.assert_allclose(np.asarray(ours), want, rtol=RTOL, atol=RTOL)
    rows = np.arange(n)
    np.testing.assert_allclose(post[rows, tr["a"]], q_tm1[rows, tr["a"]] + run["alpha"] * want, rtol=RTOL, atol=RTOL)
    np.testing.assert_array_equal(post[rows, 1 - tr["a"]], q_tm1[rows, 1 - tr["a"]])  # the other action untouched
    if algorithm == "double_q":  # and the table the coin did not pick is untouched
        untouched = np.where(coin_a[:, None], run["qb_post"], run["qa_post"])
        np.testing.assert_array_equal(untouched, np.where(coin_a[:, None], run["qb"], run["qa"]))
    assert tr["truncated"].sum() >= 3 and tr["terminated"].sum() >= 5  # both bootstraps: through and cut


def test_recorded_n_step_returns_are_rlax(rlax, recorded):
    """On recorded CartPole episodes, n_step_returns (n = 3) with the run's own bootstrap values is rlax's."""
    run = recorded["n_step"]
    tr = _recorded_transitions(run, "q_learning")
    ends = np.flatnonzero(tr["terminated"] | tr["truncated"])
    v = tr["q_next"].max(axis=1)  # V(s_{t+1}) as read on step t
    starts = np.concatenate([[0], ends[:-1] + 1])
    reference = jax.jit(rlax.n_step_bootstrapped_returns, static_argnums=3)
    ours, want = [], []
    with jax.enable_x64(True):
        for start, end in zip(starts, ends, strict=True):
            r, values, terminated = tr["r"][start : end + 1], v[start : end + 1], bool(tr["terminated"][end])
            discount = np.full(end + 1 - start, GAMMA)
            discount[-1] = 0.0 if terminated else GAMMA
            want.append(np.asarray(reference(jnp.asarray(r), jnp.asarray(discount), jnp.asarray(values), 3)))
            ours.append(_windows(r, values, terminated, 3))
        ours = np.asarray(_n_step_windows(*(np.concatenate(c) for c in zip(*ours, strict=True)), 3))
    np.testing.assert_allclose(ours, np.concatenate(want), rtol=RTOL, atol=RTOL)
    assert len(ours) > 200 and len(ends) == settings("n_step")["max_episodes"]
    assert tr["truncated"][ends].sum() >= 3 and tr["terminated"][ends].sum() >= 3


# --------------------------------------------------------------------------------------------
# 3. Known answers: a cliff MDP.

# State 0 chooses the edge (action 0: a corridor of EDGE states along a cliff) or the safe way
# (action 1: SAFE states, no cliff). Every move costs 1. On the edge, action 0 walks on and
# action 1 falls (reward −CLIFF, the episode ends); on the safe way action 0 walks on and action
# 1 stays put. The last state's action 0 reaches the goal (the episode ends).
EDGE, SAFE, CLIFF, CLIFF_EPSILON = 3, 5, 20.0, 0.2
CLIFF_STATES = 1 + EDGE + SAFE


def _cliff():
    """The cliff MDP's (next state, reward, terminal) per (state, action), shapes (states, 2)."""
    nxt = np.zeros((CLIFF_STATES, 2), np.int32)
    reward = np.full((CLIFF_STATES, 2), -1.0)
    terminal = np.zeros((CLIFF_STATES, 2), bool)
    nxt[0] = (1, 1 + EDGE)
    for i in range(EDGE):
        s = 1 + i
        nxt[s, 0] = s + 1 if i + 1 < EDGE else 0
        terminal[s] = (i + 1 == EDGE, True)
        reward[s, 1] = -CLIFF
    for j in range(SAFE):
        s = 1 + EDGE + j
        nxt[s] = (s + 1 if j + 1 < SAFE else 0, s)
        terminal[s, 0] = j + 1 == SAFE
    return nxt, reward, terminal


def _cliff_values() -> tuple[np.ndarray, np.ndarray]:
    """Q* (value iteration, exact here) and Q^π of the ε-greedy policy greedy in its own values
    (policy iteration within ε-greedy policies, each evaluated exactly by a linear solve); γ = 1."""
    nxt, reward, terminal = _cliff()
    q_star = np.zeros((CLIFF_STATES, 2))
    for _ in range(100):
        q_star = reward + np.where(terminal, 0.0, q_star.max(axis=1)[nxt])
    greedy = q_star.argmax(axis=1)
    for _ in range(20):
        pi = np.full((CLIFF_STATES, 2), CLIFF_EPSILON / 2)
        pi[np.arange(CLIFF_STATES), greedy] += 1 - CLIFF_EPSILON
        # Q(s,a) = r(s,a) + Σ_a' π(a'|s') Q(s',a') (0 past the end): (I − P) q = r over (s, a) pairs.
        p = np.zeros((CLIFF_STATES * 2, CLIFF_STATES * 2))
        for s in range(CLIFF_STATES):
            for a in range(2):
                if not terminal[s, a]:
                    p[2 * s + a, 2 * nxt[s, a] : 2 * nxt[s, a] + 2] = pi[nxt[s, a]]
        q_pi = np.linalg.solve(np.eye(2 * CLIFF_STATES) - p, reward.reshape(-1)).reshape(CLIFF_STATES, 2)
        if np.array_equal(q_pi.argmax(axis=1), greedy):
            return q_star, q_pi
        greedy = q_pi.argmax(axis=1)
    raise AssertionError("policy iteration did not settle")


def _learn_cliff(algorithm, key, steps):
    """One agent on the cliff MDP: ε-greedy (``learning.select_action``), SARSA's next action drawn
    on the pre-update table and taken on the next step, ``learning.learn`` with the target of
    ``bootstrap_value`` + ``one_step_target``; step size 1/N(s,a)^0.8 (Robbins-Monro)."""
    nxt, reward, terminal = (jnp.asarray(x) for x in _cliff())
    eps, temp, greedy_exploration = jnp.float32(CLIFF_EPSILON), jnp.float32(1.0), jnp.int32(0)
    learner = learning.Learner(algorithm, jnp.int32(1), jnp.float32(0), jnp.float32(1.0), jnp.int32(1))
    buffer = learning.Buffer(jnp.zeros((1, 1), jnp.int32), jnp.zeros(1, jnp.int32), jnp.zeros(1), jnp.int32(0))

    def body(carry, t):
        q, visits, s, stored = carry
        u = jax.random.uniform(jax.random.fold_in(key, t), (4,))
        values = learning.row_values(q, s)
        a = learning.select_action(u[0], u[1], values, eps, temp, greedy_exploration, False)
        a = jnp.where(stored >= 0, stored, a)
        s2, r, end = nxt[s, a], reward[s, a], terminal[s, a]
        values_next = learning.row_values(q, s2)
        a2 = learning.select_action(u[2], u[3], values_next, eps, temp, greedy_exploration, False)
        probs = learning.policy_probs(values_next, eps, temp, greedy_exploration, False)
        value = learning.bootstrap_value(algorithm, values_next, None, a2, probs)
        target = learning.one_step_target(r, value, jnp.float32(1.0), end)
        visits = visits.at[s, a].add(1)
        step = 1.0 / visits[s, a].astype(jnp.float32) ** 0.8
        greedy = a == agent.greedy_action(values)
        transition = learning.Transition(s[None], a, r, target, greedy, end)
        q, _ = learning.learn(
            q, buffer, transition, learner, step, jnp.bool_(True), jnp.int32(0), n_step=False, traces=False
        )
        stored = jnp.where((algorithm == learning.SARSA) & ~end, a2, -1)
        return (q, visits, jnp.where(end, 0, s2), stored), None

    init = (jnp.zeros((CLIFF_STATES, 2)), jnp.zeros((CLIFF_STATES, 2), jnp.int32), jnp.int32(0), jnp.int32(-1))
    (q, visits, _, _), _ = jax.lax.scan(body, init, jnp.arange(steps))
    return q, visits


CLIFF_SEEDS, CLIFF_STEPS = 16, 100_000
_learn_cliffs = jax.jit(jax.vmap(functools.partial(_learn_cliff, steps=CLIFF_STEPS), in_axes=(None, 0)))


def _cliff_tables(algorithm: str) -> np.ndarray:
    keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.key(77), s))(jnp.arange(CLIFF_SEEDS))
    q, visits = _learn_cliffs(jnp.int32(ALGORITHMS.index(algorithm)), keys)
    assert int(visits.min()) >= 100  # every pair tried, the deep edge too
    return np.asarray(q)  # (seeds, states, 2)


def test_cliff_analytic_values():
    """The cliff MDP's answers are the textbook's: Q* walks the edge, the ε-greedy optimum the safe way."""
    q_star, q_pi = _cliff_values()
    assert q_star[0].tolist() == [-1.0 - EDGE, -1.0 - SAFE]  # the shortest way is along the cliff
    assert q_pi[0, 0] < q_pi[0, 1]  # with ε = 0.2 the edge costs more than the detour
    np.testing.assert_allclose(q_pi[1 + EDGE - 1], [-1.0, -CLIFF])
    np.testing.assert_allclose(q_pi[0, 1], -1.0 - SAFE / (1 - CLIFF_EPSILON / 2))  # each safe step: 1/0.9 moves


def test_cliff_q_learning_learns_q_star_and_sarsa_the_epsilon_greedy_values():
    """Q-learning learns Q* and walks the edge; SARSA learns Q^π_ε and takes the safe way (S&B Example 6.6)."""
    q_star, q_pi = _cliff_values()
    q_learning, sarsa = _cliff_tables("q_learning"), _cliff_tables("sarsa")
    # Q-learning's targets are deterministic here: every seed's table converges to Q*.
    np.testing.assert_allclose(q_learning, np.broadcast_to(q_star, q_learning.shape), atol=0.02)
    # SARSA's targets carry the next action's noise: the mean over seeds to 0.25 (measured ≤ 0.12),
    # each seed to 1.0 (measured ≤ 0.85); Q* is 4.9 away at state 0's edge action.
    np.testing.assert_allclose(sarsa.mean(axis=0), q_pi, atol=0.25)
    np.testing.assert_allclose(sarsa, np.broadcast_to(q_pi, sarsa.shape), atol=1.0)
    assert (q_learning[:, 0].argmax(axis=1) == 0).all()  # along the cliff
    assert (sarsa[:, 0].argmax(axis=1) == 1).all()  # the safe way


def test_cliff_expected_sarsa_learns_the_epsilon_greedy_values():
    """Expected SARSA learns Q^π_ε of the ε-greedy policy, as SARSA does, without its noise."""
    _, q_pi = _cliff_values()
    expected = _cliff_tables("expected_sarsa")
    np.testing.assert_allclose(expected, np.broadcast_to(q_pi, expected.shape), atol=0.01)  # measured ≤ 0.0011
    assert (expected[:, 0].argmax(axis=1) == 1).all()
