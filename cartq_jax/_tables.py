"""The one writer of tables: CSV text and GitHub Markdown tables.

Every CSV file and every Markdown table of a results folder, a report or a
study is written here, so they all read alike: CSV with ``\\n`` line ends,
``true``/``false`` flags, floats in their shortest round-trip form and NaN as
an empty cell; Markdown with ``|`` escaped in cells and one line per row.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["cell", "csv_text", "markdown"]


def cell(value: Any) -> Any:
    """One CSV cell: NaN empty, flags ``true``/``false``, floats in their shortest
    round-trip form (numpy floats in their own precision), numpy integers as ints;
    anything else as it is (strings are written unchanged)."""
    if isinstance(value, float | np.floating) and np.isnan(value):
        return ""
    if isinstance(value, bool | np.bool_):
        return str(bool(value)).lower()
    if isinstance(value, np.floating):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, np.integer):
        return int(value)
    return value


def csv_text(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """``header`` and ``rows`` as CSV text, each value through :func:`cell`."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows([cell(v) for v in row] for row in rows)
    return buffer.getvalue()


def _markdown_cell(text: Any) -> str:
    """Cell text: pipes escaped (labels such as ``11·11·11·11|±2.4,...`` hold them), no line breaks."""
    return str(text).replace("|", "\\|").replace("\n", " ")


def markdown(headers: Sequence[Any], rows: Sequence[Sequence[Any]], align: str = "") -> list[str]:
    """A GitHub Markdown table, one string per line. ``align`` has one letter per
    column: ``l`` (``:---``), ``r`` (``---:``) or ``-`` (``---``, the renderer's
    default); columns past its end get ``-``."""
    specs = {"l": ":---", "r": "---:", "-": "---"}
    align = align.ljust(len(headers), "-")
    lines = [
        "| " + " | ".join(_markdown_cell(h) for h in headers) + " |",
        "|" + "|".join(specs[a] for a in align) + "|",
    ]
    return lines + ["| " + " | ".join(_markdown_cell(v) for v in row) + " |" for row in rows]
