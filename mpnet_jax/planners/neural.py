"""MPNet's online planner (the seed's section 2.3), pure, jittable and vmappable.

`plan` follows MPNet's `neuralplanner.py` and CMPNet's `plan_general.py`:

1. **Bidirectional march.** Two path ends take turns calling
   `PNet(encoding, own end, other end)`; after each step the straight segment
   between the two ends is checked (`steerTo`), and the march stops once it is
   free. At most `max_steps` network calls.
2. **Lazy states contraction (LSC).** Greedily from the start: from state `i`
   jump to the furthest later state `j` that `i` sees, dropping every state in
   between.
3. **Replanning.** States in collision are dropped. Every neighbouring pair
   whose segment collides gets its own bidirectional march (at most
   `replan_steps` calls) and the connecting states are spliced in; then LSC
   again. Up to `num_replans` rounds; with an `rng`, dropout stays on, so each
   round's marches differ.
4. **Final check.** `success` is True only when every segment between real
   waypoints is free by `segment_collides`.

Everything runs on fixed-size buffers: a path is `points [W, D]` whose first
`n` rows are the real waypoints (start first, goal last) and whose remaining
rows repeat the goal; `mask [W]` marks the real ones. All loops are
`lax.while_loop`s with masks, so `jax.vmap` over queries batches planning and
`jax.jit` compiles it once.

Collision checkers are any jittable `segment_collides(a [D], b [D]) -> [] bool`:
`box_checker` (exact, slab method) and `cloud_checker` (a segment collides when
it passes within `radius` of a cloud point). A non-finite state is always
treated as colliding, so a NaN prediction can never be reported as free.

`plan_hybrid` (`mpnet_jax.planners.hybrid`, host side, NumPy out) runs `plan`, hands every
segment still in
collision to an OMPL planner (`mpnet_jax.planners.classical`), then applies LSC and the
final exact check.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpnet_jax import robots, worlds
from mpnet_jax.core import _checks
from mpnet_jax.robots import Robot
from mpnet_jax.worlds import World

ApplyFn = Callable[..., jax.Array]
SegmentFn = Callable[[jax.Array, jax.Array], jax.Array]


class Plan(NamedTuple):
  """A planned path in a fixed-size buffer.

  Attributes:
    points: `[W, D]` waypoints; the first `sum(mask)` rows run from exactly
      `start` to exactly `goal`, the remaining rows repeat the goal.
    mask: `[W]` bool, True for the real waypoints (a prefix).
    success: `[]` bool, every segment between real waypoints is free.
    free: `[W]` bool, `free[k]` is True when the segment from real waypoint
      `k` to real waypoint `k + 1` is free (False from the last real one on).
    num_replans: `[]` int32 replanning rounds used (0 when the first plan was
      feasible).
    num_calls: `[]` int32 network calls made.
    num_fallbacks: `[]` int32 segments handed to a classical planner
      (`plan_hybrid` only; 0 for `plan`).
  """

  points: Any  # [W, D]
  mask: Any  # [W]
  success: Any  # []
  free: Any  # [W]
  num_replans: Any  # []
  num_calls: Any  # []
  num_fallbacks: Any = 0  # []


# ---------------------------------------------------------------------------
# Collision checkers.


def robot_checker(robot: Robot, world: World, *, resolution: float | None = None) -> SegmentFn:
  """The segment checker of `plan` for any robot in any world.

  Args:
    robot: a `mpnet_jax.robots.Robot`.
    world: a `mpnet_jax.worlds.World`.
    resolution: the joint-space step (max-norm) between checked states, for
      robots and worlds whose segments are not tested exactly (see
      `mpnet_jax.worlds.segment_collides`).

  Returns:
    `segment_collides(a [n], b [n]) -> [] bool`, jittable.
  """
  if not worlds.exact_segments(robot, world):
    worlds.num_segment_states(robot, resolution)  # Refuses a bad resolution now.
  dof = robot.dof

  def segment_collides(a, b):
    a, b = jnp.asarray(a), jnp.asarray(b)
    _check_dim(a, dof)
    return worlds.segment_collides(robot, world, a, b, resolution=resolution)

  return segment_collides


def _unbounded(dim: int) -> np.ndarray:
  return np.tile(np.array([[-np.inf, np.inf]]), (dim, 1))


def box_checker(
  box_centers: jax.typing.ArrayLike,
  box_sizes: jax.typing.ArrayLike,
  bounds: jax.typing.ArrayLike | None = None,
) -> SegmentFn:
  """A point robot among closed axis-aligned boxes: `robot_checker` with the exact slab test.

  The test is exact in the inputs' precision (float32 by default: a segment
  that grazes a corner to within float32 rounding can be judged either way;
  `plan_hybrid` and the planner benchmark re-check every path in float64).

  Args:
    box_centers: `[K, D]` box centres.
    box_sizes: `[K, D]` full side lengths (>= 0).
    bounds: optional `[D, 2]` workspace bounds; a segment with an end outside
      them collides (the workspace is convex, so the whole segment is then
      inside exactly when both ends are).

  Returns:
    `segment_collides(a [D], b [D]) -> [] bool`, True when the closed segment
    touches a box (touching counts, as in `metrics.points_in_boxes`).
  """
  _checks.check_rank("box_centers", box_centers, 2)
  if jnp.shape(box_sizes) != jnp.shape(box_centers):
    raise ValueError(
      f"`box_sizes` has shape {jnp.shape(box_sizes)} but `box_centers` has shape "
      f"{jnp.shape(box_centers)}; both must be [K, D]."
    )
  _checks.check_finite("box_centers", box_centers)
  _checks.check_finite("box_sizes", box_sizes)
  if _checks.is_concrete(box_sizes) and np.any(np.asarray(box_sizes) < 0):
    raise ValueError("`box_sizes` must be >= 0 (full side lengths); some are negative.")
  dim = jnp.shape(box_centers)[-1]
  if bounds is not None:
    if np.shape(bounds) != (dim, 2):
      raise ValueError(f"`bounds` has shape {np.shape(bounds)}, expected ({dim}, 2).")
    _checks.check_finite("bounds", bounds)
  world = worlds.World(
    _unbounded(dim) if bounds is None else bounds,
    jnp.asarray(box_centers),
    jnp.asarray(box_sizes),
    None,
    *_no_spheres(dim),
    *_no_cylinders(),
  )
  point = robots.free_point(dim, None if bounds is None else jnp.asarray(bounds))
  return robot_checker(point, world)


def _no_spheres(dim: int) -> tuple[np.ndarray, np.ndarray]:
  return np.zeros((0, dim)), np.zeros((0,))


def _no_cylinders() -> tuple[np.ndarray, ...]:
  return np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0,)), np.zeros((0,))


def cloud_checker(
  cloud: jax.typing.ArrayLike,
  radius: jax.typing.ArrayLike,
  cloud_mask: jax.typing.ArrayLike | None = None,
) -> SegmentFn:
  """A point robot among spheres of `radius` around cloud points, for users who only have a cloud.

  `robot_checker` with the exact segment/sphere test.

  Args:
    cloud: `[M, D]` obstacle points.
    radius: `[]` a segment collides when it passes within `radius` of a point.
    cloud_mask: optional `[M]` bool; False marks padded cloud points.

  Returns:
    `segment_collides(a [D], b [D]) -> [] bool`.
  """
  _checks.check_rank("cloud", cloud, 2)
  _checks.check_nonempty("cloud", cloud)
  _checks.check_finite("cloud", cloud)
  _checks.check_finite("radius", radius)
  if _checks.is_concrete(radius) and not float(np.asarray(radius)) >= 0:
    raise ValueError(f"`radius` must be >= 0, got {radius!r}.")
  if cloud_mask is not None and jnp.shape(cloud_mask) != jnp.shape(cloud)[:1]:
    raise ValueError(
      f"`cloud_mask` has shape {jnp.shape(cloud_mask)}, expected {jnp.shape(cloud)[:1]}."
    )
  cloud = jnp.asarray(cloud)
  dim = cloud.shape[-1]
  radii = jnp.broadcast_to(jnp.asarray(radius, cloud.dtype), cloud.shape[:1])
  if cloud_mask is not None:
    # A padded point gets a negative radius, which nothing is within.
    radii = jnp.where(jnp.asarray(cloud_mask, bool), radii, -1.0)
  world = worlds.World(
    _unbounded(dim), np.zeros((0, dim)), np.zeros((0, dim)), None, cloud, radii, *_no_cylinders()
  )
  return robot_checker(robots.free_point(dim), world)


def _check_dim(point: jax.Array, dim: int) -> None:
  """Raises a ValueError unless `point` has shape `[dim]` (static, safe under jit)."""
  if point.shape != (dim,):
    raise ValueError(f"A checked state has shape {point.shape}, expected ({dim},).")


# ---------------------------------------------------------------------------
# Building blocks on fixed-size buffers.


def _free_fn(segment_collides: SegmentFn, reach: float) -> SegmentFn:
  """`free(a, b)`: finite, not colliding, and (with a finite reach) short enough."""

  def free(a, b):
    ok = jnp.all(jnp.isfinite(a)) & jnp.all(jnp.isfinite(b))
    safe_a, safe_b = jnp.where(ok, a, 0.0), jnp.where(ok, b, 0.0)
    ok = ok & ~segment_collides(safe_a, safe_b)
    if math.isfinite(reach):
      ok = ok & (jnp.sum(jnp.square(b - a)) <= reach * reach)
    return ok

  return free


class _March(NamedTuple):
  points: jax.Array  # [S + 2, D] a, tree A, reversed tree B, b; then b repeated
  count: jax.Array  # [] real rows (>= 2)
  connected: jax.Array  # [] bool
  calls: jax.Array  # [] int32 network calls


def _march(policy, free, a, b, key, num_steps: int) -> _March:
  """MPNet's bidirectional march between `a` and `b` (at most `num_steps` calls)."""
  s, dim = num_steps, a.shape[0]
  tree_a = jnp.zeros((s + 1, dim), a.dtype).at[0].set(a)
  tree_b = jnp.zeros((s + 1, dim), a.dtype).at[0].set(b)
  one = jnp.ones((), jnp.int32)
  init = (tree_a, tree_b, one, one, a, b, free(a, b), jnp.zeros((), jnp.int32), jnp.array(False))

  def cond(c):
    *_, connected, step, broken = c
    return ~connected & ~broken & (step < s)

  def body(c):
    tree_a, tree_b, na, nb, end_a, end_b, _, step, _ = c
    turn_a = step % 2 == 0
    current = jnp.where(turn_a, end_a, end_b)
    target = jnp.where(turn_a, end_b, end_a)
    nxt = policy(current, target, jax.random.fold_in(key, step)).astype(a.dtype)
    broken = ~jnp.all(jnp.isfinite(nxt))
    end_a = jnp.where(turn_a, nxt, end_a)
    end_b = jnp.where(turn_a, end_b, nxt)
    tree_a = jnp.where(turn_a, tree_a.at[jnp.minimum(na, s)].set(nxt), tree_a)
    tree_b = jnp.where(turn_a, tree_b, tree_b.at[jnp.minimum(nb, s)].set(nxt))
    na = na + turn_a.astype(jnp.int32)
    nb = nb + (~turn_a).astype(jnp.int32)
    return (tree_a, tree_b, na, nb, end_a, end_b, free(end_a, end_b), step + 1, broken)

  tree_a, tree_b, na, nb, _, _, connected, steps, broken = jax.lax.while_loop(cond, body, init)
  k = jnp.arange(s + 2)
  count = na + nb
  from_b = tree_b[jnp.clip(count - 1 - k, 0, s)]
  pts = jnp.where((k < na)[:, None], tree_a[jnp.clip(k, 0, s)], from_b)
  pts = jnp.where((k < count)[:, None], pts, b)
  return _March(pts, count, connected & ~broken, steps)


def _compact(points: jax.Array, keep: jax.Array, fill: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Moves the kept rows to the front (order kept); the rest become `fill`."""
  order = jnp.argsort(~keep, stable=True)
  n = jnp.sum(keep).astype(jnp.int32)
  out = jnp.where((jnp.arange(points.shape[0]) < n)[:, None], points[order], fill)
  return out, n


def _drop_colliding(points, n, state_free, goal):
  """Drops interior states that are in collision (or not finite)."""
  w = points.shape[0]
  k = jnp.arange(w)
  ok = jax.vmap(state_free)(points)
  keep = (k < n) & ((k == 0) | (k == n - 1) | ok)
  return _compact(points, keep, goal)


def _contract(points, n, free, goal):
  """Lazy states contraction: from each kept state, jump to the furthest state it sees."""
  w = points.shape[0]
  k = jnp.arange(w)
  out = jnp.broadcast_to(goal, points.shape).at[0].set(points[0])

  def cond(c):
    i, _, _ = c
    return i < n - 1

  def body(c):
    i, out, m = c
    sees = jax.vmap(lambda q: free(points[i], q))(points)
    ok = ((k > i + 1) & (k < n) & sees) | (k == i + 1)
    j = jnp.max(jnp.where(ok, k, -1))
    return j, out.at[m].set(points[j]), m + 1

  _, out, m = jax.lax.while_loop(
    cond, body, (jnp.zeros((), jnp.int32), out, jnp.ones((), jnp.int32))
  )
  return out, m


def _segment_flags(points, n, free):
  """`[W]` bool: the segment from real waypoint k to k + 1 is free."""
  nxt = jnp.concatenate([points[1:], points[-1:]], axis=0)
  ok = jax.vmap(free)(points, nxt)
  return ok & (jnp.arange(points.shape[0]) < n - 1)


def _splice(points, n, flags, policy, free, key, *, num_steps: int, num_segments: int, goal):
  """One replanning round: a march on each of the first colliding segments, spliced in."""
  w = points.shape[0]
  k = jnp.arange(w)
  bad = ~flags & (k < n - 1)
  (sel,) = jnp.nonzero(bad, size=num_segments, fill_value=w - 1)
  valid = jnp.arange(num_segments) < jnp.sum(bad)
  a, b = points[sel], points[jnp.minimum(sel + 1, w - 1)]
  keys = jax.random.split(key, num_segments)
  march = jax.vmap(lambda a, b, key: _march(policy, free, a, b, key, num_steps))(a, b, keys)
  calls = jnp.sum(jnp.where(valid, march.calls, 0))
  # Each connecting march is contracted on its own first, so it needs as few
  # slots as it can; the path's LSC after the splice can only shorten it more.
  # Marches that did not connect are not spliced: give them two states, so
  # that their contraction stops at once instead of walking every state.
  use = valid & march.connected
  rows, count = jax.vmap(lambda p, c, b: _contract(p, c, free, b))(
    march.points, jnp.where(use, march.count, 2), b
  )
  inserted = jnp.where(use, count - 2, 0)

  # Splice in order while the buffer has room; a march that does not fit stays
  # unconnected for the next round (after LSC has freed space), and a later
  # one that fits still goes in.
  def fit(room, size):
    take = size <= room
    return room - jnp.where(take, size, 0), jnp.where(take, size, 0)

  _, inserted = jax.lax.scan(fit, w - n, inserted)
  added = jnp.zeros((w,), jnp.int32).at[sel].add(inserted)
  dest = k + jnp.cumsum(added) - added
  out = jnp.broadcast_to(goal, points.shape)
  out = out.at[jnp.where(k < n, dest, w)].set(points, mode="drop")
  j = jnp.arange(num_steps)
  dest_new = dest[sel][:, None] + 1 + j[None, :]
  dest_new = jnp.where(j[None, :] < inserted[:, None], dest_new, w)
  out = out.at[dest_new].set(rows[:, 1 : num_steps + 1], mode="drop")
  return out, n + jnp.sum(inserted), calls


def plan(
  apply_fn: ApplyFn,
  params: Any,
  encoding: jax.typing.ArrayLike,
  start: jax.typing.ArrayLike,
  goal: jax.typing.ArrayLike,
  *,
  segment_collides: SegmentFn,
  rng: jax.Array | None,
  max_steps: int = 80,
  num_replans: int = 10,
  goal_tolerance: float = math.inf,
  replan_steps: int = 50,
  replan_segments: int = 2,
  max_waypoints: int | None = None,
  bounds: jax.typing.ArrayLike | None = None,
) -> Plan:
  """Plans a path from `start` to `goal` with MPNet's neural planner.

  Args:
    apply_fn: `apply_fn(params, x[, key]) -> [D]` with
      `x = concat(encoding, current, target)` (the `rollout` convention).
    params: PNet parameters.
    encoding: `[E]` obstacle encoding.
    start: `[D]` start.
    goal: `[D]` goal.
    segment_collides: `(a [D], b [D]) -> [] bool`, e.g. `box_checker(...)`.
    rng: PRNG key; with a key, `apply_fn(params, x, key)` is called with a
      fresh key each call (dropout on, MPNet's stochastic replanning). None
      calls `apply_fn(params, x)`, so every replanning round repeats the last.
    max_steps: network calls of the first bidirectional march (MPNet: 80).
    num_replans: replanning rounds after the first plan (MPNet: about 10).
    goal_tolerance: reach of the steering function: two states are joined by
      a straight segment only when it is free and at most this long. `inf`
      (the default) is MPNet's `steerTo`, which joins any two states that see
      each other.
    replan_steps: network calls of each replanning march (MPNet: 50).
    replan_segments: colliding segments replanned per round (a static batch;
      MPNet replans all of them, here the others wait for the next round).
    max_waypoints: buffer size W (default `max_steps + 2`, the most the first
      march can produce).
    bounds: optional `[D, 2]` workspace bounds: a state outside them counts
      as colliding (checked once per state, which is cheaper than
      `box_checker(..., bounds)` checking both ends of every segment; the
      workspace is convex, so the two agree on which paths succeed).

  Returns:
    A `Plan`.

  Raises:
    ValueError: for non-finite or wrong-shaped inputs, or bad options.
  """
  for name, value, low in (
    ("max_steps", max_steps, 1),
    ("num_replans", num_replans, 0),
    ("replan_steps", replan_steps, 1),
    ("replan_segments", replan_segments, 1),
  ):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
      raise ValueError(f"`{name}` must be an int >= {low}, got {value!r}.")
  width = max_steps + 2 if max_waypoints is None else max_waypoints
  if isinstance(width, bool) or not isinstance(width, (int, np.integer)) or width < max_steps + 2:
    raise ValueError(
      f"`max_waypoints` must be an int >= max_steps + 2 = {max_steps + 2}, got {max_waypoints!r}."
    )
  if not goal_tolerance > 0:
    raise ValueError(f"`goal_tolerance` must be > 0, got {goal_tolerance!r}.")
  encoding, start, goal = _checks.check_query(encoding, start, goal)
  stochastic = rng is not None
  rng = jax.random.PRNGKey(0) if rng is None else rng

  def policy(current, target, key):
    x = jnp.concatenate([encoding, current, target])
    out = apply_fn(params, x, key) if stochastic else apply_fn(params, x)
    if jnp.shape(out) != start.shape:
      raise ValueError(
        f"`apply_fn` returned shape {jnp.shape(out)}; the next waypoint must be {start.shape}."
      )
    return out

  free = _free_fn(segment_collides, float(goal_tolerance))
  if bounds is None:
    state_free = lambda p: free(p, p)
  else:
    if np.shape(bounds) != (start.shape[0], 2):
      raise ValueError(f"`bounds` has shape {np.shape(bounds)}, expected ({start.shape[0]}, 2).")
    _checks.check_finite("bounds", bounds)
    lo, hi = jnp.asarray(bounds, start.dtype)[:, 0], jnp.asarray(bounds, start.dtype)[:, 1]
    state_free = lambda p: free(p, p) & jnp.all((p >= lo) & (p <= hi))
  width = int(width)

  def finish(points, n):
    points, n = _drop_colliding(points, n, state_free, goal)
    points, n = _contract(points, n, free, goal)
    flags = _segment_flags(points, n, free)
    return points, n, flags, jnp.all(flags | (jnp.arange(width) >= n - 1))

  key0, key_rounds = jax.random.split(rng)
  first = _march(policy, free, start, goal, key0, max_steps)
  pad = jnp.broadcast_to(goal, (width - max_steps - 2, start.shape[0]))
  direct = jnp.concatenate([start[None], jnp.broadcast_to(goal, (width - 1, start.shape[0]))])
  points = jnp.where(first.connected, jnp.concatenate([first.points, pad]), direct)
  n = jnp.where(first.connected, first.count, 2).astype(jnp.int32)
  points, n, flags, feasible = finish(points, n)
  ends_free = state_free(start) & state_free(goal)

  def cond(c):
    *_, feasible, t, _ = c
    return ~feasible & ends_free & (t < num_replans)

  def body(c):
    points, n, flags, _, t, calls = c
    points, n, more = _splice(
      points,
      n,
      flags,
      policy,
      free,
      jax.random.fold_in(key_rounds, t),
      num_steps=replan_steps,
      num_segments=replan_segments,
      goal=goal,
    )
    points, n, flags, feasible = finish(points, n)
    return points, n, flags, feasible, t + 1, calls + more

  init = (points, n, flags, feasible, jnp.zeros((), jnp.int32), first.calls)
  points, n, flags, feasible, rounds, calls = jax.lax.while_loop(cond, body, init)
  mask = jnp.arange(width) < n
  return Plan(
    points=points,
    mask=mask,
    success=feasible & ends_free & (n >= 2),
    free=flags,
    num_replans=rounds,
    num_calls=calls,
    num_fallbacks=jnp.zeros((), jnp.int32),
  )


# ---------------------------------------------------------------------------
# Batched planning with boxes as arguments (one compilation for every environment).


# The batched planner's checkers by name: `geometry -> segment_collides` factories.
CHECKERS: dict[str, Callable[..., SegmentFn]] = {"box": box_checker, "cloud": cloud_checker}


@functools.lru_cache(maxsize=32)
def batched_planner(
  apply_fn: ApplyFn,
  *,
  checker: str = "box",
  stochastic: bool = True,
  params_axis: int | str | None = None,
  **options,
) -> Callable:
  """A jitted `(params, encodings [Q, E], starts [Q, D], goals [Q, D], geometry, keys [Q]) -> Plan`.

  Every query has its own encoding, obstacles and PRNG key, so one compiled
  program plans queries from many environments at once, and a batch of one
  reproduces the query's row of a larger batch.

  Args:
    apply_fn: as in `plan` (keep the same object to reuse the compilation).
    checker: `'box'`: `geometry = (centers [Q, K, D], sizes [Q, K, D])` or
      `(centers, sizes, bounds [Q, D, 2])`, checked by `box_checker` (and the
      bounds by `plan`'s `bounds`);
      `'cloud'`: `geometry = (cloud [Q, M, D], radius [Q])`, checked by
      `cloud_checker`.
    stochastic: pass a fresh key to `apply_fn` (dropout on).
    params_axis: None when every query shares `params`; 0 when `params`
      has a leading `[Q]` axis; `'env'` when the queries come in `[E, P]`
      blocks (every query input gets a leading `[E, P]` instead of `[Q]`) and
      `params` has a leading `[E]` axis, so that the `P` queries of an
      environment share its parameters and batch their matmuls (for example
      per-environment Adapted PNets). The `Plan` then has a leading `[E, P]`.
    **options: `plan`'s keyword options (`max_steps`, `num_replans`, ...).

  Returns:
    The jitted function; the `Plan` it returns has a leading `[Q]` axis.
  """
  if checker not in CHECKERS:
    raise ValueError(f"Unknown checker {checker!r}; expected one of {tuple(CHECKERS)}.")
  make_checker = CHECKERS[checker]

  def one(params, encoding, start, goal, geometry, key):
    # A third box geometry entry is the workspace bounds, checked per state.
    extra = {"bounds": geometry[2]} if checker == "box" and len(geometry) == 3 else {}
    return plan(
      apply_fn,
      params,
      encoding,
      start,
      goal,
      segment_collides=make_checker(*geometry[:2]),
      **extra,
      rng=key if stochastic else None,
      **options,
    )

  if params_axis == "env":
    many = jax.vmap(jax.vmap(one, in_axes=(None, 0, 0, 0, 0, 0)), in_axes=(0, 0, 0, 0, 0, 0))
  elif params_axis in (None, 0):
    many = jax.vmap(one, in_axes=(params_axis, 0, 0, 0, 0, 0))
  else:
    raise ValueError(f"`params_axis` must be None, 0 or 'env', got {params_axis!r}.")
  return jax.jit(many)


def robot_planner(
  apply_fn: ApplyFn,
  robot: Robot,
  *,
  resolution: float,
  stochastic: bool = True,
  per_query_params: bool = False,
  **options,
) -> Callable:
  """A jitted `(params, encodings [Q, E], starts [Q, n], goals [Q, n], worlds, keys [Q]) -> Plan`.

  `plan` in the robot's joint space, for Q queries in one compiled program:
  each query has its own world (`worlds`: one `World` with a leading `[Q]`
  axis, from `mpnet_jax.worlds.stack_worlds`, so one padded shape serves
  every scene), checked by `robot_checker(robot, world, resolution=...)`.
  A state outside the joint limits, or non-finite, collides. A batch of one
  is the single-query planner; its `Plan` is the query's row of any batch.

  Args:
    apply_fn: as in `plan`.
    robot: the robot (static).
    resolution: the joint-space step of the segment checks (max-norm).
    stochastic: pass a fresh key to `apply_fn` (dropout on).
    per_query_params: `params` has a leading `[Q]` axis (per-query Adapted
      PNets); otherwise every query shares `params`.
    **options: `plan`'s keyword options (`max_steps`, `num_replans`, ...).

  Returns:
    The jitted function; its `Plan` has a leading `[Q]` axis.
  """
  worlds.num_segment_states(robot, resolution)  # Refuses a bad resolution now.
  limits = np.stack([np.asarray(robot.lower), np.asarray(robot.upper)], axis=-1)

  def one(params, encoding, start, goal, world, key):
    return plan(
      apply_fn,
      params,
      encoding,
      start,
      goal,
      segment_collides=robot_checker(robot, world, resolution=resolution),
      bounds=limits,
      rng=key if stochastic else None,
      **options,
    )

  return jax.jit(jax.vmap(one, in_axes=(0 if per_query_params else None, 0, 0, 0, 0, 0)))


def plan_queries(
  apply_fn: ApplyFn,
  params: Any,
  encodings: jax.typing.ArrayLike,
  starts: jax.typing.ArrayLike,
  goals: jax.typing.ArrayLike,
  *,
  box_centers: jax.typing.ArrayLike | None = None,
  box_sizes: jax.typing.ArrayLike | None = None,
  bounds: jax.typing.ArrayLike | None = None,
  cloud: jax.typing.ArrayLike | None = None,
  radius: jax.typing.ArrayLike | None = None,
  rng: jax.Array | None,
  per_query_params: bool = False,
  **options,
) -> Plan:
  """`plan` over Q queries in one vmapped, jitted call.

  Give either boxes (exact checks) or a cloud and radius. Validates the
  concrete inputs first (the value checks inside `plan` are skipped under
  `vmap`).

  Args:
    apply_fn: as in `plan`; keep the same function object between calls to
      reuse the compiled program.
    params: PNet parameters shared by every query, or with a leading `[Q]`
      axis when `per_query_params`.
    encodings: `[Q, E]` obstacle encodings.
    starts: `[Q, D]` starts.
    goals: `[Q, D]` goals.
    box_centers: `[Q, K, D]` (or `[K, D]`, shared) box centres.
    box_sizes: like `box_centers`.
    bounds: optional `[D, 2]` (or `[Q, D, 2]`) workspace bounds for the box
      checker: states outside them collide.
    cloud: `[Q, M, D]` (or `[M, D]`) obstacle clouds, instead of boxes.
    radius: `[Q]` (or `[]`) the cloud checker's radius.
    rng: PRNG key (dropout on) or None.
    per_query_params: whether `params` has a leading query axis.
    **options: `plan`'s keyword options.

  Returns:
    A `Plan` whose fields have a leading `[Q]` axis.
  """
  _checks.check_rank("starts", starts, 2)
  _checks.check_rank("goals", goals, 2)
  _checks.check_rank("encodings", encodings, 2)
  q, dim = np.shape(starts)
  if np.shape(goals) != np.shape(starts) or np.shape(encodings)[0] != q:
    raise ValueError(
      f"`starts` {np.shape(starts)}, `goals` {np.shape(goals)} and `encodings` "
      f"{np.shape(encodings)} must hold the same number of queries."
    )
  for name, x in (("encodings", encodings), ("starts", starts), ("goals", goals)):
    _checks.check_finite(name, x)
  if (box_centers is None) == (cloud is None):
    raise ValueError("Give either `box_centers`/`box_sizes` or `cloud`/`radius`, not both.")
  if cloud is None:
    checker, names = "box", ("box_centers", "box_sizes")
    geometry = [np.asarray(box_centers, np.float32), np.asarray(box_sizes, np.float32)]
    ranks = (3, 3)
    if bounds is not None:
      names, ranks = names + ("bounds",), ranks + (3,)
      geometry.append(np.asarray(bounds, np.float32))
  else:
    checker, names = "cloud", ("cloud", "radius")
    geometry = [np.asarray(cloud, np.float32), np.asarray(radius, np.float32)]
    ranks = (3, 1)
  for i, (name, rank) in enumerate(zip(names, ranks, strict=True)):
    if geometry[i].ndim == rank - 1:
      geometry[i] = np.broadcast_to(geometry[i], (q, *geometry[i].shape))
    if geometry[i].ndim != rank or geometry[i].shape[0] != q:
      raise ValueError(
        f"`{name}` has shape {np.shape(geometry[i])}; expected a leading axis of {q} queries "
        f"(rank {rank}) or a shared array (rank {rank - 1})."
      )
    want = geometry[i].shape[-2] if name == "bounds" else geometry[i].shape[-1]
    if rank == 3 and want != dim:
      raise ValueError(f"`{name}` has dimension {want}, expected {dim}.")
    _checks.check_finite(name, geometry[i])
  if checker == "box" and geometry[0].shape != geometry[1].shape:
    raise ValueError(
      f"`box_centers` {geometry[0].shape} and `box_sizes` {geometry[1].shape} differ in shape."
    )
  fn = batched_planner(
    apply_fn,
    checker=checker,
    stochastic=rng is not None,
    params_axis=0 if per_query_params else None,
    **options,
  )
  keys = jax.random.split(jax.random.PRNGKey(0) if rng is None else rng, q)
  return fn(
    params,
    jnp.asarray(encodings, jnp.float32),
    jnp.asarray(starts, jnp.float32),
    jnp.asarray(goals, jnp.float32),
    tuple(jnp.asarray(g) for g in geometry),
    keys,
  )
