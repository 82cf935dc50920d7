"""Tests for mpnet_jax.core.metrics against brute force and dense sampling."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnet_jax.core import losses, metrics, splines
from tests.jax_checks import assert_transforms_agree

CENTERS = np.array([[0.0, 0.0], [5.0, 5.0], [-6.0, 3.0]])
SIZES = np.array([[2.0, 2.0], [3.0, 1.0], [1.0, 4.0]])


def test_collision_percentage_matches_brute_force():
  rng = np.random.default_rng(0)
  pts, cloud = rng.uniform(-3, 3, (100, 2)), rng.uniform(-3, 3, (60, 2))
  eps = 0.25
  ref = np.mean([min(np.linalg.norm(p - o) for o in cloud) <= eps for p in pts])
  np.testing.assert_allclose(float(metrics.collision_percentage(pts, cloud, eps)), ref)
  assert 0.0 < ref < 1.0


def test_collision_rate_strictly_greater():
  perc = jnp.array([0.0, 0.0, 0.05, 0.1, 0.2])
  assert float(metrics.collision_rate(perc, 0.0)) == pytest.approx(0.6)
  assert float(metrics.collision_rate(perc, 0.1)) == pytest.approx(0.2)
  assert float(metrics.collision_rate(perc, 0.5)) == 0.0


def test_point_cloud_epsilon_matches_brute_force_and_mask():
  rng = np.random.default_rng(1)
  cloud = rng.uniform(-1, 1, (40, 3))
  nn = [min(np.linalg.norm(cloud[i] - cloud[j]) for j in range(40) if j != i) for i in range(40)]
  np.testing.assert_allclose(
    float(metrics.point_cloud_epsilon(cloud)), 0.5 * np.mean(nn), rtol=1e-5
  )
  padded = np.concatenate([cloud, np.zeros((5, 3))])
  mask = np.arange(45) < 40
  np.testing.assert_allclose(
    float(metrics.point_cloud_epsilon(padded, mask)), 0.5 * np.mean(nn), rtol=1e-5
  )


def test_points_in_boxes_inclusive_boundary():
  pts = np.array([[1.0, 1.0], [1.0001, 0.0], [5.0, 5.5], [-6.5, 5.0], [0.0, 3.0]])
  np.testing.assert_array_equal(
    np.asarray(metrics.points_in_boxes(pts, CENTERS, SIZES)), [True, False, True, True, False]
  )


def _dense_segment_hits(a, b, centers, sizes, n=4001):
  t = np.linspace(0, 1, n)[:, None]
  pts = a[None] + t * (b - a)[None]
  inside = np.abs(pts[:, None, :] - centers[None]) <= sizes[None] / 2
  return bool(np.any(np.all(inside, axis=-1)))


def test_segments_agree_with_dense_sampling_2d_and_3d():
  rng = np.random.default_rng(2)
  for dim in (2, 3):
    centers = rng.uniform(-4, 4, (4, dim))
    sizes = rng.uniform(0.5, 2.5, (4, dim))
    a, b = rng.uniform(-6, 6, (300, dim)), rng.uniform(-6, 6, (300, dim))
    got = np.asarray(metrics.segments_in_collision(a, b, centers, sizes))
    ref = np.array([_dense_segment_hits(a[i], b[i], centers, sizes) for i in range(300)])
    # Dense sampling can only miss hits (tiny corner clips), never invent them.
    assert np.all(got[ref])
    assert np.mean(got == ref) > 0.98
    assert 0.05 < ref.mean() < 0.95


def test_segments_exact_cases():
  c, s = np.array([[0.0, 0.0]]), np.array([[2.0, 2.0]])
  cases = [
    ((-3.0, 1.0), (3.0, 1.0), True),  # runs along the top edge: touching counts
    ((-3.0, 1.0001), (3.0, 1.0001), False),
    ((-3.0, -3.0), (3.0, 3.0), True),  # through the diagonal
    ((0.0, 0.0), (0.0, 0.0), True),  # a degenerate segment inside
    ((2.0, 0.0), (5.0, 0.0), False),  # axis-parallel, outside
    ((1.0, 1.0), (3.0, 3.0), True),  # starts on the corner
    ((1.5, 0.0), (0.0, 1.5), True),  # clips the corner region
    ((2.0, 0.0), (0.0, 2.0001), False),  # passes beside the corner (1, 1)
  ]
  a = np.array([x[0] for x in cases])
  b = np.array([x[1] for x in cases])
  np.testing.assert_array_equal(
    np.asarray(metrics.segments_in_collision(a, b, c, s)), [x[2] for x in cases]
  )


def test_path_in_collision_with_mask_and_jit():
  c, s = np.array([[0.0, 0.0]]), np.array([[2.0, 2.0]])
  path = np.array([[-3.0, 3.0], [3.0, 3.0], [0.0, 0.0], [3.0, -3.0]])
  assert bool(metrics.path_in_collision(path, c, s))
  # Masking the point inside the box leaves a free path (3, 3) -> (3, -3).
  mask = np.array([1, 1, 0, 1], bool)
  assert not bool(metrics.path_in_collision(path, c, s, mask))
  assert not bool(jax.jit(metrics.path_in_collision)(path, c, s, mask))


def test_vmap_equals_loop():
  rng = np.random.default_rng(3)
  paths = rng.uniform(-8, 8, (6, 5, 2))
  fn = lambda p: metrics.path_in_collision(p, CENTERS, SIZES)
  loop, got = assert_transforms_agree(fn, (paths,), vmap_axes=0)  # Booleans: equal.
  assert loop.dtype == bool and loop.any() and not loop.all()


@pytest.mark.parametrize(
  "call, match",
  [
    (lambda: metrics.points_in_boxes(np.zeros((2, 3)), CENTERS, SIZES), "dimension"),
    (lambda: metrics.points_in_boxes(np.zeros((2, 2)), CENTERS, SIZES[:2]), "box_sizes"),
    (lambda: metrics.collision_percentage(np.zeros((2, 2)), np.zeros((0, 2)), 0.1), "cloud"),
    (
      lambda: metrics.collision_percentage(np.full((2, 2), np.nan), np.zeros((3, 2)), 0.1),
      "points",
    ),
    (lambda: metrics.collision_rate(np.zeros((0,)), 0.0), "percentages"),
    (lambda: metrics.point_cloud_epsilon(np.zeros((1, 2))), "at least 2"),
  ],
)
def test_bad_input(call, match):
  with pytest.raises(ValueError, match=match):
    call()


def test_a_non_finite_path_is_a_colliding_failure_not_a_free_path():
  from mpnet_jax.stages import evaluate

  cloud = jnp.array([[10.0, 10.0], [11.0, 10.0]])
  good = jnp.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
  bad = good.at[1, 1].set(jnp.nan)
  pts = jnp.stack([good, bad])
  mask = jnp.ones((2, 3), bool)
  m = metrics.evaluate_paths(
    pts,
    mask,
    jnp.array([True, True]),
    jnp.stack([good, good]),
    mask,
    cloud,
    0.1,
    jnp.array([[5.0, 5.0]]),
    jnp.array([[1.0, 1.0]]),
    num_points_l2=8,
    num_points_collision=16,
  )
  np.testing.assert_array_equal(np.asarray(m.finite), [True, False])
  np.testing.assert_array_equal(np.asarray(m.collision_fraction), [0.0, 1.0])
  np.testing.assert_array_equal(np.asarray(m.exact_collision), [False, True])
  np.testing.assert_array_equal(np.asarray(m.reached), [True, False])
  row = evaluate.summarize([jax.device_get(m)], [np.ones(2, bool)], gammas=(0.0,))
  assert row["non_finite_paths"] == 1
  np.testing.assert_allclose(row["path_length"], 2.0, rtol=1e-5)  # The finite path only.
  assert row["collision_rate_gamma0"] == 0.5 and row["exact_collision_rate"] == 0.5
  assert row["reached_rate"] == 0.5


def test_path_length_is_measured_on_the_waypoints_and_resampled_beside_it():
  rng = np.random.default_rng(5)
  pts = rng.uniform(-5, 5, (3, 7, 2))
  mask = np.ones((3, 7), bool)
  mask[1, 3] = mask[2, 5:] = False
  pts[1, 3] = pts[2, 5:] = 1e3  # Padded waypoints hold junk that must not count.
  m = metrics.evaluate_paths(
    pts,
    mask,
    np.ones(3, bool),
    pts,
    mask,
    rng.uniform(-5, 5, (4, 2)),
    0.1,
    num_points_l2=64,
    num_points_collision=16,
  )
  for p in range(3):
    real = pts[p][mask[p]]
    ref = np.sum(np.linalg.norm(np.diff(real, axis=0), axis=1))  # The seed's eq. 4.1.
    np.testing.assert_allclose(float(m.path_length[p]), ref, rtol=1e-5)
    spline = splines.resample_path(pts[p], 64, mask[p])
    np.testing.assert_allclose(float(m.resampled_length[p]), float(losses.path_length(spline)))
