"""``python -m experiments.analyze DIR``: a results folder's statistics for a paper.

Reads any finished results folder (a grid sweep, a halving / Hyperband / ASHA /
Optuna search, or population-based training) and writes ``DIR/analysis/``:
``aggregates.csv`` (median, IQM, mean and optimality gap of each
configuration's final mean over seeds, with 95% stratified bootstrap CIs),
``probability_of_improvement.csv`` and ``.png`` (every pair of up to 16
configurations, else of the 16 best by IQM), ``ranks.csv`` (the 8 best),
``performance_profile.png``, ``importance.csv`` and ``.png`` (PED-ANOVA
hyperparameter importance), ``table.tex`` (booktabs) and ``report.md``.
docs/results.md explains every number. Bad input (not a results folder, a
run still going, an existing ``analysis/`` without ``--overwrite``) prints
one ``error:`` line and exits with code 2.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Annotated

import tyro

from experiments import _cli


@dataclasses.dataclass(frozen=True)
class Args:
    """Analyse a finished results folder: rliable's aggregates and comparisons, hyperparameter importance."""

    folder: Annotated[Path, tyro.conf.Positional]
    """The results folder (it gets an analysis/ sub-folder)."""
    overwrite: bool = False
    """Replace an existing analysis/."""
    reps: int = 2000
    """Bootstrap resamples of every confidence interval."""
    top: int = 16
    """Configurations compared pairwise: all of them up to this many, else the best by IQM."""


@_cli.entry_point
def main(argv: list[str]) -> int:
    args = tyro.cli(Args, args=argv, description=__doc__)
    from cartq_jax.sweep import analysis

    started = time.perf_counter()
    done = analysis.analyze(args.folder, overwrite=args.overwrite, reps=args.reps, top=args.top)
    best = done.aggregates.iloc[0]
    print(
        f"best: [{best['config']}] {best['label']}, IQM {best['iqm']:.1f} "
        f"[{best['iqm_ci_low']:.1f}, {best['iqm_ci_high']:.1f}]",
        file=sys.stderr,
    )
    print(f"analysis: {args.folder / analysis.ANALYSIS_DIR} ({time.perf_counter() - started:.1f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
