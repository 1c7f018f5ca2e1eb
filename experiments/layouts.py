"""``python -m experiments.layouts``: is every agent bit-equal to the reference at every batch size?

A shape class may hold any number of agents, so a compiled chunk runs with
1, 3 or 31 agents per device. XLA:CPU compiles a batch of each size to its
own native loop, and two sizes were found by chance to round differently:
exactly 2 agents, and exactly 8 agents of a batch with new methods. The
engine pads every batch up to :func:`cartq_jax.engine.step.min_agents_per_device`
of its shapes. This study checks that rule over the range: for each
feature set and each size in ``--sizes``, it trains that many agents (distinct
keys, the set's agents in turn) with the engine's chunk
(:func:`cartq_jax.engine.step.train_batch`, on one CPU device), and compares
every leaf of every agent's final state with the reference: for plain bins,
:func:`cartq_jax.trainer.run` of the whole batch (``vmap``, one compiled loop,
bit-equal to the engine for plain agents), 300 episodes of agents that learn,
long enough for one rounding difference to change a trajectory; for the new
methods, whose exponentials and fused multiply-adds XLA may emit differently
in a compiled loop, :func:`cartq_jax.trainer.step` applied to each agent
alone, call by call, for 40 episodes. Sizes below the minimum run padded, as
the engine runs them.

Exit code 0 when every agent is identical, 1 otherwise (the differing
feature sets and sizes are printed). Compiling dominates: one program per
size above the minimum, about 2 s for plain bins and 20-30 s with tile coding.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from cartq_jax._errors import InputError
from experiments import _cli

LOG = {"schedule": "log", "minimum": 0.1, "divisor": 25}
COARSE = dict(
    bins=(1, 1, 6, 12),
    bounds=((-4.8, 4.8), (-0.5, 0.5), (-0.418879, 0.418879), (-0.872665, 0.872665)),
    gamma=1.0,
    alpha=LOG,
    epsilon=LOG,
    bootstrap_terminal=True,
)
"""An agent that learns to balance within a few hundred episodes (longer and longer episodes)."""
FEATURE_SETS: dict[str, list[dict[str, Any]]] = {
    "plain": [COARSE, dict(COARSE, threshold=100.0, stop_on_threshold=True), dict(COARSE, gamma=0.99)],
    "double_q": [dict(COARSE, algorithm="double_q"), COARSE],
    "sarsa": [dict(COARSE, algorithm="sarsa"), dict(COARSE, algorithm="expected_sarsa")],
    "softmax": [dict(COARSE, exploration="softmax", temperature=LOG), COARSE],
    "shaping": [dict(COARSE, shaping_x=0.5, shaping_theta=4.0), COARSE],
    "n_step": [dict(COARSE, n_step=3), COARSE],
    "traces": [dict(COARSE, lambda_=0.7), COARSE],
    "tiles": [dict(COARSE, tilings=2), COARSE],
    "all": [
        dict(COARSE, algorithm="double_q", tilings=2, n_step=3, shaping_x=0.5, shaping_theta=4.0),
        dict(COARSE, algorithm="sarsa", lambda_=0.7, exploration="softmax", temperature=LOG),
        COARSE,
    ],
}
"""Each new method alone beside the plain one, and all together (one program per set)."""

FeatureSet = Literal["plain", "double_q", "sarsa", "softmax", "shaping", "n_step", "traces", "tiles", "all"]


@dataclasses.dataclass(frozen=True)
class Args:
    """Compare the engine with the reference step at every batch size."""

    features: tuple[FeatureSet, ...] = tuple(FEATURE_SETS)
    """Feature sets to check."""
    sizes: tuple[int, ...] = tuple(range(1, 33))
    """Agents per device."""
    episodes: int | None = None
    """Episodes per agent (default 300 for ``plain``, 40 for the others)."""
    json: Annotated[Path | None, tyro.conf.arg(metavar="FILE")] = None
    """Also write the measurements as JSON."""


def _agent(spec: dict[str, Any], episodes: int):
    import cartq_jax as cq

    return cq.make_hparams(max_episodes=episodes, **spec)


def _same(a, b) -> bool:
    """Every leaf of two states equal (NaN equal to NaN), typed keys by their data."""
    import jax
    import numpy as np

    def data(x):
        return np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x)

    def equal(x, y) -> bool:  # unplayed episodes' records are NaN in both
        x, y = data(x), data(y)
        return np.array_equal(x, y, equal_nan=x.dtype.kind in "fc")

    return all(equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def _reference(agents, start, shapes, by_step: bool) -> list:
    """Every agent's final state by the reference (module docstring)."""
    import jax

    import cartq_jax as cq
    from cartq_jax import trainer

    if not by_step:
        hp = cq.stack(agents)
        steps = 1 + int(max(a.max_episodes for a in agents)) * 500  # the 500-step cap bounds every episode
        train = jax.jit(jax.vmap(trainer.run, in_axes=(0, 0, None, None)), static_argnums=(2, 3))
        final = train(start, hp, shapes, steps)
        return [jax.tree.map(lambda x, j=j: x[j], final) for j in range(len(agents))]
    reference_step = jax.jit(trainer.step, static_argnames="shapes")
    references = []
    for j, agent in enumerate(agents):
        state = jax.tree.map(lambda x, j=j: x[j], start)
        while bool(trainer.is_active(state, agent)):
            state = reference_step(state, agent, shapes=shapes)
        references.append(state)
    return references


def check(name: str, sizes: tuple[int, ...], episodes: int | None) -> dict[str, Any]:
    """One feature set at every size: which agents differ from the reference, per size."""
    import jax
    import numpy as np

    import cartq_jax as cq
    from cartq_jax.engine import step as engine_step

    largest = max(sizes)
    specs = FEATURE_SETS[name]
    by_step = name != "plain"
    episodes = episodes or (40 if by_step else 300)
    agents = [_agent(specs[j % len(specs)], episodes) for j in range(largest)]
    shapes = cq.Shapes.for_batch(cq.stack(agents))  # one shape for every size: only the batch changes
    # Key data, wrapped afresh for each use: the engine and the reference start the same agents.
    key_data = np.asarray(jax.random.key_data(jax.random.split(jax.random.key(2026), largest)))
    start = engine_step.init_batch(jax.random.wrap_key_data(key_data), cq.stack(agents), shapes)
    references = _reference(agents, start, shapes, by_step)
    differing = {}
    for n in sizes:
        keys = jax.random.wrap_key_data(key_data[:n])
        engine = engine_step.train_batch(keys, cq.stack(agents[:n]), shapes=shapes, chunk_steps=500)
        bad = [j for j in range(n) if not _same(jax.tree.map(lambda x, j=j: x[j], engine), references[j])]
        if bad:
            differing[n] = bad
    return {
        "features": sorted(shapes.features),
        "tilings": shapes.tilings,
        "minimum": engine_step.min_agents_per_device(shapes),
        "sizes": list(sizes),
        "episodes": episodes,
        "reference": "trainer.step" if by_step else "trainer.run",
        "differing": {str(n): bad for n, bad in differing.items()},
    }


def report(measured: dict[str, Any]) -> str:
    lines = [f"agents per device {min(measured['sizes'])}..{max(measured['sizes'])}, one CPU device:"]
    for name, m in measured["sets"].items():
        differing = sorted(map(int, m["differing"]))
        verdict = f"differ at sizes {differing}" if differing else "every agent identical"
        lines.append(f"  {name:>9} (padded to {m['minimum']:>2}): {verdict}")
    return "\n".join(lines)


@_cli.entry_point
def main(argv: list[str]) -> int:
    args = tyro.cli(Args, args=argv, description=__doc__)
    if not args.sizes or min(args.sizes) < 1:
        raise InputError(f"--sizes must be >= 1, got {list(args.sizes)}")
    if args.episodes is not None and args.episodes < 1:
        raise InputError(f"--episodes must be >= 1, got {args.episodes}")
    _cli.set_device_count(1)
    sizes = tuple(sorted(set(args.sizes)))
    sets = {name: check(name, sizes, args.episodes) for name in dict.fromkeys(args.features)}
    measured = {"sizes": list(sizes), "sets": sets, "identical": not any(m["differing"] for m in sets.values())}
    return _cli.report_measurements(measured, report(measured), args.json)


if __name__ == "__main__":
    sys.exit(main())
