"""Numerically safe primitives shared by the pure modules."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def safe_sqrt(sq: jax.Array) -> jax.Array:
  """Square root whose value and gradient are 0 (not NaN) at 0 or below.

  NaN stays NaN, in value and gradient, so bad data is not hidden as a zero.
  """
  zero = sq <= 0  # False for NaN.
  return jnp.where(zero, 0.0, jnp.sqrt(jnp.where(zero, 1.0, sq)))


def safe_norm(x: jax.Array, axis: int = -1) -> jax.Array:
  """Euclidean norm along `axis` whose gradient at zero is zero instead of NaN."""
  return safe_sqrt(jnp.sum(jnp.square(x), axis=axis))


def previous_real_index(mask: jax.Array) -> jax.Array:
  """`[T]` index of the latest True entry strictly before each index, or -1.

  For a padded path, segment `i` of the polyline through the real points runs
  from `points[previous_real_index(mask)[i]]` to `points[i]` wherever `mask[i]`
  is True and the index is not -1.
  """
  idx = jnp.arange(mask.shape[0])
  last_real = jax.lax.cummax(jnp.where(mask, idx, -1), axis=0)
  return jnp.concatenate([jnp.full((1,), -1, last_real.dtype), last_real[:-1]])
