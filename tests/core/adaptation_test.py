"""Tests for mpnet_jax.core.adaptation on tiny PNets."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mpnet_jax.core import adaptation, losses, models, splines
from mpnet_jax.experiment import tasks

SPEC = adaptation.RolloutSpec(num_steps=6, goal_tolerance=0.5, num_points=24)


def _tiny(seed=0):
  pnet = models.PNet(out_dim=2, hidden=(16, 16), num_dropout_layers=0)
  params = pnet.init(jax.random.PRNGKey(seed), jnp.zeros((1, 4 + 4)))["params"]
  apply_fn = lambda p, x: pnet.apply({"params": p}, x)
  rng = np.random.default_rng(seed)
  task = adaptation.PathTask(
    encoding=jnp.asarray(rng.normal(size=4), jnp.float32),
    cloud=jnp.asarray(rng.uniform(-2, 2, (30, 2)), jnp.float32),
    starts=jnp.asarray(rng.uniform(-5, -3, (5, 2)), jnp.float32),
    goals=jnp.asarray(rng.uniform(3, 5, (5, 2)), jnp.float32),
  )
  return apply_fn, params, task


def test_adapt_loss_equals_mean_of_per_path_unsupervised_loss():
  apply_fn, params, task = _tiny()
  loss_fn = adaptation.make_adapt_loss(apply_fn, SPEC, rho=2.0)
  out = adaptation.rollout_batch(apply_fn, params, task, SPEC)
  chex.assert_shape(out.points, (5, SPEC.num_steps + 2, 2))
  per_path = [
    losses.unsupervised_loss(out.points[i], out.mask[i], task.cloud, rho=2.0, num_points=24)
    for i in range(5)
  ]
  np.testing.assert_allclose(float(loss_fn(params, task)), np.mean(per_path), rtol=1e-5)


def test_grid_collision_term_gives_the_brute_force_loss_and_gradient(x64):
  # With the grid (every point inside it; nearest_test.py covers the brute-force
  # fallback), L_adapt and its gradient are brute force's. In float64: in
  # float32, brute force's matmul-form selection sometimes picks a point ~1e-5
  # farther than the nearest (nearest_test.py), the grid does not.
  bounds = ((-6, 6), (-6, 6))
  apply_fn, params, task = _tiny()
  f64 = lambda t: jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), t)
  params, task = f64(params), f64(task)
  grid = tasks.cloud_grids(np.asarray(task.cloud)[None], np.asarray(bounds, float))
  gridded = task._replace(grid=jax.tree_util.tree_map(lambda a: a[0], grid))
  loss_fn = jax.jit(jax.value_and_grad(adaptation.make_adapt_loss(apply_fn, SPEC, rho=2.0)))
  (value, grads), (ref_value, ref_grads) = loss_fn(params, gridded), loss_fn(params, task)
  np.testing.assert_allclose(float(value), float(ref_value), rtol=1e-12)
  chex.assert_trees_all_close(grads, ref_grads, rtol=1e-10, atol=1e-12)


def test_adapt_lowers_the_unsupervised_loss():
  apply_fn, params, task = _tiny(1)
  fn = jax.jit(
    lambda p, t: adaptation.adapt_pnet(
      p,
      t,
      t.starts,
      t.goals,
      steps=5,
      rho=1.0,
      inner_tx=adaptation.inner_optimizer(1e-3, 10.0),
      apply_fn=apply_fn,
      spec=SPEC,
    )
  )
  result = fn(params, task)
  chex.assert_shape(result.losses, (6,))
  assert np.all(np.isfinite(np.asarray(result.losses)))
  assert float(result.losses[-1]) < float(result.losses[0])
  # Five steps written out: the gradient of L_adapt, clipped to global norm 10 by hand,
  # times -alpha; the losses are those before each step, then the adapted parameters'
  # (the first loss is the unadapted parameters').
  loss_fn = adaptation.make_adapt_loss(apply_fn, SPEC, rho=1.0)
  value_and_grad = jax.jit(jax.value_and_grad(loss_fn))
  p, want = params, []
  for _ in range(5):
    value, grads = value_and_grad(p, task)
    norm = np.sqrt(sum(np.sum(np.square(g)) for g in jax.tree_util.tree_leaves(grads)))
    scale = 1e-3 * min(1.0, 10.0 / float(norm))
    assert norm > 10.0  # The clip is active.
    p = jax.tree_util.tree_map(lambda w, g, s=scale: w - s * g, p, grads)
    want.append(float(value))
  want.append(float(value_and_grad(p, task)[0]))
  np.testing.assert_allclose(np.asarray(result.losses), want, rtol=1e-5)
  chex.assert_trees_all_close(result.params, p, rtol=1e-5, atol=1e-7)
  moved = jax.tree_util.tree_map(lambda a, b: float(jnp.max(jnp.abs(a - b))), p, params)
  assert min(jax.tree_util.tree_leaves(moved)) > 0  # Every parameter took the steps.


def test_adapt_vmaps_over_environments():
  apply_fn, params, task = _tiny(2)
  _, _, other = _tiny(3)
  both = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), task, other)
  run = lambda t: (
    adaptation.adapt_pnet(
      params,
      t,
      t.starts,
      t.goals,
      steps=2,
      rho=1.0,
      inner_tx=optax.sgd(1e-3),
      apply_fn=apply_fn,
      spec=SPEC,
    ).losses
  )
  # Compiled (half the time of op-by-op dispatch); one compilation serves both environments.
  batched, single = jax.jit(jax.vmap(run))(both), jax.jit(run)
  np.testing.assert_allclose(np.asarray(batched[0]), np.asarray(single(task)), rtol=1e-5)
  np.testing.assert_allclose(np.asarray(batched[1]), np.asarray(single(other)), rtol=1e-5)


def test_meta_loss_is_l2_to_resampled_expert():
  apply_fn, params, task = _tiny(4)
  lines = jnp.linspace(0, 1, 16)[None, :, None]
  expert = task.starts[:, None] + lines * (task.goals - task.starts)[:, None]
  task = task._replace(expert=expert)
  out = adaptation.rollout_batch(apply_fn, params, task, SPEC)
  ref = np.mean(
    [
      float(losses.supervised_l2(splines.resample_path(out.points[i], 16, out.mask[i]), expert[i]))
      for i in range(5)
    ]
  )
  got = adaptation.make_meta_loss(apply_fn, SPEC)(params, task)
  np.testing.assert_allclose(float(got), ref, rtol=1e-5)


def test_inner_optimizer_clips_then_steps():
  tx = adaptation.inner_optimizer(0.1, clipnorm=1.0)
  grads = {"w": jnp.array([30.0, 40.0])}
  updates, _ = tx.update(grads, tx.init(grads))
  np.testing.assert_allclose(np.asarray(updates["w"]), [-0.06, -0.08], rtol=1e-6)


def test_adapt_rejects_mismatched_shapes():
  apply_fn, params, task = _tiny()
  with pytest.raises(ValueError, match="goals"):
    adaptation.adapt_pnet(
      params,
      task,
      task.starts,
      task.goals[:3],
      steps=1,
      rho=1.0,
      inner_tx=optax.sgd(1e-3),
      apply_fn=apply_fn,
      spec=SPEC,
    )
  with pytest.raises(ValueError, match="cloud"):
    adaptation.adapt_pnet(
      params,
      task,
      jnp.zeros((5, 3)),
      jnp.zeros((5, 3)),
      steps=1,
      rho=1.0,
      inner_tx=optax.sgd(1e-3),
      apply_fn=apply_fn,
      spec=SPEC,
    )


def test_learned_collision_terms():
  apply_fn, params, task = _tiny(5)
  analytic = adaptation.make_adapt_loss(apply_fn, SPEC, rho=1.0)
  rnet = models.RNet(hidden=(8,))
  rnet_params = rnet.init(jax.random.PRNGKey(0), task.encoding, task.starts, task.goals)["params"]
  with_rnet = adaptation.make_adapt_loss(
    apply_fn, SPEC, rho=1.0, collision_fn=adaptation.point_net_collision_fn(rnet)
  )
  # A fresh RNet outputs exactly 0: the loss is the analytic one (rho = 1).
  np.testing.assert_allclose(
    float(with_rnet(params, task, rnet_params)), float(analytic(params, task)), rtol=1e-6
  )
  with pytest.raises(ValueError, match="loss_params"):
    with_rnet(params, task)
  # CNet replaces the analytic term: mean over paths of length + sum_n CNet(p_n).
  cnet = models.CNet(hidden=(8,))
  cnet_params = cnet.init(jax.random.PRNGKey(1), task.encoding, task.starts, task.goals)["params"]
  with_cnet = adaptation.make_adapt_loss(
    apply_fn, SPEC, rho=0.0, collision_fn=adaptation.point_net_collision_fn(cnet)
  )
  out = adaptation.rollout_batch(apply_fn, params, task, SPEC)
  resampled = adaptation.resample_rollouts(out, SPEC.num_points)
  expected = np.mean(
    [
      float(losses.path_length(resampled[i]))
      + float(
        jnp.sum(cnet.apply({"params": cnet_params}, task.encoding, resampled[i], task.goals[i]))
      )
      for i in range(5)
    ]
  )
  np.testing.assert_allclose(float(with_cnet(params, task, cnet_params)), expected, rtol=1e-5)


def test_path_l2_and_resample_experts():
  apply_fn, params, task = _tiny(6)
  raw = np.zeros((5, 4, 2), np.float32)
  raw[:, 0], raw[:, 1] = task.starts, 0.5 * (task.starts + task.goals)
  raw[:, 2:] = np.asarray(task.goals)[:, None]
  mask = np.array([True, True, True, False])[None].repeat(5, 0)  # Goal padded once.
  expert = adaptation.resample_experts(raw, mask, 16)
  chex.assert_shape(expert, (5, 16, 2))
  # A straight three-point path resamples to 16 equally spaced points on the segment.
  line = (
    task.starts[:, None]
    + jnp.linspace(0, 1, 16)[None, :, None] * (task.goals - task.starts)[:, None]
  )
  np.testing.assert_allclose(np.asarray(expert), np.asarray(line), atol=1e-4)
  per_path = adaptation.path_l2(apply_fn, params, task._replace(expert=expert), SPEC)
  chex.assert_shape(per_path, (5,))
  meta_loss = adaptation.make_meta_loss(apply_fn, SPEC)(params, task._replace(expert=expert))
  np.testing.assert_allclose(float(meta_loss), float(jnp.mean(per_path)), rtol=1e-6)
  with pytest.raises(ValueError, match="mask"):
    adaptation.resample_experts(raw, mask[:, :3], 16)


def test_spec_layers_give_the_scanned_pnet_s_loss_and_gradient(x64):
  """`RolloutSpec.layers` (`rollout.rollout_mlp`) against autodiff of the scanned PNet, f64."""
  apply_fn, params, task = _tiny()
  params = jax.tree.map(lambda x: x.astype(jnp.float64), params)
  task = jax.tree.map(lambda x: x.astype(jnp.float64), task)
  values = []
  for layers, remat in ((None, False), (models.pnet_layers, False), (models.pnet_layers, True)):
    spec = SPEC._replace(layers=layers, remat=remat)
    loss_fn = adaptation.make_adapt_loss(apply_fn, spec, rho=2.0)
    values.append(jax.jit(jax.value_and_grad(loss_fn))(params, task))
  for value in values[1:]:
    chex.assert_trees_all_close(value, values[0], rtol=1e-10, atol=1e-12)
