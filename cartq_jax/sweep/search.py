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
import json
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from cartq_jax import _files, stats
from cartq_jax._errors import InputError
from cartq_jax.engine import classes, distributed
from cartq_jax.engine.batches import Settings
from cartq_jax.engine.workers import Overall, make_pool, stream_agents, train_agents
from cartq_jax.hparams import Shapes, stack
from cartq_jax.sweep import agents as agents_lib
from cartq_jax.sweep import config as config_lib
from cartq_jax.sweep import halving
from cartq_jax.sweep import results as results_lib
from cartq_jax.sweep.config import SearchConfig, SweepConfig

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


def _settings(run) -> Settings:
    return Settings(
        chunk_steps=run.chunk_steps,
        checkpoint_seconds=run.checkpoint_seconds,
        eval_episodes=run.eval_episodes,
        keep_q_tables=run.save_q_tables,
    )


def make_source(config: SweepConfig, out: Path | None = None):
    """The search's scheduler for ``config``: a
    :class:`~cartq_jax.sweep.halving.HalvingSource`,
    :class:`~cartq_jax.sweep.samplers.OptunaSource` (its study written to
    ``out / study.db``, if ``out`` is given) or
    :class:`~cartq_jax.sweep.pbt.PBTSource`."""
    s, run = config.search, config.run
    if s.method == "halving":
        return halving.HalvingSource(
            num_configs=config.num_configs,
            seeds=run.seeds,
            max_episodes=run.max_episodes,
            min_episodes=s.min_episodes,
            reduction_factor=s.reduction_factor,
            brackets=s.brackets,
            asynchronous=s.asynchronous,
            metric=s.metric,
            seed=run.seed,
        )
    from cartq_jax.sweep import pbt, samplers

    def build(sample: dict[str, Any]):
        return agents_lib.hparams_for(config_lib.space_values(config, sample), run)

    if s.method == "optuna":
        return samplers.OptunaSource(config, build, None if out is None else out / samplers.STUDY_FILE)
    return pbt.PBTSource(config, build)


def check(config: SweepConfig) -> None:
    """Raise :class:`~cartq_jax._errors.InputError` for a search that cannot
    run on this grid (before anything is written)."""
    s = config.search
    if s.method == "halving":
        try:
            halving.check(config.num_configs, s.min_episodes, s.reduction_factor, config.run.max_episodes, s.brackets)
        except InputError as exc:
            raise InputError(f"{config.source}: {exc}") from None


def search_table(source: Any, configs: list[dict[str, Any]], labels: list[str]) -> list[dict]:
    """One row per configuration: hyperparameters, then the source's own
    columns (bracket, status, rung reached, agent-steps spent, the score at
    every rung)."""
    rows = []
    for c, (values, extra) in enumerate(zip(configs, source.rows(), strict=True)):
        row = {"config": c, "label": labels[c]}
        row.update({k: results_lib._fmt(v) for k, v in values.items()})
        row.update(extra)
        rows.append(row)
    return rows


def _labels(config: SweepConfig, configs: list[dict[str, Any]]) -> list[str]:
    from cartq_jax.sweep import plots

    searched = ["bins" if k == "discretizer" else k for k in config.space]
    axes = list(dict.fromkeys([*config.varied, *searched])) or ["alpha"]
    if config.space:  # sampled numbers: 4 significant digits are enough to tell them apart
        configs = [_rounded(c) for c in configs]
    return [plots.short_label(c, axes) for c in configs]


def _rounded(value: Any) -> Any:
    """``value`` with every float rounded to 4 significant digits (for labels)."""
    if isinstance(value, float):
        return float(f"{value:.4g}")
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    return value


def _write_csv(path: Path, rows: list[dict]) -> None:
    header = list(rows[0])
    _files.write_text(path, results_lib._csv_text(header, [[r[h] for h in header] for r in rows]))


def heldout_scores(final_means: np.ndarray, seed: int) -> dict[str, Any]:
    """IQM, mean and median of held-out final means with stratified bootstrap CIs."""
    out: dict[str, Any] = {"n": int(final_means.size)}
    for name, fn in (("iqm", stats.iqm), ("mean", np.mean), ("median", np.median)):
        low, high = stats.bootstrap_ci(final_means, fn, rng=np.random.default_rng(seed))
        out[name], out[f"{name}_ci"] = float(fn(final_means)), [low, high]
    return out


def _run_folder(config: SweepConfig, out: Path, *, workers, on_progress, log):
    """Run (or resume, or read back) a plain sweep in ``out``."""
    from cartq_jax.sweep import run as run_lib

    resume = (out / "config.toml").exists()
    return run_lib.run_sweep(config, out, resume=resume, workers=workers, on_progress=on_progress, log=log)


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
        dataclasses.replace(_settings(run), eval_episodes=0),
        checkpoint_dir,
        window=run.window,
        memory_budget_bytes=budget_bytes,
        resume=(checkpoint_dir / "stream.npz").exists(),
        workers=workers,
    )
    scores = {}
    for i, c in enumerate(incumbents):
        scores[c] = heldout_scores(results.final_mean[i * run.seeds : (i + 1) * run.seeds].astype(float), run.seed)
    return scores, timings.agent_steps


def run_search(
    prepared,
    *,
    workers: int,
    slots: int | None = None,
    on_progress: Callable[[Overall], None] | None = None,
    log: Callable[[str], None] | None = None,
) -> results_lib.Results | None:
    """Search ``prepared``'s grid or space (its ``[search]``), retrain the
    winner and the incumbents on held-out seeds and write every file (module
    docstring); returns the held-out folder read back (None off process 0)."""
    started = time.perf_counter()
    config, out, run = prepared.config, prepared.out, prepared.config.run
    method = config.search.method
    if method == "halving":
        source = make_source(config)
        table = stack(prepared.agents)
        shapes = classes.plan(table, window=run.window)  # every configuration in its own shape class
        count = len(prepared.configs)
    else:
        source = make_source(config, out)
        probes = agents_lib.validate_space(config, prepared.budget_bytes)
        # One program holds every sample of the space: trials are made up as the search goes.
        shapes = Shapes.for_batch(stack([*prepared.agents[:1], *probes]), window=run.window)
        count = config.search.trials
        # Rows are filled in as the source makes up its configurations.
        table = stack([prepared.agents[0]] * (count * run.seeds))
    settings = dataclasses.replace(_settings(run), eval_episodes=0)
    pool = make_pool(shapes, count * run.seeds, settings, prepared.budget_bytes, workers, slots)
    keys = agents_lib.key_data(run.seed, count, run.seeds, run.first_seed)
    report = None
    if on_progress is not None:
        total = count * run.seeds * run.max_episodes

        def report(p):
            on_progress(Overall(p.episodes, total, p.active, p.steps / max(p.train_s, 1e-9)))

    outcome, _, _ = stream_agents(
        source,
        table,
        keys,
        shapes,
        pool,
        out / results_lib.CHECKPOINT_DIR,
        resume=prepared.resume,
        on_progress=report,
        evaluate=False,
    )
    if method == "optuna" and distributed.is_coordinator():
        source.write_study()  # in the background, while the held-out retraining runs
    search_s = time.perf_counter() - started
    if not distributed.is_coordinator():
        return None
    timings = {"search_compile": outcome.compile_s, "search_train": outcome.train_s, "search": search_s}
    agent_steps = int(sum(s.step for s in source.last.values()))
    if method == "pbt":
        timings.update(source.overhead_s)
        return _finish_pbt(prepared, source, outcome, agent_steps, timings, workers=workers, log=log, started=started)
    if method == "optuna":
        configs = [config_lib.space_values(config, sample) for sample in source.samples()]
    else:
        configs = prepared.configs
    return _finish(
        prepared,
        configs=configs,
        source=source,
        winner=source.winner(),
        history=source.history,
        rows=lambda labels: search_table(source, configs, labels),
        agent_steps_search=agent_steps,
        timings=timings,
        workers=workers,
        log=log,
        started=started,
        settle=None if method != "optuna" else lambda: (source.write_study(wait=True), source.overhead_s)[1],
    )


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
    settings = dataclasses.replace(_settings(run), eval_episodes=0)
    pool = make_pool(shapes, run.seeds, settings, budget_bytes, workers, None)
    keys = agents_lib.key_data(run.seed, 1, run.seeds, run.first_seed)
    outcome, _, _ = stream_agents(
        pbt.ScheduleSource(segments, run.seeds, run.max_episodes),
        table,
        keys,
        shapes,
        pool,
        checkpoint_dir,
        resume=(checkpoint_dir / "stream.npz").exists(),
        evaluate=False,
    )
    finals = np.asarray([outcome.finished[a].final_mean for a in range(run.seeds)], float)
    return outcome, finals


def _search_metadata(config, agent_steps_search, agent_steps_heldout, winner, scores, timings, wall_s) -> dict:
    """What every search adds to ``metadata.json``."""
    return {
        "search": dataclasses.asdict(config.search),
        "agent_steps_search": agent_steps_search,
        "agent_steps_heldout": agent_steps_heldout,
        "winner": winner,
        "heldout": scores,
        "search_timings_s": {k: round(v, 3) for k, v in timings.items()},
        "search_wall_s": round(wall_s, 3),
    }


def _finish_pbt(prepared, source, outcome, agent_steps: int, timings, *, workers, log, started):
    """PBT's ending: the winner's schedule replayed on held-out seeds, and
    ``lineage.csv``, ``schedule.csv``, ``search.csv``, ``results.nc``,
    ``heldout.csv``, ``anytime.csv``, ``plots/anytime.png``, ``report.md``,
    ``metadata.json``."""
    import jax
    import xarray as xr

    from cartq_jax.engine.batches import Timings
    from cartq_jax.sweep import pbt as pbt_lib
    from cartq_jax.sweep import search_report

    config, out, run = prepared.config, prepared.out, prepared.config.run
    winner = source.winner()
    schedule = source.schedule(winner)
    columns = [name for name, _ in source.encoding.columns]
    if log:
        log(f"winner: member {winner}; replaying its schedule on {heldout_run(config).seeds} held-out seeds")
    t0 = time.perf_counter()
    held, finals = replay_schedule(
        config,
        schedule,
        out / results_lib.CHECKPOINT_DIR / "heldout",
        workers=workers,
        budget_bytes=prepared.budget_bytes,
    )
    heldout_s = time.perf_counter() - t0
    scores = heldout_scores(finals, run.seed)
    heldout_steps = int(sum(f.step for f in held.finished.values()))
    _write_csv(out / "lineage.csv", [{k: results_lib._fmt(v) for k, v in r.items()} for r in source.lineage])
    _write_csv(
        out / "schedule.csv",
        [{"first_episode": e, **source.encoding.text(sample)} for e, sample in schedule],
    )
    final_scores = source.scores[-1]
    _write_csv(
        out / "search.csv",
        [
            {
                "member": m,
                "score": final_scores[m],
                "agent_steps": int(sum(source.last[a].step for a in source.agents(m))),
                **source.encoding.text(source.encoding.sample(source.values[m])),
            }
            for m in range(source.members)
        ],
    )
    _write_csv(
        out / "heldout.csv",
        [
            {"seed": heldout_run(config).first_seed + i, "final_mean": float(f), "episodes": held.finished[i].episode}
            for i, f in enumerate(finals)
        ],
    )
    generations = len(source.scores)
    lineage = {(r["generation"], r["member"]): r for r in source.lineage}
    grid = (generations, source.members)

    def field(name, dtype):
        return np.asarray([[lineage[(g, m)][name] for m in range(source.members)] for g in range(generations)], dtype)

    trace = np.asarray(source.trace, np.float64)  # (generations, members, D)

    def column(d: int, name: str):
        """Column ``d`` of the trace: numbers as they are, choices as their labels."""
        if source.encoding.dims.kind[d] in (pbt_lib.ORDINAL, pbt_lib.FIXED):
            return field(name, object).astype(str)
        return trace[..., d]

    records = np.stack([outcome.finished[a].records for a in range(source.members * run.seeds)])
    records = records.reshape(source.members, run.seeds, *records.shape[1:])
    dataset = xr.Dataset(
        {
            "parent": (("generation", "member"), field("parent", np.int32)),
            "exploited": (("generation", "member"), field("exploited", bool)),
            "first_episode": (("generation",), field("first_episode", np.int64)[:, 0]),
            "score": (("generation", "member"), np.asarray(source.scores, float).reshape(grid)),
            **{f"value_{k}": (("generation", "member"), column(d, k)) for d, k in enumerate(columns)},
            "returns": (("member", "seed", "episode"), records[..., 0]),
            "lengths": (("member", "seed", "episode"), records[..., 1].astype(np.int32)),
            "heldout_final_mean": (("heldout_seed",), finals),
        },
        attrs={"winner": winner, "method": "pbt", "metric": config.search.metric},
    )
    with _files.atomic_path(out / "results.nc") as tmp:
        dataset.to_netcdf(tmp, engine="h5netcdf")
    anytime = [
        {
            "config": winner,
            "label": f"member {winner}",
            "agent_steps": agent_steps,
            "iqm": scores["iqm"],
            "ci_low": scores["iqm_ci"][0],
            "ci_high": scores["iqm_ci"][1],
        }
    ]
    _write_csv(out / "anytime.csv", anytime)
    search_report.plot_anytime(
        out / "plots" / "anytime.png",
        [{"label": "pbt", **{k: [a[k] for a in anytime] for k in ("agent_steps", "iqm", "ci_low", "ci_high")}}],
    )
    wall_s = time.perf_counter() - started
    timings = {**timings, "heldout": heldout_s}
    _files.write_text(
        out / "report.md", _pbt_report(config, source, winner, schedule, scores, agent_steps, heldout_steps)
    )
    done = Timings(
        compile_s=timings.get("search_compile", 0.0),
        train_s=timings.get("search_train", 0.0),
        agent_steps=agent_steps + heldout_steps,
        resumed=prepared.resume,
    )
    meta = results_lib.metadata(run, done, jax.devices(), source.members, {})
    meta.update(wall_s=round(wall_s, 3), workers=workers)
    meta.update(_search_metadata(config, agent_steps, heldout_steps, winner, scores, timings, wall_s))
    _files.write_json(out / "metadata.json", meta)
    shutil.rmtree(out / results_lib.CHECKPOINT_DIR, ignore_errors=True)
    return None


def _pbt_report(config, source, winner, schedule, scores, agent_steps, heldout_steps) -> str:
    s = config.search
    lines = [
        f"# PBT on {config.source}",
        "",
        f"{source.members} members x {config.run.seeds} tuning seeds, exploit/explore every {s.interval} episodes "
        f"(quantile {s.quantile:g}, resample probability {s.resample_probability:g}), metric {s.metric}.",
        "",
        f"Winner: member {winner}, with a training {s.metric} of {source.scores[-1][winner]:.1f}.",
        "",
        f"Held-out ({scores['n']} seeds, its schedule replayed from scratch): IQM {scores['iqm']:.1f} "
        f"[{scores['iqm_ci'][0]:.1f}, {scores['iqm_ci'][1]:.1f}], mean {scores['mean']:.1f}, "
        f"median {scores['median']:.1f} (95% stratified bootstrap CIs).",
        "",
        f"Agent-steps: {agent_steps:,} in the search, {heldout_steps:,} in the held-out replay.",
        "",
        "## The winner's schedule",
        "",
        "| from episode | " + " | ".join(k for k, _ in source.encoding.columns) + " |",
        "|---:|" + "---|" * len(source.encoding.columns),
    ]
    for episode, sample in schedule:
        cells = [f"{v:.4g}" if isinstance(v, float) else str(v) for v in source.encoding.text(sample).values()]
        lines.append(f"| {episode} | " + " | ".join(cells) + " |")
    exploits = sum(r["exploited"] for r in source.lineage)
    lines += ["", f"{exploits} exploit steps over {len(source.scores) - 1} generations (`lineage.csv`)."]
    return "\n".join(lines) + "\n"


def finish_grid(prepared, results: results_lib.Results, *, workers: int, log=None) -> results_lib.Results:
    """A grid's held-out ending: its best configuration by final IQM retrained
    on held-out seeds, with the same files as a search."""
    best = results.best_config()
    steps = int(results.metadata["agent_steps"])
    score = float(results.configs.loc[best, "final_iqm"])
    history = [{"config": best, "episodes": prepared.config.run.max_episodes, "score": score, "agent_steps": steps}]
    return _finish(
        prepared,
        configs=prepared.configs,
        source=None,
        winner=best,
        history=history,
        rows=None,
        agent_steps_search=steps,
        timings={"search": float(results.metadata["wall_s"])},
        workers=workers,
        log=log,
        started=time.perf_counter() - float(results.metadata["wall_s"]),
    )


def _finish(
    prepared,
    *,
    configs: list[dict[str, Any]],
    source: Any,
    winner: int,
    history: list[dict[str, Any]],
    rows: Callable[[list[str]], list[dict]] | None,
    agent_steps_search: int,
    timings: dict[str, float],
    workers: int,
    log: Callable[[str], None] | None,
    started: float,
    settle: Callable[[], dict[str, float]] | None = None,
) -> results_lib.Results:
    """Retrain the winner and the incumbents on held-out seeds and write the
    search's files (``rows``: the ``search.csv`` rows from the labels; None
    for a grid, which has its own files; ``settle``: called before the
    metadata is written, e.g. to wait for ``study.db``, and returns more
    timings)."""
    from cartq_jax.sweep import search_report

    config, out, run = prepared.config, prepared.out, prepared.config.run
    labels = _labels(config, configs)
    if rows is not None:
        _write_csv(out / "search.csv", rows(labels))
    best = heldout_config(config, configs[winner])
    header = f"# The winner of {config.source}, on held-out seeds\n"
    _files.write_text(out / "best.toml", header + config_lib.to_toml(best))
    if log:
        log(f"winner: [{winner}] {labels[winner]}; retraining on {best.run.seeds} held-out seeds -> {out / 'heldout'}")
    t0 = time.perf_counter()
    heldout = _run_folder(best, out / "heldout", workers=workers, on_progress=None, log=None)
    heldout_s = time.perf_counter() - t0
    final = heldout.dataset["final_mean"].values.reshape(-1).astype(float)
    scores = heldout_scores(final, run.seed)
    scores["success_rate"] = float(heldout.configs.loc[0, "success_rate"])
    incumbents = list(dict.fromkeys(h["config"] for h in history if h["config"] != winner))
    t0 = time.perf_counter()
    others, other_steps = retrain_incumbents(
        config,
        configs,
        incumbents,
        out / results_lib.CHECKPOINT_DIR / "incumbents",
        workers=workers,
        budget_bytes=prepared.budget_bytes,
    )
    others[winner] = scores
    anytime = [
        {
            "config": h["config"],
            "label": labels[h["config"]],
            "agent_steps": h["agent_steps"],
            "iqm": others[h["config"]]["iqm"],
            "ci_low": others[h["config"]]["iqm_ci"][0],
            "ci_high": others[h["config"]]["iqm_ci"][1],
        }
        for h in history
    ]
    if anytime:
        anytime[-1]["agent_steps"] = max(anytime[-1]["agent_steps"], agent_steps_search)
    # Several leads taken in one round share its agent-steps: the last one stands.
    anytime = [
        a
        for a, b in zip(anytime, [*anytime[1:], None], strict=True)
        if b is None or b["agent_steps"] > a["agent_steps"]
    ]
    incumbents_s = time.perf_counter() - t0
    _write_csv(out / "anytime.csv", anytime)
    agent_steps_heldout = int(heldout.metadata["agent_steps"]) + other_steps
    search_report.plot_anytime(
        out / "plots" / "anytime.png",
        [
            {
                "label": config.search.method,
                **{k: [a[k] for a in anytime] for k in ("agent_steps", "iqm", "ci_low", "ci_high")},
            }
        ],
    )
    timings = {**timings, "heldout": heldout_s, "incumbents": incumbents_s}
    if settle is not None:
        timings.update(settle())
    wall_s = time.perf_counter() - started
    table = None
    if rows is not None:
        import pandas as pd

        table = pd.read_csv(out / "search.csv")
    info = {
        "method": config.search.method,
        "settings": dataclasses.asdict(config.search),
        "rungs": source.ladder if source is not None else [run.max_episodes],
        "configs": len(configs),
        "seeds": run.seeds,
        "heldout_seeds": best.run.seeds,
        "first_heldout_seed": best.run.first_seed,
        "search": table,
        "winner": {"config": winner, "label": labels[winner], "score": history[-1]["score"] if history else np.nan},
        "heldout": scores,
        "agent_steps_search": agent_steps_search,
        "agent_steps_heldout": agent_steps_heldout,
        "grid_agent_steps": None,
        "wall_s": wall_s,
        "timings_s": timings,
        "anytime": anytime,
    }
    if table is not None:
        search_report.write_report(out / "report.md", info)
    meta_path = out / "metadata.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    if not meta:  # a search: no grid run wrote it
        import jax

        from cartq_jax.engine.batches import Timings

        done = Timings(
            compile_s=timings.get("search_compile", 0.0),
            train_s=timings.get("search_train", 0.0),
            agent_steps=agent_steps_search + agent_steps_heldout,
            resumed=prepared.resume,
        )
        meta = results_lib.metadata(run, done, jax.devices(), len(configs), {})
        meta.update(wall_s=round(wall_s, 3), workers=workers)
    meta.update(_search_metadata(config, agent_steps_search, agent_steps_heldout, winner, scores, timings, wall_s))
    _files.write_json(meta_path, meta)
    shutil.rmtree(out / results_lib.CHECKPOINT_DIR, ignore_errors=True)
    return heldout
