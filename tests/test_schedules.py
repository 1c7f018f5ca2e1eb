"""Schedules against their formulas and, where optax has the same schedule, against optax."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from cartq_jax import schedules

EPISODES = np.arange(0, 200_001, 997)


def _values(schedule):
    return np.asarray(jax.vmap(lambda k: schedules.value(schedule, k))(jnp.asarray(EPISODES)))


def test_constant():
    np.testing.assert_array_equal(_values(schedules.constant(0.25)), np.float32(0.25))


def test_linear_is_the_paper_decay():
    got = _values(schedules.linear(1.0, 0.0, 1e-5))
    want = np.maximum(0.0, 1.0 - 1e-5 * EPISODES)
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert got[-1] == 0.0
    ref = optax.linear_schedule(1.0, 0.0, transition_steps=100_000)
    np.testing.assert_allclose(got, [float(ref(k)) for k in EPISODES], atol=1e-6)


@pytest.mark.parametrize(("start", "end", "rate"), [(1.0, 0.05, 0.999), (0.01, 0.5, 1.001)])
def test_exponential_matches_optax(start, end, rate):
    got = _values(schedules.exponential(start, end, rate))
    ref = optax.exponential_decay(start, transition_steps=1, decay_rate=rate, end_value=end)
    np.testing.assert_allclose(got, [float(ref(k)) for k in EPISODES], rtol=2e-5)


def test_log_schedule_formula():
    got = _values(schedules.log(0.1, 25.0))
    want = np.clip(1.0 - np.log10((EPISODES + 1) / 25.0), 0.1, 1.0)
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert got[0] == 1.0 and got[-1] == np.float32(0.1)


def test_mixed_kinds_in_one_vmapped_batch():
    batch = jax.tree.map(
        lambda *xs: np.stack(xs),
        schedules.constant(0.3),
        schedules.linear(1.0, 0.1, 0.01),
        schedules.exponential(1.0, 0.0, 0.5),
        schedules.log(0.1, 25.0),
    )

    got = np.asarray(jax.vmap(schedules.value, in_axes=(0, None))(batch, 10))
    assert got[3] == 1.0  # clipped
    np.testing.assert_allclose(got, [0.3, 0.9, 0.5**10, min(1.0, 1 - np.log10(11 / 25))], rtol=1e-6)


def test_from_spec():
    spec = {"schedule": "exponential", "start": 1.0, "end": 0.1, "rate": 0.9}
    s = schedules.from_spec(spec)
    assert int(s.kind) == schedules.EXPONENTIAL
    np.testing.assert_allclose(s.p, [1.0, 0.1, 0.9])
    assert int(schedules.from_spec(0.5).kind) == schedules.CONSTANT
