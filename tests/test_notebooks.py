"""The notebooks run top to bottom in a fresh kernel (with few runs), so they cannot rot; the
stored copies carry their outputs (``notebooks/execute.py`` writes them)."""

from __future__ import annotations

import os
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


# ../shared/data beside the repository (as in CI), or FG_REFINE_DATA
DATA = Path(os.environ.get("FG_REFINE_DATA",
                           Path(__file__).resolve().parents[1].parent / "shared" / "data"))


@pytest.mark.parametrize("name", ["01_quickstart.ipynb", "02_reproduce_paper.ipynb",
                                  "03_real_uwb.ipynb", "04_own_fix.ipynb",
                                  "05_centralized.ipynb"])
def test_notebook_runs(name, monkeypatch, tmp_path):
    if name.startswith("03") and not (DATA / "murp").is_dir():
        pytest.skip(f"real data not found at {DATA}")
    stored = nbformat.read(NOTEBOOKS / name, as_version=4)
    code = [cell for cell in stored.cells if cell.cell_type == "code"]
    # stored executed, in order, without an error: a reader sees what the code gives
    assert [cell.execution_count for cell in code] == list(range(1, len(code) + 1))
    assert not [o for cell in code for o in cell.outputs if o.output_type == "error"]
    monkeypatch.setenv("FG_REFINE_RUNS", "3")
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3",
                   resources={"metadata": {"path": str(tmp_path)}}).execute()
    outputs = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(images) >= {"01": 1, "02": 4, "03": 3, "04": 2, "05": 1}[name[:2]]
    if name.startswith("01"):
        text = "".join(o.get("text", "") for o in outputs)
        assert "flagged=[9]" in text  # the spoofer is caught
        # no run count in this one: the stored text is what the code prints today
        assert text == "".join(o.get("text", "") for cell in code for o in cell.outputs)
