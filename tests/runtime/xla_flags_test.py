"""Tests of the XLA:CPU workaround (`apply_cpu_workarounds`) and of a side-effect-free import."""

import os
import subprocess
import sys
import warnings

import pytest

from mpnet_jax.runtime import _xla_flags

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _python(code: str, **env) -> subprocess.CompletedProcess:
  environ = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
  environ.update(JAX_PLATFORMS="cpu", **env)
  return subprocess.run(
    [sys.executable, "-c", code], cwd=ROOT, env=environ, capture_output=True, text=True
  )


def test_import_has_no_side_effects():
  code = (
    "import os, sys; before = dict(os.environ); import mpnet_jax; "
    "print(dict(os.environ) == before, "
    "sorted(m for m in sys.modules if m.split('.')[0] in ('matplotlib', 'orbax', 'tqdm')))"
  )
  proc = _python(code)
  assert proc.returncode == 0, proc.stderr
  assert proc.stdout.split() == ["True", "[]"]


def test_apply_sets_the_scheduler_flag_and_xla_reads_it():
  # XLA parses XLA_FLAGS when JAX creates its backend and aborts on a flag it
  # does not know: a computation that runs after `apply_cpu_workarounds()` shows
  # that this XLA read (and accepted) the flag in this process.
  code = (
    "import os, mpnet_jax; mpnet_jax.apply_cpu_workarounds(); import jax.numpy as jnp; "
    "jnp.zeros(1).block_until_ready(); print(os.environ['XLA_FLAGS'])"
  )
  proc = _python(code)
  assert proc.returncode == 0, proc.stderr
  assert "--xla_cpu_enable_concurrency_optimized_scheduler=false" in proc.stdout
  # The same check fails for a flag this XLA does not know.
  bad = _python(
    "import jax.numpy as jnp; jnp.zeros(1).block_until_ready()",
    XLA_FLAGS="--xla_cpu_enable_concurrency_optimized_schedulr=false",
  )
  assert bad.returncode != 0


def test_flags_are_appended_once_and_user_settings_win():
  env = {}
  assert _xla_flags.apply_cpu_workarounds(env) == (
    "--xla_cpu_enable_concurrency_optimized_scheduler=false"
  )
  # Idempotent.
  assert _xla_flags.apply_cpu_workarounds(env) == env["XLA_FLAGS"]
  assert env["XLA_FLAGS"].count("concurrency_optimized") == 1
  # Other flags are kept; an explicit user choice is not overridden.
  env = {"XLA_FLAGS": "--xla_cpu_enable_concurrency_optimized_scheduler=true --foo=1"}
  assert _xla_flags.apply_cpu_workarounds(env) == (
    "--xla_cpu_enable_concurrency_optimized_scheduler=true --foo=1"
  )
  env = {"XLA_FLAGS": "--foo=1"}
  assert _xla_flags.apply_cpu_workarounds(env) == (
    "--foo=1 --xla_cpu_enable_concurrency_optimized_scheduler=false"
  )


def test_warns_when_jax_backends_already_exist(monkeypatch):
  import jax.numpy as jnp

  jnp.zeros(1).block_until_ready()  # The backends exist in this process now.
  monkeypatch.setenv("XLA_FLAGS", "--foo=1")
  with pytest.warns(RuntimeWarning, match="no effect"):
    _xla_flags.apply_cpu_workarounds()
  # Nothing to add: no warning.
  with warnings.catch_warnings():
    warnings.simplefilter("error")
    _xla_flags.apply_cpu_workarounds()


_EVALUATION_REPRODUCER = """
import mpnet_jax
mpnet_jax.apply_cpu_workarounds()
import functools, jax, numpy as np
from mpnet_jax.core import metrics
from mpnet_jax.runtime import watchdog
# The reproducer that hung 4 of 4 times without the workaround: the evaluation's
# `lax.map` over dense resamples, once per environment, 20 environments.
rng = np.random.default_rng(0)
measure = jax.jit(functools.partial(
  metrics.evaluate_paths, num_points_l2=64, num_points_collision=400, order=2))
with watchdog.watch(240, "evaluation reproducer"):
  for env in range(20):
    pts = np.cumsum(rng.uniform(0.2, 1.0, (20, 14, 2)), axis=1) - 10.0
    mask = np.ones((20, 14), bool)
    cloud = rng.uniform(-20, 20, (1400, 2)).astype(np.float32)
    m = measure(pts, mask, np.ones(20, bool), pts, mask, cloud, 0.2)
    jax.block_until_ready(m)
    watchdog.kick(f"environment {env}")
print("finished", env + 1)
"""


def test_the_evaluation_reproducer_finishes_under_the_workaround():
  # The watchdog turns a deadlock into exit code 75 instead of a test that waits forever.
  proc = _python(_EVALUATION_REPRODUCER)
  assert proc.returncode == 0, proc.stderr[-3000:]
  assert proc.stdout.split() == ["finished", "20"]


def test_a_miscompiling_jaxlib_is_named_in_a_warning(monkeypatch):
  monkeypatch.setattr(_xla_flags, "_jaxlib_version", lambda: "0.10.2")
  with pytest.warns(RuntimeWarning, match="jaxlib 0.10.2 miscompiles"):
    _xla_flags.apply_cpu_workarounds()
  monkeypatch.setattr(_xla_flags, "_jaxlib_version", lambda: "0.10.1")
  with warnings.catch_warnings():
    warnings.filterwarnings("error", message="jaxlib")
    _xla_flags.apply_cpu_workarounds()
