"""Tests of Panda dataset generation (`generation` on a Panda config, `mbm_scenes`): the
stored scenes and expert paths, resumption after damage and a kill, and config errors."""

import glob
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from experiments.configs import panda
from mpnet_jax import data, worlds
from mpnet_jax.data import datasets, generation, mbm, mbm_scenes
from tests.shared_data import PANDA_MBM

pytestmark = pytest.mark.skipif(
  not os.path.isfile(os.path.join(PANDA_MBM, "problems.tar.bz2")),
  reason=f"MotionBenchMaker's problems are not in {PANDA_MBM}",
)


def _config():
  """The tiny Panda config, smaller: 2 seen + 1 unseen table_pick scenes, 3 / 1 paths each."""
  config = panda.get_config("tiny")
  d = config.data
  d.mbm_dir = PANDA_MBM
  d.num_seen_envs, d.num_unseen_envs = 2, 1
  d.num_train_paths, d.num_val_paths, d.num_test_paths = 2, 1, 0
  d.num_unseen_val_paths, d.num_unseen_test_paths = 1, 0
  d.expert_time = 2.0
  d.cloud_size = 128
  d.num_workers = 1
  return config


def _arrays(ds):
  return {k: getattr(ds, k) for k in ("env_ids", "clouds", "paths", "path_lengths", "split_counts")}


def _env_files(directory):
  return sorted(glob.glob(os.path.join(str(directory), "envs", "env_*.npz")))


def _assert_same_dataset(a, b):
  for key, value in _arrays(a).items():
    np.testing.assert_array_equal(value, _arrays(b)[key], err_msg=key)
  assert len(a.worlds) == len(b.worlds)
  for wa, wb in zip(a.worlds, b.worlds, strict=True):
    for x, y in zip(
      mbm_scenes.world_arrays(wa).items(), mbm_scenes.world_arrays(wb).items(), strict=True
    ):
      assert x[0] == y[0]
      np.testing.assert_array_equal(x[1], y[1], err_msg=x[0])


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
  directory = tmp_path_factory.mktemp("panda") / "dataset"
  result = data.generate_dataset(_config(), directory, progress=False)
  return directory, result


@pytest.fixture(scope="module")
def robot():
  return mbm_scenes.spec_robot(generation._generation_spec(_config()))


def test_shapes_worlds_and_clouds(tiny):
  directory, result = tiny
  assert (result.num_generated, result.num_skipped) == (3, 0)
  ds = data.load_dataset(directory)
  assert ds.config["robot"] == "panda" and ds.config["env"] == mbm_scenes.ENV
  assert ds.paths.shape == (3, 3, 32, 7) and ds.paths.dtype == np.float32
  assert ds.path_lengths.shape == (3, 3)
  assert ds.clouds.shape == (3, 128, 3) and ds.clouds.dtype == np.float32
  assert ds.box_centers is None and ds.box_sizes is None
  np.testing.assert_array_equal(ds.env_ids, [0, 1, 2])
  np.testing.assert_array_equal(ds.split_counts, [[2, 1, 0], [2, 1, 0], [0, 1, 0]])
  np.testing.assert_array_equal(ds.bounds, mbm.PANDA_WORKSPACE)
  np.testing.assert_array_equal(ds.path_lengths[2], [2, 0, 0])  # Unseen: 1 path, padding.
  assert ds.split("train").paths.shape == (2, 2, 32, 7)
  assert ds.split("val", "unseen").paths.shape == (1, 1, 32, 7)
  # One world per row, with the row's cloud; it is the spec's seeded scene.
  assert isinstance(ds.worlds, tuple) and len(ds.worlds) == 3
  for row, (env_id, world) in enumerate(zip(ds.env_ids, ds.worlds, strict=True)):
    np.testing.assert_array_equal(world.cloud, ds.clouds[row])
    assert world.margin == 0 and len(world.box_sizes) + len(world.cylinder_radii) == 12
    with np.load(datasets.env_file(directory, env_id)) as z:
      draw = int(z["scene_draw"])
    want = mbm_scenes.spec_world(ds.config, int(env_id), draw)
    np.testing.assert_array_equal(world.box_centers, want.box_centers)
    np.testing.assert_array_equal(world.cylinder_rotations, want.cylinder_rotations)
    np.testing.assert_array_equal(world.cloud, want.cloud.astype(np.float32))
    with np.load(datasets.env_file(directory, env_id)) as z:
      assert str(z["family"]) == "table_pick"
  # The clouds differ between scenes (each is a new draw).
  assert not np.array_equal(ds.worlds[0].box_centers, ds.worlds[1].box_centers)


def test_every_path_is_valid_and_collision_free(tiny, robot):
  directory, _ = tiny
  ds = data.load_dataset(directory)
  resolution = ds.config["data"]["resolution"]
  lower, upper = np.asarray(robot.lower), np.asarray(robot.upper)
  lengths = []
  for row, world in enumerate(ds.worlds):
    for j in range(int(ds.split_counts[row].sum())):
      n = int(ds.path_lengths[row, j])
      assert 2 <= n <= ds.paths.shape[2]
      path = ds.paths[row, j, :n].astype(np.float64)
      # Padding repeats the goal.
      np.testing.assert_array_equal(
        ds.paths[row, j, n:], np.broadcast_to(ds.paths[row, j, n - 1], ds.paths[row, j, n:].shape)
      )
      ends = path[[0, -1]]
      assert np.all(ends >= lower) and np.all(ends <= upper)
      assert not worlds.states_collide_f64(robot, world, ends).any()
      hit = worlds.segments_collide_f64(robot, world, path[:-1], path[1:], resolution=resolution)
      assert not hit.any(), (row, j, np.flatnonzero(hit))
      lengths.append(n)
  assert len(lengths) == 7
  assert max(lengths) > 2  # Some paths go round obstacles.


def test_resume_repairs_a_missing_and_a_truncated_file(tiny, tmp_path):
  reference = data.load_dataset(tiny[0])
  directory = tmp_path / "ds"
  shutil.copytree(tiny[0], directory)
  files = _env_files(directory)
  assert len(files) == 3
  stamps = {f: os.stat(f).st_mtime_ns for f in files}
  os.remove(files[0])
  with open(files[1], "r+b") as f:
    f.truncate(os.path.getsize(files[1]) // 2)
  with pytest.raises(ValueError, match="incomplete"):
    data.load_dataset(directory)
  fixed = data.generate_dataset(_config(), directory, progress=False)
  assert (fixed.num_generated, fixed.num_skipped) == (2, 1)
  assert os.stat(files[2]).st_mtime_ns == stamps[files[2]]
  _assert_same_dataset(data.load_dataset(directory), reference)
  # The regenerated files are byte for byte the first run's.
  for f in files:
    with open(f, "rb") as a, open(os.path.join(tiny[0], "envs", os.path.basename(f)), "rb") as b:
      assert a.read() == b.read(), f
  # Nothing left to do: no env file is written (dataset.json is rewritten, same bytes).
  stamps = {f: os.stat(f).st_mtime_ns for f in files}
  meta = (directory / "dataset.json").read_bytes()
  again = data.generate_dataset(_config(), directory, progress=False)
  assert (again.num_generated, again.num_skipped) == (0, 3)
  assert {f: os.stat(f).st_mtime_ns for f in files} == stamps
  assert (directory / "dataset.json").read_bytes() == meta


def test_a_damaged_world_is_refused_on_load_and_repaired(tiny, tmp_path):
  reference = data.load_dataset(tiny[0])
  directory = tmp_path / "ds"
  shutil.copytree(tiny[0], directory)
  path = datasets.env_file(directory, 1)
  with np.load(path) as z:
    record = {k: z[k] for k in z.files}
  record["world_box_rotations"] = record["world_box_rotations"] * 1.5
  np.savez(path, **record)
  with pytest.raises(ValueError, match=r"env_000001.npz.*environment 1.*world is damaged"):
    data.load_dataset(directory)
  fixed = data.generate_dataset(_config(), directory, progress=False)
  assert (fixed.num_generated, fixed.num_skipped) == (1, 2)
  _assert_same_dataset(data.load_dataset(directory), reference)


_GENERATE = """
import sys
from tests.data.panda_generation_test import _config
from mpnet_jax import data

data.generate_dataset(_config(), sys.argv[1], progress=False)
"""


def test_a_killed_generation_resumes_to_the_same_arrays(tiny, tmp_path):
  script = tmp_path / "generate.py"
  script.write_text(_GENERATE)
  directory = tmp_path / "ds"
  env = dict(os.environ, PYTHONPATH=os.getcwd(), JAX_PLATFORMS="cpu")
  proc = subprocess.Popen(
    [sys.executable, str(script), str(directory)], env=env, stderr=subprocess.PIPE, text=True
  )
  try:
    deadline = time.time() + 120
    while time.time() < deadline and not _env_files(directory):
      assert proc.poll() is None, proc.stderr.read()
      time.sleep(0.05)
    assert _env_files(directory), "no environment file appeared"
    proc.send_signal(signal.SIGKILL)
    assert proc.wait(timeout=30) == -signal.SIGKILL
  finally:
    if proc.poll() is None:
      proc.kill()
      proc.wait()
  written = len(_env_files(directory))
  assert 1 <= written < 3
  resumed = data.generate_dataset(_config(), directory, progress=False)
  assert resumed.num_skipped == written and resumed.num_generated == 3 - written
  assert not glob.glob(str(directory / "**" / "*.tmp*"), recursive=True)
  _assert_same_dataset(data.load_dataset(directory), data.load_dataset(tiny[0]))


@pytest.mark.parametrize(
  "field, value, match",
  [
    ("mbm_families", ("table_pick", "kitchen"), "config.data.mbm_families"),
    ("mbm_families", (), "config.data.mbm_families"),
    ("mbm_dir", "/nonexistent/panda_mbm", "config.data.mbm_dir"),
    ("mbm_dir", None, r"config.data.mbm_dir` is missing"),
    ("num_enet_clouds", 4, "config.data.num_enet_clouds"),
    ("camera", (1.0, 2.0), "config.data.camera"),
    ("expert", "prm", "config.data.expert"),
    ("expert_time", 0.0, "config.data.expert_time"),
    ("num_train_paths", -1, "config.data.num_train_paths"),
    ("max_waypoints", 1, "config.data.max_waypoints"),
    ("held_out_families", ("table_pick",), "config.data.held_out_families"),
    ("held_out_families", ("box",), "config.data.held_out_families"),
  ],
)
def test_bad_config_names_the_field(tmp_path, field, value, match):
  config = _config().to_dict()
  if value is None:
    del config["data"][field]
  else:
    config["data"][field] = value
  directory = tmp_path / "ds"
  with pytest.raises(ValueError, match=match):
    data.generate_dataset(config, directory, progress=False)
  assert not directory.exists()


def test_held_out_families_have_only_unseen_scenes(tmp_path):
  # Two families, `box` held out: the seen scene is table_pick's, the unseen ones cycle
  # over both families, so `box`'s only scene is unseen and its own evaluation group.
  config = _config()
  d = config.data
  d.mbm_families, d.held_out_families = ("table_pick", "box"), ("box",)
  d.num_seen_envs, d.num_unseen_envs = 1, 2
  d.num_train_paths, d.num_val_paths, d.num_test_paths = 1, 0, 1
  d.num_unseen_val_paths, d.num_unseen_test_paths = 0, 1
  spec = generation._generation_spec(config)
  assert spec["data"]["held_out_families"] == ["box"]
  assert [mbm_scenes.env_family(spec, i) for i in range(3)] == ["table_pick", "table_pick", "box"]
  # Without held-out families the spec has no such field (the fingerprints made before
  # the field stay valid), and the families cycle over every id.
  plain = _config()
  plain.data.mbm_families = ("table_pick", "box")
  plain_spec = generation._generation_spec(plain)
  assert "held_out_families" not in plain_spec["data"]
  families = [mbm_scenes.env_family(plain_spec, i) for i in range(3)]
  assert families == ["table_pick", "box", "table_pick"]
  directory = tmp_path / "held_out"
  data.generate_dataset(config, directory, progress=False)
  ds = data.load_dataset(directory)
  np.testing.assert_array_equal(ds.unseen_envs, [1, 2])
  np.testing.assert_array_equal(ds.held_out_envs, [2])
  for group, ids in (("seen", [0]), ("unseen", [1]), ("held_out", [2]), ("all", [0, 1, 2])):
    name = "train" if group == "seen" else "test"
    if group == "all":
      name = "train"
      ids = [0]  # Only the seen scene has training paths.
    np.testing.assert_array_equal(ds.split(name, group).env_ids, ids, err_msg=group)
  for env_id, family in ((0, "table_pick"), (1, "table_pick"), (2, "box")):
    with np.load(datasets.env_file(str(directory), env_id)) as z:
      assert str(z["family"]) == family
  # The evaluation's splits (`layout.test_splits`, what adapt_eval, evaluate and the
  # figures loop over): the held-out family's scene is a third group.
  from mpnet_jax.experiment import layout

  workdir = str(tmp_path)
  os.rename(directory, layout.dataset_dir(workdir))
  np.savez(layout.encodings_path(workdir), env_ids=ds.env_ids, encodings=np.ones((3, 4)))
  groups = [(g, s.env_ids.tolist(), p.num_envs) for g, s, p in layout.test_splits(ds, workdir)]
  assert groups == [("seen", [0], 1), ("unseen", [1], 1), ("held_out", [2], 1)], groups
  # A dataset without held-out families has none, and its unseen group is every unseen id.
  with pytest.raises(ValueError, match="held_out environments have no test paths"):
    data.load_dataset(_make_plain(tmp_path)).split("test", "held_out")


def _make_plain(tmp_path):
  config = _config()
  config.data.num_seen_envs, config.data.num_unseen_envs = 1, 1
  config.data.num_train_paths, config.data.num_val_paths = 1, 0
  config.data.num_unseen_val_paths, config.data.num_unseen_test_paths = 0, 1
  directory = tmp_path / "plain"
  data.generate_dataset(config, directory, progress=False)
  ds = data.load_dataset(directory)
  assert len(ds.held_out_envs) == 0
  np.testing.assert_array_equal(ds.split("test", "unseen").env_ids, ds.unseen_envs)
  return directory


def test_a_scene_without_enough_paths_is_drawn_again(monkeypatch):
  # Draw 0 of scene 0 yields no path (as a scene whose objects leave the family's starts no
  # valid neighbour): generation keeps the next draw, records it, and the stored scene is
  # that draw's, not the first's. Every draw failing names each in the error.
  spec = generation._generation_spec(_config())
  real = mbm_scenes._scene_paths
  seen = []

  def first_fails(spec, env_id, need, draw):
    seen.append(draw)
    world, kept, attempts = real(spec, env_id, need, draw)
    return (world, [], attempts) if draw == 0 else (world, kept, attempts)

  monkeypatch.setattr(mbm_scenes, "_scene_paths", first_fails)
  arrays = mbm_scenes.generate_environment(spec, 0, (1, 0, 0))
  assert seen == [0, 1] and int(arrays["scene_draw"]) == 1
  first, second = mbm_scenes.spec_world(spec, 0), mbm_scenes.spec_world(spec, 0, 1)
  assert not np.array_equal(first.box_centers, second.box_centers)
  np.testing.assert_array_equal(arrays["world_box_centers"], second.box_centers)
  np.testing.assert_array_equal(arrays["cloud"], second.cloud.astype(np.float32))

  monkeypatch.setattr(mbm_scenes, "_scene_paths", lambda spec, e, need, draw: (None, [], 7))
  with pytest.raises(RuntimeError, match=f"{mbm_scenes.SCENE_DRAWS} draws of Panda scene 0"):
    mbm_scenes.generate_environment(spec, 0, (1, 0, 0))
