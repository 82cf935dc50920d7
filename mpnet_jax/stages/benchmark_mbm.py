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
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from mpnet_jax.data import generation
from mpnet_jax.planners import classical
from mpnet_jax.robots import Robot
from mpnet_jax.runtime import watchdog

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


def summarise(rows: Sequence[dict[str, Any]], *, budget: float, resolution: float) -> list[dict]:
  """One record per planner and family, and per planner over all (`family='all'`)."""
  records = []
  for planner in dict.fromkeys(r["planner"] for r in rows):
    mine = [r for r in rows if r["planner"] == planner]
    families = sorted({r["family"] for r in mine})
    for family in [*families, "all"]:
      group = [r for r in mine if family in ("all", r["family"])]
      valid = [r for r in group if r["valid"]]
      solved = [r for r in valid if r["ok"]]
      records.append(
        {
          "planner": planner,
          "model": "simplified" if planner == "rrt_connect" else "first solution",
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
          "state_checks_mean": float(np.mean([r["state_checks"] for r in valid]))
          if valid
          else math.nan,
          "motion_checks_mean": float(np.mean([r["motion_checks"] for r in valid]))
          if valid
          else math.nan,
          "invalid": [
            f"{r['family']} {r['index']}: {r['reason']}" for r in group if not r["valid"]
          ],
          "checker": "panda spheres, float64",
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
  bar = tqdm(total=len(todo), desc="OMPL on MotionBenchMaker", disable=not progress, unit="query")
  finished: list[str] = []
  with open(rows_path, "a") as out:

    def keep(row):
      row["settings"] = settings
      out.write(json.dumps(row) + "\n")
      out.flush()
      done[row["key"]] = row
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
  return summarise(rows, budget=budget, resolution=resolution), curves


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
  (0: all 100) of each family in `data.mbm_families`."""
  from mpnet_jax.data import mbm

  families = tuple(config.data.mbm_families)
  problems = mbm.load_problems(mbm_dir(config), families=families, margin=config.data.margin)
  per = int(config.planner.get("mbm_per_family", 0))
  if per:
    problems = [p for p in problems if p.index <= per]
  return problems


def run(config, workdir: str, *, progress: bool = True) -> list[dict[str, Any]]:
  """`--mode=benchmark_planners` on a Panda config: writes `results/planners.*` with `family`."""
  from mpnet_jax.experiment import layout
  from mpnet_jax.viz import reporting

  robot = panda_robot(config)
  problems = test_problems(config)
  p = config.planner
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
  )
  reporting.write_planner_results(workdir, records, {SPLIT: curves}, budget=float(p.classical_time))
  layout.write_json(
    layout.results_path(workdir, "planners_meta.json"), {"config": config.to_dict()}
  )
  return records
