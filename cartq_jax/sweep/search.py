"""Search a grid for the best configuration for the least compute, and score
the winner honestly on held-out seeds.

:func:`run_search` runs a ``[search]`` of ``method = "halving"``
(:mod:`cartq_jax.sweep.halving`) through the streaming engine, on the
configuration's tuning seeds ``first_seed .. first_seed + seeds - 1``. Every
search then ends the same way (Eimer et al. 2023): the winner, and each
configuration that was the search's incumbent on the way, is retrained from
scratch on ``heldout_seeds`` seeds that come after the tuning seeds, so no
score it reports was seen by the search. A grid with ``heldout_seeds`` ends
the same way (:func:`finish_grid`).

Files, besides the search's ``config.toml``: ``search.csv`` (one row per
configuration: hyperparameters, bracket, status, the rung reached, agent-steps
and the score at each rung), ``best.toml`` (the winner as a grid file on the
held-out seeds: ``--config best.toml`` reproduces ``heldout/``),
``heldout/`` (a normal results folder of that run), ``anytime.csv`` (the
held-out score of each incumbent against the agent-steps the search had
spent when it took the lead), ``plots/anytime.png``, ``report.md`` and
``metadata.json`` (``agent_steps_search``, ``agent_steps_heldout`` and their
sum ``agent_steps``).
"""

from __future__ import annotations

import dataclasses
import io
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from cartq_jax import _files, _tables, stats
from cartq_jax.engine import classes, distributed
from cartq_jax.engine.stream import has_checkpoint
from cartq_jax.engine.workers import Overall, make_pool, stream_agents, train_agents
from cartq_jax.hparams import Shapes, stack
from cartq_jax.sweep import agents as agents_lib
from cartq_jax.sweep import config as config_lib
from cartq_jax.sweep import folder as folder_lib
from cartq_jax.sweep import grid as grid_lib
from cartq_jax.sweep import halving
from cartq_jax.sweep import labels as labels_lib
from cartq_jax.sweep import results as results_lib
from cartq_jax.sweep.config import SearchConfig, SweepConfig

GRID_METHODS = ("halving", "race")
"""The search methods over a ``[grid]``'s configurations (the others sample a ``[space]``)."""

SEARCH_FILES = ("search.csv", "best.toml", "anytime.csv", "report.md")
"""Files a search adds to a results folder, besides ``heldout/``."""


def single(config: SweepConfig, values: dict[str, Any]) -> SweepConfig:
    """One configuration (a dict of :func:`~cartq_jax.sweep.config.expand`'s)
    as a grid of one, with no ``[space]``."""
    representation = {k: values[k] for k in ("bins", "bounds", "tilings", "edges")}
    grid = {a: (representation if a == "discretizer" else values[a],) for a in config.grid}
    return dataclasses.replace(config, grid=grid, varied=(), space={})


def heldout_run(config: SweepConfig):
    """``[run]`` of the held-out retraining: ``heldout_seeds`` seeds right
    after the tuning seeds (so the two never overlap)."""
    return dataclasses.replace(
        config.run,
        seeds=config_lib.heldout_count(config.search),
        first_seed=config.run.first_seed + config.run.seeds,
        save_q_tables=False,
    )


def heldout_config(config: SweepConfig, values: dict[str, Any]) -> SweepConfig:
    """Configuration ``values`` retrained on the held-out seeds, as a plain grid."""
    return dataclasses.replace(single(config, values), run=heldout_run(config), search=SearchConfig())


def make_scheduler(config: SweepConfig, out: Path | None = None):
    """The search's scheduler for ``config``: a
    :class:`~cartq_jax.sweep.halving.HalvingScheduler`,
    :class:`~cartq_jax.sweep.samplers.OptunaScheduler` (its study written to
    ``out / study.db``, if ``out`` is given),
    :class:`~cartq_jax.sweep.pbt.PBTScheduler` or
    :class:`~cartq_jax.sweep.race.RaceScheduler`."""
    s, run = config.search, config.run
    rungs = {  # what halving and the race share: the grid, its seeds, the episode rungs and the scores
        "num_configs": config.num_configs,
        "seeds": run.seeds,
        "max_episodes": run.max_episodes,
        "min_episodes": s.min_episodes,
        "reduction_factor": s.reduction_factor,
        "metric": s.metric,
        "seed": run.seed,
        "rung_metric": s.rung_metric,
    }
    if s.method == "halving":
        return halving.HalvingScheduler(**rungs, brackets=s.brackets, asynchronous=s.asynchronous)

    def build(sample: dict[str, Any]):
        return agents_lib.hparams_for(config_lib.space_values(config, sample), run)

    if s.method == "race":
        from cartq_jax.sweep import race

        space = {"space": config_lib.space_params(config), "build": build, "trials": s.trials} if config.space else {}
        return race.RaceScheduler(**rungs, **config_lib.race_settings(run, s), **space)
    from cartq_jax.sweep import pbt, samplers

    if s.method == "optuna":
        return samplers.OptunaScheduler(config, build, None if out is None else out / samplers.STUDY_FILE)
    return pbt.PBTScheduler(config, build)


def search_table(scheduler: Any, configs: list[dict[str, Any]], labels: list[str]) -> list[dict]:
    """One row per configuration: hyperparameters, then the scheduler's own
    columns (bracket, status, rung reached, agent-steps spent, the score at
    every rung)."""
    rows = []
    for c, (values, extra) in enumerate(zip(configs, scheduler.rows(), strict=True)):
        row = {"config": c, "label": labels[c]}
        row.update({k: _tables.cell(v) for k, v in values.items()})
        row.update(extra)
        rows.append(row)
    return rows


def _labels(config: SweepConfig, configs: list[dict[str, Any]]) -> list[str]:
    searched = ["bins" if k == "discretizer" else k for k in config.space]
    axes = list(dict.fromkeys([*config.varied, *searched])) or ["alpha"]
    if config.space:  # sampled numbers: 4 significant digits are enough to tell them apart
        configs = [_rounded(c) for c in configs]
    return [labels_lib.short_label(c, axes) for c in configs]


def _rounded(value: Any) -> Any:
    """``value`` with every float rounded to 4 significant digits (for labels)."""
    if isinstance(value, float):
        return float(f"{value:.4g}")
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    return value


def _write_csv(path: Path, rows: list[dict]) -> str:
    """Write ``rows`` (dicts with the same keys) as a CSV file; returns its text."""
    header = list(rows[0])
    text = _tables.csv_text(header, [[r[h] for h in header] for r in rows])
    _files.write_text(path, text)
    return text


def heldout_scores(final_means: np.ndarray, seed: int) -> dict[str, Any]:
    """IQM, mean and median of held-out final means with stratified bootstrap CIs."""
    out: dict[str, Any] = {"n": int(final_means.size)}
    for name, fn in (("iqm", stats.iqm), ("mean", np.mean), ("median", np.median)):
        low, high = stats.bootstrap_ci(final_means, fn, rng=np.random.default_rng(seed))
        out[name], out[f"{name}_ci"] = float(fn(final_means)), [low, high]
    return out


def retrain_incumbents(
    config, configs, incumbents, checkpoint_dir: Path, *, workers, budget_bytes
) -> tuple[dict[int, dict], int]:
    """Held-out scores of ``incumbents`` (indices into ``configs``), retrained
    in one streamed run (checkpointed in ``checkpoint_dir``, no other files);
    and the agent-steps it took."""
    if not incumbents:
        return {}, 0
    held = [heldout_config(config, configs[c]) for c in incumbents]
    run = held[0].run
    agents = [hp for h in held for _, hps in [agents_lib.build_agents(h, budget_bytes)] for hp in hps]
    train, evaluation = agents_lib.key_data(run.seed, 1, run.seeds, run.first_seed)
    keys = (np.tile(train, (len(held), 1)), np.tile(evaluation, (len(held), 1)))
    results, timings, _ = train_agents(
        agents,
        keys,
        folder_lib.settings(run, evaluate=False),
        checkpoint_dir,
        window=run.window,
        memory_budget_bytes=budget_bytes,
        resume=has_checkpoint(checkpoint_dir),
        workers=workers,
    )
    scores = {}
    for i, c in enumerate(incumbents):
        scores[c] = heldout_scores(results.final_mean[i * run.seeds : (i + 1) * run.seeds].astype(float), run.seed)
    return scores, timings.agent_steps


def _stream_search(prepared, scheduler, *, workers: int, slots, on_progress):
    """Train ``prepared``'s search under ``scheduler``; the stream's outcome."""
    config, run = prepared.config, prepared.config.run
    if config.search.method in GRID_METHODS and not config.space:
        table = stack(prepared.agents)
        shapes = classes.plan(table, window=run.window)  # every configuration in its own shape class
        count = len(prepared.configs)
    else:
        probes = agents_lib.validate_space(config, prepared.budget_bytes)
        # One program holds every sample of the space: trials are made up as the search goes.
        shapes = Shapes.for_batch(stack([*prepared.agents[:1], *probes]), window=run.window)
        count = config.search.trials
        # Rows are filled in as the scheduler makes up its configurations.
        table = stack([prepared.agents[0]] * (count * run.seeds))
    settings = folder_lib.settings(run, evaluate=False)
    pool = make_pool(shapes, count * run.seeds, settings, prepared.budget_bytes, workers, slots)
    keys = agents_lib.key_data(run.seed, count, run.seeds, run.first_seed)
    report = None
    if on_progress is not None:
        total = count * run.seeds * run.max_episodes

        def report(p):
            on_progress(Overall(p.episodes, total, p.active, p.steps / max(p.train_s, 1e-9)))

    checkpoint = prepared.out / results_lib.CHECKPOINT_DIR
    outcome, _, _ = stream_agents(
        scheduler, table, keys, shapes, pool, checkpoint, resume=prepared.resume, on_progress=report, evaluate=False
    )
    return outcome


def run_search(
    prepared,
    *,
    workers: int,
    slots: int | None = None,
    on_progress: Callable[[Overall], None] | None = None,
    log: Callable[[str], None] | None = None,
) -> results_lib.SearchResults | None:
    """Search ``prepared``'s grid or space (its ``[search]``), retrain the
    winner and the incumbents on held-out seeds and write every file (module
    docstring); returns the folder read back (None off process 0)."""
    started = time.perf_counter()
    config, method = prepared.config, prepared.config.search.method
    scheduler = make_scheduler(config, None if method != "optuna" else prepared.out)
    outcome = _stream_search(prepared, scheduler, workers=workers, slots=slots, on_progress=on_progress)
    if method == "optuna" and distributed.is_coordinator():
        scheduler.write_study()  # in the background, while the held-out retraining runs
    search_s = time.perf_counter() - started
    if not distributed.is_coordinator():
        return None
    timings = {"search_compile": outcome.compile_s, "search_train": outcome.train_s, "search": search_s}
    agent_steps = int(sum(s.step for s in scheduler.last.values()))
    if method in ("pbt", "race"):
        timings.update(scheduler.overhead_s)
    if method == "pbt":
        _finish_pbt(prepared, scheduler, outcome, agent_steps, timings, workers=workers, log=log, started=started)
        return results_lib.open_search(prepared.out)
    configs = prepared.configs
    if config.space:  # optuna, or a race over the space
        configs = [config_lib.space_values(config, sample) for sample in scheduler.samples()]
    labels = _labels(config, configs)
    searched = Searched(
        configs=configs,
        labels=labels,
        winner=scheduler.winner(),
        history=scheduler.history,
        rungs=scheduler.ladder,
        agent_steps=agent_steps,
        timings=timings,
        started=started,
        table=search_table(scheduler, configs, labels),
        stages=getattr(scheduler, "stages", None),
        settle=None if method != "optuna" else lambda: (scheduler.write_study(wait=True), scheduler.overhead_s)[1],
    )
    _finish(prepared, searched, workers=workers, log=log)
    return results_lib.open_search(prepared.out)


def replay_schedule(config: SweepConfig, schedule, checkpoint_dir: Path, *, workers: int, budget_bytes: int):
    """A PBT schedule (``(first episode, sample)`` per segment) replayed from
    scratch on the held-out seeds; the stream's outcome and the agents' final means."""
    from cartq_jax.sweep import pbt

    run = heldout_run(config)
    segments = [
        (episode, agents_lib.hparams_for(config_lib.space_values(config, sample), run)) for episode, sample in schedule
    ]
    table = stack([segments[0][1]] * run.seeds)
    shapes = Shapes.for_batch(stack([hp for _, hp in segments]), window=run.window)
    settings = folder_lib.settings(run, evaluate=False)
    pool = make_pool(shapes, run.seeds, settings, budget_bytes, workers, None)
    keys = agents_lib.key_data(run.seed, 1, run.seeds, run.first_seed)
    outcome, _, _ = stream_agents(
        pbt.ScheduleReplay(segments, run.seeds, run.max_episodes),
        table,
        keys,
        shapes,
        pool,
        checkpoint_dir,
        resume=has_checkpoint(checkpoint_dir),
        evaluate=False,
    )
    finals = np.asarray([outcome.finished[a].final_mean for a in range(run.seeds)], float)
    return outcome, finals


ANYTIME_COLUMNS = ("agent_steps", "iqm", "ci_low", "ci_high")
"""The numbers of each ``anytime.csv`` row (besides the configuration and its label)."""


@dataclasses.dataclass(frozen=True)
class Searched:
    """What a search (or a grid with held-out seeds) found, for its ending.

    Attributes:
        configs, labels: Every configuration it tried and its short label.
        winner: The winning configuration (an index into ``configs``).
        history: The incumbents as each took the lead: ``config``, ``episodes``,
            ``score`` and the ``agent_steps`` spent by then.
        rungs: The episode budgets it scored at.
        agent_steps: Agent-steps the search spent.
        timings: Seconds of its parts so far.
        started: ``time.perf_counter()`` when the run started.
        table: ``search.csv``'s rows; None for a grid, which has its own files.
        stages: A race's stages (seeds, episodes, configurations alive and
            eliminated, the incumbent, agent-steps by then); None otherwise.
        settle: Called before ``metadata.json`` is written (e.g. to wait for
            ``study.db``); returns more timings.
        metadata: The grid's ``metadata.json``, to which the search's keys are
            added; None: a search, whose metadata starts here.
    """

    configs: list[dict[str, Any]]
    labels: list[str]
    winner: int
    history: list[dict[str, Any]]
    rungs: list[int]
    agent_steps: int
    timings: dict[str, float]
    started: float
    table: list[dict[str, Any]] | None = None
    stages: list[dict[str, Any]] | None = None
    settle: Callable[[], dict[str, float]] | None = None
    metadata: dict[str, Any] | None = None


def _anytime_row(config: int, label: str, agent_steps: int, scores: dict[str, Any]) -> dict[str, Any]:
    low, high = scores["iqm_ci"]
    return {
        "config": config,
        "label": label,
        "agent_steps": agent_steps,
        "iqm": scores["iqm"],
        "ci_low": low,
        "ci_high": high,
    }


def _write_anytime(out: Path, method: str, anytime: list[dict[str, Any]]) -> None:
    """``anytime.csv`` and ``plots/anytime.png``."""
    from cartq_jax.sweep import search_report

    _write_csv(out / "anytime.csv", anytime)
    curve = {"label": method, **{k: [a[k] for a in anytime] for k in ANYTIME_COLUMNS}}
    search_report.plot_anytime(out / "plots" / "anytime.png", [curve])


def _write_metadata(prepared, base: dict | None, configs: int, steps: tuple[int, int], ending: dict, workers: int):
    """``metadata.json``: ``base`` (a grid's) or a search's own, with the
    search's keys (``steps``: agent-steps of the search and of the held-out
    retraining; ``ending``: winner, scores, timings, wall seconds)."""
    import jax

    from cartq_jax.engine.batches import Timings

    config, timings, wall_s = prepared.config, ending["timings"], ending["wall_s"]
    meta = dict(base or {})
    if not meta:
        done = Timings(
            compile_s=timings.get("search_compile", 0.0),
            train_s=timings.get("search_train", 0.0),
            agent_steps=sum(steps),
            resumed=prepared.resume,
        )
        meta = results_lib.metadata(config.run, done, jax.devices(), configs, {})
        meta.update(wall_s=round(wall_s, 3), workers=workers)
    meta.update(
        {
            "search": dataclasses.asdict(config.search),
            "agent_steps_search": steps[0],
            "agent_steps_heldout": steps[1],
            "winner": ending["winner"],
            "heldout": ending["scores"],
            "search_timings_s": {k: round(v, 3) for k, v in timings.items()},
            "search_wall_s": round(wall_s, 3),
        }
    )
    _files.write_json(prepared.out / "metadata.json", meta)


def _finish_pbt(prepared, scheduler, outcome, agent_steps: int, timings, *, workers, log, started) -> None:
    """PBT's ending: the winner's schedule replayed on held-out seeds, and
    ``lineage.csv``, ``schedule.csv``, ``search.csv``, ``results.nc``,
    ``heldout.csv``, ``anytime.csv``, ``plots/anytime.png``, ``report.md``,
    ``metadata.json``."""
    config, out, run = prepared.config, prepared.out, prepared.config.run
    winner = scheduler.winner()
    schedule = scheduler.schedule(winner)
    if log:
        log(f"winner: member {winner}; replaying its schedule on {heldout_run(config).seeds} held-out seeds")
    t0 = time.perf_counter()
    checkpoint = out / results_lib.CHECKPOINT_DIR / "heldout"
    held, finals = replay_schedule(config, schedule, checkpoint, workers=workers, budget_bytes=prepared.budget_bytes)
    timings = {**timings, "heldout": time.perf_counter() - t0}
    scores = heldout_scores(finals, run.seed)
    heldout_steps = int(sum(f.step for f in held.finished.values()))
    _write_pbt_tables(out, config, scheduler, schedule, held, finals)
    _write_pbt_dataset(out / "results.nc", config, scheduler, outcome, finals)
    _write_anytime(out, "pbt", [_anytime_row(winner, f"member {winner}", agent_steps, scores)])
    wall_s = time.perf_counter() - started
    report = _pbt_report(config, scheduler, winner, schedule, scores, agent_steps, heldout_steps)
    _files.write_text(out / "report.md", report)
    ending = {"winner": winner, "scores": scores, "timings": timings, "wall_s": wall_s}
    _write_metadata(prepared, None, scheduler.members, (agent_steps, heldout_steps), ending, workers)
    shutil.rmtree(out / results_lib.CHECKPOINT_DIR, ignore_errors=True)


def _write_pbt_tables(out: Path, config: SweepConfig, scheduler, schedule, held, finals: np.ndarray) -> None:
    """``lineage.csv``, ``schedule.csv``, ``search.csv`` (one row per member) and ``heldout.csv``."""
    encoding = scheduler.encoding
    _write_csv(out / "lineage.csv", scheduler.lineage)
    _write_csv(out / "schedule.csv", [{"first_episode": e, **encoding.text(sample)} for e, sample in schedule])
    final_scores = scheduler.scores[-1]
    members = [
        {
            "member": m,
            "score": final_scores[m],
            "agent_steps": int(sum(scheduler.last[a].step for a in scheduler.agents(m))),
            **encoding.text(encoding.sample(scheduler.values[m])),
        }
        for m in range(scheduler.members)
    ]
    _write_csv(out / "search.csv", members)
    first = heldout_run(config).first_seed
    rows = [
        {"seed": first + i, "final_mean": float(f), "episodes": held.finished[i].episode} for i, f in enumerate(finals)
    ]
    _write_csv(out / "heldout.csv", rows)


def _write_pbt_dataset(path: Path, config: SweepConfig, scheduler, outcome, finals: np.ndarray) -> None:
    """``results.nc``: the lineage and scores per generation and member, every
    member's training records, and the held-out final means."""
    import xarray as xr

    from cartq_jax.sweep import pbt as pbt_lib

    generations, seeds = len(scheduler.scores), config.run.seeds
    lineage = {(r["generation"], r["member"]): r for r in scheduler.lineage}
    grid = (generations, scheduler.members)

    def field(name, dtype):
        return np.asarray(
            [[lineage[(g, m)][name] for m in range(scheduler.members)] for g in range(generations)], dtype
        )

    trace = np.asarray(scheduler.trace, np.float64)  # (generations, members, D)

    def column(d: int, name: str):
        """Column ``d`` of the trace: numbers as they are, choices as their labels."""
        if scheduler.encoding.dims.kind[d] in (pbt_lib.ORDINAL, pbt_lib.FIXED):
            return field(name, object).astype(str)
        return trace[..., d]

    records = np.stack([outcome.finished[a].records for a in range(scheduler.members * seeds)])
    records = records.reshape(scheduler.members, seeds, *records.shape[1:])
    per_member = ("generation", "member")
    dataset = xr.Dataset(
        {
            "parent": (per_member, field("parent", np.int32)),
            "exploited": (per_member, field("exploited", bool)),
            "first_episode": (("generation",), field("first_episode", np.int64)[:, 0]),
            "score": (per_member, np.asarray(scheduler.scores, float).reshape(grid)),
            **{f"value_{k}": (per_member, column(d, k)) for d, (k, _) in enumerate(scheduler.encoding.columns)},
            "returns": (("member", "seed", "episode"), records[..., 0]),
            "lengths": (("member", "seed", "episode"), records[..., 1].astype(np.int32)),
            "heldout_final_mean": (("heldout_seed",), finals),
        },
        attrs={"winner": scheduler.winner(), "method": "pbt", "metric": config.search.metric},
    )
    with _files.atomic_path(path) as tmp:
        dataset.to_netcdf(tmp, engine="h5netcdf")


def _pbt_report(config, scheduler, winner, schedule, scores, agent_steps, heldout_steps) -> str:
    s = config.search
    lines = [
        f"# PBT on {config.source}",
        "",
        f"{scheduler.members} members x {config.run.seeds} tuning seeds, exploit/explore every {s.interval} episodes "
        f"(quantile {s.quantile:g}, resample probability {s.resample_probability:g}), metric {s.metric}.",
        "",
        f"Winner: member {winner}, with a training {s.metric} of {scheduler.scores[-1][winner]:.1f}.",
        "",
        f"Held-out ({scores['n']} seeds, its schedule replayed from scratch): IQM {scores['iqm']:.1f} "
        f"[{scores['iqm_ci'][0]:.1f}, {scores['iqm_ci'][1]:.1f}], mean {scores['mean']:.1f}, "
        f"median {scores['median']:.1f} (95% stratified bootstrap CIs).",
        "",
        f"Agent-steps: {agent_steps:,} in the search, {heldout_steps:,} in the held-out replay.",
        "",
        "## The winner's schedule",
        "",
    ]
    rows = [
        [episode, *(f"{v:.4g}" if isinstance(v, float) else v for v in scheduler.encoding.text(sample).values())]
        for episode, sample in schedule
    ]
    lines += _tables.markdown(["from episode", *(k for k, _ in scheduler.encoding.columns)], rows, "r")
    exploits = sum(r["exploited"] for r in scheduler.lineage)
    lines += ["", f"{exploits} exploit steps over {len(scheduler.scores) - 1} generations (`lineage.csv`)."]
    return "\n".join(lines) + "\n"


def finish_grid(prepared, results: results_lib.Results, *, workers: int, log=None) -> None:
    """A grid's held-out ending: its best configuration by final IQM retrained
    on held-out seeds, with the same files as a search."""
    best = results.best_config()
    steps = int(results.metadata["agent_steps"])
    score = float(results.configs.loc[best, "final_iqm"])
    run = prepared.config.run
    searched = Searched(
        configs=prepared.configs,
        labels=_labels(prepared.config, prepared.configs),
        winner=best,
        history=[{"config": best, "episodes": run.max_episodes, "score": score, "agent_steps": steps}],
        rungs=[run.max_episodes],
        agent_steps=steps,
        timings={"search": float(results.metadata["wall_s"])},
        started=time.perf_counter() - float(results.metadata["wall_s"]),
        metadata=results.metadata,
    )
    _finish(prepared, searched, workers=workers, log=log)


def _retrain_winner(prepared, searched: Searched, *, workers: int, log) -> tuple[results_lib.Results, dict, float]:
    """``best.toml`` and ``heldout/``: the winner retrained on held-out seeds;
    the folder, its scores and the seconds it took."""
    config, out, winner = prepared.config, prepared.out, searched.winner
    best = heldout_config(config, searched.configs[winner])
    header = f"# The winner of {config.source}, on held-out seeds\n"
    _files.write_text(out / "best.toml", header + config_lib.to_toml(best))
    if log:
        label = searched.labels[winner]
        log(f"winner: [{winner}] {label}; retraining on {best.run.seeds} held-out seeds -> {out / 'heldout'}")
    t0 = time.perf_counter()
    heldout = grid_lib.run_folder(best, out / "heldout", workers=workers)
    final = heldout.dataset["final_mean"].values.reshape(-1).astype(float)
    scores = heldout_scores(final, config.run.seed)
    scores["success_rate"] = float(heldout.configs.loc[0, "success_rate"])
    return heldout, scores, time.perf_counter() - t0


def _anytime(searched: Searched, scores: dict[int, dict]) -> list[dict[str, Any]]:
    """``anytime.csv``'s rows: each incumbent's held-out score at the
    agent-steps the search had spent when it took the lead."""
    history = searched.history
    rows = [
        _anytime_row(h["config"], searched.labels[h["config"]], h["agent_steps"], scores[h["config"]]) for h in history
    ]
    if rows:
        rows[-1]["agent_steps"] = max(rows[-1]["agent_steps"], searched.agent_steps)
    # Several leads taken in one round share its agent-steps: the last one stands.
    return [a for a, b in zip(rows, [*rows[1:], None], strict=True) if b is None or b["agent_steps"] > a["agent_steps"]]


def _finish(prepared, searched: Searched, *, workers: int, log: Callable[[str], None] | None) -> None:
    """Retrain the winner and the incumbents on held-out seeds and write the
    search's files (``search.csv`` and ``report.md`` only for a search)."""
    from cartq_jax.sweep import search_report

    config, out, winner = prepared.config, prepared.out, searched.winner
    search_text = None
    if searched.table is not None:
        search_text = _write_csv(out / "search.csv", searched.table)
    heldout, scores, heldout_s = _retrain_winner(prepared, searched, workers=workers, log=log)
    t0 = time.perf_counter()
    incumbents = list(dict.fromkeys(h["config"] for h in searched.history if h["config"] != winner))
    checkpoint = out / results_lib.CHECKPOINT_DIR / "incumbents"
    budget = prepared.budget_bytes
    others, other_steps = retrain_incumbents(
        config, searched.configs, incumbents, checkpoint, workers=workers, budget_bytes=budget
    )
    others[winner] = scores
    anytime = _anytime(searched, others)
    timings = {**searched.timings, "heldout": heldout_s, "incumbents": time.perf_counter() - t0}
    _write_anytime(out, config.search.method, anytime)
    steps = (searched.agent_steps, int(heldout.metadata["agent_steps"]) + other_steps)
    if searched.settle is not None:
        timings.update(searched.settle())
    wall_s = time.perf_counter() - searched.started
    if search_text is not None:
        info = _report_info(prepared, searched, search_text, scores, steps, timings, wall_s, anytime)
        search_report.write_report(out / "report.md", info)
    ending = {"winner": winner, "scores": scores, "timings": timings, "wall_s": wall_s}
    _write_metadata(prepared, searched.metadata, len(searched.configs), steps, ending, workers)
    shutil.rmtree(out / results_lib.CHECKPOINT_DIR, ignore_errors=True)


def _report_info(prepared, searched: Searched, search_text: str, scores, steps, timings, wall_s, anytime) -> dict:
    """What ``report.md`` says (:func:`cartq_jax.sweep.search_report.write_report`)."""
    import pandas as pd

    config, run = prepared.config, prepared.config.run
    best = heldout_run(config)
    winner = searched.winner
    score = searched.history[-1]["score"] if searched.history else np.nan
    return {
        "method": config.search.method,
        "settings": dataclasses.asdict(config.search),
        "rungs": searched.rungs,
        "configs": len(searched.configs),
        "seeds": run.seeds,
        "heldout_seeds": best.seeds,
        "first_heldout_seed": best.first_seed,
        "search": pd.read_csv(io.StringIO(search_text)),  # as a reader of search.csv sees it
        "winner": {"config": winner, "label": searched.labels[winner], "score": score},
        "heldout": scores,
        "agent_steps_search": steps[0],
        "agent_steps_heldout": steps[1],
        "grid_agent_steps": None,
        "wall_s": wall_s,
        "timings_s": timings,
        "anytime": anytime,
        "stages": searched.stages,
    }
