"""The Q-update against a plain-Python reference; ε-greedy ties and rates."""

import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cartq_jax import agent


def _transitions(n=400, num_states=9, seed=7):
    rng = np.random.default_rng(seed)
    return [
        (int(rng.integers(num_states)), int(rng.integers(2)), float(rng.choice([1.0, -1.0, 0.5])),
         int(rng.integers(num_states)), bool(rng.random() < 0.2))
        for _ in range(n)
    ]  # fmt: skip


def _reference(transitions, num_states, alpha, gamma, bootstrap_terminal):
    q = [[0.0, 0.0] for _ in range(num_states)]
    for s, a, r, s_next, terminated in transitions:
        bootstrap = 0.0 if (terminated and not bootstrap_terminal) else 1.0
        target = r + gamma * max(q[s_next]) * bootstrap
        q[s][a] = q[s][a] + alpha * (target - q[s][a])
    return np.array(q)


def _learn(q, s, a, r, s_next, terminated, alpha, gamma, bootstrap_terminal):
    """One Q-learning update: the TD target from the next row, then the table write."""
    target = agent.td_target(q[s_next], r, terminated, gamma, bootstrap_terminal)
    return agent.q_update(q, s, a, target, alpha)


def _jax_updates(transitions, num_states, alpha, gamma, bootstrap_terminal):
    with jax.enable_x64(True):
        columns = [jnp.asarray(c) for c in zip(*transitions, strict=True)]

        def body(q, t):
            s, a, r, s_next, terminated = t
            return _learn(q, s, a, r, s_next, terminated, alpha, gamma, bootstrap_terminal), None

        q, _ = jax.lax.scan(body, agent.init_q_table(num_states), columns)
        assert q.dtype == jnp.float64
        return np.asarray(q)


_EXACT_SCRIPT = """
import numpy as np
from tests.test_agent import _jax_updates, _reference, _transitions
for bootstrap_terminal in (False, True):
    t = _transitions()
    np.testing.assert_array_equal(_jax_updates(t, 9, 0.3, 0.9, bootstrap_terminal),
                                  _reference(t, 9, 0.3, 0.9, bootstrap_terminal))
print("exact")
"""


def test_update_equals_python_loop_exactly_in_float64():
    # With FMA instructions off, XLA cannot fuse multiply-adds: every rounding
    # is the plain loop's, so the tables must be identical.
    env = {**os.environ, "XLA_FLAGS": "--xla_cpu_max_isa=AVX", "JAX_PLATFORMS": "cpu"}
    root = pathlib.Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", _EXACT_SCRIPT], env=env, cwd=root, capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "exact", out.stderr[-2000:]


@pytest.mark.parametrize("bootstrap_terminal", [False, True])
def test_update_equals_python_loop_to_rounding_with_fma(bootstrap_terminal):
    t = _transitions()
    got = _jax_updates(t, 9, 0.3, 0.9, bootstrap_terminal)
    np.testing.assert_allclose(got, _reference(t, 9, 0.3, 0.9, bootstrap_terminal), rtol=1e-14, atol=0)


def test_truncation_bootstraps_but_termination_does_not():
    q = jnp.array([[0.0, 0.0], [2.0, 5.0]])
    no_cut = _learn(q, 0, 1, 1.0, 1, False, 1.0, 0.5, False)
    cut = _learn(q, 0, 1, 1.0, 1, True, 1.0, 0.5, False)
    tutorial = _learn(q, 0, 1, 1.0, 1, True, 1.0, 0.5, True)
    assert float(no_cut[0, 1]) == 1.0 + 0.5 * 5.0
    assert float(cut[0, 1]) == 1.0
    assert float(tutorial[0, 1]) == 1.0 + 0.5 * 5.0


def test_out_of_table_row_leaves_the_table_unchanged():
    q = jnp.arange(6.0).reshape(3, 2)
    np.testing.assert_array_equal(_learn(q, 3, 0, 1.0, 1, False, 0.5, 0.9, False), q)


def test_greedy_ties_go_to_the_lowest_action():
    assert int(agent.greedy_action(jnp.array([0.0, 0.0]))) == 0
    assert int(agent.greedy_action(jnp.array([1.0, 3.0]))) == 1
    rows = jnp.array([[0.0, 0.0], [2.0, -1.0], [1.0, 3.0], [-5.0, -5.0]])
    want = np.argmax(np.asarray(rows), axis=1)  # NumPy's rule: first maximum
    np.testing.assert_array_equal(jax.vmap(agent.greedy_action)(rows), want)
    # As scalars from the table (the training loop's form), the same actions.
    table = rows
    picked = jax.vmap(lambda r: agent.greedy_action(tuple(table[r, a] for a in range(2))))(jnp.arange(4))
    np.testing.assert_array_equal(picked, want)


def test_epsilon_greedy_rates():
    row = jnp.array([0.0, 1.0])
    for i, eps in enumerate((0.0, 0.3, 1.0)):
        keys = jax.random.split(jax.random.key(i), 20_000)
        actions = np.asarray(jax.vmap(agent.epsilon_greedy, in_axes=(0, None, None))(keys, row, eps))
        # Greedy is 1; exploring picks 0 half the time.
        assert abs((actions == 0).mean() - eps / 2) < 0.015
