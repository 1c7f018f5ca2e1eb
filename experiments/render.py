"""``python -m experiments.render``: watch the bot. Plays one greedy CartPole
episode of a Q-table and writes it as an animated GIF.

The table comes from one of three sources:

* ``--results DIR``: a sweep results folder saved with ``--run.save-q-tables``
  (its ``q_tables.npz``). By default the best configuration (highest
  ``final_iqm`` in ``stats.csv``) and its best seed (highest ``eval_mean`` in
  ``summary.csv``); ``--config C`` and ``--agent-seed S`` pick another.
* ``--q-table FILE.npz``: one table, with arrays ``q`` (shape ``(prod(bins),
  2)``), ``bins`` (4 ints) and ``bounds`` (4 ``(low, high)`` pairs).
* ``--random``: a table of random values with the seed paper's 11x11x11x11
  bins, i.e. an untrained, random policy, to see the pole fall.

The episode is played under Gymnasium's CartPole-v1 physics, from a start state
drawn with ``--seed``, for at most ``--max-steps`` steps. The written path and
the episode length are printed.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import sys
import zipfile
from pathlib import Path

import numpy as np
import tyro

EXIT_BAD_INPUT = 2

DEFAULT_OUT = Path("bot.gif")
"""Output file unless ``--out`` is given (without ``--results``)."""


@dataclasses.dataclass(frozen=True)
class Args:
    """Render one greedy CartPole episode of a Q-table (the bot) as an animated GIF."""

    results: Path | None = None
    """Sweep results folder with q_tables.npz (a sweep run with --run.save-q-tables)."""
    config: int | None = None
    """Configuration index in --results; default: the best by final_iqm in stats.csv."""
    agent_seed: int | None = None
    """Seed index of that configuration in --results; default: the best by eval_mean in summary.csv."""
    q_table: Path | None = None
    """A .npz file with one table: arrays q (prod(bins), 2), bins (4,) and bounds (4, 2)."""
    random: bool = False
    """Render a random-valued table with the seed paper's bins (an untrained policy: the pole falls)."""
    out: Path | None = None
    """Output .gif; default: <results>/plots/bot.gif with --results, else bot.gif."""
    max_steps: int = 500
    """Longest episode to play, steps (CartPole-v1 truncates at 500; the seed paper at 10000)."""
    stride: int = 2
    """Draw every stride-th step; the GIF plays in real time."""
    seed: int = 0
    """Seed of the start state (and of the table with --random)."""
    overwrite: bool = False
    """Replace --out if it exists."""


class BadInput(Exception):
    """Input that stops the command with one line and exit code 2."""


@dataclasses.dataclass(frozen=True)
class Policy:
    """A table to render and where it came from."""

    q: np.ndarray
    bins: tuple[int, ...]
    bounds: np.ndarray
    label: str


def _read_csv(path: Path) -> list[dict[str, str]]:
    try:
        with open(path, newline="", encoding="utf-8") as f:
            return list(csv.DictReader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise BadInput(f"{path}: cannot read ({exc})") from None


def _number(value: str | None) -> float:
    try:
        x = float(value) if value not in (None, "") else math.nan
    except ValueError:
        return math.nan
    return x if math.isfinite(x) else math.nan


def _best(rows: list[dict[str, str]], column: str, key: str) -> int | None:
    """``int(row[key])`` of the row with the largest finite ``row[column]``
    (the first on ties); None if no row has one."""
    best, best_value = None, -math.inf
    for row in rows:
        value = _number(row.get(column))
        if not math.isnan(value) and value > best_value:
            best, best_value = row, value
    if best is None:
        return None
    try:
        return int(best[key])
    except (KeyError, TypeError, ValueError):
        return None


def _open_npz(path: Path):
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise BadInput(f"{path}: not a readable .npz file ({exc})") from None


def _check_table(source: str, q: np.ndarray, bins: np.ndarray, bounds: np.ndarray) -> Policy:
    if bins.dtype.kind == "f" and np.all(np.isfinite(bins)) and np.all(bins == np.round(bins)):
        bins = bins.astype(np.int64)  # e.g. saved as floats
    if bins.shape != (4,) or not np.issubdtype(bins.dtype, np.integer) or np.any(bins < 1):
        raise BadInput(f"{source}: bins must be 4 integers >= 1, got {bins.tolist()}")
    if not np.issubdtype(bounds.dtype, np.number):
        raise BadInput(f"{source}: bounds must be numbers, got dtype {bounds.dtype}")
    if bounds.shape != (4, 2) or not np.all(np.isfinite(bounds)) or np.any(bounds[:, 0] >= bounds[:, 1]):
        raise BadInput(f"{source}: bounds must be 4 finite (low, high) pairs with low < high, got {bounds.tolist()}")
    rows = int(np.prod(bins.astype(np.int64)))
    if q.ndim != 2 or q.shape[1] != 2 or q.shape[0] < rows or not np.issubdtype(q.dtype, np.number):
        raise BadInput(f"{source}: q must have shape ({rows}, 2) for bins {bins.tolist()}, got {q.shape}")
    return Policy(q=q, bins=tuple(int(b) for b in bins), bounds=bounds.astype(np.float64), label=source)


def load_results(folder: Path, config: int | None, seed: int | None) -> Policy:
    """The table of configuration ``config``, seed ``seed`` of a results folder
    (each by default the best)."""
    if not folder.exists():
        raise BadInput(f"{folder}: no such folder")
    if not folder.is_dir():
        raise BadInput(f"{folder}: not a folder")
    npz = folder / "q_tables.npz"
    if not npz.exists():
        raise BadInput(
            f"{folder}: no q_tables.npz; rerun the sweep with --run.save-q-tables to keep the trained tables"
        )
    with _open_npz(npz) as data:
        configs = sorted(int(name[2:]) for name in data.files if name.startswith("q_") and name[2:].isdigit())
        if not configs:
            raise BadInput(f"{npz}: holds no q_<config> arrays")
        if config is None:
            stats = folder / "stats.csv"
            if not stats.exists():
                raise BadInput(f"{folder}: no stats.csv to pick the best configuration; pass --config C")
            config = _best(_read_csv(stats), "final_iqm", "config")
            if config is None:
                raise BadInput(f"{stats}: no configuration has a final_iqm; pass --config C")
        if config not in configs:
            raise BadInput(f"--config {config} is out of range: {folder} holds configurations 0..{len(configs) - 1}")
        missing = [n for n in (f"q_{config}", f"bins_{config}", f"bounds_{config}") if n not in data.files]
        if missing:
            raise BadInput(f"{npz}: missing array {missing[0]}")
        try:
            tables, bins, bounds = data[f"q_{config}"], data[f"bins_{config}"], data[f"bounds_{config}"]
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
            raise BadInput(f"{npz}: cannot read configuration {config} ({exc})") from None
    if tables.ndim != 3:
        raise BadInput(f"{npz}: q_{config} must have shape (seeds, states, 2), got {tables.shape}")
    seeds = tables.shape[0]
    if seed is None:
        summary = folder / "summary.csv"
        if not summary.exists():
            raise BadInput(f"{folder}: no summary.csv to pick the best seed; pass --agent-seed S")
        rows = [r for r in _read_csv(summary) if r.get("config") == str(config)]
        seed = _best(rows, "eval_mean", "seed")
        if seed is None:
            seed = _best(rows, "final_mean", "seed")
        if seed is None:
            raise BadInput(f"{summary}: no score for configuration {config}; pass --agent-seed S")
    if not 0 <= seed < seeds:
        raise BadInput(f"--agent-seed {seed} is out of range: configuration {config} has seeds 0..{seeds - 1}")
    return _check_table(f"{folder.name or folder} config {config} seed {seed}", tables[seed], bins, bounds)


def load_q_table(path: Path) -> Policy:
    """The table in a ``.npz`` file with arrays ``q``, ``bins`` and ``bounds``."""
    if not path.exists():
        raise BadInput(f"{path}: no such file")
    if not path.is_file():
        raise BadInput(f"{path}: not a file")
    with _open_npz(path) as data:
        missing = [n for n in ("q", "bins", "bounds") if n not in data.files]
        if missing:
            raise BadInput(f"{path}: missing array {missing[0]!r} (need q, bins and bounds)")
        try:
            q, bins, bounds = data["q"], data["bins"], data["bounds"]
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
            raise BadInput(f"{path}: cannot read ({exc})") from None
    return _check_table(path.name, q, bins, bounds)


def random_table(seed: int) -> Policy:
    """Standard-normal action values for the seed paper's bins and bounds: a
    fixed random action per state."""
    from cartq_jax.discretize import PAPER_BINS, PAPER_BOUNDS

    rows = int(np.prod(PAPER_BINS))
    q = np.random.default_rng(seed).standard_normal((rows, 2)).astype(np.float32)
    return Policy(q=q, bins=PAPER_BINS, bounds=np.asarray(PAPER_BOUNDS), label="random policy")


def choose_policy(args: Args) -> Policy:
    """Check the source options and load the table they name."""
    sources = [name for name, given in (("--results", args.results), ("--q-table", args.q_table)) if given]
    if args.random:
        sources.append("--random")
    if not sources:
        raise BadInput("nothing to render; pass --results DIR, --q-table FILE.npz or --random")
    if len(sources) > 1:
        raise BadInput(f"pass only one of --results, --q-table and --random, got {' and '.join(sources)}")
    if args.results is None:
        for flag, value in (("--config", args.config), ("--agent-seed", args.agent_seed)):
            if value is not None:
                raise BadInput(f"{flag} needs --results DIR")
    if args.results is not None:
        return load_results(args.results, args.config, args.agent_seed)
    if args.q_table is not None:
        return load_q_table(args.q_table)
    return random_table(args.seed)


def resolve_out(args: Args) -> Path:
    """The output file, checked (its folder is created if needed)."""
    if args.out is not None:
        out = args.out
    elif args.results is not None:
        out = args.results / "plots" / DEFAULT_OUT.name
    else:
        out = DEFAULT_OUT
    if out.suffix.lower() != ".gif":
        raise BadInput(f"--out must end in .gif, got {out}")
    if out.is_dir():
        raise BadInput(f"{out}: is a folder")
    if out.exists() and not args.overwrite:
        raise BadInput(f"{out}: already exists; pass --overwrite to replace it")
    if out.parent.exists() and not out.parent.is_dir():
        raise BadInput(f"{out.parent}: not a folder")
    return out


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = tyro.cli(Args, args=argv, description=__doc__)
    try:
        if args.max_steps < 1:
            raise BadInput(f"--max-steps must be >= 1, got {args.max_steps}")
        if args.stride < 1:
            raise BadInput(f"--stride must be >= 1, got {args.stride}")
        if args.seed < 0:
            raise BadInput(f"--seed must be >= 0, got {args.seed}")
        policy = choose_policy(args)
        out = resolve_out(args)
        out.parent.mkdir(parents=True, exist_ok=True)
    except BadInput as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT

    from cartq_jax.render import render_policy  # imports jax: only once the input is good

    try:
        path, length = render_policy(
            out,
            policy.q,
            bins=policy.bins,
            bounds=policy.bounds,
            seed=args.seed,
            max_steps=args.max_steps,
            stride=args.stride,
            title=f"{policy.label}, start seed {args.seed}",
            overwrite=args.overwrite,
        )
    except (ValueError, FileExistsError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(f"wrote {path}: episode length {length} steps ({policy.label}, start seed {args.seed})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
