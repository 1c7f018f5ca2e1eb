"""Content hashes of a results folder, for the golden-files test.

``python -m tests.golden.hashes DIR`` prints them as JSON: one hash per CSV
column (``summary.csv:gamma``), per ``results.nc`` variable and per
``q_tables.npz`` array (names, dtypes, shapes and bytes; the containers carry
time stamps). Per-column hashes let a later version add columns (new grid
axes) while every column the golden folder had must stay byte-identical.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import sys
from pathlib import Path

import numpy as np


def _array_digest(name: str, values: np.ndarray) -> str:
    values = np.asarray(values)
    if values.dtype.kind in "OUS":
        values = np.asarray([str(v) for v in values.ravel()], dtype=str).reshape(values.shape)
    h = hashlib.sha256(f"{name} {values.dtype.str} {values.shape}\n".encode())
    h.update(np.ascontiguousarray(values).tobytes())
    return h.hexdigest()


def _column_digests(path: Path) -> dict[str, str]:
    rows = list(csv.reader(io.StringIO(path.read_text(encoding="utf-8"), newline="")))
    header, body = rows[0], rows[1:]
    return {
        f"{path.name}:{name}": hashlib.sha256("\n".join(row[j] for row in body).encode()).hexdigest()
        for j, name in enumerate(header)
    }


def folder_hashes(folder: Path) -> dict[str, str]:
    import xarray as xr

    hashes = {**_column_digests(folder / "summary.csv"), **_column_digests(folder / "stats.csv")}
    with np.load(folder / "q_tables.npz", allow_pickle=False) as data:
        hashes.update({f"q_tables.npz:{name}": _array_digest(name, data[name]) for name in data.files})
    ds = xr.load_dataset(folder / "results.nc")
    hashes.update({f"results.nc:{name}": _array_digest(str(name), ds[name].values) for name in ds.variables})
    return hashes


if __name__ == "__main__":
    print(json.dumps(folder_hashes(Path(sys.argv[1])), indent=2, sort_keys=True))
