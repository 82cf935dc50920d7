"""Boundary validation shared by the pure modules.

Checks run only on concrete arrays: under `jit`, `vmap` or `grad` the inputs are
tracers and value checks (finiteness) are skipped, while static shape checks
still raise. Every error names the argument, what was seen and what was
expected, as STYLE.md asks.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np


def is_concrete(x) -> bool:
  """True when `x` holds actual values (not a tracer)."""
  return not isinstance(x, jax.core.Tracer)


def check_rank(name: str, x, rank: int | Sequence[int]) -> None:
  """Raises ValueError unless `x.ndim` is `rank` (or one of `rank`)."""
  ranks = (rank,) if isinstance(rank, int) else tuple(rank)
  ndim = np.ndim(x)
  if ndim not in ranks:
    expected = " or ".join(str(r) for r in ranks)
    raise ValueError(
      f"`{name}` must have rank {expected}, got rank {ndim} with shape {np.shape(x)}."
    )


def check_last_dim(name: str, x, dim: int, *, other: str) -> None:
  """Raises ValueError unless the last axis of `x` has size `dim`."""
  if np.shape(x)[-1] != dim:
    raise ValueError(
      f"`{name}` has last dimension {np.shape(x)[-1]} (shape {np.shape(x)}), but "
      f"{other} has dimension {dim}; they must match."
    )


def check_finite(name: str, x) -> None:
  """Raises ValueError when a concrete `x` holds NaN or inf."""
  if x is None or not is_concrete(x):
    return
  arr = np.asarray(x)
  if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
    bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
    raise ValueError(
      f"`{name}` must be finite, but {bad} of its {arr.size} entries are NaN or inf."
    )


def check_nonempty(name: str, x, axis: int = 0) -> None:
  """Raises ValueError when axis `axis` of `x` has size 0."""
  if np.shape(x)[axis] == 0:
    raise ValueError(f"`{name}` must not be empty along axis {axis}, got shape {np.shape(x)}.")


def check_points_cloud(points, cloud, cloud_mask=None):
  """Validates `points [N, D]` against `cloud [M, D]` (and `cloud_mask [M]`).

  Returns:
    `(points, cloud)` as float JAX arrays of the points' dtype.
  """
  import jax.numpy as jnp

  check_rank("points", points, 2)
  check_rank("cloud", cloud, 2)
  check_nonempty("cloud", cloud)
  check_last_dim("points", points, np.shape(cloud)[-1], other="`cloud`")
  check_finite("points", points)
  check_finite("cloud", cloud)
  if cloud_mask is not None and np.shape(cloud_mask) != np.shape(cloud)[:1]:
    raise ValueError(
      f"`cloud_mask` has shape {np.shape(cloud_mask)}, expected {np.shape(cloud)[:1]}."
    )
  points = jnp.asarray(points)
  if not jnp.issubdtype(points.dtype, jnp.floating):
    points = points.astype(jnp.float32)
  return points, jnp.asarray(cloud, dtype=points.dtype)


def check_query(encoding, start, goal):
  """Validates one planning query (`encoding [E]`, `start [D]`, `goal [D]`).

  Returns:
    `(encoding, start, goal)` as JAX arrays of the start's float dtype
    (float32 for integer input).
  """
  import jax.numpy as jnp

  check_rank("encoding", encoding, 1)
  check_rank("start", start, 1)
  check_rank("goal", goal, 1)
  if np.shape(start) != np.shape(goal):
    raise ValueError(
      f"`start` has shape {np.shape(start)} but `goal` has shape {np.shape(goal)}; "
      "they must be the same [D]."
    )
  for name, x in (("encoding", encoding), ("start", start), ("goal", goal)):
    check_finite(name, x)
  start = jnp.asarray(start)
  if not jnp.issubdtype(start.dtype, jnp.floating):
    start = start.astype(jnp.float32)
  return jnp.asarray(encoding, start.dtype), start, jnp.asarray(goal, start.dtype)


def check_nonnegative(name: str, x, *, strict: bool = False) -> None:
  """Raises ValueError when a concrete scalar `x` is NaN, negative (or 0 with `strict`)."""
  if x is None or not is_concrete(x):
    return
  arr = np.asarray(x)
  if arr.dtype.kind not in "biuf" or arr.size == 0:
    raise ValueError(f"`{name}` must be a number, got {x!r}.")
  bad = ~(arr > 0) if strict else ~(arr >= 0)  # NaN fails both.
  if np.any(bad):
    expected = "> 0" if strict else ">= 0"
    raise ValueError(f"`{name}` must be {expected} (and not NaN), got {x!r}.")


def is_int(x) -> bool:
  """True for Python and NumPy integers (bools excluded)."""
  return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))
