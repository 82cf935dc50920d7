"""The one geometry module: points, spheres and segments against boxes, spheres and cylinders.

Each test is written once, against an array namespace `xp` (`numpy` or
`jax.numpy`): with `jax.numpy` and float32 it runs inside jitted planners and
losses; with `numpy` and float64 it is the host re-check of planners,
evaluation and data generation. The two forms are tested against each other
(`tests/worlds/geometry_test.py`).

Conventions: boxes are closed (touching counts), given by their low and high
corners `lo, hi [K, W]` when axis-aligned, or by a centre, half-extents and a
rotation `R [K, W, W]` whose columns are the box axes in the world frame.
Cylinders are 3D, their axis the local z axis, `half_heights` half their length.
A sphere of radius 0 is a point.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def _errstate(xp):
  """NumPy warns on the slab test's deliberate 0/0 and inf arithmetic; JAX does not."""
  return np.errstate(divide="ignore", invalid="ignore") if xp is np else _Null()


class _Null:
  def __enter__(self):
    return None

  def __exit__(self, *exc):
    return False


def to_local(xp, points: Any, centers: Any, rotations: Any | None) -> Any:
  """`[..., K, W]` coordinates of `points [..., W]` in each frame (`R^T (p - c)`; no R: `p - c`)."""
  return xp.stack(local_axes(xp, points, centers, rotations), axis=-1)


def local_axes(xp, points: Any, centers: Any, rotations: Any | None) -> list[Any]:
  """`to_local` as W arrays `[..., K]`, one per local axis.

  Written per axis, with the frames on the last axis: on CPU, products and
  sums over a trailing axis of size 3 (or a batched 3 x 3 matmul) do not
  vectorise, and the sphere tests below ran 20-50 times slower that way.
  """
  w = points.shape[-1]
  d = [points[..., None, i] - centers[:, i] for i in range(w)]
  if rotations is None:
    return d
  return [_sum(d[i] * rotations[:, i, v] for i in range(w)) for v in range(w)]


def _sum(terms) -> Any:
  terms = list(terms)
  out = terms[0]
  for t in terms[1:]:
    out = out + t
  return out


def box_overlap(xp, centers: Any, radii: Any, box_centers, half, rotations=None) -> Any:
  """`[..., K]` bool: sphere `(centers [..., W], radii [...])` meets closed box k.

  Radius 0 is the exact closed point-in-box test (`|x - c| <= h` in every axis);
  otherwise the squared distance from the centre to the box is compared with
  `r^2` (touching counts).

  Args:
    xp: `numpy` or `jax.numpy`.
    centers: `[..., W]` sphere centres.
    radii: `[...]` radii, broadcastable against `centers[..., 0]`.
    box_centers: `[K, W]`.
    half: `[K, W]` half-extents.
    rotations: optional `[K, W, W]` box axes (columns); None: axis-aligned.
  """
  local = local_axes(xp, centers, box_centers, rotations)
  q = [xp.abs(x) - half[:, v] for v, x in enumerate(local)]  # W x [..., K]
  inside = q[0] <= 0
  for x in q[1:]:
    inside = inside & (x <= 0)
  out = _sum(xp.maximum(x, 0) ** 2 for x in q)
  r = xp.asarray(radii)[..., None]
  return inside | ((r > 0) & (out <= r * r))


def sphere_overlap(xp, centers: Any, radii: Any, other_centers: Any, other_radii: Any) -> Any:
  """`[..., S]` bool: sphere `(centers [..., W], radii [...])` meets sphere s (touching counts)."""
  w = centers.shape[-1]
  sq = _sum((centers[..., None, i] - other_centers[:, i]) ** 2 for i in range(w))
  reach = xp.asarray(radii)[..., None] + other_radii
  return (reach >= 0) & (sq <= reach * reach)


def _within(xp, d: Any, reach: Any) -> Any:
  """`||d|| <= reach`, exactly for `reach >= 0` and never for `reach < 0`."""
  return (reach >= 0) & (xp.sum(d * d, axis=-1) <= reach * reach)


def cylinder_overlap(
  xp, centers: Any, radii: Any, cyl_centers, rotations, cyl_radii, half_heights
) -> Any:
  """`[..., C]` bool: sphere `(centers [..., 3], radii [...])` meets closed cylinder c.

  The cylinder's axis is its local z axis; `cyl_radii [C]` and
  `half_heights [C]` are its radius and half length.
  """
  local = local_axes(xp, centers, cyl_centers, rotations)  # 3 x [..., C]
  radial = xp.sqrt(local[0] ** 2 + local[1] ** 2) - cyl_radii
  axial = xp.abs(local[2]) - half_heights
  inside = (radial <= 0) & (axial <= 0)
  out_r, out_a = xp.maximum(radial, 0), xp.maximum(axial, 0)
  r = xp.asarray(radii)[..., None]
  return inside | ((r > 0) & (out_r * out_r + out_a * out_a <= r * r))


def slab_hits(xp, starts: Any, ends: Any, lo: Any, hi: Any) -> Any:
  """`[..., K]` bool: the closed segment `starts -> ends` (`[..., W]`) meets closed box `[lo, hi]`.

  The slab method: the segment `a + t (b - a)`, `t in [0, 1]`, meets a box when
  the parameter intervals of all axes' slabs overlap inside `[0, 1]`. Axes
  without motion never restrict `t` inside their slab and exclude every `t`
  outside it. Exact in the inputs' precision.
  """
  a = starts[..., None, :]  # [..., 1, W]
  return _slab(xp, a, ends[..., None, :] - a, lo, hi)


def _slab(xp, a: Any, d: Any, lo: Any, hi: Any) -> Any:
  """The slab test of segments `a + t d` against boxes `[lo, hi]` (broadcast `[..., K, W]`)."""
  moving = d != 0
  safe = xp.where(moving, d, 1.0)
  with _errstate(xp):
    t1 = (lo - a) / safe
    t2 = (hi - a) / safe
  inside = (a >= lo) & (a <= hi)
  near = xp.where(moving, xp.minimum(t1, t2), xp.where(inside, -xp.inf, xp.inf))
  far = xp.where(moving, xp.maximum(t1, t2), xp.where(inside, xp.inf, -xp.inf))
  enter = xp.maximum(xp.max(near, axis=-1), 0.0)
  leave = xp.minimum(xp.min(far, axis=-1), 1.0)
  return enter <= leave


def segment_box_hits(xp, starts: Any, ends: Any, box_centers, half, rotations=None) -> Any:
  """`[..., K]` bool: the closed segment meets closed (maybe rotated) box k (exact slab test)."""
  a = to_local(xp, starts, box_centers, rotations)  # [..., K, W]
  b = to_local(xp, ends, box_centers, rotations)
  return _slab(xp, a, b - a, -half, half)


def segment_cylinder_hits(
  xp, starts: Any, ends: Any, cyl_centers, rotations, cyl_radii, half_heights
) -> Any:
  """`[..., C]` bool: the closed segment meets closed cylinder c (exact).

  In the cylinder's frame the segment `a + t d` is inside the infinite
  cylinder for `t` between the roots of a quadratic, and inside the slab
  `|z| <= h` on an interval; it meets the cylinder when both intervals and
  `[0, 1]` share a point.
  """
  a = to_local(xp, starts, cyl_centers, rotations)  # [..., C, 3]
  d = to_local(xp, ends, cyl_centers, rotations) - a
  qa = d[..., 0] ** 2 + d[..., 1] ** 2
  qb = 2 * (a[..., 0] * d[..., 0] + a[..., 1] * d[..., 1])
  qc = a[..., 0] ** 2 + a[..., 1] ** 2 - cyl_radii**2
  disc = qb * qb - 4 * qa * qc
  moving = qa > 0
  root = xp.sqrt(xp.maximum(disc, 0.0))
  safe = xp.where(moving, 2 * qa, 1.0)
  r_lo = xp.where(moving, (-qb - root) / safe, xp.where(qc <= 0, -xp.inf, xp.inf))
  r_hi = xp.where(moving, (-qb + root) / safe, xp.where(qc <= 0, xp.inf, -xp.inf))
  r_hi = xp.where(moving & (disc < 0), -xp.inf, r_hi)
  dz = d[..., 2]
  zmov = dz != 0
  zsafe = xp.where(zmov, dz, 1.0)
  with _errstate(xp):
    z1 = (-half_heights - a[..., 2]) / zsafe
    z2 = (half_heights - a[..., 2]) / zsafe
  in_slab = xp.abs(a[..., 2]) <= half_heights
  z_lo = xp.where(zmov, xp.minimum(z1, z2), xp.where(in_slab, -xp.inf, xp.inf))
  z_hi = xp.where(zmov, xp.maximum(z1, z2), xp.where(in_slab, xp.inf, -xp.inf))
  enter = xp.maximum(xp.maximum(r_lo, z_lo), 0.0)
  leave = xp.minimum(xp.minimum(r_hi, z_hi), 1.0)
  return enter <= leave


def segment_sphere_hits(xp, starts: Any, ends: Any, centers: Any, radii: Any) -> Any:
  """`[..., S]` bool: the closed segment passes within `radii [S]` of `centers [S, W]` (exact)."""
  a = starts[..., None, :]
  d = ends[..., None, :] - a
  sq_len = xp.sum(d * d, axis=-1)
  moving = sq_len > 0
  # A dot product (not a sum of products), as the planner's cloud checker always rounded it.
  dot = xp.einsum("...sw,...w->...s", centers - a, d[..., 0, :])
  with _errstate(xp):
    t = xp.where(moving, dot / xp.where(moving, sq_len, 1.0), 0.0)
  closest = a + xp.clip(t, 0.0, 1.0)[..., None] * d
  return _within(xp, centers - closest, radii)


def box_corners(xp, centers: Any, sizes: Any) -> tuple[Any, Any]:
  """`(lo, hi)` of boxes given by centres and full edge lengths (`[K, W]` each)."""
  half = 0.5 * sizes
  return centers - half, centers + half
