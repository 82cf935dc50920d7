"""Task arrays: a split's environments and paths as arrays, and the samples each trainer draws.

`SplitProblems` holds a split's task arrays (`adaptation.PathTask` per
environment); `pnet_samples`, `cnet_samples` and `sample_meta_batch` draw the
batches of pre-training and meta-training. Nothing here touches the file system.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from mpnet_jax import worlds as worlds_lib
from mpnet_jax.core import adaptation, losses, metrics, nearest
from mpnet_jax.runtime import seeds
from mpnet_jax.worlds import World


def pnet_samples(
  encodings: np.ndarray, paths: np.ndarray, path_lengths: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
  """All `(encoding, p_m, goal) -> p_{m+1}` pairs of a set of expert paths.

  Vectorised over environments, paths and waypoints (no per-sample Python).

  Args:
    encodings: `[E, L]` one encoding per environment.
    paths: `[E, P, W, D]` padded expert paths.
    path_lengths: `[E, P]` number of real waypoints of each path.

  Returns:
    `inputs [N, L + 2D]` and `targets [N, D]` float32, one row per transition.
  """
  e, p, w, d = paths.shape
  if encodings.shape[0] != e:
    raise ValueError(
      f"`encodings` has {encodings.shape[0]} rows, expected {e} (one per environment)."
    )
  if path_lengths.shape != (e, p):
    raise ValueError(f"`path_lengths` has shape {path_lengths.shape}, expected {(e, p)}.")
  goal_idx = np.clip(path_lengths - 1, 0, w - 1)
  goals = np.take_along_axis(paths, goal_idx[:, :, None, None], axis=2)[:, :, 0]  # [E, P, D]
  valid = np.arange(w - 1)[None, None, :] < (path_lengths[:, :, None] - 1)  # [E, P, W-1]
  ei, pi, mi = np.nonzero(valid)
  inputs = np.concatenate([encodings[ei], paths[ei, pi, mi], goals[ei, pi]], axis=-1)
  return inputs.astype(np.float32), paths[ei, pi, mi + 1].astype(np.float32)


def cnet_samples(
  envs: list,
  clouds: np.ndarray,
  *,
  lines_per_env: int,
  points_per_line: int,
  seed: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
  """CNet's regression samples: points of random free start/goal lines.

  For each environment, `lines_per_env` start/goal pairs are drawn uniformly in
  the free space (`Environment.sample_free`, seeded by the `'cnet_lines'`
  stream of `(seed, env_id)`), and `points_per_line` equidistant points of
  each straight segment, start and goal included, are labelled with the
  analytic cost `c(x) = sigmoid(-min_m ||x - o_m||)` of the environment's cloud.

  Args:
    envs: `[N]` `mpnet_jax.data.Environment`s.
    clouds: `[N, M, D]` their obstacle clouds.
    lines_per_env: start/goal pairs per environment.
    points_per_line: points per segment (>= 2).
    seed: sampling seed.

  Returns:
    `env_index [S]` int32 (row into `envs`), `points [S, D]`, `goals [S, D]`
    and `targets [S]` float32, with `S = N * lines_per_env * points_per_line`.
  """
  if len(envs) != len(clouds):
    raise ValueError(f"`clouds` has {len(clouds)} rows, expected {len(envs)} (one per env).")
  if lines_per_env < 1 or points_per_line < 2:
    raise ValueError(
      f"cnet.lines_per_env must be >= 1 and cnet.points_per_line >= 2, got "
      f"{lines_per_env} and {points_per_line}."
    )
  t = np.linspace(0.0, 1.0, points_per_line)[None, :, None]  # [1, K, 1]
  points, goals = [], []
  for env in envs:
    rng = np.random.default_rng(seeds.env_sequence(seed, env.env_id, "cnet_lines"))
    ends = env.sample_free(rng, 2 * lines_per_env)
    start, goal = ends[:lines_per_env, None], ends[lines_per_env:, None]  # [L, 1, D]
    points.append((start + t * (goal - start)).reshape(-1, env.dim))
    goals.append(
      np.broadcast_to(goal, (lines_per_env, points_per_line, env.dim)).reshape(-1, env.dim)
    )
  points = np.stack(points).astype(np.float32)  # [N, L * K, D]
  goals = np.stack(goals).astype(np.float32)
  cost = jax.jit(
    lambda p, c: jax.lax.map(
      lambda a: jax.nn.sigmoid(-losses.nearest_distance(a[0], a[1])), (p, c), batch_size=16
    )
  )
  targets = np.asarray(cost(points, jnp.asarray(clouds, jnp.float32)), np.float32)
  n, per_env, d = points.shape
  index = np.repeat(np.arange(n, dtype=np.int32), per_env)
  return index, points.reshape(-1, d), goals.reshape(-1, d), targets.reshape(-1)


def cnet_env_ids(config: ml_collections.ConfigDict, ds) -> np.ndarray:
  """Ids of CNet's training environments: the first `cnet.num_envs` that are not unseen."""
  from mpnet_jax import data  # The data layer is needed by CNet only.

  n = config.cnet.num_envs
  spec = {"data": dict(ds.config["data"], num_enet_clouds=n)}
  total = data.num_environments(config.env) - len(ds.unseen_envs)
  if not 1 <= n <= total:
    raise ValueError(
      f"config.cnet.num_envs is {n}; expected 1 .. {total} ({config.env!r} environments "
      "besides the unseen ones)."
    )
  return data.enet_env_ids(spec)


class SplitProblems(NamedTuple):
  """Arrays of a split's planning problems, one row per environment.

  Attributes:
    task: a `PathTask` of `[E, ...]` arrays (no expert).
    expert: `[E, P, W, D]` padded expert paths.
    expert_mask: `[E, P, W]` real waypoints (absent paths keep two, weighted out).
    path_mask: `[E, P]` real paths.
    epsilon: `[E]` collision radius of each cloud (`metrics.point_cloud_epsilon`).
    box_centers: `[E, K, D]` or None (MPNet-format data).
    box_sizes: `[E, K, D]` or None.
    env_ids: `[E]` dataset environment ids.
    worlds: the environments' `World`s stacked with a leading `[E]` axis
      (`worlds.stack_worlds`: padded to one shape) for robot datasets (the
      Panda's), or None for box datasets.
  """

  task: adaptation.PathTask
  expert: np.ndarray  # [E, P, W, D]
  expert_mask: np.ndarray  # [E, P, W]
  path_mask: np.ndarray  # [E, P]
  epsilon: np.ndarray  # [E]
  box_centers: np.ndarray | None  # [E, K, D]
  box_sizes: np.ndarray | None  # [E, K, D]
  env_ids: np.ndarray  # [E]
  worlds: World | None = None  # [E, ...]

  @property
  def num_envs(self) -> int:
    return int(self.path_mask.shape[0])

  def env_task(self, e: int) -> adaptation.PathTask:
    """The `PathTask` of environment row `e`."""
    return jax.tree_util.tree_map(lambda a: a[e], self.task)

  def env_boxes(self, e: int) -> tuple[Any, Any]:
    """`(box_centers [K, D], box_sizes [K, D])` of environment row `e`, or `(None, None)`."""
    if self.box_centers is None:
      return None, None
    return self.box_centers[e], self.box_sizes[e]

  def env_world(self, e: int) -> World | None:
    """The (padded) `World` of environment row `e`, or None for box datasets."""
    if self.worlds is None:
      return None
    return jax.tree_util.tree_map(lambda a: a[e], self.worlds)


def cloud_grids(clouds: np.ndarray, bounds: np.ndarray) -> nearest.CloudGrid:
  """The `[E, ...]` nearest-point grids of `[E, M, D]` clouds in a `[D, 2]` workspace.

  The workspace is padded by `nearest.DEFAULT_MARGIN` of its extent on every
  side (rollouts that overshoot it stay on the grid) and cut into
  `nearest.DEFAULT_CELLS_PER_AXIS` cells per axis; every environment gets
  the same candidate-list length K, so tasks batch together.
  """
  bounds = np.asarray(bounds, np.float64)
  lower, upper = bounds[:, 0], bounds[:, 1]
  pad = nearest.DEFAULT_MARGIN * (upper - lower)
  return nearest.build_grids(
    np.asarray(clouds),
    lower=lower - pad,
    upper=upper + pad,
    cells_per_axis=nearest.DEFAULT_CELLS_PER_AXIS[bounds.shape[0]],
  )


def split_problems(
  split,
  encodings: np.ndarray,
  *,
  as_numpy: bool = False,
  grid_bounds: np.ndarray | None = None,
  worlds: Sequence[World] | None = None,
) -> SplitProblems:
  """The `SplitProblems` of a dataset split and its environments' `[E, L]` encodings.

  With `as_numpy`, the task's arrays stay on the host (for host-side sampling).
  With `grid_bounds` (the `[D, 2]` workspace), `task.grid` holds each cloud's
  nearest-point grid (`cloud_grids`), which the hard-min collision term of
  `L_adapt` then searches. `worlds` (one `World` per split environment, for
  robot datasets) are stacked into `SplitProblems.worlds`.
  """
  if worlds is not None and len(worlds) != len(split.env_ids):
    raise ValueError(
      f"{len(worlds)} worlds for a split of {len(split.env_ids)} environments; expected one each."
    )
  lengths = split.path_lengths
  w = split.paths.shape[2]
  goal_idx = np.clip(lengths - 1, 0, w - 1)
  starts = split.paths[:, :, 0]
  goals = np.take_along_axis(split.paths, goal_idx[:, :, None, None], axis=2)[:, :, 0]
  # Padded (absent) paths keep a valid two-point mask and are weighted out.
  expert_mask = np.arange(w)[None, None, :] < np.maximum(lengths, 2)[:, :, None]
  eps = np.array([float(metrics.point_cloud_epsilon(c)) for c in split.clouds], np.float32)
  task = adaptation.PathTask(
    encoding=jnp.asarray(encodings, jnp.float32),
    cloud=jnp.asarray(split.clouds, jnp.float32),
    starts=jnp.asarray(starts, jnp.float32),
    goals=jnp.asarray(goals, jnp.float32),
    grid=None if grid_bounds is None else cloud_grids(split.clouds, grid_bounds),
  )
  if as_numpy:
    task = jax.tree_util.tree_map(np.asarray, task)
  return SplitProblems(
    task=task,
    expert=split.paths,
    expert_mask=expert_mask,
    path_mask=split.mask,
    epsilon=eps,
    box_centers=split.box_centers,
    box_sizes=split.box_sizes,
    env_ids=split.env_ids,
    worlds=None if worlds is None else worlds_lib.stack_worlds(worlds),
  )


def sample_meta_batch(
  problems: SplitProblems,
  rng: np.random.Generator,
  num_tasks: int,
  num_paths: int,
  paths_per_env: int = 0,
) -> tuple[adaptation.PathTask, np.ndarray]:
  """Samples `num_tasks` environments and `num_paths` real paths of each.

  Environments are drawn without replacement (with, when there are fewer),
  and so are the paths of each, from the first `paths_per_env` real paths of
  the environment (0: all of them).

  Args:
    problems: a training split's `SplitProblems` (host arrays).
    rng: NumPy generator.
    num_tasks: T.
    num_paths: K.
    paths_per_env: the pool of paths of each environment (0: all).

  Returns:
    `(task, expert_mask)`: a `PathTask` of `[T, ...]` arrays whose `expert` is
    the padded `[T, K, W, D]` waypoints, and their `[T, K, W]` mask.
  """
  task, path_mask = problems.task, problems.path_mask
  num_envs = path_mask.shape[0]
  envs = rng.choice(num_envs, num_tasks, replace=num_tasks > num_envs)
  paths = []
  for e in envs:
    real = np.flatnonzero(path_mask[e])
    if paths_per_env:
      real = real[:paths_per_env]
    if not real.size:
      raise ValueError(f"Training environment row {e} has no training paths.")
    paths.append(rng.choice(real, num_paths, replace=num_paths > real.size))
  paths = np.stack(paths)
  pick = lambda a: a[envs[:, None], paths]
  batch = adaptation.PathTask(
    encoding=task.encoding[envs],
    cloud=task.cloud[envs],
    starts=pick(task.starts),
    goals=pick(task.goals),
    expert=pick(problems.expert).astype(np.float32),
    grid=None if task.grid is None else jax.tree_util.tree_map(lambda a: a[envs], task.grid),
  )
  return batch, pick(problems.expert_mask)


# The study options a variant may set, by the key its spec and stage name use, with the
# `config.meta` field each sets and the seed's value (a variant that leaves an option out
