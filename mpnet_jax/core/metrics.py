"""Evaluation metrics: cloud-based collision measures and exact box checks.

Cloud-based (the seed's section 4.1.3):
- `collision_percentage`: the fraction, in [0, 1], of path points lying within
  `epsilon` of some cloud point;
- `collision_rate`: the fraction of paths whose collision fraction is strictly
  greater than `gamma` (same units: `gamma = 0.1` means 10%), so `gamma = 0`
  counts any collision;
- `point_cloud_epsilon`: half the mean nearest-neighbour spacing of a cloud.

Exact geometry against axis-aligned closed boxes (MPNet's `IsInCollision`
counts the boundary as colliding): `points_in_boxes`, `segments_in_collision`
(slab method, no discretisation) and `path_in_collision`.

All functions are pure, take NumPy or JAX arrays and work under `jit`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mpnet_jax import robots, worlds
from mpnet_jax.core import _checks, losses, splines
from mpnet_jax.core._numerics import previous_real_index
from mpnet_jax.robots import Robot
from mpnet_jax.worlds import World, geometry


def _sq_distances(x: jax.Array, y: jax.Array) -> jax.Array:
  """`[N, M]` squared distances by explicit differences (exact, no cancellation)."""
  return jnp.sum(jnp.square(x[:, None, :] - y[None, :, :]), axis=-1)


def collision_percentage(
  points: jax.typing.ArrayLike,
  cloud: jax.typing.ArrayLike,
  epsilon: jax.typing.ArrayLike,
  cloud_mask: jax.typing.ArrayLike | None = None,
) -> jax.Array:
  """Fraction of `points` within `epsilon` of any cloud point.

  Args:
    points: `[N, D]` path points (usually 1000 equidistant resampled points).
    cloud: `[M, D]` obstacle cloud.
    epsilon: `[]` distance threshold (see `point_cloud_epsilon`).
    cloud_mask: optional `[M]` bool; False marks padded cloud points.

  Returns:
    `[]` fraction in [0, 1].
  """
  points, cloud = _checks.check_points_cloud(points, cloud, cloud_mask)
  _checks.check_nonnegative("epsilon", epsilon)
  sq = _sq_distances(points, cloud)
  if cloud_mask is not None:
    sq = jnp.where(jnp.asarray(cloud_mask, bool)[None, :], sq, jnp.inf)
  hit = jnp.min(sq, axis=-1) <= jnp.square(epsilon)
  return jnp.mean(hit.astype(points.dtype))


def body_collision_percentage(
  robot: Robot,
  configurations: jax.typing.ArrayLike,
  cloud: jax.typing.ArrayLike,
  epsilon: jax.typing.ArrayLike,
  cloud_mask: jax.typing.ArrayLike | None = None,
) -> jax.Array:
  """Fraction of the states whose body has a sphere within `epsilon` of a cloud point.

  A sphere of radius r at centre c is within `epsilon` when the nearest cloud
  point is at most `epsilon + r` from c. For a point robot this is
  `collision_percentage(configurations, cloud, epsilon)`.

  Args:
    robot: a `mpnet_jax.robots.Robot`.
    configurations: `[N, n]` path states.
    cloud: `[M, W]` obstacle cloud.
    epsilon: `[]` distance threshold.
    cloud_mask: optional `[M]` bool; False marks padded cloud points.

  Returns:
    `[]` fraction in [0, 1].
  """
  _checks.check_rank("configurations", configurations, 2)
  _checks.check_nonnegative("epsilon", epsilon)
  centres, radii = robots.body_spheres(robot, jnp.asarray(configurations))  # [N, B, W]
  cloud = jnp.asarray(cloud, centres.dtype)
  keep = None if cloud_mask is None else jnp.asarray(cloud_mask, bool)

  def state_hit(c):  # [B, W] -> [] bool, one state at a time: [B, M] differences.
    sq = _sq_distances(c, cloud)
    if keep is not None:
      sq = jnp.where(keep[None, :], sq, jnp.inf)
    reach = jnp.asarray(epsilon, c.dtype) + radii
    return jnp.any(jnp.min(sq, axis=-1) <= jnp.square(reach))

  hit = jax.lax.map(state_hit, centres, batch_size=16)
  return jnp.mean(hit.astype(centres.dtype))


def collision_rate(percentages: jax.typing.ArrayLike, gamma: jax.typing.ArrayLike) -> jax.Array:
  """Fraction of paths whose collision fraction is strictly greater than `gamma`.

  Args:
    percentages: `[P]` per-path collision fractions (from `collision_percentage`).
    gamma: threshold, in the same units (a fraction); 0 counts any collision.

  Returns:
    `[]` rate in [0, 1].
  """
  _checks.check_rank("percentages", percentages, 1)
  _checks.check_nonempty("percentages", percentages)
  _checks.check_finite("percentages", percentages)
  _checks.check_nonnegative("gamma", gamma)
  percentages = jnp.asarray(percentages)
  return jnp.mean((percentages > gamma).astype(jnp.float32))


def point_cloud_epsilon(
  cloud: jax.typing.ArrayLike, cloud_mask: jax.typing.ArrayLike | None = None
) -> jax.Array:
  """Half the mean nearest-neighbour distance between (real) cloud points.

  Args:
    cloud: `[M, D]` cloud with at least two real points.
    cloud_mask: optional `[M]` bool of real points.

  Returns:
    `[]` epsilon.
  """
  cloud, _ = _checks.check_points_cloud(cloud, cloud, cloud_mask)
  m = cloud.shape[0]
  if m < 2:
    raise ValueError(f"`cloud` needs at least 2 points, got shape {cloud.shape}.")
  sq = _sq_distances(cloud, cloud)
  sq = jnp.where(jnp.eye(m, dtype=bool), jnp.inf, sq)
  if cloud_mask is None:
    return 0.5 * jnp.mean(jnp.sqrt(jnp.min(sq, axis=-1)))
  keep = jnp.asarray(cloud_mask, bool)
  sq = jnp.where(keep[None, :], sq, jnp.inf)
  nn = jnp.where(keep, jnp.sqrt(jnp.min(sq, axis=-1)), 0.0)
  return 0.5 * jnp.sum(nn) / jnp.sum(keep)


def _validate_boxes(points, box_centers, box_sizes, points_name="points") -> None:
  _checks.check_rank(points_name, points, 2)
  _checks.check_rank("box_centers", box_centers, 2)
  if jnp.shape(box_sizes) != jnp.shape(box_centers):
    raise ValueError(
      f"`box_sizes` has shape {jnp.shape(box_sizes)} but `box_centers` has shape "
      f"{jnp.shape(box_centers)}; both must be [K, D]."
    )
  _checks.check_last_dim(points_name, points, jnp.shape(box_centers)[-1], other="`box_centers`")
  for name, x in ((points_name, points), ("box_centers", box_centers), ("box_sizes", box_sizes)):
    _checks.check_finite(name, x)


def points_in_boxes(
  points: jax.typing.ArrayLike,
  box_centers: jax.typing.ArrayLike,
  box_sizes: jax.typing.ArrayLike,
) -> jax.Array:
  """Whether each point lies in some closed box (`|x - c| <= s / 2` in every axis).

  Args:
    points: `[N, D]`.
    box_centers: `[K, D]`.
    box_sizes: `[K, D]` full side lengths.

  Returns:
    `[N]` bool.
  """
  _validate_boxes(points, box_centers, box_sizes)
  points = jnp.asarray(points)
  half = 0.5 * jnp.asarray(box_sizes)
  return jnp.any(geometry.box_overlap(jnp, points, 0.0, jnp.asarray(box_centers), half), axis=-1)


def segments_in_collision(
  seg_starts: jax.typing.ArrayLike,
  seg_ends: jax.typing.ArrayLike,
  box_centers: jax.typing.ArrayLike,
  box_sizes: jax.typing.ArrayLike,
) -> jax.Array:
  """Exact segment / closed-box intersection by the slab method.

  A segment `a + t (b - a)`, `t in [0, 1]`, hits a box when the parameter
  intervals of all axes' slabs overlap inside `[0, 1]`. Touching the boundary
  counts as a collision, as in `points_in_boxes`.

  Args:
    seg_starts: `[S, D]` segment start points.
    seg_ends: `[S, D]` segment end points.
    box_centers: `[K, D]`.
    box_sizes: `[K, D]`.

  Returns:
    `[S]` bool, True where the segment touches any box.
  """
  _validate_boxes(seg_starts, box_centers, box_sizes, "seg_starts")
  if jnp.shape(seg_ends) != jnp.shape(seg_starts):
    raise ValueError(
      f"`seg_ends` has shape {jnp.shape(seg_ends)}, expected {jnp.shape(seg_starts)} "
      "like `seg_starts`."
    )
  _checks.check_finite("seg_ends", seg_ends)
  return slab_hits(seg_starts, seg_ends, box_centers, box_sizes)


def slab_hits(
  seg_starts: jax.typing.ArrayLike,
  seg_ends: jax.typing.ArrayLike,
  box_centers: jax.typing.ArrayLike,
  box_sizes: jax.typing.ArrayLike,
) -> jax.Array:
  """`segments_in_collision` without the boundary checks, for use inside traced code.

  Shapes as in `segments_in_collision`; the caller guarantees them.
  """
  a = jnp.asarray(seg_starts)
  lo, hi = geometry.box_corners(
    jnp, jnp.asarray(box_centers, a.dtype), jnp.asarray(box_sizes, a.dtype)
  )
  return jnp.any(geometry.slab_hits(jnp, a, jnp.asarray(seg_ends), lo, hi), axis=-1)


def path_in_collision(
  points: jax.typing.ArrayLike,
  box_centers: jax.typing.ArrayLike,
  box_sizes: jax.typing.ArrayLike,
  mask: jax.typing.ArrayLike | None = None,
) -> jax.Array:
  """Whether the polyline through the real waypoints touches any box, exactly.

  Args:
    points: `[T, D]` waypoints.
    box_centers: `[K, D]`.
    box_sizes: `[K, D]`.
    mask: optional `[T]` bool of real waypoints; padding is skipped.

  Returns:
    `[]` bool.
  """
  _validate_boxes(points, box_centers, box_sizes)
  points = jnp.asarray(points)
  t_len = points.shape[0]
  if mask is None:
    mask = jnp.ones((t_len,), bool)
  elif jnp.shape(mask) != (t_len,):
    raise ValueError(f"`mask` has shape {jnp.shape(mask)}, expected ({t_len},).")
  mask = jnp.asarray(mask, bool)
  prev = previous_real_index(mask)
  first = jnp.argmax(mask)
  # Padded entries become degenerate segments at an already-checked waypoint.
  starts = points[jnp.where(prev >= 0, prev, first)]
  ends = jnp.where(mask[:, None], points, starts)
  return jnp.any(segments_in_collision(starts, ends, box_centers, box_sizes))


def robot_path_in_collision(
  robot: Robot,
  world: World,
  points: jax.typing.ArrayLike,
  mask: jax.typing.ArrayLike | None = None,
  *,
  resolution: float | None = None,
) -> jax.Array:
  """Whether the polyline through the real waypoints collides, by `worlds.segment_collides`.

  Exact for a point robot among axis-aligned boxes (then it is
  `path_in_collision`); otherwise states at most `resolution` apart.

  Args:
    robot: the robot.
    world: the world.
    points: `[T, n]` waypoints.
    mask: optional `[T]` bool of real waypoints; padding is skipped.
    resolution: see `worlds.segment_collides`.

  Returns:
    `[]` bool.
  """
  points = jnp.asarray(points)
  t_len = points.shape[0]
  mask = jnp.ones((t_len,), bool) if mask is None else jnp.asarray(mask, bool)
  prev = previous_real_index(mask)
  first = jnp.argmax(mask)
  starts = points[jnp.where(prev >= 0, prev, first)]
  ends = jnp.where(mask[:, None], points, starts)
  hits = jax.vmap(lambda a, b: worlds.segment_collides(robot, world, a, b, resolution=resolution))(
    starts, ends
  )
  return jnp.any(hits)


class PathMetrics(NamedTuple):
  """Per-path evaluation measures (the seed's section 4.1.3).

  Attributes:
    path_length: `[P]` length of the polyline through the predicted real
      waypoints (the seed's eq. 4.1).
    resampled_length: `[P]` length of the spline-resampled predicted path.
    l2: `[P]` `sum_i ||pred_i - expert_i||` with both resampled alike.
    collision_fraction: `[P]` fraction of the dense resample within epsilon of
      the cloud (`collision_percentage`).
    exact_collision: `[P]` bool, the polyline through the real waypoints
      touches a box (exact segment check, no discretisation); False when no
      boxes are given. The spline resample can cut corners that the
      waypoints avoid, so this is checked on the waypoints.
    reached: `[P]` bool, the rollout reached the goal.
    finite: `[P]` bool, every real waypoint is finite. A non-finite path
      counts as colliding (`collision_fraction = 1`, `exact_collision`) and
      not reached; its length and L2 are NaN (`evaluation.summarize`
      averages them over the finite paths and counts the others).
  """

  path_length: jax.Array  # [P]
  resampled_length: jax.Array  # [P]
  l2: jax.Array  # [P]
  collision_fraction: jax.Array  # [P]
  exact_collision: jax.Array  # [P]
  reached: jax.Array  # [P]
  finite: jax.Array  # [P]


def evaluate_paths(
  points: jax.typing.ArrayLike,
  mask: jax.typing.ArrayLike,
  reached: jax.typing.ArrayLike,
  expert: jax.typing.ArrayLike,
  expert_mask: jax.typing.ArrayLike,
  cloud: jax.typing.ArrayLike,
  epsilon: jax.typing.ArrayLike,
  box_centers: jax.typing.ArrayLike | None = None,
  box_sizes: jax.typing.ArrayLike | None = None,
  *,
  num_points_l2: int = 100,
  num_points_collision: int = 1000,
  order: int = 2,
  merge_fraction: float = splines.DEFAULT_MERGE_FRACTION,
  robot: Robot | None = None,
  world: World | None = None,
  resolution: float | None = None,
) -> PathMetrics:
  """Measures a batch of predicted paths of one environment against experts.

  Args:
    points: `[P, T, D]` predicted waypoints (e.g. rollouts).
    mask: `[P, T]` bool of real predicted waypoints.
    reached: `[P]` bool, whether each rollout reached its goal.
    expert: `[P, W, D]` padded expert paths.
    expert_mask: `[P, W]` bool of real expert waypoints.
    cloud: `[M, D]` obstacle cloud.
    epsilon: `[]` collision distance (see `point_cloud_epsilon`).
    box_centers: optional `[K, D]` boxes for the exact check.
    box_sizes: optional `[K, D]`.
    num_points_l2: equidistant points for length and L2 (both paths alike).
    num_points_collision: equidistant points for the collision fraction.
    order: spline order.
    merge_fraction: see `splines.resample_path`.
    robot: the robot of the configurations (None: points of the cloud's
      workspace); the collision fraction then counts states whose body is
      within `epsilon` of the cloud (`body_collision_percentage`).
    world: instead of the boxes, the world of the exact check
      (`robot_path_in_collision`; a point robot when `robot` is None).
    resolution: the joint-space step of that check, where it is not exact.

  Returns:
    `PathMetrics` with `[P]` fields.
  """
  _checks.check_rank("points", points, 3)
  _checks.check_rank("expert", expert, 3)
  if jnp.shape(points)[0] != jnp.shape(expert)[0]:
    raise ValueError(
      f"`points` holds {jnp.shape(points)[0]} paths but `expert` holds {jnp.shape(expert)[0]}."
    )
  body = None if robot is None or robot.is_point else robot
  if body is None:
    _checks.check_last_dim("points", points, jnp.shape(cloud)[-1], other="`cloud`")
    _checks.check_last_dim("expert", expert, jnp.shape(cloud)[-1], other="`cloud`")
  cloud = jnp.asarray(cloud)
  resample = lambda n: jax.vmap(
    lambda p, m: splines.resample_path(p, n, m, order, merge_fraction=merge_fraction)
  )
  pred = resample(num_points_l2)(points, mask)
  ref = resample(num_points_l2)(expert, expert_mask)
  dense = resample(num_points_collision)(points, mask)
  lengths = jax.vmap(losses.path_length)(pred)
  # Padded (masked) waypoints may hold anything; only real ones enter the length.
  real_points = jnp.where(jnp.asarray(mask, bool)[..., None], jnp.asarray(points), 0.0)
  waypoint_lengths = jax.vmap(losses.path_length)(real_points, mask)
  l2 = jax.vmap(losses.supervised_l2)(pred, ref)
  # A few paths at a time: the dense [N, M, D] differences dominate memory.
  if body is None:
    frac = jax.lax.map(lambda d: collision_percentage(d, cloud, epsilon), dense, batch_size=8)
  else:
    frac = jax.vmap(lambda d: body_collision_percentage(body, d, cloud, epsilon))(dense)
  if world is not None:
    if robot is None:
      robot = robots.free_point(jnp.shape(points)[-1])
    exact = jax.vmap(
      lambda p, m: robot_path_in_collision(robot, world, p, m, resolution=resolution)
    )(points, mask)
  elif box_centers is None:
    exact = jnp.zeros(frac.shape, bool)
  else:
    exact = jax.vmap(lambda p, m: path_in_collision(p, box_centers, box_sizes, m))(points, mask)
  # A NaN waypoint would otherwise look collision-free (NaN <= eps is False).
  real = jnp.asarray(mask, bool)[..., None]
  finite = jnp.all(jnp.isfinite(jnp.where(real, jnp.asarray(points), 0.0)), axis=(-2, -1))
  frac = jnp.where(finite, frac, 1.0)
  exact = jnp.where(finite, exact, True)
  reached = jnp.asarray(reached, bool) & finite
  return PathMetrics(waypoint_lengths, lengths, l2, frac, exact, reached, finite)
