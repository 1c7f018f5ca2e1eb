"""The ``[search]`` table, ``[run] first_seed`` and their bad-input errors: parsing, round trips,
overrides, the CLI's ``--search.*`` flags (as subprocesses) and resuming with a changed ``[search]``."""

import dataclasses
import itertools
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from cartq_jax import InputError
from cartq_jax.sweep import config as config_lib
from cartq_jax.sweep.agents import agent_keys, key_data
from cartq_jax.sweep.config import (
    DEFAULT_HELDOUT_SEEDS,
    SEARCH_METHODS,
    SEARCH_METRICS,
    ConfigError,
    RunConfig,
    SearchConfig,
    heldout_count,
    parse_config,
    search_changes,
    to_toml,
    with_run_overrides,
    with_search_overrides,
)
from tests._cli import run_many

ROOT = Path(__file__).resolve().parents[1]

TINY = """\
[run]
seeds = 2
max_episodes = 20
window = 10
eval_episodes = 0

[grid]
alpha = [0.1]
bins = [[1, 1, 6, 12]]
"""
"""One configuration x 2 seeds x 20 episodes: a CLI run that trains takes a few seconds."""

HALVING = '\n[search]\nmethod = "halving"\nmin_episodes = 5\nreduction_factor = 2\nheldout_seeds = 2\n'


def sweep(*args) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "experiments.sweep", "--no-progress", *map(str, args)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


def error_line(result: subprocess.CompletedProcess) -> str:
    """The one ``error:`` line of a run that exited with code 2."""
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    return lines[0]


def parse_error(text: str) -> str:
    with pytest.raises(ConfigError) as info:
        parse_config(text, "sweep.toml")
    assert "\n" not in str(info.value)
    return str(info.value)


# ------------------------------------------------------------------------ defaults


def test_search_defaults_are_todays_grid():
    search = SearchConfig()
    assert (search.method, search.min_episodes, search.reduction_factor, search.brackets) == ("grid", 100, 3, 1)
    assert (search.asynchronous, search.metric, search.heldout_seeds) == (False, "iqm", None)
    assert SEARCH_METHODS == ("grid", "halving", "optuna", "pbt", "race") and SEARCH_METRICS == (
        "iqm",
        "mean",
        "median",
    )
    assert parse_config("").search == search
    assert parse_config(TINY).search == search
    assert hash(search) == hash(SearchConfig())
    with pytest.raises(dataclasses.FrozenInstanceError):
        search.method = "halving"  # type: ignore[misc]


def test_heldout_count():
    assert heldout_count(SearchConfig()) == 0
    assert heldout_count(SearchConfig(method="halving")) == DEFAULT_HELDOUT_SEEDS == 32
    assert heldout_count(SearchConfig(heldout_seeds=8)) == 8
    assert heldout_count(SearchConfig(method="halving", heldout_seeds=4)) == 4


def test_first_seed_default_and_place():
    names = [f.name for f in dataclasses.fields(RunConfig)]
    assert names[names.index("seeds") + 1] == "first_seed"
    assert RunConfig().first_seed == 0
    assert parse_config("[run]\nfirst_seed = 16\n").run.first_seed == 16


def test_parse_search_table():
    text = (
        '[search]\nmethod = "halving"\nmin_episodes = 50\nreduction_factor = 4\nbrackets = 3\n'
        'asynchronous = true\nmetric = "median"\nheldout_seeds = 8\n'
    )
    assert parse_config(text).search == SearchConfig("halving", 50, 4, 3, True, "median", 8)


# ---------------------------------------------------------------------- round trip


def test_to_toml_omits_a_default_search():
    config = parse_config(TINY, "tiny.toml")
    text = to_toml(config)
    assert "[search]" not in text and "search" not in tomllib.loads(text)
    assert text == to_toml(dataclasses.replace(config, search=SearchConfig()))
    assert "first_seed = 0" in text  # every [run] field is written
    assert parse_config(text) == config


@pytest.mark.parametrize(
    "search",
    [
        SearchConfig(method="halving"),
        SearchConfig(method="halving", min_episodes=5, reduction_factor=2, brackets=2, asynchronous=True),
        SearchConfig(metric="mean", heldout_seeds=4),
        SearchConfig(method="halving", metric="median", heldout_seeds=2),
    ],
)
def test_to_toml_round_trips_a_search(search):
    run = {"first_seed": 7, "max_episodes": 200}
    config = config_lib.with_overrides(parse_config(TINY), run=run, search=dataclasses.asdict(search))
    text = to_toml(config)
    assert "[search]" in text
    again = parse_config(text)
    assert again == config and again.search == search and again.run.first_seed == 7
    assert to_toml(again) == text


# ---------------------------------------------------------------------- file errors


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (
            '[search]\nmethod = "hyperband"\n',
            'sweep.toml:2: search.method: unknown method "hyperband"; valid: grid, halving',
        ),
        ('[search]\nmethod = "halvin"\n', "search.method: unknown method \"halvin\" (did you mean 'halving'?)"),
        ("[search]\nreduction_factor = 1\n", "sweep.toml:2: search.reduction_factor must be >= 2, got 1"),
        ("[search]\nbrackets = 0\n", "sweep.toml:2: search.brackets must be >= 1, got 0"),
        ("[search]\nheldout_seeds = 1\n", "sweep.toml:2: search.heldout_seeds must be >= 2, got 1"),
        ("[search]\nmin_episodes = 0\n", "sweep.toml:2: search.min_episodes must be >= 1, got 0"),
        ('[search]\nmetric = "iqn"\n', 'sweep.toml:2: search.metric: unknown metric "iqn"'),
        ("[search]\nasynchronous = 1\n", "sweep.toml:2: search.asynchronous: expected true or false, got 1"),
        ("[search]\nmin_episodes = 1.5\n", "sweep.toml:2: search.min_episodes: expected an integer, got 1.5"),
        ("[search]\nmetod = 1\n", "sweep.toml:2: [search] unknown key 'metod' (did you mean 'method'?)"),
        ('method = "halving"\n', "sweep.toml:1: unknown top-level key 'method' (put it under [search])"),
        ("[serch]\n", "sweep.toml:1: unknown section 'serch' (did you mean 'search'?)"),
        (
            '[run]\nmax_episodes = 1000\n\n[search]\nmethod = "halving"\nmin_episodes = 1000\n',
            "sweep.toml:6: search.min_episodes must be < run.max_episodes (1000), got 1000",
        ),
        (  # the key is absent: the [search] header
            '[run]\nmax_episodes = 100\n[search]\nmethod = "halving"\n',
            "sweep.toml:3: search.min_episodes must be < run.max_episodes (100), got 100",
        ),
        ("[run]\nfirst_seed = -1\n", "sweep.toml:2: run.first_seed must be >= 0, got -1"),
        ("[run]\nseeds = 4\nfirst_seed = 4294967295\n", "run.first_seed must be <= 2**32 - run.seeds (4294967292)"),
    ],
)
def test_file_errors(text, expected):
    assert expected in parse_error(text)


RACE = '[run]\nseeds = 8\n[search]\nmethod = "race"\n'


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (RACE + "min_seeds = 1\n", "sweep.toml:5: search.min_seeds must be >= 2, got 1"),
        (RACE + "min_seeds = 6\nmax_seeds = 4\n", "sweep.toml:5: search.min_seeds must be <= max_seeds (4), got 6"),
        (RACE + "min_seeds = 9\n", "sweep.toml:5: search.min_seeds must be <= max_seeds (8), got 9"),
        (RACE + "max_seeds = 9\n", "sweep.toml:5: search.max_seeds must be <= run.seeds (8), got 9"),
        (RACE + "step_seeds = 0\n", "sweep.toml:5: search.step_seeds must be >= 1, got 0"),
        (RACE + "confidence = 1.0\n", "sweep.toml:5: search.confidence must be < 1, got 1.0"),
        (RACE + "confidence = 0\n", "sweep.toml:5: search.confidence must be > 0, got 0"),
        (RACE + 'test = "ttest"\n', 'sweep.toml:5: search.test: unknown test "ttest"; valid: bootstrap, friedman'),
        (
            '[search]\nmethod = "halving"\nmin_seeds = 3\n',
            'sweep.toml:3: search.min_seeds is a race setting: give it with search.method = "race", not "halving"',
        ),
        (
            '[search]\ntest = "friedman"\n',
            'sweep.toml:2: search.test is a race setting: give it with search.method = "race", not "grid"',
        ),
        (
            RACE + "episode_rungs = true\nmin_episodes = 1000\n",
            "sweep.toml:6: search.min_episodes must be < run.max_episodes (1000), got 1000",
        ),
        ('[search]\nmethod = "halving"\nrung_metric = "last"\n', 'search.rung_metric: unknown rung_metric "last"'),
        (
            RACE + "episode_rungs = true\n[space]\ngamma = {low = 0.9, high = 1.0}\n",
            "sweep.toml:5: search.episode_rungs must be false for a race over [space], which races over seeds alone",
        ),
    ],
)
def test_race_errors_name_the_key_and_its_line(text, expected):
    assert expected in parse_error(text)


def test_race_settings_resolve_the_unset_fields():
    config = parse_config(RACE)
    assert config_lib.race_settings(config.run, config.search) == {
        "min_seeds": 2,
        "step_seeds": 1,
        "test": "bootstrap",
        "confidence": 0.95,
        "episode_rungs": False,
        "max_seeds": 8,
    }
    text = to_toml(config)
    assert "# max_seeds is not set (8)" in text and '# test is not set ("bootstrap")' in text
    assert parse_config(text) == config
    given = parse_config(RACE + 'min_seeds = 3\nstep_seeds = 2\nmax_seeds = 6\ntest = "friedman"\nconfidence = 0.9\n')
    assert parse_config(to_toml(given)) == given
    assert config_lib.race_settings(given.run, given.search)["max_seeds"] == 6


def test_min_episodes_only_bounded_for_halving():
    assert parse_config("[run]\nmax_episodes = 10\n[search]\nmin_episodes = 100\n").search.min_episodes == 100


# ------------------------------------------------------------------------ overrides


def test_with_search_overrides():
    config = parse_config(TINY, "tiny.toml")
    new = with_search_overrides(config, method="halving", min_episodes=5, heldout_seeds=4)
    assert new.search == SearchConfig(method="halving", min_episodes=5, heldout_seeds=4)
    assert (new.run, new.grid, new.source) == (config.run, config.grid, config.source)
    assert config.search == SearchConfig()  # original untouched
    assert with_search_overrides(new, heldout_seeds=None).search.heldout_seeds is None
    assert with_search_overrides(config) == config


@pytest.mark.parametrize(
    ("run", "search", "expected"),
    [
        ({}, {"method": "hyperband"}, 'override: search.method: unknown method "hyperband"; valid: grid, halving'),
        ({}, {"reduction_factor": 1}, "override: search.reduction_factor must be >= 2, got 1"),
        ({}, {"method": "halving"}, "override: search.min_episodes must be < run.max_episodes (20), got 100"),
        ({"max_episodes": 5}, {}, "override: search.min_episodes must be < run.max_episodes (5), got 5"),
        ({}, {"metod": "grid"}, "override: [search] unknown key 'metod' (did you mean 'method'?)"),
    ],
)
def test_override_errors(run, search, expected):
    config = parse_config(TINY, "tiny.toml")
    if run:  # a valid halving config that the run override breaks
        config = with_search_overrides(config, method="halving", min_episodes=5)
    with pytest.raises(ConfigError) as info:
        config_lib.with_overrides(config, run=run, search=search)
    assert str(info.value).startswith(expected) and "\n" not in str(info.value)


def test_run_override_is_applied_before_the_cross_check(tmp_path):
    path = tmp_path / "grid.toml"
    path.write_text('[run]\nmax_episodes = 100\n\n[search]\nmethod = "halving"\nmin_episodes = 100\n')
    with pytest.raises(ConfigError, match=r"grid\.toml:6: search\.min_episodes must be < run\.max_episodes"):
        config_lib.load_config(path)
    config = config_lib.load_config(path, check_search=False)
    assert with_run_overrides(config, max_episodes=200).run.max_episodes == 200
    with pytest.raises(ConfigError, match=r"grid\.toml:6: search\.min_episodes must be < run\.max_episodes \(100\)"):
        with_run_overrides(config, seeds=3)  # the file's own values, at the file's line
    path.write_text("# rewritten since: the line is the one parsed\n")
    with pytest.raises(ConfigError, match=r"grid\.toml:6: search\.min_episodes"):
        with_run_overrides(config, seeds=3)


def test_search_changes():
    halving = SearchConfig(method="halving")
    assert search_changes(halving, halving) == ""
    assert search_changes(halving, SearchConfig()) == "method: halving -> grid"
    assert search_changes(SearchConfig(), SearchConfig(min_episodes=5, metric="mean")) == (
        "min_episodes: 100 -> 5, metric: iqm -> mean"
    )
    assert search_changes(halving, SearchConfig(method="halving", heldout_seeds=32)) == ""  # the same count
    assert search_changes(halving, SearchConfig(method="halving", heldout_seeds=4)) == "heldout_seeds: None -> 4"


# ------------------------------------------------------------------------- tyro, docs


def test_search_config_is_a_tyro_argument():
    import tyro

    @dataclasses.dataclass(frozen=True)
    class Args:
        search: SearchConfig = dataclasses.field(default_factory=SearchConfig)

    argv = ["--search.method", "halving", "--search.min-episodes", "7", "--search.asynchronous"]
    args = tyro.cli(Args, args=[*argv, "--search.heldout-seeds", "None"], default=Args(SearchConfig(heldout_seeds=3)))
    assert args.search == SearchConfig(method="halving", min_episodes=7, asynchronous=True)


def test_every_search_field_has_a_docstring():
    import ast
    import inspect

    from cartq_jax.sweep.config import schema

    tree = ast.parse(inspect.getsource(schema))
    (cls,) = [n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "SearchConfig"]
    documented = {
        node.target.id  # type: ignore[union-attr]
        for node, after in itertools.pairwise(cls.body)
        if isinstance(node, ast.AnnAssign) and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
    }
    assert documented == {f.name for f in dataclasses.fields(SearchConfig)}


# ----------------------------------------------------------------------- first_seed


def _data(keys) -> np.ndarray:
    import jax

    return np.asarray(jax.random.key_data(keys))


def test_first_seed_keys_are_a_slice_of_a_bigger_run():
    for master in (0, 7):
        small, big = agent_keys(master, 1, 5, first_seed=2), agent_keys(master, 1, 7)
        for part in range(2):  # training and evaluation keys
            np.testing.assert_array_equal(_data(small[part]), _data(big[part])[2:])
    # Configuration-major: every configuration gets the same seeds.
    train, evaluation = key_data(3, 4, 5, first_seed=2)
    one_train, one_eval = key_data(3, 1, 7)
    np.testing.assert_array_equal(train, np.tile(one_train[2:], (4, 1)))
    np.testing.assert_array_equal(evaluation, np.tile(one_eval[2:], (4, 1)))
    # first_seed=0 is the default: today's keys.
    for got, want in zip(key_data(3, 2, 5, first_seed=0), key_data(3, 2, 5), strict=True):
        np.testing.assert_array_equal(got, want)


def test_tuning_and_heldout_seeds_never_overlap():
    seeds, heldout = 16, 32
    tuning = key_data(11, 1, seeds)
    held = key_data(11, 1, heldout, first_seed=seeds)
    everything = key_data(11, 1, seeds + heldout)
    for part in range(2):
        rows = {tuple(r) for r in tuning[part]}
        assert len(rows) == seeds and rows.isdisjoint(tuple(r) for r in held[part])
        np.testing.assert_array_equal(np.concatenate([tuning[part], held[part]]), everything[part])
    assert {tuple(r) for r in tuning[0]}.isdisjoint(tuple(r) for r in held[1])  # nor training vs evaluation


# ---------------------------------------------------------------------- CLI errors


CLI_SEARCH_ERRORS = [
    (
        '[search]\nmethod = "hyperband"\n',
        (),
        'grid.toml:2: search.method: unknown method "hyperband"; valid: grid, halving',
    ),
    ("[search]\nreduction_factor = 1\n", (), "grid.toml:2: search.reduction_factor must be >= 2, got 1"),
    (
        '[run]\nmax_episodes = 1000\n\n[search]\nmethod = "halving"\nmin_episodes = 1000\n',
        (),
        "grid.toml:6: search.min_episodes must be < run.max_episodes (1000), got 1000",
    ),
    (
        '[search]\nmethod = "halving"\nmin_episodes = 100\n',
        ("--run.max-episodes", "100"),
        "override: search.min_episodes must be < run.max_episodes (100), got 100",
    ),
    ("[search]\nbrackets = 0\n", (), "grid.toml:2: search.brackets must be >= 1, got 0"),
    ("[search]\nheldout_seeds = 1\n", (), "grid.toml:2: search.heldout_seeds must be >= 2, got 1"),
    ("", ("--search.method", "hyperband"), 'override: search.method: unknown method "hyperband"'),
    ("", ("--search.reduction-factor", "1"), "override: search.reduction_factor must be >= 2, got 1"),
    ("", ("--search.method", "halving", "--search.min-episodes", "20"), "override: search.min_episodes must be <"),
    ("", ("--search.method", "race", "--search.min-seeds", "3"), "override: search.min_seeds must be <= max_seeds"),
    ("", ("--search.min-seeds", "3"), "override: search.min_seeds is a race setting"),
]


@pytest.fixture(scope="module")
def cli_search_errors(tmp_path_factory) -> dict:
    """Every command line of :data:`CLI_SEARCH_ERRORS`, in one subprocess (:func:`tests._cli.run_many`),
    each with a folder of its own: ``{(text, flags): (out, result)}``."""
    outs, calls = [], []
    for i, (text, flags, _) in enumerate(CLI_SEARCH_ERRORS):
        path = tmp_path_factory.mktemp(f"search{i}") / "grid.toml"
        path.write_text(text or TINY)  # TINY: 20 episodes
        outs.append(path.parent / "r")
        calls.append((["--no-progress", "--config", path, "--out", path.parent / "r", *flags], {}))
    results = run_many("experiments.sweep", calls)
    return {(t, f): (out, r) for (t, f, _), out, r in zip(CLI_SEARCH_ERRORS, outs, results, strict=True)}


@pytest.mark.parametrize(("text", "flags", "expected"), CLI_SEARCH_ERRORS)
def test_cli_search_errors_get_one_line_and_exit_2(cli_search_errors, text, flags, expected):
    out, result = cli_search_errors[text, flags]
    line = error_line(result)
    assert expected in line, line
    assert not out.exists()


def test_cli_run_override_can_fix_the_file(tmp_path):
    """``--run.max-episodes`` is applied before the check: --help then shows the fixed values."""
    path = tmp_path / "grid.toml"
    path.write_text('[run]\nmax_episodes = 100\n\n[search]\nmethod = "halving"\nmin_episodes = 100\n')
    done = sweep("--config", path, "--run.max-episodes", "200", "--help")
    assert done.returncode == 0, done.stderr
    assert "--search.method" in done.stdout and "--search.heldout-seeds" in done.stdout


# ----------------------------------------------------------------- resume and [search]


def _saved(tmp_path: Path, search: str) -> Path:
    """A results folder with a saved config.toml (TINY + ``search``) and nothing trained."""
    from cartq_jax.sweep import run as run_lib

    out = tmp_path / "saved"
    config = parse_config(TINY + search, str(tmp_path / "tiny.toml"))
    run_lib.release(run_lib.prepare(config, out, name="tiny").out)  # the CLIs below may take the folder
    assert sorted(p.name for p in out.iterdir()) == ["config.toml"]
    assert config_lib.load_config(out / "config.toml").search == config.search != SearchConfig()
    return out


@pytest.fixture
def saved(tmp_path) -> Path:
    """A saved halving run (never trained here: the errors come first)."""
    return _saved(tmp_path, HALVING)


def _contents(folder: Path) -> dict[Path, bytes]:
    return {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_cli_resume_with_a_changed_search_is_refused(saved, tmp_path):
    before = _contents(saved)
    line = error_line(sweep("--resume", "--out", saved, "--search.method", "grid"))
    assert line == (
        f"error: {saved}: --resume with a changed [search] (method: halving -> grid); "
        "resume with the saved settings or pass --overwrite"
    )
    grid = tmp_path / "grid.toml"
    grid.write_text(TINY)  # a --config whose [search] (the default) differs
    line = error_line(sweep("--resume", "--out", saved, "--config", grid))
    assert "--resume with a changed [search] (method: halving -> grid, min_episodes: 5 -> 100" in line
    assert _contents(saved) == before  # nothing written


def test_python_resume_with_a_changed_search_is_refused(saved, tmp_path):
    from cartq_jax.sweep import run as run_lib

    before = _contents(saved)
    with pytest.raises(InputError, match=r"--resume with a changed \[search\] \(method: halving -> grid"):
        run_lib.run_sweep(parse_config(TINY), saved, resume=True)
    changed = parse_config(TINY + HALVING.replace("reduction_factor = 2", "reduction_factor = 3"))
    with pytest.raises(InputError, match=r"changed \[search\] \(reduction_factor: 2 -> 3\)"):
        run_lib.prepare(changed, saved, name="t", resume=True, search=changed.search)
    run_lib.release(run_lib.prepare(changed, saved, name="t", resume=True).out)  # no search given: no comparison
    assert _contents(saved) == before


def test_a_resume_with_a_changed_run_is_refused_but_may_checkpoint_otherwise(saved):
    """A ``--run.*`` flag on ``--resume`` was once dropped without a word: it is refused in one line,
    but for ``checkpoint_seconds``, which changes when the run writes checkpoints, not its results."""
    from cartq_jax.sweep import run as run_lib

    before = _contents(saved)
    line = error_line(sweep("--resume", "--out", saved, "--run.max-episodes", "30", "--seeds", "3"))
    assert line == (
        f"error: {saved}: --resume with a changed [run] (seeds: 2 -> 3, max_episodes: 20 -> 30); "
        "resume with the saved settings or pass --overwrite"
    )
    config = config_lib.load_config(saved / "config.toml")
    longer = config_lib.with_run_overrides(config, max_episodes=30)
    with pytest.raises(InputError, match=r"changed \[run\] \(max_episodes: 20 -> 30\)"):
        run_lib.run_sweep(longer, saved, resume=True)
    rarely = config_lib.with_run_overrides(config, checkpoint_seconds=1e9)
    prepared = run_lib.prepare(rarely, saved, name="t", resume=True, search=config.search, run=rarely.run)
    run_lib.release(prepared.out)
    assert prepared.config.run == rarely.run != config.run
    assert _contents(saved) == before  # nothing written, config.toml included


def test_cli_resume_without_config_or_flags_uses_the_saved_search(tmp_path):
    """The CLI's default preset has the default [search], unlike the saved run's: no error, the saved run
    trains (a plain grid with a non-default [search], so the test needs no halving engine)."""
    saved = _saved(tmp_path, '\n[search]\nmin_episodes = 5\nmetric = "mean"\n')
    done = sweep("--resume", "--out", saved, "--workers", "1")
    assert done.returncode == 0, done.stderr
    assert "changed [search]" not in done.stderr
    assert (saved / "metadata.json").exists()
    assert config_lib.load_config(saved / "config.toml").search == SearchConfig(min_episodes=5, metric="mean")
    # A finished run: resuming with the same [search] is fine, a changed one is still refused.
    again = sweep("--resume", "--out", saved, "--search.metric", "mean")
    assert again.returncode == 0 and "already complete" in again.stderr, again.stderr
    assert "changed [search] (method: grid -> halving)" in error_line(
        sweep("--resume", "--out", saved, "--search.method", "halving")
    )
