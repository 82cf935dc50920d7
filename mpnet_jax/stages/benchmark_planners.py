"""Planning loops: `--mode=plan` (one query, written and plotted) and `--mode=benchmark_planners`.

`benchmark_planners(config, workdir)` runs MPNet's planner (neural replanning
only, NR, and hybrid, HR) with PNet, Adapted PNet and the best meta-learned
model of the workdir, and OMPL's RRT-Connect, RRT*, Informed-RRT* and BIT*, on
the same test queries of the seen and unseen environments, all with the exact
box checker. It writes `<workdir>/results/planners.{json,csv,md}` and the
figure `<workdir>/figures/planners_success_vs_time_<split>.{png,pdf}`.

Timing (wall clock, after compilation):
- MPNet per query: one jitted call on a batch of 1, per query; HR adds its
  OMPL fallback. The compile time is reported separately.
- MPNet throughput: all queries of a split in one vmapped call.
- OMPL: the wall time of `solve` (its set-up is not counted), stopping at the
  first solution (`cost_threshold = inf`); the asymptotically optimal
  planners are also run with the cost threshold `config.planner.cost_target
  x` the expert's cost, and `x` MPNet HR's cost (with PNet) on the same query
  (MPNet's protocol).
Times are over the solved queries. A path that fails the float64 re-check
against the boxes counts as a failure.

`plan_query(config, workdir)` plans one query (`config.plan`) and writes it as
MPNet's `.dat`, as `.npy`, and as a PNG/PDF plot under `<workdir>/plans/`.
"""

from __future__ import annotations

import functools
import math
import os
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from absl import logging

from mpnet_jax import planners
from mpnet_jax.core.meta import Params
from mpnet_jax.experiment import builders, layout, variants
from mpnet_jax.experiment.builders import MetaParams
from mpnet_jax.experiment.tasks import SplitProblems
from mpnet_jax.planners import classical
from mpnet_jax.runtime import seeds, sharding, watchdog
from mpnet_jax.runtime.progress import bar as progress_bar
from mpnet_jax.stages import benchmark_mbm
from mpnet_jax.viz import reporting


class PlanningModel(NamedTuple):
  """A model to plan with.

  Attributes:
    key: `'pnet'`, `'adapted'` or a meta stage name such as `'meta_fomaml'`.
    label: table label ('PNet', 'Adapted PNet', 'FOMAML', ...).
    env_params: `(task of one environment) -> PNet parameters`; None for a
      model whose parameters do not depend on the environment.
    params: the shared PNet parameters (when `env_params` is None).
  """

  key: str
  label: str
  env_params: Callable[[Any], Params] | None
  params: Params | None


def check_planner_config(config: ml_collections.ConfigDict) -> None:
  """Raises a ValueError naming the first bad `config.planner` field."""
  p = config.planner
  for field, low in (
    ("max_steps", 1),
    ("num_replans", 0),
    ("replan_steps", 1),
    ("replan_segments", 1),
    ("max_waypoints", 0),
    ("queries_per_env", 0),
    ("lanes", 0),
  ):
    v = p[field]
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
      raise ValueError(f"config.planner.{field} must be an int >= {low}, got {v!r}.")
  if p.max_waypoints and p.max_waypoints < p.max_steps + 2:
    raise ValueError(
      f"config.planner.max_waypoints is {p.max_waypoints}; it must be 0 or >= max_steps + 2 = "
      f"{p.max_steps + 2}."
    )
  for field in ("fallback_time", "classical_time", "cost_target"):
    if not p[field] > 0:
      raise ValueError(f"config.planner.{field} must be > 0, got {p[field]!r}.")
  if p.fallback not in classical.PLANNERS:
    raise ValueError(
      f"config.planner.fallback is {p.fallback!r}; expected one of {classical.PLANNERS}."
    )
  bad = [c for c in p.classical if c not in classical.PLANNERS]
  if bad:
    raise ValueError(f"config.planner.classical has {bad}; expected some of {classical.PLANNERS}.")
  sweep = tuple(p.get("lanes_sweep", ()))
  if any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in sweep):
    raise ValueError(f"config.planner.lanes_sweep must hold ints >= 1, got {sweep!r}.")
  if not p.cloud_radius >= 0:
    raise ValueError(f"config.planner.cloud_radius must be >= 0, got {p.cloud_radius!r}.")


def plan_options(config: ml_collections.ConfigDict) -> dict[str, Any]:
  """`planner.plan`'s keyword options from `config.planner`."""
  p = config.planner
  return dict(
    max_steps=p.max_steps,
    num_replans=p.num_replans,
    replan_steps=p.replan_steps,
    replan_segments=p.replan_segments,
    max_waypoints=p.max_waypoints or None,
  )


def best_meta_stage(workdir: str) -> str | None:
  """The meta-trained stage of `workdir` with the lowest final seen validation `L_meta`."""
  best, best_loss = None, math.inf
  for variant in layout.meta_variants(workdir):
    log = layout.read_log(workdir, variant.stage_name)
    loss = log[-1].get("val_seen_loss", math.inf) if log else math.inf
    if np.isfinite(loss) and loss < best_loss:
      best, best_loss = variant.stage_name, loss
  return best


def _meta_from_stage(workdir: str, stage: str) -> variants.MetaVariant:
  known = layout.meta_variants(workdir)
  variant = variants.MetaVariant.from_stage_name(stage)
  if variant is None or variant not in known:
    raise ValueError(
      f"No meta-trained model {stage!r} in {workdir}/checkpoints; have {[v.method for v in known]}."
    )
  return variant


def load_models(
  config: ml_collections.ConfigDict, workdir: str, keys: Sequence[str]
) -> list[PlanningModel]:
  """The planning models named by `keys` (`'pnet'`, `'adapted'`, `'best_meta'` or a meta stage).

  Adapted PNet and meta-learned models are adapted on each environment's test
  start/goal pairs with `config.meta.inner_steps` steps of their own `L_adapt`
  (Adapted PNet at `rho = config.meta.rho`), as `--mode=evaluate` does.
  `'best_meta'` is skipped when the workdir has no meta-trained model.
  """
  pnet_params = layout.restore_pnet(config, workdir)
  steps, rho = int(config.meta.inner_steps), float(config.meta.rho)
  out = []
  for key in keys:
    if key == "best_meta":
      key = best_meta_stage(workdir)
      if key is None:
        logging.warning("No meta-trained model in %s: the planner skips 'best_meta'.", workdir)
        continue
    if key == "pnet":
      out.append(PlanningModel("pnet", "PNet", None, pnet_params))
    elif key == "adapted":
      problem, meta_params = builders.pnet_problem(config, rho), MetaParams(pnet=pnet_params)
      fn = jax.jit(functools.partial(_adapted, problem, meta_params, steps=steps))
      out.append(PlanningModel("adapted", f"Adapted PNet (A={steps})", fn, None))
    elif key.startswith("meta_"):
      variant = _meta_from_stage(workdir, key)
      problem = builders.make_meta_problem(variant.configure(config), variant, remat=False)
      meta_params = layout.restore_meta_params(config, workdir, variant)
      fn = jax.jit(functools.partial(_adapted, problem, meta_params, steps=steps))
      out.append(PlanningModel(key, f"{variant.label} (A={steps})", fn, None))
    else:
      raise ValueError(
        f"Unknown planning model {key!r}; expected 'pnet', 'adapted', 'best_meta' or a meta "
        "stage name such as 'meta_fomaml'."
      )
  return out


def _adapted(problem, meta_params, task, *, steps: int) -> Params:
  return builders.adapt_to_task(problem, meta_params, task, steps=steps)[0]


class Queries(NamedTuple):
  """The planning queries of one split (Q of them), with everything a planner needs."""

  env_row: np.ndarray  # [Q] row of the environment in the split
  env_ids: np.ndarray  # [Q] dataset environment ids
  starts: np.ndarray  # [Q, D]
  goals: np.ndarray  # [Q, D]
  expert: list  # Q expert paths [W_q, D]
  expert_cost: np.ndarray  # [Q]
  encodings: np.ndarray  # [Q, E]
  box_centers: np.ndarray  # [Q, K, D]
  box_sizes: np.ndarray  # [Q, K, D]
  clouds: np.ndarray  # [Q, M, D]
  radius: np.ndarray  # [Q] cloud checker radius


def split_queries(split, split_problems: SplitProblems, config) -> Queries:
  """The first `config.planner.queries_per_env` test queries of each environment (0: all)."""
  per_env = int(config.planner.queries_per_env)
  rows, paths = [], []
  for e in range(split.paths.shape[0]):
    real = np.nonzero(split.mask[e])[0]
    for p in real[:per_env] if per_env else real:
      rows.append((e, p))
      paths.append(split.paths[e, p, : split.path_lengths[e, p]].astype(np.float64))
  e_idx = np.array([r[0] for r in rows], int)
  task = split_problems.task
  if split.box_centers is None:
    raise ValueError("Planner benchmarks need the dataset's obstacle boxes (exact checks).")
  clouds = np.asarray(split.clouds, np.float32)
  if config.planner.cloud_radius:
    radius = np.full(len(clouds), config.planner.cloud_radius, np.float32)
  else:
    radius = 2.0 * np.asarray(split_problems.epsilon, np.float32)  # Mean nearest-neighbour spacing.
  return Queries(
    env_row=e_idx,
    env_ids=np.asarray(split.env_ids)[e_idx],
    starts=np.stack([p[0] for p in paths]),
    goals=np.stack([p[-1] for p in paths]),
    expert=paths,
    expert_cost=np.array([classical.path_cost(p) for p in paths]),
    encodings=np.asarray(task.encoding)[e_idx],
    box_centers=np.asarray(split.box_centers)[e_idx],
    box_sizes=np.asarray(split.box_sizes)[e_idx],
    clouds=clouds[e_idx],
    radius=radius[e_idx],
  )


def _timed(fn, *args) -> tuple[Any, float]:
  """`(fn(*args), wall seconds)`, waiting for the result."""
  t0 = time.perf_counter()
  out = jax.block_until_ready(fn(*args))
  return out, time.perf_counter() - t0


# Calls of a batched planner timed per row; its time is the fastest (as `timeit`'s). One
# call of the same program varied by 1.8x on complex3d.py:small (610 against 1,088
# queries/s, idle machine): a single call measures the machine as much as the planner.
BATCH_REPEATS = 3


def _timed_batch(fn, *args) -> tuple[Any, float]:
  """`(fn(*args), the fastest of BATCH_REPEATS calls' wall seconds)`; the planner is
  deterministic in its keys, so every call returns the same plans."""
  out, best = _timed(fn, *args)
  for _ in range(BATCH_REPEATS - 1):
    best = min(best, _timed(fn, *args)[1])
  return out, best


class _ModelParams(NamedTuple):
  params: Params  # shared, or stacked per environment with a leading [E_q] axis
  env_pos: np.ndarray | None  # [Q] row of each query's environment in `params`
  adapt_s: float  # median adaptation seconds per environment


def _model_params(
  model: PlanningModel, split_problems: SplitProblems, queries: Queries
) -> _ModelParams:
  """The model's parameters for the queries (adapted once per environment)."""
  if model.env_params is None:
    return _ModelParams(model.params, None, 0.0)
  envs = sorted(set(queries.env_row.tolist()))
  per_env, seconds = [], []
  for e in envs:
    params, dt = _timed(model.env_params, split_problems.env_task(e))
    per_env.append(params)
    seconds.append(dt)
  stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *per_env)
  where = {e: i for i, e in enumerate(envs)}
  env_pos = np.array([where[e] for e in queries.env_row.tolist()])
  # The first environment's time includes compilation; report the median.
  return _ModelParams(stacked, env_pos, float(np.median(seconds)))


def _env_blocks(env_pos: np.ndarray) -> int | None:
  """P when the queries are `[E, P]` blocks (sorted by environment, P each), else None."""
  counts = np.bincount(env_pos)
  blocked = np.array_equal(env_pos, np.repeat(np.arange(len(counts)), counts))
  return int(counts[0]) if blocked and np.all(counts == counts[0]) else None


# The programs one benchmark run has compiled: `(fn, argument signature) -> (compiled,
# seconds)`. Filled by `_compiled`, emptied when the run ends (`_benchmark_planners`).
_PROGRAMS: dict[Any, tuple[Any, float]] = {}


def _signature(args) -> tuple:
  """What a lowering depends on besides the function: the tree, shapes, dtypes, weak types."""
  leaves, tree = jax.tree_util.tree_flatten(args)
  return tree, tuple(
    (tuple(np.shape(x)), str(jnp.result_type(x)), bool(getattr(x, "weak_type", False)))
    for x in leaves
  )


def _compiled(fn, *args) -> tuple[Any, float]:
  """`(fn` compiled ahead of time for `args`, the seconds its compilation took`)`.

  JAX keeps an executable for each program it has compiled: lowering and
  compiling the same program again (another model of the same architecture,
  the other split's single-query planner) returns it in a millisecond. So the
  first call for a program (the same jitted planner, argument tree, shapes and
  dtypes) in a run times its compilation, and a later one reports those
  seconds. A planner split over devices (`num_devices`) takes its inputs placed
  on the mesh, and one with a `capacity` pads them; both are part of each
  call's time (`neural._pool_planner`'s `compile`).
  """
  key = (fn, _signature(args))
  if key not in _PROGRAMS:
    t0 = time.perf_counter()
    compiled = fn.compile(*args)
    # A program another batch size compiled (a planner with a `capacity`) reports that
    # compilation, not the padding's milliseconds.
    _PROGRAMS[key] = compiled, getattr(compiled, "compile_s", time.perf_counter() - t0)
  return _PROGRAMS[key]


def _stats(times: np.ndarray, ok: np.ndarray) -> dict[str, float]:
  t = np.asarray(times, float)[np.asarray(ok, bool)]
  if not len(t):
    return {"time_mean_s": math.nan, "time_median_s": math.nan, "time_p95_s": math.nan}
  return {
    "time_mean_s": float(np.mean(t)),
    "time_median_s": float(np.median(t)),
    "time_p95_s": float(np.percentile(t, 95)),
  }


def _record(planner_name, model, split, times, ok, costs, expert_cost, **extra) -> dict[str, Any]:
  ok = np.asarray(ok, bool)
  costs = np.asarray(costs, float)
  ratio = costs[ok] / np.asarray(expert_cost)[ok]
  return {
    "planner": planner_name,
    "model": model,
    "split": split,
    "num_queries": int(len(ok)),
    "success_rate": float(np.mean(ok)) if len(ok) else math.nan,
    **_stats(times, ok),
    "cost_ratio": float(np.mean(ratio)) if ok.any() else math.nan,
    "cost_mean": float(np.mean(costs[ok])) if ok.any() else math.nan,
    "expert_cost_mean": float(np.mean(expert_cost)),
    **extra,
  }


def _exact_ok(points, mask, success, q: Queries, i: int, bounds: np.ndarray) -> bool:
  """The plan's claim re-checked in float64, with the query's exact ends and the bounds."""
  path = np.array(np.asarray(points, np.float64)[np.asarray(mask, bool)])
  if not bool(success) or len(path) < 2 or not np.all(np.isfinite(path)):
    return False
  path[0], path[-1] = q.starts[i], q.goals[i]
  hits = classical.segments_hit(path[:-1], path[1:], q.box_centers[i], q.box_sizes[i], bounds)
  return not hits.any()


class _Curve(NamedTuple):
  label: str
  times: np.ndarray
  ok: np.ndarray
  costs: np.ndarray


def _hybrid(apply_fn, neural, queries: Queries, i: int, config, bounds) -> planners.Plan:
  return planners.plan_hybrid(
    apply_fn,
    None,
    None,
    queries.starts[i],
    queries.goals[i],
    box_centers=queries.box_centers[i],
    box_sizes=queries.box_sizes[i],
    bounds=bounds,
    rng=None,
    fallback=config.planner.fallback,
    fallback_time=config.planner.fallback_time,
    neural=neural,
    seed=seeds.hybrid_seed(config.seed, i),
  )


def _neural_rows(
  apply_fn, model, split_problems, queries, group, config, key, bounds, bar, capacity=0
):
  """MPNet NR and HR rows (and their success-vs-time curves) for one model and split.

  `capacity`: the batched planner's (the largest split's size, so that every
  split runs one program; 0: one per split).
  """
  opts = plan_options(config)
  lanes = config.planner.lanes or planners.default_lanes()
  devices = batch_devices(config)
  mp = _model_params(model, split_problems, queries)
  num = len(queries.starts)
  keys = jax.random.split(key, num)
  bounds_q = np.broadcast_to(np.asarray(bounds, np.float32), (num, *np.shape(bounds)))
  geometry = tuple(
    jnp.asarray(g, jnp.float32) for g in (queries.box_centers, queries.box_sizes, bounds_q)
  )
  args = (
    jnp.asarray(queries.encodings, jnp.float32),
    jnp.asarray(queries.starts, jnp.float32),
    jnp.asarray(queries.goals, jnp.float32),
  )
  per_query = mp.env_pos is not None
  take = lambda tree, i: jax.tree_util.tree_map(lambda x: x[i : i + 1], tree)
  block = _env_blocks(mp.env_pos) if per_query else None
  if block:  # Each environment's queries share its parameters: a nested vmap.
    blocks = lambda tree: jax.tree_util.tree_map(lambda x: x.reshape(-1, block, *x.shape[1:]), tree)
    batch_fn = planners.batched_planner(
      apply_fn, checker="box", stochastic=True, params_axis="env", lanes=lanes,
      num_devices=devices, capacity=capacity, **opts,
    )  # fmt: skip
    batch_args = (mp.params, *blocks(args), blocks(geometry), blocks(keys))
  else:
    batch_fn = planners.batched_planner(
      apply_fn,
      checker="box",
      stochastic=True,
      params_axis=0 if per_query else None,
      lanes=lanes,
      num_devices=devices,
      capacity=capacity,
      **opts,
    )
    params_q = (
      jax.tree_util.tree_map(lambda x: x[mp.env_pos], mp.params) if per_query else mp.params
    )
    batch_args = (params_q, *args, geometry, keys)
  batch_fn, compile_batch = _compiled(batch_fn, *batch_args)
  batch, batch_s = _timed_batch(batch_fn, *batch_args)
  batch = jax.device_get(batch)
  batch = jax.tree_util.tree_map(lambda x: x.reshape(num, *x.shape[2 if block else 1 :]), batch)

  if per_query:
    single_params = lambda i: jax.tree_util.tree_map(lambda x: x[mp.env_pos[i]][None], mp.params)
  else:
    single_params = lambda i: mp.params
  inputs = lambda i: (single_params(i), *take(args, i), take(geometry, i), keys[i : i + 1])
  single_fn = planners.batched_planner(
    apply_fn, checker="box", stochastic=True, params_axis=0 if per_query else None, **opts
  )
  single_fn, compile_single = _compiled(single_fn, *inputs(0))
  nr_t, nr_ok, nr_cost, hr_t, hr_ok, hr_cost, calls, replans, fallbacks = ([] for _ in range(9))
  nr_checks, hr_checks = [], []  # (state checks, motion checks) per query
  batch_ok, claimed, batch_fallback_s = [], [], 0.0
  for i in range(num):
    query = jax.block_until_ready(inputs(i))  # Sliced before the clock starts.
    one, dt = _timed(single_fn, *query)
    one = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], jax.device_get(one))
    ok = _exact_ok(one.points, one.mask, one.success, queries, i, bounds)
    nr_t.append(dt)
    nr_ok.append(ok)
    claimed.append(bool(one.success))
    nr_cost.append(classical.path_cost(one.points[one.mask]) if ok else math.inf)
    calls.append(int(one.num_calls))
    replans.append(int(one.num_replans))
    nr_checks.append((int(one.num_state_checks), int(one.num_motion_checks)))
    hybrid, hybrid_s = _timed(_hybrid, apply_fn, one, queries, i, config, bounds)
    hr_t.append(dt + hybrid_s)
    ok_h = _exact_ok(hybrid.points, hybrid.mask, hybrid.success, queries, i, bounds)
    hr_ok.append(ok_h)
    hr_cost.append(classical.path_cost(hybrid.points[hybrid.mask]) if ok_h else math.inf)
    fallbacks.append(int(hybrid.num_fallbacks))
    hr_checks.append((int(hybrid.num_state_checks), int(hybrid.num_motion_checks)))
    # The batched HR throughput: the batch's own plan of this query, then its fallback.
    b_i = jax.tree_util.tree_map(lambda x, i=i: x[i], batch)
    batch_ok.append(_exact_ok(b_i.points, b_i.mask, b_i.success, queries, i, bounds))
    if not batch_ok[-1]:
      batch_fallback_s += _timed(_hybrid, apply_fn, b_i, queries, i, config, bounds)[1]
    bar.update(1)
    watchdog.kick(f"{group}: {bar.n} of {bar.total} planner queries")
  common = dict(
    checker="box",
    target="first",
    lanes=min(lanes, num),
    num_devices=devices,
    capacity=capacity,  # The batch was padded to it (`neural._pool_planner`).
    compile_single_s=compile_single,
    compile_batch_s=compile_batch,
    adapt_time_per_env_s=mp.adapt_s,
    mean_network_calls=float(np.mean(calls)),
    mean_replans=float(np.mean(replans)),
  )

  def checks(counts):
    """The mean collision checks per query of `(state checks, motion checks)` pairs."""
    state, motion = np.mean(counts, axis=0)
    return dict(state_checks_mean=float(state), motion_checks_mean=float(motion))

  rows = [
    _record(
      "mpnet_nr",
      model.label,
      group,
      nr_t,
      nr_ok,
      nr_cost,
      queries.expert_cost,
      throughput_qps=num / batch_s,
      batch_time_s=batch_s,
      batch_success_rate=float(np.mean(batch_ok)),
      claimed_success_rate=float(np.mean(claimed)),
      **checks(nr_checks),
      **common,
    ),
    _record(
      "mpnet_hr",
      model.label,
      group,
      hr_t,
      hr_ok,
      hr_cost,
      queries.expert_cost,
      mean_fallbacks=float(np.mean(fallbacks)),
      throughput_qps=num / (batch_s + batch_fallback_s),
      **checks(hr_checks),
      **common,
    ),
  ]
  curves = [
    _Curve(f"MPNet NR, {model.label}", np.array(nr_t), np.array(nr_ok), np.array(nr_cost)),
    _Curve(f"MPNet HR, {model.label}", np.array(hr_t), np.array(hr_ok), np.array(hr_cost)),
  ]
  return rows, curves, np.array(hr_cost)


def _cloud_row(apply_fn, model, queries, group, config, key, bounds, capacity=0):
  """MPNet NR with the cloud checker (batched), judged by the exact box check."""
  lanes = config.planner.lanes or planners.default_lanes()
  fn = planners.batched_planner(
    apply_fn,
    checker="cloud",
    stochastic=True,
    params_axis=None,
    lanes=lanes,
    num_devices=batch_devices(config),
    capacity=capacity,
    **plan_options(config),
  )
  num = len(queries.starts)
  keys = jax.random.split(key, num)
  args = (
    model.params,
    jnp.asarray(queries.encodings, jnp.float32),
    jnp.asarray(queries.starts, jnp.float32),
    jnp.asarray(queries.goals, jnp.float32),
    (jnp.asarray(queries.clouds), jnp.asarray(queries.radius)),
    keys,
  )
  fn, compile_s = _compiled(fn, *args)
  out, batch_s = _timed_batch(fn, *args)
  out = jax.device_get(out)
  claimed = np.asarray(out.success, bool)
  ok = np.array(
    [_exact_ok(out.points[i], out.mask[i], out.success[i], queries, i, bounds) for i in range(num)]
  )
  cost = [
    classical.path_cost(out.points[i][out.mask[i]]) if ok[i] else math.inf for i in range(num)
  ]
  # Per-query time is the batch's time per query (the cloud row is for success, not speed).
  times = np.full(num, batch_s / num)
  return _record(
    "mpnet_nr",
    f"{model.label}, cloud checker",
    group,
    times,
    ok,
    cost,
    queries.expert_cost,
    checker="cloud",
    target="first",
    throughput_qps=num / batch_s,
    lanes=min(lanes, num),
    batch_time_s=batch_s,
    compile_batch_s=compile_s,
    claimed_success_rate=float(np.mean(claimed)),
    state_checks_mean=float(np.mean(out.num_state_checks)),
    motion_checks_mean=float(np.mean(out.num_motion_checks)),
    mean_cloud_radius=float(np.mean(queries.radius)),
  )


def batch_devices(config) -> int:
  """The devices the batched planner splits its pool over: `config.num_devices` (0: all)."""
  return sharding.make_mesh(config.get("num_devices", 0)).size


def lanes_sweep(apply_fn, model, queries, group, config, key, bounds) -> list[dict[str, Any]]:
  """PNet NR's batched throughput at each of `config.planner.lanes_sweep` lanes.

  Every lane count plans the same queries with the same keys, so every
  decision must be the same: `same_decisions` records whether every field of
  the plans but the points (mask, success, flags, calls, replans, collision
  checks) equals the first count's, and `max_point_difference` how far
  the waypoints are apart (float32 rounding of the network at another batch
  size; `mpnet_jax.planners.lanes`).
  """
  num = len(queries.starts)
  bounds_q = np.broadcast_to(np.asarray(bounds, np.float32), (num, *np.shape(bounds)))
  args = (
    model.params,
    jnp.asarray(queries.encodings, jnp.float32),
    jnp.asarray(queries.starts, jnp.float32),
    jnp.asarray(queries.goals, jnp.float32),
    tuple(jnp.asarray(g, jnp.float32) for g in (queries.box_centers, queries.box_sizes, bounds_q)),
    jax.random.split(key, num),
  )
  rows, first = [], None
  counts = dict.fromkeys(min(int(v), num) for v in config.planner.lanes_sweep)
  for lanes in counts:  # Each lane count once (a pool has at most one lane per query).
    fn = planners.batched_planner(
      apply_fn, checker="box", stochastic=True, lanes=lanes, num_devices=batch_devices(config),
      **plan_options(config),
    )  # fmt: skip
    fn, compile_s = _compiled(fn, *args)
    out, batch_s = _timed_batch(fn, *args)
    out = jax.device_get(out)
    first = out if first is None else first
    same = all(
      np.array_equal(getattr(out, f), getattr(first, f))
      for f in planners.Plan._fields
      if f != "points"
    )
    ok = [
      _exact_ok(out.points[i], out.mask[i], out.success[i], queries, i, bounds) for i in range(num)
    ]
    rows.append(
      dict(
        planner="mpnet_nr",
        model=model.label,
        split=group,
        num_queries=num,
        lanes=lanes,
        num_devices=batch_devices(config),
        throughput_qps=num / batch_s,
        batch_time_s=batch_s,
        compile_batch_s=compile_s,
        success_rate=float(np.mean(ok)),
        same_decisions=bool(same),
        max_point_difference=float(np.max(np.abs(out.points - first.points))),
      )
    )
    watchdog.kick(f"{group}: lanes sweep at {lanes} lanes")
  return rows


def _classical_rows(name, queries, group, config, bounds, mpnet_cost, bar):
  """A classical planner's first-solution row and, for AO planners, its cost-target row."""
  budget = float(config.planner.classical_time)
  num = len(queries.starts)
  rows, curves = [], []
  factor = float(config.planner.cost_target)
  targets = [("first", np.full(num, math.inf))]
  if name in classical.OPTIMAL_PLANNERS:
    targets.append((f"{factor:g}x expert cost", factor * queries.expert_cost))
    targets.append((f"{factor:g}x MPNet HR cost", factor * mpnet_cost))
  for target, thresholds in targets:
    t, ok, cost = [], [], []
    for i in range(num):
      if not np.isfinite(thresholds[i]) and target != "first":
        t.append(math.nan)
        ok.append(False)
        cost.append(math.inf)
        bar.update(1)
        watchdog.kick(f"{group}: {bar.n} of {bar.total} planner queries")
        continue
      r = classical.plan_classical(
        name,
        queries.starts[i],
        queries.goals[i],
        box_centers=queries.box_centers[i],
        box_sizes=queries.box_sizes[i],
        bounds=bounds,
        time_limit=budget,
        cost_threshold=float(thresholds[i]),
        seed=seeds.classical_seed(config.seed, i),
      )
      good = r.path is not None and r.cost <= thresholds[i] * (1 + 1e-9)
      t.append(r.time_s)
      ok.append(good)
      cost.append(r.cost)
      bar.update(1)
      watchdog.kick(f"{group}: {bar.n} of {bar.total} planner queries")
    extra = {"checker": "box", "target": target, "budget_s": budget}
    # A cost target exists only where MPNet HR found a path: rates are over those queries.
    has = np.isfinite(thresholds) if target != "first" else np.ones(num, bool)
    if target != "first":
      extra["num_with_target"] = int(has.sum())
    t, ok, cost = np.array(t), np.array(ok), np.array(cost)
    label = "first solution" if target == "first" else target
    rows.append(
      _record(name, label, group, t[has], ok[has], cost[has], queries.expert_cost[has], **extra)
    )
    if target == "first":
      curves.append(_Curve(name, t, ok, cost))
  return rows, curves


def _add_common_cost_ratio(records, group, group_curves, expert_cost) -> None:
  """Adds `cost_ratio_common`: the mean cost ratio over the queries every planner solved.

  `cost_ratio` averages over each planner's own successes, so a planner that
  fails the hard queries looks cheaper; this column compares all of them on
  the same queries (first-solution rows only).
  """
  solved = np.logical_and.reduce([c.ok for c in group_curves])
  by_label = {c.label: c for c in group_curves}
  for r in records:
    if r["split"] != group or r.get("target") != "first" or r.get("checker") != "box":
      continue
    label = (
      r["planner"]
      if r["planner"] not in ("mpnet_nr", "mpnet_hr")
      else (f"MPNet {'NR' if r['planner'] == 'mpnet_nr' else 'HR'}, {r['model']}")
    )
    curve = by_label.get(label)
    if curve is None or not solved.any():
      continue
    r["cost_ratio_common"] = float(np.mean(curve.costs[solved] / expert_cost[solved]))
    r["num_common"] = int(solved.sum())


def benchmark_planners(
  config: ml_collections.ConfigDict, workdir: str, *, progress: bool = True
) -> list[dict[str, Any]]:
  """MPNet NR/HR and OMPL's planners on the same test queries; writes `results/planners.*`.

  A stage that makes no progress for `config.watchdog_seconds` stops the
  process (`mpnet_jax.runtime.watchdog`). On a Panda config
  (`config.robot == 'panda'`) it runs `benchmark_mbm.run`: OMPL's planners on
  MotionBenchMaker's problems, with a `family` field in every record.

  Returns:
    The records of `planners.json`.
  """
  with watchdog.watch(config.get("watchdog_seconds", 0), "benchmark_planners"):
    if config.get("robot") == "panda":
      return benchmark_mbm.run(config, workdir, progress=progress)
    return _benchmark_planners(config, workdir, progress=progress)


def _benchmark_planners(config, workdir: str, *, progress: bool) -> list[dict[str, Any]]:
  try:
    return _benchmark_point_planners(config, workdir, progress=progress)
  finally:
    _PROGRAMS.clear()


def _benchmark_point_planners(config, workdir: str, *, progress: bool) -> list[dict[str, Any]]:
  check_planner_config(config)
  ds = layout.workdir_dataset(config, workdir)
  models = load_models(config, workdir, config.planner.models)
  if not models:
    raise ValueError("config.planner.models selects no model to plan with.")
  apply_fn = builders.pnet_apply_fn(config)
  bounds = np.asarray(ds.bounds, np.float64)
  key = seeds.planner_key(config.seed)
  records, curves, sweep = [], {}, []
  splits = [
    (group, split_problems, split_queries(split, split_problems, config))
    for group, split, split_problems in layout.test_splits(ds, workdir)
  ]
  # One batched program per planner for every split: padded to the largest.
  capacity = max(len(queries.starts) for *_, queries in splits)
  for g, (group, split_problems, queries) in enumerate(splits):
    num = len(queries.starts)
    per_query = len(models) + sum(
      3 if c in classical.OPTIMAL_PLANNERS else 1 for c in config.planner.classical
    )
    work = num * per_query
    bar = progress_bar(total=work, desc=f"planners {group}", disable=not progress, unit="query")
    group_curves, mpnet_cost = [], None
    for m, model in enumerate(models):
      rows, cv, hr_cost = _neural_rows(
        apply_fn,
        model,
        split_problems,
        queries,
        group,
        config,
        jax.random.fold_in(key, 1000 * g + m),
        bounds,
        bar,
        capacity,
      )
      records += rows
      group_curves += cv
      if model.key == "pnet" or (mpnet_cost is None and m == len(models) - 1):
        mpnet_cost = hr_cost  # The cost target: MPNet HR with PNet (or the last model).
      if model.key == "pnet" and config.planner.get("lanes_sweep", ()):
        sweep += lanes_sweep(
          apply_fn, model, queries, group, config, jax.random.fold_in(key, 1000 * g + m), bounds
        )
      if model.key == "pnet":
        records.append(
          _cloud_row(
            apply_fn,
            model,
            queries,
            group,
            config,
            jax.random.fold_in(key, 1000 * g + 999),
            bounds,
            capacity,
          )
        )
    for name in config.planner.classical:
      rows, cv = _classical_rows(name, queries, group, config, bounds, mpnet_cost, bar)
      records += rows
      group_curves += cv
    bar.close()
    _add_common_cost_ratio(records, group, group_curves, queries.expert_cost)
    curves[group] = {c.label: (c.times, c.ok) for c in group_curves}
  budget = float(config.planner.classical_time)
  reporting.write_planner_results(workdir, records, curves, budget=budget)
  if sweep:
    reporting.write_lanes_results(workdir, sweep)
  # The config the records came from (`--mode=all` reruns the benchmark when it changes).
  layout.write_json(
    layout.results_path(workdir, "planners_meta.json"), {"config": config.to_dict()}
  )
  logging.info("Planner benchmark:\n%s", reporting.planners_table(records))
  return records


def plan_query(config: ml_collections.ConfigDict, workdir: str) -> dict[str, Any]:
  """Plans one query of `config.plan` and writes it under `<workdir>/plans/`.

  `config.plan.env_id` is a dataset environment id; the query is
  `config.plan.start` / `config.plan.goal` when both are given, else the
  start and goal of test path `config.plan.query` of that environment (whose
  expert path is then drawn too). `config.plan.model` is `'pnet'`,
  `'adapted'`, `'best_meta'` or a meta stage name; `config.plan.hybrid` adds
  the OMPL fallback.

  Returns:
    A summary dict (also written as `<stem>.json`).
  """
  from mpnet_jax import data
  from mpnet_jax.viz import figures

  builders.check_point_world(config, "plan")
  check_planner_config(config)
  c = config.plan
  ds = layout.workdir_dataset(config, workdir)
  env_id = int(c.env_id)
  groups = {int(e): "seen" for e in ds.seen_envs} | {int(e): "unseen" for e in ds.unseen_envs}
  if env_id not in groups:
    raise ValueError(
      f"config.plan.env_id is {env_id}; the dataset has environments {sorted(groups)}."
    )
  split = ds.split("test", groups[env_id])
  if split.box_centers is None:
    raise ValueError(
      f"--mode=plan needs the dataset's obstacle boxes (exact checks); the dataset in "
      f"{layout.dataset_dir(workdir)} has none."
    )
  row = int(np.nonzero(np.asarray(split.env_ids) == env_id)[0][0])
  split_problems = layout.workdir_split(workdir, ds, "test", groups[env_id])
  expert = None
  if len(c.start) or len(c.goal):
    start, goal = np.asarray(c.start, np.float64), np.asarray(c.goal, np.float64)
    if start.shape != (ds.dim,) or goal.shape != (ds.dim,):
      raise ValueError(
        f"config.plan.start {tuple(c.start)} and config.plan.goal {tuple(c.goal)} must both "
        f"have {ds.dim} coordinates."
      )
    bounds = np.asarray(ds.bounds)
    for name, p in (("start", start), ("goal", goal)):
      if not np.all(np.isfinite(p)) or np.any(p < bounds[:, 0]) or np.any(p > bounds[:, 1]):
        raise ValueError(
          f"config.plan.{name} {tuple(p)} is outside the workspace {bounds.tolist()}."
        )
  else:
    real = np.nonzero(split.mask[row])[0]
    if not 0 <= c.query < len(real):
      raise ValueError(
        f"config.plan.query is {c.query}; environment {env_id} has {len(real)} test paths."
      )
    p = real[c.query]
    expert = split.paths[row, p, : split.path_lengths[row, p]].astype(np.float64)
    start, goal = expert[0], expert[-1]
  (model,) = load_models(config, workdir, [c.model])
  task = split_problems.env_task(row)
  params = model.params if model.env_params is None else model.env_params(task)
  apply_fn = builders.pnet_apply_fn(config)
  centers, sizes = split.box_centers[row], split.box_sizes[row]
  key = seeds.planner_key(config.seed)
  t0 = time.perf_counter()
  result = planners.plan(
    apply_fn,
    params,
    np.asarray(task.encoding),
    start.astype(np.float32),
    goal.astype(np.float32),
    segment_collides=planners.box_checker(centers, sizes),
    rng=key,
    bounds=ds.bounds,
    **plan_options(config),
  )
  result = jax.device_get(result)
  neural_s = time.perf_counter() - t0
  if c.hybrid:
    result = planners.plan_hybrid(
      apply_fn,
      params,
      None,
      start,
      goal,
      box_centers=centers,
      box_sizes=sizes,
      bounds=ds.bounds,
      rng=None,
      fallback=config.planner.fallback,
      fallback_time=config.planner.fallback_time,
      neural=result,
      seed=seeds.hybrid_seed(config.seed, 0),
    )
  else:
    result = _as_numpy(result, start, goal)
  path = np.asarray(result.points)[np.asarray(result.mask)]
  hits = classical.segments_hit(path[:-1], path[1:], centers, sizes, ds.bounds)
  ok = bool(result.success) and not hits.any()
  stem = c.name or f"env{env_id}_{model.key}{'_hybrid' if c.hybrid else ''}"
  base = os.path.join(layout.plans_dir(workdir), stem)
  data.write_mpnet_path(base + ".dat", path)
  np.save(base + ".npy", path)
  fig = figures.planned_path(
    path,
    expert=expert,
    box_centers=centers,
    box_sizes=sizes,
    bounds=np.asarray(ds.bounds),
    cloud=split.clouds[row],
    title=f"env {env_id}: {'hybrid ' if c.hybrid else ''}MPNet with {model.label}, "
    f"{'success' if ok else 'FAILED'}, cost {classical.path_cost(path):.2f}",
  )
  written = figures.save(fig, base)
  summary = {
    "env_id": env_id,
    "split": groups[env_id],
    "model": model.label,
    "hybrid": bool(c.hybrid),
    "start": start.tolist(),
    "goal": goal.tolist(),
    "success": ok,
    "cost": classical.path_cost(path),
    "expert_cost": None if expert is None else classical.path_cost(expert),
    "num_waypoints": int(len(path)),
    "num_replans": int(result.num_replans),
    "num_network_calls": int(result.num_calls),
    "num_fallbacks": int(result.num_fallbacks),
    "neural_seconds_with_compile": neural_s,
    "files": [base + ".dat", base + ".npy", *written],
  }
  layout.write_json(base + ".json", summary)
  logging.info("Planned: %s", summary)
  return summary


def _as_numpy(result: planners.Plan, start: np.ndarray, goal: np.ndarray) -> planners.Plan:
  """The neural plan with float64 points whose ends are exactly `start` and `goal`."""
  points = np.asarray(result.points, np.float64)
  n = int(np.sum(result.mask))
  points[0], points[n - 1 :] = start, goal
  return result._replace(points=points)
