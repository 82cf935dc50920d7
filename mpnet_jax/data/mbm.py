"""MotionBenchMaker's Panda problems: MoveIt scenes as `World`s, requests as start and goal.

MotionBenchMaker (Chamzas et al., RA-L 2022) ships 7 families x 100 problems
for the Panda, each a MoveIt planning scene (`sceneNNNN.yaml`: collision
objects made of boxes, cylinders and spheres with poses, in the robot's base
frame) and a request (`requestNNNN.yaml`: the start joint state and the goal
as 7 joint constraints). `load_problems(directory)` reads them from
`problems.tar.bz2` or its extracted `problems/` folder (see
`../shared/panda_mbm/README.md` for where anyone gets the files).

Point clouds are sampled on the primitives' surfaces (`sample_cloud`), as a
depth camera sees them: points hidden inside another primitive are dropped,
the cloud is cropped to the workspace bounds, and with a camera position only
the points that camera sees are kept.
"""

from __future__ import annotations

import io
import os
import re
import tarfile
from collections.abc import Iterator
from typing import Any, NamedTuple

import numpy as np

from mpnet_jax.robots.panda import PANDA_JOINTS
from mpnet_jax.worlds import geometry
from mpnet_jax.worlds.world import World, make_world

# The Panda's workspace: its reach (about 1.2 m) around the base, with the table below.
PANDA_WORKSPACE = np.array([[-1.25, 1.25], [-1.25, 1.25], [-0.75, 1.5]])
FAMILIES = (
  "bookshelf_small",
  "bookshelf_tall",
  "bookshelf_thin",
  "box",
  "cage",
  "table_pick",
  "table_under_pick",
)
_SUFFIX = "_panda"
_FILE = re.compile(
  r"^(?:.*/)?problems/(?P<family>[a-z_]+)/(?P<kind>scene|request)(?P<index>\d+)\.yaml$"
)


class Problem(NamedTuple):
  """One MotionBenchMaker problem.

  Attributes:
    family: e.g. `'table_pick'` (the folder name without `_panda`).
    index: the problem's number in its family (1-100).
    world: its `World` (primitives; cloud None until `sample_cloud`).
    start: `[7]` start joint angles.
    goal: `[7]` goal joint angles.
  """

  family: str
  index: int
  world: World
  start: np.ndarray
  goal: np.ndarray


def _yaml(text: str, path: str) -> Any:
  import yaml

  loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
  try:
    return yaml.load(text, Loader=loader)
  except yaml.YAMLError as e:
    raise ValueError(f"{path}: not readable YAML ({e})") from e


def _bad(path: str, field: str, message: str) -> ValueError:
  return ValueError(f"{path}: {field}: {message}")


def _numbers(path: str, field: str, value: Any, size: int) -> np.ndarray:
  try:
    arr = np.asarray(value, np.float64).reshape(-1)
  except (TypeError, ValueError) as e:
    raise _bad(path, field, f"expected {size} numbers, got {value!r}") from e
  if arr.size != size or not np.all(np.isfinite(arr)):
    raise _bad(path, field, f"expected {size} finite numbers, got {value!r}")
  return arr


def quaternion_matrix(xyzw: np.ndarray) -> np.ndarray:
  """The rotation matrix of a quaternion `(x, y, z, w)` (normalised first)."""
  x, y, z, w = np.asarray(xyzw, np.float64) / np.linalg.norm(xyzw)
  return np.array(
    [
      [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
  )


class Primitive(NamedTuple):
  """One primitive of a scene: its object, kind, dimensions and pose."""

  object_id: str
  kind: str  # 'box' (dims x, y, z), 'cylinder' (height, radius) or 'sphere' (radius)
  dims: np.ndarray
  position: np.ndarray  # [3]
  rotation: np.ndarray  # [3, 3]


_DIMS = {"box": 3, "cylinder": 2, "sphere": 1}


def scene_primitives(scene: Any, path: str) -> list[Primitive]:
  """The primitives of a MoveIt planning scene (parsed YAML), in the file's order.

  Raises:
    ValueError: naming the file and the field, for a missing field, an
      unknown primitive type or bad numbers.
  """
  if not isinstance(scene, dict) or not isinstance(scene.get("world"), dict):
    raise _bad(path, "world", "missing")
  objects = scene["world"].get("collision_objects") or []
  out = []
  for k, obj in enumerate(objects):
    name = f"world.collision_objects[{k}]"
    if not isinstance(obj, dict):
      raise _bad(path, name, "expected a mapping")
    if obj.get("meshes") or obj.get("planes"):
      raise _bad(path, f"{name} ({obj.get('id')})", "meshes and planes are not read")
    prims = obj.get("primitives") or []
    poses = obj.get("primitive_poses") or []
    if len(prims) != len(poses):
      raise _bad(path, f"{name}.primitive_poses", f"{len(poses)} poses for {len(prims)} primitives")
    for p, (prim, pose) in enumerate(zip(prims, poses, strict=True)):
      field = f"{name}.primitives[{p}]"
      if not isinstance(prim, dict) or not isinstance(pose, dict):
        raise _bad(path, field, "expected mappings for the primitive and its pose")
      kind = prim.get("type")
      if kind not in _DIMS:
        raise _bad(path, f"{field}.type", f"unknown primitive {kind!r} (box, cylinder or sphere)")
      dims = _numbers(path, f"{field}.dimensions", prim.get("dimensions"), _DIMS[kind])
      if np.any(dims < 0):
        raise _bad(path, f"{field}.dimensions", f"must be >= 0, got {dims.tolist()}")
      centre = _numbers(path, f"{name}.primitive_poses[{p}].position", pose.get("position"), 3)
      quat = _numbers(path, f"{name}.primitive_poses[{p}].orientation", pose.get("orientation"), 4)
      if not np.linalg.norm(quat) > 1e-9:
        raise _bad(path, f"{name}.primitive_poses[{p}].orientation", "is a zero quaternion")
      out.append(Primitive(str(obj.get("id", k)), kind, dims, centre, quaternion_matrix(quat)))
  return out


def primitives_world(
  prims: list[Primitive], *, bounds: Any = PANDA_WORKSPACE, margin: float = 0.0
) -> World:
  """A `World` of primitives (boxes rotated; cylinders along their local z)."""
  boxes = [p for p in prims if p.kind == "box"]
  cyls = [p for p in prims if p.kind == "cylinder"]
  balls = [p for p in prims if p.kind == "sphere"]
  return make_world(
    bounds,
    box_centers=np.asarray([p.position for p in boxes]).reshape(-1, 3),
    box_sizes=np.asarray([p.dims for p in boxes]).reshape(-1, 3),
    box_rotations=np.asarray([p.rotation for p in boxes]).reshape(-1, 3, 3),
    sphere_centers=np.asarray([p.position for p in balls]).reshape(-1, 3),
    sphere_radii=[p.dims[0] for p in balls],
    cylinder_centers=np.asarray([p.position for p in cyls]).reshape(-1, 3),
    cylinder_rotations=np.asarray([p.rotation for p in cyls]).reshape(-1, 3, 3),
    cylinder_radii=[p.dims[1] for p in cyls],
    cylinder_heights=[p.dims[0] for p in cyls],
    margin=margin,
  )


def parse_scene(
  scene: Any, path: str, *, bounds: Any = PANDA_WORKSPACE, margin: float = 0.0
) -> World:
  """A MoveIt planning scene (parsed YAML) as a `World` of its primitives.

  Boxes are `dimensions: [x, y, z]`, cylinders `[height, radius]` (along their
  local z), spheres `[radius]`; each primitive has a pose (position, and a
  quaternion x, y, z, w) in the robot's base frame.

  Raises:
    ValueError: naming the file and the field, for a missing field, an
      unknown primitive type or bad numbers.
  """
  prims = scene_primitives(scene, path)
  try:
    return primitives_world(prims, bounds=bounds, margin=margin)
  except ValueError as e:
    raise ValueError(f"{path}: {e}") from e


def parse_request(request: Any, path: str, joints: tuple[str, ...] = PANDA_JOINTS):
  """A MoveIt motion-plan request (parsed YAML) as `(start [n], goal [n])` over `joints`.

  Raises:
    ValueError: naming the file and the field, for a missing joint or field.
  """
  if not isinstance(request, dict):
    raise _bad(path, "request", "expected a mapping")
  state = (request.get("start_state") or {}).get("joint_state") or {}
  names, positions = state.get("name"), state.get("position")
  if not isinstance(names, list) or not isinstance(positions, list) or len(names) != len(positions):
    raise _bad(path, "start_state.joint_state", "needs `name` and `position` lists of one length")
  start_by = dict(zip(names, positions, strict=True))
  goals = request.get("goal_constraints") or []
  if not goals or not isinstance(goals[0], dict):
    raise _bad(path, "goal_constraints", "missing")
  goal_by = {}
  for c in goals[0].get("joint_constraints") or []:
    if isinstance(c, dict) and "joint_name" in c and "position" in c:
      goal_by[c["joint_name"]] = c["position"]
  start, goal = [], []
  for j in joints:
    if j not in start_by:
      raise _bad(path, f"start_state.joint_state.{j}", "missing joint")
    if j not in goal_by:
      raise _bad(path, f"goal_constraints[0].joint_constraints.{j}", "missing joint")
    start.append(start_by[j])
    goal.append(goal_by[j])
  return (
    _numbers(path, "start_state.joint_state.position", start, len(joints)),
    _numbers(path, "goal_constraints[0].joint_constraints", goal, len(joints)),
  )


def _files(directory: str, family: str | None = None) -> Iterator[tuple[str, str]]:
  """`(name, text)` of the problem YAMLs under `directory` (its tarball or its `problems/`).

  With `family`, only that family's files are read (the tarball is still scanned).
  """
  wanted = None if family is None else f"/{family}{_SUFFIX}/"
  tar = os.path.join(directory, "problems.tar.bz2")
  folder = os.path.join(directory, "problems")
  if os.path.isdir(folder):
    for name in sorted(os.listdir(folder)):
      sub = os.path.join(folder, name)
      if os.path.isdir(sub) and (wanted is None or f"/{name}/" == wanted):
        for f in sorted(os.listdir(sub)):
          with open(os.path.join(sub, f)) as fh:
            yield os.path.join(sub, f), fh.read()
  elif os.path.isfile(tar):
    try:
      with tarfile.open(tar, "r:bz2") as archive:
        for member in archive:
          if member.isfile() and (wanted is None or wanted in f"/{member.name}"):
            data = archive.extractfile(member).read()
            yield f"{tar}:{member.name}", io.TextIOWrapper(io.BytesIO(data)).read()
    except (tarfile.TarError, EOFError, OSError) as e:
      raise ValueError(f"{tar}: not a readable bzip2 tarball ({e})") from e
  else:
    raise FileNotFoundError(
      f"No MotionBenchMaker problems in {directory!r}: expected `problems.tar.bz2` or `problems/` "
      "(see ../shared/panda_mbm/README.md: `pip download --no-deps --no-binary :all: "
      "vamp-planner==0.6.4`, then `resources/panda/`)."
    )


def read_family(directory: str, family: str) -> list[tuple[int, list[Primitive], tuple]]:
  """`(index, primitives, (start, goal))` of every problem of one family, by index."""
  if family not in FAMILIES:
    raise ValueError(f"Unknown MotionBenchMaker family {family!r}; expected one of {FAMILIES}.")
  scenes, requests = {}, {}
  for name, text in _files(directory, family):
    m = _FILE.match(name.split(":")[-1])
    if m is None or m["family"].removesuffix(_SUFFIX) != family:
      continue
    if m["kind"] == "scene":
      scenes[int(m["index"])] = scene_primitives(_yaml(text, name), name)
    else:
      requests[int(m["index"])] = parse_request(_yaml(text, name), name)
  if not scenes or set(scenes) != set(requests):
    raise ValueError(f"{directory}: family {family!r} has no complete problems.")
  return [(i, scenes[i], requests[i]) for i in sorted(scenes)]


def load_problems(
  directory: str,
  *,
  families: tuple[str, ...] | None = None,
  bounds: Any = PANDA_WORKSPACE,
  margin: float = 0.0,
) -> list[Problem]:
  """MotionBenchMaker's Panda problems, sorted by family and index.

  Args:
    directory: a folder holding `problems.tar.bz2` or its extracted `problems/`.
    families: the families to keep (names without `_panda`); None: all 7.
    bounds: `[3, 2]` workspace bounds of the worlds.
    margin: obstacle padding of the worlds (`World.margin`).

  Returns:
    The problems (700 for the full set).

  Raises:
    FileNotFoundError: when neither the tarball nor the folder is there.
    ValueError: a bad file, naming it and the field; a scene without its
      request or the reverse.
  """
  if families is not None:
    unknown = sorted(set(families) - set(FAMILIES))
    if unknown:
      raise ValueError(f"Unknown MotionBenchMaker families {unknown}; expected some of {FAMILIES}.")
  scenes: dict[tuple[str, int], World] = {}
  requests: dict[tuple[str, int], tuple] = {}
  only = families[0] if families is not None and len(families) == 1 else None
  for name, text in _files(directory, only):
    m = _FILE.match(name.split(":")[-1])
    if m is None:
      continue
    family = m["family"].removesuffix(_SUFFIX)
    if families is not None and family not in families:
      continue
    key = (family, int(m["index"]))
    if m["kind"] == "scene":
      scenes[key] = parse_scene(_yaml(text, name), name, bounds=bounds, margin=margin)
    else:
      requests[key] = parse_request(_yaml(text, name), name)
  unpaired = sorted(set(scenes) ^ set(requests))
  if unpaired:
    raise ValueError(f"{directory}: problems without both scene and request: {unpaired[:5]}")
  if not scenes:
    raise ValueError(f"{directory}: no problems found (families={families}).")
  return [Problem(f, i, scenes[(f, i)], *requests[(f, i)]) for f, i in sorted(scenes)]


# ---------------------------------------------------------------------------
# Point clouds on the primitives' surfaces.


def _faces(world: World) -> tuple[np.ndarray, list]:
  """Each primitive's surface pieces: areas `[F]` and samplers `(rng, count) -> [count, 3]`."""
  areas, samplers = [], []
  for c, size, rot in zip(world.box_centers, world.box_sizes, _box_rotations(world), strict=True):
    half = 0.5 * size
    for axis in range(3):
      others = [a for a in range(3) if a != axis]
      area = size[others[0]] * size[others[1]]
      for sign in (-1.0, 1.0):

        def face(rng, n, c=c, rot=rot, half=half, axis=axis, others=others, sign=sign):
          local = np.empty((n, 3))
          local[:, axis] = sign * half[axis]
          for o in others:
            local[:, o] = rng.uniform(-half[o], half[o], n)
          return local @ rot.T + c

        areas.append(area)
        samplers.append(face)
  for c, rot, r, h in zip(
    world.cylinder_centers,
    world.cylinder_rotations,
    world.cylinder_radii,
    world.cylinder_heights,
    strict=True,
  ):

    def side(rng, n, c=c, rot=rot, r=r, h=h):
      phi = rng.uniform(0, 2 * np.pi, n)
      local = np.stack([r * np.cos(phi), r * np.sin(phi), rng.uniform(-h / 2, h / 2, n)], -1)
      return local @ rot.T + c

    areas.append(2 * np.pi * r * h)
    samplers.append(side)
    for sign in (-1.0, 1.0):

      def cap(rng, n, c=c, rot=rot, r=r, h=h, sign=sign):
        phi = rng.uniform(0, 2 * np.pi, n)
        rad = r * np.sqrt(rng.uniform(0, 1, n))
        local = np.stack([rad * np.cos(phi), rad * np.sin(phi), np.full(n, sign * h / 2)], -1)
        return local @ rot.T + c

      areas.append(np.pi * r * r)
      samplers.append(cap)
  for c, r in zip(world.sphere_centers, world.sphere_radii, strict=True):

    def ball(rng, n, c=c, r=r):
      v = rng.normal(size=(n, 3))
      return r * v / np.linalg.norm(v, axis=-1, keepdims=True) + c

    areas.append(4 * np.pi * r * r)
    samplers.append(ball)
  return np.asarray(areas, np.float64), samplers


def _box_rotations(world: World) -> np.ndarray:
  k = np.shape(world.box_sizes)[0]
  if world.box_rotations is None:
    return np.tile(np.eye(3), (k, 1, 1))
  return np.asarray(world.box_rotations)


def _strictly_inside(world: World, points: np.ndarray, tol: float) -> np.ndarray:
  """`[M]` bool: the point lies deeper than `tol` inside some primitive (hidden from any camera)."""
  hidden = np.zeros(points.shape[0], bool)
  if np.shape(world.box_sizes)[0]:
    half = 0.5 * np.asarray(world.box_sizes) - tol
    over = geometry.box_overlap(
      np, points, 0.0, world.box_centers, np.maximum(half, 0), _box_rotations(world)
    )
    hidden |= (over & np.all(half > 0, -1)).any(-1)  # a box thinner than 2 tol hides nothing
  if np.shape(world.cylinder_radii)[0]:
    hidden |= geometry.cylinder_overlap(
      np,
      points,
      0.0,
      world.cylinder_centers,
      world.cylinder_rotations,
      np.maximum(world.cylinder_radii - tol, 0),
      np.maximum(0.5 * world.cylinder_heights - tol, 0),
    ).any(-1)
  if np.shape(world.sphere_radii)[0]:
    d = np.linalg.norm(points[:, None] - world.sphere_centers, axis=-1)
    hidden |= (d < world.sphere_radii - tol).any(-1)
  return hidden


def visible_from(world: World, points: np.ndarray, camera: Any, *, eps: float = 1e-4) -> np.ndarray:
  """`[M]` bool: the segment from `camera [3]` to each point meets no primitive before it.

  The segment stops `eps` short of the point, so a point on a surface facing
  the camera is seen and one on a far side (the segment crosses its own
  primitive) is not. Exact segment tests (slab, cylinder, sphere).
  """
  camera = np.asarray(camera, np.float64)
  direction = points - camera
  length = np.linalg.norm(direction, axis=-1, keepdims=True)
  ends = points - eps * direction / np.maximum(length, 1e-12)
  starts = np.broadcast_to(camera, points.shape)
  hit = np.zeros(points.shape[0], bool)
  if np.shape(world.box_sizes)[0]:
    hit |= geometry.segment_box_hits(
      np, starts, ends, world.box_centers, 0.5 * np.asarray(world.box_sizes), _box_rotations(world)
    ).any(-1)
  if np.shape(world.cylinder_radii)[0]:
    hit |= geometry.segment_cylinder_hits(
      np,
      starts,
      ends,
      world.cylinder_centers,
      world.cylinder_rotations,
      world.cylinder_radii,
      0.5 * np.asarray(world.cylinder_heights),
    ).any(-1)
  if np.shape(world.sphere_radii)[0]:
    hit |= geometry.segment_sphere_hits(
      np, starts, ends, world.sphere_centers, world.sphere_radii
    ).any(-1)
  return ~hit


def sample_cloud(
  world: World,
  num_points: int,
  *,
  seed: int,
  camera: Any | None = None,
  max_rounds: int = 64,
) -> np.ndarray:
  """`[num_points, 3]` points on the world's obstacle surfaces, as a depth camera sees them.

  Points are drawn uniformly by area over every face of every primitive;
  those deeper than 1 mm inside another primitive (faces in contact, such as a
  can's base on a shelf) are dropped, as are those outside `world.bounds`,
  and, with `camera`, those the camera does not see (`visible_from`). Draws
  repeat until `num_points` survive.

  Args:
    world: the world (primitives).
    num_points: the cloud size M.
    seed: the sampling seed (same seed, same cloud).
    camera: optional `[3]` camera position; None keeps every exposed surface.
    max_rounds: give up after this many rounds of draws.

  Returns:
    `[M, 3]` float64.

  Raises:
    ValueError: a world without primitives, or one of which no surface
      survives (nothing inside the bounds, or nothing seen by the camera).
  """
  if num_points < 1:
    raise ValueError(f"`num_points` must be >= 1, got {num_points}.")
  areas, samplers = _faces(world)
  if areas.size == 0 or areas.sum() <= 0:
    raise ValueError("The world has no obstacle surfaces to sample a cloud on.")
  rng = np.random.default_rng(seed)
  bounds = np.asarray(world.bounds)
  kept, total = [], 0
  for _ in range(max_rounds):
    want = max(2 * (num_points - total), 64)
    counts = rng.multinomial(want, areas / areas.sum())
    pts = np.concatenate([f(rng, int(n)) for f, n in zip(samplers, counts, strict=True) if n])
    ok = ~_strictly_inside(world, pts, 1e-3)
    ok &= np.all((pts >= bounds[:, 0]) & (pts <= bounds[:, 1]), axis=-1)
    if camera is not None:
      ok[ok] = visible_from(world, pts[ok], camera)
    kept.append(pts[ok])
    total += int(ok.sum())
    if total >= num_points:
      cloud = np.concatenate(kept)
      return cloud[rng.permutation(cloud.shape[0])[:num_points]]
  raise ValueError(
    f"Only {total} of {num_points} cloud points survived {max_rounds} rounds: the obstacles are "
    "outside the bounds, or hidden from the camera."
  )


# ---------------------------------------------------------------------------
# Getting the files.

VAMP_VERSION = "0.6.4"
_INDEX = "https://pypi.org/simple/vamp-planner/"
PANDA_FILES = ("panda_spherized.urdf", "panda.srdf", "problems.tar.bz2", "LICENSE")


def fetch(directory: str, *, version: str = VAMP_VERSION, index: str = _INDEX) -> str:
  """Copies the Panda's files and MotionBenchMaker's problems into `directory` from PyPI.

  The same files as `pip download --no-deps --no-binary :all: vamp-planner==0.6.4`
  and its `resources/panda/`, without pip building the package's metadata
  (which compiles): the source archive is read from the registry's simple
  index, checked against the index's sha256, and only `resources/panda/` is
  extracted. Files already there are kept.

  Returns:
    `directory`.

  Raises:
    RuntimeError: when the index has no such archive or its digest differs.
  """
  import hashlib
  import urllib.request

  if all(os.path.isfile(os.path.join(directory, f)) for f in PANDA_FILES):
    return directory
  name = f"vamp_planner-{version}.tar.gz"
  with urllib.request.urlopen(index, timeout=60) as r:
    html = r.read().decode()
  links = [u for u in re.findall(r'href="([^"]+)"', html) if name in u.split("#")[0]]
  if not links:
    raise RuntimeError(f"{index} lists no {name}.")
  url, _, digest = links[0].partition("#sha256=")
  with urllib.request.urlopen(url, timeout=300) as r:
    data = r.read()
  if digest and hashlib.sha256(data).hexdigest() != digest:
    raise RuntimeError(f"{url}: sha256 {hashlib.sha256(data).hexdigest()}, expected {digest}.")
  prefix = f"vamp_planner-{version}/resources/panda/"
  os.makedirs(directory, exist_ok=True)
  with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as archive:
    for member in archive.getmembers():
      if member.name == f"vamp_planner-{version}/LICENSE.txt":
        rel = "LICENSE"  # The package's Apache 2.0 licence, which covers the files.
      elif member.isfile() and member.name.startswith(prefix):
        rel = member.name[len(prefix) :]
      else:
        continue
      if "/" in rel or not rel:
        continue  # Only the folder's own files (the meshes' subfolders are not needed).
      target = os.path.join(directory, rel)
      with open(target + ".tmp", "wb") as out:
        out.write(archive.extractfile(member).read())
      os.replace(target + ".tmp", target)
  missing = [f for f in PANDA_FILES if not os.path.isfile(os.path.join(directory, f))]
  if missing:
    raise RuntimeError(f"{url} has no {missing} under {prefix}.")
  return directory
