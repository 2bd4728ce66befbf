"""examples/tutorial.ipynb runs top to bottom (nbclient, a real Python kernel)."""

import pytest

from helpers import ROOT

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")


def test_tutorial_notebook_runs_top_to_bottom():
    path = ROOT / "examples" / "tutorial.ipynb"
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=240, kernel_name="python3",
                                     resources={"metadata": {"path": str(path.parent)}})
    client.execute()  # raises CellExecutionError, with the cell and its traceback, on an error
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    text = "".join(o.get("text", "") for o in outputs if o.get("output_type") == "stream")
    assert "RMS tip error after the lead-in" in text and "tip after 1 s at" in text
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 3
