"""Run a sweep from Python: :func:`run_sweep` trains every configuration x seed
of a grid and writes its results folder; it returns the folder read back
(:class:`~cartq_jax.sweep.results.Results`).

Only process 0 of a multi-process run (``jax.distributed``) reads and writes
the folder; it shares what it read (the resolved config on resume) with the
others, so they need no shared filesystem.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from cartq_jax import _files
from cartq_jax._errors import InputError
from cartq_jax.engine import classes, distributed
from cartq_jax.engine.batches import Settings, Timings
from cartq_jax.engine.workers import Overall, train_agents
from cartq_jax.hparams import HParams, Shapes, stack
from cartq_jax.sweep import agents as agents_lib
from cartq_jax.sweep import config as config_lib
from cartq_jax.sweep import results as results_lib
from cartq_jax.sweep.config import SearchConfig, SweepConfig
from cartq_jax.sweep.results import CHECKPOINT_DIR, RESULT_FILES, Results

DEFAULT_MEMORY_BUDGET_MB = 2048.0
"""Memory for one batch's training state, MiB, unless given."""


@dataclasses.dataclass(frozen=True)
class Prepared:
    """A checked sweep, ready to train.

    Attributes:
        out: Its results folder.
        config: The resolved config (the saved one when resuming).
        configs: Each configuration's hyperparameters, :func:`config.expand` order.
        agents: Per-agent hyperparameters, configuration-major.
        budget_bytes: Memory for one batch's training state.
        resume: Whether training continues from the folder's checkpoints.
    """

    out: Path
    config: SweepConfig
    configs: list[dict[str, Any]]
    agents: list[HParams]
    budget_bytes: int
    resume: bool = False


def default_out(name: str) -> Path:
    """``results/<name>-<UTC date-time>``."""
    return Path("results") / f"{name}-{datetime.datetime.now(datetime.UTC):%Y%m%d-%H%M%S}"


def _holds_results(out: Path) -> bool:
    return out.exists() and any((out / n).exists() for n in (*RESULT_FILES, CHECKPOINT_DIR))


def is_complete(out: Path) -> bool:
    """Whether a results folder holds a finished run."""
    return (out / "metadata.json").exists() and not (out / CHECKPOINT_DIR).exists()


def _resolve_output(
    config: SweepConfig,
    out: Path | None,
    name: str,
    resume: bool,
    overwrite: bool,
    search: SearchConfig | None = None,
):
    """The results folder and the config to run (the saved one when resuming); writes nothing.

    ``search``: the ``[search]`` the caller asked for (None: not given); resuming
    a run saved with another one is an error."""
    if resume:
        if out is None:
            raise InputError("resuming needs the results folder of the run to continue (--out DIR)")
        saved = out / "config.toml"
        if not saved.exists():
            raise InputError(f"{out}: nothing to resume (no config.toml)")
        saved_config = config_lib.load_config(saved)
        changes = "" if search is None else config_lib.search_changes(saved_config.search, search)
        if changes:
            raise InputError(
                f"{out}: --resume with a changed [search] ({changes}); "
                "resume with the saved settings or pass --overwrite"
            )
        if search is not None and not config.space and config_lib.expand(config) != config_lib.expand(saved_config):
            given, had = config.num_configs, saved_config.num_configs
            raise InputError(
                f"{out}: --resume with a changed grid ({given} configurations, the saved run has {had}; their shape "
                "classes and checkpoints differ); resume with the saved settings or pass --overwrite"
            )
        return out, saved_config
    out = out or default_out(name)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    if _holds_results(out) and not overwrite:
        raise InputError(f"{out}: already holds results; pass --resume to continue or --overwrite to replace")
    return out, config


def _check_budget(config: SweepConfig, agents: list[HParams], budget_bytes: int) -> None:
    """Each shape class of the grid's configurations fits the budget."""
    layout = classes.plan(stack(agents[:: config.run.seeds]), window=config.run.window)
    try:
        classes.check_budget(layout, budget_bytes)
    except ValueError as exc:
        raise InputError(str(exc)) from None


def prepare(
    config: SweepConfig,
    out: Path | None,
    *,
    name: str,
    resume: bool = False,
    overwrite: bool = False,
    memory_budget_mb: float = DEFAULT_MEMORY_BUDGET_MB,
    search: SearchConfig | None = None,
) -> Prepared:
    """Check everything, then initialise the results folder (clear replaced
    results, save the resolved config). In a multi-process run process 0
    does this and the others receive its folder and config (or its error).

    ``search``: the ``[search]`` the user gave explicitly (a grid file or
    ``--search.*`` flags), None if none; with ``resume``, one that differs
    from the saved run's is an error.

    Raises:
        InputError: bad input, before anything is written.
    """
    if not distributed.multi_process():
        return _prepare_here(config, out, name, resume, overwrite, memory_budget_mb, search)
    prepared, message, failure = None, {}, None
    if distributed.is_coordinator():
        try:
            prepared = _prepare_here(config, out, name, resume, overwrite, memory_budget_mb, search)
            message = {"out": str(prepared.out), "config": config_lib.to_toml(prepared.config), "source": config.source}
        except Exception as exc:  # every process must hear of it, or the others wait forever
            failure, message = exc, {"error": str(exc).splitlines()[0] if str(exc) else type(exc).__name__}
    message = json.loads(distributed.broadcast_text(json.dumps(message)))
    if failure is not None and not isinstance(failure, InputError):
        raise failure
    if "error" in message:
        raise InputError(message["error"] if distributed.is_coordinator() else f"process 0: {message['error']}")
    if prepared is not None:
        return prepared
    config = config_lib.parse_config(message["config"], message["source"])
    budget = int(memory_budget_mb * 2**20)
    configs, agents = agents_lib.build_agents(config, budget)
    return Prepared(Path(message["out"]), config, configs, agents, budget, resume)


def _prepare_here(config, out, name, resume, overwrite, memory_budget_mb, search=None) -> Prepared:
    if not memory_budget_mb > 0:
        raise InputError(f"--memory-budget-mb must be > 0, got {memory_budget_mb}")
    budget = int(memory_budget_mb * 2**20)
    out, config = _resolve_output(config, None if out is None else Path(out), name, resume, overwrite, search)
    configs, agents = agents_lib.build_agents(config, budget)
    _check_budget(config, agents, budget)
    if config.space:  # every value [space] can give, before anything is written
        agents_lib.validate_space(config, budget)
    from cartq_jax.sweep import search

    search.check(config)
    if not resume:
        for fname in RESULT_FILES:
            (out / fname).unlink(missing_ok=True)
        for folder in ("plots", CHECKPOINT_DIR):
            shutil.rmtree(out / folder, ignore_errors=True)
        _files.write_text(out / "config.toml", config_lib.to_toml(config))
    return Prepared(out, config, configs, agents, budget, resume)


def searched_configs(config: SweepConfig) -> int:
    """Configurations a run trains: the grid's, or ``[search] trials`` for
    a sampler or PBT, which make theirs up from ``[space]``."""
    return config.search.trials if config.search.method in ("optuna", "pbt") else config.num_configs


def default_workers() -> int:
    """One training process per usable core on a CPU host, 1 elsewhere (and in
    a multi-process run, where every process is one worker)."""
    import jax

    if distributed.multi_process() or jax.default_backend() != "cpu":
        return 1
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def check_workers(workers: int | None, multi_process: bool | None = None) -> None:
    """``workers`` is None or >= 1, and 1 in a multi-process run.

    ``multi_process``: whether this is one (None: ask JAX, which starts it;
    the CLI passes what its flags say, before JAX may start).

    Raises:
        InputError: otherwise.
    """
    if workers is not None and workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    if multi_process is None:
        multi_process = distributed.multi_process()
    if workers not in (None, 1) and multi_process:
        raise InputError("--workers must be 1 in a multi-process run: every process is one worker")


def train_prepared(
    prepared: Prepared,
    *,
    workers: int | None = None,
    slots: int | None = None,
    on_progress: Callable[[Overall], None] | None = None,
    log: Callable[[str], None] | None = None,
) -> Results | None:
    """Train, evaluate and write every output file of a prepared sweep; the
    results read back (None on processes other than 0 of a multi-process run)."""
    import jax

    out, run = prepared.out, prepared.config.run
    check_workers(workers)
    workers = default_workers() if workers is None else workers
    if distributed.multi_process():
        layout = f"process {jax.process_index()} of {jax.process_count()}, {jax.device_count()} devices in all"
    else:
        layout = f"{workers} process(es) x {jax.device_count()} {jax.default_backend()} device(s)"
    if log:
        configs, what = searched_configs(prepared.config), "configurations"
        if prepared.config.search.method in ("optuna", "pbt"):
            what = "trials" if prepared.config.search.method == "optuna" else "members"
        log(
            f"cartq_jax sweep: {configs} {what} x {run.seeds} seeds = {configs * run.seeds} agents in {layout} -> {out}"
        )
    settings = Settings(
        chunk_steps=run.chunk_steps,
        checkpoint_seconds=run.checkpoint_seconds,
        eval_episodes=run.eval_episodes,
        keep_q_tables=run.save_q_tables,
    )
    if prepared.config.search.method in ("halving", "optuna", "pbt"):
        from cartq_jax.sweep import search

        return search.run_search(prepared, workers=workers, slots=slots, on_progress=on_progress, log=log)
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
        settings,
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
    results = results_lib.open_results(out)
    if config_lib.heldout_count(prepared.config.search):
        from cartq_jax.sweep import search

        search.finish_grid(prepared, results, workers=workers, log=log)
    shutil.rmtree(out / CHECKPOINT_DIR, ignore_errors=True)
    return results_lib.open_results(out)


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
) -> Results | None:
    """Train a sweep and write its results folder; one call from Python.

    Args:
        config: A :class:`~cartq_jax.sweep.config.SweepConfig` or the path of
            a TOML grid file.
        out: Results folder; default ``results/<grid name>-<UTC time>``.
        resume: Continue the run in ``out`` from its last checkpoint (its
            saved ``config.toml`` is used); a finished run is just read back.
            ``config``'s ``[search]`` must be the saved run's.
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
        The results folder read back (:func:`~cartq_jax.sweep.results.open_results`);
        None on processes other than 0 of a multi-process run.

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
        _resolve_output(config, Path(out), name, resume, overwrite, config.search)  # the same [search]
        return results_lib.open_results(out)
    prepared = prepare(
        config,
        None if out is None else Path(out),
        name=name,
        resume=resume,
        overwrite=overwrite,
        memory_budget_mb=memory_budget_mb,
        search=config.search if resume else None,
    )
    return train_prepared(prepared, workers=workers, slots=slots, on_progress=on_progress, log=log)
