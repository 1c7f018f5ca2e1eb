"""Pure-functional CartPole, step for step Gymnasium's ``CartPole-v1``.

A gymnax-style API as free functions: ``reset(key, params)`` and
``step(key, state, action, params)`` with branchless automatic reset. Physics,
operation order and termination rules follow ``gymnasium.envs.classic_control.
cartpole.CartPoleEnv`` exactly, so with ``jax_enable_x64`` whole trajectories
agree with Gymnasium to rounding (see ``tests/test_env.py``).

Every numeric field of :class:`EnvParams` is a traced leaf: a batch of agents
may each have their own physics. Derived quantities (total mass, pole mass times
half-length) are computed from the primary fields on every step, never stored,
so vmapping ``masspole`` cannot leave them stale.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp

from cartq_jax._struct import pytree_dataclass

NUM_ACTIONS = 2
"""Action 0 pushes the cart left, action 1 pushes it right."""

OBS_DIM = 4
"""Observation: cart position (m), cart velocity (m/s), pole angle (rad), pole
angular velocity (rad/s)."""


@pytree_dataclass
class EnvParams:
    """Physics and episode rules; defaults are Gymnasium's CartPole-v1.

    Attributes:
        gravity: Gravitational acceleration, m/s^2.
        masscart: Cart mass, kg.
        masspole: Pole mass, kg.
        length: Half the pole's length, m (Gymnasium's naming).
        force_mag: Magnitude of the push applied by either action, N.
        tau: Integration time step, s.
        theta_threshold_radians: The episode terminates once |theta| exceeds
            this angle (12 degrees).
        x_threshold: The episode terminates once |x| exceeds this position, m.
        max_steps_in_episode: Episodes are truncated after this many steps
            (CartPole-v1's ``TimeLimit``).
        semi_implicit: False: explicit Euler (Gymnasium's default ``"euler"``);
            True: semi-implicit Euler (Gymnasium's other integrator).
        sutton_barto_reward: False: reward 1 on every step, including the
            terminating one. True: 0 per step and -1 on termination.
    """

    gravity: float = 9.8
    masscart: float = 1.0
    masspole: float = 0.1
    length: float = 0.5
    force_mag: float = 10.0
    tau: float = 0.02
    theta_threshold_radians: float = 12 * 2 * math.pi / 360
    x_threshold: float = 2.4
    max_steps_in_episode: int = 500
    semi_implicit: bool = False
    sutton_barto_reward: bool = False


@pytree_dataclass
class EnvState:
    """One cart-pole's state; every field a scalar array.

    Attributes:
        x: Cart position, m.
        x_dot: Cart velocity, m/s.
        theta: Pole angle from upright, rad (positive leans right).
        theta_dot: Pole angular velocity, rad/s.
        time: Steps taken in the current episode, int32.
    """

    x: jax.Array
    x_dot: jax.Array
    theta: jax.Array
    theta_dot: jax.Array
    time: jax.Array


def state_values(state: EnvState) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """The observation ``(x, x_dot, theta, theta_dot)`` as four scalars."""
    return state.x, state.x_dot, state.theta, state.theta_dot


def observation(state: EnvState) -> jax.Array:
    """The observation vector ``(x, x_dot, theta, theta_dot)``, shape (4,)."""
    return jnp.stack(state_values(state))


def reset(key: jax.Array, params: EnvParams = EnvParams()) -> tuple[jax.Array, EnvState]:
    """Start an episode: each state variable uniform in [-0.05, 0.05).

    Args:
        key: A typed PRNG key, consumed here.
        params: Environment parameters (unused by the start distribution, kept
            for the gymnax signature).

    Returns:
        ``(obs, state)`` with ``obs`` of shape (4,).
    """
    del params
    return start_from_uniform(jax.random.uniform(key, (OBS_DIM,)))


def start_from_uniform(u: jax.Array) -> tuple[jax.Array, EnvState]:
    """The start state for four uniform draws ``u`` in [0, 1) (shape (4,), or
    a sequence of four scalars): each state
    variable ``0.1 * u - 0.05``, i.e. uniform in [-0.05, 0.05) as Gymnasium.

    Returns:
        ``(obs, state)`` with ``obs`` of shape (4,).
    """
    x, x_dot, theta, theta_dot = (u[i] * 0.1 - 0.05 for i in range(OBS_DIM))
    state = EnvState(x=x, x_dot=x_dot, theta=theta, theta_dot=theta_dot, time=jnp.int32(0))
    return observation(state), state


def auto_reset(
    done: jax.Array, obs_step: jax.Array, state_step: EnvState, obs_reset: jax.Array, state_reset: EnvState
) -> tuple[jax.Array, EnvState]:
    """Branchless auto-reset: the reset observation and state where ``done``."""
    return jnp.where(done, obs_reset, obs_step), reset_where(done, state_reset, state_step)


def reset_where(done: jax.Array, state_reset: EnvState, state_step: EnvState) -> EnvState:
    """``state_reset`` where ``done``, else ``state_step`` (field by field)."""
    return jax.tree.map(lambda r, s: jnp.where(done, r, s), state_reset, state_step)


def step_env(
    state: EnvState, action: jax.Array, params: EnvParams = EnvParams()
) -> tuple[jax.Array, EnvState, jax.Array, jax.Array, jax.Array]:
    """One transition without automatic reset.

    Args:
        state: Current state.
        action: 0 (push left) or 1 (push right), integer scalar.
        params: Environment parameters.

    Returns:
        ``(obs, next_state, reward, terminated, truncated)``. ``terminated``
        means the pole fell or the cart left the track; ``truncated`` means
        the step limit was reached (both can be true at once).
    """
    total_mass = params.masspole + params.masscart
    polemass_length = params.masspole * params.length
    force = jnp.where(action == 1, params.force_mag, -params.force_mag)
    costheta = jnp.cos(state.theta)
    sintheta = jnp.sin(state.theta)
    # Same operation order as Gymnasium, so float64 trajectories agree to rounding.
    temp = (force + polemass_length * jnp.square(state.theta_dot) * sintheta) / total_mass
    thetaacc = (params.gravity * sintheta - costheta * temp) / (
        params.length * (4.0 / 3.0 - params.masspole * jnp.square(costheta) / total_mass)
    )
    xacc = temp - polemass_length * thetaacc * costheta / total_mass

    euler_x = state.x + params.tau * state.x_dot
    x_dot = state.x_dot + params.tau * xacc
    euler_theta = state.theta + params.tau * state.theta_dot
    theta_dot = state.theta_dot + params.tau * thetaacc
    x = jnp.where(params.semi_implicit, state.x + params.tau * x_dot, euler_x)
    theta = jnp.where(params.semi_implicit, state.theta + params.tau * theta_dot, euler_theta)

    next_state = EnvState(x=x, x_dot=x_dot, theta=theta, theta_dot=theta_dot, time=state.time + 1)
    terminated = (
        (x < -params.x_threshold)
        | (x > params.x_threshold)
        | (theta < -params.theta_threshold_radians)
        | (theta > params.theta_threshold_radians)
    )
    truncated = next_state.time >= params.max_steps_in_episode
    reward = jnp.where(
        params.sutton_barto_reward,
        jnp.where(terminated, -1.0, 0.0),
        1.0,
    ).astype(x.dtype)
    return observation(next_state), next_state, reward, terminated, truncated


def step(
    key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams = EnvParams()
) -> tuple[jax.Array, EnvState, jax.Array, jax.Array, jax.Array, dict[str, Any]]:
    """One transition with branchless automatic reset (gymnax 1.0 contract).

    Args:
        key: A typed PRNG key for the reset draw, consumed here (the reset is
            computed on every step and selected only when the episode ended).
        state: Current state.
        action: 0 or 1.
        params: Environment parameters.

    Returns:
        ``(obs, state, reward, terminated, truncated, info)``. When the episode
        ended, ``obs`` and ``state`` are already the next episode's start;
        ``info["final_observation"]`` is always the transition's own next
        observation (before any reset), shape (4,).
    """
    obs_step, state_step, reward, terminated, truncated = step_env(state, action, params)
    obs_reset, state_reset = reset(key, params)
    obs_next, state_next = auto_reset(terminated | truncated, obs_step, state_step, obs_reset, state_reset)
    return obs_next, state_next, reward, terminated, truncated, {"final_observation": obs_step}
