"""Expert planners that produce the training paths.

Three experts share one interface, `expert.plan(starts [Q, D], goals [Q, D])`,
which returns one `[W, D]` float64 path per query (the start and the goal
exactly as given, as its first and last rows) or None where no path was found:

- `VisibilityExpert` (2D): the exact shortest path on the visibility graph of
  the box corners. Milliseconds a path.
- `RoadmapExpert` (2D and 3D): a PRM*-style multi-query roadmap built once per
  environment, answered through all-pairs shortest paths and then shortcut.
- `RRTStarExpert` (2D and 3D): OMPL's RRT* (the `ompl` package, the `data`
  extra) with an iteration or time budget, then OMPL's path simplification.

Every returned path has been checked exactly, segment by segment, against the
closed boxes inflated by `clearance` with `mpnet_jax.core.metrics.segments_in_collision`;
a path that fails this check is returned as None.

**Margins.** The exact check treats boxes as closed, so a path that grazes a
corner or runs along a face collides. The planners therefore keep an internal
`margin` on top of `clearance`: the visibility graph's nodes are corners of
boxes inflated by `clearance + 2 * margin` and its edges are checked against
boxes inflated by `clearance + margin`; the roadmap and RRT* check states and
motions against boxes inflated by `clearance + margin`. Starts and goals must
lie outside the boxes inflated by `clearance + margin` (inside an obstacle or
outside the bounds raises ValueError); `Environment.sample_free(rng, n,
clearance + 2 * margin)` samples such queries.
"""

from __future__ import annotations

import inspect
import math
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from mpnet_jax.data import environments
from mpnet_jax.data.geometry import check_queries, paths_collide, segments_hit

EXPERTS = ("visibility", "roadmap", "rrt_star")
DEFAULT_MARGIN = 1e-3
DEFAULT_RRT_MARGIN = 3e-2


def _scipy():
  try:
    import scipy.sparse
    import scipy.sparse.csgraph
    import scipy.spatial
  except ImportError as e:  # pragma: no cover - scipy ships with the extras.
    raise ImportError(
      "The visibility and roadmap experts need scipy; install the `data` extra: "
      "pip install 'mpnet_jax[data]'."
    ) from e
  return scipy


def _walk(predecessors: np.ndarray, a: int, b: int) -> list[int]:
  """Node sequence a..b from an all-pairs predecessor matrix."""
  seq = [b]
  while seq[-1] != a:
    seq.append(int(predecessors[a, seq[-1]]))
  return seq[::-1]


class _GraphExpert:
  """Shared query logic for experts with a fixed node set and all-pairs paths.

  Subclasses set `env`, `clearance`, `margin`, `nodes [N, D]`, `dist [N, N]`,
  `pred [N, N]` and implement `_candidates(points) -> [Q, C]` node indices
  to try connecting each query point to.
  """

  env: environments.Environment
  clearance: float
  margin: float
  nodes: np.ndarray
  dist: np.ndarray
  pred: np.ndarray

  @property
  def check_sizes(self) -> np.ndarray:
    """Box sizes used for the planner's internal checks."""
    return self.env.box_sizes + 2 * (self.clearance + self.margin)

  def _candidates(self, points: np.ndarray) -> np.ndarray:
    raise NotImplementedError

  def _connect(self, points: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """`[Q, C]` distances from points to candidate nodes (inf if blocked)."""
    ends = self.nodes[cand]  # [Q, C, D]
    begins = np.broadcast_to(points[:, None, :], ends.shape)
    hits = segments_hit(
      begins.reshape(-1, self.env.dim),
      ends.reshape(-1, self.env.dim),
      self.env.box_centers,
      self.check_sizes,
    ).reshape(cand.shape)
    dist = np.linalg.norm(ends - points[:, None, :], axis=-1)
    return np.where(hits, np.inf, dist)

  def _raw_plan(self, starts: np.ndarray, goals: np.ndarray) -> list[np.ndarray | None]:
    """Graph paths for validated queries, before shortcutting."""
    num = starts.shape[0]
    if num == 0:
      return []
    direct = ~segments_hit(starts, goals, self.env.box_centers, self.check_sizes)
    out: list[np.ndarray | None] = [None] * num
    if len(self.nodes):
      cand_s = self._candidates(starts)
      cand_g = self._candidates(goals)
      ds = self._connect(starts, cand_s)
      dg = self._connect(goals, cand_g)
    for q in range(num):
      if direct[q]:
        out[q] = np.stack([starts[q], goals[q]])
        continue
      if not len(self.nodes):
        continue
      total = ds[q][:, None] + self.dist[np.ix_(cand_s[q], cand_g[q])] + dg[q][None, :]
      flat = int(np.argmin(total))
      if not np.isfinite(total.flat[flat]):
        continue
      i, j = np.unravel_index(flat, total.shape)
      seq = _walk(self.pred, int(cand_s[q][i]), int(cand_g[q][j]))
      out[q] = np.concatenate([starts[q][None], self.nodes[seq], goals[q][None]])
    return out

  def _validated(self, paths: list[np.ndarray | None]) -> list[np.ndarray | None]:
    """Replaces paths that fail the exact check against the clearance boxes by None."""
    idx = [q for q, p in enumerate(paths) if p is not None]
    bad = paths_collide(
      [paths[q] for q in idx], self.env.box_centers, self.env.box_sizes + 2 * self.clearance
    )
    for q, b in zip(idx, bad, strict=True):
      if b:
        paths[q] = None
    return paths


class VisibilityExpert(_GraphExpert):
  """Exact shortest paths on the visibility graph of the (inflated) boxes (2D).

  The graph's nodes are the corners of the boxes inflated by
  `clearance + 2 * margin` that lie inside the bounds and outside every
  box inflated by `clearance + margin`; two nodes are joined when the segment
  between them misses all boxes inflated by `clearance + margin`. All-pairs
  shortest paths between corners are computed once; a query joins its start
  and goal to every visible corner and takes the best combination, or the
  straight segment when it is free. The result is the shortest collision-free
  path around the boxes inflated by `clearance`, up to O(margin).
  """

  def __init__(
    self, env: environments.Environment, *, clearance: float = 0.0, margin: float = DEFAULT_MARGIN
  ):
    """Builds the corner graph.

    Args:
      env: A 2D environment.
      clearance: Margin to keep from every box.
      margin: Internal numerical margin (see the module docstring).

    Raises:
      ValueError: if `env` is not 2D or a margin is negative.
    """
    if env.dim != 2:
      raise ValueError(
        f"The visibility expert is 2D only; environment {env.name} has dim {env.dim}."
      )
    if clearance < 0 or margin <= 0:
      raise ValueError(f"Need clearance >= 0 and margin > 0, got {clearance} and {margin}.")
    scipy = _scipy()
    self.env, self.clearance, self.margin = env, float(clearance), float(margin)
    half = env.box_sizes / 2 + clearance + 2 * margin
    signs = np.array([[-1, -1], [-1, 1], [1, -1], [1, 1]], np.float64)
    corners = (env.box_centers[:, None, :] + signs[None] * half[:, None, :]).reshape(-1, 2)
    keep = env.in_bounds(corners) & ~env.in_collision(corners, clearance + margin)
    self.nodes = corners[keep]
    n = len(self.nodes)
    i, j = np.triu_indices(n, k=1)
    free = ~segments_hit(self.nodes[i], self.nodes[j], env.box_centers, self.check_sizes)
    i, j = i[free], j[free]
    w = np.linalg.norm(self.nodes[i] - self.nodes[j], axis=-1)
    graph = scipy.sparse.coo_matrix((w, (i, j)), shape=(n, n)).tocsr()
    self.dist, self.pred = scipy.sparse.csgraph.shortest_path(
      graph, method="D", directed=False, return_predecessors=True
    )

  def _candidates(self, points: np.ndarray) -> np.ndarray:
    return np.broadcast_to(np.arange(len(self.nodes)), (len(points), len(self.nodes)))

  def plan(self, starts: np.ndarray, goals: np.ndarray) -> list[np.ndarray | None]:
    """Shortest paths for Q queries.

    Args:
      starts: `[Q, 2]` starts (or one `[2]` start).
      goals: `[Q, 2]` goals.

    Returns:
      Q paths `[W, 2]` float64 from start to goal, or None where the goal is
      unreachable.

    Raises:
      ValueError: for a start or goal out of bounds or too close to a box.
    """
    starts, goals = check_queries(self.env, starts, goals, self.clearance + self.margin)
    return self._validated(self._raw_plan(starts, goals))


def shortcut_paths(
  paths: Sequence[np.ndarray],
  box_centers: np.ndarray,
  box_sizes: np.ndarray,
  *,
  passes: int = 2,
  max_points: int = 48,
  vertex_penalty: float = 1e-2,
) -> list[np.ndarray]:
  """Shortens collision-free polylines by optimal shortcutting.

  Each pass subdivides every path into at most `max_points` points evenly
  spaced along it (keeping its corners), tests all pairs of points for
  visibility in one batched exact segment test, and keeps the shortest chain
  of visible pairs from the first to the last point (a shortest path in the
  DAG of the path's points). A last pass without subdivision drops waypoints
  that shorten the path by less than `vertex_penalty` each, so nearly
  collinear points do not pile up. The result is at most
  `vertex_penalty * W` longer than the shortest of its passes, and stays
  collision-free against the given boxes.

  Args:
    paths: Q arrays `[W_q, D]`, each collision-free against the boxes.
    box_centers: `[K, D]` box centres.
    box_sizes: `[K, D]` full sizes of the boxes to avoid (already inflated).
    passes: Number of passes.
    max_points: Points per path per pass.
    vertex_penalty: Length traded for one waypoint less in the last pass; 0
      skips that pass.

  Returns:
    Q shortened paths; first and last points are unchanged.
  """
  paths = [np.asarray(p, np.float64) for p in paths]
  for _ in range(passes):
    dense = [_subdivide(p, max_points) for p in paths]
    starts, ends, spans = [], [], []
    for p in dense:
      i, j = np.triu_indices(len(p), k=1)
      starts.append(p[i])
      ends.append(p[j])
      spans.append(len(i))
    if not dense:
      return []
    hits = segments_hit(np.concatenate(starts), np.concatenate(ends), box_centers, box_sizes)
    offsets = np.concatenate([[0], np.cumsum(spans)])
    paths = [_dag_shortest(p, hits[offsets[q] : offsets[q + 1]]) for q, p in enumerate(dense)]
  if vertex_penalty > 0 and paths:
    starts, ends, spans = [], [], []
    for p in paths:
      i, j = np.triu_indices(len(p), k=1)
      starts.append(p[i])
      ends.append(p[j])
      spans.append(len(i))
    hits = segments_hit(np.concatenate(starts), np.concatenate(ends), box_centers, box_sizes)
    offsets = np.concatenate([[0], np.cumsum(spans)])
    paths = [
      _dag_shortest(p, hits[offsets[q] : offsets[q + 1]], vertex_penalty)
      for q, p in enumerate(paths)
    ]
  return paths


def _subdivide(path: np.ndarray, max_points: int) -> np.ndarray:
  """Adds points along the segments so that the path has <= max_points points."""
  if len(path) >= max_points or len(path) < 2:
    return path
  seg = np.linalg.norm(np.diff(path, axis=0), axis=-1)
  total = seg.sum()
  if total == 0:
    return path
  extra = max_points - len(path)
  pieces = 1 + np.floor(extra * seg / total).astype(int)
  out = [path[:1]]
  for k in range(len(seg)):
    t = np.arange(1, pieces[k] + 1)[:, None] / pieces[k]
    out.append(path[k] + t * (path[k + 1] - path[k]))
  out = np.concatenate(out)
  out[-1] = path[-1]
  return out


def _dag_shortest(points: np.ndarray, hits: np.ndarray, penalty: float = 1e-9) -> np.ndarray:
  """Shortest chain 0 -> n-1 through visible pairs i < j of `points`.

  Each edge costs its length plus `penalty` (a tiny default prefers fewer
  points among equal lengths).
  """
  n = len(points)
  if n <= 2:
    return points
  i, j = np.triu_indices(n, k=1)
  w = np.full((n, n), np.inf)
  w[i, j] = np.where(hits, np.inf, np.linalg.norm(points[i] - points[j], axis=-1) + penalty)
  # Consecutive points always connect: the input path is collision-free.
  k = np.arange(n - 1)
  w[k, k + 1] = np.minimum(
    w[k, k + 1], np.linalg.norm(points[k + 1] - points[k], axis=-1) + penalty
  )
  best = np.full(n, np.inf)
  best[0] = 0.0
  parent = np.zeros(n, int)
  for m in range(1, n):
    cost = best[:m] + w[:m, m]
    parent[m] = int(np.argmin(cost))
    best[m] = cost[parent[m]]
  seq = [n - 1]
  while seq[-1] != 0:
    seq.append(parent[seq[-1]])
  return points[seq[::-1]]


class RoadmapExpert(_GraphExpert):
  """PRM*-style multi-query roadmap, built once per environment (2D and 3D).

  `num_nodes` nodes are sampled uniformly outside the boxes inflated by
  `clearance + margin`. Each is joined to its `k` nearest neighbours
  (PRM*'s `k = ceil(e (1 + 1/D) log N)` by default) where the segment is free.
  All-pairs shortest paths are computed once (scipy Dijkstra). A query joins
  its start and goal to their `connect_k` nearest visible nodes, takes the
  best combination (or the straight segment when free), and shortcuts it
  with `shortcut_paths`.
  """

  def __init__(
    self,
    env: environments.Environment,
    *,
    num_nodes: int = 1000,
    k: int = 0,
    connect_k: int = 0,
    clearance: float = 0.0,
    margin: float = DEFAULT_MARGIN,
    shortcut_passes: int = 2,
    seed: int | np.random.SeedSequence | np.random.Generator = 0,
  ):
    """Builds the roadmap.

    Args:
      env: The environment.
      num_nodes: Roadmap size N.
      k: Neighbours per node; 0 picks PRM*'s value.
      connect_k: Nearest nodes tried for a start or goal; 0 picks `2 * k`.
      clearance: Margin to keep from every box.
      margin: Internal numerical margin (see the module docstring).
      shortcut_passes: Passes of `shortcut_paths` (0 disables shortcutting).
      seed: Seed of the node samples.

    Raises:
      ValueError: for a non-positive `num_nodes` or negative margins.
    """
    if num_nodes < 2:
      raise ValueError(f"`num_nodes` must be >= 2, got {num_nodes}.")
    if clearance < 0 or margin <= 0:
      raise ValueError(f"Need clearance >= 0 and margin > 0, got {clearance} and {margin}.")
    scipy = _scipy()
    self.env, self.clearance, self.margin = env, float(clearance), float(margin)
    self.shortcut_passes = int(shortcut_passes)
    dim = env.dim
    if k <= 0:
      k = math.ceil(math.e * (1 + 1 / dim) * math.log(num_nodes))
    self.k = min(int(k), num_nodes - 1)
    self.connect_k = min(int(connect_k) if connect_k > 0 else 2 * self.k, num_nodes)
    rng = environments._as_generator(seed)
    self.nodes = env.sample_free(rng, num_nodes, clearance + 2 * margin)
    self.tree = scipy.spatial.cKDTree(self.nodes)
    _, nbr = self.tree.query(self.nodes, self.k + 1)
    i = np.repeat(np.arange(num_nodes), self.k)
    j = nbr[:, 1:].reshape(-1)
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    pairs = np.unique(np.stack([lo, hi], axis=1), axis=0)
    free = ~segments_hit(
      self.nodes[pairs[:, 0]], self.nodes[pairs[:, 1]], env.box_centers, self.check_sizes
    )
    pairs = pairs[free]
    w = np.linalg.norm(self.nodes[pairs[:, 0]] - self.nodes[pairs[:, 1]], axis=-1)
    graph = scipy.sparse.coo_matrix(
      (w, (pairs[:, 0], pairs[:, 1])), shape=(num_nodes, num_nodes)
    ).tocsr()
    self.num_edges = len(pairs)
    self.dist, self.pred = scipy.sparse.csgraph.shortest_path(
      graph, method="D", directed=False, return_predecessors=True
    )

  def _candidates(self, points: np.ndarray) -> np.ndarray:
    _, idx = self.tree.query(points, self.connect_k)
    return np.asarray(idx).reshape(len(points), -1)

  def plan(self, starts: np.ndarray, goals: np.ndarray) -> list[np.ndarray | None]:
    """Roadmap paths, shortcut, for Q queries.

    Args:
      starts: `[Q, D]` starts (or one `[D]` start).
      goals: `[Q, D]` goals.

    Returns:
      Q paths `[W, D]` float64 from start to goal, or None where the roadmap
      cannot connect them.

    Raises:
      ValueError: for a start or goal out of bounds or too close to a box.
    """
    starts, goals = check_queries(self.env, starts, goals, self.clearance + self.margin)
    raw = self._raw_plan(starts, goals)
    if self.shortcut_passes > 0:
      idx = [q for q, p in enumerate(raw) if p is not None and len(p) > 2]
      short = shortcut_paths(
        [raw[q] for q in idx], self.env.box_centers, self.check_sizes, passes=self.shortcut_passes
      )
      for q, p in zip(idx, short, strict=True):
        raw[q] = p
    return self._validated(raw)


def _import_ompl():
  try:
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou
  except ImportError as e:
    raise ImportError(
      "The rrt_star expert needs OMPL's Python bindings; install the `data` extra: "
      "pip install 'mpnet_jax[data]' (the `ompl` package)."
    ) from e
  return ob, og, ou


class RRTStarExpert:
  """OMPL's RRT* with path simplification, as MPNet's expert (2D and 3D).

  Each query builds a fresh `SimpleSetup` over a `RealVectorStateSpace` with
  the environment's bounds, a NumPy state validity check against the boxes
  inflated by `clearance + margin`, and a motion-check resolution of
  `2 * margin` workspace units (so a motion that touches a clearance box
  always has a checked state inside the inflated one). RRT* runs for
  `max_iterations` iterations (deterministic) and/or `time_limit` seconds
  (not deterministic), then OMPL's `PathSimplifier.simplifyMax` shortens the
  path. OMPL's global seed is reset from `(seed, query index)` before each
  query, so results depend only on those.
  """

  def __init__(
    self,
    env: environments.Environment,
    *,
    max_iterations: int = 5000,
    time_limit: float = 0.0,
    planner_range: float = 0.0,
    goal_bias: float = 0.05,
    simplify: bool = True,
    clearance: float = 0.0,
    margin: float = DEFAULT_RRT_MARGIN,
    seed: int = 0,
  ):
    """Configures the planner.

    Args:
      env: The environment.
      max_iterations: RRT* iterations per query; 0 means no iteration limit.
      time_limit: Seconds per query; 0 means no time limit. At least one of
        the two budgets must be positive.
      planner_range: RRT*'s maximum extension length; 0 keeps OMPL's default
        (20% of the workspace diagonal).
      goal_bias: Probability of sampling the goal.
      simplify: Whether to run OMPL's path simplification.
      clearance: Margin to keep from every box.
      margin: Internal margin and motion-check resolution (workspace units).
      seed: Base seed; query q uses a seed derived from `(seed, q)`.

    Raises:
      ImportError: if `ompl` is not installed.
      ValueError: if both budgets are zero or a margin is not positive.
    """
    self._ompl = _import_ompl()
    if max_iterations <= 0 and time_limit <= 0:
      raise ValueError("RRT* needs `max_iterations` > 0 or `time_limit` > 0; both are 0.")
    if clearance < 0 or margin <= 0:
      raise ValueError(f"Need clearance >= 0 and margin > 0, got {clearance} and {margin}.")
    self.env, self.clearance, self.margin = env, float(clearance), float(margin)
    self.max_iterations, self.time_limit = int(max_iterations), float(time_limit)
    self.planner_range, self.goal_bias = float(planner_range), float(goal_bias)
    self.simplify, self.seed = bool(simplify), int(seed)
    self._num_queries = 0

  def _query_seed(self, q: int) -> int:
    state = np.random.SeedSequence([self.seed, q]).generate_state(1)[0]
    return int(state % (2**31 - 2)) + 1

  def _solve(self, start: np.ndarray, goal: np.ndarray, seed: int) -> np.ndarray | None:
    ob, og, ou = self._ompl
    env, dim = self.env, self.env.dim
    ou.RNG.setSeed(seed)
    space = ob.RealVectorStateSpace(dim)
    bounds = ob.RealVectorBounds(dim)
    for d in range(dim):
      bounds.setLow(d, float(env.bounds[d, 0]))
      bounds.setHigh(d, float(env.bounds[d, 1]))
    space.setBounds(bounds)
    setup = og.SimpleSetup(space)
    half = env.box_sizes / 2 + self.clearance + self.margin
    # Plain Python floats: this callback runs for every checked state.
    boxes = [
      tuple(zip(lo.tolist(), hi.tolist(), strict=True))
      for lo, hi in zip(env.box_centers - half, env.box_centers + half, strict=True)
    ]
    axes = range(dim)

    def valid(state) -> bool:
      x = [state[d] for d in axes]
      for box in boxes:
        for d in axes:
          if not box[d][0] <= x[d] <= box[d][1]:
            break
        else:
          return False
      return True

    setup.setStateValidityChecker(valid)
    si = setup.getSpaceInformation()
    # A motion that touches a clearance box crosses the margin shell along a
    # chord of length >= 2 sqrt(2) margin, so checks every 2 margin catch it.
    si.setStateValidityCheckingResolution(2 * self.margin / space.getMaximumExtent())
    s, g = si.allocState(), si.allocState()
    for d in range(dim):
      s[d], g[d] = float(start[d]), float(goal[d])
    setup.setStartAndGoalStates(s, g)
    setup.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
    planner = og.RRTstar(si)
    planner.setGoalBias(self.goal_bias)
    if self.planner_range > 0:
      planner.setRange(self.planner_range)
    setup.setPlanner(planner)
    count = [0]
    deadline = time.monotonic() + self.time_limit if self.time_limit > 0 else math.inf

    def done() -> bool:
      count[0] += 1
      over = self.max_iterations > 0 and count[0] > self.max_iterations
      return over or time.monotonic() > deadline

    setup.solve(ob.PlannerTerminationCondition(done))
    if not setup.haveExactSolutionPath():
      return None
    path = setup.getSolutionPath()
    if self.simplify:
      og.PathSimplifier(si).simplifyMax(path)
    points = np.array([[st[d] for d in range(dim)] for st in path.getStates()], np.float64)
    points[0], points[-1] = start, goal
    return points

  def plan(self, starts: np.ndarray, goals: np.ndarray) -> list[np.ndarray | None]:
    """RRT* paths for Q queries, one after another.

    Query q of this expert's lifetime (counting across calls) uses the seed
    derived from `(seed, q)`.

    Args:
      starts: `[Q, D]` starts (or one `[D]` start).
      goals: `[Q, D]` goals.

    Returns:
      Q paths `[W, D]` float64 from start to goal, or None where RRT* found no
      exact solution within its budget.

    Raises:
      ValueError: for a start or goal out of bounds or too close to a box.
    """
    starts, goals = check_queries(self.env, starts, goals, self.clearance + self.margin)
    _, _, ou = self._ompl
    level = ou.getLogLevel()
    ou.setLogLevel(ou.LOG_NONE)
    try:
      out = []
      for q in range(len(starts)):
        out.append(self._solve(starts[q], goals[q], self._query_seed(self._num_queries)))
        self._num_queries += 1
    finally:
      ou.setLogLevel(level)
    idx = [q for q, p in enumerate(out) if p is not None]
    bad = paths_collide(
      [out[q] for q in idx], self.env.box_centers, self.env.box_sizes + 2 * self.clearance
    )
    for q, b in zip(idx, bad, strict=True):
      if b:
        out[q] = None
    return out


def make_expert(
  name: str,
  env: environments.Environment,
  *,
  clearance: float = 0.0,
  seed: int = 0,
  options: Mapping[str, Any] | None = None,
):
  """Builds expert `name` for `env`.

  Args:
    name: `'visibility'`, `'roadmap'` or `'rrt_star'`.
    env: The environment.
    clearance: Margin to keep from every box.
    seed: Seed for the roadmap's nodes or RRT*'s per-query seeds (unused by
      the visibility expert, which is deterministic).
    options: Keyword options of the expert's class (`VisibilityExpert`,
      `RoadmapExpert` or `RRTStarExpert`).

  Returns:
    An object with `plan(starts, goals) -> list[path or None]`.

  Raises:
    ValueError: for an unknown name or option.
  """
  options = dict(options or {})
  classes = {"visibility": VisibilityExpert, "roadmap": RoadmapExpert, "rrt_star": RRTStarExpert}
  if name not in classes:
    raise ValueError(f"Unknown expert {name!r}; expected one of {EXPERTS}.")
  cls = classes[name]
  allowed = set(inspect.signature(cls.__init__).parameters) - {"self", "env", "clearance"}
  unknown = sorted(set(options) - allowed)
  if unknown:
    raise ValueError(
      f"Unknown options {unknown} for expert {name!r}; expected some of {sorted(allowed)}."
    )
  if name != "visibility":
    options.setdefault("seed", seed)
  return cls(env, clearance=clearance, **options)
