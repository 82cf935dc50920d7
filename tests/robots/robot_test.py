"""Tests for mpnet_jax.robots: the Robot record, point robots, body spheres and their errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnet_jax import robots


def test_point_robot_is_one_zero_sphere_at_q():
  bounds = np.array([[-20.0, 20.0], [-10.0, 5.0], [0.0, 1.0]])
  robot = robots.point_robot(bounds)
  assert (robot.dof, robot.num_spheres, robot.workspace_dim) == (3, 1, 3)
  assert robot.is_point
  np.testing.assert_array_equal(robot.lower, bounds[:, 0])
  np.testing.assert_array_equal(robot.upper, bounds[:, 1])
  assert robot.self_pairs == () and robot.pairs.shape == (0, 2)
  q = np.array([[1.0, -2.0, 0.5], [3.0, 4.0, 0.25]])
  centres, radii = robots.body_spheres(robot, q)
  assert isinstance(centres, np.ndarray) and centres.dtype == np.float64
  np.testing.assert_array_equal(centres, q[:, None, :])
  np.testing.assert_array_equal(radii, [0.0])
  jc, jr = jax.jit(lambda q: robots.body_spheres(robot, q))(jnp.asarray(q, jnp.float32))
  assert jc.shape == (2, 1, 3) and jc.dtype == jnp.float32
  np.testing.assert_array_equal(jc, q[:, None, :].astype(np.float32))


def test_robot_is_a_pytree_that_jit_and_vmap_accept():
  robot = robots.point_robot(np.array([[-1.0, 1.0], [-1.0, 1.0]]))
  leaves = jax.tree_util.tree_leaves(robot)
  assert len(leaves) == 3  # lower, upper, radii; fk, self_pairs, name and span are static.
  inside = jax.jit(jax.vmap(lambda q: robots.within_limits(robot, q)))
  got = inside(jnp.array([[0.0, 0.0], [1.0, -1.0], [1.5, 0.0], [jnp.nan, 0.0]]))
  np.testing.assert_array_equal(got, [True, True, False, False])


def test_make_robot_refuses_bad_fields_naming_them():
  fk = robots.point_fk
  with pytest.raises(ValueError, match="must both have shape"):
    robots.make_robot(np.zeros(2), np.ones(3), fk, np.zeros(1))
  with pytest.raises(ValueError, match="joint 1: `upper`"):
    robots.make_robot(np.zeros(2), np.array([1.0, 0.0]), fk, np.zeros(1))
  with pytest.raises(ValueError, match="finite"):
    robots.make_robot(np.array([0.0, -np.inf]), np.ones(2), fk, np.zeros(1))
  with pytest.raises(ValueError, match="`radii` must be finite and >= 0"):
    robots.make_robot(np.zeros(2), np.ones(2), fk, np.array([-0.1]))
  with pytest.raises(ValueError, match=r"returned shape \(1, 2\); expected \[B, W\] = \[2"):
    robots.make_robot(np.zeros(2), np.ones(2), fk, np.zeros(2))
  with pytest.raises(ValueError, match="`self_pairs` must index"):
    robots.make_robot(np.zeros(2), np.ones(2), fk, np.zeros(1), [[0, 1]])
  with pytest.raises(ValueError, match="`point_fk` is a point"):
    robots.make_robot(np.zeros(2), np.ones(2), fk, np.ones(1))
  with pytest.raises(ValueError, match="must broadcast over leading axes"):
    robots.make_robot(np.zeros(2), np.ones(2), lambda q: np.stack([q[0], q[1]])[None], np.zeros(1))
  with pytest.raises(ValueError, match=r"W = 2 or 3"):
    robots.point_robot(np.zeros((4, 2)))
  robot = robots.point_robot(np.array([[-1.0, 1.0], [-1.0, 1.0]]))
  with pytest.raises(ValueError, match=r"expected \[\.\.\., 2\]"):
    robots.body_spheres(robot, np.zeros(3))


def test_a_robot_passed_to_jit_as_an_argument_checks_like_a_closed_over_one():
  from mpnet_jax import worlds
  from tests import planar_arm

  arm = planar_arm.arm()
  assert arm.pairs.shape == (16, 2) and arm.span == pytest.approx(2 * np.pi)
  world = worlds.box_world(np.array([[-4.0, 4.0], [-4.0, 4.0]]), [[0.0, 2.5]], [[2.0, 0.6]])
  q = jnp.asarray(np.random.default_rng(0).uniform(-3, 3, (8, 3)), jnp.float32)
  as_arg = jax.jit(lambda r, q: worlds.state_collides(r, world, q))(arm, q)
  closed = jax.jit(lambda q: worlds.state_collides(arm, world, q))(q)
  np.testing.assert_array_equal(as_arg, closed)
  seg = jax.jit(lambda r, a, b: worlds.segment_collides(r, world, a, b, resolution=0.1))
  np.testing.assert_array_equal(
    seg(arm, q[:4], q[4:]),
    worlds.segments_collide_f64(arm, world, np.asarray(q[:4]), np.asarray(q[4:]), resolution=0.1),
  )
