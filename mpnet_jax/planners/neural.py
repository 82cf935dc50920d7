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
rows repeat the goal; `mask [W]` marks the real ones. The algorithm is one
step function of a state machine (`mpnet_jax.planners.lanes`) in one
`lax.while_loop`: `plan` runs it on one lane, `batched_planner` and
`robot_planner` on many lanes over a pool of queries, where a lane whose query
is done loads the next one. `jax.jit` compiles each once.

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
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mpnet_jax import robots, worlds
from mpnet_jax.core import _checks
from mpnet_jax.planners import lanes as lanes_lib
from mpnet_jax.planners.lanes import Plan
from mpnet_jax.robots import Robot
from mpnet_jax.runtime import sharding
from mpnet_jax.worlds import World

ApplyFn = Callable[..., jax.Array]
SegmentFn = Callable[[jax.Array, jax.Array], jax.Array]


# ---------------------------------------------------------------------------
# Collision checkers.


# States per iteration of `robot_checker`'s discretised checks: of one segment (a march's
# two ends), and of a batch (LSC's and the path's segments).
_SINGLE_CHUNK = 64
_BATCH_CHUNK = 128
# A pool's check of N rows (of all its lanes) evaluates 16 states a row per iteration,
# clamped to [_SINGLE_CHUNK, _POOL_CHUNK_MAX] states in all.
_POOL_CHUNK_PER_ROW = 16
_POOL_CHUNK_MAX = 256


def robot_checker(robot: Robot, world: World, *, resolution: float | None = None) -> SegmentFn:
  """The segment checker of `plan` for any robot in any world.

  Args:
    robot: a `mpnet_jax.robots.Robot`.
    world: a `mpnet_jax.worlds.World`.
    resolution: the joint-space step (max-norm) between checked states, for
      robots and worlds whose segments are not tested exactly (see
      `mpnet_jax.worlds.segment_collides`).

  Returns:
    `segment_collides(a [n], b [n]) -> [] bool`, jittable, with
    `segment_collides.batch(a [S, n], b [S, n], live [S]) -> [S] bool`
    (`mpnet_jax.worlds.segments_collide_batch`: only the states each live
    segment needs), which the planner uses for LSC, the path's flags and
    the dropped states. Both test exactly the states of
    `mpnet_jax.worlds.segment_collides`.
  """
  exact = worlds.exact_segments(robot, world)
  if not exact:
    worlds.num_segment_states(robot, resolution)  # Refuses a bad resolution now.
  dof = robot.dof

  def batch(a, b, live):
    return worlds.segments_collide_batch(
      robot, world, a, b, live, resolution=resolution, chunk=_BATCH_CHUNK
    )

  def segment_collides(a, b):
    a, b = jnp.asarray(a), jnp.asarray(b)
    _check_dim(a, dof)
    if exact or a.ndim != 1 or b.shape != a.shape:
      return worlds.segment_collides(robot, world, a, b, resolution=resolution)
    live = jnp.ones((1,), bool)
    return worlds.segments_collide_batch(
      robot, world, a[None], b[None], live, resolution=resolution, chunk=_SINGLE_CHUNK
    )[0]

  segment_collides.batch = batch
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
# The planner: the state machine of `mpnet_jax.planners.lanes`.

# Lanes of the batched planners when the caller does not say (`config.planner.lanes = 0`),
# by JAX backend. On the 2-core CPU one lane planned the most queries per second: a
# step's cost grows about linearly with the lanes there (README, "Batched planning").
# The accelerators' value is a starting point, not a measurement of this project.
DEFAULT_LANES = {"cpu": 1}
ACCELERATOR_LANES = 64


def default_lanes(backend: str | None = None) -> int:
  """The lanes of a pool when none are given: `DEFAULT_LANES` for the backend."""
  backend = jax.default_backend() if backend is None else backend
  return DEFAULT_LANES.get(backend, ACCELERATOR_LANES)


_OPTIONS = ("max_steps", "num_replans", "goal_tolerance", "replan_steps", "replan_segments",
            "max_waypoints")  # fmt: skip


def _options(
  max_steps: int = 80,
  num_replans: int = 10,
  goal_tolerance: float = math.inf,
  replan_steps: int = 50,
  replan_segments: int = 2,
  max_waypoints: int | None = None,
) -> lanes_lib.Options:
  """`plan`'s budgets, checked."""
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
  return lanes_lib.Options(
    int(max_steps), int(num_replans), int(replan_steps), int(replan_segments), int(width),
    float(goal_tolerance),
  )  # fmt: skip


def _lanes(lanes: int | None, num_queries: int) -> int:
  if lanes is None or (
    isinstance(lanes, (int, np.integer)) and not isinstance(lanes, bool) and lanes == 0
  ):
    lanes = default_lanes()
  if isinstance(lanes, bool) or not isinstance(lanes, (int, np.integer)) or lanes < 1:
    raise ValueError(f"`lanes` must be an int >= 1, got {lanes!r}.")
  return int(min(lanes, num_queries))


def _policy(apply_fn: ApplyFn, stochastic: bool, shared_params: Any = None) -> Callable:
  """`(params, encoding, current, target, key) -> next state`, from `apply_fn`."""

  def policy(params, encoding, current, target, key):
    params = shared_params if params is None else params
    x = jnp.concatenate([encoding, current, target])
    out = apply_fn(params, x, key) if stochastic else apply_fn(params, x)
    if jnp.shape(out) != current.shape:
      raise ValueError(
        f"`apply_fn` returned shape {jnp.shape(out)}; the next waypoint must be {current.shape}."
      )
    return out

  return policy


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

  The one-lane case of `mpnet_jax.planners.lanes.plan_pool`, the state machine
  that the batched planners run on many lanes: a query's decisions are the
  same here and in any batch (its waypoints to float32 rounding).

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
  opts = _options(
    max_steps, num_replans, goal_tolerance, replan_steps, replan_segments, max_waypoints
  )
  encoding, start, goal = _checks.check_query(encoding, start, goal)
  if bounds is not None:
    if np.shape(bounds) != (start.shape[0], 2):
      raise ValueError(f"`bounds` has shape {np.shape(bounds)}, expected ({start.shape[0]}, 2).")
    _checks.check_finite("bounds", bounds)
    bounds = jnp.asarray(bounds, start.dtype)
  stochastic = rng is not None
  rng = jax.random.PRNGKey(0) if rng is None else rng
  queries = (None, encoding[None], start[None], goal[None], (), rng[None])
  out = lanes_lib.plan_pool(
    _policy(apply_fn, stochastic, params),
    lambda geometry: (segment_collides, bounds),
    queries,
    num_queries=1,
    lanes=1,
    opts=opts,
  )
  return jax.tree_util.tree_map(lambda x: x[0], out)


def _pool_planner(
  apply_fn: ApplyFn,
  make_checks: Callable,
  *,
  stochastic: bool,
  params_axis,
  lanes,
  options,
  num_devices: int = 1,
  capacity: int = 0,
  pool_collides: Callable | None = None,
) -> Callable:
  """The jitted `(params, encodings, starts, goals, geometry, keys) -> Plan` of a pool.

  With `num_devices` > 1 (0: every device), the queries are split into equal
  pools (the last query repeated to fill them), one per device of a 1-D mesh,
  each with `lanes` lanes: on a CPU with
  `XLA_FLAGS=--xla_force_host_platform_device_count=2`, each core runs a pool.

  With `capacity` > 0, every batch of up to `capacity` queries is padded to it
  (the last query repeated, never planned: `lanes.plan_pool`'s traced
  `count`), so one program serves them all; 0 compiles one per batch size.
  Per-environment parameters (`params_axis='env'`) are not padded, so their
  program is one per number of environments. The pool's lanes are
  `min(lanes, capacity)` whatever the batch.

  The planner's `compile(*args)` compiles it ahead of time for arguments like
  `args` and returns a function of the same arguments (cached per shape).
  """
  unknown = sorted(set(options) - set(_OPTIONS))
  if unknown:
    raise TypeError(f"Unknown planner options {unknown}; expected some of {_OPTIONS}.")
  opts = _options(**options)
  if params_axis not in (None, 0, "env"):
    raise ValueError(f"`params_axis` must be None, 0 or 'env', got {params_axis!r}.")
  _lanes(lanes, 1)  # Refuses a bad value now.
  if isinstance(capacity, (bool, np.bool_)) or not (
    isinstance(capacity, (int, np.integer)) and capacity >= 0
  ):
    raise ValueError(f"`capacity` must be an int >= 0 (0: the batch's size), got {capacity!r}.")
  mesh = sharding.make_mesh(num_devices)
  n = mesh.size
  capacity = -(-int(capacity) // n) * n  # Equal pools on the devices.

  def pool(index, encodings, starts, goals, geometry, keys, table, shared, count=None):
    q = starts.shape[0]
    if count is not None and n > 1:  # This device's share of the real queries.
      count = jnp.clip(count - jax.lax.axis_index(sharding.AXIS) * q, 0, q)
    return lanes_lib.plan_pool(
      _policy(apply_fn, stochastic, shared),
      make_checks,
      (index, encodings, starts, goals, geometry, keys),
      num_queries=q,
      lanes=_lanes(lanes, q),
      opts=opts,
      params_table=table,
      count=count,
      pool_collides=pool_collides,
    )

  def flat_inputs(params, encodings, starts, goals, geometry, keys):
    """`(lead, (index, encodings, starts, goals, geometry, keys), table, shared)`, flat `[size]`."""
    lead = jnp.shape(starts)[: 2 if params_axis == "env" else 1]
    size = math.prod(lead)
    flat = lambda tree: jax.tree_util.tree_map(
      lambda x: x.reshape(size, *x.shape[len(lead) :]), tree
    )
    queries = flat((encodings, starts, goals, geometry, keys))
    if params_axis is None:
      index, table, shared = jnp.zeros((size,), jnp.int32), None, params
    elif params_axis == 0:
      index, table, shared = jnp.arange(size), params, None
    else:  # [E, P] blocks: the P queries of an environment share its parameters.
      index, table, shared = jnp.repeat(jnp.arange(lead[0]), lead[1]), params, None
    return lead, (index, *queries), table, shared

  def repeat_last(tree, total):
    """`tree`'s leading axis filled to `total` rows with its last row."""
    fill = lambda x: (
      x
      if x.shape[0] == total
      else jnp.concatenate([x, jnp.repeat(x[-1:], total - x.shape[0], axis=0)])
    )
    return jax.tree_util.tree_map(fill, tree)

  def sharded_pool(*args):
    """`pool` on one device, or split over the mesh (`args` of a multiple of its size)."""
    if n == 1:
      return pool(*args)
    specs = (sharding.P(sharding.AXIS),) * 6 + (sharding.P(),) * (len(args) - 6)
    return jax.shard_map(
      pool,
      mesh=mesh,
      in_specs=specs,
      out_specs=sharding.P(sharding.AXIS),
      check_vma=False,
    )(*args)

  def run(params, encodings, starts, goals, geometry, keys):
    lead, queries, table, shared = flat_inputs(params, encodings, starts, goals, geometry, keys)
    size = math.prod(lead)
    out = sharded_pool(*repeat_last(queries, -(-size // n) * n), table, shared)
    out = jax.tree_util.tree_map(lambda x: x[:size], out)
    return jax.tree_util.tree_map(lambda x: x.reshape(*lead, *x.shape[1:]), out)

  place = (lambda args: args) if n == 1 else (lambda args: sharding.replicate(args, mesh))
  on_mesh = {} if n == 1 else {"in_shardings": sharding.replicated(mesh)}
  if capacity:
    # Padded outside the program, so its shapes are the capacity's whatever the batch.
    jitted = jax.jit(
      lambda queries, table, shared, count: sharded_pool(*queries, table, shared, count),
      **on_mesh,
    )

    def prepare(args):
      lead, queries, table, shared = flat_inputs(*args)
      size = math.prod(lead)
      if not 0 < size <= capacity:
        raise ValueError(f"{size} queries: a planner of capacity {capacity} takes 1 to {capacity}.")
      # A table of one row per query is padded with them; one of one row per environment
      # ('env') is not: padded to `capacity` rows it would hold a copy per query.
      table = table if table is None or params_axis == "env" else repeat_last(table, capacity)
      return lead, place((repeat_last(queries, capacity), table, shared, jnp.int32(size)))

    def finish(lead, out):
      size = math.prod(lead)
      return jax.tree_util.tree_map(lambda x: x[:size].reshape(*lead, *x.shape[1:]), out)

  else:
    jitted = jax.jit(run, **on_mesh)
    prepare = lambda args: (None, place(args))
    finish = lambda lead, out: out

  def planner(*args):
    lead, inputs = prepare(args)
    return finish(lead, jitted(*inputs))

  programs = {}

  def compile_for(*args):
    """`planner` compiled ahead of time for arguments shaped like `args` (cached per shape).

    Returns a function of the same arguments, whose `compile_s` is the seconds
    its program took to compile the first time; compiling runs no plan.
    """
    _, inputs = prepare(args)
    leaves, treedef = jax.tree_util.tree_flatten(inputs)
    key = (treedef, tuple((np.shape(x), jnp.result_type(x)) for x in leaves))
    if key not in programs:
      t0 = time.perf_counter()
      programs[key] = jitted.lower(*inputs).compile(), time.perf_counter() - t0
    compiled, seconds = programs[key]

    def call(*args):
      lead, inputs = prepare(args)
      return finish(lead, compiled(*inputs))

    call.compile_s = seconds
    return call

  planner.lower = lambda *args: jitted.lower(*prepare(args)[1])
  planner.compile = compile_for
  planner.capacity = capacity
  return planner


# The batched planner's checkers by name: `geometry -> segment_collides` factories.
CHECKERS: dict[str, Callable[..., SegmentFn]] = {"box": box_checker, "cloud": cloud_checker}


@functools.lru_cache(maxsize=32)
def batched_planner(
  apply_fn: ApplyFn,
  *,
  checker: str = "box",
  stochastic: bool = True,
  params_axis: int | str | None = None,
  lanes: int | None = None,
  num_devices: int = 1,
  capacity: int = 0,
  **options,
) -> Callable:
  """A jitted `(params, encodings [Q, E], starts [Q, D], goals [Q, D], geometry, keys [Q]) -> Plan`.

  Every query has its own encoding, obstacles and PRNG key, so one compiled
  program plans queries from many environments at once. The Q queries form a
  pool that `lanes` lanes work through (`mpnet_jax.planners.lanes`): a lane
  whose query is done loads the next one, and all lanes' network calls are
  one matmul per step. A query's decisions are the same alone, in any batch
  and with any number of lanes (its waypoints to float32 rounding).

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
      `params` has a leading `[E]` axis, one set per environment (for example
      per-environment Adapted PNets). The `Plan` then has a leading `[E, P]`.
    lanes: the number of lanes (None or 0: `default_lanes()`; at most Q).
    num_devices: devices to split the pool over, one pool each (0: all;
      `mpnet_jax.runtime.sharding.make_mesh`).
    capacity: pad every batch of up to this many queries to it, so one
      program serves them all (0: one program per batch size).
    **options: `plan`'s keyword options (`max_steps`, `num_replans`, ...).

  Returns:
    The jitted function; the `Plan` it returns has a leading `[Q]` axis. Its
    `compile(*args)` compiles it ahead of time (see `_pool_planner`).
  """
  if checker not in CHECKERS:
    raise ValueError(f"Unknown checker {checker!r}; expected one of {tuple(CHECKERS)}.")
  make_checker = CHECKERS[checker]

  def make_checks(geometry):
    # A third box geometry entry is the workspace bounds, checked per state.
    bounds = geometry[2] if checker == "box" and len(geometry) == 3 else None
    return make_checker(*geometry[:2]), bounds

  return _pool_planner(
    apply_fn, make_checks, stochastic=stochastic, params_axis=params_axis, lanes=lanes,
    options=options, num_devices=num_devices, capacity=capacity,
  )  # fmt: skip


def robot_planner(
  apply_fn: ApplyFn,
  robot: Robot,
  *,
  resolution: float,
  stochastic: bool = True,
  per_query_params: bool = False,
  lanes: int | None = None,
  num_devices: int = 1,
  capacity: int = 0,
  **options,
) -> Callable:
  """A jitted `(params, encodings [Q, E], starts [Q, n], goals [Q, n], worlds, keys [Q]) -> Plan`.

  `plan` in the robot's joint space, for Q queries in one compiled program
  (a pool on `lanes` lanes, as in `batched_planner`): each query has its own
  world (`worlds`: one `World` with a leading `[Q]` axis, from
  `mpnet_jax.worlds.stack_worlds`, so one padded shape serves every scene),
  checked by `robot_checker(robot, world, resolution=...)`. A state outside
  the joint limits, or non-finite, collides. Each step checks the segments
  of every lane in one call (`mpnet_jax.worlds.segments_collide_batch`, each
  row in its lane's world), which costs the states the live rows need, so
  many lanes pay on a CPU too. A batch of one is the
  single-query planner; its decisions are those of the query's row of any
  batch.

  Args:
    apply_fn: as in `plan`.
    robot: the robot (static).
    resolution: the joint-space step of the segment checks (max-norm).
    stochastic: pass a fresh key to `apply_fn` (dropout on).
    per_query_params: `params` has a leading `[Q]` axis (per-query Adapted
      PNets); otherwise every query shares `params`.
    lanes: the number of lanes (None or 0: `default_lanes()`; at most Q).
    num_devices: devices to split the pool over, as in `batched_planner`.
    capacity: one program for every batch of up to this many queries, as in
      `batched_planner`.
    **options: `plan`'s keyword options (`max_steps`, `num_replans`, ...).

  Returns:
    The jitted function; its `Plan` has a leading `[Q]` axis.
  """
  worlds.num_segment_states(robot, resolution)  # Refuses a bad resolution now.
  limits = np.stack([np.asarray(robot.lower), np.asarray(robot.upper)], axis=-1)

  def make_checks(world):
    checker = robot_checker(robot, world, resolution=resolution)
    return checker, jnp.asarray(limits, jnp.float32)

  def pool_collides(lane_worlds, owner, a, b, live):
    # Every lane's rows in one length-scaled check, each in its lane's world.
    chunk = min(_POOL_CHUNK_MAX, max(_SINGLE_CHUNK, _POOL_CHUNK_PER_ROW * a.shape[0]))
    return worlds.segments_collide_batch(
      robot, lane_worlds, a, b, live, resolution=resolution, chunk=chunk, world_index=owner
    )

  return _pool_planner(
    apply_fn, make_checks, stochastic=stochastic, params_axis=0 if per_query_params else None,
    lanes=lanes, options=options, num_devices=num_devices, capacity=capacity,
    pool_collides=pool_collides,
  )  # fmt: skip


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
