"""A results folder's analysis for a paper: rliable's aggregates and comparisons
and hyperparameter importance, written to ``<folder>/analysis/``.

:func:`analyze` reads any finished folder: a grid sweep (``results.nc`` with
dims config x seed), a search (successive halving, Hyperband, ASHA, Optuna:
``search.csv`` and the winner's held-out retraining in ``heldout/``) or
population-based training (``results.nc`` with dims member x seed, ``search.csv``,
``lineage.csv``). What it compares are the folder's *configurations*: the grid's
configurations, the search's held-out winner, or PBT's members. Each
configuration's score per seed is its final ``window``-episode mean training
return (``results.nc``'s ``final_mean``; for PBT members, the mean of their last
``window`` episodes).

Files (each written atomically): ``aggregates.csv``,
``probability_of_improvement.csv``, ``ranks.csv``, ``importance.csv``,
``table.tex``, ``report.md`` and the figures ``performance_profile.png``,
``probability_of_improvement.png`` and ``importance.png``.
docs/results.md says what every number means.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cartq_jax import _files, stats
from cartq_jax.sweep import labels as labels_lib
from cartq_jax.sweep import results as results_lib
from cartq_jax.sweep.results import ResultsError

if TYPE_CHECKING:
    import pandas as pd

ANALYSIS_DIR = "analysis"
"""The sub-folder :func:`analyze` writes."""
REPS = 2000
"""Bootstrap resamples of every CI."""
CONFIDENCE = 0.95
TOP = 16
"""At most this many configurations (the best by final IQM) are compared pairwise and ranked."""
PROFILES = 8
"""At most this many configurations are drawn in the performance profile."""
RANKED = 8
"""At most this many configurations (the best by IQM) are ranked against each other."""
TAUS = 101
"""Thresholds of the performance profile, from 0 to the optimality target."""


@dataclasses.dataclass(frozen=True)
class Trials:
    """What the importance is computed from: one trial per configuration (or
    sampled trial), its hyperparameters and its score.

    Attributes:
        params: Per trial, ``{hyperparameter: value}`` (numbers or labels).
        distributions: Per hyperparameter, an Optuna distribution.
        values: Per trial, the score (higher is better).
        score: What ``values`` are, in words.
        fixed: Hyperparameters the folder has but does not vary (no importance).
    """

    params: list[dict[str, Any]]
    distributions: dict[str, Any]
    values: list[float]
    score: str
    fixed: list[str]


@dataclasses.dataclass(frozen=True)
class Subject:
    """A results folder, read for analysis.

    Attributes:
        path: The folder.
        kind: ``"grid"``, ``"search"`` (halving, Hyperband, ASHA, Optuna) or ``"pbt"``.
        configs: ``(K,)`` identifiers of the configurations compared.
        labels: ``(K,)`` a short label per configuration.
        scores: ``(K, seeds)`` final ``window``-episode mean return per seed.
        window: The rolling window, in episodes.
        target: The optimality gap's target: the most an episode can return
            (``max_episode_steps``).
        seed: The master seed (it seeds every bootstrap).
        source: Where ``scores`` come from, in words.
        trials: What the importance is computed from; None: nothing to compute it from.
        note: Why there is no importance, when ``trials`` is None.
        extra: More sentences for ``report.md`` (e.g. PBT's held-out replay).
    """

    path: Path
    kind: str
    configs: list[int]
    labels: list[str]
    scores: np.ndarray
    window: int
    target: float
    seed: int
    source: str
    trials: Trials | None
    note: str = ""
    extra: str = ""


@dataclasses.dataclass(frozen=True)
class Analysis:
    """What :func:`analyze` computed and wrote.

    Attributes:
        subject: The folder read.
        aggregates: One row per configuration (``aggregates.csv``), best IQM first.
        improvement: One row per ordered pair of the compared configurations
            (``probability_of_improvement.csv``).
        ranks: One row per configuration and rank (``ranks.csv``), for the
            :data:`RANKED` best.
        importance: One row per varied hyperparameter (``importance.csv``).
        files: The files written.
    """

    subject: Subject
    aggregates: Any
    improvement: Any
    ranks: Any
    importance: Any
    files: list[Path]


# ------------------------------------------------------------------- reading


def check_folder(path: str | Path, *, overwrite: bool = False) -> Path:
    """``path`` if it is a finished results folder that may be analysed.

    Raises:
        ResultsError: not a results folder, still running, or (without
            ``overwrite``) already holding ``analysis/``.
    """
    path = Path(path)
    if not path.is_dir():
        raise ResultsError(f"{path}: not a results folder (no such folder)")
    if (path / results_lib.CHECKPOINT_DIR).exists() and not (path / "metadata.json").exists():
        raise ResultsError(f"{path}: still running (it has checkpoint/ and no metadata.json); analyze it once it ends")
    if not (path / "config.toml").is_file() or not (path / "metadata.json").is_file():
        raise ResultsError(f"{path}: not a results folder (no config.toml and metadata.json)")
    if (path / ANALYSIS_DIR).exists() and not overwrite:
        raise ResultsError(f"{path / ANALYSIS_DIR} already exists (pass --overwrite to replace it)")
    return path


def load(path: str | Path) -> Subject:
    """Read a finished results folder of any kind for :func:`analyze`.

    Raises:
        ResultsError: naming the folder and what is missing or unreadable.
    """
    path = Path(path)
    if (path / "lineage.csv").is_file():
        return _load_pbt(path)
    if (path / "results.nc").is_file():
        return _load_grid(path)
    if (path / "search.csv").is_file() and (path / "heldout").is_dir():
        return _load_search(path)
    raise ResultsError(f"{path}: not a results folder (no results.nc, and no search.csv with heldout/)")


def _load_grid(path: Path) -> Subject:
    results = results_lib.open_results(path)
    config = results.config
    scores = results.dataset["final_mean"].values.astype(np.float64)  # (configs, seeds)
    return Subject(
        path=path,
        kind="grid",
        configs=[int(c) for c in results.dataset["config"].values],
        labels=results.labels(),
        scores=scores,
        window=config.run.window,
        target=float(config.run.max_episode_steps),
        seed=config.run.seed,
        source=f"`results.nc`'s `final_mean`: each seed's mean return over its last {config.run.window} episodes",
        **_grid_trials(config, results.expanded(), stats.iqm(scores, axis=1), "IQM over seeds of the final mean"),
    )


def _grid_trials(config, expanded: list[dict[str, Any]], values, score: str) -> dict[str, Any]:
    """The importance inputs of a grid: every ``[grid]`` axis, numbers as
    numbers and everything else (schedules, discretizers, flags) as labels."""
    keys = ("bins", "bounds", "tilings", "edges")
    axes = [a for a, v in config.grid.items() if len(v) > 1]
    fixed = [a for a, v in config.grid.items() if len(v) <= 1]
    params: list[dict[str, Any]] = [{} for _ in expanded]
    distributions = {}
    for axis in axes:
        if axis == "discretizer":
            raw = [tuple(json.dumps(c[k]) for k in keys) for c in expanded]
            names = {
                v: labels_lib.describe_representation(c, with_bounds=True) for v, c in zip(raw, expanded, strict=True)
            }
            if len(set(names.values())) < len(names):  # two entries that read alike stay two categories
                names = {v: f"{name} #{i}" for i, (v, name) in enumerate(names.items())}
            column: list[Any] = [names[v] for v in raw]
        else:
            column = [c[axis] for c in expanded]
        numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in column)
        if not numeric and axis != "discretizer":
            column = [labels_lib.describe_value(axis, v) for v in column]
        distributions[axis] = _distribution(column, numeric)
        for p, v in zip(params, column, strict=True):
            p[axis] = float(v) if numeric else v
    trials = Trials(params, distributions, [float(v) for v in values], score, fixed)
    return {"trials": trials if axes else None, "note": "" if axes else "the grid varies no hyperparameter"}


def _distribution(column: Sequence[Any], numeric: bool):
    import optuna

    if numeric:
        low, high = float(min(column)), float(max(column))
        return optuna.distributions.FloatDistribution(low, high)
    return optuna.distributions.CategoricalDistribution(sorted({str(v) for v in column}))


def _load_search(path: Path) -> Subject:
    import pandas as pd

    from cartq_jax.sweep.config import expand, load_config

    heldout = results_lib.open_results(path / "heldout")
    try:
        config = load_config(path / "config.toml")
        table = pd.read_csv(path / "search.csv", dtype=str)
        meta = json.loads((path / "metadata.json").read_text(encoding="utf-8"))
    except (OSError, ValueError, KeyError) as exc:
        raise ResultsError(f"{path}: cannot read ({str(exc).splitlines()[0] if str(exc) else exc!r})") from None
    winner = int(meta.get("winner", 0)) if not isinstance(meta.get("winner"), dict) else 0
    rows = table[table["config"].astype(int) == winner] if "config" in table else table.iloc[:0]
    label = str(rows["label"].iloc[0]) if len(rows) and "label" in rows else heldout.labels()[0]
    run = heldout.config.run
    method = (meta.get("search") or {}).get("method", "search")
    subject = {
        "path": path,
        "kind": "search",
        "configs": [winner],
        "labels": [f"{label} (held-out)"],
        "scores": heldout.dataset["final_mean"].values.astype(np.float64).reshape(1, -1),
        "window": run.window,
        "target": float(run.max_episode_steps),
        "seed": run.seed,
        "source": (
            f"the {method} winner's retraining on {run.seeds} held-out seeds (`heldout/results.nc`'s "
            f"`final_mean`, the mean return over the last {run.window} episodes)"
        ),
    }
    columns = sorted((c for c in table.columns if c.startswith("score_at_")), key=lambda c: int(c.split("_")[-1]))
    values = pd.DataFrame({c: pd.to_numeric(table[c], errors="coerce") for c in columns})
    complete = [c for c in columns if values[c].notna().all()]
    if not complete:
        return Subject(**subject, trials=None, note="search.csv has no score that every configuration reached")
    deepest = complete[-1]
    score = f"the search's {config.search.metric} over tuning seeds at {deepest.split('_')[-1]} episodes"
    scores = values[deepest].to_numpy(dtype=np.float64)
    if config.space and (path / "study.db").is_file():
        trials = _study_trials(path / "study.db", int(deepest.split("_")[-1]), score, config)
        return Subject(**subject, trials=trials, note="" if trials else "study.db holds no finished trial")
    if config.space:
        return Subject(**subject, trials=None, note="no study.db to read the sampled hyperparameters from")
    found = _grid_trials(config, [expand(config)[int(c)] for c in table["config"]], scores, score)
    return Subject(**subject, **found)


def _study_trials(db: Path, step: int, score: str, config) -> Trials | None:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        study = optuna.load_study(study_name="cartq_jax", storage=f"sqlite:///{db}")
    except Exception as exc:  # a corrupt or foreign database: report it, do not crash
        raise ResultsError(f"{db}: not a readable Optuna study ({type(exc).__name__})") from None
    params, values = [], []
    for trial in study.get_trials(deepcopy=False):
        value = trial.intermediate_values.get(step, trial.value)
        if value is None or not math.isfinite(value) or not trial.params:
            continue
        params.append(dict(trial.params))
        values.append(float(value))
    if not params:
        return None
    distributions = {}
    for trial in study.get_trials(deepcopy=False):
        distributions.update(trial.distributions)
    varied = {k: d for k, d in distributions.items() if not d.single()}
    searched = {k.split(".")[0] for k in varied} | set(config.space)
    if searched & {"bins", "discretizer"}:
        searched |= {"bins", "discretizer"}
    fixed = [a for a, v in config.grid.items() if len(v) <= 1 and a not in searched]
    params = [{k: v for k, v in p.items() if k in varied} for p in params]
    return Trials(params, varied, values, score, fixed)


def _load_pbt(path: Path) -> Subject:
    import pandas as pd
    import xarray as xr

    from cartq_jax.sweep.config import load_config

    try:
        config = load_config(path / "config.toml")
        ds = xr.load_dataset(path / "results.nc", engine="h5netcdf")
        table = pd.read_csv(path / "search.csv")
    except (OSError, ValueError, KeyError) as exc:
        raise ResultsError(f"{path}: cannot read ({str(exc).splitlines()[0] if str(exc) else exc!r})") from None
    if "returns" not in ds or "member" not in ds["returns"].dims:
        raise ResultsError(f"{path}: results.nc is not a PBT population's (no returns over member x seed)")
    window = config.run.window
    returns = ds["returns"].values.astype(np.float64)  # (members, seeds, episodes), NaN past the last
    count = np.isfinite(returns).sum(axis=-1)  # (members, seeds)
    # Each agent's last `window` recorded episodes.
    position = np.cumsum(np.isfinite(returns), axis=-1)
    last = np.isfinite(returns) & (position > (count - window)[..., None])
    with np.errstate(invalid="ignore"):
        scores = np.where(last, returns, 0.0).sum(axis=-1) / last.sum(axis=-1)
    scores = np.where(np.isfinite(scores), scores, 0.0)
    members = [int(m) for m in range(returns.shape[0])]
    winner = int(ds.attrs.get("winner", -1))
    labels = [f"member {m}" + (" (winner)" if m == winner else "") for m in members]
    names = [c for c in table.columns if c not in ("member", "score", "agent_steps")]
    params: list[dict[str, Any]] = [{} for _ in range(len(table))]
    distributions, fixed = {}, []
    for name in names:
        column = table[name].tolist()
        numeric = bool(pd.api.types.is_numeric_dtype(table[name]))
        if len({str(v) for v in column}) < 2:
            fixed.append(name)
            continue
        distributions[name] = _distribution(column, numeric)
        for p, v in zip(params, column, strict=True):
            p[name] = float(v) if numeric else str(v)
    trials = Trials(params, distributions, [float(v) for v in table["score"]], "each member's final PBT score", fixed)
    return Subject(
        path=path,
        kind="pbt",
        configs=members,
        labels=labels,
        scores=scores,
        window=window,
        target=float(config.run.max_episode_steps),
        seed=config.run.seed,
        source=f"each member's mean training return over its last {window} episodes (`results.nc`'s `returns`)",
        trials=trials if distributions else None,
        note="" if distributions else "the members' final hyperparameters do not differ",
        extra=_heldout_sentence(ds, winner, config.run.seed),
    )


def _heldout_sentence(ds, winner: int, seed: int) -> str:
    """PBT's held-out replay of the winner's schedule, in one sentence ("" without one)."""
    if "heldout_final_mean" not in ds:
        return ""
    finals = ds["heldout_final_mean"].values.astype(np.float64).reshape(-1)  # (heldout seeds,)
    finals = finals[np.isfinite(finals)]
    if finals.size == 0:
        return ""
    point, low, high = stats.iqm_with_ci(finals, reps=REPS, confidence=CONFIDENCE, seed=seed)
    return (
        f"The winner's (member {winner}) schedule, replayed from scratch on {finals.size} held-out seeds, "
        f"scores an IQM of {_ci(point, low, high)} (`results.nc`'s `heldout_final_mean`); the members' own "
        "scores below are on the tuning seeds the search selected on, so they are optimistic."
    )


# ---------------------------------------------------------------- statistics


def aggregate_table(subject: Subject, reps: int = REPS) -> pd.DataFrame:
    """One row per configuration: median, IQM, mean and optimality gap over
    seeds of the final mean, each with its CI; best IQM first (ties: first
    configuration). The median, IQM and mean use :func:`cartq_jax.stats.summarize`
    with the run's seed, so they equal ``stats.csv`` where the folder has one."""
    import pandas as pd

    rows = []
    for c, label, scores in zip(subject.configs, subject.labels, subject.scores, strict=True):
        summary = stats.summarize(scores, np.full(scores.shape, np.nan), reps=reps, seed=subject.seed)
        rng = np.random.default_rng(np.random.SeedSequence([subject.seed, 1]))
        gap = stats.optimality_gap(scores, subject.target, reps=reps, confidence=CONFIDENCE, rng=rng)
        row: dict[str, Any] = {"config": c, "label": label, "seeds": scores.size}
        for name in ("median", "iqm", "mean"):
            row[name] = summary[f"final_{name}"]
            row[f"{name}_ci_low"], row[f"{name}_ci_high"] = (
                summary[f"final_{name}_ci_low"],
                summary[f"final_{name}_ci_high"],
            )
        row["optimality_gap"], row["optimality_gap_ci_low"], row["optimality_gap_ci_high"] = gap
        rows.append(row)
    table = pd.DataFrame(rows)
    return table.sort_values("iqm", ascending=False, kind="stable").reset_index(drop=True)


def top_configs(aggregates: pd.DataFrame, top: int = TOP) -> list[int]:
    """Row indices into the subject (positions, not identifiers) of the best
    ``top`` configurations by IQM."""
    return [int(i) for i in aggregates["position"].to_numpy()[:top]]


def improvement_table(
    subject: Subject, positions: list[int], reps: int = REPS
) -> tuple[pd.DataFrame, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Every ordered pair of ``positions``: ``P(X > Y)`` with its CI; also the
    ``(K, K)`` matrices (probability, low, high) in ``positions`` order."""
    import pandas as pd

    rng = np.random.default_rng(np.random.SeedSequence([subject.seed, 2]))
    p, low, high = stats.probability_of_improvement_matrix(
        [subject.scores[i] for i in positions], reps=reps, confidence=CONFIDENCE, rng=rng
    )
    rows = [
        {
            "config_x": subject.configs[a],
            "config_y": subject.configs[b],
            "probability": p[i, j],
            "ci_low": low[i, j],
            "ci_high": high[i, j],
        }
        for i, a in enumerate(positions)
        for j, b in enumerate(positions)
        if i != j
    ]
    return pd.DataFrame(rows, columns=["config_x", "config_y", "probability", "ci_low", "ci_high"]), (p, low, high)


def rank_table(subject: Subject, positions: list[int], reps: int = REPS) -> pd.DataFrame:
    """The probability of each rank (1 = best) of each of ``positions``."""
    import pandas as pd

    rng = np.random.default_rng(np.random.SeedSequence([subject.seed, 3]))
    p, low, high = stats.rank_distribution(
        [subject.scores[i] for i in positions], reps=reps, confidence=CONFIDENCE, rng=rng
    )
    rows = [
        {
            "config": subject.configs[a],
            "rank": r + 1,
            "probability": p[i, r],
            "ci_low": low[i, r],
            "ci_high": high[i, r],
        }
        for i, a in enumerate(positions)
        for r in range(len(positions))
    ]
    return pd.DataFrame(rows, columns=["config", "rank", "probability", "ci_low", "ci_high"])


def importance_table(trials: Trials | None) -> pd.DataFrame:
    """PED-ANOVA importance (Optuna's ``PedAnovaImportanceEvaluator``,
    normalised to sum to 1) of each varied hyperparameter, most important
    first; empty when there is nothing to compute it from.

    The top quantile is ``max(0.1, 5 / trials)`` (at most 0.5), so that at
    least five trials form it, as Optuna's documentation advises; with fewer
    than four trials there is no importance."""
    import optuna
    import pandas as pd

    empty = pd.DataFrame({"hyperparameter": [], "importance": []})
    if trials is None or len(trials.values) < 4 or not trials.distributions:
        return empty
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(direction="maximize")
    study.add_trials(
        [
            optuna.trial.create_trial(params=p, distributions=trials.distributions, value=v)
            for p, v in zip(trials.params, trials.values, strict=True)
        ]
    )
    quantile = min(0.5, max(0.1, 5 / len(trials.values)))
    evaluator = optuna.importance.PedAnovaImportanceEvaluator(target_quantile=quantile)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        found = optuna.importance.get_param_importances(study, evaluator=evaluator, normalize=True)
    names = sorted(trials.distributions, key=lambda k: (-found.get(k, 0.0), k))
    return pd.DataFrame({"hyperparameter": names, "importance": [float(found.get(k, 0.0)) for k in names]})


# ------------------------------------------------------------------- writing


def analyze(
    path: str | Path | results_lib.Results, *, overwrite: bool = False, reps: int = REPS, top: int = TOP
) -> Analysis:
    """Analyse the finished results folder ``path`` and write ``path/analysis/``
    (``python -m experiments.analyze``; ``cartq_jax.analyze``).

    Args:
        path: A grid, search or PBT results folder, or a grid's
            :class:`~cartq_jax.sweep.results.Results`.
        overwrite: Replace an existing ``analysis/``.
        reps: Bootstrap resamples of every CI (>= 1).
        top: Configurations compared pairwise (the best by IQM); the best :data:`RANKED` of them are ranked.

    Raises:
        ResultsError: bad input (see :func:`check_folder` and :func:`load`).
    """
    if isinstance(path, results_lib.Results):
        path = path.path
    if int(reps) != reps or reps < 1:
        raise ResultsError(f"reps must be a positive integer, got {reps}")
    if int(top) != top or top < 1:
        raise ResultsError(f"top must be a positive integer, got {top}")
    path = check_folder(path, overwrite=overwrite)
    subject = load(path)
    aggregates = aggregate_table(subject, reps)
    position_of = {c: i for i, c in enumerate(subject.configs)}
    aggregates.insert(0, "position", [position_of[c] for c in aggregates["config"]])
    positions = top_configs(aggregates, top)
    improvement, matrix = improvement_table(subject, positions, reps)
    ranks = rank_table(subject, positions[:RANKED], reps)
    importance = importance_table(subject.trials)

    # Written into a fresh folder beside it, then moved into place: a reader sees the old
    # analysis/ or the whole new one, never a mix.
    out = path / ANALYSIS_DIR
    try:
        staging = Path(tempfile.mkdtemp(prefix=f".{ANALYSIS_DIR}.", dir=path))
    except OSError as exc:
        raise ResultsError(f"{path}: cannot write {ANALYSIS_DIR}/ there ({exc.strerror})") from None
    try:
        shown = aggregates.drop(columns="position")
        written = [
            _files.write_text(staging / "aggregates.csv", _csv(shown)),
            _files.write_text(staging / "probability_of_improvement.csv", _csv(improvement)),
            _files.write_text(staging / "ranks.csv", _csv(ranks)),
            _files.write_text(staging / "importance.csv", _csv(importance)),
            _files.write_text(staging / "table.tex", latex_table(subject, shown)),
        ]
        written += _figures(staging, subject, positions, matrix, importance, reps)
        analysis = Analysis(subject, shown, improvement, ranks, importance, [])
        written.append(_files.write_text(staging / "report.md", report(analysis, positions, matrix)))
        os.chmod(staging, 0o755)
        if out.is_dir() and not out.is_symlink():
            shutil.rmtree(out)
        elif out.exists() or out.is_symlink():
            out.unlink()
        staging.rename(out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return dataclasses.replace(analysis, files=[out / f.name for f in written])


def _csv(table) -> str:
    return table.to_csv(index=False, lineterminator="\n", float_format="%.10g")


def _latex_escape(text: str) -> str:
    table = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_"}
    table.update({"{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}"})
    text = "".join(table.get(ch, ch) for ch in text)
    for symbol, macro in (("α", r"$\alpha$"), ("ε", r"$\varepsilon$"), ("γ", r"$\gamma$"), ("λ", r"$\lambda$")):
        text = text.replace(symbol, macro)
    for symbol, macro in (("τ", r"$\tau$"), ("·", r"$\cdot$"), ("±", r"$\pm$"), ("×", r"$\times$")):
        text = text.replace(symbol, macro)
    return text


def latex_table(subject: Subject, aggregates: pd.DataFrame) -> str:
    """``table.tex``: a booktabs table of the aggregates (needs ``\\usepackage{booktabs}``)."""
    seeds = subject.scores.shape[1]
    lines = [
        "% Generated by python -m experiments.analyze; needs \\usepackage{booktabs}.",
        "\\begin{table}[t]",
        "\\centering",
        "\\small",
        "\\begin{tabular}{rlrrrr}",
        "\\toprule",
        "Config & Hyperparameters & Median & IQM & Mean & Optimality gap \\\\",
        "\\midrule",
    ]
    best = {n: aggregates[n].max() for n in ("median", "iqm", "mean")}
    best["optimality_gap"] = aggregates["optimality_gap"].min()
    for _, row in aggregates.iterrows():
        cells = []
        for name in ("median", "iqm", "mean", "optimality_gap"):
            value = f"{row[name]:.1f}"
            if math.isclose(row[name], best[name]) and len(aggregates) > 1:
                value = f"\\textbf{{{value}}}"
            cells.append(f"{value} [{row[f'{name}_ci_low']:.1f}, {row[f'{name}_ci_high']:.1f}]")
        lines.append(f"{row['config']} & {_latex_escape(str(row['label']))} & " + " & ".join(cells) + " \\\\")
    lines += [
        "\\bottomrule",
        "\\end{tabular}",
        (
            f"\\caption{{Final {subject.window}-episode mean return over {seeds} seeds per configuration: "
            f"median, interquartile mean (IQM), mean and optimality gap (target {subject.target:g}), "
            f"with {CONFIDENCE:.0%} stratified percentile-bootstrap confidence intervals ({REPS} resamples; "
            "Agarwal et al., 2021). Best value of each column in bold.}"
        ),
        "\\label{tab:cartq-aggregates}",
        "\\end{table}",
        "",
    ]
    return "\n".join(lines)


def _figures(out: Path, subject: Subject, positions, matrix, importance, reps: int) -> list[Path]:
    from cartq_jax.sweep import plots

    files = []
    # Performance profile: the best PROFILES configurations.
    taus = np.linspace(0.0, subject.target, TAUS)
    fig = plots.new_figure(9.0, 5.0)
    ax = fig.add_subplot()
    for rank, i in enumerate(positions[:PROFILES]):
        rng = np.random.default_rng(np.random.SeedSequence([subject.seed, 4, i]))
        profile, low, high = stats.performance_profile(
            subject.scores[i], taus, reps=reps, confidence=CONFIDENCE, rng=rng
        )
        ax.plot(taus, profile, color=f"C{rank}", lw=1.8, label=f"[{subject.configs[i]}] {subject.labels[i]}")
        ax.fill_between(taus, low, high, color=f"C{rank}", alpha=0.15, lw=0)
    ax.set_xlabel(f"final {subject.window}-episode mean return τ")
    ax.set_ylabel("fraction of seeds with score > τ")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(f"Performance profiles (score distributions) with {CONFIDENCE:.0%} bootstrap bands", fontsize=10)
    fig.legend(fontsize=7, loc="outside lower center", ncols=1)
    files.append(plots.save(fig, out / "performance_profile.png"))

    # Probability of improvement as a matrix.
    p, low, high = matrix
    k = len(positions)
    size = max(4.0, 0.55 * k + 2.5)
    fig = plots.new_figure(size + 1.0, size)
    ax = fig.add_subplot()
    shown = np.where(np.eye(k, dtype=bool), np.nan, p)
    image = ax.imshow(shown, cmap="RdBu", vmin=0.0, vmax=1.0)
    for i in range(k):
        for j in range(k):
            if i == j:
                continue
            distinct = not (low[i, j] <= 0.5 <= high[i, j])
            ax.text(j, i, f"{p[i, j]:.2f}" + ("*" if distinct else ""), ha="center", va="center", fontsize=7)
    ticks = [f"[{subject.configs[i]}]" for i in positions]
    ax.set_xticks(range(k), ticks, rotation=90, fontsize=7)
    ax.set_yticks(range(k), ticks, fontsize=7)
    ax.set_xlabel("configuration Y")
    ax.set_ylabel("configuration X")
    title = "P(X > Y) over seeds; * : the 95% CI excludes 0.5" if k > 1 else "one configuration: no pairs"
    ax.set_title(title, fontsize=10)
    fig.colorbar(image, ax=ax, shrink=0.8)
    files.append(plots.save(fig, out / "probability_of_improvement.png"))

    # Importance.
    fig = plots.new_figure(7.0, max(2.5, 0.45 * len(importance) + 1.5))
    ax = fig.add_subplot()
    if len(importance):
        names = importance["hyperparameter"].tolist()[::-1]
        ax.barh(names, importance["importance"].to_numpy()[::-1], color="tab:blue")
        ax.set_xlabel("importance (PED-ANOVA, normalised)")
        ax.set_xlim(0, 1)
    else:
        ax.text(0.5, 0.5, subject.note or "no hyperparameter importance", ha="center", va="center")
        ax.set_axis_off()
    ax.set_title("Hyperparameter importance" + (f": {subject.trials.score}" if subject.trials else ""), fontsize=10)
    files.append(plots.save(fig, out / "importance.png"))
    return files


def _ci(value: float, low: float, high: float) -> str:
    return f"{value:.1f} [{low:.1f}, {high:.1f}]"


def report(analysis: Analysis, positions: list[int], matrix: tuple[np.ndarray, ...]) -> str:
    """``report.md``: what the analysis says, in sentences."""
    lines = _report_aggregates(analysis)
    lines += _report_improvement(analysis.subject, positions, matrix)
    lines += _report_ranks(analysis, positions)
    lines += _report_profile(analysis.subject, positions)
    lines += _report_importance(analysis)
    return "\n".join(lines)


def _report_aggregates(analysis: Analysis) -> list[str]:
    """The report's title, what was analysed, and the best configurations' aggregates."""
    s, agg = analysis.subject, analysis.aggregates
    k, seeds = len(s.configs), s.scores.shape[1]
    best = agg.iloc[0]
    unit = "member" if s.kind == "pbt" else "configuration"
    kind = {"grid": "grid sweep", "search": "search", "pbt": "population-based training run"}[s.kind]
    lines = [
        f"# Analysis of {s.path.name}",
        "",
        f"A {kind}: {k} {unit}{'s' * (k != 1)} × {seeds} seeds. Each seed's score is {s.source}."
        + (f" {s.extra}" if s.extra else ""),
        f"Every interval is a {CONFIDENCE:.0%} stratified percentile-bootstrap CI ({REPS} resamples of the seeds,",
        "Agarwal et al. 2021, as the rliable library computes them); docs/results.md explains each number.",
        "",
        "## Aggregates (`aggregates.csv`, `table.tex`)",
        "",
        f"The best configuration by IQM is [{best['config']}] {best['label']}: IQM "
        f"{_ci(best['iqm'], best['iqm_ci_low'], best['iqm_ci_high'])}, median "
        f"{_ci(best['median'], best['median_ci_low'], best['median_ci_high'])}, mean "
        f"{_ci(best['mean'], best['mean_ci_low'], best['mean_ci_high'])}.",
        f"Its optimality gap, how far its seeds fall short of {s.target:g} on average (scores above count as "
        f"{s.target:g}), is {_ci(*(best[f'optimality_gap{e}'] for e in ('', '_ci_low', '_ci_high')))}.",
    ]
    if k > 1:
        second = agg.iloc[1]
        lines.append(
            f"The runner-up is [{second['config']}] {second['label']} with IQM "
            f"{_ci(second['iqm'], second['iqm_ci_low'], second['iqm_ci_high'])}."
        )
    lines.append("")
    return lines


def _report_improvement(s: Subject, positions: list[int], matrix: tuple[np.ndarray, ...]) -> list[str]:
    """The probability-of-improvement section: the best against the others, and all pairs."""
    k = len(s.configs)
    p, low, high = matrix
    lines = ["## Probability of improvement (`probability_of_improvement.csv`, `.png`)", ""]
    if len(positions) < 2:
        lines += ["Only one configuration: there is nothing to compare.", ""]
    else:
        chosen = "every configuration" if len(positions) == k else f"the {len(positions)} best by IQM"
        lines.append(
            f"P(X > Y) is the probability that a seed of X scores higher than a seed of Y (ties count half), over "
            f"{chosen}. A pair is indistinguishable when the CI of P(X > Y) contains 0.5."
        )
        i = 0
        others = range(1, len(positions))
        beaten = [j for j in others if not (low[i, j] <= 0.5 <= high[i, j])]
        tied = [j for j in others if low[i, j] <= 0.5 <= high[i, j]]
        head = f"[{s.configs[positions[0]]}]"
        if tied:
            names = ", ".join(
                f"[{s.configs[positions[j]]}] (P = {p[i, j]:.2f} [{low[i, j]:.2f}, {high[i, j]:.2f}])" for j in tied
            )
            lines.append(f"These seeds cannot tell the best, {head}, from {names}.")
        if beaten:
            lines.append(
                f"{head} is better than {len(beaten)} of the other {len(positions) - 1}: the CI of P({head} > Y) "
                "lies above 0.5."
            )
        pairs = len(positions) * (len(positions) - 1) // 2
        apart = sum(
            not (low[a, b] <= 0.5 <= high[a, b]) for a in range(len(positions)) for b in range(a + 1, len(positions))
        )
        lines += [f"Of all {pairs} pairs: {apart} distinguishable, {pairs - apart} not.", ""]
    return lines


def _report_ranks(analysis: Analysis, positions: list[int]) -> list[str]:
    """The ranks section (none with fewer than two configurations)."""
    lines: list[str] = []
    ranks = analysis.ranks
    if len(positions) >= 2:
        first = ranks[ranks["rank"] == 1].sort_values("probability", ascending=False, kind="stable").iloc[0]
        lines += [
            "## Ranks (`ranks.csv`)",
            "",
            f"Drawing one seed of each of the {min(RANKED, len(positions))} best configurations, the probability "
            "of each rank (1 = best, ties broken at random).",
            f"[{int(first['config'])}] is most often first: P(rank 1) = {first['probability']:.2f} "
            f"[{first['ci_low']:.2f}, {first['ci_high']:.2f}].",
            "",
        ]
    return lines


def _report_profile(s: Subject, positions: list[int]) -> list[str]:
    """The performance-profile section."""
    lines = ["## Performance profile (`performance_profile.png`)", ""]
    lines.append(
        f"For every τ from 0 to {s.target:g}: the fraction of seeds whose score exceeds τ, for "
        + (
            "the one configuration"
            if len(positions) == 1
            else f"the best {min(PROFILES, len(positions))} configurations"
        )
        + ", with pointwise CI bands. A curve that lies above another "
        "everywhere is better at every level of performance, not only on average."
    )
    return lines


def _report_importance(analysis: Analysis) -> list[str]:
    """The hyperparameter-importance section."""
    s = analysis.subject
    lines = ["", "## Hyperparameter importance (`importance.csv`, `importance.png`)", ""]
    imp = analysis.importance
    if len(imp):
        top = imp.iloc[0]
        lines.append(
            f"PED-ANOVA (Optuna) on {s.trials.score}, over {len(s.trials.values)} trials: "
            + ", ".join(f"{r.hyperparameter} {r.importance:.2f}" for r in imp.itertuples())
            + f". The most important is {top['hyperparameter']}: the top trials' values of it differ most from all"
            " trials' values."
        )
    else:
        lines.append(f"No importance: {s.note or 'fewer than four trials'}.")
    if s.trials is not None and s.trials.fixed:
        lines.append(f"Not varied (one value each), so without importance: {', '.join(s.trials.fixed)}.")
    lines.append("")
    return lines
