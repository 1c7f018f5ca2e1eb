"""Searches inside the compiled sweep: successive halving, Hyperband brackets
and ASHA over a grid's configurations, streamed through fixed slots, and the
held-out ending every search shares."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

import cartq_jax as cq
from cartq_jax.sweep import agents as agents_lib
from cartq_jax.sweep import halving
from cartq_jax.sweep.config import load_config
from tests import _oracles as oracle
from tests._cli import FINAL_CHECKPOINT_ONLY, kill_once_written, sweep
from tests._cli import rows as _rows

# 6 configurations of coarse bins (they learn in tens of episodes) x 8 tuning seeds: enough for the
# IQM (the mean of the middle 4) to differ from the mean and the median.
SEEDS = 8
GRID = """
[run]
seed = 11
seeds = 8
max_episodes = 90
window = 10
threshold = 70.0
eval_episodes = 3
chunk_steps = {chunk}
checkpoint_seconds = {checkpoint}

[search]
method = "{method}"
min_episodes = 10
reduction_factor = 3
heldout_seeds = 4
{extra}

[grid]
alpha = [0.5, {{schedule = "log", minimum = 0.1, divisor = 25}}, 0.1]
epsilon = [{{schedule = "log", minimum = 0.1, divisor = 25}}]
gamma = [1.0]
bootstrap_terminal = [true]
discretizer = [
    {{bins = [1, 1, 6, 12], bounds = [[-4.8, 4.8], [-0.5, 0.5], [-0.418879, 0.418879], [-0.872665, 0.872665]]}},
    {{bins = [3, 3, 6, 6], bounds = [[-2.4, 2.4], [-2, 2], [-0.2095, 0.2095], [-2, 2]]}},
]
"""


def _grid(tmp_path: Path, method="halving", chunk=300, extra="", name="grid.toml", checkpoint=30) -> Path:
    """The grid file; ``checkpoint=0`` (a checkpoint after every chunk) for a run to kill."""
    path = tmp_path / name
    path.write_text(GRID.format(method=method, chunk=chunk, extra=extra, checkpoint=checkpoint))
    return path


SEARCH_FILES = ("search.csv", "anytime.csv", "heldout/summary.csv", "heldout/stats.csv")


@pytest.fixture(scope="module")
def searched(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("search")
    out = tmp / "halving"
    result = sweep("--config", _grid(tmp), "--out", out, "--workers", 1)
    assert result.returncode == 0, result.stderr
    meta = cq.open_search(out).metadata
    assert f"winner: configuration {meta['winner']}, held-out IQM {meta['heldout']['iqm']:.1f}" in result.stdout
    return out


@pytest.fixture(scope="module")
def full_grid(tmp_path_factory) -> Path:
    """The same grid trained in full on the same tuning seeds (method grid)."""
    tmp = tmp_path_factory.mktemp("grid")
    out = tmp / "grid"
    result = sweep("--config", _grid(tmp, method="grid"), "--out", out, "--workers", 1)
    assert result.returncode == 0, result.stderr
    return out


def test_a_search_writes_every_file(searched):
    for name in (*SEARCH_FILES, "best.toml", "config.toml", "metadata.json", "report.md", "plots/anytime.png"):
        assert (searched / name).exists(), name
    assert not (searched / "checkpoint").exists()
    rows = _rows(searched / "search.csv")
    assert [int(r["config"]) for r in rows] == list(range(6))
    # 6 configurations at rung 10 -> 2 at 30 -> 1 at 90 (the last rung, R).
    reached = sorted(int(r["rung_reached"]) for r in rows)
    assert reached == [10, 10, 10, 10, 30, 90]
    assert sum(r["status"] == "finished" for r in rows) == 1
    meta = cq.open_results(searched / "heldout").metadata
    import json

    top = json.loads((searched / "metadata.json").read_text())
    assert top["agent_steps_search"] == sum(int(r["agent_steps"]) for r in rows)
    assert top["agent_steps_heldout"] >= meta["agent_steps"] > 0
    assert top["agent_steps"] == top["agent_steps_search"] + top["agent_steps_heldout"]
    assert "What won" in (searched / "report.md").read_text()


def _curves(full_grid: Path) -> oracle.Curves:
    """The full grid's curves: the same agents as the search's, trained straight through."""
    data = cq.open_results(full_grid).dataset
    returns = data["episode_return"].values.reshape(6 * SEEDS, -1).astype(float)
    lengths = data["episode_length"].values.reshape(6 * SEEDS, -1).astype(np.int64)
    return oracle.Curves(returns, lengths, SEEDS, window=10)


def _assert_search_csv(rows: list[dict], expected: dict[int, oracle.Outcome], curves: oracle.Curves) -> None:
    """Every configuration's status, rung reached, agent-steps and score at every rung, as the rules say."""
    for c, want in expected.items():
        row = rows[c]
        assert (row["status"], int(row["rung_reached"])) == (want.status, want.rung_reached), c
        assert int(row["agent_steps"]) == curves.config_steps(c, want.rung_reached), c
        for e in (10, 30, 90):
            if e in want.scores:
                np.testing.assert_allclose(float(row[f"score_at_{e}"]), want.scores[e], rtol=1e-6, err_msg=str(c))
            else:
                assert row[f"score_at_{e}"] == "", (c, e)


def _heldout_iqm(folder: Path) -> float:
    from scipy import stats as scipy_stats

    final = cq.open_results(folder).dataset["final_mean"].values.reshape(-1).astype(float)
    return float(scipy_stats.trim_mean(final, 0.25))


def test_halving_follows_the_rules_on_real_training(searched, full_grid):
    # Paused agents resume exactly where they stopped, so the full grid's curves are the search's
    # up to every rung; the oracle (tests/_oracles.py) applies successive halving's rules to them.
    curves = _curves(full_grid)
    expected = oracle.successive_halving(curves, range(6), [10, 30, 90], 0, 3, "iqm")
    rows = _rows(searched / "search.csv")
    _assert_search_csv(rows, expected, curves)
    import json

    meta = json.loads((searched / "metadata.json").read_text())
    assert meta["winner"] == oracle.winner(expected, 90)
    total = sum(int(r["agent_steps"]) for r in rows)
    assert meta["agent_steps_search"] == total < int(cq.open_results(full_grid).metadata["agent_steps"])
    # anytime.csv: who led after each completed rung, and the agent-steps spent by then.
    leads = oracle.halving_leads(curves, expected, [10, 30, 90])
    anytime = _rows(searched / "anytime.csv")
    assert [(int(a["config"]), int(a["agent_steps"])) for a in anytime] == oracle.anytime_rows(leads, total)
    assert float(anytime[-1]["iqm"]) == pytest.approx(_heldout_iqm(searched / "heldout"), rel=1e-9)
    # With 8 seeds the IQM is its own statistic: a search ranking by another would write other scores.
    for metric in ("median", "mean"):
        other = oracle.successive_halving(curves, range(6), [10, 30, 90], 0, 3, metric)
        assert any(other[c].scores[10] != pytest.approx(expected[c].scores[10], rel=1e-6) for c in range(6))


@pytest.mark.parametrize("metric", ["iqm", "median", "mean"])
@pytest.mark.parametrize("brackets", [1, 2])
def test_every_metric_and_bracket_ranks_the_real_curves_by_the_rules(full_grid, metric, brackets):
    """The scheduler replayed on the real curves (``halving.replay``: the same decisions as in training,
    by the test above) against the oracle, for each metric and with Hyperband's brackets."""
    curves = _curves(full_grid)
    source = halving.replay(
        halving.HalvingScheduler(6, SEEDS, 90, 10, 3, brackets=brackets, metric=metric, seed=11),
        curves.returns, curves.lengths, curves.window, 16,
    )  # fmt: skip
    members = {b: [c for c in range(6) if source.configs[c].bracket == b] for b in range(brackets)}
    assert [len(m) for m in members.values()] == ([6] if brackets == 1 else [4, 2])  # weights 9 : 5, see below
    expected = {}
    for b, configs in members.items():  # bracket b starts at rung b
        expected.update(oracle.successive_halving(curves, configs, [10, 30, 90], b, 3, metric))
    oracle.assert_matches(source.configs, expected)
    assert source.winner() == oracle.winner(expected, 90)


def test_held_out_seeds_never_overlap_tuning_seeds_and_best_toml_reruns_them(searched, tmp_path):
    config = load_config(searched / "config.toml")
    best = load_config(searched / "best.toml")
    assert best.run.first_seed == config.run.first_seed + config.run.seeds and best.run.seeds == 4
    tuning = agents_lib.key_data(config.run.seed, 1, config.run.seeds, config.run.first_seed)[0]
    held = agents_lib.key_data(best.run.seed, 1, best.run.seeds, best.run.first_seed)[0]
    assert not {tuple(k) for k in tuning} & {tuple(k) for k in held}
    # `--config best.toml` gives the held-out folder again.
    result = sweep("--config", searched / "best.toml", "--out", tmp_path / "again")
    assert result.returncode == 0, result.stderr
    for name in ("summary.csv", "stats.csv"):
        assert (tmp_path / "again" / name).read_bytes() == (searched / "heldout" / name).read_bytes()


@pytest.mark.parametrize("layout", [("--workers", 2), ("--workers", 1, "--run.chunk-steps", 77)])
def test_a_search_does_not_depend_on_workers_or_chunks(searched, tmp_path, layout):
    out = tmp_path / "other"
    result = sweep("--config", searched / "config.toml", "--out", out, *layout)
    assert result.returncode == 0, result.stderr
    for name in SEARCH_FILES:
        assert (out / name).read_bytes() == (searched / name).read_bytes(), name
    assert load_config(out / "best.toml").grid == load_config(searched / "best.toml").grid


def test_a_search_resumed_after_kill_9_gives_identical_files(searched, tmp_path):
    # The reference is the search run straight through (chunks of 300 steps): its files do not depend
    # on the chunk size (the test above), and chunks of 50 give the checkpoints time to be killed.
    grid = _grid(tmp_path, chunk=50, checkpoint=0)
    out = tmp_path / "killed"
    kill_once_written(out / "checkpoint" / "stream.npz", "--config", grid, "--out", out, "--workers", 1)
    assert not (out / "search.csv").exists()
    result = sweep("--resume", "--out", out, *FINAL_CHECKPOINT_ONLY)
    assert result.returncode == 0, result.stderr
    for name in SEARCH_FILES:
        assert (out / name).read_bytes() == (searched / name).read_bytes(), name
    want = load_config(searched / "best.toml")
    # The resumed run wrote best.toml, with the checkpoint interval it was given.
    run = dataclasses.replace(want.run, chunk_steps=50, checkpoint_seconds=float(FINAL_CHECKPOINT_ONLY[1]))
    want = dataclasses.replace(want, run=run)
    assert load_config(out / "best.toml") == want


def test_asha_with_brackets_promotes_by_the_recorded_order_of_arrival(full_grid, tmp_path):
    out = tmp_path / "asha"
    result = sweep("--config", _grid(tmp_path, extra="asynchronous = true\nbrackets = 2"), "--out", out)
    assert result.returncode == 0, result.stderr
    rows = _rows(out / "search.csv")
    curves = _curves(full_grid)
    # Hyperband's weights for rungs 10, 30, 90 (s_max = 2, η = 3) are ceil(3/3·9) = 9 and ceil(3/2·3) = 5:
    # 6 configurations, 3.86 : 2.14, give brackets of 4 and 2; bracket 1 starts at rung 30.
    members = {b: [c for c, r in enumerate(rows) if r["bracket"] == str(b)] for b in (0, 1)}
    assert [len(members[0]), len(members[1])] == [4, 2]
    expected = {}
    for b, configs in members.items():
        arrivals = {}
        for e in (10, 30):
            arrived = [c for c in configs if rows[c][f"arrival_at_{e}"] != ""]
            arrivals[e] = sorted(arrived, key=lambda c, e=e: int(rows[c][f"arrival_at_{e}"]))
        expected.update(oracle.asha(curves, configs, [10, 30, 90], b, 3, "iqm", arrivals))
    _assert_search_csv(rows, expected, curves)
    import json

    assert json.loads((out / "metadata.json").read_text())["winner"] == oracle.winner(expected, 90)
    assert (out / "heldout" / "summary.csv").exists()


def test_successive_halving_keeps_the_top_third_with_ties_by_index():
    # 9 configurations, 2 seeds, scores known: rung 10 keeps 3, rung 30 keeps 1.
    quality = np.array([3.0, 1.0, 5.0, 5.0, 0.0, 2.0, 4.0, 5.0, 1.0])
    returns = np.repeat(quality, 2)[:, None] * np.ones((18, 90))
    source = halving.replay(halving.HalvingScheduler(9, 2, 90, 10, 3), returns, np.ones((18, 90)), 10, 4)
    assert [c.status for c in source.configs].count("finished") == 1
    assert [sorted(c.scores) for c in source.configs][2] == [10, 30, 90]  # 2, 3, 7 tie at 5: 2 wins
    assert {c for c, s in enumerate(source.configs) if 30 in s.scores} == {2, 3, 7}
    assert source.winner() == 2
    assert source.steps == 18 * 10 + 6 * 20 + 2 * 60


def test_asha_stops_below_the_cutoff_of_what_was_recorded():
    # One seed each, one slot: configurations reach rung 10 in index order.
    quality = np.array([1.0, 2.0, 0.5, 3.0])
    returns = quality[:, None] * np.ones((4, 90))
    source = halving.replay(
        halving.HalvingScheduler(4, 1, 90, 10, 3, asynchronous=True), returns, np.ones((4, 90)), 10, 1
    )
    # 0 is first (no cutoff): goes on; 1 beats the 67th percentile of [1]: on;
    # 2 is below that of [1, 2]: stops; 3 beats that of [1, 2, 0.5]: on.
    assert [c.status for c in source.configs][2] == "stopped"
    assert all(10 in c.scores for c in source.configs)
    assert 30 in source.configs[3].scores and 30 in source.configs[0].scores


def test_brackets_beyond_the_rungs_are_refused(tmp_path):
    out = tmp_path / "r"
    result = sweep("--config", _grid(tmp_path, extra="brackets = 4"), "--out", out)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "search.brackets must be <= 3" in lines[0], result.stderr
    assert not out.exists()


# --------------------------------------------------------------------------------------------- racing

RACE = 'test = "friedman"\nstep_seeds = 2\nepisode_rungs = true'
"""F-Race in two dimensions on the grid above: on its curves it moves 2 seeds along rungs 10 and 30 to 90, drops
two configurations at 4 seeds and ends at 8 (see the replay test below), so the real run pauses, resumes,
adds seeds and stops."""

RACE_SETTINGS = {"min_seeds": 2, "step_seeds": 2, "max_seeds": SEEDS, "test": "friedman", "confidence": 0.95}


@pytest.fixture(scope="module")
def raced(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("race")
    out = tmp / "race"
    result = sweep("--config", _grid(tmp, method="race", extra=RACE), "--out", out, "--workers", 1)
    assert result.returncode == 0, result.stderr
    return out


def _race_expected(curves: oracle.Curves, ladder, **settings):
    return oracle.race(curves, 6, ladder, metric="iqm", seed=11, **{**RACE_SETTINGS, **settings})


def test_a_race_follows_the_rules_on_real_training(raced, full_grid):
    # Paused agents resume exactly where they stopped and a new seed trains as it would in the grid, so
    # the full grid's curves are the race's; the oracle (tests/_oracles.py) applies the race's rules to them.
    import json

    curves = _curves(full_grid)
    expected, stages = _race_expected(curves, [10, 30, 90])
    assert [s["eliminated"] for s in stages] == [0, 0, 0, 2, 0, 0] and stages[-1]["seeds"] == SEEDS
    rows = _rows(raced / "search.csv")
    ladder = [10, 30, 90]
    for c, want in expected.items():
        row = rows[c]
        got = (row["status"], int(row["seeds"]), int(row["stage"]), int(row["rung_reached"]))
        assert got == (want.status, want.seeds, want.stage, ladder[want.rung]), c
        steps = sum(curves.steps(c * SEEDS + s, ladder[want.rung]) for s in range(want.seeds))
        assert int(row["agent_steps"]) == steps, c
        last_at = {stages[k]["episodes"]: score for k, score in sorted(want.scores.items())}
        for e in ladder:
            if e in last_at:
                np.testing.assert_allclose(float(row[f"score_at_{e}"]), last_at[e], rtol=1e-6, err_msg=str(c))
            else:
                assert row[f"score_at_{e}"] == "", (c, e)
    meta = json.loads((raced / "metadata.json").read_text())
    assert meta["winner"] == stages[-1]["incumbent"]
    assert 0 <= meta["search_timings_s"]["race_tests"] <= meta["search_timings_s"]["search"]  # the tests' own cost
    assert meta["agent_steps_search"] == sum(int(r["agent_steps"]) for r in rows) == stages[-1]["agent_steps"]
    # anytime.csv: who led after each stage, dated to the agent-steps spent by then.
    leads = [
        (s["incumbent"], s["agent_steps"])
        for k, s in enumerate(stages)
        if k == 0 or s["incumbent"] != stages[k - 1]["incumbent"]
    ]
    anytime = _rows(raced / "anytime.csv")
    assert [(int(a["config"]), int(a["agent_steps"])) for a in anytime] == oracle.anytime_rows(
        leads, stages[-1]["agent_steps"]
    )
    report = (raced / "report.md").read_text()
    assert "## Stages" in report and f"| 3 | 4 | 90 | 6 | 2 | {stages[3]['incumbent']} |" in report


@pytest.mark.parametrize("test", ["bootstrap", "friedman"])
@pytest.mark.parametrize(("episode_rungs", "min_seeds", "step_seeds"), [(False, 2, 1), (True, 3, 2), (True, 2, 1)])
@pytest.mark.parametrize("rung_metric", ["auc", "rolling"])
def test_every_race_setting_follows_the_rules_on_the_real_curves(
    full_grid, test, episode_rungs, min_seeds, step_seeds, rung_metric
):
    """The race scheduler replayed on the real curves (the same decisions as in training, by the test above)
    against the oracle, for both tests, in one and two dimensions, under both rung metrics."""
    from cartq_jax.sweep import race

    curves = _curves(full_grid)
    settings = {"test": test, "min_seeds": min_seeds, "step_seeds": step_seeds, "rung_metric": rung_metric}
    source = race.RaceScheduler(
        6, SEEDS, 90, min_episodes=10, reduction_factor=3, episode_rungs=episode_rungs, seed=11, **settings
    )
    halving.replay(source, curves.returns, curves.lengths, curves.window, 16)
    ladder = [10, 30, 90] if episode_rungs else [90]
    expected, stages = _race_expected(curves, ladder, **settings)
    got = [(c.status, c.seeds, c.stage, c.rung) for c in source.configs]
    assert got == [(o.status, o.seeds, o.stage, o.rung) for o in expected.values()]
    assert source.stages == stages
    assert source.winner() == stages[-1]["incumbent"]
    for c, want in expected.items():
        np.testing.assert_allclose(
            [source.configs[c].scores[k] for k in want.scores], list(want.scores.values()), rtol=1e-6
        )


def test_a_race_eliminates_only_what_its_test_beats():
    # 4 configurations x 6 seeds with known final scores (one episode each, window 1): 1 is far below 0 on every
    # seed, 2 ties 0 on every seed, 3 is 0 shifted down by less than the seed-to-seed spread.
    from cartq_jax.sweep import race

    base = np.array([100.0, 140.0, 90.0, 130.0, 120.0, 110.0])
    returns = np.stack([base, base - 80, base, base - 5]).reshape(-1, 1)  # (configs * seeds, 1 episode)
    status = {}
    for test in ("bootstrap", "friedman"):
        source = halving.replay(race.RaceScheduler(4, 6, 1, min_seeds=6, test=test), returns, np.ones((24, 1)), 1, 24)
        status[test] = [c.status for c in source.configs]
        assert source.winner() == 0  # 0 and 2 tie: the lower index leads
    # The bootstrap compares distributions: 3's scores overlap 0's, so P(3 > 0)'s CI reaches 0.5. Friedman
    # compares ranks within each seed, where 3 is below 0 every time, and drops it too.
    assert status["bootstrap"] == ["finished", "stopped", "finished", "finished"]
    assert status["friedman"] == ["finished", "stopped", "finished", "stopped"]


def test_the_race_tests_agree_with_the_oracles_on_tied_scores():
    # Returns of 500 (a solved CartPole) tie often: small integer scores make ties in nearly every block.
    from cartq_jax.sweep import race

    rng = np.random.default_rng(0)
    dropped_any = 0
    for _ in range(300):
        k, n = int(rng.integers(2, 6)), int(rng.integers(2, 9))
        scores = rng.integers(0, 4, size=(k, n)).astype(float)
        keep, best = race.friedman_keep(scores, 0.9)
        want_best, want_dropped = oracle.f_race(list(range(k)), dict(enumerate(scores)), 0.9)
        assert (best, sorted(np.flatnonzero(~keep).tolist())) == (want_best, sorted(want_dropped)), scores
        dropped_any += bool(want_dropped)
    assert dropped_any > 5  # the comparison saw eliminations, not only "no difference"
    # An upper bound of exactly 0.5 is not "below 0.5": x = [1, 2] against y = [2, 3] resamples to [2, 2] vs
    # [2, 2] (P = 0.5) in 1/16 of the draws, more than the 2.5% above the 95% CI's upper bound.
    source = race.RaceScheduler(2, 2, 1, test="bootstrap")
    halving.replay(source, np.array([[2.0], [3.0], [1.0], [2.0]]), np.ones((4, 1)), 1, 4)
    assert [c.status for c in source.configs] == ["finished", "finished"]
    assert (
        oracle.poi_upper_bound(np.array([1.0, 2]), np.array([2.0, 3]), 0.95, np.random.default_rng([0, 0]), 2000) == 0.5
    )


def test_a_race_resumed_after_kill_9_on_another_layout_gives_identical_files(raced, tmp_path):
    # Killed in chunks of 50 steps on one worker, resumed on two: the files equal the straight run's.
    grid = _grid(tmp_path, method="race", chunk=50, extra=RACE, checkpoint=0)
    out = tmp_path / "killed"
    kill_once_written(out / "checkpoint" / "stream.npz", "--config", grid, "--out", out, "--workers", 1)
    assert not (out / "search.csv").exists()
    result = sweep("--resume", "--out", out, "--workers", 2, *FINAL_CHECKPOINT_ONLY)
    assert result.returncode == 0, result.stderr
    for name in SEARCH_FILES:
        assert (out / name).read_bytes() == (raced / name).read_bytes(), name


SPACE_RACE = """
[run]
seed = 3
seeds = 4
max_episodes = 40
window = 10
eval_episodes = 0

[search]
method = "race"
trials = 6
heldout_seeds = 2

[grid]
epsilon = [{schedule = "log", minimum = 0.1, divisor = 25}]
bins = [[1, 1, 6, 12]]
bounds = [[[-4.8, 4.8], [-0.5, 0.5], [-0.418879, 0.418879], [-0.872665, 0.872665]]]

[space]
alpha = {schedule = "log", minimum = {low = 0.05, high = 0.5, log = true}, divisor = 25}
gamma = {low = 0.9, high = 1.0}
bootstrap_terminal = {choices = [false, true]}
"""


def test_a_race_over_a_space_iterates_as_irace_on_any_layout(tmp_path):
    from cartq_jax.sweep import config as config_lib
    from cartq_jax.sweep import race, samplers

    path = tmp_path / "space.toml"
    path.write_text(SPACE_RACE)
    out = tmp_path / "race"
    result = sweep("--config", path, "--out", out, "--workers", 1)
    assert result.returncode == 0, result.stderr
    config = load_config(path)
    space = config_lib.space_params(config)
    # 3 searched parameters: floor(2 + log2 3) = 3 races of 2 new configurations each; the first race's are the
    # first draws of sampler = "random" (Optuna's RandomSampler seeded with [run] seed).
    assert race.irace_iterations(len(space)) == 3
    optuna = samplers._optuna()
    study = optuna.create_study(sampler=samplers.make_sampler("random", 3), direction="maximize")
    first = [samplers.suggest(study.ask(), space) for _ in range(2)]
    rows = _rows(out / "search.csv")
    assert [int(r["iteration"]) for r in rows] == [0, 0, 1, 1, 2, 2]
    for row, draw in zip(rows, first, strict=False):
        assert float(row["gamma"]) == pytest.approx(draw["gamma"], rel=1e-12)
        assert f"'minimum': {draw['alpha.minimum']!r}" in row["alpha"]
    for row in rows:  # every later sample stays in its range
        assert 0.9 <= float(row["gamma"]) <= 1.0 and row["bootstrap_terminal"] in ("true", "false")
    import json

    meta = json.loads((out / "metadata.json").read_text())
    assert rows[meta["winner"]]["status"] == "finished" and int(rows[meta["winner"]]["stage"]) == max(
        int(r["stage"]) for r in rows
    )
    assert load_config(out / "best.toml").space == {}  # the winner as a plain grid on the held-out seeds
    # The samples and the decisions depend on the seed alone: two workers and other chunks give the same files.
    again = tmp_path / "again"
    result = sweep("--config", path, "--out", again, "--workers", 2, "--run.chunk-steps", 77)
    assert result.returncode == 0, result.stderr
    for name in ("search.csv", "anytime.csv"):
        assert (again / name).read_bytes() == (out / name).read_bytes(), name


def test_sampling_around_elites_follows_iraces_model():
    from cartq_jax.sweep import race
    from cartq_jax.sweep.config import Choices, Range

    space = {"x": Range(1.0, 100.0, log=True), "n": Range(1, 5, integer=True), "c": Choices(("a", "b", "c"))}
    model = race.uniform_model(space)
    assert model.sd["x"] == pytest.approx(np.log(100) / 2) and model.sd["n"] == 2.0
    assert model.probabilities["c"] == pytest.approx((1 / 3,) * 3)
    elites = [({"x": 10.0, "n": 2, "c": "b"}, model), ({"x": 50.0, "n": 4, "c": "a"}, model)]
    drawn = race.sample_around(space, elites, 400, 1, 4, np.random.default_rng(0))
    assert len(drawn) == 400
    for sample, child in drawn:
        assert 1.0 <= sample["x"] <= 100.0 and sample["n"] in range(1, 6) and sample["c"] in ("a", "b", "c")
        assert child.sd["x"] == pytest.approx(model.sd["x"] * (1 / 400) ** (1 / 3))  # shrinks with the sample size
        # A choice moves a quarter (iteration 1 of 4) of the way to the parent's.
        assert max(child.probabilities["c"]) == pytest.approx(1 / 3 * 0.75 + 0.25)
    # The better elite is the parent twice as often (rank weights 2 : 1): its choice "b" is drawn more often.
    picks = [s["c"] for s, _ in drawn]
    assert picks.count("b") > picks.count("a") > picks.count("c")
    assert race.sample_around(space, elites, 0, 1, 4, np.random.default_rng(0)) == []
