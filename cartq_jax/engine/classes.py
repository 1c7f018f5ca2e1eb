"""Shape classes: which agents of a run share one compiled chunk program.

A chunk program is compiled for one :class:`~cartq_jax.hparams.Shapes`, and
every agent in it pays for those shapes: the largest table, the most tilings,
the longest transition buffer and every optional mechanism that any agent of
the program uses. :func:`plan` partitions a run's agents into *classes* that
each get a program sized for their own shapes, and merges two classes only
when the cost model (:data:`STEP_COST`) predicts the merge costs little.

Padding is exact: an agent trains bit for bit the same in any program whose
shapes hold its own (``tests/test_methods.py``), except for one thing, the
trace length K of eligibility traces, which the program's ``history`` fixes
for all its traced agents. Classes therefore never merge traced agents of
different K, and every traced agent trains with its own K: its results
depend only on its own seed and hyperparameters.

Every class shares the run's ``max_episodes``, ``window`` and ``max_edges``,
so records line up, and policy tables are returned in the run's *union*
layout (:func:`to_union`), whatever class trained them.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from cartq_jax.hparams import HParams, Shapes, take
from cartq_jax.learning import DOUBLE_Q

STEP_COST = {
    "base": 1.0,
    "tiling": 0.65,
    "history": 0.09,
    "trace": 0.11,
    "trace_tiling": 0.019,
    "feature": 0.02,
    "rows": 0.004,
}
"""Predicted cost of one agent-step of a program, relative to one-tiling
Q-learning (``base``), from ``python -m experiments.benchmark``'s method rows
(``docs/performance.md``, "Shape classes"): each tiling past the first adds
``tiling``; each buffer row adds ``history`` (n-step) or, under traces,
``trace + trace_tiling * (tilings - 1)``; every other compiled-in feature
(SARSA, Expected SARSA, Double Q, softmax, shaping) adds ``feature``; and
each doubling of the table's rows past :data:`SMALLEST_BUCKET` adds ``rows``
(a larger table is slower to reach in cache, barely: 11^4 rows cost about
3% more than 72 rows)."""

MERGE_TOLERANCE = 0.10
"""Two classes merge when the merged program's predicted cost exceeds the
sum of theirs by at most this fraction (one program fewer to compile)."""

SMALLEST_BUCKET = 64
"""Table rows are rounded up to a power of 2, at least this, at most the run's own."""


@dataclasses.dataclass(frozen=True)
class Layout:
    """A run's classes.

    Attributes:
        classes: Each class's shapes.
        of: Each agent's class, shape (agents,).
        union: The smallest shapes that hold every agent: the layout of the
            policy tables and records a run returns.
    """

    classes: tuple[Shapes, ...]
    of: np.ndarray  # (agents,) int64
    union: Shapes

    @classmethod
    def single(cls, shapes: Shapes, num_agents: int) -> Layout:
        """Every agent in one program of ``shapes`` (today's union program)."""
        return cls((shapes,), np.zeros(num_agents, np.int64), shapes)

    def union_policies(
        self, agents: np.ndarray, policies: Sequence[np.ndarray], hparams: HParams, dtype: Any = None
    ) -> np.ndarray:
        """``agents``' policy tables, each from its class's layout to the union's, stacked in one
        array (:func:`to_union`, written in place: no table is copied twice).

        Args:
            agents: The agents, shape (n,).
            policies: Their tables, each (class tilings * class num_states, 2).
            hparams: Every agent's hyperparameters, stacked: the rows no step
                touched hold ``q_init`` (twice it in Double Q's summed tables).
            dtype: The tables' dtype (default: the first table's; give it for none).

        Returns:
            Shape (n, union.tilings * union.num_states, 2).
        """
        dtype = policies[0].dtype if dtype is None else dtype
        out = np.empty((len(agents), self.union.tilings * self.union.num_states, 2), dtype)
        for i, (agent, policy) in enumerate(zip(agents, policies, strict=True)):
            shapes = self.classes[int(self.of[agent])]
            pad = np.asarray(hparams.q_init[agent], dtype)
            if shapes.uses("double_q") and int(hparams.algorithm[agent]) == DOUBLE_Q:
                pad = pad + pad  # the sum of both tables' untouched rows
            to_union(policy, shapes, self.union, pad, out=out[i])
        return out

    def agents(self, c: int) -> np.ndarray:
        """The agents of class ``c``, in index order."""
        return np.flatnonzero(self.of == c)

    def describe(self) -> list[str]:
        """One line per class: its agents and shapes."""
        return [f"class {c}: {len(self.agents(c))} agents, {name(s)}" for c, s in enumerate(self.classes)]


def name(shapes: Shapes) -> str:
    """A short name of a class's shapes, for messages."""
    features = "+".join(sorted(shapes.features)) or "q_learning"
    tables = f"{shapes.num_states} rows x {shapes.tilings} tilings x {shapes.tables} tables"
    return f"{tables}, history {shapes.history}, {features}"


def step_cost(shapes: Shapes) -> float:
    """Predicted cost of one agent-step of a program of ``shapes`` (:data:`STEP_COST`)."""
    c = STEP_COST
    cost = c["base"] + c["tiling"] * (shapes.tilings - 1)
    if shapes.uses("traces"):
        cost += shapes.history * (c["trace"] + c["trace_tiling"] * (shapes.tilings - 1))
    elif shapes.uses("n_step"):
        cost += shapes.history * c["history"]
    other = shapes.features - {"traces", "n_step"}
    doublings = max(np.log2(shapes.num_states / SMALLEST_BUCKET), 0.0)
    return cost + c["feature"] * len(other) + c["rows"] * float(doublings)


def _bucket(rows: int, most: int) -> int:
    return min(max(SMALLEST_BUCKET, 1 << (int(rows) - 1).bit_length()), most)


def _trace_length(shapes: Shapes) -> int | None:
    """The K a program fixes for its traced agents, None if it has none."""
    return shapes.history if shapes.uses("traces") else None


def _merge(a: Shapes, b: Shapes) -> Shapes:
    return dataclasses.replace(
        a,
        num_states=max(a.num_states, b.num_states),
        tilings=max(a.tilings, b.tilings),
        history=max(a.history, b.history),
        features=a.features | b.features,
    )


def _may_merge(a: Shapes, b: Shapes) -> bool:
    """Whether every agent of ``a`` and ``b`` would train as it does alone."""
    ka, kb = _trace_length(a), _trace_length(b)
    if ka is not None and kb is not None:
        return ka == kb
    if ka is not None:  # b's n-step agents may not lengthen a's traces
        return b.history <= ka
    if kb is not None:
        return a.history <= kb
    return True


def plan(hparams: HParams, window: int = 100, merge: bool = True) -> Layout:
    """The classes of a run's agents (stacked ``hparams``, NumPy leaves).

    Agents are grouped by their own shapes (table rows rounded up to a
    power of 2); then, while some pair of classes may merge
    (:func:`_may_merge`) at a predicted extra cost of at most
    :data:`MERGE_TOLERANCE`, the cheapest such pair is merged (``merge``
    False: the groups as they are). The classes are numbered in the order
    of their first agent.
    """
    union = Shapes.for_batch(hparams, window=window)
    # Agents that agree on everything their shapes depend on share their own shapes.
    bins = np.asarray(hparams.bins).reshape(-1, np.shape(hparams.bins)[-1]).astype(np.float64)
    shaped = (np.asarray(hparams.shaping_x) != 0) | (np.asarray(hparams.shaping_theta) != 0)
    columns = [hparams.algorithm, hparams.exploration, shaped, hparams.n_step, hparams.lambda_, hparams.gamma]
    columns = [np.asarray(x, np.float64).reshape(-1) for x in (hparams.tilings, *columns)]
    _, first, inverse = np.unique(np.column_stack([bins, *columns]), axis=0, return_index=True, return_inverse=True)
    own = [_own(take(hparams, int(i)), union) for i in first]
    members: dict[Shapes, list[int]] = {}
    for agent, k in enumerate(inverse.reshape(-1)):
        members.setdefault(own[k], []).append(agent)
    groups = list(members.items())
    while merge and len(groups) > 1:
        best = None
        for (i, (a, ia)), (j, (b, ib)) in itertools.combinations(enumerate(groups), 2):
            if not _may_merge(a, b):
                continue
            m = _merge(a, b)
            apart = len(ia) * step_cost(a) + len(ib) * step_cost(b)
            extra = (len(ia) + len(ib)) * step_cost(m) / apart - 1
            if extra <= MERGE_TOLERANCE and (best is None or extra < best[0]):
                best = (extra, i, j, m)
        if best is None:
            break
        _, i, j, m = best
        groups[i] = (m, sorted(groups[i][1] + groups[j][1]))
        del groups[j]
    groups.sort(key=lambda g: g[1][0])
    of = np.zeros(len(inverse.reshape(-1)), np.int64)
    for c, (_, agents) in enumerate(groups):
        of[agents] = c
    return Layout(tuple(s for s, _ in groups), of, union)


def _own(hp: HParams, union: Shapes) -> Shapes:
    """One agent's own shapes, with the run's records, window and edges."""
    single = jax.tree.map(lambda x: np.asarray(x)[None], hp)
    own = Shapes.for_batch(single, window=union.window)
    return dataclasses.replace(
        own,
        num_states=_bucket(own.num_states, union.num_states),
        max_edges=union.max_edges,
        max_episodes=union.max_episodes,
    )


def to_union(
    policy: np.ndarray, shapes: Shapes, union: Shapes, padding: float, out: np.ndarray | None = None
) -> np.ndarray:
    """A policy table of a class's layout in the union layout.

    Args:
        policy: Shape (shapes.tilings * shapes.num_states, 2).
        shapes, union: The class's and the run's shapes.
        padding: The value of a row no step touched (``q_init``, twice it for
            Double Q's summed tables).
        out: Where to write it (a new array if None).

    Returns:
        Shape (union.tilings * union.num_states, 2): tiling ``t``'s rows at
        ``t * union.num_states``, every other row ``padding``.
    """
    if out is None:
        out = np.empty((union.tilings * union.num_states, policy.shape[-1]), policy.dtype)
    if shapes.num_states == union.num_states and shapes.tilings == union.tilings:
        out[...] = policy
        return out
    out[...] = padding
    rows = min(shapes.num_states, union.num_states)
    for t in range(shapes.tilings):
        dst, src = t * union.num_states, t * shapes.num_states
        out[dst : dst + rows] = policy[src : src + rows]
    return out


def check_budget(layout: Layout, budget_bytes: int) -> None:
    """Every class's agent fits the memory budget of one program.

    Raises:
        BudgetError: one line naming the first class that does not fit, its
            bytes per agent and the budget.
    """
    from cartq_jax.engine.batches import BudgetError, over_budget

    for c, shapes in enumerate(layout.classes):
        need = shapes.bytes_per_agent()
        if need > budget_bytes:
            what = f"shape class {c} ({name(shapes)}): " if len(layout.classes) > 1 else ""
            raise BudgetError(what + over_budget(need, budget_bytes))
