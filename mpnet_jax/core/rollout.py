"""MPNet's batch path generation as a fixed-length `lax.scan`.

PNet is applied repeatedly to `[encoding, current, goal]`. Once a prediction
comes within `goal_tolerance` of the goal, the remaining slots hold the goal as
padding, so every rollout has the same shape and batches with `jax.vmap`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp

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
  if not isinstance(num_steps, int) or num_steps < 1:
    raise ValueError(f"`num_steps` must be a positive integer, got {num_steps!r}.")
  encoding, start, goal = _checks.check_query(encoding, start, goal)

  def step(carry, key):
    current, reached, goal_emitted = carry
    x = jnp.concatenate([encoding, current, goal])
    pred = apply_fn(params, x) if key is None else apply_fn(params, x, key)
    chex.assert_shape(pred, goal.shape)
    point = jnp.where(reached, goal, pred)
    # Real prediction, or the first goal padding right after the goal was hit.
    mask = jnp.logical_or(~reached, ~goal_emitted)
    goal_emitted = jnp.logical_or(goal_emitted, reached)
    hit = jnp.linalg.norm(pred - goal) <= goal_tolerance
    reached = jnp.logical_or(reached, hit)
    return (point, reached, goal_emitted), (point, mask)

  if remat:
    step = jax.checkpoint(step)
  keys = None if rng is None else jax.random.split(rng, num_steps)
  init = (start, jnp.array(False), jnp.array(False))
  (_, reached, goal_emitted), (preds, pred_mask) = jax.lax.scan(step, init, keys, length=num_steps)
  points = jnp.concatenate([start[None], preds, goal[None]], axis=0)
  mask = jnp.concatenate([jnp.array([True]), pred_mask, (~goal_emitted)[None]])
  return Rollout(points=points, mask=mask, reached=reached)
