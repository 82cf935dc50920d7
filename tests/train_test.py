"""Tests for mpnet_jax.train: the generic `fit` loop, resume, and the stages' input errors.

End-to-end meta-training runs (which also go through `fit`) are in
`meta_training_test.py`; the config-to-objects pieces are in `problems_test.py`.
"""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mpnet_jax import models, problems, train
from mpnet_jax import workdir as workdir_lib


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


def test_fit_skips_and_counts_non_finite_steps_and_stops_when_all_are(tmp_path):
  state, step, (x, y), eval_fn = _regression_setup()
  bad_x = x.copy()
  bad_x[:16] = np.nan  # The first of the four batches of 16 is poisoned.
  batches = lambda epoch: jax.tree_util.tree_map(
    lambda a: jnp.asarray(a).reshape(4, 16, *a.shape[1:]), (bad_x, y)
  )
  out = train.fit(
    step,
    batches,
    eval_fn,
    stage="nan",
    workdir=str(tmp_path / "a"),
    state=state,
    num_epochs=2,
    progress=False,
  )
  log = workdir_lib.read_log(str(tmp_path / "a"), "nan")
  assert [r.get("skipped_steps") for r in log[1:]] == [1, 1]
  assert np.isfinite(log[-1]["train_loss"]) and log[-1]["val_loss"] < log[0]["val_loss"]
  assert all(bool(jnp.all(jnp.isfinite(p))) for p in jax.tree_util.tree_leaves(out.params))
  # Every step non-finite: a clear error, and nothing saved for the epoch.
  all_bad = lambda epoch: jax.tree_util.tree_map(
    lambda a: jnp.full((4, 16, *a.shape[1:]), jnp.nan), (x, y)
  )
  with pytest.raises(FloatingPointError, match="every one of the 4 steps of epoch 1"):
    train.fit(
      step,
      all_bad,
      eval_fn,
      stage="nan",
      workdir=str(tmp_path / "b"),
      state=state,
      num_epochs=2,
      progress=False,
    )
  assert workdir_lib.latest_step(str(tmp_path / "b"), "nan") is None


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
