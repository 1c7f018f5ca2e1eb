"""``python -m experiments.compare``: which TD control algorithm learns CartPole
best, on which state representation, and how sure we can be.

It runs a grid that crosses the ``algorithm`` axis with the zipped
``discretizer`` axis (default: ``experiments/configs/algorithms.toml``:
Q-learning, SARSA, Expected SARSA and double Q-learning × the seed paper's 11⁴
bins, the classic 1·1·6·12 bins, Barto, Sutton & Anderson's 162 boxes and tile
coding). Every other varied axis (α, λ, ...) is a hyperparameter tuned per
cell: each (algorithm, representation) cell is represented by its best
configuration, the one with the highest IQM over seeds of the final
100-episode mean return (``stats.csv``'s ``final_iqm``).

The command takes the sweep's flags (``--config``, ``--out``, ``--seeds``,
``--resume``, ``--overwrite``, ``--run.*``, ...) and writes the sweep's files
plus ``report.md`` (the winner on each representation with its IQM and 95%
stratified bootstrap CI, the algorithm × representation table, and the
sample-efficiency ranking of the algorithms by their probability of improvement
over the others, saying which pairs its CIs cannot tell apart), ``plots/algorithm_curves.png`` (each algorithm's best
configuration, mean learning curve with a 95% CI band) and
``plots/algorithm_heatmap.png`` (the table as a heatmap). ``--resume --out
DIR`` of a finished run trains nothing and rewrites only those three files.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any

import numpy as np

from cartq_jax import _files, _tables
from cartq_jax._errors import InputError
from cartq_jax.engine import distributed
from cartq_jax.sweep import labels
from experiments import _cli, sweep

PRESET = "algorithms"
REPS = 2000
"""Bootstrap resamples of every CI the report computes."""
CONFIDENCE = 0.95
REPRESENTATION_KEYS = ("bins", "bounds", "tilings", "edges")
"""The parameters the zipped ``discretizer`` axis sets together."""


@dataclasses.dataclass(frozen=True)
class Args(sweep.Args):
    """Compare TD control algorithms across state representations on CartPole: run a grid, then write
    report.md and plots."""

    config: Path | None = None
    """TOML grid file that varies algorithm and discretizer; default: experiments/configs/algorithms.toml."""


@_cli.entry_point
def main(argv: list[str]) -> int:
    from cartq_jax.sweep import run as run_lib

    args, config = sweep.parse_args(argv, preset=PRESET, description=__doc__, args_type=Args)
    if distributed.resolve(args.coordinator_address, args.num_processes, args.process_id).multi_process:
        raise InputError(
            "experiments.compare runs in one process; for several, run experiments.sweep --config "
            "experiments/configs/algorithms.toml, then experiments.compare --resume --out <its results folder>"
        )
    sweep.start_process(args)
    prepared = run_lib.prepare(
        config,
        args.out,
        name=args.config.stem if args.config else PRESET,
        resume=args.resume,
        overwrite=args.overwrite,
        memory_budget_mb=args.memory_budget_mb,
        search=sweep.given_search(argv, args, config),
        run=sweep.given_run(argv, args, config),
    )
    if not (args.resume and run_lib.is_complete(prepared.out)):
        if args.overwrite:  # a report of the replaced results must not outlive them
            (prepared.out / "report.md").unlink(missing_ok=True)
        sweep.print_best(sweep.train(args, prepared), top=3)
        print(f"results: {prepared.out}", file=sys.stderr)
    write_compare_outputs(prepared.out)
    print(f"report: {prepared.out / 'report.md'}", file=sys.stderr)
    return 0


# ------------------------------------------------------------------ the numbers


def representation_names(entries: list[dict[str, Any]]) -> list[str]:
    """A short, distinct name per ``discretizer`` entry: ``"11·11·11·11 bins"``,
    ``"boxes162"`` (a named preset), ``"8 tilings of 1·1·6·12"``, ``"edges 3·3·6·3"``;
    entries that would share a name get their bounds added."""
    from cartq_jax.sweep.config import representation_preset

    def name(d: dict[str, Any]) -> str:
        if d["edges"] is not None:
            return representation_preset(d["edges"]) or f"edges {labels.describe_value('bins', d['bins'])}"
        bins = labels.describe_value("bins", d["bins"])
        return f"{d['tilings']} tilings of {bins}" if d["tilings"] > 1 else f"{bins} bins"

    names = [name(d) for d in entries]
    for i, d in enumerate(entries):
        if names.count(name(d)) > 1 and d["bounds"] is not None:
            names[i] = f"{name(d)} on {labels.describe_value('bounds', d['bounds'])}"
    return [n if names.count(n) == 1 else f"{n} #{i}" for i, n in enumerate(names)]


def _describe_representation(d: dict[str, Any]) -> str:
    bins = labels.describe_value("bins", d["bins"])
    states = int(np.prod(d["bins"]))
    if d["edges"] is not None:
        edges = "; ".join(",".join(f"{e:.4g}" for e in dim) or "-" for dim in d["edges"])
        return f"explicit edges ({edges}), {bins} = {states:,} boxes"
    bounds = labels.describe_value("bounds", d["bounds"])
    if d["tilings"] > 1:
        tiles = f"{d['tilings']} × {states:,} tiles"
        return f"tile coding: {d['tilings']} offset tilings of {bins} bins on {bounds} ({tiles})"
    return f"{bins} bins on {bounds} ({states:,} states)"


@dataclasses.dataclass(frozen=True)
class Interval:
    """A point estimate with its confidence interval."""

    value: float
    low: float
    high: float

    def text(self, digits: int = 1) -> str:
        if not np.isfinite(self.value):
            return "n/a"
        return f"{self.value:.{digits}f} (95% CI {self.low:.{digits}f}–{self.high:.{digits}f})"


@dataclasses.dataclass(frozen=True)
class Comparison:
    """What report.md and the plots say, computed once from a results folder.

    Rows are algorithms and columns representations, both in grid order.
    """

    results: Any
    expanded: list[dict[str, Any]]  # (configs,) every configuration's hyperparameters
    algorithms: list[str]
    representations: list[str]
    representation_entries: list[dict[str, Any]]
    tuned_axes: list[str]  # the other varied axes, tuned per cell
    algorithm_of: np.ndarray  # (configs,) row of each configuration
    representation_of: np.ndarray  # (configs,) column of each configuration
    final: list[Interval]  # (configs,) final IQM with its CI, from stats.csv
    cells: np.ndarray  # (algorithms, representations) best configuration of each cell
    auc: np.ndarray  # (configs, seeds) normalised area under each agent's learning curve
    efficiency: list[Interval]  # (algorithms,) IQM of the AUC of each algorithm's best cells, with its CI
    improvement: np.ndarray  # (3, algorithms, algorithms) P(a > b) on the AUC, CI low, CI high
    final_scores: np.ndarray  # (configs, seeds) final_mean of every agent

    def note(self, config: int) -> str:
        """The tuned hyperparameters of ``config``, e.g. ``α=0.1 λ=0``; "" if none vary."""
        return labels.short_label(self.expanded[config], self.tuned_axes) if self.tuned_axes else ""

    def column_order(self, r: int) -> list[int]:
        """The algorithms on representation ``r``, best final IQM first (ties: grid order)."""
        values = [self.final[int(self.cells[a, r])].value for a in range(len(self.algorithms))]
        return sorted(range(len(values)), key=lambda a: (-values[a] if np.isfinite(values[a]) else np.inf, a))

    @property
    def average_improvement(self) -> np.ndarray:
        """(algorithms,) each algorithm's mean probability of improvement over the others (0.5 alone)."""
        p, k = self.improvement[0], len(self.algorithms)
        if k < 2:
            return np.full(k, 0.5)
        return (p.sum(axis=1) - np.diag(p)) / (k - 1)

    @property
    def ranking(self) -> list[int]:
        """The algorithms by sample efficiency, best first: by their mean probability of improvement
        over the others, then by IQM, then grid order."""
        score, values = self.average_improvement, [i.value for i in self.efficiency]
        return sorted(
            range(len(values)),
            key=lambda a: (-score[a], -values[a] if np.isfinite(values[a]) else np.inf, a),
        )

    @property
    def indistinguishable(self) -> np.ndarray:
        """(algorithms, algorithms): whether the CI of P(a > b) on sample efficiency contains 0.5."""
        _, low, high = self.improvement
        return (low <= 0.5) & (high >= 0.5)

    def tied_with_winner(self, r: int) -> list[int]:
        """The algorithms that representation ``r``'s winner cannot be told from: the CI of P(winner > a)
        on the final means of the two cells' seeds contains 0.5 (in :meth:`column_order`)."""
        from cartq_jax import stats

        order = self.column_order(r)
        winner = int(self.cells[order[0], r])
        rng = np.random.default_rng(np.random.SeedSequence([self.results.config.run.seed, 11, r]))
        tied = []
        for a in order[1:]:
            other = int(self.cells[a, r])
            _, low, high = stats.probability_of_improvement(
                self.final_scores[winner], self.final_scores[other], reps=REPS, confidence=CONFIDENCE, rng=rng
            )
            if low <= 0.5 <= high:
                tied.append(a)
        return tied

    def best_of_algorithm(self, a: int) -> int:
        """Algorithm ``a``'s best configuration over all representations (highest final IQM; ties: first)."""
        configs = np.flatnonzero(self.algorithm_of == a)
        values = np.array([self.final[c].value for c in configs])
        return int(configs[int(np.argmax(np.where(np.isfinite(values), values, -np.inf)))])


def _column(table, name: str) -> np.ndarray:
    import pandas as pd

    return pd.to_numeric(table[name], errors="coerce").to_numpy(dtype=np.float64)


def held_returns(results) -> np.ndarray:
    """``episode_return`` (configs, seeds, episodes), each agent held at its
    final window mean after its last episode (it stopped at the threshold or
    its step budget), so that means over seeds do not drop the seeds that
    stopped."""
    ds = results.dataset
    returns = ds.episode_return.values.astype(np.float64)
    return np.where(np.isnan(returns), ds.final_mean.values[..., None], returns)


def compare(results) -> Comparison:
    """The comparison of a finished results folder (:func:`cartq_jax.open_results`)."""
    from cartq_jax import stats

    config, expanded = results.config, results.expanded()
    algorithms = [str(a) for a in config.grid["algorithm"]]
    entries = [dict(d) for d in config.grid["discretizer"]]
    index = {tuple(d[k] for k in REPRESENTATION_KEYS): i for i, d in enumerate(entries)}
    algorithm_of = np.array([algorithms.index(str(c["algorithm"])) for c in expanded])
    representation_of = np.array([index[tuple(c[k] for k in REPRESENTATION_KEYS)] for c in expanded])
    table = results.configs.loc[np.arange(len(expanded))]
    final = [
        Interval(float(v), float(lo), float(hi))
        for v, lo, hi in zip(
            _column(table, "final_iqm"),
            _column(table, "final_iqm_ci_low"),
            _column(table, "final_iqm_ci_high"),
            strict=True,
        )
    ]
    cells = np.full((len(algorithms), len(entries)), -1)
    for c in range(len(expanded)):  # config order: the first of equal IQMs wins
        a, r = algorithm_of[c], representation_of[c]
        best = cells[a, r]
        if best < 0 or (np.isfinite(final[c].value) and not final[c].value <= final[best].value):
            cells[a, r] = c
    auc = stats.area_under_curve(results.dataset.episode_return.values, fill=results.dataset.final_mean.values)
    seed = config.run.seed
    scores = [
        stats.iqm_with_ci(auc[cells[a]].T, reps=REPS, confidence=CONFIDENCE, seed=seed)  # (seeds, representations)
        for a in range(len(algorithms))
    ]
    tuned = [p for p in results.varied if p not in (*REPRESENTATION_KEYS, "algorithm")]
    improvement = stats.probability_of_improvement_matrix(
        [auc[cells[a]].T for a in range(len(algorithms))],  # (seeds, representations) each
        reps=REPS,
        confidence=CONFIDENCE,
        rng=np.random.default_rng(np.random.SeedSequence([seed, 10])),
    )
    return Comparison(
        results=results,
        expanded=expanded,
        algorithms=algorithms,
        representations=representation_names(entries),
        representation_entries=entries,
        tuned_axes=tuned,
        algorithm_of=algorithm_of,
        representation_of=representation_of,
        final=final,
        cells=cells,
        auc=auc,
        efficiency=[Interval(*s) for s in scores],
        improvement=np.stack(improvement),
        final_scores=results.dataset.final_mean.values.astype(np.float64),
    )


# ------------------------------------------------------------------- outputs


def write_compare_outputs(out: Path) -> Comparison:
    """``report.md``, ``plots/algorithm_curves.png`` and
    ``plots/algorithm_heatmap.png`` of the finished results folder ``out``."""
    import cartq_jax as cq

    comparison = compare(cq.open_results(out))
    _plot_curves(comparison, out / "plots" / "algorithm_curves.png")
    _plot_heatmap(comparison, out / "plots" / "algorithm_heatmap.png")
    _files.write_text(out / "report.md", report(comparison))
    return comparison


def _where(n: Comparison, c: int) -> str:
    """Configuration ``c``'s representation and tuned hyperparameters."""
    note = n.note(c)
    return n.representations[n.representation_of[c]] + (f" ({note})" if note else "")


def _curve_label(n: Comparison, a: int, c: int) -> str:
    return f"{n.algorithms[a]} on {_where(n, c)}"


def _plot_curves(n: Comparison, path: Path) -> None:
    from cartq_jax.sweep import plots

    run = n.results.config.run
    best = [n.best_of_algorithm(a) for a in range(len(n.algorithms))]
    figure = plots.comparison_curves_figure(
        held_returns(n.results)[best],
        [_curve_label(n, a, c) for a, c in enumerate(best)],
        window=run.window,
        threshold=run.threshold,
        statistic="mean",
        seed=run.seed,
        title=(
            f"Each algorithm at its best configuration (highest final IQM): mean over {run.seeds} seeds "
            f"of the {run.window}-episode mean return"
        ),
    )
    plots.save(figure, path)


def _plot_heatmap(n: Comparison, path: Path) -> None:
    from cartq_jax.sweep import plots

    run = n.results.config.run
    shape = n.cells.shape
    cell = [[n.final[int(n.cells[a, r])] for r in range(shape[1])] for a in range(shape[0])]
    figure = plots.comparison_heatmap_figure(
        [[i.value for i in row] for row in cell],
        n.algorithms,
        n.representations,
        low=[[i.low for i in row] for row in cell],
        high=[[i.high for i in row] for row in cell],
        notes=[[n.note(int(n.cells[a, r])) for r in range(shape[1])] for a in range(shape[0])],
        score_label=f"final {run.window}-episode mean return, IQM over seeds",
        title=(
            f"IQM over {run.seeds} seeds of the final {run.window}-episode mean return "
            "of each cell's best configuration [95% CI]"
        ),
        vmin=0.0,
    )
    plots.save(figure, path)


def _code(name: str) -> str:
    return f"`{name}`"


def _setup(n: Comparison) -> list[str]:
    results, run = n.results, n.results.config.run
    wall = results.metadata.get("wall_s")
    took = f"; the run took {wall:.0f} s, compiling included (`metadata.json`)" if isinstance(wall, int | float) else ""
    lines = [
        "# Algorithms × state representations on CartPole",
        "",
        "## Setup",
        "",
        f"{len(n.final)} configurations × {run.seeds} seeds = {len(n.final) * run.seeds} agents "
        f"(`config.toml`), at most {run.max_episodes:,} episodes of up to {run.max_episode_steps:,} steps each, "
        f"master seed {run.seed}{took}.",
        "",
        "- Algorithms (rows): " + ", ".join(map(_code, n.algorithms)) + ".",
        "- Representations (columns):",
        *(
            f"  - **{name}**: {_describe_representation(d)}"
            for name, d in zip(n.representations, n.representation_entries, strict=True)
        ),
    ]
    if n.tuned_axes:
        grid = results.config.grid
        values = []
        for axis in n.tuned_axes:
            choices = grid.get(axis, ())
            text = ", ".join(labels.describe_value(axis, v) for v in choices)
            values.append(f"{labels.AXIS_SYMBOLS.get(axis, axis)} ∈ {{{text}}}")
        lines.append("- Tuned per cell (the other varied axes): " + "; ".join(values) + ".")
    else:
        lines.append("- Nothing else is varied: each cell is one configuration.")
    lines += [
        "",
        "Each (algorithm, representation) cell is represented by its best configuration: the one with the",
        f"highest IQM over seeds of the final {run.window}-episode mean training return (`stats.csv`'s "
        "`final_iqm`). Every",
        f"IQM comes with a {CONFIDENCE:.0%} percentile-bootstrap confidence interval ({REPS} resamples of the "
        "seeds; where several",
        "representations are pooled the resampling is stratified by representation; Agarwal et al. 2021).",
        "",
    ]
    return lines


def _winners(n: Comparison) -> list[str]:
    run = n.results.config.run
    lines = [
        "## Winner per representation",
        "",
        f"By the IQM over seeds of the final {run.window}-episode mean return of each algorithm's best configuration",
        f"on that representation. 'reached': the seeds whose {run.window}-episode mean reached {run.threshold:g}; "
        "'not distinguishable':",
        "the other algorithms for which the 95% CI of P(winner > algorithm), the probability that a seed of",
        "the winner scores higher than a seed of the other (Mann–Whitney), contains 0.5.",
        "",
    ]
    rows = []
    seeds = _column(n.results.configs.loc[np.arange(len(n.final))], "n_success")
    for r, name in enumerate(n.representations):
        order = n.column_order(r)
        winner = int(n.cells[order[0], r])
        note = n.note(winner)
        row = [
            name,
            _code(n.algorithms[order[0]]) + (f" ({note})" if note else ""),
            n.final[winner].text(),
            f"{int(seeds[winner])}/{run.seeds}",
        ]
        if len(order) > 1:
            second = int(n.cells[order[1], r])
            tied = n.tied_with_winner(r)
            row += [
                f"{_code(n.algorithms[order[1]])}: {n.final[second].text()}",
                ", ".join(_code(n.algorithms[a]) for a in tied) if tied else "none: a clear winner",
            ]
        else:
            row += ["none", "n/a"]
        rows.append(row)
    headers = ["representation", "winner", "final IQM", "reached", "runner-up", "not distinguishable from the winner"]
    return [*lines, *_tables.markdown(headers, rows), ""]


def _table(n: Comparison) -> list[str]:
    run = n.results.config.run
    lines = [
        "## Final return: algorithm × representation",
        "",
        f"Each cell: IQM over seeds of the final {run.window}-episode mean return of the cell's best configuration",
        "[95% CI]" + (" and its tuned hyperparameters" if n.tuned_axes else "") + "; **bold**: the best of "
        "each column.",
        "",
    ]
    best = {r: n.column_order(r)[0] for r in range(len(n.representations))}
    rows = []
    for a, algorithm in enumerate(n.algorithms):
        cells = []
        for r in range(len(n.representations)):
            c = int(n.cells[a, r])
            i = n.final[c]
            value = f"{i.value:.1f}" if np.isfinite(i.value) else "n/a"
            text = (f"**{value}**" if best[r] == a else value) + f" [{i.low:.1f}–{i.high:.1f}]"
            note = n.note(c)
            cells.append(text + (f" ({note})" if note else ""))
        rows.append([_code(algorithm), *cells])
    lines += _tables.markdown(["algorithm", *n.representations], rows)
    return [*lines, "", "![Algorithm × representation heatmap](plots/algorithm_heatmap.png)", ""]


def _curves(n: Comparison) -> list[str]:
    run = n.results.config.run
    lines = [
        "## Learning curves",
        "",
        f"Each algorithm at its best configuration over all representations: the mean over {run.seeds} seeds",
        f"of the trailing {run.window}-episode mean return, with a 95% bootstrap band.",
        "",
    ]
    for a in range(len(n.algorithms)):
        c = n.best_of_algorithm(a)
        lines.append(f"- {_code(n.algorithms[a])}: configuration {c}, {_where(n, c)}.")
    return [*lines, "", "![Learning curves per algorithm](plots/algorithm_curves.png)", ""]


def _pairs(n: Comparison, indistinguishable: bool) -> str:
    ranked = n.ranking
    p, low, high = n.improvement
    pairs = []
    for i, a in enumerate(ranked):
        for b in ranked[i + 1 :]:
            if bool(n.indistinguishable[a, b]) != indistinguishable:
                continue
            x, y = (a, b) if indistinguishable or p[a, b] > 0.5 else (b, a)
            word = " and " if indistinguishable else " above "
            ci = f"P = {p[x, y]:.2f} [{low[x, y]:.2f}, {high[x, y]:.2f}]"
            pairs.append(f"{_code(n.algorithms[x])}{word}{_code(n.algorithms[y])} ({ci})")
    return "; ".join(pairs) if pairs else "none"


def _efficiency(n: Comparison) -> list[str]:
    run = n.results.config.run
    reps = len(n.representations)
    lines = [
        "## Sample efficiency",
        "",
        "Score of each agent: the area under its learning curve, normalised, i.e. its mean return per",
        f"episode over the {run.max_episodes:,}-episode budget (an agent that stopped early is held at its final",
        f"{run.window}-episode mean). Per algorithm: the scores of the {run.seeds} seeds of its best configuration",
        f"(by final IQM, as above) on each of the {reps} representation{'s' * (reps != 1)}, pooled: IQM over the "
        f"{run.seeds} × {reps} scores, with a 95% CI",
        "from a bootstrap that resamples the seeds within each representation (stratified).",
        "",
        "Ranked by the probability of improvement (Agarwal et al. 2021): P(a > b), the probability that",
        "a seed of algorithm a has a higher score than a seed of b on the same representation (ties count",
        "half, averaged over representations), with a 95% CI from the same stratified bootstrap; the",
        "rank is by each algorithm's mean P(a > b) over the others.",
        "",
    ]
    from cartq_jax import stats

    rows = [
        [
            rank,
            _code(n.algorithms[a]),
            n.efficiency[a].text(),
            f"{n.average_improvement[a]:.2f}",
            *(f"{float(stats.iqm(n.auc[int(n.cells[a, r])])):.1f}" for r in range(reps)),
        ]
        for rank, a in enumerate(n.ranking, 1)
    ]
    headers = ["rank", "algorithm", "IQM of the mean return per episode", "mean P(a > others)", *n.representations]
    lines += _tables.markdown(headers, rows)
    lines += [
        "",
        "(the last columns: IQM over the seeds on each representation alone)",
        "",
    ]
    if len(n.algorithms) < 2:
        return [*lines, "Only one algorithm: nothing to rank.", ""]
    return [
        *lines,
        f"- Not distinguishable (the 95% CI of P(a > b) contains 0.5): {_pairs(n, True)}.",
        f"- Distinguishable (the 95% CI of P(a > b) excludes 0.5): {_pairs(n, False)}.",
        "",
    ]


def _reading(n: Comparison) -> list[str]:
    run = n.results.config.run
    return [
        "## Reading these numbers",
        "",
        "- Each cell's configuration is chosen on the same seeds it is then scored on, so its IQM is",
        "  optimistic, the more so the more configurations the cell has to choose from.",
        "- A CI of P(a > b) that contains 0.5 does not show that two methods are equal, only that these",
        "  seeds cannot order them.",
        f"- The final return is the training return (ε-greedy or softmax exploration still on), over the last "
        f"{run.window}",
        "  episodes; `summary.csv`'s `eval_mean` has the greedy return of the final tables under the official",
        "  CartPole-v1 rules.",
        "",
    ]


def report(n: Comparison) -> str:
    """``report.md``: setup, winners, the table, learning curves, sample efficiency, caveats."""
    lines = [*_setup(n), *_winners(n), *_table(n), *_curves(n), *_efficiency(n), *_reading(n)]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
