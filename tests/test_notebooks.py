"""The notebooks run from top to bottom without an error (executed in a fresh kernel, outputs discarded).

The calibration notebook runs 4 of its 12 iterations here (`JDEM_NOTEBOOK_ITERATIONS`): every cell and every
part of the loop (relaxation, differentiated window, regression, step, estimate, plot) runs, in a third of the
time; its committed outputs are those of the full 12."""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

QUICK_CALIBRATION_ITERATIONS = 4
NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def test_the_contact_law_notebook_is_present() -> None:
    assert "01_contact_law.ipynb" in [path.name for path in NOTEBOOKS]


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[path.name for path in NOTEBOOKS])
def test_notebook_executes(path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("JDEM_NOTEBOOK_ITERATIONS", str(QUICK_CALIBRATION_ITERATIONS))  # the kernel inherits it
    notebook = nbformat.read(path, as_version=4)
    client = NotebookClient(notebook, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}})
    client.execute()  # raises CellExecutionError on the first failing cell
