"""``python -m experiments.verify DIR``: does this machine reproduce a results
folder? Retrains ``--agents`` of its agents (drawn with ``--seed``; all of them
when there are no more) from their seeds and hyperparameters in
``config.toml`` (``best.toml`` for a search's ``heldout/``), and compares every
recorded array with ``results.nc`` and ``q_tables.npz`` bit for bit.

Prints one line and exits 0 when everything matches; otherwise names each
agent that differs (configuration, seed), the first episode (or Q-table row)
that differs and the two values, and exits 1. Either way it says what differs
between this machine and the one that wrote the folder (``metadata.json``'s
``machine``: CPU model and FMA / AVX-512 flags, jaxlib build, XLA flags).
Bad input (not a results folder, one still running, ``--agents`` < 1): one
``error:`` line, exit code 2.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import tyro

from cartq_jax._errors import InputError
from experiments import _cli

EXIT_DIFFERENT = 1


@dataclasses.dataclass(frozen=True)
class Args:
    """Retrain some agents of a results folder and compare them bit for bit with what it recorded."""

    folder: tyro.conf.Positional[Path]
    """The results folder (a sweep's or a search's)."""
    agents: int = 16
    """Agents to retrain, drawn at random (per verified folder); all of them when the folder has no more."""
    seed: int = 0
    """Seed of the random draw of agents."""
    workers: int | None = None
    """Training processes, each pinned to its own CPU core; default: one per 16 agents, at most one per core."""
    compile_cache: Path | None = None
    """Folder of JAX's persistent compilation cache; default: the sweep's ($JAX_COMPILATION_CACHE_DIR, else
    $XDG_CACHE_HOME/cartq_jax/jax)."""
    no_compile_cache: bool = False
    """Compile every program afresh."""


@_cli.entry_point
def main(argv: list[str]) -> int:
    args = tyro.cli(Args, args=argv, description=__doc__)
    if args.agents < 1:
        raise InputError(f"--agents must be >= 1, got {args.agents}")
    from cartq_jax.sweep import verify as verify_lib
    from cartq_jax.sweep.results import finished_kind

    finished_kind(args.folder)  # before JAX starts
    from cartq_jax.sweep.run import check_workers

    check_workers(args.workers, multi_process=False)
    _cli.set_device_count(1)  # the sweep's XLA flags, so the fingerprints compare
    _cli.set_compile_cache(_cli.compile_cache_dir(args.compile_cache, args.no_compile_cache))
    found = verify_lib.verify(args.folder, args.agents, args.seed, workers=args.workers)
    if found.ok:
        print(found.summary())
        return 0
    for check in found.checks:
        for difference in check.differences:
            where = "" if check is found.checks[0] and len(found.checks) == 1 else f"{check.folder.name}: "
            print(where + difference.describe())
    print(found.summary())
    if not found.machine:
        print("this machine's fingerprint equals the folder's (CPU model and flags, jaxlib, XLA flags)")
    return EXIT_DIFFERENT


if __name__ == "__main__":
    sys.exit(main())
