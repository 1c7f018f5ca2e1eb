"""Train a grid: every configuration x seed streamed through the engine,
evaluated, and written to its results folder (``summary.csv``, ``stats.csv``,
``results.nc``, ``q_tables.npz``, ``metadata.json``, ``plots/``).

:func:`train_grid` is the stage after :func:`cartq_jax.sweep.folder.prepare`
for a grid; :func:`run_folder` runs a whole plain grid in a folder (a search's
held-out retraining).
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from cartq_jax import _files
from cartq_jax.engine import distributed
from cartq_jax.engine.batches import Timings
from cartq_jax.engine.workers import Overall, train_agents
from cartq_jax.hparams import Shapes
from cartq_jax.sweep import agents as agents_lib
from cartq_jax.sweep import folder as folder_lib
from cartq_jax.sweep import results as results_lib
from cartq_jax.sweep.config import SweepConfig
from cartq_jax.sweep.folder import Prepared
from cartq_jax.sweep.results import CHECKPOINT_DIR, Results


def train_grid(
    prepared: Prepared,
    *,
    workers: int,
    slots: int | None = None,
    on_progress: Callable[[Overall], None] | None = None,
    keep_checkpoint: bool = False,
) -> Results | None:
    """Train, evaluate and write every output file of a prepared grid; the
    results read back (None on processes other than 0 of a multi-process run).

    ``keep_checkpoint``: leave ``checkpoint/`` for a stage still to come (a
    held-out ending), so the folder reads as unfinished until it is done."""
    out, run = prepared.out, prepared.config.run
    started = time.perf_counter()
    per_config: list[dict[str, float]] = []

    def best_tables(trained) -> list[int]:
        """The best configuration's agents (all its seeds), whose tables are saved by default."""
        per_config[:] = results_lib.config_stats(prepared.configs, trained, run.seeds, seed=run.seed)
        best = best_config(per_config)
        return [] if best is None else list(range(best * run.seeds, (best + 1) * run.seeds))

    results, timings, shapes = train_agents(
        prepared.agents,
        agents_lib.key_data(run.seed, len(prepared.configs), run.seeds, run.first_seed),
        folder_lib.settings(run),
        out / CHECKPOINT_DIR,
        window=run.window,
        memory_budget_bytes=prepared.budget_bytes,
        resume=prepared.resume,
        workers=workers,
        slots=slots,
        on_progress=on_progress,
        while_evaluating=lambda trained: results_lib.write_plots(
            out, prepared.configs, prepared.config.varied, trained, run
        ),
        tables_of=best_tables,
    )
    if results is None:
        return None
    _write_results(prepared, results, timings, shapes, workers, time.perf_counter() - started, per_config or None)
    if not keep_checkpoint:
        shutil.rmtree(out / CHECKPOINT_DIR, ignore_errors=True)
    return results_lib.open_results(out)


def run_folder(config: SweepConfig, out: Path, *, workers: int) -> Results | None:
    """Run a plain grid in ``out``: from scratch, from its checkpoint if it
    has one, or just read back if it is finished."""
    if distributed.agree(folder_lib.is_complete(out)):
        return results_lib.open_results(out) if distributed.is_coordinator() else None
    resume = (out / "config.toml").exists()
    search = config.search if resume else None  # resuming: the saved run's [search] and grid
    prepared = folder_lib.prepare(config, out, name=out.name, resume=resume, search=search)
    try:
        return train_grid(prepared, workers=workers)
    finally:
        folder_lib.release(prepared.out)


def best_config(per_config: list[dict[str, float]]) -> int | None:
    """The configuration with the largest finite ``final_iqm`` (the first on
    ties; :meth:`Results.best_config` of the folder); None if none has one."""
    values = np.asarray([row["final_iqm"] for row in per_config], dtype=np.float64)
    if not np.isfinite(values).any():
        return None
    return int(np.argmax(np.where(np.isfinite(values), values, -np.inf)))


def _write_results(
    prepared: Prepared,
    results,
    timings: Timings,
    shapes: Shapes,
    workers: int,
    wall_s: float,
    per_config: list[dict[str, float]] | None = None,
):
    import jax

    config, configs, out, run = prepared.config, prepared.configs, prepared.out, prepared.config.run
    if per_config is None:
        per_config = results_lib.config_stats(configs, results, run.seeds, seed=run.seed)
    saved = list(range(len(configs)))
    if not run.save_q_tables:  # the best configuration's, all its seeds
        saved = [] if results.q_table_agents is None or not len(results.q_table_agents) else [best_config(per_config)]
    results_lib.write_summary(out / "summary.csv", configs, results, run.seeds)
    results_lib.write_stats(out / "stats.csv", configs, per_config)
    meta = results_lib.metadata(
        run,
        timings,
        jax.devices(),
        len(configs),
        {
            "wall_s": round(wall_s, 3),
            "table_rows": shapes.num_states,
            "workers": workers,
            "processes": jax.process_count(),
            "devices_per_worker": jax.device_count() if workers == 1 else 1,
            # timings_s.compile is short when this cache held the programs.
            "compile_cache": os.environ.get("JAX_COMPILATION_CACHE_DIR") or jax.config.jax_compilation_cache_dir,
            "q_tables": "all" if run.save_q_tables else saved,
        },
    )
    results_lib.write_dataset(
        out / "results.nc", configs, results, run, {"master_seed": run.seed, "source": config.source}
    )
    if saved:
        results_lib.write_q_tables(out / "q_tables.npz", configs, results, run.seeds, saved)
    _files.write_json(out / "metadata.json", meta)
