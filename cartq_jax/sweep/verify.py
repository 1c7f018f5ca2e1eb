"""Check that this machine reproduces a results folder: retrain some of its
agents from their seeds and compare every recorded array bit for bit.

An agent's results depend only on its key (``fold_in(key(master_seed), seed)``)
and its own hyperparameters, whatever the batching, so any subset of a
folder's agents, retrained alone, must give exactly what the folder holds:
per episode the return and length; per agent the episodes and steps trained,
episodes and steps to threshold, the final rolling mean, the greedy
evaluation's mean and std; and the final Q-table where ``q_tables.npz`` holds
it. Across machines XLA may emit other instructions (fused multiply-adds,
vector widths), and a last-bit difference can grow into another trajectory:
:func:`machine_differences` names what differs from the folder's
``metadata.json`` ``machine`` fingerprint.

Folders: a grid's (``results.nc`` with dims config x seed x episode); a
search's, whose ``heldout/`` is retrained from ``best.toml``; and a grid with
held-out seeds, both. A halving (Hyperband, ASHA) search records its searched
agents as scores at rungs (``search.csv``): their configurations' tuning seeds
are retrained through the same pauses at the same rungs, and every recorded
``score_at_*`` and ``agent_steps`` is compared bit for bit. An Optuna search's
trials are only verified through ``heldout/``; a PBT folder cannot be (its
members copy each other's state, and its held-out replay keeps only final means).
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from cartq_jax.engine.batches import AgentResults, Settings
from cartq_jax.engine.scheduler import Scheduler, Stop, Work
from cartq_jax.sweep import agents as agents_lib
from cartq_jax.sweep import config as config_lib
from cartq_jax.sweep import results as results_lib
from cartq_jax.sweep.results import CHECKPOINT_DIR, ResultsError

EPISODE_FIELDS = (("episode_return", "returns"), ("episode_length", "lengths"))
"""``results.nc`` per-episode variables and the :class:`AgentResults` fields they hold."""

AGENT_FIELDS = results_lib.AGENT_VARIABLES
"""``results.nc`` per-agent variables, each an :class:`AgentResults` field of the same name."""

DEFAULT_AGENTS = 16
"""Agents retrained unless asked otherwise."""

_MEMORY_BUDGET = 2048 * 2**20  # bytes; the sweep's default


@dataclasses.dataclass(frozen=True)
class Difference:
    """One agent that did not reproduce.

    Attributes:
        config: Configuration index in the folder.
        seed: Seed index (``summary.csv``'s ``seed``; key seed ``first_seed + seed``);
            None for a configuration's score over its seeds (``score_at_*``, ``agent_steps``).
        label: The configuration's varied hyperparameters, e.g. ``α=0.1 γ=0.99``.
        field: The first differing array: ``episode_return``, ``episode_length``,
            an :data:`AGENT_FIELDS` name or ``q_table``.
        index: The first differing episode (0-based) of a per-episode field,
            or state row of ``q_table``; None for a per-agent field.
        recorded: The folder's value there.
        retrained: This machine's value there.
        others: The other fields that differ too.
    """

    config: int
    seed: int | None
    label: str
    field: str
    index: int | None
    recorded: Any
    retrained: Any
    others: tuple[str, ...] = ()

    def describe(self) -> str:
        """One line: the agent, where it first differs and the two values."""
        if self.index is None:
            where = ""
        else:
            where = f" at {'state row' if self.field == 'q_table' else 'episode'} {self.index}"
        also = f" (also {', '.join(self.others)})" if self.others else ""
        agent = f"config {self.config}" + ("" if self.seed is None else f" seed {self.seed}")
        return (
            f"{agent} ({self.label}): {self.field} first differs{where}: "
            f"recorded {_show(self.recorded)}, retrained {_show(self.retrained)}{also}"
        )


@dataclasses.dataclass(frozen=True)
class Check:
    """One results folder's verification.

    Attributes:
        folder: The folder whose ``results.nc`` was compared.
        source: The grid file the agents were retrained from.
        agents: Agents retrained.
        total: Agents in the folder.
        tables: Of those, the agents whose Q-table was compared too.
        differences: The agents that did not reproduce.
    """

    folder: Path
    source: Path
    agents: int
    total: int
    tables: int
    differences: list[Difference]


@dataclasses.dataclass(frozen=True)
class Verification:
    """What :func:`verify` found.

    Attributes:
        checks: One per verified folder (the folder, or its ``heldout/``, or both).
        machine: What differs from the folder's machine fingerprint (:func:`machine_differences`).
        notes: What could not be verified, and why.
        seconds: Wall-clock seconds of the reading, retraining and comparison.
    """

    checks: list[Check]
    machine: list[str]
    notes: list[str]
    seconds: float

    @property
    def ok(self) -> bool:
        return not any(c.differences for c in self.checks)

    def summary(self) -> str:
        """One line: what was verified, whether it matched, what differs about this machine."""
        parts = []
        for c in self.checks:
            tables = f", {c.tables} with their Q-table" if c.tables else ""
            name = c.folder.name if c is not self.checks[0] else str(c.folder)
            parts.append(f"{c.agents} of {c.total} agents of {name} (from {c.source.name}{tables})")
        if self.ok:
            line = f"verified {' and '.join(parts)}: every recorded array bit-identical"
        else:
            bad = sum(len(c.differences) for c in self.checks)
            line = f"verified {' and '.join(parts)}: {bad} agent(s) differ"
        line += f" ({self.seconds:.1f} s)"
        if self.notes:
            line += "; " + "; ".join(self.notes)
        if self.machine:
            line += "; this machine differs from the folder's in " + "; ".join(self.machine)
        return line


def _show(value: Any) -> str:
    array = np.asarray(value)
    if array.ndim:
        return "[" + ", ".join(_show(v) for v in array) + "]"
    if array.dtype.kind == "f":
        return repr(float(array)) if array.dtype.itemsize == 8 else str(array)  # shortest repr in its precision
    return str(array.item())


def differs(recorded: np.ndarray, retrained: np.ndarray) -> np.ndarray:
    """Elementwise: whether two arrays differ bit for bit (NaN equal to NaN,
    whatever its payload; values compared as values where dtypes differ)."""
    a, b = np.asarray(recorded), np.asarray(retrained)
    if a.dtype == b.dtype and a.dtype.kind in "fiub":
        mask = a.view(f"u{a.dtype.itemsize}") != b.view(f"u{b.dtype.itemsize}") if a.dtype.kind == "f" else a != b
    else:
        mask = a != b
    if a.dtype.kind == "f" or b.dtype.kind == "f":
        mask &= ~(np.isnan(a.astype(np.float64)) & np.isnan(b.astype(np.float64)))
    return mask


def machine_differences(recorded: dict[str, Any] | None, current: dict[str, Any] | None = None) -> list[str]:
    """Each entry of the fingerprint (:func:`~cartq_jax.sweep.results.machine_fingerprint`)
    that differs from ``recorded`` (a folder's ``metadata.json`` ``machine``), as
    ``name (folder: X, here: Y)``; for CPU flags, the flags one side lacks."""
    if not recorded:
        return ["its metadata.json has no machine fingerprint (written by an older cartq_jax)"]
    current = results_lib.machine_fingerprint() if current is None else current
    out = []
    for name in sorted(set(recorded) | set(current)):
        before, now = recorded.get(name), current.get(name)
        if before == now:
            continue
        if name == "cpu_flags" and isinstance(before, list) and isinstance(now, list):
            lost = [f for f in before if f not in now]
            gained = [f for f in now if f not in before]
            detail = ", ".join([*(f"no {f} here" for f in lost), *(f"{f} only here" for f in gained)])
            out.append(f"cpu_flags ({detail})")
        else:
            out.append(f"{name} (folder: {before!r}, here: {now!r})")
    return out


def choose_agents(total: int, count: int, seed: int) -> np.ndarray:
    """``count`` distinct agent indices of ``total``, drawn with ``seed``, ascending
    (every agent when ``count >= total``)."""
    if count >= total:
        return np.arange(total)
    return np.sort(np.random.default_rng(seed).choice(total, size=count, replace=False))


def verify(
    path: str | Path,
    agents: int = DEFAULT_AGENTS,
    seed: int = 0,
    *,
    workers: int | None = None,
) -> Verification:
    """Retrain ``agents`` agents of a results folder, drawn with ``seed``
    (every agent when ``agents`` is at least their count), and compare them
    with what it recorded.

    A search's held-out folder ``heldout/`` is retrained from ``best.toml``
    (``agents`` of its agents too); a grid that also retrained its best
    configuration on held-out seeds is verified in both.

    Args:
        path: The results folder.
        agents: Agents to retrain per verified folder, >= 1.
        seed: Seed of the draw of agents.
        workers: Training processes (default: one per 16 agents, at most one per core).

    Raises:
        ResultsError: not a finished results folder, or one that cannot be
            retrained (a PBT search); ``agents < 1``.
    """
    path = Path(path)
    if agents < 1:
        raise ResultsError(f"--agents must be >= 1, got {agents}")
    kind = results_lib.finished_kind(path)
    meta = json.loads((path / "metadata.json").read_text(encoding="utf-8"))
    if kind == "pbt":
        raise ResultsError(
            f"{path}: a PBT search cannot be retrained: its members copy each other's state, and its "
            "held-out replay keeps only final means (heldout.csv)"
        )
    started = time.perf_counter()
    plans, notes = [], []
    rung_checks = []
    if kind == "search":
        method = (meta.get("search") or {}).get("method", "grid")
        if method == "optuna":
            notes.append("its Optuna trials are not recorded in a results.nc, so only heldout/ was retrained")
        if (path / "results.nc").is_file() and method == "grid":
            plans.append(_plan(path, path / "config.toml", agents, seed))
        heldout = path / "heldout"
        results_lib.finished_kind(heldout)
        plans.append(_plan(heldout, path / "best.toml", agents, seed))
        if method == "halving":
            rung_checks.append(_rung_plan(path, agents, seed))
    else:
        plans.append(_plan(path, path / "config.toml", agents, seed))
    if workers is None:  # a worker per DEFAULT_SLOTS_PER_DEVICE agents: starting one costs seconds
        from cartq_jax.engine.workers import DEFAULT_SLOTS_PER_DEVICE
        from cartq_jax.sweep.run import default_workers

        wanted = -(-sum(len(plan.chosen) for plan in plans) // DEFAULT_SLOTS_PER_DEVICE)
        workers = max(1, min(default_workers(), wanted))
    from cartq_jax.engine.workers import keep_workers

    with keep_workers():  # one set of worker processes for every retraining
        retrained = _retrain(plans, workers)
        checks = [_compare(plan, results, tilings) for plan, (results, tilings) in zip(plans, retrained, strict=True)]
        checks += [_verify_rungs(plan, workers) for plan in rung_checks]
    return Verification(
        checks=checks,
        machine=machine_differences(meta.get("machine")),
        notes=notes,
        seconds=time.perf_counter() - started,
    )


@dataclasses.dataclass(frozen=True)
class _Plan:
    """The agents of one folder to retrain."""

    folder: Path
    source: Path
    results: results_lib.Results
    config: Any  # SweepConfig
    configs: list[dict[str, Any]]
    hparams: list[Any]  # per agent of the folder
    chosen: np.ndarray  # agent indices, ascending
    keys: tuple[np.ndarray, np.ndarray]  # the chosen agents' training and evaluation key data


def _plan(folder: Path, source: Path, count: int, seed: int) -> _Plan:
    """Read ``folder`` and draw ``count`` of its agents, made from the grid file ``source``."""
    results = results_lib.open_results(folder)
    config = config_lib.load_config(source)
    dataset = results.dataset
    if "config" not in dataset.dims or "seed" not in dataset.dims:
        raise ResultsError(f"{folder / 'results.nc'}: not a grid's results (dims {tuple(dataset.dims)})")
    configs, hparams = agents_lib.build_agents(config, _MEMORY_BUDGET)
    run = config.run
    if (dataset.sizes["config"], dataset.sizes["seed"]) != (len(configs), run.seeds):
        raise ResultsError(
            f"{folder / 'results.nc'}: holds {dataset.sizes['config']} configurations x {dataset.sizes['seed']} "
            f"seeds, but {source.name} makes {len(configs)} x {run.seeds}"
        )
    chosen = choose_agents(len(hparams), count, seed)
    train_keys, eval_keys = agents_lib.key_data(run.seed, len(configs), run.seeds, run.first_seed)
    return _Plan(folder, source, results, config, configs, hparams, chosen, (train_keys[chosen], eval_keys[chosen]))


def _retrain(plans: list[_Plan], workers: int) -> list[tuple[AgentResults, int]]:
    """Each plan's chosen agents retrained, with the engine's table tilings:
    plans whose window and evaluation agree train in one run (an agent's
    results do not depend on the others it trains with)."""
    from cartq_jax.engine.workers import train_agents

    out: dict[int, tuple[AgentResults, int]] = {}
    groups: dict[tuple[int, int], list[int]] = {}
    for i, plan in enumerate(plans):
        groups.setdefault((plan.config.run.window, plan.config.run.eval_episodes), []).append(i)
    for (window, eval_episodes), members in groups.items():
        hparams = [plans[i].hparams[a] for i in members for a in plans[i].chosen]
        keys = tuple(np.concatenate([plans[i].keys[k] for i in members]) for k in (0, 1))
        chunk = plans[members[0]].config.run.chunk_steps  # chunking does not change results
        slots = [_slots(plans[i].results.metadata) for i in members]  # the folder's programs, perhaps cached
        settings = Settings(chunk_steps=chunk, checkpoint_seconds=1e9, eval_episodes=eval_episodes, keep_q_tables=True)
        with tempfile.TemporaryDirectory(prefix="cartq-verify-") as scratch:
            results, _, shapes = train_agents(
                hparams,
                keys,
                settings,
                Path(scratch) / CHECKPOINT_DIR,
                window=window,
                memory_budget_bytes=_MEMORY_BUDGET,
                resume=False,
                workers=workers,
                slots=None if None in slots else min(slots),
            )
        first = 0
        for i in members:
            rows = np.arange(first, first + len(plans[i].chosen))
            out[i] = (results.take(rows), shapes.tilings)
            first += len(rows)
    return [out[i] for i in range(len(plans))]


def _slots(meta: dict[str, Any]) -> int | None:
    """Slots per device of the run that wrote ``meta`` (None if it does not say)."""
    try:
        size, workers = int(meta["batch_size"]), int(meta["workers"])
        return max(1, size // int(meta.get("devices_per_worker", 1)) if workers == 1 else size)
    except (KeyError, TypeError, ValueError):
        return None


def _compare(plan: _Plan, retrained: AgentResults, tilings: int) -> Check:
    """A plan's retrained agents against its folder."""
    seeds = plan.config.run.seeds
    tables = _saved_tables(plan.folder, {int(a) // seeds for a in plan.chosen})
    differences, compared_tables = [], 0
    for i, agent in enumerate(plan.chosen):
        c, s = divmod(int(agent), seeds)
        table = None
        if c in tables:
            table = results_lib.config_tables(retrained.q_tables[i], plan.configs[c], tilings)
            compared_tables += 1
        found = _compare_agent(plan.results.dataset, c, s, retrained, i, tables.get(c), table)
        if found is not None:
            differences.append(found)
    if differences:  # labels import matplotlib: only when they are printed
        labels = plan.results.labels()
        differences = [dataclasses.replace(d, label=labels[d.config]) for d in differences]
    return Check(plan.folder, plan.source, len(plan.chosen), len(plan.hparams), compared_tables, differences)


def _saved_tables(folder: Path, configs: set[int]) -> dict[int, np.ndarray]:
    """The folder's saved tables (seeds, rows, 2) of those of ``configs`` it has."""
    path = folder / "q_tables.npz"
    if not path.is_file():
        return {}
    try:
        with np.load(path, allow_pickle=False) as data:
            return {c: data[f"q_{c}"] for c in sorted(configs) if f"q_{c}" in data.files}
    except (OSError, ValueError) as exc:
        raise ResultsError(f"{path}: not a readable .npz file ({exc})") from None


def _compare_agent(
    dataset,
    c: int,
    s: int,
    retrained: AgentResults,
    i: int,
    saved_tables: np.ndarray | None,
    table: np.ndarray | None,
) -> Difference | None:
    """Agent (``c``, ``s``) of ``dataset`` against row ``i`` of ``retrained``; its
    first difference (the earliest episode over the per-episode fields, then the
    per-agent fields, then the table), or None."""
    found: list[tuple[str, int | None, Any, Any]] = []
    for name, attr in EPISODE_FIELDS:
        recorded, now = dataset[name].values[c, s], getattr(retrained, attr)[i]
        if recorded.shape != now.shape:
            found.append((name, None, f"{recorded.shape[0]} episodes", f"{now.shape[0]} episodes"))
            continue
        mask = differs(recorded, now)
        if mask.any():
            e = int(np.argmax(mask))
            found.append((name, e, recorded[e], now[e]))
    found.sort(key=lambda f: (f[1] is None, f[1] if f[1] is not None else 0))
    for name in AGENT_FIELDS:
        recorded, now = dataset[name].values[c, s], getattr(retrained, name)[i]
        if differs(recorded, now).any():
            found.append((name, None, recorded, now))
    if table is not None and saved_tables is not None:
        recorded = saved_tables[s]
        if recorded.shape != table.shape:
            found.append(("q_table", None, f"shape {recorded.shape}", f"shape {table.shape}"))
        else:
            rows = differs(recorded, table).any(axis=-1)
            if rows.any():
                r = int(np.argmax(rows))
                found.append(("q_table", r, recorded[r], table[r]))
    if not found:
        return None
    name, index, recorded, now = found[0]
    return Difference(c, s, "", name, index, recorded, now, tuple(f[0] for f in found[1:]))


# ------------------------------------------------------- a halving search's rungs


@dataclasses.dataclass(frozen=True)
class _RungPlan:
    """Configurations of a halving search to retrain through their rungs."""

    folder: Path
    config: Any  # SweepConfig
    rows: list[dict[str, str]]  # search.csv
    hparams: list[Any]  # per tuning agent
    chosen: np.ndarray  # configuration indices, ascending
    keys: tuple[np.ndarray, np.ndarray]  # every tuning agent's key data


def _rung_plan(folder: Path, count: int, seed: int) -> _RungPlan:
    """``ceil(count / seeds)`` configurations of the halving search in
    ``folder``, drawn with ``seed``: all their tuning seeds are retrained."""
    import csv

    config = config_lib.load_config(folder / "config.toml")
    with open(folder / "search.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    configs, hparams = agents_lib.build_agents(config, _MEMORY_BUDGET)
    if len(rows) != len(configs):
        raise ResultsError(f"{folder / 'search.csv'}: {len(rows)} rows, but config.toml makes {len(configs)}")
    run = config.run
    chosen = choose_agents(len(configs), -(-count // run.seeds), seed)
    return _RungPlan(
        folder, config, rows, hparams, chosen, agents_lib.key_data(run.seed, len(configs), run.seeds, run.first_seed)
    )


def _rungs_of(row: dict[str, str]) -> list[int]:
    """The rungs (episodes) a configuration's row has a score at, ascending."""
    return sorted(int(k.removeprefix("score_at_")) for k, v in row.items() if k.startswith("score_at_") and v != "")


class _RungReplay(Scheduler):
    """Each agent trained to each of its rungs in turn, paused there as the
    search paused it; its rung score (the search's ``rung_metric``) and
    agent-steps at every rung."""

    reactive = True

    def __init__(self, rungs: dict[int, list[int]], rung_metric: str):
        super().__init__()
        self.rungs, self.at, self.rung_metric = rungs, {a: 0 for a in rungs}, rung_metric
        self.resume(Work(a, r[0]) for a, r in rungs.items() if r)
        self.means: dict[int, dict[int, float]] = {a: {} for a in rungs}

    def on_result(self, stop: Stop) -> None:
        a, rungs = stop.agent, self.rungs[stop.agent]
        for episodes in rungs[self.at[a] :] if stop.complete else rungs[self.at[a] : self.at[a] + 1]:
            self.means[a][episodes] = stop.rung_score(self.rung_metric)  # finished early: there, with its final score
        self.at[a] = len(rungs) if stop.complete else self.at[a] + 1
        if self.at[a] < len(rungs):
            self.resume([Work(a, rungs[self.at[a]])])
        else:
            self.stop([a])


def _verify_rungs(plan: _RungPlan, workers: int) -> Check:
    """Retrain ``plan``'s configurations through their rungs; compare every
    ``score_at_*`` and ``agent_steps`` of ``search.csv`` bit for bit."""
    from cartq_jax.engine import classes
    from cartq_jax.engine.workers import make_pool, stream_agents
    from cartq_jax.hparams import stack
    from cartq_jax.sweep import halving

    run, seeds = plan.config.run, plan.config.run.seeds
    metric = plan.config.search.metric
    agents = [c * seeds + s for c in plan.chosen for s in range(seeds)]
    replay = _RungReplay(
        {i: _rungs_of(plan.rows[a // seeds]) for i, a in enumerate(agents)}, plan.config.search.rung_metric
    )
    table = stack([plan.hparams[a] for a in agents])
    shapes = classes.plan(table, window=run.window)  # each configuration in its class, as in the search
    settings = Settings(chunk_steps=run.chunk_steps, checkpoint_seconds=1e9, eval_episodes=0, keep_q_tables=False)
    pool = make_pool(shapes, len(agents), settings, _MEMORY_BUDGET, workers, None)
    keys = tuple(k[np.asarray(agents)] for k in plan.keys)
    stream_agents(replay, table, keys, shapes, pool, None, resume=False, evaluate=False)
    differences = []
    for j, c in enumerate(plan.chosen):
        row, mine = plan.rows[c], range(j * seeds, (j + 1) * seeds)
        found = []
        for episodes in _rungs_of(row):
            retrained = float(halving.METRICS[metric](np.asarray([replay.means[i][episodes] for i in mine], float)))
            recorded = float(row[f"score_at_{episodes}"])
            if differs(np.float64(recorded), np.float64(retrained)):
                found.append((f"score_at_{episodes}", recorded, retrained))
        steps = sum(replay.last[i].step for i in mine)
        if int(row["agent_steps"]) != steps:
            found.append(("agent_steps", int(row["agent_steps"]), steps))
        if found:
            name, recorded, retrained = found[0]
            label = row.get("label", "")
            differences.append(
                Difference(int(c), None, label, name, None, recorded, retrained, tuple(f[0] for f in found[1:]))
            )
    return Check(
        plan.folder / "search.csv", plan.folder / "config.toml", len(agents), len(plan.hparams), 0, differences
    )
