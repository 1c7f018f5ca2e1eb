"""A sweep's results folder: written once by :func:`cartq_jax.sweep.run_sweep`,
read back by :func:`open_results`.

Files (each written atomically): ``config.toml`` (the resolved grid),
``metadata.json``, ``results.nc`` (xarray, dims config x seed x episode),
``summary.csv`` (one row per agent), ``stats.csv`` (one row per
configuration), ``plots/`` and, when kept, ``q_tables.npz``. Episodes to
threshold are stored as -1 for "never" in ``results.nc`` and as empty cells in
the CSVs; :func:`cartq_jax.stats.episodes_or_nan` is the one conversion to NaN.
"""

from __future__ import annotations

import dataclasses
import json
import math
import platform
import subprocess
import zipfile
from collections.abc import Sequence
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import numpy as np

from cartq_jax import _files, _tables, stats
from cartq_jax._errors import InputError
from cartq_jax.engine.batches import AgentResults, Timings
from cartq_jax.stats import episodes_or_nan
from cartq_jax.sweep import labels as labels_lib
from cartq_jax.sweep.config import PARAMS, RunConfig, SweepConfig, load_config

RESULT_FILES = ("config.toml", "metadata.json", "results.nc", "summary.csv", "stats.csv", "q_tables.npz")
"""Files a results folder may hold, besides the ``plots/`` and ``checkpoint/`` folders."""

CHECKPOINT_DIR = "checkpoint"
"""Sub-folder of a results folder that holds the resumable training state."""


def coordinate_values(configs: Sequence[dict[str, Any]]) -> dict[str, list]:
    """Per-configuration hyperparameter values as plain columns: numbers and
    flags as such, schedules, bins and bounds as short strings."""
    columns: dict[str, list] = {}
    for key in PARAMS:
        values = [c[key] for c in configs]
        if any(isinstance(v, (dict, tuple, list)) or v is None for v in values):
            values = ["" if v is None else labels_lib.describe_value(key, v) for v in values]
        columns[key] = values
    return columns


AGENT_VARIABLES = (
    "episodes",
    "steps",
    "episodes_to_threshold",
    "steps_to_threshold",
    "final_mean",
    "eval_mean",
    "eval_std",
)
"""``results.nc``'s per-agent variables (dims config x seed), each an ``AgentResults`` field of the same name."""


def _by_config(values: np.ndarray, num_configs: int, seeds: int) -> np.ndarray:
    return values.reshape(num_configs, seeds, *values.shape[1:])


def write_summary(path: Path, configs, results: AgentResults, seeds: int) -> Path:
    """``summary.csv``: one row per configuration x seed."""
    columns = coordinate_values(configs)
    header = ["config", *PARAMS, "seed", "episodes_to_threshold", "steps_to_threshold", "final_mean"]
    header += ["eval_mean", "eval_std", "episodes", "steps"]
    ett = episodes_or_nan(results.episodes_to_threshold)
    stt = episodes_or_nan(results.steps_to_threshold)
    rows = []
    for c in range(len(configs)):
        for s in range(seeds):
            a = c * seeds + s
            rows.append(
                [
                    c,
                    *(columns[k][c] for k in PARAMS),
                    s,
                    _int_or_nan(ett[a]),
                    _int_or_nan(stt[a]),
                    results.final_mean[a],
                    results.eval_mean[a],
                    results.eval_std[a],
                    int(results.episodes[a]),
                    int(results.steps[a]),
                ]
            )
    return _files.write_text(path, _tables.csv_text(header, rows))


def _int_or_nan(x: float) -> Any:
    return float("nan") if np.isnan(x) else int(x)


def config_stats(configs, results: AgentResults, seeds: int, *, seed: int = 0) -> list[dict[str, float]]:
    """Per-configuration statistics across seeds (:func:`cartq_jax.stats.summarize`)."""
    final = _by_config(results.final_mean, len(configs), seeds)
    ett = _by_config(episodes_or_nan(results.episodes_to_threshold), len(configs), seeds)
    return [stats.summarize(final[c], ett[c], seed=seed) for c in range(len(configs))]


def write_stats(path: Path, configs, per_config: list[dict[str, float]]) -> Path:
    """``stats.csv``: one row per configuration."""
    columns = coordinate_values(configs)
    names = list(per_config[0])
    counts = ("n_seeds", "n_success")
    rows = [
        [c, *(columns[k][c] for k in PARAMS), *(int(row[n]) if n in counts else row[n] for n in names)]
        for c, row in enumerate(per_config)
    ]
    return _files.write_text(path, _tables.csv_text(["config", *PARAMS, *names], rows))


def write_dataset(path: Path, configs, results: AgentResults, run: RunConfig, attrs: dict) -> Path:
    """``results.nc``: an xarray Dataset with dims (config, seed, episode)."""
    import xarray as xr

    n, seeds = len(configs), run.seeds
    episode_vars = {
        "episode_return": (("config", "seed", "episode"), _by_config(results.returns, n, seeds)),
        "episode_length": (("config", "seed", "episode"), _by_config(results.lengths, n, seeds)),
    }
    agent_vars = {
        name: (("config", "seed"), _by_config(np.asarray(getattr(results, name)), n, seeds)) for name in AGENT_VARIABLES
    }
    coords = {
        "config": np.arange(n),
        "seed": np.arange(seeds),
        "episode": np.arange(results.returns.shape[1]),
    }
    coords.update({k: ("config", np.asarray(v)) for k, v in coordinate_values(configs).items()})
    ds = xr.Dataset({**episode_vars, **agent_vars}, coords=coords)
    ds["episode_return"].attrs["description"] = "Return of each training episode; NaN past an agent's last episode"
    ds["episode_length"].attrs["description"] = "Length (steps) of each training episode; 0 past the last"
    ds["episodes_to_threshold"].attrs["description"] = (
        f"Episodes trained when the {run.window}-episode mean first reached {run.threshold}; -1 if never"
    )
    ds["final_mean"].attrs["description"] = f"Mean return of the last {run.window} training episodes"
    ds["eval_mean"].attrs["description"] = (
        f"Greedy return under the official CartPole-v1 rules, mean over {run.eval_episodes} episodes"
    )
    ds.attrs.update({k: json.dumps(v) if not isinstance(v, (str, int, float)) else v for k, v in attrs.items()})
    with _files.atomic_path(path, ds.nbytes) as tmp:
        ds.to_netcdf(tmp, engine="h5netcdf")
    return path


def config_tables(tables: np.ndarray, config: dict[str, Any], max_tilings: int) -> np.ndarray:
    """An engine's policy tables (..., max_tilings * num_states, 2), cut to
    configuration ``config``'s own rows (..., tilings * prod(bins), 2):
    tiling ``t``'s ``prod(bins)`` rows start at row ``t * num_states``."""
    num_states = tables.shape[-2] // max_tilings  # rows per tiling
    rows = int(np.prod(config["bins"]))
    blocks = [tables[..., t * num_states : t * num_states + rows, :] for t in range(config["tilings"])]
    return np.concatenate(blocks, axis=-2)


def write_q_tables(path: Path, configs, results: AgentResults, seeds: int, only: Sequence[int] | None = None) -> Path:
    """``q_tables.npz``: per configuration ``c`` (of ``only``; default all),
    ``q_<c>`` of shape (seeds, tilings_c * prod(bins_c), 2) (tiling ``t``'s
    rows ``t * prod(bins_c)`` on; double Q's ``Q_A + Q_B``), ``bins_<c>`` and
    ``bounds_<c>`` (NaN for explicit edges); loads with ``allow_pickle=False``.
    ``results.q_tables`` holds every agent's table or (``q_table_agents``)
    at least those of ``only``'s configurations."""
    arrays = {}
    agents = np.arange(len(results.returns)) if results.q_table_agents is None else results.q_table_agents
    row_of = {int(a): i for i, a in enumerate(agents)}
    max_tilings = max(config["tilings"] for config in configs)
    for c in range(len(configs)) if only is None else only:
        config = configs[c]
        tables = results.q_tables[[row_of[c * seeds + s] for s in range(seeds)]]
        arrays[f"q_{c}"] = config_tables(tables, config, max_tilings)
        arrays[f"bins_{c}"] = np.asarray(config["bins"], dtype=np.int32)
        bounds = np.full((4, 2), np.nan) if config["bounds"] is None else config["bounds"]
        arrays[f"bounds_{c}"] = np.asarray(bounds, dtype=np.float64)
    return _files.write_npz(path, arrays)


def write_plots(out: Path, configs, varied: Sequence[str], results: AgentResults, run: RunConfig) -> list[Path]:
    """Learning curves, sensitivity heatmap and episodes-to-threshold plots."""
    from cartq_jax.sweep import plots  # matplotlib: only when drawing

    n, seeds = len(configs), run.seeds
    axes = list(varied) or ["alpha"]
    labels = [labels_lib.short_label(c, axes) for c in configs]
    folder = out / "plots"
    paths = [
        plots.save(
            plots.learning_curves_figure(
                _by_config(results.returns, n, seeds),
                labels,
                window=run.window,
                threshold=run.threshold,
                title=f"Learning curves: {n} configurations x {seeds} seeds",
            ),
            folder / "learning_curves.png",
        ),
        plots.save(
            plots.episodes_to_threshold_figure(
                _by_config(episodes_or_nan(results.episodes_to_threshold), n, seeds),
                labels,
                max_episodes=run.max_episodes,
                threshold=run.threshold,
            ),
            folder / "episodes_to_threshold.png",
        ),
    ]
    heat_axes = [a for a in axes if a != "bounds"][:2]
    if heat_axes:
        columns = coordinate_values(configs)
        x_axis, y_axis = heat_axes[0], heat_axes[-1]
        paths.append(
            plots.save(
                plots.sensitivity_figure(
                    _by_config(results.final_mean, n, seeds),
                    {k: [str(v) for v in columns[k]] for k in heat_axes},
                    x_axis,
                    y_axis,
                    title=f"Final {run.window}-episode mean return (IQM over seeds and other axes)",
                ),
                folder / "sensitivity.png",
            )
        )
    return paths


def package_versions() -> dict[str, str]:
    names = (
        "cartq_jax",
        "jax",
        "jaxlib",
        "numpy",
        "optax",
        "matplotlib",
        "xarray",
        "h5netcdf",
        "pydantic",
        "pandas",
        "tyro",
    )
    versions = {}
    for name in names:
        try:
            versions[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            versions[name] = "not installed"
    versions["python"] = platform.python_version()
    return versions


def git_commit(root: Path) -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10, check=True
        )
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=root, capture_output=True, text=True)
        return out.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


CPU_FLAGS = ("fma", "f16c", "avx", "avx2", "avx512f", "avx512dq", "avx512bw", "avx512vl", "avx512_bf16", "amx_tile")
"""The CPU features recorded in the machine fingerprint: those that decide
which instructions XLA:CPU emits (fused multiply-adds, vector widths)."""

NEUTRAL_XLA_FLAGS = ("xla_force_host_platform_device_count",)
"""``XLA_FLAGS`` entries that cannot change a result (they only split the
CPU into devices), left out of the fingerprint's ``xla_flags``."""


def _cpuinfo(path: Path = Path("/proc/cpuinfo")) -> tuple[str | None, list[str] | None]:
    """The CPU model and which of :data:`CPU_FLAGS` it has (None, None where
    ``/proc/cpuinfo`` cannot be read, e.g. off Linux)."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return (platform.processor() or None), None
    model, flags = None, None
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key in ("model name", "Model", "cpu model") and model is None:
            model = value.strip()
        elif key in ("flags", "Features") and flags is None:
            flags = set(value.split())
    return model or platform.processor() or None, None if flags is None else [f for f in CPU_FLAGS if f in flags]


def machine_fingerprint() -> dict[str, Any]:
    """What decides whether another machine reproduces a run bit for bit:
    the CPU model and its FMA / AVX-512 flags (:data:`CPU_FLAGS`; None where
    unknown), the architecture, jaxlib's version and git build, and the
    ``XLA_FLAGS`` in force (less :data:`NEUTRAL_XLA_FLAGS`) and
    ``jax_enable_x64``. Recorded as ``metadata.json``'s ``machine``."""
    import os

    import jax

    model, flags = _cpuinfo()
    try:
        import jaxlib.version as jaxlib_version

        build = getattr(jaxlib_version, "_git_hash", None)
    except ImportError:  # pragma: no cover - jaxlib always comes with jax
        build = None
    xla_flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if not f.lstrip("-").startswith(NEUTRAL_XLA_FLAGS)]
    return {
        "cpu_model": model,
        "cpu_flags": flags,
        "architecture": platform.machine() or None,
        "jaxlib": package_versions().get("jaxlib"),
        "jaxlib_build": build,
        "xla_flags": " ".join(xla_flags),
        "jax_enable_x64": bool(jax.config.jax_enable_x64),
    }


def metadata(run: RunConfig, timings: Timings, devices: list, num_configs: int, extra: dict) -> dict:
    import jax

    return {
        "packages": package_versions(),
        "machine": machine_fingerprint(),
        "git_commit": git_commit(Path(__file__).resolve().parents[2]),
        "devices": [str(d) for d in devices],
        "device_count": len(devices),
        "platform": platform.platform(),
        "master_seed": run.seed,
        "configurations": num_configs,
        "seeds": run.seeds,
        "agents": num_configs * run.seeds,
        "batches": timings.batches,
        "batch_size": timings.batch_size,
        "resumed": timings.resumed,
        "timings_s": {
            "compile": round(timings.compile_s, 3),
            "train": round(timings.train_s, 3),
            "eval": round(timings.eval_s, 3),
            "eval_compile": round(timings.eval_compile_s, 3),
            "plots": round(timings.plots_s, 3),
        },
        "agent_steps": timings.agent_steps,
        "agent_steps_per_s": round(timings.agent_steps_per_s, 1),
        "eval_agent_steps": timings.eval_agent_steps,
        # None without evaluation (eval_episodes = 0): JSON has no NaN.
        "eval_agent_steps_per_s": round(rate, 1) if math.isfinite(rate := timings.eval_agent_steps_per_s) else None,
        "jax_backend": jax.default_backend(),
        **extra,
    }


# ---------------------------------------------------------------------- reading


class ResultsError(InputError):
    """A folder that is not a readable, finished results folder."""


@dataclasses.dataclass(frozen=True)
class QTables:
    """One configuration's saved final tables.

    Attributes:
        q: Shape (seeds, prod(bins), 2).
        bins: Bin counts, shape (4,).
        bounds: ``(low, high)`` per dimension, shape (4, 2).
    """

    q: np.ndarray
    bins: np.ndarray
    bounds: np.ndarray


@dataclasses.dataclass(frozen=True)
class Results:
    """A finished sweep's results folder, read back.

    Attributes:
        path: The folder.
        config: The resolved grid it ran (``config.toml``).
        dataset: ``results.nc`` as an xarray Dataset, dims (config, seed,
            episode), hyperparameters as ``config`` coordinates.
        agents: ``summary.csv`` as a DataFrame, one row per configuration x
            seed; never-reached thresholds as NaN.
        configs: ``stats.csv`` as a DataFrame indexed by configuration.
        metadata: ``metadata.json``.
    """

    path: Path
    config: SweepConfig
    dataset: Any
    agents: Any
    configs: Any
    metadata: dict[str, Any]

    @property
    def varied(self) -> tuple[str, ...]:
        """The hyperparameters that differ between configurations."""
        return self.config.varied

    def labels(self) -> list[str]:
        """A short label per configuration, naming its varied hyperparameters."""
        axes = list(self.varied) or ["alpha"]
        return [labels_lib.short_label(c, axes) for c in self.expanded()]

    def expanded(self) -> list[dict[str, Any]]:
        """Each configuration's hyperparameters (``cartq_jax.sweep.config.expand``)."""
        from cartq_jax.sweep.config import expand

        return expand(self.config)

    def best_config(self, column: str = "final_iqm") -> int | None:
        """The configuration with the largest finite ``column`` of
        :attr:`configs` (the first on ties); None if no configuration has one."""
        values = _numbers(self.configs, column)
        if not np.isfinite(values).any():
            return None
        return int(self.configs.index[int(np.nanargmax(np.where(np.isfinite(values), values, -np.inf)))])

    def best_seed(self, config: int, column: str = "eval_mean") -> int | None:
        """The seed of configuration ``config`` with the largest finite
        ``column`` of :attr:`agents` (the first on ties)."""
        rows = self.agents[self.agents["config"] == config]
        values = _numbers(rows, column)
        if not np.isfinite(values).any():
            return None
        return int(rows["seed"].to_numpy()[int(np.nanargmax(np.where(np.isfinite(values), values, -np.inf)))])

    def episodes_to_threshold(self) -> np.ndarray:
        """Episodes to threshold per agent, NaN if never; (configs, seeds)."""
        return episodes_or_nan(self.dataset["episodes_to_threshold"].values)

    def q_tables(self, config: int) -> QTables:
        """Configuration ``config``'s final tables (a sweep run with ``save_q_tables``).

        Raises:
            ResultsError: if the folder has no such tables.
        """
        path = self.path / "q_tables.npz"
        if not path.exists():
            raise ResultsError(f"{self.path}: no q_tables.npz (run the sweep with --run.save-q-tables)")
        try:
            with np.load(path, allow_pickle=False) as data:
                for name in (f"q_{config}", f"bins_{config}", f"bounds_{config}"):
                    if name not in data.files:
                        saved = sorted(int(n[2:]) for n in data.files if n.startswith("q_"))
                        raise ResultsError(
                            f"{path}: no array {name} (configuration {config}); it holds configuration(s) "
                            f"{', '.join(map(str, saved)) or 'none'} (run the sweep with --run.save-q-tables for all)"
                        )
                return QTables(q=data[f"q_{config}"], bins=data[f"bins_{config}"], bounds=data[f"bounds_{config}"])
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
            if isinstance(exc, ResultsError):
                raise
            raise ResultsError(f"{path}: not a readable .npz file ({exc})") from None


@dataclasses.dataclass(frozen=True)
class SearchResults:
    """A finished search's folder (halving, Hyperband, ASHA, Optuna or PBT), read back.

    Attributes:
        path: The folder.
        config: The resolved config it ran (``config.toml``).
        metadata: ``metadata.json``: the winner (``winner``), its held-out
            scores (``heldout``: IQM and its CI, mean, n), the agent-steps of
            the search and of the held-out retraining, and the timings.
        trials: ``search.csv`` as a DataFrame: one row per configuration,
            trial or PBT member, with what the search gave it.
        heldout: ``heldout/`` read back: the winner retrained on held-out
            seeds, a grid of one configuration. None for PBT, whose held-out
            run replays the winner's schedule, which no grid describes (``replay``).
        replay: PBT's ``heldout.csv``: the winner's schedule replayed, one row
            per held-out seed (``seed``, ``final_mean``, ``episodes``); None otherwise.
        dataset: PBT's ``results.nc``: lineage and scores per generation and
            member, every member's training records; None otherwise.
    """

    path: Path
    config: SweepConfig
    metadata: dict[str, Any]
    trials: Any
    heldout: Results | None = None
    replay: Any = None
    dataset: Any = None

    @property
    def method(self) -> str:
        return self.config.search.method

    @property
    def winner(self) -> int:
        """The winning configuration, trial or member (a row of :attr:`trials`)."""
        return int(self.metadata["winner"])


def _read(path: Path, reader) -> Any:
    """``reader(path)``, or one :class:`ResultsError` line naming the file."""
    if not path.is_file():
        raise ResultsError(f"{path.parent}: no {path.name} (not a finished results folder)")
    try:
        return reader(path)
    except (OSError, ValueError, KeyError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ResultsError(f"{path}: cannot read (truncated or corrupt? {reason})") from None


def open_search(path: str | Path) -> SearchResults:
    """Read a finished search's folder (one with ``search.csv``).

    Raises:
        ResultsError: naming the folder and the missing or unreadable file.
    """
    import pandas as pd
    import xarray as xr

    path = Path(path)
    kind = finished_kind(path)
    if not (path / "search.csv").is_file():
        raise ResultsError(f"{path}: not a search's folder (no search.csv); read a grid's with open_results")
    pbt = kind == "pbt"
    return SearchResults(
        path=path,
        config=_read(path / "config.toml", load_config),
        metadata=_read(path / "metadata.json", lambda p: json.loads(p.read_text(encoding="utf-8"))),
        trials=_read(path / "search.csv", pd.read_csv),
        heldout=None if pbt else open_results(path / "heldout"),
        replay=_read(path / "heldout.csv", pd.read_csv) if pbt else None,
        dataset=_read(path / "results.nc", lambda p: xr.load_dataset(p, engine="h5netcdf")) if pbt else None,
    )


def _numbers(table, column: str) -> np.ndarray:
    """``table[column]`` as floats, NaN where missing or not a number (all NaN
    without such a column)."""
    import pandas as pd

    if column not in table:
        return np.full(len(table), np.nan)
    return pd.to_numeric(table[column], errors="coerce").to_numpy(dtype=np.float64)


def finished_kind(path: str | Path) -> str:
    """What kind of finished results folder ``path`` is: ``"grid"`` (a
    sweep's), ``"search"`` (one with ``best.toml`` and ``heldout/``: a search,
    or a grid retrained on held-out seeds) or ``"pbt"``; reads only
    ``metadata.json``.

    Raises:
        ResultsError: a path that is not a results folder, or one still running
            (or stopped before it finished).
    """
    path = Path(path)
    if not path.exists():
        raise ResultsError(f"{path}: no such folder")
    if not path.is_dir() or not (path / "config.toml").is_file():
        raise ResultsError(f"{path}: not a results folder (no config.toml)")
    if (path / CHECKPOINT_DIR).exists():
        raise ResultsError(
            f"{path}: still running, or stopped before it finished ({CHECKPOINT_DIR}/ is there); "
            "let it finish or resume it with --resume"
        )
    if not (path / "metadata.json").is_file():
        raise ResultsError(f"{path}: not finished (no metadata.json): still running, or stopped before it finished")
    try:
        meta = json.loads((path / "metadata.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ResultsError(f"{path / 'metadata.json'}: cannot read ({str(exc).splitlines()[0]})") from None
    if (meta.get("search") or {}).get("method") == "pbt":
        return "pbt"
    return "search" if (path / "best.toml").is_file() else "grid"


def open_results(path: str | Path) -> Results:
    """Read a finished grid's results folder (a search's: :func:`open_search`).

    Raises:
        ResultsError: naming the folder and the missing or unreadable file.
    """
    import pandas as pd
    import xarray as xr

    path = Path(path)
    if not path.is_dir():
        raise ResultsError(f"{path}: not a results folder")
    if (path / "search.csv").is_file():
        raise ResultsError(f"{path}: a search's folder; read it with open_search (its winner's grid is heldout/)")
    for name in ("config.toml", "metadata.json", "results.nc", "summary.csv", "stats.csv"):
        if not (path / name).is_file():
            raise ResultsError(f"{path}: no {name} (not a finished results folder)")
    as_text = dict.fromkeys(PARAMS, str)
    return Results(
        path=path,
        config=_read(path / "config.toml", load_config),
        dataset=_read(path / "results.nc", lambda p: xr.load_dataset(p, engine="h5netcdf")),
        agents=_read(path / "summary.csv", lambda p: pd.read_csv(p, dtype=as_text)),
        configs=_read(path / "stats.csv", lambda p: pd.read_csv(p, dtype=as_text).set_index("config")),
        metadata=_read(path / "metadata.json", lambda p: json.loads(p.read_text(encoding="utf-8"))),
    )


def open_any(path: str | Path) -> Results | SearchResults:
    """Read a finished folder of any kind: a search's (:func:`open_search`) or a grid's (:func:`open_results`)."""
    return open_search(path) if (Path(path) / "search.csv").is_file() else open_results(path)
