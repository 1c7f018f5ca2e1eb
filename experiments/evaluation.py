"""``python -m experiments.evaluation``: does greedy evaluation run at training speed?

On one pinned core, trains ``--agents`` of the seed paper's agents for
``--train-episodes`` episodes, then times, alternating, ``--repeats`` times:

* ``train``: the engine's training chunk (:func:`cartq_jax.engine.step.chunk_program`)
  on ``--slots`` agents, the sweep's slots per core;
* ``lanes``: the sweep's greedy evaluation (:func:`cartq_jax.engine.greedy.evaluate_lanes`,
  compiled as the streaming engine compiles it) of the trained tables,
  ``--episodes`` episodes each under the official CartPole-v1 rules;
* ``reference``: the same evaluation by :func:`cartq_jax.evaluation.evaluate_batch`.

Prints each one's best agent-steps/s, the ratios ``lanes / train`` and
``lanes / reference``, and whether both evaluations gave every return and
length bit for bit.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import tyro

from cartq_jax._errors import InputError
from experiments import _cli

TRAIN_STEPS = 20_000
"""Steps per timed training chunk."""


@dataclasses.dataclass(frozen=True)
class Args:
    """Time greedy evaluation against training on one core."""

    agents: int = 64
    """Agents evaluated at once (the streaming engine's group, at most 64)."""
    train_episodes: int = 2000
    """Episodes each agent trains before it is evaluated."""
    episodes: int = 100
    """Greedy episodes per agent."""
    slots: int = 16
    """Agents in the timed training chunk."""
    lanes: int | None = None
    """Lanes of the evaluation (default: the streaming engine's, ``cartq_jax.engine.greedy.lanes()``)."""
    repeats: int = 3
    """Alternating rounds of the three timings; the best of each is reported."""
    json: Annotated[Path | None, tyro.conf.arg(metavar="FILE")] = None
    """Also write the measurements as JSON."""


def _timed(fn, seconds: list[float]) -> Any:
    """``fn()``, its wall seconds appended to ``seconds`` (outputs waited for)."""
    import jax

    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    seconds.append(time.perf_counter() - t0)
    return out


def measure(args: Args) -> dict[str, Any]:
    """Train, then alternate the three timings (module docstring)."""
    import jax
    import numpy as np

    import cartq_jax as cq
    from cartq_jax import env, trainer
    from cartq_jax.engine import greedy, step, xla_cpu
    from cartq_jax.evaluation import evaluate_batch

    hparams = cq.stack([cq.make_hparams(max_episodes=args.train_episodes)] * args.agents)
    shapes = cq.Shapes.for_batch(hparams)
    state = step.train_batch(jax.random.split(jax.random.key(0), args.agents), hparams, shapes=shapes)
    tables = jax.block_until_ready(jax.vmap(lambda s, h: trainer.policy_table(s, h, shapes))(state, hparams))
    keys = jax.random.split(jax.random.key(1), args.agents)

    rules = env.EnvParams()
    lanes = greedy.lanes() if args.lanes is None else args.lanes
    fast = functools.partial(
        greedy.evaluate_lanes, shapes=shapes, num_episodes=args.episodes, env_params=rules, lanes=lanes
    )
    fast = jax.jit(fast).lower(keys, tables, hparams)
    fast = fast.compile(compiler_options=xla_cpu.chunk_compiler_options(lanes, jax.default_backend()))
    reference = jax.jit(functools.partial(evaluate_batch, shapes=shapes, num_episodes=args.episodes, env_params=rules))

    long_run = cq.stack([cq.make_hparams(max_episodes=10**7)] * args.slots)
    train_keys = jax.random.split(jax.random.key(2), args.slots)
    train_shapes = cq.Shapes.for_batch(long_run)
    program = step.chunk_program(train_shapes, TRAIN_STEPS)
    chunk = step.compile_chunk(program, step.init_batch(train_keys, long_run, train_shapes), long_run, args.slots)
    train_state = step.init_batch(train_keys, long_run, train_shapes)

    times: dict[str, list[float]] = {"train": [], "lanes": [], "reference": []}
    got = reference(keys, tables, hparams)  # compiled and warm before the timed rounds
    jax.block_until_ready(fast(keys, tables, hparams))
    for _ in range(args.repeats):
        train_state = _timed(lambda s=train_state: chunk(s, long_run), times["train"])
        mine = _timed(lambda: fast(keys, tables, hparams), times["lanes"])
        got = _timed(lambda: reference(keys, tables, hparams), times["reference"])
    eval_steps = int(np.asarray(got[1]).sum())
    rates = {
        "train": args.slots * TRAIN_STEPS / min(times["train"]),
        "lanes": eval_steps / min(times["lanes"]),
        "reference": eval_steps / min(times["reference"]),
    }
    identical = all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(mine, got, strict=True))
    return {
        "agents": args.agents,
        "episodes": args.episodes,
        "lanes": lanes,
        "slots": args.slots,
        "eval_agent_steps": eval_steps,
        "seconds": times,
        "agent_steps_per_s": rates,
        "lanes_over_train": rates["lanes"] / rates["train"],
        "lanes_over_reference": rates["lanes"] / rates["reference"],
        "identical": bool(identical),
    }


def report(m: dict[str, Any]) -> str:
    rates = m["agent_steps_per_s"]
    lines = [
        f"{m['agents']} agents x {m['episodes']} greedy episodes ({m['eval_agent_steps']:,} agent-steps), "
        f"{m['lanes']} lanes; training chunk on {m['slots']} slots; one core, best of {len(m['seconds']['train'])}:"
    ]
    lines += [f"  {name:>9}: {rate / 1e6:6.2f} M agent-steps/s" for name, rate in rates.items()]
    lines.append(f"  evaluation / training: {m['lanes_over_train']:.2f}")
    lines.append(f"  evaluation / reference evaluation: {m['lanes_over_reference']:.2f}")
    lines.append(f"  every return and length identical to the reference: {m['identical']}")
    return "\n".join(lines)


@_cli.entry_point
def main(argv: list[str]) -> int:
    args = tyro.cli(Args, args=argv, description=__doc__)
    if not 1 <= args.agents <= 64:
        raise InputError(f"--agents must be 1 to 64, got {args.agents}")
    if args.lanes is not None and args.lanes < 2:
        raise InputError(f"--lanes must be >= 2, got {args.lanes}")
    for name in ("train_episodes", "episodes", "slots", "repeats"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if hasattr(os, "sched_setaffinity"):  # one core, as a sweep's worker has
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    m = measure(args)
    return _cli.report_measurements(m, report(m), args.json)


if __name__ == "__main__":
    sys.exit(main())
