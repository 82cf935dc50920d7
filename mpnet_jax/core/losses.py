"""Losses: path-level unsupervised refinement, supervised L2, PNet and ENet.

The refinement loss of a path `P` resampled along a polyharmonic spline, for an
obstacle cloud `O`, is

    L_adapt(P, O) = sum_i ||p_i - p_{i+1}|| + rho * sum_n sigmoid(-min_m ||p_n - o_m||).

For a robot with a body (the Panda), the collision term sums over the body's
spheres (`body_collision_term`), and an optional joint-limit term
(`limit_violation`) adds the path's excursion past the joint limits.

Every distance is computed so that value and gradient stay finite at zero.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mpnet_jax import robots
from mpnet_jax.core import _checks, splines
from mpnet_jax.core._numerics import previous_real_index, safe_norm
from mpnet_jax.robots import Robot


def path_length(
  points: jax.typing.ArrayLike, mask: jax.typing.ArrayLike | None = None
) -> jax.Array:
  """Length of the polyline through the real waypoints.

  Args:
    points: `[T, D]` waypoints.
    mask: optional `[T]` bool; padded waypoints (False) are skipped, so the
      length is that of the polyline through the real waypoints in order.

  Returns:
    `[]` total length.
  """
  _checks.check_rank("points", points, 2)
  _checks.check_finite("points", points)
  points = jnp.asarray(points)
  if mask is None:
    return jnp.sum(safe_norm(jnp.diff(points, axis=0)))
  if jnp.shape(mask) != points.shape[:1]:
    raise ValueError(
      f"`mask` has shape {jnp.shape(mask)}, expected {points.shape[:1]} to match "
      f"`points` of shape {points.shape}."
    )
  mask = jnp.asarray(mask, dtype=bool)
  prev = previous_real_index(mask)
  seg = safe_norm(points - points[jnp.maximum(prev, 0)])
  return jnp.sum(jnp.where(mask & (prev >= 0), seg, 0.0))


def pairwise_sq_distances(x: jax.Array, y: jax.Array) -> jax.Array:
  """`[N, M]` squared distances in matmul form, clamped at zero."""
  sq = (
    jnp.sum(jnp.square(x), axis=-1)[:, None]
    + jnp.sum(jnp.square(y), axis=-1)[None, :]
    - 2.0 * x @ y.T
  )
  return jnp.maximum(sq, 0.0)


def nearest_distance(
  points: jax.typing.ArrayLike,
  cloud: jax.typing.ArrayLike,
  cloud_mask: jax.typing.ArrayLike | None = None,
  *,
  temperature: float | None = None,
) -> jax.Array:
  """Distance from each point to the nearest cloud point.

  Args:
    points: `[N, D]` query points.
    cloud: `[M, D]` obstacle cloud.
    cloud_mask: optional `[M]` bool; False marks padded cloud points.
    temperature: if set, a soft minimum `-T * logsumexp(-d / T)` replaces the
      hard minimum (smooth, for finite-difference checks).

  Returns:
    `[N]` distances (`inf` everywhere when `cloud_mask` marks no real point).
  """
  points, cloud = _checks.check_points_cloud(points, cloud, cloud_mask)
  if temperature is not None:
    _checks.check_nonnegative("temperature", temperature, strict=True)
  if temperature is None:
    # The matmul form only *selects* the nearest point (no gradient flows
    # through the choice); the distance itself is the norm of the difference.
    # Matmul-form values cancel catastrophically in float32 (|x|^2 + |o|^2 -
    # 2 x.o near a touching point), which made the collision gradients a few
    # percent off; the difference is exact to rounding.
    sq = jax.lax.stop_gradient(pairwise_sq_distances(points, cloud))
    if cloud_mask is not None:
      sq = jnp.where(jnp.asarray(cloud_mask, bool)[None, :], sq, jnp.inf)
    nearest = jnp.take(cloud, jnp.argmin(sq, axis=-1), axis=0)
    d = safe_norm(points - nearest)
    if cloud_mask is not None:
      # No real cloud point: infinitely far (argmin would pick a padding point).
      d = jnp.where(jnp.any(jnp.asarray(cloud_mask, bool)), d, jnp.inf)
    return d
  d = safe_norm(points[:, None, :] - cloud[None, :, :])
  if cloud_mask is not None:
    d = jnp.where(jnp.asarray(cloud_mask, bool)[None, :], d, 1e30)
  return -temperature * jax.nn.logsumexp(-d / temperature, axis=-1)


def collision_term(
  points: jax.typing.ArrayLike,
  cloud: jax.typing.ArrayLike,
  cloud_mask: jax.typing.ArrayLike | None = None,
  *,
  temperature: float | None = None,
) -> jax.Array:
  """`sum_n sigmoid(-min_m ||p_n - o_m||)`.

  Args:
    points: `[N, D]` path points.
    cloud: `[M, D]` obstacle cloud.
    cloud_mask: optional `[M]` bool for padded clouds.
    temperature: optional soft-min temperature (see `nearest_distance`).

  Returns:
    `[]` collision term.
  """
  d = nearest_distance(points, cloud, cloud_mask, temperature=temperature)
  return jnp.sum(jax.nn.sigmoid(-d))


def body_collision_term(
  robot: Robot,
  configurations: jax.typing.ArrayLike,
  cloud: jax.typing.ArrayLike,
  cloud_mask: jax.typing.ArrayLike | None = None,
  *,
  temperature: float | None = None,
  length: float = 1.0,
) -> jax.Array:
  """`sum_n sum_b sigmoid(-(d(c_b(q_n), cloud) - r_b) / length)`: a robot body's collision term.

  Summed over the states of a path and the B spheres of the body (centres
  `c_b(q)` from `robot.fk`, radii `r_b`). For a point robot (one sphere of
  radius 0 at `q`) it is `collision_term(configurations, cloud)`.

  Args:
    robot: a `mpnet_jax.robots.Robot`.
    configurations: `[N, n]` path states in joint space.
    cloud: `[M, W]` obstacle cloud in the workspace.
    cloud_mask: optional `[M]` bool for padded clouds.
    temperature: optional soft-min temperature (see `nearest_distance`).
    length: the distance over which the sigmoid falls (workspace units); 1,
      the default, is the seed's `sigmoid(-d)`.

  Returns:
    `[]` collision term.
  """
  _checks.check_rank("configurations", configurations, 2)
  centres, radii = robots.body_spheres(robot, jnp.asarray(configurations))  # [N, B, W]
  n, b, w = centres.shape
  d = nearest_distance(centres.reshape(n * b, w), cloud, cloud_mask, temperature=temperature)
  return jnp.sum(jax.nn.sigmoid(scaled_clearance(d.reshape(n, b) - radii, length)))


def scaled_clearance(clearance: jax.Array, length: float) -> jax.Array:
  """`-clearance / length`, the sigmoid's argument; `length` 1 is the seed's `-clearance`."""
  if isinstance(length, (int, float)) and length == 1:
    return -clearance  # Exactly the seed's program.
  return -clearance / length


def limit_violation(
  robot: Robot,
  configurations: jax.typing.ArrayLike,
) -> jax.Array:
  """`sum_n sum_j relu(lower_j - q_nj) + relu(q_nj - upper_j)`: a path's excursion past the limits.

  The joint-limit term of `L_adapt` (a path-level constraint, the seed's
  future work): zero on a path within `[lower, upper]`, and growing linearly
  (in radians, or workspace units for a point robot) with every state's
  excursion past a limit, so its gradient pushes the states back inside.

  Args:
    robot: the robot whose `lower` and `upper` bound each joint.
    configurations: `[N, n]` path states.

  Returns:
    `[]` summed violation.
  """
  _checks.check_rank("configurations", configurations, 2)
  q = jnp.asarray(configurations)
  if q.shape[-1] != robot.dof:
    raise ValueError(
      f"`configurations` has shape {q.shape}; expected [N, {robot.dof}] for {robot.name}."
    )
  lower = jnp.asarray(robot.lower, q.dtype)
  upper = jnp.asarray(robot.upper, q.dtype)
  return jnp.sum(jax.nn.relu(lower - q) + jax.nn.relu(q - upper))


def unsupervised_loss(
  points: jax.typing.ArrayLike,
  mask: jax.typing.ArrayLike | None,
  cloud: jax.typing.ArrayLike,
  *,
  rho: float,
  num_points: int,
  order: int = 2,
  cloud_mask: jax.typing.ArrayLike | None = None,
  temperature: float | None = None,
  merge_fraction: float = splines.DEFAULT_MERGE_FRACTION,
) -> jax.Array:
  """`L_adapt`: resampled path length plus `rho` times the collision term.

  Args:
    points: `[T, D]` rollout points.
    mask: optional `[T]` bool of real points.
    cloud: `[M, D]` obstacle cloud.
    rho: collision weight.
    num_points: equidistant resampled points the loss is computed on.
    order: spline order.
    cloud_mask: optional `[M]` bool for padded clouds.
    temperature: optional soft-min temperature.
    merge_fraction: see `splines.resample_path`.

  Returns:
    `[]` loss.
  """
  _checks.check_nonnegative("rho", rho)
  resampled = splines.resample_path(points, num_points, mask, order, merge_fraction=merge_fraction)
  return path_length(resampled) + rho * collision_term(
    resampled, cloud, cloud_mask, temperature=temperature
  )


def supervised_l2(pred: jax.typing.ArrayLike, target: jax.typing.ArrayLike) -> jax.Array:
  """`sum_i ||pred_i - target_i||` between equally resampled paths.

  Args:
    pred: `[N, D]` resampled predicted path.
    target: `[N, D]` resampled expert path.

  Returns:
    `[]` summed point-wise Euclidean distance.
  """
  _checks.check_rank("pred", pred, 2)
  if jnp.shape(pred) != jnp.shape(target):
    raise ValueError(
      f"`pred` has shape {jnp.shape(pred)} but `target` has shape {jnp.shape(target)}; "
      "resample both to the same [N, D]."
    )
  _checks.check_finite("pred", pred)
  _checks.check_finite("target", target)
  return jnp.sum(safe_norm(jnp.asarray(pred) - jnp.asarray(target)))


def pnet_mse(
  pred: jax.typing.ArrayLike,
  target: jax.typing.ArrayLike,
  weights: jax.typing.ArrayLike | None = None,
) -> jax.Array:
  """PNet's next-waypoint mean squared error.

  Args:
    pred: `[B, D]` predicted next waypoints.
    target: `[B, D]` expert next waypoints.
    weights: optional `[B]` sample weights (0 drops padded samples).

  Returns:
    `[]` mean over samples (and coordinates) of the squared error.
  """
  _checks.check_rank("pred", pred, 2)
  _same_shape("pred", pred, "target", target)
  _checks.check_finite("pred", pred)
  _checks.check_finite("target", target)
  sq = jnp.mean(jnp.square(jnp.asarray(pred) - jnp.asarray(target)), axis=-1)
  if weights is None:
    return jnp.mean(sq)
  if jnp.shape(weights) != sq.shape:
    raise ValueError(f"`weights` has shape {jnp.shape(weights)}, expected {sq.shape} ([B]).")
  _checks.check_finite("weights", weights)
  weights = jnp.asarray(weights, sq.dtype)
  return jnp.sum(sq * weights) / jnp.maximum(jnp.sum(weights), 1.0)


def pnet_mixture_nll(
  out: jax.typing.ArrayLike,
  target: jax.typing.ArrayLike,
  *,
  components: int,
  sigma: float,
) -> jax.Array:
  """A mixture-density PNet's negative log-likelihood of the expert's next waypoints.

  The next waypoint is a mixture of `components` isotropic Gaussians of fixed
  standard deviation `sigma`, whose means and logits are PNet's outputs
  (`models.mixture_modes`):
  `-mean_b logsumexp_k(log softmax(logits_b)_k - ||y_b - mu_bk||^2 / (2 sigma^2))`,
  without the constant `D log(sigma sqrt(2 pi))`. With one component it is the squared
  error over `2 sigma^2`, so the seed's MSE regression up to scale.

  Args:
    out: `[B, K * (D + 1)]` PNet outputs.
    target: `[B, D]` expert next waypoints.
    components: K >= 1.
    sigma: > 0.

  Returns:
    `[]` the mean over samples.
  """
  from mpnet_jax.core import models

  _checks.check_rank("out", out, 2)
  _checks.check_rank("target", target, 2)
  _checks.check_finite("out", out)
  _checks.check_finite("target", target)
  if not sigma > 0:
    raise ValueError(f"`sigma` must be > 0, got {sigma!r}.")
  means, logits = models.mixture_modes(out, jnp.shape(target)[-1], components)
  sq = jnp.sum(jnp.square(means - jnp.asarray(target)[:, None]), -1) / (2.0 * sigma**2)
  return -jnp.mean(jax.nn.logsumexp(jax.nn.log_softmax(logits, -1) - sq, -1))


def enet_loss(
  reconstruction: jax.typing.ArrayLike,
  target: jax.typing.ArrayLike,
  last_encoder_kernel: jax.typing.ArrayLike,
  *,
  penalty: float = 1e-3,
) -> jax.Array:
  """MPNet's contractive-style autoencoder loss.

  MSE reconstruction plus `penalty` times the squared Frobenius norm of the
  encoder's last-layer weights, as in MPNet's `loss_function`.

  Args:
    reconstruction: `[B, F]` decoder output.
    target: `[B, F]` flattened input clouds.
    last_encoder_kernel: the encoder's final Dense kernel.
    penalty: weight of the contractive penalty (1e-3 in MPNet).

  Returns:
    `[]` loss.
  """
  _same_shape("reconstruction", reconstruction, "target", target)
  _checks.check_nonnegative("penalty", penalty)
  mse = jnp.mean(jnp.square(jnp.asarray(reconstruction) - jnp.asarray(target)))
  return mse + penalty * jnp.sum(jnp.square(last_encoder_kernel))


def _same_shape(name_a: str, a, name_b: str, b) -> None:
  if jnp.shape(a) != jnp.shape(b):
    raise ValueError(
      f"`{name_a}` has shape {jnp.shape(a)} but `{name_b}` has shape {jnp.shape(b)}; "
      "they must be the same."
    )
