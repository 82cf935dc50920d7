"""XLA:CPU settings the library's loops need; programs apply them with `apply_cpu_workarounds()`.

XLA:CPU's concurrency-optimised scheduler (the default in this jaxlib) can
leave a program that runs a `lax.map`/`while` loop beside other work waiting
forever: every worker thread idle, the caller blocked on the result. On the
project's 2-core machine (jaxlib 0.10.2) the expert-metrics loop of `evaluate`
on `simple2d.py:small` hung in 7 of 7 runs (a reproducer calling
`metrics.evaluate_paths` on 20 environments, in 4 of 4), and meta-training's
validation hung five times in about 40 minutes. With
`--xla_cpu_enable_concurrency_optimized_scheduler=false` those evaluation runs
finished 7 of 7 times and full Reptile and FOMAML meta-trainings ran through;
`--xla_cpu_multi_thread_eigen=false` and `--xla_cpu_use_xnnpack=false` did not
help. The flag selects the order XLA:CPU schedules a program's instructions
in (other backends do not read it). XLA parses `XLA_FLAGS` when JAX first
creates a backend (an unknown flag set after `import jax` but before the first
computation is rejected then), so it must be set before the first JAX
computation: `experiments/main.py`, `experiments/benchmark.py` and the
notebooks' first code cell call `mpnet_jax.apply_cpu_workarounds()` first.
Importing `mpnet_jax` does not set it (a library import changes no
environment variable).

To opt out, set the flag yourself in `XLA_FLAGS` (e.g. `=true`).

jaxlib 0.10.2's XLA:CPU computes wrong results for the Panda's evaluation
(`metrics.evaluate_paths` with a world: the collision fraction, each
compilation differently; `tests/core/body_collision_compile_test.py`).
`pyproject.toml` excludes it; `apply_cpu_workarounds()` warns when it finds it.
"""

from __future__ import annotations

import importlib.metadata
import os
import sys
import warnings

CPU_FLAGS = ("--xla_cpu_enable_concurrency_optimized_scheduler=false",)
# jaxlib releases whose XLA:CPU computes wrong results for this library's programs.
MISCOMPILING_JAXLIB = ("0.10.2",)


def apply_cpu_workarounds(environ=os.environ) -> str:
  """Appends each of `CPU_FLAGS` to `XLA_FLAGS` unless that flag is already set.

  Warns when a flag is added after JAX has created its backends (it then has
  no effect in this process). For the process's own environment it also
  registers the unrolled Threefry-2x32 lowering on CPU
  (`mpnet_jax.runtime.threefry`: the same random bits, faster dropout in loops).

  Returns:
    The resulting `XLA_FLAGS`.
  """
  flags = environ.get("XLA_FLAGS", "")
  added = []
  for flag in CPU_FLAGS:
    name = flag.split("=", 1)[0]
    if name not in flags:
      flags = f"{flags} {flag}".strip()
      added.append(flag)
  environ["XLA_FLAGS"] = flags
  if environ is os.environ:
    from mpnet_jax.runtime import threefry

    threefry.unroll_cpu_threefry()
  jaxlib = _jaxlib_version()
  if environ is os.environ and jaxlib in MISCOMPILING_JAXLIB:
    warnings.warn(
      f"jaxlib {jaxlib} miscompiles the Panda's collision fraction on CPU "
      "(tests/core/body_collision_compile_test.py); install another release, e.g. "
      "`pip install 'jax==0.10.1' 'jaxlib==0.10.1'`.",
      RuntimeWarning,
      stacklevel=2,
    )
  if added and environ is os.environ and _backends_initialized():
    warnings.warn(
      f"apply_cpu_workarounds() ran after JAX created its backends, so {' '.join(added)} "
      "(which avoids an XLA:CPU deadlock) has no effect in this process. Call it "
      "before running JAX computations, or set the flag in XLA_FLAGS.",
      RuntimeWarning,
      stacklevel=2,
    )
  return flags


def _jaxlib_version() -> str | None:
  try:
    return importlib.metadata.version("jaxlib")
  except importlib.metadata.PackageNotFoundError:
    return None


def _backends_initialized() -> bool:
  if "jax" not in sys.modules:
    return False
  try:
    from jax._src import xla_bridge

    return bool(xla_bridge.backends_are_initialized())
  except (ImportError, AttributeError):  # A private API: assume the best.
    return False
