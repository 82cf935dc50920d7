"""Tests for mpnet_jax.core.losses against brute-force NumPy and hand values."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnet_jax.core import losses, splines


def _brute_nearest(points, cloud):
  return np.array([min(np.linalg.norm(p - o) for o in cloud) for p in points])


def test_path_length_hand_values_and_mask():
  pts = jnp.array([[0.0, 0.0], [3.0, 4.0], [3.0, 4.0], [9.0, 9.0], [3.0, 10.0]])
  np.testing.assert_allclose(
    float(losses.path_length(pts)), 5 + 0 + np.sqrt(61) + np.sqrt(37), rtol=1e-6
  )
  # Masking the junk point (9, 9): the polyline is (0,0)->(3,4)->(3,4)->(3,10).
  mask = jnp.array([1, 1, 1, 0, 1], bool)
  np.testing.assert_allclose(float(losses.path_length(pts, mask)), 11.0, rtol=1e-6)
  # A leading padded point is ignored too.
  mask = jnp.array([0, 1, 1, 0, 1], bool)
  np.testing.assert_allclose(float(losses.path_length(pts, mask)), 6.0, rtol=1e-6)


def test_path_length_gradient_with_duplicates_is_analytic():
  # dL/dp_i = u_{i-1} - u_i with u_i the unit vector of segment i; a zero-length
  # segment (the duplicate point) contributes 0 instead of NaN.
  pts = jnp.array([[0.0, 0.0], [1.0, 1.0], [1.0, 1.0], [2.0, 1.0]])
  g = jax.grad(losses.path_length)(pts)
  r = 1 / np.sqrt(2)
  np.testing.assert_allclose(np.asarray(g), [[-r, -r], [r, r], [-1, 0], [1, 0]], rtol=1e-6)


def test_collision_term_matches_brute_force():
  rng = np.random.default_rng(0)
  pts, cloud = rng.uniform(-5, 5, (37, 3)), rng.uniform(-5, 5, (211, 3))
  ref = np.sum(1.0 / (1.0 + np.exp(_brute_nearest(pts, cloud))))
  np.testing.assert_allclose(float(losses.collision_term(pts, cloud)), ref, rtol=1e-5)
  np.testing.assert_allclose(
    np.asarray(losses.nearest_distance(pts, cloud)),
    _brute_nearest(pts, cloud),
    rtol=1e-4,
    atol=1e-4,
  )


def test_collision_term_float32_gradient_matches_float64_brute_force():
  # Simple2D coordinates reach 20 and points pass within ~0.05 of the cloud:
  # the regime where the matmul form |x|^2 + |o|^2 - 2 x.o cancels in float32.
  rng = np.random.default_rng(4)
  cloud = rng.uniform(-20, 20, (500, 2))
  pts = cloud[:40] + rng.normal(scale=0.05, size=(40, 2))

  def brute(p):  # float64 NumPy: sum_n sigmoid(-d_n) and its gradient.
    diff = p[:, None, :] - cloud[None, :, :]
    dist = np.linalg.norm(diff, axis=-1)
    k = np.argmin(dist, axis=-1)
    d = dist[np.arange(len(p)), k]
    s = 1.0 / (1.0 + np.exp(d))
    unit = diff[np.arange(len(p)), k] / d[:, None]
    return s.sum(), (-s * (1.0 - s))[:, None] * unit

  value, grad = jax.value_and_grad(losses.collision_term)(
    jnp.asarray(pts, jnp.float32), jnp.asarray(cloud, jnp.float32)
  )
  ref_value, ref_grad = brute(pts.astype(np.float32).astype(np.float64))
  np.testing.assert_allclose(float(value), ref_value, rtol=1e-5)
  np.testing.assert_allclose(np.asarray(grad), ref_grad, rtol=1e-3, atol=1e-5)


def test_collision_term_cloud_mask_ignores_padding():
  rng = np.random.default_rng(1)
  pts, cloud = rng.uniform(-5, 5, (10, 2)), rng.uniform(-5, 5, (50, 2))
  padded = np.concatenate([cloud, np.zeros((20, 2))])
  mask = np.arange(70) < 50
  np.testing.assert_allclose(
    float(losses.collision_term(pts, padded, mask)),
    float(losses.collision_term(pts, cloud)),
    rtol=1e-6,
  )


def test_all_padded_cloud_is_infinitely_far():
  pts, cloud = jnp.zeros((3, 2)), jnp.zeros((4, 2))  # Padding at the points.
  mask = jnp.zeros(4, bool)
  assert np.all(np.isinf(np.asarray(losses.nearest_distance(pts, cloud, mask))))
  assert float(losses.collision_term(pts, cloud, mask)) == 0.0
  g = jax.grad(lambda p: losses.collision_term(p, cloud, mask))(pts)
  np.testing.assert_array_equal(np.asarray(g), 0.0)


def test_collision_term_gradient_safe_at_zero_distance():
  cloud = jnp.array([[0.0, 0.0], [1.0, 1.0]])
  pts = jnp.array([[0.0, 0.0], [0.5, 0.2]])
  g = np.asarray(jax.grad(lambda p: losses.collision_term(p, cloud))(pts))
  # On a cloud point the direction is undefined: the gradient is 0, not NaN.
  np.testing.assert_array_equal(g[0], [0.0, 0.0])
  # Elsewhere it is d/dp sigmoid(-|p - o|) = -s (1 - s) (p - o) / |p - o|, o the nearest point.
  d = np.hypot(0.5, 0.2)
  sig = 1 / (1 + np.exp(d))
  np.testing.assert_allclose(g[1], -sig * (1 - sig) * np.array([0.5, 0.2]) / d, rtol=1e-5)


def _soft_min_reference(points, cloud, temperature, cloud_mask=None):
  """float64 NumPy: `-T log sum_m exp(-d_nm / T)` over the real cloud points, by brute force."""
  points, cloud = np.asarray(points, np.float64), np.asarray(cloud, np.float64)
  if cloud_mask is not None:
    cloud = cloud[np.asarray(cloud_mask, bool)]
  d = np.sqrt(((points[:, None, :] - cloud[None, :, :]) ** 2).sum(-1))  # [N, M]
  low = d.min(axis=1, keepdims=True)  # Shifted for a stable log-sum-exp.
  return low[:, 0] - temperature * np.log(np.exp(-(d - low) / temperature).sum(axis=1))


def test_soft_min_approaches_hard_min_and_matches_finite_differences(x64):
  rng = np.random.default_rng(2)
  pts, cloud = jnp.asarray(rng.uniform(-2, 2, (5, 2))), jnp.asarray(rng.uniform(-2, 2, (30, 2)))
  sigmoid_sum = lambda d: np.sum(1.0 / (1.0 + np.exp(d)))
  # The soft minimum and its collision term against the brute-force formula.
  for temperature in (1e-3, 0.3, 2.0):
    ref = _soft_min_reference(pts, cloud, temperature)
    got = losses.nearest_distance(pts, cloud, temperature=temperature)
    np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-12, atol=1e-12)
    soft = losses.collision_term(pts, cloud, temperature=temperature)
    np.testing.assert_allclose(float(soft), sigmoid_sum(ref), rtol=1e-12)
  # Padded cloud points take no part in the soft minimum.
  padded = jnp.concatenate([cloud, jnp.zeros((6, 2))])
  mask = np.arange(36) < 30
  np.testing.assert_allclose(
    np.asarray(losses.nearest_distance(pts, padded, mask, temperature=0.3)),
    _soft_min_reference(pts, padded, 0.3, mask),
    rtol=1e-12,
    atol=1e-12,
  )
  # The soft minimum is below the hard one by at most T log M, and tends to it.
  hard_d = np.asarray(losses.nearest_distance(pts, cloud))
  np.testing.assert_allclose(hard_d, _brute_nearest(np.asarray(pts), np.asarray(cloud)), rtol=1e-12)
  soft_d = _soft_min_reference(pts, cloud, 0.3)
  assert np.all(soft_d <= hard_d) and np.all(soft_d >= hard_d - 0.3 * np.log(30))
  hard = losses.collision_term(pts, cloud)
  np.testing.assert_allclose(float(hard), sigmoid_sum(hard_d), rtol=1e-12)
  soft = losses.collision_term(pts, cloud, temperature=1e-3)
  np.testing.assert_allclose(float(soft), float(hard), atol=1e-2)
  f = lambda p: losses.collision_term(p, cloud, temperature=0.3)
  chex.assert_numerical_grads(f, (pts,), order=1, atol=1e-5, rtol=1e-5)


def test_unsupervised_loss_is_length_plus_rho_collision():
  pts = jnp.array([[0.0, 0.0], [1.0, 0.2], [2.0, 1.0], [3.0, 3.0]])
  cloud = jnp.asarray(np.random.default_rng(3).uniform(0, 3, (40, 2)))
  res = splines.resample_path(pts, 32)
  expected = losses.path_length(res) + 2.0 * losses.collision_term(res, cloud)
  got = losses.unsupervised_loss(pts, None, cloud, rho=2.0, num_points=32)
  np.testing.assert_allclose(float(got), float(expected), rtol=1e-6)


def test_unsupervised_loss_gradient_matches_finite_differences(x64):
  pts = jnp.array([[0.0, 0.0], [1.0, 0.2], [2.0, 1.0], [3.0, 3.0]], jnp.float64)
  cloud = jnp.asarray(np.random.default_rng(3).uniform(0, 3, (40, 2)))
  f = lambda p: losses.unsupervised_loss(p, None, cloud, rho=1.0, num_points=32)
  chex.assert_numerical_grads(f, (pts,), order=1, atol=1e-5, rtol=1e-5)


def test_supervised_l2_hand_value():
  pred = jnp.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])
  target = jnp.array([[0.0, 0.0], [1.0, 2.0], [5.0, 6.0]])
  np.testing.assert_allclose(float(losses.supervised_l2(pred, target)), 0 + 1 + 5, rtol=1e-6)
  with pytest.raises(ValueError, match="resample"):
    losses.supervised_l2(pred, target[:2])


def test_pnet_mse_with_weights():
  pred = jnp.array([[0.0, 0.0], [1.0, 1.0], [9.0, 9.0]])
  target = jnp.array([[1.0, 1.0], [1.0, 3.0], [0.0, 0.0]])
  np.testing.assert_allclose(float(losses.pnet_mse(pred, target)), (1 + 2 + 81) / 3, rtol=1e-6)
  w = jnp.array([1.0, 1.0, 0.0])
  np.testing.assert_allclose(float(losses.pnet_mse(pred, target, w)), 1.5, rtol=1e-6)


def test_enet_loss_hand_value():
  rec, target = jnp.ones((2, 4)), jnp.zeros((2, 4))
  kernel = jnp.full((3, 2), 2.0)
  np.testing.assert_allclose(
    float(losses.enet_loss(rec, target, kernel)), 1.0 + 1e-3 * 24, rtol=1e-6
  )


@pytest.mark.parametrize(
  "call, match",
  [
    (lambda: losses.collision_term(np.zeros((3, 3)), np.zeros((5, 2))), "dimension"),
    (lambda: losses.collision_term(np.zeros((3, 2)), np.zeros((0, 2))), "cloud"),
    (lambda: losses.collision_term(np.full((3, 2), np.inf), np.zeros((5, 2))), "points"),
    (lambda: losses.path_length(np.zeros((3, 2)), np.ones(2, bool)), "mask"),
  ],
)
def test_bad_input(call, match):
  with pytest.raises(ValueError, match=match):
    call()


def test_safe_norm_is_zero_at_zero_and_keeps_nan():
  from mpnet_jax.core._numerics import safe_norm

  x = jnp.array([[0.0, 0.0], [3.0, 4.0], [jnp.nan, 1.0]])
  np.testing.assert_array_equal(np.asarray(safe_norm(x))[:2], [0.0, 5.0])
  assert np.isnan(float(safe_norm(x)[2]))
  g = jax.grad(lambda x: jnp.sum(safe_norm(x)))(x)
  np.testing.assert_allclose(np.asarray(g)[:2], [[0.0, 0.0], [0.6, 0.8]], rtol=1e-6)
  assert np.all(np.isnan(np.asarray(g)[2]))
  # At the boundary a NaN waypoint is refused; inside traced code (where the
  # check cannot see values) it reaches the loss value instead of vanishing
  # into a zero.
  pts = jnp.array([[0.0, 0.0], [1.0, jnp.nan], [2.0, 2.0]])
  with pytest.raises(ValueError, match="`points` must be finite"):
    losses.path_length(pts)
  assert np.isnan(float(jax.jit(losses.path_length)(pts)))


def test_pnet_mixture_nll_matches_a_float64_reference_and_reduces_to_mse():
  # The mixture's negative log-likelihood (without its constant) against NumPy in float64;
  # one component is the squared error over 2 sigma^2; its gradient matches finite
  # differences.
  rng = np.random.default_rng(0)
  b, k, d, sigma = 6, 3, 4, 0.4
  out = rng.normal(size=(b, k * (d + 1)))
  target = rng.normal(size=(b, d))
  means, logits = out[:, : k * d].reshape(b, k, d), out[:, k * d :]
  log_w = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
  terms = log_w - ((means - target[:, None]) ** 2).sum(-1) / (2 * sigma**2)
  want = -np.mean(np.log(np.exp(terms).sum(-1)))
  got = losses.pnet_mixture_nll(jnp.asarray(out, jnp.float32), target, components=k, sigma=sigma)
  chex.assert_shape(got, ())
  np.testing.assert_allclose(float(got), want, rtol=1e-5)
  one = rng.normal(size=(b, d + 1))
  np.testing.assert_allclose(
    float(losses.pnet_mixture_nll(one, target, components=1, sigma=sigma)),
    float(losses.pnet_mse(one[:, :d], target)) * d / (2 * sigma**2),
    rtol=1e-5,
  )
  with jax.enable_x64(True):
    x = jnp.asarray(out, jnp.float64)
    f = lambda o: losses.pnet_mixture_nll(o, jnp.asarray(target), components=k, sigma=sigma)
    grad = np.asarray(jax.grad(f)(x))
    v = jnp.asarray(rng.normal(size=x.shape))  # A random direction.
    eps = 1e-6
    fd = (f(x + eps * v) - f(x - eps * v)) / (2 * eps)
    np.testing.assert_allclose(np.sum(grad * np.asarray(v)), float(fd), rtol=1e-6)
  with pytest.raises(ValueError, match="sigma"):
    losses.pnet_mixture_nll(out, target, components=k, sigma=0.0)
  with pytest.raises(ValueError, match="20 outputs"):
    losses.pnet_mixture_nll(out, target, components=4, sigma=sigma)  # 15 wide, not 4 * 5.
