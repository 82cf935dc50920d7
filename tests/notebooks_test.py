"""Executes every notebook under notebooks/ headless, top to bottom."""

import glob
import os

import nbformat
import pytest
from nbclient import NotebookClient

from tests.shared_data import PANDA_MBM

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NOTEBOOKS = sorted(glob.glob(os.path.join(ROOT, "notebooks", "*.ipynb")))

# One worker runs the notebooks one after another (`make test` runs `--dist loadgroup`):
# each loads what an earlier one compiled (the tiny config's training, adaptation and
# evaluation steps) from the session's compilation cache (conftest.py).
pytestmark = pytest.mark.xdist_group("notebooks")


def test_there_are_notebooks():
  names = {os.path.basename(p) for p in NOTEBOOKS}
  assert {"quickstart.ipynb", "meta_learning.ipynb", "reproduce.ipynb"} <= names


@pytest.mark.parametrize("path", NOTEBOOKS, ids=os.path.basename)
def test_notebook_runs(path, monkeypatch):
  monkeypatch.setenv("JAX_PLATFORMS", "cpu")
  monkeypatch.setenv("MPLBACKEND", "Agg")
  nb = nbformat.read(path, as_version=4)
  client = NotebookClient(
    nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": ROOT}}
  )
  client.execute()
  errors = [
    o
    for c in nb.cells
    if c.cell_type == "code"
    for o in c.get("outputs", [])
    if o.output_type == "error"
  ]
  assert not errors
  if os.path.basename(path) == "quickstart.ipynb" and os.path.isfile(
    os.path.join(PANDA_MBM, "problems.tar.bz2")
  ):
    # The Panda section found the files (../shared/panda_mbm) and planned, re-checked.
    text = "".join(
      o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
    )
    assert "solved: True" in text and "float64 re-check free: True" in text, text[-2000:]
