"""Polyharmonic splines and equidistant path resampling.

`interpolate_spline` mirrors TensorFlow Addons' `tfa.image.interpolate_spline`:
a polyharmonic radial basis interpolant with a linear term, fitted by solving

    [[A, B], [B^T, 0]] [w; v] = [f; 0],   A_ij = phi(||c_i - c_j||),  B = [c, 1].

The kernel phi is r for order 1, r^k log r for even k and r^k for odd k > 1.
It is written so that both its value and its gradient are finite at r = 0.

`resample_path` fits such a spline through the waypoints of a path, using the
normalised cumulative chord length as the spline parameter, and returns points
equally spaced in arc length along the fitted curve. Padded waypoints are
handled with a fixed-shape system in which masked rows and columns are replaced
by identity rows, so `jit` and `vmap` see one shape.

Its spline has a scalar parameter, so `resample_path` evaluates it with 1-D
kernels (`_rbf_1d`) whose derivatives are written out: the kernel, its slope
and its curvature share one `log`, and the tangent of the `[m, n]` kernel
matrix product is a product with the `[m, n]` slope matrix, so first-order
derivatives never form an `[m, n]` tangent. The values are those of the
`d`-dimensional evaluator to rounding. The system is solved with
`jnp.linalg.solve`, whose derivatives of every order reuse its LU factors.
"""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp

from mpnet_jax.core import _checks
from mpnet_jax.core._numerics import previous_real_index, safe_norm

# Squared distances below this are treated as zero by the kernel.
_R2_EPS = 1e-20

# `resample_path`'s merge distance, as a fraction of the output spacing L / N.
DEFAULT_MERGE_FRACTION = 0.25

# Dense parameters per chunk of `resample_path`'s undifferentiated arc-length pass.
_CHUNK = 256


def _phi(r2: jax.Array, order: int) -> jax.Array:
  """Polyharmonic kernel of squared distance `r2`, safe at `r2 = 0`."""
  positive = r2 > _R2_EPS
  safe_r2 = jnp.where(positive, r2, 1.0)
  if order == 1:
    value = jnp.sqrt(safe_r2)
  elif order % 2 == 0:
    # r^k log r = 0.5 * (r^2)^(k/2) * log(r^2).
    value = 0.5 * safe_r2 ** (order // 2) * jnp.log(safe_r2)
  else:
    value = safe_r2 ** (0.5 * order)
  return jnp.where(positive, value, 0.0)


def _cross_squared_distance(x: jax.Array, y: jax.Array) -> jax.Array:
  """`[B, m, n]` squared distances between `x [B, m, d]` and `y [B, n, d]`."""
  return jnp.sum(jnp.square(x[:, :, None, :] - y[:, None, :, :]), axis=-1)


def _solve(
  train_points: jax.Array,  # [B, n, d]
  train_values: jax.Array,  # [B, n, k]
  order: int,
  regularization_weight: float,
  mask: jax.Array | None,  # [B, n] bool or None
) -> tuple[jax.Array, jax.Array]:
  """Solves the interpolation system; returns `w [B, n, k]`, `v [B, d+1, k]`."""
  lhs, values = _system(train_points, train_values, order, regularization_weight, mask)
  b, n, d = train_points.shape
  rhs = jnp.concatenate([values, jnp.zeros((b, d + 1, values.shape[-1]), values.dtype)], axis=1)
  wv = jnp.linalg.solve(lhs, rhs)
  return wv[:, :n], wv[:, n:]


def _system(
  train_points: jax.Array,  # [B, n, d]
  train_values: jax.Array,  # [B, n, k]
  order: int,
  regularization_weight: float,
  mask: jax.Array | None,  # [B, n] bool or None
) -> tuple[jax.Array, jax.Array]:
  """The `[B, n+d+1, n+d+1]` system matrix and the (masked) `[B, n, k]` values."""
  b, n, d = train_points.shape
  a = _phi(_cross_squared_distance(train_points, train_points), order)
  if regularization_weight > 0:
    a = a + regularization_weight * jnp.eye(n, dtype=a.dtype)
  lin = jnp.concatenate([train_points, jnp.ones_like(train_points[..., :1])], axis=-1)
  values = train_values
  if mask is not None:
    keep = mask.astype(a.dtype)
    pair = keep[:, :, None] * keep[:, None, :]
    eye = jnp.eye(n, dtype=a.dtype)[None]
    # Padded knots get an identity row and column, a zero linear row and a zero
    # value: their weight is exactly zero and the real system is untouched.
    a = a * pair + eye * (1.0 - keep)[:, :, None]
    lin = lin * keep[:, :, None]
    values = values * keep[:, :, None]
  zeros = jnp.zeros((b, d + 1, d + 1), dtype=a.dtype)
  lhs = jnp.concatenate(
    [
      jnp.concatenate([a, lin], axis=2),
      jnp.concatenate([jnp.swapaxes(lin, 1, 2), zeros], axis=2),
    ],
    axis=1,
  )
  return lhs, values


def _evaluate(
  query_points: jax.Array,  # [B, m, d]
  train_points: jax.Array,  # [B, n, d]
  w: jax.Array,  # [B, n, k]
  v: jax.Array,  # [B, d+1, k]
  order: int,
) -> jax.Array:
  """Evaluates a fitted spline at `query_points`; returns `[B, m, k]`."""
  rbf = _phi(_cross_squared_distance(query_points, train_points), order) @ w
  lin = jnp.concatenate([query_points, jnp.ones_like(query_points[..., :1])], axis=-1)
  return rbf + lin @ v


def _validate_order(order: int) -> None:
  if not isinstance(order, int) or order < 1:
    raise ValueError(f"`order` must be a positive integer, got {order!r}.")


def interpolate_spline(
  train_points: jax.typing.ArrayLike,
  train_values: jax.typing.ArrayLike,
  query_points: jax.typing.ArrayLike,
  order: int,
  regularization_weight: float = 0.0,
) -> jax.Array:
  """Polyharmonic spline interpolation with a linear term (TFA semantics).

  Args:
    train_points: `[B, n, d]` knot locations.
    train_values: `[B, n, k]` values at the knots.
    query_points: `[B, m, d]` where to evaluate the interpolant.
    order: kernel order; phi is r (1), r^k log r (even k), r^k (odd k).
    regularization_weight: ridge weight added to the kernel matrix diagonal.

  Returns:
    `[B, m, k]` interpolated values.
  """
  _validate_order(order)
  for name, x in (
    ("train_points", train_points),
    ("train_values", train_values),
    ("query_points", query_points),
  ):
    _checks.check_rank(name, x, 3)
    _checks.check_finite(name, x)
  train_points = jnp.asarray(train_points)
  train_values = jnp.asarray(train_values, dtype=train_points.dtype)
  query_points = jnp.asarray(query_points, dtype=train_points.dtype)
  if train_values.shape[:2] != train_points.shape[:2]:
    raise ValueError(
      f"`train_values` has shape {train_values.shape}, expected [B, n, k] with "
      f"[B, n] = {train_points.shape[:2]} from `train_points`."
    )
  if (
    query_points.shape[0] != train_points.shape[0] or query_points.shape[2] != train_points.shape[2]
  ):
    raise ValueError(
      f"`query_points` has shape {query_points.shape}, expected [B, m, d] with "
      f"B = {train_points.shape[0]} and d = {train_points.shape[2]} from `train_points`."
    )
  _checks.check_nonempty("train_points", train_points, axis=1)
  return _interpolate(train_points, train_values, query_points, order, regularization_weight)


@functools.partial(jax.jit, static_argnums=(3, 4))
def _interpolate(train_points, train_values, query_points, order, regularization_weight):
  w, v = _solve(train_points, train_values, order, regularization_weight, None)
  return _evaluate(query_points, train_points, w, v, order)


def resample_path(
  points: jax.typing.ArrayLike,
  num_points: int,
  mask: jax.typing.ArrayLike | None = None,
  order: int = 2,
  *,
  oversample: int = 8,
  regularization_weight: float = 0.0,
  merge_fraction: float = DEFAULT_MERGE_FRACTION,
) -> jax.Array:
  """Resamples a path equidistantly in arc length along a polyharmonic spline.

  The spline passes through the real waypoints (`mask` True), parameterised by
  their normalised cumulative chord length. The curve's arc length is measured
  on `oversample * num_points` dense samples and inverted piecewise linearly to
  find the parameters of equally spaced points. The first output is exactly the
  first real waypoint (the start) and the last exactly the last real waypoint
  (the goal). Differentiable in `points`; works under `jit` and `vmap`.

  Interior waypoints closer than `merge_fraction * L / num_points` (L the
  polyline length through the real waypoints) to the previous kept waypoint,
  or to the goal, are merged away: they are dropped from the fit. A rollout
  that stalls (steps shrinking towards zero) otherwise puts knots ~1e-4 apart,
  and the system's condition number grows to ~1e9 (f32 gradients are then
  noise, and second-order meta-gradients explode). Which waypoints are kept is
  decided under `stop_gradient`, so shapes stay fixed and gradients flow
  through the kept waypoints; a path whose waypoints are all farther apart is
  resampled exactly as without merging. `merge_fraction = 0` fits every real
  waypoint (the seed's behaviour); coincident knots are then kept apart by a
  tiny chord floor. Padded waypoints should still be masked.

  Args:
    points: `[T, D]` waypoints.
    num_points: number of output points, at least 2.
    mask: optional `[T]` bool, True for real waypoints. The first and last real
      waypoints are the start and the goal. At least two must be real.
    order: polyharmonic order (2 is the thin-plate spline).
    oversample: dense samples per output point used to measure arc length.
    regularization_weight: ridge on the kernel matrix (0 interpolates exactly).
    merge_fraction: merge interior waypoints closer than this fraction of the
      output spacing `L / num_points` (0: keep every real waypoint).

  Returns:
    `[num_points, D]` points equally spaced in arc length.
  """
  _validate_order(order)
  _checks.check_nonnegative("merge_fraction", merge_fraction)
  if not _checks.is_int(num_points) or num_points < 2:
    raise ValueError(f"`num_points` must be an integer >= 2, got {num_points!r}.")
  num_points = int(num_points)
  _checks.check_rank("points", points, 2)
  _checks.check_finite("points", points)
  points = jnp.asarray(points)
  if not jnp.issubdtype(points.dtype, jnp.floating):
    points = points.astype(jnp.float32)
  t_len = points.shape[0]
  if t_len < 2:
    raise ValueError(f"`points` must hold at least 2 waypoints, got shape {points.shape}.")
  if mask is None:
    mask = jnp.ones((t_len,), dtype=bool)
  else:
    if jnp.shape(mask) != (t_len,):
      raise ValueError(
        f"`mask` has shape {jnp.shape(mask)}, expected ({t_len},) to match `points` "
        f"of shape {points.shape}."
      )
    if _checks.is_concrete(mask) and int(jnp.sum(jnp.asarray(mask, bool))) < 2:
      raise ValueError("`mask` must mark at least 2 real waypoints (a start and a goal).")
    mask = jnp.asarray(mask, dtype=bool)
  return _resample(
    points, mask, num_points, order, oversample, regularization_weight, float(merge_fraction)
  )


def merge_close_waypoints(points: jax.Array, mask: jax.Array, min_distance: jax.Array) -> jax.Array:
  """`[T]` bool: the real waypoints kept when close ones are merged (no gradient).

  Walks the real waypoints in order and keeps one when it lies at least
  `min_distance` from the last kept one; then drops the kept interior ones
  within `min_distance` of the goal. The first and last real waypoints (start
  and goal) are always kept. Shapes are fixed, so it works under `jit` and
  `vmap`.

  Args:
    points: `[T, D]` waypoints.
    mask: `[T]` bool real waypoints.
    min_distance: `[]` merge distance (0 keeps every real waypoint).
  """
  points = jax.lax.stop_gradient(points)
  min_distance = jax.lax.stop_gradient(min_distance)
  t_len = points.shape[0]
  first = jnp.argmax(mask)
  goal_idx = t_len - 1 - jnp.argmax(mask[::-1])
  ends = (jnp.arange(t_len) == first) | (jnp.arange(t_len) == goal_idx)

  def walk(last, inputs):
    p, real, end = inputs
    keep = real & (end | (safe_norm(p - last) >= min_distance))
    return jnp.where(keep, p, last), keep

  _, keep = jax.lax.scan(walk, points[first], (points, mask, ends))
  near_goal = safe_norm(points - points[goal_idx]) < min_distance
  return keep & (ends | ~near_goal)


def _chords(points: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
  """`[T]` chord from the previous real waypoint (0 where none), and whether there is one."""
  prev = previous_real_index(mask)
  has_prev = mask & (prev >= 0)
  return jnp.where(has_prev, safe_norm(points - points[jnp.maximum(prev, 0)]), 0.0), has_prev


def spline_knots(
  points: jax.Array, mask: jax.Array, num_points: int, merge_fraction: float
) -> tuple[jax.Array, jax.Array]:
  """The spline parameters `t [T]` in [0, 1] of `resample_path`, and the `[T]` kept mask.

  `t` is the normalised cumulative chord length through the kept waypoints
  (`merge_close_waypoints` at `merge_fraction * L / num_points`); masked
  waypoints get `t = 1` and are masked out of the fit.
  """
  if merge_fraction > 0:
    chord, _ = _chords(points, mask)
    mask = merge_close_waypoints(points, mask, merge_fraction * jnp.sum(chord) / num_points)
  chord, has_prev = _chords(points, mask)
  # A chord floor keeps coincident real knots at distinct parameters.
  floor = 1e-4 * jnp.sum(chord) + 1e-8
  seg = jnp.where(has_prev, jnp.maximum(chord, floor), 0.0)
  t = jnp.cumsum(seg)
  t = t / t[-1]
  return jnp.where(mask, t, 1.0), mask


def _kernel_derivatives(r: jax.Array, order: int, count: int) -> tuple[jax.Array, ...]:
  """The first `count` of `phi(r), phi'(r), phi''(r)`, for signed 1-D differences `r`.

  `phi(r) = _phi(r^2)`, with the same floating-point operations for the value.
  All three are 0 where `_phi` treats `r^2` as zero.
  """
  r2 = jnp.square(r)
  positive = r2 > _R2_EPS
  safe_r2 = jnp.where(positive, r2, 1.0)
  if order == 1:
    value = jnp.sqrt(safe_r2)
    derivatives = (value, r / value, jnp.zeros_like(r))
  elif order % 2 == 0:
    # With k = order, h = k / 2 and L = log r^2: phi = 0.5 (r^2)^h L,
    # phi' = r (r^2)^(h-1) (h L + 1) and phi'' = (r^2)^(h-1) ((k - 1)(h L + 1) + k).
    half = order // 2
    log = jnp.log(safe_r2)
    lower = safe_r2 ** (half - 1)
    derivatives = (
      0.5 * safe_r2**half * log,
      r * lower * (half * log + 1.0),
      lower * ((order - 1) * (half * log + 1.0) + order),
    )
  else:
    lower = safe_r2 ** (0.5 * order - 1.0)
    derivatives = (safe_r2 ** (0.5 * order), order * r * lower, order * (order - 1) * lower)
  return tuple(jnp.where(positive, x, 0.0) for x in derivatives[:count])


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def _kernel_1d(r: jax.Array, order: int) -> tuple[jax.Array, jax.Array]:
  """`phi(r)` and `phi'(r)`; their derivatives share the `log` (`_kernel_derivatives`)."""
  return _kernel_derivatives(r, order, 2)


@_kernel_1d.defjvp
def _kernel_1d_jvp(order, primals, tangents):
  (r,), (dr,) = primals, tangents
  value, slope, curvature = _kernel_derivatives(r, order, 3)
  return (value, slope), (slope * dr, curvature * dr)


@functools.partial(jax.custom_jvp, nondiff_argnums=(3,))
def _rbf_1d(query: jax.Array, knots: jax.Array, weights: jax.Array, order: int) -> jax.Array:
  """`[m, k]` radial part `sum_i phi(query_j - knots_i) weights_i` of a 1-D-parameter spline.

  Args:
    query: `[m]` parameters to evaluate at.
    knots: `[n]` knot parameters.
    weights: `[n, k]` kernel weights.
    order: polyharmonic order.
  """
  value, _ = _kernel_1d(query[:, None] - knots[None, :], order)
  return value @ weights


def _rbf_1d_jvp(order, primals, tangents):
  # The tangent as products of the `[m, n]` kernel and slope matrices with `[n, k]`
  # or `[m, k]` arrays; autodiff of `value @ weights` would form (and, in reverse
  # mode, transpose) the `[m, n]` tangent of the kernel matrix. Zero tangents
  # (the fixed dense parameters) are skipped.
  query, knots, weights = primals
  d_query, d_knots, d_weights = tangents
  value, slope = _kernel_1d(query[:, None] - knots[None, :], order)
  out = value @ weights
  d_out = jnp.zeros_like(out)
  if not isinstance(d_weights, jax.custom_derivatives.SymbolicZero):
    d_out = d_out + value @ d_weights
  if not isinstance(d_query, jax.custom_derivatives.SymbolicZero):
    d_out = d_out + d_query[:, None] * (slope @ weights)
  if not isinstance(d_knots, jax.custom_derivatives.SymbolicZero):
    d_out = d_out - slope @ (d_knots[:, None] * weights)
  return out, d_out


_rbf_1d.defjvp(_rbf_1d_jvp, symbolic_zeros=True)


def _evaluate_1d(
  query: jax.Array,  # [m]
  knots: jax.Array,  # [n]
  w: jax.Array,  # [n, k]
  v: jax.Array,  # [2, k]
  order: int,
) -> jax.Array:
  """Evaluates a spline fitted on 1-D knot parameters at `query`; returns `[m, k]`."""
  return _rbf_1d(query, knots, w, order) + query[:, None] * v[0] + v[1]


def _spline_chords(
  knots: jax.Array,  # [n]
  w: jax.Array,  # [n, k]
  v: jax.Array,  # [2, k]
  order: int,
  num_dense: int,
) -> jax.Array:
  """`[num_dense - 1]` distances between the spline's points at consecutive uniform parameters."""
  dense_t = jnp.linspace(0.0, 1.0, num_dense, dtype=knots.dtype)
  return safe_norm(jnp.diff(_evaluate_1d(dense_t, knots, w, v, order), axis=0))


@functools.partial(jax.custom_jvp, nondiff_argnums=(3, 4))
def _dense_chords(
  knots: jax.Array,  # [n]
  w: jax.Array,  # [n, k]
  v: jax.Array,  # [2, k]
  order: int,
  num_dense: int,
) -> jax.Array:
  """`_spline_chords`, evaluated in chunks of `_CHUNK` parameters when not differentiated.

  A forward pass then never holds the whole `[num_dense, n]` kernel matrix: on
  CPU, writing fresh large buffers costs more than the kernel's arithmetic. The
  derivatives are those of `_spline_chords` (unchunked): reverse mode needs its
  kernel and slope matrices anyway, and `lax.map` in a twice-reversed pass is
  slower than the whole matrices.
  """
  chunk = min(num_dense, _CHUNK)
  num_chunks = -(-num_dense // chunk)
  dense_t = jnp.linspace(0.0, 1.0, num_dense, dtype=knots.dtype)
  # Padding repeats t = 1; its points are dropped before the chords are taken.
  padded = jnp.concatenate([dense_t, jnp.ones((num_chunks * chunk - num_dense,), knots.dtype)])
  evaluate = lambda query: _evaluate_1d(query, knots, w, v, order)
  dense = jax.lax.map(evaluate, padded.reshape(num_chunks, chunk))
  dense = dense.reshape(num_chunks * chunk, w.shape[-1])[:num_dense]
  return safe_norm(jnp.diff(dense, axis=0))


@_dense_chords.defjvp
def _dense_chords_jvp(order, num_dense, primals, tangents):
  return jax.jvp(lambda *args: _spline_chords(*args, order, num_dense), primals, tangents)


@functools.partial(jax.jit, static_argnums=(2, 3, 4, 5, 6))
def _resample(
  points: jax.Array,  # [T, D]
  mask: jax.Array,  # [T] bool
  num_points: int,
  order: int,
  oversample: int,
  regularization_weight: float,
  merge_fraction: float,
) -> jax.Array:
  """Jitted body of `resample_path` (inlined when called under an outer jit)."""
  t_len = points.shape[0]
  dtype = points.dtype
  first = jnp.argmax(mask)
  goal_idx = t_len - 1 - jnp.argmax(mask[::-1])
  t, mask = spline_knots(points, mask, num_points, merge_fraction)
  # `jnp.linalg.solve` factors the system once: its derivatives (of any order)
  # solve with the same LU factors (`lax.custom_linear_solve`).
  w, v = _solve(t[None, :, None], points[None], order, regularization_weight, mask[None])
  w, v = w[0], v[0]

  num_dense = oversample * num_points
  dense_t = jnp.linspace(0.0, 1.0, num_dense, dtype=dtype)
  chords = _dense_chords(t, w, v, order, num_dense)
  arc = jnp.concatenate([jnp.zeros((1,), dtype), jnp.cumsum(chords)])
  targets = jnp.linspace(0.0, 1.0, num_points, dtype=dtype) * arc[-1]
  query_t = jnp.interp(targets, arc, dense_t)
  out = _evaluate_1d(query_t, t, w, v, order)
  out = out.at[0].set(points[first]).at[-1].set(points[goal_idx])
  chex.assert_shape(out, (num_points, points.shape[1]))
  return out
