"""PBT's exploit/explore step (:func:`cartq_jax.sweep.pbt.exploit_explore`) on
small populations whose ranking can be worked out by hand."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cartq_jax.sweep import pbt

KEYS = 200
DIMS = pbt.make_dims(
    kinds=[pbt.CONTINUOUS, pbt.INTEGER, pbt.INTEGER, pbt.ORDINAL, pbt.FIXED],
    lows=[0.01, 1, 2, 0, 0],
    highs=[1.0, 100, 4, 0, 0],
    logs=[True, True, False, False, False],
    counts=[1, 1, 1, 5, 3],
)
# Ranked best first: 4, 2, 6, 0, 3, 7, 1, 5. Top = {4, 2}, bottom = {1, 5}.
SCORES = np.array([5, 1, 7, 3, 8, 0, 6, 2], np.float32)
TOP, BOTTOM = [4, 2], [1, 5]
VALUES = np.array([[0.5, 10, 2, 0, 2]] * 8, np.float32)  # (M, D)
VALUES[4] = [0.95, 50, 3, 1, 2]  # x1.2 clips the continuous dim to 1.0
VALUES[2] = [0.011, 90, 4, 3, 2]  # x0.8 clips it to 0.01, 90 x 1.2 to 100, 4 x 1.2 to 4
ONE_GROUP = np.zeros(8, np.int32)


def _step(key, scores, values, group, p):
    return pbt.exploit_explore(key, scores, values, group, DIMS, resample_probability=p)


_one = jax.jit(_step)
_many = jax.jit(jax.vmap(_step, in_axes=(0, None, None, None, None)))


def many(scores=SCORES, values=VALUES, group=ONE_GROUP, p=0.25, seed=0):
    """The step under ``KEYS`` keys, as NumPy arrays with a leading (KEYS,) axis."""
    step = _many(jax.random.split(jax.random.key(seed), KEYS), scores, values, group, p)
    return jax.tree.map(np.asarray, step)


@pytest.mark.parametrize(
    ("members", "quantile", "size"), [(8, 0.25, 2), (10, 0.25, 3), (3, 0.5, 1), (4, 0.5, 2), (2, 0.25, 1), (1, 0.25, 0)]
)
def test_quantile_size_is_rays_rule(members, quantile, size):
    assert pbt.quantile_size(members, quantile) == size


def test_quantile_outside_0_to_half_is_refused():
    with pytest.raises(ValueError, match="quantile"):
        pbt.quantile_size(8, 0.6)


def test_exactly_the_bottom_exploits_from_the_top_and_the_rest_keep_themselves():
    step = many()
    expected = np.isin(np.arange(8), BOTTOM)
    assert (step.exploited == expected).all()
    assert np.isin(step.parent[:, BOTTOM], TOP).all()
    rest = [m for m in range(8) if m not in BOTTOM]
    assert (step.parent[:, rest] == rest).all()
    np.testing.assert_array_equal(step.values[:, rest], np.broadcast_to(VALUES[rest], (KEYS, 6, 5)))


def test_perturbation_multiplies_by_a_factor_or_moves_one_choice():
    step = many(p=0.0)
    for i in BOTTOM:
        parent = step.parent[:, i]  # (KEYS,)
        source, got = VALUES[parent], step.values[:, i]  # (KEYS, D)
        for d, (low, high) in enumerate([(0.01, 1.0), (1, 100), (2, 4)]):
            down, up = source[:, d] * np.float32(0.8), source[:, d] * np.float32(1.2)
            if d > 0:  # integer dims round, then clip
                down, up = np.round(down), np.round(up)
            down, up = np.clip(down, np.float32(low), np.float32(high)), np.clip(up, np.float32(low), np.float32(high))
            assert ((got[:, d] == down) | (got[:, d] == up)).all(), d
            assert (got[:, d] == down).any() and (got[:, d] == up).any(), d  # both factors occur
        moved = got[:, 3] - source[:, 3]
        assert (np.abs(moved) == 1).all() and (moved == 1).any() and (moved == -1).any()
        assert (got[:, 4] == 2).all()  # FIXED
    # The clipped cases: 0.95 x 1.2 -> 1.0, 0.011 x 0.8 -> 0.01, 90 x 1.2 -> 100, 4 x 1.2 -> 4.
    from_2 = step.values[:, BOTTOM][step.parent[:, BOTTOM] == 2]
    from_4 = step.values[:, BOTTOM][step.parent[:, BOTTOM] == 4]
    assert set(from_4[:, 0]) == {np.float32(0.95) * np.float32(0.8), np.float32(1.0)}
    assert set(from_2[:, 0]) == {np.float32(0.01), np.float32(0.011) * np.float32(1.2)}
    assert set(from_2[:, 1]) == {72, 100} and set(from_2[:, 2]) == {3, 4}
    assert set(from_4[:, 1]) == {40, 60} and set(from_4[:, 2]) == {2, 4}


def test_resampling_stays_in_bounds_and_covers_the_range():
    step = many(p=1.0)
    got = step.values[:, BOTTOM].reshape(-1, 5)  # (2 KEYS, D)
    assert ((got[:, 0] >= np.float32(0.01)) & (got[:, 0] <= 1.0)).all()
    assert 0.35 < (got[:, 0] < 0.1).mean() < 0.65  # log-uniform on [0.01, 1]: half below 0.1
    assert (got[:, 1:4] == np.round(got[:, 1:4])).all()  # integers and indices are whole
    assert ((got[:, 1] >= 1) & (got[:, 1] <= 100)).all()
    assert 0.35 < (got[:, 1] <= 10).mean() < 0.65  # log-uniform on [1, 100]
    assert set(got[:, 2]) == {2, 3, 4}  # both bounds included
    assert set(got[:, 3]) == {0, 1, 2, 3, 4}  # every choice, none outside
    assert (got[:, 4] == 2).all()  # FIXED


def test_members_copy_only_within_their_group():
    # Ranked by index: top = {0, 1, 2}, bottom = {9, 10, 11}.
    scores = -np.arange(12, dtype=np.float32)
    group = np.array([0, 1, 0, 3, 3, 3, 3, 3, 3, 0, 1, 2], np.int32)
    values = np.tile(VALUES[:1], (12, 1))
    values[11] = [0.3, 7, 3, 4, 1]
    step = many(scores, values, group)
    assert set(step.parent[:, 9]) == {0, 2}  # group 0's top members, each chosen sometimes
    assert (step.parent[:, 10] == 1).all()
    assert (step.exploited[:, 9] & step.exploited[:, 10]).all()
    # Group 2 has no top member: member 11 keeps itself.
    assert (step.parent[:, 11] == 11).all() and not step.exploited[:, 11].any()
    assert (step.values[:, 11] == values[11]).all()


def test_nan_ranks_last():
    # Ranked: 1, 2, 3, 4, 5, 6, 7 (-inf), 0 (NaN). Top = {1, 2}, bottom = {7, 0}.
    scores = np.array([np.nan, 9, 8, 7, 6, 5, 4, -np.inf], np.float32)
    step = many(scores)
    assert (step.exploited == np.isin(np.arange(8), [0, 7])).all()
    assert np.isin(step.parent[:, [0, 7]], [1, 2]).all()


def test_ties_break_by_member_index():
    # Ranked: 0, 3, 5, 7 (score 1), then 1, 2, 4, 6 (0.0 and -0.0 tie). Top = {0, 3}, bottom = {4, 6}.
    scores = np.array([1, 0, -0.0, 1, 0, 1, 0.0, 1], np.float32)
    step = many(scores)
    assert (step.exploited == np.isin(np.arange(8), [4, 6])).all()
    assert set(step.parent[:, [4, 6]].ravel()) == {0, 3}


def test_the_same_key_gives_the_same_step():
    a = _one(jax.random.key(3), SCORES, VALUES, ONE_GROUP, 0.25)
    b = _one(jax.random.key(3), SCORES, VALUES, ONE_GROUP, 0.25)
    jax.tree.map(np.testing.assert_array_equal, a, b)
    c = many(seed=1)
    assert len({tuple(row) for row in c.values[:, BOTTOM].reshape(KEYS, -1)}) > KEYS // 2  # keys differ


def test_jit_with_a_traced_resample_probability_and_documented_dtypes():
    jitted = jax.jit(pbt.exploit_explore, static_argnames=("quantile", "factors"))
    step = jitted(jax.random.key(5), SCORES, VALUES, ONE_GROUP, DIMS, resample_probability=jnp.float32(0.5))
    assert step.parent.shape == (8,) and step.parent.dtype == jnp.int32
    assert step.exploited.shape == (8,) and step.exploited.dtype == jnp.bool_
    assert step.values.shape == (8, 5) and step.values.dtype == VALUES.dtype
    assert (np.asarray(step.exploited) == np.isin(np.arange(8), BOTTOM)).all()
    # Perturbed vs resampled, from the same compiled program.
    perturbed = jitted(jax.random.key(6), SCORES, VALUES, ONE_GROUP, DIMS, resample_probability=jnp.float32(0.0))
    assert set(np.asarray(perturbed.values)[BOTTOM, 1]) <= {40, 60, 72, 100}
    # Another quantile: 0.5 of 8 members is 4 each.
    half = jitted(jax.random.key(7), SCORES, VALUES, ONE_GROUP, DIMS, quantile=0.5)
    assert (np.asarray(half.exploited) == np.isin(np.arange(8), [3, 7, 1, 5])).all()
    assert np.isin(np.asarray(half.parent)[[3, 7, 1, 5]], [4, 2, 6, 0]).all()


def test_a_single_member_never_exploits():
    step = pbt.exploit_explore(jax.random.key(0), SCORES[:1], VALUES[:1], ONE_GROUP[:1], DIMS)
    assert np.asarray(step.parent).tolist() == [0] and not np.asarray(step.exploited).any()
    np.testing.assert_array_equal(step.values, VALUES[:1])


def test_make_dims_leaves_and_refusals():
    assert DIMS.kind.dtype == np.int32 and DIMS.count.dtype == np.int32 and DIMS.log.dtype == bool
    assert DIMS.low.dtype == jax.dtypes.canonicalize_dtype(np.float64) and DIMS.low.shape == (5,)
    with pytest.raises(ValueError, match="one length"):
        pbt.make_dims([0, 0], [0], [1], [False], [1])
    with pytest.raises(ValueError, match="low > 0"):
        pbt.make_dims([pbt.CONTINUOUS], [0.0], [1.0], [True], [1])
    with pytest.raises(ValueError, match="kinds"):
        pbt.make_dims([7], [0.0], [1.0], [False], [1])
