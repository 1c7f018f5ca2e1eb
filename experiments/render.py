"""``python -m experiments.render``: watch the bot. Plays one greedy CartPole
episode of a Q-table and writes it as an animated GIF.

The table comes from one of three sources:

* ``--results DIR``: a sweep results folder (its ``q_tables.npz``: the best
  configuration's tables, or every configuration's with ``--run.save-q-tables``).
  By default the best configuration (highest
  ``final_iqm`` in ``stats.csv``) and its best seed (highest ``eval_mean`` in
  ``summary.csv``, else highest ``final_mean``); ``--config C`` and
  ``--agent-seed S`` pick another.
* ``--q-table FILE.npz``: one table, with arrays ``q`` (shape ``(prod(bins),
  2)``), ``bins`` (4 ints) and ``bounds`` (4 ``(low, high)`` pairs).
* ``--random``: a table of random values with the seed paper's 11x11x11x11
  bins, i.e. an untrained, random policy, to see the pole fall.

The episode is played under Gymnasium's CartPole-v1 physics, from a start state
drawn with ``--seed``, for at most ``--max-steps`` steps. The written path and
the episode length are printed.
"""

from __future__ import annotations

import dataclasses
import sys
import zipfile
from pathlib import Path

import numpy as np
import tyro

from cartq_jax._errors import InputError
from cartq_jax.render import check_policy
from cartq_jax.sweep.results import Results, open_results
from experiments import _cli

DEFAULT_OUT = Path("bot.gif")
"""Output file unless ``--out`` is given (without ``--results``)."""


@dataclasses.dataclass(frozen=True)
class Args:
    """Render one greedy CartPole episode of a Q-table (the bot) as an animated GIF."""

    results: Path | None = None
    """Sweep results folder with q_tables.npz (the best configuration's; every one's with --run.save-q-tables)."""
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


@dataclasses.dataclass(frozen=True)
class Policy:
    """A table to render and where it came from."""

    q: np.ndarray
    bins: tuple[int, ...]
    bounds: np.ndarray
    label: str


def _check_table(source: str, q: np.ndarray, bins: np.ndarray, bounds: np.ndarray) -> Policy:
    if bins.dtype.kind == "f" and np.all(np.isfinite(bins)) and np.all(bins == np.round(bins)):
        bins = bins.astype(np.int64)  # e.g. saved as floats
    if not np.issubdtype(q.dtype, np.number) or not np.issubdtype(bounds.dtype, np.number):
        raise InputError(f"{source}: q and bounds must be numbers, got dtypes {q.dtype} and {bounds.dtype}")
    try:
        _, table = check_policy(q, bins, bounds)
    except ValueError as exc:
        raise InputError(f"{source}: {exc}") from None
    return Policy(q=table, bins=tuple(int(b) for b in bins), bounds=bounds.astype(np.float64), label=source)


def _pick_config(results: Results, config: int | None) -> int:
    """``config``, checked, or the configuration with the best ``final_iqm``."""
    if config is None:
        config = results.best_config("final_iqm") if "final_iqm" in results.configs else None
        if config is None:
            raise InputError(f"{results.path / 'stats.csv'}: no configuration has a final_iqm; pass --config C")
    count = len(results.configs)
    if not 0 <= config < count:
        raise InputError(f"--config {config} is out of range: {results.path} holds configurations 0..{count - 1}")
    return config


def _pick_seed(results: Results, config: int, seed: int | None, seeds: int) -> int:
    """``seed``, checked, or the seed of ``config`` with the best ``eval_mean``
    (``final_mean`` if none has one)."""
    for column in ("eval_mean", "final_mean"):
        if seed is None and column in results.agents:
            seed = results.best_seed(config, column)
    if seed is None:
        summary = results.path / "summary.csv"
        raise InputError(f"{summary}: no score for configuration {config}; pass --agent-seed S")
    if not 0 <= seed < seeds:
        raise InputError(f"--agent-seed {seed} is out of range: configuration {config} has seeds 0..{seeds - 1}")
    return seed


def load_results(folder: Path, config: int | None, seed: int | None) -> Policy:
    """The table of configuration ``config``, seed ``seed`` of a results folder
    (each by default the best)."""
    if not folder.exists():
        raise InputError(f"{folder}: no such folder")
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder")
    results = open_results(folder)
    config = _pick_config(results, config)
    params = results.expanded()[config]
    if params.get("tilings", 1) != 1 or params.get("edges") is not None:
        kind = "tile coding" if params.get("tilings", 1) != 1 else "explicit edges"
        raise InputError(f"{folder}: configuration {config} uses {kind}; render plays linspace-bin tables only")
    tables = results.q_tables(config)
    if tables.q.ndim != 3:
        raise InputError(
            f"{folder / 'q_tables.npz'}: q_{config} must have shape (seeds, states, 2), got {tables.q.shape}"
        )
    seed = _pick_seed(results, config, seed, seeds=tables.q.shape[0])
    label = f"{folder.name or folder} config {config} seed {seed}"
    return _check_table(label, tables.q[seed], tables.bins, tables.bounds)


def load_q_table(path: Path) -> Policy:
    """The table in a ``.npz`` file with arrays ``q``, ``bins`` and ``bounds``."""
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if not path.is_file():
        raise InputError(f"{path}: not a file")
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [n for n in ("q", "bins", "bounds") if n not in data.files]
            if missing:
                raise InputError(f"{path}: missing array {missing[0]!r} (need q, bins and bounds)")
            q, bins, bounds = data["q"], data["bins"], data["bounds"]
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"{path}: not a readable .npz file ({exc})") from None
    return _check_table(path.name, q, bins, bounds)


def random_table(seed: int) -> Policy:
    """Standard-normal action values for the seed paper's bins and bounds: a
    fixed random action per state."""
    from cartq_jax.discretize import PAPER_BINS, PAPER_BOUNDS

    rows = int(np.prod(PAPER_BINS))
    q = np.random.default_rng(seed).standard_normal((rows, 2)).astype(np.float32)
    return Policy(q=q, bins=PAPER_BINS, bounds=np.asarray(PAPER_BOUNDS), label="random policy")


def check_options(args: Args) -> None:
    """The numeric options and the table sources, before anything is read."""
    for flag, value, low in (
        ("--max-steps", args.max_steps, 1),
        ("--stride", args.stride, 1),
        ("--seed", args.seed, 0),
    ):
        if value < low:
            raise InputError(f"{flag} must be >= {low}, got {value}")
    sources = [name for name, given in (("--results", args.results), ("--q-table", args.q_table)) if given]
    sources += ["--random"] if args.random else []
    if not sources:
        raise InputError("nothing to render; pass --results DIR, --q-table FILE.npz or --random")
    if len(sources) > 1:
        raise InputError(f"pass only one of --results, --q-table and --random, got {' and '.join(sources)}")
    if args.results is None:
        for flag, value in (("--config", args.config), ("--agent-seed", args.agent_seed)):
            if value is not None:
                raise InputError(f"{flag} needs --results DIR")


def choose_policy(args: Args) -> Policy:
    """Load the table the (checked) source options name."""
    if args.results is not None:
        return load_results(args.results, args.config, args.agent_seed)
    if args.q_table is not None:
        return load_q_table(args.q_table)
    return random_table(args.seed)


def resolve_out(args: Args) -> Path:
    """The output file, checked, its folder created if needed."""
    if args.out is not None:
        out = args.out
    elif args.results is not None:
        out = args.results / "plots" / DEFAULT_OUT.name
    else:
        out = DEFAULT_OUT
    if out.suffix.lower() != ".gif":
        raise InputError(f"--out must end in .gif, got {out}")
    if out.is_dir():
        raise InputError(f"{out}: is a folder")
    if out.exists() and not args.overwrite:
        raise InputError(f"{out}: already exists; pass --overwrite to replace it")
    if out.parent.exists() and not out.parent.is_dir():
        raise InputError(f"{out.parent}: not a folder")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{out.parent}: cannot create the folder ({exc.strerror})") from None
    return out


@_cli.entry_point
def main(argv: list[str]) -> int:
    args = tyro.cli(Args, args=argv, description=__doc__)
    check_options(args)
    policy = choose_policy(args)
    out = resolve_out(args)
    from cartq_jax.render import render_policy  # imports matplotlib: only once the input is good

    title = f"{policy.label}, start seed {args.seed}"
    options = {"seed": args.seed, "max_steps": args.max_steps, "stride": args.stride, "overwrite": args.overwrite}
    try:
        path, length = render_policy(out, policy.q, bins=policy.bins, bounds=policy.bounds, title=title, **options)
    except (ValueError, FileExistsError, FileNotFoundError) as exc:
        raise InputError(str(exc)) from None
    print(f"wrote {path}: episode length {length} steps ({title})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
