"""Tests of the unrolled Threefry-2x32 lowering (`mpnet_jax.runtime.threefry`): the same bits."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.core.primitives import threefry2x32_p

from mpnet_jax.runtime import threefry

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# Random123's known-answer vectors for Threefry-2x32 with 20 rounds (also JAX's
# own test vectors): (key, counter) -> output.
KNOWN_ANSWERS = (
  ((0x00000000, 0x00000000), (0x00000000, 0x00000000), (0x6B200159, 0x99BA4EFE)),
  ((0xFFFFFFFF, 0xFFFFFFFF), (0xFFFFFFFF, 0xFFFFFFFF), (0x1CB996FC, 0xBB002BE7)),
  ((0x13198A2E, 0x03707344), (0x243F6A88, 0x85A308D3), (0xC4923A9C, 0x483DF7A0)),
)


def _numpy_threefry(key, counts):
  """Threefry-2x32, written out from the Random123 specification in NumPy uint32."""
  k = [np.uint32(key[0]), np.uint32(key[1])]
  k.append(k[0] ^ k[1] ^ np.uint32(0x1BD11BDA))
  x0, x1 = counts[0].astype(np.uint32) + k[0], counts[1].astype(np.uint32) + k[1]
  rot = ((13, 15, 26, 6), (17, 29, 16, 24))
  with np.errstate(over="ignore"):
    for block in range(5):
      for r in rot[block % 2]:
        x0 = x0 + x1
        x1 = ((x1 << np.uint32(r)) | (x1 >> np.uint32(32 - r))) ^ x0
      x0 = x0 + k[(block + 1) % 3]
      x1 = x1 + k[(block + 2) % 3] + np.uint32(block + 1)
  return x0, x1


def _lowered(k1, k2, x1, x2):
  return jax.jit(lambda *a: threefry2x32_p.bind(*a))(k1, k2, x1, x2)


def test_known_answers_through_the_registered_lowering():
  threefry.unroll_cpu_threefry()
  threefry.unroll_cpu_threefry()  # Idempotent.
  for key, count, expected in KNOWN_ANSWERS:
    args = [jnp.asarray(np.array([v], np.uint32)) for v in (*key, *count)]
    out = _lowered(*args)
    assert [int(o[0]) for o in out] == list(expected)


def test_matches_numpy_on_random_keys_and_counters():
  threefry.unroll_cpu_threefry()
  rng = np.random.default_rng(0)
  for _ in range(3):
    key = rng.integers(0, 2**32, 2, dtype=np.uint32)
    counts = rng.integers(0, 2**32, (2, 1000), dtype=np.uint32)
    want = _numpy_threefry(key, counts)
    got = _lowered(
      jnp.full(1000, key[0], jnp.uint32), jnp.full(1000, key[1], jnp.uint32),
      jnp.asarray(counts[0]), jnp.asarray(counts[1]),
    )  # fmt: skip
    np.testing.assert_array_equal(np.asarray(got[0]), want[0])
    np.testing.assert_array_equal(np.asarray(got[1]), want[1])
    # The NumPy evaluation of the library's own function, too.
    np.testing.assert_array_equal(
      threefry.threefry2x32(np.full(1000, key[0]), np.full(1000, key[1]), *counts)[1], want[1]
    )


_DRAWS = """
import hashlib, sys
import jax, jax.numpy as jnp, numpy as np
if sys.argv[1] == "unrolled":
  from mpnet_jax.runtime import threefry
  threefry.unroll_cpu_threefry()
key = jax.random.PRNGKey(7)
def draws(key):
  a, b = jax.random.split(key)
  mask = jax.random.bernoulli(jax.random.fold_in(a, 3), 0.9, (3, 256))
  return jax.random.uniform(b, (4099,)), mask, jax.random.split(b, 5)
body = lambda i, acc: acc + jax.random.uniform(jax.random.fold_in(key, i), (8,))
looped = jax.jit(lambda k: jax.lax.fori_loop(0, 50, body, jnp.zeros(8)))(key)
out = jax.jit(draws)(key) + (looped,)
raw = lambda x: jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x
print(hashlib.sha256(b"".join(np.asarray(raw(x)).tobytes() for x in out)).hexdigest())
"""


def test_the_same_bits_as_jax_s_own_cpu_lowering():
  def run(mode):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.update(JAX_PLATFORMS="cpu")
    proc = subprocess.run(
      [sys.executable, "-c", _DRAWS, mode], cwd=ROOT, env=env, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.strip()

  assert run("unrolled") == run("jax")


def test_the_rolled_loop_is_gone_from_a_dropout_draw():
  threefry.unroll_cpu_threefry()
  text = (
    jax.jit(lambda k: jax.random.bernoulli(k, 0.9, (256,))).lower(jax.random.PRNGKey(0)).as_text()
  )
  assert "while" not in text
