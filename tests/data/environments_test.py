"""Tests of mpnet_jax.data.environments: MPNet layouts, clouds, free-space sampling."""

import itertools
import math
import os

import numpy as np
import pytest

from mpnet_jax import data
from mpnet_jax.data import environments

SHARED = os.path.join(os.path.dirname(__file__), "..", "..", "..", "shared", "mpnet_simple2d")
SHARED = os.environ.get("MPNET_SIMPLE2D_DIR", SHARED)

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


def test_simple2d_env0_golden():
  env = data.simple2d_environment(0)
  np.testing.assert_array_equal(env.box_centers, ENV0_CENTERS)
  np.testing.assert_array_equal(env.box_sizes, np.full((7, 2), 5.0))
  np.testing.assert_array_equal(env.bounds, [[-20, 20], [-20, 20]])
  assert env.dim == 2 and env.num_boxes == 7 and env.cloud_size == 1400


@pytest.mark.skipif(not os.path.isdir(SHARED), reason="MPNet's raw Simple2D files are not here")
def test_simple2d_matches_mpnet_files():
  obs = np.fromfile(os.path.join(SHARED, "obs.dat"))[:40].reshape(20, 2)
  perm = np.fromfile(os.path.join(SHARED, "obs_perm2.dat"), dtype=np.int32).reshape(-1, 7)
  assert perm.shape == (77520, 7)
  assert perm[0].tolist() == ENV0_PERM
  for i in [0, 1, 57, 99, 100, 109, 77519]:
    np.testing.assert_array_equal(data.simple2d_environment(i).box_centers, obs[perm[i]])


def test_simple2d_packaged_asset_and_licence():
  import importlib.resources

  root = importlib.resources.files("mpnet_jax.data").joinpath("assets", "simple2d")
  assert "MIT License" in root.joinpath("LICENSE").read_text()
  assert len(root.joinpath("obs_perm2.dat").read_bytes()) == 77520 * 7 * 4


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
