"""Exact nearest-cloud-point search on a precomputed uniform grid.

The obstacle cloud of an environment never changes, so the hard minimum of
`losses.nearest_distance` need not look at all `M` cloud points for every
query. `build_grid` covers a box with a uniform grid once per environment (in
NumPy) and keeps, for every cell, the indices of the cloud points that can be
the nearest for *some* query in that cell, padded to one length `K`.
`grid_nearest_distance` then looks at `K` candidates per query instead of `M`
and returns the same value and gradient as brute force.

Candidate rule (exact). For a closed cell box `B` and a cloud point `o`, let
`mindist(B, o)` and `maxdist(B, o)` be the distances from `o` to the nearest
and the farthest point of `B`, and `U = min_o maxdist(B, o)`. Every query `q`
in `B` has a cloud point within `U`, so its nearest point `o_n` satisfies
`mindist(B, o_n) <= |q - o_n| <= U`: the points with `mindist(B, o) <= U` are a
superset of those whose Voronoi cell meets `B`. Of these, a point `o` is
dropped when another candidate `o'` is strictly nearer to every point of `B`
(`B` lies in the open half-space of `o'`'s side of their bisector: a linear
test, maximised at a corner of `B`). A dropped point is never the nearest, nor
tied with it, for a query in `B`, so the search stays exact. The pruning makes
the lists 2.5 to 3 times shorter on Simple2D and Complex3D clouds, at most
about 1.4 times the exact Voronoi counts (checked by linear programming on the
longest lists at 48^2 and 20^3 cells). Boxes are inflated by `1e-3` of a cell
and the float64 comparisons carry a `1e-9` relative slack, so neither the
float32 cell index of a query on a cell border (exact for up to a few thousand
cells per axis) nor rounding in the build drops a true nearest point.

The build runs coarse to fine (see `_candidate_lists`): each level of boxes,
2^l cells wide, filters and prunes the lists of its parents, so the shells of
far-away points that a far-field cell's bound admits are pruned on coarse
boxes once instead of on every cell. It takes 0.1 s (2D) and 0.5 to 0.7 s
(3D) for MPNet's clouds at the default resolutions.

Resolution. A search costs about `N * K` gathered candidates, and `K` (the
longest list) shrinks as the cells get smaller, while the table holds
`G^D * K` indices and the build takes longer. `DEFAULT_CELLS_PER_AXIS` is 128
in 2D and 32 in 3D, from `experiments/benchmark_nearest.py` on Simple2D (1400
points) and Complex3D (2000 points) environment 0 over the workspace padded by
10%, for 100 x 256 queries (one run, load 4.9 to 5.3 on a shared 2-core CPU;
medians of 30, which still scatter by up to 2x between runs):

    2D  G              32    48    64    96   128   160   192
        K              59    35    26    15    11     9     8
        fwd ms        9.0   8.1   4.0   2.5   1.7   2.1   6.0   (brute force 404)
        fwd+bwd ms   14.2   7.6   3.8   2.2   1.6   1.4   2.4   (brute force 447)
    3D  G              16    20    24    32    40    48    56
        K             110    97    70    40    29    27    21
        fwd ms         26    15    17   7.7   6.1   5.1   4.6   (brute force 582)
        fwd+bwd ms     25    25    13    10   6.1   4.2   4.4   (brute force 619)
        build s      0.38  0.39  0.56  0.71  0.89  0.95  0.86

The time follows `K`. In 2D the tables stay small (128^2 * 11 int32 is under
1 MB, built in 0.1 s) and the curve is flat past 128. In 3D each finer step
still helps, but the table grows as `G^3` (32^3 * 45 is 6 MB per environment,
40^3 * 32 is 8 MB, 56^3 * 21 is 15 MB; `build_grids` holds `E` of them) and
so does the build, which runs once per environment; 32 is already 60 to 75
times faster than brute force.

Bounds. Queries outside the grid's closed box make the whole call fall back to
brute force (`jax.lax.cond`), so the result is exact everywhere, and fast when
every query is inside. `default_grid` therefore pads the workspace (or the
cloud's bounding box) by a margin for paths that overshoot it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpnet_jax.core import _checks, losses
from mpnet_jax.core._numerics import safe_norm

# Cells per axis of `default_grid`, by dimension (see `default_grid`).
DEFAULT_CELLS_PER_AXIS = {1: 1024, 2: 128, 3: 32}
DEFAULT_MARGIN = 0.1

# A cell box is inflated by this fraction of its size on every side.
_INFLATE = 1e-3
# Relative slack of the float64 comparisons of the build.
_SLACK = 1e-9
# Candidate pairs per chunk of the vectorised pruning.
_CHUNK = 1 << 21
# Boxes per axis of the coarsest level of the build.
_TOP = 4
# Dominators tried per candidate on the coarser levels (all of them on the finest).
_DOMINATORS = 16


class CloudGrid(NamedTuple):
  """A uniform grid of nearest-point candidates over a box (a pytree of arrays).

  Cell `(i_1, ..., i_D)` is the closed box `lower + cell * [i, i + 1]`; the
  grid covers `[lower, lower + cell * G]` with `G = candidates.shape[:-1]`
  (static: it is read from the shape). Each cell's list is sorted by cloud
  index and padded by repeating its last (largest) index: a duplicate does not
  change a minimum, and the lowest index among tied candidates still comes
  first, as in a brute-force `argmin`, so no mask is needed. Masked cloud
  points are never candidates.

  `build_grids` stacks grids of several environments with a leading `[E]`
  axis on every leaf (one common `K`), for `jax.vmap` or `jax.lax.map`.

  Attributes:
    lower: `[D]` float32 grid origin.
    cell: `[D]` float32 cell sizes.
    candidates: `[G_1, ..., G_D, K]` int32 cloud indices.
  """

  lower: jax.Array  # [D] grid origin
  cell: jax.Array  # [D] cell sizes
  candidates: jax.Array  # [G_1, ..., G_D, K] int32 cloud indices


def _as_cells(cells_per_axis: int | Sequence[int], dim: int) -> tuple[int, ...]:
  """Validates `cells_per_axis` and returns it as a `D`-tuple."""
  if _checks.is_int(cells_per_axis):
    cells = (int(cells_per_axis),) * dim
  else:
    cells = tuple(cells_per_axis)
    if len(cells) != dim or not all(_checks.is_int(c) for c in cells):
      raise ValueError(
        f"`cells_per_axis` must be an int or {dim} ints (one per axis), got {cells_per_axis!r}."
      )
    cells = tuple(int(c) for c in cells)
  if min(cells) < 1:
    raise ValueError(f"`cells_per_axis` must be >= 1 on every axis, got {cells}.")
  return cells


def _as_bound(name: str, value, dim: int) -> np.ndarray:
  """`value` (a scalar or `[D]`) as a finite float64 `[D]` array."""
  arr = np.asarray(value, np.float64)
  if arr.ndim == 0:
    arr = np.full((dim,), float(arr))
  if arr.shape != (dim,):
    raise ValueError(f"`{name}` must be a scalar or have shape ({dim},), got {arr.shape}.")
  if not np.all(np.isfinite(arr)):
    raise ValueError(f"`{name}` must be finite, got {arr.tolist()}.")
  return arr


def _real_points(cloud, cloud_mask) -> tuple[np.ndarray, np.ndarray]:
  """Validates the cloud; returns its real points (float64) and their indices."""
  cloud = np.asarray(cloud)
  _checks.check_rank("cloud", cloud, 2)
  _checks.check_nonempty("cloud", cloud)
  if cloud_mask is None:
    index = np.arange(cloud.shape[0])
  else:
    cloud_mask = np.asarray(cloud_mask)
    if cloud_mask.shape != cloud.shape[:1]:
      raise ValueError(
        f"`cloud_mask` has shape {cloud_mask.shape}, expected {cloud.shape[:1]} to match "
        f"`cloud` of shape {cloud.shape}."
      )
    index = np.flatnonzero(cloud_mask.astype(bool))
  if index.size == 0:
    raise ValueError(
      "`cloud_mask` marks no real cloud point; a grid needs at least one (the nearest "
      "distance to an empty cloud is inf: use `losses.nearest_distance`)."
    )
  real = cloud[index].astype(np.float64)
  _checks.check_finite("cloud (real points)", real)
  return real, index


def _segments(owner: np.ndarray, num: int) -> tuple[np.ndarray, np.ndarray]:
  """`(counts [num], starts [num])` of a ragged array sorted by `owner`."""
  counts = np.bincount(owner, minlength=num)
  return counts, np.concatenate([[0], np.cumsum(counts)[:-1]])


def _pad_lists(cell_of: np.ndarray, point: np.ndarray, num_cells: int) -> np.ndarray:
  """Ragged lists (sorted by cell, then point) as `[C, K]`, padded by the last entry."""
  counts, starts = _segments(cell_of, num_cells)  # Every cell keeps >= 1 point.
  k = int(counts.max())
  pos = np.arange(k)[None, :]
  flat = starts[:, None] + np.minimum(pos, counts[:, None] - 1)
  return point[flat]


class _Level(NamedTuple):
  """Boxes of one level of the hierarchy: level `l` merges `2^l` cells per axis."""

  shape: tuple[int, ...]  # boxes per axis, ceil(G / 2^l)
  center: np.ndarray  # [B, D] float64 box centres
  half: np.ndarray  # [B, D] float64 half sizes, inflated by the pad


def _level(lower, cell, cells: tuple[int, ...], level: int) -> _Level:
  """The boxes of `level`; a last box per axis may hold fewer than `2^level` cells."""
  step = 1 << level
  shape = tuple(-(-g // step) for g in cells)
  lows, highs = [], []
  for d, (g, n) in enumerate(zip(cells, shape, strict=True)):
    first = np.arange(n) * step
    lows.append(lower[d] + first * cell[d])
    highs.append(lower[d] + np.minimum(first + step, g) * cell[d])
  lo = np.stack(np.meshgrid(*lows, indexing="ij"), axis=-1).reshape(-1, len(cells))
  hi = np.stack(np.meshgrid(*highs, indexing="ij"), axis=-1).reshape(-1, len(cells))
  return _Level(shape, 0.5 * (lo + hi), 0.5 * (hi - lo) + _INFLATE * cell)


def _bound_filter(box_of: np.ndarray, point: np.ndarray, real: np.ndarray, level: _Level):
  """Keeps the ragged candidates with `mindist(B, o) <= U = min_o maxdist(B, o)`."""
  half = level.half[box_of]
  rel = real[point] - level.center[box_of]
  gap = np.abs(rel)
  far = np.sum(np.square(gap + half), axis=-1)  # maxdist^2
  near = np.sum(np.square(np.maximum(gap - half, 0.0)), axis=-1)  # mindist^2
  _, starts = _segments(box_of, level.center.shape[0])
  bound = np.minimum.reduceat(far, starts)  # Every box keeps at least one point.
  keep = near <= bound[box_of] * (1.0 + _SLACK) + _SLACK
  return box_of[keep], point[keep], rel[keep], far[keep]


def _dominated(
  rel: np.ndarray, sq: np.ndarray, rows: np.ndarray, dom: np.ndarray, twice_half: np.ndarray
) -> np.ndarray:
  """`[b, n]` bool: is candidate `rows[b, i]` dominated by one of `dom[b, :]`?"""
  s, s2 = sq[rows][:, :, None], sq[dom][:, None, :]  # [b, n, 1], [b, 1, S]
  margin = s2 - s  # [b, n (o), S (o')]
  tol = s2 + s
  tol += 1.0
  tol *= -_SLACK
  work = np.empty_like(margin)
  for d in range(rel.shape[-1]):  # One coordinate at a time: no tiny trailing axis.
    np.subtract(rel[rows, d][:, :, None], rel[dom, d][:, None, :], out=work)
    np.abs(work, out=work)
    work *= twice_half[:, d, None, None]
    margin += work
  return np.any(margin < tol, axis=-1)


def _prune_dominated(
  box_of: np.ndarray,
  rel: np.ndarray,
  far: np.ndarray,
  level: _Level,
  dominators: int | None,
) -> np.ndarray:
  """Bool `[F]`: True for the ragged candidates that no other candidate dominates.

  `o` is dominated in box `B` (centre 0, half sizes `h`) by `o'` when
  `max_{r in B} |r - o'|^2 - |r - o|^2 = |o'|^2 - |o|^2 + 2 sum_d h_d |o_d - o'_d|`
  is negative, with `o` and `o'` relative to the centre (`rel`). Only the
  `dominators` candidates of smallest `maxdist(B, o')` (`far`) are tried as
  `o'` (all of them when None). Boxes are processed in chunks of similar list
  lengths (so padding stays small) of at most `_CHUNK` pairs.
  """
  counts, starts = _segments(box_of, level.center.shape[0])
  keep = np.ones(box_of.shape[0], bool)
  order = np.argsort(counts, kind="stable")
  order = order[counts[order] > 1]
  sq = np.sum(np.square(rel), axis=-1)
  i = 0

  def width(n):
    return n if dominators is None else min(n, dominators)

  while i < order.shape[0]:
    # The longest list of a chunk is that of its last box (sorted order).
    rows = order.shape[0] - i
    while rows > 1 and rows * int(counts[order[i + rows - 1]]) ** 2 > _CHUNK:
      n = int(counts[order[i + rows - 1]])
      rows = max(1, min(rows // 2, _CHUNK // (n * width(n))))
    boxes = order[i : i + rows]
    i += rows
    n = int(counts[boxes[-1]])
    pos = np.arange(n)[None, :]
    valid = pos < counts[boxes][:, None]  # [b, n]
    # Padding repeats a real candidate of the box: harmless as a dominator.
    flat = starts[boxes][:, None] + np.minimum(pos, counts[boxes][:, None] - 1)
    if width(n) == n:
      dom = flat
    else:
      rank = np.argpartition(far[flat], dominators - 1, axis=1)[:, :dominators]
      dom = np.take_along_axis(flat, rank, axis=1)  # [b, S]
    twice_half = 2.0 * level.half[boxes]  # [b, D]
    step = max(1, _CHUNK // (rows * width(n)))  # Slices of a single huge list.
    dominated = np.concatenate(
      [_dominated(rel, sq, flat[:, j : j + step], dom, twice_half) for j in range(0, n, step)],
      axis=1,
    )
    keep[flat[valid]] = ~dominated[valid]
  return keep


def _candidate_lists(
  real: np.ndarray, lower: np.ndarray, cell: np.ndarray, cells: tuple[int, ...]
) -> tuple[np.ndarray, np.ndarray]:
  """Ragged exact candidate lists: `(cell_of [F], point [F])`, sorted by cell, point.

  Coarse to fine: level `l` merges `2^l` cells per axis, starting from a level
  of at most `_TOP` boxes per axis, whose lists start from every point. A
  child box is a subset of its parent, so the parent's (pruned) list holds
  every candidate of the child: the child's `U` minimiser (a point dominated
  in the parent has a dominator no farther from any point of the child), and
  every point not dominated in the child. Each level filters its parents'
  lists by the bound and prunes them, so far-field lists (shells of points
  facing the box that prune to a few) never grow with the finest level.
  """
  dim = len(cells)
  num_real = real.shape[0]
  top = 0
  while max(-(-g // (1 << top)) for g in cells) > _TOP:
    top += 1
  level = _level(lower, cell, cells, top)
  num_boxes = level.center.shape[0]
  box_of = np.repeat(np.arange(num_boxes), num_real)
  point = np.tile(np.arange(num_real), num_boxes)
  offsets = np.stack(np.meshgrid(*[np.arange(2)] * dim, indexing="ij"), -1).reshape(-1, dim)
  for lvl in range(top, -1, -1):
    box_of, point, rel, far = _bound_filter(box_of, point, real, level)
    keep = _prune_dominated(box_of, rel, far, level, None if lvl == 0 else _DOMINATORS)
    box_of, point = box_of[keep], point[keep]
    if lvl == 0:
      return box_of, point
    # Hand each list down to the (up to 2^D) children of its box.
    child_level = _level(lower, cell, cells, lvl - 1)
    parent = np.stack(np.unravel_index(box_of, level.shape), axis=-1)  # [F, D]
    keys = []
    for off in offsets:
      child = 2 * parent + off
      ok = np.all(child < np.asarray(child_level.shape), axis=-1)
      child_id = np.ravel_multi_index(tuple(child[ok].T), child_level.shape)
      keys.append(child_id * num_real + point[ok])
    keys = np.sort(np.concatenate(keys))
    box_of, point = keys // num_real, keys % num_real
    level = child_level
  raise AssertionError("unreachable")


def _build(cloud, cloud_mask, lower, upper, cells_per_axis) -> tuple[np.ndarray, ...]:
  """`(lower, cell, lists [G..., K_needed])` in NumPy."""
  real, index = _real_points(cloud, cloud_mask)
  dim = real.shape[1]
  cells = _as_cells(cells_per_axis, dim)
  lower = _as_bound("lower", lower, dim)
  upper = _as_bound("upper", upper, dim)
  if np.any(upper <= lower):
    raise ValueError(
      f"`upper` must exceed `lower` on every axis, got lower {lower.tolist()} and upper "
      f"{upper.tolist()}."
    )
  # The JAX search sees float32 bounds: the cells are built from those values,
  # rounded outwards so that `lower + cell * G` (with or without a fused
  # multiply-add) covers `[lower, upper]` and queries on the bounds stay inside.
  num = np.asarray(cells, np.float32)
  lower32 = lower.astype(np.float32)
  lower32 = np.where(lower32 > lower, np.nextafter(lower32, np.float32(-np.inf)), lower32)
  upper32 = np.nextafter(upper.astype(np.float32), np.float32(np.inf))
  cell32 = ((upper - lower32) / num).astype(np.float32)
  for _ in range(64):
    short = (lower32 + cell32 * num < upper32) | (
      lower32.astype(np.float64) + cell32.astype(np.float64) * num < upper32
    )
    if not np.any(short):
      break
    cell32 = np.where(short, np.nextafter(cell32, np.float32(np.inf)), cell32)
  cell_of, point = _candidate_lists(
    real, lower32.astype(np.float64), cell32.astype(np.float64), cells
  )
  lists = index[_pad_lists(cell_of, point, int(np.prod(cells)))]
  return lower32, cell32, lists.reshape(*cells, -1).astype(np.int32)


def _pad_to(lists: np.ndarray, k: int) -> np.ndarray:
  """Pads `[..., k0]` lists to `[..., k]` by repeating their last entry."""
  extra = k - lists.shape[-1]
  return np.concatenate([lists, np.repeat(lists[..., -1:], extra, axis=-1)], axis=-1)


def _check_k(needed: int, num_candidates: int | None, where: str = "") -> int:
  if num_candidates is None:
    return needed
  if not _checks.is_int(num_candidates) or num_candidates < 1:
    raise ValueError(f"`num_candidates` must be a positive int or None, got {num_candidates!r}.")
  if num_candidates < needed:
    raise ValueError(
      f"`num_candidates`={num_candidates} is too small{where}: the longest candidate list "
      f"has {needed} points, so K must be >= {needed} (or None to use it)."
    )
  return int(num_candidates)


def build_grid(
  cloud: np.ndarray,
  cloud_mask: np.ndarray | None = None,
  *,
  lower,
  upper,
  cells_per_axis: int | Sequence[int],
  num_candidates: int | None = None,
) -> CloudGrid:
  """Precomputes the exact candidate lists of one cloud on a uniform grid (NumPy).

  Args:
    cloud: `[M, D]` obstacle cloud.
    cloud_mask: optional `[M]` bool; False marks padded points, never candidates.
    lower: `[D]` (or a scalar) lower corner of the gridded box.
    upper: `[D]` (or a scalar) upper corner, `> lower` on every axis.
    cells_per_axis: cells `G_d` along each axis (an int for all axes).
    num_candidates: list length `K`; None uses the longest list.

  Returns:
    A `CloudGrid` with `candidates [G_1, ..., G_D, K]`.

  Raises:
    ValueError: for bad shapes or bounds, a cloud with no real (or a non-finite
      real) point, or a `num_candidates` below the longest list (the message
      names the `K` needed).
  """
  lower32, cell32, lists = _build(cloud, cloud_mask, lower, upper, cells_per_axis)
  k = _check_k(lists.shape[-1], num_candidates)
  return CloudGrid(jnp.asarray(lower32), jnp.asarray(cell32), jnp.asarray(_pad_to(lists, k)))


def build_grids(
  clouds: np.ndarray,
  cloud_masks: np.ndarray | None = None,
  *,
  lower,
  upper,
  cells_per_axis: int | Sequence[int],
  num_candidates: int | None = None,
) -> CloudGrid:
  """`build_grid` for `E` environments, stacked with one common `K`.

  Args:
    clouds: `[E, M, D]` clouds.
    cloud_masks: optional `[E, M]` bool.
    lower: `[D]`, or `[E, D]` per environment (or a scalar).
    upper: `[D]`, or `[E, D]` per environment (or a scalar).
    cells_per_axis: as in `build_grid` (the same for every environment).
    num_candidates: common `K`; None uses the longest list of all environments.

  Returns:
    A `CloudGrid` whose leaves have a leading `[E]` axis.

  Raises:
    ValueError: as `build_grid`, naming the environment.
  """
  clouds = np.asarray(clouds)
  _checks.check_rank("clouds", clouds, 3)
  _checks.check_nonempty("clouds", clouds)
  num_envs, _, dim = clouds.shape
  if cloud_masks is not None and np.shape(cloud_masks) != clouds.shape[:2]:
    raise ValueError(
      f"`cloud_masks` has shape {np.shape(cloud_masks)}, expected {clouds.shape[:2]}."
    )

  def per_env(name, value):
    arr = np.asarray(value, np.float64)
    if arr.ndim == 2:
      if arr.shape != (num_envs, dim):
        raise ValueError(
          f"`{name}` must have shape ({dim},) or ({num_envs}, {dim}), got {arr.shape}."
        )
      return list(arr)
    return [arr] * num_envs

  lows, highs = per_env("lower", lower), per_env("upper", upper)
  built = []
  for e in range(num_envs):
    mask = None if cloud_masks is None else np.asarray(cloud_masks)[e]
    try:
      built.append(_build(clouds[e], mask, lows[e], highs[e], cells_per_axis))
    except ValueError as err:
      raise ValueError(f"Environment {e}: {err}") from err
  needed = [b[2].shape[-1] for b in built]
  worst = int(np.argmax(needed))
  k = _check_k(needed[worst], num_candidates, f" for environment {worst}")
  return CloudGrid(
    jnp.asarray(np.stack([b[0] for b in built])),
    jnp.asarray(np.stack([b[1] for b in built])),
    jnp.asarray(np.stack([_pad_to(b[2], k) for b in built])),
  )


def default_grid(
  cloud: np.ndarray,
  cloud_mask: np.ndarray | None = None,
  *,
  lower=None,
  upper=None,
  margin: float = DEFAULT_MARGIN,
  cells_per_axis: int | Sequence[int] | None = None,
  num_candidates: int | None = None,
) -> CloudGrid:
  """`build_grid` with bounds and resolution chosen for MPNet-like workspaces.

  The box is `[lower, upper]` (the workspace, when given) or else the bounding
  box of the real cloud points, padded on every side by `margin` times its
  extent (at least `margin` where the extent is 0), so paths that overshoot
  the workspace a little still take the grid path.

  The default resolution, `DEFAULT_CELLS_PER_AXIS` (128 per axis in 2D, 32 in
  3D), was measured on MPNet's clouds (1400 points in Simple2D's [-20, 20]^2,
  2000 in Complex3D's [-20, 20]^3, with the 10% margin): coarser cells make
  `K`, and so each query's work, grow; finer ones shrink `K` ever more slowly
  while the table (`G^D * K` indices) and the build time grow, as `G^3` in
  3D. See the module docstring for the measurements.

  Args:
    cloud: `[M, D]` obstacle cloud.
    cloud_mask: optional `[M]` bool of real points.
    lower: optional `[D]` (or scalar) workspace lower corner.
    upper: optional `[D]` (or scalar) workspace upper corner.
    margin: padding on every side, as a fraction of the extent.
    cells_per_axis: optional override of the default resolution.
    num_candidates: optional `K` (see `build_grid`).

  Returns:
    A `CloudGrid`.
  """
  real, _ = _real_points(cloud, cloud_mask)
  dim = real.shape[1]
  lo = real.min(axis=0) if lower is None else _as_bound("lower", lower, dim)
  hi = real.max(axis=0) if upper is None else _as_bound("upper", upper, dim)
  if not margin >= 0:
    raise ValueError(f"`margin` must be >= 0, got {margin!r}.")
  pad = margin * np.where(hi > lo, hi - lo, 1.0)
  if cells_per_axis is None:
    cells_per_axis = DEFAULT_CELLS_PER_AXIS.get(dim, 8)
  return build_grid(
    cloud,
    cloud_mask,
    lower=lo - pad,
    upper=np.maximum(hi + pad, lo - pad + 1e-6),
    cells_per_axis=cells_per_axis,
    num_candidates=num_candidates,
  )


def _check_grid(points: jax.Array, cloud: jax.Array, grid: CloudGrid) -> None:
  dim = cloud.shape[-1]
  if points.shape[-1:] != (dim,):
    raise ValueError(
      f"`points` has shape {points.shape}, expected [..., {dim}] to match `cloud` {cloud.shape}."
    )
  if np.shape(grid.lower) != (dim,) or np.shape(grid.cell) != (dim,):
    raise ValueError(
      f"`grid.lower` and `grid.cell` have shapes {np.shape(grid.lower)} and "
      f"{np.shape(grid.cell)}, expected ({dim},); a stacked grid from `build_grids` must "
      "be indexed or mapped over (jax.vmap, jax.lax.map) first."
    )
  if np.ndim(grid.candidates) != dim + 1:
    raise ValueError(
      f"`grid.candidates` has shape {np.shape(grid.candidates)}, expected rank {dim + 1} "
      "([G_1, ..., G_D, K])."
    )
  if _checks.is_concrete(grid.candidates):
    top = int(np.max(np.asarray(grid.candidates)))
    if top >= cloud.shape[0]:
      raise ValueError(
        f"`grid.candidates` holds cloud index {top}, but `cloud` has only {cloud.shape[0]} "
        "points; was the grid built for another cloud?"
      )


def _grid_search(flat: jax.Array, cloud: jax.Array, grid: CloudGrid) -> jax.Array:
  """`[N]` nearest distances of in-bounds queries `[N, D]` by the grid."""
  shape = grid.candidates.shape[:-1]
  k = grid.candidates.shape[-1]
  table = grid.candidates.reshape(-1, k)  # [C, K]
  query = jax.lax.stop_gradient(flat)
  lower = grid.lower.astype(flat.dtype)
  cell = grid.cell.astype(flat.dtype)
  ij = jnp.floor((query - lower) / cell).astype(jnp.int32)
  ij = jnp.clip(ij, 0, jnp.asarray(shape, jnp.int32) - 1)
  strides = np.cumprod((1,) + shape[:0:-1])[::-1].astype(np.int32)
  flat_cell = jnp.sum(ij * jnp.asarray(strides), axis=-1)  # [N]
  fixed = jax.lax.stop_gradient(cloud)
  cand = jnp.take(table, flat_cell, axis=0)  # [N, K]
  # One coordinate at a time ([N, K] gathers of scalars): a trailing axis of
  # size D in [N, K, D] made XLA:CPU several times slower.
  sq = sum(jnp.square(query[:, d, None] - fixed[:, d][cand]) for d in range(flat.shape[-1]))
  best = jnp.argmin(sq, axis=-1)  # First of ties: the lowest index.
  nearest = jnp.take_along_axis(cand, best[:, None], axis=-1)[:, 0]  # [N]
  return safe_norm(flat - jnp.take(cloud, nearest, axis=0))


def grid_nearest_distance(
  points: jax.typing.ArrayLike,
  cloud: jax.typing.ArrayLike,
  grid: CloudGrid,
  cloud_mask: jax.typing.ArrayLike | None = None,
) -> jax.Array:
  """Distance from each point to the nearest cloud point, searched on `grid`.

  Equal in value and gradient to `losses.nearest_distance(points, cloud,
  cloud_mask)` (hard minimum): the nearest point is chosen among the query's
  cell candidates under `stop_gradient` (ties go to the lowest cloud index),
  and the distance is `safe_norm(points - cloud[index])`, zero-gradient (not
  NaN) on a cloud point. The choice uses direct differences, so it is the
  exact nearest up to float rounding, where brute force's matmul form can
  mis-rank near-ties by its own rounding.

  When any query lies outside the grid's closed box, the whole call falls
  back to brute force by `jax.lax.cond`, so normally only the grid search
  runs. Under `jax.vmap` with batched points the predicate is batched, and
  the cond becomes a select that runs *both* branches: call this once on all
  the points of a task (any leading shape) rather than vmapping it over paths,
  and map over tasks with `jax.lax.map` to keep one cond per task (a `vmap`
  over tasks is exact too, but pays for brute force as well).

  Args:
    points: `[..., D]` queries, any leading shape.
    cloud: `[M, D]` the cloud the grid was built from.
    grid: its `CloudGrid` (unbatched).
    cloud_mask: optional `[M]` bool, the mask the grid was built with (used by
      the brute-force fallback only; the grid holds real points only).

  Returns:
    `[...]` distances.
  """
  points = jnp.asarray(points)
  if not jnp.issubdtype(points.dtype, jnp.floating):
    points = points.astype(jnp.float32)
  _checks.check_rank("cloud", cloud, 2)
  cloud = jnp.asarray(cloud, points.dtype)
  _check_grid(points, cloud, grid)
  dim = cloud.shape[-1]
  flat = points.reshape(-1, dim)
  lower = grid.lower.astype(points.dtype)
  upper = lower + grid.cell.astype(points.dtype) * jnp.asarray(
    grid.candidates.shape[:-1], points.dtype
  )
  outside = jnp.any((flat < lower) | (flat > upper))
  d = jax.lax.cond(
    outside,
    lambda p, c: losses.nearest_distance(p, c, cloud_mask),
    lambda p, c: _grid_search(p, c, grid),
    flat,
    cloud,
  )
  return d.reshape(points.shape[:-1])


def grid_collision_term(
  points: jax.typing.ArrayLike,
  cloud: jax.typing.ArrayLike,
  grid: CloudGrid,
  cloud_mask: jax.typing.ArrayLike | None = None,
) -> jax.Array:
  """`sum_n sigmoid(-min_m ||p_n - o_m||)` by `grid_nearest_distance`.

  Equal to `losses.collision_term` (hard minimum) for `[N, D]` points; a
  batch `[..., N, D]` of paths gives one term per path, searched in one call.

  Args:
    points: `[..., N, D]` path points.
    cloud: `[M, D]` obstacle cloud.
    grid: its `CloudGrid`.
    cloud_mask: optional `[M]` bool (see `grid_nearest_distance`).

  Returns:
    `[...]` collision terms (`[]` for `[N, D]` points).
  """
  if np.ndim(points) < 2:
    raise ValueError(f"`points` must have shape [..., N, D], got {np.shape(points)}.")
  d = grid_nearest_distance(points, cloud, grid, cloud_mask)
  return jnp.sum(jax.nn.sigmoid(-d), axis=-1)


def grid_body_collision_term(
  centres: jax.typing.ArrayLike,
  radii: jax.typing.ArrayLike,
  cloud: jax.typing.ArrayLike,
  grid: CloudGrid,
  cloud_mask: jax.typing.ArrayLike | None = None,
  *,
  length: float = 1.0,
) -> jax.Array:
  """`sum_n sum_b sigmoid(-(d(c_nb, cloud) - r_b) / length)` by `grid_nearest_distance`.

  Equal to `losses.body_collision_term` (hard minimum) for one path's sphere
  centres; a batch of paths gives one term per path.

  Args:
    centres: `[..., N, B, W]` body sphere centres along each path.
    radii: `[B]` sphere radii.
    cloud: `[M, W]` obstacle cloud.
    grid: its `CloudGrid`.
    cloud_mask: optional `[M]` bool (see `grid_nearest_distance`).
    length: the sigmoid's length scale (see `losses.body_collision_term`).

  Returns:
    `[...]` collision terms.
  """
  if np.ndim(centres) < 3:
    raise ValueError(f"`centres` must have shape [..., N, B, W], got {np.shape(centres)}.")
  d = grid_nearest_distance(centres, cloud, grid, cloud_mask)
  d = d - jnp.asarray(radii, d.dtype)
  return jnp.sum(jax.nn.sigmoid(losses.scaled_clearance(d, length)), axis=(-1, -2))
