"""Run a sweep from Python: :func:`run_sweep` trains every configuration x seed
of a grid, or runs its ``[search]``, writes its results folder and returns it
read back (:class:`~cartq_jax.sweep.results.Results`).

Every run is one pipeline: :func:`~cartq_jax.sweep.folder.prepare` (checks,
the folder), then :func:`train_prepared`, which trains a grid
(:mod:`cartq_jax.sweep.grid`) or a search (:mod:`cartq_jax.sweep.search`)
and writes its files. This module is the top of the sweep layer: nothing
below it imports it.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from cartq_jax.engine import distributed
from cartq_jax.engine.workers import Overall, keep_workers
from cartq_jax.sweep import config as config_lib
from cartq_jax.sweep import grid as grid_lib
from cartq_jax.sweep import results as results_lib
from cartq_jax.sweep import search as search_lib
from cartq_jax.sweep.config import SweepConfig
from cartq_jax.sweep.folder import (
    DEFAULT_MEMORY_BUDGET_MB,
    Prepared,
    _resolve_output,
    check_workers,
    default_out,
    default_workers,
    is_complete,
    prepare,
    release,
    searched_configs,
)
from cartq_jax.sweep.grid import best_config
from cartq_jax.sweep.results import Results, SearchResults

__all__ = [
    "DEFAULT_MEMORY_BUDGET_MB",
    "Prepared",
    "best_config",
    "check_workers",
    "default_out",
    "default_workers",
    "is_complete",
    "prepare",
    "release",
    "run_sweep",
    "searched_configs",
    "train_prepared",
]


def _announce(prepared: Prepared, workers: int, log: Callable[[str], None]) -> None:
    """One line: what trains where, into which folder."""
    import jax

    run = prepared.config.run
    if distributed.multi_process():
        layout = f"process {jax.process_index()} of {jax.process_count()}, {jax.device_count()} devices in all"
    else:
        layout = f"{workers} process(es) x {jax.device_count()} {jax.default_backend()} device(s)"
    configs, what = searched_configs(prepared.config), "configurations"
    if prepared.config.search.method in ("optuna", "pbt"):
        what = "trials" if prepared.config.search.method == "optuna" else "members"
    agents = f"{configs} {what} x {run.seeds} seeds = {configs * run.seeds} agents"
    log(f"cartq_jax sweep: {agents} in {layout} -> {prepared.out}")


def train_prepared(
    prepared: Prepared,
    *,
    workers: int | None = None,
    slots: int | None = None,
    on_progress: Callable[[Overall], None] | None = None,
    log: Callable[[str], None] | None = None,
) -> Results | SearchResults | None:
    """Train, evaluate and write every output file of a prepared sweep; the
    folder read back: a grid's :class:`Results` (with held-out seeds too), a
    search's :class:`SearchResults` (None on processes other than 0 of a
    multi-process run)."""
    check_workers(workers)
    workers = default_workers() if workers is None else workers
    if log:
        _announce(prepared, workers, log)
    try:
        with keep_workers():  # a search's and a held-out retraining's runs share the worker processes
            if prepared.config.search.method != "grid":
                return search_lib.run_search(prepared, workers=workers, slots=slots, on_progress=on_progress, log=log)
            heldout = config_lib.heldout_count(prepared.config.search) > 0
            results = grid_lib.train_grid(
                prepared, workers=workers, slots=slots, on_progress=on_progress, keep_checkpoint=heldout
            )
            if results is None or not heldout:
                return results
            search_lib.finish_grid(prepared, results, workers=workers, log=log)
            return results_lib.open_results(prepared.out)
    finally:
        release(prepared.out)


def run_sweep(
    config: SweepConfig | str | Path,
    out: str | Path | None = None,
    *,
    resume: bool = False,
    overwrite: bool = False,
    workers: int | None = None,
    slots: int | None = None,
    memory_budget_mb: float = DEFAULT_MEMORY_BUDGET_MB,
    on_progress: Callable[[Overall], None] | None = None,
    log: Callable[[str], None] | None = None,
) -> Results | SearchResults | None:
    """Train a sweep and write its results folder; one call from Python.

    Args:
        config: A :class:`~cartq_jax.sweep.config.SweepConfig` or the path of
            a TOML grid file.
        out: Results folder; default ``results/<grid name>-<UTC time>``.
        resume: Continue the run in ``out`` from its last checkpoint (its
            saved ``config.toml`` is used); a finished run is just read back.
            ``config``'s ``[search]`` and ``[run]`` must be the saved run's, but
            for ``checkpoint_seconds``, which the resumed run takes.
        overwrite: Replace the results already in ``out``.
        workers: Training processes, each pinned to one CPU core; default one
            per core on a CPU host, 1 elsewhere.
        slots: Slots per device (agents training at once); default
            :data:`~cartq_jax.engine.workers.DEFAULT_SLOTS_PER_DEVICE`.
        memory_budget_mb: Memory for one batch's training state, MiB.
        on_progress: Called after every chunk with the run's
            :class:`~cartq_jax.engine.workers.Overall` progress.
        log: Called with one-line messages (what runs where).

    Returns:
        The results folder read back: a grid's
        (:func:`~cartq_jax.sweep.results.open_results`, also when its best
        configuration was retrained on held-out seeds), or a search's, PBT's
        included (:func:`~cartq_jax.sweep.results.open_search`); None on
        processes other than 0 of a multi-process run.

    Raises:
        InputError: bad input (the config, the folder, the budget), before
            anything is written.
    """
    if not isinstance(config, SweepConfig):
        config = config_lib.load_config(config)
    name = Path(config.source).stem if config.source != "<string>" else "sweep"
    check_workers(workers)
    if resume and out is not None and distributed.agree(is_complete(Path(out))):
        if not distributed.is_coordinator():
            return None
        _resolve_output(config, Path(out), name, resume, overwrite, config.search, config.run)  # the same ones
        return results_lib.open_any(out)
    prepared = prepare(
        config,
        None if out is None else Path(out),
        name=name,
        resume=resume,
        overwrite=overwrite,
        memory_budget_mb=memory_budget_mb,
        search=config.search if resume else None,
        run=config.run if resume else None,
    )
    return train_prepared(prepared, workers=workers, slots=slots, on_progress=on_progress, log=log)
