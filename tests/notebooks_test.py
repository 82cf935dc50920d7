"""Executes every notebook under notebooks/ headless, top to bottom.

`reproduce.ipynb` runs the whole tiny study (`pipeline.run_all`), the run
`tests/experiments/pipeline_test.py` makes through the launcher: it runs there,
on that module's study (`MPNET_WORKDIR`), so the study is computed once.
"""

import glob
import os

import pytest

from tests.notebook_runner import ROOT, run_notebook
from tests.shared_data import PANDA_MBM

NOTEBOOKS = sorted(glob.glob(os.path.join(ROOT, "notebooks", "*.ipynb")))
# Run on the pipeline test's study workdir, in that module.
ON_THE_STUDY = ("reproduce.ipynb",)

# One worker runs the notebooks one after another (`make test` runs `--dist loadgroup`):
# each loads what an earlier one compiled (the tiny config's training, adaptation and
# evaluation steps) from the session's compilation cache (conftest.py).
pytestmark = pytest.mark.xdist_group("notebooks")


def test_there_are_notebooks():
  names = {os.path.basename(p) for p in NOTEBOOKS}
  assert {"quickstart.ipynb", "meta_learning.ipynb", *ON_THE_STUDY} <= names


@pytest.mark.parametrize(
  "path", [p for p in NOTEBOOKS if os.path.basename(p) not in ON_THE_STUDY], ids=os.path.basename
)
def test_notebook_runs(path, monkeypatch):
  monkeypatch.setenv("JAX_PLATFORMS", "cpu")
  monkeypatch.setenv("MPLBACKEND", "Agg")
  text = run_notebook(path)
  if os.path.basename(path) == "quickstart.ipynb" and os.path.isfile(
    os.path.join(PANDA_MBM, "problems.tar.bz2")
  ):
    # The Panda section found the files (../shared/panda_mbm) and planned, re-checked.
    assert "solved: True" in text and "float64 re-check free: True" in text, text[-2000:]
