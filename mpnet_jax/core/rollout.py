"""MPNet's batch path generation as a fixed-length `lax.scan`.

PNet is applied repeatedly to `[encoding, current, goal]`. Once a prediction
comes within `goal_tolerance` of the goal, the remaining slots hold the goal as
padding, so every rollout has the same shape and batches with `jax.vmap`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from mpnet_jax.core import _checks

ApplyFn = Callable[..., jax.Array]


class Rollout(NamedTuple):
  """A fixed-shape rollout.

  Attributes:
    points: `[num_steps + 2, D]` start, predictions (goal padding after the goal
      is reached), and the goal appended last.
    mask: `[num_steps + 2]` bool; True for the start, each real prediction and
      the first goal point.
    reached: `[]` bool; whether some prediction came within tolerance.
  """

  points: jax.Array  # [num_steps + 2, D]
  mask: jax.Array  # [num_steps + 2]
  reached: jax.Array  # []


def _check_num_steps(num_steps) -> None:
  if not isinstance(num_steps, int) or num_steps < 1:
    raise ValueError(f"`num_steps` must be a positive integer, got {num_steps!r}.")


def _advance(pred, goal, reached, goal_emitted, goal_tolerance):
  """One step's goal padding: `(point, mask, reached, goal_emitted)` after PNet's `pred`.

  `pred`, `goal`: `[..., D]`; `reached`, `goal_emitted`: `[...]`. The point is the
  prediction, or the goal once it was reached; the mask is True for a real
  prediction and for the first goal padding right after the goal was hit.
  """
  point = jnp.where(reached[..., None], goal, pred)
  mask = jnp.logical_or(~reached, ~goal_emitted)
  goal_emitted = jnp.logical_or(goal_emitted, reached)
  hit = jnp.linalg.norm(pred - goal, axis=-1) <= goal_tolerance
  return point, mask, jnp.logical_or(reached, hit), goal_emitted


def rollout(
  apply_fn: ApplyFn,
  params: Any,
  encoding: jax.typing.ArrayLike,
  start: jax.typing.ArrayLike,
  goal: jax.typing.ArrayLike,
  *,
  num_steps: int,
  goal_tolerance: float,
  rng: jax.Array | None = None,
  remat: bool = False,
) -> Rollout:
  """Rolls PNet out from `start` towards `goal` for `num_steps` steps.

  Dropout: with `rng=None`, `apply_fn(params, x)` is called (deterministic, the
  usual choice for evaluation and adaptation). With an `rng`, each step gets its
  own key from `jax.random.split(rng, num_steps)` and `apply_fn(params, x, key)`
  is called, which is how MPNet's stochastic (dropout-on) planning is obtained.

  Gradients flow through the whole chain: each prediction is the next input.

  Args:
    apply_fn: `apply_fn(params, x[, key]) -> [D]` with
      `x = concat(encoding, current, goal)`.
    params: PNet parameters (any pytree).
    encoding: `[E]` obstacle encoding.
    start: `[D]` start point.
    goal: `[D]` goal point.
    num_steps: number of PNet steps (static).
    goal_tolerance: a prediction within this distance of the goal reaches it.
    rng: optional PRNG key for dropout.
    remat: wrap the scanned step in `jax.checkpoint` to bound memory under grad.

  Returns:
    A `Rollout` with `points [num_steps + 2, D]`, `mask`, `reached`.
  """
  _check_num_steps(num_steps)
  encoding, start, goal = _checks.check_query(encoding, start, goal)

  def step(carry, key):
    current, reached, goal_emitted = carry
    x = jnp.concatenate([encoding, current, goal])
    pred = apply_fn(params, x) if key is None else apply_fn(params, x, key)
    chex.assert_shape(pred, goal.shape)
    point, mask, reached, goal_emitted = _advance(pred, goal, reached, goal_emitted, goal_tolerance)
    return (point, reached, goal_emitted), (point, mask)

  if remat:
    step = jax.checkpoint(step)
  keys = None if rng is None else jax.random.split(rng, num_steps)
  init = (start, jnp.array(False), jnp.array(False))
  (_, reached, goal_emitted), (preds, pred_mask) = jax.lax.scan(step, init, keys, length=num_steps)
  points = jnp.concatenate([start[None], preds, goal[None]], axis=0)
  mask = jnp.concatenate([jnp.array([True]), pred_mask, (~goal_emitted)[None]])
  return Rollout(points=points, mask=mask, reached=reached)


class MLP(NamedTuple):
  """A PReLU MLP as plain arrays: the layers `rollout_mlp` runs (`models.pnet_layers` of PNet).

  Layer `l` is `z_l = x_l @ kernels[l] + biases[l]`; every layer but the last
  is followed by PReLU, `x_{l+1} = where(z_l >= 0, z_l, slopes[l] * z_l)`,
  as `flax.linen.PReLU`. The last layer is linear.

  Attributes:
    kernels: `L + 1` arrays `[in_l, out_l]`.
    biases: `L + 1` arrays `[out_l]`.
    slopes: `L` scalar PReLU slopes, one per hidden layer.
  """

  kernels: tuple[jax.Array, ...]  # [in_l, out_l] each
  biases: tuple[jax.Array, ...]  # [out_l] each
  slopes: tuple[jax.Array, ...]  # [] each, one per hidden layer


def mlp_apply(mlp: MLP, x: jax.Array) -> tuple[jax.Array, list[jax.Array]]:
  """`(output [..., out], hidden pre-activations z_l [..., out_l])` of `mlp` on `x [..., in]`."""
  zs = []
  for layer, (kernel, bias) in enumerate(zip(mlp.kernels, mlp.biases, strict=True)):
    z = x @ kernel + bias
    if layer == len(mlp.slopes):
      return z, zs
    zs.append(z)
    x = jnp.where(z >= 0, z, mlp.slopes[layer] * z)
  raise ValueError(f"An MLP needs one kernel more than slopes, got {len(mlp.kernels)} kernels.")


def _mlp_scan(mlp, encoding, starts, goals, num_steps, goal_tolerance, keep):
  """The batched rollout's forward scan: the `Rollout` and what its backward pass needs.

  `keep` also returns every step's hidden pre-activations (`[S, P, out_l]` each).
  """
  num_paths = starts.shape[0]
  encodings = jnp.broadcast_to(encoding, (num_paths, encoding.shape[-1]))

  def step(carry, _):
    current, reached, goal_emitted = carry
    pred, zs = mlp_apply(mlp, jnp.concatenate([encodings, current, goals], axis=-1))
    point, mask, reached_after, goal_emitted = _advance(
      pred, goals, reached, goal_emitted, goal_tolerance
    )
    ys = (point, mask, reached, current, zs if keep else None)
    return (point, reached_after, goal_emitted), ys

  init = (starts, jnp.zeros(num_paths, bool), jnp.zeros(num_paths, bool))
  (_, reached, goal_emitted), (preds, pred_mask, before, currents, zs) = jax.lax.scan(
    step, init, length=num_steps
  )
  points = jnp.concatenate([starts[None], preds, goals[None]], axis=0).swapaxes(0, 1)
  mask = jnp.concatenate(
    [jnp.ones((1, num_paths), bool), pred_mask, (~goal_emitted)[None]], axis=0
  ).swapaxes(0, 1)
  return Rollout(points=points, mask=mask, reached=reached), (before, currents, zs)


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5, 6))
def _rollout_mlp(mlp, encoding, starts, goals, num_steps, goal_tolerance, remat):
  return _mlp_scan(mlp, encoding, starts, goals, num_steps, goal_tolerance, keep=False)[0]


def _rollout_mlp_fwd(mlp, encoding, starts, goals, num_steps, goal_tolerance, remat):
  out, (before, currents, zs) = _mlp_scan(
    mlp, encoding, starts, goals, num_steps, goal_tolerance, keep=not remat
  )
  return out, (mlp, encoding, starts, goals, before, currents, zs)


def _rollout_mlp_bwd(num_steps, goal_tolerance, remat, residuals, cotangents):
  del num_steps, goal_tolerance, remat
  mlp, encoding, starts, goals, before, currents, zs = residuals
  g_points = cotangents.points  # [P, S + 2, D]; the masks are boolean.
  steps, num_paths, dim = currents.shape
  enc_dim = encoding.shape[-1]
  # Every step's layer inputs at once (the states are known). With `remat`, one
  # batched forward pass of S * P rows recomputes the pre-activations.
  inputs0 = jnp.concatenate(
    [
      jnp.broadcast_to(encoding, (steps, num_paths, enc_dim)),
      currents,
      jnp.broadcast_to(goals, (steps, num_paths, dim)),
    ],
    axis=-1,
  )
  if zs is None:
    _, zs = mlp_apply(mlp, inputs0)
  num_hidden = len(mlp.slopes)

  def step(carry, xs):
    g_next, g_goal = carry  # cotangent of the state this step predicted; of the goals
    g_point, reached, z = xs
    g = g_point + g_next
    g_goal = g_goal + jnp.where(reached[:, None], g, 0.0)
    dz = jnp.where(reached[:, None], 0.0, g)  # A reached path emits the goal, not PNet.
    dzs, slope_parts = [dz], []
    for layer in range(num_hidden, 0, -1):
      dx = dz @ mlp.kernels[layer].T
      pre = z[layer - 1]
      positive = pre >= 0
      slope_parts.append(jnp.sum(jnp.where(positive, 0.0, pre) * dx))
      dz = jnp.where(positive, dx, mlp.slopes[layer - 1] * dx)
      dzs.append(dz)
    dx0 = dz @ mlp.kernels[0].T  # [P, E + 2D]
    g_goal = g_goal + dx0[:, enc_dim + dim :]
    ys = (dzs[::-1], slope_parts[::-1], jnp.sum(dx0[:, :enc_dim], axis=0))
    return (dx0[:, enc_dim : enc_dim + dim], g_goal), ys

  init = (jnp.zeros_like(starts), g_points[:, -1])
  xs = (g_points[:, 1:-1].swapaxes(0, 1), before, zs)
  (g_start, g_goal), (dzs, slope_parts, g_encodings) = jax.lax.scan(step, init, xs, reverse=True)
  # The weight gradients of all steps: one matmul per layer over S * P rows.
  layer_inputs = [inputs0] + [
    jnp.where(z >= 0, z, a * z) for z, a in zip(zs, mlp.slopes, strict=True)
  ]
  rows = lambda t: t.reshape(-1, t.shape[-1])
  g_mlp = MLP(
    kernels=tuple(rows(x).T @ rows(dz) for x, dz in zip(layer_inputs, dzs, strict=True)),
    biases=tuple(jnp.sum(dz, axis=(0, 1)) for dz in dzs),
    slopes=tuple(
      jnp.sum(part).astype(a.dtype) for part, a in zip(slope_parts, mlp.slopes, strict=True)
    ),
  )
  return g_mlp, jnp.sum(g_encodings, axis=0), g_start + g_points[:, 0], g_goal


_rollout_mlp.defvjp(_rollout_mlp_fwd, _rollout_mlp_bwd)


def rollout_mlp(
  mlp: MLP,
  encoding: jax.typing.ArrayLike,
  starts: jax.typing.ArrayLike,
  goals: jax.typing.ArrayLike,
  *,
  num_steps: int,
  goal_tolerance: float,
  remat: bool = False,
) -> Rollout:
  """`rollout` of a PReLU MLP on a batch of paths, with a backward pass built for the MLP.

  The values are those of `jax.vmap(rollout)` over the paths with
  `apply_fn = mlp_apply` (dropout off), and so are the gradients, first and
  second order, with respect to every input; only the backward pass is
  organised differently. Autodiff of the scan computes each step's weight
  gradients, `x_s^T dz_s` with P rows, and adds them up step by step; here the
  reverse scan propagates only the states' cotangents through the layers, and
  after it each layer's weight gradient is a single matmul over all
  `num_steps * P` rows. The forward scan keeps each step's hidden
  pre-activations for the backward pass, as autodiff would; with `remat` it
  keeps only the states, and one batched forward pass over all of them
  (again `num_steps * P` rows) recomputes the pre-activations when the
  gradient is taken, where `jax.checkpoint` of each step would recompute them
  one step at a time.

  Args:
    mlp: the network's layers (`models.pnet_layers(params)` for PNet).
    encoding: `[E]` obstacle encoding.
    starts: `[P, D]` start points.
    goals: `[P, D]` goal points.
    num_steps: number of steps (static).
    goal_tolerance: a prediction within this distance of its goal reaches it.
    remat: recompute the pre-activations in the backward pass instead of
      storing them (memory of the states only between the passes).

  Returns:
    A `Rollout` with `points [P, num_steps + 2, D]`, `mask [P, num_steps + 2]`
    and `reached [P]`.
  """
  _check_num_steps(num_steps)
  if len(mlp.kernels) != len(mlp.slopes) + 1 or len(mlp.biases) != len(mlp.kernels):
    raise ValueError(
      f"An MLP needs one kernel and one bias more than slopes, got {len(mlp.kernels)} "
      f"kernels, {len(mlp.biases)} biases and {len(mlp.slopes)} slopes."
    )
  _checks.check_rank("encoding", encoding, 1)
  _checks.check_rank("starts", starts, 2)
  _checks.check_rank("goals", goals, 2)
  if np.shape(starts) != np.shape(goals):
    raise ValueError(
      f"`starts` has shape {np.shape(starts)} but `goals` has shape {np.shape(goals)}; "
      "they must be the same [P, D]."
    )
  for name, x in (("encoding", encoding), ("starts", starts), ("goals", goals)):
    _checks.check_finite(name, x)  # Every path's, not only the first's.
  starts = jnp.asarray(starts)
  if not jnp.issubdtype(starts.dtype, jnp.floating):
    starts = starts.astype(jnp.float32)
  encoding = jnp.asarray(encoding, starts.dtype)
  goals = jnp.asarray(goals, starts.dtype)
  width = np.shape(encoding)[-1] + 2 * np.shape(starts)[-1]
  if mlp.kernels[0].shape[0] != width or mlp.kernels[-1].shape[-1] != np.shape(starts)[-1]:
    raise ValueError(
      f"The MLP maps {mlp.kernels[0].shape[0]} inputs to {mlp.kernels[-1].shape[-1]} outputs; "
      f"[encoding, current, goal] has {width} and the states have {np.shape(starts)[-1]}."
    )
  return _rollout_mlp(mlp, encoding, starts, goals, num_steps, float(goal_tolerance), bool(remat))
