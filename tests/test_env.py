"""CartPole parity with Gymnasium: whole trajectories in float64, one step in float32."""

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from gymnasium.wrappers import TimeLimit

from cartq_jax import env
from cartq_jax._struct import replace


def _gym_env(semi_implicit: bool, sutton_barto: bool, max_steps: int) -> gymnasium.Env:
    raw = CartPoleEnv(sutton_barto_reward=sutton_barto)
    raw.kinematics_integrator = "semi-implicit" if semi_implicit else "euler"
    return TimeLimit(raw, max_episode_steps=max_steps)


def _trajectory(start: env.EnvState, actions: jax.Array, params: env.EnvParams):
    def body(state, action):
        _, nxt, reward, terminated, truncated = env.step_env(state, action, params)
        row = jnp.stack([nxt.x, nxt.x_dot, nxt.theta, nxt.theta_dot])
        return nxt, (row, reward, terminated, truncated)

    return jax.lax.scan(body, start, actions)[1]


@pytest.mark.parametrize("semi_implicit", [False, True])
@pytest.mark.parametrize("sutton_barto", [False, True])
def test_whole_trajectories_match_gymnasium_in_float64(semi_implicit, sutton_barto):
    rng = np.random.default_rng(1234)
    with jax.enable_x64(True):
        trajectory = jax.jit(_trajectory)
        for episode in range(60):
            # Every fifth episode has a short time limit so truncation is exercised too.
            max_steps = 15 if episode % 5 == 0 else 500
            params = env.EnvParams(
                semi_implicit=semi_implicit, sutton_barto_reward=sutton_barto, max_steps_in_episode=max_steps
            )
            gym = _gym_env(semi_implicit, sutton_barto, max_steps)
            gym.reset(seed=episode)
            start_vec = np.asarray(gym.unwrapped.state, dtype=np.float64)
            start = env.EnvState(*(jnp.float64(v) for v in start_vec), time=jnp.int32(0))
            actions = rng.integers(0, 2, size=max_steps)
            states, rewards, terminated, truncated = map(np.asarray, trajectory(start, jnp.asarray(actions), params))
            for t, action in enumerate(actions):
                _, gym_reward, gym_term, gym_trunc, _ = gym.step(int(action))
                np.testing.assert_allclose(states[t], gym.unwrapped.state, rtol=0, atol=1e-9)
                assert rewards[t] == gym_reward
                assert (terminated[t], truncated[t]) == (gym_term, gym_trunc), (episode, t)
                if gym_term or gym_trunc:
                    break
            else:
                pytest.fail("episode did not end within its time limit")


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
