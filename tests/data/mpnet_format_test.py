"""Tests of MPNet's raw file format: readers, writers, folders, bad files."""

import os

import numpy as np
import pytest

from mpnet_jax import data
from mpnet_jax.data import mpnet_format


def test_path_round_trip_is_raw_float64(tmp_path):
  points = np.array([[1.5, -2.25, 3.0], [0.1, 0.2, 0.3], [-19.9, 19.9, 0.0]])
  name = tmp_path / "e0" / "path0.dat"
  data.write_mpnet_path(name, points)
  # Independent reference: the raw bytes are MPNet's layout.
  assert os.path.getsize(name) == 9 * 8
  np.testing.assert_array_equal(np.fromfile(name), points.reshape(-1))
  back = data.read_mpnet_path(name, 3)
  assert back.shape == (3, 3) and back.dtype == np.float64
  np.testing.assert_array_equal(back, points)
  assert not [f for f in os.listdir(tmp_path / "e0") if "tmp" in f]


def test_cloud_reader_matches_fromfile(tmp_path):
  rng = np.random.default_rng(0)
  cloud = rng.uniform(-20, 20, size=(1400, 2))
  name = tmp_path / "obc0.dat"
  cloud.tofile(name)  # Written the way MPNet's scripts do.
  got = data.read_mpnet_cloud(name, 2)
  assert got.shape == (1400, 2) and got.dtype == np.float32
  np.testing.assert_array_equal(got, cloud.astype(np.float32))
  np.testing.assert_array_equal(data.read_mpnet_cloud(name, 2, num_points=1400), got)
  data.write_mpnet_cloud(tmp_path / "copy.dat", got)
  np.testing.assert_array_equal(np.fromfile(tmp_path / "copy.dat").reshape(-1, 2), got)


def test_truncated_file_names_file_and_size(tmp_path):
  name = tmp_path / "obc3.dat"
  np.zeros(10).tofile(name)
  with open(name, "ab") as f:
    f.write(b"\x00\x01\x02")  # 83 bytes: not whole float64s.
  with pytest.raises(ValueError, match=r"obc3\.dat.*83 bytes"):
    data.read_mpnet_cloud(name, 2)


def test_wrong_dimension_names_file(tmp_path):
  name = tmp_path / "path7.dat"
  np.zeros(7).tofile(name)
  with pytest.raises(ValueError, match=r"path7\.dat.*7 float64 values.*dim=2"):
    data.read_mpnet_path(name, 2)
  with pytest.raises(ValueError, match=r"path7\.dat.*7 float64 values.*dim=3"):
    data.read_mpnet_path(name, 3)
  np.testing.assert_array_equal(data.read_mpnet_path(name, 7), np.zeros((1, 7)))


def test_wrong_cloud_size_empty_and_missing(tmp_path):
  name = tmp_path / "obc1.dat"
  np.zeros((1399, 2)).tofile(name)
  with pytest.raises(ValueError, match=r"obc1\.dat.*1399 points.*expected 1400"):
    data.read_mpnet_cloud(name, 2, num_points=1400)
  empty = tmp_path / "obc2.dat"
  empty.write_bytes(b"")
  with pytest.raises(ValueError, match=r"obc2\.dat.*empty"):
    data.read_mpnet_cloud(empty, 2)
  with pytest.raises(ValueError, match=r"nothere\.dat.*does not exist"):
    data.read_mpnet_path(tmp_path / "nothere.dat", 2)
  with pytest.raises(ValueError, match="dim"):
    data.read_mpnet_path(name, 0)
  with pytest.raises(ValueError, match=r"shape \[N>0, D>0\]"):
    data.write_mpnet_path(tmp_path / "bad.dat", np.zeros((0, 2)))


def _write_folder(root, num_envs, num_paths, dim=2, seed=0):
  """Writes an MPNet-style folder with plain NumPy; returns what was written."""
  rng = np.random.default_rng(seed)
  clouds, paths = [], []
  os.makedirs(root / "obs_cloud")
  for i in range(num_envs):
    cloud = rng.uniform(-20, 20, size=(30, dim))
    cloud.tofile(root / "obs_cloud" / f"obc{i}.dat")
    clouds.append(cloud)
    os.makedirs(root / f"e{i}")
    env_paths = []
    for j in range(num_paths):
      path = rng.uniform(-20, 20, size=(int(rng.integers(2, 6)), dim))
      path.tofile(root / f"e{i}" / f"path{j}.dat")
      env_paths.append(path)
    paths.append(env_paths)
  return clouds, paths


def test_read_mpnet_folder_layout(tmp_path):
  clouds, paths = _write_folder(tmp_path, num_envs=3, num_paths=6)
  ds = data.read_mpnet_folder(
    tmp_path,
    2,
    seen_envs=[0, 1],
    unseen_envs=[2],
    num_train_paths=3,
    num_val_paths=1,
    num_test_paths=2,
    num_unseen_val_paths=2,
    num_unseen_test_paths=3,
  )
  assert ds.box_centers is None and ds.box_sizes is None
  assert ds.clouds.shape == (3, 30, 2) and ds.clouds.dtype == np.float32
  width = max(len(p) for env in paths for p in env)
  assert ds.paths.shape == (3, 6, width, 2)
  np.testing.assert_array_equal(ds.split_counts, [[3, 1, 2], [3, 1, 2], [0, 2, 3]])
  for row in range(3):
    np.testing.assert_array_equal(ds.clouds[row], clouds[row].astype(np.float32))
    for j in range(int(ds.split_counts[row].sum())):
      n = len(paths[row][j])
      assert ds.path_lengths[row, j] == n
      np.testing.assert_array_equal(ds.paths[row, j, :n], paths[row][j].astype(np.float32))
      # Padding repeats the goal.
      np.testing.assert_array_equal(
        ds.paths[row, j, n:], np.repeat(ds.paths[row, j, n - 1 : n], width - n, axis=0)
      )
  test = ds.split("test")
  np.testing.assert_array_equal(test.env_ids, [0, 1])
  np.testing.assert_array_equal(test.path_start, [4, 4])
  np.testing.assert_array_equal(test.paths[1, 1], ds.paths[1, 5])
  unseen_val = ds.split("val", "unseen")
  np.testing.assert_array_equal(unseen_val.path_start, [0])
  assert unseen_val.paths.shape == (1, 2, width, 2)


def test_mpnet_folder_round_trip(tmp_path):
  _write_folder(tmp_path / "src", num_envs=2, num_paths=4, dim=3, seed=1)
  kwargs = dict(
    seen_envs=[0],
    unseen_envs=[1],
    num_train_paths=2,
    num_val_paths=1,
    num_test_paths=1,
    num_unseen_val_paths=1,
    num_unseen_test_paths=3,
  )
  ds = data.read_mpnet_folder(tmp_path / "src", 3, **kwargs)
  data.write_mpnet_folder(tmp_path / "dst", ds)
  for i in range(2):
    for j in range(4):
      a = (tmp_path / "src" / f"e{i}" / f"path{j}.dat").read_bytes()
      b = (tmp_path / "dst" / f"e{i}" / f"path{j}.dat").read_bytes()
      # float32 storage: equal after float32 rounding of the source.
      np.testing.assert_array_equal(
        np.frombuffer(b).astype(np.float32), np.frombuffer(a).astype(np.float32)
      )
  again = data.read_mpnet_folder(tmp_path / "dst", 3, **kwargs)
  np.testing.assert_array_equal(again.paths, ds.paths)
  np.testing.assert_array_equal(again.clouds, ds.clouds)
  # And through this package's own format.
  data.save_dataset(ds, tmp_path / "ours")
  loaded = data.load_dataset(tmp_path / "ours")
  assert loaded.box_centers is None
  np.testing.assert_array_equal(loaded.paths, ds.paths)
  np.testing.assert_array_equal(loaded.path_lengths, ds.path_lengths)
  np.testing.assert_array_equal(loaded.split_counts, ds.split_counts)
  np.testing.assert_array_equal(loaded.unseen_envs, [1])


def test_mpnet_folder_missing_and_bad_files(tmp_path):
  _write_folder(tmp_path, num_envs=1, num_paths=3)
  os.remove(tmp_path / "e0" / "path1.dat")
  kwargs = dict(seen_envs=[0], unseen_envs=[], num_train_paths=2, num_val_paths=1, num_test_paths=0)
  with pytest.raises(ValueError, match=r"path1\.dat.*does not exist"):
    data.read_mpnet_folder(tmp_path, 2, **kwargs)
  ds = data.read_mpnet_folder(tmp_path, 2, allow_missing=True, **kwargs)
  np.testing.assert_array_equal(ds.path_lengths[0] > 0, [True, False, True])
  with open(tmp_path / "e0" / "path2.dat", "ab") as f:
    f.write(b"\x00" * 8)  # 1 extra float64: not a multiple of D = 2.
  with pytest.raises(ValueError, match=r"path2\.dat.*not a multiple of dim=2"):
    data.read_mpnet_folder(tmp_path, 2, allow_missing=True, **kwargs)
  with pytest.raises(ValueError, match="max_waypoints"):
    data.read_mpnet_folder(
      tmp_path, 2, allow_missing=True, max_waypoints=1, **dict(kwargs, num_val_paths=0)
    )


def test_cloud_and_path_file_names():
  assert mpnet_format.cloud_file("/d", 7) == os.path.join("/d", "obs_cloud", "obc7.dat")
  assert mpnet_format.path_file("/d", 3, 12) == os.path.join("/d", "e3", "path12.dat")


@pytest.mark.parametrize(
  "value, match",
  [(np.nan, "NaN or inf"), (np.inf, "NaN or inf"), (1e300, "beyond float32's range")],
)
@pytest.mark.parametrize("reader", ["path", "cloud"])
def test_readers_refuse_non_finite_and_float32_overflow(tmp_path, value, match, reader):
  # Written raw (the writer itself refuses NaN), as a damaged file would be.
  points = np.zeros((4, 2))
  points[2, 1] = value
  path = tmp_path / "bad.dat"
  points.astype("<f8").tofile(path)
  read = data.read_mpnet_path if reader == "path" else data.read_mpnet_cloud
  with pytest.raises(ValueError, match=match) as err:
    read(path, 2)
  assert "bad.dat" in str(err.value) and "row 2" in str(err.value)
