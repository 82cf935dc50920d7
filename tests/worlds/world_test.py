"""Tests for mpnet_jax.worlds.world: building worlds, their checks, and worlds as pytrees."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnet_jax import robots, worlds

BOUNDS = np.array([[-5.0, 5.0], [-5.0, 5.0], [-5.0, 5.0]])


def test_make_world_holds_every_primitive_with_its_shape():
  rot = np.eye(3)[None]
  world = worlds.make_world(
    BOUNDS,
    box_centers=[[0.0, 0.0, 1.0]],
    box_sizes=[[1.0, 2.0, 3.0]],
    box_rotations=rot,
    sphere_centers=[[2.0, 2.0, 2.0]],
    sphere_radii=[0.5],
    cylinder_centers=[[-2.0, 0.0, 0.0]],
    cylinder_rotations=rot,
    cylinder_radii=[0.3],
    cylinder_heights=[2.0],
    cloud=np.zeros((10, 3)),
  )
  assert world.dim == 3 and not world.only_axis_aligned_boxes
  assert world.box_rotations.shape == (1, 3, 3) and world.cylinder_heights.shape == (1,)
  boxes = worlds.box_world(BOUNDS[:2], [[0.0, 0.0]], [[1.0, 1.0]])
  assert boxes.only_axis_aligned_boxes and boxes.sphere_radii.shape == (0,)
  assert boxes.cylinder_centers.shape == (0, 3) and boxes.cloud is None
  np.testing.assert_array_equal(boxes.with_cloud(np.ones((4, 2))).cloud, np.ones((4, 2)))


@pytest.mark.parametrize(
  ("kwargs", "match"),
  [
    (
      dict(box_centers=[[0.0, 0.0, 0.0]], box_sizes=[[1.0, 1.0]]),
      r"`box_sizes` has shape \(1, 2\)",
    ),
    (dict(box_centers=[[0.0, 0.0, 0.0]], box_sizes=[[1.0, -1.0, 1.0]]), "`box_sizes` must be >= 0"),
    (
      dict(box_centers=[[np.nan, 0.0, 0.0]], box_sizes=[[1.0, 1.0, 1.0]]),
      "`box_centers` must be finite",
    ),
    (
      dict(box_centers=[[0.0, 0.0, 0.0]], box_sizes=[[1.0] * 3], box_rotations=2 * np.eye(3)[None]),
      "rotation matrices",
    ),
    (dict(sphere_centers=[[0.0, 0.0, 0.0]], sphere_radii=[-1.0]), "`sphere_radii` must be >= 0"),
    (dict(cloud=np.zeros((3, 2))), r"`cloud` must have shape \[M, 3\]"),
  ],
)
def test_make_world_refuses_bad_fields_naming_them(kwargs, match):
  with pytest.raises(ValueError, match=match):
    worlds.make_world(BOUNDS, **kwargs)


def test_bad_bounds_and_2d_cylinders_are_refused():
  with pytest.raises(ValueError, match="low < high"):
    worlds.make_world(np.array([[1.0, 0.0], [0.0, 1.0]]))
  with pytest.raises(ValueError, match="cylinders need a 3D workspace"):
    worlds.make_world(
      BOUNDS[:2],
      cylinder_centers=[[0, 0, 0]],
      cylinder_rotations=np.eye(3)[None],
      cylinder_radii=[1.0],
      cylinder_heights=[1.0],
    )


def test_worlds_batch_as_pytrees_under_vmap():
  """Stacked worlds of equal shapes map like any pytree: one compiled check for many worlds."""
  rng = np.random.default_rng(0)
  robot = robots.point_robot(BOUNDS[:2])
  many = [
    worlds.box_world(BOUNDS[:2], rng.uniform(-4, 4, (3, 2)), np.ones((3, 2))) for _ in range(4)
  ]
  stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *many)
  q = jnp.asarray(rng.uniform(-5, 5, (4, 2)), jnp.float32)
  got = jax.jit(jax.vmap(lambda w, x: worlds.state_collides(robot, w, x)))(stacked, q)
  want = [
    bool(worlds.states_collide_f64(robot, w, np.asarray(x))) for w, x in zip(many, q, strict=True)
  ]
  np.testing.assert_array_equal(got, want)


def test_pad_world_adds_obstacles_that_never_collide_and_refuses_to_shrink():
  rng = np.random.default_rng(3)
  rot = np.linalg.qr(rng.normal(size=(2, 3, 3)))[0]
  rot *= np.sign(np.linalg.det(rot))[:, None, None]  # proper rotations
  world = worlds.make_world(
    np.array([[-2.0, 2.0]] * 3),
    box_centers=rng.uniform(-1, 1, (2, 3)),
    box_sizes=rng.uniform(0.2, 0.8, (2, 3)),
    box_rotations=rot,
    sphere_centers=rng.uniform(-1, 1, (1, 3)),
    sphere_radii=[0.3],
    margin=0.05,
  )
  padded = worlds.pad_world(world, boxes=5, spheres=3, cylinders=2)
  assert padded.box_sizes.shape == (5, 3) and padded.box_rotations.shape == (5, 3, 3)
  assert padded.sphere_radii.shape == (3,) and padded.cylinder_radii.shape == (2,)
  # A ball robot anywhere near the workspace sees the same obstacles.
  ball = robots.make_robot(
    np.full(3, -1e5), np.full(3, 1e5), lambda q: q[..., None, :] + 0.0, np.array([0.25])
  )
  q = np.concatenate([rng.uniform(-2, 2, (2000, 3)), np.full((1, 3), 1e3)])
  expected = worlds.states_collide_f64(ball, world, q)
  assert expected.any() and not expected.all()
  np.testing.assert_array_equal(worlds.states_collide_f64(ball, padded, q), expected)
  np.testing.assert_array_equal(np.asarray(worlds.state_collides(ball, padded, q)), expected)
  with pytest.raises(ValueError, match="2 boxes, more than the 1"):
    worlds.pad_world(world, boxes=1, spheres=3)
  with pytest.raises(ValueError, match="3D"):
    worlds.pad_world(
      worlds.box_world(np.array([[0.0, 1.0]] * 2), [[0.5, 0.5]], [[0.1, 0.1]]), boxes=1, cylinders=1
    )
