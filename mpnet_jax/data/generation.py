"""Dataset generation: environments, clouds and expert paths, in parallel, in the `datasets` format.

**Determinism.** Everything about environment `i` (its cloud, its queries, its
expert's randomness) is seeded from `SeedSequence([seed, i, stream])`
(`mpnet_jax.runtime.seeds`), so the output does not depend on the number of workers or
on the order of work. With `expert='rrt_star'` and a `time_limit`, paths
depend on timing and are not reproducible; the iteration budget is.
"""

from __future__ import annotations

import glob
import json
import math
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Mapping
from concurrent import futures
from concurrent.futures.process import BrokenProcessPool
from typing import Any, NamedTuple

import numpy as np
from absl import logging

from mpnet_jax.data import datasets, environments, experts, geometry
from mpnet_jax.runtime import seeds
from mpnet_jax.runtime.progress import bar as progress_bar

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


def _to_dict(config) -> dict[str, Any]:
  if hasattr(config, "to_dict"):
    config = config.to_dict()
  if not isinstance(config, Mapping):
    raise ValueError(f"`config` must be a ConfigDict or a mapping, got {type(config).__name__}.")
  return json.loads(json.dumps(dict(config), sort_keys=True, default=str))


def _generation_spec(config) -> dict[str, Any]:
  """Validates a full config and returns the JSON-able part that fixes the output."""
  config = _to_dict(config)
  if config.get("robot") == "panda":
    from mpnet_jax.data import mbm_scenes

    return mbm_scenes.generation_spec(config)
  for field in ("seed", "env", "dim", "data"):
    if field not in config:
      raise ValueError(f"`config.{field}` is missing; expected the fields seed, env, dim, data.")
  env, dim, data = config["env"], config["dim"], dict(config["data"])
  if env not in environments.world_names():
    raise ValueError(
      f"`config.env` is {env!r}; expected a registered world, one of {environments.world_names()}."
    )
  family = environments.world_family(env)
  if dim != family.dim:
    raise ValueError(f"`config.dim` is {dim}, but world {env!r} has dim {family.dim}.")
  check_data_fields(data, _DATA_FIELDS, checked=(int,))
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
  data.update(_layouts_spec(env, data.get("mpnet_layouts")))
  total = family.num_envs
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
  data.pop("shard", None)
  for name in experts.EXPERTS:
    if name != data["expert"]:
      data.pop(name, None)
  return {"seed": int(config["seed"]), "env": env, "dim": int(dim), "data": data}


_KIND_NAMES = {int: "an int", float: "a finite number", str: "a string"}


def check_data_fields(
  data: Mapping[str, Any],
  fields: Mapping[str, type],
  *,
  checked: tuple[type, ...] = (int, float, str),
) -> None:
  """Every field of `fields` is in `data`, of its kind where the kind is in `checked`, and
  numbers of those kinds (but `env_seed`) are >= 0.

  Raises:
    ValueError: naming the first bad field (`config.data.<field> ...`).
  """
  for field, kind in fields.items():
    if field not in data:
      raise ValueError(f"`config.data.{field}` is missing.")
    if kind not in checked:
      continue
    v = data[field]
    if kind is int:
      ok = isinstance(v, int) and not isinstance(v, bool)
    elif kind is float:
      ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    else:
      ok = isinstance(v, kind)
    if not ok:
      raise ValueError(f"`config.data.{field}` must be {_KIND_NAMES[kind]}, got {v!r}.")
  for field, kind in fields.items():
    if kind in checked and kind in (int, float) and field != "env_seed" and data[field] < 0:
      raise ValueError(f"`config.data.{field}` must be >= 0, got {data[field]}.")


def _layouts_spec(env: str, layouts: Any) -> dict[str, str]:
  """The spec's `mpnet_layouts` (an absolute folder, or '' for off) and its files' digest.

  The digest of what the files hold is part of the spec, so a dataset made
  from other layout files (or from none) has another fingerprint.
  """
  if layouts is None or layouts == "":
    return {"mpnet_layouts": "", "mpnet_layouts_sha256": ""}
  if not isinstance(layouts, (str, os.PathLike)):
    raise ValueError(
      f"`config.data.mpnet_layouts` must be a folder path or '' (off), got {layouts!r}."
    )
  options = environments.world_family(env).options
  if options is not None and "layouts" not in options:
    raise ValueError(
      f"`config.data.mpnet_layouts` is {os.fspath(layouts)!r}, but world {env!r} takes no "
      f"layouts (its options are {options}); set it to '' for this world."
    )
  try:
    tables = environments.mpnet_layouts(layouts)
  except ValueError as e:
    raise ValueError(f"`config.data.mpnet_layouts`: {e}") from e
  folder = os.path.abspath(os.path.expanduser(os.fspath(layouts)))
  return {"mpnet_layouts": folder, "mpnet_layouts_sha256": tables.sha256}


def spec_environment(spec: Mapping[str, Any], env_id: int) -> environments.Environment:
  """Environment `env_id` of a generation spec (a dataset's `config`) or a full config.

  It is `get_world(spec['env'], env_id, seed=data.env_seed)`, plus
  `layouts=data.mpnet_layouts` when that is set.

  Raises:
    ValueError: for an unknown world or id, unreadable layout files, or layout
      files whose content changed since the spec recorded their digest.
  """
  data = spec["data"]
  options = {}
  layouts = data.get("mpnet_layouts") or ""
  if layouts:
    options["layouts"] = layouts
    recorded = data.get("mpnet_layouts_sha256") or ""
    if recorded and environments.mpnet_layouts(layouts).sha256 != recorded:
      raise ValueError(
        f"The MPNet layout files in {layouts!r} changed since this dataset was generated "
        f"(sha256 {recorded}); restore them or regenerate the dataset."
      )
  return environments.get_world(spec["env"], int(env_id), seed=data["env_seed"], **options)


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
  env = spec_environment(spec, env_id)
  return env.sample_cloud(seeds.env_sequence(spec["seed"], env_id, "cloud"))


def generate_environment(
  spec: Mapping[str, Any], env_id: int, counts: tuple[int, int, int]
) -> dict[str, np.ndarray]:
  """Builds one environment's arrays: cloud, boxes and validated expert paths.

  Queries are sampled uniformly in free space (outside the boxes inflated by
  clearance plus the expert's margin) in rounds; queries the expert cannot
  solve, or whose path has more than `max_waypoints` waypoints, are replaced
  by fresh samples. Every path is cast to float32 and checked exactly against
  the boxes with `mpnet_jax.core.metrics.segments_in_collision` (inflated by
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
  if spec["env"] == "panda_mbm":
    from mpnet_jax.data import mbm_scenes

    return mbm_scenes.generate_environment(spec, env_id, counts)
  data = spec["data"]
  env = spec_environment(spec, env_id)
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
    bad = geometry.paths_collide(candidates, env.box_centers, sizes)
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
    paths[j] = datasets.pad_path(path, width)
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


def worker_init(parent_pid: int | None = None) -> None:
  """Sets a pool worker up: CPU only, SIGINT left to the parent, and exit when the parent dies.

  Many processes must not share one accelerator, so JAX runs on the CPU. A
  Ctrl-C reaches the whole process group: the workers ignore it and the
  parent tears the pool down. A thread exits the worker once its parent is
  gone (killed with SIGKILL, which no handler sees), so no worker is orphaned.
  """
  signal.signal(signal.SIGINT, signal.SIG_IGN)
  if parent_pid is not None:
    threading.Thread(
      target=_exit_with_parent, args=(parent_pid,), name="exit-with-parent", daemon=True
    ).start()
  import jax

  jax.config.update("jax_platforms", "cpu")


def _exit_with_parent(parent_pid: int, interval: float = 0.5) -> None:
  """Exits this process (at once, status 1) when its parent is no longer `parent_pid`."""
  while True:
    if os.getppid() != parent_pid:
      os._exit(1)
    time.sleep(interval)


def _env_task(args) -> int:
  """Pool worker: generates and writes one environment file."""
  spec, fingerprint, directory, env_id, counts = args
  arrays = generate_environment(spec, env_id, counts)
  arrays["fingerprint"] = np.array(fingerprint)
  datasets._write_env(datasets.env_file(directory, env_id), arrays)
  return env_id


def parse_shard(shard: str | None) -> tuple[int, int]:
  """`(i, n)` of `config.data.shard` = 'i/n' (`''` or None: `(0, 1)`, everything).

  Raises:
    ValueError: unless `0 <= i < n`.
  """
  if not shard:
    return 0, 1
  try:
    i, n = (int(x) for x in str(shard).split("/"))
  except ValueError:
    i, n = -1, 0
  if not 0 <= i < n:
    raise ValueError(
      f"`config.data.shard` is {shard!r}; expected 'i/n' with 0 <= i < n, e.g. '0/4'."
    )
  return i, n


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


class _Terminated(BaseException):
  """Raised in the main thread by SIGTERM while the pool runs, as KeyboardInterrupt is by SIGINT."""


def _raise_terminated(signum, frame):
  raise _Terminated(signum)


def _terminate_pool(ex: futures.ProcessPoolExecutor) -> None:
  """Stops a pool now: queued work dropped, running workers terminated and joined."""
  processes = list((getattr(ex, "_processes", None) or {}).values())
  ex.shutdown(wait=False, cancel_futures=True)
  for process in processes:
    if process.is_alive():
      process.terminate()
  for process in processes:
    process.join(timeout=10)
    if process.is_alive():
      process.kill()
      process.join()


def _run_pool(tasks: list, workers: int, bar) -> None:
  """Runs `_env_task` over `tasks` in a 'spawn' process pool.

  A `concurrent.futures` pool, unlike `multiprocessing.Pool`, reports a worker
  that dies (e.g. an unguarded script re-run by spawn) instead of replacing it
  forever and hanging. On SIGINT (KeyboardInterrupt) or SIGTERM the workers are
  terminated before the exception goes on (SIGTERM becomes `SystemExit(143)`);
  finished environment files are kept, and a rerun resumes. Workers exit by
  themselves when this process dies (`worker_init`).
  """
  context = multiprocessing.get_context("spawn")
  ex = futures.ProcessPoolExecutor(
    workers, mp_context=context, initializer=worker_init, initargs=(os.getpid(),)
  )
  main = threading.current_thread() is threading.main_thread()
  previous = signal.signal(signal.SIGTERM, _raise_terminated) if main else None
  if previous is None:  # Not set from Python (or not the main thread).
    previous = signal.SIG_DFL
  interrupted = False
  try:
    for future in futures.as_completed([ex.submit(_env_task, task) for task in tasks]):
      future.result()
      bar.update(1)
  except BrokenProcessPool as err:
    raise RuntimeError(_DEAD_WORKER) from err
  except (KeyboardInterrupt, _Terminated) as err:
    interrupted = True
    _terminate_pool(ex)
    if isinstance(err, _Terminated):
      raise SystemExit(128 + signal.SIGTERM) from None
    raise
  finally:
    if main:
      signal.signal(signal.SIGTERM, previous)
    if not interrupted:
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
  config are kept; missing, damaged or temporary ones are (re)made. A file is
  finished only if every array reads back and passes
  `datasets.check_env_arrays` (finite values, waypoint counts in range), and
  a chunk only if it reads back finite with the right size. A damaged (e.g.
  truncated) `dataset.json` is rewritten, unless the environment files were
  made with another config. Each file
  is written to a temporary name and renamed, so a killed run never leaves a
  partial file under a final name. Environments are spread over a 'spawn'
  process pool whose workers run JAX on the CPU; the output does not depend
  on the number of workers. As with any spawn pool, a script that calls this
  with several workers needs an `if __name__ == "__main__":` guard; without
  one, the dead workers are reported as a RuntimeError saying so.

  Args:
    config: The full experiment config (ConfigDict or mapping) with fields
      `seed`, `env` (a registered world, `environments.world_names()`:
      'simple2d' or 'complex3d'), `dim` and `data` (see
      `experiments/configs/simple2d.py` for the `data` fields). The expert's
      options are read from `data.<expert>` (e.g. `data.roadmap.num_nodes`).
      Environments come from `spec_environment`: `data.env_seed` seeds the
      worlds' generators, and a non-empty `data.mpnet_layouts` folder gives
      Simple2D exactly MPNet's layouts (its files' digest is part of the
      fingerprint).
    directory: Output folder.
    num_workers: Processes; by default `config.data.num_workers`, where 0
      means one per CPU core. 1 runs in this process.

  With `config.data.shard = 'i/n'`, only the environments at positions k
  (seen then unseen, in id order) with `k % n == i` and the ENet chunks
  `c % n == i` are made here; n such runs (on n machines sharing the
  directory, or whose `envs/` and `enet/` folders are merged) make the whole
  dataset, and an unsharded run afterwards only checks it.
    progress: Whether to show a progress bar (plain lines when stderr is not a terminal).

  Returns:
    A `GenerateResult`.

  Raises:
    ValueError: for an invalid config (e.g. more environments than exist), or
      a directory that holds a dataset made with another config.
  """
  t0 = time.perf_counter()
  full = _to_dict(config)
  spec = _generation_spec(full)
  shard, num_shards = parse_shard(full["data"].get("shard"))
  fingerprint = datasets._fingerprint(spec)
  data = spec["data"]
  directory = os.fspath(directory)
  os.makedirs(os.path.join(directory, "envs"), exist_ok=True)
  meta_path = os.path.join(directory, "dataset.json")
  if os.path.exists(meta_path):
    try:
      old_fingerprint = datasets.read_meta(meta_path).get("fingerprint")
    except ValueError as e:
      # A damaged (e.g. truncated) dataset.json is rewritten below, unless the
      # environment files show that the folder holds another config's dataset.
      old_fingerprint = _envs_fingerprint(directory, fingerprint)
      logging.warning("%s; it is rewritten.", e)
    if old_fingerprint != fingerprint:
      raise ValueError(
        f"{meta_path!r} was generated with another config (fingerprint "
        f"{old_fingerprint!r}, now {fingerprint!r}); use a new directory or delete it."
      )
  num_seen, num_unseen = data["num_seen_envs"], data["num_unseen_envs"]
  seen = list(range(num_seen))
  unseen = list(range(num_seen, num_seen + num_unseen))
  counts = _group_counts(data)
  robot_worlds = spec["env"] == "panda_mbm"
  if robot_worlds:
    from mpnet_jax.data import mbm

    bounds = mbm.PANDA_WORKSPACE
  else:
    bounds = spec_environment(spec, 0).bounds
  meta = {
    "format": datasets.FORMAT,
    "version": datasets.VERSION,
    "config": spec,
    "seed": spec["seed"],
    "fingerprint": fingerprint,
    "dim": spec["dim"],
    "bounds": bounds.tolist(),
    "seen_envs": seen,
    "unseen_envs": unseen,
    "split_counts": {k: list(v) for k, v in counts.items()},
    "num_enet_clouds": data["num_enet_clouds"],
    "enet_chunk_size": datasets.ENET_CHUNK,
    "has_boxes": not robot_worlds,
    "has_worlds": robot_worlds,
  }
  datasets._write_json(meta_path, meta)
  for stale in glob.glob(os.path.join(directory, "envs", "*.tmp*")):
    os.remove(stale)

  tasks = []
  skipped = 0
  for k, env_id in enumerate(seen + unseen):
    if k % num_shards != shard:
      continue
    if datasets._env_done(datasets.env_file(directory, env_id), fingerprint, env_id):
      skipped += 1
      continue
    group = "seen" if env_id < num_seen else "unseen"
    tasks.append((spec, fingerprint, directory, env_id, counts[group]))

  workers = _num_workers(
    num_workers if num_workers is not None else full["data"].get("num_workers", 0)
  )
  workers = min(workers, max(len(tasks), 1))
  bar = progress_bar(total=len(tasks), desc="environments", unit="env", disable=not progress)
  if workers <= 1:
    for task in tasks:
      _env_task(task)
      bar.update(1)
  else:
    _run_pool(tasks, workers, bar)
  bar.close()
  chunks = _generate_enet(spec, fingerprint, directory, progress, shard, num_shards)
  return GenerateResult(directory, len(tasks), skipped, chunks, time.perf_counter() - t0)


def _envs_fingerprint(directory: str, fingerprint: str) -> str:
  """The fingerprint of the readable env files of `directory` (`fingerprint` when they agree).

  Used when `dataset.json` is damaged: a folder whose env files were made with
  another config is then refused instead of overwritten.
  """
  for path in sorted(glob.glob(os.path.join(directory, "envs", "env_*.npz"))):
    try:
      with np.load(path) as z:
        other = str(z["fingerprint"])
    except Exception:  # A damaged file says nothing; it is regenerated.
      continue
    if other != fingerprint:
      return other
  return fingerprint


def enet_env_ids(spec: Mapping[str, Any]) -> np.ndarray:
  """Ids of ENet's clouds: the first `num_enet_clouds` ids that are not unseen."""
  data = spec["data"]
  n = data["num_enet_clouds"]
  lo, hi = data["num_seen_envs"], data["num_seen_envs"] + data["num_unseen_envs"]
  ids = np.arange(n + (hi - lo), dtype=np.int64)
  return ids[(ids < lo) | (ids >= hi)][:n]


def _generate_enet(
  spec: Mapping[str, Any],
  fingerprint: str,
  directory: str,
  progress: bool,
  shard: int = 0,
  num_shards: int = 1,
) -> int:
  """Writes missing ENet cloud chunks `c % num_shards == shard`; returns how many were written."""
  ids = enet_env_ids(spec)
  if not len(ids):
    return 0
  out = datasets._enet_dir(directory)
  os.makedirs(out, exist_ok=True)
  for stale in glob.glob(os.path.join(out, "*.tmp*")):
    os.remove(stale)
  ids_path = os.path.join(out, "env_ids.npy")
  try:
    ids_done = np.array_equal(np.load(ids_path), ids)
  except Exception:  # Missing or damaged.
    ids_done = False
  if not ids_done:
    datasets._atomic_write(ids_path, lambda f: np.save(f, ids))
  num_chunks = -(-len(ids) // datasets.ENET_CHUNK)
  written = 0
  mine = range(shard, num_chunks, num_shards)
  for c in progress_bar(mine, desc="enet clouds", unit="chunk", disable=not progress):
    path = os.path.join(out, f"clouds_{c:05d}.npy")
    chunk_ids = ids[c * datasets.ENET_CHUNK : (c + 1) * datasets.ENET_CHUNK]
    if os.path.exists(path):
      try:
        if datasets._load_enet_chunk(path).shape[0] == len(chunk_ids):
          continue
      except ValueError:  # A damaged chunk (unreadable or non-finite) is rewritten.
        pass
    clouds = np.stack([environment_cloud(spec, int(i)) for i in chunk_ids])
    datasets._atomic_write(path, lambda f, clouds=clouds: np.save(f, clouds))
    written += 1
  return written
