"""Population-based training (Jaderberg et al. 2017) with the rules and
defaults of Ray Tune's ``PopulationBasedTraining``.

This module holds the pure exploit/explore step, :func:`exploit_explore`: given
the members' scores and hyperparameters it decides which members copy a
better one (exploit) and what hyperparameters they continue with (explore).
It is a jit-able function of a typed key and arrays, with no state, so one
population step is reproducible from its key on any device and layout.
:class:`PBTScheduler` drives the streaming engine with it: it calls this step
at each perturbation interval and copies the Q-tables of the chosen parents.

Ray's rules, kept here:

* The bottom and top quantiles hold ``ceil(members * quantile)`` members each,
  at most ``members // 2`` (:func:`quantile_size`); the default quantile is
  0.25.
* A member of the bottom quantile copies a member of the top quantile chosen
  uniformly at random, then explores its hyperparameters: each is resampled
  with probability ``resample_probability`` (default 0.25), else perturbed:
  multiplied by 0.8 or 1.2 (continuous and integer), or moved one choice down
  or up (an ordered list of choices), clipped to its range.

Additions for Q-tables: members belong to groups (the same Q-table shape, e.g.
the same bins) and copy only within their group, and :data:`FIXED`
hyperparameters never change.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from cartq_jax._struct import pytree_dataclass
from cartq_jax.engine.scheduler import Scheduler, SeedGroups, Stop, Work
from cartq_jax.sweep.halving import METRICS

CONTINUOUS, INTEGER, ORDINAL, FIXED = 0, 1, 2, 3
KIND_NAMES = ("continuous", "integer", "ordinal", "fixed")
"""Names of the dimension kinds, indexed by kind."""


@pytree_dataclass
class Dims:
    """How each of the D searched hyperparameters is explored.

    Attributes:
        kind: (D,) int32: :data:`CONTINUOUS` (a float in ``[low, high]``),
            :data:`INTEGER` (an integer in ``[low, high]``), :data:`ORDINAL`
            (a choice index in ``[0, count)``) or :data:`FIXED` (never changes:
            e.g. choices that shape the Q-table, such as bins).
        low: (D,) float: lower bound (CONTINUOUS, INTEGER), else unused.
        high: (D,) float: upper bound, inclusive (CONTINUOUS, INTEGER), else unused.
        log: (D,) bool: resample log-uniformly (CONTINUOUS, INTEGER; needs
            ``low > 0``).
        count: (D,) int32: number of choices (ORDINAL, FIXED), else 1.
    """

    kind: jax.Array  # (D,) int32
    low: jax.Array  # (D,) float
    high: jax.Array  # (D,) float
    log: jax.Array  # (D,) bool
    count: jax.Array  # (D,) int32


def make_dims(
    kinds: Sequence[int],
    lows: Sequence[float],
    highs: Sequence[float],
    logs: Sequence[bool],
    counts: Sequence[int],
) -> Dims:
    """:class:`Dims` from Python sequences of equal length D, with NumPy leaves
    (floats in float64 where x64 is on, else float32).

    Raises:
        ValueError: sequences of different lengths, an unknown kind,
            ``low > high``, a log dimension with ``low <= 0``, or a count < 1.
    """
    lengths = {len(kinds), len(lows), len(highs), len(logs), len(counts)}
    if len(lengths) != 1:
        raise ValueError(f"make_dims: kinds, lows, highs, logs and counts must have one length, got {sorted(lengths)}")
    float_dtype = jax.dtypes.canonicalize_dtype(np.float64)
    dims = Dims(
        kind=np.asarray(kinds, np.int32).reshape(-1),
        low=np.asarray(lows, float_dtype).reshape(-1),
        high=np.asarray(highs, float_dtype).reshape(-1),
        log=np.asarray(logs, bool).reshape(-1),
        count=np.asarray(counts, np.int32).reshape(-1),
    )
    if not np.isin(dims.kind, (CONTINUOUS, INTEGER, ORDINAL, FIXED)).all():
        raise ValueError(f"make_dims: kinds must be in 0..3 ({', '.join(KIND_NAMES)}), got {list(kinds)}")
    ranged = (dims.kind == CONTINUOUS) | (dims.kind == INTEGER)
    if (ranged & ~(dims.low <= dims.high)).any():
        raise ValueError(f"make_dims: need low <= high on continuous and integer dims, got {list(lows)}, {list(highs)}")
    if (ranged & dims.log & ~(dims.low > 0)).any():
        raise ValueError(f"make_dims: log dims need low > 0, got {list(lows)}")
    if (dims.count < 1).any():
        raise ValueError(f"make_dims: counts must be >= 1, got {list(counts)}")
    return dims


@pytree_dataclass
class Step:
    """The outcome of one exploit/explore step over M members.

    Attributes:
        parent: (M,) int32: the member each member continues from (its
            Q-table and agent state); itself if it did not exploit.
        values: (M, D), the dtype of the input values: its hyperparameters
            after the step.
        exploited: (M,) bool: copied a top member (and explored).
    """

    parent: jax.Array  # (M,) int32
    values: jax.Array  # (M, D)
    exploited: jax.Array  # (M,) bool


def quantile_size(members: int, quantile: float) -> int:
    """Members in each of the bottom and top quantiles: ``ceil(members *
    quantile)``, at most ``members // 2`` (Ray Tune's rule), so the quantiles
    never overlap; 0 for a single member.

    Raises:
        ValueError: ``quantile`` outside ``[0, 0.5]`` (as Ray).
    """
    if not 0.0 <= quantile <= 0.5:
        raise ValueError(f"quantile must be in [0, 0.5], got {quantile}")
    return min(math.ceil(members * quantile), members // 2)


def exploit_explore(
    key: jax.Array,
    scores: jax.Array,
    values: jax.Array,
    group: jax.Array,
    dims: Dims,
    *,
    quantile: float = 0.25,
    resample_probability: float | jax.Array = 0.25,
    factors: tuple[float, float] = (0.8, 1.2),
) -> Step:
    """One PBT exploit/explore step: the bottom quantile copies the top one.

    Ranking: members are ranked by score, best first, NaN last, ties by member
    index ascending. With ``n = quantile_size(M, quantile)``, the top are the
    first ``n`` and the bottom the last ``n``.

    Exploit: each bottom member ``i`` whose group has a top member picks one
    of the top members with ``group == group[i]`` uniformly at random as
    ``parent[i]``, sets ``exploited[i]`` and continues with
    ``explore(values[parent[i]])``. A bottom member whose group has no top
    member, and every member not in the bottom, keeps itself as parent and its
    values, not exploited.

    Explore, independently per (member, dim):

    * with probability ``resample_probability``, resample: CONTINUOUS uniform
      in ``[low, high]`` (log-uniform if ``log``); INTEGER a uniform integer in
      ``[low, high]`` inclusive (if ``log``: log-uniform in ``[low, high]``,
      then rounded); ORDINAL a uniform index in ``[0, count)``;
    * otherwise perturb, each way with probability 1/2: CONTINUOUS ``value *
      factors[0]`` or ``value * factors[1]``, clipped to ``[low, high]``;
      INTEGER ``round(value * factor)`` (half to even) clipped to ``[low,
      high]`` (so 1 stays 1 under the default factors); ORDINAL ``index - 1``
      or ``index + 1`` clipped to ``[0, count - 1]`` (Ray's rule for lists);
    * FIXED never changes: it keeps the parent's value, which is the member's
      own when ``group`` encodes the FIXED dims.

    Pure and jit-able: ``quantile`` and ``factors`` must be static (``n``
    depends on ``quantile`` and the static M); ``resample_probability`` may be
    traced. ``key`` is split into independent subkeys for the parent choice,
    the resample coin, the factor coin and the resampled values, so the same
    key gives the same :class:`Step`, bit for bit.

    Args:
        key: A typed key (``jax.random.key``), consumed.
        scores: (M,) float: higher is better; NaN ranks last.
        values: (M, D) float: hyperparameters; ORDINAL and FIXED dims hold
            choice indices as floats.
        group: (M,) int: members may copy only from the same group (the same
            Q-table shape).
        dims: How each of the D dims is explored (:func:`make_dims`).
        quantile: Fraction of members in each of the bottom and top quantiles,
            in ``[0, 0.5]``.
        resample_probability: Probability, in ``[0, 1]``, that an explored
            value is resampled rather than perturbed.
        factors: The two perturbation factors for CONTINUOUS and INTEGER dims.

    Returns:
        The :class:`Step`: parents (M,) int32, values (M, D), exploited (M,) bool.
    """
    scores = jnp.asarray(scores)
    values = jnp.asarray(values)
    group = jnp.asarray(group)
    members = scores.shape[0]
    n = quantile_size(members, quantile)
    index = jnp.arange(members, dtype=jnp.int32)  # (M,)
    if n == 0:
        return Step(parent=index, values=values, exploited=jnp.zeros(members, bool))
    parent_key, coin_key, factor_key, sample_key = jax.random.split(key, 4)
    parent, exploited = _exploit(parent_key, scores, group, n)
    source = values[parent]  # (M, D)
    explored = _explore((coin_key, factor_key, sample_key), source, dims, resample_probability, factors)
    new_values = jnp.where(exploited[:, None], explored, values)  # (M, D)
    return Step(parent=parent, values=new_values.astype(values.dtype), exploited=exploited)


def _exploit(key: jax.Array, scores: jax.Array, group: jax.Array, n: int) -> tuple[jax.Array, jax.Array]:
    """Rank the members (NaN last, then score descending, then index) and let
    each of the bottom ``n`` pick a top member of its own group uniformly:
    ``(parent, exploited)``, each (M,)."""
    members = scores.shape[0]
    index = jnp.arange(members, dtype=jnp.int32)  # (M,)
    missing = jnp.isnan(scores)  # (M,)
    finite = jnp.where(missing, 0.0, scores)  # (M,)
    # index as the last key breaks ties; lax.sort compares 0.0 and -0.0 as equal.
    _, _, order = jax.lax.sort((missing.astype(jnp.int32), -finite, index), num_keys=3)  # (M,) best first
    rank = jnp.zeros(members, jnp.int32).at[order].set(index)  # (M,) 0 = best
    top = order[:n]  # (n,)
    bottom = rank >= members - n  # (M,)
    candidate = group[top][None, :] == group[:, None]  # (M, n)
    logits = jnp.where(candidate, 0.0, -jnp.inf)  # (M, n)
    choice = jax.random.categorical(key, logits, axis=-1)  # (M,) index into top
    exploited = bottom & candidate.any(axis=1)  # (M,)
    return jnp.where(exploited, top[choice], index).astype(jnp.int32), exploited


def _explore(keys, source: jax.Array, dims: Dims, resample_probability, factors: tuple[float, float]) -> jax.Array:
    """``source`` (M, D) explored per (member, dim) by :func:`exploit_explore`'s
    rules; ``keys``: the resample coin's, the factor coin's and the samples'."""
    coin_key, factor_key, sample_key = keys
    dtype = source.dtype
    kind = jnp.asarray(dims.kind)[None, :]  # (1, D)
    low = jnp.asarray(dims.low, dtype)[None, :]  # (1, D)
    high = jnp.asarray(dims.high, dtype)[None, :]  # (1, D)
    log = jnp.asarray(dims.log)[None, :]  # (1, D)
    last = (jnp.asarray(dims.count) - 1).astype(dtype)[None, :]  # (1, D) highest choice index
    shape = source.shape

    resample = jax.random.uniform(coin_key, shape) < resample_probability  # (M, D)
    up = jax.random.bernoulli(factor_key, 0.5, shape)  # (M, D)
    u = jax.random.uniform(sample_key, shape, dtype)  # (M, D) in [0, 1)

    log_low = jnp.log(jnp.where(log, low, 1.0))  # (1, D) 0 where not log, to keep NaN out
    log_high = jnp.log(jnp.where(log, high, 1.0))
    log_uniform = jnp.exp(log_low + u * (log_high - log_low))  # (M, D)
    drawn_float = jnp.where(log, log_uniform, low + u * (high - low))  # (M, D)
    drawn_int = jnp.where(log, jnp.round(log_uniform), jnp.floor(low + u * (high - low + 1.0)))  # (M, D)
    drawn_index = jnp.floor(u * (last + 1.0))  # (M, D)

    factor = jnp.where(up, jnp.asarray(factors[1], dtype), jnp.asarray(factors[0], dtype))  # (M, D)
    perturbed_float = source * factor
    perturbed_int = jnp.round(source * factor)
    perturbed_index = source + jnp.where(up, 1.0, -1.0).astype(dtype)

    new_float = jnp.clip(jnp.where(resample, drawn_float, perturbed_float), low, high)
    new_int = jnp.clip(jnp.where(resample, drawn_int, perturbed_int), low, high)
    new_index = jnp.clip(jnp.where(resample, drawn_index, perturbed_index), 0.0, last)
    return jax.lax.select_n(
        jnp.broadcast_to(kind, shape), new_float, new_int, new_index, source
    )  # (M, D), by kind: CONTINUOUS, INTEGER, ORDINAL, FIXED


# --------------------------------------------------------------- the scheduler

_exploit_explore = jax.jit(exploit_explore, static_argnames=("quantile", "factors"))
"""One compiled program (kept by the compilation cache) instead of an
eager op-by-op first call, which compiles every operation on its own."""


def initial_values(key: jax.Array, dims: Dims, members: int) -> jax.Array:
    """The first population: every dim drawn from its range or choices as
    :func:`exploit_explore` resamples (FIXED choices too); (members, D)."""
    d = len(np.asarray(dims.kind))
    u = jax.random.uniform(key, (members, d))  # (M, D) in [0, 1)
    kind = jnp.asarray(dims.kind)[None, :]
    low, high = jnp.asarray(dims.low, u.dtype)[None, :], jnp.asarray(dims.high, u.dtype)[None, :]
    log = jnp.asarray(dims.log)[None, :]
    count = jnp.asarray(dims.count).astype(u.dtype)[None, :]
    log_low, log_high = jnp.log(jnp.where(log, low, 1.0)), jnp.log(jnp.where(log, high, 1.0))
    log_uniform = jnp.exp(log_low + u * (log_high - log_low))
    drawn_float = jnp.clip(jnp.where(log, log_uniform, low + u * (high - low)), low, high)
    drawn_int = jnp.clip(jnp.where(log, jnp.round(log_uniform), jnp.floor(low + u * (high - low + 1.0))), low, high)
    drawn_index = jnp.minimum(jnp.floor(u * count), count - 1)
    shape = (members, d)
    return jax.lax.select_n(jnp.broadcast_to(kind, shape), drawn_float, drawn_int, drawn_index, drawn_index)


@dataclasses.dataclass(frozen=True)
class Encoding:
    """How samples of a ``[space]`` map to the D columns PBT explores.

    Attributes:
        columns: ``(sample key, dimension)`` per column: a Range's name, or a
            schedule space's ``"alpha.minimum"``; the dimension is the Range,
            or the Choices.
        dims: How each column is explored.
    """

    columns: tuple[tuple[str, Any], ...]
    dims: Dims

    @classmethod
    def of(cls, space: dict[str, Any]) -> Encoding:
        """The encoding of ``space`` as :func:`~cartq_jax.sweep.config.space_params` flattens it."""
        from cartq_jax.sweep.config import Choices

        columns, kinds, lows, highs, logs, counts = [], [], [], [], [], []
        for name, dim in space.items():
            columns.append((name, dim))
            if isinstance(dim, Choices):
                # The representation shapes the Q-table: members keep theirs.
                kinds.append(FIXED if name in SHAPING_KEYS else ORDINAL)
                lows.append(0.0), highs.append(len(dim.values) - 1.0), logs.append(False)
                counts.append(len(dim.values))
            else:
                kinds.append(INTEGER if dim.integer else CONTINUOUS)
                lows.append(dim.low), highs.append(dim.high), logs.append(dim.log), counts.append(1)
        return cls(tuple(columns), make_dims(kinds, lows, highs, logs, counts))

    def sample(self, row: np.ndarray) -> dict[str, Any]:
        """The ``[space]`` sample of one member's (D,) values."""
        from cartq_jax.sweep.config import Choices, Range

        out: dict[str, Any] = {}
        for (name, dim), v in zip(self.columns, np.asarray(row, np.float64).tolist(), strict=True):
            if isinstance(dim, Choices):
                out[name] = dim.values[round(v)]
            elif isinstance(dim, Range) and dim.integer:
                out[name] = round(v)
            else:
                out[name] = float(v)
        return out

    def text(self, sample: dict[str, Any]) -> dict[str, Any]:
        """A sample for tables: choices as their short labels (``1·1·6·12``),
        numbers as they are."""
        from cartq_jax.sweep.config import Choices
        from cartq_jax.sweep.labels import describe_value

        dims = dict(self.columns)

        def label(k: str, v: Any) -> Any:
            if not isinstance(dims[k], Choices) or isinstance(v, bool | int | float):
                return v
            if isinstance(v, dict) and "bins" in v:  # a discretizer: its bins tell the choices apart
                return describe_value("bins", v["bins"])
            return describe_value(k, v)

        return {k: label(k, v) for k, v in sample.items()}


SHAPING_KEYS = ("discretizer", "bins", "tilings")
"""``[space]`` keys whose choices shape the Q-table, which PBT never changes."""


class PBTScheduler(SeedGroups):
    """Synchronous population-based training as a scheduler.

    Every member is one configuration trained on the tuning seeds (agent
    ``m * seeds + s`` is seed ``s`` of member ``m``), scored by ``metric``
    over its seeds. All members train to episode ``interval``, then the
    step (:func:`exploit_explore`, with the key
    ``fold_in(key(seed), generation)``) runs on the whole population:
    each exploiting member's seeds load their parent's seeds' checkpoints
    (seed ``s`` from seed ``s``: Q-tables and where they stand,
    :data:`~cartq_jax.engine.stream.COPIED_FIELDS`) and its explored
    hyperparameters, and everyone trains on to ``2 · interval``, and so on up
    to ``max_episodes``. Each agent keeps its own key, counters and records.
    Choices that shape the Q-table (:data:`SHAPING_KEYS`: the discretizer)
    are FIXED: an exploiting member takes its parent's with the table, and
    they are never perturbed or resampled, which would make the copied table
    meaningless.

    Generations wait for the whole population (Jaderberg et al.'s
    synchronous variant), so every decision depends only on the scores: a run
    is reproducible from its seed on any layout, unlike Ray's asynchronous
    PBT, where a trial exploits whatever the others reported so far.

    Args:
        config: The search (``[space]``, ``[search]``, ``[run]``).
        build: One agent's hyperparameters from a sample of ``[space]``.
    """

    STATE = ("values", "generation", "lineage", "trace", "scores", "arrived", "history")

    def __init__(self, config, build):
        s, run = config.search, config.run
        super().__init__(run.seeds, s.metric, METRICS[s.metric])
        from cartq_jax.sweep.config import space_params

        self.encoding = Encoding.of(space_params(config))
        self.build = build
        self.members = s.trials
        self.quantile, self.resample_probability = s.quantile, s.resample_probability
        self.max_episodes = run.max_episodes
        self.boundaries = [*range(s.interval, run.max_episodes, s.interval), run.max_episodes]
        self.key = jax.random.fold_in(jax.random.key(run.seed), 0x5EB7)
        first = jax.random.fold_in(self.key, 0)
        self.values = np.asarray(initial_values(first, self.encoding.dims, self.members))  # (M, D)
        # One group: the compiled program pads every table to one shape, and
        # an exploiting member takes its parent's representation with its table.
        self.group = np.zeros(self.members, np.int32)  # (M,)
        self.generation = 0
        self.lineage: list[dict[str, Any]] = []
        self.trace: list[list[list[float]]] = []  # per generation, (M, D) values trained with
        self.scores: list[list[float]] = []  # per generation, (M,)
        self.arrived: set[int] = set()
        self.history: list[dict[str, Any]] = []
        self.overhead_s = {"pbt_step": 0.0}  # seconds in the exploit/explore steps (this session)
        self._send(changed=range(self.members))
        self._log(np.arange(self.members), np.zeros(self.members, bool))

    def hparams_of(self, m: int):
        """Member ``m``'s hyperparameters now."""
        return self.build(self.encoding.sample(self.values[m]))

    def _send(self, changed) -> None:
        limit = self.boundaries[self.generation]
        changed = set(changed)
        for m in range(self.members):
            hp = self.hparams_of(m) if m in changed else None
            for a in self.agents(m):
                last = self.last.get(a)
                if last is not None and last.complete:
                    self.arrived.add(a)  # finished early (threshold or step budget): it stays
                else:
                    self.resume([Work(a, limit, hp)])

    def _log(self, parent, exploited) -> None:
        """One lineage row per member for the generation starting now (its
        score is filled in when the generation ends)."""
        episode = 0 if self.generation == 0 else self.boundaries[self.generation - 1]
        self.trace.append(np.asarray(self.values, np.float64).tolist())
        for m in range(self.members):
            self.lineage.append(
                {
                    "generation": self.generation,
                    "first_episode": episode,
                    "member": m,
                    "parent": int(parent[m]),
                    "exploited": bool(exploited[m]),
                    "score": math.nan,
                    **self.encoding.text(self.encoding.sample(self.values[m])),
                }
            )

    def _generation_done(self) -> None:
        scores = np.asarray([self.score(m) for m in range(self.members)], np.float64)
        self.scores.append(scores.tolist())
        for row in self.lineage[-self.members :]:
            row["score"] = float(scores[row["member"]])
        best = int(min(range(self.members), key=lambda m: (np.isnan(scores[m]), -np.nan_to_num(scores[m]), m)))
        self.history.append(
            {
                "config": best,
                "generation": self.generation,
                "episodes": self.boundaries[self.generation],
                "score": float(scores[best]),
                "agent_steps": self.steps,
            }
        )
        if self.generation == len(self.boundaries) - 1:
            self.generation += 1
            return
        t0 = time.perf_counter()
        step = _exploit_explore(
            jax.random.fold_in(self.key, self.generation + 1),
            jnp.asarray(scores, jnp.float32),
            jnp.asarray(self.values),
            jnp.asarray(self.group),
            self.encoding.dims,
            quantile=self.quantile,
            resample_probability=self.resample_probability,
        )
        parent, exploited = np.asarray(step.parent), np.asarray(step.exploited)
        self.values = np.asarray(step.values)
        paused = {a for a, stop in self.last.items() if not stop.complete}
        for m in np.flatnonzero(exploited):
            for dst, src in zip(self.agents(int(m)), self.agents(int(parent[m])), strict=True):
                if dst in paused and src in paused:
                    self.copy(dst, src)
        self.generation += 1
        self.arrived = set()
        self._log(parent, exploited)
        self._send(changed=np.flatnonzero(exploited).tolist())
        self.overhead_s["pbt_step"] += time.perf_counter() - t0

    def winner(self) -> int:
        """The best member at ``max_episodes``."""
        return self.history[-1]["config"]

    def schedule(self, m: int) -> list[tuple[int, dict[str, Any]]]:
        """Member ``m``'s hyperparameter schedule as it was trained: ``(first
        episode, sample)`` per generation, following its table back through
        the members it copied (the schedule PBT found, to replay from scratch)."""
        parents = {(r["generation"], r["member"]): r["parent"] for r in self.lineage}
        out, member = [], m
        for g in range(len(self.boundaries) - 1, -1, -1):
            first = 0 if g == 0 else self.boundaries[g - 1]
            out.append((first, self.encoding.sample(np.asarray(self.trace[g][member]))))
            member = parents[(g, member)]  # whose table it continued at this generation's start
        return out[::-1]

    # ------------------------------------------------------------- decisions

    def on_result(self, stop: Stop) -> None:
        self.arrived.add(stop.agent)
        if len(self.arrived) == self.members * self.seeds and not self.queue and not self.running:
            self._generation_done()


class ScheduleReplay(Scheduler):
    """Agents trained from scratch on a hyperparameter schedule: each
    ``(first episode, hparams)`` segment in force from its first episode
    (PBT's schedule, replayed on held-out seeds as Ray Tune's
    ``PopulationBasedTrainingReplay`` does). Agents pause at every segment's
    end and resume with the next segment's hyperparameters."""

    STATE = ("segment",)
    reactive = True

    def __init__(self, schedule, agents: int, max_episodes: int):
        super().__init__()
        self.starts = [int(e) for e, _ in schedule]
        self.hparams = [hp for _, hp in schedule]
        self.max_episodes = max_episodes
        self.segment = np.zeros(agents, np.int64)
        self.resume(Work(a, self._end(0), self.hparams[0]) for a in range(agents))

    def _end(self, k: int) -> int:
        return self.starts[k + 1] if k + 1 < len(self.starts) else self.max_episodes

    def on_result(self, stop: Stop) -> None:
        a = stop.agent
        if not stop.complete and self.segment[a] + 1 < len(self.starts):
            k = self.segment[a] = self.segment[a] + 1
            self.resume([Work(a, self._end(int(k)), self.hparams[k])])
