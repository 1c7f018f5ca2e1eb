"""Sweeps as a library: grids of configurations x seeds, trained by the
engine, written to a results folder and read back.

- :func:`run_sweep` trains a grid or runs a search (a TOML file or a
  :class:`SweepConfig`) and returns its :class:`Results` (a grid's) or
  :class:`SearchResults` (a search's, PBT's included).
- :func:`open_results` reopens a grid's results folder: the xarray Dataset,
  the per-agent and per-configuration tables (pandas), the resolved config
  and the Q-tables; :func:`open_search` reopens a search's.
- :func:`analyze` writes a folder's analysis for a paper
  (:mod:`cartq_jax.sweep.analysis`).
- :func:`load_config` / :func:`parse_config` read grid files
  (:mod:`cartq_jax.sweep.config`).

Heavy dependencies (xarray, pandas, matplotlib) load on first use.
"""

from __future__ import annotations

from cartq_jax.sweep.analysis import analyze
from cartq_jax.sweep.config import ConfigError, RunConfig, SweepConfig, expand, load_config, parse_config
from cartq_jax.sweep.results import Results, SearchResults, open_results, open_search
from cartq_jax.sweep.run import run_sweep

__all__ = [
    "ConfigError",
    "Results",
    "RunConfig",
    "SearchResults",
    "SweepConfig",
    "analyze",
    "expand",
    "load_config",
    "open_results",
    "open_search",
    "parse_config",
    "run_sweep",
]
