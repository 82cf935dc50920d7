"""Classical planners on box worlds: OMPL with an exact motion check, and float64 geometry.

Host-side NumPy (no JAX): the reference that the neural planner is measured
against, and the fallback of `planner.plan_hybrid`.

- `segments_hit` / `points_hit`: exact float64 slab tests against closed
  axis-aligned boxes (touching counts), batched in NumPy.
- `contract`: lazy states contraction of a `[n, D]` path with those checks.
- `plan_classical(name, start, goal, ...)`: one OMPL query with
  `rrt_connect`, `rrt_star`, `informed_rrt_star` or `bit_star`. States are
  valid outside the closed boxes, and motions are checked *exactly* by a
  Python `MotionValidator` (the same slab test, no discretisation), so OMPL
  never returns a path through a corner. Its time is the wall time of
  `solve`. With `cost_threshold=inf` an asymptotically optimal planner stops at
  its first solution; a finite threshold stops it once its cost is at most the
  threshold (OMPL checks the objective itself, so RRT*, which adds its solution
  only when `solve` returns, is timed correctly).

OMPL is the `ompl` package (the `data` extra); it is imported on first use.
"""

from __future__ import annotations

import functools
import math
import time
from typing import NamedTuple

import numpy as np

from mpnet_jax import worlds
from mpnet_jax.robots import Robot
from mpnet_jax.worlds import World, geometry

PLANNERS = ("rrt_connect", "rrt_star", "informed_rrt_star", "bit_star")
# Asymptotically optimal planners: they can be asked for a cost target.
OPTIMAL_PLANNERS = ("rrt_star", "informed_rrt_star", "bit_star")


def _box_corners(box_centers, box_sizes) -> tuple[np.ndarray, np.ndarray]:
  centers = np.asarray(box_centers, np.float64)
  sizes = np.asarray(box_sizes, np.float64)
  if centers.ndim != 2 or sizes.shape != centers.shape:
    raise ValueError(
      f"`box_centers` {centers.shape} and `box_sizes` {sizes.shape} must both be [K, D]."
    )
  return geometry.box_corners(np, centers, sizes)


def segments_hit(starts, ends, box_centers, box_sizes, bounds=None) -> np.ndarray:
  """Exact float64 segment / closed-box test (slab method).

  Args:
    starts: `[S, D]` segment starts.
    ends: `[S, D]` segment ends.
    box_centers: `[K, D]` box centres.
    box_sizes: `[K, D]` full side lengths.
    bounds: optional `[D, 2]` workspace bounds; a segment with an end outside
      them counts as a hit.

  Returns:
    `[S]` bool, True where a segment touches a box, has a non-finite end or
    (with `bounds`) leaves the workspace.
  """
  lo, hi = _box_corners(box_centers, box_sizes)
  a = np.asarray(starts, np.float64).reshape(-1, lo.shape[-1])
  b = np.asarray(ends, np.float64).reshape(a.shape)
  bad = ~(np.all(np.isfinite(a), axis=-1) & np.all(np.isfinite(b), axis=-1))
  if bounds is not None:
    bounds = np.asarray(bounds, np.float64)
    out = lambda p: np.any((p < bounds[:, 0]) | (p > bounds[:, 1]), axis=-1)
    with np.errstate(invalid="ignore"):
      bad = bad | out(a) | out(b)
  if a.shape[0] == 0 or lo.shape[0] == 0:
    return bad
  return np.any(geometry.slab_hits(np, a, b, lo, hi), axis=-1) | bad


def points_hit(points, box_centers, box_sizes, bounds=None) -> np.ndarray:
  """`[N]` bool: the point lies in a closed box, is not finite, or is out of `bounds`."""
  points = np.asarray(points, np.float64)
  return segments_hit(points, points, box_centers, box_sizes, bounds)


def path_cost(path) -> float:
  """Euclidean length of a `[n, D]` polyline."""
  path = np.asarray(path, np.float64)
  return float(np.linalg.norm(np.diff(path, axis=0), axis=-1).sum())


def contract(
  path, box_centers=None, box_sizes=None, bounds=None, *, segments_bad=None
) -> np.ndarray:
  """Lazy states contraction in float64: from each kept state, jump to the furthest one it sees.

  Args:
    path: `[n, D]` waypoints.
    box_centers: `[K, D]`.
    box_sizes: `[K, D]`.
    bounds: optional `[D, 2]` workspace bounds (see `segments_hit`).
    segments_bad: instead of the boxes, any host test `(starts [S, D], ends
      [S, D]) -> [S]` bool, e.g. `host_segment_test(robot, world, resolution)`.

  Returns:
    `[m, D]` with `m <= n`, the same first and last states.
  """
  if segments_bad is None:
    segments_bad = lambda a, b: segments_hit(a, b, box_centers, box_sizes, bounds)
  path = np.asarray(path, np.float64)
  n = len(path)
  keep, i = [0], 0
  while i < n - 1:
    later = np.arange(i + 2, n)
    sees = ~segments_bad(np.repeat(path[i : i + 1], len(later), 0), path[later])
    i = int(later[sees].max()) if sees.any() else i + 1
    keep.append(i)
  return path[keep]


def host_segment_test(robot: Robot, world: World, resolution: float | None = None):
  """`(starts [S, n], ends [S, n]) -> [S]` bool: `worlds.segments_collide_f64` at `resolution`."""
  return lambda a, b: worlds.segments_collide_f64(robot, world, a, b, resolution=resolution)


# ---------------------------------------------------------------------------
# OMPL.


@functools.lru_cache(maxsize=1)
def _ompl():
  try:
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou
  except ImportError as e:
    raise ImportError(
      "Classical planning needs OMPL's Python bindings; install the `data` extra: "
      "pip install 'mpnet_jax[data]' (the `ompl` package)."
    ) from e
  ou.setLogLevel(ou.LOG_NONE)
  return ob, og, ou


class ClassicalResult(NamedTuple):
  """One classical query.

  Attributes:
    path: `[n, D]` float64 from exactly start to exactly goal, or None when
      no exact solution was found (or it failed the exact re-check).
    time_s: wall time of OMPL's `solve`.
    cost: path length, or inf.
    simplify_s: wall time of OMPL's path simplification (0 when not asked).
    state_checks: calls of the state validity checker (solve and simplify).
    motion_checks: calls of the motion validator (solve and simplify).
    reason: why there is no path (`''` on success): `'start invalid'`,
      `'goal invalid'`, `'no solution'` (none within the time limit) or
      `'re-check failed'` (OMPL's path failed the float64 re-check).
  """

  path: np.ndarray | None
  time_s: float
  cost: float
  simplify_s: float = 0.0
  state_checks: int = 0
  motion_checks: int = 0
  reason: str = ""


def _box_lists(lo: np.ndarray, hi: np.ndarray) -> list[tuple[tuple[float, float], ...]]:
  # Plain Python floats: these run in OMPL's callbacks for every state and motion.
  return [tuple(zip(a.tolist(), b.tolist(), strict=True)) for a, b in zip(lo, hi, strict=True)]


def _segment_free(x: list[float], y: list[float], boxes) -> bool:
  """Exact slab test of one segment in pure Python (OMPL's motion check)."""
  for box in boxes:
    enter, leave = 0.0, 1.0
    for (low, high), a, b in zip(box, x, y, strict=True):
      d = b - a
      if d == 0.0:
        if a < low or a > high:
          break
        continue
      t1, t2 = (low - a) / d, (high - a) / d
      if t1 > t2:
        t1, t2 = t2, t1
      enter, leave = max(enter, t1), min(leave, t2)
      if enter > leave:
        break
    else:
      return False
  return True


def plan_classical(
  name: str,
  start,
  goal,
  *,
  box_centers=None,
  box_sizes=None,
  bounds=None,
  robot: Robot | None = None,
  world: World | None = None,
  resolution: float | None = None,
  time_limit: float,
  cost_threshold: float = math.inf,
  seed: int = 0,
  simplify: bool = False,
) -> ClassicalResult:
  """One OMPL query: a point among boxes (exact checks), or any robot in any world.

  Give either `box_centers`, `box_sizes` and `bounds` (a point robot among
  closed axis-aligned boxes: the state space is `bounds` widened to contain
  start and goal, and states and motions are checked *exactly* by the slab
  test in pure Python), or `robot` and `world` (the state space is the
  robot's limits; states are checked by `worlds.states_collide_f64` and
  motions by `worlds.segments_collide_f64` at `resolution`, the same check the
  neural planner makes, in float64).

  Args:
    name: one of `PLANNERS`.
    start: `[D]` start.
    goal: `[D]` goal.
    box_centers: `[K, D]` boxes.
    box_sizes: `[K, D]`.
    bounds: `[D, 2]` state-space bounds (widened to contain start and goal).
    robot: a `mpnet_jax.robots.Robot`, instead of the boxes.
    world: its `mpnet_jax.worlds.World`.
    resolution: joint-space step (max-norm) of the motion check, where the
      robot's segments are not tested exactly.
    time_limit: seconds for `solve`.
    cost_threshold: the objective's cost threshold: `inf` stops an
      asymptotically optimal planner at its first solution; a finite value
      stops it once its path is at most that long.
    seed: OMPL's global seed, set before the query.
    simplify: run OMPL's `PathSimplifier.simplifyMax` on the solution (what
      the field reports for RRT-Connect); its time is `simplify_s`.

  Returns:
    A `ClassicalResult`.

  Raises:
    ValueError: for an unknown planner or bad shapes.
  """
  if name not in PLANNERS:
    raise ValueError(f"Unknown classical planner {name!r}; expected one of {PLANNERS}.")
  if not time_limit > 0:
    raise ValueError(f"`time_limit` must be > 0 seconds, got {time_limit!r}.")
  start = np.asarray(start, np.float64)
  goal = np.asarray(goal, np.float64)
  if robot is not None:
    if world is None or box_centers is not None:
      raise ValueError("Give `robot` with `world`, or the boxes, not both.")
    if not worlds.exact_segments(robot, world):
      worlds.num_segment_states(robot, resolution)
    dim = robot.dof
    if start.shape != (dim,) or goal.shape != (dim,):
      raise ValueError(f"`start` {start.shape} and `goal` {goal.shape} must be [{dim}].")
    ends = worlds.states_collide_f64(robot, world, np.stack([start, goal]))
    if ends.any():
      return ClassicalResult(None, 0.0, math.inf, reason=_ends_reason(ends))
    low, high = np.asarray(robot.lower, np.float64), np.asarray(robot.upper, np.float64)
    valid = lambda x: not worlds.states_collide_f64(robot, world, np.asarray(x))
    motion = lambda x, y: (
      not worlds.segments_collide_f64(
        robot, world, np.asarray(x)[None], np.asarray(y)[None], resolution=resolution
      )[0]
    )
  else:
    if box_centers is None or box_sizes is None or bounds is None:
      raise ValueError("Give `box_centers`, `box_sizes` and `bounds`, or `robot` and `world`.")
    lo, hi = _box_corners(box_centers, box_sizes)
    bounds = np.asarray(bounds, np.float64)
    dim = lo.shape[-1]
    if start.shape != (dim,) or goal.shape != (dim,) or bounds.shape != (dim, 2):
      raise ValueError(
        f"`start` {start.shape}, `goal` {goal.shape} and `bounds` {bounds.shape} must be "
        f"[{dim}], [{dim}] and [{dim}, 2]."
      )
    ends = points_hit(np.stack([start, goal]), box_centers, box_sizes)
    if ends.any():
      return ClassicalResult(None, 0.0, math.inf, reason=_ends_reason(ends))
    low = np.minimum(bounds[:, 0], np.minimum(start, goal))
    high = np.maximum(bounds[:, 1], np.maximum(start, goal))
    boxes = _box_lists(lo, hi)
    valid = lambda x: _segment_free(x, x, boxes)
    motion = lambda x, y: _segment_free(x, y, boxes)
  solved = _solve(
    name, start, goal, low, high, valid, motion, time_limit, cost_threshold, seed, simplify
  )
  path, elapsed = solved.path, solved.time_s
  counts = dict(
    simplify_s=solved.simplify_s,
    state_checks=solved.state_checks,
    motion_checks=solved.motion_checks,
  )
  if path is None:
    return ClassicalResult(None, elapsed, math.inf, reason="no solution", **counts)
  if robot is not None:
    hit = worlds.segments_collide_f64(robot, world, path[:-1], path[1:], resolution=resolution)
  else:
    hit = segments_hit(path[:-1], path[1:], box_centers, box_sizes)
  if hit.any():
    return ClassicalResult(None, elapsed, math.inf, reason="re-check failed", **counts)
  return ClassicalResult(path, elapsed, path_cost(path), **counts)


def _ends_reason(invalid: np.ndarray) -> str:
  return (
    "start and goal invalid"
    if invalid.all()
    else ("start invalid" if invalid[0] else "goal invalid")
  )


def _solve(
  name, start, goal, low, high, valid, motion, time_limit, cost_threshold, seed, simplify=False
) -> ClassicalResult:
  """OMPL's `solve` on a real vector space `[low, high]` with Python state and motion checks.

  Returns:
    A `ClassicalResult` whose path (`[n, D]` float64 from exactly start to
    exactly goal, or None) is not yet re-checked, and whose cost is unset.
  """
  ob, og, ou = _ompl()
  dim = len(start)
  ou.RNG.setSeed(int(seed) % (2**31 - 2) + 1)
  space = ob.RealVectorStateSpace(dim)
  rv = ob.RealVectorBounds(dim)
  for d in range(dim):
    rv.setLow(d, float(low[d]))
    rv.setHigh(d, float(high[d]))
  space.setBounds(rv)
  si = ob.SpaceInformation(space)
  axes = range(dim)

  calls = [0, 0]  # state checks, motion checks

  class Motion(ob.MotionValidator):
    def checkMotion(self, s1, s2, *rest):  # noqa: N802 (OMPL's name)
      calls[1] += 1
      return motion([s1[d] for d in axes], [s2[d] for d in axes])

  def state_valid(state) -> bool:
    calls[0] += 1
    return valid([state[d] for d in axes])

  si.setStateValidityChecker(state_valid)
  checker = Motion(si)
  si.setMotionValidator(checker)
  si.setup()
  pdef = ob.ProblemDefinition(si)
  s, g = si.allocState(), si.allocState()
  for d in axes:
    s[d], g[d] = float(start[d]), float(goal[d])
  pdef.setStartAndGoalStates(s, g)
  objective = ob.PathLengthOptimizationObjective(si)
  objective.setCostThreshold(ob.Cost(float(cost_threshold)))
  pdef.setOptimizationObjective(objective)
  planner = {
    "rrt_connect": og.RRTConnect,
    "rrt_star": og.RRTstar,
    "informed_rrt_star": og.InformedRRTstar,
    "bit_star": og.BITstar,
  }[name](si)
  planner.setProblemDefinition(pdef)
  planner.setup()
  t0 = time.perf_counter()
  planner.solve(float(time_limit))
  elapsed = time.perf_counter() - t0
  if not pdef.hasExactSolution():
    return ClassicalResult(None, elapsed, math.inf, 0.0, calls[0], calls[1])
  solution = pdef.getSolutionPath()
  simplify_s = 0.0
  if simplify:
    t0 = time.perf_counter()
    og.PathSimplifier(si).simplifyMax(solution)
    simplify_s = time.perf_counter() - t0
  states = solution.getStates()
  path = np.array([[st[d] for d in axes] for st in states], np.float64)
  path[0], path[-1] = start, goal
  return ClassicalResult(path, elapsed, math.inf, simplify_s, calls[0], calls[1])
