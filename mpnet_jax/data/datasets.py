"""The on-disk dataset format: its types (`Dataset`, `Split`), and loading and saving them.

Generation (environments, experts, the process pool) is in `generation`.

**On disk** (`directory/`):

- `dataset.json`: format version, the generation config (`config`, with the
  seed), its fingerprint, the bounds, `seen_envs`, `unseen_envs`,
  `split_counts` per kind of environment and the ENet cloud set's size.
- `envs/env_{id:06d}.npz`, one per environment, written atomically:
  `cloud [M, D]` float32, `box_centers [K, D]` and `box_sizes [K, D]`
  (absent for MPNet-format data), `paths [P, W, D]` float32 padded by
  repeating the goal, `path_lengths [P]` int32 waypoint counts,
  `split_counts [3]` int32 (train, val, test) and the config `fingerprint`.
- `enet/clouds_{chunk:05d}.npy` `[<=chunk_size, M, D]` float32 and
  `enet/env_ids.npy`: ENet's separate cloud set, one cloud per environment id.

**Ranges.** Every array is checked on load against what the dataset
declares (`declared_ranges`): waypoints lie in the workspace `bounds` (point
worlds) or the robot's joint limits (the Panda's, from the URDF of
`config.data.mbm_dir`) up to `RANGE_TOLERANCE`, boxes have positive sizes and
lie in the workspace, clouds lie in the workspace plus `CLOUD_MARGIN`, and each
path's padding repeats its goal.

**Path layout.** Along an environment's path axis P, the first
`split_counts[0]` paths are training paths, the next `split_counts[1]`
validation and the next `split_counts[2]` test paths; the rest (when seen and
unseen environments have different totals) is padding with length 0. Seen
environments have `(num_train, num_val, num_test)` paths, unseen ones
`(0, num_unseen_val, num_unseen_test)`.

**Environment ids** follow MPNet: seen environments are ids
`0 .. num_seen_envs - 1` and unseen ones the next `num_unseen_envs` ids. ENet's
clouds come from the first `num_enet_clouds` ids that are not unseen (so they
include the seen environments, with the same clouds, as MPNet's ENet set did).

"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import os
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

FORMAT = "mpnet_jax.dataset"
VERSION = 1
SPLITS = ("train", "val", "test")
ENV_GROUPS = ("seen", "unseen", "held_out", "all")
ENET_CHUNK = 1000


def pad_path(path: np.ndarray, width: int) -> np.ndarray:
  """Pads `[W, D]` waypoints to `[width, D]` by repeating the last one."""
  path = np.asarray(path)
  if len(path) > width:
    raise ValueError(f"Path has {len(path)} waypoints, more than the pad width {width}.")
  if len(path) == 0:
    raise ValueError("Cannot pad an empty path.")
  return np.concatenate([path, np.repeat(path[-1:], width - len(path), axis=0)])


class Split(NamedTuple):
  """The paths of one split over a group of environments.

  Path `p` of split environment `e` is dataset path
  `path_start[e] + p` of dataset row `rows[e]`, for `p < path_count[e]`.
  The convenience arrays are gathered accordingly; when the environments'
  counts differ, entries with `p >= path_count[e]` have `path_lengths` 0.
  """

  name: str  # 'train', 'val' or 'test'.
  envs: str  # 'seen', 'unseen', 'held_out' or 'all'.
  rows: np.ndarray  # [E_s] rows into the dataset's environment axis.
  env_ids: np.ndarray  # [E_s] environment ids.
  path_start: np.ndarray  # [E_s] first path index on the dataset's path axis.
  path_count: np.ndarray  # [E_s] number of paths of this split.
  clouds: np.ndarray  # [E_s, M, D]
  box_centers: np.ndarray | None  # [E_s, K, D]
  box_sizes: np.ndarray | None  # [E_s, K, D]
  paths: np.ndarray  # [E_s, P_s, W, D] with P_s = max(path_count).
  path_lengths: np.ndarray  # [E_s, P_s] waypoint counts.

  @property
  def mask(self) -> np.ndarray:
    """`[E_s, P_s]` bool, True for real paths of the split."""
    return np.arange(self.paths.shape[1])[None, :] < self.path_count[:, None]

  @property
  def path_ids(self) -> np.ndarray:
    """`[E_s, P_s]` indices into the dataset's path axis (valid where `mask`)."""
    return self.path_start[:, None] + np.arange(self.paths.shape[1])[None, :]


@dataclasses.dataclass(frozen=True, eq=False)
class Dataset:
  """Clouds, boxes and padded expert paths of E environments.

  Attributes:
    config: The generation config (a JSON-able dict, with `seed`, `env`,
      `dim` and `data`), or a description of the MPNet source folder.
    seed: The generation seed (None for MPNet-format data).
    bounds: `[W, 2]` workspace bounds.
    env_ids: `[E]` environment id of each row: seen ones first, then unseen.
    seen_envs: `[E_seen]` ids of the seen environments.
    unseen_envs: `[E_unseen]` ids of the unseen environments (never trained on),
      those of held-out families (`held_out_envs`) included.
    clouds: `[E, M, W]` float32 obstacle clouds in the workspace.
    box_centers: `[E, K, W]` box centres, or None for MPNet-format data.
    box_sizes: `[E, K, W]` box sizes, or None for MPNet-format data.
    paths: `[E, P, T, n]` float32 paths of configurations (n = DOF; a point
      robot's configuration is a workspace point, n = W), padded by repeating
      the goal.
    path_lengths: `[E, P]` int32 waypoint counts (0 for padding).
    split_counts: `[E, 3]` int32 (train, val, test) path counts per row, laid
      out in this order along P (see the module docstring).
    enet_clouds: `[N, M, D]` float32 ENet cloud set, or None.
    enet_env_ids: `[N]` environment ids of `enet_clouds`, or None.
    worlds: per row, the environment's `mpnet_jax.worlds.World` (with its
      cloud), for robot datasets whose obstacles are general primitives (the
      Panda's); None for box datasets.
  """

  config: dict[str, Any]
  seed: int | None
  bounds: np.ndarray
  env_ids: np.ndarray
  seen_envs: np.ndarray
  unseen_envs: np.ndarray
  clouds: np.ndarray
  box_centers: np.ndarray | None
  box_sizes: np.ndarray | None
  paths: np.ndarray
  path_lengths: np.ndarray
  split_counts: np.ndarray
  enet_clouds: np.ndarray | None = None
  enet_env_ids: np.ndarray | None = None
  worlds: tuple | None = None

  @property
  def dof(self) -> int:
    """Configuration dimension n of the paths."""
    return self.paths.shape[-1]

  @property
  def workspace_dim(self) -> int:
    """Workspace dimension W of the clouds and boxes."""
    return self.clouds.shape[-1]

  @property
  def dim(self) -> int:
    """The paths' dimension, `dof` (kept for the point worlds, where it is also W)."""
    return self.dof

  @property
  def max_waypoints(self) -> int:
    """Pad width W of the paths."""
    return self.paths.shape[2]

  @property
  def held_out_envs(self) -> np.ndarray:
    """`[E_held]` ids of the unseen environments of held-out families, a part of `unseen_envs`.

    Only a Panda dataset generated with `config.data.held_out_families` has
    them (`mbm_scenes.env_family`); empty otherwise.
    """
    data = self.config.get("data") if isinstance(self.config, Mapping) else None
    if not isinstance(data, Mapping) or not data.get("held_out_families"):
      return self.unseen_envs[:0]
    from mpnet_jax.data import mbm_scenes

    return mbm_scenes.held_out_envs(self.config, self.unseen_envs)

  def row(self, env_id: int) -> int:
    """Row of environment `env_id` on the environment axis."""
    hits = np.flatnonzero(self.env_ids == env_id)
    if not hits.size:
      raise ValueError(
        f"Environment id {env_id} is not in the dataset; it holds ids {self.env_ids.tolist()}."
      )
    return int(hits[0])

  def split(self, name: str, envs: str = "seen") -> Split:
    """The paths of split `name` over a group of environments.

    Args:
      name: `'train'`, `'val'` or `'test'`.
      envs: `'seen'` (default), `'unseen'`, `'held_out'` or `'all'`.
        `'unseen'` are the unseen environments of the training families (every
        unseen one unless families are held out, `held_out_envs`), `'held_out'`
        those of the held-out families. Environments without paths in this
        split (unseen ones for `'train'`) are left out.

    Returns:
      A `Split`.

    Raises:
      ValueError: for an unknown name or group, or when no environment of the
        group has paths in the split (e.g. `split('train', 'unseen')`).
    """
    if name not in SPLITS:
      raise ValueError(f"Unknown split {name!r}; expected one of {SPLITS}.")
    if envs not in ENV_GROUPS:
      raise ValueError(f"Unknown environment group {envs!r}; expected one of {ENV_GROUPS}.")
    k = SPLITS.index(name)
    held = self.held_out_envs
    group = {
      "seen": self.seen_envs,
      "unseen": np.setdiff1d(self.unseen_envs, held),
      "held_out": held,
      "all": self.env_ids,
    }[envs]
    in_group = np.isin(self.env_ids, group)
    rows = np.flatnonzero(in_group & (self.split_counts[:, k] > 0))
    if not rows.size:
      raise ValueError(f"The {envs} environments have no {name} paths in this dataset.")
    start = self.split_counts[rows, :k].sum(axis=1).astype(np.int64)
    count = self.split_counts[rows, k].astype(np.int64)
    width = int(count.max())
    ids = start[:, None] + np.arange(width)[None, :]
    valid = np.arange(width)[None, :] < count[:, None]
    ids_safe = np.where(valid, ids, start[:, None])
    paths = self.paths[rows[:, None], ids_safe]
    lengths = np.where(valid, self.path_lengths[rows[:, None], ids_safe], 0).astype(np.int32)
    return Split(
      name=name,
      envs=envs,
      rows=rows,
      env_ids=self.env_ids[rows],
      path_start=start,
      path_count=count,
      clouds=self.clouds[rows],
      box_centers=None if self.box_centers is None else self.box_centers[rows],
      box_sizes=None if self.box_sizes is None else self.box_sizes[rows],
      paths=paths,
      path_lengths=lengths,
    )


def _fingerprint(spec: Mapping[str, Any]) -> str:
  return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]


def env_file(directory: str | os.PathLike, env_id: int) -> str:
  """`directory/envs/env_{env_id:06d}.npz`."""
  return os.path.join(os.fspath(directory), "envs", f"env_{int(env_id):06d}.npz")


def _atomic_write(path: str, write) -> None:
  """Calls `write(file)` on a temporary file, then renames it to `path`."""
  os.makedirs(os.path.dirname(path), exist_ok=True)
  tmp = f"{path}.tmp{os.getpid()}"
  with open(tmp, "wb") as f:
    write(f)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)


def _write_json(path: str, value: Any) -> None:
  _atomic_write(path, lambda f: f.write(json.dumps(value, indent=2, sort_keys=True).encode()))


def _write_env(path: str, arrays: Mapping[str, np.ndarray]) -> None:
  _atomic_write(path, lambda f: np.savez(f, **arrays))


def _env_done(path: str, fingerprint: str, env_id: int | None = None) -> bool:
  """True when `path` is a readable, valid env file made with `fingerprint`.

  Every array is read and checked (`check_env_arrays`, against the ranges
  that the folder's `dataset.json` declares), not only the fingerprint, so a
  file with a damaged member or value is regenerated.
  """
  if not os.path.exists(path):
    return False
  try:
    with np.load(path) as z:
      record = {k: z[k] for k in z.files}
    if str(record["fingerprint"]) != fingerprint:
      return False
    check_env_arrays(
      record,
      path=path,
      env_id=env_id,
      has_boxes="box_centers" in record,
      ranges=_folder_ranges(os.path.dirname(os.path.dirname(path))),
    )
    if "world_bounds" in record:
      from mpnet_jax.data import mbm_scenes

      mbm_scenes.world_from_arrays(record, record["cloud"])
  except Exception:  # A damaged file is regenerated.
    return False
  return True


# How far values may lie outside the ranges a dataset declares, as a fraction of
# each axis' extent: waypoints and boxes (float32 rounding of values on a bound),
# and cloud points (a sensor's cloud may graze a little past the workspace).
RANGE_TOLERANCE = 1e-3
CLOUD_MARGIN = 0.05


class Ranges(NamedTuple):
  """The ranges a dataset declares for its arrays (`declared_ranges`)."""

  workspace: np.ndarray  # [W, 2] bounds of the clouds and boxes.
  configuration: np.ndarray  # [n, 2] bounds of the waypoints.
  configuration_name: str  # What `configuration` is, for the messages.


def declared_ranges(bounds, config: Mapping[str, Any]) -> Ranges:
  """The ranges of a dataset with workspace `bounds [W, 2]` and generation `config`.

  The waypoints of a point world lie in its workspace bounds; those of a
  robot dataset (`config['robot'] == 'panda'`) in the robot's joint limits,
  read from the URDF in `config['data']['mbm_dir']`.

  Raises:
    ValueError: when the bounds are not `[W, 2]` with low < high, or the
      robot's limits cannot be read.
  """
  bounds = np.asarray(bounds, np.float64)
  if bounds.ndim != 2 or bounds.shape[1] != 2 or not np.all(bounds[:, 1] > bounds[:, 0]):
    raise ValueError(
      f"The dataset's `bounds` are {bounds.tolist()}; expected [W, 2] with low < high."
    )
  if config.get("robot") != "panda":
    return Ranges(bounds, bounds, "the workspace bounds")
  from mpnet_jax.data import mbm_scenes

  try:
    robot = mbm_scenes.spec_robot(config)
  except (OSError, ValueError, KeyError) as e:
    raise ValueError(
      f"The Panda's joint limits, which bound the dataset's waypoints, cannot be read from "
      f"`config.data.mbm_dir` {config.get('data', {}).get('mbm_dir')!r} ({e})."
    ) from e
  limits = np.stack([np.asarray(robot.lower), np.asarray(robot.upper)], axis=1).astype(np.float64)
  return Ranges(bounds, limits, "the Panda's joint limits")


def _folder_ranges(directory: str) -> Ranges:
  """The `declared_ranges` of the `dataset.json` of the dataset folder `directory`."""
  meta = read_meta(os.path.join(directory, "dataset.json"))
  return declared_ranges(meta["bounds"], meta.get("config") or {})


_ENV_FIELDS = ("cloud", "paths", "path_lengths", "split_counts")
_BOX_FIELDS = ("box_centers", "box_sizes")


def _non_finite(value: np.ndarray) -> tuple[int, tuple[int, ...]] | None:
  """`(count, index of the first)` of the NaN/inf entries of `value`, or None."""
  bad = ~np.isfinite(value)
  if not bad.any():
    return None
  return int(bad.sum()), tuple(int(i) for i in np.argwhere(bad)[0])


def _outside(
  value: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[int, tuple[int, ...]] | None:
  """`(count, index of the first)` of the entries of `value` outside `[lo, hi]`, or None.

  `lo` and `hi` broadcast against `value` (per coordinate, on its last axis).
  """
  bad = (value < lo) | (value > hi)
  if not bad.any():
    return None
  return int(bad.sum()), tuple(int(i) for i in np.argwhere(bad)[0])


def _slack(bounds: np.ndarray, fraction: float) -> tuple[np.ndarray, np.ndarray]:
  """`bounds [n, 2]` widened on each axis by `fraction` of its extent: `(lo [n], hi [n])`."""
  pad = fraction * (bounds[:, 1] - bounds[:, 0])
  return bounds[:, 0] - pad, bounds[:, 1] + pad


def _fmt(values) -> str:
  return "[" + ", ".join(f"{v:.6g}" for v in np.ravel(values)) + "]"


def _bounds_text(bounds: np.ndarray) -> str:
  return "[" + ", ".join(f"[{lo:.6g}, {hi:.6g}]" for lo, hi in bounds) + "]"


def _check_ranges(
  record: Mapping[str, np.ndarray], ranges: Ranges, where: str, hint: str, *, has_boxes: bool
) -> None:
  """The range checks of `check_env_arrays` (shapes, finiteness and counts already checked)."""
  workspace, config = np.asarray(ranges.workspace), np.asarray(ranges.configuration)
  cloud, paths = np.asarray(record["cloud"]), np.asarray(record["paths"])
  for key, value, rows, name in (
    ("cloud", cloud, workspace, "the workspace"),
    ("paths", paths, config, ranges.configuration_name),
  ):
    if value.shape[-1] != len(rows):
      raise ValueError(
        f"{where}: `{key}` has shape {value.shape}, with {value.shape[-1]} coordinates; "
        f"expected {len(rows)} like {name} {_bounds_text(rows)}{hint}"
      )
  # Waypoints: within the bounds or joint limits, up to float32 rounding.
  lo, hi = _slack(config, RANGE_TOLERANCE)
  found = _outside(paths, lo, hi)
  if found:
    count, (j, t, a) = found
    raise ValueError(
      f"{where}: `paths` has {count} waypoint coordinate(s) outside {ranges.configuration_name} "
      f"{_bounds_text(config)} (tolerance {RANGE_TOLERANCE:g} of each range), the first "
      f"{paths[j, t, a]:.6g} at index {(j, t, a)} (path {j}, waypoint {t}, coordinate {a}){hint}"
    )
  # Clouds: within the workspace plus a margin.
  lo, hi = _slack(workspace, CLOUD_MARGIN)
  found = _outside(cloud, lo, hi)
  if found:
    count, (m, a) = found
    raise ValueError(
      f"{where}: `cloud` has {count} coordinate(s) outside the workspace "
      f"{_bounds_text(workspace)} plus a margin of {CLOUD_MARGIN:g} of each range, the first "
      f"{cloud[m, a]:.6g} at index {(m, a)} (point {m}, coordinate {a}){hint}"
    )
  # The padding after a path's last waypoint repeats it, so the path's start is
  # `paths[j, 0]` and its goal both its last waypoint and the padded end.
  lengths = np.asarray(record["path_lengths"]).astype(np.int64)
  if len(paths):
    goals = paths[np.arange(len(paths)), lengths - 1]  # [P, n]
    padding = np.arange(paths.shape[1])[None, :] >= lengths[:, None]  # [P, W]
    bad = padding & np.any(paths != goals[:, None], axis=-1)
    if bad.any():
      j, t = (int(i) for i in np.argwhere(bad)[0])
      raise ValueError(
        f"{where}: `paths` path {j} has {int(bad[j].sum())} padding waypoint(s) after its "
        f"last waypoint {int(lengths[j]) - 1} (`path_lengths`) that are not its goal "
        f"{_fmt(goals[j])}, the first {_fmt(paths[j, t])} at waypoint {t}; the padding must "
        f"repeat the goal, so that the path's start and goal are its first and last "
        f"waypoints{hint}"
      )
  if not has_boxes:
    return
  centers, sizes = np.asarray(record["box_centers"]), np.asarray(record["box_sizes"])
  if centers.shape != sizes.shape or centers.shape[-1] != len(workspace):
    raise ValueError(
      f"{where}: `box_centers` {centers.shape} and `box_sizes` {sizes.shape} must both be "
      f"[K, {len(workspace)}] like the workspace {_bounds_text(workspace)}{hint}"
    )
  lo, hi = _slack(workspace, RANGE_TOLERANCE)
  found = _outside(np.stack([centers - sizes / 2, centers + sizes / 2], axis=1), lo, hi)
  if found:
    count, (k, side, a) = found
    span = [centers[k, a] - sizes[k, a] / 2, centers[k, a] + sizes[k, a] / 2]
    raise ValueError(
      f"{where}: `box_centers` box {k} (centre {_fmt(centers[k])}, `box_sizes` "
      f"{_fmt(sizes[k])}) spans {_fmt(span)} on axis {a}, outside the workspace "
      f"{_bounds_text(workspace)} (tolerance {RANGE_TOLERANCE:g} of each range){hint}"
    )


def check_env_arrays(
  record: Mapping[str, np.ndarray],
  *,
  path: str,
  env_id: int | None = None,
  has_boxes: bool = True,
  ranges: Ranges | None = None,
) -> None:
  """Validates the arrays of one environment file; the host-boundary check of `load_dataset`.

  Args:
    record: The file's arrays (`cloud [M, W]`, `paths [P, T, n]`,
      `path_lengths [P]`, `split_counts [3]`, and with `has_boxes` also
      `box_centers [K, W]`, `box_sizes [K, W]`).
    path: The file, for the messages.
    env_id: Its environment id, for the messages.
    has_boxes: Whether the box arrays are required.
    ranges: What the dataset declares (`declared_ranges`); None skips the
      range checks.

  Raises:
    ValueError: naming the file, the environment and the field, when a field
      is missing or has the wrong rank, a cloud, box or waypoint value is NaN
      or inf, a waypoint count is below 2 or above the waypoint axis T, or
      the split counts do not add up to P, or a box size is not positive;
      and, with `ranges`, when a waypoint lies outside the workspace bounds
      (point worlds) or the robot's joint limits by more than
      `RANGE_TOLERANCE` of the range, a cloud point outside the workspace by
      more than `CLOUD_MARGIN`, a box reaches outside the workspace, the
      coordinate counts differ from the ranges', or a path's padding does
      not repeat its goal (its last waypoint).
  """
  where = f"{path!r}" + ("" if env_id is None else f" (environment {env_id})")
  hint = "; regenerate it (--mode=generate repairs damaged files)."
  fields = _ENV_FIELDS + (_BOX_FIELDS if has_boxes else ())
  missing = [k for k in fields if k not in record]
  if missing:
    raise ValueError(f"{where} has no {', '.join(map(repr, missing))}{hint}")
  ranks = {"cloud": 2, "paths": 3, "path_lengths": 1, "split_counts": 1}
  ranks.update(dict.fromkeys(_BOX_FIELDS if has_boxes else (), 2))
  for key, rank in ranks.items():
    if np.ndim(record[key]) != rank:
      raise ValueError(
        f"{where}: `{key}` has shape {np.shape(record[key])}; expected rank {rank}{hint}"
      )
  for key in ("cloud", "paths") + (_BOX_FIELDS if has_boxes else ()):
    value = np.asarray(record[key])
    if not np.issubdtype(value.dtype, np.number):
      raise ValueError(f"{where}: `{key}` has dtype {value.dtype}; expected a float array{hint}")
    found = _non_finite(value)
    if found:
      count, first = found
      raise ValueError(
        f"{where}: `{key}` has {count} non-finite value(s) (NaN or inf), the "
        f"first at index {first}: {value[first]}{hint}"
      )
  if has_boxes:
    sizes = np.asarray(record["box_sizes"])
    bad = np.argwhere(sizes <= 0)
    if bad.size:
      k, a = (int(i) for i in bad[0])
      raise ValueError(
        f"{where}: `box_sizes` has {len(bad)} size(s) <= 0, the first {sizes[k, a]:.6g} at "
        f"index {(k, a)} (box {k}, axis {a}); expected positive edge lengths{hint}"
      )
  paths, lengths = np.asarray(record["paths"]), np.asarray(record["path_lengths"])
  counts = np.asarray(record["split_counts"])
  num_paths, width = paths.shape[0], paths.shape[1]
  if lengths.shape != (num_paths,):
    raise ValueError(
      f"{where}: `path_lengths` has shape {lengths.shape}; expected ({num_paths},) like "
      f"`paths` {paths.shape}{hint}"
    )
  if counts.shape != (3,) or (counts < 0).any() or int(counts.sum()) != num_paths:
    raise ValueError(
      f"{where}: `split_counts` is {counts.tolist()}; expected 3 non-negative (train, val, "
      f"test) counts adding up to the {num_paths} paths{hint}"
    )
  bad = np.flatnonzero((lengths < 2) | (lengths > width))
  if bad.size:
    j = int(bad[0])
    raise ValueError(
      f"{where}: `path_lengths` has {bad.size} waypoint count(s) outside [2, {width}] (the "
      f"waypoint axis W of `paths` {paths.shape}), the first {int(lengths[j])} for path {j}"
      f"{hint}"
    )
  if ranges is not None:
    _check_ranges(record, ranges, where, hint, has_boxes=has_boxes)


def check_encodings(encodings: np.ndarray, *, path: str, env_ids: np.ndarray, width: int) -> None:
  """Validates ENet's encodings of some environments (`dataset/encodings.npz`'s rows).

  Args:
    encodings: `[E, width]` the encodings of `env_ids`, row by row.
    path: The file, for the messages.
    env_ids: `[E]` their environment ids, for the messages.
    width: The declared width (the config's `enet.latent`).

  Raises:
    ValueError: naming the file, the environments and the field, when the
      encodings are not `[E, width]` or not finite.
  """
  encodings, env_ids = np.asarray(encodings), np.asarray(env_ids).reshape(-1)
  hint = "; rerun --mode=pretrain_enet."
  ids = env_ids.tolist()
  if encodings.ndim != 2 or len(encodings) != len(env_ids):
    raise ValueError(
      f"{path!r}: `encodings` of environments {ids} have shape {encodings.shape}; expected "
      f"[{len(env_ids)}, {width}]{hint}"
    )
  if encodings.shape[1] != width:
    raise ValueError(
      f"{path!r}: `encodings` of environments {ids} have width {encodings.shape[1]}; expected "
      f"the declared width {width} (config.enet.latent){hint}"
    )
  bad = ~np.isfinite(encodings).all(axis=1)
  if bad.any():
    raise ValueError(
      f"{path!r}: `encodings` of environment(s) {env_ids[bad].tolist()} are not finite (NaN "
      f"or inf){hint}"
    )


def _enet_dir(directory: str) -> str:
  return os.path.join(directory, "enet")


def _load_npz(path: str) -> dict[str, np.ndarray]:
  try:
    with np.load(path) as z:
      return {k: z[k] for k in z.files}
  except Exception as e:
    raise ValueError(f"Dataset file {path!r} cannot be read ({e}); regenerate it.") from e


def read_meta(meta_path: str) -> dict[str, Any]:
  """The JSON object of a `dataset.json`, or a ValueError naming the file when it is damaged."""
  try:
    with open(meta_path) as f:
      meta = json.load(f)
  except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
    raise ValueError(
      f"{meta_path!r} cannot be read ({e}); it is damaged (e.g. truncated). Rerun "
      "generation (--mode=generate rewrites it)."
    ) from e
  if not isinstance(meta, dict):
    raise ValueError(f"{meta_path!r} holds a {type(meta).__name__}; expected a JSON object.")
  return meta


def _load_enet_chunk(path: str, workspace: np.ndarray | None = None) -> np.ndarray:
  """One ENet cloud chunk `[N, M, W]`, checked readable, finite and within the workspace.

  The clouds must lie within `workspace [W, 2]` (default: the bounds of the
  dataset folder's `dataset.json`) plus `CLOUD_MARGIN`.
  """
  try:
    chunk = np.load(path)
  except Exception as e:
    raise ValueError(f"ENet cloud chunk {path!r} cannot be read ({e}); regenerate it.") from e
  if chunk.ndim != 3 or not np.issubdtype(chunk.dtype, np.floating):
    raise ValueError(
      f"ENet cloud chunk {path!r} has shape {chunk.shape} and dtype {chunk.dtype}; expected "
      "[N, M, D] floats; regenerate it."
    )
  found = _non_finite(chunk)
  if found:
    count, first = found
    raise ValueError(
      f"ENet cloud chunk {path!r} has {count} non-finite value(s) (NaN or inf), the "
      f"first at index {first} (cloud {first[0]} of the chunk); regenerate it."
    )
  if workspace is None:
    workspace = _folder_ranges(os.path.dirname(os.path.dirname(path))).workspace
  workspace = np.asarray(workspace, np.float64)
  if chunk.shape[-1] != len(workspace):
    raise ValueError(
      f"ENet cloud chunk {path!r} has shape {chunk.shape}, with {chunk.shape[-1]} coordinates; "
      f"expected {len(workspace)} like the workspace {_bounds_text(workspace)}; regenerate it."
    )
  found = _outside(chunk, *_slack(workspace, CLOUD_MARGIN))
  if found:
    count, (c, m, a) = found
    raise ValueError(
      f"ENet cloud chunk {path!r}: `clouds` has {count} coordinate(s) outside the workspace "
      f"{_bounds_text(workspace)} plus a margin of {CLOUD_MARGIN:g} of each range, the first "
      f"{chunk[c, m, a]:.6g} at index {(c, m, a)} (cloud {c} of the chunk, point {m}, "
      f"coordinate {a}); regenerate it."
    )
  return chunk


def load_dataset(directory: str | os.PathLike, *, load_enet: bool = True) -> Dataset:
  """Loads a dataset written by `generate_dataset` or `save_dataset`.

  Args:
    directory: The dataset folder (with `dataset.json`).
    load_enet: Whether to load ENet's cloud set (it can be large).

  Returns:
    A `Dataset` whose rows are the seen environments, then the unseen ones.

  Raises:
    ValueError: naming the file, if `dataset.json` or an environment file is
      missing, unreadable, or disagrees with the others in shape; and naming
      the file, environment and field, if a cloud, box or waypoint value is
      NaN or inf, a waypoint count is below 2 or above the waypoint axis, or
      a value lies outside the ranges the dataset declares
      (`declared_ranges`: waypoints in the workspace bounds or the robot's
      joint limits, boxes of positive sizes inside the workspace, clouds in
      the workspace plus a margin, paths padded with their goal;
      `check_env_arrays`), or an ENet cloud chunk is damaged or outside the
      workspace.
  """
  directory = os.fspath(directory)
  meta_path = os.path.join(directory, "dataset.json")
  if not os.path.exists(meta_path):
    raise ValueError(f"{meta_path!r} does not exist; expected a dataset made by generate_dataset.")
  meta = read_meta(meta_path)
  if meta.get("format") != FORMAT or meta.get("version") != VERSION:
    raise ValueError(
      f"{meta_path!r} has format {meta.get('format')!r} version "
      f"{meta.get('version')!r}; expected {FORMAT!r} version {VERSION}."
    )
  seen, unseen = list(meta["seen_envs"]), list(meta["unseen_envs"])
  ids = seen + unseen
  missing = [i for i in ids if not os.path.exists(env_file(directory, i))]
  if missing:
    raise ValueError(
      f"Dataset {directory!r} is incomplete: {len(missing)} environment files are missing "
      f"(first {env_file(directory, missing[0])!r}); rerun generation to finish it."
    )
  try:
    ranges = declared_ranges(meta["bounds"], meta.get("config") or {})
  except ValueError as e:
    raise ValueError(f"{meta_path!r}: {e}") from e
  records = [_load_npz(env_file(directory, i)) for i in ids]
  for i, r in zip(ids, records, strict=True):
    if meta.get("fingerprint") and str(r.get("fingerprint")) != meta["fingerprint"]:
      raise ValueError(
        f"{env_file(directory, i)!r} was made with another config than "
        f"{meta_path!r}; regenerate it."
      )
    check_env_arrays(
      r, path=env_file(directory, i), env_id=i, has_boxes=meta["has_boxes"], ranges=ranges
    )
  first = records[0]
  for i, r in zip(ids, records, strict=True):
    for key in ("cloud",) + (("box_centers",) if meta["has_boxes"] else ()):
      if r[key].shape != first[key].shape:
        raise ValueError(
          f"{env_file(directory, i)!r} has {key} of shape {r[key].shape}; "
          f"expected {first[key].shape} like {env_file(directory, ids[0])!r}."
        )
    if r["paths"].shape[1:] != first["paths"].shape[1:]:
      raise ValueError(
        f"{env_file(directory, i)!r} has paths of shape {r['paths'].shape}; "
        f"expected [P, {first['paths'].shape[1]}, {first['paths'].shape[2]}]."
      )
  num_paths = max(r["paths"].shape[0] for r in records)
  e, w, d = len(ids), first["paths"].shape[1], first["paths"].shape[2]
  paths = np.zeros((e, num_paths, w, d), np.float32)
  lengths = np.zeros((e, num_paths), np.int32)
  for row, r in enumerate(records):
    paths[row, : len(r["paths"])] = r["paths"]
    lengths[row, : len(r["paths"])] = r["path_lengths"]
  enet, enet_ids = None, None
  enet_dir = _enet_dir(directory)
  if load_enet and meta.get("num_enet_clouds", 0) > 0:
    chunk_paths = sorted(glob.glob(os.path.join(enet_dir, "clouds_*.npy")))
    expected = -(-meta["num_enet_clouds"] // meta.get("enet_chunk_size", ENET_CHUNK))
    if len(chunk_paths) != expected:
      raise ValueError(
        f"{enet_dir!r} holds {len(chunk_paths)} cloud chunks; expected "
        f"{expected}. Rerun generation to finish it."
      )
    enet = np.concatenate([_load_enet_chunk(p, ranges.workspace) for p in chunk_paths])
    try:
      enet_ids = np.load(os.path.join(enet_dir, "env_ids.npy"))
    except Exception as e:
      raise ValueError(
        f"{os.path.join(enet_dir, 'env_ids.npy')!r} cannot be read ({e}); regenerate it."
      ) from e
    if len(enet) != meta["num_enet_clouds"] or len(enet_ids) != len(enet):
      raise ValueError(
        f"{enet_dir!r} holds {len(enet)} clouds and {len(enet_ids)} ids; "
        f"expected {meta['num_enet_clouds']}."
      )
  boxes = meta["has_boxes"]
  robot_worlds = None
  if meta.get("has_worlds"):
    from mpnet_jax.data import mbm_scenes

    robot_worlds = []
    for i, r in zip(ids, records, strict=True):
      try:
        robot_worlds.append(mbm_scenes.world_from_arrays(r, r["cloud"]))
      except (ValueError, KeyError) as e:
        raise ValueError(
          f"{env_file(directory, i)!r} (environment {i}): its world is damaged ({e}); "
          "regenerate it (--mode=generate repairs damaged files)."
        ) from e
    robot_worlds = tuple(robot_worlds)
  return Dataset(
    config=meta["config"],
    seed=meta.get("seed"),
    bounds=np.asarray(meta["bounds"], np.float64),
    env_ids=np.asarray(ids, np.int64),
    seen_envs=np.asarray(seen, np.int64),
    unseen_envs=np.asarray(unseen, np.int64),
    clouds=np.stack([r["cloud"] for r in records]).astype(np.float32),
    box_centers=np.stack([r["box_centers"] for r in records]) if boxes else None,
    box_sizes=np.stack([r["box_sizes"] for r in records]) if boxes else None,
    paths=paths,
    path_lengths=lengths,
    split_counts=np.stack([r["split_counts"] for r in records]).astype(np.int32),
    enet_clouds=enet,
    enet_env_ids=enet_ids,
    worlds=robot_worlds,
  )


def save_dataset(dataset: Dataset, directory: str | os.PathLike) -> None:
  """Writes a `Dataset` (e.g. from `read_mpnet_folder`) in this module's format.

  Env files and `dataset.json` are written atomically; `enet_clouds`, when
  present, is written as chunks.

  Args:
    dataset: The dataset. Its rows must be its seen environments, then its
      unseen ones.
    directory: Output folder.

  Raises:
    ValueError: for rows out of order, or an environment whose arrays
      `load_dataset` would refuse (`check_env_arrays`), before its file is
      written.
  """
  directory = os.fspath(directory)
  fingerprint = _fingerprint({"config": dataset.config, "seed": dataset.seed})
  order = np.concatenate([dataset.seen_envs, dataset.unseen_envs])
  if not np.array_equal(order, dataset.env_ids):
    raise ValueError(
      f"`dataset.env_ids` {dataset.env_ids.tolist()} must be the seen then the "
      f"unseen environments {order.tolist()}."
    )
  ranges = declared_ranges(dataset.bounds, dataset.config)
  for row, env_id in enumerate(dataset.env_ids):
    total = int(dataset.split_counts[row].sum())
    arrays = {
      "env_id": np.int64(env_id),
      "cloud": dataset.clouds[row],
      "paths": dataset.paths[row, :total],
      "path_lengths": dataset.path_lengths[row, :total],
      "split_counts": dataset.split_counts[row],
      "fingerprint": np.array(fingerprint),
    }
    if dataset.box_centers is not None:
      arrays["box_centers"] = dataset.box_centers[row]
      arrays["box_sizes"] = dataset.box_sizes[row]
    path = env_file(directory, int(env_id))
    # What `load_dataset` would refuse is not written.
    check_env_arrays(
      arrays, path=path, env_id=int(env_id), has_boxes="box_centers" in arrays, ranges=ranges
    )
    _write_env(path, arrays)
  num_enet = 0 if dataset.enet_clouds is None else len(dataset.enet_clouds)
  if num_enet:
    out = _enet_dir(directory)
    ids = dataset.enet_env_ids if dataset.enet_env_ids is not None else np.arange(num_enet)
    _atomic_write(os.path.join(out, "env_ids.npy"), lambda f: np.save(f, np.asarray(ids)))
    for c in range(-(-num_enet // ENET_CHUNK)):
      chunk = np.asarray(dataset.enet_clouds[c * ENET_CHUNK : (c + 1) * ENET_CHUNK], np.float32)
      _atomic_write(os.path.join(out, f"clouds_{c:05d}.npy"), lambda f, x=chunk: np.save(f, x))
  meta = {
    "format": FORMAT,
    "version": VERSION,
    "config": dataset.config,
    "seed": dataset.seed,
    "fingerprint": fingerprint,
    "dim": dataset.dim,
    "bounds": np.asarray(dataset.bounds).tolist(),
    "seen_envs": dataset.seen_envs.tolist(),
    "unseen_envs": dataset.unseen_envs.tolist(),
    "num_enet_clouds": num_enet,
    "enet_chunk_size": ENET_CHUNK,
    "has_boxes": dataset.box_centers is not None,
  }
  _write_json(os.path.join(directory, "dataset.json"), meta)
