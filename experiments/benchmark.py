"""``python -m experiments.benchmark``: throughput of tabular Q-learning on CartPole,
cartq_jax against the reference contenders, in one run on one machine.

Every contender runs the same workload: ``N`` independent agents of the seed
paper's tabular Q-learning on CartPole-v1 (11 bins per observation dimension
with the paper's bounds, α = 0.1, γ = 0.99, ε linear from 1 down by 1e-5 per
episode, a full Q-update every step, episodes truncated at 500 steps), ``T``
environment steps each. Reported per contender and ``N``: agent-steps per
second (best of ``--repeats`` timed runs), the ratio to cartq_jax at the same
``N`` (measured in the same run), compile time and peak resident memory.

Contenders (:data:`~experiments.contenders.CONTENDERS`; what each trains and
how it is timed is in :mod:`experiments.contenders`):

* ``cartq_jax``: the path ``python -m experiments.sweep`` trains on
  (:func:`cartq_jax.engine.workers.train_agents`: one pinned worker per
  usable core, the agents streamed through each worker's slots);
* ``cartq_jax:<method>``: the same with another agent, so its ratio is to
  Q-learning. They run only at the ``N`` of ``--agents`` that are also in
  ``--method-agents`` and print in a block of their own beside a target ratio
  (never asserted);
* ``cartq_jax-1device``: the engine's chunk, all agents in one batch on one device;
* ``gymnax``, ``paper-loop``, ``gymnasium-vector``, ``numba``, ``numba-parallel``
  (:mod:`experiments.peers`). The paper loop runs only up to
  ``--paper-loop-max-agents`` agents, and is reported as skipped (with an
  estimate of its time) above that.

Each contender (and, by default, each ``N``) runs in its own subprocess
(:func:`child_env`): the device count must be set before JAX starts, numba's
compile time is then real, and the peak RSS is the contender's own. The
cartq_jax processes share one persistent compilation cache for the run, so a
repeat does not compile again. ``--mixed SEEDS`` adds the mixed row: every
method row's agent and Q-learning trained as one sweep against one sweep per
configuration (:mod:`experiments.mixed`). ``--json FILE`` writes every row and
the machine atomically. No timing is asserted anywhere (``docs/performance.md``
has the measurements).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import importlib.metadata
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any

import tyro

from cartq_jax import _tables
from cartq_jax._errors import InputError
from experiments import _cli
from experiments.contenders import (
    CONTENDERS,
    METHOD_CONTENDERS,
    METHOD_TARGETS,
    MIN_STEPS,
    REFERENCE,
    RESULT_MARKER,
    estimate_seconds,
    failed,
    json_safe,
    method_of,
    skipped,
)

ISOLATE_MODES = ("size", "contender")
DEFAULT_METHOD_AGENTS = (256, 1024)

DEFAULT_AGENTS = (1, 16, 256, 1024, 4096)
QUICK_AGENTS = (1, 16)
QUICK_STEPS = 200
DEFAULT_SECONDS = 1.5
DEFAULT_REPEATS = 3
PAPER_LOOP_MAX_AGENTS = 16
DEFAULT_CHILD_TIMEOUT = 900.0
REPO_ROOT = Path(__file__).resolve().parent.parent
CHILD_CODE = "import sys; from experiments import contenders; sys.exit(contenders.child_entry())"
"""What a contender's subprocess runs (its spec comes as JSON on stdin)."""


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
    """The command line as :class:`Args`, every ``None`` default filled in
    (``--quick`` decides some) and every value checked (:class:`InputError`)."""
    args = tyro.cli(Args, args=list(argv))
    quick, chosen = args.quick, args.contenders is not None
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


def check(args: Args) -> None:
    """Raise :class:`InputError` (one line) for the first bad value of a resolved ``args``."""
    unknown = [c for c in args.contenders if c not in CONTENDERS]
    if unknown or not args.contenders:
        raise InputError(f"--contenders: unknown {' '.join(unknown) or 'none'}; choose from {' '.join(CONTENDERS)}")
    if args.isolate not in ISOLATE_MODES:
        raise InputError(f"--isolate must be one of {' '.join(ISOLATE_MODES)}, got {args.isolate}")
    at_least_one = {
        "--agents": min(args.agents),
        "--method-agents": min(args.method_agents, default=1),
        "--steps": 1 if args.steps is None else args.steps,
        "--repeats": args.repeats,
        "--devices": args.devices,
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


def contender_sizes(contender: str, args: Args) -> list[int]:
    """The ``N`` at which ``contender`` runs, ascending: every ``--agents`` value,
    or for a method row those of them in ``--method-agents``."""
    sizes = sorted(set(args.agents))
    return [n for n in sizes if n in args.method_agents] if contender in METHOD_CONTENDERS else sizes


# ------------------------------------------------------------------------ rows


def add_ratios(results: list[dict]) -> None:
    """Set ``ratio_to_cartq_jax`` in place: each ok row's rate over cartq_jax's
    at the same ``agents`` (1.0 for cartq_jax itself, None if unmeasured)."""
    ref = {r["agents"]: r["agent_steps_per_s"] for r in results if r["contender"] == REFERENCE and r["status"] == "ok"}
    for r in results:
        base, rate = ref.get(r["agents"]), r["agent_steps_per_s"]
        ok = r["status"] == "ok" and base is not None and base > 0 and math.isfinite(rate)
        r["ratio_to_cartq_jax"] = rate / base if ok else None


def _fmt(value, spec: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return format(value, spec)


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


HEADERS = ("contender", "N", "T", "agent-steps/s (M)", "× vs cartq_jax", "compile s", "peak RSS MB", "status")
METHODS_TITLE = (
    "methods: cartq_jax with another agent (make_hparams of METHODS), run exactly as the cartq_jax row; "
    "× = rate / cartq_jax's Q-learning rate at the same N in this run"
)


def format_table(results: Sequence[dict]) -> str:
    """The results as Markdown tables (:func:`cartq_jax._tables.markdown`), one
    row per (contender, N): the main contenders, then, if any ran, the method
    rows in a block of their own, whose ratio is to Q-learning beside each target."""
    lines = _tables.markdown(
        HEADERS, [_cells(r) for r in results if r["contender"] not in METHOD_CONTENDERS], "lrrrrrrl"
    )
    methods = [r for r in results if r["contender"] in METHOD_CONTENDERS]
    if methods:
        headers = ("method", *HEADERS[1:4], "× vs Q-learning", "target", *HEADERS[5:])
        rows = [[*c[:5], format_target(r), *c[5:]] for r, c in ((r, _cells(r)) for r in methods)]
        lines += ["", METHODS_TITLE, "", *_tables.markdown(headers, rows, "lrrrrlrrl")]
        ref = {r["agents"] for r in results if r["contender"] == REFERENCE and r["status"] == "ok"}
        unmatched = sorted({r["agents"] for r in methods} - ref)
        if unmatched:
            at = " ".join(map(str, unmatched))
            lines.append(f"(no cartq_jax row at N = {at}: no ratio there; add cartq_jax to --contenders)")
    return "\n".join(lines)


def format_notes(results: Sequence[dict]) -> str:
    """One line per contender that ran, where it ran, then every row's note."""
    where = {r["contender"]: r.get("where") for r in results if r["status"] == "ok"}
    lines = [f"  {name}: {w}" for name, w in where.items() if w]
    return "\n".join(lines + [f"  {r['contender']} N={r['agents']}: {r['note']}" for r in results if r.get("note")])


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def _proc_field(path: str, prefix: str) -> str | None:
    """The text after ``prefix`` on the first line of ``path`` that starts with it (None: none, or no file)."""
    with contextlib.suppress(OSError):
        for line in Path(path).read_text().splitlines():
            if line.lower().startswith(prefix.lower()):
                return line[len(prefix) :].strip(" :\t")
    return None


def machine_info() -> dict[str, Any]:
    """The machine and software the benchmark ran on (no jax import)."""
    mem_kb = _proc_field("/proc/meminfo", "MemTotal")
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return {
        "cpu_model": _proc_field("/proc/cpuinfo", "model name") or platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "usable_cores": usable,
        "mem_total_gb": round(int(mem_kb.split()[0]) / 2**20, 1) if mem_kb else None,
        "platform": platform.platform(),
        "python": platform.python_version(),
        **{d: _version(d) for d in ("jax", "jaxlib", "numpy", "numba", "gymnasium", "gymnax")},
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "loadavg_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }


def format_machine(m: dict[str, Any]) -> str:
    versions = ", ".join(
        f"{k} {m[k]}" for k in ("python", "jax", "jaxlib", "numpy", "numba", "gymnasium", "gymnax") if m[k]
    )
    load = m.get("loadavg_start")
    return "\n".join(
        [
            f"machine: {m['cpu_model']}, {m['cores']} cores ({m['usable_cores']} usable), {m['mem_total_gb']} GB RAM",
            f"         {m['platform']}",
            f"software: {versions}",
            f"date: {m['date']}" + (f", load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}" if load else ""),
        ]
    )


def child_env(contender: str, devices: int, cache: str | None = None) -> dict[str, str]:
    """Environment of a contender's subprocess: the repository on the path,
    and ``XLA_FLAGS`` as this process has them less any CPU device count and
    less the small-loop flag (:data:`cartq_jax.engine.xla_cpu.SMALL_LOOP_FLAG`), then:

    * cartq_jax: nothing more; the child calls :func:`cartq_jax.configure`
      itself, as the sweep's processes do, and with ``cache`` its workers share
      that persistent compilation cache (repeats do not compile again);
    * gymnax: ``devices`` CPU devices (the count in ``XLA_FLAGS``, if one is
      there) and XLA's own loop compilation, as its users run it;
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
    if cache is not None and contender.startswith("cartq_jax"):
        env.update(JAX_COMPILATION_CACHE_DIR=cache, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    return env


# ------------------------------------------------------------- parent side


def run_child(contender: str, sizes: Sequence[int], args: Args, cache: str | None = None) -> list[dict]:
    """Run ``contender`` at ``sizes`` in a fresh Python subprocess; its rows."""
    spec = {"contender": contender, "sizes": list(sizes), "steps": args.steps, "seconds": args.seconds}
    spec["repeats"] = args.repeats
    try:
        proc = subprocess.run(
            [sys.executable, "-c", CHILD_CODE],
            input=json.dumps(spec),
            capture_output=True,
            text=True,
            cwd=REPO_ROOT,
            env=child_env(contender, args.devices, cache),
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


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def too_slow_rows(contender: str, sizes: Sequence[int], results: list[dict], args: Args) -> list[dict]:
    """Skipped rows for the sizes the paper loop does not run, with an estimate
    of their time from its rate in this run (or from a short calibration run)."""
    if not sizes:
        return []
    measured = [r for r in results if r["contender"] == "paper-loop" and r["status"] == "ok"]
    if not measured:
        measured = run_child("paper-loop", [1], dataclasses.replace(args, steps=1000, repeats=1))
    rate = max(measured, key=lambda r: r["agents"])["agent_steps_per_s"]
    rows, limit = [], f"runs N <= {args.paper_loop_max_agents}"
    for n in sizes:
        ref = [r for r in results if r["contender"] == REFERENCE and r["agents"] == n and r["status"] == "ok"]
        t = ref[0]["steps"] if ref else (args.steps or MIN_STEPS)
        reason = f"too slow (est. {estimate_seconds(n, t, rate):.3g} s for N={n} x T={t}; {limit})" if rate else None
        rows.append(skipped(contender, n, t, reason or f"too slow ({limit})"))
    return rows


def run_benchmark(args: Args, cache: str | None = None) -> list[dict]:
    """Every result row of a resolved ``args``, sorted by ``N`` then contender, with ratios."""
    results: list[dict] = []
    for contender in (c for c in CONTENDERS if c in args.contenders):
        sizes = contender_sizes(contender, args)
        run_sizes = [n for n in sizes if contender != "paper-loop" or n <= args.paper_loop_max_agents]
        groups = [run_sizes] if args.isolate == "contender" and run_sizes else [[n] for n in run_sizes]
        for group in groups:
            _progress(f"running {contender} N={','.join(map(str, group))} ...")
            t0 = time.perf_counter()
            for r in run_child(contender, group, args, cache):
                rate = (
                    ""
                    if r["status"] != "ok"
                    else f"{r['agent_steps_per_s'] / 1e6:.3f} M agent-steps/s, T={r['steps']}, "
                )
                _progress(f"  {contender} N={r['agents']}: {rate}{r['status']}  [{time.perf_counter() - t0:.1f} s]")
                results.append(r)
        results.extend(too_slow_rows(contender, [n for n in sizes if n not in run_sizes], results, args))
    order = {c: i for i, c in enumerate(CONTENDERS)}
    results.sort(key=lambda r: (r["agents"], order[r["contender"]]))
    add_ratios(results)
    return results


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
    t_text = f"T = {args.steps}" if args.steps else f"T chosen for ~{args.seconds:g} s per run"
    print(
        "workload: tabular Q-learning on CartPole-v1, 11^4 bins, alpha 0.1, gamma 0.99, eps 1 - 1e-5/episode; "
        f"N in {sorted(set(args.agents))}; best of {args.repeats}; {t_text}",
        flush=True,
    )
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="cartq-benchmark-cache-") as cache:
        results = run_benchmark(args, cache)
    total_s = time.perf_counter() - t0
    machine["loadavg_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    machine["settings"] = {
        **{k: v for k, v in dataclasses.asdict(args).items() if k not in ("json", "child_timeout", "mixed")},
        "agents": sorted(set(args.agents)),
        "contenders": [c for c in CONTENDERS if c in args.contenders],
        "method_agents": sorted(set(args.method_agents)),
        "total_s": round(total_s, 1),
    }
    print()
    print(format_table(results))
    notes = format_notes(results)
    if notes:
        print("where / notes:")
        print(notes)
    print(f"total {total_s:.1f} s", flush=True)
    mixed = mixed_row(args.mixed) if args.mixed > 0 else None
    if args.json is not None:
        extra = {} if mixed is None else {"mixed": mixed}
        _files.write_json(args.json, json_safe({"results": results, "machine": machine, **extra}))
        print(f"wrote {args.json}")
    return 1 if any(r["status"].startswith("failed") for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
