"""Tests of mpnet_jax.data.environments: the world registry, layouts, clouds, free space."""

import itertools
import math
import os
import pathlib
import shutil

import numpy as np
import pytest

from mpnet_jax import data
from mpnet_jax.data import environments
from tests.shared_data import MPNET_SIMPLE2D

SHARED = MPNET_SIMPLE2D


@pytest.fixture
def mpnet_files():
  """MPNet's Simple2D files (`../shared/mpnet_simple2d`, which CI has): absent is a failure."""
  for name in ("obs.dat", "obs_perm2.dat"):
    path = os.path.join(SHARED, name)
    assert os.path.isfile(path), (
      f"{path} is missing: these tests read MPNet's Simple2D files from ../shared/ "
      "(or the folder MPNET_SIMPLE2D_DIR names); they are not skipped."
    )
  return SHARED


# obs[perm[0]] of MPNet's files, printed once from the raw files.
ENV0_CENTERS = np.array(
  [
    [-10.402567740529776, -5.512848291546106],
    [14.448387720622122, -4.1362205520272255],
    [10.003767949528992, -1.2370133260264993],
    [11.609166758134961, 0.9119210718199611],
    [-4.982130657881498, 3.8099793484434485],
    [8.94004984293133, -4.146190141327679],
    [-10.454870411194861, 6.0005570249632],
  ]
)
ENV0_PERM = [1, 7, 8, 10, 13, 15, 19]


def _inside(points, center, size):
  """Brute-force closed-box test, one point at a time."""
  return np.array(
    [all(abs(p[d] - center[d]) <= size[d] / 2 for d in range(len(p))) for p in points]
  )


def test_simple2d_env0_golden(mpnet_files):
  env = data.simple2d_environment(0, layouts=SHARED)
  np.testing.assert_array_equal(env.box_centers, ENV0_CENTERS)
  np.testing.assert_array_equal(env.box_sizes, np.full((7, 2), 5.0))
  np.testing.assert_array_equal(env.bounds, [[-20, 20], [-20, 20]])
  assert env.dim == 2 and env.num_boxes == 7 and env.cloud_size == 1400


def test_simple2d_matches_mpnet_files(mpnet_files):
  obs = np.fromfile(os.path.join(SHARED, "obs.dat"))[:40].reshape(20, 2)
  perm = np.fromfile(os.path.join(SHARED, "obs_perm2.dat"), dtype=np.int32).reshape(-1, 7)
  assert perm.shape == (77520, 7)
  assert perm[0].tolist() == ENV0_PERM
  for i in [0, 1, 57, 99, 100, 109, 77519]:
    env = data.simple2d_environment(i, layouts=SHARED)
    np.testing.assert_array_equal(env.box_centers, obs[perm[i]])
    np.testing.assert_array_equal(env.box_sizes, np.full((7, 2), 5.0))
    # The registry, a path-like folder and the reader give the same boxes.
    via_registry = data.get_world("simple2d", i, layouts=pathlib.Path(SHARED))
    np.testing.assert_array_equal(via_registry.box_centers, obs[perm[i]])
  tables = data.read_mpnet_layouts(SHARED)
  np.testing.assert_array_equal(tables.centers, obs)
  np.testing.assert_array_equal(tables.rows, perm)
  assert tables.centers.dtype == np.float64 and tables.rows.dtype == np.int32
  # The seed does not matter with MPNet's layouts.
  np.testing.assert_array_equal(
    data.simple2d_environment(3, seed=5, layouts=SHARED).box_centers, obs[perm[3]]
  )


def test_the_package_ships_no_mpnet_files():
  package = pathlib.Path(data.__file__).parent
  assert not (package / "assets").exists()
  assert not list(package.rglob("*.dat"))


def test_simple2d_generated_layouts():
  envs = [data.simple2d_environment(i) for i in range(200)]
  pool = set()
  combos = set()
  for i, env in enumerate(envs):
    assert env.env_id == i and env.name == "simple2d"
    np.testing.assert_array_equal(env.bounds, [[-20, 20], [-20, 20]])
    np.testing.assert_array_equal(env.box_sizes, np.full((7, 2), 5.0))
    centers = [tuple(c) for c in env.box_centers]
    assert len(set(centers)) == 7  # Seven distinct candidates.
    # Every 5 x 5 box lies inside the workspace, at least 2.5 from each wall.
    assert np.all(np.abs(env.box_centers) <= 15.0)
    assert np.all(np.abs(env.box_centers) + 2.5 <= 20.0)
    pool |= set(centers)
    combos.add(frozenset(centers))
  assert len(pool) == 20  # One pool of exactly 20 candidates.
  assert len(combos) == 200  # Different environments differ.
  # The candidate indices of each environment are a strictly increasing
  # combination (the order of the boxes follows the candidates' order).
  candidates, _ = environments._generated_tables(0, 2, 20, 15.0, 77520)
  index = {tuple(c): j for j, c in enumerate(candidates)}
  for env in envs[:20]:
    rows = [index[tuple(c)] for c in env.box_centers]
    assert rows == sorted(rows)
  # The candidates spread over the square (uniform in [-15, 15]^2).
  assert np.ptp(candidates, axis=0).min() > 15.0


def test_simple2d_generated_layouts_are_deterministic_from_the_seed():
  for i in (0, 9, 77519):
    a = data.simple2d_environment(i)
    np.testing.assert_array_equal(a.box_centers, data.simple2d_environment(i, seed=0).box_centers)
    np.testing.assert_array_equal(
      a.box_centers, data.simple2d_environment(i, seed=0, layouts="").box_centers
    )
    np.testing.assert_array_equal(
      a.box_centers, data.get_world("simple2d", i, seed=0, layouts=None).box_centers
    )
    assert not np.array_equal(a.box_centers, data.simple2d_environment(i, seed=1).box_centers)
  # Fresh tables (no cache) give the same layouts.
  before = data.simple2d_environment(42).box_centers
  environments._generated_tables.cache_clear()
  np.testing.assert_array_equal(data.simple2d_environment(42).box_centers, before)


def test_generated_layouts_differ_from_mpnet_layouts(mpnet_files):
  a = data.simple2d_environment(0)
  b = data.simple2d_environment(0, layouts=SHARED)
  assert not {tuple(c) for c in a.box_centers} & {tuple(c) for c in b.box_centers}


def _copy_layouts(tmp_path):
  folder = tmp_path / "layouts"
  folder.mkdir()
  for name in ("obs.dat", "obs_perm2.dat"):
    shutil.copyfile(os.path.join(SHARED, name), folder / name)  # Writable copies.
  return folder


def test_mpnet_layout_errors_name_the_file_and_the_problem(tmp_path, mpnet_files):
  with pytest.raises(ValueError, match=r"folder '.*nowhere' does not exist"):
    data.simple2d_environment(0, layouts=tmp_path / "nowhere")
  with pytest.raises(ValueError, match="must be a folder path"):
    data.simple2d_environment(0, layouts=3)
  folder = _copy_layouts(tmp_path)
  os.remove(folder / "obs_perm2.dat")
  with pytest.raises(ValueError, match=r"obs_perm2\.dat' does not exist"):
    data.read_mpnet_layouts(folder)
  with pytest.raises(ValueError, match=r"obs_perm2\.dat' does not exist"):
    data.simple2d_environment(0, layouts=folder)

  perm = np.fromfile(os.path.join(SHARED, "obs_perm2.dat"), dtype=np.int32).reshape(-1, 7)
  perm[:-1].tofile(folder / "obs_perm2.dat")  # One row short.
  with pytest.raises(ValueError, match=r"obs_perm2\.dat' has 2170532 bytes; expected 2170560"):
    data.read_mpnet_layouts(folder)
  bad = perm.copy()
  bad[123, 4] = 20
  bad.tofile(folder / "obs_perm2.dat")
  with pytest.raises(ValueError, match=r"obs_perm2\.dat': row 123 holds index 20, out of range"):
    data.read_mpnet_layouts(folder)
  bad[123, 4] = -1
  bad.tofile(folder / "obs_perm2.dat")
  with pytest.raises(ValueError, match=r"row 123 holds index -1, out of range"):
    data.read_mpnet_layouts(folder)
  bad = perm.copy()
  bad[7, 1] = bad[7, 0]
  bad.tofile(folder / "obs_perm2.dat")
  with pytest.raises(ValueError, match=r"row 7 is .* which repeats a candidate"):
    data.read_mpnet_layouts(folder)
  perm.tofile(folder / "obs_perm2.dat")

  obs = np.fromfile(os.path.join(SHARED, "obs.dat"))
  obs[:39].tofile(folder / "obs.dat")  # 39 values: one short of 20 x 2.
  with pytest.raises(ValueError, match=r"obs\.dat' has 312 bytes; expected raw float64"):
    data.read_mpnet_layouts(folder)
  (folder / "obs.dat").write_bytes(obs.tobytes() + b"\0")
  with pytest.raises(ValueError, match=r"obs\.dat' has 32017 bytes"):
    data.read_mpnet_layouts(folder)
  bad = obs.copy()
  bad[5] = np.nan
  bad.tofile(folder / "obs.dat")
  with pytest.raises(ValueError, match=r"obs\.dat': candidate centre 2 is \[.*nan\]"):
    data.read_mpnet_layouts(folder)
  bad[5] = 25.0
  bad.tofile(folder / "obs.dat")
  with pytest.raises(ValueError, match=r"candidate centre 2 .* inside the workspace"):
    data.read_mpnet_layouts(folder)
  # Repaired files read back as MPNet's, also after a cached read of bad ones.
  obs.tofile(folder / "obs.dat")
  np.testing.assert_array_equal(
    data.simple2d_environment(5, layouts=folder).box_centers,
    data.simple2d_environment(5, layouts=SHARED).box_centers,
  )


def test_changed_layout_files_are_read_again(tmp_path, mpnet_files):
  folder = _copy_layouts(tmp_path)
  first = data.simple2d_environment(0, layouts=folder).box_centers
  obs = np.fromfile(folder / "obs.dat")
  obs[:40] = -obs[:40]
  obs.tofile(folder / "obs.dat")
  os.utime(folder / "obs.dat", ns=(1, 1))  # Another stamp, even within one clock tick.
  np.testing.assert_array_equal(data.simple2d_environment(0, layouts=folder).box_centers, -first)
  assert data.read_mpnet_layouts(folder).sha256 != data.read_mpnet_layouts(SHARED).sha256


def test_world_registry():
  assert data.world_names()[:2] == ("simple2d", "complex3d")
  assert environments.num_environments("simple2d") == 77520 == math.comb(20, 7)
  assert environments.num_environments("complex3d") == math.comb(20, 10)
  assert (environments.env_dim("simple2d"), environments.env_dim("complex3d")) == (2, 3)
  np.testing.assert_array_equal(
    data.get_world("complex3d", 4, seed=2).box_centers,
    data.complex3d_environment(4, seed=2).box_centers,
  )
  np.testing.assert_array_equal(
    data.make_environment("simple2d", 4, 1).box_centers,
    data.simple2d_environment(4, seed=1).box_centers,
  )
  for call in (
    lambda: data.get_world("simple3d", 0),
    lambda: environments.num_environments("simple3d"),
    lambda: environments.env_dim(None),
  ):
    with pytest.raises(ValueError, match=r"Unknown world .*registered worlds are \('simple2d', "):
      call()
  with pytest.raises(ValueError, match=r"World 'complex3d' takes no option 'layouts'"):
    data.get_world("complex3d", 0, layouts=SHARED)
  with pytest.raises(ValueError, match="Simple2D environment id"):
    data.get_world("simple2d", 77520)


def test_register_world(monkeypatch):
  monkeypatch.setattr(environments, "_WORLDS", dict(environments._WORLDS))

  def corridor(i, *, seed=0, width=2.0):
    centers = [[0.0, 5.0 + i + seed]]
    return data.Environment("corridor", i, [[-10, 10], [-10, 10]], centers, [[20.0, width]])

  data.register_world("corridor", corridor, num_envs=3, bounds=[[-10, 10], [-10, 10]])
  assert data.world_names() == ("simple2d", "complex3d", "corridor")
  env = data.get_world("corridor", 1, seed=2, width=4.0)
  np.testing.assert_array_equal(env.box_centers, [[0.0, 8.0]])
  np.testing.assert_array_equal(env.box_sizes, [[20.0, 4.0]])
  assert environments.num_environments("corridor") == 3
  assert environments.env_dim("corridor") == 2
  robot = environments.world_robot("corridor")
  assert robot.is_point and robot.dof == 2
  np.testing.assert_array_equal(robot.upper, [10.0, 10.0])
  world = env.world()
  np.testing.assert_array_equal(world.box_centers, env.box_centers)
  assert world.only_axis_aligned_boxes and world.cloud is None
  with pytest.raises(ValueError, match=r"World 'corridor' takes no option 'layouts'.*\('width',\)"):
    data.get_world("corridor", 0, layouts=SHARED)
  with pytest.raises(ValueError, match="takes no `seed` keyword"):
    data.register_world("bad", lambda i: corridor(i), num_envs=1, bounds=[[-10, 10], [-10, 10]])
  with pytest.raises(ValueError, match="`num_envs` must be an int >= 1, got 0"):
    data.register_world("bad", corridor, num_envs=0, bounds=[[-10, 10], [-10, 10]])
  with pytest.raises(ValueError, match="must be callable"):
    data.register_world("bad", None, num_envs=1, bounds=[[-10, 10], [-10, 10]])
  assert "bad" not in data.world_names()


@pytest.mark.parametrize("bad", [-1, 77520, 10**6, 1.5, "3", True])
def test_simple2d_out_of_range(bad):
  with pytest.raises(ValueError, match="Simple2D environment id"):
    data.simple2d_environment(bad)


@pytest.mark.parametrize("bad", [-1, math.comb(20, 10), 2.0])
def test_complex3d_out_of_range(bad):
  with pytest.raises(ValueError, match="Complex3D environment id"):
    data.complex3d_environment(bad)


def test_clouds_inside_their_boxes_2d():
  env = data.simple2d_environment(3)
  cloud = env.sample_cloud(0)
  assert cloud.shape == (1400, 2) and cloud.dtype == np.float32
  for k in range(7):
    part = cloud[200 * k : 200 * (k + 1)].astype(np.float64)
    assert _inside(part, env.box_centers[k], env.box_sizes[k]).all()
    # Uniform in a 5-wide box: the mean is within 0.6 of the centre (se ~0.1).
    assert np.all(np.abs(part.mean(0) - env.box_centers[k]) < 0.6)
    # Spread over the box: the range covers most of each side.
    assert np.all(np.ptp(part, axis=0) > 4.0)


def test_clouds_reproducible():
  env = data.simple2d_environment(5)
  np.testing.assert_array_equal(env.sample_cloud(7), env.sample_cloud(7))
  np.testing.assert_array_equal(env.sample_cloud(7), env.sample_cloud(np.random.default_rng(7)))
  assert not np.array_equal(env.sample_cloud(7), env.sample_cloud(8))


def test_complex3d_layout():
  env = data.complex3d_environment(0, seed=0)
  assert env.bounds.tolist() == [[-20, 20]] * 3
  np.testing.assert_array_equal(
    env.box_sizes,
    [
      [5, 5, 10],
      [5, 10, 5],
      [5, 10, 10],
      [10, 5, 5],
      [10, 5, 10],
      [10, 10, 5],
      [10, 10, 10],
      [5, 5, 5],
      [10, 10, 10],
      [5, 5, 5],
    ],
  )
  assert np.all(np.abs(env.box_centers) <= 15)
  # Golden first centre, printed once.
  np.testing.assert_allclose(
    env.box_centers[0],
    [-5.493761744019647, -6.0259797704865985, 5.654699308607118],
    rtol=0,
    atol=1e-12,
  )
  # Ten distinct candidates, all from one pool of exactly 20 points.
  combos = []
  pool = set()
  for i in range(60):
    centers = data.complex3d_environment(i, seed=0).box_centers
    assert len({tuple(c) for c in centers}) == 10
    pool |= {tuple(c) for c in centers}
    combos.append(frozenset(tuple(c) for c in centers))
  assert len(pool) == 20
  assert len(set(combos)) == 60
  # Reproducible, and the seed changes the candidates.
  np.testing.assert_array_equal(
    data.complex3d_environment(7).box_centers, data.complex3d_environment(7, seed=0).box_centers
  )
  assert not np.array_equal(
    data.complex3d_environment(7, seed=1).box_centers, data.complex3d_environment(7).box_centers
  )


def test_complex3d_cloud_2000_inside_boxes():
  env = data.complex3d_environment(2)
  cloud = env.sample_cloud(1)
  assert cloud.shape == (2000, 3)
  for k in range(10):
    part = cloud[200 * k : 200 * (k + 1)].astype(np.float64)
    assert _inside(part, env.box_centers[k], env.box_sizes[k]).all()


def test_unrank_combination_matches_itertools():
  for n, k in [(6, 3), (8, 2), (7, 7), (5, 1)]:
    expected = [list(c) for c in itertools.combinations(range(n), k)]
    got = [environments._unrank_combination(r, n, k) for r in range(len(expected))]
    assert got == expected


def test_sample_free_is_free_and_in_bounds():
  env = data.simple2d_environment(11)
  points = env.sample_free(0, 500, clearance=0.5)
  assert points.shape == (500, 2)
  assert np.all(np.abs(points) <= 20)
  grown = env.box_sizes + 1.0
  for c, s in zip(env.box_centers, grown, strict=True):
    assert not _inside(points, c, s).any()
  np.testing.assert_array_equal(points, points.astype(np.float32).astype(np.float64))
  np.testing.assert_array_equal(points, env.sample_free(0, 500, clearance=0.5))


def test_in_collision_matches_brute_force():
  env = data.complex3d_environment(4)
  rng = np.random.default_rng(0)
  points = rng.uniform(-20, 20, size=(300, 3))
  points[:10] = env.box_centers[0] + env.box_sizes[0] / 2  # Exactly on a corner: inside.
  expected = np.zeros(300, bool)
  for c, s in zip(env.box_centers, env.box_sizes, strict=True):
    expected |= _inside(points, c, s)
  np.testing.assert_array_equal(env.in_collision(points), expected)
  assert expected[:10].all()


def test_environment_validation():
  with pytest.raises(ValueError, match="bounds"):
    data.Environment("x", -1, [[1, 0], [0, 1]], [[0.5, 0.5]], [[1, 1]])
  with pytest.raises(ValueError, match="box_sizes"):
    data.Environment("x", -1, [[0, 1], [0, 1]], [[0.5, 0.5]], [[1, 1, 1]])
  with pytest.raises(ValueError, match="rng"):
    data.simple2d_environment(0).sample_cloud("seed")
  with pytest.raises(ValueError, match="free space looks empty"):
    data.Environment("x", -1, [[0, 1], [0, 1]], [[0.5, 0.5]], [[2, 2]]).sample_free(0, 3)
