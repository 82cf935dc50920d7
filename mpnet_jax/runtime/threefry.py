"""Threefry-2x32 unrolled on XLA:CPU: the same random bits, without a loop per draw.

JAX lowers its PRNG's hash, Threefry-2x32 (20 rounds, a key injection every
4), to a `fori_loop` of 5 iterations on CPU, to keep programs small; other
backends get the 20 rounds unrolled. Inside the planner's `lax.while_loop`
every network call draws three dropout masks, so each call runs three such
loops, and XLA:CPU pays a loop's fixed cost (its condition, its carried
buffers) on every iteration of each. Unrolled, the hash is a few dozen fused
integer operations.

`unroll_cpu_threefry()` registers the unrolled hash as the CPU lowering of
JAX's public `threefry2x32` primitive. The bits are the same: the function
below is the same Threefry-2x32 (Salmon et al. 2011, Random123), checked
against the Random123 known-answer vectors, a NumPy implementation, and
JAX's own lowering in a separate process (`tests/runtime/threefry_test.py`).
It affects programs lowered after the call, not executables compiled before.
`apply_cpu_workarounds()` calls it.

Measured (`simple2d.py:small`'s PNet, 200 seen queries, one lane, pinned to one
core while another job ran on the other): the one-lane pool's step 20.1-20.8
-> 12.1-14.9 us, the single-query planner's mean 1.49 -> 0.91 ms, and its
compilation 7.0 -> 5.6 s.
"""

from __future__ import annotations

import numpy as np

# Threefry-2x32's rotation constants (two alternating groups of 4 rounds) and
# its key-schedule parity constant.
ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
PARITY = 0x1BD11BDA

_REGISTERED = False


def _rotate_left(x, d: int):
  return (x << np.uint32(d)) | (x >> np.uint32(32 - d))


def threefry2x32(key1, key2, x1, x2):
  """Threefry-2x32 of the counters `(x1, x2)` under the key `(key1, key2)`, unrolled.

  Args:
    key1, key2, x1, x2: uint32 arrays of one shape, JAX's (under the lowering)
      or NumPy's (the reference test): only their own operators are used.

  Returns:
    The two uint32 output words.
  """
  ks = (key1, key2, key1 ^ key2 ^ np.uint32(PARITY))
  x = [x1 + ks[0], x2 + ks[1]]
  for i in range(5):
    for r in ROTATIONS[i % 2]:
      x[0] = x[0] + x[1]
      x[1] = x[0] ^ _rotate_left(x[1], r)
    x[0] = x[0] + ks[(i + 1) % 3]
    x[1] = x[1] + ks[(i + 2) % 3] + np.uint32(i + 1)
  return x[0], x[1]


def unroll_cpu_threefry() -> None:
  """Registers the unrolled Threefry-2x32 as XLA:CPU's lowering (once; idempotent)."""
  global _REGISTERED
  if _REGISTERED:
    return
  from jax.extend.core.primitives import threefry2x32_p
  from jax.interpreters import mlir

  def lowering(k1, k2, x1, x2):
    return list(threefry2x32(k1, k2, x1, x2))

  mlir.register_lowering(
    threefry2x32_p, mlir.lower_fun(lowering, multiple_results=True), platform="cpu"
  )
  _REGISTERED = True
