"""Every notebook in ``notebooks/`` runs top to bottom, imports only ``cartq_jax`` and the scientific
stack, leaves nothing untracked behind, and none is committed with outputs.

Each notebook is executed with nbclient in its own temporary working folder. Small parameters
(``SMALL_PARAMETERS``) are injected papermill-style: a cell tagged ``injected-parameters`` is placed
right after the cell tagged ``parameters``, so it overrides the defaults. A notebook without an entry
runs with its own defaults. Output folders are never overridden: each notebook writes to its default
``OUT``, which must be git-ignored in ``notebooks/``. ``CHECKS`` then looks at what a notebook produced.
The kernels run with ``JAX_DEBUG_KEY_REUSE=true``, so PRNG key reuse fails there as it does in this
process (``conftest.py``).
"""

from __future__ import annotations

import ast
import os
import subprocess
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
    "01_quickstart.ipynb": {"EPISODES": 30, "SEEDS": 2, "EVAL_EPISODES": 3},
    "02_sweep_analysis.ipynb": {"RESULTS": None},
    "03_paper_reproduction.ipynb": {"RESULTS": None, "SEEDS": 2, "MAX_EPISODES": 150},
}

ALLOWED_IMPORTS = frozenset(
    {"cartq_jax", "numpy", "pandas", "xarray", "matplotlib", "scipy", "jax", "IPython", "PIL"}
) | frozenset(sys.stdlib_module_names)
"""Top-level modules a notebook may import: the package, the scientific stack and the standard library."""


def _check_quickstart(nb, out: Path) -> None:
    with Image.open(out / "best_agent.gif") as gif:
        assert gif.format == "GIF" and gif.n_frames > 1
    for png in ("learning_curves.png", "greedy_evaluation.png"):
        assert (out / png).stat().st_size > 0, png
    assert any(o.get("data", {}).get("image/gif") for c in nb.cells for o in c.get("outputs", []))


def _check_sweep_analysis(nb, out: Path) -> None:
    assert (out / "results.nc").exists()
    (cell,) = _tagged(nb, "cross-check")
    text = "".join(o.get("text", "") for o in cell.outputs if o.output_type == "stream")
    assert "cross-check OK" in text, text
    report = (out / "analysis" / "report.md").read_text()  # section 8: cq.analyze(results)
    assert report.startswith("# Analysis of ") and "P(X > Y)" in report


def _check_paper_reproduction(nb, out: Path) -> None:
    lines = (out / "paper.csv").read_text().splitlines()
    assert lines[0].startswith("seed,episodes_to_threshold,") and len(lines) == 1 + 2, lines
    assert (out / "official" / "results.nc").exists()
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


def _code(cell) -> str:
    """A code cell's Python, IPython magics and shell escapes blanked out."""
    return "\n".join("" if line.lstrip().startswith(("%", "!")) else line for line in cell.source.splitlines())


def parameter_defaults(nb) -> dict[str, object]:
    """The literal values assigned in the cell tagged ``parameters``."""
    defaults = {}
    for cell in _tagged(nb, "parameters"):
        for node in ast.parse(_code(cell)).body:
            if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
                defaults[node.targets[0].id] = ast.literal_eval(node.value)
    return defaults


def imported_modules(nb) -> set[str]:
    """Every module a notebook's code cells import (``import``, ``from``, ``importlib.import_module``)."""
    modules = set()
    for cell in nb.cells:
        if cell.cell_type != "code":
            continue
        for node in ast.walk(ast.parse(_code(cell))):
            if isinstance(node, ast.Import):
                modules.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                modules.add(node.module)
            elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
                name = getattr(node.func, "attr", getattr(node.func, "id", None))
                if name in ("import_module", "__import__") and isinstance(node.args[0].value, str):
                    modules.add(node.args[0].value)
    return modules


def untracked(folder: Path) -> set[str] | None:
    """Untracked, not ignored files under ``folder`` (git's view); None outside a git work tree."""
    try:
        done = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=all", "--", str(folder)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    if done.returncode:
        return None
    return {line[3:] for line in done.stdout.splitlines() if line.startswith("?? ")}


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
    """A first cell that fails unless the kernel runs this test's interpreter with key-reuse checks on."""
    source = "\n".join(
        [
            "import sys",
            f"assert sys.prefix == {sys.prefix!r}, sys.executable",
            "import jax",
            "assert jax.config.jax_debug_key_reuse, 'JAX_DEBUG_KEY_REUSE did not reach the kernel'",
        ]
    )
    return nbformat.v4.new_code_cell(source, metadata={"tags": ["injected-kernel-check"]})


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_runs(path: Path, tmp_path: Path, monkeypatch):
    # The kernel (and anything it starts) imports this checkout, installed or not.
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    monkeypatch.setenv("JAX_DEBUG_KEY_REUSE", "true")  # JAX reads its flags from JAX_<NAME> at import
    nb = nbformat.read(path, as_version=4)
    settings = parameter_defaults(nb) | SMALL_PARAMETERS.get(path.name, {})
    nb = inject_parameters(nb, SMALL_PARAMETERS.get(path.name, {}))
    nb.cells.insert(0, _kernel_check_cell())
    before = untracked(ROOT / "notebooks")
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
        CHECKS[path.name](nb, tmp_path / str(settings["OUT"]))
    if before is not None:
        assert untracked(ROOT / "notebooks") <= before, "the notebook left untracked files in notebooks/"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_imports_only_the_package_and_the_scientific_stack(path: Path):
    modules = imported_modules(nbformat.read(path, as_version=4))
    tops = {m.split(".")[0] for m in modules}
    assert "experiments" not in tops, f"{path.name} imports {sorted(m for m in modules if m.startswith('experiments'))}"
    assert tops <= ALLOWED_IMPORTS, f"{path.name} imports {sorted(tops - ALLOWED_IMPORTS)}"
    assert "cartq_jax" in tops


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_default_outputs_are_git_ignored(path: Path):
    """Run where Jupyter runs it (in ``notebooks/``), a notebook writes its default ``*OUT`` folders
    there: git must ignore them."""
    if untracked(ROOT / "notebooks") is None:
        pytest.skip("not a git work tree")
    folders = {k: v for k, v in parameter_defaults(nbformat.read(path, as_version=4)).items() if k.endswith("OUT")}
    for name, folder in folders.items():
        assert isinstance(folder, str) and folder, f"{path.name}: {name} = {folder!r}"
        probe = (path.parent / folder / "results.nc").relative_to(ROOT).as_posix()
        done = subprocess.run(["git", "check-ignore", "-q", probe], cwd=ROOT, capture_output=True, text=True)
        assert done.returncode == 0, f"{path.name}: {name} = {folder!r}, but git does not ignore {probe} {done.stderr}"


def test_notebooks_are_found():
    names = {p.name for p in NOTEBOOKS}
    assert {"01_quickstart.ipynb", "02_sweep_analysis.ipynb", "03_paper_reproduction.ipynb"} <= names
    assert set(SMALL_PARAMETERS) <= names and set(CHECKS) <= names
    for name in CHECKS:
        assert "OUT" in parameter_defaults(nbformat.read(ROOT / "notebooks" / name, as_version=4)), name


def test_import_scan_sees_every_form():
    nb = nbformat.v4.new_notebook(
        cells=[
            nbformat.v4.new_code_cell("%matplotlib inline\nimport experiments"),
            nbformat.v4.new_code_cell("from experiments.config import expand\nimport numpy as np"),
            nbformat.v4.new_code_cell("import importlib\nm = importlib.import_module('experiments.paper')"),
            nbformat.v4.new_markdown_cell("import nothing"),
        ]
    )
    assert imported_modules(nb) == {"experiments", "experiments.config", "numpy", "importlib", "experiments.paper"}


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
