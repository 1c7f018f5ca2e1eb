"""Optuna's samplers and pruners, and population-based training, inside the
compiled sweep: real searches through the CLI, their study database,
lineage, held-out replays, reproducibility and kill -9 resumes."""

from pathlib import Path

import numpy as np
import optuna
import pytest
import xarray as xr

from cartq_jax.engine import workers
from cartq_jax.engine.scheduler import Scheduler, Work
from cartq_jax.hparams import Shapes, stack
from cartq_jax.sweep import agents as agents_lib
from cartq_jax.sweep import config as config_lib
from cartq_jax.sweep import folder, pbt, search
from tests._cli import FINAL_CHECKPOINT_ONLY, kill_once_written, run_many, sweep
from tests._cli import rows as _rows
from tests._pruner_replay import assert_pruned_as_optuna_replays, documented_pruner

SPACE = """
[run]
seed = 5
seeds = 3
max_episodes = 60
window = 10
threshold = 50.0
chunk_steps = {chunk}
checkpoint_seconds = {checkpoint}

[search]
method = "{method}"
min_episodes = 10
reduction_factor = 3
heldout_seeds = 3
{extra}

[grid]
bootstrap_terminal = [true]
bounds = [[[-4.8, 4.8], [-0.5, 0.5], [-0.418879, 0.418879], [-0.872665, 0.872665]]]

[space]
alpha = {{low = 0.05, high = 0.5, log = true}}
gamma = {{low = 0.9, high = 1.0}}
epsilon = {{schedule = "log", minimum = {{low = 0.02, high = 0.3}}, divisor = 25}}
bins = {{choices = [[1, 1, 6, 12], [1, 1, 3, 6]]}}
"""

OPTUNA = 'sampler = "tpe"\ntrials = 8\npruner = "halving"'
PBT = "trials = 8\ninterval = 20"


def _config(tmp_path: Path, method: str, extra: str, chunk: int = 400, name: str = "space.toml", checkpoint=30) -> Path:
    """The config file; ``checkpoint=0`` (a checkpoint after every chunk) for a run to kill."""
    path = tmp_path / name
    path.write_text(SPACE.format(method=method, extra=extra, chunk=chunk, checkpoint=checkpoint))
    return path


def _study(out: Path):
    return optuna.load_study(study_name="cartq_jax", storage=f"sqlite:///{out / 'study.db'}")


@pytest.fixture(scope="module")
def tpe(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("tpe")
    out = tmp / "tpe"
    result = sweep("--config", _config(tmp, "optuna", OPTUNA, chunk=40), "--out", out, "--workers", 1)
    assert result.returncode == 0, result.stderr
    return out


@pytest.fixture(scope="module")
def population(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("pbt")
    out = tmp / "pbt"
    result = sweep("--config", _config(tmp, "pbt", PBT), "--out", out, "--workers", 1)
    assert result.returncode == 0, result.stderr
    return out


# ------------------------------------------------------------------ optuna


def test_an_optuna_search_keeps_its_study_in_study_db(tpe):
    for name in ("study.db", "search.csv", "best.toml", "heldout/summary.csv", "report.md", "plots/anytime.png"):
        assert (tpe / name).exists(), name
    assert not (tpe / "checkpoint").exists()
    study = _study(tpe)
    rows = _rows(tpe / "search.csv")
    assert len(study.trials) == len(rows) == 8  # one Optuna trial per configuration
    states = {"complete": "COMPLETE", "pruned": "PRUNED"}
    assert [t.state.name for t in study.trials] == [states[r["status"]] for r in rows]
    # Every decision is the one Optuna's SuccessiveHalvingPruner(min_resource=10,
    # reduction_factor=3), replayed on the recorded reports in their order, makes.
    replay = assert_pruned_as_optuna_replays(tpe / "study.db", documented_pruner("halving", 10, 3, 60), [10, 30])
    assert any(replay.decisions.values()) and not all(replay.decisions.values())
    for trial, row in zip(study.trials, rows, strict=True):
        # Intermediate values are the rung scores the search recorded.
        for step, value in trial.intermediate_values.items():
            assert value == pytest.approx(float(row[f"score_at_{step}"]))
        assert float(row["gamma"]) == pytest.approx(trial.params["gamma"])
        assert set(trial.intermediate_values) <= {10, 30}
    # The winner is the best complete trial, and best.toml is that configuration.
    assert study.best_trial.number == int(_rows(tpe / "anytime.csv")[-1]["config"])
    best = config_lib.load_config(tpe / "best.toml")
    assert best.grid["gamma"] == (pytest.approx(study.best_trial.params["gamma"]),)
    assert best.run.first_seed == 3 and best.run.seeds == 3 and not best.space


def test_samplers_are_seeded_and_differ(tmp_path):
    params = {}
    for sampler in ("random", "cmaes", "qmc"):
        extra = f'sampler = "{sampler}"\ntrials = 4\npruner = "none"'
        config = config_lib.load_config(_config(tmp_path, "optuna", extra, name=f"{sampler}.toml"))
        drawn = []
        for _ in range(2):
            source = search.make_scheduler(config)
            work = [(w.agent, w.limit) for w in source.take(12)]
            # 12 free slots ask all 4 trials at once, each seed of each to max_episodes (no pruner).
            assert work == [(a, 60) for a in range(12)], sampler
            drawn.append([t.sample for t in source.trials])
        assert drawn[0] == drawn[1], sampler  # the same seed draws the same trials
        assert len({str(sample) for sample in drawn[0]}) == 4, sampler  # four different trials
        params[sampler] = drawn[0]
    # Until a trial completes, CMA-ES draws with a RandomSampler of the same seed: QMC differs.
    assert params["random"] != params["cmaes"] or params["random"] != params["qmc"]


def test_an_optuna_search_resumed_after_kill_9_reopens_the_same_study(tpe, tmp_path):
    """A second run of the same command, killed and resumed, asks for the
    same trials and makes the same decisions as the first."""
    config = _config(tmp_path, "optuna", OPTUNA, chunk=40, checkpoint=0)
    reference = tpe
    out = tmp_path / "killed"
    kill_once_written(out / "study.db", "--config", config, "--out", out, "--workers", 1)
    # The database on disk is a checkpoint's study: every trial whole, none told twice.
    killed = _study(out)
    assert all(t.state.name in ("RUNNING", "COMPLETE", "PRUNED") for t in killed.trials)
    result = sweep("--resume", "--out", out, "--workers", 1)  # the same layout: the same order of reports
    assert result.returncode == 0, result.stderr
    assert (out / "search.csv").read_bytes() == (reference / "search.csv").read_bytes()
    # The same trials, decisions, and reports in the same order.
    assert [(t.params, t.value, t.state, t.user_attrs) for t in _study(out).trials] == [
        (t.params, t.value, t.state, t.user_attrs) for t in _study(reference).trials
    ]


# --------------------------------------------------------------------- pbt


def test_pbt_writes_its_lineage_and_exploits_by_the_rules(population):
    for name in ("lineage.csv", "schedule.csv", "search.csv", "results.nc", "heldout.csv", "report.md"):
        assert (population / name).exists(), name
    rows = _rows(population / "lineage.csv")
    generations = 3  # steps at episodes 20 and 40, then the last stretch to 60
    assert len(rows) == generations * 8
    by = {(int(r["generation"]), int(r["member"])): r for r in rows}
    n = pbt.quantile_size(8, 0.25)
    exploits = 0
    for g in range(1, generations):
        before = np.asarray([float(by[(g - 1, m)]["score"]) for m in range(8)])
        order = sorted(range(8), key=lambda m: (-before[m], m))
        top, bottom = set(order[:n]), set(order[-n:])
        for m in range(8):
            row = by[(g, m)]
            if row["exploited"] == "true":
                exploits += 1
                assert m in bottom and int(row["parent"]) in top
                assert (
                    row["discretizer"] == by[(g - 1, int(row["parent"]))]["discretizer"]
                )  # the table's shape comes along
            else:
                # One group: every bottom member exploits, so the others are the rest.
                assert int(row["parent"]) == m and m not in bottom
                assert {k: row[k] for k in ("alpha", "gamma", "discretizer")} == {
                    k: by[(g - 1, m)][k] for k in ("alpha", "gamma", "discretizer")
                }
    assert exploits == n * (generations - 1)  # one group: every bottom member finds a parent
    data = xr.open_dataset(population / "results.nc")
    assert data["parent"].shape == (generations, 8)
    assert data["returns"].shape == (8, 3, 60)
    winner = int(data.attrs["winner"])
    assert float(data["score"][-1, winner]) == float(np.nanmax(data["score"][-1]))


def test_pbt_schedule_follows_the_winners_lineage(population):
    """``schedule.csv`` is the winner's line of descent as ``results.nc``
    records it: the member with the best score at the end (its scores the IQM
    over seeds of the mean of the last 10 returns of each generation in
    ``returns``), then each generation's parent, with the values each trained
    with. ``tests/test_search_oracles_optuna_pbt.py`` checks those values
    against what the engine trained."""
    import scipy.stats

    data = xr.open_dataset(population / "results.nc")
    returns = data["returns"].values  # (member, seed, episode)
    for g, end in enumerate((20, 40, 60)):
        own = scipy.stats.trim_mean(returns[:, :, end - 10 : end].mean(axis=2), 0.25, axis=1)
        np.testing.assert_allclose(data["score"][g].values, own, rtol=1e-6)
    final = data["score"][-1].values
    member = int(np.argmax(final))  # the first of any tie
    assert int(data.attrs["winner"]) == member
    expected = []
    for g in (2, 1, 0):
        expected.append((g, member))
        member = int(data["parent"][g, member])
    schedule = _rows(population / "schedule.csv")
    for got, (g, m) in zip(schedule, expected[::-1], strict=True):
        assert int(got["first_episode"]) == int(data["first_episode"][g]) == 20 * g
        for k in ("alpha", "gamma"):
            assert float(got[k]) == pytest.approx(float(data[f"value_{k}"][g, m]), rel=1e-6)
        assert got["discretizer"] == str(data["value_discretizer"][g, m].values)


def test_a_constant_schedule_replays_as_plain_training(tmp_path):
    """Pausing at every segment and resuming with the same hyperparameters
    changes nothing: the replay equals the configuration trained straight."""
    config = config_lib.load_config(_config(tmp_path, "pbt", PBT))
    sample = {"alpha": 0.3, "gamma": 0.97, "epsilon.minimum": 0.1, "discretizer": config.space["discretizer"].values[0]}
    values = config_lib.space_values(config, sample)
    _, finals = search.replay_schedule(
        config, [(0, sample), (20, sample), (40, sample)], tmp_path / "ckpt", workers=1, budget_bytes=1 << 28
    )
    held = search.heldout_config(config, values)
    _, hps = agents_lib.build_agents(held, 1 << 28)
    results, _, _ = workers.train_agents(
        hps,
        agents_lib.key_data(held.run.seed, 1, held.run.seeds, held.run.first_seed),
        folder.settings(held.run),
        tmp_path / "plain",
        window=held.run.window,
        memory_budget_bytes=1 << 28,
        resume=False,
    )
    np.testing.assert_array_equal(finals, results.final_mean.astype(float))


def test_pbt_resumed_after_kill_9_gives_identical_files(population, tmp_path):
    config = _config(tmp_path, "pbt", PBT, chunk=40, checkpoint=0)
    out = tmp_path / "killed"
    kill_once_written(out / "checkpoint" / "stream.npz", "--config", config, "--out", out, "--workers", 1, settle=0.5)
    result = sweep("--resume", "--out", out, *FINAL_CHECKPOINT_ONLY)
    assert result.returncode == 0, result.stderr
    # Chunk size does not change a run (tests/test_stream.py), so the module's run is the reference.
    for name in ("lineage.csv", "schedule.csv", "search.csv", "heldout.csv"):
        assert (out / name).read_bytes() == (population / name).read_bytes(), name


# ------------------------------------------------------------ the driver's copies


class CopyingScheduler(Scheduler):
    """Agents 0 and 1 pause at episode 5; agent 1 takes agent 0's learner,
    and both end there (their budget cut to 5 episodes)."""

    reactive = True

    def __init__(self, ending):
        super().__init__()
        self.ending, self.paused = ending, set()
        self.resume([Work(0, 5), Work(1, 5)])

    def on_result(self, stop):
        if stop.complete:
            return
        self.paused.add(stop.agent)
        if self.paused == {0, 1}:
            self.copy(1, 0)
            self.resume(Work(a, 5, hp) for a, hp in enumerate(self.ending))  # done: they stop at once


def test_a_copy_gives_the_agent_the_others_tables():
    from cartq_jax.hparams import make_hparams

    hps = [make_hparams(bins=(1, 1, 6, 12), max_episodes=10, alpha=a) for a in (0.5, 0.1)]
    ending = [make_hparams(bins=(1, 1, 6, 12), max_episodes=5, alpha=a) for a in (0.5, 0.1)]
    table = stack(hps)
    shapes = Shapes.for_batch(table)
    keys = agents_lib.key_data(3, 1, 2)
    pool = workers.make_pool(shapes, 2, folder.settings(config_lib.RunConfig(eval_episodes=0)), 1 << 28, 1, 8)
    outcome, _, _ = workers.stream_agents(
        CopyingScheduler(ending), table, keys, shapes, pool, None, resume=False, evaluate=False
    )
    first, second = outcome.finished[0], outcome.finished[1]
    np.testing.assert_array_equal(second.policy, first.policy)  # agent 0's table, in agent 1
    assert not np.array_equal(second.records, first.records)  # its own history


@pytest.mark.parametrize(
    "change, message",
    [
        (("sampler = \"tpe\"", "sampler = \"sobol\""), 'search.sampler: unknown sampler "sobol"; valid: tpe, cmaes'),
        (("pruner = \"halving\"", "pruner = \"median\""), 'unknown pruner "median"; valid: none, halving, hyperband'),
        (("method = \"optuna\"", "method = \"grid\""), 'needs search.method = "optuna", "pbt" or "race", got "grid"'),
        (("gamma = {low = 0.9, high = 1.0}", "gamma = {low = 1.0, high = 0.9}"), "space.gamma: low must be < high"),
        (("high = 1.0}", "high = 1.5}"), "space.gamma.high must be <= 1, got 1.5"),
        (("alpha = {low = 0.05,", "alpha = {low = 0.0,"), "space.alpha: log = true needs low > 0, got 0.0"),
        (("gamma = {low", "gama = {low"), "[space] unknown key 'gama' (did you mean 'gamma'?)"),
        (("trials = 8", "trials = 0"), "search.trials must be >= 1, got 0"),
    ],
)  # fmt: skip
def test_bad_input_gets_one_line_and_exit_2_before_anything_is_written(tmp_path, capsys, change, message):
    from experiments import sweep as sweep_cli

    path = _config(tmp_path, "optuna", OPTUNA)
    path.write_text(path.read_text().replace(*change))
    assert sweep_cli.main(["--no-progress", "--config", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and message in err, err
    assert not (tmp_path / "out").exists()


BAD_PBT = [
    (("interval = 20", "interval = 0"), "search.interval must be >= 1, got 0"),
    (("interval = 20", "interval = 60"), "search.interval must be < run.max_episodes (60), got 60"),
    (("interval = 20", "interval = 20\nquantile = 0.6"), "search.quantile must be <= 0.5, got 0.6"),
]


@pytest.fixture(scope="module")
def bad_pbt_runs(tmp_path_factory) -> dict:
    """Every change of :data:`BAD_PBT` through the real command line, in one subprocess
    (:func:`tests._cli.run_many`), each in a folder of its own: ``{change: (out, result)}``."""
    outs, calls = [], []
    for i, (change, _) in enumerate(BAD_PBT):
        path = _config(tmp_path_factory.mktemp(f"pbt{i}"), "pbt", PBT)
        path.write_text(path.read_text().replace(*change))
        outs.append(path.parent / "out")
        calls.append((["--no-progress", "--config", path, "--out", path.parent / "out"], {}))
    results = run_many("experiments.sweep", calls)
    return {change: (out, r) for (change, _), out, r in zip(BAD_PBT, outs, results, strict=True)}


@pytest.mark.parametrize("change, message", BAD_PBT)
def test_bad_pbt_settings_get_one_line_and_exit_2(bad_pbt_runs, change, message):
    """Through the real command line, as a user meets them."""
    out, result = bad_pbt_runs[change]
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1 and message in result.stderr, result.stderr
    assert not out.exists()
