"""Tests for mpnet_jax.train and the meta-learning pieces of mpnet_jax.meta_training.

The meta-gradient of the path-planning instantiation with learned collision
terms (RNet, CNet) is checked against finite differences, order 1 and 2, on a
tiny smooth case (soft-min collision term, a goal tolerance never met).
End-to-end meta-training runs are in `meta_train_test.py`.
"""

import json
import os

import chex
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest

from experiments.configs import simple2d
from mpnet_jax import adaptation, data, meta, models, problems, train
from mpnet_jax import workdir as workdir_lib


def test_pnet_samples_hand_values():
  enc = np.array([[1.0], [2.0]])
  paths = np.zeros((2, 2, 4, 2))
  paths[0, 0, :3] = [[0, 0], [1, 0], [2, 0]]  # 3 waypoints -> 2 transitions
  paths[0, 1, :2] = [[5, 5], [6, 6]]  # 2 waypoints -> 1 transition
  paths[1, 0, :4] = [[0, 1], [0, 2], [0, 3], [0, 4]]  # 3 transitions
  lengths = np.array([[3, 2], [4, 0]])  # path (1, 1) is absent
  inputs, targets = problems.pnet_samples(enc, paths, lengths)
  assert inputs.shape == (6, 1 + 4) and targets.shape == (6, 2)
  np.testing.assert_array_equal(inputs[0], [1, 0, 0, 2, 0])
  np.testing.assert_array_equal(targets[0], [1, 0])
  np.testing.assert_array_equal(inputs[1], [1, 1, 0, 2, 0])
  np.testing.assert_array_equal(inputs[2], [1, 5, 5, 6, 6])
  np.testing.assert_array_equal(inputs[5], [2, 0, 3, 0, 4])
  np.testing.assert_array_equal(targets[5], [0, 4])
  with pytest.raises(ValueError, match="encodings"):
    problems.pnet_samples(enc[:1], paths, lengths)


def test_make_optimizer_choices_and_error():
  cfg = ml_collections.ConfigDict({"optimizer": "adam", "learning_rate": 0.1, "clipnorm": 1.0})
  tx = problems.make_optimizer(cfg)
  g = {"w": jnp.array([30.0, 40.0])}
  updates, _ = tx.update(g, tx.init(g))
  assert np.all(np.isfinite(np.asarray(updates["w"])))
  cfg.optimizer = "lamb2"
  with pytest.raises(ValueError, match="optimizer"):
    problems.make_optimizer(cfg)


def _regression_setup(seed=0):
  pnet = models.PNet(out_dim=2, hidden=(16,), num_dropout_layers=1, dropout_rate=0.1)
  tx = optax.adam(5e-2)
  params = pnet.init(jax.random.PRNGKey(seed), jnp.zeros((1, 5)))["params"]
  state = problems.TrainState(
    params,
    tx.init(params),
    jnp.zeros((), jnp.int32),
    jnp.zeros((), jnp.int32),
    jax.random.PRNGKey(1),
  )
  rng = np.random.default_rng(seed)
  x = rng.normal(size=(64, 5)).astype(np.float32)
  y = (x[:, :2] * 2.0 - x[:, 2:4]).astype(np.float32)
  step, eval_loss = train.make_pnet_step(pnet, tx)
  val = (jnp.asarray(x[:16]), jnp.asarray(y[:16]))
  return state, step, (x, y), jax.jit(lambda p: eval_loss(p, val))


def test_fit_learns_and_resume_equals_uninterrupted(tmp_path):
  state, step, data, eval_fn = _regression_setup()
  batches = train.shuffled_batches(data, 16, 3)
  kw = dict(stage="toy", progress=False)
  full = train.fit(
    step, batches, eval_fn, workdir=str(tmp_path / "a"), state=state, num_epochs=6, **kw
  )
  # Interrupted: 3 epochs, then a new process-like call continues to 6.
  train.fit(step, batches, eval_fn, workdir=str(tmp_path / "b"), state=state, num_epochs=3, **kw)
  resumed = train.fit(
    step, batches, eval_fn, workdir=str(tmp_path / "b"), state=state, num_epochs=6, **kw
  )
  assert int(resumed.step) == int(full.step) == 6 * 4
  for a, b in zip(
    jax.tree_util.tree_leaves(full.params), jax.tree_util.tree_leaves(resumed.params), strict=True
  ):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  log = workdir_lib.read_log(str(tmp_path / "b"), "toy")
  assert [r["epoch"] for r in log] == list(range(7))
  assert log[-1]["val_loss"] < 0.5 * log[0]["val_loss"]
  assert os.path.exists(tmp_path / "b" / "plots" / "toy_curve.png")


def test_fit_ignores_half_written_checkpoint_and_stale_log(tmp_path):
  state, step, data, eval_fn = _regression_setup()
  batches = train.shuffled_batches(data, 16, 3)
  kw = dict(stage="toy", progress=False, workdir=str(tmp_path))
  train.fit(step, batches, eval_fn, state=state, num_epochs=2, **kw)
  ckpt_dir = tmp_path / "checkpoints" / "toy"
  # A run killed while writing epoch 3: a temporary folder and a logged line.
  (ckpt_dir / "3.orbax-checkpoint-tmp").mkdir()
  (ckpt_dir / "3.orbax-checkpoint-tmp" / "junk").write_text("partial")
  with open(tmp_path / "logs" / "toy.jsonl", "a") as f:
    f.write(json.dumps({"epoch": 3, "train_loss": 123.0}) + "\n")
  out = train.fit(step, batches, eval_fn, state=state, num_epochs=3, **kw)
  assert int(out.epoch) == 3
  epochs = [r["epoch"] for r in workdir_lib.read_log(str(tmp_path), "toy")]
  assert epochs == [0, 1, 2, 3]
  assert all(r.get("train_loss") != 123.0 for r in workdir_lib.read_log(str(tmp_path), "toy"))


def test_restore_into_other_shape_names_the_leaf(tmp_path):
  state, step, data, eval_fn = _regression_setup()
  train.fit(
    step,
    train.shuffled_batches(data, 16, 0),
    None,
    stage="pnet",
    workdir=str(tmp_path),
    state=state,
    num_epochs=1,
    progress=False,
  )
  other = models.PNet(out_dim=2, hidden=(9,), num_dropout_layers=1)
  params = other.init(jax.random.PRNGKey(0), jnp.zeros((1, 5)))["params"]
  tx = optax.adam(1e-2)
  target = problems.TrainState(
    params,
    tx.init(params),
    jnp.zeros((), jnp.int32),
    jnp.zeros((), jnp.int32),
    jax.random.PRNGKey(1),
  )
  with pytest.raises(ValueError, match="dense_0"):
    workdir_lib.restore_params(str(tmp_path), "pnet", target)
  with pytest.raises(FileNotFoundError, match="pretrain_enet"):
    workdir_lib.restore_params(str(tmp_path), "enet", target)


def test_stage_errors_name_missing_inputs(tmp_path):
  from experiments.configs import simple2d

  cfg = simple2d.get_config("tiny")
  with pytest.raises(FileNotFoundError, match="generate"):
    train.pretrain_pnet(cfg, str(tmp_path))
  with pytest.raises(FileNotFoundError, match="pretrain_enet"):
    workdir_lib.load_encodings(str(tmp_path), np.array([0]))


# ---------------------------------------------------------------------------
# Finite differences on the path-planning meta-gradient with RNet / CNet.
# ---------------------------------------------------------------------------


def _norm(tree):
  return jnp.sqrt(sum(jnp.sum(x**2) for x in jax.tree_util.tree_leaves(tree)))


def _fd_setup(method, collision, seed=0):
  """A tiny smooth problem in float64: config, problem, meta-params and tasks."""
  cfg = simple2d.get_config("tiny")
  cfg.enet.latent = 3
  cfg.pnet.hidden, cfg.pnet.num_dropout_layers = (8,), 0
  cfg.rnet.hidden = cfg.cnet.hidden = (6,)
  cfg.rnet.num_frequencies = cfg.cnet.num_frequencies = 2
  cfg.rollout.num_steps, cfg.rollout.num_points = 3, 8
  cfg.rollout.goal_tolerance = 0.0  # Never reached: no snap-to-goal padding.
  cfg.meta.update(method=method, collision=collision, metasgd_order=1, inner_steps=2)
  cfg.adapt.update(alpha=2e-2, clipnorm=0.0, temperature=0.5)
  problem = problems.make_meta_problem(cfg, remat=False)
  rng = np.random.default_rng(seed)
  f64 = lambda x: jnp.asarray(x, jnp.float64)
  params = jax.tree_util.tree_map(f64, problems.meta_state_template(cfg).params)
  # Random (not zero) output layers, so every mixed derivative is exercised.
  params = jax.tree_util.tree_map(lambda x: x + f64(0.2 * rng.normal(size=x.shape)), params)
  if method == "metasgd":
    params = params._replace(
      alpha=jax.tree_util.tree_map(lambda p: jnp.full_like(p, 2e-2), params.pnet)
    )
  num_tasks, num_paths = 1, 2
  starts = rng.uniform(-15, -5, (num_tasks, num_paths, 2))
  goals = rng.uniform(5, 15, (num_tasks, num_paths, 2))
  line = np.linspace(0, 1, cfg.rollout.num_points)[None, None, :, None]
  expert = starts[:, :, None] + line * (goals - starts)[:, :, None] + rng.normal(size=(1, 1, 8, 2))
  tasks = adaptation.PathTask(
    encoding=f64(rng.normal(size=(num_tasks, 3))),
    cloud=f64(rng.uniform(-10, 10, (num_tasks, 12, 2))),
    starts=f64(starts),
    goals=f64(goals),
    expert=f64(expert),
  )
  return cfg, problem, params, tasks


def _reference_meta_loss(problem, params, tasks, num_steps, frozen=None):
  """Python inner loop; with `frozen` iterates, each inner gradient is taken there."""
  total = 0.0
  for t in range(tasks.cloud.shape[0]):
    task = jax.tree_util.tree_map(lambda x, t=t: x[t], tasks)
    theta, tx, loss_params = problem.split(params)
    state = tx.init(theta)
    for k in range(num_steps):
      at = theta if frozen is None else frozen[t][k]
      grads = jax.grad(problem.adapt_loss)(at, task, loss_params)
      updates, state = tx.update(grads, state, theta)
      theta = jax.tree_util.tree_map(lambda p, u: p + u, theta, updates)
    total += problem.meta_loss(theta, task)
  return total / tasks.cloud.shape[0]


def _iterates(problem, params, tasks, num_steps):
  out = []
  for t in range(tasks.cloud.shape[0]):
    task = jax.tree_util.tree_map(lambda x, t=t: x[t], tasks)
    theta, tx, loss_params = problem.split(params)
    state, its = tx.init(theta), []
    for _ in range(num_steps):
      its.append(theta)
      updates, state = tx.update(
        jax.grad(problem.adapt_loss)(theta, task, loss_params), state, theta
      )
      theta = jax.tree_util.tree_map(lambda p, u: p + u, theta, updates)
    out.append(its)
  return out


@pytest.mark.parametrize(
  "method, collision",
  [("maml", "rnet"), ("fomaml", "cnet")],
)
def test_learned_collision_meta_gradient_matches_finite_differences(x64, method, collision):
  cfg, problem, params, tasks = _fd_setup(method, collision)
  num_steps = cfg.meta.inner_steps
  loss, grads = jax.jit(
    lambda p: meta.meta_value_and_grad(
      problem.adapt_loss,
      problem.meta_loss,
      p,
      tasks,
      inner_tx=problem.split,
      num_steps=num_steps,
      order=problem.order,
    )
  )(params)
  # Order 1 is the exact gradient of the loss whose inner gradients are taken
  # at the iterates of the base point, held fixed (their dependence on phi
  # through the inner gradient is kept).
  frozen = None
  if problem.order == 1:
    frozen = jax.jit(lambda p: _iterates(problem, p, tasks, num_steps))(params)
  reference = jax.jit(lambda p: _reference_meta_loss(problem, p, tasks, num_steps, frozen))
  np.testing.assert_allclose(float(loss), float(reference(params)), rtol=1e-9)
  rng = np.random.default_rng(1)
  eps = 1e-6
  for part in ["loss", "pnet"] + (["alpha"] if method == "metasgd" else []):
    for _ in range(2):
      # A unit direction over one block of the meta-parameters (`loss`: RNet's or CNet's).
      v = jax.tree_util.tree_map(jnp.zeros_like, params)
      block = jax.tree_util.tree_map(
        lambda x: jnp.asarray(rng.normal(size=x.shape)), getattr(v, part)
      )
      v = v._replace(**{part: block})
      scale = 1.0 / _norm(v)
      v = jax.tree_util.tree_map(lambda x, c=scale: c * x, v)
      plus = jax.tree_util.tree_map(lambda p, d: p + eps * d, params, v)
      minus = jax.tree_util.tree_map(lambda p, d: p - eps * d, params, v)
      fd = (reference(plus) - reference(minus)) / (2 * eps)
      analytic = sum(
        jnp.vdot(g, d)
        for g, d in zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(v), strict=True)
      )
      np.testing.assert_allclose(float(analytic), float(fd), rtol=1e-5, atol=1e-7, err_msg=part)
  # The learned term's parameters get a real gradient, at either order.
  assert float(_norm(grads.loss)) > 1e-4


# ---------------------------------------------------------------------------
# CNet samples, stage names, config errors.
# ---------------------------------------------------------------------------


def test_cnet_samples_hand_values():
  env = data.make_environment("simple2d", 0)
  cloud = np.array([[0.0, 0.0], [10.0, 0.0]], np.float32)
  index, points, goals, targets = problems.cnet_samples(
    [env, env], np.stack([cloud, cloud]), lines_per_env=3, points_per_line=4, seed=0
  )
  chex.assert_shape([index, points, goals, targets], [(24,), (24, 2), (24, 2), (24,)])
  np.testing.assert_array_equal(index, [0] * 12 + [1] * 12)
  d = np.min(np.linalg.norm(points[:, None] - cloud[None], axis=-1), axis=1)
  np.testing.assert_allclose(targets, 1.0 / (1.0 + np.exp(d)), rtol=1e-5)
  # Each line's last point is its goal, and the points are equally spaced.
  np.testing.assert_allclose(points[3::4], goals[3::4])
  steps = np.linalg.norm(np.diff(points.reshape(6, 4, 2), axis=1), axis=-1)
  np.testing.assert_allclose(steps, steps[:, :1].repeat(3, 1), rtol=1e-5)
  with pytest.raises(ValueError, match="points_per_line"):
    problems.cnet_samples([env], cloud[None], lines_per_env=1, points_per_line=1, seed=0)


def _stage_name(cfg):
  return problems.check_meta_config(cfg).stage_name


def test_stage_names_and_config_errors():
  assert _stage_name(_meta_config()) == "meta_fomaml"
  assert _stage_name(_meta_config(collision="rnet")) == "meta_fomaml_rnet"
  assert _stage_name(_meta_config(method="maml", msl=True)) == "meta_maml_msl"
  assert _stage_name(_meta_config(method="metasgd", collision="cnet")) == "meta_metasgd_cnet"
  for fields, match in [
    (dict(method="anil"), "config.meta.method"),
    (dict(collision="sdf"), "config.meta.collision"),
    (dict(method="reptile", msl=True), "config.meta.msl"),
    (dict(inner_steps=0), "config.meta.inner_steps"),
    (dict(metasgd_order=3), "config.meta.metasgd_order"),
  ]:
    with pytest.raises(ValueError, match=match):
      _stage_name(_meta_config(**fields))


def _meta_config(**meta_fields):
  cfg = simple2d.get_config("tiny")
  cfg.meta.update(meta_fields)
  return cfg
