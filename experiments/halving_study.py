"""``python -m experiments.halving_study``: does successive halving find the
default grid's best configuration for a fraction of the grid's compute, and
how often does early stopping drop the configuration the full grid ranks best?

Three runs of the default grid (``experiments/configs/default.toml``), each a
normal results folder under ``--out``:

* ``grid/``: the full grid on the 16 tuning seeds, its best configuration
  retrained on 32 held-out seeds (``[search] method = "grid"``,
  ``heldout_seeds = 32``);
* ``halving/``: successive halving on the same tuning seeds
  (``min_episodes = 100``, ``reduction_factor = 3``), its winner retrained on
  the same 32 held-out seeds;
* ``caveat/``: the full grid on ``--caveat-seeds`` further seeds (default
  256), disjoint from both, no evaluation episodes. Its curves are cut into
  groups of 16 seeds and the halving scheduler is replayed on each group
  (:func:`cartq_jax.sweep.halving.replay`: pausing never changes a curve, so
  the replay makes the choices a search on those seeds makes). Each group's
  pick is then scored on the other seeds of the study (Hertel et al. 2020's
  question, with hundreds of seeds).

It writes ``report.md`` with the numbers: each search's held-out IQM [95% CI]
and agent-steps, halving's share of the grid's agent-steps, whether its winner
lies within the grid best's CI, and how often halving (and a 16-seed grid)
drops the configuration that all ``--caveat-seeds`` seeds rank best.

On the same seed groups it also replays racing over seeds
(:class:`cartq_jax.sweep.race.RaceScheduler`) under each setting of
:data:`RACES`, and scores each group's pick the same way: within the best
configuration's 95% CI on the other seeds, or not, and at what share of the
grid's agent-steps. And it measures the rung metrics: per episode ``k``,
Kendall's τ between the configurations' scores at ``k`` on a group's seeds and
their final IQM on every seed, for each metric of
:data:`~cartq_jax.engine.scheduler.RUNG_METRICS`, and halving's results under
each.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from cartq_jax import _files, _tables, stats
from cartq_jax._errors import InputError
from experiments import _cli, presets

TUNING_SEEDS = 16
HELDOUT_SEEDS = 32
GROUP = 16
"""Seeds per replayed search in the caveat study (as many as the tuning seeds)."""

RACES = (
    {"test": "bootstrap"},
    {"test": "friedman"},
    {"test": "bootstrap", "episode_rungs": True, "min_episodes": 100},
    {"test": "bootstrap", "episode_rungs": True, "min_episodes": 300},
    {"test": "friedman", "episode_rungs": True, "min_episodes": 300},
)
"""The race settings replayed on the caveat groups (the rest at their defaults: 2 seeds, 1 more per stage,
confidence 0.95, reduction factor 3); ``min_episodes`` are scaled to the grid's ``max_episodes`` as
``x / 1000``."""

TAU_EPISODES = (30, 50, 100, 200, 300, 500, 700, 900)
"""Episodes (of 1,000; scaled to the grid's ``max_episodes``) at which the rung metrics are ranked."""


@dataclasses.dataclass(frozen=True)
class Args:
    """Successive halving against the full default grid, and how often early stopping drops the best."""

    config: Path | None = None
    """Grid file to study; default: experiments/configs/default.toml."""
    out: Path = Path("results/halving-study")
    """Folder of the study (three results folders and report.md)."""
    caveat_seeds: int = 256
    """Seeds of the caveat study's full grid, a multiple of 16 (>= 32)."""
    min_episodes: int = 100
    """The first rung of the halving run."""
    reduction_factor: int = 3
    """eta of the halving run."""
    caveat_min_episodes: tuple[int, ...] = (30, 50, 100)
    """First rungs (with --reduction-factor) the caveat study also replays, to show where early stopping starts to
    drop the best configuration."""
    overwrite: bool = False
    """Replace the study's results."""
    workers: int | None = None
    """Training processes (default: one per core)."""


def _configs(args: Args):
    """The study's three sweeps, each checked as a grid file is (``with_overrides``; a bad
    ``--min-episodes`` is one line starting ``override:``)."""
    from cartq_jax.sweep import config as config_lib

    base = config_lib.load_config(args.config) if args.config else presets.load_preset("default")
    base = dataclasses.replace(base, search=config_lib.SearchConfig())
    grid = config_lib.with_overrides(
        base, run={"seeds": TUNING_SEEDS}, search={"method": "grid", "heldout_seeds": HELDOUT_SEEDS}
    )
    halving = config_lib.with_overrides(
        grid,
        search={
            "method": "halving",
            "min_episodes": args.min_episodes,
            "reduction_factor": args.reduction_factor,
        },
    )
    caveat_run = {"seeds": args.caveat_seeds, "first_seed": TUNING_SEEDS + HELDOUT_SEEDS, "eval_episodes": 0}
    caveat = config_lib.with_overrides(base, run=caveat_run)
    return grid, halving, caveat


def _run(config, out: Path, args: Args):
    from cartq_jax.sweep import run as run_lib

    resume = (out / "config.toml").exists() and not args.overwrite
    return run_lib.run_sweep(
        config,
        out,
        resume=resume,
        overwrite=args.overwrite,
        workers=args.workers,
        log=lambda s: print(s, file=sys.stderr),
    )


def _groups(caveat_dir: Path):
    """The caveat grid's curves and final means, its best configuration, and per group of :data:`GROUP` seeds
    ``(group, inside, outside, returns, lengths)`` (returns and lengths flattened to (configs * GROUP, episodes))."""
    from cartq_jax.sweep.results import open_results

    results = open_results(caveat_dir)
    returns = results.dataset["episode_return"].values  # (config, seed, episode)
    lengths = results.dataset["episode_length"].values
    final = results.dataset["final_mean"].values.astype(float)  # (config, seed)
    n_configs, seeds = final.shape
    groups = []
    for g in range(seeds // GROUP):
        inside = np.arange(g * GROUP, (g + 1) * GROUP)
        outside = np.setdiff1d(np.arange(seeds), inside)
        flat = (returns[:, inside].reshape(n_configs * GROUP, -1), lengths[:, inside].reshape(n_configs * GROUP, -1))
        groups.append((g, inside, outside, *flat))
    return results, final, int(np.argmax(stats.iqm(final, axis=1))), groups


def caveat_study(caveat_dir: Path, min_episodes: int, reduction_factor: int, rung_metric: str = "auc") -> dict:
    """Replay halving on each group of 16 seeds of the caveat grid; score each
    group's pick (and a 16-seed grid's pick) on the seeds outside the group."""
    from cartq_jax.sweep import halving

    results, final, best, seed_groups = _groups(caveat_dir)
    run = results.config.run
    n_configs, seeds = final.shape
    groups = []
    for g, inside, outside, curves, steps in seed_groups:
        source = halving.HalvingScheduler(
            n_configs, GROUP, run.max_episodes, min_episodes, reduction_factor, rung_metric=rung_metric
        )
        halving.replay(source, curves, steps, run.window, 2 * GROUP)
        pick = source.winner()
        grid_pick = int(np.argmax(stats.iqm(final[:, inside], axis=1)))
        dropped_at = None
        if best != pick:
            reached = sorted(source.configs[best].scores)
            dropped_at = reached[-1] if source.configs[best].status == "stopped" else None
        groups.append(
            {
                "group": g,
                "halving_pick": pick,
                "grid_pick": grid_pick,
                "best_dropped_at": dropped_at,
                "halving_pick_iqm_outside": float(stats.iqm(final[pick, outside])),
                "grid_pick_iqm_outside": float(stats.iqm(final[grid_pick, outside])),
                "best_iqm_outside": float(stats.iqm(final[best, outside])),
                "halving_agent_steps": int(source.steps),
                "grid_agent_steps": int(steps.sum()),
            }
        )
    return {"best": best, "best_iqm": float(stats.iqm(final[best])), "seeds": seeds, "groups": groups}


def rung_sensitivity(
    caveat_dir: Path, min_episodes: tuple[int, ...], reduction_factor: int, rung_metric: str = "auc"
) -> list[dict]:
    """For each first rung: halving's median share of the grid's agent-steps
    over the 16-seed groups, and in how many groups it dropped the best."""
    out = []
    for r in min_episodes:
        study = caveat_study(caveat_dir, r, reduction_factor, rung_metric)
        groups = study["groups"]
        shares = [x["halving_agent_steps"] / x["grid_agent_steps"] for x in groups]
        out.append(
            {
                "min_episodes": r,
                "rung_metric": rung_metric,
                "share_median": float(np.median(shares)),
                "share_range": [float(min(shares)), float(max(shares))],
                "dropped": sum(x["halving_pick"] != study["best"] for x in groups),
                "groups": len(groups),
                "pick_iqm_median": float(np.median([x["halving_pick_iqm_outside"] for x in groups])),
            }
        )
    return out


def race_study(caveat_dir: Path, settings: dict) -> dict:
    """Replay a race of ``settings`` on each group of 16 seeds; score each
    group's pick on the other seeds against the best configuration's 95% CI there."""
    from cartq_jax.sweep import halving, race

    results, final, best, groups = _groups(caveat_dir)
    run = results.config.run
    n_configs = final.shape[0]
    kwargs = dict(settings)
    if "min_episodes" in kwargs:
        kwargs["min_episodes"] = max(1, kwargs["min_episodes"] * run.max_episodes // 1000)
    rows = []
    for g, _, outside, returns, lengths in groups:
        source = race.RaceScheduler(n_configs, GROUP, run.max_episodes, seed=g, **kwargs)
        halving.replay(source, returns.astype(float), lengths, run.window, 2 * GROUP)
        pick = source.winner()
        low, high = stats.bootstrap_ci(final[best, outside], stats.iqm, rng=np.random.default_rng(g))
        score = float(stats.iqm(final[pick, outside]))
        rows.append(
            {
                "group": g,
                "pick": pick,
                "pick_iqm_outside": score,
                "best_ci_outside": [float(low), float(high)],
                "within": bool(score >= low),
                "share": int(source.steps) / int(lengths.sum()),
                "stages": len(source.stages),
            }
        )
    shares = [r["share"] for r in rows]
    return {
        "settings": kwargs,
        "within": sum(r["within"] for r in rows),
        "groups": len(rows),
        "share_median": float(np.median(shares)),
        "share_max": float(max(shares)),
        "stages_median": float(np.median([r["stages"] for r in rows])),
        "rows": rows,
    }


def rung_metric_taus(caveat_dir: Path) -> list[dict]:
    """Per episode ``k`` of :data:`TAU_EPISODES` (scaled): for each rung metric, the mean over the groups of
    Kendall's τ between the configurations' IQM over the group's seeds of the metric at ``k`` and their final IQM
    over every seed."""
    from scipy.stats import kendalltau

    results, final, _, groups = _groups(caveat_dir)
    run = results.config.run
    truth = stats.iqm(final, axis=1)
    rows = []
    for k in sorted({max(1, e * run.max_episodes // 1000) for e in TAU_EPISODES}):
        row = {"episodes": k}
        for metric in ("auc", "rolling"):
            taus = []
            for _, _, _, returns, _ in groups:
                x = returns[:, :k].astype(float) if metric == "auc" else returns[:, max(0, k - run.window) : k]
                scores = stats.iqm(np.nanmean(x, axis=1).reshape(len(truth), GROUP), axis=1)
                taus.append(kendalltau(scores, truth).statistic)
            row[metric] = float(np.mean(taus))
        rows.append(row)
    return rows


def _ci_text(score: dict) -> str:
    return f"{score['iqm']:.1f} [{score['iqm_ci'][0]:.1f}, {score['iqm_ci'][1]:.1f}]"


def report(
    out: Path,
    grid_dir: Path,
    halving_dir: Path,
    caveat: dict,
    labels: list[str],
    rungs: list[dict],
    races: list[dict] | None = None,
    taus: list[dict] | None = None,
) -> str:
    """``report.md`` (the head-to-head table, the caveat, the races and the rung metrics) and ``caveat.json``;
    the report's text."""
    grid = json.loads((grid_dir / "metadata.json").read_text())
    halv = json.loads((halving_dir / "metadata.json").read_text())
    lines = [*_head_to_head(grid, halv, labels), *_caveat_lines(caveat, labels, rungs)]
    lines += [*_race_lines(races or []), *_tau_lines(taus or [])]
    text = "\n".join(lines)
    _files.write_text(out / "report.md", text)
    _files.write_json(out / "caveat.json", {**caveat, "by_min_episodes": rungs, "races": races, "taus": taus})
    return text


def _race_lines(races: list[dict]) -> list[str]:
    """Each race setting replayed on the groups: how often its pick is within the best's CI, and its cost."""
    if not races:
        return []
    n = races[0]["groups"]
    return [
        f"## Racing over seeds, replayed on the same {n} groups",
        "",
        "A group's pick is within the target when its IQM on the other seeds is at least the lower bound of the "
        "95% CI of the IQM of the configuration every seed ranks best, on those seeds.",
        "",
        *_tables.markdown(
            [
                "settings",
                "picks within the best's CI",
                "share of the grid's agent-steps, median [max]",
                "stages, median",
            ],
            [
                [
                    ", ".join(f"{k} = {v}" for k, v in r["settings"].items()),
                    f"{r['within']} of {r['groups']}",
                    f"{r['share_median']:.1%} [{r['share_max']:.1%}]",
                    f"{r['stages_median']:g}",
                ]
                for r in races
            ],
            "-rrr",
        ),
        "",
    ]


def _tau_lines(taus: list[dict]) -> list[str]:
    """Kendall's τ of each rung metric against the final ranking, per episode."""
    if not taus:
        return []
    return [
        "## Rung metrics: how early scores rank the configurations",
        "",
        "Kendall's τ between the configurations' IQM over a group's seeds of each metric at episode k and their "
        "final IQM over every seed, averaged over the groups (1: the same order).",
        "",
        *_tables.markdown(
            ["episodes", "auc (mean return so far)", "rolling (mean of the last window)"],
            [[f"{t['episodes']:,}", f"{t['auc']:.3f}", f"{t['rolling']:.3f}"] for t in taus],
            "rrr",
        ),
        "",
    ]


def _head_to_head(grid: dict, halv: dict, labels: list[str]) -> list[str]:
    """The grid's and halving's winners on the held-out seeds, and what each search cost."""
    share = halv["agent_steps_search"] / grid["agent_steps_search"]
    g, h = grid["heldout"], halv["heldout"]
    within = g["iqm_ci"][0] <= h["iqm"] <= g["iqm_ci"][1]
    return [
        "# Successive halving against the full default grid",
        "",
        f"Grid: {len(labels)} configurations x {TUNING_SEEDS} tuning seeds, {HELDOUT_SEEDS} held-out seeds "
        f"(seeds {TUNING_SEEDS} to {TUNING_SEEDS + HELDOUT_SEEDS - 1}).",
        "",
        *_tables.markdown(
            ["search", "winner", "held-out IQM [95% CI]", "agent-steps (search)", "share of the grid"],
            [
                ["grid", labels[grid["winner"]], _ci_text(g), f"{grid['agent_steps_search']:,}", "100%"],
                ["halving", labels[halv["winner"]], _ci_text(h), f"{halv['agent_steps_search']:,}", f"{share:.1%}"],
            ],
            "--rrr",
        ),
        "",
        f"Halving's winner {'lies' if within else 'does not lie'} within the grid best's held-out CI, "
        f"for {share:.1%} of the grid's agent-steps.",
        "",
    ]


RUNG_HEADERS = (
    "min_episodes",
    "rung metric",
    "share of the grid's agent-steps, median [range]",
    "best dropped",
    "pick's IQM on other seeds",
)


def _caveat_lines(caveat: dict, labels: list[str], rungs: list[dict]) -> list[str]:
    """How often halving, replayed on disjoint seed groups, drops the configuration every seed ranks best."""
    groups = caveat["groups"]
    n = len(groups)
    dropped = [x for x in groups if x["halving_pick"] != caveat["best"]]
    grid_missed = [x for x in groups if x["grid_pick"] != caveat["best"]]
    return [
        f"## The pruning caveat, over {caveat['seeds']} seeds",
        "",
        f"The configuration all {caveat['seeds']} seeds rank best: {labels[caveat['best']]} "
        f"(IQM {caveat['best_iqm']:.1f}). Halving replayed on {n} disjoint groups of {GROUP} seeds:",
        "",
        f"- halving dropped it in {len(dropped)} of {n} groups ({len(dropped) / n:.0%}); rungs where it was "
        f"dropped: {sorted({x['best_dropped_at'] for x in dropped if x['best_dropped_at']}) or 'none'}",
        f"- a full {GROUP}-seed grid missed it in {len(grid_missed)} of {n} groups ({len(grid_missed) / n:.0%})",
        f"- IQM of the picks on the other seeds: halving median "
        f"{np.median([x['halving_pick_iqm_outside'] for x in groups]):.1f}, grid median "
        f"{np.median([x['grid_pick_iqm_outside'] for x in groups]):.1f}, the best "
        f"{np.median([x['best_iqm_outside'] for x in groups]):.1f}",
        f"- halving's agent-steps per group: median "
        f"{np.median([x['halving_agent_steps'] / x['grid_agent_steps'] for x in groups]):.1%} of the grid's",
        "",
        "By first rung and rung metric (reduction factor as above), over the same groups:",
        "",
        *_tables.markdown(
            RUNG_HEADERS,
            [
                [
                    x["min_episodes"],
                    x["rung_metric"],
                    f"{x['share_median']:.1%} [{x['share_range'][0]:.1%}, {x['share_range'][1]:.1%}]",
                    f"{x['dropped']} of {x['groups']}",
                    f"{x['pick_iqm_median']:.1f}",
                ]
                for x in rungs
            ],
            "r-rrr",
        ),
        "",
        *_tables.markdown(
            ["group", "halving pick", "grid pick", "best dropped at rung", "halving pick IQM (other seeds)"],
            [
                [
                    x["group"],
                    x["halving_pick"],
                    x["grid_pick"],
                    x["best_dropped_at"] or "",
                    f"{x['halving_pick_iqm_outside']:.1f}",
                ]
                for x in groups
            ],
            "r--rr",
        ),
        "",
    ]


@_cli.entry_point
def main(argv: list[str]) -> int:
    import tyro

    args = tyro.cli(Args, args=argv, description=__doc__)
    if args.caveat_seeds < 2 * GROUP or args.caveat_seeds % GROUP:
        raise InputError(f"--caveat-seeds must be a multiple of {GROUP} and >= {2 * GROUP}, got {args.caveat_seeds}")
    grid, halving, caveat = _configs(args)
    _cli.set_compile_cache(_cli.compile_cache_dir(None, False))
    from cartq_jax.engine.workers import keep_workers

    with keep_workers():  # the three runs train on one set of worker processes
        _run(grid, args.out / "grid", args)
        _run(halving, args.out / "halving", args)
        _run(caveat, args.out / "caveat", args)
    from cartq_jax.sweep.results import open_results

    labels = open_results(args.out / "caveat").labels()
    study = caveat_study(args.out / "caveat", args.min_episodes, args.reduction_factor)
    rungs = [
        row
        for metric in ("auc", "rolling")
        for row in rung_sensitivity(args.out / "caveat", args.caveat_min_episodes, args.reduction_factor, metric)
    ]
    races = [race_study(args.out / "caveat", settings) for settings in RACES]
    taus = rung_metric_taus(args.out / "caveat")
    print(report(args.out, args.out / "grid", args.out / "halving", study, labels, rungs, races, taus))
    return 0


if __name__ == "__main__":
    sys.exit(main())
