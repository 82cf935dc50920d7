"""Box worlds as a registry (`register_world`, `get_world`), with MPNet's Simple2D and Complex3D.

An environment is a set of axis-aligned boxes inside a box-shaped workspace.
A point collides with box k when `|x - c_k| <= s_k / 2` in every coordinate
(closed boxes, as MPNet's `IsInCollision`).

**The registry**, as `brax.envs`: `register_world(name, factory, num_envs=,
bounds=, robot=None)` adds a family (what moves in it is a point robot of the
workspace unless `robot` says otherwise), `get_world(name, i, seed=0, **options)` builds its
environment `i` and `world_names()` lists the families. An unknown name is a
ValueError listing the registered ones. `'simple2d'` and `'complex3d'` are
registered here.

- **Simple2D**: seven 5 x 5 boxes in the workspace [-20, 20]^2.
  - By default (`layouts=None`) the project's own generator, by MPNet's
    rule: 20 candidate centres drawn uniformly in [-15, 15]^2 from `seed`
    (MPNet's own 20 centres all lie in that square, as Complex3D's
    candidates do in 3D, so every box lies inside the workspace with at least
    2.5 of free space to each wall), and environment `i` takes the 7
    candidates of the `i`-th combination in a seeded permutation of all
    C(20, 7) = 77520 combinations.
  - With `layouts=DIR`, exactly MPNet's environments: `DIR/obs.dat` (20
    candidate centres, raw float64) and `DIR/obs_perm2.dat` (77520 x 7 int32
    index rows), read and checked by `read_mpnet_layouts`; environment `i`
    has its boxes centred at `obs[perm[i]]`. The package does not ship these
    files; they come from MPNet's repository (see the README).
- **Complex3D** follows MPNet's recipe: 20 candidate centres drawn uniformly in
  [-15, 15]^3 from a fixed seed, and environment `i` takes the 10 candidates of
  the `i`-th combination in a seeded permutation of all C(20, 10) = 184756
  combinations. Box sizes are the fixed list of `COMPLEX3D_BOX_SIZES`.

Point clouds are uniform samples inside each box: 200 points per box in both
cases, which gives MPNet's 1400 points in 2D and 2000 points in 3D (10 boxes of
200 points each; equal per box, not proportional to volume).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import inspect
import math
import os
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from mpnet_jax import robots, worlds
from mpnet_jax.robots import Robot
from mpnet_jax.worlds import geometry

SIMPLE2D_BOUNDS = np.array([[-20.0, 20.0], [-20.0, 20.0]])
SIMPLE2D_BOX_SIZE = 5.0
SIMPLE2D_NUM_BOXES = 7
SIMPLE2D_NUM_CANDIDATES = 20
SIMPLE2D_CENTER_RANGE = 15.0
# C(20, 7), which is also the number of rows of MPNet's obs_perm2.dat.
SIMPLE2D_NUM_ENVS = math.comb(SIMPLE2D_NUM_CANDIDATES, SIMPLE2D_NUM_BOXES)

COMPLEX3D_BOUNDS = np.array([[-20.0, 20.0], [-20.0, 20.0], [-20.0, 20.0]])
COMPLEX3D_BOX_SIZES = np.array(
  [
    [5.0, 5.0, 10.0],
    [5.0, 10.0, 5.0],
    [5.0, 10.0, 10.0],
    [10.0, 5.0, 5.0],
    [10.0, 5.0, 10.0],
    [10.0, 10.0, 5.0],
    [10.0, 10.0, 10.0],
    [5.0, 5.0, 5.0],
    [10.0, 10.0, 10.0],
    [5.0, 5.0, 5.0],
  ]
)
COMPLEX3D_NUM_CANDIDATES = 20
COMPLEX3D_CENTER_RANGE = 15.0
COMPLEX3D_NUM_ENVS = math.comb(COMPLEX3D_NUM_CANDIDATES, len(COMPLEX3D_BOX_SIZES))

POINTS_PER_BOX = 200

# MPNet's Simple2D layout files, inside the folder given as `layouts`.
MPNET_CENTERS_FILE = "obs.dat"
MPNET_ROWS_FILE = "obs_perm2.dat"


def _as_generator(rng: np.random.Generator | int | np.random.SeedSequence) -> np.random.Generator:
  """Returns `rng` itself or a new Generator seeded by it."""
  if isinstance(rng, np.random.Generator):
    return rng
  if isinstance(rng, (int, np.integer, np.random.SeedSequence)):
    return np.random.default_rng(rng)
  raise ValueError(
    f"`rng` must be a numpy Generator, an int seed or a SeedSequence, got {type(rng).__name__}."
  )


@dataclasses.dataclass(frozen=True, eq=False)
class Environment:
  """A box world: workspace bounds and closed axis-aligned obstacle boxes.

  Attributes:
    name: `'simple2d'`, `'complex3d'` or a user label.
    env_id: Index of the layout within its family (-1 for a custom one).
    bounds: `[D, 2]` float64, low and high per coordinate.
    box_centers: `[K, D]` float64 box centres.
    box_sizes: `[K, D]` float64 full side lengths.
    points_per_box: Cloud points sampled uniformly inside each box.
  """

  name: str
  env_id: int
  bounds: np.ndarray  # [D, 2]
  box_centers: np.ndarray  # [K, D]
  box_sizes: np.ndarray  # [K, D]
  points_per_box: int = POINTS_PER_BOX

  def __post_init__(self):
    bounds = np.asarray(self.bounds, np.float64)
    centers = np.asarray(self.box_centers, np.float64)
    sizes = np.asarray(self.box_sizes, np.float64)
    if bounds.ndim != 2 or bounds.shape[1] != 2:
      raise ValueError(f"`bounds` must have shape [D, 2], got {bounds.shape}.")
    dim = bounds.shape[0]
    if centers.ndim != 2 or centers.shape[1] != dim:
      raise ValueError(f"`box_centers` must have shape [K, {dim}], got {centers.shape}.")
    if sizes.shape != centers.shape:
      raise ValueError(
        f"`box_sizes` must have the shape of `box_centers` {centers.shape}, got {sizes.shape}."
      )
    if np.any(bounds[:, 1] <= bounds[:, 0]):
      raise ValueError(f"`bounds` must have low < high in every row, got {bounds.tolist()}.")
    if np.any(sizes < 0):
      raise ValueError(f"`box_sizes` must be non-negative, got min {sizes.min()}.")
    for name, value in (("bounds", bounds), ("box_centers", centers), ("box_sizes", sizes)):
      value.setflags(write=False)
      object.__setattr__(self, name, value)

  @property
  def dim(self) -> int:
    """Workspace dimension D."""
    return self.bounds.shape[0]

  @property
  def num_boxes(self) -> int:
    """Number of obstacle boxes K."""
    return self.box_centers.shape[0]

  @property
  def cloud_size(self) -> int:
    """Number of points of `sample_cloud`: `points_per_box * K`."""
    return self.points_per_box * self.num_boxes

  def sample_cloud(self, rng: np.random.Generator | int | np.random.SeedSequence) -> np.ndarray:
    """Samples the obstacle point cloud.

    Args:
      rng: A numpy Generator (advanced in place) or a seed for a new one.

    Returns:
      `[points_per_box * K, D]` float32 points, uniform inside each box, box by
      box in order (the first `points_per_box` rows lie in box 0, and so on).
    """
    rng = _as_generator(rng)
    unit = rng.uniform(-0.5, 0.5, size=(self.num_boxes, self.points_per_box, self.dim))
    points = self.box_centers[:, None, :] + unit * self.box_sizes[:, None, :]
    return points.reshape(-1, self.dim).astype(np.float32)

  def in_collision(self, points: np.ndarray, clearance: float = 0.0) -> np.ndarray:
    """NumPy point check against the boxes inflated by `clearance`.

    This is the cheap check used inside planners and samplers. Final validation
    of expert paths uses `mpnet_jax.core.metrics` instead.

    Args:
      points: `[N, D]` points.
      clearance: Margin added to every half side.

    Returns:
      `[N]` bool, True where a point lies in a closed (inflated) box.
    """
    points = np.asarray(points, np.float64).reshape(-1, self.dim)
    half = self.box_sizes / 2 + clearance
    return np.any(geometry.box_overlap(np, points, 0.0, self.box_centers, half), axis=-1)

  def world(self, cloud: np.ndarray | None = None) -> worlds.World:
    """This environment as a `mpnet_jax.worlds.World` (its boxes, optionally a cloud)."""
    return worlds.box_world(self.bounds, self.box_centers, self.box_sizes, cloud=cloud)

  def in_bounds(self, points: np.ndarray) -> np.ndarray:
    """`[N]` bool, True where a point lies inside the closed workspace."""
    points = np.asarray(points, np.float64).reshape(-1, self.dim)
    return np.all((points >= self.bounds[:, 0]) & (points <= self.bounds[:, 1]), axis=-1)

  def sample_free(
    self,
    rng: np.random.Generator | int | np.random.SeedSequence,
    num: int,
    clearance: float = 0.0,
  ) -> np.ndarray:
    """Samples points uniformly in the free space by rejection.

    Args:
      rng: A numpy Generator (advanced in place) or a seed for a new one.
      num: Number of points.
      clearance: Points closer than this to a box (in the max norm) are
        rejected too, so the samples are uniform in the free space of the
        inflated boxes.

    Returns:
      `[num, D]` float64 points, each exactly representable in float32.

    Raises:
      ValueError: if the free space is (nearly) empty.
    """
    rng = _as_generator(rng)
    out = np.empty((0, self.dim))
    low, high = self.bounds[:, 0], self.bounds[:, 1]
    for _ in range(1000):
      if len(out) >= num:
        break
      batch = max(2 * (num - len(out)), 16)
      points = rng.uniform(low, high, size=(batch, self.dim)).astype(np.float32).astype(np.float64)
      out = np.concatenate([out, points[~self.in_collision(points, clearance)]])
    else:
      raise ValueError(
        f"Could not sample {num} free points in environment {self.name}:{self.env_id} with "
        f"clearance {clearance}; the free space looks empty."
      )
    return out[:num]


class MpnetLayouts(NamedTuple):
  """MPNet's Simple2D layouts, read from `obs.dat` and `obs_perm2.dat` and checked."""

  centers: np.ndarray  # [20, 2] float64 candidate centres (the first 40 values of obs.dat).
  rows: np.ndarray  # [77520, 7] int32 candidate indices of each environment (obs_perm2.dat).
  sha256: str  # Hex digest of `centers` and `rows` (little-endian), what fixes the boxes.


def _layout_paths(directory: str | os.PathLike) -> tuple[str, str, str]:
  if isinstance(directory, bool) or not isinstance(directory, (str, os.PathLike)):
    raise ValueError(
      f"`layouts` must be a folder path (str or os.PathLike) or None, got {directory!r}."
    )
  directory = os.path.abspath(os.path.expanduser(os.fspath(directory)))
  if not os.path.isdir(directory):
    what = "is not a folder" if os.path.exists(directory) else "does not exist"
    raise ValueError(
      f"MPNet layouts folder {directory!r} {what}; expected a folder holding MPNet's "
      f"{MPNET_CENTERS_FILE} and {MPNET_ROWS_FILE}."
    )
  return (
    directory,
    os.path.join(directory, MPNET_CENTERS_FILE),
    os.path.join(directory, MPNET_ROWS_FILE),
  )


def _read_bytes(path: str, what: str) -> bytes:
  if not os.path.isfile(path):
    raise ValueError(f"MPNet layout file {path!r} does not exist; expected {what}.")
  with open(path, "rb") as f:
    return f.read()


def read_mpnet_layouts(directory: str | os.PathLike) -> MpnetLayouts:
  """Reads and checks MPNet's Simple2D layout files in `directory`.

  Args:
    directory: A folder holding MPNet's `obs.dat` (raw little-endian float64,
      no header; the first 40 values are the 20 (x, y) candidate centres, the
      rest is padding) and `obs_perm2.dat` (raw little-endian int32, 77520 rows
      of 7 distinct candidate indices).

  Returns:
    An `MpnetLayouts`; environment `i` has its boxes centred at
    `centers[rows[i]]`.

  Raises:
    ValueError: naming the folder or file and the problem: a missing folder or
      file, a wrong size, a non-finite centre or one outside the workspace, an
      index out of range or repeated within a row.
  """
  _, obs_path, perm_path = _layout_paths(directory)
  num_values = 2 * SIMPLE2D_NUM_CANDIDATES
  obs_bytes = _read_bytes(obs_path, f"MPNet's {SIMPLE2D_NUM_CANDIDATES} candidate centres")
  if len(obs_bytes) < 8 * num_values or len(obs_bytes) % 8:
    raise ValueError(
      f"MPNet layout file {obs_path!r} has {len(obs_bytes)} bytes; expected raw float64 "
      f"values (a multiple of 8 bytes), at least {num_values} of them "
      f"({SIMPLE2D_NUM_CANDIDATES} x 2 candidate centres, {8 * num_values} bytes)."
    )
  centers = np.frombuffer(obs_bytes, dtype="<f8", count=num_values).reshape(-1, 2)
  low, high = SIMPLE2D_BOUNDS[:, 0], SIMPLE2D_BOUNDS[:, 1]
  bad = ~(np.isfinite(centers) & (centers >= low) & (centers <= high)).all(axis=1)
  if bad.any():
    j = int(np.flatnonzero(bad)[0])
    raise ValueError(
      f"MPNet layout file {obs_path!r}: candidate centre {j} is {centers[j].tolist()}; "
      f"expected finite values inside the workspace {SIMPLE2D_BOUNDS.tolist()}."
    )
  perm_bytes = _read_bytes(perm_path, f"MPNet's {SIMPLE2D_NUM_ENVS} x {SIMPLE2D_NUM_BOXES} rows")
  expected = 4 * SIMPLE2D_NUM_BOXES * SIMPLE2D_NUM_ENVS
  if len(perm_bytes) != expected:
    raise ValueError(
      f"MPNet layout file {perm_path!r} has {len(perm_bytes)} bytes; expected {expected} "
      f"({SIMPLE2D_NUM_ENVS} x {SIMPLE2D_NUM_BOXES} int32 candidate indices)."
    )
  rows = np.frombuffer(perm_bytes, dtype="<i4").reshape(SIMPLE2D_NUM_ENVS, SIMPLE2D_NUM_BOXES)
  out_of_range = (rows < 0) | (rows >= SIMPLE2D_NUM_CANDIDATES)
  if out_of_range.any():
    r, k = (int(x) for x in np.argwhere(out_of_range)[0])
    raise ValueError(
      f"MPNet layout file {perm_path!r}: row {r} holds index {int(rows[r, k])}, out of range; "
      f"expected indices 0 <= j < {SIMPLE2D_NUM_CANDIDATES} into {MPNET_CENTERS_FILE}'s "
      "candidate centres."
    )
  repeated = (np.diff(np.sort(rows, axis=1), axis=1) == 0).any(axis=1)
  if repeated.any():
    r = int(np.flatnonzero(repeated)[0])
    raise ValueError(
      f"MPNet layout file {perm_path!r}: row {r} is {rows[r].tolist()}, which repeats a "
      f"candidate; expected {SIMPLE2D_NUM_BOXES} distinct indices per row."
    )
  centers, rows = centers.astype(np.float64), rows.astype(np.int32)
  digest = hashlib.sha256(centers.astype("<f8").tobytes() + rows.astype("<i4").tobytes())
  centers.setflags(write=False)
  rows.setflags(write=False)
  return MpnetLayouts(centers, rows, digest.hexdigest())


@functools.lru_cache(maxsize=4)
def _cached_layouts(directory: str, stamp: tuple) -> MpnetLayouts:
  del stamp  # Part of the cache key only: changed files are read again.
  return read_mpnet_layouts(directory)


def mpnet_layouts(directory: str | os.PathLike) -> MpnetLayouts:
  """`read_mpnet_layouts(directory)`, read once per process while the files do not change."""
  directory, obs_path, perm_path = _layout_paths(directory)
  try:
    stamp = tuple((s.st_mtime_ns, s.st_size) for s in map(os.stat, (obs_path, perm_path)))
  except OSError:
    return read_mpnet_layouts(directory)  # Raises the error that names the missing file.
  return _cached_layouts(directory, stamp)


@functools.lru_cache(maxsize=8)
def _generated_tables(
  seed: int, dim: int, num_candidates: int, center_range: float, num_envs: int
) -> tuple[np.ndarray, np.ndarray]:
  """Candidate centres [num_candidates, dim] and a permutation of the combination ranks.

  The centres are uniform in [-center_range, center_range]^dim, drawn first
  from `SeedSequence([seed, dim])`; the permutation of `range(num_envs)` is
  drawn next from the same Generator.
  """
  rng = np.random.default_rng(np.random.SeedSequence([seed, dim]))
  centers = rng.uniform(-center_range, center_range, size=(num_candidates, dim))
  order = rng.permutation(num_envs)
  centers.setflags(write=False)
  order.setflags(write=False)
  return centers, order


def _check_env_id(name: str, i: int, count: int) -> int:
  if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
    raise ValueError(f"{name} environment id must be an int, got {i!r}.")
  if not 0 <= int(i) < count:
    raise ValueError(f"{name} environment id {i} is out of range; expected 0 <= i < {count}.")
  return int(i)


def _check_seed(seed: int) -> int:
  if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
    raise ValueError(f"`seed` must be a non-negative int, got {seed!r}.")
  return int(seed)


def _unrank_combination(rank: int, n: int, k: int) -> list[int]:
  """The `rank`-th k-subset of range(n) in lexicographic order."""
  out = []
  start = 0
  for slot in range(k):
    for value in range(start, n):
      count = math.comb(n - value - 1, k - slot - 1)
      if rank < count:
        out.append(value)
        start = value + 1
        break
      rank -= count
  return out


def simple2d_environment(
  i: int, seed: int = 0, layouts: str | os.PathLike | None = None
) -> Environment:
  """Simple2D environment `i`: seven 5 x 5 boxes in [-20, 20]^2.

  Args:
    i: Layout index, `0 <= i < C(20, 7) = 77520`. MPNet used 0-99 as seen and
      100-109 as unseen environments.
    seed: Seed of the project's generator: 20 candidate centres uniform in
      [-15, 15]^2 and the permutation of the 77520 combinations of 7 of them.
      Unused with `layouts`.
    layouts: None or `''` for the project's generator; otherwise a folder
      holding MPNet's `obs.dat` and `obs_perm2.dat` (`read_mpnet_layouts`),
      which gives exactly MPNet's environment `i`.

  Returns:
    An `Environment` with bounds [-20, 20]^2 and seven 5 x 5 boxes: box j is
    centred at candidate `combo[j]`, where `combo` is the (strictly
    increasing) combination of rank `order[i]`, or, with `layouts`, at
    `obs[perm[i][j]]`.

  Raises:
    ValueError: if `i` is out of range, or the layout files are missing or
      malformed.
  """
  i = _check_env_id("Simple2D", i, SIMPLE2D_NUM_ENVS)
  if layouts is not None and layouts != "":
    tables = mpnet_layouts(layouts)
    centers = tables.centers[tables.rows[i]]
  else:
    candidates, order = _generated_tables(
      _check_seed(seed), 2, SIMPLE2D_NUM_CANDIDATES, SIMPLE2D_CENTER_RANGE, SIMPLE2D_NUM_ENVS
    )
    combo = _unrank_combination(int(order[i]), SIMPLE2D_NUM_CANDIDATES, SIMPLE2D_NUM_BOXES)
    centers = candidates[combo]
  sizes = np.full_like(centers, SIMPLE2D_BOX_SIZE)
  return Environment("simple2d", i, SIMPLE2D_BOUNDS.copy(), centers, sizes)


def complex3d_environment(i: int, seed: int = 0) -> Environment:
  """Complex3D environment `i` for the candidate set drawn from `seed`.

  Args:
    i: Layout index, `0 <= i < C(20, 10) = 184756`.
    seed: Seed of the 20 candidate centres and of the combination permutation.

  Returns:
    An `Environment` with bounds [-20, 20]^3 and the 10 boxes of
    `COMPLEX3D_BOX_SIZES`, box j centred at candidate `combo[j]`, where
    `combo` is the (strictly increasing) combination of rank `order[i]`.

  Raises:
    ValueError: if `i` is out of range.
  """
  i = _check_env_id("Complex3D", i, COMPLEX3D_NUM_ENVS)
  candidates, order = _generated_tables(
    _check_seed(seed), 3, COMPLEX3D_NUM_CANDIDATES, COMPLEX3D_CENTER_RANGE, COMPLEX3D_NUM_ENVS
  )
  combo = _unrank_combination(int(order[i]), COMPLEX3D_NUM_CANDIDATES, len(COMPLEX3D_BOX_SIZES))
  return Environment(
    "complex3d", i, COMPLEX3D_BOUNDS.copy(), candidates[combo], COMPLEX3D_BOX_SIZES.copy()
  )


class WorldFamily(NamedTuple):
  """A registered family of box worlds."""

  factory: Callable[..., Environment]  # factory(i, *, seed, **options) -> Environment.
  num_envs: int  # Its environment ids are 0 <= i < num_envs.
  bounds: np.ndarray  # [W, 2] workspace bounds, shared by the family's environments.
  robot: Robot  # What moves in it (a point robot limited to `bounds` unless given).
  options: tuple[str, ...] | None  # Keyword options the factory takes besides seed (None: any).

  @property
  def dim(self) -> int:
    """Workspace dimension W."""
    return int(self.bounds.shape[0])


_WORLDS: dict[str, WorldFamily] = {}


def _factory_options(factory: Callable[..., Any]) -> tuple[str, ...] | None:
  params = list(inspect.signature(factory).parameters.values())
  if any(p.kind is p.VAR_KEYWORD for p in params):
    return None
  keywords = [p.name for p in params[1:] if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
  if "seed" not in keywords:
    raise ValueError(
      f"World factory {getattr(factory, '__name__', factory)!r} takes no `seed` keyword; "
      "expected factory(i, *, seed, **options) -> Environment."
    )
  return tuple(k for k in keywords if k != "seed")


def register_world(
  name: str,
  factory: Callable[..., Environment],
  *,
  num_envs: int,
  bounds: Any,
  robot: Robot | None = None,
) -> None:
  """Registers (or replaces) the family of worlds `name`, as `brax.envs.register_environment`.

  Args:
    name: The family's name, what `config.env` holds.
    factory: `factory(i, *, seed, **options) -> Environment`, deterministic in
      its arguments, for `0 <= i < num_envs`.
    num_envs: Number of distinct environments.
    bounds: `[W, 2]` workspace bounds of its environments.
    robot: what moves in them (`mpnet_jax.robots.Robot`); by default a point
      robot limited to `bounds`.

  Raises:
    ValueError: for an empty name, a factory that is not callable or takes no
      `seed`, or counts below 1.
  """
  if not isinstance(name, str) or not name:
    raise ValueError(f"A world's name must be a non-empty str, got {name!r}.")
  if not callable(factory):
    raise ValueError(f"World {name!r}: `factory` must be callable, got {factory!r}.")
  if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
    raise ValueError(f"World {name!r}: `num_envs` must be an int >= 1, got {num_envs!r}.")
  bounds = np.asarray(bounds, np.float64)
  if robot is None:
    robot = robots.point_robot(bounds)
  options = _factory_options(factory)
  _WORLDS[name] = WorldFamily(factory, int(num_envs), bounds, robot, options)


def world_names() -> tuple[str, ...]:
  """The registered families' names, in registration order."""
  return tuple(_WORLDS)


def world_family(name: str) -> WorldFamily:
  """The registered family `name`.

  Raises:
    ValueError: if no family `name` is registered, listing those that are.
  """
  family = _WORLDS.get(name) if isinstance(name, str) else None
  if family is None:
    raise ValueError(f"Unknown world {name!r}; the registered worlds are {world_names()}.")
  return family


def get_world(name: str, i: int, seed: int = 0, **options: Any) -> Environment:
  """Environment `i` of the registered family `name`, as `brax.envs.get_environment`.

  Args:
    name: A registered family (`world_names()`), e.g. 'simple2d' or 'complex3d'.
    i: Environment id, `0 <= i < num_environments(name)`.
    seed: Seed of the family's generator.
    **options: The family's own options, e.g. `layouts` for 'simple2d'.

  Returns:
    `factory(i, seed=seed, **options)`.

  Raises:
    ValueError: for an unknown family or an option it does not take, or the
      factory's own errors (e.g. `i` out of range).
  """
  family = world_family(name)
  if family.options is not None:
    unknown = sorted(set(options) - set(family.options))
    if unknown:
      raise ValueError(
        f"World {name!r} takes no option {', '.join(map(repr, unknown))}; its options are "
        f"{family.options}."
      )
  return family.factory(i, seed=seed, **options)


# The name earlier callers use.
make_environment = get_world


def num_environments(name: str) -> int:
  """Number of distinct environments of the registered family `name`."""
  return world_family(name).num_envs


def world_robot(name: str) -> Robot:
  """The robot that moves in the family `name`'s environments."""
  return world_family(name).robot


def env_dim(name: str) -> int:
  """Workspace dimension of the registered family `name`."""
  return world_family(name).dim


register_world("simple2d", simple2d_environment, num_envs=SIMPLE2D_NUM_ENVS, bounds=SIMPLE2D_BOUNDS)
register_world(
  "complex3d", complex3d_environment, num_envs=COMPLEX3D_NUM_ENVS, bounds=COMPLEX3D_BOUNDS
)
