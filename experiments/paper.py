"""``python -m experiments.paper``: the seed paper's experiment, exactly, with
many seeds, and what its numbers mean under the official CartPole-v1 rules.

"Cartpole Balancing Bot: Q-learning in OpenAI Gym" (a term paper) cuts each
observation into 10 ``numpy.linspace`` segments (an 11x11x11x11x2 table,
bounds ±2.4, ±4, ±0.2095, ±4), learns with α = 0.1, γ = 0.99 and an ε that
starts at 1 and falls by 0.00001 after every episode, and stops once the mean
reward of the last 100 episodes exceeds 1,000. CartPole-v1 ends episodes at 500
steps, so that mean is reachable only because the implementation the paper
follows ignores Gymnasium's truncation (episodes run up to 10,000 steps) and
bootstraps through termination; ``experiments/configs/paper.toml`` reproduces
those semantics.

The command takes the sweep's flags (``--out``, ``--seeds``, ``--resume``,
``--run.*``, ...) and writes the sweep's files plus: ``official/`` (the same
agent trained under the official rules: 500-step episodes, stop at a
100-episode mean of 475), ``paper.csv`` (per seed: episode and steps at the
threshold, greedy evaluation under both rules), ``plots/paper_figure.png``
(the paper's plot, with a confidence band across seeds) and ``report.md``.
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
from experiments import _cli, sweep

OFFICIAL_STEPS = 500
OFFICIAL_THRESHOLD = 475.0
PAPER_EVAL_STEPS = 10_000


@dataclasses.dataclass(frozen=True)
class Args(sweep.Args):
    """Reproduce the seed paper's experiment with many seeds, beside the official CartPole-v1 rules."""

    compare: Path | None = None
    """A default sweep's results folder to compare the paper's agent with in report.md; default: the newest
    results/default-* folder, if any."""


def _official(config):
    """The paper's config under the official rules: 500-step episodes, stop at a mean of 475."""
    run = dataclasses.replace(
        config.run, max_episode_steps=OFFICIAL_STEPS, threshold=OFFICIAL_THRESHOLD, stop_on_threshold=True
    )
    return dataclasses.replace(config, run=run)


@_cli.entry_point
def main(argv: list[str]) -> int:
    from cartq_jax.sweep import run as run_lib

    args, config = sweep.parse_args(argv, preset="paper", description=__doc__, args_type=Args)
    if distributed.resolve(args.coordinator_address, args.num_processes, args.process_id).multi_process:
        raise InputError(
            "experiments.paper runs in one process; for several, run experiments.sweep "
            "--config experiments/configs/paper.toml"
        )
    if args.compare is not None and not (args.compare / "stats.csv").is_file():
        raise InputError(f"--compare {args.compare}: not a results folder (no stats.csv)")
    sweep.start_process(args)
    given = sweep.given_run(argv, args, config) is not None
    config = dataclasses.replace(config, run=dataclasses.replace(config.run, save_q_tables=True))
    paper = run_lib.prepare(
        config,
        args.out,
        name="paper",
        resume=args.resume,
        overwrite=args.overwrite,
        memory_budget_mb=args.memory_budget_mb,
        run=config.run if given else None,
    )
    official_args = dataclasses.replace(args, out=paper.out / "official", overwrite=args.overwrite or not args.resume)
    official = run_lib.prepare(
        _official(config),
        official_args.out,
        name="official",
        resume=args.resume,
        overwrite=official_args.overwrite,
        memory_budget_mb=args.memory_budget_mb,
    )
    from cartq_jax.engine.workers import keep_workers

    with keep_workers():  # the official-rules run trains on the paper run's worker processes
        for run_args, prepared in [(args, paper), (official_args, official)]:
            if not (run_args.resume and run_lib.is_complete(prepared.out)):
                sweep.print_best(sweep.train(run_args, prepared), top=1)
                print(f"results: {prepared.out}", file=sys.stderr)
    write_paper_outputs(paper.out, args.compare or newest_default_sweep())
    print(f"report: {paper.out / 'report.md'}", file=sys.stderr)
    return 0


def newest_default_sweep(root: Path = Path("results")) -> Path | None:
    """The newest ``results/default-*`` folder with a ``stats.csv``, if any."""
    candidates = sorted(root.glob("default-*/stats.csv"), key=lambda p: p.stat().st_mtime)
    return candidates[-1].parent if candidates else None


def _evaluate_tables(results, env_params, seed: int, episodes: int) -> np.ndarray:
    """Greedy returns of every saved table of configuration 0: (seeds, episodes)."""
    import jax

    import cartq_jax as cq
    from cartq_jax.sweep.agents import hparams_for

    hp = hparams_for(results.expanded()[0], results.config.run)
    q = results.q_tables(0).q
    shapes = cq.Shapes(num_states=q.shape[1], max_edges=int(np.max(hp.bins)) - 1, max_episodes=1)
    batch = cq.stack([hp] * q.shape[0])
    keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.key(seed), s))(np.arange(q.shape[0]))
    returns, _ = cq.evaluate_batch(keys, q, batch, shapes, episodes, env_params)
    return np.asarray(returns)


def epsilon_at(results, episode: float) -> float:
    """The paper agent's ε at ``episode``, from its configured schedule."""
    import cartq_jax as cq

    spec = results.expanded()[0]["epsilon"]
    return float(cq.schedules.value(cq.schedules.from_spec(spec), int(episode)))


def paper_rows(results, paper_eval: np.ndarray) -> tuple[list[str], list[list]]:
    """``paper.csv``'s header and one row per seed."""
    ds = results.dataset.isel(config=0)
    rows = []
    for s in range(ds.sizes["seed"]):
        agent = ds.isel(seed=s)
        ett, stt = int(agent.episodes_to_threshold), int(agent.steps_to_threshold)
        official_mean = float(agent.eval_mean)
        rows.append(
            [
                s,
                "" if ett < 0 else ett,
                "" if stt < 0 else stt,
                int(agent.episodes),
                int(agent.steps),
                round(float(agent.final_mean), 2),
                round(float(paper_eval[s].mean()), 2),
                round(float(paper_eval[s].std()), 2),
                round(official_mean, 2),
                round(float(agent.eval_std), 2),
                str(official_mean >= OFFICIAL_THRESHOLD).lower(),
            ]
        )
    header = [
        "seed",
        "episodes_to_threshold",
        "steps_to_threshold",
        "episodes",
        "steps",
        "final_mean",
        "eval_paper_mean",
        "eval_paper_std",
        "eval_official_mean",
        "eval_official_std",
        "solved_official",
    ]
    return header, rows


def write_paper_outputs(out: Path, compare: Path | None = None) -> None:
    """``paper.csv``, ``plots/paper_figure.png`` and ``report.md`` of a
    finished paper run in ``out`` (and its ``official/`` run)."""
    import cartq_jax as cq
    from cartq_jax.sweep import labels, plots

    results = cq.open_results(out)
    official = cq.open_results(out / "official")
    run = results.config.run
    episodes = max(run.eval_episodes, 1)
    paper_rules = cq.EnvParams(max_steps_in_episode=PAPER_EVAL_STEPS)
    # A key stream of its own (1 << 20 + seed), apart from training and the sweep's evaluation.
    paper_eval = _evaluate_tables(results, paper_rules, (1 << 20) + run.seed, episodes)
    header, rows = paper_rows(results, paper_eval)
    _files.write_text(out / "paper.csv", _tables.csv_text(header, [[str(v) for v in r] for r in rows]))
    ds = results.dataset.isel(config=0)
    # A seed stops when it crosses; hold it at its final 100-episode mean after
    # that, so the curve is not the mean of the seeds that have not crossed yet.
    returns = ds.episode_return.values  # (seeds, episodes)
    held = np.where(np.isnan(returns), ds.final_mean.values[:, None], returns)
    label = labels.short_label(results.expanded()[0], ["bins", "alpha", "gamma", "epsilon"])
    figure = plots.learning_curves_figure(
        held[None],
        [f"the paper's agent ({label})"],
        window=run.window,
        threshold=run.threshold,
        statistic="mean",
        highlight=1,
        title=(
            f"Mean reward over the last {run.window} episodes ({ds.sizes['seed']} seeds, 95% CI), paper's rules;\n"
            "a seed that has crossed the threshold is held at its final value"
        ),
    )
    plots.save(figure, out / "plots" / "paper_figure.png")
    comparison = cq.open_results(compare) if compare is not None else None
    _files.write_text(out / "report.md", _report(results, official, paper_eval, comparison))


def _fmt_ci(summary: dict, key: str, digits: int = 0) -> str:
    value, low, high = summary[key], summary[f"{key}_ci_low"], summary[f"{key}_ci_high"]
    if np.isnan(value):
        return "n/a"
    return f"{value:.{digits}f} (95% CI {low:.{digits}f}–{high:.{digits}f})"


def _steps_text(steps: np.ndarray, reached: np.ndarray) -> str:
    if not reached.any():
        return "n/a (no seed reached it)."
    return f"median {np.nanmedian(steps):,.0f}, range {np.nanmin(steps):,.0f}–{np.nanmax(steps):,.0f}."


def _count(value) -> str:
    return "n/a" if value == "" or np.isnan(float(value)) else f"{float(value):,.0f}"


@dataclasses.dataclass(frozen=True)
class _Numbers:
    """What report.md says, computed once from the two runs."""

    run: Any  # RunConfig of the paper run
    seeds: int
    ett: np.ndarray  # (seeds,) episodes to the paper's threshold, NaN if never
    stt: np.ndarray  # (seeds,) steps to it, NaN if never
    paper: dict  # stats.summarize of the paper run
    official: dict  # stats.summarize of the official-rules run
    greedy_official: np.ndarray  # (seeds,) greedy mean under the official rules
    greedy_paper: np.ndarray  # (seeds,) greedy mean under the paper's rules
    eval_episodes: int  # greedy episodes per seed under the paper's rules
    eps_end: float  # ε after the episode budget

    @property
    def reached(self) -> np.ndarray:
        return ~np.isnan(self.ett)

    @property
    def solved(self) -> int:
        return int((self.greedy_official >= OFFICIAL_THRESHOLD).sum())


def _numbers(results, official_results, paper_eval: np.ndarray) -> _Numbers:
    from cartq_jax import stats
    from cartq_jax.stats import episodes_or_nan

    run = results.config.run
    ds = results.dataset.isel(config=0)
    official_ds = official_results.dataset.isel(config=0)
    ett = episodes_or_nan(ds.episodes_to_threshold.values)
    off_ett = episodes_or_nan(official_ds.episodes_to_threshold.values)
    return _Numbers(
        run=run,
        seeds=ds.sizes["seed"],
        ett=ett,
        stt=episodes_or_nan(ds.steps_to_threshold.values),
        paper=stats.summarize(ds.final_mean.values, ett, seed=run.seed),
        official=stats.summarize(official_ds.final_mean.values, off_ett, seed=run.seed),
        greedy_official=ds.eval_mean.values,
        greedy_paper=paper_eval.mean(axis=1),
        eval_episodes=paper_eval.shape[1],
        eps_end=epsilon_at(results, run.max_episodes),
    )


def _setup(n: _Numbers) -> list[str]:
    run = n.run
    return [
        "# The seed paper's experiment, reproduced",
        "",
        "## Setup",
        "",
        'The method of "Cartpole Balancing Bot: Q-learning in OpenAI Gym": each observation cut into 10',
        "`numpy.linspace` segments (11x11x11x11x2 table; bounds ±2.4, ±4, ±0.2095, ±4), α = 0.1, γ = 0.99,",
        "ε = 1 − 0.00001·episode, training until the mean reward of the last 100 episodes exceeds",
        f"{run.threshold:g}. CartPole-v1 ends episodes at 500 steps, so a mean above 1,000 is reachable only",
        "because the implementation the paper follows ignores Gymnasium's truncation: episodes here run",
        f"up to {run.max_episode_steps:,} steps, and the update bootstraps through termination, as there.",
        f"**So the paper's threshold is not CartPole-v1's 'solved'** (a 100-episode mean ≥ {OFFICIAL_THRESHOLD:g}",
        "with 500-step episodes); both are reported below.",
        "",
        f"{n.seeds} seeds (master seed {run.seed}), at most {run.max_episodes:,} episodes each "
        f"(ε has fallen to {n.eps_end:.2f} by then); each agent stops when it crosses the threshold.",
        "Resolved configuration: `config.toml`; per-seed numbers: `paper.csv`; all episodes: `results.nc`.",
        "",
    ]


def _paper_rules(n: _Numbers) -> list[str]:
    return [
        "## Results under the paper's rules",
        "",
        f"- Seeds that crossed the paper's threshold: **{int(n.reached.sum())} of {n.seeds}** "
        f"(success rate {_fmt_ci(n.paper, 'success_rate', 2)}).",
        f"- Episodes to the threshold (successful seeds): median {_fmt_ci(n.paper, 'episodes_median')}, "
        f"IQM {_fmt_ci(n.paper, 'episodes_iqm')}.",
        "- Environment steps to the threshold (successful seeds): " + _steps_text(n.stt, n.reached),
        f"- Final {n.run.window}-episode mean reward: IQM {_fmt_ci(n.paper, 'final_iqm', 1)}.",
        f"- Greedy evaluation of the final tables under the paper's rules ({PAPER_EVAL_STEPS:,}-step cap, "
        f"{n.eval_episodes} episodes each): mean over seeds {n.greedy_paper.mean():.1f}, "
        f"median {np.median(n.greedy_paper):.1f}.",
        "",
        "![The paper's figure](plots/paper_figure.png)",
        "",
    ]


def _official_rules(n: _Numbers) -> list[str]:
    return [
        "## The same tables under the official CartPole-v1 rules",
        "",
        f"- Greedy evaluation (500-step cap, {n.run.eval_episodes} episodes each): mean over seeds "
        f"{n.greedy_official.mean():.1f}, median {np.median(n.greedy_official):.1f}; **{n.solved} of {n.seeds}** "
        f"final tables score a mean ≥ {OFFICIAL_THRESHOLD:g} (CartPole-v1's solved level).",
        "",
        "## The same agent trained under the official rules (`official/`)",
        "",
        f"Same hyperparameters, episodes truncated at {OFFICIAL_STEPS} steps, stopping at a 100-episode mean "
        f"≥ {OFFICIAL_THRESHOLD:g}:",
        f"- seeds that solved CartPole-v1: **{int(n.official['n_success'])} of {n.seeds}** "
        f"(success rate {_fmt_ci(n.official, 'success_rate', 2)});",
        f"- episodes to solve (successful seeds): median {_fmt_ci(n.official, 'episodes_median')};",
        f"- final 100-episode mean: IQM {_fmt_ci(n.official, 'final_iqm', 1)}.",
        "",
        "![Learning curves under the official rules](official/plots/learning_curves.png)",
        "",
    ]


def _comparison(comparison) -> list[str]:
    lines = ["## Compared with the best configuration of the default sweep", ""]
    best = None if comparison is None else comparison.best_config()
    if best is None:
        return [
            *lines,
            "No default sweep to compare with: run `python -m experiments.sweep`, then",
            "`python -m experiments.paper --resume --out <this folder> --compare <its results folder>`.",
        ]
    row = comparison.configs.loc[best].fillna("")
    keys = ("alpha", "epsilon", "gamma", "bins", "bounds", "bootstrap_terminal")
    return [
        *lines,
        f"The best configuration of `{comparison.path}` (by IQM of the final 100-episode mean, official rules):",
        "`" + ", ".join(f"{k}={row[k]}" for k in keys) + "`:",
        f"final IQM {float(row['final_iqm']):.1f} (95% CI {float(row['final_iqm_ci_low']):.1f}–"
        f"{float(row['final_iqm_ci_high']):.1f}), success rate {float(row['success_rate']):.2f}, "
        f"median episodes to solve {_count(row['episodes_median'])}.",
    ]


def _reading(n: _Numbers, results) -> list[str]:
    lines = ["", "## Reading these numbers", ""]
    if not n.reached.any():
        return [
            *lines,
            f"No seed crossed {n.run.threshold:g} within {n.run.max_episodes:,} episodes: with ε still at "
            f"{n.eps_end:.2f}, the agent explores too often to keep 10,000-step episodes going. Raise "
            "`--run.max-episodes`.",
        ]
    k = float(np.nanmedian(n.ett))
    return [
        *lines,
        f"At the median crossing episode ({k:,.0f}) the paper's ε is {epsilon_at(results, k):.3f}: the agent",
        "crosses 1,000 only once ε has nearly decayed, because exploration ends episodes early. Under the",
        "paper's rules the threshold measures how long 10,000-step episodes last, not CartPole-v1's",
        f"'solved'; under the official rules {n.solved} of {n.seeds} final tables balance for a mean of",
        f"at least {OFFICIAL_THRESHOLD:g} steps, and the same agent trained on 500-step episodes solved in "
        f"{int(n.official['n_success'])} of {n.seeds} seeds.",
    ]


def _report(results, official_results, paper_eval: np.ndarray, comparison) -> str:
    """``report.md``: setup, results under both rules, the comparison, how to read them."""
    n = _numbers(results, official_results, paper_eval)
    lines = [*_setup(n), *_paper_rules(n), *_official_rules(n), *_comparison(comparison), *_reading(n, results), ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
