"""The example notebooks: up to date with their generator, free of outputs and kernels, and they execute."""

from __future__ import annotations

import ast
import importlib.util
import os

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NOTEBOOK_DIR = os.path.join(ROOT, "notebooks")
CELL_TIMEOUT_S = 600  # per cell; each notebook takes well under a minute on a 2-core CPU

# files each notebook must leave in its output folder (proof that its last steps ran)
EXPECTED_OUTPUTS = {
    "01_quickstart": ["reconstruction.usdc", "reconstruction.ply", "novel_views.png", "inputs.png"],
    "02_ambiguity": ["mask_stages.png", "mask_vs_error.png"],
    "03_budget": ["street_0003.usda"],
}


def _generator():
    path = os.path.join(NOTEBOOK_DIR, "make_notebooks.py")
    spec = importlib.util.spec_from_file_location("_focusgs_make_notebooks", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


GEN = _generator()


def _read(name: str):
    return nbformat.read(os.path.join(NOTEBOOK_DIR, f"{name}.ipynb"), as_version=4)


def test_expected_outputs_cover_every_notebook():
    """The output table names exactly the generator's notebooks."""
    assert sorted(EXPECTED_OUTPUTS) == sorted(GEN.NOTEBOOKS)


@pytest.mark.parametrize("name", GEN.NOTEBOOKS)
def test_notebook_matches_generator(name):
    """The committed .ipynb is exactly what notebooks/make_notebooks.py writes (regenerate after editing cells)."""
    with open(os.path.join(NOTEBOOK_DIR, f"{name}.ipynb"), encoding="utf-8") as f:
        assert f.read() == GEN.notebook_text(name), f"run: python notebooks/make_notebooks.py ({name} is stale)"


@pytest.mark.parametrize("name", GEN.NOTEBOOKS)
def test_notebook_is_clean(name):
    """No outputs or execution counts are committed, and code cells import focusgs_warp but never warp."""
    nb = _read(name)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, f"{name}: no code cells"
    imported = set()
    for cell in code:
        assert cell.outputs == [] and cell.execution_count is None, f"{name}: cell {cell.id} has outputs"
        for node in ast.walk(ast.parse(cell.source)):
            if isinstance(node, ast.Import):
                imported.update(a.name.split(".")[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module:
                imported.add(node.module.split(".")[0])
        assert "@wp." not in cell.source and "wp.kernel" not in cell.source, f"{name}: cell {cell.id} defines kernels"
    assert "warp" not in imported, f"{name}: imports warp directly"
    assert "focusgs_warp" in imported, f"{name}: does not use focusgs_warp"


@pytest.mark.slow
@pytest.mark.parametrize("name", GEN.NOTEBOOKS)
def test_notebook_executes(name, device, tmp_path, monkeypatch):
    """Every cell runs without error (nbclient, kernel python3) and the notebook writes its files to the temp dir."""
    out_root = tmp_path / "out"
    monkeypatch.setenv("FOCUSGS_NOTEBOOK_OUT", str(out_root))  # the kernel inherits this environment
    monkeypatch.setenv("FOCUSGS_NOTEBOOK_DEVICE", str(device))
    nb = _read(name)
    client = nbclient.NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError naming the failing cell
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors, errors
    folder = out_root / name
    missing = [f for f in EXPECTED_OUTPUTS[name] if not (folder / f).is_file()]
    assert not missing, f"{name}: did not write {missing} under {folder}"
