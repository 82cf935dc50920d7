"""Tests for the body-sphere collision term of L_adapt (losses, nearest, adaptation) on an arm."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnet_jax import robots
from mpnet_jax.core import adaptation, losses, models, nearest
from tests import planar_arm


def _cloud(rng, m=300):
  return rng.uniform(-3.5, 3.5, (m, 2))


def test_a_point_robot_body_term_is_the_seed_term_exactly():
  rng = np.random.default_rng(0)
  cloud = jnp.asarray(_cloud(rng), jnp.float32)
  path = jnp.asarray(rng.uniform(-3, 3, (40, 2)), jnp.float32)
  point = robots.point_robot(np.array([[-4.0, 4.0], [-4.0, 4.0]]))
  assert float(losses.body_collision_term(point, path, cloud)) == float(
    losses.collision_term(path, cloud)
  )


def test_arm_body_term_equals_float64_brute_force(x64):
  rng = np.random.default_rng(1)
  cloud = _cloud(rng)
  q = rng.uniform(-np.pi, np.pi, (25, 3))
  want = 0.0
  for x in q:
    for c in planar_arm.fk_reference(x):
      d = np.min(np.linalg.norm(cloud - c, axis=-1)) - planar_arm.RADIUS
      want += 1.0 / (1.0 + np.exp(d))
  arm = planar_arm.arm()
  got = losses.body_collision_term(arm, jnp.asarray(q), jnp.asarray(cloud))
  np.testing.assert_allclose(float(got), want, rtol=1e-12)
  got32 = jax.jit(lambda q, c: losses.body_collision_term(arm, q, c))(
    jnp.asarray(q, jnp.float32), jnp.asarray(cloud, jnp.float32)
  )
  np.testing.assert_allclose(float(got32), want, rtol=1e-5)


def test_arm_body_term_gradient_matches_finite_differences(x64):
  rng = np.random.default_rng(2)
  cloud = jnp.asarray(_cloud(rng, 80))
  q = jnp.asarray(rng.uniform(-np.pi, np.pi, (6, 3)))
  arm = planar_arm.arm()
  fn = lambda q: losses.body_collision_term(arm, q, cloud, temperature=0.3)
  grad = jax.grad(fn)(q)
  eps = 1e-6
  fd = np.zeros(q.shape)
  for idx in np.ndindex(*q.shape):
    e = np.zeros(q.shape)
    e[idx] = eps
    fd[idx] = (fn(q + e) - fn(q - e)) / (2 * eps)
  np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-9)


def test_grid_body_term_equals_brute_force_value_and_gradient(x64):
  rng = np.random.default_rng(3)
  cloud = _cloud(rng)
  grid = nearest.build_grid(cloud, lower=-4.5, upper=4.5, cells_per_axis=16)
  arm = planar_arm.arm()
  q = jnp.asarray(rng.uniform(-np.pi, np.pi, (2, 10, 3)))  # [P, N, n]
  c = jnp.asarray(cloud)

  def on_grid(q):
    centres, radii = robots.body_spheres(arm, q)
    return jnp.sum(nearest.grid_body_collision_term(centres, radii, c, grid))

  brute = lambda q: sum(losses.body_collision_term(arm, q[i], c) for i in range(2))
  np.testing.assert_allclose(on_grid(q), brute(q), rtol=1e-12)
  np.testing.assert_allclose(jax.grad(on_grid)(q), jax.grad(brute)(q), rtol=1e-10, atol=1e-12)


def test_adapt_loss_on_the_arm_runs_under_jit_and_grad_with_and_without_the_grid():
  rng = np.random.default_rng(4)
  arm = planar_arm.arm()
  cloud = _cloud(rng).astype(np.float32)
  pnet = models.PNet(out_dim=3, hidden=(16, 8), num_dropout_layers=0)
  enc = jnp.zeros(4)
  x = jnp.zeros(4 + 3 + 3)
  params = pnet.init(jax.random.PRNGKey(0), x)["params"]
  apply_fn = lambda p, x: pnet.apply({"params": p}, x)
  starts = jnp.asarray(rng.uniform(-1, 1, (3, 3)), jnp.float32)
  goals = jnp.asarray(rng.uniform(-1, 1, (3, 3)), jnp.float32)
  spec = adaptation.RolloutSpec(num_steps=4, num_points=12)
  task = adaptation.PathTask(enc, jnp.asarray(cloud), starts, goals)
  grid = nearest.build_grid(cloud, lower=-4.5, upper=4.5, cells_per_axis=16)
  loss = adaptation.make_adapt_loss(apply_fn, spec, rho=1.0, robot=arm)
  value, grad = jax.jit(jax.value_and_grad(loss))(params, task)
  value_g, grad_g = jax.jit(jax.value_and_grad(loss))(params, task._replace(grid=grid))
  np.testing.assert_allclose(value_g, value, rtol=1e-5)
  for a, b in zip(jax.tree_util.tree_leaves(grad), jax.tree_util.tree_leaves(grad_g), strict=True):
    np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-6)
  # Without the robot, a 3-joint configuration is not a point of the 2D cloud.
  with pytest.raises(ValueError):
    adaptation.make_adapt_loss(apply_fn, spec, rho=1.0)(params, task)
  with pytest.raises(ValueError, match=r"expected \[P, 3\]"):
    adaptation.adapt_pnet(
      params,
      task,
      starts[:, :2],
      goals[:, :2],
      steps=1,
      rho=1.0,
      apply_fn=apply_fn,
      spec=spec,
      robot=arm,
      inner_tx=adaptation.inner_optimizer(1e-3, 25.0),
    )


def test_body_collision_percentage_equals_float64_brute_force(x64):
  from mpnet_jax.core import metrics

  rng = np.random.default_rng(5)
  cloud = _cloud(rng, 12)  # Sparse, so that some states are clear.
  q = rng.uniform(-np.pi, np.pi, (40, 3))
  eps = 0.1
  want = np.mean(
    [
      any(
        np.min(np.linalg.norm(cloud - c, axis=-1)) <= eps + planar_arm.RADIUS
        for c in planar_arm.fk_reference(x)
      )
      for x in q
    ]
  )
  assert 0 < want < 1
  got = metrics.body_collision_percentage(planar_arm.arm(), jnp.asarray(q), jnp.asarray(cloud), eps)
  assert float(got) == pytest.approx(want, abs=1e-12)
  point = robots.point_robot(np.array([[-4.0, 4.0], [-4.0, 4.0]]))
  pts = jnp.asarray(rng.uniform(-3, 3, (50, 2)))
  assert float(metrics.body_collision_percentage(point, pts, jnp.asarray(cloud), 0.3)) == float(
    metrics.collision_percentage(pts, jnp.asarray(cloud), 0.3)
  )


def test_evaluate_paths_with_a_world_equals_the_box_check_and_the_arm_float64_check():
  from mpnet_jax import worlds
  from mpnet_jax.core import metrics

  rng = np.random.default_rng(6)
  # Point robot: the world's exact check is the boxes' one.
  centers, sizes = rng.uniform(-3, 3, (4, 2)), rng.uniform(0.5, 1.5, (4, 2))
  world = worlds.box_world(np.array([[-4.0, 4.0], [-4.0, 4.0]]), centers, sizes)
  pts = jnp.asarray(rng.uniform(-3.5, 3.5, (6, 5, 2)), jnp.float32)
  mask = jnp.asarray(np.arange(5) < rng.integers(2, 6, (6, 1)))
  cloud = jnp.asarray(_cloud(rng), jnp.float32)
  kw = dict(num_points_l2=16, num_points_collision=32)
  args = (pts, mask, jnp.ones(6, bool), pts, mask, cloud, 0.2)
  with_boxes = metrics.evaluate_paths(*args, centers, sizes, **kw)
  with_world = metrics.evaluate_paths(*args, world=world, **kw)
  np.testing.assert_array_equal(with_world.exact_collision, with_boxes.exact_collision)
  assert with_boxes.exact_collision.any() and not with_boxes.exact_collision.all()
  # The arm: the exact flag is the float64 segment check of its waypoints.
  arm = planar_arm.arm()
  q = jnp.asarray(rng.uniform(-3, 3, (4, 3, 3)), jnp.float32)
  qmask = jnp.ones((4, 3), bool)
  out = metrics.evaluate_paths(
    q,
    qmask,
    jnp.ones(4, bool),
    q,
    qmask,
    cloud,
    0.1,
    robot=arm,
    world=world,
    resolution=0.1,
    **kw,
  )
  want = [
    worlds.segments_collide_f64(
      arm, world, np.asarray(p[:-1]), np.asarray(p[1:]), resolution=0.1
    ).any()
    for p in q
  ]
  np.testing.assert_array_equal(out.exact_collision, want)
  assert out.collision_fraction.shape == (4,) and np.all(
    (out.collision_fraction >= 0) & (out.collision_fraction <= 1)
  )


def test_limit_violation_equals_float64_brute_force_and_its_gradient_finite_differences(x64):
  rng = np.random.default_rng(7)
  arm = planar_arm.arm()
  q = rng.uniform(-4.5, 4.5, (30, 3))  # Some joints beyond +-pi, some inside.
  want = sum(max(-np.pi - x, 0.0) + max(x - np.pi, 0.0) for state in q for x in state)
  assert want > 0 and np.any(np.abs(q) < np.pi)
  got = losses.limit_violation(arm, jnp.asarray(q))
  np.testing.assert_allclose(float(got), want, rtol=1e-12)
  got32 = jax.jit(lambda q: losses.limit_violation(arm, q))(jnp.asarray(q, jnp.float32))
  np.testing.assert_allclose(float(got32), want, rtol=1e-5)
  assert float(losses.limit_violation(arm, jnp.asarray(np.clip(q, -3.0, 3.0)))) == 0.0
  # Away from the kinks, the gradient is +-1 outside and 0 inside: finite differences.
  fn = lambda q: losses.limit_violation(arm, q)
  grad = np.asarray(jax.grad(fn)(jnp.asarray(q)))
  eps = 1e-6
  for idx in np.ndindex(*q.shape):
    e = np.zeros(q.shape)
    e[idx] = eps
    fd = (fn(jnp.asarray(q + e)) - fn(jnp.asarray(q - e))) / (2 * eps)
    np.testing.assert_allclose(grad[idx], fd, atol=1e-6)
  np.testing.assert_array_equal(grad, np.sign(q) * (np.abs(q) > np.pi))
  with pytest.raises(ValueError, match=r"expected \[N, 3\]"):
    losses.limit_violation(arm, jnp.zeros((4, 2)))


def test_adapt_loss_limit_term_adds_the_weighted_violation_of_the_resampled_path(x64):
  rng = np.random.default_rng(8)
  arm = planar_arm.arm()
  cloud = jnp.asarray(_cloud(rng))
  pnet = models.PNet(out_dim=3, hidden=(16, 8), num_dropout_layers=0)
  params = pnet.init(jax.random.PRNGKey(1), jnp.zeros(4 + 3 + 3))["params"]
  # A large output bias drives the rollouts past the +-pi limits.
  params["output"]["bias"] = jnp.full((3,), 4.5)
  apply_fn = lambda p, x: pnet.apply({"params": p}, x)
  starts = jnp.asarray(rng.uniform(2.0, 3.0, (3, 3)))
  goals = jnp.asarray(rng.uniform(-3.0, -2.0, (3, 3)))
  spec = adaptation.RolloutSpec(num_steps=4, num_points=12)
  task = adaptation.PathTask(jnp.zeros(4), cloud, starts, goals)
  base = adaptation.make_adapt_loss(apply_fn, spec, rho=1.0, robot=arm)
  with_limits = adaptation.make_adapt_loss(apply_fn, spec, rho=1.0, robot=arm, limit_weight=0.7)
  paths = adaptation.resample_rollouts(
    adaptation.rollout_batch(apply_fn, params, task, spec), spec.num_points, spec.order
  )
  violation = np.mean(
    [np.sum(np.maximum(-np.pi - p, 0) + np.maximum(p - np.pi, 0)) for p in np.asarray(paths)]
  )
  assert violation > 0
  np.testing.assert_allclose(
    float(with_limits(params, task)) - float(base(params, task)), 0.7 * violation, rtol=1e-10
  )
  # Adapting with the term lowers the violation; gradients flow through it under jit.
  out = jax.jit(
    lambda p: adaptation.adapt_pnet(
      p,
      task,
      starts,
      goals,
      steps=5,
      rho=1.0,
      apply_fn=apply_fn,
      spec=spec,
      robot=arm,
      limit_weight=10.0,
      inner_tx=adaptation.inner_optimizer(1e-2, 25.0),
    )
  )(params)
  assert float(out.losses[-1]) < float(out.losses[0])
  with pytest.raises(ValueError, match="needs the `robot`"):
    adaptation.make_adapt_loss(apply_fn, spec, rho=1.0, limit_weight=1.0)
  with pytest.raises(ValueError, match="limit_weight"):
    adaptation.make_adapt_loss(apply_fn, spec, rho=1.0, robot=arm, limit_weight=-1.0)


@pytest.mark.parametrize("length", [0.05, 0.3])
def test_body_term_length_scale_equals_float64_brute_force_on_and_off_the_grid(x64, length):
  # sigmoid(-clearance / length): the float64 sum over states and spheres, by brute force.
  rng = np.random.default_rng(5)
  cloud = _cloud(rng)
  q = rng.uniform(-np.pi, np.pi, (2, 12, 3))
  want = 0.0
  for x in q.reshape(-1, 3):
    for c in planar_arm.fk_reference(x):
      d = np.min(np.linalg.norm(cloud - c, axis=-1)) - planar_arm.RADIUS
      want += 1.0 / (1.0 + np.exp(d / length))
  arm, c = planar_arm.arm(), jnp.asarray(cloud)
  brute = lambda q: sum(losses.body_collision_term(arm, q[i], c, length=length) for i in range(2))
  np.testing.assert_allclose(float(brute(jnp.asarray(q))), want, rtol=1e-12)
  grid = nearest.build_grid(cloud, lower=-4.5, upper=4.5, cells_per_axis=16)

  def on_grid(q):
    centres, radii = robots.body_spheres(arm, q)
    return jnp.sum(nearest.grid_body_collision_term(centres, radii, c, grid, length=length))

  qj = jnp.asarray(q)
  np.testing.assert_allclose(float(on_grid(qj)), want, rtol=1e-12)
  np.testing.assert_allclose(jax.grad(on_grid)(qj), jax.grad(brute)(qj), rtol=1e-10, atol=1e-12)
  # Its gradient against central differences (the soft minimum keeps it smooth).
  soft = lambda q: losses.body_collision_term(arm, q, c, temperature=0.3, length=length)
  q0 = qj[0, :4]
  grad, eps, fd = jax.grad(soft)(q0), 1e-6, np.zeros(q0.shape)
  for idx in np.ndindex(*q0.shape):
    e = np.zeros(q0.shape)
    e[idx] = eps
    fd[idx] = (soft(q0 + e) - soft(q0 - e)) / (2 * eps)
  # (Central differences of a sum of about 70 sigmoids round to about 1e-9 at this eps.)
  np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=2e-8)
  # The default is the seed's term, exactly.
  assert float(losses.body_collision_term(arm, qj[0], c, length=1.0)) == float(
    losses.body_collision_term(arm, qj[0], c)
  )


def test_collision_length_is_refused_without_a_body_and_when_not_positive():
  pnet = models.PNet(out_dim=2, hidden=(8,), num_dropout_layers=0)
  apply_fn = lambda p, x: pnet.apply({"params": p}, x)
  spec = adaptation.RolloutSpec(num_steps=2, num_points=6)
  with pytest.raises(ValueError, match="collision_length"):
    adaptation.make_adapt_loss(apply_fn, spec, rho=1.0, collision_length=0.1)
  point = robots.point_robot(np.array([[-4.0, 4.0], [-4.0, 4.0]]))
  with pytest.raises(ValueError, match="collision_length"):
    adaptation.make_adapt_loss(apply_fn, spec, rho=1.0, robot=point, collision_length=0.1)
  for bad in (0.0, -1.0, float("nan")):
    with pytest.raises(ValueError, match="collision_length"):
      adaptation.make_adapt_loss(
        apply_fn, spec, rho=1.0, robot=planar_arm.arm(), collision_length=bad
      )
