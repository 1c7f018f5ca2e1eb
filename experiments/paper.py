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

import numpy as np

from experiments import io, sweep
from experiments.config import ConfigError

OFFICIAL_STEPS = 500
OFFICIAL_THRESHOLD = 475.0
PAPER_EVAL_STEPS = 10_000


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        args, config = sweep.parse_args(argv, preset="paper", description=__doc__)
        if sweep.cluster_of(args).multi_process:
            raise sweep.BadInput(
                "experiments.paper runs in one process; for several, run experiments.sweep "
                "--config experiments/configs/paper.toml"
            )
        sweep.set_device_count(args.devices)
        sweep.set_compile_cache(sweep.compile_cache_dir(args))
        config = dataclasses.replace(config, run=dataclasses.replace(config.run, save_q_tables=True))
        official_config = dataclasses.replace(
            config,
            run=dataclasses.replace(
                config.run, max_episode_steps=OFFICIAL_STEPS, threshold=OFFICIAL_THRESHOLD, stop_on_threshold=True
            ),
        )
        out, config, configs, agents, budget = sweep.prepare(args, config, "paper")
        official_args = dataclasses.replace(args, out=out / "official", overwrite=args.overwrite or not args.resume)
        official = sweep.prepare(official_args, official_config, "official")
    except (ConfigError, sweep.BadInput) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return sweep.EXIT_BAD_INPUT
    for run_args, (folder, cfg, cfgs, agts, bud) in [
        (args, (out, config, configs, agents, budget)),
        (official_args, official),
    ]:
        if run_args.resume and sweep.is_complete(folder):
            continue
        code = sweep.run_sweep(run_args, cfg, folder, cfgs, agts, bud)
        if code:
            return code
    write_paper_outputs(out, config)
    print(f"report: {out / 'report.md'}", file=sys.stderr)
    return 0


def _evaluate_tables(out: Path, config, env_params, seed: int, episodes: int) -> np.ndarray:
    """Greedy returns of every saved table of configuration 0: (seeds, episodes)."""
    import jax

    import cartq_jax as cq
    from experiments.runner import hparams_for

    hp = hparams_for(sweep.config_lib.expand(config)[0], config.run)
    with np.load(out / "q_tables.npz", allow_pickle=False) as tables:
        q = tables["q_0"]
    shapes = cq.Shapes(num_states=q.shape[1], max_edges=int(np.max(hp.bins)) - 1, max_episodes=1)
    batch = cq.stack([hp] * q.shape[0])
    keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.key(seed), s))(np.arange(q.shape[0]))
    returns, _ = cq.evaluate_batch(keys, q, batch, shapes, episodes, env_params)
    return np.asarray(returns)


def write_paper_outputs(out: Path, config) -> None:
    """``paper.csv``, ``plots/paper_figure.png`` and ``report.md``."""
    import xarray as xr

    import cartq_jax as cq
    from experiments import plots

    run = config.run
    episodes = max(run.eval_episodes, 1)
    paper_rules = cq.EnvParams(max_steps_in_episode=PAPER_EVAL_STEPS)
    # A key stream of its own (1 << 20 + seed), apart from training and the sweep's evaluation.
    paper_eval = _evaluate_tables(out, config, paper_rules, (1 << 20) + run.seed, episodes)
    ds = xr.open_dataset(out / "results.nc").isel(config=0)
    official_ds = xr.open_dataset(out / "official" / "results.nc").isel(config=0)
    seeds = ds.sizes["seed"]
    rows = []
    for s in range(seeds):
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
    io.write_text(out / "paper.csv", "\n".join(",".join(map(str, r)) for r in [header, *rows]) + "\n")
    # A seed stops when it crosses; hold it at its final 100-episode mean after
    # that, so the curve is not the mean of the seeds that have not crossed yet.
    returns = ds.episode_return.values  # (seeds, episodes)
    held = np.where(np.isnan(returns), ds.final_mean.values[:, None], returns)
    plots.plot_learning_curves(
        out / "plots" / "paper_figure.png",
        held[None],
        ["the paper's agent (11^4 bins, α=0.1, γ=0.99, ε: 1 - 1e-5·episode)"],
        window=run.window,
        threshold=run.threshold,
        statistic="mean",
        highlight=1,
        title=(
            f"Mean reward over the last {run.window} episodes ({seeds} seeds, 95% CI), paper's rules;\n"
            "a seed that has crossed the threshold is held at its final value"
        ),
    )
    io.write_text(out / "report.md", _report(out, config, ds, official_ds, paper_eval))


def _fmt_ci(summary: dict, key: str, digits: int = 0) -> str:
    value, low, high = summary[key], summary[f"{key}_ci_low"], summary[f"{key}_ci_high"]
    if np.isnan(value):
        return "n/a"
    return f"{value:.{digits}f} (95% CI {low:.{digits}f}–{high:.{digits}f})"


def _steps_text(steps: np.ndarray, reached: np.ndarray) -> str:
    if not reached.any():
        return "n/a (no seed reached it)."
    return f"median {np.nanmedian(steps):,.0f}, range {np.nanmin(steps):,.0f}–{np.nanmax(steps):,.0f}."


def _best_sweep_row(out: Path) -> tuple[Path, dict] | None:
    """The best configuration of the newest default sweep under ``results/``."""
    import csv

    candidates = sorted(Path("results").glob("default-*/stats.csv"), key=lambda p: p.stat().st_mtime)
    if not candidates:
        return None
    with open(candidates[-1], newline="") as f:
        rows = list(csv.DictReader(f))
    best = max(rows, key=lambda r: float(r["final_iqm"] or "nan"))
    return candidates[-1].parent, best


def _report(out: Path, config, ds, official_ds, paper_eval: np.ndarray) -> str:
    from cartq_jax import stats

    run = config.run
    seeds = ds.sizes["seed"]
    ett = ds.episodes_to_threshold.values.astype(float)
    stt = ds.steps_to_threshold.values.astype(float)
    reached = ett >= 0
    ett[~reached] = np.nan
    stt[~reached] = np.nan
    paper = stats.summarize(ds.final_mean.values, ett, seed=run.seed)
    off_ett = official_ds.episodes_to_threshold.values.astype(float)
    off_ett[off_ett < 0] = np.nan
    official = stats.summarize(official_ds.final_mean.values, off_ett, seed=run.seed)
    greedy_official = ds.eval_mean.values
    greedy_paper = paper_eval.mean(axis=1)
    solved = greedy_official >= OFFICIAL_THRESHOLD
    eps_end = max(0.0, 1.0 - 1e-5 * run.max_episodes)
    lines = [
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
        f"{seeds} seeds (master seed {run.seed}), at most {run.max_episodes:,} episodes each "
        f"(ε has fallen to {eps_end:.2f} by then); each agent stops when it crosses the threshold.",
        "Resolved configuration: `config.toml`; per-seed numbers: `paper.csv`; all episodes: `results.nc`.",
        "",
        "## Results under the paper's rules",
        "",
        f"- Seeds that crossed the paper's threshold: **{int(reached.sum())} of {seeds}** "
        f"(success rate {_fmt_ci(paper, 'success_rate', 2)}).",
        f"- Episodes to the threshold (successful seeds): median {_fmt_ci(paper, 'episodes_median')}, "
        f"IQM {_fmt_ci(paper, 'episodes_iqm')}.",
        "- Environment steps to the threshold (successful seeds): " + _steps_text(stt, reached),
        f"- Final {run.window}-episode mean reward: IQM {_fmt_ci(paper, 'final_iqm', 1)}.",
        f"- Greedy evaluation of the final tables under the paper's rules ({PAPER_EVAL_STEPS:,}-step cap, "
        f"{paper_eval.shape[1]} episodes each): mean over seeds {greedy_paper.mean():.1f}, "
        f"median {np.median(greedy_paper):.1f}.",
        "",
        "![The paper's figure](plots/paper_figure.png)",
        "",
        "## The same tables under the official CartPole-v1 rules",
        "",
        f"- Greedy evaluation (500-step cap, {run.eval_episodes} episodes each): mean over seeds "
        f"{greedy_official.mean():.1f}, median {np.median(greedy_official):.1f}; **{int(solved.sum())} of {seeds}** "
        f"final tables score a mean ≥ {OFFICIAL_THRESHOLD:g} (CartPole-v1's solved level).",
        "",
        "## The same agent trained under the official rules (`official/`)",
        "",
        f"Same hyperparameters, episodes truncated at {OFFICIAL_STEPS} steps, stopping at a 100-episode mean "
        f"≥ {OFFICIAL_THRESHOLD:g}:",
        f"- seeds that solved CartPole-v1: **{int(official['n_success'])} of {seeds}** "
        f"(success rate {_fmt_ci(official, 'success_rate', 2)});",
        f"- episodes to solve (successful seeds): median {_fmt_ci(official, 'episodes_median')};",
        f"- final 100-episode mean: IQM {_fmt_ci(official, 'final_iqm', 1)}.",
        "",
        "![Learning curves under the official rules](official/plots/learning_curves.png)",
        "",
        "## Compared with the best configuration of the default sweep",
        "",
    ]
    best = _best_sweep_row(out)
    if best is None:
        lines.append("No default sweep found under `results/`; run `python -m experiments.sweep` and rerun with")
        lines.append("`--resume` to add this comparison.")
    else:
        folder, row = best
        keys = ("alpha", "epsilon", "gamma", "bins", "bounds", "bootstrap_terminal")
        lines += [
            f"The best configuration of `{folder}` (by IQM of the final 100-episode mean, official rules):",
            "`" + ", ".join(f"{k}={row[k]}" for k in keys) + "`:",
            f"final IQM {float(row['final_iqm']):.1f} (95% CI {float(row['final_iqm_ci_low']):.1f}–"
            f"{float(row['final_iqm_ci_high']):.1f}), success rate {float(row['success_rate']):.2f}, "
            f"median episodes to solve {row['episodes_median'] or 'n/a'}.",
        ]
    lines += ["", "## Reading these numbers", ""]
    if reached.any():
        k = float(np.nanmedian(ett))
        lines += [
            f"At the median crossing episode ({k:,.0f}) the paper's ε is {max(0.0, 1 - 1e-5 * k):.3f}: the agent",
            "crosses 1,000 only once ε has nearly decayed, because exploration ends episodes early. Under the",
            "paper's rules the threshold measures how long 10,000-step episodes last, not CartPole-v1's",
            f"'solved'; under the official rules {int(solved.sum())} of {seeds} final tables balance for a mean of",
            f"at least {OFFICIAL_THRESHOLD:g} steps, and the same agent trained on 500-step episodes solved in "
            f"{int(official['n_success'])} of {seeds} seeds.",
        ]
    else:
        lines += [
            f"No seed crossed {run.threshold:g} within {run.max_episodes:,} episodes: with ε still at "
            f"{eps_end:.2f}, the agent explores too often to keep 10,000-step episodes going. Raise "
            "`--run.max-episodes` (ε reaches 0 at episode 100,000).",
        ]
    lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
