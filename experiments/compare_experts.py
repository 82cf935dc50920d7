"""A study of the expert planners: path cost of each expert on shared free-space queries.

    python -m experiments.main --config=experiments/configs/simple2d.py:tiny \
        --workdir=DIR --mode=compare_experts

writes `DIR/results/compare_experts.json`.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from mpnet_jax.data import environments, generation, geometry
from mpnet_jax.data import experts as experts_lib
from mpnet_jax.runtime import seeds


def compare_experts(
  env: environments.Environment,
  starts: np.ndarray,
  goals: np.ndarray,
  experts: Mapping[str, Mapping[str, Any]] | Sequence[str] = experts_lib.EXPERTS,
  *,
  clearance: float = 0.0,
  seed: int = 0,
) -> dict[str, dict[str, float]]:
  """Path cost of several experts on shared queries.

  Args:
    env: The environment.
    starts: `[Q, D]` starts, valid for every expert (see `mpnet_jax.data.experts`).
    goals: `[Q, D]` goals.
    experts: Expert names, or a mapping name -> options for `make_expert`.
    clearance: Clearance for all experts.
    seed: Seed passed to `make_expert`.

  Returns:
    For each expert: `mean_length` over the queries that every expert solved,
    `solved` (fraction of queries it solved), `build_seconds` and
    `seconds_per_path`, and `num_shared` (the count behind `mean_length`).
  """
  if not isinstance(experts, Mapping):
    experts = {name: {} for name in experts}
  results, lengths = {}, {}
  for name, options in experts.items():
    t0 = time.perf_counter()
    expert = experts_lib.make_expert(name, env, clearance=clearance, seed=seed, options=options)
    t1 = time.perf_counter()
    paths = expert.plan(starts, goals)
    t2 = time.perf_counter()
    lengths[name] = np.array([np.nan if p is None else geometry.path_cost(p) for p in paths])
    results[name] = {
      "solved": float(np.mean([p is not None for p in paths])),
      "build_seconds": t1 - t0,
      "seconds_per_path": (t2 - t1) / max(len(paths), 1),
    }
  shared = np.all([np.isfinite(v) for v in lengths.values()], axis=0)
  for name in results:
    results[name]["mean_length"] = (
      float(lengths[name][shared].mean()) if shared.any() else float("nan")
    )
    results[name]["num_shared"] = int(shared.sum())
  return results


def compare_on_environments(
  config,
  env_ids: Sequence[int] = range(5),
  num_queries: int = 20,
  experts: Sequence[str] | None = None,
) -> dict[str, Any]:
  """`compare_experts` over several environments of a config's family.

  Queries are sampled uniformly in free space with the largest margin of the
  compared experts, from the `'compare_experts'` seed stream of
  `(config.seed, env_id)`, so every expert answers the same queries.

  Args:
    config: An experiment config with `seed`, `env` and `data` (the experts'
      options come from `data.<expert>`, the clearance from `data.clearance`).
    env_ids: Environments to use.
    num_queries: Queries per environment.
    experts: Experts to compare; by default all that apply to the dimension
      (the visibility expert is 2D only).

  Returns:
    `{'per_env': {env_id: compare_experts(...)}, 'mean_length': {expert:
    mean over environments}, 'solved': {...}, 'seconds_per_path': {...}}`.
  """
  if hasattr(config, "to_dict"):
    config = config.to_dict()
  data = config["data"]
  family = config["env"]
  if experts is None:
    experts = [
      e for e in experts_lib.EXPERTS if e != "visibility" or environments.env_dim(family) == 2
    ]
  options = {name: dict(data.get(name, {}) or {}) for name in experts}
  margin = max(
    o.get(
      "margin", experts_lib.DEFAULT_RRT_MARGIN if n == "rrt_star" else experts_lib.DEFAULT_MARGIN
    )
    for n, o in options.items()
  )
  clearance = float(data.get("clearance", 0.0))
  per_env = {}
  for env_id in env_ids:
    env = generation.spec_environment(config, int(env_id))
    rng = np.random.default_rng(seeds.env_sequence(config["seed"], env_id, "compare_experts"))
    starts = env.sample_free(rng, num_queries, clearance + 2 * margin)
    goals = env.sample_free(rng, num_queries, clearance + 2 * margin)
    per_env[int(env_id)] = compare_experts(
      env, starts, goals, options, clearance=clearance, seed=int(config["seed"])
    )
  summary: dict[str, Any] = {"per_env": per_env}
  for key in ("mean_length", "solved", "seconds_per_path"):
    summary[key] = {
      name: float(np.mean([r[name][key] for r in per_env.values()])) for name in experts
    }
  return summary


def run(config, workdir: str) -> None:
  """Writes expert path costs on shared queries to `DIR/results/compare_experts.json`."""
  report = compare_on_environments(config)
  os.makedirs(os.path.join(workdir, "results"), exist_ok=True)
  with open(os.path.join(workdir, "results", "compare_experts.json"), "w") as f:
    json.dump(report, f, indent=2)
