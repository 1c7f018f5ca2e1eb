"""``python -m experiments.benchmark`` and its contenders (:mod:`experiments.contenders`):
the smoke run end to end, the command line, the contenders' learning
statistics against each other, how ``T`` is chosen, and the pure helpers.

No test asserts any timing: only that the run completes, that every
contender runs (the ``dev`` extra installs every peer, so a skipped one is a
failure), that the JSON has the documented schema with positive, finite
figures, and that the contenders' agents behave alike.
"""

import itertools
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cartq_jax.engine import MIN_AGENTS_PER_DEVICE, MIN_AGENTS_PER_DEVICE_METHODS, xla_cpu
from experiments import benchmark, contenders, peers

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


def _check_ran(rows):
    """Every row ran, with positive, finite figures; the reasons of those that did not."""
    not_run = [f"{r['contender']} N={r['agents']}: {r['status']}" for r in rows if r["status"] != "ok"]
    assert not not_run, "contenders that did not run (the dev extra installs every one):\n" + "\n".join(not_run)
    for row in rows:
        assert set(row) >= RESULT_KEYS, row
        rate, ratio = row["agent_steps_per_s"], row["ratio_to_cartq_jax"]
        assert isinstance(rate, float) and math.isfinite(rate) and rate > 0, row
        assert isinstance(ratio, float) and math.isfinite(ratio) and ratio > 0, row
        assert row["compile_s"] >= 0, row
        assert row["peak_rss_mb"] > 0, row
        assert row["steps"] >= 1, row
        assert row["episodes"] > 0 and 1 <= row["mean_return"] <= 500, row


def test_quick_run(tmp_path):
    out = tmp_path / "bench.json"
    proc = _run(["--quick", "--json", str(out)], timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    data = json.loads(out.read_text())
    assert set(data) == {"results", "machine"}
    assert set(data["machine"]) >= MACHINE_KEYS
    rows = data["results"]
    seen = {(r["contender"], r["agents"]) for r in rows}
    assert len(seen) == len(rows), "one row per (contender, N)"
    # The method rows run only at --method-agents (256 1024 by default), none of --quick's N.
    assert seen == {(c, n) for c in contenders.MAIN_CONTENDERS for n in benchmark.QUICK_AGENTS}
    _check_ran(rows)
    cores = len(os.sched_getaffinity(0))
    for n in benchmark.QUICK_AGENTS:
        (ref,) = [r for r in rows if r["contender"] == "cartq_jax" and r["agents"] == n]
        assert ref["ratio_to_cartq_jax"] == 1.0
        assert ref["steps"] == benchmark.QUICK_STEPS
        # The sweep's path: a pinned worker per core (at most one per agent), each with its slots.
        assert ref["workers"] == min(cores, n) and ref["slots_per_worker"] >= MIN_AGENTS_PER_DEVICE
        assert ref["agent_steps"] == n * benchmark.QUICK_STEPS  # every agent's budget, padding not counted
    # The table is on screen: its header and one line per row.
    lines = proc.stdout.splitlines()
    assert any(line.startswith("| contender |") and "agent-steps/s (M)" in line for line in lines), proc.stdout
    for c in contenders.MAIN_CONTENDERS:
        assert sum(line.startswith(f"| {c} |") for line in lines) == len(benchmark.QUICK_AGENTS), c
    assert benchmark.METHODS_TITLE not in proc.stdout
    assert proc.stdout.startswith("machine:")


def test_method_row_against_q_learning(tmp_path):
    """A method row runs like the cartq_jax row (the sweep's path) with the
    method's agent, and its ratio is to cartq_jax's Q-learning at the same N.
    N = 1 (one worker each) keeps it quick."""
    out = tmp_path / "bench.json"
    argv = ["--contenders", "cartq_jax:traces16", "cartq_jax", "--agents", "1", "--method-agents", "1"]
    proc = _run([*argv, "--steps", "50", "--repeats", "1", "--json", str(out)], timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rows = {r["contender"]: r for r in json.loads(out.read_text())["results"]}
    assert set(rows) == {"cartq_jax", "cartq_jax:traces16"}
    ref, method = rows["cartq_jax"], rows["cartq_jax:traces16"]
    _check_ran([ref, method])
    assert method["agents"] == ref["agents"] == 1 and method["steps"] == 50 and method["agent_steps"] == 50
    assert method["ratio_to_cartq_jax"] == pytest.approx(method["agent_steps_per_s"] / ref["agent_steps_per_s"])
    # One worker each, its slots at each program's minimum (16 for a program with new methods).
    assert method["workers"] == ref["workers"] == 1
    assert (ref["slots_per_worker"], method["slots_per_worker"]) == (
        MIN_AGENTS_PER_DEVICE,
        MIN_AGENTS_PER_DEVICE_METHODS,
    )
    # The run trained and compiled the method's agent, Q-learning's for the reference.
    assert (method["method"], method["method_hparams"], method["target_ratio"]) == ("traces16", {"lambda_": 0.75}, 0.5)
    assert method["agent"]["lambda"] == 0.75 and method["agent"]["algorithm"] == "q_learning"
    assert method["shapes"]["features"] == ["traces"] and method["shapes"]["history"] == 16
    assert ref["method"] is None and ref["agent"]["lambda"] == 0.0
    assert ref["shapes"]["features"] == [] and ref["shapes"]["history"] == 0
    # Its own block on screen, with the target beside the ratio.
    lines = proc.stdout.splitlines()
    block = lines[lines.index(benchmark.METHODS_TITLE) + 1 :]
    header = next(ln for ln in block if ln.startswith("| method |"))
    assert "× vs Q-learning" in header and "| target |" in header
    (line,) = [ln for ln in block if ln.startswith("| cartq_jax:traces16 |")]
    assert f"| {method['ratio_to_cartq_jax']:.3f} | >= 0.50" in line
    assert sum(ln.startswith("| cartq_jax |") for ln in lines) == 1  # the reference row once, in the main table


def test_paper_loop_skipped_above_limit(tmp_path):
    out = tmp_path / "bench.json"
    args = ["--contenders", "paper-loop", "--agents", "1", "3", "--steps", "50", "--repeats", "1"]
    proc = _run([*args, "--paper-loop-max-agents", "2", "--json", str(out)], timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rows = {r["agents"]: r for r in json.loads(out.read_text())["results"]}
    assert set(rows) == {1, 3}
    assert rows[1]["status"] == "ok", rows[1]
    assert rows[1]["ratio_to_cartq_jax"] is None  # cartq_jax did not run
    assert rows[3]["status"].startswith("skipped: too slow (est. ")
    assert rows[3]["steps"] == 50


def test_import_starts_nothing():
    """The parent process imports cartq_jax (for the one bad-input path) but
    starts no JAX backend and loads none of the peers' packages."""
    code = (
        "import sys, experiments.benchmark, experiments.contenders\n"
        "from jax._src import xla_bridge\n"
        "assert not xla_bridge.backends_are_initialized()\n"
        "loaded = [m for m in ('numba', 'gymnasium', 'gymnax') if m in sys.modules]\n"
        "assert not loaded, loaded\n"
    )
    subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, check=True)


# ------------------------------------------------------------ command line


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--agents", "0"], "--agents must be >= 1, got 0"),
        (["--agents", "4", "-3"], "--agents must be >= 1, got -3"),
        (["--seconds", "0"], "--seconds must be > 0"),
        (["--seconds", "-1.5"], "--seconds must be > 0"),
        (["--steps", "0"], "--steps must be >= 1"),
        (["--repeats", "0"], "--repeats must be >= 1"),
        (["--devices", "0"], "--devices must be >= 1"),
        (["--child-timeout", "0"], "--child-timeout must be > 0"),
        (["--isolate", "agents"], "--isolate must be one of size contender"),
        (
            ["--contenders", "numba", "jaxx"],
            "--contenders: unknown jaxx; choose from " + " ".join(contenders.CONTENDERS),
        ),
        (
            ["--contenders", "cartq_jax", "cartq_jax:sarsa2"],
            "--contenders: unknown cartq_jax:sarsa2; choose from " + " ".join(contenders.CONTENDERS),
        ),
        (["--method-agents", "0"], "--method-agents must be >= 1, got 0"),
        (
            ["--contenders", "cartq_jax:sarsa", "--agents", "16"],
            "--method-agents: none of 256 1024 is in --agents 16",
        ),
    ],
)
def test_bad_arguments_one_line_exit_2(argv, expected, capsys):
    assert benchmark.main(argv) == 2
    captured = capsys.readouterr()
    (line,) = captured.err.splitlines()
    assert line.startswith(f"error: {expected}"), line
    assert captured.out == ""  # nothing ran


def test_bad_arguments_from_the_command_line():
    proc = _run(["--agents", "0"], timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == ["error: --agents must be >= 1, got 0"]


def test_help_lists_every_flag():
    proc = _run(["--help"], timeout=60)
    assert proc.returncode == 0, proc.stderr
    for flag in (
        "--agents",
        "--contenders",
        "--method-agents",
        "--seconds",
        "--steps",
        "--repeats",
        "--devices",
        "--paper-loop-max-agents",
        "--isolate",
        "--child-timeout",
        "--quick",
        "--json FILE",
    ):
        assert flag in proc.stdout, flag


def test_defaults_and_quick():
    args = benchmark.parse_args([])
    assert args.agents == benchmark.DEFAULT_AGENTS
    assert args.contenders == contenders.CONTENDERS
    assert (args.steps, args.repeats, args.isolate, args.quick) == (None, 3, "size", False)
    assert args.devices == (os.cpu_count() or 1)
    assert args.json is None
    # The method rows are in the default set, at 256 and 1024 agents only.
    assert set(contenders.METHOD_CONTENDERS) <= set(args.contenders)
    assert args.method_agents == benchmark.DEFAULT_METHOD_AGENTS == (256, 1024)
    assert benchmark.contender_sizes("cartq_jax:sarsa", args) == [256, 1024]
    assert benchmark.contender_sizes("cartq_jax", args) == list(benchmark.DEFAULT_AGENTS)
    quick = benchmark.parse_args(["--quick"])
    assert (quick.agents, quick.steps, quick.repeats, quick.isolate) == ((1, 16), 200, 1, "contender")
    assert benchmark.contender_sizes("cartq_jax:tiles8", quick) == []  # by default, no method rows with --quick
    picked = benchmark.parse_args(["--contenders", "cartq_jax:coarse", "--agents", "16", "4", "--method-agents", "4"])
    assert benchmark.contender_sizes("cartq_jax:coarse", picked) == [4]
    # Given values win over --quick's.
    given = ["--quick", "--agents", "3", "--steps", "7", "--repeats", "2", "--isolate", "size", "--json", "x.json"]
    mixed = benchmark.parse_args(given)
    assert (mixed.agents, mixed.steps, mixed.repeats, mixed.isolate, mixed.json) == ((3,), 7, 2, "size", Path("x.json"))
    picked = benchmark.parse_args(["--contenders", "numba", "gymnax", "--seconds", "0.5"])
    assert (picked.contenders, picked.seconds) == (("numba", "gymnax"), 0.5)


# ----------------------------------------------------- subprocess set-up


def test_child_env_flags(monkeypatch):
    loops = xla_cpu.SMALL_LOOP_FLAG
    # The user's flags, the small-loop flag this process's configure() added,
    # and a device count.
    monkeypatch.setenv("XLA_FLAGS", f"--xla_cpu_max_isa=AVX2 {loops} --xla_force_host_platform_device_count=7")
    # cartq_jax: one device; the child's own configure() adds the small-loop flag back.
    assert benchmark.child_env("cartq_jax-1device", 2)["XLA_FLAGS"] == "--xla_cpu_max_isa=AVX2"
    assert benchmark.child_env("cartq_jax", 2)["XLA_FLAGS"] == "--xla_cpu_max_isa=AVX2"
    # gymnax: XLA's default loop threshold, the user's device count.
    assert benchmark.child_env("gymnax", 2)["XLA_FLAGS"].split() == [
        "--xla_cpu_max_isa=AVX2",
        "--xla_force_host_platform_device_count=7",
    ]
    monkeypatch.delenv("XLA_FLAGS")
    assert benchmark.child_env("gymnax", 3)["XLA_FLAGS"].split() == ["--xla_force_host_platform_device_count=3"]
    assert "XLA_FLAGS" not in benchmark.child_env("cartq_jax-1device", 3)
    assert "XLA_FLAGS" not in benchmark.child_env("numba", 3)
    assert str(REPO_ROOT) in benchmark.child_env("numba", 3)["PYTHONPATH"]
    # Backend options of the user's own are kept, for gymnax too.
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=5")
    assert benchmark.child_env("gymnax", 1)["XLA_FLAGS"].split() == [
        "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=5",
        "--xla_force_host_platform_device_count=1",
    ]
    # The run's compilation cache goes to cartq_jax's children (and their workers) only.
    for c in ("cartq_jax", "cartq_jax:tiles8", "cartq_jax-1device"):
        env = benchmark.child_env(c, 1, "/tmp/cache")
        assert (env["JAX_COMPILATION_CACHE_DIR"], env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]) == (
            "/tmp/cache",
            "0",
        )
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    assert "JAX_COMPILATION_CACHE_DIR" not in benchmark.child_env("gymnax", 1, "/tmp/cache")


def test_child_flags_after_importing_cartq_jax():
    """In the children themselves: importing cartq_jax changes no flag (gymnax
    keeps XLA's defaults); cartq_jax.configure(), which a cartq_jax child calls,
    turns the loop compilation on."""
    flags = "print(os.environ.get('XLA_FLAGS', ''))"
    code = f"import os, cartq_jax; {flags}; cartq_jax.configure(); {flags}"
    procs = {
        c: subprocess.Popen(
            [sys.executable, "-c", code], env=benchmark.child_env(c, 2), stdout=subprocess.PIPE, text=True
        )
        for c in ("cartq_jax-1device", "gymnax")
    }
    flags = {c: [line.split() for line in p.communicate(timeout=120)[0].splitlines()] for c, p in procs.items()}
    assert flags["cartq_jax-1device"] == [[], [xla_cpu.SMALL_LOOP_FLAG]]
    assert flags["gymnax"][0] == ["--xla_force_host_platform_device_count=2"]


def test_unavailable_is_skipped_only_when_not_installed():
    missing = peers.import_problem("cartq_jax_no_such_package")
    assert contenders._unavailable("gymnax", 4, None, missing)["status"] == f"skipped: {missing}"
    broken = "gymnax import failed: ImportError: cannot import name 'x'"
    assert contenders._unavailable("gymnax", 4, None, broken)["status"] == f"failed: {broken}"


# ------------------------------------- the contenders' agents behave alike

SAME_AGENT_AGENTS = 256
SAME_AGENT_STEPS = 4608
"""Steps per agent of the comparison; cartq_jax's records hold
``contenders.episodes_for`` of them, so the run also checks that those do
not run out."""


@pytest.fixture(scope="module")
def same_agent_runs():
    """Per-agent steps and episode counts of the paper's agent, ``SAME_AGENT_AGENTS``
    agents, ``SAME_AGENT_STEPS`` steps each, on cartq_jax's engine, on gymnax's
    CartPole and in numba (Gymnasium's physics, ``tests/test_peers.py``):
    ``(steps, episodes, return_sum)`` each."""
    n, t = SAME_AGENT_AGENTS, SAME_AGENT_STEPS
    cartq = contenders.one_device_workload(n, t).run()
    _, gx_steps, gx_episodes, gx_returns = peers.gymnax_run(n, t, contenders.SEED)
    _, numba_episodes, numba_returns = peers.numba_run(n, t, contenders.SEED)
    return {
        "cartq_jax": (cartq.steps, cartq.episodes, cartq.return_sum),
        "gymnax": (gx_steps, gx_episodes, float(gx_returns.sum())),
        "numba": (np.full(n, t), numba_episodes, float(numba_returns.sum())),
    }


def test_every_agent_steps_t_times(same_agent_runs):
    for name, (steps, episodes, _) in same_agent_runs.items():
        np.testing.assert_array_equal(steps, SAME_AGENT_STEPS, err_msg=name)
        assert episodes.shape == (SAME_AGENT_AGENTS,), name
    assert same_agent_runs["cartq_jax"][1].max() < contenders.episodes_for(SAME_AGENT_STEPS)


def test_same_agent_same_episode_statistics(same_agent_runs):
    """At ε ≈ 1 the agents act almost at random, so over the same steps their
    episode counts must agree: the difference of the means within 5 standard
    errors (from the sample spread of the counts)."""
    for (a, (_, ea, _)), (b, (_, eb, _)) in itertools.combinations(same_agent_runs.items(), 2):
        ea, eb = ea.astype(float), eb.astype(float)
        se = math.sqrt(ea.var(ddof=1) / len(ea) + eb.var(ddof=1) / len(eb))
        assert se > 0
        z = (ea.mean() - eb.mean()) / se
        assert abs(z) < 5, f"{a} {ea.mean():.2f} ± {ea.std(ddof=1):.2f} vs {b} {eb.mean():.2f} ± {eb.std(ddof=1):.2f}"
    for name, (_, episodes, return_sum) in same_agent_runs.items():
        # CartPole-v1 pays 1 per step: the finished episodes' returns are their lengths.
        mean_length = return_sum / episodes.sum()
        assert 15 < mean_length < 30, (name, mean_length)  # a random policy's episodes last about 22 steps


# ------------------------------------------------------------ choosing T


@pytest.mark.parametrize(
    ("x", "expected"),
    [(0.0, 0), (0.4, 0), (1.0, 1), (7.6, 8), (12.0, 12), (123.0, 120), (1_049_999.0, 1_000_000), (float("nan"), 0)],
)
def test_round_significant(x, expected):
    assert contenders.round_significant(x) == expected


def test_choose_steps():
    # 1.5 s at 10M agent-steps/s over 16 agents: 937500 -> two significant digits.
    assert contenders.choose_steps(1e7, 16, 1.5, min_steps=1, max_steps=10**9) == 940_000
    assert contenders.choose_steps(1e7, 4096, 1.0, min_steps=200, max_steps=10**9) == 2400
    # Clipped at both ends.
    assert contenders.choose_steps(1e3, 4096, 1.0, min_steps=200, max_steps=20_000) == 200
    assert contenders.choose_steps(1e9, 1, 3.0, min_steps=200, max_steps=20_000) == 20_000
    # Unknown rate: the minimum.
    for rate in (0.0, -1.0, math.nan, math.inf):
        assert contenders.choose_steps(rate, 4, 1.0, min_steps=300, max_steps=10**6) == 300
    with pytest.raises(ValueError):
        contenders.choose_steps(1e6, 0, 1.0)
    with pytest.raises(ValueError):
        contenders.choose_steps(1e6, 1, 1.0, min_steps=10, max_steps=5)


def test_choose_steps_hits_target():
    for rate in (3e4, 1e6, 2.5e7):
        for agents in (1, 16, 1024):
            t = contenders.choose_steps(rate, agents, 2.0, min_steps=1, max_steps=10**12)
            assert 1.8 <= contenders.estimate_seconds(agents, t, rate) <= 2.2 or t == 1


def test_step_limits_pilots_and_corrections():
    from cartq_jax.sweep.config import RunConfig

    # The streamed rows train at least one of the sweep's default chunks per agent.
    assert contenders.step_limits("cartq_jax")[0] == contenders.STREAMED_MIN_STEPS == RunConfig().chunk_steps
    assert contenders.step_limits("cartq_jax:tiles8") == contenders.step_limits("cartq_jax")
    assert contenders.step_limits("cartq_jax-1device") == (contenders.MIN_STEPS, contenders.MAX_STEPS)
    assert contenders.step_limits("paper-loop") == (contenders.MIN_STEPS, contenders.SLOW_MAX_STEPS)
    # A pilot of PILOT_AGENT_STEPS agent-steps, within the limits.
    assert contenders.pilot_steps("cartq_jax-1device", 1) == contenders.PILOT_AGENT_STEPS
    assert contenders.pilot_steps("cartq_jax-1device", 10**6) == contenders.MIN_STEPS
    assert contenders.pilot_steps("paper-loop", 1) == contenders.SLOW_MAX_STEPS
    assert contenders.pilot_steps("cartq_jax", 4096) == contenders.STREAMED_MIN_STEPS
    # Close to the target: no correction; far off: rescaled; blocked by the limits: none.
    assert contenders.corrected_steps(1000, 1.2, 1.5, (1, 10**6)) is None
    assert contenders.corrected_steps(1000, 0.1, 1.5, (1, 10**6)) == 15_000
    assert contenders.corrected_steps(1000, 10.0, 1.5, (1, 10**6)) == 150
    assert contenders.corrected_steps(200, 0.01, 1.5, (1, 200)) is None


def test_measure_calibrates_then_corrects_once(monkeypatch):
    """:func:`contenders.measure` with a contender that reports 10,000
    agent-steps/s, but whose pilot misjudges its rate by 10x: the pilot (run
    by ``autorange`` until 0.2 s of wall time) sets T, the first timed run is
    far off and sets T once more, and then the repeats run."""
    built = []

    def fake(contender, agents, steps):
        rate = 1e5 if not built else 1e4  # the pilot (built first) reads 10x too fast
        built.append(steps)

        def run():
            time.sleep(0.03)
            return contenders.Run(agents * steps / rate, np.full(agents, steps), np.ones(agents), 20.0 * agents)

        return contenders.Workload(run, compile_s=0.5, info={"fake": True})

    monkeypatch.setattr(contenders, "workload", fake)
    row = contenders.measure("cartq_jax-1device", 4, {"steps": None, "seconds": 1.5, "repeats": 3})
    pilot = contenders.pilot_steps("cartq_jax-1device", 4)
    assert built == [pilot, 38_000, 3_800]  # 1.5 s x 1e5 / 4 = 37,500; then from the first run's 15.2 s
    assert row["steps"] == 3_800 and len(row["repeats_s"]) == 3 and row["repeats_s"][0] == pytest.approx(1.52)
    assert row["agent_steps_per_s"] == pytest.approx(1e4) and row["compile_s"] == 0.5 and row["fake"]
    assert row["agent_steps"] == 4 * 3_800 and row["mean_return"] == 20.0
    # A fixed T is never calibrated or corrected.
    built.clear()
    assert contenders.measure("cartq_jax-1device", 4, {"steps": 500, "seconds": 1.5, "repeats": 2})["steps"] == 500
    assert built == [500]


def _episode_length(env, start, actions) -> int:
    """Steps until gymnasium's CartPole terminates from ``start`` under ``actions``."""
    env.state = np.array(start, dtype=np.float64)
    env.steps_beyond_terminated = None
    for t, action in enumerate(actions, 1):
        if env.step(action)[2]:
            return t
    return len(actions)


def test_records_hold_every_episode():
    """The records' size from the physics, not from the module's own formula:
    no episode from CartPole's start box (±0.05) is shorter than the shortest
    of pushing one way from each corner, so ``T`` steps finish at most
    ``T // shortest`` episodes, fewer than :func:`contenders.episodes_for` holds."""
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv

    env = CartPoleEnv()
    env.reset(seed=0)
    corners = itertools.product((-0.05, 0.05), repeat=4)
    shortest = min(_episode_length(env, c, [a] * 500) for c in corners for a in (0, 1))
    rng = np.random.default_rng(0)
    for _ in range(300):  # no random start and policy does better
        start, actions = rng.uniform(-0.05, 0.05, 4), rng.integers(0, 2, 500).tolist()
        assert _episode_length(env, start, actions) >= shortest
    for steps in (1, 200, 4608, 10**5, contenders.MAX_STEPS):
        assert steps // shortest < contenders.episodes_for(steps), steps


# ------------------------------------------------------------ rows and methods


def test_add_ratios():
    rows = [
        {"contender": "cartq_jax", "agents": 1, "agent_steps_per_s": 2.0, "status": "ok"},
        {"contender": "numba", "agents": 1, "agent_steps_per_s": 5.0, "status": "ok"},
        {"contender": "numba", "agents": 16, "agent_steps_per_s": 5.0, "status": "ok"},
        {"contender": "gymnax", "agents": 1, "agent_steps_per_s": None, "status": "skipped: no"},
    ]
    benchmark.add_ratios(rows)
    assert [r["ratio_to_cartq_jax"] for r in rows] == [1.0, 2.5, None, None]


EXPECTED_METHODS = {
    # name: (algorithm, n_step, lambda, tilings, bins, explicit edges), (features, tables, history, num_states)
    "sarsa": (("sarsa", 1, 0.0, 1, [11] * 4, False), (["sarsa"], 1, 0, 11**4)),
    "expected_sarsa": (("expected_sarsa", 1, 0.0, 1, [11] * 4, False), (["expected_sarsa"], 1, 0, 11**4)),
    "double_q": (("double_q", 1, 0.0, 1, [11] * 4, False), (["double_q"], 2, 0, 11**4)),
    "n_step16": (("q_learning", 16, 0.0, 1, [11] * 4, False), (["n_step"], 1, 16, 11**4)),
    "traces16": (("q_learning", 1, 0.75, 1, [11] * 4, False), (["traces"], 1, 16, 11**4)),
    "tiles8": (("q_learning", 1, 0.0, 8, [11] * 4, False), ([], 1, 0, 11**4)),
    "boxes162": (("q_learning", 1, 0.0, 1, [3, 3, 6, 3], True), ([], 1, 0, 162)),
    "coarse": (("q_learning", 1, 0.0, 1, [1, 1, 6, 12], False), ([], 1, 0, 72)),
    "traces16_tiles8": (("sarsa", 1, 0.75, 8, [11] * 4, False), (["sarsa", "traces"], 1, 16, 11**4)),
}


@pytest.mark.parametrize("method", [*contenders.METHODS, None])
def test_method_hparams_are_the_method(method):
    """Each method row's agent, and the shapes its program compiles, are that method's."""
    import cartq_jax

    stacked = cartq_jax.stack([contenders.method_hparams(method, 1000)])
    info = contenders.agent_info(stacked, cartq_jax.Shapes.for_batch(stacked))
    if method is None:
        agent, shapes = ("q_learning", 1, 0.0, 1, [11] * 4, False), ([], 1, 0, 11**4)
    else:
        agent, shapes = EXPECTED_METHODS[method]
    keys = ("algorithm", "n_step", "lambda", "tilings", "bins", "explicit_edges")
    assert tuple(info["agent"][k] for k in keys) == agent
    assert tuple(info["shapes"][k] for k in ("features", "tables", "history", "num_states")) == shapes
    assert info["shapes"]["tilings"] == agent[3]


def test_methods_and_targets():
    assert set(contenders.METHODS) == set(EXPECTED_METHODS)
    assert tuple(f"cartq_jax:{m}" for m in EXPECTED_METHODS) == contenders.METHOD_CONTENDERS
    assert set(contenders.METHOD_TARGETS) <= set(contenders.METHODS)
    assert contenders.METHOD_TARGETS["sarsa"] == contenders.METHOD_TARGETS["double_q"] == 0.85
    assert (contenders.METHOD_TARGETS["n_step16"], contenders.METHOD_TARGETS["traces16"]) == (0.6, 0.5)
    assert (contenders.METHOD_TARGETS["tiles8"], contenders.METHOD_TARGETS["traces16_tiles8"]) == (0.4, 0.15)
    assert [contenders.method_of(c) for c in ("cartq_jax:tiles8", "cartq_jax", "numba")] == ["tiles8", None, None]
    with pytest.raises(contenders.InputError, match="unknown method nope"):
        contenders.method_hparams("nope", 100)


def test_method_ratios_are_to_cartq_jax_at_the_same_n():
    rows = [
        {"contender": "cartq_jax", "agents": 256, "agent_steps_per_s": 4.0, "status": "ok"},
        {"contender": "cartq_jax", "agents": 1024, "agent_steps_per_s": 8.0, "status": "ok"},
        {"contender": "cartq_jax:sarsa", "agents": 256, "agent_steps_per_s": 3.0, "status": "ok"},
        {"contender": "cartq_jax:sarsa", "agents": 1024, "agent_steps_per_s": 4.0, "status": "ok"},
        {"contender": "cartq_jax:coarse", "agents": 4096, "agent_steps_per_s": 9.0, "status": "ok"},
    ]
    benchmark.add_ratios(rows)
    assert [r["ratio_to_cartq_jax"] for r in rows] == [1.0, 1.0, 0.75, 0.5, None]
    table = benchmark.format_table(rows)
    assert "(no cartq_jax row at N = 4096" in table
    targets = [benchmark.format_target(r) for r in rows[2:]]
    assert targets == [">= 0.85 (below)", ">= 0.85 (below)", "-"]
    assert benchmark.format_target({**rows[2], "ratio_to_cartq_jax": 0.9}) == ">= 0.85 (met)"


def test_format_table_and_json_safe():
    rows = [
        {"contender": "cartq_jax", "agents": 16, "steps": 1000, "agent_steps_per_s": 2.5e6, "compile_s": 1.234},
        contenders.skipped("paper-loop", 4096, 10, "too slow (est. 1e+03 s)"),
    ]
    rows[0].update(peak_rss_mb=321.0, ratio_to_cartq_jax=1.0, status="ok")
    table = benchmark.format_table(rows).splitlines()
    assert table[0].startswith("| contender | N | T |")
    assert table[2] == "| cartq_jax | 16 | 1000 | 2.500 | 1.000 | 1.23 | 321 | ok |"
    assert table[3] == "| paper-loop | 4096 | 10 | - | - | - | - | skipped: too slow (est. 1e+03 s) |"
    assert benchmark.METHODS_TITLE not in table  # no method rows, no methods block
    method = {**rows[0], "contender": "cartq_jax:tiles8", "ratio_to_cartq_jax": 0.5}
    both = benchmark.format_table([*rows, method]).splitlines()
    assert both[:4] == table
    assert both[4:7] == ["", benchmark.METHODS_TITLE, ""]
    assert both[7].startswith("| method | N |") and "| × vs Q-learning | target |" in both[7]
    assert both[9] == "| cartq_jax:tiles8 | 16 | 1000 | 2.500 | 0.500 | >= 0.40 (met) | 1.23 | 321 | ok |"
    assert contenders.json_safe({"a": [math.nan, 1.0, math.inf], "b": "x"}) == {"a": [None, 1.0, None], "b": "x"}
