"""``python -m experiments.export DIR --tensorboard OUT`` / ``--wandb OUT``: a
results folder for the trackers researchers look at.

``--tensorboard OUT`` writes event files, one run per configuration: the IQM
learning curve with its 95% CI bounds, each seed's rolling mean, and the
hyperparameters and final scores through the HParams plugin
(``tensorboard --logdir OUT``). ``--wandb OUT`` writes offline Weights & Biases
runs, one per configuration and seed, grouped by configuration
(``wandb sync OUT/wandb/offline-run-*`` uploads them; nothing here needs a
network or a login). Both need the optional trackers: ``pip install -e ".[track]"``.
A search's folder exports its ``heldout/`` run. Bad input (not a finished
results folder, an existing OUT without ``--overwrite``, a missing package):
one ``error:`` line, exit code 2.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import tyro

from cartq_jax._errors import InputError
from experiments import _cli


@dataclasses.dataclass(frozen=True)
class Args:
    """Export a results folder as TensorBoard event files or offline W&B runs."""

    folder: tyro.conf.Positional[Path]
    """The results folder."""
    tensorboard: Path | None = None
    """Write TensorBoard event files here (one run per configuration)."""
    wandb: Path | None = None
    """Write offline W&B runs here (one per configuration and seed)."""
    overwrite: bool = False
    """Replace an existing --tensorboard / --wandb folder."""
    project: str = "cartq_jax"
    """The W&B project of the runs (where wandb sync uploads them)."""
    seeds_per_config: int | None = None
    """Export only the first N seeds of each configuration to W&B (about a second per run); default: all."""
    reps: int = 1000
    """Bootstrap resamples of the learning curves' CIs."""


@_cli.entry_point
def main(argv: list[str]) -> int:
    args = tyro.cli(Args, args=argv, description=__doc__)
    if args.tensorboard is None and args.wandb is None:
        raise InputError("nothing to export; pass --tensorboard OUT and/or --wandb OUT")
    if args.reps < 1:
        raise InputError(f"--reps must be >= 1, got {args.reps}")
    if args.seeds_per_config is not None and args.seeds_per_config < 1:
        raise InputError(f"--seeds-per-config must be >= 1, got {args.seeds_per_config}")
    from cartq_jax.sweep import export
    from cartq_jax.sweep.results import finished_kind

    finished_kind(args.folder)
    for out in (args.tensorboard, args.wandb):
        if out is not None:
            export.check_target(out, args.folder, args.overwrite)
    if args.tensorboard is not None:
        export.require_tensorboardx()  # a missing package, before anything is written
    if args.wandb is not None:
        export.require_wandb()
    results, note = export.exportable(args.folder)
    if note:
        print(note, file=sys.stderr)
    if args.tensorboard is not None:
        done = export.export_tensorboard(results, args.tensorboard, reps=args.reps, overwrite=args.overwrite)
        print(f"wrote {done.runs} TensorBoard runs, {done.scalars:,} scalars, to {done.out} in {done.seconds:.1f} s")
    if args.wandb is not None:
        done = export.export_wandb(
            results, args.wandb, project=args.project, seeds_per_config=args.seeds_per_config, overwrite=args.overwrite
        )
        print(
            f"wrote {done.runs} offline W&B runs, {done.scalars:,} values, to {done.out}/wandb in {done.seconds:.1f} s "
            f"(upload: wandb sync {done.out}/wandb/offline-run-*)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
