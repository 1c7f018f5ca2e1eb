"""Content hashes of a results folder, for the golden-files test.

``python -m tests.golden.hashes DIR`` prints them as JSON. CSVs are hashed
byte for byte; ``results.nc`` and ``q_tables.npz`` by content (names, dtypes,
shapes and array bytes), since their containers carry time stamps.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np


def _array_digest(h, name: str, values: np.ndarray) -> None:
    values = np.asarray(values)
    if values.dtype.kind in "OUS":
        values = np.asarray([str(v) for v in values.ravel()], dtype=str).reshape(values.shape)
    h.update(f"{name} {values.dtype.str} {values.shape}\n".encode())
    h.update(np.ascontiguousarray(values).tobytes())


def folder_hashes(folder: Path) -> dict[str, str]:
    import xarray as xr

    hashes = {name: hashlib.sha256((folder / name).read_bytes()).hexdigest() for name in ("summary.csv", "stats.csv")}
    with np.load(folder / "q_tables.npz", allow_pickle=False) as data:
        h = hashlib.sha256()
        for name in sorted(data.files):
            _array_digest(h, name, data[name])
        hashes["q_tables.npz"] = h.hexdigest()
    ds = xr.load_dataset(folder / "results.nc")
    h = hashlib.sha256()
    for name in sorted(ds.variables):
        _array_digest(h, str(name), ds[name].values)
    hashes["results.nc"] = h.hexdigest()
    return hashes


if __name__ == "__main__":
    print(json.dumps(folder_hashes(Path(sys.argv[1])), indent=2, sort_keys=True))
