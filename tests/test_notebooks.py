"""The notebooks run from top to bottom without an error (executed in a fresh kernel, outputs discarded)."""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
# the calibration notebook calibrates the cell of tests/test_calibration_loop.py with its windows: on their worker,
# after them, it finds their compiled programs in the suite's compilation cache (tests/small_ring.py)
SHARES_PROGRAMS_WITH = {"03_calibration.ipynb": "calibration"}


def test_the_contact_law_notebook_is_present() -> None:
    assert "01_contact_law.ipynb" in [path.name for path in NOTEBOOKS]


@pytest.mark.slow
@pytest.mark.parametrize(
    "path",
    [pytest.param(path, id=path.name, marks=[pytest.mark.xdist_group(SHARES_PROGRAMS_WITH[path.name])] if path.name in SHARES_PROGRAMS_WITH else [])
     for path in NOTEBOOKS],
)
def test_notebook_executes(path: Path) -> None:
    notebook = nbformat.read(path, as_version=4)
    client = NotebookClient(notebook, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}})
    client.execute()  # raises CellExecutionError on the first failing cell
