"""Every notebook in ``notebooks/`` runs top to bottom, and none is committed with outputs.

Each notebook is executed with nbclient in its own temporary working folder. Small parameters
(``SMALL_PARAMETERS``) are injected papermill-style: a cell tagged ``injected-parameters`` is placed
right after the cell tagged ``parameters``, so it overrides the defaults. A notebook without an entry
runs with its own defaults. ``CHECKS`` then looks at what a notebook produced.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
CELL_TIMEOUT_S = 300

SMALL_PARAMETERS: dict[str, dict[str, object]] = {
    "01_quickstart.ipynb": {"EPISODES": 30, "SEEDS": 2, "EVAL_EPISODES": 3, "OUT": "quickstart_out"},
    "02_sweep_analysis.ipynb": {"RESULTS": None, "TINY_OUT": "tiny_sweep"},
    "03_paper_reproduction.ipynb": {"RESULTS": None, "SEEDS": 2, "MAX_EPISODES": 150, "OUT": "paper_small"},
}


def _check_quickstart(nb, cwd: Path) -> None:
    with Image.open(cwd / "quickstart_out" / "best_agent.gif") as gif:
        assert gif.format == "GIF" and gif.n_frames > 1
    for png in ("learning_curves.png", "greedy_evaluation.png"):
        assert (cwd / "quickstart_out" / png).stat().st_size > 0, png
    assert any(o.get("data", {}).get("image/gif") for c in nb.cells for o in c.get("outputs", []))


def _check_sweep_analysis(nb, cwd: Path) -> None:
    assert (cwd / "tiny_sweep" / "results.nc").exists()
    (cell,) = _tagged(nb, "cross-check")
    text = "".join(o.get("text", "") for o in cell.outputs if o.output_type == "stream")
    assert "cross-check OK" in text, text


def _check_paper_reproduction(nb, cwd: Path) -> None:
    lines = (cwd / "paper_small" / "paper.csv").read_text().splitlines()
    assert lines[0].startswith("seed,episodes_to_threshold,") and len(lines) == 1 + 2, lines
    assert (cwd / "paper_small" / "official" / "results.nc").exists()
    (figure,) = _tagged(nb, "paper-figure")
    assert any(o.get("data", {}).get("image/png") for o in figure.outputs), "the figure cell drew no image"
    (cell,) = _tagged(nb, "conclusion")
    text = "".join(o.get("text", "") for o in cell.outputs if o.output_type == "stream")
    assert "of 2 seeds crossed" in text, text


CHECKS: dict[str, Callable[[nbformat.NotebookNode, Path], None]] = {
    "01_quickstart.ipynb": _check_quickstart,
    "02_sweep_analysis.ipynb": _check_sweep_analysis,
    "03_paper_reproduction.ipynb": _check_paper_reproduction,
}


def _tagged(nb, tag: str) -> list:
    return [c for c in nb.cells if tag in c.get("metadata", {}).get("tags", [])]


def inject_parameters(nb, parameters: dict[str, object]):
    """Add an ``injected-parameters`` cell after the ``parameters`` cell (papermill style)."""
    nb.cells = [c for c in nb.cells if "injected-parameters" not in c.metadata.get("tags", [])]
    if not parameters:
        return nb
    index = [i for i, c in enumerate(nb.cells) if "parameters" in c.metadata.get("tags", [])]
    assert len(index) == 1, "a notebook given parameters needs exactly one cell tagged 'parameters'"
    source = "\n".join(f"{name} = {value!r}" for name, value in parameters.items())
    cell = nbformat.v4.new_code_cell(source, metadata={"tags": ["injected-parameters"]})
    nb.cells.insert(index[0] + 1, cell)
    return nb


def _kernel_check_cell():
    """A first cell that fails unless the kernel runs this test's interpreter."""
    source = f"import sys\nassert sys.prefix == {sys.prefix!r}, sys.executable"
    return nbformat.v4.new_code_cell(source, metadata={"tags": ["injected-kernel-check"]})


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_runs(path: Path, tmp_path: Path, monkeypatch):
    # The kernel (and anything it starts) imports this checkout, installed or not.
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    nb = inject_parameters(nbformat.read(path, as_version=4), SMALL_PARAMETERS.get(path.name, {}))
    nb.cells.insert(0, _kernel_check_cell())
    client = NotebookClient(
        nb,
        timeout=CELL_TIMEOUT_S,
        kernel_name="python3",
        resources={"metadata": {"path": str(tmp_path)}},
    )
    client.execute()  # raises CellExecutionError on the first failing cell
    errors = [o for c in nb.cells for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors, errors
    if path.name in CHECKS:
        CHECKS[path.name](nb, tmp_path)


def test_notebooks_are_found():
    names = {p.name for p in NOTEBOOKS}
    assert {"01_quickstart.ipynb", "02_sweep_analysis.ipynb"} <= names
    assert set(SMALL_PARAMETERS) <= names and set(CHECKS) <= names


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_committed_notebook_has_no_outputs(path: Path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            assert cell.outputs == [], f"cell {i} has outputs"
            assert cell.execution_count is None, f"cell {i} has an execution count"
        assert "injected-parameters" not in cell.metadata.get("tags", []), f"cell {i} is an injected cell"
    assert len(_tagged(nb, "parameters")) <= 1
