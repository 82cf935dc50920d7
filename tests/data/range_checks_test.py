"""The dataset's range checks (`datasets.check_env_arrays` with `declared_ranges`): every array
against what its dataset declares, each refused case naming the file, the environment and the
field; and ENet's encodings against their declared width (`datasets.check_encodings`)."""

import dataclasses
import os
import shutil

import numpy as np
import pytest

from experiments.configs import panda
from mpnet_jax import data
from mpnet_jax.data import datasets
from mpnet_jax.experiment import layout
from mpnet_jax.stages import train
from tests.data.datasets_test import _config, _damage_env, _set
from tests.shared_data import PANDA_MBM


@pytest.fixture(scope="module")
def small(tmp_path_factory):
  """A Simple2D dataset: 2 seen and 1 unseen environments, 3 ENet clouds."""
  directory = tmp_path_factory.mktemp("ranges") / "dataset"
  data.generate_dataset(_config(seen=2, unseen=1, enet=3), directory, progress=False)
  return directory


def _copy(small, tmp_path):
  directory = tmp_path / "ds"
  shutil.copytree(small, directory)
  return directory


def _shift_box(k, to):
  def change(centers):
    centers[k, 1] = to

  return change


def _off_goal(a):
  a[0, -1] = a[0, 0]  # Path 0's last padding waypoint (its paths are shorter than 32) at its start.


@pytest.mark.parametrize(
  "field, change, match",
  [
    # A finite waypoint far outside the [-20, 20] world.
    (
      "paths",
      _set((2, 3, 0), 1e6),
      r"`paths` has 1 waypoint coordinate\(s\) outside the workspace bounds "
      r"\[\[-20, 20\], \[-20, 20\]\].*1e\+06 at index \(2, 3, 0\)",
    ),
    ("paths", _set((0, 0, 1), -20.1), r"`paths` has 1 waypoint.*-20.1 at index \(0, 0, 1\)"),
    ("paths", _off_goal, r"`paths` path 0 has 1 padding waypoint\(s\).*not its goal"),
    ("cloud", _set((5, 1), 1e3), r"`cloud` has 1 coordinate\(s\) outside the workspace"),
    ("cloud", _set((0, 0), -22.5), r"`cloud` has 1 coordinate.*-22.5 at index \(0, 0\)"),
    ("box_sizes", _set((1, 1), 0.0), r"`box_sizes` has 1 size\(s\) <= 0.*\(box 1, axis 1\)"),
    ("box_sizes", _set((2, 0), -5.0), r"`box_sizes` has 1 size\(s\) <= 0, the first -5"),
    ("box_centers", _shift_box(3, 19.0), r"`box_centers` box 3 .* spans \[16.5, 21.5\] on axis 1"),
  ],
)
def test_load_refuses_values_outside_the_declared_ranges(small, tmp_path, field, change, match):
  directory = _copy(small, tmp_path)
  path = _damage_env(directory, 1, **{field: change})
  with pytest.raises(ValueError, match=match) as err:
    data.load_dataset(directory, load_enet=False)
  assert f"{path!r} (environment 1): `{field}`" in str(err.value)
  assert "--mode=generate repairs" in str(err.value)


def test_values_within_the_tolerance_and_margin_load(small, tmp_path):
  directory = _copy(small, tmp_path)
  # 1e-3 of the 40-wide range for a waypoint (float32 rounding on a bound), 5% for a cloud.
  _damage_env(directory, 0, paths=_set((0, 0, 0), 20.03), cloud=_set((0, 1), -21.9))
  ds = data.load_dataset(directory, load_enet=False)
  assert ds.paths[0, 0, 0, 0] == np.float32(20.03) and ds.clouds[0, 0, 1] == np.float32(-21.9)


def test_generate_regenerates_an_out_of_range_file(small, tmp_path):
  directory = _copy(small, tmp_path)
  reference = data.load_dataset(small)
  _damage_env(directory, 2, paths=_set((1, 1, 1), 1e6))
  fixed = data.generate_dataset(_config(seen=2, unseen=1, enet=3), directory, progress=False)
  assert (fixed.num_generated, fixed.num_skipped) == (1, 2)
  np.testing.assert_array_equal(data.load_dataset(directory).paths, reference.paths)


def test_enet_clouds_outside_the_workspace_are_refused_and_regenerated(small, tmp_path):
  directory = _copy(small, tmp_path)
  chunk = directory / "enet" / "clouds_00000.npy"
  clouds = np.load(chunk)
  clouds[2, 9, 1] = 1e4
  np.save(chunk, clouds)
  with pytest.raises(ValueError, match=r"clouds_00000.npy.*`clouds` has 1 coordinate.*\(2, 9, 1\)"):
    data.load_dataset(directory)
  fixed = data.generate_dataset(_config(seen=2, unseen=1, enet=3), directory, progress=False)
  assert fixed.enet_chunks_generated == 1
  np.testing.assert_array_equal(
    data.load_dataset(directory).enet_clouds, np.load(small / "enet" / "clouds_00000.npy")
  )


def test_save_refuses_what_is_outside_the_declared_ranges(small, tmp_path):
  ds = data.load_dataset(small, load_enet=False)
  paths = ds.paths.copy()
  paths[1, 0, 1, 0] = 1e6
  with pytest.raises(ValueError, match=r"env_000001.npz' \(environment 1\): `paths` has 1 way"):
    data.save_dataset(dataclasses.replace(ds, paths=paths), tmp_path / "bad")
  # Waypoints of another dimension than the bounds are refused too.
  wide = dataclasses.replace(ds, bounds=np.array([[-20.0, 20.0]] * 3))
  with pytest.raises(ValueError, match=r"`cloud` has shape \(1400, 2\), with 2 coordinates; "):
    data.save_dataset(wide, tmp_path / "wide")


def test_declared_ranges():
  bounds = [[-20.0, 20.0], [-10.0, 10.0]]
  ranges = datasets.declared_ranges(bounds, {"env": "simple2d"})
  np.testing.assert_array_equal(ranges.workspace, bounds)
  np.testing.assert_array_equal(ranges.configuration, bounds)
  with pytest.raises(ValueError, match="low < high"):
    datasets.declared_ranges([[1.0, -1.0]], {})
  with pytest.raises(ValueError, match="joint limits.*cannot be read"):
    datasets.declared_ranges(bounds, {"robot": "panda", "data": {"mbm_dir": "/nonexistent"}})


@pytest.mark.skipif(
  not os.path.isfile(os.path.join(PANDA_MBM, "problems.tar.bz2")),
  reason=f"MotionBenchMaker's problems are not in {PANDA_MBM}",
)
def test_panda_waypoints_within_the_joint_limits(tmp_path):
  config = panda.get_config("tiny")
  d = config.data
  d.mbm_dir = PANDA_MBM
  d.num_seen_envs, d.num_unseen_envs = 1, 0
  d.num_train_paths, d.num_val_paths, d.num_test_paths = 2, 0, 0
  d.expert_time, d.cloud_size, d.num_workers = 2.0, 64, 1
  directory = tmp_path / "dataset"
  data.generate_dataset(config, directory, progress=False)
  ds = data.load_dataset(directory)
  ranges = datasets.declared_ranges(ds.bounds, ds.config)
  assert ranges.configuration.shape == (7, 2) and ranges.workspace.shape == (3, 2)
  # Joint 4's limits are [-3.14, 0.087]: 0.5 would pass a check against the workspace
  # bounds, not against the joint's limits.
  path = _damage_env(directory, 0, paths=_set((1, 0, 3), 0.5))
  with pytest.raises(ValueError, match=r"`paths` has 1 waypoint.*the Panda's joint limits") as err:
    data.load_dataset(directory)
  assert f"{path!r} (environment 0): `paths`" in str(err.value)
  assert "0.5 at index (1, 0, 3)" in str(err.value)


def test_encodings_of_another_width_or_count_are_refused(tmp_path):
  workdir = str(tmp_path)
  os.makedirs(layout.dataset_dir(workdir))
  config = _config(seen=2, unseen=1, enet=3)
  ids = np.arange(3)
  layout.save_encodings(workdir, ids, np.zeros((3, config.enet.latent)))
  np.testing.assert_array_equal(train.load_encodings(config, workdir, ids), 0)
  layout.save_encodings(workdir, ids, np.zeros((3, 5)))
  with pytest.raises(ValueError) as err:
    train.load_encodings(config, workdir, ids[1:])
  assert str(err.value).startswith(
    f"{layout.encodings_path(workdir)!r}: `encodings` of environments [1, 2] have width 5; "
    f"expected the declared width {config.enet.latent} (config.enet.latent)"
  )
  with pytest.raises(ValueError, match=r"`encodings` of environments \[0, 1\] have shape \(3, 5\)"):
    datasets.check_encodings(np.zeros((3, 5)), path="e.npz", env_ids=ids[:2], width=5)
  with pytest.raises(ValueError, match=r"`encodings` of environment\(s\) \[2\] are not finite"):
    datasets.check_encodings(np.array([[0.0], [1.0], [np.nan]]), path="e.npz", env_ids=ids, width=1)
