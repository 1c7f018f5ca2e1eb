"""The trainer: batch invariance, chunk invariance, no recompiles, budgets,
validation, and a learning check with a real target."""

import jax
import numpy as np
import pytest

import cartq_jax as cq
from cartq_jax import trainer as train_lib

COARSE = dict(
    bins=(1, 1, 6, 12),
    bounds=((-4.8, 4.8), (-0.5, 0.5), (-0.418879, 0.418879), (-0.872665, 0.872665)),
)
LOG = {"schedule": "log", "minimum": 0.1, "divisor": 25}
# The known-good learner: coarse bins, log schedules, gamma 1, tutorial bootstrap.
SOLVER = dict(**COARSE, gamma=1.0, alpha=LOG, epsilon=LOG, bootstrap_terminal=True)


def _mixed_batch():
    return [
        cq.make_hparams(max_episodes=40),
        cq.make_hparams(**SOLVER, max_episodes=60),
        cq.make_hparams(bins=(3, 1, 8, 5), alpha=0.5, epsilon=0.2, total_steps=900, max_episodes=25),
        cq.make_hparams(
            **COARSE,
            epsilon={"schedule": "exponential", "start": 1.0, "end": 0.05, "rate": 0.9},
            env=cq.EnvParams(masspole=0.3, length=0.8, semi_implicit=True, sutton_barto_reward=True),
            q_init=1.0,
            max_episodes=30,
        ),
    ]


def _keys(seeds):
    return jax.vmap(lambda s: jax.random.fold_in(jax.random.key(2024), s))(np.asarray(seeds))


def _assert_same_agent(a: cq.TrainState, b: cq.TrainState, rows: int, episodes: int):
    np.testing.assert_array_equal(np.asarray(a.q_table)[:rows], np.asarray(b.q_table)[:rows])
    np.testing.assert_array_equal(np.asarray(a.returns)[:episodes], np.asarray(b.returns)[:episodes])
    np.testing.assert_array_equal(np.asarray(a.lengths)[:episodes], np.asarray(b.lengths)[:episodes])
    for field in ("step", "episode", "episodes_to_threshold", "steps_to_threshold", "recent_sum"):
        assert np.asarray(getattr(a, field)) == np.asarray(getattr(b, field)), field


def test_each_agent_in_a_mixed_batch_equals_the_agent_alone():
    agents = _mixed_batch()
    seeds = [3, 1, 4, 1]
    batch = cq.train_batch(_keys(seeds), cq.stack(agents), chunk_steps=700)
    for i, hp in enumerate(agents):
        alone = cq.train_batch(_keys([seeds[i]]), cq.stack([hp]), chunk_steps=1000)
        single = jax.tree.map(lambda leaf, i=i: leaf[i], batch)
        rows = cq.discretize.num_states(hp.bins)
        _assert_same_agent(single, jax.tree.map(lambda leaf: leaf[0], alone), rows, int(hp.max_episodes))
        # Each agent stops at its own budget: all its episodes, or its step budget first.
        assert int(single.episode) == int(hp.max_episodes) or int(single.step) == int(hp.total_steps)
    # Agents 1 and 3 share seed 1 but differ in hyperparameters: different runs.
    assert not np.array_equal(np.asarray(batch.returns[1][:30]), np.asarray(batch.returns[3][:30]))


def test_results_do_not_depend_on_chunking_or_batch_order():
    agents = _mixed_batch()
    hp = cq.stack(agents)
    shapes = cq.Shapes.for_batch(hp)
    one = cq.train_batch(_keys([0, 1, 2, 3]), hp, chunk_steps=5000, shapes=shapes)
    many = cq.train_batch(_keys([0, 1, 2, 3]), hp, chunk_steps=137, shapes=shapes)
    order = [2, 0, 3, 1]
    shuffled = cq.train_batch(_keys(np.array([0, 1, 2, 3])[order]), cq.stack([agents[i] for i in order]))
    for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(many), strict=True):
        np.testing.assert_array_equal(np.asarray(jax.random.key_data(a) if _is_key(a) else a),
                                      np.asarray(jax.random.key_data(b) if _is_key(b) else b))  # fmt: skip
    for pos, i in enumerate(order):
        rows, eps = cq.discretize.num_states(agents[i].bins), int(agents[i].max_episodes)
        _assert_same_agent(
            jax.tree.map(lambda leaf, i=i: leaf[i], one),
            jax.tree.map(lambda leaf, pos=pos: leaf[pos], shuffled),
            rows,
            eps,
        )


def _is_key(x):
    return jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def test_changing_hyperparameter_values_does_not_recompile():
    hp = cq.stack(_mixed_batch())
    shapes = cq.Shapes.for_batch(hp)
    state = cq.init_batch(_keys([0, 1, 2, 3]), hp, shapes)
    cq.run_batch(state, hp, shapes, 64)
    compiled = cq.run_batch._cache_size()
    other = cq.stack(
        [
            cq.make_hparams(bins=(2, 3, 4, 5), alpha=0.9, gamma=0.5, max_episodes=10),
            cq.make_hparams(**COARSE, epsilon=LOG, bootstrap_terminal=True, max_episodes=7),
            cq.make_hparams(bins=(11, 11, 11, 11), env=cq.EnvParams(force_mag=20.0), max_episodes=60),
            cq.make_hparams(**COARSE, alpha=LOG, stop_on_threshold=True, threshold=5.0, max_episodes=3),
        ]
    )
    state = cq.init_batch(_keys([5, 6, 7, 8]), other, shapes)
    cq.run_batch(state, other, shapes, 64)
    assert cq.run_batch._cache_size() == compiled


def test_budgets_and_records():
    hp = cq.stack(
        [
            cq.make_hparams(max_episodes=12),
            cq.make_hparams(max_episodes=50, total_steps=300),
        ]
    )
    state = cq.train_batch(_keys([0, 1]), hp, chunk_steps=64)
    assert np.asarray(state.episode).tolist()[0] == 12
    assert int(state.step[1]) == 300 and int(state.episode[1]) < 50
    lengths, returns = np.asarray(state.lengths), np.asarray(state.returns)
    # Episode lengths add up to the steps spent in finished episodes.
    assert lengths[0, :12].sum() == int(state.step[0])
    assert lengths[1].sum() <= 300
    np.testing.assert_array_equal(returns[0, :12], lengths[0, :12])  # reward 1 per step
    assert np.isnan(returns[0, 12:]).all() and (lengths[0, 12:] == 0).all()
    n = int(state.episode[0])  # 12 < window: the mean over all episodes so far
    assert float(train_lib.rolling_mean(state, cq.Shapes.for_batch(hp))[0]) == pytest.approx(returns[0, :n].mean())


def test_stop_on_threshold_freezes_the_agent_and_records_when():
    base = dict(**SOLVER, max_episodes=400)
    hp = cq.stack([cq.make_hparams(**base, threshold=100.0, stop_on_threshold=s) for s in (True, False)])
    state = cq.train_batch(_keys([9, 9]), hp, chunk_steps=2000, shapes=cq.Shapes.for_batch(hp, window=20))
    reached = int(state.episodes_to_threshold[0])
    assert 20 <= reached < 400
    assert int(state.episode[0]) == reached and int(state.episode[1]) == 400
    assert int(state.episodes_to_threshold[1]) == reached  # same seed, same run up to there
    assert int(state.steps_to_threshold[0]) == int(state.step[0])
    returns = np.asarray(state.returns[0])
    assert returns[reached - 20 : reached].mean() >= 100.0
    assert all(returns[k - 20 : k].mean() < 100.0 for k in range(20, reached))


def test_validation_names_the_field_and_range():
    cases = [
        (dict(alpha=1.5), "alpha must be in (0, 1], got 1.5"),
        (dict(alpha=0.0), "alpha must be in (0, 1]"),
        (dict(gamma=-0.1), "gamma must be in [0, 1]"),
        (dict(epsilon={"schedule": "linear", "start": 1.2, "end": 0, "step": 1e-5}), "epsilon.start"),
        (
            dict(epsilon={"schedule": "log", "minimum": 0.1, "divisor": 0}),
            "epsilon.divisor must be finite and > 0",
        ),
        (dict(bins=(11, 0, 11, 11)), "bins must be >= 1"),
        (dict(bounds=((1, -1), (-4, 4), (-0.2, 0.2), (-4, 4))), "bounds must be finite with low < high"),
        (dict(max_episodes=0), "max_episodes must be >= 1"),
        (dict(total_steps=0), "total_steps must be >= 1"),
        (dict(bins=(200, 200, 200, 200)), "Q-table of 12207.0 MiB"),
        # Lengths are recorded as float32: exact only up to 2**24.
        (dict(env=cq.EnvParams(max_steps_in_episode=2**24 + 1)), "env.max_steps_in_episode must be in 1..16777216"),
    ]
    for kwargs, message in cases:
        with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")):
            cq.validate(cq.make_hparams(**kwargs))
    batch = cq.stack([cq.make_hparams(), cq.make_hparams(gamma=2.0)])
    with pytest.raises(ValueError, match=r"gamma must be in \[0, 1\], got 2.0 \(agent 1\)"):
        cq.validate(batch)
    with pytest.raises(ValueError, match=r"Q-table of 0.1 MiB, must be <= 0.0954 MiB"):
        cq.validate(cq.make_hparams(), max_table_bytes=100_000)


def test_greedy_evaluation_and_rollout():
    hp = cq.make_hparams(**SOLVER, max_episodes=300)
    batch = cq.stack([hp, cq.make_hparams(**COARSE, max_episodes=1)])
    shapes = cq.Shapes.for_batch(batch)
    state = cq.train_batch(_keys([0, 1]), batch, shapes=shapes)
    untrained = state.q_table.at[1].set(0.0)  # all-zero table: greedy always pushes left
    returns, lengths = cq.evaluate_batch(_keys([10, 11]), untrained, batch, shapes, 20)
    returns, lengths = np.asarray(returns), np.asarray(lengths)
    assert returns.shape == (2, 20)
    np.testing.assert_array_equal(returns, lengths)
    assert returns[1].max() < 20
    assert returns[0].mean() > 5 * returns[1].mean()  # trained vs untrained
    paper_rules = cq.EnvParams(max_steps_in_episode=10_000)
    long, _ = cq.evaluate_batch(_keys([10, 11]), state.q_table, batch, shapes, 20, paper_rules)
    long = np.asarray(long)
    # Under the paper's rules episodes run past CartPole-v1's 500 steps, up to 10,000.
    assert long.max() <= 10_000 and (long[0] > 500).sum() >= 10
    np.testing.assert_array_equal(np.minimum(long, 500)[0], returns[0])  # same starts, same greedy play
    frames = cq.rollout(jax.random.key(5), state.q_table[1], _agent(batch, 1), shapes, 200)
    n = int(frames["length"])
    alive = np.asarray(frames["alive"])
    assert alive[:n].all() and not alive[n:].any()


def _agent(batch, i):
    return jax.tree.map(lambda leaf: leaf[i], batch)


def test_learning_coarse_bins_solve_cartpole():
    """Most of 16 seeds reach a 100-episode mean >= 475 within 1,000 episodes."""
    hp = cq.make_hparams(
        **COARSE,
        gamma=1.0,
        alpha=LOG,
        epsilon=LOG,
        bootstrap_terminal=True,
        max_episodes=1000,
        threshold=475.0,
    )
    state = cq.train_batch(_keys(range(16)), cq.stack([hp] * 16), chunk_steps=20_000)
    reached = np.asarray(state.episodes_to_threshold)
    assert (reached > 0).sum() >= 12, reached
    assert np.all(np.asarray(state.returns)[reached > 0, :] <= 500)
