"""The contenders of ``python -m experiments.benchmark``, each as it runs in its
own subprocess: what it trains, how ``T`` is chosen, how it is timed.

A contender's :class:`Workload` trains ``N`` fresh agents of the seed paper's
tabular Q-learning (or a method row's agent) for ``T`` steps each and times
it (:class:`Run`). :func:`measure` chooses ``T`` (:func:`calibrate`: a pilot
repeated by :meth:`timeit.Timer.autorange`, then one correction from the first
timed run), times ``--repeats`` runs and returns the result row;
:func:`child_entry` is the subprocess's entry point. The JAX contenders'
per-episode records hold every episode ``T`` steps can end (:func:`episodes_for`).
Importing this module starts no JAX backend and imports no peer's package.
"""

from __future__ import annotations

import dataclasses
import json
import math
import resource
import sys
import tempfile
import time
import timeit
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cartq_jax._errors import InputError
from cartq_jax.discretize import BOXES_162_EDGES

if TYPE_CHECKING:
    import numpy as np

    from cartq_jax.hparams import HParams, Shapes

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
"""The method rows: ``cartq_jax:<name>`` trains ``make_hparams(**METHODS[name])``
exactly as the ``cartq_jax`` row trains the paper's agent."""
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
"""Every contender, in the order they run and are listed (the method rows
right after the ``cartq_jax`` row they are compared with)."""
STREAMED_CONTENDERS = ("cartq_jax", *METHOD_CONTENDERS)
"""The contenders trained as a sweep trains (:func:`streamed_workload`)."""
SLOW_CONTENDERS = ("paper-loop", "gymnasium-vector")
REFERENCE = "cartq_jax"

CORRECT_FACTOR = 2.0
"""A first timed run this many times off ``--seconds`` re-chooses ``T`` from itself (once)."""
MIN_STEPS = 200
"""Fewest steps per agent of a timed run (a few episodes at least)."""
STREAMED_MIN_STEPS = 10_000
"""Fewest steps per agent of a timed run of a streamed row: the sweep's default
``[run] chunk_steps``, so that an agent's slot is not refilled every few steps,
as it never is in a sweep."""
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
"""Agent-steps of one pilot run (at least :data:`MIN_STEPS` per agent)."""
SEED = 0
RESULT_MARKER = "BENCHMARK_RESULT "


def method_of(contender: str) -> str | None:
    """The :data:`METHODS` name of a method contender, None for any other."""
    return contender[len(METHOD_PREFIX) :] if contender in METHOD_CONTENDERS else None


def round_significant(x: float, digits: int = 2) -> int:
    """``x`` rounded to ``digits`` significant digits, as an int (0 for x < 0.5)."""
    if not math.isfinite(x) or x < 0.5:
        return 0
    scale = 10 ** max(0, math.floor(math.log10(x)) + 1 - digits)
    return int(round(x / scale) * scale)


def choose_steps(
    rate: float, agents: int, seconds: float, *, min_steps: int = MIN_STEPS, max_steps: int = MAX_STEPS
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


def step_limits(contender: str) -> tuple[int, int]:
    """``(min_steps, max_steps)`` per agent of a timed run of ``contender``;
    the streamed rows train at least one of the sweep's chunks per agent."""
    if contender in STREAMED_CONTENDERS:
        return STREAMED_MIN_STEPS, MAX_STEPS
    return MIN_STEPS, SLOW_MAX_STEPS if contender in SLOW_CONTENDERS else MAX_STEPS


def pilot_steps(contender: str, agents: int) -> int:
    """Steps per agent of the pilot run that estimates ``contender``'s rate."""
    lo, hi = step_limits(contender)
    return min(hi, max(lo, PILOT_AGENT_STEPS // agents))


def corrected_steps(steps: int, elapsed: float, seconds: float, limits: tuple[int, int]) -> int | None:
    """A better ``steps`` when a run of ``steps`` steps took ``elapsed`` s, more
    than :data:`CORRECT_FACTOR` x off the ``seconds`` target; None if it was
    close enough or the limits block the correction."""
    if not elapsed > 0 or seconds / CORRECT_FACTOR <= elapsed <= seconds * CORRECT_FACTOR:
        return None
    better = choose_steps(steps / elapsed, 1, seconds, min_steps=limits[0], max_steps=limits[1])
    return None if better == steps else better


def episodes_for(steps: int) -> int:
    """Per-episode records that ``steps`` steps cannot fill (see :data:`STEPS_PER_EPISODE_BOUND`)."""
    return steps // STEPS_PER_EPISODE_BOUND + EPISODES_MARGIN


def estimate_seconds(agents: int, steps: int, rate: float) -> float:
    """Seconds to run ``agents * steps`` agent-steps at ``rate`` agent-steps/s."""
    return agents * steps / rate if rate > 0 else math.inf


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
    return {**skipped(contender, agents, None, ""), "status": f"failed: {reason}"}


def json_safe(value: Any) -> Any:
    """``value`` with non-finite floats replaced by None (strict JSON)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


@dataclasses.dataclass(frozen=True)
class Run:
    """One timed run, totals over the agents (per agent where a contender reports them).

    Attributes:
        seconds: Time of the run, s.
        steps: Environment steps, shape (agents,) or (1,) (a total).
        episodes: Episodes finished, shape like ``steps``.
        return_sum: Sum of the finished episodes' returns.
        compile_s: Compiling that this run did, s (left out of ``seconds``).
    """

    seconds: float
    steps: np.ndarray
    episodes: np.ndarray
    return_sum: float
    compile_s: float = 0.0

    @property
    def rate(self) -> float:
        """Agent-steps per second."""
        return float(self.steps.sum()) / self.seconds if self.seconds > 0 else math.inf


@dataclasses.dataclass(frozen=True)
class Workload:
    """A contender's ``N`` agents for ``T`` steps, built (and, for JAX, compiled).

    Attributes:
        run: Trains fresh agents (fresh workers, for ``cartq_jax``) and times it.
        compile_s: Compiling done when it was built, s.
        info: Result fields that describe what ran (devices, slots, agent, shapes).
    """

    run: Callable[[], Run]
    compile_s: float = 0.0
    info: dict[str, Any] = dataclasses.field(default_factory=dict)


def _peak_rss_mb(who: int = resource.RUSAGE_SELF) -> float:
    rss = resource.getrusage(who).ru_maxrss  # KiB on Linux, bytes on macOS
    return rss / (2**20 if sys.platform == "darwin" else 2**10)


def method_hparams(method: str | None, steps: int, **budget: int) -> HParams:
    """One agent's :class:`cartq_jax.HParams`: the paper's Q-learning agent
    (``method`` None) or ``METHODS[method]``, records for :func:`episodes_for`
    ``steps``, checked by :func:`cartq_jax.validate`."""
    import cartq_jax

    if method is not None and method not in METHODS:
        raise InputError(f"unknown method {method}; choose from {' '.join(METHODS)}")
    hp = cartq_jax.make_hparams(max_episodes=episodes_for(steps), **budget, **METHODS.get(method, {}))
    cartq_jax.validate(hp)
    return hp


def agent_info(hparams: HParams, shapes: Shapes) -> dict[str, Any]:
    """What a cartq_jax run trained, read back from its stacked ``hparams``
    (first agent) and the ``shapes`` it compiled."""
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


def _train_keys(agents: int) -> tuple[np.ndarray, np.ndarray]:
    """The agents' training keys as a sweep of one configuration with ``agents`` seeds has them."""
    from cartq_jax.sweep import agents as agents_lib

    return agents_lib.key_data(SEED, 1, agents)


def streamed_workload(agents: int, steps: int, method: str | None = None) -> Workload:
    """``agents`` agents trained as a sweep trains them (:func:`cartq_jax.engine.workers.train_agents`,
    one pinned worker per usable core, at most one per agent), each to a budget of ``steps`` steps."""
    import numpy as np

    import cartq_jax
    from cartq_jax.engine import workers as workers_lib
    from cartq_jax.engine.batches import Settings
    from cartq_jax.sweep import config, folder

    run = config.RunConfig()
    settings = Settings(min(run.chunk_steps, steps), checkpoint_seconds=1e9, eval_episodes=0, keep_q_tables=False)
    hparams = [method_hparams(method, steps, total_steps=steps)] * agents
    workers = min(folder.default_workers(), agents)
    info = {"workers": workers, "method": method}

    def train() -> Run:
        with tempfile.TemporaryDirectory(prefix="cartq-benchmark-") as scratch:
            results, timings, shapes = workers_lib.train_agents(
                hparams,
                _train_keys(agents),
                settings,
                Path(scratch),
                window=run.window,
                memory_budget_bytes=int(folder.DEFAULT_MEMORY_BUDGET_MB * 2**20),
                resume=False,
                workers=workers,
            )
        info.update(slots_per_worker=timings.batch_size, **agent_info(cartq_jax.stack(hparams[:1]), shapes))
        return_sum = float(np.nansum(results.returns))
        return Run(timings.train_s, results.steps, results.episodes, return_sum, timings.compile_s)

    return Workload(train, info=info)


def one_device_workload(agents: int, steps: int) -> Workload:
    """The engine's chunk of ``steps`` steps, all ``agents`` in one batch on
    this process's first device, padded with copies of the last agent to the
    engine's minimum."""
    import jax
    import numpy as np

    import cartq_jax
    from cartq_jax.engine import step
    from cartq_jax.hparams import take

    stacked = cartq_jax.stack([method_hparams(None, steps)] * agents)
    shapes = cartq_jax.Shapes.for_batch(stacked)
    size = max(agents, step.min_agents_per_device(shapes))
    rows = np.minimum(np.arange(size), agents - 1)
    hp, key_data = jax.device_put(take(stacked, rows)), _train_keys(agents)[0][rows]
    program = step.chunk_program(shapes, steps)

    def init():
        return step.init_batch(jax.random.wrap_key_data(key_data), hp, shapes)

    t0 = time.perf_counter()
    compiled = step.compile_chunk(program, init(), hp, size)
    compile_s = time.perf_counter() - t0

    def train() -> Run:
        state = jax.block_until_ready(init())
        t0 = time.perf_counter()
        state = jax.block_until_ready(compiled(state, hp))
        seconds = time.perf_counter() - t0
        ep = np.asarray(state.episode)[:agents]
        return Run(seconds, np.asarray(state.step)[:agents], ep, float(np.nansum(np.asarray(state.returns)[:agents])))

    return Workload(train, compile_s, {"devices": 1, "batch_agents": size, **agent_info(stacked, shapes)})


def peer_workload(contender: str, agents: int, steps: int) -> Workload:
    """A peer of :mod:`experiments.peers`: every run starts afresh (numba compiles in its first)."""
    import numpy as np

    from experiments import peers

    def train() -> Run:
        res = peers.CONTENDER_FUNCS[contender](agents, steps, SEED)
        episodes = np.asarray([res["episodes"]])
        return Run(
            res["seconds"],
            np.asarray([res["agent_steps"]]),
            episodes,
            res["mean_return"] * res["episodes"],
            res["compile_s"],
        )

    return Workload(train)


def workload(contender: str, agents: int, steps: int) -> Workload:
    """``contender``'s :class:`Workload` of ``agents`` agents for ``steps`` steps."""
    if contender in STREAMED_CONTENDERS:
        return streamed_workload(agents, steps, method_of(contender))
    if contender == "cartq_jax-1device":
        return one_device_workload(agents, steps)
    return peer_workload(contender, agents, steps)


def calibrate(contender: str, agents: int, seconds: float) -> tuple[int, list[Run]]:
    """``T`` for a run of about ``seconds``, from a pilot of :func:`pilot_steps`
    repeated by :meth:`timeit.Timer.autorange` (until 0.2 s) at its own rate,
    and the pilot's runs."""
    pilot, runs = workload(contender, agents, pilot_steps(contender, agents)), []
    timeit.Timer(lambda: runs.append(pilot.run())).autorange()
    rate = sum(float(r.steps.sum()) for r in runs) / sum(r.seconds for r in runs)
    lo, hi = step_limits(contender)
    return choose_steps(rate, agents, seconds, min_steps=lo, max_steps=hi), runs


def measure(contender: str, agents: int, spec: dict) -> dict:
    """One contender at one ``N``: ``T`` (``spec["steps"]``, or :func:`calibrate`),
    ``spec["repeats"]`` timed runs, the result row: the best run's rate, and
    the timed program's compiling (a peer's: the most that one run did)."""
    fixed, seconds = spec["steps"], spec["seconds"]
    t, pilot = (fixed, []) if fixed is not None else calibrate(contender, agents, seconds)
    built = workload(contender, agents, t)
    runs = [built.run()]
    better = None if fixed is not None else corrected_steps(t, runs[0].seconds, seconds, step_limits(contender))
    if better is not None:
        t, built = better, workload(contender, agents, better)
        runs = [built.run()]
    runs += [built.run() for _ in range(spec["repeats"] - 1)]
    last, method = runs[-1], method_of(contender)
    episodes = int(last.episodes.sum())
    row = {
        "contender": contender,
        "agents": agents,
        "steps": int(t),
        "agent_steps_per_s": max(r.rate for r in runs),
        "compile_s": built.compile_s + max(r.compile_s for r in [*pilot, *runs]),
        "peak_rss_mb": _peak_rss_mb() + _peak_rss_mb(resource.RUSAGE_CHILDREN) * built.info.get("workers", 0),
        "ratio_to_cartq_jax": None,
        "status": "ok",
        "repeats_s": [r.seconds for r in runs],
        "agent_steps": int(last.steps.sum()),
        "episodes": episodes,
        "mean_return": last.return_sum / episodes if episodes else math.nan,
        "note": f"T capped at {t}" if fixed is None and t >= step_limits(contender)[1] else None,
        **built.info,
    }
    if method is not None:
        row.update(method_hparams=METHODS[method], target_ratio=METHOD_TARGETS.get(method))
    return row


def _unavailable(contender: str, agents: int, steps: int | None, reason: str) -> dict:
    """The row of a contender that cannot run: skipped if its package is not
    installed, failed if it is installed but does not import."""
    from experiments import peers

    if reason.endswith(peers.NOT_INSTALLED):
        return skipped(contender, agents, steps, reason)
    return failed(contender, agents, reason)


WHERE = {
    "cartq_jax": "the sweep's path: train_agents, {workers} pinned worker(s) x 1 cpu device x {slots_per_worker} slots",
    "cartq_jax-1device": "1 cpu device, cartq_jax.engine's chunk_program compiled by compile_chunk, one batch",
    "gymnax": "{devices} cpu device(s), shard_map over agents, gymnax CartPole-v1 + cartq_jax agent, XLA defaults",
    "paper-loop": "1 thread, agents one after another (Python + gymnasium)",
    "gymnasium-vector": "1 thread, gymnasium CartPoleVectorEnv + NumPy Q-update",
    "numba": "1 thread, @njit",
    "numba-parallel": "{threads} numba threads, prange over agents",
}


def where(row: dict) -> str:
    """Where a row's contender ran, in words (a method row: its agent and what it compiled)."""
    method = method_of(row["contender"])
    if method is None:
        counts = {}
        if row["contender"] == "numba-parallel":
            import numba

            counts["threads"] = numba.get_num_threads()
        if row["contender"] == "gymnax":
            import jax

            counts["devices"] = jax.device_count()
        return WHERE[row["contender"]].format_map({**row, **counts})
    a, sh = row["agent"], row["shapes"]
    return (
        f"as cartq_jax, make_hparams({', '.join(f'{k}={v!r}' for k, v in METHODS[method].items())}): {a['algorithm']}, "
        f"n_step {a['n_step']}, lambda {a['lambda']:g}, {a['tilings']} tiling(s), bins {a['bins']}; compiled "
        f"{sh['tables']} table(s) x {sh['tilings']} x {sh['num_states']} states, history {sh['history']}, "
        f"features {','.join(sh['features']) or 'none'}"
    )


def child_main(spec: dict) -> list[dict]:
    """Run one contender over ``spec["sizes"]`` in this process."""
    from experiments import peers

    contender = spec["contender"]
    problem = peers.import_problem(peers.MODULES.get(contender, "cartq_jax"))
    if problem is not None:
        return [_unavailable(contender, n, spec["steps"], problem) for n in spec["sizes"]]
    rows = [measure(contender, n, spec) for n in spec["sizes"]]
    for i, row in enumerate(rows):
        row["where"] = where(row)
        if contender.startswith("numba") and i > 0:
            row["note"] = "; ".join(filter(None, [row["note"], "compiled earlier in this process"]))
    return rows


def child_entry() -> int:
    """A contender's subprocess: its spec (JSON) on stdin, its result rows as
    one JSON line after :data:`RESULT_MARKER` on stdout."""
    spec = json.loads(sys.stdin.read())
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
