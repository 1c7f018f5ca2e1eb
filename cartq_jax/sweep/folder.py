"""A sweep's results folder before training: every check, the resolved config
(the saved one when resuming), the folder initialised, and the worker count.

:func:`prepare` is the first stage of every run (:mod:`cartq_jax.sweep.run`).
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
from pathlib import Path
from typing import Any

from cartq_jax import _files
from cartq_jax._errors import InputError
from cartq_jax.engine import classes, distributed
from cartq_jax.engine.batches import Settings
from cartq_jax.hparams import HParams, stack
from cartq_jax.sweep import agents as agents_lib
from cartq_jax.sweep import config as config_lib
from cartq_jax.sweep import halving
from cartq_jax.sweep.config import RunConfig, SearchConfig, SweepConfig
from cartq_jax.sweep.results import CHECKPOINT_DIR, RESULT_FILES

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
    run: RunConfig | None = None,
):
    """The results folder and the config to run (the saved one when resuming); writes nothing.

    ``search``, ``run``: the ``[search]`` and ``[run]`` the caller asked for (None: not given);
    resuming a run saved with another is an error, except in
    :data:`~cartq_jax.sweep.config.RESUME_RUN_SETTINGS`, which the resumed run takes."""
    if out is not None and out.is_dir():
        _files.check_unlocked(out)  # a running sweep's folder, first: whatever else it holds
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
        changes = "" if run is None else config_lib.run_changes(saved_config.run, run)
        if changes:
            raise InputError(
                f"{out}: --resume with a changed [run] ({changes}); resume with the saved settings or pass --overwrite"
            )
        if run is not None:
            kept = {name: getattr(run, name) for name in config_lib.RESUME_RUN_SETTINGS}
            saved_config = dataclasses.replace(saved_config, run=dataclasses.replace(saved_config.run, **kept))
        if search is not None and not config.space and config_lib.expand(config) != config_lib.expand(saved_config):
            given, had = config.num_configs, saved_config.num_configs
            raise InputError(
                f"{out}: --resume with a changed grid ({given} configurations, the saved run has {had}; their shape "
                "classes and checkpoints differ); resume with the saved settings or pass --overwrite"
            )
        return out, saved_config
    if out is None:  # a new folder, claimed by _claim (another run may take this name first)
        return default_out(name), config
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    if _holds_results(out) and not overwrite:
        raise InputError(f"{out}: already holds results; pass --resume to continue or --overwrite to replace")
    return out, config


def _check_budget(config: SweepConfig, agents: list[HParams], budget_bytes: int) -> classes.Layout:
    """Each shape class of the grid's configurations fits the budget; the classes (one agent per configuration)."""
    layout = classes.plan(stack(agents[:: config.run.seeds]), window=config.run.window)
    try:
        classes.check_budget(layout, budget_bytes)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    return layout


def _check_space(out: Path, layout: classes.Layout, seeds: int) -> None:
    """Refuse at once a run whose files clearly cannot fit on ``out``'s disk:
    each agent's whole state, three times (``results.nc`` and
    ``q_tables.npz``, the checkpoint, the one it replaces)."""
    needed = 3 * seeds * sum(s.bytes_per_agent() * len(layout.agents(c)) for c, s in enumerate(layout.classes))
    existing = next((p for p in (out, *out.parents) if p.exists()), Path("."))
    free = shutil.disk_usage(existing).free
    if needed > free:
        raise InputError(
            f"{out}: the run's files need about {needed / 2**20:,.1f} MiB and {existing} has "
            f"{free / 2**20:,.1f} MiB free; free some space or choose another --out"
        )


def prepare(
    config: SweepConfig,
    out: Path | None,
    *,
    name: str,
    resume: bool = False,
    overwrite: bool = False,
    memory_budget_mb: float = DEFAULT_MEMORY_BUDGET_MB,
    search: SearchConfig | None = None,
    run: RunConfig | None = None,
) -> Prepared:
    """Check everything, then initialise the results folder (clear replaced
    results, save the resolved config) and lock it for this run until
    :func:`release` (which :func:`~cartq_jax.sweep.run.train_prepared` calls)
    or the process ends. In a multi-process run process 0 does this and the
    others receive its folder and config (or its error).

    ``search``, ``run``: the ``[search]`` and ``[run]`` the user gave explicitly (a grid file,
    ``--search.*`` or ``--run.*`` flags), None if none; with ``resume``, one that differs from
    the saved run's is an error, except for when it writes checkpoints
    (:data:`~cartq_jax.sweep.config.RESUME_RUN_SETTINGS`).

    Raises:
        InputError: bad input, before anything is written.
    """
    if not distributed.multi_process():
        return _prepare_here(config, out, name, resume, overwrite, memory_budget_mb, search, run)
    prepared, message, failure = None, {}, None
    if distributed.is_coordinator():
        try:
            prepared = _prepare_here(config, out, name, resume, overwrite, memory_budget_mb, search, run)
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


def _prepare_here(config, out, name, resume, overwrite, memory_budget_mb, search=None, run=None) -> Prepared:
    if not memory_budget_mb > 0:
        raise InputError(f"--memory-budget-mb must be > 0, got {memory_budget_mb}")
    budget = int(memory_budget_mb * 2**20)
    out_given = out
    out, config = _resolve_output(config, None if out is None else Path(out), name, resume, overwrite, search, run)
    configs, agents = agents_lib.build_agents(config, budget)
    _check_space(out, _check_budget(config, agents, budget), config.run.seeds)
    if config.space:  # every value [space] can give, before anything is written
        agents_lib.validate_space(config, budget)
    _check_search(config)
    out = _claim(out, defaulted=out_given is None)
    if not resume:
        for fname in RESULT_FILES:
            (out / fname).unlink(missing_ok=True)
        for folder in ("plots", CHECKPOINT_DIR):
            shutil.rmtree(out / folder, ignore_errors=True)
        _files.write_text(out / "config.toml", config_lib.to_toml(config))
    return Prepared(out, config, configs, agents, budget, resume)


def _claim(out: Path, defaulted: bool) -> Path:
    """Lock ``out`` for this run (:func:`cartq_jax._files.lock_folder`). A
    default folder is new: made with ``mkdir``, which fails if another run
    made it first (two sweeps started in the same second), and then
    ``<name>-2``, ``<name>-3``, ... is tried."""
    if defaulted:
        out.parent.mkdir(parents=True, exist_ok=True)
        base, n = out, 1
        while True:
            try:
                out.mkdir()
                break
            except FileExistsError:
                n += 1
                out = base.with_name(f"{base.name}-{n}")
    _files.lock_folder(out)
    return out


def release(out: Path) -> None:
    """Release the run's lock on ``out`` (its files are written)."""
    _files.unlock_folder(out)


def _check_search(config: SweepConfig) -> None:
    """A search that cannot run on this grid is bad input (before anything is written)."""
    s = config.search
    if s.method == "halving":
        try:
            halving.check(config.num_configs, s.min_episodes, s.reduction_factor, config.run.max_episodes, s.brackets)
        except InputError as exc:
            raise InputError(f"{config.source}: {exc}") from None


def settings(run: RunConfig, *, evaluate: bool = True) -> Settings:
    """The engine's settings for ``[run]``; ``evaluate=False``: no greedy
    evaluation (a search's training, held-out retraining)."""
    return Settings(
        chunk_steps=run.chunk_steps,
        checkpoint_seconds=run.checkpoint_seconds,
        eval_episodes=run.eval_episodes if evaluate else 0,
        keep_q_tables=run.save_q_tables,
    )


def searched_configs(config: SweepConfig) -> int:
    """Configurations a run trains: the grid's, or ``[search] trials`` for
    a sampler, PBT or a race over ``[space]``, which draw theirs from it."""
    return config.search.trials if config.space else config.num_configs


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
