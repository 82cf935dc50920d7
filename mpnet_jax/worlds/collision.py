"""Collision of a robot with a world: states and segments, in JAX (jitted) and in float64 NumPy.

`state_collides(robot, world, q)` is True when `q` is not finite, leaves the
robot's limits, when a body sphere meets an obstacle, or when a self pair
overlaps. `segment_collides(robot, world, a, b, *, resolution)` is exact for a
point robot among axis-aligned boxes and spheres (the slab and closest-point
tests); for any other robot or world it checks the states at most
`resolution` apart in joint space (max-norm), both ends included, in one
vectorised call of fixed size (jittable: the number of states is set by the
limits, not by the segment).

Each is written once against an array namespace: `state_collides` /
`segment_collides` run in JAX (float32 by default, under `jit` and `vmap`),
and `states_collide_f64` / `segments_collide_f64` are the same tests in float64
NumPy for the host re-checks of planners, evaluation and data generation.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mpnet_jax.robots import Robot, body_spheres, within_limits
from mpnet_jax.worlds import geometry
from mpnet_jax.worlds.world import World, select_obstacles

# NumPy re-checks go through segments in chunks of this many, to bound memory.
_HOST_CHUNK = 512


def _cast(xp, x: Any, dtype) -> Any:
  return xp.asarray(x, dtype)


def _any_last(xp, hits: Any) -> Any:
  return xp.any(hits, axis=-1)


def obstacles_hit(xp, world: World, centres: Any, radii: Any) -> Any:
  """`[...]` bool: a sphere of `(centres [..., B, W], radii [B])` meets an obstacle of `world`.

  Obstacles are padded by `world.margin` (the spheres grow by it instead: the same test, exactly).
  """
  dtype = centres.dtype
  if world.margin:
    radii = radii + world.margin
  hit = xp.zeros(centres.shape[:-2], bool)
  if np.shape(world.box_sizes)[0]:
    rot = world.box_rotations
    over = geometry.box_overlap(
      xp,
      centres,
      radii,
      _cast(xp, world.box_centers, dtype),
      0.5 * _cast(xp, world.box_sizes, dtype),
      None if rot is None else _cast(xp, rot, dtype),
    )
    hit = hit | xp.any(over, axis=(-1, -2))
  if np.shape(world.sphere_radii)[0]:
    over = geometry.sphere_overlap(
      xp,
      centres,
      radii,
      _cast(xp, world.sphere_centers, dtype),
      _cast(xp, world.sphere_radii, dtype),
    )
    hit = hit | xp.any(over, axis=(-1, -2))
  if np.shape(world.cylinder_radii)[0]:
    over = geometry.cylinder_overlap(
      xp,
      centres,
      radii,
      _cast(xp, world.cylinder_centers, dtype),
      _cast(xp, world.cylinder_rotations, dtype),
      _cast(xp, world.cylinder_radii, dtype),
      0.5 * _cast(xp, world.cylinder_heights, dtype),
    )
    hit = hit | xp.any(over, axis=(-1, -2))
  return hit


def self_hit(xp, robot: Robot, centres: Any, radii: Any) -> Any:
  """`[...]` bool: two spheres of a self pair overlap (strictly: touching links are free)."""
  return _pairs_hit(xp, robot.pairs, centres, radii)


def _pairs_hit(xp, pairs: np.ndarray, centres: Any, radii: Any) -> Any:
  if pairs.shape[0] == 0:
    return xp.zeros(centres.shape[:-2], bool)
  reach = radii[pairs[:, 0]] + radii[pairs[:, 1]]
  # Per axis (a trailing axis of size 3 does not vectorise on CPU; see geometry.local_axes).
  sq = 0.0
  for w in range(centres.shape[-1]):
    c = centres[..., w]
    sq = sq + (xp.take(c, pairs[:, 0], axis=-1) - xp.take(c, pairs[:, 1], axis=-1)) ** 2
  return xp.any(sq < reach * reach, axis=-1)


def _states_hit(xp, robot: Robot, world: World, q: Any) -> Any:
  """`[...]` bool for configurations `q [..., n]` (see the module docstring)."""
  finite = xp.all(xp.isfinite(q), axis=-1)
  safe = xp.where(finite[..., None], q, _cast(xp, robot.lower, q.dtype))
  centres, radii = body_spheres(robot, safe)
  return (
    ~finite
    | ~within_limits(robot, q)
    | obstacles_hit(xp, world, centres, radii)
    | self_hit(xp, robot, centres, radii)
  )


# Slack of the host checks' bounding spheres (m): pruning stays exact despite rounding.
_BOUND_SLACK = 1e-9


def _subset(world: World, keep: dict[str, np.ndarray]) -> World:
  """The world with only the obstacles marked in `keep` (per primitive kind)."""
  return select_obstacles(
    world, boxes=keep["box"], spheres=keep["sphere"], cylinders=keep["cylinder"]
  )


def _near_obstacles(world: World, centres: np.ndarray, radii: np.ndarray) -> dict[str, np.ndarray]:
  """Per kind, `[S, G, K]` bool: bounding sphere g of state s meets obstacle k (padded)."""
  r = radii + world.margin
  out = {}
  k = np.shape(world.box_sizes)[0]
  out["box"] = (
    geometry.box_overlap(
      np, centres, r, world.box_centers, 0.5 * np.asarray(world.box_sizes), world.box_rotations
    )
    if k
    else np.zeros((*centres.shape[:-1], 0), bool)
  )
  k = np.shape(world.sphere_radii)[0]
  out["sphere"] = (
    geometry.sphere_overlap(np, centres, r, world.sphere_centers, world.sphere_radii)
    if k
    else np.zeros((*centres.shape[:-1], 0), bool)
  )
  k = np.shape(world.cylinder_radii)[0]
  out["cylinder"] = (
    geometry.cylinder_overlap(
      np,
      centres,
      r,
      world.cylinder_centers,
      world.cylinder_rotations,
      world.cylinder_radii,
      0.5 * np.asarray(world.cylinder_heights),
    )
    if k
    else np.zeros((*centres.shape[:-1], 0), bool)
  )
  return out


@functools.lru_cache(maxsize=16)
def _group_tables(groups: tuple, self_pairs: tuple):
  """`(ids [B], mean [G, B], group pairs [GP, 2], pair -> group pair [P])` of a robot's groups."""
  ids = np.asarray(groups)
  onehot = (ids[None, :] == np.arange(ids.max() + 1)[:, None]).astype(np.float64)
  mean = onehot / onehot.sum(axis=1, keepdims=True)
  pairs = np.asarray(self_pairs, np.int64).reshape(-1, 2)
  gpairs, inverse = np.unique(ids[pairs], axis=0, return_inverse=True)
  return ids, mean, gpairs.reshape(-1, 2), inverse.reshape(-1)


def _host_states_hit(robot: Robot, world: World, q: np.ndarray) -> np.ndarray:
  """`_states_hit` in NumPy with a broadphase over the robot's rigid groups; the same result.

  A group's bounding sphere contains its spheres, so a sphere can meet an
  obstacle (or a sphere of another group) only where its group's bounding
  sphere does. The exact tests then run on the states, spheres, obstacles and
  pairs that some bounding sphere flagged, in one call each.
  """
  if not robot.groups:
    return _states_hit(np, robot, world, q)
  lead = q.shape[:-1]
  q = q.reshape(-1, robot.dof)
  finite = np.all(np.isfinite(q), axis=-1)
  safe = np.where(finite[:, None], q, np.asarray(robot.lower))
  centres, radii = body_spheres(robot, safe)  # [S, B, W], [B]
  ids, mean, gpairs, inverse = _group_tables(robot.groups, robot.self_pairs)
  gc = np.einsum("gb,sbw->sgw", mean, centres)  # [S, G, W]
  gr = np.asarray(robot.group_radii) + _BOUND_SLACK
  hit = ~finite | ~within_limits(robot, q)
  # Obstacles.
  near = _near_obstacles(world, gc, gr)
  rows = np.zeros(q.shape[0], bool)
  spheres = np.zeros(ids.size, bool)
  keep = {}
  for kind, n in near.items():
    rows |= n.any(axis=(1, 2))
    spheres |= n.any(axis=(0, 2))[ids]
    keep[kind] = n.any(axis=(0, 1))
  if rows.any():
    sub = np.flatnonzero(rows)
    sph = np.flatnonzero(spheres)
    fine = obstacles_hit(np, _subset(world, keep), centres[sub][:, sph], radii[sph])
    hit[sub] |= fine
  # Self pairs, through the pairs of groups they join.
  pairs = robot.pairs
  if pairs.shape[0]:
    d = gc[:, gpairs[:, 0]] - gc[:, gpairs[:, 1]]
    reach = gr[gpairs[:, 0]] + gr[gpairs[:, 1]]
    close = np.einsum("spw,spw->sp", d, d) < reach * reach  # [S, GP]
    live = close.any(axis=0)[inverse]  # [P] sphere pairs worth testing
    rows = close.any(axis=1)
    if rows.any() and live.any():
      sub = np.flatnonzero(rows)
      hit[sub] |= _pairs_hit(np, pairs[live], centres[sub], radii)
  return hit.reshape(lead)


def exact_segments(robot: Robot, world: World) -> bool:
  """Whether segments of `robot` in `world` are tested exactly (a point among boxes and spheres)."""
  return (
    robot.is_point
    and not world.margin
    and world.box_rotations is None
    and np.shape(world.cylinder_radii)[0] == 0
  )


def num_segment_states(robot: Robot, resolution: float) -> int:
  """States a discretised segment check evaluates: enough for the longest segment in the limits."""
  if resolution is None or not resolution > 0 or not math.isfinite(resolution):
    raise ValueError(f"`resolution` must be a finite number > 0, got {resolution!r}.")
  span = robot.span
  if not math.isfinite(span):
    raise ValueError(
      f"{robot.name} has no finite `span` (its largest joint range, set by `make_robot`); "
      "a discretised check needs it."
    )
  # One spare state: in float32 a segment's step count may round one above float64's.
  return int(math.ceil(span / resolution)) + 2


def _safe_ends(xp, robot: Robot, a: Any, b: Any) -> tuple[Any, Any, Any]:
  """`(finite [...], a, b)`: a segment with a non-finite end becomes the lower limit's point."""
  finite = xp.all(xp.isfinite(a), axis=-1) & xp.all(xp.isfinite(b), axis=-1)
  lower = _cast(xp, robot.lower, a.dtype)
  return finite, xp.where(finite[..., None], a, lower), xp.where(finite[..., None], b, lower)


def _steps(xp, sa: Any, sb: Any, resolution: float) -> tuple[Any, Any, Any]:
  """`(d, span, steps)` of segments `sa -> sb`: states `t = i / steps` are at most
  `resolution` apart (max-norm)."""
  d = sb - sa
  span = xp.max(xp.abs(d), axis=-1)
  return d, span, xp.maximum(xp.ceil(span / resolution), 1.0)


def _states_at(xp, sa: Any, sb: Any, d: Any, t: Any) -> Any:
  """The states `sa + t d` (`t [..., N]`), exactly `sb` where `t` is 1."""
  states = sa[..., None, :] + t[..., None] * d[..., None, :]
  return xp.where((t == 1.0)[..., None], sb[..., None, :], states)


def _segments_hit(xp, robot: Robot, world: World, a: Any, b: Any, resolution: float | None) -> Any:
  """`[...]` bool for segments `a -> b` (`[..., n]` each)."""
  finite, sa, sb = _safe_ends(xp, robot, a, b)
  if exact_segments(robot, world):
    dtype = a.dtype
    # The limits are a box, so the segment stays inside exactly when both ends do.
    hit = ~finite | ~within_limits(robot, a) | ~within_limits(robot, b)
    if np.shape(world.box_sizes)[0]:
      lo, hi = geometry.box_corners(
        xp, _cast(xp, world.box_centers, dtype), _cast(xp, world.box_sizes, dtype)
      )
      hit = hit | xp.any(geometry.slab_hits(xp, sa, sb, lo, hi), axis=-1)
    if np.shape(world.sphere_radii)[0]:
      centers = _cast(xp, world.sphere_centers, dtype)
      radii = _cast(xp, world.sphere_radii, dtype)
      hit = hit | xp.any(geometry.segment_sphere_hits(xp, sa, sb, centers, radii), axis=-1)
    return hit
  num = num_segment_states(robot, resolution)
  d, _, steps = _steps(xp, sa, sb, resolution)
  i = xp.arange(num, dtype=a.dtype)
  t = xp.minimum(i / steps[..., None], 1.0)  # [..., N]
  # The last state is always the end itself (a longer segment leaves the limits anyway).
  t = xp.where(i == num - 1, 1.0, t)
  states = _states_at(xp, sa, sb, d, t)
  return ~finite | xp.any(_states_hit(xp, robot, world, states), axis=-1)


def _check_q(robot: Robot, name: str, q: Any) -> None:
  if np.shape(q)[-1:] != (robot.dof,):
    raise ValueError(
      f"`{name}` has shape {np.shape(q)}; expected [..., {robot.dof}] for {robot.name}."
    )


def state_collides(robot: Robot, world: World, q: Any) -> Any:
  """Whether configuration `q` collides (JAX; jittable and vmappable).

  Args:
    robot: the robot.
    world: the world.
    q: `[n]` (or `[..., n]`) configurations.

  Returns:
    `[]` (or `[...]`) bool: `q` is not finite, leaves the limits, a body sphere
    meets an obstacle (touching counts), or a self pair overlaps.
  """
  _check_q(robot, "q", q)
  q = jnp.asarray(q)
  if not jnp.issubdtype(q.dtype, jnp.floating):
    q = q.astype(jnp.float32)
  return _states_hit(jnp, robot, world, q)


def segment_collides(
  robot: Robot, world: World, a: Any, b: Any, *, resolution: float | None = None
) -> Any:
  """Whether the straight joint-space segment `a -> b` collides (JAX; jittable and vmappable).

  Args:
    robot: the robot.
    world: the world.
    a: `[n]` (or `[..., n]`) start configurations.
    b: the same shape, end configurations.
    resolution: the largest joint-space step (max-norm) between checked
      states; not used (and may be None) where the test is exact, a point
      robot among axis-aligned boxes and spheres.

  Returns:
    `[]` (or `[...]`) bool.
  """
  _check_q(robot, "a", a)
  _check_q(robot, "b", b)
  a, b = jnp.asarray(a), jnp.asarray(b)
  dtype = jnp.result_type(a.dtype, b.dtype, jnp.float32)
  return _segments_hit(jnp, robot, world, a.astype(dtype), b.astype(dtype), resolution)


# The batched check's order within a segment: every 8th state first (residue 0), then
# the residues 4, 2, 6, 1, 5, 3, 7 (coarse to fine, like `_host_segments_hit`, whose
# order differs).
_STRIDE = 8
_RESIDUES = (0, 4, 2, 6, 1, 5, 3, 7)


def segments_collide_batch(
  robot: Robot,
  world: World,
  a: Any,
  b: Any,
  live: Any,
  *,
  resolution: float | None = None,
  chunk: int = 256,
  world_index: Any = None,
) -> Any:
  """`segment_collides` over a batch of segments, testing only the states each one needs.

  The fixed-size check of `segment_collides` evaluates, for every segment,
  enough states for the longest segment in the limits (121 on the Panda at
  0.05 rad), and a batch of them evaluates that for every row, padding
  included. Here segment `s` costs its own states, `t = i / steps_s` for
  `i = 0 .. steps_s` (the same states, and so the same result, as
  `segment_collides`, whose extra states repeat the end), and a row that is
  not `live` costs none. The states of all live segments are laid out in one
  list, every 8th state of every segment first and then the finer ones, and
  evaluated `chunk` at a time in a `lax.while_loop`; a segment that has hit
  drops out of the later chunks, and the loop ends when every live segment
  has hit or is fully checked. Where the test is exact (a point robot among
  axis-aligned boxes and spheres) it is `segment_collides` on every row.

  With `world_index`, the segments may lie in different worlds (one list for
  the queries of a batch, each in its own scene).

  Args:
    robot: the robot.
    world: the world, or with `world_index` worlds with a leading `[G]` axis
      (`stack_worlds`); their `cloud` is not used.
    a: `[S, n]` start configurations.
    b: `[S, n]` end configurations.
    live: `[S]` bool, the rows to check; the others are False at no cost.
    resolution: as in `segment_collides`.
    chunk: states evaluated per iteration (static).
    world_index: optional `[S]` int, the world of each segment.

  Returns:
    `[S]` bool: `live & segment_collides(a, b)` (in world `world_index[s]`).
    Jittable and vmappable (under `vmap`, each iteration evaluates `chunk`
    states per batch row, until every row's loop is done).
  """
  _check_q(robot, "a", a)
  _check_q(robot, "b", b)
  a, b = jnp.asarray(a), jnp.asarray(b)
  if a.ndim != 2 or b.shape != a.shape or jnp.shape(live) != a.shape[:1]:
    raise ValueError(
      f"`a` {a.shape}, `b` {b.shape} and `live` {jnp.shape(live)} must be [S, n], [S, n], [S]."
    )
  if isinstance(chunk, bool) or not (isinstance(chunk, int) and chunk > 0):
    raise ValueError(f"`chunk` must be an int > 0, got {chunk!r}.")
  live = jnp.asarray(live, bool)
  dtype = jnp.result_type(a.dtype, b.dtype, jnp.float32)
  a, b = a.astype(dtype), b.astype(dtype)
  size = a.shape[0]
  if size == 0:
    return jnp.zeros((0,), bool)
  if world_index is None:
    probe = world
    one = lambda q, seg: _states_hit(jnp, robot, world, q)
  else:
    if jnp.shape(world_index) != (size,):
      raise ValueError(f"`world_index` has shape {jnp.shape(world_index)}, expected ({size},).")
    world_index = jnp.asarray(world_index, jnp.int32)
    table = jax.tree_util.tree_map(jnp.asarray, world.replace(cloud=None))
    probe = jax.tree_util.tree_map(lambda x: x[0], table)  # One world, for its kinds.
    if jax.tree_util.tree_leaves(table)[0].shape[0] == 1:  # One world: no gather per state.
      one = lambda q, seg: _states_hit(jnp, robot, probe, q)
    else:
      pick = lambda seg: jax.tree_util.tree_map(lambda x: x[world_index[seg]], table)
      one = lambda q, seg: jax.vmap(lambda x, w: _states_hit(jnp, robot, w, x))(q, pick(seg))
  if exact_segments(robot, probe):
    if world_index is None:
      return live & _segments_hit(jnp, robot, world, a, b, resolution)
    hits = jax.vmap(lambda x, y, w: _segments_hit(jnp, robot, w, x, y, resolution))
    return live & hits(a, b, jax.tree_util.tree_map(lambda x: x[world_index], table))
  num = num_segment_states(robot, resolution)
  finite, sa, sb = _safe_ends(jnp, robot, a, b)
  d, span, steps = _steps(jnp, sa, sb, resolution)  # As in `_segments_hit`.
  # States i = 0 .. count - 1; the last is the end itself (a zero-length segment has one).
  # (Clamped before the cast: a span of 2**31 steps or more, or inf, must not wrap.)
  count = jnp.where(span == 0, 1, jnp.minimum(steps, num - 1).astype(jnp.int32) + 1)
  count = jnp.where(live & finite, count, 0)
  res = jnp.asarray(_RESIDUES, jnp.int32)
  # States per cell (residue r, segment s): those i < count with i % 8 == r. [8 * S]
  per_cell = jnp.maximum((count[None, :] - res[:, None] + _STRIDE - 1) // _STRIDE, 0).reshape(-1)
  cell_seg = jnp.tile(jnp.arange(size), len(_RESIDUES))
  cell_res = jnp.repeat(res, size)
  slots = jnp.arange(chunk)

  def body(carry):
    hit, done, _ = carry
    left = jnp.where(hit[cell_seg], 0, per_cell - done)  # [8S]
    ends = jnp.cumsum(left)
    begins = ends - left
    cell = jnp.minimum(jnp.searchsorted(ends, slots, side="right"), left.shape[0] - 1)
    used = slots < ends[-1]
    seg = cell_seg[cell]
    i = cell_res[cell] + _STRIDE * (done[cell] + slots - begins[cell])
    t = jnp.minimum(i.astype(dtype) / steps[seg], 1.0)
    t = jnp.where(i == count[seg] - 1, 1.0, t)
    states = _states_at(jnp, sa[seg], sb[seg], d[seg], t[:, None])[:, 0]
    new = one(states, seg) & used
    hit = hit | jnp.zeros((size,), bool).at[seg].max(new)
    done = done + jnp.clip(chunk - begins, 0, left)
    more = jnp.any(jnp.where(hit[cell_seg], 0, per_cell - done) > 0)
    return hit, done, more

  init = (~finite & live, jnp.zeros_like(per_cell), jnp.any(per_cell > 0))
  hit, _, _ = jax.lax.while_loop(lambda c: c[2], body, init)
  return hit


def states_collide_f64(robot: Robot, world: World, q: Any) -> np.ndarray:
  """`state_collides` in float64 NumPy, for the host re-checks: `q [..., n] -> [...]` bool."""
  _check_q(robot, "q", q)
  q = np.asarray(q, np.float64)
  with np.errstate(invalid="ignore"):
    return np.asarray(_host_states_hit(robot, world, q))


def segments_collide_f64(
  robot: Robot, world: World, a: Any, b: Any, *, resolution: float | None = None
) -> np.ndarray:
  """`segment_collides` in float64 NumPy: `a, b [S, n] -> [S]` bool (chunked to bound memory)."""
  _check_q(robot, "a", a)
  a = np.asarray(a, np.float64)
  b = np.asarray(b, np.float64)
  if b.shape != a.shape:
    raise ValueError(f"`b` has shape {b.shape}, expected {a.shape} like `a`.")
  flat_a, flat_b = a.reshape(-1, robot.dof), b.reshape(-1, robot.dof)
  out = np.empty(flat_a.shape[0], bool)
  exact = exact_segments(robot, world)
  with np.errstate(invalid="ignore"):
    for lo in range(0, flat_a.shape[0], _HOST_CHUNK):
      hi = lo + _HOST_CHUNK
      if exact:
        out[lo:hi] = _segments_hit(np, robot, world, flat_a[lo:hi], flat_b[lo:hi], resolution)
      else:
        out[lo:hi] = _host_segments_hit(robot, world, flat_a[lo:hi], flat_b[lo:hi], resolution)
  return out.reshape(a.shape[:-1])


def _host_segments_hit(robot: Robot, world: World, a, b, resolution: float) -> np.ndarray:
  """The discretised segment check in NumPy: the same states as `_segments_hit`, fewer calls.

  Segment s checks the states `t = i / steps_s`, `i = 0 .. steps_s`, exactly
  the set the fixed-size JAX check evaluates (whose extra states repeat the
  end). The states go coarse to fine (every 16th, then every 8th, ... then
  all), and a segment stops at its first colliding state, so a colliding
  motion usually costs a fraction of the states.
  """
  num_segment_states(robot, resolution)
  finite = np.all(np.isfinite(a), axis=-1) & np.all(np.isfinite(b), axis=-1)
  hit = ~finite
  d = b - a
  span = np.max(np.abs(np.where(finite[:, None], d, 0.0)), axis=-1)
  steps = np.maximum(np.ceil(span / resolution), 1.0)  # [S]
  most = int(steps.max(initial=1.0))
  done = np.zeros(most + 1, bool)
  stride = 1 << max(most.bit_length() - 1, 0)
  while True:
    idx = np.arange(0, most + 1, stride)
    idx = idx[~done[idx]]
    if stride == 1 << max(most.bit_length() - 1, 0):
      idx = np.union1d(idx, [most])  # Both ends come first.
    done[idx] = True
    live = np.flatnonzero(~hit)
    if live.size and idx.size:
      t = np.minimum(idx[None, :] / steps[live, None], 1.0)  # [L, I]
      states = a[live, None, :] + t[..., None] * d[live, None, :]
      states = np.where((t == 1.0)[..., None], b[live, None, :], states)
      hit[live] |= np.any(_host_states_hit(robot, world, states), axis=-1)
    if stride == 1 or not (~hit).any():
      return hit
    stride //= 2
