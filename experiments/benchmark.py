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
  agents split between them; each process cuts its share into batches with
  the planner (:func:`cartq_jax.engine.batches.make_plan`, at most
  :data:`cartq_jax.engine.xla_cpu.MAX_BATCH_AGENTS` agents per batch) and
  trains them one after another (:func:`run_per_core`); the concurrent
  processes' rates are summed. A sweep streams its agents through 16 slots
  per core instead (:mod:`cartq_jax.engine.stream`): the row at 16 agents
  per core (``--agents 32`` on 2 cores) is the rate its full slots train at.
* ``cartq_jax-1device``: the engine's chunk (:func:`cartq_jax.engine.step.chunk_program`,
  compiled by :func:`cartq_jax.engine.step.compile_chunk`, state donated) on
  one device in one unpinned process, all agents in one batch.
* ``gymnax``: gymnax's ``CartPole-v1`` stepped by the same agent functions
  (``cartq_jax.agent``, ``cartq_jax.discretize``, ``cartq_jax.schedules``) in
  a lean step-major ``lax.scan`` of a vmapped step (no per-episode records or
  budgets), sharded over all local devices, with XLA's default settings.
* ``paper-loop``, ``gymnasium-vector``, ``numba``, ``numba-parallel``: from
  :mod:`experiments.peers`. The paper loop runs only up to
  ``--paper-loop-max-agents`` agents; above that it is reported as skipped
  with an estimate of how long it would take.

The method rows (:data:`METHOD_CONTENDERS`, ``cartq_jax:<name>`` for each
name of :data:`METHODS`: ``sarsa``, ``expected_sarsa``, ``double_q``,
``n_step16``, ``traces16`` (λ = 0.75, trace length 16 at γ = 0.99),
``tiles8``, ``boxes162``, ``coarse``, ``traces16_tiles8``: Sarsa(λ) on 8
tilings) run exactly as the ``cartq_jax`` row
(:func:`run_per_core`, the sweep's batches), with that method's
``cartq_jax.make_hparams`` keywords in place of the paper's Q-learning agent
and the workload otherwise the paper's. Their ``ratio_to_cartq_jax`` is
therefore the ratio to Q-learning measured in the same run. They are in the
default set but run only at the ``N`` of ``--agents`` that are also in
``--method-agents`` (default 256 1024; so none with ``--quick``); they are
printed in a block of their own, beside each one's target ratio
(:data:`METHOD_TARGETS`, never asserted). Their JSON rows also carry
``method``, ``method_hparams``, ``target_ratio`` and, read back from what the
processes compiled, ``agent`` and ``shapes`` (:func:`agent_info`; the
``cartq_jax`` rows carry those two as well).

The mixed row (``--mixed SEEDS``, off by default) trains Q-learning and every
method row's agent, ``SEEDS`` agents each, as one sweep (one program per shape
class, :mod:`cartq_jax.engine.classes`) and as one sweep per configuration,
and prints the ratio of the training times (:mod:`experiments.mixed`); the
JSON holds it under ``mixed``.

Each contender (and, by default, each ``N``) runs in its own Python
subprocess (:func:`child_env` sets it up): the device count has to be set
through ``XLA_FLAGS`` before JAX starts, numba's compile time is then real,
and the peak RSS (``getrusage(RUSAGE_SELF).ru_maxrss`` in the child) belongs
to that contender alone (it includes the interpreter and its imports;
``import_rss_mb`` in the JSON is the part before any work).

``T`` is chosen per contender and ``N`` so that one timed run takes about
``--seconds``: from a short pilot run, then, if the first timed run is more
than :data:`CORRECT_FACTOR` times off the target, once or twice more from that
run (fixed per-call costs make short pilots misjudge). The JAX contenders
compile the pilot and the timed program separately; ``compile_s`` is the
timed program's compilation. Every timed run starts from freshly initialised
agents. cartq_jax's ``max_episodes`` (the capacity of its per-episode
records) is set per ``N``, not per ``T``: by default as many episodes as
:data:`RECORDS_BUDGET_BYTES` of records hold, and at least
:data:`DEFAULT_MAX_EPISODES` (``--max-episodes`` fixes it). Its ``T`` is
capped so that no agent can use up that capacity (agents that did would
freeze and their steps would not count).

gymnax >= 1.0's ``env.step`` returns ``terminated`` and ``truncated`` (the
500-step limit) and ``info["final_observation"]``, so the gymnax contender
bootstraps through truncation like every other contender; with an older
gymnax that returns ``done`` only, ``done`` is used as ``terminated`` (the time
limit then cuts the bootstrap too).

A contender whose package is not installed is reported as ``skipped:
<reason>``; one whose package is installed but fails to import is
``failed:`` (and the command exits 1). ``--json FILE`` writes every result
and the machine's description atomically. ``--quick`` is a smoke run. No
timing is asserted anywhere: the figures are whatever the machine gave
(``docs/performance.md`` has measurements and what they mean).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import datetime
import functools
import importlib.metadata
import importlib.util
import json
import math
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any

import tyro

from cartq_jax._errors import InputError
from cartq_jax.discretize import BOXES_162_EDGES
from experiments import _cli

_COARSE_BOUNDS = ((-4.8, 4.8), (-0.5, 0.5), (-0.418879, 0.418879), (-0.872665, 0.872665))
METHODS: dict[str, dict[str, Any]] = {
    "sarsa": {"algorithm": "sarsa"},
    "expected_sarsa": {"algorithm": "expected_sarsa"},
    "double_q": {"algorithm": "double_q"},
    "n_step16": {"n_step": 16},
    "traces16": {"lambda_": 0.75},  # with gamma 0.99: trace length K = 16
    "tiles8": {"tilings": 8},
    "boxes162": {"edges": BOXES_162_EDGES},
    "coarse": {"bins": (1, 1, 6, 12), "bounds": _COARSE_BOUNDS},
    "traces16_tiles8": {"algorithm": "sarsa", "lambda_": 0.75, "tilings": 8},  # Sarsa(λ) on tile coding
}
"""The method rows: ``cartq_jax:<name>`` runs exactly as the ``cartq_jax`` row
(:func:`run_per_core`) with ``cartq_jax.make_hparams(**METHODS[name])`` in
place of the paper's Q-learning agent (the workload is otherwise the
paper's), so its ``ratio_to_cartq_jax`` is its rate over Q-learning's at the
same ``N`` in the same run."""
METHOD_TARGETS = {
    "sarsa": 0.85,
    "expected_sarsa": 0.85,
    "double_q": 0.85,
    "n_step16": 0.6,
    "traces16": 0.5,
    "tiles8": 0.4,
    "traces16_tiles8": 0.15,
}
"""The rate each method should keep, as a fraction of Q-learning's (printed beside its ratio, never asserted)."""
METHOD_PREFIX = "cartq_jax:"
METHOD_CONTENDERS = tuple(METHOD_PREFIX + m for m in METHODS)
DEFAULT_METHOD_AGENTS = (256, 1024)

MAIN_CONTENDERS = (
    "cartq_jax",
    "cartq_jax-1device",
    "gymnax",
    "paper-loop",
    "gymnasium-vector",
    "numba",
    "numba-parallel",
)
"""The contenders of the main table: cartq_jax's paper agent and the reference implementations."""
CONTENDERS = (MAIN_CONTENDERS[0], *METHOD_CONTENDERS, *MAIN_CONTENDERS[1:])
"""Every contender, in the order they run and are listed (the method rows run
right after the ``cartq_jax`` row they are compared with)."""

CARTQ_JAX_CONTENDERS = ("cartq_jax", "cartq_jax-1device")
JAX_CONTENDERS = (*CARTQ_JAX_CONTENDERS, "gymnax")
PEER_CONTENDERS = ("paper-loop", "gymnasium-vector", "numba", "numba-parallel")
SLOW_CONTENDERS = ("paper-loop", "gymnasium-vector")
REFERENCE = "cartq_jax"
ISOLATE_MODES = ("size", "contender")

DEFAULT_AGENTS = (1, 16, 256, 1024, 4096)
QUICK_AGENTS = (1, 16)
QUICK_STEPS = 200
DEFAULT_SECONDS = 1.5
DEFAULT_REPEATS = 3
PAPER_LOOP_MAX_AGENTS = 16
DEFAULT_CHILD_TIMEOUT = 900.0
DEFAULT_MAX_EPISODES = 20_000
"""cartq_jax's smallest default ``max_episodes``: it sizes the per-episode
records (a float32 return and length, 8 bytes, per episode per agent) and caps
T (see :func:`steps_within_episodes`)."""
RECORDS_BUDGET_BYTES = 32 << 20
"""Per-episode records a cartq_jax process may hold by default: with few
agents, room for a ``T`` that lasts ``--seconds`` (with only
:data:`DEFAULT_MAX_EPISODES` episodes, the cap on T would keep a run of a few
agents too short to time)."""
RECORD_BYTES_PER_EPISODE = 8
"""Bytes of one episode's record in cartq_jax's training state (return and length, float32)."""
MAX_CORRECTIONS = 2
"""Rebuilds (JAX) or reruns (peers) at a corrected T when the first timed run is
more than :data:`CORRECT_FACTOR` times off the target (the pilot misjudged)."""
CORRECT_FACTOR = 2.0

MIN_STEPS = 200
"""Fewest steps per agent of a timed run (a few episodes at least)."""
MAX_STEPS = 20_000_000
"""Most steps per agent of a timed run (fast contenders, one agent)."""
SLOW_MAX_STEPS = 20_000
"""Most steps per agent for the paper loop and gymnasium-vector."""
STEPS_PER_EPISODE_BOUND = 6
"""Fewer steps than any CartPole episode from the standard start lasts (the
shortest, pushing one way from a corner of the start box, lasts 8), so ``T``
steps end fewer than ``T / 6`` episodes."""
EPISODES_MARGIN = 32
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
CHILD_CODE = "import sys; from experiments import benchmark; sys.exit(benchmark.child_entry())"
"""What a contender's subprocess runs (its spec comes as JSON on stdin)."""


# --------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Args:
    """Throughput of tabular Q-learning on CartPole: cartq_jax against reference contenders."""

    agents: Annotated[tuple[int, ...] | None, tyro.conf.arg(metavar="N [N ...]")] = None
    """Agent counts; default: 1 16 256 1024 4096 (1 16 with --quick)."""
    contenders: Annotated[tuple[str, ...] | None, tyro.conf.arg(metavar="NAME [NAME ...]")] = None
    """Contenders to run, any of: cartq_jax cartq_jax-1device gymnax paper-loop gymnasium-vector numba
    numba-parallel, and the method rows cartq_jax:sarsa cartq_jax:expected_sarsa cartq_jax:double_q
    cartq_jax:n_step16 cartq_jax:traces16 cartq_jax:tiles8 cartq_jax:boxes162 cartq_jax:coarse
    cartq_jax:traces16_tiles8 (cartq_jax with that agent, compared with cartq_jax's Q-learning); default:
    all of them."""
    method_agents: Annotated[tuple[int, ...], tyro.conf.arg(metavar="N [N ...]")] = DEFAULT_METHOD_AGENTS
    """Agent counts of the method rows (cartq_jax:*), those of --agents among them; default: 256 1024 (so
    none with --quick)."""
    seconds: float = DEFAULT_SECONDS
    """Target duration of one timed run, s."""
    steps: Annotated[int | None, tyro.conf.arg(metavar="T")] = None
    """Fixed steps per agent for every contender; default: chosen per contender and N from --seconds
    (200 with --quick)."""
    repeats: int | None = None
    """Timed runs per measurement, the best reported; default 3 (1 with --quick)."""
    devices: int | None = None
    """CPU devices for gymnax; default: one per core."""
    max_episodes: int | None = None
    """cartq_jax's max_episodes (its per-episode record capacity), which caps its T near 6x this; default:
    as many as 32 MiB of records per process hold, at least 20000."""
    paper_loop_max_agents: int = PAPER_LOOP_MAX_AGENTS
    """Largest N the paper loop runs; larger N are reported as skipped, with an estimate of their time."""
    isolate: Annotated[str | None, tyro.conf.arg(metavar="{size,contender}")] = None
    """One subprocess per (contender, N) ('size'; the default) or per contender ('contender'; the default
    with --quick)."""
    child_timeout: float = DEFAULT_CHILD_TIMEOUT
    """Seconds before a contender's subprocess is stopped."""
    quick: bool = False
    """Smoke run: N in 1 16, T = 200, 1 repeat, one subprocess per contender."""
    json: Annotated[Path | None, tyro.conf.arg(metavar="FILE")] = None
    """Also write the results and the machine's description as JSON (atomically)."""
    mixed: Annotated[int, tyro.conf.arg(metavar="SEEDS")] = 0
    """The mixed row: the method rows and Q-learning trained as one sweep against the same configurations
    swept one at a time (``python -m experiments.mixed --grid methods``), SEEDS agents each, 200 episodes;
    0 (the default): not run."""


def parse_args(argv: Sequence[str]) -> Args:
    """The command line as :class:`Args`, with the defaults that depend on
    ``--quick`` filled in and every value checked (:func:`resolve`)."""
    return resolve(tyro.cli(Args, args=list(argv)))


def resolve(args: Args) -> Args:
    """``args`` with every ``None`` default filled in (``--quick`` decides
    some); raises :class:`InputError` for a value out of range."""
    quick = args.quick
    chosen = args.contenders is not None
    args = dataclasses.replace(
        args,
        agents=tuple(args.agents or (QUICK_AGENTS if quick else DEFAULT_AGENTS)),
        contenders=tuple(args.contenders) if chosen else CONTENDERS,
        steps=args.steps if args.steps is not None or not quick else QUICK_STEPS,
        repeats=args.repeats if args.repeats is not None else (1 if quick else DEFAULT_REPEATS),
        isolate=args.isolate or ("contender" if quick else "size"),
        devices=args.devices if args.devices is not None else os.cpu_count() or 1,
    )
    check(args)
    methods = [c for c in args.contenders if c in METHOD_CONTENDERS]
    if chosen and methods and not contender_sizes(methods[0], args):
        raise InputError(
            f"--method-agents: none of {' '.join(map(str, args.method_agents)) or 'none'} is in --agents "
            f"{' '.join(map(str, args.agents))}, so {methods[0]} has no N to run at"
        )
    return args


def contender_sizes(contender: str, args: Args) -> list[int]:
    """The ``N`` at which ``contender`` runs, ascending: every ``--agents`` value,
    or for a method row those of them in ``--method-agents``."""
    sizes = sorted(set(args.agents))
    return [n for n in sizes if n in args.method_agents] if contender in METHOD_CONTENDERS else sizes


def method_of(contender: str) -> str | None:
    """The :data:`METHODS` name of a method contender, None for any other."""
    return contender[len(METHOD_PREFIX) :] if contender in METHOD_CONTENDERS else None


def check(args: Args) -> None:
    """Raise :class:`InputError` (one line) for the first bad value of a resolved ``args``."""
    unknown = [c for c in args.contenders if c not in CONTENDERS]
    if unknown or not args.contenders:
        given = " ".join(unknown) or "none"
        raise InputError(f"--contenders: unknown {given}; choose from {' '.join(CONTENDERS)}")
    if args.isolate not in ISOLATE_MODES:
        raise InputError(f"--isolate must be one of {' '.join(ISOLATE_MODES)}, got {args.isolate}")
    at_least_one = {
        "--agents": min(args.agents),
        "--method-agents": min(args.method_agents, default=1),
        "--steps": 1 if args.steps is None else args.steps,
        "--repeats": args.repeats,
        "--devices": args.devices,
        "--max-episodes": 1 if args.max_episodes is None else args.max_episodes,
        "--paper-loop-max-agents": args.paper_loop_max_agents,
    }
    for flag, value in at_least_one.items():
        if value < 1:
            raise InputError(f"{flag} must be >= 1, got {value}")
    for flag, value in (("--seconds", args.seconds), ("--child-timeout", args.child_timeout)):
        if not (math.isfinite(value) and value > 0):
            raise InputError(f"{flag} must be > 0, got {value:g}")
    if args.mixed < 0:
        raise InputError(f"--mixed must be >= 0, got {args.mixed}")


# --------------------------------------------------------------------------
# Pure helpers
# --------------------------------------------------------------------------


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
    hold, at least :data:`DEFAULT_MAX_EPISODES` and no more than
    :data:`MAX_STEPS` steps need."""
    if max_episodes is not None:
        return max_episodes
    fit = RECORDS_BUDGET_BYTES // (RECORD_BYTES_PER_EPISODE * max(agents, 1))
    needed = MAX_STEPS // STEPS_PER_EPISODE_BOUND + EPISODES_MARGIN
    return int(max(DEFAULT_MAX_EPISODES, min(fit, needed)))


def step_limits(contender: str, max_episodes: int = DEFAULT_MAX_EPISODES) -> tuple[int, int]:
    """``(min_steps, max_steps)`` per agent of a timed run of ``contender``; for
    cartq_jax, few enough steps that ``max_episodes`` episodes cannot run out."""
    if contender in SLOW_CONTENDERS:
        return MIN_STEPS, SLOW_MAX_STEPS
    if contender in CARTQ_JAX_CONTENDERS:
        return MIN_STEPS, max(MIN_STEPS, min(MAX_STEPS, steps_within_episodes(max_episodes)))
    return MIN_STEPS, MAX_STEPS


def estimate_seconds(agents: int, steps: int, rate: float) -> float:
    """Seconds to run ``agents * steps`` agent-steps at ``rate`` agent-steps/s."""
    return agents * steps / rate if rate > 0 else math.inf


def steps_within_episodes(max_episodes: int) -> int:
    """Steps per agent that cannot exhaust a budget of ``max_episodes``
    episodes (see :data:`STEPS_PER_EPISODE_BOUND`), less a margin."""
    return max(0, STEPS_PER_EPISODE_BOUND * (max_episodes - EPISODES_MARGIN))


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
    """A result row for a contender that broke."""
    row = skipped(contender, agents, None, "")
    row["status"] = f"failed: {reason}"
    return row


def _fmt(value, spec: str, missing: str = "-") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return missing
    return format(value, spec)


def _text_table(headers: Sequence[str], rows: Sequence[Sequence[str]], left: set[int]) -> list[str]:
    """Fixed-width lines: the header, a rule, one line per row (columns in ``left`` left-aligned)."""
    widths = [max(len(h), *(len(row[i]) for row in rows)) if rows else len(h) for i, h in enumerate(headers)]

    def line(cells):
        out = [c.ljust(w) if i in left else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths, strict=True))]
        return "  ".join(out).rstrip()

    return [line(headers), "  ".join("-" * w for w in widths), *(line(row) for row in rows)]


def _cells(r: dict) -> list[str]:
    rate = r.get("agent_steps_per_s")
    return [
        r["contender"],
        str(r["agents"]),
        _fmt(r.get("steps"), "d"),
        _fmt(None if rate is None else rate / 1e6, ".3f"),
        _fmt(r.get("ratio_to_cartq_jax"), ".3f"),
        _fmt(r.get("compile_s"), ".2f"),
        _fmt(r.get("peak_rss_mb"), ".0f"),
        r["status"],
    ]


def format_target(r: dict) -> str:
    """A method row's target ratio (:data:`METHOD_TARGETS`) and whether this run met it; "-" if none."""
    target = METHOD_TARGETS.get(method_of(r["contender"]) or "")
    if target is None:
        return "-"
    got = r.get("ratio_to_cartq_jax")
    return f">= {target:.2f}" + ("" if got is None else " (met)" if got >= target else " (below)")


METHODS_TITLE = (
    "methods: cartq_jax with another agent (make_hparams of METHODS), run exactly as the cartq_jax row; "
    "× = rate / cartq_jax's Q-learning rate at the same N in this run"
)


def format_table(results: Sequence[dict]) -> str:
    """The results as fixed-width text tables, one row per (contender, N):
    the main contenders, then (if any ran) the method rows in a block of
    their own, whose ratio is to Q-learning and which shows each target."""
    headers = ("contender", "N", "T", "agent-steps/s (M)", "× vs cartq_jax", "compile s", "peak RSS MB", "status")
    main = [_cells(r) for r in results if r["contender"] not in METHOD_CONTENDERS]
    lines = _text_table(headers, main, {0, 7})
    methods = [r for r in results if r["contender"] in METHOD_CONTENDERS]
    if methods:
        mheaders = ("method", *headers[1:4], "× vs Q-learning", "target", *headers[5:])
        mrows = [[*c[:5], format_target(r), *c[5:]] for r, c in ((r, _cells(r)) for r in methods)]
        lines += ["", METHODS_TITLE, *_text_table(mheaders, mrows, {0, 5, 8})]
        ref = {r["agents"] for r in results if r["contender"] == REFERENCE and r["status"] == "ok"}
        unmatched = sorted({r["agents"] for r in methods} - ref)
        if unmatched:
            lines.append(
                f"(no cartq_jax row at N = {' '.join(map(str, unmatched))}: no ratio there; "
                f"add cartq_jax to --contenders)"
            )
    return "\n".join(lines)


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
    """Environment of a contender's subprocess: the repository on the path,
    and ``XLA_FLAGS`` as this process has them less any CPU device count and
    less the small-loop flag that :func:`cartq_jax.configure` added here
    (:data:`cartq_jax.engine.xla_cpu.SMALL_LOOP_FLAG`), then:

    * cartq_jax: nothing more. It runs on one CPU device, and the child calls
      :func:`cartq_jax.configure` itself, as the sweep's training processes do.
    * gymnax: ``devices`` CPU devices (the count in ``XLA_FLAGS``, if one is
      there), and XLA's own loop compilation, as its users run it (backend
      extra options of the user's own are kept).
    * the peers (no JAX): nothing more.
    """
    from cartq_jax.engine import xla_cpu

    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH", "")) if p)
    given = env.get("XLA_FLAGS", "").split()
    flags = [f for f in given if xla_cpu.DEVICE_COUNT_FLAG not in f and f != xla_cpu.SMALL_LOOP_FLAG]
    if contender == "gymnax":
        flags += [f for f in given if xla_cpu.DEVICE_COUNT_FLAG in f] or [f"{xla_cpu.DEVICE_COUNT_FLAG}={devices}"]
    if flags:
        env["XLA_FLAGS"] = " ".join(flags)
    else:
        env.pop("XLA_FLAGS", None)
    return env


# --------------------------------------------------------------------------
# Child side: one contender, one or more sizes, results as JSON on stdout
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Tally:
    """What one run of a contender's agents did (padding agents left out).

    Attributes:
        steps: Environment steps of each agent, shape (agents,).
        episodes: Episodes each agent finished, shape (agents,).
        return_sum: Sum of the returns of every finished episode.
        exhausted: Some agent filled its episode records (cartq_jax), so its
            later steps ran frozen.
    """

    steps: Any
    episodes: Any
    return_sum: float
    exhausted: bool = False

    def run(self, seconds: float) -> Run:
        episodes = int(self.episodes.sum())
        mean_return = self.return_sum / episodes if episodes else math.nan
        return Run(seconds, int(self.steps.sum()), episodes, mean_return, exhausted=self.exhausted)


@dataclasses.dataclass(frozen=True)
class Run:
    """One timed run: its seconds and what it did, in total over the agents."""

    seconds: float
    agent_steps: int
    episodes: int
    mean_return: float
    compile_s: float = 0.0
    exhausted: bool = False

    @property
    def rate(self) -> float:
        """Agent-steps per second."""
        return self.agent_steps / self.seconds if self.seconds > 0 else math.inf


@dataclasses.dataclass(frozen=True)
class Timed:
    """The timed runs of one contender at one ``N`` and ``T`` (``steps``)."""

    steps: int
    runs: list[Run]
    compile_s: float | None


@dataclasses.dataclass(frozen=True)
class JaxProgram:
    """A JAX contender's workload for one ``N`` and ``T``, ready to compile and time.

    Attributes:
        init: A fresh state of every agent, on the devices.
        compile: ``compile(state)`` returns ``run``; ``run(state)`` trains
            ``state`` (donated) for ``T`` steps.
        count: What a trained state did, as a :class:`Tally`.
        padded: Agents computed, padding included.
        info: Result fields that describe the workload (batching).
    """

    init: Callable[[], Any]
    compile: Callable[[Any], Callable[[Any], Any]]
    count: Callable[[Any], Tally]
    padded: int
    info: dict[str, Any] = dataclasses.field(default_factory=dict)


def _peak_rss_mb() -> float:
    # ru_maxrss is KiB on Linux, bytes on macOS.
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (2**20 if sys.platform == "darwin" else 2**10)


def _ok(contender: str, agents: int, timed: Timed, notes: Sequence[str], **extra) -> dict:
    """The result row of a contender that ran: the best of its timed runs."""
    last = timed.runs[-1]
    return {
        "contender": contender,
        "agents": agents,
        "steps": int(timed.steps),
        "agent_steps_per_s": max(r.rate for r in timed.runs),
        "compile_s": float(timed.compile_s or 0.0),
        "peak_rss_mb": _peak_rss_mb(),
        "ratio_to_cartq_jax": None,
        "status": "ok",
        "repeats_s": [float(r.seconds) for r in timed.runs],
        "agent_steps": int(last.agent_steps),
        "episodes": int(last.episodes),
        "mean_return": float(last.mean_return),
        "note": "; ".join(dict.fromkeys(notes)) or None,
        **extra,
    }


def _unavailable(contender: str, agents: int, steps: int | None, reason: str) -> dict:
    """The row of a contender that cannot run: skipped if its package is not
    installed, failed if it is installed but does not import."""
    from experiments import peers

    if reason.endswith(peers.NOT_INSTALLED):
        return skipped(contender, agents, steps, reason)
    return failed(contender, agents, reason)


def _timed_runs(prepare, t: int, repeats: int, target: float | None, limits: tuple[int, int]) -> Timed:
    """``repeats`` timed runs of ``t`` steps. ``prepare(t)`` returns ``(call,
    compile_s)``; ``call()`` makes one :class:`Run`. With ``target`` seconds, a
    first run more than :data:`CORRECT_FACTOR` times off it starts over at a
    corrected ``t`` (at most :data:`MAX_CORRECTIONS` times)."""
    corrections = 0
    while True:
        call, compile_s = prepare(t)
        first = call()
        better = None
        if target is not None and corrections < MAX_CORRECTIONS:
            better = corrected_steps(t, first.seconds, target, *limits)
        if better is None:
            return Timed(t, [first, *(call() for _ in range(repeats - 1))], compile_s)
        t, corrections = better, corrections + 1


def _step_notes(timed: Timed, steps: int | None, hi: int, why: str = "") -> list[str]:
    notes = []
    if steps is None and timed.steps >= hi:
        notes.append(f"T capped at {hi}{why}")
    if any(r.exhausted for r in timed.runs):
        notes.append("episode budget exhausted: some steps ran frozen")
    return notes


# ----------------------------------------------------------- JAX contenders


def _key_data(agents: int):
    """The agents' keys (from :data:`SEED`) as key data: every :func:`JaxProgram.init`
    wraps them afresh, so no key array is used twice."""
    import jax

    return jax.random.key_data(jax.random.split(jax.random.key(SEED), agents))


def method_hparams(method: str | None, max_episodes: int):
    """One agent's :class:`cartq_jax.HParams`: the paper's Q-learning agent
    (``method`` None) or :data:`METHODS` ``[method]``, with ``max_episodes``
    of records; checked by :func:`cartq_jax.validate`."""
    import cartq_jax

    if method is not None and method not in METHODS:
        raise InputError(f"unknown method {method}; choose from {' '.join(METHODS)}")
    hp = cartq_jax.make_hparams(max_episodes=max_episodes, **METHODS.get(method, {}))
    cartq_jax.validate(hp)
    return hp


def agent_info(hparams, shapes) -> dict[str, Any]:
    """What a cartq_jax process really trained, read back from its stacked
    ``hparams`` (first agent) and the ``shapes`` it compiled: the algorithm,
    n-step, λ, tilings, bins and whether the edges are explicit, and the
    Shapes' table rows, tables, history (n or the trace length K) and features."""
    import numpy as np

    from cartq_jax.hparams import ALGORITHMS

    def first(leaf):
        return np.asarray(leaf)[0]

    return {
        "agent": {
            "algorithm": ALGORITHMS[int(first(hparams.algorithm))],
            "n_step": int(first(hparams.n_step)),
            "lambda": float(first(hparams.lambda_)),
            "tilings": int(first(hparams.tilings)),
            "bins": [int(b) for b in first(hparams.bins)],
            "explicit_edges": bool(first(hparams.explicit_edges)),
        },
        "shapes": {
            "num_states": shapes.num_states,
            "tables": shapes.tables,
            "tilings": shapes.tilings,
            "history": shapes.history,
            "features": sorted(shapes.features),
        },
    }


def cartq_jax_program(
    agents: int,
    steps: int,
    max_episodes: int | None = None,
    sweep_batches: bool = False,
    method: str | None = None,
) -> JaxProgram:
    """cartq_jax's engine on this process's first device, as the sweep runs a
    worker's batches, training the paper's Q-learning agent or, with
    ``method``, :data:`METHODS` ``[method]`` (:func:`method_hparams`): the
    agents cut by :func:`cartq_jax.engine.batches.make_plan` (with
    ``sweep_batches``, at most the CPU's
    :data:`~cartq_jax.engine.xla_cpu.MAX_BATCH_AGENTS` per batch; else one
    batch), each padded with copies of its last agent to the
    :func:`~cartq_jax.engine.batches.bucket` of the largest batch (at least
    :func:`~cartq_jax.engine.step.min_agents_per_device` agents), one
    :func:`~cartq_jax.engine.step.chunk_program`
    of ``steps`` steps compiled by :func:`~cartq_jax.engine.step.compile_chunk`,
    the batches run one after another. Returns a :class:`JaxProgram`."""
    import jax
    import numpy as np

    import cartq_jax  # sets XLA:CPU's loop flag (JAX has not started its backends yet)
    from cartq_jax.engine import batches, step
    from cartq_jax.hparams import take
    from cartq_jax.sweep.run import DEFAULT_MEMORY_BUDGET_MB

    capacity = records_capacity(agents, max_episodes)
    hparams = [method_hparams(method, capacity)] * agents
    window = {f.name: f for f in dataclasses.fields(cartq_jax.Shapes)}["window"].default
    most = batches.default_max_per_device() if sweep_batches else None
    plan = batches.make_plan(hparams, window, int(DEFAULT_MEMORY_BUDGET_MB * 2**20), 1, 1, most)
    largest = max(len(b) for b in plan.batches)  # batches differ by one agent at most
    size = batches.bucket(largest, largest, 1, step.min_agents_per_device(plan.shapes))
    rows = [np.concatenate([b, np.full(size - len(b), b[-1])]) for b in plan.batches]
    stacked, key_data = cartq_jax.stack(hparams), _key_data(agents)
    hps = [jax.device_put(take(stacked, r)) for r in rows]
    program = step.chunk_program(plan.shapes, steps)

    def init():
        keys = jax.random.wrap_key_data(key_data)
        return [step.init_batch(keys[r], hp, plan.shapes) for r, hp in zip(rows, hps, strict=True)]

    def compile_(states):
        compiled = step.compile_chunk(program, states[0], hps[0], size)
        return lambda states: [compiled(s, hp) for s, hp in zip(states, hps, strict=True)]

    def count(states) -> Tally:
        return _cartq_jax_tally(states, [len(b) for b in plan.batches], plan.shapes.max_episodes)

    info = {
        "max_episodes": capacity,
        "batches": len(rows),
        "batch_agents": size,
        "method": method,
        **agent_info(stacked, plan.shapes),
    }
    return JaxProgram(init, compile_, count, padded=size * len(rows), info=info)


def _cartq_jax_tally(states, counted: Sequence[int], max_episodes: int) -> Tally:
    """The :class:`Tally` of trained batches, the first ``counted[b]`` agents of batch ``b``."""
    import numpy as np

    def leaf(get):
        return np.concatenate([np.asarray(get(s))[:n] for s, n in zip(states, counted, strict=True)])

    episodes = leaf(lambda s: s.episode)
    return_sum = float(np.nansum(leaf(lambda s: s.returns)))
    return Tally(leaf(lambda s: s.step), episodes, return_sum, exhausted=bool((episodes >= max_episodes).any()))


class _GymnaxAgent:
    """The paper's agent on gymnax's CartPole-v1, one agent's ``init`` and
    ``step``, made of cartq_jax's agent, discretizer and schedule functions."""

    def __init__(self):
        import gymnax
        import jax.numpy as jnp
        import numpy as np

        from cartq_jax import schedules
        from cartq_jax.discretize import PAPER_BINS, PAPER_BOUNDS, make_discretizer
        from experiments import peers

        self.env, self.env_params = gymnax.make("CartPole-v1")
        self.float_dtype = jnp.result_type(float)
        self.num_states = int(np.prod(PAPER_BINS))
        bins, bounds = jnp.asarray(PAPER_BINS, jnp.int32), jnp.asarray(PAPER_BOUNDS, self.float_dtype)
        self.disc = make_discretizer(bins, bounds, max(PAPER_BINS) - 1)
        self.alpha, self.gamma = peers.ALPHA, peers.GAMMA
        self.epsilon = schedules.linear(1.0, 0.0, peers.EPS_DECAY)

    def row(self, obs):
        from cartq_jax.discretize import state_index

        return state_index(self.disc, obs)

    def init(self, key, q_init) -> dict:
        import jax
        import jax.numpy as jnp

        from cartq_jax import agent

        reset_key, stream = jax.random.split(key)
        obs, env_state = self.env.reset(reset_key, self.env_params)
        env_state = jax.tree.map(lambda x: jnp.asarray(x).astype(jnp.asarray(x).dtype), env_state)  # not weak
        zero = jnp.zeros((), self.float_dtype)
        return {
            "q": agent.init_q_table(self.num_states, q_init),
            "env": env_state,
            "row": self.row(obs),
            "key": stream,
            "t": jnp.int32(0),
            "episode": jnp.int32(0),
            "ep_return": zero,
            "return_sum": zero,
        }

    def step(self, c: dict) -> dict:
        import jax
        import jax.numpy as jnp

        from cartq_jax import agent, schedules

        action_key, env_key = jax.random.split(jax.random.fold_in(c["key"], c["t"]))
        action = agent.epsilon_greedy(action_key, c["q"][c["row"]], schedules.value(self.epsilon, c["episode"]))
        out = self.env.step(env_key, c["env"], action, self.env_params)
        if len(out) == 6:  # gymnax >= 1.0: terminated, truncated, info["final_observation"]
            obs, env_state, reward, terminated, truncated, info = out
            next_obs, done = info["final_observation"], terminated | truncated
        else:  # older gymnax: done only (time limit included), obs already reset
            obs, env_state, reward, done, info = out
            terminated, next_obs = done, obs  # the bootstrap is cut, so next_obs is unused
        next_row = self.row(next_obs)
        target = agent.td_target(c["q"][next_row], reward, terminated, self.gamma, False)
        ep_return = c["ep_return"] + reward
        return {
            "q": agent.q_update(c["q"], c["row"], action, target, self.alpha),
            "env": jax.tree.map(lambda new, old: new.astype(jnp.asarray(old).dtype), env_state, c["env"]),
            "row": jnp.where(done, self.row(obs), next_row),
            "key": c["key"],
            "t": c["t"] + 1,
            "episode": c["episode"] + done.astype(jnp.int32),
            "ep_return": jnp.where(done, 0.0, ep_return),
            "return_sum": c["return_sum"] + jnp.where(done, ep_return, 0.0),
        }


def _over_devices(fn, devices):
    """``fn`` of one argument, jitted with that argument donated, every
    device running it on its own agents (``shard_map`` over the leading axis)."""
    import jax
    import numpy as np
    from jax.sharding import Mesh
    from jax.sharding import PartitionSpec as P

    mesh = Mesh(np.asarray(devices), ("agents",))
    mapped = jax.shard_map(fn, mesh=mesh, in_specs=P("agents"), out_specs=P("agents"), check_vma=False)
    return jax.jit(mapped, donate_argnums=0)


def gymnax_program(agents: int, steps: int) -> JaxProgram:
    """gymnax's CartPole-v1 with the paper's agent (:class:`_GymnaxAgent`): a
    step-major ``lax.scan`` of a vmapped step, every local device running its
    share of the agents (padded to a multiple of the devices)."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    gx, devices = _GymnaxAgent(), jax.devices()
    padded = -(-agents // len(devices)) * len(devices)
    sharding = NamedSharding(Mesh(np.asarray(devices), ("agents",)), P("agents"))
    key_data = _key_data(padded)

    def run(carry):
        return jax.lax.scan(lambda c, _: (jax.vmap(gx.step)(c), None), carry, None, length=steps)[0]

    program = _over_devices(run, devices)
    init_agents = jax.jit(jax.vmap(gx.init))

    def init():
        def put(tree):
            return jax.device_put(tree, sharding)

        # Per-agent (batched) q_init, as in cartq_jax.init_batch: with an unbatched
        # constant the first timed call did not update the fresh tables in place
        # (it copied every table, on every repeat).
        return put(init_agents(put(jax.random.wrap_key_data(key_data)), put(jnp.zeros((padded,), gx.float_dtype))))

    def count(state) -> Tally:
        episodes = np.asarray(state["episode"])[:agents]
        return_sum = float(np.asarray(state["return_sum"])[:agents].sum())
        return Tally(np.asarray(state["t"])[:agents], episodes, return_sum)

    return JaxProgram(init, lambda state: program.lower(state).compile(), count, padded)


def jax_program(
    contender: str,
    agents: int,
    steps: int,
    max_episodes: int | None = None,
    sweep_batches: bool = False,
    method: str | None = None,
) -> JaxProgram:
    """The :class:`JaxProgram` of JAX contender ``contender`` for ``agents``
    agents and ``steps`` steps (cartq_jax's with ``method``'s agent, if given)."""
    if contender == "gymnax":
        return gymnax_program(agents, steps)
    return cartq_jax_program(agents, steps, max_episodes, sweep_batches, method)


def _time_jax(program: JaxProgram, run) -> tuple[float, Any]:
    """Seconds of one call of ``run`` on a fresh state, and its result."""
    import jax

    state = program.init()
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    out = run(state)  # donates state
    del state  # one state alive at a time: the peak RSS is the contender's, not the harness's
    jax.block_until_ready(out)
    return time.perf_counter() - t0, out


def run_jax_once(
    contender: str, agents: int, steps: int, max_episodes: int | None = None, method: str | None = None
) -> Tally:
    """One untimed run of a JAX contender: what its agents did in ``steps`` steps."""
    program = jax_program(contender, agents, steps, max_episodes, method=method)
    return program.count(_time_jax(program, program.compile(program.init()))[1])


def _pilot_rate_jax(program: JaxProgram, agent_steps: int, seconds: float) -> float:
    """Agent-steps/s of a short compiled program (``agent_steps`` a call),
    timed after a warm-up call until :func:`pilot_seconds` have passed."""
    run = program.compile(program.init())
    _time_jax(program, run)  # warm-up
    elapsed, calls = 0.0, 0
    while calls < 1 or (elapsed < pilot_seconds(seconds) and calls < PILOT_MAX_CALLS):
        elapsed += _time_jax(program, run)[0]
        calls += 1
    return agent_steps * calls / elapsed if elapsed > 0 else math.inf


def _prepare_jax(program: JaxProgram) -> tuple[Callable[[], Run], float]:
    """``program`` compiled: a call that times one run on a fresh state, and the compile seconds."""
    state = program.init()
    t0 = time.perf_counter()
    run = program.compile(state)
    compile_s = time.perf_counter() - t0
    del state

    def call() -> Run:
        seconds, out = _time_jax(program, run)
        return program.count(out).run(seconds)

    return call, compile_s


def _jax_where(contender: str, devices: Sequence[Any], sweep_batches: bool) -> str:
    """Where a JAX contender ran, in words."""
    platform_name = devices[0].platform
    if contender == "gymnax":
        many = "s" if len(devices) > 1 else ""
        return (
            f"{len(devices)} {platform_name} device{many} (shard_map over agents), gymnax CartPole-v1 env "
            "with cartq_jax's agent functions, XLA's default settings"
        )
    batching = "the sweep's batches one after another" if sweep_batches else "all agents in one batch"
    return f"1 {platform_name} device, cartq_jax.engine's chunk_program compiled by compile_chunk, {batching}"


def _run_jax_size(contender: str, agents: int, spec: dict, devices: Sequence[Any]) -> dict:
    """One JAX contender at one ``N``: pilot (unless ``spec["steps"]`` fixes
    T), timed runs, and the result row."""
    steps, seconds, max_episodes = spec["steps"], spec["seconds"], spec.get("max_episodes")
    sweep_batches, method = spec.get("sweep_batches", False), spec.get("method")
    capacity = records_capacity(agents, max_episodes)
    lo, hi = step_limits(contender, capacity)
    built: list[JaxProgram] = []

    def prepare(t: int):
        built.append(jax_program(contender, agents, t, max_episodes, sweep_batches, method))
        return _prepare_jax(built[-1])

    t = steps
    if steps is None:
        t_pilot = min(pilot_steps(contender, agents), hi)
        pilot = jax_program(contender, agents, t_pilot, max_episodes, sweep_batches, method)
        rate = _pilot_rate_jax(pilot, agents * t_pilot, seconds)
        t = choose_steps(rate, agents, seconds, min_steps=lo, max_steps=hi)
    timed = _timed_runs(prepare, t, spec["repeats"], seconds if steps is None else None, (lo, hi))
    program = built[-1]
    why = "" if contender == "gymnax" else f" by max_episodes {capacity}"
    notes = _step_notes(timed, steps, hi, why)
    if program.padded != agents:
        notes.append(f"{program.padded} agents computed (padding included); {agents} counted")
    where = _jax_where(contender, devices, sweep_batches)
    return _ok(contender, agents, timed, notes, devices=len(devices), where=where, **program.info)


def _run_jax(contender: str, spec: dict) -> list[dict]:
    import jax

    devices = jax.devices()[:1] if contender in CARTQ_JAX_CONTENDERS else jax.devices()
    return [_run_jax_size(contender, agents, spec, devices) for agents in spec["sizes"]]


# --------------------------------------------------------------- peers


PEER_WHERE = {
    "paper-loop": "1 thread, agents one after another (Python + gymnasium)",
    "gymnasium-vector": "1 thread, gymnasium CartPoleVectorEnv + NumPy Q-update",
    "numba": "1 thread, @njit",
}


def _peer_where(contender: str) -> str:
    if contender == "numba-parallel":
        import numba

        return f"{numba.get_num_threads()} numba threads, prange over agents"
    return PEER_WHERE[contender]


def _peer_run(fn, agents: int, steps: int) -> Run:
    res = fn(agents, steps, SEED)
    return Run(res["seconds"], res["agent_steps"], res["episodes"], res["mean_return"], res["compile_s"])


def _pilot_steps_peer(call, contender: str, agents: int, seconds: float, limits: tuple[int, int]) -> int:
    """T for a peer from a pilot that grows until one run lasts :func:`pilot_seconds`."""
    lo, hi = limits
    t = pilot_steps(contender, agents)
    while True:
        run = call(t)
        grown = next_pilot_steps(t, run.seconds, pilot_seconds(seconds), hi)
        if grown is None:
            return choose_steps(run.rate, agents, seconds, min_steps=lo, max_steps=hi)
        t = grown


def _run_peer_size(contender: str, fn, agents: int, spec: dict) -> dict:
    """One peer at one ``N``: pilot (unless ``spec["steps"]`` fixes T), timed runs, the result row."""
    steps, seconds = spec["steps"], spec["seconds"]
    limits = step_limits(contender)
    calls: list[Run] = []

    def call(t: int) -> Run:
        calls.append(_peer_run(fn, agents, t))
        return calls[-1]

    t = steps if steps is not None else _pilot_steps_peer(call, contender, agents, seconds, limits)
    target = seconds if steps is None else None
    timed = _timed_runs(lambda t: (functools.partial(call, t), None), t, spec["repeats"], target, limits)
    # A peer compiles (numba) in its first call: the pilot's, if there was one.
    timed = dataclasses.replace(timed, compile_s=calls[0].compile_s)
    return _ok(contender, agents, timed, _step_notes(timed, steps, limits[1]), devices=1)


def _run_peer(contender: str, spec: dict) -> list[dict]:
    from experiments import peers

    reason = peers.available()[contender]
    if reason is not None:
        return [_unavailable(contender, n, spec["steps"], reason) for n in spec["sizes"]]
    fn, where = peers.CONTENDER_FUNCS[contender], _peer_where(contender)
    rows = []
    for i, agents in enumerate(spec["sizes"]):
        row = _run_peer_size(contender, fn, agents, spec)
        if contender.startswith("numba") and i > 0:
            row["note"] = "; ".join(filter(None, [row["note"], "compiled earlier in this process"]))
        rows.append({**row, "where": where})
    return rows


def child_main(spec: dict) -> list[dict]:
    """Run one contender over ``spec["sizes"]`` in this process."""
    contender = spec["contender"]
    if contender in PEER_CONTENDERS:
        return _run_peer(contender, spec)
    from experiments import peers

    problem = peers.import_problem("gymnax" if contender == "gymnax" else "cartq_jax")
    if problem is not None:
        return [_unavailable(contender, n, spec["steps"], problem) for n in spec["sizes"]]
    return _run_jax(contender, spec)


def child_entry() -> int:
    """A contender's subprocess: its spec (JSON) on stdin, its result rows as
    one JSON line after :data:`RESULT_MARKER` on stdout."""
    spec = json.loads(sys.stdin.read())
    if spec.get("core") is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {spec["core"]})
    if spec["contender"].startswith("cartq_jax"):
        import cartq_jax

        cartq_jax.configure()  # before JAX starts, as a sweep's training process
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


def child_spec(
    contender: str,
    sizes: Sequence[int],
    args: Args,
    core: int | None,
    sweep_batches: bool,
    method: str | None = None,
) -> dict:
    """What a contender's subprocess is told to do (see :func:`child_main`);
    ``method``: the :data:`METHODS` agent cartq_jax trains instead of Q-learning."""
    return {
        "contender": contender,
        "sizes": list(sizes),
        "steps": args.steps,
        "seconds": args.seconds,
        "repeats": args.repeats,
        "max_episodes": args.max_episodes,
        "core": core,
        "sweep_batches": sweep_batches,
        "method": method,
    }


def run_child(
    contender: str,
    sizes: Sequence[int],
    args: Args,
    core: int | None = None,
    sweep_batches: bool = False,
    method: str | None = None,
) -> list[dict]:
    """Run ``contender`` for ``sizes`` in a fresh Python subprocess (pinned to
    CPU ``core`` if given; ``sweep_batches``, ``method``: see :func:`cartq_jax_program`)."""
    try:
        proc = subprocess.run(
            [sys.executable, "-c", CHILD_CODE],
            input=json.dumps(child_spec(contender, sizes, args, core, sweep_batches, method)),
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


def core_shares(n: int) -> list[tuple[int, int | None]]:
    """``(agents, core)`` per process when ``n`` agents are split over this
    process's cores, one process per core (fewer if ``n`` is smaller)."""
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [None]
    k = min(len(cores), n)
    return [(n // k + (i < n % k), cores[i]) for i in range(k)]


def run_per_core(n: int, args: Args, contender: str = REFERENCE) -> dict:
    """cartq_jax as ``python -m experiments.sweep`` runs it on a CPU host: one
    process per core, pinned, one device each, the agents split between them,
    each process's share cut into the sweep's batches. The processes run at
    the same time; their rates add up. ``contender``: ``cartq_jax`` (the
    paper's Q-learning agent) or a method row (:data:`METHODS`), run the same way."""
    shares, method = core_shares(n), method_of(contender)
    with concurrent.futures.ThreadPoolExecutor(len(shares)) as pool:
        futures = [pool.submit(run_child, "cartq_jax-1device", [k], args, core, True, method) for k, core in shares]
        rows = [f.result()[0] for f in futures]
    bad = [r for r in rows if r["status"] != "ok"]
    if bad:
        return {**bad[0], "contender": contender, "agents": n}
    return combine_per_core(n, rows, contender)


def describe_kwargs(kwargs: dict[str, Any]) -> str:
    """``make_hparams`` keyword arguments in short words (numbers to 3 digits)."""

    def text(v) -> str:
        if isinstance(v, list | tuple):
            return "(" + ", ".join(text(x) for x in v) + ")"
        return format(v, ".3g") if isinstance(v, float) else repr(v)

    return ", ".join(f"{k}={text(v)}" for k, v in kwargs.items())


def describe_agent(row: dict) -> str:
    """What a cartq_jax row's processes compiled (:func:`agent_info`), in words."""
    a, sh = row.get("agent"), row.get("shapes")
    if not a or not sh:
        return ""
    features = ",".join(sh["features"]) or "none"
    return (
        f"{a['algorithm']}, n_step {a['n_step']}, lambda {a['lambda']:g}, {a['tilings']} tiling(s), "
        f"bins {a['bins']}{' (explicit edges)' if a['explicit_edges'] else ''}; compiled {sh['tables']} "
        f"table(s) x {sh['tilings']} x {sh['num_states']} states, history {sh['history']}, features {features}"
    )


def combine_per_core(n: int, rows: Sequence[dict], contender: str = REFERENCE) -> dict:
    """The ``contender`` row (cartq_jax or a method row) of ``n`` agents from
    its concurrent processes' rows."""
    split = [r["agents"] for r in rows]
    batching = ", ".join(f"{r['batches']} x {r['batch_agents']}" for r in rows)
    method = method_of(contender)
    where = (
        f"{len(rows)} pinned process(es) x 1 cpu device, agents split {split}, each share cut into "
        f"batches and run one after another (batches x agents: {batching})"
    )
    if method is not None:
        where = (
            f"as cartq_jax (batches x agents: {batching}) with make_hparams({describe_kwargs(METHODS[method])}): "
            + describe_agent(rows[0])
        )
    extra = {}
    if method is not None:
        extra = {"method_hparams": METHODS[method], "target_ratio": METHOD_TARGETS.get(method)}
    return {
        **rows[0],
        **extra,
        "contender": contender,
        "agents": n,
        "agent_steps_per_s": sum(r["agent_steps_per_s"] for r in rows),
        "compile_s": max(r["compile_s"] for r in rows),
        "peak_rss_mb": sum(r["peak_rss_mb"] for r in rows),
        "agent_steps": sum(r["agent_steps"] for r in rows),
        "episodes": sum(r["episodes"] for r in rows),
        "processes": [{k: r.get(k) for k in PROCESS_KEYS} for r in rows],
        "where": where,
        "note": f"T per process: {[r['steps'] for r in rows]}; rates of concurrent processes summed",
    }


PROCESS_KEYS = ("agents", "steps", "agent_steps_per_s", "max_episodes", "batches", "batch_agents", "note")
"""The fields of each process's own row kept in a combined cartq_jax row (``processes``)."""


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _describe(r: dict) -> str:
    if r["status"] != "ok":
        return r["status"]
    return f"{r['agent_steps_per_s'] / 1e6:.3f} M agent-steps/s (T={r['steps']}, compile {r['compile_s']:.2f} s)"


def paper_loop_estimate(results: list[dict], args: Args) -> float | None:
    """paper-loop's rate (agent-steps/s): measured in this run if it was, else
    from a short calibration run (None if it cannot run)."""
    measured = [r for r in results if r["contender"] == "paper-loop" and r["status"] == "ok"]
    if measured:
        return max(measured, key=lambda r: r["agents"])["agent_steps_per_s"]
    res = run_child("paper-loop", [1], dataclasses.replace(args, steps=1000, repeats=1))[0]
    return res["agent_steps_per_s"] if res["status"] == "ok" else None


def too_slow_rows(contender: str, sizes: Sequence[int], results: list[dict], args: Args) -> list[dict]:
    """Skipped rows for the sizes the paper loop does not run, with an estimate of their time."""
    if not sizes:
        return []
    rate = paper_loop_estimate(results, args)
    rows = []
    for n in sizes:
        ref = [r for r in results if r["contender"] == REFERENCE and r["agents"] == n and r["status"] == "ok"]
        t = ref[0]["steps"] if ref else (args.steps or MIN_STEPS)
        limit = f"runs N <= {args.paper_loop_max_agents}"
        reason = f"too slow (est. {estimate_seconds(n, t, rate):.3g} s for N={n} x T={t}; {limit})" if rate else None
        rows.append(skipped(contender, n, t, reason or f"too slow ({limit})"))
    return rows


def run_contender(contender: str, sizes: Sequence[int], args: Args) -> list[dict]:
    """Every row of ``contender`` at ``sizes``, one subprocess per size or
    per contender (``args.isolate``)."""
    groups = [list(sizes)] if args.isolate == "contender" and sizes else [[n] for n in sizes]
    rows = []
    for group in groups:
        _progress(f"running {contender} N={','.join(map(str, group))} ...")
        t0 = time.perf_counter()
        per_core = contender == REFERENCE or contender in METHOD_CONTENDERS
        got = [run_per_core(n, args, contender) for n in group] if per_core else run_child(contender, group, args)
        for r in got:
            _progress(f"  {contender} N={r['agents']}: {_describe(r)}  [{time.perf_counter() - t0:.1f} s]")
        rows.extend(got)
    return rows


def run_benchmark(args: Args) -> list[dict]:
    """Every result row of a resolved ``args``, sorted by ``N`` then contender, with ratios."""
    results: list[dict] = []
    for contender in (c for c in CONTENDERS if c in args.contenders):
        sizes = contender_sizes(contender, args)
        run_sizes = [n for n in sizes if contender != "paper-loop" or n <= args.paper_loop_max_agents]
        results.extend(run_contender(contender, run_sizes, args))
        results.extend(too_slow_rows(contender, [n for n in sizes if n not in run_sizes], results, args))
    key = {c: i for i, c in enumerate(CONTENDERS)}
    results.sort(key=lambda r: (r["agents"], key[r["contender"]]))
    add_ratios(results)
    return results


def settings(args: Args, total_s: float) -> dict[str, Any]:
    """The run's settings as recorded in the JSON."""
    return {
        "agents": sorted(set(args.agents)),
        "contenders": [c for c in CONTENDERS if c in args.contenders],
        "method_agents": sorted(set(args.method_agents)),
        "seconds": args.seconds,
        "steps": args.steps,
        "repeats": args.repeats,
        "devices": args.devices,
        "max_episodes": args.max_episodes,
        "isolate": args.isolate,
        "quick": args.quick,
        "total_s": round(total_s, 1),
    }


def print_results(results: Sequence[dict], total_s: float) -> None:
    print()
    print(format_table(results))
    notes = format_notes(results)
    if notes:
        print("where / notes:")
        print(notes)
    print(f"total {total_s:.1f} s", flush=True)


MIXED_EPISODES = 200
"""Episodes per agent of the mixed row."""


def mixed_row(seeds: int) -> dict | None:
    """The mixed row (:mod:`experiments.mixed` in a subprocess): its measurements, printed; None if it failed."""
    with tempfile.TemporaryDirectory(prefix="cartq-benchmark-mixed-") as scratch:
        path = Path(scratch) / "mixed.json"
        command = [sys.executable, "-m", "experiments.mixed", "--grid", "methods", "--seeds", str(seeds)]
        command += ["--episodes", str(MIXED_EPISODES), "--json", str(path)]
        done = subprocess.run(command, cwd=REPO_ROOT, capture_output=True, text=True)
        print(done.stdout, end="", flush=True)
        if done.returncode != 0 or not path.exists():
            print(f"mixed row failed (exit {done.returncode}): {done.stderr.strip().splitlines()[-1:]}", flush=True)
            return None
        return json.loads(path.read_text())


@_cli.entry_point
def main(argv: list[str]) -> int:
    from cartq_jax import _files

    args = parse_args(argv)
    machine = machine_info()
    print(format_machine(machine), flush=True)
    print(
        f"workload: tabular Q-learning on CartPole-v1, 11^4 bins, alpha 0.1, gamma 0.99, eps 1 - 1e-5/episode; "
        f"N in {sorted(set(args.agents))}; best of {args.repeats}; "
        + (f"T = {args.steps}" if args.steps else f"T chosen for ~{args.seconds:g} s per run"),
        flush=True,
    )
    methods = [method_of(c) for c in CONTENDERS if c in args.contenders and c in METHOD_CONTENDERS]
    if methods:
        sizes = contender_sizes(METHOD_PREFIX + methods[0], args)
        at = (
            f"at N in {sizes}" if sizes else f"not run (no N of --agents in --method-agents {list(args.method_agents)})"
        )
        print(f"methods ({METHOD_PREFIX}<name>, against cartq_jax's Q-learning): {' '.join(methods)} {at}", flush=True)
    t0 = time.perf_counter()
    results = run_benchmark(args)
    total_s = time.perf_counter() - t0
    machine["loadavg_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    machine["jax_devices"] = next(
        (r["devices"] for r in results if r["contender"] == REFERENCE and r["status"] == "ok"), None
    )
    machine["settings"] = settings(args, total_s)
    print_results(results, total_s)
    mixed = mixed_row(args.mixed) if args.mixed > 0 else None
    if args.json is not None:
        extra = {} if mixed is None else {"mixed": mixed}
        _files.write_json(args.json, json_safe({"results": results, "machine": machine, **extra}))
        print(f"wrote {args.json}")
    return 1 if any(r["status"].startswith("failed") for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
