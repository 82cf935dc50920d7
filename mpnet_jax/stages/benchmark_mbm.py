"""OMPL's planners on MotionBenchMaker's Panda problems, per family: the classical baselines.

`classical_baselines(problems, robot, ...)` plans every problem with each of
OMPL's planners in the Panda's joint space, through the float64 NumPy checker
(`mpnet_jax.worlds.states_collide_f64`) and the discretised motion validator
(`segments_collide_f64` at `resolution`, max-norm in joint space), with a time
budget per problem. RRT-Connect's paths are simplified with OMPL's
`PathSimplifier.simplifyMax`, as the field reports it; the asymptotically
optimal planners stop at their first solution. Every path OMPL returns is
re-checked in float64 before it counts.

Problems run in worker processes (OMPL's callbacks hold the GIL), and each
finished query is appended to a JSON-lines file at once, so a killed run
resumes where it stopped; a line that was cut off is ignored.

Records (one per planner and family, and one per planner over all families,
`family = 'all'`) hold: `success_rate` over the problems whose start and goal
are valid (`num_valid` of `num_queries`), solve time (mean, median, p95 over
the solved problems), `simplify_*` times, `total_median_s` (solve plus
simplification), `cost_mean` (joint-space length), and the mean state and
motion checks per problem.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
from collections.abc import Sequence
from concurrent import futures
from typing import Any, NamedTuple

import numpy as np
from absl import logging

from mpnet_jax import worlds as worlds_lib
from mpnet_jax.data import generation
from mpnet_jax.planners import classical
from mpnet_jax.robots import Robot
from mpnet_jax.runtime import watchdog
from mpnet_jax.runtime.progress import bar as progress_bar

SPLIT = "mbm"


def _query_key(planner: str, family: str, index: int) -> str:
  return f"{planner}/{family}/{index}"


def _solve_one(args) -> dict[str, Any]:
  """Worker: one planner on one problem; a JSON-able row."""
  planner, problem, robot, budget, resolution, seed = args
  r = classical.plan_classical(
    planner,
    problem.start,
    problem.goal,
    robot=robot,
    world=problem.world,
    resolution=resolution,
    time_limit=budget,
    seed=seed,
    simplify=planner == "rrt_connect",
  )
  return {
    "key": _query_key(planner, problem.family, problem.index),
    "planner": planner,
    "family": problem.family,
    "index": int(problem.index),
    "valid": r.reason not in ("start invalid", "goal invalid", "start and goal invalid"),
    "ok": r.path is not None,
    "reason": r.reason,
    "time_s": r.time_s,
    "simplify_s": r.simplify_s,
    "cost": r.cost if math.isfinite(r.cost) else None,
    "waypoints": 0 if r.path is None else len(r.path),
    "state_checks": r.state_checks,
    "motion_checks": r.motion_checks,
  }


def read_rows(path: str, settings: dict[str, Any]) -> dict[str, dict[str, Any]]:
  """The finished queries of `path` made with the same `settings` (others are ignored)."""
  rows: dict[str, dict[str, Any]] = {}
  if not os.path.exists(path):
    return rows
  with open(path) as f:
    for line in f:
      try:
        row = json.loads(line)
      except json.JSONDecodeError:
        continue  # A line cut off by a kill.
      if isinstance(row, dict) and row.get("settings") == settings and "key" in row:
        rows[row["key"]] = row
  return rows


def _end_last_line(path: str) -> None:
  """Ends a last line cut off by a kill, so the next row appended starts a line of its own."""
  if not os.path.exists(path) or not os.path.getsize(path):
    return
  with open(path, "rb") as f:
    f.seek(-1, os.SEEK_END)
    cut = f.read(1) != b"\n"
  if cut:
    with open(path, "ab") as f:
      f.write(b"\n")


def _append_row(out, row: dict[str, Any], settings: dict[str, Any], done: dict) -> None:
  """Writes `row` (with its `settings`) as one flushed line of `out`, and keeps it in `done`."""
  row["settings"] = settings
  out.write(json.dumps(row) + "\n")
  out.flush()
  done[row["key"]] = row


def _stats(values: Sequence[float], prefix: str) -> dict[str, float]:
  v = np.asarray(values, float)
  if not v.size:
    return {
      f"{prefix}_mean_s": math.nan,
      f"{prefix}_median_s": math.nan,
      f"{prefix}_p95_s": math.nan,
    }
  return {
    f"{prefix}_mean_s": float(v.mean()),
    f"{prefix}_median_s": float(np.median(v)),
    f"{prefix}_p95_s": float(np.percentile(v, 95)),
  }


# The `family` of the summary records over several families.
TRAINING_FAMILIES, HELD_OUT_FAMILIES = "training families", "held-out families"


def summarise(
  rows: Sequence[dict[str, Any]],
  *,
  budget: float,
  resolution: float,
  held_out: Sequence[str] = (),
) -> list[dict]:
  """One record per planner and family, and per planner over all (`family='all'`).

  With `held_out` families (`config.data.held_out_families`, never trained on),
  each planner also has a record over the other families (`family =
  TRAINING_FAMILIES`) and one over the held-out ones (`HELD_OUT_FAMILIES`).
  """
  held = set(held_out)
  within = {"all": lambda f: True}
  if held:
    within[TRAINING_FAMILIES] = lambda f: f not in held
    within[HELD_OUT_FAMILIES] = lambda f: f in held
  records = []
  model_of = lambda r: (
    r.get("model") or ("simplified" if r["planner"] == "rrt_connect" else "first solution")
  )
  mean_of = lambda rows, field: (
    float(np.mean(v)) if (v := [r[field] for r in rows if r.get(field) is not None]) else math.nan
  )
  for planner, model in dict.fromkeys((r["planner"], model_of(r)) for r in rows):
    mine = [r for r in rows if r["planner"] == planner and model_of(r) == model]
    families = sorted({r["family"] for r in mine})
    for family in [*families, *within]:
      keep = within.get(family, lambda f, family=family: f == family)
      group = [r for r in mine if keep(r["family"])]
      if not group:
        continue
      valid = [r for r in group if r["valid"]]
      solved = [r for r in valid if r["ok"]]
      records.append(
        {
          "planner": planner,
          "model": model,
          "split": SPLIT,
          "family": family,
          "num_queries": len(group),
          "num_valid": len(valid),
          "num_solved": len(solved),
          "success_rate": len(solved) / len(valid) if valid else math.nan,
          **_stats([r["time_s"] for r in solved], "time"),
          **_stats([r["simplify_s"] for r in solved], "simplify"),
          "total_median_s": (
            float(np.median([r["time_s"] + r["simplify_s"] for r in solved]))
            if solved
            else math.nan
          ),
          "cost_mean": float(np.mean([r["cost"] for r in solved])) if solved else math.nan,
          "state_checks_mean": mean_of(valid, "state_checks"),
          "motion_checks_mean": mean_of(valid, "motion_checks"),
          "adapt_median_s": float(np.median(a))
          if (a := [r["adapt_s"] for r in valid if r.get("adapt_s") is not None])
          else math.nan,
          "invalid": [
            f"{r['family']} {r['index']}: {r['reason']}" for r in group if not r["valid"]
          ],
          "checker": group[0].get("checker", "panda spheres, float64"),
          "budget_s": budget,
          "resolution": resolution,
        }
      )
  return records


def classical_baselines(
  problems: Sequence[Any],
  robot: Robot,
  *,
  planners: Sequence[str],
  budget: float,
  resolution: float,
  seed: int,
  rows_path: str,
  num_workers: int = 1,
  progress: bool = True,
  held_out: Sequence[str] = (),
) -> tuple[list[dict[str, Any]], dict[str, tuple[np.ndarray, np.ndarray]]]:
  """Plans every problem with every planner (resuming from `rows_path`).

  Args:
    problems: `mpnet_jax.data.mbm.Problem`s.
    robot: the Panda (`mpnet_jax.robots.panda.panda`).
    planners: names in `classical.PLANNERS`.
    budget: seconds per problem and planner.
    resolution: the motion validator's joint-space step (radians, max-norm).
    seed: OMPL's seed base (problem `i` of the list gets `seed + i`).
    rows_path: the JSON-lines file of finished queries (appended to).
    num_workers: processes (1: in this process).
    progress: show a progress bar.
    held_out: families held out of training, summarised apart (`summarise`).

  Returns:
    `(records, curves)`: the `summarise` records and, per planner, the
    `(times [Q], ok [Q])` of every problem for the success-against-time figure.
  """
  bad = [p for p in planners if p not in classical.PLANNERS]
  if bad:
    raise ValueError(f"Unknown planners {bad}; expected some of {classical.PLANNERS}.")
  if not budget > 0 or not resolution > 0:
    raise ValueError(f"`budget` ({budget}) and `resolution` ({resolution}) must be > 0.")
  settings = {"budget": float(budget), "resolution": float(resolution), "seed": int(seed)}
  done = read_rows(rows_path, settings)
  todo = [
    (planner, p, robot, float(budget), float(resolution), int(seed) + i)
    for planner in planners
    for i, p in enumerate(problems)
    if _query_key(planner, p.family, p.index) not in done
  ]
  os.makedirs(os.path.dirname(os.path.abspath(rows_path)), exist_ok=True)
  _end_last_line(rows_path)
  bar = progress_bar(
    total=len(todo), desc="OMPL on MotionBenchMaker", disable=not progress, unit="query"
  )
  finished: list[str] = []
  with open(rows_path, "a") as out:

    def keep(row):
      _append_row(out, row, settings, done)
      bar.update(1)
      finished.append(row["key"])  # (a disabled bar counts nothing)
      watchdog.kick(f"{len(finished)} of {len(todo)} MotionBenchMaker queries")

    if num_workers <= 1:
      for args in todo:
        keep(_solve_one(args))
    else:
      ctx = multiprocessing.get_context("spawn")
      # Workers exit when this process dies (a watchdog stop or a SIGKILL leaves none behind).
      with futures.ProcessPoolExecutor(
        num_workers, mp_context=ctx, initializer=generation.worker_init, initargs=(os.getpid(),)
      ) as pool:
        for row in pool.map(_solve_one, todo, chunksize=1):
          keep(row)
  bar.close()
  rows = [done[_query_key(planner, p.family, p.index)] for planner in planners for p in problems]
  curves = {}
  for planner in planners:
    mine = [r for r in rows if r["planner"] == planner and r["valid"]]
    curves[planner] = (
      np.array([r["time_s"] + r["simplify_s"] for r in mine]),
      np.array([r["ok"] for r in mine]),
    )
  return summarise(rows, budget=budget, resolution=resolution, held_out=held_out), curves


# How far (rad) a plan's float32 ends may lie from the query's float64 start and goal.
END_TOLERANCE = 1e-5


def _recheck(robot: Robot, world, path: np.ndarray, start, goal, resolution: float) -> bool:
  """A plan's claim re-checked in float64, from the query's exact start to its exact goal.

  The plan's ends must be the query's (to `END_TOLERANCE`: a float32 plan
  holds them rounded); they are replaced by the exact ones, and then every
  waypoint must be finite and every state and segment free.
  """
  path = np.array(path, np.float64)
  if len(path) < 2 or not np.all(np.isfinite(path)):
    return False
  start, goal = np.asarray(start, np.float64), np.asarray(goal, np.float64)
  if np.abs(path[0] - start).max() > END_TOLERANCE or np.abs(path[-1] - goal).max() > END_TOLERANCE:
    return False
  path[0], path[-1] = start, goal
  if worlds_lib.states_collide_f64(robot, world, path).any():
    return False
  return not worlds_lib.segments_collide_f64(
    robot, world, path[:-1], path[1:], resolution=resolution
  ).any()


def _ends_reason(robot: Robot, world, start, goal) -> str:
  """'' when start and goal are valid, else which is not (as OMPL's rows say)."""
  bad = worlds_lib.states_collide_f64(robot, world, np.stack([start, goal]))
  return {(True, False): "start invalid", (False, True): "goal invalid"}.get(
    (bool(bad[0]), bool(bad[1])), "start and goal invalid" if bad.all() else ""
  )


def problem_id(problem) -> int:
  """`1000 * family + index`: a MotionBenchMaker problem's id in every seed stream."""
  from mpnet_jax.data import mbm

  return 1000 * mbm.FAMILIES.index(problem.family) + int(problem.index)


def problem_clouds(config, problems: Sequence[Any]) -> np.ndarray:
  """`[Q, M, 3]` clouds of MotionBenchMaker's scenes, sampled as the training scenes' are.

  `data.cloud_size` points by `mbm.sample_cloud` (with `data.camera`), seeded by
  the `'mbm_cloud'` stream of problem `1000 * family + index`.
  """
  from mpnet_jax.data import mbm
  from mpnet_jax.runtime import seeds

  d = config.data
  out = []
  for p in problems:
    seed = int(seeds.env_sequence(config.seed, problem_id(p), "mbm_cloud").generate_state(1)[0])
    out.append(mbm.sample_cloud(p.world, int(d.cloud_size), seed=seed, camera=d.camera or None))
  return np.stack(out).astype(np.float32)


class PlannerInputs(NamedTuple):
  """What MPNet's planner reads of a selection of problems, each field indexed like it.

  Attributes:
    clouds: `[P, M, 3]` float32, `problem_clouds`.
    encodings: `[P, L]` the clouds through the workdir's ENet.
    worlds: the problems' worlds, stacked (`worlds.stack_worlds`).
    starts: `[P, dof]` float32.
    goals: `[P, dof]` float32.
    keys: `[P]` planner keys, each folded from its problem's id, so a problem plans the
      same whatever else is selected.
  """

  clouds: np.ndarray
  encodings: np.ndarray
  worlds: Any
  starts: Any
  goals: Any
  keys: Any

  def args(self, params, idx: Sequence[int]) -> tuple:
    """`robot_planner`'s arguments for the problems `idx`, with `params` as given."""
    import jax
    import jax.numpy as jnp

    sel = jnp.asarray(idx)
    return (
      params,
      jnp.asarray(self.encodings[np.asarray(idx)]),
      self.starts[sel],
      self.goals[sel],
      jax.tree_util.tree_map(lambda a: a[sel], self.worlds),
      self.keys[sel],
    )

  def task(self, i: int):
    """Problem `i` as an `adaptation.PathTask` (its one start and goal) to adapt a model on."""
    import jax.numpy as jnp

    from mpnet_jax.core import adaptation

    return adaptation.PathTask(
      jnp.asarray(self.encodings[i]),
      jnp.asarray(self.clouds[i]),
      self.starts[i][None],
      self.goals[i][None],
    )


def planner_inputs(config, workdir: str, problems: Sequence[Any]) -> PlannerInputs:
  """`PlannerInputs` of `problems`: clouds sampled, encoded by `workdir`'s ENet, keyed by id."""
  import jax
  import jax.numpy as jnp

  from mpnet_jax.runtime import seeds
  from mpnet_jax.stages import train

  clouds = problem_clouds(config, problems)
  base = seeds.planner_key(config.seed)
  pids = jnp.asarray([problem_id(pr) for pr in problems], jnp.int32)
  return PlannerInputs(
    clouds=clouds,
    encodings=np.asarray(train.encode_clouds(config, workdir, clouds)),
    worlds=worlds_lib.stack_worlds([pr.world for pr in problems]),
    starts=jnp.asarray(np.stack([pr.start for pr in problems]), jnp.float32),
    goals=jnp.asarray(np.stack([pr.goal for pr in problems]), jnp.float32),
    keys=jax.vmap(lambda pid: jax.random.fold_in(base, pid))(pids),
  )


# MPNet's planner rows, in the order each problem's are written.
MPNET_ROWS = ("MPNet NR", "MPNet NR (batched)", "MPNet HR")

# Config fields that change no MPNet row (OMPL's, the problem selection, the workers; the
# lanes change only the batch's time, and its rows record them).
_MPNET_NEUTRAL = (
  "planner.lanes",
  "planner.classical",
  "planner.classical_time",
  "planner.num_workers",
  "planner.models",
  "planner.mbm_per_family",
  "planner.mbm_families",
  "planner.lanes_sweep",
)


def mpnet_settings(config, workdir: str, model_key: str) -> dict[str, Any]:
  """What an MPNet row of `model_key` depends on: the config and the checkpoints it reads.

  The config's fields (less the neutral ones, `layout.RESULT_NEUTRAL_FIELDS` and
  `_MPNET_NEUTRAL`) as a SHA-1, and, for ENet, PNet and the model's meta stage,
  the newest step and the checkpoint folder's time, so rows made by an earlier
  training are never read back.
  """
  import fnmatch
  import hashlib

  from mpnet_jax.experiment import layout

  ignore = (*layout.RESULT_NEUTRAL_FIELDS, *_MPNET_NEUTRAL)
  flat = layout._flatten(json.loads(json.dumps(config.to_dict(), default=str)))
  kept = {k: v for k, v in flat.items() if not any(fnmatch.fnmatchcase(k, i) for i in ignore)}
  digest = hashlib.sha1(json.dumps(kept, sort_keys=True).encode()).hexdigest()
  stages = ["enet", "pnet"] + ([model_key] if model_key.startswith("meta_") else [])
  folder = lambda s: layout.checkpoint_dir(workdir, s)
  stamps = {
    s: [layout.latest_step(workdir, s), os.path.getmtime(folder(s))]
    if os.path.isdir(folder(s))
    else None  # Stand-in models (tests).
    for s in stages
  }
  # "keys": each problem's planner key and fallback seed come from its id, not from its
  # place in the selection (rows made before, with positional keys, are not read back).
  return {"model": model_key, "config": digest, "checkpoints": stamps, "keys": "problem id"}


def _compiled(fn, args) -> tuple[Any, float]:
  """`(program, seconds)`: `fn` (a planner of `neural.robot_planner`) compiled ahead of time
  for `args`, so that compiling never runs a plan (a 700-problem batch would run twice)."""
  import time

  t0 = time.perf_counter()
  compiled = fn.compile(*args)
  return compiled, getattr(compiled, "compile_s", time.perf_counter() - t0)


def mpnet_baselines(
  config,
  workdir: str,
  problems: Sequence[Any],
  robot: Robot,
  *,
  progress: bool = True,
  rows_path: str | None = None,
) -> tuple[list[dict[str, Any]], dict[str, tuple[np.ndarray, np.ndarray]]]:
  """MPNet NR and HR with each model of `config.planner.models` on every problem.

  Each scene's cloud (`problem_clouds`) is encoded by the workdir's ENet;
  Adapted PNet and meta-learned models adapt on the problem's own start and
  goal (unsupervised, `config.meta.inner_steps` steps; the time counts).
  NR is `neural.robot_planner` on one problem at a time (the batch's code,
  compiled for one problem) and, as a whole batch, `MPNet NR (batched)` with
  the batch's wall time shared out (split over `config.num_devices` devices,
  a pool each; the compile times are in the rows, never in the plans'); HR
  hands the segments NR leaves colliding to OMPL's `planner.fallback`
  (`plan_hybrid`, in 7D, the same checker). Every success is re-checked in
  float64 against the scene's own primitives (`_recheck`); a start or goal in
  collision or outside the limits is a failure with its reason, never a
  success. A row's `state_checks` and
  `motion_checks` are its plan's (`Plan.num_state_checks`, for HR with its
  float64 checks and its fallbacks'; the re-check is not counted, as OMPL's
  rows do not count theirs).

  Each problem's rows are appended to `rows_path` (default
  `results/mbm_mpnet_rows.jsonl`) as soon as they are made, the batch's all at
  once, under `mpnet_settings`: a killed run resumes, adapting and planning
  only the problems it lacks (all of them again when the batch is not done,
  since its time is the whole batch's); rows of another config or training
  are ignored.

  Returns:
    `(rows, curves)` as `classical_baselines` (rows of `summarise`'s format).
  """
  import time

  import jax
  import jax.numpy as jnp

  from mpnet_jax import planners
  from mpnet_jax.experiment import builders, layout
  from mpnet_jax.runtime import seeds
  from mpnet_jax.stages import benchmark_planners

  p = config.planner
  resolution = float(p.resolution)
  rows_path = rows_path or layout.results_path(workdir, "mbm_mpnet_rows.jsonl")
  os.makedirs(os.path.dirname(os.path.abspath(rows_path)), exist_ok=True)
  _end_last_line(rows_path)
  inputs = planner_inputs(config, workdir, problems)
  encodings = inputs.encodings
  apply_fn = builders.pnet_apply_fn(config)
  options = benchmark_planners.plan_options(config)
  lanes = int(p.get("lanes", 0))  # 0: planners.default_lanes()
  devices = benchmark_planners.batch_devices(config)  # The batch: one pool per device.
  # The lanes each pool runs (at most its share of the problems).
  lanes_used = min(lanes or planners.default_lanes(), -(-len(problems) // devices))
  make = lambda own, n: planners.robot_planner(
    apply_fn, robot, resolution=resolution, per_query_params=own, lanes=lanes, num_devices=n,
    **options,
  )  # fmt: skip
  # (batch, single problem) programs, with shared or per-problem parameters.
  shared, own = (make(False, devices), make(False, 1)), (make(True, devices), make(True, 1))
  # Each problem's key and fallback seed follow its id (`planner_inputs`), so a row is the
  # same whatever else is selected (`planner.mbm_families`, `planner.mbm_per_family`).
  pids = [problem_id(pr) for pr in problems]
  models = benchmark_planners.load_models(config, workdir, p.models)
  row_key = lambda name, model, pr: f"{name}/{model.key}/{pr.family}/{pr.index}"
  reasons = [_ends_reason(robot, pr.world, pr.start, pr.goal) for pr in problems]

  def plan_model(model) -> list[dict[str, Any]]:
    """The rows of `model` on every problem, planned where `rows_path` lacks them."""
    settings = mpnet_settings(config, workdir, model.key)
    done = read_rows(rows_path, settings)
    have = lambda name, pr: row_key(name, model, pr) in done
    # The batch's rows count only as one whole batch of these problems, on as many devices.
    batch_rows = [done.get(row_key("MPNet NR (batched)", model, pr)) for pr in problems]
    batch_done = (
      all(r is not None for r in batch_rows)
      and len({r.get("batch_id") for r in batch_rows}) == 1
      and all(r.get("batch_size") == len(problems) for r in batch_rows)
      and all(r.get("num_devices") == devices for r in batch_rows)
      and all(r.get("lanes") == lanes_used for r in batch_rows)
    )
    single = [
      i for i, pr in enumerate(problems) if not (have("MPNet NR", pr) and have("MPNet HR", pr))
    ]
    todo = list(range(len(problems))) if not batch_done else single
    if todo:
      logging.info(
        "MPNet (%s): %d of %d problems to plan (%s)",
        model.label,
        len(todo),
        len(problems),
        "the batch and each alone" if not batch_done else "each alone",
      )
    shared_params = model.env_params is None
    per_problem, adapt_s = {}, {}
    if shared_params:
      per_problem = {i: model.params for i in todo}
      adapt_s = {i: 0.0 for i in todo}
    elif todo:
      jax.block_until_ready(model.env_params(inputs.task(todo[0])))  # Compiles; not timed.
      bar = progress_bar(
        total=len(todo), desc=f"Adapting {model.label}", disable=not progress, unit="problem"
      )
      for i in todo:
        t0 = time.perf_counter()
        per_problem[i] = jax.block_until_ready(model.env_params(inputs.task(i)))
        adapt_s[i] = time.perf_counter() - t0
        bar.update(1)
        watchdog.kick(f"adapting {model.label}: problem {i + 1} of {len(problems)}")
      bar.close()
    batch_planner, one_planner = shared if shared_params else own

    def args(idx):
      """The planner's arguments for the problems `idx` (a list of indices)."""
      params = (
        per_problem[idx[0]]
        if shared_params
        else jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[per_problem[i] for i in idx])
      )
      return inputs.args(params, idx)

    with open(rows_path, "a") as out:

      def keep(row):
        _append_row(out, row, settings, done)

      def row_of(name, i, plan, seconds):
        pr, reason = problems[i], reasons[i]
        path = np.asarray(plan.points, np.float64)[np.asarray(plan.mask, bool)]
        ok = (
          bool(plan.success)
          and not reason
          and _recheck(robot, pr.world, path, pr.start, pr.goal, resolution)
        )
        why = reason or ("" if ok else "no plan" if not bool(plan.success) else "re-check failed")
        return {
          "key": row_key(name, model, pr),
          "planner": name,
          "family": pr.family,
          "index": int(pr.index),
          "model": model.label,
          "valid": not reason,
          "ok": ok,
          "reason": why,
          "time_s": seconds + adapt_s[i],
          "simplify_s": 0.0,
          "adapt_s": adapt_s[i],
          "cost": float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=-1))) if ok else None,
          "waypoints": int(len(path)),
          "replans": int(plan.num_replans),
          "fallbacks": int(plan.num_fallbacks),
          "state_checks": int(plan.num_state_checks),
          "motion_checks": int(plan.num_motion_checks),
          "checker": "panda spheres, float32 (re-checked in float64)",
        }

      if not batch_done:
        everyone = list(range(len(problems)))
        whole = args(everyone)
        batch_fn, compile_s = _compiled(batch_planner, whole)  # Not timed with the plans.
        logging.info(
          "MPNet (%s): %d problems in one batch (compiled in %.1f s)",
          model.label,
          len(problems),
          compile_s,
        )
        t0 = time.perf_counter()
        batch = jax.device_get(jax.block_until_ready(batch_fn(*whole)))
        batch_s = (time.perf_counter() - t0) / len(problems)
        batch_id = f"{time.time():.6f}"
        for i in everyone:
          b_i = jax.tree_util.tree_map(lambda a, i=i: a[i], batch)
          extra = dict(
            batch_size=len(problems), batch_id=batch_id, compile_s=compile_s, num_devices=devices,
            lanes=lanes_used,
          )  # fmt: skip
          keep({**row_of("MPNet NR (batched)", i, b_i, batch_s), **extra})
        watchdog.kick(f"MPNet ({model.label}): the batch of {len(problems)} problems")
      if single:
        one_fn, compile_s = _compiled(one_planner, args(single[:1]))  # The one-lane program.
        jax.block_until_ready(one_fn(*args(single[:1])))  # Its first run, not timed.
      bar = progress_bar(
        total=len(single), desc=f"MPNet {model.label}", disable=not progress, unit="problem"
      )
      for i in single:
        pr, one = problems[i], args([i])
        t0 = time.perf_counter()
        nr = jax.device_get(jax.block_until_ready(one_fn(*one)))
        nr_s = time.perf_counter() - t0
        nr = jax.tree_util.tree_map(lambda a: a[0], nr)
        t0 = time.perf_counter()
        hr = planners.plan_hybrid(
          apply_fn,
          per_problem[i],
          encodings[i],
          pr.start,
          pr.goal,
          robot=robot,
          world=pr.world,
          resolution=resolution,
          rng=None,
          fallback=p.fallback,
          fallback_time=float(p.fallback_time),
          neural=nr,
          seed=seeds.hybrid_seed(config.seed, pids[i]),
          **options,
        )
        hr_s = nr_s + time.perf_counter() - t0
        keep({**row_of("MPNet NR", i, nr, nr_s), "compile_s": compile_s})
        hr_row = row_of("MPNet HR", i, hr, hr_s)
        if hr_row["ok"]:  # Its waypoints, for the figures (`family_motions`).
          hr_row["path"] = np.asarray(hr.points, np.float64)[np.asarray(hr.mask, bool)].tolist()
        keep(hr_row)
        bar.update(1)
        watchdog.kick(f"MPNet ({model.label}): {i + 1} of {len(problems)} problems")
      bar.close()
    return [done[row_key(name, model, pr)] for pr in problems for name in MPNET_ROWS]

  all_rows, curves = [], {}
  for model in models:
    mine = plan_model(model)
    all_rows.extend(mine)
    for name in MPNET_ROWS:
      valid = [r for r in mine if r["planner"] == name and r["valid"]]
      curves[f"{name}, {model.label}"] = (
        np.array([r["time_s"] for r in valid]),
        np.array([r["ok"] for r in valid]),
      )
  return all_rows, curves


def family_motions(workdir: str, robot: Robot, problems: Sequence[Any], rows) -> list[str]:
  """One planned motion per family as frames of the arm: `figures/mbm_motion_<family>.*`.

  The problem of the family with the lowest index that MPNet HR solved, with
  the last model of `rows` that solved one (the models come in
  `planner.models`' order, the meta-learned last); its re-checked waypoints
  are drawn by `robot_figures.plot_arm_path` in the problem's own scene.
  """
  import matplotlib.pyplot as plt

  from mpnet_jax.experiment import layout
  from mpnet_jax.viz import figures, robot_figures

  by_key = {(p.family, p.index): p for p in problems}
  solved = [r for r in rows if r["planner"] == "MPNet HR" and r["ok"] and r.get("path")]
  models = list(dict.fromkeys(r["model"] for r in rows))
  written = []
  for family in dict.fromkeys(p.family for p in problems):
    mine = [r for r in solved if r["family"] == family]
    if not mine:
      continue
    model = max((r["model"] for r in mine), key=models.index)
    row = min((r for r in mine if r["model"] == model), key=lambda r: r["index"])
    fig = robot_figures.plot_arm_path(
      robot, by_key[family, row["index"]].world, np.asarray(row["path"])
    )
    fig.suptitle(
      f"{family} {row['index']}: MPNet HR, {model}; {row['cost']:.2f} rad, {row['time_s']:.2f} s"
    )
    written += figures.save(fig, layout.figure_stem(workdir, f"mbm_motion_{family}"))
    plt.close(fig)
  return written


def panda_robot(config) -> Robot:
  """The Panda of `config.data.mbm_dir` (its `panda_spherized.urdf` and `panda.srdf`)."""
  from mpnet_jax.robots.panda import panda

  folder = mbm_dir(config)
  return panda(
    urdf=os.path.join(folder, "panda_spherized.urdf"), srdf=os.path.join(folder, "panda.srdf")
  )


def mbm_dir(config) -> str:
  """`config.data.mbm_dir`, checked to hold the robot files and the problems."""
  folder = os.path.expanduser(str(config.data.get("mbm_dir", "") or ""))
  need = ("panda_spherized.urdf", "panda.srdf")
  if not folder or not all(os.path.isfile(os.path.join(folder, f)) for f in need):
    raise ValueError(
      f"`config.data.mbm_dir` is {folder!r}; it must be a folder with {need} and "
      "`problems.tar.bz2` (`make mbm-data` fetches them: see ../shared/panda_mbm/README.md)."
    )
  return folder


def test_problems(config) -> list[Any]:
  """MotionBenchMaker's problems the config benchmarks: the first `planner.mbm_per_family`
  (0: all 100) of each family in `planner.mbm_families` (empty: `data.mbm_families`)."""
  from mpnet_jax.data import mbm

  families = tuple(config.planner.get("mbm_families", ()) or config.data.mbm_families)
  bad = [f for f in families if f not in mbm.FAMILIES]
  if bad:
    raise ValueError(f"config.planner.mbm_families has {bad}; expected families of {mbm.FAMILIES}.")
  problems = mbm.load_problems(mbm_dir(config), families=families, margin=config.data.margin)
  per = int(config.planner.get("mbm_per_family", 0))
  if per:
    problems = [p for p in problems if p.index <= per]
  return problems


def _has_mpnet(workdir: str) -> bool:
  """Whether `workdir` has a pre-trained ENet and PNet (else only OMPL's rows are made)."""
  from mpnet_jax.experiment import layout

  return all(layout.latest_step(workdir, s) is not None for s in ("enet", "pnet"))


def run(config, workdir: str, *, progress: bool = True) -> list[dict[str, Any]]:
  """`--mode=benchmark_planners` on a Panda config: writes `results/planners.*` with `family`.

  OMPL's baselines (`classical_baselines`), and, when the workdir has trained
  MPNet models, MPNet NR and HR with each of `config.planner.models`
  (`mpnet_baselines`) on the same problems and checker.
  """
  from mpnet_jax.experiment import layout
  from mpnet_jax.viz import reporting

  robot = panda_robot(config)
  problems = test_problems(config)
  p = config.planner
  held_out = tuple(config.data.get("held_out_families", ()) or ())
  records, curves = classical_baselines(
    problems,
    robot,
    planners=tuple(p.classical),
    budget=float(p.classical_time),
    resolution=float(p.resolution),
    seed=int(config.seed),
    rows_path=layout.results_path(workdir, "mbm_classical_rows.jsonl"),
    num_workers=int(p.get("num_workers", 1)),
    progress=progress,
    held_out=held_out,
  )
  if _has_mpnet(workdir):
    rows, mpnet_curves = mpnet_baselines(config, workdir, problems, robot, progress=progress)
    records = (
      summarise(
        rows, budget=float(p.classical_time), resolution=float(p.resolution), held_out=held_out
      )
      + records
    )
    curves = {**mpnet_curves, **curves}
  reporting.write_planner_results(workdir, records, {SPLIT: curves}, budget=float(p.classical_time))
  layout.write_json(
    layout.results_path(workdir, "planners_meta.json"), {"config": config.to_dict()}
  )
  if _has_mpnet(workdir):  # After the results: a figure never costs them.
    family_motions(workdir, robot, problems, rows)
  return records
