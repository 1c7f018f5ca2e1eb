"""``python -m experiments.benchmark``: the smoke run end to end, and its pure helpers.

No test asserts any timing: only that the run completes, the JSON has the
documented schema and the figures are positive and finite.
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import benchmark, xla_cpu

REPO_ROOT = Path(__file__).resolve().parent.parent
RESULT_KEYS = {
    "contender",
    "agents",
    "steps",
    "agent_steps_per_s",
    "compile_s",
    "peak_rss_mb",
    "ratio_to_cartq_jax",
    "status",
}
MACHINE_KEYS = {"cpu_model", "cores", "python", "jax", "numpy", "numba", "date"}


def _run(args, timeout):
    return subprocess.run(
        [sys.executable, "-m", "experiments.benchmark", *args],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def _check_row(row):
    assert set(row) >= RESULT_KEYS, row
    status = row["status"]
    if status == "ok":
        rate = row["agent_steps_per_s"]
        assert isinstance(rate, float) and math.isfinite(rate) and rate > 0, row
        assert isinstance(row["ratio_to_cartq_jax"], float) and math.isfinite(row["ratio_to_cartq_jax"]), row
        assert row["ratio_to_cartq_jax"] > 0, row
        assert row["compile_s"] >= 0, row
        assert row["peak_rss_mb"] > 0, row
        assert row["steps"] >= 1, row
    else:
        assert status.startswith("skipped:"), row
        assert row["agent_steps_per_s"] is None and row["ratio_to_cartq_jax"] is None, row


def test_quick_run(tmp_path):
    out = tmp_path / "bench.json"
    proc = _run(["--quick", "--json", str(out)], timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    data = json.loads(out.read_text())
    assert set(data) == {"results", "machine"}
    assert set(data["machine"]) >= MACHINE_KEYS
    rows = data["results"]
    seen = {(r["contender"], r["agents"]) for r in rows}
    assert len(seen) == len(rows), "one row per (contender, N)"
    assert seen == {(c, n) for c in benchmark.CONTENDERS for n in benchmark.QUICK_AGENTS}
    for row in rows:
        _check_row(row)
    for n in benchmark.QUICK_AGENTS:
        (ref,) = [r for r in rows if r["contender"] == "cartq_jax" and r["agents"] == n]
        assert ref["status"] == "ok", ref
        assert ref["ratio_to_cartq_jax"] == 1.0
        assert ref["steps"] == benchmark.QUICK_STEPS
    # The table is on screen: its header and one line per row.
    lines = proc.stdout.splitlines()
    assert any(line.startswith("contender") and "agent-steps/s (M)" in line for line in lines), proc.stdout
    for c in benchmark.CONTENDERS:
        assert sum(line.startswith(c + " ") for line in lines) == len(benchmark.QUICK_AGENTS), c
    assert proc.stdout.startswith("machine:")


def test_paper_loop_skipped_above_limit(tmp_path):
    pytest.importorskip("gymnasium")
    out = tmp_path / "bench.json"
    args = ["--contenders", "paper-loop", "--agents", "1", "3", "--steps", "50", "--repeats", "1"]
    proc = _run([*args, "--paper-loop-max-agents", "2", "--json", str(out)], timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rows = {r["agents"]: r for r in json.loads(out.read_text())["results"]}
    assert set(rows) == {1, 3}
    assert rows[1]["status"] == "ok"
    assert rows[1]["ratio_to_cartq_jax"] is None  # cartq_jax did not run
    assert rows[3]["status"].startswith("skipped: too slow (est. ")
    assert rows[3]["steps"] == 50


def test_import_is_light():
    code = "import sys, experiments.benchmark; assert 'jax' not in sys.modules and 'numba' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, check=True)


def test_bad_arguments_exit_2():
    proc = _run(["--agents", "0"], timeout=60)
    assert proc.returncode == 2
    assert "--agents" in proc.stderr


@pytest.mark.parametrize(
    ("x", "expected"),
    [(0.0, 0), (0.4, 0), (1.0, 1), (7.6, 8), (12.0, 12), (123.0, 120), (1_049_999.0, 1_000_000), (float("nan"), 0)],
)
def test_round_significant(x, expected):
    assert benchmark.round_significant(x) == expected


def test_choose_steps():
    # 1.5 s at 10M agent-steps/s over 16 agents: 937500 -> two significant digits.
    assert benchmark.choose_steps(1e7, 16, 1.5, min_steps=1, max_steps=10**9) == 940_000
    assert benchmark.choose_steps(1e7, 4096, 1.0, min_steps=200, max_steps=10**9) == 2400
    # Clipped at both ends.
    assert benchmark.choose_steps(1e3, 4096, 1.0, min_steps=200, max_steps=20_000) == 200
    assert benchmark.choose_steps(1e9, 1, 3.0, min_steps=200, max_steps=20_000) == 20_000
    # Unknown rate: the minimum.
    for rate in (0.0, -1.0, math.nan, math.inf):
        assert benchmark.choose_steps(rate, 4, 1.0, min_steps=300, max_steps=10**6) == 300
    with pytest.raises(ValueError):
        benchmark.choose_steps(1e6, 0, 1.0)
    with pytest.raises(ValueError):
        benchmark.choose_steps(1e6, 1, 1.0, min_steps=10, max_steps=5)


def test_choose_steps_hits_target():
    for rate in (3e4, 1e6, 2.5e7):
        for agents in (1, 16, 1024):
            t = benchmark.choose_steps(rate, agents, 2.0, min_steps=1, max_steps=10**12)
            assert 1.8 <= benchmark.estimate_seconds(agents, t, rate) <= 2.2 or t == 1


def test_pilot_and_correction_steps():
    assert benchmark.pilot_steps("cartq_jax", 1) == benchmark.PILOT_AGENT_STEPS
    assert benchmark.pilot_steps("cartq_jax", 10**6) == benchmark.PILOT_MIN_STEPS
    assert benchmark.pilot_steps("paper-loop", 1) == benchmark.PILOT_MAX_STEPS_SLOW
    # A long-enough pilot stops; a short one grows by 2x..16x, capped.
    assert benchmark.next_pilot_steps(100, 0.3, 0.25, 10**6) is None
    assert benchmark.next_pilot_steps(100, 0.2, 0.25, 10**6) == 200
    assert benchmark.next_pilot_steps(100, 0.0001, 0.25, 10**6) == 1600
    assert benchmark.next_pilot_steps(100, 0.0, 0.25, 150) == 150
    assert benchmark.next_pilot_steps(150, 0.0, 0.25, 150) is None
    # Close to the target: no correction; far off: rescaled; blocked by limits: none.
    assert benchmark.corrected_steps(1000, 1.2, 1.5, 1, 10**6) is None
    assert benchmark.corrected_steps(1000, 0.1, 1.5, 1, 10**6) == 15_000
    assert benchmark.corrected_steps(1000, 10.0, 1.5, 1, 10**6) == 150
    assert benchmark.corrected_steps(200, 0.01, 1.5, 1, 200) is None


def test_records_capacity_gives_few_agents_room_for_long_runs():
    budget = benchmark.RECORDS_BUDGET_BYTES
    assert benchmark.records_capacity(8) == budget // 64  # room for T of about 6x that
    assert benchmark.records_capacity(8) * 8 * 8 <= budget
    assert benchmark.records_capacity(4096) == benchmark.DEFAULT_MAX_EPISODES  # the floor
    assert benchmark.records_capacity(1) == benchmark.MAX_STEPS // 6 + 32  # no more than MAX_STEPS needs
    assert benchmark.records_capacity(8, 123) == 123  # --max-episodes wins
    assert benchmark.steps_within_episodes(benchmark.records_capacity(1)) >= benchmark.MAX_STEPS - 6 * 32


def test_step_limits():
    # CartPole episodes from the standard start last >= ~8 steps: T stays within
    # cartq_jax's episode budget.
    for episodes in (100, 20_000, 10**6):
        assert benchmark.steps_within_episodes(episodes) <= 6 * episodes
    assert benchmark.steps_within_episodes(10) == 0
    lo, hi = benchmark.step_limits("cartq_jax", 20_000)
    assert lo == benchmark.MIN_STEPS and hi == benchmark.steps_within_episodes(20_000)
    assert benchmark.step_limits("cartq_jax-1device", 1) == (benchmark.MIN_STEPS, benchmark.MIN_STEPS)
    assert benchmark.step_limits("paper-loop", 1) == (benchmark.MIN_STEPS, benchmark.SLOW_MAX_STEPS)
    assert benchmark.step_limits("numba", 1) == (benchmark.MIN_STEPS, benchmark.MAX_STEPS)


def test_add_ratios():
    rows = [
        {"contender": "cartq_jax", "agents": 1, "agent_steps_per_s": 2.0, "status": "ok"},
        {"contender": "numba", "agents": 1, "agent_steps_per_s": 5.0, "status": "ok"},
        {"contender": "numba", "agents": 16, "agent_steps_per_s": 5.0, "status": "ok"},
        {"contender": "gymnax", "agents": 1, "agent_steps_per_s": None, "status": "skipped: no"},
    ]
    benchmark.add_ratios(rows)
    assert [r["ratio_to_cartq_jax"] for r in rows] == [1.0, 2.5, None, None]


def test_format_table_and_json_safe():
    rows = [
        {"contender": "cartq_jax", "agents": 16, "steps": 1000, "agent_steps_per_s": 2.5e6, "compile_s": 1.234},
        benchmark.skipped("paper-loop", 4096, 10, "too slow (est. 1e+03 s)"),
    ]
    rows[0].update(peak_rss_mb=321.0, ratio_to_cartq_jax=1.0, status="ok")
    table = benchmark.format_table(rows).splitlines()
    assert table[0].split()[:3] == ["contender", "N", "T"]
    assert "2.500" in table[2] and "1.000" in table[2] and "1.23" in table[2] and "321" in table[2]
    assert table[3].startswith("paper-loop") and table[3].endswith("skipped: too slow (est. 1e+03 s)")
    assert benchmark.json_safe({"a": [math.nan, 1.0, math.inf], "b": "x"}) == {"a": [None, 1.0, None], "b": "x"}


def test_child_env_device_flags(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_max_isa=AVX2 --xla_force_host_platform_device_count=7")
    loops = xla_cpu.SMALL_LOOP_FLAG  # cartq_jax compiles its loop as the sweep does; gymnax keeps XLA's defaults
    assert benchmark.child_env("cartq_jax", 2)["XLA_FLAGS"].split() == [
        "--xla_cpu_max_isa=AVX2",
        loops,
        "--xla_force_host_platform_device_count=7",
    ]
    assert benchmark.child_env("cartq_jax-1device", 2)["XLA_FLAGS"] == f"--xla_cpu_max_isa=AVX2 {loops}"
    monkeypatch.delenv("XLA_FLAGS")
    assert benchmark.child_env("gymnax", 3)["XLA_FLAGS"] == "--xla_force_host_platform_device_count=3"
    assert "XLA_FLAGS" not in benchmark.child_env("numba", 3)
    assert str(REPO_ROOT) in benchmark.child_env("numba", 3)["PYTHONPATH"]
