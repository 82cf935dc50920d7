"""Tests for mpnet_jax.data.mbm_scenes: family models, new scenes and queries, env-file worlds."""

import io
import math
import os
import tarfile

import numpy as np
import pytest
import yaml

from mpnet_jax import worlds
from mpnet_jax.data import mbm, mbm_scenes
from mpnet_jax.robots import panda as panda_lib
from tests.shared_data import PANDA_MBM

TARBALL = os.path.join(PANDA_MBM, "problems.tar.bz2")
FAMILIES = ("table_pick", "bookshelf_small")

pytestmark = pytest.mark.skipif(
  not os.path.isfile(TARBALL), reason=f"MotionBenchMaker's problems are not in {PANDA_MBM}"
)


@pytest.fixture(scope="module")
def fitted():
  """family -> (model, the family's `read_family` problems)."""
  return {f: (mbm_scenes.fit_family(PANDA_MBM, f), mbm.read_family(PANDA_MBM, f)) for f in FAMILIES}


@pytest.fixture(scope="module")
def robot():
  return panda_lib.panda(
    urdf=os.path.join(PANDA_MBM, "panda_spherized.urdf"),
    srdf=os.path.join(PANDA_MBM, "panda.srdf"),
  )


class _FixedNormal:
  """A stand-in generator whose `normal` always returns `z`: `sample_world` at chosen weights."""

  def __init__(self, z):
    self.z = np.asarray(z, np.float64)

  def normal(self, size):
    assert size == self.z.shape[0]
    return self.z.copy()


def _poses(world):
  """`(positions [O, 3], rotations [O, 3, 3])` of a world's boxes then cylinders then spheres."""
  positions = np.concatenate([world.box_centers, world.cylinder_centers, world.sphere_centers])
  eye = np.tile(np.eye(3), (len(world.sphere_radii), 1, 1))
  rotations = np.concatenate([world.box_rotations, world.cylinder_rotations, eye])
  return positions, rotations


# ---------------------------------------------------------------------------
# fit_family / sample_world.


@pytest.mark.parametrize("family", FAMILIES)
def test_the_model_gives_back_every_scene_from_its_own_deviations(fitted, family):
  model, problems = fitted[family]
  n = len(problems)
  assert n == 100 and model.family == family
  assert model.dev_placement.shape == (n, 6) and model.dev_position.shape[0] == n
  assert model.starts.shape == model.goals.shape == (n, 7)
  # The deviations are centred (the means are the scenes' means).
  np.testing.assert_allclose(model.dev_placement.mean(0), 0, atol=1e-12)
  np.testing.assert_allclose(model.dev_position.mean(0), 0, atol=1e-12)
  np.testing.assert_allclose(model.dev_rotvec.mean(0), 0, atol=1e-12)
  for i, (_, prims, (start, goal)) in enumerate(problems):
    # Weight sqrt(n - 1) on scene i alone: placement i times layout i.
    z = np.zeros(n)
    z[i] = math.sqrt(n - 1)
    got = mbm_scenes.sample_world(model, _FixedNormal(z))
    want = mbm.primitives_world(prims)
    (gp, gr), (wp, wr) = _poses(got), _poses(want)
    np.testing.assert_allclose(gp, wp, rtol=0, atol=1e-9, err_msg=f"scene {i} positions")
    np.testing.assert_allclose(gr, wr, rtol=0, atol=1e-9, err_msg=f"scene {i} rotations")
    np.testing.assert_array_equal(model.starts[i], start)
    np.testing.assert_array_equal(model.goals[i], goal)


@pytest.mark.parametrize("family", FAMILIES)
def test_sampled_scenes_hold_the_familys_primitives_with_its_spread(fitted, family):
  model, problems = fitted[family]
  first = mbm.primitives_world(problems[0][1])
  rng = np.random.default_rng(0)
  sampled = [mbm_scenes.sample_world(model, rng) for _ in range(500)]
  for w in sampled:
    np.testing.assert_array_equal(w.box_sizes, first.box_sizes)
    np.testing.assert_array_equal(w.cylinder_radii, first.cylinder_radii)
    np.testing.assert_array_equal(w.cylinder_heights, first.cylinder_heights)
    np.testing.assert_array_equal(w.sphere_radii, first.sphere_radii)
    np.testing.assert_array_equal(w.bounds, mbm.PANDA_WORKSPACE)
    assert w.cloud is None and w.margin == 0
  # Rotations stay rotations.
  rots = np.concatenate([_poses(w)[1] for w in sampled])
  np.testing.assert_allclose(np.einsum("kji,kjl->kil", rots, rots), np.eye(3) + 0 * rots, atol=1e-9)
  # Per object and axis, the positions spread as the 100 scenes' do.
  data = np.stack([_poses(mbm.primitives_world(p))[0] for _, p, _ in problems])
  new = np.stack([_poses(w)[0] for w in sampled])
  spread = data.std(axis=0)
  ratio = new.std(axis=0)[spread > 0.01] / spread[spread > 0.01]
  assert ratio.size > 0
  assert 0.7 < ratio.min() and ratio.max() < 1.4, (ratio.min(), ratio.max())
  # The same seed gives the same scene.
  again = mbm_scenes.sample_world(model, np.random.default_rng(0))
  np.testing.assert_array_equal(_poses(again)[0], _poses(sampled[0])[0])
  # spread=0 is the mean scene: the mean layout under the mean placement.
  mean = mbm_scenes.sample_world(model, np.random.default_rng(1), spread=0.0, margin=0.02)
  assert mean.margin == 0.02
  a, t = model.mean_placement
  order = [
    o for kind in ("box", "cylinder", "sphere") for o, k in enumerate(model.kinds) if k == kind
  ]
  mp, mr = _poses(mean)
  np.testing.assert_allclose(mp, model.mean_position[order] @ a.T + t, atol=1e-12)
  np.testing.assert_allclose(
    mr, np.einsum("wv,ovu->owu", a, model.mean_rotation[order]), atol=1e-12
  )


def _write_family(folder, family, scenes):
  """A `problems/<family>_panda/` tree with `scenes[i]` (parsed YAML) and the tarball's requests."""
  sub = folder / "problems" / f"{family}_panda"
  sub.mkdir(parents=True)
  with tarfile.open(TARBALL, "r:bz2") as archive:
    for i, scene in enumerate(scenes, start=1):
      request = archive.extractfile(f"problems/{family}_panda/request{i:04d}.yaml").read()
      (sub / f"request{i:04d}.yaml").write_bytes(request)
      (sub / f"scene{i:04d}.yaml").write_text(yaml.safe_dump(scene))


def _tar_scenes(family, count):
  with tarfile.open(TARBALL, "r:bz2") as archive:
    return [
      yaml.safe_load(archive.extractfile(f"problems/{family}_panda/scene{i:04d}.yaml").read())
      for i in range(1, count + 1)
    ]


def test_a_family_whose_scenes_hold_other_objects_is_refused(tmp_path):
  scenes = _tar_scenes("table_pick", 2)
  good = tmp_path / "good"
  _write_family(good, "table_pick", scenes)
  model = mbm_scenes.fit_family(str(good), "table_pick")
  assert model.dev_position.shape[0] == 2
  # One scene with an extra object.
  extra = tmp_path / "extra"
  objects = scenes[1]["world"]["collision_objects"]
  scenes[1]["world"]["collision_objects"] = objects + [dict(objects[0], id="intruder")]
  _write_family(extra, "table_pick", scenes)
  assert [len(mbm.read_family(str(extra), "table_pick")[k][1]) for k in (0, 1)] == [12, 13]
  with pytest.raises(ValueError, match="scene 2 holds other primitives than scene 1"):
    mbm_scenes.fit_family(str(extra), "table_pick")
  # The same objects with another dimension.
  scenes = _tar_scenes("table_pick", 2)
  scenes[1]["world"]["collision_objects"][0]["primitives"][0]["dimensions"][0] += 0.01
  resized = tmp_path / "resized"
  _write_family(resized, "table_pick", scenes)
  with pytest.raises(ValueError, match="other primitives"):
    mbm_scenes.fit_family(str(resized), "table_pick")


# ---------------------------------------------------------------------------
# sample_query.


def test_sample_query_gives_valid_starts_and_goals_like_the_familys(fitted, robot):
  model, _ = fitted["table_pick"]
  rng = np.random.default_rng(3)
  lower, upper = np.asarray(robot.lower), np.asarray(robot.upper)
  for _ in range(3):
    world = mbm_scenes.sample_world(model, rng)
    for _ in range(3):
      query = mbm_scenes.sample_query(model, robot, world, rng, noise=0.1)
      assert query is not None
      pair = np.stack(query)
      assert pair.shape == (2, 7) and pair.dtype == np.float64
      assert np.all(pair >= lower) and np.all(pair <= upper)
      assert not worlds.states_collide_f64(robot, world, pair).any()
      # Near one of the family's requests (noise 0.1 rad: well within 1 rad per joint).
      near = np.abs(model.starts - pair[0]).max(-1) + np.abs(model.goals - pair[1]).max(-1)
      assert near.min() < 2.0
  # Without noise, the pair is one of the family's own requests.
  world = mbm_scenes.sample_world(model, rng, spread=0.0)
  start, goal = mbm_scenes.sample_query(model, robot, world, rng, noise=0.0)
  k = np.flatnonzero((model.starts == start).all(-1) & (model.goals == goal).all(-1))
  assert k.size >= 1


def test_sample_query_is_none_when_nothing_is_valid(fitted, robot):
  model, _ = fitted["table_pick"]
  wall = worlds.make_world(
    mbm.PANDA_WORKSPACE, box_centers=[[0.0, 0.0, 0.3]], box_sizes=[[3.0, 3.0, 3.0]]
  )
  rng = np.random.default_rng(0)
  assert worlds.states_collide_f64(robot, wall, model.starts[:5]).all()
  assert mbm_scenes.sample_query(model, robot, wall, rng, noise=0.1, tries=10) is None


# ---------------------------------------------------------------------------
# world_arrays / world_from_arrays.

_FIELDS = (
  "bounds",
  "box_centers",
  "box_sizes",
  "box_rotations",
  "sphere_centers",
  "sphere_radii",
  "cylinder_centers",
  "cylinder_rotations",
  "cylinder_radii",
  "cylinder_heights",
)


def _worlds_equal(a, b):
  for field in _FIELDS:
    x, y = getattr(a, field), getattr(b, field)
    if x is None or y is None:
      assert x is None and y is None, field
    else:
      np.testing.assert_array_equal(x, y, err_msg=field)
  assert a.margin == b.margin
  if a.cloud is None or b.cloud is None:
    assert a.cloud is None and b.cloud is None
  else:
    np.testing.assert_array_equal(a.cloud, b.cloud)


def _sampled_world(fitted):
  model, _ = fitted["table_pick"]
  world = mbm_scenes.sample_world(model, np.random.default_rng(5), margin=0.01)
  return world.with_cloud(mbm.sample_cloud(world, 64, seed=0))


def test_world_arrays_round_trip_exactly(fitted):
  rotated = _sampled_world(fitted)
  balls = worlds.make_world(
    [[-1, 1], [-1, 1], [0, 2]],
    box_centers=[[0.5, 0.0, 0.1]],
    box_sizes=[[0.1, 0.2, 0.3]],
    sphere_centers=[[0.0, 0.4, 1.0], [0.1, -0.4, 1.2]],
    sphere_radii=[0.1, 0.25],
  )
  assert balls.box_rotations is None
  for world in (rotated, balls):
    arrays = mbm_scenes.world_arrays(world)
    assert all(k.startswith(mbm_scenes.WORLD_PREFIX) for k in arrays)
    assert all(np.asarray(v).dtype == np.float64 for v in arrays.values())
    _worlds_equal(mbm_scenes.world_from_arrays(arrays, world.cloud), world)
  # Through an env file's npz.
  buffer = io.BytesIO()
  np.savez(buffer, **mbm_scenes.world_arrays(rotated))
  buffer.seek(0)
  with np.load(buffer) as z:
    record = {k: z[k] for k in z.files}
  _worlds_equal(mbm_scenes.world_from_arrays(record, rotated.cloud), rotated)


def test_damaged_world_arrays_are_refused(fitted):
  world = _sampled_world(fitted)
  arrays = mbm_scenes.world_arrays(world)
  nan_size = dict(arrays, world_box_sizes=arrays["world_box_sizes"].copy())
  nan_size["world_box_sizes"][1, 2] = np.nan
  with pytest.raises(ValueError, match="box_sizes"):
    mbm_scenes.world_from_arrays(nan_size)
  sheared = dict(arrays, world_box_rotations=arrays["world_box_rotations"].copy())
  sheared["world_box_rotations"][0] *= 1.1
  with pytest.raises(ValueError, match="box_rotations.*rotation matrices"):
    mbm_scenes.world_from_arrays(sheared)
  bent = dict(arrays, world_cylinder_rotations=arrays["world_cylinder_rotations"].copy())
  bent["world_cylinder_rotations"][0, 0, 1] += 0.1
  with pytest.raises(ValueError, match="cylinder_rotations"):
    mbm_scenes.world_from_arrays(bent)
  negative = dict(arrays, world_margin=np.float64(-1.0))
  with pytest.raises(ValueError, match="margin"):
    mbm_scenes.world_from_arrays(negative)
