"""Tests for experiment.preflight: config ranges and a writable workdir, also via the launcher."""

import os
import subprocess
import sys

import pytest

from experiments.configs import complex3d, simple2d
from mpnet_jax.experiment import preflight
from tests.shared_data import MPNET_SIMPLE2D

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# MPNet's Simple2D layout files (see tests/data/environments_test.py).
SHARED = MPNET_SIMPLE2D


@pytest.mark.parametrize("module", [simple2d, complex3d])
@pytest.mark.parametrize("variant", ["tiny", "small", "paper"])
def test_shipped_configs_pass(module, variant):
  preflight.check_config(module.get_config(variant))


@pytest.mark.parametrize(
  "field, value, message",
  [
    ("pnet.epochs", -1, "config.pnet.epochs must be an int >= 0, got -1"),
    ("enet.epochs", -5, "config.enet.epochs must be an int >= 0, got -5"),
    ("pnet.learning_rate", -1e-3, "config.pnet.learning_rate must be a finite number > 0"),
    ("cnet.learning_rate", 0.0, "config.cnet.learning_rate must be a finite number > 0, got 0.0"),
    ("adapt.alpha", float("nan"), "config.adapt.alpha must be a finite number > 0, got nan"),
    ("meta.rho", -1.0, "config.meta.rho must be a finite number >= 0, got -1.0"),
    ("adapt.rhos", (1.0, -0.5), "config.adapt.rhos must hold finite numbers >= 0"),
    ("pnet.batch_size", 0, "config.pnet.batch_size must be an int >= 1, got 0"),
    ("enet.batch_size", True, "config.enet.batch_size must be an int >= 1, got True"),
    ("data.num_train_paths", 0, "config.data.num_train_paths must be an int >= 1, got 0"),
    ("data.num_seen_envs", 0, "config.data.num_seen_envs must be an int >= 1, got 0"),
    ("rollout.num_points", 1, "config.rollout.num_points must be an int >= 2, got 1"),
    ("rollout.merge_fraction", 1.5, "config.rollout.merge_fraction must be a finite number in"),
    ("pnet.dropout_rate", 1.0, "config.pnet.dropout_rate must be a number in [0, 1), got 1.0"),
    ("planner.classical_time", -1.0, "config.planner.classical_time must be a finite number > 0"),
  ],
)
def test_out_of_range_values_are_named(field, value, message):
  config = simple2d.get_config("tiny")
  section, name = field.split(".")
  with config.unlocked():
    config[section][name] = value
  with pytest.raises(ValueError, match="1 config value") as err:
    preflight.check_config(config)
  assert message in str(err.value)


def test_every_bad_field_is_listed_and_meta_is_checked_by_problems():
  config = simple2d.get_config("tiny")
  config.pnet.epochs, config.enet.learning_rate, config.meta.rho = -3, -1.0, -2.0
  with pytest.raises(ValueError, match="3 config value") as err:
    preflight.check_config(config)
  for field in ("pnet.epochs", "enet.learning_rate", "meta.rho"):
    assert f"\n  config.{field} must be" in str(err.value)
  config = simple2d.get_config("tiny")
  config.meta.steps_per_epoch = 0  # problems.check_meta_config's field.
  with pytest.raises(ValueError, match=r"config.meta.steps_per_epoch must be an int >= 1, got 0"):
    preflight.check_config(config)
  # A partial config is checked where it has fields.
  preflight.check_config({"pnet": {"epochs": 1}})
  with pytest.raises(ValueError, match="config.pnet.epochs"):
    preflight.check_config({"pnet": {"epochs": -1}})


def test_mpnet_layouts_must_be_a_folder_of_valid_files(tmp_path):
  config = simple2d.get_config("tiny")
  assert config.data.mpnet_layouts == ""  # Off: the project's generated layouts.
  config.data.mpnet_layouts = str(tmp_path / "nowhere")
  with pytest.raises(ValueError, match="1 config value") as err:
    preflight.check_config(config)
  assert f"config.data.mpnet_layouts is '{tmp_path / 'nowhere'}', which is not an existing" in (
    str(err.value)
  )
  (tmp_path / "file").write_text("x")
  config.data.mpnet_layouts = str(tmp_path / "file")
  with pytest.raises(ValueError, match="config.data.mpnet_layouts is .*not an existing folder"):
    preflight.check_config(config)
  config.data.mpnet_layouts = str(tmp_path)
  with pytest.raises(ValueError, match=r"config.data.mpnet_layouts: .*obs\.dat' does not exist"):
    preflight.check_config(config)
  if os.path.isdir(SHARED):
    config.data.mpnet_layouts = SHARED
    preflight.check_config(config)
    config = complex3d.get_config("tiny")
    config.data.mpnet_layouts = SHARED
    with pytest.raises(ValueError, match="world 'complex3d' takes no layouts"):
      preflight.check_config(config)


def test_workdir_is_created_and_a_non_creatable_one_is_refused(tmp_path):
  wd = tmp_path / "new" / "wd"
  preflight.check_workdir(str(wd))
  assert wd.is_dir() and not os.listdir(wd)  # The probe file is gone.
  (tmp_path / "file").write_text("x")
  with pytest.raises(ValueError, match=r"--workdir '.*file' is a file"):
    preflight.check_workdir(str(tmp_path / "file"))
  with pytest.raises(ValueError, match=r"--workdir '.*file/wd' cannot be created"):
    preflight.check_workdir(str(tmp_path / "file" / "wd"))


def test_read_only_workdir_or_subfolder_is_refused(tmp_path, monkeypatch):
  # Read-only folders, faulted at the probe's write (chmod does not stop root, and CI runs
  # as root): `mkstemp` in a listed folder raises what a read-only folder raises.
  mkstemp, read_only, probed = preflight.tempfile.mkstemp, set(), []

  def faulty_mkstemp(*args, dir=None, **kwargs):
    probed.append(os.path.realpath(dir))
    if os.path.realpath(dir) in read_only:
      raise PermissionError(13, "Permission denied", dir)
    return mkstemp(*args, dir=dir, **kwargs)

  monkeypatch.setattr(preflight.tempfile, "mkstemp", faulty_mkstemp)
  wd = tmp_path / "wd"
  (wd / "checkpoints").mkdir(parents=True)
  (wd / "not_a_stage_folder").mkdir()
  preflight.check_workdir(str(wd))  # Writable: passes, and leaves no probe file behind.
  assert sorted(os.listdir(wd)) == ["checkpoints", "not_a_stage_folder"]
  assert not os.listdir(wd / "checkpoints")
  assert os.path.realpath(wd / "checkpoints") in probed  # Existing sub-folders are probed.
  read_only.add(os.path.realpath(wd / "checkpoints"))
  with pytest.raises(ValueError, match=r"is not writable: cannot write into '.*checkpoints'"):
    preflight.check_workdir(str(wd))
  read_only.add(os.path.realpath(wd))
  match = r"--workdir '.*wd' is not writable: cannot write into '.*wd'"
  with pytest.raises(ValueError, match=match):
    preflight.check_workdir(str(wd))
  read_only.clear()
  preflight.check_workdir(str(wd))  # Writable again.


def test_unwritable_folder_message(tmp_path, monkeypatch):
  # What a read-only folder does to the probe (also where chmod cannot block root).
  def refuse(**kwargs):
    raise PermissionError(13, "Permission denied")

  monkeypatch.setattr(preflight.tempfile, "mkstemp", refuse)
  with pytest.raises(ValueError, match=r"is not writable: cannot write into .*Permission denied"):
    preflight.check_workdir(str(tmp_path))


def _launch(*args):
  cmd = [sys.executable, "-m", "experiments.main", "--config=experiments/configs/simple2d.py:tiny"]
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  return subprocess.run(
    [*cmd, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
  )


def test_launcher_refuses_before_any_work(tmp_path):
  wd = tmp_path / "wd"
  proc = _launch(f"--workdir={wd}", "--mode=generate", "--config.pnet.epochs=-1")
  assert proc.returncode == 1
  assert "config.pnet.epochs must be an int >= 0, got -1" in proc.stderr
  assert not wd.exists()  # Nothing was generated, not even the folder.
  (tmp_path / "file").write_text("x")
  proc = _launch(f"--workdir={tmp_path / 'file' / 'wd'}", "--mode=generate")
  assert proc.returncode == 1
  assert "file/wd' cannot be created" in proc.stderr
  proc = _launch(f"--workdir={wd}", "--mode=generate", f"--config.data.mpnet_layouts={wd}_x")
  assert proc.returncode == 1
  assert "config.data.mpnet_layouts is" in proc.stderr and "not an existing folder" in proc.stderr
  assert not wd.exists()
