"""Tests for mpnet_jax.core.splines against SciPy and geometric invariants."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.extend.core import jaxprs_in_params
from jax.test_util import check_grads
from scipy.interpolate import RBFInterpolator

from experiments import benchmark_resample
from mpnet_jax.core import splines
from tests.jax_checks import assert_transforms_agree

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
    # The points of the independent float64 rebuild, to float32 rounding (~2e-7 L).
    length = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
    ref = _numpy_resample(pts.astype(np.float32), None, 100)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-5 * length, err_msg=str(trial))
  # A staircase with sharp corners: chords fall below arcs at the bends, but the
  # spread stays within 1% at a practical resolution.
  stairs = np.array([[0.0, 0], [1, 0], [1, 1], [2, 1], [2, 2]])
  out = np.asarray(splines.resample_path(stairs, 100))
  gaps = np.linalg.norm(np.diff(out, axis=0), axis=1)
  assert np.std(gaps) / np.mean(gaps) < 0.01
  np.testing.assert_allclose(out, _numpy_resample(stairs, None, 100), rtol=0, atol=1e-5 * 4)
  # It is the spline through the corners, not the polyline: it swings off the stairs.
  a, b = stairs[:-1], stairs[1:]
  s = np.clip(np.einsum("qsd,sd->qs", out[:, None] - a, b - a) / np.sum((b - a) ** 2, -1), 0, 1)
  off = np.linalg.norm(out[:, None] - (a + s[..., None] * (b - a)), axis=-1).min(axis=1)
  assert off.max() > 0.02, off.max()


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
  check_grads(loss, (pts,), order=1, modes=("rev",), atol=1e-5, rtol=1e-5, eps=1e-6)


def test_resample_gradient_matches_finite_differences(x64):
  pts = jnp.array([[0.0, 0.0], [1.0, 0.3], [2.0, 1.5], [4.0, 4.0]])
  w = jnp.asarray(np.random.default_rng(0).normal(size=(12, 2)))
  f = lambda p: jnp.sum(w * splines.resample_path(p, 12))
  check_grads(f, (pts,), order=1, modes=("rev",), atol=1e-4, rtol=1e-4, eps=1e-5)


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


def _numpy_resample(points, mask, num_points, order=2, oversample=8, merge_fraction=0.25):
  """`resample_path` rebuilt from its docstring in float64 NumPy, with SciPy's spline.

  Independent of the library: the merging is `_merge_reference`, the knots the
  normalised cumulative chords through the kept waypoints (with the documented
  1e-4 L floor), and the curve SciPy's polyharmonic `RBFInterpolator` (kernel
  of the order, plus a linear polynomial). Its arc length is measured on
  `oversample * num_points` uniform parameters and inverted piecewise linearly.
  """
  points = np.asarray(points, np.float64)
  mask = np.ones(len(points), bool) if mask is None else np.asarray(mask, bool)
  real = points[mask]
  length = np.linalg.norm(np.diff(real, axis=0), axis=1).sum()
  kept = points[_merge_reference(points, mask, merge_fraction * length / num_points)]
  chords = np.linalg.norm(np.diff(kept, axis=0), axis=1)
  floor = 1e-4 * chords.sum() + 1e-8
  t = np.concatenate([[0.0], np.cumsum(np.maximum(chords, floor))])
  curve = RBFInterpolator((t / t[-1])[:, None], kept, kernel=KERNELS[order], degree=1)
  dense_t = np.linspace(0.0, 1.0, oversample * num_points)
  chords = np.linalg.norm(np.diff(curve(dense_t[:, None]), axis=0), axis=1)
  arc = np.concatenate([[0.0], np.cumsum(chords)])
  out = curve(np.interp(np.linspace(0.0, 1.0, num_points) * arc[-1], arc, dense_t)[:, None])
  out[0], out[-1] = real[0], real[-1]
  return out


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
  check_grads(f, (pts,), order=1, modes=("rev",), atol=1e-4, rtol=1e-4, eps=1e-6)
  kept = np.asarray(splines.spline_knots(pts, jnp.ones(len(pts), bool), 24, 0.25)[1])
  assert not kept.all()
  np.testing.assert_array_equal(np.asarray(jax.grad(f)(pts))[~kept], 0.0)


# `chex.assert_numerical_grads` replaces `jax.lax.stop_gradient` by `ones_like` while it runs:
# `merge_close_waypoints` then sees every waypoint at one spot, merges all interior waypoints,
# and `jit` caches that trace. The gradient checks of `resample_path` use
# `jax.test_util.check_grads` instead.


def _seed_resample(points, mask, num_points, order=2, oversample=8):
  """The seed's `resample_path` (`jnp.linalg.solve`, the d-dim evaluator checked vs SciPy)."""
  return benchmark_resample.seed_resample_path(
    points, mask, num_points, order=order, oversample=oversample
  )


def _rollout_like(rng, num_waypoints=24, dim=2, shrink=1.0):
  """A noisy walk towards the goal (stalling if `shrink < 1`), padded after it arrives."""
  start, goal = rng.uniform(-20, 20, dim), rng.uniform(-20, 20, dim)
  pts, mask = np.zeros((num_waypoints, dim)), np.ones(num_waypoints, bool)
  x, step, reached = start.copy(), 2.0, None
  pts[0], pts[-1] = start, goal
  for k in range(1, num_waypoints - 1):
    dist = np.linalg.norm(goal - x)
    if reached is None and dist < 2.0:
      reached = k
    x = x + step * min(1.0, dist) * ((goal - x) / dist + 0.5 * rng.normal(size=dim))
    step *= shrink
    pts[k] = x
  if reached is not None:
    mask[reached + 1 : -1] = False
  return pts, mask


def _smooth_path(rng, num_waypoints=24, dim=2):
  """Waypoints at uneven parameters along a random smooth curve (a few Fourier modes)."""
  s = np.sort(np.concatenate([[0.0, 1.0], rng.uniform(0, 1, num_waypoints - 2)]))
  freqs = np.arange(1, 4)
  coef = rng.normal(size=(len(freqs), 2, dim)) / freqs[:, None, None]
  angle = 2 * np.pi * s[:, None] * freqs
  return 10 * s[:, None] + 3 * (np.sin(angle) @ coef[:, 0] + np.cos(angle) @ coef[:, 1]), np.ones(
    num_waypoints, bool
  )


def _test_paths(seed=0):
  """`[4, 24, 2]` paths and masks: a smooth curve, a rollout, and two stalled (padded) rollouts."""
  rng = np.random.default_rng(seed)
  paths = [_smooth_path(rng), _rollout_like(rng), _rollout_like(rng, shrink=0.7)]
  paths.append(_rollout_like(rng, shrink=0.5))
  pts, masks = (np.stack(x) for x in zip(*paths, strict=True))
  assert (~masks).any() and (np.diff(pts, axis=1) == 0).sum() == 0
  return pts, masks


def _path_lengths(pts, masks):
  return np.sum(np.linalg.norm(np.diff(pts, axis=1), axis=-1) * masks[:, 1:], axis=1)


def _jaxpr_primitives(jaxpr, counts=None):
  counts = {} if counts is None else counts
  for eqn in jaxpr.eqns:
    counts[eqn.primitive.name] = counts.get(eqn.primitive.name, 0) + 1
    for sub in jaxprs_in_params(eqn.params):
      _jaxpr_primitives(sub, counts)
  return counts


@pytest.mark.parametrize("order", [1, 2, 3])
def test_resample_matches_the_seed_implementation_to_rounding_in_f64(x64, order):
  pts, masks = _test_paths()
  pts, masks = jnp.asarray(pts), jnp.asarray(masks)
  scale = float(_path_lengths(np.asarray(pts), np.asarray(masks)).max())
  rng = np.random.default_rng(order)
  c = jnp.asarray(rng.normal(size=(4, 40, 2)))
  direction = jnp.asarray(rng.normal(size=pts.shape))

  def derivatives(resample):
    loss = lambda p: jnp.sum(c * jax.vmap(resample)(p, masks))
    grad = jax.grad(loss)
    out = [jax.vmap(resample)(pts, masks), grad(pts)]
    if order == 2:  # The library's order: second order, forward over reverse and reverse
      # over reverse (as MAML's meta-gradient). `_kernel_derivatives` covers the others' kernels.
      out.append(jax.jvp(grad, (pts,), (direction,))[1])
      out.append(jax.grad(lambda p: jnp.sum(grad(p) * direction))(pts))
    return out

  new = jax.jit(lambda: derivatives(lambda p, m: splines.resample_path(p, 40, m, order)))()
  ref = jax.jit(lambda: derivatives(lambda p, m: _seed_resample(p, m, 40, order)))()
  np.testing.assert_allclose(np.asarray(new[0]), np.asarray(ref[0]), rtol=0, atol=1e-10 * scale)
  # The values, and directional derivatives by central differences, against the
  # independent NumPy/SciPy rebuild (the seed shares `spline_knots` and `_solve`).
  pts64, masks64, c64, d64 = (np.asarray(x, np.float64) for x in (pts, masks, c, direction))
  masks64 = masks64.astype(bool)
  objective = lambda p: sum(
    np.sum(c64[i] * _numpy_resample(p[i], masks64[i], 40, order)) for i in range(len(p))
  )
  independent = np.stack(
    [_numpy_resample(p, m, 40, order) for p, m in zip(pts64, masks64, strict=True)]
  )
  np.testing.assert_allclose(np.asarray(new[0]), independent, rtol=0, atol=1e-10 * scale)
  eps = 1e-6
  slope = np.sum(np.asarray(new[1]) * d64)
  fd = (objective(pts64 + eps * d64) - objective(pts64 - eps * d64)) / (2 * eps)
  np.testing.assert_allclose(slope, fd, rtol=1e-6)
  if order == 2:  # The curvature along `direction`, d' H d, by second differences. The
    # path has kinks (arc-length inversion, merging) within ~1e-3 of it: a small step.
    eps = 3e-5
    f_plus, f_0, f_minus = (objective(pts64 + k * eps * d64) for k in (1, 0, -1))
    curvature = np.sum(np.asarray(new[2]) * d64)
    np.testing.assert_allclose(curvature, (f_plus - 2 * f_0 + f_minus) / eps**2, rtol=1e-3)
  for got, want in zip(new[1:], ref[1:], strict=True):
    got, want = np.asarray(got), np.asarray(want)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-8 * np.abs(want).max())
  if order == 2:  # The reverse-over-reverse product is the Hessian-vector product, too.
    np.testing.assert_allclose(new[3], new[2], rtol=0, atol=1e-8 * np.abs(new[2]).max())


def test_resample_second_derivatives_match_finite_differences(x64):
  pts, masks = _test_paths(1)
  p, m = jnp.asarray(pts[3]), jnp.asarray(masks[3])
  kept = np.asarray(splines.spline_knots(p, m, 32, splines.DEFAULT_MERGE_FRACTION)[1])
  assert kept.sum() < m.sum()  # Merging is active.
  rng = np.random.default_rng(5)
  c, direction = jnp.asarray(rng.normal(size=(32, 2))), jnp.asarray(rng.normal(size=p.shape))
  grad = jax.jit(jax.grad(lambda q, m: jnp.sum(c * splines.resample_path(q, 32, m))))
  hvp = jax.jit(lambda q, m: jax.jvp(lambda x: grad(x, m), (q,), (direction,))[1])(p, m)
  eps = 1e-6
  fd = (grad(p + eps * direction, m) - grad(p - eps * direction, m)) / (2 * eps)
  np.testing.assert_allclose(np.asarray(hvp), np.asarray(fd), rtol=0, atol=1e-6 * np.abs(fd).max())
  assert np.abs(np.asarray(hvp)[~kept]).max() == 0.0


def test_resample_factors_its_system_once_for_every_derivative():
  pts = jnp.asarray(_test_paths()[0][0], jnp.float32)
  f = lambda p: jnp.sum(jnp.sin(splines.resample_path(p, 16)))
  grad = jax.grad(f)
  for fn in (f, grad, jax.grad(lambda p: jnp.sum(grad(p) ** 2)), jax.hessian(f)):
    counts = _jaxpr_primitives(jax.make_jaxpr(fn)(pts).jaxpr)
    assert counts.get("lu") == 1, counts
  # The derivatives solve with the forward pass's factors (`custom_linear_solve`).
  assert _jaxpr_primitives(jax.make_jaxpr(jax.hessian(f))(pts).jaxpr)["custom_linear_solve"] > 1


def test_resample_f32_accuracy_is_the_seeds():
  pts, masks = _test_paths(2)
  lengths = _path_lengths(pts, masks)
  run = lambda fn, dtype: np.asarray(
    jax.jit(jax.vmap(fn))(jnp.asarray(pts, dtype), jnp.asarray(masks)), np.float64
  )
  with jax.enable_x64(True):
    exact = run(lambda p, m: _seed_resample(p, m, 64), jnp.float64)
  new = run(lambda p, m: splines.resample_path(p, 64, m), jnp.float32)
  seed = run(lambda p, m: _seed_resample(p, m, 64), jnp.float32)
  error = lambda out: np.max(np.linalg.norm(out - exact, axis=-1), axis=1) / lengths
  assert np.all(error(new) <= 2 * error(seed) + 1e-6), (error(new), error(seed))
  assert np.max(np.linalg.norm(new - seed, axis=-1) / lengths[:, None]) < 2e-5
  gaps = lambda out: np.linalg.norm(np.diff(out, axis=1), axis=-1)
  spread = lambda out: np.max(np.abs(gaps(out) / gaps(out).mean(1, keepdims=True) - 1), axis=1)
  np.testing.assert_allclose(spread(new), spread(seed), atol=1e-4)
  # Against float64: as close as the seed's float32. (Under the suite's
  # --xla_backend_optimization_level=0 an AMD EPYC core rounds both float32 programs
  # 3e-4 away on one path, where the default level gives 5e-6; earlier sessions'
  # machines passed an absolute 2e-4.)
  off = lambda out: np.abs(spread(out) - spread(exact))
  assert np.all(off(new) <= off(seed) + 1e-4) and np.all(off(new) < 1e-3), (off(new), off(seed))


@pytest.mark.parametrize("num_dense", [100, 600])
def test_chunked_forward_chords_equal_the_unchunked(x64, num_dense):
  rng = np.random.default_rng(num_dense)
  knots = jnp.asarray(np.sort(np.concatenate([[0.0, 1.0], rng.uniform(0, 1, 10)])))
  w, v = jnp.asarray(rng.normal(size=(12, 2))), jnp.asarray(rng.normal(size=(2, 2)))
  chunked = splines._dense_chords(knots, w, v, 2, num_dense)
  whole = splines._spline_chords(knots, w, v, 2, num_dense)
  chex.assert_shape(chunked, (num_dense - 1,))
  np.testing.assert_allclose(np.asarray(chunked), np.asarray(whole), rtol=0, atol=1e-14)
  tangent = jax.jvp(lambda k: splines._dense_chords(k, w, v, 2, num_dense), (knots,), (knots,))
  want = jax.jvp(lambda k: splines._spline_chords(k, w, v, 2, num_dense), (knots,), (knots,))
  np.testing.assert_allclose(np.asarray(tangent[1]), np.asarray(want[1]), rtol=0, atol=1e-13)


@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_kernel_derivatives_are_those_of_phi(x64, order):
  r = jnp.array([-2.5, -0.3, -1e-4, 0.0, 1e-11, 1e-4, 0.7, 3.0])
  phi = lambda x: splines._phi(x**2, order)
  value, slope, curvature = splines._kernel_derivatives(r, order, 3)
  np.testing.assert_allclose(np.asarray(value), np.asarray(phi(r)), rtol=1e-15)
  np.testing.assert_allclose(np.asarray(slope), np.asarray(jax.vmap(jax.grad(phi))(r)), rtol=1e-12)
  hess = jax.vmap(jax.grad(jax.grad(phi)))(r)
  np.testing.assert_allclose(np.asarray(curvature), np.asarray(hess), rtol=1e-12, atol=1e-12)
  # The custom derivatives of `_kernel_1d` and `_rbf_1d` agree with autodiff of `_phi`.
  got = jax.jvp(lambda x: splines._kernel_1d(x, order), (r,), (jnp.ones_like(r),))[1]
  np.testing.assert_allclose(np.asarray(got[0]), np.asarray(slope), rtol=1e-15)
  np.testing.assert_allclose(np.asarray(got[1]), np.asarray(curvature), rtol=1e-15)
