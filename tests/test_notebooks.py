"""The notebooks in notebooks/ run top to bottom (nbclient), each under a minute; outputs stay stripped in the
repository, and every plotting cell (one that calls ``plt.show()``) shows its figure as an image."""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs_and_shows_its_figures(path):
    nb = nbformat.read(path, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), "outputs must be stripped"
    NotebookClient(nb, timeout=60, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}).execute()
    plotting = [c for c in nb.cells if c.cell_type == "code" and "plt.show()" in c.source]
    assert plotting, f"{path.name} has no figure"
    for cell in plotting:
        images = [o for o in cell.outputs if "image/png" in o.get("data", {})]
        assert images, f"{path.name}: a plotting cell shows no figure:\n{cell.source[:200]}"
