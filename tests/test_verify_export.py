"""``python -m experiments.verify`` and ``python -m experiments.export`` end to
end, as subprocesses, on one small sweep.

verify: a folder that reproduces exits 0 with one line; a tampered one and one
from another master seed exit 1 naming each agent, the first episode and both
values; bad input exits 2 with one line. export: TensorBoard event files and
offline W&B runs, read back and checked against ``results.nc``. Also: every
sweep saves its best configuration's Q-tables, and ``render --results`` plays
them."""

import csv
import glob
import json
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

import cartq_jax as cq
from tests._cli import ROOT, sweep

# 2 configurations of coarse bins (they learn in tens of episodes) x 3 seeds.
GRID = """
[run]
seed = 7
seeds = 3
max_episodes = 80
window = 10
threshold = 60.0
eval_episodes = 3
chunk_steps = 400

[grid]
alpha = [0.5, {schedule = "log", minimum = 0.1, divisor = 25}]
epsilon = [{schedule = "log", minimum = 0.1, divisor = 25}]
gamma = [1.0]
bootstrap_terminal = [true]
bins = [[1, 1, 6, 12]]
bounds = [[[-4.8, 4.8], [-0.5, 0.5], [-0.418879, 0.418879], [-0.872665, 0.872665]]]
"""


def verify(*args) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "experiments.verify", *map(str, args)],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip


def _sweep(tmp: Path, name: str, *flags) -> Path:
    grid = tmp / "grid.toml"
    grid.write_text(GRID)
    out = tmp / name
    result = sweep("--config", grid, "--out", out, "--workers", 1, *flags)
    assert result.returncode == 0, result.stderr
    return out


@pytest.fixture(scope="module")
def folders(tmp_path_factory) -> dict[str, Path]:
    """The grid with its best configuration retrained on 3 held-out seeds
    (heldout/, from best.toml), and the grid alone from another master seed."""
    tmp = tmp_path_factory.mktemp("verify")
    return {
        "seed 7": _sweep(tmp, "seed-7", "--search.heldout-seeds", 3),
        "seed 8": _sweep(tmp, "seed-8", "--run.seed", 8),
    }


def test_best_configuration_tables_are_saved_by_default_and_render_plays_them(folders, tmp_path, capsys):
    folder = folders["seed 7"]
    results = cq.open_results(folder)
    best = results.best_config()
    with np.load(folder / "q_tables.npz") as data:
        assert sorted(data.files) == [f"bins_{best}", f"bounds_{best}", f"q_{best}"]  # the best one's only
        assert data[f"q_{best}"].shape == (3, 72, 2) and np.abs(data[f"q_{best}"]).sum() > 0
    assert results.metadata["q_tables"] == [best]
    machine = results.metadata["machine"]
    assert {"cpu_model", "cpu_flags", "jaxlib", "jaxlib_build", "xla_flags"} <= set(machine)
    assert isinstance(machine["cpu_flags"], list) and "xla_force_host" not in machine["xla_flags"]
    with np.load(folder / "heldout" / "q_tables.npz") as data:  # the held-out run: its one configuration
        assert data["q_0"].shape == (3, 72, 2)
    from experiments import render  # the CLI's main, in this process: a GIF takes a second, a process more

    gif = tmp_path / "bot.gif"
    assert render.main(["--results", str(folder), "--out", str(gif), "--max-steps", "20"]) == 0
    assert gif.stat().st_size > 0 and f"config {best} seed" in capsys.readouterr().out


def test_a_folder_that_reproduces_gets_one_line_and_exit_0(folders):
    done = verify(folders["seed 7"], "--agents", 100, "--workers", 1)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.strip().splitlines()
    assert len(lines) == 1, done.stdout
    # every agent of the grid (6) and of heldout/ (3), the best configuration's tables too
    assert "6 of 6 agents" in lines[0] and "3 of 3 agents of heldout (from best.toml" in lines[0]
    assert "3 with their Q-table" in lines[0] and "bit-identical" in lines[0]
    assert "machine differs" not in lines[0]  # same machine, same fingerprint


def _tamper(folder: Path, dest: Path) -> dict:
    """A copy of ``folder`` with one return, one Q-value and the CPU model changed."""
    shutil.copytree(folder, dest)
    ds = xr.load_dataset(dest / "results.nc", engine="h5netcdf")
    c, s, e = 1, 2, 37
    before = float(ds["episode_return"].values[c, s, e])
    ds["episode_return"].values[c, s, e] = before + 1.0
    ds.to_netcdf(dest / "results.nc", engine="h5netcdf")
    with np.load(dest / "q_tables.npz") as data:
        arrays = {name: data[name] for name in data.files}
    best = next(int(n[2:]) for n in arrays if n.startswith("q_"))
    arrays[f"q_{best}"][0, 5, 1] += 0.25
    np.savez(dest / "q_tables.npz", **arrays)
    meta = json.loads((dest / "metadata.json").read_text())
    meta["machine"]["cpu_model"] = "Some Other CPU"
    (dest / "metadata.json").write_text(json.dumps(meta))
    return {"config": c, "seed": s, "episode": e, "return": before, "best": best}


def test_a_tampered_folder_is_caught_and_named(folders, tmp_path):
    changed = _tamper(folders["seed 7"], tmp_path / "tampered")
    done = verify(tmp_path / "tampered", "--agents", 6, "--workers", 1)
    assert done.returncode == 1, done.stderr
    out = done.stdout
    c, s, e, value = changed["config"], changed["seed"], changed["episode"], changed["return"]
    assert f"config {c} seed {s} (" in out
    assert f"episode_return first differs at episode {e}: recorded {value + 1.0}, retrained {value}" in out
    assert f"config {changed['best']} seed 0 (" in out and "q_table first differs at state row 5" in out
    assert "cpu_model (folder: 'Some Other CPU'" in out  # the likely cause is named
    assert out.count("first differs") == 2 - (c == changed["best"] and s == 0)


def test_a_folder_from_another_master_seed_is_caught(folders, tmp_path):
    # seed 8's results under seed 7's config.toml: every agent differs, each is named
    mixed = Path(shutil.copytree(folders["seed 8"], tmp_path / "mixed"))
    shutil.copy(folders["seed 7"] / "config.toml", mixed / "config.toml")
    done = verify(mixed, "--agents", 4, "--seed", 3, "--workers", 1)
    assert done.returncode == 1, done.stderr
    named = [line for line in done.stdout.splitlines() if "first differs at episode" in line]
    assert len(named) >= 4, done.stdout  # the 4 drawn agents of the grid (heldout/ has its own best.toml)
    assert "4 of 6 agents" in done.stdout and "fingerprint equals the folder's" in done.stdout


def test_a_halving_search_verifies_its_rung_scores_and_its_heldout_folder(tmp_path):
    out = _sweep(tmp_path, "halving", "--search.method", "halving", "--search.min-episodes", 10,
                 "--search.heldout-seeds", 2)  # fmt: skip
    done = verify(out, "--agents", 100, "--workers", 1)
    assert done.returncode == 0, done.stderr
    line = done.stdout.strip()
    # the held-out seeds of the winner, and every tuning agent retrained through its rungs (10, 30, 80)
    assert "2 of 2 agents of" in line and "6 of 6 agents of search.csv (from config.toml)" in line, line
    assert "bit-identical" in line and "not recorded" not in line
    # One score changed by one bit is caught and named.
    tampered = tmp_path / "tampered"
    shutil.copytree(out, tampered)
    with open(tampered / "search.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    recorded = float(rows[1]["score_at_10"])  # configuration 1
    rows[1]["score_at_10"] = repr(float(np.nextafter(recorded, np.inf)))
    with open(tampered / "search.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    done = verify(tampered, "--agents", 100, "--workers", 1)
    assert done.returncode == 1, done.stderr
    assert "config 1 (" in done.stdout and "score_at_10 first differs" in done.stdout, done.stdout
    assert f"retrained {recorded!r}" in done.stdout


def test_a_folder_still_running_gets_one_line_and_exit_2(folders, tmp_path):
    running = Path(shutil.copytree(folders["seed 7"], tmp_path / "running"))
    (running / "checkpoint").mkdir()
    done = verify(running)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "still running" in lines[0], done.stderr


@pytest.mark.parametrize(
    ("case", "expected"),
    [("empty", "not a results folder (no config.toml)"), ("zero", "--agents must be >= 1, got 0")],
)
def test_more_bad_input_gets_one_line_and_exit_2(folders, tmp_path, capsys, case, expected):
    from experiments import verify as verify_cli  # the CLI's main, in this process: it stops before training

    target, extra = (tmp_path, []) if case == "empty" else (folders["seed 7"], ["--agents", "0"])
    assert verify_cli.main([str(target), *extra]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0]


# ------------------------------------------------------------------ export


def export(*args, prelude: str = "") -> subprocess.CompletedProcess:
    """``python -m experiments.export ARGS``; ``prelude`` runs first (e.g. to make an import fail)."""
    code = f"{prelude}import sys; from experiments.export import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run(
        [sys.executable, "-c", code, *map(str, args)], cwd=ROOT, capture_output=True, text=True, timeout=300
    )


@pytest.fixture(scope="module")
def exported(folders, tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("export")
    done = export(folders["seed 8"], "--tensorboard", out / "tb", "--wandb", out / "wb")
    assert done.returncode == 0, done.stderr
    assert "wrote 2 TensorBoard runs" in done.stdout and "wrote 6 offline W&B runs" in done.stdout
    return {"tb": out / "tb", "wb": out / "wb"}


def _rolling(returns: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over the last ``window`` episodes (fewer at the start), by hand."""
    return np.asarray([returns[max(0, e - window + 1) : e + 1].mean() for e in range(len(returns))])


def test_tensorboard_runs_hold_the_curves_and_the_hparams(folders, exported):
    from tbparse import SummaryReader

    results = cq.open_results(folders["seed 8"])
    returns = results.dataset["episode_return"].values.astype(np.float64)  # (2, 3, 80), every episode ran
    reader = SummaryReader(str(exported["tb"]), extra_columns={"dir_name"})
    scalars = reader.scalars
    assert sorted(set(scalars["dir_name"])) == ["config-0", "config-1"]
    for c in range(2):
        run = scalars[scalars["dir_name"] == f"config-{c}"]

        def series(tag, run=run):
            rows = run[run["tag"] == tag].sort_values("step")
            return rows["step"].to_numpy(), rows["value"].to_numpy()

        smoothed = np.stack([_rolling(returns[c, s], 10) for s in range(3)])
        for s in range(3):
            steps, values = series(f"rolling_mean/seed_{s}")
            np.testing.assert_array_equal(steps, np.arange(1, 81))
            np.testing.assert_allclose(values, smoothed[s], rtol=1e-6)
        steps, iqm = series("curve/iqm")
        np.testing.assert_array_equal(steps, np.arange(1, 81))
        np.testing.assert_allclose(iqm, [cq.stats.iqm(smoothed[:, e]) for e in range(80)], rtol=1e-6)
        _, low = series("curve/iqm_ci_low")
        _, high = series("curve/iqm_ci_high")
        assert len(low) == len(high) == 80 and np.all(low <= iqm + 1e-4) and np.all(iqm <= high + 1e-4)
        assert np.any(high - low > 0)
        _, final = series("final/final_iqm")
        assert final == pytest.approx([float(results.configs.loc[c, "final_iqm"])], rel=1e-6)
    hparams = reader.hparams  # the HParams plugin's session of each run
    alphas = {row.dir_name: row.value for row in hparams[hparams["tag"] == "alpha"].itertuples()}
    assert alphas == {f"config-{c}": results.configs.loc[c, "alpha"] for c in range(2)}


def _wandb_records(path: Path) -> list:
    """Every record of an offline run's ``.wandb`` file: W&B's LevelDB-style log
    (a 7-byte ``:W&B`` header, 32 KiB blocks of checksummed chunks) of
    ``wandb_internal_pb2.Record`` protobufs, W&B's own format."""
    from wandb.proto import wandb_internal_pb2

    data = path.read_bytes()
    assert data[:4] == b":W&B"
    block, pos, chunks, records = 32768, 7, b"", []
    while pos + 7 <= len(data):
        if block - pos % block < 7:  # a block's tail too short for a chunk header is padding
            pos += block - pos % block
            continue
        _, length, kind = struct.unpack("<IHB", data[pos : pos + 7])
        chunk, pos = data[pos + 7 : pos + 7 + length], pos + 7 + length
        if kind in (1, 2):  # full, first
            chunks = chunk
        elif kind in (3, 4):  # middle, last
            chunks += chunk
        if kind in (1, 4):
            records.append(wandb_internal_pb2.Record.FromString(chunks))
    return records


def test_wandb_offline_runs_one_per_agent_grouped_by_configuration(folders, exported):
    results = cq.open_results(folders["seed 8"])
    ds = results.dataset
    files = sorted(glob.glob(str(exported["wb"] / "wandb" / "offline-run-*" / "run-*.wandb")))
    assert len(files) == 6
    seen = set()
    for path in files:
        records = _wandb_records(Path(path))
        run = next(r.run for r in records if r.WhichOneof("record_type") == "run")
        config = {item.key: json.loads(item.value_json) for item in run.config.update}
        c, s = config["config"], config["seed"]
        seen.add((c, s))
        assert run.run_group == f"config-{c}" and run.display_name == f"config-{c}-seed-{s}"
        assert config["alpha"] == results.configs.loc[c, "alpha"] and config["master_seed"] == 8
        history = [r.history for r in records if r.WhichOneof("record_type") == "history"]
        values = [{i.nested_key[0]: json.loads(i.value_json) for i in h.item} for h in history]
        assert [v["_step"] for v in values] == list(range(1, 81))
        np.testing.assert_array_equal([v["return"] for v in values], ds["episode_return"].values[c, s])
        np.testing.assert_array_equal([v["length"] for v in values], ds["episode_length"].values[c, s])
        summaries = [r.summary for r in records if r.WhichOneof("record_type") == "summary"]
        final = {}
        for summary in summaries:
            final.update({(i.key or i.nested_key[0]): json.loads(i.value_json) for i in summary.update})
        assert final["final_mean"] == pytest.approx(float(ds["final_mean"].values[c, s]), rel=1e-6)
        assert final["episodes"] == 80
    assert seen == {(c, s) for c in range(2) for s in range(3)}


def test_a_missing_tracker_gets_one_line_saying_how_to_install_it(folders, tmp_path):
    # What an install without the [track] extra sees: the import fails.
    done = export(folders["seed 8"], "--wandb", tmp_path / "new", prelude="import sys; sys.modules['wandb'] = None; ")
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert (
        len(lines) == 1 and lines[0] == 'error: --wandb needs wandb, which is not installed: pip install -e ".[track]"'
    )
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize(
    ("case", "expected"),
    [
        ("exists", "already exists; pass --overwrite to replace it"),
        ("not-results", "not a results folder (no config.toml)"),
        ("nothing", "nothing to export; pass --tensorboard OUT and/or --wandb OUT"),
    ],
)
def test_export_bad_input_gets_one_line_and_exit_2(folders, exported, tmp_path, capsys, case, expected):
    from experiments import export as export_cli  # the CLI's main, in this process: it stops before writing

    folder, args = folders["seed 8"], ["--tensorboard", str(tmp_path / "new")]
    if case == "exists":
        args = ["--tensorboard", str(exported["tb"])]
    elif case == "not-results":
        folder = tmp_path
    elif case == "nothing":
        args = []
    assert export_cli.main([str(folder), *args]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0]
    assert not (tmp_path / "new").exists()


def test_bits_and_fingerprints_are_compared_as_documented():
    from cartq_jax.sweep.verify import differs, machine_differences

    quiet_nan = np.float32(np.nan)
    other_nan = np.frombuffer(np.uint32(0x7FC00001).tobytes(), np.float32)[0]  # another NaN payload
    recorded = np.array([1.0, 0.0, quiet_nan, 2.0], np.float32)
    retrained = np.array([1.0, -0.0, other_nan, np.nextafter(np.float32(2), np.float32(3))], np.float32)
    assert differs(recorded, retrained).tolist() == [False, True, False, True]  # -0.0 is another bit pattern
    here = {"cpu_model": "A", "cpu_flags": ["fma", "avx2"], "jaxlib": "0.10.2"}
    there = {"cpu_model": "A", "cpu_flags": ["fma", "avx2", "avx512f"], "jaxlib": "0.10.1"}
    assert machine_differences(there, here) == [
        "cpu_flags (no avx512f here)",
        "jaxlib (folder: '0.10.1', here: '0.10.2')",
    ]
    assert machine_differences(here, here) == []
    assert "no machine fingerprint" in machine_differences(None, here)[0]
