"""``python -m experiments.mixed``: does a sweep that mixes shape classes cost
the sum of its parts?

Trains the same agents twice, alternating, ``--repeats`` times: once as one
sweep (every configuration in its shape class, :mod:`cartq_jax.engine.classes`)
and once configuration by configuration, each alone. Prints training seconds
(the sweeps' ``timings_s.train``), compile and wall seconds of both, the ratio
of the mixed sweep's training time to the parts' sum (best of the repeats),
and whether every agent's results are identical.

Grids:

* ``issue`` (default): {Q-learning, Double Q} x lambda {0, 0.8} x {1 x 1 x 6 x 12
  bins, 8 tilings of them}: 8 configurations, 8 seeds, 600 episodes, epsilon
  and alpha on the log schedule of ``experiments/configs/algorithms.toml``.
* ``methods``: the benchmark's method rows (``experiments.contenders.METHODS``)
  and its Q-learning agent, on the same schedules.
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from cartq_jax._errors import InputError
from experiments import _cli

COARSE = {"bins": (1, 1, 6, 12), "bounds": ((-4.8, 4.8), (-0.5, 0.5), (-0.418879, 0.418879), (-0.872665, 0.872665))}
LOG = {"schedule": "log", "minimum": 0.1, "divisor": 25}


def grid(name: str) -> dict[str, dict[str, Any]]:
    """The configurations of a grid: name -> ``make_hparams`` keywords."""
    if name == "methods":
        from experiments.contenders import METHODS

        return {"q_learning": {}, **METHODS}
    out = {}
    for algorithm in ("q_learning", "double_q"):
        for lam in (0.0, 0.8):
            for tilings in (1, 8):
                out[f"{algorithm}-lambda{lam}-tilings{tilings}"] = dict(
                    COARSE, algorithm=algorithm, lambda_=lam, tilings=tilings
                )
    return out


@dataclasses.dataclass(frozen=True)
class Args:
    """Train a mixed grid as one sweep and configuration by configuration; compare times and results."""

    grid: Annotated[str, tyro.conf.arg(metavar="{issue,methods}")] = "issue"
    """Which configurations (module docstring)."""
    seeds: int = 8
    """Seeds per configuration."""
    episodes: int = 600
    """Episodes per agent."""
    repeats: int = 1
    """Pairs of (mixed, parts) runs, alternating; the best of each is compared."""
    workers: int | None = None
    """Training processes (default: one per core)."""
    json: Annotated[Path | None, tyro.conf.arg(metavar="FILE")] = None
    """Also write the measurements as JSON."""


def _train(configs: Sequence[dict[str, Any]], seeds: int, episodes: int, workers: int | None, first: int = 0):
    """Train ``configs`` x ``seeds`` as one sweep; results and timings."""
    import cartq_jax as cq
    from cartq_jax.engine.batches import Settings
    from cartq_jax.engine.workers import train_agents
    from cartq_jax.sweep import agents as agents_lib
    from cartq_jax.sweep.run import default_workers

    hparams = [
        cq.make_hparams(max_episodes=episodes, alpha=LOG, epsilon=LOG, **kw) for kw in configs for _ in range(seeds)
    ]
    keys = agents_lib.key_data(0, len(configs), seeds)
    settings = Settings(chunk_steps=10_000, checkpoint_seconds=1e9, eval_episodes=10, keep_q_tables=False)
    with tempfile.TemporaryDirectory(prefix="cartq-mixed-") as scratch:
        t0 = time.perf_counter()
        results, timings, _ = train_agents(
            hparams,
            keys,
            settings,
            Path(scratch) / "checkpoint",
            window=100,
            memory_budget_bytes=2 << 30,
            resume=False,
            workers=default_workers() if workers is None else workers,
        )
        wall = time.perf_counter() - t0
    return results, {"train": timings.train_s, "compile": timings.compile_s, "eval": timings.eval_s, "wall": wall}


def _same(a, b) -> bool:
    fields = ("returns", "lengths", "episodes", "steps", "final_mean", "eval_mean", "eval_std")
    return all(np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True) for f in fields)


def measure(args: Args) -> dict[str, Any]:
    """Alternate mixed and parts runs; the best of each, and whether results agree."""
    from cartq_jax.engine import classes
    from cartq_jax.engine.batches import AgentResults

    configs = grid(args.grid)
    kws = list(configs.values())
    import cartq_jax as cq

    layout = classes.plan(
        cq.stack([cq.make_hparams(max_episodes=args.episodes, **kw) for kw in kws for _ in range(args.seeds)])
    )
    mixed_runs, parts_runs, identical = [], [], True
    for _ in range(args.repeats):
        mixed, t_mixed = _train(kws, args.seeds, args.episodes, args.workers)
        mixed_runs.append(t_mixed)
        parts, t_parts = [], {"train": 0.0, "compile": 0.0, "eval": 0.0, "wall": 0.0}
        for kw in kws:
            res, t = _train([kw], args.seeds, args.episodes, args.workers)
            parts.append(res)
            t_parts = {k: t_parts[k] + t[k] for k in t_parts}
        parts_runs.append(t_parts)
        identical &= _same(mixed, AgentResults.concatenate(parts))
    best_mixed = min(mixed_runs, key=lambda t: t["train"])
    best_parts = min(parts_runs, key=lambda t: t["train"])
    return {
        "grid": args.grid,
        "configurations": list(configs),
        "seeds": args.seeds,
        "episodes": args.episodes,
        "classes": layout.describe(),
        "mixed": mixed_runs,
        "parts": parts_runs,
        "train_ratio": best_mixed["train"] / best_parts["train"],
        "identical": bool(identical),
    }


def report(m: dict[str, Any]) -> str:
    lines = [f"{len(m['configurations'])} configurations x {m['seeds']} seeds x {m['episodes']} episodes:"]
    lines += [f"  {line}" for line in m["classes"]]
    for name in ("mixed", "parts"):
        for i, t in enumerate(m[name]):
            cells = ", ".join(f"{k} {v:.1f} s" for k, v in t.items())
            lines.append(f"  {name} (repeat {i + 1}): {cells}")
    lines.append(f"  training time, mixed / sum of parts (best of each): {m['train_ratio']:.3f}")
    lines.append(f"  every agent's results identical: {m['identical']}")
    return "\n".join(lines)


@_cli.entry_point
def main(argv: list[str]) -> int:
    args = tyro.cli(Args, args=argv, description=__doc__)
    if args.grid not in ("issue", "methods"):
        raise InputError(f"--grid must be issue or methods, got {args.grid!r}")
    for name in ("seeds", "episodes", "repeats"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name} must be >= 1, got {getattr(args, name)}")
    m = measure(args)
    return _cli.report_measurements(m, report(m), args.json)


if __name__ == "__main__":
    sys.exit(main())
