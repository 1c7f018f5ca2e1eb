"""``python -m experiments.benchmark``: throughput of tabular Q-learning on CartPole,
cartq_jax against the reference contenders, in one run on one machine.

Every contender runs the same workload: ``N`` independent agents of the seed
paper's tabular Q-learning on CartPole-v1 (11 bins per observation dimension
with the paper's bounds, α = 0.1, γ = 0.99, ε linear from 1 down by 1e-5 per
episode, a full Q-update every step, episodes truncated at 500 steps), ``T``
environment steps each. Reported per contender and ``N``: agent-steps per
second (best of ``--repeats`` timed runs), the ratio to cartq_jax at the same
``N`` (measured in the same run), compile time and peak resident memory.

Contenders (:data:`CONTENDERS`):

* ``cartq_jax``: as ``python -m experiments.sweep`` runs it on a CPU host:
  one process per core, each pinned to its core with one CPU device, the
  agents split between them and each process's share trained in batches of at
  most :data:`experiments.xla_cpu.MAX_BATCH_AGENTS`, one after another
  (:func:`run_per_core`); the concurrent processes' rates are summed.
* ``cartq_jax-1device``: plain :func:`cartq_jax.run_batch` (``jax.jit``, state
  donated) on one device in one unpinned process.
* ``gymnax``: gymnax's ``CartPole-v1`` stepped by the same agent functions
  (``cartq_jax.agent``, ``cartq_jax.discretize``, ``cartq_jax.schedules``) in
  a lean step-major ``lax.scan`` of a vmapped step (no per-episode records or
  budgets), sharded over all local devices like cartq_jax.
* ``paper-loop``, ``gymnasium-vector``, ``numba``, ``numba-parallel``: from
  :mod:`experiments.peers`. The paper loop runs only up to
  ``--paper-loop-max-agents`` agents; above that it is reported as skipped
  with an estimate of how long it would take.

Each contender (and, by default, each ``N``) runs in its own Python
subprocess: the device count has to be set through ``XLA_FLAGS`` before jax is
imported, numba's compile time is then real, and the peak RSS
(``getrusage(RUSAGE_SELF).ru_maxrss`` in the child) belongs to that contender
alone (it includes the interpreter and its imports; ``import_rss_mb`` in the
JSON is the part before any work).

``T`` is chosen per contender and ``N`` so that one timed run takes about
``--seconds``: from a short pilot run, then, if the first timed run is more
than 2x off the target, once or twice more from that run (fixed per-call
costs make short pilots misjudge). The jax contenders compile the pilot and
the timed program separately; ``compile_s`` is the timed program's
``.lower(...).compile()``. Every timed run starts from freshly initialised
agents. cartq_jax's ``max_episodes`` (the capacity of its per-episode
records) is set per ``N``, not per ``T``: by default as many episodes as
:data:`RECORDS_BUDGET_BYTES` of records hold, and at least 20000
(``--max-episodes`` fixes it). Its ``T`` is capped so that no agent can use up
that budget (agents that did would freeze and their steps would not count).

gymnax 1.0's ``env.step`` returns ``terminated`` and ``truncated`` (the
500-step limit) and ``info["final_observation"]``, so the gymnax contender
bootstraps through truncation like every other contender; with an older
gymnax that returns ``done`` only, ``done`` is used as ``terminated`` (the time
limit then cuts the bootstrap too).

A contender whose package is missing is reported as ``skipped: <reason>``,
not failed. ``--json FILE`` writes every result and the machine's description
atomically. ``--quick`` is a smoke run of a few tens of seconds. No timing is
asserted anywhere: the figures are whatever the machine gave.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import datetime
import importlib.metadata
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from experiments import io, xla_cpu

CONTENDERS = (
    "cartq_jax",
    "cartq_jax-1device",
    "gymnax",
    "paper-loop",
    "gymnasium-vector",
    "numba",
    "numba-parallel",
)
"""Every contender, in the order they run and are listed."""

JAX_CONTENDERS = ("cartq_jax", "cartq_jax-1device", "gymnax")
PEER_CONTENDERS = ("paper-loop", "gymnasium-vector", "numba", "numba-parallel")
SLOW_CONTENDERS = ("paper-loop", "gymnasium-vector")
REFERENCE = "cartq_jax"

DEFAULT_AGENTS = (1, 16, 256, 1024, 4096)
QUICK_AGENTS = (1, 16)
QUICK_STEPS = 200
DEFAULT_SECONDS = 1.5
DEFAULT_REPEATS = 3
PAPER_LOOP_MAX_AGENTS = 16
DEFAULT_MAX_EPISODES = 20_000
"""cartq_jax's smallest default ``max_episodes``: it sizes the per-episode
records (8 bytes per episode per agent) and caps T (see
:func:`steps_within_episodes`)."""
RECORDS_BUDGET_BYTES = 32 << 20
"""Per-episode records a cartq_jax process may hold by default: with few
agents, room for a ``T`` that lasts ``--seconds`` (at 20000 episodes, 16
agents' T was capped to a run of about 50 ms, which the machine's noise
swamps)."""
MAX_CORRECTIONS = 2
"""Rebuilds (jax) or reruns (peers) at a corrected T when the first timed run is
more than :data:`CORRECT_FACTOR` times off the target (the pilot misjudged)."""
CORRECT_FACTOR = 2.0

MIN_STEPS = 200
"""Fewest steps per agent of a timed run (a few episodes at least)."""
MAX_STEPS = 20_000_000
"""Most steps per agent of a timed run (fast contenders, one agent)."""
SLOW_MAX_STEPS = 20_000
"""Most steps per agent for the paper loop and gymnasium-vector."""
PILOT_AGENT_STEPS = 1 << 15
"""Agent-steps of the pilot run that estimates a contender's rate."""
PILOT_MIN_STEPS = 16
PILOT_MAX_STEPS_SLOW = 500
PILOT_SECONDS = 0.25
"""A pilot runs until it has lasted this long (at most ``--seconds / 4``)."""
PILOT_MAX_CALLS = 64

SEED = 0
RESULT_MARKER = "BENCHMARK_RESULT "
REPO_ROOT = Path(__file__).resolve().parent.parent


# --------------------------------------------------------------------------
# Pure helpers
# --------------------------------------------------------------------------


def round_significant(x: float, digits: int = 2) -> int:
    """``x`` rounded to ``digits`` significant digits, as an int (0 for x < 0.5)."""
    if not math.isfinite(x) or x < 0.5:
        return 0
    scale = 10 ** max(0, math.floor(math.log10(x)) + 1 - digits)
    return int(round(x / scale) * scale)


def choose_steps(
    rate: float,
    agents: int,
    seconds: float,
    *,
    min_steps: int = MIN_STEPS,
    max_steps: int = MAX_STEPS,
) -> int:
    """Steps per agent so that ``agents`` agents at ``rate`` agent-steps/s take about
    ``seconds``: ``seconds * rate / agents`` to two significant digits, clipped to
    ``[min_steps, max_steps]`` (``min_steps`` if the rate is unknown)."""
    if agents < 1:
        raise ValueError(f"agents must be >= 1, got {agents}")
    if min_steps > max_steps:
        raise ValueError(f"min_steps {min_steps} > max_steps {max_steps}")
    if not (math.isfinite(rate) and rate > 0) or not (math.isfinite(seconds) and seconds > 0):
        return min_steps
    return int(min(max(round_significant(seconds * rate / agents), min_steps), max_steps))


def pilot_steps(contender: str, agents: int) -> int:
    """Steps per agent of the pilot run that estimates ``contender``'s rate."""
    steps = max(PILOT_MIN_STEPS, PILOT_AGENT_STEPS // agents)
    if contender in SLOW_CONTENDERS:
        steps = min(steps, PILOT_MAX_STEPS_SLOW)
    return steps


def pilot_seconds(seconds: float) -> float:
    """How long a pilot must run before its rate is trusted, s."""
    return min(PILOT_SECONDS, seconds / 4)


def next_pilot_steps(steps: int, elapsed: float, min_seconds: float, max_steps: int) -> int | None:
    """The next, longer pilot's steps per agent, or None once a pilot of ``steps``
    steps that ran ``elapsed`` s is long enough (or ``max_steps`` is reached).
    Grows by the factor still missing, at least 2x and at most 16x."""
    if elapsed >= min_seconds or steps >= max_steps:
        return None
    factor = min(16.0, max(2.0, 1.5 * min_seconds / elapsed if elapsed > 0 else 16.0))
    return int(min(max_steps, math.ceil(steps * factor)))


def corrected_steps(steps: int, elapsed: float, seconds: float, min_steps: int, max_steps: int) -> int | None:
    """A better ``steps`` when a run of ``steps`` steps took ``elapsed`` s, far
    (over :data:`CORRECT_FACTOR` x) from the ``seconds`` target; None if it was
    close enough or the correction is blocked by the step limits."""
    if not elapsed > 0 or seconds / CORRECT_FACTOR <= elapsed <= seconds * CORRECT_FACTOR:
        return None
    better = choose_steps(steps / elapsed, 1, seconds, min_steps=min_steps, max_steps=max_steps)
    return None if better == steps else better


def records_capacity(agents: int, max_episodes: int | None = None) -> int:
    """cartq_jax's ``max_episodes`` for ``agents`` agents in one process:
    ``max_episodes`` if given, else as many as :data:`RECORDS_BUDGET_BYTES`
    hold (8 bytes per episode per agent), at least :data:`DEFAULT_MAX_EPISODES`
    and no more than :data:`MAX_STEPS` steps need."""
    if max_episodes is not None:
        return max_episodes
    fit = RECORDS_BUDGET_BYTES // (8 * max(agents, 1))
    return int(max(DEFAULT_MAX_EPISODES, min(fit, MAX_STEPS // 6 + 32)))


def step_limits(contender: str, max_episodes: int = DEFAULT_MAX_EPISODES) -> tuple[int, int]:
    """``(min_steps, max_steps)`` per agent of a timed run of ``contender``; for
    cartq_jax, few enough steps that ``max_episodes`` episodes cannot run out."""
    if contender in SLOW_CONTENDERS:
        return MIN_STEPS, SLOW_MAX_STEPS
    if contender in ("cartq_jax", "cartq_jax-1device"):
        return MIN_STEPS, max(MIN_STEPS, min(MAX_STEPS, steps_within_episodes(max_episodes)))
    return MIN_STEPS, MAX_STEPS


def estimate_seconds(agents: int, steps: int, rate: float) -> float:
    """Seconds to run ``agents * steps`` agent-steps at ``rate`` agent-steps/s."""
    return agents * steps / rate if rate > 0 else math.inf


def steps_within_episodes(max_episodes: int) -> int:
    """Steps per agent that cannot exhaust a budget of ``max_episodes`` episodes:
    a CartPole episode lasts at least ~8 steps from the standard start, so
    ``6 * max_episodes`` less a margin."""
    return max(0, 6 * (max_episodes - 32))


def ratio(rate: float | None, reference: float | None) -> float | None:
    """``rate / reference``, None where either is missing or not positive."""
    if rate is None or reference is None or not reference > 0 or not math.isfinite(rate):
        return None
    return rate / reference


def add_ratios(results: list[dict]) -> None:
    """Set ``ratio_to_cartq_jax`` in place: each ok result's rate over cartq_jax's
    rate at the same ``agents`` (1.0 for cartq_jax itself, None if unmeasured)."""
    ref = {r["agents"]: r["agent_steps_per_s"] for r in results if r["contender"] == REFERENCE and r["status"] == "ok"}
    for r in results:
        if r["status"] != "ok":
            r["ratio_to_cartq_jax"] = None
        elif r["contender"] == REFERENCE:
            r["ratio_to_cartq_jax"] = 1.0
        else:
            r["ratio_to_cartq_jax"] = ratio(r["agent_steps_per_s"], ref.get(r["agents"]))


def skipped(contender: str, agents: int, steps: int | None, reason: str, **extra) -> dict:
    """A result row for a contender that did not run."""
    return {
        "contender": contender,
        "agents": agents,
        "steps": steps,
        "agent_steps_per_s": None,
        "compile_s": None,
        "peak_rss_mb": None,
        "ratio_to_cartq_jax": None,
        "status": f"skipped: {reason}",
        **extra,
    }


def failed(contender: str, agents: int, reason: str) -> dict:
    row = skipped(contender, agents, None, "")
    row["status"] = f"failed: {reason}"
    return row


def _fmt(value, spec: str, missing: str = "-") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return missing
    return format(value, spec)


def format_table(results: Sequence[dict]) -> str:
    """The results as a fixed-width text table, one row per (contender, N)."""
    headers = ("contender", "N", "T", "agent-steps/s (M)", "× vs cartq_jax", "compile s", "peak RSS MB", "status")
    rows = []
    for r in results:
        rate = r.get("agent_steps_per_s")
        rows.append(
            (
                r["contender"],
                str(r["agents"]),
                _fmt(r.get("steps"), "d"),
                _fmt(None if rate is None else rate / 1e6, ".3f"),
                _fmt(r.get("ratio_to_cartq_jax"), ".3f"),
                _fmt(r.get("compile_s"), ".2f"),
                _fmt(r.get("peak_rss_mb"), ".0f"),
                r["status"],
            )
        )
    widths = [max(len(h), *(len(row[i]) for row in rows)) if rows else len(h) for i, h in enumerate(headers)]
    right = {1, 2, 3, 4, 5, 6}

    def line(cells):
        out = [c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths, strict=True))]
        return "  ".join(out).rstrip()

    sep = "  ".join("-" * w for w in widths)
    return "\n".join([line(headers), sep, *(line(row) for row in rows)])


def format_notes(results: Sequence[dict]) -> str:
    """One line per contender: where it ran (devices / threads) and any notes."""
    lines = []
    seen = {}
    for r in results:
        if r["status"] != "ok":
            continue
        seen.setdefault(r["contender"], r)
    for name, r in seen.items():
        where = r.get("where")
        if where:
            lines.append(f"  {name}: {where}")
    notes = [f"  {r['contender']} N={r['agents']}: {r['note']}" for r in results if r.get("note")]
    return "\n".join(lines + notes)


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def _cpu_model() -> str:
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def _mem_total_gb() -> float | None:
    with contextlib.suppress(OSError, ValueError, IndexError):
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 2**20, 1)
    return None


def usable_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def machine_info() -> dict[str, Any]:
    """The machine and software the benchmark ran on (no jax import)."""
    return {
        "cpu_model": _cpu_model(),
        "cores": os.cpu_count(),
        "usable_cores": usable_cores(),
        "mem_total_gb": _mem_total_gb(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": _version("jax"),
        "jaxlib": _version("jaxlib"),
        "numpy": _version("numpy"),
        "numba": _version("numba"),
        "gymnasium": _version("gymnasium"),
        "gymnax": _version("gymnax"),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "loadavg_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }


def format_machine(machine: dict[str, Any]) -> str:
    versions = ", ".join(
        f"{k} {machine[k]}" for k in ("python", "jax", "jaxlib", "numpy", "numba", "gymnasium", "gymnax") if machine[k]
    )
    load = machine.get("loadavg_start")
    return "\n".join(
        [
            f"machine: {machine['cpu_model']}, {machine['cores']} cores ({machine['usable_cores']} usable), "
            f"{machine['mem_total_gb']} GB RAM",
            f"         {machine['platform']}",
            f"software: {versions}",
            f"date: {machine['date']}" + (f", load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}" if load else ""),
        ]
    )


def json_safe(value: Any) -> Any:
    """``value`` with non-finite floats replaced by None (strict JSON)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def child_env(contender: str, devices: int) -> dict[str, str]:
    """Environment of a contender's subprocess: the repository on the path; for
    cartq_jax the sweep's loop compilation (:mod:`experiments.xla_cpu`; gymnax
    runs with XLA's defaults, as its users run it: the raised loop threshold
    measured slower for it at 256 agents and more); for the multi-device jax
    contenders, ``devices`` CPU devices."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH", "")) if p)
    xla_flags = env.get("XLA_FLAGS", "")
    if contender in ("cartq_jax", "cartq_jax-1device"):  # the loop compiled as the sweep compiles it
        xla_flags = xla_cpu.with_small_loops(xla_flags)
    flags = [f for f in xla_flags.split() if "xla_force_host_platform_device_count" not in f]
    if contender in ("cartq_jax", "gymnax"):
        user = [f for f in env.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" in f]
        flags += user or [f"--xla_force_host_platform_device_count={devices}"]
    if flags:
        env["XLA_FLAGS"] = " ".join(flags)
    else:
        env.pop("XLA_FLAGS", None)
    return env


# --------------------------------------------------------------------------
# Child side: one contender, one or more sizes, results as JSON on stdout
# --------------------------------------------------------------------------


def _peak_rss_mb() -> float:
    # ru_maxrss is KiB on Linux, bytes on macOS.
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (2**20 if sys.platform == "darwin" else 2**10)


def _ok(contender, agents, steps, rates, seconds, compile_s, agent_steps, **extra) -> dict:
    return {
        "contender": contender,
        "agents": agents,
        "steps": int(steps),
        "agent_steps_per_s": max(rates),
        "compile_s": float(compile_s),
        "peak_rss_mb": _peak_rss_mb(),
        "ratio_to_cartq_jax": None,
        "status": "ok",
        "repeats_s": [float(s) for s in seconds],
        "agent_steps": int(agent_steps),
        **extra,
    }


def _jax_programs(contender: str, max_episodes: int | None = None, sweep_batches: bool = False):
    """``(build, where)``: ``build(agents, steps)`` returns ``(compile, init,
    count, devices)`` for one jax contender; see :func:`_run_jax`. With
    ``sweep_batches`` the agents are cut into batches as the sweep cuts them
    on a CPU (:data:`experiments.xla_cpu.MAX_BATCH_AGENTS`), trained one
    after another."""
    import functools

    import jax
    import numpy as np
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    import cartq_jax as cq
    from cartq_jax.hparams import take

    devices = jax.devices()[:1] if contender == "cartq_jax-1device" else jax.devices()
    sharded = contender != "cartq_jax-1device"
    mesh = Mesh(np.asarray(devices), ("agents",))
    sharding = NamedSharding(mesh, P("agents"))

    def put(tree):
        return jax.device_put(tree, sharding if sharded else devices[0])

    def per_device_program(fn, n_in):
        specs = (P("agents"),) * n_in
        return jax.jit(
            jax.shard_map(fn, mesh=mesh, in_specs=specs, out_specs=P("agents"), check_vma=False),
            donate_argnums=0,
        )

    if contender in ("cartq_jax", "cartq_jax-1device"):

        def build(agents: int, steps: int):
            # As experiments.runner plans: at least MIN_AGENTS_PER_DEVICE agents per device, and
            # (sweep_batches, on CPU) batches of at most MAX_BATCH_AGENTS per device.
            per_device = max(-(-agents // len(devices)), cq.trainer.MIN_AGENTS_PER_DEVICE)
            cpu = jax.default_backend() == "cpu"
            parts = -(-per_device // xla_cpu.MAX_BATCH_AGENTS) if sweep_batches and cpu else 1
            size = -(-per_device // parts) * len(devices)
            padded = size * parts
            capacity = records_capacity(agents, max_episodes)
            hp_all = cq.stack([cq.make_hparams(max_episodes=capacity)] * padded)
            # Padding agents get a one-step budget: they freeze at once (as in experiments.runner).
            hp_all.total_steps[np.arange(padded) >= agents] = 1
            shapes = cq.Shapes.for_batch(hp_all)
            keys_all = jax.random.split(jax.random.key(SEED), padded)
            rows = [np.arange(i * size, (i + 1) * size) for i in range(parts)]
            keys = [put(keys_all[r]) for r in rows]
            hps = [put(take(hp_all, r)) for r in rows]
            if sharded:
                program = per_device_program(functools.partial(cq.run_batch, shapes=shapes, num_steps=steps), 2)
                lower = program.lower
            else:  # run_batch itself: jit, state donated
                lower = functools.partial(cq.run_batch.lower, shapes=shapes, num_steps=steps)

            def init():
                return [put(cq.init_batch(k, h, shapes)) for k, h in zip(keys, hps, strict=True)]

            def compile_(states):
                options = xla_cpu.chunk_compiler_options(size // len(devices), jax.default_backend())
                compiled = lower(states[0], hps[0]).compile(compiler_options=options)
                return lambda ss: [compiled(s, h) for s, h in zip(ss, hps, strict=True)]

            def count(states):
                def leaf(name):
                    return np.concatenate([np.asarray(getattr(s, name)) for s in states])[:agents]

                steps_done, episodes, returns = leaf("step"), leaf("episode"), leaf("returns")
                n_ep = int(episodes.sum())
                ret = float(np.nansum(returns)) / n_ep if n_ep else float("nan")
                exhausted = bool((episodes >= shapes.max_episodes).any())
                return int(steps_done.sum()), n_ep, ret, exhausted

            return compile_, init, count, padded

        return build, devices

    # gymnax: its CartPole-v1 stepped by cartq_jax's agent functions.
    import gymnax
    import jax.numpy as jnp

    from cartq_jax import agent, schedules
    from cartq_jax.discretize import PAPER_BINS, PAPER_BOUNDS, make_discretizer, state_index

    env, env_params = gymnax.make("CartPole-v1")
    float_dtype = jnp.result_type(float)
    num_states = int(np.prod(PAPER_BINS))
    alpha, gamma = 0.1, 0.99
    epsilon = schedules.linear(1.0, 0.0, 1e-5)

    def build(agents: int, steps: int):
        padded = -(-agents // len(devices)) * len(devices)
        disc = make_discretizer(
            jnp.asarray(PAPER_BINS, jnp.int32), jnp.asarray(PAPER_BOUNDS, float_dtype), max(PAPER_BINS) - 1
        )

        def init_one(key, q_init):
            reset_key, stream = jax.random.split(key)
            obs, env_state = env.reset(reset_key, env_params)
            env_state = jax.tree.map(lambda x: jnp.asarray(x).astype(jnp.asarray(x).dtype), env_state)  # not weak
            return {
                "q": agent.init_q_table(num_states, q_init),
                "env": env_state,
                "row": state_index(disc, obs),
                "key": stream,
                "t": jnp.int32(0),
                "episode": jnp.int32(0),
                "ep_return": jnp.zeros((), float_dtype),
                "return_sum": jnp.zeros((), float_dtype),
            }

        def step_one(c):
            action_key, env_key = jax.random.split(jax.random.fold_in(c["key"], c["t"]))
            eps = schedules.value(epsilon, c["episode"])
            action = agent.epsilon_greedy(action_key, c["q"][c["row"]], eps)
            out = env.step(env_key, c["env"], action, env_params)
            if len(out) == 6:  # gymnax >= 1.0: terminated, truncated, info["final_observation"]
                obs, env_state, reward, terminated, truncated, info = out
                next_obs = info["final_observation"]
                done = terminated | truncated
            else:  # older gymnax: done only (time limit included), obs already reset
                obs, env_state, reward, done, info = out
                terminated, next_obs = done, obs  # the bootstrap is cut, so next_obs is unused
            next_row = state_index(disc, next_obs)
            q = agent.q_update(c["q"], c["row"], action, reward, next_row, terminated, alpha, gamma, False)
            ep_return = c["ep_return"] + reward
            return {
                "q": q,
                "env": jax.tree.map(lambda new, old: new.astype(jnp.asarray(old).dtype), env_state, c["env"]),
                "row": jnp.where(done, state_index(disc, obs), next_row),
                "key": c["key"],
                "t": c["t"] + 1,
                "episode": c["episode"] + done.astype(jnp.int32),
                "ep_return": jnp.where(done, 0.0, ep_return),
                "return_sum": c["return_sum"] + jnp.where(done, ep_return, 0.0),
            }

        def run(carry):
            batched_step = jax.vmap(step_one)

            def body(c, _):
                return batched_step(c), None

            return jax.lax.scan(body, carry, None, length=steps)[0]

        program = per_device_program(run, 1) if sharded else jax.jit(run, donate_argnums=0)
        keys = put(jax.random.split(jax.random.key(SEED), padded))
        # Per-agent (batched) q_init, as in cartq_jax.init_batch: with an unbatched
        # constant the fresh table was not updated in place by the first timed call
        # (a full copy of every table, ~60 ms at N=1024, on every repeat).
        init_batch = jax.jit(jax.vmap(init_one))

        def init():
            return put(init_batch(keys, put(jnp.zeros((padded,), float_dtype))))

        def compile_(state):
            return program.lower(state).compile()

        def count(state):
            episodes = np.asarray(state["episode"])[:agents]
            n_ep = int(episodes.sum())
            ret = float(np.asarray(state["return_sum"])[:agents].sum()) / n_ep if n_ep else float("nan")
            return int(np.asarray(state["t"])[:agents].sum()), n_ep, ret, False

        return compile_, init, count, padded

    return build, devices


def _time_calls(init, run, calls: int) -> list[float]:
    """Seconds of each of ``calls`` calls of ``run`` from a fresh ``init()`` state."""
    import jax

    times = []
    for _ in range(calls):
        state = init()
        jax.block_until_ready(state)
        t0 = time.perf_counter()
        jax.block_until_ready(run(state))
        times.append(time.perf_counter() - t0)
    return times


def _pilot_rate_jax(build, contender: str, agents: int, seconds: float, max_steps: int) -> float:
    """Agent-steps/s of a short compiled program, timed after a warm-up call."""
    t_pilot = min(pilot_steps(contender, agents), max_steps)
    compile_, init, _, _ = build(agents, t_pilot)
    run = compile_(init())
    _time_calls(init, run, 1)  # warm-up
    elapsed, calls = 0.0, 0
    while calls < 1 or (elapsed < pilot_seconds(seconds) and calls < PILOT_MAX_CALLS):
        elapsed += _time_calls(init, run, 1)[0]
        calls += 1
    return agents * t_pilot * calls / elapsed if elapsed > 0 else math.inf


def _measure_jax(build, agents: int, t: int, repeats: int, correct: float | None, limits: tuple[int, int]) -> dict:
    """Compile and time ``repeats`` runs of ``t`` steps; with ``correct`` (the
    target seconds), rebuild for a better ``t`` (at most :data:`MAX_CORRECTIONS`
    times) while the first run is far off."""
    import jax

    notes = []
    corrections = 0
    while True:
        compile_, init, count, padded = build(agents, t)
        state = init()
        t0 = time.perf_counter()
        run = compile_(state)
        compile_s = time.perf_counter() - t0
        times, rates = [], []
        for _ in range(repeats):
            # One state alive at a time (the peak RSS is the contender's, not the harness's).
            state = init() if state is None else state
            jax.block_until_ready(state)
            t0 = time.perf_counter()
            out = run(state)  # donates state
            state = None
            jax.block_until_ready(out)
            dt = time.perf_counter() - t0
            agent_steps, episodes, mean_return, exhausted = count(out)
            out = None
            times.append(dt)
            rates.append(agent_steps / dt)
            if exhausted:
                notes.append("episode budget exhausted: some steps ran frozen")
            better = None
            if correct and not times[:-1] and corrections < MAX_CORRECTIONS:
                better = corrected_steps(t, dt, correct, *limits)
            if better is not None:
                t, corrections = better, corrections + 1
                break
        else:
            break
    return {
        "t": t,
        "rates": rates,
        "times": times,
        "compile_s": compile_s,
        "agent_steps": agent_steps,
        "episodes": episodes,
        "mean_return": mean_return,
        "padded": padded,
        "notes": notes,
    }


def _run_jax(
    contender: str,
    sizes: Sequence[int],
    steps: int | None,
    seconds: float,
    repeats: int,
    max_episodes: int | None,
    sweep_batches: bool = False,
) -> list[dict]:
    build, devices = _jax_programs(contender, max_episodes, sweep_batches)
    platform_name = devices[0].platform
    where = (
        f"{len(devices)} {platform_name} device{'s' if len(devices) > 1 else ''}"
        + (" (shard_map over agents)" if contender != "cartq_jax-1device" else "")
        + (", gymnax CartPole-v1 env with cartq_jax's agent functions" if contender == "gymnax" else "")
    )
    results = []
    for agents in sizes:
        capacity = records_capacity(agents, max_episodes)
        limits = step_limits(contender, capacity)
        if steps is None:
            rate = _pilot_rate_jax(build, contender, agents, seconds, limits[1])
            t = choose_steps(rate, agents, seconds, min_steps=limits[0], max_steps=limits[1])
        else:
            t = steps
        m = _measure_jax(build, agents, t, repeats, seconds if steps is None else None, limits)
        notes = m["notes"]
        if steps is None and m["t"] >= limits[1]:
            why = f" by max_episodes {capacity}" if contender != "gymnax" else ""
            notes.append(f"T capped at {limits[1]}{why}")
        if m["padded"] != agents:
            notes.append(f"padded to {m['padded']} agents over {len(devices)} devices; {agents} counted")
        results.append(
            _ok(
                contender,
                agents,
                m["t"],
                m["rates"],
                m["times"],
                m["compile_s"],
                m["agent_steps"],
                episodes=m["episodes"],
                mean_return=m["mean_return"],
                devices=len(devices),
                where=where,
                note="; ".join(dict.fromkeys(notes)) or None,
                **({} if contender == "gymnax" else {"max_episodes": capacity}),
            )
        )
    return results


def _run_peer(contender: str, sizes: Sequence[int], steps: int | None, seconds: float, repeats: int) -> list[dict]:
    from experiments import peers

    reason = peers.available()[contender]
    if reason is not None:
        return [skipped(contender, n, steps, reason) for n in sizes]
    fn = peers.CONTENDER_FUNCS[contender]
    where = {
        "paper-loop": "1 thread, agents one after another (Python + gymnasium)",
        "gymnasium-vector": "1 thread, gymnasium CartPoleVectorEnv + NumPy Q-update",
        "numba": "1 thread, @njit",
    }.get(contender)
    if contender == "numba-parallel":
        import numba

        where = f"{numba.get_num_threads()} numba threads, prange over agents"
    results = []
    compiled_before = False
    for agents in sizes:
        first = None
        corrections = 0
        lo, hi = step_limits(contender)
        if steps is None:  # pilot: grow T until one run lasts long enough to time
            t = pilot_steps(contender, agents)
            while True:
                res = fn(agents, t, SEED)
                first = first or res
                grown = next_pilot_steps(t, res["seconds"], pilot_seconds(seconds), hi)
                if grown is None:
                    break
                t = grown
            t = choose_steps(res["agent_steps_per_s"], agents, seconds, min_steps=lo, max_steps=hi)
        else:
            t = steps
        times, rates = [], []
        res = None
        while len(times) < repeats:
            res = fn(agents, t, SEED)
            first = first or res
            better = None
            if steps is None and not times and corrections < MAX_CORRECTIONS:
                better = corrected_steps(t, res["seconds"], seconds, lo, hi)
            if better is not None:  # the pilot was off: rerun at the corrected T
                t, corrections = better, corrections + 1
                continue
            times.append(res["seconds"])
            rates.append(res["agent_steps_per_s"])
        notes = []
        if steps is None and t >= hi:
            notes.append(f"T capped at {hi}")
        if contender.startswith("numba") and compiled_before:
            notes.append("compiled earlier in this process")
        compiled_before = True
        results.append(
            _ok(
                contender,
                agents,
                t,
                rates,
                times,
                first["compile_s"],
                res["agent_steps"],
                episodes=res["episodes"],
                mean_return=res["mean_return"],
                devices=1,
                where=where,
                note="; ".join(notes) or None,
            )
        )
    return results


def child_main(spec: dict) -> list[dict]:
    """Run one contender over ``spec["sizes"]`` in this process."""
    contender = spec["contender"]
    sizes, steps, seconds, repeats = spec["sizes"], spec["steps"], spec["seconds"], spec["repeats"]
    max_episodes = spec.get("max_episodes")
    if contender in PEER_CONTENDERS:
        return _run_peer(contender, sizes, steps, seconds, repeats)
    module = "gymnax" if contender == "gymnax" else "jax"
    try:
        __import__(module)
    except Exception as exc:  # any import failure makes the contender unavailable
        return [skipped(contender, n, steps, f"{module} not importable: {type(exc).__name__}: {exc}") for n in sizes]
    return _run_jax(contender, sizes, steps, seconds, repeats, max_episodes, spec.get("sweep_batches", False))


def _child_entry() -> int:
    spec = json.loads(sys.stdin.read())
    if spec.get("core") is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {spec["core"]})
    import_rss = _peak_rss_mb()
    results = child_main(spec)
    for r in results:
        r.setdefault("import_rss_mb", import_rss)
    sys.stdout.write(RESULT_MARKER + json.dumps(json_safe(results)) + "\n")
    sys.stdout.flush()
    return 0


# --------------------------------------------------------------------------
# Parent side
# --------------------------------------------------------------------------


def run_child(
    contender: str,
    sizes: Sequence[int],
    args: argparse.Namespace,
    core: int | None = None,
    sweep_batches: bool = False,
) -> list[dict]:
    """Run ``contender`` for ``sizes`` in a fresh Python subprocess (pinned to
    CPU ``core`` if given; ``sweep_batches``: see :func:`_jax_programs`)."""
    spec = {
        "sweep_batches": sweep_batches,
        "contender": contender,
        "sizes": list(sizes),
        "steps": args.steps,
        "seconds": args.seconds,
        "repeats": args.repeats,
        "max_episodes": args.max_episodes,
        "core": core,
    }
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "experiments.benchmark", "--child"],
            input=json.dumps(spec),
            capture_output=True,
            text=True,
            cwd=REPO_ROOT,
            env=child_env(contender, args.devices),
            timeout=args.child_timeout,
            check=False,
        )
    except subprocess.TimeoutExpired:
        return [failed(contender, n, f"timed out after {args.child_timeout:g} s") for n in sizes]
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith(RESULT_MARKER):
            return json.loads(line[len(RESULT_MARKER) :])
    tail = [ln for ln in (proc.stderr or proc.stdout).strip().splitlines() if ln.strip()]
    why = tail[-1] if tail else "no output"
    return [failed(contender, n, f"exit {proc.returncode}: {why}") for n in sizes]


def run_per_core(n: int, args: argparse.Namespace) -> dict:
    """cartq_jax as ``python -m experiments.sweep`` runs it on a CPU host: one
    process per core, pinned, one device each, the agents split between them.
    The processes run at the same time; their rates add up."""
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [None]
    k = min(len(cores), n)
    shares = [n // k + (i < n % k) for i in range(k)]
    with concurrent.futures.ThreadPoolExecutor(len(shares)) as pool:
        futures = [
            pool.submit(run_child, "cartq_jax-1device", [share], args, core, True)
            for share, core in zip(shares, cores, strict=False)
        ]
        rows = [f.result()[0] for f in futures]
    bad = [r for r in rows if r["status"] != "ok"]
    if bad:
        return {**bad[0], "contender": REFERENCE, "agents": n}
    combined = dict(rows[0])
    combined.update(
        contender=REFERENCE,
        agents=n,
        agent_steps_per_s=sum(r["agent_steps_per_s"] for r in rows),
        compile_s=max(r["compile_s"] for r in rows),
        peak_rss_mb=sum(r["peak_rss_mb"] for r in rows),
        agent_steps=sum(r["agent_steps"] for r in rows),
        where=(
            f"{len(rows)} pinned process(es) x 1 cpu device, agents split {shares}, in batches of at most "
            f"{xla_cpu.MAX_BATCH_AGENTS} one after another (as experiments.sweep runs)"
        ),
        note=f"T per process: {[r['steps'] for r in rows]}; rates of concurrent processes summed",
    )
    return combined


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _describe(r: dict) -> str:
    if r["status"] != "ok":
        return r["status"]
    return f"{r['agent_steps_per_s'] / 1e6:.3f} M agent-steps/s (T={r['steps']}, compile {r['compile_s']:.2f} s)"


def paper_loop_estimate(results: list[dict], args: argparse.Namespace) -> float | None:
    """paper-loop's rate (agent-steps/s): measured in this run if it was, else
    from a short calibration run (None if it cannot run)."""
    measured = [r for r in results if r["contender"] == "paper-loop" and r["status"] == "ok"]
    if measured:
        return max(measured, key=lambda r: r["agents"])["agent_steps_per_s"]
    calib = argparse.Namespace(**{**vars(args), "steps": 1000, "repeats": 1})
    res = run_child("paper-loop", [1], calib)[0]
    return res["agent_steps_per_s"] if res["status"] == "ok" else None


def run_benchmark(args: argparse.Namespace) -> list[dict]:
    results: list[dict] = []
    sizes = sorted(set(args.agents))
    order = [c for c in CONTENDERS if c in args.contenders]
    for contender in order:
        run_sizes = sizes
        if contender == "paper-loop":
            run_sizes = [n for n in sizes if n <= args.paper_loop_max_agents]
        groups = [run_sizes] if args.isolate == "contender" and run_sizes else [[n] for n in run_sizes]
        for group in groups:
            _progress(f"running {contender} N={','.join(map(str, group))} ...")
            t0 = time.perf_counter()
            if contender == REFERENCE:
                rows = [run_per_core(n, args) for n in group]
            else:
                rows = run_child(contender, group, args)
            for r in rows:
                _progress(f"  {contender} N={r['agents']}: {_describe(r)}  [{time.perf_counter() - t0:.1f} s]")
            results.extend(rows)
        too_big = [n for n in sizes if n not in run_sizes]
        if too_big:
            rate = paper_loop_estimate(results, args)
            for n in too_big:
                ref = [r for r in results if r["contender"] == REFERENCE and r["agents"] == n and r["status"] == "ok"]
                t = ref[0]["steps"] if ref else (args.steps or MIN_STEPS)
                if rate:
                    est = estimate_seconds(n, t, rate)
                    reason = f"too slow (est. {est:.3g} s for N={n} x T={t}; runs N <= {args.paper_loop_max_agents})"
                else:
                    reason = f"too slow (runs N <= {args.paper_loop_max_agents})"
                results.append(skipped(contender, n, t, reason))
    key = {c: i for i, c in enumerate(CONTENDERS)}
    results.sort(key=lambda r: (r["agents"], key[r["contender"]]))
    add_ratios(results)
    return results


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m experiments.benchmark",
        description="Throughput of tabular Q-learning on CartPole: cartq_jax against reference contenders.",
    )
    p.add_argument(
        "--agents",
        type=int,
        nargs="+",
        default=None,
        metavar="N",
        help=f"agent counts (default: {' '.join(map(str, DEFAULT_AGENTS))})",
    )
    p.add_argument(
        "--contenders",
        nargs="+",
        choices=CONTENDERS,
        default=list(CONTENDERS),
        metavar="NAME",
        help="subset to run: " + " ".join(CONTENDERS),
    )
    p.add_argument(
        "--seconds",
        type=float,
        default=DEFAULT_SECONDS,
        help="target duration of one timed run, s (default %(default)s)",
    )
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        metavar="T",
        help="fixed steps per agent for every contender (default: chosen per contender and N from --seconds)",
    )
    p.add_argument(
        "--repeats",
        type=int,
        default=None,
        help=f"timed runs per measurement, best reported (default {DEFAULT_REPEATS}; 1 with --quick)",
    )
    p.add_argument(
        "--devices", type=int, default=None, help="CPU devices for cartq_jax and gymnax (default: one per core)"
    )
    p.add_argument(
        "--max-episodes",
        type=int,
        default=None,
        help=(
            "cartq_jax's max_episodes (per-episode record capacity); caps its T near 6x this "
            f"(default: what {RECORDS_BUDGET_BYTES >> 20} MiB of records per process hold, "
            f"at least {DEFAULT_MAX_EPISODES})"
        ),
    )
    p.add_argument(
        "--paper-loop-max-agents",
        type=int,
        default=PAPER_LOOP_MAX_AGENTS,
        help="largest N the paper loop runs (default %(default)s)",
    )
    p.add_argument(
        "--isolate",
        choices=("size", "contender"),
        default=None,
        help="one subprocess per (contender, N) ('size', default) or per contender ('contender', default with --quick)",
    )
    p.add_argument(
        "--child-timeout",
        type=float,
        default=900.0,
        help="seconds before a contender's subprocess is stopped (default %(default)s)",
    )
    p.add_argument(
        "--quick", action="store_true", help=f"smoke run: N in {list(QUICK_AGENTS)}, T={QUICK_STEPS}, 1 repeat"
    )
    p.add_argument(
        "--json", type=Path, default=None, metavar="FILE", help="also write the results as JSON (atomically)"
    )
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        return args
    if args.quick:
        args.agents = args.agents or list(QUICK_AGENTS)
        args.steps = args.steps or QUICK_STEPS
        args.repeats = args.repeats or 1
        args.isolate = args.isolate or "contender"
    args.agents = args.agents or list(DEFAULT_AGENTS)
    args.repeats = args.repeats or DEFAULT_REPEATS
    args.isolate = args.isolate or "size"
    args.devices = args.devices or os.cpu_count() or 1
    errors = []
    if min(args.agents) < 1:
        errors.append("--agents must be >= 1")
    if args.steps is not None and args.steps < 1:
        errors.append("--steps must be >= 1")
    if args.repeats < 1:
        errors.append("--repeats must be >= 1")
    if not args.seconds > 0:
        errors.append("--seconds must be > 0")
    if args.devices < 1:
        errors.append("--devices must be >= 1")
    if args.max_episodes is not None and args.max_episodes < 1:
        errors.append("--max-episodes must be >= 1")
    if errors:
        p.error("; ".join(errors))
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.child:
        return _child_entry()
    machine = machine_info()
    print(format_machine(machine), flush=True)
    print(
        f"workload: tabular Q-learning on CartPole-v1, 11^4 bins, alpha 0.1, gamma 0.99, eps 1 - 1e-5/episode; "
        f"N in {sorted(set(args.agents))}; best of {args.repeats}; "
        + (f"T = {args.steps}" if args.steps else f"T chosen for ~{args.seconds:g} s per run"),
        flush=True,
    )
    t0 = time.perf_counter()
    results = run_benchmark(args)
    machine["loadavg_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    machine["jax_devices"] = next(
        (r["devices"] for r in results if r["contender"] == REFERENCE and r["status"] == "ok"), None
    )
    machine["settings"] = {
        "agents": sorted(set(args.agents)),
        "contenders": [c for c in CONTENDERS if c in args.contenders],
        "seconds": args.seconds,
        "steps": args.steps,
        "repeats": args.repeats,
        "devices": args.devices,
        "max_episodes": args.max_episodes,
        "isolate": args.isolate,
        "quick": args.quick,
        "total_s": round(time.perf_counter() - t0, 1),
    }
    print()
    print(format_table(results))
    notes = format_notes(results)
    if notes:
        print("where / notes:")
        print(notes)
    print(f"total {machine['settings']['total_s']:.1f} s", flush=True)
    if args.json is not None:
        io.write_json(args.json, json_safe({"results": results, "machine": machine}))
        print(f"wrote {args.json}")
    return 1 if any(r["status"].startswith("failed") for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
