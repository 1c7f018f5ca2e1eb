"""An independent check of the Optuna pruners' decisions in a search's
``study.db``: the reports replayed through Optuna's own pruner, built from the
documented rule, in a fresh in-memory study.

``docs/samplers.md``: ``pruner = "halving"`` is Optuna's
``SuccessiveHalvingPruner(min_resource=min_episodes, reduction_factor=η)``
and ``"hyperband"`` is ``HyperbandPruner(min_resource, max_resource=
max_episodes, reduction_factor)``; a trial reports its score at every rung
``r·η^k < R`` and asks ``should_prune()`` there. A pruner decides on the values
the other trials reported *before* (Optuna keeps them as the trials'
``completed_rung_<k>`` system attributes), so the reports must be replayed in
the order the search made them: every trial's ``report_order`` user attribute
gives each of its reports' place among all the study's reports. Hyperband
deals trials to brackets by a hash of the study's name and the trial's
number, so the replay study has the same name and asks its trials in number
order. Nothing of cartq_jax's scheduler code is used here.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import optuna

STUDY = "cartq_jax"  # docs/samplers.md: the study in study.db is named cartq_jax


def documented_pruner(name: str, min_episodes: int, reduction_factor: int, max_episodes: int):
    """The pruner ``docs/samplers.md`` says ``[search] pruner = name`` is."""
    if name == "halving":
        return optuna.pruners.SuccessiveHalvingPruner(min_resource=min_episodes, reduction_factor=reduction_factor)
    if name == "hyperband":
        return optuna.pruners.HyperbandPruner(
            min_resource=min_episodes, max_resource=max_episodes, reduction_factor=reduction_factor
        )
    raise ValueError(name)


@dataclasses.dataclass
class Replay:
    """The study as the search left it, and Optuna's decisions replayed.

    Attributes:
        real: The trials of ``study.db``, by number.
        decisions: ``(trial, step) -> pruned`` for every report, replayed.
        replayed: The replay study's trials, by number.
    """

    real: list[optuna.trial.FrozenTrial]
    decisions: dict[tuple[int, int], bool]
    replayed: list[optuna.trial.FrozenTrial]


def replay(db: Path, pruner: optuna.pruners.BasePruner) -> Replay:
    """Every report of ``db``'s study, in its recorded order, told to a fresh
    in-memory study with ``pruner``."""
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    real = optuna.load_study(study_name=STUDY, storage=f"sqlite:///{db}").get_trials()
    events = []
    for t in real:
        steps = sorted(t.intermediate_values)
        order = t.user_attrs.get("report_order")
        assert order is not None and len(order) == len(steps), f"trial {t.number}: no recorded order of its reports"
        assert order == sorted(order), f"trial {t.number}: reports out of step order"
        events += [
            (place, t.number, step, t.intermediate_values[step]) for place, step in zip(order, steps, strict=True)
        ]
    events.sort()
    assert [e[0] for e in events] == list(range(len(events))), "the recorded order is not one of all the reports"
    study = optuna.create_study(study_name=STUDY, direction="maximize", pruner=pruner)
    trials = [study.ask() for _ in real]  # numbers 0, 1, ... as in the search
    decisions = {}
    for _, number, step, value in events:
        trials[number].report(value, step)
        decisions[(number, step)] = pruned = trials[number].should_prune()
        if pruned:
            study.tell(trials[number], state=optuna.trial.TrialState.PRUNED)
    return Replay(real, decisions, study.get_trials())


def assert_pruned_as_optuna_replays(db: Path, pruner, rungs: list[int]) -> Replay:
    """Every trial of ``db`` reported at the rungs below ``R`` (``rungs``, in
    order) until Optuna's pruner, replayed, pruned it; it is ``PRUNED`` in
    ``db`` exactly then, ``COMPLETE`` otherwise; and the pruner's records
    (``completed_rung_<k>``) are those of the replay."""
    result = replay(db, pruner)
    for real, again in zip(result.real, result.replayed, strict=True):
        steps = sorted(real.intermediate_values)
        said = [result.decisions[(real.number, s)] for s in steps]
        assert steps == rungs[: len(steps)], (real.number, steps)
        assert not any(said[:-1]), f"trial {real.number} reported again after Optuna pruned it"
        if real.state == optuna.trial.TrialState.PRUNED:
            assert said[-1], f"trial {real.number} was pruned at {steps[-1]}, Optuna would have promoted it"
        else:
            assert real.state == optuna.trial.TrialState.COMPLETE, (real.number, real.state)
            assert steps == rungs and not said[-1], f"trial {real.number} completed, Optuna would have pruned it"
        rung_attrs = {k: v for k, v in real.system_attrs.items() if k.startswith("completed_rung_")}
        assert rung_attrs == {k: v for k, v in again.system_attrs.items() if k.startswith("completed_rung_")}
    return result
