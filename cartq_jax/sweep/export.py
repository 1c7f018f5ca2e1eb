"""A results folder as TensorBoard event files or offline Weights & Biases runs.

* :func:`export_tensorboard`: one TensorBoard run per configuration
  (``config-<c>/``): its learning curve, the IQM over seeds of each seed's
  ``window``-episode rolling mean with a 95% bootstrap CI
  (``curve/iqm``, ``curve/iqm_ci_low``, ``curve/iqm_ci_high``; the same
  statistics as ``plots/learning_curves.png``), each seed's rolling mean
  (``rolling_mean/seed_<s>``), and its ``stats.csv`` scores (``final/<name>``,
  :data:`METRICS`); the varied hyperparameters and those scores go to the
  HParams plugin (the experiment at the root, one session per run), so
  TensorBoard's HParams tab shows the sweep as a table. Steps are 1-based
  episode numbers; episodes no seed ran are left out.
* :func:`export_wandb`: one offline W&B run per configuration and seed
  (``wandb sync`` uploads them later), grouped by configuration, its
  hyperparameters as the run config; per episode ``return``, ``length`` and
  ``rolling_mean``; the agent's ``results.nc`` scalars as its summary. No
  network, no login. W&B's own bookkeeping costs about a second per run,
  so ``seeds_per_config`` can keep the first seeds of each configuration only.

TensorBoard's files go into a temporary folder beside ``out``, renamed onto
``out`` at the end; W&B's straight into ``out`` (W&B records the folder a run
was written in), which is removed again if the export fails. Either way
``out`` holds a complete export or none.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from cartq_jax import stats
from cartq_jax._errors import InputError
from cartq_jax.sweep import results as results_lib
from cartq_jax.sweep.config import PARAMS
from cartq_jax.sweep.results import Results

METRICS = (
    "final_iqm",
    "final_iqm_ci_low",
    "final_iqm_ci_high",
    "final_mean",
    "final_median",
    "success_rate",
    "episodes_iqm",
)
"""``stats.csv`` columns exported per configuration (``final/<name>``; HParams metrics)."""

AGENT_SUMMARY = results_lib.AGENT_VARIABLES
"""``results.nc`` per-agent variables in each W&B run's summary (-1 thresholds as None)."""

INSTALL = 'pip install -e ".[track]"'
"""How to install the optional trackers."""


@dataclasses.dataclass(frozen=True)
class Exported:
    """What an export wrote.

    Attributes:
        out: The folder.
        runs: Runs written (TensorBoard: configurations; W&B: configuration x seed).
        scalars: Scalar values written, all runs.
        seconds: Wall-clock seconds.
    """

    out: Path
    runs: int
    scalars: int
    seconds: float


def run_name(config: int, count: int) -> str:
    """``config-<c>``, zero-padded to the width of ``count - 1``."""
    return f"config-{config:0{len(str(max(count - 1, 0)))}d}"


def hyperparameters(results: Results) -> list[dict[str, Any]]:
    """Per configuration, its varied hyperparameters (all of them if none
    varies) as numbers, flags or short strings (``results.nc``'s coordinates)."""
    columns = results_lib.coordinate_values(results.expanded())
    names = [k for k in PARAMS if k in results.varied] or list(PARAMS)
    return [{k: _plain(columns[k][c]) for k in names} for c in range(len(results.configs))]


def _plain(value: Any) -> Any:
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    return str(value)


def check_target(out: Path, folder: Path, overwrite: bool) -> None:
    """``out`` may be written: absent, or replaced with ``overwrite``; never the results folder or above it.

    Raises:
        InputError: otherwise.
    """
    out, folder = Path(out), Path(folder)
    if out.exists() and not overwrite:
        raise InputError(f"{out}: already exists; pass --overwrite to replace it")
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    resolved, source = out.resolve(), folder.resolve()
    if resolved == source or resolved in source.parents:
        raise InputError(f"{out}: would replace the results folder {folder}")


@contextlib.contextmanager
def _staged(out: Path) -> Iterator[Path]:
    """A temporary folder beside ``out``, renamed onto it on success."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o755)
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def _fresh(out: Path) -> Iterator[Path]:
    """``out`` emptied and created, removed again if the block fails: for
    writers that record their folder's path (W&B), which a rename would break."""
    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    try:
        yield out
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)
        raise


def learning_curves(results: Results, reps: int = 1000, seed: int = 0) -> tuple[np.ndarray, ...]:
    """``(smoothed, iqm, low, high)``: each seed's rolling mean (configs, seeds,
    episodes) and, across seeds, its IQM with a 95% bootstrap CI (configs,
    episodes each), as ``plots/learning_curves.png`` draws them
    (:func:`cartq_jax.stats.rolling_mean`, :func:`cartq_jax.stats.iqm_curve`)."""
    returns = results.dataset["episode_return"].values.astype(np.float64)  # (configs, seeds, episodes)
    smoothed = stats.rolling_mean(returns, results.config.run.window)
    curves = [stats.iqm_curve(smoothed[c], reps=reps, confidence=0.95, seed=seed) for c in range(len(smoothed))]
    iqm, low, high = (np.stack([c[k] for c in curves]) for k in range(3))
    return smoothed, iqm, low, high


def require_tensorboardx():
    try:
        import tensorboardX
    except ImportError:
        raise InputError(f"--tensorboard needs tensorboardX, which is not installed: {INSTALL}") from None
    return tensorboardX


def export_tensorboard(
    results: Results, out: str | Path, *, reps: int = 1000, seed: int = 0, overwrite: bool = False
) -> Exported:
    """Write ``results`` as TensorBoard event files in ``out`` (module docstring).

    Args:
        results: A grid's results folder, read back.
        out: The folder to write (``tensorboard --logdir out``).
        reps: Bootstrap resamples of the curves' CIs.
        seed: Seed of the bootstrap.
        overwrite: Replace ``out`` if it exists.

    Raises:
        InputError: ``out`` exists (without ``overwrite``), tensorboardX is missing.
    """
    tensorboardX = require_tensorboardx()
    from tensorboardX.summary import hparams as hparams_summary

    out = Path(out)
    check_target(out, results.path, overwrite)
    started = time.perf_counter()
    smoothed, iqm, low, high = learning_curves(results, reps, seed)
    params = hyperparameters(results)
    count, scalars = len(params), 0
    metrics = {f"final/{m}": None for m in METRICS}
    with _staged(out) as tmp:
        root = tensorboardX.SummaryWriter(str(tmp), flush_secs=3600)
        experiment, _, _ = hparams_summary(params[0], metrics)
        root.file_writer.add_summary(experiment)
        root.close()
        for c in range(count):
            writer = tensorboardX.SummaryWriter(str(tmp / run_name(c, count)), max_queue=10000, flush_secs=3600)
            curves = {"curve/iqm": iqm[c], "curve/iqm_ci_low": low[c], "curve/iqm_ci_high": high[c]}
            curves.update({f"rolling_mean/seed_{s}": smoothed[c, s] for s in range(smoothed.shape[1])})
            scalars += _scalars(writer, curves)
            row = results.configs.loc[c]
            for name in METRICS:
                value = float(row[name]) if name in row and str(row[name]) not in ("", "nan") else np.nan
                if np.isfinite(value):
                    writer.add_scalar(f"final/{name}", value, results.config.run.max_episodes)
                    scalars += 1
            _, start, end = hparams_summary(params[c], metrics)
            writer.file_writer.add_summary(start)
            writer.file_writer.add_summary(end)
            writer.close()
    return Exported(out, count, scalars, time.perf_counter() - started)


def _scalars(writer, curves: dict[str, np.ndarray]) -> int:
    """Each curve's finite values, ``curve[e]`` at step ``e + 1``: one event per
    step holding every tag's value there (``add_scalar`` writes one event per
    value, an order of magnitude slower); how many values."""
    from tensorboardX.proto.summary_pb2 import Summary

    tags = list(curves)
    table = np.stack([np.asarray(curves[t], np.float64) for t in tags])  # (tags, episodes)
    finite = np.isfinite(table)
    for e in np.flatnonzero(finite.any(axis=0)):
        values = [Summary.Value(tag=tags[k], simple_value=float(table[k, e])) for k in np.flatnonzero(finite[:, e])]
        writer.file_writer.add_summary(Summary(value=values), int(e) + 1)
    return int(finite.sum())


def require_wandb():
    try:
        import wandb
    except ImportError:
        raise InputError(f"--wandb needs wandb, which is not installed: {INSTALL}") from None
    return wandb


@contextlib.contextmanager
def _offline_environment(folder: Path) -> Iterator[None]:
    """W&B offline, silent, writing under ``folder``, for the block's length."""
    wanted = {
        "WANDB_MODE": "offline",
        "WANDB_SILENT": "true",
        "WANDB_DIR": str(folder),
        "WANDB_CONSOLE": "off",
        "WANDB_DISABLE_GIT": "true",
        "WANDB_DISABLE_CODE": "true",
    }
    saved = {k: os.environ.get(k) for k in wanted}
    os.environ.update(wanted)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def export_wandb(
    results: Results,
    out: str | Path,
    *,
    project: str = "cartq_jax",
    seeds_per_config: int | None = None,
    overwrite: bool = False,
) -> Exported:
    """Write ``results`` as offline W&B runs under ``out/wandb/`` (module docstring).

    Args:
        results: A grid's results folder, read back.
        out: The folder to write; ``wandb sync out/wandb/offline-run-*`` uploads the runs.
        project: The W&B project the runs will belong to.
        seeds_per_config: Export only each configuration's first seeds, >= 1 (default: all).
        overwrite: Replace ``out`` if it exists.

    Raises:
        InputError: ``out`` exists (without ``overwrite``), ``seeds_per_config < 1``, wandb is missing.
    """
    if seeds_per_config is not None and seeds_per_config < 1:
        raise InputError(f"--seeds-per-config must be >= 1, got {seeds_per_config}")
    out = Path(out)
    check_target(out, results.path, overwrite)
    wandb = require_wandb()
    started = time.perf_counter()
    ds, run = results.dataset, results.config.run
    seeds = ds.sizes["seed"] if seeds_per_config is None else min(seeds_per_config, ds.sizes["seed"])
    smoothed = stats.rolling_mean(ds["episode_return"].values.astype(np.float64), run.window)
    returns, lengths = ds["episode_return"].values, ds["episode_length"].values
    params = hyperparameters(results)
    count, runs, scalars = len(params), 0, 0
    settings = wandb.Settings(
        mode="offline", silent=True, console="off", save_code=False, disable_git=True, x_disable_stats=True
    )
    with _fresh(out) as tmp, _offline_environment(tmp):
        for c in range(count):
            group = run_name(c, count)
            for s in range(seeds):
                config = {
                    **params[c],
                    "config": c,
                    "seed": s,
                    "key_seed": run.first_seed + s,
                    "master_seed": run.seed,
                    "window": run.window,
                    "results": str(results.path),
                }
                wb = wandb.init(
                    project=project,
                    group=group,
                    job_type="train",
                    name=f"{group}-seed-{s}",
                    config=config,
                    dir=str(tmp),
                    reinit="create_new",
                    settings=settings,
                )
                scalars += _log_agent(wb, ds, returns[c, s], lengths[c, s], smoothed[c, s], (c, s))
                wb.finish()
                runs += 1
    return Exported(out, runs, scalars, time.perf_counter() - started)


def _log_agent(wb, ds, returns: np.ndarray, lengths: np.ndarray, smoothed: np.ndarray, agent: tuple[int, int]) -> int:
    """One agent's recorded episodes (shapes (episodes,)) as W&B steps 1, 2, ..., and its summary;
    returns the scalars logged."""
    recorded = np.flatnonzero(lengths > 0)
    for e in recorded:
        row = {"return": float(returns[e]), "length": int(lengths[e]), "rolling_mean": float(smoothed[e])}
        wb.log(row, step=int(e) + 1)
    for name in AGENT_SUMMARY:
        value = ds[name].values[agent].item()
        wb.summary[name] = None if name.endswith("_threshold") and value < 0 else value
    return 3 * len(recorded)


def exportable(path: str | Path) -> tuple[Results, str | None]:
    """The grid results of folder ``path`` to export, and a note: a search
    whose top folder holds no grid ``results.nc`` exports its ``heldout/``.

    Raises:
        InputError: not a finished results folder, or nothing to export (PBT).
    """
    path = Path(path)
    kind = results_lib.finished_kind(path)
    if kind == "pbt":
        raise InputError(f"{path}: a PBT search: its results.nc holds members x seeds, not a grid to export")
    if kind == "search" and not (path / "results.nc").is_file():
        return results_lib.open_results(path / "heldout"), f"{path} is a search: exported its heldout/ run"
    return results_lib.open_results(path), None
