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
from cartq_jax.engine import distributed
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


def single(config: SweepConfig, c: int) -> SweepConfig:
    """Configuration ``c`` of ``config``'s grid as a grid of one."""
    axes = list(config.grid)
    index = np.unravel_index(c, [len(config.grid[a]) for a in axes])
    grid = {a: (config.grid[a][int(i)],) for a, i in zip(axes, index, strict=True)}
    return dataclasses.replace(config, grid=grid, varied=())


def heldout_config(config: SweepConfig, c: int) -> SweepConfig:
    """Configuration ``c`` retrained on the held-out seeds, which start right
    after the tuning seeds (so the two never overlap), as a plain grid."""
    run = dataclasses.replace(
        config.run,
        seeds=config_lib.heldout_count(config.search),
        first_seed=config.run.first_seed + config.run.seeds,
        save_q_tables=False,
    )
    return dataclasses.replace(single(config, c), run=run, search=SearchConfig(), source=config.source)


def _settings(run) -> Settings:
    return Settings(
        chunk_steps=run.chunk_steps,
        checkpoint_seconds=run.checkpoint_seconds,
        eval_episodes=run.eval_episodes,
        keep_q_tables=run.save_q_tables,
    )


def make_source(config: SweepConfig) -> halving.HalvingSource:
    """The search's scheduler for ``config``."""
    s, run = config.search, config.run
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


def check(config: SweepConfig) -> None:
    """Raise :class:`~cartq_jax._errors.InputError` for a search that cannot
    run on this grid (before anything is written)."""
    s = config.search
    if s.method == "halving":
        try:
            halving.check(config.num_configs, s.min_episodes, s.reduction_factor, config.run.max_episodes, s.brackets)
        except InputError as exc:
            raise InputError(f"{config.source}: {exc}") from None


def search_table(source: halving.HalvingSource, configs: list[dict[str, Any]], labels: list[str]) -> list[dict]:
    """One row per configuration: hyperparameters, bracket, status, rung
    reached, agent-steps spent and the score at every rung."""
    steps = np.zeros(len(configs), np.int64)
    for agent, stop in source.last.items():
        steps[agent // source.seeds] += stop.step
    rows = []
    for c, (values, state) in enumerate(zip(configs, source.configs, strict=True)):
        row = {"config": c, "label": labels[c]}
        row.update({k: results_lib._fmt(v) for k, v in values.items()})
        row.update(
            bracket=state.bracket,
            status=state.status,
            rung_reached=max(state.scores) if state.scores else 0,
            agent_steps=int(steps[c]),
        )
        row.update({f"score_at_{e}": state.scores.get(e, float("nan")) for e in source.ladder})
        rows.append(row)
    return rows


def _labels(config: SweepConfig, configs: list[dict[str, Any]]) -> list[str]:
    from cartq_jax.sweep import plots

    axes = list(config.varied) or ["alpha"]
    return [plots.short_label(c, axes) for c in configs]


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
    config, incumbents, checkpoint_dir: Path, *, workers, budget_bytes
) -> tuple[dict[int, dict], int]:
    """Held-out scores of ``incumbents`` (configurations), retrained in one
    streamed run (checkpointed in ``checkpoint_dir``, no other files); and the
    agent-steps it took."""
    if not incumbents:
        return {}, 0
    held = [heldout_config(config, c) for c in incumbents]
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
    """Search ``prepared``'s grid (its ``[search]``), retrain the winner and the
    incumbents on held-out seeds and write every file (module docstring);
    returns the held-out folder read back (None off process 0)."""
    started = time.perf_counter()
    config, out, run = prepared.config, prepared.out, prepared.config.run
    source = make_source(config)
    stacked = stack(prepared.agents)
    shapes = Shapes.for_batch(stacked, window=run.window)
    settings = dataclasses.replace(_settings(run), eval_episodes=0)
    pool = make_pool(shapes, len(prepared.agents), settings, prepared.budget_bytes, workers, slots)
    keys = agents_lib.key_data(run.seed, len(prepared.configs), run.seeds, run.first_seed)
    report = None
    if on_progress is not None:
        total = len(prepared.agents) * run.max_episodes

        def report(p):
            on_progress(Overall(p.episodes, total, p.active, p.steps / max(p.train_s, 1e-9)))

    outcome, _, _ = stream_agents(
        source,
        stacked,
        keys,
        shapes,
        pool,
        out / results_lib.CHECKPOINT_DIR,
        resume=prepared.resume,
        on_progress=report,
        evaluate=False,
    )
    search_s = time.perf_counter() - started
    if not distributed.is_coordinator():
        return None
    return _finish(
        prepared,
        source=source,
        winner=source.winner(),
        history=source.history,
        rows=lambda labels: search_table(source, prepared.configs, labels),
        agent_steps_search=int(sum(s.step for s in source.last.values())),
        timings={"search_compile": outcome.compile_s, "search_train": outcome.train_s, "search": search_s},
        workers=workers,
        log=log,
        started=started,
    )


def finish_grid(prepared, results: results_lib.Results, *, workers: int, log=None) -> results_lib.Results:
    """A grid's held-out ending: its best configuration by final IQM retrained
    on held-out seeds, with the same files as a search."""
    best = results.best_config()
    steps = int(results.metadata["agent_steps"])
    score = float(results.configs.loc[best, "final_iqm"])
    history = [{"config": best, "episodes": prepared.config.run.max_episodes, "score": score, "agent_steps": steps}]
    return _finish(
        prepared,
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
    source: halving.HalvingSource | None,
    winner: int,
    history: list[dict[str, Any]],
    rows: Callable[[list[str]], list[dict]] | None,
    agent_steps_search: int,
    timings: dict[str, float],
    workers: int,
    log: Callable[[str], None] | None,
    started: float,
) -> results_lib.Results:
    """Retrain the winner and the incumbents on held-out seeds and write the
    search's files (``rows``: the ``search.csv`` rows from the labels; None
    for a grid, which has its own files)."""
    from cartq_jax.sweep import search_report

    config, out, run = prepared.config, prepared.out, prepared.config.run
    labels = _labels(config, prepared.configs)
    if rows is not None:
        _write_csv(out / "search.csv", rows(labels))
    best = heldout_config(config, winner)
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
    wall_s = time.perf_counter() - started
    timings = {**timings, "heldout": heldout_s, "incumbents": incumbents_s}
    table = None
    if rows is not None:
        import pandas as pd

        table = pd.read_csv(out / "search.csv")
    info = {
        "method": config.search.method,
        "settings": dataclasses.asdict(config.search),
        "rungs": source.ladder if source is not None else [run.max_episodes],
        "configs": config.num_configs,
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
        meta = results_lib.metadata(run, done, jax.devices(), len(prepared.configs), {})
        meta.update(wall_s=round(wall_s, 3), workers=workers)
    meta.update(
        search=dataclasses.asdict(config.search),
        agent_steps_search=agent_steps_search,
        agent_steps_heldout=agent_steps_heldout,
        winner=winner,
        heldout=scores,
        search_timings_s={k: round(v, 3) for k, v in timings.items()},
        search_wall_s=round(wall_s, 3),
    )
    _files.write_json(meta_path, meta)
    shutil.rmtree(out / results_lib.CHECKPOINT_DIR, ignore_errors=True)
    return heldout
