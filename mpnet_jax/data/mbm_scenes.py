"""New MotionBenchMaker-like scenes and Panda expert paths: the training data of the Panda.

MotionBenchMaker's 100 scenes of a family hold the same objects (same
primitives and dimensions) in different poses. `fit_family` reads their
spread: per object the mean position and mean rotation, and every scene's
deviation from them (positions, and rotations as rotation vectors in the
object's mean frame). `sample_world` draws a new scene from the Gaussian with
the scenes' own covariance, sampled through their deviations
(`mean + sum_i z_i dev_i / sqrt(n - 1)`, `z ~ N(0, I)`), so objects that move
together in the family (a shelf and the cans on it) move together in the new
scene. `scene_spread` scales the deviations.

Start and goal pairs are drawn like the family's requests: the start and the
goal of a random problem of the family, each moved by Gaussian joint noise
(`query_noise`, radians) and clipped to the limits, until both are valid in
the new scene. Expert paths are OMPL's RRT-Connect, simplified, with the
float64 checker (`planners.classical.plan_classical`), re-checked densely.

MotionBenchMaker's own 700 problems are the test set; no scene made here is
one of them (each is a fresh draw).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from mpnet_jax import worlds
from mpnet_jax.data import mbm
from mpnet_jax.robots import Robot
from mpnet_jax.runtime import seeds

ENV = "panda_mbm"
EXPERTS = ("rrt_connect", "bit_star")
WORLD_PREFIX = "world_"
# The array fields of a `World` an env file stores (its cloud is the file's `cloud`).
WORLD_FIELDS = tuple(
  f.name for f in dataclasses.fields(worlds.World) if f.name not in ("cloud", "margin")
)


class FamilyModel(NamedTuple):
  """The spread of one MotionBenchMaker family's scenes and requests.

  A scene is a rigid placement `(A, t)` of the family's fixture (MotionBenchMaker
  turns and moves the whole shelf, table or cage about the robot) times a
  layout of the objects in the fixture's frame (the cans move on the shelf).
  Both are Gaussians with the 100 scenes' own covariances, represented by the
  scenes' deviations from the means (rotations as rotation vectors).

  Attributes:
    family: the family name.
    kinds: `[O]` primitive kinds, in the scenes' order.
    dims: `[O]` primitive dimensions.
    mean_placement: `(A [3, 3], t [3])`, the mean rigid placement.
    dev_placement: `[n, 6]` each scene's placement deviation (rotation vector
      in the mean frame, translation).
    mean_position: `[O, 3]` the mean layout, in the fixture's frame.
    mean_rotation: `[O, 3, 3]`.
    dev_position: `[n, O, 3]` each scene's layout deviation.
    dev_rotvec: `[n, O, 3]` each scene's object rotations relative to the
      mean layout's, as rotation vectors in the objects' mean frames.
    starts: `[n, 7]` the requests' starts.
    goals: `[n, 7]` the requests' goals.
  """

  family: str
  kinds: tuple[str, ...]
  dims: tuple[np.ndarray, ...]
  mean_placement: tuple[np.ndarray, np.ndarray]
  dev_placement: np.ndarray
  mean_position: np.ndarray
  mean_rotation: np.ndarray
  dev_position: np.ndarray
  dev_rotvec: np.ndarray
  starts: np.ndarray
  goals: np.ndarray


def _landmarks(kinds, dims, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
  """`[L, 3]` points fixed on the primitives (box corners, cylinder axis ends and rims)."""
  out = []
  signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
  for kind, d, p, r in zip(kinds, dims, pos, rot, strict=True):
    if kind == "box":
      local = 0.5 * signs * d
    elif kind == "cylinder":
      h, rad = d
      local = np.array([[0, 0, h / 2], [0, 0, -h / 2], [rad, 0, 0], [0, rad, 0]])
    else:
      local = np.zeros((1, 3))
    out.append(local @ r.T + p)
  return np.concatenate(out)


def _kabsch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """The rotation A and translation t minimising `sum |A src + t - dst|^2`."""
  cs, cd = src.mean(axis=0), dst.mean(axis=0)
  u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
  d = np.sign(np.linalg.det(vt.T @ u.T))
  a = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
  return a, cd - a @ cs


def _mean_rotation(rots: np.ndarray, iterations: int = 100) -> np.ndarray:
  """The Karcher mean of `rots [n, 3, 3]`: the rotation about which their rotation vectors
  (`_rotvecs`) average to zero, so `mean @ exp(deviation)` gives each back exactly.

  (The chordal mean, `Rotation.mean`, which starts the iteration, leaves them off
  centre by up to 0.06 rad on MotionBenchMaker's fixtures, which turn by up to 1.7 rad.)
  """
  mean = Rotation.from_matrix(rots).mean()
  for _ in range(iterations):
    step = (mean.inv() * Rotation.from_matrix(rots)).as_rotvec().mean(axis=0)
    if not np.linalg.norm(step) > 1e-13:
      break
    mean = mean * Rotation.from_rotvec(step)
  return mean.as_matrix()


def _rotvecs(mean: np.ndarray, rots: np.ndarray) -> np.ndarray:
  """Rotation vectors of `mean^T R` for `rots [..., 3, 3]`."""
  rel = np.einsum("wv,...wu->...vu", mean, rots)
  return Rotation.from_matrix(rel.reshape(-1, 3, 3)).as_rotvec().reshape(*rots.shape[:-2], 3)


def fit_family(directory: str, family: str) -> FamilyModel:
  """Reads a family's 100 scenes and requests and fits their spread (see `FamilyModel`).

  Raises:
    ValueError: when the scenes do not all hold the same primitives.
  """
  problems = mbm.read_family(directory, family)
  _, first, _ = problems[0]
  sig = [(p.object_id, p.kind, tuple(np.round(p.dims, 9))) for p in first]
  for index, prims, _ in problems:
    if [(p.object_id, p.kind, tuple(np.round(p.dims, 9))) for p in prims] != sig:
      raise ValueError(
        f"{directory}: {family} scene {index} holds other primitives than scene "
        f"{problems[0][0]}; a family model needs the same objects in every scene."
      )
  kinds = tuple(p.kind for p in first)
  dims = tuple(p.dims for p in first)
  pos = np.array([[p.position for p in prims] for _, prims, _ in problems])  # [n, O, 3]
  rot = np.array([[p.rotation for p in prims] for _, prims, _ in problems])  # [n, O, 3, 3]
  # Each scene's rigid placement of the first scene's fixture, and its layout in that frame.
  base = _landmarks(kinds, dims, pos[0], rot[0])
  placements = [_kabsch(base, _landmarks(kinds, dims, pos[i], rot[i])) for i in range(len(pos))]
  a = np.stack([pl[0] for pl in placements])  # [n, 3, 3]
  t = np.stack([pl[1] for pl in placements])  # [n, 3]
  local_pos = np.einsum("nwv,now->nov", a, pos - t[:, None])  # A^T (p - t)
  local_rot = np.einsum("nwv,nowu->novu", a, rot)  # A^T R
  mean_a = _mean_rotation(a)
  placement = np.concatenate([_rotvecs(mean_a, a), t], axis=-1)  # [n, 6]
  mean_rot = np.stack([_mean_rotation(local_rot[:, o]) for o in range(local_rot.shape[1])])
  rotvec = np.stack(
    [_rotvecs(mean_rot[o], local_rot[:, o]) for o in range(local_rot.shape[1])], axis=1
  )
  mean_pos = local_pos.mean(axis=0)
  return FamilyModel(
    family=family,
    kinds=kinds,
    dims=dims,
    mean_placement=(mean_a, placement[:, 3:].mean(axis=0)),
    dev_placement=placement - np.concatenate([placement[:, :3].mean(0), placement[:, 3:].mean(0)]),
    mean_position=mean_pos,
    mean_rotation=mean_rot,
    dev_position=local_pos - mean_pos,
    dev_rotvec=rotvec - rotvec.mean(axis=0),
    starts=np.array([r[0] for _, _, r in problems]),
    goals=np.array([r[1] for _, _, r in problems]),
  )


def sample_world(
  model: FamilyModel,
  rng: np.random.Generator,
  *,
  spread: float = 1.0,
  bounds: Any = mbm.PANDA_WORKSPACE,
  margin: float = 0.0,
) -> Any:
  """A new scene of the family (a `World` without cloud): a placement times a layout."""
  n = model.dev_position.shape[0]
  scale = spread / math.sqrt(max(n - 1, 1))
  zp, zl = rng.normal(size=n) * scale, rng.normal(size=n) * scale
  dp = zp @ model.dev_placement  # [6]
  mean_a, mean_t = model.mean_placement
  a = mean_a @ Rotation.from_rotvec(dp[:3]).as_matrix()
  t = mean_t + dp[3:]
  local = model.mean_position + np.einsum("n,now->ow", zl, model.dev_position)
  turn = Rotation.from_rotvec(np.einsum("n,now->ow", zl, model.dev_rotvec)).as_matrix()
  local_rot = np.einsum("owv,ovu->owu", model.mean_rotation, turn)
  pos = local @ a.T + t
  rot = np.einsum("wv,ovu->owu", a, local_rot)
  prims = [
    mbm.Primitive(str(o), kind, dims, pos[o], rot[o])
    for o, (kind, dims) in enumerate(zip(model.kinds, model.dims, strict=True))
  ]
  return mbm.primitives_world(prims, bounds=bounds, margin=margin)


def sample_query(
  model: FamilyModel,
  robot: Robot,
  world: Any,
  rng: np.random.Generator,
  *,
  noise: float,
  tries: int = 200,
) -> tuple[np.ndarray, np.ndarray] | None:
  """A valid `(start, goal)` like the family's requests, or None after `tries` draws.

  (Turning the goal's first joint with the fixture's placement was tried: it
  made fewer goals valid, since the fixtures turn about their own centres,
  not about the robot's base.)
  """
  lower, upper = np.asarray(robot.lower), np.asarray(robot.upper)
  for _ in range(tries):
    k = rng.integers(model.starts.shape[0])
    pair = np.stack([model.starts[k], model.goals[k]])
    pair = np.clip(pair + noise * rng.normal(size=pair.shape), lower, upper)
    if not worlds.states_collide_f64(robot, world, pair).any():
      return pair[0], pair[1]
  return None


# ---------------------------------------------------------------------------
# Dataset generation (called by `mpnet_jax.data.generation` for `env = 'panda_mbm'`).

_FIELDS = {
  "mbm_dir": str,
  "margin": float,
  "env_seed": int,
  "num_seen_envs": int,
  "num_unseen_envs": int,
  "num_train_paths": int,
  "num_val_paths": int,
  "num_test_paths": int,
  "num_unseen_val_paths": int,
  "num_unseen_test_paths": int,
  "num_enet_clouds": int,
  "scene_spread": float,
  "query_noise": float,
  "cloud_size": int,
  "expert": str,
  "expert_time": float,
  "resolution": float,
  "max_waypoints": int,
}


def generation_spec(config: Mapping[str, Any]) -> dict[str, Any]:
  """Validates a Panda config and returns the JSON-able part that fixes the output."""
  import hashlib
  import os

  from mpnet_jax.data import generation

  data = dict(config["data"])
  generation.check_data_fields(data, _FIELDS)
  families = tuple(data.get("mbm_families") or ())
  bad = [f for f in families if f not in mbm.FAMILIES]
  if not families or bad:
    raise ValueError(f"`config.data.mbm_families` is {families}; expected some of {mbm.FAMILIES}.")
  if data["num_enet_clouds"]:
    raise ValueError("`config.data.num_enet_clouds` must be 0 for the Panda (no ENet set yet).")
  if data["expert"] not in EXPERTS:
    raise ValueError(f"`config.data.expert` is {data['expert']!r}; expected one of {EXPERTS}.")
  for field in ("expert_time", "resolution", "cloud_size"):
    if not data[field] > 0:
      raise ValueError(f"`config.data.{field}` must be > 0, got {data[field]}.")
  if data["max_waypoints"] < 2:
    raise ValueError(f"`config.data.max_waypoints` must be >= 2, got {data['max_waypoints']}.")
  if data["num_seen_envs"] + data["num_unseen_envs"] == 0:
    raise ValueError("`config.data.num_seen_envs` and `num_unseen_envs` are both 0.")
  camera = tuple(float(c) for c in (data.get("camera") or ()))
  if camera and len(camera) != 3:
    raise ValueError(f"`config.data.camera` must be () or [x, y, z], got {camera}.")
  folder = os.path.abspath(os.path.expanduser(data["mbm_dir"]))
  digest = hashlib.sha256()
  for name in ("panda_spherized.urdf", "panda.srdf", "problems.tar.bz2"):
    path = os.path.join(folder, name)
    if not os.path.isfile(path):
      raise ValueError(
        f"`config.data.mbm_dir` {folder!r} has no {name} (see ../shared/panda_mbm/README.md)."
      )
    with open(path, "rb") as f:
      digest.update(hashlib.sha256(f.read()).digest())
  keep = {k: data[k] for k in _FIELDS}
  keep.update(mbm_dir=folder, mbm_sha256=digest.hexdigest(), mbm_families=list(families))
  held = tuple(data.get("held_out_families") or ())
  if held:  # Absent when empty: the datasets made before the field keep their fingerprint.
    if len(set(held)) != len(held) or not set(held) < set(families):
      raise ValueError(
        f"`config.data.held_out_families` is {held}; expected distinct families of "
        f"`config.data.mbm_families` ({families}), and not all of them."
      )
    if data["num_unseen_envs"] < len(families):
      raise ValueError(
        f"`config.data.num_unseen_envs` is {data['num_unseen_envs']}; with held-out families "
        f"it must be at least the {len(families)} families, so every held-out one has a scene."
      )
    keep["held_out_families"] = [f for f in families if f in held]
  keep["camera"] = list(camera)
  return {"seed": int(config["seed"]), "env": ENV, "dim": 7, "robot": "panda", "data": keep}


def held_out_families(spec: Mapping[str, Any]) -> tuple[str, ...]:
  """The families of a spec that no seen (training) environment is drawn from."""
  return tuple(spec["data"].get("held_out_families") or ())


def env_family(spec: Mapping[str, Any], env_id: int) -> str:
  """Environment `env_id`'s family.

  Without held-out families, `mbm_families[env_id % len(mbm_families)]`. With
  `held_out_families`, the seen environments (`env_id < num_seen_envs`) cycle
  over the other families and the unseen ones over every family in order, so
  the unseen environments are new scenes of the training families and the
  held-out families' only scenes.
  """
  data, env_id = spec["data"], int(env_id)
  families, held = list(data["mbm_families"]), held_out_families(spec)
  if not held:
    return families[env_id % len(families)]
  num_seen = int(data["num_seen_envs"])
  if env_id < num_seen:
    training = [f for f in families if f not in held]
    return training[env_id % len(training)]
  return families[(env_id - num_seen) % len(families)]


def held_out_envs(spec: Mapping[str, Any], env_ids) -> np.ndarray:
  """The ids among `env_ids` whose family is held out (empty without held-out families)."""
  held = held_out_families(spec)
  ids = np.asarray(env_ids, np.int64).reshape(-1)
  if not held:
    return ids[:0]
  return ids[np.array([env_family(spec, int(i)) in held for i in ids], bool)]


def spec_robot(spec: Mapping[str, Any]) -> Robot:
  """The Panda of a spec's `mbm_dir`."""
  import os

  folder = spec["data"]["mbm_dir"]
  return _cached_panda(
    os.path.join(folder, "panda_spherized.urdf"), os.path.join(folder, "panda.srdf")
  )


_PANDAS: dict[tuple[str, str], Robot] = {}
_MODELS: dict[tuple[str, str], FamilyModel] = {}


def _cached_panda(urdf: str, srdf: str) -> Robot:
  from mpnet_jax.robots.panda import panda

  if (urdf, srdf) not in _PANDAS:
    _PANDAS[(urdf, srdf)] = panda(urdf=urdf, srdf=srdf)
  return _PANDAS[(urdf, srdf)]


def _cached_model(directory: str, family: str) -> FamilyModel:
  if (directory, family) not in _MODELS:
    _MODELS[(directory, family)] = fit_family(directory, family)
  return _MODELS[(directory, family)]


def spec_world(spec: Mapping[str, Any], env_id: int, draw: int = 0) -> Any:
  """Environment `env_id`'s scene (with its cloud), from the spec's seeds.

  `draw` > 0 is a fresh scene for the same environment (`generate_environment` draws one
  where the expert found too few paths); its env file records it as `scene_draw`.
  """
  data = spec["data"]
  model = _cached_model(data["mbm_dir"], env_family(spec, env_id))
  rng = np.random.default_rng(seeds.env_sequence(data["env_seed"], env_id, "scene", draw))
  world = sample_world(model, rng, spread=data["scene_spread"], margin=data["margin"])
  cloud = mbm.sample_cloud(
    world,
    data["cloud_size"],
    seed=int(seeds.env_sequence(spec["seed"], env_id, "cloud", draw).generate_state(1)[0]),
    camera=data["camera"] or None,
  )
  return world.with_cloud(cloud)


# Scenes drawn for one environment before generation gives up on it: a random scene can
# leave the family's starts or goals no valid neighbour (an object over the arm's base),
# and then a fresh scene replaces it.
SCENE_DRAWS = 8


def world_arrays(world: Any) -> dict[str, np.ndarray]:
  """A `World` as env-file arrays (`world_<field>`)."""
  out = {}
  for field in WORLD_FIELDS:
    value = getattr(world, field)
    if value is not None:
      out[WORLD_PREFIX + field] = np.asarray(value, np.float64)
  out[WORLD_PREFIX + "margin"] = np.float64(world.margin)
  return out


def world_from_arrays(record: Mapping[str, Any], cloud: Any = None) -> Any:
  """The `World` of env-file arrays (`world_arrays`), checked by `make_world`."""
  get = lambda f, default=(): record.get(WORLD_PREFIX + f, default)
  return worlds.make_world(
    get("bounds"),
    box_centers=get("box_centers"),
    box_sizes=get("box_sizes"),
    box_rotations=record.get(WORLD_PREFIX + "box_rotations"),
    sphere_centers=get("sphere_centers"),
    sphere_radii=get("sphere_radii"),
    cylinder_centers=get("cylinder_centers"),
    cylinder_rotations=get("cylinder_rotations"),
    cylinder_radii=get("cylinder_radii"),
    cylinder_heights=get("cylinder_heights"),
    margin=float(get("margin", 0.0)),
    cloud=cloud,
  )


def generate_environment(
  spec: Mapping[str, Any], env_id: int, counts: tuple[int, int, int]
) -> dict[str, np.ndarray]:
  """One Panda environment's arrays: scene, cloud and validated expert paths.

  Queries are drawn with `sample_query`; the expert plans each; a path is
  kept when it has at most `max_waypoints` waypoints (OMPL's simplified
  paths are short) and passes the float64 segment re-check in float32 too
  (the stored precision). A scene where `20 * paths` queries give too few
  paths is replaced by a fresh draw (`spec_world(..., draw)`, with fresh query
  and expert seeds), up to `SCENE_DRAWS` scenes; the arrays' `scene_draw` says
  which draw was kept (0: the first, as before redraws existed).

  Raises:
    RuntimeError: if the expert keeps failing in `SCENE_DRAWS` scenes of this environment.
  """
  need = int(sum(counts))
  failures = []
  for draw in range(SCENE_DRAWS):
    world, kept, attempts = _scene_paths(spec, env_id, need, draw)
    if len(kept) >= need:
      return _env_arrays(spec, env_id, counts, world, kept, draw)
    failures.append(f"{len(kept)} of {need} paths after {attempts} queries")
  raise RuntimeError(
    f"The {spec['data']['expert']} expert found too few paths in {SCENE_DRAWS} draws of Panda "
    f"scene {env_id} ({env_family(spec, env_id)}): " + "; ".join(failures) + "."
  )


def _scene_paths(
  spec: Mapping[str, Any], env_id: int, need: int, draw: int
) -> tuple[Any, list[np.ndarray], int]:
  """`(world, paths, queries)`: draw `draw` of the scene and the expert paths found in it."""
  from mpnet_jax.planners import classical

  data = spec["data"]
  robot = spec_robot(spec)
  model = _cached_model(data["mbm_dir"], env_family(spec, env_id))
  world = spec_world(spec, env_id, draw)
  rng = np.random.default_rng(seeds.env_sequence(spec["seed"], env_id, "query", draw))
  expert_seed = int(seeds.env_sequence(spec["seed"], env_id, "expert", draw).generate_state(1)[0])
  width = int(data["max_waypoints"])
  kept: list[np.ndarray] = []
  attempts = 0
  while len(kept) < need and attempts < 20 * max(need, 1):
    attempts += 1
    query = sample_query(model, robot, world, rng, noise=data["query_noise"])
    if query is None:
      continue
    r = classical.plan_classical(
      data["expert"],
      query[0],
      query[1],
      robot=robot,
      world=world,
      resolution=data["resolution"],
      time_limit=data["expert_time"],
      seed=(expert_seed + attempts) % (2**31 - 2),
      simplify=data["expert"] == "rrt_connect",
    )
    if r.path is None or len(r.path) > width:
      continue
    path = np.asarray(r.path, np.float32)
    hit = worlds.segments_collide_f64(
      robot, world, path[:-1], path[1:], resolution=data["resolution"]
    )
    if not hit.any():
      kept.append(path)
  return world, kept, attempts


def _env_arrays(spec, env_id, counts, world, kept, draw) -> dict[str, np.ndarray]:
  """The env file's arrays of a scene and its `sum(counts)` expert paths."""
  from mpnet_jax.data import datasets

  need, width = int(sum(counts)), int(spec["data"]["max_waypoints"])
  paths = np.zeros((need, width, 7), np.float32)
  lengths = np.zeros(need, np.int32)
  for j, path in enumerate(kept):
    paths[j] = datasets.pad_path(path, width)
    lengths[j] = len(path)
  return {
    "env_id": np.int64(env_id),
    "family": np.array(env_family(spec, env_id)),
    "cloud": np.asarray(world.cloud, np.float32),
    "paths": paths,
    "path_lengths": lengths,
    "split_counts": np.asarray(counts, np.int32),
    "scene_draw": np.int64(draw),
    **world_arrays(world),
  }
