"""Shared test set-up: CPU only, quiet, deterministic, with the library's XLA:CPU workaround."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")

# The test session is a program that runs the library's loops: like
# `experiments/main.py`, it applies the XLA:CPU workaround before any JAX computation.
import mpnet_jax  # noqa: E402

mpnet_jax.apply_cpu_workarounds()

import jax  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def x64():
  """Runs a test with float64 enabled, restoring the previous setting."""
  with jax.enable_x64(True):
    yield
