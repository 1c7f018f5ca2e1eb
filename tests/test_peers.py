"""The benchmark's reference contenders (:mod:`experiments.peers`): each runs
sanely, numba's kernels match NumPy and Gymnasium bit for bit, and a missing
package is told apart from a broken one.

The ``dev`` extra installs every peer's package (through ``bench``), so a
package that does not import fails these tests (:func:`_require`) rather than
skipping them.
"""

import math
import subprocess
import sys
import warnings

import numpy as np
import pytest

from experiments import peers

SMALL_AGENTS, SMALL_STEPS = 4, 2000


def _require(module: str) -> None:
    """Fail (not skip) when a peer's package does not import: CI installs them all."""
    problem = peers.import_problem(module)
    if problem is not None:
        pytest.fail(f"{problem} (install the dev extra: pip install -e '.[dev]')")


def _check_sane(res, agent_steps):
    assert set(res) >= {
        "agent_steps_per_s",
        "compile_s",
        "seconds",
        "episodes",
        "mean_return",
    }
    assert res["agent_steps_per_s"] > 0
    assert res["seconds"] > 0
    assert res["compile_s"] >= 0
    assert res["episodes"] > 0
    assert 1 <= res["mean_return"] <= 500
    assert 0 < res["agent_steps"] <= agent_steps


def test_import_is_light():
    code = (
        "import sys, experiments.peers as p; "
        "bad = [m for m in ('jax', 'numba', 'gymnasium') if m in sys.modules]; "
        "assert not bad, bad; print(sorted(p.available()))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "numba-parallel" in out.stdout


def test_available_names():
    avail = peers.available()
    assert set(avail) == set(peers.CONTENDERS) == set(peers.CONTENDER_FUNCS)
    for reason in avail.values():
        assert reason is None or isinstance(reason, str)


def test_edges_are_the_papers():
    assert peers.EDGES.shape == (4, 10)
    np.testing.assert_array_equal(peers.EDGES[2], np.linspace(-0.2095, 0.2095, 10))
    assert peers.N_STATES == 11**4


def test_paper_loop_sane():
    _require("gymnasium")
    res = peers.paper_loop(2, 1000, seed=0)
    _check_sane(res, 2 * 1000)
    assert res["compile_s"] == 0.0
    assert res["agent_steps"] == 2000


def test_gymnasium_vector_sane():
    _require("gymnasium")
    res = peers.gymnasium_vector(SMALL_AGENTS, SMALL_STEPS, seed=0)
    _check_sane(res, SMALL_AGENTS * SMALL_STEPS)
    # One NEXT_STEP reset call per finished episode (minus those still pending at the end).
    resets = SMALL_AGENTS * SMALL_STEPS - res["agent_steps"]
    assert res["episodes"] - SMALL_AGENTS <= resets <= res["episodes"]


@pytest.mark.parametrize("fn", ["numba_serial", "numba_parallel"])
def test_numba_sane(fn):
    _require("numba")
    res = getattr(peers, fn)(SMALL_AGENTS, SMALL_STEPS, seed=0)
    _check_sane(res, SMALL_AGENTS * SMALL_STEPS)
    assert res["agent_steps"] == SMALL_AGENTS * SMALL_STEPS


def test_numba_serial_equals_parallel():
    _require("numba")
    q1, e1, r1 = peers.numba_run(5, 3000, seed=7, parallel=False)
    q2, e2, r2 = peers.numba_run(5, 3000, seed=7, parallel=True)
    np.testing.assert_array_equal(q1, q2)
    np.testing.assert_array_equal(e1, e2)
    np.testing.assert_array_equal(r1, r2)
    assert not np.array_equal(q1[0], q1[1])  # agents are seeded differently


def test_numba_digitize_matches_numpy():
    _require("numba")
    k = peers.numba_kernels()
    rng = np.random.default_rng(0)
    for d in range(4):
        edges = peers.EDGES[d]
        span = edges[-1] - edges[0]
        values = np.concatenate(
            [
                rng.uniform(edges[0] - span, edges[-1] + span, 2000),
                edges,  # exactly on edges
                np.nextafter(edges, -np.inf),
                np.nextafter(edges, np.inf),
                [-np.inf, np.inf, -1e30, 1e30, 0.0],
            ]
        )
        expected = np.digitize(values, edges)
        got = np.array([k.digitize(v, edges) for v in values])
        np.testing.assert_array_equal(got, expected)


def test_numba_state_index_matches_numpy_on_float32_obs():
    _require("numba")
    k = peers.numba_kernels()
    rng = np.random.default_rng(1)
    states = rng.uniform(-1.5, 1.5, (3000, 4)) * np.array([3.0, 5.0, 0.3, 5.0])
    # put some float64 states within float32 rounding of an edge
    states[:40, 2] = np.repeat(peers.EDGES[2], 4)[:40] + rng.uniform(-1e-9, 1e-9, 40)
    obs = states.astype(np.float32)
    expected = np.zeros(len(obs), dtype=np.int64)
    for d in range(4):
        expected = expected * 11 + np.digitize(obs[:, d], peers.EDGES[d])
    got = np.array([k.state_index(*st, peers.EDGES) for st in states])
    np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("policy", ["balance", "random"])
def test_numba_physics_matches_gymnasium(policy):
    """200 steps from the same start with the same actions as gymnasium's CartPoleEnv.

    "balance" stays up (no termination); "random" falls over, so the termination
    flag is checked on both sides and the physics keeps being compared past it.
    """
    _require("numba")
    _require("gymnasium")
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv

    k = peers.numba_kernels()
    rng = np.random.default_rng(3)
    env = CartPoleEnv()
    env.reset(seed=3)
    ours = tuple(float(v) for v in env.state)
    max_err = 0.0
    terminations = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium warns when stepped past termination
        for _ in range(200):
            x, x_dot, theta, theta_dot = ours
            if policy == "balance":  # a balancing controller with random flips
                a = int(theta + 0.3 * theta_dot > 0)
                if rng.random() < 0.2:
                    a = 1 - a
            else:
                a = int(rng.integers(2))
            _, _, term_ref, _, _ = env.step(a)
            *ours, term = k.cartpole_step(x, x_dot, theta, theta_dot, a)
            ours = tuple(ours)
            assert term == term_ref
            terminations += term
            max_err = max(max_err, float(np.max(np.abs(np.array(ours) - env.state))))
    assert max_err <= 1e-9  # in practice 0.0: same expressions, same libm
    assert (terminations > 0) == (policy == "random")


def _numpy_reference(steps, seed, eps_decay):
    """The per-agent algorithm in numpy/gymnasium, with numba's RNG stream.

    Gymnasium's CartPoleEnv physics, np.digitize on its float32 observation, the
    500-step TimeLimit, and a float32 Q-update as the paper loop writes it; random
    draws from RandomState(seed) in the order the numba kernel makes them.
    """
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv

    rs = np.random.RandomState(seed)
    env = CartPoleEnv()
    env.reset(seed=0)
    q = np.zeros((peers.N_STATES, 2), dtype=np.float32)

    def reset():
        env.state = np.array([rs.uniform(-0.05, 0.05) for _ in range(4)])
        env.steps_beyond_terminated = None
        return peers._discretize(np.array(env.state, dtype=np.float32))

    s = reset()
    episodes, ep_len, ep_ret, ret_sum, eps = 0, 0, 0.0, 0.0, 1.0
    for _ in range(steps):
        a = int(rs.random_sample() < 0.5) if rs.random_sample() < eps else int(np.argmax(q[s]))
        obs, r, terminated, _, _ = env.step(a)
        ep_len += 1
        truncated = ep_len >= peers.MAX_EPISODE_STEPS
        s2 = peers._discretize(obs)
        q[s, a] += peers.ALPHA * (r + peers.GAMMA * np.max(q[s2]) * (1 - terminated) - q[s, a])
        ep_ret += r
        if terminated or truncated:
            episodes += 1
            ret_sum += ep_ret
            ep_len, ep_ret = 0, 0.0
            eps = max(0.0, 1.0 - eps_decay * episodes)
            s = reset()
        else:
            s = s2
    return q, episodes, ret_sum


# 0.02: fully greedy after 50 episodes, exercising argmax and its tie rule
@pytest.mark.parametrize("eps_decay", [peers.EPS_DECAY, 0.02])
def test_numba_learning_matches_numpy_reference(eps_decay):
    _require("numba")
    _require("gymnasium")
    k = peers.numba_kernels()
    steps, seed = 4000, 11
    q_ref, ep_ref, ret_ref = _numpy_reference(steps, seed, eps_decay)
    q = np.zeros_like(q_ref)
    episodes, ret_sum = k.run_agent(q, steps, seed, peers.EDGES, eps_decay)
    assert episodes == ep_ref > 0
    assert ret_sum == ret_ref
    np.testing.assert_array_equal(q, q_ref)  # bitwise: same float32 arithmetic
    assert np.count_nonzero(q) > 50
    assert eps_decay < 0.01 or episodes > 60


def test_mean_return_nan_without_episodes():
    res = peers._result(10, 1.0, 0.0, 0, 0.0)
    assert math.isnan(res["mean_return"])


def test_available_reports_missing_packages():
    code = (
        "import sys; sys.modules['numba'] = None; sys.modules['gymnasium'] = None; "
        "import experiments.peers as p; a = p.available(); "
        "assert all(isinstance(v, str) and v for v in a.values()), a"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_import_problem_tells_missing_from_broken(tmp_path, monkeypatch):
    (tmp_path / "peer_needs_missing_dep").mkdir()
    (tmp_path / "peer_needs_missing_dep" / "__init__.py").write_text("import peer_dep_not_there\n")
    (tmp_path / "peer_raises.py").write_text("raise RuntimeError('boom')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert peers.import_problem("math") is None
    assert peers.import_problem("peer_not_there") == f"peer_not_there {peers.NOT_INSTALLED}"
    assert peers.import_problem("peer_not_there.sub") == f"peer_not_there.sub {peers.NOT_INSTALLED}"
    broken = peers.import_problem("peer_needs_missing_dep")
    assert broken.startswith("peer_needs_missing_dep import failed: ModuleNotFoundError"), broken
    assert "peer_dep_not_there" in broken
    assert peers.import_problem("peer_raises") == "peer_raises import failed: RuntimeError: boom"
