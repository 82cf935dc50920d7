"""Datasets of environments, clouds and expert paths: format, generation, loading.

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

**Determinism.** Everything about environment `i` (its cloud, its queries, its
expert's randomness) is seeded from `SeedSequence([seed, i, stream])`, so the
output does not depend on the number of workers or on the order of work. With
`expert='rrt_star'` and a `time_limit`, paths depend on timing and are not
reproducible; the iteration budget is.
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import multiprocessing
import os
import time
from collections.abc import Mapping
from concurrent import futures
from concurrent.futures.process import BrokenProcessPool
from typing import Any, NamedTuple

import numpy as np

from mpnet_jax import seeds
from mpnet_jax.data import environments, experts

FORMAT = "mpnet_jax.dataset"
VERSION = 1
SPLITS = ("train", "val", "test")
ENV_GROUPS = ("seen", "unseen", "all")
ENET_CHUNK = 1000

_DATA_FIELDS = {
  "env_seed": int,
  "num_seen_envs": int,
  "num_unseen_envs": int,
  "num_train_paths": int,
  "num_val_paths": int,
  "num_test_paths": int,
  "num_unseen_val_paths": int,
  "num_unseen_test_paths": int,
  "num_enet_clouds": int,
  "expert": str,
  "clearance": float,
  "max_waypoints": int,
}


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
  envs: str  # 'seen', 'unseen' or 'all'.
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
    bounds: `[D, 2]` workspace bounds.
    env_ids: `[E]` environment id of each row: seen ones first, then unseen.
    seen_envs: `[E_seen]` ids of the seen environments.
    unseen_envs: `[E_unseen]` ids of the unseen environments.
    clouds: `[E, M, D]` float32 obstacle clouds.
    box_centers: `[E, K, D]` box centres, or None for MPNet-format data.
    box_sizes: `[E, K, D]` box sizes, or None for MPNet-format data.
    paths: `[E, P, W, D]` float32 paths padded by repeating the goal.
    path_lengths: `[E, P]` int32 waypoint counts (0 for padding).
    split_counts: `[E, 3]` int32 (train, val, test) path counts per row, laid
      out in this order along P (see the module docstring).
    enet_clouds: `[N, M, D]` float32 ENet cloud set, or None.
    enet_env_ids: `[N]` environment ids of `enet_clouds`, or None.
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

  @property
  def dim(self) -> int:
    """Workspace dimension D."""
    return self.paths.shape[-1]

  @property
  def max_waypoints(self) -> int:
    """Pad width W of the paths."""
    return self.paths.shape[2]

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
      envs: `'seen'` (default), `'unseen'` or `'all'`. Environments without
        paths in this split (unseen ones for `'train'`) are left out.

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
    group = {"seen": self.seen_envs, "unseen": self.unseen_envs, "all": self.env_ids}[envs]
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


def _to_dict(config) -> dict[str, Any]:
  if hasattr(config, "to_dict"):
    config = config.to_dict()
  if not isinstance(config, Mapping):
    raise ValueError(f"`config` must be a ConfigDict or a mapping, got {type(config).__name__}.")
  return json.loads(json.dumps(dict(config), sort_keys=True, default=str))


def _generation_spec(config) -> dict[str, Any]:
  """Validates a full config and returns the JSON-able part that fixes the output."""
  config = _to_dict(config)
  for field in ("seed", "env", "dim", "data"):
    if field not in config:
      raise ValueError(f"`config.{field}` is missing; expected the fields seed, env, dim, data.")
  env, dim, data = config["env"], config["dim"], dict(config["data"])
  if env not in environments.ENV_NAMES:
    raise ValueError(f"`config.env` is {env!r}; expected one of {environments.ENV_NAMES}.")
  if dim != environments.env_dim(env):
    raise ValueError(
      f"`config.dim` is {dim}, but environment {env!r} has dim {environments.env_dim(env)}."
    )
  for field, kind in _DATA_FIELDS.items():
    if field not in data:
      raise ValueError(f"`config.data.{field}` is missing.")
    if kind is int and (isinstance(data[field], bool) or not isinstance(data[field], int)):
      raise ValueError(f"`config.data.{field}` must be an int, got {data[field]!r}.")
  for field in _DATA_FIELDS:
    if _DATA_FIELDS[field] is int and field != "env_seed" and data[field] < 0:
      raise ValueError(f"`config.data.{field}` must be >= 0, got {data[field]}.")
  if data["num_seen_envs"] + data["num_unseen_envs"] == 0:
    raise ValueError("`config.data.num_seen_envs` and `num_unseen_envs` are both 0.")
  if data["max_waypoints"] < 2:
    raise ValueError(f"`config.data.max_waypoints` must be >= 2, got {data['max_waypoints']}.")
  if data["clearance"] < 0:
    raise ValueError(f"`config.data.clearance` must be >= 0, got {data['clearance']}.")
  if data["expert"] not in experts.EXPERTS:
    raise ValueError(
      f"`config.data.expert` is {data['expert']!r}; expected one of {experts.EXPERTS}."
    )
  if data["expert"] == "visibility" and dim != 2:
    raise ValueError(f"`config.data.expert` 'visibility' is 2D only, but `config.dim` is {dim}.")
  total = environments.num_environments(env)
  used = data["num_seen_envs"] + data["num_unseen_envs"]
  if used > total:
    raise ValueError(
      f"`config.data.num_seen_envs` + `num_unseen_envs` = {data['num_seen_envs']} + "
      f"{data['num_unseen_envs']} = {used}, but {env!r} has only {total} environments."
    )
  if data["num_enet_clouds"] > total - data["num_unseen_envs"]:
    raise ValueError(
      f"`config.data.num_enet_clouds` = {data['num_enet_clouds']}, but {env!r} has only "
      f"{total - data['num_unseen_envs']} environments besides the unseen ones."
    )
  # Neither the worker count nor the options of other experts change the output.
  data.pop("num_workers", None)
  for name in experts.EXPERTS:
    if name != data["expert"]:
      data.pop(name, None)
  return {"seed": int(config["seed"]), "env": env, "dim": int(dim), "data": data}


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


def _env_done(path: str, fingerprint: str) -> bool:
  """True when `path` is a readable env file made with `fingerprint`."""
  if not os.path.exists(path):
    return False
  try:
    with np.load(path) as z:
      return str(z["fingerprint"]) == fingerprint
  except Exception:  # A damaged file is regenerated.
    return False


def _expert_options(data: Mapping[str, Any]) -> dict[str, Any]:
  options = data.get(data["expert"], {}) or {}
  return dict(options)


def _group_counts(data: Mapping[str, Any]) -> dict[str, tuple[int, int, int]]:
  return {
    "seen": (data["num_train_paths"], data["num_val_paths"], data["num_test_paths"]),
    "unseen": (0, data["num_unseen_val_paths"], data["num_unseen_test_paths"]),
  }


def environment_cloud(spec: Mapping[str, Any], env_id: int) -> np.ndarray:
  """The `[M, D]` cloud of environment `env_id` under a generation spec."""
  env = environments.make_environment(spec["env"], env_id, spec["data"]["env_seed"])
  return env.sample_cloud(seeds.env_sequence(spec["seed"], env_id, "cloud"))


def generate_environment(
  spec: Mapping[str, Any], env_id: int, counts: tuple[int, int, int]
) -> dict[str, np.ndarray]:
  """Builds one environment's arrays: cloud, boxes and validated expert paths.

  Queries are sampled uniformly in free space (outside the boxes inflated by
  clearance plus the expert's margin) in rounds; queries the expert cannot
  solve, or whose path has more than `max_waypoints` waypoints, are replaced
  by fresh samples. Every path is cast to float32 and checked exactly against
  the boxes with `mpnet_jax.metrics.segments_in_collision` (inflated by
  `clearance`) before it is kept.

  Args:
    spec: A validated generation spec (see `generate_dataset`).
    env_id: The environment id.
    counts: (train, val, test) path counts.

  Returns:
    The arrays of an env file (see the module docstring).

  Raises:
    RuntimeError: if the expert keeps failing (e.g. a fully blocked workspace).
  """
  data = spec["data"]
  env = environments.make_environment(spec["env"], env_id, data["env_seed"])
  cloud = env.sample_cloud(seeds.env_sequence(spec["seed"], env_id, "cloud"))
  clearance = float(data["clearance"])
  expert_seed = int(seeds.env_sequence(spec["seed"], env_id, "expert").generate_state(1)[0])
  expert = experts.make_expert(
    data["expert"], env, clearance=clearance, seed=expert_seed, options=_expert_options(data)
  )
  rng = np.random.default_rng(seeds.env_sequence(spec["seed"], env_id, "query"))
  need = int(sum(counts))
  width = int(data["max_waypoints"])
  sizes = env.box_sizes + 2 * clearance
  kept: list[np.ndarray] = []
  sample_clearance = clearance + 2 * getattr(expert, "margin", experts.DEFAULT_MARGIN)
  for _ in range(50):
    if len(kept) >= need:
      break
    num = need - len(kept)
    starts = env.sample_free(rng, num, sample_clearance)
    goals = env.sample_free(rng, num, sample_clearance)
    found = expert.plan(starts, goals)
    candidates = []
    for q, path in enumerate(found):
      if path is None or len(path) > width:
        continue
      path = np.asarray(path, np.float32)
      if not (np.array_equal(path[0], starts[q]) and np.array_equal(path[-1], goals[q])):
        continue
      candidates.append(path)
    bad = experts.paths_collide(candidates, env.box_centers, sizes)
    inside = [bool(np.all(env.in_bounds(p))) for p in candidates]
    kept.extend(p for p, b, ok in zip(candidates, bad, inside, strict=True) if ok and not b)
  if len(kept) < need:
    raise RuntimeError(
      f"The {data['expert']} expert found only {len(kept)} of {need} paths in environment "
      f"{spec['env']}:{env_id} after 50 rounds of queries."
    )
  kept = kept[:need]
  paths = np.zeros((need, width, env.dim), np.float32)
  lengths = np.zeros(need, np.int32)
  for j, path in enumerate(kept):
    paths[j] = pad_path(path, width)
    lengths[j] = len(path)
  return {
    "env_id": np.int64(env_id),
    "cloud": cloud,
    "box_centers": env.box_centers.astype(np.float64),
    "box_sizes": env.box_sizes.astype(np.float64),
    "paths": paths,
    "path_lengths": lengths,
    "split_counts": np.asarray(counts, np.int32),
  }


def _worker_init() -> None:
  """Keeps pool workers on the CPU: many processes must not share one accelerator."""
  import jax

  jax.config.update("jax_platforms", "cpu")


def _env_task(args) -> int:
  """Pool worker: generates and writes one environment file."""
  spec, fingerprint, directory, env_id, counts = args
  arrays = generate_environment(spec, env_id, counts)
  arrays["fingerprint"] = np.array(fingerprint)
  _write_env(env_file(directory, env_id), arrays)
  return env_id


class GenerateResult(NamedTuple):
  """What `generate_dataset` did."""

  directory: str
  num_generated: int  # Environment files written in this call.
  num_skipped: int  # Finished environment files found and kept.
  enet_chunks_generated: int
  seconds: float


def _num_workers(requested: int) -> int:
  if requested and requested > 0:
    return int(requested)
  return max(os.cpu_count() or 1, 1)


_DEAD_WORKER = (
  "A worker process of generate_dataset died before finishing its environment. The "
  "usual cause is a script without an `if __name__ == '__main__':` guard: each "
  "'spawn' worker re-runs such a script on import, and it cannot start processes of "
  "its own. Guard the script's entry point, or pass num_workers=1. A worker can also "
  "be killed from outside (out of memory, a signal). Its own traceback, if any, is "
  "printed above; finished environment files are kept and a rerun resumes."
)


def _run_pool(tasks: list, workers: int, bar) -> None:
  """Runs `_env_task` over `tasks` in a 'spawn' process pool.

  A `concurrent.futures` pool, unlike `multiprocessing.Pool`, reports a worker
  that dies (e.g. an unguarded script re-run by spawn) instead of replacing it
  forever and hanging.
  """
  context = multiprocessing.get_context("spawn")
  ex = futures.ProcessPoolExecutor(workers, mp_context=context, initializer=_worker_init)
  try:
    for future in futures.as_completed([ex.submit(_env_task, task) for task in tasks]):
      future.result()
      bar.update(1)
  except BrokenProcessPool as err:
    raise RuntimeError(_DEAD_WORKER) from err
  finally:
    # On an error, drop the queued environments instead of running them first.
    ex.shutdown(wait=True, cancel_futures=True)


def generate_dataset(
  config,
  directory: str | os.PathLike,
  *,
  num_workers: int | None = None,
  progress: bool = True,
) -> GenerateResult:
  """Generates (or finishes) a dataset in `directory`.

  Resumable: finished environment files (and ENet chunks) made with the same
  config are kept; missing, damaged or temporary ones are (re)made. Each file
  is written to a temporary name and renamed, so a killed run never leaves a
  partial file under a final name. Environments are spread over a 'spawn'
  process pool whose workers run JAX on the CPU; the output does not depend
  on the number of workers. As with any spawn pool, a script that calls this
  with several workers needs an `if __name__ == "__main__":` guard; without
  one, the dead workers are reported as a RuntimeError saying so.

  Args:
    config: The full experiment config (ConfigDict or mapping) with fields
      `seed`, `env` ('simple2d' or 'complex3d'), `dim` and `data` (see
      `experiments/configs/simple2d.py` for the `data` fields). The expert's
      options are read from `data.<expert>` (e.g. `data.roadmap.num_nodes`).
    directory: Output folder.
    num_workers: Processes; by default `config.data.num_workers`, where 0
      means one per CPU core. 1 runs in this process.
    progress: Whether to show a tqdm progress bar.

  Returns:
    A `GenerateResult`.

  Raises:
    ValueError: for an invalid config (e.g. more environments than exist), or
      a directory that holds a dataset made with another config.
  """
  t0 = time.perf_counter()
  full = _to_dict(config)
  spec = _generation_spec(full)
  fingerprint = _fingerprint(spec)
  data = spec["data"]
  directory = os.fspath(directory)
  os.makedirs(os.path.join(directory, "envs"), exist_ok=True)
  meta_path = os.path.join(directory, "dataset.json")
  if os.path.exists(meta_path):
    with open(meta_path) as f:
      old = json.load(f)
    if old.get("fingerprint") != fingerprint:
      raise ValueError(
        f"{meta_path!r} was generated with another config (fingerprint "
        f"{old.get('fingerprint')!r}, now {fingerprint!r}); use a new directory or delete it."
      )
  num_seen, num_unseen = data["num_seen_envs"], data["num_unseen_envs"]
  seen = list(range(num_seen))
  unseen = list(range(num_seen, num_seen + num_unseen))
  counts = _group_counts(data)
  bounds = environments.make_environment(spec["env"], 0, data["env_seed"]).bounds
  meta = {
    "format": FORMAT,
    "version": VERSION,
    "config": spec,
    "seed": spec["seed"],
    "fingerprint": fingerprint,
    "dim": spec["dim"],
    "bounds": bounds.tolist(),
    "seen_envs": seen,
    "unseen_envs": unseen,
    "split_counts": {k: list(v) for k, v in counts.items()},
    "num_enet_clouds": data["num_enet_clouds"],
    "enet_chunk_size": ENET_CHUNK,
    "has_boxes": True,
  }
  _write_json(meta_path, meta)
  for stale in glob.glob(os.path.join(directory, "envs", "*.tmp*")):
    os.remove(stale)

  tasks = []
  skipped = 0
  for env_id in seen + unseen:
    if _env_done(env_file(directory, env_id), fingerprint):
      skipped += 1
      continue
    group = "seen" if env_id < num_seen else "unseen"
    tasks.append((spec, fingerprint, directory, env_id, counts[group]))

  workers = _num_workers(
    num_workers if num_workers is not None else full["data"].get("num_workers", 0)
  )
  workers = min(workers, max(len(tasks), 1))
  from tqdm import auto as tqdm

  bar = tqdm.tqdm(total=len(tasks), desc="environments", unit="env", disable=not progress)
  if workers <= 1:
    for task in tasks:
      _env_task(task)
      bar.update(1)
  else:
    _run_pool(tasks, workers, bar)
  bar.close()
  chunks = _generate_enet(spec, fingerprint, directory, unseen, progress)
  return GenerateResult(directory, len(tasks), skipped, chunks, time.perf_counter() - t0)


def enet_env_ids(spec: Mapping[str, Any]) -> np.ndarray:
  """Ids of ENet's clouds: the first `num_enet_clouds` ids that are not unseen."""
  data = spec["data"]
  n = data["num_enet_clouds"]
  lo, hi = data["num_seen_envs"], data["num_seen_envs"] + data["num_unseen_envs"]
  ids = np.arange(n + (hi - lo), dtype=np.int64)
  return ids[(ids < lo) | (ids >= hi)][:n]


def _enet_dir(directory: str) -> str:
  return os.path.join(directory, "enet")


def _generate_enet(
  spec: Mapping[str, Any], fingerprint: str, directory: str, unseen: list[int], progress: bool
) -> int:
  """Writes missing ENet cloud chunks; returns how many were written."""
  ids = enet_env_ids(spec)
  if not len(ids):
    return 0
  out = _enet_dir(directory)
  os.makedirs(out, exist_ok=True)
  for stale in glob.glob(os.path.join(out, "*.tmp*")):
    os.remove(stale)
  ids_path = os.path.join(out, "env_ids.npy")
  try:
    ids_done = np.array_equal(np.load(ids_path), ids)
  except Exception:  # Missing or damaged.
    ids_done = False
  if not ids_done:
    _atomic_write(ids_path, lambda f: np.save(f, ids))
  num_chunks = -(-len(ids) // ENET_CHUNK)
  from tqdm import auto as tqdm

  written = 0
  for c in tqdm.tqdm(range(num_chunks), desc="enet clouds", unit="chunk", disable=not progress):
    path = os.path.join(out, f"clouds_{c:05d}.npy")
    chunk_ids = ids[c * ENET_CHUNK : (c + 1) * ENET_CHUNK]
    if os.path.exists(path):
      try:
        if np.load(path, mmap_mode="r").shape[0] == len(chunk_ids):
          continue
      except Exception:  # A damaged chunk is rewritten.
        pass
    clouds = np.stack([environment_cloud(spec, int(i)) for i in chunk_ids])
    _atomic_write(path, lambda f, clouds=clouds: np.save(f, clouds))
    written += 1
  return written


def _load_npz(path: str) -> dict[str, np.ndarray]:
  try:
    with np.load(path) as z:
      return {k: z[k] for k in z.files}
  except Exception as e:
    raise ValueError(f"Dataset file {path!r} cannot be read ({e}); regenerate it.") from e


def load_dataset(directory: str | os.PathLike, *, load_enet: bool = True) -> Dataset:
  """Loads a dataset written by `generate_dataset` or `save_dataset`.

  Args:
    directory: The dataset folder (with `dataset.json`).
    load_enet: Whether to load ENet's cloud set (it can be large).

  Returns:
    A `Dataset` whose rows are the seen environments, then the unseen ones.

  Raises:
    ValueError: naming the file, if `dataset.json` or an environment file is
      missing, unreadable, or disagrees with the others in shape.
  """
  directory = os.fspath(directory)
  meta_path = os.path.join(directory, "dataset.json")
  if not os.path.exists(meta_path):
    raise ValueError(f"{meta_path!r} does not exist; expected a dataset made by generate_dataset.")
  with open(meta_path) as f:
    meta = json.load(f)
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
  records = [_load_npz(env_file(directory, i)) for i in ids]
  for i, r in zip(ids, records, strict=True):
    if meta.get("fingerprint") and str(r.get("fingerprint")) != meta["fingerprint"]:
      raise ValueError(
        f"{env_file(directory, i)!r} was made with another config than "
        f"{meta_path!r}; regenerate it."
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
    enet = np.concatenate([np.load(p) for p in chunk_paths])
    enet_ids = np.load(os.path.join(enet_dir, "env_ids.npy"))
    if len(enet) != meta["num_enet_clouds"] or len(enet_ids) != len(enet):
      raise ValueError(
        f"{enet_dir!r} holds {len(enet)} clouds and {len(enet_ids)} ids; "
        f"expected {meta['num_enet_clouds']}."
      )
  boxes = meta["has_boxes"]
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
  )


def save_dataset(dataset: Dataset, directory: str | os.PathLike) -> None:
  """Writes a `Dataset` (e.g. from `read_mpnet_folder`) in this module's format.

  Env files and `dataset.json` are written atomically; `enet_clouds`, when
  present, is written as chunks.

  Args:
    dataset: The dataset. Its rows must be its seen environments, then its
      unseen ones.
    directory: Output folder.
  """
  directory = os.fspath(directory)
  fingerprint = _fingerprint({"config": dataset.config, "seed": dataset.seed})
  order = np.concatenate([dataset.seen_envs, dataset.unseen_envs])
  if not np.array_equal(order, dataset.env_ids):
    raise ValueError(
      f"`dataset.env_ids` {dataset.env_ids.tolist()} must be the seen then the "
      f"unseen environments {order.tolist()}."
    )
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
    _write_env(env_file(directory, int(env_id)), arrays)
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
