"""Every notebook in notebooks/ executes top to bottom in a Jupyter kernel (nbclient), on coarse settings.

The kernel gets ``IMGMESH_NOTEBOOK_QUICK=1`` (each notebook reads it and meshes coarsely) and
``PYTHONPATH`` set to this checkout, so that the notebooks import the code under test from a
clean clone; it starts in ``notebooks/``. Outputs are not written back (the committed notebooks
have none; a test checks that).
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))

nbformat = pytest.importorskip("nbformat", reason="the notebook tests need nbformat (the 'test' extra)")
nbclient = pytest.importorskip("nbclient", reason="the notebook tests need nbclient (the 'test' extra)")


def test_there_are_notebooks():
    assert {p.name for p in NOTEBOOKS} >= {"01_phantom_to_mesh.ipynb", "02_mesh_a_head.ipynb",
                                           "03_oracles_and_phantoms.ipynb"}


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_has_no_outputs(path):
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert not cell.outputs and cell.execution_count is None, f"{path.name}: commit notebooks without outputs"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_executes(path, monkeypatch):
    monkeypatch.setenv("IMGMESH_NOTEBOOK_QUICK", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]))
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(path.parent)}})
    client.execute()  # raises CellExecutionError, with the cell and its traceback, on any error
    errors = [out for cell in nb.cells if cell.cell_type == "code" for out in cell.outputs
              if out.output_type == "error"]
    assert not errors
