"""The fast greedy evaluation (``cartq_jax.engine.greedy``) equals the
reference (``cartq_jax.evaluation.evaluate_batch``) bit for bit, whatever
its lane count, compiled as the streaming engine compiles it."""

from __future__ import annotations

import functools
import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import cartq_jax as cq
from cartq_jax import env, trainer
from cartq_jax.engine import greedy, xla_cpu
from cartq_jax.evaluation import evaluate_batch
from cartq_jax.hparams import take
from tests._cli import assert_one_error_line

EPISODES = 12
ROOT = Path(__file__).resolve().parents[1]

COARSE = {"bins": (1, 1, 6, 12), "bounds": ((-4.8, 4.8), (-0.5, 0.5), (-0.418879, 0.418879), (-0.872665, 0.872665))}


def _controller_table(hp, shapes, rng) -> np.ndarray:
    """A (tilings * num_states, 2) table whose greedy policy is a linear
    balancing controller on each bin's centre, with a random fifth of the
    rows flipped: episodes from a few steps to the 500-step cap. Rows of
    tilings past the first hold 0, so the tilings' sum is the first's."""
    disc = trainer.discretizers(hp, shapes)[0]
    edges, strides = np.asarray(disc.edges), np.asarray(disc.strides)
    rows = np.arange(shapes.num_states)
    centres = []
    for d in range(edges.shape[0]):
        e = edges[d][~np.isnan(edges[d])]
        index = (rows // strides[d]) % (len(e) + 1)
        points = np.concatenate([[e[0] - 0.05], (e[1:] + e[:-1]) / 2, [e[-1] + 0.05]]) if len(e) else np.zeros(1)
        centres.append(points[np.minimum(index, len(points) - 1)])
    push = centres[0] * 0.01 + centres[1] * 0.1 + centres[2] + centres[3] * 0.5  # > 0: push right
    push = np.where(rng.random(push.shape) < 0.2, -push, push)
    table = np.zeros((shapes.tilings * shapes.num_states, 2), np.float32)
    table[: shapes.num_states, 1] = push
    table[: shapes.num_states, 0] = -push
    return table


@functools.cache
def _trained():
    """Six agents: the paper's 11^4 bins (two step sizes), coarse bins, and 3 and
    2 tilings of them, Double Q among them."""
    hp = cq.stack(
        [
            cq.make_hparams(),
            cq.make_hparams(alpha=0.2),
            cq.make_hparams(**COARSE),
            cq.make_hparams(algorithm="double_q", **COARSE),
            cq.make_hparams(tilings=3, **COARSE),
            cq.make_hparams(tilings=2, algorithm="double_q", **COARSE),
        ]
    )
    shapes = cq.Shapes.for_batch(hp)
    rng = np.random.default_rng(0)
    tables = np.stack([_controller_table(take(hp, i), shapes, rng) for i in range(6)])
    return hp, shapes, tables, jax.random.split(jax.random.key(4), 6)


@functools.cache
def _reference():
    hp, shapes, tables, keys = _trained()
    # The rules are bound as constants, as the streaming engine binds them
    # (passed as arguments they are traced values, which compile to other roundings).
    rules = env.EnvParams()
    reference = jax.jit(functools.partial(evaluate_batch, shapes=shapes, num_episodes=EPISODES, env_params=rules))
    return jax.device_get(reference(keys, tables, hp))


def _lanes(lanes: int, count=None):
    hp, shapes, tables, keys = _trained()
    fn = functools.partial(
        greedy.evaluate_lanes, shapes=shapes, num_episodes=EPISODES, env_params=env.EnvParams(), lanes=lanes
    )
    extra = {} if count is None else {"count": np.int32(count)}
    compiled = jax.jit(fn).lower(keys, tables, hp, **extra)
    compiled = compiled.compile(compiler_options=xla_cpu.chunk_compiler_options(lanes, "cpu"))
    return jax.device_get(compiled(keys, tables, hp, **extra))


def test_the_tables_play_episodes_of_many_lengths():
    _, lengths = _reference()
    assert lengths.min() < 100 and lengths.max() == 500  # the comparison covers short, long and capped episodes


@pytest.mark.parametrize("lanes", [2, 3, 80])
def test_every_lane_count_gives_the_reference_returns(lanes):
    returns, lengths = _lanes(lanes)
    want_returns, want_lengths = _reference()
    np.testing.assert_array_equal(returns, want_returns)
    np.testing.assert_array_equal(lengths, want_lengths)


def test_count_plays_only_the_first_agents():
    returns, lengths = _lanes(16, count=1)  # 12 pairs: 4 of the 16 lanes never play
    want_returns, want_lengths = _reference()
    np.testing.assert_array_equal(returns[:1], want_returns[:1])
    np.testing.assert_array_equal(lengths[:1], want_lengths[:1])
    assert not returns[1:].any() and not lengths[1:].any()


def test_the_engine_evaluates_alike_on_several_devices():
    """The streaming engine's evaluation in a process of 2 CPU devices (each
    playing its share of the group) gives the reference's returns. Played as
    one program partitioned over the devices, XLA folded the constant rules
    into the physics otherwise, and some 100-episode means moved by 0.01."""
    done = subprocess.run(
        [sys.executable, "-m", "tests._greedy_devices", "2", "100"],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    got = json.loads(done.stdout)
    assert got["lengths"][0] < 100 and got["lengths"][1] == 500  # short, long and capped episodes
    assert got["engine"] == got["reference"]


@pytest.mark.parametrize(
    ("args", "expected"),
    [(("--agents", "0"), "--agents must be 1 to 64, got 0"), (("--lanes", "1"), "--lanes must be >= 2, got 1")],
)
def test_the_evaluation_study_refuses_bad_input_in_one_line(args, expected):
    assert_one_error_line("experiments.evaluation", args, expected)
