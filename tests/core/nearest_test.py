"""Tests for mpnet_jax.core.nearest against brute force (losses) and float64 NumPy."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnet_jax.core import losses, nearest
from mpnet_jax.data import environments

LOW, HIGH = -20.0, 20.0


def _boxes_cloud(rng, dim, num_boxes, per_box, size=5.0):
  """Points uniform in `num_boxes` boxes of side `size` inside [-20, 20]^D (Simple2D-like)."""
  centers = rng.uniform(LOW + size, HIGH - size, (num_boxes, 1, dim))
  unit = rng.uniform(-0.5, 0.5, (num_boxes, per_box, dim))
  return (centers + size * unit).reshape(-1, dim).astype(np.float32)


def _exact_nearest(queries, cloud, mask=None):
  """Float64 NumPy nearest index (lowest index among ties) and second-nearest gap."""
  q = np.asarray(queries, np.float64)
  c = np.asarray(cloud, np.float64)
  sq = np.sum(np.square(q[:, None, :] - c[None]), axis=-1)
  if mask is not None:
    sq = np.where(np.asarray(mask, bool)[None], sq, np.inf)
  idx = np.argmin(sq, axis=-1)
  two = np.sqrt(np.partition(sq, 1, axis=-1)[:, :2])
  return idx, two[:, 1] - two[:, 0]


def _exact_terms(points, cloud, mask=None):
  """Float64 NumPy distances `[N]`, collision term `[]` and its gradient `[N, D]`."""
  idx, _ = _exact_nearest(points, cloud, mask)
  diff = np.asarray(points, np.float64) - np.asarray(cloud, np.float64)[idx]
  dist = np.linalg.norm(diff, axis=-1)
  sig = 1.0 / (1.0 + np.exp(dist))
  grad = -(sig * (1.0 - sig) / np.maximum(dist, 1e-30))[:, None] * diff
  return dist, np.sum(sig), grad


def _cell_queries(rng, grid, per_cell, num_cells=None):
  """Queries in closed cell boxes: their 2^D corners and `per_cell` random points.

  Args:
    rng: NumPy generator.
    grid: the `CloudGrid`.
    per_cell: random queries per cell (besides the corners).
    num_cells: optional number of random cells (all cells when None).

  Returns:
    `(queries [Q, D] float64, cells [Q] flat cell index)`.
  """
  lower = np.asarray(grid.lower, np.float64)
  cell = np.asarray(grid.cell, np.float64)
  shape = grid.candidates.shape[:-1]
  dim = len(shape)
  flat = np.arange(int(np.prod(shape)))
  if num_cells is not None:
    flat = rng.choice(flat, num_cells, replace=False)
  index = np.stack(np.unravel_index(flat, shape), axis=-1)
  corners = np.stack(np.meshgrid(*[np.arange(2)] * dim, indexing="ij"), -1).reshape(-1, dim)
  frac = np.concatenate(
    [
      np.broadcast_to(corners, (index.shape[0],) + corners.shape),
      rng.uniform(0, 1, (index.shape[0], per_cell, dim)),
    ],
    axis=1,
  )
  queries = lower + (index[:, None, :] + frac) * cell
  return queries.reshape(-1, dim), np.repeat(flat, frac.shape[1])


@pytest.mark.parametrize(
  ("dim", "cells", "masked"), [(2, 16, False), (2, (12, 20), True), (3, 6, False)]
)
def test_candidate_lists_hold_the_float64_nearest_of_every_cell(dim, cells, masked):
  rng = np.random.default_rng(dim)
  cloud = _boxes_cloud(rng, dim, num_boxes=5, per_box=60)
  mask = None
  if masked:
    mask = rng.uniform(size=cloud.shape[0]) < 0.7
    cloud[~mask] = rng.uniform(LOW, HIGH, (int(np.sum(~mask)), dim))  # Junk padding.
  grid = nearest.build_grid(cloud, mask, lower=LOW, upper=HIGH, cells_per_axis=cells)
  shape = (cells,) * dim if isinstance(cells, int) else cells
  k = grid.candidates.shape[-1]
  chex.assert_shape(grid.lower, (dim,))
  chex.assert_shape(grid.cell, (dim,))
  chex.assert_shape(grid.candidates, (*shape, k))
  assert grid.candidates.dtype == jnp.int32
  lists = np.asarray(grid.candidates).reshape(-1, k)
  assert np.all(np.diff(lists, axis=-1) >= 0), "lists must be sorted by cloud index"
  if masked:
    assert np.all(mask[lists]), "a padded cloud point is a candidate"
  queries, cell_of = _cell_queries(rng, grid, per_cell=6)
  idx, _ = _exact_nearest(queries, cloud, mask)
  hit = np.any(lists[cell_of] == idx[:, None], axis=-1)
  assert hit.all(), f"{np.sum(~hit)} of {hit.size} queries miss their nearest point"
  # The lists are far shorter than the cloud (the point of the grid).
  assert k < cloud.shape[0] / 4


def test_candidate_lists_of_simple2d_environment():
  env = environments.simple2d_environment(3)
  cloud = env.sample_cloud(0)
  grid = nearest.default_grid(cloud, lower=env.bounds[:, 0], upper=env.bounds[:, 1])
  k = grid.candidates.shape[-1]
  chex.assert_shape(grid.candidates, (128, 128, k))
  np.testing.assert_allclose(np.asarray(grid.lower), -24.0)
  np.testing.assert_allclose(np.asarray(grid.cell), 48 / 128, rtol=1e-6)
  lists = np.asarray(grid.candidates).reshape(-1, k)
  queries, cell_of = _cell_queries(np.random.default_rng(1), grid, per_cell=2, num_cells=600)
  idx, _ = _exact_nearest(queries, cloud)
  assert np.all(np.any(lists[cell_of] == idx[:, None], axis=-1))
  assert k <= 30


@jax.jit
def _brute(points, cloud, mask=None):
  """Brute-force value and gradient of the collision term (losses)."""
  return jax.value_and_grad(losses.collision_term)(points, cloud, mask)


@jax.jit
def _by_grid(points, cloud, grid, mask=None):
  """Grid value and gradient of the collision term, and the `[...]` distances."""

  def loss(p):
    d = nearest.grid_nearest_distance(p, cloud, grid, mask)
    return jnp.sum(jax.nn.sigmoid(-d)), d

  (value, d), grad = jax.value_and_grad(loss, has_aux=True)(points)
  return value, grad, d


def _border_queries(grid, rng, num):
  """Queries exactly on cell borders and grid corners (lower and upper bounds)."""
  lower = np.asarray(grid.lower, np.float64)
  cell = np.asarray(grid.cell, np.float64)
  shape = np.asarray(grid.candidates.shape[:-1])
  dim = shape.shape[0]
  ij = rng.integers(0, shape + 1, (num, dim))  # Vertices, upper bound included.
  free = rng.uniform(0, shape, (num, dim))
  on_face = rng.uniform(size=(num, dim)) < 0.5
  corners = np.stack(np.meshgrid(*[[0, 1]] * dim, indexing="ij"), -1).reshape(-1, dim) * shape
  frac = np.concatenate([np.where(on_face, ij, free), corners])
  return lower + frac * cell


def test_float64_value_and_gradient_equal_brute_force_3d(x64):
  # In float64 the matmul-form brute force ranks points exactly (to 1e-12), so
  # both pick the same nearest point: the values and gradients are identical.
  # (2D is checked in float32 below, and on exact ties further down.)
  dim = 3
  rng = np.random.default_rng(13)
  cloud = _boxes_cloud(rng, dim, num_boxes=6, per_box=50).astype(np.float64)
  grid = nearest.build_grid(cloud, lower=LOW, upper=HIGH, cells_per_axis=6)
  points = np.concatenate(
    [
      rng.uniform(LOW, HIGH, (300, dim)),
      _border_queries(grid, rng, 100),
      cloud[:20],  # Exactly on cloud points: zero gradient, not NaN.
    ]
  )
  points = jnp.asarray(points, jnp.float64)
  vg, gg, d = _by_grid(points, cloud, grid)
  vb, gb = _brute(points, cloud)
  chex.assert_shape(d, (points.shape[0],))
  chex.assert_shape(gg, points.shape)
  np.testing.assert_allclose(d, losses.nearest_distance(points, cloud), rtol=1e-12, atol=1e-12)
  assert np.all(np.isfinite(gg))
  np.testing.assert_allclose(vg, vb, rtol=1e-12)
  np.testing.assert_allclose(gg, gb, rtol=1e-9, atol=1e-12)
  np.testing.assert_array_equal(gg[-20:], 0.0)


@pytest.mark.parametrize("dim", [2, 3])
def test_float32_matches_brute_force_and_float64_reference(dim):
  rng = np.random.default_rng(20 + dim)
  if dim == 2:
    env = environments.simple2d_environment(7)
  else:
    env = environments.complex3d_environment(5)
  cloud = env.sample_cloud(rng)
  grid = nearest.default_grid(cloud, lower=env.bounds[:, 0], upper=env.bounds[:, 1])
  points = np.concatenate(
    [
      rng.uniform(LOW, HIGH, (400, dim)),
      cloud[:200] + rng.normal(scale=0.05, size=(200, dim)),  # Grazing the obstacles.
      _border_queries(grid, rng, 100),
    ]
  ).astype(np.float32)
  vg, gg, d = _by_grid(points, cloud, grid)
  vb, gb = _brute(points, cloud)
  np.testing.assert_allclose(vg, vb, rtol=1e-5)
  # Both pick the same point wherever the float64 gap to the second nearest
  # exceeds the matmul form's float32 rounding; the grid's direct differences
  # pick the float64 nearest everywhere.
  _, gap = _exact_nearest(points, cloud)
  clear = gap > 1e-2
  assert clear.mean() > 0.9
  np.testing.assert_allclose(gg[clear], gb[clear], rtol=1e-5, atol=1e-7)
  dist, _, ref = _exact_terms(points, cloud)
  np.testing.assert_allclose(gg, ref, rtol=1e-4, atol=1e-6)
  np.testing.assert_allclose(d, dist, rtol=1e-5, atol=1e-6)


def test_queries_outside_the_grid_fall_back_to_brute_force():
  rng = np.random.default_rng(3)
  cloud = _boxes_cloud(rng, 2, num_boxes=7, per_box=40)
  grid = nearest.build_grid(cloud, lower=-10.0, upper=10.0, cells_per_axis=8)
  inside = rng.uniform(-10, 10, (50, 2)).astype(np.float32)
  far = np.array([[-300.0, 0.0], [0.0, 250.0], [10.5, -10.0]], np.float32)
  points = np.concatenate([inside, far])
  # The grid alone clamps the far queries into border cells, whose lists need
  # not hold their nearest points: without the fallback these would be wrong.
  alone = jax.jit(nearest._grid_search)(points, cloud, grid)
  exact = np.linalg.norm(points - cloud[_exact_nearest(points, cloud)[0]], axis=-1)
  assert np.max(np.abs(np.asarray(alone) - exact)) > 1e-2
  vg, gg, d = _by_grid(points, cloud, grid)
  _, ref_value, ref_grad = _exact_terms(points, cloud)
  np.testing.assert_allclose(d, exact, rtol=1e-5)
  np.testing.assert_allclose(vg, ref_value, rtol=1e-5)
  np.testing.assert_allclose(gg, ref_grad, rtol=1e-4, atol=1e-8)
  # In bounds, the grid alone gives the same numbers.
  np.testing.assert_allclose(alone[:50], d[:50], rtol=1e-6)


def test_masked_cloud_and_leading_dims():
  rng = np.random.default_rng(4)
  cloud = _boxes_cloud(rng, 2, num_boxes=4, per_box=50)
  mask = np.ones(cloud.shape[0], bool)
  mask[::3] = False
  points = rng.uniform(LOW, HIGH, (3, 5, 40, 2)).astype(np.float32)
  cloud[~mask] = points.reshape(-1, 2)[: int(np.sum(~mask))]  # Padding right on the queries.
  grid = nearest.default_grid(cloud, mask, lower=LOW, upper=HIGH, cells_per_axis=16)
  value, grad, d = _by_grid(points, cloud, grid, mask)
  chex.assert_shape(d, (3, 5, 40))
  chex.assert_shape(grad, points.shape)
  ref_d, ref_value, ref_grad = _exact_terms(points.reshape(-1, 2), cloud, mask)
  np.testing.assert_allclose(d.reshape(-1), ref_d, rtol=1e-5, atol=1e-6)
  assert np.min(d) > 0.0  # The padding points were not used.
  np.testing.assert_allclose(value, ref_value, rtol=1e-5)
  np.testing.assert_allclose(grad.reshape(-1, 2), ref_grad, rtol=1e-4, atol=1e-7)
  terms = nearest.grid_collision_term(points, cloud, grid, mask)
  chex.assert_shape(terms, (3, 5))
  ref_terms = np.sum(1 / (1 + np.exp(ref_d.reshape(3, 5, 40))), axis=-1)
  np.testing.assert_allclose(terms, ref_terms, rtol=1e-5)


def test_build_grids_stacks_with_a_common_k_and_batches_under_vmap_and_map():
  rng = np.random.default_rng(5)
  clouds = np.stack([_boxes_cloud(rng, 2, num_boxes=5, per_box=40) for _ in range(3)])
  masks = np.ones(clouds.shape[:2], bool)
  masks[1, 150:] = False
  kwargs = dict(lower=LOW, upper=HIGH, cells_per_axis=10)
  grids = nearest.build_grids(clouds, masks, **kwargs)
  singles = [nearest.build_grid(clouds[e], masks[e], **kwargs) for e in range(3)]
  k = max(g.candidates.shape[-1] for g in singles)
  chex.assert_shape(grids.lower, (3, 2))
  chex.assert_shape(grids.cell, (3, 2))
  chex.assert_shape(grids.candidates, (3, 10, 10, k))
  for e, single in enumerate(singles):
    own = single.candidates.shape[-1]
    np.testing.assert_array_equal(grids.candidates[e, ..., :own], single.candidates)
    # Padding repeats the last real candidate.
    np.testing.assert_array_equal(
      grids.candidates[e, ..., own:],
      np.broadcast_to(single.candidates[..., -1:], (10, 10, k - own)),
    )
  points = jnp.asarray(rng.uniform(LOW, HIGH, (3, 4, 30, 2)), jnp.float32)

  def task(p, c, m, g):
    return nearest.grid_collision_term(p, c, g, m)

  def ref_task(p, c, m):
    return jax.vmap(losses.collision_term, in_axes=(0, None, None))(p, c, m)

  def loss(p):
    terms = jax.vmap(task)(p, clouds, masks, grids)
    return jnp.sum(terms), terms

  def ref_loss(p):
    terms = jax.vmap(ref_task)(p, clouds, masks)
    return jnp.sum(terms), terms

  (_, terms), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(points)
  (_, ref), ref_grads = jax.jit(jax.value_and_grad(ref_loss, has_aux=True))(points)
  by_map = jax.jit(lambda a: jax.lax.map(lambda x: task(*x), a))((points, clouds, masks, grids))
  chex.assert_shape(terms, (3, 4))
  chex.assert_shape(by_map, (3, 4))
  np.testing.assert_allclose(terms, ref, rtol=1e-5)
  np.testing.assert_allclose(by_map, ref, rtol=1e-5)
  np.testing.assert_allclose(grads, ref_grads, rtol=1e-4, atol=1e-7)
  with pytest.raises(ValueError, match="indexed or mapped over"):
    nearest.grid_nearest_distance(points[0], clouds[0], grids)


def test_num_candidates_and_input_errors():
  rng = np.random.default_rng(6)
  cloud = _boxes_cloud(rng, 2, num_boxes=3, per_box=40)
  kwargs = dict(lower=LOW, upper=HIGH, cells_per_axis=8)
  needed = nearest.build_grid(cloud, **kwargs).candidates.shape[-1]
  with pytest.raises(ValueError, match=f"K must be >= {needed}"):
    nearest.build_grid(cloud, num_candidates=needed - 1, **kwargs)
  wide = nearest.build_grid(cloud, num_candidates=needed + 5, **kwargs)
  chex.assert_shape(wide.candidates, (8, 8, needed + 5))
  narrow = nearest.build_grid(cloud, **kwargs).candidates
  np.testing.assert_array_equal(wide.candidates[..., :needed], narrow)
  np.testing.assert_array_equal(wide.candidates[..., needed:], narrow[..., -1:].repeat(5, -1))
  clouds = np.stack([cloud, cloud[::-1]])
  with pytest.raises(ValueError, match="for environment"):
    nearest.build_grids(clouds, num_candidates=needed - 1, **kwargs)
  with pytest.raises(ValueError, match="no real cloud point"):
    nearest.build_grid(cloud, np.zeros(cloud.shape[0], bool), **kwargs)
  with pytest.raises(ValueError, match="Environment 1: .*no real cloud point"):
    nearest.build_grids(
      clouds, np.array([[True] * cloud.shape[0], [False] * cloud.shape[0]]), **kwargs
    )
  with pytest.raises(ValueError, match="upper"):
    nearest.build_grid(cloud, lower=1.0, upper=1.0, cells_per_axis=4)
  with pytest.raises(ValueError, match="cells_per_axis"):
    nearest.build_grid(cloud, lower=LOW, upper=HIGH, cells_per_axis=(4, 4, 4))
  with pytest.raises(ValueError, match="cloud_mask"):
    nearest.build_grid(cloud, np.ones(3, bool), **kwargs)
  grid = nearest.build_grid(cloud, **kwargs)
  points = rng.uniform(LOW, HIGH, (64, 2)).astype(np.float32)
  with pytest.raises(ValueError, match="another cloud"):
    nearest.grid_nearest_distance(points, cloud[:10], grid)
  with pytest.raises(ValueError, match=r"\[\.\.\., 2\]"):
    nearest.grid_nearest_distance(points[:, :1], cloud, grid)


def test_default_grid_bounds_and_resolution():
  rng = np.random.default_rng(7)
  cloud = rng.uniform([0.0, -1.0, 2.0], [4.0, 1.0, 6.0], (300, 3)).astype(np.float32)
  grid = nearest.default_grid(cloud, margin=0.25)
  lo, hi = cloud.min(0).astype(np.float64), cloud.max(0).astype(np.float64)
  pad = 0.25 * (hi - lo)
  np.testing.assert_allclose(grid.lower, lo - pad, rtol=1e-6)
  np.testing.assert_allclose(
    np.asarray(grid.lower) + np.asarray(grid.cell) * 32, hi + pad, rtol=1e-5, atol=1e-5
  )
  chex.assert_shape(grid.candidates, (32, 32, 32, grid.candidates.shape[-1]))
  coarse = nearest.default_grid(cloud, lower=-10, upper=10, margin=0.0, cells_per_axis=(4, 5, 6))
  chex.assert_shape(coarse.candidates, (4, 5, 6, coarse.candidates.shape[-1]))
  np.testing.assert_allclose(coarse.cell, [5.0, 4.0, 20 / 6], rtol=1e-6)
  # Float32 cells are rounded up so that queries on the workspace bounds stay
  # on the grid path (float32(40 / 96) * 96 - 20 is 19.999999 before rounding,
  # as a fused multiply-add computes it).
  grid = nearest.build_grid(cloud[:, :2], lower=LOW, upper=HIGH, cells_per_axis=(96, 7))
  top = np.asarray(grid.lower) + np.asarray(grid.cell) * np.float32([96, 7])
  assert top.dtype == np.float32 and np.all(top >= HIGH) and np.all(grid.lower <= LOW)


def test_gradients_are_finite_on_cloud_points_borders_and_the_upper_bound():
  # A cloud on the cell lattice itself: queries on cloud points, cell borders
  # and the grid's upper corner, in float32.
  cloud = np.stack(np.meshgrid([0.0, 2.0, 4.0], [0.0, 4.0], indexing="ij"), -1).reshape(-1, 2)
  cloud = cloud.astype(np.float32)
  grid = nearest.build_grid(cloud, lower=0.0, upper=4.0, cells_per_axis=4)
  points = jnp.asarray(
    [[0.0, 0.0], [4.0, 4.0], [1.0, 1.0], [2.0, 2.0], [3.0, 1.0], [4.0, 0.0], [1.0, 2.0]],
    jnp.float32,
  )
  _, g, d = _by_grid(points, cloud, grid)
  np.testing.assert_allclose(d, [0.0, 0.0, np.sqrt(2), 2.0, np.sqrt(2), 0.0, np.sqrt(5)], rtol=1e-6)
  assert np.all(np.isfinite(g))
  np.testing.assert_array_equal(g[np.array([0, 1, 5])], 0.0)
  # Exact ties (integer coordinates) go to the lowest cloud index, as brute
  # force's argmin: cloud index 0 (0, 0) for (1, 1) and (1, 2), 2 (2, 0) for
  # (2, 2) and (3, 1). The gradient -sigmoid'(d) (p - o) / d shows which.
  sig = lambda x: 1 / (1 + np.exp(x))
  slope = lambda x: sig(x) * (1 - sig(x)) / x
  expected = np.zeros((7, 2))
  for row, (p, o) in {
    2: ((1, 1), (0, 0)),
    3: ((2, 2), (2, 0)),
    4: ((3, 1), (2, 0)),
    6: ((1, 2), (0, 0)),
  }.items():
    diff = np.subtract(p, o)
    expected[row] = -slope(np.linalg.norm(diff)) * diff
  np.testing.assert_allclose(g, expected, rtol=1e-5, atol=1e-8)
  np.testing.assert_allclose(g, _brute(points, cloud)[1], rtol=1e-6, atol=1e-8)


def test_benchmark_smoke_run(capsys):
  from experiments import benchmark_nearest

  rows = benchmark_nearest.run(2, [8], num_paths=2, num_points=16, repeats=1)
  (row,) = rows
  assert (row["dim"], row["cells"]) == (2, 8)
  assert row["k"] >= 1 and row["brute_ms"] > 0 and row["grid_bwd_ms"] > 0
  assert row["value_diff"] < 1e-4 and row["grid_vs_f64"] < 1e-4
  benchmark_nearest.print_table(rows)
  assert "brute" in capsys.readouterr().out
