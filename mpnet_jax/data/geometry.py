"""Box geometry of the data layer: batched segment checks and query validation.

The segment/box test is `mpnet_jax.core.metrics.segments_in_collision` (the
slab test of `mpnet_jax.worlds.geometry` in float32, jitted), padded to a few
batch sizes; `mpnet_jax.planners.classical` has the float64 NumPy form that
the planners' final checks use, and `path_cost` (re-exported here).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np

from mpnet_jax.data import environments
from mpnet_jax.planners.classical import path_cost  # noqa: F401 (re-exported)

# Segment checks are padded to these batch sizes so that jit compiles a few
# shapes only.
_SEGMENT_BUCKETS = (256, 4096, 65536)


@functools.lru_cache(maxsize=1)
def _jitted_segments_in_collision():
  import jax

  from mpnet_jax.core import metrics

  return jax.jit(metrics.segments_in_collision)


def segments_hit(
  starts: np.ndarray, ends: np.ndarray, box_centers: np.ndarray, box_sizes: np.ndarray
) -> np.ndarray:
  """Batched exact segment/box test through `mpnet_jax.core.metrics`.

  Pads and chunks the batch to a few fixed sizes, so that repeated calls reuse
  compiled code.

  Args:
    starts: `[S, D]` segment starts.
    ends: `[S, D]` segment ends.
    box_centers: `[K, D]` box centres.
    box_sizes: `[K, D]` full box sizes.

  Returns:
    `[S]` bool NumPy array, True where a segment meets a closed box.
  """
  starts = np.asarray(starts, np.float64).reshape(-1, np.shape(box_centers)[-1])
  ends = np.asarray(ends, np.float64).reshape(starts.shape)
  num = starts.shape[0]
  if num == 0 or len(box_centers) == 0:
    return np.zeros(num, bool)
  fn = _jitted_segments_in_collision()
  centers = np.asarray(box_centers, np.float32)
  sizes = np.asarray(box_sizes, np.float32)
  out = np.empty(num, bool)
  chunk = _SEGMENT_BUCKETS[-1]
  for lo in range(0, num, chunk):
    hi = min(lo + chunk, num)
    size = next(b for b in _SEGMENT_BUCKETS if b >= hi - lo)
    s = np.empty((size, starts.shape[1]), np.float32)
    e = np.empty_like(s)
    s[: hi - lo], e[: hi - lo] = starts[lo:hi], ends[lo:hi]
    s[hi - lo :], e[hi - lo :] = starts[lo], ends[lo]
    out[lo:hi] = np.asarray(fn(s, e, centers, sizes))[: hi - lo]
  return out


def paths_collide(
  paths: Sequence[np.ndarray], box_centers: np.ndarray, box_sizes: np.ndarray
) -> np.ndarray:
  """Exact check of many paths in one batched segment test.

  Args:
    paths: Q arrays of shape `[W_q, D]`; a single waypoint is checked as a
      zero-length segment.
    box_centers: `[K, D]` box centres.
    box_sizes: `[K, D]` full box sizes.

  Returns:
    `[Q]` bool, True where any segment of a path meets a closed box.
  """
  if not paths:
    return np.zeros(0, bool)
  starts, ends, owner = [], [], []
  for q, path in enumerate(paths):
    path = np.asarray(path, np.float64)
    a = path[:-1] if len(path) > 1 else path
    b = path[1:] if len(path) > 1 else path
    starts.append(a)
    ends.append(b)
    owner.append(np.full(len(a), q))
  hits = segments_hit(np.concatenate(starts), np.concatenate(ends), box_centers, box_sizes)
  return np.bincount(np.concatenate(owner), weights=hits, minlength=len(paths)) > 0


def check_queries(
  env: environments.Environment, starts: np.ndarray, goals: np.ndarray, clearance: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
  """Validates start/goal pairs against `env`.

  Args:
    env: The environment.
    starts: `[Q, D]` (or `[D]`) start points.
    goals: Same shape as `starts`.
    clearance: Minimum max-norm distance to every box (clearance plus the
      planner's margin).

  Returns:
    `(starts, goals)` as `[Q, D]` float64 arrays.

  Raises:
    ValueError: naming the query and the point, for a wrong shape, a point
      outside the bounds, or inside a box inflated by `clearance`.
  """
  arrays = []
  for name, points in (("starts", starts), ("goals", goals)):
    points = np.asarray(points, np.float64)
    if points.ndim == 1:
      points = points[None]
    if points.ndim != 2 or points.shape[1] != env.dim:
      raise ValueError(f"`{name}` must have shape [Q, {env.dim}], got {np.shape(points)}.")
    if not np.all(np.isfinite(points)):
      raise ValueError(f"`{name}` must be finite.")
    outside = np.flatnonzero(~env.in_bounds(points))
    if outside.size:
      q = int(outside[0])
      raise ValueError(
        f"`{name}[{q}]` = {points[q].tolist()} lies outside the bounds {env.bounds.tolist()}."
      )
    hit = np.flatnonzero(env.in_collision(points, 0.0))
    if hit.size:
      q = int(hit[0])
      raise ValueError(
        f"`{name}[{q}]` = {points[q].tolist()} lies inside an obstacle of environment "
        f"{env.name}:{env.env_id}."
      )
    near = np.flatnonzero(env.in_collision(points, clearance))
    if near.size:
      q = int(near[0])
      raise ValueError(
        f"`{name}[{q}]` = {points[q].tolist()} lies within {clearance:g} (clearance plus "
        f"margin) of an obstacle of environment {env.name}:{env.env_id}; expected a point "
        "farther away."
      )
    arrays.append(points)
  if arrays[0].shape != arrays[1].shape:
    raise ValueError(
      f"`starts` and `goals` must have the same shape, got {arrays[0].shape} and {arrays[1].shape}."
    )
  return arrays[0], arrays[1]
