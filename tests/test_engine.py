"""The fast engine equals the reference trainer bit for bit: its scalar layout,
its episode-end branch and its XLA:CPU compilation change speed, not results."""

import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cartq_jax as cq
from cartq_jax import discretize, schedules, trainer
from cartq_jax.engine import step, xla_cpu
from tests.test_train import COARSE, LOG, SOLVER

ROOT = Path(__file__).resolve().parents[1]


def _mixed_batch():
    """Every kind of per-agent difference the step handles, in one batch."""
    expo = {"schedule": "exponential", "start": 1.0, "end": 0.05, "rate": 0.9}
    return [
        cq.make_hparams(max_episodes=40),
        cq.make_hparams(**SOLVER, max_episodes=60),
        cq.make_hparams(bins=(3, 1, 8, 5), alpha=0.5, epsilon=0.2, total_steps=900, max_episodes=25),
        cq.make_hparams(
            **COARSE,
            epsilon=expo,
            alpha={"schedule": "linear", "start": 0.5, "end": 0.05, "step": 0.01},
            env=cq.EnvParams(masspole=0.3, length=0.8, semi_implicit=True, sutton_barto_reward=True),
            q_init=1.0,
            max_episodes=30,
        ),
        cq.make_hparams(**COARSE, gamma=1.0, threshold=15.0, stop_on_threshold=True, max_episodes=200),
    ]


def _keys(seeds):
    return jax.vmap(lambda s: jax.random.fold_in(jax.random.key(2024), s))(np.asarray(seeds))


def _leaves(state) -> list[np.ndarray]:
    return [
        np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x)
        for x in jax.tree.leaves(state)
    ]


def _assert_identical(a, b):
    for path, x, y in zip(
        [jax.tree_util.keystr(p) for p, _ in jax.tree.leaves_with_path(a)], _leaves(a), _leaves(b), strict=True
    ):
        np.testing.assert_array_equal(x, y, err_msg=path)


def test_engine_batch_equals_the_reference_trainer_bit_for_bit():
    # run_batch: scalar layout, episode-end work only on steps where some agent
    # of the batch ends an episode. trainer.train: stacked arrays, every step
    # does everything. Every leaf must agree, vmapped and alone.
    hp = cq.stack(_mixed_batch())
    shapes = cq.Shapes.for_batch(hp, window=10)
    seeds, steps = [7, 8, 9, 10, 11], 1500
    batched = cq.run_batch(cq.init_batch(_keys(seeds), hp, shapes), hp, shapes, steps)
    reference = jax.jit(jax.vmap(trainer.train, in_axes=(0, 0, None, None)), static_argnums=(2, 3))(
        _keys(seeds), hp, shapes, steps
    )
    alone = jax.jit(trainer.train, static_argnums=(2, 3))(
        _keys(seeds)[2], jax.tree.map(lambda x: x[2], hp), shapes, steps
    )
    episodes = np.asarray(batched.episode)
    assert episodes.min() >= 10  # many episode ends, at different steps
    assert int(np.asarray(batched.episodes_to_threshold)[4]) > 0  # the stopping agent stopped
    _assert_identical(batched, reference)
    _assert_identical(jax.tree.map(lambda x: x[2], batched), alone)


def test_train_batch_fast_path_equals_the_reference_to_the_end():
    hp = cq.stack(_mixed_batch()[:4])
    shapes = cq.Shapes.for_batch(hp)
    fast = cq.train_batch(_keys([0, 1, 2, 3]), hp, chunk_steps=3000)
    steps = int(np.asarray(fast.step).max())
    reference = jax.jit(jax.vmap(trainer.train, in_axes=(0, 0, None, None)), static_argnums=(2, 3))(
        _keys([0, 1, 2, 3]), hp, shapes, steps + 10
    )
    assert not np.any(np.asarray(cq.engine.active_batch(fast, hp)))  # every agent ran to its budget
    _assert_identical(fast, reference)


def test_scalar_layout_equals_the_stacked_reference():
    # The engine's discretizer and schedules take every edge and parameter as
    # its own scalar; values must be the reference's.
    hp = cq.make_hparams(bins=(11, 1, 6, 12), max_episodes=1)
    shapes = cq.Shapes(num_states=11 * 6 * 12, max_edges=15, max_episodes=1)
    disc = trainer.discretizer(hp, shapes)
    obs = np.random.default_rng(0).normal(0.0, 2.0, size=(2000, 4)).astype(np.float32)
    obs[:50, 0] = np.asarray(disc.edges)[0, :10].repeat(5)  # exactly on edges too

    @jax.jit
    def rows(o):
        return discretize.state_index(disc, o), step.ScalarDiscretizer.of(disc).row(tuple(o))

    ref, loose = (np.asarray(x) for x in jax.vmap(rows)(jnp.asarray(obs)))
    np.testing.assert_array_equal(loose, ref)
    assert len(np.unique(ref)) > 100

    batch = cq.stack(
        [
            cq.make_hparams(alpha=s, max_episodes=1).alpha
            for s in (0.3, LOG, {"schedule": "linear", "start": 1.0, "end": 0.1, "step": 0.01})
        ]
        + [schedules.exponential(1.0, 0.0, 0.5)]
    )
    k = jnp.arange(0, 5000, 7)
    ref = jax.vmap(lambda s: jax.vmap(lambda e: schedules.value(s, e))(k))(batch)
    loose = jax.vmap(lambda s: jax.vmap(lambda e: step.ScalarSchedule.of(s).value(e))(k))(batch)
    np.testing.assert_array_equal(np.asarray(loose), np.asarray(ref))


# A mixed batch in a fresh process: the chunk compiled with the engine's
# compiler options (one native loop) must equal XLA's default compilation, and
# a process that never calls cartq_jax.configure() must give the same numbers
# too, on the slower path, with one warning.
SCRIPT = """
import os, sys
import jax
environ, settings = dict(os.environ), dict(jax.config.values)
import cartq_jax as cq
assert dict(os.environ) == environ and dict(jax.config.values) == settings  # the import changed nothing
print("configured", cq.configure() if sys.argv[2] == "configure" else None)
import numpy as np
from cartq_jax.engine import batches, xla_cpu
"""


BODY = """
log = {"schedule": "log", "minimum": 0.1, "divisor": 25}
expo = {"schedule": "exponential", "start": 1.0, "end": 0.05, "rate": 0.99}
kinds = [((11, 11, 11, 11), 0.1, None, 0.99, False), ((1, 1, 6, 12), log, log, 1.0, True),
         ((3, 3, 6, 6), expo, expo, 0.9, True), ((6, 6, 6, 6), 0.2, 0.3, 0.95, False)]
hp = cq.stack([cq.make_hparams(bins=b, alpha=a, epsilon=e, gamma=g, bootstrap_terminal=t, max_episodes=300)
               for b, a, e, g, t in kinds * 6])
shapes = cq.Shapes.for_batch(hp)
arrays = {}
for name, options in [("default", {}), ("engine", xla_cpu.chunk_compiler_options(24, "cpu"))]:
    state = cq.init_batch(jax.random.split(jax.random.key(0), 24), hp, shapes)  # fresh keys: no reuse
    compiled = cq.run_batch.lower(state, hp, shapes=shapes, num_steps=6000).compile(compiler_options=options)
    print(name, "small_call" in compiled.as_text())
    arrays[name] = batches.state_to_arrays(compiled(state, hp))
assert all(np.array_equal(arrays["default"][k], arrays["engine"][k], equal_nan=True) for k in arrays["default"])
np.savez(sys.argv[1], **arrays["engine"])
print("episodes", int(arrays["default"]["episode"].sum()))
cq.train_batch(jax.random.split(jax.random.key(1), 24), hp, shapes=shapes)  # the engine's path: warns if slow
"""


def test_engine_compilation_gives_identical_results(tmp_path):
    runs = {}
    for name in ("configure", "skip"):
        env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"} | {"PYTHONPATH": str(ROOT)}
        out = tmp_path / f"{name}.npz"
        result = subprocess.run(
            [sys.executable, "-c", SCRIPT + BODY, str(out), name],
            cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert result.returncode == 0, result.stderr[-3000:]
        runs[name] = (result.stdout, result.stderr, dict(np.load(out)))
    fast_out, fast_err, fast = runs["configure"]
    slow_out, slow_err, slow = runs["skip"]
    # configure() set the small-loop flag: the engine's chunk is one native loop.
    assert "configured True" in fast_out and "default False" in fast_out and "engine True" in fast_out
    assert "configured None" in slow_out  # without it: XLA's own loop threshold, the same numbers
    assert "configure()" not in fast_err
    assert slow_err.count("cartq_jax.configure() was not called before JAX started") == 1  # once, however many
    assert int(fast_out.split("episodes")[1]) > 24 * 50
    for k in fast:
        np.testing.assert_array_equal(fast[k], slow[k], err_msg=k)


def test_flags_keep_the_users_own_and_options_apply_only_to_small_cpu_chunks():
    assert xla_cpu.with_small_loops("") == xla_cpu.SMALL_LOOP_FLAG
    assert xla_cpu.with_small_loops("--xla_cpu_max_isa=AVX") == f"--xla_cpu_max_isa=AVX {xla_cpu.SMALL_LOOP_FLAG}"
    mine = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1024"
    assert xla_cpu.with_small_loops(mine) == mine
    options = xla_cpu.chunk_compiler_options(xla_cpu.MAX_SMALL_LOOP_AGENTS, "cpu")
    assert options["xla_cpu_use_fusion_emitters"] is False
    assert set(options) <= {"xla_cpu_use_fusion_emitters", "xla_cpu_prefer_vector_width"}
    assert xla_cpu.chunk_compiler_options(xla_cpu.MAX_SMALL_LOOP_AGENTS + 1, "cpu") == {}
    assert xla_cpu.chunk_compiler_options(4, "gpu") == {}


@pytest.mark.parametrize(
    "cpuinfo, expected", [("flags : fpu avx2 avx512f avx512dq\n", True), ("flags : avx2\n", False)]
)
def test_avx512_probe_reads_cpu_flags(tmp_path, monkeypatch, cpuinfo, expected):
    fake = tmp_path / "cpuinfo"
    fake.write_text(cpuinfo)
    real_open = open
    monkeypatch.setattr(
        "builtins.open", lambda path, *a, **k: real_open(fake if path == "/proc/cpuinfo" else path, *a, **k)
    )
    xla_cpu.host_has_avx512.cache_clear()
    try:
        assert xla_cpu.host_has_avx512() is expected
        wide = xla_cpu.chunk_compiler_options(8, "cpu").get("xla_cpu_prefer_vector_width")
        assert wide == (512 if expected else None)
    finally:
        xla_cpu.host_has_avx512.cache_clear()


@pytest.mark.parametrize("agents", [1, 2, 3])
def test_small_batches_equal_the_reference(agents):
    # XLA:CPU's native-loop chunk gave the second of exactly two agents other
    # numbers; train_batch pads small batches so that no such chunk is compiled.
    base = dict(**SOLVER, max_episodes=400)
    hp = cq.stack([cq.make_hparams(**base, threshold=100.0, stop_on_threshold=s) for s in [True, False, True][:agents]])
    shapes = cq.Shapes.for_batch(hp, window=20)
    fast = cq.train_batch(_keys([9] * agents), hp, chunk_steps=2000, shapes=shapes)
    steps = int(np.asarray(fast.step).max())
    reference = jax.jit(jax.vmap(trainer.train, in_axes=(0, 0, None, None)), static_argnums=(2, 3))(
        _keys([9] * agents), hp, shapes, steps + 10
    )
    _assert_identical(fast, reference)
