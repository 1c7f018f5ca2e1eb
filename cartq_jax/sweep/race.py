"""Racing over seeds (F-Race, Birattari et al. 2002; irace, López-Ibáñez et
al. 2016) as a :class:`~cartq_jax.engine.scheduler.Scheduler` of the
streaming engine.

Seeds are the race's instances: agent ``c * seeds + s`` is seed ``s`` of
configuration ``c``, and seed ``s`` has the same key in every configuration
(common random numbers), so a seed is a block of a paired design.

* **Stage 0** trains every configuration on seeds ``0 .. min_seeds - 1``.
* **After each stage** the configurations still in the race (*alive*) are
  tested against each other on the seeds they all have; those the test finds
  worse than the best leave the race (STOP), and the survivors get
  ``step_seeds`` more seeds, up to ``max_seeds``.
* **The race ends** when one configuration is left, or when the survivors
  have ``max_seeds`` seeds (at ``R`` episodes). The winner is the incumbent
  of the last stage.

A seed's score is its rolling mean return once it reached the stage's episode
budget (or finished earlier): at ``R``, its final score; below ``R`` (racing
in two dimensions), its ``rung_metric``
(:meth:`~cartq_jax.engine.scheduler.Stop.rung_score`). A configuration's score
is ``metric`` over its seeds.
Two tests (``test``), each at ``confidence``:

* ``"bootstrap"``: for each alive configuration ``c`` but the incumbent
  ``b`` (the best by ``metric``, ties to the lower index), the probability of
  improvement ``P(X_c > X_b)`` (:func:`cartq_jax.stats.probability_of_improvement`,
  rliable's) with its stratified-bootstrap CI, 2,000 resamples drawn from one
  generator per stage, ``default_rng([seed, stage])``, configurations in
  index order. ``c`` leaves when the CI's upper bound is below 0.5.
* ``"friedman"``: F-Race's rule, as irace's ``aux.friedman``. Seeds are
  blocks; within each, configurations are ranked (average ranks for ties,
  the highest score ranked 1). When the Friedman statistic (with its tie
  correction) rejects equality at ``1 - confidence``, Conover's post-hoc
  comparison keeps the configuration of the lowest rank sum (the incumbent)
  and those within the critical difference of it (Conover 1999, pp. 369-371).
  With two configurations left, a paired Wilcoxon signed-rank test (normal
  approximation with continuity correction, zero differences dropped) decides,
  and the one with the lower median difference leaves.

**In two dimensions** (``episode_rungs = true``) stages also have an episode
budget, on halving's rungs ``min_episodes · η^k`` then ``R``
(:func:`cartq_jax.sweep.halving.rungs`). After a stage's test the scheduler
decides where the survivors go: when the test eliminated someone, the scores
at this budget already separate configurations, so it adds seeds (cheap at a
short budget); when it eliminated no one, more seeds at this length would not
help as much as longer training, so it moves to the next rung. At
``max_seeds`` only episodes are added, and at ``R`` only seeds.

Every decision depends only on the scores, so a race is reproducible from its
seed on any layout of slots, workers and devices.

**Over a ``[space]``** the race is iterated, as irace's (López-Ibáñez et al.
2016, section 3): ``N_iter = floor(2 + log2(D))`` races for ``D`` searched
parameters, the ``[search] trials`` new configurations split evenly among them.
The first race's are drawn at random (:func:`cartq_jax.sweep.samplers.sample_space`,
the first trials of ``sampler = "random"``). Each later race runs the best
``N_min = floor(2 + log2(D))`` survivors of the one before (the *elites*, whose
trained seeds count again) with new configurations sampled around them
(:func:`sample_around`). The winner is the last race's incumbent. A race over a
space races over seeds alone (no ``episode_rungs``).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from cartq_jax import stats
from cartq_jax.engine.scheduler import SeedGroups, Stop, Work
from cartq_jax.hparams import HParams
from cartq_jax.sweep import halving

REPS = 2000
"""Bootstrap resamples of each probability of improvement."""


def irace_iterations(dimensions: int) -> int:
    """irace's races and its elites kept per race: ``floor(2 + log2(D))`` for ``D`` searched parameters."""
    return int(2 + math.log2(max(1, dimensions)))


@dataclasses.dataclass(frozen=True)
class Model:
    """What a configuration passes on to those sampled around it (irace's sampling model).

    Attributes:
        sd: Per numeric parameter, the standard deviation of the truncated normal around its value (on the
            log scale for a ``log`` range).
        probabilities: Per ``Choices`` parameter, the probability of each choice.
    """

    sd: dict[str, float]
    probabilities: dict[str, tuple[float, ...]]


def uniform_model(space: dict[str, Any]) -> Model:
    """The model of a configuration of the first race: half the range, every choice alike."""
    from cartq_jax.sweep.config import Range

    sd, probabilities = {}, {}
    for name, dim in space.items():
        if isinstance(dim, Range):
            low, high = (math.log(dim.low), math.log(dim.high)) if dim.log else (dim.low, dim.high)
            sd[name] = (high - low) / 2
        else:
            probabilities[name] = tuple([1 / len(dim.values)] * len(dim.values))
    return Model(sd, probabilities)


def sample_around(
    space: dict[str, Any],
    elites: Sequence[tuple[dict[str, Any], Model]],
    count: int,
    iteration: int,
    iterations: int,
    rng: np.random.Generator,
) -> list[tuple[dict[str, Any], Model]]:
    """``count`` new configurations of race ``iteration`` (from 1), each around an elite, as irace samples.

    Elites are best first; the parent of each new configuration is elite ``r`` (from 0) with probability
    ``(n - r) / (n (n + 1) / 2)``. A numeric parameter is drawn from a normal around the parent's value
    (log scale for ``log``), truncated to its range (redrawn until inside), with the parent's standard
    deviation times ``(1 / count) ** (1 / D)``; an integer is rounded. A choice is drawn from the parent's
    probabilities moved towards the parent's choice: ``p · (1 - t) + t · [v = parent's]``, ``t = iteration /
    iterations``. Draws come from ``rng`` in this order: parent, then each parameter in ``space`` order."""
    from cartq_jax.sweep.config import Range

    if count == 0:
        return []
    weights = np.arange(len(elites), 0, -1, dtype=float)
    weights /= weights.sum()
    shrink = (1 / count) ** (1 / len(space))
    t = iteration / iterations
    out = []
    for _ in range(count):
        parent, model = elites[int(rng.choice(len(elites), p=weights))]
        sample, sd, probabilities = {}, {}, {}
        for name, dim in space.items():
            if isinstance(dim, Range):
                low, high = (math.log(dim.low), math.log(dim.high)) if dim.log else (float(dim.low), float(dim.high))
                centre = math.log(parent[name]) if dim.log else float(parent[name])
                sd[name] = model.sd[name] * shrink
                x = rng.normal(centre, sd[name])
                while not low <= x <= high:
                    x = rng.normal(centre, sd[name])
                value = math.exp(x) if dim.log else x
                sample[name] = int(min(max(round(value), dim.low), dim.high)) if dim.integer else float(value)
            else:
                chosen = dim.values.index(parent[name])
                p = np.asarray(model.probabilities[name]) * (1 - t)
                p[chosen] += t
                probabilities[name] = tuple(float(q) for q in p / p.sum())
                sample[name] = dim.values[int(rng.choice(len(dim.values), p=probabilities[name]))]
        out.append((sample, Model(sd, probabilities)))
    return out


@dataclasses.dataclass
class RaceState:
    """One configuration's place in the race.

    Attributes:
        seeds: Seeds it has been given (``0 .. seeds - 1``).
        rung: Index into the episode ladder of the budget it trains to.
        scores: ``metric`` over its seeds after each stage it took part in, by stage.
        status: ``"running"``, ``"waiting"`` (its stage is done, the others' not
            yet), ``"stopped"`` (eliminated) or ``"finished"`` (in the race at its end).
        stage: The last stage it took part in.
        arrived: Its agents that reached the current stage.
        iteration: The race it was sampled for (over a ``[space]``; 0 on a grid).
    """

    seeds: int
    rung: int = 0
    scores: dict[int, float] = dataclasses.field(default_factory=dict)
    status: str = "running"
    stage: int = 0
    arrived: list[int] = dataclasses.field(default_factory=list)
    iteration: int = 0


def probability_of_improvement_highs(
    scores: np.ndarray, best: int, confidence: float, rng: np.random.Generator
) -> dict[int, float]:
    """Upper CI bounds of ``P(X_c > X_best)`` for every row ``c`` of ``scores``
    ((configurations, seeds)) but ``best``, drawn from ``rng`` in row order."""
    highs = {}
    for c in range(len(scores)):
        if c != best:
            _, _, high = stats.probability_of_improvement(
                scores[c], scores[best], reps=REPS, confidence=confidence, rng=rng
            )
            highs[c] = high
    return highs


def friedman_keep(scores: np.ndarray, confidence: float) -> tuple[np.ndarray, int]:
    """F-Race's test on ``scores`` ((configurations, seeds), higher is better):
    which configurations stay, and the one of the best rank sum (irace's
    ``aux.friedman``; module docstring)."""
    from scipy import stats as scipy_stats

    k, n = scores.shape
    alpha = 1.0 - confidence
    keep = np.ones(k, bool)
    if k == 1:
        return keep, 0
    if k == 2:
        differences = scores[0] - scores[1]
        best = 0 if np.median(differences) >= 0 else 1  # irace: the second wins when median(V1 - V2) < 0
        nonzero = differences[differences != 0]
        if len(nonzero):
            p = scipy_stats.wilcoxon(nonzero, correction=True, method="approx").pvalue
            if math.isfinite(p) and p < alpha:
                keep[1 - best] = False
        return keep, best
    ranks = np.stack([scipy_stats.rankdata(-scores[:, s]) for s in range(n)], axis=1)  # (k, n), 1 = best
    sums = ranks.sum(axis=1)  # (k,)
    best = int(np.argmin(sums))  # ties to the lower index
    ties = sum(float((counts**3 - counts).sum()) for counts in (np.unique(r, return_counts=True)[1] for r in ranks.T))
    denominator = n * k * (k + 1) - ties / (k - 1)
    if denominator <= 0 or n < 2:
        return keep, best  # every seed ties every configuration: nothing to tell apart
    statistic = 12 * float(((sums - n * (k + 1) / 2) ** 2).sum()) / denominator
    if scipy_stats.chi2.sf(statistic, k - 1) < alpha:
        squares = float((ranks**2).sum())
        dof = (n - 1) * (k - 1)
        critical = scipy_stats.t.ppf(1 - alpha / 2, dof) * math.sqrt(2 * (n * squares - (sums**2).sum()) / dof)
        keep = np.abs(sums - sums[best]) <= critical
    return keep, best


class RaceScheduler(SeedGroups):
    """Racing over seeds (module docstring).

    Args:
        num_configs: Configurations of the grid.
        seeds: Seeds per configuration in the run (the most any can get).
        max_episodes: ``R``.
        min_seeds: Seeds every configuration starts on (>= 2).
        step_seeds: Seeds added to the survivors per stage (>= 1).
        max_seeds: Seeds at which the race ends (``min_seeds .. seeds``).
        test: ``"bootstrap"`` or ``"friedman"`` (:data:`cartq_jax.sweep.config.RACE_TESTS`).
        confidence: Of the test, in (0, 1).
        episode_rungs: Race in two dimensions, on ``min_episodes`` and ``reduction_factor``'s rungs.
        min_episodes, reduction_factor: The episode rungs (with ``episode_rungs``).
        metric: A key of :data:`~cartq_jax.sweep.halving.METRICS`.
        seed: Master seed (the bootstrap's generators).
        rung_metric: A seed's score below ``R``
            (:data:`~cartq_jax.engine.scheduler.RUNG_METRICS`).
        space, build, trials: Race over a space (module docstring): what is
            sampled (:func:`cartq_jax.sweep.config.space_params`), one agent's
            hyperparameters from a sample, and the configurations sampled in
            all; ``num_configs`` is then ignored.
    """

    STATE = ("configs", "stage", "history", "stages", "drawn", "models", "iteration")
    reactive = True  # the last stop of a stage starts the next one

    def __init__(
        self,
        num_configs: int,
        seeds: int,
        max_episodes: int,
        min_seeds: int = 2,
        step_seeds: int = 1,
        max_seeds: int | None = None,
        test: str = "bootstrap",
        confidence: float = 0.95,
        episode_rungs: bool = False,
        min_episodes: int = 100,
        reduction_factor: int = 3,
        metric: str = "iqm",
        seed: int = 0,
        rung_metric: str = "auc",
        space: dict[str, Any] | None = None,
        build: Callable[[dict[str, Any]], HParams] | None = None,
        trials: int = 0,
    ):
        super().__init__(seeds, metric, halving.METRICS[metric], rung_metric)
        self.max_seeds = seeds if max_seeds is None else max_seeds
        self.min_seeds, self.step_seeds, self.test, self.confidence = min_seeds, step_seeds, test, confidence
        self.seed = seed
        self.ladder = halving.rungs(min_episodes, reduction_factor, max_episodes) if episode_rungs else [max_episodes]
        self.space, self.build = space or {}, build
        self.iterations = irace_iterations(len(self.space)) if self.space else 1
        self.per_race = [trials // self.iterations + (j < trials % self.iterations) for j in range(self.iterations)]
        self.stage, self.iteration = 0, 0
        self.history: list[dict[str, Any]] = []
        self.stages: list[dict[str, Any]] = []
        self.drawn: list[dict[str, Any]] = []  # over a space: each configuration's sample
        self.models: list[Model] = []
        self.overhead_s = {"race_tests": 0.0}  # seconds in the statistical tests (this session), for search_timings_s
        if self.space:
            from cartq_jax.sweep import samplers

            self.configs: list[RaceState] = []
            first = samplers.sample_space(self.space, self.per_race[0], seed)
            self._start_race([], [(sample, uniform_model(self.space)) for sample in first])
        else:
            self.configs = [RaceState(seeds=min_seeds) for _ in range(num_configs)]
            for c in range(num_configs):
                self._send(c, range(min_seeds))
            self._run_stages()

    def _start_race(self, elites: list[int], new: list[tuple[dict[str, Any], Model]]) -> None:
        """Race ``elites`` (configurations of the race before) and ``new`` (samples and their models) from
        ``min_seeds`` seeds."""
        for sample, model in new:
            self.configs.append(RaceState(seeds=self.min_seeds, iteration=self.iteration))
            self.drawn.append(sample)
            self.models.append(model)
        members = [*elites, *range(len(self.configs) - len(new), len(self.configs))]
        for c in members:
            self.configs[c].seeds = self.min_seeds
            self._send(c, range(self.min_seeds))
        self._run_stages()

    # --------------------------------------------------------------- stages

    def alive(self) -> list[int]:
        """The configurations still in the race, in index order."""
        return [c for c, s in enumerate(self.configs) if s.status not in ("stopped", "finished")]

    def _send(self, c: int, seeds: range) -> None:
        """Train configuration ``c``'s seeds ``seeds`` to its current budget;
        its other seeds count as arrived."""
        state = self.configs[c]
        state.status, state.arrived, state.stage = "running", [], self.stage
        limit = self.ladder[state.rung]
        hparams = self.build(self.drawn[c]) if self.build is not None else None
        for s in range(state.seeds):
            a = c * self.seeds + s
            last = self.last.get(a)
            if s in seeds and not (last is not None and last.complete):
                self.resume([Work(a, limit, hparams)])
            else:
                state.arrived.append(a)  # done already (finished early, or already at this budget)
        if len(state.arrived) == state.seeds:
            state.status = "waiting"

    def _run_stages(self) -> None:
        """Decide every stage whose configurations have all arrived (one, or
        more when a stage needs no training: every seed finished early)."""
        alive = self.alive()
        while alive and all(self.configs[o].status == "waiting" for o in alive):
            self._decide()
            alive = self.alive()

    def seeds_trained(self, c: int) -> int:
        """Seeds configuration ``c`` has trained in any race (an elite starts each race again at
        ``min_seeds``, its trained seeds counting)."""
        return sum(c * self.seeds + s in self.last for s in range(self.seeds))

    def seed_scores(self, c: int) -> np.ndarray:
        """(seeds given,) each seed's latest rung score (:meth:`~cartq_jax.engine.scheduler.Stop.rung_score`)."""
        agents = range(c * self.seeds, c * self.seeds + self.configs[c].seeds)
        return np.asarray([self.last[a].rung_score(self.rung_metric) for a in agents], float)

    def _order(self, members: Sequence[int]) -> list[int]:
        """``members`` best first by their scores at this stage; NaN last, ties by index."""
        return halving.best_first(members, lambda o: self.configs[o].scores[self.stage])

    def _decide(self) -> None:
        """Every alive configuration finished this stage: test, eliminate, and send the survivors on."""
        alive = self.alive()
        for c in alive:
            self.configs[c].scores[self.stage] = float(self._score(self.seed_scores(c)))
        scores = np.nan_to_num(np.stack([self.seed_scores(c) for c in alive]), nan=-np.inf)  # (alive, seeds)
        t0 = time.perf_counter()
        best, out = self._test(alive, scores)
        self.overhead_s["race_tests"] += time.perf_counter() - t0
        for c in out:
            self.configs[c].status = "stopped"
            self.stop(c * self.seeds + s for s in range(self.configs[c].seeds))
        survivors = [c for c in alive if c not in out]
        seeds, rung = self.configs[best].seeds, self.configs[best].rung
        self.stages.append(
            {
                "stage": self.stage,
                "seeds": seeds,
                "episodes": self.ladder[rung],
                "alive": len(alive),
                "eliminated": len(out),
                "incumbent": best,
                "agent_steps": self.steps,
            }
        )
        if not self.history or self.history[-1]["config"] != best:
            score = self.configs[best].scores[self.stage]
            self.history.append(
                {"config": best, "episodes": self.ladder[rung], "score": score, "agent_steps": self.steps}
            )
        more_seeds = seeds < self.max_seeds
        longer = rung < len(self.ladder) - 1
        if len(survivors) == 1 or not (more_seeds or longer):
            self._end_race(survivors)
            return
        self.stage += 1
        add_seeds = self.add_seeds(bool(out), more_seeds, longer)
        for c in survivors:
            state = self.configs[c]
            if add_seeds:
                first, state.seeds = state.seeds, min(state.seeds + self.step_seeds, self.max_seeds)
                self._send(c, range(first, state.seeds))
            else:
                state.rung += 1
                self._send(c, range(state.seeds))

    def _end_race(self, survivors: list[int]) -> None:
        """The race is over: its survivors finish, or, over a space with races to come, the best
        ``N_min`` of them race again with configurations sampled around them."""
        if sum(self.per_race[self.iteration + 1 :]) == 0:  # the last race (or no new configurations to come)
            for c in survivors:
                self.configs[c].status = "finished"
            return
        order = self._order(survivors)
        best = self.stages[-1]["incumbent"]
        elites = [best, *(c for c in order if c != best)][: irace_iterations(len(self.space))]
        for c in survivors:
            if c not in elites:
                self.configs[c].status = "stopped"
        self.iteration += 1
        self.stage += 1
        rng = np.random.default_rng([self.seed, self.iteration])
        parents = [(self.drawn[c], self.models[c]) for c in elites]
        new = sample_around(self.space, parents, self.per_race[self.iteration], self.iteration, self.iterations, rng)
        self._start_race(elites, new)

    def add_seeds(self, dropped: bool, more_seeds: bool, longer: bool) -> bool:
        """Whether the survivors get more seeds (else more episodes): seeds when
        the test ``dropped`` someone at this budget, episodes when it did not
        (module docstring); whichever axis is left at its end."""
        return more_seeds and (dropped or not longer)

    def _test(self, alive: list[int], scores: np.ndarray) -> tuple[int, list[int]]:
        """The incumbent and the configurations that leave, of ``alive`` (``scores``: (alive, seeds))."""
        if self.test == "friedman":
            keep, best = friedman_keep(scores, self.confidence)
            return alive[best], [c for c, k in zip(alive, keep, strict=True) if not k]
        best = self._order(alive)[0]
        rng = np.random.default_rng([self.seed, self.stage])
        highs = probability_of_improvement_highs(scores, alive.index(best), self.confidence, rng)
        return best, [alive[i] for i, high in highs.items() if high < 0.5]

    # ------------------------------------------------------------- results

    def samples(self) -> list[dict[str, Any]]:
        """Over a space: every configuration's sample, in index order."""
        return list(self.drawn)

    def incumbent(self) -> int | None:
        """The best configuration after the latest stage."""
        return self.history[-1]["config"] if self.history else None

    def winner(self) -> int:
        """The best configuration at the race's end."""
        return self.history[-1]["config"]

    def rows(self) -> list[dict[str, Any]]:
        """``search.csv``'s columns of every configuration: ``bracket`` (0),
        ``status``, ``rung_reached`` (episodes), ``seeds`` given, ``stage``
        (of its elimination, or the last), agent-steps and ``score_at_<episodes>``
        (its score at the last stage it trained to that budget)."""
        steps = self.steps_per_config(len(self.configs))
        rows = []
        for c, state in enumerate(self.configs):
            at: dict[int, float] = {}
            for stage, score in sorted(state.scores.items()):
                at[self.stages[stage]["episodes"]] = score
            rows.append(
                {
                    "bracket": 0,
                    "status": state.status,
                    "rung_reached": self.ladder[state.rung] if state.scores else 0,
                    "seeds": self.seeds_trained(c),
                    "stage": state.stage,
                    **({"iteration": state.iteration} if self.space else {}),
                    "agent_steps": int(steps[c]),
                    **{f"score_at_{e}": at.get(e, float("nan")) for e in self.ladder},
                }
            )
        return rows

    # ------------------------------------------------------------- decisions

    def on_result(self, stop: Stop) -> None:
        c = stop.agent // self.seeds
        state = self.configs[c]
        state.arrived.append(stop.agent)
        if len(state.arrived) == state.seeds:
            state.status = "waiting"
            self._run_stages()
