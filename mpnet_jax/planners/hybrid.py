"""MPNet's hybrid planner (host side): neural `plan`, then OMPL on each segment left colliding.

Runs on the host and returns NumPy arrays; every check here is the float64
one of `mpnet_jax.planners.classical`.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np

from mpnet_jax import worlds
from mpnet_jax.core import _checks
from mpnet_jax.planners import classical
from mpnet_jax.planners.neural import ApplyFn, Plan, box_checker, plan, robot_checker
from mpnet_jax.robots import Robot
from mpnet_jax.worlds import World


def plan_hybrid(
  apply_fn: ApplyFn,
  params: Any,
  encoding: jax.typing.ArrayLike,
  start: jax.typing.ArrayLike,
  goal: jax.typing.ArrayLike,
  *,
  box_centers: jax.typing.ArrayLike | None = None,
  box_sizes: jax.typing.ArrayLike | None = None,
  bounds: jax.typing.ArrayLike | None = None,
  robot: Robot | None = None,
  world: World | None = None,
  resolution: float | None = None,
  rng: jax.Array | None,
  fallback: str = "rrt_connect",
  fallback_time: float = 1.0,
  neural: Plan | None = None,
  seed: int = 0,
  **options,
) -> Plan:
  """MPNet's hybrid planner: `plan`, then OMPL on each segment left in collision.

  Runs on the host and returns NumPy arrays. After the neural plan, every
  segment between consecutive real waypoints that collides (exact check, in
  float64) is given to the classical planner `fallback` with `fallback_time`
  seconds; its states are spliced in, then lazy states contraction and the
  final exact check run again in float64.

  Args:
    apply_fn, params, encoding, start, goal, rng: as in `plan`.
    box_centers: `[K, D]` boxes (the exact checker of both stages).
    box_sizes: `[K, D]`.
    bounds: `[D, 2]` workspace bounds: every state must lie inside them (a
      state outside counts as colliding), and they are the classical
      planner's state space.
    robot: instead of the boxes, any `mpnet_jax.robots.Robot`; its limits
      play the part of `bounds`.
    world: its `mpnet_jax.worlds.World`.
    resolution: the joint-space step of the robot's segment checks (neural
      and classical alike; see `mpnet_jax.worlds.segment_collides`).
    fallback: `'rrt_connect'`, `'rrt_star'`, `'informed_rrt_star'` or
      `'bit_star'`.
    fallback_time: seconds per segment for the classical planner.
    neural: an already computed `plan` for this query (for example one row of
      `plan_queries`), so only the fallback runs.
    seed: OMPL's seed for the first fallback (each later one adds 1).
    **options: `plan`'s keyword options.

  Returns:
    A `Plan` of NumPy arrays; `points` may be longer than `plan`'s buffer.
    Its `num_state_checks` and `num_motion_checks` are the neural plan's,
    plus every state and segment checked here in float64 (the dropped
    states, the segments' flags, LSC, the final ends), plus the checks of
    each OMPL fallback (`ClassicalResult.state_checks`, `motion_checks`).
  """
  _checks.check_rank("start", start, 1)
  _checks.check_rank("goal", goal, 1)
  _checks.check_finite("start", start)
  _checks.check_finite("goal", goal)
  if robot is None:
    if box_centers is None or box_sizes is None or bounds is None:
      raise ValueError("Give `box_centers`, `box_sizes` and `bounds`, or `robot` and `world`.")
    _checks.check_rank("box_centers", box_centers, 2)
    dim = np.shape(box_centers)[-1]
    if np.shape(start) != (dim,) or np.shape(goal) != (dim,) or np.shape(bounds) != (dim, 2):
      raise ValueError(
        f"`start` {np.shape(start)}, `goal` {np.shape(goal)} and `bounds` {np.shape(bounds)} "
        f"must be [{dim}], [{dim}] and [{dim}, 2] for {dim}-dimensional boxes."
      )
    centers = np.asarray(box_centers, np.float64)
    sizes = np.asarray(box_sizes, np.float64)
    bounds = np.asarray(bounds, np.float64)
    checker = box_checker(centers, sizes)
    geometry = dict(box_centers=centers, box_sizes=sizes, bounds=bounds)
    segments_test = lambda a, b: classical.segments_hit(a, b, centers, sizes, bounds)
    points_test = lambda p: classical.points_hit(p, centers, sizes, bounds)
  else:
    if world is None or box_centers is not None:
      raise ValueError("Give `robot` with `world`, or the boxes, not both.")
    dim = robot.dof
    if np.shape(start) != (dim,) or np.shape(goal) != (dim,):
      raise ValueError(f"`start` {np.shape(start)} and `goal` {np.shape(goal)} must be [{dim}].")
    checker = robot_checker(robot, world, resolution=resolution)
    geometry = dict(robot=robot, world=world, resolution=resolution)
    segments_test = classical.host_segment_test(robot, world, resolution)
    points_test = lambda p: worlds.states_collide_f64(robot, world, p)
  if fallback not in classical.PLANNERS:
    raise ValueError(f"Unknown fallback {fallback!r}; expected one of {classical.PLANNERS}.")
  if not fallback_time > 0:
    raise ValueError(f"`fallback_time` must be > 0 seconds, got {fallback_time!r}.")
  start64, goal64 = np.asarray(start, np.float64), np.asarray(goal, np.float64)
  checks = [0, 0]  # The state and segment checks made here and by OMPL.

  def points_bad(p):
    checks[0] += len(p)
    return points_test(p)

  def segments_bad(a, b):
    checks[1] += len(a)
    return segments_test(a, b)

  if neural is None:
    neural = plan(
      apply_fn,
      params,
      encoding,
      start,
      goal,
      segment_collides=checker,
      rng=rng,
      bounds=bounds,
      **options,
    )
  neural = jax.device_get(neural)
  n = int(np.sum(neural.mask))
  path = np.array(neural.points[:n], np.float64)  # A copy: the caller's plan is not changed.
  path[0], path[-1] = start64, goal64
  # States in collision in float64 (or outside the workspace) are dropped
  # first, as MPNet's replanning does, so that a state the float32 check let
  # through does not spoil both of its segments.
  keep = np.ones(n, bool)
  keep[1:-1] = ~points_bad(path[1:-1])
  path = path[keep]
  n = len(path)
  hits = segments_bad(path[:-1], path[1:])
  fallbacks = 0

  def classical_path(a, b):
    nonlocal fallbacks
    fallbacks += 1
    found = classical.plan_classical(
      fallback,
      a,
      b,
      **geometry,
      time_limit=fallback_time,
      seed=seed + fallbacks - 1,
    )
    checks[0] += found.state_checks
    checks[1] += found.motion_checks
    return found.path

  if hits.any():
    pieces = [path[:1]]
    for k in range(n - 1):
      found = classical_path(path[k], path[k + 1]) if hits[k] else None
      if found is not None:
        pieces.append(found[1:-1])
      pieces.append(path[k + 1][None])
    path = classical.contract(np.concatenate(pieces), segments_bad=segments_bad)
    hits = segments_bad(path[:-1], path[1:])
  if hits.any():
    # Some segment's classical plan failed (its ends are neural states OMPL
    # could not join in time): plan the whole query classically instead.
    found = classical_path(start64, goal64)
    if found is not None:
      path = classical.contract(found, segments_bad=segments_bad)
      hits = segments_bad(path[:-1], path[1:])
  inside = points_bad(path[[0, -1]])
  width = max(len(neural.mask), len(path))
  points = np.broadcast_to(goal64, (width, path.shape[1])).copy()
  points[: len(path)] = path
  free = np.zeros(width, bool)
  free[: len(path) - 1] = ~hits
  return Plan(
    points=points,
    mask=np.arange(width) < len(path),
    success=np.asarray(not hits.any() and not inside.any() and np.all(np.isfinite(path))),
    free=free,
    num_replans=np.asarray(neural.num_replans),
    num_calls=np.asarray(neural.num_calls),
    num_fallbacks=np.asarray(fallbacks, np.int32),
    num_state_checks=np.asarray(neural.num_state_checks + checks[0], np.int32),
    num_motion_checks=np.asarray(neural.num_motion_checks + checks[1], np.int32),
  )
