"""An independent replay of training: one agent's whole run in plain NumPy and
Python, compared with the JAX trainer output by output.

The other tests check the trainer's parts one at a time (physics against
Gymnasium, the counter RNG against ``threefry_2x32``, the discretizer against
``np.digitize``, the update against a Python loop), and the trainer's step
only against itself (batch against one agent, chunked against whole). The
replay here checks the composition: a Python loop over environment steps,
written from the documented contract (README "From Python" and
"Reproducibility"; the docstrings of ``trainer``, ``agent``, ``discretize``,
``schedules``, ``counter_rng``, ``env`` and ``hparams``), with no JAX inside
the loop and none of the trainer's helpers:

- random words: a NumPy uint32 Threefry-2x32 (20 rounds) of the counter blocks
  ``(t, 0)``, ``(t, 1)``, ``(t, 2)`` under the stream key, computed ahead in
  vectorized blocks of steps; uniforms built as ``jax.random.uniform`` builds
  float32. The first start state is the one-off ``jax.random.uniform`` of the
  reset key (``trainer.init`` splits the agent's key into reset and stream key);
- physics: Gymnasium's ``CartPoleEnv`` in float64 (its state set to each start
  state, then ``step``), with the time limit kept here: terminated and
  truncated apart, bootstrapping through truncation but not termination unless
  ``bootstrap_terminal``;
- discretizer: ``np.linspace`` edges, ``np.digitize`` bins, the C-order row
  from ``np.ravel_multi_index``;
- ε-greedy (explore if ``u0 < ε``, random action ``floor(2 u1)``, greedy ties
  to action 0), the TD update, the schedules written out from their docstrings,
  the records, the 100-episode rolling mean, the threshold bookkeeping, and the
  episode, step and threshold budgets.

The JAX side, in float64, trains every agent with both implementations: the
engine (``train_batch``, all agents in one batch and one compile; an agent's
results depend neither on its batch nor on the padded shapes), also chunk by
chunk (``init_batch`` / ``run_batch``) to see its state mid-run; and the
reference trainer (``train``, vmapped, once per table size). Every output is
compared with the replay: the final table, every episode's return and length,
ε and α (of every episode by ``schedules.value``; the trainer's own at the end
and after every chunk), the rolling sum and mean, episodes and steps to
threshold, and the step, episode, return so far, environment state and table
row, at the end and after every chunk.

Exact or to tolerance: on CPUs with FMA instructions XLA contracts ``a + b * c``
(the physics, ``j * step + low`` in the bin edges, the start state
``0.1 u - 0.05``, the update) into fused multiply-adds, which round once where
NumPy rounds twice. Over a long episode a last-bit difference in the cart's
state grows until an observation lands on the other side of a bin edge, and
from there the runs part: no tolerance holds (measured here with FMA: the
learners' runs part within 125-200 episodes; the near-random paper agents,
whose episodes are short, stay in step). So the JAX side runs in a subprocess
with ``XLA_FLAGS=--xla_cpu_max_isa=AVX`` (no FMA instructions, as in
``tests/test_agent.py``), where every rounding is NumPy's: in float64, ``sin``,
``cos`` and ``log`` of XLA:CPU and NumPy agree bit for bit, so every action,
record, counter, environment state and rolling sum is compared bit for bit.
XLA's own ``exp`` and ``log10`` differ from NumPy's by up to 2 ulp, so ε or α
from an exponential or log schedule (and, for α, the table it shapes) is
compared to a relative 1e-12 (measured: 1-2 ulp on the schedules, under 5e-16
relative on the tables); constant and linear schedules, and their tables, bit
for bit. One test runs the engine in this process, FMA on, on the paper
agents: exact in everything discrete, to rounding in the floats.

The reference trainer runs for a fixed number of steps: the replay's, and a
chunk more. The file takes about 25 s on one core: 13 s for the JAX subprocess
(four training programs compiled), 5 s for the replays (about 13 us per
Gymnasium step), 3 s for the in-process run.
"""

from __future__ import annotations

import bisect
import dataclasses
import functools
import json
import math
import os
import pathlib
import subprocess
import sys
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

import cartq_jax as cq

ROOT = pathlib.Path(__file__).resolve().parents[1]
WINDOW = 100  # the rolling-mean window (Shapes' default, CartPole's rule)
CHUNK = 997  # steps per chunk of the chunked JAX run: its snapshots fall mid-episode
NO_STEP_BUDGET = np.iinfo(np.int32).max  # hparams' "no step budget"

PAPER_BOUNDS = ((-2.4, 2.4), (-4.0, 4.0), (-0.2095, 0.2095), (-4.0, 4.0))
COARSE = dict(
    bins=(1, 1, 6, 12),
    bounds=((-4.8, 4.8), (-0.5, 0.5), (-0.418879, 0.418879), (-0.872665, 0.872665)),
)
LOG = {"schedule": "log", "minimum": 0.1, "divisor": 25}
LEARNER = dict(**COARSE, gamma=1.0, alpha=LOG, epsilon=LOG)

# Everything make_hparams takes, spelled out (the seed paper's agent on CartPole-v1), so the
# replay never depends on make_hparams' defaults.
BASE: dict[str, Any] = dict(
    alpha=0.1,
    epsilon={"schedule": "linear", "start": 1.0, "end": 0.0, "step": 1e-5},
    gamma=0.99,
    bins=(11, 11, 11, 11),
    bounds=PAPER_BOUNDS,
    bootstrap_terminal=False,
    q_init=0.0,
    env=cq.EnvParams(),
    max_episodes=300,
    total_steps=None,
    threshold=475.0,
    stop_on_threshold=False,
)

# name -> (seed, make_hparams arguments over BASE)
AGENTS: dict[str, tuple[int, dict[str, Any]]] = {
    # The seed paper's agent under CartPole-v1's rules, a few hundred of its 100,000 episodes.
    "paper": (0, {}),
    # The paper preset's own rules (experiments/configs/paper.toml): 10,000-step episodes,
    # bootstrap through termination, stop at a mean of 1,000 (never reached this early).
    "paper_rules": (1, dict(bootstrap_terminal=True, env=cq.EnvParams(max_steps_in_episode=10_000), threshold=1000.0,
                            stop_on_threshold=True)),
    # ε near 1 all run long: a random policy, whose mean first reaches 22 some way in.
    "paper_low_threshold": (2, dict(threshold=22.0)),
    # The coarse learner, both updates, reaching a threshold (and one that does not).
    "coarse": (3, dict(**LEARNER, max_episodes=300, threshold=150.0)),
    "coarse_bootstrap": (4, dict(**LEARNER, bootstrap_terminal=True, max_episodes=250, threshold=150.0)),
    "coarse_unreached": (5, dict(**LEARNER, max_episodes=250, threshold=475.0)),
    "coarse_stop": (6, dict(**LEARNER, bootstrap_terminal=True, max_episodes=400, threshold=100.0,
                            stop_on_threshold=True)),
    # A step budget that runs out in the middle of an episode, well before the episode budget.
    "coarse_step_budget": (7, dict(**LEARNER, max_episodes=400, total_steps=23_456)),
    # Every schedule kind for α and for ε (exponential decaying, and growing: rate > 1).
    "linear_alpha_exponential_epsilon": (8, dict(
        **COARSE, alpha={"schedule": "linear", "start": 0.5, "end": 0.05, "step": 0.002},
        epsilon={"schedule": "exponential", "start": 1.0, "end": 0.02, "rate": 0.98}, max_episodes=200)),
    "exponential_alpha_constant_epsilon": (9, dict(
        **COARSE, alpha={"schedule": "exponential", "start": 0.5, "end": 0.05, "rate": 0.99}, epsilon=0.1,
        gamma=1.0, max_episodes=300)),
    "constant_alpha_growing_epsilon": (10, dict(
        **COARSE, alpha=0.2, epsilon={"schedule": "exponential", "start": 0.01, "end": 0.3, "rate": 1.01},
        max_episodes=300)),
    "linear_both": (11, dict(
        **COARSE, alpha={"schedule": "linear", "start": 1.0, "end": 0.1, "step": 0.004},
        epsilon={"schedule": "linear", "start": 0.5, "end": 0.0, "step": 0.002}, gamma=1.0, max_episodes=250)),
    # Physics away from the defaults: a longer pole and a 200-step limit the learner reaches
    # (truncations); and the other integrator, reward and masses with an optimistic table.
    "long_pole": (12, dict(**LEARNER, env=cq.EnvParams(length=0.7, max_steps_in_episode=200), max_episodes=300)),
    "semi_implicit_sutton_barto": (13, dict(
        **LEARNER, env=cq.EnvParams(semi_implicit=True, sutton_barto_reward=True, masspole=0.3, force_mag=12.0),
        q_init=1.0, max_episodes=300, threshold=-0.5)),
}  # fmt: skip

NAMES = list(AGENTS)


def settings(name: str) -> dict[str, Any]:
    """The agent's full make_hparams arguments."""
    return {**BASE, **AGENTS[name][1]}


def _shapes() -> cq.Shapes:
    """One set of static shapes for the whole batch (one compile)."""
    all_bins = [settings(n)["bins"] for n in NAMES]
    return cq.Shapes(
        num_states=max(math.prod(b) for b in all_bins),
        max_edges=max(max(b) for b in all_bins) - 1,
        max_episodes=max(settings(n)["max_episodes"] for n in NAMES),
        window=WINDOW,
    )


SHAPES = _shapes()

# --------------------------------------------------------------------------------------------
# The replay: plain NumPy and Python, from the documented contract.

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))


def threefry2x32(key: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Threefry-2x32, 20 rounds (Salmon et al. 2011), in NumPy uint32.

    ``key``: shape (2,) uint32; ``x0``, ``x1``: the counter words, shape (n,) uint32.
    Returns the two hashed words, shape (n,) each.
    """
    k0, k1 = np.uint32(key[0]), np.uint32(key[1])
    ks = (k0, k1, k0 ^ k1 ^ np.uint32(0x1BD11BDA))
    x0 = (x0 + ks[0]).astype(np.uint32)  # (n,)
    x1 = (x1 + ks[1]).astype(np.uint32)  # (n,)
    for block in range(5):  # 5 blocks of 4 rounds, a key injection after each
        for r in _ROTATIONS[block % 2]:
            x0 = x0 + x1
            x1 = ((x1 << np.uint32(r)) | (x1 >> np.uint32(32 - r))) ^ x0
        x0 = x0 + ks[(block + 1) % 3]
        x1 = x1 + ks[(block + 2) % 3] + np.uint32(block + 1)
    return x0, x1


def uniform_from_words(words: np.ndarray) -> np.ndarray:
    """As ``jax.random.uniform`` builds float32: the top 23 bits as the mantissa of
    a number in [1, 2), minus 1; then widened to float64. Shape as ``words``."""
    one_to_two = ((words >> np.uint32(9)) | np.uint32(0x3F800000)).view(np.float32)
    return (one_to_two - np.float32(1.0)).astype(np.float64)


class Uniforms:
    """The six uniforms of every step of one stream, hashed ahead in blocks of steps:
    ``self[t]`` is shape (6,): block ``(t, 0)`` (explore, random action), then
    blocks ``(t, 1)``, ``(t, 2)`` (the start state if step ``t`` ends its episode)."""

    BLOCK = 8192

    def __init__(self, key_words: np.ndarray) -> None:
        self.key_words = key_words  # (2,) uint32
        self.table = np.zeros((0, 6))  # (steps hashed, 6)

    def __getitem__(self, t: int) -> np.ndarray:
        while t >= len(self.table):
            start = len(self.table)
            counters = np.arange(start, start + self.BLOCK, dtype=np.uint32)  # (BLOCK,)
            lanes = [threefry2x32(self.key_words, counters, np.full_like(counters, lane)) for lane in range(3)]
            words = np.stack([w for pair in lanes for w in pair], axis=1)  # (BLOCK, 6)
            self.table = np.concatenate([self.table, uniform_from_words(words)])
        return self.table[t]


def schedule_value(spec: float | dict, k: int) -> float:
    """The schedule's value at episode ``k`` (episodes finished), from the
    ``cartq_jax.schedules`` docstrings and the README's module table."""
    if not isinstance(spec, dict):
        return float(spec)
    k = float(k)
    kind = spec["schedule"]
    if kind == "linear":  # max(end, start - step k)
        return max(spec["end"], spec["start"] - spec["step"] * k)
    if kind == "exponential":  # start rate^k, as exp(k log rate), clipped at end
        decayed = spec["start"] * float(np.exp(k * np.log(spec["rate"])))
        return max(decayed, spec["end"]) if spec["rate"] < 1 else min(decayed, spec["end"])
    if kind == "log":  # clip(1 - log10((k + 1) / divisor), minimum, 1)
        return float(np.clip(1.0 - np.log10((k + 1.0) / spec["divisor"]), spec["minimum"], 1.0))
    raise ValueError(kind)


class Discretizer:
    """The table row of an observation: per dimension ``np.digitize(v, np.linspace(low, high, b - 1))``,
    combined in C order (``np.ravel_multi_index``). In the loop the bin is taken with
    ``bisect_right`` on the same edges, which is ``np.digitize``'s rule for increasing edges (the
    number of edges ``<= v``) at a tenth of its cost; ``test_replay_discretizer_is_np_digitize``
    checks the two agree."""

    def __init__(self, bins: tuple[int, ...], bounds: tuple[tuple[float, float], ...]) -> None:
        self.bins = tuple(int(b) for b in bins)
        self.edges = [np.linspace(lo, hi, b - 1) for b, (lo, hi) in zip(self.bins, bounds, strict=True)]  # (b - 1,)
        self._edges = [e.tolist() for e in self.edges]
        self._strides = [math.prod(self.bins[d + 1 :]) for d in range(len(self.bins))]

    def __call__(self, obs: np.ndarray) -> int:
        """The row of ``obs``, shape (4,), in the loop."""
        return sum(
            bisect.bisect_right(e, v) * s for e, v, s in zip(self._edges, obs.tolist(), self._strides, strict=True)
        )

    def reference(self, obs: np.ndarray) -> np.ndarray:
        """The rows of ``obs``, shape (n, 4), with ``np.digitize`` and ``np.ravel_multi_index``; shape (n,)."""
        idx = tuple(np.digitize(obs[:, d], e) for d, e in enumerate(self.edges))
        return np.ravel_multi_index(idx, self.bins)


def gymnasium_env(params: cq.EnvParams) -> CartPoleEnv:
    """Gymnasium's CartPole with ``params``' physics (its own time limit is not used)."""
    env = CartPoleEnv(sutton_barto_reward=bool(params.sutton_barto_reward))
    for name in ("gravity", "masscart", "masspole", "length", "force_mag", "tau", "theta_threshold_radians",
                 "x_threshold"):  # fmt: skip
        setattr(env, name, float(getattr(params, name)))
    env.total_mass = env.masspole + env.masscart  # derived in __init__: recompute
    env.polemass_length = env.masspole * env.length
    env.kinematics_integrator = "semi-implicit" if params.semi_implicit else "euler"
    return env


@dataclasses.dataclass
class Replay:
    """One agent's run, as the replay saw it."""

    q_table: np.ndarray  # (num_states, 2) float64, padded with q_init to SHAPES.num_states
    records: np.ndarray  # (SHAPES.max_episodes, 2): return, length; NaN and 0 until recorded
    env_state: np.ndarray  # (4,) float64: x, x_dot, theta, theta_dot
    time: int  # steps into the running episode
    state_row: int
    step: int
    episode: int
    episode_return: float
    recent_sum: float
    episodes_to_threshold: int
    steps_to_threshold: int
    epsilon: float
    alpha: float
    epsilons: list[float]  # (episode + 1,): ε of episode k (the running one last)
    alphas: list[float]  # (episode + 1,)
    rolling: list[float]  # (episode,): the rolling mean once episode k has ended
    snapshots: dict[int, dict[str, float]]  # step -> scalars, every CHUNK steps and at the end
    terminations: int  # episodes that ended by failure
    truncations: int  # episodes that ended at the time limit (possibly failing too)


def _scalars(r: Replay) -> dict[str, float]:
    """The scalars the chunked JAX run is compared on."""
    return dict(
        step=r.step, episode=r.episode, episode_return=r.episode_return, recent_sum=r.recent_sum,
        state_row=r.state_row, x=r.env_state[0], x_dot=r.env_state[1], theta=r.env_state[2],
        theta_dot=r.env_state[3], time=r.time, epsilon=r.epsilon, alpha=r.alpha,
        episodes_to_threshold=r.episodes_to_threshold, steps_to_threshold=r.steps_to_threshold,
    )  # fmt: skip


@functools.cache
def replay(name: str) -> Replay:
    """Train agent ``name`` in a plain Python loop over steps."""
    seed, _ = AGENTS[name]
    s = settings(name)
    params: cq.EnvParams = s["env"]
    row_of = Discretizer(s["bins"], s["bounds"])

    # trainer.init: the agent's key splits into the first reset's key and the stream for every step.
    with jax.enable_x64(True):
        reset_key, stream_key = jax.random.split(jax.random.key(seed))
        first = np.asarray(jax.random.uniform(reset_key, (4,), dtype=jnp.float64))  # (4,)
        uniforms = Uniforms(np.asarray(jax.random.key_data(stream_key), dtype=np.uint32))

    gamma, q_init, threshold = float(s["gamma"]), float(s["q_init"]), float(s["threshold"])
    max_steps_in_episode = int(params.max_steps_in_episode)
    total_steps = NO_STEP_BUDGET if s["total_steps"] is None else s["total_steps"]
    q = np.full((SHAPES.num_states, 2), q_init)  # (num_states, 2)
    records = np.zeros((SHAPES.max_episodes, 2))  # (max_episodes, 2)
    records[:, 0] = np.nan
    env = gymnasium_env(params)

    def start(u: np.ndarray) -> np.ndarray:  # each variable uniform in [-0.05, 0.05)
        env.state = u * 0.1 - 0.05  # (4,) float64
        env.steps_beyond_terminated = None
        return env.state

    r = Replay(
        q_table=q, records=records, env_state=start(first), time=0, state_row=0, step=0, episode=0,
        episode_return=0.0, recent_sum=0.0, episodes_to_threshold=-1, steps_to_threshold=-1,
        epsilon=schedule_value(s["epsilon"], 0), alpha=schedule_value(s["alpha"], 0), epsilons=[], alphas=[],
        rolling=[], snapshots={}, terminations=0, truncations=0,
    )  # fmt: skip
    r.state_row = row_of(r.env_state)
    r.epsilons.append(r.epsilon)
    r.alphas.append(r.alpha)
    returns: list[float] = []
    stopped = False
    while r.episode < s["max_episodes"] and r.step < total_steps and not stopped:
        u = uniforms[r.step]  # (6,)
        row = r.state_row
        greedy = 1 if q[row, 1] > q[row, 0] else 0  # argmax, ties to action 0
        action = math.floor(u[1] * 2) if u[0] < r.epsilon else greedy
        _, reward, terminated, _, _ = env.step(action)
        r.env_state = env.state  # (4,) float64, a new array every step
        r.time += 1
        truncated = r.time >= max_steps_in_episode
        next_row = row_of(r.env_state)
        cut = terminated and not s["bootstrap_terminal"]
        target = reward + gamma * max(q[next_row, 0], q[next_row, 1]) * (0.0 if cut else 1.0)
        q[row, action] = q[row, action] + r.alpha * (target - q[row, action])
        r.step += 1
        r.episode_return += reward
        r.state_row = next_row
        if terminated or truncated:
            returns.append(r.episode_return)
            records[r.episode] = (r.episode_return, r.time)
            r.episode += 1
            r.terminations += terminated
            r.truncations += truncated
            last = returns[-WINDOW:]
            r.recent_sum = float(sum(last))
            r.rolling.append(r.recent_sum / len(last))
            if r.episodes_to_threshold < 0 and len(returns) >= WINDOW and float(np.mean(last)) >= threshold:
                r.episodes_to_threshold, r.steps_to_threshold = r.episode, r.step
                stopped = bool(s["stop_on_threshold"])
            r.env_state, r.time, r.episode_return = start(u[2:]), 0, 0.0
            r.state_row = row_of(r.env_state)
            r.epsilon = schedule_value(s["epsilon"], r.episode)
            r.alpha = schedule_value(s["alpha"], r.episode)
            r.epsilons.append(r.epsilon)
            r.alphas.append(r.alpha)
        if r.step % CHUNK == 0:
            r.snapshots[r.step] = _scalars(r)
    r.snapshots[r.step] = _scalars(r)
    return r


# --------------------------------------------------------------------------------------------
# The JAX side, in a subprocess with FMA off (see the module docstring).

IMPLS = ("train_batch", "train")  # the engine and the reference trainer
STATE_FIELDS = ("q_table", "records", "state_row", "step", "episode", "episode_return", "recent_sum",
                "episodes_to_threshold", "steps_to_threshold", "epsilon", "alpha")  # fmt: skip
SNAPSHOT_FIELDS = ("step", "episode", "episode_return", "recent_sum", "state_row", "epsilon", "alpha",
                   "episodes_to_threshold", "steps_to_threshold")  # fmt: skip
ENV_FIELDS = ("x", "x_dot", "theta", "theta_dot", "time")
PROBE_ANGLES = np.linspace(-0.3, 0.3, 60_001)  # (60001,): pole angles, past the 12-degree limit


def _outputs(state: Any, impl: str, names: Sequence[str], shapes: cq.Shapes) -> dict[str, np.ndarray]:
    """A batched TrainState (agents ``names``), field by field and agent by agent."""
    from cartq_jax.trainer import rolling_mean

    fields = {f: getattr(state, f) for f in STATE_FIELDS}
    fields["state_row"] = state.state_row[..., 0]  # the row of tiling 0, the only one for bins
    fields |= {f"env_{f}": getattr(state.env_state, f) for f in ENV_FIELDS}
    fields["rolling_mean"] = rolling_mean(state, shapes)
    return {f"{impl}:{n}:{f}": np.asarray(v)[i] for f, v in fields.items() for i, n in enumerate(names)}


def _keys(names: Sequence[str]) -> jax.Array:
    """The agents' typed keys, ``jax.random.key(seed)`` each; shape (agents,)."""
    return jax.vmap(jax.random.key)(np.array([AGENTS[n][0] for n in names]))


def _jax_main(out: str, reference_steps: str) -> None:
    """Train every agent with the JAX trainer in float64 and save every output to ``out`` (.npz).

    The engine, all agents in one batch: ``train_batch``, and the same chunk by chunk
    (``init_batch``, ``run_batch``) to see the state mid-run. The reference trainer (``train``, one
    ``lax.scan`` per agent, vmapped) once per table size (its step selects the whole state, table
    included, on every step, so the paper's 14,641 rows would cost the coarse agents 200x), for
    ``reference_steps[rows]`` steps (JSON): the replay's slowest agent of that size and a chunk
    more; a frozen agent stays put, an agent still running is a mismatch.
    """
    assert jax.config.jax_enable_x64
    hparams = cq.stack([cq.make_hparams(**settings(n)) for n in NAMES])
    engine = cq.train_batch(_keys(NAMES), hparams, shapes=SHAPES, chunk_steps=CHUNK)  # fresh keys for each use
    saved = _outputs(engine, "train_batch", NAMES, SHAPES)
    for rows in sorted({math.prod(settings(n)["bins"]) for n in NAMES}):
        names = [n for n in NAMES if math.prod(settings(n)["bins"]) == rows]
        group = cq.stack([cq.make_hparams(**settings(n)) for n in names])
        shapes = dataclasses.replace(cq.Shapes.for_batch(group), max_episodes=SHAPES.max_episodes)
        num_steps = json.loads(reference_steps)[str(rows)]
        train = jax.jit(jax.vmap(functools.partial(cq.train, shapes=shapes, num_steps=num_steps)))
        saved |= _outputs(train(_keys(names), group), "train", names, shapes)
    state, snaps = cq.init_batch(_keys(NAMES), hparams, SHAPES), []
    for _ in range(int(np.max(engine.step)) // CHUNK + 2):  # bounded, in case some agent never freezes
        state = cq.run_batch(state, hparams, SHAPES, CHUNK)
        snap = {f: np.asarray(getattr(state, f)) for f in SNAPSHOT_FIELDS}
        snap["state_row"] = snap["state_row"][..., 0]  # tiling 0's row
        snap |= {f: np.asarray(getattr(state.env_state, f)) for f in ENV_FIELDS}
        if snaps and all(np.array_equal(snap[f], snaps[-1][f], equal_nan=True) for f in snap):
            break  # every agent frozen
        snaps.append(snap)
    for f in snaps[0]:
        chunks = np.stack([s[f] for s in snaps], axis=1)  # (agents, chunks)
        saved |= {f"run_batch:{n}:{f}": chunks[i] for i, n in enumerate(NAMES)}
    for f in ("q_table", "records"):
        saved |= {f"run_batch:{n}:{f}": np.asarray(getattr(state, f))[i] for i, n in enumerate(NAMES)}
    # ε and α of every episode from the package's own schedule function.
    episodes = jnp.arange(SHAPES.max_episodes + 1)  # (max_episodes + 1,)

    def per_episode(schedule: Any) -> jax.Array:
        return jax.vmap(lambda k: cq.schedules.value(schedule, k))(episodes)

    for which in ("epsilon", "alpha"):
        values = np.asarray(jax.vmap(per_episode)(getattr(hparams, which)))  # (agents, max_episodes + 1)
        saved |= {f"schedules:{n}:{which}": values[i] for i, n in enumerate(NAMES)}
    # The elementary functions of the physics, for the fixture to check that NumPy's are the same.
    saved["probe:sin"] = np.asarray(jax.jit(jnp.sin)(PROBE_ANGLES))
    saved["probe:cos"] = np.asarray(jax.jit(jnp.cos)(PROBE_ANGLES))
    np.savez(out, cartq_jax_file=np.asarray(cq.__file__), **saved)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> dict[str, np.ndarray]:
    """Every output of the JAX side, as ``{"impl:agent:field": array}``."""
    out = tmp_path_factory.mktemp("replay") / "jax.npz"
    env = {
        **os.environ,
        "XLA_FLAGS": "--xla_cpu_max_isa=AVX",  # no FMA: every rounding is NumPy's
        "JAX_PLATFORMS": "cpu",
        "JAX_ENABLE_X64": "1",
        "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p),
    }
    steps: dict[str, int] = {}  # table rows -> steps the reference trainer runs
    for n in NAMES:
        rows = str(math.prod(settings(n)["bins"]))
        steps[rows] = max(steps.get(rows, 0), replay(n).step + CHUNK)
    code = "import sys; from tests.test_replay import _jax_main; _jax_main(*sys.argv[1:])"
    args = [sys.executable, "-c", code, str(out), json.dumps(steps)]
    proc = subprocess.run(args, env=env, cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-4000:]
    with np.load(out) as f:
        data = dict(f)
    # The subprocess trained this checkout's package, not an installed copy.
    assert pathlib.Path(str(data.pop("cartq_jax_file"))).resolve() == (ROOT / "cartq_jax" / "__init__.py").resolve()
    # Bit for bit needs XLA's float64 sin and cos to be NumPy's (true of glibc-backed builds; a
    # NumPy that takes SIMD sin and cos from elsewhere can differ by an ulp, and the runs part).
    for f in ("sin", "cos"):
        if not np.array_equal(data.pop(f"probe:{f}"), getattr(np, f)(PROBE_ANGLES)):
            pytest.skip(f"XLA's and NumPy's float64 {f} differ on this host: no bit-exact replay here")
    return data


def _agent(trained: dict[str, np.ndarray], name: str, impl: str) -> dict[str, np.ndarray]:
    """Agent ``name``'s outputs from ``impl`` (``train_batch``, ``train``, ``run_batch`` or
    ``schedules``), by field."""
    prefix = f"{impl}:{name}:"
    return {k.removeprefix(prefix): v for k, v in trained.items() if k.startswith(prefix)}


# --------------------------------------------------------------------------------------------
# The comparisons.

RTOL = 1e-12  # for values through XLA's exp / log10 (see the module docstring)


def _kind(spec: float | dict) -> str:
    return spec["schedule"] if isinstance(spec, dict) else "constant"


def _exact(name: str, which: str) -> bool:
    """Whether schedule ``which`` ("alpha" or "epsilon") of agent ``name`` avoids exp and log10,
    so that its values (and, for α, the table) are compared bit for bit."""
    return _kind(settings(name)[which]) in ("constant", "linear")


def _assert_floats(got: Any, want: Any, exact: bool, what: str) -> None:
    if exact:
        np.testing.assert_array_equal(got, want, err_msg=what)
    else:
        np.testing.assert_allclose(got, want, rtol=RTOL, atol=RTOL, err_msg=what)


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("name", NAMES)
def test_every_episode_return_and_length(trained, name, impl):
    jx, r = _agent(trained, name, impl), replay(name)
    assert int(jx["episode"]) == r.episode
    # Row k: episode k's return and length; NaN and 0 past the last episode.
    np.testing.assert_array_equal(jx["records"][:, 1], r.records[:, 1], err_msg="lengths")
    np.testing.assert_array_equal(jx["records"][:, 0], r.records[:, 0], err_msg="returns")


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("name", NAMES)
def test_epsilon_and_alpha(trained, name, impl):
    jx, r = _agent(trained, name, impl), replay(name)
    # The running episode's, at the end of the run.
    _assert_floats(jx["epsilon"], r.epsilon, _exact(name, "epsilon"), "final ε")
    _assert_floats(jx["alpha"], r.alpha, _exact(name, "alpha"), "final α")


@pytest.mark.parametrize("name", NAMES)
def test_schedules_of_every_episode(trained, name):
    sched, r = _agent(trained, name, "schedules"), replay(name)
    episodes = len(r.epsilons)  # the finished ones and the running one
    _assert_floats(sched["epsilon"][:episodes], r.epsilons, _exact(name, "epsilon"), "ε per episode")
    _assert_floats(sched["alpha"][:episodes], r.alphas, _exact(name, "alpha"), "α per episode")


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("name", NAMES)
def test_rolling_mean_and_threshold(trained, name, impl):
    jx, r = _agent(trained, name, impl), replay(name)
    # The running sum of the last min(window, episodes) returns (sums of whole rewards: exact).
    assert float(jx["recent_sum"]) == r.recent_sum
    assert float(jx["rolling_mean"]) == r.rolling[-1]
    assert int(jx["episodes_to_threshold"]) == r.episodes_to_threshold
    assert int(jx["steps_to_threshold"]) == r.steps_to_threshold


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("name", NAMES)
def test_final_state(trained, name, impl):
    jx, r = _agent(trained, name, impl), replay(name)
    assert (int(jx["step"]), int(jx["episode"])) == (r.step, r.episode)
    assert float(jx["episode_return"]) == r.episode_return
    assert [float(jx[f"env_{f}"]) for f in ("x", "x_dot", "theta", "theta_dot")] == r.env_state.tolist()
    assert int(jx["env_time"]) == r.time
    assert int(jx["state_row"]) == r.state_row


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("name", NAMES)
def test_q_table(trained, name, impl):
    jx, r = _agent(trained, name, impl), replay(name)
    # The agent's prod(bins) rows, and the padding rows past them (never touched: q_init).
    _assert_floats(jx["q_table"], r.q_table[: len(jx["q_table"])], _exact(name, "alpha"), "table")


@pytest.mark.parametrize("name", NAMES)
def test_state_after_every_chunk(trained, name):
    jx, r = _agent(trained, name, "run_batch"), replay(name)
    steps = [int(t) for t in jx["step"]]
    # Chunk j ends after min((j + 1) CHUNK, final step) steps; the last one froze every agent.
    assert steps == [min((j + 1) * CHUNK, r.step) for j in range(len(steps))]
    assert steps[-1] == r.step
    for field in ("episode", "episode_return", "recent_sum", "episodes_to_threshold", "steps_to_threshold",
                  "state_row", "x", "x_dot", "theta", "theta_dot", "time"):  # fmt: skip
        np.testing.assert_array_equal(jx[field], [r.snapshots[t][field] for t in steps], err_msg=field)
    for field in ("epsilon", "alpha"):
        _assert_floats(jx[field], [r.snapshots[t][field] for t in steps], _exact(name, field), field)
    # And the chunked run ends where the whole one does.
    whole = _agent(trained, name, "train_batch")
    np.testing.assert_array_equal(jx["q_table"], whole["q_table"])
    np.testing.assert_array_equal(jx["records"], whole["records"])


# --------------------------------------------------------------------------------------------
# The replay's own parts, and what the runs cover.


def test_replay_discretizer_is_np_digitize():
    rng = np.random.default_rng(0)
    for name in ("paper", "coarse"):
        disc = Discretizer(settings(name)["bins"], settings(name)["bounds"])
        width = np.array([hi - lo for lo, hi in settings(name)["bounds"]])  # (4,)
        inside_and_out = rng.uniform(-0.7, 0.7, (2000, 4)) * width  # (2000, 4)
        on_edges = np.stack([rng.choice(e, 200) if len(e) else np.zeros(200) for e in disc.edges], axis=1)  # (200, 4)
        obs = np.concatenate([inside_and_out, on_edges])  # (2200, 4)
        np.testing.assert_array_equal([disc(o) for o in obs], disc.reference(obs))


def test_replay_threefry_and_uniforms_are_jax():
    from jax.extend.random import threefry_2x32

    key = np.array([0x1234ABCD, 0x9E3779B9], dtype=np.uint32)
    steps = np.arange(5000, dtype=np.uint32)  # (5000,)
    for lane in range(3):
        lanes = np.full_like(steps, lane)  # (5000,)
        want = threefry_2x32(jnp.asarray(key), jnp.concatenate([jnp.asarray(steps), jnp.asarray(lanes)]))
        np.testing.assert_array_equal(np.concatenate(threefry2x32(key, steps, lanes)), np.asarray(want))
    data = jax.random.key_data(jax.random.key(3))
    bits = jax.random.bits(jax.random.wrap_key_data(data), (5000,), jnp.uint32)  # (5000,)
    uniform = jax.random.uniform(jax.random.wrap_key_data(data), (5000,), jnp.float32)  # (5000,)
    np.testing.assert_array_equal(uniform_from_words(np.asarray(bits)), np.asarray(uniform, dtype=np.float64))


def test_the_runs_cover_what_they_claim():
    runs = {n: replay(n) for n in NAMES}
    reached = {n for n, r in runs.items() if r.episodes_to_threshold >= 0}
    assert {"paper_low_threshold", "coarse", "coarse_bootstrap", "coarse_stop"} <= reached
    assert {"paper", "paper_rules", "coarse_unreached", "coarse_step_budget"}.isdisjoint(reached)
    stop = runs["coarse_stop"]  # frozen at the threshold, well before its episode budget
    assert stop.step == stop.steps_to_threshold and stop.episode == stop.episodes_to_threshold < 400
    budget = runs["coarse_step_budget"]  # the step budget ran out mid-episode
    assert budget.step == 23_456 and budget.time > 0 and budget.episode < 400
    for n in ("coarse", "coarse_bootstrap", "long_pole", "linear_both"):  # truncations as well as failures
        assert runs[n].truncations > 10 and runs[n].terminations > 10, n
    assert runs["long_pole"].records[: runs["long_pole"].episode, 1].max() == 200
    for which in ("alpha", "epsilon"):
        assert {_kind(settings(n)[which]) for n in NAMES} == {"constant", "linear", "exponential", "log"}, which
    assert any(_exact(n, "alpha") and _exact(n, "epsilon") for n in NAMES)
    assert any(r.step % CHUNK for r in runs.values())  # some agent ends inside a chunk


# --------------------------------------------------------------------------------------------
# With FMA: in this process, at XLA's default ISA.

SHORT_EPISODES = ("paper", "paper_rules", "paper_low_threshold")


def test_with_fma_short_episodes_agree_to_rounding():
    # Fused multiply-adds change last bits of the physics, the edges and the update, and over
    # long episodes a last bit grows until an observation crosses a bin edge and the runs part
    # (with this setup's learners within 125-200 episodes). The near-random paper agents' short
    # episodes stay in step: every discrete output exact, every float to rounding.
    assert pathlib.Path(cq.__file__).resolve() == (ROOT / "cartq_jax" / "__init__.py").resolve()
    with jax.enable_x64(True):
        hparams = cq.stack([cq.make_hparams(**settings(n)) for n in SHORT_EPISODES])
        keys = _keys(SHORT_EPISODES)  # (agents,)
        shapes = dataclasses.replace(SHAPES, max_edges=10)
        state = cq.train_batch(keys, hparams, shapes=shapes, chunk_steps=CHUNK)
        got = _outputs(state, "fma", SHORT_EPISODES, shapes)
    for name in SHORT_EPISODES:
        jx, r = _agent(got, name, "fma"), replay(name)
        np.testing.assert_array_equal(jx["records"], r.records)
        for field in ("step", "episode", "episode_return", "recent_sum", "episodes_to_threshold",
                      "steps_to_threshold", "state_row"):  # fmt: skip
            assert jx[field] == getattr(r, field), field
        assert jx["env_time"] == r.time
        env_state = [jx[f"env_{f}"] for f in ("x", "x_dot", "theta", "theta_dot")]
        np.testing.assert_allclose(env_state, r.env_state, rtol=0, atol=1e-12)
        np.testing.assert_allclose(jx["q_table"], r.q_table, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose([jx["epsilon"], jx["alpha"]], [r.epsilon, r.alpha], rtol=1e-15, atol=0)
