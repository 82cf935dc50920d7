"""Tests for mpnet_jax.splines against SciPy and geometric invariants."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax_checks import assert_transforms_agree
from scipy.interpolate import RBFInterpolator

from mpnet_jax import splines

KERNELS = {1: "linear", 2: "thin_plate_spline", 3: "cubic"}


@pytest.mark.parametrize("order", [1, 2, 3])
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_interpolate_spline_matches_scipy(x64, order, dim):
  rng = np.random.default_rng(order * 10 + dim)
  x = rng.uniform(-1, 1, (2, 12, dim))
  y = rng.normal(size=(2, 12, 3))
  q = rng.uniform(-1, 1, (2, 9, dim))
  out = splines.interpolate_spline(x, y, q, order)
  chex.assert_shape(out, (2, 9, 3))
  for b in range(2):
    ref = RBFInterpolator(x[b], y[b], kernel=KERNELS[order], degree=1)(q[b])
    np.testing.assert_allclose(np.asarray(out[b]), ref, atol=1e-7, rtol=1e-7)


def test_interpolate_spline_interpolates_knots_and_jit_matches(x64):
  rng = np.random.default_rng(0)
  x = rng.uniform(-2, 2, (1, 10, 2))
  y = rng.normal(size=(1, 10, 1))
  out = splines.interpolate_spline(x, y, x, 2)
  np.testing.assert_allclose(np.asarray(out), y, atol=1e-9)
  jitted = jax.jit(splines.interpolate_spline, static_argnums=3)(x, y, x, 2)
  np.testing.assert_allclose(np.asarray(jitted), np.asarray(out), atol=1e-12)


def test_interpolate_spline_regularization_smooths(x64):
  rng = np.random.default_rng(1)
  x = rng.uniform(-1, 1, (1, 15, 2))
  y = rng.normal(size=(1, 15, 1))
  exact = splines.interpolate_spline(x, y, x, 2)
  smooth = splines.interpolate_spline(x, y, x, 2, regularization_weight=1.0)
  assert np.abs(np.asarray(exact - y)).max() < 1e-8
  assert np.abs(np.asarray(smooth - y)).max() > 1e-3


@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_kernel_gradient_at_zero_distance_matches_central_differences(x64, order):
  x = jnp.array([[[0.0, 0.0], [1.0, 0.5], [0.3, 1.0], [1.2, 1.4]]])
  y = jnp.array([[[1.0], [2.0], [0.0], [1.0]]])
  # Queries exactly on knots: r = 0 inside the kernel. Central differences are
  # symmetric about the knot, so they also give the cone r (order 1) slope 0.
  f = lambda q: splines.interpolate_spline(x, y, q, order).sum()
  q = x[:, :2]
  g = np.asarray(jax.grad(f)(q))
  h, fd = 1e-6, np.zeros(q.shape)
  for idx in np.ndindex(*q.shape):
    e = np.zeros(q.shape)
    e[idx] = h
    fd[idx] = (float(f(q + e)) - float(f(q - e))) / (2 * h)
  np.testing.assert_allclose(g, fd, atol=1e-6)


def test_resample_equal_spacing_on_polylines():
  rng = np.random.default_rng(3)
  for trial in range(5):
    pts = np.cumsum(rng.uniform(0.2, 1.5, (7, 2)), axis=0) - 5.0
    out = np.asarray(splines.resample_path(pts, 100))
    gaps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    assert np.max(np.abs(gaps / gaps.mean() - 1.0)) < 0.01, trial
  # A staircase with sharp corners: chords fall below arcs at the bends, but the
  # spread stays within 1% at a practical resolution.
  stairs = np.array([[0.0, 0], [1, 0], [1, 1], [2, 1], [2, 2]])
  gaps = np.linalg.norm(np.diff(np.asarray(splines.resample_path(stairs, 100)), axis=0), axis=1)
  assert np.std(gaps) / np.mean(gaps) < 0.01


def test_resample_straight_line_is_uniform_linspace(x64):
  start, goal = np.array([-3.0, 2.0, 1.0]), np.array([5.0, -1.0, 4.0])
  # Knots unevenly spread along a line: the spline is the line itself.
  s = np.array([0.0, 0.1, 0.15, 0.6, 1.0])[:, None]
  pts = start + s * (goal - start)
  out = splines.resample_path(pts, 11)
  ref = start + np.linspace(0, 1, 11)[:, None] * (goal - start)
  np.testing.assert_allclose(np.asarray(out), ref, atol=1e-5)


def test_resample_endpoints_exact_and_shapes():
  pts = jnp.array([[0.0, 0.0], [1.0, 2.0], [3.0, 2.5], [4.0, 4.0]])
  out = splines.resample_path(pts, 17)
  chex.assert_shape(out, (17, 2))
  np.testing.assert_array_equal(np.asarray(out[0]), np.asarray(pts[0]))
  np.testing.assert_array_equal(np.asarray(out[-1]), np.asarray(pts[-1]))


def test_resample_padding_matches_unpadded_with_the_unpadded_gradient(x64):
  pts = jnp.array([[0.0, 0.0], [1.0, 0.3], [2.0, 1.5], [2.5, 3.0], [4.0, 4.0]])
  ref = splines.resample_path(pts, 30)
  # Padding by goal repeats at the end and junk in the middle, both masked.
  pad = lambda p: jnp.concatenate([p[:2], jnp.array([[9.0, 9.0]]), p[2:], jnp.repeat(p[-1:], 4, 0)])
  padded = pad(pts)
  mask = jnp.array([1, 1, 0, 1, 1, 1, 0, 0, 0, 0], bool)
  out = splines.resample_path(padded, 30, mask)
  np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=1e-10)
  loss = lambda p, m=None: jnp.sum(splines.resample_path(p, 30, m) ** 2)
  grad = np.asarray(jax.grad(loss)(padded, mask))
  np.testing.assert_array_equal(grad[~np.asarray(mask)], 0.0)
  # The real waypoints' gradient is the unpadded path's, which matches finite differences.
  unpadded = jax.grad(loss)(pts)
  np.testing.assert_allclose(grad[np.asarray(mask)], np.asarray(unpadded), atol=1e-8)
  chex.assert_numerical_grads(loss, (pts,), order=1, atol=1e-5, rtol=1e-5, eps=1e-6)


def test_resample_gradient_matches_finite_differences(x64):
  pts = jnp.array([[0.0, 0.0], [1.0, 0.3], [2.0, 1.5], [4.0, 4.0]])
  w = jnp.asarray(np.random.default_rng(0).normal(size=(12, 2)))
  f = lambda p: jnp.sum(w * splines.resample_path(p, 12))
  chex.assert_numerical_grads(f, (pts,), order=1, atol=1e-4, rtol=1e-4, eps=1e-5)


def test_resample_jit_and_vmap_agree():
  rng = np.random.default_rng(4)
  batch = jnp.asarray(np.cumsum(rng.uniform(0.2, 1.0, (3, 6, 2)), axis=1))
  masks = jnp.array([[1, 1, 1, 1, 1, 1], [1, 1, 1, 1, 0, 0], [1, 0, 1, 1, 1, 0]], bool)
  fn = lambda p, m: splines.resample_path(p, 20, m)
  _, vm = assert_transforms_agree(fn, (batch, masks), vmap_axes=0, rtol=1e-7, atol=1e-5)
  chex.assert_shape(vm, (3, 20, 2))


@pytest.mark.parametrize(
  "call, match",
  [
    (lambda: splines.resample_path(np.zeros((4, 2)) + np.arange(4)[:, None], 1), "num_points"),
    (lambda: splines.resample_path(np.array([[0.0, 0], [np.nan, 1]]), 5), "points"),
    (lambda: splines.resample_path(np.zeros((4,)), 5), "rank 2"),
    (lambda: splines.resample_path(np.ones((3, 2)), 5, np.ones(4, bool)), "mask"),
    (lambda: splines.resample_path(np.ones((3, 2)), 5, np.array([1, 0, 0], bool)), "at least 2"),
    (
      lambda: splines.interpolate_spline(
        np.ones((1, 3, 2)), np.ones((1, 4, 1)), np.ones((1, 2, 2)), 2
      ),
      "train_values",
    ),
    (
      lambda: splines.interpolate_spline(
        np.ones((1, 3, 2)), np.ones((1, 3, 1)), np.ones((1, 2, 3)), 2
      ),
      "query_points",
    ),
    (
      lambda: splines.interpolate_spline(
        np.ones((1, 3, 2)), np.ones((1, 3, 1)), np.ones((1, 2, 2)), 0
      ),
      "order",
    ),
  ],
)
def test_bad_input_raises_clear_errors(call, match):
  with pytest.raises(ValueError, match=match):
    call()


def _stalled_rollout(rng, dim=2, steps=12, shrink=0.3):
  """A rollout whose steps shrink geometrically (it never reaches), then the goal."""
  start, goal = rng.uniform(-10, -5, dim), rng.uniform(5, 10, dim)
  pts, p, step = [start], start.copy(), rng.uniform(0.5, 1.5, dim)
  for _ in range(steps):
    p = p + step
    step = step * shrink
    pts.append(p.copy())
  return np.array(pts + [goal])


def _condition_number(points, num_points, merge_fraction):
  mask = jnp.ones(points.shape[0], bool)
  t, kept = splines.spline_knots(jnp.asarray(points), mask, num_points, merge_fraction)
  lhs, _ = splines._system(t[None, :, None], jnp.asarray(points)[None], 2, 0.0, kept[None])
  return float(np.linalg.cond(np.asarray(lhs[0]))), np.asarray(kept)


def test_merging_bounds_the_condition_number_of_stalled_rollouts(x64):
  rng = np.random.default_rng(0)
  for trial in range(5):
    pts = _stalled_rollout(rng)
    unmerged, _ = _condition_number(pts, 48, 0.0)
    merged, kept = _condition_number(pts, 48, splines.DEFAULT_MERGE_FRACTION)
    assert unmerged > 1e7, (trial, unmerged)  # The defect this guards against.
    assert merged < 1e5, (trial, merged)
    assert kept[0] and kept[-1] and kept.sum() < len(pts), trial


def test_merging_leaves_well_spread_paths_unchanged():
  rng = np.random.default_rng(1)
  for _ in range(5):
    pts = np.cumsum(rng.uniform(0.3, 1.5, (9, 3)), axis=0)
    mask = np.ones(9, bool)
    mask[4] = False  # A padded waypoint: merging only looks at real ones.
    merged = splines.resample_path(pts, 64, mask, merge_fraction=0.25)
    plain = splines.resample_path(pts, 64, mask, merge_fraction=0.0)
    np.testing.assert_array_equal(np.asarray(merged), np.asarray(plain))


def _merge_reference(points, mask, min_distance):
  """Brute-force `merge_close_waypoints` in plain Python."""
  real = [i for i in range(len(points)) if mask[i]]
  first, goal = real[0], real[-1]
  keep, last = np.zeros(len(points), bool), points[first]
  for i in real:
    if i in (first, goal) or np.linalg.norm(points[i] - last) >= min_distance:
      keep[i], last = True, points[i]
  for i in real:
    if i not in (first, goal) and np.linalg.norm(points[i] - points[goal]) < min_distance:
      keep[i] = False
  return keep


def test_merge_close_waypoints_matches_a_python_reference():
  rng = np.random.default_rng(2)
  for trial in range(20):
    pts = np.cumsum(rng.exponential(0.3, (15, 2)) * rng.choice([0.01, 1.0], (15, 1)), axis=0)
    mask = rng.uniform(size=15) < 0.8
    mask[rng.choice(15, 2, replace=False)] = True
    got = splines.merge_close_waypoints(jnp.asarray(pts), jnp.asarray(mask), 0.2)
    np.testing.assert_array_equal(np.asarray(got), _merge_reference(pts, mask, 0.2), str(trial))


def test_merged_resample_gradient_matches_finite_differences_and_skips_dropped(x64):
  pts = jnp.asarray(_stalled_rollout(np.random.default_rng(3), steps=6))
  w = jnp.asarray(np.random.default_rng(4).normal(size=(24, 2)))
  f = lambda p: jnp.sum(w * splines.resample_path(p, 24))
  chex.assert_numerical_grads(f, (pts,), order=1, atol=1e-4, rtol=1e-4, eps=1e-6)
  kept = np.asarray(splines.spline_knots(pts, jnp.ones(len(pts), bool), 24, 0.25)[1])
  assert not kept.all()
  np.testing.assert_array_equal(np.asarray(jax.grad(f)(pts))[~kept], 0.0)
