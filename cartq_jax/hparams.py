"""Per-agent hyperparameters as one frozen pytree, plus host-side validation.

:class:`HParams` holds everything that may differ between agents of one batch:
schedules, discount, discretizer, algorithm, multi-step method, exploration,
shaping, environment physics, budgets and stopping rule. All of it is traced,
so a batch is a struct of arrays with a leading agent axis (:func:`stack`) and
changing any value never recompiles. Only array shapes (and which optional
mechanisms a batch needs at all) are static; they live in :class:`Shapes`,
derived from a concrete batch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import numpy as np

from cartq_jax import schedules
from cartq_jax._errors import InputError
from cartq_jax._struct import pytree_dataclass
from cartq_jax.discretize import PAPER_BINS, PAPER_BOUNDS
from cartq_jax.env import NUM_ACTIONS, EnvParams
from cartq_jax.schedules import Schedule

NO_STEP_BUDGET = np.iinfo(np.int32).max
"""``total_steps`` value meaning "no step budget" (episodes bound the run)."""

MAX_TABLE_BYTES = 1 << 30
"""Default limit on one agent's Q-table (1 GiB), checked by :func:`validate`."""

ALGORITHMS = ("q_learning", "sarsa", "expected_sarsa", "double_q")
"""Values of :attr:`HParams.algorithm`, by index (see :mod:`cartq_jax.learning`)."""

EXPLORATIONS = ("epsilon_greedy", "softmax")
"""Values of :attr:`HParams.exploration`, by index."""

MAX_N_STEP = 16
"""Largest ``n_step``."""

MAX_TILINGS = 32
"""Largest ``tilings``."""

MAX_EXPLICIT_EDGES = 16
"""Most explicit edges per dimension (``edges``)."""

TRACE_TOLERANCE = 0.01
"""Eligibility traces keep the most recent K (state, action) pairs, K the
smallest length whose dropped weight ``(γλ)^K`` is at most this (1%)."""

MAX_TRACE_LENGTH = 64
"""Longest trace K; ``γλ`` above ``TRACE_TOLERANCE ** (1 / 64)`` ≈ 0.930 is refused."""

MAX_EPISODE_STEPS = 1 << 24
"""Largest ``env.max_steps_in_episode``: episode lengths are recorded as
float32, which holds every integer up to here exactly."""

LIMITS: dict[str, tuple[float | None, float | None]] = {
    "gamma": (0.0, 1.0),
    "lambda_": (0.0, 1.0),
    "n_step": (1, MAX_N_STEP),
    "tilings": (1, MAX_TILINGS),
    "bins": (1, None),
    "max_episodes": (1, None),
    "total_steps": (1, None),
    "env.max_steps_in_episode": (1, MAX_EPISODE_STEPS),
    "shaping_x": (0.0, None),
    "shaping_theta": (0.0, None),
}
"""The closed ranges ``(low, high)`` of the numeric fields (None: no bound;
``bins`` in every dimension). The one copy of these rules: :func:`validate`
checks them, and the sweep config's types carry them as ``Field(ge=low,
le=high)``, so that a bad value in a file is named at its own entry."""


@pytree_dataclass
class HParams:
    """One agent's hyperparameters (or a batch of them, with a leading axis).

    Attributes:
        alpha: Learning-rate schedule over episodes; values in (0, 1].
        epsilon: Exploration-rate schedule over episodes; values in [0, 1].
        gamma: Discount in [0, 1].
        bins: Bin count per observation dimension, shape (4,), each >= 1.
        bounds: ``(low, high)`` per dimension, shape (4, 2), low < high.
        bootstrap_terminal: If true, bootstrap through termination too (the
            common tutorial update); default false bootstraps only through
            truncation.
        q_init: Initial value of every table entry (also an exploration
            method: optimistic values above the returns make untried actions
            look best).
        algorithm: Index into :data:`ALGORITHMS`: which TD target
            (:mod:`cartq_jax.learning`).
        n_step: Rewards summed before bootstrapping, 1..:data:`MAX_N_STEP`
            (uncorrected for the off-policy algorithms, as in Rainbow).
        lambda_: Trace decay λ in [0, 1] (Watkins's Q(λ) for ``q_learning``
            and ``double_q``, SARSA(λ) otherwise; replacing traces); 0 is
            one-step. ``n_step > 1`` and ``lambda_ > 0`` exclude each other.
        exploration: Index into :data:`EXPLORATIONS`.
        temperature: Softmax temperature schedule over episodes, > 0
            (return units; only read by ``softmax``).
        tilings: Offset copies of the bin grid (tile coding), 1..
            :data:`MAX_TILINGS`; 1 is plain bins.
        explicit_edges: Use ``edges`` instead of ``linspace`` bins.
        edges: Explicit bin edges per dimension, increasing, NaN-padded;
            shape (4, MAX_EXPLICIT_EDGES). ``bins[d]`` is their count plus one.
        shaping_x: Weight w_x of the shaping potential
            Φ(s) = −(w_x·x² + w_θ·θ²), per m²; >= 0.
        shaping_theta: Weight w_θ, per rad²; >= 0.
        env: Environment physics and episode rules.
        max_episodes: Episode budget, >= 1.
        total_steps: Environment-step budget, >= 1 (:data:`NO_STEP_BUDGET`
            for none).
        threshold: Target for the mean return of the last ``window`` episodes.
        stop_on_threshold: Freeze the agent once the target is reached.
    """

    alpha: Schedule
    epsilon: Schedule
    gamma: float
    bins: np.ndarray  # (4,)
    bounds: np.ndarray  # (4, 2)
    bootstrap_terminal: bool
    q_init: float
    algorithm: int
    n_step: int
    lambda_: float
    exploration: int
    temperature: Schedule
    tilings: int
    explicit_edges: bool
    edges: np.ndarray  # (4, MAX_EXPLICIT_EDGES)
    shaping_x: float
    shaping_theta: float
    env: EnvParams
    max_episodes: int
    total_steps: int
    threshold: float
    stop_on_threshold: bool


@dataclasses.dataclass(frozen=True)
class Shapes:
    """Static sizes of a batch's arrays (the only compile-time parameters).

    Attributes:
        num_states: Rows of every agent's padded table, >= max prod(bins).
        max_edges: Padded edges per dimension, >= max(bins) - 1.
        max_episodes: Capacity of the per-episode records, >= max budget.
        window: Rolling-mean window, episodes (100 for CartPole's rule).
        tilings: Tilings every table has room for, >= max ``tilings``; the
            table has ``tilings * num_states`` rows.
        history: Length of the recent-transition buffer: the largest
            ``n_step`` when some agent uses n-step returns, the trace length
            K when some agent uses traces, else 0.
        features: The optional mechanisms some agent of the batch uses
            (:data:`FEATURES`); the others are compiled out.
    """

    num_states: int
    max_edges: int
    max_episodes: int
    window: int = 100
    tilings: int = 1
    history: int = 0
    features: frozenset[str] = frozenset()

    def __post_init__(self):
        unknown = set(self.features) - set(FEATURES)
        if unknown:
            raise ValueError(f"Shapes.features: unknown {sorted(unknown)}; valid: {FEATURES}")
        object.__setattr__(self, "features", frozenset(self.features))

    @property
    def tables(self) -> int:
        """Tables per agent: 2 when some agent uses double Q, else 1."""
        return 2 if self.uses("double_q") else 1

    def uses(self, feature: str) -> bool:
        """Whether some agent of the batch uses ``feature`` (one of :data:`FEATURES`)."""
        return feature in self.features

    @classmethod
    def for_batch(cls, hparams: HParams, window: int = 100) -> Shapes:
        """The smallest shapes that hold every agent of a concrete batch."""
        bins = np.asarray(hparams.bins).reshape(-1, np.shape(hparams.bins)[-1])
        algorithm = np.asarray(hparams.algorithm).reshape(-1)
        n_step = np.asarray(hparams.n_step).reshape(-1)
        lam = np.asarray(hparams.lambda_).reshape(-1)
        shaping = (np.asarray(hparams.shaping_x) != 0) | (np.asarray(hparams.shaping_theta) != 0)
        used = {
            "sarsa": np.any(algorithm == ALGORITHMS.index("sarsa")),
            "expected_sarsa": np.any(algorithm == ALGORITHMS.index("expected_sarsa")),
            "double_q": np.any(algorithm == ALGORITHMS.index("double_q")),
            "softmax": np.any(np.asarray(hparams.exploration) == EXPLORATIONS.index("softmax")),
            "shaping": np.any(shaping),
            "n_step": np.any(n_step > 1),
            "traces": np.any(lam > 0),
        }
        traces = min(trace_length(hparams), MAX_TRACE_LENGTH) if used["traces"] else 0
        history = max(int(n_step.max()) if used["n_step"] else 0, traces)
        return cls(
            num_states=int(np.prod(bins.astype(np.int64), axis=1).max()),
            max_edges=int(bins.max()) - 1,
            max_episodes=int(np.max(hparams.max_episodes)),
            window=window,
            tilings=int(np.max(hparams.tilings)),
            history=history,
            features=frozenset(name for name, on in used.items() if on),
        )

    def bytes_per_agent(self) -> int:
        """Device memory of one agent's training state, bytes (float32
        tables, per-episode return and length records, the transition
        buffer, scalars)."""
        table_rows = self.tables * self.tilings * self.num_states
        buffer = self.history * (self.tilings + 2)
        return 4 * (table_rows * NUM_ACTIONS + 2 * self.max_episodes + buffer) + 256


FEATURES = ("sarsa", "expected_sarsa", "double_q", "softmax", "shaping", "n_step", "traces")
"""Optional mechanisms a batch compiles in only when some agent uses them
(:attr:`Shapes.features`): an algorithm other than Q-learning, softmax
exploration, reward shaping, n-step returns, eligibility traces."""


def trace_length(hparams: HParams) -> int:
    """The trace length K for a concrete (batched) ``hparams``: the smallest
    K with ``(γλ)^K <= TRACE_TOLERANCE`` for every agent with λ > 0 (0 if
    none), at most :data:`MAX_TRACE_LENGTH` (:func:`validate` refuses more).

    A pair visited K steps ago would carry weight ``(γλ)^K`` times the newest
    one's; dropping it changes its next update by at most that fraction of
    the TD error.
    """
    decay = np.asarray(hparams.gamma, np.float64).reshape(-1) * np.asarray(hparams.lambda_, np.float64).reshape(-1)
    decay = np.broadcast_to(decay, np.asarray(hparams.lambda_).reshape(-1).shape)
    traced = np.asarray(hparams.lambda_).reshape(-1) > 0
    if not np.any(traced):
        return 0
    decay = decay[traced]
    needed = np.where(
        decay >= 1.0,
        MAX_TRACE_LENGTH + 1,
        np.ceil(np.log(TRACE_TOLERANCE) / np.log(np.clip(decay, 1e-300, 1 - 1e-16))),
    )
    return int(max(1, needed.max()))


def _float(v) -> np.ndarray:
    return np.asarray(v, dtype=jax.dtypes.canonicalize_dtype(np.float64))


def make_hparams(
    *,
    alpha: float | dict | Schedule = 0.1,
    epsilon: float | dict | Schedule | None = None,
    gamma: float = 0.99,
    bins: Sequence[int] = PAPER_BINS,
    bounds: Sequence[Sequence[float]] = PAPER_BOUNDS,
    bootstrap_terminal: bool = False,
    q_init: float = 0.0,
    algorithm: str = "q_learning",
    n_step: int = 1,
    lambda_: float = 0.0,
    exploration: str = "epsilon_greedy",
    temperature: float | dict | Schedule = 1.0,
    tilings: int = 1,
    edges: Sequence[Sequence[float]] | None = None,
    shaping_x: float = 0.0,
    shaping_theta: float = 0.0,
    env: EnvParams = EnvParams(),
    max_episodes: int = 1000,
    total_steps: int | None = None,
    threshold: float = 475.0,
    stop_on_threshold: bool = False,
) -> HParams:
    """One agent's :class:`HParams` from Python values; defaults are the seed
    paper's agent on CartPole-v1 (α = 0.1, γ = 0.99, ε from 1 down by 1e-5 per
    episode, 11 bins per dimension; ``epsilon=None`` means that linear
    schedule). Schedules may be given as numbers
    (constant), spec dicts (see :func:`cartq_jax.schedules.from_spec`) or
    :class:`Schedule`. ``algorithm`` and ``exploration`` are names from
    :data:`ALGORITHMS` and :data:`EXPLORATIONS`. ``edges`` (4 increasing
    sequences, one per dimension, each at most :data:`MAX_EXPLICIT_EDGES`
    long) replaces the ``linspace`` bins: ``bins`` then become the edge
    counts plus one and ``bounds`` are not read. Leaves become NumPy arrays
    of fixed dtypes.

    Raises:
        HParamsError: an unknown ``algorithm`` or ``exploration`` name, or
            ``edges`` that are not 4 sequences of at most
            :data:`MAX_EXPLICIT_EDGES` numbers (value ranges are checked
            by :func:`validate`).
    """

    def schedule(s) -> Schedule:
        return s if isinstance(s, Schedule) else schedules.from_spec(s)

    def index(field: str, name: str, names: tuple[str, ...]) -> np.ndarray:
        if name not in names:
            raise HParamsError(field, None, f"{field} must be one of {', '.join(names)}; got {name!r}")
        return np.asarray(names.index(name), dtype=np.int32)

    edge_table = _edge_table(edges)
    if edges is not None:
        bins = [len(e) + 1 for e in edges]
    if epsilon is None:
        epsilon = schedules.linear(1.0, 0.0, 1e-5)
    return HParams(
        alpha=schedule(alpha),
        epsilon=schedule(epsilon),
        gamma=_float(gamma),
        bins=np.asarray(bins, dtype=np.int32),
        bounds=_float(bounds),
        bootstrap_terminal=np.asarray(bootstrap_terminal, dtype=bool),
        q_init=_float(q_init),
        algorithm=index("algorithm", algorithm, ALGORITHMS),
        n_step=np.asarray(n_step, dtype=np.int32),
        lambda_=_float(lambda_),
        exploration=index("exploration", exploration, EXPLORATIONS),
        temperature=schedule(temperature),
        tilings=np.asarray(tilings, dtype=np.int32),
        explicit_edges=np.asarray(edges is not None, dtype=bool),
        edges=_float(edge_table),
        shaping_x=_float(shaping_x),
        shaping_theta=_float(shaping_theta),
        env=_env_arrays(env),
        max_episodes=np.asarray(max_episodes, dtype=np.int32),
        total_steps=np.asarray(NO_STEP_BUDGET if total_steps is None else total_steps, dtype=np.int32),
        threshold=_float(threshold),
        stop_on_threshold=np.asarray(stop_on_threshold, dtype=bool),
    )


def _edge_table(edges: Sequence[Sequence[float]] | None) -> np.ndarray:
    """``edges`` (4 sequences, or None) as a (4, MAX_EXPLICIT_EDGES) table, NaN past each one's end."""
    table = np.full((len(PAPER_BINS), MAX_EXPLICIT_EDGES), np.nan)
    if edges is None:
        return table
    if len(edges) != len(PAPER_BINS) or any(len(e) > MAX_EXPLICIT_EDGES for e in edges):
        raise HParamsError(
            "edges", None, f"edges must be {len(PAPER_BINS)} lists of at most {MAX_EXPLICIT_EDGES} numbers"
        )
    for d, dim_edges in enumerate(edges):
        table[d, : len(dim_edges)] = dim_edges
    return table


def _env_arrays(env: EnvParams) -> EnvParams:
    """``env`` with NumPy leaves of fixed dtypes: the step limit int32, the two switches bool, the rest float."""
    flags = ("semi_implicit", "sutton_barto_reward")

    def leaf(name: str) -> np.ndarray:
        value = getattr(env, name)
        if name == "max_steps_in_episode":
            return np.asarray(value, dtype=np.int32)
        return np.asarray(value, dtype=bool) if name in flags else _float(value)

    return EnvParams(**{f.name: leaf(f.name) for f in dataclasses.fields(EnvParams)})


def stack(agents: Sequence[HParams]) -> HParams:
    """Stack single-agent hyperparameters into a batch (leading agent axis)."""
    if not agents:
        raise ValueError("stack: no agents given")
    return jax.tree.map(lambda *leaves: np.stack(leaves), *agents)


def take(hparams: HParams, index) -> HParams:
    """Agent(s) ``index`` of a batch, as NumPy leaves."""
    return jax.tree.map(lambda leaf: np.asarray(leaf)[index], hparams)


class HParamsError(InputError):
    """An invalid hyperparameter, with where it is as data.

    Attributes:
        field: The dotted field name, e.g. ``"gamma"``, ``"alpha.step"``,
            ``"env.length"``, ``"bins"``.
        agent: The agent's index in the batch, or None for a single agent.
    """

    def __init__(self, field: str, agent: int | None, message: str):
        super().__init__(message)
        self.field, self.agent = field, agent


def _check(name: str, values, ok, allowed: str) -> None:
    values = np.asarray(values)
    bad = ~ok(values)
    if np.any(bad):
        where = np.argwhere(bad)[0]
        agent = int(where[0]) if values.ndim >= 1 and bad.ndim >= 1 else None
        got = values[tuple(where)] if values.ndim else values
        suffix = "" if agent is None else f" (agent {agent})"
        raise HParamsError(name, agent, f"{name} must be {allowed}, got {got.item()!r}{suffix}")


def _check_limits(name: str, values, qualifier: str = "") -> None:
    """``values`` lie in ``LIMITS[name]``: ``in 1..16`` for integer ranges, ``in [0, 1]``, or ``>= 1``."""
    low, high = LIMITS[name]
    if high is None:
        _check(name, values, lambda v: v >= low, f">= {low:g}{qualifier}")
        return
    allowed = f"in {low}..{high}" if isinstance(low, int) else f"in [{low:g}, {high:g}]"
    _check(name, values, lambda v: (v >= low) & (v <= high), allowed + qualifier)


def _check_schedule(name: str, s: Schedule, lo_open: bool, upper: float | None = 1.0) -> None:
    kind = np.asarray(s.kind)
    p = np.asarray(s.p)  # (..., 3)
    _check(f"{name}.kind", kind, lambda k: (k >= 0) & (k < len(schedules.KIND_NAMES)), "0..3")
    low = (lambda v: v > 0) if lo_open else (lambda v: v >= 0)
    if upper is None:
        value = (lambda v: low(v) & np.isfinite(v), "finite and > 0" if lo_open else "finite and >= 0")
    else:
        value = (lambda v: low(v) & (v <= upper), f"in ({0}, {upper:g}]" if lo_open else f"in [0, {upper:g}]")
    positive = (lambda v: (v > 0) & np.isfinite(v), "finite and > 0")
    rules = {
        "value": value,
        "step": (lambda v: (v >= 0) & np.isfinite(v), "finite and >= 0"),
        "rate": positive,
        "divisor": positive,
    }
    for kind_id, kind_name in enumerate(schedules.KIND_NAMES):
        for i, pname in enumerate(schedules.PARAM_NAMES[kind_name]):
            ok, allowed = rules.get(pname, rules["value"])
            field = name if kind_name == "constant" else f"{name}.{pname}"
            _check(field, p[..., i], lambda v, ok=ok, kind_id=kind_id: (kind != kind_id) | ok(v), allowed)


def _first(bad: np.ndarray, batched: bool) -> tuple[int | None, str]:
    agent = int(np.argwhere(bad.reshape(-1))[0][0]) if batched else None
    return agent, "" if agent is None else f" (agent {agent})"


def _check_edges(hparams: HParams) -> None:
    """Explicit edges: finite, strictly increasing, ``bins`` their count + 1."""
    explicit = np.asarray(hparams.explicit_edges).reshape(-1)
    edges = np.asarray(hparams.edges).reshape(-1, *np.shape(hparams.edges)[-2:])  # (agents, 4, E)
    bins = np.asarray(hparams.bins).reshape(-1, 4)
    batched = np.ndim(hparams.explicit_edges) > 0
    for agent in np.flatnonzero(explicit):
        where = f" (agent {agent})" if batched else ""
        for d in range(edges.shape[1]):
            row = edges[agent, d]
            count = int(np.sum(~np.isnan(row)))
            values = row[:count]
            if np.isnan(row[count:]).sum() != row.size - count or not np.all(np.isfinite(values)):
                raise HParamsError(
                    "edges", int(agent) if batched else None, f"edges[{d}] must be finite numbers{where}"
                )
            if np.any(np.diff(values) <= 0):
                raise HParamsError(
                    "edges",
                    int(agent) if batched else None,
                    f"edges[{d}] must be strictly increasing, got {values.tolist()}{where}",
                )
            if bins[agent, d] != count + 1:
                raise HParamsError(
                    "bins",
                    int(agent) if batched else None,
                    f"bins[{d}] must be len(edges[{d}]) + 1 = {count + 1} with explicit edges, "
                    f"got {bins[agent, d]}{where}",
                )


def validate(hparams: HParams, *, max_table_bytes: int = MAX_TABLE_BYTES) -> None:
    """Check a concrete (single or batched) :class:`HParams` before tracing.

    Raises:
        HParamsError: naming the first offending field, its allowed range, the
            value and (for a batch) the agent index.
    """
    _check_schedule("alpha", hparams.alpha, lo_open=True)
    _check_schedule("epsilon", hparams.epsilon, lo_open=False)
    _check_limits("gamma", hparams.gamma)
    bins = _check_bins_and_bounds(hparams)
    _check_limits("max_episodes", hparams.max_episodes)
    _check_limits("total_steps", hparams.total_steps)
    _check_env(hparams.env)
    _check_table_size(bins, max_table_bytes)
    _check("q_init", hparams.q_init, np.isfinite, "finite")
    _check_methods(hparams)
    _check_tilings(hparams)
    for name in ("shaping_x", "shaping_theta"):
        _check(name, getattr(hparams, name), np.isfinite, "finite")
        _check_limits(name, getattr(hparams, name))
    _check("threshold", hparams.threshold, lambda v: ~np.isnan(v), "a number")


def _check_bins_and_bounds(hparams: HParams) -> np.ndarray:
    """``bins`` and ``bounds`` have their shapes and ranges; returns the bins."""
    bins = np.asarray(hparams.bins)
    if bins.shape[-1:] != (4,):
        raise HParamsError("bins", None, f"bins must have 4 entries (one per observation), got shape {bins.shape}")
    _check_limits("bins", bins.reshape(-1, 4).min(axis=1), " in every dimension")
    bounds = np.asarray(hparams.bounds)
    if bounds.shape[-2:] != (4, 2):
        raise HParamsError("bounds", None, f"bounds must be 4 (low, high) pairs, got shape {bounds.shape}")
    pairs = bounds.reshape(-1, 4, 2)
    bad = ~(np.isfinite(pairs).all(axis=2) & (pairs[..., 1] > pairs[..., 0]))  # (agents, 4)
    if bad.any():
        agent, dim = (int(i) for i in np.argwhere(bad)[0])
        where = f" (agent {agent})" if bounds.ndim == 3 else ""
        raise HParamsError(
            "bounds",
            agent if bounds.ndim == 3 else None,
            f"bounds must be finite with low < high, got {pairs[agent, dim].tolist()} in dimension {dim}{where}",
        )
    return bins


def _check_env(env: EnvParams) -> None:
    """The rules: a step cap in range, finite and positive physics."""
    _check_limits("env.max_steps_in_episode", env.max_steps_in_episode)
    for name in ("gravity", "masscart", "masspole", "length", "force_mag", "tau"):
        _check(f"env.{name}", getattr(env, name), np.isfinite, "finite")
    for name in ("masscart", "length", "tau"):
        _check(f"env.{name}", getattr(env, name), lambda v: v > 0, "> 0")
    _check("env.masspole", env.masspole, lambda v: v >= 0, ">= 0")


def _check_table_size(bins: np.ndarray, max_table_bytes: int) -> None:
    """Every agent's Q-table fits ``max_table_bytes``."""
    table_bytes = np.prod(bins.reshape(-1, 4).astype(np.int64), axis=1) * NUM_ACTIONS * 4
    limit = f"<= {max_table_bytes / 2**20:.3g} MiB"
    if np.any(table_bytes > max_table_bytes):
        agent = int(np.argmax(table_bytes > max_table_bytes))
        raise HParamsError(
            "bins",
            agent,
            f"bins give a Q-table of {table_bytes[agent] / 2**20:.1f} MiB, must be {limit} "
            f"(bins {bins.reshape(-1, 4)[agent].tolist()}, agent {agent})",
        )


def _check_methods(hparams: HParams) -> None:
    """The algorithm, multi-step and exploration fields, and their combinations."""
    _check("algorithm", hparams.algorithm, lambda v: (v >= 0) & (v < len(ALGORITHMS)), f"0..{len(ALGORITHMS) - 1}")
    _check_limits("n_step", hparams.n_step)
    _check_limits("lambda_", hparams.lambda_)
    both = (np.asarray(hparams.n_step) > 1) & (np.asarray(hparams.lambda_) > 0)
    if np.any(both):
        agent, where = _first(both, np.ndim(both) > 0)
        raise HParamsError(
            "lambda_", agent, f"lambda_ must be 0 with n_step > 1 (n-step returns and traces are alternatives){where}"
        )
    needed = trace_length(hparams)
    if needed > MAX_TRACE_LENGTH:
        decay = np.asarray(hparams.gamma) * np.asarray(hparams.lambda_)
        agent = int(np.argmax(decay.reshape(-1))) if decay.ndim else None
        raise HParamsError(
            "lambda_",
            agent,
            f"lambda_ * gamma = {float(decay.reshape(-1).max()):.4g} needs traces longer than "
            f"{MAX_TRACE_LENGTH} steps to drop under {TRACE_TOLERANCE:.0%} of the weight; "
            f"use lambda_ * gamma <= {TRACE_TOLERANCE ** (1 / MAX_TRACE_LENGTH):.3f}",
        )
    _check(
        "exploration",
        hparams.exploration,
        lambda v: (v >= 0) & (v < len(EXPLORATIONS)),
        f"0..{len(EXPLORATIONS) - 1}",
    )
    _check_schedule("temperature", hparams.temperature, lo_open=True, upper=None)


def _check_tilings(hparams: HParams) -> None:
    """Tile coding's count, on linspace bins only; explicit edges."""
    _check_limits("tilings", hparams.tilings)
    tiled_edges = (np.asarray(hparams.tilings) > 1) & np.asarray(hparams.explicit_edges)
    if np.any(tiled_edges):
        agent, where = _first(tiled_edges, np.ndim(tiled_edges) > 0)
        raise HParamsError(
            "tilings", agent, f"tilings > 1 needs linspace bins, not explicit edges (tile coding offsets bins){where}"
        )
    _check_edges(hparams)
