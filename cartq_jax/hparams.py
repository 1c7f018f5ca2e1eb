"""Per-agent hyperparameters as one frozen pytree, plus host-side validation.

:class:`HParams` holds everything that may differ between agents of one batch:
schedules, discount, discretizer, update variant, environment physics, budgets
and stopping rule. All of it is traced, so a batch is a struct of arrays with a
leading agent axis (:func:`stack`) and changing any value never recompiles.
Only array shapes are static; they live in :class:`Shapes`, derived from a
concrete batch.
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

MAX_EPISODE_STEPS = 1 << 24
"""Largest ``env.max_steps_in_episode``: episode lengths are recorded as
float32, which holds every integer up to here exactly."""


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
        q_init: Initial value of every table entry.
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
    """

    num_states: int
    max_edges: int
    max_episodes: int
    window: int = 100

    @classmethod
    def for_batch(cls, hparams: HParams, window: int = 100) -> Shapes:
        """The smallest shapes that hold every agent of a concrete batch."""
        bins = np.asarray(hparams.bins).reshape(-1, np.shape(hparams.bins)[-1])
        return cls(
            num_states=int(np.prod(bins.astype(np.int64), axis=1).max()),
            max_edges=int(bins.max()) - 1,
            max_episodes=int(np.max(hparams.max_episodes)),
            window=window,
        )

    def bytes_per_agent(self) -> int:
        """Device memory of one agent's training state, bytes (float32 table,
        per-episode return and length records, scalars)."""
        return 4 * (self.num_states * NUM_ACTIONS + 2 * self.max_episodes) + 256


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
    :class:`Schedule`. Leaves become NumPy arrays of fixed dtypes."""

    def schedule(s) -> Schedule:
        return s if isinstance(s, Schedule) else schedules.from_spec(s)

    if epsilon is None:
        epsilon = schedules.linear(1.0, 0.0, 1e-5)

    env = EnvParams(
        **{
            f.name: (
                np.asarray(getattr(env, f.name), dtype=np.int32)
                if f.name == "max_steps_in_episode"
                else np.asarray(getattr(env, f.name), dtype=bool)
                if f.name in ("semi_implicit", "sutton_barto_reward")
                else _float(getattr(env, f.name))
            )
            for f in dataclasses.fields(EnvParams)
        }
    )
    return HParams(
        alpha=schedule(alpha),
        epsilon=schedule(epsilon),
        gamma=_float(gamma),
        bins=np.asarray(bins, dtype=np.int32),
        bounds=_float(bounds),
        bootstrap_terminal=np.asarray(bootstrap_terminal, dtype=bool),
        q_init=_float(q_init),
        env=env,
        max_episodes=np.asarray(max_episodes, dtype=np.int32),
        total_steps=np.asarray(NO_STEP_BUDGET if total_steps is None else total_steps, dtype=np.int32),
        threshold=_float(threshold),
        stop_on_threshold=np.asarray(stop_on_threshold, dtype=bool),
    )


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


def _check_schedule(name: str, s: Schedule, lo_open: bool) -> None:
    kind = np.asarray(s.kind)
    p = np.asarray(s.p)  # (..., 3)
    _check(f"{name}.kind", kind, lambda k: (k >= 0) & (k < len(schedules.KIND_NAMES)), "0..3")
    unit = (lambda v: (v > 0) & (v <= 1)) if lo_open else (lambda v: (v >= 0) & (v <= 1))
    positive = (lambda v: (v > 0) & np.isfinite(v), "finite and > 0")
    rules = {
        "value": (unit, "in (0, 1]" if lo_open else "in [0, 1]"),
        "step": (lambda v: (v >= 0) & np.isfinite(v), "finite and >= 0"),
        "rate": positive,
        "divisor": positive,
    }
    for kind_id, kind_name in enumerate(schedules.KIND_NAMES):
        for i, pname in enumerate(schedules.PARAM_NAMES[kind_name]):
            ok, allowed = rules.get(pname, rules["value"])
            field = name if kind_name == "constant" else f"{name}.{pname}"
            _check(field, p[..., i], lambda v, ok=ok, kind_id=kind_id: (kind != kind_id) | ok(v), allowed)


def validate(hparams: HParams, *, max_table_bytes: int = MAX_TABLE_BYTES) -> None:
    """Check a concrete (single or batched) :class:`HParams` before tracing.

    Raises:
        HParamsError: naming the first offending field, its allowed range, the
            value and (for a batch) the agent index.
    """
    _check_schedule("alpha", hparams.alpha, lo_open=True)
    _check_schedule("epsilon", hparams.epsilon, lo_open=False)
    _check("gamma", hparams.gamma, lambda v: (v >= 0) & (v <= 1), "in [0, 1]")
    bins = np.asarray(hparams.bins)
    if bins.shape[-1:] != (4,):
        raise HParamsError("bins", None, f"bins must have 4 entries (one per observation), got shape {bins.shape}")
    _check("bins", bins.reshape(-1, 4).min(axis=1), lambda v: v >= 1, ">= 1 in every dimension")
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
    _check("max_episodes", hparams.max_episodes, lambda v: v >= 1, ">= 1")
    _check("total_steps", hparams.total_steps, lambda v: v >= 1, ">= 1")
    _check(
        "env.max_steps_in_episode",
        hparams.env.max_steps_in_episode,
        lambda v: (v >= 1) & (v <= MAX_EPISODE_STEPS),
        f"in 1..{MAX_EPISODE_STEPS}",
    )
    for name in ("gravity", "masscart", "masspole", "length", "force_mag", "tau"):
        _check(f"env.{name}", getattr(hparams.env, name), np.isfinite, "finite")
    for name in ("masscart", "length", "tau"):
        _check(f"env.{name}", getattr(hparams.env, name), lambda v: v > 0, "> 0")
    _check("env.masspole", hparams.env.masspole, lambda v: v >= 0, ">= 0")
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
    _check("q_init", hparams.q_init, np.isfinite, "finite")
    _check("threshold", hparams.threshold, lambda v: ~np.isnan(v), "a number")
