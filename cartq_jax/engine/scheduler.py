"""One scheduler interface for every sweep: what to train next, and what to do with an agent that stopped.

A :class:`Scheduler` is Ray Tune's ``TrialScheduler`` for streamed slots.
The driver (:func:`cartq_jax.engine.stream.drive`) asks it for work with
:meth:`~Scheduler.take` and reports every agent that stopped (at its
budget, its threshold, or the episode ``limit`` of its work) with
:meth:`~Scheduler.stopped`. For each stop, the scheduler's
:meth:`~Scheduler.on_result` makes one of Ray's three decisions:

* **CONTINUE**: :meth:`~Scheduler.resume` queues more work for the agent
  (the next rung, the next segment of a schedule), from where it stopped;
* **PAUSE**: do nothing: the driver keeps its state until a later decision
  (when the rest of its rung has arrived);
* **STOP**: :meth:`~Scheduler.stop` drops it: it is never resumed.

A decision may name other agents than the one that stopped (a rung that
fills promotes or stops a whole bracket), and :meth:`~Scheduler.copy` gives a
paused agent another's learner (PBT's exploit). The base class is the FIFO
scheduler, the grid: every agent once, to its full budget, in index order.
Halving, Hyperband, ASHA, the Optuna samplers, PBT and the replays of
:mod:`cartq_jax.sweep` subclass it and own only their decisions.

**Checkpoints** are one mechanism for every scheduler: the attributes named
in the ``STATE`` of its class and its bases are pickled into the run's
checkpoint (:meth:`~Scheduler.checkpoint`) and set back on a fresh
scheduler built from the same config (:meth:`~Scheduler.restore`). Every
method is called on every process of a multi-process run with the same
arguments, so schedulers must be deterministic.
"""

from __future__ import annotations

import dataclasses
import math
import pickle
from collections.abc import Callable, Iterable, Sequence
from typing import Any, ClassVar

import numpy as np

from cartq_jax.hparams import HParams


@dataclasses.dataclass(frozen=True)
class Work:
    """One stretch of one agent's training.

    Attributes:
        agent: The agent's index in the run.
        limit: Train until this many episodes are done (a rung), at most the
            agent's ``max_episodes``.
        hparams: New hyperparameters of the agent (one agent's, NumPy
            leaves), in force from now on; None keeps its current ones. A
            scheduler that makes up configurations as it goes (a sampler) or
            changes them during training (PBT) sets them. The schedules'
            values of the episode running when an agent paused were fixed
            when the episode before it ended, so a change of ``alpha``,
            ``epsilon`` or ``temperature`` shows from the next episode on.
    """

    agent: int
    limit: int
    hparams: HParams | None = None


@dataclasses.dataclass(frozen=True)
class Stop:
    """An agent that stopped, as its scheduler sees it.

    Attributes:
        agent: The agent's index in the run.
        episode, step: Episodes and environment steps trained so far.
        rolling_mean: Mean return of its last ``min(window, episode)``
            episodes (NaN before the first).
        complete: Its training is over (budget spent, or the threshold
            reached under ``stop_on_threshold``); otherwise it is paused at
            its work's limit and can be resumed.
        mean_return: Mean return of all its episodes so far, the area under
            its learning curve over the episodes (NaN before the first).
    """

    agent: int
    episode: int
    step: int
    rolling_mean: float
    complete: bool
    mean_return: float = math.nan

    def rung_score(self, metric: str) -> float:
        """What ranks it at a rung: its ``rolling_mean`` once complete, else
        the rung metric ``metric`` (a value of :data:`RUNG_METRICS`)."""
        return self.mean_return if metric == "auc" and not self.complete else self.rolling_mean


RUNG_METRICS = ("auc", "rolling")
"""What ranks a paused seed at a rung below its budget: ``"auc"``, the mean
return of every episode so far (the area under its curve), or
``"rolling"``, the rolling mean of the last ``window`` episodes. A complete
seed always counts with its rolling mean: its final score."""


@dataclasses.dataclass(frozen=True)
class Decisions:
    """What the driver does after a round's stops.

    Attributes:
        stopped: Paused agents that will never resume: their states are dropped.
        copies: ``(dst, src)`` pairs of paused agents: ``dst`` takes a copy
            of ``src``'s learner (:data:`~cartq_jax.engine.stream.COPIED_FIELDS`),
            every copy from the states as they were before any.
    """

    stopped: tuple[int, ...] = ()
    copies: tuple[tuple[int, int], ...] = ()


class Scheduler:
    """The FIFO scheduler (a grid), and the base of every search.

    Args:
        max_episodes: (agents,) each agent's budget: the grid's work, one
            item per agent in index order. None: no work yet (a subclass
            queues its own).

    Attributes:
        queue: Work waiting for a slot, in order.
        running: Agents in a slot.
        last: Every agent's latest stop.
        steps: Agent-steps trained so far, all agents.
    """

    STATE: ClassVar[tuple[str, ...]] = ("queue", "running", "last", "steps")
    """The attributes a checkpoint holds (a subclass names its own; those of its bases are added)."""

    reactive: ClassVar[bool] = False
    """Whether a stop may bring new work before everything running has
    stopped (a search); if not, the driver lets rounds run longer."""

    def __init__(self, max_episodes: np.ndarray | None = None):
        budgets = [] if max_episodes is None else np.asarray(max_episodes).tolist()
        self.queue: list[Work] = [Work(a, int(m)) for a, m in enumerate(budgets)]
        self.running: set[int] = set()
        self.last: dict[int, Stop] = {}
        self.steps = 0
        self._decided = Decisions()

    # ------------------------------------------------------ what subclasses decide

    def on_result(self, stop: Stop) -> None:
        """Decide on an agent that stopped (every stop of the round is recorded
        in :attr:`last` before the first call). The FIFO scheduler has nothing
        to decide: its agents only stop complete."""

    def fill(self, n: int) -> None:
        """Make the queue ready for ``n`` free slots before :meth:`take` pops
        it: a sampler asks for new trials, ASHA orders promotions first."""

    def exhausted(self) -> bool:
        """Whether no more work will be made up (a sampler's trials are all asked)."""
        return True

    # ---------------------------------------------------------- their decisions

    def resume(self, work: Iterable[Work], first: bool = False) -> None:
        """CONTINUE: queue ``work`` (at the queue's front if ``first``)."""
        if first:
            self.queue[:0] = list(work)
        else:
            self.queue.extend(work)

    def stop(self, agents: Iterable[int]) -> None:
        """STOP: ``agents`` will never resume."""
        self._decided = dataclasses.replace(self._decided, stopped=(*self._decided.stopped, *map(int, agents)))

    def copy(self, dst: int, src: int) -> None:
        """Give paused agent ``dst`` a copy of paused agent ``src``'s learner."""
        self._decided = dataclasses.replace(self._decided, copies=(*self._decided.copies, (int(dst), int(src))))

    # ------------------------------------------------------------ what the driver calls

    def take(self, n: int) -> list[Work]:
        """Up to ``n`` work items to start now (fewer, or none, is fine)."""
        self.fill(n)
        work, self.queue = self.queue[:n], self.queue[n:]
        self.running.update(w.agent for w in work)
        return work

    def stopped(self, stops: Sequence[Stop]) -> Decisions:
        """Record the agents that stopped this round (slot order), decide on each."""
        self._decided = Decisions()
        for stop in stops:
            self.running.discard(stop.agent)
            previous = self.last.get(stop.agent)
            self.steps += stop.step - (previous.step if previous else 0)
            self.last[stop.agent] = stop
        for stop in stops:
            self.on_result(stop)
        decided, self._decided = self._decided, Decisions()
        return decided

    def done(self) -> bool:
        """Nothing is running and no more work will come."""
        return not self.queue and not self.running and self.exhausted()

    def pending(self) -> bool:
        """Whether work may come before everything running has stopped."""
        return bool(self.queue) or (self.reactive and not self.done())

    def checkpoint(self) -> bytes:
        """The scheduler's state (every ``STATE`` attribute), for the run's checkpoint."""
        return pickle.dumps({name: getattr(self, name) for name in self._state_names()})

    def restore(self, saved: bytes) -> None:
        """Continue from :meth:`checkpoint`'s bytes (on a scheduler built as the saved one was)."""
        for name, value in pickle.loads(saved).items():
            setattr(self, name, value)

    @classmethod
    def _state_names(cls) -> list[str]:
        names = []
        for klass in reversed(cls.__mro__):
            names += [n for n in vars(klass).get("STATE", ()) if n not in names]
        return names


class SeedGroups(Scheduler):
    """A scheduler of configurations whose seeds move together: agent
    ``c * seeds + s`` is seed ``s`` of configuration ``c``, and a
    configuration's score is ``metric`` over its seeds' rung scores.

    Args:
        seeds: Seeds per configuration.
        metric: Its name (reported), and ``score``: the statistic over seeds.
        rung_metric: A value of :data:`RUNG_METRICS`.
    """

    def __init__(self, seeds: int, metric: str, score: Callable[[np.ndarray], Any], rung_metric: str = "rolling"):
        super().__init__()
        self.seeds, self.metric, self._score, self.rung_metric = seeds, metric, score, rung_metric

    def agents(self, c: int) -> range:
        """Configuration ``c``'s agents, one per seed."""
        return range(c * self.seeds, (c + 1) * self.seeds)

    def score(self, c: int) -> float:
        """``metric`` over configuration ``c``'s seeds of their latest rung
        scores (:meth:`Stop.rung_score`)."""
        means = np.asarray([self.last[a].rung_score(self.rung_metric) for a in self.agents(c)], float)
        return float(self._score(means))

    def steps_per_config(self, count: int) -> np.ndarray:
        """(count,) agent-steps each configuration has trained."""
        steps = np.zeros(count, np.int64)
        for agent, stop in self.last.items():
            steps[agent // self.seeds] += stop.step
        return steps

    def arrived(self, stop: Stop, states: Sequence[Any]) -> int | None:
        """The configuration of ``stop`` if its seeds have now all arrived where
        they were sent (``states[c].arrived`` collects them), else None."""
        c = stop.agent // self.seeds
        states[c].arrived.append(stop.agent)
        return c if len(states[c].arrived) == self.seeds else None
