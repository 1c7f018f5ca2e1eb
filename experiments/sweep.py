"""``python -m experiments.sweep``: a hyperparameter grid x seeds of tabular
Q-learning agents on CartPole, trained as one compiled program per batch.

With no arguments it runs the embedded default grid
(``experiments/configs/default.toml``) and writes a results folder that it
names on screen. ``--help`` documents every option; ``--run.FIELD`` overrides
any ``[run]`` field of the grid file.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import shutil
import sys
import time
from pathlib import Path

import tyro

from experiments import config as config_lib
from experiments import distributed, io, xla_cpu
from experiments.config import ConfigError, RunConfig, SweepConfig
from experiments.distributed import DistributedError

EXIT_BAD_INPUT = 2


@dataclasses.dataclass(frozen=True)
class Args:
    """Run a sweep of tabular Q-learning agents on CartPole (grid x seeds)."""

    config: Path | None = None
    """TOML grid file; default: the embedded experiments/configs/default.toml."""
    out: Path | None = None
    """Results folder; default: results/<grid name>-<UTC date-time>."""
    seeds: int | None = None
    """Seeds per configuration (shortcut for --run.seeds)."""
    resume: bool = False
    """Continue the run in --out from its last checkpoint (its saved config.toml is used)."""
    overwrite: bool = False
    """Replace the results already in --out."""
    memory_budget_mb: float = 2048.0
    """Device memory for one batch's training state, MiB; larger sweeps run in several batches."""
    workers: int | None = None
    """Training processes, each pinned to its own CPU core; default: one per core on a CPU host, 1 elsewhere."""
    devices: int | None = None
    """CPU devices per training process, agents sharded over them with jax.sharding; default 1."""
    progress: bool = True
    """Show a progress bar on stderr."""
    compile_cache: Path | None = None
    """Folder of JAX's persistent compilation cache, which later runs of the same programs load instead of
    compiling; default: $JAX_COMPILATION_CACHE_DIR, else $XDG_CACHE_HOME/cartq_jax/jax (~/.cache/...)."""
    no_compile_cache: bool = False
    """Compile every program afresh and write no compilation cache."""
    coordinator_address: str | None = None
    """Multi-process run (jax.distributed): HOST:PORT of process 0; default: $JAX_COORDINATOR_ADDRESS."""
    num_processes: int | None = None
    """Processes in a multi-process run; default: $JAX_NUM_PROCESSES, or detected on SLURM / Open MPI."""
    process_id: int | None = None
    """This process's index in [0, --num-processes); default: $JAX_PROCESS_ID, or detected."""
    run: RunConfig = dataclasses.field(default_factory=RunConfig)
    """[run] settings; defaults come from the grid file."""


class BadInput(Exception):
    """Input that stops the run with one line and exit code 2."""


def _preparse_config(argv: list[str]) -> Path | None:
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--config", type=Path, default=None)
    known, _ = parser.parse_known_args(argv)
    return known.config


def parse_args(argv: list[str], preset: str = "default", description: str = __doc__) -> tuple[Args, SweepConfig]:
    """Parse the command line; the grid file (default: ``preset``) supplies the
    ``--run.*`` defaults."""
    path = _preparse_config(argv)
    file_config = config_lib.load_config(path) if path else config_lib.load_preset(preset)
    args = tyro.cli(Args, args=argv, default=Args(config=path, run=file_config.run), description=description)
    overrides = dataclasses.asdict(args.run)
    if args.seeds is not None:
        overrides["seeds"] = args.seeds
    return args, config_lib.with_run_overrides(file_config, **overrides)


def _holds_results(out: Path) -> bool:
    return out.exists() and any((out / n).exists() for n in (*io.RESULT_FILES, io.CHECKPOINT_DIR))


def resolve_output(args: Args, config: SweepConfig, name: str) -> tuple[Path, SweepConfig]:
    """Choose and check the results folder (writes nothing)."""
    if args.resume:
        if args.out is None:
            raise BadInput("--resume needs --out DIR, the results folder of the run to continue")
        saved = args.out / "config.toml"
        if not saved.exists():
            raise BadInput(f"{args.out}: nothing to resume (no config.toml)")
        return args.out, config_lib.load_config(saved)
    out = args.out or Path("results") / f"{name}-{datetime.datetime.now(datetime.UTC):%Y%m%d-%H%M%S}"
    if out.exists() and not out.is_dir():
        raise BadInput(f"{out}: exists and is not a folder")
    if _holds_results(out) and not args.overwrite:
        raise BadInput(f"{out}: already holds results; pass --resume to continue or --overwrite to replace")
    return out, config


def init_output(args: Args, out: Path, config: SweepConfig) -> None:
    """Clear replaced results (``--overwrite``) and save the resolved config."""
    if args.resume:
        return
    for fname in io.RESULT_FILES:
        (out / fname).unlink(missing_ok=True)
    for folder in ("plots", io.CHECKPOINT_DIR):
        shutil.rmtree(out / folder, ignore_errors=True)
    io.write_text(out / "config.toml", config_lib.to_toml(config))


def set_device_count(devices: int | None) -> None:
    """Set ``XLA_FLAGS`` before jax starts: ``devices`` CPU devices, and whole
    training loops compiled as one function (:mod:`experiments.xla_cpu`)."""
    count = 1 if devices is None else devices
    if count < 1:
        raise BadInput(f"--devices must be >= 1, got {count}")
    if "jax" in sys.modules:
        return  # already initialised (e.g. called from Python); use its devices
    flags = xla_cpu.with_small_loops(os.environ.get("XLA_FLAGS", ""))
    if "xla_force_host_platform_device_count" not in flags:
        flags = f"{flags} --xla_force_host_platform_device_count={count}".strip()
    os.environ["XLA_FLAGS"] = flags


def compile_cache_dir(args: Args, environ=os.environ) -> Path | None:
    """The persistent compilation cache folder ``args`` ask for (None: no cache)."""
    if args.no_compile_cache:
        return None
    if args.compile_cache is not None:
        return args.compile_cache
    if environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(environ["JAX_COMPILATION_CACHE_DIR"])
    cache_home = Path(environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache_home / "cartq_jax" / "jax"


def set_compile_cache(folder: Path | None) -> None:
    """Point JAX's persistent compilation cache at ``folder`` (None: off) for
    this process and the training processes it starts. Cached programs are the
    same executables (the key covers the program, the compiler options and
    ``XLA_FLAGS``), so results do not change; a run of the default sweep
    compiled in 1.8 s from the cache against 6.3 s without."""
    if folder is None:
        os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
    else:
        folder = folder.expanduser()
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise BadInput(f"--compile-cache {folder}: cannot be used as a folder ({e.strerror})") from None
        os.environ["JAX_COMPILATION_CACHE_DIR"] = str(folder)
        # The training chunks compile in 1-2 s, JAX's default floor for caching.
        os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    if "jax" in sys.modules:  # already initialised (e.g. called from Python)
        import jax

        jax.config.update("jax_compilation_cache_dir", os.environ.get("JAX_COMPILATION_CACHE_DIR"))
        jax.config.update(
            "jax_persistent_cache_min_compile_time_secs",
            float(os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")),
        )


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def build_agents(config: SweepConfig, memory_budget_bytes: int):
    """Expanded configurations and per-agent hyperparameters, validated with
    errors that name the grid axis and entry."""
    import jax

    import cartq_jax as cq
    from experiments.runner import BudgetError, hparams_for, plan_batch_size

    configs = config_lib.expand(config)
    limit = min(cq.hparams.MAX_TABLE_BYTES, memory_budget_bytes)
    per_config = []
    for c in configs:
        hp = hparams_for(c, config.run)
        try:
            cq.validate(hp, max_table_bytes=limit)
        except ValueError as exc:
            raise BadInput(f"{config.source}: {_locate(config, c, str(exc))}") from None
        per_config.append(hp)
    agents = [hp for hp in per_config for _ in range(config.run.seeds)]
    shapes = cq.Shapes.for_batch(cq.stack(per_config), window=config.run.window)
    try:
        plan_batch_size(len(agents), shapes.bytes_per_agent(), memory_budget_bytes, jax.device_count())
    except BudgetError as exc:
        raise BadInput(str(exc)) from None
    return configs, agents


def _locate(config: SweepConfig, values: dict, message: str) -> str:
    field = message.split(" ", 1)[0].split(".")
    axis = field[1] if field[0] == "env" and len(field) > 1 else field[0]
    if axis in ("bins", "bounds"):
        axis, value = "discretizer", {"bins": values["bins"], "bounds": values["bounds"]}
    elif axis in config.grid:
        value = values[axis]
    else:
        return message
    index = config.grid[axis].index(value) if value in config.grid[axis] else 0
    return f"grid.{axis}[{index}]: {message}"


def _budget_bytes(args: Args) -> int:
    return int(args.memory_budget_mb * 2**20)


def prepare(args: Args, config: SweepConfig, name: str):
    """Check everything and initialise the results folder: ``(out, config,
    configs, agents, budget)``. Raises ConfigError or BadInput."""
    if args.workers is not None and args.workers < 1:
        raise BadInput(f"--workers must be >= 1, got {args.workers}")
    if args.memory_budget_mb <= 0:
        raise BadInput(f"--memory-budget-mb must be > 0, got {args.memory_budget_mb}")
    budget = _budget_bytes(args)
    out, config = resolve_output(args, config, name)
    configs, agents = build_agents(config, budget)
    init_output(args, out, config)
    return out, config, configs, agents, budget


def is_complete(out: Path) -> bool:
    """Whether a results folder holds a finished run."""
    return (out / "metadata.json").exists() and not (out / io.CHECKPOINT_DIR).exists()


def cluster_of(args: Args) -> distributed.Cluster:
    """The run's processes from the flags or the environment; raises BadInput."""
    try:
        cluster = distributed.resolve(args.coordinator_address, args.num_processes, args.process_id)
    except DistributedError as exc:
        raise BadInput(str(exc)) from None
    if cluster.multi_process and args.workers not in (None, 1):
        raise BadInput("--workers must be 1 in a multi-process run: every process is one worker")
    return cluster


def join_cluster(cluster: distributed.Cluster) -> None:
    """``jax.distributed.initialize`` for a multi-process run; raises BadInput."""
    try:
        distributed.initialize(cluster)
    except Exception as exc:  # JAX raises several types here; report one line
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise BadInput(f"cannot join the run at {cluster.coordinator_address}: {reason}") from None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        args, config = parse_args(argv)
        cluster = cluster_of(args)
        # Before anything imports jax: expose the CPU cores as devices.
        set_device_count(args.devices)
        set_compile_cache(compile_cache_dir(args))
        join_cluster(cluster)
        name = args.config.stem if args.config else "default"
        out, config, configs, agents, budget = prepare_everywhere(args, config, name)
    except (ConfigError, BadInput) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if distributed.agree(args.resume and is_complete(out)):
        print(f"{out}: already complete; nothing to resume", file=sys.stderr)
        return 0
    return run_sweep(args, config, out, configs, agents, budget)


def prepare_everywhere(args: Args, config: SweepConfig, name: str):
    """:func:`prepare` on process 0, which owns the results folder; in a
    multi-process run the others receive its folder and resolved config (or
    its error), so every process trains the same agents."""
    if not distributed.multi_process():
        return prepare(args, config, name)
    prepared, message = None, {}
    if distributed.is_coordinator():
        try:
            prepared = prepare(args, config, name)
            message = {"out": str(prepared[0]), "config": config_lib.to_toml(prepared[1]), "source": config.source}
        except (ConfigError, BadInput) as exc:
            message = {"error": str(exc)}
    message = json.loads(distributed.broadcast_text(json.dumps(message)))
    if "error" in message:
        raise BadInput(message["error"] if distributed.is_coordinator() else f"process 0: {message['error']}")
    if prepared is not None:
        return prepared
    config = config_lib.parse_config(message["config"], message["source"])
    budget = _budget_bytes(args)
    configs, agents = build_agents(config, budget)
    return Path(message["out"]), config, configs, agents, budget


def run_sweep(args: Args, config: SweepConfig, out: Path, configs, agents, budget: int) -> int:
    """Train, evaluate and write every output file of a prepared sweep."""
    import jax

    from experiments import results as results_lib
    from experiments import runner

    run = config.run
    if distributed.multi_process():
        workers = 1
        layout = f"process {jax.process_index()} of {jax.process_count()}, {jax.device_count()} devices in all"
    else:
        workers = args.workers or (_cores() if jax.default_backend() == "cpu" else 1)
        layout = f"{workers} process(es) x {jax.device_count()} {jax.default_backend()} device(s)"
    print(
        f"cartq_jax sweep: {len(configs)} configurations x {run.seeds} seeds = {len(agents)} agents "
        f"in {layout} -> {out}",
        file=sys.stderr,
    )
    bar = None
    if args.progress and distributed.is_coordinator():
        from tqdm import tqdm

        bar = tqdm(total=len(agents) * run.max_episodes, unit="ep", desc="training", file=sys.stderr)

    def on_progress(done: int, total: int, active: int, rate: float) -> None:
        if bar is not None:
            bar.update(done - bar.n)
            bar.set_postfix_str(f"agents active {active}/{len(agents)}, {rate / 1e6:.2f}M agent-steps/s")

    started = time.perf_counter()
    try:
        results, timings, shapes = runner.run_agents(
            agents,
            run,
            out,
            num_configs=len(configs),
            memory_budget_bytes=budget,
            resume=args.resume,
            workers=workers,
            on_progress=on_progress,
        )
    except (runner.BudgetError, runner.CheckpointError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    finally:
        if bar is not None:
            bar.close()
    if results is None:  # not process 0 of a multi-process run: process 0 writes the results
        print(f"process {jax.process_index()}: training done; process 0 writes the results", file=sys.stderr)
        return 0
    per_config = results_lib.config_stats(configs, results, run.seeds, seed=run.seed)
    results_lib.write_summary(out / "summary.csv", configs, results, run.seeds)
    results_lib.write_stats(out / "stats.csv", configs, per_config)
    meta = results_lib.metadata(
        run,
        timings,
        jax.devices(),
        len(configs),
        {
            "wall_s": round(time.perf_counter() - started, 3),
            "table_rows": shapes.num_states,
            "workers": workers,
            "processes": jax.process_count(),
            "devices_per_worker": jax.device_count() if workers == 1 else 1,
            # timings_s.compile is short when this cache held the programs.
            "compile_cache": os.environ.get("JAX_COMPILATION_CACHE_DIR"),
        },
    )
    results_lib.write_dataset(
        out / "results.nc", configs, results, run, {"master_seed": run.seed, "source": config.source}
    )
    if run.save_q_tables:
        results_lib.write_q_tables(out / "q_tables.npz", configs, results, run.seeds)
    results_lib.write_plots(out, configs, config.varied, results, run)
    io.write_json(out / "metadata.json", meta)
    runner.remove_checkpoint(out)
    _print_best(configs, config.varied, per_config, run, timings)
    print(f"results: {out}", file=sys.stderr)
    return 0


def _print_best(configs, varied, per_config, run: RunConfig, timings) -> None:
    from experiments.plots import short_label

    order = sorted(range(len(configs)), key=lambda c: -per_config[c]["final_iqm"])
    print(
        f"trained {timings.agent_steps:,} agent-steps in {timings.train_s:.1f} s "
        f"({timings.agent_steps_per_s / 1e6:.2f}M/s, compile {timings.compile_s:.1f} s)",
        file=sys.stderr,
    )
    print(f"best configurations (IQM of the final {run.window}-episode mean; success: reached {run.threshold}):")
    for c in order[:5]:
        s = per_config[c]
        ci = f"[{s['final_iqm_ci_low']:.1f}, {s['final_iqm_ci_high']:.1f}]"
        label = short_label(configs[c], list(varied) or ["alpha"])
        print(f"  [{c:3d}] IQM {s['final_iqm']:7.1f} {ci}  success {s['success_rate']:.0%}  {label}")


if __name__ == "__main__":
    sys.exit(main())
