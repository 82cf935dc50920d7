"""Shared test set-up: CPU only, quiet, deterministic, with the library's XLA:CPU workaround.

The session shares one JAX persistent compilation cache, in a fresh temporary
folder removed at the end: with `-n 2` both workers, and the processes the
tests start (launcher runs, notebook kernels), inherit its environment
variables, so a computation compiled once in the session (the tiny config's
training, adaptation, evaluation and planning steps) is loaded, not
recompiled, by every later process or jitted function that lowers the same
program. A `JAX_COMPILATION_CACHE_DIR` set by the caller is used as it is.
"""

import os
import shutil
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")

# Before JAX is imported (it reads these variables then). Set here, in the process that
# starts the session (xdist's controller), the workers find them and use the same folder.
_OWN_CACHE = None
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
  _OWN_CACHE = tempfile.mkdtemp(prefix="mpnet_jax_test_cache_")
  os.environ["JAX_COMPILATION_CACHE_DIR"] = _OWN_CACHE
  # A size limit turns on the cache's file lock: processes never read a half-written entry.
  os.environ.setdefault("JAX_COMPILATION_CACHE_MAX_SIZE", str(16 * 2**30))

# The suite compiles hundreds of tiny programs and runs each for milliseconds: XLA:CPU's
# LLVM optimisation costs more than it saves there (body_collision_test and
# robot_checker_test: 162 s at the default level, 95 s at 0, under a load of 4). Results
# agree within the tests' tolerances; benchmarks and programs keep the default.
# For the same reason the suite compiles fusions with XLA:CPU's elemental emitters, not its
# MLIR fusion emitters (`--xla_cpu_use_fusion_emitters=false`): on jaxlib 0.10.1, the
# planner, spline, meta and collision tests took 196 s with the fusion emitters and 113 s
# without, one run right after the other, nothing else running.
for flag in ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false"):
  if flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()

# The test session is a program that runs the library's loops: like
# `experiments/main.py`, it applies the XLA:CPU workaround before any JAX computation.
import mpnet_jax  # noqa: E402

mpnet_jax.apply_cpu_workarounds()

import jax  # noqa: E402
import pytest  # noqa: E402


def pytest_unconfigure(config):
  del config
  if _OWN_CACHE is not None:
    shutil.rmtree(_OWN_CACHE, ignore_errors=True)


@pytest.fixture
def x64():
  """Runs a test with float64 enabled, restoring the previous setting."""
  with jax.enable_x64(True):
    yield
