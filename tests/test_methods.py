"""Algorithms, multi-step methods, representations, exploration and shaping as
traced per-agent axes: one compiled batch mixes them all, the engine equals the
reference bit for bit, and every agent gets exactly what it would get alone."""

import itertools

import jax
import numpy as np
import pytest

import cartq_jax as cq
from cartq_jax import hparams as hparams_lib
from cartq_jax import trainer
from cartq_jax.discretize import BOXES_162_EDGES
from cartq_jax.engine import step as engine_step
from tests.test_engine import _assert_identical, _keys
from tests.test_train import COARSE

REPRESENTATIONS = {
    "bins": dict(bins=(3, 3, 6, 6), bounds=((-2.4, 2.4), (-2.0, 2.0), (-0.2095, 0.2095), (-2.0, 2.0))),
    "coarse": COARSE,
    "boxes162": dict(edges=BOXES_162_EDGES),
    "tiles": dict(COARSE, tilings=4),
}
MULTI_STEP = {"one": dict(), "n3": dict(n_step=3), "trace": dict(lambda_=0.7)}


def _agent(algorithm, representation, multi, exploration, shaped, episodes=25):
    return cq.make_hparams(
        algorithm=algorithm,
        exploration=exploration,
        shaping_x=0.5 if shaped else 0.0,
        shaping_theta=4.0 if shaped else 0.0,
        alpha=0.3,
        epsilon=0.2,
        temperature={"schedule": "log", "minimum": 0.2, "divisor": 25},
        gamma=0.99,
        max_episodes=episodes,
        **REPRESENTATIONS[representation],
        **MULTI_STEP[multi],
    )


# Every algorithm, representation, multi-step method, exploration and shaping
# at least once, mixed (a Latin-square-like cover, not the full product).
MIXED = [
    ("q_learning", "bins", "one", "epsilon_greedy", False),
    ("q_learning", "tiles", "trace", "softmax", True),
    ("q_learning", "boxes162", "n3", "epsilon_greedy", False),
    ("sarsa", "coarse", "trace", "epsilon_greedy", False),
    ("sarsa", "tiles", "n3", "softmax", False),
    ("sarsa", "bins", "one", "softmax", True),
    ("expected_sarsa", "boxes162", "one", "softmax", False),
    ("expected_sarsa", "coarse", "n3", "epsilon_greedy", True),
    ("expected_sarsa", "tiles", "trace", "epsilon_greedy", False),
    ("double_q", "coarse", "one", "epsilon_greedy", False),
    ("double_q", "boxes162", "trace", "softmax", False),
    ("double_q", "tiles", "n3", "epsilon_greedy", True),
]


@pytest.fixture(scope="module")
def mixed():
    """The mixed batch trained by the engine, chunked."""
    agents = [_agent(*spec) for spec in MIXED]
    hp = cq.stack(agents)
    cq.validate(hp)
    shapes = cq.Shapes.for_batch(hp)
    seeds = np.arange(len(agents))
    engine = cq.train_batch(_keys(seeds), hp, shapes=shapes, chunk_steps=900)
    return agents, hp, shapes, seeds, engine


def test_the_mixed_batch_uses_every_mechanism(mixed):
    """The batch really mixes everything: every optional mechanism is compiled in."""
    _, hp, shapes, _, engine = mixed
    assert shapes.features == set(hparams_lib.FEATURES)
    assert shapes.tilings == 4 and shapes.history == hparams_lib.trace_length(hp) == 13
    assert np.all(np.asarray(engine.episode) == 25)


def test_engine_equals_the_reference_step_on_the_mixed_batch(mixed):
    """The engine's layout and episode-end branch change nothing for any method:
    every agent's whole state equals ``trainer.step`` applied to it call by call.

    (Not ``trainer.train``: compiled as one loop, XLA:CPU may emit ``exp`` and
    fused multiply-adds of the new methods differently, and a few agents then
    differ in the last bit; docs/algorithms.md gives the measured rates.)
    """
    agents, hp, shapes, seeds, engine = mixed
    step = jax.jit(trainer.step, static_argnames="shapes")
    start = cq.init_batch(_keys(seeds), hp, shapes)
    for j, agent in enumerate(agents):
        state = jax.tree.map(lambda x, j=j: x[j], start)
        for _ in range(int(engine.step[j])):
            state = step(state, agent, shapes=shapes)
        _assert_identical(jax.tree.map(lambda x, j=j: x[j], engine), state)


def _own_table(state, hp, shapes, agent):
    """One agent's policy table in its own layout: its tilings' blocks of its own rows."""
    table = np.asarray(trainer.policy_table(state, hp, shapes))[agent]
    rows = int(np.prod(np.asarray(hp.bins)[agent]))
    return np.concatenate(
        [table[t * shapes.num_states : t * shapes.num_states + rows] for t in range(int(hp.tilings[agent]))]
    )


@pytest.mark.parametrize("agent", [0, 1, 4, 6, 10, 11])
def test_each_agent_of_the_mixed_batch_equals_the_agent_alone(mixed, agent):
    """An agent's results depend only on its key and its own hyperparameters,
    not on which other methods share its compiled batch."""
    agents, hp, shapes, seeds, engine = mixed
    alone_hp = cq.stack([agents[agent]])
    alone_shapes = cq.Shapes.for_batch(alone_hp)
    alone = cq.train_batch(_keys(seeds[agent : agent + 1]), alone_hp, chunk_steps=900)
    for name in ("records", "episode", "step", "recent_sum", "epsilon", "alpha", "temperature"):
        np.testing.assert_array_equal(
            np.asarray(getattr(alone, name))[0], np.asarray(getattr(engine, name))[agent], name
        )
    np.testing.assert_array_equal(
        _own_table(alone, alone_hp, alone_shapes, 0), _own_table(engine, hp, shapes, agent), "policy table"
    )


def test_new_axes_do_not_recompile(mixed):
    """Changing any agent's algorithm, method or exploration (same features) reuses the compiled chunk."""
    agents, hp, shapes, seeds, _ = mixed
    engine_step._COMPILED.clear()
    cq.train_batch(_keys(seeds), hp, shapes=shapes, chunk_steps=900)
    rotated = cq.stack(agents[1:] + agents[:1])
    cq.train_batch(_keys(seeds), rotated, shapes=shapes, chunk_steps=900)
    assert len(engine_step._COMPILED) == 1


def test_returns_are_unshaped_and_shaping_vanishes_at_zero_weights():
    """Shaped agents still record CartPole's own returns (one per step), and
    zero weights inside a shaping batch give exactly the unshaped run."""
    shaped = _agent("q_learning", "coarse", "one", "epsilon_greedy", True, episodes=20)
    plain = _agent("q_learning", "coarse", "one", "epsilon_greedy", False, episodes=20)
    hp = cq.stack([shaped, plain])
    both = cq.train_batch(_keys([5, 5]), hp, chunk_steps=700)
    alone = cq.train_batch(_keys([5]), cq.stack([plain]), chunk_steps=700)
    records = np.asarray(both.records)
    np.testing.assert_array_equal(records[..., 0], records[..., 1])  # return == length: reward 1 per step
    np.testing.assert_array_equal(records[1], np.asarray(alone.records)[0])
    assert not np.array_equal(np.asarray(both.q_table)[0], np.asarray(both.q_table)[1])  # shaping changes learning


@pytest.mark.parametrize(
    ("name", "kwargs"),
    [("lambda_ = 0", dict(lambda_=0.0)), ("n_step = 1", dict(n_step=1)), ("tilings = 1", dict(tilings=1))],
)
def test_degenerate_settings_are_exactly_the_plain_method(name, kwargs):
    """λ = 0 is one-step Q-learning, n = 1 is one-step, one tiling is plain bins,
    even in a batch that compiles traces, n-step returns and tile coding."""
    others = [
        cq.make_hparams(**COARSE, n_step=4, max_episodes=15),
        cq.make_hparams(**COARSE, tilings=3, lambda_=0.6, max_episodes=15),
    ]
    degenerate = cq.make_hparams(**COARSE, **kwargs, max_episodes=15)
    mixed = cq.train_batch(_keys([3, 4, 5]), cq.stack([*others, degenerate]), chunk_steps=600)
    plain = cq.train_batch(_keys([5]), cq.stack([cq.make_hparams(**COARSE, max_episodes=15)]), chunk_steps=600)
    np.testing.assert_array_equal(np.asarray(mixed.records)[2], np.asarray(plain.records)[0], name)
    rows = int(np.prod(COARSE["bins"]))
    np.testing.assert_array_equal(np.asarray(mixed.q_table)[2, :rows], np.asarray(plain.q_table)[0, :rows], name)


def test_sarsa_takes_the_action_it_bootstrapped_from():
    """SARSA's stored next action is the one the next step takes (on-policy)."""
    hp = _agent("sarsa", "coarse", "one", "epsilon_greedy", False, episodes=5)
    shapes = cq.Shapes.for_batch(cq.stack([hp]))
    state = trainer.init(jax.random.key(1), hp, shapes)
    step = jax.jit(trainer.step, static_argnames="shapes")
    taken = 0
    for _ in range(60):
        before = state
        state = step(state, hp, shapes=shapes)
        if int(before.next_action) >= 0 and int(state.episode) == int(before.episode):
            # The cart moved as the stored action pushes it, not as the other one would.
            def speed_after(action, start=before.env_state):
                return float(cq.env.step_env(start, jax.numpy.int32(action), hp.env)[1].x_dot)

            stored = int(before.next_action)
            got = float(state.env_state.x_dot)
            assert abs(speed_after(stored) - got) < 1e-5 < abs(speed_after(1 - stored) - got)
            taken += 1
    assert taken > 20


def test_double_q_learns_both_tables_and_acts_on_their_sum():
    """Double Q's coin sends updates to both tables, and the exported policy table is their sum."""
    hp = cq.stack([_agent("double_q", "coarse", "one", "epsilon_greedy", False, episodes=30)])
    shapes = cq.Shapes.for_batch(hp)
    state = cq.train_batch(_keys([0]), hp, chunk_steps=700)
    half = shapes.tilings * shapes.num_states  # Q_B is the table's second half
    a, b = np.asarray(state.q_table)[0, :half], np.asarray(state.q_table)[0, half:]
    assert np.count_nonzero(a) > 10 and np.count_nonzero(b) > 10 and not np.array_equal(a, b)
    np.testing.assert_array_equal(np.asarray(trainer.policy_table(state, hp, shapes))[0], a + b)


def test_trace_length_meets_the_documented_tolerance():
    """K is the smallest trace length whose dropped weight (γλ)^K is at most 1%."""
    for gamma, lam in itertools.product([0.9, 0.99, 1.0], [0.3, 0.7, 0.9]):
        k = hparams_lib.trace_length(cq.make_hparams(gamma=gamma, lambda_=lam))
        decay = np.float64(np.float32(gamma)) * np.float64(np.float32(lam))
        assert decay**k <= hparams_lib.TRACE_TOLERANCE < decay ** (k - 1)
