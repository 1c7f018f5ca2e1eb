"""Independent oracles for the rung schedulers: successive halving, Hyperband
brackets, ASHA and the incumbent a search reports.

Written from the papers and from ``docs/search.md``, not from
``cartq_jax/sweep``: nothing here imports the scheduler, and every rule is
computed again from recorded learning curves. The tests then hold a real
search's ``search.csv`` and ``anytime.csv`` against it.

- Rungs: ``r, r·η, r·η², ...`` episodes below ``R``, then ``R``.
- A configuration's score at a rung: ``metric`` over its seeds of each seed's
  rung score: below the end of its curve, its ``rung_metric`` (``"auc"``: the
  mean return of its first ``episodes`` episodes; ``"rolling"``: the mean of
  its last ``min(window, episodes)``); a seed whose curve ended by then counts
  with its last rolling mean.
- Successive halving (Jamieson & Talwalkar 2016; Li et al. 2018, Algorithm 1's
  inner loop): of the ``n`` configurations at a rung the best
  ``max(1, floor(n / η))`` go on; NaN ranks last, ties go to the lower index.
- Hyperband (Li et al. 2018): bracket ``b`` starts at rung ``b``.
- ASHA (Li et al. 2020, Algorithm 2, with Ray Tune's cutoff): a configuration
  arriving at a rung goes on unless its score is below the ``(1 − 1/η)``
  percentile of the scores recorded at that rung *before* it; the first goes on.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import stats as scipy_stats

METRICS = {
    "iqm": lambda x: float(scipy_stats.trim_mean(x, 0.25)),  # rliable's IQM: 25% cut from each end
    "median": lambda x: float(np.median(x)),
    "mean": lambda x: float(np.mean(x)),
}

# Li et al. (2018), Table 1: Hyperband with R = 81 and η = 3. Bracket s starts
# n_i configurations at r_i = R·η^(−s) (here: the episodes of the first rung)
# and keeps floor(n_i / η) at each rung: n_i per rung, first rung's episodes.
HYPERBAND_R81_ETA3 = {
    4: ([81, 27, 9, 3, 1], 1),
    3: ([34, 11, 3, 1], 3),
    2: ([15, 5, 1], 9),
    1: ([8, 2], 27),
    0: ([5], 81),
}


def rungs(min_episodes: int, eta: int, max_episodes: int) -> list[int]:
    out, r = [], min_episodes
    while r < max_episodes:
        out.append(r)
        r *= eta
    return [*out, max_episodes]


@dataclass
class Curves:
    """Every agent's full recorded curve, agent ``c * seeds + s`` being seed
    ``s`` of configuration ``c`` (results.nc's order).

    returns, lengths: (agents, episodes), NaN and 0 past an agent's last episode.
    """

    returns: np.ndarray
    lengths: np.ndarray
    seeds: int
    window: int

    def rolling_mean(self, agent: int, episodes: int) -> float:
        """The engine keeps the window's sum in float32 (exact for integer
        returns) and divides in float32."""
        done = int(np.isfinite(self.returns[agent]).sum())
        e = min(episodes, done)
        recent = self.returns[agent, max(0, e - self.window) : e]
        if not e:
            return math.nan
        return float(np.float32(recent.sum()) / np.float32(recent.size))

    def steps(self, agent: int, episodes: int) -> int:
        return int(self.lengths[agent, :episodes].sum())

    def seed_score(self, agent: int, episodes: int, rung_metric: str = "auc") -> float:
        """The seed's score after ``episodes`` episodes: its rung metric while its curve goes on, else
        its last rolling mean."""
        done = int(np.isfinite(self.returns[agent]).sum())
        if rung_metric == "auc" and episodes < done:
            return float(self.returns[agent, :episodes].mean()) if episodes else math.nan
        return self.rolling_mean(agent, episodes)

    def score(self, config: int, episodes: int, metric: str, rung_metric: str = "auc") -> float:
        agents = range(config * self.seeds, (config + 1) * self.seeds)
        return METRICS[metric](np.asarray([self.seed_score(a, episodes, rung_metric) for a in agents], float))

    def config_steps(self, config: int, episodes: int) -> int:
        return sum(self.steps(a, episodes) for a in range(config * self.seeds, (config + 1) * self.seeds))


@dataclass
class Outcome:
    """What the rules say of one configuration."""

    scores: dict[int, float] = field(default_factory=dict)  # rung episodes -> score
    status: str = ""  # "stopped" or "finished"

    @property
    def rung_reached(self) -> int:
        return max(self.scores) if self.scores else 0


def assert_matches(configs: Sequence, expected: dict[int, Outcome]) -> None:
    """A scheduler's per-configuration states (``.status``, ``.scores``) equal the oracle's outcomes."""
    for c, want in expected.items():
        got = configs[c]
        assert (got.status, sorted(got.scores)) == (want.status, sorted(want.scores)), (c, got.status, want.status)
        rungs = sorted(want.scores)
        np.testing.assert_allclose([got.scores[e] for e in rungs], [want.scores[e] for e in rungs], rtol=1e-6)


def ranked(configs: Sequence[int], score_of) -> list[int]:
    """Best first; NaN last; ties to the lower configuration index."""
    return sorted(configs, key=lambda c: (math.isnan(score_of(c)), -np.nan_to_num(score_of(c), nan=0.0), c))


def successive_halving(
    curves: Curves, members: Sequence[int], ladder: Sequence[int], start: int, eta: int, metric: str
) -> dict[int, Outcome]:
    """One bracket of synchronous successive halving from rung ``start``."""
    out = {c: Outcome() for c in members}
    alive = sorted(members)
    for k in range(start, len(ladder)):
        episodes = ladder[k]
        for c in alive:
            out[c].scores[episodes] = curves.score(c, episodes, metric)
        if k == len(ladder) - 1:
            for c in alive:
                out[c].status = "finished"
            break
        keep = ranked(alive, lambda c, e=episodes: out[c].scores[e])[: max(1, len(alive) // eta)]
        for c in set(alive) - set(keep):
            out[c].status = "stopped"
        alive = sorted(keep)
    return out


def asha(
    curves: Curves,
    members: Sequence[int],
    ladder: Sequence[int],
    start: int,
    eta: int,
    metric: str,
    arrivals: dict[int, list[int]],
) -> dict[int, Outcome]:
    """One bracket of ASHA from rung ``start``, given the order in which
    configurations arrived at each rung below ``R`` (``arrivals[episodes]``).
    Raises AssertionError when that order is not one ASHA could produce: the
    arrivals at a rung must be exactly the configurations promoted from the
    rung below."""
    out = {c: Outcome() for c in members}
    expected = set(members)
    for k in range(start, len(ladder) - 1):
        episodes = ladder[k]
        order = arrivals.get(episodes, [])
        assert set(order) == expected and len(order) == len(expected), (episodes, order, sorted(expected))
        recorded: list[float] = []
        promoted = set()
        for c in order:
            score = out[c].scores[episodes] = curves.score(c, episodes, metric)
            cutoff = np.nanpercentile(recorded, (1 - 1 / eta) * 100) if recorded else None
            recorded.append(score)
            if cutoff is None or not (math.isnan(score) or score < cutoff):
                promoted.add(c)
            else:
                out[c].status = "stopped"
        expected = promoted
    for c in expected:
        out[c].scores[ladder[-1]] = curves.score(c, ladder[-1], metric)
        out[c].status = "finished"
    return out


def winner(outcomes: dict[int, Outcome], max_episodes: int) -> int:
    """The best configuration at ``R`` of those that finished."""
    finished = [c for c, o in outcomes.items() if o.status == "finished"]
    return ranked(finished, lambda c: outcomes[c].scores[max_episodes])[0]


def halving_leads(curves: Curves, outcomes: dict[int, Outcome], ladder: Sequence[int]) -> list[tuple[int, int]]:
    """``(incumbent, agent-steps spent)`` of one synchronous bracket, each time
    the lead changes: after each completed rung the best configuration there
    leads, and by then every configuration has trained to that rung or to the
    rung it stopped at, no further."""
    leads: list[tuple[int, int]] = []
    for episodes in ladder:
        reached = [c for c, o in outcomes.items() if episodes in o.scores]
        leader = ranked(reached, lambda c, e=episodes: outcomes[c].scores[e])[0]
        spent = sum(curves.config_steps(c, min(episodes, o.rung_reached)) for c, o in outcomes.items())
        if not leads or leads[-1][0] != leader:
            leads.append((leader, spent))
    return leads


def anytime_rows(leads: Sequence[tuple[int, int]], total_steps: int) -> list[tuple[int, int]]:
    """``anytime.csv``'s ``(config, agent_steps)``: leads taken at the same
    agent-steps keep the last, and the last lead is dated to the search's end."""
    rows = [lead for lead, after in zip(leads, [*leads[1:], None], strict=True) if after is None or after[1] > lead[1]]
    rows[-1] = (rows[-1][0], max(rows[-1][1], total_steps))
    return rows


# ---------------------------------------------------------------------------------------------- racing
#
# Racing over seeds (F-Race, Birattari et al. 2002; irace, López-Ibáñez et al. 2016), from
# docs/search.md: every configuration starts on seeds 0 .. min_seeds - 1; after each stage the
# configurations still in the race are tested on the seeds they share, the beaten leave, and the
# survivors get step_seeds more seeds (or, racing in two dimensions, the next episode rung when the
# test dropped no one or no seeds are left to add). The race ends with one configuration left, or
# at max_seeds and the last rung.


@dataclass
class RaceOutcome:
    """What the rules say of one configuration in a race."""

    status: str = "running"  # then "stopped" or "finished"
    seeds: int = 0
    stage: int = 0
    rung: int = 0
    scores: dict[int, float] = field(default_factory=dict)  # stage -> score


def poi_upper_bound(x: np.ndarray, y: np.ndarray, confidence: float, rng: np.random.Generator, reps: int) -> float:
    """Upper bound of the percentile-bootstrap CI of ``P(X > Y) + ½ P(X = Y)``
    (rliable's probability of improvement), resampling X's runs, then Y's."""
    xs = x[rng.integers(0, len(x), size=(reps, len(x), 1))[..., 0]]  # (reps, n)
    ys = y[rng.integers(0, len(y), size=(reps, len(y), 1))[..., 0]]  # (reps, m)
    wins = (xs[:, :, None] > ys[:, None, :]) + 0.5 * (xs[:, :, None] == ys[:, None, :])
    boot = wins.sum(axis=(1, 2)) / (len(x) * len(y))
    return float(np.quantile(boot, 1 - (1 - confidence) / 2))


def wilcoxon_p(d: np.ndarray) -> float:
    """Two-sided p-value of the paired signed-rank test, normal approximation with continuity
    correction and tie-corrected variance, zero differences dropped (R's ``wilcox.test(exact = FALSE)``)."""
    d = d[d != 0]
    n = len(d)
    if n == 0:
        return math.nan
    ranks = scipy_stats.rankdata(np.abs(d))
    w = ranks[d > 0].sum()
    _, counts = np.unique(ranks, return_counts=True)
    sigma = math.sqrt(n * (n + 1) * (2 * n + 1) / 24 - (counts**3 - counts).sum() / 48)
    z = w - n * (n + 1) / 4
    z = (z - math.copysign(0.5, z)) / sigma if sigma else math.nan
    return float(2 * min(scipy_stats.norm.cdf(z), scipy_stats.norm.sf(z)))


def f_race(alive: Sequence[int], x: dict[int, np.ndarray], confidence: float) -> tuple[int, list[int]]:
    """irace's ``aux.friedman`` on higher-is-better scores: the best and the dropped."""
    alpha = 1 - confidence
    if len(alive) == 2:
        a, b = alive
        d = x[a] - x[b]
        best, worst = (a, b) if np.median(d) >= 0 else (b, a)
        p = wilcoxon_p(d)
        return best, [worst] if not math.isnan(p) and p < alpha else []
    table = np.stack([x[c] for c in alive], axis=1)  # (seeds, configurations)
    ranks = np.stack([scipy_stats.rankdata(-row) for row in table])  # 1 = best
    sums = ranks.sum(axis=0)
    best_i = int(np.argmin(sums))
    with np.errstate(all="ignore"):
        try:
            p = scipy_stats.friedmanchisquare(*table.T).pvalue
        except (ValueError, ZeroDivisionError):
            p = math.nan
    if math.isnan(p) or p >= alpha:
        return alive[best_i], []
    n, k = table.shape
    dof = (n - 1) * (k - 1)
    critical = scipy_stats.t.ppf(1 - alpha / 2, dof) * math.sqrt(2 * (n * (ranks**2).sum() - (sums**2).sum()) / dof)
    return alive[best_i], [c for i, c in enumerate(alive) if abs(sums[i] - sums[best_i]) > critical]


def race(
    curves: Curves,
    configs: int,
    ladder: Sequence[int],
    *,
    min_seeds: int,
    step_seeds: int,
    max_seeds: int,
    test: str,
    confidence: float,
    metric: str,
    seed: int,
    rung_metric: str = "auc",
    reps: int = 2000,
) -> tuple[dict[int, RaceOutcome], list[dict]]:
    """The race's outcome per configuration, and its stages (``seeds``, ``episodes``,
    ``alive``, ``eliminated``, ``incumbent``, ``agent_steps`` spent by the stage's end)."""
    out = {c: RaceOutcome() for c in range(configs)}
    alive, seeds, k, stage, stages = list(range(configs)), min_seeds, 0, 0, []
    while True:
        episodes = ladder[k]
        x = {}
        for c in alive:
            x[c] = np.asarray([curves.seed_score(c * curves.seeds + s, episodes, rung_metric) for s in range(seeds)])
            out[c].seeds, out[c].stage, out[c].rung = seeds, stage, k
            out[c].scores[stage] = METRICS[metric](x[c])
        if test == "bootstrap":
            best = ranked(alive, lambda c, st=stage: out[c].scores[st])[0]
            rng = np.random.default_rng([seed, stage])
            dropped = [c for c in alive if c != best and poi_upper_bound(x[c], x[best], confidence, rng, reps) < 0.5]
        else:
            best, dropped = f_race(alive, x, confidence)
        spent = sum(curves.steps(c * curves.seeds + s, ladder[o.rung]) for c, o in out.items() for s in range(o.seeds))
        stages.append(
            {
                "stage": stage,
                "seeds": seeds,
                "episodes": episodes,
                "alive": len(alive),
                "eliminated": len(dropped),
                "incumbent": best,
                "agent_steps": spent,
            }
        )
        for c in dropped:
            out[c].status = "stopped"
        alive = [c for c in alive if c not in dropped]
        last_rung = k == len(ladder) - 1
        if len(alive) == 1 or (seeds == max_seeds and last_rung):
            for c in alive:
                out[c].status = "finished"
            return out, stages
        if seeds < max_seeds and (dropped or last_rung):
            seeds = min(seeds + step_seeds, max_seeds)
        else:
            k += 1
        stage += 1
