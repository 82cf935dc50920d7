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
def test_kernel_gradient_finite_at_zero_distance(order):
  x = jnp.array([[[0.0, 0.0], [1.0, 0.5], [0.3, 1.0], [1.2, 1.4]]])
  y = jnp.array([[[1.0], [2.0], [0.0], [1.0]]])
  # A query exactly on a knot: r = 0 inside the kernel.
  f = lambda q: splines.interpolate_spline(x, y, q, order).sum()
  g = jax.grad(f)(x[:, :2])
  assert np.all(np.isfinite(np.asarray(g)))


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


def test_resample_padding_matches_unpadded_and_has_finite_grads():
  pts = jnp.array([[0.0, 0.0], [1.0, 0.3], [2.0, 1.5], [2.5, 3.0], [4.0, 4.0]])
  ref = splines.resample_path(pts, 30)
  # Padding by goal repeats at the end and junk in the middle, both masked.
  padded = jnp.concatenate([pts[:2], jnp.array([[9.0, 9.0]]), pts[2:], jnp.repeat(pts[-1:], 4, 0)])
  mask = jnp.array([1, 1, 0, 1, 1, 1, 0, 0, 0, 0], bool)
  out = splines.resample_path(padded, 30, mask)
  np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=1e-4)
  grad = jax.grad(lambda p: jnp.sum(splines.resample_path(p, 30, mask) ** 2))(padded)
  assert np.all(np.isfinite(np.asarray(grad)))
  np.testing.assert_array_equal(np.asarray(grad[~np.asarray(mask)]), 0.0)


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
