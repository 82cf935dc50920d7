"""Tests for mpnet_jax.worlds.collision: point robots and an arm, JAX against float64 NumPy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnet_jax import robots, worlds
from mpnet_jax.core import metrics
from mpnet_jax.planners import classical
from tests import planar_arm

BOUNDS = np.array([[-20.0, 20.0], [-20.0, 20.0]])


def _box_world(rng, k=7, dim=2):
  centers = rng.uniform(-15, 15, (k, dim))
  sizes = rng.uniform(2, 6, (k, dim))
  return worlds.box_world(BOUNDS[:1].repeat(dim, 0), centers, sizes)


@pytest.mark.parametrize("dim", [2, 3])
def test_point_robot_states_and_segments_equal_the_box_tests(dim):
  rng = np.random.default_rng(dim)
  world = _box_world(rng, dim=dim)
  robot = robots.point_robot(world.bounds)
  q = rng.uniform(-22, 22, (500, dim))
  want = np.array(metrics.points_in_boxes(q, world.box_centers, world.box_sizes))
  want |= np.any(np.abs(q) > 20, axis=-1)
  np.testing.assert_array_equal(worlds.states_collide_f64(robot, world, q), want)
  got = jax.jit(jax.vmap(lambda x: worlds.state_collides(robot, world, x)))(q.astype(np.float32))
  np.testing.assert_array_equal(got, want)
  a, b = rng.uniform(-21, 21, (500, dim)), rng.uniform(-21, 21, (500, dim))
  want = classical.segments_hit(a, b, world.box_centers, world.box_sizes, world.bounds)
  np.testing.assert_array_equal(worlds.segments_collide_f64(robot, world, a, b), want)
  seg = jax.jit(jax.vmap(lambda x, y: worlds.segment_collides(robot, world, x, y)))
  np.testing.assert_array_equal(seg(a.astype(np.float32), b.astype(np.float32)), want)


def test_non_finite_configurations_collide_everywhere():
  world = _box_world(np.random.default_rng(0))
  arm = planar_arm.arm()
  for robot in (robots.point_robot(BOUNDS), arm):
    n = robot.dof
    state = jax.jit(lambda q, robot=robot: worlds.state_collides(robot, world, q))
    seg = jax.jit(
      lambda a, b, robot=robot: worlds.segment_collides(robot, world, a, b, resolution=0.1)
    )
    for bad in (np.nan, np.inf, -np.inf):
      q = np.zeros(n)
      q[0] = bad
      assert bool(state(q.astype(np.float32)))
      assert bool(worlds.states_collide_f64(robot, world, q))
      assert bool(seg(q.astype(np.float32), np.zeros(n, np.float32)))
      assert worlds.segments_collide_f64(robot, world, np.zeros((1, n)), q[None], resolution=0.1)[0]


def _arm_world():
  return worlds.make_world(
    np.array([[-4.0, 4.0], [-4.0, 4.0]]),
    box_centers=[[0.0, 2.5]],
    box_sizes=[[2.0, 0.6]],
    sphere_centers=[[2.2, -1.5]],
    sphere_radii=[0.4],
  )


def _arm_brute_force(q, world, arm):
  """Float64 loops: limits, every sphere against every obstacle, every self pair."""
  if not np.all(np.isfinite(q)) or np.any(np.abs(q) > np.pi):
    return True
  c = planar_arm.fk_reference(q)
  r = planar_arm.RADIUS
  lo = world.box_centers - world.box_sizes / 2
  hi = world.box_centers + world.box_sizes / 2
  for p in c:
    for k in range(len(lo)):
      if np.linalg.norm(p - np.clip(p, lo[k], hi[k])) <= r:
        return True
    for s, rs in zip(world.sphere_centers, world.sphere_radii, strict=True):
      if np.linalg.norm(p - s) <= r + rs:
        return True
  return any(np.linalg.norm(c[i] - c[j]) < 2 * r for i, j in arm.pairs)


def test_arm_states_equal_float64_brute_force_and_f32_agrees():
  arm, world = planar_arm.arm(), _arm_world()
  rng = np.random.default_rng(1)
  q = rng.uniform(-3.3, 3.3, (400, 3))
  q[:50, 1:] = rng.uniform(2.6, 3.1, (50, 2)) * rng.choice([-1, 1], (50, 2))  # Folded: self pairs.
  want = np.array([_arm_brute_force(x, world, arm) for x in q])
  assert want.any() and not want.all()
  np.testing.assert_array_equal(worlds.states_collide_f64(arm, world, q), want)
  centres = planar_arm.fk(q)
  np.testing.assert_allclose(centres, np.stack([planar_arm.fk_reference(x) for x in q]), atol=1e-12)
  got = jax.jit(lambda x: worlds.state_collides(arm, world, x))(jnp.asarray(q, jnp.float32))
  assert np.mean(np.asarray(got) == want) > 0.99  # f32 may differ only at contact.


def test_arm_segments_check_every_state_at_most_resolution_apart():
  arm, world = planar_arm.arm(), _arm_world()
  rng = np.random.default_rng(2)
  a, b = rng.uniform(-3, 3, (60, 3)), rng.uniform(-3, 3, (60, 3))
  b[:5] = a[:5]
  res = 0.1
  want = []
  for x, y in zip(a, b, strict=True):
    k = max(int(np.ceil(np.max(np.abs(y - x)) / res)), 1)
    states = [x + (i / k) * (y - x) for i in range(k)] + [y]
    gaps = [np.max(np.abs(s1 - s0)) for s0, s1 in zip(states[:-1], states[1:], strict=True)]
    assert max(gaps, default=0.0) <= res + 1e-12
    want.append(any(_arm_brute_force(s, world, arm) for s in states))
  want = np.array(want)
  assert want.any() and not want.all()
  np.testing.assert_array_equal(worlds.segments_collide_f64(arm, world, a, b, resolution=res), want)
  seg = jax.jit(jax.vmap(lambda x, y: worlds.segment_collides(arm, world, x, y, resolution=res)))
  got = np.asarray(seg(a.astype(np.float32), b.astype(np.float32)))
  assert np.mean(got == want) > 0.95
  with pytest.raises(ValueError, match="`resolution` must be a finite number > 0"):
    worlds.segment_collides(arm, world, a[0], b[0])


def test_float32_step_counts_never_leave_a_gap_wider_than_the_resolution():
  """A span that float32 divides into one step more than float64 still fits the state buffer."""
  lim = 2.8973
  resolution = 2 * lim / 23
  robot = robots.make_robot([-lim, -1.0], [lim, 1.0], robots.point_fk, np.zeros(1))
  # Not a point among boxes only (a cylinder-free, rotated box), so the check is discretised.
  rot = np.eye(2)[None]
  for x in np.linspace(-lim + 0.2, lim - 0.2, 41):
    world = worlds.make_world(
      np.array([[-5.0, 5.0], [-5.0, 5.0]]),
      box_centers=[[x, 0.0]],
      box_sizes=[[1.2 * resolution, 0.5]],
      box_rotations=rot,
    )
    a, b = np.array([-lim, 0.0]), np.array([lim, 0.0])
    assert worlds.segments_collide_f64(robot, world, a[None], b[None], resolution=resolution)[0]
    got = worlds.segment_collides(
      robot, world, a.astype(np.float32), b.astype(np.float32), resolution=resolution
    )
    assert bool(got), x


def test_the_batched_segment_check_equals_the_fixed_size_one_and_vmaps():
  arm, world = planar_arm.arm(), _arm_world()
  rng = np.random.default_rng(3)
  a = rng.uniform(-3, 3, (3, 40, 3)).astype(np.float32)
  b = (a + rng.normal(size=a.shape) * rng.uniform(0.0, 2.0, (3, 40, 1))).astype(np.float32)
  b[0, 0] = a[0, 0]
  a[0, 1, 2] = np.inf
  live = rng.uniform(size=(3, 40)) < 0.75
  live[0, :2] = True
  seg = jax.vmap(jax.vmap(lambda x, y: worlds.segment_collides(arm, world, x, y, resolution=0.1)))
  want = np.asarray(seg(a, b)) & live
  assert want[0, 1] and 10 < want.sum() < live.sum() - 10
  for chunk in (3, 32, 512):
    many = jax.jit(
      jax.vmap(
        lambda x, y, m, chunk=chunk: worlds.segments_collide_batch(
          arm, world, x, y, m, resolution=0.1, chunk=chunk
        )
      )
    )
    np.testing.assert_array_equal(np.asarray(many(a, b, live)), want, err_msg=f"chunk {chunk}")
  with pytest.raises(ValueError, match="must be \\[S, n\\], \\[S, n\\], \\[S\\]"):
    worlds.segments_collide_batch(arm, world, a[0], b[0], live[0, :3], resolution=0.1)
  with pytest.raises(ValueError, match="`chunk` must be an int > 0"):
    worlds.segments_collide_batch(arm, world, a[0], b[0], live[0], resolution=0.1, chunk=0)
  with pytest.raises(ValueError, match="`resolution` must be a finite number > 0"):
    worlds.segments_collide_batch(arm, world, a[0], b[0], live[0])


def test_the_batched_segment_check_finds_a_collision_at_any_single_state():
  """Row j meets a thin box only at its state j: every state of every segment is tested."""
  steps, res = 23, 2.0 / 23
  h = 2.0 / steps
  robot = robots.make_robot([-4.0, -1.0], [4.0, 1.0], robots.point_fk, np.zeros(1))
  world = worlds.make_world(
    np.array([[-5.0, 5.0], [-5.0, 5.0]]),
    box_centers=[[0.0, 0.0]],
    box_sizes=[[0.1 * h, 0.5]],
    box_rotations=np.eye(2)[None],  # Rotated boxes are checked state by state.
  )
  hits = np.arange(steps + 1)
  offsets = np.concatenate([-hits * h, -(hits[:-1] + 0.5) * h])  # Then between two states.
  a = np.stack([offsets, np.zeros_like(offsets)], axis=-1).astype(np.float32)
  b = (a + np.array([2.0, 0.0])).astype(np.float32)
  live = np.ones(len(a), bool)
  want = np.arange(len(a)) <= steps
  fixed = jax.vmap(lambda x, y: worlds.segment_collides(robot, world, x, y, resolution=res))
  np.testing.assert_array_equal(np.asarray(fixed(a, b)), want)
  for chunk in (1, 7, 100):
    got = worlds.segments_collide_batch(robot, world, a, b, live, resolution=res, chunk=chunk)
    np.testing.assert_array_equal(np.asarray(got), want, err_msg=f"chunk {chunk}")


def test_the_batched_segment_check_takes_each_segment_in_its_own_world():
  arm = planar_arm.arm()
  bounds = np.array([[-4.0, 4.0], [-4.0, 4.0]])
  scenes = [
    _arm_world(),
    worlds.make_world(bounds, sphere_centers=[[0.5, -1.6]], sphere_radii=[0.5]),
    worlds.box_world(bounds, np.zeros((0, 2)), np.zeros((0, 2))),
  ]
  rng = np.random.default_rng(8)
  a = rng.uniform(-3, 3, (60, 3)).astype(np.float32)
  b = (a + rng.normal(size=a.shape)).astype(np.float32)
  owner = rng.integers(0, 3, 60)
  live = rng.uniform(size=60) < 0.9
  want = np.array(
    [
      bool(worlds.segment_collides(arm, scenes[w], a[s], b[s], resolution=0.1)) and live[s]
      for s, w in enumerate(owner)
    ]
  )
  # The premise: which world a row is checked in matters (the empty world still has the
  # limits and the self pairs).
  empty = np.array(
    [bool(worlds.segment_collides(arm, scenes[2], a[s], b[s], resolution=0.1)) for s in range(60)]
  )
  assert (want != (empty & live))[owner != 2].sum() >= 5
  table = worlds.stack_worlds(scenes)
  got = jax.jit(
    lambda x, y, m, w: worlds.segments_collide_batch(
      arm, table, x, y, m, resolution=0.1, chunk=16, world_index=w
    )
  )(a, b, live, owner)
  np.testing.assert_array_equal(np.asarray(got), want)
  with pytest.raises(ValueError, match="`world_index` has shape"):
    worlds.segments_collide_batch(arm, table, a, b, live, resolution=0.1, world_index=owner[:3])


def test_the_batched_segment_check_on_huge_spans_empty_batches_and_exact_worlds():
  arm, world = planar_arm.arm(), _arm_world()
  # Spans past the limits (the capped state count), of 1e8-1e10 steps, and one whose
  # difference overflows float32: all collide, as in the fixed-size check.
  a = np.zeros((6, 3), np.float32)
  b = np.zeros((6, 3), np.float32)
  b[0, 0], b[1, 0], b[2, 0], b[3, 0] = 7.0, 1e8, 3e8, 1e10
  a[4, 0], b[4, 0] = 3e38, -3e38
  b[5, 0] = 0.05  # A short free segment, for contrast.
  live = np.ones(6, bool)
  fixed = jax.vmap(lambda x, y: worlds.segment_collides(arm, world, x, y, resolution=0.1))
  want = np.asarray(fixed(a, b))
  assert want.tolist() == [True] * 5 + [False]
  for chunk in (4, 256):
    got = worlds.segments_collide_batch(arm, world, a, b, live, resolution=0.1, chunk=chunk)
    np.testing.assert_array_equal(np.asarray(got), want)
  empty = worlds.segments_collide_batch(arm, world, a[:0], b[:0], live[:0], resolution=0.1)
  assert np.shape(empty) == (0,)
  with pytest.raises(ValueError, match="`chunk` must be an int > 0"):
    worlds.segments_collide_batch(arm, world, a, b, live, resolution=0.1, chunk=True)
  # A point robot among axis-aligned boxes (the exact test), each row in its own world.
  bounds = np.array([[-4.0, 4.0], [-4.0, 4.0]])
  scenes = [
    worlds.box_world(bounds, [[0.0, 0.0]], [[1.0, 1.0]]),
    worlds.box_world(bounds, [[2.0, 2.0]], [[1.0, 3.0]]),
  ]
  point = robots.point_robot(bounds)
  rng = np.random.default_rng(9)
  pa = rng.uniform(-3.5, 3.5, (80, 2)).astype(np.float32)
  pb = rng.uniform(-3.5, 3.5, (80, 2)).astype(np.float32)
  owner = rng.integers(0, 2, 80)
  want = np.array(
    [bool(worlds.segment_collides(point, scenes[w], pa[s], pb[s])) for s, w in enumerate(owner)]
  )
  other = np.array(
    [bool(worlds.segment_collides(point, scenes[1 - w], pa[s], pb[s])) for s, w in enumerate(owner)]
  )
  assert (want != other).sum() >= 5
  got = worlds.segments_collide_batch(
    point, worlds.stack_worlds(scenes), pa, pb, np.ones(80, bool), world_index=owner
  )
  np.testing.assert_array_equal(np.asarray(got), want)
