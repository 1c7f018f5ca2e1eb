"""Independent oracles for the Optuna pruners and population-based training:
real searches, checked against rules written from the documentation, not
against cartq_jax's scheduler code (``samplers.py``, ``pbt.py`` and
``halving.py`` are never imported here).

* **Optuna pruners** (``docs/samplers.md``): ``pruner = "halving"`` is
  Optuna's ``SuccessiveHalvingPruner(min_resource=min_episodes,
  reduction_factor)``, ``"hyperband"`` its ``HyperbandPruner(min_resource,
  max_resource=max_episodes, reduction_factor)`` (Li et al. 2017, with
  Optuna's brackets). The reports recorded in ``study.db`` are replayed through
  that pruner, in the order the search made them, in a fresh study
  (``tests/_pruner_replay.py``), and every trial must be pruned exactly where
  the replay prunes it.
* **PBT** (Jaderberg et al. 2017, with Ray Tune's ``PopulationBasedTraining``
  rules, as ``docs/samplers.md`` states them), run with ``quantile = 0.5`` and
  ``resample_probability`` 0 and 1:

  - exploit: members are ranked by score, NaN last, ties by index; the bottom
    and top quantiles hold ``ceil(M·quantile)`` members, at most ``M // 2``;
    exactly the bottom ones copy, each a top member (from ``lineage.csv``
    alone);
  - explore: each hyperparameter of an exploiting member is its parent's
    ×0.8 or ×1.2 clipped to its range (integers rounded), a choice one place
    left or right, clipped, with ``resample_probability = 0``; a value drawn
    in range with ``1``; choices that shape the table (bins) are the parent's;
  - copy: an exploiting agent continues from its parent's Q-table (the same
    seed's), its start state and recent transitions, with its own key,
    counters and records: the states the real driver hands to the real
    executor are recorded on the way (:class:`Recorder`, a pass-through);
  - records: ``lineage.csv``'s values are the hyperparameters the agents were
    trained with, its scores the ``metric`` over seeds of their own returns in
    ``results.nc``, and ``schedule.csv`` the winner's line of descent through
    what was trained.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from pathlib import Path
from typing import Any

import jax
import numpy as np
import pytest
import scipy.stats
import xarray as xr

import cartq_jax as cq
from cartq_jax.engine import workers
from tests._cli import rows
from tests._pruner_replay import assert_pruned_as_optuna_replays, documented_pruner

# ------------------------------------------------------------------ optuna

OPTUNA = """
[run]
seed = 5
seeds = 3
max_episodes = 60
window = 10
chunk_steps = 40

[search]
method = "optuna"
sampler = "tpe"
trials = 12
pruner = "{pruner}"
min_episodes = 10
reduction_factor = 3
heldout_seeds = 2

[grid]
bootstrap_terminal = [true]
bounds = [[[-4.8, 4.8], [-0.5, 0.5], [-0.418879, 0.418879], [-0.872665, 0.872665]]]

[space]
alpha = {{low = 0.05, high = 0.5, log = true}}
gamma = {{low = 0.9, high = 1.0}}
epsilon = {{low = 0.01, high = 0.2}}
bins = {{choices = [[1, 1, 6, 12], [1, 1, 3, 6]]}}
"""
# A constant, small ε: the trials' scores differ from the first rung on (under
# a decaying ε every trial explores alike at first and ties there).
RUNGS = [10, 30]  # r·η^k below R = 60 with r = 10, η = 3: where trials report


@pytest.fixture(scope="module")
def hyperband(tmp_path_factory) -> Path:
    """An Optuna search with ``pruner = "hyperband"`` (``tests/test_samplers.py``
    replays the ``"halving"`` one of its own search)."""
    tmp = tmp_path_factory.mktemp("hyperband")
    path = tmp / "optuna.toml"
    path.write_text(OPTUNA.format(pruner="hyperband"))
    cq.run_sweep(path, tmp / "out", workers=1)
    return tmp / "out"


def test_hyperband_prunes_exactly_where_optunas_hyperband_replayed_prunes(hyperband):
    """Replayed through ``HyperbandPruner(min_resource=10, max_resource=60,
    reduction_factor=3)`` in the recorded order, every report gets the
    decision the search made, and ``search.csv`` says so."""
    replay = assert_pruned_as_optuna_replays(hyperband / "study.db", documented_pruner("hyperband", 10, 3, 60), RUNGS)
    decided = replay.decisions
    at_10 = [decided[(t, s)] for t, s in decided if s == 10]
    assert any(at_10) and not all(at_10)  # not vacuous: the first rung prunes and promotes
    assert any(decided[(t, s)] for t, s in decided if s == 30)
    table = {int(r["config"]): r for r in rows(hyperband / "search.csv")}
    for trial in replay.real:
        row, last = table[trial.number], max(trial.intermediate_values)
        assert row["status"] == ("pruned" if trial.state.name == "PRUNED" else "complete")
        assert int(row["rung_reached"]) == (last if trial.state.name == "PRUNED" else 60)
    # Optuna's brackets for R/r = 6, η = 3: floor(log_3 6) + 1 = 2. The second
    # starts at 30: its trials' first rung record is their score at 30, and
    # none of them can be pruned at 10.
    late = [t for t in replay.replayed if 30 in t.intermediate_values and "completed_rung_1" not in t.system_attrs]
    assert late and len(late) < len(replay.replayed)
    assert not any(decided[(t.number, 10)] for t in late)


# --------------------------------------------------------------------- pbt

PBT = """
[run]
seed = 5
seeds = 4
max_episodes = 60
window = 10
chunk_steps = 400

[search]
method = "pbt"
trials = {trials}
interval = 20
quantile = 0.5
resample_probability = {resample}
heldout_seeds = 2

[grid]
bootstrap_terminal = [true]
bounds = [[[-4.8, 4.8], [-0.5, 0.5], [-0.418879, 0.418879], [-0.872665, 0.872665]]]

[space]
alpha = {{low = 0.05, high = 0.5, log = true}}
gamma = {{low = 0.9, high = 1.0}}
epsilon = {{schedule = "log", minimum = {{low = 0.02, high = 0.3}}, divisor = {{low = 5, high = 200, log = true}}}}
n_step = {{low = 1, high = 4}}
algorithm = {{choices = ["q_learning", "sarsa", "expected_sarsa"]}}
bins = {{choices = [[1, 1, 6, 12], [1, 1, 3, 6]]}}
"""
SEEDS, INTERVAL, MAX_EPISODES, WINDOW = 4, 20, 60, 10
GENERATIONS = 3  # exploit/explore at episodes 20 and 40, then the last stretch to 60
# The [space] above, as the oracle reads it: (low, high) of every number, the choices in order.
NUMBERS = {"alpha": (0.05, 0.5), "gamma": (0.9, 1.0), "epsilon.minimum": (0.02, 0.3), "epsilon.divisor": (5.0, 200.0)}
INTEGERS = {"n_step": (1, 4)}
ORDERED = {"algorithm": ["q_learning", "sarsa", "expected_sarsa"]}
TABLE_SHAPE = {"discretizer": ["1·1·6·12", "1·1·3·6"]}  # bins: copied with the table, never explored
COLUMNS = [*NUMBERS, *INTEGERS, *ORDERED, *TABLE_SHAPE]
FACTORS = (0.8, 1.2)


@dataclasses.dataclass
class Log:
    """What one streamed run handed its executors and got back.

    Attributes:
        loads: ``(agent, hparams, state)`` for every work item placed in a
            slot, in order; ``state`` None for an agent that starts afresh.
        stops: ``(agent, state, complete)`` for every agent that stopped.
    """

    loads: list[tuple[int, Any, dict[str, np.ndarray] | None]] = dataclasses.field(default_factory=list)
    stops: list[tuple[int, dict[str, np.ndarray], bool]] = dataclasses.field(default_factory=list)


def _copy(state: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: np.array(v, copy=True) for k, v in state.items()}


class Recorder:
    """A real executor (:class:`~cartq_jax.engine.stream.Executor`) that
    also notes what passes through it: nothing is changed or replaced."""

    def __init__(self, inner, log: Log):
        self.inner, self.size, self.slot_class, self.log = inner, inner.size, inner.slot_class, log
        self.occupant: dict[int, int] = {}

    def send(self, placed, snapshot, seconds) -> None:
        for slot, work, state in placed:
            self.occupant[slot] = work.agent
            hparams = jax.tree.map(lambda x: np.array(x, copy=True), work.hparams)  # the table's row changes later
            self.log.loads.append((work.agent, hparams, None if state is None else _copy(state)))
        self.inner.send(placed, snapshot, seconds)

    def receive(self):
        result = self.inner.receive()
        for out in result.stopped:
            self.log.stops.append((self.occupant[out.slot], _copy(out.state), bool(out.complete)))
        return result

    def send_evaluate(self, agents, policies) -> None:
        self.inner.send_evaluate(agents, policies)

    def receive_evaluate(self):
        return self.inner.receive_evaluate()


@dataclasses.dataclass
class PBTRun:
    out: Path
    members: int
    resample: float
    log: Log  # the search's stream (the held-out replay's is left out)

    @property
    def lineage(self) -> dict[tuple[int, int], dict[str, str]]:
        return {(int(r["generation"]), int(r["member"])): r for r in rows(self.out / "lineage.csv")}


def _run_pbt(tmp: Path, members: int, resample: float) -> PBTRun:
    path = tmp / "pbt.toml"
    path.write_text(PBT.format(trials=members, resample=resample))
    logs: list[Log] = []
    real = workers._executors

    @contextlib.contextmanager
    def recording(count, args):
        with real(count, args) as executors:
            logs.append(Log())
            yield [Recorder(e, logs[-1]) for e in executors]

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(workers, "_executors", recording)
        cq.run_sweep(path, tmp / "out", workers=1)
    return PBTRun(tmp / "out", members, resample, logs[0])


@pytest.fixture(scope="module")
def perturbing(tmp_path_factory) -> PBTRun:
    """7 members: ceil(7 · 0.5) = 4 is capped at 7 // 2 = 3 per quantile."""
    return _run_pbt(tmp_path_factory.mktemp("pbt-perturb"), members=7, resample=0.0)


@pytest.fixture(scope="module")
def resampling(tmp_path_factory) -> PBTRun:
    """8 members: ceil(8 · 0.5) = 4 per quantile, the whole population."""
    return _run_pbt(tmp_path_factory.mktemp("pbt-resample"), members=8, resample=1.0)


@pytest.fixture(params=["perturbing", "resampling"])
def pbt_run(request) -> PBTRun:
    return request.getfixturevalue(request.param)


def _score(text: str) -> float:
    return float(text)


def _quantiles(scores: list[float], quantile: float) -> tuple[list[int], list[int]]:
    """Ray's rule: best first, NaN last, ties by index; ``ceil(M·q)`` each, at most ``M // 2``."""
    m = len(scores)
    n = min(math.ceil(m * quantile), m // 2)
    order = sorted(range(m), key=lambda i: (math.isnan(scores[i]), 0.0 if math.isnan(scores[i]) else -scores[i], i))
    return order[:n], order[m - n :]


def test_pbt_exactly_the_bottom_quantile_exploits_a_top_member(pbt_run):
    """From ``lineage.csv`` alone: at every step the bottom quantile of the
    scores of the generation that ended, and only it, copies a member of the
    top quantile."""
    lineage, m = pbt_run.lineage, pbt_run.members
    assert sorted(lineage) == [(g, i) for g in range(GENERATIONS) for i in range(m)]
    expected_size = {7: 3, 8: 4}[m]
    for i in range(m):
        assert lineage[(0, i)]["exploited"] == "false" and int(lineage[(0, i)]["parent"]) == i
    for g in range(1, GENERATIONS):
        top, bottom = _quantiles([_score(lineage[(g - 1, i)]["score"]) for i in range(m)], 0.5)
        assert len(top) == len(bottom) == expected_size
        exploited = {i for i in range(m) if lineage[(g, i)]["exploited"] == "true"}
        assert exploited == set(bottom), (g, exploited, bottom)
        for i in range(m):
            parent = int(lineage[(g, i)]["parent"])
            assert parent in top if i in exploited else parent == i
            assert int(lineage[(g, i)]["first_episode"]) == g * INTERVAL


def _explore_candidates(parent: dict[str, str], column: str) -> list[Any]:
    """The values a perturbation of ``parent``'s ``column`` may give."""
    if column in NUMBERS:
        low, high = NUMBERS[column]
        return [min(max(float(parent[column]) * f, low), high) for f in FACTORS]
    if column in INTEGERS:
        low, high = INTEGERS[column]
        return [min(max(round(int(parent[column]) * f), low), high) for f in FACTORS]  # round: half to even
    choices = ORDERED[column]
    i = choices.index(parent[column])
    return [choices[max(i - 1, 0)], choices[min(i + 1, len(choices) - 1)]]


def _explored(run: PBTRun):
    """``(row, parent's row of the generation before)`` of every exploit, and
    the rows of every member that did not exploit with its own row before."""
    lineage, kept, moved = run.lineage, [], []
    for g in range(1, GENERATIONS):
        for i in range(run.members):
            row = lineage[(g, i)]
            if row["exploited"] == "true":
                moved.append((row, lineage[(g - 1, int(row["parent"]))]))
            else:
                kept.append((row, lineage[(g - 1, i)]))
    return moved, kept


def _in_space(row: dict[str, str]) -> None:
    for column, (low, high) in NUMBERS.items():
        assert low * (1 - 1e-6) <= float(row[column]) <= high * (1 + 1e-6), (column, row[column])
    for column, (low, high) in INTEGERS.items():
        assert low <= int(row[column]) <= high, (column, row[column])
    for column, choices in {**ORDERED, **TABLE_SHAPE}.items():
        assert row[column] in choices, (column, row[column])


def test_pbt_explore_perturbs_by_08_or_12_when_it_never_resamples(perturbing):
    """``resample_probability = 0``: every value of an exploiting member is
    its parent's ×0.8 or ×1.2 clipped to its range (an integer rounded, a
    choice one place left or right), its bins are the parent's; a member
    that did not exploit keeps its values."""
    moved, kept = _explored(perturbing)
    assert len(moved) == 3 * (GENERATIONS - 1)
    factors_seen = set()
    for row, parent in moved:
        _in_space(row)
        for column in [*NUMBERS, *INTEGERS, *ORDERED]:
            candidates = _explore_candidates(parent, column)
            value = float(row[column]) if column in NUMBERS else int(row[column]) if column in INTEGERS else row[column]
            if column in NUMBERS:
                hits = [k for k, c in enumerate(candidates) if value == pytest.approx(c, rel=1e-6)]
                factors_seen.update(hits)
                assert hits, (column, value, candidates)
            else:
                assert value in candidates, (column, value, candidates)
        assert row["discretizer"] == parent["discretizer"]
    assert factors_seen == {0, 1}  # both factors were drawn
    for row, before in kept:
        assert {c: row[c] for c in COLUMNS} == {c: before[c] for c in COLUMNS}


def test_pbt_explore_resamples_in_range_when_it_always_resamples(resampling):
    """``resample_probability = 1``: every value of an exploiting member is
    drawn anew within its range (never a ×0.8/×1.2 perturbation of the
    parent's), its bins are the parent's."""
    moved, kept = _explored(resampling)
    assert len(moved) == 4 * (GENERATIONS - 1)
    for row, parent in moved:
        _in_space(row)
        for column in NUMBERS:
            candidates = _explore_candidates(parent, column)
            assert not any(float(row[column]) == pytest.approx(c, rel=1e-6) for c in candidates), (column, row, parent)
        assert row["discretizer"] == parent["discretizer"]
    for row, before in kept:
        assert {c: row[c] for c in COLUMNS} == {c: before[c] for c in COLUMNS}
    for i in range(resampling.members):  # the first population too
        _in_space(resampling.lineage[(0, i)])


def _pauses_and_resumes(log: Log, agent: int):
    pauses = [s for a, s, complete in log.stops if a == agent and not complete]
    resumes = [s for a, _, s in log.loads if a == agent and s is not None]
    return pauses, resumes


OWN = ("key", "step", "episode", "records", "recent_sum", "episode_return")
"""What an agent keeps of its own when it copies (docs/samplers.md: its key,
counters and records)."""
FROM_PARENT = ("q_table", "env_state.", "state_row", "next_action", "buffer.", "epsilon", "alpha", "temperature")
"""What it takes from its parent: the Q-tables, the start state of its next
episode, the action drawn for it, recent transitions and that episode's rates."""


def _fields(state: dict[str, np.ndarray], prefixes) -> dict[str, np.ndarray]:
    return {k: v for k, v in state.items() if k in prefixes or k.startswith(tuple(p for p in prefixes if p[-1] == "."))}


def test_pbt_exploited_agents_continue_from_their_parents_tables(pbt_run):
    """The state each agent is handed when the next generation starts: an
    exploiting member's seed ``s`` has the Q-table (and start state, recent
    transitions and rates) seed ``s`` of its parent had when the generation
    ended, and its own key, counters and records; any other member its own
    state, unchanged."""
    lineage, log = pbt_run.lineage, pbt_run.log
    differed = 0
    for g in range(1, GENERATIONS):
        for agent in range(pbt_run.members * SEEDS):
            member, seed = divmod(agent, SEEDS)
            pauses, resumes = _pauses_and_resumes(log, agent)
            assert [int(p["episode"]) for p in pauses] == [INTERVAL, 2 * INTERVAL]
            assert len(resumes) == GENERATIONS - 1
            before, after = pauses[g - 1], resumes[g - 1]
            row = lineage[(g, member)]
            source = int(row["parent"]) * SEEDS + seed
            parent_before = _pauses_and_resumes(log, source)[0][g - 1]
            for k, v in _fields(after, OWN).items():
                np.testing.assert_array_equal(v, before[k], err_msg=f"{k} of agent {agent}")
            for k, v in _fields(after, FROM_PARENT).items():
                np.testing.assert_array_equal(v, parent_before[k], err_msg=f"{k} of agent {agent}")
            if row["exploited"] == "true":
                differed += not np.array_equal(before["q_table"], parent_before["q_table"])
            else:
                assert source == agent
    assert differed  # the copies changed some tables


def _hparams(row: dict[str, str]) -> cq.HParams:
    """The agent ``docs/samplers.md`` and ``docs/config.md`` say a row of
    ``lineage.csv`` or ``schedule.csv`` describes, built by the public API."""
    return cq.make_hparams(
        alpha=float(row["alpha"]),
        gamma=float(row["gamma"]),
        epsilon={"schedule": "log", "minimum": float(row["epsilon.minimum"]), "divisor": float(row["epsilon.divisor"])},
        n_step=int(row["n_step"]),
        algorithm=row["algorithm"],
        bins=tuple(int(b) for b in row["discretizer"].split("·")),
    )


def _assert_trained_with(hp: cq.HParams, row: dict[str, str], where: str) -> None:
    want = _hparams(row)
    for name in ("alpha", "epsilon", "gamma", "n_step", "algorithm", "bins"):
        got, expected = jax.tree.leaves(getattr(hp, name)), jax.tree.leaves(getattr(want, name))
        assert len(got) == len(expected), name
        for a, b in zip(got, expected, strict=True):
            np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), rtol=1e-6, err_msg=f"{name} {where}")


def test_pbt_lineage_and_schedule_record_what_was_trained(pbt_run):
    """``lineage.csv``'s values are the hyperparameters each agent trained
    with in that generation; its score is the IQM over the member's seeds
    (rliable's: ``scipy.stats.trim_mean(·, 0.25)``) of their mean return
    over the generation's last ``window`` episodes in ``results.nc``; the
    winner is the best at the end; and ``schedule.csv`` is what the winner's
    table was trained with, generation by generation, through its parents."""
    lineage, log, m = pbt_run.lineage, pbt_run.log, pbt_run.members
    trained = {}
    for agent, hp, _ in log.loads:
        trained.setdefault(agent, []).append(hp)
    data = xr.open_dataset(pbt_run.out / "results.nc")
    returns = data["returns"].values  # (member, seed, episode)
    assert returns.shape == (m, SEEDS, MAX_EPISODES)
    for g in range(GENERATIONS):
        end = (g + 1) * INTERVAL
        for i in range(m):
            row = lineage[(g, i)]
            for agent in range(i * SEEDS, (i + 1) * SEEDS):
                assert len(trained[agent]) == GENERATIONS
                _assert_trained_with(trained[agent][g], row, f"of agent {agent} in generation {g}")
            own = returns[i, :, end - WINDOW : end].mean(axis=1)
            assert _score(row["score"]) == pytest.approx(scipy.stats.trim_mean(own, 0.25), rel=1e-6)
            assert int(data["parent"][g, i]) == int(row["parent"])
    finals = [_score(lineage[(GENERATIONS - 1, i)]["score"]) for i in range(m)]
    winner = _quantiles(finals, 1.0 / m)[0][0]  # the best, ties by index
    assert int(data.attrs["winner"]) == winner
    line, member = [], winner
    for g in range(GENERATIONS - 1, -1, -1):
        line.append((g, member))
        member = int(lineage[(g, member)]["parent"])
    schedule = rows(pbt_run.out / "schedule.csv")
    assert len(schedule) == GENERATIONS
    for step, (g, member) in zip(schedule, line[::-1], strict=True):
        assert int(step["first_episode"]) == g * INTERVAL
        _assert_trained_with(trained[member * SEEDS][g], step, f"of the winner's line in generation {g}")
