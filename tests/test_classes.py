"""Shape classes: which agents share a compiled program, and that an agent's
results do not depend on the class it trained in or on the other agents."""

import csv
import dataclasses
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

import cartq_jax as cq
from cartq_jax.engine import classes
from cartq_jax.engine.batches import BudgetError
from cartq_jax.engine.stream import compile_order
from cartq_jax.hparams import trace_length
from cartq_jax.sweep import agents as agents_lib
from cartq_jax.sweep import config as config_lib
from cartq_jax.sweep import run as run_lib
from tests._cli import assert_one_error_line, kill_once_written, resolved_config, sweep

COARSE = dict(bins=(1, 1, 6, 12), bounds=((-4.8, 4.8), (-0.5, 0.5), (-0.418879, 0.418879), (-0.872665, 0.872665)))
PRESETS = Path(__file__).resolve().parents[1] / "experiments" / "configs"

MIXED = """
[run]
seed = 3
seeds = 2
max_episodes = 120
window = 10
eval_episodes = 2
chunk_steps = 100
checkpoint_seconds = CHECKPOINT
save_q_tables = true

[grid]
gamma = [0.9]
lambda_ = [LAMBDAS]
discretizer = [DISCRETIZERS]
"""
"""Four shape classes: one tiling or two, without traces or with (K = 6)."""

_COARSE_TOML = "bins = [1, 1, 6, 12], bounds = [[-4.8, 4.8], [-0.5, 0.5], [-0.418879, 0.418879], [-0.872665, 0.872665]]"


def _mixed(lambdas=("0.0", "0.5"), tilings=(1, 2), checkpoint=30) -> str:
    """The grid; ``checkpoint=0`` (a checkpoint after every chunk) for a run to kill."""
    reps = ", ".join("{" + _COARSE_TOML + (f", tilings = {t}" if t > 1 else "") + "}" for t in tilings)
    text = MIXED.replace("LAMBDAS", ", ".join(lambdas)).replace("DISCRETIZERS", reps)
    return text.replace("CHECKPOINT", str(checkpoint))


def _layout(*agents: dict, window: int = 100) -> classes.Layout:
    return classes.plan(cq.stack([cq.make_hparams(max_episodes=50, **a) for a in agents]), window=window)


def test_the_default_and_paper_presets_train_in_one_program():
    # Their files must stay byte for byte what one union program gave: one class, the union's shapes.
    for name in ("default", "paper"):
        config = config_lib.load_config(PRESETS / f"{name}.toml")
        _, agents = agents_lib.build_agents(config, 1 << 30)
        layout = classes.plan(cq.stack(agents[:: config.run.seeds]), window=config.run.window)
        assert layout.classes == (layout.union,), name


def test_cheap_differences_merge_and_costly_ones_do_not():
    layout = _layout(
        COARSE,  # 72 rows
        {},  # 11^4 rows: a larger table costs little
        dict(COARSE, algorithm="double_q"),  # a second table costs little
        dict(COARSE, tilings=8),  # 8 tilings cost several times one
        dict(COARSE, n_step=16),
    )
    assert list(layout.of) == [0, 0, 0, 1, 2]
    assert layout.classes[0].num_states == 11**4 and layout.classes[0].uses("double_q")
    assert layout.classes[1].tilings == 8 and layout.classes[1].features == frozenset()
    assert layout.classes[2].history == 16 and layout.classes[1].history == 0
    assert classes.step_cost(layout.classes[1]) > (1 + classes.MERGE_TOLERANCE) * classes.step_cost(layout.classes[0])


def test_traced_agents_train_with_their_own_trace_length_whatever_else_is_in_the_sweep():
    # gamma * lambda_ 0.45 and 0.5 are close in cost, but give K = 6 and 7:
    # one program for both would give the first agent the second one's K.
    short, long = dict(COARSE, gamma=0.9, lambda_=0.5), dict(COARSE, gamma=1.0, lambda_=0.5)
    layout = _layout(short, long, dict(COARSE, n_step=8), dict(COARSE, n_step=3))
    ks = [trace_length(cq.stack([cq.make_hparams(max_episodes=50, **a)])) for a in (short, long)]
    assert ks == [6, 7]
    assert len(set(layout.of[:2])) == 2
    assert [layout.classes[layout.of[i]].history for i in range(2)] == ks
    # n-step agents never lengthen a traced class's buffer: 8 > 7 stays out, 3 may join.
    assert layout.of[2] not in layout.of[:2]
    for c in layout.of[:2]:
        assert layout.classes[c].history in ks


def test_policy_tables_come_back_in_the_union_layout():
    small = cq.Shapes(num_states=3, max_edges=11, max_episodes=5, tilings=2)
    union = cq.Shapes(num_states=5, max_edges=11, max_episodes=5, tilings=3)
    policy = np.arange(12, dtype=np.float32).reshape(6, 2)
    out = classes.to_union(policy, small, union, padding=-1.0)
    assert out.shape == (15, 2)
    np.testing.assert_array_equal(out[0:3], policy[0:3])
    np.testing.assert_array_equal(out[5:8], policy[3:6])
    assert (out[3:5] == -1).all() and (out[8:] == -1).all()


def test_a_class_over_the_budget_is_named_in_one_line():
    layout = _layout(COARSE, dict(COARSE, tilings=8))
    budget = (layout.classes[0].bytes_per_agent() + layout.classes[1].bytes_per_agent()) // 2
    with pytest.raises(BudgetError) as info:
        classes.check_budget(layout, budget)
    message = str(info.value)
    assert "\n" not in message and message.startswith("shape class 1 (72 rows x 8 tilings x 1 tables")
    assert f"{layout.classes[1].bytes_per_agent() / 2**20:.3g} MiB" in message
    assert f"{budget / 2**20:.3g} MiB" in message


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k != "config"} for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def mixed_run(tmp_path_factory) -> Path:
    """The four-class grid, swept in this process on one executor."""
    out = tmp_path_factory.mktemp("mixed") / "mixed"
    run_lib.run_sweep(config_lib.parse_config(_mixed()), out, workers=1)
    return out


def test_every_agent_of_a_mixed_sweep_trains_as_its_configuration_swept_alone(mixed_run, tmp_path):
    config = config_lib.parse_config(_mixed())
    _, agents = agents_lib.build_agents(config, 1 << 30)
    layout = classes.plan(cq.stack(agents), window=config.run.window)
    assert len(layout.classes) == 4
    expected, tables = [], []
    for tilings in (1, 2):  # the grid's order: the discretizer axis, then lambda_
        for lam in ("0.0", "0.5"):
            alone = tmp_path / f"{lam}-{tilings}"
            run_lib.run_sweep(config_lib.parse_config(_mixed((lam,), (tilings,))), alone, workers=1)
            expected += _rows(alone / "summary.csv")
            with np.load(alone / "q_tables.npz") as f:
                tables.append(f["q_0"])
    assert _rows(mixed_run / "summary.csv") == expected
    with np.load(mixed_run / "q_tables.npz") as f:  # every agent's table, whatever program trained it
        for c, table in enumerate(tables):
            np.testing.assert_array_equal(f[f"q_{c}"], table)


def test_resume_after_kill_9_during_a_mixed_sweep_gives_identical_files(mixed_run, tmp_path):
    # The reference is the module's run: one executor in this process; the killed run has two
    # worker processes and resumes on one (results depend on neither).
    grid = tmp_path / "mixed.toml"
    grid.write_text(_mixed(checkpoint=0))
    reference, out = mixed_run, tmp_path / "killed"
    kill_once_written(out / "checkpoint" / "stream.npz", "--config", grid, "--out", out, "--workers", 2)
    assert not (out / "summary.csv").exists()
    result = sweep("--resume", "--out", out, "--workers", 1)  # another layout of executors
    assert result.returncode == 0, result.stderr
    for name in ("summary.csv", "stats.csv", "q_tables.npz"):
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
    saved = resolved_config(reference / "config.toml").replace("checkpoint_seconds = 30.0", "checkpoint_seconds = 0.0")
    assert resolved_config(out / "config.toml") == saved
    a, b = xr.open_dataset(out / "results.nc"), xr.open_dataset(reference / "results.nc")
    xr.testing.assert_identical(a.drop_attrs(), b.drop_attrs())
    assert '"resumed": true' in (out / "metadata.json").read_text()


def test_a_resume_with_a_changed_grid_is_refused_in_one_line(tmp_path):
    grid = tmp_path / "mixed.toml"
    grid.write_text(_mixed())
    out = tmp_path / "run"
    (out / "checkpoint").mkdir(parents=True)
    (out / "config.toml").write_text(_mixed(tilings=(1,)))
    result = sweep("--config", grid, "--resume", "--out", out)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "--resume with a changed grid (4 configurations" in result.stderr
    assert "saved run has 2" in result.stderr and "Traceback" not in result.stderr


def test_layouts_number_classes_by_their_first_agent():
    layout = _layout(dict(COARSE, tilings=8), COARSE, dict(COARSE, tilings=8))
    assert list(layout.of) == [0, 1, 0]
    assert [list(layout.agents(c)) for c in range(2)] == [[0, 2], [1]]
    assert dataclasses.replace(layout.classes[0], tilings=1, features=frozenset()) == layout.classes[1]


def test_on_a_cold_cache_the_workers_compile_different_classes_first():
    """``compile_order``: each worker compiles every class once; worker ``w``
    starts each block of ``workers`` classes at its own, so two workers on a cold
    cache never compile the same program at once; one worker (or a warm cache,
    where ``Programs.start_compiling`` passes ``workers`` 1) keeps class order."""
    later = [1, 2, 3, 4, 5]
    orders = [compile_order(later, w, 2) for w in range(2)]
    assert orders == [[1, 2, 3, 4, 5], [2, 1, 4, 3, 5]]
    assert all(sorted(order) == later for order in orders)
    assert all(a != b for a, b in zip(*orders, strict=True) if (a, b) != (5, 5))
    assert compile_order(later, 1, 1) == later
    assert compile_order(later, 2, 3) == [3, 1, 2, 4, 5]  # the short last block rotates by 2 % 2


@pytest.mark.parametrize(
    ("args", "expected"),
    [(("--seeds", "0"), "--seeds must be >= 1, got 0"), (("--grid", "lambda"), "--grid must be issue or methods")],
)
def test_the_mixed_study_refuses_bad_input_in_one_line(args, expected):
    assert_one_error_line("experiments.mixed", args, expected)
