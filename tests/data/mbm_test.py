"""Tests for mpnet_jax.data.mbm: MotionBenchMaker's scenes and requests, and surface clouds."""

import os
import tarfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from mpnet_jax import worlds
from mpnet_jax.data import mbm
from mpnet_jax.robots import panda as panda_lib
from tests.shared_data import PANDA_MBM

TARBALL = os.path.join(PANDA_MBM, "problems.tar.bz2")

pytestmark = pytest.mark.skipif(
  not os.path.isfile(TARBALL), reason=f"MotionBenchMaker's problems are not in {PANDA_MBM}"
)


@pytest.fixture(scope="module")
def problems():
  return mbm.load_problems(PANDA_MBM)


@pytest.fixture(scope="module")
def robot():
  return panda_lib.panda(
    urdf=os.path.join(PANDA_MBM, "panda_spherized.urdf"),
    srdf=os.path.join(PANDA_MBM, "panda.srdf"),
  )


# Signed distances to the primitives' surfaces, from first principles (float64; < 0 inside).


def _box_sdf(p, centre, size, rot):
  q = np.abs((p - centre) @ rot) - 0.5 * size
  return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)


def _cylinder_sdf(p, centre, rot, radius, height):
  local = (p - centre) @ rot
  dr = np.hypot(local[..., 0], local[..., 1]) - radius
  dz = np.abs(local[..., 2]) - 0.5 * height
  return np.minimum(np.maximum(dr, dz), 0) + np.hypot(np.maximum(dr, 0), np.maximum(dz, 0))


def _sphere_sdf(p, centre, radius):
  return np.linalg.norm(p - centre, axis=-1) - radius


def _sdfs(world, p):
  """`[..., P]` signed distances of points `p [..., 3]` to every primitive of `world`."""
  rots = world.box_rotations
  if rots is None:
    rots = np.tile(np.eye(3), (len(world.box_sizes), 1, 1))
  out = [_box_sdf(p, *b) for b in zip(world.box_centers, world.box_sizes, rots, strict=True)]
  out += [
    _cylinder_sdf(p, *c)
    for c in zip(
      world.cylinder_centers,
      world.cylinder_rotations,
      world.cylinder_radii,
      world.cylinder_heights,
      strict=True,
    )
  ]
  out += [_sphere_sdf(p, *s) for s in zip(world.sphere_centers, world.sphere_radii, strict=True)]
  return np.stack(out, -1)


def _member(name):
  with tarfile.open(TARBALL, "r:bz2") as archive:
    return archive.extractfile(name).read()


def _leaves_equal(a, b):
  la, ta = jax.tree_util.tree_flatten(a)
  lb, tb = jax.tree_util.tree_flatten(b)
  assert ta == tb
  for x, y in zip(la, lb, strict=True):
    np.testing.assert_array_equal(x, y)


# ---------------------------------------------------------------------------
# Loading.


def test_the_tarball_holds_700_sorted_problems(problems):
  assert len(problems) == 700
  keys = [(p.family, p.index) for p in problems]
  assert keys == sorted(keys)
  assert keys == [(f, i) for f in sorted(mbm.FAMILIES) for i in range(1, 101)]
  for p in problems:
    assert p.start.shape == (7,) and p.goal.shape == (7,)
    assert p.start.dtype == np.float64 and np.all(np.isfinite(p.goal))
    assert p.world.dim == 3 and p.world.cloud is None and p.world.margin == 0
    np.testing.assert_array_equal(p.world.bounds, mbm.PANDA_WORKSPACE)


def test_an_extracted_folder_equals_the_tarball(problems, tmp_path):
  with tarfile.open(TARBALL, "r:bz2") as archive:
    members = [m for m in archive.getmembers() if m.name.startswith("problems/box_panda/")]
    assert len([m for m in members if m.isfile()]) == 200
    archive.extractall(tmp_path, members=members, filter="data")
  folder = mbm.load_problems(str(tmp_path))
  want = [p for p in problems if p.family == "box"]
  assert [(p.family, p.index) for p in folder] == [(p.family, p.index) for p in want]
  for got, ref in zip(folder, want, strict=True):
    _leaves_equal(got.world, ref.world)
    np.testing.assert_array_equal(got.start, ref.start)
    np.testing.assert_array_equal(got.goal, ref.goal)
  # Families filter; margins and bounds reach the worlds.
  padded = mbm.load_problems(str(tmp_path), families=("box",), margin=0.01)
  assert len(padded) == 100 and all(p.world.margin == 0.01 for p in padded)
  with pytest.raises(ValueError, match="no problems"):
    mbm.load_problems(str(tmp_path), families=("cage",))
  with pytest.raises(ValueError, match="cone_family"):
    mbm.load_problems(str(tmp_path), families=("cone_family",))
  with pytest.raises(FileNotFoundError, match="problems.tar.bz2"):
    mbm.load_problems(str(tmp_path / "nowhere"))


# ---------------------------------------------------------------------------
# Parsing.


def _pose(position, xyzw=(0, 0, 0, 1)):
  return {"position": list(position), "orientation": list(xyzw)}


def _scene(*objects):
  return {"world": {"collision_objects": list(objects)}}


def test_parse_scene_reads_boxes_cylinders_and_spheres():
  s = np.sqrt(0.5)
  scene = _scene(
    {
      "id": "yawed",
      "primitives": [{"type": "box", "dimensions": [0.4, 0.1, 0.2]}],
      "primitive_poses": [_pose([1.0, 2.0, 3.0], [0, 0, s, s])],  # 90 degrees about z
    },
    {
      "id": "can",
      "primitives": [
        {"type": "cylinder", "dimensions": [0.3, 0.05]},
        {"type": "sphere", "dimensions": [0.07]},
      ],
      "primitive_poses": [_pose([0.5, 0.0, 0.1]), _pose([0.0, -0.5, 0.2])],
    },
  )
  world = mbm.parse_scene(scene, "hand.yaml")
  np.testing.assert_allclose(
    world.box_rotations[0], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], rtol=0, atol=1e-15
  )
  np.testing.assert_array_equal(world.box_centers, [[1.0, 2.0, 3.0]])
  np.testing.assert_array_equal(world.box_sizes, [[0.4, 0.1, 0.2]])
  # Its long side (local x, 0.4) now lies along world y: 0.18 along y is inside, along x is not.
  over = worlds.geometry.box_overlap(
    np,
    np.array([[1.0, 2.18, 3.0], [1.18, 2.0, 3.0]]),
    0.0,
    world.box_centers,
    0.5 * world.box_sizes,
    world.box_rotations,
  )
  np.testing.assert_array_equal(over[:, 0], [True, False])
  np.testing.assert_array_equal(world.cylinder_heights, [0.3])  # [height, radius]
  np.testing.assert_array_equal(world.cylinder_radii, [0.05])
  np.testing.assert_array_equal(world.cylinder_centers, [[0.5, 0.0, 0.1]])
  np.testing.assert_allclose(world.cylinder_rotations[0], np.eye(3), rtol=0, atol=0)
  np.testing.assert_array_equal(world.sphere_radii, [0.07])
  np.testing.assert_array_equal(world.sphere_centers, [[0.0, -0.5, 0.2]])
  # The quaternion is normalised first; one matrix for (x, y, z, w) and for its negation.
  np.testing.assert_allclose(
    mbm.quaternion_matrix([0, 0, 2, 2]), world.box_rotations[0], rtol=0, atol=1e-15
  )
  np.testing.assert_allclose(
    mbm.quaternion_matrix([0, 0, -s, -s]), world.box_rotations[0], rtol=0, atol=1e-15
  )


def test_parse_scene_and_request_name_the_file_and_the_field():
  cone = _scene(
    {
      "id": "c",
      "primitives": [{"type": "cone", "dimensions": [0.1, 0.1]}],
      "primitive_poses": [_pose([0, 0, 0])],
    }
  )
  with pytest.raises(ValueError, match=r"cone\.yaml.*type.*cone"):
    mbm.parse_scene(cone, "cone.yaml")
  bad_dims = _scene(
    {
      "id": "b",
      "primitives": [{"type": "box", "dimensions": [0.1, 0.1]}],
      "primitive_poses": [_pose([0, 0, 0])],
    }
  )
  with pytest.raises(ValueError, match=r"dims\.yaml.*dimensions"):
    mbm.parse_scene(bad_dims, "dims.yaml")
  with pytest.raises(ValueError, match=r"empty\.yaml.*world"):
    mbm.parse_scene({}, "empty.yaml")

  text = _member("problems/box_panda/request0001.yaml")
  request = yaml.safe_load(text)
  start, goal = mbm.parse_request(request, "request0001.yaml")
  assert start.shape == goal.shape == (7,)
  names = request["start_state"]["joint_state"]["name"]
  want = [
    request["start_state"]["joint_state"]["position"][names.index(j)] for j in mbm.PANDA_JOINTS
  ]
  np.testing.assert_array_equal(start, want)
  # A start without panda_joint5.
  k = names.index("panda_joint5")
  del request["start_state"]["joint_state"]["name"][k]
  del request["start_state"]["joint_state"]["position"][k]
  with pytest.raises(ValueError, match=r"request0001\.yaml.*panda_joint5"):
    mbm.parse_request(request, "request0001.yaml")
  # A goal without panda_joint3.
  request = yaml.safe_load(text)
  constraints = request["goal_constraints"][0]["joint_constraints"]
  constraints[:] = [c for c in constraints if c["joint_name"] != "panda_joint3"]
  with pytest.raises(ValueError, match=r"goal\.yaml.*panda_joint3"):
    mbm.parse_request(request, "goal.yaml")


# ---------------------------------------------------------------------------
# Starts and goals with this robot model.


def _padded(world, boxes, cylinders):
  """`world` with empty far-away boxes and cylinders up to the counts (one shape for all)."""
  return worlds.pad_world(world, boxes=boxes, cylinders=cylinders)


def test_exactly_one_start_or_goal_is_invalid(problems, robot):
  invalid = []
  for p in problems:
    hit = worlds.states_collide_f64(robot, p.world, np.stack([p.start, p.goal]))
    invalid += [
      (p.family, p.index, which) for which, h in zip(("start", "goal"), hit, strict=True) if h
    ]
  assert invalid == [("table_pick", 41, "goal")]

  # Why: a hand sphere penetrates the box Object3 by about 3.6 mm.
  p = next(p for p in problems if (p.family, p.index) == ("table_pick", 41))
  centres = robot.fk(p.goal)
  depth = robot.radii[:, None] - _sdfs(p.world, centres)  # [B, obstacles]
  b, k = np.unravel_index(np.argmax(depth), depth.shape)
  assert robot.fk.link_names[robot.fk.sphere_link[b]] == "panda_hand"
  assert 0.0033 < depth[b, k] < 0.0039, depth[b, k]
  assert np.sort(depth.ravel())[-2] < 0  # The only overlap.
  scene = yaml.safe_load(_member("problems/table_pick_panda/scene0041.yaml"))
  (object3,) = [o for o in scene["world"]["collision_objects"] if o["id"] == "Object3"]
  np.testing.assert_array_equal(p.world.box_centers[k], object3["primitive_poses"][0]["position"])
  np.testing.assert_array_equal(p.world.box_sizes[k], object3["primitives"][0]["dimensions"])
  assert not worlds.states_collide_f64(robot, p.world, p.start)

  # JAX float32 agrees on all 1400 states (one program: the worlds padded to one shape).
  boxes = max(len(p.world.box_sizes) for p in problems)
  cylinders = max(len(p.world.cylinder_radii) for p in problems)
  stacked = jax.tree_util.tree_map(
    lambda *xs: np.stack(xs), *[_padded(p.world, boxes, cylinders) for p in problems]
  )
  q = jnp.asarray(np.stack([np.stack([p.start, p.goal]) for p in problems]), jnp.float32)
  got = jax.jit(jax.vmap(lambda w, q: worlds.state_collides(robot, w, q)))(stacked, q)
  want = np.zeros((700, 2), bool)
  want[[i for i, p in enumerate(problems) if (p.family, p.index) == ("table_pick", 41)], 1] = True
  np.testing.assert_array_equal(np.asarray(got), want)


# ---------------------------------------------------------------------------
# Point clouds.


def _handmade_world():
  """A yawed box, a tilted cylinder through it, a sphere partly inside it; bounds crop one."""
  yaw = mbm.quaternion_matrix([0, 0, np.sin(0.3), np.cos(0.3)])
  tilt = mbm.quaternion_matrix([np.sin(0.4), 0, 0, np.cos(0.4)])
  return worlds.make_world(
    np.array([[-1.0, 1.0], [-1.0, 1.0], [-1.0, 0.25]]),  # The cylinder reaches z = 0.33.
    box_centers=[[0.0, 0.0, 0.0]],
    box_sizes=[[0.6, 0.4, 0.3]],
    box_rotations=[yaw],
    cylinder_centers=[[0.25, 0.0, 0.1]],
    cylinder_rotations=[tilt],
    cylinder_radii=[0.08],
    cylinder_heights=[0.5],
    sphere_centers=[[-0.15, 0.0, 0.05]],
    sphere_radii=[0.12],
  )


def test_sample_cloud_lies_on_exposed_surfaces_within_bounds(problems):
  world = _handmade_world()
  # The sphere's centre lies inside the box: much of its surface is hidden, and must be dropped.
  assert _box_sdf(world.sphere_centers[0], world.box_centers[0], world.box_sizes[0],
                  world.box_rotations[0]) < -0.05  # fmt: skip
  cloud = mbm.sample_cloud(world, 3000, seed=0)
  assert cloud.shape == (3000, 3) and cloud.dtype == np.float64
  np.testing.assert_array_equal(cloud, mbm.sample_cloud(world, 3000, seed=0))
  assert not np.array_equal(cloud, mbm.sample_cloud(world, 3000, seed=1))
  sdf = _sdfs(world, cloud)  # [M, 3]
  assert np.abs(sdf).min(-1).max() < 1e-9  # On some primitive's surface.
  assert sdf.min() >= -1e-3  # Never deeper than the documented 1 mm inside another.
  assert np.all((cloud >= world.bounds[:, 0]) & (cloud <= world.bounds[:, 1]))
  # Every primitive contributes.
  assert np.all((np.abs(sdf) < 1e-9).sum(0) >= 20)
  # A real scene.
  scene = problems[0].world
  cloud = mbm.sample_cloud(scene, 1000, seed=3)
  sdf = _sdfs(scene, cloud)
  assert np.abs(sdf).min(-1).max() < 1e-9 and sdf.min() >= -1e-3
  assert np.all((cloud >= scene.bounds[:, 0]) & (cloud <= scene.bounds[:, 1]))


def _blocked(world, camera, points, *, step=1e-3, short=2e-3):
  """`[M]` bool, by brute force: a point of the ray from `camera` lies strictly inside a primitive.

  The ray is marched in steps of `step`, stopping `short` before the point.
  """
  out = np.zeros(len(points), bool)
  for m, p in enumerate(points):
    length = np.linalg.norm(p - camera)
    s = np.arange(0.0, length - short, step)
    samples = camera + (s / length)[:, None] * (p - camera)
    out[m] = (_sdfs(world, samples) < -1e-12).any()
  return out


def test_a_camera_sees_every_kept_point_and_no_far_side():
  world = _handmade_world()
  camera = np.array([1.5, -0.8, 0.9])
  cloud = mbm.sample_cloud(world, 400, seed=2, camera=camera)
  assert cloud.shape == (400, 3)
  np.testing.assert_array_equal(cloud, mbm.sample_cloud(world, 400, seed=2, camera=camera))
  assert not _blocked(world, camera, cloud).any()
  assert np.abs(_sdfs(world, cloud)).min(-1).max() < 1e-9

  # One axis-aligned box seen from straight ahead (+x): only its +x face, none of its far side.
  box = worlds.make_world(
    np.array([[-2.0, 2.0]] * 3), box_centers=[[0.0, 0.0, 0.0]], box_sizes=[[0.4, 0.6, 0.8]]
  )
  cloud = mbm.sample_cloud(box, 500, seed=0, camera=[3.0, 0.0, 0.0])
  np.testing.assert_allclose(cloud[:, 0], 0.2, rtol=0, atol=1e-12)
  full = mbm.sample_cloud(box, 500, seed=0)
  assert np.sum(np.abs(full[:, 0] + 0.2) < 1e-12) > 20  # Without the camera the far side is there.
  seen = mbm.visible_from(box, full, [3.0, 0.0, 0.0])
  np.testing.assert_array_equal(seen, np.abs(full[:, 0] - 0.2) < 1e-12)
  # A small box in front shadows part of the face.
  shadow = worlds.make_world(
    np.array([[-2.0, 2.0]] * 3),
    box_centers=[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
    box_sizes=[[0.4, 0.6, 0.8], [0.05, 0.1, 0.1]],
  )
  cloud = mbm.sample_cloud(shadow, 500, seed=0, camera=[3.0, 0.0, 0.0])
  assert not _blocked(shadow, np.array([3.0, 0.0, 0.0]), cloud).any()
  face = cloud[np.abs(cloud[:, 0] - 0.2) < 1e-12]
  assert len(face) > 100
  # The shadow on the face x = 0.2 of the small box's front (x = 1.025, |y|, |z| <= 0.05).
  scale = (3.0 - 0.2) / (3.0 - 1.025)
  assert not np.any(np.all(np.abs(face[:, 1:]) < 0.05 * scale - 1e-9, axis=-1))
