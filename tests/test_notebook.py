"""The walkthrough notebook runs headless against the shipped checkpoint."""

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOK = ROOT / "analysis" / "protocols.ipynb"


@pytest.mark.skipif(not (ROOT / "trained" / "switch3_dial" / "checkpoint.pt").exists(),
                    reason="trained/switch3_dial is not exported yet")
def test_notebook_executes():
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                                     resources={"metadata": {"path": str(ROOT / "analysis")}})
    client.execute()
    outputs = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert "fidelity" in text and "capacity" in text and "worth at most" in text
    assert "topographic_similarity            1.000" in text  # the record built by hand
    assert "protocol 2: colourdigit_dialns" in text  # shared and -NS: two protocols
    assert "I(message; object) = 2.000 bits" in text  # the Lewis game, one file
    assert "After the best relabelling" in text and "runs formed a protocol" in text


def test_the_committed_notebook_is_executed():
    """A reader who opens the notebook in the repository sees its output and figures."""
    nbformat = pytest.importorskip("nbformat")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    code = [cell for cell in nb.cells if cell.cell_type == "code"]
    assert all(cell.outputs for cell in code)
    outputs = [o for cell in code for o in cell.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    assert sum("image/png" in o.get("data", {}) for o in outputs) >= 5
