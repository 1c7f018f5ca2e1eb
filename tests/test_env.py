"""CartPole parity with Gymnasium: whole trajectories in float64, one step in float32."""

from typing import NamedTuple

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from gymnasium.wrappers import TimeLimit

from cartq_jax import env
from cartq_jax._struct import replace

_HORIZON = 500
"""Every trajectory is scanned over this many actions (padded past the episode's
end), so one compiled scan serves every whole-trajectory test: the parameters are
traced, only their structure and the action count key the jit cache."""

_PARITY_ATOL = 1e-9
"""Float64 states must agree with Gymnasium to this, at every step of an episode."""

_IGNORED_ATOL = 1e-6
"""A JAX env ignoring a parameter must miss Gymnasium by more than this (1000x the
parity tolerance) for the parameter's test to have teeth."""


def _gym_env(semi_implicit: bool, sutton_barto: bool, max_steps: int, **physics: float) -> gymnasium.Env:
    raw = CartPoleEnv(sutton_barto_reward=sutton_barto)
    raw.kinematics_integrator = "semi-implicit" if semi_implicit else "euler"
    for name, value in physics.items():
        assert hasattr(raw, name), name
        setattr(raw, name, value)
    # Gymnasium derives these once in __init__; recompute them (gymnax forgets to).
    raw.total_mass = raw.masspole + raw.masscart
    raw.polemass_length = raw.masspole * raw.length
    return TimeLimit(raw, max_episode_steps=max_steps)


def _trajectory(start: env.EnvState, actions: jax.Array, params: env.EnvParams):
    def body(state, action):
        _, nxt, reward, terminated, truncated = env.step_env(state, action, params)
        row = jnp.stack([nxt.x, nxt.x_dot, nxt.theta, nxt.theta_dot])
        return nxt, (row, reward, terminated, truncated)

    return jax.lax.scan(body, start, actions)[1]


_jit_trajectory = jax.jit(_trajectory)


class _Episode(NamedTuple):
    """One Gymnasium episode: its start, the actions taken and, per step, the
    next state, reward, terminated and truncated."""

    start: np.ndarray
    actions: np.ndarray
    states: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray


def _random_policy(rng: np.random.Generator):
    return lambda state: rng.integers(2)


def _leaning_policy(rng: np.random.Generator, lean: float):
    """Holds the pole near ``lean`` rad (one action in ten random), so the cart
    accelerates steadily that way and, within ~100 steps, can leave a short track."""

    def act(state):
        if rng.random() < 0.1:
            return rng.integers(2)
        _, _, theta, theta_dot = state
        return theta + 0.5 * theta_dot > lean

    return act


def _gym_episode(gym: gymnasium.Env, seed: int, policy) -> _Episode:
    gym.reset(seed=seed)
    start = np.array(gym.unwrapped.state, dtype=np.float64)
    actions, steps = [], []
    while True:
        action = int(policy(gym.unwrapped.state))
        _, reward, terminated, truncated, _ = gym.step(action)
        actions.append(action)
        steps.append((np.array(gym.unwrapped.state, dtype=np.float64), reward, terminated, truncated))
        if terminated or truncated:
            break
        assert len(actions) < _HORIZON, "episode did not end within its time limit"
    states, rewards, terminated, truncated = (np.array(column) for column in zip(*steps, strict=True))
    return _Episode(start, np.array(actions), states, rewards, terminated, truncated)


def _jax_episode(episode: _Episode, params: env.EnvParams) -> _Episode:
    """JAX from the same start under the same actions, cut to the episode's length.

    Call inside ``jax.enable_x64(True)``.
    """
    n = len(episode.actions)
    actions = np.zeros(_HORIZON, dtype=np.int32)
    actions[:n] = episode.actions
    start = env.EnvState(*(jnp.float64(v) for v in episode.start), time=jnp.int32(0))
    out = (np.asarray(a)[:n] for a in _jit_trajectory(start, jnp.asarray(actions), params))
    return _Episode(episode.start, episode.actions, *out)


def _assert_same_episode(ours: _Episode, gym: _Episode, atol: float, label: str) -> None:
    np.testing.assert_allclose(ours.states, gym.states, rtol=0, atol=atol, err_msg=label)
    np.testing.assert_array_equal(ours.rewards, gym.rewards, err_msg=label)
    np.testing.assert_array_equal(ours.terminated, gym.terminated, err_msg=label)
    np.testing.assert_array_equal(ours.truncated, gym.truncated, err_msg=label)


def _same_episode(ours: _Episode, gym: _Episode, atol: float) -> bool:
    try:
        _assert_same_episode(ours, gym, atol, "")
    except AssertionError:
        return False
    return True


@pytest.mark.parametrize("semi_implicit", [False, True])
@pytest.mark.parametrize("sutton_barto", [False, True])
def test_whole_trajectories_match_gymnasium_in_float64(semi_implicit, sutton_barto):
    rng = np.random.default_rng(1234)
    with jax.enable_x64(True):
        for episode in range(60):
            # Every fifth episode has a short time limit so truncation is exercised too.
            max_steps = 15 if episode % 5 == 0 else 500
            params = env.EnvParams(
                semi_implicit=semi_implicit, sutton_barto_reward=sutton_barto, max_steps_in_episode=max_steps
            )
            gym = _gym_episode(_gym_env(semi_implicit, sutton_barto, max_steps), episode, _random_policy(rng))
            _assert_same_episode(_jax_episode(gym, params), gym, _PARITY_ATOL, f"episode {episode}")


_THRESHOLDS = ("theta_threshold_radians", "x_threshold")
"""Parameters that change only when an episode ends, not the dynamics."""

_PHYSICS_AWAY_FROM_DEFAULTS = [
    pytest.param({"gravity": 12.0}, id="gravity=12"),
    pytest.param({"gravity": 3.7}, id="gravity=3.7"),
    pytest.param({"masscart": 2.5}, id="masscart=2.5"),
    pytest.param({"masspole": 0.5}, id="masspole=0.5"),
    pytest.param({"length": 0.25}, id="length=0.25"),
    pytest.param({"length": 1.0}, id="length=1"),
    pytest.param({"force_mag": 5.0}, id="force_mag=5"),
    pytest.param({"force_mag": 20.0}, id="force_mag=20"),
    pytest.param({"tau": 0.01}, id="tau=0.01"),
    pytest.param({"tau": 0.04}, id="tau=0.04"),
    pytest.param({"theta_threshold_radians": 0.1}, id="theta_threshold=0.1"),
    pytest.param({"theta_threshold_radians": 0.3}, id="theta_threshold=0.3"),
    pytest.param({"x_threshold": 1.0}, id="x_threshold=1"),
    pytest.param(
        {
            "gravity": 11.0,
            "masscart": 1.5,
            "masspole": 0.3,
            "length": 0.75,
            "force_mag": 15.0,
            "tau": 0.025,
            "theta_threshold_radians": 0.25,
            "x_threshold": 1.5,
        },
        id="all-at-once",
    ),
]


@pytest.mark.parametrize("semi_implicit", [False, True])
@pytest.mark.parametrize("physics", _PHYSICS_AWAY_FROM_DEFAULTS)
def test_whole_trajectories_match_gymnasium_away_from_default_physics(physics, semi_implicit):
    rng = np.random.default_rng(4321)
    episodes, ignored_misses, left_track, fell = 20, 0, 0, 0
    with jax.enable_x64(True):
        for episode in range(episodes):
            sutton_barto = episode % 3 == 0
            if episode % 2 == 0:
                max_steps, policy = 500, _random_policy(rng)
            else:
                # Short limit: an unstable plant under fixed actions amplifies ulp-level
                # differences (sin, cos, fused multiply-adds) exponentially; over 100
                # steps they stay far below the parity tolerance.
                max_steps, policy = 100, _leaning_policy(rng, 0.1 if episode % 4 == 1 else -0.1)
            base = env.EnvParams(
                semi_implicit=semi_implicit, sutton_barto_reward=sutton_barto, max_steps_in_episode=max_steps
            )
            raw_gym = _gym_env(semi_implicit, sutton_barto, max_steps, **physics)
            gym = _gym_episode(raw_gym, episode, policy)
            label = f"{physics} episode {episode}"
            _assert_same_episode(_jax_episode(gym, replace(base, **physics)), gym, _PARITY_ATOL, label)

            # What a JAX env that ignored the parameters would have produced.
            ignored_misses += not _same_episode(_jax_episode(gym, base), gym, _IGNORED_ATOL)
            x, _, theta, _ = gym.states[-1]
            if gym.terminated[-1]:
                left_track += abs(x) > raw_gym.unwrapped.x_threshold
                fell += abs(theta) > raw_gym.unwrapped.theta_threshold_radians

    if set(physics) - set(_THRESHOLDS):
        # Dynamics: every episode's trajectory moves away from the default one.
        assert ignored_misses == episodes
    else:
        assert ignored_misses >= 3
    if "x_threshold" in physics:
        assert left_track >= 3
    if "theta_threshold_radians" in physics:
        assert fell >= 3


@pytest.mark.parametrize("semi_implicit", [False, True])
def test_one_step_matches_gymnasium_in_float32(semi_implicit):
    rng = np.random.default_rng(0)
    params = env.EnvParams(semi_implicit=semi_implicit)
    step = jax.jit(env.step_env)
    gym = _gym_env(semi_implicit, False, 500).unwrapped
    for _ in range(300):
        vec = rng.uniform([-2.4, -3, -0.2, -3], [2.4, 3, 0.2, 3]).astype(np.float32)
        action = int(rng.integers(2))
        state = env.EnvState(*(jnp.float32(v) for v in vec), time=jnp.int32(0))
        obs, _, reward, terminated, _ = step(state, action, params)
        gym.state = vec.astype(np.float64)
        gym.steps_beyond_terminated = None
        gym_obs, gym_reward, gym_term, _, _ = gym.step(action)
        assert obs.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(obs), gym_obs, rtol=1e-5, atol=1e-5)
        assert float(reward) == gym_reward
        assert bool(terminated) == gym_term


def test_derived_masses_follow_vmapped_masspole():
    masspoles = jnp.array([0.1, 0.5, 1.0])
    params = env.EnvParams()
    state = env.EnvState(*(jnp.float32(v) for v in (0.0, 0.0, 0.1, 0.0)), time=jnp.int32(0))
    _, nxt, *_ = jax.vmap(lambda mp: env.step_env(state, 1, replace(params, masspole=mp)))(masspoles)
    for i, mp in enumerate(np.asarray(masspoles)):
        gym = CartPoleEnv()
        gym.masspole = float(mp)
        gym.total_mass = gym.masspole + gym.masscart
        gym.polemass_length = gym.masspole * gym.length
        gym.reset(seed=0)
        gym.state = np.array([0.0, 0.0, 0.1, 0.0])
        gym.step(1)
        np.testing.assert_allclose(float(nxt.theta_dot[i]), gym.state[3], rtol=1e-5)


def test_step_auto_resets_and_reports_the_final_observation():
    params = env.EnvParams()
    # Far past the angle threshold: the next step terminates.
    state = env.EnvState(*(jnp.float32(v) for v in (0.0, 0.0, 0.5, 0.0)), time=jnp.int32(7))
    key = jax.random.key(3)
    obs, nxt, reward, terminated, truncated, info = jax.jit(env.step)(key, state, 0, params)
    assert bool(terminated) and not bool(truncated) and float(reward) == 1.0
    assert float(info["final_observation"][2]) > 0.5 * 0.99
    assert int(nxt.time) == 0
    np.testing.assert_array_equal(np.abs(np.asarray(obs)) <= 0.05, True)
    reset_obs, _ = env.reset(jax.random.key(3), params)
    # Equal up to a fused multiply-add in the compiled step.
    np.testing.assert_allclose(np.asarray(obs), np.asarray(reset_obs), rtol=0, atol=1e-8)


def test_truncation_at_step_limit_without_termination():
    params = env.EnvParams(max_steps_in_episode=3)
    state = env.EnvState(*(jnp.float32(0.0) for _ in range(4)), time=jnp.int32(2))
    _, nxt, _, terminated, truncated, info = env.step(jax.random.key(0), state, 1, params)
    assert bool(truncated) and not bool(terminated)
    assert int(nxt.time) == 0
    # The final observation is the un-reset state: one push right from rest.
    assert float(info["final_observation"][1]) > 0.1


def test_reset_is_uniform_in_gymnasium_range():
    keys = jax.random.split(jax.random.key(0), 2000)
    obs, state = jax.vmap(env.reset)(keys)
    obs = np.asarray(obs)
    assert obs.shape == (2000, 4)
    assert obs.min() >= -0.05 and obs.max() < 0.05
    np.testing.assert_allclose(obs.mean(axis=0), 0.0, atol=0.003)
    assert np.all(np.asarray(state.time) == 0)
