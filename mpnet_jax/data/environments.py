"""MPNet's obstacle environments: Simple2D and Complex3D.

An environment is a set of axis-aligned boxes inside a box-shaped workspace.
A point collides with box k when `|x - c_k| <= s_k / 2` in every coordinate
(closed boxes, as MPNet's `IsInCollision`).

- **Simple2D** uses MPNet's own layouts: 20 candidate centres (`obs.dat`) and
  77520 index rows of 7 (`obs_perm2.dat`), shipped with this package together
  with MPNet's MIT licence. Environment `i` has 5 x 5 boxes centred at
  `obs[perm[i]]` in the workspace [-20, 20]^2.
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
import importlib.resources
import math

import numpy as np

SIMPLE2D_BOUNDS = np.array([[-20.0, 20.0], [-20.0, 20.0]])
SIMPLE2D_BOX_SIZE = 5.0
SIMPLE2D_NUM_BOXES = 7
SIMPLE2D_NUM_CANDIDATES = 20
SIMPLE2D_NUM_ENVS = 77520  # Rows of obs_perm2.dat.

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
ENV_NAMES = ("simple2d", "complex3d")

_ASSETS = ("assets", "simple2d")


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
    return np.any(np.all(np.abs(points[:, None, :] - self.box_centers) <= half, axis=-1), axis=-1)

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


@functools.lru_cache(maxsize=1)
def _simple2d_tables() -> tuple[np.ndarray, np.ndarray]:
  """Loads MPNet's candidate centres [20, 2] and index rows [77520, 7]."""
  root = importlib.resources.files("mpnet_jax.data").joinpath(*_ASSETS)
  obs_bytes = root.joinpath("obs.dat").read_bytes()
  perm_bytes = root.joinpath("obs_perm2.dat").read_bytes()
  num_values = 2 * SIMPLE2D_NUM_CANDIDATES
  if len(obs_bytes) < 8 * num_values:
    raise ValueError(
      f"Packaged file obs.dat has {len(obs_bytes)} bytes; expected at least {8 * num_values}."
    )
  if len(perm_bytes) != 4 * SIMPLE2D_NUM_BOXES * SIMPLE2D_NUM_ENVS:
    raise ValueError(
      f"Packaged file obs_perm2.dat has {len(perm_bytes)} bytes; expected "
      f"{4 * SIMPLE2D_NUM_BOXES * SIMPLE2D_NUM_ENVS} ({SIMPLE2D_NUM_ENVS} x "
      f"{SIMPLE2D_NUM_BOXES} int32)."
    )
  obs = np.frombuffer(obs_bytes, dtype="<f8", count=num_values).reshape(-1, 2).copy()
  perm = np.frombuffer(perm_bytes, dtype="<i4").reshape(-1, SIMPLE2D_NUM_BOXES).copy()
  obs.setflags(write=False)
  perm.setflags(write=False)
  return obs, perm


def _check_env_id(name: str, i: int, count: int) -> int:
  if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
    raise ValueError(f"{name} environment id must be an int, got {i!r}.")
  if not 0 <= int(i) < count:
    raise ValueError(f"{name} environment id {i} is out of range; expected 0 <= i < {count}.")
  return int(i)


def simple2d_environment(i: int) -> Environment:
  """MPNet's Simple2D environment `i`.

  Args:
    i: Layout index, `0 <= i < 77520`. MPNet used 0-99 as seen and 100-109 as
      unseen environments.

  Returns:
    An `Environment` with bounds [-20, 20]^2 and seven 5 x 5 boxes centred at
    `obs[perm[i]]`.

  Raises:
    ValueError: if `i` is out of range.
  """
  i = _check_env_id("Simple2D", i, SIMPLE2D_NUM_ENVS)
  obs, perm = _simple2d_tables()
  centers = obs[perm[i]]
  sizes = np.full_like(centers, SIMPLE2D_BOX_SIZE)
  return Environment("simple2d", i, SIMPLE2D_BOUNDS.copy(), centers, sizes)


@functools.lru_cache(maxsize=8)
def _complex3d_tables(seed: int) -> tuple[np.ndarray, np.ndarray]:
  """Candidate centres [20, 3] and the permutation of combination ranks."""
  rng = np.random.default_rng(np.random.SeedSequence([seed, 3]))
  centers = rng.uniform(
    -COMPLEX3D_CENTER_RANGE, COMPLEX3D_CENTER_RANGE, size=(COMPLEX3D_NUM_CANDIDATES, 3)
  )
  order = rng.permutation(COMPLEX3D_NUM_ENVS)
  centers.setflags(write=False)
  order.setflags(write=False)
  return centers, order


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
  candidates, order = _complex3d_tables(int(seed))
  combo = _unrank_combination(int(order[i]), COMPLEX3D_NUM_CANDIDATES, len(COMPLEX3D_BOX_SIZES))
  return Environment(
    "complex3d", i, COMPLEX3D_BOUNDS.copy(), candidates[combo], COMPLEX3D_BOX_SIZES.copy()
  )


def num_environments(name: str) -> int:
  """Number of distinct layouts of family `name` ('simple2d' or 'complex3d')."""
  if name == "simple2d":
    return SIMPLE2D_NUM_ENVS
  if name == "complex3d":
    return COMPLEX3D_NUM_ENVS
  raise ValueError(f"Unknown environment family {name!r}; expected one of {ENV_NAMES}.")


def make_environment(name: str, i: int, seed: int = 0) -> Environment:
  """Environment `i` of family `name`; `seed` only matters for 'complex3d'."""
  if name == "simple2d":
    return simple2d_environment(i)
  if name == "complex3d":
    return complex3d_environment(i, seed=seed)
  raise ValueError(f"Unknown environment family {name!r}; expected one of {ENV_NAMES}.")


def env_dim(name: str) -> int:
  """Workspace dimension of family `name`."""
  dims = {"simple2d": 2, "complex3d": 3}
  if name not in dims:
    raise ValueError(f"Unknown environment family {name!r}; expected one of {ENV_NAMES}.")
  return dims[name]
