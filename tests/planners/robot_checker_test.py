"""Tests for planners.robot_checker: planning for a robot the library has never seen."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnet_jax import planners, robots, worlds
from tests import planar_arm

RESOLUTION = 0.05


def _world():
  # A bar above the base: the extended arm cannot swing over it, a folded one can.
  return worlds.box_world(np.array([[-4.0, 4.0], [-4.0, 4.0]]), [[0.0, 2.5]], [[2.0, 0.6]])


def _via_policy(via):
  """A stand-in network written outside the library: each end steps to the via configuration."""

  def apply_fn(params, x, key=None):
    del key
    return params + 0.0 * x[-3:]

  return apply_fn, jnp.asarray(via, jnp.float32)


@functools.cache
def _planner():
  """`plan` for the arm, compiled once: the via configuration is the network's parameter."""
  checker = planners.robot_checker(planar_arm.arm(), _world(), resolution=RESOLUTION)
  apply_fn, _ = _via_policy(np.zeros(3))
  return jax.jit(
    lambda p, s, g: planners.plan(
      apply_fn,
      p,
      jnp.zeros(4),
      s,
      g,
      segment_collides=checker,
      rng=None,
      max_steps=6,
      num_replans=2,
    )
  )


def _plan(via):
  run = _planner()
  out = run(jnp.asarray(via, jnp.float32), START.astype(np.float32), GOAL.astype(np.float32))
  return jax.device_get(out)


START = np.array([0.0, 0.0, 0.0])
GOAL = np.array([np.pi * 0.95, 0.0, 0.0])
VIA = np.array([0.75, 2.6, -2.4])  # Found by a float64 search; the test checks it.


def test_plan_with_robot_checker_moves_the_arm_around_the_bar():
  arm, world = planar_arm.arm(), _world()
  dense = lambda a, b: worlds.segments_collide_f64(arm, world, a, b, resolution=RESOLUTION / 10)
  # The premise, in float64 and ten times denser: the direct motion hits the
  # bar, the motions through the via configuration do not.
  assert dense(START[None], GOAL[None])[0]
  assert not dense(np.stack([START, VIA]), np.stack([VIA, GOAL])).any()
  out = _plan(VIA)
  assert bool(out.success)
  path = out.points[out.mask]
  np.testing.assert_allclose(path[0], START, atol=1e-6)
  np.testing.assert_allclose(path[-1], GOAL, atol=1e-6)
  assert len(path) == 3
  np.testing.assert_allclose(path[1], VIA, atol=1e-6)
  # Every reported success holds in float64, densely.
  assert not dense(path[:-1].astype(np.float64), path[1:].astype(np.float64)).any()


def test_a_via_configuration_in_collision_is_never_a_success():
  arm, world = planar_arm.arm(), _world()
  bad_via = np.array([np.pi / 2, 0.0, 0.0])  # Extended arm through the bar.
  assert worlds.states_collide_f64(arm, world, bad_via)
  out = _plan(bad_via)
  assert not bool(out.success)
  assert int(out.num_replans) == 2


def test_robot_checker_refuses_a_missing_resolution_and_a_wrong_state():
  arm, world = planar_arm.arm(), _world()
  with pytest.raises(ValueError, match="`resolution` must be a finite number > 0"):
    planners.robot_checker(arm, world)
  checker = planners.robot_checker(arm, world, resolution=RESOLUTION)
  with pytest.raises(ValueError, match=r"expected \(3,\)"):
    checker(jnp.zeros(2), jnp.zeros(2))
  # Point robots among boxes need no resolution: their test is exact.
  point = robots.point_robot(world.bounds)
  exact = planners.robot_checker(point, world)
  assert bool(exact(jnp.array([-3.0, 2.5]), jnp.array([3.0, 2.5])))
  assert not bool(exact(jnp.array([-3.0, 0.0]), jnp.array([3.0, 0.0])))


def test_ompl_and_the_hybrid_planner_plan_the_arm_in_joint_space():
  pytest.importorskip("ompl")
  from mpnet_jax.planners import classical

  arm, world = planar_arm.arm(), _world()
  dense = lambda a, b: worlds.segments_collide_f64(arm, world, a, b, resolution=RESOLUTION / 10)
  found = classical.plan_classical(
    "rrt_connect", START, GOAL, robot=arm, world=world, resolution=RESOLUTION, time_limit=10.0
  )
  assert found.path is not None
  np.testing.assert_array_equal(found.path[[0, -1]], np.stack([START, GOAL]))
  assert not worlds.segments_collide_f64(
    arm, world, found.path[:-1], found.path[1:], resolution=RESOLUTION
  ).any()
  assert found.cost >= np.linalg.norm(GOAL - START)
  # The neural plan through a colliding via configuration fails; the hybrid
  # planner hands its colliding segments to OMPL and succeeds, in float64.
  neural = _plan(np.array([np.pi / 2, 0.0, 0.0]))
  assert not bool(neural.success)
  apply_fn, params = _via_policy(np.zeros(3))
  out = planners.plan_hybrid(
    apply_fn,
    params,
    jnp.zeros(4),
    START,
    GOAL,
    robot=arm,
    world=world,
    resolution=RESOLUTION,
    rng=None,
    neural=neural,
    fallback_time=10.0,
  )
  assert bool(out.success) and int(out.num_fallbacks) >= 1
  path = out.points[out.mask]
  np.testing.assert_array_equal(path[[0, -1]], np.stack([START, GOAL]))
  assert not worlds.segments_collide_f64(
    arm, world, path[:-1], path[1:], resolution=RESOLUTION
  ).any()
  assert dense(path[:-1], path[1:]).sum() <= 1  # Ten times denser: at most a graze.


@functools.cache
def _robot_planner():
  """`robot_planner` for the arm, one world per query; each query's via state is its params."""
  apply_fn, _ = _via_policy(np.zeros(3))
  return planners.robot_planner(
    apply_fn,
    planar_arm.arm(),
    resolution=RESOLUTION,
    stochastic=False,
    per_query_params=True,
    max_steps=6,
    num_replans=2,
  )


def test_robot_planner_gives_each_query_its_world_and_a_batch_row_equals_the_query_alone():
  arm = planar_arm.arm()
  bounds = np.array([[-4.0, 4.0], [-4.0, 4.0]])
  # Query 0 among the bar (the via configuration clears it); query 1 in an empty world
  # padded to the bar's shape; query 2's via configuration runs through the bar.
  bar, empty = _world(), worlds.box_world(bounds, np.zeros((0, 2)), np.zeros((0, 2)))
  stacked = worlds.stack_worlds([bar, empty, bar])
  assert stacked.box_centers.shape == (3, 1, 2)
  run = _robot_planner()
  bad_via = np.array([np.pi / 2, 0.0, 0.0])
  vias = jnp.asarray(np.stack([VIA, bad_via, bad_via]), jnp.float32)
  starts = jnp.asarray(np.stack([START] * 3), jnp.float32)
  goals = jnp.asarray(np.stack([GOAL] * 3), jnp.float32)
  keys = jax.random.split(jax.random.PRNGKey(0), 3)
  out = jax.device_get(run(vias, jnp.zeros((3, 4)), starts, goals, stacked, keys))
  assert out.success.tolist() == [True, True, False]
  # In the empty world the direct motion is free: no via state is kept.
  assert int(out.mask[1].sum()) == 2
  for q, world in ((0, bar), (1, empty)):
    path = out.points[q][out.mask[q]].astype(np.float64)
    assert not worlds.segments_collide_f64(
      arm, world, path[:-1], path[1:], resolution=RESOLUTION / 10
    ).any()
  for q in range(3):
    alone = run(
      vias[q : q + 1],
      jnp.zeros((1, 4)),
      starts[q : q + 1],
      goals[q : q + 1],
      jax.tree_util.tree_map(lambda a, q=q: a[q : q + 1], stacked),
      keys[q : q + 1],
    )
    for a, b in zip(jax.tree_util.tree_leaves(alone), jax.tree_util.tree_leaves(out), strict=True):
      np.testing.assert_array_equal(np.asarray(a)[0], np.asarray(b)[q])


@pytest.mark.parametrize("via", [[3.2, -0.81, -2.53], [np.nan, 2.6, -2.4]])
def test_robot_planner_treats_an_output_outside_the_limits_or_non_finite_as_colliding(via):
  arm = planar_arm.arm()
  world = worlds.stack_worlds([_world()])
  run = _robot_planner()
  if np.isfinite(via).all():
    # The premise: joint 1 at 3.2 rad is past the arm's pi limit, yet with wider limits the
    # motions through it clear the bar, so only the limits make it fail.
    wide = robots.make_robot(
      -2 * np.pi * np.ones(3),
      2 * np.pi * np.ones(3),
      planar_arm.fk,
      np.asarray(arm.radii),
      arm.pairs,
    )
    v = np.asarray(via)
    assert not worlds.segments_collide_f64(
      wide, _world(), np.stack([START, v]), np.stack([v, GOAL]), resolution=RESOLUTION
    ).any()
  out = jax.device_get(
    run(
      jnp.asarray([via], jnp.float32),
      jnp.zeros((1, 4)),
      jnp.asarray([START], jnp.float32),
      jnp.asarray([GOAL], jnp.float32),
      world,
      jax.random.split(jax.random.PRNGKey(0), 1),
    )
  )
  assert not bool(out.success[0])
  path = out.points[0][out.mask[0]]
  assert np.all(np.isfinite(path)) and robots.within_limits(arm, path.astype(np.float64)).all()


def test_the_length_scaled_checks_plan_exactly_as_the_fixed_size_checks():
  """`robot_checker`'s batched checks (`.batch`) against a plain fixed-size checker."""
  arm, world = planar_arm.arm(), _world()
  batched = planners.robot_checker(arm, world, resolution=RESOLUTION)
  assert hasattr(batched, "batch")

  def fixed(a, b):  # No `.batch`: the planner vmaps it over every row.
    return worlds.segment_collides(arm, world, a, b, resolution=RESOLUTION)

  def apply_fn(params, x, key):  # A noisy step towards the target.
    current, target = x[4:7], x[7:10]
    return current + params * (target - current) + 0.6 * jax.random.normal(key, (3,))

  def run(checker, start, goal, key):
    return planners.plan(
      apply_fn, jnp.float32(0.4), jnp.zeros(4), start, goal, segment_collides=checker, rng=key,
      max_steps=8, num_replans=3, replan_steps=6,
    )  # fmt: skip

  rng = np.random.default_rng(4)
  starts = rng.uniform(-2.5, 2.5, (6, 3)).astype(np.float32)
  goals = rng.uniform(-2.5, 2.5, (6, 3)).astype(np.float32)
  starts[0], goals[0] = START, GOAL
  keys = jax.random.split(jax.random.PRNGKey(5), 6)
  many = lambda checker: jax.jit(jax.vmap(functools.partial(run, checker)))(starts, goals, keys)
  got, want = many(batched), many(fixed)
  # The waypoints to float32 rounding (the two programs fuse the network differently),
  # every decision and count exactly.
  np.testing.assert_allclose(got.points, want.points, atol=1e-6)
  same = np.testing.assert_array_equal
  jax.tree_util.tree_map(same, got._replace(points=0), want._replace(points=0))
  assert 0 < int(np.sum(want.success)) < 6 and int(np.sum(want.num_replans)) > 0


def test_robot_planner_pools_the_lanes_checks_and_plans_as_each_query_alone_with_fixed_checks():
  """`robot_planner` checks every lane's rows in one length-scaled call, each in its own world.

  Its `Plan`s equal `plan` on each query alone with a plain fixed-size checker
  (no `.batch`) of that query's world: the pooled check changes the cost, not
  a decision.
  """
  arm = planar_arm.arm()
  bounds = np.array([[-4.0, 4.0], [-4.0, 4.0]])
  scenes = [
    _world(),
    worlds.make_world(bounds, sphere_centers=[[1.2, -1.4], [-1.5, 1.0]], sphere_radii=[0.5, 0.4]),
  ]
  limits = np.stack([np.asarray(arm.lower), np.asarray(arm.upper)], axis=-1)

  def apply_fn(params, x, key):  # A noisy step towards the target.
    current, target = x[4:7], x[7:10]
    return current + params * (target - current) + 0.6 * jax.random.normal(key, (3,))

  options = dict(max_steps=8, num_replans=3, replan_steps=6)
  rng = np.random.default_rng(6)
  q = 9
  owner = np.arange(q) % 2
  starts = rng.uniform(-2.5, 2.5, (q, 3)).astype(np.float32)
  goals = rng.uniform(-2.5, 2.5, (q, 3)).astype(np.float32)
  keys = jax.random.split(jax.random.PRNGKey(7), q)
  stacked = worlds.stack_worlds([scenes[i] for i in owner])
  run = planners.robot_planner(apply_fn, arm, resolution=RESOLUTION, lanes=4, **options)
  out = jax.device_get(run(jnp.float32(0.4), jnp.zeros((q, 4)), starts, goals, stacked, keys))
  assert 0 < int(out.success.sum()) < q and int(out.num_replans.sum()) > 0
  for i in range(q):
    world = scenes[owner[i]]
    fixed = lambda a, b, world=world: worlds.segment_collides(
      arm, world, a, b, resolution=RESOLUTION
    )
    alone = planners.plan(
      apply_fn, jnp.float32(0.4), jnp.zeros(4), starts[i], goals[i], segment_collides=fixed,
      rng=keys[i], bounds=limits, **options,
    )  # fmt: skip
    row = jax.tree_util.tree_map(lambda a, i=i: np.asarray(a)[i], out)
    np.testing.assert_allclose(row.points, alone.points, atol=1e-6, err_msg=f"query {i}")
    for a, b in zip(
      jax.tree_util.tree_leaves(row._replace(points=0)),
      jax.tree_util.tree_leaves(alone._replace(points=0)),
      strict=True,
    ):
      np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=f"query {i}")
