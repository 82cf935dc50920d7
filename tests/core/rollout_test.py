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


# rollout_mlp: a PNet rolled out with the batched backward pass, against autodiff of the scan.


def _pnet_case(dtype, *, paths=6, hidden=(12, 8), seed=0):
  """A small PNet with non-default PReLU slopes, and queries some of which reach their goal."""
  from mpnet_jax.core import models

  pnet = models.PNet(out_dim=2, hidden=hidden, num_dropout_layers=0)
  params = pnet.init(jax.random.PRNGKey(seed), jnp.zeros(5 + 4))["params"]
  rng = np.random.default_rng(seed)
  # Slopes of both signs (PReLU's are learned) and kernels large enough to reach goals.
  params = jax.tree_util.tree_map_with_path(
    lambda path, x: jnp.asarray(
      rng.uniform(-0.5, 0.8) if "negative_slope" in str(path) else 1.5 * x, dtype
    ).reshape(x.shape),
    params,
  )
  encoding = jnp.asarray(rng.normal(size=5), dtype)
  starts = jnp.asarray(rng.uniform(-2, 2, (paths, 2)), dtype)
  goals = jnp.asarray(rng.uniform(-2, 2, (paths, 2)), dtype)
  apply_fn = lambda p, x: pnet.apply({"params": p}, x)
  return pnet, params, encoding, starts, goals, apply_fn


def _half_reaching_tolerance(apply_fn, params, encoding, starts, goals, steps):
  """A goal tolerance with which half the paths reach their goal, midway between two paths'."""
  out = _autodiff_rollout(apply_fn, params, encoding, starts, goals, steps, 0.0)
  closest = np.sort(np.min(np.linalg.norm(out.points[:, 1:-1] - goals[:, None], axis=-1), axis=1))
  half = len(closest) // 2
  return float(closest[half - 1] + closest[half]) / 2


def _autodiff_rollout(apply_fn, params, encoding, starts, goals, steps, tol):
  fn = lambda s, g: rollout_lib.rollout(
    apply_fn, params, encoding, s, g, num_steps=steps, goal_tolerance=tol
  )
  return jax.vmap(fn)(starts, goals)


def _path_loss(out):
  """A smooth loss of the whole rollout that weighs every point and the mask."""
  pts = out.points
  weights = jnp.linspace(0.5, 1.5, pts.shape[1])[None, :, None]
  return jnp.sum(jnp.sin(pts) * weights * out.mask[..., None]) + jnp.sum(
    jnp.sqrt(jnp.sum(jnp.diff(pts, axis=1) ** 2, -1) + 1e-3)
  )


def _rel(a, b):
  diffs = jax.tree.map(
    lambda x, y: float(jnp.max(jnp.abs(x - y)) / (jnp.max(jnp.abs(x)) + 1e-300)), a, b
  )
  return max(jax.tree.leaves(diffs))


def test_pnet_layers_apply_as_pnet_and_refuse_other_trees():
  from mpnet_jax.core import models

  pnet, params, encoding, starts, goals, apply_fn = _pnet_case(jnp.float32)
  x = jnp.concatenate([jnp.broadcast_to(encoding, (6, 5)), starts, goals], -1)
  out, zs = rollout_lib.mlp_apply(models.pnet_layers(params), x)
  np.testing.assert_allclose(out, apply_fn(params, x), rtol=1e-6, atol=1e-6)
  assert [z.shape for z in zs] == [(6, 12), (6, 8)]
  with pytest.raises(ValueError, match="PNet's parameters"):
    models.pnet_layers({"dense_0": params["dense_0"], "output": params["output"]})
  with pytest.raises(ValueError, match="PNet's parameters"):
    models.pnet_layers({"encoder": params})


def test_rollout_mlp_values_and_gradients_are_autodiff_s_in_f64(x64):
  from mpnet_jax.core import models

  steps = 5
  _, params, encoding, starts, goals, apply_fn = _pnet_case(jnp.float64)
  tol = _half_reaching_tolerance(apply_fn, params, encoding, starts, goals, steps)
  ref = jax.jit(_autodiff_rollout, static_argnums=(0, 5, 6))(
    apply_fn, params, encoding, starts, goals, steps, tol
  )
  # Some paths reach their goal mid-rollout (the goal padding and its gradient are tested).
  assert int(jnp.sum(ref.reached)) == 3
  args = (params, encoding, starts, goals)

  def loss_ref(p, e, s, g):
    return _path_loss(_autodiff_rollout(apply_fn, p, e, s, g, steps, tol))

  # Second order, as MAML takes it: the gradient of the loss after one inner SGD step.
  def after_step(loss):
    def outer(p):
      inner = jax.grad(loss)(p, encoding, starts, goals)
      return loss(jax.tree.map(lambda x, d: x - 1e-3 * d, p, inner), encoding, starts, goals)

    return outer

  g_ref = jax.jit(jax.grad(loss_ref, argnums=(0, 1, 2, 3)))(*args)
  second_ref = jax.jit(jax.grad(after_step(loss_ref)))(params)
  rng = np.random.default_rng(3)
  direction = jax.tree.map(lambda x: jnp.asarray(rng.normal(size=x.shape)), args)
  h = 1e-6
  shift = lambda sign: jax.tree.map(lambda x, d: x + sign * h * d, args, direction)
  for remat in (False, True):
    new = rollout_lib.rollout_mlp(
      models.pnet_layers(params),
      encoding,
      starts,
      goals,
      num_steps=steps,
      goal_tolerance=tol,
      remat=remat,
    )
    chex.assert_shape(new.points, (6, steps + 2, 2))
    np.testing.assert_array_equal(new.mask, ref.mask)
    np.testing.assert_array_equal(new.reached, ref.reached)
    np.testing.assert_allclose(new.points, ref.points, rtol=1e-13, atol=1e-13)

    def loss_new(p, e, s, g, remat=remat):
      return _path_loss(
        rollout_lib.rollout_mlp(
          models.pnet_layers(p), e, s, g, num_steps=steps, goal_tolerance=tol, remat=remat
        )
      )

    g_new = jax.jit(jax.grad(loss_new, argnums=(0, 1, 2, 3)))(*args)
    assert _rel(g_ref, g_new) < 1e-11, remat
    # Finite differences along a random direction of every input (central, f64).
    fd = (jax.jit(loss_new)(*shift(1)) - jax.jit(loss_new)(*shift(-1))) / (2 * h)
    analytic = sum(
      jnp.vdot(a, b)
      for a, b in zip(jax.tree.leaves(g_new), jax.tree.leaves(direction), strict=True)
    )
    np.testing.assert_allclose(float(analytic), float(fd), rtol=1e-6)
    assert _rel(second_ref, jax.jit(jax.grad(after_step(loss_new)))(params)) < 1e-10, remat


def test_rollout_mlp_in_f32_jitted_and_vmapped_over_tasks_matches_autodiff():
  from mpnet_jax.core import models

  steps = 4
  _, params, encoding, starts, goals, apply_fn = _pnet_case(jnp.float32)
  tol = _half_reaching_tolerance(apply_fn, params, encoding, starts, goals, steps)
  layers = models.pnet_layers(params)
  run = lambda e, s, g: rollout_lib.rollout_mlp(
    layers, e, s, g, num_steps=steps, goal_tolerance=tol
  )
  tasks = (jnp.stack([encoding, -encoding]), jnp.stack([starts, goals]), jnp.stack([goals, starts]))
  assert_transforms_agree(run, tasks, vmap_axes=0, rtol=1e-5, atol=1e-5)

  def grads(loss_of):
    return jax.jit(
      jax.grad(lambda p: sum(_path_loss(loss_of(p, *t)) for t in zip(*tasks, strict=True)))
    )(params)

  g_ref = grads(lambda p, e, s, g: _autodiff_rollout(apply_fn, p, e, s, g, steps, tol))
  g_new = grads(
    lambda p, e, s, g: rollout_lib.rollout_mlp(
      models.pnet_layers(p), e, s, g, num_steps=steps, goal_tolerance=tol
    )
  )
  assert _rel(g_ref, g_new) < 1e-4


def test_rollout_mlp_refuses_bad_input():
  from mpnet_jax.core import models

  _, params, encoding, starts, goals, _ = _pnet_case(jnp.float32)
  layers = models.pnet_layers(params)
  run = lambda *a, **k: rollout_lib.rollout_mlp(*a, **{"num_steps": 3, "goal_tolerance": 1.0, **k})
  with pytest.raises(ValueError, match="num_steps"):
    run(layers, encoding, starts, goals, num_steps=0)
  with pytest.raises(ValueError, match="same"):
    run(layers, encoding, starts, goals[:3])
  with pytest.raises(ValueError, match="rank 2"):
    run(layers, encoding, starts[0], goals[0])
  with pytest.raises(ValueError, match="maps 9 inputs"):
    run(layers, encoding[:3], starts, goals)
  with pytest.raises(ValueError, match="one kernel and one bias more"):
    run(layers._replace(slopes=layers.slopes[:1]), encoding, starts, goals)
  with pytest.raises(ValueError, match="finite"):
    run(layers, encoding.at[0].set(jnp.nan), starts, goals)
  with pytest.raises(ValueError, match="`goals` must be finite"):
    run(layers, encoding, starts, goals.at[-1, 1].set(jnp.inf))  # Not only the first path.
