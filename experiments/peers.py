"""Reference (non-cartq_jax) contenders of the tabular Q-learning throughput benchmark.

Every contender runs the same workload: ``agents`` independent tabular Q-learning
agents on CartPole-v1, ``steps`` environment transitions each.

Per agent (the seed paper's setting):

* observation (float32, as Gymnasium hands it over) discretized per dimension with
  ``np.digitize(obs_d, np.linspace(low_d, high_d, 10))`` -> 11 bins (0..10), bounds
  x +-2.4, x_dot +-4, theta +-0.2095, theta_dot +-4; flat state index in C order
  ``((i0*11 + i1)*11 + i2)*11 + i3``;
* float32 Q-table of shape ``(11**4, 2)``, zeros; alpha = 0.1, gamma = 0.99;
* epsilon-greedy, ``eps = max(0, 1 - 1e-5 * finished_episodes)``; explore if
  ``uniform < eps`` (random action 0/1), else argmax with ties -> action 0;
* ``Q[s,a] += alpha * (r + gamma * max Q[s'] * (1 - terminated) - Q[s,a])``,
  evaluated in float32 arithmetic (what NumPy 2 does for a float32 table and
  Python-float constants); bootstraps through truncation, not termination;
* episodes truncated at 500 steps, auto-reset with the next state drawn
  uniform(-0.05, 0.05).

Contenders: :func:`paper_loop`, :func:`gymnasium_vector`, :func:`numba_serial`,
:func:`numba_parallel` and :func:`gymnax_cartpole` (gymnax's CartPole stepped by
cartq_jax's own agent functions). Each returns a dict with ``agent_steps_per_s``,
``compile_s``, ``seconds``, ``episodes``, ``mean_return`` (plus ``agent_steps``,
the number of learning transitions timed). gymnasium, numba and gymnax are
optional and imported lazily; only :func:`gymnax_cartpole` imports jax.
"""

from __future__ import annotations

import functools
import math
import time
from types import SimpleNamespace

import numpy as np

N_BINS = 11  # np.digitize against 10 edges gives indices 0..10
N_STATES = N_BINS**4
N_ACTIONS = 2
OBS_LOW = np.array([-2.4, -4.0, -0.2095, -4.0])
OBS_HIGH = -OBS_LOW
EDGES = np.stack([np.linspace(lo, hi, 10) for lo, hi in zip(OBS_LOW, OBS_HIGH, strict=True)])
ALPHA = 0.1
GAMMA = 0.99
EPS_DECAY = 1e-5
MAX_EPISODE_STEPS = 500
RESET_LOW, RESET_HIGH = -0.05, 0.05

CONTENDERS = ("paper-loop", "gymnasium-vector", "numba", "numba-parallel", "gymnax")
"""Every contender here, in the order :data:`CONTENDER_FUNCS` and :data:`MODULES` list them."""


NOT_INSTALLED = "not installed"
"""How the reason of :func:`import_problem` ends when the package itself is
missing (the benchmark skips that contender; any other import failure is a
failure)."""


def import_problem(module: str) -> str | None:
    """None if ``module`` imports, else why not: ``"<module> not installed"``
    (see :data:`NOT_INSTALLED`) if the package itself is missing, else
    ``"<module> import failed: <error>"`` (installed but broken, e.g. a
    dependency of its own missing)."""
    try:
        __import__(module)
    except ModuleNotFoundError as exc:
        if exc.name is not None and module.split(".")[0] == exc.name:
            return f"{module} {NOT_INSTALLED}"
        return f"{module} import failed: {type(exc).__name__}: {exc}"
    except Exception as exc:  # any other import failure: installed, but broken
        return f"{module} import failed: {type(exc).__name__}: {exc}"
    return None


MODULES = {
    "paper-loop": "gymnasium",
    "gymnasium-vector": "gymnasium",
    "numba": "numba",
    "numba-parallel": "numba",
    "gymnax": "gymnax",
}
"""The package each contender needs (and imports lazily)."""


def available() -> dict[str, str | None]:
    """Per contender name: None if runnable, else why not (:func:`import_problem`)."""
    return {c: import_problem(m) for c, m in MODULES.items()}


def agent_seeds(seed: int, agents: int) -> np.ndarray:
    """Deterministic, independent per-agent 32-bit seeds derived from ``seed``."""
    return np.random.SeedSequence(seed).generate_state(agents, dtype=np.uint32)


def _result(agent_steps, seconds, compile_s, episodes, return_sum) -> dict:
    episodes = int(episodes)
    return {
        "agent_steps_per_s": agent_steps / seconds if seconds > 0 else math.inf,
        "compile_s": float(compile_s),
        "seconds": float(seconds),
        "episodes": episodes,
        "mean_return": float(return_sum) / episodes if episodes else math.nan,
        "agent_steps": int(agent_steps),
    }


# --------------------------------------------------------------------------
# 1. The seed paper's method: plain Python loop, one gymnasium env per agent.
# --------------------------------------------------------------------------


def _discretize(obs) -> int:
    s = 0
    for d in range(4):
        s = s * N_BINS + int(np.digitize(obs[d], EDGES[d]))
    return s


def paper_loop(agents: int, steps: int, seed: int = 0) -> dict:
    """Plain Python loop over ``gymnasium.make("CartPole-v1")``, agents one after another."""
    import gymnasium as gym

    seeds = agent_seeds(seed, agents)
    episodes = 0
    return_sum = 0.0
    t0 = time.perf_counter()
    for i in range(agents):
        env = gym.make("CartPole-v1")
        env.action_space.seed(int(seeds[i]))
        rng = np.random.default_rng(int(seeds[i]))
        q = np.zeros((N_STATES, N_ACTIONS), dtype=np.float32)
        obs, _ = env.reset(seed=int(seeds[i]))
        s = _discretize(obs)
        agent_episodes = 0
        ep_return = 0.0
        epsilon = 1.0
        for _ in range(steps):
            a = env.action_space.sample() if rng.random() < epsilon else int(np.argmax(q[s]))
            obs, r, terminated, truncated, _ = env.step(a)
            s2 = _discretize(obs)
            q[s, a] += ALPHA * (r + GAMMA * np.max(q[s2]) * (1 - terminated) - q[s, a])
            ep_return += r
            if terminated or truncated:
                agent_episodes += 1
                return_sum += ep_return
                ep_return = 0.0
                epsilon = max(0.0, 1.0 - EPS_DECAY * agent_episodes)
                obs, _ = env.reset()
                s = _discretize(obs)
            else:
                s = s2
        episodes += agent_episodes
        env.close()
    seconds = time.perf_counter() - t0
    return _result(agents * steps, seconds, 0.0, episodes, return_sum)


# --------------------------------------------------------------------------
# 2. Gymnasium's numpy-vectorized CartPoleVectorEnv + vectorized Q-update.
# --------------------------------------------------------------------------


def _discretize_batch(obs: np.ndarray) -> np.ndarray:
    s = np.zeros(obs.shape[0], dtype=np.intp)
    for d in range(4):
        s = s * N_BINS + np.digitize(obs[:, d], EDGES[d])
    return s


def gymnasium_vector(agents: int, steps: int, seed: int = 0) -> dict:
    """``gymnasium.make_vec(..., vectorization_mode="vector_entry_point")``, numpy Q-update.

    ``steps`` is the number of ``envs.step`` calls. CartPoleVectorEnv autoresets in
    NEXT_STEP mode: the call after a terminated/truncated step ignores the action and
    returns the reset observation; that call is not a transition, so no Q-update is
    made for it and it is not counted in ``agent_steps`` (which is therefore a few
    percent below ``agents * steps``).
    """
    import gymnasium as gym

    t0 = time.perf_counter()
    envs = gym.make_vec("CartPole-v1", num_envs=agents, vectorization_mode="vector_entry_point")
    rng = np.random.default_rng(seed)
    obs, _ = envs.reset(seed=seed)
    q = np.zeros((agents, N_STATES, N_ACTIONS), dtype=np.float32)
    rows = np.arange(agents)
    s = _discretize_batch(obs)
    agent_episodes = np.zeros(agents, dtype=np.int64)
    ep_return = np.zeros(agents, dtype=np.float64)
    return_sum = 0.0
    prev_done = np.zeros(agents, dtype=bool)
    transitions = 0
    for _ in range(steps):
        epsilon = np.maximum(0.0, 1.0 - EPS_DECAY * agent_episodes)
        explore = rng.random(agents) < epsilon
        greedy = q[rows, s, 1] > q[rows, s, 0]  # ties -> action 0
        a = np.where(explore, rng.integers(0, 2, agents), greedy).astype(np.int64)
        obs, r, terminated, truncated, _ = envs.step(a)
        s2 = _discretize_batch(obs)
        live = ~prev_done  # False where this call was the NEXT_STEP reset
        bootstrap = q[rows, s2].max(axis=1) * ~terminated
        td = r + GAMMA * bootstrap - q[rows, s, a]
        q[rows, s, a] += ALPHA * td * live
        ep_return += r  # r is 0 on reset calls
        done = terminated | truncated  # both False on reset calls
        if done.any():
            agent_episodes += done
            return_sum += float(ep_return[done].sum())
            ep_return[done] = 0.0
        transitions += int(live.sum())
        prev_done = done
        s = s2
    seconds = time.perf_counter() - t0
    envs.close()
    return _result(transitions, seconds, 0.0, agent_episodes.sum(), return_sum)


# --------------------------------------------------------------------------
# 3. Numba: physics + discretizer + eps-greedy + Q-update in one tight loop.
#    float64 physics (Gymnasium's internal state dtype), float32 Q-table,
#    observation rounded to float32 before discretizing (as Gymnasium returns it),
#    fastmath off. One per-agent kernel, driven serially or with prange.
# --------------------------------------------------------------------------


def _physics_kernels(numba) -> SimpleNamespace:
    """``cartpole_step``, ``digitize`` and ``state_index`` as numba functions."""
    gravity = 9.8
    masscart = 1.0
    masspole = 0.1
    total_mass = masspole + masscart
    length = 0.5
    polemass_length = masspole * length
    force_mag = 10.0
    tau = 0.02
    theta_threshold = 12 * 2 * math.pi / 360
    x_threshold = 2.4
    n_bins = N_BINS

    @numba.njit(inline="always")
    def cartpole_step(x, x_dot, theta, theta_dot, action):
        # Same expressions, same order as gymnasium's CartPoleEnv.step (euler).
        force = force_mag if action == 1 else -force_mag
        costheta = np.cos(theta)
        sintheta = np.sin(theta)
        temp = (force + polemass_length * (theta_dot * theta_dot) * sintheta) / total_mass
        thetaacc = (gravity * sintheta - costheta * temp) / (
            length * (4.0 / 3.0 - masspole * (costheta * costheta) / total_mass)
        )
        xacc = temp - polemass_length * thetaacc * costheta / total_mass
        x = x + tau * x_dot
        x_dot = x_dot + tau * xacc
        theta = theta + tau * theta_dot
        theta_dot = theta_dot + tau * thetaacc
        terminated = x < -x_threshold or x > x_threshold or theta < -theta_threshold or theta > theta_threshold
        return x, x_dot, theta, theta_dot, terminated

    @numba.njit(inline="always")
    def digitize(value, edges):
        # np.digitize(value, edges) for increasing edges, right=False: the number
        # of edges <= value (counted branch-free).
        i = 0
        for j in range(edges.shape[0]):
            i += edges[j] <= value
        return i

    @numba.njit(inline="always")
    def state_index(x, x_dot, theta, theta_dot, edges):
        # Round to float32 first: the learner sees Gymnasium's float32 observation.
        s = digitize(np.float64(np.float32(x)), edges[0])
        s = s * n_bins + digitize(np.float64(np.float32(x_dot)), edges[1])
        s = s * n_bins + digitize(np.float64(np.float32(theta)), edges[2])
        s = s * n_bins + digitize(np.float64(np.float32(theta_dot)), edges[3])
        return s

    return SimpleNamespace(cartpole_step=cartpole_step, digitize=digitize, state_index=state_index)


def _rng_kernels(numba) -> SimpleNamespace:
    """``seed_rng``, ``uniform01`` and ``reset_draw`` as numba functions.

    numba's np.random: one MT19937 state per thread, the same stream as
    np.random.RandomState(seed) after np.random.seed(seed) (numba has no
    per-thread Generator, hence the legacy API).
    """
    reset_low, reset_high = RESET_LOW, RESET_HIGH

    @numba.njit(inline="always")
    def seed_rng(seed):
        np.random.seed(seed)  # noqa: NPY002

    @numba.njit(inline="always")
    def uniform01():
        return np.random.random()  # noqa: NPY002

    @numba.njit(inline="always")
    def reset_draw():
        return np.random.uniform(reset_low, reset_high)  # noqa: NPY002

    return SimpleNamespace(seed_rng=seed_rng, uniform01=uniform01, reset_draw=reset_draw)


def _agent_kernel(numba, physics: SimpleNamespace, rng: SimpleNamespace):
    """``run_agent(q, steps, seed, edges, eps_decay) -> (episodes, return_sum)``:
    one agent's whole run, as a numba function."""
    cartpole_step, state_index = physics.cartpole_step, physics.state_index
    seed_rng, uniform01, reset_draw = rng.seed_rng, rng.uniform01, rng.reset_draw
    alpha32 = np.float32(ALPHA)
    gamma32 = np.float32(GAMMA)
    reward32 = np.float32(1.0)
    one32 = np.float32(1.0)
    zero32 = np.float32(0.0)
    max_steps = MAX_EPISODE_STEPS

    @numba.njit
    def run_agent(q, steps, seed, edges, eps_decay):
        seed_rng(seed)
        x = reset_draw()
        x_dot = reset_draw()
        theta = reset_draw()
        theta_dot = reset_draw()
        s = state_index(x, x_dot, theta, theta_dot, edges)
        episodes = 0
        return_sum = 0.0
        ep_return = 0.0
        ep_len = 0
        epsilon = 1.0
        for _ in range(steps):
            explore = uniform01() < epsilon
            a = int(uniform01() < 0.5) if explore else int(q[s, 1] > q[s, 0])  # greedy ties -> 0
            x, x_dot, theta, theta_dot, terminated = cartpole_step(x, x_dot, theta, theta_dot, a)
            s2 = state_index(x, x_dot, theta, theta_dot, edges)
            best = max(q[s2, 0], q[s2, 1])
            not_term = zero32 if terminated else one32
            q[s, a] += alpha32 * (reward32 + gamma32 * best * not_term - q[s, a])
            ep_len += 1
            ep_return += 1.0
            if terminated or ep_len >= max_steps:
                episodes += 1
                return_sum += ep_return
                ep_return = 0.0
                ep_len = 0
                epsilon = max(0.0, 1.0 - eps_decay * episodes)
                x = reset_draw()
                x_dot = reset_draw()
                theta = reset_draw()
                theta_dot = reset_draw()
                s = state_index(x, x_dot, theta, theta_dot, edges)
            else:
                s = s2
        return episodes, return_sum

    return run_agent


@functools.cache
def numba_kernels() -> SimpleNamespace:
    """Compile-on-first-call numba functions (numba imported lazily here).

    Returns a namespace with ``cartpole_step(x, x_dot, theta, theta_dot, action)
    -> (x, x_dot, theta, theta_dot, terminated)``, ``digitize(value, edges)``,
    ``state_index(x, x_dot, theta, theta_dot, edges)``, ``run_agent(q, steps, seed,
    edges, eps_decay) -> (episodes, return_sum)``, and the drivers ``run_serial`` /
    ``run_parallel(q, steps, seeds, edges, eps_decay, episodes_out, return_sum_out)``.
    """
    import numba

    physics = _physics_kernels(numba)
    run_agent = _agent_kernel(numba, physics, _rng_kernels(numba))

    def drive(q, steps, seeds, edges, eps_decay, episodes_out, return_sum_out):
        for i in numba.prange(q.shape[0]):  # plain range when not parallel
            e, r = run_agent(q[i], steps, seeds[i], edges, eps_decay)
            episodes_out[i] = e
            return_sum_out[i] = r

    return SimpleNamespace(
        cartpole_step=physics.cartpole_step,
        digitize=physics.digitize,
        state_index=physics.state_index,
        run_agent=run_agent,
        run_serial=numba.njit(drive),
        run_parallel=numba.njit(parallel=True)(drive),
    )


def numba_run(agents: int, steps: int, seed: int = 0, parallel: bool = False):
    """Run the numba workload; returns ``(q, episodes, return_sums)`` per agent.

    Deterministic and identical for ``parallel`` False/True (each agent seeds the
    numba RNG of the thread running it before its first draw).
    """
    k = numba_kernels()
    driver = k.run_parallel if parallel else k.run_serial
    q = np.zeros((agents, N_STATES, N_ACTIONS), dtype=np.float32)
    episodes = np.zeros(agents, dtype=np.int64)
    return_sums = np.zeros(agents, dtype=np.float64)
    seeds = agent_seeds(seed, agents).astype(np.int64)
    driver(q, steps, seeds, EDGES, EPS_DECAY, episodes, return_sums)
    return q, episodes, return_sums


def _numba_contender(agents: int, steps: int, seed: int, parallel: bool) -> dict:
    t0 = time.perf_counter()
    numba_run(2, 10, seed, parallel)  # warm-up: JIT compile for these argument types
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    _, episodes, return_sums = numba_run(agents, steps, seed, parallel)
    seconds = time.perf_counter() - t0
    return _result(agents * steps, seconds, compile_s, episodes.sum(), return_sums.sum())


def numba_serial(agents: int, steps: int, seed: int = 0) -> dict:
    """Numba ``@njit`` loop, agents one after another on one thread."""
    return _numba_contender(agents, steps, seed, parallel=False)


def numba_parallel(agents: int, steps: int, seed: int = 0) -> dict:
    """Numba ``@njit(parallel=True)``, ``prange`` over agents."""
    return _numba_contender(agents, steps, seed, parallel=True)


# --------------------------------------------------------------------------
# 4. gymnax's CartPole-v1 with cartq_jax's agent functions, in JAX.
# --------------------------------------------------------------------------


class _GymnaxAgent:
    """The paper's agent on gymnax's CartPole-v1, one agent's ``init`` and
    ``step``, made of cartq_jax's agent, discretizer and schedule functions."""

    def __init__(self):
        import gymnax
        import jax.numpy as jnp

        from cartq_jax import schedules
        from cartq_jax.discretize import PAPER_BINS, PAPER_BOUNDS, make_discretizer

        self.env, self.env_params = gymnax.make("CartPole-v1")
        self.float_dtype = jnp.result_type(float)
        bins, bounds = jnp.asarray(PAPER_BINS, jnp.int32), jnp.asarray(PAPER_BOUNDS, self.float_dtype)
        self.disc = make_discretizer(bins, bounds, max(PAPER_BINS) - 1)
        self.epsilon = schedules.linear(1.0, 0.0, EPS_DECAY)

    def row(self, obs):
        from cartq_jax.discretize import state_index

        return state_index(self.disc, obs)

    def init(self, key, q_init) -> dict:
        import jax
        import jax.numpy as jnp

        from cartq_jax import agent

        reset_key, stream = jax.random.split(key)
        obs, env_state = self.env.reset(reset_key, self.env_params)
        env_state = jax.tree.map(lambda x: jnp.asarray(x).astype(jnp.asarray(x).dtype), env_state)  # not weak
        zero = jnp.zeros((), self.float_dtype)
        return {
            "q": agent.init_q_table(N_STATES, q_init),
            "env": env_state,
            "row": self.row(obs),
            "key": stream,
            "t": jnp.int32(0),
            "episode": jnp.int32(0),
            "ep_return": zero,
            "return_sum": zero,
        }

    def step(self, c: dict) -> dict:
        import jax
        import jax.numpy as jnp

        from cartq_jax import agent, schedules

        action_key, env_key = jax.random.split(jax.random.fold_in(c["key"], c["t"]))
        action = agent.epsilon_greedy(action_key, c["q"][c["row"]], schedules.value(self.epsilon, c["episode"]))
        out = self.env.step(env_key, c["env"], action, self.env_params)
        if len(out) == 6:  # gymnax >= 1.0: terminated, truncated, info["final_observation"]
            obs, env_state, reward, terminated, truncated, info = out
            next_obs, done = info["final_observation"], terminated | truncated
        else:  # older gymnax: done only (time limit included), obs already reset
            obs, env_state, reward, done, info = out
            terminated, next_obs = done, obs  # the bootstrap is cut, so next_obs is unused
        next_row = self.row(next_obs)
        target = agent.td_target(c["q"][next_row], reward, terminated, GAMMA, False)
        ep_return = c["ep_return"] + reward
        return {
            "q": agent.q_update(c["q"], c["row"], action, target, ALPHA),
            "env": jax.tree.map(lambda new, old: new.astype(jnp.asarray(old).dtype), env_state, c["env"]),
            "row": jnp.where(done, self.row(obs), next_row),
            "key": c["key"],
            "t": c["t"] + 1,
            "episode": c["episode"] + done.astype(jnp.int32),
            "ep_return": jnp.where(done, 0.0, ep_return),
            "return_sum": c["return_sum"] + jnp.where(done, ep_return, 0.0),
        }


@functools.cache
def _gymnax_program(agents: int, steps: int, seed: int):
    """``(run, compile_s)``: ``run()`` trains fresh agents ``steps`` steps and
    returns ``(seconds, steps, episodes, return_sums)`` per agent. A step-major
    ``lax.scan`` of a vmapped step, every local device running its share of the
    agents (``shard_map``; padded to a multiple of the devices), compiled once."""
    import jax
    import jax.numpy as jnp
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    gx, devices = _GymnaxAgent(), jax.devices()
    padded = -(-agents // len(devices)) * len(devices)
    mesh = Mesh(np.asarray(devices), ("agents",))
    key_data = jax.random.key_data(jax.random.split(jax.random.key(seed), padded))

    def scan(carry):
        return jax.lax.scan(lambda c, _: (jax.vmap(gx.step)(c), None), carry, None, length=steps)[0]

    mapped = jax.shard_map(scan, mesh=mesh, in_specs=P("agents"), out_specs=P("agents"), check_vma=False)
    init_agents = jax.jit(jax.vmap(gx.init))

    def init():
        def put(tree):
            return jax.device_put(tree, NamedSharding(mesh, P("agents")))

        # Per-agent (batched) q_init, as in cartq_jax.init_batch: with an unbatched
        # constant the first call copied every table instead of updating it in place.
        return put(init_agents(put(jax.random.wrap_key_data(key_data)), put(jnp.zeros((padded,), gx.float_dtype))))

    t0 = time.perf_counter()
    compiled = jax.jit(mapped, donate_argnums=0).lower(init()).compile()
    compile_s = time.perf_counter() - t0

    def run():
        state = jax.block_until_ready(init())
        t0 = time.perf_counter()
        state = jax.block_until_ready(compiled(state))
        seconds = time.perf_counter() - t0
        return seconds, *(np.asarray(state[k])[:agents] for k in ("t", "episode", "return_sum"))

    return run, compile_s


def gymnax_run(agents: int, steps: int, seed: int = 0):
    """Run the gymnax workload; returns ``(seconds, steps, episodes, return_sums)``, per agent but the first."""
    return _gymnax_program(agents, steps, seed)[0]()


def gymnax_cartpole(agents: int, steps: int, seed: int = 0) -> dict:
    """gymnax's ``CartPole-v1`` with cartq_jax's agent functions, vmapped and
    sharded over every local device, with XLA's default settings."""
    run, compile_s = _gymnax_program(agents, steps, seed)
    seconds, t, episodes, return_sums = run()
    return _result(t.sum(), seconds, compile_s, episodes.sum(), return_sums.sum())


CONTENDER_FUNCS = {
    "paper-loop": paper_loop,
    "gymnasium-vector": gymnasium_vector,
    "numba": numba_serial,
    "numba-parallel": numba_parallel,
    "gymnax": gymnax_cartpole,
}
