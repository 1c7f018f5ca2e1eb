"""Optuna's samplers and pruners over the compiled batch, as a
:class:`~cartq_jax.engine.scheduler.Scheduler` of the streaming engine.

``[search] method = "optuna"`` asks Optuna (ask-and-tell) for a configuration
whenever slots free up and nothing else waits for them, so the whole
population trains together in one compiled program instead of one process per
trial. A trial is one configuration drawn from ``[space]``, trained on the
tuning seeds; its seeds always move together, and its score is ``metric``
(IQM, mean or median) over the seeds of their rung scores
(:meth:`~cartq_jax.engine.scheduler.Stop.rung_score`: ``rung_metric`` below
``max_episodes``, the rolling mean return at it).

* ``pruner = "none"``: every trial trains to ``max_episodes`` and is told its
  final score.
* ``pruner = "halving"`` / ``"hyperband"``: Optuna's
  ``SuccessiveHalvingPruner(min_resource=min_episodes,
  reduction_factor=η)`` / ``HyperbandPruner(min_resource, max_resource=
  max_episodes, reduction_factor=η)``. A trial's seeds pause at every rung
  ``r·η^k`` below ``R``; there the trial reports its score
  (``trial.report(score, step=episodes)``) and asks ``trial.should_prune()``:
  a pruned trial is told ``PRUNED`` and its agents are dropped, the others
  resume exactly where they paused.

Reproducibility: the sampler is seeded from ``[run] seed``, and the rounds run
in lockstep, so the order in which trials report, and so every trial the
sampler asks for, is the same on every run of the same layout (slots per
device, workers, chunk size); like ASHA, a different layout can ask for other
trials. A resumed search continues bit for bit: the checkpoint holds the study
and the pickled sampler (Optuna's own advice for resuming a seeded sampler).

The study is kept in memory while the search runs, and written to
``study.db`` (SQLite, one Optuna trial per configuration, readable by
``optuna-dashboard sqlite:///<results>/study.db``) at every checkpoint where it
changed and at the end: a snapshot of the study, written in a background
thread into a temporary file that is then renamed. The database on disk is
always the study of a checkpoint, with no trial half-recorded.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cartq_jax import _files
from cartq_jax.engine.scheduler import SeedGroups, Stop, Work
from cartq_jax.hparams import HParams
from cartq_jax.sweep import halving
from cartq_jax.sweep.config import Choices, Range, SweepConfig, space_params

if TYPE_CHECKING:  # Optuna is imported when a search starts, not with cartq_jax
    import optuna

STUDY_NAME = "cartq_jax"
"""Name of the study in ``study.db``."""

STUDY_FILE = "study.db"

REPORT_ORDER = "report_order"
"""User attribute of every trial in ``study.db``: for each of its reports, in
step order, its place (from 0) among all the reports the study received, so
that the pruner's decisions can be replayed in the order they were made."""


def _optuna():
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


def make_sampler(name: str, seed: int) -> optuna.samplers.BaseSampler:
    """Optuna's sampler ``name`` (``tpe``, ``cmaes``, ``random``, ``qmc``) with
    its defaults, seeded with ``seed``."""
    optuna = _optuna()
    samplers = optuna.samplers
    if name == "tpe":
        return samplers.TPESampler(seed=seed)
    if name == "cmaes":
        # Categorical dimensions are sampled independently (randomly), as
        # Optuna does; the warning would repeat for every trial.
        return samplers.CmaEsSampler(seed=seed, warn_independent_sampling=False)
    if name == "random":
        return samplers.RandomSampler(seed=seed)
    if name == "qmc":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return samplers.QMCSampler(seed=seed, warn_independent_sampling=False)
    raise ValueError(f"unknown sampler {name!r}")


def make_pruner(name: str, min_episodes: int, reduction_factor: int, max_episodes: int) -> optuna.pruners.BasePruner:
    """Optuna's pruner for ``[search] pruner`` (``NopPruner`` for ``"none"``)."""
    optuna = _optuna()
    if name == "none":
        return optuna.pruners.NopPruner()
    if name == "halving":
        return optuna.pruners.SuccessiveHalvingPruner(min_resource=min_episodes, reduction_factor=reduction_factor)
    if name == "hyperband":
        return optuna.pruners.HyperbandPruner(
            min_resource=min_episodes, max_resource=max_episodes, reduction_factor=reduction_factor
        )
    raise ValueError(f"unknown pruner {name!r}")


def _choice_label(value: Any) -> Any:
    """A choice as Optuna stores categorical values (None, bool, int, float, str)."""
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return json.dumps(value, separators=(",", ":"))


def suggest(trial: optuna.trial.Trial, space: dict[str, Range | Choices]) -> dict[str, Any]:
    """Draw one configuration of ``space`` (:func:`cartq_jax.sweep.config.space_params`' flat form)
    through Optuna's define-by-run calls; returns the sample :func:`cartq_jax.sweep.config.space_values`
    takes (a choice's own value, not its label)."""
    sample: dict[str, Any] = {}
    for name, dim in space.items():
        if isinstance(dim, Choices):
            labels = [_choice_label(v) for v in dim.values]
            sample[name] = dim.values[labels.index(trial.suggest_categorical(name, labels))]
        elif dim.integer:
            sample[name] = int(trial.suggest_int(name, int(dim.low), int(dim.high), log=dim.log))
        else:
            sample[name] = float(trial.suggest_float(name, dim.low, dim.high, log=dim.log))
    return sample


def sample_space(space: dict[str, Any], count: int, seed: int) -> list[dict[str, Any]]:
    """``count`` configurations of ``space`` drawn at random (Optuna's
    ``RandomSampler`` seeded with ``seed``: uniform, log-uniform on a ``log``
    range), as :func:`suggest` returns them: what a race over ``[space]``
    races, as irace's first iteration samples; the same draws as the first
    ``count`` trials of ``sampler = "random"``."""
    optuna = _optuna()
    study = optuna.create_study(sampler=make_sampler("random", seed), direction="maximize")
    return [suggest(study.ask(), space) for _ in range(count)]


def write_study(trials: Sequence[optuna.trial.FrozenTrial], user_attrs: dict[str, Any], path: Path) -> None:
    """A study of ``trials`` as a fresh SQLite database at ``path``, atomically."""
    optuna = _optuna()
    import sqlalchemy

    with _files.atomic_path(path) as tmp:
        tmp.unlink()  # SQLite makes its own file
        storage = optuna.storages.RDBStorage(f"sqlite:///{tmp}")
        # A fresh file renamed into place when whole (and fsynced then): no
        # journal or per-commit sync is needed while it is written.
        storage.engine.dispose()
        sqlalchemy.event.listen(storage.engine, "connect", _unsynced)
        copy = optuna.create_study(storage=storage, study_name=STUDY_NAME, direction="maximize")
        copy.add_trials(trials)
        for key, value in user_attrs.items():
            copy.set_user_attr(key, value)
        storage.engine.dispose()


class StudyWriter:
    """Writes snapshots of a study to ``study.db`` in a background thread, in
    the order given: Optuna's SQLite storage takes about 15 ms a trial, which
    the search need not wait for (its own thread mostly waits on the workers)."""

    def __init__(self, path: Path):
        import concurrent.futures

        self.path = path
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="study.db")
        self._last = None

    def submit(self, study: optuna.Study) -> None:
        """Queue a write of ``study`` as it is now."""
        snapshot = study.get_trials(deepcopy=True)
        self._last = self._pool.submit(write_study, snapshot, dict(study.user_attrs), self.path)

    def flush(self) -> None:
        """Wait until every queued write is on disk (and raise its error, if any)."""
        if self._last is not None:
            self._last.result()


def _unsynced(connection, _record) -> None:
    connection.execute("PRAGMA synchronous=OFF")
    connection.execute("PRAGMA journal_mode=MEMORY")


@dataclasses.dataclass
class TrialState:
    """One trial (configuration) of the search.

    Attributes:
        number: Optuna's trial number (also the configuration's index).
        sample: What it drew from ``[space]``.
        rung: Index of the rung its seeds train to now.
        scores: Score at every rung reached, by episodes.
        status: ``"running"``, ``"pruned"`` or ``"complete"``.
        arrived: Its agents that reached the current rung.
    """

    number: int
    sample: dict[str, Any]
    rung: int = 0
    scores: dict[int, float] = dataclasses.field(default_factory=dict)
    status: str = "running"
    arrived: list[int] = dataclasses.field(default_factory=list)


class OptunaScheduler(SeedGroups):
    """Optuna's ask-and-tell as a scheduler.

    Args:
        config: The search (its ``[space]``, ``[search]`` and ``[run]``).
        build: One agent's hyperparameters from a sample of ``[space]``.
        study_path: Where ``study.db`` is written (None: nowhere).

    Agent ``t * seeds + s`` is seed ``s`` of trial ``t``.
    """

    STATE = ("study", "trials", "_live", "history", "_reports")
    reactive = True

    def __init__(self, config: SweepConfig, build: Callable[[dict[str, Any]], HParams], study_path: Path | None):
        optuna = _optuna()
        s, run = config.search, config.run
        super().__init__(run.seeds, s.metric, halving.METRICS[s.metric], s.rung_metric)
        self.space, self.build, self.study_path = space_params(config), build, study_path
        self.trials_wanted = s.trials
        self.budget = s.agent_steps
        self.max_episodes = run.max_episodes
        pruned = s.pruner != "none"
        self.ladder = (
            halving.rungs(s.min_episodes, s.reduction_factor, run.max_episodes) if pruned else [run.max_episodes]
        )
        self._pruner = lambda: make_pruner(s.pruner, s.min_episodes, s.reduction_factor, run.max_episodes)
        self.study = optuna.create_study(
            sampler=make_sampler(s.sampler, run.seed),
            pruner=self._pruner(),
            direction="maximize",
            study_name=STUDY_NAME,
        )
        self.study.set_user_attr("metric", s.metric)
        self.study.set_user_attr("seeds", run.seeds)
        self.trials: list[TrialState] = []
        self._live: dict[int, Any] = {}  # trial number -> optuna.trial.Trial, while it runs
        self.history: list[dict[str, Any]] = []
        # Seconds in Optuna (ask and suggest, report, should_prune, tell) and
        # writing study.db, for the overhead the search costs (this session).
        self.overhead_s = {"optuna_ask_tell": 0.0, "optuna_study_db": 0.0}
        self._changes, self._written, self._writer = 0, None, None
        self._reports = 0  # reports the study has received, all trials

    # ------------------------------------------------------------- trials

    def _ask(self) -> None:
        t0 = time.perf_counter()
        trial = self.study.ask()
        sample = suggest(trial, self.space)
        state = TrialState(number=trial.number, sample=sample)
        self.trials.append(state)
        self._live[trial.number] = trial
        hparams = self.build(sample)
        limit = self.ladder[0]
        self.resume(Work(a, limit, hparams) for a in self.agents(trial.number))
        self.overhead_s["optuna_ask_tell"] += time.perf_counter() - t0

    def _reached(self, t: int) -> None:
        """Trial ``t``'s seeds all reached its current rung."""
        optuna = _optuna()
        state = self.trials[t]
        episodes = self.ladder[state.rung]
        state.scores[episodes] = score = self.score(t)
        trial = self._live[t]
        trial.set_user_attr("agent_steps", int(sum(self.last[a].step for a in self.agents(t))))
        self._changes += 1
        finished = state.rung == len(self.ladder) - 1 or all(self.last[a].complete for a in self.agents(t))
        if not finished:
            trial.report(score, step=episodes)
            # The pruners decide on the values reported before: record the order, to replay them.
            trial.set_user_attr(REPORT_ORDER, [*trial.user_attrs.get(REPORT_ORDER, []), self._reports])
            self._reports += 1
            if trial.should_prune():
                state.status = "pruned"
                self.study.tell(trial, state=optuna.trial.TrialState.PRUNED)
                del self._live[t]
                self.stop(self.agents(t))
                return
            state.rung += 1
            state.arrived = []
            # Promotions jump the queue: they are what the pruner is waiting on.
            self.resume([Work(a, self.ladder[state.rung]) for a in self.agents(t)], first=True)
            return
        state.status = "complete"
        value = score if math.isfinite(score) else None
        self.study.tell(trial, value, state=None if value is not None else optuna.trial.TrialState.FAIL)
        del self._live[t]
        best = self.incumbent()
        if best is not None and (not self.history or self.history[-1]["config"] != best):
            self.history.append(
                {
                    "config": best,
                    "episodes": self.max_episodes,
                    "score": self.final_score(best),
                    "agent_steps": self.steps,
                }
            )

    def final_score(self, t: int) -> float:
        """Trial ``t``'s score at ``max_episodes`` (or at the rung where all its seeds ended early)."""
        return self.trials[t].scores.get(self.max_episodes, self.trials[t].scores[max(self.trials[t].scores)])

    def incumbent(self) -> int | None:
        """The best complete trial so far (ties: the lower number)."""
        done = [s.number for s in self.trials if s.status == "complete" and math.isfinite(self.final_score(s.number))]
        if not done:
            return None
        return min(done, key=lambda t: (-self.final_score(t), t))

    def winner(self) -> int:
        """The best complete trial."""
        best = self.incumbent()
        if best is None:
            raise RuntimeError("no trial completed")
        return best

    def samples(self) -> list[dict[str, Any]]:
        """Every trial's sample of ``[space]``, by trial number."""
        return [s.sample for s in self.trials]

    def rows(self) -> list[dict[str, Any]]:
        """``search.csv``'s columns for every trial (besides its hyperparameters)."""
        steps = self.steps_per_config(len(self.trials))
        return [
            {
                "bracket": 0,
                "status": s.status,
                "rung_reached": max(s.scores) if s.scores else 0,
                "agent_steps": int(steps[s.number]),
                **{f"score_at_{e}": s.scores.get(e, float("nan")) for e in self.ladder},
            }
            for s in self.trials
        ]

    def write_study(self, wait: bool = False) -> None:
        """Queue a write of ``study.db`` if the study changed since it was last
        written; ``wait``: until every write is done."""
        if self.study_path is None:
            return
        t0 = time.perf_counter()
        if self._written != self._version():
            if self._writer is None:
                self._writer = StudyWriter(self.study_path)
            self._writer.submit(self.study)
            self._written = self._version()
        if wait and self._writer is not None:
            self._writer.flush()
        self.overhead_s["optuna_study_db"] += time.perf_counter() - t0

    def _version(self) -> tuple[int, int]:
        """Changes to the study so far: trials asked, and reports and tells."""
        return len(self.trials), self._changes

    # ------------------------------------------------------------- decisions

    def fill(self, n: int) -> None:
        while len(self.queue) < n and len(self.trials) < self.trials_wanted and not self._spent():
            self._ask()

    def on_result(self, stop: Stop) -> None:
        t0 = time.perf_counter()
        t = self.arrived(stop, self.trials)
        if t is not None:
            self._reached(t)
        self.overhead_s["optuna_ask_tell"] += time.perf_counter() - t0

    def _spent(self) -> bool:
        return self.budget is not None and self.steps >= self.budget

    def exhausted(self) -> bool:
        return len(self.trials) >= self.trials_wanted or self._spent()

    def checkpoint(self) -> bytes:
        self.write_study()  # the database on disk follows the checkpoints
        return super().checkpoint()
