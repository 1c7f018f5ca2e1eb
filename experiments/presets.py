"""The preset grid files in ``experiments/configs/``."""

from __future__ import annotations

import difflib
from pathlib import Path

from cartq_jax.sweep.config import ConfigError, SweepConfig, load_config

PRESETS_DIR = Path(__file__).resolve().parent / "configs"
"""Directory of the preset grid files (``default.toml``, ``paper.toml``, ``tiny.toml``)."""


def preset_names() -> tuple[str, ...]:
    """Names of the preset files (without ``.toml``), sorted."""
    return tuple(sorted(p.stem for p in PRESETS_DIR.glob("*.toml")))


def load_preset(name: str) -> SweepConfig:
    """Loads the preset ``PRESETS_DIR / f"{name}.toml"`` (e.g. ``"default"``)."""
    names = preset_names()
    if name not in names:
        close = difflib.get_close_matches(name, names, n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise ConfigError(f"{PRESETS_DIR}: unknown preset '{name}'{hint}; valid presets: {', '.join(names)}")
    return load_config(PRESETS_DIR / f"{name}.toml")
