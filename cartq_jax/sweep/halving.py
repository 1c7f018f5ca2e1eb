"""Successive halving, Hyperband brackets and ASHA over a grid's configurations,
as a :class:`~cartq_jax.engine.scheduler.Scheduler` of the streaming engine.

Rungs are ``r, r·η, r·η², ...`` episodes below ``R`` (``max_episodes``),
then ``R``. A configuration's seeds always move together: it reaches a rung
when every one of its seeds has trained to it (or finished earlier, at its
threshold or step budget), and its score there is ``metric`` (IQM, mean or
median) over its seeds of their rung scores at that moment
(:meth:`~cartq_jax.engine.scheduler.Stop.rung_score`: by default the mean return
of all episodes so far below ``R``, the rolling mean at ``R``).

* Synchronous (the default; Jamieson & Talwalkar 2016): once every
  configuration of a bracket reached a rung, the best
  ``max(1, floor(n / η))`` of the ``n`` go on and the rest stop. Ties break by
  configuration index, NaN scores rank last. Which configurations go on
  depends only on the scores, so a search is reproducible from its seed on any
  layout of slots, workers and devices.
* Asynchronous (``asynchronous = true``; ASHA, Li et al. 2020, with the rule
  of Ray Tune's ``AsyncHyperBandScheduler``): a configuration that reaches a
  rung goes on at once unless its score is below the ``(1 - 1/η)`` quantile
  of the scores recorded at that rung before it (the first always goes on). No
  configuration waits for a rung to fill, but the decisions depend on the order
  in which configurations arrive, which the rounds fix for a given layout
  (slots per device, workers, chunk size) and no more.
* Brackets (``brackets > 1``; Hyperband, Li et al. 2017): bracket ``b``
  starts at rung ``b``. The grid's configurations are dealt to brackets in
  Hyperband's proportions ``n_b ∝ ceil((s+1)/(s_b+1) · η^s_b)`` (``s_b`` the
  halvings in bracket ``b``, ``s`` the most; :func:`bracket_sizes`), in an
  order shuffled from the master seed.

Paused agents keep their whole state and continue exactly where they stopped,
so a configuration's curve up to any rung equals the same configuration
trained straight through (``tests/test_search.py``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from cartq_jax import stats
from cartq_jax._errors import InputError
from cartq_jax.engine.scheduler import SeedGroups, Stop, Work

METRICS = {"iqm": stats.iqm, "mean": np.mean, "median": np.median}
"""Statistics over a configuration's seeds that rank it at a rung."""


def rungs(min_episodes: int, reduction_factor: int, max_episodes: int) -> list[int]:
    """Episode counts of the rungs: ``r·η^k`` below ``R``, then ``R``."""
    values, r = [], min_episodes
    while r < max_episodes:
        values.append(r)
        r *= reduction_factor
    return [*values, max_episodes]


def bracket_sizes(num_configs: int, brackets: int, ladder: int, reduction_factor: int) -> list[int]:
    """Configurations per bracket, in Hyperband's proportions (at least one each).

    Bracket ``b`` (``s = s_max - b`` halvings, ``s_max = ladder - 1``) has the
    weight ``n_b = ceil((s_max + 1) / (s + 1) · η^s)`` of Li et al. (2018),
    Algorithm 1. ``num_configs`` is apportioned to the weights by largest
    remainders (ties to the lower bracket), so a grid of exactly Hyperband's
    ``Σ n_b`` configurations gets the paper's ``n_b``. A bracket whose share
    rounds to 0 gets 1, and the rest is apportioned again among the others.

    ``ladder``: rungs of bracket 0 (the most aggressive)."""
    s_max = ladder - 1
    weights = [math.ceil((s_max + 1) / (s_max - b + 1) * reduction_factor ** (s_max - b)) for b in range(brackets)]
    sizes = [1] * brackets  # fixed at 1 unless apportioned below
    free, left = list(range(brackets)), num_configs
    while free:
        total = sum(weights[b] for b in free)
        share = {b: divmod(weights[b] * left, total) for b in free}  # exact: (floor, remainder)
        extra = left - sum(q for q, _ in share.values())
        for b in sorted(free, key=lambda b: -share[b][1])[:extra]:  # stable: ties to the lower bracket
            share[b] = (share[b][0] + 1, 0)
        empty = [b for b in free if share[b][0] == 0]
        if not empty:
            for b in free:
                sizes[b] = share[b][0]
            break
        free = [b for b in free if b not in empty]
        left -= len(empty)
    return sizes


def best_first(members: Sequence[int], score_of: Callable[[int], float]) -> list[int]:
    """``members`` (configuration indices) best first by ``score_of``; NaN last, ties to the lower index."""

    def key(o: int) -> tuple[bool, float, int]:
        score = score_of(o)
        return (math.isnan(score), -score if not math.isnan(score) else 0.0, o)

    return sorted(members, key=key)


def check(num_configs: int, min_episodes: int, reduction_factor: int, max_episodes: int, brackets: int) -> None:
    """Raise :class:`InputError` when the search cannot run on this grid."""
    ladder = rungs(min_episodes, reduction_factor, max_episodes)
    if brackets > len(ladder):
        raise InputError(
            f"search.brackets must be <= {len(ladder)}, the rungs of min_episodes {min_episodes}, reduction_factor "
            f"{reduction_factor} and max_episodes {max_episodes} ({', '.join(map(str, ladder))}); got {brackets}"
        )
    if brackets > num_configs:
        raise InputError(f"search.brackets must be <= the grid's {num_configs} configurations, got {brackets}")


@dataclasses.dataclass
class ConfigState:
    """One configuration's place in the search.

    Attributes:
        bracket: Its bracket.
        rung: Index (into its bracket's rungs) of the rung it trains towards,
            or of the last one it reached once it stopped.
        scores: Score at each rung reached, by rung episodes.
        status: ``"running"``, ``"waiting"`` (reached a rung, not yet
            ranked), ``"stopped"`` or ``"finished"`` (reached ``R``).
        arrived: Seeds that reached the current rung.
    """

    bracket: int
    rung: int = 0
    scores: dict[int, float] = dataclasses.field(default_factory=dict)
    status: str = "running"
    arrived: list[int] = dataclasses.field(default_factory=list)


class HalvingScheduler(SeedGroups):
    """Successive halving (or Hyperband, or ASHA) as a scheduler.

    Args:
        num_configs: Configurations of the grid; agent ``c * seeds + s`` is
            seed ``s`` of configuration ``c``.
        seeds: Tuning seeds per configuration.
        max_episodes: ``R``.
        min_episodes: ``r``, < ``R``.
        reduction_factor: ``η``, >= 2.
        brackets: Hyperband brackets, >= 1.
        asynchronous: ASHA's rule instead of synchronous rungs.
        metric: A key of :data:`METRICS`.
        seed: Master seed (deals configurations to brackets).
        rung_metric: A seed's score at a rung
            (:data:`~cartq_jax.engine.scheduler.RUNG_METRICS`).
    """

    STATE = ("configs", "recorded", "history")
    reactive = True  # any stop may complete a rung and promote

    def __init__(
        self,
        num_configs: int,
        seeds: int,
        max_episodes: int,
        min_episodes: int,
        reduction_factor: int = 3,
        brackets: int = 1,
        asynchronous: bool = False,
        metric: str = "iqm",
        seed: int = 0,
        rung_metric: str = "auc",
    ):
        check(num_configs, min_episodes, reduction_factor, max_episodes, brackets)
        super().__init__(seeds, metric, METRICS[metric], rung_metric)
        self.eta, self.asynchronous = reduction_factor, asynchronous
        self.ladder = rungs(min_episodes, reduction_factor, max_episodes)
        order = np.arange(num_configs)
        if brackets > 1:
            order = np.random.default_rng(seed).permutation(num_configs)
        sizes = bracket_sizes(num_configs, brackets, len(self.ladder), reduction_factor)
        bracket_of = np.repeat(np.arange(brackets), sizes)[np.argsort(order, kind="stable")]
        self.configs = [ConfigState(bracket=int(b)) for b in bracket_of]
        self.recorded: list[dict[int, list[int]]] = [{} for _ in range(brackets)]  # rung -> arrival order
        self.history: list[dict[str, Any]] = []
        for c in range(num_configs):
            self._start(c)

    # ----------------------------------------------------------------- rungs

    def rungs_of(self, c: int) -> list[int]:
        """Episodes of configuration ``c``'s rungs (its bracket's)."""
        return self.ladder[self.configs[c].bracket :]

    def _start(self, c: int) -> None:
        """Send configuration ``c``'s seeds to its current rung."""
        state = self.configs[c]
        state.status, state.arrived = "running", []
        limit = self.rungs_of(c)[state.rung]
        for a in self.agents(c):
            last = self.last.get(a)
            if last is not None and last.complete:
                state.arrived.append(a)  # finished early: it stays where it is
            else:
                self.resume([Work(a, limit)])
        if len(state.arrived) == self.seeds:
            self._reached(c)

    def _reached(self, c: int) -> None:
        """Configuration ``c``'s seeds all reached its current rung."""
        state = self.configs[c]
        episodes = self.rungs_of(c)[state.rung]
        state.scores[episodes] = score = self.score(c)
        last_rung = state.rung == len(self.rungs_of(c)) - 1
        state.status = "finished" if last_rung else "waiting"
        if last_rung or self.asynchronous:
            self._note_incumbent()
        if last_rung:
            return
        recorded = self.recorded[state.bracket].setdefault(state.rung, [])
        if self.asynchronous:
            scores = [self.configs[o].scores[episodes] for o in recorded]
            cutoff = np.nanpercentile(scores, (1 - 1 / self.eta) * 100) if scores else None
            recorded.append(c)
            if cutoff is not None and (math.isnan(score) or score < cutoff):
                state.status = "stopped"
                self.stop(self.agents(c))
            else:
                state.rung += 1
                self._start(c)
            return
        recorded.append(c)
        members = [o for o, s in enumerate(self.configs) if s.bracket == state.bracket and s.status != "stopped"]
        if any(self.configs[o].status != "waiting" or self.configs[o].rung != state.rung for o in members):
            return
        keep = set(self.rank(members, episodes)[: max(1, len(members) // self.eta)])
        self._note_incumbent()  # the rung is complete: its best leads
        for o in members:
            if o in keep:
                self.configs[o].rung += 1
                self._start(o)
            else:
                self.configs[o].status = "stopped"
                self.stop(self.agents(o))

    def rank(self, members: Sequence[int], episodes: int) -> list[int]:
        """``members`` best first by their score at ``episodes``; NaN last, ties by index."""
        return best_first(members, lambda o: self.configs[o].scores[episodes])

    def incumbent(self) -> int | None:
        """The best configuration at the deepest rung reached so far."""
        reached = [(max(s.scores), o) for o, s in enumerate(self.configs) if s.scores]
        if not reached:
            return None
        deepest = max(e for e, _ in reached)
        return self.rank([o for e, o in reached if e == deepest], deepest)[0]

    def _note_incumbent(self) -> None:
        best = self.incumbent()
        if best is not None and (not self.history or self.history[-1]["config"] != best):
            episodes = max(self.configs[best].scores)
            score = self.configs[best].scores[episodes]
            self.history.append({"config": best, "episodes": episodes, "score": score, "agent_steps": self.steps})

    def winner(self) -> int:
        """The best configuration among those that reached ``R``."""
        finished = [o for o, s in enumerate(self.configs) if s.status == "finished"]
        return self.rank(finished, self.ladder[-1])[0]

    def rows(self) -> list[dict[str, Any]]:
        """``search.csv``'s columns of every configuration (besides its hyperparameters); with ASHA also
        ``arrival_at_<episodes>``, its place (0, 1, ...) in its bracket's order of arrival at each rung below
        ``R``, empty where it did not arrive."""
        steps = self.steps_per_config(len(self.configs))
        rows = [
            {
                "bracket": state.bracket,
                "status": state.status,
                "rung_reached": max(state.scores) if state.scores else 0,
                "agent_steps": int(steps[c]),
                **{f"score_at_{e}": state.scores.get(e, float("nan")) for e in self.ladder},
            }
            for c, state in enumerate(self.configs)
        ]
        if self.asynchronous:  # ASHA's decisions depend on the order of arrival: record it
            for row in rows:
                row.update({f"arrival_at_{e}": "" for e in self.ladder[:-1]})
            for b, recorded in enumerate(self.recorded):
                for k, order in recorded.items():
                    for position, c in enumerate(order):
                        rows[c][f"arrival_at_{self.ladder[b + k]}"] = position
        return rows

    # ------------------------------------------------------------- decisions

    def fill(self, n: int) -> None:
        if self.asynchronous:  # promotions jump the queue (deeper rungs first, as ASHA)
            self.queue.sort(key=lambda w: -w.limit)

    def on_result(self, stop: Stop) -> None:
        c = self.arrived(stop, self.configs)
        if c is not None:
            self._reached(c)


def replay(
    scheduler: HalvingScheduler, returns: np.ndarray, lengths: np.ndarray, window: int, slots: int
) -> HalvingScheduler:
    """Run ``scheduler`` to its end on recorded learning curves instead of training.

    Pausing and resuming an agent does not change its curve, so a search over
    agents whose full curves are known (``returns``, ``lengths``: (agents,
    episodes), NaN and 0 past the last episode) makes the decisions it would
    make in training, up to the float rounding of the rolling means; with
    ``slots`` work items stopping per round, in order. Used to measure how
    often halving drops the configuration a full grid ranks best.
    """
    done = np.isfinite(returns).sum(axis=1)
    running: list[Work] = []
    while not scheduler.done():
        running += scheduler.take(slots - len(running))
        if not running:
            break
        stops = []
        for work in running:
            a, episode = work.agent, min(work.limit, int(done[work.agent]))
            recent = returns[a, max(0, episode - window) : episode]
            stops.append(
                Stop(
                    agent=a,
                    episode=episode,
                    step=int(lengths[a, :episode].sum()),
                    rolling_mean=float(recent.mean()) if episode else float("nan"),
                    complete=episode >= int(done[a]),
                    mean_return=float(returns[a, :episode].mean()) if episode else float("nan"),
                )
            )
        running = []
        scheduler.stopped(stops)
    return scheduler
