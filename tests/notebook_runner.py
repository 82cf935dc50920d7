"""Runs a notebook under notebooks/ headless, top to bottom (`notebooks_test`, `pipeline_test`)."""

import os

import nbformat
from nbclient import NotebookClient

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_notebook(path: str) -> str:
  """Executes `path` in a fresh kernel (the caller's environment) and returns its text output.

  The kernel inherits this process's environment variables (set them with
  `monkeypatch.setenv`); it runs in the repository root. Fails if any cell
  raised.
  """
  nb = nbformat.read(path, as_version=4)
  client = NotebookClient(
    nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": ROOT}}
  )
  client.execute()
  outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
  errors = [o for o in outputs if o.output_type == "error"]
  assert not errors, errors[0].get("traceback", errors[0])[-3:]
  return "".join(o.get("text", "") for o in outputs)
