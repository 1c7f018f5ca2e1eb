"""The streaming engine: agents trained through fixed slots, refilled as they
stop, equal the same agents trained in one batch, whatever the slot count and
however often they are paused and resumed."""

import dataclasses

import jax
import numpy as np
import pytest

import cartq_jax as cq
from cartq_jax.engine import classes, stream, workers
from cartq_jax.engine.batches import Settings
from cartq_jax.engine.scheduler import Scheduler, Work
from cartq_jax.sweep import agents as agents_lib

COARSE = dict(
    bins=(1, 1, 6, 12),
    bounds=((-4.8, 4.8), (-0.5, 0.5), (-0.418879, 0.418879), (-0.872665, 0.872665)),
    gamma=1.0,
    bootstrap_terminal=True,
    epsilon={"schedule": "log", "minimum": 0.1, "divisor": 25},
)
SETTINGS = Settings(chunk_steps=150, checkpoint_seconds=float("inf"), eval_episodes=2, keep_q_tables=True)


def _agents() -> list:
    # 24 agents whose budgets end at different steps: 4 configurations x 6 seeds,
    # one of them stopping at its threshold.
    configs = [
        cq.make_hparams(**COARSE, alpha=0.5, max_episodes=60),
        cq.make_hparams(**COARSE, alpha=0.1, max_episodes=40),
        cq.make_hparams(**{**COARSE, "bins": (3, 3, 6, 6)}, alpha=0.3, max_episodes=60),
        cq.make_hparams(**COARSE, alpha=0.5, max_episodes=60, threshold=40.0, stop_on_threshold=True),
    ]
    return [hp for hp in configs for _ in range(6)]


@pytest.fixture(scope="module")
def reference():
    agents = _agents()
    keys = agents_lib.key_data(3, 4, 6)
    shapes = cq.Shapes.for_batch(cq.stack(agents), window=10)
    state = cq.train_batch(jax.random.wrap_key_data(keys[0]), cq.stack(agents), shapes=shapes, chunk_steps=1000)
    return agents, keys, state


@pytest.mark.parametrize("slots", [8, 16, 24])
def test_any_slot_count_gives_the_batch_results(reference, slots):
    agents, keys, state = reference
    results, timings, _ = workers.train_agents(
        agents, keys, SETTINGS, None, window=10, memory_budget_bytes=1 << 30, resume=False, slots=slots
    )
    assert timings.batch_size == slots  # fewer slots than agents: slots are refilled
    np.testing.assert_array_equal(results.returns, np.asarray(state.returns))
    np.testing.assert_array_equal(results.steps, np.asarray(state.step))
    np.testing.assert_array_equal(results.episodes_to_threshold, np.asarray(state.episodes_to_threshold))
    np.testing.assert_array_equal(results.q_tables, np.asarray(state.q_table))
    assert (results.episodes[18:] < 60).any()  # some stopped at the threshold


class PausingScheduler(Scheduler):
    """Every agent paused at each of ``limits`` (episodes), then run to its end,
    the paused ones resumed newest first (so they change slots)."""

    STATE = ("stage",)
    reactive = True

    def __init__(self, max_episodes, limits):
        super().__init__(max_episodes)
        self.max_episodes, self.limits = np.asarray(max_episodes), limits
        self.stage = {a: 0 for a in range(len(max_episodes))}
        self.queue = [Work(w.agent, self._limit(w.agent)) for w in self.queue]
        self.pauses = 0

    def _limit(self, a):
        stage = self.stage[a]
        return self.limits[stage] if stage < len(self.limits) else int(self.max_episodes[a])

    def on_result(self, stop):
        if not stop.complete:
            self.pauses += 1
            self.stage[stop.agent] += 1
            self.resume([Work(stop.agent, self._limit(stop.agent))], first=True)


def test_paused_and_resumed_agents_equal_agents_trained_straight_through(reference):
    agents, keys, state = reference
    stacked = cq.stack(agents)
    shapes = cq.Shapes.for_batch(stacked, window=10)
    source = PausingScheduler(np.asarray(stacked.max_episodes), [5, 17, 33])
    pool = workers.Pool(workers=1, slots_per_device=8, settings=SETTINGS)
    outcome, _, _ = workers.stream_agents(source, stacked, keys, shapes, pool, None, resume=False, evaluate=False)
    assert source.pauses > 50
    results = workers.results_of(outcome, {a: (np.nan, np.nan) for a in range(24)}, np.arange(24), True)
    np.testing.assert_array_equal(results.returns, np.asarray(state.returns))
    np.testing.assert_array_equal(results.q_tables, np.asarray(state.q_table))
    np.testing.assert_array_equal(results.steps, np.asarray(state.step))


def test_a_checkpoint_resumes_slot_for_slot(reference, tmp_path):
    # Stop the driver after a few rounds (as a kill would), resume from its checkpoint.
    agents, keys, state = reference
    stacked = cq.stack(agents)
    shapes = cq.Shapes.for_batch(stacked, window=10)
    settings = dataclasses.replace(SETTINGS, checkpoint_seconds=0.0)
    layout = classes.Layout.single(shapes, 24)
    trainer = stream.Programs(layout, 150, stacked, keys[0], keys[1], (8,), 2)

    class Killed(Exception):
        pass

    rounds = []

    def report(progress):
        rounds.append(progress)
        if len(rounds) == 7:
            raise Killed

    source = PausingScheduler(np.asarray(stacked.max_episodes), [9])
    kwargs = dict(hparams=stacked, classes=stream.Classes.of_layout(layout), checkpoint_dir=tmp_path,
                  checkpoint_seconds=settings.checkpoint_seconds)  # fmt: skip
    with pytest.raises(Killed):
        stream.drive(source, [stream.LocalExecutor(trainer)], resume=False, report=report, **kwargs)
    assert (tmp_path / stream.CHECKPOINT_FILE).exists()
    fresh = PausingScheduler(np.asarray(stacked.max_episodes), [9])
    again = stream.Programs(layout, 150, stacked, keys[0], keys[1], (8,), 2)
    outcome = stream.drive(fresh, [stream.LocalExecutor(again)], resume=True, **kwargs)
    results = workers.results_of(outcome, {a: (np.nan, np.nan) for a in range(24)}, np.arange(24), True)
    np.testing.assert_array_equal(results.returns, np.asarray(state.returns))
    np.testing.assert_array_equal(results.q_tables, np.asarray(state.q_table))


class FailingScheduler(PausingScheduler):
    """Fails once its first agent stops: a run that ends on an error."""

    def on_result(self, stop):
        raise RuntimeError("planted")


def test_kept_workers_serve_run_after_run_and_a_failed_run_stops_them(reference):
    # A search trains three times (the search, then the winner and the incumbents on held-out
    # seeds); inside keep_workers the runs share their worker processes instead of each starting two.
    import multiprocessing

    agents, keys, state = reference
    later = (keys[0][12:], keys[1][12:])  # the last 12 agents: the same programs as all 24's
    settings = dataclasses.replace(SETTINGS, eval_episodes=0)  # training alone: no evaluation program to compile

    def workers_alive():
        return {p.pid for p in multiprocessing.active_children()}

    during = []  # the live worker processes at each round

    with workers.keep_workers():
        for subset, run_keys in ((agents, keys), (agents[12:], later)):
            results, _, _ = workers.train_agents(
                subset, run_keys, settings, None, window=10, memory_budget_bytes=1 << 30, resume=False, workers=2,
                slots=8, on_progress=lambda _: during.append(workers_alive()),
            )  # fmt: skip
            n = len(subset)  # every agent's results are its own, as in the one-batch reference
            np.testing.assert_array_equal(results.returns, np.asarray(state.returns)[-n:])
            np.testing.assert_array_equal(results.q_tables, np.asarray(state.q_table)[-n:])
            if n == 24:
                kept = workers_alive()
                assert len(kept) == 2  # idle between the runs
        assert during[-1] == workers_alive() == kept  # the second run trained on the first run's processes
        stacked = cq.stack(agents)
        pool = workers.Pool(workers=2, slots_per_device=8, settings=settings)
        with pytest.raises(RuntimeError, match="planted"):
            workers.stream_agents(
                FailingScheduler(np.asarray(stacked.max_episodes), []), stacked, keys,
                cq.Shapes.for_batch(stacked, window=10), pool, None, resume=False, evaluate=False,
            )  # fmt: skip
        assert not workers_alive()  # a failed run's workers (the kept ones) are stopped, not kept
