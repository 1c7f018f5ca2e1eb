"""The rung schedulers against independent oracles (``tests/_oracles.py``) on
curves whose every score is known: Hyperband's brackets against the table of
Li et al. (2018), ASHA's cutoff against Li et al. (2020) over many orders of
arrival, and the incumbent. The schedulers on real training are held against
the same oracles in ``tests/test_search.py``."""

import numpy as np
import pytest

from cartq_jax.sweep import halving
from tests import _oracles as oracle


def _constant_curves(quality: np.ndarray, seeds: int, episodes: int, window: int = 1) -> oracle.Curves:
    """Every seed of configuration c returns ``quality[c, s]`` in every episode (of length 1)."""
    returns = np.repeat(quality.reshape(len(quality), seeds, 1), episodes, axis=2).reshape(-1, episodes)
    return oracle.Curves(returns.astype(float), np.ones_like(returns, dtype=np.int64), seeds, window)


def _replay(source: halving.HalvingScheduler, curves: oracle.Curves, slots: int) -> halving.HalvingScheduler:
    return halving.replay(source, curves.returns, curves.lengths, curves.window, slots)


def _by_bracket(source: halving.HalvingScheduler) -> dict[int, list[int]]:
    brackets: dict[int, list[int]] = {}
    for c, state in enumerate(source.configs):
        brackets.setdefault(state.bracket, []).append(c)
    return brackets


@pytest.mark.parametrize("seed", [0, 1])
def test_hyperband_brackets_are_the_paper_table_for_r_81_and_eta_3(seed):
    # Hyperband's R = 81, η = 3 (Li et al. 2018, Table 1) is min_episodes 1: rungs 1, 3, 9, 27, 81.
    # The paper's brackets start 81 + 34 + 15 + 8 + 5 = 143 configurations.
    assert oracle.rungs(1, 3, 81) == [1, 3, 9, 27, 81]
    sizes = [oracle.HYPERBAND_R81_ETA3[s][0][0] for s in (4, 3, 2, 1, 0)]
    quality = np.random.default_rng(seed).permutation(143 * 2).reshape(143, 2) / 8.0  # distinct, exact in float32
    curves = _constant_curves(quality, 2, 81)
    source = _replay(halving.HalvingScheduler(143, 2, 81, 1, 3, brackets=5, metric="mean", seed=seed), curves, 16)
    members = _by_bracket(source)
    assert [len(members[b]) for b in range(5)] == sizes == [81, 34, 15, 8, 5]
    expected: dict[int, oracle.Outcome] = {}
    for b in range(5):
        s = 4 - b  # bracket b makes s = s_max - b halvings
        counts, first = oracle.HYPERBAND_R81_ETA3[s]
        at = [sum(e in source.configs[c].scores for c in members[b]) for e in oracle.rungs(1, 3, 81)]
        assert [n for n in at if n] == counts, (b, at)  # n_i at each of its rungs
        assert min(min(source.configs[c].scores) for c in members[b]) == first  # r_0 = R·η^(−s)
        expected.update(oracle.successive_halving(curves, members[b], oracle.rungs(1, 3, 81), b, 3, "mean"))
    oracle.assert_matches(source.configs, expected)
    # Ten configurations finish (1 + 1 + 1 + 2 + 5): the winner is the best of them at R.
    assert sum(o.status == "finished" for o in expected.values()) == 10
    assert source.winner() == oracle.winner(expected, 81)
    assert source.incumbent() == oracle.winner(expected, 81)


@pytest.mark.parametrize(
    "configs, brackets, ladder, eta, sizes",
    [
        # s_max = 2: weights ceil(3/3·9) = 9, ceil(3/2·3) = 5; 6 configurations 9:5 = 3.86 : 2.14.
        (6, 2, 3, 3, [4, 2]),
        # s_max = 3 (the default grid's rungs 100, 300, 900, 1000): weights 27, 12, 6 for 32 configurations
        # = 19.2 : 8.53 : 4.27, the largest remainder (0.53) gets the last one.
        (32, 3, 4, 3, [19, 9, 4]),
        # Shares below one still get one: weights 81, 34, 15, 8, 5 for 7 give 3.96 : 1.66 : 0.73 : 0.39 : 0.24.
        (7, 5, 5, 3, [3, 1, 1, 1, 1]),
        (5, 5, 5, 3, [1, 1, 1, 1, 1]),
        # η = 2, s_max = 2: weights ceil(3/3·4) = 4, ceil(3/2·2) = 3, ceil(3/1·1) = 3, 10 configurations: exact.
        (10, 3, 3, 2, [4, 3, 3]),
    ],
)
def test_bracket_sizes_apportion_hyperbands_weights(configs, brackets, ladder, eta, sizes):
    assert halving.bracket_sizes(configs, brackets, ladder, eta) == sizes


# Orders of arrival where the wrong cutoff (one that counts the arriving configuration) decides otherwise:
# the test asserts that, so it cannot pass by chance.
@pytest.mark.parametrize("slots, seed", [(1, 0), (3, 4), (5, 2)])
def test_asha_compares_each_arrival_with_those_recorded_before_it(slots, seed):
    # 40 configurations, 2 seeds, rungs 10, 30, 90 with η = 3; scores differ per configuration.
    rng = np.random.default_rng(seed)
    quality = rng.integers(-12, 12, size=(40, 2)) / 4  # exact in float32; ties between configurations happen
    curves = _constant_curves(quality, 2, 90)
    source = _replay(halving.HalvingScheduler(40, 2, 90, 10, 3, asynchronous=True, metric="median"), curves, slots)
    rows = source.rows()
    ladder = oracle.rungs(10, 3, 90)
    arrivals = {e: [c for c in range(40) if rows[c][f"arrival_at_{e}"] != ""] for e in ladder[:-1]}
    for e, order in arrivals.items():
        order.sort(key=lambda c, e=e: rows[c][f"arrival_at_{e}"])
    expected = oracle.asha(curves, range(40), ladder, 0, 3, "median", arrivals)
    oracle.assert_matches(source.configs, expected)
    assert [r["rung_reached"] for r in rows] == [expected[c].rung_reached for c in range(40)]
    assert source.winner() == oracle.winner(expected, 90)
    # The test has power: with the arrival's own score among the recorded, rung 10 would stop others.
    first = arrivals[ladder[0]]
    right = {c for c in first if expected[c].rung_reached == ladder[0]}
    recorded, wrong = [], set()
    for c in first:
        recorded.append(curves.score(c, ladder[0], "median"))
        if recorded[-1] < np.nanpercentile(recorded, 100 * (1 - 1 / 3)):
            wrong.add(c)
    assert wrong != right


def test_the_incumbent_is_the_best_at_the_deepest_rung():
    # Quality rises with the index at rung 10, and falls at rung 30 (curves that cross).
    returns = np.zeros((9, 90))
    returns[:, :10] = np.arange(9)[:, None]
    returns[:, 10:] = (9 - np.arange(9))[:, None]
    lengths = np.ones_like(returns, dtype=np.int64)
    curves = oracle.Curves(returns, lengths, 1, 1)
    source = _replay(halving.HalvingScheduler(9, 1, 90, 10, 3, metric="mean"), curves, 4)
    expected = oracle.successive_halving(curves, range(9), [10, 30, 90], 0, 3, "mean")
    oracle.assert_matches(source.configs, expected)
    leads = oracle.halving_leads(curves, expected, [10, 30, 90])
    assert [(h["config"], h["agent_steps"]) for h in source.history] == leads
    assert leads == [(8, 9 * 10), (6, 9 * 10 + 3 * 20)]  # 8 leads at rung 10; of 6, 7, 8 at rung 30, 6 returns most
    assert oracle.anytime_rows(leads, source.steps) == [(8, 90), (6, 90 + 60 + 60)]  # 6 trained on to 90
