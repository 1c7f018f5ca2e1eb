"""``python -m experiments.search_compare``: which search method finds a
configuration as good as the full grid's best, for how much of its compute?

One search problem (``experiments/configs/search.toml``: a ``[grid]`` and a
``[space]`` over the same hyperparameters), searched by every method at an
equal agent-step budget, ``--repeats`` times. Repeat ``r`` sets ``[run] seed =
r``, so its tuning and held-out seeds differ from every other repeat's. In each
repeat:

* ``grid``: the full grid on the tuning seeds, its best configuration
  retrained on the held-out seeds. Its search agent-steps are the budget ``B``.
* ``halving``: successive halving of the same grid (``[search] min_episodes``,
  ``reduction_factor``); it spends what it spends.
* ``race``: racing the same grid over seeds and episodes (``[search] method =
  "race"``, ``episode_rungs = true``, the first rung at :data:`RACE_FIRST_RUNG`
  of the episodes); it spends what it spends.
* ``random``, ``tpe`` (with Optuna's successive-halving pruner), ``cmaes``:
  Optuna studies of ``[space]`` that ask no new trial once they have spent
  ``--budget-fraction`` x ``B`` agent-steps (``[search] agent_steps``);
* ``pbt``: population-based training of ``[space]`` (``[search] interval``),
  with as many members as grid configurations ``--budget-fraction`` x ``B``
  agent-steps train on average.

``--trials N`` gives every study N trials and PBT N members instead.

Every winner is retrained on the same held-out seeds as the grid's best (those
of its repeat). Each (method, repeat) is a normal results folder
``<out>/<method>/repeat-<r>``; a complete one is read back, not retrained.
Written in ``--out``: ``compare.csv`` (one row per method and repeat),
``summary.csv`` (one row per method), ``plots/anytime.png`` and ``report.md``
with the verdict on the target: a held-out IQM within the grid best's 95% CI
(or above it) for at most 25% of the grid's agent-steps.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from cartq_jax import _files, _tables
from cartq_jax._errors import InputError
from experiments import _cli

PRESET = Path(__file__).resolve().parent / "configs" / "search.toml"

METHODS = ("grid", "random", "halving", "race", "tpe", "cmaes", "pbt")
"""The methods, in the order they run and are shown; ``grid`` always runs (its agent-steps are the budget)."""

SEARCHES: dict[str, dict[str, Any]] = {
    "grid": {"method": "grid"},
    "random": {"method": "optuna", "sampler": "random", "pruner": "none"},
    "halving": {"method": "halving"},
    "race": {"method": "race", "episode_rungs": True},  # its first rung: RACE_FIRST_RUNG of the episodes
    "tpe": {"method": "optuna", "sampler": "tpe", "pruner": "halving"},
    "cmaes": {"method": "optuna", "sampler": "cmaes", "pruner": "none"},
    "pbt": {"method": "pbt"},
}
"""The ``[search]`` fields each method sets (the file's ``[search]`` gives the rest)."""

SPACE_METHODS = ("random", "tpe", "cmaes", "pbt")
"""The methods that search ``[space]``."""

RACE_FIRST_RUNG = 0.3
"""The race's first episode rung, as a fraction of ``run.max_episodes`` (300 of 1,000): earlier rungs mis-rank the
schedules that decay slowly, and a race drops what its test finds worse there (docs/search.md, "Racing")."""

TARGET_SHARE = 0.25
"""The default target: a held-out IQM within the grid best's CI for at most this share of the grid's agent-steps."""

TRIALS_CAP = 512
"""Trials of an Optuna study that stops at an agent-step budget (``[search] agent_steps``), when it has one."""

MIN_TRIALS = 4


@dataclasses.dataclass(frozen=True)
class Args:
    """Compare grid, random, halving, race, TPE, CMA-ES and PBT on one search space at an equal agent-step budget."""

    config: Path | None = None
    """File with a [grid] and a [space] over the same hyperparameters; default: experiments/configs/search.toml."""
    out: Path | None = None
    """Folder of the comparison; default: results/search_compare-<UTC date-time>."""
    repeats: int = 3
    """Repeats of every method; repeat r sets [run] seed = r (other tuning and held-out seeds)."""
    methods: tuple[str, ...] = METHODS
    """Methods to run (grid always runs: its agent-steps are the budget)."""
    budget_fraction: float = 0.25
    target_share: float = TARGET_SHARE
    """The target's budget: a held-out IQM within the grid best's CI for at most this fraction of the grid's
    agent-steps (0 < f <= 1)."""
    """Agent-step budget of random, tpe, cmaes and pbt, as a fraction of the grid's in the same repeat (0 < f <= 1)."""
    trials: int | None = None
    """Trials of every Optuna study and PBT's population, instead of the agent-step budget of --budget-fraction."""
    workers: int | None = None
    """Training processes (default: one per core)."""
    overwrite: bool = False
    """Retrain every run, replacing its folder (default: read complete folders back)."""


# ------------------------------------------------------------------ configs


def _check_args(args: Args) -> tuple[str, ...]:
    """The methods to run, in :data:`METHODS` order (grid first), after checking the flags."""
    unknown = [m for m in args.methods if m not in METHODS]
    if unknown:
        raise InputError(f"--methods: unknown method {unknown[0]!r}; valid methods: {', '.join(METHODS)}")
    if args.repeats < 1:
        raise InputError(f"--repeats must be >= 1, got {args.repeats}")
    if not (0 < args.budget_fraction <= 1) or not math.isfinite(args.budget_fraction):
        raise InputError(f"--budget-fraction must be in (0, 1], got {args.budget_fraction}")
    if not (0 < args.target_share <= 1) or not math.isfinite(args.target_share):
        raise InputError(f"--target-share must be in (0, 1], got {args.target_share}")
    if args.trials is not None and args.trials < 1:
        raise InputError(f"--trials must be >= 1, got {args.trials}")
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers must be >= 1, got {args.workers}")
    return tuple(m for m in METHODS if m == "grid" or m in args.methods)


def _space_only(config):
    """``config`` with one value (the first) on every ``[grid]`` axis that ``[space]`` searches."""
    from cartq_jax.sweep.config import AXES

    def axis(param: str) -> str:
        return param if param in AXES else "discretizer"  # bins, bounds, tilings, edges

    grid = {a: values[:1] if a in config.space else values for a, values in config.grid.items()}
    varied = tuple(p for p in config.varied if axis(p) not in config.space)
    return dataclasses.replace(config, grid=grid, varied=varied)


def load(args: Args, methods: tuple[str, ...]):
    """The file's config (``[search]`` checks left to each method) after checking it fits the comparison."""
    from cartq_jax.sweep.config import load_config

    path = args.config or PRESET
    config = load_config(path, check_search=False)
    if config.num_configs < 2:
        raise InputError(f"{path}: needs a [grid] with several configurations (the reference and its budget)")
    if not config.space and any(m in SPACE_METHODS for m in methods):
        needs = ", ".join(m for m in methods if m in SPACE_METHODS)
        raise InputError(f"{path}: needs a [space] table ({needs} search it); or pass --methods grid halving")
    return config


def method_config(config, method: str, repeat: int):
    """The config of ``method`` in repeat ``repeat`` (an Optuna study or PBT with :data:`MIN_TRIALS` trials,
    which :func:`budget_search` then sets)."""
    from cartq_jax.sweep import config as config_lib

    search = dict(SEARCHES[method])
    search["heldout_seeds"] = config.search.heldout_seeds or config_lib.DEFAULT_HELDOUT_SEEDS
    if method == "race":
        search["min_episodes"] = max(1, int(RACE_FIRST_RUNG * config.run.max_episodes))
    if method in SPACE_METHODS:
        base = _space_only(config)
        search["trials"] = MIN_TRIALS
    else:
        base = dataclasses.replace(config, space={})
    return config_lib.with_overrides(base, run={"seed": repeat}, search=search)


def has_agent_step_budget() -> bool:
    """Whether ``[search]`` can stop a study at an agent-step budget (``agent_steps``)."""
    from cartq_jax.sweep.config import SearchConfig

    return "agent_steps" in {f.name for f in dataclasses.fields(SearchConfig)}


def member_cost(grid_dir: Path) -> float:
    """Agent-steps one configuration of the grid's best quarter (by the IQM of its seeds' final means) cost:
    what a PBT member costs, as the population moves to the good configurations, whose episodes last longest."""
    import pandas as pd

    from cartq_jax import stats

    table = pd.read_csv(grid_dir / "summary.csv")
    per = table.groupby("config").agg(steps=("steps", "sum"), iqm=("final_mean", lambda v: stats.iqm(v.to_numpy())))
    best = per.sort_values("iqm", ascending=False, kind="stable").head(max(1, len(per) // 4))
    return float(best["steps"].mean())


def budget_search(
    method: str, grid_steps: int, grid_configs: int, fraction: float, trials: int | None, member: float | None = None
):
    """The ``[search]`` fields that give ``method`` about ``fraction`` of the grid's ``grid_steps`` agent-steps:
    an Optuna study stops at that budget where ``[search]`` has ``agent_steps`` (trials then only a cap), else
    gets the number of grid configurations that many agent-steps train on average; PBT's population is the
    budget over ``member`` (:func:`member_cost`; the grid's average configuration without it); ``trials``
    (``--trials``) replaces all of them."""
    budget = fraction * grid_steps
    if trials is not None:  # --trials: that many, no agent-step budget
        return {"trials": trials}
    average = grid_steps / grid_configs
    if method == "pbt":
        return {"trials": max(MIN_TRIALS, round(budget / (member or average)))}
    if has_agent_step_budget():
        return {"trials": TRIALS_CAP, "agent_steps": max(1, int(budget))}
    return {"trials": max(MIN_TRIALS, round(budget / average))}


# ------------------------------------------------------------------ running


def _log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _run(config, folder: Path, args: Args, what: str) -> dict:
    """Train ``config`` in ``folder`` (or read a complete folder of the same config back); its metadata."""
    from cartq_jax.sweep import config as config_lib
    from cartq_jax.sweep import run as run_lib

    saved = folder / "config.toml"
    if saved.exists() and not args.overwrite:
        if config_lib.load_config(saved, check_search=False) != config:
            raise InputError(f"{folder}: holds a run of another configuration; pass --overwrite to replace it")
        if run_lib.is_complete(folder):
            _log(f"{what}: reusing {folder} (complete)")
            return json.loads((folder / "metadata.json").read_text())
        _log(f"{what}: resuming {folder}")
    else:
        _log(f"{what}: training -> {folder}")
    done = run_lib.run_sweep(
        config,
        folder,
        resume=saved.exists() and not args.overwrite,
        overwrite=args.overwrite,
        workers=args.workers,
        log=_log,
    )
    return done.metadata


def _anytime(folder: Path) -> list[dict]:
    with open(folder / "anytime.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    return [
        {"label": r["label"], **{k: float(r[k]) for k in ("agent_steps", "iqm", "ci_low", "ci_high")}} for r in rows
    ]


def row(method: str, repeat: int, folder: Path, meta: dict, grid: dict, target_share: float = TARGET_SHARE) -> dict:
    """The ``compare.csv`` row of one run (``grid``: the metadata of the repeat's grid)."""
    held, ref = meta["heldout"], grid["heldout"]
    share = meta["agent_steps_search"] / grid["agent_steps_search"]
    within = held["iqm"] >= ref["iqm_ci"][0]
    anytime = _anytime(folder)
    # The target reads the anytime curve: the incumbent's held-out IQM when the
    # search had spent target_share of the grid's agent-steps (NaN: no incumbent yet).
    budget = target_share * grid["agent_steps_search"]
    early = [a for a in anytime if a["agent_steps"] <= budget + 1e-9]
    at_target = early[-1]["iqm"] if early else math.nan
    return {
        "method": method,
        "repeat": repeat,
        "seed": meta.get("master_seed", repeat),
        "heldout_iqm": held["iqm"],
        "heldout_iqm_ci_low": held["iqm_ci"][0],
        "heldout_iqm_ci_high": held["iqm_ci"][1],
        "heldout_mean": held["mean"],
        "heldout_median": held["median"],
        "heldout_seeds": held["n"],
        "agent_steps_search": int(meta["agent_steps_search"]),
        "share_of_grid": share,
        "search_wall_s": float(meta.get("search_wall_s", meta.get("wall_s", math.nan))),
        "trials": int(meta["configurations"]),
        "winner": meta["winner"],
        "winner_label": anytime[-1]["label"] if anytime else "",
        "grid_iqm_ci_low": ref["iqm_ci"][0],
        "grid_iqm_ci_high": ref["iqm_ci"][1],
        "within_grid_ci": bool(within),
        "iqm_at_target_share": at_target,
        "meets_target": bool(method != "grid" and at_target >= ref["iqm_ci"][0]),
        "folder": str(folder),
    }


def run_all(args: Args, config, methods: tuple[str, ...], out: Path) -> tuple[list[dict], dict]:
    """Every (method, repeat) run; the ``compare.csv`` rows and each run's anytime curve and search agent-steps."""
    rows, curves = [], {}
    for repeat in range(args.repeats):
        grid_dir = out / "grid" / f"repeat-{repeat}"
        grid = _run(method_config(config, "grid", repeat), grid_dir, args, f"[repeat {repeat}] grid")
        grid_configs = int(grid.get("configurations") or config.num_configs)
        for method in methods:
            folder = out / method / f"repeat-{repeat}"
            if method == "grid":
                meta = grid
            else:
                c = method_config(config, method, repeat)
                if method in SPACE_METHODS:
                    fields = budget_search(
                        method,
                        grid["agent_steps_search"],
                        grid_configs,
                        args.budget_fraction,
                        args.trials,
                        member_cost(grid_dir) if method == "pbt" else None,
                    )
                    from cartq_jax.sweep import config as config_lib

                    c = config_lib.with_overrides(c, search=fields)
                meta = _run(c, folder, args, f"[repeat {repeat}] {method}")
            rows.append(row(method, repeat, folder, meta, grid, args.target_share))
            curves[(method, repeat)] = (_anytime(folder), int(meta["agent_steps_search"]))
    return rows, curves


# ------------------------------------------------------------------ outputs


def _csv(rows: list[dict]) -> str:
    """``rows`` (dicts with the same keys) as CSV, floats to 6 significant digits."""
    short = [[f"{v:.6g}" if isinstance(v, float) else v for v in r.values()] for r in rows]
    return _tables.csv_text(list(rows[0]), short)


def summarize(rows: list[dict], methods: tuple[str, ...]) -> list[dict]:
    """One row per method: the median held-out IQM over the repeats and its range, the mean share of the grid's
    agent-steps, and in how many repeats it met the target."""
    out = []
    for method in methods:
        mine = [r for r in rows if r["method"] == method]
        iqm = np.array([r["heldout_iqm"] for r in mine])
        share = np.array([r["share_of_grid"] for r in mine])
        n = len(mine)
        out.append(
            {
                "method": method,
                "repeats": n,
                "heldout_iqm_median": float(np.median(iqm)),
                "heldout_iqm_min": float(iqm.min()),
                "heldout_iqm_max": float(iqm.max()),
                "share_mean": float(share.mean()),
                "share_min": float(share.min()),
                "share_max": float(share.max()),
                "search_wall_s_mean": float(np.mean([r["search_wall_s"] for r in mine])),
                "within_grid_ci": f"{sum(r['within_grid_ci'] for r in mine)}/{n}",
                "meets_target": "reference" if method == "grid" else f"{sum(r['meets_target'] for r in mine)}/{n}",
            }
        )
    return out


def _step_values(points: list[dict], x: np.ndarray) -> np.ndarray:
    """A run's incumbent IQM at each agent-steps ``x`` (held after its last point; NaN before its first)."""
    px = np.array([p["agent_steps"] for p in points])
    py = np.array([p["iqm"] for p in points])
    i = np.searchsorted(px, x, side="right") - 1
    return np.where(i >= 0, py[np.clip(i, 0, None)], np.nan)


def _draw_grid_reference(ax, grid_rows: list[dict], target_share: float) -> None:
    """The grid's best held-out IQM with its CI band, and the target's share of its agent-steps."""
    ci_low = float(np.mean([r["grid_iqm_ci_low"] for r in grid_rows]))
    ci_high = float(np.mean([r["grid_iqm_ci_high"] for r in grid_rows]))
    grid_iqm = float(np.mean([r["heldout_iqm"] for r in grid_rows]))
    ax.axhspan(ci_low, ci_high, color="0.5", alpha=0.2, linewidth=0)
    ax.axhline(
        grid_iqm,
        ls="--",
        color="0.4",
        lw=1.0,
        label=f"grid best: held-out IQM {grid_iqm:.1f}, its 95% CI [{ci_low:.1f}, {ci_high:.1f}] shaded grey "
        "(means over the repeats)",
    )
    grid_steps = float(np.mean([r["agent_steps_search"] for r in grid_rows]))
    ax.axvline(
        target_share * grid_steps,
        ls=":",
        color="0.25",
        lw=1.3,
        label=f"{target_share:.0%} of the grid's agent-steps (the target's budget)",
    )


def _draw_method(ax, xs: np.ndarray, x_end: float, method: str, runs: list, color) -> None:
    """One method's repeats: the mean step curve with its min..max band, or one point with error bars."""
    ys = np.array([_step_values(points, xs) for points, _ in runs])
    finals = np.array([points[-1]["iqm"] for points, _ in runs])
    spent = np.array([end for _, end in runs], float)
    label = (
        f"{method}: held-out IQM {np.mean(finals):.1f} [{finals.min():.1f}, {finals.max():.1f}] "
        f"for {np.mean(spent):,.0f} agent-steps"
    )
    defined = np.all(np.isfinite(ys), axis=0)
    stop = np.median(spent)
    solid = defined & (xs <= stop)
    if solid.sum() >= 2:
        ax.fill_between(
            xs[defined], ys[:, defined].min(0), ys[:, defined].max(0), step="post", color=color, alpha=0.15, lw=0
        )
        ax.plot(xs[solid], ys[:, solid].mean(0), drawstyle="steps-post", color=color, lw=1.8, label=label)
        if defined.sum() > solid.sum():  # the winner held after the search ends
            after = defined & (xs >= xs[solid][-1])
            ax.plot(xs[after], ys[:, after].mean(0), drawstyle="steps-post", color=color, lw=1.0, ls="--")
        ax.plot([stop], [ys[:, solid][:, -1].mean()], "o", color=color, ms=5)
        return
    # one point per repeat (PBT, grid): the mean, with the repeats' range on both axes
    ax.errorbar(
        [spent.mean()],
        [finals.mean()],
        xerr=[[spent.mean() - spent.min()], [spent.max() - spent.mean()]],
        yerr=[[finals.mean() - finals.min()], [finals.max() - finals.mean()]],
        fmt="o",
        color=color,
        ms=6,
        capsize=4,
        label=label,
    )
    if x_end > spent.max():
        ax.plot([spent.mean(), x_end], [finals.mean()] * 2, color=color, lw=1.0, ls="--")


def plot(
    path: Path,
    curves: dict,
    rows: list[dict],
    methods: tuple[str, ...],
    repeats: int,
    target_share: float = TARGET_SHARE,
) -> Path:
    """``plots/anytime.png``: per method the mean over repeats of the incumbent's held-out IQM against
    agent-steps, with the min..max band of the repeats."""
    from cartq_jax.sweep.plots import HIGHLIGHT_COLORS, bottom_legend, fit_title, new_figure, save

    every = [p["agent_steps"] for (points, _) in curves.values() for p in points]
    ends = [end for (_, end) in curves.values()]
    x_min, x_end = max(1.0, min(every + ends)), float(max(every + ends))
    xs = np.geomspace(x_min, x_end, 600) if x_end > x_min else np.array([x_end])
    fig = new_figure(10, 6.5)
    ax = fig.add_subplot()
    _draw_grid_reference(ax, [r for r in rows if r["method"] == "grid"], target_share)
    for k, method in enumerate(methods):
        runs = [curves[(method, r)] for r in range(repeats)]
        _draw_method(ax, xs, x_end, method, runs, HIGHLIGHT_COLORS[k % len(HIGHLIGHT_COLORS)])
    if x_end / x_min > 20:
        ax.set_xscale("log")
    ax.set_xlabel("agent-steps spent by the search")
    ax.set_ylabel("held-out IQM of the final 100-episode mean return")
    ax.grid(True, alpha=0.3)
    title = ax.set_title(f"Held-out IQM of each search's incumbent against its agent-steps, {repeats} repeat(s)")
    caption = (
        f"Lines: the mean over {repeats} repeat(s) of each run's incumbent held-out IQM (a step function, held "
        "flat until the incumbent changes), solid up to the median agent-steps the method spent, dashed after "
        "(its winner held); shaded: min..max over the repeats. A method with one point per run (PBT's winner, "
        "the grid's best) is its mean, with the repeats' min..max as error bars. Legend: mean [min, max] of the "
        "final held-out IQM."
    )
    bottom_legend(fig, caption)
    fit_title(fig, title)
    return save(fig, path)


def _percent(x: float) -> str:
    return f"{100 * x:.1f}%"


def _budget_text(args: Args) -> str:
    f = args.budget_fraction
    if args.trials is not None:
        return (
            f"Budget: --trials {args.trials}: every Optuna study (random, tpe, cmaes) runs {args.trials} trials and "
            f"pbt has {args.trials} members. Halving spends what it spends. The shares below are measured against "
            "the grid's search agent-steps in the same repeat."
        )
    optuna = (
        f"random, tpe and cmaes ask no new trial once they have spent {f:g}·B agent-steps ([search] agent_steps; "
        "the trials running then finish, so they spend a little more)"
        if has_agent_step_budget()
        else f"random, tpe and cmaes get as trials the number of grid configurations that {f:g}·B agent-steps "
        "train on average (a pruned or cheap trial spends less, a good one more)"
    )
    return (
        f"Budget: B, the grid's search agent-steps in the same repeat (--budget-fraction {f:g}). {optuna}; pbt "
        f"gets as members {f:g}·B over what one of the grid's best quarter of configurations cost (its members "
        "move to the good configurations, whose episodes last longest; its real share depends on how fast they "
        "get there). Halving spends what it spends. The shares below are measured."
    )


def _verdict(s: dict, rows: list[dict], target_share: float) -> str:
    """The verdict line of method ``s`` (a summary row) over its runs in ``rows``."""
    mine = [r for r in rows if r["method"] == s["method"]]
    met = sum(r["meets_target"] for r in mine)
    misses = []
    none = sum(math.isnan(r["iqm_at_target_share"]) for r in mine)
    worse = sum(not r["meets_target"] for r in mine) - none
    if none:
        misses.append(f"it had no incumbent yet at {target_share:.0%} of the grid's agent-steps in {none}")
    if worse:
        misses.append(f"its incumbent then was below the grid best's CI in {worse}")
    verdict = "meets" if met == len(mine) else "misses" if met == 0 else "partly meets"
    why = f": {'; '.join(misses)} of {len(mine)} repeat(s)" if misses else ""
    return f"- **{s['method']}** {verdict} the target ({met}/{len(mine)} repeats){why}."


def _run_row(r: dict) -> list[Any]:
    """One run's row of the report's "Every run" table."""
    return [
        r["method"],
        r["repeat"],
        f"{r['heldout_iqm']:.1f} [{r['heldout_iqm_ci_low']:.1f}, {r['heldout_iqm_ci_high']:.1f}]",
        f"[{r['grid_iqm_ci_low']:.1f}, {r['grid_iqm_ci_high']:.1f}]",
        f"{r['agent_steps_search']:,}",
        _percent(r["share_of_grid"]),
        f"{r['iqm_at_target_share']:.1f}",
        r["trials"],
        r["winner_label"],
        "reference" if r["method"] == "grid" else "yes" if r["meets_target"] else "no",
    ]


def _summary_table(summary: list[dict]) -> list[str]:
    """The report's "Summary" table: one row per method."""
    headers = [
        "method",
        "held-out IQM, median [min, max]",
        "agent-steps, mean share of the grid [min, max]",
        "within the grid's CI",
        "meets the target",
        "search wall time, mean",
    ]
    summary_rows = [
        [
            s["method"],
            f"{s['heldout_iqm_median']:.1f} [{s['heldout_iqm_min']:.1f}, {s['heldout_iqm_max']:.1f}]",
            f"{_percent(s['share_mean'])} [{_percent(s['share_min'])}, {_percent(s['share_max'])}]",
            s["within_grid_ci"],
            s["meets_target"],
            f"{s['search_wall_s_mean']:.1f} s",
        ]
        for s in summary
    ]
    return _tables.markdown(headers, summary_rows, "-rrrrr")


def report(
    out: Path, args: Args, config, methods: tuple[str, ...], rows: list[dict], summary: list[dict], settings: dict
) -> str:
    run, share = config.run, args.target_share
    heldout = rows[0]["heldout_seeds"]
    lines = [
        "# Search methods at an equal agent-step budget",
        "",
        f"Config: `{config.source}`: a grid of {config.num_configs} configurations and a space of "
        f"{len(config.space)} dimensions ({', '.join(config.space) or 'none'}). Every run trains on "
        f"{run.seeds} tuning seeds for up to {run.max_episodes} episodes, and its winner is retrained on "
        f"{heldout} held-out seeds (the seeds after the tuning seeds). {args.repeats} repeat(s): repeat r sets "
        "[run] seed = r, so every repeat has its own tuning and held-out seeds; within a repeat every method "
        "shares them.",
        "",
        _budget_text(args),
        "",
        *_tables.markdown(["method", "[search]"], [[m, settings[m]] for m in methods]),
        "",
        "## Summary",
        "",
        f"Target: a held-out IQM within the grid best's 95% CI (or above it) for at most "
        f"{share:.0%} of the grid's agent-steps, in the same repeat. It is read off each search's anytime "
        f"curve: the held-out IQM of the search's incumbent when it had spent {share:.0%} of the grid's "
        "agent-steps (a search that ran on keeps that point). The held-out IQM columns are the final winner's.",
        "",
    ]
    lines += _summary_table(summary)
    lines += ["", "![anytime](plots/anytime.png)", "", "## Verdict", ""]
    lines += [_verdict(s, rows, share) for s in summary if s["method"] != "grid"]
    lines += [
        "",
        "## Every run",
        "",
    ]
    headers = ["method", "repeat", "held-out IQM [95% CI]", "grid best's CI", "agent-steps (search)"]
    headers += ["share of the grid", f"IQM at {share:.0%}", "trials", "winner", "meets"]
    lines += _tables.markdown(headers, [_run_row(r) for r in rows], "-rrrrrrr")
    lines += [
        "",
        "Held-out IQM: over the held-out seeds' final 100-episode mean return, with its 95% stratified bootstrap "
        "CI. Agent-steps: environment steps of the search, summed over its agents (the held-out retraining is "
        "not counted). Wall time: the run's search_wall_s (search and held-out retraining). Each run's own "
        "report, search table and anytime curve are in `<method>/repeat-<r>/`; `compare.csv` and `summary.csv` "
        "hold these tables.",
        "",
    ]
    text = "\n".join(lines)
    _files.write_text(out / "report.md", text)
    return text


def _settings_text(config) -> str:
    s = config.search
    keys = {
        "grid": ("method",),
        "halving": ("method", "min_episodes", "reduction_factor", "rung_metric"),
        "optuna": ("method", "sampler", "pruner", "trials", "agent_steps")
        + (("min_episodes", "reduction_factor", "rung_metric") if s.pruner != "none" else ()),
        "pbt": ("method", "trials", "interval", "quantile", "resample_probability"),
        "race": ("method", "test", "min_seeds", "step_seeds", "max_seeds", "episode_rungs")
        + (("min_episodes", "reduction_factor", "rung_metric") if s.episode_rungs else ()),
    }[s.method]
    text = [f"{k} = {getattr(s, k)!r}".replace("'", '"') for k in keys if getattr(s, k, None) is not None]
    if s.method == "optuna" and getattr(s, "agent_steps", None) is not None:
        text = [t + " (a cap: the study stops asking at agent_steps)" if t.startswith("trials") else t for t in text]
    return ", ".join(text)


@_cli.entry_point
def main(argv: list[str]) -> int:
    import tyro

    args = tyro.cli(Args, args=argv, description=__doc__)
    methods = _check_args(args)
    config = load(args, methods)
    for method in methods:  # every method's [search] fits the file, before anything runs
        method_config(config, method, 0)
    out = args.out or Path("results") / f"search_compare-{datetime.datetime.now(datetime.UTC):%Y%m%d-%H%M%S}"
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    _cli.set_compile_cache(_cli.compile_cache_dir(None, False))
    from cartq_jax.engine.workers import keep_workers

    with keep_workers():  # every run trains on one set of worker processes
        rows, curves = run_all(args, config, methods, out)
    from cartq_jax.sweep import config as config_lib

    settings = {}
    for method in methods:
        saved = config_lib.load_config(out / method / "repeat-0" / "config.toml", check_search=False)
        settings[method] = _settings_text(saved)
    summary = summarize(rows, methods)
    _files.write_text(out / "compare.csv", _csv(rows))
    _files.write_text(out / "summary.csv", _csv(summary))
    plot(out / "plots" / "anytime.png", curves, rows, methods, args.repeats, args.target_share)
    print(report(out, args, config, methods, rows, summary, settings))
    return 0


if __name__ == "__main__":
    sys.exit(main())
