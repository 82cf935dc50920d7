"""Tests for experiment.layout: the layout, stage discovery, logs and missing-input errors."""

import os

import numpy as np
import pytest

from experiments.configs import simple2d
from mpnet_jax.experiment import layout, variants


def test_layout_paths(tmp_path):
  wd = str(tmp_path)
  assert layout.checkpoint_dir(wd, "pnet") == os.path.join(wd, "checkpoints", "pnet")
  assert layout.log_path(wd, "meta_maml") == os.path.join(wd, "logs", "meta_maml.jsonl")
  assert layout.encodings_path(wd) == os.path.join(wd, "dataset", "encodings.npz")
  assert layout.results_path(wd, "x.md") == os.path.join(wd, "results", "x.md")
  assert os.path.isdir(os.path.join(wd, "results"))


def test_meta_variants_are_read_from_stage_folders(tmp_path):
  names = ("pnet", "meta_fomaml", "meta_maml_msl", "meta_fomaml_rnet", "meta_anil", "meta_x_y_z")
  for name in names:
    os.makedirs(tmp_path / "checkpoints" / name)
  assert layout.meta_variants(str(tmp_path)) == [
    variants.MetaVariant("fomaml"),
    variants.MetaVariant("fomaml", "rnet"),
    variants.MetaVariant("maml", "analytic", True),
  ]
  assert layout.meta_variants(str(tmp_path / "empty")) == []


def test_logs_append_read_and_truncate(tmp_path):
  wd = str(tmp_path)
  os.makedirs(tmp_path / "logs")
  assert layout.read_log(wd, "toy") == []
  for epoch in range(4):
    layout.append_log(wd, "toy", {"epoch": epoch, "loss": float(epoch)})
  layout.truncate_log(wd, "toy", 2)
  assert [r["epoch"] for r in layout.read_log(wd, "toy")] == [0, 1, 2]


def test_a_torn_last_log_line_is_dropped_and_a_damaged_one_is_an_error(tmp_path):
  wd = str(tmp_path)
  os.makedirs(tmp_path / "logs")
  for epoch in range(3):
    layout.append_log(wd, "toy", {"epoch": epoch, "loss": float(epoch)})
  path = layout.log_path(wd, "toy")
  with open(path, "a") as f:
    f.write('{"epoch": 3, "lo')  # A run killed while writing its last line.
  assert [r["epoch"] for r in layout.read_log(wd, "toy")] == [0, 1, 2]
  layout.truncate_log(wd, "toy", 2)  # What resume does: the log is clean again.
  with open(path) as f:
    assert f.read().count("\n") == 3
  layout.append_log(wd, "toy", {"epoch": 3, "loss": 3.0})
  assert [r["epoch"] for r in layout.read_log(wd, "toy")] == [0, 1, 2, 3]
  with open(path) as f:
    lines = f.readlines()
  lines[1] = "not json\n"
  with open(path, "w") as f:
    f.writelines(lines)
  with pytest.raises(ValueError, match="line 2 is not valid JSON"):
    layout.read_log(wd, "toy")


def test_missing_inputs_name_the_mode_to_run(tmp_path):
  cfg = simple2d.get_config("tiny")
  wd = str(tmp_path)
  with pytest.raises(FileNotFoundError, match="--mode=generate"):
    layout.workdir_dataset(cfg, wd)
  with pytest.raises(FileNotFoundError, match="--mode=pretrain_pnet"):
    layout.restore_pnet(cfg, wd)
  with pytest.raises(FileNotFoundError, match="--mode=meta_train"):
    layout.restore_meta_params(cfg, wd, variants.MetaVariant("maml"))
  with pytest.raises(FileNotFoundError, match="--mode=pretrain_enet"):
    layout.load_encodings(wd, np.array([0]))
  assert layout.latest_step(wd, "pnet") is None
  assert not layout.finished(wd, "pnet", 1)
  assert not layout.dataset_complete(wd)


def test_encodings_round_trip_in_the_requested_order(tmp_path):
  os.makedirs(tmp_path / "dataset")
  codes = np.arange(6, dtype=np.float32).reshape(3, 2)
  layout.save_encodings(str(tmp_path), np.array([4, 7, 9]), codes)
  got = layout.load_encodings(str(tmp_path), np.array([9, 4]))
  np.testing.assert_array_equal(got, codes[[2, 0]])
  with pytest.raises(ValueError, match=r"\[5\]"):
    layout.load_encodings(str(tmp_path), np.array([5]))
  codes[2, 1] = np.nan
  layout.save_encodings(str(tmp_path), np.array([4, 7, 9]), codes)
  np.testing.assert_array_equal(layout.load_encodings(str(tmp_path), np.array([4])), codes[:1])
  with pytest.raises(ValueError, match=r"encodings.npz has non-finite.*environments \[9\]"):
    layout.load_encodings(str(tmp_path), np.array([4, 9]))


def test_config_diff_names_each_changed_field_and_ignores_patterns():
  saved = {"a": {"b": (1, 2), "c": 1.0}, "d": "x", "gone": 1}
  now = {"a": {"b": [1, 2], "c": 2.0}, "d": "y", "new": True}
  assert layout.config_diff(saved, now) == [
    "a.c: 1.0 -> 2.0",
    "d: 'x' -> 'y'",
    "gone: 1 -> '<absent>'",
    "new: '<absent>' -> True",
  ]
  assert layout.config_diff(saved, now, ignore=("a.*", "gone", "new")) == ["d: 'x' -> 'y'"]
