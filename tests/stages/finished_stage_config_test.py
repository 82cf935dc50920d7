"""A finished training stage rerun with another config (`train.fit`, `train.finished_stage`,
`pipeline.run_all`): refused naming the fields, kept as trained with `--allow_config_change`,
free fields and more epochs as for a resume; `--mode=all` refuses a finished stage whose
upstream trains in the run."""

import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from experiments.configs import simple2d
from mpnet_jax import data
from mpnet_jax.experiment import layout
from mpnet_jax.stages import pipeline, train
from tests.stages.train_test import _regression_setup

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _toy(tmp_path):
  """`run(config, epochs, **fit_kw)`: `fit` of the toy regression in `tmp_path`, stage 'toy'."""
  state, step, arrays, eval_fn = _regression_setup()
  batches = train.shuffled_batches(arrays, 16, 3)

  def run(config, epochs, **kw):
    return train.fit(
      step,
      batches,
      eval_fn,
      stage="toy",
      workdir=str(tmp_path),
      state=state,
      num_epochs=epochs,
      metadata={"config": config, "stage": "toy"},
      progress=False,
      **kw,
    )

  return run


def _config(lr=0.1, **extra):
  return {"seed": 0, "toy": {"learning_rate": lr, "epochs": 2}, "eval": {"n": 1}, **extra}


def _assert_same_params(a, b):
  for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_finished_stage_refuses_a_changed_learning_rate_unless_allowed(tmp_path):
  run = _toy(tmp_path)
  finished = run(_config(0.1), 2)
  log = layout.read_log(str(tmp_path), "toy")
  with pytest.raises(ValueError) as err:
    run(_config(0.3), 2)
  message = str(err.value)
  assert "Stage 'toy' is finished (epoch 2 in" in message
  assert "1 field(s) differ (saved -> now):\n  toy.learning_rate: 0.1 -> 0.3\n" in message
  assert "--allow_config_change" in message
  # Nothing was trained or logged.
  assert layout.latest_step(str(tmp_path), "toy") == 2
  assert layout.read_log(str(tmp_path), "toy") == log
  # Allowed (explicitly or by the launcher's context), the finished model is kept as
  # trained, as a resume keeps its checkpoint: no epoch is redone or saved.
  for kw in ({"allow_config_change": True}, {}):  # The argument wins over the context.
    with train.config_changes_allowed(not kw):
      kept = run(_config(0.3), 2, **kw)
    assert int(kept.epoch) == 2 and int(kept.step) == int(finished.step)
    _assert_same_params(kept.params, finished.params)
    assert layout.checkpointer(str(tmp_path), "toy").all_steps() == [1, 2]
    saved = layout.checkpointer(str(tmp_path), "toy").restore_metadata(2)
    assert saved["config"]["toy"]["learning_rate"] == 0.1
    assert layout.read_log(str(tmp_path), "toy") == log


def test_free_fields_return_the_finished_model_and_more_epochs_resume(tmp_path):
  run = _toy(tmp_path)
  finished = run(_config(0.1), 2)
  # Fields that change no result (RESUMABLE_FIELDS) may differ without the flag.
  free = _config(0.1, data={"num_workers": 7})
  free["eval"]["n"] = 5
  free["toy"]["checkpoint_every"] = 3
  _assert_same_params(run(free, 2).params, finished.params)
  # More epochs resume from the finished checkpoint ...
  more = run(_config(0.1), 3)
  assert int(more.epoch) == 3
  assert layout.checkpointer(str(tmp_path), "toy").restore_metadata(3)["start_epoch"] == 2
  # ... and with a changed field only when allowed, then with the new value.
  with pytest.raises(ValueError, match=r"resumes from epoch 3.*\n  toy.learning_rate: 0.1 -> 0.3"):
    run(_config(0.3), 4)
  assert int(run(_config(0.3), 4, allow_config_change=True).epoch) == 4
  saved = layout.checkpointer(str(tmp_path), "toy").restore_metadata(4)
  assert saved["config"]["toy"]["learning_rate"] == 0.3 and saved["start_epoch"] == 3


def test_pretraining_stages_ignore_the_sections_they_never_read():
  saved = simple2d.get_config("tiny").to_dict()
  later = simple2d.get_config("tiny")
  later.meta.inner_steps, later.adapt.alpha, later.rollout.num_steps = 9, 0.5, 3
  later.pnet.learning_rate, later.cnet.learning_rate = 0.5, 0.5
  assert train.config_changes(saved, later.to_dict(), stage="enet") == []
  assert train.config_changes(saved, later.to_dict(), stage="pnet") == [
    "pnet.learning_rate: 0.002 -> 0.5"
  ]
  assert train.config_changes(saved, later.to_dict(), stage="cnet") == [
    "cnet.learning_rate: 0.001 -> 0.5"
  ]
  # What ENet reads reaches every stage trained from its encodings, and the meta stages
  # compare every field.
  upstream = simple2d.get_config("tiny")
  upstream.enet.learning_rate = 0.3
  for stage in ("enet", "pnet", "cnet", "meta_fomaml"):
    assert train.config_changes(saved, upstream.to_dict(), stage=stage) == [
      "enet.learning_rate: 0.01 -> 0.3"
    ], stage
  assert len(train.config_changes(saved, later.to_dict(), stage="meta_fomaml")) == 5


# ---------------------------------------------------------------------------
# The real stages, the launcher and `--mode=all`.
# ---------------------------------------------------------------------------


def _stage_config(lr=0.1):
  config = simple2d.get_config("tiny")
  d = config.data
  d.num_seen_envs, d.num_unseen_envs, d.num_enet_clouds, d.num_workers = 2, 1, 3, 1
  d.num_train_paths, d.num_val_paths, d.num_test_paths = 4, 2, 2
  d.num_unseen_val_paths, d.num_unseen_test_paths = 2, 2
  config.enet.update(epochs=2, checkpoint_every=1, learning_rate=lr)
  config.pnet.update(epochs=2, checkpoint_every=1)
  return config


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
  """A workdir with ENet and PNet finished at `enet.learning_rate` 0.1."""
  workdir = str(tmp_path_factory.mktemp("finished"))
  config = _stage_config()
  data.generate_dataset(config, layout.dataset_dir(workdir), progress=False)
  train.pretrain_enet(config, workdir)
  train.pretrain_pnet(config, workdir)
  return workdir


def test_pretrain_enet_refuses_a_changed_learning_rate(trained):
  before = layout.read_log(trained, "enet")
  with pytest.raises(ValueError, match=r"is finished.*\n  enet.learning_rate: 0.1 -> 0.3\n"):
    train.pretrain_enet(_stage_config(0.3), trained)
  assert layout.read_log(trained, "enet") == before
  # PNet, trained from ENet's encodings, is refused too; a PNet-only field is not.
  with pytest.raises(
    ValueError, match=r"(?s)Stage 'pnet' is finished.*enet.learning_rate: 0.1 -> 0.3"
  ):
    train.finished_stage(_stage_config(0.3), trained, "pnet", 2)
  other = _stage_config()
  other.meta.inner_steps = 7
  assert train.finished_stage(other, trained, "pnet", 2)
  assert not train.finished_stage(other, trained, "pnet", 3)  # Epochs left: `fit` checks.
  assert train.finished_stage(_stage_config(0.3), trained, "enet", 2, allow=True)


def test_launcher_exits_non_zero_unless_allowed_and_then_keeps_the_model(trained):
  cmd = [
    sys.executable,
    "-m",
    "experiments.main",
    "--config=experiments/configs/simple2d.py:tiny",
    f"--workdir={trained}",
    "--mode=pretrain_enet",
  ]
  cmd += [f"--config.{k}" for k in _LAUNCH_FIELDS] + ["--config.enet.learning_rate=0.3"]
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  refused = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
  assert refused.returncode == 1, refused.stderr[-3000:]
  assert "1 field(s) differ (saved -> now):\n  enet.learning_rate: 0.1 -> 0.3" in refused.stderr
  codes = np.load(layout.encodings_path(trained))["encodings"]
  kept = subprocess.run(
    cmd + ["--allow_config_change"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
  )
  assert kept.returncode == 0, kept.stderr[-3000:]
  assert "kept as trained" in kept.stderr
  assert layout.checkpointer(trained, "enet").all_steps() == [1, 2]
  np.testing.assert_array_equal(np.load(layout.encodings_path(trained))["encodings"], codes)


# The launcher's overrides giving `_stage_config()`.
_LAUNCH_FIELDS = (
  "data.num_seen_envs=2",
  "data.num_unseen_envs=1",
  "data.num_enet_clouds=3",
  "data.num_workers=1",
  "data.num_train_paths=4",
  "data.num_val_paths=2",
  "data.num_test_paths=2",
  "data.num_unseen_val_paths=2",
  "data.num_unseen_test_paths=2",
  "enet.epochs=2",
  "enet.checkpoint_every=1",
  "pnet.epochs=2",
  "pnet.checkpoint_every=1",
)


def test_run_all_refuses_a_finished_stage_with_another_config(trained):
  logs = []
  with pytest.raises(
    ValueError, match=r"(?s)Stage 'enet' is finished.*enet.learning_rate: 0.1 -> 0.3"
  ):
    pipeline.run_all(_stage_config(0.3), trained, log=logs.append)
  assert logs == ["[all] generate: outputs exist, skipped"]


def test_run_all_refuses_a_finished_stage_whose_upstream_trains(trained):
  more = _stage_config()
  more.enet.epochs = 3  # ENet trains on; PNet was trained on its old encodings.
  with pytest.raises(ValueError) as err:
    pipeline.run_all(more, trained, log=lambda line: None)
  message = str(err.value)
  assert "[all] pretrain_pnet: its checkpoint in" in message
  assert "starts from pretrain_enet's model, which trains in this run" in message
  assert "(checkpoint at epoch 2 of 3 epochs)" in message
  assert layout.latest_step(trained, "enet") == 2  # Refused before anything trained.
  # Without a finished downstream stage, nothing is refused.
  training = [("pretrain_enet", "enet", 3, ()), ("pretrain_pnet", "pnet", 3, ("enet",))]
  pipeline.check_dependencies(trained, training)
  pipeline.check_dependencies(trained, [("pretrain_enet", "enet", 2, ()), *training[1:]])
