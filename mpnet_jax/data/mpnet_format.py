"""Readers and writers for MPNet's raw dataset files.

MPNet stores every array as raw little-endian float64 with no header, row-major:

- `obs_cloud/obc{i}.dat`: the point cloud of environment `i`, `N x D`;
- `e{i}/path{j}.dat`: path `j` of environment `i`, `waypoints x D`, from the
  start to the goal.

`read_mpnet_folder` turns such a folder into a `Dataset` (without boxes, which
MPNet's files do not hold) so that a user who has MPNet's Simple2D or Complex3D
data can train on it directly.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from mpnet_jax.data import datasets

_ITEM = 8  # bytes per float64


def _read_raw(path: str | os.PathLike, dim: int, what: str) -> np.ndarray:
  """Reads a raw float64 file as `[rows, dim]`, validating its size."""
  if isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or dim < 1:
    raise ValueError(f"`dim` must be a positive int, got {dim!r}.")
  path = os.fspath(path)
  if not os.path.isfile(path):
    raise ValueError(f"MPNet {what} file {path!r} does not exist.")
  size = os.path.getsize(path)
  if size == 0:
    raise ValueError(f"MPNet {what} file {path!r} is empty; expected rows of {dim} float64.")
  if size % _ITEM:
    raise ValueError(
      f"MPNet {what} file {path!r} has {size} bytes, not a multiple of 8 (float64): "
      "it is truncated or not an MPNet file."
    )
  count = size // _ITEM
  if count % dim:
    raise ValueError(
      f"MPNet {what} file {path!r} holds {count} float64 values, not a multiple of "
      f"dim={dim}: it is truncated or has another dimension."
    )
  values = np.fromfile(path, dtype="<f8").reshape(-1, dim)
  bad = ~np.isfinite(values)
  if bad.any():
    row = int(np.nonzero(bad.any(axis=1))[0][0])
    raise ValueError(
      f"MPNet {what} file {path!r} holds {int(bad.sum())} NaN or inf values (first in row "
      f"{row}); the file is damaged."
    )
  big = np.abs(values) > np.finfo(np.float32).max
  if big.any():
    row = int(np.nonzero(big.any(axis=1))[0][0])
    raise ValueError(
      f"MPNet {what} file {path!r} holds {int(big.sum())} values beyond float32's range "
      f"(first in row {row}, e.g. {values[big][0]!r}); the file is damaged or not MPNet's."
    )
  return values


def read_mpnet_cloud(
  path: str | os.PathLike, dim: int, num_points: int | None = None
) -> np.ndarray:
  """Reads an MPNet obstacle cloud `obc{i}.dat`.

  Args:
    path: The file.
    dim: Workspace dimension D.
    num_points: If given, the expected number of points N (1400 for MPNet's
      Simple2D, 2000 for Complex3D).

  Returns:
    `[N, dim]` float32 points.

  Raises:
    ValueError: naming the file, if it is missing, empty, truncated, not a
      multiple of `dim` values, holds NaN, inf or values beyond float32's
      range, or holds other than `num_points` points.
  """
  cloud = _read_raw(path, dim, "cloud")
  if num_points is not None and cloud.shape[0] != num_points:
    raise ValueError(
      f"MPNet cloud file {os.fspath(path)!r} holds {cloud.shape[0]} points of dim {dim}; "
      f"expected {num_points}."
    )
  return cloud.astype(np.float32)


def read_mpnet_path(
  path: str | os.PathLike, dim: int, dtype: np.typing.DTypeLike = np.float64
) -> np.ndarray:
  """Reads an MPNet path `path{j}.dat`.

  Args:
    path: The file.
    dim: Workspace dimension D.
    dtype: Output dtype; the default float64 keeps the file's values exactly.

  Returns:
    `[W, dim]` waypoints from the start to the goal.

  Raises:
    ValueError: naming the file, if it is missing, empty, truncated, not a
      multiple of `dim` values, or holds NaN, inf or values beyond float32's
      range.
  """
  return _read_raw(path, dim, "path").astype(dtype)


def _write_raw(path: str | os.PathLike, points: np.ndarray, what: str) -> None:
  points = np.asarray(points)
  if points.ndim != 2 or points.shape[0] == 0 or points.shape[1] == 0:
    raise ValueError(f"MPNet {what} `points` must have shape [N>0, D>0], got {points.shape}.")
  if not np.all(np.isfinite(points)):
    raise ValueError(f"MPNet {what} `points` must be finite.")
  path = os.fspath(path)
  parent = os.path.dirname(path)
  if parent:
    os.makedirs(parent, exist_ok=True)
  tmp = f"{path}.tmp{os.getpid()}"
  np.ascontiguousarray(points, dtype="<f8").tofile(tmp)
  os.replace(tmp, path)


def write_mpnet_path(path: str | os.PathLike, points: np.ndarray) -> None:
  """Writes `[W, D]` waypoints as MPNet's raw float64 path file (atomically)."""
  _write_raw(path, points, "path")


def write_mpnet_cloud(path: str | os.PathLike, points: np.ndarray) -> None:
  """Writes an `[N, D]` cloud as MPNet's raw float64 `obc{i}.dat` (atomically)."""
  _write_raw(path, points, "cloud")


def cloud_file(directory: str | os.PathLike, env_id: int) -> str:
  """`directory/obs_cloud/obc{env_id}.dat`."""
  return os.path.join(os.fspath(directory), "obs_cloud", f"obc{env_id}.dat")


def path_file(directory: str | os.PathLike, env_id: int, path_id: int) -> str:
  """`directory/e{env_id}/path{path_id}.dat`."""
  return os.path.join(os.fspath(directory), f"e{env_id}", f"path{path_id}.dat")


def write_mpnet_folder(directory: str | os.PathLike, dataset: datasets.Dataset) -> None:
  """Writes a `Dataset` in MPNet's folder layout.

  Each environment row `r` with id `env_ids[r]` gets `obs_cloud/obc{id}.dat` and
  its paths `e{id}/path{j}.dat` for `j` in the order of the dataset's path axis
  (train, then val, then test; see `Dataset`). Paths with zero waypoints are
  not written.

  Args:
    directory: Output folder (created).
    dataset: The dataset.
  """
  for row, env_id in enumerate(dataset.env_ids):
    write_mpnet_cloud(cloud_file(directory, int(env_id)), dataset.clouds[row])
    for j in range(int(dataset.split_counts[row].sum())):
      length = int(dataset.path_lengths[row, j])
      if length:
        write_mpnet_path(path_file(directory, int(env_id), j), dataset.paths[row, j, :length])


def read_mpnet_folder(
  directory: str | os.PathLike,
  dim: int,
  *,
  seen_envs: Sequence[int] = range(100),
  unseen_envs: Sequence[int] = range(100, 110),
  num_train_paths: int = 4000,
  num_val_paths: int = 100,
  num_test_paths: int = 500,
  num_unseen_val_paths: int = 100,
  num_unseen_test_paths: int = 500,
  max_waypoints: int | None = None,
  allow_missing: bool = False,
  bounds: np.ndarray | None = None,
) -> datasets.Dataset:
  """Reads an MPNet data folder into a `Dataset`.

  For seen environment `i`, files `e{i}/path{j}.dat` with `j` in
  `[0, num_train)` are training paths, the next `num_val` validation and the
  next `num_test` test paths. For unseen environments, the first
  `num_unseen_val` files are validation and the next `num_unseen_test` test
  paths. MPNet's own folders number their paths this way.

  Args:
    directory: Folder with `obs_cloud/` and `e{i}/`.
    dim: Workspace dimension (2 or 3 for MPNet).
    seen_envs: Ids of the seen environments.
    unseen_envs: Ids of the unseen environments.
    num_train_paths: Training paths per seen environment.
    num_val_paths: Validation paths per seen environment.
    num_test_paths: Test paths per seen environment.
    num_unseen_val_paths: Validation paths per unseen environment.
    num_unseen_test_paths: Test paths per unseen environment.
    max_waypoints: Pad width W; by default the longest path read. A longer
      path raises.
    allow_missing: If True, a missing path file becomes a path with 0
      waypoints (MPNet's loader does the same); if False, it raises.
    bounds: `[D, 2]` workspace bounds to record; [-20, 20]^D by default.

  Returns:
    A `Dataset` with `box_centers` and `box_sizes` None, `config` recording the
    source folder and counts, and `seed` None.

  Raises:
    ValueError: naming the file, for a missing (unless allowed), truncated or
      wrong-sized file, clouds of different sizes, or a path longer than
      `max_waypoints`.
  """
  seen_envs = [int(i) for i in seen_envs]
  unseen_envs = [int(i) for i in unseen_envs]
  if set(seen_envs) & set(unseen_envs):
    raise ValueError(
      f"`seen_envs` and `unseen_envs` overlap: {sorted(set(seen_envs) & set(unseen_envs))}."
    )
  env_ids = seen_envs + unseen_envs
  if not env_ids:
    raise ValueError("`seen_envs` and `unseen_envs` are both empty; expected some environments.")
  counts = [(num_train_paths, num_val_paths, num_test_paths)] * len(seen_envs)
  counts += [(0, num_unseen_val_paths, num_unseen_test_paths)] * len(unseen_envs)
  counts = np.asarray(counts, np.int32)

  clouds = []
  for env_id in env_ids:
    cloud = read_mpnet_cloud(cloud_file(directory, env_id), dim)
    if clouds and cloud.shape != clouds[0].shape:
      raise ValueError(
        f"MPNet cloud file {cloud_file(directory, env_id)!r} holds {cloud.shape[0]} points, "
        f"but {cloud_file(directory, env_ids[0])!r} holds {clouds[0].shape[0]}; all clouds "
        "must have the same size."
      )
    clouds.append(cloud)

  raw_paths: list[list[np.ndarray | None]] = []
  for env_id, count in zip(env_ids, counts, strict=True):
    env_paths = []
    for j in range(int(count.sum())):
      name = path_file(directory, env_id, j)
      if allow_missing and not os.path.exists(name):
        env_paths.append(None)
        continue
      env_paths.append(read_mpnet_path(name, dim))
    raw_paths.append(env_paths)

  longest = max((len(p) for env in raw_paths for p in env if p is not None), default=1)
  width = longest if max_waypoints is None else int(max_waypoints)
  if longest > width:
    raise ValueError(
      f"A path in {os.fspath(directory)!r} has {longest} waypoints, more than "
      f"max_waypoints={width}."
    )
  num_paths = int(counts.sum(axis=1).max())
  paths = np.zeros((len(env_ids), num_paths, width, dim), np.float32)
  lengths = np.zeros((len(env_ids), num_paths), np.int32)
  for row, env_paths in enumerate(raw_paths):
    for j, path in enumerate(env_paths):
      if path is not None:
        paths[row, j] = datasets.pad_path(path, width)
        lengths[row, j] = len(path)

  config = {
    "source": "mpnet_folder",
    "directory": os.path.abspath(os.fspath(directory)),
    "dim": dim,
    "num_train_paths": num_train_paths,
    "num_val_paths": num_val_paths,
    "num_test_paths": num_test_paths,
    "num_unseen_val_paths": num_unseen_val_paths,
    "num_unseen_test_paths": num_unseen_test_paths,
  }
  if bounds is None:
    bounds = np.tile(np.array([[-20.0, 20.0]]), (dim, 1))
  return datasets.Dataset(
    config=config,
    seed=None,
    bounds=np.asarray(bounds, np.float64),
    env_ids=np.asarray(env_ids, np.int64),
    seen_envs=np.asarray(seen_envs, np.int64),
    unseen_envs=np.asarray(unseen_envs, np.int64),
    clouds=np.stack(clouds),
    box_centers=None,
    box_sizes=None,
    paths=paths,
    path_lengths=lengths,
    split_counts=counts,
    enet_clouds=None,
  )
