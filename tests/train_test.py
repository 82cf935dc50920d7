"""Tests for mpnet_jax.train: samples, optimisers, resume, errors."""

import json
import os

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest

from mpnet_jax import models, train


def test_pnet_samples_hand_values():
  enc = np.array([[1.0], [2.0]])
  paths = np.zeros((2, 2, 4, 2))
  paths[0, 0, :3] = [[0, 0], [1, 0], [2, 0]]  # 3 waypoints -> 2 transitions
  paths[0, 1, :2] = [[5, 5], [6, 6]]  # 2 waypoints -> 1 transition
  paths[1, 0, :4] = [[0, 1], [0, 2], [0, 3], [0, 4]]  # 3 transitions
  lengths = np.array([[3, 2], [4, 0]])  # path (1, 1) is absent
  inputs, targets = train.pnet_samples(enc, paths, lengths)
  assert inputs.shape == (6, 1 + 4) and targets.shape == (6, 2)
  np.testing.assert_array_equal(inputs[0], [1, 0, 0, 2, 0])
  np.testing.assert_array_equal(targets[0], [1, 0])
  np.testing.assert_array_equal(inputs[1], [1, 1, 0, 2, 0])
  np.testing.assert_array_equal(inputs[2], [1, 5, 5, 6, 6])
  np.testing.assert_array_equal(inputs[5], [2, 0, 3, 0, 4])
  np.testing.assert_array_equal(targets[5], [0, 4])
  with pytest.raises(ValueError, match="encodings"):
    train.pnet_samples(enc[:1], paths, lengths)


def test_make_optimizer_choices_and_error():
  cfg = ml_collections.ConfigDict({"optimizer": "adam", "learning_rate": 0.1, "clipnorm": 1.0})
  tx = train.make_optimizer(cfg)
  g = {"w": jnp.array([30.0, 40.0])}
  updates, _ = tx.update(g, tx.init(g))
  assert np.all(np.isfinite(np.asarray(updates["w"])))
  cfg.optimizer = "lamb2"
  with pytest.raises(ValueError, match="optimizer"):
    train.make_optimizer(cfg)


def _regression_setup(seed=0):
  pnet = models.PNet(out_dim=2, hidden=(16,), num_dropout_layers=1, dropout_rate=0.1)
  tx = optax.adam(5e-2)
  params = pnet.init(jax.random.PRNGKey(seed), jnp.zeros((1, 5)))["params"]
  state = train.TrainState(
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
  kw = dict(
    stage="toy",
    train_step=step,
    train_data=data,
    eval_fn=eval_fn,
    batch_size=16,
    seed=3,
    progress=False,
  )
  full = train.fit(workdir=str(tmp_path / "a"), state=state, num_epochs=6, **kw)
  # Interrupted: 3 epochs, then a new process-like call continues to 6.
  train.fit(workdir=str(tmp_path / "b"), state=state, num_epochs=3, **kw)
  resumed = train.fit(workdir=str(tmp_path / "b"), state=state, num_epochs=6, **kw)
  assert int(resumed.step) == int(full.step) == 6 * 4
  for a, b in zip(
    jax.tree_util.tree_leaves(full.params), jax.tree_util.tree_leaves(resumed.params), strict=True
  ):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  log = train.read_log(str(tmp_path / "b"), "toy")
  assert [r["epoch"] for r in log] == list(range(7))
  assert log[-1]["val_loss"] < 0.5 * log[0]["val_loss"]
  assert os.path.exists(tmp_path / "b" / "plots" / "toy_curve.png")


def test_fit_ignores_half_written_checkpoint_and_stale_log(tmp_path):
  state, step, data, eval_fn = _regression_setup()
  kw = dict(
    stage="toy",
    train_step=step,
    train_data=data,
    eval_fn=eval_fn,
    batch_size=16,
    seed=3,
    progress=False,
    workdir=str(tmp_path),
  )
  train.fit(state=state, num_epochs=2, **kw)
  ckpt_dir = tmp_path / "checkpoints" / "toy"
  # A run killed while writing epoch 3: a temporary folder and a logged line.
  (ckpt_dir / "3.orbax-checkpoint-tmp").mkdir()
  (ckpt_dir / "3.orbax-checkpoint-tmp" / "junk").write_text("partial")
  with open(tmp_path / "logs" / "toy.jsonl", "a") as f:
    f.write(json.dumps({"epoch": 3, "train_loss": 123.0}) + "\n")
  out = train.fit(state=state, num_epochs=3, **kw)
  assert int(out.epoch) == 3
  epochs = [r["epoch"] for r in train.read_log(str(tmp_path), "toy")]
  assert epochs == [0, 1, 2, 3]
  assert all(r.get("train_loss") != 123.0 for r in train.read_log(str(tmp_path), "toy"))


def test_restore_into_other_shape_names_the_leaf(tmp_path):
  state, step, data, eval_fn = _regression_setup()
  train.fit(
    stage="pnet",
    workdir=str(tmp_path),
    state=state,
    train_step=step,
    train_data=data,
    eval_fn=None,
    num_epochs=1,
    batch_size=16,
    seed=0,
    progress=False,
  )
  other = models.PNet(out_dim=2, hidden=(9,), num_dropout_layers=1)
  params = other.init(jax.random.PRNGKey(0), jnp.zeros((1, 5)))["params"]
  tx = optax.adam(1e-2)
  target = train.TrainState(
    params,
    tx.init(params),
    jnp.zeros((), jnp.int32),
    jnp.zeros((), jnp.int32),
    jax.random.PRNGKey(1),
  )
  with pytest.raises(ValueError, match="dense_0"):
    train.restore_params(str(tmp_path), "pnet", target)
  with pytest.raises(FileNotFoundError, match="pretrain_enet"):
    train.restore_params(str(tmp_path), "enet", target)


def test_stage_errors_name_missing_inputs(tmp_path):
  from experiments.configs import simple2d

  cfg = simple2d.get_config("tiny")
  with pytest.raises(FileNotFoundError, match="generate"):
    train.pretrain_pnet(cfg, str(tmp_path))
  with pytest.raises(FileNotFoundError, match="pretrain_enet"):
    train.load_encodings(str(tmp_path), np.array([0]))
