"""Tests of dataset generation (`generation`), resumption, loading and splits (`datasets`)."""

import dataclasses
import glob
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from experiments.configs import complex3d, simple2d
from mpnet_jax import data
from mpnet_jax.core import metrics
from mpnet_jax.data import datasets, generation
from tests.shared_data import MPNET_SIMPLE2D

# MPNet's Simple2D layout files (see tests/data/environments_test.py).
SHARED = MPNET_SIMPLE2D


def _config(seen=3, unseen=2, enet=5, family=simple2d):
  config = family.get_config("tiny")
  d = config.data
  d.num_seen_envs, d.num_unseen_envs = seen, unseen
  d.num_train_paths, d.num_val_paths, d.num_test_paths = 6, 2, 3
  d.num_unseen_val_paths, d.num_unseen_test_paths = 2, 4
  d.num_enet_clouds = enet
  d.num_workers = 1
  d.roadmap.num_nodes = 150
  return config


def _arrays(ds):
  return {
    k: getattr(ds, k)
    for k in (
      "clouds",
      "box_centers",
      "box_sizes",
      "paths",
      "path_lengths",
      "split_counts",
      "enet_clouds",
    )
  }


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
  directory = tmp_path_factory.mktemp("tiny") / "dataset"
  result = data.generate_dataset(_config(), directory, progress=False)
  return directory, result


def test_contract_shapes_and_splits(tiny):
  directory, result = tiny
  assert result.num_generated == 5 and result.num_skipped == 0
  ds = data.load_dataset(directory)
  assert ds.clouds.shape == (5, 1400, 2) and ds.clouds.dtype == np.float32
  assert ds.box_centers.shape == (5, 7, 2) and ds.box_sizes.shape == (5, 7, 2)
  assert ds.paths.shape == (5, 11, 32, 2) and ds.path_lengths.shape == (5, 11)
  np.testing.assert_array_equal(ds.seen_envs, [0, 1, 2])
  np.testing.assert_array_equal(ds.unseen_envs, [3, 4])
  np.testing.assert_array_equal(ds.split_counts, [[6, 2, 3]] * 3 + [[0, 2, 4]] * 2)
  assert ds.seed == 0 and ds.config["data"]["expert"] == "visibility"
  # The boxes are the generated layouts of env_seed 0 (`mpnet_layouts` is off);
  # the clouds are the environments' seeded clouds.
  assert ds.config["data"]["mpnet_layouts"] == "" == ds.config["data"]["mpnet_layouts_sha256"]
  for row, env_id in enumerate(ds.env_ids):
    env = data.simple2d_environment(int(env_id), seed=0)
    np.testing.assert_array_equal(ds.box_centers[row], env.box_centers)
    np.testing.assert_array_equal(ds.clouds[row], generation.environment_cloud(ds.config, env_id))
  train = ds.split("train")
  assert train.paths.shape == (3, 6, 32, 2) and train.mask.all()
  np.testing.assert_array_equal(train.env_ids, [0, 1, 2])
  val = ds.split("val")
  np.testing.assert_array_equal(val.path_start, [6, 6, 6])
  np.testing.assert_array_equal(val.paths, ds.paths[:3, 6:8])
  test_unseen = ds.split("test", "unseen")
  np.testing.assert_array_equal(test_unseen.path_start, [2, 2])
  np.testing.assert_array_equal(test_unseen.paths, ds.paths[3:, 2:6])
  test_all = ds.split("test", "all")
  np.testing.assert_array_equal(test_all.path_count, [3, 3, 3, 4, 4])
  assert test_all.paths.shape == (5, 4, 32, 2)
  np.testing.assert_array_equal(test_all.mask[:3], [[True] * 3 + [False]] * 3)
  assert (test_all.path_lengths[:3, 3] == 0).all()
  np.testing.assert_array_equal(test_all.path_ids[3], [2, 3, 4, 5])
  with pytest.raises(ValueError, match="no train paths"):
    ds.split("train", "unseen")
  with pytest.raises(ValueError, match="Unknown split"):
    ds.split("training")


def test_every_path_exactly_free_with_exact_endpoints(tiny):
  ds = data.load_dataset(tiny[0])
  width = ds.max_waypoints
  for row in range(5):
    for j in range(int(ds.split_counts[row].sum())):
      n = int(ds.path_lengths[row, j])
      assert 2 <= n <= width
      path = ds.paths[row, j]
      mask = np.arange(width) < n
      assert not bool(
        np.asarray(
          metrics.path_in_collision(path, ds.box_centers[row], ds.box_sizes[row], mask=mask)
        )
      )
      # Start and goal in free space; padding repeats the goal.
      assert not np.asarray(
        metrics.points_in_boxes(path[[0, n - 1]], ds.box_centers[row], ds.box_sizes[row])
      ).any()
      np.testing.assert_array_equal(path[n:], np.repeat(path[n - 1 : n], width - n, axis=0))
      assert np.all(np.abs(path) <= 20)
    # Padding beyond an environment's paths has length 0.
    assert (ds.path_lengths[row, int(ds.split_counts[row].sum()) :] == 0).all()
  # Queries are distinct draws, not copies.
  starts = ds.paths[:, :, 0].reshape(-1, 2)[ds.path_lengths.reshape(-1) > 0]
  assert len(np.unique(starts, axis=0)) == len(starts)


def test_enet_clouds(tiny):
  ds = data.load_dataset(tiny[0])
  assert ds.enet_clouds.shape == (5, 1400, 2)
  # First five ids that are not unseen (unseen are 3 and 4).
  np.testing.assert_array_equal(ds.enet_env_ids, [0, 1, 2, 5, 6])
  np.testing.assert_array_equal(ds.enet_clouds[:3], ds.clouds[:3])
  env6 = data.simple2d_environment(6)
  for k in range(7):
    part = ds.enet_clouds[4, 200 * k : 200 * (k + 1)]
    assert np.all(np.abs(part - env6.box_centers[k]) <= 2.5)
  assert data.load_dataset(tiny[0], load_enet=False).enet_clouds is None


def test_same_output_for_any_worker_count(tiny, tmp_path):
  data.generate_dataset(_config(), tmp_path / "two", num_workers=2, progress=False)
  a, b = data.load_dataset(tiny[0]), data.load_dataset(tmp_path / "two")
  for key, value in _arrays(a).items():
    np.testing.assert_array_equal(value, _arrays(b)[key], err_msg=key)


def test_shards_make_the_same_dataset(tiny, tmp_path):
  # Two "machines" share one directory: 0/2 makes env positions 0, 2, 4 (ids
  # 0, 2 seen and 4 unseen) and ENet chunk 0; 1/2 makes the rest.
  directory = tmp_path / "sharded"
  config = _config()
  config.data.shard = "0/2"
  first = data.generate_dataset(config, directory, progress=False)
  assert first.num_generated == 3 and first.enet_chunks_generated == 1
  made = sorted(os.listdir(directory / "envs"))
  assert made == sorted(os.path.basename(datasets.env_file(directory, i)) for i in (0, 2, 4))
  config.data.shard = "1/2"
  assert data.generate_dataset(config, directory, progress=False).num_generated == 2
  config.data.shard = ""
  check = data.generate_dataset(config, directory, progress=False)
  assert (check.num_generated, check.num_skipped) == (0, 5)
  a, b = data.load_dataset(tiny[0]), data.load_dataset(directory)
  for key, value in _arrays(a).items():
    np.testing.assert_array_equal(value, _arrays(b)[key], err_msg=key)
  for bad in ("2/2", "1", "a/b", "-1/3"):
    config.data.shard = bad
    with pytest.raises(ValueError, match="config.data.shard"):
      data.generate_dataset(config, directory, progress=False)


def test_unguarded_script_with_workers_fails_clearly(tmp_path):
  # A script without a __main__ guard: every spawn worker re-runs it and dies.
  # The parent must report that, not wait forever for the dead workers.
  script = tmp_path / "unguarded.py"
  script.write_text(
    "from experiments.configs import simple2d\n"
    "from mpnet_jax import data\n"
    "config = simple2d.get_config('tiny')\n"
    "config.data.num_seen_envs, config.data.num_unseen_envs = 2, 0\n"
    f"data.generate_dataset(config, {str(tmp_path / 'dataset')!r}, num_workers=2, progress=False)\n"
  )
  env = dict(os.environ, PYTHONPATH=os.getcwd(), JAX_PLATFORMS="cpu")
  run = subprocess.run(
    [sys.executable, str(script)], capture_output=True, text=True, timeout=240, env=env
  )
  assert run.returncode != 0
  assert "__name__ == '__main__'" in run.stderr


def test_seed_changes_output(tiny, tmp_path):
  config = _config()
  config.seed = 1
  data.generate_dataset(config, tmp_path / "seed1", progress=False)
  a, b = data.load_dataset(tiny[0]), data.load_dataset(tmp_path / "seed1")
  assert not np.array_equal(a.paths, b.paths)
  np.testing.assert_array_equal(a.box_centers, b.box_centers)


def test_resume_skips_finished_and_repairs(tmp_path):
  config = _config(seen=2, unseen=1, enet=2)
  directory = tmp_path / "ds"
  data.generate_dataset(config, directory, progress=False)
  reference = data.load_dataset(directory)
  files = sorted(glob.glob(str(directory / "envs" / "*.npz")))
  assert len(files) == 3
  stamps = {f: os.stat(f).st_mtime_ns for f in files}
  # A finished run is skipped entirely.
  again = data.generate_dataset(config, directory, progress=False)
  assert (again.num_generated, again.num_skipped, again.enet_chunks_generated) == (0, 3, 0)
  assert {f: os.stat(f).st_mtime_ns for f in files} == stamps
  # A killed run: one file missing, one damaged, a stray temporary file.
  os.remove(files[0])
  with open(files[1], "r+b") as f:
    f.truncate(100)
  with open(files[2] + ".tmp999", "wb") as f:
    f.write(b"partial")
  with pytest.raises(ValueError, match="incomplete"):
    data.load_dataset(directory)
  fixed = data.generate_dataset(config, directory, progress=False)
  assert (fixed.num_generated, fixed.num_skipped) == (2, 1)
  assert os.stat(files[2]).st_mtime_ns == stamps[files[2]]
  assert not glob.glob(str(directory / "**" / "*.tmp*"), recursive=True)
  for key, value in _arrays(data.load_dataset(directory)).items():
    np.testing.assert_array_equal(value, _arrays(reference)[key], err_msg=key)


def test_other_config_in_same_directory_is_refused(tmp_path):
  config = _config(seen=1, unseen=0, enet=0)
  data.generate_dataset(config, tmp_path, progress=False)
  config.data.num_train_paths = 7
  with pytest.raises(ValueError, match="another config"):
    data.generate_dataset(config, tmp_path, progress=False)
  # The worker count does not change the output, so it is not a different config.
  config.data.num_train_paths = 6
  config.data.num_workers = 2
  assert data.generate_dataset(config, tmp_path, progress=False).num_skipped == 1


@pytest.mark.skipif(not os.path.isdir(SHARED), reason="MPNet's raw Simple2D files are not here")
def test_mpnet_layouts_give_mpnet_boxes_and_another_fingerprint(tmp_path):
  config = _config(seen=2, unseen=0, enet=1)
  config.data.mpnet_layouts = SHARED
  data.generate_dataset(config, tmp_path / "mpnet", progress=False)
  ds = data.load_dataset(tmp_path / "mpnet")
  recorded = ds.config["data"]
  assert recorded["mpnet_layouts"] == os.path.abspath(SHARED)
  assert recorded["mpnet_layouts_sha256"] == data.read_mpnet_layouts(SHARED).sha256
  for row in range(2):
    mpnet = data.simple2d_environment(row, layouts=SHARED)
    np.testing.assert_array_equal(ds.box_centers[row], mpnet.box_centers)
    assert not np.array_equal(ds.box_centers[row], data.simple2d_environment(row).box_centers)
    np.testing.assert_array_equal(ds.clouds[row], generation.environment_cloud(ds.config, row))
    assert np.all(np.abs(ds.clouds[row] - np.repeat(mpnet.box_centers, 200, axis=0)) <= 2.5)
  np.testing.assert_array_equal(
    generation.spec_environment(ds.config, 1).box_centers, ds.box_centers[1]
  )
  # A dataset of other layouts is not reused: the default generator's is another config.
  config.data.mpnet_layouts = ""
  with pytest.raises(ValueError, match="another config"):
    data.generate_dataset(config, tmp_path / "mpnet", progress=False)
  # Bad folders are refused before anything is written, naming the field.
  config.data.mpnet_layouts = str(tmp_path / "nowhere")
  with pytest.raises(ValueError, match=r"config.data.mpnet_layouts`: .*nowhere' does not exist"):
    data.generate_dataset(config, tmp_path / "other", progress=False)
  (tmp_path / "empty").mkdir()
  config.data.mpnet_layouts = str(tmp_path / "empty")
  with pytest.raises(ValueError, match=r"config.data.mpnet_layouts`: .*obs\.dat' does not exist"):
    data.generate_dataset(config, tmp_path / "other", progress=False)
  config = _config(seen=1, unseen=0, enet=0, family=complex3d)
  config.data.mpnet_layouts = SHARED
  with pytest.raises(ValueError, match="world 'complex3d' takes no layouts"):
    data.generate_dataset(config, tmp_path / "other", progress=False)
  assert not os.path.exists(tmp_path / "other")
  # Layout files whose content changed since generation are refused, not silently used.
  copy = tmp_path / "copy"
  copy.mkdir()
  for name in ("obs.dat", "obs_perm2.dat"):
    shutil.copyfile(os.path.join(SHARED, name), copy / name)  # Writable copies.
  spec = dict(ds.config, data=dict(ds.config["data"], mpnet_layouts=str(copy)))
  generation.spec_environment(spec, 0)
  obs = np.fromfile(copy / "obs.dat")
  obs[:40] = -obs[:40]
  obs.tofile(copy / "obs.dat")
  os.utime(copy / "obs.dat", ns=(1, 1))  # Another stamp, even within one clock tick.
  with pytest.raises(ValueError, match="changed since this dataset was generated"):
    generation.spec_environment(spec, 0)


def test_config_errors(tmp_path):
  config = _config()
  config.data.num_seen_envs = 77515
  config.data.num_unseen_envs = 10
  with pytest.raises(ValueError, match=r"num_unseen_envs.*77525.*only 77520"):
    data.generate_dataset(config, tmp_path, progress=False)
  config = _config()
  config.data.num_enet_clouds = 77520
  with pytest.raises(ValueError, match="num_enet_clouds"):
    data.generate_dataset(config, tmp_path, progress=False)
  config = _config(family=complex3d)
  config.data.expert = "visibility"
  with pytest.raises(ValueError, match="2D only"):
    data.generate_dataset(config, tmp_path, progress=False)
  config = _config()
  config.data.expert = "dijkstra"
  with pytest.raises(ValueError, match="config.data.expert"):
    data.generate_dataset(config, tmp_path, progress=False)
  assert not os.path.exists(tmp_path / "dataset.json")


def test_complex3d_roadmap_dataset(tmp_path):
  config = _config(seen=1, unseen=1, enet=2, family=complex3d)
  data.generate_dataset(config, tmp_path, progress=False)
  ds = data.load_dataset(tmp_path)
  assert ds.clouds.shape == (2, 2000, 3) and ds.box_sizes.shape == (2, 10, 3)
  np.testing.assert_array_equal(ds.box_sizes[0], data.COMPLEX3D_BOX_SIZES)
  for row in range(2):
    for j in range(int(ds.split_counts[row].sum())):
      n = int(ds.path_lengths[row, j])
      assert not bool(
        np.asarray(
          metrics.path_in_collision(ds.paths[row, j, :n], ds.box_centers[row], ds.box_sizes[row])
        )
      )
  with open(tmp_path / "dataset.json") as f:
    meta = json.load(f)
  assert meta["config"]["env"] == "complex3d" and "rrt_star" not in meta["config"]["data"]


def test_load_errors(tmp_path):
  with pytest.raises(ValueError, match="dataset.json.*does not exist"):
    data.load_dataset(tmp_path)
  (tmp_path / "dataset.json").write_text(json.dumps({"format": "other"}))
  with pytest.raises(ValueError, match="format"):
    data.load_dataset(tmp_path)


def test_pad_path():
  np.testing.assert_array_equal(
    data.pad_path(np.array([[0, 1], [2, 3]]), 4), [[0, 1], [2, 3], [2, 3], [2, 3]]
  )
  with pytest.raises(ValueError, match="more than the pad width"):
    data.pad_path(np.zeros((5, 2)), 4)


def _damage_env(directory, env_id, **changes):
  """Rewrites env file `env_id` of `directory` with some arrays changed in place."""
  path = datasets.env_file(str(directory), env_id)
  with np.load(path) as z:
    record = {k: z[k].copy() for k in z.files}
  for key, change in changes.items():
    change(record[key])
  np.savez(path, **record)
  return path


def _set(index, value):
  def change(a):
    a[index] = value

  return change


@pytest.mark.parametrize(
  "field, change, match",
  [
    ("paths", _set((2, 3, 0), np.nan), r"`paths` has 1 non-finite value\(s\).*\(2, 3, 0\)"),
    ("cloud", _set((5, 1), np.inf), r"`cloud` has 1 non-finite value\(s\).*\(5, 1\)"),
    ("box_centers", _set((0, 0), np.nan), r"`box_centers` has 1 non-finite"),
    ("box_sizes", _set((1, 1), -np.inf), r"`box_sizes` has 1 non-finite"),
    ("path_lengths", _set(4, 1), r"`path_lengths`.*outside \[2, 32\].*first 1 for path 4"),
    ("path_lengths", _set(0, 33), r"`path_lengths`.*outside \[2, 32\].*first 33 for path 0"),
    ("split_counts", _set(0, 7), r"`split_counts` is \[7, 2, 3\]"),
  ],
)
def test_load_refuses_damaged_arrays_naming_file_env_and_field(
  tiny, tmp_path, field, change, match
):
  directory = tmp_path / "ds"
  shutil.copytree(tiny[0], directory)
  path = _damage_env(directory, 1, **{field: change})
  with pytest.raises(ValueError, match=match) as err:
    data.load_dataset(directory, load_enet=False)
  assert f"{path!r} (environment 1)" in str(err.value)


def test_load_refuses_a_non_finite_enet_cloud_and_a_truncated_meta(tiny, tmp_path):
  directory = tmp_path / "ds"
  shutil.copytree(tiny[0], directory)
  chunk = directory / "enet" / "clouds_00000.npy"
  clouds = np.load(chunk)
  clouds[3, 7, 0] = np.nan
  np.save(chunk, clouds)
  data.load_dataset(directory, load_enet=False)  # The ENet set is not read.
  with pytest.raises(ValueError, match=r"clouds_00000.npy.*non-finite.*\(3, 7, 0\)"):
    data.load_dataset(directory)
  text = (directory / "dataset.json").read_text()
  (directory / "dataset.json").write_text(text[: len(text) // 2])
  with pytest.raises(ValueError, match=r"dataset.json.*cannot be read.*--mode=generate"):
    data.load_dataset(directory)


def test_generate_repairs_damaged_arrays_and_a_truncated_meta(tiny, tmp_path):
  directory = tmp_path / "ds"
  shutil.copytree(tiny[0], directory)
  reference = data.load_dataset(tiny[0])
  files = sorted(glob.glob(str(directory / "envs" / "*.npz")))
  stamps = {f: os.stat(f).st_mtime_ns for f in files}
  # Every member readable and the fingerprint right: only the values are damaged.
  damaged = _damage_env(directory, 2, paths=_set((0, 1, 1), np.nan))
  chunk = directory / "enet" / "clouds_00000.npy"
  clouds = np.load(chunk)
  clouds[0, 0, 0] = np.inf
  np.save(chunk, clouds)
  text = (directory / "dataset.json").read_text()
  (directory / "dataset.json").write_text(text[:50])
  fixed = data.generate_dataset(_config(), directory, progress=False)
  assert (fixed.num_generated, fixed.num_skipped, fixed.enet_chunks_generated) == (1, 4, 1)
  assert [f for f in files if os.stat(f).st_mtime_ns != stamps[f]] == [damaged]
  for key, value in _arrays(data.load_dataset(directory)).items():
    np.testing.assert_array_equal(value, _arrays(reference)[key], err_msg=key)
  # A damaged dataset.json in a folder of another config's files is refused, not overwritten.
  (directory / "dataset.json").write_text(text[:50])
  other = _config()
  other.data.num_train_paths = 7
  with pytest.raises(ValueError, match="another config"):
    data.generate_dataset(other, directory, progress=False)


_LONG_GENERATION = """
import signal
import sys

# A process started with SIGINT ignored (a background job of a non-interactive shell,
# as CI may run the suite) never installs Python's KeyboardInterrupt handler.
signal.signal(signal.SIGINT, signal.default_int_handler)
from experiments.configs import simple2d
from mpnet_jax import data

if __name__ == "__main__":
  config = simple2d.get_config("tiny")
  config.data.num_seen_envs, config.data.num_unseen_envs, config.data.num_enet_clouds = 400, 0, 0
  data.generate_dataset(config, sys.argv[1], num_workers=2, progress=False)
"""


def _proc_stat(pid):
  """`(state, ppid)` of a process from /proc, or None when it is gone."""
  try:
    with open(f"/proc/{pid}/stat") as f:
      text = f.read()
  except OSError:
    return None
  fields = text[text.rindex(")") + 2 :].split()
  return fields[0], int(fields[1])


def _children(pid):
  out = []
  for name in os.listdir("/proc"):
    if name.isdigit():
      stat = _proc_stat(int(name))
      if stat and stat[1] == pid and stat[0] != "Z":
        out.append(int(name))
  return out


def _alive(pid):
  stat = _proc_stat(pid)
  return stat is not None and stat[0] != "Z"  # A zombie has exited.


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads processes from /proc")
@pytest.mark.parametrize("sig", ["SIGKILL", "SIGTERM", "SIGINT"])
def test_no_worker_outlives_a_killed_or_interrupted_generate(tmp_path, sig):
  import signal
  import time

  script = tmp_path / "generate.py"
  script.write_text(_LONG_GENERATION)
  directory = tmp_path / "dataset"
  env = dict(os.environ, PYTHONPATH=os.getcwd(), JAX_PLATFORMS="cpu")
  proc = subprocess.Popen(
    [sys.executable, str(script), str(directory)], env=env, stderr=subprocess.PIPE, text=True
  )
  try:
    deadline = time.time() + 120
    # Both workers started and busy: environment files are appearing.
    while time.time() < deadline:
      children = _children(proc.pid)
      if len(children) >= 3 and len(glob.glob(str(directory / "envs" / "*.npz"))) >= 2:
        break
      assert proc.poll() is None, proc.stderr.read()
      time.sleep(0.1)
    else:
      pytest.fail("the pool did not start")
    descendants = children + [c for child in children for c in _children(child)]
    proc.send_signal(getattr(signal, sig))
    returncode = proc.wait(timeout=60)
    if sig == "SIGTERM":
      assert returncode == 143
    elif sig == "SIGINT":
      assert returncode != 0 and "KeyboardInterrupt" in proc.stderr.read()
    deadline = time.time() + 20
    while time.time() < deadline and any(map(_alive, descendants)):
      time.sleep(0.1)
    # Workers and the resource tracker are gone, and the run stopped early.
    assert not [pid for pid in descendants if _alive(pid)]
    assert len(glob.glob(str(directory / "envs" / "*.npz"))) < 400
  finally:
    if proc.poll() is None:
      proc.kill()
      proc.wait()


def test_save_refuses_what_load_would_refuse(tiny, tmp_path):
  ds = data.load_dataset(tiny[0], load_enet=False)
  data.save_dataset(ds, tmp_path / "copy")
  for key, value in _arrays(data.load_dataset(tmp_path / "copy", load_enet=False)).items():
    np.testing.assert_array_equal(value, _arrays(ds)[key], err_msg=key)
  paths = ds.paths.copy()
  paths[3, 1, 0, 1] = np.inf
  bad = dataclasses.replace(ds, paths=paths)
  with pytest.raises(ValueError, match=r"env_000003.npz' \(environment 3\): `paths` has 1 non-fin"):
    data.save_dataset(bad, tmp_path / "bad")
  assert not os.path.exists(tmp_path / "bad" / "dataset.json")
