"""Tests for mpnet_jax.core.rollout with hand-written apply functions."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnet_jax.core import rollout as rollout_lib
from tests.jax_checks import assert_transforms_agree


def step_toward_goal(step_size):
  """A fixed step of `step_size` toward the goal, read from x = [enc, cur, goal]."""

  def apply_fn(params, x):
    del params
    cur, goal = x[-4:-2], x[-2:]
    delta = goal - cur
    dist = jnp.linalg.norm(delta)
    return cur + delta / jnp.maximum(dist, 1e-9) * jnp.minimum(step_size, dist)

  return apply_fn


def test_rollout_reaches_goal_with_known_points_and_mask():
  out = rollout_lib.rollout(
    step_toward_goal(1.0),
    None,
    jnp.zeros(3),
    jnp.array([0.0, 0.0]),
    jnp.array([3.5, 0.0]),
    num_steps=6,
    goal_tolerance=0.6,
  )
  chex.assert_shape(out.points, (8, 2))
  chex.assert_shape(out.mask, (8,))
  # Predictions 1, 2, 3; 3 is 0.5 from the goal, within tolerance; then padding.
  expected_x = [0.0, 1.0, 2.0, 3.0, 3.5, 3.5, 3.5, 3.5]
  np.testing.assert_allclose(np.asarray(out.points[:, 0]), expected_x, atol=1e-6)
  np.testing.assert_array_equal(np.asarray(out.points[:, 1]), 0.0)
  np.testing.assert_array_equal(np.asarray(out.mask), [1, 1, 1, 1, 1, 0, 0, 0])
  assert bool(out.reached)


def test_rollout_not_reached_appends_goal():
  out = rollout_lib.rollout(
    step_toward_goal(1.0),
    None,
    jnp.zeros(1),
    jnp.zeros(2),
    jnp.array([0.0, 10.0]),
    num_steps=3,
    goal_tolerance=0.1,
  )
  np.testing.assert_allclose(np.asarray(out.points[:, 1]), [0, 1, 2, 3, 10], atol=1e-6)
  np.testing.assert_array_equal(np.asarray(out.mask), [1, 1, 1, 1, 1])
  assert not bool(out.reached)


def _reference_rollout(predict, start, goal, num_steps, goal_tolerance):
  """Plain Python: predictions until one is within tolerance, the goal once, then padding.

  `predict(current) -> next`. Returns `(points [num_steps + 2, D], mask, reached)`;
  the appended last point is the goal, real unless the goal was already emitted.
  """
  points, mask, current, reached, emitted = [start], [True], start, False, False
  for _ in range(num_steps):
    if reached:
      points.append(goal)
      mask.append(not emitted)
      emitted = True
    else:
      current = predict(current)
      points.append(current)
      mask.append(True)
      reached = bool(np.linalg.norm(current - goal) <= goal_tolerance)
  points.append(goal)
  mask.append(not emitted)
  return np.stack(points), np.array(mask), reached


def test_rollout_reached_on_last_step_masks_appended_goal():
  goal = np.array([0.0, 3.0])

  def predict(cur):  # `step_toward_goal(1.0)` in NumPy.
    dist = np.linalg.norm(goal - cur)
    return cur + (goal - cur) / max(dist, 1e-9) * min(1.0, dist)

  # Reached on the last of 3 steps: the appended goal is the one goal point, real.
  # One step more: the goal follows the hit as padding's first (real) point, and the
  # appended goal is masked. One step fewer: not reached, the appended goal is real.
  cases = {3: ([1] * 5, True), 4: ([1] * 5 + [0], True), 2: ([1] * 4, False)}
  outs = {}
  for num_steps, (mask, reached) in cases.items():
    out = outs[num_steps] = rollout_lib.rollout(
      step_toward_goal(1.0),
      None,
      jnp.zeros(1),
      jnp.zeros(2),
      jnp.asarray(goal),
      num_steps=num_steps,
      goal_tolerance=0.1,
    )
    ref_points, ref_mask, ref_reached = _reference_rollout(
      predict, np.zeros(2), goal, num_steps, 0.1
    )
    np.testing.assert_array_equal(ref_mask, mask)
    assert ref_reached == reached
    np.testing.assert_array_equal(np.asarray(out.mask), mask)
    assert bool(out.reached) == reached
    np.testing.assert_allclose(np.asarray(out.points), ref_points, atol=1e-6)
  # By hand: predictions 1, 2, 3 (the last on the goal), then the appended goal.
  np.testing.assert_allclose(np.asarray(outs[3].points)[:, 1], [0, 1, 2, 3, 3], atol=1e-6)
  np.testing.assert_array_equal(np.asarray(outs[3].points)[:, 0], 0.0)


def test_rollout_vmap_equals_loop_and_jit():
  fn = lambda s, g: rollout_lib.rollout(
    step_toward_goal(0.7), None, jnp.zeros(2), s, g, num_steps=8, goal_tolerance=0.3
  )
  rng = np.random.default_rng(0)
  starts = jnp.asarray(rng.uniform(-3, 3, (4, 2)))
  goals = jnp.asarray(rng.uniform(-3, 3, (4, 2)))
  # Points within 1e-6, masks and `reached` equal, vmapped or not, jitted or not.
  assert_transforms_agree(fn, (starts, goals), vmap_axes=0, rtol=1e-7, atol=1e-6)


def test_rollout_gradient_flows_through_chain_and_remat_agrees():
  def apply_fn(params, x):
    return x[-4:-2] + params * (x[-2:] - x[-4:-2])

  def total(params, remat):
    out = rollout_lib.rollout(
      apply_fn,
      params,
      jnp.zeros(1),
      jnp.zeros(2),
      jnp.array([1.0, 2.0]),
      num_steps=3,
      goal_tolerance=1e-3,
      remat=remat,
    )
    return jnp.sum(out.points[1:4, 0])

  # x_k = 1 - (1 - a)^k, so d/da sum_{k=1..3} x_k = 1 + 2(1-a) + 3(1-a)^2.
  a = 0.3
  expected = 1 + 2 * (1 - a) + 3 * (1 - a) ** 2
  np.testing.assert_allclose(float(jax.grad(total)(a, False)), expected, rtol=1e-5)
  np.testing.assert_allclose(float(jax.grad(total)(a, True)), expected, rtol=1e-5)


def test_rollout_dropout_rng_is_passed_per_step():
  def apply_fn(params, x, key):
    del params
    return x[-4:-2] + jax.random.normal(key, (2,))

  kw = dict(num_steps=4, goal_tolerance=0.0)
  a = rollout_lib.rollout(
    apply_fn, None, jnp.zeros(1), jnp.zeros(2), jnp.ones(2) * 50, rng=jax.random.PRNGKey(0), **kw
  )
  b = rollout_lib.rollout(
    apply_fn, None, jnp.zeros(1), jnp.zeros(2), jnp.ones(2) * 50, rng=jax.random.PRNGKey(1), **kw
  )
  steps = np.diff(np.asarray(a.points[:5]), axis=0)
  assert not np.allclose(steps[0], steps[1])  # a fresh key every step
  assert not np.allclose(np.asarray(a.points), np.asarray(b.points))
  # Step k's key is `jax.random.split(rng, num_steps)[k]`: the walk's steps are those draws.
  for out, seed in ((a, 0), (b, 1)):
    keys = jax.random.split(jax.random.PRNGKey(seed), 4)
    draws = np.stack([np.asarray(jax.random.normal(k, (2,))) for k in keys])
    np.testing.assert_allclose(np.diff(np.asarray(out.points[:5]), axis=0), draws, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(out.points[-1]), [50.0, 50.0])
  # Without an rng, the key-less call is made.
  c = rollout_lib.rollout(
    lambda params, x: x[-4:-2] + 1.0, None, jnp.zeros(1), jnp.zeros(2), jnp.ones(2) * 50, **kw
  )
  np.testing.assert_allclose(np.asarray(c.points[:5, 0]), [0, 1, 2, 3, 4])


@pytest.mark.parametrize(
  "kwargs, match",
  [
    (dict(start=jnp.zeros(3), goal=jnp.zeros(2)), "start"),
    (dict(start=jnp.array([0.0, jnp.nan])), "start"),
    (dict(num_steps=0), "num_steps"),
    (dict(encoding=jnp.zeros((2, 2))), "encoding"),
  ],
)
def test_rollout_bad_input(kwargs, match):
  args = dict(encoding=jnp.zeros(1), start=jnp.zeros(2), goal=jnp.ones(2), num_steps=2)
  args.update(kwargs)
  with pytest.raises(ValueError, match=match):
    rollout_lib.rollout(
      step_toward_goal(1.0),
      None,
      args["encoding"],
      args["start"],
      args["goal"],
      num_steps=args["num_steps"],
      goal_tolerance=0.1,
    )
