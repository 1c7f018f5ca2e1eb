"""``python -m experiments.sweep``: a hyperparameter grid x seeds of tabular
Q-learning agents on CartPole, trained as one compiled program per batch.

With no arguments it runs the embedded default grid
(``experiments/configs/default.toml``) and writes a results folder that it
names on screen. ``--help`` documents every option; ``--run.FIELD`` and
``--search.FIELD`` override any ``[run]`` or ``[search]`` field of the grid file.
"""

from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
from pathlib import Path

import tyro

from cartq_jax._errors import InputError, Interrupted
from cartq_jax.engine import distributed
from cartq_jax.sweep import config as config_lib
from cartq_jax.sweep.config import RunConfig, SearchConfig, SweepConfig
from experiments import _cli, presets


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
    slots: int | None = None
    """Slots per device (agents training at once; a slot takes the next agent when its agent stops); default 16
    (docs/performance.md), at least 8 (16 for batches with the new methods)."""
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
    search: SearchConfig = dataclasses.field(default_factory=SearchConfig)
    """[search] settings; defaults come from the grid file (with --resume and no --config, from the run's
    saved config.toml). Resuming with a changed [search] is an error."""


def parse_args(
    argv: list[str], preset: str = "default", description: str = __doc__, args_type: type[Args] = Args
) -> tuple[Args, SweepConfig]:
    """Parse the command line into ``args_type``; the grid file (default:
    ``preset``; with ``--resume`` and no ``--config``, the ``--out`` folder's
    saved ``config.toml`` when there is one) supplies the ``--run.*`` and
    ``--search.*`` defaults. ``[search]`` is checked against ``[run]`` after
    the overrides."""
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    parser.add_argument("--config", type=Path, default=None)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--resume", action="store_true")
    known = parser.parse_known_args(argv)[0]
    path, saved = known.config, None if known.out is None else known.out / "config.toml"
    if path:
        file_config = config_lib.load_config(path, check_search=False)
    elif known.resume and saved is not None and saved.is_file():
        file_config = config_lib.load_config(saved)
    else:
        file_config = presets.load_preset(preset)
    default = args_type(config=path, run=file_config.run, search=file_config.search)
    args = tyro.cli(args_type, args=argv, default=default, description=description)
    overrides = dataclasses.asdict(args.run)
    if args.seeds is not None:
        overrides["seeds"] = args.seeds
    search = dataclasses.asdict(args.search)
    return args, config_lib.with_overrides(file_config, run=overrides, search=search)


def given_search(argv: list[str], args: Args, config: SweepConfig) -> SearchConfig | None:
    """The ``[search]`` the user asked for, None if they gave neither ``--config``
    nor a ``--search.*`` flag (the preset's is nobody's choice)."""
    flagged = any(arg.startswith("--search.") for arg in argv)
    return config.search if args.config is not None or flagged else None


def given_run(argv: list[str], args: Args, config: SweepConfig) -> RunConfig | None:
    """The ``[run]`` the user asked for, None if they gave neither ``--config``
    nor a ``--run.*`` or ``--seeds`` flag (the preset's is nobody's choice)."""
    flagged = any(arg.startswith(("--run.", "--seeds")) for arg in argv)
    return config.run if args.config is not None or flagged else None


def start_process(args: Args) -> distributed.Cluster:
    """Before JAX starts: the run's processes, CPU devices, compilation cache;
    then join the cluster (multi-process runs)."""
    cluster = distributed.resolve(args.coordinator_address, args.num_processes, args.process_id)
    from cartq_jax.sweep.run import check_workers

    check_workers(args.workers, cluster.multi_process)  # before JAX starts
    if args.slots is not None and args.slots < 1:
        raise InputError(f"--slots must be >= 1, got {args.slots}")
    _cli.set_device_count(args.devices)
    _cli.set_compile_cache(_cli.compile_cache_dir(args.compile_cache, args.no_compile_cache))
    distributed.initialize(cluster)
    return cluster


class ProgressBar:
    """A tqdm bar over the run's episodes (process 0 only)."""

    def __init__(self, enabled: bool, agents: int, episodes: int):
        self.bar = None
        self.agents, self.total = agents, agents * episodes
        self.enabled = enabled and distributed.is_coordinator()

    def __call__(self, progress) -> None:
        if self.enabled and self.bar is None:  # after the run's first line, not over it
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, unit="ep", desc="training", file=sys.stderr)
        if self.bar is not None:
            self.bar.update(progress.episodes - self.bar.n)
            self.bar.set_postfix_str(
                f"agents active {progress.active}/{self.agents}, {progress.agent_steps_per_s / 1e6:.2f}M agent-steps/s"
            )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def train(args: Args, prepared):
    """Train a prepared sweep with a progress bar; the results read back
    (None on processes other than 0)."""
    from cartq_jax.sweep import run as run_lib

    agents = run_lib.searched_configs(prepared.config) * prepared.config.run.seeds
    bar = ProgressBar(args.progress, agents, prepared.config.run.max_episodes)
    try:
        return run_lib.train_prepared(
            prepared,
            workers=args.workers,
            slots=args.slots,
            on_progress=bar,
            log=lambda line: print(line, file=sys.stderr),
        )
    finally:
        bar.close()


def print_best(results, top: int = 5) -> None:
    """The run's speed and its best configurations by final IQM."""
    meta, run = results.metadata, results.config.run
    rate = meta["agent_steps_per_s"]
    print(
        f"trained {meta['agent_steps']:,} agent-steps in {meta['timings_s']['train']:.1f} s "
        f"({rate / 1e6:.2f}M/s, compile {meta['timings_s']['compile']:.1f} s)",
        file=sys.stderr,
    )
    print(f"best configurations (IQM of the final {run.window}-episode mean; success: reached {run.threshold}):")
    labels = results.labels()
    order = results.configs.sort_values("final_iqm", ascending=False, kind="stable").index
    for c in order[:top]:
        s = results.configs.loc[c]
        ci = f"[{s['final_iqm_ci_low']:.1f}, {s['final_iqm_ci_high']:.1f}]"
        print(f"  [{c:3d}] IQM {s['final_iqm']:7.1f} {ci}  success {s['success_rate']:.0%}  {labels[c]}")


@_cli.entry_point
def main(argv: list[str]) -> int:
    from cartq_jax.sweep import run as run_lib

    args, config = parse_args(argv)
    search, run = given_search(argv, args, config), given_run(argv, args, config)
    start_process(args)
    out = args.out
    name = args.config.stem if args.config else "default"
    if distributed.agree(args.resume and out is not None and run_lib.is_complete(out)):
        if search is not None or run is not None:  # raises for a changed [search] or [run]; writes nothing
            budget = args.memory_budget_mb
            run_lib.prepare(config, out, name=name, resume=True, memory_budget_mb=budget, search=search, run=run)
        print(f"{out}: already complete; nothing to resume", file=sys.stderr)
        return 0
    prepared = run_lib.prepare(
        config,
        out,
        name=name,
        resume=args.resume,
        overwrite=args.overwrite,
        memory_budget_mb=args.memory_budget_mb,
        search=search,
        run=run,
    )
    try:
        results = train(args, prepared)
    except KeyboardInterrupt as exc:  # Ctrl-C or SIGTERM, in training or after it
        stopped = exc if isinstance(exc, Interrupted) else Interrupted(signal.SIGINT)
        stopped.hint = f"continue with: python -m experiments.sweep --resume --out {prepared.out}"
        raise stopped from None
    if not distributed.is_coordinator():
        print(f"process {distributed.process_index()}: training done; process 0 writes the results", file=sys.stderr)
        return 0
    if isinstance(results, run_lib.Results):
        print_best(results)
    if "winner" in results.metadata:  # a search, or a grid's best retrained on held-out seeds
        print_search(results.metadata, prepared.out)
    print(f"results: {prepared.out}", file=sys.stderr)
    return 0


def print_search(meta: dict, out: Path) -> None:
    """A search's cost and its winner's held-out score (``meta``: its ``metadata.json``)."""
    held = meta["heldout"]
    print(
        f"search: {meta['agent_steps_search']:,} agent-steps, held-out retraining {meta['agent_steps_heldout']:,}",
        file=sys.stderr,
    )
    what = "member" if meta["search"]["method"] == "pbt" else "configuration"
    print(
        f"winner: {what} {meta['winner']}, held-out IQM {held['iqm']:.1f} "
        f"[{held['iqm_ci'][0]:.1f}, {held['iqm_ci'][1]:.1f}] on {held['n']} seeds ({out / 'report.md'})"
    )


if __name__ == "__main__":
    sys.exit(main())
